"""The measurements behind `bfly bench`, one function per section.

Each section function takes a `BenchContext` and returns a list of `Figure`s: a measured
value (or None with the reason in `note`), its unit, the target from the issues where one
exists (`target=("<=", 2.0)`), and optionally the name of a `baseline` figure of the same
section measured in the same run (the table prints value / baseline). Sections measure
on this machine, in this process, and clean up every thread, bus, socket and process
they start. Nothing here asserts a target: the caller marks pass/fail.

Clock instrumentation: a ControlLoop blocks only in `clock.sleep_until`, so the work of
one tick is the interval from the return of one `sleep_until` to the next call
(`TickTimer`). With a SimClock the simulated world (plant, drive, camera listeners)
advances *inside* `sleep_until`, so the tick figures exclude it; the loop's own
`compute_s` telemetry column reads the simulated clock and is 0 in lock-step, which is
why the tick time is measured here instead.
"""
from __future__ import annotations

import math
import os
import select
import subprocess
import sys
import tempfile
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from hal.interfaces import MonotonicClock, SimClock

REPO = Path(__file__).resolve().parents[1]


# -- result records ------------------------------------------------------------------------
@dataclass
class Figure:
    """One measured figure.

    name: short key (unit in the name where it helps); value: the measurement, None when
    it could not be measured (then `note` says why); unit: printed unit; target: (op, x)
    with op "<=" or ">=" from the issues, or None; baseline: the name of a figure of the
    same section, measured in the same run, that this one is compared with (ratio =
    value / baseline value); note: how it was measured or why it is missing.
    """

    name: str
    value: float | None
    unit: str = ""
    target: tuple[str, float] | None = None
    baseline: str | None = None
    note: str = ""

    def passed(self) -> bool | None:
        """True/False against the target; None without a target or a value."""
        if self.target is None or self.value is None or not math.isfinite(self.value):
            return None
        op, x = self.target
        return self.value <= x if op == "<=" else self.value >= x


@dataclass
class BenchContext:
    """What every section gets: quick or full, progress output, a per-invocation cache
    (so that the sim and vision sections share one closed-loop render run), details
    (extra JSON-able data per section, written to the JSON only)."""

    quick: bool
    say: Callable[[str], None] = lambda msg: None
    cache: dict = field(default_factory=dict)
    details: dict = field(default_factory=dict)

    def pick(self, quick_value, full_value):
        return quick_value if self.quick else full_value


def _pct(xs, q: float) -> float:
    return float(np.percentile(np.asarray(xs, dtype=float), q)) if len(xs) else math.nan


def _unavailable(name: str, unit: str, why: str, target=None) -> Figure:
    return Figure(name, None, unit, target, note=f"unavailable: {why}")


def _default_config():
    from tools.config import load_config
    return load_config(None)


# -- gains ----------------------------------------------------------------------------------
def bench_gains(ctx: BenchContext) -> list[Figure]:
    """Synthesis of the default table, the two Riccati methods, table lookup."""
    cfg = _default_config()
    figs = _synthesis(ctx, cfg)
    figs += _riccati_methods(ctx, cfg)
    figs += _lookup(ctx)
    return figs


def synthesis_times(reps: int) -> dict:
    """Wall and process-CPU time (s, all threads) of `reps` full syntheses of the default
    table (design() + GainTable.from_design with the default config), and the stage
    timings of the last one."""
    from gains.design import design
    from gains.table import GainTable
    cfg = _default_config()
    wall, cpu = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.process_time()
        d = design(cfg.plant, cfg.orbit, cfg.design)
        GainTable.from_design(d)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"wall_s": wall, "cpu_s": cpu, "stages_s": d.timings_s}


