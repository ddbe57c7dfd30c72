"""Fuzzing every decoder that reads outside input: the wire parser, the messages' readers (and the server that acts on
what it parsed), the RLE decoder, the rig TOML loader, the BVH reader, the recording reader and the journal recovery.

Each case starts from a valid input and mutates it (bytes flipped, set to edge values, inserted, deleted, duplicated,
truncated) or rebuilds it with fields of the wrong type or shape. The property is the same for every decoder: it
returns, or raises its own error type (never another exception), within a bounded time and allocating a bounded
amount of memory (traced by ``tracemalloc``, which sees numpy's buffers).

The default run tries ``VHCAP_FUZZ_EXAMPLES`` (default 150) cases per test. The long run is one command, off the default
test run::

    VHCAP_FUZZ_EXAMPLES=20000 .venv/bin/python -m pytest tests/test_fuzz.py -q --hypothesis-show-statistics
"""

from __future__ import annotations

import io
import json
import logging
import os
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np
import pytest
from conftest import registered_server
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vhcap.calib import RigError, dumps_rig, load_rig
from vhcap.formats import messages, rle, wire
from vhcap.formats.bvh import BvhError, forward_kinematics, read_bvh
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import (
    FrameRecord,
    RecordingError,
    RecordingWriter,
    journal_dir,
    read_recording,
    recover,
)
from vhcap.synth.studio import studio_rig

EXAMPLES = int(os.environ.get("VHCAP_FUZZ_EXAMPLES", "150"))
FUZZ = settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck))
#: Inputs here are at most a few kB: a decoder that allocates more than this for one is not bounding its allocations.
MAX_ALLOCATION = 64 << 20
#: Generous, so that a loaded machine does not fail it; a decoder that loops on its input exceeds it by far.
MAX_SECONDS = 30.0


def refuses_only(error: type[BaseException], fn, *args, **kwargs):
    """``fn(*args)``'s result, or None when it raised ``error``; any other exception escapes (and fails the test)."""
    tracemalloc.start()
    t0 = time.perf_counter()
    try:
        return fn(*args, **kwargs)
    except error:
        return None
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        assert peak < MAX_ALLOCATION, f"{fn.__name__} allocated {peak} bytes for a small input"
        assert time.perf_counter() - t0 < MAX_SECONDS, f"{fn.__name__} took {time.perf_counter() - t0:.1f} s"


@st.composite
def mutated(draw, seed: bytes, max_ops: int = 6) -> bytes:
    data = bytearray(seed)
    for _ in range(draw(st.integers(1, max_ops))):
        n = len(data)
        op = draw(st.sampled_from(["flip", "set", "insert", "delete", "truncate", "duplicate"]))
        i = draw(st.integers(0, max(0, n - 1)))
        if op == "flip" and n:
            data[i] ^= 1 << draw(st.integers(0, 7))
        elif op == "set" and n:
            data[i] = draw(st.sampled_from([0x00, 0x01, 0x7F, 0x80, 0xFE, 0xFF, 0x20, 0x0A]))
        elif op == "insert":
            data[i:i] = draw(st.binary(min_size=1, max_size=16))
        elif op == "delete" and n:
            del data[i: i + draw(st.integers(1, 16))]
        elif op == "truncate":
            del data[draw(st.integers(0, n)):]
        elif op == "duplicate" and n:
            k = draw(st.integers(1, 32))
            data[draw(st.integers(0, n)):0] = data[i: i + k]
    return bytes(data)


@pytest.fixture(scope="module")
def scratch():
    with tempfile.TemporaryDirectory(prefix="vhcap-fuzz-") as tmp:
        yield Path(tmp)


# -- wire --------------------------------------------------------------------------------------------------------------

def _result_frames() -> list[bytes]:
    rng = np.random.default_rng(1)
    return [bytes(f) for f in wire.pack("result", {"client": "a", "frame": 7, "views": ["cam_0", "cam_1"],
                                                   "capture_times": [1.0, 1.0], "eof": False}, {
        "hull": rng.integers(0, 255, 40, dtype=np.uint8), "features2d": rng.normal(size=(2, 5, 2)).astype(np.float32),
        "confidence2d": rng.uniform(size=(2, 5)).astype(np.float32)})]


WIRE_SEED = _result_frames()


