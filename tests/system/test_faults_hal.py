"""Fault matrix, HAL level: the whole `bfly run --backend sim` stack in lock-step with
faults injected where they enter (tests/fault_injection.py), detection and reaction times
measured from the telemetry.

The stack (`run_stack`) is the one `tools/wiring.build_robot` composes for `bfly run --backend sim` - the real loop
(firmware_py.loop), controller (estimator, phase, law (21)), CAN driver and codec over a
python-can virtual bus to the simulated ODrive turning the simulated plant, the ball
through the ideal delayed channel or rendered images + the real tracker - with the fault
hooks of `fault_injection` (tests/fault_injection.py) in between. Everything runs on one SimClock at 500 Hz.

`PYTHONPATH=tests python tests/system/test_faults_hal.py` prints the measured numbers of docs/faults.md as JSON
(the same functions the tests assert on).
"""
from __future__ import annotations

import json
import math
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from firmware_py.controller import ClockSchedule, Controller
from firmware_py.estimate import EstimatorConfig
from firmware_py.laws import LawConfig
from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.loop import ControlLoop, LoopConfig, open_loop_telemetry
from firmware_py.telemetry import read_telemetry, read_telemetry_metadata
from gains.models.butterfly import ButterflyParams
from gains.table import IDX, GainTable
from hal.can_motor import CanMotorConfig
from sim_hal.can_drive_config import SimDriveConfig
from fault_injection import (BusWindow, CanFaultSchedule, Corruption, FaultyBallSensor,
                            FaultyCanMotor, FaultyLaw, PayloadCorruptor, StallClock,
                            hide_ball_at)
from sim_hal.plant import ButterflyPlant, PlantConfig

RATE_HZ = 500.0
PERIOD_S = 1.0 / RATE_HZ
ACTIVE, STOPPED = LifecycleState.ACTIVE, LifecycleState.STOPPED


# --------------------------------------------------------------------------- the rig
@dataclass
class StackRun:
    """What one run left behind: the LoopResult, telemetry (dict of arrays, or None for a
    long run read by streaming), metadata, stats of driver / drive / ball wrapper, and
    the objects (controller, plant, motor) for further checks."""

    result: object
    tel: dict | None
    meta: dict
    driver_stats: dict
    drive_stats: dict
    ball: FaultyBallSensor
    ctl: Controller
    plant: ButterflyPlant
    motor: FaultyCanMotor
    clock: StallClock
    extra: dict = field(default_factory=dict)

    @property
    def t_first_active(self) -> float:
        act = self.tel["state"] == ACTIVE
        return float(self.tel["t_start_s"][act][0]) if act.any() else math.nan

    @property
    def t_stop(self) -> float:
        return float(self.tel["t_start_s"][-1])


def _table() -> GainTable:
    global _TABLE
    try:
        return _TABLE
    except NameError:
        _TABLE = GainTable.default()
        return _TABLE


