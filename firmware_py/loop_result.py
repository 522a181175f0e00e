"""What a run of the loop reports: `LoopResult` with its `TimingStats`, and the streaming
`DurationHistogram` the timing percentiles come from (constant memory for any run length)."""
from __future__ import annotations

import array
import math
from dataclasses import dataclass

import numpy as np

from firmware_py.lifecycle import ExitCode, Transition
from gains.config_validation import to_dict

__all__ = ["DurationHistogram", "TimingStats", "LoopResult"]

_NAN = math.nan


class DurationHistogram:
    """Streaming distribution of durations: 1 us bins up to 100 ms, exact list beyond.

    Constant memory for any run length; percentiles are lower bin edges (1 us resolution).
    """

    _BIN_S = 1e-6
    _N = 100_000

    def __init__(self) -> None:
        self._h = array.array("q", bytes(8 * self._N))   # not GC-tracked (no pointers)
        self._big: list[float] = []
        self.n = 0
        self.max = -math.inf

    def add(self, x: float) -> None:
        self.n += 1
        if x > self.max:
            self.max = x
        if x > 0:
            i = int(x * 1e6)
            if i >= self._N:
                self._big.append(x)
                return
            self._h[i] += 1
        else:                     # every tick on a SimClock: no int() of a product
            self._h[0] += 1

    def percentile(self, q: float) -> float:
        if self.n == 0:
            return _NAN
        rank = max(1, math.ceil(q / 100.0 * self.n))
        cum = np.cumsum(np.frombuffer(self._h, dtype=np.int64))
        if rank <= cum[-1]:
            return float(np.searchsorted(cum, rank)) * self._BIN_S
        return sorted(self._big)[rank - int(cum[-1]) - 1]


@dataclass(frozen=True)
class TimingStats:
    """Per-tick timing of a run (seconds).

    lateness: tick start - deadline. compute: tick start -> torque written (the control
    latency). overruns: ticks that ended after the next deadline; skipped_deadlines: grid
    points skipped because of them. Percentiles have 1 us resolution (max is exact).
    lateness_first_s: tick 0's lateness; lateness_max_rest_s: the largest of the others
    (the first tick pays for whatever ran just before the loop).
    """

    n_ticks: int
    lateness_p50_s: float
    lateness_p99_s: float
    lateness_max_s: float
    compute_p50_s: float
    compute_p99_s: float
    compute_max_s: float
    overruns: int
    skipped_deadlines: int
    lateness_first_s: float = _NAN
    lateness_max_rest_s: float = _NAN

    def as_ms(self) -> dict[str, float]:
        """The same numbers with durations in milliseconds (keys end in _ms)."""
        out: dict[str, float] = {}
        for k, v in to_dict(self).items():
            if k.endswith("_s"):
                out[k[:-2] + "_ms"] = round(v * 1e3, 6) if math.isfinite(v) else v
            else:
                out[k] = v
        return out


@dataclass(frozen=True)
class LoopResult:
    """How a run ended.

    exit_code / stop_reason: why it stopped. n_ticks: ticks executed (= telemetry rows).
    active_ticks: ticks in ACTIVE; clipped_ticks: ticks whose torque was clipped.
    t_start_s / t_stop_s: first deadline and stop time on the loop clock.
    error: traceback text of the exception that stopped the run, if any.
    shutdown_errors: failures while writing zero / disarming / closing telemetry.
    """

    exit_code: ExitCode
    stop_reason: str
    n_ticks: int
    active_ticks: int
    clipped_ticks: int
    t_start_s: float
    t_stop_s: float
    timing: TimingStats
    transitions: tuple[Transition, ...]
    error: str | None = None
    shutdown_errors: tuple[str, ...] = ()
    telemetry_path: str | None = None

    @property
    def ok(self) -> bool:
        return self.exit_code == ExitCode.OK and not self.shutdown_errors

    def summary(self) -> dict:
        """JSON-able summary (also written as the telemetry trailer)."""
        return {"exit_code": int(self.exit_code), "exit_name": self.exit_code.name,
                "stop_reason": self.stop_reason, "n_ticks": self.n_ticks,
                "active_ticks": self.active_ticks, "clipped_ticks": self.clipped_ticks,
                "t_start_s": self.t_start_s, "t_stop_s": self.t_stop_s,
                "timing": to_dict(self.timing),
                "transitions": [[tr.t_s, tr.from_state.name, tr.to_state.name, tr.reason]
                                for tr in self.transitions],
                "error": self.error, "shutdown_errors": list(self.shutdown_errors)}
