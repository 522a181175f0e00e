"""`bfly log convert IN OUT`: a recorded run to bfly telemetry, MCAP or the lab's log format.

IN may also be an MCAP recording (`--record`); OUT *.mcap (or `--to mcap`) writes one
(`tools.recording_convert`).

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
    p.add_argument("--to", choices=["bfly", "lab", "mcap"], default=None,
                   help="output format (default: mcap for OUT *.mcap, else bfly telemetry)")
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


def _to_mcap(args, rf):
    """OUT as an MCAP recording: bfly telemetry converted as it is (every column), other
    inputs through the telemetry of their segments."""
    import tempfile
    from pathlib import Path
    from tools.recording_convert import csv_to_mcap
    from tools.run_files import write_telemetry
    meta = {"bfly": {"command": "bfly log convert", "input": str(args.input), "source_kind": rf.kind}}
    if rf.kind == "bfly":
        csv_to_mcap([(args.input, "solo", 0)], args.output, meta)
        return Path(args.output)
    with tempfile.TemporaryDirectory(prefix="bfly-log-") as d:
        csv = write_telemetry(rf.segments, Path(d) / "t.csv", {"source_kind": rf.kind})
        csv_to_mcap([(csv, "solo", 0)], args.output, meta)
    return Path(args.output)


def run(args) -> int:
    from tools.run_files import read_runs, write_lab_log, write_telemetry
    rf = read_runs(args.input)
    args.to = args.to or ("mcap" if str(args.output).endswith(".mcap") else "bfly")
    if args.to == "lab":
        out = write_lab_log(rf.segments, args.output, reduce_pi=args.reduce_pi)
    elif args.to == "mcap":
        out = _to_mcap(args, rf)
    else:
        out = write_telemetry(rf.segments, args.output, {"source_kind": rf.kind})
    s = rf.summary()
    s["output"] = str(out)
    s["format"] = args.to
    if args.json != "-":
        print(format_summary(s) + f"\nwrote {out} ({args.to})", file=sys.stdout)
    emit_json(s, args.json)
    return 0
