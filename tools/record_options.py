"""The `--record F.mcap` option of `bfly run`, `sim`, `fleet` (and `excite`), and the
metadata every recording carries: the command line, the options, the config file's
sections and the run's spec (law, loop)."""
from __future__ import annotations

import sys

from gains.config_validation import ConfigError

__all__ = ["add_record_argument", "run_metadata", "check_record_path"]


def add_record_argument(p, what: str = "the run") -> None:
    p.add_argument("--record", metavar="F.mcap", default=None,
                   help=f"also record {what} as MCAP (Foxglove, PlotJuggler; docs/monitor.md): "
                        "channels /bfly/<fleet>/<robot>/{tick,drive,fleet,log}")


def check_record_path(args) -> None:
    """--record must name an .mcap file (ConfigError, exit code 2)."""
    rec = getattr(args, "record", None)
    if rec and not str(rec).endswith(".mcap"):
        raise ConfigError(f"--record: the recording is an MCAP file, name it *.mcap (got {rec!r})")


def _plain(obj):
    try:
        from gains.config_validation import to_dict
        return to_dict(obj)
    except Exception:       # not a config dataclass: its text
        return str(obj)


def run_metadata(command: str, args, cfg=None, law=None, loop=None, **extra) -> dict:
    """The "bfly" metadata record: command, argv, options, config sections, spec."""
    opts = {k: v for k, v in sorted(vars(args).items())
            if not k.startswith("_") and not callable(v)}
    meta = {"command": f"bfly {command}", "argv": list(sys.argv), "options": opts}
    if cfg is not None:
        sections = getattr(cfg, "_s", None) or {}
        meta["config"] = {name: _plain(sec) for name, sec in sections.items()}
    spec = {}
    if law is not None:
        spec["law"] = _plain(law)
    if loop is not None:
        spec["loop"] = _plain(loop)
    meta["spec"] = spec
    meta.update(extra)
    return meta
