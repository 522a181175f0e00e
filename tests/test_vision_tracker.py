"""The ball tracker and FrameProcessor on rendered frames of the simulated robot."""
import math

import cv2
import numpy as np
import pytest

from sim_hal.camera import Distractor, FrameRenderer, Occluder, SceneConfig, SimCameraConfig
from vision import bench
from vision.bench import OrbitLikeMotion
from vision.geometry import ball_centre_plane
from vision.pipeline import FrameProcessor
from vision.tracker import BallTracker, TrackerConfig


def _setup(**cfg):
    r = FrameRenderer(SimCameraConfig(**cfg))
    tc = TrackerConfig.for_camera(r.camera, r.config.scene.ball_radius_m)
    fp = FrameProcessor(BallTracker(tc), r.camera, path=r.path)
    return r, fp, OrbitLikeMotion(r.path)


def _run(r, fp, motion, duration_s, fps=60.0, frame_hook=None):
    """Track a rendered run; returns (varphi errors deg, pixel errors px, n frames, dets)."""
    n = int(duration_s * fps)
    err, pix, dets = [], [], []
    for k in range(n):
        t = k / fps
        img = r.render(t, motion, k)
        if frame_hook is not None:
            img = frame_hook(k, img)
        th, ph = motion(t)
        s = fp.process(img, t, th)
        dets.append(fp.last_detection)
        if s is None:
            continue
        err.append(math.degrees(s.varphi_rad - ph))
        tp = r.ball_pixel(th, ph)
        pix.append(math.hypot(fp.last_detection.u_px - tp[0], fp.last_detection.v_px - tp[1]))
    return np.array(err), np.array(pix), n, dets


def test_accuracy_60s_orbit_like_run_60hz_noise_blur():
    res = bench.run(60.0)                  # noise 2 grey levels, 4 ms exposure blur
    assert res["frames"] == 3600
    assert res["found"] >= 0.995 * res["frames"]
    assert res["varphi_rms_deg"] <= 0.5
    assert res["varphi_max_err_deg"] <= 3.0
    assert res["pixel_rms_px"] < 0.5


def test_lighting_drift():
    r, fp, m = _setup(lighting_gain_amplitude=0.35, lighting_offset_amplitude=25.0,
                      lighting_period_s=3.0)
    e, pix, n, _ = _run(r, fp, m, 8.0)
    assert e.size >= 0.99 * n
    assert np.sqrt(np.mean(e ** 2)) <= 0.5 and np.max(np.abs(e)) <= 3.0


def test_lighting_step_is_reacquired():
    """The light switches (gain 1 -> 0.55, offset +30) mid-run: at most a few frames lost."""
    r, fp, m = _setup()

    def step(k, img):
        return cv2.convertScaleAbs(img, alpha=0.55, beta=30) if k >= 120 else img
    e, pix, n, dets = _run(r, fp, m, 4.0, frame_hook=step)
    assert e.size >= n - 3
    assert np.max(np.abs(e)) <= 3.0 and np.sqrt(np.mean(e ** 2)) <= 0.5


def test_second_bright_objects_rejected_not_averaged():
    scene = SceneConfig(distractors=(
        Distractor(0.0, 0.205),                   # a second ball just above the ball's band
        Distractor(0.03, -0.04, level=255),       # a reflection on the plate near the hub
        Distractor(-0.25, 0.22, vx_m_s=0.05),     # a bright object moving across the top
        Distractor(0.16, 0.0, radius_m=0.02)))
    r, fp, m = _setup(scene=scene)
    e, pix, n, _ = _run(r, fp, m, 10.0)
    assert e.size >= 0.99 * n
    assert np.max(pix) < 1.0                      # never the distractor, never a blend
    assert np.max(np.abs(e)) <= 3.0 and np.sqrt(np.mean(e ** 2)) <= 0.5


