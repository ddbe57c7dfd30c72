"""The client's 2D tracking of head, hands and feet (METHOD.md step 4), for its pipeline
(:class:`vhcap.clients.pipeline.ClientPipeline`): :class:`ClientFeatureTracker`, made by :func:`tracker_factory`.

It drives the stage's pieces (:mod:`vhcap.stages.gvd`, :mod:`vhcap.stages.skin`, :mod:`vhcap.stages.track`, and
:func:`vhcap.stages.features.view_from_projections` for views started from the server's 3D prediction) in the views
of one capture PC; the offline :class:`vhcap.stages.features.FeatureTracker` sees every view at once.
"""

from __future__ import annotations

import logging
from typing import Sequence

import numpy as np
import numpy.typing as npt

from vhcap import LOST, PART_NAMES, REACQUIRED
from vhcap.calib import Camera
from vhcap.stages.features import (
    FeatureError,
    FeatureParams,
    left_is_image_right,
    projections,
    view_from_projections,
)
from vhcap.stages.gvd import LABEL_BODY, GvdError, decompose
from vhcap.stages.skin import SkinError, fit_skin_model
from vhcap.stages.track import ViewTracker

log = logging.getLogger(__name__)


class ClientFeatureTracker:
    """2D tracking in one capture client's views (METHOD.md step 4), for :class:`vhcap.clients.pipeline.ClientPipeline`.

    A view that decomposes into the five parts on one of the first ``init_attempts`` frames (the init pose; the front
    views) gets its skin model and trackers from the decomposition. The server sends with each trigger its 3D
    prediction of the parts for that frame (``predicted_in_world``, see :class:`vhcap.server.merge.FeaturePredictor`):
    a view the decomposition cannot label (the side views) starts from the projections of that prediction once it
    holds all five parts (:func:`view_from_projections`, as :class:`FeatureTracker` starts its other views), and
    every view is handed the projections as the parts' identities and, where its own trackers hold nothing (the
    views started from 3D: always), as where to search -- as in :meth:`FeatureTracker.update`, with the prediction
    alone for guide (this client does not see the other client's views of the frame). Without a prediction (an older
    server, or none yet) the views track as before and the side views report nothing.

    ``update`` returns ``features2d`` (V, 5, 2) float32 (u, v), NaN where lost, and ``confidence2d`` (V, 5): 1 tracked,
    0.7 re-acquired, 0 lost or not tracked.
    """

    def __init__(self, cameras: Sequence[Camera], *, params: FeatureParams | None = None,
                 init_attempts: int = 5, start_retry_frames: int = 5) -> None:
        self.cameras = tuple(cameras)
        self.params = params if params is not None else FeatureParams()
        self.init_attempts = int(init_attempts)
        #: A view whose start from the 3D prediction failed (no skin colour found) tries again after this many frames.
        self.start_retry_frames = int(start_retry_frames)
        self.trackers: list[ViewTracker | None] = [None] * len(self.cameras)
        #: Per view: started from the 3D prediction (it follows the prediction) rather than from the decomposition.
        self.from_3d = [False] * len(self.cameras)
        self._tries = 0
        self._next_start = [0] * len(self.cameras)

    def update(self, frame_index: int, frames: Sequence[npt.NDArray[np.uint8]], masks: Sequence[npt.NDArray], *,
               predicted_in_world: npt.ArrayLike | None = None
               ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """One frame of this client's views. ``predicted_in_world``: ndarray of shape (5, 3), the server's 3D
        prediction of the parts for this frame (world metres, PART_NAMES order), NaN where it has none."""
        p = self.params
        n_views, n_parts = len(self.cameras), len(PART_NAMES)
        features = np.full((n_views, n_parts, 2), np.nan, np.float32)
        confidence = np.zeros((n_views, n_parts), np.float32)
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
                                          [dec.labels == LABEL_BODY], camera=cam.name, params=p.skin)
                except (GvdError, SkinError) as exc:
                    log.info("frame %d: camera %r is not tracked yet: %s", frame_index, cam.name, exc)
                    continue
                self.trackers[c] = ViewTracker(cam.name, skin, dec.part_boxes, person_height_px=dec.height_px,
                                               image_size=cam.size, params=p.track)
        if predicted is not None and np.isfinite(predicted).all():
            for c in range(n_views):
                if self.trackers[c] is None and frame_index >= self._next_start[c]:
                    self._start_from_3d(c, frame_index, frames[c], masks[c], predicted)
        for c, tracker in enumerate(self.trackers):
            if tracker is None:
                continue
            pred_uv = ident_uv = None
            if predicted is not None:
                uv = projections(self.cameras[c], predicted)
                ident_uv = uv.copy() if p.identity_from_3d else None
                if not self.from_3d[c]:
                    # A view started from its own decomposition keeps its own 2D prediction while it holds a part.
                    uv[tracker.frames_since_seen == 0] = np.nan
                pred_uv = uv
            ob = tracker.update(frames[c], np.asarray(masks[c]), predicted_uv=pred_uv, identity_uv=ident_uv)
            features[c] = ob.centres_uv
            # A part found again by a search is less sure than one tracked on: it counts less in the 3D confidence.
            confidence[c] = np.where(ob.status == LOST, 0.0, np.where(ob.status == REACQUIRED, 0.7, 1.0))
        return features, confidence

    def _start_from_3d(self, c: int, frame_index: int, frame: npt.NDArray[np.uint8], mask: npt.NDArray,
                       predicted: npt.NDArray[np.float64]) -> None:
        cam = self.cameras[c]
        try:
            _, tracker = view_from_projections(cam, predicted, [frame], [np.asarray(mask)], params=self.params,
                                               person_left_is_image_right=left_is_image_right(cam, predicted))
        except (SkinError, FeatureError) as exc:
            log.info("frame %d: camera %r does not start from the 3D prediction yet: %s", frame_index, cam.name, exc)
            self._next_start[c] = frame_index + max(self.start_retry_frames, 1)
            return
        log.info("frame %d: camera %r tracks from the 3D prediction", frame_index, cam.name)
        self.trackers[c], self.from_3d[c] = tracker, True


def tracker_factory(params: FeatureParams | None = None):
    """The ``tracker_factory`` of :class:`vhcap.clients.pipeline.ClientPipeline`: cameras -> :class:`ClientFeatureTracker`."""
    def make(cameras: Sequence[Camera]) -> ClientFeatureTracker:
        return ClientFeatureTracker(cameras, params=params)

    return make
