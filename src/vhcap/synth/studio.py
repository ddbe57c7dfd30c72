"""The synthetic capture studio: room, cameras, lamps, floors, the camera model, and the take writer.

World frame: metres, z up, floor at z = 0, the capture volume centred on the origin. The person faces the two front
cameras (at y ~ -4 m); two side cameras look in from x ~ -3.7 m and x ~ +3.9 m, not exactly symmetric. A calibration
board lies on the floor beside the person, and the room's walls are papered with posters so that the background has
structure, as a real studio's does.

What the person wears, the lighting, the floor and the camera model come from the take's
:class:`~vhcap.synth.appearance.Appearance`, and the person's size and proportions from its body
(:mod:`vhcap.synth.bodies`); the defaults are the studio as it always was, pixel for pixel.
"""

from __future__ import annotations

import functools
import json
import logging
import math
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
from vhcap.synth import bodies, motions
from vhcap.synth.appearance import (
    CLOTH_BGR,
    HAIR_BGR,
    SKIN_TONES,
    Appearance,
    CameraModel,
    Look,
)
from vhcap.synth.body import POINT_NAMES, BodyShape, Clothing, dress
from vhcap.synth.render import (
    LABEL_CLOTHES,
    LABEL_SHADOW,
    LABEL_SKIN0,
    STRIPE_PERIOD,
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
    # Four more for studios of up to eight (a back pair and two high corners), for scaling with cameras; the first
    # four are every take's unless a take asks for more.
    ("cam_4", (0.40, 4.00, 1.65), (0.02, 0.0, 0.93), 60.0, (-0.078, 0.011, 0.0004, -0.0002, 0.0), (0.004, 0.003)),
    ("cam_5", (-0.30, 4.05, 1.70), (-0.03, 0.0, 0.90), 59.5, (-0.070, 0.009, -0.0004, 0.0004, 0.0), (-0.004, -0.002)),
    ("cam_6", (-3.00, -3.00, 2.50), (0.0, 0.0, 0.85), 62.0, (-0.085, 0.013, 0.0003, 0.0003, 0.0), (0.003, -0.004)),
    ("cam_7", (3.00, 3.00, 2.50), (0.0, 0.0, 0.85), 61.5, (-0.068, 0.009, -0.0002, -0.0005, 0.0), (-0.002, 0.004)),
)


def _ring(n: int, radius: float, first_deg: float, heights: tuple[float, ...]) -> tuple:
    """``n`` cameras evenly round the person at ``radius`` from the first one's bearing (degrees from +x, counter-
    clockwise), at heights cycling through ``heights``, each aimed at the body's middle; lenses as the studio's."""
    out = []
    for i in range(n):
        a = math.radians(first_deg + 360.0 * i / n)
        _, _, _, fov, dist, offset = _CAMERAS[i % len(_CAMERAS)]
        eye = (round(radius * math.cos(a), 3), round(radius * math.sin(a), 3), heights[i % len(heights)])
        out.append((f"cam_{i}", eye, (0.0, 0.0, 0.9), fov, dist, offset))
    return tuple(out)


#: Other camera layouts the studio renders (issue 16: the init pose and the tracking must not depend on a front pair
#: that faces the person). The person faces -y in the init pose; cam_0 and cam_1 are the front pair in every layout.
#: ``corners``: four cameras high in the room's corners, every view diagonal (the init pose's feet overlap there);
#: ``ring6``: six cameras evenly round the person, the front pair 30 degrees to either side of the person's front.
LAYOUTS: dict[str, tuple] = {
    "studio": _CAMERAS,
    "corners": (
        ("cam_0", (-3.20, -3.25, 2.30), (0.0, 0.0, 0.90), 60.0, _CAMERAS[0][4], _CAMERAS[0][5]),
        ("cam_1", (3.25, -3.20, 2.35), (0.0, 0.0, 0.90), 59.0, _CAMERAS[1][4], _CAMERAS[1][5]),
        ("cam_2", (-3.20, 3.20, 2.25), (0.0, 0.0, 0.90), 61.0, _CAMERAS[2][4], _CAMERAS[2][5]),
        ("cam_3", (3.20, 3.25, 2.40), (0.0, 0.0, 0.90), 60.5, _CAMERAS[3][4], _CAMERAS[3][5]),
    ),
    "ring6": _ring(6, 4.0, -120.0, (1.7, 1.8, 2.0, 2.2, 2.0, 1.8)),
}
#: The layouts' standard camera counts (a take may ask for 2 up to all of the layout's cameras: the studio has 8).
LAYOUT_CAMERAS = {"studio": 4, "corners": 4, "ring6": 6}


