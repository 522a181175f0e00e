"""`bfly bench [SECTIONS...] [--json FILE] [--quick]`: measure on this machine.

Sections (default: all, in this order): gains (design: synthesis, Riccati methods,
lookup), control (law per tick, controller step, loop tick over virtual CAN and slcan,
CAN round trip, loop lateness at 500 Hz / 1 kHz), sim (`bfly sim`, one `bfly robust` cell,
`bfly run --backend sim`, the 6-robot lock-step fleet), vision (tracker speed, latency, varphi accuracy,
closed-loop varphi error), fleet (Zenoh self-time age on loopback). `design` is an alias
of `gains`. Each figure is printed beside its target from the issues with a pass/fail
mark, and with value / baseline where a baseline was measured in the same run. A figure
that cannot be measured here is printed as unavailable with the reason. Progress goes to
stderr; the table to stdout; --json FILE also writes the figures, the per-section details
and the machine context (cpu count, load average, versions).

Exit codes: 0 measured (whatever the marks say: speed is reported, not asserted), 1 if a
section crashed (its traceback is in the JSON), 2 for an unknown section.
"""
from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
import traceback

from tools.bench_common import BenchContext, Figure
from tools.bench_sections import SECTION_FUNCS

#: section name -> function(BenchContext) -> list[Figure]
SECTIONS = dict(SECTION_FUNCS)
ALIASES = {"design": "gains"}


def add_arguments(p):
    p.add_argument("sections", nargs="*", metavar="SECTION",
                   help=f"sections to run (default: all): {', '.join(SECTIONS)} (design = gains)")
    p.add_argument("--json", metavar="FILE", help="write the results as JSON")
    p.add_argument("--quick", action="store_true",
                   help="fewer repetitions and shorter runs (whole bench in under 2 minutes)")


def _versions() -> dict:
    from importlib import metadata
    out = {"python": platform.python_version()}
    for dist in ("numpy", "scipy", "opencv-python-headless", "python-can", "pyserial",
                 "cantools", "eclipse-zenoh"):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:   # context, not an error
            out[dist] = "not installed"
    return out


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def _load() -> list[float] | None:
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return None


