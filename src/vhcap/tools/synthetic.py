"""A ``recording.npz`` made from a synthetic take's truth, for developing and scoring the fitter.

Hulls are carved (:mod:`vhcap.stages.carve`) from the take's *true* silhouettes with its own cameras, on the grid the server
would use (:func:`vhcap.server.cli.floor_box`, 64^3 by default). Features stand for what tracking reports: the head
centre (``truth.joints[:, 0]``) and the centroids of the hands' and feet's skin (``truth['part_centres']``), which are
not the wrists and ankles; optionally with Gaussian noise and simulated losses (bursts of frames where a part is
NaN with confidence 0). Or pass ``features``/``confidence`` from the real feature pipeline instead::

    from vhcap.stages.features import track_take
    tf = track_take(take, masks)                     # masks: (frame, (C, H, W)) from vhcap.stages.segment or the truth
    recording_from_take(take, path, features=tf.points, confidence=tf.confidence)

``masks`` (per frame, (C, H, W) in rig order, e.g. from :func:`vhcap.stages.segment.segment_take`) carve the hulls from
those silhouettes instead of the true ones.

The recording's ``settings`` say where it came from and hold ``init_frames`` and ``fps``, which the fitter reads.
"""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES, console
from vhcap.calib import dumps_rig
from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid, floor_box
from vhcap.formats.recording import (
    STATUS_COMPLETE,
    FrameRecord,
    RecordingWriter,
    journal_dir,
)
from vhcap.formats.take import Take
from vhcap.stages.carve import Carver, build_projection_tables
from vhcap.synth.body import dress, inside_body

log = logging.getLogger(__name__)


def take_grid(take, resolution: int = 64) -> VoxelGrid:
    """The grid the capture server uses for this take's rig: the floor box every camera sees, 2.2 m high."""
    lo, hi = floor_box(take.rig)
    return VoxelGrid(lower=np.array(lo), upper=np.array(hi), shape=resolution)


def body_frames(poses: npt.NDArray[np.float64], shape, grid: VoxelGrid
                ) -> tuple[list[npt.NDArray[np.bool_]], npt.NDArray[np.float64]]:
    """The exact occupancy of ``grid`` by the synthetic body (:class:`vhcap.synth.body.BodyShape` ``shape``) in each
    of ``poses`` (F, J, 3), and its features as tracking reports them: the head joint, then the hands' and feet's
    part centres; returns (F occupancies of ``grid.shape``, features (F, 5, 3))."""
    centres = grid.centres()
    occupancies, features = [], []
    for pose in poses:
        prims = dress(pose, shape)
        occupancies.append(inside_body(prims.capsules, prims.ellipsoids, centres).reshape(grid.shape))
        f = prims.part_centres.copy()
        f[0] = pose[0]
        features.append(f)
    return occupancies, np.array(features)


