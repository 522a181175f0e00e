"""The lock-step fleet behind `bfly fleet --lockstep` (paper section V-B/V-C, Figs. 5-7).

N simulated robots in one process on one simulated clock (`hal.interfaces.SimClock`), each
the production `firmware_py.loop.ControlLoop` of `bfly run` (lifecycle, watchdogs, safety,
zero torque on every exit) around the robot's own `Controller` (estimator, phase, law (21))
built with its `firmware_py.fleet_agent.FleetAgent` as reference stage, against its own
`ButterflyPlant` behind `sim_hal.direct_drive.DirectDrive` (encoder every tick) and
`DirectBallSensor` (ball channel at the camera rate and delay), plus a `FleetExchange` on
the `EmulatedNetwork` (per-link delay, jitter, loss; emulated liveliness). The loops are
advanced together by `firmware_py.lockstep.LockstepExecutor`, so the fleet runs faster than
real time and is reproducible from its seed. The reference schemes and the joiner's period
count are `firmware_py.fleet_agent`'s (the same classes run over Zenoh in `bfly run
--fleet` and the process fleet).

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

Metrics (`fleet_metrics`, the JSON of `bfly fleet`)
---------------------------------------------------
The robots that *count* at a time are those live, on their orbit and with a contributing
status (ground truth, not any robot's view). Lateness relative to the active average:
rel_i = tau_i - mean(tau over counting robots); spread(t) = max_i |rel_i| (defined with >= 2
counting robots). Launch groups = the distinct launch times. For a group launched at L:
`t_on_orbit` = first time all of its robots count; its sync time is the first record time
after that from which spread < `sync_threshold_s` (0.02 s) holds until the next launch or
stop or the sync-off (or the end); t_sync = that time - L (None if it never does).
*Settling* after the last launch is at L_last + t_sync(L_last); `spread_after_last_launch_s`
= the max of spread(t) from then to the end or the sync-off (stops included: the rest must
stay synchronized).
`settling_time_s` = t_sync of the first group (from the initial spread).
"""
from __future__ import annotations

import math
import random
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from firmware_py.controller import Controller
from firmware_py.estimate import EstimatorConfig
from firmware_py.fleet_wire import PeerStatus, SelfTimeMessage, encode
from firmware_py.fleet_agent import TAU_RATE_MIN, FleetAgent, FleetController, fleet_config
from firmware_py.fleet_emulated import EmulatedNetwork, EmulatedNetworkConfig, LinkSpec
from firmware_py.laws import LawConfig, sync_torque_bound
from firmware_py.lifecycle import LifecycleState
from firmware_py.lockstep import LockstepExecutor
from firmware_py.loop import ControlLoop, LoopConfig
from firmware_py.reference import SCHEMES
from firmware_py.phase import convergence
from gains.models.butterfly import ButterflyParams
from gains.config_validation import require_finite, require_positive
from gains.table import GainTable
from hal.interfaces import SimClock
from sim_hal.ball_sensors import BALL_NOISE_RAD, VELOCITY_NOISE_RAD_S
from sim_hal.direct_drive import DirectBallSensor, DirectDrive
from sim_hal.orbit import initial_state
from sim_hal.plant import ButterflyPlant, PlantConfig

#: moved to firmware_py.fleet_agent / sim_hal.orbit; re-exported for the callers here
__all__ = ["FleetAgent", "FleetController", "TAU_RATE_MIN", "fleet_config", "initial_state",
           "FleetSimConfig", "RobotPlan", "plan_robots", "run_fleet_lockstep", "FleetResult",
           "fleet_metrics", "relative_lateness", "HostilePeer", "bench_lockstep",
           "aggregate_rejections", "active_timeline"]

TWO_PI = 2.0 * math.pi
NO_STOP = math.inf

# status codes in the recorded series (PeerStatus values; 0 = not live)
STATUS_NONE = 0


# --------------------------------------------------------------------------- config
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


