"""The fit end to end: the fitter's configuration of the motion filter, the live per-frame API, accuracy on the true
body's occupancy (with and without the layer-2 twist), and vhcap-fit on the committed tiny take."""

from __future__ import annotations

import numpy as np
import pytest

from vhcap import JOINT_NAMES, LOST, MEASURED, PREDICTED
from vhcap.fitter.body import BodyDims, estimate_body, read_body
from vhcap.fitter.fit import FitParams, Fitter
from vhcap.formats.grid import VoxelGrid
from vhcap.stages.motion_filter import FilterParams, TrackFilters

ELBOWS_KNEES = [JOINT_NAMES.index(n) for n in ("l_elbow", "r_elbow", "l_knee", "r_knee")]


def test_filter_tracks_predicts_then_holds():
    f = TrackFilters(1, 30.0, FilterParams.for_fitter(max_bridge_frames=3))
    for t in range(30):
        out, status, _ = f.step(np.array([[0.5 * t / 30, 0.0, 1.0]]), confidence=np.ones(1))
    assert status[0] == MEASURED and abs(out[0, 0] - 0.5 * 29 / 30) < 0.01  # constant velocity: hardly any lag
    seen = []
    for t in range(30, 36):
        out, status, _ = f.step(np.full((1, 3), np.nan))
        seen.append((int(status[0]), float(out[0, 0])))
    assert [s for s, _ in seen] == [PREDICTED] * 3 + [LOST] * 3
    assert abs(seen[2][1] - 0.5 * 32 / 30) < 0.02  # predicted along the track
    assert seen[3][1] == seen[4][1] == seen[5][1]  # then held
    # below min_confidence: not a measurement
    out, status, _ = f.step(np.array([[2.0, 0.0, 1.0]]), confidence=np.array([0.01]))
    assert status[0] == LOST


def _per_axis_reference(features, confidence, fps, *, accel_sigma, measurement_sigma, max_predict, min_confidence,
                        gate_sigmas, enabled=True):
    """The fitter's filter written out as it reads in its own terms: each axis of each part an independent
    (position, velocity) Kalman filter, one 2x2 covariance shared by the three axes, a gate in predicted sigmas only
    right after a measured frame, the last accepted position held when lost. Returns (positions (F, P, 3),
    status (F, P))."""
    n_frames, n = features.shape[:2]
    dt = 1.0 / fps
    f = np.array([[1.0, dt], [0.0, 1.0]])
    q = accel_sigma ** 2 * np.array([[dt ** 4 / 4, dt ** 3 / 2], [dt ** 3 / 2, dt ** 2]])
    r = measurement_sigma ** 2
    x, p = np.full((n, 2, 3), np.nan), np.zeros((n, 2, 2))
    missed, last = np.full(n, 10 ** 9), np.full((n, 3), np.nan)
    out, status = np.empty((n_frames, n, 3)), np.empty((n_frames, n), np.int8)
    for t in range(n_frames):
        for k in range(n):
            z = features[t, k]
            seen = bool(np.isfinite(z).all() and confidence[t, k] >= min_confidence)
            started = bool(np.isfinite(x[k, 0]).all())
            if started and enabled:
                x[k], p[k] = f @ x[k], f @ p[k] @ f.T + q
            if seen:
                if not started or not enabled or missed[k] > max_predict:
                    x[k, 0], x[k, 1], p[k] = z, 0.0, np.diag([r, 1.0])
                else:
                    s = p[k, 0, 0] + r
                    innovation = z - x[k, 0]
                    if np.linalg.norm(innovation) > gate_sigmas * np.sqrt(s) and missed[k] == 0:
                        seen = False  # an outlier
                    else:
                        gain = p[k, :, 0] / s
                        x[k] += gain[:, None] * innovation[None, :]
                        p[k] = p[k] - np.outer(gain, p[k, 0, :])
            if seen:
                missed[k] = 0
                out[t, k] = last[k] = x[k, 0] if enabled else z
                status[t, k] = MEASURED
            else:
                missed[k] += 1
                if started and enabled and missed[k] <= max_predict:
                    out[t, k], status[t, k] = x[k, 0], PREDICTED
                else:
                    out[t, k], status[t, k] = last[k], LOST
    return out, status


