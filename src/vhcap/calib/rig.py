"""Rig files: a set of cameras in aniposelib's ``CameraGroup.dump`` TOML layout.

One table per camera, ``[cam_0]`` ... ``[cam_N]``, ordered by the number in the table name, each with
``name``, ``size = [width, height]``, ``matrix`` (3x3 K), ``distortions`` (k1, k2, p1, p2[, k3]),
``rotation`` (Rodrigues vector, world -> camera) and ``translation``; plus a free ``[metadata]``
table (aniposelib writes ``adjusted`` and ``error``). Pose2Sim's Calib.toml is the same layout with
``[cam_01]`` names, float sizes, four distortions and extra keys such as ``fisheye``; extra keys are
ignored.

Neither aniposelib nor FreeMoCap records the length unit: translations are in whatever unit the
calibration board was measured in, and FreeMoCap asks for millimetres. vhcap reads the unit from
``unit=`` or from metadata ``units`` / ``unit`` / ``length_unit``, converts to metres, and writes
``units = "m"`` (aniposelib ignores metadata, so its loader still reads our files).
"""

from __future__ import annotations

import datetime
import logging
import math
import os
import re
import tomllib
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vhcap.calib.camera import Camera
from vhcap.formats.files import write_text_atomic

log = logging.getLogger(__name__)

#: Metres per unit, by the (lower-case) names accepted for the translation unit.
UNIT_SCALES: dict[str, float] = {
    **dict.fromkeys(("m", "metre", "metres", "meter", "meters"), 1.0),
    **dict.fromkeys(("cm", "centimetre", "centimetres", "centimeter", "centimeters"), 1e-2),
    **dict.fromkeys(("mm", "millimetre", "millimetres", "millimeter", "millimeters"), 1e-3),
}
#: Metadata keys that may state the translation unit, in the order they are looked up.
UNIT_KEYS: tuple[str, ...] = ("units", "unit", "length_unit")

_CAMERA_TABLE = re.compile(r"cam_(\d+)")
_CAMERA_KEYS = ("name", "size", "matrix", "distortions", "rotation", "translation")


class RigError(ValueError):
    """A rig file that cannot be read; the message names the file, the table and the key."""


@dataclass(frozen=True)
class Rig:
    """The cameras of a studio, in file order, and the file's free metadata."""

    cameras: tuple[Camera, ...]
    metadata: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        cameras = tuple(self.cameras)
        for camera in cameras:
            if not isinstance(camera, Camera):
                raise TypeError(f"Rig cameras must be Camera objects, got {type(camera).__name__}")
        names = [camera.name for camera in cameras]
        duplicates = sorted({name for name in names if names.count(name) > 1})
        if duplicates:
            raise ValueError(f"Rig camera names must be unique, repeated: {duplicates}")
        object.__setattr__(self, "cameras", cameras)
        object.__setattr__(self, "metadata", dict(self.metadata))

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(camera.name for camera in self.cameras)

    def index(self, name: str) -> int:
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no camera named {name!r} in the rig; cameras: {list(self.names)}") from None

    def __getitem__(self, key: str | int) -> Camera:
        if isinstance(key, str):
            return self.cameras[self.index(key)]
        return self.cameras[key]

    def __len__(self) -> int:
        return len(self.cameras)

    def __iter__(self) -> Iterator[Camera]:
        return iter(self.cameras)


# -- reading ---------------------------------------------------------------------------------------


