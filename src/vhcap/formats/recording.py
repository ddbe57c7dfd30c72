"""``recording.npz``: what the capture server records, written crash-safely. Writer, recovery and reader.

While capturing, frames are appended to a journal directory beside the target (``recording.npz.journal/``):
``meta.json`` (written atomically at the start, and again when :meth:`RecordingWriter.update_settings` adds what is
learnt later, e.g. the cameras' frame rates) and ``frames.log``, a sequence of records, each::

    b"VHJ1" | u32 n_parts | (u32 length | bytes) * n_parts | u32 crc32 of everything after the magic

where the parts are one :mod:`vhcap.formats.wire` message of kind ``frame`` (:meth:`FrameRecord.pack`): the header
{frame, status, trigger_time} and the buffers ``hull``, ``features3d``, ``confidence3d``, ``features2d``,
``confidence2d``, ``capture_times`` (see below). Journals of the previous release hold the same message under the
kind ``result``; they are read as well. Every record is written to the OS as it is appended, so a server killed with
SIGKILL loses at most the record it was writing; :func:`recover` packs every complete record into a valid
``recording.npz``. A clean stop packs the journal the same way and removes it.

When the volume fills up (or writing fails otherwise), :meth:`RecordingWriter.append` cuts the torn record off, syncs
the journal and raises :class:`RecordingFull`; the journal is then left for :func:`recover` with ``out`` on another
volume (packing needs about as much room again as the journal holds, so it is never tried on the full one).

``recording.npz`` (``format_version`` 1) holds ``rig_toml``, ``grid_lo``/``grid_hi``/``grid_shape``, ``views``,
``part_names``, and per frame F: ``frame_index``, ``status`` (0 complete, 1 incomplete: some client's data missing),
``trigger_time``, ``hull_data``/``hull_offsets`` (the merged hull's RLE bytes of frame f are
``hull_data[hull_offsets[f]:hull_offsets[f + 1]]``, empty where no hull was made), ``features3d`` (F, 5, 3) with NaN
where lost, ``confidence3d`` (F, 5), ``features2d`` (F, V, 5, 2) pixels (u, v) with NaN where not tracked,
``confidence2d`` (F, V, 5), ``capture_times`` (F, V) seconds (NaN where the view is missing), and ``settings`` (JSON).
"""

from __future__ import annotations

import errno
import functools
import io
import json
import logging
import os
import shutil
import struct
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO, Iterator, Sequence

import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES
from vhcap.calib import RigError, loads_rig
from vhcap.formats import rle, wire
from vhcap.formats.files import atomic_path, load_npz, write_text_atomic
from vhcap.formats.grid import VoxelGrid

log = logging.getLogger(__name__)

RECORDING_FORMAT_VERSION = 1
STATUS_COMPLETE, STATUS_INCOMPLETE = 0, 1
_MAGIC = b"VHJ1"
#: The wire kind of a journal record; the previous release wrote them as ``result`` (the client's message's kind).
JOURNAL_KIND, _OLD_JOURNAL_KIND = "frame", "result"
_MAX_RECORD = 256 * 1024 * 1024
#: The server carves at most 512 voxels per axis; a recording claiming more is refused before a hull is decoded.
MAX_GRID_AXIS = 1024


#: The capture server warns before the first trigger when the recording's volume holds less than this many seconds.
LOW_DISK_SECONDS = 5 * 60
#: A generous visual hull of one person, for estimating a frame's size before any is recorded: the floor area its
#: voxel columns cover (m²; a hull carved from few cameras is much wider than the body) and the RLE runs per column
#: (runs go along z: empty below, the body, empty above, and a gap where the arms are).
_PERSON_FOOTPRINT_M2, _RUNS_PER_COLUMN = 0.5, 4


class RecordingError(ValueError):
    """A recording or its journal is malformed (the text names the file and what is wrong)."""


