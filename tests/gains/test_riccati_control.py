"""The periodic Riccati solvers (gains/riccati.py) cross-checked against python-control.

A time-invariant problem posed as a periodic one must give python-control's answer: P is
the stabilizing solution of the algebraic Riccati equation (`control.care`), the gain is
`control.lqr`'s (with our sign: w = K z, control's u = -K x) and the closed-loop Floquet
multipliers over the period Tp are exp(Tp * eig(A + B K)). Then a linearized pendulum:
upright (LTI) through `control.lqr`, and on a vertically oscillating pivot (periodic A),
where the multipliers of the designed closed loop are checked against an independent
integration of z' = (A + B K) z and the design against the frozen (LTI) limit.
"""
from __future__ import annotations

import math

import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gains.riccati import floquet_multipliers, periodic_lqr

G_M_S2, L_M, C_PER_S = 9.81, 0.5, 0.1          # pendulum: gravity, length, damping


def const(M):
    M = np.asarray(M, dtype=float)
    return lambda th: np.broadcast_to(M, (len(th),) + M.shape)


def _lti_cases():
    upright = (np.array([[0.0, 1.0], [G_M_S2 / L_M, -C_PER_S]]), np.array([[0.0], [1.0]]),
               np.diag([10.0, 1.0]), np.array([[0.1]]))
    rng = np.random.default_rng(3)
    A = rng.normal(size=(3, 3))
    B = rng.normal(size=(3, 2))
    M = rng.normal(size=(3, 3))
    two_inputs = (A, B, M @ M.T + 0.1 * np.eye(3), np.array([[1.0, 0.2], [0.2, 0.5]]))
    return {"inverted pendulum": upright, "3 states, 2 inputs": two_inputs}


@pytest.mark.parametrize("method", ["schur", "sweep"])
@pytest.mark.parametrize("case", sorted(_lti_cases()))
def test_time_invariant_case_matches_control_lqr_and_care(case, method):
    A, B, Q, R = _lti_cases()[case]
    K_c, S_c, E_c = control.lqr(A, B, Q, R)
    X, L, G = control.care(A, B, Q, R)
    assert np.allclose(S_c, X, rtol=1e-9, atol=1e-12)       # python-control agrees with itself
    Tp = 2 * math.pi
    res = periodic_lqr(const(A), const(B), Q, R, period=Tp, n_cells=256, method=method)
    scale = np.max(np.abs(X))
    for k in (0, len(res.theta) // 3, len(res.theta) - 1):  # the same P and K at every node
        assert np.max(np.abs(res.P[k] - X)) <= 1e-9 * scale, k
        assert np.max(np.abs(res.K[k] + np.asarray(K_c))) <= 1e-9 * np.max(np.abs(K_c)), k
    want = np.exp(Tp * np.asarray(E_c))
    assert np.allclose(np.sort_complex(res.floquet), np.sort_complex(want), rtol=1e-7, atol=1e-300)


def _pivot_pendulum(a_m: float, w_rad_s: float):
    """Linearized pendulum on a pivot moving as a cos(w t) vertically, about upright, in
    the phase theta = w t (d/dtheta = (1/w) d/dt): z = (angle, rate), A(theta) (k, 2, 2)."""
    def A_of(th):
        th = np.asarray(th, dtype=float)
        stiff = (G_M_S2 - a_m * w_rad_s ** 2 * np.cos(th)) / L_M
        row0 = np.stack([np.zeros_like(th), np.ones_like(th)], -1)
        row1 = np.stack([stiff, -C_PER_S + 0 * th], -1)
        return np.stack([row0, row1], -2) / w_rad_s

    def B_of(th):
        return np.broadcast_to(np.array([0.0, 1.0]) / w_rad_s, (len(th), 2))
    return A_of, B_of


def _monodromy_by_integration(A_of, B_of, res, Tp=2 * math.pi):
    """Phi(Tp) of z' = (A + B K(theta)) z, K interpolated linearly on the result's nodes
    (periodic), integrated by RK45 column by column."""
    th_nodes = np.append(res.theta, Tp)
    K_nodes = np.concatenate([res.K, res.K[:1]])[:, 0, :]             # (N+1, n)

    def f(th, z):
        k = np.array([np.interp(th, th_nodes, K_nodes[:, j]) for j in range(z.size)])
        return (A_of(np.array([th]))[0] + np.outer(B_of(np.array([th]))[0], k)) @ z
    cols = [solve_ivp(f, (0.0, Tp), e, rtol=1e-10, atol=1e-12).y[:, -1] for e in np.eye(2)]
    return np.stack(cols, axis=1)


def test_pivot_pendulum_floquet_of_the_periodic_lqr_by_integration():
    A_of, B_of = _pivot_pendulum(a_m=0.02, w_rad_s=20.0)
    assert np.max(np.abs(floquet_multipliers(A_of))) > 1.0              # open loop unstable
    Q, R = np.diag([10.0, 1.0]), np.array([[0.1]])
    res = periodic_lqr(A_of, B_of, Q, R, n_cells=1024)
    assert res.floquet_abs_max < 1.0
    M = _monodromy_by_integration(A_of, B_of, res)
    want = np.sort_complex(np.linalg.eigvals(M))
    assert np.allclose(np.sort_complex(res.floquet), want, rtol=1e-4, atol=1e-9)
    sweep = periodic_lqr(A_of, B_of, Q, R, n_cells=1024, method="sweep")
    assert np.max(np.abs(sweep.P - res.P)) <= 1e-8 * np.max(np.abs(res.P))


def test_pivot_pendulum_tends_to_the_upright_lqr_of_control_as_the_pivot_stops():
    """a -> 0: the periodic design tends to python-control's LQR of the upright pendulum
    (in phase units: A/w, B/w, Q/w, R/w, so P_theta = P_t and K_theta = K_t). a = 0 is the
    LTI case exactly; the ripple of P(theta) shrinks ~ a, its mean's offset ~ a^2 (the
    averaged effect of the pivot's motion is second order)."""
    A_up = np.array([[0.0, 1.0], [G_M_S2 / L_M, -C_PER_S]])
    Q, R = np.diag([10.0, 1.0]), np.array([[0.1]])
    w = 20.0
    K_c, S_c, _ = control.lqr(A_up / w, np.array([[0.0], [1.0]]) / w, Q / w, R / w)
    scale = np.max(np.abs(S_c))
    ripple, offset = [], []
    for a in (0.0, 2e-3, 1e-3):
        res = periodic_lqr(*_pivot_pendulum(a, w), Q / w, R / w, n_cells=512)
        ripple.append(np.max(np.abs(res.P - S_c)) / scale)
        offset.append(np.max(np.abs(res.P.mean(axis=0) - S_c)) / scale)
    assert ripple[0] < 1e-10
    assert 0.45 < ripple[2] / ripple[1] < 0.55, ripple
    assert 0.2 < offset[2] / offset[1] < 0.3, offset
