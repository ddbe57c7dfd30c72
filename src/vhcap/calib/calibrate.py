"""The whole calibration: recordings in, a rig (world = the floor board, z up) and what went into it out.

Inputs are, per camera, an intrinsics recording (the board moved in front of that camera) and a floor recording
(the board lying on the floor; frame k of every camera's floor recording is the same moment). A recording is a video
file or a folder of images (sorted by name). Everything is checked before any result is made: the same cameras in
both sets, one image size per camera, floor recordings of one length.
"""

from __future__ import annotations

import logging
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Iterator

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
from vhcap.calib.intrinsics import MIN_CORNERS, Intrinsics, calibrate_intrinsics
from vhcap.calib.rig import EXTRINSICS_MISSING, Rig
from vhcap.formats.video import VideoError

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = (".avi", ".mp4", ".mov", ".mkv", ".webm", ".m4v", ".mpg", ".mpeg")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff")
#: A floor view whose PnP reprojection RMS is above this is not used (a misdetection, or the wrong lens).
FLOOR_VIEW_MAX_RMS_PX = 2.0


# -- recordings ----------------------------------------------------------------------------------------------------------


#: Words that name a recording's role rather than its camera, dropped from the ends of a file or folder name to give
#: the camera's name: Pose2Sim keeps a camera's intrinsics images in ``int_cam01_img/`` and its floor still in
#: ``cam01_ext.png``, and both are camera ``cam01``.
ROLE_WORDS = ("int", "intr", "intri", "intrinsic", "intrinsics", "ext", "extr", "extri", "extrinsic", "extrinsics",
              "img", "imgs", "image", "images", "calib", "calibration", "floor", "vid", "video", "videos")
_ROLE_AFFIXES = re.compile(rf"^(?:(?:{'|'.join(ROLE_WORDS)})[_-])+|(?:[_-](?:{'|'.join(ROLE_WORDS)}))+$",
                           re.IGNORECASE)


def camera_name(stem: str) -> str:
    """The camera a recording named ``stem`` is of: ``stem`` without the role words at its ends (:data:`ROLE_WORDS`)."""
    return _ROLE_AFFIXES.sub("", stem) or stem


def find_recordings(folder: str | Path, *, stills: bool = False) -> dict[str, Path]:
    """Camera name -> recording in ``folder``: video files and sub-folders of images, one per camera, named by
    :func:`camera_name` of the file stem or folder name.

    With ``stills``, image files lying in ``folder`` itself are one-frame recordings, one camera each (a floor board
    photographed once by every camera); otherwise such images are refused, since which camera took them is unknown.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise CalibrationError(f"{folder}: no such folder")
    found: dict[str, Path] = {}
    loose_images = []
    for path in sorted(folder.iterdir()):
        if path.is_file() and path.suffix.lower() in VIDEO_SUFFIXES:
            name = camera_name(path.stem)
        elif path.is_file() and path.suffix.lower() in IMAGE_SUFFIXES:
            loose_images.append(path)
            if not stills:
                continue
            name = camera_name(path.stem)
        elif path.is_dir() and any(p.suffix.lower() in IMAGE_SUFFIXES for p in path.iterdir()):
            name = camera_name(path.name)
        else:
            continue
        if name in found:
            raise CalibrationError(f"{folder}: two recordings for camera {name!r}: {found[name].name} and {path.name}")
        found[name] = path
    if not found:
        if loose_images:
            raise CalibrationError(
                f"{folder}: {len(loose_images)} images but no folder per camera: put each camera's images in a "
                f"folder of its own, named after the camera (e.g. {folder}/cam01/*.png)"
            )
        raise CalibrationError(
            f"{folder}: no recordings found (video files {', '.join(VIDEO_SUFFIXES)} or folders of images"
            + (", or one image per camera)" if stills else ")")
        )
    renamed = {name: path.name for name, path in found.items() if name not in (path.name, path.stem)}
    if renamed:
        log.info("%s: camera names from the recordings' names: %s", folder,
                 ", ".join(f"{original} -> {name}" for name, original in renamed.items()))
    return found


def frame_count(path: Path) -> int:
    """Number of frames of a recording (decoded, so exact for MJPG and every other codec)."""
    if path.is_dir():
        return len(_images(path))
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return 1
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
    if path.suffix.lower() in IMAGE_SUFFIXES:
        image = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if image is None:
            raise CalibrationError(f"{path}: OpenCV cannot read this image")
        yield 0, image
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


def frame_labels(path: Path, indices: Iterable[int]) -> dict[int, str]:
    """How the report names frames ``indices`` of a recording: the images' file names (the folder listed once), or
    the video's frame numbers."""
    if path.is_dir():
        images = _images(path)
        return {i: images[i].name if 0 <= i < len(images) else f"image {i}" for i in indices}
    if path.suffix.lower() in IMAGE_SUFFIXES:
        return dict.fromkeys(indices, path.name)
    return {i: f"frame {i}" for i in indices}