# --------------------------------------------------------------------------- hostile peer
class HostilePeer:
    """Bad traffic injected into the emulated network during [t_start_s, t_end_s).

    Per tick to every live robot: `garbage_per_tick` malformed messages (bad magic, too
    short, bad version, NaN tau), `forged_per_tick` well-formed messages under
    `forged_id` (another robot's id, a foreign boot id, tau = 1e6 s), and a flood of
    `flood_per_tick` messages claiming id `flood_id` (tau plausible but a flood rate).
    Deliveries are direct injections (no liveliness token: an outsider).
    """

    def __init__(self, fleet: str = "lab", t_start_s: float = 5.0, t_end_s: float = 10.0,
                 forged_id: int = 1, flood_id: int = 200, garbage_per_tick: int = 1,
                 forged_per_tick: int = 1, flood_per_tick: int = 20) -> None:
        self.fleet, self.t0, self.t1 = fleet, t_start_s, t_end_s
        self.forged_id, self.flood_id = forged_id, flood_id
        self.ng, self.nf, self.nfl = garbage_per_tick, forged_per_tick, flood_per_tick
        self._seq = 0
        self.injected = 0

    def _payloads(self, t: float) -> list[bytes]:
        out = []
        good = encode(SelfTimeMessage(self.fleet, self.flood_id, 0, 7, t, t, PeerStatus.ACTIVE))
        bad_ver = bytearray(good)
        bad_ver[3] = 9
        nan_tau = bytearray(good)
        nan_tau[24:32] = np.float64(np.nan).tobytes()
        kinds = [b"XYZ" + bytes(45), b"\x00short", bytes(bad_ver), bytes(nan_tau)]
        for j in range(self.ng):
            out.append(kinds[(self._seq + j) % len(kinds)])
        for _ in range(self.nf):
            self._seq += 1
            out.append(encode(SelfTimeMessage(self.fleet, self.forged_id, self._seq, 0xBAD,
                                              t, 1e6, PeerStatus.ACTIVE)))
        for _ in range(self.nfl):
            self._seq += 1
            out.append(encode(SelfTimeMessage(self.fleet, self.flood_id, self._seq, 0xF100D,
                                              t, t, PeerStatus.ACTIVE)))
        return out

    def __call__(self, t: float, net: EmulatedNetwork) -> None:
        if not self.t0 <= t < self.t1:
            return
        payloads = self._payloads(t)
        for dst in net.robot_ids:
            for p in payloads:
                net.inject(dst, p, t + 0.0005)
                self.injected += 1


# --------------------------------------------------------------------------- one robot
class _SimRobot:
    """One lock-step robot: its plant behind a `DirectDrive` + `DirectBallSensor`, its
    `Controller` built with its `FleetAgent`, wrapped in a `FleetController`, in the
    production `ControlLoop` (stepped by the fleet's `LockstepExecutor`)."""

    def __init__(self, plan: RobotPlan, cfg: FleetSimConfig, table: GainTable,
                 law_cfg: LawConfig, est_cfg: EstimatorConfig, params: ButterflyParams,
                 net: EmulatedNetwork, fleet: str, clock: SimClock, t: float) -> None:
        self.plan = plan
        self.id = plan.robot_id
        tau0 = plan.tau0_s if plan.tau0_s is not None else t - plan.h0_s
        self.theta0, nu0, x0 = initial_state(table, tau0)
        seed = cfg.seed * 1000 + self.id
        self.plant = ButterflyPlant(params, x0, PlantConfig(
            friction=cfg.friction, inertia_error=plan.inertia_error, seed=seed), t0=t)
        self.drive = DirectDrive(self.plant, clock, counts_per_rev=32768 if cfg.noise else None,
                                 max_substep_s=1.0 / cfg.rate_hz, record_max=1,
                                 velocity_noise_rad_s=VELOCITY_NOISE_RAD_S if cfg.noise else 0.0, seed=seed + 1)
        self.drive.open()
        self.ball = DirectBallSensor(self.drive, cfg.camera_rate_hz or cfg.rate_hz,
                                     cfg.camera_delay_s, noise_rad=BALL_NOISE_RAD if cfg.noise else 0.0,
                                     seed=seed + 2)
        self.ball.open()
        self.ex = net.add(fleet_config(fleet, self.id, cfg.publish_rate_hz), t)
        self.agent = FleetAgent(cfg.scheme, self.id, self.ex, schedule_origin_s=0.0,
                                join_wait_s=cfg.join_wait_s)
        self.ctl = Controller(table, law_cfg, est_cfg, params, nu0=nu0, reference=self.agent)
        self.fc = FleetController(self.ctl, self.agent)
        self.loop = ControlLoop(self.drive, self.ball, clock, self.fc, LoopConfig(
            rate_hz=cfg.rate_hz, torque_limit_nm=law_cfg.torque_limit_nm, gc_freeze=False))
        self.diverged: str | None = None

    @property
    def active(self) -> bool:
        return self.loop.lifecycle.state is LifecycleState.ACTIVE

    @property
    def u(self) -> float:
        return self.fc.u

    @property
    def fields(self) -> dict:
        return self.fc.fields

    @property
    def max_abs_u_sync(self) -> float:
        return self.fc.max_abs_u_sync

    @property
    def max_abs_u(self) -> float:
        return self.fc.max_abs_u

    @property
    def counts(self) -> bool:
        """On its orbit with a contributing status (counts in the fleet's average)."""
        return self.active and self.agent.on_orbit and self.agent.status.contributing

    def close(self) -> None:
        self.ball.close()
        try:
            self.drive.close()
        except Exception:        # a failed plant: the drive ends closed anyway
            pass


