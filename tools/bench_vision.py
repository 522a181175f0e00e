"""Vision benchmarks on rendered frames: tracker speed, latency and varphi accuracy.

`bench_vision(quick)` -> dict (for `bfly bench`); `run(duration_s, ...)` -> dict: the
accuracy run alone (the 60 s orbit-like run of the acceptance test). Speed is measured
with OpenCV limited to one thread (restored afterwards), on pre-rendered frames.

Lives in tools/ because it drives the vision room's tracker with frames rendered by the
simulator (`sim_hal.camera`), which the vision room may not import.
"""
from __future__ import annotations

import math
import time

import cv2
import numpy as np

from sim_hal.camera import FrameRenderer, SimCameraConfig
from sim_hal.scripted_motion import OrbitLikeMotion

class _OneThread:
    def __enter__(self):
        self.n = cv2.getNumThreads()
        cv2.setNumThreads(1)

    def __exit__(self, *exc):
        cv2.setNumThreads(self.n)


def _renderer(width: int, height: int, **cfg):
    return FrameRenderer(SimCameraConfig(width_px=width, height_px=height, **cfg))


def tracker_speed(width: int = 640, height: int = 480, n_frames: int = 300,
                  full_frame: bool = False) -> dict:
    """Tracker time per frame on rendered orbit-like frames (60 Hz motion).

    full_frame: reset the track before every frame (every frame is a full search).
    Returns {"fps", "latency_mean_ms", "latency_p99_ms", "found_fraction"}.
    """
    from vision.tracker import BallTracker, TrackerConfig
    r = _renderer(width, height)
    motion = OrbitLikeMotion(r.path)
    frames = [(k / 60.0, r.render(k / 60.0, motion, k)) for k in range(n_frames)]
    tr = BallTracker(TrackerConfig.for_camera(r.camera, r.config.scene.ball_radius_m))
    dts, found = [], 0
    with _OneThread():
        for t, img in frames:
            if full_frame:
                tr.reset()
            t0 = time.perf_counter()
            det = tr.track(img, t)
            dts.append(time.perf_counter() - t0)
            found += det is not None
    d = np.array(dts[5:]) * 1e3
    return {"fps": float(1e3 / d.mean()), "latency_mean_ms": float(d.mean()),
            "latency_p99_ms": float(np.percentile(d, 99)), "found_fraction": found / n_frames}


def run(duration_s: float = 60.0, fps_hz: float = 60.0, width: int = 640, height: int = 480,
        **camera_cfg) -> dict:
    """varphi accuracy of FrameProcessor on a rendered orbit-like run (noise 2, blur
    4 ms / 3 sub-renders by default; `camera_cfg` overrides SimCameraConfig fields).

    Returns {"frames", "found", "varphi_rms_deg", "varphi_max_err_deg", "pixel_rms_px",
    "process_mean_ms", "render_mean_ms"}.
    """
    from vision.pipeline import FrameProcessor
    from vision.tracker import BallTracker, TrackerConfig
    r = _renderer(width, height, fps_hz=fps_hz, **camera_cfg)
    motion = OrbitLikeMotion(r.path)
    fp = FrameProcessor(BallTracker(TrackerConfig.for_camera(r.camera,
                                                             r.config.scene.ball_radius_m)),
                        r.camera, path=r.path)
    n = int(round(duration_s * fps_hz))
    errs, pix = [], []
    t_render = t_proc = 0.0
    with _OneThread():
        for k in range(n):
            t = k / fps_hz
            t0 = time.perf_counter()
            img = r.render(t, motion, k)
            t1 = time.perf_counter()
            th, ph = motion(t)
            s = fp.process(img, t, th)
            t2 = time.perf_counter()
            t_render += t1 - t0
            t_proc += t2 - t1
            if s is None:
                continue
            errs.append(s.varphi_rad - ph)
            d = fp.last_detection
            tp = r.ball_pixel(th, ph)
            pix.append(math.hypot(d.u_px - tp[0], d.v_px - tp[1]))
    e = np.degrees(np.array(errs)) if errs else np.array([np.nan])
    return {"frames": n, "found": len(errs),
            "varphi_rms_deg": float(np.sqrt(np.mean(e ** 2))),
            "varphi_max_err_deg": float(np.max(np.abs(e))),
            "pixel_rms_px": float(np.sqrt(np.mean(np.square(pix)))) if pix else math.nan,
            "process_mean_ms": 1e3 * t_proc / max(n, 1),
            "render_mean_ms": 1e3 * t_render / max(n, 1)}


def bench_vision(quick: bool = True) -> dict:
    """Tracker speed (ROI and full-frame, 640x480 and 1280x720), latency and varphi
    accuracy on rendered frames. quick: 200 frames per speed test and a 10 s accuracy
    run; else 600 frames and the full 60 s run."""
    n = 200 if quick else 600
    roi = tracker_speed(640, 480, n)
    hd = tracker_speed(1280, 720, n)
    full = tracker_speed(640, 480, n // 2, full_frame=True)
    full_hd = tracker_speed(1280, 720, n // 2, full_frame=True)
    acc = run(10.0 if quick else 60.0)
    return {
        "tracker_fps_640x480": roi["fps"],
        "tracker_fps_1280x720": hd["fps"],
        "tracker_latency_ms": roi["latency_mean_ms"],
        "tracker_latency_p99_ms": roi["latency_p99_ms"],
        "tracker_fps_fullframe_640x480": full["fps"],
        "tracker_fps_fullframe_1280x720": full_hd["fps"],
        "varphi_rms_deg": acc["varphi_rms_deg"],
        "varphi_max_err_deg": acc["varphi_max_err_deg"],
        "ball_found_fraction": acc["found"] / max(acc["frames"], 1),
        "processor_latency_ms": acc["process_mean_ms"],
        "render_ms_640x480": acc["render_mean_ms"],
        "accuracy_run_s": 10.0 if quick else 60.0,
    }
