"""The body measured from the init pose and refined from the motion (vhcap.fitter.body, vhcap.fitter.refine), on
the true occupancy of the standard bodies (vhcap.synth.bodies), dimension by dimension, and the fit of a 1.55 m and a
1.90 m person."""

import dataclasses
import functools

import numpy as np
import pytest

from vhcap import JOINT_NAMES
from vhcap.fitter.body import BodyDims, estimate_body_report
from vhcap.fitter.fit import FitParams, Fitter
from vhcap.fitter.refine import RefineParams, _apply, _plateau_start, refine_body
from vhcap.formats.grid import VoxelGrid, floor_box
from vhcap.synth.bodies import BODIES
from vhcap.synth.body import dress
from vhcap.synth.motions import init_pose, procedural_motion, with_init
from vhcap.synth.studio import studio_rig
from vhcap.tools.score_body import body_dimensions, true_dimensions
from vhcap.tools.synthetic import body_frames

J = {name: i for i, name in enumerate(JOINT_NAMES)}


def _grid():
    lo, hi = floor_box(studio_rig())
    return VoxelGrid(np.array(lo), np.array(hi), 64)


class _Truth:
    """The two things true_dimensions reads of a take's truth, for poses made here."""

    def __init__(self, poses, shape):
        self.joints = poses[:, : len(JOINT_NAMES)]
        prims = dress(poses[0], shape)
        self._arrays = {"ellipsoids": prims.ellipsoids[None], "ellipsoid_part": prims.ellipsoid_part}

    def __getitem__(self, key):
        return self._arrays[key]


def _errors(body, poses, shape) -> dict[str, float]:
    true = true_dimensions(_Truth(poses, shape))
    ours = body_dimensions(body, float(poses[0, J["head"], 2]))
    return {name: ours[name] - true[name] for name in true}


#: What the init pose measures directly, and how close it comes on every standard body (measured: at most 2.0 cm for
#: the height and the crown, a 64^3 hull's top voxel; 0.4 cm for neck to head; 3.4 cm for the arm, whose shoulder
#: joint is a ratio of stature; the broad body is the worst).
INIT_POSE_TOLERANCE_M = {"height": 0.025, "head_top": 0.025, "neck_to_head": 0.01, "arm": 0.04}


@pytest.mark.parametrize("name", list(BODIES))
def test_init_pose_measures_stature_head_and_arm_span_on_every_body(name):
    shape = BODIES[name]
    grid = _grid()
    pose = init_pose(shape)
    occupancies, features = body_frames(pose[None], shape, grid)
    estimate = estimate_body_report(features, occupancies, grid)
    errors = _errors(estimate.body, pose[None], shape)
    for dimension, tolerance in INIT_POSE_TOLERANCE_M.items():
        assert abs(errors[dimension]) < tolerance, f"{name}: {dimension} off by {errors[dimension] * 100:+.1f} cm"
    assert estimate.sources["height"] == "measured" and estimate.sources["thigh"] == "rule"
    assert all(0 <= estimate.uncertainty[k] < 0.1 for k in estimate.uncertainty)


@functools.lru_cache(maxsize=None)
def _stepping(name):
    shape = BODIES[name]
    grid = _grid()
    poses, n_init = with_init(procedural_motion("step", 10.0, 32, shape), 10.0, shape, init_seconds=0.4,
                              blend_seconds=0.3)
    occupancies, features = body_frames(poses, shape, grid)
    return shape, grid, occupancies, features, poses, n_init


@pytest.fixture(scope="module", params=["short", "tall", pytest.param("child", marks=pytest.mark.slow),
                                        pytest.param("long_torso", marks=pytest.mark.slow)])
def stepping(request):
    """A body stepping on the spot (knee lifts) at 10 fps: the true occupancy of a 64^3 grid, and its features."""
    return (request.param,) + _stepping(request.param)


def _refine(grid, occupancies, features, n_init, body, **kw):
    return refine_body(body, grid, lambda f: occupancies[f], features, np.ones(features.shape[:2]),
                       init_frames=n_init, fps=10.0, params=RefineParams(frames=30), **kw)


@functools.lru_cache(maxsize=None)
def _estimated_and_refined(name):
    """The init pose's estimate of a stepping body and its refinement over the motion: the two tests below check
    the one refinement (it was run once for each)."""
    _, grid, occupancies, features, _, n_init = _stepping(name)
    estimate = estimate_body_report(features[:n_init], occupancies[:n_init], grid)
    return estimate, _refine(grid, occupancies, features, n_init, estimate.body)


