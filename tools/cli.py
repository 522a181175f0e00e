"""The `bfly` command line: one entry point, one sub-command per job.

Every sub-command takes `--config FILE` (see `tools.config`); options override the file.
Errors in input (bad config, impossible designs, bad tables) print one clear line to
stderr and exit with code 2; internal failures exit 1.
"""
from __future__ import annotations

import argparse
import sys

from gains.strict import ConfigError

COMMANDS = {
    "gains": ("tools.cmd_gains", "design a gain table (orbit, LQR, sync terms)"),
    "sim": ("tools.cmd_sim", "simulate one robot under one law (Figs. 3, 4)"),
    "compare": ("tools.cmd_compare", "compare the four laws over initial lateness and error"),
    "run": ("tools.cmd_run", "drive a robot through the HAL (CAN, or the simulated robot)"),
    "sim-robot": ("tools.cmd_sim_robot", "the simulated robot as a process (hardware-in-the-loop)"),
    "fleet": ("tools.cmd_fleet", "a fleet of robots keeping one schedule (Figs. 5-7)"),
    "report": ("tools.cmd_report", "reproduce the paper's experiments: figures and a report"),
    "calibrate": ("tools.cmd_calibrate", "camera calibration from checkerboard images"),
    "track": ("tools.cmd_track", "run the ball tracker on a recorded video"),
    "demo": ("tools.cmd_demo", "the main job: simulated robot end to end"),
    "bench": ("tools.cmd_bench", "measure speed and accuracy on this machine"),
    "monitor": ("tools.cmd_monitor", "a live web page of a robot or a fleet (or a recorded run)"),
}


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="bfly", description="Orbital stabilization and time "
                                "synchronization of underactuated robots (Butterfly robot).")
    sub = p.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    import importlib
    for name, (module, help_) in COMMANDS.items():
        sp = sub.add_parser(name, help=help_, description=help_)
        sp.add_argument("--config", metavar="FILE", help="TOML config file (strict schema)")
        mod = importlib.import_module(module)
        mod.add_arguments(sp)
        sp.set_defaults(_run=mod.run)
    return p


class UserError(Exception):
    """Bad input from the user: printed as one line, exit code 2."""


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    from gains.orbit import OrbitError
    from gains.riccati import RiccatiError
    from gains.sync import SyncDesignError
    from gains.table import GainTableError
    try:
        return int(args._run(args) or 0)
    except (ConfigError, OrbitError, RiccatiError, SyncDesignError, GainTableError, UserError) as exc:
        print(f"bfly {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"bfly {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