def load_rig(path: str | os.PathLike[str], *, unit: str | None = None) -> Rig:
    """Read a rig file (aniposelib / Pose2Sim / FreeMoCap TOML) with translations converted to metres.

    ``unit`` states the translation unit and wins over the file's metadata; without either the
    file is taken to be in metres. The returned metadata has the unit keys removed, because the
    rig is then in metres whatever the file said.
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RigError(f"{path}: not a valid TOML file: {exc}") from None
    return loads_rig(text, source=path, unit=unit)


def loads_rig(text: str, *, source: str | os.PathLike[str] = "<string>", unit: str | None = None) -> Rig:
    """Parse rig TOML text (as :func:`load_rig` does a file); ``source`` names it in error messages."""
    path = source
    explicit_scale = None
    if unit is not None:
        explicit_scale = _unit_scale(unit, lambda message: ValueError(f"unit={unit!r}: {message}"))
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{path}: not a valid TOML file: {exc}") from None
    except RecursionError:
        raise RigError(f"{path}: not a valid rig file: its TOML nests too deeply") from None

    metadata = document.get("metadata", {})
    if not isinstance(metadata, dict):
        raise RigError(f"{path}: metadata: expected a table, got {_describe(metadata)}")

    tables_by_number: dict[int, str] = {}
    for table_name, table in document.items():
        if table_name == "metadata":
            continue
        match = _CAMERA_TABLE.fullmatch(table_name)
        if match is None:
            looks_like_camera = table_name.lower().startswith("cam") or (isinstance(table, dict) and "matrix" in table)
            if looks_like_camera:
                raise RigError(f"{path}: [{table_name}]: camera tables must be named cam_<number>, e.g. [cam_0]")
            log.warning("%s: ignoring [%s], which is neither a camera table nor [metadata]", path, table_name)
            continue
        if not isinstance(table, dict):
            raise RigError(f"{path}: {table_name}: expected a [{table_name}] table, got {_describe(table)}")
        number = int(match.group(1))
        if number in tables_by_number:
            other = tables_by_number[number]
            raise RigError(f"{path}: [{table_name}] and [{other}] give the same camera number {number}")
        tables_by_number[number] = table_name
    if not tables_by_number:
        raise RigError(f"{path}: no camera tables ([cam_0], [cam_1], ...) found")

    scale = explicit_scale if explicit_scale is not None else _metadata_scale(path, metadata)
    cameras = []
    table_of_name: dict[str, str] = {}
    for number in sorted(tables_by_number):
        table_name = tables_by_number[number]
        camera = _read_camera(path, table_name, document[table_name])
        if camera.name in table_of_name:
            raise RigError(
                f"{path}: [{table_name}] name: {camera.name!r} is already the name of [{table_of_name[camera.name]}]"
            )
        table_of_name[camera.name] = table_name
        cameras.append(camera.scaled(scale) if scale != 1.0 else camera)
    rig_metadata = {key: value for key, value in metadata.items() if key not in UNIT_KEYS}
    return Rig(cameras=tuple(cameras), metadata=rig_metadata)


def _read_camera(path: str | os.PathLike[str], table_name: str, table: dict[str, Any]) -> Camera:
    def error(key: str, message: str) -> RigError:
        return RigError(f"{path}: [{table_name}] {key}: {message}")

    for key in _CAMERA_KEYS:
        if key not in table:
            raise error(key, "missing key")
    ignored = sorted(set(table) - set(_CAMERA_KEYS))
    if ignored:
        log.debug("%s: [%s]: ignoring keys %s", path, table_name, ignored)

    name = table["name"]
    if not isinstance(name, str):
        raise error("name", f"expected a string, got {_describe(name)}")
    size = _numbers(table["size"], ((2,),), lambda message: error("size", message))
    if not all(value > 0 and float(value).is_integer() for value in size):
        raise error("size", f"expected two positive integers [width, height], got {table['size']!r}")
    shapes_by_key = {"matrix": ((3, 3),), "distortions": ((4,), (5,)), "rotation": ((3,),), "translation": ((3,),)}
    arrays = {
        key: _numbers(table[key], shapes, lambda message, key=key: error(key, message))
        for key, shapes in shapes_by_key.items()
    }
    try:
        return Camera(name=name, size=(int(size[0]), int(size[1])), **arrays)
    except ValueError as exc:
        # Camera's messages name the field, so this still says file, table and key.
        raise RigError(f"{path}: [{table_name}] {str(exc).removeprefix(f'camera {name!r}: ')}") from None


def _numbers(value: Any, shapes: tuple[tuple[int, ...], ...], error: Any) -> np.ndarray:
    """A (nested) TOML array of finite numbers with one of ``shapes``; bools and strings are refused."""

    def leaves(item: Any) -> Iterator[Any]:
        if isinstance(item, list):
            for element in item:
                yield from leaves(element)
        else:
            yield item

    expected = " or ".join(_shape_text(shape) for shape in shapes)
    for leaf in leaves(value):
        if isinstance(leaf, bool) or not isinstance(leaf, (int, float)):
            raise error(f"expected {expected} numbers, got non-numeric value {leaf!r}")
    try:
        array = np.array(value, dtype=np.float64)
    except ValueError:
        raise error(f"expected {expected} numbers, got a ragged array {value!r}") from None
    if array.shape not in shapes:
        raise error(f"expected {expected} numbers, got {_shape_text(array.shape)}")
    if not np.isfinite(array).all():
        raise error(f"expected finite numbers, got {value!r}")
    return array


def _shape_text(shape: tuple[int, ...]) -> str:
    return "x".join(str(length) for length in shape) if shape else "a single number"


def _metadata_scale(path: str | os.PathLike[str], metadata: dict[str, Any]) -> float:
    stated = {key: metadata[key] for key in UNIT_KEYS if key in metadata}
    scales = {
        key: _unit_scale(value, lambda message, key=key: RigError(f"{path}: [metadata] {key}: {message}"))
        for key, value in stated.items()
    }
    if len(set(scales.values())) > 1:
        raise RigError(f"{path}: [metadata] {', '.join(stated)}: the unit keys disagree: {stated}")
    if not scales and "charuco_square_size" in metadata:
        log.warning(
            "%s: FreeMoCap-style rig without a unit key: reading translations as metres; FreeMoCap "
            "measures the board in millimetres, so pass unit='mm' if that is what it was",
            path,
        )
    return next(iter(scales.values()), 1.0)


def _unit_scale(value: Any, error: Any) -> float:
    accepted = "m, cm, mm, or spelt out (metre, meters, centimetres, millimeter, ...)"
    if not isinstance(value, str) or value.strip().lower() not in UNIT_SCALES:
        raise error(f"unknown unit {value!r}; accepted, in any case: {accepted}")
    return UNIT_SCALES[value.strip().lower()]


def _describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"


# -- writing ---------------------------------------------------------------------------------------


def save_rig(rig: Rig, path: str | os.PathLike[str], *, metadata: Mapping[str, Any] | None = None) -> None:
    """Write ``rig`` as a TOML rig file in metres, atomically (temporary file + rename).

    ``metadata`` entries are added to (and override) ``rig.metadata``. Values may be str, bool,
    int, float, date/time, lists of those, or tables of those (anything tomllib reads);
    ``units = "m"`` is always recorded. Floats are
    written with repr(), so the file reads back to exactly the same cameras.
    """
    write_text_atomic(Path(path), dumps_rig(rig, metadata=metadata))
    log.info("wrote rig with %d cameras to %s", len(rig.cameras), path)


def dumps_rig(rig: Rig, *, metadata: Mapping[str, Any] | None = None) -> str:
    """The rig file's text (see :func:`save_rig`)."""
    merged = {**rig.metadata, **(metadata or {})}
    merged = {"units": "m", **{key: value for key, value in merged.items() if key not in UNIT_KEYS}}

    lines: list[str] = []
    for number, camera in enumerate(rig.cameras):
        lines += [
            f"[cam_{number}]",
            f"name = {_toml_string(camera.name)}",
            f"size = [{camera.size[0]}, {camera.size[1]}]",
            f"matrix = [{', '.join(_toml_floats(row) for row in camera.matrix)}]",
            f"distortions = {_toml_floats(camera.distortions)}",
            f"rotation = {_toml_floats(camera.rotation)}",
            f"translation = {_toml_floats(camera.translation)}",
            "",
        ]
    _write_table(lines, "metadata", merged)
    return "\n".join(lines).rstrip("\n") + "\n"


