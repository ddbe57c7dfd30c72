"""Bodies of many shapes: the builder's ranges, the standard set's heights, feet on the floor and in every camera's
view, the truth joints' convention, and a BVH clip driving its own skeleton."""

from __future__ import annotations

import json
from dataclasses import asdict, fields

import numpy as np
import pytest

from vhcap import PART_NAMES
from vhcap.formats import bvh as bvh_io
from vhcap.formats.take import read_truth
from vhcap.synth import motions
from vhcap.synth.bodies import (
    BODIES,
    BODY_NAMES,
    BODY_PARAMS,
    FACTOR_RANGES,
    HEIGHT_RANGE,
    BodyParams,
    body_for,
    body_from_bvh,
    body_height,
    build_body,
)
from vhcap.synth.body import BONES, POINT_NAMES, BodyShape, P, dress, sole_height
from vhcap.synth.render import LABEL_CLOTHES, Light, render_body
from vhcap.synth.studio import TakeSettings, make_take, studio_rig, trace_studio

SIZE = (160, 120)
#: The builder's corners: the smallest and the largest person it makes, beside the standard set.
EXTREMES = {
    "smallest": BodyParams(height=HEIGHT_RANGE[0], **{k: lo for k, (lo, _) in FACTOR_RANGES.items()}),
    "largest": BodyParams(height=HEIGHT_RANGE[1], **{k: hi for k, (_, hi) in FACTOR_RANGES.items()}),
}


def _head_top(ellipsoid: np.ndarray) -> float:
    """Highest z of an ellipsoid row (centre, world_from_local, semi-axes)."""
    world_from_local, radii = ellipsoid[3:12].reshape(3, 3), ellipsoid[12:15]
    return float(ellipsoid[2] + np.linalg.norm(world_from_local[2] * radii))


# --- the builder ----------------------------------------------------------------------------------------------------

@pytest.mark.parametrize("name", ["height", *FACTOR_RANGES])
def test_each_parameter_is_refused_outside_its_range_naming_it(name):
    lo, hi = HEIGHT_RANGE if name == "height" else FACTOR_RANGES[name]
    for bad in (lo - 0.01, hi + 0.01):
        with pytest.raises(ValueError, match=rf"BodyParams\.{name} must be in {lo:g}\.\.{hi:g}.*got {bad:g}"):
            BodyParams(**{name: bad})
    for bad in (float("nan"), "tall", True):
        with pytest.raises(ValueError, match=rf"BodyParams\.{name} must be a number"):
            BodyParams(**{name: bad})
    BodyParams(**{name: lo})
    BodyParams(**{name: hi})


@pytest.mark.parametrize("params", [*EXTREMES.values(), BodyParams(height=1.62, leg_to_torso=1.2, head_size=0.85)],
                         ids=[*EXTREMES, "long_legs_small_head"])
def test_built_bodies_stand_exactly_as_tall_as_asked(params):
    shape = build_body(params)
    assert abs(body_height(shape) - params.height) < 1e-6
    legs, trunk = shape.thigh + shape.shin, shape.torso
    studio = BodyShape()
    assert legs / trunk == pytest.approx(params.leg_to_torso * (studio.thigh + studio.shin) / studio.torso)
    assert shape.head_radii[0] / shape.upper_arm == pytest.approx(params.head_size * studio.head_radii[0]
                                                                 / studio.upper_arm)


def test_the_default_body_is_the_studio_body():
    assert TakeSettings().body == "studio"
    assert BODIES["studio"] == BodyShape()
    assert body_for("studio").shape == BodyShape() and body_for("studio").torso_bones is None
    # the builder at the studio body's own height gives the studio body back
    rebuilt = build_body(BodyParams(height=body_height(BodyShape())))
    for f in fields(BodyShape):
        np.testing.assert_allclose(getattr(rebuilt, f.name), getattr(BodyShape(), f.name), atol=2e-3 if
                                   f.name == "ankle_height" else 1e-6, err_msg=f.name)


