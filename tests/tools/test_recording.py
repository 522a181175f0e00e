"""MCAP recordings (`--record`): read back with the `mcap` library's own reader, every channel
has its JSON schema, the tick series equal the telemetry CSV's; a recorder or a run killed
with SIGKILL leaves a file readable up to its last complete chunk, and the cut is reported."""
import json
import os
import signal
import subprocess
import sys
import textwrap

import numpy as np
import pytest

from firmware_py.telemetry import TelemetryWriter, read_telemetry, read_telemetry_metadata
from tools.cli import main
from tools.recording_convert import csv_to_mcap, mcap_to_csv
from tools.recording_read import RecordingReadError, read_recording, read_tick_columns

COLS = ("tick", "state", "t_start_s", "h", "torque_cmd_nm", "drv_t_s", "drv_torque_nm",
        "drv_motor_temp_c", "fleet_status", "tau")


def _csv(path, n=300, trailer=True):
    w = TelemetryWriter(path, COLS, formats=("%d", "%d", "%.15g") + ("%.10g",) * 7,
                        metadata={"law": "sync", "unix_minus_loop_s": 1.7e9}, flush_every_rows=7)
    for k in range(n):
        drv = (k // 10) * 0.02               # a drive measurement every 10 ticks
        w.write((k, 2 if k else 1, 0.002 * k, np.nan if k % 50 == 0 else 0.1 * np.sin(k), 0.01 * k,
                 drv, 0.5 * drv, 30 + drv, 1, np.inf if k == 7 else 0.002 * k))
    w.close(trailer={"stop_reason": "duration reached", "exit_code": 0, "t_stop_s": 0.6} if trailer else None)
    return path


def test_csv_to_mcap_channels_schemas_series(tmp_path):
    csv = _csv(tmp_path / "t.csv")
    rep = csv_to_mcap([(csv, "lab", 3)], tmp_path / "r.mcap", {"bfly": {"command": "test"}})
    assert rep["rows"] == {"/bfly/lab/3": 300} and not rep["cut"]
    # the mcap library's own reader: every channel has a JSON schema naming its fields
    from mcap.reader import make_reader
    with open(tmp_path / "r.mcap", "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        topics = {ch.topic: summary.schemas[ch.schema_id] for ch in summary.channels.values()}
        assert all(ch.message_encoding == "json" for ch in summary.channels.values())
        counts = summary.statistics.channel_message_counts
        by_topic = {summary.channels[i].topic: n for i, n in counts.items()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert set(topics) == {f"/bfly/lab/3/{c}" for c in ("tick", "drive", "fleet", "log")}
    for s in topics.values():
        assert s.encoding == "jsonschema" and json.loads(s.data)["properties"]
    assert list(json.loads(topics["/bfly/lab/3/tick"].data)["properties"]) == list(COLS)
    assert by_topic["/bfly/lab/3/tick"] == 300 and by_topic["/bfly/lab/3/drive"] == 30
    assert meta["bfly"]["command"] == "test" and "law" in meta["bfly/lab/3"]
    rec = read_recording(tmp_path / "r.mcap")
    assert rec.report.complete and rec.report.cut is None
    tel = read_telemetry(csv)
    for c in COLS:
        a = rec.series("/bfly/lab/3/tick", c)
        want = np.where(np.isinf(tel[c]), np.nan, tel[c])       # inf is null in JSON
        assert np.array_equal(a, want, equal_nan=True), c
    logs = [m["message"] for _, m in rec.topics["/bfly/lab/3/log"]["messages"]]
    assert logs[-1] == "stopped: duration reached (exit code 0)"
    # log times are the ticks' loop times on the Unix clock of the header
    t0 = rec.topics["/bfly/lab/3/tick"]["messages"][1][0]
    assert t0 == pytest.approx((1.7e9 + 0.002) * 1e9, abs=1e3)
    # and back: the same rows, the same values
    out = mcap_to_csv(tmp_path / "r.mcap", tmp_path / "back.csv")
    assert out["rows"] == 300
    back = read_telemetry(tmp_path / "back.csv")
    assert list(back) == list(COLS)
    for c in COLS:
        if c != "tau":
            assert np.array_equal(back[c], tel[c], equal_nan=True), c
    assert read_telemetry_metadata(tmp_path / "back.csv")["trailer"]["stop_reason"] == "duration reached"


def test_cut_file_read_to_last_complete_chunk(tmp_path):
    csv = _csv(tmp_path / "t.csv", n=200, trailer=False)
    rep = csv_to_mcap([(csv, "solo", 0)], tmp_path / "r.mcap", chunk_s=0.0)   # a chunk per message
    assert rep["cut"] == [str(csv)]
    whole = read_recording(tmp_path / "r.mcap")
    assert whole.topics["/bfly/solo/0/log"]["messages"][-1][1]["message"].startswith("recording cut")
    data = (tmp_path / "r.mcap").read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    rec = read_recording(cut)
    assert not rec.report.complete and "cut at byte" in rec.report.cut
    ticks = rec.topics["/bfly/solo/0/tick"]["messages"]
    assert 50 < len(ticks) < 200
    # what was read is a prefix of the rows, unchanged
    tel = read_telemetry(csv)
    assert [m["tick"] for _, m in ticks] == list(range(len(ticks)))
    cols, report = read_tick_columns(cut, ["h"])
    assert np.array_equal(cols["h"], tel["h"][: len(ticks)], equal_nan=True) and report.cut


def test_a_hostile_trailer_is_no_trailer(tmp_path):
    """A comment line nested 100,000 deep (json.loads raises RecursionError) is no header
    and no trailer: the rows convert, the file is reported cut, the readers do not raise."""
    csv = _csv(tmp_path / "t.csv", n=50, trailer=False)
    with open(csv, "a") as fh:
        fh.write("# " + '{"trailer": ' * 100_000 + "0" + "}" * 100_000 + "\n")
    assert read_telemetry_metadata(csv)["trailer"] is None
    rep = csv_to_mcap([(csv, "solo", 0)], tmp_path / "r.mcap")
    assert rep["rows"] == {"/bfly/solo/0": 50} and rep["cut"] == [str(csv)]


def test_not_mcap_is_a_clear_error(tmp_path):
    p = tmp_path / "x.mcap"
    p.write_text("tick,state\n")
    with pytest.raises(RecordingReadError, match="not an MCAP file"):
        read_recording(p)
    with pytest.raises(RecordingReadError, match="no such file"):
        read_recording(tmp_path / "missing.mcap")


_WRITER = textwrap.dedent("""
    import os, signal, sys, time
    from firmware_py.telemetry import TelemetryWriter
    from tools.recording_live import LiveRecording
    d = sys.argv[1]
    w = TelemetryWriter(d + "/t.csv", ("tick", "state", "t_start_s", "h"), flush_every_rows=10)
    rec = LiveRecording(d + "/r.mcap", [(d + "/t.csv", "solo", 0)], {"bfly": {}}, chunk_s=0.1).start()
    for k in range(400):
        w.write((k, 2, k * 0.001, 0.5))
        time.sleep(0.002)
    w.flush()
    print(rec._proc.pid, flush=True)
    time.sleep(0.5)
    os.kill(os.getpid(), signal.SIGKILL)
""")


def _killed_writer(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", _WRITER, str(tmp_path)], stdout=subprocess.PIPE,
                         text=True, start_new_session=True)
    recorder = int(p.stdout.readline())
    p.wait(timeout=60)
    assert p.returncode == -signal.SIGKILL
    return recorder


def test_run_killed_recorder_finishes_with_the_cut_logged(tmp_path):
    recorder = _killed_writer(tmp_path)
    for _ in range(200):                     # the recorder notices its parent is gone
        try:
            os.kill(recorder, 0)
        except ProcessLookupError:
            break
        import time
        time.sleep(0.05)
    rec = read_recording(tmp_path / "r.mcap")
    assert rec.report.complete
    assert len(rec.topics["/bfly/solo/0/tick"]["messages"]) == 400
    last = rec.topics["/bfly/solo/0/log"]["messages"][-1][1]
    assert last["message"].startswith("recording cut: the run's process ended") and last["level"] == 4


def test_recorder_killed_too_leaves_a_readable_prefix(tmp_path):
    p = subprocess.Popen([sys.executable, "-c", _WRITER.replace("time.sleep(0.5)\n", "time.sleep(0.5)\n"
                          "os.killpg(0, signal.SIGKILL)\n"), str(tmp_path)], stdout=subprocess.PIPE,
                         text=True, start_new_session=True)
    p.stdout.readline()
    p.wait(timeout=60)
    rec = read_recording(tmp_path / "r.mcap")
    assert not rec.report.complete and rec.report.cut and "cut at byte" in rec.report.cut
    ticks = [m["tick"] for _, m in rec.topics["/bfly/solo/0/tick"]["messages"]]
    assert ticks == list(range(len(ticks))) and 100 <= len(ticks) <= 400


def test_bfly_run_sim_record_equals_csv(tmp_path):
    tel, out = tmp_path / "tel.csv", tmp_path / "run.mcap"
    rc = main(["run", "--backend", "sim", "--quiet", "--no-stream", "--duration", "1.5", "--camera", "ideal",
               "--telemetry", str(tel), "--record", str(out), "--json", str(tmp_path / "m.json")])
    assert rc == 0
    m = json.loads((tmp_path / "m.json").read_text())
    assert m["recording"]["cut"] is None
    rec = read_recording(out)
    assert rec.report.complete
    assert {t.rsplit("/", 1)[1] for t in rec.topics} >= {"tick", "log"}
    for t in rec.topics.values():
        assert t["schema_encoding"] == "jsonschema" and t["schema"]["properties"]
    csv = read_telemetry(tel)
    tick = rec.topics["/bfly/solo/0/tick"]
    assert list(tick["schema"]["properties"]) == list(csv)
    for c, v in csv.items():
        assert np.array_equal(rec.series("/bfly/solo/0/tick", c), v, equal_nan=True), c
    meta = rec.metadata["bfly"]
    assert meta["command"] == "bfly run" and meta["spec"]["law"]["law"] == "sync"
    assert "plant" in meta["config"] and rec.metadata["bfly/solo/0"]["backend"] == "sim"
    # bfly monitor --file shows the recording as it shows the CSV
    from tools.monitor_file import load_track
    a, b = load_track(tel, max_points=200), load_track(out, max_points=200)
    assert a.rows == b.rows and a.status == b.status and 100 < len(a.rows) <= 200
    # bfly log convert reads it as the telemetry it holds, and writes MCAP
    assert main(["log", "convert", str(out), str(tmp_path / "back.csv")]) == 0
    assert main(["log", "convert", str(tel), str(tmp_path / "again.mcap")]) == 0
    again = read_recording(tmp_path / "again.mcap")
    assert again.topics["/bfly/solo/0/tick"]["messages"] == tick["messages"]
    # the drive's own measurements are in the tick and drive channels (the simulated CAN drive)
    drv = rec.topics["/bfly/solo/0/drive"]["messages"]
    assert len(drv) >= 40 and all(m["drv_bus_voltage_v"] > 23 for _, m in drv if m["drv_bus_voltage_v"] is not None)
    # bfly replay reads the recording as it reads the CSV
    for src, name in ((out, "rep_mcap.json"), (tel, "rep_csv.json")):
        assert main(["replay", str(src), "--no-estimator", "--json", str(tmp_path / name)]) == 0
    a, b = (json.loads((tmp_path / n).read_text())["horizons"] for n in ("rep_mcap.json", "rep_csv.json"))
    assert json.dumps(a) == json.dumps(b)


def test_record_must_be_mcap(tmp_path, capsys):
    assert main(["run", "--backend", "sim", "--record", str(tmp_path / "x.csv")]) == 2
    assert "*.mcap" in capsys.readouterr().err


def test_record_frames_of_a_rendered_camera(tmp_path):
    """--record-frames 5: the camera's frames as foxglove.CompressedImage JPEGs at <= 5 Hz
    of exposure time, of the camera's size, on the robot's camera channel."""
    import base64

    import cv2
    out = tmp_path / "cam.mcap"
    assert main(["run", "--backend", "sim", "--quiet", "--no-stream", "--duration", "1.0", "--camera", "render",
                 "--telemetry", str(tmp_path / "t.csv"), "--record", str(out), "--record-frames", "5"]) == 0
    rec = read_recording(out)
    cam = rec.topics["/bfly/solo/0/camera"]
    assert cam["schema"]["title"] == "foxglove.CompressedImage"
    t = [ns for ns, _ in cam["messages"]]
    assert 3 <= len(t) <= 8 and all(b - a >= 0.2e9 - 1e6 for a, b in zip(t, t[1:]))
    img = cv2.imdecode(np.frombuffer(base64.b64decode(cam["messages"][0][1]["data"]), np.uint8),
                       cv2.IMREAD_UNCHANGED)
    assert img.shape[:2] == (480, 640) and cam["messages"][0][1]["format"] == "jpeg"
    assert not (tmp_path / "cam.mcap.frames").exists()        # the frame files were taken
    assert main(["run", "--backend", "sim", "--record-frames", "5"]) == 2    # needs --record


def test_lockstep_fleet_record_has_a_channel_set_per_robot(tmp_path):
    """bfly fleet --lockstep --record: every robot's ticks (as simulated) on its own tick
    channel of one file; a killed robot's log ends with the cut, the others' with the stop."""
    out = tmp_path / "fleet.mcap"
    assert main(["fleet", "--lockstep", "--robots", "2", "--duration", "1", "--kill", "inf,0.5",
                 "--quiet", "--record", str(out), "--json", str(tmp_path / "f.json")]) == 0
    rec = read_recording(out)
    assert rec.report.complete and rec.metadata["bfly"]["command"] == "bfly fleet"
    n = {i: len(rec.topics[f"/bfly/lab/{i}/tick"]["messages"]) for i in (0, 1)}
    assert n[0] == 500 and 200 <= n[1] <= 300                   # 500 Hz; robot 1 killed at 0.5 s
    logs = {i: [m["message"] for _, m in rec.topics[f"/bfly/lab/{i}/log"]["messages"]] for i in (0, 1)}
    assert logs[0][-1].startswith("stopped: duration reached") and logs[1][-1].startswith("recording cut")
    assert "h" in rec.topics["/bfly/lab/0/tick"]["schema"]["properties"]
