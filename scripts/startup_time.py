"""Start-up time of `bfly` sub-commands: the wall time of each command line, best of N.

Usage: .venv/bin/python scripts/startup_time.py [--reps N] [--imports]

Runs each command below as a fresh process (the venv's `bfly`), --reps times, and prints
the best and the median wall time. `run sim 0.5 s` is a whole short run (start-up, 0.5 s
simulated on the lock-step clock, telemetry written); the `--help` ones are start-up alone
(the parser of every command is built). --imports also prints, per command, which of the
heavy libraries (SciPy's optimize/linalg, OpenCV, python-can, cantools, Zenoh, Matplotlib,
distributed, numba) the process had imported when it ended. Measures only; changes nothing.
"""
from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

BFLY = str(Path(sys.executable).with_name("bfly"))
HEAVY = ("scipy.optimize", "scipy.linalg", "cv2", "can", "cantools", "zenoh", "matplotlib",
         "distributed", "numba")


def commands(out: str) -> dict[str, list[str]]:
    """Label -> argv of the commands timed (outputs under the temporary directory `out`)."""
    return {
        "bfly --help": ["--help"],
        "bfly run --help": ["run", "--help"],
        "bfly sim-robot --help": ["sim-robot", "--help"],
        "bfly check --help": ["check", "--help"],
        "bfly run --backend sim --duration 0.5": [
            "run", "--backend", "sim", "--duration", "0.5", "--no-stream", "--quiet",
            "--telemetry", os.path.join(out, "t.csv")],
    }


def best_of(argv: list[str], reps: int) -> tuple[float, float]:
    """(best, median) wall seconds of `bfly argv` over `reps` runs; raises on a failure."""
    times = []
    for _ in range(reps):
        t = time.perf_counter()
        subprocess.run([BFLY, *argv], check=True, stdout=subprocess.DEVNULL)
        times.append(time.perf_counter() - t)
    return min(times), statistics.median(times)


def heavy_imports(argv: list[str]) -> list[str]:
    """The HEAVY modules in sys.modules when `bfly argv` ends (run in-process by a child)."""
    code = ("import sys, contextlib, io\nfrom tools.cli import main\n"
            "with contextlib.redirect_stdout(io.StringIO()):\n"
            "    try:\n        main(sys.argv[1:])\n    except SystemExit:\n        pass\n"
            f"print(' '.join(m for m in {HEAVY!r} if m in sys.modules))")
    r = subprocess.run([sys.executable, "-c", code, *argv], check=True, capture_output=True,
                       text=True)
    return r.stdout.split()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--reps", type=int, default=5)
    ap.add_argument("--imports", action="store_true", help="also list the heavy imports")
    a = ap.parse_args(argv)
    print(f"load average {os.getloadavg()[0]:.2f}; best / median of {a.reps}, wall s")
    with tempfile.TemporaryDirectory() as out:
        for label, args in commands(out).items():
            best, med = best_of(args, a.reps)
            line = f"  {label:40s} {best:6.3f}  {med:6.3f}"
            if a.imports:
                line += "   imports: " + (" ".join(heavy_imports(args)) or "-")
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
