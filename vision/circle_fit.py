"""Circle fitting for the ball tracker: sub-pixel edge points and robust circles.

Pure numerics on edge points in pixels (no state, no image I/O besides reading the grey
frame in `area_edges`): `coarse_edge_radii` (level crossings on ray profiles),
`area_edges` (exact sub-pixel edges from pixel sums),
`robust_circle` (radius-constrained 3-point RANSAC, then least squares), `refine_circle`,
`trim_arc_ends` (drop the inliers at an occluder's edge), `kasa` (algebraic fit) and
`geometric_circle` (Gauss-Newton). Used by `vision.tracker.BallTracker`.
"""
from __future__ import annotations

import math

import numpy as np

#: samples either side of a coarse edge where the local levels are read (~2.4 px at R=18)
_EDGE_SPAN = 3


def coarse_edge_radii(prof, first_b, j, s):
    """Coarse sub-pixel edge radius on each ray (n,), given the first dark sample j.

    prof: (n, m) grey levels along n rays at the evenly spaced radii s (m,) px; first_b,
    j: (n,) index of the first bright sample and of the first dark one after it.

    The level is re-taken locally: the midpoint of the profile `_EDGE_SPAN` samples
    inside and outside the coarse crossing, so a dimmer limb or a brighter
    surrounding (plate vs background) does not bias the edge (and the centre).
    """
    m = prof.shape[1]
    rows = np.arange(prof.shape[0])
    jin = np.maximum(j - _EDGE_SPAN, first_b)
    jout = np.minimum(j + _EDGE_SPAN - 1, m - 1)
    lvl = 0.5 * (prof[rows, jin] + prof[rows, jout])
    # first sample below the local level, searching from jin
    win = np.clip(jin[:, None] + np.arange(2 * _EDGE_SPAN)[None, :], 0, m - 1)
    pw = prof[rows[:, None], win]
    below = pw < lvl[:, None]
    below[:, 0] = False
    i = np.argmax(below, axis=1)
    found = below[rows, i]
    jj = np.where(found, win[rows, i], j)
    lvl = np.where(found, lvl, 0.5 * (prof[rows, j - 1] + prof[rows, j]))
    p_hi, p_lo = prof[rows, jj - 1], prof[rows, jj]
    frac = np.clip((p_hi - lvl) / np.maximum(p_hi - p_lo, 1e-6), 0.0, 1.0)
    return s[jj - 1] + frac * (s[1] - s[0])


def robust_circle(x, y, triples, radius_px: float, radius_tolerance: float, inlier_px: float,
                  coarse: bool = False, init=None):
    """RANSAC (radius-constrained 3-point circles) + least squares on inliers.

    Returns (cx, cy, r, inlier mask (n,), rms) or None; with `coarse`, the best
    RANSAC circle itself (no least squares; rms is NaN); with `init` (cx, cy, r), no
    RANSAC: the least squares start from that circle and its inliers.

    x, y: edge points (n,) px; triples: (k, 3) uniform [0, 1) numbers choosing the RANSAC
    triples; radius_px: the expected radius, +- radius_tolerance (fraction); inlier_px: a
    point is an inlier within this distance of the circle.
    """
    if init is not None:
        cx0, cy0, r0 = init
        inl = np.abs(np.hypot(x - cx0, y - cy0) - r0) < inlier_px
        return refine_circle(x, y, inl, cx0, cy0, r0, inlier_px)
    R = radius_px
    n = x.size
    tri = np.minimum((triples * n).astype(int), n - 1)
    a, b, d = tri[:, 0], tri[:, 1], tri[:, 2]
    ax, ay, bx, by, cx, cy = x[a], y[a], x[b], y[b], x[d], y[d]
    D = 2.0 * (ax * (by - cy) + bx * (cy - ay) + cx * (ay - by))
    good = np.abs(D) > 1e-6 * R * R
    a2, b2, c2 = ax * ax + ay * ay, bx * bx + by * by, cx * cx + cy * cy
    with np.errstate(divide="ignore", invalid="ignore"):
        ux = (a2 * (by - cy) + b2 * (cy - ay) + c2 * (ay - by)) / D
        uy = (a2 * (cx - bx) + b2 * (ax - cx) + c2 * (bx - ax)) / D
    rr = np.hypot(ax - ux, ay - uy)
    good &= np.abs(rr / R - 1.0) <= radius_tolerance
    if not np.any(good):
        # fall back on the algebraic fit of all points
        sol = kasa(x, y)
        if sol is None:
            return None
        ux, uy, rr = (np.array([v]) for v in sol)
        good = np.array([True])
    ux, uy, rr = ux[good], uy[good], rr[good]
    dist = np.abs(np.hypot(x[None, :] - ux[:, None], y[None, :] - uy[:, None]) - rr[:, None])
    score = np.count_nonzero(dist < inlier_px, axis=1)
    best = int(np.argmax(score))
    inl = dist[best] < inlier_px
    cx0, cy0, r0 = float(ux[best]), float(uy[best]), float(rr[best])
    if coarse:
        return cx0, cy0, r0, inl, math.nan
    return refine_circle(x, y, inl, cx0, cy0, r0, inlier_px)


