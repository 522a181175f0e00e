"""`bfly demo`: the main job (grows with the project)."""
from __future__ import annotations

from tools.cmd_gains import format_summary
from tools.common import Progress
from tools.config import load_config


def add_arguments(p):
    p.add_argument("--out", default="out/demo", help="output directory")


def run(args) -> int:
    from pathlib import Path
    from gains.table import GainTable
    cfg = load_config(args.config)
    table = GainTable.default()
    table.check_plant(cfg.plant)
    s = dict(table.meta["summary"])
    s["table_path"] = "default (shipped with the package)"
    print(format_summary(s))
    return 0
