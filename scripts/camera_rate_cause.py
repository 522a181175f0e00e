"""Issue 23, the evidence: what a 60-200 Hz camera does to the early robot on the lab plant.

    .venv/bin/python scripts/camera_rate_cause.py [--jobs 2] [--trace] [--cases NAME,...]

Each case is one `bfly sim` run (sync law, friction, noise, +-10 % frame inertia, 15 ms
camera delay unless the case says otherwise) with one factor changed at a time: the camera
rate, the delay, the noise, the estimator's ball-channel gains, the sync term's braking and
its ramp. Per case: the outcome, the time to converge, the slowest true ball, the RMS of the
estimated - true dvarphi, the largest |true h| over the last 30 s, and the braking term
(the most negative u_sync * sign(b)) - the table of docs/control.md. --trace prints, for the
first case, the true and estimated dvarphi and the sync term every 0.1 s around the
slowest ball.
"""
from __future__ import annotations

import argparse
import math
import os
from multiprocessing import get_context

#: name -> (SimConfig changes, PlantConfig changes, LawConfig changes, EstimatorConfig changes)
BASE = {"h0_s": -20.0, "theta0_rad": 1.5708, "delay_s": 0.015, "camera_rate_hz": 100.0, "noise": True,
        "seed": 1, "duration_s": 150.0}
CASES = {
    "100 Hz (the issue's first row)": ({}, {"inertia_error": 0.1}, {}, {}),
    "100 Hz, (21) exactly": ({}, {"inertia_error": 0.1}, "paper21", {}),
    "500 Hz camera (control rate)": ({"camera_rate_hz": 0.0}, {"inertia_error": 0.1}, {}, {}),
    "100 Hz, no delay": ({"delay_s": 0.0}, {"inertia_error": 0.1}, {}, {}),
    "100 Hz, no noise": ({"noise": False}, {"inertia_error": 0.1}, {}, {}),
    "100 Hz, no sync ramp": ({}, {"inertia_error": 0.1}, {"sync_ramp_s": 0.0}, {}),
    "100 Hz, observer 15 rad/s": ({}, {"inertia_error": 0.1}, {}, {"observer_bandwidth_rad_s": 15.0}),
    "60 Hz": ({"camera_rate_hz": 60.0}, {"inertia_error": 0.1}, {}, {}),
    "60 Hz, -2 s": ({"camera_rate_hz": 60.0, "h0_s": -2.0, "duration_s": 80.0}, {"inertia_error": 0.1}, {}, {}),
    "60 Hz, -40 s from pi, -10 %": ({"camera_rate_hz": 60.0, "h0_s": -40.0, "theta0_rad": 3.1416,
                                     "duration_s": 240.0}, {"inertia_error": -0.1}, {}, {}),
    "60 Hz, 15 s late": ({"camera_rate_hz": 60.0, "h0_s": 15.0, "theta0_rad": 0.0, "duration_s": 130.0},
                         {"inertia_error": 0.1}, {}, {}),
}


def one(name: str, record_every: int = 5, est: dict | None = None, law: dict | None = None) -> dict:
    import dataclasses
    import numpy as np
    from firmware_py.estimate import EstimatorConfig
    from firmware_py.laws import PAPER21, LawConfig
    from gains.table import GainTable
    from sim_hal.plant import PlantConfig
    from tools.simulate import SimConfig, run_sim
    sc_ch, pc_ch, lc_ch, ec_ch = CASES[name]
    if lc_ch == "paper21":
        lc_ch = {**PAPER21, "k_early_s_per_rad": LawConfig().k_late_s_per_rad}
    else:
        lc_ch = {**(law or {}), **lc_ch}
    ec_ch = {**(est or {}), **ec_ch}
    table = GainTable.default()
    sc = SimConfig(**{**BASE, **sc_ch, "record_every": record_every})
    r = run_sim(table, LawConfig(**lc_ch), sc, PlantConfig(friction=True, seed=sc.seed, **pc_ch),
                dataclasses.replace(EstimatorConfig(), **ec_ch))
    s, m = r.series, r.metrics
    t = s["t"]
    b = np.interp(s["x1"] % (2 * math.pi), table.theta, table.column("b"))
    brake = s["u_sync"] * np.sign(b)              # > 0: braking (the early side)
    tail = t >= t[-1] - 30.0
    return {"case": name, "stop": m["divergence_reason"], "t_stop": m["t_stop_s"],
            "t_converge": m["t_converge_s"], "min_true": float(np.min(s["x3"])),
            "est_err_rms": float(np.sqrt(np.mean((s["est_x3"] - s["x3"]) ** 2))),
            "tail_max_h": float(np.max(np.abs(s["h_true"][tail]))) if not m["diverged"] else None,
            "max_brake": float(np.max(brake)), "max_u": m["max_abs_u"], "series": s if record_every == 1 else None}


def trace(name: str, est: dict, law: dict) -> None:
    import numpy as np
    r = one(name, 1, est, law)
    s = r["series"]
    i = int(np.argmin(s["x3"]))
    print(f"\n{name}: {r['stop'] or 'ran through'}; slowest true ball {s['x3'][i]:.3f} rad/s at {s['t'][i]:.2f} s\n")
    print("| t [s] | true dvarphi [rad/s] | estimated dvarphi [rad/s] | sync term [N*m] | true h [s] |\n"
          "|---|---|---|---|---|")
    for j in range(max(0, i - 1500), min(s["t"].size, i + 500), 50):
        print(f"| {s['t'][j]:.2f} | {s['x3'][j]:.3f} | {s['est_x3'][j]:.3f} | {s['u_sync'][j]:+.4f} | "
              f"{s['h_true'][j]:+.3f} |")


def _kv(text: str) -> dict:
    """'k=v,k=v' -> {k: float(v)} (booleans as true/false)."""
    out = {}
    for item in filter(None, text.split(",")):
        k, v = item.split("=")
        out[k.strip()] = {"true": True, "false": False}.get(v.strip().lower(), None)
        if out[k.strip()] is None:
            out[k.strip()] = float(v)
    return out


def _f(v, fmt="{:.3f}"):
    return "-" if v is None else fmt.format(v)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--trace", action="store_true")
    ap.add_argument("--cases", help="case names separated by ';' (default: all)")
    ap.add_argument("--est", default="", help="estimator settings for every case, k=v,k=v")
    ap.add_argument("--law", default="", help="law settings for every case, k=v,k=v")
    a = ap.parse_args()
    est, law = _kv(a.est), _kv(a.law)
    names = [n for n in CASES if a.cases is None or n in a.cases.split(";")]
    if a.trace:
        trace(names[0], est, law)
        return
    with get_context("spawn").Pool(a.jobs) as pool:
        rows = pool.starmap(one, [(n, 5, est, law) for n in names])
    print("| case | outcome | t_converge [s] | slowest true ball [rad/s] | RMS dvarphi est - true [rad/s] | "
          "max abs true h, last 30 s [s] | largest braking term [N*m] | peak abs u [N*m] |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        out = f"lost at {r['t_stop']:.1f} s: {r['stop']}" if r["stop"] else "ran through"
        print(f"| {r['case']} | {out} | {_f(r['t_converge'], '{:.1f}')} | {r['min_true']:.3f} | "
              f"{r['est_err_rms']:.3f} | {_f(r['tail_max_h'])} | {r['max_brake']:.4f} | {r['max_u']:.3f} |")


if __name__ == "__main__":
    main()
