"""The CAN motor driver against the simulated ODrive, over real python-can buses.

One behavioural suite, parametrized over two transports:
- `virtual`: driver and drive on a python-can virtual channel (in-process);
- `slcan`: the driver uses python-can's slcan client on `socket://127.0.0.1:PORT`,
  our SlcanServer bridges it to the virtual channel the drive sits on.
Lock-step runs on a SimClock at 500 Hz. TCP is asynchronous, so for slcan each tick
waits until every frame sent so far has crossed the bridge (`settle_*`); the
simulation is then frame-for-frame identical on both transports.

Plus: real-time round trips in-process, a cross-process HIL run over slcan with the
drive killed by SIGKILL, the slcan server protocol over a raw socket, recording, and a
SocketCAN vcan0 run that skips where the kernel has no CAN.
"""
from __future__ import annotations

import math
import os
import select
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest

from hal.can_bus import CanBusConfig, CanLink
from leaks import leaked_fds, new_threads, open_fds
from hal.can_codec import AxisState, ControlMode, InputMode, default_codec
from hal.can_motor import CanMotorConfig, CanMotorDriver
from hal.interfaces import (DriveFault, DriveStatus, HalError, MonotonicClock, SimClock)
from sim_hal.can_drive import SimulatedDrive
from sim_hal.can_drive_config import SimDriveConfig
from sim_hal.sim_can_motor import SimulatedCanMotor
from sim_hal.plant_protocol import RigidFramePlant
from sim_hal.slcan_server import SlcanServer

PERIOD_S = 0.002                   # 500 Hz control loop
LATENCY_S = SimDriveConfig().command_latency_s
QUANTUM_RAD = 2 * math.pi / SimDriveConfig().encoder_cpr
REPO = Path(__file__).resolve().parents[2]
TRANSPORTS = ["virtual", "slcan"]


# -- leak guard ------------------------------------------------------------------------


@pytest.fixture(autouse=True)
def no_leaks():
    """Fail a test that leaves threads or file descriptors behind."""
    threads, fds = set(threading.enumerate()), open_fds()
    yield
    extra = new_threads(threads, 2.0, poll_s=0.01)
    assert not extra, f"leaked threads: {extra}"
    leaked = leaked_fds(fds)
    assert not leaked, f"leaked file descriptors: {leaked}"


# -- transports ------------------------------------------------------------------------
def _wait(pred, what: str, timeout_s: float = 3.0) -> None:
    end = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > end:
            raise TimeoutError(f"transport did not settle: {what}")
        time.sleep(2e-5)


class Transport:
    """Where the drive sits (a virtual channel) and how the driver reaches it."""

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self.channel = f"bfly-test-{uuid.uuid4().hex}"
        self.drive_bus = can.Bus(interface="virtual", channel=self.channel)
        self.injector = can.Bus(interface="virtual", channel=self.channel)
        self.injected = 0
        self.server = None
        if kind == "slcan":
            self.server_bus = can.Bus(interface="virtual", channel=self.channel)
            self.server = SlcanServer(self.server_bus).start()
            self.bus_config = CanBusConfig(interface="slcan", channel=self.server.url)
        else:
            self.bus_config = CanBusConfig(interface="virtual", channel=self.channel)

    def inject(self, msg: can.Message) -> None:
        """Put a frame on the drive's channel from a third node."""
        self.injector.send(msg)
        self.injected += 1

    def settle_to_drive(self, drv: CanMotorDriver) -> None:
        """Every frame the driver sent is now queued at the drive."""
        if self.server is not None:
            _wait(lambda: self.server.stats["frames_to_bus"] >= drv.stats["frames_tx"],
                  "driver -> drive")

    def settle_to_driver(self, drv: CanMotorDriver, drive: SimulatedDrive) -> None:
        """Every frame put on the channel (drive, injector) is now queued at the driver."""
        if self.server is not None:
            expected = drive.stats["frames_tx"] + self.injected
            _wait(lambda: self.server.stats["frames_from_bus"] >= expected, "bus -> server")
            _wait(lambda: drv.stats["link"]["rx_received"] >= self.server.stats["frames_to_client"],
                  "server -> driver")

    def close(self) -> None:
        if self.server is not None:
            self.server.close()
            self.server_bus.shutdown()
        self.injector.shutdown()
        self.drive_bus.shutdown()


