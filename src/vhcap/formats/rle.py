"""Run-length wire format of (partial) voxel hulls, and their merge by bitwise AND (METHOD.md step 6).

A client carves its partial hull from its own views, encodes it with :func:`encode` and sends the bytes (one raw
ZeroMQ frame); the server checks and decodes each with :func:`decode`, or ANDs them straight into the full hull with
:func:`merge`, or into the full hull's buffer with :func:`merge_encoded` (on the runs, with no grid in between).
Nothing in a buffer is trusted: every length is checked against the grid the receiver expects before anything is
allocated or written, decoding is bounded by that grid's voxel count, and a buffer that does not add up raises
:class:`RLEError` naming the field.

Format version 1, little-endian, a 96-byte header then the payload:

====== ====== ====================================================================================
offset bytes  field
====== ====== ====================================================================================
0      4      magic ``b"VXRL"``
4      2      version (1)
6      2      flags (0; reserved)
8      12     grid shape nx, ny, nz (uint32 each)
20     8      n_voxels = nx * ny * nz (uint64)
28     8      n_occupied, the number of occupied voxels (uint64)
36     4      n_runs (uint32)
40     4      payload_length in bytes (uint32)
44     48     grid box lower x, y, z then upper x, y, z (float64, world metres)
92     4      crc32 (zlib) of header bytes 0..91 followed by the payload
====== ====== ====================================================================================

The payload is ``n_runs`` run lengths as unsigned LEB128 varints, counting voxels in :mod:`vhcap.formats.grid`'s voxel order
(C order of ``(nx, ny, nz)``, z fastest); runs alternate empty, occupied, empty, ..., starting with an empty run that
may be 0 long; every later run is at least 1 long, and the runs add up to ``n_voxels``.
"""

from __future__ import annotations

import logging
import struct
import zlib
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numba
import numpy as np
import numpy.typing as npt

from vhcap.formats.grid import VoxelGrid

logger = logging.getLogger(__name__)

RLE_MAGIC = b"VXRL"
RLE_VERSION = 1
_HEADER = struct.Struct("<4sHH3IQQII6dI")
HEADER_SIZE = _HEADER.size  # 96
_CRC_OFFSET = HEADER_SIZE - 4
#: Run lengths are below 2^30 (the grid's voxel limit), so no valid varint is longer than this.
_MAX_VARINT_BYTES = 5

# Error codes of the payload kernels; _PAYLOAD_ERRORS says what each means.
_OK, _TRUNCATED, _VARINT_TOO_LONG, _ZERO_RUN, _TOO_MANY_VOXELS, _TOO_FEW_VOXELS, _RUN_COUNT, _OCCUPIED_COUNT, \
    _TRAILING = range(9)
_PAYLOAD_ERRORS = {
    _TRUNCATED: "a run length is cut off at the end of the payload",
    _VARINT_TOO_LONG: f"a run length is longer than {_MAX_VARINT_BYTES} bytes",
    _ZERO_RUN: "a run after the first is 0 voxels long",
    _TOO_MANY_VOXELS: "the runs add up to more voxels than the grid holds",
    _TOO_FEW_VOXELS: "the runs add up to fewer voxels than the grid holds",
    _RUN_COUNT: "the payload holds a different number of runs than n_runs says",
    _OCCUPIED_COUNT: "the occupied runs do not add up to n_occupied",
    _TRAILING: "bytes are left over after the last run",
}


class RLEError(ValueError):
    """A run-length buffer that is malformed, corrupt, or for another grid."""


@dataclass(frozen=True)
class RLEHeader:
    """The checked header of a run-length buffer."""

    version: int
    shape: tuple[int, int, int]
    n_voxels: int
    n_occupied: int
    n_runs: int
    payload_length: int
    lower: tuple[float, float, float]
    upper: tuple[float, float, float]


