"""Rigs from other tools' files, so that users can keep a calibration they already have (and write theirs back).

- EasyMocap: ``intri.yml`` (``names``, ``K_<name>``, ``dist_<name>``, optionally ``H_<name>``/``W_<name>``) and
  ``extri.yml`` (``R_<name>`` Rodrigues vector or ``Rot_<name>`` matrix, ``T_<name>``), OpenCV FileStorage YAML,
  world-to-camera, translations in metres (EasyMocap's rule). EasyMocap keeps no image size unless H_/W_ are there;
  then ``size`` must be given.
- Pose2Sim: ``Calib.toml`` is aniposelib's layout (``[cam_01]`` tables, sizes as floats, four distortions, a
  ``fisheye`` key), in metres: :func:`vhcap.calib.rig.load_rig` reads it.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import cv2
import numpy as np

from vhcap.calib.camera import Camera
from vhcap.calib.rig import Rig, RigError, load_rig
from vhcap.formats.files import atomic_path, write_text_atomic

log = logging.getLogger(__name__)


class ImportError_(RigError):  # noqa: N801 - ImportError is a builtin
    """A file of another tool that cannot be read; the message names the file and the field."""


def _read_node(storage: cv2.FileStorage, path: Path, key: str, *, required: bool = True):
    node = storage.getNode(key)
    if node.empty() or node.isNone():
        if required:
            raise ImportError_(f"{path}: {key}: missing")
        return None
    if node.isInt() or node.isReal():
        return node.real()
    matrix = node.mat()
    if matrix is None:
        raise ImportError_(f"{path}: {key}: expected an !!opencv-matrix")
    return np.asarray(matrix, np.float64)


def _open_storage(path: Path) -> cv2.FileStorage:
    if not path.is_file():
        raise ImportError_(f"{path}: no such file")
    try:
        storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise ImportError_(f"{path}: not an OpenCV YAML/XML file: {exc.err}") from None
    if not storage.isOpened():
        raise ImportError_(f"{path}: OpenCV cannot read this file")
    return storage


def _names(storage: cv2.FileStorage, path: Path) -> list[str]:
    node = storage.getNode("names")
    if node.empty() or not node.isSeq():
        raise ImportError_(f"{path}: names: missing, or not a list of camera names")
    names = []
    for k in range(node.size()):
        item = node.at(k)
        names.append(item.string() if item.isString() else str(int(item.real())))
    if not names:
        raise ImportError_(f"{path}: names: the list is empty")
    return names


def load_easymocap(intri: str | os.PathLike[str], extri: str | os.PathLike[str], *,
                   size: tuple[int, int] | None = None) -> Rig:
    """A rig from EasyMocap's ``intri.yml`` and ``extri.yml``; ``size`` (w, h) for cameras without H_/W_."""
    intri, extri = Path(intri), Path(extri)
    intrinsics, extrinsics = _open_storage(intri), _open_storage(extri)
    names = _names(intrinsics, intri)
    extri_names = _names(extrinsics, extri)
    missing = sorted(set(names) - set(extri_names))
    if missing:
        raise ImportError_(f"{extri}: names: no extrinsics for cameras {missing} listed in {intri}")
    cameras = []
    for name in names:
        matrix = _read_node(intrinsics, intri, f"K_{name}")
        distortions = _read_node(intrinsics, intri, f"dist_{name}")
        width = _read_node(intrinsics, intri, f"W_{name}", required=False)
        height = _read_node(intrinsics, intri, f"H_{name}", required=False)
        if width is not None and height is not None:
            camera_size = (int(width), int(height))
        elif size is not None:
            camera_size = tuple(size)
        else:
            raise ImportError_(f"{intri}: W_{name}, H_{name}: the image size of camera {name!r} is not in the file; "
                               "give it (--size WxH)")
        rotation = _read_node(extrinsics, extri, f"R_{name}", required=False)
        if rotation is None:
            rotation_matrix = _read_node(extrinsics, extri, f"Rot_{name}")
            if rotation_matrix.shape != (3, 3):
                raise ImportError_(f"{extri}: Rot_{name}: expected a 3x3 matrix, got {rotation_matrix.shape}")
            rotation, _ = cv2.Rodrigues(rotation_matrix)
        translation = _read_node(extrinsics, extri, f"T_{name}")
        distortions = np.asarray(distortions, np.float64).ravel()
        if distortions.size > 5:
            if np.any(distortions[5:] != 0):
                raise ImportError_(f"{intri}: dist_{name}: {distortions.size} coefficients; vhcap's model has five")
            distortions = distortions[:5]
        try:
            cameras.append(Camera(name=name, size=camera_size, matrix=matrix, distortions=distortions,
                                  rotation=np.asarray(rotation).ravel(), translation=np.asarray(translation).ravel()))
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


