"""The client's 2D tracking of head, hands and feet (METHOD.md step 4), for its pipeline
(:class:`vhcap.clients.pipeline.ClientPipeline`): :class:`ClientFeatureTracker`, made by :func:`tracker_factory`.

It drives the stage's pieces (:mod:`vhcap.stages.gvd`, :mod:`vhcap.stages.skin`, :mod:`vhcap.stages.track`, and
:func:`vhcap.stages.features.view_from_projections` for views started from the server's 3D prediction) in the views
of one capture PC; the offline :class:`vhcap.stages.features.FeatureTracker` sees every view at once.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES
from vhcap.calib import Camera
from vhcap.stages.features import (
    FeatureError,
    FeatureParams,
    left_is_image_right,
    view_from_projections,
)
from vhcap.stages.gvd import LABEL_BODY, GvdError, decompose
from vhcap.stages.parts3d import apply_corrections, guidance_uv, wire_arrays
from vhcap.stages.skin import SkinError, fit_skin_model
from vhcap.stages.track import ViewTracker

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class TrackedViews:
    """What a client's tracker measured in its views for one frame, in the wire format of
    :class:`vhcap.formats.messages.ClientFrame` (:func:`vhcap.stages.parts3d.wire_arrays` per view)."""

    features2d: npt.NDArray[np.float32]  # (V, 5, 2) pixels (u, v), NaN where lost
    confidence2d: npt.NDArray[np.float32]  # (V, 5) 1 tracked, 0.7 re-acquired, 0 lost or not tracked
    axes2d: npt.NDArray[np.float32]  # (V, 5, 2) the blobs' major axes
    elongation2d: npt.NDArray[np.float32]  # (V, 5), 0 in a view that is not tracked


class ClientFeatureTracker:
    """2D tracking in one capture client's views (METHOD.md step 4), for :class:`vhcap.clients.pipeline.ClientPipeline`:
    the 2D half of :class:`vhcap.stages.features.FeatureTracker`, whose 3D half
    (:class:`vhcap.stages.parts3d.PartSolver`) runs on the server (:class:`vhcap.server.merge.LiveParts`).

    A view that decomposes into the five parts on one of the first ``init_attempts`` frames (the init pose; the front
    views) gets its skin model and trackers from the decomposition. The server sends with each trigger its 3D
    prediction of the parts for that frame (``predicted_in_world``) and what the views' trackers must correct after the
    frame before (``corrections``: swapped labels, a part re-seated at the point the other views agreed on, a
    duplicate's or a hidden part's restart), exactly as the offline tracker corrects its views between two frames. A
    view the decomposition cannot label (the side views) starts from the projections of the prediction once it holds
    all five parts (:func:`view_from_projections`, as :class:`FeatureTracker` starts its other views); every view is
    handed the projections as the parts' identities and, where its own trackers hold nothing (the views started from
    3D: always), as where to search -- as in :meth:`FeatureTracker.update`, with the prediction alone for guide (this
    client does not see the other client's views of the frame). Without a prediction (an older server, or none yet)
    the views track as before and the side views report nothing.
    """

    def __init__(self, cameras: Sequence[Camera], *, params: FeatureParams | None = None,
                 init_attempts: int = 5, start_retry_frames: int = 5) -> None:
        self.cameras = tuple(cameras)
        self.params = params if params is not None else FeatureParams()
        self.init_attempts = int(init_attempts)
        #: A view whose start from the 3D prediction failed (no skin colour found) tries again after this many frames,
        #: doubled at each failure up to ``max_retry_frames`` (clothes of the skin's colour do not change: each try
        #: costs 10-30 ms of the client's frame).
        self.start_retry_frames = int(start_retry_frames)
        self.max_retry_frames = 8 * max(self.start_retry_frames, 1)
        self._failed_starts = [0] * len(self.cameras)
        self.trackers: list[ViewTracker | None] = [None] * len(self.cameras)
        #: Per view: started from the 3D prediction (it follows the prediction) rather than from the decomposition.
        self.from_3d = [False] * len(self.cameras)
        self._tries = 0
        self._next_start = [0] * len(self.cameras)
        #: The frame these trackers last tracked (corrections are for that frame's state only).
        self.last_frame = -1

    def update(self, frame_index: int, frames: Sequence[npt.NDArray[np.uint8]], masks: Sequence[npt.NDArray], *,
               predicted_in_world: npt.ArrayLike | None = None, corrections: npt.ArrayLike | None = None,
               corrections_frame: int = -1) -> TrackedViews:
        """One frame of this client's views. ``predicted_in_world``: ndarray of shape (5, 3), the server's 3D
        prediction of the parts for this frame (world metres, PART_NAMES order), NaN where it has none;
        ``corrections``: (N, 6) rows of :data:`vhcap.stages.parts3d.CORRECTION_COLUMNS` (the view counted in this
        client's views), for the trackers' state after frame ``corrections_frame`` -- applied when that is the frame
        they last tracked, ignored otherwise (frames skipped in between: the state they correct is gone)."""
        p = self.params
        n_views, n_parts = len(self.cameras), len(PART_NAMES)
        if corrections is not None and corrections_frame == self.last_frame >= 0:
            apply_corrections(self.trackers, corrections)
        predicted = None
        if predicted_in_world is not None:
            predicted = np.array(predicted_in_world, np.float64).reshape(n_parts, 3)
            if not np.isfinite(predicted).any():
                predicted = None
        if self._tries < self.init_attempts:
            self._tries += 1
            for c, cam in enumerate(self.cameras):
                if self.trackers[c] is not None:
                    continue
                try:
                    dec = decompose(masks[c], camera=cam.name, params=p.gvd)
                    skin = fit_skin_model([frames[c]], [np.stack([dec.labels == k for k in range(n_parts)])],
                                          [dec.labels == LABEL_BODY], camera=cam.name, params=p.skin,
                                          silhouettes=[masks[c]])
                except (GvdError, SkinError) as exc:
                    log.info("frame %d: camera %r is not tracked yet: %s", frame_index, cam.name, exc)
                    continue
                self.trackers[c] = ViewTracker(cam.name, skin, dec.part_boxes, person_height_px=dec.height_px,
                                               image_size=cam.size, params=p.track)
        if predicted is not None and np.isfinite(predicted).all():
            for c in range(n_views):
                if self.trackers[c] is None and frame_index >= self._next_start[c]:
                    self._start_from_3d(c, frame_index, frames[c], masks[c], predicted)
        out = [wire_arrays(None) for _ in range(n_views)]
        for c, tracker in enumerate(self.trackers):
            if tracker is None:
                continue
            pred_uv = ident_uv = None
            if predicted is not None:
                # A view started from its own decomposition keeps its own 2D prediction while it holds a part.
                pred_uv, ident_uv = guidance_uv(self.cameras[c], tracker, predicted, own_prediction=not self.from_3d[c],
                                                identity_from_3d=p.identity_from_3d)
            ob = tracker.update(frames[c], np.asarray(masks[c]), predicted_uv=pred_uv, identity_uv=ident_uv)
            out[c] = wire_arrays(ob)
        self.last_frame = frame_index
        return TrackedViews(*(np.stack([o[i] for o in out]) for i in range(4)))

    def _start_from_3d(self, c: int, frame_index: int, frame: npt.NDArray[np.uint8], mask: npt.NDArray,
                       predicted: npt.NDArray[np.float64]) -> None:
        cam = self.cameras[c]
        try:
            _, tracker = view_from_projections(cam, predicted, [frame], [np.asarray(mask)], params=self.params,
                                               person_left_is_image_right=left_is_image_right(cam, predicted))
        except (SkinError, FeatureError) as exc:
            log.info("frame %d: camera %r does not start from the 3D prediction yet: %s", frame_index, cam.name, exc)
            wait = min(max(self.start_retry_frames, 1) << self._failed_starts[c], self.max_retry_frames)
            self._failed_starts[c] = min(self._failed_starts[c] + 1, 16)
            self._next_start[c] = frame_index + wait
            return
        log.info("frame %d: camera %r tracks from the 3D prediction", frame_index, cam.name)
        self.trackers[c], self.from_3d[c] = tracker, True


def tracker_factory(params: FeatureParams | None = None):
    """The ``tracker_factory`` of :class:`vhcap.clients.pipeline.ClientPipeline`: cameras -> :class:`ClientFeatureTracker`."""
    def make(cameras: Sequence[Camera]) -> ClientFeatureTracker:
        return ClientFeatureTracker(cameras, params=params)

    return make
