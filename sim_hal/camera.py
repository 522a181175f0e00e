"""The simulated camera: renders grey-level frames of the Butterfly robot for `vision/`.

What it draws (uint8 grey, shape (height, width); one channel because the tracker works on
brightness and a real mono machine-vision camera is the likely sensor):

- background: a dark backdrop (levels ~25-45, a gentle vertical gradient);
- the front plate: a matte grey region (level ~120) bounded by the rim, i.e. the ball-centre
  path offset inward by the rolling radius R_b, at depth z = +d (towards the camera) and
  rotated by vartheta; a darker hub disc at the pivot;
- the ball: a white matte hollow sphere (level ~235 at the centre, mild limb darkening),
  centre rho(varphi) = r(varphi) e(varphi) rotated by vartheta, radius r_ball, in the mid
  plane z = 0. It rides between the plates, so the front plate hides the cap of the ball
  inside the rim (as a camera in front of the real robot sees it); optional;
- optional distractors (bright discs, e.g. a reflection or a second ball) and occluders
  (dark bars, e.g. a cable in front of the robot), fixed in the plane coordinates.

Everything is projected through a `CameraCalibration` (lens distortion included) and
drawn anti-aliased: the ball and the distractor discs with their exact pixel coverage
(`sim_hal.raster.draw_discs`: the drawn disc's centroid is its centre to ~1e-3 px at any sub-pixel
position), polygons (plate, hub, bars) with sub-pixel cv2 fills (whose AA outline puts
their edges ~0.7 px outside the polygon), then: exposure blur (the average of
`blur_subframes` renders over the exposure window), lighting drift (global gain/offset),
sensor noise (seeded, from a pre-drawn bank), and latency (a frame exposed at t -- the
middle of its exposure -- is available at t + latency).

`SimCameraSensor` is the `BallSensor` backend: it renders the frames that became available
up to the clock's now, runs the real tracker on them, and returns the newest BallSample.
Calibration targets for `bfly calibrate` tests: `sim_hal.checkerboard`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Literal

import cv2
import numpy as np

from gains.models.centre_path import CentrePath
from hal.interfaces import BallSample, BallSensor, Clock
from sim_hal.raster import ONE, SHIFT, draw_discs
from vision.geometry import CameraCalibration, CameraModel, ball_centre_plane, \
    default_sim_calibration

StateAt = Callable[[float], tuple[float, float]]


@dataclass(frozen=True)
class Distractor:
    """A bright disc in the scene (reflection, second ball): plane position, m; level 0-255.

    Moves as x = x_m + vx_m_s * t (same for y); visible for t in [t_on_s, t_off_s).
    """

    x_m: float
    y_m: float
    radius_m: float = 0.017
    level: float = 250.0
    vx_m_s: float = 0.0
    vy_m_s: float = 0.0
    t_on_s: float = 0.0
    t_off_s: float = math.inf


@dataclass(frozen=True)
class Occluder:
    """A dark bar in front of the robot (a cable, a hand): centre, angle from +x, size, m."""

    x_m: float
    y_m: float
    angle_rad: float = math.pi / 2
    width_m: float = 0.008
    length_m: float = 0.5
    level: float = 15.0


@dataclass(frozen=True)
class SceneConfig:
    """The robot's look. Lengths in m, levels in grey values before lighting drift."""

    ball_radius_m: float = 0.017
    plate_half_gap_m: float = 0.0135
    background_level: float = 35.0
    background_gradient: float = 20.0
    plate_level: float = 120.0
    hub_level: float = 70.0
    hub_radius_m: float = 0.012
    ball_level: float = 235.0
    ball_limb_darkening: float = 0.2
    front_plate_occludes_ball: bool = True
    rim_points: int = 360
    distractors: tuple[Distractor, ...] = ()
    occluders: tuple[Occluder, ...] = ()

    def __post_init__(self):
        if not 0 < self.plate_half_gap_m < self.ball_radius_m:
            raise ValueError("need 0 < plate_half_gap_m < ball_radius_m")
        if self.rim_points < 32:
            raise ValueError("rim_points must be >= 32")

    @property
    def rolling_radius_m(self) -> float:
        """R_b = sqrt(r_ball^2 - d^2): ball centre to the contact line."""
        return math.sqrt(self.ball_radius_m ** 2 - self.plate_half_gap_m ** 2)


