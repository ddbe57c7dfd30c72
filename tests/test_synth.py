"""The synthetic studio: truth consistent with the pictures, determinism, motions, and the renderer against a reference."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import shared_clip

from vhcap import JOINT_NAMES, PART_NAMES
from vhcap.calib import Camera
from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.synth import motions
from vhcap.synth.body import (
    BONES,
    BodyShape,
    P,
    directions_of,
    dress,
    inside_body,
    sole_height,
    torso_frame,
)
from vhcap.synth.render import (
    LABEL_CLOTHES,
    LABEL_SKIN0,
    Light,
    render_body,
    trace_room,
)
from vhcap.synth.studio import TakeSettings, make_take, studio_albedo

FEATURES = [JOINT_NAMES.index(n) for n in ("head", "l_wrist", "r_wrist", "l_ankle", "r_ankle")]
SHAPE = BodyShape()


def _features_inside(take: Take) -> tuple[int, int]:
    truth = take.truth
    w, h = truth.image_size
    masks = truth.silhouettes()
    inside = total = 0
    for c, cam in enumerate(take.rig.cameras):
        uv = np.round(cam.project(truth.joints[:, FEATURES])).astype(int)
        ok = (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
        f = np.broadcast_to(np.arange(truth.n_frames)[:, None], ok.shape)[ok]
        inside += int(masks[f, c, uv[..., 1][ok], uv[..., 0][ok]].sum())
        total += int(ok.sum())
    return inside, total


def test_tiny_take_layout(tiny_take):
    take = Take(tiny_take)
    truth = take.truth
    assert take.rig.names == ("cam_0", "cam_1", "cam_2", "cam_3")
    assert truth.camera_names == take.rig.names
    assert truth.image_size == (160, 120)
    assert truth.init_frames == 10 and truth.n_frames == 16
    for cam in take.rig.names:
        frames = read_video(take.video_path(cam))
        assert frames.shape == (truth.n_frames, 120, 160, 3)
        assert len(read_video(take.background_path(cam))) >= 30
    assert truth["part_centres"].shape == (truth.n_frames, len(PART_NAMES), 3)
    assert truth.part_masks().shape == (truth.n_frames, 4, 5, 120, 160)


def test_truth_joints_reproject_inside_silhouettes(tiny_take):
    inside, total = _features_inside(Take(tiny_take))
    assert total == 16 * 4 * 5  # the whole person is in view of every camera
    assert inside == total


def test_truth_joints_inside_silhouettes_on_a_bvh_take(take_factory):
    take = Take(take_factory(motion=str(shared_clip("jumping_jacks.bvh")), frames=45, background_frames=30))
    inside, total = _features_inside(take)
    assert total > 0.95 * take.truth.n_frames * 4 * 5
    assert inside == total


def test_points_inside_the_body_project_into_the_silhouette(tiny_take):
    take = Take(tiny_take)
    truth = take.truth
    rng = np.random.default_rng(1)
    f = 12
    pts = rng.uniform([-1, -1, 0], [1, 1, 2], size=(200_000, 3))
    inner = pts[inside_body(truth["capsules"][f], truth["ellipsoids"][f], pts)]
    assert len(inner) > 500
    masks = truth.silhouettes(f)
    w, h = truth.image_size
    for c, cam in enumerate(take.rig.cameras):
        uv = np.round(cam.project(inner)).astype(int)
        # a point inside the body lies on a ray that hits the body, but that ray need not be a pixel centre's
        assert masks[c, uv[:, 1], uv[:, 0]].mean() > 0.97


def test_inside_body_exact_on_a_capsule_and_an_ellipsoid():
    capsule = np.array([[0.0, 0, 0, 1, 0, 0, 0.1]])
    ellipsoid = np.array([[0.0, 2, 0, *np.eye(3).ravel(), 0.3, 0.2, 0.1]])
    pts = np.array([[0.5, 0.099, 0], [0.5, 0.101, 0], [1.09, 0, 0], [1.11, 0, 0],
                    [0.29, 2, 0], [0.31, 2, 0], [0, 2.19, 0], [0, 2, 0.11]])
    got = inside_body(capsule, ellipsoid, pts)
    assert got.tolist() == [True, False, True, False, True, False, True, False]


def test_same_seed_same_take_other_seed_other_noise(tmp_path):
    settings = TakeSettings(motion="step", size=(96, 72), fps=10.0, frames=2, background_frames=3, seed=5,
                            init_seconds=0.1)
    a, b = make_take(tmp_path / "a", settings), make_take(tmp_path / "b", settings)
    for rel in ("videos/cam_0.avi", "videos/cam_3.avi", "background/cam_2.avi", "rig.toml"):
        assert (a / rel).read_bytes() == (b / rel).read_bytes(), rel
    ta, tb = Take(a).truth, Take(b).truth
    for key in ("joints", "silhouettes", "part_masks", "shadows", "capsules"):
        np.testing.assert_array_equal(ta[key], tb[key])
    from dataclasses import replace

    c = make_take(tmp_path / "c", replace(settings, seed=6))
    np.testing.assert_array_equal(Take(c).truth["silhouettes"], ta["silhouettes"])
    assert not np.array_equal(read_video(a / "videos/cam_0.avi"), read_video(c / "videos/cam_0.avi"))


def test_cast_shadow_is_much_darker_with_the_same_hue(tiny_take):
    take = Take(tiny_take)
    truth = take.truth
    shadows = truth.shadows()
    assert shadows.sum() > 200  # the lamp does cast a visible shadow
    ratios, angles = [], []
    for c, cam in enumerate(take.rig.names):
        background = read_video(take.background_path(cam)).astype(float).mean(axis=0)
        frames = read_video(take.video_path(cam)).astype(float)
        for f in range(truth.n_frames):
            sel = shadows[f, c]
            if sel.sum() < 5:
                continue
            pix, bg = frames[f][sel], background[sel]
            bright = bg.sum(axis=1) > 150  # skip the black board squares, where there is nothing to darken
            pix, bg = pix[bright], bg[bright]
            ratios.append(np.median(pix.sum(axis=1) / bg.sum(axis=1)))
            cos = np.sum(pix * bg, axis=1) / (np.linalg.norm(pix, axis=1) * np.linalg.norm(bg, axis=1))
            angles.append(np.degrees(np.median(np.arccos(np.clip(cos, -1, 1)))))
    assert ratios, "no shadow pixels seen"
    assert 0.25 < np.median(ratios) < 0.6  # much darker...
    assert np.median(angles) < 6.0  # ...nearly the same hue


def test_skin_parts_are_skin_and_inside_the_silhouette(tiny_take):
    truth = Take(tiny_take).truth
    parts, sil = truth.part_masks(), truth.silhouettes()
    assert not np.any(parts.any(axis=2) & ~sil)
    # in the init pose all five parts are visible in both front cameras
    for c in (0, 1):
        assert np.all(parts[: truth.init_frames, c].sum(axis=(2, 3)) > 3)


def test_init_pose_is_methods_init_pose():
    pose = motions.init_pose(SHAPE)
    j = {n: pose[i] for n, i in P.items()}
    for side in "lr":
        assert abs(j[f"{side}_wrist"][2] - j[f"{side}_shoulder"][2]) < 0.01  # arms horizontal
        assert abs(j[f"{side}_wrist"][1] - j[f"{side}_shoulder"][1]) < 0.01  # spread sideways, not forward
    assert j["l_wrist"][0] > 0.6 and j["r_wrist"][0] < -0.6  # the person's left is +x: facing the front cameras
    assert abs(j["l_ankle"][0] - j["r_ankle"][0]) < 0.3  # legs together
    assert j["l_toe"][1] < j["l_ankle"][1]  # toes point at the front cameras (-y)
    assert abs(sole_height(pose, SHAPE) - motions.FLOOR_CLEARANCE) < 1e-9
    height = j["head"][2] + SHAPE.head_radii[2]
    assert 1.6 < height < 1.9


@pytest.mark.parametrize("name", motions.BUILTIN_MOTIONS)
def test_builtin_motions_keep_bones_feet_and_smoothness(name):
    fps = 30.0
    poses, n_init = motions.with_init(motions.procedural_motion(name, fps, 150, SHAPE), fps, SHAPE)
    lengths = np.linalg.norm(poses[:, [c for c, _ in _bones()]] - poses[:, [p for _, p in _bones()]], axis=-1)
    np.testing.assert_allclose(lengths, np.broadcast_to(SHAPE.bone_lengths(), lengths.shape), atol=1e-9)
    assert np.all(sole_height(poses, SHAPE) > motions.FLOOR_CLEARANCE - 1e-9)
    assert np.all(np.abs(sole_height(poses, SHAPE)[n_init:] - motions.FLOOR_CLEARANCE) < 0.02)  # standing, not flying
    step = np.linalg.norm(np.diff(poses, axis=0), axis=-1).max()
    assert step < 0.12  # metres per frame at 30 fps: no jumps, including into and out of the init blend
    np.testing.assert_array_equal(poses[:n_init], np.repeat(poses[:1], n_init, axis=0))


def _bones():
    return [(P[c], P[p]) for c, p in BONES]


def test_bent_elbows_leave_the_shoulder_plane():
    """The fitter's layer 2 needs elbows that bend out of the plane of the arm (METHOD.md step 9)."""
    poses = motions.procedural_motion("wave", 30.0, 90, SHAPE)
    d = directions_of(poses)
    upper, fore = d[:, [i for i, (c, _) in enumerate(BONES) if c == "l_elbow"][0]], d[:, [
        i for i, (c, _) in enumerate(BONES) if c == "l_wrist"][0]]
    bend = np.degrees(np.arccos(np.clip(np.sum(upper * fore, axis=1), -1, 1)))
    assert bend.max() > 60
    forward_reach = poses[:, P["l_wrist"], 1] - poses[:, P["l_shoulder"], 1]
    assert forward_reach.min() < -0.15  # the hand comes forward (-y), out of the frontal plane