def encode(occupancy: npt.ArrayLike, grid: VoxelGrid) -> bytes:
    """The run-length buffer of ``occupancy`` (bool ndarray of shape grid.shape), header and payload."""
    occupied = np.ascontiguousarray(grid.check_occupancy(occupancy, "rle.encode: occupancy")).reshape(-1)
    flat = occupied.view(np.uint8)
    # Worst case: alternating voxels, one byte per run, plus a leading empty run of length 0.
    payload = np.empty(flat.size + 1, np.uint8)
    n_words = flat.size // 8
    n_bytes, n_runs, n_occupied = _encode_kernel(flat, flat[: 8 * n_words].view(np.uint64), payload)
    return _packed(grid, payload[:n_bytes].tobytes(), n_runs, n_occupied)


def _packed(grid: VoxelGrid, payload_bytes: bytes, n_runs: int, n_occupied: int) -> bytes:
    """Header (with its crc32) and payload: the one place a buffer is put together."""
    header = _HEADER.pack(RLE_MAGIC, RLE_VERSION, 0, *grid.shape, grid.n_voxels, n_occupied, n_runs,
                          len(payload_bytes), *grid.lower.tolist(), *grid.upper.tolist(), 0)
    crc = zlib.crc32(payload_bytes, zlib.crc32(header[:_CRC_OFFSET]))
    return header[:_CRC_OFFSET] + struct.pack("<I", crc) + payload_bytes


def read_header(buffer: Any, grid: VoxelGrid | None = None) -> RLEHeader:
    """Check a buffer's header (and its checksum over header and payload) and return it; with ``grid``, check that it
    was written for that grid. Raises :class:`RLEError` naming the field."""
    data = _as_bytes(buffer)
    if len(data) < HEADER_SIZE:
        raise RLEError(f"rle buffer: {len(data)} bytes is shorter than the {HEADER_SIZE}-byte header")
    (magic, version, flags, nx, ny, nz, n_voxels, n_occupied, n_runs, payload_length,
     *box, crc) = _HEADER.unpack_from(data, 0)
    if magic != RLE_MAGIC:
        raise RLEError(f"rle buffer: magic {magic!r} is not {RLE_MAGIC!r} (not a vhcap hull buffer)")
    if version != RLE_VERSION:
        raise RLEError(f"rle buffer: version {version}, this vhcap reads version {RLE_VERSION}")
    if flags != 0:
        raise RLEError(f"rle buffer: flags {flags:#06x}, version {RLE_VERSION} defines none")
    if payload_length != len(data) - HEADER_SIZE:
        raise RLEError(f"rle buffer: payload_length {payload_length} but {len(data) - HEADER_SIZE} bytes follow "
                       f"the header (truncated or padded?)")
    actual_crc = zlib.crc32(data[HEADER_SIZE:], zlib.crc32(data[:_CRC_OFFSET]))
    if actual_crc != crc:
        raise RLEError(f"rle buffer: crc32 {actual_crc:#010x} of header and payload does not match the stored "
                       f"{crc:#010x} (corrupt)")
    if n_voxels != nx * ny * nz or n_voxels == 0:
        raise RLEError(f"rle buffer: n_voxels {n_voxels} does not match the shape {nx} x {ny} x {nz}")
    if n_occupied > n_voxels:
        raise RLEError(f"rle buffer: n_occupied {n_occupied} exceeds n_voxels {n_voxels}")
    if not 1 <= n_runs <= min(payload_length, n_voxels + 1):
        raise RLEError(f"rle buffer: n_runs {n_runs} is impossible for {n_voxels} voxels in {payload_length} "
                       f"payload bytes")
    header = RLEHeader(version=version, shape=(nx, ny, nz), n_voxels=n_voxels, n_occupied=n_occupied, n_runs=n_runs,
                       payload_length=payload_length, lower=tuple(box[:3]), upper=tuple(box[3:]))
    if grid is not None:
        if header.shape != grid.shape:
            raise RLEError(f"rle buffer: grid shape {header.shape}, expected {grid.shape}")
        if header.lower != tuple(grid.lower.tolist()) or header.upper != tuple(grid.upper.tolist()):
            raise RLEError(f"rle buffer: grid box {header.lower}..{header.upper}, expected "
                           f"{tuple(grid.lower.tolist())}..{tuple(grid.upper.tolist())}")
    return header