@pytest.mark.parametrize("enabled", [True, False])
def test_fitter_filter_is_the_per_axis_filter(enabled):
    """FilterParams.for_fitter() is the per-axis filter the fitter was written with (the same numbers up to round-off):
    random walks with gaps, low confidences and jumps to another blob."""
    rng = np.random.default_rng(7)
    n_frames, n = 240, 5
    fps = 30.0
    velocity = np.cumsum(rng.normal(0.0, 0.05, (n_frames, n, 3)), axis=0)
    features = 0.3 * rng.normal(size=(1, n, 3)) + np.cumsum(velocity, axis=0) / fps
    features += rng.normal(0.0, 0.01, features.shape)
    jumps = rng.random((n_frames, n)) < 0.04
    features[jumps] += rng.choice([-0.4, 0.4], size=(int(jumps.sum()), 3))
    gaps = rng.random((n_frames, n)) < 0.08
    gaps[60:70, 2] = True  # longer than the prediction: lost, held, restarted
    features[gaps] = np.nan
    confidence = np.where(rng.random((n_frames, n)) < 0.05, 0.01, rng.uniform(0.2, 1.0, (n_frames, n)))
    params = FilterParams.for_fitter(enabled=enabled)
    want, want_status = _per_axis_reference(features, confidence, fps, accel_sigma=12.0, measurement_sigma=0.012,
                                            max_predict=6, min_confidence=0.05, gate_sigmas=6.0, enabled=enabled)
    filters = TrackFilters(n, fps, params)
    got = [filters.step(features[t], confidence=confidence[t]) for t in range(n_frames)]
    np.testing.assert_array_equal(np.stack([g[1] for g in got]), want_status)
    np.testing.assert_allclose(np.stack([g[0] for g in got]), want, rtol=0, atol=1e-12)
    assert set(want_status.ravel()) == ({MEASURED, PREDICTED, LOST} if enabled else {MEASURED, LOST})


@pytest.fixture(scope="module")
def true_body_motion():
    """Init pose then squatting, of the synthetic body; occupancy = the true body at the voxel centres (no cameras),
    features = head centre and skin centroids, as tracking would report them."""
    from vhcap.formats.grid import floor_box
    from vhcap.synth.body import BodyShape
    from vhcap.synth.motions import procedural_motion, with_init
    from vhcap.synth.studio import studio_rig
    from vhcap.tools.synthetic import body_frames

    lo, hi = floor_box(studio_rig())
    grid = VoxelGrid(np.array(lo), np.array(hi), 64)
    shape = BodyShape()
    poses, n_init = with_init(procedural_motion("squat", 15.0, 30, shape), 15.0, shape, init_seconds=0.2,
                              blend_seconds=0.4)
    occupancies, features = body_frames(poses, shape, grid)
    joints = poses[:, : len(JOINT_NAMES)].copy()
    # vhcap's convention: the pelvis joint is the hips' mid-point (the synthetic skeleton's own sits 2 cm above)
    joints[:, JOINT_NAMES.index("pelvis")] = 0.5 * (joints[:, JOINT_NAMES.index("l_hip")]
                                                    + joints[:, JOINT_NAMES.index("r_hip")])
    return grid, occupancies, features, joints, n_init, shape


def _fit(grid, body, occupancies, features, params):
    fitter = Fitter(body, grid, params)
    return [fitter.fit_frame(o, f, np.ones(5)) for o, f in zip(occupancies, features)]