def test_bvh_clips_retarget_facing_the_cameras_on_the_floor():
    for clip in ("jumping_jacks.bvh", "131_01.bvh"):
        poses = motions.motion_from_bvh(shared_clip(clip), 30.0, SHAPE)
        assert len(poses) > 50
        assert np.median(poses[:, P["l_hip"], 0] - poses[:, P["r_hip"], 0]) > 0.1, clip  # left on +x: facing -y
        assert abs(sole_height(poses, SHAPE).min() - motions.FLOOR_CLEARANCE) < 1e-9
        pelvis = poses[:, P["pelvis"]]
        assert np.all(np.abs(pelvis[:, :2]) <= 0.71), clip  # inside the capture volume
        lengths = np.linalg.norm(poses[:, [c for c, _ in _bones()]] - poses[:, [p for _, p in _bones()]], axis=-1)
        np.testing.assert_allclose(lengths, np.broadcast_to(SHAPE.bone_lengths(), lengths.shape), atol=1e-9)
        # the torso is rigid through the init blend and the clip: shoulders and hips fixed in the torso's frame
        blended, _ = motions.with_init(poses, 30.0, SHAPE)
        world_from_torso = torso_frame(blended)
        for joint, base in (("l_shoulder", "neck"), ("r_hip", "pelvis")):
            offset = np.einsum("fij,fi->fj", world_from_torso, blended[:, P[joint]] - blended[:, P[base]])
            np.testing.assert_allclose(offset, np.broadcast_to(offset[0], offset.shape), atol=1e-6, err_msg=clip)


