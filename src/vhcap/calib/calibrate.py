"""The whole calibration: recordings in, a rig (world = the floor board, z up) and what went into it out.

Inputs are, per camera, an intrinsics recording (the board moved in front of that camera) and a floor recording
(the board lying on the floor; frame k of every camera's floor recording is the same moment). A recording is a video
file or a folder of images (sorted by name). Everything is checked before any result is made: the same cameras in
both sets, one image size per camera, floor recordings of one length.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterator

import cv2
import numpy as np
import numpy.typing as npt

from vhcap.calib.board import Board, Detection, detect, detection_scale, scales_from
from vhcap.calib.bundle import BundleResult, Observations, adjust
from vhcap.calib.camera import Camera
from vhcap.calib.errors import CalibrationError
from vhcap.calib.extrinsics import (
    FloorView,
    board_pose,
    chain_poses,
    reference_frame,
    transform,
)
from vhcap.calib.intrinsics import Intrinsics, calibrate_intrinsics
from vhcap.calib.rig import Rig
from vhcap.formats.video import VideoError

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: A floor view whose PnP reprojection RMS is above this is not used (a misdetection, or the wrong lens).
FLOOR_VIEW_MAX_RMS_PX = 2.0


# -- recordings ----------------------------------------------------------------------------------------------------------


def find_recordings(folder: str | Path) -> dict[str, Path]:
    """Camera name -> recording in ``folder``: video files (name = file stem) and sub-folders of images."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: no such folder")
    found: dict[str, Path] = {}
    for path in sorted(folder.iterdir()):
        if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
            name = path.stem
        elif path.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir()):
            name = path.name
        else:
            continue
        if name in found:
            raise CalibrationError(f"{folder}: two recordings for camera {name!r}: {found[name].name} and {path.name}")
        found[name] = path
    if not found:
        raise CalibrationError(
            f"{folder}: no recordings found (video files {', '.join(VIDEO_SUFFIXES)} or folders of images)"
        )
    return found


def frame_count(path: Path) -> int:
    """Number of frames of a recording (decoded, so exact for MJPG and every other codec)."""
    if path.is_dir():
        return len(_images(path))
    capture = _open(path)
    count = 0
    try:
        while capture.grab():
            count += 1
    finally:
        capture.release()
    return count


def read_frames(path: Path, *, stride: int = 1) -> Iterator[tuple[int, npt.NDArray[np.uint8]]]:
    """(frame index, BGR image) of every ``stride``-th frame of a video file or an image folder."""
    if path.is_dir():
        for index, image_path in enumerate(_images(path)):
            if index % stride:
                continue
            image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
            if image is None:
                raise CalibrationError(f"{image_path}: OpenCV cannot read this image")
            yield index, image
        return
    capture = _open(path)
    try:
        index = 0
        while True:
            if index % stride:
                if not capture.grab():
                    break
            else:
                ok, image = capture.read()
                if not ok:
                    break
                yield index, image
            index += 1
    finally:
        capture.release()


def _open(path: Path) -> cv2.VideoCapture:
    if not path.is_file():
        raise VideoError(f"{path}: no such video file")
    capture = cv2.VideoCapture(str(path))
    if not capture.isOpened():
        raise VideoError(f"{path}: OpenCV cannot open this video")
    return capture


def _images(folder: Path) -> list[Path]:
    return sorted(p for p in folder.iterdir() if p.suffix.lower() in IMAGE_SUFFIXES)


# -- results -------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class CameraSummary:
    """What the report says about one camera."""

    name: str
    rms_px: float  # all its corners after the bundle adjustment
    floor_rms_px: float  # its floor-board corners after the bundle adjustment
    intrinsics_rms_px: float  # OpenCV's calibration on its own, before the bundle adjustment
    intrinsic_frames_used: int
    intrinsic_frames_detected: int
    intrinsic_frames_tried: int
    rejected: tuple[str, ...]
    coverage: float
    floor_frames: tuple[int, ...]
    placed: str
    outliers: int


@dataclass(frozen=True, eq=False)
class Calibration:
    rig: Rig
    cameras: tuple[CameraSummary, ...]
    intrinsics: dict[str, Intrinsics]
    floor_views: dict[str, dict[int, FloorView]]
    reference_frame: int
    world_from_floor_board: dict[int, npt.NDArray[np.float64]]
    floor_recordings: dict[str, Path]
    warnings: tuple[str, ...] = field(default=())

    def summary(self, name: str) -> CameraSummary:
        return next(s for s in self.cameras if s.name == name)


