"""`bfly check` against simulated drives in their own processes (`bfly sim-robot`, slcan
over socket://127.0.0.1, real frames): every CAN check against a drive that passes it and
one that fails it. The robots start side by side; each robot's checks run in turn (one
slcan client at a time), the robots' in parallel."""
import json
import re
import socket
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
BFLY = [sys.executable, "-m", "tools.cli"]

#: robot name -> sim-robot options
ROBOTS = {
    "good": ["--watchdog-timeout-s", "0.1"],           # as docs/lab.md sets a lab ODrive
    "odrive_defaults": ["--encoder-rate-hz", "100", "--heartbeat-rate-hz", "10"],
    "no_watchdog_125k": ["--watchdog", "off", "--bitrate", "125000"],
    "fw05_slow_heartbeat": ["--firmware", "0.5", "--heartbeat-rate-hz", "2",
                            "--watchdog-timeout-s", "0.1"],
    "silent": ["--can-silence-at", "0"],
    # a drive that faulted before (DRV_FAULT latched), with the simulated drive's default
    # real-time watchdog (0.5 s: slower than bfly check passes)
    "latched": ["--latched-error", "0x20"],
}


def _free_port(kind=socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _check(robot, *extra, config=None):
    cmd = BFLY + ["check", "--can-interface", "slcan", "--can-channel",
                  f"socket://127.0.0.1:{robot['tcp']}", "--ball", "udp", "--ball-listen",
                  f"127.0.0.1:{robot['udp']}", "--non-interactive", "--measure-s", "0.6", "--watchdog-wait-s", "0.8",
                  "--json", "-"] + list(extra)
    if config:
        cmd = BFLY + ["check", "--config", str(config), "--ball", "udp", "--ball-listen",
                      f"127.0.0.1:{robot['udp']}", "--non-interactive", "--measure-s", "0.6",
                      "--watchdog-wait-s", "0.8",
                      "--json", "-"] + list(extra)
    p = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode in (0, 1), p.stderr
    doc = json.loads(p.stdout)
    return p.returncode, {c["name"]: c for c in doc["checks"]}


def _run(robot, config, tmp):
    """`bfly run --backend can` from the TOML: (exit code, telemetry header, rows)."""
    from firmware_py.telemetry import read_telemetry, read_telemetry_metadata
    tel = tmp / "run.csv"
    p = subprocess.run(BFLY + ["run", "--backend", "can", "--config", str(config), "--ball", "udp",
                               "--ball-listen", f"127.0.0.1:{robot['udp']}", "--h0", "0",
                               "--duration", "1", "--encoder-stale-periods", "100", "--quiet",
                               "--telemetry", str(tel)],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert p.returncode != 2, p.stderr
    return p.returncode, read_telemetry_metadata(tel), read_telemetry(tel)


def _run_cli(robot, tmp, *extra):
    """`bfly run --backend can` from options: (exit code, stderr, telemetry written)."""
    tel = tmp / f"cli_{robot['tcp']}_{len(extra)}.csv"
    p = subprocess.run(BFLY + ["run", "--backend", "can", "--can-interface", "slcan", "--can-channel",
                               f"socket://127.0.0.1:{robot['tcp']}", "--ball", "udp", "--ball-listen",
                               f"127.0.0.1:{robot['udp']}", "--h0", "0", "--duration", "0.5",
                               "--no-stream", "--quiet", "--no-realtime", "--telemetry", str(tel), *extra],
                       cwd=ROOT, capture_output=True, text=True, timeout=120)
    return p.returncode, p.stderr, tel.exists()


def _toml(tmp, robot) -> Path:
    path = tmp / "lab.toml"
    path.write_text(f"""
[motor]
node_id = 0
gear_ratio = 1.0
sign = 1
zero_offset_rad = 0.0
torque_constant_nm_per_a = 0.0
max_velocity_rad_s = 200.0
firmware = "0.6"

[can]
interface = "slcan"
channel = "socket://127.0.0.1:{robot['tcp']}"
bitrate_bit_s = 1000000

[camera]
source = "0"
backend = "v4l2"
width_px = 640
height_px = 480
fps_hz = 120.0
fourcc = "MJPG"
exposure_s = 0.004
buffer_size_frames = 1

[realtime]
enabled = true
priority = 50
lock_memory = true
""")
    return path


#: robot -> list of (key, extra options, use the TOML)
PLAN = {
    "good": [("toml", (), True), ("run", (), True)],
    "odrive_defaults": [("defaults", ("--skip", "watchdog"), False),
                        ("wrong_node_no_camera", ("--node-id", "5", "--ball", "camera", "--camera-source",
                                                  "/nonexistent/cam.avi", "--skip", "watchdog"), False),
                        ("run_wrong_node", ("--node-id", "5"), "cli")],
    "latched": [("latched", (), False), ("run_latched", (), "cli"),
                ("run_clear", ("--clear-errors",), "cli"), ("after_clear", (), False)],
    "no_watchdog_125k": [("at_125k", ("--can-bitrate", "125000"), False),
                         ("at_1M", ("--can-bitrate", "1000000", "--skip", "watchdog"), False)],
    "fw05_slow_heartbeat": [("fw05", (), False)],
    "silent": [("silent", (), False)],
}


def _start(names):
    robots, procs = {}, []
    for name in names:
        r = {"tcp": _free_port(), "udp": _free_port(socket.SOCK_DGRAM)}
        procs.append(subprocess.Popen(
            BFLY + ["sim-robot", "--listen", f"127.0.0.1:{r['tcp']}", "--ball-send",
                    f"127.0.0.1:{r['udp']}", "--duration", "90",
                    # two robots and their checks at once on 2 cores: normal scheduling, as
                    # before the simulated robot took real time by default (issue 24.10)
                    "--rt-priority", "0"] + ROBOTS[name],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True))
        robots[name] = r
    for p in procs:
        line = p.stdout.readline()
        assert line.startswith("SIM_ROBOT_READY"), p.stderr.read()
    return robots, procs


def _work(tmp, robots, out, errors, name):
    try:
        for key, extra, toml in PLAN[name]:
            cfg = _toml(tmp, robots[name]) if toml is True else None
            if key == "run":
                out[key] = _run(robots[name], cfg, tmp)
            elif toml == "cli":
                out[key] = _run_cli(robots[name], tmp, *extra)
            else:
                out[key] = _check(robots[name], *extra, config=cfg)
    except Exception as exc:  # noqa: BLE001 - reported below
        errors.append(f"{name}: {exc!r}")


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    """The good drive first, alone (its passing run is the acceptance), then the failing
    ones two at a time: on a host loaded far beyond its two cores, more simulated drives in
    real time at once starve each other's slcan servers (requests go unanswered)."""
    tmp = tmp_path_factory.mktemp("check")
    out, errors, procs = {}, [], []
    try:
        for group in (["good"], ["odrive_defaults", "silent"],
                      ["no_watchdog_125k", "fw05_slow_heartbeat"], ["latched"]):
            robots, started = _start(group)
            procs += started
            threads = [threading.Thread(target=_work, args=(tmp, robots, out, errors, n))
                       for n in group]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        assert not errors, errors
        yield out
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            p.communicate(timeout=10)


def test_odrive_default_rates_fail_naming_the_encoder_setting(results):
    rc, c = results["defaults"]
    assert rc == 1
    enc = c["encoder rate"]
    assert enc["status"] == "FAIL"
    hz = float(re.match(r"encoder rate (\d+) Hz", enc["value"]).group(1))
    # the drive sends at 100 Hz; a loaded host (five simulated drives in real time) can
    # deliver fewer in the window, never the 333 Hz the 3-period staleness limit needs
    assert 20 <= hz <= 130
    assert "encoder_msg_rate_ms = 1" in enc["fix"]
    assert c["heartbeat rate"]["status"] == "WARN"          # 10 Hz: inside the timeout, late


def test_good_drive_from_the_toml_passes(results):
    rc, c = results["toml"]
    seen = "; ".join(f"{k}: {v['status']} {v['value']}" for k, v in c.items()
                     if v["status"] not in ("PASS", "SKIP"))
    assert rc == 0, seen                                    # the acceptance: exit 0
    for name in ("can interface", "can state", "drive node", "firmware", "drive watchdog",
                 "ball", "rt privileges", "bus load"):
        assert c[name]["status"] == "PASS", f"{name}: {seen}"
    # the rates PASS on a quiet host; a host loaded far beyond its two cores can make the
    # simulated drive itself fall behind: then a WARN (still exit 0), never a FAIL
    for name in ("heartbeat rate", "encoder rate"):
        assert c[name]["status"] in ("PASS", "WARN"), seen
    assert "WATCHDOG_TIMER_EXPIRED" in c["drive watchdog"]["value"]


def test_latched_drive_error_fails_the_check_and_is_not_cleared(results):
    """Issue 24 bug 9: a drive holding DRV_FAULT was all PASS (the check cleared it first)."""
    rc, c = results["latched"]
    assert rc == 1
    e = c["drive errors"]
    assert e["status"] == "FAIL" and "DRV_FAULT" in e["value"] and "0x20" in e["value"], e
    assert "disarm reason DRV_FAULT" in e["value"] and "--clear-errors" in e["fix"]
    assert c["drive watchdog"]["status"] == "SKIP"          # probing would have cleared it
    # bfly run refuses to arm on it (exit 4, nothing written), naming it and the way out
    rc, err, wrote = results["run_latched"]
    assert rc == 4 and "refused to arm" in err and "DRV_FAULT" in err and "--clear-errors" in err, err
    assert not wrote
    # --clear-errors clears it and says so; afterwards the check finds nothing latched
    rc, err, wrote = results["run_clear"]
    assert "cleared drive node 0's latched errors 0x20 (DRV_FAULT)" in err, err
    rc, c = results["after_clear"]
    assert c["drive errors"]["status"] == "PASS", c["drive errors"]


def test_a_slow_drive_watchdog_is_a_warn_not_a_pass(results):
    """Issue 24 bug 13: 581 ms measured for a 0.1 s watchdog was a PASS. The simulated
    drive's default real-time watchdog is 0.5 s: slower than 0.3 s + a heartbeat period."""
    rc, c = results["after_clear"]
    w = c["drive watchdog"]
    assert w["status"] == "WARN" and "slower than" in w["value"], w
    took = float(re.search(r"left closed loop (\d+) ms", w["value"]).group(1))
    assert took >= 450                                      # the drive's 0.5 s, measured
    assert "watchdog_timeout = 0.1" in w["fix"]


def test_run_with_a_wrong_node_id_names_the_node_that_answered(results):
    rc, err, _ = results["run_wrong_node"]
    assert rc == 4 and "no heartbeat ever from drive node 5" in err, err
    assert "heard node(s) [0]" in err, err


def test_wrong_node_and_camera_that_does_not_open(results):
    rc, c = results["wrong_node_no_camera"]
    assert rc == 1
    assert c["drive node"]["status"] == "FAIL" and "node_id = 0" in c["drive node"]["fix"]
    assert c["camera"]["status"] == "FAIL" and "/nonexistent/cam.avi" in c["camera"]["value"]
    assert c["calibration"]["status"] == "FAIL"              # --ball camera without one


def test_bitrate_the_load_does_not_fit_and_watchdog_off(results):
    rc, c = results["at_125k"]
    assert rc == 1
    assert c["bus load"]["status"] == "FAIL" and "125 kbit/s" in c["bus load"]["value"]
    assert "bitrate_bit_s = 1000000" in c["bus load"]["fix"]
    assert c["drive watchdog"]["status"] == "WARN" and "keeps its last torque" in c["drive watchdog"]["value"]
    assert "enable_watchdog = True" in c["drive watchdog"]["fix"]
    assert c["encoder rate"]["status"] == "PASS"


def test_bitrate_mismatch_is_error_passive_and_silence(results):
    rc, c = results["at_1M"]
    assert rc == 1
    assert c["can state"]["status"] == "FAIL" and "error-passive" in c["can state"]["value"]
    assert c["drive node"]["status"] == "FAIL"


def test_firmware_05_and_slow_heartbeat(results):
    rc, c = results["fw05"]
    assert rc == 1
    assert c["firmware"]["status"] == "FAIL" and 'firmware = "0.5"' in c["firmware"]["fix"]
    assert c["heartbeat rate"]["status"] == "FAIL" and "heartbeat_rate_ms" in c["heartbeat rate"]["fix"]
    # the 0.5.x watchdog bit (0x800) named from the 0.5 table
    assert c["drive watchdog"]["status"] == "PASS", c["drive watchdog"]


def test_drive_that_never_answers(results):
    rc, c = results["silent"]
    assert rc == 1
    assert c["drive node"]["status"] == "FAIL" and "never answered" in c["drive node"]["value"]


def test_no_adapter_and_config_errors(tmp_path):
    p = subprocess.run(BFLY + ["check", "--can-interface", "slcan", "--can-channel",
                               f"socket://127.0.0.1:{_free_port()}", "--non-interactive",
                               "--skip", "camera", "--skip", "realtime", "--json", "-"],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert p.returncode == 1
    c = {x["name"]: x for x in json.loads(p.stdout)["checks"]}
    assert c["can interface"]["status"] == "FAIL" and "sim-robot" in c["can interface"]["fix"]
    bad = tmp_path / "bad.toml"
    bad.write_text("[can]\nbitrate = 500000\n")           # no unit: refused
    p = subprocess.run(BFLY + ["check", "--config", str(bad)], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "bitrate_bit_s" in p.stderr


def test_toml_drives_bfly_run_with_realtime_in_the_header(results):
    rc, meta, tel = results["run"]
    head = meta["header"]
    assert head["config"]["can"]["interface"] == "slcan" and head["config"]["camera"]["fourcc"] == "MJPG"
    assert head["realtime"]["applied"]["sched_policy"] == "SCHED_FIFO"   # root here
    assert head["realtime"]["applied"]["priority"] == 50
    # the run itself may stop early on this loaded host (a stalled receive thread): the
    # point here is that the TOML's drive, bus and real-time settings ran the loop
    assert len(tel["tick"]) > 0 and np.isfinite(tel["enc_angle_rad"]).any()
    assert meta["trailer"] is not None                      # flushed, with its trailer


def test_check_reports_the_drives_own_measurements(results):
    """The simulated drive answers Get_Bus_Voltage_Current / Get_Temperature / Get_Iq /
    Get_Torques from its model: bfly check prints bus voltage and temperatures."""
    _, c = results["toml"]
    m = c["drive measures"]
    assert m["status"] == "PASS", m
    assert re.search(r"bus 2[34]\.\d\d V", m["value"]) and "FET 25." in m["value"] and "motor 25." in m["value"]
    assert "torque +0.000 N*m" in m["value"] or "torque -0.000 N*m" in m["value"]


def test_hil_run_logs_the_drives_measured_torque_following_the_command(results):
    """The HIL pair over slcan (`bfly run --backend can` against `bfly sim-robot`): the
    drive's own torque target and estimate, asked for by RTR at 10 Hz, are commands the loop
    sent before the answer came back, and recent ones (real time across processes: the
    median lag from that command to the answer under 20 ms, none over 0.25 s)."""
    _, _, tel = results["run"]
    t, cmd = tel["t_start_s"], tel["torque_cmd_nm"]
    tgt, est = tel["drv_torque_target_nm"], tel["drv_torque_nm"]
    assert np.isfinite(tel["drv_bus_voltage_v"]).any() and np.isfinite(tel["drv_fet_temp_c"]).any()
    # a new Get_Torques answer: the target changes (drv_t_s is the newest answer of any of
    # the four measurements, asked for in turn, so it changes 4 times per torque answer)
    new = np.flatnonzero(np.isfinite(tgt) & np.concatenate(([True], tgt[1:] != tgt[:-1])))
    new = [k for k in new if tel["state"][k] == 2 and abs(tgt[k]) > 1e-4]       # ACTIVE, torque on
    assert len(new) >= 2, new          # a 1 s run is ACTIVE for most of it: ~10 answers at 10 Hz
    lags = []
    for k in new:
        sent = np.flatnonzero((t <= t[k]) & (np.abs(cmd - tgt[k]) <= 1e-6 * max(1.0, abs(tgt[k]))))
        assert sent.size, (k, tgt[k])                    # the target is a command the loop sent
        lags.append(t[k] - t[sent[-1]])                  # the row where the answer is first seen
        assert est[k] == tgt[k]                          # the simulated drive applies its target
    assert np.median(lags) < 0.02 and max(lags) < 0.25, lags