def run_stack(tel_path, *, h0_s: float = 1.0, duration_s: float = 4.0, seed: int = 0,
              camera: str = "ideal", camera_latency_s: float = 0.015, fps_hz: float = 60.0,
              drive: dict | None = None, stale_periods: float = 3.0,
              windows=(), corruptions=(), ball_faults: dict | None = None,
              stalls_s=(), law_fault: tuple[int, str] | None = None,
              unplug_at_s: float | None = None, hide_ball_at_s: float | None = None,
              scene: dict | None = None, camera_cfg: dict | None = None,
              listeners=(), controller_wrapper=None, read_back: bool = True,
              flush_every_rows: int = 50, estimator: dict | None = None,
              motor: dict | None = None) -> StackRun:
    """Run the sim stack once with faults; see the module doc. Times are on the loop
    clock (s, from 0). drive: SimDriveConfig overrides (can_drop, can_silence_at_s,
    error_at_s, ...). windows: BusWindow list. corruptions: Corruption list.
    ball_faults: FaultyBallSensor keyword arguments. stalls_s: StallClock stalls.
    law_fault: (fail_at_call, "raise" | "nan"). estimator: EstimatorConfig overrides.
    motor: CanMotorConfig overrides (the client's watchdogs).
    scene / camera_cfg: SceneConfig / SimCameraConfig overrides for camera="render". listeners: callables(run_objects)
    returning SimClock listeners to add (for soak checks). controller_wrapper(ctl): a
    Controller-protocol wrapper around the real controller (for online checks).
    """
    table = _table()
    params = ButterflyParams()
    lc = LawConfig()
    clock = StallClock(0.0, stalls_s)
    ctl = Controller(table, lc, EstimatorConfig(**(estimator or {})), params,
                     t_ref_of=ClockSchedule(h0_s))
    if law_fault is not None:
        ctl.law = FaultyLaw(ctl.law, *law_fault)
    row = table.lookup(0.0)
    x0 = [row[IDX["x_star_0"]], 0.0, row[IDX["x_star_2"]], row[IDX["x_star_3"]]]
    plant = ButterflyPlant(params, x0, PlantConfig())
    lcfg = LoopConfig(rate_hz=RATE_HZ, duration_s=duration_s, torque_limit_nm=lc.torque_limit_nm,
                      encoder_stale_periods=stale_periods)
    dcfg = SimDriveConfig(seed=seed, **(drive or {}))
    mcfg = CanMotorConfig(encoder_stale_s=stale_periods / RATE_HZ, torque_limit_nm=lc.torque_limit_nm,
                          **(motor or {}))
    corruptor = PayloadCorruptor(clock, corruptions) if corruptions else None
    motor = FaultyCanMotor(plant, clock, dcfg, mcfg, channel=f"bfly-faults-{uuid.uuid4().hex}",
                           tx_filter=corruptor)
    if windows:
        CanFaultSchedule(motor, windows).attach(clock)
    if camera == "ideal":
        from sim_hal.ball_sensors import PlantBallSensor
        inner = PlantBallSensor(plant, clock, fps_hz, camera_latency_s, 0.0, (), seed)
    else:
        from sim_hal.camera import SceneConfig, SimCameraConfig, SimCameraSensor
        from vision.geometry import default_sim_calibration
        ccfg = SimCameraConfig(fps_hz=fps_hz, latency_s=camera_latency_s, seed=seed,
                               exposure_s=min(0.004, 2 * camera_latency_s, 1.0 / fps_hz),
                               scene=SceneConfig(**(scene or {})), **(camera_cfg or {}))
        inner = SimCameraSensor(ccfg, default_sim_calibration(), clock,
                                lambda t: tuple(plant.state_at(t)[:2]), vartheta_at=ctl.vartheta_at)
        if hide_ball_at_s is not None:
            hide_ball_at(inner, clock, hide_ball_at_s)
    ball = FaultyBallSensor(inner, clock, **(ball_faults or {}))
    if unplug_at_s is not None:
        done = []

        def unplug(t_from, t_to):
            if t_to >= unplug_at_s and not done:
                done.append(t_to)
                motor.unplug()
        clock.add_listener(unplug)
    objs = {"clock": clock, "plant": plant, "ctl": ctl, "motor": motor, "ball": ball}
    extra = {}
    for make in listeners:
        lst = make(objs)
        clock.add_listener(lst)
        extra[getattr(lst, "name", repr(lst))] = lst
    loop_ctl = controller_wrapper(ctl) if controller_wrapper else ctl
    tel = open_loop_telemetry(tel_path, loop_ctl, lcfg, metadata={"backend": "sim+faults"},
                              flush_every_rows=flush_every_rows)
    with motor:
        ball.open()
        try:
            res = ControlLoop(motor, ball, clock, loop_ctl, lcfg, tel).run()
        finally:
            ball.close()
        # lock-step: the drive acts on frames as the clock advances; let the world run on
        # 100 ms so it processes the goodbye (zero torque, IDLE) the loop sent at the end
        # (and a drive-side command watchdog of <= 0.1 s would have fired)
        clock.advance(0.1)
        dstats = motor.drive.stats
        drive_state = (int(motor.drive.axis_state), motor.drive.applied_torque_nm)
        st = motor.stats
    extra["drive_after"] = drive_state
    extra["corruptor"] = corruptor
    data = read_telemetry(tel_path) if read_back else None
    meta = read_telemetry_metadata(tel_path) if read_back else _trailer_only(tel_path)
    return StackRun(res, data, meta, st, dstats, ball, ctl, plant, motor, clock, extra)


