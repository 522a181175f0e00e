"""The real-time fleet: one OS process per robot, self-times over Zenoh on loopback.

Parent (`run_fleet_procs`): starts ``python -m tools.fleet_robot ...`` for each robot
at its launch time, sends SIGTERM at its stop time (a clean stop: the loop ends at zero
torque, the session closes, its liveliness token vanishes) or SIGKILL at its kill time, and
at the end stops the rest; then merges what the robots wrote into one `FleetResult` (the
same metrics as the lock-step fleet, `tools.fleet_metrics.fleet_metrics`;
`tools.fleet_records`). The robot process and what it records: `tools.fleet_robot`.

The clock scheme uses the machine's monotonic clock as the shared clock: tau* = t -
schedule origin (the parent's start), valid for processes on one machine (across machines
it needs a synchronized clock, e.g. PTP).

Cost: ~1-2 % of a core per robot at 200 Hz plus Zenoh; start-up ~0.6 s per process.
"""
from __future__ import annotations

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

from firmware_py.laws import LawConfig
from tools.common import Terminated, ignore_sigterm
from tools.fleet_hostile import ZenohHostile
from tools.fleet_metrics import FleetResult
from tools.fleet_plan import FleetSimConfig, plan_robots
from tools.fleet_records import merge_robot_records

REPO = Path(__file__).resolve().parents[1]


class _Proc:
    def __init__(self, plan, popen, csv_path, summary_path, out_path, err_path, t_launch):
        self.plan, self.popen = plan, popen
        self.csv, self.summary, self.out, self.err = csv_path, summary_path, out_path, err_path
        self.t_launch = t_launch


