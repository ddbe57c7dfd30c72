"""The voxel grid of the capture box (METHOD.md step 6), and the hull helpers the viewer and the fitter use.

Conventions:

- the box is axis-aligned in world metres, ``lower`` to ``upper``; the grid splits it into ``shape = (nx, ny, nz)``
  equal voxels, so a voxel's size is ``(upper - lower) / shape`` per axis (voxels need not be cubes);
- voxel ``(ix, iy, iz)`` has its centre at ``lower + (index + 0.5) * voxel_size``;
- an occupancy is an ``ndarray of shape (nx, ny, nz)`` of bool indexed ``[ix, iy, iz]``; its *voxel order* is NumPy's
  C order of that array: flat index ``(ix * ny + iy) * nz + iz``, z fastest. Projection tables, the carving kernels and
  the run-length wire format (:mod:`vhcap.formats.rle`) all use this order.

The studio's default box is x, y in [-1.2, 1.2] m and z in [0, 2.2] m (floor at z = 0, volume centred on the origin).
"""

from __future__ import annotations

import logging
import numbers
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import numpy.typing as npt

logger = logging.getLogger(__name__)

#: The studio's capture box in world metres (METHOD.md "Studio").
STUDIO_BOX_LOWER: tuple[float, float, float] = (-1.2, -1.2, 0.0)
STUDIO_BOX_UPPER: tuple[float, float, float] = (1.2, 1.2, 2.2)

#: Grids larger than this are refused: 1024^3 voxels is already 1 GiB of bool occupancy.
MAX_VOXELS = 1 << 30


class GridError(ValueError):
    """A voxel grid or an occupancy array that does not fit its grid."""


@dataclass(frozen=True, eq=False)
class VoxelGrid:
    """A regular grid over an axis-aligned box: ``lower`` / ``upper`` corners in world metres, ``shape`` voxels."""

    lower: npt.NDArray[np.float64]  # (3,) world metres
    upper: npt.NDArray[np.float64]  # (3,) world metres
    shape: tuple[int, int, int]  # (nx, ny, nz)

    def __post_init__(self) -> None:
        lower = _box_corner(self.lower, "lower")
        upper = _box_corner(self.upper, "upper")
        if not (upper > lower).all():
            raise GridError(f"voxel grid: upper {upper.tolist()} must exceed lower {lower.tolist()} on every axis")
        shape = _grid_shape(self.shape)
        object.__setattr__(self, "lower", lower)
        object.__setattr__(self, "upper", upper)
        object.__setattr__(self, "shape", shape)

    @classmethod
    def studio(cls, resolution: int | tuple[int, int, int] = 64) -> VoxelGrid:
        """The studio's capture box (:data:`STUDIO_BOX_LOWER` .. :data:`STUDIO_BOX_UPPER`) at ``resolution``.

        ``resolution`` is N for N^3 voxels, or (nx, ny, nz).
        """
        return cls(lower=np.array(STUDIO_BOX_LOWER), upper=np.array(STUDIO_BOX_UPPER), shape=resolution)

    # -- sizes -------------------------------------------------------------------------------------

    @property
    def n_voxels(self) -> int:
        nx, ny, nz = self.shape
        return nx * ny * nz

    @property
    def voxel_size(self) -> npt.NDArray[np.float64]:
        """ndarray of shape (3,): edge lengths of one voxel in metres, (x, y, z)."""
        return (self.upper - self.lower) / np.array(self.shape, np.float64)

    @property
    def voxel_volume(self) -> float:
        """Volume of one voxel in cubic metres."""
        return float(np.prod(self.voxel_size))

    # -- coordinates -------------------------------------------------------------------------------

    def axis_centres(self, axis: int) -> npt.NDArray[np.float64]:
        """ndarray of shape (shape[axis],): voxel centre coordinates along one axis (0 = x, 1 = y, 2 = z)."""
        n = self.shape[axis]
        return self.lower[axis] + (np.arange(n, dtype=np.float64) + 0.5) * self.voxel_size[axis]

    def centres(self, start: int = 0, stop: int | None = None) -> npt.NDArray[np.float64]:
        """centres_in_world, ndarray of shape (stop - start, 3): voxel centres ``start`` .. ``stop`` in voxel order.

        The whole grid by default; a slice keeps memory bounded for fine grids (256^3 centres are 400 MB).
        """
        stop = self.n_voxels if stop is None else stop
        if not 0 <= start <= stop <= self.n_voxels:
            raise GridError(f"voxel grid {self.shape}: centre range {start}..{stop} is outside 0..{self.n_voxels}")
        flat = np.arange(start, stop, dtype=np.int64)
        return self.centres_of(np.stack(np.unravel_index(flat, self.shape), axis=-1))

    def centres_of(self, voxel_indices: npt.ArrayLike) -> npt.NDArray[np.float64]:
        """ndarray of shape (..., 3) of integer (ix, iy, iz) -> centres_in_world, ndarray of shape (..., 3)."""
        indices = np.asarray(voxel_indices)
        if indices.ndim == 0 or indices.shape[-1] != 3:
            raise GridError(f"voxel indices: expected an array of shape (..., 3), got {indices.shape}")
        return self.lower + (indices.astype(np.float64) + 0.5) * self.voxel_size

    def voxel_of(self, points_in_world: npt.ArrayLike) -> tuple[npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
        """The voxel containing each point: (indices, ndarray of shape (..., 3) (ix, iy, iz); inside, (...) bool).

        A point on a face between two voxels belongs to the upper one; points outside the box (or not finite) get
        ``inside = False`` and indices clipped into the grid.
        """
        points = np.asarray(points_in_world, dtype=np.float64)
        if points.ndim == 0 or points.shape[-1] != 3:
            raise GridError(f"points_in_world: expected an array of shape (..., 3), got {points.shape}")
        with np.errstate(invalid="ignore"):
            scaled = np.floor((points - self.lower) / self.voxel_size)
            shape = np.array(self.shape)
            inside = np.all((scaled >= 0) & (scaled < shape), axis=-1)
        indices = np.clip(np.nan_to_num(scaled, nan=0.0, posinf=0.0, neginf=0.0), 0, shape - 1).astype(np.int64)
        return indices, inside

    def check_occupancy(self, occupancy: Any, what: str = "occupancy") -> npt.NDArray[np.bool_]:
        """``occupancy`` as a bool ndarray of shape :attr:`shape`, or a :class:`GridError` naming ``what``."""
        array = np.asarray(occupancy)
        if array.shape != self.shape:
            raise GridError(f"{what}: expected shape {self.shape} (the grid's), got {array.shape}")
        if array.dtype != np.bool_:
            if array.dtype.kind not in "biu":
                raise GridError(f"{what}: expected a bool array, got dtype {array.dtype}")
            array = array != 0
        return array

    # -- value semantics (fields hold arrays) ---------------------------------------------------------

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, VoxelGrid):
            return NotImplemented
        return (self.shape == other.shape and np.array_equal(self.lower, other.lower)
                and np.array_equal(self.upper, other.upper))

    def __hash__(self) -> int:
        return hash((self.shape, self.lower.tobytes(), self.upper.tobytes()))

    def __repr__(self) -> str:
        return f"VoxelGrid(lower={self.lower.tolist()}, upper={self.upper.tolist()}, shape={self.shape})"