def _trailer_only(path) -> dict:
    """{"header": {}, "trailer": ...} from the file's tail only (a long run's telemetry is
    ~400 bytes per tick; reading it whole for the trailer would cost GBs of memory)."""
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        fh.seek(max(0, fh.tell() - 65536))
        tail = fh.read().decode("ascii", "replace").splitlines()
    trailer = None
    for line in tail:
        if line.startswith("# ") and '"trailer"' in line:
            trailer = json.loads(line[2:])["trailer"]
    return {"header": {}, "trailer": trailer}


def assert_safe_end(run: StackRun) -> None:
    """The run ended at zero torque with the drive idle; telemetry complete."""
    tel, res = run.tel, run.result
    assert tel["state"][-1] == STOPPED and tel["torque_cmd_nm"][-1] == 0.0
    assert len(tel["tick"]) == res.n_ticks == run.meta["trailer"]["rows_written"]
    assert run.meta["trailer"]["exit_code"] == int(res.exit_code)
    state, applied = run.extra["drive_after"]
    assert state == 1 and applied == 0.0                        # AxisState.IDLE, no torque
    assert np.all(np.isfinite(tel["torque_cmd_nm"]))
    assert np.all(np.abs(tel["torque_cmd_nm"]) <= 0.1)


def final_abs_h(run: StackRun) -> float:
    h = run.tel["h"][run.tel["state"] == ACTIVE]
    return float(abs(h[-1])) if h.size else math.nan


# --------------------------------------------------------------------------- measurements
def measure_silent_bus(tmp_path, t_silence: float = 2.0) -> dict:
    """The drive stops sending and listening at t_silence."""
    run = run_stack(tmp_path / "silent.csv", drive={"can_silence_at_s": t_silence}, duration_s=4.0)
    last = float(np.nanmax(run.tel["enc_t_s"]))
    return {"run": run, "detect_after_fault_s": run.t_stop - t_silence,
            "detect_after_last_frame_s": run.t_stop - last}


def measure_drive_error(tmp_path, t_err: float = 2.001) -> dict:
    """The drive latches DRV_FAULT at t_err, just after a heartbeat (heartbeats at 20 Hz
    on multiples of 50 ms): the worst case, it is reported by the next one."""
    run = run_stack(tmp_path / "drverr.csv", drive={"error_at_s": t_err}, duration_s=4.0)
    return {"run": run, "detect_after_fault_s": run.t_stop - t_err}


def measure_loss_burst(tmp_path, burst_s: float, t0: float = 2.0) -> dict:
    """All frames (both directions) lost during [t0, t0 + burst_s) (one-tick resolution:
    the frames of the clock advances ending in the window; N ms = N encoder frames)."""
    run = run_stack(tmp_path / f"burst{burst_s * 1e3:g}.csv", duration_s=t0 + 1.0,
                    windows=[BusWindow(t0, t0 + burst_s, can_drop=1.0)])
    out = {"run": run, "burst_s": burst_s}
    if run.result.exit_code != ExitCode.OK:
        out["detect_after_last_frame_s"] = run.t_stop - float(np.nanmax(run.tel["enc_t_s"]))
        out["detect_after_fault_s"] = run.t_stop - t0
    return out


