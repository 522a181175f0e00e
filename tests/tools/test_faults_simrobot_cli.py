"""Rough edges of `bfly sim-robot` (issue 16), table-driven: each bad option exits 2 with
one line on stderr naming the option, no traceback, and nothing started (no socket
bound: the checks run before anything is built). Before: `--seed -1` was a traceback,
`--duration -5` / `nan` served forever, `--camera-rate 0` raised ZeroDivisionError in a
thread and exited 0, `--listen 0.0.0.0:...` complained about "ball UDP endpoints".
Also: a second controller on one simulated robot was told "Could not write to serial
device"; it now hears that the robot serves one controller at a time."""
from __future__ import annotations

import subprocess
import sys
import uuid

import can
import pytest

from hal.can_bus import CanBusConfig, CanLink
from sim_hal.slcan_server import SlcanServer
from tools.cli import main
from tools.fleet_runs import REPO

CASES = [
    (["--seed", "-1"], "--seed"),
    (["--duration", "-5"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--duration", "inf"], "--duration"),
    (["--camera-rate", "0"], "--camera-rate"),
    (["--camera-rate", "1e9"], "--camera-rate"),
    (["--delay", "nan"], "--delay"),
    (["--encoder-rate", "0"], "--encoder-rate"),
    (["--can-drop", "1.5"], "--can-drop"),
    (["--can-delay", "-1"], "--can-delay"),
    (["--can-silence-at", "nan"], "--can-silence-at"),
    (["--param-error", "5"], "--param-error"),
    (["--xi0", "nan,0,0"], "--xi0"),
    (["--xi0", "1e308,0,0"], "--xi0"),
    (["--listen", "0.0.0.0:7000"], "--listen"),
    (["--ball-source", "10.0.0.1:5"], "--ball-source"),
    (["--ball-send", "127.0.0.1:x"], "--ball-send"),
]


@pytest.mark.parametrize("argv,names", CASES, ids=[" ".join(c[0]) for c in CASES])
def test_bad_sim_robot_option_is_refused_in_one_line(argv, names, capsys):
    code = main(["sim-robot", "--ball-source", "127.0.0.1:0", *argv])
    out, err = capsys.readouterr()
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("bfly sim-robot: error: "), err
    assert names in lines[0] and "Traceback" not in err
    assert "SIM_ROBOT_READY" not in out
    if names == "--listen":
        assert "loopback" in err and "ball" not in err


def test_a_bad_option_in_a_real_process_exits_2_at_once():
    p = subprocess.run([sys.executable, "-m", "tools.cli", "sim-robot", "--duration", "nan"],
                       cwd=REPO, capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.strip().splitlines() == [
        "bfly sim-robot: error: --duration: the duration must be 0 (until a signal) or up "
        "to 1e7 s, got nan"]


def test_a_second_controller_is_told_the_robot_is_taken():
    bus = can.Bus(interface="virtual", channel=f"bfly-second-{uuid.uuid4().hex}")
    with SlcanServer(bus, owns_bus=True) as server:
        first = CanLink.open(CanBusConfig(interface="slcan", channel=server.url))
        try:
            # python-can writes its set-up commands as soon as the socket connects; the
            # server's hang-up must have arrived before them for the write to fail, so the
            # second controller waits 0.2 s after opening (under load the server's thread
            # was once later than the writes: the open succeeded on a closing socket)
            with pytest.raises(Exception) as info:
                CanLink.open(CanBusConfig(interface="slcan", channel=server.url,
                                          slcan_sleep_after_open_s=0.2)).close()
        finally:
            first.close()
    assert "serves one controller at a time" in str(info.value)
    assert "another controller" in str(info.value)


@pytest.mark.parametrize("argv,name", [(["--ball-from", "10.0.0.1:5"], "--ball-from"),
                                       (["--ball-listen", "127.0.0.1:x"], "--ball-listen")])
def test_bad_ball_endpoint_of_the_controller_is_refused_in_one_line(argv, name, tmp_path, capsys):
    tel = tmp_path / "tel.csv"
    code = main(["run", "--backend", "can", "--can-interface", "slcan", "--can-channel",
                 "socket://127.0.0.1:1", "--duration", "1", "--telemetry", str(tel), *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith(f"bfly run: error: {name}: ")
    assert not tel.exists()
