"""The compiled dynamics kernels (gains.models.butterfly_kernels): bit for bit the interpreted
Python they are compiled from, and the reference model's dynamics to tolerance."""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from gains.models import butterfly_kernels as K
from gains.models.butterfly import Butterfly, ButterflyParams
from gains.models.butterfly_fast import FastButterfly

N_STATES = 10_000


def _models():
    m = Butterfly(ButterflyParams())
    return {"ideal": FastButterfly(m),
            "friction": FastButterfly(m, viscous_nms=(2e-4, 1e-7), coulomb_nm=(2.2e-3, 5e-7))}


def _samples(n=N_STATES, seed=3):
    """n random states over many turns and fast motions, torques, step lengths, substeps."""
    rng = np.random.default_rng(seed)
    x = np.column_stack([rng.uniform(-60, 60, n), rng.uniform(-60, 60, n),
                         rng.uniform(-25, 25, n), rng.uniform(-25, 25, n)])
    x[: n // 10, 3] = rng.uniform(-1e-3, 1e-3, n // 10)      # near the ball's stall (tanh's knee)
    return x.tolist(), rng.uniform(-0.3, 0.3, n).tolist(), rng.uniform(1e-5, 2.5e-3, n).tolist(), \
        rng.integers(1, 4, n).tolist()


def _evaluate(fm, n_steps: int) -> dict:
    """Every kernel on the samples (compiled or not: whatever K's functions are here): the
    right-hand side, RK4 step and normal force on all N_STATES, the multi-step kernels on
    the first n_steps (each is a few RK4/Heun steps of the same right-hand side)."""
    P, T = fm.P, fm.T
    xs, us, dts, ns = _samples()
    out = {k: [] for k in ("path", "accel", "gain", "rk4", "force", "heun", "plant", "held")}
    for i, ((th, ph, dth, dph), u, dt, n) in enumerate(zip(xs, us, dts, ns)):
        out["path"].append(K.path(P, T, ph))
        out["accel"].append(K.accel(P, T, th, ph, dth, dph, u))
        out["gain"].append(K.input_gain(P, T, ph))
        out["rk4"].append(K.rk4(P, T, th, ph, dth, dph, u, dt))
        out["force"].append((K.normal_force(P, T, th, ph, dth, dph, u * 10, dt * 1e3),))
        if i < n_steps:
            out["heun"].append(K.heun_steps(P, T, th, ph, dth, dph, u, dt * n, dt))
            out["plant"].append(K.plant_step(P, T, th, ph, dth, dph, u, dt * n, dt, False, 0.0))
            out["held"].append(K.plant_step(P, T, th, ph, dth, dph, u, dt, dt, True, 0.25))
    return {k: [[float(v) for v in row] for row in rows] for k, rows in out.items()}


#: per model, how many samples the multi-step kernels see
STEPS = {"ideal": 1000, "friction": 3000}


def _dump_interpreted() -> None:
    """Run in a child with NUMBA_DISABLE_JIT=1: the kernels as plain Python, as JSON (floats
    survive JSON exactly: repr round-trips)."""
    print(json.dumps({name: _evaluate(fm, STEPS[name]) for name, fm in _models().items()}))


def test_the_compiled_kernels_are_bit_identical_to_the_interpreted_python():
    env = dict(os.environ, NUMBA_DISABLE_JIT="1")
    out = subprocess.run([sys.executable, __file__], env=env, capture_output=True, text=True, check=True)
    interpreted = json.loads(out.stdout)
    for name, fm in _models().items():
        compiled = _evaluate(fm, STEPS[name])
        for kernel, rows in compiled.items():
            assert rows == interpreted[name][kernel], f"{name}: {kernel} differs from its Python"
    assert any(not row[4] for row in compiled["plant"]) is False    # the samples stay finite


def test_each_kernel_equals_its_py_func_exactly():
    fm = _models()["friction"]
    P, T = fm.P, fm.T
    xs, us, dts, ns = _samples(2000, seed=5)
    for (th, ph, dth, dph), u, dt, n in zip(xs, us, dts, ns):
        args = (P, T, th, ph, dth, dph, u)
        assert K.accel(*args) == K.accel.py_func(*args)
        assert K.rk4(*args, dt) == K.rk4.py_func(*args, dt)
        assert K.heun_steps(*args, dt * n, dt) == K.heun_steps.py_func(*args, dt * n, dt)
        assert K.plant_step(*args, dt * n, dt, False, 0.0) == K.plant_step.py_func(*args, dt * n, dt, False, 0.0)
        assert K.substeps(dt * n, dt) == K.substeps.py_func(dt * n, dt)
        assert K.input_gain(P, T, ph) == K.input_gain.py_func(P, T, ph)


def test_hypot_is_pythons_correctly_rounded_one():
    rng = np.random.default_rng(11)
    a = (rng.uniform(-1, 1, 100_000) * 10.0 ** rng.uniform(-4, 1, 100_000)).tolist()
    b = (rng.uniform(-1, 1, 100_000) * 10.0 ** rng.uniform(-4, 1, 100_000)).tolist()
    assert all(K.hypot(x, y) == math.hypot(x, y) for x, y in zip(a, b))
    assert K.hypot(3.0, 4.0) == 5.0 and K.hypot(0.0, 0.5) == 0.5


def test_the_kernels_match_the_reference_model():
    model = Butterfly(ButterflyParams())
    fm = FastButterfly(model)
    xs, us, _, _ = _samples(300, seed=9)
    for x, u in zip(xs, us):
        ref = model.rhs(np.array(x), u)
        np.testing.assert_allclose(fm.accel(*x, u), ref[2:], rtol=1e-9, atol=1e-9)
        qdd = ref[2:]
        np.testing.assert_allclose(fm.K.normal_force(fm.P, fm.T, *x, *qdd),
                                   model.normal_force_vec(*x, *qdd), rtol=1e-7, atol=1e-9)
        g = model.g(np.array(x))
        np.testing.assert_allclose(fm.input_gain(x[1]), g[2:], rtol=1e-9)


def test_a_non_finite_state_is_reported_not_read_out_of_the_table():
    fm = _models()["ideal"]
    th, ph, dth, dph, finite, force = K.plant_step(fm.P, fm.T, 0.0, math.nan, 1.0, 1.0, 0.0,
                                                   0.002, 0.002, False, 0.0)
    assert finite is False and math.isnan(force) and math.isnan(ph)
    assert not K.plant_step(fm.P, fm.T, 0.0, 0.3, 1.0, 1.0, math.inf, 0.002, 0.002, False, 0.0)[4]
    assert not K.plant_step(fm.P, fm.T, 0.0, 0.3, 1.0, 1.0, 0.0, math.nan, 0.002, False, 0.0)[4]


@pytest.mark.parametrize("held", [False, True])
def test_the_plant_step_is_substeps_of_rk4(held):
    fm = _models()["friction"]
    x, u, dt = [0.1, 0.7, 1.2, 2.9], 0.02, 0.003
    assert K.substeps(dt, 0.001) == (3, dt / 3) and K.substeps(1e-17, 0.002) == (1, 1e-17)
    h = dt / 3
    for _ in range(3):
        x = fm.rk4(x, u, h)
    a, b = fm.last_stage_acc
    if held:
        x = [x[0], 0.5, x[2], 0.0]
    got = K.plant_step(fm.P, fm.T, 0.1, 0.7, 1.2, 2.9, u, dt, 0.001, held, 0.5)
    assert list(got[:4]) == x and got[4] is True
    assert got[5] == fm.K.normal_force(fm.P, fm.T, *x, a, b)


if __name__ == "__main__":
    _dump_interpreted()
