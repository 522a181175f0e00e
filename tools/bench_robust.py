"""`bfly bench sim` figure of the robustness matrix (issue 11): one `bfly robust` cell.

A cell is one simulated run on the lab plant (friction, sensor noise, 8 ms camera delay,
+10 % frame inertia) under the default law, early from the slow phase pi/2 (the braking
side, where the estimator, the torque observer and the stall monitor all work). Measured
with `tools.robust.run_cell`, the function the matrix's workers run, best of `reps`
identical runs: simulated seconds per second of this process's CPU time (what a worker
of `bfly robust --jobs N` gets from one core; the wall-clock ratio is printed beside it,
it falls with the host's load). Target >= 30x (issue 11), also with the ball camera at
100 Hz (issue 23).
"""
from __future__ import annotations

import time

from tools.bench_common import BenchContext, Figure


def robust_cell(ctx: BenchContext) -> list[Figure]:
    """The cell with the ball camera at the control rate and, since issue 23, at 100 Hz
    (`robust_cell_100hz_*`, the same target)."""
    from tools import robust as R
    d, reps = ctx.pick(20.0, 40.0), ctx.pick(2, 3)
    R.run_cell(R.Cell("sync", -10.0, 1.5708, 0.008, 0.1, 1, 1.0))      # the gain table loaded once
    figs = []
    for key, cam in (("robust_cell", 0.0), ("robust_cell_100hz", 100.0)):
        figs += _cell_figures(ctx, key, R.Cell("sync", -10.0, 1.5708, 0.008, 0.1, 1, d, cam), reps)
    return figs


def _cell_figures(ctx: BenchContext, key: str, cell, reps: int) -> list[Figure]:
    from tools import robust as R
    ctx.say(f"sim: one bfly robust cell ({cell.command()}), {reps} runs")
    cpu, wall, rows = [], [], []
    for _ in range(reps):
        c0, w0 = time.process_time(), time.perf_counter()
        rows.append(R.run_cell(cell))
        cpu.append(time.process_time() - c0)
        wall.append(time.perf_counter() - w0)
    sim_s = rows[0]["sim_s"]
    ctx.details[key] = {"command": cell.command(), "sim_s": sim_s, "cpu_s": cpu, "wall_s": wall,
                        "survived": rows[0]["survived"]}
    note = (f"{sim_s:g} s simulated (survived={rows[0]['survived']}), best of {reps}; CPU time of this "
            f"process (process_time); wall: {', '.join(f'{sim_s / w:.1f}' for w in wall)}x")
    return [Figure(f"{key}_speed_x_realtime_cpu", sim_s / min(cpu), "x", (">=", 30.0), note=note),
            Figure(f"{key}_speed_x_realtime_wall", sim_s / min(wall), "x",
                   note="wall clock, best of the runs (host load included)")]
