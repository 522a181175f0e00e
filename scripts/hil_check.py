"""Hardware-in-the-loop across processes: `bfly sim-robot` serving slcan over TCP on
127.0.0.1, `bfly run --backend can --can-interface slcan` on the wall clock.

NOT part of the suite (run by hand: `.venv/bin/python -m pytest -q scripts/hil_check.py`):
on this 2-core machine the real-time pair is not reliable yet - the controller process
stalls for up to ~70 ms (python-can's slcan client reads one byte per call in a thread
that competes with the loop for the interpreter) and the loop skips hundreds of deadlines
per minute, so the unstable plant is sometimes lost (measured, see the closing note).

Python's slcan client reads one byte per call; on this 2-core machine encoder frames
arrive with gaps of up to ~70 ms under load (measured), so these runs set the encoder
staleness limit to 100 control periods (0.2 s); the 3-period limit itself is tested in
lock-step (tests/test_run.py, tests/test_can_driver.py).
"""
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from firmware_py.lifecycle import LifecycleState
from firmware_py.telemetry import read_telemetry

ROOT = Path(__file__).resolve().parents[1]   # the repository
BFLY = [sys.executable, "-m", "tools.cli"]


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start_robot(tcp, udp, duration):
    p = subprocess.Popen(BFLY + ["sim-robot", "--can-interface", "slcan", "--listen", f"127.0.0.1:{tcp}",
                                 "--ball-send", f"127.0.0.1:{udp}", "--duration", str(duration)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line.startswith("SIM_ROBOT_READY"), p.stderr.read()
    return p


def _controller(tcp, udp, tmp_path, h0, duration):
    return subprocess.Popen(BFLY + ["run", "--backend", "can", "--can-interface", "slcan",
                                    "--can-channel", f"socket://127.0.0.1:{tcp}", "--ball", "udp",
                                    "--ball-listen", f"127.0.0.1:{udp}", "--h0", str(h0),
                                    "--duration", str(duration), "--encoder-stale-periods", "100",
                                    "--quiet", "--json", str(tmp_path / "m.json"),
                                    "--telemetry", str(tmp_path / "tel.csv")],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _stop(*procs):
    for p in procs:
        if p.poll() is None:
            p.kill()
        p.communicate(timeout=10)


def test_hil_pair_converges_from_15s(tmp_path):
    tcp, udp = _free_port(), _free_port(socket.SOCK_DGRAM)
    robot = _start_robot(tcp, udp, 80)
    ctl = _controller(tcp, udp, tmp_path, 15, 55)
    try:
        out, err = ctl.communicate(timeout=120)
        assert ctl.returncode == 0, err
        m = json.loads((tmp_path / "m.json").read_text())
        for k in ("law", "h0", "duration_s", "final_abs_h", "t_converge_s", "max_abs_xi",
                  "rms_xi_after_converge", "max_abs_u", "saturated_fraction", "diverged", "periods"):
            assert k in m
        assert m["final_abs_h"] < 0.01 and not m["diverged"]
    finally:
        _stop(ctl, robot)


def test_sigkill_of_the_robot_stops_the_controller(tmp_path):
    tcp, udp = _free_port(), _free_port(socket.SOCK_DGRAM)
    robot = _start_robot(tcp, udp, 60)
    ctl = _controller(tcp, udp, tmp_path, 1, 30)
    try:
        time.sleep(4.0)
        assert ctl.poll() is None, ctl.communicate()[1]
        t_kill = time.monotonic()
        robot.send_signal(signal.SIGKILL)
        out, err = ctl.communicate(timeout=20)
        assert ctl.returncode != 0
        assert "stopped:" in err
        m = json.loads((tmp_path / "m.json").read_text())
        tel = read_telemetry(tmp_path / "tel.csv")
        assert tel["state"][-1] == LifecycleState.STOPPED and tel["torque_cmd_nm"][-1] == 0.0
        # the controller noticed within a few periods of the last frame it got
        t_last = np.nanmax(tel["enc_t_s"])
        t_stop = tel["t_start_s"][-1]
        assert t_stop - t_last < 100 / 500 + 0.01
        assert abs(t_last - t_kill) < 0.5          # ... and that frame came just before the kill
        assert m["stop_reason"]
    finally:
        _stop(ctl, robot)