def test_body_estimate_from_the_init_pose_is_close_to_the_true_body(true_body_motion):
    grid, occupancies, features, joints, n_init, shape = true_body_motion
    body = estimate_body(features[:n_init], occupancies[:n_init], grid)
    assert abs(body.arm - (shape.upper_arm + shape.forearm)) < 0.03
    assert abs(body.leg - (shape.thigh + shape.shin)) < 0.03
    head_over_pelvis = joints[0, JOINT_NAMES.index("head"), 2] - joints[0, JOINT_NAMES.index("pelvis"), 2]
    assert abs(body.torso + body.neck_to_head - head_over_pelvis) < 0.03
    assert abs(body.shoulder_half_width - shape.shoulder_half_width) < 0.04


def test_fit_on_the_true_body_is_accurate_and_the_twist_matters(true_body_motion):
    grid, occupancies, features, joints, n_init, shape = true_body_motion
    body = estimate_body(features[:n_init], occupancies[:n_init], grid)
    with_twist = _fit(grid, body, occupancies, features, FitParams(fps=15.0))
    without = _fit(grid, body, occupancies, features, FitParams(fps=15.0, twist_search=False))
    err = np.linalg.norm(np.stack([r.joints for r in with_twist]) - joints, axis=-1)[n_init:]
    err_without = np.linalg.norm(np.stack([r.joints for r in without]) - joints, axis=-1)[n_init:]
    assert err.mean() < 0.04, f"mean per-joint error {err.mean() * 100:.1f} cm"
    assert err[:, ELBOWS_KNEES].mean() < 0.06
    # squatting with the arms held forward: the elbows bend up and the knees forward, away from the rest prior
    assert err[:, ELBOWS_KNEES].mean() < 0.6 * err_without[:, ELBOWS_KNEES].mean()
    assert all(r.valid.all() for r in with_twist)


def test_live_fitter_marks_lost_parts_invalid_and_holds_the_pose(true_body_motion):
    grid, occupancies, features, joints, n_init, shape = true_body_motion
    fitter = Fitter(BodyDims(), grid, FitParams(fps=15.0, filter=FilterParams.for_fitter(max_bridge_frames=2)))
    for o, f in zip(occupancies[:n_init + 3], features[:n_init + 3]):
        last = fitter.fit_frame(o, f)
    lost_hand = features[n_init + 3].copy()
    lost_hand[1] = np.nan
    r = fitter.fit_frame(occupancies[n_init + 3], lost_hand, np.array([1, 0, 1, 1, 1.0]))
    invalid = {JOINT_NAMES[j] for j in np.flatnonzero(~r.valid)}
    assert invalid == {"l_elbow", "l_wrist"}
    assert np.isfinite(r.joints).all()
    no_head = features[n_init + 4].copy()
    no_head[0] = np.nan
    for _ in range(3):  # predicted twice, then lost: the whole pose is held and invalid
        r = fitter.fit_frame(None, no_head)
    assert not r.valid.any() and np.isfinite(r.joints).all()
    # a new Fitter that never saw a head has nothing to hold
    empty = Fitter(BodyDims(), grid).fit_frame(None, np.full((5, 3), np.nan))
    assert not empty.valid.any() and np.isnan(empty.joints).all()
    with pytest.raises(ValueError, match="features3d"):
        fitter.fit_frame(None, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="occupancy"):
        fitter.fit_frame(np.zeros((3, 3, 3), bool), features[0])
    del last


