"""Shared fixtures: the committed tiny take, and bigger synthetic takes rendered once, lazily, and cached.

Rendered takes live in tests/.cache/<key>, the key hashing the settings and the synthetic studio's source code, so a
change to the renderer never serves a stale take. Set VHCAP_TEST_CACHE to put the cache elsewhere.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

# One BLAS thread, here and in the servers and clients the tests start (they inherit the environment): the tests'
# numpy work is small matrix-vector products (the true occupancy of a grid, projections), for which OpenBLAS's second
# thread doubled the CPU time (8 frames of a true occupancy at 64^3: 5.3 s CPU with two threads, 2.6 s with one) and
# spun against the tests' own processes on the 2 cores. Set before numpy is imported; an explicit setting wins.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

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


def registered_server(ctx, name: str, *, triangulate=None, **settings):
    """A real CaptureServer on 127.0.0.1 (the studio rig at 160x120, an 8^3 grid) and a DEALER registered with it as
    client ``name`` for cam_0 and cam_1: hello, welcome, ready. Returns (server, dealer); close them both."""
    import time

    import zmq

    from vhcap.formats import wire
    from vhcap.formats.grid import VoxelGrid
    from vhcap.server.server import CaptureServer, ServerSettings
    from vhcap.synth.studio import studio_rig

    grid = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=(8, 8, 8))
    server = CaptureServer(studio_rig((160, 120)), grid,
                           ServerSettings(bind="tcp://127.0.0.1:*", clients=1, **settings),
                           triangulate=triangulate, context=ctx)
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.IDENTITY, name.encode())
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(server.endpoint)
    dealer.send_multipart(wire.pack("hello", {"client": name, "views": ["cam_0", "cam_1"],
                                              "sizes": [[160, 120], [160, 120]]}))
    deadline = time.monotonic() + 10
    while name not in server.clients and time.monotonic() < deadline:
        got = server._receive(100)
        if got and got[1] is not None:
            server._handshake(*got)
    assert wire.unpack(dealer.recv_multipart()).kind == "welcome"
    dealer.send_multipart(wire.pack("ready", {"client": name}))
    server.wait_for_clients()
    return server, dealer


def compile_live_kernels(take_root: Path, grid_size: int, *, track: bool = False, fit: bool = False) -> None:
    """Run here, once, what the warm-ups of a live capture of the take run (``ClientPipeline.warm_up`` for each
    default client, ``CaptureServer.warm_up``: merge, triangulation and prediction, ``LiveFit.warm_up`` with ``fit``),
    so that numba compiles those kernels in this process and writes them to its cache (NUMBA_CACHE_DIR, which the
    server and clients inherit). With a cold cache the server and two clients started at once each compiled them,
    the two clients the very same ones, on the same two cores; now they load them. This process would compile them
    anyway, for the stages' own tests."""
    import numpy as np

    from vhcap import CAMERA_FPS
    from vhcap.clients.pipeline import ClientPipeline
    from vhcap.clients.tracking import tracker_factory
    from vhcap.formats.grid import VoxelGrid, floor_box
    from vhcap.formats.take import Take
    from vhcap.server.livefit import LiveFit
    from vhcap.server.merge import (
        default_client_views,
        live_parts,
        merge_frame,
        warm_up_parts,
    )
    from vhcap.stages.background import background_from_video

    take = Take(take_root)
    rig = take.rig
    lower, upper = floor_box(rig)
    grid = VoxelGrid(lower=np.array(lower), upper=np.array(upper), shape=grid_size)
    for views in default_client_views(rig):
        backgrounds = [background_from_video(take.background_path(v), camera=v) for v in views]
        ClientPipeline([rig[v] for v in views], backgrounds, grid,
                       tracker_factory=tracker_factory() if track else None).warm_up()
    parts = live_parts(rig.cameras, fps=CAMERA_FPS)
    for _ in range(3):
        record = merge_frame(rig, grid, -1, 0.0, warm_up_parts(rig, grid), {}, triangulate=parts)
        parts.predicted()
        parts.corrections_for(range(len(rig.names)))
    if fit:
        LiveFit(grid).warm_up(record)


def wait_for(predicate, timeout: float, what: str) -> None:
    """Poll ``predicate`` every 50 ms until it holds; fail the test naming ``what`` after ``timeout`` seconds."""
    import time

    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)
