"""The live view in rerun: camera frusta over the floor, the merged hull as voxel points, features with trails.

Entity layout: ``world/cameras/<name>`` (pinhole + pose, with ``image`` and ``silhouette`` every few frames), ``world/hull`` (points at occupied voxel centres),
``world/features/<part>`` (3D features), ``world/trails/<part>`` (their last second), ``status`` (a text log).
"""

from __future__ import annotations

import argparse
import collections

import numpy as np

from vhcap import PART_NAMES, rle
from vhcap.calib import Rig
from vhcap.grid import VoxelGrid, occupied_centres
from vhcap.recording import STATUS_COMPLETE, FrameRecord

_PART_COLOURS = np.array([[255, 210, 60], [60, 220, 255], [255, 120, 40], [120, 255, 120], [255, 80, 200]], np.uint8)


def add_rerun_args(parser: argparse.ArgumentParser) -> None:
    import rerun as rr

    rr.script_add_args(parser)


def log_rig(rr, rig: Rig) -> None:
    """Static: each camera as a pinhole at its pose (rerun's transform is camera-to-world)."""
    rr.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    for cam in rig.cameras:
        path = f"world/cameras/{cam.name}"
        rr.log(path, rr.Transform3D(translation=cam.centre_in_world, mat3x3=cam.R.T), static=True)
        rr.log(path, rr.Pinhole(image_from_camera=cam.matrix, resolution=list(cam.size), camera_xyz=rr.ViewCoordinates.RDF,
                                image_plane_distance=0.4), static=True)


class LiveView:
    """Logs each recorded frame to the current rerun recording."""

    def __init__(self, rr, rig: Rig, grid: VoxelGrid, *, trail_frames: int = 30) -> None:
        self.rr, self.rig, self.grid = rr, rig, grid
        self.trails = [collections.deque(maxlen=trail_frames) for _ in PART_NAMES]
        self.occupancy = np.empty(grid.shape, np.bool_)
        log_rig(rr, rig)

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
        if record.hull_rle:
            rle.decode(record.hull_rle, self.grid, out=self.occupancy)
            rr.log("world/hull", rr.Points3D(occupied_centres(self.grid, self.occupancy),
                                             radii=float(self.grid.voxel_size.min() * 0.45), colors=[150, 170, 200]))
        else:
            rr.log("world/hull", rr.Clear(recursive=False))
        for k, name in enumerate(PART_NAMES):
            p = record.features3d[k]
            if np.all(np.isfinite(p)):
                self.trails[k].append(p)
                rr.log(f"world/features/{name}", rr.Points3D([p], radii=0.04, colors=_PART_COLOURS[k], labels=[name]))
            else:
                rr.log(f"world/features/{name}", rr.Clear(recursive=False))
            if len(self.trails[k]) > 1:
                rr.log(f"world/trails/{name}", rr.LineStrips3D([np.array(self.trails[k])], colors=_PART_COLOURS[k]))
        if record.status != STATUS_COMPLETE:
            missing = [n for n, t in zip(self.rig.names, record.capture_times) if not np.isfinite(t)]
            rr.log("status", rr.TextLog(f"frame {record.frame} incomplete: no data from {', '.join(missing) or '?'}",
                                        level="WARN"))
