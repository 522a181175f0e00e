"""The configuration of a fleet run and its seeded plan (who starts when, where, with which
model error): `FleetSimConfig`, `RobotPlan`, `plan_robots`. Used by the lock-step fleet
(`tools.fleet_sim`) and the process fleet (`tools.fleet_runs`).

Initial conditions (`plan_robots`, seeded)
------------------------------------------
Every robot starts exactly on its orbit at the phase theta0 matching its initial self-time
tau0 = t*(theta0) + nu0 T. Lateness spread `spread_s`: the initial offsets are `spread_s`
evenly spaced over [-spread/2, +spread/2], in a seeded order, given to

- ``clock``: every robot (h0 = offset: positive = late on the shared schedule);
- ``ring`` / ``average``: the robots launched first (within `starter_window_s` of the first
  launch; tau0 = offset + (launch - first launch), so the offsets are those of the
  self-times at a common time), which keep their counts (a starter that finds another one
  already settled joins it by the rule above: nu_shift = 0 while the spread is below T/2,
  else it moves by whole periods to within T/2); each
  later robot starts with its own count (tau0 uniform in [0, T), seeded) and joins by the
  rule above.

Model differences: robot i's frame inertia is off by `inertia_errors[i]` (default seeded
uniform in +-`model_spread`), so free-running robots drift apart.
"""
from __future__ import annotations

import math
import random
from dataclasses import dataclass

from firmware_py.reference import SCHEMES
from gains.config_validation import require_finite, require_positive

NO_STOP = math.inf


@dataclass(frozen=True)
class FleetSimConfig:
    """One fleet run (lock-step or real-time processes). Units in names.

    robots: N (ids 0..N-1, the ring order). scheme: clock | ring | average.
    launch_s: per-robot launch times, s (() = all at 0). stop_s: per-robot clean stop times
    (inf = never; may be shorter than N). kill_s: per-robot crash times (lock-step: the
    robot vanishes, its liveliness lapses after the lease; processes: SIGKILL).
    duration_s: run length, s. rate_hz: control rate. spread_s: initial lateness spread, s
    (see the module docstring). seed. sync_off_at_s: the sync term is switched off on every
    robot at this time (inf = never). publish_rate_hz: self-time publication rate.
    link_delay_s / link_jitter_s / link_loss: the emulated network. join_wait_s: see the
    joiner rule. inertia_errors: per-robot relative frame-inertia errors (() = seeded
    uniform in +-model_spread). friction: viscous + Coulomb friction on every robot.
    camera_rate_hz (0 = control rate) / camera_delay_s / noise: the sensor models.
    record_dt_s: recording interval. sync_threshold_s: "synchronized" threshold on spread.
    starter_window_s: robots launched within this time of the first launch are starters
    (they get the spread offsets; the others are joiners).
    """

    robots: int = 6
    scheme: str = "average"
    launch_s: tuple[float, ...] = ()
    stop_s: tuple[float, ...] = ()
    kill_s: tuple[float, ...] = ()
    duration_s: float = 60.0
    rate_hz: float = 500.0
    spread_s: float = 4.0
    seed: int = 0
    sync_off_at_s: float = math.inf
    publish_rate_hz: float = 60.0
    link_delay_s: float = 0.002
    link_jitter_s: float = 0.001
    link_loss: float = 0.0
    join_wait_s: float = 1.0
    inertia_errors: tuple[float, ...] = ()
    model_spread: float = 0.02
    friction: bool = False
    camera_rate_hz: float = 0.0
    camera_delay_s: float = 0.0
    noise: bool = False
    record_dt_s: float = 0.05
    sync_threshold_s: float = 0.02
    starter_window_s: float = 0.5

    def __post_init__(self):
        if isinstance(self.robots, bool) or not isinstance(self.robots, int) \
                or not 1 <= self.robots <= 64:
            raise ValueError(f"robots must be an integer 1..64, got {self.robots!r}")
        if self.scheme not in SCHEMES:
            raise ValueError(f"unknown scheme {self.scheme!r}; choose one of {list(SCHEMES)}")
        for name in ("launch_s", "stop_s", "kill_s", "inertia_errors"):
            v = getattr(self, name)
            if len(v) > self.robots:
                raise ValueError(f"{name}: {len(v)} values for {self.robots} robots")
        if self.launch_s and len(self.launch_s) not in (1, self.robots):
            raise ValueError(f"launch_s: give 1 or {self.robots} times, got {len(self.launch_s)}")
        for t in self.launch_s:
            require_finite("launch_s", t)
            if t < 0:
                raise ValueError(f"launch times must be >= 0, got {t!r}")
        for name in ("stop_s", "kill_s"):
            for t in getattr(self, name):
                if math.isnan(t) or t < 0:
                    raise ValueError(f"{name} must be >= 0 (inf = never), got {t!r}")
        require_positive("duration_s", self.duration_s)
        require_positive("rate_hz", self.rate_hz)
        require_positive("spread_s", self.spread_s, allow_zero=True)
        require_positive("publish_rate_hz", self.publish_rate_hz)
        require_positive("link_delay_s", self.link_delay_s, allow_zero=True)
        require_positive("link_jitter_s", self.link_jitter_s, allow_zero=True)
        if not 0.0 <= self.link_loss < 1.0:
            raise ValueError(f"link_loss must be in [0, 1), got {self.link_loss!r}")
        require_positive("join_wait_s", self.join_wait_s)
        require_finite("inertia_errors", *self.inertia_errors)
        require_positive("model_spread", self.model_spread, allow_zero=True)
        require_positive("camera_rate_hz", self.camera_rate_hz, allow_zero=True)
        require_positive("camera_delay_s", self.camera_delay_s, allow_zero=True)
        require_positive("record_dt_s", self.record_dt_s)
        require_positive("sync_threshold_s", self.sync_threshold_s)
        require_positive("starter_window_s", self.starter_window_s, allow_zero=True)
        if math.isnan(self.sync_off_at_s):
            raise ValueError("sync_off_at_s must be a time or inf")

    def launch_of(self, i: int) -> float:
        if not self.launch_s:
            return 0.0
        return float(self.launch_s[0] if len(self.launch_s) == 1 else self.launch_s[i])

    def stop_of(self, i: int) -> float:
        return float(self.stop_s[i]) if i < len(self.stop_s) else NO_STOP

    def kill_of(self, i: int) -> float:
        return float(self.kill_s[i]) if i < len(self.kill_s) else NO_STOP


