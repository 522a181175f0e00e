"""SIGTERM to commands with children, and fleet exit codes (issue 16, bugs 3 and 4).

Real processes: `bfly fleet` (process mode: one `bfly run` process per robot, Zenoh on loopback),
`bfly compare` (a spawn pool of workers), `bfly report` (in-process fleets, then a
pool). SIGTERM must stop the children promptly, write what was measured (or a clear
partial result) and exit 143.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from telemetry_wait import rows_flushed, wait_rows
from tools.fleet_runs import REPO

BFLY = [sys.executable, "-m", "tools.cli"]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:
            return fh.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


def _children(pid: int) -> set[int]:
    out = set()
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            out |= {int(c) for c in (task / "children").read_text().split()}
        except OSError:
            pass
    return out


def _wait_for(path: Path, text: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text():
            return
        time.sleep(0.1)
    raise AssertionError(f"{text!r} never appeared in {path}: {path.read_text() if path.exists() else ''}")


def test_waiting_for_rows_does_not_need_a_given_tick(tmp_path):
    """Issue 24 bug 12: a robot whose tick 40 was skipped never writes that row; the test
    above waited for it 60 s. Rows flushed are counted instead (a cut last line is not)."""
    path = tmp_path / "telemetry_0.csv"
    ticks = [0, 3] + list(range(7, 40)) + list(range(45, 70))
    path.write_text('# {"format": "bfly-telemetry"}\ntick,state\n'
                    + "".join(f"{k},2\n" for k in ticks) + "70,")
    assert "\n40," not in path.read_text()
    assert rows_flushed(path) == len(ticks) == 60
    t0 = time.monotonic()
    assert wait_rows(path, 50, 5.0) == 60 and time.monotonic() - t0 < 1.0
    assert wait_rows(tmp_path / "absent.csv", 1, 0.2) == 0


def _term_and_wait(p: subprocess.Popen, timeout_s: float) -> float:
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    p.wait(timeout=timeout_s)
    return time.monotonic() - t0


def test_sigterm_to_a_process_fleet_stops_its_robots_and_writes_the_partial_result(tmp_path):
    """Bug 3 (and 4: --workdir relative to the caller's directory). Before: the robots
    ran on to their planned end + 5 s, no JSON was written."""
    err = tmp_path / "err.txt"
    robots = 3
    with open(err, "w") as fe:
        # 0.3 s of initial spread: a small sync pull (a robot whose ball stalls under a large
        # one at its start is not what this test is about)
        p = subprocess.Popen(BFLY + ["fleet", "--robots", str(robots), "--duration", "40", "--spread", "0.3",
                                     "--workdir", "rel_wd", "--json", "fleet.json"],
                             cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=fe,
                             env=dict(os.environ, PYTHONPATH=str(REPO)))
    try:
        _wait_for(err, f"launched robot {robots - 1}", 90)
        for i in range(robots):                       # every loop running (50 rows flushed)
            # a number of rows, not the row of tick 40: a skipped tick has none (issue 24.12)
            wait_rows(tmp_path / "rel_wd" / f"telemetry_{i}.csv", 50, 60, alive=lambda: p.poll() is None)
            assert p.poll() is None and not (tmp_path / "rel_wd" / f"run_{i}.json").exists(), \
                f"robot {i} ended before the SIGTERM: {err.read_text()[-2000:]}"
        time.sleep(2.0)
        kids = _children(p.pid)
        assert len(kids) >= robots
        took = _term_and_wait(p, 15)
    finally:
        if p.poll() is None:
            p.kill()
    print(f"\n[signals] fleet of {robots}: exit {p.returncode} {took:.2f} s after SIGTERM")
    assert p.returncode == 143, err.read_text()
    assert took < 10.0
    assert not [k for k in kids if _alive(k)], "robot processes outlived the fleet"
    m = json.loads((tmp_path / "fleet.json").read_text())
    assert m["terminated_at_s"] is not None and m["terminated_at_s"] < 40
    assert m["failed_robots"] == {}
    # the robots wrote into tmp_path/rel_wd (not the repository) and stopped cleanly
    assert Path(m["workdir"]) == tmp_path / "rel_wd"
    assert all(code == 143 for code in m["exit_codes"].values()), m["exit_codes"]   # loop stop
    for i in range(robots):
        assert (tmp_path / "rel_wd" / f"run_{i}.json").exists()
    text = err.read_text()
    assert "Traceback" not in text
    assert "terminated (SIGTERM)" in text
    assert ("warning" in text) == (robots > (os.cpu_count() or 1))


def test_sigterm_to_compare_terminates_its_worker_pool(tmp_path):
    """Bug 3: the pool's workers were orphaned (BrokenPipe tracebacks, leaked semaphore)."""
    err = tmp_path / "err.txt"
    with open(err, "w") as fe:
        p = subprocess.Popen(BFLY + ["compare", "--quick", "--jobs", "2", "--out", "cmp"],
                             cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=fe,
                             env=dict(os.environ, PYTHONPATH=str(REPO)))
    try:
        _wait_for(err, "simulations on 2 processes", 90)
        deadline = time.monotonic() + 20
        while len(_children(p.pid)) < 2 and time.monotonic() < deadline:
            time.sleep(0.1)
        time.sleep(1.0)
        kids = _children(p.pid)
        took = _term_and_wait(p, 15)
    finally:
        if p.poll() is None:
            p.kill()
    time.sleep(1.0)
    print(f"\n[signals] compare: exit {p.returncode} {took:.2f} s after SIGTERM")
    assert p.returncode == 143
    assert took < 10.0
    assert not [k for k in kids if _alive(k)], "pool workers outlived compare"
    text = err.read_text()
    assert "Traceback" not in text and "BrokenPipe" not in text and "leaked" not in text, text


def test_sigterm_to_report_writes_a_partial_report(tmp_path):
    """Bug 3: report stops at once, exit 143, and says what it measured."""
    err = tmp_path / "err.txt"
    with open(err, "w") as fe:
        p = subprocess.Popen(BFLY + ["report", "--quick", "--out", "rep"], cwd=tmp_path,
                             stdout=subprocess.DEVNULL, stderr=fe,
                             env=dict(os.environ, PYTHONPATH=str(REPO)))
    try:
        _wait_for(err, "Figs. 3-4", 120)          # the first simulation is running
        time.sleep(1.0)
        took = _term_and_wait(p, 15)
    finally:
        if p.poll() is None:
            p.kill()
    print(f"\n[signals] report: exit {p.returncode} {took:.2f} s after SIGTERM")
    assert p.returncode == 143, err.read_text()
    assert took < 10.0                                # a loaded 2-core host stalls
    part = json.loads((tmp_path / "rep" / "report.partial.json").read_text())
    assert "SIGTERM" in part["terminated"] and "design" in part
    assert not (tmp_path / "rep" / "report.md").exists()
    assert "Traceback" not in err.read_text()


def test_a_fleet_whose_robot_failed_exits_non_zero(capsys):
    """Bug 4: a fleet exited 0 "diverged none" while its robots had exit status 1."""
    from tools.cmd_fleet import _exit_code
    from tools.fleet_runs import failed_robots
    events = {"stops": {}, "kills": {2: 3.0}}
    m = {"exit_codes": {"0": 143, "1": 1, "2": -9, "3": 0}, "diverged": {"0": None, "3": "ball off"},
         "terminated_at_s": None, "workdir": "/w"}
    m["failed_robots"] = failed_robots(m, events)
    assert failed_robots({"exit_codes": {"0": -15}}, {}) == {}    # SIGTERMed while starting
    assert m["failed_robots"] == {"1": "exit status 1", "3": "diverged: ball off"}
    assert _exit_code(m) == 3
    err = capsys.readouterr().err
    assert "robot 1 exit status 1 (see /w/robot_1.err)" in err
    ok = {"exit_codes": {"0": 143, "1": 0}, "diverged": {}, "terminated_at_s": None}
    ok["failed_robots"] = failed_robots(ok, {})
    assert _exit_code(ok) == 0
    lock = {"diverged": {"0": None, "1": "left the tube"}}             # lock-step metrics
    assert _exit_code(lock) == 3


@pytest.mark.parametrize("speed,text", [(0.004, "0.004x"), (52.31, "52.3x")])
def test_fleet_speed_is_printed_with_its_digits(speed, text):
    """A 64-robot lock-step fleet ran at 0.004x real time and was reported as "0.0x"."""
    from tools.cmd_fleet import format_metrics
    m = {"scheme": "average", "robots": 64, "duration_s": 1.0, "mode": "lock-step", "rate_hz": 500.0,
         "t_sync_after_launch_s": [], "spread_after_last_launch_s": None, "sync_threshold_s": 0.02,
         "final_spread_s": None, "rejected_messages": {"total": 0, "by_reason": {}},
         "diverged": {}, "speed_x_realtime": speed}
    assert f"speed                  {text} real time" in format_metrics(m)