def test_vhcap_fit_end_to_end_on_the_tiny_take(tiny_take, tmp_path):
    import bvhio

    from vhcap.fitter import cli
    from vhcap.fitter.run import read_joints
    from vhcap.fitter.skeleton import BONE_NAMES, FILE_FROM_WORLD, JOINT_BONES
    from vhcap.formats.take import Take

    out = tmp_path / "fit"
    assert cli.main(["--from-take", str(tiny_take), "--out", str(out)]) == 0
    for name in ("pose.bvh", "joints.npz", "body.toml", "fit.rrd", "recording.npz"):
        assert (out / name).is_file() and (out / name).stat().st_size > 0, name
    arrays = read_joints(out / "joints.npz")
    truth = Take(tiny_take).truth
    assert arrays["joints"].shape == (truth.n_frames, 15, 3) and arrays["valid"].shape == (truth.n_frames, 15)
    assert arrays["valid"].all()  # truth features: nothing lost
    err = np.linalg.norm(arrays["joints"] - truth.joints, axis=-1)
    assert err.mean() < 0.06, f"mean per-joint error {err.mean() * 100:.1f} cm on the tiny take"
    root = bvhio.readAsHierarchy(str(out / "pose.bvh"))
    by_name = {joint.Name: joint for joint, _, _ in root.layout()}
    root.loadPose(truth.n_frames - 1)
    positions = 0.01 * np.array([list(by_name[BONE_NAMES[b]].PositionWorld) for b in JOINT_BONES]) @ FILE_FROM_WORLD
    np.testing.assert_allclose(positions, arrays["joints"][-1], atol=1e-5)
    body = read_body(out / "body.toml")
    # the given body is used as is, and a broken one is refused with the file named
    again = tmp_path / "again"
    assert cli.main([str(out / "recording.npz"), "--out", str(again), "--body", str(out / "body.toml"),
                     "--no-rrd", "--upright", "--no-twist"]) == 0
    assert read_body(again / "body.toml") == body
    (tmp_path / "bad.toml").write_text("format_version = 1\n[body]\nthigh = 1\n")
    assert cli.main([str(out / "recording.npz"), "--out", str(again), "--body", str(tmp_path / "bad.toml")]) == 2
    assert cli.main([str(tmp_path / "missing.npz"), "--out", str(again)]) == 2


def _frame_time(bvh_path) -> float:
    line = next(line for line in bvh_path.read_text().splitlines() if line.startswith("Frame Time:"))
    return float(line.split(":")[1])


def test_the_bvh_frame_time_is_the_cameras_whatever_the_triggers(tiny_take, tmp_path, caplog):
    """Issue 17: a 10 fps take whose server triggered at 60 fps is fitted at 10 fps and its BVH says 0.1 s; --fps
    overrides; only a recording with no rate at all falls back to the trigger intervals, and says so."""
    import json
    import logging

    from vhcap.fitter import cli
    from vhcap.fitter.body import BodyDims, write_body

    made = tmp_path / "made"
    assert cli.main(["--from-take", str(tiny_take), "--out", str(made), "--no-rrd"]) == 0
    with np.load(made / "recording.npz") as data:
        arrays = dict(data)
    arrays["trigger_time"] = 1000.0 + np.arange(len(arrays["trigger_time"])) / 60.0  # a fast server
    fast = tmp_path / "fast.npz"
    np.savez(fast, **arrays)
    settings = json.loads(str(arrays["settings"]))
    unknown = {key: value for key, value in settings.items() if key not in ("fps", "camera_fps", "camera_fps_source")}
    arrays["settings"] = np.array(json.dumps(unknown))
    no_rate = tmp_path / "no_rate.npz"
    np.savez(no_rate, **arrays)
    write_body(tmp_path / "body.toml", BodyDims())
    body = ["--body", str(tmp_path / "body.toml"), "--no-rrd", "--upright", "--no-twist"]
    assert cli.main([str(fast), "--out", str(tmp_path / "a"), *body]) == 0
    assert _frame_time(tmp_path / "a" / "pose.bvh") == pytest.approx(0.1)
    assert cli.main([str(fast), "--out", str(tmp_path / "b"), "--fps", "25", *body]) == 0
    assert _frame_time(tmp_path / "b" / "pose.bvh") == pytest.approx(0.04)
    with caplog.at_level(logging.WARNING, logger="vhcap.fitter.run"):
        assert cli.main([str(no_rate), "--out", str(tmp_path / "c"), *body]) == 0
    assert _frame_time(tmp_path / "c" / "pose.bvh") == pytest.approx(1 / 60)
    assert "records no camera frame rate" in caplog.text and "--fps" in caplog.text
    assert cli.main([str(fast), "--out", str(tmp_path / "d"), "--fps", "0", *body]) == 2