def measure_unplug(tmp_path, t_unplug: float = 2.0) -> dict:
    run = run_stack(tmp_path / "unplug.csv", unplug_at_s=t_unplug, duration_s=4.0)
    return {"run": run, "detect_after_fault_s": run.t_stop - t_unplug}


def measure_ball_gone(tmp_path, t_gone: float = 2.0, camera: str = "ideal") -> dict:
    kw = ({"hide_ball_at_s": t_gone} if camera == "render"
          else {"ball_faults": {"gone_at_s": t_gone}})
    run = run_stack(tmp_path / f"gone_{camera}.csv", camera=camera, duration_s=4.0, **kw)
    last = float(np.nanmax(run.tel["ball_t_s"]))
    return {"run": run, "detect_after_last_exposure_s": run.t_stop - last,
            "detect_after_fault_s": run.t_stop - t_gone}


def measure_law_fault(tmp_path, mode: str, at_call: int = 500) -> dict:
    run = run_stack(tmp_path / f"law_{mode}.csv", law_fault=(at_call, mode), duration_s=4.0)
    act = np.nonzero(run.tel["state"] == ACTIVE)[0]
    return {"run": run, "active_ticks": int(act.size),
            "detect_ticks": int(run.tel["tick"][-1] - run.tel["tick"][act[-1]])}


# --------------------------------------------------------------------------- CAN
def test_silent_bus_zero_torque_within_three_periods(tmp_path, record_property):
    m = measure_silent_bus(tmp_path)
    run = m["run"]
    assert run.result.exit_code == ExitCode.DRIVE_FAULT
    assert "encoder stale" in run.result.stop_reason
    record_property("detect_after_fault_s", m["detect_after_fault_s"])
    assert 0 < m["detect_after_fault_s"] <= 3 * PERIOD_S + 1e-9
    assert m["detect_after_last_frame_s"] <= 3 * PERIOD_S + 1e-9
    # the drive never heard the goodbye (it is silent): the loop still wrote 0 and idled
    tel = run.tel
    assert tel["state"][-1] == STOPPED and tel["torque_cmd_nm"][-1] == 0.0
    assert len(tel["tick"]) == run.result.n_ticks


def test_drive_error_in_heartbeat_stops_within_one_heartbeat(tmp_path, record_property):
    m = measure_drive_error(tmp_path)
    run = m["run"]
    assert run.result.exit_code == ExitCode.DRIVE_FAULT
    assert "DRV_FAULT" in run.result.stop_reason
    hb_period = 1.0 / SimDriveConfig().heartbeat_rate_hz
    record_property("detect_after_fault_s", m["detect_after_fault_s"])
    assert 0 <= m["detect_after_fault_s"] <= hb_period + PERIOD_S + 1e-9
    tel = run.tel
    assert tel["state"][-1] == STOPPED and tel["torque_cmd_nm"][-1] == 0.0
    state, applied = run.extra["drive_after"]
    assert state == 1 and applied == 0.0


@pytest.mark.parametrize("burst_ms,survives", [(2, True), (4, True), (6, False), (20, False)])
def test_loss_bursts_up_to_4ms_ridden_through_6ms_stops(tmp_path, burst_ms, survives, record_property):
    m = measure_loss_burst(tmp_path, burst_ms / 1e3)
    run = m["run"]
    if survives:
        assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
        assert run.drive_stats["dropped_tx"] >= burst_ms - 1
    else:
        assert run.result.exit_code == ExitCode.DRIVE_FAULT
        assert "encoder stale" in run.result.stop_reason
        record_property("detect_after_fault_s", m["detect_after_fault_s"])
        # stale = no encoder frame for 3 periods (6 ms): the stop comes 6 ms after the
        # burst began, at the tick that sees it
        assert m["detect_after_last_frame_s"] <= 3 * PERIOD_S + 1e-9
        assert m["detect_after_fault_s"] <= 3 * PERIOD_S + PERIOD_S + 1e-9
        assert run.tel["torque_cmd_nm"][-1] == 0.0
        assert run.extra["drive_after"] == (1, 0.0)


