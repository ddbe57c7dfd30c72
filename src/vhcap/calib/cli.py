"""``vhcap-calib``: calibrate the studio's cameras from a board."""

from __future__ import annotations

import argparse
import sys

from vhcap import console


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-calib",
        description=(
            "Calibrate the studio: intrinsics per camera from a checkerboard or ChArUco board moved in front of it, "
            "extrinsics from the board lying on the floor (world origin at a board corner, z up), refined by bundle "
            "adjustment; writes rig.toml in aniposelib's layout with a report and pictures per camera."
        ),
    )
    p.add_argument("videos", nargs="*", help="calibration videos or image folders, one per camera")
    p.add_argument("--out", default="rig.toml", help="rig file to write (default: rig.toml)")
    return p


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    return console.not_yet("vhcap-calib", "calibration from a board", issue=6)


if __name__ == "__main__":
    sys.exit(main())
