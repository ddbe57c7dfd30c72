"""The run-length wire format: round trips (property tests), every corruption refused, merge = AND = all views, and
the merge on the runs (``merge_encoded``) byte for byte against a plain-Python encoder of the AND."""

from __future__ import annotations

import dataclasses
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


# -- the merge on the runs against a plain-Python encoder of the AND ------------------------------------------------


def reference_buffer(occupancy: np.ndarray, grid: VoxelGrid) -> bytes:
    """The canonical buffer of ``occupancy``, the slow way: runs by a loop over the voxels in C order, each written
    as a shortest LEB128 varint, the header packed field by field as the format's table says."""
    runs = [0]
    value = False
    for voxel in occupancy.reshape(-1).tolist():
        if voxel == value:
            runs[-1] += 1
        else:
            runs.append(1)
            value = voxel
    payload = bytearray()
    for run in runs:
        while run >= 0x80:
            payload.append(run & 0x7F | 0x80)
            run >>= 7
        payload.append(run)
    n_occupied = sum(runs[1::2])
    header = struct.pack("<4sHH3IQQII6d", b"VXRL", 1, 0, *grid.shape, grid.n_voxels, n_occupied, len(runs),
                         len(payload), *grid.lower.tolist(), *grid.upper.tolist())
    return header + struct.pack("<I", zlib.crc32(bytes(payload), zlib.crc32(header))) + bytes(payload)


@st.composite
def hull_sets(draw):
    """A grid (1 to 10 voxels a side, so also 1 voxel) and 1 to 4 occupancies of it. Most are runs between cut
    points drawn from one pool, so that runs of different hulls start and end at the same voxels, touch, or
    coincide; the rest are noise, all empty or all full."""
    shape = tuple(draw(st.integers(1, 10)) for _ in range(3))
    n_voxels = int(np.prod(shape))
    rng = np.random.default_rng(draw(st.integers(0, 2**32 - 1)))
    pool = np.unique(rng.integers(0, n_voxels + 1, size=draw(st.integers(0, 12))))
    hulls = []
    for _ in range(draw(st.integers(1, 4))):
        kind = draw(st.sampled_from(["cuts", "cuts", "cuts", "noise", "empty", "full"]))
        if kind == "cuts":  # the value flips at each chosen cut point
            cuts = pool[rng.random(pool.size) < 0.6]
            flips = np.searchsorted(cuts, np.arange(n_voxels), side="right") + int(rng.integers(0, 2))
            hull = (flips % 2 == 1).reshape(shape)
        elif kind == "noise":
            hull = rng.random(shape) < draw(st.sampled_from([0.1, 0.5, 0.9, 0.99]))
        else:
            hull = np.full(shape, kind == "full")
        hulls.append(hull)
    return grid_of(shape), hulls


@PROPERTY
@given(hull_sets())
def test_merge_encoded_equals_the_reference_bytes(case):
    grid, hulls = case
    buffers = [rle.encode(hull, grid) for hull in hulls]
    merged = rle.merge_encoded(buffers, grid)
    expected = reference_buffer(np.logical_and.reduce(hulls), grid)
    assert merged == expected
    assert merged == rle.encode(rle.merge(buffers, grid), grid)
    # Any buffer objects (zmq frames' memoryviews, numpy arrays of the bytes), in any order.
    assert rle.merge_encoded([memoryview(b) for b in buffers[::-1]], grid) == expected
    assert rle.merge_encoded((np.frombuffer(b, np.uint8) for b in buffers), grid) == expected


