"""The paper's rig in the loop across processes: `bfly sim-robot --servo-listen
--tracker-listen` (the simulated servo box and ball tracker on loopback TCP) and
`bfly run --backend servo --ball tracker`, the loop paced by the box's state packets.

    .venv/bin/python scripts/servo_hil.py [--h0 15] [--duration 60] [--kill-after S]
        [--stale-periods 100] [--law sync|lqr|...] [--rt-priority P]

Prints one JSON object: the run's metrics (t_converge_s, final_abs_h, diverged, ...),
the tick timing from its telemetry (median / p99 / max spacing of the active ticks, ms,
and the rate they make), and with --kill-after: the simulated robot is SIGKILLed that
many seconds into the run, and `kill` says how many ticks the run started after the
kill, how long after it the run's last row came, that row's state and torque, and the
one line `bfly run` stopped with. Not part of the suite (a minute of wall clock on two
processes; tests/tools/test_servo_hil.py is the short version).

--stale-periods: `bfly run --encoder-stale-periods` (the box-silence watchdog, in box
periods). 3 is the loop's default and what a real-time lab PC holds; this VM stalls a
process 20-50 ms now and then, which a 3.3 ms watchdog rightly stops on, so the default
here is 100 (0.11 s). A killed robot is found by the closed connection, not by silence.
--rt-priority P: both processes at SCHED_FIFO (`bfly run --realtime --rt-priority P`,
`bfly sim-robot --rt-priority P-1`; needs the privilege), as on a lab PC: other work on
the host then does not stall the pair.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
BFLY = [sys.executable, "-m", "tools.cli"]


def _robot(duration: float, rt: list[str]):
    p = subprocess.Popen(BFLY + ["sim-robot", "--servo-listen", "127.0.0.1:0", "--tracker-listen",
                                 "127.0.0.1:0", "--ball-send", "127.0.0.1:9", "--ball-source",
                                 "127.0.0.1:0", "--duration", str(duration), *rt],
                         cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    line = p.stdout.readline()
    if not line.startswith("SIM_ROBOT_READY servo="):
        p.kill()
        raise SystemExit(f"sim-robot did not start: {line!r}")
    return p, dict(kv.split("=") for kv in line.split()[1:])


def _wait_rows(path: Path, n: int, timeout: float) -> None:
    t_end = time.monotonic() + timeout
    while time.monotonic() < t_end:
        try:
            if sum(1 for _ in open(path)) > n:
                return
        except OSError:
            pass
        time.sleep(0.05)


def _timing(tel: Path) -> dict:
    from firmware_py.lifecycle import LifecycleState
    from firmware_py.telemetry import read_columns
    t = read_columns(str(tel), ("t_start_s", "state", "torque_cmd_nm"))
    ts = t["t_start_s"][t["state"] == LifecycleState.ACTIVE]
    d = np.diff(ts) * 1e3
    return {"active_ticks": int(ts.size), "spacing_median_ms": round(float(np.median(d)), 4),
            "spacing_p99_ms": round(float(np.percentile(d, 99)), 3),
            "spacing_max_ms": round(float(d.max()), 2),
            "rate_hz": round(float((ts.size - 1) / (ts[-1] - ts[0])), 1),
            "last_state": LifecycleState(int(t["state"][-1])).name,
            "last_torque_nm": float(t["torque_cmd_nm"][-1]), "t_start_s": t["t_start_s"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--h0", type=float, default=15.0)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--kill-after", type=float, dest="kill_after")
    ap.add_argument("--stale-periods", default="100", dest="stale")
    ap.add_argument("--law", help="bfly run --law (default: bfly run's)")
    ap.add_argument("--rt-priority", type=int, dest="rt")
    a = ap.parse_args(argv)
    out = Path(tempfile.mkdtemp(prefix="servo_hil_"))
    robot, ports = _robot(a.duration + 30, ["--rt-priority", str(a.rt - 1)] if a.rt else [])
    cmd = BFLY + ["run", "--backend", "servo", "--servo-endpoint", f"127.0.0.1:{ports['servo']}",
                  "--ball", "tracker", "--tracker-endpoint", f"127.0.0.1:{ports['tracker']}",
                  *(["--law", a.law] if a.law else []), "--h0", str(a.h0), "--duration", str(a.duration), "--no-stream",
                  "--encoder-stale-periods", a.stale, "--quiet", "--json", str(out / "m.json"),
                  "--telemetry", str(out / "tel.csv"),
                  *(["--realtime", "--rt-priority", str(a.rt)] if a.rt else [])]
    run = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    t_kill = None
    try:
        if a.kill_after is not None:
            _wait_rows(out / "tel.csv", 1000, 40.0)
            time.sleep(a.kill_after)
            t_kill = time.monotonic()
            robot.kill()
        _, err = run.communicate(timeout=a.duration + 120)
    finally:
        for p in (run, robot):
            if p.poll() is None:
                p.kill()
            p.wait(timeout=10)
    m = json.loads((out / "m.json").read_text()) if (out / "m.json").exists() else {}
    timing = _timing(out / "tel.csv")
    ts = timing.pop("t_start_s")
    report = {"command": " ".join(cmd[2:]), "exit_code": run.returncode,
              "stop_lines": [ln for ln in err.splitlines() if ln.startswith("bfly run: stopped:")],
              "metrics": {k: m.get(k) for k in ("law", "h0", "rate_hz", "t_converge_s", "final_abs_h",
                                                "diverged", "max_abs_u", "saturated_fraction",
                                                "stop_reason")},
              "timing": timing, "telemetry": str(out / "tel.csv")}
    if t_kill is not None:
        after = ts[ts > t_kill]
        report["kill"] = {"ticks_started_after_kill": int(after.size),
                          "last_row_after_kill_ms": round(float(ts[-1] - t_kill) * 1e3, 2)}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
