"""Synthetic calibration takes: a board moved in front of each camera, then lying on the floor seen by all of them.

The board is ray-traced through the true camera model, lens distortion included: each pixel's ``ss x ss`` sub-pixel
rays (from :meth:`Camera.rays`) are intersected with the board's plane, the printed board is looked up there, and the
sub-pixels are averaged, which gives the anti-aliased edges a real lens and sensor give. The board is composited over
the camera's empty-studio image, then sensor noise and MJPG compression are added as in motion takes.

Take layout (what ``vhcap-calib TAKE`` reads)::

    TAKE/intrinsics/<camera>.avi   the intrinsics board held in front of that camera, one pose per frame
    TAKE/floor/<camera>.avi        the floor board lying on the floor; frame k of every video is the same moment
    TAKE/boards.toml               the two boards ([intrinsics], [floor]: kind, corners, square, ...)
    TAKE/true_rig.toml             the true cameras in the frame vhcap-calib calibrates to (see below)
    TAKE/truth.json                board poses, image size, which floor frames each camera was shown

The studio's own world has its origin at the centre of the capture volume; a calibration's world is the floor board
of its reference floor frame (frame 0 here): origin at the board's origin corner, z up. ``true_rig.toml`` is the
studio's rig expressed in that board frame, so a calibration compares with it directly; its metadata keeps
``studio_from_board`` (rotation as a Rodrigues vector, translation in metres) to go back to the studio frame.

The studio's floor has a small board painted on it (:data:`vhcap.synth.studio.BOARD`); calibration takes are
rendered with the floor tiled there instead, so that the only board in view is the one being calibrated with.
"""

from __future__ import annotations

import json
import logging
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import numpy.typing as npt
import tomli_w

from vhcap.calib import Camera, Rig, save_rig
from vhcap.calib.board import Board
from vhcap.formats.files import write_text_atomic
from vhcap.synth.render import Light, trace_room
from vhcap.synth.studio import (
    BOARD,
    ROOM_HALF_SIZE,
    ROOM_HEIGHT,
    sensor_image,
    studio_albedo,
    studio_rig,
    video_writer,
)

logger = logging.getLogger(__name__)

INTRINSICS_BOARD = Board("checkerboard", (9, 6), 0.06)
FLOOR_BOARD = Board("checkerboard", (7, 6), 0.2)


@dataclass(frozen=True)
class CalibrationTakeSettings:
    """Everything that decides a synthetic calibration take; the same settings give the same take."""

    size: tuple[int, int] = (320, 240)
    n_cameras: int = 4
    seed: int = 0
    intrinsic_frames: int = 36  # board poses in front of each camera
    floor_frames: int = 4  # board placements on the floor (frame 0 defines the world)
    intrinsics_board: Board = INTRINSICS_BOARD
    floor_board: Board = FLOOR_BOARD
    noise: float = 1.0
    fps: float = 10.0
    light: Light = field(default_factory=Light)
    #: Floor frames hidden from cameras, (frame, camera name) pairs: as if someone stood in the way. With
    #: ``chain=True`` the last camera does not see frame 0 and only the last camera and the one before it see a last
    #: extra frame, so its pose has to be chained through that frame.
    hidden: tuple[tuple[int, str], ...] = ()
    chain: bool = False
    supersampling: int = 0  # sub-pixel rays per pixel side; 0 picks 4 up to 400 px wide, else 3


# -- the board in the studio -------------------------------------------------------------------------------------------


