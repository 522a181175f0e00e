"""Fault matrix, the adapter going away over slcan, in real time (the one real-time run of
the matrix): the loop drives the real CAN driver over python-can's slcan client on
socket://127.0.0.1:PORT, an SlcanServer bridges it to the simulated drive running in
real time; at t = 1 s the adapter's socket is closed (the server goes away with it).
Before that the wall clock is stepped by +1 h and -2 h (real time: the loop must not care).

On this shared 2-core machine the slcan client's reader thread sees encoder frames with
gaps of tens of ms (hundreds when other jobs load it), so the encoder and heartbeat
watchdogs are relaxed here (200 ms, 1 s; scripts/hil_check.py: 50 ms): what is measured is how fast
the closed socket itself is noticed (the link failure, not a watchdog).
(Cross-process: scripts/hil_check.py::test_sigkill_of_the_robot_stops_the_controller and
tests/hal/test_can_driver.py::test_cross_process_slcan_and_sigkill kill the robot process.)
"""
from __future__ import annotations

import threading
import time
import uuid

import can
import numpy as np
import pytest

from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.loop import ControlLoop, ControlOutput, LoopConfig, open_loop_telemetry
from firmware_py.telemetry import read_telemetry
from hal.can_bus import CanBusConfig
from leaks import new_threads
from hal.can_motor import CanMotorConfig, CanMotorDriver
from hal.interfaces import MonotonicClock
from sim_hal.can_drive import SimulatedDrive
from sim_hal.can_drive_config import SimDriveConfig
from fault_injection import WallClock
from sim_hal.plant_protocol import RigidFramePlant
from sim_hal.slcan_server import SlcanServer

RATE_HZ = 500.0
STALE_PERIODS = 100.0


class _CutAt:
    """Zero torque controller that steps the wall clock by +1 h at 0.4 s and -2 h at 0.6 s
    (the loop must not notice: it runs on monotonic time) and closes the adapter's socket
    at t_cut (loop clock)."""

    telemetry_fields = ()

    def __init__(self, server: SlcanServer, t_cut: float, wall: WallClock) -> None:
        self.server, self.t_cut, self.t0, self.wall = server, t_cut, None, wall
        self.cut_at: float | None = None
        self._steps = [(0.4, 3600.0), (0.6, -7200.0)]

    def ready(self, t, enc, ball):
        return True, "test"

    def step(self, t, enc, ball):
        if self.t0 is None:
            self.t0 = t
        while self._steps and t - self.t0 >= self._steps[0][0]:
            self.wall.step(self._steps.pop(0)[1])
        if self.cut_at is None and t - self.t0 >= self.t_cut:
            self.cut_at = time.monotonic()
            threading.Thread(target=self.server.close, daemon=True).start()
        return ControlOutput(0.002)


@pytest.mark.timeout(60)
def test_slcan_socket_closed_stops_the_loop(tmp_path, record_property):
    threads = set(threading.enumerate())
    channel = f"bfly-slcan-cut-{uuid.uuid4().hex}"
    drive_bus = can.Bus(interface="virtual", channel=channel)
    server_bus = can.Bus(interface="virtual", channel=channel)
    server = SlcanServer(server_bus).start()
    drive = SimulatedDrive(SimDriveConfig(), RigidFramePlant(), drive_bus)
    clock = MonotonicClock()
    drv = CanMotorDriver(CanMotorConfig(encoder_stale_s=STALE_PERIODS / RATE_HZ,
                                        heartbeat_timeout_s=1.0, torque_limit_nm=0.1),
                         CanBusConfig(interface="slcan", channel=server.url), clock)
    wall = WallClock()
    ctl = _CutAt(server, 1.0, wall)
    cfg = LoopConfig(rate_hz=RATE_HZ, duration_s=5.0, encoder_stale_periods=STALE_PERIODS)
    tel_path = tmp_path / "tel.csv"
    try:
        drive.start_realtime()
        with drv, wall:
            res = ControlLoop(drv, None, clock, ctl, cfg, open_loop_telemetry(tel_path, ctl, cfg)).run()
    finally:
        server.close()
        drive.close()
        server_bus.shutdown()
        drive_bus.shutdown()
    tel = read_telemetry(tel_path)
    assert ctl.cut_at is not None, f"stopped before the cut: {res.stop_reason}"
    assert res.exit_code == ExitCode.DRIVE_FAULT, res.stop_reason
    assert "CAN link failed" in res.stop_reason
    detect = res.t_stop_s - ctl.cut_at
    record_property("detect_after_socket_closed_s", detect)
    print(f"\n[slcan] socket closed -> loop stopped after {detect * 1e3:.1f} ms: {res.stop_reason}")
    assert 0 <= detect < 0.1
    assert tel["state"][-1] == LifecycleState.STOPPED and tel["torque_cmd_nm"][-1] == 0.0
    assert len(tel["tick"]) == res.n_ticks
    assert np.sum(tel["state"] == LifecycleState.ACTIVE) > 300
    # the wall-clock steps (+1 h, -2 h) left the tick grid alone: no tick a second late
    assert wall.steps == [3600.0, -7200.0]
    assert np.max(tel["lateness_s"]) < 0.5 and np.all(np.diff(tel["t_start_s"]) >= 0)
    extra = new_threads(threads, 3.0)
    assert not extra, f"leaked threads: {extra}"
