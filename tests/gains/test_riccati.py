"""Periodic Riccati solvers against closed-form answers, and on the Butterfly design."""

import numpy as np
import pytest
from scipy.linalg import expm, solve_continuous_are, solve_continuous_lyapunov

from gains.riccati import RiccatiError, controllability_gramian, periodic_lqr

A0 = np.array([[0.0, 1.0], [2.0, -0.5]])
B0 = np.array([0.0, 1.0])
Q0 = np.diag([3.0, 1.0])
R0 = np.array([[0.5]])
const = lambda M: (lambda th: np.broadcast_to(M, (len(th),) + M.shape))


@pytest.mark.parametrize("method", ["schur", "sweep"])
def test_lti_posed_as_periodic_matches_care(method):
    P = solve_continuous_are(A0, B0[:, None], Q0, R0)
    res = periodic_lqr(const(A0), const(B0), Q0, R0, n_cells=128, method=method)
    assert np.max(np.abs(res.P - P)) <= 1e-10 * np.max(np.abs(P))
    K = -np.linalg.solve(R0, B0[None, :] @ P)
    assert np.allclose(res.K[0], K, rtol=1e-10)
    lam = np.linalg.eigvals(A0 + B0[:, None] @ K)
    assert np.allclose(np.sort(np.abs(res.floquet)), np.sort(np.abs(np.exp(2 * np.pi * lam))), rtol=1e-8)


def _exact_periodic_problem():
    A = lambda th: np.stack([np.stack([np.zeros_like(th), np.ones_like(th)], -1),
                             np.stack([-1 - 0.3 * np.sin(th), -0.2 + 0 * th], -1)], -2)
    B = lambda th: np.stack([np.zeros_like(th), 1 + 0.2 * np.cos(th)], -1)
    P = lambda th: np.stack([np.stack([3 + 0.5 * np.sin(th), 0.5 + 0.1 * np.cos(th)], -1),
                             np.stack([0.5 + 0.1 * np.cos(th), 2 + 0.3 * np.cos(th)], -1)], -2)
    dP = lambda th: np.stack([np.stack([0.5 * np.cos(th), -0.1 * np.sin(th)], -1),
                              np.stack([-0.1 * np.sin(th), -0.3 * np.sin(th)], -1)], -2)

    def Q(th):
        a, b, p = A(th), B(th)[..., None], P(th)
        pb = p @ b
        return -(dP(th) + np.swapaxes(a, -1, -2) @ p + p @ a - pb @ np.swapaxes(pb, -1, -2))
    return A, B, P, Q


@pytest.mark.parametrize("method", ["schur", "sweep"])
def test_known_exact_periodic_solution(method):
    A, B, P, Q = _exact_periodic_problem()
    th = np.linspace(0, 2 * np.pi, 400)
    assert np.min(np.linalg.eigvalsh(Q(th))) > 0          # precondition: Q(theta) > 0
    res = periodic_lqr(A, B, Q(np.array([0.0]))[0], np.array([[1.0]]), n_cells=512,
                       method=method, Q_of=Q)
    assert np.max(np.abs(res.P - P(res.theta))) <= 1e-8 * 3.5
    assert res.floquet_abs_max < 1


def test_methods_agree_on_butterfly(default_design):
    assert default_design.riccati_methods_rel_diff <= 1e-6
    assert default_design.lqr.floquet_abs_max < 1
    assert default_design.lqr_extended.floquet_abs_max < 1


def test_floquet_from_independent_integration(default_design):
    """Closed-loop monodromy by a tight ODE integration of A + B K matches the design's."""
    from scipy.integrate import solve_ivp
    from gains.design import _closed_loop_sync
    from gains.transverse import TransverseModel
    d = default_design
    A1, _ = _closed_loop_sync(TransverseModel(d.orbit), d.lqr, np.diag(d.config.Q), d.config.R)
    sol = solve_ivp(lambda th, z: (A1(np.array([th]))[0] @ z.reshape(3, 3)).ravel(), (0, 2 * np.pi),
                    np.eye(3).ravel(), method="DOP853", rtol=1e-10, atol=1e-22)
    mult = np.sort(np.abs(np.linalg.eigvals(sol.y[:, -1].reshape(3, 3))))
    assert np.allclose(mult, np.sort(np.abs(d.lqr.floquet)), rtol=1e-4)


def test_bad_weights_refused():
    with pytest.raises(RiccatiError, match="R must be"):
        periodic_lqr(const(A0), const(B0), Q0, np.array([[0.0]]), n_cells=64)
    with pytest.raises(RiccatiError, match="Q must be"):
        periodic_lqr(const(A0), const(B0), np.diag([-1.0, 1.0]), R0, n_cells=64)


def test_uncontrollable_unstable_refused():
    A = np.array([[1.0, 0.0], [0.0, -1.0]])
    B = np.array([0.0, 1.0])                # the unstable mode is not reachable
    with pytest.raises(RiccatiError):
        periodic_lqr(const(A), const(B), np.eye(2), np.array([[1.0]]), n_cells=64)


def test_gramian_lti_closed_form():
    A = np.array([[0.0, 1.0], [-2.0, -0.5]])
    B = np.array([0.0, 1.0])
    W, eig = controllability_gramian(const(A), const(B), n_cells=256)
    T = 2 * np.pi
    Winf = solve_continuous_lyapunov(A, -np.outer(B, B))
    E = expm(A * T)
    assert np.allclose(W, Winf - E @ Winf @ E.T, atol=1e-9)
    assert np.allclose(eig, np.linalg.eigvalsh(W), rtol=1e-8)


def test_butterfly_gramian_positive_and_grid_independent(default_design):
    from gains.transverse import TransverseModel
    tm = TransverseModel(default_design.orbit)
    _, e1 = controllability_gramian(lambda s: tm.matrices(s).A_xi, lambda s: tm.matrices(s).B_xi, n_cells=1024)
    assert e1[0] > 0
    assert e1[0] == pytest.approx(default_design.gramian_min_eig, rel=1e-3)
