"""Bodies of many shapes for the synthetic studio: a parametric builder, the named standard set, a clip's own body.

The fitter must be measured on people of other sizes and proportions than the studio's 1.73 m body, so every take
names its body (``TakeSettings.body``): one of :data:`BODIES`, or ``"clip"``, the skeleton of the take's BVH clip
itself (:func:`body_from_bvh`), driven without retargeting.

:func:`build_body` makes a :class:`~vhcap.synth.body.BodyShape` from :class:`BodyParams`: a height in metres and
dimensionless factors on the studio body's proportions (1 = the studio's). The studio body is an adult whose segments
sit on Winter's anthropometric table (*Biomechanics and motor control of human movement*, table 4.1, after Drillis &
Contini 1966), as fractions of stature H: thigh 0.249 H (table 0.245), shank 0.243 H (0.246), forearm 0.147 H (0.146),
hip-joint centres 0.108 H apart (0.191 H hip width, less the trochanters), shoulder joints 0.212 H apart (0.259 H
biacromial, less the acromia), foot 0.150 H heel to toe (0.152). The factors move a body away from it:

- ``shoulder_width``: the shoulder joints' separation and the chest's width;
- ``hip_width``: the hip joints' separation and the abdomen's (pelvis') width;
- ``leg_to_torso``: thigh and shin over the torso (pelvis to neck base), as a factor on the studio's ratio 1.63;
  the legs take its square root and the torso its inverse square root. A child's legs are short for its trunk
  (sitting height is about 0.56 of stature at six years against 0.52 in adults), hence ``child`` below 1;
- ``head_size``: the head ellipsoid's semi-axes (the neck below the head keeps its length). A child's head is large
  for its height (about a sixth of stature at six years, an eighth in adults);
- ``foot_length``: ankle to toe, and the heel behind the ankle with it;
- ``girth``: the limb radii (neck, upper arms, forearms, thighs, shins); hands and feet keep theirs;
- ``trunk_depth``: the chest's and abdomen's front-to-back semi-axes (a heavy build's deep chest and belly).

Every length, the radii and the head then scale together so that the body stands exactly ``height`` tall: the top of
the head over the floor in the init pose (:func:`body_height`), solved numerically since the heel's place and the feet's
floor clearance do not scale. Each factor has an allowed range (:data:`FACTOR_RANGES`, :data:`HEIGHT_RANGE`) inside
which the proportions stay those of a plausible person.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, fields, replace
from pathlib import Path

import numpy as np

from vhcap.synth import motions
from vhcap.synth.body import HIP_BONE_IN_TORSO, BodyShape, P
from vhcap.synth.motions import TorsoBones

#: Heights the builder makes, metres.
HEIGHT_RANGE = (1.50, 1.95)
#: Allowed range of each proportion factor (1 = the studio body's proportion).
FACTOR_RANGES: dict[str, tuple[float, float]] = {
    "shoulder_width": (0.80, 1.25),
    "hip_width": (0.80, 1.30),
    "leg_to_torso": (0.80, 1.20),
    "head_size": (0.85, 1.25),
    "foot_length": (0.85, 1.20),
    "girth": (0.80, 1.50),
    "trunk_depth": (0.80, 1.60),
}
_STUDIO = BodyShape()
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class BodyParams:
    """Shape parameters of a body: ``height`` in metres, the rest factors on the studio's proportions (see the module
    docstring); each is checked against its range."""

    height: float = 1.73
    shoulder_width: float = 1.0
    hip_width: float = 1.0
    leg_to_torso: float = 1.0
    head_size: float = 1.0
    foot_length: float = 1.0
    girth: float = 1.0
    trunk_depth: float = 1.0

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            lo, hi = HEIGHT_RANGE if f.name == "height" else FACTOR_RANGES[f.name]
            what = f"{lo:g}..{hi:g} m" if f.name == "height" else f"{lo:g}..{hi:g} (1 = the studio body's)"
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"BodyParams.{f.name} must be a number in {what}, got {value!r}")
            if not lo <= value <= hi:
                raise ValueError(f"BodyParams.{f.name} must be in {what}, got {value:g}")
            object.__setattr__(self, f.name, float(value))


def body_height(shape: BodyShape, torso_bones: TorsoBones | None = None) -> float:
    """The body's height, metres: the top of the head ellipsoid over the floor, standing in the init pose."""
    pose = motions.init_pose(shape, torso_bones=torso_bones)
    return float(pose[P["head"], 2] + shape.head_radii[2])  # the head stands upright in the init pose


