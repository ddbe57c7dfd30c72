"""A capture client's per-frame work: segment each view, carve the client's partial hull, run-length encode it and
(optionally) track head, hands and feet in 2D (:class:`ClientPipeline`). The server combines what the clients send
(:func:`vhcap.server.merge.merge_frame`); :func:`vhcap.tools.single_process.process_take` runs both halves in one
process, which a live recording of a take must equal.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence

import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES
from vhcap.calib import Camera
from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.messages import ClientFrame
from vhcap.stages.background import BackgroundModel
from vhcap.stages.carve import Carver, build_projection_tables
from vhcap.stages.segment import Segmenter, SegmentParams, ViewsSegmenter
from vhcap.stages.shadow import FloorViews
from vhcap.stages.track import head_centre

log = logging.getLogger(__name__)
N_PARTS = len(PART_NAMES)

#: Makes a 2D feature tracker for some cameras: ``factory(cameras) -> tracker`` with
#: ``tracker.update(frame_index, frames, masks, *, predicted_in_world=None, corrections=None, corrections_frame=-1)
#: -> TrackedViews`` (:class:`vhcap.clients.tracking.TrackedViews`: features2d, confidence2d, axes2d, elongation2d);
#: the keywords are what the server's trigger brought (:class:`vhcap.formats.messages.Trigger`).
TrackerFactory = Callable[[Sequence[Camera]], object]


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
        # the views' shadow test uses the client's own cameras: a client sees the floor from its views only
        self.views_segmenter = None
        if self.segmenters[0].params.shadows == "views":
            self.views_segmenter = ViewsSegmenter(self.segmenters, FloorViews.of(self.cameras))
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
        for seg in self.segmenters:  # a foreground blob in each background runs the cleanup paths too
            frame = np.clip(seg.mean, 0, 255).astype(np.uint8)
            h, w = frame.shape[:2]
            frame[h // 4: 3 * h // 4, w // 3: 2 * w // 3] = 255 - frame[h // 4: 3 * h // 4, w // 3: 2 * w // 3]
            frames.append(frame)
        seen = [seg.frames_seen for seg in self.segmenters]  # the drift schedule counts frames: keep it
        self._segment(frames, update=False)
        for seg, n in zip(self.segmenters, seen):
            seg.frames_seen = n
        self.carver(self.masks, out=self.hull)
        rle.encode(self.hull, self.grid)
        if self._tracker_factory is not None:
            h, w = self.masks.shape[1:]
            head_centre(self.masks[0], (w / 2, h / 2), 5.0)  # the trackers' head kernel, which the box never reaches
            try:  # a box is no person: the decomposition refuses it, after its kernels have run
                self._tracker_factory(self.cameras).update(0, frames, self.masks)
            except Exception as exc:  # noqa: BLE001 - the warm-up's result is thrown away; the real frames count
                log.debug("tracker warm-up: %s", exc)
        return time.perf_counter() - t0

    def _segment(self, frames: Sequence[np.ndarray], *, update: bool = True) -> None:
        """This client's views' silhouettes into :attr:`masks`, with the views' shadow test if it is on."""
        if self.views_segmenter is not None:
            self.views_segmenter.segment(frames, out=self.masks, update=update)
            return
        for c, (seg, frame) in enumerate(zip(self.segmenters, frames)):
            seg.segment(frame, out=self.masks[c], update=update)

    def process(self, frame_index: int, frames: Sequence[np.ndarray], *,
                predicted_in_world: npt.NDArray[np.float64] | None = None,
                corrections: npt.NDArray[np.float64] | None = None, corrections_frame: int = -1) -> ClientFrame:
        """One frame of this client's views; ``predicted_in_world`` (5, 3) is the server's 3D prediction of the parts
        for this frame and ``corrections`` what the trackers must correct after frame ``corrections_frame``
        (:class:`vhcap.server.merge.LiveParts`), None when the trigger brought none."""
        timings: dict[str, float] = {}
        t = time.perf_counter()
        self._segment(frames)
        t = _lap(timings, "segment", t)
        self.carver(self.masks, out=self.hull)
        t = _lap(timings, "carve", t)
        axes2d = elongation2d = None
        if self.tracker is not None:
            got = self.tracker.update(frame_index, frames, self.masks, predicted_in_world=predicted_in_world,
                                      corrections=corrections, corrections_frame=corrections_frame)
            features2d, confidence2d = got.features2d, got.confidence2d
            axes2d, elongation2d = got.axes2d, got.elongation2d
            t = _lap(timings, "track", t)
        else:
            features2d = np.full((len(frames), N_PARTS, 2), np.nan, np.float32)
            confidence2d = np.zeros((len(frames), N_PARTS), np.float32)
        hull_rle = rle.encode(self.hull, self.grid)
        _lap(timings, "encode", t)
        return ClientFrame(self.views, hull_rle, np.asarray(features2d, np.float32),
                           np.asarray(confidence2d, np.float32), timings, axes2d, elongation2d)


def _lap(timings: dict[str, float], name: str, t0: float) -> float:
    t1 = time.perf_counter()
    timings[name] = timings.get(name, 0.0) + (t1 - t0) * 1e3
    return t1
