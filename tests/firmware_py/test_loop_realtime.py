"""The loop in real time (MonotonicClock): grid, overrun without burst, SIGTERM/SIGINT
to a real process, measure_timing. Each run is short (<= ~1 s).

Timing bounds are loose on purpose: the machine is shared; exact-grid properties that do
not depend on load are asserted exactly.
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.loop import ControlLoop, ControlOutput, LoopConfig, open_loop_telemetry
from tools.bench_loop import measure_timing
from firmware_py.telemetry import read_telemetry, read_telemetry_metadata
from hal.interfaces import MonotonicClock
from sim_hal.direct_drive import DirectDrive
from sim_hal.plant_protocol import RigidFramePlant

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(autouse=True)
def _no_leaks():
    threads = threading.active_count()
    yield
    assert threading.active_count() == threads, "a test leaked a thread"


class SleepyController:
    """Small torque; blocks (time.sleep) once at a given step - a real stall."""

    telemetry_fields = ()

    def __init__(self, stall_at_step=None, stall_s=0.05):
        self.stall_at_step, self.stall_s, self.n = stall_at_step, stall_s, 0

    def ready(self, t, enc, ball):
        return True, "ok"

    def step(self, t, enc, ball):
        if self.n == self.stall_at_step:
            time.sleep(self.stall_s)
        self.n += 1
        return ControlOutput(0.001)


def _run(tmp_path, ctl, rate_hz, duration_s):
    clock = MonotonicClock()
    cfg = LoopConfig(rate_hz=rate_hz, duration_s=duration_s)
    path = tmp_path / "rt.csv"
    with DirectDrive(RigidFramePlant(), clock) as drive:
        res = ControlLoop(drive, None, clock, ctl, cfg, open_loop_telemetry(path, ctl, cfg)).run()
        writes = list(drive.writes)
        armed = drive.is_armed
    return res, read_telemetry(path), writes, armed


def _grid_checks(tel, rate_hz, n_total):
    t0 = tel["t_deadline_s"][0]
    k = tel["tick"]
    # every deadline is on the absolute grid t0 + k / rate (no drift)
    np.testing.assert_allclose(tel["t_deadline_s"] - t0, k / rate_hz, rtol=0, atol=1e-9)
    assert np.all(np.diff(k) >= 1)
    assert len(k) + int(tel["skipped"].sum()) == k[-1] + 1 <= n_total
    # ticks never start before their deadline; no deadline before the previous tick's end
    assert np.all(tel["lateness_s"] >= 0)
    ends = tel["t_start_s"] + tel["compute_s"]
    assert np.all(tel["t_deadline_s"][1:] >= ends[:-1] - 1e-9)


def test_realtime_fixed_rate(tmp_path):
    res, tel, writes, armed = _run(tmp_path, SleepyController(), 500.0, 0.5)
    assert res.exit_code == ExitCode.OK and not armed
    # a late final tick on a loaded machine may cover a grid point or two past the end
    assert abs(res.n_ticks + res.timing.skipped_deadlines - 250) <= 3
    _grid_checks(tel, 500.0, 250)
    assert res.timing.lateness_p50_s < 1e-3          # loose: shared machine
    assert writes[-1][1] == 0.0
    print("\nreal-time 500 Hz:", res.timing.as_ms())


def test_realtime_overrun_skips_without_burst(tmp_path):
    res, tel, writes, armed = _run(tmp_path, SleepyController(stall_at_step=50, stall_s=0.05),
                                   500.0, 0.4)
    assert res.exit_code == ExitCode.OK
    assert res.timing.overruns >= 1
    assert res.timing.skipped_deadlines >= 24
    i = int(np.argmax(tel["compute_s"]))
    assert tel["compute_s"][i] >= 0.05
    # the tick after the stall is the first grid point after its end, not a catch-up
    end = tel["t_start_s"][i] + tel["compute_s"][i]
    assert tel["t_deadline_s"][i + 1] >= end - 1e-9
    # the next grid point (the tick ends a little after compute)
    assert tel["t_deadline_s"][i + 1] - end < 1 / 500.0 + 1e-3
    assert tel["skipped"][i + 1] >= 24
    _grid_checks(tel, 500.0, 200)
    assert abs(res.n_ticks + res.timing.skipped_deadlines - 200) <= 3


CHILD = r"""
import json, sys
from firmware_py.loop import ControlLoop, ControlOutput, LoopConfig, open_loop_telemetry
from hal.interfaces import MonotonicClock
from sim_hal.direct_drive import DirectDrive
from sim_hal.plant_protocol import RigidFramePlant

class Announce:
    telemetry_fields = ("n",)
    def __init__(self): self.n = 0
    def ready(self, t, enc, ball):
        print("ACTIVE", flush=True)
        return True, "ok"
    def step(self, t, enc, ball):
        self.n += 1
        return ControlOutput(0.002, {"n": self.n})

clock = MonotonicClock()
ctl = Announce()
cfg = LoopConfig(rate_hz=500.0, duration_s=30.0)
with DirectDrive(RigidFramePlant(), clock) as drive:
    res = ControlLoop(drive, None, clock, ctl, cfg, open_loop_telemetry(sys.argv[1], ctl, cfg)).run()
    w = list(drive.writes)
    print(json.dumps({"last_write": w[-1][1], "max_write": max(u for _, u in w),
                      "armed": drive.is_armed, "events": [e for _, e in drive.events],
                      "n_ticks": res.n_ticks, "reason": res.stop_reason}), flush=True)
sys.exit(int(res.exit_code))
"""


@pytest.mark.parametrize("sig,code", [(signal.SIGTERM, ExitCode.TERMINATED),
                                      (signal.SIGINT, ExitCode.INTERRUPTED)])
def test_signal_to_a_running_process(tmp_path, sig, code):
    path = tmp_path / "sig.csv"
    proc = subprocess.Popen([sys.executable, "-c", CHILD, str(path)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.strip() == "ACTIVE", proc.stderr.read()
        time.sleep(0.3)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == int(code), err
    report = json.loads(out.strip().splitlines()[-1])
    assert report["last_write"] == 0.0 and report["max_write"] == 0.002
    assert report["armed"] is False and report["events"][-1] == "disarm"
    assert report["reason"] == f"signal {sig.name}"
    tel = read_telemetry(path)
    meta = read_telemetry_metadata(path)
    assert len(tel["tick"]) == report["n_ticks"] == meta["trailer"]["rows_written"] > 50
    assert meta["trailer"]["exit_code"] == int(code)
    assert tel["state"][-1] == LifecycleState.STOPPED and tel["torque_cmd_nm"][-1] == 0.0
    active = tel["state"] == LifecycleState.ACTIVE
    np.testing.assert_array_equal(tel["n"][active], np.arange(1, active.sum() + 1))


def test_measure_timing_reports_numbers():
    out = measure_timing(1000.0, 0.3)
    assert out["exit_code"] == 0
    assert abs(out["n_ticks"] + out["skipped_deadlines"] - 300) <= 30   # a stalled last tick on a loaded machine
    for key in ("lateness_p50_ms", "lateness_p99_ms", "lateness_max_ms", "compute_p50_ms",
                "compute_p99_ms", "overruns", "load_avg_1m"):
        assert np.isfinite(out[key]), key
    assert 0 <= out["lateness_p50_ms"] <= out["lateness_p99_ms"] <= out["lateness_max_ms"] + 1e-3
    print("\nmeasure_timing(1000 Hz, 0.3 s):", out)
