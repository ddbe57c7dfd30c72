"""The body refined from the motion (vhcap.fitter.refine): on the true occupancy of bodies whose legs the init
pose's ratios misjudge, the refinement finds the hip height and the legs' length."""

import dataclasses

import numpy as np
import pytest

from vhcap import JOINT_NAMES
from vhcap.fitter.body import estimate_body_report
from vhcap.fitter.refine import RefineParams, refine_body
from vhcap.formats.grid import VoxelGrid, floor_box
from vhcap.synth.bodies import BODIES
from vhcap.synth.motions import procedural_motion, with_init
from vhcap.synth.studio import studio_rig
from vhcap.tools.synthetic import body_frames

J = {name: i for i, name in enumerate(JOINT_NAMES)}


@pytest.fixture(scope="module", params=["long_torso", pytest.param("tall", marks=pytest.mark.slow)])
def stepping(request):
    """A body stepping on the spot (knee lifts) at 10 fps: the true occupancy of a 64^3 grid, and its features."""
    shape = BODIES[request.param]
    lo, hi = floor_box(studio_rig())
    grid = VoxelGrid(np.array(lo), np.array(hi), 64)
    poses, n_init = with_init(procedural_motion("step", 10.0, 32, shape), 10.0, shape, init_seconds=0.4,
                              blend_seconds=0.3)
    occupancies, features = body_frames(poses, shape, grid)
    return request.param, grid, occupancies, features, poses[:, : len(JOINT_NAMES)], n_init


def _leg(joints):
    return 0.5 * sum(np.linalg.norm(joints[J[f"{s}_hip"]] - joints[J[f"{s}_ankle"]]) for s in "lr")


def test_refinement_finds_the_legs_the_ratios_miss(stepping):
    name, grid, occupancies, features, joints, n_init = stepping
    estimate = estimate_body_report(features[:n_init], occupancies[:n_init], grid)
    refined = refine_body(estimate.body, grid, lambda f: occupancies[f], features, np.ones(features.shape[:2]),
                          init_frames=n_init, fps=10.0, params=RefineParams(frames=30))
    true_leg, true_pelvis = _leg(joints[0]), joints[0, J["pelvis"], 2]
    head = joints[0, J["head"], 2]
    before = abs(estimate.body.leg - true_leg)
    after = abs(refined.body.leg - true_leg)
    # the hip height: the head's over the floor less head-to-neck and torso (the fitter's chain)
    hip_after = head - refined.body.neck_to_head - refined.body.torso
    assert refined.quantities["pelvis_shift"][2] == "", refined.quantities["pelvis_shift"]
    # measured: long_torso 5.7 -> 0.8 cm too long, tall 3.7 cm too short -> 1.9 cm too long (the split of the leg
    # is the rule's; its length is the refinement's)
    assert after < 0.6 * before and after < 0.025, (
        f"{name}: leg {refined.body.leg:.3f} m, true {true_leg:.3f} m (init pose: {before:.3f} off)")
    assert abs(hip_after - true_pelvis) < 0.02, f"{name}: hips at {hip_after:.3f} m, true {true_pelvis:.3f} m"
    assert 0 < refined.uncertainty["torso"] < 0.03


def test_refinement_keeps_what_the_user_fixed_and_what_the_motion_does_not_show(stepping):
    name, grid, occupancies, features, joints, n_init = stepping
    body = estimate_body_report(features[:n_init], occupancies[:n_init], grid).body
    conf = np.ones(features.shape[:2])
    params = RefineParams(frames=12, rounds=1)
    fixed = refine_body(body, grid, lambda f: occupancies[f], features, conf, init_frames=n_init, fps=10.0,
                        params=params, fixed=["torso", "thigh", "shin", "upper_arm"])
    assert (fixed.body.torso, fixed.body.thigh, fixed.body.upper_arm) == (body.torso, body.thigh, body.upper_arm)
    assert fixed.quantities["pelvis_shift"][2] == "fixed by the user"
    # an empty hull fills alike for every candidate: nothing is refined, and the notes say why
    empty = np.zeros(grid.shape, bool)
    flat = refine_body(body, grid, lambda f: empty, features, conf, init_frames=n_init, fps=10.0, params=params)
    assert flat.body == body and not flat.uncertainty
    assert all(note for _, _, note in flat.quantities.values()), flat.quantities
    short = refine_body(body, grid, lambda f: occupancies[f], features[: n_init + 3], conf[: n_init + 3],
                        init_frames=n_init, fps=10.0)
    assert short.body == body and "frames after the init pose" in short.quantities["leg_share"][2]


def test_refined_fields_are_marked_in_the_estimate_sources():
    """dataclasses.replace keeps the fields the refinement does not move."""
    from vhcap.fitter.refine import _apply
    from vhcap.fitter.body import BodyDims

    base = BodyDims()
    moved = _apply(base, {"pelvis_shift": 0.03, "leg_share": 0.5, "shoulder_half_width": 0.01})
    assert moved.torso == pytest.approx(base.torso + 0.03)
    assert moved.leg == pytest.approx(base.leg - 0.03)
    assert moved.arm == pytest.approx(base.arm - 0.01)
    same = {f.name for f in dataclasses.fields(BodyDims)} - {"torso", "thigh", "shin", "shoulder_half_width",
                                                              "upper_arm", "forearm"}
    assert all(getattr(moved, f) == getattr(base, f) for f in same)
