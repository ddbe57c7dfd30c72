"""One tracker (issue 16): the feature pipeline's 3D half (:mod:`vhcap.stages.parts3d`) is the same code offline and on
the live server. The server's :class:`LiveParts`, fed what the clients send (the wire's float32 arrays), must give the
offline tracker's parts and corrections; the corrections must reach the clients' trackers through the trigger and do
there what they do offline."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from vhcap import LOST, MEASURED, PART_NAMES, REACQUIRED
from vhcap.formats import wire
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.messages import _CORRECTION_WIDTH, ClientFrame, Result, Trigger
from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.server.merge import LiveParts
from vhcap.stages.features import FeatureParams, FeatureTracker
from vhcap.stages.parts3d import (
    CORRECTION_COLUMNS,
    RESEAT,
    RESTART,
    SWAP,
    HullBody,
    PartSolver,
    SilhouetteBody,
    apply_corrections,
    observation_from_wire,
    wire_arrays,
)
from vhcap.stages.track import ViewObservation, ViewTracker
from vhcap.synth.studio import studio_rig

_R_HAND = PART_NAMES.index("r_hand")


def test_the_wire_and_the_stage_agree_on_a_correction_row():
    assert len(CORRECTION_COLUMNS) == _CORRECTION_WIDTH


def test_the_server_solves_what_the_offline_tracker_solves(take_factory):
    # The offline tracker on a rendered take's true silhouettes (its side views guided by the prediction alone, as a
    # live side client is); every frame, the same observations go through the wire format into a LiveParts. (The
    # take of test_track's rendered-take tests, rendered once for both.)
    take = Take(take_factory(motion="wave", frames=36, init_seconds=0.5))
    truth = take.truth
    cameras = list(take.rig.cameras)
    params = replace(FeatureParams(), side_guide_from_front=False)
    offline = FeatureTracker(cameras, fps=truth.fps, params=params)
    frames = [read_video(take.video_path(name)) for name in take.rig.names]
    sil = truth.silhouettes().astype(np.uint8)
    n = truth.n_frames
    offline.initialise([[frames[c][f] for c in range(4)] for f in range(5)], [list(sil[f]) for f in range(5)])
    live = LiveParts(cameras, fps=truth.fps, params=params)
    compared = corrected = 0
    for f in range(n):
        # The observations the trackers make this frame, captured on their way into the solver.
        seen: dict = {}
        solve = offline.solver.solve

        def spy(observations, seen=seen, solve=solve, **kw):
            seen["obs"] = observations
            out = solve(observations, **kw)
            seen["corrections"] = out.corrections
            return out

        offline.solver.solve = spy
        result = offline.update([frames[c][f] for c in range(4)], list(sil[f]))
        offline.solver.solve = solve
        arrays = [wire_arrays(ob) for ob in seen["obs"]]
        features3d, confidence3d = live.solve(*(np.stack([a[i] for a in arrays]) for i in range(4)), frame=f)
        both = np.isfinite(result.points).all(axis=1)
        np.testing.assert_array_equal(np.isfinite(features3d).all(axis=1), both)
        # float32 pixels on the wire: the same points to well under a millimetre
        np.testing.assert_allclose(features3d[both], result.points[both], atol=2e-4)
        np.testing.assert_allclose(confidence3d[both], result.confidence[both], atol=1e-3)
        np.testing.assert_allclose(live.predicted(), offline.solver.predicted(), atol=2e-4, equal_nan=True)
        assert live.corrections.shape == seen["corrections"].shape
        np.testing.assert_allclose(live.corrections, seen["corrections"], atol=1e-3, equal_nan=True)
        compared += int(both.sum())
        corrected += len(live.corrections)
    assert compared >= 0.9 * n * len(PART_NAMES)
    assert corrected > 0  # the take makes the solver correct some view (measured: 7 rows over 51 frames)


def _tracker() -> ViewTracker:
    from test_track import make_tracker

    return make_tracker()


def test_corrections_do_to_a_tracker_what_they_say():
    tracker = _tracker()
    before = tracker.centres.copy()
    rows = np.array([
        [0, SWAP, 1, 2, np.nan, np.nan],
        [0, RESEAT, 3, -1, 50.0, 60.0],
        [0, RESTART, 4, -1, np.nan, np.nan],
        [1, SWAP, 3, 4, np.nan, np.nan],  # another view's: not this tracker's
        [0, SWAP, 1, 1, np.nan, np.nan],  # malformed: skipped
        [0, 7, 0, -1, 1.0, 1.0],  # an unknown kind: skipped
        [0, RESEAT, 9, -1, 1.0, 1.0],  # no such part
        [np.nan, SWAP, 1, 2, np.nan, np.nan],
    ])
    assert apply_corrections([tracker], rows) == 3
    np.testing.assert_array_equal(tracker.centres[[1, 2]], before[[2, 1]])
    np.testing.assert_array_equal(tracker.centres[3], (50.0, 60.0))
    assert tracker.frames_since_seen[3] == 1 and not tracker.was_found[3]
    assert tracker.frames_since_seen[4] > tracker.params.memory_frames  # searched afresh from the extremities
    # With the rig's view indices of a client's trackers: rows of view 1 are this tracker's.
    assert apply_corrections([tracker], rows[3:4], views=[1]) == 1


def test_a_trigger_carries_corrections_and_refuses_bad_ones():
    rows = np.array([[0, SWAP, 1, 2, np.nan, np.nan], [1, RESEAT, 3, -1, 10.0, 20.0]])
    msg = wire.unpack(Trigger(frame=5, time=1.0, corrections=rows, corrections_frame=4).pack())
    got = Trigger.from_message(msg)
    np.testing.assert_array_equal(got.corrections, rows)
    assert got.corrections_frame == 4
    assert Trigger.from_message(wire.unpack(Trigger(frame=5, time=1.0).pack())).corrections is None
    for bad in (np.zeros((2, 5)), np.zeros(6), np.zeros((300, 6)), np.zeros((2, 6), np.int32)):
        msg = wire.unpack(wire.pack("trigger", {"frame": 5, "time": 1.0, "corrections_frame": 4},
                                    {"corrections": bad}))
        with pytest.raises(wire.WireError, match="corrections"):
            Trigger.from_message(msg)
    msg = wire.unpack(wire.pack("trigger", {"frame": 5, "time": 1.0}, {"corrections": rows}))
    with pytest.raises(wire.WireError, match="corrections_frame"):
        Trigger.from_message(msg)


def test_a_result_carries_the_blobs_shapes():
    grid = VoxelGrid(lower=np.zeros(3), upper=np.ones(3), shape=4)
    from vhcap.formats import rle

    hull = rle.encode(np.ones(grid.shape, bool), grid)
    n = len(PART_NAMES)
    part = ClientFrame(("cam_0", "cam_1"), hull, np.zeros((2, n, 2), np.float32), np.ones((2, n), np.float32), {},
                       np.tile(np.float32([0.6, 0.8]), (2, n, 1)), np.full((2, n), 1.7, np.float32))
    msg = wire.unpack(Result.of_part("front", 3, (0.0, 0.0), part).pack())
    got = Result.from_message(msg, views=("cam_0", "cam_1"), grid=grid).part
    np.testing.assert_array_equal(got.axes2d, part.axes2d)
    np.testing.assert_array_equal(got.elongation2d, part.elongation2d)
    # An older client sends neither; one without the other is refused.
    plain = ClientFrame(("cam_0", "cam_1"), hull, part.features2d, part.confidence2d)
    msg = wire.unpack(Result.of_part("front", 3, (0.0, 0.0), plain).pack())
    assert Result.from_message(msg, views=("cam_0", "cam_1"), grid=grid).part.axes2d is None
    frames = Result.of_part("front", 3, (0.0, 0.0), part).pack()
    msg = wire.unpack(frames)
    msg.arrays.pop("elongation2d")
    with pytest.raises(wire.WireError, match="elongation2d"):
        Result.from_message(msg, views=("cam_0", "cam_1"), grid=grid)


def test_an_observation_survives_the_wire():
    n = len(PART_NAMES)
    ob = ViewObservation(camera="cam_0", centres_uv=np.arange(10.0).reshape(5, 2),
                         status=np.array([MEASURED, REACQUIRED, LOST, MEASURED, MEASURED], np.int8),
                         windows=np.zeros((n, 4), np.int64), mass_px=np.zeros(n),
                         axis_uv=np.tile([0.0, 1.0], (n, 1)), elongation=np.full(n, 2.0), length_px=np.zeros(n))
    ob.centres_uv[2] = np.nan
    back = observation_from_wire("cam_0", *wire_arrays(ob))
    np.testing.assert_array_equal(back.status, ob.status)
    np.testing.assert_array_equal(back.centres_uv, ob.centres_uv)
    np.testing.assert_array_equal(back.axis_uv, ob.axis_uv)
    # Pixels from the network far off any image, or not finite, are lost; a zero axis gives no axis.
    features, confidence, axis, elongation = wire_arrays(ob)
    features[0] = 1e30
    axis[1] = 0.0
    back = observation_from_wire("cam_0", features, confidence, axis, elongation)
    assert back.status[0] == LOST and np.isnan(back.centres_uv[0]).all()
    assert back.elongation[1] == 1.0


def _observations(cameras, points_in_world):
    """Every view's observation of the five parts exactly where ``points_in_world`` (5, 3) project."""
    n = len(PART_NAMES)
    out = []
    for cam in cameras:
        uv = cam.project(np.asarray(points_in_world, np.float64))
        windows = np.column_stack([uv - 5, np.full((n, 2), 10)]).astype(np.int64)
        out.append(ViewObservation(camera=cam.name, centres_uv=uv, status=np.full(n, MEASURED, np.int8),
                                   windows=windows, mass_px=np.full(n, 50.0), axis_uv=np.tile([1.0, 0.0], (n, 1)),
                                   elongation=np.ones(n), length_px=np.full(n, 8.0)))
    return out


