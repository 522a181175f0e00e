"""Fault matrix, process: SIGINT / SIGTERM to a running robot process.

A child process runs the whole sim stack (lock-step, `test_faults_hal.run_stack`, or the
real `bfly run --backend sim` command) for 10 simulated minutes; once its telemetry shows
ACTIVE ticks the test sends the signal. Required: the exit code says which signal, the
drive ended IDLE at zero torque (the child reports the simulated drive's state after the
loop's goodbye), and the telemetry is complete and readable up to the last tick (that
tick: STOPPED, zero torque; the trailer counts every row).

(The loop-level signal paths with a scripted controller are tests/firmware_py/test_loop.py and
tests/firmware_py/test_loop_realtime.py; SIGKILL of the controller loses at most the unflushed rows:
tests/firmware_py/test_telemetry.py; SIGKILL of the robot in HIL:
scripts/hil_check.py, and tests/hal/test_can_driver.py::test_cross_process_slcan_and_sigkill.)
"""
from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.telemetry import read_telemetry, read_telemetry_metadata

ROOT = Path(__file__).resolve().parents[2]

CHILD = r"""
import json, sys
sys.path[:0] = ["tests/system", "tests"]    # run from the repo: the stack and its helpers
from pathlib import Path
from test_faults_hal import run_stack
run = run_stack(Path(sys.argv[1]), duration_s=600.0, read_back=False)
print(json.dumps({"exit": int(run.result.exit_code), "reason": run.result.stop_reason,
                  "drive_after": list(run.extra["drive_after"]), "n_ticks": run.result.n_ticks,
                  "shutdown_errors": list(run.result.shutdown_errors)}), flush=True)
sys.exit(int(run.result.exit_code))
"""


def _wait_active(proc, path: Path, timeout_s: float = 60.0) -> None:
    """Until the telemetry file shows an ACTIVE row (rows reach the file every 50)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise AssertionError(f"child ended early: {proc.communicate()}")
        if path.exists():
            try:
                tel = read_telemetry(path)
            except Exception:            # header not written yet
                tel = None
            if tel is not None and np.any(tel["state"] == LifecycleState.ACTIVE):
                return
        time.sleep(0.05)
    raise AssertionError("child never became ACTIVE")


def _signal_child(argv, path: Path, sig) -> tuple[int, str, str]:
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    try:
        _wait_active(proc, path)
        time.sleep(0.3)
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    return proc.returncode, out, err


def _check_telemetry(path: Path, code: ExitCode, n_ticks: int | None = None) -> dict:
    tel = read_telemetry(path)
    meta = read_telemetry_metadata(path)
    n = len(tel["tick"])
    assert meta["trailer"] is not None, "no trailer: the file was not closed"
    assert n == meta["trailer"]["rows_written"] == meta["trailer"]["n_ticks"]
    if n_ticks is not None:
        assert n == n_ticks
    assert meta["trailer"]["exit_code"] == int(code)
    assert tel["state"][-1] == LifecycleState.STOPPED and tel["torque_cmd_nm"][-1] == 0.0
    # every executed tick has its row: tick numbers advance by 1 + the skipped deadlines
    np.testing.assert_array_equal(np.diff(tel["tick"]), 1 + tel["skipped"][1:])
    assert np.sum(tel["state"] == LifecycleState.ACTIVE) > 100
    return {"rows": n, "t_last_s": float(tel["t_start_s"][-1])}


@pytest.mark.parametrize("sig,code", [(signal.SIGINT, ExitCode.INTERRUPTED),
                                      (signal.SIGTERM, ExitCode.TERMINATED)])
def test_signal_stops_the_robot_drive_idle_telemetry_complete(tmp_path, sig, code):
    path = tmp_path / "tel.csv"
    rc, out, err = _signal_child([sys.executable, "-c", CHILD, str(path)], path, sig)
    assert rc == int(code), err
    report = json.loads(out.strip().splitlines()[-1])
    assert report["reason"] == f"signal {sig.name}"
    assert report["drive_after"] == [1, 0.0]                     # IDLE, no torque applied
    assert report["shutdown_errors"] == []
    _check_telemetry(path, code, report["n_ticks"])


def test_sigint_to_bfly_run(tmp_path):
    """The real command: `bfly run --backend sim` interrupted -> exit 130, says why."""
    path = tmp_path / "tel.csv"
    argv = [sys.executable, "-m", "tools.cli", "run", "--backend", "sim", "--camera", "ideal",
            "--duration", "600", "--quiet", "--telemetry", str(path),
            "--json", str(tmp_path / "m.json")]
    rc, out, err = _signal_child(argv, path, signal.SIGINT)
    assert rc == int(ExitCode.INTERRUPTED), err
    assert "stopped: signal SIGINT" in err
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["exit_code"] == 130 and m["stop_reason"] == "signal SIGINT"
    _check_telemetry(path, ExitCode.INTERRUPTED)