# -- results -------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ImageNote:
    """One searched intrinsics image (or video frame): used for the lens, or the reason it was not."""

    label: str  # the image's file name, or "frame N" of a video
    used: bool
    reason: str  # "" when used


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
    images: tuple[ImageNote, ...] = ()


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


def check_recordings(intrinsic: dict[str, Path] | None,
                     floor: dict[str, Path]) -> tuple[dict[str, tuple[int, int]], int]:
    """Check the recordings before any work: same cameras, one image size per camera, floor videos of one length.

    Returns the image size (w, h) of each camera and the number of floor frames. Without intrinsics recordings (the
    lenses known already), only the floor recordings are checked.
    """
    if intrinsic is None:
        return recording_sizes(floor), _floor_length(floor)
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
    return sizes, _floor_length(floor)


def recording_sizes(recordings: dict[str, Path]) -> dict[str, tuple[int, int]]:
    """The image size (w, h) of each camera's recording (every image of a folder checked to have it)."""
    return {name: _recording_size(path) for name, path in sorted(recordings.items())}


def _floor_length(floor: dict[str, Path]) -> int:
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
    return n_floor


def _recording_size(path: Path) -> tuple[int, int]:
    """(w, h) of a recording, checking that every image of an image folder has it."""
    if path.is_dir() or path.suffix.lower() in IMAGE_SUFFIXES:
        sizes: dict[tuple[int, int], str] = {}
        for image_path in _images(path) if path.is_dir() else [path]:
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


#: Recordings of at most this many frames are searched thoroughly for the board (see :func:`detect`): stills, where
#: every image counts.
THOROUGH_MAX_FRAMES = 60


def find_boards(
    path: Path, board: Board, *, scan_frames: int = 300, progress: Callable[[int, int], None] | None = None,
) -> tuple[dict[int, Detection], dict[int, str], int]:
    """Search a recording for ``board``: (frame -> detection, frame -> why the board was not taken, frames tried).

    At most ``scan_frames`` frames are searched, evenly spread; short recordings are searched thoroughly.
    """
    n = frame_count(path)
    stride = max(1, math.ceil(n / scan_frames))
    total = len(range(0, n, stride))
    thorough = n <= THOROUGH_MAX_FRAMES
    observations: dict[int, Detection] = {}
    missed: dict[int, str] = {}
    tried = 0
    for index, image in read_frames(path, stride=stride):
        tried += 1
        why: list[str] = []
        detection = detect(image, board, thorough=thorough, why=why)
        if detection is not None:
            observations[index] = detection
        else:
            missed[index] = (f"board found but not taken: {why[-1]}" if why else "board not found")
        if progress is not None:
            progress(tried, max(total, tried))
    return observations, missed, tried


