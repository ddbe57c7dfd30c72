"""Rigs from other tools' files, so that users can keep a calibration they already have (and write theirs back).

- aniposelib / Anipose / FreeMoCap / Pose2Sim: one ``.toml`` in aniposelib's layout, any table names;
  :func:`vhcap.calib.rig.load_rig` reads it (the unit from ``unit=`` or the file's metadata, else metres).
  Pose2Sim's ``Calib.toml`` has ``[cam01]``-style tables, sizes as floats, four distortions and ``fisheye = false``.
- EasyMocap: ``intri.yml`` (``names``, ``K_<name>``, ``dist_<name>``, optionally ``H_<name>``/``W_<name>``) and
  ``extri.yml`` (``R_<name>`` Rodrigues vector or ``Rot_<name>`` matrix, ``T_<name>``), OpenCV FileStorage YAML,
  world-to-camera, translations in metres (EasyMocap's rule). EasyMocap keeps no image size unless H_/W_ are there;
  then ``size`` must be given. Its files do not say whether a lens is fisheye, so nothing can be refused there.
- OpenCV FileStorage, one YAML or XML file per camera named after it (``cam0.yml``, ``left.xml``): the intrinsics as
  ``CameraMatrix`` / ``DistortionCoeffs``, or as OpenCV's calibration sample writes them (``camera_matrix``,
  ``distortion_coefficients``, ``image_width``, ``image_height``), and the world-to-camera pose as a Rodrigues vector
  (``RotationVector``, ``rvec``) or a 3x3 matrix (``R``, ``RotationMatrix``) and a translation
  (``TranslationVector``, ``tvec``, ``T``); untagged ``{rows, cols, data}`` maps (ROS's camera_info) are read too.
  The unit is ``unit=``, else a ``units`` entry in the file, else metres. Files that say fisheye
  (``fisheye_model: 1``, ``distortion_model: equidistant``) are refused.

Cameras from several files are ordered as rig tables are: by the last number in the file name
(:func:`vhcap.calib.rig.order_by_number`).
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import tomli_w

from vhcap.calib.camera import Camera
from vhcap.calib.rig import (
    NO_FISHEYE,
    UNIT_KEYS,
    Rig,
    RigError,
    load_rig,
    order_by_number,
    unit_scale,
)
from vhcap.formats.files import atomic_path, write_text_atomic

log = logging.getLogger(__name__)

#: Suffixes of OpenCV FileStorage files that :func:`import_rig` reads as one camera each.
OPENCV_SUFFIXES = (".xml", ".yml", ".yaml")

# The names each field goes by in per-camera OpenCV files, first found wins (the pose keys are checked to agree).
_MATRIX_KEYS = ("CameraMatrix", "camera_matrix", "cameraMatrix", "K")
_DISTORTION_KEYS = ("DistortionCoeffs", "distortion_coefficients", "distCoeffs", "dist_coeffs", "D", "dist")
_ROTATION_KEYS = ("RotationVector", "rotation_vector", "rvec", "RotationMatrix", "rotation_matrix", "R", "Rot")
_TRANSLATION_KEYS = ("TranslationVector", "translation_vector", "tvec", "T")
_WIDTH_KEYS = ("image_width", "ImageWidth", "width")
_HEIGHT_KEYS = ("image_height", "ImageHeight", "height")
_SIZE_KEYS = ("ImageSize", "image_size", "imageSize")  # [width, height]
_MODEL_KEYS = ("distortion_model", "DistortionModel", "camera_model", "model")
_FISHEYE_FLAG_KEYS = ("fisheye_model", "fisheye")
_FISHEYE_MODELS = ("fisheye", "equidistant", "kannala_brandt", "kannala-brandt", "kb4", "opencv_fisheye")


class ImportError_(RigError):  # noqa: N801 - ImportError is a builtin
    """A file of another tool that cannot be read; the message names the file and the field."""


# -- OpenCV FileStorage ------------------------------------------------------------------------------------------------


def _open_storage(path: Path) -> cv2.FileStorage:
    if not path.is_file():
        raise ImportError_(f"{path}: no such file")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as exc:  # OpenCV 5's binding wraps some parse errors in a SystemError
        detail = str(exc if isinstance(exc, cv2.error) else exc.__cause__ or exc).strip()
        where = re.search(r"\((\d+)\): ([^']*)'", detail)  # OpenCV says "in function '<file>(<line>): <what>'"
        raise ImportError_(f"{path}: not an OpenCV YAML/XML file: "
                           + (f"line {where.group(1)}: {where.group(2)}" if where else detail)) from None
    if not storage.isOpened():
        raise ImportError_(f"{path}: OpenCV cannot read this file")
    if not storage.root().isMap():  # getNode() on anything else fails an assertion
        storage.release()
        raise ImportError_(f"{path}: expected keys and values at the top of the file, as OpenCV writes them")
    return storage


def _text(node: cv2.FileNode, path: Path, key: str) -> str:
    try:
        return node.string()
    except UnicodeDecodeError as exc:
        raise ImportError_(f"{path}: {key}: not UTF-8 text: {exc.reason} at byte {exc.start}") from None


def _node_value(node: cv2.FileNode, path: Path, key: str) -> float | str | np.ndarray:
    """A number, a string, or a float64 array: an !!opencv-matrix, a sequence of numbers, or an untagged
    ``{rows, cols, data}`` map."""
    if node.isInt() or node.isReal():
        return node.real()
    if node.isString():
        return _text(node, path, key)
    if node.isSeq():
        items = [node.at(k) for k in range(node.size())]
        if not all(item.isInt() or item.isReal() for item in items):
            raise ImportError_(f"{path}: {key}: expected a list of numbers")
        return np.array([item.real() for item in items], np.float64)
    # An !!opencv-matrix is a map of rows, cols, dt and data (an !!opencv-nd-matrix has sizes instead of rows and
    # cols); it is read here rather than by FileNode.mat(), which trips an assertion on a matrix whose data and size
    # disagree and can then corrupt the heap (OpenCV 5.1).
    if node.isMap() and node.getNode("data").isSeq():
        data = _node_value(node.getNode("data"), path, f"{key} data")
        sizes = node.getNode("sizes")
        dimensions = [sizes.at(k) for k in range(sizes.size())] if sizes.isSeq() else \
            [node.getNode("rows"), node.getNode("cols")]
        shape = tuple(int(d.real()) for d in dimensions if d.isInt() and d.real() >= 0)
        if len(shape) != len(dimensions) or int(np.prod(shape)) != np.size(data):
            raise ImportError_(f"{path}: {key}: the matrix's size (rows and cols, or sizes) does not match its "
                               f"{np.size(data)} numbers of data")
        return np.asarray(data).reshape(shape)
    raise ImportError_(f"{path}: {key}: expected a number, a string or a matrix (!!opencv-matrix)")


def _read_node(storage: cv2.FileStorage, path: Path, key: str, *, required: bool = True):
    node = storage.getNode(key)
    if node.empty() or node.isNone():
        if required:
            raise ImportError_(f"{path}: {key}: missing")
        return None
    return _node_value(node, path, key)


def _first(storage: cv2.FileStorage, path: Path, keys: Sequence[str]) -> tuple[str, Any] | None:
    """The first of ``keys`` the file has, and its value."""
    for key in keys:
        value = _read_node(storage, path, key, required=False)
        if value is not None:
            return key, value
    return None


def _array(path: Path, key: str, value: Any, sizes: Sequence[int]) -> np.ndarray:
    array = np.asarray(value, np.float64) if not isinstance(value, str) else None
    if array is None or array.size not in sizes:
        shown = value if isinstance(value, (str, float)) else f"shape {np.shape(value)}"
        raise ImportError_(f"{path}: {key}: expected {' or '.join(map(str, sizes))} numbers, got {shown}")
    return array.ravel()


def _rotation(path: Path, key: str, value: Any) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera (Rodrigues vector, 3x3 matrix) from either; a matrix must be a rotation. A vector is kept as
    it is (a trip through the matrix would change its last bits)."""
    values = _array(path, key, value, (3, 9))
    if values.size == 3:
        return values, cv2.Rodrigues(values)[0]
    matrix = values.reshape(3, 3)
    if not np.allclose(matrix @ matrix.T, np.eye(3), atol=1e-6) or np.linalg.det(matrix) <= 0:
        raise ImportError_(f"{path}: {key}: not a rotation matrix (R R^T = I, det R = +1): {matrix.tolist()}")
    return cv2.Rodrigues(matrix)[0].ravel(), matrix