def test_bvh_without_the_needed_joints_is_refused(tmp_path):
    path = tmp_path / "arm.bvh"
    path.write_text(
        "HIERARCHY\nROOT Hips\n{\n OFFSET 0 0 0\n CHANNELS 3 Xposition Yposition Zposition\n"
        " JOINT Spine\n {\n  OFFSET 0 1 0\n  CHANNELS 3 Zrotation Xrotation Yrotation\n"
        "  End Site\n  {\n   OFFSET 0 1 0\n  }\n }\n}\nMOTION\nFrames: 1\nFrame Time: 0.1\n0 0 0 0 0 0\n"
    )
    with pytest.raises(ValueError, match=r"arm\.bvh: cannot map the skeleton onto the body: no joint found for head"):
        motions.motion_from_bvh(path, 30.0, SHAPE)


# --- the renderer against a slow reference ----------------------------------------------------------------------------

def _sdf(capsules, ellipsoids, p):
    """Distance-like field of the body (exact for capsules; a bound for ellipsoids)."""
    best = np.inf
    for c in capsules:
        a, b, r = c[0:3], c[3:6], c[6]
        t = np.clip(np.dot(p - a, b - a) / np.dot(b - a, b - a), 0, 1)
        best = min(best, np.linalg.norm(p - (a + t * (b - a))) - r)
    for e in ellipsoids:
        local = e[3:12].reshape(3, 3).T @ (p - e[0:3])
        k = np.linalg.norm(local / e[12:15])
        best = min(best, (k - 1.0) * e[12:15].min())
    return best


