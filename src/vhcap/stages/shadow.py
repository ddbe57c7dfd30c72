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
  neighbourhood, is background (the erosion keeps a shadow's rim and the tables' half-pixel rounding from voting);
- or more of the cameras that look at the floor point from at least ``min_angle_deg`` away and see it in between
  see it darkened by another factor than A does (the brightness ratio to the background, over 3x3, differs by more
  than ``near_tolerance``) than by the same: a shadow darkens a floor point alike in every view, cloth does not;
- or its ray meets no floor within ``reach_m`` of the capture centre (a shirt seen against a wall, a torso whose
  ray reaches the floor beyond the room), unless there is positive evidence of a shadow: the background behind it
  keeps its texture (a shadow on a textured wall keeps the wall's pattern: normalised cross-correlation of frame and
  background brightness over a ``texture_window`` square above ``texture_min_ncc``; cloth replaces it), or a
  camera that looks at its floor point (within ``floor_extent_m``) from at least ``min_angle_deg`` away sees it in
  between too, darkened by the same factor (within ``ratio_tolerance``), as a long shadow's far end is.

Otherwise it stays shadow. Evidence *for* a shadow needs a camera far enough away: two cameras side by side see
the same cloth along nearly the same rays, darkened alike. What this cannot tell: a trouser pixel whose floor point
every other view sees darkened (by the real shadow) or hidden (by the body), and a shadow on a wall without
texture. ``vhcap eval --matrix`` measures both, beside the paper's test.

With three or more cameras (offline, or a server that has them all), :class:`HullRefiner` can take a second look
(``ShadowParams.hull_refine``, off by default) at the in-between pixels left as shadow: a pixel whose ray passes
through the visual hull of the *other* cameras' silhouettes higher than ``hull_slab_m`` above the floor is on the
body. A cast shadow lies on the floor, below that; a trouser leg whose floor point every view saw darkened stands
above it. Below 20 cm the hull of three views still holds the shadows' own ghosts. The three views' hull is fatter
than the body, and its rim covers the shadow pixels beside the legs (at 160x120 the tiny take's worst band IoU fell
from 0.95 to 0.92); ``hull_erode_px`` erodes the others' silhouettes before they carve it, which takes most of the
rim (and trades the worst looks for the best, so it is 0 by default). The second look is off by default: through
``vhcap process`` and the fit it moved 35 takes' MPJPE by +0.005 cm on average and lost three init poses, and the
parts' 3D error rose on most looks (see :data:`vhcap.tools.process.HULL_LOOK`).

What the views' test leaves as foreground and is no body, :class:`HullTrim` can take off (``ShadowParams.hull_trim``,
off by default; three or more cameras' silhouettes): a cast shadow on a wall, where no floor point lies behind
it to look up, or on the floor beyond the capture box; a reflection. Such a pixel's ray meets no voxel that the other
views hold too. The visual hull carves those rays away anyway, so the hull keeps what it kept; the silhouettes, which
the trackers read, lose what was never body. Its rules keep the body where one other view lost a part: a voxel needs
all the other views but one (``trim_missing_views``), two of them at least ``trim_min_angle_deg`` apart (the front
pair, 0.7 m apart at 4 m, holds the whole space between it and the person), and only the pixels of a blob that the
others' hull reaches on less than half of it (``trim_min_support``) go. On the appearance matrix it raised the IoU
of 12 looks and lowered none (median 0.926 -> 0.928, worst 5 % 0.868 -> 0.903, the cast shadow kept as background
>= 0.97 on 15 of 16 looks, was 14); but through the tracker and the fit it was no better (MPJPE +0.02 cm on
average over 37 takes), the ``cap_stripes_webcam`` takes lost 0.9-1.5 cm, and ``dim_40`` lost its init pose (a foot
cut off from its lost shin, which the other views had lost too), so it is off by default (``vhcap process
--hull-trim``; see BENCHMARKS.md).

Frames: pixels are indexed flat, ``row * W + col``; the tables' floor points use each camera's distorted projection
(:meth:`vhcap.calib.Camera.project`), rounded to the nearest pixel.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt

from vhcap.calib.camera import Camera
from vhcap.formats.grid import VoxelGrid, floor_box_of
from vhcap.stages.carve import Carver, build_projection_tables, projection_table

#: The label codes of :mod:`vhcap.stages.segment` (repeated so the kernel sees plain numbers).
_BACKGROUND, _SHADOW, _FOREGROUND = 0, 1, 2
#: Table value of a floor point that camera B cannot see (behind it or outside its image).
NOT_SEEN = -1