def refine_circle(x, y, inl, cx0, cy0, r0, inlier_px: float):
    """Two rounds of least squares on the inliers + re-selected inliers:
    (cx, cy, r, inlier mask, rms) or None (inliers: within inlier_px of the circle)."""
    for _ in range(2):
        if np.count_nonzero(inl) < 3:
            return None
        sol = geometric_circle(x[inl], y[inl], cx0, cy0, r0)
        if sol is None:
            return None
        cx0, cy0, r0 = sol
        res = np.abs(np.hypot(x - cx0, y - cy0) - r0)
        inl = res < inlier_px
    if np.count_nonzero(inl) < 3:
        return None
    rms = float(np.sqrt(np.mean(res[inl] ** 2)))
    return cx0, cy0, r0, inl, rms


def trim_arc_ends(x, y, rays, circ, n_rays: int, min_inlier_fraction: float):
    """Drop the inliers next to a gap in the outline, then refit.

    x, y: edge points (n,) px; rays: their ray indices (n,) in 0..n_rays-1 (n_rays rays
    evenly spaced); circ: the
    `robust_circle` result. An inlier ray whose neighbour ray is not an inlier (no
    edge, or an outlier: an occluder such as the front plate) sits at the end of a
    visible arc, where the occluding edge meets the ball's outline within the edge
    window: its edge is biased inward (the ray meets the occluder's edge just inside
    the outline) or by the occluder's level. Kept, such points pull the centre away
    from the occluder by a few hundredths of a pixel, in the direction of the
    occluder's normal. Returns circ refitted on the remaining inliers (unchanged when
    there is no gap, e.g. an unoccluded ball; or when fewer than half the minimum inlier
    count would remain), or None if the refit fails. The caller's acceptance counts the
    inliers before trimming.
    """
    cx0, cy0, r0, inl, rms = circ
    full = np.zeros(n_rays + 2, bool)              # cyclic: full[0], full[-1] wrap
    full[1 + rays[inl]] = True
    full[0], full[-1] = full[n_rays], full[1]
    keep = full[1:-1] & full[:-2] & full[2:]
    if np.count_nonzero(keep) == np.count_nonzero(inl):
        return circ
    inl2 = inl & keep[rays]
    if np.count_nonzero(inl2) < max(6, 0.5 * min_inlier_fraction * n_rays):
        return circ                    # too little left: keep all (a poor detection)
    sol = geometric_circle(x[inl2], y[inl2], cx0, cy0, r0)
    if sol is None:
        return None
    cx1, cy1, r1 = sol
    res = np.abs(np.hypot(x[inl2] - cx1, y[inl2] - cy1) - r1)
    return cx1, cy1, r1, inl2, float(np.sqrt(np.mean(res ** 2)))


