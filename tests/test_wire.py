"""The wire format: round trips, and every malformed message refused with a WireError before it costs memory."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vhcap.formats import wire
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
