"""``vhcap-server``: the capture server."""

from __future__ import annotations

import argparse
import sys

from vhcap import console


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-server",
        description=(
            "Capture server: triggers the camera clients, ANDs their partial hulls into the full voxel hull, "
            "triangulates head, hands and feet, shows everything live in rerun, and records recording.npz."
        ),
    )
    p.add_argument("--calib", help="rig.toml of the studio")
    p.add_argument("--record", help="recording.npz to write")
    p.add_argument("--bind", default="tcp://127.0.0.1:5555", help="address to listen on (default: tcp://127.0.0.1:5555)")
    return p


def main(argv: list[str] | None = None) -> int:
    build_parser().parse_args(argv)
    return console.not_yet("vhcap-server", "live capture", issue=7)


if __name__ == "__main__":
    sys.exit(main())
