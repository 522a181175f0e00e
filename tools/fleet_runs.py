"""A fleet of `bfly run` processes - the very command a lab runs on each robot's PC.

`run_fleet_of_runs(cfg, ...)` starts, for robot i of `cfg.robots`, on loopback address
127.0.0.(2+i) with explicit endpoints (it listens on its own address, connects to every
other robot's):

- sim (default): ``bfly run --backend sim --clock wall --fleet F --robot-id i --scheme S
  --zenoh-listen tcp/127.0.0.(2+i):P --zenoh-connect ...`` - the simulated robot in real
  time in one process;
- hil: ``bfly sim-robot`` (the simulated drive behind slcan over TCP and its ball over
  UDP) and ``bfly run --backend can`` against it - two processes per robot;

optionally a ``bfly clock --fleet F`` time master (scheme clock, time source master), and
test-only clock offsets/drifts per robot. Each `bfly run` writes its telemetry CSV and its
`--json` (with the `fleet` report). `merge_runs` maps every robot's loop time onto the host
monotonic clock (the JSON's `fleet.loop_clock_to_monotonic_s`), resamples on one grid and
computes the metrics of the lock-step fleet (`tools.fleet_metrics.fleet_metrics`): who counts
(ACTIVE, contributing status), spread = max_i |tau_i - mean tau|, settling. Children are
reaped (SIGTERM, then SIGKILL) even if this raises.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from firmware_py.fleet_wire import PeerStatus
from tools.fleet_metrics import FleetResult, fleet_metrics
from tools.fleet_plan import FleetSimConfig

REPO = Path(__file__).resolve().parents[1]
_CONTRIB = [int(s) for s in PeerStatus if s.contributing]


@dataclass(frozen=True)
class RunsPlan:
    """What to start. h0_s: per robot initial lateness (s). clock_offsets_s /
    clock_drifts_ppm: per robot test-only clock errors (() = none). time_source: clock
    scheme's source (system | master: a `bfly clock` process is started). hil: each robot
    a `bfly sim-robot` + `bfly run --backend can` pair. extra_args: added to every `bfly
    run`. port: the Zenoh port every robot listens on (its own address). camera_rate_hz /
    camera_delay_s: the simulated ball channel (sim backend; the process fleet's 100 Hz,
    no delay: with `bfly run`'s 60 Hz and 15 ms a robot launched at a slow phase can stall
    its ball before its estimator has converged - measured in the lock-step fleet).
    stagger_s: robot i starts i * stagger_s after the first (a process's start-up is its
    most CPU-hungry moment; h0 is on the shared clock, so the stagger does not change
    the initial lateness)."""

    h0_s: tuple[float, ...] = ()
    clock_offsets_s: tuple[float, ...] = ()
    clock_drifts_ppm: tuple[float, ...] = ()
    time_source: str = "system"
    hil: bool = False
    extra_args: tuple[str, ...] = ()
    port: int = 0
    camera_rate_hz: float = 100.0
    camera_delay_s: float = 0.0
    stagger_s: float = 0.5


def _bfly(*args) -> list[str]:
    return [sys.executable, "-m", "tools.cli", *map(str, args)]


def _free_port() -> int:
    from firmware_py.fleet_zenoh import free_loopback_port
    return free_loopback_port()


def robot_command(cfg: FleetSimConfig, plan: RunsPlan, i: int, fleet: str, port: int,
                  wd: Path, backend_args: list[str]) -> list[str]:
    n = cfg.robots
    me = f"tcp/127.0.0.{2 + i}:{port}"
    cmd = _bfly("run", *backend_args, "--fleet", fleet, "--robot-id", i, "--scheme", cfg.scheme,
                "--zenoh-listen", me, "--rate", cfg.rate_hz, "--duration", cfg.duration_s,
                "--join-wait", cfg.join_wait_s,
                "--telemetry", wd / f"telemetry_{i}.csv", "--json", wd / f"run_{i}.json",
                "--quiet", "--no-stream")
    for j in range(n):
        if j != i:
            cmd += ["--zenoh-connect", f"tcp/127.0.0.{2 + j}:{port}"]
    h0 = plan.h0_s[i] if i < len(plan.h0_s) else 0.0
    cmd.append(f"--h0={h0!r}")
    if cfg.scheme == "clock":
        cmd += ["--time-source", plan.time_source]
    if i < len(plan.clock_offsets_s) and plan.clock_offsets_s[i]:
        cmd.append(f"--clock-offset={plan.clock_offsets_s[i]!r}")
    if i < len(plan.clock_drifts_ppm) and plan.clock_drifts_ppm[i]:
        cmd.append(f"--clock-drift-ppm={plan.clock_drifts_ppm[i]!r}")
    return cmd + list(plan.extra_args)


def _popen(cmd, wd: Path, name: str) -> subprocess.Popen:
    out = open(wd / f"{name}.out", "w")
    err = open(wd / f"{name}.err", "w")
    try:
        return subprocess.Popen(cmd, cwd=REPO, stdout=out, stderr=err, stdin=subprocess.DEVNULL,
                                start_new_session=False)
    finally:
        out.close()
        err.close()


def _hil_pair(i: int, wd: Path, procs: dict, cfg: FleetSimConfig) -> list[str]:
    """Start robot i's `bfly sim-robot` (slcan over TCP, ball over UDP, on 127.0.0.1);
    return the `bfly run --backend can` arguments that drive it."""
    can_port, ball_port, src_port = _free_port(), _free_port(), _free_port()
    procs[f"sim_robot_{i}"] = _popen(_bfly(
        "sim-robot", "--listen", f"127.0.0.1:{can_port}", "--ball-send", f"127.0.0.1:{ball_port}",
        "--ball-source", f"127.0.0.1:{src_port}", "--duration", cfg.duration_s + 60.0,
        "--seed", i), wd, f"sim_robot_{i}")
    return ["--backend", "can", "--can-interface", "slcan", "--can-channel",
            f"socket://127.0.0.1:{can_port}", "--ball", "udp", "--ball-listen",
            f"127.0.0.1:{ball_port}", "--ball-from", f"127.0.0.1:{src_port}"]


def _wait_ready(wd: Path, n: int, timeout_s: float = 30.0) -> None:
    """Until every `bfly sim-robot` printed SIM_ROBOT_READY (it serves its port)."""
    t_end = time.monotonic() + timeout_s
    for i in range(n):
        f = wd / f"sim_robot_{i}.out"
        while time.monotonic() < t_end:
            if f.exists() and "SIM_ROBOT_READY" in f.read_text():
                break
            time.sleep(0.1)
        else:
            raise RuntimeError(f"bfly sim-robot {i} did not start (see {f})")


def run_fleet_of_runs(cfg: FleetSimConfig, plan: RunsPlan = RunsPlan(), workdir=None,
                      fleet: str | None = None, progress=None) -> FleetResult:
    """Start the fleet (see the module docstring), wait for every robot to end (its
    --duration), merge. Returns the FleetResult (metrics["runs"]: each robot's JSON)."""
    import tempfile
    wd = Path(workdir or tempfile.mkdtemp(prefix="bfly_fleet_runs_"))
    wd.mkdir(parents=True, exist_ok=True)
    fleet = fleet or f"r{os.getpid()}x{int(time.monotonic() * 1000) % 100000}"
    port = plan.port or _free_port()
    procs: dict[str, subprocess.Popen] = {}
    try:
        if cfg.scheme == "clock" and plan.time_source == "master":
            procs["clock"] = _popen(_bfly("clock", "--fleet", fleet, "--zenoh-listen",
                                          f"tcp/127.0.0.1:{port}"), wd, "clock")
            plan = RunsPlan(**{**plan.__dict__, "extra_args": tuple(plan.extra_args) + (
                "--zenoh-connect", f"tcp/127.0.0.1:{port}")})
        hil = {i: _hil_pair(i, wd, procs, cfg) for i in range(cfg.robots)} if plan.hil else {}
        if hil:
            _wait_ready(wd, cfg.robots)
        for i in range(cfg.robots):
            if i:
                time.sleep(plan.stagger_s)
            backend = hil[i] if plan.hil else \
                ["--backend", "sim", "--clock", "wall", "--camera-rate", plan.camera_rate_hz,
                 "--delay", plan.camera_delay_s]
            procs[f"robot_{i}"] = _popen(robot_command(cfg, plan, i, fleet, port, wd, backend),
                                         wd, f"robot_{i}")
            if progress:
                progress(f"started robot {i} (pid {procs[f'robot_{i}'].pid}) on 127.0.0.{2 + i}")
        t_end = time.monotonic() + cfg.duration_s + 60.0
        for i in range(cfg.robots):
            p = procs[f"robot_{i}"]
            p.wait(timeout=max(1.0, t_end - time.monotonic()))
    finally:
        _reap(procs)
    res = merge_runs(cfg, wd)
    res.metrics.update(workdir=str(wd), fleet=fleet,
                       exit_codes={k: p.returncode for k, p in procs.items()})
    return res


def _reap(procs: dict, grace_s: float = 10.0) -> None:
    for p in procs.values():
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in procs.values():
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait(timeout=5)


def merge_runs(cfg: FleetSimConfig, wd: Path, record_dt_s: float | None = None) -> FleetResult:
    """Every robot's telemetry on one monotonic-time grid -> FleetResult (module doc)."""
    from firmware_py.lifecycle import LifecycleState
    from firmware_py.telemetry import read_columns
    dt = record_dt_s or cfg.record_dt_s
    runs, data, counters = {}, {}, {}
    for i in range(cfg.robots):
        try:
            runs[i] = json.loads((wd / f"run_{i}.json").read_text())
        except (OSError, json.JSONDecodeError):
            runs[i] = None
        try:
            d = read_columns(wd / f"telemetry_{i}.csv", ("t_start_s", "state", "tau", "h",
                                                         "u_sync", "fleet_status", "fleet_sources"))
        except Exception:
            continue
        off = ((runs[i] or {}).get("fleet") or {}).get("loop_clock_to_monotonic_s", 0.0)
        d["t_mono"] = d["t_start_s"] + off
        data[i] = d
        counters[i] = ((runs[i] or {}).get("fleet") or {}).get("counters", {})
    if not data:
        raise RuntimeError(f"no robot telemetry in {wd}")
    t0 = min(float(d["t_mono"][0]) for d in data.values())
    t1 = max(float(d["t_mono"][-1]) for d in data.values())
    grid = np.arange(t0, t1, dt)
    n, K = cfg.robots, grid.size
    tau = np.full((n, K), np.nan)
    h = np.full((n, K), np.nan)
    u_sync = np.full((n, K), np.nan)
    counts = np.zeros((n, K), dtype=bool)
    status = np.zeros((n, K), dtype=np.int16)
    launches = {}
    for i, d in data.items():
        t = d["t_mono"]
        j = np.searchsorted(t, grid, side="right") - 1
        live = (j >= 0) & (grid <= t[-1])
        jj = np.clip(j, 0, t.size - 1)
        act = (d["state"][jj] == int(LifecycleState.ACTIVE)) & live & np.isfinite(d["tau"][jj])
        st = np.nan_to_num(d["fleet_status"][jj]).astype(int)
        ok = np.isfinite(d["tau"]) & (d["state"] == int(LifecycleState.ACTIVE))
        if ok.sum() >= 2:
            tau[i] = np.where(act, np.interp(grid, t[ok], d["tau"][ok]), np.nan)
        h[i] = np.where(act, d["h"][jj], np.nan)
        u_sync[i] = np.where(act, d["u_sync"][jj], np.nan)
        status[i] = np.where(live, st, 0)
        counts[i] = act & np.isin(st, _CONTRIB)
        launches[i] = float(t[0] - t0)
    series = {"t": grid - t0, "tau": tau, "h": h, "u_sync": u_sync, "counts": counts,
              "status": status, "n_active_peers": np.full((n, K), -1, dtype=np.int16)}
    first = min(launches.values())
    events = {"launches": {i: first for i in launches}, "stops": {}, "kills": {},
              "sync_off_s": None, "started_at_s": launches}
    extra = {"mode": "bfly run processes", "rate_hz": cfg.rate_hz,
             "runs": {str(i): r for i, r in runs.items()},
             "loop_timing": {str(i): (r or {}).get("timing_ms") for i, r in runs.items()}}
    return FleetResult(fleet_metrics(cfg, series, events, counters, extra), series, events)


def spread_after(res: FleetResult, t_from_s: float) -> float | None:
    """max spread (s) over the record times >= t_from_s where >= 2 robots count."""
    from tools.fleet_metrics import relative_lateness
    _, spread = relative_lateness(res.series)
    sel = (res.series["t"] >= t_from_s) & np.isfinite(spread)
    return float(np.max(spread[sel])) if sel.any() else None


__all__ = ["RunsPlan", "run_fleet_of_runs", "merge_runs", "spread_after", "robot_command"]
