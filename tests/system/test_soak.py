"""The invariants soak: the whole sim stack in lock-step for a long time with random faults.

Stack: `test_faults_hal.run_stack` (real loop, controller, CAN driver + codec, simulated
drive and plant; the ball through the ideal delayed channel by default, or rendered images
+ the tracker with --camera render, which adds distractor discs), 500 Hz on a SimClock.
Random faults, seeded, all of a kind and size the robot must ride through (each alone is
a row of docs/faults.md):
1 % CAN loss throughout, 5 % loss windows, total CAN blackouts of 1-4 ms, 1 ms extra CAN
delay windows, corrupted encoder frames (NaN, inf, short, other node), camera
dropouts (<= 0.15 s), camera latency spikes (<= 0.12 s), false detections, 50 ms process
stalls before and inside ticks, wall-clock steps of +-1 h.

Invariants checked on every tick (the telemetry file, streamed; and online against the
simulated plant's ground truth):
- no non-finite torque is ever written; |torque| <= the limit;
- nu and tau never jump or miscount across wraps: nu moves by +-1 only when theta wraps,
  nu - floor(varphi_est / 2 pi) is constant, nu matches the plant's true period count
  (away from the wrap point), tau advances with time (no jump of a period);
- the telemetry covers every tick (rows = ticks run; tick numbers advance by 1 + the
  deadlines skipped by the stalls; the trailer counts them);
- memory is bounded (RSS and the size of every history the stack keeps);
- the run reaches its end (no fault here may stop it) and keeps its schedule.

Suite default: 60 simulated seconds (seeded). Longer:
    PYTHONPATH=tests python tests/system/test_soak.py --hours 1 [--seed N] [--camera render]
or BFLY_SOAK_S=3600 pytest tests/system/test_soak.py. The report prints the wall time.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import random
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_faults_hal import RATE_HZ, run_stack  # noqa: E402

from firmware_py.lifecycle import ExitCode, LifecycleState  # noqa: E402
from fault_injection import BusWindow, Corruption, WallClock  # noqa: E402

TWO_PI = 2.0 * math.pi
LIMIT_NM = 0.1
SUITE_S = float(os.environ.get("BFLY_SOAK_S", "60"))


# --------------------------------------------------------------------------- faults
def random_faults(duration_s: float, seed: int) -> dict:
    """Seeded random faults for a run of duration_s (keyword arguments of run_stack plus
    "wall_steps"). Camera faults sit in disjoint 3-s slots, CAN blackouts outside the
    loss windows, so no two of them add up to a gap the robot is meant to stop for."""
    rng = random.Random(seed)
    t_start = 3.0                                   # after arming and a first settling
    windows, corruptions, dropouts, spikes, outliers, in_tick, stalls, walls = ([] for _ in range(8))
    busy: list[tuple[float, float]] = []
    t = t_start
    while t < duration_s - 5.0:                     # 5 % loss windows, ~every 15 s
        d = rng.uniform(1.0, 4.0)
        windows.append(BusWindow(t, t + d, can_drop=0.05))
        busy.append((t - 0.01, t + d + 0.01))
        t += d + rng.expovariate(1 / 12.0)
    t = t_start
    while t < duration_s - 1.0:                     # 1-4 ms blackouts, ~every 5 s
        t += rng.expovariate(1 / 5.0)
        if not any(a <= t <= b for a, b in busy):
            windows.append(BusWindow(t, t + 0.001 * rng.randint(1, 4), can_drop=1.0))
    t = t_start
    while t < duration_s - 5.0:                     # 1 ms extra delay, ~every 30 s
        t += rng.expovariate(1 / 30.0)
        windows.append(BusWindow(t, t + rng.uniform(1.0, 5.0), can_delay_s=0.001))
    t = t_start
    # finite garbage ("huge", "long_dlc") is a known bug: one such frame stops the robot
    # (tests/system/test_faults_hal.py::test_absurd_encoder_velocity_is_refused_like_a_non_finite_one)
    kinds = ["nan", "inf", "short", "other_node"]
    while t < duration_s:                           # corrupted encoder frames, ~every 4 s
        t += rng.expovariate(1 / 4.0)
        corruptions.append(Corruption(t, "Get_Encoder_Estimates", rng.choice(kinds),
                                      rng.randint(1, 2)))
    for slot in range(int(t_start // 3.0) + 1, int(duration_s // 3.0) - 1):
        t0 = slot * 3.0 + rng.uniform(0.2, 2.0)
        kind = rng.choice(["dropout", "spike", "outliers", "outliers", "none"])
        if kind == "dropout":
            dropouts.append((t0, t0 + rng.uniform(0.02, 0.15)))
        elif kind == "spike":
            spikes.append((t0, t0 + rng.uniform(0.02, 0.3), rng.uniform(0.02, 0.12)))
        elif kind == "outliers":
            for j in range(rng.randint(1, 4)):
                outliers.append((t0 + 0.05 * j, rng.choice([-1, 1]) * rng.uniform(0.6, 2.5)))
    t = t_start + rng.uniform(0.0, 5.0)            # 50 ms stalls, ~every 10 s, alternating
    k = 0
    while t < duration_s - 1.0:
        (stalls if k % 2 == 0 else in_tick).append((t, 0.05))
        k += 1
        t += rng.expovariate(1 / 10.0)
    t = t_start + rng.uniform(0.0, 5.0)            # wall-clock steps, ~every 30 s
    while t < duration_s:
        walls.append((t, rng.choice([-3600.0, 3600.0])))
        t += rng.expovariate(1 / 30.0)
    return {"drive": {"can_drop": 0.01}, "windows": windows, "corruptions": corruptions,
            "ball_faults": {"dropouts_s": dropouts, "spikes_s": spikes, "outliers_s": outliers,
                            "in_tick_stalls_s": in_tick},
            "stalls_s": stalls, "wall_steps": walls}


def random_distractors(duration_s: float, seed: int) -> tuple:
    """Rendered camera only: bright discs (reflections) inside the rim for 0.1-0.5 s,
    about every 10 s, at seeded positions in the robot's plane."""
    from sim_hal.camera import Distractor
    rng = random.Random(seed + 7)
    out, t = [], 3.0
    while t < duration_s - 1.0:
        t += rng.expovariate(1 / 10.0)
        a, r = rng.uniform(0, TWO_PI), rng.uniform(0.0, 0.035)
        out.append(Distractor(r * math.cos(a), r * math.sin(a) - 0.02, level=250.0,
                              t_on_s=t, t_off_s=t + rng.uniform(0.1, 0.5)))
    return tuple(out)


