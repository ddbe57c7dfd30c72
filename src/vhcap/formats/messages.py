"""The messages between the capture clients and the server: one frozen record per message, each with one ``pack()``
(the frames to send, :mod:`vhcap.formats.wire`) and one ``from_message(msg, ...)`` (a received
:class:`~vhcap.formats.wire.Message` -> the record, every field and shape checked, or
:class:`~vhcap.formats.wire.WireError` naming the message and the field). Neither side builds or reads a header by
hand: the server's own checks (views its rig does not have, views another client holds) come after these.

The protocol, over one DEALER socket per client to the server's ROUTER:

- client -> :class:`Hello` {client, views, sizes, track, instance}; server -> :class:`Welcome` {grid_lo, grid_hi,
  grid_shape, fps, views, session} or :class:`Refuse` {reason}. The client builds its tables and compiles its kernels,
  saying :class:`Warming` {client} every few seconds meanwhile (on a fresh install that takes a minute or more), then
  :class:`Ready` {client}: only then does the server trigger it. A client says hello again when it hears no trigger
  for a while; ``instance`` tells the server a hello again from the same process (keep it as it is) from a restarted
  one.
- server -> :class:`Trigger` {frame, time, corrections_frame}, with the buffers ``predicted3d`` (5, 3) float64 (the
  parts' predicted 3D positions for the frame, world metres, NaN where unknown) and ``corrections`` (N, 6) float64
  (what the receiving client's trackers must correct after frame ``corrections_frame``: rows of
  :data:`vhcap.stages.parts3d.CORRECTION_COLUMNS`, the view counted in that client's own views) from a server that
  triangulates; client -> :class:`Result` {client, frame, views, capture_times, eof, timings_ms} with the buffers
  ``hull`` (the run-length partial hull, :mod:`vhcap.formats.rle`), ``features2d`` (V, 5, 2) float32,
  ``confidence2d`` (V, 5) float32, from a tracking client ``axes2d`` (V, 5, 2) float32 and ``elongation2d`` (V, 5)
  float32 (each part's blob axis and elongation, 0 for a view that is not tracked), and every few frames
  ``preview_jpeg_<k>`` / ``silhouette_png_<k>`` (uint8 bytes) of view k for the live view. At
  the end of its files a client answers ``eof`` true, with no buffers.
- server -> :class:`Bye` {}: the capture is over (a client may say :class:`Bye` {client} to leave).

Header fields and buffers a record does not know are ignored (a newer peer may send more); a field it knows must be of
its type and shape, or the whole message is refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Mapping, Sequence, Union

import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES
from vhcap.formats import rle, wire
from vhcap.formats.grid import GridError, VoxelGrid

#: Points (triangulated features, the server's predictions) further than this from the world origin, metres, are no
#: measurements: a receiver treats them as unknown.
MAX_RANGE_M = 100.0

_N_PARTS = len(PART_NAMES)
#: A trigger's corrections: columns (vhcap.stages.parts3d.CORRECTION_COLUMNS) and at most this many rows.
_CORRECTION_WIDTH = 6
_MAX_CORRECTIONS = 256


@dataclass
class ClientFrame:
    """What one client measured for one frame: the part of a :class:`Result` the server's merge uses
    (:attr:`Result.part`), and what the client's pipeline returns."""

    views: tuple[str, ...]
    hull_rle: bytes
    features2d: npt.NDArray[np.float32]  # (V, 5, 2) pixels (u, v), NaN where not tracked
    confidence2d: npt.NDArray[np.float32]  # (V, 5)
    timings_ms: dict[str, float] = field(default_factory=dict)
    #: The blobs' major axes (V, 5, 2) unit (u, v) and elongations (V, 5) (1 = round; 0 for a view that is not
    #: tracked); None from a client that does not track (or an older one).
    axes2d: npt.NDArray[np.float32] | None = None
    elongation2d: npt.NDArray[np.float32] | None = None


