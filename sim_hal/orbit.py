"""Starting a simulated robot on its orbit: the state matching a self-time.

`initial_state(table, tau0_s)` -> (theta0, nu0, x0): the robot exactly on the designed
orbit x*(theta0) at the phase whose self-time is tau0 (tau = t*(theta) + nu T). Every
simulated robot that starts "on the orbit at a self-time" uses it (the lock-step fleet,
the process fleet, `bfly run --backend sim` in a fleet). `held_on_orbit(...)`: that robot's
plant, held on the orbit until the controller's first torque (the lab's launch).
"""
from __future__ import annotations

import math

import numpy as np

from gains.config_validation import require_finite
from gains.table import IDX, GainTable

TWO_PI = 2.0 * math.pi


def initial_state(table: GainTable, tau0_s: float) -> tuple[float, int, list[float]]:
    """(theta0, nu0, x0) of a robot exactly on its orbit with self-time tau0_s.

    nu0 = floor(tau0 / T), s = tau0 - nu0 T in [0, T), theta0 = t*^{-1}(s) (the table's
    t_star inverted by interpolation), x0 = x*(theta0) = [vartheta*, theta0, dvartheta*,
    dvarphi*].
    """
    require_finite("tau0_s", tau0_s)
    T = table.period_s
    nu0 = math.floor(tau0_s / T)
    s = tau0_s - nu0 * T
    ts = np.append(table.column("t_star"), T)
    th = np.append(table.theta, TWO_PI)
    theta0 = float(np.interp(s, ts, th)) % TWO_PI
    row = table.lookup(theta0)
    x0 = [float(row[IDX["x_star_0"]]), theta0, float(row[IDX["x_star_2"]]),
          float(row[IDX["x_star_3"]])]
    return theta0, int(nu0), x0


def held_on_orbit(table: GainTable, params, plant_cfg, tau0_s: float):
    """(plant, theta0, nu0): a `ButterflyPlant` (params, plant_cfg: `PlantConfig`) exactly on
    the orbit at self-time tau0_s, its clock at the orbit's time of that phase, wrapped in a
    `HeldOnOrbit` that keeps it there until the first non-zero torque."""
    from sim_hal.plant import ButterflyPlant, HeldOnOrbit
    theta0, nu0, x0 = initial_state(table, tau0_s)
    s0 = tau0_s - nu0 * table.period_s                  # the orbit's time of that phase
    return HeldOnOrbit(ButterflyPlant(params, x0, plant_cfg, t0=s0), table), theta0, nu0