def test_unknown_bodies_are_refused_naming_the_allowed_ones(tmp_path):
    with pytest.raises(ValueError, match=r"unknown body 'giant'; choose from studio, .*broad, clip"):
        TakeSettings(body="giant")
    with pytest.raises(ValueError, match=r"'clip' is a BVH clip's own skeleton, but the motion 'wave' is built in"):
        TakeSettings(motion="wave", body="clip")
    with pytest.raises(ValueError, match="give the body as TakeSettings.body"):
        make_take(tmp_path, TakeSettings(body="tall"), shape=BodyShape())


# --- the standard set -----------------------------------------------------------------------------------------------

def test_the_standard_set_spans_the_heights_the_fitter_is_measured_on():
    assert len(BODIES) >= 6 and set(BODIES) == set(BODY_PARAMS) and BODY_NAMES[-1] == "clip"
    heights = {name: body_height(shape) for name, shape in BODIES.items()}
    assert any(abs(h - 1.55) < 0.01 for h in heights.values()) and any(abs(h - 1.90) < 0.01 for h in heights.values())
    child, heavy, studio = BODIES["child"], BODIES["heavy"], BODIES["studio"]
    assert (child.thigh + child.shin) / child.torso < 0.9 * (studio.thigh + studio.shin) / studio.torso
    assert child.head_radii[2] / heights["child"] > 1.1 * studio.head_radii[2] / heights["studio"]
    assert child.shoulder_half_width / heights["child"] < studio.shoulder_half_width / heights["studio"]
    assert heavy.thigh_radius > 1.3 * studio.thigh_radius and heavy.hip_half_width > 1.15 * studio.hip_half_width
    assert heavy.abdomen_radii[1] > 1.4 * studio.abdomen_radii[1] and heavy.chest_radii[1] > 1.4 * studio.chest_radii[1]


@pytest.mark.parametrize("name", BODIES)
def test_each_body_is_its_nominal_height_and_stands_on_the_floor(name):
    shape = BODIES[name]
    pose = motions.init_pose(shape)
    head = dress(pose, shape).ellipsoids[2]
    assert abs(_head_top(head) - BODY_PARAMS[name].height) < 0.01  # top of the head over the floor (z = 0)
    assert abs(sole_height(pose, shape) - motions.FLOOR_CLEARANCE) < 1e-9
    fps = 30.0
    poses, n_init = motions.with_init(motions.procedural_motion("mix", fps, 270, shape), fps, shape)
    soles = sole_height(poses, shape)
    assert np.all(soles > motions.FLOOR_CLEARANCE - 1e-9)
    assert np.all(np.abs(soles[n_init:] - motions.FLOOR_CLEARANCE) < 0.02)  # standing, not flying
    lengths = np.linalg.norm(poses[:, [P[c] for c, _ in BONES]] - poses[:, [P[p] for _, p in BONES]], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(shape.bone_lengths(), lengths.shape), atol=1e-9)


@pytest.fixture(scope="module")
def studio_views():
    rig = studio_rig(SIZE)
    return trace_studio(rig, Light())


def _silhouettes(views, pose, shape):
    prims = dress(pose, shape)
    image = np.zeros((SIZE[1], SIZE[0], 3), np.float32)
    label = np.zeros((SIZE[1], SIZE[0]), np.uint8)
    masks = []
    for view in views:
        render_body(view, prims.capsules, prims.capsule_albedo, prims.capsule_part, prims.ellipsoids,
                    prims.ellipsoid_albedo, prims.ellipsoid_part, Light(), out_image=image, out_label=label)
        masks.append(label >= LABEL_CLOTHES)
    return np.array(masks)


def _extreme_frames(poses):
    """The frames where some point reaches furthest along an axis (the most likely to leave a camera's view)."""
    frames = set()
    for axis in range(3):
        frames |= {int(np.argmax(poses[..., axis].max(axis=1))), int(np.argmin(poses[..., axis].min(axis=1)))}
    return sorted(frames)


