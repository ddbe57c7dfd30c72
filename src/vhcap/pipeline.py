"""The online pipeline's per-frame work, in one place for the live processes and for the single-process run.

A client owns some views: :class:`ClientPipeline` segments each view's frame, carves the client's partial hull,
run-length encodes it and (optionally) tracks head, hands and feet in 2D. The server combines what the clients sent
with :func:`merge_frame`. :func:`process_take` runs the same code for all clients in one process, frame by frame: the
live recording of a take must equal it.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable, Iterator, Sequence

import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES, rle
from vhcap.background import BackgroundModel
from vhcap.calib import Camera, Rig
from vhcap.carve import Carver, build_projection_tables
from vhcap.grid import VoxelGrid
from vhcap.motion_filter import FilterParams, TrackFilters
from vhcap.recording import STATUS_COMPLETE, STATUS_INCOMPLETE, FrameRecord
from vhcap.segment import SegmentParams, Segmenter

log = logging.getLogger(__name__)
N_PARTS = len(PART_NAMES)

#: Makes a 2D feature tracker for some cameras: ``factory(cameras) -> tracker`` with
#: ``tracker.update(frame_index, frames, masks) -> (features2d (V, 5, 2) float32, confidence2d (V, 5) float32)``;
#: when the server sends a 3D prediction with the trigger, it is passed on as the keyword ``predicted_in_world``
#: (ndarray of shape (5, 3), world metres, NaN where unknown).
TrackerFactory = Callable[[Sequence[Camera]], object]


@dataclass
class ClientFrame:
    """What one client sends for one frame."""

    views: tuple[str, ...]
    hull_rle: bytes
    features2d: npt.NDArray[np.float32]  # (V, 5, 2) pixels (u, v), NaN where not tracked
    confidence2d: npt.NDArray[np.float32]  # (V, 5)
    timings_ms: dict[str, float] = field(default_factory=dict)


class ClientPipeline:
    """Segment, carve, encode (and track) one client's views, frame after frame, reusing its buffers."""

    def __init__(self, cameras: Sequence[Camera], backgrounds: Sequence[BackgroundModel], grid: VoxelGrid, *,
                 params: SegmentParams | None = None, tracker_factory: TrackerFactory | None = None,
                 carve_method: str = "auto") -> None:
        if len(cameras) != len(backgrounds):
            raise ValueError(f"{len(cameras)} cameras but {len(backgrounds)} background models")
        for cam, bg in zip(cameras, backgrounds):
            if tuple(bg.size) != tuple(cam.size):
                raise ValueError(f"camera {cam.name!r}: background is {bg.size[0]}x{bg.size[1]}, the rig says "
                                 f"{cam.size[0]}x{cam.size[1]}")
        self.cameras = tuple(cameras)
        self.views = tuple(c.name for c in cameras)
        self.grid = grid
        self.segmenters = [Segmenter(bg, params) for bg in backgrounds]
        self.carver = Carver(build_projection_tables(self.cameras, grid), method=carve_method)
        w, h = cameras[0].size
        self.masks = np.empty((len(cameras), h, w), np.uint8)
        self.hull = np.empty(grid.shape, np.bool_)
        self._tracker_factory = tracker_factory
        self.tracker = tracker_factory(self.cameras) if tracker_factory is not None else None

    def warm_up(self) -> float:
        """Run every kernel once on the background images (compiling what numba has not cached), without touching
        the background's drift or the trackers (a throwaway tracker runs the tracking's); returns the seconds it
        took. A client does this before it says it is ready, so that its first real frame is not late."""
        t0 = time.perf_counter()
        frames = []
        for c, seg in enumerate(self.segmenters):
            frame = np.clip(seg.mean, 0, 255).astype(np.uint8)
            h, w = frame.shape[:2]
            frame[h // 4: 3 * h // 4, w // 3: 2 * w // 3] = 255 - frame[h // 4: 3 * h // 4, w // 3: 2 * w // 3]
            seen = seg.frames_seen  # the drift schedule counts frames: the warm-up must not shift it
            seg.segment(frame, out=self.masks[c], update=False)  # a foreground blob runs the cleanup paths too
            seg.frames_seen = seen
            frames.append(frame)
        self.carver(self.masks, out=self.hull)
        rle.encode(self.hull, self.grid)
        if self._tracker_factory is not None:
            try:  # a box is no person: the decomposition refuses it, after its kernels have run
                self._tracker_factory(self.cameras).update(0, frames, self.masks)
            except Exception as exc:  # noqa: BLE001 - the warm-up's result is thrown away; the real frames count
                log.debug("tracker warm-up: %s", exc)
        return time.perf_counter() - t0

    def process(self, frame_index: int, frames: Sequence[np.ndarray], *,
                predicted_in_world: npt.NDArray[np.float64] | None = None) -> ClientFrame:
        """One frame of this client's views; ``predicted_in_world`` (5, 3) is the server's 3D prediction of the parts
        for this frame (:class:`FeaturePredictor`), None when the trigger brought none."""
        timings: dict[str, float] = {}
        t = time.perf_counter()
        for c, (seg, frame) in enumerate(zip(self.segmenters, frames)):
            seg.segment(frame, out=self.masks[c])
        t = _lap(timings, "segment", t)
        self.carver(self.masks, out=self.hull)
        t = _lap(timings, "carve", t)
        if self.tracker is not None:
            if predicted_in_world is None:  # as before: trackers that know no prediction keep working
                features2d, confidence2d = self.tracker.update(frame_index, frames, self.masks)
            else:
                features2d, confidence2d = self.tracker.update(frame_index, frames, self.masks,
                                                               predicted_in_world=predicted_in_world)
            t = _lap(timings, "track", t)
        else:
            features2d = np.full((len(frames), N_PARTS, 2), np.nan, np.float32)
            confidence2d = np.zeros((len(frames), N_PARTS), np.float32)
        hull_rle = rle.encode(self.hull, self.grid)
        _lap(timings, "encode", t)
        return ClientFrame(self.views, hull_rle, np.asarray(features2d, np.float32),
                           np.asarray(confidence2d, np.float32), timings)


def _lap(timings: dict[str, float], name: str, t0: float) -> float:
    t1 = time.perf_counter()
    timings[name] = timings.get(name, 0.0) + (t1 - t0) * 1e3
    return t1


#: Combines 2D features of all views into 3D: ``f(rig_cameras, features2d (V,5,2), confidence2d (V,5)) ->
#: (features3d (5, 3), confidence3d (5,))``.
Triangulator = Callable[[Sequence[Camera], np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]


class FeaturePredictor:
    """The server's 3D state for the clients' trackers: a constant-velocity filter per part
    (:class:`vhcap.motion_filter.TrackFilters`) over the triangulated features of the frames merged so far.

    :meth:`predicted` is where the parts will be in the next frame; the server sends it with that frame's trigger, so
    that a client's views the GVD decomposition does not label (the side views) can start and follow the parts from
    their projections, as the offline :class:`vhcap.features.FeatureTracker` does with its own filter.
    """

    #: Triangulated points further than this from the world origin (metres) are no measurements.
    MAX_RANGE_M = 100.0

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
    hull_rle = rle.encode(rle.merge([p.hull_rle for p in parts], grid), grid) if parts else b""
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


def process_take(take, grid: VoxelGrid, *, client_views: list[list[str]] | None = None,
                 params: SegmentParams | None = None, tracker_factory: TrackerFactory | None = None,
                 triangulate: Triangulator | None = None, n_frames: int | None = None,
                 predict: bool | None = None) -> Iterator[FrameRecord]:
    """The whole online pipeline on a take in one process: what a live capture of the take records.

    ``predict``: keep a :class:`FeaturePredictor` over the triangulated features and hand its prediction to the
    trackers, as the server does with its triggers (default: when there are both a tracker and a triangulator)."""
    from vhcap.background import background_from_video
    from vhcap.video import iter_frames

    rig = take.rig
    client_views = client_views or default_client_views(rig)
    pipelines = []
    for views in client_views:
        cams = [rig[v] for v in views]
        bgs = [background_from_video(take.background_path(v), camera=v) for v in views]
        pipelines.append(ClientPipeline(cams, bgs, grid, params=params, tracker_factory=tracker_factory))
    streams = {v: iter_frames(take.video_path(v)) for views in client_views for v in views}
    if predict is None:
        predict = tracker_factory is not None and triangulate is not None
    predictor = FeaturePredictor() if predict and triangulate is not None else None
    frame = 0
    try:
        while n_frames is None or frame < n_frames:
            frames = {v: next(s, None) for v, s in streams.items()}
            if any(f is None for f in frames.values()):
                return
            predicted = predictor.predicted() if predictor is not None else None
            parts = [p.process(frame, [frames[v] for v in p.views], predicted_in_world=predicted) for p in pipelines]
            record = merge_frame(rig, grid, frame, frame / 30.0, parts, {}, triangulate=triangulate)
            if predictor is not None:
                predictor.update(record.features3d, record.confidence3d)
            yield record
            frame += 1
    finally:
        for s in streams.values():
            s.close()
