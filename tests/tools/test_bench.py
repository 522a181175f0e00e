"""`bfly bench`: the CLI runs sections and writes figures with targets, marks and ratios.

Speed targets are not asserted here (the bench reports them); these tests check that
the bench measures what it says (finite figures, targets beside them, marks that agree
with the values, ratios that are value / baseline), that the solvers it compares agree,
that unknown sections are refused with exit code 2, and that nothing is left running.
"""
from __future__ import annotations

import json
import math
import os
import threading
import time

import pytest

from leaks import children, leaked_fds, new_threads, open_fds
from tools.bench_common import Figure
from tools.cli import main
from tools.cmd_bench import figure_records, format_table, resolve_sections

GAINS_KEYS = ("synthesis_s", "synthesis_cpu_s", "synthesis_blas1_s", "hamiltonian_flow_s", "riccati_schur_s",
              "riccati_sweep_s",
              "riccati_rel_diff", "riccati_schur_ext_s", "riccati_sweep_ext_s",
              "riccati_rel_diff_ext", "lookup_median_us", "lookup_p99_us")
CONTROL_KEYS = ("law_tick_median_us", "law_tick_p99_us", "controller_step_median_us",
                "controller_step_p99_us", "loop_tick_virtual_median_us",
                "loop_tick_virtual_cpu_median_us", "loop_tick_virtual_rt_cpu_median_us",
                "loop_tick_slcan_rt_cpu_median_us", "can_rtt_virtual_mean_ms",
                "can_rtt_slcan_mean_ms", "lateness_p50_500hz_ms", "lateness_p99_500hz_ms",
                "lateness_max_500hz_ms", "overruns_500hz", "lateness_p99_1000hz_ms",
                "slcan_garbage_no_terminator_1MB_ms", "slcan_garbage_random_1MB_ms",
                "slcan_garbage_short_lines_1MB_ms", "lateness_p99_record_off_1khz_ms",
                "lateness_p99_record_on_1khz_ms", "record_p99_cost_1khz_ms", "record_10min_1khz_mb",
                "busy_bus_read_cost_virtual_unfiltered_us")
#: figures with a target from the issues, and the target as printed
TARGETS = {("gains", "synthesis_s"): "<= 2", ("gains", "synthesis_blas1_s"): "<= 2",
           ("gains", "lookup_median_us"): "<= 5",
           ("control", "law_tick_median_us"): "<= 20", ("control", "law_tick_p99_us"): "<= 60",
           ("control", "lateness_p99_500hz_ms"): "<= 0.5",
           ("control", "record_p99_cost_1khz_ms"): "<= 0.05", ("control", "record_10min_1khz_mb"): "<= 200"}




