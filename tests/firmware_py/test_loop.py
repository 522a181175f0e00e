"""The run-time loop on a simulated clock: grid, overruns, lifecycle, every exit path.

Real parts: `DirectDrive` turning a `RigidFramePlant` (or a frame-plus-ball plant) on a
`SimClock`; telemetry written to a real file and read back.
"""
from __future__ import annotations

import math
import os
import signal
import threading

import numpy as np
import pytest

from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.loop import (ControlLoop, ControlOutput, LoopConfig, open_loop_telemetry,
                              telemetry_columns)
from firmware_py.telemetry import TelemetryWriter, read_telemetry, read_telemetry_metadata
from gains.config_validation import ConfigError, from_dict
from hal.interfaces import DriveStatus, SimClock
from sim_hal.direct_drive import DirectBallSensor, DirectDrive
from sim_hal.plant_protocol import RigidFramePlant

J = 1.581e-3


@pytest.fixture(autouse=True)
def _no_leaks():
    threads = threading.active_count()
    handlers = (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM))
    yield
    assert threading.active_count() == threads, "a test leaked a thread"
    assert (signal.getsignal(signal.SIGINT), signal.getsignal(signal.SIGTERM)) == handlers, \
        "signal handlers not restored"


class BallFramePlant(RigidFramePlant):
    """The rigid frame plus a ball angle that is a known function of plant time.

    varphi(t) = 0.3 + 0.5 t; NaN (ball gone) from `lose_at_s` on.
    """

    def __init__(self, lose_at_s: float = math.inf, **kw) -> None:
        super().__init__(**kw)
        self.lose_at_s = lose_at_s

    @property
    def ball_angle_rad(self) -> float:
        return math.nan if self.t_s >= self.lose_at_s - 1e-12 else 0.3 + 0.5 * self.t_s


class ScriptedController:
    """Constant torque; optional readiness time, stall, failures at given ticks.

    Test controller (implements the Controller protocol); the stall emulates a slow
    computation by advancing the simulated clock it is given.
    """

    telemetry_fields = ("n_step", "angle_seen_rad")

    def __init__(self, torque_nm=0.02, ready_at_s=0.0, clock=None, stall_at_step=None,
                 stall_s=0.05, raise_at_step=None, stop_at_step=None, nan_at_step=None,
                 bad_field_at_step=None, bad_value_at_step=None, interrupt_at_step=None,
                 kill_at_step=None):
        self.torque_nm = torque_nm
        self.ready_at_s = ready_at_s
        self.clock = clock
        self.stall_at_step, self.stall_s = stall_at_step, stall_s
        self.raise_at_step = raise_at_step
        self.stop_at_step = stop_at_step
        self.nan_at_step = nan_at_step
        self.bad_field_at_step = bad_field_at_step
        self.bad_value_at_step = bad_value_at_step
        self.interrupt_at_step = interrupt_at_step
        self.kill_at_step = kill_at_step   # (step, signal number)
        self.n = 0
        self.ready_calls: list[float] = []
        self.step_times: list[float] = []

    def ready(self, t, enc, ball):
        self.ready_calls.append(t)
        if t + 1e-12 >= self.ready_at_s:
            return True, "near orbit"
        return False, f"waiting for t >= {self.ready_at_s}"

    def step(self, t, enc, ball):
        n = self.n
        self.n += 1
        self.step_times.append(t)
        if n == self.stall_at_step:
            self.clock.advance(self.stall_s)
        if n == self.raise_at_step:
            raise ZeroDivisionError("boom in the law")
        if n == self.interrupt_at_step:
            raise KeyboardInterrupt
        if self.kill_at_step is not None and n == self.kill_at_step[0]:
            os.kill(os.getpid(), self.kill_at_step[1])
        fields = {"n_step": float(n), "angle_seen_rad": enc.angle_rad}
        if n == self.bad_field_at_step:
            fields["undeclared"] = 1.0
        if n == self.bad_value_at_step:
            fields["n_step"] = "not a number"
        torque = math.nan if n == self.nan_at_step else self.torque_nm
        stop = "left the tube" if n == self.stop_at_step else None
        return ControlOutput(torque, fields, stop)