def _albedo_without_painted_board(surface: int, points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    if surface == 0:
        bx, by, columns, rows, square = BOARD
        on_board = (
            (points[:, 0] > bx - square) & (points[:, 0] < bx + (columns + 1) * square)
            & (points[:, 1] > by - square) & (points[:, 1] < by + (rows + 1) * square)
        )
        points = points.copy()
        points[on_board, 0] += 1.8  # three floor tiles along: the same grout, no board
    return studio_albedo(surface, points)


@dataclass(frozen=True, eq=False)
class BoardView:
    """What one camera needs to draw boards: its sub-pixel rays and the empty studio it sees."""

    camera: Camera
    supersampling: int
    rays_in_world: npt.NDArray[np.float32]  # (H * ss, W * ss, 3), sub-pixel (R, C) in pixel (R // ss, C // ss)
    room: npt.NDArray[np.float32]  # (H, W, 3) BGR radiance

    @classmethod
    def of(cls, camera: Camera, light: Light, supersampling: int) -> BoardView:
        w, h = camera.size
        ss = supersampling
        v, u = np.mgrid[0 : h * ss, 0 : w * ss].astype(np.float64)
        pixels_uv = np.stack([(u + 0.5) / ss - 0.5, (v + 0.5) / ss - 0.5], axis=-1)
        rays = camera.rays(pixels_uv).astype(np.float32)
        room = trace_room(camera, ROOM_HALF_SIZE, ROOM_HEIGHT, _albedo_without_painted_board, light).empty_image()
        return cls(camera=camera, supersampling=ss, rays_in_world=rays, room=room)


def render_board(
    view: BoardView, board: Board, texture: npt.NDArray[np.float32], world_from_board: npt.NDArray[np.float64],
    light: Light,
) -> npt.NDArray[np.float32]:
    """The studio with ``board`` at ``world_from_board`` (4x4) as ``view.camera`` sees it, ``(H, W, 3)`` radiance.

    ``texture`` is ``board.image(n)``; the board is lit like the room (ambient plus the lamp at its centre).
    """
    rotation, origin = world_from_board[:3, :3], world_from_board[:3, 3]
    centre_in_board = rotation.T @ (view.camera.centre_in_world - origin)
    if centre_in_board[2] <= 0:
        return view.room.copy()  # seen from behind: the camera sees the board's back, which is not drawn
    rays_in_board = view.rays_in_world @ rotation.astype(np.float32)  # R^T d for each ray d
    with np.errstate(divide="ignore", invalid="ignore"):
        distance = np.float32(-centre_in_board[2]) / rays_in_board[..., 2]
    x = np.float32(centre_in_board[0]) + distance * rays_in_board[..., 0]
    y = np.float32(centre_in_board[1]) + distance * rays_in_board[..., 1]
    x_min, _, _, y_max = board.extent_in_board
    texels_per_metre = texture.shape[1] / ((board.squares[0] + 2) * board.square)
    map_x = (x - np.float32(x_min)) * np.float32(texels_per_metre) - np.float32(0.5)
    map_y = (np.float32(y_max) - y) * np.float32(texels_per_metre) - np.float32(0.5)
    behind = ~(distance > 0)
    map_x[behind] = -10.0
    map_y[behind] = -10.0
    layers = np.dstack([texture, np.ones_like(texture)])
    sampled = cv2.remap(layers, map_x, map_y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    w, h = view.camera.size
    albedo, alpha = np.moveaxis(cv2.resize(sampled, (w, h), interpolation=cv2.INTER_AREA), -1, 0)

    centre = origin + rotation @ np.array([np.mean(board.extent_in_board[:2]), np.mean(board.extent_in_board[2:]), 0])
    to_lamp = np.asarray(light.position) - centre
    distance2 = float(to_lamp @ to_lamp)
    # The board is held for the camera, not for the lamp: light it as if it faced the lamp at least half-way.
    cos = max(0.6, abs(float(rotation[:, 2] @ to_lamp)) / math.sqrt(distance2))
    # ...and no brighter than a white sheet lit at the reference distance: a saturated board is a badly exposed take.
    shade = min(light.ambient + light.intensity * cos * light.reference_distance**2 / distance2, 1.0)
    paper = np.array([0.97, 1.0, 1.0], np.float32) * np.float32(shade)  # a faintly warm white (BGR)
    return albedo[..., None] * paper + (1.0 - alpha[..., None]) * view.room


# -- board poses -------------------------------------------------------------------------------------------------------


def _rotation(axis: npt.ArrayLike, angle: float) -> npt.NDArray[np.float64]:
    vector = np.asarray(axis, np.float64)
    matrix, _ = cv2.Rodrigues(vector / np.linalg.norm(vector) * angle)
    return matrix


def _transform(rotation: npt.NDArray[np.float64], translation: npt.ArrayLike) -> npt.NDArray[np.float64]:
    out = np.eye(4)
    out[:3, :3], out[:3, 3] = rotation, translation
    return out


def world_from_camera(camera: Camera) -> npt.NDArray[np.float64]:
    return _transform(camera.R.T, camera.centre_in_world)


def _board_centre(board: Board) -> npt.NDArray[np.float64]:
    columns, rows = board.corners
    return np.array([(columns - 1) * board.square / 2, (rows - 1) * board.square / 2, 0.0])


def intrinsics_poses(camera: Camera, board: Board, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` poses (world_from_board, 4x4) of ``board`` held in front of ``camera``: the whole printed board in view,
    its centre spread over the image (a jittered grid), at varied distances and tilted up to ~50 degrees."""
    w, h = camera.size
    focal = camera.matrix[0, 0]
    columns, rows = board.squares
    board_size = max(columns, rows) * board.square
    grid_columns, grid_rows = 4, 3
    x_min, x_max, y_min, y_max = board.extent_in_board
    outline = np.array([[x_min, y_min, 0], [x_max, y_min, 0], [x_max, y_max, 0], [x_min, y_max, 0]])
    outline = np.concatenate([outline, board.points_in_board])
    poses: list[np.ndarray] = []
    attempts = 0
    while len(poses) < n:
        attempts += 1
        if attempts > 2000 * max(n, 1):
            raise RuntimeError(f"{camera.name}: could not place the intrinsics board in view; is it too large?")
        cell = len(poses) % (grid_columns * grid_rows)
        # The board spans 35-70 % of the image width; its centre goes to a jittered grid cell of where it fits.
        span = rng.uniform(0.35, 0.7)
        depth = focal * board_size / (span * w)
        half_u, half_v = 0.5 * span * w, 0.5 * span * w * rows / columns
        fraction_u = (cell % grid_columns + rng.uniform(0.0, 1.0)) / grid_columns
        fraction_v = (cell // grid_columns + rng.uniform(0.0, 1.0)) / grid_rows
        target_u = half_u + fraction_u * max(w - 2 * half_u, 0.0)
        target_v = half_v + fraction_v * max(h - 2 * half_v, 0.0)
        direction = camera.undistort([target_u, target_v])
        centre_in_camera = np.array([direction[0], direction[1], 1.0]) * depth
        tilt = math.radians(rng.uniform(10.0, 50.0))
        tilt_axis = rng.normal(size=3)
        tilt_axis[2] = 0.0
        spin = rng.uniform(-0.5, 0.5)
        # The board faces the camera (its z towards it, i.e. along -z of the camera), then tilted and spun.
        facing = np.diag([1.0, -1.0, -1.0])  # board x along camera x, board y up the image, board z at the camera
        camera_from_board_rotation = _rotation(tilt_axis, tilt) @ facing @ _rotation([0, 0, 1], spin)
        translation = centre_in_camera - camera_from_board_rotation @ _board_centre(board)
        points_in_camera = outline @ camera_from_board_rotation.T + translation
        if (points_in_camera[:, 2] < 0.2).any():
            continue
        projected = camera.project(points_in_camera @ camera.R + camera.centre_in_world)
        margin = 3.0
        if (projected < margin).any() or (projected[:, 0] > w - 1 - margin).any() or (projected[:, 1] > h - 1 - margin).any():
            continue
        camera_from_board = _transform(camera_from_board_rotation, translation)
        poses.append(world_from_camera(camera) @ camera_from_board)
    return poses


def floor_poses(board: Board, n: int, rng: np.random.Generator) -> list[np.ndarray]:
    """``n`` poses of ``board`` lying face up on the floor near the centre of the volume, each turned a little."""
    poses = []
    for k in range(n):
        yaw = math.radians(20.0 + (0 if k == 0 else rng.uniform(-35.0, 35.0)))
        centre = np.array([0.05, 0.1, 0.0]) if k == 0 else np.array([*rng.uniform(-0.35, 0.35, size=2), 0.0])
        rotation = _rotation([0, 0, 1], yaw)
        poses.append(_transform(rotation, centre - rotation @ _board_centre(board)))
    return poses


def _chain_pose(board: Board, rig: Rig) -> np.ndarray:
    """The board lying on the floor between the last two cameras, off the middle."""
    a, b = rig.cameras[-2].centre_in_world, rig.cameras[-1].centre_in_world
    middle = 0.5 * (a + b)
    centre = np.array([0.35 * middle[0], 0.35 * middle[1], 0.0])
    rotation = _rotation([0, 0, 1], math.radians(-30.0))
    return _transform(rotation, centre - rotation @ _board_centre(board))


def _in_view(camera: Camera, board: Board, world_from_board: np.ndarray) -> bool:
    points_in_world = board.points_in_board @ world_from_board[:3, :3].T + world_from_board[:3, 3]
    uv = camera.project(points_in_world)
    w, h = camera.size
    return bool((camera.depth(points_in_world) > 0).all() and (uv >= 2).all() and (uv[:, 0] < w - 3).all()
                and (uv[:, 1] < h - 3).all())


# -- the take ----------------------------------------------------------------------------------------------------------


def _invert(transform: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    return _transform(transform[:3, :3].T, -transform[:3, :3].T @ transform[:3, 3])


def rig_in_board_frame(rig: Rig, studio_from_board: npt.NDArray[np.float64]) -> Rig:
    """``rig`` (world = the studio) with its world moved to the board frame ``studio_from_board`` (4x4)."""
    cameras = []
    for camera in rig.cameras:
        camera_from_board = _invert(world_from_camera(camera)) @ studio_from_board
        rotation, _ = cv2.Rodrigues(camera_from_board[:3, :3])
        cameras.append(Camera(camera.name, camera.size, camera.matrix, camera.distortions, rotation.ravel(),
                              camera_from_board[:3, 3]))
    return Rig(cameras=tuple(cameras), metadata=dict(rig.metadata))


def _board_toml(board: Board) -> dict[str, Any]:
    """A board's table of ``boards.toml``, as vhcap-calib reads it."""
    table: dict[str, Any] = {"kind": board.kind, "corners": [int(board.corners[0]), int(board.corners[1])],
                             "square": float(board.square)}
    if board.kind == "charuco":
        table |= {"marker": float(board.marker), "dictionary": str(board.dictionary)}
    return table


def make_calibration_take(
    out_dir: str | Path, settings: CalibrationTakeSettings = CalibrationTakeSettings(), *,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Render a calibration take folder (layout in the module docstring) and return its path."""
    out = Path(out_dir)
    w, h = settings.size
    if w < 32 or h < 24 or w % 8:
        raise ValueError(f"image size {w}x{h}: need width >= 32 and a multiple of 8, height >= 24")
    if settings.intrinsic_frames < 1 or settings.floor_frames < 1:
        raise ValueError("a calibration take needs at least one intrinsics frame and one floor frame")
    t0 = time.perf_counter()
    rig = studio_rig(settings.size, settings.n_cameras)
    names = list(rig.names)
    unknown = sorted({name for _, name in settings.hidden} - set(names))
    if unknown:
        raise ValueError(f"hidden: no camera named {unknown} in the studio; cameras: {names}")
    rng = np.random.default_rng(settings.seed)
    ss = settings.supersampling or (4 if w <= 400 else 3)
    pixels_per_square = 48

    floor = floor_poses(settings.floor_board, settings.floor_frames, rng)
    hidden = set(settings.hidden)
    if settings.chain:
        hidden.add((0, names[-1]))
        floor.append(_chain_pose(settings.floor_board, rig))
        hidden.update((len(floor) - 1, name) for name in names[:-2])
    shown = {name: [k for k in range(len(floor)) if (k, name) not in hidden] for name in names}
    for camera in rig.cameras:
        for k in shown[camera.name]:
            if not _in_view(camera, settings.floor_board, floor[k]):
                logger.warning("%s: floor frame %d: the floor board is not wholly in view", camera.name, k)

    (out / "intrinsics").mkdir(parents=True, exist_ok=True)
    (out / "floor").mkdir(parents=True, exist_ok=True)
    textures = {
        "intrinsics": settings.intrinsics_board.image(pixels_per_square),
        "floor": settings.floor_board.image(pixels_per_square),
    }
    intrinsic_poses: dict[str, list[list[list[float]]]] = {}
    total = len(rig.cameras) * (settings.intrinsic_frames + len(floor))
    done = 0
    for camera in rig.cameras:
        view = BoardView.of(camera, settings.light, ss)
        poses = intrinsics_poses(camera, settings.intrinsics_board, settings.intrinsic_frames, rng)
        intrinsic_poses[camera.name] = [pose.tolist() for pose in poses]
        writer = video_writer(out / "intrinsics" / f"{camera.name}.avi", settings.fps, settings.size)
        try:
            for pose in poses:
                image = render_board(view, settings.intrinsics_board, textures["intrinsics"], pose, settings.light)
                writer.write(sensor_image(image, 1.0, settings.noise, rng))
                done += 1
                if progress is not None:
                    progress(done, total)
        finally:
            writer.release()
        writer = video_writer(out / "floor" / f"{camera.name}.avi", settings.fps, settings.size)
        try:
            for k, pose in enumerate(floor):
                if k in shown[camera.name]:
                    image = render_board(view, settings.floor_board, textures["floor"], pose, settings.light)
                else:
                    image = view.room
                writer.write(sensor_image(image, 1.0, settings.noise, rng))
                done += 1
                if progress is not None:
                    progress(done, total)
        finally:
            writer.release()

    studio_from_board = floor[0]
    rotation, _ = cv2.Rodrigues(studio_from_board[:3, :3])
    true_rig = rig_in_board_frame(rig, studio_from_board)
    save_rig(true_rig, out / "true_rig.toml", metadata={
        "source": "vhcap synthetic studio, calibration take",
        "world": "the floor board of floor frame 0 (origin at its origin corner, z up)",
        "studio_from_board": {"rotation": rotation.ravel().tolist(), "translation": studio_from_board[:3, 3].tolist()},
    })
    boards = {"intrinsics": _board_toml(settings.intrinsics_board), "floor": _board_toml(settings.floor_board)}
    write_text_atomic(out / "boards.toml", tomli_w.dumps(boards))
    settings_dict = asdict(settings)
    truth = {
        "version": 1,
        "image_size": [w, h],
        "settings": settings_dict,
        "studio_from_floor_board": [pose.tolist() for pose in floor],
        "floor_frames_shown": shown,
        "studio_from_intrinsics_board": intrinsic_poses,
    }
    write_text_atomic(out / "truth.json", json.dumps(truth, indent=1, default=str) + "\n")
    logger.info("rendered a calibration take of %d cameras at %dx%d in %.1f s", len(names), w, h,
                time.perf_counter() - t0)
    return out
