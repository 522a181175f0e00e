"""`bfly fleet --record F.mcap` (processes): one MCAP file with each robot's channels
/bfly/<fleet>/<id>/{tick,drive,fleet,log}, written by one recorder process
(`tools.recording_live`) following every robot's telemetry CSV in the work directory
while the fleet runs; a robot killed mid-run (`--kill`) is recorded up to its last line
with "recording cut". The lock-step fleet writes no telemetry: --record refuses it."""
from __future__ import annotations

import contextlib
import os
import tempfile
import time
from pathlib import Path

from gains.config_validation import ConfigError

__all__ = ["fleet_recording", "refuse_lockstep"]


@contextlib.contextmanager
def fleet_recording(args, fc, lc, prog):
    """Yields the fleet name the robots run under (args.fleet_name or a fresh one, as
    tools.fleet_runs would choose); with --record, sets args.workdir (a temporary one if
    none) and records the robots' CSVs there until the block ends."""
    fleet = args.fleet_name
    if not getattr(args, "record", None):
        yield fleet
        return
    fleet = fleet or f"r{os.getpid()}x{int(time.monotonic() * 1000) % 100000}"
    wd = Path(args.workdir or tempfile.mkdtemp(prefix="bfly_fleet_")).absolute()
    wd.mkdir(parents=True, exist_ok=True)
    args.workdir = str(wd)
    sources = [(wd / f"telemetry_{i}.csv", fleet, i) for i in range(fc.robots)]
    for path, _, _ in sources:          # a reused work directory: no old rows recorded
        path.unlink(missing_ok=True)
    from tools.record_options import run_metadata
    from tools.recording_live import LiveRecording
    rec = LiveRecording(args.record, sources, {"bfly": run_metadata("fleet", args, None, lc)}).start()
    prog(f"recording {args.record}: channels /bfly/{fleet}/<0..{fc.robots - 1}>/{{tick,drive,fleet,log}}")
    try:
        yield fleet
    finally:
        summary = rec.finish(ended=True)     # the robots have ended: a CSV without trailer is cut
        prog(f"recording {args.record}: {summary.get('messages')} messages"
             + (f" (cut: {summary['cut']})" if summary.get("cut") else ""))


def refuse_lockstep(args) -> None:
    if getattr(args, "record", None) and args.lockstep:
        raise ConfigError("--record: the lock-step fleet writes no telemetry to record; "
                          "run the process fleet (without --lockstep)")
