"""`bfly bench` real-time figures of the section control: a trivial loop over CAN
(virtual bus to a drive thread; slcan over TCP to a drive process), the host's own sleep
lateness, and the loop's lateness at 500 Hz / 1 kHz with and without [realtime]."""
from __future__ import annotations

import os
import select
import subprocess
import sys
import time

import numpy as np

from tools.bench_common import (REPO, Figure, TickTimer, TimedMonotonicClock, pct,
                                unavailable)


#: encoder age accepted by the real-time transport runs, s
STALE_S = 0.5


class _DampingController:
    """A trivial controller for transport benchmarks: torque = -c * dvartheta."""

    telemetry_fields: tuple[str, ...] = ()

    def ready(self, t, enc, ball):
        return True, "bench"

    def step(self, t, enc, ball):
        from firmware_py.loop import ControlOutput
        return ControlOutput(-1e-3 * enc.velocity_rad_s if enc is not None else 0.0)


def _realtime_loop(driver, clock, timer, duration_s: float, rate_hz: float = 500.0) -> dict:
    """ControlLoop in real time with the trivial controller and no ball sensor."""
    from firmware_py.loop import ControlLoop, LoopConfig
    lcfg = LoopConfig(rate_hz=rate_hz, duration_s=duration_s, encoder_stale_periods=STALE_S * rate_hz)
    p0, w0 = time.process_time(), time.perf_counter()
    with driver:
        res = ControlLoop(driver, None, clock, _DampingController(), lcfg).run()
        stats = driver.stats
    proc_s, wall = time.process_time() - p0, time.perf_counter() - w0
    return {"result": res, "stats": stats, "process_cpu_s": proc_s, "wall_s": wall,
            "tick_cpu_s": timer.cpu, "tick_wall_s": timer.wall}


def _can_motor_config():
    from hal.can_motor import CanMotorConfig
    # lenient supervision: these runs measure CPU and timing on a shared machine, where a
    # 100 ms stall of the drive's thread/process is not a fault of the code measured
    return CanMotorConfig(encoder_stale_s=STALE_S, heartbeat_timeout_s=2 * STALE_S, rtt_probe_period_s=0.02)


def realtime_virtual(duration_s: float) -> dict:
    """The trivial loop over a virtual bus to SimulatedDrive in a real-time thread."""
    from sim_hal.sim_can_motor import SimulatedCanMotor
    from sim_hal.plant_protocol import RigidFramePlant
    timer = TickTimer()
    clock = TimedMonotonicClock(timer)
    drv = SimulatedCanMotor(RigidFramePlant(), clock, motor_config=_can_motor_config())
    return _realtime_loop(drv, clock, timer, duration_s)