def check_layout(layout: str, n_cameras: int) -> None:
    """A ValueError unless ``layout`` is a :data:`LAYOUTS` name with at least ``n_cameras`` (>= 2) cameras."""
    if layout not in LAYOUTS:
        raise ValueError(f"unknown camera layout {layout!r}; choose from {', '.join(LAYOUTS)}")
    if not 2 <= n_cameras <= len(LAYOUTS[layout]):
        raise ValueError(f"the studio's {layout!r} layout has 2 to {len(LAYOUTS[layout])} cameras, asked for "
                         f"{n_cameras}")


def studio_rig(size: tuple[int, int] = (320, 240), n_cameras: int = 4, layout: str = "studio") -> Rig:
    """The studio's cameras at image ``size`` (width, height): the truth rig of every synthetic take. ``layout``: a
    :data:`LAYOUTS` name (the first ``n_cameras`` of its cameras)."""
    check_layout(layout, n_cameras)
    cams = []
    for name, eye, target, fov, dist, offset in LAYOUTS[layout][:n_cameras]:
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
#: Base paint of the four walls (surfaces 2..5), BGR albedo, before noise and posters.
WALL_BASE = {2: (0.62, 0.70, 0.70), 3: (0.66, 0.66, 0.60), 4: (0.58, 0.62, 0.66), 5: (0.72, 0.72, 0.68)}


