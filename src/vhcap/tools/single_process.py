"""The whole online pipeline on a take in one process (:func:`process_take`): what a live capture of the take records,
for the tests and the scorers."""

from __future__ import annotations

from collections.abc import Callable, Iterator

from vhcap import CAMERA_FPS
from vhcap.clients.pipeline import ClientPipeline, TrackerFactory
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import FrameRecord
from vhcap.formats.video import iter_frames
from vhcap.server.merge import LiveParts, default_client_views, merge_frame
from vhcap.stages.background import background_from_video
from vhcap.stages.segment import SegmentParams


def process_take(take, grid: VoxelGrid, *, client_views: list[list[str]] | None = None,
                 params: SegmentParams | None = None, tracker_factory: TrackerFactory | None = None,
                 triangulate: Callable[..., LiveParts] | None = None, n_frames: int | None = None,
                 predict: bool | None = None) -> Iterator[FrameRecord]:
    """The whole online pipeline on a take in one process: what a live capture of the take records.

    ``triangulate``: the parts' 3D state's factory, as the server's (:func:`vhcap.server.merge.live_parts`);
    ``predict``: hand its prediction and corrections to the trackers, as the server does with its triggers (default:
    when there are both a tracker and a triangulator)."""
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
    parts3d = triangulate(rig.cameras, fps=rate) if triangulate is not None else None
    names = list(rig.names)
    frame = 0
    try:
        while n_frames is None or frame < n_frames:
            frames = {v: next(s, None) for v, s in streams.items()}
            if any(f is None for f in frames.values()):
                return
            guided = predict and parts3d is not None
            predicted = parts3d.predicted() if guided else None
            parts = [p.process(frame, [frames[v] for v in p.views], predicted_in_world=predicted,
                               corrections=parts3d.corrections_for([names.index(v) for v in p.views]) if guided
                               else None, corrections_frame=parts3d.corrections_frame if guided else -1)
                     for p in pipelines]
            yield merge_frame(rig, grid, frame, frame / CAMERA_FPS, parts, {}, triangulate=parts3d)
            frame += 1
    finally:
        for s in streams.values():
            s.close()
