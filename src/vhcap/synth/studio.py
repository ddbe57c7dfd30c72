"""The synthetic capture studio: room, cameras, lamp, and the take writer.

World frame: metres, z up, floor at z = 0, the capture volume centred on the origin. The person faces the two front
cameras (at y ~ -4 m); two side cameras look in from x ~ -3.7 m and x ~ +3.9 m, not exactly symmetric. A calibration
board lies on the floor beside the person, and the room's walls are papered with posters so that the background has
structure, as a real studio's does.
"""

from __future__ import annotations

import json
import logging
import os
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
import numpy.typing as npt

from vhcap import CAMERA_FPS, JOINT_NAMES, PART_NAMES
from vhcap.calib import Camera, Rig, save_rig
from vhcap.formats import take as take_io
from vhcap.synth import motions
from vhcap.synth.body import POINT_NAMES, BodyShape, dress
from vhcap.synth.render import (
    LABEL_CLOTHES,
    LABEL_SHADOW,
    LABEL_SKIN0,
    Light,
    RoomView,
    render_body,
    trace_room,
)

log = logging.getLogger(__name__)

ROOM_HALF_SIZE = (4.5, 4.5)
ROOM_HEIGHT = 3.2
#: Board squares on the floor: x0, y0, columns, rows, square (m); a white margin of one half square around it.
BOARD = (0.35, 0.25, 9, 7, 0.1)

# (name, eye, target, horizontal fov deg, distortions k1 k2 p1 p2 k3, principal offset as a fraction of width)
_CAMERAS = (
    ("cam_0", (-0.35, -4.00, 1.60), (-0.02, 0.0, 0.95), 60.0, (-0.080, 0.012, 0.0006, -0.0004, 0.0), (0.006, -0.004)),
    ("cam_1", (0.36, -4.05, 1.66), (0.03, 0.0, 0.92), 59.0, (-0.072, 0.010, -0.0005, 0.0003, 0.0), (-0.005, 0.003)),
    ("cam_2", (-3.70, 0.45, 1.90), (0.0, 0.08, 0.90), 61.0, (-0.090, 0.015, 0.0004, 0.0005, 0.0), (0.004, 0.005)),
    ("cam_3", (3.90, -0.70, 2.10), (0.0, -0.05, 0.85), 60.5, (-0.065, 0.008, -0.0003, -0.0006, 0.0), (-0.003, -0.006)),
)


def studio_rig(size: tuple[int, int] = (320, 240), n_cameras: int = 4) -> Rig:
    """The studio's cameras at image ``size`` (width, height): the truth rig of every synthetic take."""
    if not 2 <= n_cameras <= len(_CAMERAS):
        raise ValueError(f"the studio has 2 to {len(_CAMERAS)} cameras, asked for {n_cameras}")
    cams = []
    for name, eye, target, fov, dist, offset in _CAMERAS[:n_cameras]:
        cams.append(Camera.look_at(
            name, size, fov_deg=fov, eye=eye, target=target, distortions=dist,
            principal_offset=(offset[0] * size[0], offset[1] * size[0]),
        ))
    return Rig(cameras=tuple(cams), metadata={"source": "vhcap synthetic studio", "units": "m"})


# --- textures --------------------------------------------------------------------------------------------------------

_TEXTURE_RNG = np.random.default_rng(20020612)  # the studio's paint: fixed, so every take shares one background
_WAVES = _TEXTURE_RNG.uniform(size=(16, 4))


