"""``vhcap process``: recorded videos to a skeleton, offline, in one process (the user's offline path).

FreeMoCap and Pose2Sim users record videos first and process them afterwards; this is that path for vhcap. Its input
is a take folder (:mod:`vhcap.formats.take`: ``rig.toml``, ``videos/<camera>.<ext>``, ``background/<camera>.<ext>``;
no ``truth.npz`` is needed). Frame by frame it segments every camera (:func:`vhcap.stages.segment.segment_take`, the
views' shadow test; :data:`HULL_LOOK` adds the hull's second look), carves the hull of all cameras on the grid the
capture server would use for the rig (:func:`vhcap.tools.synthetic.take_grid`: :func:`vhcap.formats.grid.floor_box`,
64^3 by default) and tracks head,
hands and feet with :class:`vhcap.stages.features.FeatureTracker` (through :func:`vhcap.stages.features.track_take`:
identities from the 3D tracks, swap checks, foot axes, the visible-offset correction). Only the hulls' run-length
bytes are kept between frames, never a frame's masks. Then it writes ``recording.npz``
(:mod:`vhcap.formats.recording`, at the videos' frame rate) and fits it (:func:`vhcap.fitter.run.fit_recording`,
:func:`vhcap.fitter.run.write_outputs`): ``body.toml``, ``joints.npz``, ``pose.bvh`` and ``fit.rrd``.

``vhcap eval`` scores exactly this function (:mod:`vhcap.tools.score_fit`), so its ``user_*`` rows are the figures of
what a user runs.
"""

from __future__ import annotations

import logging
import os
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vhcap import MEASURED, PART_NAMES, REACQUIRED
from vhcap.calib import RigError, dumps_rig
from vhcap.fitter.fit import FitParams
from vhcap.fitter.run import FitOutput, fit_recording, write_outputs
from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import (
    STATUS_COMPLETE,
    FrameRecord,
    RecordingWriter,
    read_recording,
)
from vhcap.formats.take import Take, TakeError
from vhcap.formats.video import FrameSource, VideoError
from vhcap.stages.carve import Carver, build_projection_tables
from vhcap.stages.features import FeatureParams, track_take
from vhcap.stages.segment import SegmentParams, segment_take
from vhcap.stages.shadow import ShadowParams
from vhcap.tools.synthetic import take_grid

log = logging.getLogger(__name__)

#: The views' shadow test with the hull's second look (:class:`vhcap.stages.shadow.HullRefiner`), which offline every
#: view is at hand for (a live client's pair is not): a pixel left as shadow whose ray passes through the other views'
#: hull is body. ``vhcap process --hull-look``; off by default. Measured in session 15 (320x240, 60 frames of
#: ``mix``): the silhouettes are better (``vhcap eval --matrix``, median IoU 0.926 as with the views' test alone, the
#: true body kept 0.963 -> 0.979) and the tracker starts on 16 looks of 16 instead of 14 (``vhcap eval --matrix
#: --features``: ``bright_150`` then within issue 16's targets, 1.58 / 4.33 cm, but ``grey_white_dark_dim`` 40 cm
#: off), yet the parts' 3D error rose on 9 of the 14 looks both start on (p95 on 12), and the fit of ``mix`` went
#: 2.01 -> 2.09 cm MPJPE. With the others' silhouettes eroded by a pixel (``ShadowParams.hull_erode_px``) the 35
#: takes of the fit runs moved by +0.005 cm on average and three lost their init pose. It costs about twice the
#: segmentation's time.
HULL_LOOK = ShadowParams(hull_refine=True)
#: The tracker starts from this many leading frames (the init pose), as its own scorer does.
TRACKER_INIT_FRAMES = 5
#: 2D confidence of a part found again by a search (1 tracked on, 0 lost), as a live client reports it.
REACQUIRED_CONFIDENCE = 0.7
#: Frame rates of the videos of one take may differ by this fraction (containers round them).
FPS_TOLERANCE = 0.01