def make_rig(tmp_path, plant=None, ball_rate_hz=None, ball_delay_s=0.0, **cfg):
    clock = SimClock(t0=10.0)
    drive = DirectDrive(plant if plant is not None else RigidFramePlant(), clock)
    drive.open()
    ball = None
    if ball_rate_hz is not None:
        ball = DirectBallSensor(drive, rate_hz=ball_rate_hz, delay_s=ball_delay_s)
        ball.open()
    cfg.setdefault("duration_s", 0.2)
    return clock, drive, ball, LoopConfig(**cfg)


def run_loop(tmp_path, clock, drive, ball, controller, cfg, name="tel.csv"):
    path = tmp_path / name
    tel = open_loop_telemetry(path, controller, cfg)
    try:
        res = ControlLoop(drive, ball, clock, controller, cfg, tel).run()
    finally:
        if ball is not None:
            ball.close()
        drive.close()
    return res, read_telemetry(path), read_telemetry_metadata(path)


def assert_safe_end(drive, res, tel, meta):
    """Zero torque written last, drive disarmed, telemetry complete up to the last tick."""
    writes = list(drive.writes)
    assert writes, "nothing was written"
    assert writes[-1][1] == 0.0
    assert all(math.isfinite(u) for _, u in writes)
    names = [e for _, e in drive.events]
    assert names[-1] in ("disarm", "close")
    assert "disarm" in names[names.index("arm"):]
    assert not drive.is_armed
    assert drive.torque_nm == 0.0
    assert len(tel["tick"]) == res.n_ticks
    assert meta["trailer"]["n_ticks"] == res.n_ticks
    assert meta["trailer"]["rows_written"] == res.n_ticks
    assert meta["trailer"]["stop_reason"] == res.stop_reason
    assert meta["trailer"]["exit_code"] == int(res.exit_code)
    if res.n_ticks:
        assert tel["state"][-1] == LifecycleState.STOPPED or res.stop_reason.startswith("duration reached")


