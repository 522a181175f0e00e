"""Issue 11, the evidence: why the early robot stopped with "ball stalled" on the lab plant.

    .venv/bin/python scripts/stall_cause.py [--trace] [--jobs 2]

1. The failing run of the issue (sync, h0 = -2 s, 8 ms delay, friction, noise, seed 1) with
   the estimator as it was (no torque observer, no compensation) and as it is: the plant's
   true dvarphi beside the estimate the stall check used (--trace prints both every 0.1 s).
2. Each factor alone and in sums, from the start phases 0 and pi/4 (the first brake at the
   slow phase): the sync braking (ideal plant), friction, the 8 ms delay, noise; the minimum
   of the true dvarphi / theta_dot*(theta) (1 on the orbit, 0 = stopped) and the outcome,
   under the old estimator, the old estimator with the identified frame friction in its
   model, the torque observer alone, and the default (observer + compensation).
Prints Markdown tables (the numbers in docs/control.md and the issue's closing note).
"""
from __future__ import annotations

import argparse
import math
import os
from multiprocessing import get_context

FIXES = {
    "old estimator (before)": ({"torque_observer_tau_s": 0.0}, {"torque_comp": 0.0}),
    "friction in the estimator's model": ({"torque_observer_tau_s": 0.0, "frame_coulomb_nm": 2.2e-3,
                                           "frame_viscous_nms": 2.0e-4}, {"torque_comp": 0.0}),
    "torque observer only": ({}, {"torque_comp": 0.0}),
    "default (observer + compensation)": ({}, {}),
}
FACTORS = [("sync braking alone (ideal plant)", 0.0, False, False),
           ("+ friction", 0.0, True, False), ("+ 8 ms delay", 0.008, False, False),
           ("+ noise", 0.0, False, True), ("+ friction + delay", 0.008, True, False),
           ("+ friction + noise", 0.0, True, True), ("+ delay + noise", 0.008, False, True),
           ("+ friction + delay + noise (the issue)", 0.008, True, True)]


def one(job):
    import numpy as np
    from firmware_py.estimate import EstimatorConfig
    from firmware_py.laws import LawConfig
    from gains.table import GainTable
    from sim_hal.plant import PlantConfig
    from tools.simulate import SimConfig, run_sim
    fix, (name, delay, friction, noise), theta0, law, dur = job
    ek, lk = FIXES[fix]
    table = GainTable.default()
    r = run_sim(table, LawConfig(law=law, **lk), SimConfig(h0_s=-2.0, theta0_rad=theta0, delay_s=delay,
                                                         noise=noise, seed=1, duration_s=dur),
                PlantConfig(friction=friction, seed=1), EstimatorConfig(**ek))
    s, m = r.series, r.metrics
    ref = np.interp(s["x1"] % (2 * math.pi), table.theta, table.column("x_star_3"))
    return {"fix": fix, "case": name, "theta0": theta0, "law": law, "stop": m["divergence_reason"],
            "t_stop": m["t_stop_s"], "min_ratio": float(np.min(s["x3"] / ref)),
            "min_true": float(np.min(s["x3"])), "min_est": float(np.min(s["est_x3"])),
            "est_err_rms": float(np.sqrt(np.mean((s["est_x3"] - s["x3"]) ** 2)))}


def trace(fix: str) -> None:
    from firmware_py.estimate import EstimatorConfig
    from firmware_py.laws import LawConfig
    from gains.table import GainTable
    from sim_hal.plant import PlantConfig
    from tools.simulate import SimConfig, run_sim
    ek, lk = FIXES[fix]
    r = run_sim(GainTable.default(), LawConfig(**lk), SimConfig(h0_s=-2.0, delay_s=0.008, noise=True, seed=1,
                                                                duration_s=6.0, record_every=1),
                PlantConfig(friction=True, seed=1), EstimatorConfig(**ek))
    s = r.series
    print(f"\n{fix}: {r.metrics['divergence_reason'] or 'no stop in 6 s'}\n")
    print("| t [s] | true dvarphi [rad/s] | estimated dvarphi [rad/s] | h [s] | u [N*m] |\n|---|---|---|---|---|")
    idx = list(range(0, s["t"].size, 50)) + list(range(max(0, s["t"].size - 5), s["t"].size))
    for i in sorted(set(idx)):
        print(f"| {s['t'][i]:.3f} | {s['x3'][i]:.3f} | {s['est_x3'][i]:.3f} | {s['h'][i]:+.3f} | {s['u'][i]:+.4f} |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trace", action="store_true", help="print the failing run's dvarphi traces")
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--duration", type=float, default=40.0)
    a = ap.parse_args()
    if a.trace:
        trace("old estimator (before)")
        trace("default (observer + compensation)")
    jobs = [(fix, f, th, "sync", a.duration) for fix in FIXES for f in FACTORS for th in (0.0, math.pi / 4)]
    jobs += [(fix, FACTORS[-1], th, "orbital", a.duration) for fix in FIXES for th in (0.0, math.pi / 4)]
    with get_context("spawn").Pool(a.jobs) as pool:
        rows = pool.map(one, jobs)
    print("\nh0 = -2 s (early), seed 1; min ratio = min of true dvarphi / theta_dot*(theta); "
          f"{a.duration:g} s runs\n")
    print("| estimator / law | case | law | outcome theta0 = 0 | outcome theta0 = pi/4 | min ratio | "
          "min true / estimated dvarphi [rad/s] | RMS(estimate - true) [rad/s] |\n|---|---|---|---|---|---|---|---|")
    for fix in FIXES:
        for law in ("sync", "orbital"):
            for f in FACTORS:
                g = [r for r in rows if r["fix"] == fix and r["case"] == f[0] and r["law"] == law]
                if not g:
                    continue
                out = ["stall at %.2f s" % r["t_stop"] if r["stop"] and "stall" in r["stop"] else
                       ("stopped: " + r["stop"][:30]) if r["stop"] else "ok" for r in g]
                print(f"| {fix} | {f[0]} | {law} | {out[0]} | {out[1]} | {min(r['min_ratio'] for r in g):.2f} | "
                      f"{min(r['min_true'] for r in g):.3f} / {min(r['min_est'] for r in g):.3f} | "
                      f"{max(r['est_err_rms'] for r in g):.3f} |")


if __name__ == "__main__":
    main()
