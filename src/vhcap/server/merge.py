"""The server's per-frame work on what the clients sent: the AND of their partial hulls, the 2D features of all views
and their triangulation into 3D (:func:`merge_frame`, :func:`triangulate_features`), and the parts' 3D prediction
sent with each trigger (:class:`FeaturePredictor`); plus a made-up frame to warm the kernels up with
(:func:`warm_up_parts`)."""

from __future__ import annotations

import logging
from typing import Callable, Sequence

import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES
from vhcap.calib import Camera, Rig
from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.messages import MAX_RANGE_M, ClientFrame
from vhcap.formats.recording import STATUS_COMPLETE, STATUS_INCOMPLETE, FrameRecord
from vhcap.stages.motion_filter import FilterParams, TrackFilters
from vhcap.stages.triangulate import triangulate_consistent

log = logging.getLogger(__name__)
N_PARTS = len(PART_NAMES)


#: Combines 2D features of all views into 3D: ``f(rig_cameras, features2d (V,5,2), confidence2d (V,5)) ->
#: (features3d (5, 3), confidence3d (5,))``.
Triangulator = Callable[[Sequence[Camera], np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


class FeaturePredictor:
    """The server's 3D state for the clients' trackers: a constant-velocity filter per part
    (:class:`vhcap.stages.motion_filter.TrackFilters`) over the triangulated features of the frames merged so far.

    :meth:`predicted` is where the parts will be in the next frame; the server sends it with that frame's trigger, so
    that a client's views the GVD decomposition does not label (the side views) can start and follow the parts from
    their projections, as the offline :class:`vhcap.stages.features.FeatureTracker` does with its own filter.
    """

    #: Triangulated points further than this from the world origin (metres) are no measurements.
    MAX_RANGE_M = MAX_RANGE_M

    def __init__(self, *, fps: float = 30.0, params: FilterParams | None = None) -> None:
        self.filters = TrackFilters(N_PARTS, fps, params)

    def predicted(self) -> npt.NDArray[np.float64]:
        """ndarray of shape (5, 3): the parts' positions expected in the next frame, NaN where a part is lost."""
        return self.filters.predicted()

    def update(self, features3d: npt.ArrayLike, confidence3d: npt.ArrayLike) -> None:
        """Advance by one merged frame: features3d (5, 3) world metres, confidence3d (5,); a part with no finite
        point, confidence 0 or a point beyond ``MAX_RANGE_M`` is not measured in this frame."""
        points = np.array(features3d, np.float64).reshape(N_PARTS, 3)
        conf = np.array(confidence3d, np.float64).reshape(N_PARTS)
        with np.errstate(invalid="ignore"):
            bad = ~(np.isfinite(points).all(axis=1) & (conf > 0)
                    & (np.abs(points) <= self.MAX_RANGE_M).all(axis=1))
        points[bad] = np.nan
        self.filters.step(points)


def merge_frame(rig: Rig, grid: VoxelGrid, frame: int, trigger_time: float, parts: Sequence[ClientFrame],
                capture_times: dict[str, float], *, triangulate: Triangulator | None = None) -> FrameRecord:
    """The server's frame from what the clients sent: AND of the partial hulls, features of all views, 3D features.

    The frame is complete when every camera of the rig is present; otherwise its hull is the AND of the views that
    are (a looser hull, since fewer views carve), and it is marked incomplete.
    """
    names = rig.names
    features2d = np.full((len(names), N_PARTS, 2), np.nan, np.float32)
    confidence2d = np.zeros((len(names), N_PARTS), np.float32)
    times = np.full(len(names), np.nan)
    present: set[str] = set()
    for part in parts:
        for k, view in enumerate(part.views):
            i = names.index(view)
            features2d[i], confidence2d[i] = part.features2d[k], part.confidence2d[k]
            times[i] = capture_times.get(view, np.nan)
            present.add(view)
    hull_rle = rle.merge_encoded([p.hull_rle for p in parts], grid) if parts else b""
    if triangulate is not None and parts:
        features3d, confidence3d = triangulate(rig.cameras, features2d, confidence2d)
    else:
        features3d, confidence3d = np.full((N_PARTS, 3), np.nan), np.zeros(N_PARTS)
    status = STATUS_COMPLETE if present == set(names) else STATUS_INCOMPLETE
    return FrameRecord(frame=frame, status=status, trigger_time=trigger_time, hull_rle=hull_rle,
                       features3d=np.asarray(features3d, np.float64), confidence3d=np.asarray(confidence3d, np.float64),
                       features2d=features2d, confidence2d=confidence2d, capture_times=times)


def warm_up_scene(grid: VoxelGrid) -> tuple[npt.NDArray[np.bool_], npt.NDArray[np.float64]]:
    """A person in the init pose standing at the middle of ``grid``'s floor, made of boxes: (occupancy, bool of
    ``grid.shape``; features3d, ndarray of shape (5, 3), world metres). Only for running every kernel once before a
    capture starts (numba compiles on first use), so that the first real frames are not late: it is plausible enough
    for every code path, and no measurement."""
    middle = 0.5 * (grid.lower + grid.upper)
    floor = grid.lower[2]
    # Head, hands at shoulder height with the arms spread along x (the person's left is +x), feet together.
    features3d = np.array([[0.0, 0.0, 1.60], [0.80, 0.0, 1.42], [-0.80, 0.0, 1.42], [0.10, 0.03, 0.06],
                           [-0.10, 0.03, 0.06]]) + np.array([middle[0], middle[1], floor])
    boxes = [((-0.17, -0.11, 0.85), (0.17, 0.11, 1.50)),  # torso
             ((-0.10, -0.10, 1.50), (0.10, 0.10, 1.72)),  # head
             ((-0.90, -0.05, 1.37), (0.90, 0.05, 1.47)),  # arms
             ((-0.16, -0.07, 0.0), (0.16, 0.07, 0.85)),  # legs
             ((-0.16, -0.05, 0.0), (0.16, 0.16, 0.08))]  # feet
    x, y, z = (grid.axis_centres(a) for a in range(3))
    occupancy = np.zeros(grid.shape, np.bool_)
    for lo, hi in boxes:
        lo = np.array(lo) + (middle[0], middle[1], floor)
        hi = np.array(hi) + (middle[0], middle[1], floor)
        occupancy |= (((x >= lo[0]) & (x <= hi[0]))[:, None, None] & ((y >= lo[1]) & (y <= hi[1]))[None, :, None]
                      & ((z >= lo[2]) & (z <= hi[2]))[None, None, :])
    return occupancy, features3d


def warm_up_parts(rig: Rig, grid: VoxelGrid, client_views: Sequence[Sequence[str]] | None = None
                  ) -> list[ClientFrame]:
    """What the clients would send for :func:`warm_up_scene`: each client's hull (the scene itself) and the parts
    projected into each of its views (confidence 1 where in front of the camera and inside its image)."""
    occupancy, features3d = warm_up_scene(grid)
    hull_rle = rle.encode(occupancy, grid)
    parts = []
    for views in client_views or default_client_views(rig):
        features2d = np.full((len(views), N_PARTS, 2), np.nan, np.float32)
        confidence2d = np.zeros((len(views), N_PARTS), np.float32)
        for k, view in enumerate(views):
            cam = rig[view]
            uv = cam.project(features3d)
            w, h = cam.size
            seen = (cam.depth(features3d) > 0) & np.isfinite(uv).all(axis=1) & (uv[:, 0] >= 0) & (uv[:, 0] < w) \
                & (uv[:, 1] >= 0) & (uv[:, 1] < h)
            features2d[k][seen] = uv[seen]
            confidence2d[k][seen] = 1.0
        parts.append(ClientFrame(tuple(views), hull_rle, features2d, confidence2d))
    return parts


def default_client_views(rig: Rig) -> list[list[str]]:
    """Two cameras per client, in rig order, as in the paper's two PCs (the front pair on the first)."""
    names = list(rig.names)
    return [names[i: i + 2] for i in range(0, len(names), 2)]


#: Pixel coordinates beyond this (either axis) are no observation for :func:`triangulate_features`.
MAX_PIXEL = 1e5


def triangulate_features(cameras: Sequence[Camera], features2d: npt.ArrayLike, confidence2d: npt.ArrayLike, *,
                         gate_px: float = 3.0, anchors: Sequence[int] = (0, 1)
                         ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """The server's ``Triangulator`` (:data:`vhcap.server.merge.Triangulator`): features2d (V, 5, 2) and confidence2d
    (V, 5) of the rig's views -> features3d (5, 3) (NaN where fewer than two agreeing views, one of them an anchor
    view) and confidence3d (5,) 0..1."""
    pixels = np.array(features2d, np.float64)
    conf = np.clip(np.nan_to_num(np.asarray(confidence2d, np.float64), nan=0.0, posinf=1.0, neginf=0.0), 0.0, 1.0)
    # The clients' pixels come from the network: a point far off every image is no observation (and huge finite
    # values would break the SVD of the triangulation).
    with np.errstate(invalid="ignore"):
        off = ~(np.abs(pixels) <= MAX_PIXEL).all(axis=-1)
    pixels[(conf <= 0) | off] = np.nan
    tri = triangulate_consistent(pixels, list(cameras), gate_px=gate_px,
                                 anchors=[a for a in anchors if a < len(cameras)])
    used_conf = np.where(tri.used, conf, 0.0).sum(axis=0) / max(len(cameras), 1)
    err = np.nan_to_num(tri.reprojection_px, nan=np.inf)
    confidence = np.clip(used_conf * np.exp(-(err / gate_px) ** 2), 0.0, 1.0)
    return tri.points_in_world, confidence
