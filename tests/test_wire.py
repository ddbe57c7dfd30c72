"""The wire format and the messages on it: round trips, and every malformed message refused with a WireError (naming
the field) before it costs memory."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vhcap.formats import messages as m
from vhcap.formats import rle, wire
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.wire import WireError, pack, unpack


def _frames(msg):
    return [bytes(f) for f in msg]


def test_round_trip_keeps_header_and_arrays():
    hull = np.arange(100, dtype=np.uint8)
    feats = np.random.default_rng(0).normal(size=(2, 5, 2)).astype(np.float32)
    msg = unpack(_frames(pack("result", {"frame": 7, "client": "pc1"}, {"hull": hull, "features": feats,
                                                                        "empty": np.zeros((0, 3))})))
    assert msg.kind == "result" and msg.header["frame"] == 7 and msg.header["client"] == "pc1"
    np.testing.assert_array_equal(msg.arrays["hull"], hull)
    np.testing.assert_array_equal(msg.arrays["features"], feats)
    assert msg.arrays["empty"].shape == (0, 3)
    assert not msg.arrays["hull"].flags.writeable


def _tamper(frames, **changes):
    header = json.loads(frames[0])
    header.update(changes)
    return [json.dumps(header).encode(), *frames[1:]]


@pytest.mark.parametrize("make, match", [
    (lambda f: [], "empty message"),
    (lambda f: [b"\xff\xfe"] + f[1:], "not UTF-8 JSON"),
    (lambda f: [b"[1, 2]"] + f[1:], "not a JSON object"),
    (lambda f: _tamper(f, version=2), "protocol version 2"),
    (lambda f: _tamper(f, kind="shell"), "unknown message kind"),
    (lambda f: f[:1], "lists 1 buffers but 0 arrived"),
    (lambda f: [f[0], f[1][:-1]], "should be 12 bytes"),
    (lambda f: _tamper(f, buffers=[{"name": "x", "dtype": "object", "shape": [3]}]), "dtype 'object'"),
    (lambda f: _tamper(f, buffers=[{"name": "x", "dtype": "uint8", "shape": [-1]}]), "bad shape"),
    (lambda f: _tamper(f, buffers=[{"name": "x", "dtype": "float64", "shape": [2**30, 2**30]}]), "over the"),
    (lambda f: [b" " * (wire.MAX_HEADER_BYTES + 1)] + f[1:], "more than"),
])
def test_malformed_messages_are_refused(make, match):
    frames = _frames(pack("result", {"frame": 1}, {"x": np.zeros(3, np.float32)}))
    with pytest.raises(WireError, match=match):
        unpack(make(frames))


def test_unexpected_kind_and_field_types():
    msg = unpack(_frames(pack("hello", {"client": "a", "views": ["cam_0"], "flag": True})))
    with pytest.raises(WireError, match="unexpected 'hello'"):
        unpack(_frames(pack("hello", {})), expect={"result"})
    assert wire.field_of(msg, "client", str) == "a"
    with pytest.raises(WireError, match="field 'flag'"):
        wire.field_of(msg, "flag", int)
    with pytest.raises(WireError, match="field 'missing'"):
        wire.field_of(msg, "missing", str)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(max_size=200), min_size=1, max_size=4))
def test_garbage_never_escapes_as_another_error(frames):
    try:
        unpack(frames)
    except WireError:
        pass


@settings(max_examples=200, deadline=None)
@given(st.integers(0, 60), st.integers(0, 255))
def test_flipping_a_header_byte_is_caught_or_harmless(pos, value):
    frames = _frames(pack("result", {"frame": 3}, {"x": np.arange(4, dtype=np.int32)}))
    head = bytearray(frames[0])
    head[pos % len(head)] = value
    try:
        msg = unpack([bytes(head), frames[1]])
    except WireError:
        return
    (array,) = msg.arrays.values()  # whatever the flip renamed or retyped, the array is exactly the bytes that came
    assert array.tobytes() == frames[1]


# -- the messages (vhcap.formats.messages): one record each, packed and read back ----------------------------------

GRID = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=(8, 8, 8))
VIEWS = ("cam_0", "cam_1")


def _hull() -> bytes:
    occupancy = np.zeros(GRID.shape, bool)
    occupancy[2:6, 3:5, 1:7] = True
    return rle.encode(occupancy, GRID)


def _result(**changes) -> m.Result:
    rng = np.random.default_rng(3)
    fields = dict(client="front", frame=12, views=VIEWS, capture_times=(1.5, 1.25), hull_rle=_hull(),
                  features2d=rng.normal(size=(2, 5, 2)).astype(np.float32),
                  confidence2d=rng.uniform(size=(2, 5)).astype(np.float32), timings_ms={"segment": 3.5, "carve": 1.0},
                  previews={1: (b"\xff\xd8jpeg", b"\x89PNG")})
    return m.Result(**{**fields, **changes})


def _read(record, **context):
    msg = unpack(_frames(record.pack()), expect={record.KIND})
    return type(record).from_message(msg, **context)


def test_every_message_round_trips():
    hello = m.Hello(client="front", views=VIEWS, sizes=((160, 120), (320, 240)), track=True, instance="abc")
    assert _read(hello) == hello
    welcome = m.Welcome(grid=GRID, fps=12.5, views=("cam_0", "cam_1", "cam_2"), session="s1")
    assert _read(welcome) == welcome
    for record in (m.Refuse(reason="view(s) cam_0 already belong to client back"), m.Warming(client="front"),
                   m.Ready(client="front"), m.Bye(), m.Bye(client="front")):
        assert _read(record) == record
    predicted = np.arange(15, dtype=np.float64).reshape(5, 3) / 10
    predicted[2] = np.nan
    trigger = _read(m.Trigger(frame=4, time=1.7e9, predicted3d=predicted))
    assert (trigger.frame, trigger.time) == (4, 1.7e9)
    np.testing.assert_array_equal(trigger.predicted3d, predicted)
    assert _read(m.Trigger(frame=0, time=0.0)).predicted3d is None
    sent = _result()
    got = _read(sent, views=VIEWS, grid=GRID)
    assert (got.client, got.frame, got.views, got.capture_times, got.hull_rle, got.eof) == (
        sent.client, sent.frame, sent.views, sent.capture_times, sent.hull_rle, False)
    np.testing.assert_array_equal(got.features2d, sent.features2d)
    np.testing.assert_array_equal(got.confidence2d, sent.confidence2d)
    assert got.timings_ms == sent.timings_ms and got.previews == sent.previews
    part = got.part
    assert isinstance(part, m.ClientFrame) and part.views == VIEWS and part.hull_rle == sent.hull_rle
    end = _read(m.Result.end_of_files("front", 30, VIEWS, (2.0, 2.0)), views=VIEWS, grid=GRID)
    assert end.eof and end.part is None and end.frame == 30 and end.capture_times == (2.0, 2.0)


def test_the_messages_keep_the_previous_releases_bytes():
    """Same kinds, fields and buffers as the hand-built messages before them: a client and a server of either
    release understand each other."""
    def layout(record):
        frames = record.pack()
        header = json.loads(bytes(frames[0]))
        return header, [(b["name"], b["dtype"], b["shape"]) for b in header.pop("buffers")]

    assert layout(m.Hello(client="c", views=("cam_0",), sizes=((160, 120),), track=False, instance="i")) == (
        {"client": "c", "views": ["cam_0"], "sizes": [[160, 120]], "track": False, "instance": "i",
         "kind": "hello", "version": 1}, [])
    assert layout(m.Welcome(grid=GRID, fps=0.0, views=VIEWS, session="s")) == (
        {"grid_lo": [-1.2, -1.2, 0.0], "grid_hi": [1.2, 1.2, 2.2], "grid_shape": [8, 8, 8], "fps": 0.0,
         "views": list(VIEWS), "session": "s", "kind": "welcome", "version": 1}, [])
    assert layout(m.Refuse(reason="r"))[0] == {"reason": "r", "kind": "refuse", "version": 1}
    assert layout(m.Warming(client="c"))[0] == {"client": "c", "kind": "warming", "version": 1}
    assert layout(m.Ready(client="c"))[0] == {"client": "c", "kind": "ready", "version": 1}
    assert layout(m.Bye())[0] == {"kind": "bye", "version": 1}
    assert layout(m.Trigger(frame=3, time=1.0, predicted3d=np.zeros((5, 3)))) == (
        {"frame": 3, "time": 1.0, "kind": "trigger", "version": 1}, [("predicted3d", "float64", [5, 3])])
    header, buffers = layout(_result(timings_ms={"decode": 1.0}))
    assert header == {"client": "front", "frame": 12, "views": list(VIEWS), "capture_times": [1.5, 1.25],
                      "eof": False, "timings_ms": {"decode": 1.0}, "kind": "result", "version": 1}
    assert [b[0] for b in buffers] == ["hull", "features2d", "confidence2d", "preview_jpeg_1", "silhouette_png_1"]
    assert buffers[1][1:] == ("float32", [2, 5, 2]) and buffers[2][1:] == ("float32", [2, 5])
    assert layout(m.Result.end_of_files("front", 3, VIEWS, (1.0, 2.0))) == (
        {"client": "front", "frame": 3, "views": list(VIEWS), "capture_times": [1.0, 2.0], "eof": True,
         "kind": "result", "version": 1}, [])


def test_a_hand_built_result_of_the_previous_release_is_read():
    """As earlier clients (and the tests' stand-ins) send it: no eof, no timings."""
    frames = pack("result", {"client": "front", "frame": 2, "views": list(VIEWS), "capture_times": [0.0, 0.0]},
                  {"hull": np.frombuffer(_hull(), np.uint8), "features2d": np.zeros((2, 5, 2), np.float32),
                   "confidence2d": np.ones((2, 5), np.float32)})
    got = m.Result.from_message(unpack(_frames(frames)), views=VIEWS, grid=GRID)
    assert not got.eof and got.timings_ms == {} and got.previews == {} and got.hull_rle == _hull()


def _header_of(record) -> dict:
    header = json.loads(bytes(record.pack()[0]))
    header.pop("buffers")
    return header


def _with(record, context=None, arrays=None, **changes):
    """``record``'s message with header fields changed (None: removed) and its buffers replaced by ``arrays``."""
    frames = record.pack()
    header = {k: v for k, v in {**_header_of(record), **changes}.items() if v is not None}
    kind = header.pop("kind")
    header.pop("version")
    if arrays is None:
        arrays = unpack(_frames(frames)).arrays
    msg = unpack(_frames(pack(kind, header, arrays)))
    return type(record).from_message(msg, **(context or {}))


HELLO = m.Hello(client="front", views=VIEWS, sizes=((160, 120), (160, 120)))


@pytest.mark.parametrize("record, changes, match", [
    (HELLO, {"client": ""}, "hello: field 'client'"),
    (HELLO, {"client": 7}, "hello: field 'client'"),
    (HELLO, {"views": []}, "hello: field 'views'"),
    (HELLO, {"views": ["cam_0", 1]}, "hello: field 'views'"),
    (HELLO, {"views": ["cam_0", "cam_0"]}, "hello: field 'views'.*each view once"),
    (HELLO, {"sizes": [[160, 120]]}, "hello: field 'sizes'"),
    (HELLO, {"sizes": [[160, 120], [160, True]]}, "hello: field 'sizes'"),
    (HELLO, {"sizes": [[160, 120], [160.0, 120]]}, "hello: field 'sizes'"),
    (HELLO, {"track": 1}, "hello: field 'track'"),
    (HELLO, {"instance": 5}, "hello: field 'instance'"),
    (m.Welcome(grid=GRID), {"grid_lo": [0, 0]}, "welcome: field 'grid_lo'"),
    (m.Welcome(grid=GRID), {"grid_hi": None}, "welcome: field 'grid_hi'"),
    (m.Welcome(grid=GRID), {"grid_shape": [8, 8, 0]}, "welcome: field 'grid_shape'"),
    (m.Welcome(grid=GRID), {"grid_shape": [2**12, 2**12, 2**12]}, "welcome: fields .*make no grid"),
    (m.Welcome(grid=GRID), {"grid_hi": [-2.0, 1.2, 2.2]}, "welcome: fields .*make no grid"),
    (m.Welcome(grid=GRID), {"fps": "fast"}, "welcome: field 'fps'"),
    (m.Welcome(grid=GRID), {"session": 3}, "welcome: field 'session'"),
    (m.Refuse(reason="x"), {"reason": None}, "refuse: field 'reason'"),
    (m.Warming(client="front"), {"client": None}, "warming: field 'client'"),
    (m.Ready(client="front"), {"client": ["front"]}, "ready: field 'client'"),
    (m.Bye(client="front"), {"client": 0}, "bye: field 'client'"),
    (m.Trigger(frame=1, time=0.0), {"frame": -1}, "trigger: field 'frame'"),
    (m.Trigger(frame=1, time=0.0), {"frame": True}, "trigger: field 'frame'"),
    (m.Trigger(frame=1, time=0.0), {"time": None}, "trigger: field 'time'"),
])
def test_a_message_with_a_field_of_the_wrong_type_is_refused_naming_it(record, changes, match):
    with pytest.raises(WireError, match=match):
        _with(record, **changes)


@pytest.mark.parametrize("buffer", [np.zeros((4, 3)), np.zeros((5, 3), np.int32), np.zeros(15)])
def test_a_trigger_with_a_misshapen_prediction_is_refused_naming_it(buffer):
    with pytest.raises(WireError, match="trigger: buffer 'predicted3d'"):
        _with(m.Trigger(frame=1, time=0.0), arrays={"predicted3d": buffer})


def test_a_triggers_prediction_beyond_the_range_is_unknown():
    points = np.zeros((5, 3))
    points[1] = [m.MAX_RANGE_M * 2, 0, 0]
    points[2] = [np.inf, 0, 0]
    got = _read(m.Trigger(frame=1, time=0.0, predicted3d=points)).predicted3d
    assert np.isnan(got[1:3]).all() and np.isfinite(got[[0, 3, 4]]).all()
    assert _read(m.Trigger(frame=1, time=0.0, predicted3d=np.full((5, 3), np.nan))).predicted3d is None


RESULT_CONTEXT = {"views": VIEWS, "grid": GRID}


def _result_arrays(**changes):
    arrays = dict(unpack(_frames(_result().pack())).arrays)
    arrays.update(changes)
    return {k: v for k, v in arrays.items() if v is not None}


@pytest.mark.parametrize("changes, arrays, match", [
    ({"client": ""}, None, "result: field 'client'"),
    ({"frame": "7"}, None, "result: field 'frame'"),
    ({"eof": 1}, None, "result: field 'eof'"),
    ({"views": ["cam_1", "cam_0"]}, None, "result: field 'views'"),
    ({"views": ["cam_0"]}, None, "result: field 'views'"),
    ({"capture_times": [1.0]}, None, "result: field 'capture_times'"),
    ({"capture_times": [1.0, None]}, None, "result: field 'capture_times'"),
    ({"capture_times": [1.0, True]}, None, "result: field 'capture_times'"),
    ({"timings_ms": {"segment": "slow"}}, None, "result: field 'timings_ms'"),
    ({"timings_ms": [1.0]}, None, "result: field 'timings_ms'"),
    ({}, {"hull": None}, "result: buffer 'hull' is missing"),
    ({}, {"hull": np.zeros((2, 48), np.uint8)}, "result: buffer 'hull'"),
    ({}, {"hull": np.zeros(96, np.int8)}, "result: buffer 'hull'"),
    ({}, {"hull": np.zeros(120, np.uint8)}, "result: buffer 'hull' is no hull of this grid"),
    ({}, {"features2d": np.zeros((3, 5, 2), np.float32)}, "result: buffer 'features2d'"),
    ({}, {"features2d": np.zeros((2, 5, 2), np.int32)}, "result: buffer 'features2d'"),
    ({}, {"features2d": None}, "result: buffer 'features2d' is missing"),
    ({}, {"confidence2d": np.zeros((2, 4), np.float32)}, "result: buffer 'confidence2d'"),
    ({}, {"silhouette_png_1": None}, "result: buffer 'silhouette_png_1' is missing"),
    ({}, {"preview_jpeg_1": np.zeros((2, 2), np.uint8)}, "result: buffer 'preview_jpeg_1'"),
])
def test_a_result_is_checked_against_the_clients_views_and_the_grid(changes, arrays, match):
    with pytest.raises(WireError, match=match):
        _with(_result(), RESULT_CONTEXT, arrays=_result_arrays(**(arrays or {})), **changes)


def test_a_hull_of_another_grid_is_refused_naming_the_buffer():
    other = VoxelGrid(lower=(-1.0, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=GRID.shape)
    with pytest.raises(WireError, match="buffer 'hull'"):
        _read(_result(hull_rle=rle.encode(np.ones(GRID.shape, bool), other)), **RESULT_CONTEXT)


def test_float64_features_are_taken_as_float32_and_unknown_buffers_are_ignored():
    got = _with(_result(), RESULT_CONTEXT, arrays=_result_arrays(features2d=np.ones((2, 5, 2)),
                                                                  extra=np.zeros(3, np.uint8)))
    assert got.features2d.dtype == np.float32 and (got.features2d == 1).all()


def test_the_client_reads_only_what_servers_send():
    assert isinstance(m.from_server(unpack(_frames(m.Bye().pack()))), m.Bye)
    with pytest.raises(WireError, match="unexpected 'ready'"):
        m.from_server(unpack(_frames(m.Ready(client="a").pack())))
    with pytest.raises(WireError, match="no 'welcome'"):
        m.Welcome.from_message(unpack(_frames(m.Bye().pack())))
    assert m.sender(unpack(_frames(_result().pack()))) == "front"
    with pytest.raises(WireError, match="field 'client'"):
        m.sender(unpack(_frames(m.Bye().pack())))


def test_a_hello_without_the_optional_fields_has_their_defaults():
    got = m.Hello.from_message(unpack(_frames(pack("hello", {"client": "a", "views": ["cam_0"],
                                                             "sizes": [[160, 120]]}))))
    assert got == m.Hello(client="a", views=("cam_0",), sizes=((160, 120),), track=False, instance=None)


def test_a_hello_carries_each_views_frame_rate_and_refuses_bad_ones():
    hello = m.Hello(client="front", views=("cam_0", "cam_1"), sizes=((160, 120), (160, 120)), rates=(25.0, 0.0))
    assert _read(hello) == hello and _read(hello).rates == (25.0, 0.0)  # 0: the camera does not say
    assert _read(m.Hello(client="a", views=("cam_0",), sizes=((160, 120),))).rates == ()  # an older client's
    base = {"client": "a", "views": ["cam_0", "cam_1"], "sizes": [[160, 120], [160, 120]]}
    for bad in ([25.0], [25.0, -1.0], [25.0, "30"], [True, 30.0], 25.0):
        with pytest.raises(WireError, match="field 'rates'.*a frame rate >= 0 per view"):
            m.Hello.from_message(unpack(_frames(pack("hello", {**base, "rates": bad}))))
