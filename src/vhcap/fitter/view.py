"""The offline ``fit.rrd`` (:func:`write_rrd`): the recording's hulls and features and the fitted skeleton, drawn with
:mod:`vhcap.viz` (which the live view shares).

Entity layout, beside the server's (:mod:`vhcap.server.view`): ``world/skeleton/bones`` (line strips along
:data:`vhcap.JOINT_EDGES`, grey where a joint is invalid), ``world/skeleton/joints`` (points labelled with
:data:`vhcap.JOINT_NAMES`); ``fit.rrd`` also has ``world/hull``, ``world/features/<part>`` and the cameras.
"""

from __future__ import annotations

import numpy as np

from vhcap import PART_NAMES
from vhcap.formats.grid import occupied_centres
from vhcap.viz import PART_COLOURS, Stream, log_rig, log_skeleton


def write_rrd(path, recording, fit) -> None:
    """``fit.rrd``: the recording's hulls and features and the fitted skeleton per frame (timeline "frame")."""
    import rerun as rr


    stream = rr.RecordingStream("vhcap-fit")
    stream.save(str(path))
    r = Stream(rr, stream)
    grid = recording.grid
    try:
        log_rig(r, recording.rig())
    except ValueError:
        pass  # a recording without a usable rig still shows the hull and the skeleton
    scratch = np.empty(grid.shape, bool)
    radius = float(grid.voxel_size.min() * 0.45)
    for i, f in enumerate(fit.frame_index):
        r.set_time("frame", sequence=int(f))
        occ = recording.hull(int(f), out=scratch) if int(f) < recording.n_frames else None
        if occ is not None:
            r.log("world/hull", rr.Points3D(occupied_centres(grid, occ), radii=radius, colors=[150, 170, 200]))
        else:
            r.log("world/hull", rr.Clear(recursive=False))
        for k, name in enumerate(PART_NAMES):
            p = recording["features3d"][int(f), k]
            if np.isfinite(p).all():
                r.log(f"world/features/{name}", rr.Points3D([p], radii=0.035, colors=PART_COLOURS[k]))
            else:
                r.log(f"world/features/{name}", rr.Clear(recursive=False))
        log_skeleton(r, fit.joints[i], fit.valid[i])
    stream.flush()
    stream.disconnect()