SHADOW_METHODS = ("paper", "views")
#: A frame whose brightness varies less than this (8-bit levels squared) over the window is flat: it kept no texture
#: (and its correlation is rounding).
_FLAT = 1e-3
#: The least background brightness the ratio divides by (8-bit levels).
_BLACK = 1e-3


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
    #: Floor points further than this from the capture centre are not looked up in the other views (beyond any room).
    floor_extent_m: float = 6.0
    #: A camera confirms a far shadow only when its ray to the floor point is at least this far from the first's.
    min_angle_deg: float = 20.0
    #: ... and sees the floor point darkened by a factor within this of the first camera's.
    ratio_tolerance: float = 0.1
    #: The hull's second look (:class:`HullRefiner`, three or more cameras): on or off, its grid (voxels per axis
    #: over the studio box) and the floor slab it ignores.
    hull_refine: bool = False
    hull_resolution: int = 128
    hull_slab_m: float = 0.2
    #: The other views' silhouettes are eroded by this many pixels (a (2 k + 1) square) before they carve the
    #: second look's hull (0: as they are). Their hull is fatter than the body where few views carve it, and its rim
    #: covers shadow pixels beside the legs; a pixel off each silhouette takes most of the rim, and some of the thin
    #: limbs' hull with it. On the appearance matrix at 320x240 (``views_hull``, one run) 1 px moved the median IoU
    #: 0.926 -> 0.928 and the shadow kept as background up or the same on every look, but the worst looks' IoU down
    #: (0.827 -> 0.819, ``bright_150`` 0.901 -> 0.889) and the true body kept 0.979 -> 0.978 (worst 0.826 ->
    #: 0.813): the looks that fail the targets fail more, so the default is 0 (see BENCHMARKS.md).
    hull_erode_px: int = 0
    #: Near pixels too: cloth when more wide-angle views see the floor point darkened by a factor further than this
    #: from the first camera's than within it (0: off).
    near_tolerance: float = 0.25
    #: The hull's trim (:class:`HullTrim`, three or more cameras): a foreground pixel whose ray meets no voxel that
    #: the other views, all but ``trim_missing_views`` of those that see it, also hold is no body (a shadow on a
    #: wall or on the floor beyond the capture box, the background's own change). Its box: the floor area every
    #: camera sees (:func:`vhcap.formats.grid.floor_box`, the capture server's box) grown by ``trim_margin_m``
    #: sideways, from the floor to ``trim_height_m`` (above the capture box's 2.2 m: a hand raised over a tall head),
    #: in voxels of ``trim_voxel_m``. Off by default (see the module docstring).
    hull_trim: bool = False
    trim_voxel_m: float = 0.04
    trim_margin_m: float = 0.2
    trim_height_m: float = 2.6
    trim_missing_views: int = 1
    #: The views that hold a voxel must include two whose rays to it are at least this far apart: two cameras side
    #: by side (the front pair, 0.7 m apart at 4 m) hold the whole space between them and the person.
    trim_min_angle_deg: float = 20.0
    #: Only a silhouette's 8-connected component that the others' hull reaches on less than this fraction of its
    #: pixels is trimmed (of the pixels it does not reach): where another view lost a part (a side view the head's
    #: edge), the body keeps its pixels; where the body joins a large shadow, the shadow goes.
    trim_min_support: float = 0.5
    #: ... and only one of at least this fraction of the image (0: any; 0.001, 77 pixels at 320x240, keeps a foot
    #: cut off from its leg that the others lost too, and with it most of the small false blobs the trim is for).
    trim_min_area: float = 0.0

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
        if not self.floor_extent_m >= self.reach_m:
            raise ShadowError(f"shadow parameter floor_extent_m = {self.floor_extent_m!r}: must be >= reach_m")
        if not 0 <= self.min_angle_deg < 90:
            raise ShadowError(f"shadow parameter min_angle_deg = {self.min_angle_deg!r}: need 0..90")
        if not self.ratio_tolerance > 0:
            raise ShadowError(f"shadow parameter ratio_tolerance = {self.ratio_tolerance!r}: must be positive")
        if not isinstance(self.hull_erode_px, int) or self.hull_erode_px < 0:
            raise ShadowError(f"shadow parameter hull_erode_px = {self.hull_erode_px!r}: must be an integer >= 0")
        for name in ("trim_voxel_m", "trim_height_m"):
            if not getattr(self, name) > 0:
                raise ShadowError(f"shadow parameter {name} = {getattr(self, name)!r}: must be positive")
        if not self.trim_margin_m >= 0:
            raise ShadowError(f"shadow parameter trim_margin_m = {self.trim_margin_m!r}: must be >= 0")
        if not 0 <= self.trim_min_area < 1:
            raise ShadowError(f"shadow parameter trim_min_area = {self.trim_min_area!r}: need 0..1")
        if not 0 <= self.trim_min_support <= 1:
            raise ShadowError(f"shadow parameter trim_min_support = {self.trim_min_support!r}: need 0..1")
        if not 0 <= self.trim_min_angle_deg < 90:
            raise ShadowError(f"shadow parameter trim_min_angle_deg = {self.trim_min_angle_deg!r}: need 0..90")
        if not isinstance(self.trim_missing_views, int) or self.trim_missing_views < 0:
            raise ShadowError(f"shadow parameter trim_missing_views = {self.trim_missing_views!r}: must be an integer "
                              ">= 0")


