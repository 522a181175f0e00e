"""The frame's rim from measured points: the even pi-periodic cosine series the model needs.

A rim measured as points in the frame's plane (a polyline from a CAD export or a traced
photo; x right, y along the frame's axis, metres, the pivot at the origin) is fitted by

    rho(a) = sum_{k=0}^{K-1} B_k cos(2 k a),   a = atan2(x, y), rho = hypot(x, y),

by linear least squares (the model's convention, `gains.models.centre_path`: a from the
frame's y axis towards its x axis). The fit reports its residual (mm RMS and max) so that
a lab sees whether the series is rich enough for its frame and whether the trace is clean.
`load_points` reads CSV (two columns x, y in metres; '#' comments and a header line
allowed) or JSON ({"points_m": [[x, y], ...]}).
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

MIN_POINTS_PER_TERM = 3


@dataclass(frozen=True)
class RimFit:
    """coeffs_m: B_0..B_{K-1} (m); rms_mm, max_mm: the fit's radial residual; n_points."""

    coeffs_m: tuple[float, ...]
    rms_mm: float
    max_mm: float
    n_points: int

    def as_dict(self) -> dict:
        return {"rim_coeffs_m": list(self.coeffs_m), "rms_mm": self.rms_mm,
                "max_mm": self.max_mm, "n_points": self.n_points}


def load_points(path) -> np.ndarray:
    """(n, 2) rim points (x, y), m, from a CSV or JSON file; ValueError naming the file."""
    p = Path(path)
    try:
        text = p.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"rim points file {p}: {exc}") from None
    if p.suffix.lower() == ".json":
        try:
            pts = json.loads(text)["points_m"]
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f"rim points file {p}: expected {{\"points_m\": [[x, y], ...]}} "
                             f"({exc})") from None
    else:
        pts = []
        for i, line in enumerate(text.splitlines()):
            line = line.split("#", 1)[0].strip()
            if not line:
                continue
            parts = line.replace(";", ",").replace("\t", ",").split(",")
            try:
                pts.append([float(parts[0]), float(parts[1])])
            except (ValueError, IndexError):
                if pts:        # only a header may fail to parse
                    raise ValueError(f"rim points file {p}, line {i + 1}: expected x, y "
                                     f"in metres, got {line!r}") from None
    try:
        a = np.asarray(pts, dtype=float).reshape(-1, 2)
    except (ValueError, TypeError):
        raise ValueError(f"rim points file {p}: points must be pairs of numbers") from None
    if not np.all(np.isfinite(a)):
        raise ValueError(f"rim points file {p}: non-finite coordinates")
    return a


def fit_rim(points, n_terms: int = 8) -> RimFit:
    """The rim's cosine series from (n, 2) points (see the module docstring)."""
    pts = np.asarray(points, dtype=float).reshape(-1, 2)
    if n_terms < 1:
        raise ValueError(f"rim_terms must be at least 1, got {n_terms}")
    if len(pts) < MIN_POINTS_PER_TERM * n_terms:
        raise ValueError(f"{len(pts)} rim points cannot fit {n_terms} terms (need "
                         f"{MIN_POINTS_PER_TERM * n_terms})")
    a = np.arctan2(pts[:, 0], pts[:, 1])
    rho = np.hypot(pts[:, 0], pts[:, 1])
    # the points must go around: every quarter turn of the pi-periodic angle holds some
    q = np.bincount((np.mod(a, math.pi) / (math.pi / 4)).astype(int) % 4, minlength=4)
    if np.any(q == 0):
        raise ValueError("the rim points do not cover the frame's shape (a quarter of the "
                         "angles mod pi has no point): trace the whole rim or one lobe end to end")
    X = np.cos(2.0 * np.outer(a, np.arange(n_terms)))
    coef, *_ = np.linalg.lstsq(X, rho, rcond=None)
    res = rho - X @ coef
    return RimFit(tuple(float(c) for c in coef), float(np.sqrt(np.mean(res ** 2)) * 1e3),
                  float(np.max(np.abs(res)) * 1e3), len(pts))
