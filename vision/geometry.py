"""Camera geometry: pixels <-> points in the robot's plane, and the ball's varphi.

Frames and units (`shared/model/butterfly.md`):

- Plane coordinates: origin at the pivot, x right, y up (as seen by the camera), z towards
  the camera (right-handed), metres. The "robot plane" z = 0 is the plane of the ball
  centre (midway between the two plates).
- Camera coordinates: OpenCV's (x right, y down, z forward), metres. The calibration's
  (rvec, tvec) map plane coordinates to camera coordinates: X_cam = R(rvec) X_plane + tvec.
- Pixels: (u, v) with u to the right, v down, OpenCV's convention (the centre of the
  top-left pixel is (0, 0)); lens distortion is OpenCV's (k1, k2, p1, p2, k3).

`CameraCalibration` is the saved record (JSON, strict); `CameraModel` does the maths.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from gains.config_validation import ConfigError, from_dict, to_dict

#: file-format tag and version of a saved calibration
CALIBRATION_FORMAT = "bfly.camera_calibration"
CALIBRATION_VERSION = 1


class CalibrationError(ConfigError):
    """A calibration file or value is wrong; the message says which and why."""


@dataclass(frozen=True)
class CameraCalibration:
    """Intrinsics, distortion and the robot plane's pose for one camera.

    width_px, height_px: image size the intrinsics belong to.
    fx_px, fy_px, cx_px, cy_px: pinhole intrinsics, px.
    dist_coeffs: OpenCV (k1, k2, p1, p2, k3), dimensionless.
    rvec_rad, tvec_m: plane -> camera pose (Rodrigues vector, rad; translation, m).
    rms_reprojection_px: RMS reprojection error of the calibration that produced this
      record (None for a hand-written/default one); provenance only.
    source: free text (how it was made).
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    dist_coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)
    rvec_rad: tuple[float, float, float] = (math.pi, 0.0, 0.0)
    tvec_m: tuple[float, float, float] = (0.0, 0.0, 0.6)
    rms_reprojection_px: float | None = None
    source: str = field(default="")

    def __post_init__(self):
        if not (isinstance(self.width_px, int) and isinstance(self.height_px, int)):
            raise ValueError("width_px and height_px must be integers")
        if self.width_px <= 0 or self.height_px <= 0:
            raise ValueError(f"image size must be positive, got {self.width_px}x{self.height_px}")
        for name in ("fx_px", "fy_px", "cx_px", "cy_px"):
            v = getattr(self, name)
            if not math.isfinite(v):
                raise ValueError(f"{name} must be finite, got {v!r}")
        if self.fx_px <= 0 or self.fy_px <= 0:
            raise ValueError(f"focal lengths must be > 0, got fx={self.fx_px}, fy={self.fy_px}")
        if not (0 <= self.cx_px <= self.width_px and 0 <= self.cy_px <= self.height_px):
            raise ValueError(f"principal point ({self.cx_px}, {self.cy_px}) outside the "
                             f"{self.width_px}x{self.height_px} image")
        for name, n in (("dist_coeffs", 5), ("rvec_rad", 3), ("tvec_m", 3)):
            v = getattr(self, name)
            if len(v) != n or not all(math.isfinite(float(x)) for x in v):
                raise ValueError(f"{name} must be {n} finite numbers, got {v!r}")
        if self.rms_reprojection_px is not None and not (
                math.isfinite(self.rms_reprojection_px) and self.rms_reprojection_px >= 0):
            raise ValueError(f"rms_reprojection_px must be >= 0, got {self.rms_reprojection_px!r}")
        R, _ = cv2.Rodrigues(np.asarray(self.rvec_rad, dtype=float))
        t = np.asarray(self.tvec_m, dtype=float)
        if t[2] <= 0:
            raise ValueError(f"the pivot must be in front of the camera (tvec_m z > 0), got {t[2]}")
        # plane normal (+z, towards the camera) expressed in the camera frame must point
        # back at the camera (negative camera z), else the camera sees the plane's back
        if R[2, 2] >= 0:
            raise ValueError("the robot plane faces away from the camera (R[2,2] >= 0): "
                             "check rvec_rad (plane x right, y up, z towards the camera)")

    # -- matrices --------------------------------------------------------------------
    def camera_matrix(self) -> np.ndarray:
        """K, shape (3, 3)."""
        return np.array([[self.fx_px, 0.0, self.cx_px],
                         [0.0, self.fy_px, self.cy_px],
                         [0.0, 0.0, 1.0]])

    def dist_array(self) -> np.ndarray:
        """Distortion coefficients, shape (5,)."""
        return np.asarray(self.dist_coeffs, dtype=float)

    # -- file I/O --------------------------------------------------------------------
    def to_json_dict(self) -> dict:
        d = to_dict(self)
        return {"format": CALIBRATION_FORMAT, "version": CALIBRATION_VERSION, **d}

    @classmethod
    def from_json_dict(cls, data: dict, where: str = "calibration") -> "CameraCalibration":
        """Strictly build from a parsed JSON object; raises CalibrationError naming `where`."""
        if not isinstance(data, dict):
            raise CalibrationError(f"{where}: expected a JSON object, got {type(data).__name__}")
        data = dict(data)
        fmt = data.pop("format", None)
        ver = data.pop("version", None)
        if fmt != CALIBRATION_FORMAT:
            raise CalibrationError(f"{where}: not a bfly camera calibration "
                                   f"(format {fmt!r}, expected {CALIBRATION_FORMAT!r})")
        if ver != CALIBRATION_VERSION:
            raise CalibrationError(f"{where}: unsupported calibration version {ver!r} "
                                   f"(this build reads version {CALIBRATION_VERSION})")
        missing = [n for n in ("width_px", "height_px", "fx_px", "fy_px", "cx_px", "cy_px",
                               "dist_coeffs", "rvec_rad", "tvec_m") if n not in data]
        if missing:
            raise CalibrationError(f"{where}: missing key(s) {', '.join(missing)}")
        try:
            return from_dict(cls, data, "calibration")
        except ConfigError as exc:
            raise CalibrationError(f"{where}: {exc}") from None

    def save(self, path: str | Path) -> None:
        """Write as JSON (atomically: a temp file renamed into place)."""
        from gains.files import atomic_write
        atomic_write(path, json.dumps(self.to_json_dict(), indent=2) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> "CameraCalibration":
        """Read a JSON calibration; a missing, malformed or invalid file raises CalibrationError."""
        p = Path(path)
        try:
            text = p.read_text()
        except FileNotFoundError:
            raise CalibrationError(f"calibration file not found: {p}") from None
        except OSError as exc:
            raise CalibrationError(f"cannot read calibration file {p}: {exc}") from None
        try:
            data = json.loads(text, parse_constant=_refuse_constant)
        except (json.JSONDecodeError, ValueError) as exc:
            raise CalibrationError(f"{p}: not valid JSON: {exc}") from None
        return cls.from_json_dict(data, str(p))


def _refuse_constant(name: str):
    raise ValueError(f"non-finite number {name} in JSON")


def default_sim_calibration(width_px: int = 640, height_px: int = 480,
                            distance_m: float = 0.6,
                            dist_coeffs=(-0.04, 0.01, 0.0, 0.0, 0.0)) -> CameraCalibration:
    """The simulated camera: face-on, `distance_m` in front of the pivot, pivot at the centre.

    The focal length scales with the image height so that the frame and ball (at most
    ~0.18 m from the pivot) fill about 80 % of the image height: f = 640 px at 480 rows
    (960 px at 720 rows). Mild barrel distortion by default.
    """
    f = 640.0 * height_px / 480.0 * distance_m / 0.6
    return CameraCalibration(
        width_px=width_px, height_px=height_px, fx_px=f, fy_px=f,
        cx_px=(width_px - 1) / 2.0, cy_px=(height_px - 1) / 2.0,
        dist_coeffs=tuple(float(x) for x in dist_coeffs),
        rvec_rad=(math.pi, 0.0, 0.0), tvec_m=(0.0, 0.0, float(distance_m)),
        source="default simulated camera")


class CameraModel:
    """Projection maths for one `CameraCalibration` (arrays cached)."""

    def __init__(self, calib: CameraCalibration) -> None:
        self.calib = calib
        self.K = calib.camera_matrix()
        self.dist = calib.dist_array()
        self.rvec = np.asarray(calib.rvec_rad, dtype=float).reshape(3, 1)
        self.tvec = np.asarray(calib.tvec_m, dtype=float).reshape(3, 1)
        self.R, _ = cv2.Rodrigues(self.rvec)
        self._criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 40, 1e-12)

    def plane_to_pixel(self, points) -> np.ndarray:
        """Plane points (N, 2) [z = 0] or (N, 3), m -> pixels (N, 2) (distortion applied)."""
        p = np.asarray(points, dtype=float)
        p = np.atleast_2d(p)
        if p.shape[1] == 2:
            p = np.hstack([p, np.zeros((p.shape[0], 1))])
        img, _ = cv2.projectPoints(p.reshape(-1, 1, 3), self.rvec, self.tvec, self.K, self.dist)
        return img.reshape(-1, 2)

    def pixel_to_plane(self, pixels, z_m: float = 0.0) -> np.ndarray:
        """Pixels (N, 2) -> plane points (N, 2) on the plane z = z_m (undistort, ray-plane).

        Rays parallel to the plane (never for a face-on camera) give NaN.
        """
        px = np.atleast_2d(np.asarray(pixels, dtype=float)).reshape(-1, 1, 2)
        n = cv2.undistortPoints(px, self.K, self.dist, None, None, None, self._criteria)
        n = n.reshape(-1, 2)
        d = np.hstack([n, np.ones((n.shape[0], 1))]).T          # rays in camera frame (3, N)
        # camera centre in plane coords: C = -R^T t; ray direction in plane: R^T d
        C = (-self.R.T @ self.tvec).ravel()
        dp = self.R.T @ d                                         # (3, N)
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (z_m - C[2]) / dp[2]
        lam = np.where(np.abs(dp[2]) > 1e-12, lam, np.nan)
        X = C[:, None] + lam * dp
        return X[:2].T

    def pixels_per_metre(self, plane_xy=(0.0, 0.0)) -> float:
        """Local image scale at a plane point, px/m (mean of the two axes)."""
        x, y = float(plane_xy[0]), float(plane_xy[1])
        h = 1e-3
        p = self.plane_to_pixel([[x, y], [x + h, y], [x, y + h]])
        return 0.5 * (np.hypot(*(p[1] - p[0])) + np.hypot(*(p[2] - p[0]))) / h

    def pivot_pixel(self) -> np.ndarray:
        """The pivot's pixel (2,)."""
        return self.plane_to_pixel([[0.0, 0.0]])[0]