#: environment of the single-threaded-BLAS comparison run
BLAS1_ENV = {"OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _synthesis_blas1(reps: int, timeout_s: float = 300.0) -> dict:
    """synthesis_times(reps) in a child Python with single-threaded BLAS (BLAS1_ENV)."""
    import json
    code = ("import json, sys; from tools.bench_sections import synthesis_times; "
            f"print(json.dumps(synthesis_times({int(reps)})))")
    env = dict(os.environ, **BLAS1_ENV)
    p = subprocess.run([sys.executable, "-c", code], cwd=REPO, env=env, capture_output=True,
                       text=True, timeout=timeout_s)
    if p.returncode != 0:
        raise RuntimeError(f"child exited {p.returncode}: {p.stderr.strip().splitlines()[-1:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def _synthesis(ctx, cfg) -> list[Figure]:
    reps = ctx.pick(1, 3)
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "default")
    ctx.say(f"gains: full synthesis of the default table x{reps} (this process, BLAS threads: {threads})")
    r = synthesis_times(reps)
    ctx.details["synthesis"] = r
    i = int(np.argmin(r["wall_s"]))
    figs = [Figure("synthesis_s", r["wall_s"][i], "s", ("<=", 2.0),
                   note=f"design() + GainTable.from_design, default config, best of {reps}; "
                        f"OPENBLAS_NUM_THREADS={threads}"),
            Figure("synthesis_cpu_s", r["cpu_s"][i], "s", baseline="synthesis_s",
                   note="process CPU of that run, all threads (ratio > 1: BLAS threads busy)")]
    if reps > 1:
        j = int(np.argmax(r["wall_s"]))
        figs.append(Figure("synthesis_worst_s", r["wall_s"][j], "s", baseline="synthesis_s",
                           note=f"worst of {reps}; its process CPU {r['cpu_s'][j]:.2f} s"))
    ctx.say(f"gains: the same x{reps} in a child process with single-threaded BLAS")
    try:
        b = _synthesis_blas1(reps)
    except Exception as exc:
        return figs + [_unavailable("synthesis_blas1_s", "s", f"{type(exc).__name__}: {exc}", ("<=", 2.0))]
    ctx.details["synthesis_blas1"] = b
    return figs + [Figure("synthesis_blas1_s", min(b["wall_s"]), "s", ("<=", 2.0), "synthesis_s",
                          note=f"child process with OPENBLAS_NUM_THREADS=1, best of {reps}")]


def _riccati_flows(cfg):
    """The two HamiltonianFlows design() builds: (xi) and extended (xi, h)."""
    from gains.models.butterfly import Butterfly
    from gains.orbit import build_orbit
    from gains.riccati import HamiltonianFlow
    from gains.transverse import TransverseModel
    dc = cfg.design
    tm = TransverseModel(build_orbit(Butterfly(cfg.plant), cfg.orbit))
    R = np.array([[dc.R]])
    Q = np.diag(dc.Q)
    Qe = np.diag(list(dc.Q) + [dc.q_h])
    A = lambda s: tm.matrices(s).A_xi
    B = lambda s: tm.matrices(s).B_xi
    Ae = lambda s: tm.matrices(s).extended()[0]
    Be = lambda s: tm.matrices(s).extended()[1]
    t0 = time.perf_counter()
    flow = HamiltonianFlow(A, B, Q, R, n_cells=dc.cells)
    t_flow = time.perf_counter() - t0
    flow_e = HamiltonianFlow(Ae, Be, Qe, R, n_cells=dc.cells)
    return {"xi": (A, B, Q, R, flow), "extended": (Ae, Be, Qe, R, flow_e)}, t_flow


def _riccati_methods(ctx, cfg) -> list[Figure]:
    from gains.riccati import periodic_lqr
    reps = ctx.pick(1, 3)
    ctx.say(f"gains: periodic Riccati, schur vs sweep on the same flows x{reps}")
    flows, t_flow = _riccati_flows(cfg)
    out, res = {}, {}
    for kind, (A, B, Q, R, flow) in flows.items():
        for method in ("schur", "sweep"):
            ts = []
            for _ in range(reps):
                t0 = time.perf_counter()
                r = periodic_lqr(A, B, Q, R, flow=flow, method=method)
                ts.append(time.perf_counter() - t0)
            out[(kind, method)] = min(ts)
            res[(kind, method)] = r
    figs = [Figure("hamiltonian_flow_s", t_flow, "s",
                   note=f"cell propagators of the (xi) flow, {cfg.design.cells} cells (shared by both methods)")]
    for kind in ("xi", "extended"):
        s, w = res[(kind, "schur")], res[(kind, "sweep")]
        rel = float(np.max(np.abs(s.P - w.P)) / np.max(np.abs(s.P)))
        fl = float(abs(s.floquet_abs_max - w.floquet_abs_max))
        sfx = "" if kind == "xi" else "_ext"
        figs += [
            Figure(f"riccati_schur{sfx}_s", out[(kind, "schur")], "s", note=f"{kind} design, best of {reps}"),
            Figure(f"riccati_sweep{sfx}_s", out[(kind, "sweep")], "s", baseline=f"riccati_schur{sfx}_s",
                   note=f"{kind} design, best of {reps}; {w.iterations} sweep periods"),
            Figure(f"riccati_rel_diff{sfx}", rel, "", note="max|P_schur - P_sweep| / max|P_schur|"),
            Figure(f"floquet_abs_max_diff{sfx}", fl, "", note="| max|mult| schur - sweep |"),
        ]
    return figs


def _timer_overhead_ns(n: int = 2000) -> float:
    pc = time.perf_counter_ns
    d = []
    for _ in range(n):
        t0 = pc()
        d.append(pc() - t0)
    return float(np.median(d))


def _lookup(ctx) -> list[Figure]:
    from gains.table import GainTable
    table = GainTable.default()
    n = ctx.pick(20000, 100000)
    ctx.say(f"gains: GainTable.lookup x{n}")
    th = np.random.default_rng(0).uniform(-10.0, 10.0, n).tolist()
    lookup, pc = table.lookup, time.perf_counter_ns
    lk = []
    for x in th:
        t0 = pc()
        lookup(x)
        lk.append(pc() - t0)
    ovh = _timer_overhead_ns()
    note = f"per call, {n} random phases, timer overhead {ovh / 1e3:.3f} us included"
    return [Figure("lookup_median_us", _pct(lk, 50) / 1e3, "us", ("<=", 5.0), note=note),
            Figure("lookup_p99_us", _pct(lk, 99) / 1e3, "us", note=note)]


# -- control --------------------------------------------------------------------------------
def bench_control(ctx: BenchContext) -> list[Figure]:
    """Law per tick, controller step, loop tick over virtual CAN and slcan, CAN round
    trip, loop lateness at 500 Hz and 1 kHz."""
    figs = _law_tick(ctx)
    figs += _controller_step(ctx)
    figs += _lockstep_tick(ctx)
    figs += _realtime_can_ticks(ctx)
    figs += _loop_lateness(ctx)
    from tools.bench_monitor import stream_cost
    figs += stream_cost(ctx)
    figs += slcan_garbage_figures()
    return figs


def slcan_garbage_figures(size: int = 1 << 20, reps: int = 5) -> list[Figure]:
    """The slcan reader's parser (`hal.slcan_bulk.LineFilter`) on 1 MB of garbage fed in
    the reader's 64 KB reads: without any line terminator, random bytes, and the worst
    case for it, short bad lines ("t\\r" repeated); best of `reps`."""
    import random
    from hal.slcan_bulk import LineFilter
    rng = random.Random(0)
    kinds = {"no_terminator": bytes(rng.choice(b"0123456789ABCDEFtT") for _ in range(size)),
             "random": rng.randbytes(size), "short_lines": b"t\r" * (size // 2)}
    figs = []
    for kind, data in kinds.items():
        best = math.inf
        for _ in range(reps):
            f = LineFilter()
            t0 = time.perf_counter()
            for i in range(0, size, 1 << 16):
                f.take(data[i:i + (1 << 16)], lambda line: None)
            best = min(best, time.perf_counter() - t0)
        figs.append(Figure(f"slcan_garbage_{kind}_1MB_ms", best * 1e3, "ms", ("<=", 50.0),
                           note=f"{f.garbage_lines} garbage lines, {f.garbage_bytes} bytes "
                                f"dropped; best of {reps}"))
    return figs


def _orbit_states(table, n: int, seed: int = 0):
    """n states near the orbit with theta increasing as in a run, and t_ref 0.5 s late."""
    from gains.table import IDX
    rng = np.random.default_rng(seed)
    dth = 2 * math.pi / 2400.0           # ~500 Hz over a 4.77 s period
    xs, trefs = [], []
    i0, i2, i3, it = IDX["x_star_0"], IDX["x_star_2"], IDX["x_star_3"], IDX["t_star"]
    for k in range(n):
        ph = k * dth
        th = ph % (2 * math.pi)
        r = table.lookup(th)
        e = rng.normal(0.0, (0.01, 0.05, 0.05))
        xs.append((float(r[i0] - th + ph + e[0]), ph, float(r[i2] + e[1]), float(r[i3] + e[2])))
        trefs.append(float(r[it]) + math.floor(ph / (2 * math.pi)) * table.period_s + 0.5)
    return xs, trefs


def _law_tick(ctx) -> list[Figure]:
    from firmware_py.laws import LawConfig, make_law
    from firmware_py.phase import PhaseTracker
    from gains.table import GainTable
    table = GainTable.default()
    n = ctx.pick(20000, 100000)
    ctx.say(f"control: phase + lookup + law (sync) x{n}")
    xs, trefs = _orbit_states(table, n)
    tracker, law = PhaseTracker(table), make_law(table, LawConfig())
    upd, pc = tracker.update, time.perf_counter_ns
    d = []
    for x, tr in zip(xs, trefs):
        t0 = pc()
        law(upd(x), tr, x)
        d.append(pc() - t0)
    lk, lookup = [], table.lookup
    for x in xs[: n // 4]:
        t0 = pc()
        lookup(x[1])
        lk.append(pc() - t0)
    note = f"PhaseTracker.update + SyncLaw, {n} states near the orbit"
    return [Figure("lookup_baseline_median_us", _pct(lk, 50) / 1e3, "us",
                   note="GainTable.lookup on the same phases (the gains section has its target)"),
            Figure("law_tick_median_us", _pct(d, 50) / 1e3, "us", ("<=", 20.0), "lookup_baseline_median_us", note),
            Figure("law_tick_p99_us", _pct(d, 99) / 1e3, "us", ("<=", 60.0), note=note)]


def _controller_step(ctx) -> list[Figure]:
    """Controller.step (estimator + phase + reference + law) in a closed loop with the
    simulated plant; only the step calls are timed."""
    from firmware_py.controller import ClockSchedule, Controller
    from gains.table import IDX, GainTable
    from hal.interfaces import DriveStatus, EncoderSample
    from sim_hal.ball_sensors import PlantBallSensor
    from sim_hal.plant import ButterflyPlant
    cfg = _default_config()
    table = GainTable.default()
    n = ctx.pick(2500, 15000)
    ctx.say(f"control: Controller.step in closed loop with the plant, {n} ticks at 500 Hz")
    row = table.lookup(0.0)
    plant = ButterflyPlant(cfg.plant, [row[IDX["x_star_0"]], 0.0, row[IDX["x_star_2"]], row[IDX["x_star_3"]]])
    clock = SimClock()
    ball = PlantBallSensor(plant, clock, 60.0, 0.015)
    ctl = Controller(table, cfg.control, cfg.estimator, cfg.plant, t_ref_of=ClockSchedule(0.5))
    dt, pc = 1.0 / 500.0, time.perf_counter_ns
    d, active, u, stop = [], False, 0.0, None
    for k in range(n):
        t = k * dt
        clock.sleep_until(t)
        x = plant.x
        enc = EncoderSample(t, x[0], x[2], DriveStatus.ARMED)
        b = ball.latest()
        if not active:
            if b is not None:
                active = ctl.ready(t, enc, b)[0]
            u = 0.0
        else:
            t0 = pc()
            out = ctl.step(t, enc, b)
            d.append(pc() - t0)
            u = out.torque_nm
            if out.stop_reason:
                stop = out.stop_reason
                break
        plant.step(u, dt)
    note = f"{len(d)} active ticks (EncoderSample every tick, BallSample 60 Hz, 15 ms late)"
    if stop:
        note += f"; stopped early: {stop}"
    if not d:
        return [_unavailable("controller_step_median_us", "us", "the controller never became active")]
    return [Figure("controller_step_median_us", _pct(d, 50) / 1e3, "us", baseline="law_tick_median_us", note=note),
            Figure("controller_step_p99_us", _pct(d, 99) / 1e3, "us", note=note)]


class TickTimer:
    """Wall and thread-CPU time of each loop tick (sleep_until return -> next call),
    and of each world advance (inside sleep_until; only meaningful on a SimClock)."""

    def __init__(self) -> None:
        self.wall: list[float] = []
        self.cpu: list[float] = []
        self.world_wall = 0.0
        self._w = self._c = None
        self._enter_w = 0.0

    def enter(self) -> None:
        w, c = time.perf_counter(), time.thread_time()
        if self._w is not None:
            self.wall.append(w - self._w)
            self.cpu.append(c - self._c)
        self._enter_w = w

    def exit(self) -> None:
        self._w, self._c = time.perf_counter(), time.thread_time()
        self.world_wall += self._w - self._enter_w


class _TimedSleep:
    """Mixin: a clock whose sleep_until reports to a TickTimer (the time outside ticks)."""

    def __init__(self, timer: TickTimer) -> None:
        super().__init__()
        self.timer = timer

    def sleep_until(self, t: float) -> None:
        self.timer.enter()
        super().sleep_until(t)
        self.timer.exit()


class TimedSimClock(_TimedSleep, SimClock):
    """A SimClock reporting to a TickTimer (lock-step tick timing)."""


class TimedMonotonicClock(_TimedSleep, MonotonicClock):
    """A MonotonicClock reporting to a TickTimer (real-time tick CPU)."""


def _run_args(camera: str, duration_s: float, telemetry: str):
    from tools.cli import command_args
    return command_args("run", backend="sim", camera=camera, duration=duration_s, h0=0.5,
                        telemetry=telemetry, quiet=True)


def lockstep_run(camera: str, duration_s: float) -> dict:
    """`bfly run --backend sim` wired by tools.wiring on a TimedSimClock: the
    real ControlLoop, Controller and CanMotorDriver over a virtual bus to the simulated
    drive; the ball through rendered images + tracker ("render") or ideal ("ideal").

    Returns wall time of ControlLoop.run, simulated seconds, speed, per-tick wall/CPU
    lists (s), exit code and reason, and the closed-loop varphi error of the ball
    samples the loop used against the plant's true varphi at exposure (rad).
    """
    from firmware_py.loop import ControlLoop, open_loop_telemetry
    from firmware_py.telemetry import read_telemetry
    from tools import wiring
    from tools.lab_config import lab_setup
    with tempfile.TemporaryDirectory(prefix="bfly-bench-") as tmp:
        path = os.path.join(tmp, "telemetry.csv")
        args = _run_args(camera, duration_s, path)
        cfg = _default_config()
        lc, table = wiring.law_and_table(args, cfg)
        ctl = wiring.controller(args, cfg, table, lc)
        lcfg = wiring.loop_config(args, lc)
        timer = TickTimer()
        clock = TimedSimClock(timer)
        robot = wiring.build_robot(wiring.Parts("sim", camera), args, cfg, lab_setup(args, cfg),
                                   table, ctl, clock)
        driver, ball, plant = robot.driver, robot.ball, robot.plant
        tel = open_loop_telemetry(path, ctl, lcfg, metadata={"backend": "sim", "bench": True})
        hist = []                      # (t, varphi, dvarphi) of the plant after each advance
        with driver:
            clock.add_listener(lambda t0, t1: hist.append((t1, plant.x[1], plant.x[3])))
            ball.open()
            try:
                t0 = time.perf_counter()
                res = ControlLoop(driver, ball, clock, ctl, lcfg, tel).run()
                wall = time.perf_counter() - t0
            finally:
                ball.close()
        data = read_telemetry(path)
    err = _varphi_error(data, np.asarray(hist, dtype=float).reshape(-1, 3))
    sim_s = res.n_ticks / lcfg.rate_hz
    return {"camera": camera, "wall_s": wall, "sim_s": sim_s, "speed_x_realtime": sim_s / wall,
            "tick_wall_s": timer.wall, "tick_cpu_s": timer.cpu, "world_wall_s": timer.world_wall,
            "exit_code": int(res.exit_code), "stop_reason": res.stop_reason,
            "active_ticks": res.active_ticks, "varphi_err_rad": err}


def _hermite(t: np.ndarray, tk: np.ndarray, y: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """Cubic Hermite interpolation of samples (tk, y, dy) at times t inside [tk0, tkN]."""
    i = np.clip(np.searchsorted(tk, t) - 1, 0, tk.size - 2)
    h = tk[i + 1] - tk[i]
    s = (t - tk[i]) / h
    h00, h10 = 2 * s ** 3 - 3 * s ** 2 + 1, s ** 3 - 2 * s ** 2 + s
    h01, h11 = -2 * s ** 3 + 3 * s ** 2, s ** 3 - s ** 2
    return h00 * y[i] + h10 * h * dy[i] + h01 * y[i + 1] + h11 * h * dy[i + 1]


def _varphi_error(data: dict, hist: np.ndarray) -> np.ndarray:
    """Error of each distinct ball sample the loop used (ACTIVE ticks) against the plant's
    varphi at exposure (Hermite interpolation of the per-tick plant states), rad."""
    from firmware_py.lifecycle import LifecycleState
    m = (data["state"] == LifecycleState.ACTIVE) & np.isfinite(data["ball_t_s"]) \
        & np.isfinite(data["ball_varphi_rad"])
    t, phi = data["ball_t_s"][m], data["ball_varphi_rad"][m]
    if t.size == 0 or hist.shape[0] < 2:
        return np.array([])
    t, idx = np.unique(t, return_index=True)
    keep = (t >= hist[0, 0]) & (t <= hist[-1, 0])
    t, phi = t[keep], phi[idx][keep]
    e = phi - _hermite(t, hist[:, 0], hist[:, 1], hist[:, 2])
    return (e + math.pi) % (2 * math.pi) - math.pi


def cached_lockstep_run(ctx: BenchContext, camera: str, duration_s: float) -> dict:
    key = ("lockstep", camera, duration_s)
    if key not in ctx.cache:
        ctx.cache[key] = lockstep_run(camera, duration_s)
    return ctx.cache[key]


def _run_note(r: dict) -> str:
    s = f"{r['sim_s']:g} s simulated, exit {r['exit_code']} ({r['stop_reason']})"
    return s if r["exit_code"] == 0 else s + " - RUN DID NOT END NORMALLY"


def _lockstep_tick(ctx) -> list[Figure]:
    d = ctx.pick(4.0, 20.0)
    ctx.say(f"control: loop tick over virtual CAN, lock-step, ideal ball, {d:g} s simulated")
    r = cached_lockstep_run(ctx, "ideal", d)
    w, c = np.asarray(r["tick_wall_s"]) * 1e6, np.asarray(r["tick_cpu_s"]) * 1e6
    note = ("read + controller + write + telemetry per tick, CanMotorDriver over a virtual bus "
            "to the lock-step simulated drive (world advance excluded); " + _run_note(r))
    return [Figure("loop_tick_virtual_median_us", _pct(w, 50), "us", baseline="controller_step_median_us", note=note),
            Figure("loop_tick_virtual_p99_us", _pct(w, 99), "us", note=note),
            Figure("loop_tick_virtual_cpu_median_us", _pct(c, 50), "us", note="thread CPU; " + note),
            Figure("loop_tick_virtual_cpu_p99_us", _pct(c, 99), "us", note="thread CPU; " + note)]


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
    figs = [Figure(f"loop_tick_{kind}_rt_cpu_median_us", _pct(c, 50), "us",
                   baseline=None if baseline is None else f"loop_tick_{baseline}_rt_cpu_median_us",
                   note="thread CPU per tick (read/check/step/write); " + note),
            Figure(f"loop_tick_{kind}_rt_cpu_p99_us", _pct(c, 99), "us", note=note),
            Figure(f"loop_compute_{kind}_rt_p99_us", tm.compute_p99_s * 1e6, "us",
                   note="tick start -> torque written (LoopResult.timing); " + note),
            Figure(f"loop_lateness_{kind}_rt_p99_ms", tm.lateness_p99_s * 1e3, "ms", note=note),
            Figure(f"overruns_{kind}_rt", float(tm.overruns), "",
                   note=f"{tm.skipped_deadlines} deadlines skipped; " + note)]
    if st["rtt_mean_s"] is None:
        figs.append(_unavailable(f"can_rtt_{kind}_mean_ms", "ms", "no RTT probe answered; " + ok))
    else:
        figs += [Figure(f"can_rtt_{kind}_mean_ms", st["rtt_mean_s"] * 1e3, "ms",
                        baseline=None if baseline is None else f"can_rtt_{baseline}_mean_ms", note=rtt_note),
                 Figure(f"can_rtt_{kind}_max_ms", st["rtt_max_s"] * 1e3, "ms", note=rtt_note)]
    if kind == "slcan":
        figs.append(Figure("process_cpu_slcan_per_tick_us", 1e6 * r["process_cpu_s"] / max(res.n_ticks, 1), "us",
                           note=("whole-process CPU (loop + slcan reader thread, incl. open/arm) / ticks; "
                                 "the drive runs in a child process")))
    return figs


def _realtime_can_ticks(ctx) -> list[Figure]:
    d = ctx.pick(2.0, 5.0)
    figs = []
    ctx.say(f"control: real-time loop over virtual CAN ({d:g} s; drive in a thread)")
    try:
        v = realtime_virtual(d)
        figs += _transport_figures("virtual", v, None)
        ctx.details["realtime_virtual_can_stats"] = v["stats"]
    except Exception as exc:
        figs.append(_unavailable("loop_tick_virtual_rt_cpu_median_us", "us", f"{type(exc).__name__}: {exc}"))
        v = None
    ctx.say(f"control: real-time loop over slcan on 127.0.0.1 ({d:g} s; drive in a child process)")
    try:
        s = realtime_slcan(d)
        figs += _transport_figures("slcan", s, "virtual" if v is not None else None)
        ctx.details["realtime_slcan_can_stats"] = s["stats"]
    except Exception as exc:
        figs.append(_unavailable("loop_tick_slcan_rt_cpu_median_us", "us", f"{type(exc).__name__}: {exc}"))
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
    return {"n": len(lat), "p50_ms": _pct(ms, 50), "p99_ms": _pct(ms, 99), "max_ms": float(ms.max()),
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


def _loop_lateness(ctx) -> list[Figure]:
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


# -- sim ------------------------------------------------------------------------------------
def bench_sim(ctx: BenchContext) -> list[Figure]:
    """`bfly sim` speed, `bfly run --backend sim` speed, lock-step fleet of 6."""
    from firmware_py.laws import LawConfig
    from gains.table import GainTable
    from tools.simulate import SimConfig, run_sim
    d = ctx.pick(20.0, 60.0)
    reps = ctx.pick(2, 3)
    ctx.say(f"sim: bfly sim (run_sim) h0 = 15 s, {d:g} s at 500 Hz, {reps} runs")
    runs = [run_sim(GainTable.default(), LawConfig(), SimConfig(h0_s=15.0, duration_s=d)).metrics
            for _ in range(reps)]
    speeds = sorted(r["speed_x_realtime"] for r in runs)
    m = runs[0]
    ctx.details["run_sim"] = {k: m[k] for k in ("wall_s", "t_converge_s", "diverged")}
    ctx.details["run_sim"]["speeds_x_realtime"] = speeds
    note = (f"{d:g} s simulated, diverged={m['diverged']}; best of {reps} identical runs "
            f"(timeit's rule: the least wall time is the code's, the rest is host noise; "
            f"all: {', '.join(f'{v:.1f}' for v in speeds)})")
    figs = [Figure("sim_speed_x_realtime", speeds[-1], "x", (">=", 50.0), note=note),
            Figure("sim_speed_x_realtime_worst", speeds[0], "x", note=f"slowest of the {reps} runs")]
    dr = ctx.pick(4.0, 20.0)
    ctx.say(f"sim: bfly run --backend sim (CAN frames + rendered images), {dr:g} s simulated")
    r = cached_lockstep_run(ctx, "render", dr)
    figs.append(Figure("run_sim_backend_speed_x_realtime", r["speed_x_realtime"], "x",
                       baseline="sim_speed_x_realtime",
                       note="ControlLoop wall time; " + _run_note(r)))
    figs += _fleet_speed(ctx, m["speed_x_realtime"])
    return figs


def _fleet_speed(ctx, single_speed: float) -> list[Figure]:
    d = ctx.pick(5.0, 20.0)
    ctx.say(f"sim: lock-step fleet of 6 robots, {d:g} s simulated")
    try:
        from tools.fleet_sim import bench_lockstep
    except Exception as exc:
        return [_unavailable("fleet6_speed_x_realtime", "x", f"tools.fleet_sim.bench_lockstep: "
                                                           f"{type(exc).__name__}: {exc}")]
    try:
        b = bench_lockstep(robots=6, sim_seconds=d)
    except Exception as exc:
        ctx.details["fleet_error"] = traceback.format_exc()
        return [_unavailable("fleet6_speed_x_realtime", "x", f"bench_lockstep failed: {type(exc).__name__}: {exc}")]
    ctx.details["fleet_lockstep"] = b
    note = f"6 robots, {d:g} s simulated, diverged={b.get('diverged')}"
    return [Figure("fleet6_speed_x_realtime", b["speed_x_realtime"], "x", note=note),
            Figure("fleet6_robot_speed_x_realtime", 6 * b["speed_x_realtime"], "x",
                   baseline="sim_speed_x_realtime", note="robot-seconds per wall second; " + note)]


# -- vision ---------------------------------------------------------------------------------
def bench_vision(ctx: BenchContext) -> list[Figure]:
    """Tracker speed/latency/accuracy on rendered frames; closed-loop varphi error."""
    from tools.bench_vision import bench_vision as vb
    ctx.say(f"vision: tracker on rendered frames ({'quick' if ctx.quick else 'full'})")
    v = vb(ctx.quick)
    ctx.details["bench_vision"] = v
    figs = [
        Figure("tracker_fps_640x480", v["tracker_fps_640x480"], "fps", (">=", 500.0), note="ROI tracking, 1 thread"),
        Figure("tracker_fps_1280x720", v["tracker_fps_1280x720"], "fps", baseline="tracker_fps_640x480"),
        Figure("tracker_fps_fullframe_640x480", v["tracker_fps_fullframe_640x480"], "fps",
               baseline="tracker_fps_640x480", note="every frame a full search (ratio: full / ROI)"),
        Figure("tracker_fps_fullframe_1280x720", v["tracker_fps_fullframe_1280x720"], "fps",
               baseline="tracker_fps_1280x720"),
        Figure("tracker_latency_ms", v["tracker_latency_ms"], "ms", note="640x480 mean"),
        Figure("tracker_latency_p99_ms", v["tracker_latency_p99_ms"], "ms", note="640x480"),
        Figure("varphi_rms_deg", v["varphi_rms_deg"], "deg", ("<=", 0.5),
               note=f"orbit-like motion, {v['accuracy_run_s']:g} s rendered at 60 fps"),
        Figure("varphi_max_err_deg", v["varphi_max_err_deg"], "deg"),
        Figure("ball_found_fraction", v["ball_found_fraction"], ""),
    ]
    d = ctx.pick(4.0, 20.0)
    ctx.say(f"vision: closed-loop varphi error (bfly run --backend sim, render), {d:g} s")
    r = cached_lockstep_run(ctx, "render", d)
    e = np.degrees(r["varphi_err_rad"])
    if e.size == 0:
        figs.append(_unavailable("closed_loop_varphi_rms_deg", "deg", "no ball sample used; " + _run_note(r)))
    else:
        note = f"{e.size} camera samples used by the loop vs the plant's varphi at exposure; " + _run_note(r)
        figs += [Figure("closed_loop_varphi_rms_deg", float(np.sqrt(np.mean(e ** 2))), "deg",
                        baseline="varphi_rms_deg", note=note),
                 Figure("closed_loop_varphi_max_err_deg", float(np.max(np.abs(e))), "deg", note=note)]
    return figs


# -- fleet ----------------------------------------------------------------------------------
def bench_fleet(ctx: BenchContext) -> list[Figure]:
    """Publish-to-use age of self-times over Zenoh on loopback."""
    from firmware_py.fleet_zenoh import measure_age
    n = ctx.pick(120, 600)
    ctx.say(f"fleet: Zenoh self-time age on 127.0.0.1, {n} messages at 60 Hz")
    try:
        m = measure_age(n_messages=n)
    except Exception as exc:
        return [_unavailable("fleet_use_age_median_ms", "ms", f"{type(exc).__name__}: {exc}")]
    ctx.details["measure_age"] = m
    note = f"{m['used']} of {m['sent']} messages used; receiver ticks at {m['loop_rate_hz']:g} Hz in the same loop"
    figs = []
    for key, label in (("use", "publish-to-use"), ("transport", "publish-to-receive")):
        s = m[key]
        if not s["n"]:
            figs.append(_unavailable(f"fleet_{key}_age_median_ms", "ms", "no message received"))
            continue
        figs += [Figure(f"fleet_{key}_age_median_ms", s["median_s"] * 1e3, "ms",
                        baseline="fleet_transport_age_median_ms" if key == "use" else None,
                        note=f"{label}; {note}"),
                 Figure(f"fleet_{key}_age_p99_ms", s["p99_s"] * 1e3, "ms", note=f"{label}; {note}")]
    return figs


def bench_monitor(ctx: BenchContext) -> list[Figure]:
    """`bfly monitor --file` of 10 minutes at 500 Hz (tools.bench_monitor)."""
    from tools.bench_monitor import bench_monitor as run
    return run(ctx)


SECTION_FUNCS = {"gains": bench_gains, "control": bench_control, "sim": bench_sim,
                 "vision": bench_vision, "fleet": bench_fleet, "monitor": bench_monitor}
