"""Motions for the synthetic studio: the init pose, built-in procedural motions, and BVH clips retargeted onto the body.

Every motion is returned as poses ``ndarray of shape (F, X, 3)`` (world metres, z up, see :mod:`vhcap.synth.body`),
the person facing the front cameras (world -y; the person's left is then world +x) and standing on the floor.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vhcap.formats import bvh as bvh_io
from vhcap.synth.body import (
    BONES,
    HIP_BONE_IN_TORSO,
    POINT_NAMES,
    BodyShape,
    P,
    directions_of,
    pose_from_directions,
    sole_height,
)

log = logging.getLogger(__name__)

# The body frame of procedural motions: the person's left, forward, up (facing world -y).
LEFT = np.array([1.0, 0.0, 0.0])
FORWARD = np.array([0.0, -1.0, 0.0])
UP = np.array([0.0, 0.0, 1.0])
BONE_INDEX = {child: b for b, (child, _) in enumerate(BONES)}
FLOOR_CLEARANCE = 0.003  # lowest sole this far above z = 0, so the feet touch but never cut the floor

BUILTIN_MOTIONS = ("mix", "wave", "squat", "step")


def _unit(v: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    return v / np.linalg.norm(v)


def _bend(axis: npt.NDArray[np.float64], toward: npt.NDArray[np.float64], angle: float) -> npt.NDArray[np.float64]:
    """Turn unit ``axis`` by ``angle`` (radians) in the plane it spans with ``toward``."""
    perp = toward - np.dot(toward, axis) * axis
    n = np.linalg.norm(perp)
    if n < 1e-9:
        return axis
    return np.cos(angle) * axis + np.sin(angle) * perp / n


def _directions(
    *, arms: dict[str, tuple[float, float, float, npt.NDArray[np.float64]]],
    legs: dict[str, tuple[float, float, float]], lean: float = 0.0,
) -> npt.NDArray[np.float64]:
    """Bone directions from joint angles (degrees) in the body frame.

    arms[side] = (elevation above horizontal, azimuth from sideways toward forward, elbow flexion, bend direction);
    legs[side] = (hip flexion forward, hip abduction outward, knee flexion).
    """
    d = np.zeros((len(BONES), 3))
    torso_up = _bend(UP, FORWARD, np.radians(lean))
    d[BONE_INDEX["neck"]] = torso_up
    d[BONE_INDEX["head"]] = torso_up
    for side, outward in (("l", LEFT), ("r", -LEFT)):  # shoulders and hips: set by rigid_torso below
        d[BONE_INDEX[f"{side}_shoulder"]] = outward
        d[BONE_INDEX[f"{side}_hip"]] = outward
        elev, azim, elbow = np.radians(arms[side][:3])
        bend_to = arms[side][3]
        upper = np.cos(elev) * (np.cos(azim) * outward + np.sin(azim) * FORWARD) + np.sin(elev) * UP
        fore = _bend(upper, bend_to, elbow)
        d[BONE_INDEX[f"{side}_elbow"]] = upper
        d[BONE_INDEX[f"{side}_wrist"]] = fore
        d[BONE_INDEX[f"{side}_hand_end"]] = fore
        flex, abd, knee = (np.radians(a) for a in legs[side])
        thigh = _unit(np.cos(abd) * (-np.cos(flex) * UP + np.sin(flex) * FORWARD) + np.sin(abd) * outward)
        shin = _bend(thigh, -FORWARD, knee)
        d[BONE_INDEX[f"{side}_knee"]] = thigh
        d[BONE_INDEX[f"{side}_ankle"]] = shin
        d[BONE_INDEX[f"{side}_toe"]] = _unit(np.cross(shin, LEFT) + 0.3 * shin)
    return rigid_torso(d)


#: Directions of a torso's own bones in the torso frame (the person's left, forward, up), by bone (child) name.
TorsoBones = Mapping[str, tuple[float, float, float]]

#: The studio's torso bones: the shoulders a little below the neck base, the hip joints below the trunk's base (so the
#: pelvis, their mid-point, lies :attr:`~vhcap.synth.body.BodyShape.hip_drop` below it on the torso's axis).
STUDIO_TORSO_BONES: TorsoBones = {"l_shoulder": (1.0, 0.0, -0.12), "r_shoulder": (-1.0, 0.0, -0.12),
                                  "l_hip": HIP_BONE_IN_TORSO,
                                  "r_hip": (-HIP_BONE_IN_TORSO[0], HIP_BONE_IN_TORSO[1], HIP_BONE_IN_TORSO[2])}
_SHOULDER_BONES = ("l_shoulder", "r_shoulder")


def _torso_axes(d: npt.NDArray[np.float64]) -> tuple[npt.NDArray[np.float64], ...]:
    """The torso frame of bone directions ``(..., len(BONES), 3)``: the neck bone (up) and the mean left-right
    direction of the shoulders and hips, made orthogonal to it; returns (left, forward, up), each ``(..., 3)``."""
    up = d[..., BONE_INDEX["neck"], :]
    left = (d[..., BONE_INDEX["l_shoulder"], :] - d[..., BONE_INDEX["r_shoulder"], :]
            + d[..., BONE_INDEX["l_hip"], :] - d[..., BONE_INDEX["r_hip"], :])
    left = left - np.sum(left * up, axis=-1, keepdims=True) * up
    left /= np.maximum(np.linalg.norm(left, axis=-1, keepdims=True), 1e-12)
    forward = np.cross(left, up)  # (left, forward, up) right-handed: left = up x forward
    return left, forward, up


def rigid_torso(directions: npt.NDArray[np.float64], torso_bones: TorsoBones | None = None) -> npt.NDArray[np.float64]:
    """Make the shoulders and hips hang rigidly on the torso, ``(..., len(BONES), 3)`` bone directions.

    A real pelvis and shoulder girdle barely change shape; BVH clips retargeted by direction would otherwise carry
    the source skeleton's proportions (and the init blend would reshape the torso). The torso frame is the neck bone
    (up) and the mean left-right direction of the clip's shoulders and hips, made orthogonal to it. The bones hang as
    :data:`STUDIO_TORSO_BONES`, but for the shoulders ``torso_bones`` gives (a body built from a clip has its own,
    :func:`torso_bones_of`); the hips always hang the same way, so the pelvis, straight down the torso's axis, is their
    mid-point.
    """
    table = dict(STUDIO_TORSO_BONES)
    if torso_bones is not None:
        if set(torso_bones) - set(_SHOULDER_BONES):
            raise ValueError(f"torso_bones may give the shoulders' directions only, got {', '.join(torso_bones)}")
        table.update(torso_bones)
    d = directions.copy()
    left, forward, up = _torso_axes(d)
    d[..., BONE_INDEX["pelvis"], :] = -up
    for bone, (a, b, c) in table.items():
        v = a * left + b * forward + c * up
        d[..., BONE_INDEX[bone], :] = v / np.linalg.norm(v, axis=-1, keepdims=True)
    return d


def reroot(points_in_world: npt.NDArray[np.float64], drop: float) -> npt.NDArray[np.float64]:
    """Poses ``(..., X, 3)`` with the trunk's base moved to the studio's place: ``drop`` metres above the pelvis (the
    mid-point of the hips), on the line from there to the neck base. A BVH clip's hips root sits wherever its skeleton
    put it (a CMU skeleton's some 10 cm above its hip joints)."""
    points = points_in_world.copy()
    mid_hip = 0.5 * (points[..., P["l_hip"], :] + points[..., P["r_hip"], :])
    up = points[..., P["neck"], :] - mid_hip
    up /= np.maximum(np.linalg.norm(up, axis=-1, keepdims=True), 1e-12)
    points[..., P["pelvis"], :] = mid_hip
    points[..., P["trunk_base"], :] = mid_hip + drop * up
    return points


def torso_bones_of(points_in_world: npt.NDArray[np.float64]) -> dict[str, tuple[float, float, float]]:
    """The shoulder bones of a skeleton's poses ``(F, X, 3)`` (for :func:`rigid_torso`): each one's median direction
    in the torso frame, made left-right symmetric (so that :func:`rigid_torso` leaves the torso frame where it was)."""
    d = directions_of(points_in_world)
    left, forward, up = _torso_axes(d)
    frame = np.stack([left, forward, up], axis=-2)  # (F, 3, 3): rows are the torso axes
    local = {bone: np.median(np.einsum("fij,fj->fi", frame, d[:, BONE_INDEX[bone]]), axis=0)
             for bone in _SHOULDER_BONES}
    bones: dict[str, tuple[float, float, float]] = {}
    for kind in ("shoulder",):
        mirror = np.array([-1.0, 1.0, 1.0])
        mean = 0.5 * (local[f"l_{kind}"] + mirror * local[f"r_{kind}"])
        mean /= np.linalg.norm(mean)
        bones[f"l_{kind}"] = tuple(float(v) for v in mean)
        bones[f"r_{kind}"] = tuple(float(v) for v in mirror * mean)
    return bones


def _stand_on_floor(poses: npt.NDArray[np.float64], shape: BodyShape) -> npt.NDArray[np.float64]:
    poses = poses.copy()
    poses[..., 2] -= (sole_height(poses, shape) - FLOOR_CLEARANCE)[..., None]
    return poses


#: Each leg's angle out from the vertical in the init pose (degrees): a few, so that the feet show as two regions in
#: front views.
INIT_LEG_SPREAD_DEG = 3.0


def init_pose(shape: BodyShape, *, pelvis_xy: tuple[float, float] = (0.0, 0.0),
              torso_bones: TorsoBones | None = None, leg_spread_deg: float = INIT_LEG_SPREAD_DEG
              ) -> npt.NDArray[np.float64]:
    """METHOD.md's init pose: facing the front cameras, legs together, arms spread horizontally sideways.

    The legs stand ``leg_spread_deg`` apart from the vertical each (by default a few degrees, so that the feet show as
    two regions in the front views; 0: feet together, which diagonal views see as one region). ``pelvis_xy`` places
    the trunk's base (above the pelvis); ``torso_bones``: see :func:`rigid_torso`.
    """
    dirs = _directions(
        arms={s: (0.0, 0.0, 0.0, UP) for s in "lr"}, legs={s: (0.0, float(leg_spread_deg), 0.0) for s in "lr"}
    )
    if torso_bones is not None:
        dirs = rigid_torso(dirs, torso_bones)
    pose = pose_from_directions(np.array([pelvis_xy[0], pelvis_xy[1], 1.0]), dirs, shape)
    return _stand_on_floor(pose, shape)


def _smooth01(x: npt.NDArray[np.float64] | float) -> npt.NDArray[np.float64]:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _wave(t: float) -> npt.NDArray[np.float64]:
    """Arm waving with bent elbows: the forearms swing out of the shoulders' plane, so elbows and wrists move in 3D."""
    arms = {}
    for side, phase in (("l", 0.0), ("r", np.pi * 0.6)):
        c = 0.5 - 0.5 * np.cos(2 * np.pi * t / 2.2 + phase)
        e = 0.5 - 0.5 * np.cos(2 * np.pi * t / 1.4 + phase)
        arms[side] = (-25.0 + 85.0 * c, 15.0 + 30.0 * e, 25.0 + 60.0 * e, _unit(UP + 0.4 * FORWARD))
    knee = 8.0 + 8.0 * np.sin(2 * np.pi * t / 2.2)
    return _directions(arms=arms, legs={s: (knee * 0.5, 4.0, knee) for s in "lr"})


def _squat(t: float) -> npt.NDArray[np.float64]:
    """Knee bends with the arms held forward, elbows bent."""
    s = 0.5 - 0.5 * np.cos(2 * np.pi * t / 2.5)
    arms = {side: (-30.0 + 45.0 * s, 70.0, 35.0 + 30.0 * s, UP) for side in "lr"}
    return _directions(arms=arms, legs={side: (60.0 * s, 6.0, 105.0 * s) for side in "lr"}, lean=20.0 * s)


def _step(t: float) -> npt.NDArray[np.float64]:
    """Stepping on the spot: alternate knee lifts, arms swinging with bent elbows."""
    w = 2 * np.pi * t / 1.6
    lift_l, lift_r = max(0.0, np.sin(w)), max(0.0, -np.sin(w))
    arms = {
        "l": (-70.0 + 20.0 * lift_r, 60.0, 40.0 + 30.0 * lift_r, FORWARD),
        "r": (-70.0 + 20.0 * lift_l, 60.0, 40.0 + 30.0 * lift_l, FORWARD),
    }
    legs = {"l": (55.0 * lift_l, 4.0, 85.0 * lift_l), "r": (55.0 * lift_r, 4.0, 85.0 * lift_r)}
    return _directions(arms=arms, legs=legs)


_PROCEDURAL = {"wave": _wave, "squat": _squat, "step": _step}


def procedural_motion(name: str, fps: float, n_frames: int, shape: BodyShape) -> npt.NDArray[np.float64]:
    """A built-in motion (one of :data:`BUILTIN_MOTIONS`), ``n_frames`` poses at ``fps``, feet on the floor.

    "mix" plays wave, squat and step for 3 s each, cross-fading over 0.9 s.
    """
    if name not in BUILTIN_MOTIONS:
        raise ValueError(f"unknown built-in motion {name!r}; choose one of {', '.join(BUILTIN_MOTIONS)} or a .bvh file")
    dirs = np.zeros((n_frames, len(BONES), 3))
    for f in range(n_frames):
        t = f / fps
        if name != "mix":
            dirs[f] = _PROCEDURAL[name](t)
            continue
        seq = ("wave", "squat", "step")
        seg, local = divmod(t, 3.0)
        cur = _PROCEDURAL[seq[int(seg) % 3]](local)
        w = float(_smooth01((local - 2.1) / 0.9))
        nxt = _PROCEDURAL[seq[(int(seg) + 1) % 3]](local - 3.0) if w > 0 else cur
        dirs[f] = _slerp(cur, nxt, w)
    sway = 0.04 * np.sin(2 * np.pi * np.arange(n_frames) / fps / 4.0)
    pelvis = np.stack([sway, np.zeros(n_frames), np.ones(n_frames)], axis=1)
    return _stand_on_floor(pose_from_directions(pelvis, dirs, shape), shape)


# --- BVH clips -------------------------------------------------------------------------------------------------------

# Source joints for each body point, by naming scheme; a name matches case-insensitively after any "prefix:".
_SCHEMES: tuple[dict[str, tuple[str, ...]], ...] = (
    {  # CMU conversions with 3ds Max names (the shared clips)
        "pelvis": ("Hips",), "neck": ("lowerneck", "LowerNeck", "Neck"), "head": ("Head",),
        "l_shoulder": ("LeftShoulder",), "l_elbow": ("LeftElbow",), "l_wrist": ("LeftWrist",),
        "l_hand_end": ("LFingers", "lhand_end", "LeftWrist_end"),
        "r_shoulder": ("RightShoulder",), "r_elbow": ("RightElbow",), "r_wrist": ("RightWrist",),
        "r_hand_end": ("RFingers", "rhand_end", "RightWrist_end"),
        "l_hip": ("LeftHip",), "l_knee": ("LeftKnee",), "l_ankle": ("LeftAnkle",), "l_toe": ("LeftToe",),
        "r_hip": ("RightHip",), "r_knee": ("RightKnee",), "r_ankle": ("RightAnkle",), "r_toe": ("RightToe",),
    },
    {  # CMU / Mixamo / most exporters: LeftArm is the shoulder joint, LeftShoulder the clavicle
        "pelvis": ("Hips", "hip", "pelvis"), "neck": ("Neck", "neck", "Neck1"), "head": ("Head", "head"),
        "l_shoulder": ("LeftArm",), "l_elbow": ("LeftForeArm",), "l_wrist": ("LeftHand",),
        "l_hand_end": ("LeftFingerBase", "LeftHandMiddle1", "LeftHandIndex1", "LeftHand_end"),
        "r_shoulder": ("RightArm",), "r_elbow": ("RightForeArm",), "r_wrist": ("RightHand",),
        "r_hand_end": ("RightFingerBase", "RightHandMiddle1", "RightHandIndex1", "RightHand_end"),
        "l_hip": ("LeftUpLeg",), "l_knee": ("LeftLeg",), "l_ankle": ("LeftFoot",),
        "l_toe": ("LeftToeBase", "LeftToe", "LeftFoot_end"),
        "r_hip": ("RightUpLeg",), "r_knee": ("RightLeg",), "r_ankle": ("RightFoot",),
        "r_toe": ("RightToeBase", "RightToe", "RightFoot_end"),
    },
)


#: The body points a clip must have joints for: the trunk's base is the clip's hips root, the scheme's "pelvis".
_MAPPED_POINTS = tuple(n for n in POINT_NAMES if n != "trunk_base")


def _source_indices(names: tuple[str, ...], source: str) -> dict[str, int]:
    lookup = {n.split(":")[-1].lower(): i for i, n in enumerate(names)}
    best: dict[str, int] = {}
    for scheme in _SCHEMES:
        found = {}
        for point, candidates in scheme.items():
            for c in candidates:
                if c.lower() in lookup:
                    found[point] = lookup[c.lower()]
                    break
        if len(found) == len(_MAPPED_POINTS):
            return found
        if len(found) > len(best):
            best = found
    missing = sorted(set(_MAPPED_POINTS) - set(best))
    raise ValueError(
        f"{source}: cannot map the skeleton onto the body: no joint found for {', '.join(missing)} "
        f"(the file has {', '.join(names)})"
    )


def bvh_points(path: str | Path, *, unit: str | float | None = None) -> tuple[npt.NDArray[np.float64], float]:
    """A BVH clip's joints mapped onto the body's points: ``(F, X, 3)`` world metres (z up, the clip's own place and
    heading) at the clip's frames, and its frame time in seconds.

    Hips, knees and ankles are the clip's joints of those names (:data:`_SCHEMES`), the pelvis their mid-point and the
    trunk's base the clip's hips root; the head is the centre of the head, halfway from the Head joint (the skull base)
    to its end site (the top), where the clip has that end site. Units and up axis as :func:`motion_from_bvh`.
    """
    clip = bvh_io.read_bvh(path)
    world = bvh_io.world_positions(clip, unit=unit)  # (F, J, 3) metres, z up
    idx = _source_indices(clip.names, str(path))
    idx["trunk_base"] = idx["pelvis"]
    src = world[:, [idx[name] for name in POINT_NAMES], :]
    src[:, P["pelvis"]] = 0.5 * (src[:, P["l_hip"]] + src[:, P["r_hip"]])
    head_end = [j for j in range(len(clip.names)) if clip.parents[j] == idx["head"] and clip.is_end_site[j]]
    if head_end:  # the Head joint sits at the skull base; the head's centre is halfway to the top
        src[:, P["head"]] = 0.5 * (world[:, idx["head"]] + world[:, head_end[0]])
    return src, float(clip.frame_time)


def motion_from_bvh(
    path: str | Path, fps: float, shape: BodyShape, *, unit: str | float | None = None,
    max_travel: float = 1.4, n_frames: int | None = None, torso_bones: TorsoBones | None = None,
    trunk_drop: float | None = None,
) -> npt.NDArray[np.float64]:
    """Retarget a BVH clip onto ``shape`` by bone directions, resampled to ``fps``.

    Units and up axis come from the file (:func:`vhcap.formats.bvh.detect_units`, :func:`vhcap.formats.bvh.detect_up_axis`) unless
    ``unit`` is given. The clip is turned about z so that the person faces the front cameras on average, centred on the
    capture volume, its horizontal travel shrunk to at most ``max_travel`` metres (feet then slide a little) and put on
    the floor (lowest sole over the clip at the floor; jumps stay jumps). The shoulders and hips hang on the torso as
    ``torso_bones`` say (:func:`rigid_torso`). The clip's hips root drives the trunk's base, unless ``trunk_drop``
    moves that base this far above the clip's mid-hip first (:func:`reroot`). A body built from the clip itself
    (:func:`vhcap.synth.bodies.body_from_bvh`, with its torso bones and ``trunk_drop=shape.hip_drop``) is driven
    without retargeting: its bones are the clip's.
    """
    src, frame_time = bvh_points(path, unit=unit)
    if trunk_drop is not None:
        src = reroot(src, trunk_drop)
    t_src = np.arange(len(src)) * frame_time
    total = int(np.floor(t_src[-1] * fps + 1e-9)) + 1
    if n_frames is not None:
        total = min(total, n_frames)
    t_out = np.arange(total) / fps
    pos = np.empty((total,) + src.shape[1:])
    for j in range(src.shape[1]):
        for a in range(3):
            pos[:, j, a] = np.interp(t_out, t_src, src[:, j, a])

    # Face the front cameras on average: forward = left x up.
    left = (pos[:, P["l_hip"]] - pos[:, P["r_hip"]]) + (pos[:, P["l_shoulder"]] - pos[:, P["r_shoulder"]])
    forward = np.cross(left, UP).mean(axis=0)
    heading = np.arctan2(forward[1], forward[0])
    turn = -np.pi / 2 - heading
    c, s = np.cos(turn), np.sin(turn)
    turn_z = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    pos = pos @ turn_z.T

    # Scale the root's trajectory with the body: our legs over the clip's (median over frames).
    def leg_length(p: npt.NDArray[np.float64]) -> float:
        return float(np.median(sum(
            np.linalg.norm(p[:, P[a]] - p[:, P[b]], axis=1)
            for a, b in (("l_hip", "l_knee"), ("l_knee", "l_ankle"), ("r_hip", "r_knee"), ("r_knee", "r_ankle"))
        )) / 2.0)

    pelvis = pos[:, P["trunk_base"]] * ((shape.thigh + shape.shin) / leg_length(pos))
    lo, hi = pelvis[:, :2].min(axis=0), pelvis[:, :2].max(axis=0)
    pelvis[:, :2] -= 0.5 * (lo + hi)
    travel = float((hi - lo).max())
    if travel > max_travel:
        log.warning("%s: the clip travels %.2f m; shrinking its horizontal path to %.2f m", path, travel, max_travel)
        pelvis[:, :2] *= max_travel / travel
    poses = pose_from_directions(pelvis, rigid_torso(directions_of(pos), torso_bones), shape)
    poses[..., 2] -= sole_height(poses, shape).min() - FLOOR_CLEARANCE
    return poses


def _slerp(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64], w: float) -> npt.NDArray[np.float64]:
    """Spherical interpolation of unit vectors ``(..., 3)`` (falls back to lerp where they are nearly equal)."""
    cos = np.clip(np.sum(a * b, axis=-1, keepdims=True), -1.0, 1.0)
    angle = np.arccos(cos)
    sin = np.sin(angle)
    safe = sin > 1e-6
    wa = np.where(safe, np.sin((1 - w) * angle) / np.where(safe, sin, 1.0), 1 - w)
    wb = np.where(safe, np.sin(w * angle) / np.where(safe, sin, 1.0), w)
    return wa * a + wb * b


