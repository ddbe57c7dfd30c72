"""Rig files: a set of cameras in aniposelib's ``CameraGroup.dump`` TOML layout, read from any tool that writes it.

One table per camera, each with ``name``, ``size = [width, height]``, ``matrix`` (3x3 K), ``distortions``
(k1, k2, p1, p2[, k3]), ``rotation`` (Rodrigues vector, world -> camera) and ``translation``; plus a free
``[metadata]`` table (Anipose writes ``adjusted`` and ``error``, FreeMoCap its board). Extra keys are ignored.

Table names are free. aniposelib and FreeMoCap write ``[cam_0]`` ... ``[cam_N]``, Pose2Sim the camera's name
(``[cam01]``, or whatever its folders are called), and sizes as floats with four distortions. A table is a camera
table when it holds any of ``matrix``, ``distortions``, ``rotation``, ``translation``; one that lacks the others is an
error naming the missing key, and other tables are ignored with a warning.

Camera order: by the last number in each table's name when every name has one and no two share it (``cam_2`` before
``cam_10``), else the file's order; loading logs which. aniposelib's ``CameraGroup.load`` sorts the names as text
(``keys = sorted(master_dict.keys())``), so it reads its own eleven-camera file as cam_0, cam_1, cam_10, cam_2, ...;
vhcap keeps the order the cameras were written in, and writes ``[cam_00]`` ... ``[cam_10]`` (zero-padded to the
widest number) so that aniposelib reads vhcap's files in vhcap's order too.

Fisheye lenses (``fisheye = true``, aniposelib's ``FisheyeCamera``) are refused: vhcap has only the pinhole model with
OpenCV's five distortion coefficients.

Neither aniposelib nor FreeMoCap records the length unit: translations are in whatever unit the
calibration board was measured in, and FreeMoCap asks for millimetres. vhcap reads the unit from
``unit=`` or from metadata ``units`` / ``unit`` / ``length_unit``, converts to metres, and writes
``units = "m"`` (aniposelib ignores metadata, so its loader still reads our files).
"""

from __future__ import annotations

import datetime
import logging
import os
import re
import tomllib
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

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
#: What vhcap's pinhole model can do instead of a fisheye lens; every loader's refusal says it.
NO_FISHEYE = "vhcap has no fisheye lens model; calibrate with a pinhole model (k1 k2 p1 p2 k3)"

_CAMERA_KEYS = ("name", "size", "matrix", "distortions", "rotation", "translation")
#: A table holding any of these is meant as a camera (``name`` and ``size`` alone are too common to tell).
_CAMERA_HINT_KEYS = ("matrix", "distortions", "rotation", "translation")
#: A top-level value (not a table) with such a key is a camera table written wrong, not an unrelated key.
_CAMERA_LIKE_KEY = re.compile(r"cam(era)?[_-]?\d+", re.IGNORECASE)
_LAST_NUMBER = re.compile(r"(\d+)\D*$")


#: The metadata value of ``extrinsics`` in a rig of lenses only (``vhcap-calib --intrinsics DIR`` alone): its cameras
#: sit at the world origin until ``vhcap-calib --lenses RIG --floor DIR`` places them.
EXTRINSICS_MISSING = "missing"
#: A camera centre further than this from the world origin, in a file without a unit, is taken as a sign that its
#: translations are in millimetres (aniposelib and FreeMoCap record no unit): a studio is not 100 m across.
_FAR_CENTRE_M = 100.0


class RigError(ValueError):
    """A rig file that cannot be read; the message names the file, the table and the key."""


@dataclass(frozen=True)
class Rig:
    """The cameras of a studio, in the order of its file (see the module docstring), and the file's free metadata."""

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

    @property
    def placed(self) -> bool:
        """Are the cameras placed in the world (False for a rig of lenses only)?"""
        return self.metadata.get("extrinsics") != EXTRINSICS_MISSING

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


def load_rig(path: str | os.PathLike[str], *, unit: str | None = None, placed: bool = False) -> Rig:
    """Read a rig file (aniposelib / Anipose / Pose2Sim / FreeMoCap TOML) with translations converted to metres.

    ``unit`` states the translation unit and wins over the file's metadata; without either the
    file is taken to be in metres. The returned metadata has the unit keys removed, because the
    rig is then in metres whatever the file said. With ``placed``, a rig of lenses only is refused (for capture,
    where every camera must be in the world).
    """
    path = Path(path)
    try:
        text = path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise RigError(f"{path}: not a valid TOML file: {exc}") from None
    rig = loads_rig(text, source=path, unit=unit)
    if placed and not rig.placed:
        raise RigError(f"{path}: a rig of lenses only (extrinsics = \"{EXTRINSICS_MISSING}\" in its metadata): its "
                       f"cameras are not placed yet; place them with vhcap-calib --lenses {path} --floor DIR")
    return rig