def measure_lenses(
    recordings: dict[str, Path], board: Board, *, sizes: dict[str, tuple[int, int]], names: list[str] | None = None,
    max_frames: int = 40, scan_frames: int = 300, min_frames: int = 6, fix_k3: bool = True,
    progress: Callable[[str], None] | None = None,
    frame_progress: Callable[[str], Callable[[int, int], None]] | None = None,
) -> tuple[dict[str, Intrinsics], dict[str, tuple[ImageNote, ...]]]:
    """Each camera's lens from its intrinsics recording, and a note per image searched (used, or why not)."""
    intrinsics: dict[str, Intrinsics] = {}
    notes: dict[str, tuple[ImageNote, ...]] = {}
    for name in names if names is not None else sorted(recordings):
        path = recordings[name]
        observations, missed, tried = find_boards(
            path, board, scan_frames=scan_frames,
            progress=frame_progress(f"{name}: looking for the board") if frame_progress is not None else None)
        if progress is not None:
            progress(f"{name}: intrinsics board found in {len(observations)} of {tried} frames")
        lens = calibrate_intrinsics(
            name, sizes[name], board, observations, frames_tried=tried, max_frames=max_frames,
            min_frames=min_frames, fix_k3=fix_k3, source=str(path),
        )
        intrinsics[name] = lens
        notes[name] = image_notes(path, lens, observations, missed)
        if progress is not None:
            progress(f"{name}: fx {lens.matrix[0, 0]:.1f} fy {lens.matrix[1, 1]:.1f} px, centre "
                     f"({lens.matrix[0, 2]:.1f}, {lens.matrix[1, 2]:.1f}) px, from {len(lens.frames)} frames, RMS "
                     f"{lens.rms_px:.3f} px")
    return intrinsics, notes


def image_notes(path: Path, lens: Intrinsics, observations: dict[int, Detection],
                missed: dict[int, str]) -> tuple[ImageNote, ...]:
    """Per frame searched: used, or why not (no board, a board judged misdetected, too few corners, not chosen for
    coverage, or a reprojection error far above the others')."""
    rejected = {r.frame: r.reason for r in lens.rejected}
    used = set(lens.frames)
    labels = frame_labels(path, sorted({*observations, *missed}))
    notes = []
    for index, label in labels.items():
        if index in used:
            reason = ""
        elif index in missed:
            reason = missed[index]
        elif index in rejected:
            reason = f"rejected: {rejected[index]}"
        elif len(observations[index]) < MIN_CORNERS:
            reason = f"only {len(observations[index])} corners"
        else:
            reason = "not chosen (the frames used were chosen for coverage and tilt)"
        notes.append(ImageNote(label, index in used, reason))
    return tuple(notes)


def lenses_from_rig(rig: Rig, names: list[str]) -> dict[str, Intrinsics]:
    """The lenses of ``rig``'s cameras ``names``, as intrinsics without board views (for extrinsics alone)."""
    missing = sorted(set(names) - set(rig.names))
    if missing:
        raise CalibrationError(f"the rig has no camera named {missing} (its cameras: {list(rig.names)}); the floor "
                               "recordings are matched to the rig's cameras by name")
    return {name: Intrinsics(
        camera=name, size=rig[name].size, matrix=rig[name].matrix.copy(), distortions=rig[name].distortions.copy(),
        frames=(), detections=(), camera_from_board=(), rms_px=float("nan"), per_frame_rms_px=(), coverage=float("nan"),
        frames_tried=0, frames_detected=0, rejected=()) for name in names}


def lens_rig(intrinsics: dict[str, Intrinsics], *, board: Board) -> Rig:
    """A rig of lenses only: each camera at the world origin, and ``extrinsics = "missing"`` in its metadata."""
    cameras = tuple(Camera(name=name, size=lens.size, matrix=lens.matrix, distortions=lens.distortions,
                           rotation=np.zeros(3), translation=np.zeros(3)) for name, lens in intrinsics.items())
    return Rig(cameras=cameras, metadata={
        "calibrated_by": "vhcap-calib", "intrinsics_board": board.describe(), "extrinsics": EXTRINSICS_MISSING,
        "error": max(lens.rms_px for lens in intrinsics.values()),
    })


