"""Frame -> BallSample: the tracker's pixel centre mapped into the robot's plane.

`FrameProcessor.process(frame, t_exposure, vartheta_at_exposure=None)` runs the tracker,
maps the centre pixel to the plane (undistortion + ray/plane intersection at the ball
centre's plane z = 0) and, given the frame angle at exposure, computes
varphi = vartheta + atan2(x_b, y_b) on the branch nearest the previous/predicted value.

With a centre path and vartheta, the tracker is given a prior: a candidate must lie
within `path_tolerance_m` of the centre path rotated by vartheta (a second bright object
elsewhere is rejected, never averaged in).
"""
from __future__ import annotations

import math

import numpy as np

from hal.interfaces import BallSample
from vision.geometry import CameraCalibration, CameraModel, path_deviation_m, \
    varphi_from_plane
from vision.tracker import BallTracker, Detection


class FrameProcessor:
    """Tracker + calibration -> BallSample. Not thread-safe (one per camera thread).

    tracker: a BallTracker; calibration: CameraCalibration of this camera;
    path: optional CentrePath (enables the on-path prior when vartheta is given);
    path_tolerance_m: the prior's radial tolerance, m; min_quality: detections below it
    are dropped (None returned).
    Attribute `last_detection` keeps the last Detection (pixels) for annotation.
    """

    def __init__(self, tracker: BallTracker, calibration: CameraCalibration, *,
                 path=None, path_tolerance_m: float = 0.006, min_quality: float = 0.2) -> None:
        self.tracker = tracker
        self.calibration = calibration
        self.frame_tap = None        # optional callable(frame, t_exposure), see process
        self.model = CameraModel(calibration)
        self.path = path
        self.path_tolerance_m = float(path_tolerance_m)
        self.min_quality = float(min_quality)
        self._varphi_prev: tuple[float, float] | None = None     # (t, varphi)
        self._varphi_rate = 0.0
        self.last_detection: Detection | None = None

    def reset(self) -> None:
        self.tracker.reset()
        self._varphi_prev = None
        self._varphi_rate = 0.0
        self.last_detection = None

    def _prior(self, vartheta):
        if self.path is None or vartheta is None:
            return None
        tol = self.path_tolerance_m

        def accept(u: float, v: float) -> bool:
            x, y = self.model.pixel_to_plane([[u, v]])[0]
            return bool(abs(float(path_deviation_m(self.path, vartheta, x, y))) <= tol)
        return accept

    def process(self, frame: np.ndarray, t_exposure: float,
                vartheta_at_exposure: float | None = None) -> BallSample | None:
        """One frame -> BallSample (t = t_exposure) or None (no ball / too low quality).

        frame: (H, W) uint8 grey or (H, W, 3) BGR of the calibration's size.
        t_exposure: monotonic s; vartheta_at_exposure: frame angle (rad) at exposure, if known.
        """
        if self.frame_tap is not None:       # e.g. vision.frame_tap.FrameTap (a recording)
            self.frame_tap(frame, t_exposure)
        h, w = frame.shape[:2]
        if (w, h) != (self.calibration.width_px, self.calibration.height_px):
            raise ValueError(f"frame is {w}x{h}, calibration is for "
                             f"{self.calibration.width_px}x{self.calibration.height_px}")
        th = None if vartheta_at_exposure is None else float(vartheta_at_exposure)
        if th is not None and not math.isfinite(th):
            th = None
        det = self.tracker.track(frame, t_exposure, self._prior(th))
        self.last_detection = det
        if det is None or det.quality < self.min_quality:
            return None
        x, y = self.model.pixel_to_plane([[det.u_px, det.v_px]])[0]
        if not (math.isfinite(x) and math.isfinite(y)):
            return None
        varphi = None
        if th is not None:
            varphi = varphi_from_plane(x, y, th, self._reference(t_exposure))
            self._remember(t_exposure, varphi)
        return BallSample(t=float(t_exposure), x_m=float(x), y_m=float(y),
                          quality=float(det.quality), varphi_rad=varphi)

    def _reference(self, t: float) -> float | None:
        if self._varphi_prev is None:
            return None
        t0, p0 = self._varphi_prev
        return p0 + self._varphi_rate * (t - t0)

    def _remember(self, t: float, varphi: float) -> None:
        if self._varphi_prev is not None:
            t0, p0 = self._varphi_prev
            if t > t0:
                rate = (varphi - p0) / (t - t0)
                self._varphi_rate = rate if abs(rate) < 50.0 else 0.0
        self._varphi_prev = (t, varphi)
