"""The fitter's files: body.toml round trip and refusals, pose.bvh read by a third-party reader and by ours with the
joint positions of joints.npz, forward kinematics of the output skeleton."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from vhcap import JOINT_NAMES
from vhcap.fitter.body import (
    BodyDims,
    BodyError,
    apply_fixed,
    detect_init_frames,
    fixed_fields,
    format_body,
    read_body,
    read_body_file,
    write_body,
)
from vhcap.fitter.skeleton import (
    BONE_NAMES,
    FILE_FROM_WORLD,
    JOINT_BONES,
    forward_kinematics,
    joints_from_transforms,
    local_from_global,
    rest_skeleton,
    rotation_about,
    to_bvh,
)
from vhcap.formats.bvh import format_bvh, parse_bvh, world_positions


def test_body_toml_round_trip(tmp_path):
    body = dataclasses.replace(BodyDims(), upper_arm=0.301234, hip_drop=-0.01)
    path = tmp_path / "body.toml"
    write_body(path, body, comment="test body\nsecond line")
    assert read_body(path) == body
    assert "# test body" in path.read_text()


def test_body_toml_keeps_uncertainty_and_source(tmp_path):
    body = BodyDims()
    path = tmp_path / "body.toml"
    write_body(path, body, uncertainty={"thigh": 0.004, "height": float("nan")}, sources={"thigh": "refined"})
    read, uncertainty, sources = read_body_file(path)
    assert read == body and uncertainty == {"thigh": 0.004} and sources == {"thigh": "refined"}


def test_body_toml_version_1_still_reads(tmp_path):
    """A body.toml of the previous release (format_version 1, no head_top) reads; head_top follows the stature."""
    fields = {k: v for k, v in BodyDims().as_dict().items() if k != "head_top"}
    text = "format_version = 1\n[body]\n" + "".join(f"{k} = {v!r}\n" for k, v in fields.items())
    (tmp_path / "old.toml").write_text(text)
    body = read_body(tmp_path / "old.toml")
    assert body.thigh == BodyDims().thigh
    assert body.head_top == pytest.approx(0.065 * body.height)


def test_fixed_dimensions_apply_by_name():
    body = BodyDims()
    fixed = apply_fixed(body, {"leg": 1.0, "height": 1.9})
    assert fixed.thigh + fixed.shin == pytest.approx(1.0) and fixed.height == 1.9
    assert fixed.thigh / fixed.leg == pytest.approx(body.thigh / body.leg)
    assert fixed_fields({"leg": 1.0, "height": 1.9}) == {"thigh", "shin", "height"}
    with pytest.raises(BodyError, match="no dimension 'knee'"):
        apply_fixed(body, {"knee": 0.5})


@pytest.mark.parametrize("edit, message", [
    (lambda t: t.replace("format_version = 2", "format_version = 3"), "format_version"),
    (lambda t: t.replace("[body]", "[bodies]"), r"no \[body\]"),
    (lambda t: "\n".join(ln for ln in t.splitlines() if not ln.startswith("thigh ")), "missing thigh"),
    (lambda t: t.replace("shin = 0.42\n", "shin = -0.42\n"), "shin must be positive"),
    (lambda t: t + "elbow = 1.0\n", "unknown fields elbow"),
    (lambda t: t.replace("torso = 0.539\n", "torso = 'long'\n"), "torso must be a finite number"),
    (lambda t: t + "[uncertainty]\nthigh = -0.01\n", r"\[uncertainty\] thigh must be"),
    (lambda t: t + "[source]\nthigh = 'guessed'\n", r"\[source\] thigh must be one of"),
    (lambda t: t + "[source]\nknee = 'rule'\n", r"\[source\] has unknown fields knee"),
    (lambda t: t + "[[[", "not TOML"),
])
def test_body_toml_refusals_name_the_file_and_field(tmp_path, edit, message):
    path = tmp_path / "body.toml"
    path.write_text(edit(format_body(BodyDims())))
    with pytest.raises(BodyError, match=message) as info:
        read_body(path)
    assert str(path) in str(info.value)


def _random_pose(rng, n_frames):
    """Global rotations (F, B, 3, 3) and pelvis positions (F, 3) of arbitrary poses."""
    rotations = np.empty((n_frames, len(BONE_NAMES), 3, 3))
    for f in range(n_frames):
        for j in range(len(BONE_NAMES)):
            axis = rng.normal(size=3)
            rotations[f, j] = rotation_about(axis / np.linalg.norm(axis), rng.uniform(-math.pi, math.pi))
    return rotations, rng.uniform([-1, -1, 0.5], [1, 1, 1.2], (n_frames, 3))


def test_forward_kinematics_is_the_chain_of_bone_offsets():
    body = BodyDims()
    rest = rest_skeleton(body)
    identity = np.broadcast_to(np.eye(3), (1, len(BONE_NAMES), 3, 3))
    world = forward_kinematics(rest, identity, np.array([[0.0, 0.0, 0.95]]))
    joints = dict(zip(JOINT_NAMES, joints_from_transforms(world)[0]))
    # the rest pose is the init pose's T-pose: arms out along x, legs straight down, the head above the neck
    np.testing.assert_allclose(joints["head"] - joints["neck"], [0, 0, body.neck_to_head])
    np.testing.assert_allclose(joints["neck"] - joints["pelvis"], [0, 0, body.torso])
    np.testing.assert_allclose(joints["l_wrist"] - joints["l_shoulder"], [body.arm, 0, 0])
    np.testing.assert_allclose(joints["r_elbow"] - joints["r_shoulder"], [-body.upper_arm, 0, 0])
    np.testing.assert_allclose(joints["l_ankle"] - joints["l_hip"], [0, 0, -body.leg])
    rng = np.random.default_rng(0)
    rotations, pelvis = _random_pose(rng, 3)
    world = forward_kinematics(rest, local_from_global(rotations), pelvis)
    np.testing.assert_allclose(world[:, :, :3, :3], rotations, atol=1e-12)  # local_from_global inverts the chain
    j = BONE_NAMES.index("LeftForeArm")
    np.testing.assert_allclose(world[:, j, :3, 3] - world[:, j - 1, :3, 3],
                               np.einsum("fab,b->fa", rotations[:, j - 1], rest.offsets[j]), atol=1e-12)


@pytest.mark.parametrize("unit", [0.01, 1.0])
def test_bvh_joint_positions_equal_ours_with_our_reader(unit):
    rng = np.random.default_rng(1)
    rest = rest_skeleton(BodyDims())
    rotations, pelvis = _random_pose(rng, 5)
    joints = joints_from_transforms(forward_kinematics(rest, local_from_global(rotations), pelvis))
    bvh = to_bvh(rest, rotations, pelvis, frame_time=1 / 30, unit=unit)
    assert np.all(bvh.offsets[0] == 0)  # the convention: root OFFSET zero, position in the channels only
    assert bvh.channels[0][:3] == ("Xposition", "Yposition", "Zposition")
    back = parse_bvh(format_bvh(bvh))
    world = world_positions(back, unit=unit, up="y")  # Y up, facing +Z: vhcap's reader turns it back to z up
    np.testing.assert_allclose(world[:, JOINT_BONES], joints, atol=1e-5)


def test_bvh_rest_pose_stands_up_facing_plus_z():
    rest = rest_skeleton(BodyDims())
    bvh = to_bvh(rest, np.broadcast_to(np.eye(3), (1, len(BONE_NAMES), 3, 3)), np.array([[0.0, 0.0, 0.95]]),
                 frame_time=1 / 30)
    offsets = dict(zip(bvh.names, bvh.offsets))
    assert offsets["Neck"][1] > 20 and offsets["LeftLeg"][1] < -30  # centimetres, Y up
    assert offsets["LeftArm"][0] > 10  # the person's left on +X
    assert offsets["LeftFoot_end"][2] > 10  # the toes point forward, +Z
    np.testing.assert_allclose(FILE_FROM_WORLD @ np.array([0, 0, 1.0]), [0, 1, 0])


def test_a_third_party_reader_loads_pose_bvh_with_our_joint_positions(tmp_path):
    try:
        import bvhio
    except ImportError:
        pytest.fail("bvhio (the third-party BVH reader this test uses) is missing: pip install -e '.[test]'")
    rng = np.random.default_rng(2)
    rest = rest_skeleton(BodyDims())
    rotations, pelvis = _random_pose(rng, 4)
    joints = joints_from_transforms(forward_kinematics(rest, local_from_global(rotations), pelvis))
    path = tmp_path / "pose.bvh"
    path.write_text(format_bvh(to_bvh(rest, rotations, pelvis, frame_time=1 / 30, unit=0.01)))
    root = bvhio.readAsHierarchy(str(path))
    by_name = {joint.Name: joint for joint, _, _ in root.layout()}
    for f in range(4):
        root.loadPose(f)
        file_positions = np.array([list(by_name[BONE_NAMES[b]].PositionWorld) for b in JOINT_BONES])
        np.testing.assert_allclose(0.01 * file_positions @ FILE_FROM_WORLD, joints[f], atol=1e-5)


def test_the_init_pose_outlasts_a_foot_mislabelled_in_its_first_frames_and_ends_where_the_motion_starts():
    # 30 still frames, then the hands rise 1 cm a frame. The right foot is lost in frame 0 and 14 cm off (on the
    # other foot) in frames 1-2, as the tracker's first frames of the legs-together pose can have it; a hand jumps
    # for one frame in frame 12. The init pose is the 30 frames, not the first one.
    still = np.array([[0.0, 0, 1.6], [0.7, 0, 1.4], [-0.7, 0, 1.4], [0.1, 0, 0.1], [-0.1, 0, 0.1]])
    feats = np.tile(still, (60, 1, 1))
    feats[30:, 1:3, 2] += 0.01 * np.arange(1, 31)[:, None]
    feats[0, 4] = np.nan
    feats[1:3, 4] = feats[1:3, 3]
    feats[12, 1, 0] += 0.1
    assert detect_init_frames(feats) == 34  # the hands are 5 cm (the tolerance) from the still pose at frame 34
    feats[30:, 1:3, 2] += 0.05  # a sudden start
    assert detect_init_frames(feats) == 30
    assert detect_init_frames(feats[:31]) == 30  # a run cut short by the recording's end still ends it


def test_the_init_pose_lasts_until_every_part_was_seen_once():
    # The right foot is lost in frame 0 and a hand drifts off 5 cm a frame from frame 1 (a tracker's hand sliding off
    # in a still pose): the pose would end after frame 0, which holds no right foot, and the body could not be
    # measured; it holds frame 1 too.
    still = np.array([[0.0, 0, 1.6], [0.7, 0, 1.4], [-0.7, 0, 1.4], [0.1, 0, 0.1], [-0.1, 0, 0.1]])
    feats = np.tile(still, (20, 1, 1))
    feats[:, 1, 2] += 0.05 * np.arange(20)
    feats[0, 4] = np.nan
    assert detect_init_frames(feats) == 2
    feats[0, 4] = feats[1, 4]
    assert detect_init_frames(feats) == 1


def test_the_init_pose_is_refused_quietly_when_a_part_is_never_tracked_at_the_start():
    # The first frames hold no right hand at all: a clear refusal, and no numpy warning on stderr before it.
    feats = np.tile(np.array([[0.0, 0, 1.6], [0.7, 0, 1.4], [-0.7, 0, 1.4], [0.1, 0, 0.1], [-0.1, 0, 0.1]]), (6, 1, 1))
    assert detect_init_frames(feats) == 6
    feats[:, 2] = np.nan
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        with pytest.raises(BodyError, match="not tracked in the first frames"):
            detect_init_frames(feats)
