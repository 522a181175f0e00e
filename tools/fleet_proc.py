"""The real-time fleet: one OS process per robot, self-times over Zenoh on loopback.

Parent (`run_fleet_procs`): starts ``python -m tools.fleet_proc robot ...`` for each robot
at its launch time, sends SIGTERM at its stop time (a clean stop: the loop ends at zero
torque, the session closes, its liveliness token vanishes) or SIGKILL at its kill time, and
at the end stops the rest; then merges what the robots wrote into one `FleetResult` (the
same metrics as the lock-step fleet, `tools.fleet_sim.fleet_metrics`).

Robot (`robot_main`): the robot's own controller in the production loop
(`firmware_py.loop.ControlLoop` on `MonotonicClock`) against its own simulated robot
(`ButterflyPlant` behind `sim_hal.direct_drive.DirectDrive` + `DirectBallSensor`, stepped by
elapsed real time), with its `FleetAgent` / `FleetController` (`firmware_py.fleet_agent`)
on a `ZenohFleet` node:
peer mode, listening on its own ``tcp/127.0.0.1:PORT`` and connecting to the robots launched
before it (gossip completes the mesh over those links), multicast scouting off. Each tick
it publishes its tau (rate-limited to 60 Hz by the exchange).

Every robot writes a compact CSV (every `record_dt_s`, flushed every 0.25 s, so a killed
robot leaves what it had): ``t_s`` (monotonic, shared by all processes on this machine),
``on_orbit``, ``status`` (PeerStatus), ``tau_s``, ``h_s``, ``s_s`` (the sliding variable),
``xi1_rad`` / ``xi2_rad_s`` / ``xi3_rad_s``, ``u_sync_nm``, ``nu``,
``ball_used`` / ``ball_rejected`` (estimator counts), ``active`` (its active peer ids,
``;``-separated); and at a clean exit a JSON summary (loop
result, exchange counters, how its count was settled, max |u_sync|).

The clock scheme uses the machine's monotonic clock as the shared clock: tau* = t -
schedule origin (the parent's start), valid for processes on one machine (across machines
it needs a synchronized clock, e.g. PTP).

With a `StreamConfig` (`bfly fleet` streams by default) each robot also publishes its live
telemetry stream (`firmware_py.stream`) for `bfly monitor`, with its active list and
exchange counters in the status.

Cost: ~1-2 % of a core per robot at 200 Hz plus Zenoh; start-up ~0.6 s per process.
"""
from __future__ import annotations

import argparse
import csv
import gc
import json
import math
import os
import select
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from firmware_py.fleet_wire import PeerStatus, SelfTimeMessage, encode
from tools.common import Terminated, ignore_sigterm
from firmware_py.fleet_auth import load_fleet_key
from firmware_py.laws import LawConfig
from firmware_py.fleet_agent import FleetAgent, FleetController, fleet_config
from sim_hal.orbit import initial_state
from tools.fleet_sim import FleetResult, FleetSimConfig, fleet_metrics, plan_robots

REPO = Path(__file__).resolve().parents[1]
CSV_COLUMNS = ("t_s", "on_orbit", "status", "tau_s", "h_s", "s_s", "xi1_rad", "xi2_rad_s",
               "xi3_rad_s", "u_sync_nm", "nu", "ball_used", "ball_rejected", "active")


# --------------------------------------------------------------------------- robot side
class _Recorder:
    """The robot's compact CSV: one row per record_dt_s of ticks, flushed every 0.25 s."""

    def __init__(self, path: str, record_dt_s: float) -> None:
        self.fh = open(path, "w", newline="")
        self.w = csv.writer(self.fh)
        self.w.writerow(CSV_COLUMNS)
        self.fh.flush()
        self.dt = record_dt_s
        self.next_t = -math.inf
        self.next_flush = -math.inf

    def maybe(self, t: float, agent: FleetAgent, exchange) -> None:
        if t < self.next_t:
            return
        self.next_t = t + self.dt
        tau, h, _ = agent.current()
        last = agent.ctl.last
        xi = ("", "", "") if last is None else tuple(f"{v:.6g}" for v in last[0].xi)
        self.w.writerow([f"{t:.6f}", int(agent.on_orbit), int(agent.status),
                         "" if tau is None else f"{tau:.6f}", "" if h is None else f"{h:.6f}",
                         "" if last is None or h is None else f"{last[1].s:.6g}", *xi,
                         "" if last is None else f"{last[1].u_sync:.6g}",
                         agent.ctl.tracker.counter.nu, agent.ctl.estimator.ball_used,
                         agent.ctl.estimator.rejected,
                         ";".join(map(str, exchange.active_peers(t)))])
        if t >= self.next_flush:
            self.fh.flush()
            self.next_flush = t + 0.25

    def close(self) -> None:
        self.fh.flush()
        self.fh.close()


