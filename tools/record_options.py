"""The `--record F.mcap` option of `bfly run`, `sim`, `fleet` (and `excite`), and the
metadata every recording carries: the command line, the options, the config file's
sections and the run's spec (law, loop)."""
from __future__ import annotations

import sys

from gains.config_validation import ConfigError

__all__ = ["add_record_argument", "run_metadata", "check_record_path", "run_recording"]


def add_record_argument(p, what: str = "the run") -> None:
    p.add_argument("--record", metavar="F.mcap", default=None,
                   help=f"also record {what} as MCAP (Foxglove, PlotJuggler; docs/monitor.md): "
                        "channels /bfly/<fleet>/<robot>/{tick,drive,fleet,log}")
    p.add_argument("--record-frames", type=float, default=0.0, dest="record_frames", metavar="HZ",
                   help="with --record and a camera (--camera render, --ball camera): also record "
                        "camera frames at this rate as JPEG (channel .../camera; default 0: none)")


def check_record_path(args) -> None:
    """--record must name an .mcap file; --record-frames needs --record and a rate >= 0
    (ConfigError, exit code 2)."""
    rec = getattr(args, "record", None)
    if rec and not str(rec).endswith(".mcap"):
        raise ConfigError(f"--record: the recording is an MCAP file, name it *.mcap (got {rec!r})")
    hz = getattr(args, "record_frames", 0.0) or 0.0
    if not (hz >= 0 and hz <= 30):
        raise ConfigError(f"--record-frames: a rate 0..30 Hz (a low rate: frames are large), got {hz!r}")
    if hz and not rec:
        raise ConfigError("--record-frames: frames go into the --record F.mcap file; give --record")


def run_recording(args, cfg, lc, lcfg, member, prog, ball=None):
    """`bfly run --record`: the recorder (a `tools.recording_live.LiveRecording`, started
    once the CSV is open) or None; with --record-frames a `vision.frame_tap.FrameTap` on the
    camera's frame processor writes JPEGs beside the recording for the recorder to take."""
    if not args.record:
        return None
    from firmware_py.stream import DEFAULT_FLEET
    from tools.recording_live import LiveRecording
    robot = member.cfg.robot_id if member is not None else (args.robot_id or 0)
    fleet = args.fleet_name or DEFAULT_FLEET
    frames, chans = [], "tick,drive,fleet,log"
    hz = getattr(args, "record_frames", 0.0) or 0.0
    proc = getattr(ball, "processor", None)
    if hz and proc is None:
        prog("--record-frames: no camera in this run (its ball comes from another sensor): no frames")
    elif hz:
        from vision.frame_tap import FrameTap
        d = f"{args.record}.frames"
        proc.frame_tap = FrameTap(d, hz)
        frames, chans = [(d, fleet, robot)], chans + ",camera"
    prog(f"recording {args.record}: channels /bfly/{fleet}/{robot}/{{{chans}}}")
    return LiveRecording(args.record, [(args.telemetry, fleet, robot)],
                         {"bfly": run_metadata("run", args, cfg, lc, lcfg)}, frames=frames)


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
