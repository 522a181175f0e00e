"""The fixed-rate run-time loop: absolute deadlines, overrun accounting, injectable clock.

    driver, ball sensor, clock, controller, config, telemetry
        -> ControlLoop(...).run() -> LoopResult (exit_code, stop_reason, timing stats)

Every tick k (deadline t_k = t0 + k / rate_hz on the injected `Clock`):
  1. `clock.sleep_until(t_k)`; start = now; lateness = start - t_k.
  2. read: `driver.read()` (encoder), `ball.latest()`; `driver.check(start)` supervision;
     a drive that reports an error is a fault.
  3. ARMED: wait for a fresh, finite encoder sample, a drive not IDLE, a valid ball sample
     (if there is a ball sensor) and `controller.ready(start, enc, ball)`; write zero torque
     (keeps drive watchdogs fed). Not ready within `arm_timeout_s` -> STOPPED.
     ACTIVE: watchdogs (encoder age > encoder_stale_periods / rate_hz -> "encoder stale";
     no valid ball sample for ball_timeout_s -> "ball lost"), `controller.step(...)`,
     safety (non-finite -> zero + stop; clip to torque_limit_nm), `driver.write(torque)`.
  4. telemetry row (timing, measured, controller fields, commanded, clip flag, state).
     Every executed tick has a row; the stopping tick's row has state STOPPED and zero
     torque (a signal stops the loop at the next tick start: that tick only reads and
     records).
  5. Overrun policy "skip": if the tick ends after t_{k+1}, the overrun is counted and
     the next deadline is the first grid point at or after the end (no catch-up burst).

Every exit path (duration reached, SIGINT/SIGTERM, watchdog, controller stop or
exception, drive fault, loop error) ends with `driver.write(0.0)` then `driver.disarm()`,
telemetry flushed/fsynced/closed with a trailer, and a `LoopResult` whose `exit_code`
(`ExitCode`) says why. The loop never closes devices: the caller opens and closes them
(context managers); `run()` opens the driver if needed (idempotent) and arms it.

Stepped execution: `start()`, then `step(t)` once per tick (t = the tick's deadline, the
clock already there), then `finish()`: the same ticks, supervision and exits as `run()`,
driven by an executor that owns the clock (`firmware_py.lockstep.LockstepExecutor`
advances N loops on one `SimClock`). `request_stop(reason)` stops at the next tick.

Execution context: `run()` blocks the calling thread; signal handlers are installed only
when it runs in the main thread, and the previous handlers are restored afterwards.
A second SIGINT while stopping raises KeyboardInterrupt (force), still ending at zero torque.
"""
from __future__ import annotations

import array
import contextlib
import gc
import json
import math
import signal
import sys
import threading
import traceback
from dataclasses import dataclass, field
from typing import Literal, Mapping, Protocol, Sequence, runtime_checkable

import numpy as np

from firmware_py import safety
from firmware_py.lifecycle import ExitCode, Lifecycle, LifecycleState, Transition
from firmware_py.telemetry import TelemetryWriter
from gains.strict import ConfigError, to_dict
from hal.interfaces import BallSample, BallSensor, Clock, EncoderSample, MotorDriver

__all__ = ["Controller", "ControlOutput", "LoopConfig", "ControlLoop", "LoopResult", "TickSink",
           "TimingStats", "ExitCode", "LifecycleState", "telemetry_columns",
           "open_loop_telemetry", "measure_timing", "bench_main"]

_NAN = math.nan


# the controller contract --------------------------------------------------------------
@dataclass(frozen=True, slots=True)
class ControlOutput:
    """What a controller returns each ACTIVE tick.

    torque_nm: requested motor torque, N*m (the loop checks and clips it).
    fields: telemetry values by column name; names must be in the controller's
      `telemetry_fields` (an unknown name stops the run as a controller error); a
      declared field that is absent is recorded as NaN.
    stop_reason: set to ask the loop to stop (e.g. "ball lost", "left the tube").
    """

    torque_nm: float
    fields: Mapping[str, float] = field(default_factory=dict)
    stop_reason: str | None = None