def _robot_args(argv):
    p = argparse.ArgumentParser(prog="python -m tools.fleet_proc robot",
                                description="One fleet robot: controller + simulated robot "
                                            "in real time, self-times over Zenoh (loopback).")
    p.add_argument("--fleet", required=True)
    p.add_argument("--id", type=int, required=True, dest="robot_id")
    p.add_argument("--scheme", required=True, choices=["clock", "ring", "average"])
    p.add_argument("--listen", required=True)
    p.add_argument("--connect", action="append", default=[])
    p.add_argument("--rate", type=float, default=200.0, help="control rate, Hz")
    p.add_argument("--camera-rate", type=float, default=100.0, help="ball sensor rate, Hz")
    p.add_argument("--publish-rate", type=float, default=60.0)
    p.add_argument("--origin", type=float, required=True,
                   help="monotonic time of the shared schedule origin (clock scheme), s")
    p.add_argument("--tau0", type=float, help="initial self-time (ring/average), s")
    p.add_argument("--h0", type=float, help="initial lateness on the schedule (clock), s")
    p.add_argument("--inertia-error", type=float, default=0.0)
    p.add_argument("--friction", action="store_true")
    p.add_argument("--duration", type=float, default=60.0, help="safety cap on run time, s")
    p.add_argument("--sync-off-at", type=float, default=math.inf,
                   help="monotonic time at which the sync term goes off, s")
    p.add_argument("--join-wait", type=float, default=1.0)
    p.add_argument("--record-dt", type=float, default=0.02)
    p.add_argument("--law-json", default="{}", help="LawConfig fields as JSON")
    p.add_argument("--no-gc-freeze", action="store_true",
                   help="do not gc.freeze() the start-up objects before the loop")
    p.add_argument("--csv", required=True)
    p.add_argument("--summary", required=True)
    p.add_argument("--stream-connect", nargs="+", default=[], dest="stream_connect",
                   help="publish the live telemetry stream to these endpoints (bfly monitor)")
    p.add_argument("--stream-rate", type=float, default=50.0, dest="stream_rate")
    p.add_argument("--fleet-key", metavar="FILE", dest="fleet_key",
                   help="the fleet key (mode 0600): authenticated self-times")
    return p.parse_args(argv)


def _open_stream(a, node, clock, columns, torque_limit_nm: float):
    """(hub, sink) of the robot's live stream (None, None without --stream-connect); the
    status carries its fleet view: active list and exchange counters."""
    if not a.stream_connect:
        return None, None
    from firmware_py.stream import StreamConfig, StreamHub
    hub = StreamHub(StreamConfig(rate_hz=a.stream_rate, connect_endpoints=tuple(a.stream_connect)))
    sink = hub.robot(a.fleet, a.robot_id, columns, torque_limit_nm=torque_limit_nm, rate_hz=a.rate,
                     extra=lambda t: {"active": list(node.active_peers(clock.now())),
                                      **node.counters()})
    return hub.start(), sink


