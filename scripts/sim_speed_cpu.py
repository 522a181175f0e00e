"""Issue 12: `bfly sim` and the 6-robot lock-step fleet in CPU time (simulated s per CPU s).

    .venv/bin/python scripts/sim_speed_cpu.py [--reps 3]

On a loaded host the wall-clock figures of `bfly bench sim` fall with the load; the CPU time
of this process compares two versions run at the same load. To compare with another
commit: `git archive COMMIT | tar -x -C DIR` and `PYTHONPATH=DIR python scripts/sim_speed_cpu.py`
(the script imports whatever `tools` is first on the path). Prints the best of --reps runs:
run_sim ideal plant h0 = 15 s, 20 s simulated; bench_lockstep 6 robots, 5 s simulated.
"""
from __future__ import annotations

import argparse
import time


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--reps", type=int, default=3)
    a = ap.parse_args(argv)
    from firmware_py.laws import LawConfig
    from gains.table import GainTable
    from tools.fleet_sim import bench_lockstep
    from tools.simulate import SimConfig, run_sim
    table = GainTable.default()
    run_sim(table, LawConfig(), SimConfig(h0_s=15.0, duration_s=1.0))     # warm-up
    sim = fleet = 0.0
    for _ in range(a.reps):
        c = time.process_time()
        run_sim(table, LawConfig(), SimConfig(h0_s=15.0, duration_s=20.0))
        sim = max(sim, 20.0 / (time.process_time() - c))
        c = time.process_time()
        bench_lockstep(robots=6, sim_seconds=5.0)
        fleet = max(fleet, 5.0 / (time.process_time() - c))
    import tools.simulate
    print(f"tools from {tools.simulate.__file__}")
    print(f"bfly sim (run_sim, ideal, h0 = 15 s): {sim:.1f}x real time in CPU time")
    print(f"lock-step fleet of 6 robots: {fleet:.2f}x real time in CPU time")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
