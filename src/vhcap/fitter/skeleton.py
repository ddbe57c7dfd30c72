"""The output skeleton: its joint tree, rest pose, 4x4 forward kinematics, and its BVH form (METHOD.md steps 8, 11).

The fitter computes each frame's *global* bone rotations (``world_from_bone`` relative to the rest pose, so the rest
pose is all identities) and the pelvis position; :func:`forward_kinematics` chains 4x4 homogeneous transforms,
``p_world = M_1 M_2 ... M_k p_joint``, to the world positions that ``joints.npz`` holds, and :func:`to_bvh` writes the
same rotations as BVH, so the BVH's joint positions equal ``joints.npz``'s.

Rest pose (world axes): the init pose's T-pose, standing upright, facing world -y, the person's left along +x, legs
straight down, arms straight out sideways. The tree is the usual animation one, rooted at the pelvis::

    Hips (pelvis) ── LeftUpLeg (l_hip) ── LeftLeg (l_knee) ── LeftFoot (l_ankle) ── end site (toes)
                  ├─ RightUpLeg ...
                  └─ Spine (mid-torso) ── Neck (neck) ── Head (head) ── end site (top of the head)
                                       ├─ LeftArm (l_shoulder) ── LeftForeArm (l_elbow) ── LeftHand (l_wrist) ── end
                                       └─ RightArm ...

The names are the Mixamo / MotionBuilder ones, which Blender's, Unity's and Unreal's humanoid retargeting map by
name, and which :mod:`vhcap.synth.motions` reads back (so a fitted ``pose.bvh`` can drive a synthetic take). The
fitter's layer-1 chain is rooted at the head (the paper's root); the file is rooted at the pelvis, where every BVH
consumer expects the root. ``Spine`` is a rigid mid-torso joint: the torso is one rigid body from pelvis to neck.

**BVH convention written** (:func:`to_bvh`): Y up, the rest pose facing +Z, the person's left +X (right-handed), i.e.
``file = (x, z, -y)`` of vhcap's world (:data:`FILE_FROM_WORLD`); this is the CMU / Blender / MotionBuilder layout, so
Blender's importer (forward -Z, up Y) stands the person up. Lengths in centimetres by default (``unit`` = metres per
file unit, 0.01), the BVH habit of MotionBuilder and Mixamo exports. Rotation channels ``Zrotation Xrotation
Yrotation`` on every joint (``R_local = Rz Rx Ry``, degrees); position channels on the root only; **the root's
OFFSET is zero**, the root position lives in its channels alone, so readers that add the OFFSET to the channels and
readers that ignore it agree.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vhcap import JOINT_NAMES
from vhcap.fitter.body import BodyDims
from vhcap.formats.bvh import Bvh

#: ``file_from_world``: BVH file axes (Y up, facing +Z) from vhcap's world (z up, facing -y).
FILE_FROM_WORLD = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])

#: (BVH name, vhcap joint it is (or "" for helper joints and end sites), parent BVH name, is end site).
_TREE: tuple[tuple[str, str, str, bool], ...] = (
    ("Hips", "pelvis", "", False),
    ("LeftUpLeg", "l_hip", "Hips", False), ("LeftLeg", "l_knee", "LeftUpLeg", False),
    ("LeftFoot", "l_ankle", "LeftLeg", False), ("LeftFoot_end", "", "LeftFoot", True),
    ("RightUpLeg", "r_hip", "Hips", False), ("RightLeg", "r_knee", "RightUpLeg", False),
    ("RightFoot", "r_ankle", "RightLeg", False), ("RightFoot_end", "", "RightFoot", True),
    ("Spine", "", "Hips", False),
    ("Neck", "neck", "Spine", False), ("Head", "head", "Neck", False), ("Head_end", "", "Head", True),
    ("LeftArm", "l_shoulder", "Spine", False), ("LeftForeArm", "l_elbow", "LeftArm", False),
    ("LeftHand", "l_wrist", "LeftForeArm", False), ("LeftHand_end", "", "LeftHand", True),
    ("RightArm", "r_shoulder", "Spine", False), ("RightForeArm", "r_elbow", "RightArm", False),
    ("RightHand", "r_wrist", "RightForeArm", False), ("RightHand_end", "", "RightHand", True),
)
BONE_NAMES: tuple[str, ...] = tuple(t[0] for t in _TREE)
BONE = {name: i for i, name in enumerate(BONE_NAMES)}
PARENTS = np.array([BONE[p] if p else -1 for _, _, p, _ in _TREE], np.int64)
IS_END_SITE = np.array([t[3] for t in _TREE])
#: For each of vhcap's JOINT_NAMES, its bone index in the tree.
JOINT_BONES = np.array([next(i for i, t in enumerate(_TREE) if t[1] == name) for name in JOINT_NAMES], np.int64)


@dataclass(frozen=True)
class RestSkeleton:
    """Bone offsets from each parent in the rest pose, world axes, metres: ndarray of shape (B, 3)."""

    offsets: npt.NDArray[np.float64]


def rest_skeleton(body: BodyDims) -> RestSkeleton:
    b = body
    half = 0.5 * b.torso
    top = b.head_top
    off = {
        "Hips": (0, 0, 0),
        "LeftUpLeg": (b.hip_half_width, 0, -b.hip_drop), "LeftLeg": (0, 0, -b.thigh), "LeftFoot": (0, 0, -b.shin),
        "LeftFoot_end": (0, -b.foot_length, 0),
        "RightUpLeg": (-b.hip_half_width, 0, -b.hip_drop), "RightLeg": (0, 0, -b.thigh),
        "RightFoot": (0, 0, -b.shin), "RightFoot_end": (0, -b.foot_length, 0),
        "Spine": (0, 0, half), "Neck": (0, 0, half), "Head": (0, 0, b.neck_to_head), "Head_end": (0, 0, top),
        "LeftArm": (b.shoulder_half_width, 0, half - b.shoulder_drop), "LeftForeArm": (b.upper_arm, 0, 0),
        "LeftHand": (b.forearm, 0, 0), "LeftHand_end": (b.hand_length, 0, 0),
        "RightArm": (-b.shoulder_half_width, 0, half - b.shoulder_drop), "RightForeArm": (-b.upper_arm, 0, 0),
        "RightHand": (-b.forearm, 0, 0), "RightHand_end": (-b.hand_length, 0, 0),
    }
    return RestSkeleton(offsets=np.array([off[n] for n in BONE_NAMES], np.float64))


def homogeneous(rotation: npt.NDArray[np.float64], translation: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """4x4 transforms of shape (..., 4, 4) from rotations (..., 3, 3) and translations (..., 3)."""
    m = np.zeros(rotation.shape[:-2] + (4, 4))
    m[..., :3, :3] = rotation
    m[..., :3, 3] = translation
    m[..., 3, 3] = 1.0
    return m


def forward_kinematics(rest: RestSkeleton, local_rotations: npt.NDArray[np.float64],
                       root_position: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """World transforms ``world_from_bone`` of shape (F, B, 4, 4): each bone's ``M_parent @ [R_local | offset]``,
    the root's translation being ``root_position`` (F, 3). ``local_rotations``: (F, B, 3, 3)."""
    n_frames = local_rotations.shape[0]
    out = np.empty((n_frames, len(BONE_NAMES), 4, 4))
    for j, parent in enumerate(PARENTS):
        if parent < 0:
            out[:, j] = homogeneous(local_rotations[:, j], root_position)
        else:
            local = homogeneous(local_rotations[:, j], np.broadcast_to(rest.offsets[j], (n_frames, 3)))
            out[:, j] = out[:, parent] @ local
    return out


