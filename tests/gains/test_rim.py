"""A frame shape from measurements: [plant] rim_points_file fitted by the cosine series."""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from gains.config_validation import ConfigError
from gains.identify.rim import fit_rim, load_points
from gains.models.butterfly import ButterflyParams
from gains.models.centre_path import CentrePath

RIM = (0.1095, -0.0405)          # the older published frame's rim


def _trace(n=240, noise_m=1e-4, seed=0):
    a = np.linspace(0, 2 * math.pi, n, endpoint=False)
    rho = RIM[0] + RIM[1] * np.cos(2 * a)
    pts = np.c_[rho * np.sin(a), rho * np.cos(a)]
    return pts + np.random.default_rng(seed).normal(0, noise_m, pts.shape)


def test_the_fit_recovers_the_series_and_reports_the_trace_noise():
    f = fit_rim(_trace(), 4)
    assert f.coeffs_m[0] == pytest.approx(RIM[0], abs=5e-5)
    assert f.coeffs_m[1] == pytest.approx(RIM[1], abs=5e-5)
    assert 0.08 < f.rms_mm < 0.2          # 0.1 mm per coordinate: ~0.1 mm radially
    few = fit_rim(_trace(noise_m=0.0), 1)        # one term cannot follow the figure eight
    assert few.rms_mm > 20


def test_plant_uses_the_measured_rim(tmp_path):
    csv = tmp_path / "rim.csv"
    csv.write_text("x_m,y_m\n" + "\n".join(f"{float(x)!r},{float(y)!r}" for x, y in _trace()))
    p = ButterflyParams(rim_points_file=str(csv), rim_terms=4)
    ref = CentrePath.from_rim(RIM, p.rolling_radius_m)
    phi = np.linspace(0, math.pi, 50)
    assert np.max(np.abs(p.centre_path().r(phi) - ref.r(phi))) < 1e-4
    js = tmp_path / "rim.json"
    js.write_text(json.dumps({"points_m": _trace().tolist()}))
    assert load_points(js).shape == (240, 2)


def test_bad_rim_points_are_refused_naming_the_file(tmp_path):
    bad = tmp_path / "bad.csv"
    bad.write_text("0.1,0.0\n0.1,zero\n")
    with pytest.raises(ValueError, match="bad.csv, line 2"):
        ButterflyParams(rim_points_file=str(bad))
    half = tmp_path / "half.csv"
    half.write_text("\n".join(f"{float(x)!r},{float(y)!r}" for x, y in _trace()[:30]))
    with pytest.raises(ValueError, match="do not cover"):
        ButterflyParams(rim_points_file=str(half), rim_terms=4)
    with pytest.raises((ValueError, ConfigError), match="once"):
        ButterflyParams(rim_points_file=str(half), rim_coeffs_m=RIM)


def test_identify_reports_the_rim_fit(tmp_path, capsys):
    from tools.cli import main
    csv = tmp_path / "rim.csv"
    csv.write_text("\n".join(f"{float(x)!r},{float(y)!r}" for x, y in _trace()))
    cfg = tmp_path / "rig.toml"
    cfg.write_text(f"[plant]\nrim_points_file = {json.dumps(str(csv))}\nrim_terms = 4\n")
    out = tmp_path / "plant.toml"
    assert main(["identify", "--config", str(cfg), "--toml-out", str(out)]) == 0
    assert "4 cosine terms over 240 points" in capsys.readouterr().out
    assert ButterflyParams.from_file(out).rim_terms == 4