#: The hip height and the leg after the refinement, on the stepping bodies (measured, cm: short -1.2 / +0.2 (the
#: init pose's own, no clear gain), tall -1.6 / +0.0, child +0.6 / +1.7, long_torso +0.9 / +2.3; the init pose's
#: ratios had missed tall by -5.4 / -3.7, child by +4.3 / +5.3, long_torso by +4.3 / +5.7). The exact occupancy's
#: fill peaks where the truth is, so the value where its rise levels off lies up to 1.4 cm short of it (the fill's
#: peak: tall +0.3 / +1.9, child -0.7 / +0.3, long_torso -0.2 / +1.2); on real hulls the peak lies beyond the truth.
REFINED_TOLERANCE_M = {"pelvis_height": 0.02, "leg": 0.025, "torso": 0.025}


def test_refinement_finds_the_hips_and_legs_the_ratios_miss(stepping):
    name, shape, *_, poses, _ = stepping
    estimate, refined = _estimated_and_refined(name)
    before, after = _errors(estimate.body, poses, shape), _errors(refined.body, poses, shape)
    for dimension, tolerance in REFINED_TOLERANCE_M.items():
        assert abs(after[dimension]) < tolerance, (
            f"{name}: {dimension} off by {after[dimension] * 100:+.1f} cm (init pose {before[dimension] * 100:+.1f})")
    if abs(before["pelvis_height"]) > 0.03:  # a clear error is corrected, and its uncertainty reported
        assert abs(after["pelvis_height"]) < 0.5 * abs(before["pelvis_height"])
        assert 0 < refined.uncertainty["torso"] < 0.03


#: MPJPE of the fit on the true occupancy and the true features (measured: short 1.46 cm, tall 0.92, child 1.18,
#: long_torso 1.15; the worst joint's median 3.1 cm, short's).
FIT_MPJPE_M = 0.025


def test_a_short_and_a_tall_person_are_fitted(stepping):
    name, shape, grid, occupancies, features, poses, n_init = stepping
    body = _estimated_and_refined(name)[1].body
    fitter = Fitter(body, grid, FitParams(fps=10.0))
    joints = np.stack([fitter.fit_frame(o, f, np.ones(5)).joints for o, f in zip(occupancies, features)])
    err = np.linalg.norm(joints - poses[:, : len(JOINT_NAMES)], axis=-1)[n_init:]
    assert err.mean() < FIT_MPJPE_M, f"{name}: MPJPE {err.mean() * 100:.2f} cm"
    assert np.median(err, axis=0).max() < 0.04, f"{name}: a joint's median error over 4 cm"


def test_refinement_keeps_what_the_user_fixed_and_what_the_motion_does_not_show():
    shape, grid, occupancies, features, poses, n_init = _stepping("short")
    body = estimate_body_report(features[:n_init], occupancies[:n_init], grid).body
    conf = np.ones(features.shape[:2])
    params = RefineParams(frames=12, rounds=1, min_gain=0.0, min_gain_shoulders=0.0)
    fixed = refine_body(body, grid, lambda f: occupancies[f], features, conf, init_frames=n_init, fps=10.0,
                        params=params, fixed=["torso", "thigh", "shin", "upper_arm"])
    assert (fixed.body.torso, fixed.body.thigh, fixed.body.upper_arm) == (body.torso, body.thigh, body.upper_arm)
    assert fixed.quantities["pelvis_shift"][2] == "fixed by the user"
    # an empty hull fills alike for every candidate: nothing is refined, and the notes say why
    empty = np.zeros(grid.shape, bool)
    flat = refine_body(body, grid, lambda f: empty, features, conf, init_frames=n_init, fps=10.0,
                       params=RefineParams(frames=12, rounds=1))
    assert flat.body == body and not flat.uncertainty
    assert all(note for _, _, note in flat.quantities.values()), flat.quantities
    short = refine_body(body, grid, lambda f: occupancies[f], features[: n_init + 3], conf[: n_init + 3],
                        init_frames=n_init, fps=10.0)
    assert short.body == body and "frames after the init pose" in short.quantities["leg_share"][2]