def _floor_albedo(floor: str, x: npt.NDArray[np.float64], y: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The floor covering without the board, ``(N, 3)`` BGR albedo."""
    if floor == "tiles":  # grey tiles, grout lines every 0.6 m
        base = np.array([0.50, 0.54, 0.57]) * (1.0 + 0.07 * _smooth_noise(x, y) + 0.06 * (_grain(x, y, 0.01) - 0.5))[:, None]
        grout = (np.abs(np.mod(x + 0.3, 0.6) - 0.3) > 0.292) | (np.abs(np.mod(y + 0.3, 0.6) - 0.3) > 0.292)
        base[grout] *= 0.75
        return base
    if floor == "green":  # a green carpet: fine pile speckle, faint large-scale wear, no lines
        pile = 0.14 * (_grain(x, y, 0.004) - 0.5) + 0.08 * (_grain(x + 0.37, y, 0.011) - 0.5)
        return np.array([0.16, 0.36, 0.19]) * (1.0 + 0.05 * _smooth_noise(x, y) + pile)[:, None]
    if floor == "wood":  # planks 0.14 m wide along x, each its own tone and offset grain, dark joints
        plank = np.floor(y / 0.14)
        tone = 0.8 + 0.4 * _grain(plank, plank, 1.0)
        along = x + 1.7 * _grain(plank, 3.0 * plank, 1.0)  # the grain pattern starts anew on every plank
        grain = np.sin(55.0 * along + 9.0 * _smooth_noise(0.3 * along, y)) * np.sin(7.0 * along + 3.0 * plank)
        base = np.array([0.16, 0.30, 0.48]) * (tone * (1.0 + 0.12 * grain + 0.04 * _smooth_noise(x, y)))[:, None]
        joint = (np.abs(np.mod(y, 0.14) - 0.07) > 0.066) | (np.abs(np.mod(along, 1.2) - 0.6) > 0.596)
        base[joint] *= 0.55
        return base
    if floor == "plain":  # nearly textureless light grey: the hard case for a texture-based background model
        return np.tile([0.60, 0.61, 0.62], (len(x), 1)) * (1.0 + 0.01 * _smooth_noise(x, y))[:, None]
    raise ValueError(f"floor must be tiles, green, wood or plain, got {floor!r}")


def studio_albedo(surface: int, points: npt.NDArray[np.float64], *, floor: str = "tiles") -> npt.NDArray[np.float64]:
    """Texture of the room (BGR albedo 0..1) at ``points`` (N, 3) on ``surface`` (see :func:`trace_room`).

    ``floor`` picks the floor covering (:data:`vhcap.synth.appearance.FLOORS`); the calibration board lies on all.
    """
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    if surface == 0:  # floor: its covering, then the calibration board
        base = _floor_albedo(floor, x, y)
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
    base = np.tile(np.array(WALL_BASE[surface]), (len(points), 1))
    base *= (1.0 + 0.04 * _smooth_noise(u, z) + 0.05 * (_grain(u, z, 0.02) - 0.5))[:, None]
    for u0, u1, z0, z1, colour in _POSTERS[surface]:
        sel = (u > u0) & (u < u1) & (z > z0) & (z < z1)
        stripes = 0.85 + 0.15 * np.sin(40.0 * (u[sel] - u0) + 25.0 * z[sel])
        base[sel] = np.array(colour) * stripes[:, None]
    base[z < 0.12] = (0.20, 0.20, 0.22)  # skirting board
    return base


def trace_studio(rig: Rig, light: Light | tuple[Light, ...], *, floor: str = "tiles") -> list[RoomView]:
    """The empty studio, lit by ``light`` (one lamp or several), as each camera of ``rig`` sees it."""
    albedo = functools.partial(studio_albedo, floor=floor)
    return [trace_room(cam, ROOM_HALF_SIZE, ROOM_HEIGHT, albedo, light) for cam in rig.cameras]


# --- takes -----------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TakeSettings:
    """Everything that decides a synthetic take; the same settings (and seed) give the same take, byte for byte."""

    motion: str = "mix"  # a built-in motion name or a .bvh path
    size: tuple[int, int] = (320, 240)
    fps: float = CAMERA_FPS
    frames: int | None = None  # motion frames after the init pose (default: the clip's length, 9 s for built-ins)
    n_cameras: int = 4
    layout: str = "studio"  # the cameras' arrangement (LAYOUTS)
    seed: int = 0
    init_seconds: float = 1.0
    #: Each leg's angle from the vertical in the init pose (degrees; 0: feet together, one region in diagonal views).
    init_leg_spread_deg: float = motions.INIT_LEG_SPREAD_DEG
    background_frames: int = 40
    noise: float = 1.0  # sensor noise scale (1 = a decent webcam in good light)
    exposure_drift: float = 0.0  # relative gain change over the take (auto-exposure creep), e.g. 0.05
    #: The main lamp. ``appearance.lighting`` moves it (unless its direction is "default"), scales it by its level and
    #: may add a second lamp (see :meth:`~vhcap.synth.appearance.Lighting.lamps`); an explicit lamp here is the base.
    light: Light = field(default_factory=Light)
    bvh_unit: str | None = None
    appearance: Appearance = field(default_factory=Appearance)
    #: The person (:data:`vhcap.synth.bodies.BODIES`), or "clip": a BVH motion's own skeleton, not retargeted.
    body: str = "studio"

    def __post_init__(self) -> None:
        try:
            check_layout(self.layout, self.n_cameras)
        except ValueError as exc:
            raise ValueError(f"TakeSettings: {exc}") from None
        if self.body not in bodies.BODY_NAMES:
            raise ValueError(f"TakeSettings.body: unknown body {self.body!r}; "
                             f"choose from {', '.join(bodies.BODY_NAMES)}")
        if self.body == "clip" and self.motion in motions.BUILTIN_MOTIONS:
            raise ValueError(f"TakeSettings.body 'clip' is a BVH clip's own skeleton, but the motion {self.motion!r} "
                             f"is built in; give a .bvh motion or a standard body ({', '.join(bodies.BODIES)})")

    def lamps(self) -> tuple[Light, ...]:
        """The lamps the take is lit with."""
        return self.appearance.lighting.lamps(self.light)


def take_body(settings: TakeSettings) -> bodies.Body:
    """The body the take shows (``settings.body``)."""
    return bodies.body_for(settings.body, motion=settings.motion, unit=settings.bvh_unit)


def take_poses(
    settings: TakeSettings, shape: BodyShape | None = None, *, body: bodies.Body | None = None,
) -> tuple[npt.NDArray[np.float64], int]:
    """Poses of the whole take (init pose, blend, motion) and the number of init frames.

    The person is ``body`` (:func:`take_body`), else ``shape`` on the studio's torso bones, else ``settings.body``.
    """
    if body is None:
        body = take_body(settings) if shape is None else bodies.Body("given", shape)
    shape, torso_bones = body.shape, body.torso_bones
    if settings.motion in motions.BUILTIN_MOTIONS:
        n = settings.frames if settings.frames is not None else int(round(9.0 * settings.fps))
        motion = motions.procedural_motion(settings.motion, settings.fps, n, shape)
    else:
        path = Path(settings.motion)
        if not path.is_file():
            raise ValueError(
                f"motion {settings.motion!r} is neither a built-in ({', '.join(motions.BUILTIN_MOTIONS)}) nor a file"
            )
        own = body.name == "clip"  # the clip's own skeleton: its trunk's base moved as the body was built
        motion = motions.motion_from_bvh(path, settings.fps, shape, unit=settings.bvh_unit, n_frames=settings.frames,
                                         torso_bones=torso_bones, trunk_drop=shape.hip_drop if own else None)
    return motions.with_init(motion, settings.fps, shape, init_seconds=settings.init_seconds,
                             torso_bones=torso_bones, leg_spread_deg=settings.init_leg_spread_deg)


def look_clothing(look: Look) -> Clothing:
    """The body's colours and hair for a named look."""
    return Clothing(
        skin=SKIN_TONES[look.skin], shirt=CLOTH_BGR[look.shirt], trousers=CLOTH_BGR[look.trousers],
        stripes=CLOTH_BGR[look.stripe_colour] if look.shirt_pattern == "stripes" else None,
        hair=look.hair, hair_bgr=HAIR_BGR.get(look.hair, (0.0, 0.0, 0.0)),
    )


def sensor_image(
    radiance: npt.NDArray[np.float32], gain: float | npt.NDArray[np.float32], noise: float, rng: np.random.Generator,
    *, offset_dn: npt.NDArray[np.float32] | None = None,
) -> np.ndarray:
    """Linear sensor: radiance 0..1 to 8-bit with shot and read noise.

    ``gain`` is a number or an array broadcasting to the image (per row, per channel); ``offset_dn`` adds levels after
    the noise (the camera model's chroma noise), ``(H, W, 3)``.
    """
    dn = radiance * (255.0 * gain)
    if noise > 0:
        sigma = noise * np.sqrt(1.0 + 0.015 * dn)
        dn = dn + sigma * rng.standard_normal(dn.shape, dtype=np.float32)
    if offset_dn is not None:
        dn = dn + offset_dn
    return np.clip(dn + 0.5, 0, 255).astype(np.uint8)


#: Rolling shutter: the rows are read out over this fraction of the frame period. Not a whole number of 100 Hz cycles
#: per readout at 30 fps (2.7), so the flicker also changes each frame's mean level, as on a real webcam.
ROLLING_READOUT = 0.8
MAINS_FLICKER_HZ = 100.0


class CameraEffects:
    """The camera model of one video: static vignetting, per-frame flicker bands, exposure, white balance and chroma
    noise, drawn from ``rng`` (the take's camera-model stream, not the sensor noise's)."""

    def __init__(self, model: CameraModel, size: tuple[int, int], fps: float, rng: np.random.Generator) -> None:
        w, h = size
        self.model, self.fps, self.rng = model, fps, rng
        self.identity = model == CameraModel(codec=model.codec)
        v, u = np.mgrid[0:h, 0:w].astype(np.float32)
        r2 = ((u - 0.5 * (w - 1)) ** 2 + (v - 0.5 * (h - 1)) ** 2) / (0.25 * ((w - 1) ** 2 + (h - 1) ** 2))
        self.vignette = (1.0 - model.vignetting * r2)[..., None].astype(np.float32)  # 1 - vignetting at the corners
        self.row_time = (ROLLING_READOUT / fps) * np.arange(h, dtype=np.float32) / h
        self.phase = float(rng.uniform(0.0, 2 * np.pi))  # the camera is not locked to the mains
        # the chroma noise's coarse grid: blotches about a tenth of the image wide
        self.grid = (max(2, round(10 * h / w)) + 1, 11)

    def image(self, radiance: npt.NDArray[np.float32], frame: int, gain: float, noise: float,
              noise_rng: np.random.Generator) -> np.ndarray:
        """One 8-bit frame of ``radiance`` at frame index ``frame``."""
        if self.identity:
            return sensor_image(radiance, gain, noise, noise_rng)
        m = self.model
        h, w = radiance.shape[:2]
        light = np.float32(1.0)
        if m.flicker > 0:
            t = frame / self.fps + self.row_time
            light = (1.0 + m.flicker * np.sin(2 * np.pi * MAINS_FLICKER_HZ * t + self.phase)).astype(np.float32)
            light = light[:, None, None]
        exposure = 1.0 + m.exposure_jitter * self.rng.standard_normal()
        balance = 1.0 + m.white_balance_jitter * self.rng.standard_normal(3)
        total = (light * self.vignette * np.float32(gain * exposure) * balance.astype(np.float32)).astype(np.float32)
        offset = None
        if m.chroma_noise > 0:
            coarse = self.rng.standard_normal(self.grid + (3,)).astype(np.float32)
            # bicubic upsampling smooths the cells' variance away; 1.6 brings the sd back to about chroma_noise
            offset = 1.6 * m.chroma_noise * cv2.resize(coarse, (w, h), interpolation=cv2.INTER_CUBIC)
        return sensor_image(radiance, total, noise, noise_rng, offset_dn=offset)


#: H.264 fourccs to try; in an .mp4 OpenCV maps H264 and X264 to avc1 anyway, so one probe answers for all three.
_H264_FOURCCS = ("avc1",)


@functools.cache
def _inter_frame_fourcc() -> str:
    """The first H.264 fourcc OpenCV's writer can encode here, else mp4v (MPEG-4 part 2: also inter-frame, with
    motion-compensated P frames; the pip wheels of OpenCV ship no H.264 encoder)."""
    import tempfile  # only when a take first asks for an inter-frame codec

    with tempfile.TemporaryDirectory() as tmp:
        for fourcc in _H264_FOURCCS:
            writer = cv2.VideoWriter(str(Path(tmp) / "probe.mp4"), cv2.VideoWriter_fourcc(*fourcc), 30.0, (64, 48))
            ok = writer.isOpened()
            writer.release()
            if ok:
                return fourcc
    log.info("no H.264 encoder in this OpenCV: inter-frame takes use mp4v (MPEG-4 part 2)")
    return "mp4v"


def video_writer(path: Path, fps: float, size: tuple[int, int], codec: str = "mjpg") -> cv2.VideoWriter:
    """A writer of ``codec`` ("mjpg": .avi, "h264": .mp4, see :func:`_inter_frame_fourcc`) at ``path``."""
    if codec not in ("mjpg", "h264"):
        raise ValueError(f"codec must be mjpg or h264, got {codec!r}")
    fourcc = "MJPG" if codec == "mjpg" else _inter_frame_fourcc()
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*fourcc), float(fps), size)
    if not writer.isOpened():
        raise RuntimeError(f"{path}: OpenCV cannot open a {fourcc} video writer here")
    return writer