# fixed rate ---------------------------------------------------------------------------
def test_ticks_exactly_on_the_grid_and_plant_follows(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, rate_hz=500.0, duration_s=0.2)
    ctl = ScriptedController(torque_nm=0.02)
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ctl, cfg)
    assert res.exit_code == ExitCode.OK and res.stop_reason == "duration reached"
    assert res.n_ticks == 100 and res.active_ticks == 100
    k = tel["tick"]
    np.testing.assert_array_equal(k, np.arange(100))
    np.testing.assert_allclose(tel["t_deadline_s"], 10.0 + k / 500.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(tel["t_start_s"], tel["t_deadline_s"])
    assert res.timing.overruns == 0 and res.timing.skipped_deadlines == 0
    assert res.timing.lateness_max_s == 0.0
    # the controller saw the plant: angle at tick k = 0.5 (u/J) (k T)^2 (torque held from tick 0)
    t = k / 500.0
    np.testing.assert_allclose(tel["angle_seen_rad"], 0.5 * 0.02 / J * t ** 2, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(tel["torque_cmd_nm"], 0.02)
    # writes on the grid, then the final zero
    w = np.array(drive.writes)
    np.testing.assert_allclose(w[:-1, 0], 10.0 + np.arange(100) / 500.0, atol=1e-12)
    assert_safe_end(drive, res, tel, meta)


def test_overrun_is_counted_and_skipped_without_burst(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, rate_hz=500.0, duration_s=0.2)
    ctl = ScriptedController(clock=clock, stall_at_step=10, stall_s=0.05)
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ctl, cfg)
    assert res.exit_code == ExitCode.OK
    assert res.timing.overruns == 1
    # tick 10 started at 0.020 and ended at 0.070: deadlines 11..34 are skipped
    assert res.timing.skipped_deadlines == 24
    k = tel["tick"]
    np.testing.assert_array_equal(k, np.r_[np.arange(11), np.arange(35, 100)])
    assert res.n_ticks == 100 - 24
    np.testing.assert_allclose(tel["t_deadline_s"], 10.0 + k / 500.0, atol=1e-12)
    assert tel["skipped"][11] == 24 and tel["skipped"].sum() == 24
    # no burst: every deadline is at or after the end of the previous tick
    ends = tel["t_start_s"] + tel["compute_s"]
    assert np.all(tel["t_deadline_s"][1:] >= ends[:-1] - 1e-12)
    assert np.all(np.diff(tel["t_start_s"]) >= 1 / 500.0 - 1e-12)
    assert tel["compute_s"][10] == pytest.approx(0.05)
    assert res.timing.compute_max_s == pytest.approx(0.05)
    assert_safe_end(drive, res, tel, meta)


# lifecycle and arming -----------------------------------------------------------------
def test_arming_waits_for_ball_and_ready(tmp_path):
    plant = BallFramePlant()
    clock, drive, ball, cfg = make_rig(tmp_path, plant=plant, ball_rate_hz=60.0,
                                       ball_delay_s=0.02, duration_s=0.3)
    ctl = ScriptedController(torque_nm=0.01, ready_at_s=10.1)
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ctl, cfg)
    assert res.exit_code == ExitCode.OK
    states = [(tr.from_state, tr.to_state) for tr in res.transitions]
    assert states == [(LifecycleState.CONFIGURED, LifecycleState.ARMED),
                      (LifecycleState.ARMED, LifecycleState.ACTIVE),
                      (LifecycleState.ACTIVE, LifecycleState.STOPPED)]
    t_active = res.transitions[1].t_s
    assert t_active == pytest.approx(10.1, abs=1e-9)
    # ready() is only asked once a ball sample is visible (first exposure 10.0 + 0.02 delay)
    assert min(ctl.ready_calls) >= 10.02 - 1e-12
    assert min(ctl.ready_calls) < 10.02 + 2 / 500.0
    armed = tel["state"] == LifecycleState.ARMED
    assert armed.sum() == round(0.1 * 500)
    assert np.all(tel["torque_cmd_nm"][armed] == 0.0)
    assert np.all(tel["t_start_s"][armed] < 10.1 - 1e-9)
    # every write before activation was zero torque; torque only when ACTIVE
    w = np.array(drive.writes)
    assert np.all(w[w[:, 0] < t_active - 1e-12, 1] == 0.0)
    assert np.all(w[(w[:, 0] >= t_active - 1e-12), 1][:-1] == 0.01)
    # the ball samples passed on are on the 60 Hz grid, delayed
    bt = tel["ball_t_s"][~np.isnan(tel["ball_t_s"])]
    np.testing.assert_allclose((bt - 10.0) * 60.0, np.round((bt - 10.0) * 60.0), atol=1e-6)
    assert np.all(tel["t_start_s"][~np.isnan(tel["ball_t_s"])] - bt >= 0.02 - 1e-9)
    assert_safe_end(drive, res, tel, meta)


def test_arm_timeout_stops_with_reason(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, duration_s=1.0, arm_timeout_s=0.1)
    ctl = ScriptedController(ready_at_s=math.inf)
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ctl, cfg)
    assert res.exit_code == ExitCode.ARM_TIMEOUT
    assert "arm timeout" in res.stop_reason and "waiting for t" in res.stop_reason
    assert res.active_ticks == 0 and ctl.n == 0
    assert res.t_stop_s == pytest.approx(10.1 + 1 / 500.0, abs=1e-9)
    assert all(u == 0.0 for _, u in drive.writes)
    assert_safe_end(drive, res, tel, meta)