def robot_main(argv=None) -> int:
    """One robot process (see the module docstring). Prints "ready" when its session is
    open. Exit status: 0 normal end, 143 after SIGTERM, the loop's ExitCode otherwise,
    2 on bad arguments."""
    from firmware_py.controller import Controller
    from firmware_py.fleet_zenoh import ZenohFleet
    from firmware_py.loop import ControlLoop, LoopConfig
    from firmware_py.lifecycle import ExitCode
    from gains.models.butterfly import ButterflyParams
    from gains.table import GainTable
    from hal.interfaces import MonotonicClock
    from sim_hal.direct_drive import DirectBallSensor, DirectDrive
    from sim_hal.plant import ButterflyPlant, HeldOnOrbit, PlantConfig

    a = _robot_args(sys.argv[1:] if argv is None else argv)
    try:
        law_cfg = LawConfig(**json.loads(a.law_json))
        fcfg = fleet_config(a.fleet, a.robot_id, a.publish_rate, a.listen, tuple(a.connect))
        key = load_fleet_key(a.fleet_key) if a.fleet_key else None
        if (a.tau0 is None) == (a.h0 is None):
            raise ValueError("give exactly one of --tau0 (ring/average) or --h0 (clock)")
    except (ValueError, TypeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    clock = MonotonicClock()
    table = GainTable.default()
    params = ButterflyParams()
    rec = _Recorder(a.csv, a.record_dt)
    summary: dict = {"robot_id": a.robot_id, "pid": os.getpid(), "t_process_start_s": clock.now()}
    node = ZenohFleet(fcfg, clock, key=key)
    try:
        with node:
            print("ready", flush=True)
            t_start = clock.now()
            tau0 = a.tau0 if a.tau0 is not None else (t_start - a.origin) - a.h0
            theta0, nu0, x0 = initial_state(table, tau0)
            # held on its orbit (the lab's launch) until the controller's first torque, as
            # `bfly run` does: the set-up below (the stream's session, gc) takes 10-300 ms on
            # a loaded host, and a free plant would fall off its unstable orbit meanwhile
            s0 = tau0 - nu0 * table.period_s
            plant = HeldOnOrbit(ButterflyPlant(params, x0, PlantConfig(
                friction=a.friction, inertia_error=a.inertia_error), t0=s0), table)
            agent = FleetAgent(a.scheme, a.robot_id, node, schedule_origin_s=a.origin,
                               join_wait_s=a.join_wait)
            ctl = Controller(table, law_cfg, params=params, nu0=nu0, reference=agent)
            wrapped = FleetController(ctl, agent, a.sync_off_at,
                                      on_tick=lambda t, fc: rec.maybe(t, agent, node))
            loop_cfg = LoopConfig(rate_hz=a.rate, duration_s=a.duration,
                                  torque_limit_nm=law_cfg.torque_limit_nm)
            if not a.no_gc_freeze:
                # everything allocated so far (modules, numpy, zenoh, the table) is never
                # garbage: keep the collector from scanning it in the loop (a full pass
                # over it takes ~5-20 ms on this machine)
                gc.collect()
                gc.freeze()
            drive = DirectDrive(plant, clock, max_substep_s=2e-3, record_max=16)
            drive.open()
            try:
                ball = DirectBallSensor(drive, rate_hz=a.camera_rate)
                ball.open()
                try:
                    from firmware_py.loop import telemetry_columns
                    hub, sink = _open_stream(a, node, clock, telemetry_columns(wrapped),
                                             law_cfg.torque_limit_nm)
                    try:
                        res = ControlLoop(drive, ball, clock, wrapped, loop_cfg, sink=sink).run()
                    finally:
                        if hub is not None:
                            hub.close()
                finally:
                    ball.close()
            finally:
                summary["drive_close_error"] = _close_quietly(drive)
            tau, _, _ = agent.current()
            if tau is not None:
                node.publish(clock.now(), tau, PeerStatus.STOPPING, force=True)
            summary.update({
                "t_start_s": t_start, "tau0_s": tau0, "theta0_rad": theta0, "nu0": nu0,
                "t_on_orbit_s": wrapped.t_on_orbit, "loop": res.summary(),
                "diverged": None if res.exit_code in (ExitCode.OK, ExitCode.TERMINATED,
                                                      ExitCode.INTERRUPTED) else res.stop_reason,
                "join": agent.join, "final_status": agent.status.name,
                "max_abs_u_sync_nm": wrapped.max_abs_u_sync,
                "estimator": {"ball_used": ctl.estimator.ball_used,
                              "ball_rejected": ctl.estimator.rejected,
                              "ball_lost": ctl.estimator.ball_lost},
                "counters": node.counters()})
    finally:
        rec.close()
    import time as _time
    summary["cpu_s"] = _time.process_time()
    summary["wall_s"] = clock.now() - summary["t_process_start_s"]
    with open(a.summary, "w") as fh:
        json.dump(summary, fh, indent=1, default=str)
    code = int(res.exit_code)
    return 0 if code == int(ExitCode.OK) else code


def _close_quietly(drive) -> str | None:
    """Close the simulated drive; return (not raise) an error. DirectDrive's disarm/close
    integrate the plant up to now, which raises BallOff again once the ball has left the
    rim (the loop already stopped on it); the drive ends closed and disarmed anyway."""
    try:
        drive.close()
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


# --------------------------------------------------------------------------- hostile peer
class ZenohHostile:
    """A raw Zenoh session (loopback, multicast off) sending bad traffic to the fleet.

    burst(): garbage (bad magic, too short, bad version), a message whose key id does not
    match its payload, one on a malformed key, `forged` well-formed messages under
    `forged_id` with a foreign boot id and tau = 1e6 s, and a flood of `flood` messages
    under `flood_id`. A context manager; `close` is idempotent.
    """

    def __init__(self, fleet: str, connect: list[str]) -> None:
        import zenoh
        from firmware_py.fleet_zenoh import free_loopback_port, zenoh_config
        self.fleet = fleet
        cfg = fleet_config(fleet, 254, 60.0, f"tcp/127.0.0.1:{free_loopback_port()}",
                           tuple(connect))
        self.session = zenoh.open(zenoh_config(cfg))
        self.sent = 0

    def burst(self, forged_id: int = 1, flood_id: int = 200, forged: int = 30,
              flood: int = 2000) -> int:
        from firmware_py.fleet_zenoh import key_self_time
        f = self.fleet
        now = time.monotonic()
        good = encode(SelfTimeMessage(f, flood_id, 0, 7, now, now, PeerStatus.ACTIVE))
        bad_ver = bytearray(good)
        bad_ver[3] = 9
        puts = [(key_self_time(f, flood_id), b"XYZ" + bytes(45)),
                (key_self_time(f, flood_id), b"\x00short"),
                (key_self_time(f, flood_id), bytes(bad_ver)),
                (key_self_time(f, 7), good),                         # key id 7, payload 200
                (f"bfly/{f}/abc/self_time", good)]
        for j in range(forged):
            puts.append((key_self_time(f, forged_id), encode(SelfTimeMessage(
                f, forged_id, j, 0xBAD, now, 1e6, PeerStatus.ACTIVE))))
        for j in range(flood):
            puts.append((key_self_time(f, flood_id), encode(SelfTimeMessage(
                f, flood_id, j + 1, 0xF100D, now, now, PeerStatus.ACTIVE))))
        for key, payload in puts:
            self.session.put(key, payload)
        self.sent += len(puts)
        return len(puts)

    def close(self) -> None:
        s, self.session = self.session, None
        if s is not None:
            s.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# --------------------------------------------------------------------------- parent side
class _Proc:
    def __init__(self, plan, popen, csv_path, summary_path, out_path, err_path, t_launch):
        self.plan, self.popen = plan, popen
        self.csv, self.summary, self.out, self.err = csv_path, summary_path, out_path, err_path
        self.t_launch = t_launch


def _robot_command(cfg: FleetSimConfig, plan, fleet: str, listen: str, connect: list[str],
                   origin: float, t_end_abs: float, law_cfg: LawConfig, workdir: Path,
                   camera_rate_hz: float, stream=None, fleet_key: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "tools.fleet_proc", "robot", "--fleet", fleet,
           "--id", str(plan.robot_id), "--scheme", cfg.scheme, "--listen", listen,
           "--rate", repr(cfg.rate_hz), "--camera-rate", repr(camera_rate_hz),
           "--publish-rate", repr(cfg.publish_rate_hz), "--origin", repr(origin),
           "--inertia-error", repr(plan.inertia_error),
           "--duration", repr(max(1.0, t_end_abs - time.monotonic() + 5.0)),
           "--join-wait", repr(cfg.join_wait_s), "--record-dt", repr(min(cfg.record_dt_s, 0.02)),
           "--law-json", json.dumps(asdict(law_cfg)),
           "--csv", str(workdir / f"robot_{plan.robot_id}.csv"),
           "--summary", str(workdir / f"robot_{plan.robot_id}.json")]
    if math.isfinite(cfg.sync_off_at_s):
        cmd += ["--sync-off-at", repr(origin + cfg.sync_off_at_s)]
    cmd += ["--tau0", repr(plan.tau0_s)] if plan.tau0_s is not None else ["--h0", repr(plan.h0_s)]
    for ep in connect:
        cmd += ["--connect", ep]
    if cfg.friction:
        cmd.append("--friction")
    if stream is not None and stream.enabled:
        cmd += ["--stream-rate", repr(stream.rate_hz), "--stream-connect", *stream.connect_endpoints]
    if fleet_key:
        cmd += ["--fleet-key", str(fleet_key)]
    return cmd


def run_fleet_procs(cfg: FleetSimConfig, law_cfg: LawConfig = LawConfig(),
                    workdir: str | None = None, hostile_at_s: float | None = None,
                    camera_rate_hz: float = 100.0, progress=None,
                    fleet: str | None = None, hostile_forged: int = 30,
                    hostile_flood: int = 2000, stream=None, fleet_key: str | None = None,
                    attack: tuple | None = None) -> FleetResult:
    """Run the fleet as real-time robot processes; returns the merged FleetResult.

    Times in `cfg` are seconds after the start. hostile_at_s: a `ZenohHostile` bursts bad
    traffic at this time and 1 s later (`hostile_forged` messages forged under robot 1's
    id per burst: the others distrust that id for 2 s, FleetConfig.duplicate_hold_s;
    `hostile_flood` flood messages per burst - see the module docstring on what a large
    burst does to the robots' loops). stream: a `firmware_py.stream.StreamConfig`: every
    robot publishes its live telemetry stream there (None: no stream). fleet_key: the
    fleet key file (authenticated self-times, `firmware_py.fleet_auth`). attack:
    (t, d[, rate[, (spread, timeout)]]): a process without the key (`tools.fleet_attack`)
    forges, replays and impersonates from t for d s (rate rounds/s, default 20; with
    (spread, timeout): from when the robots' taus agree within spread s for 1 s, waiting
    at most timeout s after t); its counts and window (t_start_s, t_end_s after the
    origin) are in metrics["attack"]; the run ends 0.5 s after the attack (at the latest
    at cfg.duration_s). workdir: where the robots write (default: a fresh
    temporary directory, kept; its path is in metrics["workdir"]). Every child is reaped
    (SIGTERM, then SIGKILL after 10 s) even if this raises.
    """
    from firmware_py.fleet_zenoh import free_loopback_port
    from gains.table import GainTable
    table = GainTable.default()
    plans = plan_robots(cfg, table.period_s)
    # absolute: the robots run with the repository as their working directory
    wd = Path(workdir).absolute() if workdir else Path(tempfile.mkdtemp(prefix="bfly_fleet_"))
    wd.mkdir(parents=True, exist_ok=True)
    fleet = fleet or f"f{os.getpid()}x{int(time.monotonic() * 1000) % 100000}"
    ports = {p.robot_id: free_loopback_port() for p in plans}
    ep = {i: f"tcp/127.0.0.1:{port}" for i, port in ports.items()}
    events = []
    for p in plans:
        events.append((p.launch_s, 0, "launch", p))
        if p.stop_s < p.kill_s and p.stop_s < cfg.duration_s:
            events.append((p.stop_s, 1, "stop", p))
        elif p.kill_s < cfg.duration_s:
            events.append((p.kill_s, 1, "kill", p))
    if hostile_at_s is not None:
        events += [(hostile_at_s, 2, "hostile", None), (hostile_at_s + 1.0, 2, "hostile", None)]
    events.sort(key=lambda e: (e[0], e[1], e[3].robot_id if e[3] else -1))
    procs: dict[int, _Proc] = {}
    ev = {"launches": {}, "stops": {}, "kills": {}, "sync_off_s": None}
    launched_order: list[int] = []
    hostile = attacker = None
    if attack is not None:           # before the robots: its start-up is not the attack
        attacker = _start_attack(fleet, list(ep.values()), attack, wd)
    origin = time.monotonic() + 0.2
    if attacker is not None:
        attacker.start_at = origin + attack[0]
        _tell(attacker, f"{attacker.start_at!r}\n")
    t_end = origin + cfg.duration_s
    terminated_at = None
    try:
        for t_ev, _, kind, p in events:
            _sleep_until(origin + t_ev)
            now = time.monotonic() - origin
            if kind == "launch":
                connect = [ep[j] for j in launched_order if procs[j].popen.poll() is None]
                cmd = _robot_command(cfg, p, fleet, ep[p.robot_id], connect, origin, t_end,
                                     law_cfg, wd, camera_rate_hz, stream, fleet_key)
                out = open(wd / f"robot_{p.robot_id}.out", "w")
                err = open(wd / f"robot_{p.robot_id}.err", "w")
                try:
                    po = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=err,
                                          stdin=subprocess.DEVNULL)
                finally:
                    out.close()
                    err.close()
                procs[p.robot_id] = _Proc(p, po, wd / f"robot_{p.robot_id}.csv",
                                          wd / f"robot_{p.robot_id}.json",
                                          wd / f"robot_{p.robot_id}.out",
                                          wd / f"robot_{p.robot_id}.err", now)
                launched_order.append(p.robot_id)
                ev["launches"][p.robot_id] = p.launch_s       # planned (metrics groups)
                ev.setdefault("launched_at_s", {})[p.robot_id] = now
                if progress:
                    progress(f"t = {now:5.2f} s: launched robot {p.robot_id} (pid {po.pid})")
            elif kind in ("stop", "kill"):
                pr = procs.get(p.robot_id)
                if pr is not None and pr.popen.poll() is None:
                    pr.popen.send_signal(signal.SIGTERM if kind == "stop" else signal.SIGKILL)
                ev["stops" if kind == "stop" else "kills"][p.robot_id] = now
                if pr is not None:
                    ev.setdefault("signal_sent_at_abs_s", {})[p.robot_id] = now + origin
                if progress:
                    progress(f"t = {now:5.2f} s: {'SIGTERM' if kind == 'stop' else 'SIGKILL'} "
                             f"robot {p.robot_id}")
            elif kind == "hostile":
                if hostile is None:
                    hostile = ZenohHostile(fleet, [ep[j] for j in launched_order])
                    time.sleep(0.3)
                n = hostile.burst(forged=hostile_forged, flood=hostile_flood)
                if progress:
                    progress(f"t = {now:5.2f} s: hostile burst of {n} messages")
        if math.isfinite(cfg.sync_off_at_s):
            ev["sync_off_s"] = cfg.sync_off_at_s
        if attacker is not None:            # the run ends 0.5 s after the attack
            while attacker.poll() is None and time.monotonic() < t_end:
                time.sleep(0.05)
            t_end = min(t_end, time.monotonic() + 0.5)
        _sleep_until(t_end)
    except Terminated:
        # SIGTERM to the parent: stop the robots now (below), merge what they measured
        terminated_at = time.monotonic() - origin
        ignore_sigterm()
        if progress:
            progress(f"t = {terminated_at:5.2f} s: SIGTERM - stopping the robots")
    finally:
        if hostile is not None:
            hostile.close()
        attack_counts = _end_attack(attacker, wd, origin)
        _reap(procs)
    result = merge_robot_records(cfg, procs, origin, ev, table, law_cfg)
    if attack is not None:
        result.metrics["attack"] = attack_counts
    result.metrics["workdir"] = str(wd)
    result.metrics["fleet"] = fleet
    result.metrics["terminated_at_s"] = terminated_at
    result.metrics["failed_robots"] = failed_robots(result.metrics, ev)
    return result