@pytest.fixture(params=TRANSPORTS)
def transport(request):
    t = Transport(request.param)
    yield t
    t.close()


class Rig:
    """Driver + simulated drive + rigid frame on one SimClock; `tick` = one loop period."""

    def __init__(self, transport: Transport, drive_cfg: SimDriveConfig | None = None,
                 motor_cfg: CanMotorConfig | None = None, inertia_kgm2: float = 1.581e-3):
        self.transport = transport
        self.clock = SimClock()
        self.plant = RigidFramePlant(inertia_kgm2)
        self.drive = SimulatedDrive(drive_cfg or SimDriveConfig(), self.plant,
                                    transport.drive_bus)
        self.drive.attach(self.clock)
        self.drv = CanMotorDriver(motor_cfg or CanMotorConfig(), transport.bus_config,
                                  self.clock)
        self.k = 0
        self.sample = None
        try:
            self.drv.open()
        except Exception:
            self.close()
            raise

    def tick(self, torque_nm: float = 0.0) -> DriveFault | None:
        """read -> check -> write at t = k*T, then advance the clock one period."""
        self.transport.settle_to_driver(self.drv, self.drive)
        self.sample = self.drv.read()
        fault = None
        try:
            self.drv.check(self.clock.now())
        except DriveFault as exc:
            fault = exc
        self.drv.write(torque_nm)
        self.transport.settle_to_drive(self.drv)
        self.k += 1
        self.clock.sleep_until(self.k * PERIOD_S)
        return fault

    def run(self, duration_s: float, torque_nm: float = 0.0, stop_on_fault: bool = True):
        """Tick for duration_s; returns (time of the first fault, fault) or (None, None)."""
        n = round(duration_s / PERIOD_S)
        for _ in range(n):
            t = self.clock.now()
            fault = self.tick(torque_nm)
            if fault is not None and stop_on_fault:
                return t, fault
        return None, None

    def read_now(self):
        """Settle and read at the current time (no clock advance)."""
        self.transport.settle_to_driver(self.drv, self.drive)
        self.sample = self.drv.read()
        return self.sample

    def close(self) -> None:
        try:
            self.drv.close()
        finally:
            self.drive.detach()
            self.drive.close()


@pytest.fixture
def make_rig(transport):
    rigs = []

    def make(**kw) -> Rig:
        rig = Rig(transport, **kw)
        rigs.append(rig)
        return rig

    yield make
    for rig in rigs:
        rig.close()


def _expected_angle(u_nm: float, inertia: float, t: float, t_on: float = LATENCY_S) -> float:
    dt = max(t - t_on, 0.0)
    return 0.5 * u_nm / inertia * dt * dt


# -- the behavioural suite -------------------------------------------------------------
def test_torque_moves_the_frame_as_physics_says(make_rig, record_property):
    rig = make_rig()
    rig.drv.arm()
    u = 0.05
    checked = 0
    for _ in range(250):
        assert rig.tick(u) is None
        s = rig.sample
        if s is not None and s.t > 0.05 and rig.k % 25 == 0:
            # the newest frame was emitted at the read time s.t (1 kHz, ticks on ms)
            assert abs(s.angle_rad - _expected_angle(u, rig.plant.J, s.t)) <= 0.51 * QUANTUM_RAD
            assert s.velocity_rad_s == pytest.approx(u / rig.plant.J * (s.t - LATENCY_S),
                                                     rel=1e-6)
            assert s.status == DriveStatus.ARMED and s.error_code == 0
            checked += 1
    assert checked >= 8
    st = rig.drv.stats
    assert st["decode_errors"] == 0 and st["encoder_frames"] >= 499
    assert st["heartbeats"] >= 10 and st["torque_writes"] == 250
    assert rig.drive.input_torque == pytest.approx(u) and rig.drive.applied_torque_nm == \
        pytest.approx(u)
    assert st["rtt_count"] >= 4 and all(v > 0 for v in (st["rtt_mean_s"], st["rtt_max_s"]))
    record_property("lockstep_rtt_mean_s", st["rtt_mean_s"])