class RecordingFull(RecordingError):
    """Writing the recording failed: its volume is full (ENOSPC, EDQUOT) or another OS error. The capture must stop;
    the journal keeps ``frames_safe`` whole frames, synced, for :func:`recover` with ``out`` on another volume."""

    def __init__(self, path: Path, journal: Path, frames_safe: int, cause: OSError, *, packing: bool = False) -> None:
        self.path, self.journal, self.frames_safe, self.cause = path, journal, frames_safe, cause
        self.disk_full = cause.errno in (errno.ENOSPC, errno.EDQUOT)
        what = "the disk is full" if self.disk_full else f"writing failed ({cause.strerror or cause})"
        super().__init__(
            f"{path}: {what}{' while packing the recording' if packing else ''}; {frames_safe} frames are safe in "
            f"{journal}: recover them onto another volume with `vhcap-server --recover {path} --out OTHER.npz`")


def journal_dir(path: str | Path) -> Path:
    return Path(str(path) + ".journal")


@dataclass(frozen=True)
class FrameRecord:
    """One recorded frame, as the server assembled it."""

    frame: int
    status: int
    trigger_time: float
    hull_rle: bytes
    features3d: npt.NDArray[np.float64]  # (5, 3), NaN where lost
    confidence3d: npt.NDArray[np.float64]  # (5,)
    features2d: npt.NDArray[np.float32]  # (V, 5, 2)
    confidence2d: npt.NDArray[np.float32]  # (V, 5)
    capture_times: npt.NDArray[np.float64]  # (V,)

    def pack(self) -> list[bytes | memoryview]:
        """The journal record's parts: one wire message of kind :data:`JOURNAL_KIND`."""
        return wire.pack(JOURNAL_KIND, {"frame": self.frame, "status": self.status, "trigger_time": self.trigger_time},
                         {"hull": np.frombuffer(self.hull_rle, np.uint8), "features3d": self.features3d,
                          "confidence3d": self.confidence3d, "features2d": self.features2d,
                          "confidence2d": self.confidence2d, "capture_times": self.capture_times})

    @classmethod
    def unpack(cls, parts: Sequence[bytes], *, n_views: int) -> FrameRecord:
        """A record from its parts (of kind ``frame``, or ``result`` as the previous release wrote them), every
        field and shape checked against the journal's ``n_views``; :class:`vhcap.formats.wire.WireError` names
        what is wrong."""
        msg = wire.unpack(parts, max_buffer_bytes=_MAX_RECORD, expect={JOURNAL_KIND, _OLD_JOURNAL_KIND})
        frame = wire.field_of(msg, "frame", int)
        status = wire.field_of(msg, "status", int)
        if status not in (STATUS_COMPLETE, STATUS_INCOMPLETE):
            raise wire.WireError(f"{msg.kind}: frame {frame}: field 'status' is {status}, expected "
                                 f"{STATUS_COMPLETE} or {STATUS_INCOMPLETE}")
        trigger_time = float(wire.field_of(msg, "trigger_time", (int, float)))
        a = msg.arrays
        hull = a.get("hull")
        if hull is None or hull.dtype != np.uint8 or hull.ndim != 1:
            got = "missing" if hull is None else f"{hull.dtype} {list(hull.shape)}"
            raise wire.WireError(f"{msg.kind}: frame {frame}: buffer 'hull' is {got}, expected bytes")
        shapes = {"features3d": (len(PART_NAMES), 3), "confidence3d": (len(PART_NAMES),),
                  "features2d": (n_views, len(PART_NAMES), 2), "confidence2d": (n_views, len(PART_NAMES)),
                  "capture_times": (n_views,)}
        for key, shape in shapes.items():
            got = a.get(key)
            if got is None or got.shape != shape or got.dtype.kind != "f":
                what = "missing" if got is None else f"{got.dtype} {list(got.shape)}"
                raise wire.WireError(f"{msg.kind}: frame {frame}: buffer {key!r} is {what}, expected floats "
                                     f"{list(shape)}")
        return cls(frame=frame, status=status, trigger_time=trigger_time, hull_rle=hull.tobytes(),
                   features3d=a["features3d"], confidence3d=a["confidence3d"], features2d=a["features2d"],
                   confidence2d=a["confidence2d"], capture_times=a["capture_times"])