@pytest.mark.parametrize("factor", [1.25, 0.0])
def test_a_hand_out_of_the_init_poses_reach_is_no_measurement(factor):
    # CMU 131_01: the right hand, hidden in front of the face in both front views, was re-acquired on a foot's blob
    # there; the front rays met 20 cm from the foot, 1.3 m below the head, and the hand's track then took the feet's.
    cameras = list(studio_rig((320, 240)).cameras)
    params = replace(FeatureParams(), hand_reach_factor=factor, use_filter=False)
    solver = PartSolver(cameras, fps=30.0, params=params)
    init = np.array([[0.0, 0.0, 1.62], [0.8, 0.0, 1.45], [-0.8, 0.0, 1.45], [0.12, 0.0, 0.05], [-0.12, 0.0, 0.05]])
    solver.start(init)
    assert solver.reach_m == pytest.approx(np.hypot(0.8, 0.17))
    # An arm hanging straight down reaches about 10 % further than the init pose's sideways one: still a hand.
    hanging = init.copy()
    hanging[_R_HAND] = (-0.2, 0.0, 0.72)
    assert np.linalg.norm(hanging[_R_HAND] - hanging[0]) > solver.reach_m
    out = solver.solve(_observations(cameras, hanging))
    assert out.status[_R_HAND] == MEASURED
    np.testing.assert_allclose(out.points_measured[_R_HAND], hanging[_R_HAND], atol=0.01)
    # The right hand's trackers on the right foot's toes: 20 cm from the foot's centre, so no duplicate.
    on_foot = init.copy()
    on_foot[_R_HAND] = (-0.12, -0.2, 0.06)
    out = solver.solve(_observations(cameras, on_foot))
    restarted = {int(row[0]) for row in out.corrections if row[1] == RESTART and row[2] == _R_HAND}
    if factor > 0:
        assert out.status[_R_HAND] == LOST and np.isnan(out.points_measured[_R_HAND]).all()
        assert restarted == set(range(len(cameras)))  # every view's tracker searches afresh
    else:
        assert out.status[_R_HAND] == MEASURED and not restarted
    assert (out.status[[0, 1, 3, 4]] == MEASURED).all()