# -- helpers for the viewer and the fitter ---------------------------------------------------------


def occupied_centres(grid: VoxelGrid, occupancy: npt.ArrayLike, *, surface: bool = False) -> npt.NDArray[np.float64]:
    """centres_in_world, ndarray of shape (M, 3): the centres of the occupied voxels, in voxel order.

    With ``surface``, only those with an empty face neighbour or on the grid's border: what a viewer of the hull can
    see (a quarter to a half of a person's voxels at 128^3), the inside hidden behind it anyway.
    """
    occupied = np.ascontiguousarray(grid.check_occupancy(occupancy))
    out = np.empty((int(np.count_nonzero(occupied)), 3), np.float64)
    nz = occupied.shape[2]
    # A row along z of a multiple of 8 voxels is looked at in 64-bit words first, so that empty rows (most of the
    # box) cost an eighth; other grids look at every voxel.
    words = occupied.reshape(-1, nz).view(np.uint64) if nz % 8 == 0 else np.zeros((occupied.shape[0] * occupied.shape[1], 0), np.uint64)
    count = _centres_kernel(occupied, words, grid.lower.astype(np.float64), grid.voxel_size.astype(np.float64),
                            surface, out)
    return out[:count]


@numba.njit(cache=True, nogil=True)
def _centres_kernel(occupied, row_words, lower, size, surface, out):
    """Write the centres of the occupied (with ``surface``: face-exposed) voxels into ``out`` in voxel order; returns
    how many. ``row_words`` (nx * ny, nz / 8) holds each z row as uint64 words, or no columns where nz % 8 != 0."""
    nx, ny, nz = occupied.shape
    count = 0
    for ix in range(nx):
        for iy in range(ny):
            row = ix * ny + iy
            if row_words.shape[1] > 0:
                empty = True
                for w in range(row_words.shape[1]):
                    if row_words[row, w] != 0:
                        empty = False
                        break
                if empty:
                    continue
            for iz in range(nz):
                if not occupied[ix, iy, iz]:
                    continue
                if surface and 0 < ix < nx - 1 and 0 < iy < ny - 1 and 0 < iz < nz - 1 \
                        and occupied[ix - 1, iy, iz] and occupied[ix + 1, iy, iz] and occupied[ix, iy - 1, iz] \
                        and occupied[ix, iy + 1, iz] and occupied[ix, iy, iz - 1] and occupied[ix, iy, iz + 1]:
                    continue
                out[count, 0] = lower[0] + (ix + 0.5) * size[0]
                out[count, 1] = lower[1] + (iy + 0.5) * size[1]
                out[count, 2] = lower[2] + (iz + 0.5) * size[2]
                count += 1
    return count