@FUZZ
@given(st.data())
def test_wire_parser_refuses_mutated_messages(data):
    frames = list(WIRE_SEED)
    for _ in range(data.draw(st.integers(1, 3))):
        k = data.draw(st.integers(0, len(frames) - 1))
        frames[k] = data.draw(mutated(frames[k]))
    if data.draw(st.booleans()):
        frames = frames[: data.draw(st.integers(1, len(frames)))] + data.draw(st.lists(st.binary(max_size=32),
                                                                                       max_size=3))
    msg = refuses_only(wire.WireError, wire.unpack, frames)
    if msg is not None:
        for key in ("frame", "client"):
            refuses_only(wire.WireError, wire.field_of, msg, key, (int, str))


_JSON = st.recursive(st.none() | st.booleans() | st.integers(-2**63, 2**64) | st.floats() | st.text(max_size=8),
                     lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=6), inner, max_size=4),
                     max_leaves=20)


@FUZZ
@given(st.dictionaries(st.sampled_from(["kind", "version", "buffers", "client", "frame"]), _JSON, max_size=5),
       st.lists(st.binary(max_size=64), max_size=3))
def test_wire_parser_refuses_headers_of_any_shape(header, buffers):
    head = json.dumps(header).encode()
    refuses_only(wire.WireError, wire.unpack, [head, *buffers])


# -- the messages' readers (vhcap.formats.messages) ------------------------------------------------------------------

MSG_GRID = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=(8, 8, 8))
MSG_VIEWS = ("cam_0", "cam_1")


def _message_seeds() -> dict[str, list[bytes]]:
    rng = np.random.default_rng(4)
    occupancy = rng.random(MSG_GRID.shape) < 0.3
    records = [
        messages.Hello(client="a", views=MSG_VIEWS, sizes=((160, 120), (160, 120)), track=True, instance="i"),
        messages.Welcome(grid=MSG_GRID, fps=30.0, views=MSG_VIEWS, session="s"), messages.Refuse(reason="no"),
        messages.Warming(client="a"), messages.Ready(client="a"), messages.Bye(client="a"),
        messages.Trigger(frame=3, time=1.0, predicted3d=rng.normal(size=(5, 3))),
        messages.Result(client="a", frame=7, views=MSG_VIEWS, capture_times=(1.0, 1.0),
                        hull_rle=rle.encode(occupancy, MSG_GRID),
                        features2d=rng.normal(size=(2, 5, 2)).astype(np.float32),
                        confidence2d=rng.uniform(size=(2, 5)).astype(np.float32), timings_ms={"carve": 1.0},
                        previews={0: (b"jpeg", b"png")}),
    ]
    return {r.KIND: [bytes(f) for f in r.pack()] for r in records}


MESSAGE_SEEDS = _message_seeds()
_RECORDS = {"hello": messages.Hello, "welcome": messages.Welcome, "refuse": messages.Refuse,
            "warming": messages.Warming, "ready": messages.Ready, "bye": messages.Bye, "trigger": messages.Trigger,
            "result": messages.Result}


def _read_message(frames):
    """What a receiver does: unpack, then its record's reader (a result against the views and grid it expects)."""
    msg = wire.unpack(frames)
    record = _RECORDS[msg.kind]
    if record is messages.Result:
        return record.from_message(msg, views=MSG_VIEWS, grid=MSG_GRID)
    return record.from_message(msg)


@FUZZ
@given(st.sampled_from(sorted(MESSAGE_SEEDS)), st.data())
def test_message_readers_refuse_mutated_messages(kind, data):
    frames = list(MESSAGE_SEEDS[kind])
    for _ in range(data.draw(st.integers(1, 3))):
        k = data.draw(st.integers(0, len(frames) - 1))
        frames[k] = data.draw(mutated(frames[k]))
    refuses_only(wire.WireError, _read_message, frames)


_MESSAGE_FIELDS = ["client", "views", "sizes", "track", "instance", "grid_lo", "grid_hi", "grid_shape", "fps",
                   "session", "reason", "frame", "time", "capture_times", "eof", "timings_ms"]


@FUZZ
@given(st.sampled_from(sorted(_RECORDS)),
       st.dictionaries(st.sampled_from(_MESSAGE_FIELDS),
                       _JSON | st.sampled_from([["cam_0", "cam_1"], [[160, 120], [160, 120]], [8, 8, 8], [0, 0, 0],
                                                [1.0, 1.0, 1.0], [1.0, 1.0], 0, 7, "a"]), max_size=8),
       st.dictionaries(st.sampled_from(["hull", "features2d", "confidence2d", "predicted3d", "preview_jpeg_0",
                                        "silhouette_png_0"]),
                       st.sampled_from([np.zeros(0, np.uint8), np.zeros((2, 5, 2), np.float32),
                                        np.zeros((2, 5), np.float64), np.zeros((5, 3)), np.arange(7, dtype=np.uint8),
                                        np.zeros((5, 3), np.int64)]), max_size=6))