def failed_robots(m: dict, events: dict) -> dict:
    """{robot id: why} for the robots that did not end as planned: an exit status other
    than 0, 143 or -15 (every robot still running at the end, or at a planned stop, is
    sent SIGTERM: 143 from its loop, -15 if it was still starting up) or -9 for a planned
    kill (SIGKILL), or a divergence in its summary."""
    out = {}
    kills = {str(k) for k in events.get("kills", {})}
    for rid, code in (m.get("exit_codes") or {}).items():
        if rid in kills and code == -signal.SIGKILL:
            continue
        if code not in (0, 143, -signal.SIGTERM):
            out[rid] = f"exit status {code}"
        elif (m.get("diverged") or {}).get(rid):
            out[rid] = f"diverged: {m['diverged'][rid]}"
    return out


def _start_attack(fleet: str, connect: list[str], attack: tuple, wd: Path):
    """`python -m tools.fleet_attack` (no fleet key), connecting to every robot's listen
    endpoint before they exist (Zenoh retries); it runs attack[1] s at attack[2] rounds
    per second (default 20) from the start time written to its stdin (`_tell`). Waits
    (up to 20 s) until its session is open, so that its start-up does not load the
    robots' start. Output in wd."""
    rate = attack[2] if len(attack) > 2 and attack[2] else 20.0
    cmd = [sys.executable, "-m", "tools.fleet_attack", "--fleet", fleet, "--duration",
           repr(attack[1]), "--start-at", "stdin", "--rate-hz", repr(rate),
           "--robots", str(len(connect))]
    if len(attack) > 3 and attack[3] is not None:
        cmd += ["--when-synced", repr(attack[3][0]), "--sync-timeout", repr(attack[3][1])]
    for e in connect:
        cmd += ["--connect", e]
    with open(wd / "attack.err", "w") as err:
        p = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=err,
                             stdin=subprocess.PIPE, text=True)
    ready, _, _ = select.select([p.stdout], [], [], 20.0)
    if not ready or p.stdout.readline().strip() != "ready":
        p.kill()
        raise RuntimeError(f"the attacker did not start: {(wd / 'attack.err').read_text()[-500:]}")
    return p