# --------------------------------------------------------------------------- results
@dataclass
class FleetResult:
    """metrics: the JSON dict. series: t (K,), tau / h / u_sync (N, K) float (NaN = not
    live or no reference), counts (N, K) bool, status (N, K) int (PeerStatus, 0 = not live),
    n_active_peers (N, K) int (-1 = not live). events: launches/stops/kills/sync_off."""

    metrics: dict
    series: dict = field(repr=False)
    events: dict = field(default_factory=dict)


class _Recorder:
    def __init__(self, n: int, n_rec: int):
        self.t = np.full(n_rec, np.nan)
        self.tau = np.full((n, n_rec), np.nan)
        self.h = np.full((n, n_rec), np.nan)
        self.u_sync = np.full((n, n_rec), np.nan)
        self.counts = np.zeros((n, n_rec), dtype=bool)
        self.status = np.zeros((n, n_rec), dtype=np.int16)
        self.n_active = np.full((n, n_rec), -1, dtype=np.int16)
        self.k = 0

    def row(self, t: float, robots: dict[int, _SimRobot]) -> None:
        k = self.k
        if k >= self.t.size:
            return
        self.t[k] = t
        for i, r in robots.items():
            tau, h, _ = r.agent.current()
            self.status[i, k] = int(r.agent.status) if r.agent.on_orbit else int(PeerStatus.STARTING)
            self.n_active[i, k] = len(r.ex.active_peers(t))
            if r.active and r.agent.on_orbit and tau is not None:
                self.tau[i, k] = tau
                self.h[i, k] = np.nan if h is None else h
                self.u_sync[i, k] = r.ctl.last[1].u_sync if r.ctl.last else np.nan
                self.counts[i, k] = r.counts
        self.k += 1

    def series(self) -> dict:
        k = self.k
        return {"t": self.t[:k], "tau": self.tau[:, :k], "h": self.h[:, :k],
                "u_sync": self.u_sync[:, :k], "counts": self.counts[:, :k],
                "status": self.status[:, :k], "n_active_peers": self.n_active[:, :k]}