@runtime_checkable
class Controller(Protocol):
    """Estimator + phase + control law, as the loop sees it. Never sleeps or reads a clock.

    telemetry_fields: names of the values it reports in `ControlOutput.fields` (columns).
    ready(t, enc, ball) -> (ok, reason): called every ARMED tick once the samples are
      valid; may update the estimator; ok=True allows torque (robot near the orbit).
    step(t, enc, ball) -> ControlOutput: called every ACTIVE tick. t is the tick start on
      the loop clock (s); enc/ball are the newest samples (each with its own timestamp,
      possibly not new since the last tick; the ball may be None when the loop has no
      ball sensor). Runs in the control loop: must not block.
    """

    telemetry_fields: Sequence[str]

    def ready(self, t: float, enc: EncoderSample | None,
              ball: BallSample | None) -> tuple[bool, str]: ...

    def step(self, t: float, enc: EncoderSample | None,
             ball: BallSample | None) -> ControlOutput: ...


class TickSink(Protocol):
    """Something that sees every tick's telemetry row (the live stream).

    on_tick(row): called in the loop thread after each tick with the row tuple in
      `telemetry_columns(controller)` order (whether or not a file is written). Must be
      O(1) and never block: hand the row on, do the work elsewhere. An exception drops the
      sink for the rest of the run (recorded in `LoopResult.shutdown_errors`); the robot
      runs on.
    on_stop(result): called once with the `LoopResult`, after zero torque and the
      telemetry file are done.
    """

    def on_tick(self, row: tuple) -> None: ...

    def on_stop(self, result: "LoopResult") -> None: ...


@contextlib.contextmanager
def _gc_frozen(enabled: bool):
    """gc.collect() + gc.freeze() for the duration (see LoopConfig.gc_freeze)."""
    if not enabled:
        yield
        return
    gc.collect()
    gc.freeze()
    try:
        yield
    finally:
        gc.unfreeze()


# configuration ------------------------------------------------------------------------
@dataclass(frozen=True)
class LoopConfig:
    """Run-time loop settings (SI units in the names). Invalid values raise ConfigError.

    rate_hz: tick rate (> 0). duration_s: total run time from the first tick (inf = until
    stopped). torque_limit_nm: symmetric clip, must be <= hardware_torque_max_nm.
    encoder_stale_periods: encoder age limit in tick periods. ball_timeout_s: no valid ball
    sample for this long -> stop. arm_timeout_s: max wait in ARMED. overrun_policy: "skip".
    gc_freeze: collect once and `gc.freeze()` everything alive before the first tick
    (unfrozen when the loop ends), so the cyclic garbage collector's full passes scan only
    what the run allocates, not the libraries' ~10^5-10^6 objects: unfrozen, one such pass
    took 13-38 ms in a `bfly run` over slcan (measured with gc.callbacks), 7-19 periods at
    500 Hz with the interpreter held.
    """

    rate_hz: float = 500.0
    duration_s: float = math.inf
    torque_limit_nm: float = 0.1
    hardware_torque_max_nm: float = 0.5
    encoder_stale_periods: float = 3.0
    ball_timeout_s: float = 0.5
    arm_timeout_s: float = 5.0
    overrun_policy: Literal["skip"] = "skip"
    gc_freeze: bool = True

    def __post_init__(self) -> None:
        def positive(name: str, allow_inf: bool = False) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or math.isnan(v) \
                    or v <= 0 or (math.isinf(v) and not allow_inf):
                raise ConfigError(f"{name} must be {'> 0' if allow_inf else 'finite and > 0'}, got {v!r}")
        positive("rate_hz")
        positive("duration_s", allow_inf=True)
        positive("encoder_stale_periods")
        positive("ball_timeout_s", allow_inf=True)
        positive("arm_timeout_s", allow_inf=True)
        safety.check_torque_limit(self.torque_limit_nm, self.hardware_torque_max_nm)
        if self.overrun_policy != "skip":
            raise ConfigError(f"overrun_policy must be 'skip', got {self.overrun_policy!r}")

    @property
    def period_s(self) -> float:
        return 1.0 / self.rate_hz