def _tell(p, text: str) -> None:
    try:
        p.stdin.write(text)
        p.stdin.flush()
    except OSError:
        pass


def _end_attack(p, wd: Path, origin: float) -> dict | None:
    """Wait for the attacker (killed if still running 5 s later); its JSON counts."""
    if p is None:
        return None
    try:
        out, _ = p.communicate(timeout=5.0)
    except subprocess.TimeoutExpired:
        p.kill()
        out, _ = p.communicate(timeout=5)
    (wd / "attack.out").write_text(out or "")
    try:
        res = json.loads(out.strip().splitlines()[-1])
        res["t_start_s"] = res["t_start_mono_s"] - origin
        res["t_end_s"] = res["t_end_mono_s"] - origin
        return res
    except (ValueError, IndexError, AttributeError, KeyError):
        return {"error": (wd / "attack.err").read_text()[-2000:]}


def _sleep_until(t_abs: float) -> None:
    while True:
        dt = t_abs - time.monotonic()
        if dt <= 0:
            return
        time.sleep(min(dt, 0.05))


def _reap(procs: dict[int, _Proc], grace_s: float = 10.0) -> None:
    for pr in procs.values():
        if pr.popen.poll() is None:
            pr.popen.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for pr in procs.values():
        try:
            pr.popen.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            pr.popen.kill()
            pr.popen.wait(timeout=5)