class RecordingWriter:
    """Append frames to the journal as they arrive; :meth:`close` packs ``recording.npz``.

    meta: ``rig_toml`` (str), ``grid_lo``/``grid_hi`` (3 floats), ``grid_shape`` (3 ints), ``views`` (names),
    ``settings`` (dict).
    """

    def __init__(self, path: str | Path, meta: dict[str, Any]) -> None:
        self.path = Path(path)
        self.journal = journal_dir(self.path)
        if self.journal.exists():
            raise RecordingError(
                f"{self.journal} exists: an earlier capture did not finish; run `vhcap-server --recover "
                f"{self.path}` to keep it, or delete the folder"
            )
        try:
            self.journal.mkdir(parents=True)
        except OSError as exc:
            raise RecordingError(f"{self.journal}: cannot start the recording ({exc.strerror or exc})") from None
        self._meta = {"format_version": RECORDING_FORMAT_VERSION, **meta}
        try:
            write_text_atomic(self.journal / "meta.json", json.dumps(self._meta))
            # Unbuffered: each record goes to the OS in whole as it is appended (it survives SIGKILL of this
            # process), and a failed write leaves nothing in a buffer for close() to fail on again.
            self._log: BinaryIO = open(self.journal / "frames.log", "ab", buffering=0)
        except OSError as exc:
            shutil.rmtree(self.journal, ignore_errors=True)
            raise RecordingError(f"{self.journal}: cannot start the recording ({exc.strerror or exc})") from None
        self.n_frames = 0
        self.n_bytes = 0  # of frames.log, whole records only
        #: Set when writing failed (see :meth:`append`, :meth:`close`): the journal is kept, nothing is packed.
        self.stopped: RecordingFull | None = None

    def update_settings(self, **settings: Any) -> None:
        """Add ``settings`` (JSON values) to the recording's settings: ``meta.json`` is replaced atomically, so a
        killed server's journal holds either the old settings or the new ones."""
        self._meta = {**self._meta, "settings": {**self._meta.get("settings", {}), **settings}}
        write_text_atomic(self.journal / "meta.json", json.dumps(self._meta))

    def append(self, record: FrameRecord) -> None:
        """Append one frame to the journal. On an OS error (a full disk) the torn record is cut off, the journal is
        synced and closed, and :class:`RecordingFull` is raised (again on every later call)."""
        if self.stopped is not None:
            raise self.stopped
        data = memoryview(_encode_record(record))
        try:
            while data:
                written = self._log.write(data)
                if not written:  # write(2) returning 0 for a regular file: no room, without saying so
                    raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                data = data[written:]
            self._log.flush()
        except OSError as exc:
            self._give_up(exc)
            raise self.stopped from exc  # type: ignore[misc]
        self.n_bytes = self._log.tell()
        self.n_frames += 1

    def _give_up(self, cause: OSError, *, packing: bool = False) -> None:
        where = self.journal / "frames.log"
        if not self._log.closed:
            try:
                self._log.truncate(self.n_bytes)
            except OSError as exc:  # recovery drops a torn last record anyway
                log.warning("%s: could not cut off the torn record at byte %d (%s)", where, self.n_bytes, exc)
            try:
                os.fsync(self._log.fileno())
            except OSError as exc:
                log.warning("%s: could not sync the journal to disk (%s)", where, exc)
            try:
                self._log.close()
            except OSError:
                pass
        self.stopped = RecordingFull(self.path, self.journal, self.n_frames, cause, packing=packing)
        log.warning("%s: %s (%s); the journal keeps its %d whole frames", self.path, cause.strerror or cause,
                    "packing it" if packing else f"appending the frame after {self.n_frames}", self.n_frames)

    def close(self) -> Path:
        """Pack the journal into the recording and remove the journal; returns the recording's path.

        Never after :meth:`append` failed, and never raising for want of room: then the journal is left in place for
        :func:`recover` (``out`` on another volume), :attr:`stopped` says so, and the journal's path is returned."""
        if self.stopped is not None:
            return self.journal
        if self._log.closed:
            return self.path
        self._log.close()
        try:
            pack_journal(self.journal, self.path)
        except OSError as exc:  # the partial .npz is gone (atomic_path); the journal is whole
            self._give_up(exc, packing=True)
            return self.journal
        shutil.rmtree(self.journal)
        return self.path


