"""Shared fixtures: the committed tiny take, and bigger synthetic takes rendered once, lazily, and cached.

Rendered takes live in tests/.cache/<key>, the key hashing the settings and the synthetic studio's source code, so a
change to the renderer never serves a stale take. Set VHCAP_TEST_CACHE to put the cache elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY_TAKE = REPO / "fixtures" / "tiny_take"
SHARED_BVH = REPO.parent / "shared" / "data" / "bvh"
CACHE = Path(os.environ.get("VHCAP_TEST_CACHE", REPO / "tests" / ".cache"))


def shared_clip(name: str) -> Path:
    """A shared BVH clip, or skip the test saying why."""
    path = SHARED_BVH / name
    if not path.is_file():
        pytest.skip(f"shared motion clip {path} is not present (../shared/data/bvh beside the checkout)")
    return path


def render_cached(**settings) -> Path:
    """Render (or reuse) a synthetic take with these TakeSettings fields."""
    from vhcap.synth.studio import TakeSettings, cached_take

    return cached_take(TakeSettings(**settings), CACHE)


@pytest.fixture(scope="session")
def tiny_take() -> Path:
    """The committed tiny take: 160x120, 4 cameras, 10 fps, 10 init frames + 6 frames of waving."""
    if not (TINY_TAKE / "truth.npz").is_file():
        pytest.fail(f"{TINY_TAKE} is missing: regenerate it with `python -m vhcap.synth.fixtures`")
    return TINY_TAKE


@pytest.fixture(scope="session")
def take_factory():
    return render_cached


def cylinder_occupancy(grid, segments, radius):
    """Occupancy of ``grid`` (bool of its shape): voxel centres within ``radius`` of any segment (a, b)."""
    import numpy as np

    centres = grid.centres()
    inside = np.zeros(len(centres), bool)
    for a, b in segments:
        ab = b - a
        t = np.clip((centres - a) @ ab / (ab @ ab), 0, 1)
        inside |= np.linalg.norm(centres - a - t[:, None] * ab, axis=1) <= radius
    return inside.reshape(grid.shape)
