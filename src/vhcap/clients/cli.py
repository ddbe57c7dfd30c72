"""``vhcap-client``: one capture PC's camera client."""

from __future__ import annotations

import argparse
import sys

from vhcap import console


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-client",
        description=(
            "Camera client for one capture PC: grabs its cameras on the server's trigger, cuts the person's silhouette "
            "out of each view (cast shadows removed), carves its partial voxel hull, tracks head, hands and feet by "
            "skin colour, and pushes run-length-encoded hulls and 2D features to vhcap-server over ZeroMQ."
        ),
    )
    p.add_argument("--cams", required=True, help="OpenCV sources, comma-separated: device indices, video files or URLs")
    p.add_argument("--calib", help="rig.toml of the studio")
    p.add_argument("--server", default="tcp://127.0.0.1:5555", help="server address (default: tcp://127.0.0.1:5555)")
    return p


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    return console.not_yet("vhcap-client", "live capture", issue=7)


if __name__ == "__main__":
    sys.exit(main())
