"""A fast scalar evaluation of the Butterfly right-hand side for time stepping.

Same model as `gains.models.butterfly` (that class stays the reference). The centre path's
r, r', r'' come from a cubic-Hermite table on [0, pi) (r is pi-periodic) built from the
exact series with exact derivatives, so the interpolation error is ~1e-14 m; everything
else is plain float arithmetic, a few microseconds per call in CPython.

Optional generalised friction forces on both joints (viscous + smoothed Coulomb) are part
of the right-hand side so the simulator can model unmodelled dissipation.
"""
from __future__ import annotations

import math

import numpy as np

from gains.models.butterfly import Butterfly

PI = math.pi
# module-level names for the innermost call (one global load instead of two lookups)
_sqrt, _sin, _cos, _tanh = math.sqrt, math.sin, math.cos, math.tanh


#: (centre-path coefficients, table_points) -> the Hermite table of `_hermite_table`; every
#: model of one path shares it (the plant and the estimator's model, each run of a matrix
#: worker: building it took ~20 ms, 3-7 % of a 20-40 s simulated run)
_TABLES: dict = {}


def _hermite_table(path, n: int) -> list:
    """The cubic Hermite pieces of r, r', r'' on [0, pi) in n intervals, in power form for
    Horner: n rows of 12 floats, per quantity j in (r, r', r'') coefficients c0..c3 of the
    offset f in [0, 1) within the interval. Read-only (shared between models)."""
    key = (tuple(path.coeffs_m), n)
    table = _TABLES.get(key)
    if table is None:
        h = PI / n
        phi = np.arange(n + 1) * h
        d = path.derivs(phi, 3)
        y0, y1 = d[:3, :-1], d[:3, 1:]
        m0, m1 = d[1:4, :-1] * h, d[1:4, 1:] * h
        c = np.stack([y0, m0, 3 * (y1 - y0) - 2 * m0 - m1, 2 * (y0 - y1) + m0 + m1], axis=-1)
        table = _TABLES[key] = np.transpose(c, (1, 0, 2)).reshape(n, 12).tolist()
        if len(_TABLES) > 8:                  # a few paths at most in one process
            del _TABLES[next(iter(_TABLES))]
    return table


