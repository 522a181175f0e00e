"""Camera frames at a low rate, for a recording: `FrameTap(directory, rate_hz)` is called
with each frame the ball tracker gets (`vision.pipeline.FrameProcessor.frame_tap`) and
keeps at most one per 1 / rate_hz of exposure time, JPEG-encoded (OpenCV, which releases
the interpreter while it encodes) into `directory` as `<exposure ns, 20 digits>.jpg`,
written whole (a temporary name, then renamed) so that a reader following the directory
never sees half a file. It runs in the camera's processing thread, never in the loop's.
"""
from __future__ import annotations

import math
import os
from pathlib import Path

__all__ = ["FrameTap"]


class FrameTap:
    """See module doc. quality: JPEG quality 1..100. `written` / `failed` count files."""

    def __init__(self, directory, rate_hz: float = 2.0, quality: int = 80) -> None:
        if not (math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"frame rate must be > 0 Hz, got {rate_hz!r}")
        self.dir = Path(directory)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.period_s = 1.0 / rate_hz
        self.quality = int(quality)
        self._next_t = -math.inf
        self.written = self.failed = 0

    def __call__(self, frame, t_exposure: float) -> None:
        if t_exposure < self._next_t or not math.isfinite(t_exposure):
            return
        self._next_t = t_exposure + self.period_s
        import cv2
        ok, buf = cv2.imencode(".jpg", frame, [int(cv2.IMWRITE_JPEG_QUALITY), self.quality])
        if not ok:
            self.failed += 1
            return
        name = f"{max(0, int(round(t_exposure * 1e9))):020d}.jpg"
        tmp = self.dir / (name + ".part")
        try:
            tmp.write_bytes(buf.tobytes())
            os.replace(tmp, self.dir / name)
            self.written += 1
        except OSError:
            self.failed += 1