def test_a_candidate_moves_only_its_own_fields():
    base = BodyDims()
    moved = _apply(base, {"pelvis_shift": 0.03, "leg_share": 0.5, "shoulder_half_width": 0.01})
    assert moved.torso == pytest.approx(base.torso + 0.03)
    assert moved.leg == pytest.approx(base.leg - 0.03)
    assert moved.arm == pytest.approx(base.arm - 0.01)
    same = {f.name for f in dataclasses.fields(BodyDims)} - {"torso", "thigh", "shin", "shoulder_half_width",
                                                              "upper_arm", "forearm"}
    assert all(getattr(moved, f) == getattr(base, f) for f in same)


def test_the_value_is_where_the_fill_levels_off_not_its_peak():
    grid = np.linspace(-0.08, 0.08, 9)
    # A hull that holds the body: the fill rises while the legs move into its volume, then creeps on through the
    # phantom volume around them (the shape measured on the tall body, through vhcap process: truth -0.059).
    tall = np.array([0.9782, 0.9755, 0.9652, 0.9433, 0.9107, 0.8661, 0.8181, 0.7707, 0.7319])
    value = _plateau_start(grid, tall, 0.0, 0.1)
    assert value == pytest.approx(-0.052, abs=0.001)  # 90 % of the rise: between -0.04 and -0.06
    assert _plateau_start(grid, tall[::-1], 0.0, 0.1) == pytest.approx(0.052, abs=0.001)  # mirrored, mirrored
    # A clear interior peak: the value lies on the rise just before it, never beyond it.
    peaked = 1.0 - (grid - 0.03) ** 2
    assert 0.015 < _plateau_start(grid, peaked, 0.0, 0.1) <= 0.03
    # A fill still rising at the search's edge tells nothing about where it would level off.
    assert _plateau_start(grid, grid.copy(), 0.0, 0.1) is None
    # From a start between candidates (a share), the walk begins there.
    shares = np.linspace(0.44, 0.56, 7)
    assert 0.51 < _plateau_start(shares, 1.0 - (shares - 0.53) ** 2, 0.505, 0.1) <= 0.53


def test_the_hulls_skew_of_the_torsos_yaw_is_measured_against_the_hands_line_and_turned_back():
    """In the init pose the line between the hands is the shoulders' (arms horizontal). The exact occupancy has no
    skew, so the fitted yaw matches that line; turn only the hands' line by 10 degrees and the skew reads -10. A fit
    with an offset turns the body by it, and its search keeps running in the hull's yaw."""
    from vhcap.fitter.fit import measure_yaw_offset
    from vhcap.fitter.torso import TorsoParams

    _, grid, occupancies, features, _, n_init = _stepping("short")
    body = estimate_body_report(features[:n_init], occupancies[:n_init], grid).body
    params = FitParams(fps=10.0)
    hulls, feats, conf = list(occupancies[:n_init]), features[:n_init], np.ones((n_init, 5))
    assert abs(measure_yaw_offset(body, grid, params, hulls, feats, conf)) < 1.5
    turned = feats.copy()
    c, s = np.cos(np.radians(10.0)), np.sin(np.radians(10.0))
    for k in (1, 2):  # the hands, about the head's vertical
        d = turned[:, k, :2] - turned[:, 0, :2]
        turned[:, k, :2] = turned[:, 0, :2] + d @ np.array([[c, s], [-s, c]])
    assert measure_yaw_offset(body, grid, params, hulls, turned, conf) == pytest.approx(-10.0, abs=1.5)
    # no hands spread (a recording that starts mid-motion): nothing to measure
    assert measure_yaw_offset(body, grid, params, hulls, feats[:, [0, 0, 0, 3, 4]], conf) is None

    def shoulder_yaw(offset):
        fitter = Fitter(body, grid, FitParams(fps=10.0, torso=TorsoParams(yaw_offset_deg=offset)))
        for occ, f in zip(occupancies[:n_init], features[:n_init]):
            r = fitter.fit_frame(occ, f, np.ones(5))
        line = r.joints[3] - r.joints[6]
        return np.degrees(np.arctan2(line[1], line[0])), fitter.torso_angles[0]

    (yaw0, state0), (yaw5, state5) = shoulder_yaw(0.0), shoulder_yaw(5.0)
    assert yaw0 - yaw5 == pytest.approx(5.0, abs=0.5)
    assert np.degrees(state5 - state0) == pytest.approx(0.0, abs=0.5)
