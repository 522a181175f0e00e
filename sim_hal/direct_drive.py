"""A simulated motor driver and ball sensor without a bus (like ros2_control mock hardware).

`DirectDrive` is a `MotorDriver` that turns a `FramePlant` directly: the last written
torque is held (zero-order hold) and the plant is integrated in substeps of at most
`max_substep_s` up to the clock's time. It works on any `Clock`:

- on a clock with `add_listener` (SimClock) it steps as simulated time advances, so the
  world moves even while nobody reads (lock-step, faster than real time);
- on any clock (MonotonicClock too) `read()`/`write()` first bring the plant up to
  `clock.now()`, so in real time the plant is stepped by the elapsed time at each call.

Encoder samples are timestamped at the clock (the time the plant state corresponds to),
measured through `sim_hal.sensor_models.EncoderModel` (quantization to `counts_per_rev`,
velocity noise). For tests it records what it was told
(`writes`, `events`) and can inject failures (`inject_fault`, `hold_encoder`).

`DirectBallSensor` is the simulated ideal ball channel (`sim_hal.sensor_models.BallChannel`:
frame rate, delay, noise) on a DirectDrive: the plant is stepped to each exposure instant
exactly, and each sample is published `delay_s` after exposure, on the same clock.

Not thread-safe: call from the loop's thread (SimClock listeners run in that thread too).
"""
from __future__ import annotations

import collections
import math
from typing import Protocol

from hal.interfaces import (BallSample, BallSensor, Clock, DriveFault, DriveStatus,
                            EncoderSample, MotorDriver)
from sim_hal.plant_protocol import FramePlant
from sim_hal.sensor_models import (BALL_NOISE_RAD, VELOCITY_NOISE_RAD_S, BallChannel,
                                   EncoderModel)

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
        if not (math.isfinite(max_substep_s) and max_substep_s > 0):
            raise ValueError("max_substep_s must be finite and > 0")
        self.plant = plant
        self.clock = clock
        self.encoder = EncoderModel(counts_per_rev, velocity_noise_rad_s, seed)
        self.counts_per_rev = self.encoder.counts_per_rev
        self.max_substep_s = float(max_substep_s)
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

        Substeps of at most max_substep_s, ending at the observers' events. (The sum of
        the substeps falls an ulp short of the tick time on about one tick in six, and that
        rounding remainder is one more whole plant step of ~1e-16 s: skipping it is ~3 %
        faster, but changes the last bits of the state and, through the encoder's
        quantization, the realization of a noisy run - kept, for results that stay
        identical run to run and version to version.)"""
        if t_s <= self._t or self._plant_error is not None:
            return                        # up to date, or the plant failed: nothing to do
        plant, step, dt_max, u = self.plant, self.plant.step, self.max_substep_s, self._torque
        observers = tuple(self._observers)    # those of this call (none adds or removes one)
        t = self._t
        while t < t_s:
            t_next = t + dt_max
            if not t_next < t_s:              # min(t_s, t + dt_max), as min() evaluates it
                t_next = t_s
            for obs in observers:
                te = obs.next_event_s
                if t < te < t_next:
                    t_next = te
            try:
                step(u, t_next - t)
            except Exception as exc:      # e.g. BallOff: the drive faults, disarm stays safe
                self._plant_error = exc
                self._fault = f"plant failed: {exc}"
                self._status = DriveStatus.ERROR
                raise
            self._t = t = t_next
            for obs in observers:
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
        if not self._listening:           # a listening drive is moved by the clock itself
            self.sync(self.clock.now())
        if self._hold and self._held is not None:
            return self._held
        plant = self.plant
        q, v = self.encoder.measure(plant.frame_angle_rad, plant.frame_velocity_rad_s)
        s = EncoderSample(self._t, q, v, self._status, self._error_code)
        self._held = s
        return s

    def _write_hook(self, torque_nm: float) -> None:
        if not self._listening:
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
    """BallSensor reporting a DirectDrive's plant ball angle through a `BallChannel`.

    drive: the DirectDrive whose plant and clock it shares.
    rate_hz: exposures per second; exposures at t_first + j / rate_hz, where t_first is
      the first multiple of the period at or after the drive time at `open()`.
    delay_s: a sample becomes visible `delay_s` after its exposure (latency >= 0).
    centre_path: optional object with `r(varphi) -> metres` (gains CentrePath); if given,
      x_m/y_m are the ball centre in the plane (p = R(vartheta) r(varphi) e(varphi)),
      otherwise NaN. varphi_rad is always the plant's ball angle (+ noise).
    When the plant's ball angle is NaN (no ball), no sample is produced for that exposure.
    noise_rad: standard deviation of white noise on varphi (seeded with `seed`; 0 = exact).
    dropouts: ((t_from, t_to), ...) s without samples. keep: unused (kept for callers).
    """

    def __init__(self, drive: DirectDrive, rate_hz: float = 60.0, delay_s: float = 0.0,
                 quality: float = 1.0, centre_path=None, keep: int = 64,
                 noise_rad: float = 0.0, seed: int = 0, dropouts=()) -> None:
        self.drive = drive
        self.channel = BallChannel(rate_hz, delay_s, noise_rad, seed, dropouts, quality)
        self.period_s = self.channel.period_s
        self.delay_s = self.channel.delay_s
        self.centre_path = centre_path
        self._open = False

    @property
    def next_event_s(self) -> float:
        return self.channel.next_exposure_s if self._open else math.inf

    def observe(self, t_s: float, plant: FramePlant) -> None:
        ch = self.channel
        if t_s + _EPS_S < ch.next_exposure_s:
            return
        phi = plant.ball_angle_rad
        x = y = math.nan
        if self.centre_path is not None and math.isfinite(phi):
            r = float(self.centre_path.r(phi))
            a = phi - plant.frame_angle_rad          # inertial polar angle
            x, y = r * math.sin(a), r * math.cos(a)
        ch.expose(t_s, phi, x, y)

    def open(self) -> None:
        if self._open:
            return
        t = self.drive.t_s
        self.channel.start(t)
        self._open = True
        self.drive.add_observer(self)
        if self.channel.next_exposure_s <= t + _EPS_S:     # an exposure right now
            self.observe(t, self.drive.plant)

    def latest(self) -> BallSample | None:
        """The newest sample whose exposure + delay_s is at or before the clock's now."""
        drive = self.drive
        now = drive.clock.now()
        if not drive._listening:          # else the clock keeps the plant at now
            drive.sync(now)
        return self.channel.latest(now)

    def close(self) -> None:
        if self._open:
            self._open = False
            self.drive.remove_observer(self)


