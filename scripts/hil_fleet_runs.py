"""Repeat the HIL fleet of the issue (`bfly fleet --robots 3 --hil`) and print one line per run:
ran through or why not, the spread, each robot's loop timing, the host's load.

    .venv/bin/python scripts/hil_fleet_runs.py [N] [--h0=-1.5,0,2] [--duration 30] [--robots 3]

Each run is `tools.fleet_runs.run_fleet_of_runs` with the `bfly fleet --hil` defaults (what
`bfly fleet --robots 3 --hil --h0=... --duration 30` runs), in a fresh work directory (kept:
its path is printed, with every robot's telemetry). Per run: exit codes and stop reasons;
synchronized after (s after the first launch, spread < 0.02 s from then on) and the spread
after settling and at the end, as `bfly fleet` reports them; from the telemetry alone while
all robots are active (`telemetry_spread`): the initial spread, max and median spread from
15 s on, the last; per robot lateness p99 / max
(ms), overruns, the std of xi2 (rad/s) and of h (s) from 15 s on (on the estimate); the
1-minute load average before and after and the CPU steal time of the run (s, /proc/stat).
"""
from __future__ import annotations

import argparse
import json
import os
import tempfile

import numpy as np

from firmware_py.telemetry import read_columns
from tools.fleet_plan import FleetSimConfig
from tools.fleet_runs import RunsPlan, run_fleet_of_runs


def _steal_s() -> float:
    with open("/proc/stat") as fh:
        f = fh.readline().split()
    return int(f[8]) / os.sysconf("SC_CLK_TCK")


def _robot_stats(wd: str, i: int, t_from: float) -> dict:
    d = read_columns(os.path.join(wd, f"telemetry_{i}.csv"), ("state", "t_start_s", "xi2", "h"))
    a = d["state"] == 2
    if not a.any():
        return {"xi2_std": None, "h_std": None}
    t = d["t_start_s"] - d["t_start_s"][a][0]
    late = a & (t >= t_from)
    if late.sum() < 10:
        return {"xi2_std": None, "h_std": None}
    return {"xi2_std": round(float(np.nanstd(d["xi2"][late])), 4),
            "h_std": round(float(np.nanstd(d["h"][late])), 4)}


def telemetry_spread(wd: str, robots: int, dt: float = 0.05):
    """(t, spread) from the robots' telemetry alone, while every robot is ACTIVE: on a grid
    of dt from the first robot's first tick (s), max_i |(t - tau_i) - mean| (s; the robots
    share the host's monotonic clock, tau_i carries the period count each chose)."""
    cols = [read_columns(os.path.join(wd, f"telemetry_{i}.csv"), ("state", "t_start_s", "tau"))
            for i in range(robots)]
    act = [c["state"] == 2 for c in cols]
    if not all(a.any() for a in act):
        return np.array([]), np.array([])
    t0 = min(c["t_start_s"][0] for c in cols)
    lo = max(c["t_start_s"][a][0] for c, a in zip(cols, act))
    hi = min(c["t_start_s"][a][-1] for c, a in zip(cols, act))
    grid = np.arange(lo, hi, dt)
    lag = np.array([np.interp(grid, c["t_start_s"][a], c["t_start_s"][a] - c["tau"][a])
                    for c, a in zip(cols, act)])
    return grid - t0, np.max(np.abs(lag - lag.mean(axis=0)), axis=0)


def one_run(k: int, robots: int, h0: tuple, duration: float) -> dict:
    cfg = FleetSimConfig(robots=robots, scheme="average", duration_s=duration, rate_hz=200.0)
    wd = tempfile.mkdtemp(prefix=f"bfly_hil_{k}_")
    load0, steal0 = os.getloadavg()[0], _steal_s()
    r = run_fleet_of_runs(cfg, RunsPlan(hil=True, h0_s=h0), workdir=wd)
    load1, steal1 = os.getloadavg()[0], _steal_s()
    m = r.metrics
    t, spread = telemetry_spread(wd, robots)
    late = t >= 15.0
    sync = [g["t_sync_s"] for g in m["t_sync_after_launch_s"] or []]
    timing = m.get("loop_timing") or {}
    per = {}
    for i in range(robots):
        lt = timing.get(str(i)) or {}
        per[i] = {"lat_p99_ms": lt.get("lateness_p99_ms"), "lat_max_ms": lt.get("lateness_max_ms"),
                  "overruns": lt.get("overruns"), **_robot_stats(wd, i, 15.0)}
    return {"run": k, "workdir": wd, "exit_codes": m["exit_codes"],
            "stopped": {i: v for i, v in m["diverged"].items() if v},
            "synchronized_after_s": sync[0] if sync else None,
            "spread_after_settling_s": m["spread_after_last_launch_s"],
            "max_spread_from_15s": float(np.max(spread[late])) if late.any() else None,
            "median_spread_from_15s": float(np.median(spread[late])) if late.any() else None,
            "final_spread_s": m["final_spread_s"],
            "last_spread_all_running_s": float(spread[-1]) if spread.size else None,
            "initial_spread_s": float(spread[0]) if spread.size else None,
            "robots": per, "load_before": round(load0, 2), "load_after": round(load1, 2),
            "steal_s": round(steal1 - steal0, 2)}


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("n", type=int, nargs="?", default=5)
    p.add_argument("--h0", default="-1.5,0,2")
    p.add_argument("--duration", type=float, default=30.0)
    p.add_argument("--robots", type=int, default=3)
    a = p.parse_args()
    h0 = tuple(float(x) for x in a.h0.split(","))
    for k in range(a.n):
        print(json.dumps(one_run(k, a.robots, h0, a.duration)), flush=True)


if __name__ == "__main__":
    main()
