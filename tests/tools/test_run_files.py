"""Reading recorded runs: the lab controller's log (a terminal transcript, several runs,
reduced angles, repeated camera values, malformed lines) and bfly telemetry, both ways
through `bfly log convert`."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from gains.identify.runs import Segment
from tools.cli import main
from tools.run_files import RunFileError, read_runs, write_lab_log, write_telemetry

FIX = Path(__file__).parent / "fixtures" / "lab_transcript.log"


def test_the_lab_transcript_reads_as_two_runs_with_what_was_skipped_counted():
    rf = read_runs(FIX)
    assert rf.kind == "lab" and len(rf.segments) == 2
    assert rf.data_lines == 11 and rf.malformed_lines == 2
    a, b = rf.segments
    assert a.n_ticks == 6 and b.n_ticks == 5
    # three distinct camera values (the repeats and the 0, 0 tick are no sample)
    assert len(a.cam_t_s) == 3 and not b.has_ball
    np.testing.assert_allclose(a.cam_t_s, [0.1001, 0.1023, 0.1045])
    # image axes (y down) -> the plane's (y up)
    np.testing.assert_allclose(a.cam_x_m, [0.0185, 0.0186, 0.0187])
    np.testing.assert_allclose(a.cam_y_m, [0.0831, 0.0830, 0.0829])
    # the second run's theta was reduced by pi in the log: continuous again
    assert np.all(np.diff(b.vartheta_rad) > 0) and np.all(np.diff(b.vartheta_rad) < 0.01)
    assert b.vartheta_rad[-1] == pytest.approx(0.00958 + math.pi)


def test_a_file_with_nothing_readable_is_an_error(tmp_path):
    p = tmp_path / "junk.log"
    p.write_text("make: *** [all] Error 2\n[inf] t=1,torque=\n")
    with pytest.raises(RunFileError, match="nothing readable"):
        read_runs(p)
    assert main(["log", "convert", str(p), str(tmp_path / "o.csv")]) == 2
    assert not (tmp_path / "o.csv").exists()


def _segment(n=400, seed=0, ball=True) -> Segment:
    rng = np.random.default_rng(seed)
    t = 5.0 + np.arange(n) * 1.1e-3
    th = 2.0 * np.sin(0.7 * t) + 7.0
    cam_t = t[::6]
    a = th[::6] * 0 + 0.4 * np.sin(3 * cam_t)
    x, y = 0.09 * np.sin(a), 0.09 * np.cos(a)
    k = len(cam_t) if ball else 0
    return Segment("mem", 0, "bfly", t, rng.normal(0, 0.01, n), th, 1.4 * np.cos(0.7 * t),
                   cam_t[:k], x[:k], y[:k], np.full(k, np.nan))


@pytest.mark.parametrize("reduce_pi", [False, True])
def test_a_run_written_in_the_lab_format_reads_back(tmp_path, reduce_pi):
    segs = [_segment(), _segment(300, 1, ball=False)]
    noise = lambda i: "\x1b[33m[wrn]\x1b[0m slow tick" if i % 97 == 5 else None  # noqa: E731
    write_lab_log(segs, tmp_path / "lab.log", reduce_pi=reduce_pi, between=noise)
    rf = read_runs(tmp_path / "lab.log")
    assert [s.n_ticks for s in rf.segments] == [400, 300] and rf.malformed_lines == 0
    for s, r in zip(segs, rf.segments):
        np.testing.assert_allclose(r.t_s, s.t_s - s.t_s[0], atol=6e-6)
        # a reduced log keeps the angle continuous, up to the multiple of pi it began with
        k = np.round((s.vartheta_rad[0] - r.vartheta_rad[0]) / math.pi)
        assert k == 0 or reduce_pi
        np.testing.assert_allclose(r.vartheta_rad + k * math.pi, s.vartheta_rad, atol=1e-4)
        np.testing.assert_allclose(r.torque_nm, s.torque_nm, rtol=1e-5, atol=1e-9)
        assert len(r.cam_t_s) == len(s.cam_t_s)
        np.testing.assert_allclose(r.cam_x_m, s.cam_x_m, rtol=1e-5)
        np.testing.assert_allclose(r.cam_y_m, s.cam_y_m, rtol=1e-5)


def test_bfly_log_convert_writes_telemetry_that_reads_back(tmp_path, capsys):
    segs = [_segment(), _segment(250, 2)]
    write_lab_log(segs, tmp_path / "lab.log")
    out = tmp_path / "run.csv"
    assert main(["log", "convert", str(tmp_path / "lab.log"), str(out)]) == 0
    assert "2 segment(s)" in capsys.readouterr().out
    rf = read_runs(out)
    assert rf.kind == "bfly" and [s.n_ticks for s in rf.segments] == [400, 250]
    assert [len(s.cam_t_s) for s in rf.segments] == [len(s.cam_t_s) for s in segs]
    np.testing.assert_allclose(rf.segments[1].cam_y_m, segs[1].cam_y_m, rtol=1e-5)
    # and bfly telemetry to telemetry again: the same segments
    write_telemetry(rf.segments, tmp_path / "again.csv")
    again = read_runs(tmp_path / "again.csv").segments
    np.testing.assert_array_equal(again[0].vartheta_rad, rf.segments[0].vartheta_rad)
