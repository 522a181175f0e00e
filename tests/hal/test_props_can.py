"""Property tests (hypothesis): no CAN traffic makes the CAN motor driver crash or hand
the loop a non-finite measurement, and no encoder values it can hand over make the
controller command a non-finite or out-of-limit torque.

1. Frames from a third node on a live bus (python-can `virtual`, lock-step): any
   arbitration id, payload length and content, RTR and extended flags, error frames,
   encoder frames with any float32 (NaN, inf, 1e38), heartbeats with any error bits and
   state, for our node or another. Contract: `read()` never raises and returns None or a
   finite sample stamped now; `check()` raises nothing but DriveFault; every frame on
   the bus is received and counted; the simulated drive survives them too.
2. The controller fed any finite encoder samples the driver can produce (|angle|,
   |velocity| up to 2 pi * 3.4e38) and any ball samples: each step returns a finite
   torque within the limit, or asks to stop. (Codec-level fuzzing is
   tests/hal/test_can_codec.py.)
"""
from __future__ import annotations

import math
import uuid

import can
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from firmware_py.controller import ClockSchedule, Controller
from gains.table import IDX, GainTable
from hal.can_bus import CanBusConfig
from hal.can_codec import CMD_ID_BITS, default_codec
from hal.can_motor import CanMotorConfig, CanMotorDriver
from hal.interfaces import BallSample, DriveFault, DriveStatus, EncoderSample, SimClock
from sim_hal.can_drive import SimulatedDrive
from sim_hal.can_drive_config import SimDriveConfig
from fault_injection import float_payload
from sim_hal.plant_protocol import RigidFramePlant

CODEC = default_codec()
PERIOD_S = 0.002
TICKS = 40
SETTINGS = settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.too_slow])

_f32 = st.floats(width=32, allow_nan=True, allow_infinity=True)
_node = st.one_of(st.just(0), st.integers(0, 63))


def _arb(node: int, name: str) -> int:
    return (node << CMD_ID_BITS) | CODEC.cmd_id(name)


_frame = st.one_of(
    st.builds(lambda a, d, r, e: can.Message(arbitration_id=a, data=b"" if r else d,
                                             is_remote_frame=r, is_extended_id=e,
                                             dlc=len(d) if not r else min(len(d), 8)),
              st.integers(0, 0x7FF), st.binary(max_size=8), st.booleans(), st.booleans()),
    st.builds(lambda n, p, v: can.Message(arbitration_id=_arb(n, "Get_Encoder_Estimates"),
                                          data=float_payload(CODEC, "Get_Encoder_Estimates",
                                                             {"Pos_Estimate": p, "Vel_Estimate": v}),
                                          is_extended_id=False), _node, _f32, _f32),
    st.builds(lambda n, err, state: CODEC.encode_message(n, "Heartbeat", {
        "Axis_Error": err, "Axis_State": state, "Procedure_Result": 0, "Trajectory_Done_Flag": 0}),
        _node, st.one_of(st.just(0), st.integers(0, 2**32 - 1)), st.integers(0, 255)),
    st.just(can.Message(is_error_frame=True, arbitration_id=0, data=b"")),
)


@SETTINGS
@given(st.lists(st.tuples(st.integers(0, TICKS - 1), _frame), max_size=25))
def test_any_bus_traffic_gives_finite_samples_and_only_drive_faults(schedule):
    channel = f"bfly-props-{uuid.uuid4().hex}"
    clock = SimClock()
    drive_bus = can.Bus(interface="virtual", channel=channel)
    injector = can.Bus(interface="virtual", channel=channel)
    drive = SimulatedDrive(SimDriveConfig(), RigidFramePlant(), drive_bus)
    drv = CanMotorDriver(CanMotorConfig(), CanBusConfig(interface="virtual", channel=channel), clock)
    injected = 0
    try:
        drive.attach(clock)
        drv.open()
        drv.arm()
        for k in range(TICKS):
            for _, msg in [s for s in schedule if s[0] == k]:
                injector.send(msg)
                injected += 1
            now = clock.now()
            sample = drv.read()
            if sample is not None:
                assert math.isfinite(sample.angle_rad) and math.isfinite(sample.velocity_rad_s)
                assert sample.t <= now and isinstance(sample.status, DriveStatus)
            try:
                drv.check(now)
            except DriveFault as exc:
                assert str(exc)
            drv.write(0.01)
            clock.sleep_until((k + 1) * PERIOD_S)
        drv.read()
        st_ = drv.stats
        # every frame is counted: data frames by the driver, error frames by the link
        assert st_["frames_rx"] + st_["link"]["error_frames"] == drive.stats["frames_tx"] + injected
        assert drive.stats["rx_seen"] == st_["frames_tx"] + injected
    finally:
        drv.close()
        drive.close()
        injector.shutdown()
        drive_bus.shutdown()


# --------------------------------------------------------------------------- controller
TABLE = GainTable.default()
_big = st.floats(min_value=-3.4e38, max_value=3.4e38, allow_nan=False).map(lambda v: 2 * math.pi * v)
_ball = st.one_of(st.none(),
                  st.builds(lambda age, ph: (age, ph), st.floats(0.0, 0.5),
                            st.floats(allow_nan=False, allow_infinity=False)),
                  st.builds(lambda age, x, y: (age, x, y), st.floats(0.0, 0.5),
                            st.floats(-1e6, 1e6), st.floats(-1e6, 1e6)))


def _warm_controller():
    row = TABLE.lookup(0.0)
    x0, v, dphi = row[IDX["x_star_0"]], row[IDX["x_star_2"]], row[IDX["x_star_3"]]
    ctl = Controller(TABLE, t_ref_of=ClockSchedule(0.5))
    t = 0.0
    for k in range(200):
        t = k * PERIOD_S
        te = math.floor(t * 60.0) / 60.0
        ok, _ = ctl.ready(t, EncoderSample(t, x0 + v * t, v, DriveStatus.ARMED),
                          BallSample(te, math.nan, math.nan, 1.0, dphi * te))
        if ok:
            return ctl, t
    raise AssertionError("the controller never became ready on the orbit")


@SETTINGS
@given(st.lists(st.tuples(_big, _big, _ball), min_size=1, max_size=8))
def test_any_encoder_values_give_a_bounded_command_or_a_stop(steps):
    ctl, t = _warm_controller()
    for angle, vel, b in steps:
        t += PERIOD_S
        if b is None:
            ball = None
        elif len(b) == 2:
            ball = BallSample(t - b[0], math.nan, math.nan, 1.0, b[1])
        else:
            ball = BallSample(t - b[0], b[1], b[2], 1.0, None)
        out = ctl.step(t, EncoderSample(t, angle, vel, DriveStatus.ARMED), ball)
        assert out.stop_reason or (math.isfinite(out.torque_nm) and abs(out.torque_nm) <= 0.1), out
        if out.stop_reason:
            break