#: ``progress(phase, done, total)``: told as each phase starts (done 0) and advances.
Progress = Callable[[str, int, int], None]


class ProcessInputError(ValueError):
    """The take folder cannot be processed as given: the message names the file or the flag, and what is wrong."""


@dataclass(frozen=True)
class TakeVideos:
    """What a take's videos say about themselves, checked against each other and the rig."""

    cameras: tuple[str, ...]
    paths: tuple[Path, ...]
    size: tuple[int, int]  # width, height
    n_frames: int | None  # None when the containers do not say
    fps: float
    fps_source: str


@dataclass(frozen=True)
class Processed:
    """What :func:`process_take` made (F frames)."""

    out_dir: Path
    paths: dict[str, Path]  # recording, bvh, joints, body (and rrd)
    grid: VoxelGrid
    fit: FitOutput
    features3d: npt.NDArray[np.float64]  # (F, 5, 3) as recorded, NaN where lost
    confidence3d: npt.NDArray[np.float64]  # (F, 5)
    fps: float
    fps_source: str
    seconds: dict[str, float] = field(default_factory=dict)  # per phase, and "total"

    @property
    def n_frames(self) -> int:
        return len(self.fit.joints)

    @property
    def frames_per_second(self) -> float:
        """Frames processed per second of wall time, videos in to files out."""
        return self.n_frames / max(self.seconds.get("total", 0.0), 1e-9)


def open_take(root: str | Path) -> Take:
    """The take folder at ``root`` with its rig read; :class:`ProcessInputError` naming what is missing or bad."""
    root = Path(root)
    if not root.exists():
        raise ProcessInputError(f"{root}: no such folder")
    try:
        take = Take(root)
        take.rig  # noqa: B018 -- read now, so that a malformed rig is refused before any work
    except (TakeError, RigError) as exc:
        raise ProcessInputError(str(exc)) from None
    except OSError as exc:
        raise ProcessInputError(f"{root / 'rig.toml'}: {exc.strerror or exc}") from None
    return take


def check_videos(take: Take, *, fps: float | None = None) -> TakeVideos:
    """Every camera of the rig has a video and a background; the videos have the rig's image size, one length and
    one frame rate (``fps`` overrides theirs). :class:`ProcessInputError` naming the file and the bad value."""
    if fps is not None and not (np.isfinite(fps) and fps > 0):
        raise ProcessInputError(f"--fps must be a frame rate above 0, got {fps:g}")
    paths, counts, rates = [], {}, {}
    size = None
    for cam in take.rig.cameras:
        try:
            video = take.video_path(cam.name)
            take.background_path(cam.name)
            source = FrameSource(str(video), name=cam.name)
        except (TakeError, VideoError) as exc:
            raise ProcessInputError(str(exc)) from None
        try:
            w, h, rate = source.mode
            count = source.frame_count()
        finally:
            source.close()
        if (w, h) != tuple(cam.size):
            raise ProcessInputError(f"{video}: frames are {w}x{h}, but rig.toml gives camera {cam.name!r} "
                                    f"{cam.size[0]}x{cam.size[1]}")
        size = size or (w, h)
        if (w, h) != size:
            raise ProcessInputError(f"{video}: frames are {w}x{h}, {paths[0]}'s {size[0]}x{size[1]}; the take's "
                                    f"cameras must share one image size")
        paths.append(video)
        counts[video] = count
        rates[video] = rate
    known = {p: n for p, n in counts.items() if n is not None}
    if any(n == 0 for n in known.values()):
        raise ProcessInputError(f"{next(p for p, n in known.items() if n == 0)}: the video has no frames")
    if len(set(known.values())) > 1:
        listing = ", ".join(f"{p.name} {n}" for p, n in known.items())
        raise ProcessInputError(f"{take.root / 'videos'}: the videos have different lengths ({listing} frames); "
                                f"the cameras' frames must be in lockstep, one video per camera of one length")
    if fps is not None:
        rate, source_text = float(fps), "given (--fps)"
    else:
        given = [r for r in rates.values() if r > 0]
        if len(given) < len(rates):
            missing = next(p for p, r in rates.items() if not r > 0)
            raise ProcessInputError(f"{missing}: the video does not say its frame rate; give it with --fps")
        rate = float(np.median(given))
        if max(abs(r - rate) for r in given) > FPS_TOLERANCE * rate:
            listing = ", ".join(f"{p.name} {r:g}" for p, r in rates.items())
            raise ProcessInputError(f"{take.root / 'videos'}: the videos have different frame rates ({listing} fps); "
                                    f"give the cameras' rate with --fps if they were captured in lockstep")
        source_text = "the take's videos (CAP_PROP_FPS)"
    n = next(iter(known.values())) if known else None
    return TakeVideos(cameras=tuple(take.rig.names), paths=tuple(paths), size=size, n_frames=n, fps=rate,
                      fps_source=source_text)


