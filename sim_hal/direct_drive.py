"""A simulated motor driver and ball sensor without a bus (like ros2_control mock hardware).

`DirectDrive` is a `MotorDriver` that turns a `FramePlant` directly: the last written
torque is held (zero-order hold) and the plant is integrated in substeps of at most
`max_substep_s` up to the clock's time. It works on any `Clock`:

- on a clock with `add_listener` (SimClock) it steps as simulated time advances, so the
  world moves even while nobody reads (lock-step, faster than real time);
- on any clock (MonotonicClock too) `read()`/`write()` first bring the plant up to
  `clock.now()`, so in real time the plant is stepped by the elapsed time at each call.

Encoder samples are timestamped at the clock (the time the plant state corresponds to),
with optional quantization to `counts_per_rev`. For tests it records what it was told
(`writes`, `events`) and can inject failures (`inject_fault`, `hold_encoder`).

`DirectBallSensor` reports the plant's ball angle at its own frame rate (exposures exactly
on its grid, the plant is stepped to each exposure instant) and publishes each sample
`delay_s` after exposure, on the same clock.

Not thread-safe: call from the loop's thread (SimClock listeners run in that thread too).
"""
from __future__ import annotations

import collections
import math
import random
from typing import Protocol

from hal.interfaces import (BallSample, BallSensor, Clock, DriveFault, DriveStatus,
                            EncoderSample, MotorDriver)
from sim_hal.plant_protocol import FramePlant

_TWO_PI = 2.0 * math.pi
_EPS_S = 1e-12


class PlantObserver(Protocol):
    """Something sampling the plant at its own instants (e.g. a simulated camera).

    next_event_s: the next clock time it wants to see the plant at (inf if none).
    observe(t_s, plant): called after each substep that ends at clock time t_s.
    """

    @property
    def next_event_s(self) -> float: ...

    def observe(self, t_s: float, plant: FramePlant) -> None: ...


