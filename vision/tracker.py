"""The ball tracker: finds the ball's image centre with sub-pixel accuracy, fast.

Assumed appearance (what `sim_hal.camera` renders and a lab rig should provide): a fixed
camera facing the robot, a dark background, a matte grey front plate, and a light (white)
ball, brighter than the plate. The front plate hides the cap of the ball inside the rim,
so the visible ball is a disc with a chord cut off; other objects may hide more of it.

Method (per frame, grey uint8 image; a BGR frame is converted):

1. Window: a region of interest (ROI) around the predicted centre (constant-velocity
   prediction from the last detections), or the whole frame when there is no prediction,
   the ROI failed, or the ball was lost.
2. Segmentation: a threshold between the ball and the brightest of its surroundings, from
   the levels measured on the last detection (ROI), or a two-stage isodata threshold of
   the frame's histogram (full frame; invariant to gain/offset changes). Connected
   components are candidates if their area and box fit a ball of the expected radius.
3. Sub-pixel fit of each candidate (nearest the prediction first): `n_rays` rays from
   the candidate's centroid are sampled (bilinear); on each, a coarse edge is where the
   profile first falls, after being bright, through the midpoint between the ball's level
   and that ray's outside level (linear interpolation; ~0.05 px, biased with the
   sub-pixel phase). A coarse circle is fitted robustly (3-point RANSAC with the radius
   known to +-tolerance, then least squares on the inliers). Each edge point is then
   re-measured from the pixel sum of a short run of its row or column across the edge
   (`vision.circle_fit.area_edges`: exact for a pixel-area response, any phase), the circle is fitted
   again, and the inliers next to a gap in the outline (where an occluder's edge meets
   it, within the edge window) are dropped before the final least squares. Edges of
   occluders (the plate's rim, a cable) are outliers rather than averaged in; a second
   pass of rays starts from the fitted centre when the first moved far.
4. Validation: radius, inlier count, residual, the gate around the prediction and an
   optional caller `accept(u, v)` prior (e.g. "lies on the centre path"). A rejected
   candidate is never averaged in; the next one is tried.

Outputs a `Detection` (pixel centre, radius, quality 0..1) or None. Not thread-safe; one
tracker per camera. Timing: see `tools.bench_vision`.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable

import cv2
import numpy as np

from vision.circle_fit import area_edges, coarse_edge_radii, robust_circle, trim_arc_ends

Accept = Callable[[float, float], bool]

@dataclass(frozen=True)
class TrackerConfig:
    """Tracker tuning. Lengths in px; `*_frac` relative to the ball's image radius R.

    ball_radius_px: expected image radius R of the ball.
    radius_tolerance: accepted |R_fit / R - 1|.
    n_rays: edge rays per fit. edge_inlier_px: RANSAC / inlier distance.
    min_inlier_fraction: inliers / n_rays needed (the plate alone hides ~30 % of the
      outline). max_residual_px: RMS of inlier distances allowed.
    roi_margin_px: ROI half size = 1.9 R + margin + |v| dt / 2.
    gate_frac: max distance (in R) of a detection from the prediction, plus half the
      predicted displacement, plus 0.3 R per missed frame.
    max_coast_frames: frame intervals without a detection after which the prediction is
      dropped (full-frame search without a gate; use a prior against look-alikes).
    acquire_downsample: 1 or 2; full-frame segmentation runs at 1/ds resolution.
    max_candidates: candidates fitted per window.
    ransac_triples, seed: the fixed (seeded) 3-point samples of the circle RANSAC.
    edge_window_px: W, the pixel run of one row or column (W pixels inside the coarse
      edge, W + 1 outside) whose sum locates each edge point (`vision.circle_fit.area_edges`); the run
      must span the edge's blur and start inside the ball's outer ring (W <= ~0.2 R - 1
      with the simulated limb rings).
    """

    ball_radius_px: float = 18.0
    radius_tolerance: float = 0.2
    n_rays: int = 64
    edge_inlier_px: float = 0.7
    min_inlier_fraction: float = 0.3
    max_residual_px: float = 0.8
    roi_margin_px: float = 8.0
    gate_frac: float = 1.0
    max_coast_frames: int = 6
    acquire_downsample: int = 2
    max_candidates: int = 6
    ransac_triples: int = 48
    seed: int = 0
    edge_window_px: int = 2

    def __post_init__(self):
        if not 3.0 <= self.ball_radius_px <= 500.0:
            raise ValueError(f"ball_radius_px must be in [3, 500], got {self.ball_radius_px}")
        if not 0 < self.radius_tolerance < 1:
            raise ValueError("radius_tolerance must be in (0, 1)")
        if self.n_rays < 16:
            raise ValueError("n_rays must be >= 16")
        if self.acquire_downsample not in (1, 2):
            raise ValueError("acquire_downsample must be 1 or 2")
        if not 0 < self.min_inlier_fraction <= 1:
            raise ValueError("min_inlier_fraction must be in (0, 1]")
        if not 1 <= self.edge_window_px <= 8:
            raise ValueError("edge_window_px must be in [1, 8]")

    @classmethod
    def for_camera(cls, calib, ball_radius_m: float = 0.017, **overrides) -> "TrackerConfig":
        """Expected radius from a `CameraCalibration` (image scale near the pivot)."""
        from vision.geometry import CameraModel
        r_px = ball_radius_m * CameraModel(calib).pixels_per_metre((0.0, 0.12))
        return cls(ball_radius_px=float(r_px), **overrides)


@dataclass(frozen=True, slots=True)
class Detection:
    """A ball found in one frame.

    u_px, v_px: centre (OpenCV pixel coordinates); radius_px: fitted image radius.
    quality: 0..1 (inlier share, residual and radius agreement).
    mode: "roi" or "full" (which search found it). n_inliers / n_edges: edge points
    consistent with the circle / found (the inliers next to a gap in the outline are then
    left out of the final fit); residual_px: RMS distance of the fitted points from the
    circle.
    """

    u_px: float
    v_px: float
    radius_px: float
    quality: float
    mode: str
    n_inliers: int
    n_edges: int
    residual_px: float


@dataclass(frozen=True, slots=True)
class _Fit:
    u: float
    v: float
    r: float
    n_in: int
    n_edges: int
    rms: float
    ball_level: float
    outside_hi: float
    bg_level: float


def isodata_threshold(hist: np.ndarray, lo: int = 0) -> float:
    """Iterative intermeans threshold of hist[lo:], grey level (float)."""
    h = hist[lo:].astype(float)
    x = np.arange(lo, lo + h.size, dtype=float)
    n = h.sum()
    if n <= 0:
        return float(lo)
    t = float((h * x).sum() / n)
    for _ in range(50):
        below = x <= t
        n0, n1 = h[below].sum(), h[~below].sum()
        if n0 == 0 or n1 == 0:
            break
        t_new = 0.5 * ((h[below] * x[below]).sum() / n0 + (h[~below] * x[~below]).sum() / n1)
        if abs(t_new - t) < 0.25:
            t = t_new
            break
        t = t_new
    return t


def two_stage_threshold(gray: np.ndarray) -> float:
    """Ball threshold of a whole frame: isodata splits background / (plate + ball), a
    second isodata above it splits plate / ball. Invariant to gain and offset."""
    hist = cv2.calcHist([gray], [0], None, [256], [0, 256]).ravel()
    t1 = isodata_threshold(hist)
    return isodata_threshold(hist, int(math.floor(t1)) + 1)


class BallTracker:
    """Stateful ball tracker (ROI tracking with full-frame re-acquisition).

    track(frame, t_s=None, accept=None) -> Detection | None: frame (H, W) uint8 grey or
    (H, W, 3) BGR; t_s the exposure time (s) for the motion prediction (frame count if
    None); accept(u, v) -> bool an optional prior for candidates.
    Counters: frames, roi_hits, full_searches, misses.
    """

    def __init__(self, config: TrackerConfig | None = None) -> None:
        self.config = config or TrackerConfig()
        c = self.config
        R = c.ball_radius_px
        ang = 2 * np.pi * np.arange(c.n_rays) / c.n_rays
        self._cos, self._sin = np.cos(ang), np.sin(ang)
        m = max(16, int(math.ceil(1.4 * R / 0.8)))
        self._s = np.linspace(0.3 * R, 1.7 * R, m)            # radii sampled on a ray
        self._j_start_max = int(np.searchsorted(self._s, 0.95 * R))
        rng = np.random.default_rng(c.seed)
        self._triples = rng.random((c.ransac_triples, 3))
        self.reset()
        self.frames = self.roi_hits = self.full_searches = self.misses = 0

    def reset(self) -> None:
        """Forget the track (the next frame is searched in full)."""
        self._last = None          # (u, v, t)
        self._vel = (0.0, 0.0)     # px per time unit
        self._levels = None        # (ball, outside_hi, bg) of the last fit
        self._missed = 0
        self._frame_no = 0
        self._dt_typ = None        # typical time between consecutive detections

    # -- public ------------------------------------------------------------------------
    def predict(self, t_s: float | None = None):
        """Predicted centre (u, v) at t_s (frame count if None), or None when lost
        (no track, or more than max_coast_frames frame intervals since the last hit)."""
        if self._last is None or self._dt_typ is None:
            return None                    # lost, or one detection only (no motion yet)
        t = self._frame_no if t_s is None else t_s
        if self._frames_since(t) > self.config.max_coast_frames:
            return None
        u, v, t0 = self._last
        dt = t - t0
        return (u + self._vel[0] * dt, v + self._vel[1] * dt)

    def _frames_since(self, t: float) -> float:
        """Frame intervals elapsed since the last detection (1 = the next frame)."""
        dt_typ = self._dt_typ or math.inf
        return max(self._missed + 1.0, (t - self._last[2]) / dt_typ)

    def track(self, frame: np.ndarray, t_s: float | None = None,
              accept: Accept | None = None) -> Detection | None:
        gray = _as_gray(frame)
        self.frames += 1
        self._frame_no += 1
        t = float(self._frame_no if t_s is None else t_s)
        pred = self.predict(t)
        fit, mode = None, "roi"
        if pred is not None and self._levels is not None:
            fit = self._search_roi(gray, pred, t, accept)
        if fit is None:
            mode = "full"
            self.full_searches += 1
            fit = self._search_full(gray, pred, t, accept)
        if fit is None:
            self.misses += 1
            self._missed += 1
            if self._last is not None and self._frames_since(t) > self.config.max_coast_frames:
                self._last = None
            return None
        if mode == "roi":
            self.roi_hits += 1
        self._update(fit, t)
        return self._detection(fit, mode)

    # -- state -------------------------------------------------------------------------
    def _update(self, fit: _Fit, t: float) -> None:
        if self._last is not None:
            u0, v0, t0 = self._last
            dt = t - t0
            if dt > 0:
                if self._missed == 0:
                    self._dt_typ = dt if self._dt_typ is None else \
                        min(dt, 0.8 * self._dt_typ + 0.2 * dt)
                vu, vv = (fit.u - u0) / dt, (fit.v - v0) / dt
                if self._missed == 0:
                    self._vel = (0.3 * self._vel[0] + 0.7 * vu, 0.3 * self._vel[1] + 0.7 * vv)
                else:
                    self._vel = (vu, vv)
        else:
            self._vel = (0.0, 0.0)
        self._last = (fit.u, fit.v, t)
        self._levels = (fit.ball_level, fit.outside_hi, fit.bg_level)
        self._missed = 0

    def _detection(self, f: _Fit, mode: str) -> Detection:
        c = self.config
        R = c.ball_radius_px
        q_in = min(1.0, f.n_in / (0.55 * c.n_rays))
        q_res = math.exp(-0.5 * (f.rms / (0.5 * c.max_residual_px)) ** 2)
        q_rad = math.exp(-0.5 * ((f.r / R - 1.0) / (0.5 * c.radius_tolerance)) ** 2)
        return Detection(f.u, f.v, f.r, float(q_in * q_res * q_rad), mode, f.n_in,
                         f.n_edges, f.rms)

    def _gate_px(self, t: float) -> float:
        """Max distance of a detection from the prediction, px: gate_frac R, plus half
        the predicted displacement, plus 0.3 R per frame interval missed. The same gate
        holds in the full-frame search while there is a prediction (that search is for a
        failed ROI threshold, e.g. a lighting step, not for a jump)."""
        R = self.config.ball_radius_px
        step = math.hypot(*self._vel) * max(0.0, t - self._last[2])
        return self.config.gate_frac * R + 0.5 * step + 0.3 * R * (self._frames_since(t) - 1.0)

    # -- search --------------------------------------------------------------------------
    def _search_roi(self, gray, pred, t, accept) -> _Fit | None:
        c = self.config
        R = c.ball_radius_px
        speed = math.hypot(*self._vel) * max(0.0, t - self._last[2])
        grow = 0.3 * R * (self._frames_since(t) - 1.0)
        half = int(math.ceil(1.9 * R + c.roi_margin_px + 0.5 * speed + grow))
        H, W = gray.shape
        x0, y0 = max(0, int(pred[0]) - half), max(0, int(pred[1]) - half)
        x1, y1 = min(W, int(pred[0]) + half + 1), min(H, int(pred[1]) + half + 1)
        if x1 - x0 < R or y1 - y0 < R:
            return None
        roi = gray[y0:y1, x0:x1]
        ball, out_hi, bg = self._levels
        thr = out_hi + 0.5 * (ball - out_hi)
        thr = min(max(thr, bg + 0.35 * (ball - bg)), bg + 0.85 * (ball - bg))
        cands = self._candidates(roi, thr, 1, (x0, y0), pred)
        # last resort: rays from the prediction itself (the ball merged with a neighbour
        # or split by an occluder, so no blob has the ball's size)
        cands.append(tuple(pred))
        return self._fit_candidates(gray, cands, pred, t, accept)

    def _search_full(self, gray, pred, t, accept) -> _Fit | None:
        ds = self.config.acquire_downsample
        small = cv2.pyrDown(gray) if ds == 2 else gray
        thr = two_stage_threshold(small)
        cands = self._candidates(small, thr, ds, (0, 0), pred)
        return self._fit_candidates(gray, cands, pred, t, accept)

    def _candidates(self, img, thr, ds, offset, pred):
        """Blob centroids (full-res px) whose size fits the ball, nearest `pred` first."""
        c = self.config
        R = c.ball_radius_px / ds
        _, mask = cv2.threshold(img, thr, 255, cv2.THRESH_BINARY)
        n, _, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
        if n <= 1:
            return []
        st = stats[1:]
        area, w, h = st[:, cv2.CC_STAT_AREA], st[:, cv2.CC_STAT_WIDTH], st[:, cv2.CC_STAT_HEIGHT]
        disc = math.pi * R * R
        ok = ((area >= 0.15 * disc) & (area <= 1.5 * disc)
              & (np.maximum(w, h) <= 2.6 * R + 2) & (np.maximum(w, h) >= 0.9 * R)
              & (area >= 0.35 * w * h))
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return []
        # pyrDown's output pixel i is centred on input pixel 2 i
        pts = cents[1:][idx] * ds + np.asarray(offset, float)
        if pred is not None:
            d = np.hypot(pts[:, 0] - pred[0], pts[:, 1] - pred[1])
            order = np.argsort(d)
        else:
            # prefer the most ball-like: area closest to the expected visible area
            order = np.argsort(np.abs(area[idx] / disc - 0.8))
        return [tuple(pts[i]) for i in order[: c.max_candidates]]

    def _fit_candidates(self, gray, cands, pred, t, accept) -> _Fit | None:
        c = self.config
        R = c.ball_radius_px
        gate = self._gate_px(t) if pred is not None else math.inf
        for (u0, v0) in cands:
            if pred is not None and math.hypot(u0 - pred[0], v0 - pred[1]) > gate + R:
                continue                                  # centroid too far to be it
            if pred is not None and math.hypot(u0 - pred[0], v0 - pred[1]) < 0.5 * R:
                u0, v0 = pred                             # rays from the (better) prediction
            fit = self._fit(gray, u0, v0)
            if fit is not None and math.hypot(fit.u - u0, fit.v - v0) > 0.25 * R:
                fit2 = self._fit(gray, fit.u, fit.v)       # second pass, centred rays
                fit = fit2 if fit2 is not None else fit
            if fit is None:
                continue
            if pred is not None and math.hypot(fit.u - pred[0], fit.v - pred[1]) > gate:
                continue
            if accept is not None and not accept(fit.u, fit.v):
                continue
            return fit
        return None

    # -- the sub-pixel fit ------------------------------------------------------------------
    def _ray_profiles(self, gray, u0, v0):
        """The grey levels (n_rays, m) sampled (bilinear) along the rays from (u0, v0) px
        at the radii `self._s`, or None when the window around it is under 4 px."""
        H, W = gray.shape
        s = self._s
        mx = (u0 + np.outer(self._cos, s)).astype(np.float32)
        my = (v0 + np.outer(self._sin, s)).astype(np.float32)
        # sample a float copy of the window only (bilinear, sub-level precision)
        half = int(math.ceil(s[-1])) + 2
        x0, y0 = max(0, int(u0) - half), max(0, int(v0) - half)
        x1, y1 = min(W, int(u0) + half + 2), min(H, int(v0) + half + 2)
        if x1 - x0 < 4 or y1 - y0 < 4:
            return None
        win = gray[y0:y1, x0:x1].astype(np.float32)
        mx -= x0
        my -= y0
        return cv2.remap(win, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def _fit(self, gray, u0, v0) -> _Fit | None:
        """The sub-pixel circle fit of the candidate at (u0, v0) px (step 3 of the module
        docstring), or None."""
        c = self.config
        R = c.ball_radius_px
        prof = self._ray_profiles(gray, u0, v0)
        if prof is None:
            return None
        m = self._s.size
        inner = prof[:, : m // 3]
        ball = float(np.percentile(inner, 90))
        outside = np.median(prof[:, -4:], axis=1)
        bg = float(np.min(outside))
        contrast = ball - bg
        if contrast < 12.0:
            return None
        level = 0.5 * (ball + outside)
        ok_ray = (ball - outside) >= 0.3 * contrast
        bright = prof >= level[:, None]
        first_b = np.argmax(bright, axis=1)
        after = (~bright) & (np.arange(m)[None, :] > first_b[:, None])
        first_d = np.argmax(after, axis=1)
        valid = (ok_ray & bright.any(axis=1) & after.any(axis=1)
                 & (first_b <= self._j_start_max))
        n_min = max(6, c.min_inlier_fraction * c.n_rays)
        if np.count_nonzero(valid) < n_min:
            return None
        k = np.flatnonzero(valid)
        rad = coarse_edge_radii(prof[k], first_b[k], first_d[k], self._s)
        ex = self._cos[k] * rad             # coarse edge points relative to (u0, v0)
        ey = self._sin[k] * rad
        circ = robust_circle(ex, ey, self._triples, R, c.radius_tolerance, c.edge_inlier_px,
                             coarse=True)
        if circ is None:
            return None
        # exact sub-pixel edges from pixel sums; the edge normals point away from the
        # coarse circle's centre, or from the rays' origin if that centre is implausibly
        # far from it (a wrong coarse circle; the second pass then starts nearer)
        init = circ[:3]
        nu, nv = init[0], init[1]
        if math.hypot(nu, nv) > 0.25 * R:
            nu = nv = 0.0
            init = None                            # and a fresh RANSAC on the new points
        fx, fy, ok = area_edges(gray, u0 + ex, v0 + ey, u0 + nu, v0 + nv,
                                 c.edge_window_px, 0.3 * contrast)
        sol = None
        if np.count_nonzero(ok) >= n_min:
            sol = self._final_circle(fx[ok] - u0, fy[ok] - v0, k[ok], init)
        if sol is None and not ok.all():
            # the runs that do not fit (edges smeared wider than a run by motion blur, an
            # object just outside the ball) keep their coarse points
            sol = self._final_circle(np.where(ok, fx - u0, ex), np.where(ok, fy - v0, ey), k,
                                     init)
        if sol is None:
            return None
        cu, cv_, r, n_in, n_edges, rms = sol
        out_valid = outside[ok_ray]
        out_hi = float(np.percentile(out_valid, 75)) if out_valid.size else bg
        return _Fit(u0 + cu, v0 + cv_, r, n_in, n_edges, rms, ball, out_hi, bg)

    def _final_circle(self, x, y, rays, init=None):
        """Robust circle on the refined edge points (n,) px of rays `rays` (from the
        coarse circle `init` if given, else RANSAC), arc ends trimmed;
        (cx, cy, r, n_inliers, n_points, rms) if it passes the radius, residual and inlier
        checks, else None."""
        c = self.config
        circ = robust_circle(x, y, self._triples, c.ball_radius_px, c.radius_tolerance,
                             c.edge_inlier_px, init=init)
        if circ is None:
            return None
        n_in = int(np.count_nonzero(circ[3]))    # consistent with the circle: acceptance
        circ = trim_arc_ends(x, y, rays, circ, c.n_rays, c.min_inlier_fraction)
        if circ is None:
            return None
        cu, cv_, r, _, rms = circ
        if abs(r / c.ball_radius_px - 1.0) > c.radius_tolerance or rms > c.max_residual_px:
            return None
        if n_in < max(6, c.min_inlier_fraction * c.n_rays):
            return None
        return cu, cv_, r, n_in, int(x.size), rms



def _as_gray(frame: np.ndarray) -> np.ndarray:
    if frame.ndim == 2:
        if frame.dtype != np.uint8:
            raise ValueError(f"expected a uint8 image, got {frame.dtype}")
        return frame
    if frame.ndim == 3 and frame.shape[2] == 3:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    raise ValueError(f"expected an (H, W) grey or (H, W, 3) BGR image, got shape {frame.shape}")
