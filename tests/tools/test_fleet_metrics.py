"""Fleet metrics on recorded series (tools.fleet_metrics)."""
import numpy as np

from tools.fleet_metrics import _first_stays_below


def test_synchronized_from_when_the_spread_stays_below_the_threshold_nan_ignored():
    """A spread record ends with NaN where fewer than two robots count (process robots
    stop at slightly different times): that is no spread, not a loss of sync (it once made
    every process fleet read 'synchronized after -')."""
    t = np.arange(0.0, 10.0, 0.5)
    spread = np.where(t < 4.0, 0.5, 0.001)
    spread[-2:] = np.nan
    assert _first_stays_below(t, spread, 0.0, np.inf, 0.02) == 4.0
    spread[10] = 0.03                       # above the threshold at t = 5 s: from 5.5 s on
    assert _first_stays_below(t, spread, 0.0, np.inf, 0.02) == 5.5
    assert _first_stays_below(t, np.full(t.size, 0.5), 0.0, np.inf, 0.02) is None


def test_time_to_schedule_of_a_robot_whose_record_ends_early():
    """Issue 24 bug 13: a process fleet printed `time to schedule {'0': 14.4, '1': None,
    '2': None}` for robots that reached it (final h 0.8 and -0.5 ms): the NaN after a
    robot's record ends counted as out of band."""
    from types import SimpleNamespace
    from tools.fleet_metrics import _clock_metrics
    t = np.arange(0.0, 30.0, 0.1)
    h = np.vstack([np.where(t < 14.4, 0.5, 0.001),              # to the end
                   np.where(t < 6.0, 0.3, 0.0008),               # record ends at 20 s
                   np.where(t < 8.0, -0.3, -0.0005)])            # record ends at 25 s
    h[1, t >= 20.0] = np.nan
    h[2, t >= 25.0] = np.nan
    series = {"t": t, "h": h, "tau": np.zeros_like(h), "counts": np.isfinite(h)}
    events = {"launches": {0: 0.0, 1: 0.0, 2: 0.0}, "sync_off_s": None}
    m = _clock_metrics(SimpleNamespace(sync_threshold_s=0.01), series, events)
    got = m["t_sync_to_schedule_s"]
    assert abs(got["0"] - 14.4) < 0.11 and abs(got["1"] - 6.0) < 0.11 and abs(got["2"] - 8.0) < 0.11, got
    assert m["final_h_s"] == {"0": 0.001, "1": 0.0008, "2": -0.0005}
