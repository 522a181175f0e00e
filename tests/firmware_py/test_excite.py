"""The identification experiments' safety as the loop sees it (`firmware_py.excite`):
the torque limit, the speed brake and stop, a ball appearing during a frame-only run, and
the configuration's refusals."""
from __future__ import annotations

import pytest

from firmware_py.excite import ExcitationController, ExciteConfig
from hal.interfaces import BallSample, EncoderSample


class _Probe:
    def __init__(self):
        self.sample = None

    def latest(self):
        return self.sample


def _enc(t, w, q=0.0):
    return EncoderSample(t, q, w)


@pytest.mark.parametrize("exp", ["step", "hold", "chirp"])
def test_every_command_is_within_the_torque_limit(exp):
    cfg = ExciteConfig(experiment=exp, torque_limit_nm=0.01, amplitude_nm=0.05, duration_s=2.0,
                       speeds_rad_s=(1.0, 3.0), hold_s=0.5)
    ctl = ExcitationController(cfg)
    for k in range(2000):
        t = k * 1e-3
        out = ctl.step(t, _enc(t, 5.0 * ((k // 300) % 2 * 2 - 1)), None)
        assert abs(out.torque_nm) <= 0.01 and out.stop_reason is None


def test_the_speed_limit_brakes_then_stops():
    ctl = ExcitationController(ExciteConfig(experiment="chirp", speed_limit_rad_s=4.0))
    out = ctl.step(0.0, _enc(0.0, 5.0), None)             # above the limit: full brake
    assert out.torque_nm == pytest.approx(-0.03) and out.stop_reason is None
    out = ctl.step(0.001, _enc(0.001, -6.5), None)        # beyond 1.5 x: stop at zero torque
    assert out.torque_nm == 0.0 and "beyond 1.5 x the limit" in out.stop_reason


def test_a_ball_appearing_stops_a_frame_only_experiment():
    probe = _Probe()
    ctl = ExcitationController(ExciteConfig(experiment="step"), ball_probe=probe)
    assert ctl.step(0.0, _enc(0.0, 0.0), None).stop_reason is None
    probe.sample = BallSample(0.2, 0.01, 0.1)
    out = ctl.step(0.25, _enc(0.25, 1.0), None)
    assert out.torque_nm == 0.0 and "sees a ball" in out.stop_reason
    # a ball experiment has no probe: the ball is what it is about
    assert ExcitationController(ExciteConfig(experiment="rolling"), ball_probe=probe).ball_probe is None


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="experiment"):
        ExciteConfig(experiment="sweep")
    with pytest.raises(ValueError, match="ball_held"):
        ExciteConfig(experiment="step", ball_held=True)
    with pytest.raises(ValueError, match="hold speeds"):
        ExciteConfig(experiment="hold", speeds_rad_s=(12.0,), speed_limit_rad_s=10.0)
    with pytest.raises(ValueError):
        ExciteConfig(torque_limit_nm=-1.0)
