"""Extended transverse linearization (16) against central differences of (15)."""
import numpy as np
import pytest

from gains.orbit import build_orbit
from gains.transverse import TransverseModel


@pytest.fixture(scope="module")
def tm(model):
    return TransverseModel(build_orbit(model))


THETAS = [0.0, 0.5, 1.3, 2.2, 3.1, 4.0, 5.5, 6.2]


def test_orbit_is_a_solution_of_15(tm):
    for th in THETAS:
        assert np.max(np.abs(tm.rhs(np.zeros(3), th, 0.0))) < 1e-12


@pytest.mark.parametrize("th", THETAS)
def test_matrices_match_central_differences(tm, th):
    M = tm.matrices([th])
    h = 1e-6
    fd = np.stack([(tm.rhs(h * e, th, 0.0) - tm.rhs(-h * e, th, 0.0)) / (2 * h) for e in np.eye(3)], 1)
    fw = (tm.rhs(np.zeros(3), th, h) - tm.rhs(np.zeros(3), th, -h)) / (2 * h)
    rel = lambda a, b: np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300)
    assert rel(M.A_xi[0], fd[:3]) <= 1e-6
    assert rel(M.B_xi[0], fw[:3]) <= 1e-6
    assert rel(M.A_h[0], fd[3]) <= 1e-6
    assert abs(M.B_h[0] - fw[3]) <= 1e-6 * max(1.0, np.max(np.abs(fw[:3])))


def test_matrices_periodic(tm):
    a, b = tm.matrices([0.7]), tm.matrices([0.7 + 2 * np.pi])
    assert np.allclose(a.A_xi, b.A_xi, rtol=1e-12) and np.allclose(a.B_xi, b.B_xi, rtol=1e-12)


def test_xi_of_state(tm):
    ev = tm.orbit.at(np.array([1.0]))
    x = ev["x"][0] + np.array([0.01, 0.0, -0.02, 0.03])
    assert np.allclose(tm.xi_of(x), [0.01, -0.02, 0.03], atol=1e-12)
    x2 = x + np.array([2 * np.pi, 2 * np.pi, 0, 0])    # one period later: same xi
    assert np.allclose(tm.xi_of(x2), [0.01, -0.02, 0.03], atol=1e-9)