# telemetry layout ---------------------------------------------------------------------
#: (name, format) of the loop's own columns, in order; controller fields follow.
BASE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("tick", "%d"), ("state", "%d"),
    ("t_deadline_s", "%.15g"), ("t_start_s", "%.15g"),
    ("lateness_s", "%.6g"), ("compute_s", "%.6g"), ("skipped", "%d"),
    ("enc_t_s", "%.15g"), ("enc_angle_rad", "%.12g"), ("enc_velocity_rad_s", "%.10g"),
    ("enc_status", "%.10g"),
    ("ball_t_s", "%.15g"), ("ball_varphi_rad", "%.12g"), ("ball_x_m", "%.10g"),
    ("ball_y_m", "%.10g"), ("ball_quality", "%.6g"),
    ("torque_request_nm", "%.10g"), ("torque_cmd_nm", "%.10g"), ("clipped", "%d"),
)
FIELD_FORMAT = "%.10g"


def _controller_fields(controller) -> tuple[str, ...]:
    names = tuple(str(n) for n in getattr(controller, "telemetry_fields", ()))
    base = {n for n, _ in BASE_COLUMNS}
    clash = sorted(set(names) & base)
    if clash:
        raise ValueError(f"controller telemetry fields clash with loop columns: {clash}")
    if len(set(names)) != len(names):
        raise ValueError(f"duplicate controller telemetry fields: {names}")
    return names


def telemetry_columns(controller) -> tuple[str, ...]:
    """The column names a ControlLoop with this controller writes, in order."""
    return tuple(n for n, _ in BASE_COLUMNS) + _controller_fields(controller)


def open_loop_telemetry(path, controller, config: LoopConfig, metadata: dict | None = None,
                        flush_every_rows: int = 50) -> TelemetryWriter:
    """A TelemetryWriter with the loop's columns and formats; metadata gets the config."""
    fields = _controller_fields(controller)
    meta = {"loop_config": to_dict(config), "controller": type(controller).__name__}
    meta.update(metadata or {})
    return TelemetryWriter(path, telemetry_columns(controller),
                           formats=tuple(f for _, f in BASE_COLUMNS) + (FIELD_FORMAT,) * len(fields),
                           metadata=meta, flush_every_rows=flush_every_rows)


# timing statistics --------------------------------------------------------------------
class _DurationHistogram:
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
        i = int(x * 1e6) if x > 0 else 0
        if i < self._N:
            self._h[i] += 1
        else:
            self._big.append(x)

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


# the loop -----------------------------------------------------------------------------
_SIGNAL_CODES = {signal.SIGINT: ExitCode.INTERRUPTED, signal.SIGTERM: ExitCode.TERMINATED}
_STAGE_CODES = {"drive": ExitCode.DRIVE_FAULT, "ball sensor": ExitCode.DRIVE_FAULT,
                "controller": ExitCode.CONTROLLER_ERROR, "telemetry": ExitCode.INTERNAL_ERROR,
                "loop": ExitCode.INTERNAL_ERROR}