def load_pose2sim(path: str | os.PathLike[str]) -> Rig:
    """A rig from Pose2Sim's ``Calib.toml`` (metres unless its metadata says otherwise)."""
    rig = load_rig(path)
    fisheye = []
    import tomllib

    document = tomllib.loads(Path(path).read_text(encoding="utf-8"))
    for table, values in document.items():
        if isinstance(values, dict) and values.get("fisheye") is True:
            fisheye.append(table)
    if fisheye:
        raise ImportError_(f"{path}: [{fisheye[0]}] fisheye = true: vhcap has no fisheye lens model")
    return Rig(cameras=rig.cameras, metadata={**rig.metadata, "source": f"Pose2Sim {Path(path).name}"})


def save_pose2sim(rig: Rig, path: str | os.PathLike[str]) -> Path:
    """Write ``rig`` as Pose2Sim's Calib.toml (four distortions: k3 must be 0)."""
    path = Path(path)
    lines = []
    for number, camera in enumerate(rig.cameras, start=1):
        if camera.distortions[4] != 0:
            raise ValueError(f"camera {camera.name!r}: k3 = {camera.distortions[4]!r}: Pose2Sim keeps only k1 k2 p1 p2")
        lines += [
            f"[cam_{number:02d}]",
            f'name = "{camera.name}"',
            f"size = [ {float(camera.size[0])!r}, {float(camera.size[1])!r},]",
            "matrix = [ " + ", ".join("[ " + ", ".join(repr(float(v)) for v in row) + ",]" for row in camera.matrix)
            + ",]",
            "distortions = [ " + ", ".join(repr(float(v)) for v in camera.distortions[:4]) + ",]",
            "rotation = [ " + ", ".join(repr(float(v)) for v in camera.rotation) + ",]",
            "translation = [ " + ", ".join(repr(float(v)) for v in camera.translation) + ",]",
            "fisheye = false",
            "",
        ]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    write_text_atomic(path, "\n".join(lines))
    return path


def import_rig(paths: list[str | os.PathLike[str]], *, size: tuple[int, int] | None = None) -> Rig:
    """A rig from another tool's files, told apart by their names: a Pose2Sim/aniposelib .toml, an EasyMocap
    intri.yml + extri.yml pair, or a folder holding that pair."""
    paths = [Path(p) for p in paths]
    if len(paths) == 1 and paths[0].is_dir():
        paths = [paths[0] / "intri.yml", paths[0] / "extri.yml"]
    if len(paths) == 1 and paths[0].suffix.lower() == ".toml":
        return load_pose2sim(paths[0])
    if len(paths) == 2:
        by_name = {p.stem.lower(): p for p in paths}
        if set(by_name) == {"intri", "extri"}:
            return load_easymocap(by_name["intri"], by_name["extri"], size=size)
    raise ImportError_(
        f"cannot tell what {', '.join(map(str, paths))} are: expected a Pose2Sim Calib.toml (or any aniposelib-style "
        ".toml), or EasyMocap's intri.yml and extri.yml (or the folder that holds them)"
    )
