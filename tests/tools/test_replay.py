"""`bfly replay` of a simulated run with noise: the model's ball prediction against constant
velocity, and a deliberately wrong plant (frame inertia +10 %, rim +2 mm) showing in it."""
from __future__ import annotations

import json

import pytest

from tools.cli import main


@pytest.fixture(scope="module")
def noisy_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("replay")
    rec = d / "run.mcap"
    assert main(["sim", "--noise", "--friction", "--camera-rate", "190", "--delay", "0.01",
                 "--h0", "0", "--duration", "12", "--seed", "4", "--record", str(rec),
                 "--quiet"]) == 0
    return rec


def _replay(run, tmp_path, name, toml=None, *extra):
    js = tmp_path / f"{name}.json"
    args = ["replay", str(run), "--json", str(js), *extra]
    if toml is not None:
        cfg = tmp_path / f"{name}.toml"
        cfg.write_text(toml)
        args[1:1] = ["--config", str(cfg)]
    assert main(args) == 0
    return json.loads(js.read_text())


def _at(r, h):
    return next(e for e in r["horizons"] if e["horizon_s"] == h)


def test_the_model_predicts_the_ball_five_times_better_than_constant_velocity(noisy_run, tmp_path):
    r = _replay(noisy_run, tmp_path, "true")
    e = _at(r, 0.3)
    assert e["n"] > 150
    assert e["model_rms_rad"] <= 0.2 * e["constant_velocity_rms_rad"]
    assert _at(r, 0.3)["frame_model_rms_rad"] <= 0.2 * e["frame_constant_velocity_rms_rad"]
    est = r["estimator"][0]
    assert est["ball_samples_used"] > 1500 and est["innovation_rms_rad"] < 0.02
    assert abs(est["h_end_s"] - est["h_start_s"]) < 0.1       # an on-schedule run stays so
    # fed the ticks as the loop was (each camera sample at its arrival tick), the production
    # estimator replayed estimates the lateness the run itself estimated
    assert est["vs_recorded"]["n_compared"] > 1000
    assert est["vs_recorded"]["h_minus_recorded_rms_s"] < 1e-3
    assert sum(_at(r, 0.3)["sector_n"]) == e["n"]


def test_a_wrong_inertia_or_rim_shows_in_the_report(noisy_run, tmp_path):
    from gains.models.butterfly import ButterflyParams
    from gains.models.centre_path import CentrePath
    base = _replay(noisy_run, tmp_path, "base", None, "--no-estimator", "--horizon", "0.3")
    j = ButterflyParams().frame_inertia_kgm2 * 1.1
    heavy = _replay(noisy_run, tmp_path, "heavy", f"[plant]\nframe_inertia_kgm2 = {j!r}\n",
                    "--no-estimator", "--horizon", "0.3")
    a = list(CentrePath.default().coeffs_m)
    a[0] += 0.002
    path = tmp_path / "rim_plus_2mm.json"
    path.write_text(json.dumps({"A_m": a}))
    rim = _replay(noisy_run, tmp_path, "rim", f"[plant]\npath_file = {json.dumps(str(path))}\n",
                  "--no-estimator", "--horizon", "0.3")
    b, h, w = _at(base, 0.3), _at(heavy, 0.3), _at(rim, 0.3)
    # the frame's inertia enters the torque-driven frame prediction, not the driven ball equation
    assert h["frame_model_rms_rad"] > 5 * b["frame_model_rms_rad"]
    assert h["model_rms_rad"] == pytest.approx(b["model_rms_rad"], rel=1e-6)
    # a rim 2 mm off: the ball's prediction error grows by half at least (measured: 1.9 x)
    assert w["model_rms_rad"] > 1.5 * b["model_rms_rad"]