@pytest.mark.parametrize("kind", ["nan", "inf", "short", "other_node"])
def test_corrupted_encoder_frames_are_refused_and_counted(tmp_path, kind):
    """Both encoder frames of a tick corrupted (so the corrupted one is the newest the
    driver sees), 8 times: refused, counted, the robot runs on."""
    events = [Corruption(1.5 + 0.25 * i, "Get_Encoder_Estimates", kind, count=2) for i in range(8)]
    run = run_stack(tmp_path / f"corrupt_{kind}.csv", corruptions=events, duration_s=4.0)
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
    assert len(run.extra["corruptor"].log) == 16
    st = run.driver_stats
    if kind == "other_node":
        assert st["frames_other_node"] == 16
    else:
        assert st["decode_errors"] == 16
    tel = run.tel
    act = tel["state"] == ACTIVE
    assert np.all(np.isfinite(tel["enc_angle_rad"][act]))
    assert np.all(np.isfinite(tel["torque_cmd_nm"]))


def test_corrupted_heartbeat_state_stops_the_robot(tmp_path):
    """An axis state outside the protocol while armed = the drive left closed loop."""
    run = run_stack(tmp_path / "hb.csv", corruptions=[Corruption(2.0, "Heartbeat", "bad_state")],
                    duration_s=4.0)
    assert run.result.exit_code == ExitCode.DRIVE_FAULT
    assert "left CLOSED_LOOP_CONTROL" in run.result.stop_reason and "200" in run.result.stop_reason
    assert run.t_stop - 2.0 <= PERIOD_S + 1e-9
    assert run.tel["torque_cmd_nm"][-1] == 0.0


@pytest.mark.parametrize("kind", ["huge_last", "long_dlc"])
def test_finite_garbage_in_encoder_frames_fails_safe(tmp_path, kind):
    """Today: one tick's encoder frames with finite garbage - an absurd velocity (1e30
    rev/s), or a payload shifted by a byte - are accepted as a measurement; the robot
    stops within 3 ticks (tube / ball stall) at zero torque, never an unsafe command.
    Safe: the driver rejects it like a non-finite value (see the next test)."""
    run = run_stack(tmp_path / f"{kind}.csv", duration_s=3.0,
                    corruptions=[Corruption(2.0, "Get_Encoder_Estimates", kind, count=2)])
    tel = run.tel
    assert np.all(np.abs(tel["torque_cmd_nm"]) <= 0.1) and np.all(np.isfinite(tel["torque_cmd_nm"]))
    if run.result.exit_code != ExitCode.OK:           # today (after the fix: refused, OK)
        assert run.result.exit_code in (ExitCode.CONTROLLER_STOP, ExitCode.CONTROLLER_ERROR)
        assert tel["torque_cmd_nm"][-1] == 0.0 and run.t_stop - 2.0 <= 3 * PERIOD_S + 1e-9


def test_absurd_encoder_velocity_is_refused_like_a_non_finite_one(tmp_path):
    run = run_stack(tmp_path / "huge.csv", duration_s=3.0,
                    corruptions=[Corruption(2.0, "Get_Encoder_Estimates", "huge_last", count=2)])
    assert run.driver_stats["decode_errors"] == 2
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason


def test_adapter_unplugged_stops_and_says_so(tmp_path, record_property):
    m = measure_unplug(tmp_path)
    run = m["run"]
    assert run.result.exit_code == ExitCode.DRIVE_FAULT
    assert "CAN link failed" in run.result.stop_reason
    record_property("detect_after_fault_s", m["detect_after_fault_s"])
    assert 0 <= m["detect_after_fault_s"] <= PERIOD_S + 1e-9
    tel = run.tel
    assert tel["state"][-1] == STOPPED and tel["torque_cmd_nm"][-1] == 0.0
    assert len(tel["tick"]) == run.result.n_ticks == run.meta["trailer"]["rows_written"]


