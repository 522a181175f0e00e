"""DirectDrive / DirectBallSensor: the bus-less simulated backend the loop tests run on."""
from __future__ import annotations

import math
import time

import numpy as np
import pytest

from gains.models.centre_path import CentrePath
from hal.interfaces import DriveFault, DriveStatus, HalError, MonotonicClock, SimClock
from sim_hal.direct_drive import DirectBallSensor, DirectDrive
from sim_hal.plant_protocol import RigidFramePlant

J = 1.581e-3


class CountingPlant(RigidFramePlant):
    """Records every integration step (dt, torque) - to check substeps and the hold."""

    def __init__(self, **kw):
        super().__init__(**kw)
        self.steps: list[tuple[float, float]] = []

    def step(self, torque_nm, dt_s):
        self.steps.append((dt_s, torque_nm))
        super().step(torque_nm, dt_s)

    @property
    def ball_angle_rad(self):
        return 1.0 + 2.0 * self.t_s     # a known ball motion


def test_zero_order_hold_and_substeps_on_simclock():
    clock = SimClock(t0=5.0)
    plant = CountingPlant()
    with DirectDrive(plant, clock) as d:
        d.arm()
        d.write(0.01)
        clock.advance(0.1)                      # the world moves without anybody reading
        assert plant.t_s == pytest.approx(0.1)
        assert plant.frame_angle_rad == pytest.approx(0.5 * 0.01 / J * 0.1 ** 2, rel=1e-12)
        assert max(dt for dt, _ in plant.steps) <= 1e-3 + 1e-15
        assert {u for _, u in plant.steps} == {0.01}
        s = d.read()
        assert s.t == 5.1 and s.status == DriveStatus.ARMED
        assert s.velocity_rad_s == pytest.approx(0.01 / J * 0.1)
        d.write(-0.01)
        clock.advance(0.1)
        assert plant.frame_velocity_rad_s == pytest.approx(0.0, abs=1e-12)
    # closed: the clock listener is gone, the plant no longer moves
    t_plant = plant.t_s
    clock.advance(1.0)
    assert plant.t_s == t_plant


def test_not_armed_means_zero_torque_and_disarm_zeroes():
    clock = SimClock()
    with DirectDrive(RigidFramePlant(), clock) as d:
        d.write(0.05)                            # not armed: the base class sends 0
        assert d.torque_nm == 0.0 and list(d.writes)[-1][1] == 0.0
        d.arm()
        d.write(0.05)
        assert d.torque_nm == 0.05
        d.disarm()
        assert d.torque_nm == 0.0 and not d.is_armed
        assert d.read().status == DriveStatus.IDLE
        with pytest.raises(ValueError):
            d.write(math.nan)
    with pytest.raises(HalError):
        d.read()


def test_quantization_to_counts():
    clock = SimClock()
    cpr = 4096
    with DirectDrive(RigidFramePlant(velocity_rad_s=1.234), clock, counts_per_rev=cpr) as d:
        for _ in range(50):
            clock.advance(0.0137)
            s = d.read()
            counts = s.angle_rad * cpr / (2 * math.pi)
            assert counts == pytest.approx(round(counts), abs=1e-6)
            assert abs(s.angle_rad - d.plant.frame_angle_rad) <= math.pi / cpr + 1e-12


def test_fault_injection_and_held_encoder():
    clock = SimClock()
    with DirectDrive(RigidFramePlant(velocity_rad_s=1.0), clock) as d:
        d.arm()
        d.check(clock.now())
        first = d.read()
        d.hold_encoder(True)
        clock.advance(0.01)
        assert d.read() is first                 # the same (now stale) sample
        d.hold_encoder(False)
        assert d.read().t == pytest.approx(0.01)
        d.write(0.02)
        d.inject_fault("encoder lost")
        with pytest.raises(DriveFault, match="encoder lost"):
            d.check(clock.now())
        assert d.torque_nm == 0.0
        assert d.read().status == DriveStatus.ERROR
        with pytest.raises(DriveFault):
            d.arm()


def test_realtime_clock_steps_by_elapsed_time():
    clock = MonotonicClock()
    with DirectDrive(RigidFramePlant(), clock) as d:
        d.arm()
        d.write(0.01)
        t_w = list(d.writes)[-1][0]
        time.sleep(0.05)
        s = d.read()
        dt = s.t - t_w
        assert 0.045 < dt < 1.0
        assert s.angle_rad == pytest.approx(0.5 * 0.01 / J * dt ** 2, rel=1e-9)


def test_ball_sensor_rate_delay_and_values():
    clock = SimClock(t0=2.0)
    plant = CountingPlant(velocity_rad_s=0.7)
    path = CentrePath.default()
    with DirectDrive(plant, clock) as d:
        with DirectBallSensor(d, rate_hz=60.0, delay_s=0.025, centre_path=path) as cam:
            seen = {}
            for _ in range(300):                 # 0.6 s at 500 Hz
                clock.advance(0.002)
                s = cam.latest()
                now = clock.now()
                if s is None:
                    assert now < 2.0 + 0.025 + 1e-9
                    continue
                # published delay_s after exposure, and the newest such
                assert now - s.t >= 0.025 - 1e-9
                assert now - s.t < 0.025 + 1 / 60.0 + 1e-9
                seen[s.t] = s
            ts = np.array(sorted(seen))
            np.testing.assert_allclose(np.diff(ts), 1 / 60.0, atol=1e-9)
            np.testing.assert_allclose((ts - 2.0) * 60, np.round((ts - 2.0) * 60), atol=1e-7)
            for t, s in seen.items():
                t_plant = t - 2.0
                assert s.varphi_rad == pytest.approx(1.0 + 2.0 * t_plant, abs=1e-12)
                vartheta = 0.7 * t_plant
                assert s.inertial_angle_rad == pytest.approx(
                    math.remainder(s.varphi_rad - vartheta, 2 * math.pi), abs=1e-9)
                assert math.hypot(s.x_m, s.y_m) == pytest.approx(float(path.r(s.varphi_rad)))
        # the camera is detached from the drive on close
        assert d._observers == []


def test_no_ball_no_sample():
    clock = SimClock()
    with DirectDrive(RigidFramePlant(), clock) as d, DirectBallSensor(d, rate_hz=100.0) as cam:
        clock.advance(0.2)
        assert cam.latest() is None