# -- the calibration ------------------------------------------------------------------------------------------------------


def check_recordings(intrinsic: dict[str, Path], floor: dict[str, Path]) -> tuple[dict[str, tuple[int, int]], int]:
    """Check the recordings before any work: same cameras, one image size per camera, floor videos of one length.

    Returns the image size (w, h) of each camera and the number of floor frames.
    """
    if set(intrinsic) != set(floor):
        only_intrinsic = sorted(set(intrinsic) - set(floor))
        only_floor = sorted(set(floor) - set(intrinsic))
        parts = []
        if only_intrinsic:
            parts.append(f"{only_intrinsic} have intrinsics recordings but no floor recording")
        if only_floor:
            parts.append(f"{only_floor} have floor recordings but no intrinsics recording")
        raise CalibrationError(
            "the intrinsics and floor recordings are not of the same cameras: " + "; ".join(parts)
            + ". Recordings are matched to cameras by file name (cam_0.avi is camera cam_0 in both folders)"
        )
    sizes: dict[str, tuple[int, int]] = {}
    for name in sorted(intrinsic):
        per_recording = {}
        for kind, path in (("intrinsics", intrinsic[name]), ("floor", floor[name])):
            size = _recording_size(path)
            per_recording[kind] = (size, path)
        (size_i, path_i), (size_f, path_f) = per_recording["intrinsics"], per_recording["floor"]
        if size_i != size_f:
            raise CalibrationError(
                f"camera {name!r}: inconsistent image sizes: {path_i} is {size_i[0]}x{size_i[1]} but {path_f} is "
                f"{size_f[0]}x{size_f[1]}; the intrinsics of one camera hold for one image size only. Are the "
                "recordings matched to the right cameras?"
            )
        sizes[name] = size_i
    lengths = {name: frame_count(path) for name, path in floor.items()}
    if len(set(lengths.values())) > 1:
        listed = ", ".join(f"{name}: {n}" for name, n in sorted(lengths.items()))
        raise CalibrationError(
            f"the floor recordings have different lengths ({listed} frames): frame k of every floor recording must "
            "be the same moment. Trim them to the same frames (or re-export them together)"
        )
    n_floor = next(iter(lengths.values()))
    if n_floor == 0:
        raise CalibrationError(f"the floor recordings have no frames ({', '.join(map(str, floor.values()))})")
    return sizes, n_floor


def _recording_size(path: Path) -> tuple[int, int]:
    """(w, h) of a recording, checking that every image of an image folder has it."""
    if path.is_dir():
        sizes: dict[tuple[int, int], str] = {}
        for image_path in _images(path):
            image = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise CalibrationError(f"{image_path}: OpenCV cannot read this image")
            sizes.setdefault((image.shape[1], image.shape[0]), image_path.name)
        if len(sizes) > 1:
            listed = ", ".join(f"{w}x{h} (e.g. {name})" for (w, h), name in sizes.items())
            raise CalibrationError(f"{path}: inconsistent image sizes within one camera's images: {listed}")
        if not sizes:
            raise CalibrationError(f"{path}: no images")
        return next(iter(sizes))
    for _, image in read_frames(path):
        return image.shape[1], image.shape[0]
    raise CalibrationError(f"{path}: the video has no frames")