class FastButterfly:
    """Scalar x' = f(x) + g(x) u (+ friction) for a `Butterfly` model.

    Friction (all default 0): viscous_nms[i] * qd_i + coulomb_nm[i] * tanh(qd_i / v0)
    opposing joint i's relative velocity (0: frame, 1: ball on the frame).
    """

    def __init__(self, model: Butterfly, table_points: int = 4096,
                 viscous_nms=(0.0, 0.0), coulomb_nm=(0.0, 0.0), coulomb_v0_rad_s: float = 0.05):
        self.model = model
        n = table_points
        self._n = n
        self._scale = n / PI
        self._h = PI / n
        self._c = _hermite_table(model.path, n)
        self.m, self.Jf, self.Jb, self.Rb = model.m, model.Jf, model.Jb, model.Rb
        self.mb, self.mg, self.grav = model.mb, model.m * model.grav, model.grav
        self.bv = tuple(float(v) for v in viscous_nms)
        self.cc = tuple(float(v) for v in coulomb_nm)
        self.v0 = float(coulomb_v0_rad_s)
        self.friction = any(self.bv) or any(self.cc)
        self._J0 = self.Jf + self.Jb
        self._Jb_Rb = self.Jb / self.Rb
        # accel's constants in one tuple: one attribute load and an unpack per call, not
        # a dozen attribute lookups (the simulator calls accel ~6 times per tick)
        self._consts = (self._scale, self._n, self._c, self.m, self._Jb_Rb, self.mb, self.mg,
                        self._J0, self.friction)
        self._fr = (self.v0, self.bv[0], self.cc[0], self.bv[1], self.cc[1])

    def path(self, ph: float):
        """(r, r', r'') at ph (float), cubic Hermite interpolation of the exact table."""
        s = (ph % PI) * self._scale
        k = int(s)
        if k >= self._n:
            k = self._n - 1
        f = s - k
        a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3 = self._c[k]
        return (a0 + f * (a1 + f * (a2 + f * a3)),
                b0 + f * (b1 + f * (b2 + f * b3)),
                c0 + f * (c1 + f * (c2 + f * c3)))

    def accel(self, th: float, ph: float, dth: float, dph: float, u: float):
        """(ddvartheta, ddvarphi) at the state, torque u (N*m)."""
        # the centre path, inlined (this is the simulator's innermost call)
        scale, n, table, m, Jb_Rb, mb, mg, J0, friction = self._consts
        sk = (ph % PI) * scale
        k = int(sk)
        if k >= n:
            k = n - 1
        f = sk - k
        a0, a1, a2, a3, b0, b1, b2, b3, c0, c1, c2, c3 = table[k]
        r = a0 + f * (a1 + f * (a2 + f * a3))
        r1 = b0 + f * (b1 + f * (b2 + f * b3))
        r2 = c0 + f * (c1 + f * (c2 + f * c3))
        s1 = _sqrt(r * r + r1 * r1)
        s2 = (r * r1 + r1 * r2) / s1
        mrr = m * r * r
        M11 = J0 + mrr
        M12 = -mrr - Jb_Rb * s1
        M22 = mb * s1 * s1
        a11 = 2.0 * m * r * r1
        a12 = -a11 - Jb_Rb * s2
        a22 = 2.0 * mb * s1 * s2
        d = ph - th
        sn, cs = _sin(d), _cos(d)
        n1 = a11 * dth * dph + a12 * dph * dph + mg * r * sn
        n2 = -0.5 * a11 * dth * dth + 0.5 * a22 * dph * dph + mg * (r1 * cs - r * sn)
        if friction:
            v0, bv0, cc0, bv1, cc1 = self._fr
            n1 += bv0 * dth + cc0 * _tanh(dth / v0)
            n2 += bv1 * dph + cc1 * _tanh(dph / v0)
        det = M11 * M22 - M12 * M12
        e1 = u - n1
        return (M22 * e1 + M12 * n2) / det, (-M12 * e1 - M11 * n2) / det

    def input_gain(self, ph: float) -> tuple[float, float]:
        """d(ddvartheta, ddvarphi)/du at ball angle ph: the accelerations per N*m of motor
        torque (1/(kg*m^2)); the inverse mass matrix's first column, independent of velocity."""
        # path(ph)'s r and r' inlined (the estimator's torque observer calls this every tick)
        scale, n, table, m, Jb_Rb, mb, _, J0, _ = self._consts
        sk = (ph % PI) * scale
        k = int(sk)
        if k >= n:
            k = n - 1
        f = sk - k
        a0, a1, a2, a3, b0, b1, b2, b3 = table[k][:8]
        r = a0 + f * (a1 + f * (a2 + f * a3))
        r1 = b0 + f * (b1 + f * (b2 + f * b3))
        s1 = _sqrt(r * r + r1 * r1)
        mrr = m * r * r
        M11, M12, M22 = J0 + mrr, -mrr - Jb_Rb * s1, mb * s1 * s1
        det = M11 * M22 - M12 * M12
        return M22 / det, -M12 / det

    def rk4(self, x, u: float, dt: float):
        """One classical RK4 step of length dt with u held; x a 4-sequence -> list."""
        th, ph, dth, dph = x
        acc = self.accel
        a1, b1 = acc(th, ph, dth, dph, u)
        h2 = 0.5 * dt
        # the stages' velocities, each computed once and reused (the same values as spelt
        # out in every place they appear: the same operations on the same operands)
        v2, w2 = dth + h2 * a1, dph + h2 * b1
        a2, b2 = acc(th + h2 * dth, ph + h2 * dph, v2, w2, u)
        v3, w3 = dth + h2 * a2, dph + h2 * b2
        a3, b3 = acc(th + h2 * v2, ph + h2 * w2, v3, w3, u)
        v4, w4 = dth + dt * a3, dph + dt * b3
        a4, b4 = acc(th + dt * v3, ph + dt * w3, v4, w4, u)
        self.last_stage_acc = (a4, b4)
        s = dt / 6.0
        return [th + s * (dth + 2 * v2 + 2 * v3 + v4),
                ph + s * (dph + 2 * w2 + 2 * w3 + w4),
                dth + s * (a1 + 2 * a2 + 2 * a3 + a4),
                dph + s * (b1 + 2 * b2 + 2 * b3 + b4)]

    def heun(self, x, u: float, dt: float):
        """One 2nd-order (Heun) step; cheaper, for the estimator's prediction."""
        th, ph, dth, dph = x
        a1, b1 = self.accel(th, ph, dth, dph, u)
        pth, pph, pdth, pdph = th + dt * dth, ph + dt * dph, dth + dt * a1, dph + dt * b1
        a2, b2 = self.accel(pth, pph, pdth, pdph, u)
        h = 0.5 * dt
        return [th + h * (dth + pdth), ph + h * (dph + pdph), dth + h * (a1 + a2), dph + h * (b1 + b2)]


def normal_force(fm: FastButterfly, th, ph, dth, dph, ddth, ddph) -> float:
    """Rim reaction on the ball along the centre path's outward normal (scalar), N."""
    r, r1, r2 = fm.path(ph)
    sp, cp = _sin(ph), _cos(ph)
    e0, e1, de0, de1 = sp, cp, cp, -sp
    rho0, rho1_ = r * e0, r * e1
    t0, t1 = r1 * e0 + r * de0, r1 * e1 + r * de1            # rho'
    rr, r1x2 = r2 - r, 2 * r1            # (each computed once: the same values as inline)
    q0, q1 = rr * e0 + r1x2 * de0, rr * e1 + r1x2 * de1       # rho''
    c2 = 2 * dth * dph
    acc0 = -rho0 * dth * dth - rho1_ * ddth - c2 * t1 + q0 * dph * dph + t0 * ddph
    acc1 = -rho1_ * dth * dth + rho0 * ddth + c2 * t0 + q1 * dph * dph + t1 * ddph
    g = fm.grav
    gx, gy = g * _sin(th), g * _cos(th)
    nrm = math.hypot(t0, t1)
    n0, n1 = t1 / nrm, -t0 / nrm
    if n0 * rho0 + n1 * rho1_ < 0:
        n0, n1 = -n0, -n1
    return fm.m * ((acc0 + gx) * n0 + (acc1 + gy) * n1)