# -- the records -------------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Hello:
    """A client introduces itself: its name, its views, their image sizes and their cameras' frame rates."""

    KIND: ClassVar[str] = "hello"
    client: str
    views: tuple[str, ...]
    sizes: tuple[tuple[int, int], ...]  # (width, height) pixels, one per view
    track: bool = False  # it tracks head, hands and feet (sends features2d worth triangulating)
    instance: str | None = None  # the client process's own id: a restarted client has a new one
    #: Frames per second each view's camera or video delivers (0: it does not say); absent from older clients.
    rates: tuple[float, ...] = ()

    def pack(self) -> list[bytes | memoryview]:
        header: dict[str, Any] = {"client": self.client, "views": list(self.views),
                                  "sizes": [[int(w), int(h)] for w, h in self.sizes], "track": bool(self.track)}
        if self.instance is not None:
            header["instance"] = self.instance
        if self.rates:
            header["rates"] = [float(r) for r in self.rates]
        return wire.pack(self.KIND, header)

    @classmethod
    def from_message(cls, msg: wire.Message) -> Hello:
        _expect_kind(msg, cls.KIND)
        client = _name(msg, "client")
        views = _names(msg, "views")
        if not views:
            raise _bad(msg, "views", views, "a list of the client's view names (none given)")
        if len(set(views)) != len(views):
            raise _bad(msg, "views", views, "each view once")
        sizes = msg.header.get("sizes")
        if (not isinstance(sizes, list) or len(sizes) != len(views)
                or not all(isinstance(s, list) and len(s) == 2 and all(_is_int(v) and v > 0 for v in s)
                           for s in sizes)):
            raise _bad(msg, "sizes", sizes, f"an image size [width, height] per view ({len(views)})")
        rates = msg.header.get("rates", [])
        if not (isinstance(rates, list) and len(rates) in (0, len(views))
                and all(_is_finite_number(r) and r >= 0 for r in rates)):
            raise _bad(msg, "rates", rates, f"a frame rate >= 0 per view ({len(views)}), or none")
        return cls(client=client, views=views, sizes=tuple((w, h) for w, h in sizes),
                   track=_flag(msg, "track", False), instance=_optional_text(msg, "instance"),
                   rates=tuple(float(r) for r in rates))


@dataclass(frozen=True)
class Welcome:
    """The server registered the client: the voxel grid to carve on, and who the server is."""

    KIND: ClassVar[str] = "welcome"
    grid: VoxelGrid
    fps: float = 0.0  # the trigger rate; 0: as fast as the clients answer
    views: tuple[str, ...] = ()  # every view of the server's rig
    session: str = ""  # names this run of the server (a restarted server is a new session)

    def pack(self) -> list[bytes | memoryview]:
        return wire.pack(self.KIND, {
            "grid_lo": self.grid.lower.tolist(), "grid_hi": self.grid.upper.tolist(),
            "grid_shape": [int(n) for n in self.grid.shape], "fps": float(self.fps), "views": list(self.views),
            "session": self.session})

    @classmethod
    def from_message(cls, msg: wire.Message) -> Welcome:
        _expect_kind(msg, cls.KIND)
        lower, upper = _numbers(msg, "grid_lo", 3), _numbers(msg, "grid_hi", 3)
        shape = msg.header.get("grid_shape")
        if not (isinstance(shape, list) and len(shape) == 3 and all(_is_int(n) and n > 0 for n in shape)):
            raise _bad(msg, "grid_shape", shape, "3 voxel counts")
        try:
            grid = VoxelGrid(lower=np.array(lower), upper=np.array(upper), shape=tuple(shape))
        except GridError as exc:
            raise wire.WireError(f"welcome: fields 'grid_lo', 'grid_hi', 'grid_shape' make no grid ({exc})") from None
        fps = _number(msg, "fps", 0.0)
        if fps < 0:
            raise _bad(msg, "fps", fps, "a trigger rate >= 0")
        views = _names(msg, "views") if "views" in msg.header else ()
        session = _optional_text(msg, "session") or ""
        return cls(grid=grid, fps=fps, views=views, session=session)


