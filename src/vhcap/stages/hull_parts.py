"""The init pose's parts found in the visual hull, where the views cannot separate them (issue 16; METHOD.md step 4).

The GVD decomposition (:mod:`vhcap.stages.gvd`) labels head, hands and feet in a view that sees the init pose from the
front. A view at 45 degrees to the person (cameras in a room's corners) sees the feet of a legs-together stance as one
region, and no view of such a rig decomposes. The hull of all views does not care where the cameras are: in the init
pose (standing, arms spread sideways, facing ``forward``) the parts are its extremities:

- the head: the hull within ``head_depth_m`` of its top, about the top's column;
- the hands: the hull within ``hand_depth_m`` of its two ends along the person's left (``up x forward``);
- the feet: the hull within ``foot_height_m`` of its bottom, split into the person's left and right half about their
  mid-line.

:func:`parts_from_hull` returns each part's region centroid (PART_NAMES order), as the decomposition's part centroids
are; a view's trackers then start from the points' projections
(:func:`vhcap.stages.features.view_from_projections`). It refuses, naming what it found, a hull that is not in the init
pose's arrangement: no hull, arms not spread, no head above the hands, no two feet.

Frames: points in world metres, z up, the floor at z = 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from scipy import ndimage

from vhcap import PART_NAMES
from vhcap.formats.grid import VoxelGrid, occupied_centres


class HullPartsError(ValueError):
    """The hull is not in the init pose's arrangement (the text says what was found)."""


@dataclass(frozen=True)
class HullPartsParams:
    head_depth_m: float = 0.12  # the head: the hull this far below its top
    head_radius_m: float = 0.15  # ... and this near the top's column (horizontally)
    hand_depth_m: float = 0.08  # a hand: the hull this far in from its end along the person's left
    foot_height_m: float = 0.10  # the feet: the hull this far above its bottom
    min_span_fraction: float = 0.5  # the hands' span over the hull's height (the arms spread sideways)
    min_voxels: int = 4  # a part's region holds at least this many voxels
    #: The person stands on the floor (the rig's z = 0, where the capture box starts): a hull whose lowest voxel is
    #: higher than this above it has lost its legs (trousers taken for background or shadow), and the bottom it would
    #: split into feet is the torso's.
    max_floor_gap_m: float = 0.25


def parts_from_hull(occupancy: npt.ArrayLike, grid: VoxelGrid, *, forward: npt.ArrayLike = (0.0, -1.0, 0.0),
                    params: HullPartsParams | None = None) -> npt.NDArray[np.float64]:
    """ndarray of shape (5, 3): head, hands and feet (PART_NAMES order) of an init-pose hull ``occupancy`` (bool of
    ``grid.shape``), world metres; the person faces ``forward`` (horizontal). The hull's largest connected piece is
    the person. Raises :class:`HullPartsError` saying what does not fit the init pose."""
    p = params if params is not None else HullPartsParams()
    occ = grid.check_occupancy(np.asarray(occupancy), "init-pose hull")
    labels, n = ndimage.label(occ)
    if n == 0:
        raise HullPartsError("the init-pose hull is empty: is the person inside the capture box?")
    if n > 1:
        sizes = np.bincount(labels.ravel())[1:]
        occ = labels == 1 + int(np.argmax(sizes))
    points = occupied_centres(grid, occ)
    up = np.array([0.0, 0.0, 1.0])
    fwd = np.asarray(forward, np.float64) * (1.0, 1.0, 0.0)
    length = np.linalg.norm(fwd)
    if not length > 0:
        raise HullPartsError(f"forward {np.asarray(forward).tolist()} is not horizontal")
    fwd /= length
    z = points[:, 2]
    side = points @ np.cross(up, fwd)  # along the person's left
    height = float(z.max() - z.min())
    floor = float(grid.lower[2])
    if z.min() - floor > p.max_floor_gap_m:
        raise HullPartsError(f"the init-pose hull's lowest voxel is {z.min() - floor:.2f} m above the floor (at most "
                             f"{p.max_floor_gap_m:.2f}): the views' silhouettes have lost the legs")
    top = z >= z.max() - p.head_depth_m
    column = points[top, :2].mean(axis=0)
    head = points[top & (np.hypot(*(points[:, :2] - column).T) <= p.head_radius_m)]
    span = float(side.max() - side.min())
    if span < p.min_span_fraction * height:
        raise HullPartsError(f"the init-pose hull is {span:.2f} m wide along the person's left and {height:.2f} m "
                             f"tall: are the arms spread sideways (and does the person face {fwd.round(2).tolist()})?")
    l_hand = points[side >= side.max() - p.hand_depth_m]
    r_hand = points[side <= side.min() + p.hand_depth_m]
    low = z <= z.min() + p.foot_height_m
    mid = 0.5 * (side[low].max() + side[low].min())
    l_foot, r_foot = points[low & (side >= mid)], points[low & (side < mid)]
    regions = (head, l_hand, r_hand, l_foot, r_foot)
    few = [f"{name} ({len(r)} voxels)" for name, r in zip(PART_NAMES, regions) if len(r) < p.min_voxels]
    if few:
        raise HullPartsError(f"the init-pose hull has too little of {', '.join(few)}; at least {p.min_voxels} "
                             "voxels each are needed")
    centres = np.stack([r.mean(axis=0) for r in regions])
    hands_z = 0.5 * (centres[1, 2] + centres[2, 2])
    if not centres[0, 2] > hands_z > centres[3:, 2].max():
        raise HullPartsError(f"the init-pose hull's extremities are not head over hands over feet (head at "
                             f"{centres[0, 2]:.2f} m, hands at {hands_z:.2f} m, feet at {centres[3:, 2].max():.2f} m)")
    return centres
