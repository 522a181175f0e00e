"""`bfly gains` end to end: JSON keys, bad input refused with no table written."""
import json
import subprocess
import sys

import pytest

from tools.cli import main

KEYS = ["period_s", "dvarphi0", "max_abs_u_ff", "floquet_abs_max", "floquet_abs_max_extended",
        "min_abs_b", "sup_inv_b", "gramian_min_eig", "riccati_methods_rel_diff", "synthesis_s",
        "table_path"]


def test_gains_json(tmp_path, capsys):
    out = tmp_path / "g.bfg"
    assert main(["gains", "--json", "--out", str(out)]) == 0
    s = json.loads(capsys.readouterr().out)
    for k in KEYS:
        assert k in s
    assert s["period_s"] == pytest.approx(4.77)
    assert s["floquet_abs_max"] < 1 and s["floquet_abs_max_extended"] < 1
    assert s["min_abs_b"] > 0 and s["gramian_min_eig"] > 0
    assert s["riccati_methods_rel_diff"] <= 1e-6
    assert out.exists()


@pytest.mark.parametrize("args,msg", [
    (["--period", "40"], "not reachable"),
    (["--R", "-1"], "--R: must be in"),
    (["--R", "2e5"], "changes sign"),
    (["--Q", "20,-1,1"], "--Q: must be in"),
    (["--Q", "20,1"], "expected 3"),
])
def test_bad_input_refused(tmp_path, capsys, args, msg):
    out = tmp_path / "g.bfg"
    assert main(["gains", "--out", str(out)] + args) == 2
    assert msg in capsys.readouterr().err
    assert not out.exists()


def test_config_file_strict(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    out = tmp_path / "g.bfg"
    cfg.write_text("[design]\nRR = 1.0\n")
    assert main(["gains", "--config", str(cfg), "--out", str(out)]) == 2
    assert "RR" in capsys.readouterr().err
    cfg.write_text("[design]\nR = 'big'\n")
    assert main(["gains", "--config", str(cfg), "--out", str(out)]) == 2
    assert "design.R" in capsys.readouterr().err
    cfg.write_text("[desing]\nR = 1.0\n")
    assert main(["gains", "--config", str(cfg), "--out", str(out)]) == 2
    assert "desing" in capsys.readouterr().err
    cfg.write_text("[plant]\nball_mass_kg = nan\n")
    assert main(["gains", "--config", str(cfg), "--out", str(out)]) == 2
    assert "ball_mass_kg" in capsys.readouterr().err
    assert main(["gains", "--config", str(tmp_path / "missing.toml"), "--out", str(out)]) == 2
    assert not out.exists()


def test_config_file_overridden_by_cli(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[orbit]\nperiod_s = 5.0\n")
    out = tmp_path / "g.bfg"
    assert main(["gains", "--config", str(cfg), "--period", "4.9", "--json", "--out", str(out)]) == 0
    assert json.loads(capsys.readouterr().out)["period_s"] == pytest.approx(4.9)


def test_console_script_runs():
    r = subprocess.run([sys.executable, "-m", "tools.cli", "gains", "--help"], capture_output=True, text=True)
    assert r.returncode == 0 and "--period" in r.stdout