@dataclass(frozen=True)
class SimCameraConfig:
    """The simulated camera's timing and image chain.

    fps_hz: frame rate (exposures at multiples of 1/fps). latency_s: exposure (middle) to
    availability; latency_jitter_s: extra uniform latency in [0, jitter] per frame.
    exposure_s: exposure time (<= 2 latency_s so a frame never needs the future).
    blur_subframes: renders averaged over the exposure (1 = no blur).
    noise_std: Gaussian sensor noise, grey levels. lighting_*: global gain
    1 + A_g sin(2 pi t / P) and offset A_o sin(2 pi t / (0.7 P)).
    dropout_intervals_s: [t0, t1) windows of exposure times with no frame delivered.
    frame_policy: "every_frame" tracks each pending frame (up to max_backlog_frames, older
    ones are dropped), "latest_only" only the newest available one.
    """

    fps_hz: float = 60.0
    width_px: int = 640
    height_px: int = 480
    latency_s: float = 0.015
    latency_jitter_s: float = 0.0
    exposure_s: float = 0.004
    blur_subframes: int = 3
    noise_std: float = 2.0
    lighting_gain_amplitude: float = 0.0
    lighting_offset_amplitude: float = 0.0
    lighting_period_s: float = 20.0
    dropout_intervals_s: tuple[tuple[float, float], ...] = ()
    frame_policy: Literal["every_frame", "latest_only"] = "every_frame"
    max_backlog_frames: int = 8
    seed: int = 0
    scene: SceneConfig = field(default_factory=SceneConfig)

    def __post_init__(self):
        if not 0 < self.fps_hz <= 1000:
            raise ValueError(f"fps_hz must be in (0, 1000], got {self.fps_hz}")
        if self.width_px < 64 or self.height_px < 48:
            raise ValueError("image too small")
        if self.latency_s < 0 or self.latency_jitter_s < 0:
            raise ValueError("latency_s and latency_jitter_s must be >= 0")
        if not 0 <= self.exposure_s <= 1.0 / self.fps_hz:
            raise ValueError("exposure_s must be in [0, 1/fps_hz]")
        if self.exposure_s > 2 * self.latency_s + 1e-12:
            raise ValueError("exposure_s must be <= 2 latency_s (a frame cannot use the future)")
        if not 1 <= self.blur_subframes <= 64 or self.max_backlog_frames < 1:
            raise ValueError("blur_subframes must be in [1, 64], max_backlog_frames >= 1")
        if self.noise_std < 0 or self.lighting_period_s <= 0:
            raise ValueError("noise_std must be >= 0 and lighting_period_s > 0")
        for iv in self.dropout_intervals_s:
            if len(iv) != 2 or not iv[0] < iv[1]:
                raise ValueError(f"dropout interval {iv!r} must be [t0, t1) with t0 < t1")