def _smooth_noise(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Cheap smooth noise in -1..1: a sum of plane waves of random directions and wavelengths 3 cm .. 1 m."""
    total = np.zeros_like(x)
    for i, (a, f, th, ph) in enumerate(_WAVES):
        freq = 2 * np.pi / (0.03 + 0.97 * f**2)
        total += (0.5 + a) * np.sin(freq * (x * np.cos(6.28 * th) + y * np.sin(6.28 * th)) + 6.28 * ph)
    return total / 6.0


def _grain(x: npt.NDArray[np.float64], y: npt.NDArray[np.float64], cell: float) -> npt.NDArray[np.float64]:
    """Per-cell hash noise in 0..1 (speckle of concrete, paper)."""
    i, j = np.floor(x / cell), np.floor(y / cell)
    return np.modf(np.abs(np.sin(i * 12.9898 + j * 78.233) * 43758.5453))[0]


_POSTERS = {  # surface -> list of (u0, u1, z0, z1, BGR), u along the wall
    2: [(-2.5, -1.2, 1.0, 2.2, (0.25, 0.55, 0.80)), (0.8, 2.6, 0.9, 1.9, (0.55, 0.25, 0.30)),
        (-0.6, 0.3, 0.0, 2.05, (0.22, 0.33, 0.45))],
    3: [(-1.8, -0.4, 1.1, 2.0, (0.30, 0.70, 0.35)), (1.0, 1.8, 0.0, 2.05, (0.20, 0.30, 0.42)),
        (2.2, 3.5, 0.8, 1.6, (0.75, 0.70, 0.30))],
    4: [(-2.0, -0.5, 1.2, 2.1, (0.60, 0.60, 0.25)), (1.5, 3.0, 0.9, 1.8, (0.35, 0.25, 0.65))],
    5: [(-3.0, -1.6, 1.0, 2.1, (0.80, 0.50, 0.20)), (-0.7, 0.7, 1.3, 2.4, (0.30, 0.45, 0.75)),
        (1.8, 2.9, 0.0, 2.1, (0.25, 0.35, 0.50)), (3.2, 4.0, 0.9, 1.7, (0.45, 0.75, 0.70))],
}
_WALL_BASE = {2: (0.62, 0.70, 0.70), 3: (0.66, 0.66, 0.60), 4: (0.58, 0.62, 0.66), 5: (0.72, 0.72, 0.68)}


def studio_albedo(surface: int, points: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Texture of the room (BGR albedo 0..1) at ``points`` (N, 3) on ``surface`` (see :func:`trace_room`)."""
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    if surface == 0:  # floor: grey tiles, grout lines every 0.6 m, the calibration board
        base = np.array([0.50, 0.54, 0.57]) * (1.0 + 0.07 * _smooth_noise(x, y) + 0.06 * (_grain(x, y, 0.01) - 0.5))[:, None]
        grout = (np.abs(np.mod(x + 0.3, 0.6) - 0.3) > 0.292) | (np.abs(np.mod(y + 0.3, 0.6) - 0.3) > 0.292)
        base[grout] *= 0.75
        bx, by, ncol, nrow, sq = BOARD
        margin = 0.5 * sq
        on_board = (x > bx - margin) & (x < bx + ncol * sq + margin) & (y > by - margin) & (y < by + nrow * sq + margin)
        base[on_board] = 0.88
        inner = (x >= bx) & (x < bx + ncol * sq) & (y >= by) & (y < by + nrow * sq)
        black = inner & ((np.floor((x - bx) / sq) + np.floor((y - by) / sq)) % 2 == 0)
        base[black] = 0.07
        return base
    if surface == 1:
        return np.tile([0.80, 0.80, 0.80], (len(points), 1)) * (1.0 + 0.03 * _smooth_noise(x, y))[:, None]
    u = y if surface in (2, 3) else x
    base = np.tile(np.array(_WALL_BASE[surface]), (len(points), 1))
    base *= (1.0 + 0.04 * _smooth_noise(u, z) + 0.05 * (_grain(u, z, 0.02) - 0.5))[:, None]
    for u0, u1, z0, z1, colour in _POSTERS[surface]:
        sel = (u > u0) & (u < u1) & (z > z0) & (z < z1)
        stripes = 0.85 + 0.15 * np.sin(40.0 * (u[sel] - u0) + 25.0 * z[sel])
        base[sel] = np.array(colour) * stripes[:, None]
    base[z < 0.12] = (0.20, 0.20, 0.22)  # skirting board
    return base


def trace_studio(rig: Rig, light: Light) -> list[RoomView]:
    """The empty studio as each camera of ``rig`` sees it."""
    return [trace_room(cam, ROOM_HALF_SIZE, ROOM_HEIGHT, studio_albedo, light) for cam in rig.cameras]


# --- takes -----------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TakeSettings:
    """Everything that decides a synthetic take; the same settings (and seed) give the same take, byte for byte."""

    motion: str = "mix"  # a built-in motion name or a .bvh path
    size: tuple[int, int] = (320, 240)
    fps: float = CAMERA_FPS
    frames: int | None = None  # motion frames after the init pose (default: the clip's length, 9 s for built-ins)
    n_cameras: int = 4
    seed: int = 0
    init_seconds: float = 1.0
    background_frames: int = 40
    noise: float = 1.0  # sensor noise scale (1 = a decent webcam in good light)
    exposure_drift: float = 0.0  # relative gain change over the take (auto-exposure creep), e.g. 0.05
    light: Light = field(default_factory=Light)
    bvh_unit: str | None = None


def take_poses(settings: TakeSettings, shape: BodyShape) -> tuple[npt.NDArray[np.float64], int]:
    """Poses of the whole take (init pose, blend, motion) and the number of init frames."""
    if settings.motion in motions.BUILTIN_MOTIONS:
        n = settings.frames if settings.frames is not None else int(round(9.0 * settings.fps))
        motion = motions.procedural_motion(settings.motion, settings.fps, n, shape)
    else:
        path = Path(settings.motion)
        if not path.is_file():
            raise ValueError(
                f"motion {settings.motion!r} is neither a built-in ({', '.join(motions.BUILTIN_MOTIONS)}) nor a file"
            )
        motion = motions.motion_from_bvh(path, settings.fps, shape, unit=settings.bvh_unit, n_frames=settings.frames)
    return motions.with_init(motion, settings.fps, shape, init_seconds=settings.init_seconds)


def sensor_image(radiance: npt.NDArray[np.float32], gain: float, noise: float, rng: np.random.Generator) -> np.ndarray:
    """Linear sensor: radiance 0..1 to 8-bit with shot and read noise."""
    dn = radiance * (255.0 * gain)
    if noise > 0:
        sigma = noise * np.sqrt(1.0 + 0.015 * dn)
        dn = dn + sigma * rng.standard_normal(dn.shape, dtype=np.float32)
    return np.clip(dn + 0.5, 0, 255).astype(np.uint8)


def video_writer(path: Path, fps: float, size: tuple[int, int]) -> cv2.VideoWriter:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), float(fps), size)
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot open an MJPG video writer here")
    return writer


