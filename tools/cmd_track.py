"""`bfly track VIDEO --csv OUT`: the ball tracker on a recorded video (vision.cli)."""
import argparse


def add_arguments(p):
    p.add_argument("rest", nargs=argparse.REMAINDER, help="see `bfly track -- --help`")


def run(args) -> int:
    from vision.cli import track_main
    return track_main(args.rest)