def calibrate(
    intrinsic_recordings: dict[str, Path], floor_recordings: dict[str, Path], *, intrinsics_board: Board,
    floor_board: Board, max_frames: int = 40, scan_frames: int = 300, min_frames: int = 6,
    origin_frame: int | None = None, fix_k3: bool = True, camera_order: list[str] | None = None,
    progress: Callable[[str], None] | None = None,
) -> Calibration:
    """Calibrate every camera; raises :class:`CalibrationError` (and makes no result) if any camera cannot be."""
    if floor_board.symmetric:
        raise CalibrationError(
            f"floor board {floor_board.describe()}: a checkerboard whose numbers of inner corners are both even or "
            "both odd looks the same turned half a turn, so the cameras cannot agree on its corners; use one with "
            "an odd and an even count (e.g. 7x6, 9x6) or a ChArUco board"
        )
    sizes, n_floor = check_recordings(intrinsic_recordings, floor_recordings)
    names = camera_order if camera_order is not None else sorted(intrinsic_recordings)
    warnings: list[str] = []

    intrinsics: dict[str, Intrinsics] = {}
    for name in names:
        path = intrinsic_recordings[name]
        n = frame_count(path)
        stride = max(1, math.ceil(n / scan_frames))
        observations: dict[int, Detection] = {}
        tried = 0
        for index, image in read_frames(path, stride=stride):
            tried += 1
            detection = detect(image, intrinsics_board)
            if detection is not None:
                observations[index] = detection
        if progress is not None:
            progress(f"{name}: intrinsics board found in {len(observations)} of {tried} frames")
        intrinsics[name] = calibrate_intrinsics(
            name, sizes[name], intrinsics_board, observations, frames_tried=tried, max_frames=max_frames,
            min_frames=min_frames, fix_k3=fix_k3, source=str(path),
        )

    floor_views: dict[str, dict[int, FloorView]] = {}
    tried_floor: dict[str, int] = {}
    for name in names:
        lens = intrinsics[name]
        views: dict[int, FloorView] = {}
        tried_floor[name] = 0
        scale = None  # the floor board looks alike in every floor frame: try first the scale it was last found at
        for index, image in read_frames(floor_recordings[name]):
            tried_floor[name] += 1
            detection = detect(image, floor_board, scales=scales_from(scale))
            if detection is None:
                continue
            scale = detection_scale()
            camera_from_board, rms = board_pose(floor_board, detection, lens.matrix, lens.distortions)
            if rms > FLOOR_VIEW_MAX_RMS_PX:
                message = (f"camera {name!r}: floor frame {index}: the board's corners fit its pose only to "
                           f"{rms:.2f} px (misdetected, or the intrinsics are of another camera); frame not used")
                log.warning("%s", message)
                warnings.append(message)
                continue
            views[index] = FloorView(name, index, detection, camera_from_board, rms)
        floor_views[name] = views
        if progress is not None:
            progress(f"{name}: floor board found in {len(views)} of {tried_floor[name]} floor frames")

    if origin_frame is not None:
        if not 0 <= origin_frame < n_floor:
            raise CalibrationError(f"--origin-frame {origin_frame}: the floor recordings have frames 0-{n_floor - 1}")
        seen_by = [name for name in names if origin_frame in floor_views[name]]
        if not seen_by:
            raise CalibrationError(f"--origin-frame {origin_frame}: no camera found the floor board in that frame")
        reference = origin_frame
    else:
        if not any(floor_views.values()):
            details = ", ".join(f"{name} ({tried_floor[name]} frames)" for name in names)
            raise CalibrationError(
                f"the floor board ({floor_board.describe()}) was not found by any camera: {details} tried. Check the "
                "board options (inner corners, columns x rows) and that the board is wholly in view"
            )
        reference = reference_frame(floor_views)
    camera_from_world0, world_from_board0, how = chain_poses(floor_views, reference, names, frames_tried=tried_floor)

    result = _bundle(names, intrinsics, floor_views, intrinsics_board, floor_board, camera_from_world0,
                     world_from_board0, reference, fix_k3)
    bundle, obs, floor_frames = result
    cameras = []
    summaries = []
    for c, name in enumerate(names):
        lens = bundle.lenses[c]
        matrix = np.array([[lens[0], 0.0, lens[2]], [0.0, lens[1], lens[3]], [0.0, 0.0, 1.0]])
        rvec, tvec = bundle.camera_from_world[c, :3], bundle.camera_from_world[c, 3:]
        cameras.append(Camera(name=name, size=sizes[name], matrix=matrix, distortions=lens[4:9], rotation=rvec,
                              translation=tvec))
        mine = (obs.camera == c) & bundle.inliers
        floor_mine = mine & (obs.view_camera[obs.view] < 0)
        error2 = np.sum(bundle.residuals_px**2, axis=1)
        summaries.append(CameraSummary(
            name=name, rms_px=float(np.sqrt(error2[mine].mean())),
            floor_rms_px=float(np.sqrt(error2[floor_mine].mean())) if floor_mine.any() else float("nan"),
            intrinsics_rms_px=intrinsics[name].rms_px, intrinsic_frames_used=len(intrinsics[name].frames),
            intrinsic_frames_detected=intrinsics[name].frames_detected,
            intrinsic_frames_tried=intrinsics[name].frames_tried,
            rejected=tuple(f"frame {r.frame}: {r.reason}" for r in intrinsics[name].rejected),
            coverage=intrinsics[name].coverage, floor_frames=tuple(sorted(floor_views[name])), placed=how[name],
            outliers=int(((obs.camera == c) & ~bundle.inliers).sum()),
        ))
        camera = cameras[-1]
        if camera.centre_in_world[2] <= 0:
            raise CalibrationError(f"camera {name!r}: ends up below the floor (z = {camera.centre_in_world[2]:.2f} m)"
                                   ": the floor board was misdetected")
    world_from_board = {frame: transform(bundle.view_poses[v, :3], bundle.view_poses[v, 3:])
                        for frame, v in floor_frames.items()}
    worst = max(s.rms_px for s in summaries)
    metadata = {
        "calibrated_by": "vhcap-calib",
        "world": f"the floor board of floor frame {reference}: origin at its origin corner, x and y along it, z up",
        "intrinsics_board": intrinsics_board.describe(),
        "floor_board": floor_board.describe(),
        "reference_floor_frame": reference,
        "adjusted": True,
        "error": worst,
    }
    return Calibration(
        rig=Rig(cameras=tuple(cameras), metadata=metadata), cameras=tuple(summaries), intrinsics=intrinsics,
        floor_views=floor_views, reference_frame=reference, world_from_floor_board=world_from_board,
        floor_recordings=dict(floor_recordings), warnings=tuple(warnings),
    )