def _proportioned(params: BodyParams, scale: float) -> BodyShape:
    """The studio body with ``params``' proportions, every length and radius times ``scale``."""
    s0, k = _STUDIO, scale
    legs = math.sqrt(params.leg_to_torso)
    trunk = 1.0 / legs
    neck_below_head = s0.neck_to_head - s0.head_radii[2]
    cx, cy, cz = s0.chest_radii
    ax, ay, az = s0.abdomen_radii
    g = params.girth
    return BodyShape(
        torso=k * trunk * s0.torso,
        neck_to_head=k * (neck_below_head + params.head_size * s0.head_radii[2]),
        shoulder_half_width=k * params.shoulder_width * s0.shoulder_half_width,
        upper_arm=k * s0.upper_arm, forearm=k * s0.forearm, hand=k * s0.hand,
        hip_half_width=k * params.hip_width * s0.hip_half_width,
        thigh=k * legs * s0.thigh, shin=k * legs * s0.shin,
        foot=k * params.foot_length * s0.foot,
        ankle_height=k * s0.ankle_height,  # measured in the init pose by build_body
        head_radii=tuple(k * params.head_size * r for r in s0.head_radii),  # type: ignore[arg-type]
        chest_radii=(k * params.shoulder_width * cx, k * params.trunk_depth * cy, k * trunk * cz),
        abdomen_radii=(k * params.hip_width * ax, k * params.trunk_depth * ay, k * trunk * az),
        neck_radius=k * g * s0.neck_radius, upper_arm_radius=k * g * s0.upper_arm_radius,
        forearm_radius=k * g * s0.forearm_radius, hand_radius=k * s0.hand_radius,
        thigh_radius=k * g * s0.thigh_radius, shin_radius=k * g * s0.shin_radius, foot_radius=k * s0.foot_radius,
    )


def build_body(params: BodyParams) -> BodyShape:
    """The body of ``params``, exactly ``params.height`` tall (:func:`body_height`, to a micrometre).

    ``ankle_height`` is the ankle joint's height over the floor in the init pose.
    """
    def error(scale: float) -> float:
        return body_height(_proportioned(params, scale)) - params.height

    # The height is affine in the scale while the same part of the foot is lowest: the secant lands in a step or two.
    s_prev, s = 1.0, params.height / body_height(_proportioned(params, 1.0))
    e_prev, e = error(s_prev), error(s)
    for _ in range(20):
        if abs(e) < 1e-7 or e == e_prev:
            break
        s_prev, s = s, s - e * (s - s_prev) / (e - e_prev)
        e_prev, e = e, error(s)
    shape = _proportioned(params, s)
    ankle = motions.init_pose(shape)[P["l_ankle"], 2]
    return replace(shape, ankle_height=float(ankle))


#: The standard bodies' parameters. ``studio`` describes the studio body (``BODIES["studio"]`` is exactly
#: ``BodyShape()``, 1.7306 m); the others are built from these.
BODY_PARAMS: dict[str, BodyParams] = {
    "studio": BodyParams(),
    "short": BodyParams(height=1.55, shoulder_width=0.90, hip_width=1.12),
    "tall": BodyParams(height=1.90, leg_to_torso=1.10, shoulder_width=1.02, girth=0.95, foot_length=1.05),
    "child": BodyParams(height=1.50, leg_to_torso=0.85, head_size=1.18, shoulder_width=0.84, hip_width=0.88,
                        girth=0.85, trunk_depth=0.90, foot_length=0.95),
    "heavy": BodyParams(height=1.75, girth=1.35, hip_width=1.22, shoulder_width=1.08, trunk_depth=1.45),
    "long_torso": BodyParams(height=1.68, leg_to_torso=0.85),
    "broad": BodyParams(height=1.82, shoulder_width=1.20, girth=1.12, trunk_depth=1.10),
}