def test_stale_encoder_in_armed_keeps_waiting_not_ready(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, duration_s=0.5, arm_timeout_s=0.2)
    drive.read()
    drive.hold_encoder(True)     # the bus went silent before the run
    ctl = ScriptedController()
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ctl, cfg)
    assert res.exit_code == ExitCode.ARM_TIMEOUT
    assert "encoder stale" in res.stop_reason
    assert ctl.ready_calls == []
    assert_safe_end(drive, res, tel, meta)


def test_drive_that_cannot_arm_stops_before_any_tick(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path)
    drive.inject_fault("overcurrent at power-up")
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ScriptedController(), cfg)
    assert res.exit_code == ExitCode.DRIVE_FAULT
    assert "overcurrent" in res.stop_reason and res.n_ticks == 0
    assert [tr.to_state for tr in res.transitions] == [LifecycleState.STOPPED]
    assert not drive.is_armed and list(drive.writes)[-1][1] == 0.0
    assert len(tel["tick"]) == 0 and meta["trailer"]["exit_code"] == ExitCode.DRIVE_FAULT


# exit paths ---------------------------------------------------------------------------
def _fault_at(clock, drive, t_fault):
    def listener(t_from, t_to):
        if t_from < t_fault <= t_to:
            drive.inject_fault("motor overtemperature", error_code=0x40)
    clock.add_listener(listener)


def _hold_at(clock, drive, t_hold):
    def listener(t_from, t_to):
        if t_from < t_hold <= t_to:
            drive.hold_encoder(True)
    clock.add_listener(listener)


EXIT_CASES = {
    "controller exception": (dict(raise_at_step=20), {}, ExitCode.CONTROLLER_ERROR, "boom in the law"),
    "controller stop": (dict(stop_at_step=30), {}, ExitCode.CONTROLLER_STOP, "left the tube"),
    "non-finite torque": (dict(nan_at_step=15), {}, ExitCode.UNSAFE_OUTPUT, "non-finite torque"),
    "undeclared field": (dict(bad_field_at_step=5), {}, ExitCode.CONTROLLER_ERROR, "undeclared"),
    "non-numeric field": (dict(bad_value_at_step=7), {}, ExitCode.CONTROLLER_ERROR, "could not convert"),
    "keyboard interrupt": (dict(interrupt_at_step=12), {}, ExitCode.INTERRUPTED, "KeyboardInterrupt"),
    "SIGINT": (dict(kill_at_step=(10, signal.SIGINT)), {}, ExitCode.INTERRUPTED, "SIGINT"),
    "SIGTERM": (dict(kill_at_step=(10, signal.SIGTERM)), {}, ExitCode.TERMINATED, "SIGTERM"),
    "drive fault": ({}, dict(fault_at=10.05), ExitCode.DRIVE_FAULT, "overtemperature"),
    "encoder stale": ({}, dict(hold_at=10.05), ExitCode.WATCHDOG, "encoder stale"),
    "ball lost": ({}, dict(lose_ball_at=10.1), ExitCode.WATCHDOG, "ball lost"),
}