def test_fitted_pose_bvh_drives_a_synthetic_take(tmp_path):
    """The BVH's joint names are the usual ones: vhcap's own retargeting (as any engine's) maps them."""
    from vhcap.fitter.skeleton import rest_skeleton, to_bvh
    from vhcap.formats.bvh import write_bvh
    from vhcap.synth.body import BodyShape
    from vhcap.synth.motions import motion_from_bvh

    body = BodyDims()
    n = 10
    rotations = np.broadcast_to(np.eye(3), (n, 21, 3, 3)).copy()
    pelvis = np.tile([0.0, 0.0, 0.95], (n, 1))
    write_bvh(tmp_path / "pose.bvh", to_bvh(rest_skeleton(body), rotations, pelvis, frame_time=1 / 30))
    poses = motion_from_bvh(tmp_path / "pose.bvh", 30.0, BodyShape())
    assert poses.shape[0] == n
    arm = poses[0, JOINT_NAMES.index("l_wrist")] - poses[0, JOINT_NAMES.index("l_shoulder")]
    assert arm[0] > 0.5 and abs(arm[2]) < 0.01  # the T-pose: left arm straight out along +x


def _standing_leg_fit(straighten_ratio):
    """A straight leg's hull (a vertical capsule, hip at 0.93 m, ankle at 0.08 m), fitted from a hip 3 cm low: the
    layer-1 segment is then 0.965 of the leg, and the cosine law alone bends the knee about 10 cm off the line."""
    from vhcap.fitter.layer2 import SEARCH_NONE, fit_limbs

    grid = VoxelGrid(np.array([-0.5, -0.5, 0.0]), np.array([0.5, 0.5, 1.2]), (50, 50, 60))
    body = BodyDims()
    centres = grid.centres().reshape(grid.shape + (3,))
    hip, ankle = np.array([0.1, 0.0, 0.93]), np.array([0.1, 0.0, 0.08])
    t = np.clip((centres[..., 2] - ankle[2]) / (hip[2] - ankle[2]), 0, 1)[..., None]
    axis = ankle + t * (hip - ankle)
    occupancy = np.linalg.norm(centres - axis, axis=-1) < 0.07
    fitter = Fitter(body, grid, FitParams(straighten_ratio=straighten_ratio))
    roots = np.tile(hip - [0, 0, 0.03], (4, 1))
    parts = np.tile(ankle + [0, -body.foot_offset_forward, -body.foot_offset_down], (4, 1))
    torso = (np.array([0.0, 0.0, 5.0]), np.array([0.0, 0.0, 5.1]), 0.01)  # far away: no sample excluded
    rest_dir = np.tile([0.0, 0.0, -1.0], (4, 1))
    rest_bend = np.tile([0.0, -1.0, 0.0], (4, 1))
    limbs = fit_limbs(occupancy, grid, roots=roots, parts=parts, side_ref=np.tile([1.0, 0, 0], (4, 1)),
                      part_offsets=fitter.part_offsets, lengths=fitter.lengths, rest_dir=rest_dir,
                      rest_bend=rest_bend, theta_prev=np.zeros(4), search=np.full(4, SEARCH_NONE, np.int8),
                      was_bent=np.zeros(4, bool), samples=fitter.samples, params=fitter.params.layer2, torso=torso)
    limbs = fitter._straighten_legs(limbs, occupancy, roots, torso)
    line = hip - [0, 0, 0.03] + body.thigh * np.array([0.0, 0.0, -1.0])
    return np.linalg.norm(limbs.middle[2] - line), limbs


def test_a_straight_standing_leg_stays_straight_when_the_hip_is_low():
    bent_off, _ = _standing_leg_fit(1.0)
    straight_off, limbs = _standing_leg_fit(0.9)
    assert bent_off > 0.07, f"the cosine law's knee is only {bent_off * 100:.1f} cm off: the case does not test it"
    assert straight_off < 0.02, f"knee {straight_off * 100:.1f} cm off the straight leg"
    assert limbs.filled[2] > 0.9
