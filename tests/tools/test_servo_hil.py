"""The paper's rig in the loop across processes: `bfly sim-robot --servo-listen
--tracker-listen` (the servo box and the tracker on loopback TCP) and `bfly run --backend
servo --ball tracker`. The loop runs on the box's pace, and a SIGKILL of the simulated
robot stops `bfly run` with one line, its last row at zero torque. (The 15 s-late
convergence is measured by scripts/servo_hil.py; docs/lab.md has its numbers.)"""
from __future__ import annotations

import json
import subprocess
import sys
import time

import numpy as np
import pytest

from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.telemetry import read_columns
from tools.fleet_runs import REPO


def _wait_rows(path, n: int, timeout: float) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if sum(1 for _ in open(path)) > n:
                return True
        except OSError:
            pass
        time.sleep(0.1)
    return False


@pytest.mark.timeout(90)
def test_servo_hil_pair_runs_on_the_box_and_a_killed_robot_stops_it(tmp_path):
    robot = subprocess.Popen([sys.executable, "-m", "tools.cli", "sim-robot", "--servo-listen",
                              "127.0.0.1:0", "--tracker-listen", "127.0.0.1:0", "--ball-send",
                              "127.0.0.1:9", "--ball-source", "127.0.0.1:0", "--duration", "60"],
                             cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    tel = tmp_path / "tel.csv"
    run = None
    try:
        line = robot.stdout.readline()
        assert line.startswith("SIM_ROBOT_READY servo="), line
        ports = dict(kv.split("=") for kv in line.split()[1:])
        run = subprocess.Popen(
            [sys.executable, "-m", "tools.cli", "run", "--backend", "servo", "--servo-endpoint",
             f"127.0.0.1:{ports['servo']}", "--ball", "tracker", "--tracker-endpoint",
             f"127.0.0.1:{ports['tracker']}", "--h0", "1", "--duration", "60", "--no-stream",
             "--encoder-stale-periods", "300", "--telemetry", str(tel), "--json",
             str(tmp_path / "m.json"), "--quiet"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        # ~2 s of ticks (telemetry is flushed in blocks: wait for rows well into the run);
        # a watchdog of 0.33 s: on this shared VM only the kill may stop the run
        assert _wait_rows(tel, 1500, timeout=40.0), run.stderr.read() if run.poll() is not None else ""
        time.sleep(1.0)
        t_kill = time.monotonic()
        robot.kill()
        out, err = run.communicate(timeout=20)
    finally:
        if robot.poll() is None:
            robot.kill()
        robot.wait(timeout=10)
        if run is not None and run.poll() is None:
            run.kill()
            run.wait()
    assert run.returncode == int(ExitCode.DRIVE_FAULT), err
    lines = [ln for ln in err.splitlines() if ln.startswith("bfly run: stopped:")]
    assert len(lines) == 1 and "closed the connection" in lines[0], err
    t = read_columns(str(tel), ("t_start_s", "state", "torque_cmd_nm"))
    active = t["state"] == LifecycleState.ACTIVE
    ts = t["t_start_s"][active]
    # on the box's pace (a state every 1.1 ms): the median tick spacing
    spacing = float(np.median(np.diff(ts)))
    assert 0.0009 < spacing < 0.0014, spacing
    assert int(t["state"][-1]) == LifecycleState.STOPPED and t["torque_cmd_nm"][-1] == 0.0
    # the stop came right after the kill (bounded by what this VM does to a process)
    assert 0.0 <= t["t_start_s"][-1] - t_kill < 0.2, t["t_start_s"][-1] - t_kill
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["backend"] == "servo" and m["rate_hz"] == pytest.approx(1 / 0.0011)