def _bundle(names, intrinsics, floor_views, intrinsics_board, floor_board, camera_from_world0, world_from_board0,
            reference, fix_k3) -> tuple[BundleResult, Observations, dict[int, int]]:
    cameras, views, points, pixels, view_camera, poses = [], [], [], [], [], []
    for c, name in enumerate(names):
        lens = intrinsics[name]
        for detection, (rvec, tvec) in zip(lens.detections, lens.camera_from_board):
            v = len(poses)
            poses.append(np.concatenate([rvec, tvec]))
            view_camera.append(c)
            cameras.append(np.full(len(detection), c))
            views.append(np.full(len(detection), v))
            points.append(intrinsics_board.points_in_board[detection.ids])
            pixels.append(detection.pixels_uv)
    floor_frames: dict[int, int] = {}
    for frame in sorted(world_from_board0):
        floor_frames[frame] = len(poses)
        pose = world_from_board0[frame]
        rvec, _ = cv2.Rodrigues(pose[:3, :3])
        poses.append(np.concatenate([rvec.ravel(), pose[:3, 3]]))
        view_camera.append(-1)
    for c, name in enumerate(names):
        for frame, view in floor_views[name].items():
            cameras.append(np.full(len(view.detection), c))
            views.append(np.full(len(view.detection), floor_frames[frame]))
            points.append(floor_board.points_in_board[view.detection.ids])
            pixels.append(view.detection.pixels_uv)
    obs = Observations(
        camera=np.concatenate(cameras).astype(np.int64), view=np.concatenate(views).astype(np.int64),
        points_in_board=np.concatenate(points), pixels_uv=np.concatenate(pixels),
        view_camera=np.asarray(view_camera, np.int64),
    )
    lenses = np.array([[*np.diag(intrinsics[n].matrix)[:2], intrinsics[n].matrix[0, 2], intrinsics[n].matrix[1, 2],
                        *intrinsics[n].distortions] for n in names])
    camera_poses = []
    for name in names:
        rvec, _ = cv2.Rodrigues(camera_from_world0[name][:3, :3])
        camera_poses.append(np.concatenate([rvec.ravel(), camera_from_world0[name][:3, 3]]))
    bundle = adjust(lenses, np.array(camera_poses), np.array(poses), obs, fixed_view=floor_frames[reference],
                    fix_k3=fix_k3)
    return bundle, obs, floor_frames


__all__ = ["Calibration", "CameraSummary", "calibrate", "check_recordings", "find_recordings", "frame_count",
           "read_frames"]