def local_from_global(global_rotations: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Local rotations ``R_parent^T R_bone`` of shape (..., B, 3, 3) from global ones."""
    local = global_rotations.copy()
    for j, parent in enumerate(PARENTS):
        if parent >= 0:
            local[..., j, :, :] = np.swapaxes(global_rotations[..., parent, :, :], -1, -2) @ global_rotations[..., j, :, :]
    return local


def joints_from_transforms(world_from_bone: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """vhcap's 15 joints, ndarray of shape (F, 15, 3) world metres, from :func:`forward_kinematics`' output."""
    return world_from_bone[:, :, :3, 3][:, JOINT_BONES]


def _euler_zxy_degrees(rotations: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(Z, X, Y) angles in degrees with ``R = Rz(z) @ Rx(x) @ Ry(y)``, for rotations of shape (N, 3, 3)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_matrix(rotations).as_euler("ZXY", degrees=True)


def to_bvh(rest: RestSkeleton, global_rotations: npt.NDArray[np.float64], pelvis: npt.NDArray[np.float64], *,
           frame_time: float, unit: float = 0.01) -> Bvh:
    """The BVH record of a fitted motion: ``global_rotations`` (F, B, 3, 3) world axes, ``pelvis`` (F, 3) metres.

    See the module docstring for the convention; ``unit`` is metres per file unit (0.01: centimetres).
    """
    n_frames = global_rotations.shape[0]
    local = local_from_global(global_rotations)
    # R_file = F R_world F^T for F = file_from_world; offsets and the root position likewise go through F.
    local_file = FILE_FROM_WORLD @ local @ FILE_FROM_WORLD.T
    offsets_file = rest.offsets @ FILE_FROM_WORLD.T / unit
    root_file = pelvis @ FILE_FROM_WORLD.T / unit
    channels, columns = [], []
    for j in range(len(BONE_NAMES)):
        if IS_END_SITE[j]:
            channels.append(())
            continue
        rot = _euler_zxy_degrees(local_file[:, j]) if n_frames else np.zeros((0, 3))
        if PARENTS[j] < 0:
            channels.append(("Xposition", "Yposition", "Zposition", "Zrotation", "Xrotation", "Yrotation"))
            columns += [root_file, rot]
        else:
            channels.append(("Zrotation", "Xrotation", "Yrotation"))
            columns.append(rot)
    motion = np.concatenate(columns, axis=1) if n_frames else np.zeros((0, sum(len(c) for c in channels)))
    offsets_file = offsets_file.copy()
    offsets_file[0] = 0.0  # the root's OFFSET stays zero: its position is in the channels only
    return Bvh(names=BONE_NAMES, parents=PARENTS, offsets=offsets_file, channels=tuple(channels),
               is_end_site=IS_END_SITE, frame_time=frame_time, motion=motion, unit=unit)


# -- small rotation helpers -------------------------------------------------------------------------------------------


def rotation_about(axis: npt.NDArray[np.float64], angle: float) -> npt.NDArray[np.float64]:
    """Rodrigues: the rotation by ``angle`` radians about the unit ``axis``, shape (3, 3)."""
    x, y, z = axis
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def torso_rotation(yaw: float, pitch: float, roll: float) -> npt.NDArray[np.float64]:
    """``world_from_torso`` relative to the rest pose: roll about the body's forward axis (world -y; positive tilts
    the top towards the person's left), then pitch about the body's left axis (+x; positive leans forward, towards
    -y), then yaw about world z (positive turns the person's front from -y towards +x). Radians."""
    cr, sr = np.cos(roll), np.sin(roll)
    cp, sp = np.cos(pitch), np.sin(pitch)
    cy, sy = np.cos(yaw), np.sin(yaw)
    r_roll = np.array([[cr, 0.0, sr], [0.0, 1.0, 0.0], [-sr, 0.0, cr]])  # about +y: z towards +x
    r_pitch = np.array([[1.0, 0.0, 0.0], [0.0, cp, -sp], [0.0, sp, cp]])  # about +x: z towards -y
    r_yaw = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
    return r_yaw @ r_pitch @ r_roll


def cross3(a: npt.NDArray[np.float64], b: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``np.cross`` of 3-vectors ``(..., 3)``, the same arithmetic written out: numpy's own moves axes about and costs
    ~20 us a call, a fifth of the per-frame fit's Python time when it ran nine times a frame."""
    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    return np.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0], axis=-1)


def bone_frame(direction: npt.NDArray[np.float64], hinge: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The orthonormal frame ``[direction, hinge x direction, hinge]`` (columns) of a bone and its hinge axis, which
    must be perpendicular unit vectors; shape (..., 3, 3)."""
    return np.stack([direction, cross3(hinge, direction), hinge], axis=-1)