def _video_path(folder: Path, camera: str, model: CameraModel) -> Path:
    """Where a camera's video goes; a stale one in another container is removed, since readers take the first found."""
    for suffix in (".avi", ".mp4", ".mkv", ".mov"):
        if suffix != model.suffix:
            (folder / f"{camera}{suffix}").unlink(missing_ok=True)
    return folder / f"{camera}{model.suffix}"


def make_take(
    out_dir: str | Path, settings: TakeSettings = TakeSettings(), *, shape: BodyShape | None = None,
    progress: Callable[[int, int], None] | None = None,
) -> Path:
    """Render a take folder (see :mod:`vhcap.formats.take` for its layout) and return its path.

    The person is ``settings.body``; ``shape`` gives another body instead (only with the default body, "studio", so
    that the settings never name a body the take does not show).
    """
    if shape is not None and settings.body != "studio":
        raise ValueError(f"make_take: give the body as TakeSettings.body ({settings.body!r}) or as shape=, not both")
    out = Path(out_dir)
    w, h = settings.size
    if w < 32 or h < 24 or w % 8:
        raise ValueError(f"image size {w}x{h}: need width >= 32 and a multiple of 8, height >= 24")
    if settings.fps <= 0:
        raise ValueError(f"fps must be positive, got {settings.fps}")
    if settings.background_frames < 1:
        raise ValueError("background_frames must be at least 1")
    t0 = time.perf_counter()
    appearance = settings.appearance
    rig = studio_rig(settings.size, settings.n_cameras, settings.layout)
    body = take_body(settings) if shape is None else bodies.Body("given", shape)
    shape = body.shape
    poses, n_init = take_poses(settings, body=body)
    lamps = settings.lamps()
    views = trace_studio(rig, lamps, floor=appearance.floor)
    clothing = look_clothing(appearance.look)
    n_frames, n_cams = len(poses), len(rig.cameras)
    rng = np.random.default_rng(settings.seed)
    # the camera model draws from its own stream, so the sensor noise stays that of the default studio's take
    effects_rng = np.random.default_rng([settings.seed, 0xCA3E7A])
    model = appearance.camera

    (out / "videos").mkdir(parents=True, exist_ok=True)
    (out / "background").mkdir(parents=True, exist_ok=True)
    save_rig(rig, out / "rig.toml")

    for cam, view in zip(rig.cameras, views):
        empty = view.empty_image()
        effects = CameraEffects(model, settings.size, settings.fps, effects_rng)
        writer = video_writer(_video_path(out / "background", cam.name, model), settings.fps, settings.size,
                              model.codec)
        for b in range(settings.background_frames):
            writer.write(effects.image(empty, b, 1.0, settings.noise, rng))
        writer.release()

    silhouettes = np.zeros((n_frames, n_cams, h, w // 8), np.uint8)
    shadows = np.zeros_like(silhouettes)
    part_masks = np.zeros((n_frames, n_cams, len(PART_NAMES), h, w // 8), np.uint8)
    prims0 = dress(poses[0], shape, clothing)
    capsules = np.zeros((n_frames,) + prims0.capsules.shape)
    ellipsoids = np.zeros((n_frames,) + prims0.ellipsoids.shape)
    part_centres = np.zeros((n_frames, len(PART_NAMES), 3))
    image = np.zeros((h, w, 3), np.float32)
    label = np.zeros((h, w), np.uint8)
    take_effects = [CameraEffects(model, settings.size, settings.fps, effects_rng) for _ in rig.cameras]
    writers = [video_writer(_video_path(out / "videos", cam.name, model), settings.fps, settings.size, model.codec)
               for cam in rig.cameras]
    try:
        for f in range(n_frames):
            prims = dress(poses[f], shape, clothing)
            capsules[f], ellipsoids[f], part_centres[f] = prims.capsules, prims.ellipsoids, prims.part_centres
            gain = 1.0 + settings.exposure_drift * f / max(n_frames - 1, 1)
            for c, view in enumerate(views):
                render_body(
                    view, prims.capsules, prims.capsule_albedo, prims.capsule_part, prims.ellipsoids,
                    prims.ellipsoid_albedo, prims.ellipsoid_part, lamps, out_image=image, out_label=label,
                    capsule_stripe_albedo=prims.capsule_stripe_albedo, capsule_striped=prims.capsule_striped,
                    ellipsoid_stripe_albedo=prims.ellipsoid_stripe_albedo, ellipsoid_striped=prims.ellipsoid_striped,
                    stripe_period=STRIPE_PERIOD,
                )
                writers[c].write(take_effects[c].image(image, f, gain, settings.noise, rng))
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
    for name in ("appearance.py", "bodies.py", "body.py", "motions.py", "render.py", "studio.py"):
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
    body = "" if settings.body == "studio" else f"{settings.body}-"
    out = Path(directory if directory is not None else user_cache()) / f"{settings.motion.replace('/', '_')}-{body}" \
                            f"{settings.size[0]}x{settings.size[1]}-{studio_version()}-{key}"
    if not (out / "truth.npz").is_file():
        tmp = out.with_name(out.name + ".partial")
        shutil.rmtree(tmp, ignore_errors=True)
        make_take(tmp, settings)
        shutil.rmtree(out, ignore_errors=True)
        tmp.rename(out)
    return out
