"""The reference orbit: period, spec cross-checks, full-model integration, refusals."""
import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from gains.orbit import Constraint, OrbitError, OrbitSpec, build_orbit, period_for_dvarphi0


@pytest.fixture(scope="module")
def orbit(model):
    return build_orbit(model)


def test_lab_reference_orbit_period(model):
    # the spec: dvarphi(0) = 1 rad/s gives T = 4.613 s (the lab's reference orbit)
    assert period_for_dvarphi0(model, 1.0) == pytest.approx(4.613, abs=5e-4)


def test_requested_period_found(orbit):
    assert orbit.period_s == pytest.approx(4.77, abs=1e-10)
    assert 0.8 < orbit.dtheta_dt.min() and orbit.dtheta_dt.max() < 1.8   # spec: ~0.83-1.76
    assert np.max(np.abs(orbit.u_star)) < 0.1
    assert np.all(np.diff(orbit.t_star) > 0) and orbit.t_star[0] == 0.0


def test_interpolation_is_periodic_and_consistent(orbit):
    th = np.linspace(-7, 14, 50)
    a, b = orbit.at(th), orbit.at(th + 2 * math.pi)
    assert np.allclose(a["x"], b["x"], atol=1e-12)
    node = orbit.at(orbit.theta[::97])
    assert np.allclose(node["t"], orbit.t_star[::97], atol=1e-12)
    # dt*/dtheta = 1 / dtheta*/dt
    h = 1e-5
    th = np.array([0.3, 2.0, 5.0])
    dt = (orbit.at(th + h)["t"] - orbit.at(th - h)["t"]) / (2 * h)
    assert np.allclose(dt, 1 / orbit.at(th)["dtheta_dt"], rtol=1e-7)


def _constraint_keeping_rhs(model, orbit, kp=400.0, kd=40.0):
    con = Constraint(model, orbit.spec.c1, orbit.spec.c2)

    def rhs(t, x):
        th, th1, th2 = (float(v) for v in con.eval(np.array(x[1])))
        a0 = model.rhs(x, 0.0)[2:]
        g = model.g(x)[2:]
        e, de = x[0] - th, x[2] - th1 * x[3]
        # computed torque: e'' = -kp e - kd e'  on top of the feedforward's role
        num = -kp * e - kd * de - (a0[0] - th1 * a0[1] - th2 * x[3] ** 2)
        u = num / (g[0] - th1 * g[1])
        return model.rhs(x, u)

    return rhs


def test_full_model_reproduces_period(model, orbit):
    x0 = orbit.x_star[0].copy()
    ev = lambda t, x: x[1] - 2 * math.pi
    ev.terminal, ev.direction = True, 1
    sol = solve_ivp(_constraint_keeping_rhs(model, orbit), (0, 10), x0, method="DOP853",
                    rtol=1e-11, atol=1e-12, events=ev)
    assert sol.t_events[0].size == 1
    assert abs(sol.t_events[0][0] - orbit.period_s) <= 1e-3


def test_feedforward_alone_follows_orbit_briefly(model, orbit):
    """u*(theta) alone keeps x on x*(t) for a while (the orbit is a solution of the model)."""
    sol = solve_ivp(lambda t, x: model.rhs(x, float(orbit.at(np.array(x[1]))["u"])), (0, 1.0),
                    orbit.x_star[0], method="DOP853", rtol=1e-12, atol=1e-13, dense_output=True)
    t = np.linspace(0, 1.0, 11)
    xs, _ = orbit.state_at_time(t)
    assert np.max(np.abs(sol.sol(t).T - xs)) < 1e-6


def test_unreachable_period_refused_with_range(model):
    with pytest.raises(OrbitError, match=r"reachable range is .* s < T < .* s"):
        build_orbit(model, OrbitSpec(period_s=30.0))
    with pytest.raises(OrbitError, match="reachable"):
        build_orbit(model, OrbitSpec(period_s=0.5))


def test_singular_constraint_refused(model):
    # a constraint that over-rotates the frame makes alpha = M12 Theta' + M22 vanish
    with pytest.raises(OrbitError, match="singular constraint|no family"):
        build_orbit(model, OrbitSpec(c1=0.0, c2=0.9))


@pytest.mark.parametrize("bad", [dict(period_s=-1.0), dict(period_s=float("nan")), dict(grid=100)])
def test_bad_spec_refused(bad):
    with pytest.raises(ValueError):
        OrbitSpec(**bad)