@dataclass(frozen=True)
class FloorViews:
    """Static tables of a set of cameras sharing one image size.

    ``floor_pixel``: ``ndarray of shape (C, C, H W)`` int32, [a, b, p] the flat pixel of camera b that sees the floor
    point behind pixel p of camera a within ``floor_extent_m`` (:data:`NOT_SEEN` if b cannot, if there is no such
    floor point, and on the diagonal); ``far``: ``(C, H W)`` uint8, 1 where camera a's ray meets no floor within
    ``reach_m``; ``wide``: ``(C, C, H W)`` uint8, 1 where b's ray to that floor point is at least ``min_angle_deg``
    from a's.
    """

    names: tuple[str, ...]
    size: tuple[int, int]
    floor_pixel: npt.NDArray[np.int32]
    far: npt.NDArray[np.uint8]
    wide: npt.NDArray[np.uint8]

    @classmethod
    def of(cls, cameras: Sequence[Camera], params: ShadowParams = ShadowParams()) -> FloorViews:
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
        wide = np.zeros((n, n, h * w), np.uint8)
        cos_wide = np.cos(np.radians(params.min_angle_deg))
        for a, cam_a in enumerate(cameras):
            rays_in_world = cam_a.rays(pixels_uv)
            origin = cam_a.centre_in_world
            down = rays_in_world[:, 2] < -1e-9
            t = np.where(down, -origin[2] / np.where(down, rays_in_world[:, 2], -1.0), np.nan)
            floor_in_world = origin + t[:, None] * rays_in_world
            radius = np.where(down, np.hypot(floor_in_world[:, 0], floor_in_world[:, 1]), np.inf)
            far[a] = ~(radius <= params.reach_m)
            near = radius <= params.floor_extent_m  # the floor points looked up in the other views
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
                to_b = floor_in_world[near] - cam_b.centre_in_world
                cosine = np.sum(-rays_in_world[near] * to_b, axis=1) / np.linalg.norm(to_b, axis=1)
                wide[a, b, near] = seen[near] & (cosine <= cos_wide)
        return cls(names=tuple(c.name for c in cameras), size=(int(w), int(h)), floor_pixel=floor_pixel, far=far,
                   wide=wide)


def _in_front(camera: Camera, points_in_world: npt.NDArray[np.float64]) -> npt.NDArray[np.bool_]:
    centre = camera.centre_in_world
    axis = camera.rays(np.array([[camera.size[0] / 2.0, camera.size[1] / 2.0]]))[0]
    return (points_in_world - centre) @ axis > 0


class HullRefiner:
    """The second look of the module docstring: for each camera, the hull carved from the other cameras' silhouettes
    as the first look left them (eroded by ``hull_erode_px``; the camera's own replaced by an all-foreground mask,
    which carves nothing in its view), its voxels above the floor slab projected to the camera's pixels (the nearest
    pixel of each voxel centre)."""

    def __init__(self, cameras: Sequence[Camera], params: ShadowParams = ShadowParams(),
                 grid: VoxelGrid | None = None) -> None:
        if len(cameras) < 3:
            raise ShadowError(f"the hull's second look needs at least 3 cameras (the others' hull of one camera is "
                              f"its cone), got {len(cameras)}")
        self.grid = grid if grid is not None else VoxelGrid.studio(params.hull_resolution)
        self.carver = Carver(build_projection_tables(cameras, self.grid))
        self.pixel_of_voxel = [projection_table(cam, self.grid, "nearest") for cam in cameras]
        self.above = np.ascontiguousarray(
            np.broadcast_to(self.grid.axis_centres(2) > params.hull_slab_m, self.grid.shape).reshape(-1))
        w, h = cameras[0].size
        self._hull = np.empty(self.grid.shape, np.bool_)
        self._masks = np.empty((len(cameras), h, w), np.uint8)
        self._eroded = np.empty((len(cameras), h, w), np.uint8)
        k = 2 * params.hull_erode_px + 1
        self._erosion = np.ones((k, k), np.uint8) if params.hull_erode_px > 0 else None
        self._seen = np.empty(h * w, np.uint8)

    def refine(self, labels: npt.NDArray[np.uint8], masks: npt.NDArray[np.uint8]) -> int:
        """Set to 1 the in-between pixels (``labels`` == shadow) of ``masks`` ``(C, H, W)`` that the others' hull puts
        on the body, in place; returns how many pixels it set."""
        if self._erosion is None:
            np.copyto(self._eroded, masks)
        else:
            for c in range(len(masks)):  # OpenCV's erosion counts pixels beyond the image as foreground
                cv2.erode(masks[c], self._erosion, dst=self._eroded[c])
        added = 0
        for a in range(len(self.pixel_of_voxel)):
            np.copyto(self._masks, self._eroded)
            self._masks[a] = 1
            self.carver(self._masks, out=self._hull)
            _seen_kernel(self._hull.reshape(-1), self.above, self.pixel_of_voxel[a], self._seen)
            added += _add_kernel(labels[a].reshape(-1), self._seen, masks[a].reshape(-1))
        return added