# --------------------------------------------------------------------------- the run
def _plan_events(t, cfg, pending, robots, gone, events, state, ex, net, observer, make):
    """Launches, planned stops/kills and the sync switch-off due at tick time t."""
    while pending and pending[0].launch_s <= t + 1e-12:
        p = pending.pop(0)
        if min(p.stop_s, p.kill_s) <= t:
            continue
        r = robots[p.robot_id] = make(p, t)
        ex.add(p.robot_id, r.loop)
        events["launches"][p.robot_id] = t
        if observer is not None:
            observer.launched(p.robot_id, r, t)
        if state["sync_off_done"]:
            r.agent.set_sync(False)
    for i in [i for i, r in robots.items() if min(r.plan.stop_s, r.plan.kill_s) <= t]:
        r = robots.pop(i)
        crashed = r.plan.kill_s <= r.plan.stop_s
        ex.remove(i, "killed by the plan" if crashed else "stopped by the plan")
        net.remove(i, t, crashed=crashed)
        events["kills" if crashed else "stops"][i] = t
        gone[i] = r
        if observer is not None:
            observer.removed(i, r, t, "kill" if crashed else "stop", "stopped by the plan")
    if not state["sync_off_done"] and t >= cfg.sync_off_at_s:
        state["sync_off_done"] = True
        events["sync_off_s"] = t
        for r in robots.values():
            r.agent.set_sync(False)


