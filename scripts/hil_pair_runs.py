"""Repeat the README's hardware-in-the-loop pair exactly as printed and print each outcome.

    .venv/bin/python scripts/hil_pair_runs.py [N] [--duration 60] [--bfly PATH]

Each run starts `bfly sim-robot --can-interface slcan --listen 127.0.0.1:PORT` and, once it
prints SIM_ROBOT_READY, `bfly run --backend can --can-interface slcan --can-channel
socket://127.0.0.1:PORT --ball udp --h0 2 --duration 60` (the README's pair with the
issue's --h0 and --duration; no other option: the telemetry goes to the
run's default, out/run/telemetry.csv, in a fresh work directory per run, kept and printed),
then SIGTERMs the sim-robot. One line per run: the run's exit code, the real time both
processes chose and the encoder watchdog (their start-up lines), its stop reason, final
|h| and the loop lateness p99 / max from the telemetry, the sim-robot's exit code, the
1-minute load average before and after. The last line counts the runs that ran through
(exit code 0). PORT is a free loopback port; the ball goes over the commands' default UDP
ports (47001/47002), so run one at a time; if another process on the host holds them, the
one substitution made is a free port pair for the ball (`--ball-send` / `--ball-listen`,
said in the run's line).
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time

import numpy as np


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _udp_free(port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def _ball_ports() -> tuple[list[str], list[str], str]:
    """(sim-robot options, run options, note): none if 47001/47002 are free, else a free
    pair P, P + 1 for the ball (the only change to the printed commands)."""
    if _udp_free(47001) and _udp_free(47002):
        return [], [], ""
    for port in range(47101, 47900, 2):
        if _udp_free(port) and _udp_free(port + 1):
            return ([f"--ball-send=127.0.0.1:{port}"], [f"--ball-listen=127.0.0.1:{port}"],
                    f"ball on UDP {port}/{port + 1} (47001/47002 taken)")
    raise RuntimeError("no free UDP port pair for the ball")


def _load() -> float:
    return os.getloadavg()[0]


def _lateness(path: str) -> tuple[float | None, float | None]:
    """Loop lateness p99 / max in ms over the ACTIVE ticks of a telemetry file."""
    from firmware_py.telemetry import read_columns
    try:
        d = read_columns(path, ("state", "lateness_s"))
    except Exception:  # noqa: BLE001 - a missing or cut file: no numbers
        return None, None
    late = d["lateness_s"][d["state"] == 2]
    if late.size == 0:
        return None, None
    return float(np.percentile(late, 99) * 1e3), float(late.max() * 1e3)


def one_run(bfly: str, duration: float, wd: str) -> dict:
    port = _free_port()
    load0 = _load()
    ball_robot, ball_run, note = _ball_ports()
    robot = subprocess.Popen([bfly, "sim-robot", "--can-interface", "slcan", "--listen",
                              f"127.0.0.1:{port}", *ball_robot], cwd=wd, stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
    try:
        line = robot.stdout.readline()
        if not line.startswith("SIM_ROBOT_READY"):
            return {"rc": None, "why": f"sim-robot did not start: {robot.stderr.read()[-300:]}"}
        run = subprocess.run([bfly, "run", "--backend", "can", "--can-interface", "slcan",
                              "--can-channel", f"socket://127.0.0.1:{port}", "--ball", "udp", "--h0", "2",
                              "--duration", f"{duration:g}", *ball_run], cwd=wd, capture_output=True,
                             text=True, timeout=duration + 120)
    finally:
        robot.send_signal(signal.SIGTERM)
        try:
            _, robot_err = robot.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            robot.kill()
            _, robot_err = robot.communicate()
    out = {"rc": run.returncode, "robot_rc": robot.returncode, "load": (load0, _load()),
           "note": note}
    m = re.search(r"run: (encoder watchdog [^\n]*)", run.stderr)
    out["watchdog"] = m.group(1) if m else None
    m = re.search(r"run: ((?:not )?real time[^\n;]*)", run.stderr)
    out["rt"] = m.group(1) if m else "real time: as configured"
    m = re.search(r"bfly sim-robot: ((?:not )?real time[^\n(]*)", robot_err)
    out["robot_rt"] = m.group(1).strip() if m else None
    m = re.search(r"^stopped: (.*)$", run.stdout, re.M)
    out["why"] = m.group(1) if m else run.stderr.strip()[-300:]
    m = re.search(r"^final \|h\|\s+(\S+ s)", run.stdout, re.M)
    out["final_h"] = m.group(1) if m else None
    out["late_p99_ms"], out["late_max_ms"] = _lateness(os.path.join(wd, "out/run/telemetry.csv"))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("n", nargs="?", type=int, default=20)
    p.add_argument("--duration", type=float, default=60.0)
    p.add_argument("--bfly", default=shutil.which("bfly") or os.path.join(
        os.path.dirname(sys.executable), "bfly"))
    a = p.parse_args(argv)
    a.bfly = os.path.abspath(a.bfly) if os.sep in a.bfly else a.bfly
    ok = 0
    for i in range(a.n):
        wd = tempfile.mkdtemp(prefix=f"bfly_hil_pair_{i}_")
        t0 = time.monotonic()
        r = one_run(a.bfly, a.duration, wd)
        ok += r["rc"] == 0
        fmt = (lambda v: "-" if v is None else f"{v:.2f}")
        load = r.get("load", (float("nan"),) * 2)
        print(f"run {i + 1}: exit {r['rc']} in {time.monotonic() - t0:.0f} s; "
              f"run {r.get('rt')}, sim-robot {r.get('robot_rt')}; {r.get('watchdog')}; "
              f"{r['why']}; final |h| {r.get('final_h')}; lateness p99/max "
              f"{fmt(r.get('late_p99_ms'))}/{fmt(r.get('late_max_ms'))} ms; sim-robot exit "
              f"{r.get('robot_rc')}; load {load[0]:.2f} -> {load[1]:.2f}; {r.get('note') or 'as printed'}; "
              f"{wd}", flush=True)
    print(f"{ok} of {a.n} ran through (exit 0)")
    return 0 if ok == a.n else 1


if __name__ == "__main__":
    sys.exit(main())
