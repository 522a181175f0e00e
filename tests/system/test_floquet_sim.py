"""The design's Floquet multipliers against the decay of small perturbations in simulation.

A perturbation decays by ~1e-8 per period under the orbital law, far below the ~1e-6
floor that piecewise-linear table lookups leave in a simulation, so the one-period map is
measured in 8 pieces: for each eighth of the period, the simulated closed loop (plant with
zero-order hold at 500 Hz, table lookups, the law) is started on the nominal trajectory
and on three perturbations of it; the differences at the next phase mark give the
segment's transition matrix. Their product is the simulated monodromy.
"""
import math

import numpy as np
import pytest

from firmware_py.laws import LawConfig, make_law
from firmware_py.phase import PhaseTracker
from gains.models.butterfly import ButterflyParams
from gains.table import IDX
from sim_hal.plant import ButterflyPlant

SEG = 8
AMP = 1e-2


def _xi_at(table, x, theta):
    row = table.lookup(theta)
    turns = x[1] - theta
    return np.array([x[0] - turns - row[IDX["x_star_0"]], x[2] - row[IDX["x_star_2"]],
                     x[3] - row[IDX["x_star_3"]]])


def _state(table, theta, xi):
    row = table.lookup(theta)
    return [row[IDX["x_star_0"]] + xi[0], theta, row[IDX["x_star_2"]] + xi[1], row[IDX["x_star_3"]] + xi[2]]


def _run_segment(table, x0, theta_end, rate=500.0):
    """Closed loop under (11) from x0 until varphi reaches theta_end exactly; returns x."""
    plant = ButterflyPlant(ButterflyParams(), x0)
    law = make_law(table, LawConfig(law="orbital"))
    tracker = PhaseTracker(table)
    dt = 1.0 / rate
    while True:
        u = law(tracker.update(plant.x), 0.0, plant.x).torque_nm
        prev = list(plant.x)
        plant.step(u, dt)
        if plant.x[1] >= theta_end:
            lo, hi = 0.0, dt
            for _ in range(60):              # the crossing within the tick, same held u
                mid = 0.5 * (lo + hi)
                if plant.fm.rk4(prev, u, mid)[1] >= theta_end:
                    hi = mid
                else:
                    lo = mid
            return plant.fm.rk4(prev, u, hi)


def _design_segment(flow_cells, j):
    per = flow_cells.shape[0] // SEG
    P = np.eye(3)
    for k in range(j * per, (j + 1) * per):
        P = flow_cells[k] @ P
    return P


def test_simulated_transition_maps_match_design(default_design, default_table):
    """Each eighth-period map of the simulated closed loop matches the design's linear one:
    the dominant singular value (the contraction/growth over the segment) within 10 %, and
    the product's dominant eigenvalue (the per-period contraction, an ill-conditioned
    quantity at ~1e-8) within a factor of 20 of the design's Floquet multiplier."""
    from gains.design import _closed_loop_sync
    from gains.riccati import cell_propagators
    from gains.transverse import TransverseModel
    d, table = default_design, default_table
    A1, _ = _closed_loop_sync(TransverseModel(d.orbit), d.lqr, np.diag(d.config.Q), d.config.R)
    cells = cell_propagators(A1, n_cells=d.theta.size)
    marks = np.arange(SEG + 1) * (2 * math.pi / SEG)
    Mon = np.eye(3)
    for j in range(SEG):
        a, b = marks[j], marks[j + 1]
        x_nom = _run_segment(table, _state(table, a, np.zeros(3)), b)
        xi_nom = _xi_at(table, x_nom, b)
        Phi = np.empty((3, 3))
        for i in range(3):
            e = np.zeros(3)
            e[i] = AMP
            x = _run_segment(table, _state(table, a, e), b)
            Phi[:, i] = (_xi_at(table, x, b) - xi_nom) / AMP
        Pd = _design_segment(cells, j)
        sv_sim = np.linalg.svd(Phi, compute_uv=False)[0]
        sv_des = np.linalg.svd(Pd, compute_uv=False)[0]
        assert sv_sim == pytest.approx(sv_des, rel=0.10), f"segment {j}"
        Mon = Phi @ Mon
    sim = np.max(np.abs(np.linalg.eigvals(Mon)))
    design = d.lqr.floquet_abs_max
    assert design / 20 < sim < design * 20