class _Near:
    """A body: the points within a distance of any of ``points_in_world`` (NaN points count as on it)."""

    def __init__(self, points_in_world, radius_m):
        self.points, self.radius = np.asarray(points_in_world, np.float64), radius_m

    def near(self, points, tolerance_m):
        d = np.linalg.norm(np.asarray(points, np.float64)[:, None] - self.points[None], axis=-1).min(axis=1)
        return ~(d > self.radius + tolerance_m)

    def inside(self, points):
        return self.near(points, 0.0)


def test_a_front_pair_point_off_the_body_gives_way_to_the_point_all_views_agree_on():
    # The CMU subject's own body in 131_01: feet close together merged into one blob in a front view, whose foot
    # centre moved 4 px; the front pair, 0.7 m apart, met 40 cm in front of the foot, and the front pair's veto kept it.
    cameras = list(studio_rig((320, 240)).cameras)
    init = np.array([[0.0, 0.0, 1.62], [0.8, 0.0, 1.45], [-0.8, 0.0, 1.45], [0.12, 0.0, 0.05], [-0.12, 0.0, 0.05]])
    foot = PART_NAMES.index("r_foot")
    errors = {}
    for tolerance in (0.1, 0.0):
        solver = PartSolver(cameras, fps=30.0, params=replace(FeatureParams(), body_tolerance_m=tolerance,
                                                              use_filter=False))
        solver.start(init)
        observations = _observations(cameras, init)
        observations[0].centres_uv[foot, 0] += 4.0  # one front view's foot centre 4 px off
        out = solver.solve(observations, body=_Near(init, 0.0))
        errors[tolerance] = np.linalg.norm(out.points_measured[foot] - init[foot])
        if tolerance > 0:  # the point of every view (the 4 px within the gate's RMS): 2.6 cm off
            assert out.status[foot] == MEASURED and out.views_used[2:, foot].all()
    assert errors[0.0] > 0.15  # the front pair's point, kept by the front pair's veto: 35 cm off
    assert errors[0.1] < 0.04