def test_gear_sign_offset_and_current_units(make_rig):
    gear, sign, offset, kt = 3.0, -1, 0.3, 0.05
    rig = make_rig(
        drive_cfg=SimDriveConfig(gear_ratio=gear, sign=sign, encoder_offset_turns=offset,
                                 torque_constant_nm_per_a=kt),
        motor_cfg=CanMotorConfig(gear_ratio=gear, sign=sign,
                                 zero_offset_rad=sign * 2 * math.pi * offset / gear,
                                 torque_constant_nm_per_a=kt, torque_limit_nm=0.2))
    rig.drv.arm()
    u = 0.06
    rig.run(0.3, u)
    s = rig.read_now()
    # the drive got motor current = sign * u / gear / Kt
    assert rig.drive.input_torque == pytest.approx(sign * u / gear / kt, rel=1e-6)
    quantum_out = QUANTUM_RAD / gear
    assert abs(s.angle_rad - _expected_angle(u, rig.plant.J, s.t)) <= 0.51 * quantum_out
    assert s.angle_rad > 0 and s.velocity_rad_s > 0       # signs undone by the driver


def test_disarm_idles_the_drive_with_zero_torque(make_rig):
    rig = make_rig()
    rig.drv.arm()
    rig.run(0.2, 0.05)
    v_before = rig.read_now().velocity_rad_s
    rig.drv.disarm()
    assert rig.run(0.12, 0.05) == (None, None)     # writes after disarm are sent as 0
    s = rig.sample
    assert rig.drive.axis_state == AxisState.IDLE
    assert rig.drive.input_torque == 0.0 and rig.drive.applied_torque_nm == 0.0
    assert s.status == DriveStatus.IDLE
    # IDLE cuts the torque at once (no command latency), then the frame coasts (no
    # friction): the velocity is the one read at the disarm
    assert s.velocity_rad_s == pytest.approx(v_before, rel=1e-6)


def test_silence_is_detected_within_three_periods(make_rig, record_property):
    t_silence = 0.3
    rig = make_rig(drive_cfg=SimDriveConfig(can_silence_at_s=t_silence))
    rig.drv.arm()
    t_fault, fault = rig.run(0.6, 0.02)
    assert fault is not None and "encoder stale" in str(fault)
    delay = t_fault - t_silence
    record_property("silence_detection_s", delay)
    print(f"\n[{rig.transport.kind}] silence detected {delay * 1e3:.2f} ms after it began")
    assert 0 < delay <= 3 * PERIOD_S + 1e-9


def test_heartbeat_error_raises_then_recovers(make_rig):
    t_err = 0.21
    rig = make_rig(drive_cfg=SimDriveConfig(error_at_s=t_err))
    rig.drv.arm()
    t_fault, fault = rig.run(0.5, 0.02)
    assert fault is not None and "DRV_FAULT" in str(fault) and "0x20" in str(fault)
    assert 0 <= t_fault - t_err <= 1 / SimDriveConfig().heartbeat_rate_hz + PERIOD_S
    assert rig.sample.status == DriveStatus.ERROR and rig.sample.error_code == 0x20
    assert rig.drive.applied_torque_nm == 0.0
    rig.drv.disarm()
    rig.drv.clear_errors()
    rig.run(0.06, stop_on_fault=False)              # until the next heartbeat ...
    assert rig.tick() is None                       # ... reports no error
    rig.drv.arm()
    assert rig.run(0.2, 0.02) == (None, None)
    assert rig.sample.status == DriveStatus.ARMED and rig.drv.error_report == (0, 0x20)


def test_estop_latches_an_error(make_rig):
    rig = make_rig()
    rig.drv.arm()
    rig.run(0.05, 0.02)
    rig.drv.estop()
    t_fault, fault = rig.run(0.2, 0.02)
    assert fault is not None and "ESTOP_REQUESTED" in str(fault)
    assert rig.drive.axis_state == AxisState.IDLE