# --------------------------------------------------------------------------- online checks
def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


class TruthChecker:
    """A Controller-protocol wrapper around the real controller: after every step it
    compares the period count with the plant's true one, and every `sample_s` it records
    the process RSS and the size of every history the stack keeps (O(1) memory itself)."""

    SAMPLE_S = 10.0

    def __init__(self, ctl, objs: dict) -> None:
        self.ctl, self.objs = ctl, objs
        self.telemetry_fields = ctl.telemetry_fields
        self.offset: int | None = None
        self.miscounts = 0
        self.checked = 0
        self.max_phase_error_rad = 0.0
        self.rss: list[tuple[float, int]] = []
        self.sizes_max: dict[str, int] = {}
        self._next_sample = 0.0

    def ready(self, t, enc, ball):
        self._sample(t)
        return self.ctl.ready(t, enc, ball)

    def step(self, t, enc, ball):
        out = self.ctl.step(t, enc, ball)
        x_true = self.objs["plant"].x[1]
        est = self.ctl.estimator.x
        if est is not None:
            self.max_phase_error_rad = max(self.max_phase_error_rad, abs(est[1] - x_true))
        th = x_true % TWO_PI
        if 0.3 < th < TWO_PI - 0.3:            # away from the wrap point
            d = self.ctl.tracker.counter.nu - math.floor(x_true / TWO_PI)
            if self.offset is None:
                self.offset = d
            self.checked += 1
            self.miscounts += d != self.offset
        self._sample(t)
        return out

    def _sample(self, t: float) -> None:
        if t < self._next_sample:
            return
        self._next_sample = t + self.SAMPLE_S
        self.rss.append((t, _rss_bytes()))
        o = self.objs
        sizes = {"estimator_history": len(self.ctl.estimator._hist),
                 "encoder_history": len(self.ctl._enc_hist),
                 "plant_history": len(o["plant"].hist),
                 "drive_events": len(o["motor"].drive._events) if o["motor"].drive else 0,
                 "rtt_samples": len(o["motor"]._rtt),
                 "ball_queue": len(o["ball"]._queue)}
        for k, v in sizes.items():
            self.sizes_max[k] = max(self.sizes_max.get(k, 0), v)