def loads_rig(text: str, *, source: str | os.PathLike[str] = "<string>", unit: str | None = None) -> Rig:
    """Parse rig TOML text (as :func:`load_rig` does a file); ``source`` names it in error messages."""
    path = source
    explicit_scale = None
    if unit is not None:
        try:
            explicit_scale = unit_scale(unit)
        except ValueError as exc:
            raise ValueError(f"unit={unit!r}: {exc}") from None
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{path}: not a valid TOML file: {exc}") from None
    except RecursionError:
        raise RigError(f"{path}: not a valid rig file: its TOML nests too deeply") from None

    metadata = document.get("metadata", {})
    if not isinstance(metadata, dict):
        raise RigError(f"{path}: metadata: expected a table, got {_describe(metadata)}")
    table_names = _camera_table_names(path, document)
    if not table_names:
        raise RigError(f"{path}: no camera tables found (tables with name, size, matrix, distortions, rotation and "
                       "translation, e.g. [cam_0])")

    order, how = order_by_number([f"[{name}]" for name in table_names], what="table names")
    ordered_names = [table_names[k] for k in order]
    aniposelib_names = sorted(table_names)  # aniposelib's CameraGroup.load: keys = sorted(master_dict.keys())
    if ordered_names != aniposelib_names:
        how += ("; aniposelib's CameraGroup.load sorts table names as text and would read them as "
                + ", ".join(f"[{name}]" for name in aniposelib_names))
    log.log(logging.DEBUG if ordered_names == table_names == aniposelib_names else logging.INFO, "%s: %s", path, how)

    scale = explicit_scale if explicit_scale is not None else _metadata_scale(path, metadata)
    cameras = []
    table_of_name: dict[str, str] = {}
    for table_name in ordered_names:
        camera = _read_camera(path, table_name, document[table_name])
        if camera.name in table_of_name:
            raise RigError(
                f"{path}: [{table_name}] name: {camera.name!r} is already the name of [{table_of_name[camera.name]}]"
            )
        table_of_name[camera.name] = table_name
        cameras.append(camera.scaled(scale) if scale != 1.0 else camera)
    if explicit_scale is None and not any(key in metadata for key in UNIT_KEYS):
        far = max(cameras, key=lambda camera: float(np.linalg.norm(camera.centre_in_world)))
        distance = float(np.linalg.norm(far.centre_in_world))
        if distance > _FAR_CENTRE_M:
            log.warning("%s: no unit given, so translations are read as metres, and camera %r is then %.0f m from "
                        "the origin: if they are millimetres, say so (unit='mm', --unit mm)", path, far.name, distance)
    rig_metadata = {key: value for key, value in metadata.items() if key not in UNIT_KEYS}
    return Rig(cameras=tuple(cameras), metadata=rig_metadata)


def order_by_number(labels: Sequence[str], *, what: str) -> tuple[list[int], str]:
    """The order of cameras labelled ``labels`` (table or file names, in file order), and a sentence that says it.

    By the last number in each label when every label has one and no two share it (``cam_2`` before ``cam_10``);
    otherwise the labels' own order, and the sentence says why. Returns indices into ``labels``.
    """
    numbers = [_last_number(label) for label in labels]
    in_file_order = list(range(len(labels)))
    without = [label for label, number in zip(labels, numbers) if number is None]
    if without:
        return in_file_order, (f"cameras in file order, because {', '.join(without)} "
                               f"{'has' if len(without) == 1 else 'have'} no number in the name: {', '.join(labels)}")
    first_with: dict[int, str] = {}
    for label, number in zip(labels, numbers):
        if number in first_with:
            return in_file_order, (f"cameras in file order, because {first_with[number]} and {label} have the same "
                                   f"number {number} in their names: {', '.join(labels)}")
        first_with[number] = label
    order = sorted(in_file_order, key=lambda k: numbers[k])
    return order, f"cameras ordered by the number in their {what}: {', '.join(labels[k] for k in order)}"


def _last_number(label: str) -> int | None:
    match = _LAST_NUMBER.search(label)
    return int(match.group(1)) if match else None


def _camera_table_names(path: str | os.PathLike[str], document: dict[str, Any]) -> list[str]:
    """The document's camera tables, in file order; warns about the tables it ignores."""
    names = []
    for table_name, table in document.items():
        if table_name == "metadata":
            continue
        if isinstance(table, dict) and any(key in table for key in _CAMERA_HINT_KEYS):
            names.append(table_name)
        elif not isinstance(table, dict) and _CAMERA_LIKE_KEY.fullmatch(table_name):
            raise RigError(f"{path}: {table_name}: expected a [{table_name}] camera table, got {_describe(table)}")
        else:
            log.warning("%s: ignoring [%s], which is neither a camera table nor [metadata]", path, table_name)
    return names