def test_tracker_alone_keeps_the_ball_when_a_twin_enters_the_roi():
    """No prior (no vartheta): the gate around the prediction keeps the track, also when
    the ball is hidden for a few frames while its twin is in view."""
    scene = SceneConfig(distractors=(Distractor(0.0, 0.205, t_on_s=0.3),))
    r = FrameRenderer(SimCameraConfig(scene=scene))
    m = OrbitLikeMotion(r.path)
    tr = BallTracker(TrackerConfig.for_camera(r.camera))
    R = r.ball_radius_px()
    twin = r.model.plane_to_pixel([[0.0, 0.205]])[0]
    near, hidden = 0, []
    for k in range(360):
        t = k / 60
        img = r.render(t, m, k)
        tp = r.ball_pixel(*m(t))
        is_near = t >= 0.3 and math.hypot(*(tp - twin)) < 2.8 * R
        near += is_near
        if is_near and len(hidden) < 4:
            hidden.append(k)                       # cover the ball: only the twin is left
            cv2.circle(img, (int(tp[0]), int(tp[1])), int(1.3 * R), 35, -1)
        det = tr.track(img, t)
        if hidden and hidden[-1] == k:
            assert det is None, "took the twin for the ball"
            continue
        assert det is not None
        assert math.hypot(det.u_px - tp[0], det.v_px - tp[1]) < 1.0
    assert near > 10 and len(hidden) == 4


def test_partial_occlusion():
    r, fp, m = _setup(scene=SceneConfig(occluders=(Occluder(0.0, 0.0, width_m=0.008),)))
    e, pix, n, dets = _run(r, fp, m, 10.0)
    # frames where the bar hides part of the visible ball
    covered = 0
    found_covered = 0
    R = r.config.scene.ball_radius_m
    for k, d in enumerate(dets):
        x, _ = ball_centre_plane(r.path, *m(k / 60))
        if abs(x) < R - 0.004:
            covered += 1
            found_covered += d is not None
    assert covered > 60
    assert found_covered >= 0.9 * covered
    assert np.max(np.abs(e)) <= 3.0 and np.sqrt(np.mean(e ** 2)) <= 0.5
    q = [d.quality for d in dets if d is not None]
    assert min(q) < 0.9 * max(q)                  # occlusion shows in the confidence


def test_strong_motion_blur():
    """12 ms exposure (8 sub-renders) at twice the orbit's speed."""
    r = FrameRenderer(SimCameraConfig(exposure_s=0.012, blur_subframes=8))
    m = OrbitLikeMotion(r.path, period_s=bench.ORBIT_PERIOD_S / 2)
    fp = FrameProcessor(BallTracker(TrackerConfig.for_camera(r.camera)), r.camera, path=r.path)
    e, pix, n, _ = _run(r, fp, m, 5.0)
    assert e.size >= 0.99 * n
    assert np.sqrt(np.mean(e ** 2)) <= 0.5 and np.max(np.abs(e)) <= 3.0


def test_hd_camera_200hz():
    r, fp, m = _setup(width_px=1280, height_px=720, fps_hz=200.0, latency_s=0.008)
    e, pix, n, _ = _run(r, fp, m, 2.0, fps=200.0)
    assert e.size >= 0.99 * n
    assert np.sqrt(np.mean(e ** 2)) <= 0.5


def test_lost_ball_is_reacquired_full_frame():
    r, fp, m = _setup()
    tr = fp.tracker
    blank = np.full((480, 640), 35, np.uint8)
    modes = []
    for k in range(60):
        t = k / 60
        img = blank if 20 <= k < 35 else r.render(t, m, k)
        s = fp.process(img, t, m(t)[0])
        modes.append(None if s is None else fp.last_detection.mode)
    assert all(x is None for x in modes[20:35])
    assert modes[35] == "full" and all(x == "roi" for x in modes[36:])
    assert tr.full_searches >= 16


def test_bgr_frames_and_bad_input():
    r, fp, m = _setup()
    img = r.render(0.0, m, 0)
    bgr = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
    tr = BallTracker(TrackerConfig.for_camera(r.camera))
    d = tr.track(bgr, 0.0)
    tp = r.ball_pixel(*m(0.0))
    assert d is not None and math.hypot(d.u_px - tp[0], d.v_px - tp[1]) < 0.5
    with pytest.raises(ValueError, match="uint8"):
        tr.track(img.astype(np.float32), 0.1)
    with pytest.raises(ValueError, match="calibration is for"):
        fp.process(np.zeros((100, 100), np.uint8), 0.0)
    with pytest.raises(ValueError):
        TrackerConfig(ball_radius_px=1.0)


def test_speed_roi_mode_at_least_500_fps():
    res = bench.tracker_speed(640, 480, 150)
    # median-based check of the mean would hide stalls; allow shared-machine noise via p50
    assert res["found_fraction"] == 1.0
    assert res["fps"] >= 500.0, res
