"""Repeat the three-process hostile-traffic fleet of tests/tools/test_fleet_procs.py N times
and print each run's exit codes and stop reasons (the fleet start-up regression of stop 10:
a robot stopping "ball lost" / losing its ball; see the estimator's handling of samples
exposed after the tick time, firmware_py/estimate.py).

    .venv/bin/python scripts/fleet_procs_repeat.py [N] [--torque-comp C]
"""
from __future__ import annotations

import argparse
import math
import tempfile

from firmware_py.laws import LawConfig
from tools.fleet_plan import FleetSimConfig
from tools.fleet_runs import RunsPlan, run_fleet_of_runs


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("n", type=int, nargs="?", default=8)
    p.add_argument("--torque-comp", type=float, default=LawConfig().torque_comp)
    a = p.parse_args()
    failed = 0
    for i in range(a.n):
        cfg = FleetSimConfig(robots=3, scheme="average", duration_s=14.0, rate_hz=200.0,
                             spread_s=0.3, launch_s=(0.0, 0.25, 0.5), stop_s=(math.inf, 12.5),
                             kill_s=(math.inf, math.inf, 11.0))
        r = run_fleet_of_runs(cfg, RunsPlan(hostile_at_s=5.0, hostile_forged=0, hostile_flood=300),
                              workdir=tempfile.mkdtemp(prefix="bfly_fleet_repeat_"),
                              law_cfg=LawConfig(torque_comp=a.torque_comp))
        m = r.metrics
        bad = {k: v for k, v in m["diverged"].items() if v}
        failed += bool(bad) or m["exit_codes"] != {"0": 0, "1": 143, "2": -9}
        print(f"run {i}: exit codes {m['exit_codes']} stopped {bad or 'none'}", flush=True)
    print(f"{failed} of {a.n} runs had a robot stop before its planned end")


if __name__ == "__main__":
    main()
