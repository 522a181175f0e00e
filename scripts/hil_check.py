"""Hardware-in-the-loop across processes: `bfly sim-robot` serving slcan over TCP on
127.0.0.1, `bfly run --backend can --can-interface slcan` on the wall clock.

NOT part of the suite (run by hand: `.venv/bin/python -m pytest -q scripts/hil_check.py`):
on this machine the real-time pair is not reliable. Two causes in our code are gone
(python-can's slcan reader took a select+recv per byte - `hal/slcan_bulk.py` now reads
all waiting bytes, process CPU per tick 904 -> 477 us; the garbage collector's full passes
held the interpreter 13-38 ms - the loop now freezes the objects alive before its first
tick). What remains is the host: a bare Python sleep loop at 500 Hz with nothing else
running is up to 18-47 ms late (p99 4-35 ms; `bfly bench control`, figures
host_sleep_lateness_* and host_busy_gap_max_ms: even a loop that never sleeps is not run for
> 5 ms several times a second), the hypervisor descheduling the VM's CPUs. The timing of a
run: `scripts/telemetry_timing.py TELEMETRY.csv`; GC pauses: `scripts/gc_pauses.py run ...`. Both processes of
the pair stall that way, the torque is held
through each stall, and from h0 = 15 s (the sync law pushing xi to ~2.7 rad/s) the ball is
usually lost within 5-30 s; held on the orbit (h0 = 0) it survives 30 s.

The encoder staleness limit is 100 control periods (0.2 s) for these runs; the 3-period
limit itself is tested in lock-step (tests/tools/test_run.py, tests/hal/test_can_driver.py).
"""
import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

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
                                 "--ball-send", f"127.0.0.1:{udp}", "--ball-source", f"127.0.0.1:{udp + 1}",
                                 "--duration", str(duration)],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    line = p.stdout.readline()
    assert line.startswith("SIM_ROBOT_READY"), p.stderr.read()
    return p


def _controller(tcp, udp, tmp_path, h0, duration):
    return subprocess.Popen(BFLY + ["run", "--backend", "can", "--can-interface", "slcan",
                                    "--can-channel", f"socket://127.0.0.1:{tcp}", "--ball", "udp",
                                    "--ball-listen", f"127.0.0.1:{udp}",
                                    "--ball-from", f"127.0.0.1:{udp + 1}", "--h0", str(h0),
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
