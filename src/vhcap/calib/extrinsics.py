"""Extrinsics from the board lying on the floor: each camera's pose from the board it sees, chained where needed.

The world is the board of the reference floor frame: origin at its origin corner, x and y along it, z up (see
:mod:`vhcap.calib.board`). A camera that sees that board gets its pose from it directly (a planar PnP); a camera that
does not is reached through another frame in which it and an already placed camera both see the board (wherever
the board was then): the board's pose in the world follows from the placed camera, and the new camera's from the
board. The poses found here are only starting points for the bundle adjustment.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

from vhcap.calib.board import Board, Detection
from vhcap.calib.errors import CalibrationError

log = logging.getLogger(__name__)

Transform = npt.NDArray[np.float64]  # (4, 4), rigid, "a_from_b" maps points in b to points in a


def transform(rotation: npt.ArrayLike, translation: npt.ArrayLike) -> Transform:
    """A 4x4 rigid transform from a 3x3 rotation matrix or a Rodrigues vector, and a translation."""
    rotation = np.asarray(rotation, np.float64)
    if rotation.size == 3:
        rotation, _ = cv2.Rodrigues(rotation.reshape(3))
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, np.asarray(translation, np.float64).reshape(3)
    return out


def invert(a_from_b: Transform) -> Transform:
    return transform(a_from_b[:3, :3].T, -a_from_b[:3, :3].T @ a_from_b[:3, 3])


@dataclass(frozen=True, eq=False)
class FloorView:
    """One camera's view of the board in one floor frame: the detection and the board's pose from PnP."""

    camera: str
    frame: int
    detection: Detection
    camera_from_board: Transform
    rms_px: float


def board_pose(board: Board, detection: Detection, matrix, distortions) -> tuple[Transform, float]:
    """camera_from_board (4x4) of a detection by planar PnP (IPPE, then Levenberg-Marquardt) and its RMS in px."""
    object_points = board.points_in_board[detection.ids]
    ok, rvec, tvec = cv2.solvePnP(object_points, detection.pixels_uv, matrix, distortions, flags=cv2.SOLVEPNP_IPPE)
    if not ok:
        return np.eye(4), float("inf")
    rvec, tvec = cv2.solvePnPRefineLM(object_points, detection.pixels_uv, matrix, distortions, rvec, tvec)
    projected, _ = cv2.projectPoints(object_points, rvec, tvec, matrix, distortions)
    rms = float(np.sqrt(np.mean(np.sum((projected.reshape(-1, 2) - detection.pixels_uv) ** 2, axis=1))))
    return transform(rvec, tvec), rms


def reference_frame(views: dict[str, dict[int, FloorView]]) -> int:
    """The floor frame seen by the most cameras (the earliest of those): the world is its board."""
    counts: dict[int, int] = {}
    for per_frame in views.values():
        for frame in per_frame:
            counts[frame] = counts.get(frame, 0) + 1
    if not counts:
        raise CalibrationError("no camera found the floor board in any floor frame")
    return min(counts, key=lambda frame: (-counts[frame], frame))


def chain_poses(
    views: dict[str, dict[int, FloorView]], reference: int, cameras: list[str], *, frames_tried: dict[str, int],
) -> tuple[dict[str, Transform], dict[int, Transform], dict[str, str]]:
    """Initial poses: camera_from_world per camera, world_from_board per floor frame, and how each camera was placed.

    Raises :class:`CalibrationError` naming the cameras that never see the floor board, or that see it only in frames
    that no placed camera shares.
    """
    never = [name for name in cameras if not views.get(name)]
    if never:
        details = ", ".join(f"{name} ({frames_tried.get(name, 0)} frames tried)" for name in never)
        raise CalibrationError(
            f"the floor board was never found by {details}: check that the camera sees the board lying on the floor "
            "(not cut off by the image edge, not hidden, not too small: squares need ~4 px or more), and that its "
            "floor video belongs to it"
        )
    camera_from_world: dict[str, Transform] = {}
    world_from_board: dict[int, Transform] = {reference: np.eye(4)}
    how: dict[str, str] = {}
    for name in cameras:
        if reference in views[name]:
            camera_from_world[name] = views[name][reference].camera_from_board
            how[name] = f"sees the floor board in the reference frame {reference}"
    changed = True
    while changed and len(camera_from_world) < len(cameras):
        changed = False
        # Boards seen by a placed camera get a world pose (from the camera whose view fits best)...
        for name in sorted(camera_from_world):
            for frame, view in sorted(views[name].items()):
                if frame not in world_from_board:
                    world_from_board[frame] = invert(camera_from_world[name]) @ view.camera_from_board
        # ...and a camera that sees one of those boards is placed by it.
        for name in cameras:
            if name in camera_from_world:
                continue
            shared = [frame for frame in sorted(views[name]) if frame in world_from_board]
            if shared:
                frame = min(shared, key=lambda f: views[name][f].rms_px)
                camera_from_world[name] = views[name][frame].camera_from_board @ invert(world_from_board[frame])
                how[name] = f"chained through floor frame {frame}"
                log.info("%s: does not see the reference floor board; placed through frame %d", name, frame)
                changed = True
    missing = [name for name in cameras if name not in camera_from_world]
    if missing:
        placed = sorted(camera_from_world)
        details = "; ".join(f"{name} sees it in frames {sorted(views[name])}" for name in missing)
        raise CalibrationError(
            f"cannot place {', '.join(missing)} in the world: {details}, but no camera already placed ({placed}) "
            "sees the board in any of those frames. Record frames where each such camera and a placed one both see "
            "the board (it may be anywhere for those)"
        )
    for name in sorted(camera_from_world):
        for frame, view in sorted(views[name].items()):
            if frame not in world_from_board:
                world_from_board[frame] = invert(camera_from_world[name]) @ view.camera_from_board
    return camera_from_world, world_from_board, how
