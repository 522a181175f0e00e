"""The paper's rig in the loop across processes: one `bfly sim-robot --servo-listen
--tracker-listen` (the servo box and the tracker on loopback TCP) serving, one after the
other, `bfly check --backend servo` and `bfly run --backend servo --ball tracker`
controllers that end every way a run ends on this rig: SIGTERM, the box going
silent (the robot SIGSTOPped: the watchdog), the robot SIGKILLed (connection loss). Each
leaves the box at zero torque with `stop` (the box tells what it got), the run's last row
at zero torque, one `stopped:` line. The loop runs on the box's pace. (The 15 s-late
convergence is measured by scripts/servo_hil.py; docs/lab.md has its numbers.)"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.telemetry import read_columns
from tools.fleet_runs import REPO

BFLY = [sys.executable, "-m", "tools.cli"]


class Robot:
    """`bfly sim-robot` with both rig ports; its stderr lines collected in `events`."""

    def __init__(self) -> None:
        self.proc = subprocess.Popen(BFLY + ["sim-robot", "--servo-listen", "127.0.0.1:0",
                                             "--tracker-listen", "127.0.0.1:0", "--ball-send",
                                             "127.0.0.1:9", "--ball-source", "127.0.0.1:0",
                                             "--duration", "120"],
                                     cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        line = self.proc.stdout.readline()
        assert line.startswith("SIM_ROBOT_READY servo="), line
        self.ports = dict(kv.split("=") for kv in line.split()[1:])
        self.events: list[str] = []
        threading.Thread(target=self._collect, daemon=True).start()

    def _collect(self) -> None:
        for line in self.proc.stderr:
            self.events.append(line.strip())

    def wait_event(self, text: str, timeout: float = 5.0) -> str | None:
        t_end = time.monotonic() + timeout
        while time.monotonic() < t_end:
            for e in list(self.events):
                if text in e:
                    return e
            time.sleep(0.05)
        return None

    def close(self) -> None:
        if self.proc.poll() is None:
            os.kill(self.proc.pid, signal.SIGCONT)
            self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.fixture(scope="module")
def robot():
    r = Robot()
    yield r
    r.close()


def _wait_rows(path, n: int, timeout: float, proc=None) -> bool:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end and (proc is None or proc.poll() is None):
        try:
            if sum(1 for _ in open(path)) > n:
                return True
        except OSError:
            pass
        time.sleep(0.1)
    return False


def _start_run(robot, tmp_path, stale_periods: str = "300"):
    # a watchdog of 0.33 s: on this shared VM only what the test does may stop the run
    return subprocess.Popen(
        BFLY + ["run", "--backend", "servo", "--servo-endpoint", f"127.0.0.1:{robot.ports['servo']}",
                "--ball", "tracker", "--tracker-endpoint", f"127.0.0.1:{robot.ports['tracker']}",
                "--h0", "1", "--duration", "60", "--no-stream", "--encoder-stale-periods",
                stale_periods, "--telemetry", str(tmp_path / "tel.csv"), "--json",
                str(tmp_path / "m.json"), "--quiet"],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _ended(run, err: str, code, why: str, tmp_path):
    """The run ended with `code` and one stop line containing `why`; its last row is
    STOPPED at zero torque; returns the telemetry."""
    assert run.returncode in (code if isinstance(code, tuple) else (code,)), err
    lines = [ln for ln in err.splitlines() if ln.startswith("bfly run: stopped:")]
    assert len(lines) == 1 and why in lines[0], err
    t = read_columns(str(tmp_path / "tel.csv"), ("t_start_s", "state", "torque_cmd_nm"))
    assert int(t["state"][-1]) == LifecycleState.STOPPED and t["torque_cmd_nm"][-1] == 0.0
    return t


@pytest.mark.timeout(60)
def test_check_reads_the_box_and_the_tracker(robot, tmp_path):
    out = subprocess.run(BFLY + ["check", "--backend", "servo", "--servo-endpoint",
                                 f"127.0.0.1:{robot.ports['servo']}", "--tracker-endpoint",
                                 f"127.0.0.1:{robot.ports['tracker']}", "--measure-s", "0.5",
                                 "--non-interactive", "--skip", "realtime", "--json", "-", "--quiet"],
                         cwd=REPO, capture_output=True, text=True, timeout=50)
    checks = {c["name"]: c for c in json.loads(out.stdout)["checks"]}
    for name in ("servo box", "servo packets", "servo stop", "servo clamp", "tracker"):
        assert checks[name]["status"] == "PASS", checks[name]
    # the rate and jitter are measured (their verdict depends on this VM's load)
    assert "states/s here" in checks["servo rate"]["value"]
    assert "gap median" in checks["servo jitter"]["value"]
    assert "exposure to arrival median" in checks["tracker delay"]["value"]
    assert robot.wait_event("sent stop (torque before it 0 N*m)")


@pytest.mark.timeout(60)
@pytest.mark.parametrize("sig, code, rows", [(signal.SIGTERM, ExitCode.TERMINATED, 1500)])
def test_a_signal_stops_the_run_at_zero_torque_on_the_box_pace(robot, tmp_path, sig, code, rows):
    """(SIGINT takes the loop's same path: tests/system/test_faults_process.py)"""
    robot.events.clear()
    run = _start_run(robot, tmp_path)
    try:
        assert _wait_rows(tmp_path / "tel.csv", rows, 40.0, run), \
            run.stderr.read() if run.poll() is not None else ""
        run.send_signal(sig)
        _, err = run.communicate(timeout=20)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    t = _ended(run, err, code, f"signal {sig.name}", tmp_path)
    if rows > 1000:
        # every tick on a state of its own (its encoder stamp is new), one about every 1.1 ms
        # (the simulated box's period; a loaded VM slows the box itself)
        enc = read_columns(str(tmp_path / "tel.csv"), ("enc_t_s",))["enc_t_s"][:-1]
        fresh = float(np.mean(np.diff(enc) > 0))
        spacing = float(np.median(np.diff(t["t_start_s"][:-1])))
        assert fresh > 0.8 and 0.0009 < spacing < 0.0025, (fresh, spacing)
    assert robot.wait_event("sent stop (torque before it 0 N*m)"), robot.events
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["backend"] == "servo" and m["rate_hz"] == pytest.approx(1 / 0.0011)


@pytest.mark.timeout(60)
def test_a_silent_box_trips_the_watchdog_and_gets_zero_torque_and_stop(robot, tmp_path):
    robot.events.clear()
    run = _start_run(robot, tmp_path, "150")      # 165 ms: before the ball-lost 0.3 s
    try:
        assert _wait_rows(tmp_path / "tel.csv", 400, 40.0, run), \
            run.stderr.read() if run.poll() is not None else ""
        os.kill(robot.proc.pid, signal.SIGSTOP)
        try:
            _, err = run.communicate(timeout=20)
        finally:
            os.kill(robot.proc.pid, signal.SIGCONT)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    # the driver's silence check or the loop's encoder-age watchdog, whichever ticks first
    why = "servo box silent" if "servo box silent" in err else "stale"
    _ended(run, err, (ExitCode.DRIVE_FAULT, ExitCode.WATCHDOG), why, tmp_path)
    # the commands wait in the socket while the box is stopped: it reads them on SIGCONT
    assert robot.wait_event("sent stop (torque before it 0 N*m)"), robot.events


@pytest.mark.timeout(60)
def test_a_killed_robot_stops_the_run_at_once(robot, tmp_path):
    run = _start_run(robot, tmp_path)
    try:
        assert _wait_rows(tmp_path / "tel.csv", 400, 40.0, run), \
            run.stderr.read() if run.poll() is not None else ""
        time.sleep(0.5)
        t_kill = time.monotonic()
        robot.proc.kill()
        _, err = run.communicate(timeout=20)
    finally:
        if run.poll() is None:
            run.kill()
            run.wait()
    t = _ended(run, err, ExitCode.DRIVE_FAULT, "closed the connection", tmp_path)
    # the stop came right after the kill (bounded by what this VM does to a process;
    # scripts/servo_hil.py --kill-after counts the ticks)
    assert 0.0 <= t["t_start_s"][-1] - t_kill < 0.2, t["t_start_s"][-1] - t_kill