def direct_parts(plant, clock, *, camera_rate_hz: float, camera_delay_s: float = 0.0,
                 noise: bool = False, drive_seed: int = 0, ball_seed: int = 1,
                 max_substep_s: float = 2e-3, record_max: int = 16,
                 counts_per_rev: int | None = None, velocity_noise_rad_s: float | None = None,
                 ball_noise_rad: float | None = None):
    """The simulated robot every in-process simulated robot runs on (`bfly sim` and what
    runs it, `bfly run`'s sim fleet member, the `bfly fleet` lock-step and process robots):
    `plant` behind a `DirectDrive` stepped by `clock` (substeps <= max_substep_s, s: a
    host stall is integrated with the torque held, as on a rig) and its ideal ball
    channel, a `DirectBallSensor` (`sim_hal.sensor_models.BallChannel`) at camera_rate_hz,
    camera_delay_s late (rendering costs ~0.85 of a core per robot at 500 Hz, and several
    simulated robots share a PC). noise: the lab's sensor noise (`sim_hal.sensor_models`
    constants) on both, seeded; velocity_noise_rad_s / ball_noise_rad: other levels (1
    sigma) instead. Returns (drive, ball), both not yet opened."""
    if velocity_noise_rad_s is None:
        velocity_noise_rad_s = VELOCITY_NOISE_RAD_S if noise else 0.0
    if ball_noise_rad is None:
        ball_noise_rad = BALL_NOISE_RAD if noise else 0.0
    drive = DirectDrive(plant, clock, counts_per_rev=counts_per_rev, max_substep_s=max_substep_s,
                        record_max=record_max, velocity_noise_rad_s=velocity_noise_rad_s,
                        seed=drive_seed)
    ball = DirectBallSensor(drive, camera_rate_hz, camera_delay_s, noise_rad=ball_noise_rad,
                            seed=ball_seed)
    return drive, ball