#: The named standard set of bodies: name -> shape.
BODIES: dict[str, BodyShape] = {
    name: (BodyShape() if name == "studio" else build_body(params)) for name, params in BODY_PARAMS.items()
}

BODY_NOTES: dict[str, str] = {
    "studio": "today's studio body: an adult of average build",
    "short": "short, narrow shoulders, wider hips",
    "tall": "tall, long legs, slim limbs",
    "child": "child-like: short legs for the trunk, large head, narrow shoulders, slim",
    "heavy": "heavy build: thick limbs, wide hips, deep chest and belly",
    "long_torso": "long torso on short legs",
    "broad": "broad shoulders, muscular limbs",
}

#: What ``TakeSettings.body`` may name: a standard body, or "clip" (the BVH clip's own skeleton).
BODY_NAMES: tuple[str, ...] = tuple(BODIES) + ("clip",)


@dataclass(frozen=True)
class Body:
    """The body a take shows: its name, its shape, and how its shoulders and hips hang on the torso (None: the
    studio's, :data:`vhcap.synth.motions.STUDIO_TORSO_BONES`)."""

    name: str
    shape: BodyShape
    torso_bones: TorsoBones | None = None  # the shoulders' directions (vhcap.synth.motions.rigid_torso)


def body_from_bvh(path: str | Path, *, unit: str | float | None = None) -> Body:
    """The body of a BVH clip's own skeleton, to drive with that clip without retargeting.

    Each bone's length is its median over the clip's frames (left and right averaged: the body is symmetric), between
    the points :func:`vhcap.synth.motions.bvh_points` maps (the same hips, knees, ankles and head centre the retargeting
    uses; a hand that ends well short of the fingertips, as most clips' do, gets the studio's hand scaled by the legs);
    the shoulders hang on the torso as in the clip (:func:`vhcap.synth.motions.torso_bones_of`). The trunk's base
    follows the studio's convention rather than the clip's hips root: on the torso's axis,
    :attr:`~vhcap.synth.body.BodyShape.hip_drop` above the pelvis, the mid-point of the clip's hip joints
    (``hip_half_width`` is the bone that puts them there). Radii and the head's semi-axes are the studio body's scaled
    by the body's height over the studio body's; the trunk's semi-axes follow the shoulders, hips and torso as in
    :func:`build_body`.
    Drive it with ``motion_from_bvh(..., torso_bones=body.torso_bones, trunk_drop=body.shape.hip_drop)``.
    """
    points, _ = motions.bvh_points(path, unit=unit)
    # The hips hang as on every body (so the pelvis is their mid-point on the torso's axis): their bone is as long as
    # puts the hip joints where the clip has them, and the trunk's base moves onto the torso's axis above them.
    hip_lateral = HIP_BONE_IN_TORSO[0] / float(np.linalg.norm(HIP_BONE_IN_TORSO))
    hip_half_width = 0.5 * float(np.median(np.linalg.norm(points[:, P["l_hip"]] - points[:, P["r_hip"]], axis=-1)))
    hip_half_width /= hip_lateral
    points = motions.reroot(points, BodyShape(hip_half_width=hip_half_width).hip_drop)

    def bone(child: str, parent: str) -> float:
        return float(np.median(np.linalg.norm(points[:, P[child]] - points[:, P[parent]], axis=-1)))

    def pair(child: str, parent: str) -> float:
        """Left and right averaged; the neck and pelvis are both sides' parent."""
        side = (lambda s: parent) if parent in ("neck", "trunk_base") else (lambda s: f"{s}_{parent}")
        return 0.5 * (bone(f"l_{child}", side("l")) + bone(f"r_{child}", side("r")))

    lengths = {
        "torso": bone("neck", "trunk_base"), "neck_to_head": bone("head", "neck"),
        "shoulder_half_width": pair("shoulder", "neck"), "upper_arm": pair("elbow", "shoulder"),
        "forearm": pair("wrist", "elbow"), "hand": pair("hand_end", "wrist"),
        "hip_half_width": hip_half_width, "thigh": pair("knee", "hip"), "shin": pair("ankle", "knee"),
        "foot": pair("toe", "ankle"),
    }
    studio_leg = _STUDIO.thigh + _STUDIO.shin
    studio_hand = _STUDIO.hand * (lengths["thigh"] + lengths["shin"]) / studio_leg
    if lengths["hand"] < 0.6 * studio_hand:  # most clips end the hand at the knuckles or the first finger joint
        log.info("%s: the clip's hand ends %.3f m from the wrist; the body gets a hand of %.3f m", path,
                 lengths["hand"], studio_hand)
        lengths["hand"] = studio_hand
    for name, value in lengths.items():
        if not value > 0.01:
            raise ValueError(f"{path}: the clip's {name} is {value:.4f} m long; cannot build a body from it")
    torso_bones = motions.torso_bones_of(points)
    studio_height = body_height(_STUDIO)
    scale = 1.0
    for _ in range(6):  # the head's size is part of the height it is scaled by: a fixed point, reached in a few steps
        shape = _scaled_studio(scale, lengths)
        scale = body_height(shape, torso_bones) / studio_height
    shape = _scaled_studio(scale, lengths)
    ankle = motions.init_pose(shape, torso_bones=torso_bones)[P["l_ankle"], 2]
    return Body("clip", replace(shape, ankle_height=float(ankle)), torso_bones)