def test_adapter_unplugged_shutdown_failure_is_reported(tmp_path):
    run = measure_unplug(tmp_path)["run"]
    assert run.result.shutdown_errors, "the failed zero-torque write must be reported"


@pytest.mark.parametrize("fault", ["silent_bus", "unplug"])
def test_a_drive_cut_off_from_the_controller_idles_by_itself(tmp_path, fault):
    run = (measure_silent_bus if fault == "silent_bus" else measure_unplug)(tmp_path)["run"]
    state, applied = run.extra["drive_after"]      # 100 ms after the loop ended
    assert applied == 0.0 and state == 1


# --------------------------------------------------------------------------- camera
@pytest.mark.parametrize("camera", ["ideal", "render"])
def test_ball_gone_stops_within_the_bridged_gap(tmp_path, camera, record_property):
    m = measure_ball_gone(tmp_path, camera=camera)
    run = m["run"]
    assert run.result.exit_code in (ExitCode.CONTROLLER_STOP, ExitCode.WATCHDOG)
    assert "ball lost" in run.result.stop_reason
    gap = EstimatorConfig().max_ball_gap_s
    record_property("detect_after_last_exposure_s", m["detect_after_last_exposure_s"])
    assert gap - 1e-6 <= m["detect_after_last_exposure_s"] <= gap + 2 * PERIOD_S + 1e-9
    assert run.tel["torque_cmd_nm"][-1] == 0.0
    if camera == "render":       # frames kept coming; the tracker found no ball in them
        assert run.ball.inner.frames_without_ball >= 10


def test_camera_dropouts_and_latency_spikes_are_bridged(tmp_path):
    faults = {"dropouts_s": [(1.5, 1.7), (2.5, 2.75)],
              "spikes_s": [(2.0, 2.1, 0.08), (3.2, 3.25, 0.2)]}
    run = run_stack(tmp_path / "cam.csv", ball_faults=faults, duration_s=5.0)
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
    assert run.ball.dropped >= 20 and run.ball.delayed >= 8
    # the spiked samples arrived late: a sample's age at the loop reached the spike
    tel = run.tel
    age = tel["t_start_s"] - tel["ball_t_s"]
    assert np.nanmax(age) >= 0.2


def test_false_detections_are_gated_out(tmp_path):
    outliers = [(1.5 + 0.1 * i, 0.8 if i % 2 else -1.2) for i in range(20)]
    run = run_stack(tmp_path / "false.csv", ball_faults={"outliers_s": outliers}, duration_s=4.5)
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
    assert run.ball.outliers_sent == 20
    assert run.ctl.estimator.rejected == 20
    act = run.tel["state"] == ACTIVE
    assert np.max(np.abs(run.tel["xi1"][act])) < 0.3


def test_rendered_distractor_disc_does_not_capture_the_tracker(tmp_path):
    """A second bright disc (a reflection) flashing inside the rim, in rendered frames."""
    from sim_hal.camera import Distractor
    dis = tuple(Distractor(0.03 * math.cos(k), 0.03 * math.sin(k) - 0.02, level=250.0,
                           t_on_s=1.5 + 0.3 * k, t_off_s=1.65 + 0.3 * k) for k in range(5))
    run = run_stack(tmp_path / "distract.csv", camera="render", scene={"distractors": dis},
                    duration_s=3.5)
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
    act = run.tel["state"] == ACTIVE
    assert np.max(np.abs(run.tel["xi1"][act])) < 0.3


