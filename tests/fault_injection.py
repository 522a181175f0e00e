"""Fault injection for the simulated robot: the hooks the fault matrix and the soak use.

Test support, not product code (it patches `time.time`): it lives with the tests and is
imported by them as `fault_injection` (tests/ is on the path through its conftest.py).

Everything here sits *outside* the controller, at the places a real fault enters: the
CAN bus (lost, late or corrupted frames, a drive that goes silent, an adapter that goes
away), the camera (dropouts, latency spikes, false detections, a ball that is gone), the
process (stalls, a step of the wall clock) and the control law (an exception, a NaN).
The controller, loop and driver under test are the unchanged production code.

CAN (lock-step, python-can `virtual`):
- `FaultyCanMotor`: the `sim` motor backend (`SimulatedCanMotor`: real `CanMotorDriver`
  + `SimulatedDrive`) with two extra hooks: `tx_filter(msg) -> msg | None` sees every
  frame the simulated drive sends (drop it, or replace it by a corrupted one), and
  `unplug()` shuts the controller's own bus down (a USB adapter pulled out).
- `PayloadCorruptor`: a tx_filter replacing chosen frames by corrupted ones (non-finite or
  absurd float32 values, wrong length, an axis state outside the protocol).
- `CanFaultSchedule`: a SimClock listener that switches the drive's bus faults
  (`SimDriveConfig.can_drop`, `can_delay_s`) on and off in time windows (bursts).
- `float_payload`: payload bytes of a DBC message with arbitrary float32 values
  (NaN/inf included), laid out from the DBC's signal positions.

Camera: `FaultyBallSensor` wraps any `BallSensor` (the ideal channel or the rendered
camera + tracker): dropouts, latency spikes (FIFO: later frames wait, as in a capture
queue), false detections (a sample of something else, an offset away), the ball gone
from a time on, and stalls of the whole process while the camera is read (the SimClock
jumps inside the tick). `hide_ball_at(sensor, clock, t)` makes a rendered camera's ball
invisible from t on (the frames keep coming, the tracker finds nothing).

Timing: `StallClock` (a SimClock that oversleeps: the process was not scheduled for a
while before a tick), `WallClock` (a context manager that steps `time.time()`; the loop
runs on monotonic time and must not notice).

Control law: `FaultyLaw` wraps a law (any callable) to raise or to return a NaN torque
from its n-th call on.

Dependencies: hal, sim_hal, python-can (no firmware_py, no tools). Nothing here reads
the wall clock except `WallClock`, which patches it.
"""
from __future__ import annotations

import dataclasses
import functools
import math
import struct
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Iterable, Sequence

from hal.can_codec import CMD_ID_BITS, CanSimpleCodec, default_codec
from hal.interfaces import BallSample, BallSensor, Clock, SimClock
from sim_hal.can_drive_config import SimDriveConfig
from sim_hal.sim_can_motor import SimulatedCanMotor

_CMD_MASK = (1 << CMD_ID_BITS) - 1


# --------------------------------------------------------------------------- CAN frames
@functools.lru_cache(maxsize=8)
def _dbc(path: str):
    import cantools
    return cantools.database.load_file(path, database_format="dbc", strict=True)


def _dbc_message(codec: CanSimpleCodec, name: str):
    return _dbc(str(codec.dbc_path)).get_message_by_name(name)


