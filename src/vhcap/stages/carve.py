"""Voxel visual hull by silhouette carving (METHOD.md step 6): projection tables, dense and hierarchical kernels.

A voxel is occupied when its *centre* falls inside the silhouette in every view given. A client passes its own views
(two in the paper) and gets its partial hull; the server ANDs the partial hulls (:func:`vhcap.formats.rle.merge`), which equals
carving with all views at once because the rule is a per-view AND.

Conventions:

- voxel order and occupancy layout are :mod:`vhcap.formats.grid`'s (``(nx, ny, nz)`` bool, z fastest);
- (u, v) is a centre's distorted projection by :meth:`vhcap.calib.Camera.project`, pixel centres at integer (u, v);
  a centre is *in the image* when ``-0.5 <= u < width - 0.5`` and ``-0.5 <= v < height - 0.5`` and it lies in front
  of the camera;
- silhouettes are ``ndarray of shape (C, H, W)``, bool or uint8, nonzero = foreground, in the tables' camera order,
  every camera of one image size. A mask samples the silhouette at its pixel centres; whether a point between the
  samples "falls inside" is the ``sampling`` rule:

  - ``"bilinear"`` (the default): inside where the mask's bilinear interpolation is positive, i.e. when one of the
    four pixels around (u, v) (``floor(u) .. floor(u) + 1`` by ``floor(v) .. floor(v) + 1``) is foreground. Every
    point inside a straight stretch of outline has a foreground pixel among those four, so a hull of exact masks
    contains the object (a visual hull must); it pays with up to a pixel of extra thickness per view. Open3D's
    ``carve_silhouette`` samples its masks the same way.
  - ``"nearest"``: inside when the pixel whose square holds (u, v) (``round(u), round(v)``) is foreground. Unbiased,
    so it loses the centres within about half a pixel inside an outline, as many as it adds outside.

- a projection table holds, per camera and voxel, the index of the voxel's *sample* as int32, or :data:`OUTSIDE` when
  the centre is not in the image. Samples are the mask's pixels for ``"nearest"`` (index ``row * W + col``), and for
  ``"bilinear"`` the cells of an (H + 1, W + 1) image whose cell (r, c) is foreground when one of the pixels
  (r - 1 .. r, c - 1 .. c) is (index ``(floor(v) + 1) * (W + 1) + floor(u) + 1``), built once per frame;
- voxels outside a view's image are *carved* (empty) by default: a view that cannot see a voxel cannot vouch for it.
  ``keep_outside=True`` instead lets such a view leave the voxel alone (Open3D's ``keep_voxels_outside_image``). Both
  policies are per-view ANDs, so merging partial hulls stays exact. The studio's cameras all see the whole box.

Two kernels give identical results: ``dense`` tests every voxel (views most restrictive first, early exit);
``hierarchical`` walks an octree of voxel blocks and decides whole blocks from the bounding rectangle of their voxels'
samples, using an integral image per view: a block whose rectangle holds no foreground is empty, one whose rectangle
is all foreground needs no more tests in that view; only blocks left undecided at the 4^3 leaves are tested voxel by
voxel. The rectangle is the exact bounding box of the block's voxel samples, so every decision agrees with the
voxel-centre rule. The hierarchical kernel pays for an integral image of every view each frame, so ``auto`` picks it
by grid size relative to image size: from :data:`HIERARCHICAL_VOXELS_PER_PIXEL` voxels per pixel of one image on (the
crossover ``vhcap bench hull`` measures: about 48^3 at 320x240, between 64^3 and 96^3 at 640x480).
"""

from __future__ import annotations

import functools
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numba
import numpy as np
import numpy.typing as npt

from vhcap.calib.camera import Camera
from vhcap.formats.grid import VoxelGrid

logger = logging.getLogger(__name__)

#: The projection-table value of a voxel whose centre is outside a camera's image (or behind it).
OUTSIDE = -1
#: Voxels per side of the hierarchical kernel's leaf blocks.
LEAF_SIZE = 4
#: ``method="auto"`` uses the hierarchical kernel from this many voxels per image pixel on (``vhcap bench hull``).
HIERARCHICAL_VOXELS_PER_PIXEL = 1.5
#: Carving views are tracked in a 64-bit mask.
MAX_VIEWS = 63

METHODS = ("auto", "dense", "hierarchical")
SAMPLINGS = ("bilinear", "nearest")

_PROJECTION_CACHE_SIZE = 16