def test_stale_encoder_with_live_heartbeat(make_rig):
    rig = make_rig(drive_cfg=SimDriveConfig(encoder_rate_hz=100.0))   # 10 ms > 6 ms
    rig.drv.arm()
    t_fault, fault = rig.run(0.2)
    assert fault is not None and "encoder stale" in str(fault)
    assert t_fault <= 0.016 and rig.drv.stats["heartbeats"] >= 1


def test_missing_heartbeat(make_rig):
    rig = make_rig(drive_cfg=SimDriveConfig(heartbeat_rate_hz=0.0))
    t_fault, fault = rig.run(0.5)
    assert fault is not None and "no heartbeat ever" in str(fault)
    assert 0.3 < t_fault <= 0.3 + PERIOD_S + 1e-9


def test_five_percent_frame_drop_still_works(make_rig):
    rig = make_rig(drive_cfg=SimDriveConfig(can_drop=0.05, seed=7))
    rig.drv.arm()
    u = 0.05
    assert rig.run(0.4, u) == (None, None)
    s1 = rig.read_now()
    assert rig.run(0.4, u) == (None, None)
    s2 = rig.read_now()
    accel = (s2.velocity_rad_s - s1.velocity_rad_s) / (s2.t - s1.t)
    assert accel == pytest.approx(u / rig.plant.J, rel=0.02)
    ds, st = rig.drive.stats, rig.drv.stats
    assert ds["dropped_rx"] > 0 and ds["dropped_tx"] > 20
    assert st["encoder_frames"] < 800 and s2.status == DriveStatus.ARMED


def test_malformed_frames_are_ignored_and_counted(make_rig, transport):
    rig = make_rig()
    rig.drv.arm()
    rig.run(0.1, 0.05)
    nan_pos = bytes.fromhex("0000c07f00000000")          # Pos_Estimate = NaN
    inf_vel = bytes.fromhex("000000000000807f")          # Vel_Estimate = +inf
    bad = [can.Message(arbitration_id=0x001, data=bytes(7), is_extended_id=False),
           can.Message(arbitration_id=0x01F, data=bytes(8), is_extended_id=False),
           can.Message(arbitration_id=0x009, data=nan_pos, is_extended_id=False),
           can.Message(arbitration_id=0x009, data=inf_vel, is_extended_id=False),
           can.Message(arbitration_id=0x009, data=bytes(8), is_extended_id=True),
           can.Message(arbitration_id=0x009, data=bytes(3), is_extended_id=False)]
    other_node = default_codec().encode_message(5, "Get_Encoder_Estimates",
                                                {"Pos_Estimate": 99.0, "Vel_Estimate": 9.0})
    for msg in bad + [other_node]:
        transport.inject(msg)
    assert rig.run(0.1, 0.05) == (None, None)
    st = rig.drv.stats
    assert st["decode_errors"] == len(bad) and st["frames_other_node"] == 1
    s = rig.sample
    assert math.isfinite(s.angle_rad) and math.isfinite(s.velocity_rad_s)
    assert abs(s.angle_rad - _expected_angle(0.05, rig.plant.J, s.t)) <= 0.51 * QUANTUM_RAD
    assert rig.drive.stats["decode_errors"] == len(bad)    # the drive ignored them too


def test_slcan_lock_step_matches_virtual_frame_for_frame():
    """The settle barrier makes slcan lock-step runs identical to virtual ones, even with
    seeded frame drops (the drop sequence depends on the frame order)."""
    runs = {}
    for kind in TRANSPORTS:
        transport = Transport(kind)
        rig = Rig(transport, drive_cfg=SimDriveConfig(can_drop=0.05, seed=3))
        try:
            rig.drv.arm()
            trace = []
            for _ in range(150):
                rig.tick(0.03)
                s = rig.sample
                trace.append(None if s is None else (s.t, s.angle_rad, s.velocity_rad_s, s.status))
            runs[kind] = (trace, rig.drive.stats["dropped_tx"], rig.drv.stats["frames_rx"])
        finally:
            rig.close()
            transport.close()
    assert runs["virtual"] == runs["slcan"]
    assert runs["virtual"][1] > 0