@pytest.mark.parametrize("case", list(EXIT_CASES))
def test_every_exit_path_ends_at_zero_torque_disarmed(tmp_path, case):
    ctl_kw, world, code, words = EXIT_CASES[case]
    plant = BallFramePlant(lose_at_s=world.get("lose_ball_at", math.inf) - 10.0)
    clock, drive, ball, cfg = make_rig(tmp_path, plant=plant, ball_rate_hz=60.0,
                                       duration_s=1.0, ball_timeout_s=0.1)
    if "fault_at" in world:
        _fault_at(clock, drive, world["fault_at"])
    if "hold_at" in world:
        _hold_at(clock, drive, world["hold_at"])
    ctl = ScriptedController(torque_nm=0.03, **ctl_kw)
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ctl, cfg)
    assert res.exit_code == code, res.stop_reason
    assert words in res.stop_reason
    assert res.n_ticks < 500                    # it stopped early
    assert_safe_end(drive, res, tel, meta)
    assert tel["torque_cmd_nm"][-1] == 0.0
    if code in (ExitCode.CONTROLLER_ERROR, ExitCode.INTERNAL_ERROR):
        assert res.error and "Traceback" in res.error
    if case in ("SIGINT", "SIGTERM"):
        # stopped at the very next tick, which only recorded
        armed = int(np.sum(tel["state"] == LifecycleState.ARMED))
        assert res.n_ticks == armed + ctl.n + 1 and tel["tick"][-1] == res.n_ticks - 1
    if case == "encoder stale":
        # stopped once the sample was older than 3 periods
        assert res.t_stop_s - 10.05 <= 4 / 500.0 + 1e-9
    if case == "ball lost":
        last_exposure = math.floor(0.1 * 60 - 1e-9) / 60.0 + 10.0
        assert res.t_stop_s - last_exposure == pytest.approx(0.1, abs=2 / 500.0)
    if case == "drive fault":
        assert res.t_stop_s == pytest.approx(10.05, abs=2 / 500.0)


def test_nonfinite_torque_is_never_written_and_clip_is_recorded(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, torque_limit_nm=0.05)
    ctl = ScriptedController(torque_nm=-0.3, nan_at_step=40)
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ctl, cfg)
    assert res.exit_code == ExitCode.UNSAFE_OUTPUT
    w = np.array(drive.writes)
    assert np.all(np.isfinite(w[:, 1]))
    assert np.all(np.abs(w[:, 1]) <= 0.05)
    assert res.clipped_ticks == 40
    assert np.all(tel["clipped"][:40] == 1) and tel["clipped"][40] == 0
    np.testing.assert_allclose(tel["torque_request_nm"][:40], -0.3)
    np.testing.assert_allclose(tel["torque_cmd_nm"][:40], -0.05)
    assert math.isnan(tel["torque_request_nm"][40]) and tel["torque_cmd_nm"][40] == 0.0
    assert_safe_end(drive, res, tel, meta)


def test_runs_in_a_worker_thread_without_touching_signals(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, duration_s=0.05)
    before = signal.getsignal(signal.SIGINT)
    seen, out = [], {}

    class Peek(ScriptedController):
        def step(self, t, enc, b):
            seen.append(signal.getsignal(signal.SIGINT))
            return super().step(t, enc, b)

    def work():
        out["res"] = ControlLoop(drive, None, clock, Peek(), cfg).run()

    th = threading.Thread(target=work)
    th.start()
    th.join(10)
    drive.close()
    assert out["res"].exit_code == ExitCode.OK and out["res"].n_ticks == 25
    assert seen and all(h is before for h in seen)


def test_signal_handlers_installed_during_run_and_restored(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, duration_s=0.01)
    seen = []

    class Peek(ScriptedController):
        def step(self, t, enc, b):
            seen.append(signal.getsignal(signal.SIGTERM))
            return super().step(t, enc, b)

    before = signal.getsignal(signal.SIGTERM)
    ControlLoop(drive, None, clock, Peek(), cfg).run()
    drive.close()
    assert seen and all(h is not before for h in seen)
    assert signal.getsignal(signal.SIGTERM) is before


def test_loop_runs_once(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, duration_s=0.01)
    loop = ControlLoop(drive, None, clock, ScriptedController(), cfg)
    assert loop.run().exit_code == ExitCode.OK
    with pytest.raises(RuntimeError):
        loop.run()
    drive.close()


def test_drive_reporting_error_in_sample_is_a_fault(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, duration_s=0.5)

    class ErrorAfter(ScriptedController):
        def step(self, t, enc, b):
            assert enc.status == DriveStatus.ARMED
            if self.n == 10:
                drive._status = DriveStatus.ERROR   # drive goes to error without check() noticing
            return super().step(t, enc, b)

    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ErrorAfter(), cfg)
    assert res.exit_code == ExitCode.DRIVE_FAULT and "ERROR" in res.stop_reason
    assert res.n_ticks == 12
    assert_safe_end(drive, res, tel, meta)