def _distortions(path: Path, key: str, value: Any) -> np.ndarray:
    """k1 k2 p1 p2 [k3]; longer OpenCV vectors are accepted when the extra (rational, prism, tilt) terms are 0."""
    values = _array(path, key, value, (4, 5, 8, 12, 14))
    if values.size > 5 and np.any(values[5:] != 0):
        raise ImportError_(f"{path}: {key}: {values.size} coefficients with non-zero terms beyond k3; vhcap's model "
                           "has five (k1 k2 p1 p2 k3)")
    return values[:5]


def _refuse_fisheye(storage: cv2.FileStorage, path: Path) -> None:
    for key in _FISHEYE_FLAG_KEYS:
        node = storage.getNode(key)
        flag = node.real() if node.isInt() or node.isReal() else \
            _text(node, path, key).strip().lower() if node.isString() else 0
        if flag not in (0, "", "0", "false", "no"):
            raise ImportError_(f"{path}: {key} = {flag!r}: {NO_FISHEYE}")
    for key in _MODEL_KEYS:
        node = storage.getNode(key)
        model = _text(node, path, key) if node.isString() else ""
        if model.strip().lower() in _FISHEYE_MODELS:
            raise ImportError_(f"{path}: {key} = {model!r}: {NO_FISHEYE}")