def rim_in_frame(path: CentrePath, rolling_radius_m: float, n: int) -> np.ndarray:
    """The rim curve in frame coordinates, shape (2, n), m: the centre path moved inward
    by R_b along its normal."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    r, dr = path.derivs(a, 1)
    e = np.stack([np.sin(a), np.cos(a)])
    de = np.stack([np.cos(a), -np.sin(a)])
    tangent = dr * e + r * de
    normal = np.stack([-tangent[1], tangent[0]]) / np.hypot(*tangent)
    normal *= np.sign(np.sum(normal * e, axis=0))          # outward
    return r * e - rolling_radius_m * normal


class FrameRenderer:
    """Draws frames of the robot through a camera model. Not thread-safe (reuses buffers).

    camera: the *true* camera (what the frames are rendered through).
    """

    def __init__(self, config: SimCameraConfig | None = None,
                 camera: CameraCalibration | None = None,
                 path: CentrePath | None = None) -> None:
        self.config = config or SimCameraConfig()
        c = self.config
        self.camera = camera or default_sim_calibration(c.width_px, c.height_px)
        if (self.camera.width_px, self.camera.height_px) != (c.width_px, c.height_px):
            raise ValueError("camera calibration image size differs from the config's")
        self.model = CameraModel(self.camera)
        self.path = path or CentrePath.default()
        s = c.scene
        self._rim = rim_in_frame(self.path, s.rolling_radius_m, s.rim_points)
        H, W = c.height_px, c.width_px
        grad = np.linspace(-0.5, 0.5, H)[:, None] * s.background_gradient
        self._base = np.clip(s.background_level + grad + np.zeros((1, W)), 0, 255).astype(np.uint8)
        self._img = np.empty((H, W), np.uint8)
        self._acc = np.empty((H, W), np.uint16)
        self._i16 = np.empty((H, W), np.int16)
        pad = 64
        rng = np.random.default_rng([c.seed, 0x5EED])
        self._noise = np.rint(rng.normal(0.0, c.noise_std, (H + pad, W + pad))).astype(np.int16)
        self._pad = pad
        hub = np.linspace(0, 2 * np.pi, 48, endpoint=False)
        self._rim_and_hub = np.hstack([self._rim,
                                       s.hub_radius_m * np.stack([np.sin(hub), np.cos(hub)])])

    # -- single render ---------------------------------------------------------------
    def draw_state(self, vartheta: float, varphi: float, t: float = 0.0) -> np.ndarray:
        """One sharp render at state (vartheta, varphi), before lighting and noise.

        Returns an internal buffer (H, W) uint8, valid until the next call.
        """
        s = self.config.scene
        img = self._img
        np.copyto(img, self._base)
        if s.front_plate_occludes_ball:
            self._draw_ball(img, vartheta, varphi)
            self._draw_plate(img, vartheta)
        else:
            self._draw_plate(img, vartheta)
            self._draw_ball(img, vartheta, varphi)
        for d in s.distractors:
            if d.t_on_s <= t < d.t_off_s:
                self._draw_disc(img, (d.x_m + d.vx_m_s * t, d.y_m + d.vy_m_s * t),
                                d.radius_m, d.level)
        for o in s.occluders:
            self._draw_bar(img, o)
        return img

    def _draw_plate(self, img, vartheta):
        s = self.config.scene
        c, sn = math.cos(vartheta), math.sin(vartheta)
        R = np.array([[c, -sn], [sn, c]])
        outline = R @ self._rim_and_hub                      # rim then hub, one projection
        z = np.full((1, outline.shape[1]), s.plate_half_gap_m)
        px = np.rint(self.model.plane_to_pixel(np.vstack([outline, z]).T) * ONE).astype(np.int32)
        n = self._rim.shape[1]
        cv2.fillPoly(img, [px[:n]], int(s.plate_level), cv2.LINE_AA, SHIFT)
        cv2.fillPoly(img, [px[n:]], int(s.hub_level), cv2.LINE_AA, SHIFT)

    def _draw_ball(self, img, vartheta, varphi):
        s = self.config.scene
        p = ball_centre_plane(self.path, vartheta, varphi)
        u, v, rad = self._disc_pixels(p, s.ball_radius_m)
        # concentric rings: a matte sphere lit from the front, darkest at the limb
        rings = [(rad * frac, s.ball_level * (1.0 - s.ball_limb_darkening * w))
                 for frac, w in ((1.0, 1.0), (0.8, 0.5), (0.55, 0.15))]
        draw_discs(img, u, v, rings)

    def _disc_pixels(self, p, radius_m):
        x, y = float(p[0]), float(p[1])
        q = self.model.plane_to_pixel([[x, y], [x + radius_m, y], [x - radius_m, y],
                                       [x, y + radius_m], [x, y - radius_m]])
        rad = 0.25 * (np.hypot(*(q[1] - q[2])) + np.hypot(*(q[3] - q[4])))
        return q[0, 0], q[0, 1], rad

    def _draw_disc(self, img, p, radius_m, level):
        u, v, rad = self._disc_pixels(p, radius_m)
        draw_discs(img, u, v, [(rad, float(level))])

    def _draw_bar(self, img, o: Occluder):
        d = np.array([math.cos(o.angle_rad), math.sin(o.angle_rad)])
        nrm = np.array([-d[1], d[0]])
        c = np.array([o.x_m, o.y_m])
        hl, hw = 0.5 * o.length_m, 0.5 * o.width_m
        corners = [c + hl * d + hw * nrm, c - hl * d + hw * nrm,
                   c - hl * d - hw * nrm, c + hl * d - hw * nrm]
        pts = []
        for a, b in zip(corners, corners[1:] + corners[:1]):
            for f in np.linspace(0, 1, 12, endpoint=False):
                pts.append(a + f * (b - a))
        z = self.config.scene.plate_half_gap_m + 0.05           # in front of the robot
        P = np.hstack([np.array(pts), np.full((len(pts), 1), z)])
        px = self.model.plane_to_pixel(P)
        cv2.fillPoly(img, [np.rint(px * ONE).astype(np.int32)], int(o.level),
                     cv2.LINE_AA, SHIFT)

    # -- full frame --------------------------------------------------------------------
    def lighting(self, t: float) -> tuple[float, float]:
        """(gain, offset) of the lighting at time t."""
        c = self.config
        w = 2 * math.pi * t / c.lighting_period_s
        return (1.0 + c.lighting_gain_amplitude * math.sin(w),
                c.lighting_offset_amplitude * math.sin(w / 0.7))

    def render(self, t_exposure: float, state_at: StateAt, frame_index: int = 0) -> np.ndarray:
        """The frame exposed around t_exposure (its middle): (H, W) uint8, a new array.

        state_at(t) -> (vartheta, varphi) is sampled at `blur_subframes` times spread
        evenly over [t - exposure/2, t + exposure/2]. Noise is seeded by (seed, frame_index).
        """
        c = self.config
        K = c.blur_subframes if c.exposure_s > 0 else 1
        times = t_exposure + c.exposure_s * ((np.arange(K) + 0.5) / K - 0.5)
        if K == 1:
            th, ph = state_at(float(times[0]))
            acc = self.draw_state(th, ph, float(times[0]))
        else:
            acc = self._acc
            acc.fill(0)
            for tk in times:
                th, ph = state_at(float(tk))
                np.add(acc, self.draw_state(th, ph, float(tk)), out=acc)
        gain, offset = self.lighting(t_exposure)
        return self._finish(acc, gain / K, offset, frame_index)

    def _finish(self, acc, alpha, beta, frame_index) -> np.ndarray:
        if self.config.noise_std <= 0:
            return cv2.convertScaleAbs(acc, alpha=alpha, beta=beta)
        rng = np.random.default_rng([self.config.seed, int(frame_index)])
        oy, ox = rng.integers(0, self._pad, 2)
        H, W = self._img.shape
        noise = self._noise[oy:oy + H, ox:ox + W]
        if rng.integers(2):
            noise = noise[::-1, ::-1] if oy % 2 else noise[::-1]
        # sums of <= 128 renders fit int16; same-type addWeighted is the fast path
        src = acc.view(np.int16) if acc.dtype == np.uint16 else acc.astype(np.int16)
        cv2.addWeighted(src, alpha, noise, 1.0, beta, dst=self._i16)
        return cv2.add(self._i16, 0, dtype=cv2.CV_8U)        # saturating cast

    def ball_pixel(self, vartheta: float, varphi: float) -> np.ndarray:
        """True pixel of the ball centre (2,) at a state (for tests and annotation)."""
        return self.model.plane_to_pixel(ball_centre_plane(self.path, vartheta, varphi)[None])[0]

    def ball_radius_px(self) -> float:
        """The ball's image radius near the pivot, px."""
        return self.config.scene.ball_radius_m * self.model.pixels_per_metre()