@pytest.mark.parametrize("name", [*BODIES, *EXTREMES])
def test_every_body_is_seen_whole_by_the_four_cameras(name, studio_views):
    """At 160x120 the silhouette keeps off every image border: in the init pose (arms spread) and at the extremes of the
    built-in motions."""
    shape = BODIES[name] if name in BODIES else build_body(EXTREMES[name])
    fps = 30.0
    poses, _ = motions.with_init(motions.procedural_motion("mix", fps, 270, shape), fps, shape)
    for f in [0, *_extreme_frames(poses)]:
        masks = _silhouettes(studio_views, poses[f], shape)
        for c, mask in enumerate(masks):
            assert mask.sum() > 200, (name, f, c)
            border = mask[0].any() or mask[-1].any() or mask[:, 0].any() or mask[:, -1].any()
            assert not border, f"{name}: frame {f} touches the border of camera {c}"


# --- the truth's convention -----------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def body_takes(tmp_path_factory):
    """One tiny rendered take per standard body: the init pose and a few frames of waving."""
    root = tmp_path_factory.mktemp("bodies")
    return {name: read_truth(make_take(root / name, TakeSettings(
        motion="wave", size=SIZE, fps=10.0, frames=2, init_seconds=0.1, background_frames=1, body=name)) / "truth.npz")
        for name in BODIES}


@pytest.mark.parametrize("name", BODIES)
def test_truth_joints_follow_the_documented_convention(name, body_takes):
    truth = body_takes[name]
    stored = json.loads(str(truth["body_shape"]))
    shape = BodyShape(**{k: tuple(v) if isinstance(v, list) else v for k, v in stored.items()})
    assert shape == BODIES[name]
    assert json.loads(str(truth["settings"]))["body"] == name
    j = {n: truth.joints[:, i] for i, n in enumerate(POINT_NAMES[:15])}
    caps, ells = truth["capsules"], truth["ellipsoids"]
    # the head is the head ellipsoid's centre (and the head part's centre)
    np.testing.assert_array_equal(j["head"], ells[:, 2, 0:3])
    np.testing.assert_array_equal(j["head"], truth["part_centres"][:, PART_NAMES.index("head")])
    # hips, knees, ankles (and shoulders, elbows, wrists) are the limb capsules' ends: joint centres
    for side, first in (("l", 1), ("r", 7)):
        for k, (a, b) in enumerate((("shoulder", "elbow"), ("elbow", "wrist"))):
            np.testing.assert_array_equal(caps[:, first + k, 0:3], j[f"{side}_{a}"])
            np.testing.assert_array_equal(caps[:, first + k, 3:6], j[f"{side}_{b}"])
        for k, (a, b) in enumerate((("hip", "knee"), ("knee", "ankle"))):
            np.testing.assert_array_equal(caps[:, first + 3 + k, 0:3], j[f"{side}_{a}"])
            np.testing.assert_array_equal(caps[:, first + 3 + k, 3:6], j[f"{side}_{b}"])
    # the pelvis is the mid-hip, on the torso's axis: the trunk's base straight above it, the neck base above that
    mid_hip = 0.5 * (j["l_hip"] + j["r_hip"])
    np.testing.assert_allclose(j["pelvis"], mid_hip, atol=1e-12)
    base = truth["points"][:, P["trunk_base"]]
    axis = (j["neck"] - base) / np.linalg.norm(j["neck"] - base, axis=-1, keepdims=True)
    np.testing.assert_allclose(base - j["pelvis"], shape.hip_drop * axis, atol=1e-12)
    assert [str(n) for n in truth["point_names"]] == list(POINT_NAMES)


# --- a clip's own body ------------------------------------------------------------------------------------------------

def _axes(x: float, y: float, z: float) -> str:
    return f"{x:g} {y:g} {z:g}"