def check(buffer: Any, grid: VoxelGrid) -> RLEHeader:
    """Check a whole buffer, header and payload, for ``grid`` without decoding it (the server checks each client's
    hull on arrival); raises :class:`RLEError` naming what is wrong."""
    return _checked(buffer, grid)[0]


def decode(buffer: Any, grid: VoxelGrid, *, out: npt.NDArray[np.bool_] | None = None) -> npt.NDArray[np.bool_]:
    """The occupancy (bool ndarray of shape grid.shape) in a run-length buffer written for ``grid``.

    ``out``, if given, receives it. The whole buffer is checked before ``out`` is written.
    """
    header, payload = _checked(buffer, grid)
    target = _target(out, grid)
    _apply_kernel(payload, header.n_runs, target.reshape(-1), False)
    return target


def merge(
    buffers: Iterable[Any], grid: VoxelGrid, *, out: npt.NDArray[np.bool_] | None = None
) -> npt.NDArray[np.bool_]:
    """The bitwise AND of the partial hulls in ``buffers`` (one or more run-length buffers of ``grid``).

    Every buffer is checked before its runs touch the result; a bad one raises :class:`RLEError` saying which.
    """
    target: npt.NDArray[np.bool_] | None = None
    for number, buffer in enumerate(buffers):
        header, payload = _checked_part(buffer, grid, "rle.merge", number)
        if target is None:
            target = _target(out, grid)
            _apply_kernel(payload, header.n_runs, target.reshape(-1), False)
        else:
            _apply_kernel(payload, header.n_runs, target.reshape(-1), True)
    if target is None:
        raise RLEError("rle.merge: no partial hulls given")
    return target


def merge_encoded(buffers: Iterable[Any], grid: VoxelGrid) -> bytes:
    """The run-length buffer of the bitwise AND of the partial hulls in ``buffers`` (one or more run-length buffers
    of ``grid``), intersected run by run without decoding them to a grid.

    The bytes equal ``encode(merge(buffers, grid), grid)`` (runs in their shortest varints, so one buffer comes back
    re-encoded), and every buffer is checked as :func:`merge` checks it, raising :class:`RLEError` with the same
    message after ``rle.merge_encoded: partial hull N:``. The work is in the buffers' run counts, not the grid's
    voxel count.
    """
    checked = [_checked_part(buffer, grid, "rle.merge_encoded", number) for number, buffer in enumerate(buffers)]
    if not checked:
        raise RLEError("rle.merge_encoded: no partial hulls given")
    payloads = np.concatenate([payload for _, payload in checked])
    starts = np.cumsum([0] + [header.payload_length for header, _ in checked[:-1]], dtype=np.int64)
    n_runs = np.array([header.n_runs for header, _ in checked], np.int64)
    # The AND has at most as many occupied runs as all the buffers together, each after an empty run, plus a last
    # empty run; a run length takes at most _MAX_VARINT_BYTES.
    out = np.empty(_MAX_VARINT_BYTES * (int(n_runs.sum()) + 1), np.uint8)
    n_bytes, n_runs_out, n_occupied = _merge_kernel(payloads, starts, n_runs, grid.n_voxels, out)
    return _packed(grid, out[:n_bytes].tobytes(), n_runs_out, n_occupied)


def _checked_part(buffer: Any, grid: VoxelGrid, caller: str, number: int
                  ) -> tuple[RLEHeader, npt.NDArray[np.uint8]]:
    try:
        return _checked(buffer, grid)
    except RLEError as exc:
        raise RLEError(f"{caller}: partial hull {number}: {exc}") from None


