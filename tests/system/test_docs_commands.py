"""Every command README.md and docs/*.md print, checked against the code (issue 24 bug 13:
the docs' "reproduce the numbers" commands had failed since the tests moved).

Each printed command (in a code block or a `code span`) is one of:
- `bfly COMMAND ...`: the command exists and every option it names is one of that
  command's options; a concrete command (no placeholder like PORT, FILE, [..], {..}, ...)
  also parses as printed. A listed subset (`RUN`) is run as printed, in-process, in a fresh
  directory, with the exit code the docs promise; every other concrete command's command
  has its reason in `NOT_RUN` (a new command in the docs must be placed in one of them).
- `scripts/X.py [--opt]`: the script exists and knows the options printed.
- `PYTHONPATH=tests python tests/.../X.py`: the file exists and runs as a script.
- `python -m pytest PATH[::NAME]...`: every path (glob) exists, every test name is in it;
  `python -m MODULE`: the module exists (`python -m tests.test_faults_hal` had not since
  the tests moved to tests/system/).
- `make TARGET`: the Makefile has the target.
"""
from __future__ import annotations

import glob
import re
import shlex
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
DOCS = [ROOT / "README.md"] + sorted((ROOT / "docs").glob("*.md"))
#: a placeholder or syntax: the command is a template, only its options are checked
TEMPLATE = re.compile(r"[\[\]{}<>|\u2026]|\.\.\.|(?<![\w.-])[A-Z][A-Z0-9_]*(?![\w])")
START = re.compile(r"^(\$ )?(\.venv/bin/)?(bfly |python |PYTHONPATH=|make |scripts/)")

#: printed commands run as printed (in a fresh directory): command -> exit code
RUN = {
    "bfly sim --duration 1": 0,
    "bfly robust --seeds -5": 2,
}
#: why the other concrete commands are not run here, per bfly command
NOT_RUN = {
    "gains": "a design takes 1.5-2.5 s; its CLI is tests/tools/test_cli_gains.py",
    "sim": "runs of more than a few simulated seconds; tests/tools/test_sim.py",
    "run": "a robot (the simulated one: tests/tools/test_run.py; the rig: needs hardware)",
    "compare": "minutes of simulations; tests/tools/test_cli_signals.py, the report tests",
    "report": "minutes of simulations",
    "robust": "the matrix takes minutes; tests/tools/test_robust.py",
    "bench": "a benchmark (minutes, timing): tests/tools/test_bench.py",
    "fleet": "a fleet of processes (tens of seconds): tests/tools/test_fleet_*.py",
    "check": "needs a drive on a bus: tests/tools/test_check.py with bfly sim-robot",
    "zero": "needs a drive on a bus: tests/system/test_lab_doc.py",
    "sim-robot": "a server until stopped: tests/tools/test_sim_robot.py, scripts/hil_pair_runs.py",
    "monitor": "a web server until stopped: tests/tools/test_monitor*.py",
    "clock": "a server until stopped: tests/tools/test_fleet_*.py",
    "demo": "the README's make demo (CI runs it)",
    "calibrate": "needs checkerboard images: tests/vision/test_vision_calibration.py",
    "track": "needs a video: tests/vision/test_vision_capture.py",
    "excite": "an experiment on a robot: tests/tools/test_identify.py",
    "identify": "needs recorded runs: tests/tools/test_identify.py",
    "replay": "needs a recorded run: tests/tools/test_replay.py",
    "log": "needs a recorded run: tests/tools/test_run_files.py",
}


def _printed() -> list[tuple[str, str, bool]]:
    """(doc file, command, in a code block) for every command the docs print (comments,
    `$ ` and a trailing `&` cut)."""
    out = []
    for doc in DOCS:
        text = doc.read_text()
        lines = [(ln, True) for blk in re.findall(r"```[a-z]*\n(.*?)```", text, re.S)
                 for ln in blk.splitlines()]
        lines += [(ln, False) for ln in re.findall(r"`([^`\n]+)`",
                                                   re.sub(r"```.*?```", "", text, flags=re.S))]
        for ln, block in lines:
            ln = ln.strip()
            if START.match(ln) and ": error:" not in ln:
                line = re.sub(r"\s+#.*$", "", ln).removeprefix("$ ").replace("\\|", "|")
                for cmd in re.split(r"\s+&&\s+|\s*;\s+", line):   # `A && B`: two commands
                    cmd = cmd.strip().removesuffix("&").strip()
                    if START.match(cmd):
                        out.append((doc.name, cmd, block))
    return out


PRINTED = _printed()


@pytest.fixture(scope="module")
def parsers():
    from tools.cli import COMMANDS, _parser
    p = _parser()
    sub = next(a for a in p._actions if a.dest == "command")
    return COMMANDS, sub.choices


