"""Runs with the ball: the camera's geometry and the ball's rolling damping.

Geometry. The camera reports the ball centre p = (x, y) relative to where it takes the
pivot to be; the true pivot is at c, and the encoder reads vartheta - delta (its zero is
delta off the camera's vertical). Then varphi = vartheta_enc + delta + atan2(p - c) and
|p - c| = r(varphi), the centre path. `fit_geometry` finds (delta, c) by nonlinear least
squares on |p - c| - r(varphi) over every camera sample of every ball segment and reports
the path's residual (mm RMS). The pivot is only kept when the runs determine it (its
standard error below `PIVOT_STD_MAX_M`; a ball rolling in the top dip alone does not, a
run with the ball held while the frame turns does); else it stays at (0, 0) and delta is
fitted alone. Camera delay: where the frame turns (a held-ball chirp), the samples' times
are shifted by tau (the encoder read at t_c - tau) and tau fitted with the geometry; a
source that stamps samples at exposure (bfly telemetry) gives ~0, one that stamps them on
arrival (the lab's log: the first tick that shows a sample) its latency.

Rolling damping. Over each segment in which the ball rolls on the frame, the model's ball
equation (`ball_kernel`) driven by the measured frame motion (encoder + delta, smoothed)
is integrated from a fitted initial state and compared with the camera's varphi; the
ball's viscous b and Coulomb c (the joint friction b dvarphi + c tanh(dvarphi / v0) of the
simulated plant) are what makes the two agree (output error, least squares).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from gains.identify.frame import Estimate, IdentifyError, smooth, uniform_dt

PIVOT_STD_MAX_M = 5e-4
#: the camera delay is fitted only where the frame turns at least this fast (RMS at the
#: camera samples, rad/s) and kept only when its standard error is below DELAY_STD_MAX_S
DELAY_MIN_SPEED_RAD_S = 0.5
DELAY_STD_MAX_S = 2e-3
COULOMB_V0_RAD_S = 0.05
#: a segment whose ball moves less than this on the frame (rad) is not rolling (held)
ROLLING_MIN_RANGE_RAD = 0.1
ROLLING_MAX_S = 40.0
#: the rolling fit uses the first this much rolling in all (s): each segment adds its own
#: initial state to the output-error fit, and beyond a minute the damping's interval
#: hardly narrows while the cost grows with the square of the segments
ROLLING_TOTAL_S = 80.0


@dataclass(frozen=True)
class GeometryFit:
    """delta (rad), pivot c (m, m), the path residual (mm RMS) over n samples."""

    offset_rad: Estimate
    pivot_m: tuple[float, float]
    pivot_std_m: tuple[float, float]
    pivot_identified: bool
    path_rms_mm: float
    n_samples: int
    camera_delay_s: Estimate | None = None

    def as_dict(self) -> dict:
        return {"offset_rad": self.offset_rad.as_dict(), "pivot_m": list(self.pivot_m),
                "pivot_std_m": list(self.pivot_std_m), "pivot_identified": self.pivot_identified,
                "path_rms_mm": self.path_rms_mm, "n_samples": self.n_samples,
                "camera_delay_s": None if self.camera_delay_s is None else self.camera_delay_s.as_dict()}


@dataclass(frozen=True)
class RollingFit:
    viscous_ball_nms: Estimate
    coulomb_ball_nm: Estimate
    residual_rms_rad: float
    n_samples: int

    def as_dict(self) -> dict:
        return {"viscous_ball_nms": self.viscous_ball_nms.as_dict(),
                "coulomb_ball_nm": self.coulomb_ball_nm.as_dict(),
                "residual_rms_rad": self.residual_rms_rad, "n_samples": self.n_samples}


def _points(segs):
    """(vartheta_enc, x, y) of every camera sample with a position, each (k,)."""
    th, x, y, _ = _points_delayed(segs)
    return th, x, y


def _points_delayed(segs):
    """(vartheta_enc, x, y, th_at) as `_points`, th_at(tau): vartheta_enc at each sample's
    time minus tau (a camera whose samples are stamped tau after their exposure); and the
    frame's speed at the samples via th_at's attribute `speed`."""
    parts, xs, ys, sp = [], [], [], []
    for s in segs:
        ok = np.isfinite(s.cam_x_m) & np.isfinite(s.cam_y_m)
        parts.append((s.cam_t_s[ok], s.t_s, s.vartheta_rad))
        xs.append(s.cam_x_m[ok])
        ys.append(s.cam_y_m[ok])
        sp.append(np.interp(s.cam_t_s[ok], s.t_s, s.dvartheta_rad_s))

    def th_at(tau: float) -> np.ndarray:
        return np.concatenate([np.interp(tc - tau, t, th) for tc, t, th in parts])
    th_at.speed = np.concatenate(sp)
    return th_at(0.0), np.concatenate(xs), np.concatenate(ys), th_at


class TabulatedPath:
    """r(varphi) of a centre path from a table over one period (pi), linear interpolation:
    the exact 65-term series costs ~65 cosines a sample, the table one lookup (error below
    1e-8 m with n = 16384)."""

    def __init__(self, path, n: int = 16384):
        self.grid = np.linspace(0.0, math.pi, n + 1)
        self.table = path.r(self.grid)

    def r(self, phi):
        return np.interp(np.mod(phi, math.pi), self.grid, self.table)


def _geometry_residual(p, th, x, y, path, fit_pivot: bool):
    d, cx, cy = (p[0], p[1], p[2]) if fit_pivot else (p[0], 0.0, 0.0)
    dx, dy = x - cx, y - cy
    return np.hypot(dx, dy) - path.r(th + d + np.arctan2(dx, dy))


def _solve(fun, p0):
    from scipy.optimize import least_squares
    sol = least_squares(fun, p0, method="lm", x_scale="jac")
    J, res = sol.jac, sol.fun
    s2 = float(res @ res) / max(1, len(res) - len(p0))
    cov = s2 * np.linalg.pinv(J.T @ J)
    return sol.x, np.sqrt(np.abs(np.diag(cov))), res


def fit_geometry(segs, params) -> GeometryFit:
    """The camera geometry from ball segments (see the module docstring)."""
    th, x, y, th_at = _points_delayed(segs)
    if len(th) < 20:
        raise IdentifyError("fewer than 20 camera samples with a position (x, y): the "
                            "geometry needs the camera's ball centre, not only an angle")
    path = TabulatedPath(params.centre_path())
    p, sd, res = _solve(lambda q: _geometry_residual(q, th, x, y, path, True), [0.0, 0.0, 0.0])
    ok = max(sd[1], sd[2]) < PIVOT_STD_MAX_M and np.all(np.isfinite(p))
    if not ok:
        p, sd, res = _solve(lambda q: _geometry_residual(q, th, x, y, path, False), [0.0])
        p, sd = np.r_[p, 0.0, 0.0], np.r_[sd, math.nan, math.nan]
    delay = _fit_delay(th_at, x, y, path, p, bool(ok))
    if delay is not None:
        res = _geometry_residual(p if ok else p[:1], th_at(delay.value), x, y, path, bool(ok))
    return GeometryFit(Estimate(float(p[0]), float(sd[0])), (float(p[1]), float(p[2])),
                       (float(sd[1]), float(sd[2])), bool(ok),
                       float(np.sqrt(np.mean(res ** 2)) * 1e3), len(th), delay)


def _fit_delay(th_at, x, y, path, p, fit_pivot: bool):
    """The camera delay tau (s) with the geometry p refitted, where the frame turns fast
    enough at the camera samples (RMS speed >= DELAY_MIN_SPEED_RAD_S) for the runs to
    determine it (its standard error below DELAY_STD_MAX_S); else None."""
    if np.sqrt(np.mean(th_at.speed ** 2)) < DELAY_MIN_SPEED_RAD_S:
        return None
    q0 = np.r_[p[:3] if fit_pivot else p[:1], 0.0]

    def fun(q):
        return _geometry_residual(q[:-1], th_at(q[-1] * 1e-3), x, y, path, fit_pivot)
    q, sd, _ = _solve(fun, q0)
    tau, tau_sd = q[-1] * 1e-3, sd[-1] * 1e-3
    if not (np.isfinite(tau) and tau_sd < DELAY_STD_MAX_S and abs(tau) < 0.5):
        return None
    p[:len(q) - 1] = q[:-1]
    return Estimate(float(tau), float(tau_sd))


def camera_varphi(seg, geo: GeometryFit | None) -> np.ndarray:
    """The camera's varphi of each sample (m,): from x, y with the geometry (the encoder
    angle at the sample + delta + atan2(p - c)), else the reported varphi; continuous."""
    d, (cx, cy) = (0.0, (0.0, 0.0)) if geo is None else (geo.offset_rad.value, geo.pivot_m)
    th = np.interp(seg.cam_t_s, seg.t_s, seg.vartheta_rad)
    xy = np.isfinite(seg.cam_x_m) & np.isfinite(seg.cam_y_m)
    a = np.arctan2(seg.cam_x_m - cx, seg.cam_y_m - cy)
    rel = np.where(xy, np.unwrap(np.where(xy, a, 0.0)), seg.cam_varphi_rad - th)
    return th + d + rel


class FrameMotion:
    """The frame's measured motion, smoothed: vartheta (+ delta), dvartheta, ddvartheta
    at any time inside the run (Savitzky-Golay over window_s, linear interpolation)."""

    def __init__(self, seg, offset_rad: float = 0.0, window_s: float = 0.03):
        dt = uniform_dt(seg.t_s)
        n = max(5, int(round(window_s / dt)) | 1)
        self.t = seg.t_s
        self.th = seg.vartheta_rad + offset_rad
        self.dth = smooth(seg.dvartheta_rad_s, n)
        self.ddth = smooth(seg.dvartheta_rad_s, n, 1, dt)

    def grid(self, t0: float, h: float, n: int):
        """(th, dth, ddth) on the half-step grid t0 + j h / 2, j = 0..2n."""
        tg = t0 + 0.5 * h * np.arange(2 * n + 1)
        return (np.interp(tg, self.t, self.th), np.interp(tg, self.t, self.dth),
                np.interp(tg, self.t, self.ddth))


def kernel_constants(params):
    """(P, T) of the plant kernels for the model of `params`."""
    from gains.models.butterfly import Butterfly
    from gains.models.butterfly_fast import FastButterfly
    fm = FastButterfly(Butterfly(params))
    return fm.P, fm.T


def rolling_segments(segs, geo):
    """[(segment, camera varphi)] of the segments in which the ball rolls on the frame."""
    out = []
    for s in segs:
        ph = camera_varphi(s, geo)
        if len(ph) >= 50 and np.ptp(ph) > ROLLING_MIN_RANGE_RAD:     # varphi: on the frame
            out.append((s, ph))
    return out


def _rolling_residual(q, PT, motion, tc, ph_c, h, n, v0):
    from gains.identify.ball_kernel import integrate
    th, dth, ddth = motion.grid(tc[0], h, n)
    ph, _ = integrate(PT[0], PT[1], th, dth, ddth, h, q[0], q[1], q[2] * 1e-6, q[3] * 1e-6, v0)
    tg = tc[0] + h * np.arange(n + 1)
    r = np.interp(tc, tg, ph) - ph_c
    return np.where(np.isfinite(r), r, 1.0)


def fit_rolling(segs, params, geo: GeometryFit | None, h: float = 0.002) -> RollingFit:
    """The ball's viscous and Coulomb rolling friction (output error, module docstring)."""
    rolls, total = [], 0.0
    for s, ph in rolling_segments(segs, geo):      # the first ROLLING_TOTAL_S of rolling
        if total >= ROLLING_TOTAL_S:
            break
        rolls.append((s, ph))
        total += min(ROLLING_MAX_S, float(s.cam_t_s[-1] - s.cam_t_s[0]))
    if not rolls:
        raise IdentifyError("no segment in which the ball rolls on the frame (run `bfly "
                            "excite --experiment rolling`)")
    PT = kernel_constants(params)
    d = 0.0 if geo is None else geo.offset_rad.value
    funs, p0 = [], []
    for s, ph in rolls:
        keep = s.cam_t_s <= s.cam_t_s[0] + ROLLING_MAX_S
        tc, pc = s.cam_t_s[keep], ph[keep]
        n = int(math.ceil((tc[-1] - tc[0]) / h))
        motion = FrameMotion(s, d)
        funs.append((PT, motion, tc, pc, h, n, COULOMB_V0_RAD_S))
        k = min(len(tc), 9)
        p0 += [pc[0], float(np.polyfit(tc[:k] - tc[0], pc[:k], 1)[0])]
    ns = len(funs)

    def fun(q):
        fr = q[2 * ns:]
        return np.concatenate([_rolling_residual(np.r_[q[2 * i:2 * i + 2], fr], *f)
                               for i, f in enumerate(funs)])
    q, sd, res = _solve(fun, np.r_[p0, 1.0, 0.1])
    return RollingFit(Estimate(float(q[-2] * 1e-6), float(sd[-2] * 1e-6)),
                      Estimate(float(q[-1] * 1e-6), float(sd[-1] * 1e-6)),
                      float(np.sqrt(np.mean(res ** 2))), len(res))
