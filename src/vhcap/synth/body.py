"""The synthetic person: an articulated skeleton of realistic human size dressed in capsules and ellipsoids.

A pose is the world position of every point of the *extended* skeleton, ``ndarray of shape (X, 3)`` in metres, z up.
The first 15 points are vhcap's joints (:data:`vhcap.JOINT_NAMES`, in that order); the rest only shape the hands and
feet. Bone lengths belong to the body, not to the motion: motions are retargeted by bone *directions*
(:func:`pose_from_directions`), so a take shows the person its settings name (:mod:`vhcap.synth.bodies`: the studio
body of 1.73 m by default, people of other sizes and proportions, or the clip's own skeleton), whatever the clip's.

The truth joints follow one convention, for built-in motions and BVH clips alike (``tests/test_bodies.py`` checks it
on every standard body):

- hips, knees, ankles, shoulders, elbows and wrists are **joint centres**: the ends of the limb capsules
  (thigh = hip to knee, shin = knee to ankle, upper arm = shoulder to elbow, forearm = elbow to wrist). From a BVH
  clip they are the clip's joints of those names (:func:`vhcap.synth.motions.bvh_points`);
- the **head** is the head's centre, the centre of the head ellipsoid (and the head part's centre). From a BVH clip it
  is halfway from the Head joint (the skull base) to its end site (the top of the head);
- the **neck** is the neck base, the top of the torso's axis;
- the **pelvis** is the mid-point of the hip joints, on the torso's axis.

The skeleton's root is the extra point ``trunk_base``: the base of the trunk's axis, where the chest and abdomen hang,
:attr:`BodyShape.hip_drop` above the pelvis (the hip joints hang from it at :data:`HIP_BONE_IN_TORSO`, slope 0.2
downward: 1.86 cm on the studio body). It is what the studio called the pelvis before the convention, so the bodies
it draws are those it always drew; the truth's ``joints`` carry the pelvis, ``points`` both. A BVH clip's hips root
drives ``trunk_base`` when the clip is retargeted; a body built from the clip itself moves it onto the torso's axis
above the clip's mid-hip (:func:`vhcap.synth.motions.reroot`).

The body is drawn with two primitive kinds, stored per frame in ``truth.npz`` so that the true occupancy of any voxel
grid can be computed (:func:`inside_body`):

- capsules, ``ndarray of shape (Nc, 7)``: segment end a (3), end b (3), radius;
- ellipsoids, ``ndarray of shape (Ne, 15)``: centre (3), ``world_from_local`` rotation row-major (9), semi-axes (3)
  along the local x (the person's left), y (forward) and z (up).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from vhcap import JOINT_NAMES, PART_NAMES

EXTRA_NAMES: tuple[str, ...] = ("l_hand_end", "r_hand_end", "l_toe", "r_toe", "trunk_base")
POINT_NAMES: tuple[str, ...] = JOINT_NAMES + EXTRA_NAMES
P = {name: i for i, name in enumerate(POINT_NAMES)}

#: (child, parent) bones of the extended skeleton, from its root ``trunk_base``, in an order where every parent
#: precedes its children.
BONES: tuple[tuple[str, str], ...] = (
    ("neck", "trunk_base"), ("head", "neck"),
    ("l_shoulder", "neck"), ("l_elbow", "l_shoulder"), ("l_wrist", "l_elbow"), ("l_hand_end", "l_wrist"),
    ("r_shoulder", "neck"), ("r_elbow", "r_shoulder"), ("r_wrist", "r_elbow"), ("r_hand_end", "r_wrist"),
    ("l_hip", "trunk_base"), ("l_knee", "l_hip"), ("l_ankle", "l_knee"), ("l_toe", "l_ankle"),
    ("r_hip", "trunk_base"), ("r_knee", "r_hip"), ("r_ankle", "r_knee"), ("r_toe", "r_ankle"),
    ("pelvis", "trunk_base"),  # straight down the torso's axis to the mid-hip (set by motions.rigid_torso)
)
BONE_CHILD = np.array([P[c] for c, _ in BONES])
BONE_PARENT = np.array([P[p] for _, p in BONES])

#: The left hip bone's direction in the torso frame (the person's left, forward, up); the right one mirrors it. The
#: mid-hip, the pelvis, then lies ``hip_half_width * 0.2 / sqrt(1.04)`` below the trunk's base.
HIP_BONE_IN_TORSO = (1.0, 0.0, -0.2)

#: Skin parts in :data:`vhcap.PART_NAMES` order; primitives carry label -1 for clothes.
PART_INDEX = {name: i for i, name in enumerate(PART_NAMES)}


@dataclass(frozen=True)
class BodyShape:
    """Bone lengths and limb radii in metres (an adult of about 1.73 m); :mod:`vhcap.synth.bodies` builds others.

    The body's height (the top of the head over the floor, standing in the init pose) is
    :func:`vhcap.synth.bodies.body_height`.
    """

    torso: float = 0.52  # trunk base to neck base (the pelvis, the mid-hip, is hip_drop lower on the same axis)
    neck_to_head: float = 0.15  # neck base to head centre
    shoulder_half_width: float = 0.185
    upper_arm: float = 0.29
    forearm: float = 0.255
    hand: float = 0.17
    hip_half_width: float = 0.095
    thigh: float = 0.43
    shin: float = 0.42
    foot: float = 0.15
    ankle_height: float = 0.08
    head_radii: tuple[float, float, float] = (0.08, 0.095, 0.112)
    chest_radii: tuple[float, float, float] = (0.17, 0.11, 0.21)
    abdomen_radii: tuple[float, float, float] = (0.16, 0.105, 0.21)
    neck_radius: float = 0.05
    upper_arm_radius: float = 0.05
    forearm_radius: float = 0.04
    hand_radius: float = 0.035
    thigh_radius: float = 0.072
    shin_radius: float = 0.052
    foot_radius: float = 0.035

    @property
    def hip_drop(self) -> float:
        """How far the pelvis (the mid-hip) lies below the trunk's base, metres."""
        a, b, c = HIP_BONE_IN_TORSO
        return self.hip_half_width * -c / float(np.linalg.norm((a, b, c)))

    def bone_lengths(self) -> npt.NDArray[np.float64]:
        """Lengths of :data:`BONES`, ``ndarray of shape (len(BONES),)``."""
        by_child = {
            "neck": self.torso, "head": self.neck_to_head,
            "l_shoulder": self.shoulder_half_width, "r_shoulder": self.shoulder_half_width,
            "l_elbow": self.upper_arm, "r_elbow": self.upper_arm,
            "l_wrist": self.forearm, "r_wrist": self.forearm,
            "l_hand_end": self.hand, "r_hand_end": self.hand,
            "l_hip": self.hip_half_width, "r_hip": self.hip_half_width,
            "l_knee": self.thigh, "r_knee": self.thigh,
            "l_ankle": self.shin, "r_ankle": self.shin,
            "l_toe": self.foot, "r_toe": self.foot, "pelvis": self.hip_drop,
        }
        return np.array([by_child[c] for c, _ in BONES])