def _write_clip(path, n_frames: int = 16) -> dict[str, tuple[float, float, float]]:
    """A small BVH in centimetres, y up, with a rigid torso: the names of the Mixamo/CMU scheme. Returns the offsets."""
    off = {"LeftUpLeg": (9.0, -8.0, 0.0), "LeftLeg": (0.0, -40.0, 0.0), "LeftFoot": (0.0, -39.0, 0.0),
           "LeftFoot_end": (0.0, -4.0, 12.0), "Neck": (0.0, 44.0, 0.0), "Head": (0.0, 9.0, 1.0),
           "Head_end": (0.0, 20.0, 0.0), "LeftArm": (16.0, -3.0, 0.0), "LeftForeArm": (27.0, 0.0, 0.0),
           "LeftHand": (24.0, 0.0, 0.0), "LeftHand_end": (16.0, 0.0, 0.0)}
    mirror = {k.replace("Left", "Right"): (-x, y, z) for k, (x, y, z) in off.items() if k.startswith("Left")}
    off.update(mirror)
    rot = "CHANNELS 3 Zrotation Xrotation Yrotation"

    def chain(names, indent):
        name, rest = names[0], names[1:]
        pad = " " * indent
        end = f"{pad} End Site\n{pad} {{\n{pad}  OFFSET {_axes(*off[name + '_end'])}\n{pad} }}\n" if not rest else ""
        inner = chain(rest, indent + 1) if rest else end
        return f"{pad}JOINT {name}\n{pad}{{\n{pad} OFFSET {_axes(*off[name])}\n{pad} {rot}\n{inner}{pad}}}\n"

    hierarchy = ("HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 6 Xposition Yposition Zposition Zrotation "
                 "Xrotation Yrotation\n" + chain(["LeftUpLeg", "LeftLeg", "LeftFoot"], 1)
                 + chain(["RightUpLeg", "RightLeg", "RightFoot"], 1)
                 + " JOINT Neck\n {\n  OFFSET 0 44 0\n  " + rot + "\n" + chain(["Head"], 2)
                 + chain(["LeftArm", "LeftForeArm", "LeftHand"], 2)
                 + chain(["RightArm", "RightForeArm", "RightHand"], 2)
                 + " }\n}\n")
    # joints in file order: Hips, 3 left leg, 3 right leg, Neck, Head, 3 left arm, 3 right arm; 3 rotations each
    rows = []
    for f in range(n_frames):
        t = f / n_frames
        values = [2.0 * t, 95.0, 1.5 * t, 0.0, 0.0, 10.0 * t]  # root: a step and a turn
        values += [0.0, -30.0 * t, 0.0, 0.0, 40.0 * t, 0.0, 0.0, 0.0, 0.0] + [0.0] * 9  # left leg bends
        values += [0.0, 0.0, 0.0] * 2  # neck, head: still (the head centre is no rigid bone of the clip)
        values += [40.0 * t, 0.0, 0.0, 0.0, 0.0, 30.0 * t, 0.0, 0.0, 0.0]  # left arm rises, its forearm turns
        values += [-40.0 * t, 0.0, 0.0] + [0.0] * 6
        rows.append(" ".join(f"{v:g}" for v in values))
    path.write_text(hierarchy + f"MOTION\nFrames: {n_frames}\nFrame Time: 0.1\n" + "\n".join(rows) + "\n")
    return off


