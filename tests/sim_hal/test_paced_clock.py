"""`PacedSimClock.report` (issue 24 bug 11): a solo `bfly run --backend sim --clock wall`
reported all-zero loop timing (its lateness is on the simulated clock) and not how far the
paced clock fell behind the wall clock."""
from __future__ import annotations

import time

from sim_hal.paced_clock import PacedSimClock


def test_the_report_says_how_far_and_how_often_the_clock_fell_behind():
    clock = PacedSimClock()
    dt = 0.002
    for k in range(1, 21):                       # 40 ms paced, on time
        clock.sleep_until(k * dt)
    r = clock.report()
    assert r["ticks"] == 20 and r["ticks_behind_1ms"] <= 2 and r["behind_max_ms"] < 20
    time.sleep(0.05)                             # a 50 ms host stall: 25 ticks behind
    clock.sleep_until(21 * dt)
    r = clock.report()
    assert r["behind_max_ms"] >= 45 and r["behind_end_ms"] >= 45 and r["ticks_behind_1ms"] >= 1
    for k in range(22, 80):                      # it catches up without sleeping
        clock.sleep_until(k * dt)
    r = clock.report()
    assert r["ticks"] == 79 and r["behind_end_ms"] < 30 and r["behind_max_ms"] >= 45
    assert abs(clock.now() - 79 * dt) < 1e-12    # no simulated time lost or skipped