def occupancy_at(grid: VoxelGrid, occupancy: npt.ArrayLike, points_in_world: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """For points of shape (..., 3): ndarray of shape (...) bool, whether the voxel holding each point is occupied.

    Points outside the box are not occupied (the fitter's volume samples may leave it).
    """
    occupied = grid.check_occupancy(occupancy)
    indices, inside = grid.voxel_of(points_in_world)
    return inside & occupied[indices[..., 0], indices[..., 1], indices[..., 2]]


def surface_voxels(occupancy: npt.ArrayLike) -> npt.NDArray[np.bool_]:
    """Occupied voxels with at least one empty 6-neighbour (or on the grid's border): the hull's shell, same shape."""
    occupied = np.asarray(occupancy, dtype=bool)
    if occupied.ndim != 3:
        raise GridError(f"occupancy: expected a 3D array, got shape {occupied.shape}")
    # A voxel is interior when all six neighbours are occupied; the padding counts as empty.
    padded = np.pad(occupied, 1, constant_values=False)
    interior = occupied.copy()
    for axis in range(3):
        for step in (-1, 1):
            interior &= np.roll(padded, step, axis=axis)[1:-1, 1:-1, 1:-1]
    return occupied & ~interior


# -- input checks -----------------------------------------------------------------------------------


def _box_corner(value: Any, field: str) -> npt.NDArray[np.float64]:
    try:
        corner = np.array(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise GridError(f"voxel grid: {field}: expected three numbers, got {value!r}") from None
    if corner.shape != (3,) or not np.isfinite(corner).all():
        raise GridError(f"voxel grid: {field}: expected three finite numbers, got {value!r}")
    corner.setflags(write=False)
    return corner


def _grid_shape(value: Any) -> tuple[int, int, int]:
    values = (value, value, value) if isinstance(value, numbers.Integral) else value
    try:
        nx, ny, nz = values
    except (TypeError, ValueError):
        raise GridError(f"voxel grid: shape: expected N or (nx, ny, nz), got {value!r}") from None
    shape = []
    for n in (nx, ny, nz):
        if isinstance(n, (bool, np.bool_)) or not isinstance(n, numbers.Integral) or n <= 0:
            raise GridError(f"voxel grid: shape: expected positive integers, got {value!r}")
        shape.append(int(n))
    if shape[0] * shape[1] * shape[2] > MAX_VOXELS:
        raise GridError(f"voxel grid: shape {tuple(shape)} has more than {MAX_VOXELS} voxels")
    return shape[0], shape[1], shape[2]


def floor_box(rig, *, height: float = 2.2, margin: float = 0.1) -> tuple[list[float], list[float]]:
    """The capture box a rig covers: over the floor area every camera sees, at the floor and at ``height``
    (found on a 5 cm lattice, shrunk by ``margin``); ``(lower, upper)`` corners in world metres."""
    return floor_box_of(rig.cameras, height=height, margin=margin)


def floor_box_of(cameras, *, height: float = 2.2, margin: float = 0.1) -> tuple[list[float], list[float]]:
    """:func:`floor_box` of a sequence of cameras."""
    xs, ys = np.meshgrid(np.linspace(-6, 6, 241), np.linspace(-6, 6, 241))
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    seen = np.ones(len(pts), bool)
    for cam in cameras:
        for z in (0.0, height):  # the box's top must be in view too
            pz = pts + [0, 0, z]
            uv = cam.project(pz)
            w, h = cam.size
            seen &= (cam.depth(pz) > 0) & (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
    if not seen.any():
        raise ValueError("no floor area is seen by every camera of the rig; give --bounds")
    lo, hi = pts[seen, :2].min(axis=0) + margin, pts[seen, :2].max(axis=0) - margin
    return [float(lo[0]), float(lo[1]), 0.0], [float(hi[0]), float(hi[1]), height]
