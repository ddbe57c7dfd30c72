"""Regenerate the committed test fixtures: ``python -m vhcap.synth.fixtures [REPO]``."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

from vhcap.synth.studio import TakeSettings, make_take

#: The tiny take the fast tests read: small images, few frames, all four cameras.
TINY_TAKE_SETTINGS = TakeSettings(motion="wave", size=(160, 120), fps=10.0, frames=6, background_frames=30, seed=7)


def main(argv: list[str] | None = None) -> int:
    repo = Path((argv or sys.argv[1:] or ["."])[0])
    out = repo / "fixtures" / "tiny_take"
    shutil.rmtree(out, ignore_errors=True)
    make_take(out, TINY_TAKE_SETTINGS)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