class CarveError(ValueError):
    """Silhouettes, cameras or tables that do not fit together."""


# -- projection tables ------------------------------------------------------------------------------


def sample_size(image_size: tuple[int, int], sampling: str) -> tuple[int, int]:
    """(width, height) of the sample image a projection table indexes (see the module docstring)."""
    width, height = image_size
    return (width + 1, height + 1) if sampling == "bilinear" else (width, height)


@functools.lru_cache(maxsize=_PROJECTION_CACHE_SIZE)
def projection_table(camera: Camera, grid: VoxelGrid, sampling: str = "bilinear") -> npt.NDArray[np.int32]:
    """ndarray of shape (N,) int32: the sample index of every voxel centre in ``camera``, or :data:`OUTSIDE`.

    Cached per (camera, grid, sampling) in this process (the cameras are static); the array is read-only.
    """
    if sampling not in SAMPLINGS:
        raise CarveError(f"projection table: sampling must be one of {SAMPLINGS}, got {sampling!r}")
    t0 = time.perf_counter()
    width, height = camera.size
    if (width + 1) * (height + 1) > np.iinfo(np.int32).max:
        raise CarveError(f"camera {camera.name!r}: image {width}x{height} is too large for int32 pixel indices")
    table = np.empty(grid.n_voxels, np.int32)
    _project_kernel(
        camera.R, camera.translation, camera.matrix, camera.distortions,
        grid.axis_centres(0), grid.axis_centres(1), grid.axis_centres(2), width, height, sampling == "bilinear", table,
    )
    table.setflags(write=False)
    logger.debug("projection table of %s on %s: %.0f ms, %.1f MB", camera.name, grid.shape,
                 (time.perf_counter() - t0) * 1e3, table.nbytes / 1e6)
    return table


class _Hierarchy(NamedTuple):
    """Blocks of 4^3, 8^3, ... voxels, all levels concatenated (level 0 = the leaves)."""

    rects: npt.NDArray[np.int32]  # (C, cells, 4): col0, row0, col1, row1 of the block's samples (inclusive)
    n_outside: npt.NDArray[np.int32]  # (C, cells): the block's voxels outside the image
    level_offset: npt.NDArray[np.int64]  # (L + 1,): first cell of each level
    level_dims: npt.NDArray[np.int64]  # (L, 3): cells per axis
    level_size: npt.NDArray[np.int64]  # (L,): voxels per block side

    @property
    def nbytes(self) -> int:
        return sum(array.nbytes for array in self)


