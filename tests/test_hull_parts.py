"""The init pose's parts found in the hull (issue 16): every camera layout starts, not only a front pair facing the
person."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import cylinder_occupancy

from vhcap.clients.tracking import tracker_factory
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.take import Take
from vhcap.server.merge import live_parts
from vhcap.stages.features import FeatureParams, track_take
from vhcap.stages.hull_parts import HullPartsError, parts_from_hull
from vhcap.stages.segment import segment_take
from vhcap.synth import motions
from vhcap.synth.bodies import BODIES
from vhcap.synth.studio import LAYOUTS, studio_rig
from vhcap.tools.single_process import process_take


def _stick_figure(grid: VoxelGrid, *, facing_y: float = -1.0, arms_down: bool = False) -> np.ndarray:
    """A person of sticks (radius 5 cm) in the init pose, legs together, the left arm towards +x when facing -y."""
    s = -facing_y  # facing +y mirrors the left
    p = {n: np.array(v, float) for n, v in {
        "head": (0, 0, 1.62), "neck": (0, 0, 1.45), "pelvis": (0, 0, 0.92),
        "l_hand": (0.85 * s, 0, 1.42), "r_hand": (-0.85 * s, 0, 1.42),
        "l_foot": (0.06 * s, -0.03, 0.05), "r_foot": (-0.06 * s, -0.03, 0.05)}.items()}
    if arms_down:
        p["l_hand"], p["r_hand"] = np.array([0.25 * s, 0, 0.8]), np.array([-0.25 * s, 0, 0.8])
    sticks = [(p["neck"], p["head"] + [0, 0, 0.05]), (p["neck"], p["pelvis"]), (p["neck"], p["l_hand"]),
              (p["neck"], p["r_hand"]), (p["pelvis"], p["l_foot"]), (p["pelvis"], p["r_foot"])]
    return cylinder_occupancy(grid, sticks, 0.05)


def test_the_sticks_extremities_are_the_parts():
    grid = VoxelGrid.studio(64)  # 3.75 cm voxels
    occ = _stick_figure(grid)
    parts = parts_from_hull(occ, grid)
    # Each region's centroid lies inside its end of the figure: the head and hands within half their regions'
    # depth (12 and 8 cm) plus a voxel of their ends, the feet beside each other at the bottom.
    assert abs(parts[0, 2] - (1.67 + 0.05 - 0.06)) < 0.05 and np.hypot(*parts[0, :2]) < 0.03
    assert parts[1, 0] > 0.75 and parts[2, 0] < -0.75 and abs(parts[1, 2] - 1.42) < 0.04
    assert parts[3, 0] > 0.0 > parts[4, 0] and (parts[3:, 2] < 0.1).all()
    # Facing the other way, the person's left is -x.
    turned = parts_from_hull(_stick_figure(grid, facing_y=1.0), grid, forward=(0.0, 1.0, 0.0))
    assert turned[1, 0] < -0.75 and turned[3, 0] < 0.0 < turned[4, 0]


def test_a_hull_not_in_the_init_pose_is_refused_saying_why():
    grid = VoxelGrid.studio(64)
    with pytest.raises(HullPartsError, match="empty"):
        parts_from_hull(np.zeros(grid.shape, bool), grid)
    with pytest.raises(HullPartsError, match="arms spread"):
        parts_from_hull(_stick_figure(grid, arms_down=True), grid)
    # Legs lost by the silhouettes (white trousers taken for background): the bottom is the torso's, not feet.
    legless = _stick_figure(grid)
    legless[:, :, grid.axis_centres(2) < 0.8] = False
    with pytest.raises(HullPartsError, match=r"lowest voxel is 0\.8\d m above the floor.*lost the legs"):
        parts_from_hull(legless, grid)
    # A stray blob beside the person is not the person's.
    occ = _stick_figure(grid)
    occ[:3, :3, :3] = True
    assert np.allclose(parts_from_hull(occ, grid), parts_from_hull(_stick_figure(grid), grid))


@pytest.fixture(scope="module")
def corners_take(take_factory):
    """Four cameras in the room's corners, every view diagonal, the init pose with the feet together: no view
    decomposes into the five parts (the feet are one region at 45 degrees)."""
    return Take(take_factory(motion="wave", frames=30, init_seconds=0.5, layout="corners",
                             init_leg_spread_deg=0.0, background_frames=30))


def test_a_rig_of_diagonal_views_starts_from_the_hull(corners_take):
    take = corners_take
    truth = take.truth
    result = track_take(take, segment_take(take))  # our own silhouettes, as vhcap process runs it
    assert result.init.decompositions is None  # the views could not label the parts: the hull did
    assert result.init.skins.count(None) == 0  # and every view tracks
    error = np.linalg.norm(result.points - truth["part_centres"], axis=-1)
    lost = ~np.isfinite(error)
    assert lost.mean() <= 0.02
    assert np.nanmedian(error) < 0.03
    # Head and hands about as well as from a decomposition of a 3-degree stance on this layout (measured, p95 per
    # part: 5.4, 2.2, 1.8 cm here; 4.3, 2.4, 1.7 there); the feet, together in every diagonal view, worse (median 7.3
    # and 5.6 cm against 2.7 and 4.5; p95 16.7 and 14.2 against 9.3 and 9.6; without the head's skin as the discs'
    # prior 5.2 and 6.9, 10.4 and 14.8, and before the feet's axes were smoothed 5.1 and 7.6, 11.8 and 14.3): issue
    # 16's 7 cm p95 is not reached on this layout either way. (Splitting the feet's shared blob in the views that face
    # the person was tried: 13 and 21 cm here, though better on a mix take.)
    assert np.nanpercentile(error[:, :3], 95) < 0.05
    assert (np.nanmedian(error[:, 3:], axis=0) < 0.10).all()


def test_without_the_hull_the_same_take_is_refused_naming_the_view(corners_take):
    take = corners_take
    with pytest.raises(Exception, match="terminal regions in cam_|do not cut off"):
        track_take(take, segment_take(take), params=FeatureParams(init_hull_voxel_m=0.0))


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_every_layout_sees_the_tallest_body_whole(layout):
    """Every camera of every layout sees the whole of the tallest standard body, in the init pose and with the feet
    together, with a margin of 5 % of the image (its front pair too: cam_0 and cam_1 of every layout face the person's
    front)."""
    shape = BODIES["tall"]
    rig = studio_rig((320, 240), len(LAYOUTS[layout]), layout)
    for spread in (0.0, 3.0):
        points = motions.init_pose(shape, leg_spread_deg=spread)
        for cam in rig.cameras:
            uv = cam.project(points)
            w, h = cam.size
            assert (cam.depth(points) > 0).all()
            assert ((uv > 0.05 * np.array([w, h])) & (uv < 0.95 * np.array([w, h]))).all(), (layout, cam.name)
        forward = rig.cameras[0].centre_in_world + rig.cameras[1].centre_in_world
        assert forward[1] < 0 and abs(forward[0]) < 0.1 * abs(forward[1])  # the front pair faces the person (-y)


def test_live_capture_on_diagonal_views_starts_from_the_servers_hull(corners_take):
    """The live path (the clients' pipelines and the server's merge, in one process): no client's view decomposes;
    the server finds the parts in the merged hull, sends them as its prediction, and every view starts from it."""
    take = corners_take
    records = list(process_take(take, VoxelGrid.studio(64), tracker_factory=tracker_factory(),
                                triangulate=live_parts))
    features3d = np.stack([r.features3d for r in records])
    tracked = np.isfinite(np.stack([r.features2d for r in records])).all(axis=-1)  # (F, V, 5)
    assert not tracked[0].any()  # frame 0: no prediction, no view decomposes
    # The seed from frame 0's hull starts every view in frame 1 (a view may hold fewer than five parts: the feet
    # overlap there), and they go on reporting.
    assert tracked[1:].any(axis=2).all(), tracked.sum(axis=2)
    assert tracked[1:].mean() > 0.8, tracked.mean(axis=(0, 1))
    error = np.linalg.norm(features3d - take.truth["part_centres"][: len(records)], axis=-1)[2:]
    assert np.isfinite(error).mean() >= 0.98
    assert np.nanmedian(error[:, :3]) < 0.03
    # Not asserted: the feet. Together in every diagonal view, the live path loses them to each other as the take
    # goes on (median 12 and 17 cm here, 30 cm by its end; the offline tracker, whose other views follow the front
    # pair's guide within the frame, 5 and 8 cm): issue 16's feet on this layout are open.