def test_a_clip_drives_its_own_skeleton_without_retargeting(tmp_path):
    path = tmp_path / "own.bvh"
    off = _write_clip(path)
    length = {k: float(np.linalg.norm(v)) / 100.0 for k, v in off.items()}
    body = body_from_bvh(path, unit="cm")
    shape = body.shape
    expected = {"thigh": length["LeftLeg"], "shin": length["LeftFoot"], "foot": length["LeftFoot_end"],
                "upper_arm": length["LeftForeArm"], "forearm": length["LeftHand"], "hand": length["LeftHand_end"],
                "shoulder_half_width": length["LeftArm"],
                "neck_to_head": float(np.linalg.norm(np.add(off["Head"], 0.5 * np.array(off["Head_end"])))) / 100.0}
    for name, value in expected.items():
        assert getattr(shape, name) == pytest.approx(value, abs=1e-9), name
    # the hip joints keep their place (0.18 m apart); the pelvis sits above them as on every body
    hip_lateral = 1.0 / np.sqrt(1.04)
    assert shape.hip_half_width * hip_lateral == pytest.approx(0.09, abs=1e-9)
    assert shape.torso == pytest.approx(0.44 + 0.08 - shape.hip_drop, abs=1e-9)

    fps = 10.0  # the clip's own rate: frames land on the clip's, and the 1 s blend ends at frame 10 of 16
    truth = read_truth(make_take(tmp_path / "take", TakeSettings(
        motion=str(path), body="clip", bvh_unit="cm", size=SIZE, fps=fps, init_seconds=0.1, background_frames=1))
        / "truth.npz")
    stored = json.loads(str(truth["body_shape"]))
    assert stored == json.loads(json.dumps(asdict(shape)))
    # after the blend the take's joints are the clip's own, up to the turn and shift that face it to the cameras
    clip = bvh_io.read_bvh(path)
    world = bvh_io.world_positions(clip, unit="cm")
    names = {"l_hip": "LeftUpLeg", "l_knee": "LeftLeg", "l_ankle": "LeftFoot", "r_hip": "RightUpLeg",
             "r_knee": "RightLeg", "r_ankle": "RightFoot", "neck": "Neck", "l_shoulder": "LeftArm",
             "l_elbow": "LeftForeArm", "l_wrist": "LeftHand", "r_shoulder": "RightArm", "r_elbow": "RightForeArm",
             "r_wrist": "RightHand"}
    src = np.stack([world[:, clip.names.index(n)] for n in names.values()], axis=1)
    head = clip.names.index("Head")
    head_end = next(j for j in range(len(clip.names)) if clip.parents[j] == head and clip.is_end_site[j])
    src = np.concatenate([src, 0.5 * (world[:, head] + world[:, head_end])[:, None]], axis=1)
    ours = truth.joints[:, [P[n] for n in names] + [P["head"]]]
    n_init = truth.init_frames
    blend = round(fps)
    for f in range(blend, len(src)):
        d_src = np.linalg.norm(src[f][:, None] - src[f][None], axis=-1)
        d_ours = np.linalg.norm(ours[n_init + f][:, None] - ours[n_init + f][None], axis=-1)
        np.testing.assert_allclose(d_ours, d_src, atol=1e-6, err_msg=f"frame {f}")
    caps = truth["capsules"]
    lowest = np.minimum(caps[..., 2], caps[..., 5]) - caps[..., 6]
    assert abs(lowest.min() - motions.FLOOR_CLEARANCE) < 1e-9  # the feet on the floor


def test_the_clip_body_of_a_shared_clip_uses_the_same_head_and_joints_as_retargeting():
    from conftest import shared_clip

    path = shared_clip("jumping_jacks.bvh")
    body = body_from_bvh(path)
    points, _ = motions.bvh_points(path)
    thigh = np.median(np.linalg.norm(points[:, P["l_knee"]] - points[:, P["l_hip"]], axis=-1))
    assert body.shape.thigh == pytest.approx(0.5 * (thigh + np.median(
        np.linalg.norm(points[:, P["r_knee"]] - points[:, P["r_hip"]], axis=-1))))
    head = np.median(np.linalg.norm(points[:, P["head"]] - points[:, P["neck"]], axis=-1))
    assert body.shape.neck_to_head == pytest.approx(head)
    assert 1.4 < body_height(body.shape, body.torso_bones) < 1.9
