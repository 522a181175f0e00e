"""Fault matrix, CAN loss and delay: does synchronization still converge?

The full `bfly run --backend sim` stack in lock-step (`test_faults_hal.run_stack`): the
robot starts 0.5 s late on its schedule and must bring |h| below 0.01 s while the
simulated drive loses frames (both directions, seeded) or delays them.

Why the loss limit is the watchdog, not the law: the encoder frames come at 1 kHz and
the loop (500 Hz) stops when none arrived for 3 periods (6 ms), i.e. when 6 frames in a
row are lost: probability p^6 per tick, so a false stop every 1 / (500 p^6) s on average
(p = 5 %: 35 h; 10 %: 33 min; 20 %: 31 s; 30 %: 2.7 s). The heartbeat watchdog (300 ms at
20 Hz: 6 heartbeats in a row) trips at similar rates. The law itself converges at 50 %
loss (watchdogs relaxed). `PYTHONPATH=tests python tests/system/test_faults_loss.py` runs the seeded sweep quoted
in docs/faults.md.
"""
from __future__ import annotations

import json
import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_faults_hal import ACTIVE, PERIOD_S, final_abs_h, run_stack  # noqa: E402

from firmware_py.lifecycle import ExitCode  # noqa: E402
from fault_injection import BusWindow  # noqa: E402

H0_S = 0.5


def converge_run(tmp_path, *, duration_s: float = 10.0, seed: int = 0, **kw):
    run = run_stack(tmp_path / f"conv_{seed}.csv", h0_s=H0_S, duration_s=duration_s,
                    seed=seed, **kw)
    tel = run.tel
    act = tel["state"] == ACTIVE
    h = np.abs(tel["h"][act])
    t = tel["t_start_s"][act]
    bad = np.nonzero(~(h < 0.01))[0]
    if not h.size or (bad.size and bad[-1] + 1 >= h.size):
        t_conv = None
    else:
        t_conv = float(t[bad[-1] + 1] - t[0]) if bad.size else 0.0
    return run, t_conv


@pytest.mark.parametrize("drop", [0.01, 0.05, 0.20])
def test_sync_converges_under_random_frame_loss(tmp_path, drop, record_property):
    run, t_conv = converge_run(tmp_path, drive={"can_drop": drop})
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
    assert t_conv is not None and final_abs_h(run) < 0.01
    record_property("t_converge_s", t_conv)
    ds = run.drive_stats
    lost = ds["dropped_tx"] / (ds["dropped_tx"] + ds["frames_tx"])
    assert abs(lost - drop) < 4 * math.sqrt(drop * (1 - drop) / ds["frames_tx"]) + 1e-3
    tel = run.tel
    assert np.all(np.isfinite(tel["torque_cmd_nm"])) and np.all(np.abs(tel["torque_cmd_nm"]) <= 0.1)


def test_sync_converges_through_loss_bursts(tmp_path):
    """20 % loss for 1 s in every 2 s; between those windows total blackouts of 1..4 ms
    (ten of each length)."""
    windows = [BusWindow(t, t + 1.0, can_drop=0.2) for t in np.arange(0.5, 10.0, 2.0)]
    starts = [t0 + dt for t0 in np.arange(1.5, 10.0, 2.0) for dt in (0.1, 0.3, 0.5, 0.7, 0.9)]
    windows += [BusWindow(t, t + 0.001 * (1 + k % 4), can_drop=1.0) for k, t in enumerate(starts)]
    run, t_conv = converge_run(tmp_path, windows=windows)
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
    assert t_conv is not None and final_abs_h(run) < 0.01
    assert run.drive_stats["dropped_tx"] > 1000


def test_heavy_loss_trips_the_watchdog_and_stops_safely(tmp_path):
    """30 % loss: 6 encoder frames in a row go missing within seconds -> stop."""
    run, _ = converge_run(tmp_path, drive={"can_drop": 0.3}, duration_s=10.0)
    assert run.result.exit_code == ExitCode.DRIVE_FAULT
    assert "encoder stale" in run.result.stop_reason or "heartbeat" in run.result.stop_reason
    tel = run.tel
    assert tel["torque_cmd_nm"][-1] == 0.0 and run.extra["drive_after"] == (1, 0.0)
    assert run.t_stop - float(np.nanmax(tel["enc_t_s"])) <= 3 * PERIOD_S + 1e-9