def _bfly(cmd: str) -> list[str] | None:
    tokens = cmd.split()
    if tokens[0] in ("bfly", ".venv/bin/bfly"):
        return tokens[1:]
    return None


def test_the_docs_print_commands_of_every_kind():
    kinds = {c.split()[0] for _, c, _ in PRINTED}
    assert len(PRINTED) > 150 and {"bfly", "make"} <= kinds, kinds


def test_every_bfly_command_and_option_the_docs_print_exists(parsers):
    commands, subs = parsers
    bad = []
    for doc, cmd, _ in PRINTED:
        argv = _bfly(cmd)
        if not argv:
            continue
        if argv[0] not in commands:
            bad.append(f"{doc}: `{cmd}`: no command {argv[0]!r}")
            continue
        if any(a.nargs == "..." for a in subs[argv[0]]._actions):
            continue                    # its options are parsed by its module (vision.cli)
        known = set(subs[argv[0]]._option_string_actions)
        for tok in argv[1:]:
            opt = tok.split("=")[0].strip("[]{}()|,")
            if opt.startswith("--") and re.fullmatch(r"--[a-z0-9-]+", opt) and opt not in known:
                bad.append(f"{doc}: `{cmd}`: bfly {argv[0]} has no option {opt}")
    assert not bad, "\n".join(bad)


def test_every_concrete_bfly_command_parses_as_printed(parsers):
    """A command in a code block parses as printed; a `span` in the prose may be a
    fragment (`bfly run --fleet`: an option named, without its value or the options a run
    requires): it is one only if argparse says so."""
    import contextlib
    import io
    commands, subs = parsers
    bad, unplaced = [], []
    for doc, cmd, block in PRINTED:
        argv = _bfly(cmd)
        if not argv or TEMPLATE.search(cmd) or argv[0] not in commands:
            continue
        err = io.StringIO()
        try:
            with contextlib.redirect_stderr(err):
                subs[argv[0]].parse_args(shlex.split(cmd)[2:])
        except SystemExit:
            fragment = re.search(r"arguments are required|expected one argument", err.getvalue())
            if block or not fragment:
                bad.append(f"{doc}: `{cmd}`: {err.getvalue().strip().splitlines()[-1]}")
            continue
        if cmd not in RUN and argv[0] not in NOT_RUN:
            unplaced.append(f"{doc}: `{cmd}`")
    assert not bad, "do not parse:\n" + "\n".join(bad)
    assert not unplaced, "neither run nor given a reason (RUN / NOT_RUN):\n" + "\n".join(unplaced)


@pytest.mark.parametrize("cmd,code", sorted(RUN.items()))
def test_listed_commands_run_as_printed(cmd, code, tmp_path, monkeypatch):
    assert any(c == cmd for _, c, _ in PRINTED), f"`{cmd}` is no longer printed: drop it from RUN"
    monkeypatch.chdir(tmp_path)
    from tools.cli import main
    assert main(cmd.split()[1:]) == code


def test_scripts_test_modules_and_make_targets_the_docs_print_exist():
    makefile = (ROOT / "Makefile").read_text()
    bad = []
    for doc, cmd, _ in PRINTED:
        tokens = cmd.split()
        if tokens[0] == "make":
            for target in tokens[1:]:
                if not re.search(rf"^{re.escape(target)}\s*:", makefile, re.M):
                    bad.append(f"{doc}: `{cmd}`: no make target {target}")
            continue
        if "-m" in tokens[:-1]:
            mod = tokens[tokens.index("-m") + 1]
            local = ROOT / mod.replace(".", "/")
            import importlib.util
            if not (local.with_suffix(".py").exists() or (local / "__init__.py").exists()
                    or (mod.split(".")[0] not in ("tests", "scripts")
                        and importlib.util.find_spec(mod) is not None)):
                bad.append(f"{doc}: `{cmd}`: no module {mod}")
        for i, tok in enumerate(tokens):
            path, _, name = tok.partition("::")
            if re.fullmatch(r"(scripts|tests)/[\w/*.-]+\.py", path):
                files = glob.glob(str(ROOT / path))
                if not files:
                    bad.append(f"{doc}: `{cmd}`: no {path}")
                    continue
                src = "".join(Path(f).read_text() for f in files)
                if name and not re.search(rf"def {re.escape(name.split('[')[0])}\b", src):
                    bad.append(f"{doc}: `{cmd}`: no {name} in {path}")
                if path.startswith("tests/") and "pytest" not in tokens and "__main__" not in src:
                    bad.append(f"{doc}: `{cmd}`: {path} does not run as a script")
                opts = [t for t in tokens[i + 1:] if t.startswith("--")]
                bad += [f"{doc}: `{cmd}`: {path} has no option {o}" for o in opts
                        if "pytest" not in tokens and o.split("=")[0] not in src]
    assert not bad, "\n".join(bad)