# --------------------------------------------------------------------------- the stream check
def check_telemetry_stream(path: Path) -> dict:
    """Stream a telemetry file once; returns counts and worst cases of the invariants."""
    cols = ("tick", "state", "t_deadline_s", "t_start_s", "skipped", "torque_request_nm",
            "torque_cmd_nm", "theta", "nu", "tau", "est_varphi", "h")
    out = {"rows": 0, "active_rows": 0, "nonfinite_cmd": 0, "over_limit": 0,
           "tick_gaps": 0, "deadline_off_grid": 0, "nu_bad_steps": 0, "nu_varphi_offsets": set(),
           "wraps_up": 0, "wraps_down": 0, "tau_max_jump_s": 0.0, "tau_min_step_s": math.inf,
           "max_abs_h_last_10pct_s": 0.0, "trailer": None, "truncated_lines": 0}
    prev = None
    idx = None
    n_active = 0
    h_tail = []
    with open(path, encoding="ascii") as fh:
        for line in fh:
            if line.startswith("#"):
                if '"trailer"' in line:
                    out["trailer"] = json.loads(line[1:])["trailer"]
                continue
            if idx is None:
                names = line.rstrip("\n").split(",")
                idx = [names.index(c) for c in cols]
                continue
            if not line.endswith("\n"):
                out["truncated_lines"] += 1
                continue
            f = line.split(",")
            tick, state, tdl, tst, skipped, req, cmd, theta, nu, tau, ph, h = (
                float(f[i]) for i in idx)
            out["rows"] += 1
            if not math.isfinite(cmd):
                out["nonfinite_cmd"] += 1
            elif abs(cmd) > LIMIT_NM:
                out["over_limit"] += 1
            if abs(tdl - tick / RATE_HZ) > 1e-9 * max(1.0, tdl):
                out["deadline_off_grid"] += 1
            if prev is not None and tick != prev[0] + 1 + skipped:
                out["tick_gaps"] += 1
            if state == LifecycleState.ACTIVE:
                n_active += 1
                out["nu_varphi_offsets"].add(int(nu) - math.floor(ph / TWO_PI))
                if prev is not None and prev[1] == LifecycleState.ACTIVE:
                    dnu = nu - prev[2]
                    dth = theta - prev[3]
                    want = 1 if dth < -math.pi else -1 if dth > math.pi else 0
                    out["wraps_up"] += want == 1
                    out["wraps_down"] += want == -1
                    if dnu != want or nu != int(nu):
                        out["nu_bad_steps"] += 1
                    dtau = tau - prev[4]
                    dt = tst - prev[5]
                    out["tau_max_jump_s"] = max(out["tau_max_jump_s"], abs(dtau - dt))
                    out["tau_min_step_s"] = min(out["tau_min_step_s"], dtau)
                h_tail.append((tst, h))
                if len(h_tail) > 4096:
                    h_tail = h_tail[-2048:]
            prev = (tick, state, nu, theta, tau, tst)
    out["active_rows"] = n_active
    out["nu_varphi_offsets"] = sorted(out["nu_varphi_offsets"])
    if h_tail:
        t_end = h_tail[-1][0]
        out["h_tail"] = [(t, h) for t, h in h_tail if t >= t_end - 4.0]
        out["max_abs_h_last_10pct_s"] = max(abs(h) for _, h in out["h_tail"])
        del out["h_tail"]
    return out


