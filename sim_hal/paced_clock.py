"""A simulated clock paced to the wall clock: lock-step simulation at real-time speed.

`PacedSimClock` is a `SimClock` (the simulated world still advances inside `sleep_until`,
in step with the loop) whose `sleep_until(t)` first waits until the wall clock has run as
far since the start as simulated time has: `bfly run --backend sim --clock wall`, so that a
person (or `bfly monitor`) watches the simulated robot move at its real speed. If the
simulation falls behind (a host stall), it catches up without sleeping (no time is lost or
skipped in the simulation); `behind_max_s` records the largest lag and `report()` how
often it fell behind. The loop's own timing (lateness, compute) is on the simulated clock
and so zero by construction: `report()` is what says how the run kept pace.
"""
from __future__ import annotations

import time

from hal.interfaces import SimClock


class PacedSimClock(SimClock):
    """SimClock paced to `time.monotonic` (speed 1.0 = real time; > 1 faster)."""

    def __init__(self, t0: float = 0.0, speed: float = 1.0) -> None:
        super().__init__(t0)
        if not speed > 0:
            raise ValueError(f"speed must be > 0, got {speed!r}")
        self.speed = float(speed)
        self._wall0: float | None = None
        self._sim0 = float(t0)
        self.behind_max_s = 0.0
        self.sleeps = 0
        self.behind_1ms = 0
        self.behind_end_s = 0.0

    def sleep_until(self, t: float) -> None:
        if self._wall0 is None:
            self._wall0 = time.monotonic()
        target = self._wall0 + (float(t) - self._sim0) / self.speed
        dt = target - time.monotonic()
        self.sleeps += 1
        self.behind_end_s = max(-dt, 0.0)
        if dt > 0:
            time.sleep(dt)
        else:
            self.behind_max_s = max(self.behind_max_s, -dt)
            self.behind_1ms += -dt > 1e-3
        super().sleep_until(t)

    def report(self) -> dict:
        """How the run kept pace with the wall clock: the largest lag and the lag at the
        last sleep (ms), the sleeps (one per tick) and how many of them were > 1 ms behind."""
        return {"behind_max_ms": self.behind_max_s * 1e3, "behind_end_ms": self.behind_end_s * 1e3,
                "ticks": self.sleeps, "ticks_behind_1ms": self.behind_1ms, "speed": self.speed}
