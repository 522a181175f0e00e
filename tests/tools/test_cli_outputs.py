"""What the commands write: atomic writes only to regular files or new paths (bug 6),
`bfly run --plot` (bug 8), `bfly sim` series in bounded memory (bug 11)."""
from __future__ import annotations

import errno
import os
import stat

import numpy as np
import pytest

from gains.files import OutputPathError, atomic_write


def test_atomic_write_refuses_what_is_not_a_regular_file(tmp_path):
    """Bug 6: `bfly gains --out /dev/full` replaced the device; FIFOs and symlinks too."""
    fifo = tmp_path / "fifo"
    os.mkfifo(fifo)
    target = tmp_path / "target.txt"
    target.write_text("keep me")
    link = tmp_path / "link"
    link.symlink_to(target)
    full = tmp_path / "full"                 # a /dev/full twin: never the host's device
    try:
        os.mknod(full, stat.S_IFCHR | 0o666, os.makedev(1, 7))
    except PermissionError:                  # not root: the FIFO is the same rule
        os.mkfifo(full)
    for path, words in ((fifo, "not a regular file"), (link, "symbolic link"),
                        (full, "not a regular file"), (tmp_path, "is a directory"),
                        (tmp_path / "missing" / "x", "does not exist")):
        with pytest.raises(OutputPathError, match=words):
            atomic_write(path, b"data")
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert link.is_symlink() and target.read_text() == "keep me"
    assert not stat.S_ISREG(os.lstat(full).st_mode)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fifo", "full", "link", "target.txt"]


def test_atomic_write_replaces_a_regular_file_and_a_failed_write_leaves_it(tmp_path, monkeypatch):
    p = tmp_path / "out.json"
    p.write_text("old")
    os.chmod(p, 0o640)
    atomic_write(p, "new")
    assert p.read_text() == "new" and stat.S_IMODE(os.stat(p).st_mode) == 0o640

    def full(fd):
        raise OSError(errno.ENOSPC, "No space left on device")
    monkeypatch.setattr(os, "fsync", full)
    with pytest.raises(OutputPathError, match="No space left"):
        atomic_write(p, "newer")
    assert p.read_text() == "new"
    assert [q.name for q in tmp_path.iterdir()] == ["out.json"]        # no temp file left


def test_gain_table_save_refuses_a_fifo(tmp_path):
    from gains.table import GainTable
    fifo = tmp_path / "t.bfg"
    os.mkfifo(fifo)
    with pytest.raises(OutputPathError):
        GainTable.default().save(fifo)
    assert stat.S_ISFIFO(os.lstat(fifo).st_mode)
    assert [q.name for q in tmp_path.iterdir()] == ["t.bfg"]


def test_run_plot_writes_the_figure(tmp_path):
    """Bug 8: `bfly run --plot F` was accepted and ignored."""
    from tools.cli import main
    png = tmp_path / "run.png"
    rc = main(["run", "--backend", "sim", "--camera", "ideal", "--h0", "1", "--duration", "3",
               "--telemetry", str(tmp_path / "t.csv"), "--plot", str(png), "--quiet"])
    assert rc == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000


def test_sim_series_stay_bounded_over_a_long_run():
    """Bug 11: `bfly sim --duration 1e9` grew ~2.3 MB/s (every record kept). The series
    are capped and thinned uniformly over the whole run."""
    from firmware_py.laws import LawConfig
    from gains.table import GainTable
    from tools.simulate import SimConfig, run_sim
    r = run_sim(GainTable.default(), LawConfig(), SimConfig(h0_s=1.0, duration_s=20.0, max_records=64))
    t = r.series["t"]
    assert 32 <= t.size <= 64
    assert t[-1] > 15.0                                # the whole run, not its start
    gaps = np.diff(t)
    assert np.allclose(gaps[1:], gaps[1])              # uniform after the first sample
    assert all(v.size == t.size for v in r.series.values())


def test_run_ground_truth_log_stays_bounded():
    """Bug 11 (bfly run --backend sim): the ground-truth log kept a sample every 10 ms for
    the whole run; now at most max_samples, uniform over the run, max |xi| exact."""
    from firmware_py.truth import TruthLog
    from gains.table import GainTable
    table = GainTable.default()

    class Plant:                   # a state vector moving along the orbit's first turn
        x = [0.0, 0.0, 0.0, 0.0]
    plant = Plant()
    log = TruthLog(plant, table, every_s=0.01, max_samples=64)
    for k in range(1, 2001):                           # 20 s of clock in 10 ms steps
        plant.x = [0.01 * np.sin(k / 50), k * 1e-3, 0.0, 0.0]
        log(0.0, k * 0.01)
    assert 32 <= len(log.t) <= 64 and log.t[-1] > 15.0
    assert len(log.xi) == len(log.t)
    m = log.metrics(0.0)
    assert np.all(np.isfinite(m["max_abs_xi_true"]))