# --------------------------------------------------------------------------- the soak
def soak(duration_s: float, tel_path: Path, seed: int = 1, camera: str = "ideal") -> dict:
    """Run the soak; returns the report (see `check`)."""
    faults = random_faults(duration_s, seed)
    wall_steps = faults.pop("wall_steps")
    if camera == "render":
        faults["scene"] = {"distractors": random_distractors(duration_s, seed)}
    checker = {}

    def wrap(ctl):
        checker["c"] = TruthChecker(ctl, objs)
        return checker["c"]

    objs = {}

    def grab(o):                      # run_stack hands its objects to listeners
        objs.update(o)
        return lambda t_from, t_to: None

    t0 = time.perf_counter()
    with WallClock() as wall:
        def stepper(o):
            pending = list(wall_steps)

            def listener(t_from, t_to):
                while pending and pending[0][0] <= t_to:
                    wall.step(pending.pop(0)[1])
            return listener
        run = run_stack(tel_path, h0_s=0.5, duration_s=duration_s, seed=seed, camera=camera,
                        listeners=[grab, stepper], controller_wrapper=wrap, read_back=False,
                        flush_every_rows=500, **faults)
    wall_s = time.perf_counter() - t0
    t1 = time.perf_counter()
    stream = check_telemetry_stream(tel_path)
    c = checker["c"]
    rss = c.rss
    warm = [b for t, b in rss if t >= min(60.0, duration_s / 4)]
    report = {
        "duration_s": duration_s, "seed": seed, "camera": camera,
        "wall_s": round(wall_s, 1), "speed_x_realtime": round(duration_s / wall_s, 2),
        "check_wall_s": round(time.perf_counter() - t1, 1),
        "exit_code": int(run.result.exit_code), "stop_reason": run.result.stop_reason,
        "n_ticks": run.result.n_ticks, "timing": run.result.timing.as_ms(),
        "stream": stream,
        "truth": {"checked_ticks": c.checked, "miscounts": c.miscounts,
                  "max_phase_error_rad": c.max_phase_error_rad},
        "memory": {"rss_first_mb": rss[0][1] / 2**20, "rss_last_mb": rss[-1][1] / 2**20,
                   "rss_growth_after_warmup_mb": (max(warm) - warm[0]) / 2**20 if warm else None,
                   "history_sizes_max": c.sizes_max},
        "faults": {"loss_windows": sum(w.can_drop == 0.05 for w in faults["windows"]),
                   "blackouts": sum(w.can_drop == 1.0 for w in faults["windows"]),
                   "delay_windows": sum(w.can_delay_s > 0 for w in faults["windows"]),
                   "corrupted_frames": len(run.extra["corruptor"].log),
                   "dropouts": len(faults["ball_faults"]["dropouts_s"]),
                   "latency_spikes": run.ball.delayed,
                   "false_detections": run.ball.outliers_sent,
                   "stalls_before_tick": len(run.clock.stalled),
                   "stalls_in_tick": round(run.ball.stalled_s / 0.05),
                   "wall_clock_steps": len(wall.steps),
                   "distractors": len(faults.get("scene", {}).get("distractors", ()))},
        "counters": {"driver_decode_errors": run.driver_stats["decode_errors"],
                     "driver_other_node": run.driver_stats["frames_other_node"],
                     "drive_dropped_tx": run.drive_stats["dropped_tx"],
                     "drive_dropped_rx": run.drive_stats["dropped_rx"],
                     "estimator_rejected": run.ctl.estimator.rejected,
                     "ball_dropped": run.ball.dropped},
    }
    return report