@dataclass(frozen=True, eq=False)
class ProjectionTables:
    """Projection tables of one grid in a set of static cameras (build with :func:`build_projection_tables`)."""

    grid: VoxelGrid
    cameras: tuple[Camera, ...]
    sampling: str
    sample_index: npt.NDArray[np.int32]  # (C, N): index into the sample image, or OUTSIDE
    covered_samples: npt.NDArray[np.int64]  # (C,): distinct samples that some voxel centre falls in
    build_seconds: float

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the silhouettes, shared by every camera."""
        return self.cameras[0].size

    @property
    def sample_size(self) -> tuple[int, int]:
        """(width, height) of the sample image the tables index."""
        return sample_size(self.image_size, self.sampling)

    @property
    def nbytes(self) -> int:
        """Memory of the per-voxel tables (the hierarchy, once built, adds :attr:`hierarchy_nbytes`)."""
        return int(self.sample_index.nbytes)

    @property
    def hierarchy_nbytes(self) -> int:
        return self.hierarchy.nbytes if "hierarchy" in self.__dict__ else 0

    @cached_property
    def hierarchy(self) -> _Hierarchy:
        """The block rectangles the hierarchical kernel needs, built on first use."""
        t0 = time.perf_counter()
        hierarchy = _build_hierarchy(self.sample_index, self.grid.shape, self.sample_size[0])
        logger.debug("carving hierarchy for %s: %.0f ms, %.1f MB", self.grid.shape,
                     (time.perf_counter() - t0) * 1e3, hierarchy.nbytes / 1e6)
        return hierarchy


def build_projection_tables(
    cameras: Sequence[Camera], grid: VoxelGrid, *, sampling: str = "bilinear"
) -> ProjectionTables:
    """Project every voxel centre of ``grid`` into each camera (all of one image size); tables are cached per camera."""
    cameras = tuple(cameras)
    if not cameras:
        raise CarveError("projection tables: no cameras given")
    if len(cameras) > MAX_VIEWS:
        raise CarveError(f"projection tables: at most {MAX_VIEWS} cameras, got {len(cameras)}")
    sizes = {camera.size for camera in cameras}
    if len(sizes) > 1:
        raise CarveError(f"projection tables: cameras must share one image size, got "
                         f"{ {camera.name: camera.size for camera in cameras} }")
    if sampling not in SAMPLINGS:
        raise CarveError(f"projection tables: sampling must be one of {SAMPLINGS}, got {sampling!r}")
    t0 = time.perf_counter()
    sample_index = np.stack([projection_table(camera, grid, sampling) for camera in cameras])
    width, height = sample_size(cameras[0].size, sampling)
    covered = np.array([np.count_nonzero(np.bincount(row[row >= 0], minlength=width * height))
                        for row in sample_index])
    sample_index.setflags(write=False)
    seconds = time.perf_counter() - t0
    logger.debug("projection tables for %d cameras on %s: %.2f s, %.1f MB", len(cameras), grid.shape, seconds,
                sample_index.nbytes / 1e6)
    return ProjectionTables(grid=grid, cameras=cameras, sampling=sampling, sample_index=sample_index,
                            covered_samples=covered, build_seconds=seconds)


# -- carving -----------------------------------------------------------------------------------------


def choose_method(grid: VoxelGrid, image_size: tuple[int, int]) -> str:
    """The kernel ``method="auto"`` uses for ``grid`` seen in images of ``image_size`` (width, height):
    ``"hierarchical"`` for grids fine relative to the images, else ``"dense"``."""
    width, height = image_size
    return "hierarchical" if grid.n_voxels >= HIERARCHICAL_VOXELS_PER_PIXEL * width * height else "dense"


class Carver:
    """Carves hulls of one grid seen by one set of static cameras, frame after frame, without allocating.

    ``Carver(tables)(silhouettes, out=hull)`` reuses its scratch (sample and integral images, the view order, the
    block stack) and, given ``out``, writes into it; without ``out`` it allocates the occupancy it returns. The
    scratch makes one Carver serve one thread at a time (the kernels release the GIL, so give each thread its own).
    """

    def __init__(self, tables: ProjectionTables, *, method: str = "auto", keep_outside: bool = False) -> None:
        if method not in METHODS:
            raise CarveError(f"carve: method must be one of {METHODS}, got {method!r}")
        self.tables = tables
        self.method = choose_method(tables.grid, tables.image_size) if method == "auto" else method
        self.keep_outside = bool(keep_outside)
        n_views = len(tables.cameras)
        width, height = tables.sample_size
        self._order = np.empty(n_views, np.int64)
        self._keys = np.empty(n_views, np.float64)
        self._fractions = np.empty(n_views, np.float64)
        self._covered = np.maximum(tables.covered_samples, 1).astype(np.float64)
        self._samples = np.empty((n_views, height, width), np.uint8) if tables.sampling == "bilinear" else None
        if self.method == "hierarchical":
            self._hierarchy = tables.hierarchy
            self._integral = np.empty((n_views, height + 1, width + 1), np.int32)
            self._stack = np.empty((8 * len(self._hierarchy.level_size) + 8, 5), np.int64)

    def __call__(
        self, silhouettes: npt.ArrayLike, *, out: npt.NDArray[np.bool_] | None = None
    ) -> npt.NDArray[np.bool_]:
        """silhouettes, ndarray of shape (C, H, W) -> occupancy, ndarray of shape grid.shape, bool."""
        grid = self.tables.grid
        masks = _check_silhouettes(silhouettes, self.tables)
        if out is None:
            out = np.empty(grid.shape, np.bool_)
        elif out.shape != grid.shape or out.dtype != np.bool_ or not out.flags.c_contiguous:
            raise CarveError(f"carve: out must be a C-contiguous bool array of shape {grid.shape}, "
                             f"got {out.dtype} {out.shape}")
        if self._samples is not None:
            _bilinear_samples_kernel(masks, self._samples)
            samples = self._samples
        else:
            samples = masks
        flat_out = out.reshape(-1)
        if self.method == "dense":
            _carve_dense_kernel(samples.reshape(samples.shape[0], -1), samples.shape[2], self.tables.sample_index,
                                self._covered, self.keep_outside, self._fractions, self._order, self._keys, flat_out)
        else:
            h = self._hierarchy
            nx, ny, nz = grid.shape
            _carve_hierarchical_kernel(
                samples, self.tables.sample_index, h.rects, h.n_outside, h.level_offset, h.level_dims, h.level_size,
                nx, ny, nz, self._covered, self.keep_outside, self._integral, self._fractions, self._order,
                self._keys, self._stack, flat_out,
            )
        return out


def carve(
    silhouettes: npt.ArrayLike,
    tables: ProjectionTables,
    *,
    method: str = "auto",
    keep_outside: bool = False,
    out: npt.NDArray[np.bool_] | None = None,
) -> npt.NDArray[np.bool_]:
    """The (partial) visual hull of ``silhouettes`` (C, H, W) seen through ``tables``: bool of shape grid.shape.

    One-off convenience; a live client keeps a :class:`Carver` to carve frame after frame without allocating.
    """
    return Carver(tables, method=method, keep_outside=keep_outside)(silhouettes, out=out)


def _check_silhouettes(silhouettes: npt.ArrayLike, tables: ProjectionTables) -> npt.NDArray[np.uint8]:
    masks = np.asarray(silhouettes)
    width, height = tables.image_size
    expected = (len(tables.cameras), height, width)
    if masks.shape != expected:
        raise CarveError(f"carve: silhouettes must have shape {expected} (cameras "
                         f"{[camera.name for camera in tables.cameras]}, height, width), got {masks.shape}")
    if masks.dtype == np.bool_:
        masks = masks.view(np.uint8)
    elif masks.dtype != np.uint8:
        raise CarveError(f"carve: silhouettes must be bool or uint8, got {masks.dtype}")
    return np.ascontiguousarray(masks)


# -- kernels -----------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _project_kernel(rotation, translation, matrix, distortions, xs, ys, zs, width, height, bilinear, out):
    """Sample index of every voxel centre (C order over xs, ys, zs) in one camera; see the module docstring."""
    k1, k2, p1, p2, k3 = distortions[0], distortions[1], distortions[2], distortions[3], distortions[4]
    fx, skew, cx = matrix[0, 0], matrix[0, 1], matrix[0, 2]
    fy, cy = matrix[1, 1], matrix[1, 2]
    ny, nz = ys.shape[0], zs.shape[0]
    for ix in range(xs.shape[0]):
        x = xs[ix]
        for iy in range(ny):
            y = ys[iy]
            # Camera frame = R @ p + t, the x and y terms shared by the whole column.
            bx = rotation[0, 0] * x + rotation[0, 1] * y + translation[0]
            by = rotation[1, 0] * x + rotation[1, 1] * y + translation[1]
            bz = rotation[2, 0] * x + rotation[2, 1] * y + translation[2]
            base = (ix * ny + iy) * nz
            for iz in range(nz):
                z = zs[iz]
                xc = bx + rotation[0, 2] * z
                yc = by + rotation[1, 2] * z
                zc = bz + rotation[2, 2] * z
                index = -1
                if zc > 0.0:
                    xn = xc / zc
                    yn = yc / zc
                    r2 = xn * xn + yn * yn
                    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                    xy = xn * yn
                    xd = xn * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * xn * xn)
                    yd = yn * radial + p1 * (r2 + 2.0 * yn * yn) + 2.0 * p2 * xy
                    u = fx * xd + skew * yd + cx
                    v = fy * yd + cy
                    u_half, v_half = u + 0.5, v + 0.5  # floor of these is the nearest pixel
                    if 0.0 <= u_half < width and 0.0 <= v_half < height:  # False for nan; floor only finite values
                        if bilinear:
                            index = (int(math.floor(v)) + 1) * (width + 1) + int(math.floor(u)) + 1
                        else:
                            index = int(math.floor(v_half)) * width + int(math.floor(u_half))
                out[base + iz] = index


def _build_hierarchy(sample_index: npt.NDArray[np.int32], shape: tuple[int, int, int], width: int) -> _Hierarchy:
    dims = [tuple(-(-n // LEAF_SIZE) for n in shape)]
    while max(dims[-1]) > 1:
        dims.append(tuple(-(-n // 2) for n in dims[-1]))
    level_dims = np.array(dims, np.int64)
    counts = np.prod(level_dims, axis=1)
    level_offset = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    level_size = (LEAF_SIZE << np.arange(len(dims))).astype(np.int64)
    n_views = sample_index.shape[0]
    rects = np.empty((n_views, int(level_offset[-1]), 4), np.int32)
    n_outside = np.zeros((n_views, int(level_offset[-1])), np.int32)
    _hierarchy_kernel(sample_index, shape[0], shape[1], shape[2], width, level_offset, level_dims, rects, n_outside)
    return _Hierarchy(rects, n_outside, level_offset, level_dims, level_size)


@numba.njit(cache=True, nogil=True)
def _hierarchy_kernel(sample_index, nx, ny, nz, width, level_offset, level_dims, rects, n_outside):
    empty = np.iinfo(np.int32).max
    for c in range(sample_index.shape[0]):
        for cell in range(rects.shape[1]):
            rects[c, cell, 0] = empty
            rects[c, cell, 1] = empty
            rects[c, cell, 2] = -1
            rects[c, cell, 3] = -1
        # Leaves from the voxels.
        ly, lz = level_dims[0, 1], level_dims[0, 2]
        for ix in range(nx):
            for iy in range(ny):
                for iz in range(nz):
                    cell = ((ix // LEAF_SIZE) * ly + iy // LEAF_SIZE) * lz + iz // LEAF_SIZE
                    p = sample_index[c, (ix * ny + iy) * nz + iz]
                    if p < 0:
                        n_outside[c, cell] += 1
                        continue
                    col = p % width
                    row = p // width
                    rects[c, cell, 0] = min(rects[c, cell, 0], col)
                    rects[c, cell, 1] = min(rects[c, cell, 1], row)
                    rects[c, cell, 2] = max(rects[c, cell, 2], col)
                    rects[c, cell, 3] = max(rects[c, cell, 3], row)
        # Each coarser level from the one below (empty rectangles merge away in min / max).
        for level in range(1, level_dims.shape[0]):
            cy_n, cz_n = level_dims[level, 1], level_dims[level, 2]
            fx_n, fy_n, fz_n = level_dims[level - 1, 0], level_dims[level - 1, 1], level_dims[level - 1, 2]
            for fx in range(fx_n):
                for fy in range(fy_n):
                    for fz in range(fz_n):
                        child = level_offset[level - 1] + (fx * fy_n + fy) * fz_n + fz
                        parent = level_offset[level] + ((fx // 2) * cy_n + fy // 2) * cz_n + fz // 2
                        n_outside[c, parent] += n_outside[c, child]
                        rects[c, parent, 0] = min(rects[c, parent, 0], rects[c, child, 0])
                        rects[c, parent, 1] = min(rects[c, parent, 1], rects[c, child, 1])
                        rects[c, parent, 2] = max(rects[c, parent, 2], rects[c, child, 2])
                        rects[c, parent, 3] = max(rects[c, parent, 3], rects[c, child, 3])


@numba.njit(cache=True, nogil=True)
def _bilinear_samples_kernel(masks, samples):
    """masks (C, H, W) -> samples (C, H + 1, W + 1) uint8: cell (r, c) = 1 when a pixel (r-1..r, c-1..c) is set."""
    n_views, height, width = masks.shape
    for c in range(n_views):
        for row in range(height + 1):
            above = max(row - 1, 0)
            below = min(row, height - 1)
            previous = False
            for col in range(width):
                column = (masks[c, above, col] != 0) | (masks[c, below, col] != 0)
                samples[c, row, col] = previous | column
                previous = column
            samples[c, row, width] = previous


@numba.njit(cache=True, nogil=True)
def _order_views(fractions, order, keys):
    """Views by ascending foreground fraction (the most restrictive first), by insertion sort into ``order``."""
    for k in range(fractions.shape[0]):
        key = fractions[k]
        j = k
        while j > 0 and keys[j - 1] > key:
            keys[j] = keys[j - 1]
            order[j] = order[j - 1]
            j -= 1
        keys[j] = key
        order[j] = k


@numba.njit(cache=True, nogil=True)
def _carve_dense_kernel(samples, width, sample_index, covered, keep_outside, fractions, order, keys, out):
    """samples (C, Hs*Ws) uint8; sample_index (C, N); out (N,) bool. Every voxel, views most restrictive first."""
    n_views = samples.shape[0]
    n_pixels = samples.shape[1]
    # Foreground share of the pixels the grid covers, estimated on every 4th row and column (1/16 of the image).
    for c in range(n_views):
        count = 0
        for p in range(0, n_pixels, 4 * width):
            for q in range(p, min(p + width, n_pixels), 4):
                count += samples[c, q] != 0
        fractions[c] = 16.0 * count / covered[c]
    _order_views(fractions, order, keys)
    for v in range(sample_index.shape[1]):
        out[v] = _voxel_occupied(samples, sample_index, v, order, -1, keep_outside)


@numba.njit(cache=True, nogil=True, inline="always")
def _voxel_occupied(samples, sample_index, v, order, views, keep_outside):
    """The voxel-centre rule for voxel ``v`` in the views whose bit is set in ``views`` (-1 = all), in ``order``."""
    for k in range(order.shape[0]):
        c = order[k]
        if (views >> c) & 1 == 0:
            continue
        p = sample_index[c, v]
        if p < 0:
            if keep_outside:
                continue
            return False
        if samples[c, p] == 0:
            return False
    return True


@numba.njit(cache=True, nogil=True)
def _carve_hierarchical_kernel(samples, sample_index, rects, n_outside, level_offset, level_dims, level_size,
                               nx, ny, nz, covered, keep_outside, integral, fractions, order, keys, stack, out):
    """samples (C, Hs, Ws) uint8; out (N,) bool. Depth-first over the block octree with an explicit stack."""
    n_views, height, width = samples.shape
    for c in range(n_views):
        for col in range(width + 1):
            integral[c, 0, col] = 0
        for row in range(height):
            running = 0
            integral[c, row + 1, 0] = 0
            for col in range(width):
                running += samples[c, row, col] != 0
                integral[c, row + 1, col + 1] = integral[c, row, col + 1] + running
        fractions[c] = integral[c, height, width] / covered[c]
    _order_views(fractions, order, keys)
    samples_flat = samples.reshape(n_views, height * width)
    out[:] = False

    top = level_dims.shape[0] - 1
    stack[0, 0] = top
    stack[0, 1] = 0
    stack[0, 2] = 0
    stack[0, 3] = 0
    stack[0, 4] = (1 << n_views) - 1
    depth = 1
    while depth > 0:
        depth -= 1
        level, bx, by, bz, active = stack[depth, 0], stack[depth, 1], stack[depth, 2], stack[depth, 3], stack[depth, 4]
        cell = level_offset[level] + (bx * level_dims[level, 1] + by) * level_dims[level, 2] + bz
        undecided = 0
        empty = False
        for k in range(n_views):
            c = order[k]
            if (active >> c) & 1 == 0:
                continue
            col0, row0, col1, row1 = rects[c, cell, 0], rects[c, cell, 1], rects[c, cell, 2], rects[c, cell, 3]
            outside = n_outside[c, cell]
            if col0 > col1:  # every voxel of the block is outside this image
                if keep_outside:
                    continue
                empty = True
                break
            inside = (integral[c, row1 + 1, col1 + 1] - integral[c, row0, col1 + 1]
                      - integral[c, row1 + 1, col0] + integral[c, row0, col0])
            if inside == 0 and (outside == 0 or not keep_outside):
                empty = True
                break
            if inside == (col1 - col0 + 1) * (row1 - row0 + 1) and (outside == 0 or keep_outside):
                continue  # all foreground: this view passes every voxel of the block
            undecided |= 1 << c
        if empty:
            continue  # out is already False there
        size = level_size[level]
        x0, y0, z0 = bx * size, by * size, bz * size
        x1, y1, z1 = min(nx, x0 + size), min(ny, y0 + size), min(nz, z0 + size)
        if undecided == 0:
            for ix in range(x0, x1):
                for iy in range(y0, y1):
                    base = (ix * ny + iy) * nz
                    for iz in range(z0, z1):
                        out[base + iz] = True
            continue
        if level == 0:
            for ix in range(x0, x1):
                for iy in range(y0, y1):
                    base = (ix * ny + iy) * nz
                    for iz in range(z0, z1):
                        out[base + iz] = _voxel_occupied(samples_flat, sample_index, base + iz, order, undecided,
                                                         keep_outside)
            continue
        child_x, child_y, child_z = level_dims[level - 1, 0], level_dims[level - 1, 1], level_dims[level - 1, 2]
        for cx in range(2 * bx, min(2 * bx + 2, child_x)):
            for cy in range(2 * by, min(2 * by + 2, child_y)):
                for cz in range(2 * bz, min(2 * bz + 2, child_z)):
                    stack[depth, 0] = level - 1
                    stack[depth, 1] = cx
                    stack[depth, 2] = cy
                    stack[depth, 3] = cz
                    stack[depth, 4] = undecided
                    depth += 1
