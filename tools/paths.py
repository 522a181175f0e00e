"""Which `bfly` options are input files, output files and output directories, checked
before a command starts (`tools.cli.main` calls `check_paths` after parsing).

The rules are `gains.files`: an output is a regular file or a new name in an existing,
writable directory (for a command's own default destination, e.g. out/run/, missing
directories are allowed: the command creates them);
an output directory exists or can be made in an existing parent; no output names an
input or another output (`bfly run --table t.bfg --telemetry t.bfg`, `bfly sim --table
t.bfg --json t.bfg` are refused before anything is written). '-' means stdout where a
command accepts it (`--json -`). `bfly track` / `bfly calibrate` check their own
arguments with the same helpers (`vision.cli`).
"""
from __future__ import annotations

from gains.files import check_distinct, check_output_dir, check_output_path

#: command -> (input options, output file options, output directory options); names are
#: the option flags (dest = flag without dashes, '-' -> '_')
PATHS: dict[str, tuple[tuple[str, ...], tuple[str, ...], tuple[str, ...]]] = {
    "gains": (("--config", "--params"), ("--out",), ()),
    "sim": (("--config", "--table"), ("--json", "--plot", "--record"), ()),
    "run": (("--config", "--table", "--calib", "--zenoh-config"),
            ("--telemetry", "--json", "--plot", "--can-record", "--record"), ()),
    "clock": (("--config", "--zenoh-config"), ("--json",), ()),
    "fleet": (("--config", "--table", "--fleet-key"), ("--json", "--plot", "--series", "--record"),
              ("--workdir",)),
    "compare": (("--config",), ("--json",), ("--out",)),
    "report": (("--config",), (), ("--out",)),
    "bench": (("--config",), ("--json",), ()),
    "demo": (("--config",), (), ("--out",)),
    "sim-robot": (("--config",), (), ()),
    "check": (("--config", "--calib"), ("--json", "--can-record"), ()),
    "zero": (("--config", "--calib"), ("--json", "--can-record"), ()),
    "monitor": (("--config", "--file", "--fleet-key"), (), ()),
    "excite": (("--config",), ("--out",), ()),
    "identify": (("--config", "--runs"), ("--json", "--plot", "--toml-out"), ()),
    "replay": (("--config", "--runs", "--table"), ("--json",), ()),
    "log": (("--config", "--input"), ("--output", "--json"), ()),
    "robust": ((), ("--json", "--plot"), ()),
}

#: outputs whose value may be '-' (stdout)
STDOUT_OK = {"--json"}


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def check_paths(command: str, args, defaults: dict) -> None:
    """Refuse bad output paths and input/output clashes (OutputPathError, one line).

    defaults: {dest: parser default}; an output left at its default may lack its parent
    directories (the command creates them), any other must be in an existing directory.
    Creates nothing.
    """
    ins, outs, dirs = PATHS.get(command, ((), (), ()))
    get = lambda f: getattr(args, _dest(f), None)          # noqa: E731
    inputs = {}
    for f in ins:                       # a list of inputs (bfly identify RUN...): each one
        v = get(f)
        if isinstance(v, (list, tuple)):
            inputs.update({f"{f}[{i}]": x for i, x in enumerate(v)})
        else:
            inputs[f] = v
    outputs = {f: get(f) for f in outs}
    for f, v in list(outputs.items()):
        if not v:
            continue
        if v == "-" and f in STDOUT_OK:
            outputs[f] = None
            continue
        check_output_path(v, f, parents=v == defaults.get(_dest(f)))
    check_distinct(inputs, outputs)
    for f in dirs:
        v = get(f)
        if v:
            check_output_dir(v, f, parents=v == defaults.get(_dest(f)))
