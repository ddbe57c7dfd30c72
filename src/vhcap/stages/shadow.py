"""Cast shadows told from dark and achromatic cloth by the other views (METHOD.md step 2, beyond the paper).

The paper's test (:mod:`vhcap.stages.segment`) calls a changed pixel shadow when it is darker than the background at
about the same hue. Black, charcoal, grey and white cloth over a grey floor passes that test too, and so does a body
in dim light, so whole legs and torsos vanish as "shadow". What tells them apart is geometry: a cast shadow lies on
the floor, so the floor point behind a shadow pixel is darkened in every view that sees it, while the floor point
behind a trouser pixel is, in some other view, plain lit floor.

For every pixel of camera A, :class:`FloorViews` holds where its ray meets the floor (z = 0) and that floor point's
pixel in each other camera B (static tables, like carving's). A pixel the paper's test leaves in between (its label
``LABEL_SHADOW``) becomes foreground when

- some other camera B sees the floor point as *lit background*: B's label there, and in its ``lit_erode_px``
  neighbourhood, is background (the erosion keeps a shadow's rim and the tables' half-pixel rounding from voting), or
- its ray meets no floor within ``reach_m`` of the capture centre (a shirt seen against a wall, a torso whose ray
  reaches the floor beyond the room), and the background behind it does not keep its texture there: a shadow on a
  textured wall keeps the wall's pattern (normalised cross-correlation of frame and background brightness over a
  ``texture_window`` square above ``texture_min_ncc``), cloth replaces it.

Otherwise it stays shadow. What this cannot tell: a trouser pixel whose floor point every other view sees darkened
(by the real shadow) or hidden (by the body), and a shadow on a wall without texture. Both are measured by
``vhcap eval --matrix``, which reports this method beside the paper's.

Frames: pixels are indexed flat, ``row * W + col``; the tables' floor points use each camera's distorted projection
(:meth:`vhcap.calib.Camera.project`), rounded to the nearest pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt

from vhcap.calib.camera import Camera

#: The label codes of :mod:`vhcap.stages.segment` (repeated so the kernel sees plain numbers).
_BACKGROUND, _SHADOW, _FOREGROUND = 0, 1, 2
#: Table value of a floor point that camera B cannot see (behind it or outside its image).
NOT_SEEN = -1

SHADOW_METHODS = ("paper", "views")


class ShadowError(ValueError):
    """Cameras, labels or frames that do not fit together."""


@dataclass(frozen=True)
class ShadowParams:
    """Settings of the view-based shadow test (see the module docstring); lengths in metres, sizes in pixels."""

    #: Cast shadows lie on the floor within this distance of the capture centre (a lamp 3 m high casts a 1.9 m
    #: person's shadow about 3 m long); a changed pixel whose ray meets no floor that near is no floor shadow.
    reach_m: float = 3.5
    #: A vote of "lit floor" needs the other view's background label over this square (odd, >= 1).
    lit_erode_px: int = 3
    #: Side of the square over which texture is compared (odd, >= 3).
    texture_window: int = 7
    #: Correlation of frame and background brightness above which a far pixel keeps the background's texture.
    texture_min_ncc: float = 0.5
    #: Background brightness variance (8-bit levels squared) over the window below which there is no texture to keep.
    texture_min_var: float = 4.0

    def __post_init__(self) -> None:
        if not self.reach_m > 0:
            raise ShadowError(f"shadow parameter reach_m = {self.reach_m!r}: must be positive")
        for name, low in (("lit_erode_px", 1), ("texture_window", 3)):
            value = getattr(self, name)
            if not isinstance(value, int) or value < low or value % 2 == 0:
                raise ShadowError(f"shadow parameter {name} = {value!r}: must be an odd integer >= {low}")
        if not -1 <= self.texture_min_ncc <= 1:
            raise ShadowError(f"shadow parameter texture_min_ncc = {self.texture_min_ncc!r}: need -1..1")
        if not self.texture_min_var >= 0:
            raise ShadowError(f"shadow parameter texture_min_var = {self.texture_min_var!r}: must be >= 0")


@dataclass(frozen=True)
class FloorViews:
    """Static tables of a set of cameras sharing one image size.

    ``floor_pixel``: ``ndarray of shape (C, C, H W)`` int32, [a, b, p] the flat pixel of camera b that sees the floor
    point behind pixel p of camera a (:data:`NOT_SEEN` if b cannot, and on the diagonal); ``far``: ``(C, H W)`` uint8,
    1 where camera a's ray meets no floor within ``reach_m``.
    """

    names: tuple[str, ...]
    size: tuple[int, int]
    floor_pixel: npt.NDArray[np.int32]
    far: npt.NDArray[np.uint8]

    @classmethod
    def of(cls, cameras: Sequence[Camera], *, reach_m: float = ShadowParams.reach_m) -> FloorViews:
        if len(cameras) < 1:
            raise ShadowError("the shadow test needs at least one camera")
        size = tuple(cameras[0].size)
        for cam in cameras:
            if tuple(cam.size) != size:
                raise ShadowError(f"camera {cam.name!r} is {cam.size[0]}x{cam.size[1]}, camera "
                                  f"{cameras[0].name!r} is {size[0]}x{size[1]}; the views must share one size")
        w, h = size
        v, u = np.mgrid[0:h, 0:w].astype(np.float64)
        pixels_uv = np.stack([u, v], axis=-1).reshape(-1, 2)
        n = len(cameras)
        floor_pixel = np.full((n, n, h * w), NOT_SEEN, np.int32)
        far = np.ones((n, h * w), np.uint8)
        for a, cam_a in enumerate(cameras):
            rays_in_world = cam_a.rays(pixels_uv)
            origin = cam_a.centre_in_world
            down = rays_in_world[:, 2] < -1e-9
            t = np.where(down, -origin[2] / np.where(down, rays_in_world[:, 2], -1.0), np.nan)
            floor_in_world = origin + t[:, None] * rays_in_world
            near = down & (np.hypot(floor_in_world[:, 0], floor_in_world[:, 1]) <= reach_m)
            far[a] = ~near
            for b, cam_b in enumerate(cameras):
                if b == a or not near.any():
                    continue
                uv = np.full((h * w, 2), -1.0)
                uv[near] = cam_b.project(floor_in_world[near])
                in_front = np.zeros(h * w, bool)
                in_front[near] = _in_front(cam_b, floor_in_world[near])
                col, row = np.round(uv[:, 0]), np.round(uv[:, 1])
                seen = near & in_front & (col >= 0) & (col < w) & (row >= 0) & (row < h)
                floor_pixel[a, b] = np.where(seen, row * w + col, NOT_SEEN).astype(np.int32)
        return cls(names=tuple(c.name for c in cameras), size=(int(w), int(h)), floor_pixel=floor_pixel, far=far)


def _in_front(camera: Camera, points_in_world: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    centre = camera.centre_in_world
    axis = camera.rays(np.array([[camera.size[0] / 2.0, camera.size[1] / 2.0]]))[0]
    return (points_in_world - centre) @ axis > 0


def resolve_shadows(
    labels: npt.NDArray[np.uint8], frames: Sequence[npt.NDArray[np.uint8]], means: Sequence[npt.NDArray[np.float32]],
    views: FloorViews, params: ShadowParams = ShadowParams(), *, out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """0/1 silhouettes ``(C, H, W)`` uint8 from the three-way labels ``(C, H, W)`` of the cameras of ``views`` (in
    its order): foreground, plus the in-between pixels the other views or the texture show to be no shadow.

    ``frames`` are the BGR uint8 images ``(H, W, 3)`` and ``means`` the backgrounds' (drifting) means ``(H, W, 3)``
    float32 the labels came from; they feed the texture test of far pixels. No cleanup is applied.
    """
    labels = np.ascontiguousarray(labels, np.uint8)
    n, (w, h) = len(views.names), views.size
    if labels.shape != (n, h, w):
        raise ShadowError(f"labels must be ({n}, {h}, {w}) for cameras {', '.join(views.names)}, got {labels.shape}")
    if len(frames) != n or len(means) != n:
        raise ShadowError(f"need a frame and a background mean per camera ({n}), got {len(frames)} and {len(means)}")
    if out is None:
        out = np.empty((n, h, w), np.uint8)
    elif out.shape != (n, h, w) or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise ShadowError(f"out must be a C-contiguous ({n}, {h}, {w}) uint8 array, got {out.shape} {out.dtype}")
    lit = np.empty((n, h, w), np.uint8)
    kernel = np.ones((params.lit_erode_px, params.lit_erode_px), np.uint8)
    for c in range(n):
        cv2.erode((labels[c] == _BACKGROUND).view(np.uint8), kernel, dst=lit[c], borderType=cv2.BORDER_REPLICATE)
    textured = np.zeros((n, h, w), np.uint8)
    for c in range(n):
        if views.far[c].any() and (labels[c] == _SHADOW).any():
            textured[c] = keeps_texture(frames[c], means[c], params)
    _vote_kernel(labels.reshape(n, -1), lit.reshape(n, -1), views.floor_pixel, views.far,
                 textured.reshape(n, -1), out.reshape(n, -1))
    return out


def keeps_texture(frame: npt.NDArray[np.uint8], mean: npt.NDArray[np.float32],
                  params: ShadowParams = ShadowParams()) -> npt.NDArray[np.uint8]:
    """1 where the frame's brightness keeps the background's texture over the window: normalised cross-correlation
    above ``texture_min_ncc`` where the background has a brightness variance of at least ``texture_min_var``;
    ``(H, W)`` uint8."""
    size = (params.texture_window, params.texture_window)
    lum_frame = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(np.float32)
    lum_bg = cv2.cvtColor(np.ascontiguousarray(mean, np.float32), cv2.COLOR_BGR2GRAY)
    m_f, m_b = cv2.blur(lum_frame, size), cv2.blur(lum_bg, size)
    cov = cv2.blur(lum_frame * lum_bg, size) - m_f * m_b
    var_f = cv2.blur(lum_frame * lum_frame, size) - m_f * m_f
    var_b = cv2.blur(lum_bg * lum_bg, size) - m_b * m_b
    # cov > t sqrt(var_f var_b), without the square root's zero cases: both sides squared where cov > 0
    thr = np.float32(params.texture_min_ncc)
    keeps = (var_b >= params.texture_min_var) & (cov > 0) & (cov * cov > thr * thr * np.maximum(var_f * var_b, 0))
    if thr < 0:
        keeps |= (var_b >= params.texture_min_var) & (cov <= 0) & (cov * cov < thr * thr * var_f * var_b)
    return keeps.view(np.uint8)


@numba.njit(cache=True)
def _vote_kernel(labels, lit, floor_pixel, far, textured, out):
    """out[a, p] = 1 for foreground, and for in-between pixels that another view sees as lit floor or that are far
    and keep no texture; 0 otherwise. labels, lit, textured, out (C, N) uint8; floor_pixel (C, C, N) int32."""
    n, n_pixels = labels.shape
    for a in range(n):
        for p in range(n_pixels):
            code = labels[a, p]
            if code != 1:
                out[a, p] = 1 if code == 2 else 0
                continue
            body = far[a, p] != 0 and textured[a, p] == 0
            if not body:
                for b in range(n):
                    q = floor_pixel[a, b, p]
                    if q >= 0 and lit[b, q] != 0:
                        body = True
                        break
            out[a, p] = 1 if body else 0