@pytest.mark.parametrize("runs_of_hulls, expected_runs", [
    ([[8]], [8]),  # one all-empty hull
    ([[0, 8]], [0, 8]),  # one all-full hull: the leading empty run of length 0
    ([[0, 8], [0, 8], [0, 8], [0, 8]], [0, 8]),  # all full
    ([[8], [0, 8]], [8]),
    ([[0, 8], [2, 3, 3]], [2, 3, 3]),  # full AND x = x
    ([[0, 5, 3], [5, 3]], [8]),  # [0, 5) and [5, 8) touch: nothing in common
    ([[2, 3, 3], [2, 3, 3]], [2, 3, 3]),  # the same intervals
    ([[0, 4, 4], [0, 2, 6]], [0, 2, 6]),  # both start at voxel 0
    ([[4, 4], [6, 2]], [6, 2]),  # both end at the last voxel
    ([[0, 3, 1, 4], [2, 4, 2]], [2, 1, 1, 2, 2]),  # one interval of the second spans the gap of the first
    ([[0, 1, 1, 1, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 1, 1, 1]], [8]),  # alternating voxels, out of phase
    ([[0, 7, 1], [1, 7], [0, 8]], [1, 6, 1]),
])
def test_merge_encoded_edges(runs_of_hulls, expected_runs):
    grid = grid_of((2, 2, 2))
    hulls = []
    for runs in runs_of_hulls:
        hulls.append(np.repeat(np.arange(len(runs)) % 2 == 1, runs).reshape(grid.shape))
    merged = rle.merge_encoded([rle.encode(hull, grid) for hull in hulls], grid)
    expected = np.repeat(np.arange(len(expected_runs)) % 2 == 1, expected_runs).reshape(grid.shape)
    assert np.array_equal(expected, np.logical_and.reduce(hulls))  # the cases add up
    assert merged == reference_buffer(expected, grid)
    header = rle.read_header(merged, grid)
    assert header.n_runs == len(expected_runs) and header.n_occupied == sum(expected_runs[1::2])


@pytest.mark.parametrize("occupied", [False, True])
def test_merge_encoded_of_a_one_voxel_grid(occupied):
    grid = grid_of((1, 1, 1))
    one, other = rle.encode(np.full((1, 1, 1), occupied), grid), rle.encode(np.ones((1, 1, 1), bool), grid)
    assert rle.merge_encoded([one], grid) == one
    assert rle.merge_encoded([one, other, one], grid) == one
    assert rle.merge_encoded([one, other, one], grid)[rle.HEADER_SIZE:] == (bytes([0, 1]) if occupied else b"\x01")


def test_merge_encoded_of_one_buffer_is_its_canonical_encoding():
    grid = grid_of((4, 5, 6))  # 120 voxels
    # Valid but not canonical: run lengths in longer varints than they need (the decoder takes up to 5 bytes).
    padded = rebuild(rle.encode(np.zeros(grid.shape, bool), grid), payload=bytes([0x8A, 0x00, 0x94, 0x80, 0x00, 90]),
                     n_runs=3, n_occupied=20)
    occupancy = rle.decode(padded, grid)
    assert occupancy.sum() == 20
    assert rle.merge_encoded([padded], grid) == rle.encode(occupancy, grid) == reference_buffer(occupancy, grid)
    assert rle.merge_encoded([padded, rle.encode(occupancy, grid)], grid) == rle.encode(occupancy, grid)


def refusal(fn, *args) -> str:
    """The message of the RLEError ``fn(*args)`` raises, less the function's name."""
    with pytest.raises(rle.RLEError) as caught:
        fn(*args)
    message = str(caught.value)
    name = f"rle.{fn.__name__}: "
    assert message.startswith(name), message
    return message[len(name):]


