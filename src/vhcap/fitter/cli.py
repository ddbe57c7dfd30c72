"""``vhcap-fit``: fit the two-layer skeleton to a recording, offline."""

from __future__ import annotations

import argparse
import sys

from vhcap import console


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-fit",
        description=(
            "Offline fitter: fits the two-layer kinematic skeleton (layer 1 aimed at the tracked head, wrists and "
            "ankles; layer 2's elbow and knee twist searched in the voxel hull) to every frame of a recording, and "
            "writes pose.bvh, joints.npz, body.toml and a rerun recording."
        ),
    )
    p.add_argument("recording", help="recording.npz written by vhcap-server")
    p.add_argument("--out", default="fit", help="output folder (default: fit)")
    p.add_argument("--body", help="body.toml with the body dimensions (default: estimated from the init pose)")
    return p


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    return console.not_yet("vhcap-fit", "the skeleton fitter", issue=8)


if __name__ == "__main__":
    sys.exit(main())
