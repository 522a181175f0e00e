"""Calibration targets for the simulated camera: checkerboards rendered through a
`CameraCalibration` (for `bfly calibrate` and its tests), their poses and true corners."""
from __future__ import annotations

import cv2
import numpy as np

from sim_hal.raster import ONE, SHIFT
from vision.geometry import CameraCalibration, CameraModel


def board_pose_in_plane(plane_calib: CameraCalibration, origin_xy_m, z_m: float = 0.0):
    """(rvec, tvec) board -> camera of a board lying in the robot plane.

    The board's first inner corner sits at plane point (origin_xy_m, z_m); its x axis along
    the plane's +x, its y axis along the plane's -y (down), so it reads upright.
    """
    Rp, _ = cv2.Rodrigues(np.asarray(plane_calib.rvec_rad, float))
    tp = np.asarray(plane_calib.tvec_m, float)
    M = np.diag([1.0, -1.0, -1.0])
    o = np.array([origin_xy_m[0], origin_xy_m[1], z_m], float)
    rvec, _ = cv2.Rodrigues(Rp @ M)
    return rvec.ravel(), Rp @ o + tp


def render_checkerboard(camera: CameraCalibration, cols: int, rows: int, square_m: float,
                        rvec, tvec, *, noise_std: float = 2.0, seed: int = 0,
                        blur_sigma_px: float = 0.6, background_level: int = 60,
                        white_level: int = 220, black_level: int = 30) -> np.ndarray:
    """A checkerboard target (cols x rows inner corners) at pose (rvec, tvec) board->camera.

    Board coordinates: inner corner (i, j) at (i * square_m, j * square_m, 0); one square of
    white margin around the pattern. Returns (H, W) uint8.
    """
    model = CameraModel(camera)
    H, W = camera.height_px, camera.width_px
    img = np.full((H, W), background_level, np.uint8)
    rvec = np.asarray(rvec, float).reshape(3, 1)
    tvec = np.asarray(tvec, float).reshape(3, 1)

    def quad(x0, y0, x1, y1, n=8):
        f = np.linspace(0, 1, n, endpoint=False)
        edges = [np.stack([x0 + (x1 - x0) * f, np.full(n, y0)], 1),
                 np.stack([np.full(n, x1), y0 + (y1 - y0) * f], 1),
                 np.stack([x1 - (x1 - x0) * f, np.full(n, y1)], 1),
                 np.stack([np.full(n, x0), y1 - (y1 - y0) * f], 1)]
        P = np.vstack(edges)
        P = np.hstack([P, np.zeros((P.shape[0], 1))])
        px, _ = cv2.projectPoints(P.reshape(-1, 1, 3), rvec, tvec, model.K, model.dist)
        return np.rint(px.reshape(-1, 2) * ONE).astype(np.int32)

    s = square_m
    cv2.fillPoly(img, [quad(-2 * s, -2 * s, (cols + 1) * s, (rows + 1) * s, 32)],
                 white_level, cv2.LINE_AA, SHIFT)
    for a in range(-1, cols):
        for b in range(-1, rows):
            if (a + b) % 2 == 0:
                cv2.fillPoly(img, [quad(a * s, b * s, (a + 1) * s, (b + 1) * s)],
                             black_level, cv2.LINE_AA, SHIFT)
    if blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_sigma_px)
    if noise_std > 0:
        rng = np.random.default_rng(seed)
        img = np.clip(img + rng.normal(0, noise_std, img.shape), 0, 255).astype(np.uint8)
    return img


def board_corners_true(camera: CameraCalibration, cols: int, rows: int, square_m: float,
                       rvec, tvec) -> np.ndarray:
    """True pixel positions (cols*rows, 2) of the inner corners, row by row."""
    model = CameraModel(camera)
    j, i = np.mgrid[0:rows, 0:cols]
    P = np.stack([i.ravel() * square_m, j.ravel() * square_m, np.zeros(i.size)], 1)
    px, _ = cv2.projectPoints(P.reshape(-1, 1, 3), np.asarray(rvec, float).reshape(3, 1),
                              np.asarray(tvec, float).reshape(3, 1), model.K, model.dist)
    return px.reshape(-1, 2)
