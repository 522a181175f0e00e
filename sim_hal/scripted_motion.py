"""Scripted frame and ball motion for rendered camera images (not the dynamics).

`OrbitLikeMotion(path, period_s)(t)` -> (vartheta, varphi) in rad: both angles advance 2 pi
per period like the reference orbit, with small harmonics, so a renderer
(`sim_hal.camera.FrameRenderer`) shows what the tracker meets on the rig.
"""
from __future__ import annotations

import math

from gains.models.centre_path import CentrePath

__all__ = ["ORBIT_PERIOD_S", "OrbitLikeMotion"]

#: the reference orbit's period (s): both angles advance 2 pi per period
ORBIT_PERIOD_S = 4.77


class OrbitLikeMotion:
    """Fake orbit-like motion (not the dynamics): varphi = w t + 0.2 sin 2wt,
    vartheta = varphi - atan(r'/r) + 0.05 sin 3wt, w = 2 pi / period (rad, s)."""

    def __init__(self, path: CentrePath | None = None, period_s: float = ORBIT_PERIOD_S):
        self.path = path or CentrePath.default()
        self.w = 2 * math.pi / period_s

    def __call__(self, t: float) -> tuple[float, float]:
        w = self.w
        ph = w * t + 0.2 * math.sin(2 * w * t)
        r, dr = self.path.derivs(ph, 1)
        th = ph - math.atan(float(dr) / float(r)) + 0.05 * math.sin(3 * w * t)
        return float(th), float(ph)
