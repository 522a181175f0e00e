"""Speed of one simulated run, per path, in CPU time (and where a tick's time goes).

Usage: .venv/bin/python scripts/profile_tick.py [CASE ...] [--reps N] [--duration S]
       [--profile] [--top N] [--json FILE]

Cases (default: all):
  cell       one `bfly robust` cell (tools.robust.run_cell: run_sim on the lab plant -
             friction, noise, 8 ms camera delay, +10 % inertia, law sync, h0 = -10 s,
             theta0 = pi/2, seed 1); the figure `bfly bench sim` reports
  sim        `bfly sim` on run_sim: ideal plant, h0 = 15 s
  loop       the production `firmware_py.loop.ControlLoop` (DirectDrive + DirectBallSensor
             on a SimClock, stepped by the LockstepExecutor, telemetry off): ideal, h0 = 15 s
  loop-lab   the same loop on the cell's lab plant (friction, noise, 8 ms delay, +10 %)
  fleet6     the lock-step 6-robot fleet (tools.fleet_sim.bench_lockstep)

Each case prints simulated seconds per CPU second (time.process_time), best of --reps,
and the wall ratio beside it. --profile runs each case once more under cProfile and prints
the --top functions by own time (cProfile itself slows the run ~2x; the split is what
counts). Measures only; changes nothing.
"""
from __future__ import annotations

import argparse
import cProfile
import json
import math
import pstats
import sys
import time


def _cell(d: float):
    from tools import robust as R
    R.run_cell(R.Cell("sync", -10.0, 1.5708, 0.008, 0.1, 1, 1.0))   # the gain table loaded once
    cell = R.Cell("sync", -10.0, 1.5708, 0.008, 0.1, 1, d)
    return lambda: R.run_cell(cell)["sim_s"]


def _sim(d: float):
    from firmware_py.laws import LawConfig
    from gains.table import GainTable
    from tools.simulate import SimConfig, run_sim
    table = GainTable.default()
    return lambda: run_sim(table, LawConfig(), SimConfig(h0_s=15.0, duration_s=d)).metrics["duration_s"]


def _loop_run(d: float, lab: bool) -> float:
    """One production-loop run (see the module doc); simulated seconds."""
    from firmware_py.controller import Controller
    from firmware_py.laws import LawConfig
    from firmware_py.lockstep import LockstepExecutor
    from firmware_py.loop import ControlLoop, LoopConfig
    from gains.models.butterfly import ButterflyParams
    from gains.table import IDX, GainTable
    from hal.interfaces import SimClock
    from sim_hal.plant import ButterflyPlant, PlantConfig
    from tools.wiring import direct_parts
    table = GainTable.default()
    rate = 500.0
    h0, th0 = (-10.0, 1.5708) if lab else (15.0, 0.0)
    row = table.lookup(th0)
    x0 = [float(row[IDX["x_star_0"]]), th0, float(row[IDX["x_star_2"]]), float(row[IDX["x_star_3"]])]
    tau0 = float(row[IDX["t_star"]])
    params = ButterflyParams()
    clock = SimClock()
    plant = ButterflyPlant(params, x0, PlantConfig(friction=lab, inertia_error=0.1 if lab else 0.0, seed=1))
    drive, ball = direct_parts(plant, clock, camera_rate_hz=rate, camera_delay_s=0.008 if lab else 0.0,
                               noise=lab, drive_seed=2, ball_seed=3, max_substep_s=1.0 / rate,
                               record_max=1, counts_per_rev=32768 if lab else None)
    drive.open()
    ball.open()
    lc = LawConfig()
    ctl = Controller(table, lc, params=params, t_ref_of=lambda t: t + h0 + tau0)
    loop = ControlLoop(drive, ball, clock, ctl, LoopConfig(rate_hz=rate, duration_s=d,
                                                          torque_limit_nm=lc.torque_limit_nm,
                                                          gc_freeze=False))
    ex = LockstepExecutor(clock)
    ex.add(0, loop)
    k = 0
    while ex.loops:
        ex.tick(k / rate)
        k += 1
    res = ex.results[0]
    ball.close()
    drive.close()
    return res.n_ticks / rate


def _loop(d: float, lab: bool = False):
    return lambda: _loop_run(d, lab)


def _fleet6(d: float):
    from tools.fleet_sim import bench_lockstep
    return lambda: bench_lockstep(robots=6, sim_seconds=d)["sim_seconds"]


CASES = {"cell": _cell, "sim": _sim, "loop": _loop, "loop-lab": lambda d: _loop(d, True),
         "fleet6": _fleet6}


def _measure(fn, reps: int) -> dict:
    cpu, wall, sim_s = [], [], 0.0
    for _ in range(reps):
        c0, w0 = time.process_time(), time.perf_counter()
        sim_s = fn()
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    return {"sim_s": sim_s, "cpu_s": cpu, "wall_s": wall, "x_cpu": sim_s / min(cpu),
            "x_wall": sim_s / min(wall)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("cases", nargs="*", metavar="CASE", help=f"any of {', '.join(CASES)} (default: all)")
    p.add_argument("--reps", type=int, default=3)
    p.add_argument("--duration", type=float, default=20.0, help="simulated s per run (fleet6: 10 s)")
    p.add_argument("--profile", action="store_true")
    p.add_argument("--top", type=int, default=25)
    p.add_argument("--json", metavar="FILE")
    a = p.parse_args(argv)
    import os
    bad = sorted(set(a.cases) - set(CASES))
    if bad:
        p.error(f"unknown case(s) {bad}; choose from {list(CASES)}")
    out = {"load_avg": os.getloadavg()}
    for name in a.cases or list(CASES):
        d = a.duration / 2 if name == "fleet6" else a.duration
        fn = CASES[name](d)
        r = _measure(fn, a.reps)
        scale = 6 if name == "fleet6" else 1
        print(f"{name:9s} {r['sim_s']:6.1f} s simulated: {r['x_cpu']:6.1f}x real time (CPU, best of "
              f"{a.reps}), wall {r['x_wall']:.1f}x" + (f"; {6 * r['x_cpu']:.1f} robot-s per CPU s" if scale > 1
                                                       else ""), flush=True)
        out[name] = r
        if a.profile:
            pr = cProfile.Profile()
            pr.runcall(fn)
            pstats.Stats(pr, stream=sys.stdout).sort_stats("tottime").print_stats(a.top)
    if a.json:
        with open(a.json, "w") as fh:
            json.dump(out, fh, indent=1, default=lambda v: None if isinstance(v, float) and math.isnan(v) else v)
    return 0


if __name__ == "__main__":
    sys.exit(main())