@numba.njit(cache=True)
def _seen_kernel(hull, above, pixel_of_voxel, seen):
    """seen[pixel] = 1 where some occupied voxel above the slab has its centre's nearest pixel there."""
    seen[:] = 0
    for v in range(hull.size):
        if hull[v] and above[v]:
            q = pixel_of_voxel[v]
            if q >= 0:
                seen[q] = 1


@numba.njit(cache=True)
def _add_kernel(labels, seen, mask):
    added = 0
    for p in range(mask.size):
        if labels[p] == 1 and seen[p] and mask[p] == 0:
            mask[p] = 1
            added += 1
    return added


class HullTrim:
    """The hull's trim (``ShadowParams.hull_trim``): for each camera, the foreground pixels whose rays meet no voxel
    of the trim box that the other cameras hold too (every one that sees the voxel but ``trim_missing_views``, two of
    them ``trim_min_angle_deg`` apart; a camera that does not see a voxel cannot refute it) are set to background,
    within the blobs the others' hull reaches on less than ``trim_min_support`` of their pixels. The visual hull
    already carves those rays away, so the hull loses nothing; the silhouette loses what was never body: a cast
    shadow on a wall with no floor behind it for the views' test, the change of a far background. Allowing a view to
    miss, and judging blobs, keeps a part that one other view lost.

    The voxels' centres are splatted to their nearest pixel and the splats grown by half a voxel's footprint in the
    camera (at the box's centre), so the test is as coarse as the voxels: it removes what lies clearly off the
    others' hull, not the outline's last pixels."""

    def __init__(self, cameras: Sequence[Camera], params: ShadowParams = ShadowParams()) -> None:
        if len(cameras) < 3:
            raise ShadowError(f"the hull's trim needs at least 3 cameras (the others' hull of one camera is its cone), "
                              f"got {len(cameras)}")
        try:
            lower, upper = (np.array(corner) for corner in floor_box_of(cameras))
        except ValueError as exc:
            raise ShadowError(f"the hull's trim needs a floor area every camera sees: {exc}") from None
        step, grow = params.trim_voxel_m, params.trim_margin_m
        lower[:2] -= grow
        upper[:2] += grow
        upper[2] = params.trim_height_m
        shape = tuple(max(1, int(np.ceil(extent / step))) for extent in upper - lower)
        self.grid = VoxelGrid(lower=lower, upper=upper, shape=shape)
        self.pixel_of_voxel = np.ascontiguousarray(np.stack([projection_table(cam, self.grid, "nearest")
                                                             for cam in cameras]))
        self.missing = params.trim_missing_views
        self.min_support = params.trim_min_support
        self.min_area_px = params.trim_min_area * cameras[0].size[0] * cameras[0].size[1]
        self.cos_wide = float(np.cos(np.radians(params.trim_min_angle_deg)))
        self.camera_centres = np.ascontiguousarray(np.stack([cam.centre_in_world for cam in cameras]), np.float64)
        self._axes = tuple(np.ascontiguousarray(self.grid.axis_centres(k), np.float64) for k in range(3))
        centre = (lower + upper) / 2
        self.grow_px = []
        for cam in cameras:
            footprint = step * float(cam.matrix[0, 0]) / max(float(cam.depth(centre[None])[0]), 1e-6)
            self.grow_px.append(max(1, int(np.ceil(footprint / 2))))
        self._grow = [np.ones((2 * g + 1, 2 * g + 1), np.uint8) for g in self.grow_px]
        w, h = cameras[0].size
        self._seen = np.empty((len(cameras), h * w), np.uint8)

    def trim(self, masks: npt.NDArray[np.uint8]) -> int:
        """Set to 0, in place, the pixels of the 0/1 ``masks`` ``(C, H, W)`` that the others' hull does not reach,
        within the 8-connected components of at least ``trim_min_area`` it reaches on less than ``trim_min_support``
        of their pixels; returns how many."""
        n, h, w = masks.shape
        _trim_seen_kernel(self.pixel_of_voxel, masks.reshape(n, -1), self.missing, *self._axes, self.camera_centres,
                          self.cos_wide, self._seen)
        removed = 0
        for c in range(n):
            reach = cv2.dilate(self._seen[c].reshape(h, w), self._grow[c])
            count, labels = cv2.connectedComponents(masks[c], connectivity=8)
            if count <= 1:
                continue
            flat = labels.reshape(-1)
            size = np.bincount(flat, minlength=count)
            held = np.bincount(flat, weights=reach.reshape(-1), minlength=count)
            drop = (held < self.min_support * size) & (size >= self.min_area_px)
            drop[0] = False
            if drop.any():
                gone = drop[labels] & (reach == 0)  # a body joined to a large shadow keeps what the hull reaches
                removed += int(np.count_nonzero(gone))
                masks[c][gone] = 0
        return removed