def _opencv_size(storage: cv2.FileStorage, path: Path, size: tuple[int, int] | None) -> tuple[int, int]:
    width, height = _first(storage, path, _WIDTH_KEYS), _first(storage, path, _HEIGHT_KEYS)
    pair = _first(storage, path, _SIZE_KEYS)
    if width is not None and height is not None:
        found, keys = (width[1], height[1]), f"{width[0]}, {height[0]}"
    elif pair is not None:
        found, keys = tuple(_array(path, pair[0], pair[1], (2,))), pair[0]
    elif size is not None:
        return tuple(size)
    else:
        raise ImportError_(f"{path}: {', '.join(_WIDTH_KEYS[:1] + _HEIGHT_KEYS[:1] + _SIZE_KEYS[:1])}: the image "
                           "size is not in the file; give it (size=(width, height), --size WxH)")
    file_size = _whole_size(path, keys, *found)
    if size is not None and tuple(size) != file_size:
        log.warning("%s: %s say %dx%d, not the %dx%d given; using the file's", path, keys, *file_size, *size)
    return file_size


def _whole_size(path: Path, keys: str, width: Any, height: Any) -> tuple[int, int]:
    """(width, height) read from a file as numbers: both must be positive whole numbers."""
    if not all(isinstance(v, float) and v > 0 and v.is_integer() for v in (width, height)):
        raise ImportError_(f"{path}: {keys}: expected two positive whole numbers, got {width!r}, {height!r}")
    return int(width), int(height)


def _opencv_scale(storage: cv2.FileStorage, path: Path, unit: str | None) -> float:
    if unit is not None:
        return unit_scale(unit)
    stated = _first(storage, path, UNIT_KEYS)
    if stated is None:
        return 1.0
    try:
        return unit_scale(stated[1])
    except ValueError as exc:
        raise ImportError_(f"{path}: {stated[0]}: {exc}") from None