def test_torque_limits_and_refusals(make_rig):
    rig = make_rig(drive_cfg=SimDriveConfig(max_torque_nm=0.08),
                   motor_cfg=CanMotorConfig(torque_limit_nm=0.1))
    with pytest.raises(ValueError, match="non-finite"):
        rig.drv.write(math.nan)
    rig.drv.write(0.05)                          # not armed: sent as 0
    rig.run(0.01)
    assert rig.drive.input_torque == 0.0
    rig.drv.arm()
    rig.run(0.05, 0.5)                           # driver clamps to 0.1, drive to 0.08
    assert rig.drive.input_torque == pytest.approx(0.1)
    assert rig.drive.applied_torque_nm == pytest.approx(0.08)
    assert rig.drv.stats["torque_clamped"] == 25 and rig.drive.stats["torque_clamped"] > 0


def test_drive_applies_torque_only_in_torque_control(make_rig, transport):
    rig = make_rig()
    codec = default_codec()
    for name, sig in (("Set_Controller_Mode", {"Control_Mode": ControlMode.POSITION_CONTROL,
                                               "Input_Mode": InputMode.PASSTHROUGH}),
                      ("Set_Axis_State", {"Axis_Requested_State": AxisState.CLOSED_LOOP_CONTROL}),
                      ("Set_Input_Torque", {"Input_Torque": 0.05})):
        transport.inject(codec.encode_message(0, name, sig))
    rig.clock.advance(0.05)          # no driver ticks: nobody else sends torque
    assert rig.drive.axis_state == AxisState.CLOSED_LOOP_CONTROL
    assert rig.drive.input_torque == pytest.approx(0.05) and rig.drive.applied_torque_nm == 0.0
    assert rig.plant.frame_angle_rad == 0.0


def test_driver_lifecycle_errors(transport):
    drv = CanMotorDriver(CanMotorConfig(), transport.bus_config, SimClock())
    with pytest.raises(HalError, match="not open"):
        drv.read()
    with drv:
        assert drv.read() is None and drv.is_open
    assert not drv.is_open
    drv.close()                                  # idempotent


def test_arm_retries_when_the_request_is_lost(make_rig):
    rig = make_rig()
    rig.drive.config = SimDriveConfig(can_drop=1.0)     # lose everything while arming ...
    rig.drv.arm()
    rig.run(0.004)
    rig.drive.config = SimDriveConfig()                 # ... then the bus recovers
    assert rig.run(0.2, 0.02) == (None, None)
    assert rig.drv.stats["arm_retries"] >= 1 and rig.sample.status == DriveStatus.ARMED


@pytest.mark.parametrize("suffix", [".asc", ".blf"])
def test_recording_with_can_logger(tmp_path, suffix):
    channel = f"bfly-rec-{uuid.uuid4().int % 10**9}99999"   # digits broke python-can's BLF
    path = tmp_path / f"traffic{suffix}"
    clock = SimClock()
    drive_bus = can.Bus(interface="virtual", channel=channel)
    drive = SimulatedDrive(SimDriveConfig(), RigidFramePlant(), drive_bus)
    drive.attach(clock)
    drv = CanMotorDriver(CanMotorConfig(), CanBusConfig(channel=channel, record_path=str(path)),
                         clock)
    try:
        with drv:
            drv.arm()
            for k in range(10):
                drv.read()
                drv.write(0.01)
                clock.sleep_until((k + 1) * PERIOD_S)
            drv.read()
            st = drv.stats
    finally:
        drive.close()
        drive_bus.shutdown()
    frames = list(can.LogReader(str(path)))
    ids = {m.arbitration_id for m in frames}
    assert len(frames) == st["link"]["tx"] + st["link"]["rx"] + 2   # + disarm's two
    assert st["link"]["record_errors"] == 0
    assert {0x001, 0x009, 0x00E, 0x007, 0x00B} <= ids
    assert 0x018 not in ids          # nothing cleared on open: latched errors are read first