def run_fleet_lockstep(cfg: FleetSimConfig, table: GainTable | None = None,
                       law_cfg: LawConfig = LawConfig(),
                       est_cfg: EstimatorConfig = EstimatorConfig(),
                       params: ButterflyParams | None = None,
                       disturbance: Callable[[float, EmulatedNetwork], None] | None = None,
                       progress: Callable[[str], None] | None = None,
                       fleet: str = "lab", observer=None) -> FleetResult:
    """Simulate the fleet in lock-step; returns metrics, series and events.

    disturbance(t, net): called every tick before the robots (e.g. a `HostilePeer`).
    observer: e.g. `tools.fleet_stream.FleetStreams` (real-time pacing, live streams):
    launched(i, robot, t), tick(t, dt, robots), removed(i, robot, t, how, reason), close().
    Never raises on a diverging robot: it is removed (as a crash) and reported.
    """
    table = table or GainTable.default()
    params = params or ButterflyParams()
    table.check_plant(params)
    plans = plan_robots(cfg, table.period_s)
    dt = 1.0 / cfg.rate_hz
    n_ticks = int(round(cfg.duration_s * cfg.rate_hz))
    rec_every = max(1, int(round(cfg.record_dt_s * cfg.rate_hz)))
    rec = _Recorder(cfg.robots, n_ticks // rec_every + 2)
    clock = SimClock(0.0)
    net = EmulatedNetwork(EmulatedNetworkConfig(
        seed=cfg.seed, default_link=LinkSpec(cfg.link_delay_s, cfg.link_jitter_s,
                                             cfg.link_loss)))
    net.attach(clock)
    ex = LockstepExecutor(clock)
    robots: dict[int, _SimRobot] = {}
    gone: dict[int, _SimRobot] = {}
    pending = sorted(plans, key=lambda p: (p.launch_s, p.robot_id))
    events = {"launches": {}, "stops": {}, "kills": {}, "sync_off_s": None}
    diverged: dict[int, str | None] = {p.robot_id: None for p in plans}
    state = {"sync_off_done": False}
    t_wall = time.perf_counter()
    bar_set, per_s = getattr(progress, "set", None), max(1, int(cfg.rate_hz))
    try:
        for k in range(n_ticks):
            t = k * dt
            clock.sleep_until(t)                 # the world (plants, network) moves to t
            _plan_events(t, cfg, pending, robots, gone, events, state, ex, net, observer,
                         lambda p, t: _SimRobot(p, cfg, table, law_cfg, est_cfg, params, net,
                                                fleet, clock, t))
            if disturbance is not None:
                disturbance(t, net)
            for i in ex.tick(t):                 # one production-loop tick of every robot
                r = robots.pop(i)
                diverged[i] = r.diverged = ex.results[i].stop_reason
                net.remove(i, t, crashed=True)
                gone[i] = r
                if observer is not None:
                    observer.removed(i, r, t, "diverged", f"diverged: {r.diverged}")
            if k % rec_every == 0:
                rec.row(t, robots)
            if observer is not None:
                observer.tick(t, dt, robots)
            if k % per_s == 0 and bar_set is not None:
                bar_set(t)                       # a tools.progress.Progress bar
            if progress and k and k % int(10 * cfg.rate_hz) == 0:
                progress(f"t = {t:6.1f} s / {cfg.duration_s:g} s, {len(robots)} robots live")
        clock.sleep_until(n_ticks * dt)
    finally:
        ex.close()
        net.detach()
        for r in list(robots.values()) + list(gone.values()):
            r.close()
        if observer is not None:
            observer.close()
    wall = time.perf_counter() - t_wall
    everyone = {**gone, **robots}
    series = rec.series()
    counters = {i: r.ex.counters() for i, r in everyone.items()}
    extra = {
        "diverged": {str(i): diverged[i] for i in sorted(diverged)},
        "joins": {str(i): r.agent.join for i, r in sorted(everyone.items())},
        "max_abs_u_sync_nm": {str(i): r.max_abs_u_sync for i, r in sorted(everyone.items())},
        "max_abs_u_nm": {str(i): r.max_abs_u for i, r in sorted(everyone.items())},
        "sync_torque_bound_nm": sync_torque_bound(
            table, max(law_cfg.k_late_s_per_rad, law_cfg.k_early_s_per_rad), law_cfg.rate_exponent),
        "network": dict(net.counters),
        "mode": "lockstep", "rate_hz": cfg.rate_hz, "wall_s": wall,
        "speed_x_realtime": (n_ticks * dt) / wall if wall > 0 else None,
    }
    metrics = fleet_metrics(cfg, series, events, counters, extra)
    return FleetResult(metrics, series, events)


# --------------------------------------------------------------------------- metrics
def relative_lateness(series: dict) -> tuple[np.ndarray, np.ndarray]:
    """(rel (N, K): tau_i - mean tau over the counting robots, NaN where i does not count;
    spread (K,): max_i |rel_i|, NaN with fewer than 2 counting robots)."""
    tau, counts = series["tau"], series["counts"]
    m = counts & np.isfinite(tau)
    n = m.sum(axis=0)
    mean = np.where(n > 0, np.where(m, tau, 0.0).sum(axis=0) / np.maximum(n, 1), np.nan)
    rel = np.where(m, tau - mean, np.nan)
    with np.errstate(invalid="ignore"):
        spread = np.where(n >= 2, np.nanmax(np.where(m, np.abs(rel), -np.inf), axis=0), np.nan)
    return rel, spread


def _first_stays_below(t, spread, t_from, t_until, thr) -> float | None:
    """First record time >= t_from from which spread < thr until t_until (NaN = fine)."""
    idx = np.nonzero((t >= t_from - 1e-9) & (t < t_until - 1e-9))[0]
    if idx.size == 0:
        return None
    # the one convergence definition (firmware_py.phase.convergence), band = thr, no hold:
    # the window ends at the next launch/stop
    return convergence(t[idx], np.where(spread[idx] < thr, 0.0, np.inf), band_s=0.0, hold_s=0.0)["t_converge_s"]


def _oscillation(t, rel, ids, t_from, t_until, thr) -> dict:
    """Sign changes (with +-thr hysteresis) and overshoot of rel_i in [t_from, t_until)."""
    sel = (t >= t_from) & (t < t_until)
    crossings, overshoot = 0, 0.0
    for i in ids:
        r = rel[i, sel]
        r = r[np.isfinite(r)]
        if r.size == 0:
            continue
        sign, first, n = 0, 0, 0
        for v in r:
            s = 1 if v > thr else -1 if v < -thr else 0
            if s and sign and s != sign:
                n += 1
            if s:
                sign = s
                first = first or s
        crossings = max(crossings, n)
        if first:
            opp = -first * r
            overshoot = max(overshoot, float(opp.max()) if opp.max() > 0 else 0.0)
    return {"zero_crossings_max": crossings, "overshoot_s": overshoot}


def active_timeline(series: dict) -> list:
    """[(t, [ids counting])] at every change of the counting set."""
    t, counts = series["t"], series["counts"]
    out, prev = [], None
    for k in range(t.size):
        ids = [int(i) for i in np.nonzero(counts[:, k])[0]]
        if ids != prev:
            out.append([round(float(t[k]), 4), ids])
            prev = ids
    return out


def aggregate_rejections(counters: dict[int, dict]) -> dict:
    """{"total", "by_reason", "by_robot"} from each robot's exchange counters."""
    by_reason: dict[str, int] = {}
    by_robot = {}
    for i, c in sorted(counters.items()):
        rej = {k.split(".", 1)[1]: v for k, v in c.items() if k.startswith("rejected.")}
        by_robot[str(i)] = rej
        for k, v in rej.items():
            by_reason[k] = by_reason.get(k, 0) + v
    return {"total": sum(by_reason.values()), "by_reason": dict(sorted(by_reason.items())),
            "by_robot": by_robot,
            "accepted": {str(i): c.get("accepted", 0) for i, c in sorted(counters.items())},
            "flags": {str(i): {k: v for k, v in c.items() if k.startswith("flags.")}
                      for i, c in sorted(counters.items())}}


def _clock_metrics(cfg, series, events) -> dict:
    """clock scheme: per robot h = tau* - tau, time to the schedule; after sync off the
    range max_i tau_i - min_i tau_i at sync off and at the end and its mean growth rate."""
    t, h, tau = series["t"], series["h"], series["tau"]
    thr = cfg.sync_threshold_s
    off = events.get("sync_off_s")
    t_until = off if off is not None else math.inf
    out = {"t_sync_to_schedule_s": {}, "final_h_s": {}, "h_at_sync_off_s": {}}
    for i in range(tau.shape[0]):
        L = events["launches"].get(i)
        if L is None:
            continue
        hi = np.abs(h[i])
        ok = np.where(np.isfinite(hi), hi, np.inf)
        ts = _first_stays_below(t, ok, L, t_until, thr)
        out["t_sync_to_schedule_s"][str(i)] = None if ts is None else ts - L
        fin = np.nonzero(np.isfinite(h[i]))[0]
        out["final_h_s"][str(i)] = float(h[i, fin[-1]]) if fin.size else None
        if off is not None:
            k = np.searchsorted(t, off)
            out["h_at_sync_off_s"][str(i)] = float(h[i, k]) if k < t.size and np.isfinite(h[i, k]) else None
    if off is not None:
        m = series["counts"] & np.isfinite(tau)
        rng = np.where(m, tau, -np.inf).max(axis=0) - np.where(m, tau, np.inf).min(axis=0)
        after = np.nonzero((t >= off) & (m.sum(axis=0) >= 2))[0]
        if after.size:
            r0, r1 = float(rng[after[0]]), float(rng[after[-1]])
            dur = float(t[after[-1]] - t[after[0]])
            out["range_at_sync_off_s"] = r0
            out["range_at_end_s"] = r1
            out["drift_rate_after_sync_off"] = (r1 - r0) / dur if dur > 0 else None
    return out


def fleet_metrics(cfg: FleetSimConfig, series: dict, events: dict,
                  counters: dict[int, dict], extra: dict | None = None) -> dict:
    """The run's metrics (see the module docstring for every definition)."""
    t = series["t"]
    thr = cfg.sync_threshold_s
    rel, spread = relative_lateness(series)
    t_end = float(t[-1]) if t.size else 0.0
    launches = events["launches"]
    ends = sorted(set(events.get("stops", {}).values()) | set(events.get("kills", {}).values()))
    groups = sorted(set(round(v, 9) for v in launches.values()))
    off = events.get("sync_off_s")
    boundaries = sorted(set(groups) | set(ends) | ({off} if off is not None else set()))
    syncs = []
    for g in groups:
        ids = [i for i, v in launches.items() if round(v, 9) == g]
        nxt = min([b for b in boundaries if b > g + 1e-9], default=math.inf)
        counts = series["counts"]
        live_ids = [i for i in ids if counts[i].any()]
        on = None
        if live_ids:
            both = np.all(counts[live_ids], axis=0) & (t < nxt)
            k = np.nonzero(both & (t >= g))[0]
            on = float(t[k[0]]) if k.size else None
        ts = _first_stays_below(t, spread, on, nxt, thr) if on is not None else None
        entry = {"t_launch_s": g, "robots": sorted(ids),
                 "t_on_orbit_s": None if on is None else on - g,
                 "t_sync_s": None if ts is None else ts - g,
                 "window_s": (nxt if math.isfinite(nxt) else t_end) - g}
        if on is not None:
            entry.update(_oscillation(t, rel, range(rel.shape[0]), on,
                                      ts if ts is not None else nxt, thr))
        syncs.append(entry)
    last = syncs[-1] if syncs else None
    spread_after = None
    t_settle = None
    if last is not None and last["t_sync_s"] is not None:
        t_settle = last["t_launch_s"] + last["t_sync_s"]
        sel = (t >= t_settle) & np.isfinite(spread) & (t < (off if off is not None else math.inf))
        spread_after = float(spread[sel].max()) if sel.any() else None
    after_stops = []
    for te in ends:
        nxt = min([b for b in boundaries if b > te + 1e-9], default=math.inf)
        sel = (t >= te) & (t < nxt) & np.isfinite(spread)
        ts = _first_stays_below(t, spread, te, nxt, thr)
        after_stops.append({"t_s": te, "max_spread_s": float(spread[sel].max()) if sel.any() else None,
                            "t_sync_s": None if ts is None else ts - te})
    m = {
        "scheme": cfg.scheme, "robots": cfg.robots, "duration_s": t_end,
        "sync_threshold_s": thr,
        "settling_definition": ("a launch group is synchronized from the first record time "
                                "after all its robots count from which max_i |tau_i - mean "
                                "tau| < sync_threshold_s holds until the next launch/stop; "
                                "settling after the last launch is at that time"),
        "settling_time_s": syncs[0]["t_sync_s"] if syncs else None,
        "t_sync_after_launch_s": syncs,
        "t_settled_after_last_launch_s": t_settle,
        "spread_after_last_launch_s": spread_after,
        "spread_after_stops": after_stops,
        "final_spread_s": float(spread[np.isfinite(spread)][-1]) if np.isfinite(spread).any() else None,
        "active_timeline": active_timeline(series),
        "rejected_messages": aggregate_rejections(counters),
        "events": {"launches": {str(k): v for k, v in sorted(launches.items())},
                   "stops": {str(k): v for k, v in sorted(events.get("stops", {}).items())},
                   "kills": {str(k): v for k, v in sorted(events.get("kills", {}).items())},
                   "sync_off_s": events.get("sync_off_s")},
        "spread_s": cfg.spread_s, "seed": cfg.seed,
    }
    if cfg.scheme == "clock":
        m["clock"] = _clock_metrics(cfg, series, events)
    if extra:
        m.update(extra)
    return m


# --------------------------------------------------------------------------- bench, study
def bench_lockstep(robots: int = 6, sim_seconds: float = 20.0, rate_hz: float = 500.0,
                   scheme: str = "average") -> dict:
    """Lock-step fleet speed: `robots` robots launched together, `sim_seconds` simulated.

    Returns {"robots", "rate_hz", "sim_seconds", "wall_s", "speed_x_realtime",
    "robot_ticks_per_s", "final_spread_s", "diverged"} (for `bfly bench`).
    """
    cfg = FleetSimConfig(robots=robots, scheme=scheme, duration_s=sim_seconds,
                         rate_hz=rate_hz, spread_s=1.0)
    r = run_fleet_lockstep(cfg)
    m = r.metrics
    return {"robots": robots, "rate_hz": rate_hz, "sim_seconds": sim_seconds,
            "wall_s": m["wall_s"], "speed_x_realtime": m["speed_x_realtime"],
            "robot_ticks_per_s": robots * sim_seconds * rate_hz / m["wall_s"],
            "final_spread_s": m["final_spread_s"],
            "diverged": any(v is not None for v in m["diverged"].values())}