@numba.njit(cache=True)
def _trim_seen_kernel(pixel_of_voxel, masks, missing, xs, ys, zs, centres, cos_wide, seen):
    """seen[a, p] = 1 where some voxel whose centre's nearest pixel in camera a is p lies in the silhouettes
    ``masks`` (C, H W) of all but ``missing`` of the other cameras (one that does not see it, -1 in
    ``pixel_of_voxel`` (C, N), counts as holding it), two of which see it along rays at least acos(``cos_wide``)
    apart. Voxels in C order over the axis centres ``xs``, ``ys``, ``zs``; ``centres`` (C, 3) the cameras'."""
    n_cams, n_voxels = pixel_of_voxel.shape
    ny, nz = ys.shape[0], zs.shape[0]
    seen[:] = 0
    need = n_cams - 1 - missing
    holds = np.empty(n_cams, np.bool_)
    rays = np.empty((n_cams, 3))
    for v in range(n_voxels):
        count = 0
        for c in range(n_cams):
            q = pixel_of_voxel[c, v]
            holds[c] = q < 0 or masks[c, q] != 0
            count += holds[c]
        if count < need:
            continue
        ix, rest = divmod(v, ny * nz)
        iy, iz = divmod(rest, nz)
        point = (xs[ix], ys[iy], zs[iz])
        for c in range(n_cams):
            dx, dy, dz = point[0] - centres[c, 0], point[1] - centres[c, 1], point[2] - centres[c, 2]
            norm = math.sqrt(dx * dx + dy * dy + dz * dz) + 1e-12
            rays[c, 0], rays[c, 1], rays[c, 2] = dx / norm, dy / norm, dz / norm
        for a in range(n_cams):
            q = pixel_of_voxel[a, v]
            if q < 0 or count - holds[a] < need:
                continue
            wide = need < 2
            for b in range(n_cams):
                if wide:
                    break
                if b == a or not holds[b]:
                    continue
                for c in range(b + 1, n_cams):
                    if c != a and holds[c] and (rays[b, 0] * rays[c, 0] + rays[b, 1] * rays[c, 1]
                                                + rays[b, 2] * rays[c, 2]) <= cos_wide:
                        wide = True
                        break
            if wide:
                seen[a, q] = 1


def resolve_shadows(
    labels: npt.NDArray[np.uint8], frames: npt.NDArray[np.uint8], means: npt.NDArray[np.float32],
    views: FloorViews, params: ShadowParams = ShadowParams(), *, out: npt.NDArray[np.uint8] | None = None,
) -> npt.NDArray[np.uint8]:
    """0/1 silhouettes ``(C, H, W)`` uint8 from the three-way labels ``(C, H, W)`` of the cameras of ``views`` (in
    its order): foreground, plus the in-between pixels the other views or the texture show to be no shadow.

    ``frames`` are the BGR uint8 images ``(C, H, W, 3)`` and ``means`` the backgrounds' (drifting) means
    ``(C, H, W, 3)`` float32 the labels came from. No cleanup is applied. (A video wants one :class:`ShadowTest`,
    which keeps the backgrounds' brightness from frame to frame.)
    """
    n, (w, h) = len(views.names), views.size
    checks = ((labels, "labels", (n, h, w), np.uint8), (frames, "frames", (n, h, w, 3), np.uint8),
              (means, "means", (n, h, w, 3), np.float32))
    for array, name, shape, dtype in checks:
        if not isinstance(array, np.ndarray) or array.shape != shape or array.dtype != dtype:
            raise ShadowError(f"{name} must be {shape} {np.dtype(dtype).name} for cameras {', '.join(views.names)}, "
                              f"got {getattr(array, 'shape', None)} {getattr(array, 'dtype', type(array).__name__)}")
    labels, frames, means = (np.ascontiguousarray(a) for a in (labels, frames, means))
    if out is None:
        out = np.empty((n, h, w), np.uint8)
    elif out.shape != (n, h, w) or out.dtype != np.uint8 or not out.flags.c_contiguous:
        raise ShadowError(f"out must be a C-contiguous ({n}, {h}, {w}) uint8 array, got {out.shape} {out.dtype}")
    test = ShadowTest(views, params)
    every_row = np.ones(h, np.uint8)
    for c in range(n):
        test.background_changed(c, means[c], every_row.copy())
    np.right_shift(labels, 1, out=out)  # foreground 1, background and in between 0
    whole_rows = np.zeros((h, 2), np.int32)
    whole_rows[:, 1] = w
    return test.resolve(labels, list(frames), [whole_rows] * n, out)