def area_edges(gray, px, py, cu, cv_, half: int, min_step: float):
    """Sub-pixel edge points from pixel sums along one row or column each.

    gray: (H, W) uint8; px, py: coarse edge points (n,), px; (cu, cv_): a centre estimate
    (the edge normal at a point is taken along the line from it). For each point, a run
    of the nearest row (normal closer to x) or column, from `half` pixels inside the
    coarse point to `half` + 1 outside, ordered from inside to outside, has the inside
    level A (first pixel) and the outside level B (mean of the last two, which must agree:
    a flat outside); the edge crosses the run's centre line at
        (first pixel's inner border) + sum_i (p_i - B) / (A - B)   [px along the run].
    For a straight edge imaged with any pixel-area (box) response, plus any blur that fits
    in the run, this is exact whatever the sub-pixel phase and orientation, unlike a
    level crossing of interpolated samples (biased by up to ~0.1 px with the phase,
    coherently along the near-axis-aligned parts of the outline, i.e. ~0.02 px in the
    centre). A curved edge adds ~1/(24 R) px.

    Returns (x, y, ok): refined points (n,) px and a mask of usable ones (run inside the
    image, A - B >= min_step, a flat outside, the crossing inside the run).
    """
    H, W = gray.shape
    nx, ny = px - cu, py - cv_
    row = np.abs(nx) >= np.abs(ny)
    sgn = np.where(row, np.sign(nx), np.sign(ny)).astype(np.int64)
    sgn[sgn == 0] = 1
    along = np.rint(np.where(row, px, py)).astype(np.int64)
    across = np.rint(np.where(row, py, px)).astype(np.int64)
    steps = np.arange(-half, half + 2)
    pos = along[:, None] + sgn[:, None] * steps[None, :]          # inside -> outside
    xs = np.where(row[:, None], pos, across[:, None])
    ys = np.where(row[:, None], across[:, None], pos)
    inside = ((xs.min(axis=1) >= 0) & (xs.max(axis=1) < W)
              & (ys.min(axis=1) >= 0) & (ys.max(axis=1) < H))
    p = gray[np.clip(ys, 0, H - 1), np.clip(xs, 0, W - 1)].astype(np.float64)
    a, b = p[:, 0], 0.5 * (p[:, -1] + p[:, -2])
    step = a - b
    ok = inside & (step >= min_step) & (np.abs(p[:, -1] - p[:, -2]) <= 0.05 * step)
    d = (p - b[:, None]).sum(axis=1) / np.where(ok, step, 1.0)  # px from the inner border
    ok &= (d > 0.5) & (d < 2 * half + 0.5)
    e = along - sgn * (half + 0.5) + sgn * d
    return np.where(row, e, across), np.where(row, across, e), ok


def kasa(x, y):
    """Algebraic circle fit (cx, cy, r) or None."""
    A = np.stack([x, y, np.ones_like(x)], axis=1)
    rhs = x * x + y * y
    try:
        sol, *_ = np.linalg.lstsq(A, rhs, rcond=None)
    except np.linalg.LinAlgError:
        return None
    cx, cy = 0.5 * sol[0], 0.5 * sol[1]
    r2 = sol[2] + cx * cx + cy * cy
    if r2 <= 0:
        return None
    return float(cx), float(cy), float(math.sqrt(r2))


def geometric_circle(x, y, cx, cy, r, iters: int = 3):
    """Gauss-Newton on sum (|p - c| - r)^2 from (cx, cy, r). Returns (cx, cy, r) or None."""
    for _ in range(iters):
        dx, dy = x - cx, y - cy
        d = np.hypot(dx, dy)
        if np.any(d < 1e-9):
            return None
        gx, gy = dx / d, dy / d                    # minus the Jacobian columns
        res = d - r
        n = float(d.size)
        sxx, sxy, syy = gx @ gx, gx @ gy, gy @ gy
        sx, sy = gx.sum(), gy.sum()
        A = np.array([[sxx, sxy, sx], [sxy, syy, sy], [sx, sy, n]])
        b = np.array([gx @ res, gy @ res, res.sum()])
        try:
            step = np.linalg.solve(A, b)
        except np.linalg.LinAlgError:
            return None
        cx, cy, r = cx + step[0], cy + step[1], r + step[2]
        if abs(step[0]) + abs(step[1]) + abs(step[2]) < 1e-4:
            break
    return float(cx), float(cy), float(r)
