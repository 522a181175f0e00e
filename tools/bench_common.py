"""What every `bfly bench` section shares: the `Figure` record, the `BenchContext`, and the
clocks that time each loop tick (`TickTimer`).

Clock instrumentation: a ControlLoop blocks only in `clock.sleep_until`, so the work of
one tick is the interval from the return of one `sleep_until` to the next call
(`TickTimer`). With a SimClock the simulated world (plant, drive, camera listeners)
advances *inside* `sleep_until`, so the tick figures exclude it; the loop's own
`compute_s` telemetry column reads the simulated clock and is 0 in lock-step, which is
why the tick time is measured here instead.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from hal.interfaces import MonotonicClock, SimClock

REPO = Path(__file__).resolve().parents[1]


@dataclass
class Figure:
    """One measured figure.

    name: short key (unit in the name where it helps); value: the measurement, None when
    it could not be measured (then `note` says why); unit: printed unit; target: (op, x)
    with op "<=" or ">=" from the issues, or None; baseline: the name of a figure of the
    same section, measured in the same run, that this one is compared with (ratio =
    value / baseline value); note: how it was measured or why it is missing.
    """

    name: str
    value: float | None
    unit: str = ""
    target: tuple[str, float] | None = None
    baseline: str | None = None
    note: str = ""

    def passed(self) -> bool | None:
        """True/False against the target; None without a target or a value."""
        if self.target is None or self.value is None or not math.isfinite(self.value):
            return None
        op, x = self.target
        return self.value <= x if op == "<=" else self.value >= x


@dataclass
class BenchContext:
    """What every section gets: quick or full, progress output, a per-invocation cache
    (so that the sim and vision sections share one closed-loop render run), details
    (extra JSON-able data per section, written to the JSON only)."""

    quick: bool
    say: Callable[[str], None] = lambda msg: None
    cache: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)

    def pick(self, quick_value, full_value):
        return quick_value if self.quick else full_value


def pct(xs, q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else math.nan


def unavailable(name: str, unit: str, why: str, target=None) -> Figure:
    return Figure(name, None, unit, target, note=f"unavailable: {why}")


def default_config():
    from tools.config import load_config
    return load_config(None)


class TickTimer:
    """Wall and thread-CPU time of each loop tick (sleep_until return -> next call),
    and of each world advance (inside sleep_until; only meaningful on a SimClock)."""

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.world_wall = 0.0
        self._w = self._c = None
        self._enter_w = 0.0

    def enter(self) -> None:
        w, c = time.perf_counter(), time.thread_time()
        if self._w is not None:
            self.wall.append(w - self._w)
            self.cpu.append(c - self._c)
        self._enter_w = w

    def exit(self) -> None:
        self._w, self._c = time.perf_counter(), time.thread_time()
        self.world_wall += self._w - self._enter_w


class _TimedSleep:
    """Mixin: a clock whose sleep_until reports to a TickTimer (the time outside ticks)."""

    def __init__(self, timer: TickTimer) -> None:
        super().__init__()
        self.timer = timer

    def sleep_until(self, t: float) -> None:
        self.timer.enter()
        super().sleep_until(t)
        self.timer.exit()


class TimedSimClock(_TimedSleep, SimClock):
    """A SimClock reporting to a TickTimer (lock-step tick timing)."""


class TimedMonotonicClock(_TimedSleep, MonotonicClock):
    """A MonotonicClock reporting to a TickTimer (real-time tick CPU)."""