def test_the_silhouettes_and_the_hull_say_where_the_body_is():
    cameras = list(studio_rig((320, 240)).cameras)
    centre = np.array([0.0, 0.0, 1.0])
    masks = []
    for cam in cameras:  # a ball of 0.2 m radius about the centre, as each view sees it
        mask = np.zeros((240, 320), np.uint8)
        u, v = cam.project(centre[None])[0]
        r = 0.2 * cam.matrix[0, 0] / cam.depth(centre[None])[0]
        yy, xx = np.mgrid[:240, :320]
        mask[(xx - u) ** 2 + (yy - v) ** 2 <= r * r] = 1
        masks.append(mask)
    grid = VoxelGrid.studio(64)
    axes = np.meshgrid(*(grid.axis_centres(i) for i in range(3)), indexing="ij")
    occupancy = sum((a - c) ** 2 for a, c in zip(axes, centre)) <= 0.2 ** 2
    points = np.array([centre, centre + (0.0, 0.25, 0.0), centre + (0.0, 0.45, 0.0), [np.nan] * 3,
                       (0.0, 0.0, 9.0)])
    for body in (SilhouetteBody(cameras, masks), HullBody(occupancy, grid)):
        # inside; 5 cm beyond the ball's surface; 25 cm beyond it; unknown; outside every view and the grid
        np.testing.assert_array_equal(body.near(points, 0.1), [True, True, False, True, True])
        np.testing.assert_array_equal(body.inside(points), [True, False, False, True, True])
    beyond = points[1:2] + (0.0, 0.05, 0.0)  # 10 cm beyond the surface: a view that looks across y sees it
    silhouettes = SilhouetteBody(cameras, masks)
    assert silhouettes.near(beyond, 0.15)[0] and not silhouettes.near(beyond, 0.05)[0]
    coarse = VoxelGrid.studio(16)
    assert HullBody(np.zeros(coarse.shape, bool), coarse).near(points, 0.1).all()  # voxels too coarse to tell


class _Torso:
    """A body that is a torso box (shoulders at 1.40 m) and nothing else to look inside; near everything."""

    def near(self, points, tolerance_m):
        return np.ones(len(points), bool)

    def inside(self, points):
        p = np.asarray(points, np.float64)
        return (np.abs(p[:, 0]) < 0.18) & (np.abs(p[:, 1]) < 0.12) & (p[:, 2] > 0.9) & (p[:, 2] < 1.40)