# --------------------------------------------------------------------------- timing
@pytest.mark.parametrize("where", ["before_tick", "inside_tick"])
def test_a_50ms_stall_is_counted_skipped_and_ridden_through(tmp_path, where):
    kw = ({"stalls_s": [(2.0, 0.05)]} if where == "before_tick"
          else {"ball_faults": {"in_tick_stalls_s": [(2.0, 0.05)]}})
    run = run_stack(tmp_path / f"stall_{where}.csv", duration_s=3.5, **kw)
    res, tel = run.result, run.tel
    assert res.exit_code == ExitCode.OK, res.stop_reason
    assert res.timing.overruns == 1
    # the tick ends 50 ms after its deadline: the next one runs at the first grid point
    # at or after that, 25 periods on - 24 deadlines skipped
    assert res.timing.skipped_deadlines == 24
    i = int(np.argmax(tel["skipped"]))
    assert tel["skipped"][i] == res.timing.skipped_deadlines
    # no catch-up burst: after the stall the ticks are on the grid again, one per period
    assert np.allclose(np.diff(tel["t_start_s"][i + 1:i + 50]), PERIOD_S)
    # the encoder sample the next tick used is fresh (the drive kept sending meanwhile)
    assert tel["t_start_s"][i] - tel["enc_t_s"][i] <= 3 * PERIOD_S
    assert np.all(np.isfinite(tel["torque_cmd_nm"]))


def test_wall_clock_steps_change_nothing(tmp_path):
    """The loop runs on its (monotonic / simulated) clock: a run with the wall clock
    stepped by -1 h and +2 h is identical, tick for tick, to one without."""
    from fault_injection import WallClock
    base = run_stack(tmp_path / "a.csv", duration_s=2.5, drive={"can_drop": 0.02})
    with WallClock() as wall:
        stepped = run_stack(tmp_path / "b.csv", duration_s=2.5, drive={"can_drop": 0.02},
                            listeners=[lambda o: _stepper(wall, o["clock"])])
    assert wall.steps == [-3600.0, 7200.0] and wall.calls > 0
    for col in ("tick", "state", "t_start_s", "enc_t_s", "enc_angle_rad", "ball_t_s",
                "torque_cmd_nm", "h", "tau"):
        np.testing.assert_array_equal(base.tel[col], stepped.tel[col])


def _stepper(wall, clock):
    pending = [(1.0, -3600.0), (1.8, 7200.0)]

    def listener(t_from, t_to):
        while pending and pending[0][0] <= t_to:
            wall.step(pending.pop(0)[1])
    return listener


# --------------------------------------------------------------------------- process
@pytest.mark.parametrize("mode,code,words", [("raise", ExitCode.CONTROLLER_ERROR, "InjectedFault"),
                                             ("nan", ExitCode.UNSAFE_OUTPUT, "non-finite torque")])
def test_fault_inside_the_law_stops_at_once(tmp_path, mode, code, words):
    m = measure_law_fault(tmp_path, mode)
    run = m["run"]
    assert run.result.exit_code == code and words in run.result.stop_reason
    assert m["active_ticks"] == 499 and m["detect_ticks"] == 1
    assert_safe_end(run)
    if mode == "raise":
        assert "Traceback" in run.result.error


# --------------------------------------------------------------------------- report
def measured_numbers(tmp_path) -> dict:
    """The numbers docs/faults.md quotes (run: PYTHONPATH=tests python tests/system/test_faults_hal.py)."""
    out = {}
    for key, m in (("silent_bus", measure_silent_bus(tmp_path)),
                   ("drive_error", measure_drive_error(tmp_path)),
                   ("unplug", measure_unplug(tmp_path)),
                   ("ball_gone_ideal", measure_ball_gone(tmp_path)),
                   ("ball_gone_render", measure_ball_gone(tmp_path, camera="render")),
                   ("law_raise", measure_law_fault(tmp_path, "raise")),
                   ("law_nan", measure_law_fault(tmp_path, "nan"))):
        run = m.pop("run")
        out[key] = dict(m, exit_code=int(run.result.exit_code), stop_reason=run.result.stop_reason)
    for b in (0.002, 0.004, 0.006, 0.010):
        m = measure_loss_burst(tmp_path, b)
        run = m.pop("run")
        out[f"loss_burst_{b * 1e3:g}ms"] = dict(m, exit_code=int(run.result.exit_code),
                                                stop_reason=run.result.stop_reason)
    return out