def truth_features(take, *, noise_m: float = 0.0, loss_rate: float = 0.0, seed: int = 0
                   ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """features3d (F, 5, 3) and confidence3d (F, 5) from the truth: head centre, hand and foot skin centroids, with
    isotropic Gaussian noise of ``noise_m`` per axis and, after the init pose, losses: each part is lost in about
    ``loss_rate`` of the frames, in bursts of 2 to 12 frames."""
    truth = take.truth
    feats = np.array(truth["part_centres"], np.float64)
    feats[:, 0] = truth.joints[:, 0]
    rng = np.random.default_rng(seed)
    if noise_m > 0:
        feats = feats + rng.normal(0.0, noise_m, feats.shape)
    conf = np.ones(feats.shape[:2])
    if loss_rate > 0:
        n = len(feats)
        for k in range(len(PART_NAMES)):
            f = truth.init_frames
            while f < n:
                burst = int(rng.integers(2, 13))
                if rng.uniform() < loss_rate / 7.0:  # 7 = the mean burst length
                    feats[f: f + burst, k] = np.nan
                    conf[f: f + burst, k] = 0.0
                    f += burst
                else:
                    f += 1
    return feats, conf


def recording_from_take(take, path: str | Path, *, grid: VoxelGrid | None = None,
                        features: npt.ArrayLike | None = None, confidence: npt.ArrayLike | None = None,
                        noise_m: float = 0.0, loss_rate: float = 0.0, seed: int = 0, n_frames: int | None = None,
                        masks: Sequence[npt.ArrayLike] | None = None,
                        progress: Callable[[int, int], None] | None = None) -> Path:
    """Write ``path`` (recording.npz) for ``take`` (a :class:`vhcap.formats.take.Take` with truth); see the module docstring.

    ``features`` (F, 5, 3) and ``confidence`` (F, 5) replace the truth's features (then ``noise_m``/``loss_rate``
    are not used). ``masks[f]`` (C, H, W), for every frame written, replace the true silhouettes."""
    truth = take.truth
    rig = take.rig
    grid = grid or take_grid(take)
    if tuple(truth.camera_names) != tuple(rig.names):
        raise ValueError(f"{take.root}: truth cameras {truth.camera_names} differ from the rig's {rig.names}")
    if features is None:
        feats, conf = truth_features(take, noise_m=noise_m, loss_rate=loss_rate, seed=seed)
        source = {"features": "truth", "feature_noise_m": noise_m, "loss_rate": loss_rate, "seed": seed}
    else:
        feats = np.asarray(features, np.float64)
        conf = np.ones(feats.shape[:2]) if confidence is None else np.asarray(confidence, np.float64)
        source = {"features": "given"}
        if feats.shape != (truth.n_frames, len(PART_NAMES), 3) or conf.shape != feats.shape[:2]:
            raise ValueError(f"features must have shape ({truth.n_frames}, 5, 3) and confidence "
                             f"({truth.n_frames}, 5), got {feats.shape} and {conf.shape}")
    count = truth.n_frames if n_frames is None else min(n_frames, truth.n_frames)
    if masks is not None:
        if len(masks) < count:
            raise ValueError(f"masks: {len(masks)} frames for the {count} frames of {take.root}")
        source["silhouettes"] = "given"
    path = Path(path)
    if journal_dir(path).exists():
        import shutil

        shutil.rmtree(journal_dir(path))
    meta = {"rig_toml": dumps_rig(rig), "grid_lo": grid.lower.tolist(), "grid_hi": grid.upper.tolist(),
            "grid_shape": list(grid.shape), "views": list(rig.names),
            "settings": {"source": "vhcap.tools.synthetic (" + ("given" if masks is not None else "true")
                         + " silhouettes)", "take": str(take.root),
                         "fps": truth.fps, "camera_fps": truth.fps, "camera_fps_source": "the take's truth",
                         "init_frames": truth.init_frames, **source}}
    carver = Carver(build_projection_tables(rig.cameras, grid))
    hull = np.empty(grid.shape, bool)
    n_views = len(rig.names)
    writer = RecordingWriter(path, meta)
    try:
        for f in range(count):
            carver(truth.silhouettes(f) if masks is None else masks[f], out=hull)
            t = f / truth.fps
            writer.append(FrameRecord(
                frame=f, status=STATUS_COMPLETE, trigger_time=t, hull_rle=rle.encode(hull, grid),
                features3d=feats[f], confidence3d=conf[f],
                features2d=np.full((n_views, len(PART_NAMES), 2), np.nan, np.float32),
                confidence2d=np.zeros((n_views, len(PART_NAMES)), np.float32), capture_times=np.full(n_views, t)))
            if progress is not None:
                progress(f + 1, count)
    finally:
        writer.close()
    log.info("wrote %s: %d frames of %s, hulls carved from the %s silhouettes", path, count, take.root,
             "given" if masks is not None else "true")
    return path


def main(argv: list[str] | None = None) -> int:
    """``python -m vhcap.tools.synthetic TAKE OUT.npz [--noise M]``: the recording of a synthetic take made from its
    truth (what ``vhcap-fit --from-take`` runs, so that the fitter does not import the tools)."""
    p = argparse.ArgumentParser(prog="python -m vhcap.tools.synthetic", description=main.__doc__)
    p.add_argument("take", type=Path, help="a synthetic take folder (with truth.npz)")
    p.add_argument("out", type=Path, help="recording.npz to write")
    p.add_argument("--noise", type=float, default=0.0, help="feature noise, metres per axis")
    args = p.parse_args(argv)
    console.setup_logging()
    try:
        recording_from_take(Take(args.take), args.out, noise_m=args.noise, progress=console.Progress("carving hulls"))
    except ValueError as exc:
        return console.fail(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
