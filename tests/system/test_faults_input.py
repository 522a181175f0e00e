"""Bad input to refuse, with a clear error and no side effects: `bfly run` given broken gain
tables, broken config files and out-of-range options.

Required for every case: exit code 2, one line `bfly run: error: ...` naming the problem,
no traceback, and nothing written (the telemetry file is not created: the run never
started). The table checks themselves are tests/gains/test_table.py; the strict config loader
for `bfly gains` is tests/tools/test_cli_gains.py; here it is the run command a lab user types.
"""
from __future__ import annotations

import json

import numpy as np
import pytest

from gains.table import GainTable, _digest
from tools.cli import main


def _run(tmp_path, capsys, *args):
    tel = tmp_path / "tel.csv"
    argv = ["run", "--backend", "sim", "--camera", "ideal", "--duration", "0.5", "--quiet",
            "--telemetry", str(tel)] + [str(a) for a in args]
    rc = main(argv)                  # an exception escaping here is a crash: the test fails
    err = capsys.readouterr().err
    return rc, err, tel


def _refused(tmp_path, capsys, words, *args):
    rc, err, tel = _run(tmp_path, capsys, *args)
    assert rc == 2, err
    assert err.startswith("bfly run: error: ") and err.count("\n") == 1, err
    assert words in err, err
    assert "Traceback" not in err
    assert not tel.exists(), "a refused run must not write telemetry"


# --------------------------------------------------------------------------- gain tables
def _saved(tmp_path):
    return GainTable.default().save(tmp_path / "t.bfg")


def _rewrite(path, meta_change=None, cols_change=None, fix_checksum=False):
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files}
    meta = json.loads(arrays.pop("meta").tobytes())
    if cols_change:
        cols_change(arrays)
        if fix_checksum:
            meta["sha256"] = _digest(arrays, meta)
    if meta_change:
        meta_change(meta)
    with open(path, "wb") as fh:
        np.savez(fh, meta=np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8), **arrays)


def _truncate(p):
    p.write_bytes(p.read_bytes()[:5000])


def _flip(p):
    raw = bytearray(p.read_bytes())
    raw[len(raw) // 2] ^= 0x04
    p.write_bytes(bytes(raw))


def _version(p):
    _rewrite(p, meta_change=lambda m: m.update(version=2))


def _nonfinite(p):
    def poison(a):
        a["n_1"] = a["n_1"].copy()
        a["n_1"][17] = np.inf
    _rewrite(p, cols_change=poison, fix_checksum=True)


def _empty(p):
    p.write_bytes(b"")


TABLE_CASES = {"truncated": (_truncate, "truncated or corrupt"),
               "bit flip": (_flip, "gain table"),
               "wrong version": (_version, "version 2 is not supported"),
               "non-finite": (_nonfinite, "n_1 has a non-finite entry at node 17"),
               "empty file": (_empty, "not a readable gain table")}


@pytest.mark.parametrize("case", list(TABLE_CASES))
def test_broken_gain_table_refused(tmp_path, capsys, case):
    mutate, words = TABLE_CASES[case]
    p = _saved(tmp_path)
    mutate(p)
    _refused(tmp_path, capsys, words, "--table", p)


def test_table_for_another_plant_refused(tmp_path, capsys):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[plant]\nframe_inertia_kgm2 = 8.8e-4\n")
    _refused(tmp_path, capsys, "designed for other model parameters", "--config", cfg)


def test_missing_table_refused(tmp_path, capsys):
    _refused(tmp_path, capsys, "gain table not found", "--table", tmp_path / "none.bfg")


# --------------------------------------------------------------------------- config files
CONFIG_CASES = {
    "unknown table": ("[loop]\nrate_hz = 500\n", "unknown config table [loop]"),
    "unknown key": ("[control]\ntorque_limit = 0.1\n", "unknown key 'torque_limit' in [control]"),
    "wrong unit in the name": ("[control]\ntorque_limit_mnm = 100\n", "unknown key 'torque_limit_mnm'"),
    "wrong type": ("[control]\ntorque_limit_nm = \"0.1\"\n", "control.torque_limit_nm: expected a number"),
    "bool for a number": ("[estimator]\ngate_rad = true\n", "estimator.gate_rad: expected a number"),
    "above the hardware maximum": ("[control]\ntorque_limit_nm = 0.6\n",
                                   "above the hardware maximum hardware_torque_max_nm = 0.5"),
    "negative": ("[estimator]\nmax_ball_gap_s = -1\n", "max_ball_gap_s must be > 0"),
    "non-finite": ("[control]\nk_late_s_per_rad = nan\n", "k_late_s_per_rad must be finite"),
    "unknown law": ("[control]\nlaw = \"magic\"\n", "unknown law 'magic'"),
    "not TOML": ("[control\n", "is not valid TOML"),
    "a table expected": ("control = 3\n", "control: expected a table"),
}


@pytest.mark.parametrize("case", list(CONFIG_CASES))
def test_broken_config_refused(tmp_path, capsys, case):
    text, words = CONFIG_CASES[case]
    cfg = tmp_path / "c.toml"
    cfg.write_text(text)
    _refused(tmp_path, capsys, words, "--config", cfg)


def test_missing_config_file_refused(tmp_path, capsys):
    _refused(tmp_path, capsys, "config file not found", "--config", tmp_path / "none.toml")


# --------------------------------------------------------------------------- options
_BUG = "bug: bfly run crashes with a traceback (exit 1) or starts a run on this value; fix in docs/faults.md"
OPTION_CASES = [
    (("--torque-limit", 0.6), "above the hardware maximum"),
    (("--torque-limit", "nan"), "torque_limit_nm must be finite"),
    (("--rate", 0), "--rate: must be in [10, 20000] Hz"),
    (("--encoder-stale-periods", -1), "--encoder-stale-periods: must be in"),
    (("--can-drop", 1.5), "--can-drop: must be in [0, 1]"),
    (("--can-delay", -0.1), "--can-delay: must be in"),
    (("--can-silence-at", "nan"), "--can-silence-at: must be in"),
    (("--dropout", 3), "--dropout: expected T0,T1"),
    (("--camera", "render", "--dropout", "3,2"), "T0 < T1"),
    (("--xi0", "nan,0,0"), "--xi0: must be in"),
    (("--duration", -5), "--duration: must be in"),
    (("--h0", "nan"), "h0"),
    (("--seed", -1), "seed"),
    (("--camera-rate", 0), "--camera-rate: must be in (0, 1000] Hz"),
    (("--delay", "nan"), "--delay: must be in"),
]


@pytest.mark.parametrize("args,words", OPTION_CASES)
def test_bad_option_refused(tmp_path, capsys, args, words):
    _refused(tmp_path, capsys, words, *args)
