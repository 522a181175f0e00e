"""`bfly log convert IN OUT`: a recorded run to bfly telemetry (or to the lab's log format).

IN is bfly telemetry or a lab controller log (a terminal transcript will do: see
`tools.run_files`); every run in it becomes one segment of OUT (a `segment` column).
`--to lab` writes the lab's format instead (one line per tick, for the lab's own tools
and for fixtures). Prints what was read: segments, ticks, camera samples, the malformed
and ignored lines. `--json F` writes that summary.
"""
from __future__ import annotations

import sys

from tools.common import emit_json


def add_arguments(p):
    p.add_argument("action", choices=["convert"], help="what to do")
    p.add_argument("input", metavar="IN", help="bfly telemetry or a lab log")
    p.add_argument("output", metavar="OUT", help="the file to write")
    p.add_argument("--to", choices=["bfly", "lab"], default="bfly",
                   help="output format (default bfly telemetry)")
    p.add_argument("--reduce-pi", action="store_true", dest="reduce_pi",
                   help="--to lab: theta and phi reduced by a multiple of pi, as some versions log")
    p.add_argument("--json", metavar="FILE", help="the summary as JSON ('-' = stdout)")


def format_summary(s: dict) -> str:
    ticks = ", ".join(str(n) for n in s["ticks"])
    cams = ", ".join(str(n) for n in s["camera_samples"])
    lines = [f"read {s['path']} ({s['kind']}): {s['segments']} segment(s), ticks {ticks}, "
             f"camera samples {cams}",
             f"  lines {s['lines']}, data {s['data_lines']}, malformed {s['malformed_lines']} "
             f"(skipped), other {s['ignored_lines']} (ignored)"]
    lines += [f"  {n}" for n in s["notes"]]
    return "\n".join(lines)


def run(args) -> int:
    from tools.run_files import read_runs, write_lab_log, write_telemetry
    rf = read_runs(args.input)
    if args.to == "lab":
        out = write_lab_log(rf.segments, args.output, reduce_pi=args.reduce_pi)
    else:
        out = write_telemetry(rf.segments, args.output, {"source_kind": rf.kind})
    s = rf.summary()
    s["output"] = str(out)
    s["format"] = args.to
    if args.json != "-":
        print(format_summary(s) + f"\nwrote {out} ({args.to})", file=sys.stdout)
    emit_json(s, args.json)
    return 0
