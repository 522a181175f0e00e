"""The state estimator's handling of sample times (firmware_py.estimate)."""
import math

from firmware_py.estimate import EstimatorConfig, StateEstimator
from gains.models.butterfly import Butterfly, ButterflyParams
from gains.models.butterfly_fast import FastButterfly
from hal.interfaces import BallSample, DriveStatus, EncoderSample


def _estimator():
    return StateEstimator(FastButterfly(Butterfly(ButterflyParams())), EstimatorConfig())


def _enc(t):
    return EncoderSample(t, 0.0, 0.0, DriveStatus.ARMED, 0)


def _ball(t, varphi=0.0):
    return BallSample(t, math.nan, math.nan, 1.0, varphi)


def test_a_sample_exposed_after_the_tick_time_is_used_at_the_next_tick():
    """The loop stamps a tick, then reads the camera: an exposure in between is newer than
    the tick. It must wait for the next tick, not be dropped (once dropped silently: with the
    exposures just after the tick deadlines, every sample was lost and the robot stopped)."""
    est = _estimator()
    est.update(0.0, _enc(0.0), _ball(0.0), 0.0)
    n0 = est.ball_used
    late = _ball(0.0101)                     # exposed 0.1 ms after the tick at 0.010 s
    est.update(0.010, _enc(0.010), late, 0.0)
    assert est.ball_used == n0 and est.rejected == 0
    est.update(0.015, _enc(0.015), late, 0.0)    # the same sample, read again next tick
    assert est.ball_used == n0 + 1 and est.rejected == 0
    est.update(0.020, _enc(0.020), late, 0.0)    # and used once only
    assert est.ball_used == n0 + 1


def test_a_sample_stamped_far_in_the_future_is_refused_and_counted():
    est = _estimator()
    est.update(0.0, _enc(0.0), _ball(0.0), 0.0)
    n0 = est.ball_used
    est.update(0.010, _enc(0.010), _ball(5.0), 0.0)
    assert est.rejected == 1 and est.ball_used == n0
    est.update(0.015, _enc(0.015), _ball(5.0), 0.0)
    assert est.rejected == 1                 # counted once


def test_ball_lost_when_only_future_samples_arrive_for_longer_than_the_gap():
    est = _estimator()
    est.update(0.0, _enc(0.0), _ball(0.0), 0.0)
    t = 0.0
    while t < 0.5:
        t += 0.005
        est.update(t, _enc(t), _ball(t + 10.0), 0.0)
    assert est.ball_lost