@dataclass(frozen=True)
class Refuse:
    """The server will not take the client (the reason is for a person to read)."""

    KIND: ClassVar[str] = "refuse"
    reason: str

    def pack(self) -> list[bytes | memoryview]:
        return wire.pack(self.KIND, {"reason": self.reason})

    @classmethod
    def from_message(cls, msg: wire.Message) -> Refuse:
        _expect_kind(msg, cls.KIND)
        reason = msg.header.get("reason")
        if not isinstance(reason, str):
            raise _bad(msg, "reason", reason, "text")
        return cls(reason=reason)


@dataclass(frozen=True)
class Warming:
    """A client that joined is still compiling its kernels, and alive."""

    KIND: ClassVar[str] = "warming"
    client: str

    def pack(self) -> list[bytes | memoryview]:
        return wire.pack(self.KIND, {"client": self.client})

    @classmethod
    def from_message(cls, msg: wire.Message) -> Warming:
        _expect_kind(msg, cls.KIND)
        return cls(client=_name(msg, "client"))


@dataclass(frozen=True)
class Ready:
    """A client has its tables and kernels: the server may trigger it."""

    KIND: ClassVar[str] = "ready"
    client: str

    def pack(self) -> list[bytes | memoryview]:
        return wire.pack(self.KIND, {"client": self.client})

    @classmethod
    def from_message(cls, msg: wire.Message) -> Ready:
        _expect_kind(msg, cls.KIND)
        return cls(client=_name(msg, "client"))


@dataclass(frozen=True, eq=False)
class Trigger:
    """Grab frame ``frame`` now. ``predicted3d``: the parts' predicted positions, ndarray of shape (5, 3) float64
    world metres, NaN where unknown (a receiver also makes NaN of points beyond :data:`MAX_RANGE_M`); None when the
    server sends none (it does not triangulate) or knows none."""

    KIND: ClassVar[str] = "trigger"
    frame: int
    time: float  # the server's time.time() at the trigger, seconds
    predicted3d: npt.NDArray[np.float64] | None = None
    #: What the receiving client's trackers must correct, (N, 6) rows of
    #: :data:`vhcap.stages.parts3d.CORRECTION_COLUMNS` (the view: an index into that client's views), after they
    #: tracked frame ``corrections_frame``; None: none.
    corrections: npt.NDArray[np.float64] | None = None
    corrections_frame: int = -1

    def pack(self) -> list[bytes | memoryview]:
        arrays = {} if self.predicted3d is None else {"predicted3d": np.ascontiguousarray(self.predicted3d, np.float64)}
        header: dict[str, Any] = {"frame": int(self.frame), "time": float(self.time)}
        if self.corrections is not None and len(self.corrections):
            arrays["corrections"] = np.ascontiguousarray(self.corrections, np.float64)
            header["corrections_frame"] = int(self.corrections_frame)
        return wire.pack(self.KIND, header, arrays)

    @classmethod
    def from_message(cls, msg: wire.Message) -> Trigger:
        _expect_kind(msg, cls.KIND)
        frame = _count(msg, "frame")
        when = _number(msg, "time")
        corrections, corrections_frame = None, -1
        rows = msg.arrays.get("corrections")
        if rows is not None:
            if not (rows.ndim == 2 and rows.shape[1] == _CORRECTION_WIDTH and len(rows) <= _MAX_CORRECTIONS
                    and rows.dtype.kind == "f"):
                raise _bad_buffer(msg, "corrections", rows, f"float (N, {_CORRECTION_WIDTH}), N <= {_MAX_CORRECTIONS}")
            corrections = np.array(rows, np.float64)
            corrections_frame = _count(msg, "corrections_frame")
        array = msg.arrays.get("predicted3d")
        if array is None:
            return cls(frame=frame, time=when, corrections=corrections, corrections_frame=corrections_frame)
        _check_array(msg, "predicted3d", array, (_N_PARTS, 3), "f")
        points = np.array(array, np.float64)
        with np.errstate(invalid="ignore"):
            points[~(np.abs(points) <= MAX_RANGE_M).all(axis=1)] = np.nan  # NaN and inf too
        return cls(frame=frame, time=when, predicted3d=points if np.isfinite(points).any() else None,
                   corrections=corrections, corrections_frame=corrections_frame)