def machine_context() -> dict:
    """CPU count/model, usable CPUs, load averages (1, 5, 15 min), platform, versions."""
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:
        usable = os.cpu_count()
    return {"cpu_count": os.cpu_count(), "cpus_usable": usable, "cpu_model": _cpu_model(),
            "load_avg_start": _load(), "platform": platform.platform(), "versions": _versions(),
            "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}


def resolve_sections(names: list[str]) -> list[str]:
    """Names (with aliases) -> section names in the given order, without duplicates.
    Raises UserError naming the unknown ones."""
    wanted = [ALIASES.get(s, s) for s in names] or list(SECTIONS)
    unknown = [s for s in names if ALIASES.get(s, s) not in SECTIONS]
    if unknown:
        from tools.cli import UserError
        raise UserError(f"unknown bench section(s) {', '.join(unknown)}; known: "
                        f"{', '.join(SECTIONS)} (design = gains)")
    return list(dict.fromkeys(wanted))


def _finite(v) -> float | None:
    return float(v) if v is not None and math.isfinite(float(v)) else None


def figure_records(figs: list[Figure]) -> dict:
    """Figures -> {name: {value, unit, target, pass, ratio, baseline, note}} (JSON-able;
    non-finite values become None with the note saying so)."""
    by_name = {f.name: f for f in figs}
    out = {}
    for f in figs:
        v = _finite(f.value) if f.value is not None else None
        note = f.note
        if f.value is not None and v is None:
            note = (note + "; " if note else "") + f"not finite ({f.value!r})"
        ratio = None
        b = by_name.get(f.baseline) if f.baseline else None
        if v is not None and b is not None and b.value is not None and _finite(b.value):
            ratio = v / float(b.value) if b.value != 0 else None
        out[f.name] = {"value": v, "unit": f.unit,
                       "target": None if f.target is None else f"{f.target[0]} {f.target[1]:g}",
                       "pass": f.passed() if v is not None else None,
                       "ratio": ratio, "baseline": f.baseline if ratio is not None else None,
                       "note": note}
    return out


def _fmt(v: float | None, unit: str) -> str:
    if v is None:
        return "n/a"
    a = abs(v)
    s = f"{v:.3g}" if a < 1000 else f"{v:.0f}"
    return f"{s} {unit}".rstrip()


def format_table(results: dict) -> str:
    """The printed table: section, figure, measured, target, mark, ratio to baseline."""
    lines = [f"{'section':8s} {'figure':38s} {'measured':>12s}  {'target':>12s}  {'':4s} ratio"]
    n_pass = n_fail = 0
    for sec, body in results["sections"].items():
        if body.get("error"):
            lines.append(f"{sec:8s} SECTION FAILED: {body['error'].strip().splitlines()[-1]}")
        for name, r in body["figures"].items():
            tgt = f"{r['target']} {r['unit']}".strip() if r["target"] else "-"
            mark = {True: "PASS", False: "FAIL", None: ""}[r["pass"]]
            n_pass += r["pass"] is True
            n_fail += r["pass"] is False
            ratio = f"{r['ratio']:.3g}x {r['baseline']}" if r["ratio"] is not None else ""
            line = f"{sec:8s} {name:38s} {_fmt(r['value'], r['unit']):>12s}  {tgt:>12s}  {mark:4s} {ratio}"
            if r["value"] is None:
                line += f"  ({r['note']})"
            lines.append(line.rstrip())
    m = results["machine"]
    lines.append(f"targets met: {n_pass} of {n_pass + n_fail}; {m['cpus_usable']} usable CPUs, "
                 f"load average {m['load_avg_start']} at start, {m.get('load_avg_end')} at end; "
                 f"{results['wall_s']:.1f} s{' (--quick)' if results['quick'] else ''}")
    return "\n".join(lines)


def run_sections(names: list[str], quick: bool, say=None) -> dict:
    """Run the named sections; returns the results dict written as JSON."""
    say = say or (lambda msg: None)
    results = {"command": ["bfly", "bench"] + names + (["--quick"] if quick else []),
               "quick": quick, "machine": machine_context(), "sections": {}}
    cache: dict = {}
    t_all = time.perf_counter()
    for name in names:
        ctx = BenchContext(quick=quick, say=say, cache=cache)
        t0 = time.perf_counter()
        say(f"{name} ...")
        err = None
        figs: list[Figure] = []
        try:
            figs = SECTIONS[name](ctx)
        except Exception:
            err = traceback.format_exc()
            say(f"{name} FAILED:\n{err}")
        results["sections"][name] = {"wall_s": time.perf_counter() - t0, "figures": figure_records(figs),
                                     "details": _clean(ctx.details), "error": err}
        say(f"{name} done in {time.perf_counter() - t0:.1f} s")
    results["wall_s"] = time.perf_counter() - t_all
    results["machine"]["load_avg_end"] = _load()
    return results


def run(args) -> int:
    names = resolve_sections(args.sections)
    t0 = time.perf_counter()

    def say(msg: str) -> None:
        print(f"[bench {time.perf_counter() - t0:6.1f} s] {msg}", file=sys.stderr, flush=True)

    results = run_sections(names, args.quick, say)
    print(format_table(results))
    if args.json:
        from gains.files import atomic_write
        atomic_write(args.json, json.dumps(results, indent=1, default=_json_default, allow_nan=False),
                     "--json")
        say(f"wrote {args.json}")
    # a target FAIL is a measurement on this host, not an error: exit 1 only if a section
    # could not run (README)
    return 1 if any(s["error"] for s in results["sections"].values()) else 0


def _clean(o):
    """A JSON-able copy: numpy scalars/arrays to Python, non-finite floats to None."""
    import numpy as np
    if isinstance(o, dict):
        return {str(k): _clean(v) for k, v in o.items()}
    if isinstance(o, (list, tuple, np.ndarray)):
        return [_clean(v) for v in (o.tolist() if isinstance(o, np.ndarray) else o)]
    if isinstance(o, np.generic):
        o = o.item()
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return o if isinstance(o, (str, int, float, bool, type(None))) else str(o)


def _json_default(o):
    import numpy as np
    if isinstance(o, np.generic):
        return o.item()
    if isinstance(o, np.ndarray):
        return o.tolist()
    return str(o)
