"""`bfly calibrate IMAGES...`: camera calibration from checkerboard images (vision.cli)."""
import argparse


def add_arguments(p):
    p.add_argument("rest", nargs=argparse.REMAINDER, help="see `bfly calibrate -- --help`")


def run(args) -> int:
    from vision.cli import calibrate_main
    return calibrate_main(args.rest)