def test_simulated_can_motor_backend_lock_step():
    clock, plant = SimClock(), RigidFramePlant()
    u = 0.04
    with SimulatedCanMotor(plant, clock, SimDriveConfig(node_id=3)) as motor:
        assert motor.config.node_id == 3 and motor.drive.axis_state == AxisState.IDLE
        motor.arm()
        for k in range(100):
            motor.read()
            motor.check(clock.now())
            motor.write(u)
            clock.sleep_until((k + 1) * PERIOD_S)
        s = motor.read()
        assert abs(s.angle_rad - _expected_angle(u, plant.J, s.t)) <= 0.51 * QUANTUM_RAD
        assert motor.drive.applied_torque_nm == pytest.approx(u)
    assert not motor.is_open and motor.drive is None
    with pytest.raises(ValueError, match="node_id"):
        SimulatedCanMotor(plant, clock, SimDriveConfig(node_id=1), CanMotorConfig(node_id=2))


# -- real time -------------------------------------------------------------------------
def _realtime_loop(drv, clock, duration_s, torque_fn, on_tick=None):
    """A plain 500 Hz loop; returns the list of (t, DriveFault) seen."""
    faults = []
    t0 = t_next = clock.now()
    while clock.now() - t0 < duration_s:
        t_next += PERIOD_S
        clock.sleep_until(t_next)
        drv.read()
        try:
            drv.check(clock.now())
        except DriveFault as exc:
            faults.append((clock.now() - t0, exc))
        drv.write(torque_fn(clock.now() - t0))
        if on_tick is not None and on_tick():
            break
    return faults


@pytest.mark.timeout(30)
def test_realtime_round_trip(transport, record_property):
    drive = SimulatedDrive(SimDriveConfig(), RigidFramePlant(), transport.drive_bus)
    clock = MonotonicClock()
    # real time on a shared machine: tolerate scheduling hiccups, measure the round trip
    drv = CanMotorDriver(CanMotorConfig(encoder_stale_s=0.1, rtt_probe_period_s=0.02),
                         transport.bus_config, clock)
    drive.start_realtime()
    try:
        with drv:
            drv.arm()
            _realtime_loop(drv, clock, 0.5, lambda t: 0.02)
            st = drv.stats
            n_enc = st["encoder_frames"]
    finally:
        drive.close()
    print(f"\n[{transport.kind}] real-time CAN round trip: mean {st['rtt_mean_s'] * 1e3:.3f} ms, "
          f"max {st['rtt_max_s'] * 1e3:.3f} ms over {st['rtt_count']} probes; "
          f"{n_enc} encoder frames in 0.5 s")
    record_property("rtt_mean_s", st["rtt_mean_s"])
    assert st["rtt_count"] >= 10 and 0 < st["rtt_mean_s"] < 0.05
    assert 300 <= n_enc <= 700 and st["decode_errors"] == 0


