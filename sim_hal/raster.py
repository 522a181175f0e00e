"""Anti-aliased drawing for the simulated camera: discs by their exact pixel coverage,
and the sub-pixel shift of the cv2 polygon fills."""
from __future__ import annotations

import math

import numpy as np

#: sub-pixel bits for the cv2 polygon fills (coordinates scaled by 2**SHIFT)
SHIFT = 4
ONE = 1 << SHIFT


def disc_coverage(dx: np.ndarray, dy: np.ndarray, radius_px: float) -> np.ndarray:
    """Area of each pixel (the unit square centred at offset (dx, dy) px from the disc's
    centre) covered by a disc of radius `radius_px`: values in [0, 1], shape of dx.

    Exact for a straight edge (the pixel box seen along the edge normal n is a trapezoid,
    the sum of two uniforms of widths |n_x| and |n_y|), plus the mean curvature term
    1/(24 d) (d = distance to the centre). The drawn disc's intensity centroid sits at
    its centre to ~1e-3 px and its area is pi r^2, whatever the sub-pixel position.
    (cv2.circle with LINE_AA draws an inscribed polygon with an AA outline: its centroid
    wanders by ~0.02 px with the sub-pixel phase and it is ~0.6 px too wide.)
    """
    return _coverage(radius_px, *_disc_geometry(dx, dy))


def _disc_geometry(dx, dy):
    """Per pixel: (d + curvature term, a, b) with a >= b the |components| of the normal."""
    d = np.hypot(dx, dy)
    inv = 1.0 / np.maximum(d, 1e-9)
    ax, ay = np.abs(dx) * inv, np.abs(dy) * inv
    a, b = np.maximum(ax, ay), np.minimum(ax, ay)
    a[d < 1e-9] = 1.0                                      # the centre pixel: any normal
    return d + np.minimum(inv, 1.0) / 24.0, a, b


def _coverage(radius_px, d_eff, a, b):
    """Pixel coverage for signed distance radius - d_eff (arrays broadcast): the CDF of
    the trapezoid on [-(a+b)/2, (a+b)/2] (a rising ramp of width b, a top of width a - b
    and height 1/a, a falling ramp of width b)."""
    s = radius_px - d_eff
    t_up = np.clip(s + 0.5 * (a + b), 0.0, b)
    t_mid = np.clip(s + 0.5 * (a - b), 0.0, a - b)
    t_dn = np.clip(s - 0.5 * (a - b), 0.0, b)
    cov = (t_up * t_up + t_dn * (2.0 * b - t_dn)) / (2.0 * np.maximum(a * b, 1e-12))
    cov += t_mid / a
    return np.clip(cov, 0.0, 1.0, out=cov)


def draw_discs(img: np.ndarray, u: float, v: float, rings) -> None:
    """Paint concentric discs centred at pixel (u, v) into uint8 `img` (H, W), in place.

    rings: sequence of (radius_px, level), painted in order (each over the previous), each
    anti-aliased by its exact pixel coverage (`disc_coverage`) and composited as
    level * cov + below * (1 - cov).
    """
    r_max = max(r for r, _ in rings)
    H, W = img.shape
    x0, x1 = max(0, math.floor(u - r_max - 1)), min(W, math.ceil(u + r_max + 2))
    y0, y1 = max(0, math.floor(v - r_max - 1)), min(H, math.ceil(v + r_max + 2))
    if x1 <= x0 or y1 <= y0:
        return
    dx = (np.arange(x0, x1, dtype=float) - u)[None, :].repeat(y1 - y0, 0)
    dy = (np.arange(y0, y1, dtype=float) - v)[:, None].repeat(x1 - x0, 1)
    d_eff, a, b = _disc_geometry(dx, dy)
    radii = np.array([float(r) for r, _ in rings])[:, None, None]
    covs = _coverage(radii, d_eff[None], a[None], b[None])       # all rings at once
    win = img[y0:y1, x0:x1].astype(float)
    for cov, (_, level) in zip(covs, rings):
        win += cov * (float(level) - win)
    img[y0:y1, x0:x1] = np.clip(np.rint(win), 0, 255).astype(np.uint8)
