"""A take folder: what the studio recorded, and (for synthetic takes) the truth. Reader and writer.

Layout::

    take/
      rig.toml                      cameras (aniposelib TOML layout, see vhcap.calib.rig)
      videos/<camera name>.avi      the take, one video per camera, frames in lockstep
      background/<camera name>.avi  the empty studio (at least 30 frames)
      truth.npz                     synthetic takes only (see below)

``truth.npz`` (``format_version`` 1) holds:

- ``joints`` (F, J, 3) world metres, ``joint_names`` = :data:`vhcap.JOINT_NAMES`, in one convention on every body
  (:mod:`vhcap.synth.body`): hips, knees, ankles, shoulders, elbows and wrists are joint centres, the pelvis is the
  mid-point of the hips, the head is the head's centre (the head ellipsoid's), the neck is the neck base;
- ``fps``, ``init_frames`` (frames at the start in the init pose), ``camera_names``, ``image_size`` (width, height);
- ``silhouettes`` np.packbits of the true (F, C, H, W) masks along the last axis; ``shadows`` likewise for the room
  pixels in the body's cast shadow; ``part_masks`` (F, C, 5, H, W/8) for the visible skin parts, ``part_names`` =
  :data:`vhcap.PART_NAMES`, ``part_centres`` (F, 5, 3);
- the body's primitives per frame, ``capsules`` (F, Nc, 7) and ``ellipsoids`` (F, Ne, 15) with ``capsule_part`` /
  ``ellipsoid_part``, from which :func:`vhcap.synth.body.inside_body` gives the true occupancy of any voxel grid;
- ``points`` / ``point_names`` (the extended skeleton: the joints, then hand ends, toes and ``trunk_base``, where the
  trunk hangs, a little above the pelvis; takes rendered before the convention had no ``trunk_base`` and their pelvis
  there), ``settings`` (JSON, with ``body`` the body's name, :data:`vhcap.synth.bodies.BODY_NAMES`) and
  ``body_shape`` (JSON of the :class:`vhcap.synth.body.BodyShape` the take shows).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vhcap import JOINT_NAMES
from vhcap.calib import load_rig
from vhcap.formats.files import atomic_path, load_npz

TRUTH_FORMAT_VERSION = 1
_REQUIRED = ("joints", "joint_names", "fps", "init_frames", "camera_names", "image_size", "silhouettes",
             "part_masks", "part_names", "part_centres", "capsules", "ellipsoids")


class TakeError(ValueError):
    """A take folder or its files are missing or malformed."""


def write_truth(path: str | Path, **arrays: npt.ArrayLike) -> None:
    """Write ``truth.npz`` atomically (a crash leaves either the old file or none)."""
    path = Path(path)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, format_version=np.int64(TRUTH_FORMAT_VERSION), **arrays)


@dataclass(frozen=True)
class Truth:
    """The truth of a synthetic take (arrays as stored; masks unpacked on request)."""

    path: Path
    arrays: dict[str, np.ndarray]

    def __getitem__(self, key: str) -> np.ndarray:
        return self.arrays[key]

    @property
    def joints(self) -> npt.NDArray[np.float64]:
        return self.arrays["joints"]

    @property
    def n_frames(self) -> int:
        return int(self.arrays["joints"].shape[0])

    @property
    def fps(self) -> float:
        return float(self.arrays["fps"])

    @property
    def init_frames(self) -> int:
        return int(self.arrays["init_frames"])

    @property
    def camera_names(self) -> tuple[str, ...]:
        return tuple(str(n) for n in self.arrays["camera_names"])

    @property
    def image_size(self) -> tuple[int, int]:
        w, h = self.arrays["image_size"]
        return int(w), int(h)

    def _unpack(self, key: str, frames: slice | int | None) -> npt.NDArray[np.bool_]:
        packed = self.arrays[key] if frames is None else self.arrays[key][frames]
        return np.unpackbits(packed, axis=-1, count=self.image_size[0]).astype(bool)

    def silhouettes(self, frames: slice | int | None = None) -> npt.NDArray[np.bool_]:
        """True silhouettes, ``(F, C, H, W)`` bool (or ``(C, H, W)`` for one frame)."""
        return self._unpack("silhouettes", frames)

    def shadows(self, frames: slice | int | None = None) -> npt.NDArray[np.bool_]:
        """Room pixels in the body's cast shadow, like :meth:`silhouettes`."""
        return self._unpack("shadows", frames)

    def part_masks(self, frames: slice | int | None = None) -> npt.NDArray[np.bool_]:
        """Visible skin parts, ``(F, C, 5, H, W)`` bool."""
        return self._unpack("part_masks", frames)


def read_truth(path: str | Path) -> Truth:
    """Read and check ``truth.npz``; raise :class:`TakeError` naming the file and the field."""
    path = Path(path)
    arrays = load_npz(path, version=TRUTH_FORMAT_VERSION, required=_REQUIRED, error=TakeError,
                      missing_hint="no such file (is this a synthetic take?)")
    f, j = arrays["joints"].shape[:2]
    if tuple(str(n) for n in arrays["joint_names"]) != JOINT_NAMES:
        raise TakeError(f"{path}: joint_names are not vhcap's vocabulary {JOINT_NAMES}")
    c = len(arrays["camera_names"])
    w, h = (int(v) for v in arrays["image_size"])
    for key in ("silhouettes", "part_masks"):
        shape = arrays[key].shape
        if shape[:2] != (f, c) or shape[-2:] != (h, (w + 7) // 8):
            raise TakeError(f"{path}: {key} has shape {shape}, expected ({f}, {c}, ..., {h}, {(w + 7) // 8})")
    return Truth(path=path, arrays=arrays)


@dataclass(frozen=True)
class Take:
    """A take folder. ``Take(path)`` checks the layout; files are read on first use."""

    root: Path

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        if not self.root.is_dir():
            raise TakeError(f"{self.root}: not a take folder (no such directory)")
        if not (self.root / "rig.toml").is_file():
            raise TakeError(f"{self.root}: not a take folder (no rig.toml)")

    @cached_property
    def rig(self):  # -> vhcap.calib.Rig

        return load_rig(self.root / "rig.toml", placed=True)

    @cached_property
    def truth(self) -> Truth:
        return read_truth(self.root / "truth.npz")

    @property
    def has_truth(self) -> bool:
        return (self.root / "truth.npz").is_file()

    def _media(self, folder: str, camera: str) -> Path:
        for ext in (".avi", ".mp4", ".mkv", ".mov"):
            p = self.root / folder / f"{camera}{ext}"
            if p.is_file():
                return p
        raise TakeError(f"{self.root}: no {folder}/{camera}.avi (or .mp4) for camera {camera!r}")

    def video_path(self, camera: str) -> Path:
        return self._media("videos", camera)

    def background_path(self, camera: str) -> Path:
        return self._media("background", camera)