def with_init(
    motion: npt.NDArray[np.float64], fps: float, shape: BodyShape, *, init_seconds: float = 1.0,
    blend_seconds: float = 1.0, torso_bones: TorsoBones | None = None, leg_spread_deg: float = INIT_LEG_SPREAD_DEG,
) -> tuple[npt.NDArray[np.float64], int]:
    """Prepend ``init_seconds`` of the init pose and blend smoothly into ``motion``.

    The blend turns each bone's direction (slerp with a smoothstep weight, so at an even angular speed) and moves the
    pelvis while the motion already plays, so nothing jumps. Returns the poses and the number of frames that are exactly the init pose.
    ``torso_bones``: the body's (:func:`rigid_torso`), the same as the motion was made with; ``leg_spread_deg``: the
    init pose's (:func:`init_pose`).
    """
    n_init = max(1, int(np.ceil(init_seconds * fps)))
    n_blend = max(1, int(round(blend_seconds * fps)))
    start = init_pose(shape, pelvis_xy=tuple(motion[0, P["trunk_base"], :2]), torso_bones=torso_bones,
                      leg_spread_deg=leg_spread_deg)
    init_dirs = directions_of(start)
    blended = motion.copy()
    for f in range(min(n_blend, len(motion))):
        w = float(_smooth01((f + 1) / (n_blend + 1)))
        dirs = rigid_torso(_slerp(init_dirs, directions_of(motion[f]), w), torso_bones)
        pelvis = (1 - w) * start[P["trunk_base"]] + w * motion[f, P["trunk_base"]]
        blended[f] = pose_from_directions(pelvis, dirs, shape)
    # Never push the feet through the floor where the blend lowered them.
    low = sole_height(blended, shape)
    blended[..., 2] += np.maximum(0.0, FLOOR_CLEARANCE - low)[:, None]
    poses = np.concatenate([np.repeat(start[None], n_init, axis=0), blended], axis=0)
    return poses, n_init
