"""The ball tracker and FrameProcessor on rendered frames of the simulated robot."""
import math

import cv2
import numpy as np
import pytest

from sim_hal.camera import Distractor, FrameRenderer, Occluder, SceneConfig, SimCameraConfig
from tools import bench_vision as bench
from sim_hal.scripted_motion import ORBIT_PERIOD_S, OrbitLikeMotion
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
    m = OrbitLikeMotion(r.path, period_s=ORBIT_PERIOD_S / 2)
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


def test_roi_mode_finds_every_frame_of_the_speed_run():
    """The bench's speed run tracks every frame (its fps is `bfly bench vision`'s, not a test's)."""
    res = bench.tracker_speed(640, 480, 150)
    assert res["found_fraction"] == 1.0
    assert res["fps"] > 0


# -- sub-pixel accuracy on sharp, noise-free renders (systematic errors only) ----------------
def _sharp(**scene):
    return FrameRenderer(SimCameraConfig(noise_std=0.0, exposure_s=0.0, blur_subframes=1,
                                         scene=SceneConfig(**scene)))


def _centre_errors(r, states, reset_each=False):
    """Tracker centre - true ball pixel on renders at `states` [(vartheta, varphi)], split
    along the line from the pivot: (radial (n,), tangential (n,)) px."""
    tr = BallTracker(TrackerConfig.for_camera(r.camera, r.config.scene.ball_radius_m))
    piv = r.model.pivot_pixel()
    rad, tan = [], []
    for k, (th, ph) in enumerate(states):
        if reset_each:
            tr.reset()
        d = tr.track(r.render(0.0, lambda t, th=th, ph=ph: (th, ph)), k / 60.0)
        assert d is not None
        tp = r.ball_pixel(th, ph)
        e = np.array([d.u_px, d.v_px]) - tp
        n = (tp - piv) / np.hypot(*(tp - piv))
        rad.append(e @ n)
        tan.append(e[1] * n[0] - e[0] * n[1])
    return np.array(rad), np.array(tan)


def test_centre_unbiased_where_the_plate_hides_the_cap():
    """The front plate hides ~1/3 of the outline. Edge points where the plate's edge meets
    the outline used to pull the centre ~0.05 px away from the plate, along the rim's
    normal (hence a varphi error repeating twice per turn), and level crossings of
    interpolated samples added ~0.02 px depending on the sub-pixel phase."""
    r = _sharp()
    m = OrbitLikeMotion(r.path)
    states = [m(t) for t in np.linspace(0.0, ORBIT_PERIOD_S, 120, endpoint=False)]
    for reset_each in (False, True):                     # ROI tracking and full searches
        rad, tan = _centre_errors(r, states, reset_each)
        assert abs(rad.mean()) < 0.005 and abs(tan.mean()) < 0.005, (rad.mean(), tan.mean())
        assert np.sqrt(np.mean(rad ** 2)) < 0.008 and np.sqrt(np.mean(tan ** 2)) < 0.005
        assert np.max(np.abs(np.hypot(rad, tan))) < 0.03


def test_occluding_bar_does_not_pull_the_centre():
    """A dark bar across the tracked ball (ROI mode) at 27 offsets and angles, with the
    plate hiding the cap as well: the points next to the gaps in the outline are left out
    of the fit, not averaged in (they pulled the centre by ~0.1 px)."""
    th, ph = OrbitLikeMotion()(1.0)
    r0 = _sharp()
    frame0 = r0.render(0.0, lambda t: (th, ph))
    tp = r0.ball_pixel(th, ph)
    bx, by = ball_centre_plane(r0.path, th, ph)
    errs = []
    for off in np.linspace(-0.012, 0.012, 9):
        for ang in (0.3, 1.2, 2.0):
            n = np.array([-math.sin(ang), math.cos(ang)])
            o = Occluder(bx + off * n[0], by + off * n[1], angle_rad=ang, width_m=0.004,
                         length_m=0.2)
            r = _sharp(occluders=(o,))
            tr = BallTracker(TrackerConfig.for_camera(r.camera, r.config.scene.ball_radius_m))
            tr.track(frame0, 0.0)
            tr.track(frame0, 1 / 60)
            d = tr.track(r.render(0.0, lambda t: (th, ph)), 2 / 60)
            assert d is not None and d.mode == "roi"
            errs.append(math.hypot(d.u_px - tp[0], d.v_px - tp[1]))
    assert max(errs) < 0.06, np.round(errs, 4)
    assert np.sqrt(np.mean(np.square(errs))) < 0.025


def test_varphi_no_systematic_error_over_an_orbit():
    """FrameProcessor on one noise-free orbit at 60 Hz: per-bin (varphi, 16 bins) mean
    error and RMS in degrees (was ~0.017 deg bin means, 0.015 deg RMS)."""
    r, fp, m = _setup(noise_std=0.0, exposure_s=0.0, blur_subframes=1)
    n = int(ORBIT_PERIOD_S * 60)
    err, ph = [], []
    for k in range(n):
        t = k / 60.0
        th, p = m(t)
        s = fp.process(r.render(t, m, k), t, th)
        assert s is not None
        err.append(math.degrees(s.varphi_rad - p))
        ph.append(p % (2 * math.pi))
    err, ph = np.array(err), np.array(ph)
    idx = np.minimum((ph / (2 * math.pi) * 16).astype(int), 15)
    bins = np.array([err[idx == i].mean() for i in range(16) if np.any(idx == i)])
    assert np.max(np.abs(bins)) < 0.003, bins.round(4)
    assert np.sqrt(np.mean(err ** 2)) < 0.004
