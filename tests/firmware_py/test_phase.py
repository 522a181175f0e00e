"""theta, nu, tau: the period counter never miscounts, tau never jumps."""
import math

import numpy as np

from firmware_py.phase import PeriodCounter, PhaseTracker, lateness

TWO_PI = 2 * math.pi


def test_counter_with_noisy_back_and_forth_at_the_wrap():
    rng = np.random.default_rng(3)
    # a slow forward motion over 5 periods with noise and dithering around every wrap point
    t = np.linspace(0, 1, 40001)
    varphi = 5 * TWO_PI * t + 0.02 * np.sin(2 * np.pi * 400 * t) + rng.normal(0, 0.01, t.size)
    c = PeriodCounter()
    nus, thetas = [], []
    for v in varphi:
        th, nu = c.update(v)
        nus.append(nu)
        thetas.append(th)
    nus, thetas = np.array(nus), np.array(thetas)
    # nu * 2 pi + theta reproduces the continuous varphi exactly: no miscount ever
    assert np.allclose(nus * TWO_PI + thetas, varphi, atol=1e-9)
    assert c.crossings > 10            # the wrap point really was crossed back and forth
    assert nus[-1] == 5


def test_first_sample_below_the_wrap_counts_as_previous_period():
    c = PeriodCounter()
    th, nu = c.update(-0.003)
    assert nu == -1 and abs(th - (TWO_PI - 0.003)) < 1e-12


def test_tau_continuous_across_wrap(default_table):
    tr = PhaseTracker(default_table)
    taus = []
    for v in np.linspace(TWO_PI - 0.05, TWO_PI + 0.05, 201):
        x = [0.0, v, 0.0, 1.0]
        taus.append(tr.update(x).tau)
    d = np.diff(taus)
    assert np.all(d > 0) and np.max(d) < 0.01      # no jump by a period
    assert abs(taus[100] - default_table.period_s) < 1e-6


def test_xi_and_lateness(default_table):
    t = default_table
    tr = PhaseTracker(t)
    theta = 1.0
    row = t.lookup(theta)
    from gains.table import IDX
    x = [row[IDX["x_star_0"]] + 0.01 + TWO_PI, theta + TWO_PI, row[IDX["x_star_2"]] - 0.02,
         row[IDX["x_star_3"]] + 0.03]
    ph = tr.update(x)
    assert np.allclose(ph.xi, (0.01, -0.02, 0.03), atol=1e-12)
    assert ph.nu == 1 and abs(ph.tau - (row[IDX["t_star"]] + t.period_s)) < 1e-12
    assert lateness(100.0, ph.tau) == 100.0 - ph.tau
