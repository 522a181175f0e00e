"""ControlLoop.step(t) and the lock-step executor (firmware_py.lockstep): several production
loops on one SimClock tick exactly as each would alone in `run()`, and a loop that stops
(watchdog, stop request) ends at zero torque while the others run on."""
from __future__ import annotations

import math

import pytest

from firmware_py.lifecycle import ExitCode, LifecycleState
from firmware_py.lockstep import LockstepExecutor
from firmware_py.loop import ControlLoop, ControlOutput, LoopConfig
from hal.interfaces import SimClock
from sim_hal.direct_drive import DirectDrive
from sim_hal.plant_protocol import RigidFramePlant


class PD:
    """Frame angle to a target with a PD law (deterministic, state-dependent torque)."""

    telemetry_fields = ("err",)

    def __init__(self, target: float, stop_at: float = math.inf) -> None:
        self.target, self.stop_at = target, stop_at

    def ready(self, t, enc, ball):
        return True, "pd"

    def step(self, t, enc, ball):
        e = self.target - enc.angle_rad
        return ControlOutput(0.5 * e - 0.05 * enc.velocity_rad_s, {"err": e},
                             "target reached" if t >= self.stop_at else None)


CFG = LoopConfig(rate_hz=200.0, duration_s=1.0, torque_limit_nm=0.05, gc_freeze=False)


def _alone(target: float, stop_at: float = math.inf):
    clock = SimClock()
    with DirectDrive(RigidFramePlant(), clock) as d:
        res = ControlLoop(d, None, clock, PD(target, stop_at), CFG).run(install_signal_handlers=False)
        return res, list(d.writes), d.plant.frame_angle_rad


def test_three_loops_on_one_clock_tick_as_each_alone():
    clock = SimClock()
    ex = LockstepExecutor(clock)
    drives = {}
    targets = {"a": 0.3, "b": -0.2, "c": 1.0}
    for key, target in targets.items():
        d = drives[key] = DirectDrive(RigidFramePlant(), clock)
        d.open()
        assert ex.add(key, ControlLoop(d, None, clock, PD(target, 0.5 if key == "c" else math.inf), CFG))
    k = 0
    while ex.loops:
        ex.tick(k / CFG.rate_hz)
        k += 1
        assert k < 1000
    for key, target in targets.items():
        res, writes, angle = _alone(target, 0.5 if key == "c" else math.inf)
        got = ex.results[key]
        assert (got.exit_code, got.n_ticks, got.active_ticks) == (res.exit_code, res.n_ticks, res.active_ticks)
        got_w = list(drives[key].writes)                   # every torque at the same time
        assert len(got_w) == len(writes) and got_w[-1][1] == writes[-1][1] == 0.0
        # (the final zero: run() writes it at its last tick, the executor when it ticks next)
        assert [x for w in got_w[:-1] for x in w] == pytest.approx(
            [x for w in writes[:-1] for x in w], rel=1e-9, abs=1e-12)
        if key != "c":      # c's plant coasts on (zero torque) while the others still run
            assert drives[key].plant.frame_angle_rad == pytest.approx(angle, abs=1e-6)
    assert ex.results["a"].exit_code == ExitCode.OK
    assert ex.results["c"].exit_code == ExitCode.CONTROLLER_STOP   # stopped alone, early
    assert ex.results["c"].n_ticks < ex.results["a"].n_ticks
    for d in drives.values():
        assert d.writes[-1][1] == 0.0 and d.events[-1][1] == "disarm"   # zero torque, disarmed
        d.close()


def test_stop_request_and_a_stale_encoder_stop_one_loop_only():
    clock = SimClock()
    ex = LockstepExecutor(clock)
    cfg = LoopConfig(rate_hz=100.0, torque_limit_nm=0.05, gc_freeze=False)   # no duration
    drives = [DirectDrive(RigidFramePlant(), clock) for _ in range(3)]
    for i, d in enumerate(drives):
        d.open()
        ex.add(i, ControlLoop(d, None, clock, PD(0.1), cfg))
    for k in range(300):
        t = k / 100.0
        if k == 50:
            ex.stop(0, "operator stop")
        if k == 100:
            drives[1].hold_encoder()              # its encoder freezes: watchdog
        ex.tick(t)
    assert ex.results[0].exit_code == ExitCode.TERMINATED
    assert ex.results[0].stop_reason == "operator stop"
    assert ex.results[1].exit_code == ExitCode.WATCHDOG and "stale" in ex.results[1].stop_reason
    assert set(ex.loops) == {2}
    assert ex.loops[2].lifecycle.state is LifecycleState.ACTIVE
    res = ex.close()
    assert res[2].exit_code == ExitCode.OK and res[2].n_ticks == 300
    for d in drives:
        assert d.writes[-1][1] == 0.0
        d.close()
