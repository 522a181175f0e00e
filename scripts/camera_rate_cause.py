"""Issue 23, the evidence: what a 60-200 Hz camera does to the early robot on the lab plant.

    .venv/bin/python scripts/camera_rate_cause.py [--jobs 2] [--trace] [--runs 'A;B'] [--variants 'A;B']

Each case is one `bfly sim` run of the issue's (sync law, friction, noise, +-10 % frame
inertia, 15 ms camera delay, seed 1) under one variant: the state before the fix, each half
of the fix alone, the fix, and - before the fix - one factor changed at a time (the camera
at the control rate, no delay, no ball-camera noise, no sync ramp, the observer's bandwidth
by sample gap), and the paper's (21) exactly. Per case: the outcome, the time to converge,
the slowest true ball, the RMS of the estimated - true dvarphi, the true lateness RMS after
converging, the slow phases' minima of the true ball speed (the slowest third of the
per-second minima: their mean and spread), the largest braking term (u_sync * sign(b)) and
the peak torque - the tables of docs/control.md. --trace prints, for the first selected case, the true and estimated
dvarphi and the sync term every 0.1 s around the slowest ball.
"""
from __future__ import annotations

import argparse
import math
import os
from multiprocessing import get_context

BASE = {"h0_s": -20.0, "theta0_rad": 1.5708, "delay_s": 0.015, "camera_rate_hz": 100.0, "noise": True,
        "seed": 1, "duration_s": 150.0}
#: the law and controller settings of issue 23's fix switched off (the state before it)
BEFORE_LAW = {"brake_gap_exponent": 0.0, "brake_gain_gap_exponent": 0.0}
BEFORE_CTL = {"stall_window_max_s": 0.12}
#: the issue's runs: name -> (SimConfig changes, PlantConfig changes)
RUNS = {
    "-20 s, pi/2, 100 Hz, +10 %": ({}, {"inertia_error": 0.1}),
    "-20 s, pi/2, 60 Hz, +10 %": ({"camera_rate_hz": 60.0}, {"inertia_error": 0.1}),
    "-2 s, pi/2, 60 Hz, +10 %": ({"camera_rate_hz": 60.0, "h0_s": -2.0, "duration_s": 80.0}, {"inertia_error": 0.1}),
    "-40 s, pi, 60 Hz, -10 %": ({"camera_rate_hz": 60.0, "h0_s": -40.0, "theta0_rad": 3.1416, "duration_s": 240.0},
                                {"inertia_error": -0.1}),
    "+15 s, 0, 60 Hz, +10 %": ({"camera_rate_hz": 60.0, "h0_s": 15.0, "theta0_rad": 0.0, "duration_s": 130.0},
                               {"inertia_error": 0.1}),
    "+15 s, 0, 100 Hz, +10 %": ({"h0_s": 15.0, "theta0_rad": 0.0, "duration_s": 130.0}, {"inertia_error": 0.1}),
    # two cells of `bfly robust --camera-rate 100 --delay 0.015` (seed 1) that the 0.12 s stall
    # window stopped with the braking half of the fix alone
    "-40 s, 7pi/4, 100 Hz, +10 %": ({"h0_s": -40.0, "theta0_rad": 5.4978, "duration_s": 240.0,
                                     "stop_after_converged_s": 12.0}, {"inertia_error": 0.1}),
    "-10 s, pi, 100 Hz, -10 %": ({"h0_s": -10.0, "theta0_rad": 3.1416, "duration_s": 105.0,
                                  "stop_after_converged_s": 12.0}, {"inertia_error": -0.1}),
}
#: the variants: name -> (LawConfig changes or "paper21", EstimatorConfig changes, ControllerConfig
#: changes, SimConfig changes); each run once per variant (--variants picks)
VARIANTS = {
    "before": (BEFORE_LAW, {}, BEFORE_CTL, {}),
    "stall window by gap only": (BEFORE_LAW, {}, {}, {}),
    "braking by gap only": ({}, {}, BEFORE_CTL, {}),
    "fix (both, the default)": ({}, {}, {}, {}),
    "before, camera at the control rate": (BEFORE_LAW, {}, BEFORE_CTL, {"camera_rate_hz": 0.0}),
    "before, no delay": (BEFORE_LAW, {}, BEFORE_CTL, {"delay_s": 0.0}),
    "before, no ball-camera noise": (BEFORE_LAW, {}, BEFORE_CTL, {"ball_noise_rad": 0.0}),
    "before, no sync ramp": ({**BEFORE_LAW, "sync_ramp_s": 0.0}, {}, BEFORE_CTL, {}),
    "before, observer bandwidth by gap": (BEFORE_LAW, {"observer_gap_exponent": 0.25}, BEFORE_CTL, {}),
    "(21) exactly": ("paper21", {}, {}, {}),
}
CASES = {f"{r} | {v}": (r, v) for v in VARIANTS for r in RUNS}