def _scaled_studio(scale: float, lengths: dict[str, float]) -> BodyShape:
    """The studio body with ``lengths``, its radii and head times ``scale``; each trunk semi-axis follows what it spans
    (the chest's width the shoulders, the abdomen's the hips, both heights the torso, the depths the scale), as in
    :func:`build_body`."""
    s0 = _STUDIO
    radii = {f.name: scale * getattr(s0, f.name) for f in fields(s0) if f.name.endswith("_radius")}
    shoulders = lengths["shoulder_half_width"] / s0.shoulder_half_width
    hips = lengths["hip_half_width"] / s0.hip_half_width
    trunk = lengths["torso"] / s0.torso
    (cx, cy, cz), (ax, ay, az) = s0.chest_radii, s0.abdomen_radii
    return BodyShape(
        **lengths, ankle_height=scale * s0.ankle_height,
        head_radii=tuple(scale * r for r in s0.head_radii),  # type: ignore[arg-type]
        chest_radii=(shoulders * cx, scale * cy, trunk * cz), abdomen_radii=(hips * ax, scale * ay, trunk * az),
        **radii,
    )


def body_for(name: str, *, motion: str | None = None, unit: str | float | None = None) -> Body:
    """The body ``TakeSettings.body`` names: a standard body, or "clip" for the BVH file ``motion``'s own."""
    if name == "clip":
        if motion is None or motion in motions.BUILTIN_MOTIONS or not Path(motion).is_file():
            raise ValueError(f"body 'clip' is built from a BVH clip's own bones; the motion {motion!r} is not a BVH "
                             f"file (built-in motions play on a standard body: {', '.join(BODIES)})")
        return body_from_bvh(motion, unit=unit)
    if name not in BODIES:
        raise ValueError(f"unknown body {name!r}; choose from {', '.join(BODY_NAMES)}")
    return Body(name, BODIES[name])


def body_summary(shape: BodyShape, torso_bones: TorsoBones | None = None) -> dict[str, float]:
    """The body's main dimensions in metres, measured in the init pose: height, shoulder and hip joint separation,
    leg (hip to ankle) and torso (pelvis to neck base) lengths, head height, foot (ankle to toe), thigh and upper-arm
    radius, chest depth and waist (abdomen) width."""
    pose = motions.init_pose(shape, torso_bones=torso_bones)
    return {
        "height": body_height(shape, torso_bones),
        "shoulders": float(np.linalg.norm(pose[P["l_shoulder"]] - pose[P["r_shoulder"]])),
        "hips": float(np.linalg.norm(pose[P["l_hip"]] - pose[P["r_hip"]])),
        "leg": shape.thigh + shape.shin,
        "torso": shape.torso,
        "head": 2.0 * shape.head_radii[2],
        "foot": shape.foot,
        "thigh_r": shape.thigh_radius,
        "arm_r": shape.upper_arm_radius,
        "chest_depth": 2.0 * shape.chest_radii[1],
        "waist": 2.0 * shape.abdomen_radii[0],
    }
