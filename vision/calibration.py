"""Camera calibration from checkerboard images: intrinsics, distortion, the robot plane.

1. Intrinsics and distortion: inner corners of a `cols x rows` checkerboard found in each
   image (cv2.findChessboardCorners + cornerSubPix), then cv2.calibrateCamera.
2. The robot plane's pose: one image of the board lying in the robot plane, upright as
   the camera sees it (its first inner corner top-left, rows running right, columns
   running down), its first inner corner at a known plane point `pivot_offset_xy_m`
   (x right, y up from the pivot) and depth `board_z_m` (towards the camera from the ball
   centre plane; e.g. a board pressed on the front plate's face). solvePnP (IPPE, then
   Levenberg-Marquardt) with the intrinsics gives plane -> camera.

RMS reprojection errors (px) are reported for both steps. Errors name the image.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np

from vision.geometry import CalibrationError, CameraCalibration

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)


@dataclass(frozen=True)
class BoardSpec:
    """A checkerboard: inner corners cols x rows, square side square_m (m)."""

    cols: int
    rows: int
    square_m: float

    def __post_init__(self):
        if self.cols < 3 or self.rows < 3:
            raise ValueError(f"board needs >= 3x3 inner corners, got {self.cols}x{self.rows}")
        if not self.square_m > 0:
            raise ValueError(f"square_m must be > 0, got {self.square_m}")

    def object_points(self) -> np.ndarray:
        """Board coordinates of the inner corners (cols*rows, 3), row by row, m."""
        j, i = np.mgrid[0:self.rows, 0:self.cols]
        return np.stack([i.ravel() * self.square_m, j.ravel() * self.square_m,
                         np.zeros(i.size)], axis=1).astype(np.float32)

    def plane_points(self, pivot_offset_xy_m, board_z_m: float = 0.0) -> np.ndarray:
        """Plane coordinates (cols*rows, 3) of the corners of an upright board in the plane."""
        obj = self.object_points().astype(float)
        ox, oy = float(pivot_offset_xy_m[0]), float(pivot_offset_xy_m[1])
        return np.stack([ox + obj[:, 0], oy - obj[:, 1], np.full(len(obj), board_z_m)], axis=1)


@dataclass(frozen=True)
class CalibrationResult:
    """calibration: the record to save; intrinsics_rms_px over n_views; plane_rms_px of
    the plane pose; per_view_rms_px: reprojection RMS of each intrinsics view."""

    calibration: CameraCalibration
    intrinsics_rms_px: float
    plane_rms_px: float
    n_views: int
    per_view_rms_px: tuple[float, ...]


def find_board(gray: np.ndarray, board: BoardSpec) -> np.ndarray | None:
    """Sub-pixel inner corners (cols*rows, 2) as returned by OpenCV, or None if not found."""
    if gray.ndim == 3:
        gray = cv2.cvtColor(gray, cv2.COLOR_BGR2GRAY)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, corners = cv2.findChessboardCorners(gray, (board.cols, board.rows), flags=flags)
    if not ok or corners is None or len(corners) != board.cols * board.rows:
        return None
    corners = cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), _SUBPIX_CRITERIA)
    return corners.reshape(-1, 2).astype(np.float64)


def upright_order(corners: np.ndarray, board: BoardSpec) -> np.ndarray:
    """Corners reordered so the first is top-left, rows run right, columns run down.

    OpenCV may return the grid rotated by 180 degrees; anything else (a board turned by
    about 90 degrees) raises CalibrationError.
    """
    g = corners.reshape(board.rows, board.cols, 2)
    for cand in (g, g[::-1, ::-1]):
        row = cand[0, -1] - cand[0, 0]
        col = cand[-1, 0] - cand[0, 0]
        if row[0] > abs(row[1]) and col[1] > abs(col[0]):
            return cand.reshape(-1, 2)
    raise CalibrationError("the plane board is not upright in the image (its rows must run "
                           "left to right and its columns top to bottom)")


def calibrate_intrinsics(images: Sequence[np.ndarray], board: BoardSpec,
                         names: Sequence[str] | None = None, fix_k3: bool = True):
    """cv2.calibrateCamera over the images in which the board is found.

    Returns (K (3, 3), dist (5,), rms_px, per_view_rms_px tuple, (width, height)).
    Raises CalibrationError if a board is missing in an image, sizes differ, or fewer
    than 3 views remain.
    """
    names = list(names) if names is not None else [f"image {i}" for i in range(len(images))]
    if len(images) < 3:
        raise CalibrationError(f"need at least 3 checkerboard images, got {len(images)}")
    size = None
    obj, img_pts = [], []
    missing = []
    for im, name in zip(images, names):
        h, w = im.shape[:2]
        if size is None:
            size = (w, h)
        elif size != (w, h):
            raise CalibrationError(f"{name}: image is {w}x{h}, the others are {size[0]}x{size[1]}")
        c = find_board(im, board)
        if c is None:
            missing.append(name)
            continue
        obj.append(board.object_points())
        img_pts.append(c.astype(np.float32).reshape(-1, 1, 2))
    if missing:
        raise CalibrationError(f"no {board.cols}x{board.rows} board found in image(s): "
                               + ", ".join(missing))
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(obj, img_pts, size, None, None,
                                                     flags=flags)
    per_view = []
    for o, p, rv, tv in zip(obj, img_pts, rvecs, tvecs):
        proj, _ = cv2.projectPoints(o, rv, tv, K, dist)
        per_view.append(float(np.sqrt(np.mean(np.sum((proj - p) ** 2, axis=2)))))
    return K, np.asarray(dist, float).ravel()[:5], float(rms), tuple(per_view), size


def plane_pose(gray: np.ndarray, board: BoardSpec, K: np.ndarray, dist: np.ndarray,
               pivot_offset_xy_m=(0.0, 0.0), board_z_m: float = 0.0, name: str = "plane image"):
    """(rvec (3,), tvec (3,), rms_px) of the robot plane from an upright board in it."""
    c = find_board(gray, board)
    if c is None:
        raise CalibrationError(f"no {board.cols}x{board.rows} board found in {name}")
    c = upright_order(c, board)
    P = board.plane_points(pivot_offset_xy_m, board_z_m)
    ok, rvec, tvec = cv2.solvePnP(P, c, K, dist, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        raise CalibrationError(f"{name}: solvePnP failed")
    rvec, tvec = cv2.solvePnPRefineLM(P, c, K, dist, rvec, tvec)
    proj, _ = cv2.projectPoints(P, rvec, tvec, K, dist)
    rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - c) ** 2, axis=1))))
    return rvec.ravel(), tvec.ravel(), rms


def calibrate(images: Sequence[np.ndarray], board: BoardSpec, *,
              plane_image: np.ndarray | None = None, pivot_offset_xy_m=(0.0, 0.0),
              board_z_m: float = 0.0, names: Sequence[str] | None = None,
              plane_name: str = "plane image", fix_k3: bool = True) -> CalibrationResult:
    """Full calibration. Without `plane_image` the first image is the plane image."""
    K, dist, rms, per_view, (w, h) = calibrate_intrinsics(images, board, names, fix_k3)
    if plane_image is None:
        plane_image = images[0]
        plane_name = (list(names)[0] if names else "image 0") + " (as plane image)"
    if plane_image.shape[:2] != (h, w):
        raise CalibrationError(f"{plane_name}: size differs from the calibration images")
    rvec, tvec, prms = plane_pose(plane_image, board, K, dist, pivot_offset_xy_m,
                                  board_z_m, plane_name)
    calib = CameraCalibration(
        width_px=int(w), height_px=int(h), fx_px=float(K[0, 0]), fy_px=float(K[1, 1]),
        cx_px=float(K[0, 2]), cy_px=float(K[1, 2]),
        dist_coeffs=tuple(float(x) for x in dist),
        rvec_rad=tuple(float(x) for x in rvec), tvec_m=tuple(float(x) for x in tvec),
        rms_reprojection_px=float(max(rms, prms)),
        source=f"bfly calibrate: {len(per_view)} views, board {board.cols}x{board.rows} "
               f"@ {board.square_m} m, plane rms {prms:.3f} px")
    return CalibrationResult(calib, rms, prms, len(per_view), per_view)