@dataclass(frozen=True, eq=False)
class Result:
    """A client's answer to one trigger: its partial hull and 2D features of its views (in the order it registered
    them), or, with ``eof``, that its files have ended (then ``hull_rle`` is empty and the arrays None)."""

    KIND: ClassVar[str] = "result"
    client: str
    frame: int
    views: tuple[str, ...]
    capture_times: tuple[float, ...]  # time.time() at each view's grab, seconds
    hull_rle: bytes = b""
    features2d: npt.NDArray[np.float32] | None = None  # (V, 5, 2) pixels (u, v), NaN where not tracked
    confidence2d: npt.NDArray[np.float32] | None = None  # (V, 5)
    timings_ms: Mapping[str, float] = field(default_factory=dict)  # the client's stages, milliseconds
    axes2d: npt.NDArray[np.float32] | None = None  # (V, 5, 2), from a tracking client (ClientFrame.axes2d)
    elongation2d: npt.NDArray[np.float32] | None = None  # (V, 5)
    previews: Mapping[int, tuple[bytes, bytes]] = field(default_factory=dict)  # view k -> (JPEG image, PNG silhouette)
    eof: bool = False

    @classmethod
    def of_part(cls, client: str, frame: int, capture_times: Sequence[float], part: ClientFrame, *,
                timings_ms: Mapping[str, float] | None = None,
                previews: Mapping[int, tuple[bytes, bytes]] | None = None) -> Result:
        """The result that sends ``part`` (``timings_ms``: default the part's own)."""
        return cls(client=client, frame=frame, views=tuple(part.views), capture_times=tuple(capture_times),
                   hull_rle=part.hull_rle, features2d=part.features2d, confidence2d=part.confidence2d,
                   timings_ms=dict(part.timings_ms if timings_ms is None else timings_ms), previews=previews or {},
                   axes2d=part.axes2d, elongation2d=part.elongation2d)

    @classmethod
    def end_of_files(cls, client: str, frame: int, views: Sequence[str], capture_times: Sequence[float]) -> Result:
        return cls(client=client, frame=frame, views=tuple(views), capture_times=tuple(capture_times), eof=True)

    @property
    def part(self) -> ClientFrame | None:
        """What the merge uses of this result; None at the end of the files."""
        if self.eof:
            return None
        return ClientFrame(self.views, self.hull_rle, self.features2d, self.confidence2d,  # type: ignore[arg-type]
                           dict(self.timings_ms), self.axes2d, self.elongation2d)

    def pack(self) -> list[bytes | memoryview]:
        header: dict[str, Any] = {"client": self.client, "frame": int(self.frame), "views": list(self.views),
                                  "capture_times": [float(t) for t in self.capture_times], "eof": bool(self.eof)}
        if self.eof:
            return wire.pack(self.KIND, header)
        header["timings_ms"] = {str(k): float(v) for k, v in self.timings_ms.items()}
        arrays: dict[str, npt.ArrayLike] = {"hull": np.frombuffer(self.hull_rle, np.uint8),
                                            "features2d": np.asarray(self.features2d, np.float32),
                                            "confidence2d": np.asarray(self.confidence2d, np.float32)}
        if self.axes2d is not None and self.elongation2d is not None:
            arrays["axes2d"] = np.asarray(self.axes2d, np.float32)
            arrays["elongation2d"] = np.asarray(self.elongation2d, np.float32)
        for k in sorted(self.previews):
            jpeg, png = self.previews[k]
            arrays[f"preview_jpeg_{k}"] = np.frombuffer(jpeg, np.uint8)
            arrays[f"silhouette_png_{k}"] = np.frombuffer(png, np.uint8)
        return wire.pack(self.KIND, header, arrays)

    @classmethod
    def from_message(cls, msg: wire.Message, *, views: Sequence[str], grid: VoxelGrid) -> Result:
        """Check a result against what the receiver expects of its sender: the ``views`` it registered (so the
        arrays' shapes) and the ``grid`` its hull must be a hull of (checked whole, without decoding it)."""
        _expect_kind(msg, cls.KIND)
        client = _name(msg, "client")
        frame = _count(msg, "frame")
        eof = _flag(msg, "eof", False)
        views = tuple(views)
        got_views = msg.header.get("views")
        if got_views != list(views):
            raise _bad(msg, "views", got_views, f"the client's views {list(views)}")
        n = len(views)
        times = msg.header.get("capture_times")
        if not (isinstance(times, list) and len(times) == n and all(_is_finite_number(t) for t in times)):
            raise _bad(msg, "capture_times", times, f"a capture time (seconds) per view ({n})")
        capture_times = tuple(float(t) for t in times)
        if eof:
            return cls.end_of_files(client, frame, views, capture_times)
        a = msg.arrays
        hull = _array(msg, "hull", None, "u")
        if hull.dtype != np.uint8:
            raise _bad_buffer(msg, "hull", hull, "bytes (uint8)")
        try:  # the whole buffer, before anything is decoded: RLE of another grid, or corrupt, is refused here
            rle.check(hull, grid)
        except rle.RLEError as exc:
            raise wire.WireError(f"result: buffer 'hull' is no hull of this grid: {exc}") from None
        features2d = _array(msg, "features2d", (n, _N_PARTS, 2), "f").astype(np.float32, copy=False)
        confidence2d = _array(msg, "confidence2d", (n, _N_PARTS), "f").astype(np.float32, copy=False)
        axes2d = elongation2d = None
        if "axes2d" in a or "elongation2d" in a:  # from a tracking client; both or neither
            axes2d = _array(msg, "axes2d", (n, _N_PARTS, 2), "f").astype(np.float32, copy=False)
            elongation2d = _array(msg, "elongation2d", (n, _N_PARTS), "f").astype(np.float32, copy=False)
        timings = msg.header.get("timings_ms", {})
        if not (isinstance(timings, dict) and all(_is_finite_number(v) for v in timings.values())):
            raise _bad(msg, "timings_ms", timings, "milliseconds by stage name")
        previews = {}
        for k in range(n):
            jpeg, png = a.get(f"preview_jpeg_{k}"), a.get(f"silhouette_png_{k}")
            if jpeg is None and png is None:
                continue
            for name, array in ((f"preview_jpeg_{k}", jpeg), (f"silhouette_png_{k}", png)):
                if array is None or array.dtype != np.uint8 or array.ndim != 1:
                    raise _bad_buffer(msg, name, array, "bytes (uint8), with its partner")
            previews[k] = (jpeg.tobytes(), png.tobytes())  # type: ignore[union-attr]
        return cls(client=client, frame=frame, views=views, capture_times=capture_times, hull_rle=hull.tobytes(),
                   features2d=features2d, confidence2d=confidence2d,
                   timings_ms={str(k): float(v) for k, v in timings.items()}, previews=previews,
                   axes2d=axes2d, elongation2d=elongation2d)


