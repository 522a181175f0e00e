"""`bfly bench`: measure design, control, simulation, vision and fleet figures here."""
from __future__ import annotations

import json
import statistics
import sys
import time


def add_arguments(p):
    p.add_argument("sections", nargs="*", help="sections to run (default: all): gains")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--quick", action="store_true", help="fewer repetitions")


def bench_gains(quick: bool) -> dict:
    from gains.design import design
    from gains.table import GainTable
    reps = 1 if quick else 3
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        d = design()
        times.append(time.perf_counter() - t0)
    table = GainTable.from_design(d)
    import numpy as np
    rng = np.random.default_rng(0)
    th = rng.uniform(0, 2 * np.pi, 20000 if not quick else 5000)
    lk = []
    for x in th:
        t0 = time.perf_counter_ns()
        table.lookup(x)
        lk.append(time.perf_counter_ns() - t0)
    lk.sort()
    return {
        "synthesis_s": min(times),
        "synthesis_target_s": 2.0,
        "riccati_s": d.timings_s["riccati"] + d.timings_s["riccati_extended"],
        "riccati_methods_rel_diff": d.riccati_methods_rel_diff,
        "lookup_median_us": lk[len(lk) // 2] / 1e3,
        "lookup_p99_us": lk[int(0.99 * len(lk))] / 1e3,
        "lookup_target_us": 5.0,
    }


SECTIONS = {"gains": bench_gains}


def run(args) -> int:
    wanted = args.sections or list(SECTIONS)
    unknown = [s for s in wanted if s not in SECTIONS]
    if unknown:
        from tools.cli import UserError
        raise UserError(f"unknown bench section(s) {unknown}; known: {list(SECTIONS)}")
    results = {}
    for name in wanted:
        print(f"[bench] {name} ...", file=sys.stderr, flush=True)
        results[name] = SECTIONS[name](args.quick)
    for name, res in results.items():
        print(f"== {name}")
        for k, v in res.items():
            if k.endswith("_target_s") or k.endswith("_target_us"):
                continue
            tgt = res.get(k.replace("_median", "").replace("_s", "") + "_target_s")
            print(f"  {k:32s} {v:.4g}" if isinstance(v, float) else f"  {k:32s} {v}")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(results, fh, indent=1)
    return 0