class ControlLoop:
    """Runs one controller against one driver (+ optional ball sensor) at a fixed rate.

    driver: an open (or openable) MotorDriver; ball: a started BallSensor or None (frame
    only: no ball watchdog, `ball` passed to the controller is None); clock: the time
    source (MonotonicClock in real time, SimClock in lock-step); controller: `Controller`;
    config: `LoopConfig`; telemetry: a writer with `telemetry_columns(controller)` as its
    columns (see `open_loop_telemetry`), or None. The loop closes the telemetry writer.
    sink: a `TickSink` (e.g. the live stream, `firmware_py.stream.RobotStream`) or None.
    One run per instance.
    """

    def __init__(self, driver: MotorDriver, ball: BallSensor | None, clock: Clock,
                 controller: Controller, config: LoopConfig | None = None,
                 telemetry: TelemetryWriter | None = None, sink: "TickSink | None" = None) -> None:
        if not (callable(getattr(controller, "ready", None)) and callable(getattr(controller, "step", None))):
            raise TypeError(f"controller {type(controller).__name__} needs ready() and step()")
        self.driver = driver
        self.ball = ball
        self.clock = clock
        self.controller = controller
        self.config = config if config is not None else LoopConfig()
        if not isinstance(self.config, LoopConfig):
            raise TypeError("config must be a LoopConfig")
        self._fields = _controller_fields(controller)
        self._field_set = frozenset(self._fields)
        self._nan_fields = (_NAN,) * len(self._fields)
        if telemetry is not None and tuple(telemetry.columns) != telemetry_columns(controller):
            raise ValueError("telemetry columns do not match the loop's; create the writer with "
                             f"open_loop_telemetry() or columns={telemetry_columns(controller)}")
        self.telemetry = telemetry
        self.sink = sink
        self._sink_error: str | None = None
        self.lifecycle = Lifecycle()
        self._signal: int | None = None
        self._shutting_down = False
        self._error: str | None = None
        self._late = _DurationHistogram()
        self._comp = _DurationHistogram()
        self._overruns = 0
        self._skipped_total = 0
        self._n_ticks = 0
        self._active_ticks = 0
        self._clipped_ticks = 0
        self._t0 = _NAN
        self._late_first = self._late_rest_max = _NAN
        self._last_ball_t: float | None = None
        self._not_ready = "no tick yet"
        self._stop_request: tuple[str, ExitCode] | None = None
        self._shutdown_errors: tuple[str, ...] = ()
        self._finished: LoopResult | None = None
        self._k = 0                   # next tick index of a stepped run

    # public -----------------------------------------------------------------------------
    def run(self, install_signal_handlers: bool = True) -> LoopResult:
        """Run until a stop; always ends at zero torque with the drive disarmed."""
        if self.lifecycle.state is not LifecycleState.CONFIGURED:
            raise RuntimeError("a ControlLoop runs once; build a new one")
        lc = self.lifecycle
        reraise: BaseException | None = None
        with self._signal_handlers(install_signal_handlers):
            try:
                if self._start():
                    with _gc_frozen(self.config.gc_freeze):
                        self._ticks()
            except KeyboardInterrupt:
                lc.stop(self._now(), "KeyboardInterrupt", ExitCode.INTERRUPTED)
            except Exception as exc:  # a bug in the loop itself
                self._error = traceback.format_exc()
                lc.stop(self._now(), f"loop error: {type(exc).__name__}: {exc}", ExitCode.INTERNAL_ERROR)
            except BaseException as exc:  # SystemExit, ...: stop safely, then re-raise
                lc.stop(self._now(), f"{type(exc).__name__}", ExitCode.INTERNAL_ERROR)
                reraise = exc
            finally:
                self._shutting_down = True
                self._shutdown_errors = self._shutdown_drive()
        result = self._finish_result()
        if reraise is not None:
            raise reraise
        return result

    # stepping (an executor owns time: `firmware_py.lockstep`) ------------------------------
    def start(self) -> bool:
        """CONFIGURED -> ARMED without running: open and arm the driver, so that `step(t)`
        can be called by an executor that owns the clock. False if arming failed (the
        loop is STOPPED; call `finish()`). No signal handlers, no gc freeze (the
        executor's business)."""
        if self.lifecycle.state is not LifecycleState.CONFIGURED:
            raise RuntimeError("a ControlLoop runs once; build a new one")
        return self._start()

    def step(self, t: float) -> bool:
        """One tick whose deadline is t (s on the loop's clock; the executor has slept until
        it): read, supervise, control, write, record - the very tick `run()` executes.
        Returns True while the loop runs on, False once it stopped (then call `finish()`).
        The duration counts ticks as `run()` does; overruns are not possible on a clock
        that does not advance during a tick."""
        lc = self.lifecycle
        if lc.stopped:
            return False
        if lc.state is LifecycleState.CONFIGURED:
            raise RuntimeError("step() before start()")
        cfg = self.config
        if self._k >= (math.inf if math.isinf(cfg.duration_s) else
                       math.ceil(cfg.duration_s * cfg.rate_hz - 1e-9)):
            self._end_of_duration()
            return False
        try:
            self._one_tick(self._k, float(t), 0)
        except Exception as exc:  # a bug in the loop itself
            self._error = traceback.format_exc()
            lc.stop(self._now(), f"loop error: {type(exc).__name__}: {exc}", ExitCode.INTERNAL_ERROR)
        self._k += 1
        return not lc.stopped

    def request_stop(self, reason: str, code: ExitCode = ExitCode.TERMINATED) -> None:
        """Ask the loop to stop at its next tick (as a signal does: that tick only reads and
        records, state STOPPED, zero torque). Thread-safe (one attribute write)."""
        if self._stop_request is None:
            self._stop_request = (str(reason), ExitCode(code))

    def finish(self) -> LoopResult:
        """End a stepped run: zero torque, disarm, telemetry closed, the sink told; returns
        the LoopResult. Idempotent (the second call returns the same result)."""
        if self._finished is not None:
            return self._finished
        lc = self.lifecycle
        if not lc.stopped:
            reason, code = self._stop_request or ("finished by the executor", ExitCode.OK)
            lc.stop(self._now(), reason, code)
        self._shutting_down = True
        self._shutdown_errors = self._shutdown_drive()
        return self._finish_result()

    def _finish_result(self) -> LoopResult:
        shutdown_errors = self._shutdown_errors
        result = self._result(shutdown_errors)
        shutdown_errors += self._close_telemetry(result) + self._stop_sink(result)
        if shutdown_errors != result.shutdown_errors:
            result = self._result(shutdown_errors)
        self._finished = result
        return result

    # phases -----------------------------------------------------------------------------
    def _now(self) -> float:
        try:
            return self.clock.now()
        except Exception:  # pragma: no cover - a broken clock must not block the shutdown
            return _NAN

    def _start(self) -> bool:
        """CONFIGURED -> ARMED: open + arm the driver. False if that failed (STOPPED)."""
        lc = self.lifecycle
        try:
            self.driver.open()
            self.driver.arm()
        except Exception as exc:
            self._error = traceback.format_exc()
            lc.stop(self._now(), f"drive arm failed: {type(exc).__name__}: {exc}", ExitCode.DRIVE_FAULT)
            return False
        self._t0 = self.clock.now()
        lc.arm(self._t0)
        return True

    def _ticks(self) -> None:
        cfg = self.config
        clock = self.clock
        lc = self.lifecycle
        rate = cfg.rate_hz
        period = 1.0 / rate
        # the first deadline is now, not the arm time: the GC's collect + freeze just before
        # took 7-15 ms that tick 0 would otherwise report as lateness (bfly bench control)
        t0 = self._t0 = clock.now()
        n_max = math.inf if math.isinf(cfg.duration_s) else math.ceil(cfg.duration_s * rate - 1e-9)
        k = 0
        skipped = 0
        while True:
            if k >= n_max:
                self._end_of_duration()
                return
            deadline = t0 + k * period
            clock.sleep_until(deadline)
            t_end = self._one_tick(k, deadline, skipped)
            if lc.stopped:
                return
            k_next = k + 1
            if t_end > t0 + k_next * period:
                self._overruns += 1
                k_next = max(k_next, math.ceil((t_end - t0) * rate - 1e-9))
            skipped = k_next - (k + 1)
            self._skipped_total += skipped
            k = k_next

    def _end_of_duration(self) -> None:
        lc = self.lifecycle
        if lc.state is LifecycleState.ACTIVE:
            lc.stop(self.clock.now(), "duration reached", ExitCode.OK)
        else:
            lc.stop(self.clock.now(), f"duration reached before ready: {self._not_ready}",
                    ExitCode.ARM_TIMEOUT)

    def _one_tick(self, k: int, deadline: float, skipped: int) -> float:
        """Tick k at its deadline (the clock has reached it): a pending signal or stop
        request first, then the work; timing recorded. Returns the tick's end time."""
        clock = self.clock
        lc = self.lifecycle
        start = clock.now()
        if self._signal is not None:
            # stop first: this last tick only reads and records (state STOPPED, zero torque)
            sig = self._signal
            lc.stop(start, f"signal {signal.Signals(sig).name}", _SIGNAL_CODES.get(sig, ExitCode.TERMINATED))
        elif self._stop_request is not None:
            lc.stop(start, *self._stop_request)
        t_written = self._tick(k, deadline, start, skipped)
        t_end = clock.now()
        self._n_ticks += 1
        self._late.add(start - deadline)
        self._comp.add(t_written - start)
        if k == 0:
            self._late_first = start - deadline
        elif not start - deadline <= self._late_rest_max:     # also replaces the initial NaN
            self._late_rest_max = start - deadline
        return t_end

    def _tick(self, k: int, deadline: float, start: float, skipped: int) -> float:
        """One tick's work; returns the time the torque was written. Errors -> STOPPED."""
        lc = self.lifecycle
        cfg = self.config
        drv = self.driver
        enc = b = None
        req = _NAN
        cmd = 0.0
        clipped = 0
        fields: Mapping[str, float] = {}
        fvals = self._nan_fields
        stage = "drive"
        t_written = start
        try:
            enc = drv.read()
            if self.ball is not None:
                stage = "ball sensor"
                b = self.ball.latest()
                if b is not None and safety.ball_valid(b) and \
                        (self._last_ball_t is None or b.t > self._last_ball_t):
                    self._last_ball_t = b.t
            stage = "drive"
            drv.check(start)
            why = safety.drive_error(enc)
            if why is not None:
                lc.stop(start, why, ExitCode.DRIVE_FAULT)
            max_age = cfg.encoder_stale_periods / cfg.rate_hz
            if lc.state is LifecycleState.ARMED:
                why = safety.encoder_problem(enc, start, max_age) or safety.drive_not_armed(enc)
                if why is None and self.ball is not None:
                    why = safety.ball_problem(self._last_ball_t, start, cfg.ball_timeout_s)
                ok = False
                if why is None:
                    stage = "controller"
                    ok, why = self.controller.ready(start, enc, b)
                    stage = "drive"
                if ok:
                    lc.activate(start, f"ready: {why}" if why else "ready")
                else:
                    self._not_ready = why
                    drv.write(0.0)
                    t_written = self.clock.now()
                    if start - lc.transitions[-1].t_s > cfg.arm_timeout_s:
                        lc.stop(start, f"arm timeout after {cfg.arm_timeout_s:g} s: {why}",
                                ExitCode.ARM_TIMEOUT)
            if lc.state is LifecycleState.ACTIVE:
                why = safety.encoder_problem(enc, start, max_age)
                if why is None and self.ball is not None:
                    why = safety.ball_problem(self._last_ball_t, start, cfg.ball_timeout_s)
                if why is not None:
                    lc.stop(start, why, ExitCode.WATCHDOG)
                else:
                    stage = "controller"
                    out = self.controller.step(start, enc, b)
                    req = out.torque_nm
                    fields = out.fields
                    if not self._field_set.issuperset(fields):
                        bad = sorted(set(fields) - self._field_set)
                        raise ValueError(f"unknown telemetry fields {bad}; declare them in telemetry_fields")
                    fvals = tuple([float(fields.get(n, _NAN)) for n in self._fields])
                    if out.stop_reason:
                        lc.stop(start, f"controller: {out.stop_reason}", ExitCode.CONTROLLER_STOP)
                    else:
                        stage = "loop"
                        cmd, clip, nonfinite = safety.limit_torque(req, cfg.torque_limit_nm)
                        if nonfinite:
                            lc.stop(start, f"non-finite torque {req!r} from the controller",
                                    ExitCode.UNSAFE_OUTPUT)
                        else:
                            stage = "drive"
                            drv.write(cmd)
                            t_written = self.clock.now()
                            self._active_ticks += 1
                            if clip:
                                clipped = 1
                                self._clipped_ticks += 1
        except Exception as exc:
            self._error = traceback.format_exc()
            lc.stop(start, f"{stage} exception: {type(exc).__name__}: {exc}", _STAGE_CODES[stage])
        except KeyboardInterrupt:
            lc.stop(start, "KeyboardInterrupt", ExitCode.INTERRUPTED)
        if lc.stopped:
            cmd = 0.0
            t_written = self.clock.now()
        if self.telemetry is not None or self.sink is not None:
            self._write_row(k, deadline, start, t_written, skipped, enc, b, req, cmd, clipped, fvals)
        return t_written

    def _write_row(self, k, deadline, start, t_written, skipped, enc, b, req, cmd, clipped, fvals) -> None:
        try:
            if enc is not None:
                e = (enc.t, enc.angle_rad, enc.velocity_rad_s, int(enc.status))
            else:
                e = (_NAN, _NAN, _NAN, _NAN)
            if b is not None:
                bv = (b.t, _NAN if b.varphi_rad is None else b.varphi_rad, b.x_m, b.y_m, b.quality)
            else:
                bv = (_NAN, _NAN, _NAN, _NAN, _NAN)
            r = req if isinstance(req, (int, float)) else _NAN
            row = (k, int(self.lifecycle.state), deadline, start, start - deadline,
                   t_written - start, skipped) + e + bv + (r, cmd, clipped) + fvals
            if self.telemetry is not None:
                self.telemetry.write(row)
        except Exception as exc:
            self._error = traceback.format_exc()
            self.lifecycle.stop(start, f"telemetry exception: {type(exc).__name__}: {exc}",
                                ExitCode.INTERNAL_ERROR)
            return
        if self.sink is not None:
            try:
                self.sink.on_tick(row)
            except Exception as exc:   # a broken sink is dropped; it never stops the robot
                self._sink_error = f"sink failed: {type(exc).__name__}: {exc}"
                self.sink = None

    def _stop_sink(self, result: LoopResult) -> tuple[str, ...]:
        errors = (self._sink_error,) if self._sink_error else ()
        if self.sink is not None:
            try:
                self.sink.on_stop(result)
            except Exception as exc:
                errors += (f"sink stop failed: {type(exc).__name__}: {exc}",)
        return errors

    # exits ------------------------------------------------------------------------------
    def _shutdown_drive(self) -> tuple[str, ...]:
        """Zero torque, then disarm; each attempted even if the other fails."""
        errors = []
        drv = self.driver
        if drv.is_open:
            try:
                drv.write(0.0)
            except Exception as exc:
                errors.append(f"write(0) failed: {type(exc).__name__}: {exc}")
        try:
            drv.disarm()
        except Exception as exc:
            errors.append(f"disarm failed: {type(exc).__name__}: {exc}")
        return tuple(errors)

    def _close_telemetry(self, result: LoopResult) -> tuple[str, ...]:
        if self.telemetry is None:
            return ()
        try:
            trailer = result.summary()
            trailer["rows_written"] = self.telemetry.rows_written
            self.telemetry.close(trailer=trailer)
        except Exception as exc:
            return (f"telemetry close failed: {type(exc).__name__}: {exc}",)
        return ()

    def _timing(self) -> TimingStats:
        lt, cp = self._late, self._comp
        return TimingStats(
            n_ticks=self._n_ticks,
            lateness_p50_s=lt.percentile(50), lateness_p99_s=lt.percentile(99),
            lateness_max_s=lt.max if lt.n else _NAN,
            compute_p50_s=cp.percentile(50), compute_p99_s=cp.percentile(99),
            compute_max_s=cp.max if cp.n else _NAN,
            overruns=self._overruns, skipped_deadlines=self._skipped_total,
            lateness_first_s=self._late_first, lateness_max_rest_s=self._late_rest_max)

    def _result(self, shutdown_errors: tuple[str, ...]) -> LoopResult:
        lc = self.lifecycle
        tr = tuple(lc.transitions)
        return LoopResult(
            exit_code=lc.exit_code if lc.exit_code is not None else ExitCode.INTERNAL_ERROR,
            stop_reason=lc.stop_reason or "not stopped",
            n_ticks=self._n_ticks, active_ticks=self._active_ticks,
            clipped_ticks=self._clipped_ticks, t_start_s=self._t0,
            t_stop_s=tr[-1].t_s if tr else _NAN, timing=self._timing(), transitions=tr,
            error=self._error, shutdown_errors=shutdown_errors,
            telemetry_path=None if self.telemetry is None else str(self.telemetry.path))

    # signals ----------------------------------------------------------------------------
    def _on_signal(self, signum, frame) -> None:
        if self._signal is not None and signum == signal.SIGINT and not self._shutting_down:
            raise KeyboardInterrupt  # second Ctrl-C: force (still ends at zero torque)
        if self._signal is None:
            self._signal = signum

    @contextlib.contextmanager
    def _signal_handlers(self, install: bool):
        if not install or threading.current_thread() is not threading.main_thread():
            yield
            return
        previous = {}
        try:
            for s in (signal.SIGINT, signal.SIGTERM):
                previous[s] = signal.signal(s, self._on_signal)
            yield
        finally:
            for s, h in previous.items():
                signal.signal(s, h if h is not None else signal.SIG_DFL)