def test_render_labels_match_a_sphere_tracing_reference():
    cam = Camera.look_at("ref", (48, 36), fov_deg=25.0, eye=(0.3, -4.0, 1.5), target=(0.0, 0.0, 1.1),
                         distortions=(-0.08, 0.01, 0.0, 0.0, 0.0))
    light = Light()
    view = trace_room(cam, (4.5, 4.5), 3.2, studio_albedo, light)
    pose = motions.procedural_motion("wave", 30.0, 30, SHAPE)[20]
    prims = dress(pose, SHAPE)
    image, label = np.zeros((36, 48, 3), np.float32), np.zeros((36, 48), np.uint8)
    render_body(view, prims.capsules, prims.capsule_albedo, prims.capsule_part, prims.ellipsoids,
                prims.ellipsoid_albedo, prims.ellipsoid_part, light, out_image=image, out_label=label)
    origin = cam.centre_in_world
    rays = view.rays_in_world[:, :, 0].astype(np.float64)
    ref_body = np.zeros((36, 48), bool)
    ref_part = np.full((36, 48), -1)
    for v in range(36):
        for u in range(48):
            t = 0.0
            for _ in range(200):
                p = origin + t * rays[v, u]
                d = _sdf(prims.capsules, prims.ellipsoids, p)
                if d < 1e-4:
                    ref_body[v, u] = True
                    kinds = [(np.linalg.norm(p - (c[0:3] + np.clip(np.dot(p - c[0:3], c[3:6] - c[0:3]) / np.dot(
                        c[3:6] - c[0:3], c[3:6] - c[0:3]), 0, 1) * (c[3:6] - c[0:3]))) - c[6], k)
                        for c, k in zip(prims.capsules, prims.capsule_part)]
                    kinds += [((np.linalg.norm((e[3:12].reshape(3, 3).T @ (p - e[0:3])) / e[12:15]) - 1) * 0.1, k)
                              for e, k in zip(prims.ellipsoids, prims.ellipsoid_part)]
                    ref_part[v, u] = min(kinds)[1]
                    break
                t += d
                if t > 10:
                    break
    got_body = label >= LABEL_CLOTHES
    assert ref_body.sum() > 150
    assert np.mean(got_body == ref_body) > 0.995  # sphere tracing can graze past an outline pixel
    both = got_body & ref_body
    got_part = np.where(label >= LABEL_SKIN0, label.astype(int) - LABEL_SKIN0, -1)
    assert np.mean(got_part[both] == ref_part[both]) > 0.97
    # shading: lit body pixels are brighter than ambient-only, yet the person is not overexposed
    assert image[got_body].max() > light.ambient and image[got_body].max() < 0.97
