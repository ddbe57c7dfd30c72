"""The one wire format between vhcap processes: a small JSON header plus raw buffers, sent as one multipart message.

Frame 0 is UTF-8 JSON::

    {"kind": "result", "version": 1, ...fields..., "buffers": [{"name": "hull", "dtype": "uint8", "shape": [412]}]}

and frames 1..n are the buffers it lists, in order, raw bytes in C order. Nothing is pickled. :func:`unpack` checks
every size against the header and against limits *before* it keeps anything, so a garbage, truncated, oversized or
wrong-version message raises :class:`WireError` and never allocates more than the bytes that actually arrived.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np
import numpy.typing as npt

PROTOCOL_VERSION = 1
MAX_HEADER_BYTES = 64 * 1024
MAX_BUFFER_BYTES = 64 * 1024 * 1024
MAX_BUFFERS = 64
#: The client/server messages (:mod:`vhcap.formats.messages`) and the recording journal's ``frame``
#: (:mod:`vhcap.formats.recording`).
KINDS = frozenset({"hello", "welcome", "refuse", "warming", "ready", "trigger", "result", "bye", "frame"})
DTYPES = frozenset({"uint8", "int8", "uint16", "int16", "uint32", "int32", "int64", "float32", "float64", "bool"})


class WireError(ValueError):
    """A message that does not follow the wire format (the text says what and where)."""


@dataclass(frozen=True)
class Message:
    kind: str
    header: dict[str, Any]
    arrays: dict[str, np.ndarray] = field(default_factory=dict)


def pack(kind: str, header: dict[str, Any] | None = None,
         arrays: dict[str, npt.ArrayLike] | None = None) -> list[bytes | memoryview]:
    """Frames of one message; send them with ``socket.send_multipart(frames, copy=False)``."""
    if kind not in KINDS:
        raise WireError(f"unknown message kind {kind!r}")
    header = dict(header or {})
    header["kind"], header["version"] = kind, PROTOCOL_VERSION
    frames: list[bytes | memoryview] = []
    descriptors = []
    for name, value in (arrays or {}).items():
        array = np.ascontiguousarray(value)
        if array.dtype.name not in DTYPES:
            raise WireError(f"buffer {name!r}: dtype {array.dtype} cannot be sent (allowed: {sorted(DTYPES)})")
        descriptors.append({"name": name, "dtype": array.dtype.name, "shape": list(array.shape)})
        frames.append(memoryview(array).cast("B") if array.size else b"")
    header["buffers"] = descriptors
    head = json.dumps(header, separators=(",", ":"), allow_nan=False).encode()
    if len(head) > MAX_HEADER_BYTES:
        raise WireError(f"{kind} header is {len(head)} bytes, more than {MAX_HEADER_BYTES}")
    return [head, *frames]


def unpack(frames: Sequence[bytes | memoryview | Any], *, max_buffer_bytes: int = MAX_BUFFER_BYTES,
           expect: frozenset[str] | set[str] | None = None) -> Message:
    """Parse and check one message; arrays are read-only views of the received frames (no copy)."""
    if not frames:
        raise WireError("empty message")
    raw = [f.buffer if hasattr(f, "buffer") else f for f in frames]  # zmq.Frame -> memoryview
    if len(raw) - 1 > MAX_BUFFERS:
        raise WireError(f"message has {len(raw) - 1} buffers, more than {MAX_BUFFERS}")
    head = bytes(raw[0]) if len(raw[0]) <= MAX_HEADER_BYTES else None
    if head is None:
        raise WireError(f"header is {len(raw[0])} bytes, more than {MAX_HEADER_BYTES}")
    try:
        header = json.loads(head.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise WireError(f"header is not UTF-8 JSON ({exc})") from None
    except RecursionError:
        raise WireError("header nests JSON too deeply") from None
    if not isinstance(header, dict):
        raise WireError("header is not a JSON object")
    kind, version = header.get("kind"), header.get("version")
    if type(version) is not int or version != PROTOCOL_VERSION:  # JSON true is not version 1
        raise WireError(f"protocol version {version!r}, this vhcap speaks {PROTOCOL_VERSION}")
    if not isinstance(kind, str) or kind not in KINDS:
        raise WireError(f"unknown message kind {kind!r}")
    if expect is not None and kind not in expect:
        raise WireError(f"unexpected {kind!r} message (expected {' or '.join(sorted(expect))})")
    descriptors = header.get("buffers", [])
    if not isinstance(descriptors, list) or len(descriptors) != len(raw) - 1:
        n = len(descriptors) if isinstance(descriptors, list) else "no valid"
        raise WireError(f"{kind}: header lists {n} buffers but {len(raw) - 1} arrived")
    arrays: dict[str, np.ndarray] = {}
    for i, (desc, buf) in enumerate(zip(descriptors, raw[1:])):
        name, dtype, shape = _descriptor(kind, i, desc)
        nbytes = math.prod(shape) * np.dtype(dtype).itemsize  # Python ints: a shape's product cannot wrap around
        if nbytes > max_buffer_bytes:
            raise WireError(f"{kind}: buffer {name!r} of {nbytes} bytes is over the {max_buffer_bytes}-byte limit")
        if len(buf) != nbytes:
            raise WireError(f"{kind}: buffer {name!r} should be {nbytes} bytes ({dtype} {shape}), got {len(buf)}")
        if name in arrays:
            raise WireError(f"{kind}: buffer {name!r} appears twice")
        array = np.frombuffer(buf, dtype=dtype).reshape(shape) if nbytes else np.zeros(shape, dtype)
        array.flags.writeable = False
        arrays[name] = array
    header.pop("buffers", None)
    return Message(kind=kind, header=header, arrays=arrays)


def _descriptor(kind: str, i: int, desc: Any) -> tuple[str, str, tuple[int, ...]]:
    if not isinstance(desc, dict):
        raise WireError(f"{kind}: buffer {i} descriptor is not an object")
    name, dtype, shape = desc.get("name"), desc.get("dtype"), desc.get("shape")
    if not isinstance(name, str) or not name:
        raise WireError(f"{kind}: buffer {i} has no name")
    if dtype not in DTYPES:
        raise WireError(f"{kind}: buffer {name!r} has dtype {dtype!r} (allowed: {sorted(DTYPES)})")
    if (not isinstance(shape, list) or len(shape) > 8
            or not all(isinstance(s, int) and not isinstance(s, bool) and 0 <= s < 2**31 for s in shape)):
        raise WireError(f"{kind}: buffer {name!r} has a bad shape {shape!r}")
    return name, dtype, tuple(shape)


def field_of(message: Message, key: str, types: type | tuple[type, ...]) -> Any:
    """A header field of the given type, or :class:`WireError` naming the message kind and the field."""
    value = message.header.get(key)
    allowed = types if isinstance(types, tuple) else (types,)
    if not isinstance(value, allowed) or (isinstance(value, bool) and bool not in allowed):  # JSON true is not 1
        raise WireError(f"{message.kind}: field {key!r} is {value!r}, expected {types}")
    return value