# timing benchmark (`bfly bench`) ------------------------------------------------------
class _IdleController:
    """Zero torque, always ready: measures the loop's own timing."""

    telemetry_fields: tuple[str, ...] = ()

    def ready(self, t, enc, ball):
        return True, "bench"

    def step(self, t, enc, ball):
        return ControlOutput(0.0)


def measure_timing(rate_hz: float = 500.0, duration_s: float = 2.0,
                   telemetry_path: str | None = None, stream=None, realtime=None) -> dict:
    """Run the loop in real time (MonotonicClock) with a zero-torque controller on a
    `sim_hal.direct_drive.DirectDrive` frame, and return its timing.

    stream: a `firmware_py.stream.StreamConfig` to run the live stream too (its thread
    and Zenoh session), or None. Returns a dict: rate_hz, duration_s, n_ticks,
    lateness_p50_ms / _p99_ms / _max_ms, compute_p50_ms / _p99_ms / _max_ms, overruns,
    skipped_deadlines, exit_code, load_avg_1m (the machine's 1-minute load average at the
    end, for context), lateness_first_ms / lateness_max_rest_ms (tick 0 / the others),
    and with a stream stream_messages / stream_samples. realtime: a
    `firmware_py.realtime.RealtimeConfig` applied to this thread for the run (undone after);
    `realtime` in the result says what was applied and the warnings.
    Blocks for duration_s. (Imports sim_hal lazily: a bench tool, not run-time code.)
    """
    import os
    from hal.interfaces import MonotonicClock
    from sim_hal.direct_drive import DirectDrive
    from sim_hal.plant_protocol import RigidFramePlant

    clock = MonotonicClock()
    controller = _IdleController()
    cfg = LoopConfig(rate_hz=rate_hz, duration_s=duration_s)
    tel = open_loop_telemetry(telemetry_path, controller, cfg) if telemetry_path else None
    hub = sink = None
    if stream is not None:
        from firmware_py.stream import StreamHub
        hub = StreamHub(stream)
        sink = hub.robot("bench", 0, telemetry_columns(controller), rate_hz=rate_hz)
        hub.start()
    from firmware_py.realtime import RealtimeConfig, apply_realtime
    try:
        with DirectDrive(RigidFramePlant(), clock, record_max=16) as drive:
            rt = apply_realtime(realtime or RealtimeConfig())
            try:
                res = ControlLoop(drive, None, clock, controller, cfg, tel, sink=sink).run()
            finally:
                rt.restore()
    finally:
        if hub is not None:
            hub.close()
    out = {"rate_hz": float(rate_hz), "duration_s": float(duration_s)}
    out.update(res.timing.as_ms())
    out["realtime"] = rt.as_dict()
    if hub is not None:
        out.update(stream_messages=hub.messages_sent, stream_samples=sink.offered,
                   stream_error=hub.error)
    out["exit_code"] = int(res.exit_code)
    try:
        out["load_avg_1m"] = os.getloadavg()[0]
    except OSError:  # pragma: no cover
        out["load_avg_1m"] = _NAN
    return out


def bench_main(argv: Sequence[str] | None = None) -> int:
    """`bfly bench`: measure loop timing at one or more rates; prints one JSON line each.

    Options: --rate-hz R [R ...] (default 500 1000), --duration-s S (default 2),
    --telemetry DIR (also write telemetry, to include its cost). Returns 0, or 1 if a run
    did not end normally.
    """
    import argparse
    import os
    p = argparse.ArgumentParser(prog="bfly bench", description=bench_main.__doc__)
    p.add_argument("--rate-hz", type=float, nargs="+", default=[500.0, 1000.0])
    p.add_argument("--duration-s", type=float, default=2.0)
    p.add_argument("--telemetry", default=None, help="directory for telemetry files")
    args = p.parse_args(argv)
    rc = 0
    for r in args.rate_hz:
        path = os.path.join(args.telemetry, f"bench_{r:g}hz.csv") if args.telemetry else None
        out = measure_timing(r, args.duration_s, path)
        print(json.dumps(out), flush=True)
        rc |= int(out["exit_code"] != 0)
    return rc


if __name__ == "__main__":  # pragma: no cover
    sys.exit(bench_main())
