"""Run a `bfly` command and print every garbage-collector pass longer than 3 ms.

Usage: .venv/bin/python scripts/gc_pauses.py run --backend can ... (any bfly arguments).
Each line: seconds since start, generation, duration, and the frozen-object count (non-zero
while a ControlLoop runs with `gc_freeze`). This is how the 13-38 ms full collections inside
`bfly run` over slcan were found (firmware_py/loop.py, LoopConfig.gc_freeze).
"""
import gc
import sys
import time

_T0 = time.monotonic()
_start = [0.0]


def _probe(phase, info):
    if phase == "start":
        _start[0] = time.perf_counter()
        return
    d = time.perf_counter() - _start[0]
    if d > 0.003:
        sys.stderr.write(f"t={time.monotonic() - _T0:.1f} s gc gen{info['generation']} "
                         f"{d * 1e3:.1f} ms frozen={gc.get_freeze_count()}\n")


if __name__ == "__main__":
    gc.callbacks.append(_probe)
    from tools.cli import main
    sys.exit(main(sys.argv[1:]))