@dataclass(frozen=True)
class Bye:
    """From the server: the capture is over. From a client (``client`` set): it leaves."""

    KIND: ClassVar[str] = "bye"
    client: str | None = None

    def pack(self) -> list[bytes | memoryview]:
        return wire.pack(self.KIND, {} if self.client is None else {"client": self.client})

    @classmethod
    def from_message(cls, msg: wire.Message) -> Bye:
        _expect_kind(msg, cls.KIND)
        return cls(client=_name(msg, "client") if "client" in msg.header else None)


ServerMessage = Union[Welcome, Refuse, Trigger, Bye]
_FROM_SERVER_RECORDS: dict[str, Any] = {record.KIND: record for record in (Welcome, Refuse, Trigger, Bye)}
#: The kinds each side sends (what the other passes to :func:`vhcap.formats.wire.unpack` as ``expect``).
FROM_SERVER = frozenset(_FROM_SERVER_RECORDS)
FROM_CLIENT = frozenset(record.KIND for record in (Hello, Warming, Ready, Result, Bye))


def from_server(msg: wire.Message) -> ServerMessage:
    """The record of a message from the server (every one reads without context)."""
    record = _FROM_SERVER_RECORDS.get(msg.kind)
    if record is None:
        raise wire.WireError(f"unexpected {msg.kind!r} message from a server")
    return record.from_message(msg)


