"""`bfly bench identify`: `bfly identify` and `bfly replay` on 10 minutes of 1 kHz logs.

The logs are built from real recordings of the simulated rig (`bfly excite` step, hold
and rolling at 1 kHz, friction and noise on; `bfly sim --rate 1000` of the stabilized
orbit with the lab camera) repeated as the runs of one lab-format file each - a lab's
file holds several runs - to 10 minutes of ticks in all (--quick: 2 minutes). Each
command is timed as a user runs it: a `bfly` process from start to exit, reading the
file included. Targets: identify <= 10 s, replay <= 20 s (10 minutes).
"""
from __future__ import annotations

import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from tools.bench_common import BenchContext, Figure

BFLY = [sys.executable, "-m", "tools.cli"]


def _bfly(*args, cwd=None, cpu: list | None = None) -> float:
    """Run `bfly args`; its wall time, s (cpu: the child's user + system CPU s appended)."""
    import resource
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    r = subprocess.run([*BFLY, *args], capture_output=True, text=True, cwd=cwd)
    dt = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    if r.returncode != 0:
        raise RuntimeError(f"bfly {' '.join(args)}: exit {r.returncode}: {r.stderr.strip()[-400:]}")
    if cpu is not None:
        cpu.append(after.ru_utime - before.ru_utime + after.ru_stime - before.ru_stime)
    return dt


def _tile(src: list[Path], minutes: float, out: Path) -> float:
    """Write the runs of `src` repeated to `minutes` of ticks as one lab log; its length, s."""
    from tools.run_files import read_all, write_lab_log
    segs = read_all([str(p) for p in src])
    one = sum(s.duration_s for s in segs)
    k = max(1, math.ceil(minutes * 60 / one))
    write_lab_log(segs * k, out)
    return k * one


def bench_identify(ctx: BenchContext) -> list[Figure]:
    minutes = ctx.pick(2.0, 10.0)
    with tempfile.TemporaryDirectory(prefix="bfly-bench-id-") as d:
        d = Path(d)
        ctx.say("identify: recording the simulated rig's step, hold and rolling runs at 1 kHz")
        ex = ["excite", "--non-interactive", "--rate", "1000", "--sim-inertia-error", "0.2"]
        _bfly(*ex, "--experiment", "step", "--duration", "20", "--out", str(d / "step.csv"))
        _bfly(*ex, "--experiment", "hold", "--speeds", "1,3,6", "--hold-s", "3",
              "--out", str(d / "hold.csv"))
        _bfly(*ex, "--experiment", "rolling", "--duration", "20", "--out", str(d / "roll.csv"))
        _bfly("sim", "--rate", "1000", "--noise", "--friction", "--camera-rate", "190",
              "--delay", "0.01", "--h0", "0", "--duration", "60", "--quiet",
              "--record", str(d / "orbit.mcap"))
        frame_s = _tile([d / "step.csv", d / "hold.csv"], minutes / 2, d / "frame.log")
        ball_s = _tile([d / "roll.csv"], minutes / 2, d / "ball.log")
        orbit_s = _tile([d / "orbit.mcap"], minutes, d / "orbit.log")
        ctx.say(f"identify: bfly identify on {frame_s + ball_s:.0f} s, "
                f"bfly replay on {orbit_s:.0f} s of 1 kHz lab logs")
        cpu: list[float] = []
        t_id = _bfly("identify", str(d / "frame.log"), str(d / "ball.log"), "--json",
                     str(d / "id.json"), cpu=cpu)
        t_rp = _bfly("replay", str(d / "orbit.log"), "--json", str(d / "rp.json"), cpu=cpu)
    scale = 10.0 / minutes
    note = (f"a bfly process start to exit on {minutes:g} min of 1 kHz lab logs"
            + ("" if minutes == 10 else f" (x {scale:g} for the 10-min target)"))
    cpu_note = "the process's user + system CPU time (what a loaded host does not inflate much)"
    return [Figure("identify_10min_1khz_s", t_id * scale, "s", ("<=", 10.0), note=note),
            Figure("identify_10min_1khz_cpu_s", cpu[0] * scale, "s", note=cpu_note),
            Figure("replay_10min_1khz_s", t_rp * scale, "s", ("<=", 20.0), note=note),
            Figure("replay_10min_1khz_cpu_s", cpu[1] * scale, "s", note=cpu_note)]