# --------------------------------------------------------------------------- merging
def read_robot_csv(path) -> dict:
    """A robot CSV as arrays: t_s, on_orbit, status, tau_s, h_s, u_sync_nm, nu (float,
    NaN where empty) and active (list of tuples of ids)."""
    cols = {k: [] for k in CSV_COLUMNS}
    try:
        with open(path, newline="") as fh:
            for row in csv.DictReader(fh):
                if row.get("active") is None:          # a torn last line (killed robot)
                    continue
                try:
                    vals = {k: float(row[k]) if row[k] != "" else math.nan
                            for k in CSV_COLUMNS[:-1]}
                except (TypeError, ValueError):
                    continue
                for k, v in vals.items():
                    cols[k].append(v)
                cols["active"].append(tuple(int(x) for x in row["active"].split(";") if x))
    except FileNotFoundError:
        pass
    out = {k: np.asarray(v, dtype=float) for k, v in cols.items() if k != "active"}
    out["active"] = cols["active"]
    return out


def merge_robot_records(cfg: FleetSimConfig, procs: dict[int, _Proc], origin: float,
                        events: dict, table, law_cfg: LawConfig = LawConfig()) -> FleetResult:
    """Resample every robot's CSV onto one grid (record_dt_s from the origin) and compute
    the fleet metrics; adds per-robot summaries, exit codes and the kill dropout times."""
    n = cfg.robots
    grid = np.arange(0.0, cfg.duration_s + 1e-9, cfg.record_dt_s)
    K = grid.size
    tau = np.full((n, K), np.nan)
    h = np.full((n, K), np.nan)
    u_sync = np.full((n, K), np.nan)
    counts = np.zeros((n, K), dtype=bool)
    status = np.zeros((n, K), dtype=np.int16)
    n_act = np.full((n, K), -1, dtype=np.int16)
    raw, summaries, counters, exit_codes = {}, {}, {}, {}
    for i, pr in procs.items():
        d = read_robot_csv(pr.csv)
        raw[i] = d
        exit_codes[str(i)] = pr.popen.returncode
        try:
            summaries[i] = json.loads(Path(pr.summary).read_text())
            counters[i] = summaries[i].get("counters", {})
        except (FileNotFoundError, json.JSONDecodeError):
            summaries[i] = None
            counters[i] = {}
        if d["t_s"].size == 0:
            continue
        t = d["t_s"] - origin
        j = np.searchsorted(t, grid, side="right") - 1        # last row at or before
        live = (j >= 0) & (grid <= t[-1] + 1e-9)
        jj = np.clip(j, 0, t.size - 1)
        on = live & (d["on_orbit"][jj] > 0) & np.isfinite(d["tau_s"][jj])
        ok = np.isfinite(d["tau_s"])
        if ok.sum() >= 2:
            tau[i] = np.where(on, np.interp(grid, t[ok], d["tau_s"][ok]), np.nan)
        h[i] = np.where(on, d["h_s"][jj], np.nan)
        u_sync[i] = np.where(on, d["u_sync_nm"][jj], np.nan)
        st = d["status"][jj].astype(int)
        status[i] = np.where(live, st, 0)
        contributing = np.isin(st, [int(s) for s in PeerStatus if s.contributing])
        counts[i] = on & contributing
        n_act[i] = np.where(live, [len(d["active"][k]) for k in jj], -1)
    series = {"t": grid, "tau": tau, "h": h, "u_sync": u_sync, "counts": counts,
              "status": status, "n_active_peers": n_act}
    from firmware_py.laws import sync_torque_bound
    law_k = max(law_cfg.k_late_s_per_rad, law_cfg.k_early_s_per_rad)
    extra = {
        "mode": "processes", "rate_hz": cfg.rate_hz,
        "exit_codes": exit_codes,
        "diverged": {str(i): (s or {}).get("diverged") for i, s in sorted(summaries.items())},
        "joins": {str(i): (s or {}).get("join") for i, s in sorted(summaries.items())},
        "max_abs_u_sync_nm": {str(i): (s or {}).get("max_abs_u_sync_nm")
                              for i, s in sorted(summaries.items())},
        "loop_timing": {str(i): ((s or {}).get("loop") or {}).get("timing")
                        for i, s in sorted(summaries.items())},
        "sync_torque_bound_nm": sync_torque_bound(table, law_k, law_cfg.rate_exponent),
        # CPU per robot process: its CPU time over its lifetime (includes start-up imports)
        "cpu_fraction_per_robot": {str(i): (round(s["cpu_s"] / s["wall_s"], 4) if s and s.get("wall_s") else None)
                                   for i, s in sorted(summaries.items())},
        "kill_dropout_s": dropout_times(raw, events.get("kills", {}), origin),
        "stop_dropout_s": dropout_times(raw, events.get("stops", {}), origin),
    }
    metrics = fleet_metrics(cfg, series, events, counters, extra)
    return FleetResult(metrics, series, events)


def dropout_times(raw: dict[int, dict], ends: dict[int, float], origin: float) -> dict:
    """For each ended robot j (at time te after origin) and each other robot i that had j
    in its active list before te: the time from te until i's first row without j
    ({str(j): {str(i): s or None}})."""
    out = {}
    for j, te in ends.items():
        row = {}
        for i, d in raw.items():
            if i == j or d["t_s"].size == 0:
                continue
            t = d["t_s"] - origin
            before = [k for k in range(t.size) if t[k] < te and j in d["active"][k]]
            if not before or t[-1] < te:          # never saw j, or ended before j did
                continue
            after = [k for k in range(t.size) if t[k] >= te and j not in d["active"][k]]
            row[str(i)] = float(t[after[0]] - te) if after else None
        out[str(j)] = row
    return out


# --------------------------------------------------------------------------- entry
def main(argv=None) -> int:
    """``python -m tools.fleet_proc robot ...`` (one robot process)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] != "robot":
        print("usage: python -m tools.fleet_proc robot --help", file=sys.stderr)
        return 2
    return robot_main(argv[1:])


if __name__ == "__main__":
    sys.exit(main())
