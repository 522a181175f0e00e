"""A fast scalar evaluation of the Butterfly right-hand side for time stepping.

Same model as `gains.models.butterfly` (that class stays the reference). The centre path's
r, r', r'' come from a cubic-Hermite table on [0, pi) (r is pi-periodic) built from the
exact series with exact derivatives, so the interpolation error is ~1e-14 m; everything
else is plain float arithmetic, compiled: the numerics are the numba kernels of
`gains.models.butterfly_kernels` (~1 us a call from Python: one RK4 step, a whole plant
step, a Heun prediction), this class packs their constants and keeps the Python interface.

Optional generalised friction forces on both joints (viscous + smoothed Coulomb) are part
of the right-hand side so the simulator can model unmodelled dissipation.
"""
from __future__ import annotations

import math

import numpy as np

from gains.models.butterfly import Butterfly

PI = math.pi


#: (centre-path coefficients, table_points) -> the Hermite table of `_hermite_table`; every
#: model of one path shares it (the plant and the estimator's model, each run of a matrix
#: worker: building it took ~20 ms, 3-7 % of a 20-40 s simulated run)
_TABLES: dict = {}


def _hermite_table(path, n: int) -> np.ndarray:
    """The cubic Hermite pieces of r, r', r'' on [0, pi) in n intervals, in power form for
    Horner: an (n, 12) float64 array, per quantity j in (r, r', r'') coefficients c0..c3 of
    the offset f in [0, 1) within the interval. Read-only (shared between models)."""
    key = (tuple(path.coeffs_m), n)
    table = _TABLES.get(key)
    if table is None:
        h = PI / n
        phi = np.arange(n + 1) * h
        d = path.derivs(phi, 3)
        y0, y1 = d[:3, :-1], d[:3, 1:]
        m0, m1 = d[1:4, :-1] * h, d[1:4, 1:] * h
        c = np.stack([y0, m0, 3 * (y1 - y0) - 2 * m0 - m1, 2 * (y0 - y1) + m0 + m1], axis=-1)
        table = _TABLES[key] = np.ascontiguousarray(np.transpose(c, (1, 0, 2)).reshape(n, 12))
        table.flags.writeable = False
        if len(_TABLES) > 8:                  # a few paths at most in one process
            del _TABLES[next(iter(_TABLES))]
    return table


class FastButterfly:
    """Scalar x' = f(x) + g(x) u (+ friction) for a `Butterfly` model.

    Friction (all default 0): viscous_nms[i] * qd_i + coulomb_nm[i] * tanh(qd_i / v0)
    opposing joint i's relative velocity (0: frame, 1: ball on the frame).
    States are 4-sequences (vartheta, varphi, dvartheta, dvarphi); results lists/tuples of
    floats. `P` and `T` are the kernels' constants and table (`butterfly_kernels`).
    """

    def __init__(self, model: Butterfly, table_points: int = 4096,
                 viscous_nms=(0.0, 0.0), coulomb_nm=(0.0, 0.0), coulomb_v0_rad_s: float = 0.05):
        # imported here: numba (~0.3 s) only in processes that step a model; the kernels
        # loaded now (~0.3 s, once per process), not at a control loop's first tick
        from gains.models import butterfly_kernels as K
        K.warm()
        self.model = model
        self._n = n = table_points
        self.m, self.Jf, self.Jb, self.Rb = model.m, model.Jf, model.Jb, model.Rb
        self.mb, self.mg, self.grav = model.mb, model.m * model.grav, model.grav
        self.bv = tuple(float(v) for v in viscous_nms)
        self.cc = tuple(float(v) for v in coulomb_nm)
        self.v0 = float(coulomb_v0_rad_s)
        self.friction = any(self.bv) or any(self.cc)
        self.T = _hermite_table(model.path, n)
        self.P = K.pack(n / PI, n, self.m, self.Jb / self.Rb, self.mb, self.mg, self.Jf + self.Jb,
                        self.friction, self.v0, self.bv, self.cc, self.grav)
        self.K = K
        self.last_stage_acc = (math.nan, math.nan)

    def path(self, ph: float):
        """(r, r', r'') at ph (float), cubic Hermite interpolation of the exact table."""
        return self.K.path(self.P, self.T, ph)

    def accel(self, th: float, ph: float, dth: float, dph: float, u: float):
        """(ddvartheta, ddvarphi) at the state, torque u (N*m)."""
        return self.K.accel(self.P, self.T, th, ph, dth, dph, u)

    def input_gain(self, ph: float) -> tuple[float, float]:
        """d(ddvartheta, ddvarphi)/du at ball angle ph: the accelerations per N*m of motor
        torque (1/(kg*m^2)); the inverse mass matrix's first column, independent of velocity."""
        return self.K.input_gain(self.P, self.T, ph)

    def rk4(self, x, u: float, dt: float):
        """One classical RK4 step of length dt with u held; x a 4-sequence -> list. Sets
        `last_stage_acc` (the last stage's accelerations: the acceleration at the end)."""
        th, ph, dth, dph, a4, b4 = self.K.rk4(self.P, self.T, x[0], x[1], x[2], x[3], u, dt)
        self.last_stage_acc = (a4, b4)
        return [th, ph, dth, dph]

    def heun(self, x, u: float, dt: float):
        """One 2nd-order (Heun) step; cheaper, for the estimator's prediction -> list."""
        return list(self.K.heun(self.P, self.T, x[0], x[1], x[2], x[3], u, dt))


def normal_force(fm: FastButterfly, th, ph, dth, dph, ddth, ddph) -> float:
    """Rim reaction on the ball along the centre path's outward normal (scalar), N."""
    return fm.K.normal_force(fm.P, fm.T, th, ph, dth, dph, ddth, ddph)