def sender(msg: wire.Message) -> str:
    """The client a message from a client names (every one does): what the receiver looks up before it checks the
    rest against what that client registered (:meth:`Result.from_message`)."""
    return _name(msg, "client")


# -- field checks ------------------------------------------------------------------------------------------------------

def _short(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _bad(msg: wire.Message, key: str, value: Any, expected: str) -> wire.WireError:
    return wire.WireError(f"{msg.kind}: field {key!r} is {_short(value)}, expected {expected}")


def _bad_buffer(msg: wire.Message, name: str, array: np.ndarray | None, expected: str) -> wire.WireError:
    got = "missing" if array is None else f"{array.dtype} {list(array.shape)}"
    return wire.WireError(f"{msg.kind}: buffer {name!r} is {got}, expected {expected}")


def _expect_kind(msg: wire.Message, kind: str) -> None:
    if msg.kind != kind:
        raise wire.WireError(f"a {msg.kind!r} message is no {kind!r}")


def _is_int(value: Any) -> bool:
    return type(value) is int  # JSON true is no 1


def _is_finite_number(value: Any) -> bool:
    return type(value) in (int, float) and math.isfinite(value)


def _name(msg: wire.Message, key: str) -> str:
    value = msg.header.get(key)
    if not isinstance(value, str) or not value:
        raise _bad(msg, key, value, "a name (non-empty text)")
    return value


def _optional_text(msg: wire.Message, key: str) -> str | None:
    value = msg.header.get(key)
    if value is not None and not isinstance(value, str):
        raise _bad(msg, key, value, "text")
    return value


def _names(msg: wire.Message, key: str) -> tuple[str, ...]:
    value = msg.header.get(key)
    if not isinstance(value, list) or not all(isinstance(v, str) and v for v in value):
        raise _bad(msg, key, value, "a list of names")
    return tuple(value)


def _flag(msg: wire.Message, key: str, default: bool) -> bool:
    value = msg.header.get(key, default)
    if not isinstance(value, bool):
        raise _bad(msg, key, value, "true or false")
    return value


def _count(msg: wire.Message, key: str) -> int:
    value = msg.header.get(key)
    if not _is_int(value) or value < 0:
        raise _bad(msg, key, value, "a whole number >= 0")
    return value


def _number(msg: wire.Message, key: str, default: float | None = None) -> float:
    value = msg.header.get(key, default)
    if not _is_finite_number(value):
        raise _bad(msg, key, value, "a finite number")
    return float(value)


def _numbers(msg: wire.Message, key: str, n: int) -> list[float]:
    value = msg.header.get(key)
    if not (isinstance(value, list) and len(value) == n and all(_is_finite_number(v) for v in value)):
        raise _bad(msg, key, value, f"{n} finite numbers")
    return [float(v) for v in value]


def _array(msg: wire.Message, name: str, shape: tuple[int, ...] | None, kinds: str) -> np.ndarray:
    """Buffer ``name`` of the given shape (None: any 1-D) and dtype kind, or a WireError naming it."""
    array = msg.arrays.get(name)
    _check_array(msg, name, array, shape, kinds)
    return array  # type: ignore[return-value]


def _check_array(msg: wire.Message, name: str, array: np.ndarray | None, shape: tuple[int, ...] | None,
                 kinds: str) -> None:
    shape_ok = array is not None and (array.ndim == 1 if shape is None else array.shape == shape)
    if not shape_ok or array.dtype.kind not in kinds:  # type: ignore[union-attr]
        what = {"f": "floats", "u": "bytes"}.get(kinds, kinds)
        raise _bad_buffer(msg, name, array, f"{what} of shape {list(shape) if shape else '[n]'}")