def test_the_law_itself_converges_at_50_percent_loss(tmp_path):
    """50 % loss both ways from t = 1 s (the robot armed and active) to the end, both
    watchdogs relaxed (encoder 20 periods, heartbeat 2 s: 40 heartbeats in a row), so what
    is measured is the law, not the watchdogs' lottery: at the 0.3 s heartbeat timeout 6
    heartbeats lost in a row trip it after ~3 s on average at 50 %, and with loss from t = 0
    the loss hits the arming in some seeds (the free plant drops the ball). Seeds 0-5 all converge
    (7.6-9.7 s; docs/faults.md); the suite runs seed 3, the slowest."""
    run, t_conv = converge_run(tmp_path, windows=[BusWindow(1.0, 10.0, can_drop=0.5)],
                               stale_periods=20.0, duration_s=10.0, seed=3,
                               motor={"heartbeat_timeout_s": 2.0})
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason
    assert t_conv is not None and t_conv < 9.9 and final_abs_h(run) < 0.01
    assert run.drive_stats["dropped_tx"] > 1000


@pytest.mark.parametrize("delay_ms", [2.0, 10.0])
def test_extra_can_delay(tmp_path, delay_ms, record_property):
    """Frames of the drive carry no age: a late encoder frame is taken as current. 2 ms
    each way costs accuracy (|h| hovers at 0.01..0.04 s), 10 ms each way costs the orbit - the robot
    then stops itself at zero torque (no unsafe command either way)."""
    run, t_conv = converge_run(tmp_path, drive={"can_delay_s": delay_ms / 1e3}, duration_s=12.0)
    tel = run.tel
    assert np.all(np.isfinite(tel["torque_cmd_nm"])) and np.all(np.abs(tel["torque_cmd_nm"]) <= 0.1)
    record_property("final_abs_h_s", final_abs_h(run))
    if delay_ms <= 2.0:
        assert run.result.exit_code == ExitCode.OK and final_abs_h(run) < 0.06
    else:
        assert run.result.exit_code == ExitCode.OK or (
            run.result.exit_code == ExitCode.CONTROLLER_STOP and tel["torque_cmd_nm"][-1] == 0.0)


def test_known_delay_compensated_by_the_estimator(tmp_path):
    """estimator.encoder_latency_s = the delay: 10 ms each way is survived."""
    run, _ = converge_run(tmp_path, drive={"can_delay_s": 0.010},
                          estimator={"encoder_latency_s": 0.010}, duration_s=8.0)
    assert run.result.exit_code == ExitCode.OK, run.result.stop_reason


def sweep(tmp_path, drops=(0.01, 0.05, 0.1, 0.2, 0.3), seeds=range(5), duration_s=15.0) -> dict:
    """Seeded sweep: per loss rate, how many 15-s runs reached |h| < 0.01 and held it,
    and how the others ended."""
    out = {}
    for drop in drops:
        rows = []
        for seed in seeds:
            run, t_conv = converge_run(tmp_path, drive={"can_drop": drop}, seed=seed,
                                       duration_s=duration_s)
            rows.append({"seed": seed, "exit": run.result.exit_code.name,
                         "stop_reason": run.result.stop_reason[:80], "t_converge_s": t_conv,
                         "t_stop_s": run.t_stop, "final_abs_h_s": final_abs_h(run)})
        ok = sum(r["exit"] == "OK" and r["t_converge_s"] is not None for r in rows)
        out[f"{drop:g}"] = {"converged": f"{ok}/{len(rows)}", "runs": rows}
    return out


if __name__ == "__main__":  # pragma: no cover
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        print(json.dumps(sweep(Path(d)), indent=1))
