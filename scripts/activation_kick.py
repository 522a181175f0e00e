"""Issue 11, the evidence for the activation fix: the 28 hard early cells under law variants.

    .venv/bin/python scripts/activation_kick.py [--jobs 2] [--variants default,unramped,...]

The cells: the 21 the default of the previous grid lost (early starts at the slow phases
pi/2, 3 pi/2 with noise seed 2 at 8 / 15 ms, and from pi/4, 5 pi/4 at 20 ms), and -0.5 s
early from pi/4 and pi/2 at 15 / 20 ms with -10 / +10 % frame inertia (seed 2); lab plant
(friction, noise), 12 s each (the losses come within ~1.2 s). Per variant: how many cells
keep the ball, the smallest true dvarphi of the survivors, the lost cells. Then the ideal
plant, 2 s early from 0.5 .. 0.75 pi (12 s), and 40 s early (190 s): does the variant stall a
ball the plant has no friction to blame for, and how long does it need from -40 s.
Prints Markdown (the numbers of docs/control.md, "the activation kick").
"""
from __future__ import annotations

import argparse
import math
import os
from multiprocessing import get_context

VARIANTS = {
    "default (ramp 2 s, brake rho <= 1)": {},
    "unramped (the previous default)": {"torque_comp_ramp_s": 0.0, "brake_rho_max": 2.5},
    "brake rho <= 1 alone": {"torque_comp_ramp_s": 0.0},
    "ramp 1 s": {"torque_comp_ramp_s": 1.0},
    "no compensation": {"torque_comp": 0.0},
    "governor k_early 0.4, floor 0.5, margin 0.4 (no ramp)": {"torque_comp_ramp_s": 0.0, "k_early_s_per_rad": 0.4,
                                                     "brake_floor": 0.5, "brake_margin": 0.4},
    "governor k_early 0.4, floor 0.6, margin 0.6 (no ramp)": {"torque_comp_ramp_s": 0.0, "k_early_s_per_rad": 0.4,
                                                     "brake_floor": 0.6, "brake_margin": 0.6},
}
LOST_BEFORE = [(-40.0, 1.5708, 0.015, -0.1), (-40.0, 4.7124, 0.008, 0.1), (-40.0, 4.7124, 0.015, -0.1),
               (-40.0, 4.7124, 0.015, 0.1), (-20.0, 1.5708, 0.008, 0.0), (-20.0, 1.5708, 0.015, -0.1),
               (-20.0, 1.5708, 0.015, 0.0), (-20.0, 4.7124, 0.015, 0.1), (-10.0, 0.7854, 0.02, -0.1),
               (-10.0, 1.5708, 0.008, 0.1), (-10.0, 1.5708, 0.015, 0.1), (-10.0, 4.7124, 0.015, -0.1),
               (-5.0, 1.5708, 0.008, 0.1), (-5.0, 1.5708, 0.015, 0.0), (-5.0, 4.7124, 0.015, 0.0),
               (-2.0, 1.5708, 0.015, 0.1), (-2.0, 3.927, 0.02, -0.1), (-0.5, 0.7854, 0.02, 0.0),
               (-0.5, 1.5708, 0.015, 0.1), (-0.5, 4.7124, 0.015, -0.1)]
LOST_BEFORE_SEED1 = [(-5.0, 0.7854, 0.02, -0.1)]


def hard_cells():
    """(h0, theta0, delay, inertia error, seed), sorted."""
    cells = {c + (2,) for c in LOST_BEFORE} | {c + (1,) for c in LOST_BEFORE_SEED1}
    cells |= {(-0.5, th, d, e, 2) for th in (0.7854, 1.5708) for d in (0.015, 0.02) for e in (-0.1, 0.1)}
    return sorted(cells)


def _run(job):
    name, lab, h0, th, d, e, seed, dur = job
    from firmware_py.laws import LawConfig
    from gains.table import GainTable
    from sim_hal.plant import PlantConfig
    from tools.simulate import SimConfig, run_sim
    sc = SimConfig(h0_s=h0, theta0_rad=th, delay_s=d, noise=lab, seed=seed, duration_s=dur)
    m = run_sim(GainTable.default(), LawConfig(**VARIANTS[name]), sc,
                PlantConfig(friction=lab, inertia_error=e, seed=seed)).metrics
    return not m["diverged"], m["min_true_dvarphi"], m["t_converge_s"]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--variants", help="comma-separated indices into the list (default: all)")
    a = ap.parse_args(argv)
    names = list(VARIANTS)
    if a.variants:
        names = [names[int(i)] for i in a.variants.split(",")]
    cells = hard_cells()
    ideal = [(0.0, th * math.pi, -2.0) for th in (0.5, 0.55, 0.6, 0.65, 0.75)]
    jobs = [(n, True, c[0], c[1], c[2], c[3], c[4], 12.0) for n in names for c in cells]
    jobs += [(n, False, h0, th, 0.0, e, 0, 12.0) for n in names for e, th, h0 in ideal]
    jobs += [(n, False, -40.0, 0.0, 0.0, 0.0, 0, 190.0) for n in names]
    with get_context("spawn").Pool(a.jobs) as pool:
        res = pool.map(_run, jobs, chunksize=1)
    by = {}
    for j, r in zip(jobs, res):
        by.setdefault(j[0], []).append((j, r))
    print("| variant | lab: hard cells kept | min true dvarphi kept [rad/s] | lost | ideal, 2 s early from "
          "0.5-0.75 pi: kept | ideal, -40 s: t_converge [s] |")
    print("|---|---|---|---|---|---|")
    for n in names:
        rs = by[n]
        lab = [(j, r) for j, r in rs if j[1]]
        kept = [r for _, r in lab if r[0]]
        lost = [f"{j[2]:g} s @ {j[3]:g}, {1e3 * j[4]:g} ms, {j[5]:+g}" for j, r in lab if not r[0]]
        idl = [(j, r) for j, r in rs if not j[1] and j[7] == 12.0]
        slow = [f"{j[3] / math.pi:.2f} pi" for j, r in idl if not r[0]]
        t40 = [r[2] for j, r in rs if not j[1] and j[7] == 190.0][0]
        print(f"| {n} | {len(kept)} / {len(lab)} | {min(r[1] for r in kept):.3f} | {'; '.join(lost) or '-'} | "
              f"{len(idl) - len(slow)} / {len(idl)}{' (stalls at ' + ', '.join(slow) + ')' if slow else ''} | "
              f"{'-' if t40 is None else f'{t40:.1f}'} |" if kept else f"| {n} | 0 / {len(lab)} | - | all | - | - |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
