"""The settings of a real camera (`CaptureConfig`), apart from `vision.capture` (which
imports OpenCV, ~0.1-0.2 s) so that the rig's [camera] section is checked on every config
load without importing cv2. `vision.capture` re-exports it; the source, timestamp and
settings rules are in its module docstring.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

#: CaptureConfig.backend values (vision.capture.BACKENDS maps them to OpenCV's API ids)
BACKEND_NAMES = ("auto", "v4l2", "gstreamer", "ffmpeg")


@dataclass(frozen=True)
class CaptureConfig:
    """source: "0" (device), a file path, or a GStreamer pipeline (contains "!").
    latency_s: exposure -> arrival, used when no valid driver timestamp.
    timestamps: "auto" | "driver" | "arrival" | "media" (see module doc).
    max_driver_age_s: a driver timestamp older than this at arrival is invalid.
    width_px / height_px / fps_hz: requested from the device (0 = leave).
    pace_file: deliver a file's frames at its own fps (like a camera) instead of at once.
    ball_radius_m: for the tracker's expected radius. open_timeout_s: first-frame wait.
    backend: "auto" (OpenCV's choice), "v4l2", "gstreamer" or "ffmpeg".
    fourcc: pixel format to request, e.g. "MJPG" (high rates over USB); "" = leave.
    exposure_s: manual exposure time, s (auto exposure off; V4L2 takes it in 100 us
      units); 0 = leave the camera's (auto exposure caps the rate in dim light).
    buffer_size_frames: driver queue length (1 keeps the latency low); 0 = leave.
    min_fps_hz: a frame rate read back below this is an error (0: no minimum).
    """

    source: str = "0"
    latency_s: float = 0.015
    timestamps: Literal["auto", "driver", "arrival", "media"] = "auto"
    max_driver_age_s: float = 1.0
    width_px: int = 0
    height_px: int = 0
    fps_hz: float = 0.0
    pace_file: bool = True
    ball_radius_m: float = 0.017
    open_timeout_s: float = 5.0
    backend: Literal["auto", "v4l2", "gstreamer", "ffmpeg"] = "auto"
    fourcc: str = ""
    exposure_s: float = 0.0
    buffer_size_frames: int = 1
    min_fps_hz: float = 0.0

    def __post_init__(self):
        if self.backend not in BACKEND_NAMES:
            raise ValueError(f"backend must be one of {sorted(BACKEND_NAMES)}, got {self.backend!r}")
        if self.fourcc and (len(self.fourcc) != 4 or not self.fourcc.isascii()):
            raise ValueError(f"fourcc must be 4 ASCII characters (e.g. MJPG) or empty, got {self.fourcc!r}")
        if not (math.isfinite(self.exposure_s) and 0 <= self.exposure_s < 1):
            raise ValueError(f"exposure_s must be in [0, 1) s, got {self.exposure_s!r}")
        if self.buffer_size_frames < 0 or not (math.isfinite(self.min_fps_hz) and self.min_fps_hz >= 0):
            raise ValueError("buffer_size_frames and min_fps_hz must be >= 0")
        if not self.source:
            raise ValueError("source must be a device index, a file path or a pipeline")
        if self.latency_s < 0 or self.max_driver_age_s <= 0:
            raise ValueError("latency_s must be >= 0 and max_driver_age_s > 0")
        if self.width_px < 0 or self.height_px < 0 or self.fps_hz < 0:
            raise ValueError("width_px, height_px, fps_hz must be >= 0")