if __name__ == "__main__":  # pragma: no cover
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        print(json.dumps(measured_numbers(Path(d)), indent=1, default=str))


# -- the drive's own measurements (issue 26) ----------------------------------------------
def test_drive_measurements_follow_the_command(tmp_path):
    """The drive's torque target (asked every 0.1 s by RTR) is a command the loop sent a
    tick or two before; its estimate is what it applies; Iq = torque / Kt; bus and
    temperatures come from the simulated drive's model."""
    run = run_stack(tmp_path / "meas.csv", duration_s=3.0)
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
    tel = run.tel
    t, cmd, tgt = tel["drv_t_s"], tel["torque_cmd_nm"], tel["drv_torque_target_nm"]
    new = np.flatnonzero(np.isfinite(tgt) & np.concatenate(([True], tgt[1:] != tgt[:-1])))
    new = new[(new > 5) & (tel["state"][new] == ACTIVE) & (tel["state"][new - 5] == ACTIVE)]
    assert new.size >= 15                                    # 10 Hz over the active ~2.5 s
    hits = [np.min(np.abs(cmd[k - 4:k + 1] - tgt[k])) <= 1e-6 * max(1.0, abs(tgt[k])) for k in new]
    assert np.mean(hits) >= 0.95
    est = tel["drv_torque_nm"][new]
    assert np.allclose(est, tgt[new], atol=1e-6)
    kt = SimDriveConfig().model_params().kt_nm_per_a
    iq = tel["drv_iq_a"]
    new = np.flatnonzero(np.isfinite(iq) & np.concatenate(([True], iq[1:] != iq[:-1])))
    new = new[(new > 5) & (tel["state"][new] == ACTIVE)]
    hits = [np.min(np.abs(cmd[k - 4:k + 1] - kt * iq[k])) <= 1e-5 for k in new]
    assert new.size >= 15 and np.mean(hits) >= 0.95        # Iq = the applied torque / Kt
    assert 23.5 < np.nanmin(tel["drv_bus_voltage_v"]) <= np.nanmax(tel["drv_bus_voltage_v"]) < 24.01   # regen: > 24 V
    assert 25.0 <= np.nanmin(tel["drv_fet_temp_c"]) <= np.nanmax(tel["drv_fet_temp_c"]) < 30.0
    assert np.all(np.diff(t[np.isfinite(t)]) >= 0) and run.driver_stats["measurements"] >= 100


@pytest.mark.parametrize("drive, words", [({"overheat_at_s": 2.0}, "over temperature: FET temperature"),
                                          ({"bus_voltage_v": 9.0}, "under voltage: bus 9.00 V < 10 V")])
def test_drive_limits_stop_the_run_in_one_line_with_zero_torque(tmp_path, drive, words):
    run = run_stack(tmp_path / "lim.csv", drive=drive, duration_s=3.0)
    assert run.result.exit_code == ExitCode.DRIVE_FAULT
    reason = run.result.stop_reason
    assert words in reason and "\n" not in reason and "before the drive's own trip" in reason
    assert_safe_end(run)
    if "overheat_at_s" in drive:
        # each measurement is asked for every 0.1 s: the stop follows within that and a tick
        assert 2.0 <= run.t_stop <= 2.0 + 0.1 + 2 * PERIOD_S
        assert run.tel["drv_fet_temp_c"][-1] >= 90.0
    else:                                         # never armed into torque: stopped at once
        assert run.t_stop <= 0.1 + 2 * PERIOD_S and not np.any(run.tel["state"] == ACTIVE)