def load_opencv_camera(path: str | os.PathLike[str], *, size: tuple[int, int] | None = None,
                       unit: str | None = None) -> Camera:
    """One camera from an OpenCV FileStorage YAML/XML file (keys in the module docstring), named after the file's
    stem, with its translation in metres; ``size`` (w, h) if the file has none, ``unit`` if it is not metres."""
    path = Path(path)
    storage = _open_storage(path)
    try:
        _refuse_fisheye(storage, path)
        found = {}
        for field, keys in (("matrix", _MATRIX_KEYS), ("distortions", _DISTORTION_KEYS),
                            ("translation", _TRANSLATION_KEYS)):
            found[field] = _first(storage, path, keys)
            if found[field] is None:
                raise ImportError_(f"{path}: {keys[0]}: missing (also looked for {', '.join(keys[1:])})")
        rotations = [(key, value) for key in _ROTATION_KEYS
                     if (value := _read_node(storage, path, key, required=False)) is not None]
        if not rotations:
            raise ImportError_(f"{path}: {_ROTATION_KEYS[0]}: missing; the camera's pose needs a rotation "
                               f"({', '.join(_ROTATION_KEYS)}) and a translation (the extrinsic_parameters of "
                               "OpenCV's calibration sample are the board's poses, not the camera's)")
        camera_size = _opencv_size(storage, path, size)
        scale = _opencv_scale(storage, path, unit)
    finally:
        storage.release()

    rotation, camera_from_world = _rotation(path, *rotations[0])
    for key, value in rotations[1:]:
        _, other = _rotation(path, key, value)
        angle = np.linalg.norm(cv2.Rodrigues(other @ camera_from_world.T)[0])
        if angle > 1e-6:
            raise ImportError_(f"{path}: {rotations[0][0]}, {key}: the two rotations differ by {np.degrees(angle):.3g}"
                               " degrees")
    matrix_key, matrix = found["matrix"]
    try:
        return Camera(
            name=path.stem,
            size=camera_size,
            matrix=_array(path, matrix_key, matrix, (9,)).reshape(3, 3),
            distortions=_distortions(path, *found["distortions"]),
            rotation=rotation,
            translation=_array(path, found["translation"][0], found["translation"][1], (3,)) * scale,
        )
    except ValueError as exc:
        raise ImportError_(f"{path}: {exc}") from None


def load_opencv(paths: Sequence[str | os.PathLike[str]], *, size: tuple[int, int] | None = None,
                unit: str | None = None) -> Rig:
    """A rig from per-camera OpenCV FileStorage files (:func:`load_opencv_camera`), ordered by the number in their
    names (else as given)."""
    paths = [Path(p) for p in paths]
    if not paths:
        raise ImportError_("no OpenCV camera files given")
    stems: dict[str, Path] = {}
    for path in paths:
        if path.stem in stems:
            raise ImportError_(f"{stems[path.stem]}, {path}: two files for camera {path.stem!r} (the camera is named "
                               "after the file)")
        stems[path.stem] = path
    order, how = order_by_number([p.name for p in paths], what="file names")
    if len(paths) > 1:
        log.info("%s", how)
    cameras = tuple(load_opencv_camera(paths[k], size=size, unit=unit) for k in order)
    return Rig(cameras=cameras, metadata={"source": "OpenCV " + ", ".join(paths[k].name for k in order),
                                          "units": "m"})


# -- EasyMocap ---------------------------------------------------------------------------------------------------------


def _names(storage: cv2.FileStorage, path: Path) -> list[str]:
    node = storage.getNode("names")
    if node.empty() or not node.isSeq():
        raise ImportError_(f"{path}: names: missing, or not a list of camera names")
    names = []
    for k in range(node.size()):
        item = node.at(k)
        if not (item.isString() or item.isInt()):
            raise ImportError_(f"{path}: names[{k}]: expected a camera name")
        names.append(_text(item, path, f"names[{k}]") if item.isString() else str(int(item.real())))
    if not names:
        raise ImportError_(f"{path}: names: the list is empty")
    repeated = sorted({name for name in names if names.count(name) > 1})
    if repeated:
        raise ImportError_(f"{path}: names: cameras listed twice: {repeated}")
    return names