def assert_invariants(rep: dict) -> None:
    s, tr, mem = rep["stream"], rep["truth"], rep["memory"]
    assert rep["exit_code"] == ExitCode.OK, rep["stop_reason"]
    # torque: finite, within the limit, on every tick
    assert s["nonfinite_cmd"] == 0 and s["over_limit"] == 0
    # telemetry covers every tick
    assert s["rows"] == rep["n_ticks"] == s["trailer"]["rows_written"] == s["trailer"]["n_ticks"]
    assert s["tick_gaps"] == 0 and s["deadline_off_grid"] == 0 and s["truncated_lines"] == 0
    assert rep["n_ticks"] + rep["timing"]["skipped_deadlines"] == round(rep["duration_s"] * RATE_HZ)
    # nu / tau: no miscount, no jump
    assert s["nu_bad_steps"] == 0 and len(s["nu_varphi_offsets"]) == 1
    assert s["wraps_up"] >= rep["duration_s"] / 5.0            # ~1 period per 4.77 s
    assert tr["miscounts"] == 0 and tr["checked_ticks"] > 0.8 * s["active_rows"]
    # a miscount would move tau by T = 4.77 s; a camera correction moves it by at most
    # ~0.23 s (gain 0.9 x gate 0.35 rad); measured: 9 ms (ideal, 1 h), 36 ms (render)
    assert s["tau_max_jump_s"] < 0.3 and s["tau_min_step_s"] > -0.3
    # memory: bounded histories, RSS flat after warm-up
    hs = mem["history_sizes_max"]
    assert hs["estimator_history"] <= 0.3 * RATE_HZ + 30 and hs["encoder_history"] <= 512
    assert hs["rtt_samples"] <= 1000 and hs["drive_events"] < 100 and hs["ball_queue"] < 100
    if mem["rss_growth_after_warmup_mb"] is not None:
        assert mem["rss_growth_after_warmup_mb"] < 30.0
    # the schedule is kept through all of it
    assert s["max_abs_h_last_10pct_s"] < 0.05
    # the faults happened
    f = rep["faults"]
    assert f["corrupted_frames"] > 0 and f["false_detections"] > 0 and f["blackouts"] > 0
    assert f["stalls_before_tick"] + f["stalls_in_tick"] > 0 and f["wall_clock_steps"] > 0


def test_soak_with_random_faults(tmp_path, record_property):
    rep = soak(SUITE_S, tmp_path / "soak.csv", seed=1)
    print("\n[soak]", json.dumps({k: rep[k] for k in ("duration_s", "wall_s", "speed_x_realtime",
                                                     "faults", "truth", "memory")}, default=str))
    for k in ("wall_s", "speed_x_realtime"):
        record_property(k, rep[k])
    assert_invariants(rep)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="tests/system/test_soak.py", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--hours", type=float, default=None, help="simulated hours")
    p.add_argument("--seconds", type=float, default=None, help="simulated seconds")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--camera", choices=["ideal", "render"], default="ideal")
    p.add_argument("--telemetry", default="", help="keep the telemetry here (default: temp, deleted)")
    args = p.parse_args(argv)
    duration = args.seconds if args.seconds else (args.hours or 1.0) * 3600.0
    import tempfile
    with tempfile.TemporaryDirectory() as d:
        path = Path(args.telemetry) if args.telemetry else Path(d) / "soak.csv"
        rep = soak(duration, path, args.seed, args.camera)
        try:
            assert_invariants(rep)
            rep["invariants"] = "all hold"
        except AssertionError as exc:
            rep["invariants"] = f"VIOLATED: {exc}"
        print(json.dumps(rep, indent=1, default=str))
    return 0 if rep["invariants"] == "all hold" else 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
