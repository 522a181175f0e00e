"""The simulated camera: rendering, timing (latency, jitter, dropouts) and the BallSensor."""
import math

import numpy as np
import pytest

from gains.config_validation import ConfigError, from_dict
from hal.interfaces import BallSensor, SimClock
from sim_hal.camera import FrameRenderer, SceneConfig, SimCameraConfig, SimCameraSensor
from sim_hal.scripted_motion import OrbitLikeMotion
from vision.geometry import ball_centre_plane, default_sim_calibration


@pytest.fixture(scope="module")
def motion():
    return OrbitLikeMotion()


def _drive(sensor, clock, t_end, step=0.002):
    out = []
    while clock.now() < t_end - 1e-12:
        clock.advance(step)
        s = sensor.latest()
        out.append((clock.now(), s))
    return out


def test_frames_are_deterministic_and_seeded(motion):
    a = FrameRenderer(SimCameraConfig(seed=4)).render(0.3, motion, 18)
    b = FrameRenderer(SimCameraConfig(seed=4)).render(0.3, motion, 18)
    c = FrameRenderer(SimCameraConfig(seed=5)).render(0.3, motion, 18)
    assert a.dtype == np.uint8 and a.shape == (480, 640)
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    # the noise has the configured size (a flat background patch, gradient removed)
    patch = a[400:470, 10:120].astype(float)
    resid = patch - patch.mean(axis=1, keepdims=True)
    assert 1.5 < resid.std() < 2.5


def test_render_shows_the_model(motion):
    r = FrameRenderer(SimCameraConfig(noise_std=0.0, exposure_s=0.0, blur_subframes=1))
    th, ph = 0.4, 0.7
    img = r.render(0.0, lambda t: (th, ph))
    u, v = r.ball_pixel(th, ph)
    R = r.ball_radius_px()
    assert 17.5 < R < 19.0                                   # 0.017 m at 0.6 m, f = 640 px
    assert img[int(v), int(u)] > 200                        # ball (white)
    pivot = r.model.pivot_pixel()
    assert 60 < img[int(pivot[1]), int(pivot[0])] < 80      # hub on the plate
    # between the ball and the pivot: the plate; far out: background
    mid = (np.array([u, v]) * 0.5 + pivot * 0.5).astype(int)
    assert 110 < img[mid[1], mid[0]] < 130
    assert img[5, 5] < 50
    # the front plate hides the ball's cap inside the rim: the pixel R*0.8 from the ball
    # centre towards the pivot is plate, the one R*0.8 away from it is ball
    d = (pivot - [u, v]) / np.hypot(*(pivot - [u, v]))
    inside = (np.array([u, v]) + 0.8 * R * d).astype(int)
    outside = (np.array([u, v]) - 0.8 * R * d).astype(int)
    assert 110 < img[inside[1], inside[0]] < 130 and img[outside[1], outside[0]] > 170


def test_render_repeats_frame_for_frame(motion):
    """Rendering is deterministic for a seed (its speed is measured by `bfly bench vision`)."""
    a = FrameRenderer(SimCameraConfig(seed=3))
    b = FrameRenderer(SimCameraConfig(seed=3))
    for k in range(5):
        assert np.array_equal(a.render(k / 60, motion, k), b.render(k / 60, motion, k))


def test_sensor_latency_and_exposure_timestamps(motion):
    clock = SimClock()
    cfg = SimCameraConfig()
    s = SimCameraSensor(cfg, None, clock, motion)
    assert isinstance(s, BallSensor)
    out = _drive(s, clock, 2.0)
    assert all(x is None for now, x in out if now < cfg.latency_s - 1e-9)
    ts = sorted({x.t for now, x in out if x is not None})
    k = np.array(ts) * cfg.fps_hz
    assert np.allclose(k, np.round(k), atol=1e-9)          # exposures on the 1/fps grid
    assert len(ts) >= 2.0 * cfg.fps_hz - 2
    for now, x in out:
        if x is not None:
            age = now - x.t
            assert cfg.latency_s - 1e-9 <= age <= cfg.latency_s + 1 / cfg.fps_hz + 0.002 + 1e-9
            assert abs(x.varphi_rad - motion(x.t)[1]) < math.radians(0.5)
            assert 0.0 < x.quality <= 1.0


