"""CameraBallSensor over cv2.VideoCapture, fed a video file we render (MJPG .avi)."""
import csv
import math
import re
import threading
import time

import cv2
import numpy as np
import pytest

from hal.interfaces import BallSensor, HalError, MonotonicClock
from sim_hal.camera import FrameRenderer, SimCameraConfig
from sim_hal.scripted_motion import OrbitLikeMotion
from vision.capture import CameraBallSensor, CaptureConfig, write_video
from vision.cli import track_main

FPS = 60.0


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    r = FrameRenderer(SimCameraConfig())
    m = OrbitLikeMotion(r.path)
    path = str(tmp_path_factory.mktemp("vid") / "run.avi")
    write_video(path, (r.render(k / FPS, m, k) for k in range(90)), FPS, "MJPG")
    return path, r, m


def _wait(sensor, timeout=20.0):
    t0 = time.monotonic()
    while not sensor.finished:
        assert time.monotonic() - t0 < timeout, "capture did not finish"
        time.sleep(0.005)


@pytest.fixture
def no_thread_leak():
    before = set(threading.enumerate())
    yield
    time.sleep(0.01)
    leaked = [t for t in threading.enumerate() if t not in before and t.is_alive()]
    assert not leaked, f"threads leaked: {leaked}"


def test_capture_file_media_timestamps(video, no_thread_leak):
    path, r, m = video
    holder = {}
    cfg = CaptureConfig(source=path, timestamps="media", pace_file=False)
    sensor = CameraBallSensor(cfg, r.camera, MonotonicClock(),
                              vartheta_at=lambda t: m(t - holder["t0"])[0], path=r.path)
    assert isinstance(sensor, BallSensor)
    assert sensor.latest() is None
    sensor.open()
    holder["t0"] = sensor.t_open
    samples = []
    try:
        t0 = time.monotonic()
        while not sensor.finished and time.monotonic() - t0 < 20:
            s = sensor.latest()
            if s is not None and (not samples or s.t != samples[-1].t):
                samples.append(s)
            time.sleep(0.0005)
        st = sensor.stats()
        last = sensor.latest()
    finally:
        sensor.close()
        sensor.close()                                  # idempotent
    assert st["frames_read"] == 90
    assert st["frames_processed"] + st["frames_dropped"] == 90       # latest-frame-only
    assert st["samples"] == st["frames_processed"] >= 10
    # the newest sample is the file's last frame, stamped at its exposure
    assert last.t - holder["t0"] == pytest.approx(89 / FPS, abs=1e-6)
    for s in samples + [last]:
        k = (s.t - holder["t0"]) * FPS
        assert abs(k - round(k)) < 1e-6
        true_phi = m(s.t - holder["t0"])[1]
        assert abs(s.varphi_rad - true_phi) < math.radians(0.5)       # through MJPG
    assert st["processing_mean_s"] < 0.01


def test_capture_paced_arrival_timestamps(video, no_thread_leak):
    path, r, m = video
    cfg = CaptureConfig(source=path, timestamps="auto", pace_file=True, latency_s=0.015)
    clock = MonotonicClock()
    with CameraBallSensor(cfg, r.camera, clock) as sensor:
        _wait(sensor)
        st = sensor.stats()
        last = sensor.latest()
        now = clock.now()
    # a file's media time is not on the monotonic clock: "auto" falls back to arrival
    assert st["arrival_timestamps"] == 90 and st["driver_timestamps"] == 0
    assert st["latency_mean_s"] == pytest.approx(0.015, abs=1e-9)
    assert 45 < st["fps"] < 75
    assert st["frames_dropped"] <= 5                   # paced: the tracker keeps up
    assert last is not None and 0 < now - last.t < 1.0
    assert last.varphi_rad is None and math.isfinite(last.x_m)


def test_capture_errors(tmp_path, video, no_thread_leak):
    _, r, _ = video
    s = CameraBallSensor(CaptureConfig(source=str(tmp_path / "none.avi")), r.camera)
    with pytest.raises(HalError, match="not found"):
        s.open()
    s.close()
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"not a video at all" * 10)
    s = CameraBallSensor(CaptureConfig(source=str(bad)), r.camera)
    with pytest.raises(HalError, match="cannot open"):
        s.open()
    s = CameraBallSensor(CaptureConfig(source="videotestsrc ! videoconvert ! appsink"), r.camera)
    if not re.search(r"GStreamer:\s*YES", cv2.getBuildInformation()):
        with pytest.raises(HalError, match="GStreamer"):
            s.open()
    s.close()
    with pytest.raises(ValueError):
        CaptureConfig(source="")


def test_bfly_track_offline(tmp_path, video, capsys):
    path, r, m = video
    calib = tmp_path / "cam.json"
    r.camera.save(calib)
    enc = tmp_path / "enc.csv"
    with open(enc, "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t_s", "vartheta_rad"])
        for t in np.arange(0.0, 1.6, 0.002):
            w.writerow([f"{t:.4f}", f"{m(t)[0]:.9f}"])
    out = tmp_path / "track.csv"
    ann = tmp_path / "ann.mp4"
    rc = track_main([path, "--calib", str(calib), "--csv", str(out), "--encoder-log", str(enc),
                     "--annotate", str(ann)])
    assert rc == 0, capsys.readouterr().err
    rows = list(csv.DictReader(open(out)))
    assert len(rows) == 90
    errs = []
    for row in rows:
        t = float(row["t_s"])
        assert abs(t * FPS - int(row["frame"])) < 1e-3
        errs.append(math.degrees(float(row["varphi_rad"]) - m(t)[1]))
        tp = r.ball_pixel(*m(t))
        assert math.hypot(float(row["u_px"]) - tp[0], float(row["v_px"]) - tp[1]) < 1.0
    assert np.sqrt(np.mean(np.square(errs))) < 0.5
    cap = cv2.VideoCapture(str(ann))
    n = 0
    while cap.read()[0]:
        n += 1
    cap.release()
    assert n == 90
    # errors: a bad calibration file is refused with the reason
    (tmp_path / "bad.json").write_text('{"format": "bfly.camera_calibration", "version": 1}')
    rc = track_main([path, "--calib", str(tmp_path / "bad.json"), "--csv", str(out)])
    assert rc == 1 and "missing key" in capsys.readouterr().err
    rc = track_main([path, "--csv", str(out)])
    assert rc == 1 and "--ball-radius-px" in capsys.readouterr().err


@pytest.mark.timeout(20)
def test_a_fifo_or_directory_source_is_refused_without_blocking(tmp_path, video, no_thread_leak, capsys):
    """Issue 24 bug 8: a [camera] source FIFO blocked OpenCV's open until a writer came."""
    import os
    _, r, _ = video
    os.mkfifo(tmp_path / "cam.fifo")
    for src, what in ((tmp_path / "cam.fifo", "a FIFO"), (tmp_path, "a directory")):
        s = CameraBallSensor(CaptureConfig(source=str(src)), r.camera)
        t0 = time.monotonic()
        with pytest.raises(HalError, match=what):
            s.open()
        assert time.monotonic() - t0 < 1.0
        s.close()
    assert track_main([str(tmp_path / "cam.fifo"), "--ball-radius-px", "5",
                       "--csv", str(tmp_path / "o.csv")]) == 1
    assert "is a FIFO" in capsys.readouterr().err