def _weak_orbital_table(default_design, default_table, Q, R):
    """The default table with the orbital gain K(theta) of a weaker periodic LQR design
    (same orbit, same transverse linearization, same Riccati solver and grid), and that
    design's Floquet multipliers."""
    from gains.riccati import periodic_lqr
    from gains.table import GainTable
    from gains.transverse import TransverseModel
    tm = TransverseModel(default_design.orbit)
    Af = lambda s: tm.matrices(s).A_xi
    Bf = lambda s: tm.matrices(s).B_xi
    res = periodic_lqr(Af, Bf, np.diag(Q), R, n_cells=default_table.N)
    cols = default_table.columns()
    for i in range(3):
        cols[f"K_{i}"] = res.K[:, 0, i]
    return GainTable.from_columns(cols, dict(default_table.meta)), np.abs(res.floquet)


def _xi_at_marks(table, xi0, periods, rate=500.0):
    """Closed loop under (11) from theta = 0 with transverse error xi0; xi at each
    completed period (varphi crossing 2 pi k, found within the tick with the held u)."""
    plant = ButterflyPlant(ButterflyParams(), _state(table, 0.0, xi0))
    law = make_law(table, LawConfig(law="orbital"))
    tracker = PhaseTracker(table)
    dt, out, k = 1.0 / rate, [], 1
    while k <= periods:
        u = law(tracker.update(plant.x), 0.0, plant.x).torque_nm
        prev = list(plant.x)
        plant.step(u, dt)
        mark = 2 * math.pi * k
        if plant.x[1] >= mark:
            lo, hi = 0.0, dt
            for _ in range(60):
                mid = 0.5 * (lo + hi)
                lo, hi = (lo, mid) if plant.fm.rk4(prev, u, mid)[1] >= mark else (mid, hi)
            x = plant.fm.rk4(prev, u, hi)
            out.append(_xi_at(table, x, 0.0))       # turns = varphi - 0 = 2 pi k
            k += 1
    return np.array(out)


def test_per_period_contraction_matches_the_floquet_multiplier(default_design, default_table):
    """Under the orbital law, a small perturbation shrinks each period by the design's
    dominant Floquet multiplier (within 10 %).

    The default design contracts by ~1e-8 per period, below what a simulation can resolve
    (the test above checks it by segments). A weaker design of the same pipeline (same
    orbit, linearization, Riccati solver, grid; Q = (2, 0.1, 0.1), R = 2e6) has a dominant
    multiplier ~0.18 and two ~1e-9, so after the first period a perturbation lies along
    the dominant mode and falls by that multiplier each period. The design is continuous
    in time and a sampled loop's multipliers move by O(dt) (and a weak loop settles off the
    orbit by more), so this runs at 5 kHz; the perturbation is the difference from the
    unperturbed run."""
    table, mult = _weak_orbital_table(default_design, default_table, (2.0, 0.1, 0.1), 2e6)
    lam = float(np.max(mult))
    assert 0.1 < lam < 0.3 and sorted(mult)[-2] < 1e-3 * lam
    nominal = _xi_at_marks(table, np.zeros(3), periods=3, rate=5000.0)
    xi = _xi_at_marks(table, np.array([1e-2, -1e-2, 1e-2]), periods=3, rate=5000.0) - nominal
    norms = np.linalg.norm(xi, axis=1)
    assert norms[-1] > 1e-5, "perturbation fell to the lookup floor"
    ratios = norms[1:] / norms[:-1]
    for r in ratios:
        assert r == pytest.approx(lam, rel=0.10), (ratios, lam)
