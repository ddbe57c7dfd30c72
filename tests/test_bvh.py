"""Tests for vhcap.formats.bvh: parsing, errors, forward kinematics, unit/up guesses, world conversion, writing."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from vhcap.formats.bvh import (
    UNITS,
    Bvh,
    BvhError,
    detect_units,
    detect_up_axis,
    format_bvh,
    forward_kinematics,
    parse_bvh,
    read_bvh,
    to_world_matrix,
    world_positions,
    write_bvh,
)

# The shared data folder sits beside the checkout (../shared); tests that need it skip, saying so, when it is absent.
SHARED_BVH = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "bvh"
CLIPS = {"jumping_jacks.bvh": (125, 30.0), "131_01.bvh": (994, 120.0)}


def shared_clip(name: str) -> Path:
    path = SHARED_BVH / name
    if not path.is_file():
        pytest.skip(f"shared clip {path} not found (the ../shared data folder is not beside this checkout)")
    return path


# Line numbers matter: the error tests below name them. Line 19 is frame 0, line 20 frame 1.
TINY = """HIERARCHY
ROOT Hips
{
\tOFFSET 0 0 0
\tCHANNELS 6 Xposition Yposition Zposition Zrotation Xrotation Yrotation
\tJOINT Knee
\t{
\t\tOFFSET 0 -1 0
\t\tCHANNELS 3 Zrotation Xrotation Yrotation
\t\tEnd Site
\t\t{
\t\t\tOFFSET 0 -1 0
\t\t}
\t}
}
MOTION
Frames: 2
Frame Time: .5
0 1 2 3 4 5 6 7 8
1 2 3 4 5 6 7 8 9
"""


def chain_bvh(root_channels: str, motion_row: str, child_offset: str = "1 0 0", child_channels: str = "") -> str:
    """A root at the origin with one child joint and an End Site one unit along x beyond it."""
    n_root = len(root_channels.split())
    child = f"CHANNELS {len(child_channels.split())} {child_channels}" if child_channels else "CHANNELS 0"
    return (f"HIERARCHY\nROOT A\n{{\nOFFSET 0 0 0\nCHANNELS {n_root} {root_channels}\nJOINT B\n{{\n"
            f"OFFSET {child_offset}\n{child}\nEnd Site\n{{\nOFFSET 1 0 0\n}}\n}}\n}}\n"
            f"MOTION\nFrames: 1\nFrame Time: 0.1\n{motion_row}\n")


# A T-pose humanoid in metres, Y-up, facing +z, its left on +x: (name, parent, offset, rotation channel order).
# Its arm span (1.8 m) exceeds its height (1.64 m), so "longest extent is up" would get it wrong.
_HUMANOID = [
    ("Hips", None, (0, 0.95, 0), "ZXY"),
    ("LeftUpLeg", "Hips", (0.09, -0.05, 0), "ZXY"), ("LeftLeg", "LeftUpLeg", (0, -0.43, 0), "ZXY"),
    ("LeftFoot", "LeftLeg", (0, -0.42, 0), "ZXY"), ("LeftToe", "LeftFoot", (0, -0.05, 0.12), "ZXY"),
    ("LeftToe_end", "LeftToe", (0, 0, 0.05), ""),
    ("RightUpLeg", "Hips", (-0.09, -0.05, 0), "ZXY"), ("RightLeg", "RightUpLeg", (0, -0.43, 0), "ZXY"),
    ("RightFoot", "RightLeg", (0, -0.42, 0), "ZXY"), ("RightToe", "RightFoot", (0, -0.05, 0.12), "ZXY"),
    ("RightToe_end", "RightToe", (0, 0, 0.05), ""),
    ("Spine", "Hips", (0, 0.1, 0), "ZYX"), ("Chest", "Spine", (0, 0.25, 0), "ZYX"),
    ("Neck", "Chest", (0, 0.12, 0), "ZYX"), ("Head", "Neck", (0, 0.1, 0), "ZYX"),
    ("Head_end", "Head", (0, 0.12, 0), ""),
    ("LeftArm", "Chest", (0.18, 0.05, 0), "XYZ"), ("LeftForeArm", "LeftArm", (0.28, 0, 0), "XYZ"),
    ("LeftHand", "LeftForeArm", (0.26, 0, 0), "XYZ"), ("LeftHand_end", "LeftHand", (0.18, 0, 0), ""),
    ("RightArm", "Chest", (-0.18, 0.05, 0), "XYZ"), ("RightForeArm", "RightArm", (-0.28, 0, 0), "XYZ"),
    ("RightHand", "RightForeArm", (-0.26, 0, 0), "XYZ"), ("RightHand_end", "RightHand", (-0.18, 0, 0), ""),
]


def humanoid(*, scale: float = 1.0, up: str = "y", floor_root: bool = False, n_frames: int = 1,
             seed: int | None = None) -> Bvh:
    """The humanoid in file units of ``scale`` metres, with its up axis turned to the file axis ``up``.

    Motion is the rest pose, or random angles and root positions if ``seed`` is given. ``floor_root`` hangs
    the skeleton below an extra root joint on the floor, as some exporters do.
    """
    joints = list(_HUMANOID)
    if floor_root:
        joints = [("Root", None, (0, 0, 0), "ZXY")] + [(n, p or "Root", o, c) for n, p, o, c in joints]
    names = tuple(n for n, *_ in joints)
    file_from_yup = to_world_matrix(up).T @ to_world_matrix("y")  # y -> z -> up, a proper rotation
    offsets = np.array([o for _, _, o, _ in joints], dtype=float) @ file_from_yup.T / scale
    channels = []
    for j, (_, _, _, order) in enumerate(joints):
        rot = tuple(f"{axis}rotation" for axis in order)
        channels.append(("Xposition", "Yposition", "Zposition") + rot if j == 0 else rot)
    n_channels = sum(len(c) for c in channels)
    rng = np.random.default_rng(seed)
    motion = np.zeros((n_frames, n_channels)) if seed is None else rng.uniform(-180, 180, (n_frames, n_channels))
    return Bvh(names=names, parents=np.array([-1 if p is None else names.index(p) for _, p, _, _ in joints]),
               offsets=offsets, channels=tuple(channels), is_end_site=np.array([not c for *_, c in joints]),
               frame_time=1 / 30, motion=motion)


# ------------------------------------------------------------------------------------------------------ real clips


@pytest.mark.parametrize("name", CLIPS)
def test_shared_clip_parses_with_expected_frames_fps_units_and_axes(name: str) -> None:
    bvh = read_bvh(shared_clip(name))
    n_frames, fps = CLIPS[name]
    assert bvh.n_frames == n_frames
    assert bvh.fps == pytest.approx(fps, rel=1e-3)  # the files round the frame time (.03333, .0083333)
    assert bvh.motion.shape == (n_frames, sum(len(c) for c in bvh.channels))
    assert detect_units(bvh)[1] == "cmu"
    assert detect_up_axis(bvh).tolist() == [0.0, 1.0, 0.0]
    # Both channel orders of the CMU conversions are present and kept as written.
    assert bvh.channels[bvh.index("LeftKnee")] == ("Zrotation", "Yrotation", "Xrotation")
    assert bvh.channels[bvh.index("LeftElbow")] == ("Zrotation", "Xrotation", "Yrotation")
    assert "Head_end" in bvh.names and bvh.is_end_site[bvh.index("Head_end")]


@pytest.mark.parametrize("name", CLIPS)
def test_shared_clip_in_world_is_human_sized_and_z_up(name: str) -> None:
    bvh = read_bvh(shared_clip(name))
    world = world_positions(bvh, frames=[0])[0]
    z = world[:, 2]
    at = {n: world[bvh.index(n)] for n in ("Hips", "Head_end", "LeftHip", "RightHip", "LeftKnee", "LeftAnkle",
                                            "RightAnkle", "LeftToe", "LeftShoulder", "LeftElbow")}
    assert 1.4 <= at["Head_end"][2] - z.min() <= 2.0  # CMU subjects measure 1.43 m (131) and 1.48 m here
    assert 0.3 <= np.linalg.norm(at["LeftHip"] - at["LeftKnee"]) <= 0.55
    assert 0.2 <= np.linalg.norm(at["LeftShoulder"] - at["LeftElbow"]) <= 0.4
    floor = z.min()
    assert at["Head_end"][2] - at["Hips"][2] > 0.35  # z is up: head well above the pelvis ...
    assert at["Hips"][2] - floor > 0.7  # ... the pelvis at leg height above the floor ...
    assert max(at["LeftAnkle"][2], at["RightAnkle"][2]) - floor < 0.2  # ... and the ankles near it
    # Handedness: (left - right) x up points forward (where the toes point) in both files alike.
    handed = np.cross(at["LeftHip"] - at["RightHip"], at["Head_end"] - at["Hips"]) @ (at["LeftToe"] - at["LeftAnkle"])
    assert handed > 0


@pytest.mark.parametrize("name", CLIPS)
def test_shared_clip_fk_matches_scipy_euler_reference(name: str) -> None:
    bvh = read_bvh(shared_clip(name))
    frames = [0, bvh.n_frames // 2, bvh.n_frames - 1]
    positions, rotations = forward_kinematics(bvh, frames=frames)
    for k, f in enumerate(frames):
        for j in range(bvh.n_joints):
            local = np.eye(3)
            rot = [c[0] for c in bvh.channels[j] if c.endswith("rotation")]
            if rot:
                values = bvh.motion[f, bvh.channel_columns(j)][[c.endswith("rotation") for c in bvh.channels[j]]]
                local = Rotation.from_euler("".join(rot), values, degrees=True).as_matrix()  # upper case: intrinsic
            translation = bvh.offsets[j].copy()
            for name_, value in zip(bvh.channels[j], bvh.motion[f, bvh.channel_columns(j)]):
                if name_.endswith("position"):
                    translation["XYZ".index(name_[0])] += value
            parent = bvh.parents[j]
            if parent < 0:
                expected_r, expected_p = local, translation
            else:
                expected_r = rotations[k, parent] @ local
                expected_p = positions[k, parent] + rotations[k, parent] @ translation
            np.testing.assert_allclose(rotations[k, j], expected_r, atol=1e-12)
            np.testing.assert_allclose(positions[k, j], expected_p, atol=1e-9)


@pytest.mark.parametrize("name", CLIPS)
def test_shared_clip_round_trips(tmp_path: Path, name: str) -> None:
    bvh = read_bvh(shared_clip(name))
    write_bvh(tmp_path / name, bvh)
    assert_same(read_bvh(tmp_path / name), bvh)


# --------------------------------------------------------------------------------------------- forward kinematics


def test_fk_quarter_turn_about_z_moves_child_to_y() -> None:
    bvh = parse_bvh(chain_bvh("Zrotation Xrotation Yrotation", "90 0 0"))
    positions, rotations = forward_kinematics(bvh)
    assert bvh.names == ("A", "B", "B_end")
    np.testing.assert_allclose(positions[0, bvh.index("B")], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(positions[0, bvh.index("B_end")], [0, 2, 0], atol=1e-12)
    np.testing.assert_allclose(rotations[0, 2], rotations[0, 0], atol=1e-12)  # an End Site turns with its parent


def test_fk_channel_order_matters_as_written() -> None:
    # Rz(90) Rx(90) (0, 0, 1): Rx takes z to -y, then Rz takes -y to +x.
    zxy = parse_bvh(chain_bvh("Zrotation Xrotation Yrotation", "90 90 0", child_offset="0 0 1"))
    # Rx(90) Rz(90) (0, 0, 1): Rz leaves z alone, then Rx takes it to -y.
    xyz = parse_bvh(chain_bvh("Xrotation Yrotation Zrotation", "90 0 90", child_offset="0 0 1"))
    np.testing.assert_allclose(forward_kinematics(zxy)[0][0, 1], [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(forward_kinematics(xyz)[0][0, 1], [0, -1, 0], atol=1e-12)


def test_fk_root_position_adds_to_offset_and_parent_rotation_carries_children() -> None:
    text = chain_bvh("Xposition Yposition Zposition Yrotation", "10 20 30 90 90", child_channels="Zrotation")
    text = text.replace("OFFSET 0 0 0", "OFFSET 1 2 3", 1)
    positions, rotations = forward_kinematics(parse_bvh(text))
    # Root: offset + channels. B: Ry(90) (1, 0, 0) = (0, 0, -1). End: Ry(90) Rz(90) (1, 0, 0) = Ry(90) (0, 1, 0).
    np.testing.assert_allclose(positions[0], [[11, 22, 33], [11, 22, 32], [11, 23, 32]], atol=1e-12)
    expected = Rotation.from_euler("YZ", [90, 90], degrees=True).as_matrix()
    np.testing.assert_allclose(rotations[0, 1], expected, atol=1e-12)


@pytest.mark.parametrize("order", ["ZXY", "ZYX", "XYZ", "YXZ"])
def test_fk_matches_a_per_frame_loop_on_random_motion(order: str) -> None:
    channels = " ".join(f"{a}rotation" for a in order)
    text = chain_bvh(f"Xposition Yposition Zposition {channels}", "0 0 0 0 0 0 0 0 0",
                     child_offset="0.3 -1 0.2", child_channels=channels)
    rng = np.random.default_rng(7)
    motion = rng.uniform(-180, 180, (5, 9))
    base = parse_bvh(text)
    bvh = Bvh(names=base.names, parents=base.parents, offsets=base.offsets, channels=base.channels,
              is_end_site=base.is_end_site, frame_time=base.frame_time, motion=motion)
    positions, _ = forward_kinematics(bvh)
    for f in range(5):
        r_a = Rotation.from_euler(order, motion[f, 3:6], degrees=True).as_matrix()
        r_b = Rotation.from_euler(order, motion[f, 6:9], degrees=True).as_matrix()
        p_a = motion[f, :3]
        p_b = p_a + r_a @ [0.3, -1, 0.2]
        p_end = p_b + r_a @ r_b @ [1, 0, 0]
        np.testing.assert_allclose(positions[f], [p_a, p_b, p_end], atol=1e-12)


# -------------------------------------------------------------------------------------------- units, up, world


@pytest.mark.parametrize("unit", list(UNITS))
@pytest.mark.parametrize("up", ["y", "z", "-y", "x", "-z"])
@pytest.mark.parametrize("floor_root", [False, True])
def test_units_and_up_axis_are_detected_and_world_is_the_same(unit: str, up: str, floor_root: bool) -> None:
    bvh = humanoid(scale=UNITS[unit], up=up, floor_root=floor_root)
    truth = world_positions(humanoid(floor_root=floor_root), unit=1.0, up="y")
    expected_up = {"y": [0, 1, 0], "z": [0, 0, 1], "-y": [0, -1, 0], "x": [1, 0, 0], "-z": [0, 0, -1]}[up]
    assert detect_up_axis(bvh).tolist() == expected_up
    assert detect_units(bvh) == (UNITS[unit], unit)
    np.testing.assert_allclose(world_positions(bvh), truth, atol=1e-9)
    assert truth[0, :, 2].max() - truth[0, :, 2].min() == pytest.approx(1.64)


def test_to_world_matrix_is_a_proper_rotation_taking_up_to_z() -> None:
    for up in ("x", "-x", "y", "-y", "z", "-z"):
        world_from_file = to_world_matrix(up)
        np.testing.assert_allclose(world_from_file @ world_from_file.T, np.eye(3), atol=1e-15)
        assert np.linalg.det(world_from_file) == pytest.approx(1.0)
        sign, axis = (-1.0, up[1]) if up.startswith("-") else (1.0, up)
        np.testing.assert_allclose(world_from_file @ (sign * np.eye(3)["xyz".index(axis)]), [0, 0, 1], atol=1e-15)
    np.testing.assert_allclose(to_world_matrix("y") @ [1, 2, 3], [1, -3, 2])  # (x, y, z) -> (x, -z, y)


def test_unit_override_on_read_and_world(tmp_path: Path) -> None:
    path = tmp_path / "cm.bvh"
    write_bvh(path, humanoid(scale=0.01))
    guessed = world_positions(read_bvh(path))
    np.testing.assert_allclose(world_positions(read_bvh(path, unit="mm")), guessed / 10, atol=1e-12)
    np.testing.assert_allclose(world_positions(read_bvh(path), unit=0.001), guessed / 10, atol=1e-12)
    with pytest.raises(BvhError, match="unknown unit 'furlong'"):
        read_bvh(path, unit="furlong")


def test_up_axis_of_an_unbranched_chain_falls_back_to_y(caplog: pytest.LogCaptureFixture) -> None:
    bvh = parse_bvh(chain_bvh("Zrotation", "0", child_offset="0 0 5"))
    assert detect_up_axis(bvh).tolist() == [0.0, 1.0, 0.0]
    assert "assuming +y" in caplog.text


# --------------------------------------------------------------------------------------------------------- writing


def assert_same(actual: Bvh, expected: Bvh) -> None:
    assert actual.names == expected.names
    np.testing.assert_array_equal(actual.parents, expected.parents)
    np.testing.assert_array_equal(actual.is_end_site, expected.is_end_site)
    assert actual.channels == expected.channels
    np.testing.assert_allclose(actual.offsets, expected.offsets, atol=1e-6, rtol=0)
    np.testing.assert_allclose(actual.motion, expected.motion, atol=1e-6, rtol=0)
    assert actual.frame_time == expected.frame_time


@pytest.mark.parametrize("floor_root", [False, True])
def test_write_then_read_round_trips(tmp_path: Path, floor_root: bool) -> None:
    bvh = humanoid(floor_root=floor_root, n_frames=7, seed=3, scale=0.0254)
    path = tmp_path / "pose.bvh"
    write_bvh(path, bvh)
    assert_same(read_bvh(path), bvh)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["pose.bvh"]  # no temporary file left behind
    write_bvh(path, humanoid())  # replaces the file whole
    assert read_bvh(path).n_frames == 1


def test_format_bvh_of_tiny_parses_back_identically() -> None:
    bvh = parse_bvh(TINY)
    assert_same(parse_bvh(format_bvh(bvh)), bvh)


def test_bvh_record_rejects_inconsistent_fields() -> None:
    good = parse_bvh(TINY)
    fields = dict(names=good.names, parents=good.parents, offsets=good.offsets, channels=good.channels,
                  is_end_site=good.is_end_site, frame_time=good.frame_time, motion=good.motion)
    with pytest.raises(BvhError, match=re.escape("motion must have shape (F, 9), got (2, 8)")):
        Bvh(**{**fields, "motion": good.motion[:, :8]})
    with pytest.raises(BvhError, match="frame_time must be positive"):
        Bvh(**{**fields, "frame_time": 0.0})
    with pytest.raises(BvhError, match="parents must be -1"):
        Bvh(**{**fields, "parents": [-1, 2, 0]})


# ---------------------------------------------------------------------------------------------------- parse errors


def test_tiny_parses_and_tolerates_crlf_tabs_and_spacing() -> None:
    bvh = parse_bvh(TINY)
    assert bvh.names == ("Hips", "Knee", "Knee_end")
    assert bvh.parents.tolist() == [-1, 0, 1]
    assert bvh.frame_time == 0.5 and bvh.n_frames == 2
    messy = "\ufeff" + TINY.replace("\t", "  \t ").replace("\n", "  \r\n").replace("Frame Time: .5", "frame time:\t.5")
    messy = messy.replace("Zrotation", "ZROTATION").replace("OFFSET 0 -1 0", "offset   0\t-1   0 ") + "\r\n\r\n"
    assert_same(parse_bvh(messy), bvh)


def _drop_line(text: str, number: int) -> str:
    lines = text.split("\n")
    return "\n".join(lines[: number - 1] + lines[number:])


BAD = {
    "truncated": (_drop_line(TINY, 20), r"line 19: truncated: 'Frames: 2' \(line 17\) but the file ends after 1"),
    "wrong count": (TINY.replace("7 8 9", "7 8"), r"line 20: frame 1 has 8 values, expected 9"),
    "unknown channel": (TINY.replace("3 Zrotation Xrotation Yrotation", "3 Zrotation Wrotation Yrotation"),
                        r"line 9: unknown channel 'Wrotation' in 'Knee'"),
    "channel count": (TINY.replace("CHANNELS 3", "CHANNELS 4"), r"line 9: CHANNELS of 'Knee' says 4 but 3"),
    "repeated channel": (TINY.replace("3 Zrotation Xrotation Yrotation", "3 Zrotation Xrotation Xrotation"),
                         r"line 9: channel Xrotation repeated in 'Knee'"),
    "missing brace": (_drop_line(TINY, 14), r"line 15: expected '\}' closing 'Hips' \(opened at line 3\)"),
    "extra brace": (TINY.replace("}\nMOTION", "}\n}\nMOTION"), r"line 16: expected 'MOTION' after .* found '\}'"),
    "non-numeric": (TINY.replace("7 8 9", "7 x 9"), r"line 20: value 8 of frame 1 is not a number: 'x'"),
    "non-numeric offset": (TINY.replace("OFFSET 0 -1 0", "OFFSET 0 -1 zero", 1),
                           r"line 8: expected OFFSET z of 'Knee' \(a number\), found 'zero'"),
    "nan": (TINY.replace("7 8 9", "7 nan 9"), r"line 20: value 8 of frame 1 is not finite: 'nan'"),
    "inf offset": (TINY.replace("OFFSET 0 -1 0", "OFFSET 0 1e999 0", 1), r"line 8: expected a finite OFFSET y"),
    "huge frames": (TINY.replace("Frames: 2", "Frames: 999999999999"), r"line 20: truncated: 'Frames: 999999999999'"),
    "extra data": (TINY + "1 2 3 4 5 6 7 8 9\n", r"line 21: more data lines than 'Frames: 2'"),
    "zero frame time": (TINY.replace("Frame Time: .5", "Frame Time: 0"), r"line 18: expected a positive frame time"),
    "bad frames": (TINY.replace("Frames: 2", "Frames: two"), r"line 17: expected a frame count"),
    "no frame time": (TINY.replace("Frame Time: .5", "Time: .5"), r"line 18: expected 'Frame Time: <value>'"),
    "no hierarchy": (TINY.replace("HIERARCHY\n", ""), r"line 1: expected 'HIERARCHY', found 'ROOT'"),
    "no motion": (TINY.split("MOTION")[0], r"expected a 'MOTION' section"),
    "second root": (TINY.replace("}\nMOTION", "}\nROOT Other\n{\nOFFSET 0 0 0\n}\nMOTION"),
                    r"line 16: found a second ROOT"),
    "channels in end site": (TINY.replace("OFFSET 0 -1 0\n\t\t}", "OFFSET 0 -1 0\nCHANNELS 0\n\t\t}"),
                             r"line 13: expected OFFSET or '\}' in End Site of 'Knee', found 'CHANNELS'"),
    "empty": ("", r"line 1: expected 'HIERARCHY', found nothing"),
}


@pytest.mark.parametrize("case", BAD)
def test_bad_bvh_raises_bvh_error_naming_the_line(case: str) -> None:
    text, message = BAD[case]
    start = time.perf_counter()
    with pytest.raises(BvhError, match=r"^bad\.bvh, " + message if message.startswith("line") else message):
        parse_bvh(text, source="bad.bvh")
    assert time.perf_counter() - start < 1.0  # "huge frames" must fail on the count, not by allocating


def test_read_bvh_rejects_non_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin.bvh"
    path.write_bytes(TINY.replace("Knee", "Kn\xe9e").encode("latin-1"))
    with pytest.raises(BvhError, match=r"latin\.bvh, line 6: not UTF-8"):
        read_bvh(path)


# Any cut that keeps the start of the last value still parses (the value just gets shorter).
_LAST_VALUE_START = TINY.rstrip().rfind(" ") + 1


@settings(max_examples=200, deadline=2000)
@given(st.integers(0, len(TINY)))
def test_truncations_raise_bvh_error_or_keep_every_frame(cut: int) -> None:
    try:
        bvh = parse_bvh(TINY[:cut])
    except BvhError:
        assert cut <= _LAST_VALUE_START
    else:
        assert cut > _LAST_VALUE_START and bvh.n_frames == 2


@settings(max_examples=200, deadline=2000)
@given(st.binary(max_size=400))
def test_random_bytes_raise_bvh_error(garbage: bytes) -> None:
    with pytest.raises(BvhError):
        parse_bvh(garbage.decode("latin-1"))


_TOKENS = TINY.split() + ["{", "}", "ROOT", "End", "nan", "1e999", "-3", "999999999999", "Frames:", "\n", "\n"]


@settings(max_examples=200, deadline=2000)
@given(st.lists(st.sampled_from(_TOKENS), max_size=60), st.integers(0, len(TINY)))
def test_token_soup_spliced_into_a_valid_file_never_escapes_as_another_error(tokens: list[str], at: int) -> None:
    text = TINY[:at] + " ".join(tokens) + TINY[at:]
    try:
        parse_bvh(text)
    except BvhError:
        pass
