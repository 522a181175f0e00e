"""TelemetryWriter / read_telemetry: format, crash tolerance, SIGKILL loss bound, speed."""
from __future__ import annotations

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_py.telemetry import (TelemetryError, TelemetryWriter, read_telemetry,
                                   read_telemetry_metadata)

ROOT = Path(__file__).resolve().parents[2]


def test_roundtrip_metadata_trailer_nan_and_precision(tmp_path):
    p = tmp_path / "sub" / "t.csv"
    cols = ["tick", "t_s", "x_m", "flag"]
    with TelemetryWriter(p, cols, formats=["%d", "%.15g", "%.10g", "%d"],
                         metadata={"robot": "bfly-1", "gain": 0.5}, flush_every_rows=7) as w:
        for k in range(20):
            w.write((k, 123456.789012 + k * 0.002, math.nan if k == 3 else k * 0.1, k % 2))
        w.close(trailer={"stop_reason": "duration reached", "rows": w.rows_written})
    first = p.read_text().splitlines()[0]
    assert first.startswith("# {")
    tel = read_telemetry(p)
    assert list(tel) == cols
    np.testing.assert_array_equal(tel["tick"], np.arange(20))
    # %.15g keeps microseconds on a monotonic clock of ~1e5 s
    np.testing.assert_allclose(tel["t_s"], 123456.789012 + np.arange(20) * 0.002, rtol=0, atol=1e-9)
    assert math.isnan(tel["x_m"][3]) and tel["x_m"][4] == pytest.approx(0.4)
    meta = read_telemetry_metadata(p)
    assert meta["header"]["robot"] == "bfly-1" and meta["header"]["format"] == "bfly-telemetry"
    assert meta["header"]["flush_every_rows"] == 7
    assert meta["trailer"] == {"stop_reason": "duration reached", "rows": 20}


def test_truncated_last_line_and_bad_rows_are_dropped(tmp_path):
    p = tmp_path / "t.csv"
    with TelemetryWriter(p, ["a", "b", "c"]) as w:
        for k in range(5):
            w.write((k, 2 * k, 3 * k))
    with p.open("a") as fh:
        fh.write("5,10\n")        # a row with a wrong field count (corrupt)
        fh.write("6,12,18\n")
        fh.write("7,14,2")        # crash in the middle of a line: no newline
    tel = read_telemetry(p)
    np.testing.assert_array_equal(tel["a"], [0, 1, 2, 3, 4, 6])
    np.testing.assert_array_equal(tel["c"], [0, 3, 6, 9, 12, 18])
    assert read_telemetry_metadata(p)["trailer"] is None


def test_empty_run_and_refusals(tmp_path):
    p = tmp_path / "t.csv"
    TelemetryWriter(p, ["a", "b"]).close()
    tel = read_telemetry(p)
    assert tel["a"].shape == (0,) and tel["b"].shape == (0,)
    for bad in (["a", "a"], ["a,b"], [""], ["x y"], []):
        with pytest.raises(ValueError):
            TelemetryWriter(tmp_path / "bad.csv", bad)
    with pytest.raises(ValueError):
        TelemetryWriter(tmp_path / "bad.csv", ["a", "b"], formats=["%d"])
    with pytest.raises(ValueError):
        TelemetryWriter(tmp_path / "bad.csv", ["a"], formats=["%d %d"])
    with pytest.raises(ValueError):
        TelemetryWriter(tmp_path / "bad.csv", ["a"], flush_every_rows=0)
    w = TelemetryWriter(tmp_path / "c.csv", ["a"], flush_every_rows=50)
    w.close()
    w.close()                                   # idempotent
    with pytest.raises(TelemetryError):
        w.write((1,))
    with pytest.raises(TypeError):
        TelemetryWriter(tmp_path / "d.csv", ["a", "b"]).write((1,))
    with pytest.raises(TelemetryError):
        read_telemetry(tmp_path / "missing.csv")
    (tmp_path / "empty.csv").write_text("")
    with pytest.raises(TelemetryError):
        read_telemetry(tmp_path / "empty.csv")
    with pytest.raises(TelemetryError):
        TelemetryWriter(tmp_path / "c.csv" / "under_a_file.csv", ["a"])


CHILD = r"""
import os, signal, sys
from firmware_py.telemetry import TelemetryWriter
w = TelemetryWriter(sys.argv[1], ["k", "v"], formats=["%d", "%.10g"], flush_every_rows=50)
for k in range(int(sys.argv[2])):
    w.write((k, k * 0.5))
os.kill(os.getpid(), signal.SIGKILL)
"""


@pytest.mark.parametrize("n_rows", [120, 149, 150])
def test_sigkill_loses_at_most_the_unflushed_rows(tmp_path, n_rows):
    p = tmp_path / "k.csv"
    proc = subprocess.run([sys.executable, "-c", CHILD, str(p), str(n_rows)], cwd=ROOT,
                          capture_output=True, timeout=60)
    assert proc.returncode == -signal.SIGKILL, proc.stderr
    tel = read_telemetry(p)
    n = len(tel["k"])
    assert n == (n_rows // 50) * 50                 # exactly the flushed rows
    assert n_rows - n < 50
    np.testing.assert_array_equal(tel["k"], np.arange(n))
    np.testing.assert_allclose(tel["v"], np.arange(n) * 0.5)


def test_row_cost_is_a_few_microseconds(tmp_path):
    cols = [f"c{i}" for i in range(30)]
    row = tuple(float(i) * 1.2345678 for i in range(30))
    n = 20_000
    with TelemetryWriter(tmp_path / "speed.csv", cols, formats=["%.15g"] * 5 + ["%.10g"] * 25) as w:
        w.write(row)
        t = time.perf_counter()
        for _ in range(n):
            w.write(row)
        per_row = (time.perf_counter() - t) / n
    print(f"telemetry row cost: {per_row * 1e6:.2f} us (30 columns, flush every 50)")
    assert per_row < 40e-6          # loose bound on a shared machine; typically a few us
    assert len(read_telemetry(tmp_path / "speed.csv")["c0"]) == n + 1


def test_read_columns_streams_the_named_columns_like_read_telemetry(tmp_path):
    """The streaming reader for long runs agrees with read_telemetry, tolerates a cut last
    line and refuses an unknown column."""
    from firmware_py.telemetry import TelemetryError, TelemetryWriter, read_columns, read_telemetry
    p = tmp_path / "t.csv"
    with TelemetryWriter(p, ("a", "b", "c")) as w:
        for i in range(100):
            w.write((float(i), i * 0.5, float("nan") if i == 7 else -i))
    with open(p, "a") as fh:
        fh.write("1,2")                     # a crash mid-line
    full = read_telemetry(p)
    part = read_columns(p, ("c", "a"))
    assert set(part) == {"c", "a"} and len(part["a"]) == 100
    for k in part:
        np.testing.assert_array_equal(part[k], full[k])
    with pytest.raises(TelemetryError, match="no column"):
        read_columns(p, ("zz",))
