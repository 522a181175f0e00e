"""What `--record F.mcap` costs (`bfly bench control`): the loop's p99 lateness at 1 kHz
with and without the recorder following its telemetry, and the size of 10 minutes at 1 kHz.

Cost: alternating pairs of real-time runs of the production loop (`tools.bench_loop.
measure_timing`, rows as wide as a production run's) at 1 kHz, telemetry CSV on, without
and with the recorder process (`tools.recording_live`, as `bfly run --record` starts it),
under the lab's scheduling (SCHED_FIFO 50, docs/lab.md `[realtime]`) where this process
may, else the default scheduler (said in the note). Target <= 0.05 ms.

Size: a lock-step `bfly run --backend sim` at 1 kHz (the real CAN driver and simulated
drive, so the drv_* columns carry the drive's measurements) for 2 minutes, its CSV
recorded with a chunk ended every 500 messages (what the live recorder's 0.5 s chunks
hold at 1 kHz); the bytes per tick scaled to 600,000 ticks (said in the note). `--quick`:
the cost runs' own live recordings' bytes per message instead (no extra run). Target < 200 MB.
"""
from __future__ import annotations

import os
import statistics
import tempfile

from tools.bench_common import BenchContext, Figure, unavailable

__all__ = ["recording_cost", "recording_size"]


def _pairs(pairs: int, d: float, realtime) -> dict:
    from tools.bench_loop import measure_timing
    off, on, runs, msgs, sizes = [], [], [], [], []
    with tempfile.TemporaryDirectory(prefix="bfly-bench-rec-") as tmp:
        for i in range(pairs):
            a = measure_timing(1000.0, d, telemetry_path=f"{tmp}/off{i}.csv", realtime=realtime, wide=True)
            b = measure_timing(1000.0, d, telemetry_path=f"{tmp}/on{i}.csv", realtime=realtime, wide=True,
                               record=f"{tmp}/on{i}.mcap")
            off.append(a["lateness_p99_ms"])
            on.append(b["lateness_p99_ms"])
            msgs.append((b.get("recording") or {}).get("messages", 0))
            sizes.append(os.path.getsize(f"{tmp}/on{i}.mcap") if os.path.exists(f"{tmp}/on{i}.mcap") else 0)
            runs.append({"off": a, "on": b})
    note = (f"median of {pairs} alternating {d:g} s runs at 1 kHz each (p99 per run without: "
            f"{', '.join(f'{v:.3f}' for v in off)}; with --record: {', '.join(f'{v:.3f}' for v in on)} ms; "
            f"recorded messages {', '.join(str(m) for m in msgs)})")
    return {"off": statistics.median(off), "on": statistics.median(on), "runs": runs, "note": note,
            "messages": msgs, "sizes": sizes}


def recording_cost(ctx: BenchContext) -> list[Figure]:
    from firmware_py.realtime import RealtimeConfig
    pairs, d = ctx.pick(1, 5), ctx.pick(1.5, 4.0)
    ctx.say(f"control: loop lateness at 1 kHz without / with --record, {pairs} pairs of {d:g} s")
    fifo = _pairs(pairs, d, RealtimeConfig(enabled=True, lock_memory=False))
    ok = all("sched_policy" in r[k]["realtime"]["applied"] for r in fifo["runs"] for k in ("off", "on"))
    judged, how = (fifo, "SCHED_FIFO priority 50 (the lab's [realtime])") if ok else \
        (_pairs(pairs, d, None), "the default scheduler (no real-time rights here)")
    ctx.details["record_cost_runs"] = judged["runs"]
    ctx.cache["record_live_files"] = list(zip(judged["sizes"], judged["messages"]))
    if not all(m > 0 for m in judged["messages"]):
        return [unavailable("record_p99_cost_1khz_ms", "ms", "the recorder wrote nothing; " + judged["note"],
                            ("<=", 0.05))]
    load = os.getloadavg()[0]
    note = f"{how}; {judged['note']}; 1-min load average {load:.1f} at the end"
    return [Figure("lateness_p99_record_off_1khz_ms", judged["off"], "ms", note=note),
            Figure("lateness_p99_record_on_1khz_ms", judged["on"], "ms",
                   baseline="lateness_p99_record_off_1khz_ms", note=note),
            Figure("record_p99_cost_1khz_ms", judged["on"] - judged["off"], "ms", ("<=", 0.05), note=note)]


def recording_size(ctx: BenchContext, lockstep_run) -> list[Figure]:
    """lockstep_run: `tools.bench_sections.lockstep_run` (passed in: no import cycle).
    --quick: the bytes per message of the cost runs' live recordings instead (no run)."""
    live = [(b, m) for b, m in ctx.cache.get("record_live_files", ()) if b and m]
    if ctx.quick and live:
        b, m = max(live, key=lambda x: x[0] / x[1])
        return [Figure("record_10min_1khz_mb", b / m * 600_000 / 1e6, "MB", ("<=", 200.0),
                       note=f"--quick: the --record cost run's live recording, {b / 1e6:.2f} MB for {m} "
                            f"messages ({b / m:.0f} B each; production-width rows, synthetic values), "
                            "x 600,000 ticks; without --quick: a lock-step bfly run --backend sim")]
    from tools.recording_convert import csv_to_mcap
    minutes = ctx.pick(1 / 6, 2.0)
    ctx.say(f"control: a {60 * minutes:g} s lock-step bfly run --backend sim at 1 kHz, recorded")
    with tempfile.TemporaryDirectory(prefix="bfly-bench-rec-") as tmp:
        csv, out = f"{tmp}/t.csv", f"{tmp}/r.mcap"
        r = lockstep_run("ideal", 60.0 * minutes, rate_hz=1000.0, keep_telemetry=csv)
        rep = csv_to_mcap([(csv, "solo", 0)], out, {}, chunk_messages=500)
        size, csv_size = os.path.getsize(out), os.path.getsize(csv)
    rows = sum(rep["rows"].values())
    if rows == 0:
        return [unavailable("record_10min_1khz_mb", "MB", f"the run wrote no rows: {r['stop_reason']}",
                            ("<=", 200.0))]
    scale = 600_000 / rows
    note = (f"{rows} ticks ({r['sim_s']:.0f} s at 1 kHz, exit {r['exit_code']}: {r['stop_reason']}): "
            f"{size / 1e6:.1f} MB MCAP ({size / rows:.0f} B/tick; CSV {csv_size / 1e6:.1f} MB)"
            + (f", x{scale:.3g} for 600,000 ticks" if rows != 600_000 else ""))
    return [Figure("record_10min_1khz_mb", size * scale / 1e6, "MB", ("<=", 200.0), note=note)]