def one(name: str, record_every: int = 5) -> dict:
    import dataclasses
    import numpy as np
    from firmware_py.controller import ControllerConfig
    from firmware_py.estimate import EstimatorConfig
    from firmware_py.laws import PAPER21, LawConfig
    from gains.table import GainTable
    from sim_hal.plant import PlantConfig
    from tools.simulate import SimConfig, run_sim
    run, var = CASES[name]
    sc_ch, pc_ch = RUNS[run]
    lc_ch, ec_ch, cc_ch, sc_v = VARIANTS[var]
    if lc_ch == "paper21":
        lc_ch = {**PAPER21, "k_early_s_per_rad": LawConfig().k_late_s_per_rad}
    table = GainTable.default()
    sc = SimConfig(**{**BASE, **sc_ch, **sc_v, "record_every": record_every})
    r = run_sim(table, LawConfig(**lc_ch), sc, PlantConfig(friction=True, seed=sc.seed, **pc_ch),
                dataclasses.replace(EstimatorConfig(), **ec_ch), ctl_cfg=ControllerConfig(**cc_ch))
    s, m = r.series, r.metrics
    b = np.interp(s["x1"] % (2 * math.pi), table.theta, table.column("b"))
    brake = s["u_sync"] * np.sign(b)              # > 0: braking (the early side)
    t, v = s["t"], s["x3"]
    # the slowest true ball of each simulated second (from t = 2 s), the slowest third of them:
    # the slow phases' minima, their mean and spread (the noise's share)
    mins = sorted(float(np.min(v[(t >= k) & (t < k + 1)])) for k in range(2, int(t[-1])))
    slow = mins[:max(1, len(mins) // 3)] if mins else [float("nan")]
    return {"case": name, "stop": m["divergence_reason"], "t_stop": m["t_stop_s"],
            "slow_mean": float(np.mean(slow)), "slow_std": float(np.std(slow)),
            "t_converge": m["t_converge_s"], "min_true": float(np.min(s["x3"])),
            "est_err_rms": float(np.sqrt(np.mean((s["est_x3"] - s["x3"]) ** 2))),
            "rms_h": m["true_rms_h_after_converge"],
            "max_brake": float(np.max(brake)), "max_u": m["max_abs_u"], "series": s if record_every == 1 else None}


def trace(name: str) -> None:
    import numpy as np
    r = one(name, 1)
    s = r["series"]
    i = int(np.argmin(s["x3"]))
    print(f"\n{name}: {r['stop'] or 'ran through'}; slowest true ball {s['x3'][i]:.3f} rad/s at {s['t'][i]:.2f} s\n")
    print("| t [s] | true dvarphi [rad/s] | estimated dvarphi [rad/s] | sync term [N*m] | true h [s] |\n"
          "|---|---|---|---|---|")
    for j in range(max(0, i - 1500), min(s["t"].size, i + 500), 50):
        print(f"| {s['t'][j]:.2f} | {s['x3'][j]:.3f} | {s['est_x3'][j]:.3f} | {s['u_sync'][j]:+.4f} | "
              f"{s['h_true'][j]:+.3f} |")


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--runs", help="run names separated by ';' (default: all)")
    ap.add_argument("--variants", help="variant names separated by ';' (default: all)")
    a = ap.parse_args()
    names = [n for n, (r, v) in CASES.items() if (a.runs is None or r in a.runs.split(";"))
             and (a.variants is None or v in a.variants.split(";"))]
    if a.trace:
        trace(names[0])
        return
    with get_context("spawn").Pool(a.jobs) as pool:
        rows = pool.map(one, names)
    print("| run | variant | outcome | t_converge [s] | slowest true ball [rad/s] | RMS dvarphi est - true [rad/s] | "
          "true h RMS after converging [s] | slow phases' minima, mean / std [rad/s] | largest braking term [N*m] | "
          "peak abs u [N*m] |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        out = f"lost at {r['t_stop']:.1f} s: {r['stop']}" if r["stop"] else "ran through"
        print(f"| {r['case']} | {out} | {_f(r['t_converge'], '{:.1f}')} | {r['min_true']:.3f} | "
              f"{r['est_err_rms']:.3f} | {_f(r['rms_h'], '{:.4f}')} | {r['slow_mean']:.3f} / {r['slow_std']:.3f} | "
              f"{r['max_brake']:.4f} | {r['max_u']:.3f} |")


if __name__ == "__main__":
    main()