@pytest.fixture
def no_leaks():
    """Fail a test that leaves threads, file descriptors or child processes behind."""
    threads, fds, kids = set(threading.enumerate()), open_fds(), children()
    yield
    extra = new_threads(threads, 3.0)
    assert not extra, f"leaked threads: {extra}"
    leaked = leaked_fds(fds)
    assert not leaked, f"leaked file descriptors: {leaked}"
    assert not (children() - kids), f"leaked child processes: {children() - kids}"


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    """One `bfly bench gains control --quick --json F`, as a command (a child process
    with single-threaded BLAS, so that a loaded machine does not make it slow)."""
    import subprocess
    import sys
    from tools.bench_common import REPO
    from tools.bench_gains import BLAS1_ENV
    path = tmp_path_factory.mktemp("bench") / "bench.json"
    p = subprocess.run([sys.executable, "-m", "tools.cli", "bench", "gains", "control", "--quick",
                        "--json", str(path)], cwd=REPO, env=dict(os.environ, **BLAS1_ENV),
                       capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr[-2000:]
    return {"rc": p.returncode, "json": json.loads(path.read_text()), "stdout": p.stdout,
            "stderr": p.stderr}


@pytest.mark.timeout(120)
def test_quick_subset_writes_finite_figures(quick_run):
    assert quick_run["rc"] == 0
    res = quick_run["json"]
    assert list(res["sections"]) == ["gains", "control"]
    json.dumps(res, allow_nan=False)                 # strict JSON throughout
    assert res["quick"] is True
    for sec, keys in (("gains", GAINS_KEYS), ("control", CONTROL_KEYS)):
        body = res["sections"][sec]
        assert body["error"] is None
        for k in keys:
            fig = body["figures"][k]
            assert fig["value"] is not None and math.isfinite(fig["value"]), (sec, k, fig)
        # every figure is finite or says why it is missing
        for k, fig in body["figures"].items():
            assert fig["value"] is not None or fig["note"].startswith("unavailable"), (sec, k)
    f = res["sections"]["control"]["figures"]
    assert 0 < f["law_tick_median_us"]["value"] <= f["law_tick_p99_us"]["value"]
    assert f["lateness_p50_500hz_ms"]["value"] <= f["lateness_p99_500hz_ms"]["value"] \
        <= f["lateness_max_500hz_ms"]["value"]
    # the two runs ended normally (a stopped run would not measure what it says)
    for name in ("loop_tick_virtual_median_us", "loop_tick_virtual_rt_cpu_median_us",
                 "loop_tick_slcan_rt_cpu_median_us"):
        assert "exit 0 (duration reached)" in f[name]["note"], f[name]["note"]
    assert "[bench" in quick_run["stderr"]           # progress goes to stderr


def test_riccati_methods_agree(quick_run):
    g = quick_run["json"]["sections"]["gains"]["figures"]
    assert g["riccati_rel_diff"]["value"] < 1e-8
    assert g["riccati_rel_diff_ext"]["value"] < 1e-8


def test_targets_marks_and_ratios_are_consistent(quick_run):
    res = quick_run["json"]
    for (sec, name), tgt in TARGETS.items():
        fig = res["sections"][sec]["figures"][name]
        assert fig["target"] == tgt
        op, x = tgt.split()
        expect = fig["value"] <= float(x) if op == "<=" else fig["value"] >= float(x)
        assert fig["pass"] is expect
    n_ratios = 0
    for body in res["sections"].values():
        figs = body["figures"]
        for fig in figs.values():
            if fig["target"] is None:
                assert fig["pass"] is None
            if fig["ratio"] is not None:
                n_ratios += 1
                base = figs[fig["baseline"]]["value"]
                assert fig["ratio"] == pytest.approx(fig["value"] / base)
    assert n_ratios >= 5
    # the table shows each figure once, with its target and mark
    out = quick_run["stdout"]
    for (sec, name), tgt in TARGETS.items():
        line = next(ln for ln in out.splitlines() if ln.split()[:2] == [sec, name])
        mark = "PASS" if res["sections"][sec]["figures"][name]["pass"] else "FAIL"
        assert tgt in line and mark in line, line
    assert "targets met:" in out


def test_machine_context_in_json(quick_run):
    m = quick_run["json"]["machine"]
    assert m["cpu_count"] >= 1 and m["cpus_usable"] >= 1
    assert len(m["load_avg_start"]) == 3 and len(m["load_avg_end"]) == 3
    assert m["versions"]["python"].count(".") == 2
    assert m["versions"]["numpy"][0].isdigit()


def test_unknown_section_is_refused_with_exit_2(tmp_path, capsys, no_leaks):
    out = tmp_path / "b.json"
    t0 = time.perf_counter()
    rc = main(["bench", "gains", "nosuch", "--quick", "--json", str(out)])
    assert rc == 2
    assert time.perf_counter() - t0 < 5.0          # refused before anything ran
    err = capsys.readouterr().err
    assert "nosuch" in err and "known" in err
    assert not out.exists()


def test_sections_resolve_aliases_and_order():
    assert resolve_sections([]) == ["gains", "control", "sim", "vision", "fleet", "monitor", "identify"]
    assert resolve_sections(["design", "control", "gains"]) == ["gains", "control"]


def test_figure_records_ratio_mark_and_missing_values():
    figs = [Figure("base_s", 2.0, "s"), Figure("fast_s", 0.5, "s", ("<=", 1.0), "base_s"),
            Figure("slow_s", 3.0, "s", ("<=", 1.0)), Figure("speed_x", 60.0, "x", (">=", 50.0)),
            Figure("gone_s", None, "s", ("<=", 1.0), "base_s", "unavailable: no device"),
            Figure("bad_s", math.nan, "s", baseline="base_s")]
    r = figure_records(figs)
    assert r["fast_s"]["ratio"] == pytest.approx(0.25) and r["fast_s"]["pass"] is True
    assert r["slow_s"]["pass"] is False and r["slow_s"]["ratio"] is None
    assert r["speed_x"]["pass"] is True and r["speed_x"]["target"] == ">= 50"
    assert r["gone_s"]["value"] is None and r["gone_s"]["pass"] is None and r["gone_s"]["ratio"] is None
    assert r["bad_s"]["value"] is None and "not finite" in r["bad_s"]["note"]
    json.dumps(r, allow_nan=False)                   # strict JSON: no NaN leaks through
    table = format_table({"sections": {"x": {"figures": r, "error": None}}, "quick": True, "wall_s": 1.0,
                          "machine": {"cpus_usable": 2, "load_avg_start": [0, 0, 0], "load_avg_end": None}})
    assert "targets met: 2 of 3" in table
    assert "unavailable: no device" in table


@pytest.mark.timeout(60)
def test_transport_runs_clean_up_and_measure(no_leaks):
    """The real-time runs over virtual CAN and slcan (drive in a child process) and the
    lock-step run end normally, measure every tick, and leave nothing running."""
    from tools.bench_sections import lockstep_run
    from tools.bench_transport import realtime_slcan, realtime_virtual
    for run in (realtime_virtual, realtime_slcan):
        r = run(0.4)
        res = r["result"]
        assert int(res.exit_code) == 0, res.stop_reason
        assert len(r["tick_cpu_s"]) >= res.n_ticks - 2 > 50
        assert r["stats"]["encoder_frames"] > 100 and r["stats"]["decode_errors"] == 0
    ls = lockstep_run("ideal", 0.5)
    assert ls["exit_code"] == 0 and ls["active_ticks"] > 100
    assert len(ls["tick_wall_s"]) == 249                 # 250 ticks; the last has no next sleep
    assert ls["varphi_err_rad"].size > 10 and abs(ls["varphi_err_rad"]).max() < 1e-6