def _checked(buffer: Any, grid: VoxelGrid) -> tuple[RLEHeader, npt.NDArray[np.uint8]]:
    header = read_header(buffer, grid)
    data = _as_bytes(buffer)
    payload = np.frombuffer(data, np.uint8, count=header.payload_length, offset=HEADER_SIZE)
    code = _validate_kernel(payload, header.n_runs, header.n_voxels, header.n_occupied)
    if code != _OK:
        raise RLEError(f"rle buffer: payload: {_PAYLOAD_ERRORS[code]} (n_runs {header.n_runs}, "
                       f"n_voxels {header.n_voxels}, n_occupied {header.n_occupied})")
    return header, payload


def _target(out: npt.NDArray[np.bool_] | None, grid: VoxelGrid) -> npt.NDArray[np.bool_]:
    if out is None:
        return np.empty(grid.shape, np.bool_)
    if not isinstance(out, np.ndarray) or out.shape != grid.shape or out.dtype != np.bool_ \
            or not out.flags.c_contiguous or not out.flags.writeable:
        raise RLEError(f"rle: out must be a writeable C-contiguous bool array of shape {grid.shape}")
    return out


def _as_bytes(buffer: Any) -> memoryview:
    try:
        view = memoryview(buffer)
    except TypeError:
        raise RLEError(f"rle buffer: expected bytes or another buffer, got {type(buffer).__name__}") from None
    if not view.c_contiguous:
        raise RLEError("rle buffer: expected a contiguous buffer")
    if view.ndim != 1 or view.itemsize != 1:
        view = view.cast("B")
    return view


# -- kernels -----------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _put_varint(payload, position, value):
    while value >= 0x80:
        payload[position] = (value & 0x7F) | 0x80
        value >>= 7
        position += 1
    payload[position] = value
    return position + 1