# configuration ------------------------------------------------------------------------
def test_config_refuses_torque_limit_above_hardware_max():
    with pytest.raises(ConfigError, match="hardware"):
        LoopConfig(torque_limit_nm=0.6, hardware_torque_max_nm=0.5)
    with pytest.raises(ConfigError, match="hardware"):
        from_dict(LoopConfig, {"torque_limit_nm": 1.0})
    assert LoopConfig(torque_limit_nm=0.5).torque_limit_nm == 0.5


@pytest.mark.parametrize("bad", [
    {"rate_hz": 0}, {"rate_hz": math.inf}, {"rate_hz": math.nan}, {"duration_s": -1.0},
    {"torque_limit_nm": -0.1}, {"torque_limit_nm": math.nan}, {"encoder_stale_periods": 0},
    {"ball_timeout_s": 0}, {"arm_timeout_s": -5}, {"overrun_policy": "catch_up"},
    {"hardware_torque_max_nm": math.inf}, {"rate_hz_typo": 500.0}, {"rate_hz": "fast"},
])
def test_config_rejects_bad_values(bad):
    with pytest.raises(ConfigError):
        from_dict(LoopConfig, bad)


def test_config_from_dict_ok():
    cfg = from_dict(LoopConfig, {"rate_hz": 1000, "duration_s": 2, "overrun_policy": "skip"})
    assert cfg.rate_hz == 1000.0 and cfg.period_s == 1e-3 and cfg.duration_s == 2.0


def test_telemetry_columns_must_match(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path)
    ctl = ScriptedController()
    cols = telemetry_columns(ctl)
    assert cols[-2:] == ("n_step", "angle_seen_rad") and cols[0] == "tick"
    with TelemetryWriter(tmp_path / "x.csv", ["tick", "state"]) as wrong:
        with pytest.raises(ValueError, match="columns"):
            ControlLoop(drive, None, clock, ctl, cfg, wrong)

    class Clash(ScriptedController):
        telemetry_fields = ("tick",)

    with pytest.raises(ValueError, match="clash"):
        ControlLoop(drive, None, clock, Clash(), cfg)
    with pytest.raises(TypeError):
        ControlLoop(drive, None, clock, object(), cfg)
    drive.close()


def test_duration_reached_while_never_ready_is_not_ok(tmp_path):
    clock, drive, ball, cfg = make_rig(tmp_path, duration_s=0.05, arm_timeout_s=5.0)
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ScriptedController(ready_at_s=math.inf), cfg)
    assert res.exit_code == ExitCode.ARM_TIMEOUT
    assert "before ready" in res.stop_reason and "waiting for t" in res.stop_reason
    assert res.n_ticks == 25 and res.active_ticks == 0
    assert_safe_end(drive, res, tel, meta)


@pytest.mark.parametrize("freeze", [True, False])
def test_objects_alive_at_the_first_tick_are_frozen_for_the_run_only(tmp_path, freeze):
    import gc

    class Probe(ScriptedController):
        def step(self, t, enc, ball):
            self.frozen = gc.get_freeze_count()
            return super().step(t, enc, ball)

    assert gc.get_freeze_count() == 0
    clock, drive, ball, cfg = make_rig(tmp_path, rate_hz=500.0, duration_s=0.02,
                                       gc_freeze=freeze)
    ctl = Probe()
    res, tel, meta = run_loop(tmp_path, clock, drive, ball, ctl, cfg)
    assert res.exit_code == ExitCode.OK
    # frozen: the full collections of the run skip everything imported and built before it
    assert (ctl.frozen > 10_000) is freeze
    assert gc.get_freeze_count() == 0                  # and released at the end