def make_take(
    out_dir: str | Path, settings: TakeSettings = TakeSettings(), *, shape: BodyShape = BodyShape(),
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Render a take folder (see :mod:`vhcap.formats.take` for its layout) and return its path."""
    out = Path(out_dir)
    w, h = settings.size
    if w < 32 or h < 24 or w % 8:
        raise ValueError(f"image size {w}x{h}: need width >= 32 and a multiple of 8, height >= 24")
    if settings.fps <= 0:
        raise ValueError(f"fps must be positive, got {settings.fps}")
    if settings.background_frames < 1:
        raise ValueError("background_frames must be at least 1")
    t0 = time.perf_counter()
    rig = studio_rig(settings.size, settings.n_cameras)
    poses, n_init = take_poses(settings, shape)
    views = trace_studio(rig, settings.light)
    n_frames, n_cams = len(poses), len(rig.cameras)
    rng = np.random.default_rng(settings.seed)

    (out / "videos").mkdir(parents=True, exist_ok=True)
    (out / "background").mkdir(parents=True, exist_ok=True)
    save_rig(rig, out / "rig.toml")

    for cam, view in zip(rig.cameras, views):
        empty = view.empty_image()
        writer = video_writer(out / "background" / f"{cam.name}.avi", settings.fps, settings.size)
        for _ in range(settings.background_frames):
            writer.write(sensor_image(empty, 1.0, settings.noise, rng))
        writer.release()

    silhouettes = np.zeros((n_frames, n_cams, h, w // 8), np.uint8)
    shadows = np.zeros_like(silhouettes)
    part_masks = np.zeros((n_frames, n_cams, len(PART_NAMES), h, w // 8), np.uint8)
    prims0 = dress(poses[0], shape)
    capsules = np.zeros((n_frames,) + prims0.capsules.shape)
    ellipsoids = np.zeros((n_frames,) + prims0.ellipsoids.shape)
    part_centres = np.zeros((n_frames, len(PART_NAMES), 3))
    image = np.zeros((h, w, 3), np.float32)
    label = np.zeros((h, w), np.uint8)
    writers = [video_writer(out / "videos" / f"{cam.name}.avi", settings.fps, settings.size) for cam in rig.cameras]
    try:
        for f in range(n_frames):
            prims = dress(poses[f], shape)
            capsules[f], ellipsoids[f], part_centres[f] = prims.capsules, prims.ellipsoids, prims.part_centres
            gain = 1.0 + settings.exposure_drift * f / max(n_frames - 1, 1)
            for c, view in enumerate(views):
                render_body(
                    view, prims.capsules, prims.capsule_albedo, prims.capsule_part, prims.ellipsoids,
                    prims.ellipsoid_albedo, prims.ellipsoid_part, settings.light, out_image=image, out_label=label,
                )
                writers[c].write(sensor_image(image, gain, settings.noise, rng))
                silhouettes[f, c] = np.packbits(label >= LABEL_CLOTHES, axis=-1)
                shadows[f, c] = np.packbits(label == LABEL_SHADOW, axis=-1)
                for k in range(len(PART_NAMES)):
                    part_masks[f, c, k] = np.packbits(label == LABEL_SKIN0 + k, axis=-1)
            if progress is not None:
                progress(f + 1, n_frames)
    finally:
        for wr in writers:
            wr.release()

    take_io.write_truth(
        out / "truth.npz",
        joints=poses[:, : len(JOINT_NAMES)], joint_names=np.array(JOINT_NAMES), fps=np.float64(settings.fps),
        init_frames=np.int64(n_init), camera_names=np.array(rig.names), image_size=np.array(settings.size),
        silhouettes=silhouettes, part_masks=part_masks, part_names=np.array(PART_NAMES), part_centres=part_centres,
        shadows=shadows, capsules=capsules, capsule_part=prims0.capsule_part, ellipsoids=ellipsoids,
        ellipsoid_part=prims0.ellipsoid_part, points=poses, point_names=np.array(POINT_NAMES),
        settings=np.array(json.dumps(settings_dict(settings))), body_shape=np.array(json.dumps(asdict(shape))),
        background_frames=np.int64(settings.background_frames),
    )
    log.info("rendered %d frames x %d cameras at %dx%d in %.1f s", n_frames, n_cams, w, h, time.perf_counter() - t0)
    return out


def settings_dict(settings: TakeSettings) -> dict:
    d = asdict(settings)
    d["size"] = list(settings.size)
    return d


def studio_version() -> str:
    """A hash of the code a motion take is made of: a take cached under an older studio is not reused."""
    import hashlib

    h = hashlib.sha256()
    for name in ("body.py", "motions.py", "render.py", "studio.py"):
        h.update((Path(__file__).parent / name).read_bytes())
    return h.hexdigest()[:12]


def user_cache() -> Path:
    """Where rendered takes are kept by default: ``$VHCAP_CACHE/takes``, else ``~/.cache/vhcap/takes``."""
    return Path(os.environ.get("VHCAP_CACHE", Path.home() / ".cache" / "vhcap")) / "takes"


def cached_take(settings: TakeSettings, directory: str | Path | None = None) -> Path:
    """Render a take into ``directory`` (default :func:`user_cache`) once and reuse it, keyed by ``settings`` and
    :func:`studio_version`.

    The take is rendered beside its final name and renamed when whole, so an interrupted render is never reused.
    """
    import hashlib
    import shutil

    key = hashlib.sha256(json.dumps(asdict(settings), sort_keys=True, default=str).encode()).hexdigest()[:12]
    out = Path(directory if directory is not None else user_cache()) / f"{settings.motion.replace('/', '_')}-{settings.size[0]}x{settings.size[1]}-" \
                            f"{studio_version()}-{key}"
    if not (out / "truth.npz").is_file():
        tmp = out.with_name(out.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        make_take(tmp, settings)
        shutil.rmtree(out, ignore_errors=True)
        tmp.rename(out)
    return out
