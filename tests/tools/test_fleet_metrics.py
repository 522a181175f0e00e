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