class SlcanDriveProcess:
    """`python -m sim_hal.slcan_server` (a simulated drive over slcan on 127.0.0.1) as a
    child process; context manager, `port` once ready; terminated and reaped on exit."""

    def __init__(self, timeout_s: float = 20.0) -> None:
        self.timeout_s = timeout_s
        self.proc = None
        self.port = None

    def __enter__(self) -> "SlcanDriveProcess":
        self.proc = subprocess.Popen([sys.executable, "-m", "sim_hal.slcan_server", "--port", "0"],
                                     cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            ready, _, _ = select.select([self.proc.stdout], [], [], self.timeout_s)
            line = self.proc.stdout.readline() if ready else ""
            if not line.startswith("SLCAN_PORT="):
                raise RuntimeError(f"the slcan drive process did not start: {line!r}")
            self.port = int(line.strip().split("=", 1)[1])
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        p = self.proc
        if p is None:
            return
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        p.stdout.close()
        p.stderr.close()
        self.proc = None


def realtime_slcan(duration_s: float) -> dict:
    """The trivial loop: CanMotorDriver over slcan (socket://127.0.0.1:PORT) to a
    simulated drive in a child process."""
    from hal.can_bus import CanBusConfig
    from hal.can_motor import CanMotorDriver
    with SlcanDriveProcess() as dp:
        timer = TickTimer()
        clock = TimedMonotonicClock(timer)
        drv = CanMotorDriver(_can_motor_config(),
                             CanBusConfig(interface="slcan", channel=f"socket://127.0.0.1:{dp.port}"), clock)
        return _realtime_loop(drv, clock, timer, duration_s)


def _transport_figures(kind: str, r: dict, baseline: str | None) -> list[Figure]:
    res, st = r["result"], r["stats"]
    c = np.asarray(r["tick_cpu_s"]) * 1e6
    tm = res.timing
    ok = f"{res.n_ticks} ticks, exit {int(res.exit_code)} ({res.stop_reason})"
    note = f"real time 500 Hz, trivial controller, encoder stale limit {STALE_S:g} s, {ok}"
    rtt_note = f"{st['rtt_count']} Get_Error RTR probes; {ok}"
    figs = [Figure(f"loop_tick_{kind}_rt_cpu_median_us", pct(c, 50), "us",
                   baseline=None if baseline is None else f"loop_tick_{baseline}_rt_cpu_median_us",
                   note="thread CPU per tick (read/check/step/write); " + note),
            Figure(f"loop_tick_{kind}_rt_cpu_p99_us", pct(c, 99), "us", note=note),
            Figure(f"loop_compute_{kind}_rt_p99_us", tm.compute_p99_s * 1e6, "us",
                   note="tick start -> torque written (LoopResult.timing); " + note),
            Figure(f"loop_lateness_{kind}_rt_p99_ms", tm.lateness_p99_s * 1e3, "ms", note=note),
            Figure(f"overruns_{kind}_rt", float(tm.overruns), "",
                   note=f"{tm.skipped_deadlines} deadlines skipped; " + note)]
    if st["rtt_mean_s"] is None:
        figs.append(unavailable(f"can_rtt_{kind}_mean_ms", "ms", "no RTT probe answered; " + ok))
    else:
        figs += [Figure(f"can_rtt_{kind}_mean_ms", st["rtt_mean_s"] * 1e3, "ms",
                        baseline=None if baseline is None else f"can_rtt_{baseline}_mean_ms", note=rtt_note),
                 Figure(f"can_rtt_{kind}_max_ms", st["rtt_max_s"] * 1e3, "ms", note=rtt_note)]
    if kind == "slcan":
        figs.append(Figure("process_cpu_slcan_per_tick_us", 1e6 * r["process_cpu_s"] / max(res.n_ticks, 1), "us",
                           note=("whole-process CPU (loop + slcan reader thread, incl. open/arm) / ticks; "
                                 "the drive runs in a child process")))
    return figs


def realtime_can_figures(ctx) -> list[Figure]:
    d = ctx.pick(2.0, 5.0)
    figs = []
    ctx.say(f"control: real-time loop over virtual CAN ({d:g} s; drive in a thread)")
    try:
        v = realtime_virtual(d)
        figs += _transport_figures("virtual", v, None)
        ctx.details["realtime_virtual_can_stats"] = v["stats"]
    except Exception as exc:
        figs.append(unavailable("loop_tick_virtual_rt_cpu_median_us", "us", f"{type(exc).__name__}: {exc}"))
        v = None
    ctx.say(f"control: real-time loop over slcan on 127.0.0.1 ({d:g} s; drive in a child process)")
    try:
        s = realtime_slcan(d)
        figs += _transport_figures("slcan", s, "virtual" if v is not None else None)
        ctx.details["realtime_slcan_can_stats"] = s["stats"]
    except Exception as exc:
        figs.append(unavailable("loop_tick_slcan_rt_cpu_median_us", "us", f"{type(exc).__name__}: {exc}"))
    return figs


def _steal_ticks() -> int | None:
    """The kernel's cumulative steal time (USER_HZ ticks, all CPUs), None if unknown."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
        return int(fields[8]) if fields[0] == "cpu" and len(fields) > 8 else None
    except (OSError, ValueError):
        return None


def host_sleep_baseline(rate_hz: float, duration_s: float) -> dict:
    """What the host allows any Python loop: sleep to absolute deadlines at `rate_hz`
    with no work at all (no bfly code). Lateness stats (ms) and the steal time the
    hypervisor took meanwhile (s over all CPUs; None where /proc/stat has none)."""
    period = 1.0 / rate_hz
    s0 = _steal_ticks()
    t0 = time.monotonic()
    lat = []
    k = 0
    while True:
        k += 1
        deadline = t0 + k * period
        now = time.monotonic()
        if deadline > now:
            time.sleep(deadline - now)
        now = time.monotonic()
        lat.append(now - deadline)
        if now - t0 >= duration_s:
            break
    gaps = _busy_gaps_ms(min(2.0, duration_s))
    s1 = _steal_ticks()
    steal = None if s0 is None or s1 is None else (s1 - s0) / os.sysconf("SC_CLK_TCK")
    ms = np.asarray(lat) * 1e3
    return {"n": len(lat), "p50_ms": pct(ms, 50), "p99_ms": pct(ms, 99), "max_ms": float(ms.max()),
            "over_5ms": int(np.sum(ms > 5.0)), "steal_s": steal,
            "busy_gaps_over_5ms": int(np.sum(gaps > 5.0)),
            "busy_gap_max_ms": float(gaps.max()) if gaps.size else 0.0,
            "busy_s": min(2.0, duration_s)}


def _busy_gaps_ms(duration_s: float) -> np.ndarray:
    """Gaps (ms) between consecutive clock reads of a loop that never sleeps: the time
    the process was not running at all."""
    t0 = last = time.monotonic()
    gaps = []
    while last - t0 < duration_s:
        now = time.monotonic()
        if now - last > 1e-3:
            gaps.append(now - last)
        last = now
    return np.asarray(gaps) * 1e3


def loop_lateness_figures(ctx) -> list[Figure]:
    from tools.bench_loop import measure_timing
    d = ctx.pick(2.0, 10.0)
    ctx.say(f"control: host baseline, a bare sleep loop at 500 Hz for {d:g} s")
    b = host_sleep_baseline(500.0, d)
    ctx.details["host_sleep_baseline_500hz"] = b
    bnote = (f"no bfly code: time.sleep to absolute deadlines, {b['n']} ticks, "
             f"{b['over_5ms']} later than 5 ms; a loop that never sleeps was not run for "
             f"> 5 ms {b['busy_gaps_over_5ms']} times in {b['busy_s']:g} s (max "
             f"{b['busy_gap_max_ms']:.1f} ms); hypervisor steal time "
             f"{'n/a' if b['steal_s'] is None else format(b['steal_s'], '.2f') + ' s'} meanwhile "
             "- the floor under every real-time figure here")
    figs = [Figure("host_sleep_lateness_p99_500hz_ms", b["p99_ms"], "ms", note=bnote),
            Figure("host_sleep_lateness_max_500hz_ms", b["max_ms"], "ms", note=bnote),
            Figure("host_busy_gap_max_ms", b["busy_gap_max_ms"], "ms", note=bnote)]
    for rate in (500.0, 1000.0):
        ctx.say(f"control: loop timing at {rate:g} Hz for {d:g} s (measure_timing)")
        m = measure_timing(rate, d)
        ctx.details[f"measure_timing_{rate:g}hz"] = m
        tag = f"{rate:g}hz"
        note = (f"{m['n_ticks']} ticks, zero-torque controller on DirectDrive, MonotonicClock; "
                f"load {m['load_avg_1m']:.2f}; exit {m['exit_code']}")
        figs += [Figure(f"lateness_p50_{tag}_ms", m["lateness_p50_ms"], "ms", note=note),
                 Figure(f"lateness_p99_{tag}_ms", m["lateness_p99_ms"], "ms",
                        ("<=", 0.5) if rate == 500.0 else None,
                        None if rate == 500.0 else "lateness_p99_500hz_ms", note),
                 Figure(f"lateness_max_{tag}_ms", m["lateness_max_ms"], "ms", note=note),
                 Figure(f"lateness_first_tick_{tag}_ms", m["lateness_first_ms"], "ms",
                        note="tick 0 alone (the loop's first deadline is taken after the GC freeze)"),
                 Figure(f"lateness_max_after_first_{tag}_ms", m["lateness_max_rest_ms"], "ms",
                        note="the largest lateness of ticks 1..n"),
                 Figure(f"overruns_{tag}", float(m["overruns"]), "", note=f"of {m['n_ticks']} ticks")]
    figs += _realtime_lateness(ctx, d)
    return figs


def _realtime_lateness(ctx, d: float) -> list[Figure]:
    """The 500 Hz loop with [realtime] (SCHED_FIFO 50, mlockall) against without."""
    from tools.bench_loop import measure_timing
    from firmware_py.realtime import RealtimeConfig
    ctx.say(f"control: loop timing at 500 Hz with [realtime] SCHED_FIFO 50 + mlockall for {d:g} s")
    m = measure_timing(500.0, d, realtime=RealtimeConfig(enabled=True, priority=50, lock_memory=True))
    ctx.details["measure_timing_500hz_realtime"] = m
    rt = m["realtime"]
    note = (f"{m['n_ticks']} ticks, applied {rt['applied'] or 'nothing'}"
            f"{'; ' + '; '.join(rt['warnings']) if rt['warnings'] else ''}; load {m['load_avg_1m']:.2f}")
    return [Figure("lateness_p99_500hz_realtime_ms", m["lateness_p99_ms"], "ms", ("<=", 0.5),
                   "lateness_p99_500hz_ms", note),
            Figure("lateness_max_500hz_realtime_ms", m["lateness_max_ms"], "ms", None,
                   "lateness_max_500hz_ms", note),
            Figure("lateness_first_tick_500hz_realtime_ms", m["lateness_first_ms"], "ms", note=note)]
