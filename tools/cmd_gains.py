"""`bfly gains`: design a gain table and print its summary."""
from __future__ import annotations

import json
from pathlib import Path

from tools.common import Progress, floats


def add_arguments(p):
    p.add_argument("--period", type=float, help="orbit period T, s (default 4.77)")
    p.add_argument("--Q", help="xi weights, e.g. 20,1,1")
    p.add_argument("--R", type=float, help="input weight (default 2e4)")
    p.add_argument("--q-h", type=float, dest="q_h", help="lateness weight of the extended design")
    p.add_argument("--cells", type=int, help="phase grid size (multiple of 32)")
    p.add_argument("--method", choices=["schur", "sweep"], help="Riccati method for the table")
    p.add_argument("--params", metavar="FILE", help="plant parameters file (TOML/JSON)")
    p.add_argument("--out", default="bfly-gains.bfg", help="output table file")
    p.add_argument("--json", action="store_true", help="print one JSON object")


def build_config(args):
    from tools.config import load_config      # scipy: imported only when designing
    cfg = load_config(args.config)
    if args.params:
        from gains.models.butterfly import ButterflyParams
        cfg = cfg.replace("plant", **ButterflyParams.from_file(args.params).__dict__)
    if args.period is not None:
        cfg = cfg.replace("orbit", period_s=args.period)
    changes = {}
    if args.Q is not None:
        changes["Q"] = floats(args.Q, 3, "--Q")
    for k in ("R", "q_h", "cells", "method"):
        if getattr(args, k) is not None:
            changes[k] = getattr(args, k)
    if changes:
        cfg = cfg.replace("design", **changes)
    return cfg


def run(args) -> int:
    from gains.design import design
    from gains.table import GainTable
    cfg = build_config(args)
    prog = Progress(quiet=args.json)
    d = design(cfg.plant, cfg.orbit, cfg.design, progress=prog)
    table = GainTable.from_design(d)
    path = table.save(Path(args.out))
    prog(f"wrote {path}")
    s = d.summary()
    s["table_path"] = str(path)
    if args.json:
        print(json.dumps(s, indent=1))
    else:
        print(format_summary(s))
    return 0


def format_summary(s: dict) -> str:
    lines = [
        f"gain table        {s.get('table_path', '')}",
        f"orbit period      {s['period_s']:.6g} s   (reachable {s['reachable_period_s'][0]:.3g} .. "
        f"{s['reachable_period_s'][1]:.3g} s)",
        f"dvarphi(0)        {s['dvarphi0']:.6f} rad/s   (range {s['dvarphi_range'][0]:.3f} .. "
        f"{s['dvarphi_range'][1]:.3f})",
        f"max |u*|          {s['max_abs_u_ff'] * 1e3:.2f} mN*m",
        f"min normal force  {s['normal_force_min_n'] * 1e3:.2f} mN",
        f"Floquet |mult|    xi: {', '.join(f'{v:.3g}' for v in s['floquet_abs'])}",
        f"                  (xi,h): {', '.join(f'{v:.3g}' for v in s['floquet_abs_extended'])}",
        f"b(theta)          {s['min_abs_b']:.4g} .. {s['max_abs_b']:.4g}   sup 1/|b| = {s['sup_inv_b']:.4g} "
        "N*m per s/rad of k",
        f"Gramian min eig   xi: {s['gramian_min_eig']:.4g}   (xi,h): {s['gramian_min_eig_extended']:.4g}",
        f"Riccati methods   agree to {s['riccati_methods_rel_diff']:.2e} (relative, on P)",
        f"max |K|           {', '.join(f'{v:.4g}' for v in s['K_abs_max'])}   "
        f"K_h in [{s['K_h_range'][0]:.3g}, {s['K_h_range'][1]:.3g}] N*m/s",
        f"synthesis         {s['synthesis_s']:.2f} s",
    ]
    return "\n".join(lines)