# -- the BallSensor backend -------------------------------------------------------------
class SimCameraSensor(BallSensor):
    """A simulated camera + the real tracker behind the `BallSensor` interface.

    config: SimCameraConfig; calibration: what the *tracker* believes (the frames are
    rendered through `render_camera`, default the same calibration: a perfect one).
    clock: the loop's Clock; state_at(t) -> (vartheta, varphi) at any past time t (the
    simulation keeps the history); vartheta_at(t) (optional, default from state_at) is
    what the encoder says at exposure, used to compute varphi in the sample.

    `latest()` (at clock time now) renders and tracks every frame whose exposure time
    t_e = k / fps satisfies t_e + latency_k <= now and that was not handled yet (policy
    "every_frame", bounded by max_backlog_frames) or only the newest one ("latest_only"),
    and returns the newest BallSample (t = t_e), or None before the first detection. The
    sample may be old: consumers check its age. Frames in dropout intervals, and frames
    where the tracker finds no ball, produce no sample. Runs in the caller's thread.
    """

    def __init__(self, config: SimCameraConfig, calibration: CameraCalibration | None,
                 clock: Clock, state_at: StateAt, *,
                 vartheta_at: Callable[[float], float] | None = None,
                 render_camera: CameraCalibration | None = None,
                 path: CentrePath | None = None, tracker_config=None) -> None:
        from vision.pipeline import FrameProcessor
        from vision.tracker import BallTracker, TrackerConfig

        self.config = config
        calib = calibration or default_sim_calibration(config.width_px, config.height_px)
        self.renderer = FrameRenderer(config, render_camera or calib, path)
        self.clock = clock
        self.state_at = state_at
        self.vartheta_at = vartheta_at or (lambda t: state_at(t)[0])
        path = self.renderer.path
        tcfg = tracker_config or TrackerConfig.for_camera(calib, config.scene.ball_radius_m)
        self.processor = FrameProcessor(BallTracker(tcfg), calib, path=path)
        self._rng = np.random.default_rng([config.seed, 0xCA3])
        self._next_k = None            # next frame index to consider
        self._pending_latency: dict[int, float] = {}
        self._latest: BallSample | None = None
        self.frames_rendered = 0
        self.frames_dropped = 0        # dropouts + backlog skips
        self.frames_without_ball = 0
        self._closed = False

    def _latency(self, k: int) -> float:
        lat = self._pending_latency.get(k)
        if lat is None:
            j = self.config.latency_jitter_s
            lat = self.config.latency_s + (float(self._rng.uniform(0.0, j)) if j > 0 else 0.0)
            self._pending_latency[k] = lat
        return lat

    def _in_dropout(self, t: float) -> bool:
        return any(a <= t < b for a, b in self.config.dropout_intervals_s)

    def _available(self, now: float) -> list[int]:
        """Frame indices newly available at `now`, in order (jitter can reorder arrival;
        frames are delivered in exposure order and a frame waits for its predecessors)."""
        fps = self.config.fps_hz
        if self._next_k is None:
            # start a few frames before the newest one that may be available already
            c = self.config
            k0 = math.floor((now - c.latency_s) * fps + 1e-9) - c.max_backlog_frames
            self._next_k = max(0, k0)
        ks = []
        k = self._next_k
        while k / fps + self._latency(k) <= now:
            ks.append(k)
            self._pending_latency.pop(k, None)
            k += 1
        self._next_k = k
        return ks

    def pump(self, now: float | None = None) -> None:
        """Handle the frames available at `now` (default clock.now()). Never blocks."""
        if self._closed:
            return
        now = self.clock.now() if now is None else float(now)
        ks = self._available(now)
        if not ks:
            return
        limit = 1 if self.config.frame_policy == "latest_only" else self.config.max_backlog_frames
        self.frames_dropped += max(0, len(ks) - limit)
        for k in ks[-limit:]:
            t_e = k / self.config.fps_hz
            if self._in_dropout(t_e):
                self.frames_dropped += 1
                continue
            frame = self.renderer.render(t_e, self.state_at, k)
            self.frames_rendered += 1
            sample = self.processor.process(frame, t_e, self.vartheta_at(t_e))
            if sample is None:
                self.frames_without_ball += 1
            else:
                self._latest = sample

    def latest(self) -> BallSample | None:
        self.pump()
        return self._latest

    def close(self) -> None:
        self._closed = True
