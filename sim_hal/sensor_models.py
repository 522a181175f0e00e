"""The simulated robot's ideal sensors: one ball channel and one encoder model.

Every simulated robot that does not render images (`bfly sim`, `compare`, `report`,
`robust`, the lock-step and process fleets, `bfly run --backend sim --camera ideal`,
`bfly sim-robot`'s UDP camera) measures its plant through these two classes, so their
delay, rate, noise and quantization mean the same everywhere:

- `BallChannel`: a camera without images. Exposures on a regular grid every 1 / rate_hz
  s; each is the plant's ball angle varphi at that instant plus white noise (1 sigma
  noise_rad, seeded), none inside a dropout interval; a sample becomes visible delay_s
  after its exposure. The caller feeds it the plant's varphi at each exposure instant -
  exactly (`sim_hal.direct_drive.DirectBallSensor` steps the plant to each instant) or
  from the plant's history (`sample_from`: `ButterflyPlant.state_at`).
- `EncoderModel`: the frame's encoder: the angle quantized to counts_per_rev, white noise
  on the velocity (seeded).

Times are seconds on the caller's clock. Not thread-safe: one caller thread per object.
"""
from __future__ import annotations

import collections
import math
import random

from hal.interfaces import BallSample

#: the lab plant's sensor noise, 1 sigma (every simulated robot's --noise / `noise=True`):
#: the ball's varphi as the camera pipeline reports it, rad (~0.2 deg)
BALL_NOISE_RAD = 0.0035
#: the frame's measured angular velocity, rad/s
VELOCITY_NOISE_RAD_S = 0.005
#: the encoder resolution of the lab robot (and of `bfly sim --noise`), counts per turn
COUNTS_PER_REV = 32768

_TWO_PI = 2.0 * math.pi
_EPS_S = 1e-12


class BallChannel:
    """The ideal ball channel (see the module docstring).

    rate_hz: exposures per second (> 0); delay_s: exposure-to-visible latency (>= 0);
    noise_rad: 1 sigma of the noise on varphi (0: exact); seed: of the noise;
    dropouts: ((t_from, t_to), ...) s, exposures in [t_from, t_to) give no sample;
    quality: the samples' quality field. Exposures at t_first + j / rate_hz, t_first the
    first multiple of the period at or after the `start` time.
    """

    def __init__(self, rate_hz: float, delay_s: float = 0.0, noise_rad: float = 0.0,
                 seed: int = 0, dropouts=(), quality: float = 1.0) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"ball channel rate_hz must be finite and > 0, got {rate_hz!r}")
        if not (math.isfinite(delay_s) and delay_s >= 0):
            raise ValueError(f"ball channel delay_s must be finite and >= 0, got {delay_s!r}")
        if not (math.isfinite(noise_rad) and noise_rad >= 0):
            raise ValueError(f"ball channel noise_rad must be finite and >= 0, got {noise_rad!r}")
        self.period_s = 1.0 / float(rate_hz)
        self.delay_s = float(delay_s)
        self.noise_rad = float(noise_rad)
        self.dropouts = tuple((float(a), float(b)) for a, b in dropouts)
        self.quality = float(quality)
        self._gauss = random.Random(seed).gauss
        self._t_first = math.inf
        self._j = 0
        self.next_exposure_s = math.inf     # the next exposure instant, s (inf before start)
        self._pending: collections.deque[BallSample] = collections.deque()
        self._latest: BallSample | None = None

    @property
    def started(self) -> bool:
        return self._t_first < math.inf

    def start(self, t_s: float) -> None:
        """The exposure grid begins at the first multiple of the period at or after t_s."""
        self._t_first = math.ceil(t_s / self.period_s - 1e-9) * self.period_s
        self._j = 0
        self.next_exposure_s = self._t_first

    def expose(self, t_s: float, varphi_rad: float, x_m: float = math.nan,
               y_m: float = math.nan) -> None:
        """The exposure due at `next_exposure_s` (<= t_s) with the plant's varphi then (NaN:
        no ball, no sample); the grid moves to the first instant strictly after t_s (a late
        caller gets one sample, never a burst)."""
        te = self.next_exposure_s
        if math.isfinite(varphi_rad) and not (self.dropouts and
                                               any(a <= te < b for a, b in self.dropouts)):
            if self.noise_rad:
                varphi_rad += self._gauss(0.0, self.noise_rad)
            self._pending.append(BallSample(te, x_m, y_m, self.quality, varphi_rad))
        j = math.floor((t_s - self._t_first) / self.period_s + 1e-9) + 1
        if j <= self._j:                  # max(self._j + 1, j) without the call (ints)
            j = self._j + 1
        self._j = j
        self.next_exposure_s = self._t_first + j * self.period_s

    def sample_from(self, now_s: float, varphi_at) -> None:
        """Every exposure due by now_s, each with varphi_at(t_exposure) (e.g. from the
        plant's history), in order."""
        if not self.started:
            self.start(now_s)
        while self.next_exposure_s <= now_s + _EPS_S:
            te = self.next_exposure_s
            self.expose(te, varphi_at(te))

    def take(self, now_s: float) -> list[BallSample]:
        """The samples that became visible by now_s (exposure + delay_s <= now_s), oldest
        first; the newest of them is `latest` from now on."""
        pend, out = self._pending, []
        lim = now_s + _EPS_S - self.delay_s
        while pend and pend[0].t <= lim:
            out.append(pend.popleft())
        if out:
            self._latest = out[-1]
        return out

    def latest(self, now_s: float) -> BallSample | None:
        """The newest sample visible at now_s (None before the first)."""
        pend = self._pending
        lim = now_s + _EPS_S - self.delay_s
        while pend and pend[0].t <= lim:
            self._latest = pend.popleft()
        return self._latest


class EncoderModel:
    """The frame's encoder: measure(angle, velocity) -> (angle quantized to counts_per_rev
    (None: exact), velocity + white noise of 1 sigma velocity_noise_rad_s (seeded))."""

    def __init__(self, counts_per_rev: int | None = None, velocity_noise_rad_s: float = 0.0,
                 seed: int = 0) -> None:
        if counts_per_rev is not None and int(counts_per_rev) <= 0:
            raise ValueError("counts_per_rev must be a positive integer or None")
        if not (math.isfinite(velocity_noise_rad_s) and velocity_noise_rad_s >= 0):
            raise ValueError("velocity_noise_rad_s must be finite and >= 0")
        self.counts_per_rev = None if counts_per_rev is None else int(counts_per_rev)
        self.velocity_noise_rad_s = float(velocity_noise_rad_s)
        self._q = None if counts_per_rev is None else _TWO_PI / self.counts_per_rev
        self._gauss = random.Random(seed).gauss

    def measure(self, angle_rad: float, velocity_rad_s: float) -> tuple[float, float]:
        q = self._q
        if q is not None:
            angle_rad = round(angle_rad / q) * q
        if self.velocity_noise_rad_s:
            velocity_rad_s += self._gauss(0.0, self.velocity_noise_rad_s)
        return angle_rad, velocity_rad_s