def test_message_readers_refuse_fields_of_any_content(kind, header, arrays):
    frames = wire.pack(kind, {}, arrays)
    full = {**json.loads(bytes(frames[0])), **header, "kind": kind, "version": wire.PROTOCOL_VERSION}
    refuses_only(wire.WireError, _read_message, [json.dumps(full).encode(), *(bytes(f) for f in frames[1:])])


def test_wire_shapes_whose_product_would_wrap_around_are_refused():
    desc = {"name": "x", "dtype": "float64", "shape": [2**31 - 1] * 8}
    head = json.dumps({"kind": "result", "version": wire.PROTOCOL_VERSION, "buffers": [desc]}).encode()
    with pytest.raises(wire.WireError, match="limit"):
        wire.unpack([head, b""])
    desc["shape"] = [2**16, 2**16, 2**16, 2**16]  # 2**64 elements: wraps to 0 in int64
    head = json.dumps({"kind": "result", "version": wire.PROTOCOL_VERSION, "buffers": [desc]}).encode()
    with pytest.raises(wire.WireError, match="limit"):
        wire.unpack([head, b""])


def test_deeply_nested_headers_are_refused_not_a_recursion_error():
    head = b'{"kind":"hello","version":1,"x":' + b"[" * 30000 + b"]" * 30000 + b"}"
    with pytest.raises(wire.WireError, match="deeply"):
        wire.unpack([head])


# -- the server acting on well-formed messages with ill-formed content --------------------------------------------------

_HEADER_VALUES = _JSON | st.sampled_from([["cam_0"], ["cam_0", "cam_1"], [[160, 120]], [[160, 120], [160, 120]],
                                          [160, 120], "cam_0", 0, 1, -1, 2**40])


class _Errors(logging.Handler):
    """The server's catch-all logs at ERROR when handling a message raised: the fuzz test must never see one."""

    def __init__(self):
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record):
        self.records.append(record)


@pytest.fixture(scope="module")
def live_server():
    """A real CaptureServer on 127.0.0.1 with one registered client (this test's DEALER) for cam_0 and cam_1."""
    import zmq

    ctx = zmq.Context()
    server, dealer = registered_server(ctx, "fuzzer", wait_clients=10, timeout=0.2, first_frame_timeout=0.2,
                                       drop_after=10 ** 9)
    handler = _Errors()
    logging.getLogger("vhcap.server.server").addHandler(handler)
    yield server, dealer, handler
    logging.getLogger("vhcap.server.server").removeHandler(handler)
    dealer.close()
    server.socket.close(linger=0)
    ctx.term()


