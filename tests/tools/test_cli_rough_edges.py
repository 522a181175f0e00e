"""Bad input to every `bfly` command: one line naming the option or path, exit code 2,
no traceback, nothing created, changed or destroyed (issue 16, rough edges and bugs 5,
6, 7, 11).

Table-driven and in-process (`tools.cli.main`, which is what the `bfly` script runs):
every case is refused before any work starts, so the whole file takes seconds. Each
case runs in a fresh directory holding the fixtures below; the test snapshots every
file under it before and after ("full" there is a twin of /dev/full: the real one is
never touched, even by a regression), and asserts they are identical.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import socket
import stat
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

from tools.cli import main

ROOT = os.geteuid() == 0


def _closed_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


@pytest.fixture
def here(tmp_path, monkeypatch):
    """A directory of fixtures: a gain table, a telemetry file, broken configs, a FIFO,
    a symbolic link, a video stand-in, an image."""
    monkeypatch.chdir(tmp_path)
    shutil.copy(default_table_path(), "t.bfg")
    Path("tel.csv").write_text("# bfly telemetry\nt_start_s,state\n0.0,1\n")
    Path("x.csv").write_text("t_s,vartheta_rad\n0,0\n")
    Path("bin.toml").write_bytes(b"\x00\x01\xff\xfe garbage")
    Path("u16.toml").write_bytes("[plant]\ng_m_s2 = 9.81\n".encode("utf-16"))
    Path("cfgdir.toml").mkdir()
    Path("outdir").mkdir()
    Path("busy.json.partial").mkdir()
    Path("unread.toml").write_text("[plant]\n")
    os.chmod("unread.toml", 0)
    Path("list.json").write_text("[1, 2, 3]\n")
    Path("nopath.toml").write_text('[plant]\npath_file = "missing_path.json"\n')
    Path("binpath.json").write_bytes(b"\x89PNG\r\n\x1a\n\x00\x00")
    Path("binpath.toml").write_text('[plant]\npath_file = "binpath.json"\n')
    Path("noam.json").write_text('{"B_m": [0.1]}\n')
    Path("noam.toml").write_text('[plant]\npath_file = "noam.json"\n')
    Path("rim.toml").write_text("[plant]\nrim_coeffs_m = [1e308]\n")
    Path("g.toml").write_text("[plant]\ng_m_s2 = 1e308\n")
    Path("cells.toml").write_text("[design]\ncells = 1048576\n")
    Path("v.avi").write_bytes(b"RIFF....AVI not really a video")
    Path("img.png").write_bytes(b"\x89PNG not really an image")
    Path("existing.json").write_text("{}\n")
    Path("report_file").write_text("a file where a directory is expected\n")
    os.mkfifo("fifo")
    os.mkfifo("key.fifo", 0o600)
    Path("any.json5").write_text('{listen: {endpoints: ["tcp/0.0.0.0:7447"]}}\n')
    Path("mcast.json5").write_text('{listen: {endpoints: ["tcp/127.0.0.1:7447"]}, '
                                   'scouting: {multicast: {enabled: true}}}\n')
    Path("nolisten.json5").write_text('{connect: {endpoints: ["tcp/127.0.0.1:7447"]}}\n')
    os.symlink("existing.json", "link.json")
    _full_device("full")
    yield tmp_path


def _full_device(name: str) -> None:
    """A /dev/full twin inside the test directory (root: mknod c 1 7), so that a
    regression replaces a throw-away node, never the host's /dev/full; not root: a FIFO
    (refused by the same rule: not a regular file)."""
    try:
        os.mknod(name, stat.S_IFCHR | 0o666, os.makedev(1, 7))
    except (PermissionError, AttributeError):
        os.mkfifo(name)


def default_table_path() -> str:
    from importlib import resources
    return str(resources.files("gains").joinpath("data/default.bfg"))


def _snapshot(root: Path) -> dict:
    out = {}
    for p in sorted(root.rglob("*")):
        st = os.lstat(p)
        if stat.S_ISREG(st.st_mode):
            out[str(p)] = ("file", hashlib.sha256(p.read_bytes()).hexdigest(), st.st_mode)
        elif stat.S_ISLNK(st.st_mode):
            out[str(p)] = ("link", os.readlink(p))
        else:
            out[str(p)] = (stat.S_IFMT(st.st_mode), st.st_mode, st.st_rdev)
    return out


PORT = _closed_port()

#: (id, argv, words that must appear in the one stderr line)
CASES = [
    # output paths that do not exist, are directories, devices, FIFOs, links
    ("sim --json in a missing dir", ["sim", "--json", "no_such_dir/m.json"], "no_such_dir"),
    ("sim --json DIR", ["sim", "--json", "outdir"], "--json outdir"),
    ("sim --json /dev/full", ["sim", "--json", "full"], "--json full"),
    ("sim --plot DIR", ["sim", "--plot", "outdir"], "--plot outdir"),
    ("sim --plot -", ["sim", "--plot", "-"], "--plot -"),
    ("gains --out /dev/full", ["gains", "--out", "full"], "--out full: is not a regular file"),
    ("gains --out DIR", ["gains", "--out", "outdir"], "--out outdir"),
    ("gains --out FIFO", ["gains", "--out", "fifo"], "--out fifo"),
    ("gains --out symlink", ["gains", "--out", "link.json"], "symbolic link"),
    ("gains --out missing dir", ["gains", "--out", "no_such_dir/g.bfg"], "no_such_dir does not exist"),
    ("report --out FILE", ["report", "--out", "report_file"], "--out report_file"),
    ("compare --out FILE", ["compare", "--out", "report_file"], "--out report_file"),
    ("compare --json DIR", ["compare", "--json", "outdir"], "--json outdir"),
    ("bench --json DIR", ["bench", "--json", "outdir"], "--json outdir"),
    ("bench --json /dev/full", ["bench", "--json", "full"], "--json full"),
    ("run --telemetry DIR", ["run", "--backend", "sim", "--telemetry", "outdir"], "--telemetry outdir"),
    ("run --telemetry FIFO", ["run", "--backend", "sim", "--telemetry", "fifo"], "--telemetry fifo"),
    ("fleet --workdir FILE", ["fleet", "--workdir", "existing.json"], "--workdir existing.json"),
    ("fleet --json /dev/full", ["fleet", "--lockstep", "--json", "full"], "--json full"),
    # bfly robust follows the same rules, before any cell runs (issue 24, bug 3)
    ("robust --json /dev/full", ["robust", "--json", "full"], "--json full"),
    ("robust --json DIR", ["robust", "--json", "outdir"], "--json outdir"),
    ("robust --json FIFO", ["robust", "--json", "fifo"], "--json fifo"),
    ("robust --plot -", ["robust", "--plot", "-"], "--plot -"),
    ("robust --json = --plot", ["robust", "--json", "x.png", "--plot", "x.png"], "same file"),
    ("robust --json FILE.partial DIR", ["robust", "--json", "busy.json"], "busy.json.partial"),
    # one path as input and output (bug 5)
    ("run --table = --telemetry", ["run", "--backend", "sim", "--table", "t.bfg", "--telemetry", "t.bfg"],
     "--telemetry t.bfg is the input --table"),
    ("run --table = --telemetry (./)", ["run", "--backend", "sim", "--table", "t.bfg", "--telemetry", "./t.bfg"],
     "is the input --table"),
    ("sim --table = --json", ["sim", "--table", "t.bfg", "--json", "t.bfg"], "--json t.bfg is the input --table"),
    ("run --telemetry = --json", ["run", "--backend", "sim", "--telemetry", "x.csv", "--json", "x.csv"],
     "--telemetry and --json name the same file"),
    ("run --telemetry = --plot", ["run", "--backend", "sim", "--telemetry", "x.csv", "--plot", "x.csv"],
     "same file"),
    ("gains --params = --out", ["gains", "--params", "g.toml", "--out", "g.toml"], "is the input --params"),
    ("fleet --fleet-key = --json", ["fleet", "--fleet-key", "x.csv", "--json", "x.csv"],
     "is the input --fleet-key"),
    ("track VIDEO = --csv", ["track", "v.avi", "--ball-radius-px", "5", "--csv", "v.avi"],
     "--csv v.avi is the input VIDEO"),
    ("calibrate IMAGE = --out", ["calibrate", "img.png", "--out", "img.png"], "--out img.png is the input"),
    # bad config files
    ("config binary", ["sim", "--config", "bin.toml"], "bin.toml is not valid TOML"),
    ("config UTF-16", ["sim", "--config", "u16.toml"], "u16.toml is not valid TOML"),
    ("config a directory", ["sim", "--config", "cfgdir.toml"], "cfgdir.toml is a directory"),
    ("config missing", ["gains", "--config", "missing.toml"], "missing.toml"),
    ("[plant] path_file missing", ["sim", "--config", "nopath.toml"], "missing_path.json"),
    ("[plant] path_file binary", ["sim", "--config", "binpath.toml"], "binpath.json"),
    ("[plant] path_file without A_m", ["gains", "--config", "noam.toml"], "'A_m'"),
    ("[plant] rim_coeffs_m 1e308", ["sim", "--config", "rim.toml"], "rim_coeffs_m"),
    ("[plant] g_m_s2 1e308", ["gains", "--config", "g.toml"], "g_m_s2"),
    ("[design] cells 1048576", ["gains", "--config", "cells.toml"], "cells"),
    ("gains --params list.json", ["gains", "--params", "list.json"], "list.json"),
    ("a telemetry file as a table", ["sim", "--table", "tel.csv"], "tel.csv: not a bfly gain table"),
    # --config refused where it is not read (bug 7)
    ("compare --config", ["compare", "--config", "/nonexistent.toml"], "--config"),
    ("report --config", ["report", "--config", "/nonexistent.toml"], "--config"),
    ("bench --config", ["bench", "--config", "/nonexistent.toml"], "--config"),
    ("monitor --config", ["monitor", "--config", "/nonexistent.toml"], "--config"),
    ("track --config", ["track", "--config", "/nonexistent.toml", "v.avi", "--csv", "o.csv"], "--config"),
    ("calibrate --config", ["calibrate", "--config", "/nonexistent.toml", "img.png", "--out", "c.json"],
     "--config"),
    # absurd numbers (bug 11 and the rough edges)
    ("gains --Q 1e308", ["gains", "--Q", "1e308,1,1"], "--Q"),
    ("gains --R 1e308", ["gains", "--R", "1e308"], "--R: must be in"),
    ("gains --cells 1048576", ["gains", "--cells", "1048576"], "--cells"),
    ("gains --period inf", ["gains", "--period", "inf"], "--period"),
    ("sim --seed -1", ["sim", "--seed", "-1"], "--seed"),
    ("sim --rate 0.001", ["sim", "--rate", "0.001"], "--rate"),
    ("sim --duration 1e308", ["sim", "--duration", "1e308"], "--duration"),
    ("sim --duration nan", ["sim", "--duration", "nan"], "--duration"),
    ("sim --camera-rate 1e9", ["sim", "--camera-rate", "1e9"], "--camera-rate"),
    ("sim --xi0 1e308", ["sim", "--xi0", "1e308,0,0"], "--xi0"),
    ("run --camera-rate 1e9", ["run", "--backend", "sim", "--camera-rate", "1e9"], "--camera-rate"),
    ("run --duration 1e308", ["run", "--backend", "sim", "--duration", "1e308"], "--duration"),
    ("run --xi0 1e308", ["run", "--backend", "sim", "--xi0", "1e308,0,0"], "--xi0"),
    ("run --dropout 5,1", ["run", "--backend", "sim", "--dropout", "5,1"], "--dropout"),
    ("run --can-bitrate -5", ["run", "--backend", "can", "--can-bitrate", "-5"], "--can-bitrate"),
    ("run --rate 1e9", ["run", "--backend", "sim", "--rate", "1e9"], "--rate"),
    ("report --jobs 0", ["report", "--jobs", "0"], "--jobs"),
    ("robust --jobs 0", ["robust", "--jobs", "0"], "--jobs"),
    ("robust --seeds -5", ["robust", "--seeds", "-5"], "--seeds"),
    ("robust --seeds 2**32", ["robust", "--seeds", "4294967296"], "--seeds"),
    ("robust --scheduler-timeout nan", ["robust", "--scheduler-timeout", "nan"], "--scheduler-timeout"),
    # --scheduler: a wrong scheme, no listener (issue 24, bug 5; a silent and a garbage
    # server: tests/tools/test_robust.py)
    ("robust --scheduler http://", ["robust", "--scheduler", f"http://127.0.0.1:{PORT}"], "only tcp://"),
    ("robust --scheduler no port", ["robust", "--scheduler", "tcp://127.0.0.1"], "expected tcp://HOST:PORT"),
    ("robust --scheduler nobody listens", ["robust", "--scheduler", f"tcp://127.0.0.1:{PORT}"],
     f"scheduler tcp://127.0.0.1:{PORT}: cannot connect"),
    ("compare --jobs 0", ["compare", "--jobs", "0"], "--jobs"),
    ("fleet --robots 0", ["fleet", "--lockstep", "--robots", "0"], "--robots"),
    ("fleet --duration 1e308", ["fleet", "--lockstep", "--duration", "1e308"], "--duration"),
    ("fleet 256 robots x 1e4 s", ["fleet", "--lockstep", "--robots", "256", "--duration", "1e4"],
     "--robots x --duration"),
    ("fleet processes --sync-off-at", ["fleet", "--sync-off-at", "3"], "--sync-off-at"),
    ("fleet processes --publish-rate", ["fleet", "--publish-rate", "30"], "--publish-rate"),
    ("fleet --rt-priority 100", ["fleet", "--rt-priority", "100"], "--rt-priority"),
    ("demo --duration 1e308", ["demo", "--duration", "1e308"], "--duration"),
    ("check --rate 1e9", ["check", "--rate", "1e9"], "--rate"),
    ("check --json DIR", ["check", "--json", "outdir"], "--json outdir"),
    ("monitor --keep-min 0", ["monitor", "--keep-min", "0"], "--keep-min"),
    ("zero --listen-s 1e308", ["zero", "--listen-s", "1e308"], "--listen-s"),
    ("check --can-bitrate -5", ["check", "--can-bitrate", "-5"], "--can-bitrate"),
    ("zero --json = --calib", ["zero", "--calib", "x.csv", "--json", "x.csv"], "is the input --calib"),
    ("calibrate --square-m 1e308", ["calibrate", "img.png", "--square-m", "1e308", "--out", "c.json"],
     "--square-m"),
    ("track --ball-radius-px 0", ["track", "v.avi", "--ball-radius-px", "0", "--csv", "o.csv"],
     "--ball-radius-px"),
    # isolation weakened without a word (issue 24, bug 7): a Zenoh file that listens on every
    # interface, joins multicast, or leaves Zenoh's all-interfaces default listen endpoint
    ("run --zenoh-config 0.0.0.0", ["run", "--backend", "sim", "--clock", "wall", "--fleet", "f",
                                    "--zenoh-config", "any.json5"], "listens on tcp/0.0.0.0:7447"),
    ("run --zenoh-config multicast", ["run", "--backend", "sim", "--clock", "wall", "--fleet", "f",
                                      "--zenoh-config", "mcast.json5"], "multicast scouting on"),
    ("run --zenoh-config no listen", ["run", "--backend", "sim", "--clock", "wall", "--fleet", "f",
                                      "--zenoh-config", "nolisten.json5"], "listens on tcp/[::]:0"),
    # hangs on FIFOs (bug 8)
    ("run --fleet-key FIFO", ["run", "--backend", "sim", "--clock", "wall", "--fleet", "f",
                              "--zenoh-listen", "tcp/127.0.0.1:7447", "--fleet-key", "key.fifo"],
     "not a regular file"),
    ("fleet --fleet-key FIFO", ["fleet", "--fleet-key", "key.fifo"], "not a regular file"),
    # fleet names: '/' never reached the monitor, '*' / '#' published on a wildcard (bug 11)
    ("run --fleet-name a/b", ["run", "--backend", "sim", "--fleet-name", "a/b"], "--fleet-name"),
    ("run --fleet-name *", ["run", "--backend", "sim", "--fleet-name", "*"], "--fleet-name"),
    ("fleet --fleet-name #", ["fleet", "--fleet-name", "#"], "--fleet-name"),
    ("run --fleet **", ["run", "--backend", "sim", "--fleet", "**"], "--fleet"),
    ("monitor --fleet a/b", ["monitor", "--fleet", "a/b"], "--fleet"),
    # a refused CAN start leaves no telemetry file
    ("run: refused CAN start", ["run", "--backend", "can", "--can-interface", "slcan", "--can-channel",
                                f"socket://127.0.0.1:{PORT}", "--telemetry", "can_tel.csv", "--quiet"],
     "cannot start the can backend"),
]


@pytest.mark.parametrize("argv,words", [pytest.param(*c[1:], id=c[0]) if type(c) is tuple else c
                                        for c in CASES])
def test_refused_with_one_line_and_nothing_touched(here, capsys, argv, words):
    before = _snapshot(here)
    rc = main(list(argv))
    out, err = capsys.readouterr()
    assert rc == 2, (rc, err)
    assert err.count("\n") == 1 and err.endswith("\n"), err
    assert err.startswith(f"bfly {argv[0]}: error: "), err
    assert words in err, err
    assert "Traceback" not in err + out
    assert _snapshot(here) == before


def test_gains_r_message_is_not_the_eigenvalue_riddle(here, capsys):
    """`gains --R 1e308` used to say "has 3 eigenvalues inside the unit circle, expected 3"."""
    assert main(["gains", "--R", "1e308"]) == 2
    assert "eigenvalues" not in capsys.readouterr().err


def test_a_telemetry_file_as_a_table_does_not_talk_of_pickles(here, capsys):
    assert main(["sim", "--table", "tel.csv"]) == 2
    assert "pickle" not in capsys.readouterr().err


def test_the_input_survives_a_same_path_attempt(here, capsys):
    """Bug 5: the table given as input and as telemetry output is left byte for byte."""
    digest = hashlib.sha256(Path("t.bfg").read_bytes()).hexdigest()
    assert main(["run", "--backend", "sim", "--table", "t.bfg", "--telemetry", "t.bfg"]) == 2
    assert main(["sim", "--table", "t.bfg", "--json", "t.bfg"]) == 2
    assert hashlib.sha256(Path("t.bfg").read_bytes()).hexdigest() == digest
    from gains.table import GainTable
    GainTable.load("t.bfg")


def test_unreadable_config_is_refused_in_one_line():
    """A mode-000 --config file: refused in one line, nothing written. Root reads any file, so
    as root the command runs in a child that drops to nobody after its imports (as the
    real-time fallback test does): the case runs everywhere instead of skipping under root."""
    d = Path(tempfile.mkdtemp(prefix="bfly_unread_"))
    try:
        os.chmod(d, 0o755)
        (d / "unread.toml").write_text("[plant]\n")
        os.chmod(d / "unread.toml", 0)
        # the same refusal on a missing file first, quietly, as root: it imports everything
        # the path needs (the interpreter's own library may be unreadable to nobody)
        code = ("import contextlib, io, os, sys; import tools.cli as c\n"
                "with contextlib.redirect_stderr(io.StringIO()):\n"
                "    assert c.main(['sim', '--config', 'missing.toml']) == 2\n"
                "os.geteuid() == 0 and (os.setgid(65534), os.setuid(65534))\n"
                "sys.exit(c.main(['sim', '--config', 'unread.toml']))")
        p = subprocess.run([sys.executable, "-c", code], cwd=d, capture_output=True, text=True,
                           timeout=120)
        assert p.returncode == 2, p.stderr
        assert p.stderr.count("\n") == 1 and p.stderr.startswith("bfly sim: error: "), p.stderr
        assert "unread.toml" in p.stderr and "Traceback" not in p.stderr + p.stdout
        assert sorted(x.name for x in d.iterdir()) == ["unread.toml"]
    finally:
        shutil.rmtree(d, ignore_errors=True)