def wrap_pi(a):
    """Angle(s) wrapped to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


def inertial_angle(x_m, y_m):
    """a = atan2(x_b, y_b): polar angle in the plane from +y towards +x, rad in (-pi, pi]."""
    return np.arctan2(x_m, y_m)


def unwrap_near(angle, reference):
    """The branch angle + 2 pi k nearest `reference` (rad)."""
    return reference + wrap_pi(np.asarray(angle) - reference)


def varphi_from_plane(x_m: float, y_m: float, vartheta_rad: float,
                      reference_rad: float | None = None) -> float:
    """The ball's polar angle in the frame: varphi = vartheta + atan2(x_b, y_b), unwrapped.

    With `reference_rad` (a prediction or the previous value) the branch nearest it is
    returned; without, the branch with varphi - vartheta in (-pi, pi].
    """
    phi = float(vartheta_rad) + float(inertial_angle(x_m, y_m))
    if reference_rad is None:
        return phi
    return float(unwrap_near(phi, float(reference_rad)))


def ball_centre_plane(path, vartheta_rad, varphi_rad) -> np.ndarray:
    """Ball centre in the plane p = R(vartheta) r(varphi) e(varphi), m; shape (..., 2).

    `path` is a `gains.models.centre_path.CentrePath`; angles broadcast.
    """
    th = np.asarray(vartheta_rad, dtype=float)
    ph = np.asarray(varphi_rad, dtype=float)
    r = path.r(ph)
    rx, ry = r * np.sin(ph), r * np.cos(ph)
    c, s = np.cos(th), np.sin(th)
    return np.stack([c * rx - s * ry, s * rx + c * ry], axis=-1)


def path_deviation_m(path, vartheta_rad: float, x_m, y_m):
    """Signed radial distance of plane point(s) from the centre path rotated by vartheta, m.

    Positive outside the path. Used as a prior: the ball centre lies on the path.
    """
    c, s = math.cos(vartheta_rad), math.sin(vartheta_rad)
    x = np.asarray(x_m, dtype=float)
    y = np.asarray(y_m, dtype=float)
    qx, qy = c * x + s * y, -s * x + c * y               # R(-vartheta) p
    return np.hypot(qx, qy) - path.r(np.arctan2(qx, qy))