@settings(max_examples=max(20, EXAMPLES // 5), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(["hello", "warming", "ready", "result", "bye"]),
       st.dictionaries(st.sampled_from(["client", "views", "sizes", "frame", "eof", "capture_times", "timings_ms"]),
                       _HEADER_VALUES, max_size=7),
       st.dictionaries(st.sampled_from(["hull", "features2d", "confidence2d", "preview_jpeg_0", "silhouette_png_0"]),
                       st.sampled_from([np.zeros(0, np.uint8), np.zeros((2, 5, 2), np.float32),
                                        np.zeros((2, 5), np.float32), np.arange(7, dtype=np.uint8),
                                        np.zeros((3, 3), np.float64)]), max_size=5))
def test_the_server_survives_well_formed_messages_with_any_content(live_server, kind, header, arrays):
    """The fuzzer answers each trigger with a message of any content; the server records a frame and goes on."""
    server, dealer, errors = live_server
    frame = server.stats.frames
    server.clients["fuzzer"].ready = server.clients["fuzzer"].active = True
    server.clients["fuzzer"].eof = False
    dealer.send_multipart(_pack_any(kind, {"client": "fuzzer", "frame": frame, **header}, arrays))
    record = server.capture_frame(frame)
    if record is not None:
        server._keep(record)
    while dealer.poll(0):
        dealer.recv_multipart()
    if "fuzzer" in server.clients and tuple(server.clients["fuzzer"].views) != ("cam_0", "cam_1"):
        del server.clients["fuzzer"]  # a fuzzed hello re-registered it with other views: register it again
        dealer.send_multipart(wire.pack("hello", {"client": "fuzzer", "views": ["cam_0", "cam_1"],
                                                  "sizes": [[160, 120], [160, 120]]}))
        got = server._receive(2000)
        assert got and got[1] is not None
        server._handshake(*got)
    assert not errors.records, errors.records[0].exc_text or errors.records[0].getMessage()


@settings(max_examples=max(20, EXAMPLES // 5), deadline=None, suppress_health_check=list(HealthCheck))
@given(st.data())
def test_the_server_survives_a_registered_clients_result_with_any_hull_bytes(live_server, data):
    """A result right in every field but its hull: valid RLE of another grid, or a valid hull's bytes mutated. The
    hull is checked on arrival, inside the guarded handler: the frame is recorded without it (from no view of that
    client) and the capture goes on; before, the bad bytes reached the merge and ended the capture loop."""
    server, dealer, errors = live_server
    grid = server.grid
    occupancy = np.zeros(grid.shape, bool)
    occupancy[2:6, 3:5, 1:7] = True
    other = VoxelGrid(lower=(-1.0, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=grid.shape)
    seed = data.draw(st.sampled_from([rle.encode(occupancy, grid), rle.encode(occupancy, other)]))
    hull = data.draw(st.one_of(st.just(seed), mutated(seed)))
    try:
        rle.check(hull, grid)
        valid = True
    except rle.RLEError:
        valid = False
    frame = server.stats.frames
    client = server.clients["fuzzer"]
    client.ready = client.active = True
    client.eof = False
    bad_before = server.stats.bad_messages
    dealer.send_multipart(wire.pack("result", {"client": "fuzzer", "frame": frame, "views": ["cam_0", "cam_1"],
                                               "capture_times": [0.0, 0.0]},
                                    {"hull": np.frombuffer(hull, np.uint8),
                                     "features2d": np.full((2, 5, 2), np.nan, np.float32),
                                     "confidence2d": np.zeros((2, 5), np.float32)}))
    record = server.capture_frame(frame)
    assert record is not None
    server._keep(record)
    while dealer.poll(0):
        dealer.recv_multipart()
    assert server.stats.bad_messages == bad_before + (not valid)
    assert bool(record.hull_rle) == valid and np.isfinite(record.capture_times[:2]).all() == valid
    assert not errors.records, errors.records[0].exc_text or errors.records[0].getMessage()


def _pack_any(kind, header, arrays):
    """wire.pack, but the header may hold what JSON can carry and pack() refuses to write (NaN, Infinity)."""
    frames = wire.pack(kind, {}, arrays)
    full = {**json.loads(bytes(frames[0])), **header}
    full["kind"], full["version"] = kind, wire.PROTOCOL_VERSION
    return [json.dumps(full).encode(), *frames[1:]]


# -- RLE ----------------------------------------------------------------------------------------------------------------

RLE_GRID = VoxelGrid(lower=(-1.0, -1.0, 0.0), upper=(1.0, 1.0, 2.0), shape=(9, 7, 6))
RLE_SEED = rle.encode(np.random.default_rng(2).random(RLE_GRID.shape) < 0.3, RLE_GRID)


@FUZZ
@given(st.data())
def test_rle_decoder_refuses_mutated_buffers(data):
    buffer = data.draw(mutated(RLE_SEED))
    refuses_only(rle.RLEError, rle.read_header, buffer)
    out = refuses_only(rle.RLEError, rle.decode, buffer, RLE_GRID)
    if out is not None:
        assert out.shape == RLE_GRID.shape and out.dtype == np.bool_
    refuses_only(rle.RLEError, rle.merge, [RLE_SEED, buffer], RLE_GRID)
    merged = refuses_only(rle.RLEError, rle.merge_encoded, [RLE_SEED, buffer], RLE_GRID)
    if merged is not None:
        assert np.array_equal(rle.decode(merged, RLE_GRID), rle.merge([RLE_SEED, buffer], RLE_GRID))


# -- rig TOML -------------------------------------------------------------------------------------------------------------

RIG_SEED = dumps_rig(studio_rig((160, 120))).encode()


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value) if np.isfinite(value) else ("nan" if value != value else ("inf" if value > 0 else "-inf"))
    if isinstance(value, str):
        return json.dumps(value)
    return "[" + ", ".join(_toml_value(v) for v in value) + "]"


_RIG_VALUES = st.recursive(st.booleans() | st.integers(-10**6, 10**6) | st.floats() | st.text(max_size=6),
                           lambda inner: st.lists(inner, max_size=4), max_leaves=16)


@FUZZ
@given(st.data())
def test_rig_loader_refuses_mutated_files(scratch, data):
    path = scratch / "rig.toml"
    path.write_bytes(data.draw(mutated(RIG_SEED, max_ops=4)))
    refuses_only(RigError, load_rig, path)


@FUZZ
@given(st.lists(st.tuples(st.integers(0, 3), st.sampled_from(["name", "size", "matrix", "distortions", "rotation",
                                                                "translation", "fisheye"]), _RIG_VALUES),
                min_size=1, max_size=4))
def test_rig_loader_refuses_fields_of_any_type_and_shape(scratch, changes):
    import tomllib

    doc = tomllib.loads(RIG_SEED.decode())
    for cam, key, value in changes:
        doc[f"cam_{cam}"][key] = value
    lines = []
    for table, fields in doc.items():
        lines.append(f"[{table}]")
        lines += [f"{k} = {_toml_value(v)}" for k, v in fields.items()]
    path = scratch / "rig.toml"
    path.write_text("\n".join(lines) + "\n")
    rig = refuses_only(RigError, load_rig, path)
    if rig is not None:
        for camera in rig.cameras:
            assert np.all(np.isfinite(camera.matrix)) and camera.size[0] > 0 and camera.size[1] > 0


def test_deeply_nested_toml_is_a_rig_error():
    from vhcap.calib import loads_rig

    with pytest.raises(RigError, match="deeply"):
        loads_rig("a = " + "[" * 5000 + "]" * 5000)


# -- BVH ------------------------------------------------------------------------------------------------------------------

BVH_SEED = b"""HIERARCHY
ROOT Hips
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Knee
\t{
\t\tOFFSET 0 -40 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -40 0
\t\t}
\t}
\tJOINT Chest
\t{
\t\tOFFSET 0 30 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 20 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: .0333333
0 90 0 3 4 5 6 7 8 1 2 3
1 91 2 3 4 5 6 7 8 9 8 7
"""


@FUZZ
@given(st.data())
def test_bvh_reader_refuses_mutated_files(scratch, data):
    path = scratch / "clip.bvh"
    path.write_bytes(data.draw(mutated(BVH_SEED)))
    bvh = refuses_only(BvhError, read_bvh, path)
    if bvh is not None:
        positions, _ = forward_kinematics(bvh)  # a file the reader accepted is one the kinematics can pose
        assert positions.shape == (bvh.n_frames, bvh.n_joints, 3)


# -- recording.npz and its journal ----------------------------------------------------------------------------------------

REC_GRID = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=(8, 8, 8))
VIEWS = ["cam_0", "cam_1", "cam_2", "cam_3"]


def _records() -> list[FrameRecord]:
    rng = np.random.default_rng(3)
    return [FrameRecord(frame=f, status=f % 2, trigger_time=0.1 * f,
                        hull_rle=rle.encode(rng.random(REC_GRID.shape) < 0.2, REC_GRID) if f != 1 else b"",
                        features3d=rng.normal(size=(5, 3)), confidence3d=rng.uniform(size=5),
                        features2d=rng.normal(size=(4, 5, 2)).astype(np.float32),
                        confidence2d=rng.uniform(size=(4, 5)).astype(np.float32), capture_times=rng.uniform(size=4))
            for f in range(4)]


def _journal(root: Path) -> Path:
    path = root / "rec.npz"
    writer = RecordingWriter(path, {"rig_toml": dumps_rig(studio_rig((160, 120))), "grid_lo": REC_GRID.lower.tolist(),
                                    "grid_hi": REC_GRID.upper.tolist(), "grid_shape": list(REC_GRID.shape),
                                    "views": VIEWS, "settings": {"fps": 30}})
    for record in _records():
        writer.append(record)
    writer._log.close()
    return path


@pytest.fixture(scope="module")
def recording_seed(scratch):
    root = scratch / "seed"
    root.mkdir()
    path = _journal(root)
    journal = journal_dir(path)
    meta, log = (journal / "meta.json").read_bytes(), (journal / "frames.log").read_bytes()
    recover(path)
    return _Seed(path.read_bytes(), meta, log)


class _Seed(tuple):
    """The valid recording, its meta.json and frames.log (a short repr keeps hypothesis's reports readable)."""

    def __new__(cls, *parts):
        return super().__new__(cls, parts)

    def __repr__(self):
        return "<recording seed>"


def _consume(path: Path):
    """Everything a reader of a recording does with it: the checks, the grid, every hull, the rig."""
    rec = read_recording(path)
    rec.grid  # checks the grid, raising RecordingError
    for f in range(rec.n_frames):
        rec.hull(f)
    rec.rig()
    return rec


@FUZZ
@given(st.data())
def test_recording_reader_refuses_mutated_files(scratch, recording_seed, data):
    path = scratch / "mutated.npz"
    path.write_bytes(data.draw(mutated(recording_seed[0])))
    refuses_only(RecordingError, _consume, path)


_RECORDING_KEYS = ["format_version", "rig_toml", "grid_lo", "grid_hi", "grid_shape", "views", "frame_index", "status",
                   "trigger_time", "hull_offsets", "hull_data", "features3d", "confidence3d", "features2d",
                   "confidence2d", "capture_times", "settings"]


@st.composite
def _replacement(draw, original: np.ndarray):
    how = draw(st.sampled_from(["drop", "dtype", "shape", "values", "bytes", "text"]))
    if how == "drop":
        return None
    if how == "dtype":
        dtype = draw(st.sampled_from([np.float32, np.int8, np.uint64, np.bool_, np.complex64, "U3"]))
        try:
            return original.astype(dtype)
        except (ValueError, TypeError):  # text that is not a number
            return np.zeros(original.shape, dtype)
    if how == "shape":
        shape = draw(st.lists(st.integers(0, 5), max_size=4))
        return np.zeros(shape, original.dtype if original.dtype.kind != "U" else np.float64)
    if how == "values":
        return np.asarray(draw(st.lists(st.integers(-2**63, 2**63 - 1) | st.floats(), min_size=0, max_size=8)) or [0])
    if how == "bytes":
        return np.frombuffer(draw(st.binary(max_size=64)), np.uint8)
    return np.array(draw(st.text(max_size=40)))


@FUZZ
@given(st.data())
def test_recording_reader_refuses_fields_of_any_type_and_shape(scratch, recording_seed, data):
    with np.load(io.BytesIO(recording_seed[0])) as npz:
        arrays = {k: npz[k] for k in npz.files}
    for key in data.draw(st.lists(st.sampled_from(_RECORDING_KEYS), min_size=1, max_size=3, unique=True)):
        new = data.draw(_replacement(arrays[key]))
        if new is None:
            del arrays[key]
        else:
            arrays[key] = new
    path = scratch / "fields.npz"
    np.savez(path, **arrays)
    refuses_only(RecordingError, _consume, path)


@FUZZ
@given(st.data())
def test_journal_recovery_keeps_exactly_the_intact_records(scratch, recording_seed, data):
    _, meta, log = recording_seed
    root = Path(tempfile.mkdtemp(dir=scratch))
    path = root / "rec.npz"
    journal = journal_dir(path)
    journal.mkdir()
    which = data.draw(st.sampled_from(["log", "log", "meta"]))
    (journal / "meta.json").write_bytes(data.draw(mutated(meta, max_ops=3)) if which == "meta" else meta)
    (journal / "frames.log").write_bytes(data.draw(mutated(log)) if which == "log" else log)
    if refuses_only(RecordingError, recover, path) is None:
        return
    rec = refuses_only(RecordingError, _consume, path)
    if rec is None:
        assert which == "meta"  # a mutated meta (its rig, its grid) may be refused when read
        return
    originals = {r.frame: r for r in _records()}
    for f in range(rec.n_frames):  # every recovered frame is one that was written, byte for byte
        original = originals[int(rec["frame_index"][f])]
        assert rec.hull_rle(f) == original.hull_rle
        np.testing.assert_array_equal(rec["features3d"][f], original.features3d)


def test_an_npz_whose_header_claims_a_huge_array_is_refused_before_allocating(scratch):
    """numpy's own reader allocates the shape an .npy header declares before reading it: we check it first."""
    import zipfile

    header = {"descr": "<f8", "fortran_order": False, "shape": (2**40,)}
    buffer = io.BytesIO()
    np.lib.format.write_array_header_1_0(buffer, header)
    path = scratch / "huge.npz"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("format_version.npy", _npy(np.int64(1)))
        archive.writestr("frame_index.npy", buffer.getvalue() + b"\0" * 64)
    with pytest.raises(RecordingError, match="only"):
        refuses_only((), read_recording, path)


def _npy(array) -> bytes:
    buffer = io.BytesIO()
    np.save(buffer, array)
    return buffer.getvalue()
