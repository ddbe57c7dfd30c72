"""The live view in rerun: camera frusta over the floor, the merged hull as voxel points, features with trails.

Entity layout: ``world/cameras/<name>`` (pinhole + pose, with ``image`` and ``silhouette`` every few frames),
``world/hull`` (points at the centres of the hull's surface voxels), ``world/features`` (the 3D features, labelled by
part), ``world/trails`` (their last second, a strip per part), ``status`` (a text log).
"""

from __future__ import annotations

import argparse
import collections
import logging
import os
import shutil
import socket as socketlib
import subprocess
import sys
from pathlib import Path

import numpy as np

from vhcap import PART_NAMES
from vhcap.calib import Rig
from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid, occupied_centres
from vhcap.formats.recording import STATUS_COMPLETE, FrameRecord
from vhcap.viz import PART_COLOURS, log_rig

log = logging.getLogger(__name__)

HULL_COLOUR = np.array([150, 170, 200], np.uint8)


def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    """The viewer flags of rerun's ``script_add_args``, the same names and meaning, defined here: importing rerun
    loads a 230 MB extension (1 s of CPU, several seconds on a busy machine), which ``--help`` and a headless server
    need not wait for. :func:`setup_viewer` passes them on to rerun's ``script_setup``."""
    view = parser.add_argument_group("live view (rerun)")
    view.add_argument("--headless", action="store_true", help="show no viewer (with none of the flags below)")
    view.add_argument("--connect", action="store_true", help="log to a viewer already running (see --url)")
    view.add_argument("--serve", action="store_true",
                      help="serve a web viewer from this machine (it listens on every interface)")
    view.add_argument("--url", type=str, default=None,
                      help="the viewer to --connect to, e.g. rerun+http://VIEWER_PC:9876/proxy")
    view.add_argument("--save", type=str, default=None, help="save the live view to this .rrd file")
    view.add_argument("--stdout", action="store_true", help="log the live view to standard output, for a viewer")


def has_display() -> bool:
    """Whether a native window can open here (on Linux: an X11 or Wayland display is set)."""
    if not sys.platform.startswith("linux"):
        return True
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def viewer_command(port: int) -> list[str]:
    """The native rerun viewer on ``port`` of 127.0.0.1 only (rerun's own spawn listens on every interface)."""
    exe = shutil.which("rerun", path=os.pathsep.join([str(Path(sys.executable).parent), os.environ.get("PATH", "")]))
    base = [exe] if exe else [sys.executable, "-m", "rerun"]
    return [*base, "--port", str(port), "--bind", "127.0.0.1", "--memory-limit", "75%", "--expect-data-soon"]


def setup_viewer(args: argparse.Namespace, application_id: str):
    """Start rerun as the viewer flags ask (``--save``, ``--connect``, ``--serve``, ``--stdout``; ``--headless``: no
    view), else spawn the native viewer on 127.0.0.1 when there is a display. Returns the rerun module, or None when
    nothing is shown. Without a display and without a flag nothing is spawned (it would fail after seconds, with a
    port open on every interface meanwhile); the log says once how to watch instead."""
    sink = args.stdout or args.serve or args.connect or args.save is not None
    if args.headless and not sink:
        return None
    if not sink and not has_display():
        log.warning("no display here (neither DISPLAY nor WAYLAND_DISPLAY is set), so no viewer is started. To watch: "
                    "--save capture.rrd (open it later with `rerun capture.rrd`), --connect --url "
                    "rerun+http://VIEWER_PC:9876/proxy (a viewer running on another PC), or --serve (a web viewer "
                    "served from this machine)")
        return None
    import rerun as rr  # only now: the headless and display-less cases above never load it

    if sink:
        if args.serve:
            log.warning("--serve: rerun's web viewer and its gRPC server listen on every interface of this machine")
        rr.script_setup(args, application_id)
        return rr
    with socketlib.socket(socketlib.AF_INET, socketlib.SOCK_STREAM) as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    subprocess.Popen(viewer_command(port), stdin=subprocess.DEVNULL, start_new_session=True)
    rr.init(application_id, default_enabled=True, strict=True)
    rr.connect_grpc(f"rerun+http://127.0.0.1:{port}/proxy")
    return rr


class LiveView:
    """Logs each recorded frame to the current rerun recording."""

    def __init__(self, rr, rig: Rig, grid: VoxelGrid, *, trail_frames: int = 30) -> None:
        self.rr, self.rig, self.grid = rr, rig, grid
        self.trails = [collections.deque(maxlen=trail_frames) for _ in PART_NAMES]
        self.occupancy = np.empty(grid.shape, np.bool_)
        self.hull_radius = float(grid.voxel_size.min() * 0.45)
        self.part_colours = np.array(PART_COLOURS, np.uint8)
        log_rig(rr, rig)

    def warm_up(self, record: FrameRecord) -> None:
        """The per-frame work that compiles (decoding the hull, its voxel centres), without logging anything."""
        self._hull_centres(record)

    def _hull_centres(self, record: FrameRecord) -> np.ndarray | None:
        """centres_in_world (M, 3) of the record's hull's surface voxels (the inside is hidden behind them); None
        where no hull was made."""
        if not record.hull_rle:
            return None
        rle.decode(record.hull_rle, self.grid, out=self.occupancy)
        return occupied_centres(self.grid, self.occupancy, surface=True)

    def preview(self, frame: int, view: str, jpeg: bytes, png: bytes) -> None:
        """A view's current image and silhouette, shown in its camera frustum (sent every few frames)."""
        import cv2

        rr = self.rr
        mask = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
        if mask is None or mask.shape[::-1] != tuple(self.rig[view].size):
            return  # a client's picture that does not fit its camera is not worth an error in the viewer
        rr.set_time("frame", sequence=frame)
        rr.log(f"world/cameras/{view}/image", rr.EncodedImage(contents=jpeg, media_type="image/jpeg"))
        rr.log(f"world/cameras/{view}/silhouette", rr.SegmentationImage(mask))

    def __call__(self, record: FrameRecord) -> None:
        rr = self.rr
        rr.set_time("frame", sequence=record.frame)
        rr.set_time("capture_time", timestamp=record.trigger_time)
        centres = self._hull_centres(record)
        if centres is not None:
            rr.log("world/hull", rr.Points3D(centres, radii=self.hull_radius, colors=HULL_COLOUR))
        else:
            rr.log("world/hull", rr.Clear(recursive=False))
        # One entity for the five parts and one for their trails: each rr.log costs ~0.2 ms of Python, and eleven of
        # them a frame were most of the view's time once the hull was its surface.
        found = np.isfinite(record.features3d).all(axis=1)
        parts = np.flatnonzero(found)
        for k in parts:
            self.trails[k].append(record.features3d[k])
        if parts.size:
            rr.log("world/features", rr.Points3D(record.features3d[found], radii=0.04, colors=self.part_colours[found],
                                                 labels=[PART_NAMES[k] for k in parts]))
        else:
            rr.log("world/features", rr.Clear(recursive=False))
        trails = [k for k in range(len(PART_NAMES)) if len(self.trails[k]) > 1]
        if trails:
            rr.log("world/trails", rr.LineStrips3D([np.array(self.trails[k]) for k in trails],
                                                   colors=self.part_colours[trails]))
        if record.status != STATUS_COMPLETE:
            missing = [n for n, t in zip(self.rig.names, record.capture_times) if not np.isfinite(t)]
            rr.log("status", rr.TextLog(f"frame {record.frame} incomplete: no data from {', '.join(missing) or '?'}",
                                        level="WARN"))
