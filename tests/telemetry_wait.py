"""Waiting on a running process's telemetry file for what must happen.

A robot's telemetry has one row per executed tick, but not one per tick number: a tick
whose deadline was skipped (a host stall) never gets a row, so waiting for the row of a
given tick (`"\\n40,"`) can wait for ever (issue 24 bug 12). Wait for a number of rows
flushed instead (rows reach the file in blocks of `flush_every_rows`, 50 by default).
"""
from __future__ import annotations

import time
from pathlib import Path


def rows_flushed(path: Path) -> int:
    """Complete data rows in a telemetry file (not the '#' comments, not the column
    header, not a last line still being written); 0 if it does not exist yet."""
    try:
        text = Path(path).read_text()
    except OSError:
        return 0
    lines = text.split("\n")[:-1]             # the part after the last newline is not whole
    data = [ln for ln in lines if ln and not ln.startswith("#")]
    return max(len(data) - 1, 0)               # minus the column header


def wait_rows(path: Path, n: int, timeout_s: float, alive=lambda: True) -> int:
    """Until the file has >= n rows (returns their count), alive() is False or timeout_s
    passed (returns the count then, < n)."""
    deadline = time.monotonic() + timeout_s
    while True:
        got = rows_flushed(path)
        if got >= n or not alive() or time.monotonic() >= deadline:
            return got
        time.sleep(0.1)
