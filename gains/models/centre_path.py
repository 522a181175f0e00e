"""The ball-centre path r(varphi) of the Butterfly frame, with exact derivatives.

r(varphi) = sum_k A_k cos(2 k varphi)  (metres), pi-periodic and even; varphi is the polar
angle of the ball centre in the frame, measured from the frame's y axis towards its x axis
(`../shared/model/butterfly.md`). All derivatives are analytic (no finite differences).
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np


#: plausibility limits of a centre path: a frame of metres, not of light years
MAX_COEFF_M = 10.0
MAX_TERMS = 4096


@dataclass(frozen=True)
class CentrePath:
    """Cosine series of the ball-centre distance from the pivot.

    coeffs_m: A_k, k = 0..K (m). `derivs(phi, n)` returns r, r', ..., r^(n) at phi.
    """

    coeffs_m: tuple[float, ...]

    def __post_init__(self):
        a = np.asarray(self.coeffs_m, dtype=float)
        if a.ndim != 1 or a.size == 0 or not np.all(np.isfinite(a)):
            raise ValueError("centre path coefficients must be a non-empty finite list")
        if a[0] <= 0:
            raise ValueError("centre path A_0 must be positive (mean radius)")
        if np.max(np.abs(a)) > MAX_COEFF_M or a.size > MAX_TERMS:
            raise ValueError(f"centre path coefficients must be within +-{MAX_COEFF_M:g} m and "
                             f"at most {MAX_TERMS} terms (a desk-sized frame)")

    @property
    def _a(self) -> np.ndarray:
        return np.asarray(self.coeffs_m, dtype=float)

    def derivs(self, phi, n: int = 3) -> np.ndarray:
        """Array of shape (n+1, *phi.shape): r and its first n derivatives in phi (m/rad^j)."""
        phi = np.asarray(phi, dtype=float)
        a = self._a
        w = 2.0 * np.arange(a.size)                      # angular frequencies 2k
        arg = np.multiply.outer(phi, w)                  # (..., K)
        c, s = np.cos(arg), np.sin(arg)
        out = np.empty((n + 1,) + phi.shape)
        # d^j/dphi^j cos(w phi) cycles through cos, -sin, -cos, sin times w^j
        for j in range(n + 1):
            base = (c, -s, -c, s)[j % 4]
            out[j] = base @ (a * w ** j)
        return out

    def r(self, phi):
        """r(phi), m."""
        return self.derivs(phi, 0)[0]

    @classmethod
    def default(cls) -> "CentrePath":
        """The lab robot's path (`butterfly_centre_path.json`, 65 terms)."""
        text = resources.files("gains").joinpath("data/butterfly_centre_path.json").read_text()
        return cls(tuple(json.loads(text)["A_m"]))

    @classmethod
    def from_file(cls, path: str | Path) -> "CentrePath":
        """Load {"A_m": [...]} from a JSON file; ValueError naming the file otherwise."""
        try:
            data = json.loads(Path(path).read_text())
        except FileNotFoundError:
            raise ValueError(f"centre path file {path} not found") from None
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise ValueError(f"centre path file {path} is not readable JSON: {exc}") from None
        if not isinstance(data, dict) or not isinstance(data.get("A_m"), list):
            raise ValueError(f"{path}: no 'A_m' list of centre-path coefficients")
        try:
            coeffs = tuple(float(x) for x in data["A_m"])
        except (TypeError, ValueError):
            raise ValueError(f"{path}: 'A_m' must be a list of numbers") from None
        try:
            return cls(coeffs)
        except ValueError as exc:
            raise ValueError(f"{path}: {exc}") from None

    @classmethod
    def from_rim(cls, rim_coeffs_m, rolling_radius_m: float, n_terms: int = 65,
                 n_samples: int = 8192) -> "CentrePath":
        """Centre path of a ball rolling on a rim rho(a) = sum_k B_k cos(2 k a) e(a).

        The ball centre is the rim offset by the rolling radius R_b along the rim's
        outward normal; the offset curve is re-expressed in its own polar angle and fitted
        by an n_terms cosine series (exact up to the sampling).
        """
        rim = cls(tuple(rim_coeffs_m))
        a = np.linspace(0.0, np.pi, n_samples, endpoint=False)
        rho, drho = rim.derivs(a, 1)
        e = np.stack([np.sin(a), np.cos(a)])
        de = np.stack([np.cos(a), -np.sin(a)])
        p = rho * e
        tangent = drho * e + rho * de
        # outward normal: rotate the tangent (direction of increasing a, clockwise) by +90 deg
        normal = np.stack([-tangent[1], tangent[0]]) / np.hypot(*tangent)
        if np.mean(np.sum(normal * e, axis=0)) < 0:
            normal = -normal
        c = p + rolling_radius_m * normal
        phi = np.mod(np.arctan2(c[0], c[1]), np.pi)
        r = np.hypot(c[0], c[1])
        order = np.argsort(phi)
        phi, r = phi[order], r[order]
        grid = np.linspace(0.0, np.pi, n_samples, endpoint=False)
        r_grid = np.interp(grid, phi, r, period=np.pi)
        spec = np.fft.rfft(r_grid) / n_samples
        coeffs = np.empty(n_terms)
        coeffs[0] = spec[0].real
        coeffs[1:] = 2.0 * spec[1:n_terms].real
        return cls(tuple(float(x) for x in coeffs))