def load_easymocap(intri: str | os.PathLike[str], extri: str | os.PathLike[str], *,
                   size: tuple[int, int] | None = None, unit: str | None = None) -> Rig:
    """A rig from EasyMocap's ``intri.yml`` and ``extri.yml``; ``size`` (w, h) for cameras without H_/W_; ``unit``
    only if the files break EasyMocap's rule of metres."""
    intri, extri = Path(intri), Path(extri)
    scale = unit_scale(unit) if unit is not None else 1.0
    intrinsics, extrinsics = _open_storage(intri), _open_storage(extri)
    names = _names(intrinsics, intri)
    extri_names = _names(extrinsics, extri)
    missing = sorted(set(names) - set(extri_names))
    if missing:
        raise ImportError_(f"{extri}: names: no extrinsics for cameras {missing} listed in {intri}")
    cameras = []
    for name in names:
        matrix = _read_node(intrinsics, intri, f"K_{name}")
        distortions = _read_node(intrinsics, intri, f"dist_{name}", required=False)
        if distortions is None:  # EasyMocap's read_camera falls back to D_<name>
            distortions = _read_node(intrinsics, intri, f"D_{name}", required=False)
        if distortions is None:
            raise ImportError_(f"{intri}: dist_{name}: missing")
        width = _read_node(intrinsics, intri, f"W_{name}", required=False)
        height = _read_node(intrinsics, intri, f"H_{name}", required=False)
        if width is not None and height is not None:
            camera_size = _whole_size(intri, f"W_{name}, H_{name}", width, height)
        elif size is not None:
            camera_size = tuple(size)
        else:
            raise ImportError_(f"{intri}: W_{name}, H_{name}: the image size of camera {name!r} is not in the file; "
                               "give it (--size WxH)")
        rotation = _read_node(extrinsics, extri, f"R_{name}", required=False)
        if rotation is not None:
            rotation, _ = _rotation(extri, f"R_{name}", rotation)
        else:
            rotation, _ = _rotation(extri, f"Rot_{name}", _read_node(extrinsics, extri, f"Rot_{name}"))
        translation = _array(extri, f"T_{name}", _read_node(extrinsics, extri, f"T_{name}"), (3,))
        try:
            cameras.append(Camera(name=name, size=camera_size, matrix=matrix,
                                  distortions=_distortions(intri, f"dist_{name}", distortions),
                                  rotation=rotation, translation=translation * scale))
        except ValueError as exc:
            raise ImportError_(f"{intri} / {extri}: {exc}") from None
    return Rig(cameras=tuple(cameras), metadata={"source": f"EasyMocap {intri.name} + {extri.name}", "units": "m"})


def save_easymocap(rig: Rig, folder: str | os.PathLike[str]) -> tuple[Path, Path]:
    """Write ``intri.yml`` and ``extri.yml`` (with H_/W_ sizes) into ``folder``; returns their paths."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    paths = folder / "intri.yml", folder / "extri.yml"
    for path, kind in zip(paths, ("intri", "extri")):
        with atomic_path(path, suffix=".yml") as tmp:
            storage = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
            storage.write("names", list(rig.names))
            for camera in rig.cameras:
                if kind == "intri":
                    storage.write(f"K_{camera.name}", np.ascontiguousarray(camera.matrix))
                    storage.write(f"dist_{camera.name}", camera.distortions.reshape(1, 5).copy())
                    storage.write(f"H_{camera.name}", int(camera.size[1]))
                    storage.write(f"W_{camera.name}", int(camera.size[0]))
                else:
                    storage.write(f"R_{camera.name}", camera.rotation.reshape(3, 1).copy())
                    storage.write(f"Rot_{camera.name}", np.ascontiguousarray(camera.R))
                    storage.write(f"T_{camera.name}", camera.translation.reshape(3, 1).copy())
            storage.release()
    return paths


# -- Pose2Sim ----------------------------------------------------------------------------------------------------------


def load_pose2sim(path: str | os.PathLike[str], *, unit: str | None = None) -> Rig:
    """A rig from Pose2Sim's ``Calib.toml`` or any aniposelib-style TOML (metres unless ``unit`` or its metadata
    says otherwise); fisheye cameras are refused."""
    try:
        rig = load_rig(path, unit=unit)
    except RigError as exc:
        raise ImportError_(str(exc)) from None
    return Rig(cameras=rig.cameras, metadata={**rig.metadata, "source": f"{Path(path).name}"})


def save_pose2sim(rig: Rig, path: str | os.PathLike[str]) -> Path:
    """Write ``rig`` as Pose2Sim's Calib.toml (four distortions: k3 must be 0)."""
    path = Path(path)
    document = {}
    width = max(2, len(str(len(rig.cameras))))
    for number, camera in enumerate(rig.cameras, start=1):
        if camera.distortions[4] != 0:
            raise ValueError(f"camera {camera.name!r}: k3 = {camera.distortions[4]!r}: Pose2Sim keeps only k1 k2 p1 p2")
        document[f"cam_{number:0{width}d}"] = {
            "name": camera.name,
            "size": [float(camera.size[0]), float(camera.size[1])],  # Pose2Sim writes sizes as floats
            "matrix": camera.matrix.tolist(),
            "distortions": camera.distortions[:4].tolist(),
            "rotation": camera.rotation.tolist(),
            "translation": camera.translation.tolist(),
            "fisheye": False,
        }
    document["metadata"] = {"adjusted": False, "error": 0.0}
    write_text_atomic(path, tomli_w.dumps(document))
    return path