def malformed_buffers():
    """(name, buffer, grid): a buffer refused for each of the header's and the payload's checks."""
    grid = grid_of((4, 5, 6))
    occupancy = np.zeros(grid.shape, bool)
    occupancy[1:3, 2:4, :] = True
    good = rle.encode(occupancy, grid)
    flipped = bytearray(good)
    flipped[rle.HEADER_SIZE] ^= 4
    cases = [("short", good[:50]), ("truncated", good[:-1]), ("padded", good + b"\x00"), ("flipped", bytes(flipped)),
             ("not bytes", "not bytes"), ("other grid", rle.encode(np.ones((6, 5, 4), bool), grid_of((6, 5, 4)))),
             ("moved grid", rle.encode(occupancy, VoxelGrid(lower=(-1.0, -1.0, 0.1), upper=(1.0, 1.0, 2.0),
                                                            shape=(4, 5, 6))))]
    for change in [{"magic": b"XXXX"}, {"version": 2}, {"flags": 1}, {"n_voxels": 121}, {"n_occupied": 121},
                   {"n_occupied": 3}, {"n_runs": 0}, {"n_runs": 4}]:
        cases.append((str(change), rebuild(good, **change)))
    empty = rle.encode(np.zeros(grid.shape, bool), grid)
    for payload, n_runs, n_occupied in [(bytes([60, 0, 60]), 3, 0), (bytes([100, 21]), 2, 21),
                                        (bytes([100, 19]), 2, 19), (bytes([100, 20, 0]), 2, 20),
                                        (bytes([100, 0x80 | 20]), 2, 20),
                                        (bytes([0x80, 0x80, 0x80, 0x80, 0x80, 0x01]), 1, 0)]:
        cases.append((f"payload {payload.hex()}", rebuild(empty, payload=payload, n_runs=n_runs,
                                                          n_occupied=n_occupied)))
    return [pytest.param(buffer, grid, good, id=name) for name, buffer in cases]


@pytest.mark.parametrize("bad, grid, good", malformed_buffers())
def test_merge_encoded_refuses_what_merge_refuses_saying_the_same(bad, grid, good):
    for buffers in ([bad], [good, bad], [good, good, good, bad]):
        message = refusal(rle.merge_encoded, buffers, grid)
        assert message == refusal(rle.merge, buffers, grid)
        assert message.startswith(f"partial hull {len(buffers) - 1}: rle buffer: ")
    # A bad buffer is refused wherever it is, before any other is looked at.
    assert refusal(rle.merge_encoded, [bad, "not bytes"], grid).startswith("partial hull 0: ")


@PROPERTY
@given(hull_sets(), st.data())
def test_merge_encoded_refuses_cut_or_flipped_buffers_as_merge_does(case, data):
    grid, hulls = case
    buffers = [rle.encode(hull, grid) for hull in hulls]
    number = data.draw(st.integers(0, len(buffers) - 1))
    bad = bytearray(buffers[number][:data.draw(st.integers(0, len(buffers[number])))])
    if bad:
        bad[data.draw(st.integers(0, len(bad) - 1))] ^= 1 << data.draw(st.integers(0, 7))
    buffers[number] = bytes(bad)
    assert refusal(rle.merge_encoded, buffers, grid) == refusal(rle.merge, buffers, grid)


def test_merge_encoded_needs_a_buffer():
    assert refusal(rle.merge_encoded, [], grid_of((3, 3, 3))) == refusal(rle.merge, [], grid_of((3, 3, 3))) \
        == "no partial hulls given"


def test_merge_frame_records_the_and_of_the_clients_hulls():
    from vhcap.server.merge import merge_frame, warm_up_parts, warm_up_scene
    from vhcap.synth.studio import studio_rig

    rig, grid = studio_rig((160, 120)), VoxelGrid.studio(24)
    person = warm_up_scene(grid)[0]
    rng = np.random.default_rng(5)
    front, sides = person | (rng.random(grid.shape) < 0.3), person | (rng.random(grid.shape) < 0.3)
    parts = [dataclasses.replace(part, hull_rle=rle.encode(hull, grid))
             for part, hull in zip(warm_up_parts(rig, grid), (front, sides))]
    record = merge_frame(rig, grid, 7, 0.25, parts, {})
    assert record.hull_rle == reference_buffer(front & sides, grid)
    assert merge_frame(rig, grid, 8, 0.5, [], {}).hull_rle == b""  # no client answered: no hull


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
        assert rle.merge_encoded([rle.encode(front, grid), rle.encode(sides, grid)], grid) \
            == rle.encode(everything, grid)
