"""Intrinsics of one camera from views of a board moved in front of it (Zhang's method, as OpenCV implements it).

Frames are chosen, from those where the board was found, to cover the image and to vary the board's tilt, because a
calibration from many similar views fits the lens only where the board was. Frames whose own reprojection error is
far above the others' (a misdetection, motion blur) are rejected and reported.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from vhcap.calib.board import Board, Detection
from vhcap.calib.errors import CalibrationError

log = logging.getLogger(__name__)

#: Image cells (columns, rows) for coverage: the fraction of cells holding a used corner.
COVERAGE_GRID = (8, 6)
_TILT_BIN_DEG = 15.0
#: A view with fewer corners than this (a ChArUco board mostly hidden) is not used for the lens.
MIN_CORNERS = 6
_AZIMUTH_BINS = 6


@dataclass(frozen=True)
class Rejected:
    frame: int
    reason: str


@dataclass(frozen=True, eq=False)
class Intrinsics:
    """One camera's calibrated lens and the board poses of the frames used.

    ``camera_from_board`` holds (rvec, tvec) per used frame, OpenCV's world-to-camera convention with the board as the
    world.
    """

    camera: str
    size: tuple[int, int]
    matrix: npt.NDArray[np.float64]
    distortions: npt.NDArray[np.float64]  # (5,) k1 k2 p1 p2 k3
    frames: tuple[int, ...]
    detections: tuple[Detection, ...]
    camera_from_board: tuple[tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]], ...]
    rms_px: float
    per_frame_rms_px: tuple[float, ...]
    coverage: float
    frames_tried: int
    frames_detected: int
    rejected: tuple[Rejected, ...]


def coverage(size: tuple[int, int], pixel_sets: list[npt.NDArray[np.float64]]) -> float:
    """Fraction of the :data:`COVERAGE_GRID` cells of the image that hold at least one of the pixels."""
    return len(_cells(size, np.concatenate(pixel_sets))) / (COVERAGE_GRID[0] * COVERAGE_GRID[1]) if pixel_sets else 0.0


def _cells(size: tuple[int, int], pixels_uv: npt.NDArray[np.float64]) -> set[int]:
    w, h = size
    columns, rows = COVERAGE_GRID
    cu = np.clip((pixels_uv[:, 0] / w * columns).astype(int), 0, columns - 1)
    cv = np.clip((pixels_uv[:, 1] / h * rows).astype(int), 0, rows - 1)
    return set((cv * columns + cu).tolist())


def _calibrate(size, board: Board, detections: list[Detection], *, flags: int, matrix=None, distortions=None):
    object_points = [board.points_in_board[d.ids].astype(np.float32) for d in detections]
    image_points = [d.pixels_uv.astype(np.float32).reshape(-1, 1, 2) for d in detections]
    if matrix is None:
        w, h = size
        focal = float(max(w, h))  # a wide guess; OpenCV's own initialisation is used unless a guess is flagged
        matrix = np.array([[focal, 0, (w - 1) / 2], [0, focal, (h - 1) / 2], [0, 0, 1]])
        distortions = np.zeros(5)
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-12)
    rms, matrix, distortions, rvecs, tvecs = cv2.calibrateCamera(
        object_points, image_points, size, matrix.copy(), distortions.copy(), flags=flags, criteria=criteria
    )
    errors = []
    for d, points, rvec, tvec in zip(detections, object_points, rvecs, tvecs):
        projected, _ = cv2.projectPoints(points.astype(np.float64), rvec, tvec, matrix, distortions)
        errors.append(float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - d.pixels_uv) ** 2, axis=1)))))
    return float(rms), matrix, np.asarray(distortions, np.float64).ravel(), rvecs, tvecs, errors


def _tilt_bin(rvec: npt.NDArray[np.float64]) -> int:
    """A bin of the board's orientation: its normal's angle from the optical axis, and the direction it leans."""
    rotation, _ = cv2.Rodrigues(rvec)
    normal = -rotation[:, 2]  # from the board towards the camera is -z in the camera frame
    tilt = math.degrees(math.acos(float(np.clip(normal[2] / np.linalg.norm(normal), -1.0, 1.0))))
    tilt_bin = int(tilt // _TILT_BIN_DEG)
    if tilt_bin == 0:
        return 0
    azimuth = math.atan2(normal[1], normal[0]) % (2 * math.pi)
    return tilt_bin * _AZIMUTH_BINS + int(azimuth / (2 * math.pi) * _AZIMUTH_BINS) % _AZIMUTH_BINS


def calibrate_intrinsics(
    camera: str, size: tuple[int, int], board: Board, observations: dict[int, Detection], *, frames_tried: int,
    max_frames: int = 40, min_frames: int = 6, fix_k3: bool = True, reject_factor: float = 3.0,
    reject_floor_px: float = 0.5, source: str = "",
) -> Intrinsics:
    """Calibrate ``camera`` (image ``size`` (w, h)) from ``observations``, frame index -> detection.

    Up to ``max_frames`` frames are chosen for coverage and tilt; frames whose own RMS exceeds ``reject_factor`` times
    the median and ``reject_floor_px`` are dropped and the calibration redone. Raises :class:`CalibrationError` when
    fewer than ``min_frames`` frames remain.
    """
    where = f"camera {camera!r}" + (f" ({source})" if source else "")
    usable = {f: d for f, d in sorted(observations.items()) if len(d) >= MIN_CORNERS}
    if len(usable) < min_frames:
        raise CalibrationError(
            f"{where}: the intrinsics board ({board.describe()}) was found in {len(usable)} of {frames_tried} frames "
            f"tried; at least {min_frames} are needed. Check the board options (corners are inner corners, columns x "
            "rows), that the whole board is in view, in focus and well lit, and that this video is of this camera"
        )
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    frames = list(usable)
    # A first calibration, on at most 25 frames spread over the video, gives the board poses that tilts are binned by.
    first = frames if len(frames) <= 25 else [frames[i] for i in np.linspace(0, len(frames) - 1, 25).round().astype(int)]
    _, matrix0, distortions0, _, _, _ = _calibrate(size, board, [usable[f] for f in first], flags=flags)
    chosen = _choose_frames(size, board, usable, matrix0, distortions0, max_frames)
    rejected: list[Rejected] = []
    while True:
        detections = [usable[f] for f in chosen]
        rms, matrix, distortions, rvecs, tvecs, errors = _calibrate(size, board, detections, flags=flags)
        limit = max(reject_factor * float(np.median(errors)), reject_floor_px)
        bad = [k for k, error in enumerate(errors) if error > limit]
        if not bad or len(chosen) - len(bad) < min_frames:
            break
        for k in bad:
            rejected.append(Rejected(chosen[k], f"reprojection error {errors[k]:.2f} px, above {limit:.2f} px "
                                                f"(3x the median of the chosen frames)"))
        chosen = [f for k, f in enumerate(chosen) if k not in bad]
    if len(chosen) < min_frames:
        raise CalibrationError(f"{where}: only {len(chosen)} usable frames; at least {min_frames} are needed")
    cover = coverage(size, [d.pixels_uv for d in detections])
    if cover < 0.5:
        log.warning("%s: the board covered only %.0f %% of the image: the lens is poorly known near the edges; "
                       "move the board into the corners too", where, 100 * cover)
    log.info("%s: intrinsics from %d frames (of %d with the board), RMS %.3f px, coverage %.0f %%", where,
                len(chosen), len(usable), rms, 100 * cover)
    return Intrinsics(
        camera=camera, size=tuple(size), matrix=matrix, distortions=np.pad(distortions[:5], (0, 5 - len(distortions[:5]))),
        frames=tuple(chosen), detections=tuple(detections),
        camera_from_board=tuple((np.asarray(r, np.float64).ravel(), np.asarray(t, np.float64).ravel())
                                for r, t in zip(rvecs, tvecs)),
        rms_px=rms, per_frame_rms_px=tuple(errors), coverage=cover, frames_tried=frames_tried,
        frames_detected=len(observations), rejected=tuple(rejected),
    )


def _choose_frames(size, board: Board, usable: dict[int, Detection], matrix, distortions, max_frames: int) -> list[int]:
    """Greedy choice: each next frame adds the most new image cells and a new tilt bin; ties go to the earlier."""
    frames = list(usable)
    if len(frames) <= max_frames:
        return frames
    cells = {f: _cells(size, usable[f].pixels_uv) for f in frames}
    tilts = {}
    for f in frames:
        d = usable[f]
        ok, rvec, _ = cv2.solvePnP(board.points_in_board[d.ids], d.pixels_uv, matrix, distortions,
                                   flags=cv2.SOLVEPNP_IPPE)
        tilts[f] = _tilt_bin(rvec) if ok else -1
    chosen: list[int] = []
    covered: set[int] = set()
    cell_counts: dict[int, int] = {}
    bins: dict[int, int] = {}
    remaining = set(frames)
    while remaining and len(chosen) < max_frames:
        def gain(f: int) -> tuple[float, int]:
            new_cells = len(cells[f] - covered)
            rarity = sum(1.0 / (1 + cell_counts.get(c, 0)) for c in cells[f]) / max(len(cells[f]), 1)
            return (new_cells + 4.0 * (bins.get(tilts[f], 0) == 0) + rarity / (1 + bins.get(tilts[f], 0)), -f)
        best = max(remaining, key=gain)
        chosen.append(best)
        remaining.discard(best)
        covered |= cells[best]
        for c in cells[best]:
            cell_counts[c] = cell_counts.get(c, 0) + 1
        bins[tilts[best]] = bins.get(tilts[best], 0) + 1
    return sorted(chosen)
