"""The rerun drawing the live server and the offline fitter share: the rig's cameras (:func:`log_rig`), the
skeleton (:func:`log_skeleton`), the parts' colours, and :class:`Stream` for writing to a file of one's own.

Entity layout: ``world/cameras/<name>`` (pinhole at the camera's pose), ``world/skeleton/bones`` (line strips along
:data:`vhcap.JOINT_EDGES`, grey where a joint is invalid), ``world/skeleton/joints`` (points labelled with
:data:`vhcap.JOINT_NAMES`).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from vhcap import JOINT_EDGES, JOINT_NAMES
from vhcap.calib import Rig

_J = {name: i for i, name in enumerate(JOINT_NAMES)}
_EDGES = np.array([(_J[a], _J[b]) for a, b in JOINT_EDGES])
_VALID = np.array([80, 230, 120], np.uint8)
_INVALID = np.array([150, 150, 150], np.uint8)
#: One colour per part, PART_NAMES order.
PART_COLOURS = np.array([[255, 210, 60], [60, 220, 255], [255, 120, 40], [120, 255, 120], [255, 80, 200]], np.uint8)


def log_rig(rr, rig: Rig) -> None:
    """Static: each camera as a pinhole at its pose (rerun's transform is camera-to-world)."""
    rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for cam in rig.cameras:
        path = f"world/cameras/{cam.name}"
        rr.log(path, rr.Transform3D(translation=cam.centre_in_world, mat3x3=cam.R.T), static=True)
        rr.log(path, rr.Pinhole(image_from_camera=cam.matrix, resolution=list(cam.size), camera_xyz=rr.ViewCoordinates.RDF,
                                image_plane_distance=0.4), static=True)


class Stream:
    """The rerun module's archetypes with one RecordingStream's ``log``/``set_time`` (so helpers written against
    ``rr`` can write to a file without touching the global recording)."""

    def __init__(self, rr, stream) -> None:
        self._rr, self._stream = rr, stream

    def __getattr__(self, name):
        if name in ("log", "set_time"):
            return getattr(self._stream, name)
        return getattr(self._rr, name)


def log_skeleton(rr, joints: npt.NDArray[np.float64], valid: npt.NDArray[np.bool_], *,
                 path: str = "world/skeleton") -> None:
    """Log one frame's skeleton: ``joints`` (15, 3) world metres, ``valid`` (15,). ``rr`` is the rerun module (the
    current recording) or anything with its archetypes and ``log``."""
    joints = np.asarray(joints, np.float64)
    finite = np.isfinite(joints).all(axis=1)
    if not finite.any():
        rr.log(path, rr.Clear(recursive=True))
        return
    keep = finite[_EDGES].all(axis=1)
    strips = joints[_EDGES[keep]]
    ok = np.asarray(valid, bool)[_EDGES[keep]].all(axis=1)
    colours = np.where(ok[:, None], _VALID, _INVALID)
    rr.log(f"{path}/bones", rr.LineStrips3D(strips, radii=0.012, colors=colours))
    rr.log(f"{path}/joints", rr.Points3D(joints[finite], radii=0.022,
                                         colors=np.where(np.asarray(valid, bool)[finite, None], _VALID, _INVALID),
                                         labels=[n for n, f in zip(JOINT_NAMES, finite) if f], show_labels=False))
