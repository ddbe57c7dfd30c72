"""The run-length wire format: round trips (property tests), every corruption refused, merge = AND = all views."""

from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid
from vhcap.stages.carve import build_projection_tables, carve

PROPERTY = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def grid_of(shape) -> VoxelGrid:
    return VoxelGrid(lower=(-1.0, -1.0, 0.0), upper=(1.0, 1.0, 2.0), shape=shape)


@st.composite
def occupancies(draw):
    """A grid and an occupancy of it: noise of any density, blocks (long runs), or all one value."""
    shape = tuple(draw(st.integers(1, 12)) for _ in range(3))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    kind = draw(st.sampled_from(["noise", "blocks", "empty", "full"]))
    if kind == "noise":
        occupancy = rng.random(shape) < draw(st.floats(0.0, 1.0))
    elif kind == "blocks":
        occupancy = np.zeros(shape, bool)
        for _ in range(draw(st.integers(1, 4))):
            lo = [int(rng.integers(0, n)) for n in shape]
            hi = [int(rng.integers(a, n + 1)) for a, n in zip(lo, shape)]
            occupancy[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]] = True
    else:
        occupancy = np.full(shape, kind == "full")
    return grid_of(shape), occupancy


def rebuild(buffer: bytes, *, payload: bytes | None = None, **fields) -> bytes:
    """A buffer with header fields or payload replaced and a correct crc: inconsistent content, not corruption."""
    names = ["magic", "version", "flags", "nx", "ny", "nz", "n_voxels", "n_occupied", "n_runs", "payload_length",
             "x0", "y0", "z0", "x1", "y1", "z1", "crc"]
    values = dict(zip(names, struct.unpack_from("<4sHH3IQQII6dI", buffer)))
    payload = buffer[rle.HEADER_SIZE:] if payload is None else payload
    values["payload_length"] = len(payload)
    values.update(fields)
    header = struct.pack("<4sHH3IQQII6dI", *[values[name] for name in names])[:-4]
    return header + struct.pack("<I", zlib.crc32(payload, zlib.crc32(header))) + payload


# -- round trips ---------------------------------------------------------------------------------------------


@PROPERTY
@given(occupancies())
def test_decode_of_encode_is_the_identity(case):
    grid, occupancy = case
    buffer = rle.encode(occupancy, grid)
    decoded = rle.decode(buffer, grid)
    assert decoded.dtype == np.bool_ and decoded.shape == grid.shape
    assert np.array_equal(decoded, occupancy)
    header = rle.read_header(buffer, grid)
    assert header.n_occupied == occupancy.sum()
    assert header.shape == grid.shape and header.payload_length == len(buffer) - rle.HEADER_SIZE
    # Also from a memoryview (a zmq frame's buffer) and into a reused array.
    out = np.ones(grid.shape, bool)
    assert rle.decode(memoryview(buffer), grid, out=out) is out
    assert np.array_equal(out, occupancy)


@PROPERTY
@given(occupancies(), st.integers(0, 2**32 - 1))
def test_merge_is_the_bitwise_and(case, seed):
    grid, first = case
    rng = np.random.default_rng(seed)
    second = first & (rng.random(grid.shape) < 0.7) | (rng.random(grid.shape) < 0.1)
    third = rng.random(grid.shape) < 0.8
    merged = rle.merge([rle.encode(hull, grid) for hull in (first, second, third)], grid)
    assert np.array_equal(merged, first & second & third)
    assert np.array_equal(rle.merge([rle.encode(first, grid)], grid), first)


def test_runs_are_compact_for_a_hull_like_occupancy():
    grid = grid_of((64, 64, 64))
    occupancy = np.zeros(grid.shape, bool)
    occupancy[20:40, 25:35, 5:60] = True
    buffer = rle.encode(occupancy, grid)
    assert len(buffer) < rle.HEADER_SIZE + 3 * 2 * 20 * 10  # two runs a column, at most 3 bytes each
    assert np.array_equal(rle.decode(buffer, grid), occupancy)


# -- everything wrong is refused -------------------------------------------------------------------------------


@PROPERTY
@given(occupancies(), st.data())
def test_truncated_or_flipped_buffers_raise(case, data):
    grid, occupancy = case
    buffer = rle.encode(occupancy, grid)
    cut = data.draw(st.integers(0, len(buffer) - 1))
    with pytest.raises(rle.RLEError):
        rle.decode(buffer[:cut], grid)
    with pytest.raises(rle.RLEError):
        rle.decode(buffer + b"\x00", grid)
    position = data.draw(st.integers(0, len(buffer) - 1))
    bit = data.draw(st.integers(0, 7))
    flipped = bytearray(buffer)
    flipped[position] ^= 1 << bit
    out = np.zeros(grid.shape, bool)
    with pytest.raises(rle.RLEError):
        rle.decode(bytes(flipped), grid, out=out)
    assert not out.any()  # nothing written before the check failed