def process_take(take: Take | str | Path, out_dir: str | Path, *, resolution: int = 64, fps: float | None = None,
                 n_frames: int | None = None, init_frames: int | None = None,
                 segment_params: SegmentParams | None = None, feature_params: FeatureParams | None = None,
                 fit_params: FitParams | None = None, rerun: bool = True, progress: Progress | None = None,
                 track: Callable = track_take, shadow_params: ShadowParams | None = None) -> Processed:
    """Segment, carve, track and fit a take folder's videos; write ``recording.npz``, ``body.toml``, ``joints.npz``,
    ``pose.bvh`` (and ``fit.rrd`` with ``rerun``) into ``out_dir``. See the module docstring.

    ``resolution``: voxels per axis of the capture box; ``fps``: the cameras' rate (default: the videos'); ``n_frames``:
    only the first frames; ``init_frames``: the init pose's length at the start, when known (default: detected by the
    fitter). ``track`` is :func:`vhcap.stages.features.track_take` or a stand-in with its signature;
    ``shadow_params`` the views' shadow test's (:data:`HULL_LOOK` for the hull's second look). Raises
    :class:`ProcessInputError` for bad input, and the stages' ``ValueError`` s when one refuses the take (a tracker
    that cannot find the init pose says what it found)."""
    t_start = time.perf_counter()
    take = take if isinstance(take, Take) else open_take(take)
    if not 4 <= resolution <= 512:
        raise ProcessInputError(f"--resolution must be 4..512 voxels per axis, got {resolution}")
    if n_frames is not None and n_frames < 1:
        raise ProcessInputError(f"--frames must be at least 1, got {n_frames}")
    if init_frames is not None and init_frames < 1:
        raise ProcessInputError(f"--init-frames must be at least 1, got {init_frames}")
    videos = check_videos(take, fps=fps)
    count = videos.n_frames if n_frames is None else min(n_frames, videos.n_frames or n_frames)
    tell = progress or (lambda phase, done, total: None)
    rig = take.rig
    grid = take_grid(take, resolution)
    carver = Carver(build_projection_tables(rig.cameras, grid))
    hull = np.empty(grid.shape, bool)
    hulls: list[bytes] = []  # the run-length bytes of each frame's hull: a frame's masks are never kept
    seconds: dict[str, float] = {}
    phase = "segment, carve, track"

    def carved() -> Iterator[tuple[int, np.ndarray]]:
        tell("empty studio", 0, 1)
        t0 = time.perf_counter()
        masks_by_frame = segment_take(take, params=segment_params, shadow_params=shadow_params)
        try:
            for index, masks in masks_by_frame:
                if count is not None and index >= count:
                    return
                if index == 0:
                    seconds["empty studio"] = time.perf_counter() - t0
                    tell("empty studio", 1, 1)
                    tell(phase, 0, count or 0)
                carver(masks, out=hull)
                hulls.append(rle.encode(hull, grid))
                if count is not None:  # videos whose containers do not say their length get no bar
                    tell(phase, index + 1, count)
                yield index, masks
        finally:
            masks_by_frame.close()

    t0 = time.perf_counter()
    tracker_init = TRACKER_INIT_FRAMES if init_frames is None else min(TRACKER_INIT_FRAMES, init_frames)
    tracked = track(take, carved(), params=feature_params, init_frames=tracker_init, fps=videos.fps)
    seconds[phase] = time.perf_counter() - t0 - seconds.get("empty studio", 0.0)
    n = min(len(tracked.points), len(hulls))
    points = np.asarray(tracked.points[:n], np.float64)
    confidence = np.asarray(tracked.confidence[:n], np.float64)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)

    t0 = time.perf_counter()
    settings = {"source": "vhcap process", "take": str(take.root), "camera_fps": videos.fps,
                "camera_fps_source": videos.fps_source, "resolution": resolution,
                "shadows": (segment_params or SegmentParams()).shadows,
                "tracker": "vhcap.stages.features.FeatureTracker"}
    if init_frames is not None:
        settings["init_frames"] = int(init_frames)
    meta = {"rig_toml": dumps_rig(rig), "grid_lo": grid.lower.tolist(), "grid_hi": grid.upper.tolist(),
            "grid_shape": list(grid.shape), "views": list(rig.names), "settings": settings}
    # A stand-in tracker (the tests' truth-fed one) may report 3D only.
    centres_uv = getattr(tracked, "centres_uv", None)
    status_2d = getattr(tracked, "status_2d", None)
    n_views = len(rig.names)
    recording_path = out / "recording.npz"
    # The journal goes to a scratch folder in ``out`` and the packed file is moved into place: a run cut short leaves
    # no journal behind that a later run (or vhcap-server --recover) would trip over.
    with tempfile.TemporaryDirectory(prefix=".recording-", dir=out) as scratch:
        writer = RecordingWriter(Path(scratch) / "recording.npz", meta)
        try:
            for f in range(n):
                t = f / videos.fps
                if centres_uv is not None and status_2d is not None:
                    features2d = np.asarray(centres_uv[f], np.float32)
                    confidence2d = np.where(status_2d[f] == MEASURED, 1.0,
                                            np.where(status_2d[f] == REACQUIRED, REACQUIRED_CONFIDENCE, 0.0))
                else:
                    features2d = np.full((n_views, len(PART_NAMES), 2), np.nan, np.float32)
                    confidence2d = np.zeros((n_views, len(PART_NAMES)))
                writer.append(FrameRecord(
                    frame=f, status=STATUS_COMPLETE, trigger_time=t, hull_rle=hulls[f], features3d=points[f],
                    confidence3d=confidence[f], features2d=features2d, confidence2d=confidence2d.astype(np.float32),
                    capture_times=np.full(n_views, t)))
                tell("recording", f + 1, n)
        finally:
            packed = writer.close()
        if writer.stopped is not None:
            raise writer.stopped
        os.replace(packed, recording_path)
    seconds["recording"] = time.perf_counter() - t0

    t0 = time.perf_counter()
    recording = read_recording(recording_path)
    tell("fit", 0, n)
    fit = fit_recording(recording, params=fit_params, init_frames=init_frames,
                        progress=lambda done, total: tell("fit", done, total))
    seconds["fit"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    paths = {"recording": recording_path, **write_outputs(out, fit, recording, rerun=rerun)}
    seconds["outputs"] = time.perf_counter() - t0
    seconds["total"] = time.perf_counter() - t_start
    log.info("%s: %d frames processed in %.1f s (%s)", take.root, n, seconds["total"],
             ", ".join(f"{k} {v:.1f} s" for k, v in seconds.items() if k != "total"))
    return Processed(out_dir=out, paths=paths, grid=grid, fit=fit, features3d=points, confidence3d=confidence,
                     fps=videos.fps, fps_source=videos.fps_source, seconds=seconds)