class ShadowTest:
    """The views' shadow test of :func:`resolve_shadows` for a stream of frames: it keeps each camera's background
    brightness (the grey of the mean and its 3x3 box, recomputed only on the rows where the mean changed), and visits
    only the in-between pixels, within each row's span of them.

    The frame's side is computed where it is read: its grey over the box around the in-between pixels (what the
    texture window and the 3x3 ratio reach), and the brightness ratio at the in-between pixels alone (the only ones
    the votes read, in every view); "lit" (background over the erosion square) is looked up in the labels. The
    person and the pixels in between fill a small part of the image, so this costs a fraction of whole-image planes
    (which :func:`brightness_planes` and :func:`keeps_texture` still compute, and the tests compare with).
    """

    def __init__(self, views: FloorViews, params: ShadowParams = ShadowParams()) -> None:
        self.views = views
        self.params = params
        n, (w, h) = len(views.names), views.size
        #: Per camera: the grey of the background's mean (OpenCV's BGR2GRAY) and its 3x3 box (OpenCV's blur, reflected
        #: edges, floored at _BLACK), ``(C, H, W)`` float32.
        self.lum_means = np.zeros((n, h, w), np.float32)
        self.box_means = np.full((n, h, w), np.float32(_BLACK), np.float32)
        #: The brightness ratio of frame to background over 3x3, ``(C, H W)`` float32, valid at in-between pixels only.
        self.ratios = np.zeros((n, h * w), np.float32)
        self._grey = np.empty((n, h * w), np.uint8)
        self._rows_grey = np.empty((h, w), np.float32)
        self._boxes = np.empty(4, np.int64)
        self._column_sums = np.empty(w)

    def background_changed(self, camera: int, mean: npt.NDArray[np.float32], rows: npt.NDArray[np.uint8]) -> None:
        """Camera ``camera``'s mean ``(H, W, 3)`` float32 changed on the rows flagged 1 in ``rows`` ``(H,)`` uint8:
        recompute its brightness there (and the box's within a row of them); ``rows`` is cleared."""
        changed = np.flatnonzero(rows)
        if changed.size == 0:
            return
        lum = self.lum_means[camera]
        if changed.size == rows.size:
            cv2.cvtColor(mean, cv2.COLOR_BGR2GRAY, dst=lum)
        else:  # the drift's stripes: full rows, as OpenCV computes them in the whole image
            grey = self._rows_grey[:changed.size]
            cv2.cvtColor(mean[changed], cv2.COLOR_BGR2GRAY, dst=grey)
            lum[changed] = grey
        _box_mean_kernel(lum, rows, self.box_means[camera], self._column_sums)
        rows[:] = 0

    def resolve(self, labels: npt.NDArray[np.uint8], frames: Sequence[npt.NDArray[np.uint8]],
                row_spans: Sequence[npt.NDArray[np.int32]], out: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        """Decide the in-between pixels of ``labels`` ``(C, H, W)`` uint8 into ``out`` ``(C, H, W)`` uint8 (1 body, 0
        shadow), which must already hold the rest (foreground 1, background 0); ``frames[c]`` ``(H, W, 3)`` uint8
        C-contiguous, ``row_spans[c]`` ``(H, 2)`` int32 the columns (first, last + 1) of each row's in-between pixels
        ((0, 0) if none; a wider span is fine). The backgrounds must be current (:meth:`background_changed`)."""
        views, p = self.views, self.params
        n, w = len(views.names), views.size[0]
        half = p.texture_window // 2
        flat_labels = labels.reshape(n, -1)
        greys = []
        for c in range(n):
            if not _span_box(row_spans[c], max(half, 1), w, self._boxes):
                greys.append(None)
                continue
            y0, y1, x0, x1 = (int(v) for v in self._boxes)
            grey = self._grey[c, :(y1 - y0) * (x1 - x0)].reshape(y1 - y0, x1 - x0)
            cv2.cvtColor(frames[c][y0:y1, x0:x1], cv2.COLOR_BGR2GRAY, dst=grey)
            _ratios_kernel(grey, y0, x0, self.box_means[c], labels[c], row_spans[c], self.ratios[c])
            greys.append((grey, y0, x0))
        for c in range(n):
            if greys[c] is None:
                continue
            grey, y0, x0 = greys[c]
            _vote_kernel(c, flat_labels, views.floor_pixel, views.far, views.wide, self.ratios, grey, y0, x0,
                         self.lum_means[c].reshape(-1), row_spans[c], p.lit_erode_px // 2,
                         float(p.ratio_tolerance), p.near_tolerance > 0, float(p.near_tolerance), half,
                         float(p.texture_min_ncc), float(p.texture_min_var), out[c].reshape(-1))
        return out


def brightness_planes(frames: npt.NDArray[np.uint8], means: npt.NDArray[np.float32]
                      ) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
    """The planes the shadow test reads, for frames and means ``(C, H, W, 3)``: the brightness of both
    ``(2, C, H, W)`` float32 (OpenCV's BGR2GRAY weights; the frame's rounded to 8 bits), and the ratio of the frame's
    brightness to the background's over 3x3 (box filters, OpenCV's reflected edges) ``(C, H, W)`` float32; a black
    background counts as :data:`_BLACK` bright, so a lit pixel over it has a huge ratio that no view's darkening
    matches. A shadow darkens a point by one factor in every channel, so the ratio is that factor."""
    n, h, w = frames.shape[:3]
    luminance = np.empty((2, n, h, w), np.float32)
    ratios = np.empty((n, h, w), np.float32)
    box_f, box_b = np.empty((h, w), np.float32), np.empty((h, w), np.float32)
    for c in range(n):
        luminance[0, c] = cv2.cvtColor(frames[c], cv2.COLOR_BGR2GRAY)
        cv2.cvtColor(means[c], cv2.COLOR_BGR2GRAY, dst=luminance[1, c])
        cv2.blur(luminance[0, c], (3, 3), dst=box_f)
        cv2.blur(luminance[1, c], (3, 3), dst=box_b)
        np.maximum(box_b, np.float32(_BLACK), out=box_b)  # no division by zero (OpenCV's gives inf)
        cv2.divide(box_f, box_b, dst=ratios[c])
    return luminance, ratios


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
    textured = (var_b >= params.texture_min_var) & (var_f >= _FLAT)
    keeps = textured & (cov > 0) & (cov * cov > thr * thr * np.maximum(var_f * var_b, 0))
    if thr < 0:
        keeps |= textured & (cov <= 0) & (cov * cov < thr * thr * var_f * var_b)
    return keeps.view(np.uint8)


@numba.njit(cache=True)
def _keeps_texture_at(grey, y0, x0, lum_mean, r, c, width, height, half, min_ncc, min_var):
    """:func:`keeps_texture` at the one pixel (r, c): ``grey`` the frame's 8-bit brightness over a box whose corner is
    (y0, x0) and that holds the window, ``lum_mean`` (H W,) the background's; the window is the (2 half + 1) square
    around the pixel, cut at the image's edges (OpenCV's blur reflects them instead, so the two differ within
    ``half`` of an edge)."""
    sf = sb = sff = sbb = sfb = 0.0
    k = 0
    for rr in range(max(r - half, 0), min(r + half + 1, height)):
        for cc in range(max(c - half, 0), min(c + half + 1, width)):
            lf = float(grey[rr - y0, cc - x0])
            lb = float(lum_mean[rr * width + cc])
            sf += lf
            sb += lb
            sff += lf * lf
            sbb += lb * lb
            sfb += lf * lb
            k += 1
    mf, mb = sf / k, sb / k
    cov = sfb / k - mf * mb
    var_f = sff / k - mf * mf
    var_b = sbb / k - mb * mb
    if var_b < min_var or var_f < _FLAT:
        return False
    if cov > 0.0:
        return cov * cov > min_ncc * min_ncc * max(var_f * var_b, 0.0) if min_ncc > 0.0 else True
    return min_ncc < 0.0 and cov * cov < min_ncc * min_ncc * var_f * var_b


@numba.njit(cache=True)
def _span_box(row_span, margin, width, box):
    """box = (y0, y1, x0, x1): the rows and columns of every row's span (first, stop) of ``row_span`` (H, 2), grown by
    ``margin`` and cut at the image; False (box untouched) if every span is empty."""
    h = row_span.shape[0]
    y0, y1, x0, x1 = h, 0, width, 0
    for r in range(h):
        first, stop = row_span[r, 0], row_span[r, 1]
        if stop > first:
            y0 = min(y0, r)
            y1 = r + 1
            x0 = min(x0, first)
            x1 = max(x1, stop)
    if y1 == 0:
        return False
    box[0], box[1] = max(y0 - margin, 0), min(y1 + margin, h)
    box[2], box[3] = max(x0 - margin, 0), min(x1 + margin, width)
    return True


@numba.njit(cache=True, inline="always")
def _reflect(i, n):
    """OpenCV's default border (BORDER_REFLECT_101) for an index at most one outside 0..n-1."""
    if i < 0:
        return min(1, n - 1)
    if i >= n:
        return max(n - 2, 0)
    return i


@numba.njit(cache=True)
def _box_mean_kernel(lum_mean, rows_changed, box_mean, column_sums):
    """box_mean = max(3x3 box of lum_mean, _BLACK) (H, W) float32 on the rows whose 3x3 reaches a row flagged in
    ``rows_changed`` (H,), with OpenCV's blur's arithmetic: a float64 sum (exact for these values, so in any order)
    times 1/9; edges reflected. ``column_sums`` (W,) float64 is scratch."""
    h, w = lum_mean.shape
    black = np.float32(_BLACK)
    left, right = _reflect(-1, w), _reflect(w, w)
    for r in range(h):
        up, down = _reflect(r - 1, h), _reflect(r + 1, h)
        if rows_changed[up] == 0 and rows_changed[r] == 0 and rows_changed[down] == 0:
            continue
        for c in range(w):
            column_sums[c] = float(lum_mean[up, c]) + float(lum_mean[r, c]) + float(lum_mean[down, c])
        row = box_mean[r]
        for c in range(w):
            s = column_sums[left if c == 0 else c - 1] + column_sums[c] + column_sums[right if c == w - 1 else c + 1]
            v = np.float32(s * (1.0 / 9.0))
            row[c] = max(black, v)


@numba.njit(cache=True)
def _ratios_kernel(grey, y0, x0, box_mean, codes, row_span, ratios):
    """ratios[row W + col] = (3x3 box of the frame's brightness) / box_mean at the in-between pixels (code 1) of each
    row's span, with OpenCV's blur and divide arithmetic; ``grey`` is the frame's 8-bit brightness over a box whose
    corner is (y0, x0) and that reaches one pixel beyond every span (or the image's edge, reflected)."""
    h, w = codes.shape
    for r in range(h):
        first, stop = row_span[r, 0], row_span[r, 1]
        if stop <= first:
            continue
        up, down = _reflect(r - 1, h) - y0, _reflect(r + 1, h) - y0
        mid = r - y0
        for c in range(first, stop):
            if codes[r, c] != 1:
                continue
            left, right = _reflect(c - 1, w) - x0, _reflect(c + 1, w) - x0
            cc = c - x0
            s = 0
            for rr in (up, mid, down):
                s += np.int64(grey[rr, left]) + np.int64(grey[rr, cc]) + np.int64(grey[rr, right])
            ratios[r * w + c] = np.float32(s * (1.0 / 9.0)) / box_mean[r, c]


@numba.njit(cache=True, inline="always")
def _lit(labels_b, q, width, height, half):
    """Camera b sees background over the (2 half + 1) square around its flat pixel q, the square cut at the image's
    edges (the erosion with replicated edges of the labels' background)."""
    r, c = q // width, q % width
    for rr in range(max(r - half, 0), min(r + half + 1, height)):
        for cc in range(max(c - half, 0), min(c + half + 1, width)):
            if labels_b[rr * width + cc] != 0:
                return False
    return True


@numba.njit(cache=True, inline="always")
def _wide_votes(a, p, labels, floor_pixel, wide, ratios, tolerance):
    """(agree, disagree): the cameras that look at pixel p's floor point from wide enough and see it in between,
    darkened by a factor within ``tolerance`` of camera a's, or not."""
    agree = 0
    disagree = 0
    for b in range(labels.shape[0]):
        if b == a:  # the diagonal of the tables is NOT_SEEN: not read (a plane less to fetch)
            continue
        q = floor_pixel[a, b, p]
        if q < 0 or wide[a, b, p] == 0 or labels[b, q] != 1:
            continue
        if abs(ratios[b, q] - ratios[a, p]) <= tolerance:
            agree += 1
        else:
            disagree += 1
    return agree, disagree


@numba.njit(cache=True)
def _vote_kernel(a, labels, floor_pixel, far, wide, ratios, grey, y0, x0, lum_mean, row_span, lit_half, tolerance,
                 check_near, near_tolerance, half, min_ncc, min_var, out):
    """out[p] = 1 for the in-between pixels p of camera a (within each row's span of ``row_span`` (H, 2)) that another
    view sees as lit floor, or that are far with no evidence of a shadow (texture kept, or a wide-angle view darkened
    alike); 0 for the other in-between pixels; the rest of ``out`` (H W,) uint8 is not touched.

    labels, far (C, N) uint8; floor_pixel (C, C, N) int32 (its diagonal is not read); wide (C, C, N) uint8; ratios (C, N) float32 the brightness
    ratio of frame to background over 3x3 (read at in-between pixels only); grey camera a's 8-bit brightness over a
    box from (y0, x0) that holds every texture window; lum_mean (N,) its background's; "lit": background over the
    (2 lit_half + 1) square; the texture window is (2 half + 1) px."""
    n = labels.shape[0]
    h = row_span.shape[0]
    width = labels.shape[1] // h
    for r in range(h):
        for col in range(row_span[r, 0], row_span[r, 1]):
            p = r * width + col
            if labels[a, p] != 1:
                continue
            body = False
            for b in range(n):
                if b == a:
                    continue
                q = floor_pixel[a, b, p]
                if q >= 0 and _lit(labels[b], q, width, h, lit_half):
                    body = True
                    break
            if not body and far[a, p] == 0 and check_near:
                # near: wide-angle views that see the floor point in between but darkened otherwise show cloth
                agree, disagree = _wide_votes(a, p, labels, floor_pixel, wide, ratios, near_tolerance)
                body = disagree > agree
            if not body and far[a, p] != 0:
                # far and no texture kept: cloth, unless a wide-angle view confirms a shadow (asked first: it is
                # the cheaper test, and either one keeps the shadow)
                agree, _ = _wide_votes(a, p, labels, floor_pixel, wide, ratios, tolerance)
                body = agree == 0 and not _keeps_texture_at(grey, y0, x0, lum_mean, r, col, width, h, half, min_ncc,
                                                            min_var)
            out[p] = 1 if body else 0