class DirectDrive(MotorDriver):
    """MotorDriver backend that integrates a FramePlant in-process.

    plant: the simulated mechanism (`FramePlant`).
    clock: the loop's clock; plant time follows it from `open()` on.
    counts_per_rev: encoder resolution (None = exact angle). The velocity is the plant's
      (an ideal velocity estimate).
    max_substep_s: integration substep bound, s (<= 1 ms by default).
    record_max: how many writes/events to keep in `writes` / `events` (newest kept).
    velocity_noise_rad_s: standard deviation of white noise on the reported velocity
      (seeded with `seed`; 0 = exact).

    Attributes for tests: `writes` deque of (t_s, torque_nm) as received by the hook
    (i.e. after the base class zeroes torque when disarmed); `events` deque of
    (t_s, name) for open/arm/disarm/close/fault.
    """

    def __init__(self, plant: FramePlant, clock: Clock, counts_per_rev: int | None = None,
                 max_substep_s: float = 1e-3, record_max: int = 100_000,
                 velocity_noise_rad_s: float = 0.0, seed: int = 0) -> None:
        super().__init__()
        if not isinstance(plant, FramePlant):
            raise TypeError(f"plant must implement FramePlant, got {type(plant).__name__}")
        if counts_per_rev is not None and int(counts_per_rev) <= 0:
            raise ValueError("counts_per_rev must be a positive integer or None")
        if not (math.isfinite(max_substep_s) and max_substep_s > 0):
            raise ValueError("max_substep_s must be finite and > 0")
        self.plant = plant
        self.clock = clock
        self.counts_per_rev = None if counts_per_rev is None else int(counts_per_rev)
        self.max_substep_s = float(max_substep_s)
        self.velocity_noise_rad_s = float(velocity_noise_rad_s)
        self._rng = random.Random(seed)
        self.writes: collections.deque[tuple[float, float]] = collections.deque(maxlen=record_max)
        self.events: collections.deque[tuple[float, str]] = collections.deque(maxlen=record_max)
        self._t = clock.now()          # clock time the plant state corresponds to
        self._torque = 0.0
        self._status = DriveStatus.IDLE
        self._error_code = 0
        self._fault: str | None = None
        self._plant_error: Exception | None = None
        self._held: EncoderSample | None = None
        self._hold = False
        self._observers: list[PlantObserver] = []
        self._listening = False

    # simulated world ----------------------------------------------------------------
    @property
    def t_s(self) -> float:
        """Clock time the plant state corresponds to, s."""
        return self._t

    @property
    def torque_nm(self) -> float:
        """The torque currently held on the plant, N*m."""
        return self._torque

    def sync(self, t_s: float) -> None:
        """Integrate the plant with the held torque up to clock time t_s (no-op if past).

        Substeps of at most max_substep_s (+ _EPS_S: a remainder below _EPS_S joins the
        substep before it) end at the observers' events; an event within _EPS_S before a
        substep's end is seen at that end (observe accepts it there). The tick grid, the
        substeps' sums and the camera's exposure grid coincide up to rounding, and a
        separate substep for the rounding cost a whole plant step for ~1e-16 s on about
        one tick in six."""
        if t_s <= self._t or self._plant_error is not None:
            return                        # up to date, or the plant failed: nothing to do
        plant = self.plant
        while self._t < t_s:
            t_next = self._t + self.max_substep_s
            if t_next > t_s - _EPS_S:
                t_next = t_s
            for obs in self._observers:
                te = obs.next_event_s
                if self._t < te < t_next - _EPS_S:
                    t_next = te
            try:
                plant.step(self._torque, t_next - self._t)
            except Exception as exc:      # e.g. BallOff: the drive faults, disarm stays safe
                self._plant_error = exc
                self._fault = f"plant failed: {exc}"
                self._status = DriveStatus.ERROR
                raise
            self._t = t_next
            for obs in list(self._observers):
                obs.observe(t_next, plant)

    def _on_clock(self, t_from: float, t_to: float) -> None:
        try:
            self.sync(t_to)
        except Exception:
            # a clock listener must not raise into whoever moved the clock (other robots
            # share it in lock-step): the drive is in ERROR and `check` reports why
            pass

    def add_observer(self, obs: PlantObserver) -> None:
        self._observers.append(obs)

    def remove_observer(self, obs: PlantObserver) -> None:
        if obs in self._observers:
            self._observers.remove(obs)

    # failure injection (tests) --------------------------------------------------------
    def inject_fault(self, reason: str = "injected fault", error_code: int = 0x1) -> None:
        """From now on the drive reports ERROR and `check` raises DriveFault(reason)."""
        self._fault = reason
        self._error_code = int(error_code)
        self._status = DriveStatus.ERROR
        self._torque = 0.0
        self.events.append((self._t, "fault"))

    def hold_encoder(self, hold: bool = True) -> None:
        """While held, read() keeps returning the last sample (its timestamp ages), as
        when a bus goes silent."""
        self._hold = bool(hold)

    # MotorDriver hooks ----------------------------------------------------------------
    def _open_hook(self) -> None:
        self._t = self.clock.now()
        add = getattr(self.clock, "add_listener", None)
        if add is not None:
            add(self._on_clock)
            self._listening = True
        self.events.append((self._t, "open"))

    def _arm_hook(self) -> None:
        self.sync(self.clock.now())
        if self._fault is not None:
            raise DriveFault(f"cannot arm: {self._fault}")
        self._torque = 0.0
        self._status = DriveStatus.ARMED
        self.events.append((self._t, "arm"))

    def _read_hook(self) -> EncoderSample | None:
        self.sync(self.clock.now())
        if self._hold and self._held is not None:
            return self._held
        q = self.plant.frame_angle_rad
        cpr = self.counts_per_rev
        if cpr is not None:
            q = round(q * cpr / _TWO_PI) * _TWO_PI / cpr
        v = self.plant.frame_velocity_rad_s
        if self.velocity_noise_rad_s:
            v += self._rng.gauss(0.0, self.velocity_noise_rad_s)
        s = EncoderSample(self._t, q, v, self._status, self._error_code)
        self._held = s
        return s

    def _write_hook(self, torque_nm: float) -> None:
        self.sync(self.clock.now())
        self.writes.append((self._t, torque_nm))
        self._torque = torque_nm if self._fault is None else 0.0

    def _disarm_hook(self) -> None:
        self.sync(self.clock.now())
        self._torque = 0.0
        if self._fault is None:
            self._status = DriveStatus.IDLE
        self.events.append((self._t, "disarm"))

    def _close_hook(self) -> None:
        if self._listening:
            self.clock.remove_listener(self._on_clock)
            self._listening = False
        self.events.append((self._t, "close"))

    def check(self, now: float) -> None:
        """Raise DriveFault if a fault was injected."""
        if self._fault is not None:
            raise DriveFault(self._fault)