@pytest.mark.parametrize("head_seen", [True, False])
@pytest.mark.parametrize("support", [0.3, 0.0])
def test_a_hand_that_took_the_heads_blob_gives_it_back(support, head_seen):
    # CMU 131_01 on the heavy body: a hand passed in front of the face and the head's and the hand's tracks left
    # with each other's labels (or the hand's with the head's blob, the head lost); the torso below tells them apart.
    cameras = list(studio_rig((320, 240)).cameras)
    params = replace(FeatureParams(), head_support=support, use_filter=False)
    solver = PartSolver(cameras, fps=30.0, params=params)
    init = np.array([[0.0, 0.0, 1.62], [0.8, 0.0, 1.45], [-0.8, 0.0, 1.45], [0.12, 0.0, 0.05], [-0.12, 0.0, 0.05]])
    solver.start(init)
    now = init.copy()
    now[_R_HAND] = (-0.45, 0.0, 1.75)  # raised beside the head
    labelled = now.copy()
    labelled[[0, _R_HAND]] = now[[_R_HAND, 0]]
    observations = _observations(cameras, labelled)
    if not head_seen:
        for ob in observations:
            ob.status[0], ob.centres_uv[0] = LOST, np.nan
        solver._last_points[0] = now[0] + (0.0, 0.0, 0.05)  # where the head was, near the hand's track now
    out = solver.solve(observations, body=_Torso())
    swapped = {int(r[0]) for r in out.corrections if r[1] == SWAP and {int(r[2]), int(r[3])} == {0, _R_HAND}}
    if support > 0:
        np.testing.assert_allclose(out.points_measured[0], now[0], atol=0.01)
        if head_seen:
            np.testing.assert_allclose(out.points_measured[_R_HAND], now[_R_HAND], atol=0.01)
        else:
            assert np.isnan(out.points_measured[_R_HAND]).all()
        assert swapped == set(range(len(cameras)))
        assert (out.observations[0].centres_uv[0] == observations[0].centres_uv[_R_HAND]).all()
    else:
        assert not swapped
        if head_seen:
            np.testing.assert_allclose(out.points_measured[0], now[_R_HAND], atol=0.01)


def test_a_hand_beside_the_head_keeps_its_label():
    cameras = list(studio_rig((320, 240)).cameras)
    solver = PartSolver(cameras, fps=30.0, params=replace(FeatureParams(), use_filter=False))
    init = np.array([[0.0, 0.0, 1.62], [0.8, 0.0, 1.45], [-0.8, 0.0, 1.45], [0.12, 0.0, 0.05], [-0.12, 0.0, 0.05]])
    solver.start(init)
    for hand in ((-0.45, 0.0, 1.75), (-0.1, -0.15, 1.55), (-0.05, -0.2, 1.1)):  # raised; at the face; at the belly
        now = init.copy()
        now[_R_HAND] = hand
        out = solver.solve(_observations(cameras, now), body=_Torso())
        assert not (out.corrections[:, 1] == SWAP).any()
        np.testing.assert_allclose(out.points_measured[[0, _R_HAND]], now[[0, _R_HAND]], atol=0.01)


@pytest.mark.parametrize("offset, kept", [((0.0, -0.08, -0.02), False), ((0.0, -0.15, -0.02), True)])
def test_a_hand_inside_the_head_is_on_the_faces_blob(offset, kept):
    # CMU 131_01 with a cap: the face is the head's only skin, and a hand's track sat on it beside the head's.
    cameras = list(studio_rig((320, 240)).cameras)
    solver = PartSolver(cameras, fps=30.0, params=replace(FeatureParams(), use_filter=False))
    init = np.array([[0.0, 0.0, 1.62], [0.8, 0.0, 1.45], [-0.8, 0.0, 1.45], [0.12, 0.0, 0.05], [-0.12, 0.0, 0.05]])
    solver.start(init)
    now = init.copy()
    now[_R_HAND] = now[0] + offset  # 8 cm from the head's centre (inside it), or 15 (a hand touching the face)
    out = solver.solve(_observations(cameras, now))
    restarted = {int(r[0]) for r in out.corrections if r[1] == RESTART and r[2] == _R_HAND}
    assert out.status[0] == MEASURED
    if kept:
        assert out.status[_R_HAND] == MEASURED and not restarted
    else:
        assert out.status[_R_HAND] == LOST and restarted == set(range(len(cameras)))
