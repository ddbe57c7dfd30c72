"""The fitted skeleton in rerun: for the live view (:func:`log_skeleton`) and the offline ``fit.rrd``
(:func:`write_rrd`).

Entity layout, beside the server's (:mod:`vhcap.server.view`): ``world/skeleton/bones`` (line strips along
:data:`vhcap.JOINT_EDGES`, grey where a joint is invalid), ``world/skeleton/joints`` (points labelled with
:data:`vhcap.JOINT_NAMES`); ``fit.rrd`` also has ``world/hull``, ``world/features/<part>`` and the cameras.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from vhcap import JOINT_EDGES, JOINT_NAMES, PART_NAMES

_J = {name: i for i, name in enumerate(JOINT_NAMES)}
_EDGES = np.array([(_J[a], _J[b]) for a, b in JOINT_EDGES])
_VALID = np.array([80, 230, 120], np.uint8)
_INVALID = np.array([150, 150, 150], np.uint8)
_PART_COLOURS = np.array([[255, 210, 60], [60, 220, 255], [255, 120, 40], [120, 255, 120], [255, 80, 200]], np.uint8)


class _Stream:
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


def write_rrd(path, recording, fit) -> None:
    """``fit.rrd``: the recording's hulls and features and the fitted skeleton per frame (timeline "frame")."""
    import rerun as rr

    from vhcap.grid import occupied_centres
    from vhcap.server.view import log_rig

    stream = rr.RecordingStream("vhcap-fit")
    stream.save(str(path))
    r = _Stream(rr, stream)
    grid = recording.grid()
    try:
        log_rig(r, recording.rig())
    except ValueError:
        pass  # a recording without a usable rig still shows the hull and the skeleton
    scratch = np.empty(grid.shape, bool)
    radius = float(grid.voxel_size.min() * 0.45)
    for i, f in enumerate(fit.frame_index):
        r.set_time("frame", sequence=int(f))
        occ = recording.hull(int(f), grid, out=scratch) if int(f) < recording.n_frames else None
        if occ is not None:
            r.log("world/hull", rr.Points3D(occupied_centres(grid, occ), radii=radius, colors=[150, 170, 200]))
        else:
            r.log("world/hull", rr.Clear(recursive=False))
        for k, name in enumerate(PART_NAMES):
            p = recording["features3d"][int(f), k]
            if np.isfinite(p).all():
                r.log(f"world/features/{name}", rr.Points3D([p], radii=0.035, colors=_PART_COLOURS[k]))
            else:
                r.log(f"world/features/{name}", rr.Clear(recursive=False))
        log_skeleton(r, fit.joints[i], fit.valid[i])
    stream.flush()
    stream.disconnect()
