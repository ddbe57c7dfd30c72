"""The whole online pipeline on a take in one process (:func:`process_take`): what a live capture of the take records,
for the tests and the scorers."""

from __future__ import annotations

from typing import Iterator

from vhcap import CAMERA_FPS
from vhcap.clients.pipeline import ClientPipeline, TrackerFactory
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import FrameRecord
from vhcap.formats.video import iter_frames
from vhcap.server.merge import (
    FeaturePredictor,
    Triangulator,
    default_client_views,
    merge_frame,
)
from vhcap.stages.background import background_from_video
from vhcap.stages.segment import SegmentParams


def process_take(take, grid: VoxelGrid, *, client_views: list[list[str]] | None = None,
                 params: SegmentParams | None = None, tracker_factory: TrackerFactory | None = None,
                 triangulate: Triangulator | None = None, n_frames: int | None = None,
                 predict: bool | None = None) -> Iterator[FrameRecord]:
    """The whole online pipeline on a take in one process: what a live capture of the take records.

    ``predict``: keep a :class:`FeaturePredictor` over the triangulated features and hand its prediction to the
    trackers, as the server does with its triggers (default: when there are both a tracker and a triangulator)."""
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
    # At the cameras' rate, as the server predicts when its clients say it (a synthetic take's is its truth's).
    rate = take.truth.fps if take.has_truth else CAMERA_FPS
    predictor = FeaturePredictor(fps=rate) if predict and triangulate is not None else None
    frame = 0
    try:
        while n_frames is None or frame < n_frames:
            frames = {v: next(s, None) for v, s in streams.items()}
            if any(f is None for f in frames.values()):
                return
            predicted = predictor.predicted() if predictor is not None else None
            parts = [p.process(frame, [frames[v] for v in p.views], predicted_in_world=predicted) for p in pipelines]
            record = merge_frame(rig, grid, frame, frame / CAMERA_FPS, parts, {}, triangulate=triangulate)
            if predictor is not None:
                predictor.update(record.features3d, record.confidence3d)
            yield record
            frame += 1
    finally:
        for s in streams.values():
            s.close()