def test_sensor_dropouts_and_jitter_are_seeded(motion):
    cfg = SimCameraConfig(dropout_intervals_s=((0.5, 0.8),), latency_jitter_s=0.006, seed=7)
    runs = []
    for _ in range(2):
        clock = SimClock()
        s = SimCameraSensor(cfg, None, clock, motion)
        runs.append(_drive(s, clock, 1.5))
    assert [(n, x) for n, x in runs[0]] == [(n, x) for n, x in runs[1]]
    ts = sorted({x.t for _, x in runs[0] if x is not None})
    assert not any(0.5 <= t < 0.8 for t in ts)
    assert any(t >= 0.8 for t in ts) and any(t < 0.5 for t in ts)
    # during the dropout the newest sample is the old one (stale, with its own timestamp)
    during = [x for n, x in runs[0] if 0.6 < n < 0.8]
    assert during and all(x.t < 0.5 for x in during)
    ages = [n - x.t for n, x in runs[0] if x is not None and not 0.5 <= n < 0.85]
    assert max(ages) <= 0.015 + 0.006 + 1 / 60 + 0.002 + 1e-9
    assert s.frames_dropped == 18


def test_latest_only_policy_renders_only_the_newest(motion):
    clock = SimClock()
    s = SimCameraSensor(SimCameraConfig(frame_policy="latest_only"), None, clock, motion)
    for _ in range(10):
        clock.advance(0.1)
        x = s.latest()
        assert x is not None and clock.now() - x.t < 0.015 + 1 / 60 + 1e-9
    assert s.frames_rendered == 10 and s.frames_dropped > 40


def test_sensor_hd_200hz(motion):
    clock = SimClock()
    cfg = SimCameraConfig(width_px=1280, height_px=720, fps_hz=200.0, latency_s=0.008)
    s = SimCameraSensor(cfg, default_sim_calibration(1280, 720), clock, motion)
    out = _drive(s, clock, 0.5, step=0.001)
    ts = {x.t for _, x in out if x is not None}
    assert len(ts) >= 95


def test_config_is_strict_and_validated():
    c = from_dict(SimCameraConfig, {"fps_hz": 120, "scene": {"ball_level": 220}})
    assert c.fps_hz == 120.0 and c.scene.ball_level == 220.0
    with pytest.raises(ConfigError, match="unknown key 'fps'"):
        from_dict(SimCameraConfig, {"fps": 60})
    with pytest.raises(ConfigError, match="future"):
        from_dict(SimCameraConfig, {"exposure_s": 0.012, "latency_s": 0.004})
    with pytest.raises(ConfigError, match="dropout"):
        from_dict(SimCameraConfig, {"dropout_intervals_s": [[1.0, 0.5]]})
    with pytest.raises(ValueError, match="plate_half_gap_m"):
        SceneConfig(plate_half_gap_m=0.02)
    assert SceneConfig().rolling_radius_m == pytest.approx(0.010332, abs=1e-6)


def test_ball_is_drawn_where_it_is(motion):
    """The drawn ball's intensity centroid is the projected centre and its area pi r^2,
    whatever the sub-pixel position (exact pixel coverage). cv2.circle(LINE_AA) with 4
    shift bits put it up to ~0.07 px off and drew it ~0.6 px too wide."""
    scene = SceneConfig(background_gradient=0.0, plate_level=35.0, hub_level=35.0,
                        ball_limb_darkening=0.0, front_plate_occludes_ball=False)
    r = FrameRenderer(SimCameraConfig(noise_std=0.0, exposure_s=0.0, blur_subframes=1,
                                      scene=scene))
    rb = scene.ball_radius_m
    errs, drad = [], []
    for k in range(40):
        th, ph = motion(0.123 * k)
        img = r.draw_state(th, ph).astype(float) - scene.background_level
        u, v = r.ball_pixel(th, ph)
        x, y = ball_centre_plane(r.path, th, ph)
        q = r.model.plane_to_pixel([[x + rb, y], [x - rb, y], [x, y + rb], [x, y - rb]])
        rad = 0.25 * (np.hypot(*(q[0] - q[1])) + np.hypot(*(q[2] - q[3])))
        y0, x0 = int(v) - 25, int(u) - 25
        w = img[y0:y0 + 51, x0:x0 + 51]
        ys, xs = np.mgrid[y0:y0 + 51, x0:x0 + 51]
        m = w.sum()
        errs.append(math.hypot((w * xs).sum() / m - u, (w * ys).sum() / m - v))
        drad.append(math.sqrt(m / (scene.ball_level - scene.background_level) / math.pi) - rad)
    assert max(errs) < 0.003, max(errs)
    assert max(np.abs(drad)) < 0.01, max(np.abs(drad))