def _read_camera(path: str | os.PathLike[str], table_name: str, table: dict[str, Any]) -> Camera:
    def error(key: str, message: str) -> RigError:
        return RigError(f"{path}: [{table_name}] {key}: {message}")

    fisheye = table.get("fisheye", False)
    if not isinstance(fisheye, bool):
        raise error("fisheye", f"expected true or false, got {_describe(fisheye)}")
    if fisheye:
        raise RigError(f"{path}: [{table_name}] fisheye = true: {NO_FISHEYE}")
    for key in _CAMERA_KEYS:
        if key not in table:
            raise error(key, f"missing key (a camera table has {', '.join(_CAMERA_KEYS)})")
    ignored = sorted(set(table) - set(_CAMERA_KEYS) - {"fisheye"})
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
    scales = {}
    for key, value in stated.items():
        try:
            scales[key] = unit_scale(value)
        except ValueError as exc:
            raise RigError(f"{path}: [metadata] {key}: {exc}") from None
    if len(set(scales.values())) > 1:
        raise RigError(f"{path}: [metadata] {', '.join(stated)}: the unit keys disagree: {stated}")
    if not scales and "charuco_square_size" in metadata:
        log.warning(
            "%s: FreeMoCap-style rig without a unit key: reading translations as metres; FreeMoCap "
            "measures the board in millimetres, so pass unit='mm' if that is what it was",
            path,
        )
    return next(iter(scales.values()), 1.0)


def unit_scale(unit: Any) -> float:
    """Metres per ``unit``: m, cm or mm, or spelt out (metre, meters, ...), in any case; a ValueError otherwise."""
    accepted = "m, cm, mm, or spelt out (metre, meters, centimetres, millimeter, ...)"
    if not isinstance(unit, str) or unit.strip().lower() not in UNIT_SCALES:
        raise ValueError(f"unknown unit {unit!r}; accepted, in any case: {accepted}")
    return UNIT_SCALES[unit.strip().lower()]


def _describe(value: Any) -> str:
    return f"{type(value).__name__} {value!r}"


# -- writing ---------------------------------------------------------------------------------------


def save_rig(rig: Rig, path: str | os.PathLike[str], *, metadata: Mapping[str, Any] | None = None) -> None:
    """Write ``rig`` as a TOML rig file in metres, atomically (temporary file + rename).

    ``metadata`` entries are added to (and override) ``rig.metadata``. Values may be str, bool,
    int, float, date/time, lists of those, or tables of those (anything tomllib reads; numpy
    scalars and arrays become numbers and lists); ``units = "m"`` is always recorded. Floats are
    written with repr(), so the file reads back to exactly the same cameras.
    """
    write_text_atomic(Path(path), dumps_rig(rig, metadata=metadata))
    log.info("wrote rig with %d cameras to %s", len(rig.cameras), path)


def dumps_rig(rig: Rig, *, metadata: Mapping[str, Any] | None = None) -> str:
    """The rig file's text (see :func:`save_rig`): ``[cam_<i>]`` tables zero-padded to the widest number, so that
    aniposelib's text sort of the table names keeps the cameras' order, then ``[metadata]``."""
    merged = {**rig.metadata, **(metadata or {})}
    merged = {"units": "m", **{key: value for key, value in merged.items() if key not in UNIT_KEYS}}
    width = len(str(max(len(rig.cameras) - 1, 0)))
    document: dict[str, Any] = {
        f"cam_{number:0{width}d}": {
            "name": camera.name,
            "size": [int(camera.size[0]), int(camera.size[1])],
            "matrix": camera.matrix.tolist(),
            "distortions": camera.distortions.tolist(),
            "rotation": camera.rotation.tolist(),
            "translation": camera.translation.tolist(),
        }
        for number, camera in enumerate(rig.cameras)
    }
    document["metadata"] = toml_ready(merged, "metadata")
    return tomli_w.dumps(document)


def toml_ready(value: Any, where: str) -> Any:
    """``value`` as the plain Python types tomli_w writes (numpy scalars and arrays converted), checked all the way
    down; a ValueError naming ``where`` and the key for anything TOML cannot hold (None, sets, non-string keys)."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)  # nan and inf are TOML too
    if isinstance(value, str):
        return value
    if isinstance(value, datetime.time) and value.tzinfo is not None:
        raise ValueError(f"{where}: cannot write the time {value!r} to TOML: TOML times have no time zone")
    if isinstance(value, (datetime.datetime, datetime.date, datetime.time)):
        return value  # tomllib hands out TOML dates and times as these
    if isinstance(value, np.ndarray):
        value = value.tolist()
        if not isinstance(value, list):
            return toml_ready(value, where)
    if isinstance(value, (list, tuple)):
        return [toml_ready(item, f"{where}[{i}]") for i, item in enumerate(value)]
    if isinstance(value, Mapping):
        table = {}
        for key, item in value.items():
            if not isinstance(key, str):
                raise ValueError(f"{where}: key {key!r}: TOML keys must be strings")
            table[key] = toml_ready(item, f"{where}.{key}")
        return table
    raise ValueError(
        f"{where}: cannot write a {type(value).__name__} ({value!r}) to TOML; "
        "use str, bool, int, float, dates, lists of those or tables"
    )