def float_payload(codec: CanSimpleCodec, name: str, values: dict[str, float]) -> bytes:
    """Payload of DBC message `name` with float32 signals set to `values` (any float,
    NaN and inf included; values beyond float32 become inf); other signals 0.

    The byte positions come from the DBC (start bit, 32-bit little-endian IEEE floats):
    this is how a drive with a firmware bug, or a corrupted frame, would look on the bus.
    """
    msg = _dbc_message(codec, name)
    zeros = {s.name: 0 for s in msg.signals}
    data = bytearray(codec.encode(0, name, zeros)[1])
    for sig_name, v in values.items():
        sig = msg.get_signal_by_name(sig_name)
        if not sig.is_float or sig.length != 32 or sig.byte_order != "little_endian" \
                or sig.start % 8:
            raise ValueError(f"{name}.{sig_name} is not a byte-aligned little-endian float32")
        try:
            raw = struct.pack("<f", v)
        except OverflowError:
            raw = struct.pack("<f", math.copysign(math.inf, v))
        data[sig.start // 8: sig.start // 8 + 4] = raw
    return bytes(data)


def message_name(codec: CanSimpleCodec, msg) -> str | None:
    """The DBC message name of a frame by its command id (None if unknown)."""
    cmd = msg.arbitration_id & _CMD_MASK
    for name in codec.message_names:
        if codec.cmd_id(name) == cmd:
            return name
    return None


def corrupted(codec: CanSimpleCodec, msg, kind: str):
    """A corrupted copy of frame `msg` (a `can.Message`).

    kind: "nan" (every float signal NaN), "inf" (+inf), "huge" (1e30: finite float32,
    physically absurd), "huge_last" (only the last float signal - the velocity of an
    encoder frame - is 1e30, the others keep their values), "short" (payload cut to 3
    bytes), "long_dlc" (the payload shifted by one byte - what a 9-byte frame would be on
    classic CAN: finite garbage values),
    "bad_state" (Heartbeat.Axis_State = 200, not a state of the protocol),
    "other_node" (the frame is re-addressed to node 37).
    """
    import can
    name = message_name(codec, msg)
    data = bytes(msg.data)
    arb = msg.arbitration_id
    if kind in ("nan", "inf", "huge", "huge_last"):
        v = {"nan": math.nan, "inf": math.inf, "huge": 1e30, "huge_last": 1e30}[kind]
        floats = [s for s in _dbc_message(codec, name).signals if s.is_float]
        if not floats:
            raise ValueError(f"{name} has no float signal to corrupt")
        keep = {}
        if kind == "huge_last":          # only the last float signal (e.g. the velocity)
            old = _dbc_message(codec, name).decode(data, decode_choices=False)
            keep = {s.name: old[s.name] for s in floats[:-1]}
            floats = floats[-1:]
        data = float_payload(codec, name, dict(keep, **{s.name: v for s in floats}))
    elif kind == "short":
        data = data[:3]
    elif kind == "long_dlc":
        data = bytes([0xA5]) + data[:-1]
    elif kind == "bad_state":
        sig = _dbc_message(codec, name).get_signal_by_name("Axis_State")
        b = bytearray(data)
        b[sig.start // 8] = 200
        data = bytes(b)
    elif kind == "other_node":
        arb = (37 << CMD_ID_BITS) | (arb & _CMD_MASK)
    else:
        raise ValueError(f"unknown corruption kind {kind!r}")
    return can.Message(arbitration_id=arb, data=data, is_extended_id=False,
                       timestamp=msg.timestamp)


@dataclass(frozen=True)
class Corruption:
    """Replace the first `count` frames named `message` sent at or after t_s by corrupted
    ones of `kind` (see `corrupted`)."""

    t_s: float
    message: str = "Get_Encoder_Estimates"
    kind: str = "nan"
    count: int = 1


class PayloadCorruptor:
    """A `FaultyCanMotor` tx_filter: corrupts chosen frames of the simulated drive.

    clock: the loop's clock (event times are on it). events: Corruption records.
    `log`: (clock time, message, kind) of every frame corrupted.
    """

    def __init__(self, clock: Clock, events: Iterable[Corruption] = (),
                 codec: CanSimpleCodec | None = None) -> None:
        self.clock = clock
        self.codec = codec or default_codec()
        self._events = [[e, e.count] for e in sorted(events, key=lambda e: e.t_s)]
        self.log: list[tuple[float, str, str]] = []

    def add(self, event: Corruption) -> None:
        self._events.append([event, event.count])
        self._events.sort(key=lambda ec: ec[0].t_s)

    def __call__(self, msg):
        if not self._events or msg.is_remote_frame:
            return msg
        now = self.clock.now()
        name = None
        for ec in self._events:
            ev, left = ec
            if ev.t_s > now:
                break
            if left <= 0:
                continue
            name = name or message_name(self.codec, msg)
            if name == ev.message:
                ec[1] -= 1
                self.log.append((now, name, ev.kind))
                self._events = [x for x in self._events if x[1] > 0]
                return corrupted(self.codec, msg, ev.kind)
        return msg


class _TxFilterBus:
    """The simulated drive's bus with every sent frame passed through `filt` first."""

    def __init__(self, bus, filt: Callable) -> None:
        self._bus, self._filt = bus, filt
        self.filtered_out = 0

    def send(self, msg, timeout: float | None = None) -> None:
        out = self._filt(msg)
        if out is None:
            self.filtered_out += 1
            return
        self._bus.send(out, timeout)

    def recv(self, timeout: float | None = None):
        return self._bus.recv(timeout)

    def shutdown(self) -> None:
        self._bus.shutdown()

    def __getattr__(self, name):
        return getattr(self._bus, name)


class FaultyCanMotor(SimulatedCanMotor):
    """`SimulatedCanMotor` with fault hooks (see the module doc).

    tx_filter: called with every frame the simulated drive sends; returns the frame to
    send (possibly a corrupted copy) or None to lose it. Other arguments as for
    SimulatedCanMotor; `channel` names the virtual channel (a third node may join it).
    """

    def __init__(self, plant, clock: Clock, drive_config: SimDriveConfig | None = None,
                 motor_config=None, channel: str = "",
                 tx_filter: Callable | None = None) -> None:
        super().__init__(plant, clock, drive_config, motor_config, channel)
        self.tx_filter = tx_filter
        self.unplugged_at: float | None = None

    def _drive_side_bus(self):
        """The drive's bus, wrapped by the tx filter."""
        raw = super()._drive_side_bus()
        return _TxFilterBus(raw, self.tx_filter) if self.tx_filter else raw

    def unplug(self) -> None:
        """The controller's CAN adapter goes away: its bus is shut down under the driver
        (every later send/receive fails, as with a pulled USB adapter)."""
        self.unplugged_at = self.clock.now()
        self._link.bus.shutdown()


@dataclass(frozen=True)
class BusWindow:
    """Bus faults of the simulated drive during [t0_s, t1_s): frame loss probability
    `can_drop` and extra delay `can_delay_s` (both directions)."""

    t0_s: float
    t1_s: float
    can_drop: float = 0.0
    can_delay_s: float = 0.0


class CanFaultSchedule:
    """A SimClock listener that sets the drive's bus faults from time windows.

    motor: the FaultyCanMotor / SimulatedCanMotor (its `drive` while open). base: the
    faults outside every window (default: the drive's config at the first advance).
    Windows may overlap: the largest drop and delay of the windows active at t apply.
    Resolution: one clock advance - a window [t0, t1) applies to the frames the drive
    sends or receives during the advances that end in it (at 500 Hz lock-step, a 6 ms
    window loses the 6 encoder frames of three ticks). Cost: O(1) per clock advance.
    """

    def __init__(self, motor: SimulatedCanMotor, windows: Sequence[BusWindow] = (),
                 base: SimDriveConfig | None = None) -> None:
        self.motor = motor
        self._pending = deque(sorted(windows, key=lambda w: w.t0_s))
        self._open: list[BusWindow] = []
        self.base = base
        self._active: tuple | None = None
        self.switches = 0

    def attach(self, clock: SimClock) -> "CanFaultSchedule":
        clock.add_listener(self)
        return self

    def __call__(self, t_from: float, t_to: float) -> None:
        drive = self.motor.drive
        if drive is None:
            return
        if self.base is None:
            self.base = drive.config
        while self._pending and self._pending[0].t0_s <= t_to:
            self._open.append(self._pending.popleft())
        if self._open:
            self._open = [w for w in self._open if t_to < w.t1_s]
        drop, delay = self.base.can_drop, self.base.can_delay_s
        for w in self._open:
            drop, delay = max(drop, w.can_drop), max(delay, w.can_delay_s)
        key = (drop, delay)
        if key != self._active:
            self._active = key
            self.switches += 1
            drive.config = dataclasses.replace(self.base, can_drop=drop, can_delay_s=delay)


# --------------------------------------------------------------------------- camera
class FaultyBallSensor(BallSensor):
    """A BallSensor wrapper injecting camera faults (times on the loop clock, s).

    inner: the real sensor (ideal channel or rendered camera + tracker).
    dropouts_s: [(t0, t1)]: samples exposed in [t0, t1) are never delivered.
    spikes_s: [(t0, t1, extra_s)]: samples exposed in [t0, t1) arrive extra_s later;
      delivery stays in exposure order (a late frame holds back the ones behind it).
    outliers_s: [(t, offset_rad)]: at the first call at or after t a false detection is
      delivered: a fresh sample (exposure = the newest real one + 1 us) whose varphi is
      offset_rad away (x, y rotated by it for samples that carry x, y).
    gone_at_s: from this exposure time on the ball is gone (no sample delivered).
    in_tick_stalls_s: [(t, stall_s)]: at the first read at or after t the process
      stalls: the SimClock jumps stall_s forward inside the tick (the world moves on).
    Counters: delivered, dropped, delayed, outliers_sent. `latest()` never blocks.
    """

    def __init__(self, inner: BallSensor, clock: Clock, *, dropouts_s=(), spikes_s=(),
                 outliers_s=(), gone_at_s: float | None = None, in_tick_stalls_s=()) -> None:
        self.inner, self.clock = inner, clock
        self.dropouts = tuple(tuple(d) for d in dropouts_s)
        self.spikes = tuple(tuple(s) for s in spikes_s)
        self._outliers = deque(sorted(tuple(o) for o in outliers_s))
        self._stalls = deque(sorted(tuple(s) for s in in_tick_stalls_s))
        self.gone_at = gone_at_s
        self._queue: deque = deque()          # (available_at, sample), FIFO
        self._last_inner_t: float | None = None
        self._last_avail = -math.inf
        self._latest: BallSample | None = None
        self.delivered = self.dropped = self.delayed = self.outliers_sent = 0
        self.stalled_s = 0.0

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def _extra(self, t: float) -> float:
        return max((e for a, b, e in self.spikes if a <= t < b), default=0.0)

    def latest(self) -> BallSample | None:
        clock = self.clock
        while self._stalls and self._stalls[0][0] <= clock.now():
            _, d = self._stalls.popleft()
            clock.advance(d)
            self.stalled_s += d
        now = clock.now()
        s = self.inner.latest()
        if s is not None and (self._last_inner_t is None or s.t > self._last_inner_t):
            self._last_inner_t = s.t
            if (self.gone_at is not None and s.t >= self.gone_at) or \
                    any(a <= s.t < b for a, b in self.dropouts):
                self.dropped += 1
            else:
                extra = self._extra(s.t)
                self.delayed += extra > 0
                avail = max(now + extra, self._last_avail)
                self._last_avail = avail
                self._queue.append((avail, s))
        while self._queue and self._queue[0][0] <= now:
            self._latest = self._queue.popleft()[1]
            self.delivered += 1
        if self._outliers and self._outliers[0][0] <= now and self._latest is not None:
            _, off = self._outliers.popleft()
            self._latest = _offset_sample(self._latest, off)
            self.outliers_sent += 1
        return self._latest


def _offset_sample(s: BallSample, off: float) -> BallSample:
    """A false detection: a sample 1 us newer than s, `off` rad away on the circle."""
    vp = None if s.varphi_rad is None else s.varphi_rad + off
    x, y = s.x_m, s.y_m
    if math.isfinite(x) and math.isfinite(y):
        c, sn = math.cos(off), math.sin(off)
        # inertial angle a = atan2(x, y) grows towards +x: rotate (y, x) by off
        x, y = y * sn + x * c, y * c - x * sn
    return BallSample(s.t + 1e-6, x, y, s.quality, vp)


def hide_ball_at(sensor, clock: SimClock, t_s: float) -> Callable:
    """From clock time t_s on, a rendered camera (`SimCameraSensor`) draws no ball: the
    ball is gone (fell off); frames keep arriving. Returns the listener (registered)."""
    def listener(t_from: float, t_to: float) -> None:
        if t_to >= t_s and not getattr(listener, "done", False):
            listener.done = True
            cfg = sensor.renderer.config
            scene = dataclasses.replace(cfg.scene, ball_level=cfg.scene.background_level,
                                        ball_limb_darkening=0.0)
            sensor.renderer.config = dataclasses.replace(cfg, scene=scene)
    clock.add_listener(listener)
    return listener


# --------------------------------------------------------------------------- timing
class StallClock(SimClock):
    """A SimClock whose `sleep_until` oversleeps: the process was not scheduled.

    stalls_s: [(at_s, duration_s)]: the first sleep_until(t) with t >= at_s returns at
    t + duration_s (the world - plant, drive, camera - moves on meanwhile). `stalled`:
    the (at, duration) pairs that fired.
    """

    def __init__(self, t0: float = 0.0, stalls_s: Iterable[tuple[float, float]] = ()) -> None:
        super().__init__(t0)
        self._stalls = deque(sorted(tuple(s) for s in stalls_s))
        self.stalled: list[tuple[float, float]] = []

    def sleep_until(self, t: float) -> None:
        extra = 0.0
        while self._stalls and self._stalls[0][0] <= t:
            at, d = self._stalls.popleft()
            extra += d
            self.stalled.append((at, d))
        super().sleep_until(t + extra)


class WallClock:
    """Step the wall clock (`time.time`) while the code under test runs.

    Use as a context manager; `step(seconds)` adds an offset to every later
    `time.time()` (the real wall clock can only be stepped by root; what matters is that
    code reading it sees the step). Restores `time.time` on exit. `steps`: the offsets.
    With a SimClock, `at(clock, [(t, seconds)])` schedules steps on simulated time.
    """

    def __init__(self) -> None:
        self.offset_s = 0.0
        self.steps: list[float] = []
        self._real = None
        self.calls = 0

    def step(self, seconds: float) -> None:
        self.offset_s += float(seconds)
        self.steps.append(float(seconds))

    def _time(self) -> float:
        self.calls += 1
        return self._real() + self.offset_s

    def at(self, clock: SimClock, steps: Iterable[tuple[float, float]]) -> None:
        pending = deque(sorted(tuple(s) for s in steps))

        def listener(t_from: float, t_to: float) -> None:
            while pending and pending[0][0] <= t_to:
                self.step(pending.popleft()[1])
        clock.add_listener(listener)

    def __enter__(self) -> "WallClock":
        self._real = time.time
        time.time = self._time
        return self

    def __exit__(self, *exc) -> None:
        time.time = self._real


# --------------------------------------------------------------------------- the law
class InjectedFault(RuntimeError):
    """The exception FaultyLaw raises."""


class FaultyLaw:
    """Wrap a control law: from call number `fail_at_call` (1-based) on, raise
    InjectedFault (mode "raise") or return its output with a NaN torque (mode "nan").
    Every other attribute is the wrapped law's (limits, sync switch, name)."""

    def __init__(self, law, fail_at_call: int, mode: str = "raise") -> None:
        if mode not in ("raise", "nan"):
            raise ValueError(f"mode must be raise or nan, got {mode!r}")
        self.__dict__["_law"] = law
        self.__dict__["_at"] = int(fail_at_call)
        self.__dict__["_mode"] = mode
        self.__dict__["calls"] = 0

    def __call__(self, *args, **kwargs):
        self.__dict__["calls"] += 1
        out = self._law(*args, **kwargs)
        if self.calls >= self._at:
            if self._mode == "raise":
                raise InjectedFault(f"injected fault in the law at call {self.calls}")
            if hasattr(out, "_replace"):                 # a LawOutput (NamedTuple)
                return out._replace(torque_nm=math.nan, request_nm=math.nan)
            return math.nan
        return out

    def __getattr__(self, name):
        return getattr(self._law, name)

    def __setattr__(self, name, value):
        setattr(self._law, name, value)


__all__ = ["float_payload", "message_name", "corrupted", "Corruption", "PayloadCorruptor",
           "FaultyCanMotor", "BusWindow", "CanFaultSchedule", "FaultyBallSensor",
           "hide_ball_at", "StallClock", "WallClock", "InjectedFault", "FaultyLaw"]