@dataclass(frozen=True)
class RobotPlan:
    """One robot's schedule and start. tau0_s: its self-time when it reaches the orbit
    (ring/average; clock: None, computed at launch from h0_s). h0_s: clock only, lateness at
    launch on the shared schedule. joiner: ring/average robot expected to pick its count."""

    robot_id: int
    launch_s: float
    stop_s: float
    kill_s: float
    inertia_error: float
    tau0_s: float | None
    h0_s: float | None
    joiner: bool


def plan_robots(cfg: FleetSimConfig, period_s: float) -> list[RobotPlan]:
    """The seeded per-robot plan (see the module docstring, "Initial conditions")."""
    rng = random.Random(cfg.seed)
    n = cfg.robots
    launches = [cfg.launch_of(i) for i in range(n)]
    first = min(launches)
    if cfg.scheme == "clock":
        starters = list(range(n))
    else:
        starters = [i for i in range(n) if launches[i] <= first + cfg.starter_window_s]
    m = len(starters)
    offsets = [0.0] if m == 1 else [cfg.spread_s * (j / (m - 1) - 0.5) for j in range(m)]
    rng.shuffle(offsets)
    off = dict(zip(starters, offsets))
    if cfg.inertia_errors:
        ierr = list(cfg.inertia_errors) + [0.0] * (n - len(cfg.inertia_errors))
    else:
        ierr = [rng.uniform(-cfg.model_spread, cfg.model_spread) for _ in range(n)]
    out = []
    for i in range(n):
        if cfg.scheme == "clock":
            tau0, h0, joiner = None, off[i], False
        elif i in off:        # offsets of the self-times at a common time
            tau0, h0, joiner = off[i] + (launches[i] - first), None, False
        else:
            tau0, h0, joiner = rng.uniform(0.0, period_s), None, True
        out.append(RobotPlan(i, launches[i], cfg.stop_of(i), cfg.kill_of(i), ierr[i], tau0,
                             h0, joiner))
    return out
