"""The server's per-frame work on what the clients sent: the AND of their partial hulls, and the 2D features of all
views into the parts in 3D (:func:`merge_frame`) by the feature pipeline's 3D half (:class:`LiveParts`), which also
gives the parts' prediction and the trackers' corrections sent with each trigger; plus a made-up frame to warm the
kernels up with (:func:`warm_up_parts`)."""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

from vhcap import CAMERA_FPS, PART_NAMES
from vhcap.calib import Camera, Rig
from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.messages import MAX_RANGE_M, ClientFrame
from vhcap.formats.recording import STATUS_COMPLETE, STATUS_INCOMPLETE, FrameRecord
from vhcap.stages.features import FeatureParams
from vhcap.stages.hull_parts import HullPartsError, parts_from_hull
from vhcap.stages.parts3d import (
    HullBody,
    PartSolver,
    no_corrections,
    observation_from_wire,
)

log = logging.getLogger(__name__)
N_PARTS = len(PART_NAMES)


class LiveParts:
    """The server's 3D half of the feature pipeline: :class:`vhcap.stages.parts3d.PartSolver`, the offline
    :class:`vhcap.stages.features.FeatureTracker`'s own, over the 2D observations the clients send.

    Each merged frame, :meth:`solve` turns every view's features (with their blob axes and elongations from a tracking
    client) into the parts' centres and confidences (what the recording holds, as ``vhcap process`` records them), and
    keeps the corrections the views' trackers must apply before their next frame; :meth:`predicted` is where the
    parts' visible skin will be in the next frame. The server sends both with the next trigger (per client,
    :meth:`corrections_for`), so that the clients' trackers are corrected between two frames exactly as the offline
    tracker corrects its views; only the front pair's guide for the other views within one frame
    (``FeatureParams.side_guide_from_front``) needs every view in one process.
    """

    #: Triangulated points further than this from the world origin (metres) are no measurements.
    MAX_RANGE_M = MAX_RANGE_M

    def __init__(self, cameras: Sequence[Camera], *, fps: float = CAMERA_FPS, params: FeatureParams | None = None,
                 front: tuple[int, int] = (0, 1)) -> None:
        self.cameras = tuple(cameras)
        self.params = params if params is not None else FeatureParams()
        self.front = front
        self.solver = PartSolver(self.cameras, fps=fps, params=self.params, front=front)
        self.corrections = no_corrections()
        #: The frame the corrections are for (-1: none yet).
        self.corrections_frame = -1
        #: What the last :meth:`solve` took, milliseconds (the server's "parts" stage).
        self.last_solve_ms = 0.0
        #: The init pose's parts found in the merged hull (:meth:`seed_from_hull`), the prediction while the solver
        #: has none of its own: the views of a rig none of whose views decomposes start from their projections.
        self.seed: npt.NDArray[np.float64] | None = None

    @property
    def fps(self) -> float:
        return self.solver.fps

    def afresh(self, fps: float | None = None) -> LiveParts:
        """A new 3D state with the same settings (``fps``: another camera rate)."""
        return LiveParts(self.cameras, fps=self.fps if fps is None else fps, params=self.params, front=self.front)

    def predicted(self) -> npt.NDArray[np.float64]:
        """ndarray of shape (5, 3): the parts' visible skin expected in the next frame, NaN where unknown (before the
        views track: the :attr:`seed`, where there is one)."""
        predicted = self.solver.predicted()
        if self.seed is not None and not np.isfinite(predicted).any():
            return self.seed.copy()
        return predicted

    def wants_seed(self, elongation2d: npt.NDArray) -> bool:
        """Whether the merged hull should be looked at for the init pose's parts: tracking clients sent the frame
        (their untracked views' elongations are rows of zeros, where a client that does not track sends NaN), none
        of their views tracks yet, and the solver predicts nothing."""
        with np.errstate(invalid="ignore"):
            waiting = (elongation2d == 0).all(axis=1)
            tracking = (elongation2d > 0).all(axis=1)
        return bool(waiting.any() and not tracking.any() and not np.isfinite(self.solver.predicted()).any())

    def seed_from_hull(self, occupancy: npt.NDArray[np.bool_], grid: VoxelGrid) -> bool:
        """Look for the init pose's parts in a merged hull (:func:`vhcap.stages.hull_parts.parts_from_hull`); the
        solver starts there and :meth:`predicted` sends them until the views' own measurements take over. Returns
        whether they were found (the log says why not)."""
        try:
            points = parts_from_hull(occupancy, grid, forward=self.solver.forward, params=self.params.hull_parts)
        except HullPartsError as exc:
            log.debug("no init pose in the hull yet: %s", exc)
            return False
        if self.seed is None:
            log.info("the init pose's parts found in the hull: the views start from their projections")
        self.seed = points
        self.solver.start(points)
        return True

    def solve(self, features2d: npt.ArrayLike, confidence2d: npt.ArrayLike, axes2d: npt.ArrayLike | None = None,
              elongation2d: npt.ArrayLike | None = None, *, frame: int = -1,
              occupancy: npt.NDArray[np.bool_] | None = None, grid: VoxelGrid | None = None
              ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
        """features2d (V, 5, 2) and confidence2d (V, 5) of the rig's views, and where a tracking client sent them
        axes2d (V, 5, 2) and elongation2d (V, 5) (a row of zeros: the view is not tracked; NaN: not sent) ->
        features3d (5, 3) part centres (NaN where lost) and confidence3d (5,) 0..1. The corrections it finds are
        kept for ``frame``'s trigger-after. ``occupancy`` (the frame's merged hull on ``grid``): the body the
        measured points must lie on (``FeatureParams.body_tolerance_m``; the offline tracker tests the
        silhouettes)."""
        t0 = time.perf_counter()
        n_views = len(self.cameras)
        features = np.asarray(features2d, np.float64).reshape(n_views, N_PARTS, 2)
        conf = np.asarray(confidence2d, np.float64).reshape(n_views, N_PARTS)
        axes = None if axes2d is None else np.asarray(axes2d, np.float64).reshape(n_views, N_PARTS, 2)
        elong = None if elongation2d is None else np.asarray(elongation2d, np.float64).reshape(n_views, N_PARTS)
        observations = []
        for c, cam in enumerate(self.cameras):
            sent_shape = elong is not None and np.isfinite(elong[c]).all()
            with np.errstate(invalid="ignore"):
                tracked = (elong[c] > 0).all() if sent_shape else bool((np.nan_to_num(conf[c]) > 0).any())
            if not tracked:
                observations.append(None)
                continue
            observations.append(observation_from_wire(cam.name, features[c], conf[c],
                                                      axes[c] if sent_shape else None,
                                                      elong[c] if sent_shape else None))
        body = HullBody(occupancy, grid) if occupancy is not None and grid is not None else None
        solved = self.solver.solve(observations, body=body)
        if self.seed is not None and np.isfinite(self.solver.predicted()).any():
            self.seed = None  # the views' measurements have taken over: a stale init pose is no prediction
        self.corrections, self.corrections_frame = solved.corrections, frame
        self.last_solve_ms = (time.perf_counter() - t0) * 1e3
        points = solved.points.copy()
        with np.errstate(invalid="ignore"):
            points[~(np.abs(points) <= self.MAX_RANGE_M).all(axis=1)] = np.nan
        return points, np.where(np.isfinite(points).all(axis=1), solved.confidence, 0.0)

    def corrections_for(self, view_indices: Sequence[int]) -> npt.NDArray[np.float64]:
        """The corrections for one client, whose views are the rig's ``view_indices``, with each row's view counted in
        that client's views (:attr:`vhcap.formats.messages.Trigger.corrections`)."""
        rows = self.corrections
        out = []
        for local, view in enumerate(view_indices):
            mine = rows[rows[:, 0] == view].copy()
            mine[:, 0] = local
            out.append(mine)
        return np.concatenate(out) if out else no_corrections()


def merge_frame(rig: Rig, grid: VoxelGrid, frame: int, trigger_time: float, parts: Sequence[ClientFrame],
                capture_times: dict[str, float], *, triangulate: LiveParts | None = None) -> FrameRecord:
    """The server's frame from what the clients sent: AND of the partial hulls, features of all views, 3D features
    (the parts, by ``triangulate``, whose state it advances).

    The frame is complete when every camera of the rig is present; otherwise its hull is the AND of the views that
    are (a looser hull, since fewer views carve), and it is marked incomplete.
    """
    names = rig.names
    features2d = np.full((len(names), N_PARTS, 2), np.nan, np.float32)
    confidence2d = np.zeros((len(names), N_PARTS), np.float32)
    times = np.full(len(names), np.nan)
    # The blobs' shapes, from tracking clients; NaN for views whose client sent none (it counts as tracked where it
    # sent a feature).
    axes2d = np.full((len(names), N_PARTS, 2), np.nan, np.float32)
    elongation2d = np.full((len(names), N_PARTS), np.nan, np.float32)
    present: set[str] = set()
    for part in parts:
        for k, view in enumerate(part.views):
            i = names.index(view)
            features2d[i], confidence2d[i] = part.features2d[k], part.confidence2d[k]
            if part.axes2d is not None and part.elongation2d is not None:
                axes2d[i], elongation2d[i] = part.axes2d[k], part.elongation2d[k]
            times[i] = capture_times.get(view, np.nan)
            present.add(view)
    hull_rle = rle.merge_encoded([p.hull_rle for p in parts], grid) if parts else b""
    if triangulate is not None and parts:
        # The hull decoded once, for the init pose's parts and for the solver's body tests (on the body, the head's
        # support), where any of them wants it.
        seed = triangulate.wants_seed(elongation2d)
        tests = triangulate.params.tests_the_body
        occupancy = rle.decode(hull_rle, grid) if seed or tests else None
        if seed:
            triangulate.seed_from_hull(occupancy, grid)
        features3d, confidence3d = triangulate.solve(features2d, confidence2d, axes2d, elongation2d, frame=frame,
                                                     occupancy=occupancy if tests else None, grid=grid)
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


def live_parts(cameras: Sequence[Camera], *, fps: float = CAMERA_FPS) -> LiveParts:
    """The server's default 3D half (``CaptureServer(triangulate=live_parts)``): :class:`LiveParts` with the feature
    pipeline's defaults."""
    return LiveParts(cameras, fps=fps)