def _robot_command(cfg: FleetSimConfig, plan, fleet: str, listen: str, connect: list[str],
                   origin: float, t_end_abs: float, law_cfg: LawConfig, workdir: Path,
                   camera_rate_hz: float, stream=None, fleet_key: str | None = None) -> list[str]:
    cmd = [sys.executable, "-m", "tools.fleet_robot", "--fleet", fleet,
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
    events = _fleet_events(cfg, plans, hostile_at_s)
    run = _ProcFleet(cfg, law_cfg, wd, fleet, ep, camera_rate_hz, stream, fleet_key, progress,
                     hostile_forged, hostile_flood)
    attacker = None
    if attack is not None:           # before the robots: its start-up is not the attack
        attacker = _start_attack(fleet, list(run.ep.values()), attack, wd)
    origin = run.origin = time.monotonic() + 0.2
    if attacker is not None:
        attacker.start_at = origin + attack[0]
        _tell(attacker, f"{attacker.start_at!r}\n")
    run.t_end = origin + cfg.duration_s
    try:
        terminated_at = run.play(events, attacker)
    finally:
        if run.hostile is not None:
            run.hostile.close()
        attack_counts = _end_attack(attacker, wd, origin)
        _reap(run.procs)
    result = merge_robot_records(cfg, run.procs, origin, run.ev, table, law_cfg)
    if attack is not None:
        result.metrics["attack"] = attack_counts
    result.metrics["workdir"] = str(wd)
    result.metrics["fleet"] = fleet
    result.metrics["terminated_at_s"] = terminated_at
    result.metrics["failed_robots"] = failed_robots(result.metrics, run.ev)
    return result


def _fleet_events(cfg: FleetSimConfig, plans: list, hostile_at_s: float | None) -> list:
    """The run's events (t after the origin, order, kind, plan), in firing order: each
    robot's launch and its stop or kill (if before the end), the two hostile bursts."""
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
    return events


class _ProcFleet:
    """The parent's state of a process-fleet run: the robot processes, the events as they
    happened (`ev`), the hostile session. `origin` / `t_end`: monotonic s, set before the
    first event."""

    def __init__(self, cfg, law_cfg, wd: Path, fleet: str, ep: dict[int, str],
                 camera_rate_hz, stream, fleet_key, progress, hostile_forged: int,
                 hostile_flood: int) -> None:
        self.cfg, self.law_cfg, self.wd, self.fleet, self.ep = cfg, law_cfg, wd, fleet, ep
        self.camera_rate_hz, self.stream, self.fleet_key = camera_rate_hz, stream, fleet_key
        self.progress = progress
        self.hostile_forged, self.hostile_flood = hostile_forged, hostile_flood
        self.procs: dict[int, _Proc] = {}
        self.ev = {"launches": {}, "stops": {}, "kills": {}, "sync_off_s": None}
        self.launched_order: list[int] = []
        self.hostile: ZenohHostile | None = None
        self.origin = self.t_end = math.nan

    def play(self, events: list, attacker) -> float | None:
        """Carry out the events on time, then wait for the end (0.5 s after the attacker
        ends, if there is one). Returns when a SIGTERM to the parent stopped the run (s
        after the origin), else None."""
        t_end = self.t_end
        try:
            for t_ev, _, kind, p in events:
                _sleep_until(self.origin + t_ev)
                self.event(kind, p, time.monotonic() - self.origin)
            if math.isfinite(self.cfg.sync_off_at_s):
                self.ev["sync_off_s"] = self.cfg.sync_off_at_s
            if attacker is not None:            # the run ends 0.5 s after the attack
                while attacker.poll() is None and time.monotonic() < t_end:
                    time.sleep(0.05)
                t_end = min(t_end, time.monotonic() + 0.5)
            _sleep_until(t_end)
        except Terminated:
            # SIGTERM to the parent: stop the robots now (the caller), merge what they measured
            terminated_at = time.monotonic() - self.origin
            ignore_sigterm()
            self._say(f"t = {terminated_at:5.2f} s: SIGTERM - stopping the robots")
            return terminated_at
        return None

    def event(self, kind: str, p, now: float) -> None:
        """Carry out one event at `now` s after the origin."""
        if kind == "launch":
            self._launch(p, now)
        elif kind in ("stop", "kill"):
            self._signal(kind, p, now)
        elif kind == "hostile":
            if self.hostile is None:
                self.hostile = ZenohHostile(self.fleet, [self.ep[j] for j in self.launched_order])
                time.sleep(0.3)
            n = self.hostile.burst(forged=self.hostile_forged, flood=self.hostile_flood)
            self._say(f"t = {now:5.2f} s: hostile burst of {n} messages")

    def _say(self, line: str) -> None:
        if self.progress:
            self.progress(line)

    def _launch(self, p, now: float) -> None:
        """Start robot p's process, connected to the robots launched before it and alive."""
        wd, rid = self.wd, p.robot_id
        connect = [self.ep[j] for j in self.launched_order if self.procs[j].popen.poll() is None]
        cmd = _robot_command(self.cfg, p, self.fleet, self.ep[rid], connect, self.origin,
                             self.t_end, self.law_cfg, wd, self.camera_rate_hz, self.stream,
                             self.fleet_key)
        out = open(wd / f"robot_{rid}.out", "w")
        err = open(wd / f"robot_{rid}.err", "w")
        try:
            po = subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=err,
                                  stdin=subprocess.DEVNULL)
        finally:
            out.close()
            err.close()
        self.procs[rid] = _Proc(p, po, wd / f"robot_{rid}.csv", wd / f"robot_{rid}.json",
                                wd / f"robot_{rid}.out", wd / f"robot_{rid}.err", now)
        self.launched_order.append(rid)
        self.ev["launches"][rid] = p.launch_s       # planned (metrics groups)
        self.ev.setdefault("launched_at_s", {})[rid] = now
        self._say(f"t = {now:5.2f} s: launched robot {rid} (pid {po.pid})")

    def _signal(self, kind: str, p, now: float) -> None:
        """A planned stop (SIGTERM) or kill (SIGKILL) of robot p."""
        pr = self.procs.get(p.robot_id)
        if pr is not None and pr.popen.poll() is None:
            pr.popen.send_signal(signal.SIGTERM if kind == "stop" else signal.SIGKILL)
        self.ev["stops" if kind == "stop" else "kills"][p.robot_id] = now
        if pr is not None:
            self.ev.setdefault("signal_sent_at_abs_s", {})[p.robot_id] = now + self.origin
        self._say(f"t = {now:5.2f} s: {'SIGTERM' if kind == 'stop' else 'SIGKILL'} "
                  f"robot {p.robot_id}")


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