class DirectBallSensor(BallSensor):
    """BallSensor reporting a DirectDrive's plant ball angle at a frame rate, with delay.

    drive: the DirectDrive whose plant and clock it shares.
    rate_hz: exposures per second; exposures at t_first + j / rate_hz, where t_first is
      the first multiple of the period at or after the drive time at `open()`.
    delay_s: a sample becomes visible `delay_s` after its exposure (latency >= 0).
    centre_path: optional object with `r(varphi) -> metres` (gains CentrePath); if given,
      x_m/y_m are the ball centre in the plane (p = R(vartheta) r(varphi) e(varphi)),
      otherwise NaN. varphi_rad is always the plant's ball angle.
    When the plant's ball angle is NaN (no ball), no sample is produced for that exposure.
    noise_rad: standard deviation of white noise on varphi (seeded with `seed`; 0 = exact).
    """

    def __init__(self, drive: DirectDrive, rate_hz: float = 60.0, delay_s: float = 0.0,
                 quality: float = 1.0, centre_path=None, keep: int = 64,
                 noise_rad: float = 0.0, seed: int = 0) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError("rate_hz must be finite and > 0")
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ValueError("delay_s must be finite and >= 0")
        self.drive = drive
        self.period_s = 1.0 / float(rate_hz)
        self.delay_s = float(delay_s)
        self.quality = float(quality)
        self.centre_path = centre_path
        self.noise_rad = float(noise_rad)
        self._rng = random.Random(seed)
        self._j = 0
        self._t_first = math.inf
        self._pending: collections.deque[BallSample] = collections.deque(maxlen=keep)
        self._latest: BallSample | None = None
        self._open = False

    @property
    def next_event_s(self) -> float:
        return self._t_first + self._j * self.period_s if self._open else math.inf

    def observe(self, t_s: float, plant: FramePlant) -> None:
        te = self.next_event_s
        if t_s + _EPS_S < te:
            return
        phi = plant.ball_angle_rad
        if math.isfinite(phi):
            if self.noise_rad:
                phi += self._rng.gauss(0.0, self.noise_rad)
            x = y = math.nan
            if self.centre_path is not None:
                r = float(self.centre_path.r(phi))
                a = phi - plant.frame_angle_rad          # inertial polar angle
                x, y = r * math.sin(a), r * math.cos(a)
            self._pending.append(BallSample(te, x, y, self.quality, phi))
        # next exposure strictly after t_s (never a burst of exposures)
        self._j = max(self._j + 1, math.floor((t_s - self._t_first) / self.period_s + 1e-9) + 1)

    def open(self) -> None:
        if self._open:
            return
        t = self.drive.t_s
        self._t_first = math.ceil(t / self.period_s - 1e-9) * self.period_s
        self._j = 0
        self._open = True
        self.drive.add_observer(self)
        if self._t_first <= t + _EPS_S:     # an exposure right now
            self.observe(t, self.drive.plant)

    def latest(self) -> BallSample | None:
        """The newest sample whose exposure + delay_s is at or before the clock's now."""
        now = self.drive.clock.now()
        self.drive.sync(now)
        pend = self._pending
        while pend and pend[0].t + self.delay_s <= now + _EPS_S:
            self._latest = pend.popleft()
        return self._latest

    def close(self) -> None:
        if self._open:
            self._open = False
            self.drive.remove_observer(self)