#: The studio body's foot (ankle to toe, m): the heel's place behind and below the ankle scales with a body's foot.
STUDIO_FOOT = 0.15

#: Albedo (B, G, R), 0..1: skin, and two clothes colours far from skin in hue.
SKIN_BGR = (0.50, 0.63, 0.86)
SHIRT_BGR = (0.70, 0.36, 0.16)
TROUSERS_BGR = (0.22, 0.38, 0.20)


def directions_of(points_in_world: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Unit bone directions of poses, ``(..., X, 3) -> (..., len(BONES), 3)``."""
    vec = points_in_world[..., BONE_CHILD, :] - points_in_world[..., BONE_PARENT, :]
    return vec / np.maximum(np.linalg.norm(vec, axis=-1, keepdims=True), 1e-12)


def pose_from_directions(
    trunk_base_in_world: npt.NDArray[np.float64], directions: npt.NDArray[np.float64], shape: BodyShape
) -> npt.NDArray[np.float64]:
    """Chain bones of ``shape``'s lengths along ``directions`` from the root, ``trunk_base``.

    trunk_base_in_world: ``(..., 3)``; directions: ``(..., len(BONES), 3)`` (normalised here). Returns ``(..., X, 3)``.
    """
    directions = directions / np.maximum(np.linalg.norm(directions, axis=-1, keepdims=True), 1e-12)
    lengths = shape.bone_lengths()
    points = np.zeros(trunk_base_in_world.shape[:-1] + (len(POINT_NAMES), 3))
    points[..., P["trunk_base"], :] = trunk_base_in_world
    for b, (child, parent) in enumerate(BONES):
        points[..., P[child], :] = points[..., P[parent], :] + lengths[b] * directions[..., b, :]
    return points


def torso_frame(points_in_world: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """``world_from_torso`` rotations ``(..., 3, 3)``: columns = the person's left, forward, up."""
    up = points_in_world[..., P["neck"], :] - points_in_world[..., P["trunk_base"], :]
    up = up / np.linalg.norm(up, axis=-1, keepdims=True)
    left = (points_in_world[..., P["l_shoulder"], :] - points_in_world[..., P["r_shoulder"], :]
            + points_in_world[..., P["l_hip"], :] - points_in_world[..., P["r_hip"], :])
    left = left - np.sum(left * up, axis=-1, keepdims=True) * up
    left = left / np.maximum(np.linalg.norm(left, axis=-1, keepdims=True), 1e-12)
    forward = np.cross(left, up)  # left = up x forward for a right-handed (left, forward, up)
    return np.stack([left, forward, up], axis=-1)


def _frame_with_up(up: npt.NDArray[np.float64], left_hint: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    up = up / np.linalg.norm(up)
    left = left_hint - np.dot(left_hint, up) * up
    left = left / max(np.linalg.norm(left), 1e-12)
    return np.stack([left, np.cross(left, up), up], axis=-1)


@dataclass(frozen=True)
class BodyPrimitives:
    """The body's geometry in one frame (see the module docstring for the layouts)."""

    capsules: npt.NDArray[np.float64]  # (Nc, 7)
    capsule_albedo: npt.NDArray[np.float64]  # (Nc, 3) BGR
    capsule_part: npt.NDArray[np.int8]  # (Nc,) index into PART_NAMES, -1 = clothes
    ellipsoids: npt.NDArray[np.float64]  # (Ne, 15)
    ellipsoid_albedo: npt.NDArray[np.float64]
    ellipsoid_part: npt.NDArray[np.int8]
    part_centres: npt.NDArray[np.float64]  # (5, 3) in PART_NAMES order
    capsule_stripe_albedo: npt.NDArray[np.float64]  # (Nc, 3) BGR of the second stripe colour (= albedo where plain)
    capsule_striped: npt.NDArray[np.bool_]  # (Nc,)
    ellipsoid_stripe_albedo: npt.NDArray[np.float64]
    ellipsoid_striped: npt.NDArray[np.bool_]


@dataclass(frozen=True)
class Clothing:
    """Colours (linear BGR albedo) and hair of the person; the default is the studio's look.

    ``stripes`` is the second colour of a striped shirt (None: plain). ``hair`` is "none", "short_dark", "long" or
    "cap", drawn in ``hair_bgr``; :mod:`vhcap.synth.appearance` names the choices.
    """

    skin: tuple[float, float, float] = SKIN_BGR
    shirt: tuple[float, float, float] = SHIRT_BGR
    trousers: tuple[float, float, float] = TROUSERS_BGR
    stripes: tuple[float, float, float] | None = None
    hair: str = "none"
    hair_bgr: tuple[float, float, float] = (0.03, 0.035, 0.045)


def dress(points_in_world: npt.NDArray[np.float64], shape: BodyShape,
          clothing: Clothing = Clothing()) -> BodyPrimitives:
    """Primitives of one pose ``(X, 3)``.

    Hair and caps are extra clothes-labelled primitives after the body's own (the body's indices do not move), so the
    head's skin part is what the hair leaves visible while its part centre stays the head centre.
    """
    if clothing.hair not in ("none", "short_dark", "long", "cap"):
        raise ValueError(f"hair must be none, short_dark, long or cap, got {clothing.hair!r}")
    skin, shirt, trousers = clothing.skin, clothing.shirt, clothing.trousers
    p = {name: points_in_world[i] for name, i in P.items()}
    world_from_torso = torso_frame(points_in_world)
    left = world_from_torso[:, 0]
    caps: list[tuple[np.ndarray, np.ndarray, float, tuple, int]] = []
    caps.append((p["neck"], p["neck"] + 0.55 * (p["head"] - p["neck"]), shape.neck_radius, shirt, -1))
    part_centres = np.zeros((len(PART_NAMES), 3))
    foot_scale = shape.foot / STUDIO_FOOT  # exactly 1 for the studio body, so its heel stays where it always was
    for side in "lr":
        caps.append((p[f"{side}_shoulder"], p[f"{side}_elbow"], shape.upper_arm_radius, shirt, -1))
        caps.append((p[f"{side}_elbow"], p[f"{side}_wrist"], shape.forearm_radius, shirt, -1))
        hand_dir = p[f"{side}_hand_end"] - p[f"{side}_wrist"]
        hand_dir /= np.linalg.norm(hand_dir)
        a = p[f"{side}_wrist"] + 0.2 * shape.hand_radius * hand_dir
        b = p[f"{side}_hand_end"] - shape.hand_radius * hand_dir
        caps.append((a, b, shape.hand_radius, skin, PART_INDEX[f"{side}_hand"]))
        part_centres[PART_INDEX[f"{side}_hand"]] = 0.5 * (a + b)
        caps.append((p[f"{side}_hip"], p[f"{side}_knee"], shape.thigh_radius, trousers, -1))
        caps.append((p[f"{side}_knee"], p[f"{side}_ankle"], shape.shin_radius, trousers, -1))
        # Bare foot: heel below and behind the ankle, to the toes.
        shin_dir = p[f"{side}_ankle"] - p[f"{side}_knee"]
        shin_dir /= np.linalg.norm(shin_dir)
        toe_dir = p[f"{side}_toe"] - p[f"{side}_ankle"]
        toe_dir /= np.linalg.norm(toe_dir)
        heel = p[f"{side}_ankle"] + (0.045 * foot_scale) * shin_dir - (0.04 * foot_scale) * toe_dir
        toe = p[f"{side}_toe"]
        caps.append((heel, toe, shape.foot_radius, skin, PART_INDEX[f"{side}_foot"]))
        part_centres[PART_INDEX[f"{side}_foot"]] = 0.5 * (heel + toe)
    torso_axis = p["neck"] - p["trunk_base"]
    world_from_head = _frame_with_up(p["head"] - p["neck"], left)
    head_fwd, head_up = world_from_head[:, 1], world_from_head[:, 2]
    if clothing.hair == "long":
        # hair falling from the back of the head over the back of the neck, to between the shoulder blades
        caps.append((p["head"] - 0.035 * head_fwd, p["neck"] + 0.01 * torso_axis - 0.075 * world_from_torso[:, 1],
                     0.062, clothing.hair_bgr, -1))
    capsules = np.array([np.concatenate([a, b, [r]]) for a, b, r, _, _ in caps])
    cap_albedo = np.array([c for *_, c, _ in caps])
    cap_part = np.array([k for *_, k in caps], np.int8)

    ells = [
        (p["trunk_base"] + 0.68 * torso_axis, world_from_torso, shape.chest_radii, shirt, -1),
        (p["trunk_base"] + 0.20 * torso_axis, world_from_torso, shape.abdomen_radii, trousers, -1),
        (p["head"], world_from_head, shape.head_radii, skin, PART_INDEX["head"]),
    ]
    part_centres[PART_INDEX["head"]] = p["head"]
    hx, hy, hz = shape.head_radii
    if clothing.hair != "none":
        # A shell a little larger than the head, shifted back and up: it covers the crown, the back and the sides
        # above the ears, and stops at a hairline on the forehead (the face stays skin). A cap sits a little higher.
        lift = 0.30 if clothing.hair == "cap" else 0.18
        centre = p["head"] + hz * lift * head_up - 0.16 * hy * head_fwd
        radii = (1.08 * hx, 1.03 * hy, 0.94 * hz)
        ells.append((centre, world_from_head, radii, clothing.hair_bgr, -1))
    if clothing.hair == "cap":
        brim = p["head"] + 0.55 * hz * head_up + 0.95 * hy * head_fwd
        ells.append((brim, world_from_head, (0.9 * hx, 0.6 * hy, 0.1 * hz), clothing.hair_bgr, -1))
    ellipsoids = np.array([np.concatenate([c, R.ravel(), r]) for c, R, r, _, _ in ells])
    ell_albedo = np.array([e[3] for e in ells])
    # the shirt's primitives: collar, upper arms and forearms (capsules 0, 1, 2, 7, 8) and the chest (ellipsoid 0)
    cap_striped = np.zeros(len(caps), bool)
    ell_striped = np.zeros(len(ells), bool)
    if clothing.stripes is not None:
        cap_striped[[0, 1, 2, 7, 8]] = True
        ell_striped[0] = True
    stripe = np.array(clothing.stripes if clothing.stripes is not None else (0.0, 0.0, 0.0))
    return BodyPrimitives(
        capsules=capsules, capsule_albedo=cap_albedo, capsule_part=cap_part,
        ellipsoids=ellipsoids, ellipsoid_albedo=ell_albedo,
        ellipsoid_part=np.array([e[4] for e in ells], np.int8), part_centres=part_centres,
        capsule_stripe_albedo=np.where(cap_striped[:, None], stripe, cap_albedo), capsule_striped=cap_striped,
        ellipsoid_stripe_albedo=np.where(ell_striped[:, None], stripe, ell_albedo), ellipsoid_striped=ell_striped,
    )


def sole_height(points_in_world: npt.NDArray[np.float64], shape: BodyShape) -> npt.NDArray[np.float64]:
    """Lowest z of the feet (and hands/head, which can touch the floor too) per pose, ``(..., X, 3) -> (...)``."""
    flat = points_in_world.reshape(-1, len(POINT_NAMES), 3)
    lows = np.empty(len(flat))
    for i, pose in enumerate(flat):
        prims = dress(pose, shape)
        cap_low = np.minimum(prims.capsules[:, 2], prims.capsules[:, 5]) - prims.capsules[:, 6]
        ell_low = prims.ellipsoids[:, 2] - prims.ellipsoids[:, 12:15].max(axis=1)
        lows[i] = min(cap_low.min(), ell_low.min())
    return lows.reshape(points_in_world.shape[:-2])


def inside_body(
    capsules: npt.NDArray[np.float64], ellipsoids: npt.NDArray[np.float64], points_in_world: npt.NDArray[np.float64]
) -> npt.NDArray[np.bool_]:
    """True where a point lies inside the body of one frame: ``points (..., 3) -> (...)`` bool.

    This is the exact occupancy the renderer draws; score a voxel hull with it at the voxel centres.
    """
    pts = np.asarray(points_in_world, np.float64)
    flat = pts.reshape(-1, 3)
    inside = np.zeros(len(flat), bool)
    for a, b, r in zip(capsules[:, 0:3], capsules[:, 3:6], capsules[:, 6]):
        ab = b - a
        t = np.clip((flat - a) @ ab / max(ab @ ab, 1e-12), 0.0, 1.0)
        closest = a + t[:, None] * ab
        inside |= np.sum((flat - closest) ** 2, axis=1) <= r * r
    for e in ellipsoids:
        centre, world_from_local, radii = e[0:3], e[3:12].reshape(3, 3), e[12:15]
        local = (flat - centre) @ world_from_local  # = (world_from_local^T (p - c))^T
        inside |= np.sum((local / radii) ** 2, axis=1) <= 1.0
    return inside.reshape(pts.shape[:-1])