@PROPERTY
@given(st.binary(min_size=0, max_size=300), st.integers(1, 8))
def test_random_bytes_raise_a_clear_error(junk, n):
    grid = grid_of((n, n, n))
    with pytest.raises(rle.RLEError, match="rle buffer"):
        rle.decode(junk, grid)
    with pytest.raises(rle.RLEError, match="rle buffer"):
        rle.decode(rle.RLE_MAGIC + junk, grid)


def test_a_buffer_for_another_grid_is_refused_before_anything_is_allocated():
    grid = grid_of((4, 5, 6))
    buffer = rle.encode(np.ones(grid.shape, bool), grid)
    with pytest.raises(rle.RLEError, match=r"grid shape \(4, 5, 6\), expected \(6, 5, 4\)"):
        rle.decode(buffer, grid_of((6, 5, 4)))
    moved = VoxelGrid(lower=(-1.0, -1.0, 0.1), upper=(1.0, 1.0, 2.0), shape=(4, 5, 6))
    with pytest.raises(rle.RLEError, match="grid box"):
        rle.decode(buffer, moved)
    # A header claiming a huge grid (with a valid crc) is refused by the shape check, not by running out of memory.
    huge = rebuild(buffer, nx=100_000, ny=100_000, nz=100_000, n_voxels=10**15)
    with pytest.raises(rle.RLEError, match="grid shape"):
        rle.decode(huge, grid)


@pytest.mark.parametrize("change, message", [
    ({"magic": b"XXXX"}, "magic"),
    ({"version": 2}, "version 2"),
    ({"flags": 1}, "flags"),
    ({"n_voxels": 121}, "n_voxels"),
    ({"n_occupied": 121}, "n_occupied 121 exceeds"),
    ({"n_occupied": 3}, "do not add up to n_occupied"),
    ({"n_runs": 0}, "n_runs 0 is impossible"),
    ({"n_runs": 4}, "different number of runs"),
])
def test_inconsistent_headers_raise_naming_the_field(change, message):
    grid = grid_of((4, 5, 6))
    occupancy = np.zeros(grid.shape, bool)
    occupancy[1:3, 2:4, :] = True
    buffer = rebuild(rle.encode(occupancy, grid), **change)
    with pytest.raises(rle.RLEError, match=message):
        rle.decode(buffer, grid)


@pytest.mark.parametrize("payload, n_runs, n_occupied, message", [
    (bytes([60, 0, 60]), 3, 0, "0 voxels long"),
    (bytes([100, 21]), 2, 21, "more voxels"),
    (bytes([100, 19]), 2, 19, "fewer voxels"),
    (bytes([100, 20, 0]), 2, 20, "left over"),
    (bytes([100, 0x80 | 20]), 2, 20, "cut off"),
    (bytes([0x80, 0x80, 0x80, 0x80, 0x80, 0x01]), 1, 0, "longer than 5 bytes"),
    (bytes([0, 120]), 2, 120, None),  # all occupied: an empty first run of length 0 is the one allowed
])
def test_payloads_that_do_not_add_up_raise(payload, n_runs, n_occupied, message):
    grid = grid_of((4, 5, 6))  # 120 voxels
    buffer = rebuild(rle.encode(np.zeros(grid.shape, bool), grid), payload=payload, n_runs=n_runs,
                     n_occupied=n_occupied)
    if message is None:
        assert rle.decode(buffer, grid).all()
        return
    out = np.zeros(grid.shape, bool)
    with pytest.raises(rle.RLEError, match=message):
        rle.decode(buffer, grid, out=out)
    assert not out.any()


def test_merge_names_the_bad_partial_hull_and_needs_one():
    grid = grid_of((3, 3, 3))
    good = rle.encode(np.ones(grid.shape, bool), grid)
    with pytest.raises(rle.RLEError, match="partial hull 1"):
        rle.merge([good, good[:-1]], grid)
    with pytest.raises(rle.RLEError, match="no partial hulls"):
        rle.merge([], grid)
    with pytest.raises(rle.RLEError, match="out must be"):
        rle.decode(good, grid, out=np.zeros((3, 3, 3), np.uint8))
    with pytest.raises(rle.RLEError, match="expected bytes"):
        rle.decode("not bytes", grid)


# -- partial hulls of two clients merge into the all-view hull ---------------------------------------------------


def test_and_of_partial_hulls_equals_the_all_view_hull(tiny_take):
    from vhcap.formats.take import Take

    take = Take(tiny_take)
    grid = VoxelGrid.studio(24)
    cameras = take.rig.cameras
    masks = take.truth.silhouettes(take.truth.n_frames - 1)
    for method in ("dense", "hierarchical"):
        everything = carve(masks, build_projection_tables(cameras, grid), method=method)
        front = carve(masks[:2], build_projection_tables(cameras[:2], grid), method=method)
        sides = carve(masks[2:], build_projection_tables(cameras[2:], grid), method=method)
        assert front.sum() > everything.sum() > 0 and sides.sum() > everything.sum()
        merged = rle.merge([rle.encode(front, grid), rle.encode(sides, grid)], grid)
        assert np.array_equal(merged, everything)