def _encode_record(record: FrameRecord) -> bytes:
    """One journal record (see the module's docstring)."""
    parts = [bytes(p) for p in record.pack()]
    body = struct.pack("<I", len(parts)) + b"".join(struct.pack("<I", len(p)) + p for p in parts)
    return _MAGIC + body + struct.pack("<I", zlib.crc32(body))


def estimate_frame_bytes(grid: VoxelGrid, *, n_views: int) -> int:
    """A generous estimate of the bytes one frame takes in the journal (and about as many in ``recording.npz``),
    before any frame is recorded: the fixed part (header and per-view arrays, measured on an empty frame) plus the
    run-length hull of a person: :data:`_RUNS_PER_COLUMN` runs in every (x, y) voxel column through a floor area of
    :data:`_PERSON_FOOTPRINT_M2`, each run a varint as long as a whole column's length needs."""

    nx, ny, nz = grid.shape
    size = grid.voxel_size
    column_area = float(size[0] * size[1])
    columns = min(nx * ny, int(np.ceil(_PERSON_FOOTPRINT_M2 / column_area))) if column_area > 0 else nx * ny
    varint_bytes = max(1, (nz.bit_length() + 6) // 7)
    n_parts = len(PART_NAMES)
    empty = FrameRecord(frame=2 ** 31, status=STATUS_INCOMPLETE, trigger_time=1.0e9 + 0.123456789, hull_rle=b"",
                        features3d=np.zeros((n_parts, 3)), confidence3d=np.zeros(n_parts),
                        features2d=np.zeros((n_views, n_parts, 2), np.float32),
                        confidence2d=np.zeros((n_views, n_parts), np.float32), capture_times=np.zeros(n_views))
    return len(_encode_record(empty)) + rle.HEADER_SIZE + columns * _RUNS_PER_COLUMN * varint_bytes


def room_for(path: str | Path, frame_bytes: float, *, fps: float) -> tuple[int, float]:
    """The free bytes on the volume that recording ``path`` goes to, and the seconds of frames of ``frame_bytes`` at
    ``fps`` they hold. Until the end each frame is on disk twice over: in the journal, and in ``recording.npz``
    packed from it beside the journal before the journal is removed."""
    free = shutil.disk_usage(Path(path).absolute().parent).free
    return free, free / max(2.0 * frame_bytes * fps, 1e-9)


def read_journal(journal: str | Path) -> tuple[dict[str, Any], Iterator[FrameRecord]]:
    """The meta and the intact records of a journal. A torn last record is dropped with a warning; a corrupt record
    in the middle (a flipped bit on disk) is skipped, and reading goes on at the next record's magic, which the
    checksum keeps from being found by accident."""
    journal = Path(journal)
    try:
        meta = json.loads((journal / "meta.json").read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise RecordingError(f"{journal}: no meta.json (not a vhcap recording journal)") from None
    except (json.JSONDecodeError, UnicodeDecodeError, RecursionError) as exc:
        raise RecordingError(f"{journal}/meta.json: not JSON ({type(exc).__name__}: {exc})") from None
    _check_meta(meta, journal / "meta.json")
    data = (journal / "frames.log").read_bytes() if (journal / "frames.log").is_file() else b""
    return meta, _records(data, journal / "frames.log", len(meta.get("views", [])))


def _check_meta(meta: Any, where: Path) -> None:
    if not isinstance(meta, dict):
        raise RecordingError(f"{where}: not a JSON object")
    if meta.get("format_version") != RECORDING_FORMAT_VERSION:
        raise RecordingError(f"{where}: format_version {meta.get('format_version')!r}, "
                             f"this vhcap reads {RECORDING_FORMAT_VERSION}")
    checks = {"rig_toml": lambda v: isinstance(v, str),
              "views": lambda v: isinstance(v, list) and all(isinstance(x, str) for x in v),
              "grid_lo": lambda v: _numbers(v, 3), "grid_hi": lambda v: _numbers(v, 3),
              "grid_shape": lambda v: _numbers(v, 3) and all(isinstance(x, int) and 1 <= x <= MAX_GRID_AXIS for x in v),
              "settings": lambda v: isinstance(v, dict)}
    for key, ok in checks.items():
        if key in meta and not ok(meta[key]):
            raise RecordingError(f"{where}: {key} is {str(meta[key])[:80]!r}, which is not what a server writes")


def _numbers(value: Any, n: int) -> bool:
    return (isinstance(value, list) and len(value) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in value))


def _records(data: bytes, where: Path, n_views: int) -> Iterator[FrameRecord]:
    position, n, skipped = 0, 0, 0
    while position < len(data):
        try:
            record, end = _record_at(data, position, n_views)
        except (ValueError, struct.error) as exc:
            following = data.find(_MAGIC, position + 1)
            if following < 0:
                log.warning("%s: the record at byte %d is torn (%s); keeping the %d records before it",
                            where, position, exc, n)
                return
            skipped += 1
            log.warning("%s: the record at byte %d is corrupt (%s); skipped to the next record at byte %d",
                        where, position, exc, following)
            position = following
            continue
        n += 1
        position = end
        yield record


def _record_at(data: bytes, start: int, n_views: int) -> tuple[FrameRecord, int]:
    stream = io.BytesIO(data)
    stream.seek(start)
    if _read(stream, 4) != _MAGIC:
        raise ValueError("bad magic")
    (n_parts,) = struct.unpack("<I", _read(stream, 4))
    if n_parts > wire.MAX_BUFFERS + 1:
        raise ValueError(f"{n_parts} parts")
    parts = []
    for _ in range(n_parts):
        (length,) = struct.unpack("<I", _read(stream, 4))
        if length > _MAX_RECORD:
            raise ValueError(f"part of {length} bytes")
        parts.append(_read(stream, length))
    (crc,) = struct.unpack("<I", _read(stream, 4))
    end = stream.tell()
    if zlib.crc32(data[start + 4: end - 4]) != crc:
        raise ValueError("checksum mismatch")
    return FrameRecord.unpack(parts, n_views=n_views), end


def _read(stream: io.BytesIO, n: int) -> bytes:
    got = stream.read(n)
    if len(got) != n:
        raise ValueError("truncated")
    return got


def pack_journal(journal: str | Path, path: str | Path) -> Path:
    """Write ``recording.npz`` from a journal's complete records (atomically)."""
    meta, records = read_journal(journal)
    frames = list(records)
    n_views = len(meta.get("views", []))
    n_parts = len(PART_NAMES)
    count = len(frames)
    out: dict[str, np.ndarray] = {
        "format_version": np.int64(RECORDING_FORMAT_VERSION),
        "rig_toml": np.array(meta.get("rig_toml", "")),
        "grid_lo": np.asarray(meta.get("grid_lo", [0, 0, 0]), np.float64),
        "grid_hi": np.asarray(meta.get("grid_hi", [0, 0, 0]), np.float64),
        "grid_shape": np.asarray(meta.get("grid_shape", [0, 0, 0]), np.int64),
        "views": np.array(meta.get("views", []), dtype=str),
        "part_names": np.array(PART_NAMES),
        "settings": np.array(json.dumps(meta.get("settings", {}))),
        "frame_index": np.array([r.frame for r in frames], np.int64),
        "status": np.array([r.status for r in frames], np.uint8),
        "trigger_time": np.array([r.trigger_time for r in frames], np.float64),
        "hull_offsets": np.cumsum([0] + [len(r.hull_rle) for r in frames]).astype(np.int64),
        "hull_data": np.frombuffer(b"".join(r.hull_rle for r in frames), np.uint8),
        "features3d": _stack([r.features3d for r in frames], (count, n_parts, 3), np.float64),
        "confidence3d": _stack([r.confidence3d for r in frames], (count, n_parts), np.float64),
        "features2d": _stack([r.features2d for r in frames], (count, n_views, n_parts, 2), np.float32),
        "confidence2d": _stack([r.confidence2d for r in frames], (count, n_views, n_parts), np.float32),
        "capture_times": _stack([r.capture_times for r in frames], (count, n_views), np.float64),
    }
    path = Path(path)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez(tmp, **out)
    log.info("packed %d frames into %s", count, path)
    return path


def _stack(items: list[np.ndarray], shape: tuple[int, ...], dtype: type) -> np.ndarray:
    if not items:
        return np.zeros(shape, dtype)
    try:
        return np.stack(items).astype(dtype).reshape(shape)
    except ValueError as exc:
        raise RecordingError(f"frame arrays do not agree in shape (expected {shape[1:]} per frame): {exc}") from None


def recover(path: str | Path, out: str | Path | None = None) -> Path:
    """Pack the journal a killed (or full-disk) server left beside ``path`` into a valid recording: ``path`` itself,
    or ``out`` (on another volume, when the journal's is full); returns the recording's path.

    The journal is removed only after packing succeeded, and only when packing in place: with ``out`` it is kept,
    for the user to delete once the recording is checked (a later capture to ``path`` refuses to start meanwhile).
    A failed write (a full disk) leaves no partial output and raises :class:`RecordingError` saying what to do."""
    journal = journal_dir(path)
    if not journal.is_dir():
        raise RecordingError(f"{journal}: no journal to recover (was the recording finished cleanly?)")
    target = Path(out) if out is not None else Path(path)
    in_place = target.absolute() == Path(path).absolute()
    try:
        pack_journal(journal, target)
    except OSError as exc:
        log_file = journal / "frames.log"
        size = log_file.stat().st_size if log_file.is_file() else 0
        if exc.errno in (errno.ENOSPC, errno.EDQUOT):
            raise RecordingError(
                f"{target}: the disk is full (the recording needs about {_size_text(size)}); the journal {journal} is "
                f"untouched: give --out on another volume, e.g. `vhcap-server --recover {path} --out OTHER.npz`"
            ) from None
        raise RecordingError(f"cannot recover {journal} into {target}: "
                             f"{exc.filename + ': ' if exc.filename else ''}{exc.strerror or exc}") from None
    if in_place:
        shutil.rmtree(journal)
    return target


def _size_text(n_bytes: float) -> str:
    for unit, scale in (("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= scale:
            return f"{n_bytes / scale:.1f} {unit}"
    return f"{int(n_bytes)} bytes"


_REQUIRED = ("rig_toml", "grid_lo", "grid_hi", "grid_shape", "views", "frame_index", "status", "trigger_time",
             "hull_offsets", "hull_data", "features3d", "confidence3d", "features2d", "confidence2d", "capture_times")


@dataclass(frozen=True)
class Recording:
    path: Path
    arrays: dict[str, np.ndarray]

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    @property
    def n_frames(self) -> int:
        return len(self.arrays["frame_index"])

    @property
    def views(self) -> tuple[str, ...]:
        return tuple(str(v) for v in self.arrays["views"])

    def hull_rle(self, f: int) -> bytes:
        o = self.arrays["hull_offsets"]
        return self.arrays["hull_data"][o[f]: o[f + 1]].tobytes()

    @functools.cached_property
    def grid(self) -> VoxelGrid:
        """The voxel grid the hulls were carved on."""
        try:
            return VoxelGrid(lower=self.arrays["grid_lo"], upper=self.arrays["grid_hi"],
                             shape=tuple(int(v) for v in self.arrays["grid_shape"]))
        except ValueError as exc:
            raise RecordingError(f"{self.path}: grid_lo/grid_hi/grid_shape: {exc}") from None

    def hull(self, f: int, *, out: np.ndarray | None = None) -> np.ndarray | None:
        """Frame ``f``'s merged hull (bool of ``self.grid.shape``), None where no hull was made."""
        data = self.hull_rle(f)
        try:
            return rle.decode(data, self.grid, out=out) if data else None
        except rle.RLEError as exc:
            raise RecordingError(f"{self.path}: frame {f}'s hull: {exc}") from None

    @property
    def settings(self) -> dict[str, Any]:
        """The capture's settings (a JSON object; {} when the recording has none)."""
        return _settings(self.arrays, self.path)

    def rig(self):  # -> vhcap.calib.Rig

        try:
            return loads_rig(str(self.arrays["rig_toml"]), source=f"{self.path}:rig_toml")
        except RigError as exc:
            raise RecordingError(str(exc)) from None


_KINDS = {"rig_toml": "U", "settings": "U", "views": "U", "grid_lo": "fiu", "grid_hi": "fiu", "grid_shape": "iu",
          "frame_index": "iu", "status": "iu", "trigger_time": "fiu", "hull_offsets": "iu", "hull_data": "u",
          "features3d": "f", "confidence3d": "f", "features2d": "f", "confidence2d": "f", "capture_times": "f"}
_KIND_TEXT = {"U": "text", "fiu": "numbers", "iu": "integers", "u": "bytes", "f": "floats"}


def _settings(arrays: dict[str, np.ndarray], path: Path) -> dict[str, Any]:
    try:
        settings = json.loads(str(arrays["settings"])) if "settings" in arrays else {}
    except (json.JSONDecodeError, RecursionError) as exc:
        raise RecordingError(f"{path}: settings is not JSON ({type(exc).__name__}: {exc})") from None
    if not isinstance(settings, dict):
        raise RecordingError(f"{path}: settings is not a JSON object")
    return settings


def read_recording(path: str | Path) -> Recording:
    """Read and check ``recording.npz``; raise :class:`RecordingError` naming the file and the field."""
    path = Path(path)
    if not path.is_file() and journal_dir(path).is_dir():
        raise RecordingError(f"{path}: not finished; a journal is beside it: run `vhcap-server --recover {path}`")
    arrays = load_npz(path, version=RECORDING_FORMAT_VERSION, required=_REQUIRED, error=RecordingError,
                      missing_hint="no such recording")
    for key in ("frame_index", "views", "hull_data"):
        if arrays[key].ndim != 1:
            raise RecordingError(f"{path}: {key} has shape {arrays[key].shape}, expected a list")
    f, v = len(arrays["frame_index"]), len(arrays["views"])
    expect = {"status": (f,), "trigger_time": (f,), "hull_offsets": (f + 1,), "features3d": (f, len(PART_NAMES), 3),
              "confidence3d": (f, len(PART_NAMES)), "features2d": (f, v, len(PART_NAMES), 2),
              "confidence2d": (f, v, len(PART_NAMES)), "capture_times": (f, v), "grid_shape": (3,), "grid_lo": (3,),
              "grid_hi": (3,)}
    for key, kinds in _KINDS.items():
        if key in arrays and arrays[key].dtype.kind not in kinds:
            raise RecordingError(f"{path}: {key} has dtype {arrays[key].dtype}, expected {_KIND_TEXT[kinds]}")
    for key in ("rig_toml", "settings"):
        if key in arrays and arrays[key].shape != ():
            raise RecordingError(f"{path}: {key} has shape {arrays[key].shape}, expected one string")
    for key, shape in expect.items():
        if arrays[key].shape != shape:
            raise RecordingError(f"{path}: {key} has shape {arrays[key].shape}, expected {shape}")
    if np.any(arrays["grid_shape"] < 1) or np.any(arrays["grid_shape"] > MAX_GRID_AXIS):
        raise RecordingError(f"{path}: grid_shape {arrays['grid_shape'].tolist()} is outside 1..{MAX_GRID_AXIS}")
    if not np.all(np.isfinite(arrays["grid_lo"])) or not np.all(np.isfinite(arrays["grid_hi"])):
        raise RecordingError(f"{path}: grid_lo/grid_hi must be 3 finite numbers each")
    _settings(arrays, path)
    if np.any((arrays["status"] != STATUS_COMPLETE) & (arrays["status"] != STATUS_INCOMPLETE)):
        raise RecordingError(f"{path}: status holds values other than {STATUS_COMPLETE} and {STATUS_INCOMPLETE}")
    offsets = arrays["hull_offsets"]
    if f and (offsets[0] != 0 or np.any(np.diff(offsets) < 0) or offsets[-1] != len(arrays["hull_data"])):
        raise RecordingError(f"{path}: hull_offsets do not index hull_data")
    return Recording(path=path, arrays=arrays)