@numba.njit(cache=True, nogil=True)
def _encode_kernel(flat, words, payload):
    """flat (N,) uint8 0/1; words, its first N // 8 * 8 bytes as uint64. Returns (bytes, runs, occupied voxels)."""
    n = flat.shape[0]
    all_ones = np.uint64(0x0101010101010101)
    position = 0
    n_runs = 0
    n_occupied = 0
    value = 0  # the first run is empty
    run = 0
    i = 0
    while i < n:
        # Skip whole words of the current value: most of a hull's grid is long runs.
        if i % 8 == 0 and i + 8 <= n:
            word = words[i // 8]
            if (value == 0 and word == 0) or (value == 1 and word == all_ones):
                run += 8
                i += 8
                continue
        if flat[i] == value:
            run += 1
        else:
            position = _put_varint(payload, position, run)
            n_runs += 1
            if value == 1:
                n_occupied += run
            value = 1 - value
            run = 1
        i += 1
    position = _put_varint(payload, position, run)
    n_runs += 1
    if value == 1:
        n_occupied += run
    return position, n_runs, n_occupied


@numba.njit(cache=True, nogil=True)
def _validate_kernel(payload, n_runs, n_voxels, n_occupied):
    """Parse every run without writing anything; returns an error code (0 = the payload adds up)."""
    position = 0
    total = 0
    occupied = 0
    runs = 0
    length = payload.shape[0]
    while position < length:
        value = 0
        shift = 0
        while True:
            if position >= length:
                return _TRUNCATED
            if shift >= 7 * _MAX_VARINT_BYTES:
                return _VARINT_TOO_LONG
            byte = int(payload[position])
            position += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                break
        if value == 0 and runs > 0:
            return _ZERO_RUN
        if value > n_voxels - total:
            return _TOO_MANY_VOXELS
        if runs % 2 == 1:
            occupied += value
        total += value
        runs += 1
        if total == n_voxels:
            break
    if position < length:
        return _TRAILING
    if total < n_voxels:
        return _TOO_FEW_VOXELS
    if runs != n_runs:
        return _RUN_COUNT
    if occupied != n_occupied:
        return _OCCUPIED_COUNT
    return _OK


@numba.njit(cache=True, nogil=True)
def _apply_kernel(payload, n_runs, out, and_into):
    """Write a validated payload's runs into out (N,): set every voxel, or with and_into only clear the empty runs."""
    position = 0
    voxel = 0
    for run in range(n_runs):
        value, position = _get_varint(payload, position)
        if run % 2 == 0:
            out[voxel:voxel + value] = False
        elif not and_into:
            out[voxel:voxel + value] = True
        voxel += value


@numba.njit(cache=True, nogil=True)
def _get_varint(payload, position):
    """The validated run length at payload[position]: (value, the position after it)."""
    value = 0
    shift = 0
    while True:
        byte = int(payload[position])
        position += 1
        value |= (byte & 0x7F) << shift
        shift += 7
        if byte < 0x80:
            return value, position


@numba.njit(cache=True, nogil=True)
def _next_interval(payloads, positions, runs_left, voxels, k):
    """Payload k's next occupied interval [start, end) of voxels, reading an empty and an occupied run from
    positions[k] on (and advancing positions[k], runs_left[k], voxels[k]); (-1, -1) when no occupied run is left."""
    if runs_left[k] < 2:  # at most the last empty run is left
        return -1, -1
    empty, position = _get_varint(payloads, positions[k])
    occupied, position = _get_varint(payloads, position)
    positions[k] = position
    runs_left[k] -= 2
    start = voxels[k] + empty
    voxels[k] = start + occupied
    return start, start + occupied


@numba.njit(cache=True, nogil=True)
def _merge_kernel(payloads, starts_of_payloads, n_runs, n_voxels, out):
    """The AND of K validated payloads, written to ``out`` as the canonical payload; returns (bytes, runs, occupied
    voxels). payloads, the K payloads end to end (uint8); starts_of_payloads (K,) int64, where each begins in it;
    n_runs (K,) int64, each one's run count.

    Walks every payload's occupied intervals [start, end) at once: the overlap of the current intervals is occupied
    in all, and the one that ends first is done with. Each step drops one interval, so the work is K times the
    total run count. Overlaps are never adjacent, so need no coalescing: voxels end - 1 and end both occupied in every
    payload lie in one interval of each (a valid payload's occupied runs are separated by empty runs of at least 1),
    so in one overlap.
    """
    n_parts = n_runs.shape[0]
    positions = starts_of_payloads.copy()
    runs_left = n_runs.copy()
    voxels = np.zeros(n_parts, np.int64)
    starts = np.empty(n_parts, np.int64)
    ends = np.empty(n_parts, np.int64)
    position = 0
    n_runs_out = 0
    n_occupied = 0
    written_to = 0  # the voxels before this are in runs written to out
    exhausted = False
    for k in range(n_parts):
        starts[k], ends[k] = _next_interval(payloads, positions, runs_left, voxels, k)
        if ends[k] < 0:
            exhausted = True
    while not exhausted:
        lo = starts[0]
        hi = ends[0]
        first_done = 0
        for k in range(1, n_parts):
            lo = max(lo, starts[k])
            if ends[k] < hi:
                hi = ends[k]
                first_done = k
        if lo < hi:
            position = _put_varint(out, position, lo - written_to)
            position = _put_varint(out, position, hi - lo)
            n_runs_out += 2
            n_occupied += hi - lo
            written_to = hi
        starts[first_done], ends[first_done] = _next_interval(payloads, positions, runs_left, voxels, first_done)
        exhausted = ends[first_done] < 0
    if written_to < n_voxels:
        position = _put_varint(out, position, n_voxels - written_to)
        n_runs_out += 1
    return position, n_runs_out, n_occupied