def calibrate(
    intrinsic_recordings: dict[str, Path] | None, floor_recordings: dict[str, Path], *, intrinsics_board: Board | None,
    floor_board: Board, max_frames: int = 40, scan_frames: int = 300, min_frames: int = 6,
    origin_frame: int | None = None, fix_k3: bool = True, camera_order: list[str] | None = None,
    lenses: Rig | None = None, progress: Callable[[str], None] | None = None,
    frame_progress: Callable[[str], Callable[[int, int], None]] | None = None,
) -> Calibration:
    """Calibrate every camera; raises :class:`CalibrationError` (and makes no result) if any camera cannot be.

    With ``lenses`` (a rig, e.g. of lenses only), its cameras' intrinsics are kept as they are and only the cameras'
    poses are found, from the floor recordings; ``intrinsic_recordings`` is then not needed.
    """
    if floor_board.symmetric:
        raise CalibrationError(
            f"floor board {floor_board.describe()}: a checkerboard whose numbers of inner corners are both even or "
            "both odd looks the same turned half a turn, so the cameras cannot agree on its corners; use one with "
            "an odd and an even count (e.g. 7x6, 9x6) or a ChArUco board"
        )
    warnings: list[str] = []
    notes: dict[str, tuple[ImageNote, ...]] = {}
    if lenses is None:
        if intrinsic_recordings is None or intrinsics_board is None:
            raise ValueError("calibrate: give the intrinsics recordings and board, or lenses")
        sizes, n_floor = check_recordings(intrinsic_recordings, floor_recordings)
        names = camera_order if camera_order is not None else sorted(intrinsic_recordings)
        intrinsics, notes = measure_lenses(
            intrinsic_recordings, intrinsics_board, sizes=sizes, names=names, max_frames=max_frames,
            scan_frames=scan_frames, min_frames=min_frames, fix_k3=fix_k3, progress=progress,
            frame_progress=frame_progress)
    else:
        sizes, n_floor = check_recordings(None, floor_recordings)
        names = camera_order if camera_order is not None else sorted(floor_recordings)
        intrinsics = lenses_from_rig(lenses, names)
        for name in names:
            if sizes[name] != lenses[name].size:
                raise CalibrationError(
                    f"camera {name!r}: the floor recording {floor_recordings[name]} is {sizes[name][0]}x"
                    f"{sizes[name][1]} but the rig's lens is of {lenses[name].size[0]}x{lenses[name].size[1]} images"
                )
        if len(lenses) > len(names):
            warnings.append(f"the rig's cameras {sorted(set(lenses.names) - set(names))} have no floor recording; "
                            "they are left out")

    floor_views: dict[str, dict[int, FloorView]] = {}
    tried_floor: dict[str, int] = {}
    for name in names:
        lens = intrinsics[name]
        views: dict[int, FloorView] = {}
        tried_floor[name] = 0
        scale = None  # the floor board looks alike in every floor frame: try first the scale it was last found at
        bar = frame_progress(f"{name}: the floor board") if frame_progress is not None and n_floor > 1 else None
        for index, image in read_frames(floor_recordings[name]):
            tried_floor[name] += 1
            if bar is not None:
                bar(tried_floor[name], n_floor)
            detection = detect(image, floor_board, scales=scales_from(scale), thorough=n_floor <= THOROUGH_MAX_FRAMES)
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
                     world_from_board0, reference, fix_k3, fix_lenses=lenses is not None)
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
            outliers=int(((obs.camera == c) & ~bundle.inliers).sum()), images=notes.get(name, ()),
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
        "intrinsics_board": intrinsics_board.describe() if lenses is None else "none: the lenses of the rig given",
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
            reference, fix_k3, *, fix_lenses=False) -> tuple[BundleResult, Observations, dict[int, int]]:
    cameras, views, points, pixels, view_camera, poses = [], [], [], [], [], []
    for c, name in enumerate(names):
        lens = intrinsics[name]
        for detection, (rvec, tvec) in zip(lens.detections, lens.camera_from_board):  # none for a rig's lenses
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
                    fix_k3=fix_k3, fix_lenses=fix_lenses)
    return bundle, obs, floor_frames


__all__ = ["Calibration", "CameraSummary", "ImageNote", "calibrate", "camera_name",
           "check_recordings", "find_boards", "find_recordings", "frame_count", "lens_rig", "lenses_from_rig",
           "measure_lenses", "read_frames", "recording_sizes"]
