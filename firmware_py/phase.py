"""Phase and time (paper (12), (13), (23), (24)): theta, xi, the period counter nu, tau, h.

theta = pi(x) = varphi wrapped to [0, 2 pi); xi = alpha(x) from the gain table's orbit;
nu counts completed periods from the continuous (unwrapped) varphi; the self-time is
tau = t*(theta) + nu T and the lateness h = t_ref - tau.

The counter unwraps the phase itself: a step of theta by more than pi between two samples
is a crossing of the wrap point (forward: nu += 1, backward: nu -= 1). Noise that makes
theta dither around 0 / 2 pi therefore moves nu back and forth in step with theta, and
tau = t*(theta) + nu T stays continuous: it never jumps by a period and never miscounts,
however often the wrap point is crossed. Runs in the control loop; pure, never blocks.
"""
from __future__ import annotations

import math
from typing import NamedTuple

TWO_PI = 2.0 * math.pi


class PeriodCounter:
    """nu from successive phase samples (wrapped or not).

    `update(varphi)` takes varphi (rad, continuous) and returns (theta, nu). The first
    sample sets nu = nu0 + floor(varphi / 2 pi), so that tau is the same continuous
    function of varphi from the very first sample (a start just below the wrap point,
    varphi = -0.003, is one period *before* a start at +0.003, not one after);
    `nu0` shifts the count (a late joiner chooses it; see `firmware_py.reference`).
    """

    def __init__(self, nu0: int = 0):
        self.nu = int(nu0)
        self._theta = None
        self.crossings = 0

    def reset(self, nu0: int = 0) -> None:
        self.nu = int(nu0)
        self._theta = None

    def update(self, varphi: float) -> tuple[float, int]:
        theta = varphi % TWO_PI
        prev = self._theta
        if prev is None:
            self.nu += int(math.floor(varphi / TWO_PI))
        else:
            d = theta - prev
            if d < -math.pi:
                self.nu += 1
                self.crossings += 1
            elif d > math.pi:
                self.nu -= 1
                self.crossings += 1
        self._theta = theta
        return theta, self.nu

    @property
    def theta(self) -> float | None:
        return self._theta


class Phase(NamedTuple):
    """Where the robot is on its orbit and its schedule at one instant.

    theta: rad in [0, 2 pi); xi: (xi1, xi2, xi3) in (rad, rad/s, rad/s); nu: periods;
    tau: self-time, s; row: the gain-table row at theta as a list of floats (for the laws;
    index it with `gains.table.IDX`).
    """

    theta: float
    xi: tuple[float, float, float]
    nu: int
    tau: float
    row: list


class PhaseTracker:
    """x -> (theta, xi, nu, tau) with a GainTable (O(1) per call)."""

    def __init__(self, table, nu0: int = 0):
        from gains.table import IDX
        self.table = table
        self.counter = PeriodCounter(nu0)
        self.T = table.period_s
        self._i = (IDX["x_star_0"], IDX["x_star_2"], IDX["x_star_3"], IDX["t_star"])

    def update(self, x) -> Phase:
        """x = (vartheta, varphi, dvartheta, dvarphi) (varphi continuous)."""
        theta, nu = self.counter.update(x[1])
        row = self.table.lookup(theta).tolist()   # floats: the laws' arithmetic stays scalar
        i0, i2, i3, it = self._i
        d1 = x[0] - x[1] - (row[i0] - theta)          # vartheta - vartheta*(theta), same turn
        d1 = (d1 + math.pi) % TWO_PI - math.pi
        xi = (d1, x[2] - row[i2], x[3] - row[i3])
        return Phase(theta, xi, nu, row[it] + nu * self.T, row)

    def self_time(self, theta: float, nu: int) -> float:
        from gains.table import IDX
        return float(self.table.lookup(theta)[IDX["t_star"]]) + nu * self.T


def lateness(t_ref: float, tau: float) -> float:
    """h = t_ref - tau (13): positive when the robot is late."""
    return t_ref - tau