def _write_table(lines: list[str], dotted_name: str, table: Mapping[str, Any]) -> None:
    """Append ``[dotted_name]`` with its plain keys, then its sub-tables (TOML needs that order)."""
    lines.append(f"[{dotted_name}]")
    subtables = []
    for key, value in table.items():
        _string_key(key, f"[{dotted_name}]")
        if isinstance(value, Mapping):
            subtables.append((key, value))
        else:
            lines.append(f"{_toml_key(key)} = {_toml_value(value, f'{dotted_name}.{key}')}")
    lines.append("")
    for key, value in subtables:
        _write_table(lines, f"{dotted_name}.{_toml_key(key)}", value)


def _toml_value(value: Any, where: str) -> str:
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, (float, np.floating)):
        return _toml_float(float(value))
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (datetime.datetime, datetime.date, datetime.time)):
        return value.isoformat()  # tomllib hands out TOML dates and times as these
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(item, f"{where}[{i}]") for i, item in enumerate(value)) + "]"
    if isinstance(value, Mapping):  # only reached inside arrays: top-level tables become [sub.tables]
        items = [
            f"{_toml_key(_string_key(key, where))} = {_toml_value(item, f'{where}.{key}')}"
            for key, item in value.items()
        ]
        return "{" + ", ".join(items) + "}"
    raise ValueError(
        f"metadata {where}: cannot write a {type(value).__name__} ({value!r}) to TOML; "
        "use str, bool, int, float, dates, lists of those or tables"
    )


def _string_key(key: Any, where: str) -> str:
    if not isinstance(key, str):
        raise ValueError(f"metadata key {key!r} in {where}: keys must be strings")
    return key


def _toml_float(value: float) -> str:
    if math.isnan(value):
        return "nan"
    return repr(value)  # repr is the shortest string that reads back to the same float; 'inf' is TOML too


def _toml_floats(values: np.ndarray) -> str:
    return "[" + ", ".join(_toml_float(float(value)) for value in values) + "]"


def _toml_string(text: str) -> str:
    escaped = []
    for character in text:
        if character in '"\\':
            escaped.append("\\" + character)
        elif ord(character) < 0x20 or ord(character) == 0x7F:
            escaped.append(f"\\u{ord(character):04X}")
        else:
            escaped.append(character)
    return '"' + "".join(escaped) + '"'


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else _toml_string(key)