@pytest.fixture
def drive_process():
    """`python -m sim_hal.slcan_server` in a subprocess; yields (process, port)."""
    proc = subprocess.Popen([sys.executable, "-m", "sim_hal.slcan_server", "--port", "0"],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        ready, _, _ = select.select([proc.stdout], [], [], 20.0)
        line = proc.stdout.readline() if ready else ""
        assert line.startswith("SLCAN_PORT="), f"no port from drive process: {line!r}"
        yield proc, int(line.strip().split("=", 1)[1])
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()
        proc.stderr.close()


@pytest.mark.timeout(60)
def test_cross_process_slcan_and_sigkill(drive_process, record_property):
    proc, port = drive_process
    clock = MonotonicClock()
    u, t_on = 0.05, 0.1
    drv = CanMotorDriver(CanMotorConfig(encoder_stale_s=0.1),
                         CanBusConfig(interface="slcan", channel=f"socket://127.0.0.1:{port}"),
                         clock)
    with drv:
        drv.arm()
        samples = []
        faults = _realtime_loop(drv, clock, 0.6, lambda t: u if t >= t_on else 0.0,
                                on_tick=lambda: samples.append(drv.read()))
        assert faults == []
        st = drv.stats
        assert st["encoder_frames"] >= 300 and st["heartbeats"] >= 6
        got = list({id(s): s for s in samples if s is not None}.values())   # distinct samples
        moving = [s for s in got if s.t - got[0].t > t_on + 0.1]
        # arrival stamps jitter with the scheduler: fit the slope over all samples
        accel = np.polyfit([s.t for s in moving], [s.velocity_rad_s for s in moving], 1)[0]
        assert accel == pytest.approx(u / 1.581e-3, rel=0.2)
        assert moving[-1].angle_rad > moving[0].angle_rad + 1.0
        # kill the drive process: the next checks must fault
        os.kill(proc.pid, signal.SIGKILL)
        t_kill, ticks, fault = clock.now(), 0, None
        t_next = t_kill
        while fault is None and ticks < 100:
            t_next += PERIOD_S
            clock.sleep_until(t_next)
            ticks += 1
            drv.read()
            try:
                drv.check(clock.now())
            except DriveFault as exc:
                fault = exc
        detection = clock.now() - t_kill
    print(f"\n[slcan cross-process] SIGKILL detected after {ticks} ticks, "
          f"{detection * 1e3:.2f} ms: {fault}; round trip mean {st['rtt_mean_s'] * 1e3:.3f} ms")
    record_property("sigkill_detection_s", detection)
    # the link fault (the socket the kernel closes for the killed process), not the 0.1 s
    # encoder watchdog: within 50 ms, the VM's stall allowance (the kernel closes a killed
    # process's sockets after tearing down its memory: 2-4 ticks seen on a quiet host)
    assert fault is not None and "CAN link failed" in str(fault) and detection < 0.05


def _vcan0_missing() -> str | None:
    if not hasattr(socket, "AF_CAN"):
        return "SocketCAN not available: this Python/kernel has no socket.AF_CAN"
    if not os.path.exists("/sys/class/net/vcan0"):
        return "SocketCAN vcan0 absent (run scripts/vcan_up.sh: modprobe vcan, ip link add vcan0)"
    return None


@pytest.mark.skipif(_vcan0_missing() is not None, reason=str(_vcan0_missing()))
@pytest.mark.timeout(30)
def test_socketcan_vcan0_real_time():
    cfg = CanBusConfig(interface="socketcan", channel="vcan0")
    drive = SimulatedDrive(SimDriveConfig(node_id=11), RigidFramePlant(), cfg)
    clock = MonotonicClock()
    drv = CanMotorDriver(CanMotorConfig(node_id=11, encoder_stale_s=0.1), cfg, clock)
    drive.start_realtime()
    try:
        with drv:
            drv.arm()
            assert _realtime_loop(drv, clock, 0.4, lambda t: 0.05) == []
            s = drv.read()
            assert s.status == DriveStatus.ARMED and s.velocity_rad_s > 0
    finally:
        drive.close()


# -- the slcan server itself -----------------------------------------------------------
class _RawClient:
    def __init__(self, port: int) -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=2.0)
        self.buf = b""

    def cmd(self, text: str) -> bytes:
        self.sock.sendall(text.encode() + b"\r")
        return self.reply()

    def reply(self) -> bytes:
        while not any(c in self.buf for c in (b"\r", b"\a")):
            chunk = self.sock.recv(4096)
            if not chunk:
                raise ConnectionError("closed")
            self.buf += chunk
        idx = min(i for i in (self.buf.find(b"\r"), self.buf.find(b"\a")) if i >= 0)
        out, self.buf = self.buf[:idx + 1], self.buf[idx + 1:]
        return out

    def close(self) -> None:
        self.sock.close()


