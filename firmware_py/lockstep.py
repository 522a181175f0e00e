"""Lock-step execution: N production control loops advanced together on one simulated clock.

    executor = LockstepExecutor(clock)           # clock: hal.interfaces.SimClock
    executor.add(key, ControlLoop(...))          # starts it (open + arm), any tick
    executor.tick(t)                             # clock -> t, then loop.step(t) for each
    executor.stop(key, reason)                   # that loop stops at its next tick
    executor.close()                             # finish the rest -> results {key: LoopResult}

Each loop is the very `firmware_py.loop.ControlLoop` of `bfly run` (lifecycle, watchdogs,
safety checks, telemetry or stream), stepped through its public `start()` / `step(t)` /
`finish()` instead of its blocking `run()`. Moving the clock runs the simulated world
(every `SimClock` listener: simulated drives integrate their plants, an emulated network
delivers its messages) before any loop sees the new time, so the loops of one tick all see
the world at t and nothing runs between them. A loop that stops (watchdog, controller stop,
drive fault, a stop request) is finished at once - zero torque, drive disarmed, telemetry
closed - and its `LoopResult` kept in `results`. One thread; nothing here sleeps.
"""
from __future__ import annotations

from typing import Hashable

from firmware_py.lifecycle import ExitCode
from firmware_py.loop import ControlLoop, LoopResult

__all__ = ["LockstepExecutor"]


class LockstepExecutor:
    """Steps loops on one clock. clock: a SimClock (anything with now() / sleep_until(t)).

    loops: {key: ControlLoop} still running; results: {key: LoopResult} of the finished.
    """

    def __init__(self, clock) -> None:
        self.clock = clock
        self.loops: dict[Hashable, ControlLoop] = {}
        self.results: dict[Hashable, LoopResult] = {}
        self.ticks = 0

    def add(self, key: Hashable, loop: ControlLoop) -> bool:
        """Start `loop` (open + arm its driver) and step it from the next `tick` on.
        False (and its result in `results`) if it could not arm."""
        if key in self.loops or key in self.results:
            raise ValueError(f"loop {key!r} already added")
        if not loop.start():
            self.results[key] = loop.finish()
            return False
        self.loops[key] = loop
        return True

    def tick(self, t: float) -> list[Hashable]:
        """Advance the clock to t (the world moves), then one tick of every loop at t.
        Returns the keys of the loops that stopped in this tick (finished, see `results`)."""
        self.clock.sleep_until(t)
        stopped = []
        for key, loop in list(self.loops.items()):
            if not loop.step(t):
                stopped.append(key)
                self.results[key] = loop.finish()
                del self.loops[key]
        self.ticks += 1
        return stopped

    def stop(self, key: Hashable, reason: str, code: ExitCode = ExitCode.TERMINATED) -> None:
        """Loop `key` stops at its next tick (that tick reads and records at zero torque)."""
        self.loops[key].request_stop(reason, code)

    def remove(self, key: Hashable, reason: str = "removed",
               code: ExitCode = ExitCode.TERMINATED) -> LoopResult:
        """Finish loop `key` now (no further tick): zero torque, disarm; its result."""
        loop = self.loops.pop(key)
        loop.request_stop(reason, code)
        self.results[key] = loop.finish()
        return self.results[key]

    def close(self, reason: str = "duration reached") -> dict[Hashable, LoopResult]:
        """Finish every running loop (a normal end, ExitCode.OK); returns all results."""
        for key in list(self.loops):
            self.remove(key, reason, ExitCode.OK)
        return self.results