# -- any of them -------------------------------------------------------------------------------------------------------


def import_rig(paths: Sequence[str | os.PathLike[str]], *, size: tuple[int, int] | None = None,
               unit: str | None = None) -> Rig:
    """A rig from another tool's files, told apart by their names:

    - one ``.toml``: aniposelib / Anipose / FreeMoCap / Pose2Sim;
    - ``intri.yml`` + ``extri.yml``, or the folder that holds them: EasyMocap;
    - one or more OpenCV FileStorage ``.xml`` / ``.yml`` / ``.yaml`` files, one per camera, or a folder of them.

    ``size`` (width, height) is for cameras whose files lack one; ``unit`` (m, cm, mm) is the translations' unit
    when the files do not say it (it wins over what they say). Translations come back in metres.
    """
    paths = [Path(p) for p in paths]
    if unit is not None:
        try:
            unit_scale(unit)
        except ValueError as exc:
            raise ImportError_(f"unit={unit!r}: {exc}") from None
    if len(paths) == 1 and paths[0].is_dir():
        folder = paths[0]
        if (folder / "intri.yml").is_file() and (folder / "extri.yml").is_file():
            return load_easymocap(folder / "intri.yml", folder / "extri.yml", size=size, unit=unit)
        camera_files = sorted(p for p in folder.iterdir() if p.suffix.lower() in OPENCV_SUFFIXES and p.is_file())
        if not camera_files:
            raise ImportError_(f"{folder}: neither EasyMocap's intri.yml and extri.yml nor OpenCV camera files "
                               f"({', '.join(OPENCV_SUFFIXES)}) are in this folder")
        return load_opencv(camera_files, size=size, unit=unit)
    if len(paths) == 1 and paths[0].suffix.lower() == ".toml":
        return load_pose2sim(paths[0], unit=unit)
    stems = {p.stem.lower() for p in paths}
    if len(paths) == 2 and stems == {"intri", "extri"}:
        by_name = {p.stem.lower(): p for p in paths}
        return load_easymocap(by_name["intri"], by_name["extri"], size=size, unit=unit)
    if paths and all(p.suffix.lower() in OPENCV_SUFFIXES for p in paths):
        if stems & {"intri", "extri"}:
            raise ImportError_(f"{', '.join(map(str, paths))}: EasyMocap's intri.yml and extri.yml go together: give "
                               "both (or their folder), and no other files")
        return load_opencv(paths, size=size, unit=unit)
    raise ImportError_(
        f"cannot tell what {', '.join(map(str, paths))} are: expected a Pose2Sim Calib.toml (or any aniposelib-style "
        ".toml), EasyMocap's intri.yml and extri.yml (or the folder that holds them), or OpenCV .xml/.yml/.yaml "
        "files, one per camera (or a folder of them)"
    )