def test_slcan_server_protocol():
    channel = f"bfly-srv-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    peer = can.Bus(interface="virtual", channel=channel)
    try:
        with SlcanServer(bus) as server:
            c = _RawClient(server.port)
            try:
                assert c.cmd("V") == b"V1013\r" and c.cmd("N") == b"NBFLY\r"
                assert c.cmd("t0018" + "00" * 8) == b"\a"          # not open yet
                assert c.cmd("S8") == b"\r" and server.bitrate == 1_000_000
                assert c.cmd("O") == b"\r"
                assert c.cmd("S6") == b"\a"                        # no bit rate change while open
                assert c.cmd("t00E80000003F00000000") == b"z\r"
                got = peer.recv(timeout=1.0)
                assert (got.arbitration_id, bytes(got.data).hex()) == (0x00E, "0000003f00000000")
                assert c.cmd("r0438") == b"z\r"
                got = peer.recv(timeout=1.0)
                assert got.is_remote_frame and got.dlc == 8 and got.arbitration_id == 0x043
                assert c.cmd("T1ABCDEF02BEEF") == b"Z\r"
                assert peer.recv(timeout=1.0).is_extended_id
                for bad in ("t0019" + "00" * 8, "t00E4001122", "tXYZ1AA", "t8001AA", "Q",
                            "Z1", "t0012GG"):
                    assert c.cmd(bad) == b"\a", bad
                c.sock.sendall(b"x" * 100)                         # no terminator at all
                assert c.reply() == b"\a"
                peer.send(can.Message(arbitration_id=0x029, data=bytes.fromhex("0000803f000000c0"),
                                      is_extended_id=False))
                assert c.reply() == b"t02980000803F000000C0\r"
                second = socket.create_connection(("127.0.0.1", server.port), timeout=2.0)
                assert second.recv(16) == b"\a"                   # one client at a time
                second.close()
                assert c.cmd("C") == b"\r"
            finally:
                c.close()
            _wait(lambda: not server.client_connected, "disconnect")
            c2 = _RawClient(server.port)                           # a new client is served
            try:
                assert c2.cmd("O") == b"\r"
            finally:
                c2.close()
            assert server.stats["disconnects"] >= 1 and server.stats["refused_clients"] == 1
    finally:
        peer.shutdown()
        bus.shutdown()


def test_slcan_server_refuses_non_loopback():
    with pytest.raises(ValueError, match="loopback"):
        SlcanServer(None, host="0.0.0.0")


def test_link_reports_a_dead_peer():
    channel = f"bfly-dead-{uuid.uuid4().hex}"
    bus = can.Bus(interface="virtual", channel=channel)
    server = SlcanServer(bus).start()
    link = CanLink.open(CanBusConfig(interface="slcan", channel=server.url))
    try:
        server.close()                     # the peer goes away
        _wait(lambda: link.failed is not None, "link failure")
        assert "receive failed" in link.failed
    finally:
        link.close()
        bus.shutdown()


@pytest.mark.parametrize("clock_kind", ["monotonic", "sim"])
def test_an_encoder_sample_carries_its_receive_time_on_a_real_time_clock(clock_kind):
    """On the monotonic clock a sample is stamped when its frame was received (the
    python-can timestamp: the receive thread's, the kernel's, the virtual bus's send), not
    when the loop reads it - a frame that waited 30 ms is 30 ms old; on a simulated clock
    (no real time) it is stamped at the read."""
    chan = f"bfly-rx-{uuid.uuid4().hex[:8]}"
    clock = MonotonicClock() if clock_kind == "monotonic" else SimClock(5.0)
    drv = CanMotorDriver(CanMotorConfig(encoder_stale_s=1.0),
                         CanBusConfig(interface="virtual", channel=chan), clock)
    tx = can.Bus(interface="virtual", channel=chan)
    try:
        with drv:
            t_before = clock.now()
            tx.send(default_codec().encode_message(0, "Get_Encoder_Estimates",
                                                   {"Pos_Estimate": 0.25, "Vel_Estimate": 0.0}))
            t_sent = clock.now()
            time.sleep(0.03)
            s = drv.read()
            t_read = clock.now()
    finally:
        tx.shutdown()
    assert s is not None and s.angle_rad == pytest.approx(math.pi / 2)
    if clock_kind == "monotonic":
        assert t_before - 0.002 <= s.t <= t_sent + 0.002 and t_read - s.t >= 0.029
    else:
        assert s.t == t_read == 5.0
