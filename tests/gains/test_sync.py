"""n(theta) of (19), b(theta), and Theorem 1's key step on the linear system."""
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gains.design import DesignConfig, _closed_loop_sync, design
from gains.sync import SyncDesignError
from gains.transverse import TransverseModel


def test_b_positive_at_paper_weights(default_design):
    b = default_design.sync.b
    assert np.all(b > 0)
    assert 8 < b.min() < 15 and 120 < b.max() < 180        # the issue: roughly 11 to 150
    assert default_design.sync.sup_inv_b == pytest.approx(1 / b.min())


def test_n_solves_19_and_is_periodic(default_design):
    d = default_design
    tm = TransverseModel(d.orbit)
    A1, A2 = _closed_loop_sync(tm, d.lqr, np.diag(d.config.Q), d.config.R)
    N = d.theta.size
    j0, j1 = 100, 100 + N // 8
    # integrate (19) backward (its stable direction) over 1/8 period and compare
    rhs = lambda th, n: -A1(np.array([th]))[0].T @ n - A2(np.array([th]))[0]
    sol = solve_ivp(rhs, (d.theta[j1], d.theta[j0]), d.sync.n[j1], method="DOP853",
                    rtol=1e-12, atol=1e-14)
    scale = np.max(np.abs(d.sync.n))
    assert np.max(np.abs(sol.y[:, -1] - d.sync.n[j0])) <= 1e-8 * scale
    # periodic: integrating the last cells back to theta = 2 pi - ... continues into node 0
    sol2 = solve_ivp(rhs, (2 * np.pi, d.theta[N - 64]), d.sync.n[0], method="DOP853",
                     rtol=1e-12, atol=1e-14)
    assert np.max(np.abs(sol2.y[:, -1] - d.sync.n[N - 64])) <= 1e-8 * scale


def test_sliding_variable_obeys_theorem_1(default_design):
    """On the linear system (18), ds/dtheta = b(theta) w_sync for s = n^T xi + h."""
    d = default_design
    tm = TransverseModel(d.orbit)
    A1, A2 = _closed_loop_sync(tm, d.lqr, np.diag(d.config.Q), d.config.R)
    interp = lambda arr, th: np.array([np.interp(th % (2 * np.pi), np.append(d.theta, 2 * np.pi),
                                                 np.append(arr[:, i], arr[0, i])) for i in range(arr.shape[1])])
    w = lambda th: 0.003 * np.sin(3 * th) + 0.002      # any input
    n_of = lambda th: interp(d.sync.n, th)

    def rhs(th, z):
        xi = z[:3]
        M = tm.matrices([th])
        ww = w(th)
        return np.concatenate([A1(np.array([th]))[0] @ xi + M.B_xi[0] * ww,
                               [A2(np.array([th]))[0] @ xi + M.B_h[0] * ww]])

    z0 = np.array([0.01, -0.02, 0.01, 0.5])
    ths = np.linspace(0, 2 * np.pi, 9)
    sol = solve_ivp(rhs, (0, 2 * np.pi), z0, t_eval=ths, method="DOP853", rtol=1e-9, atol=1e-12)
    s = np.array([n_of(t) @ sol.y[:3, i] + sol.y[3, i] for i, t in enumerate(ths)])
    b_of = lambda th: np.interp(th, np.append(d.theta, 2 * np.pi), np.append(d.sync.b, d.sync.b[0]))
    fine = np.linspace(0, 2 * np.pi, 20001)
    integrand = b_of(fine) * w(fine)
    expected = np.array([np.trapezoid(integrand[fine <= t], fine[fine <= t]) for t in ths])
    assert np.max(np.abs((s - s[0]) - expected)) < 2e-4 * np.max(np.abs(expected))


def test_b_sign_change_refused():
    with pytest.raises(SyncDesignError, match="changes sign"):
        design(config=DesignConfig(R=2e5))
