"""Body dimensions of the fitted skeleton (METHOD.md step 7): the record, ``body.toml``, and the estimate from the
init-pose frames.

The paper measured segment lengths from joints a person clicked in the init pose and let the user set limb thickness.
vhcap estimates everything from what the init pose gives without help (:func:`estimate_body`):

- **measured from the features**: the head centre's height; the shoulder height (the arms are horizontal in the init
  pose, so the hands are at shoulder height); the wrists' and ankles' positions (from the parts, below), which fix the
  arm length (shoulder to wrist) and the leg length (hip to ankle) as the distances in the init pose, so the layer-2
  chains are straight exactly there;
- **measured from the hull**: the hand length (the hull's extremity beyond each hand centre along the arm), the torso's
  width and depth and the arms' radii (volume samples);
- **anthropometric ratios of stature** for what neither shows (``_RATIO``; after Winter, *Biomechanics and motor
  control of human movement*, table 4.1, and Drillis & Contini 1966): hip-joint height and separation, the shoulder
  joints' separation, the split of each chain into its two bones, the ankle's height, the foot's length. Stature is
  the head centre's height over the head-centre ratio.

What the init pose cannot show (where the knee and the elbow split their chains, how high the hip joints sit inside
the trousers, how wide the shoulder joints are) :mod:`vhcap.fitter.refine` then measures from the motion.

Lengths are metres. ``body.toml`` holds ``format_version = 2``, a ``[body]`` table of the fields of :class:`BodyDims`
(the names below), and optional ``[uncertainty]`` (one standard deviation per field, metres) and ``[source]`` (how each
field was found: ``measured``, ``refined``, ``rule`` or ``given``) tables; :func:`write_body` and :func:`read_body`
write and check it, and version 1 files (no ``head_top``, no tables) still read.

The pelvis is the mid-point of the hip joints (``hip_drop`` 0; the field stays so that a body with the pelvis above
the hips can be written by hand), the head joint is the head's centre and ``head_top`` the crown above it.

Conventions the fitter relies on: the torso is rigid from the head to the hips (neck and pelvis on its axis); the
shoulder joints sit ``shoulder_half_width`` to each side of the neck base and ``shoulder_drop`` below it, the hip joints
``hip_half_width`` to each side of the pelvis and ``hip_drop`` below it; the hand centre lies ``hand_offset`` beyond
the wrist along the forearm, the foot centre ``foot_offset_down`` beyond the ankle along the shin and
``foot_offset_forward`` ahead of it (perpendicular to the shin, towards the person's front).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import numpy as np
import numpy.typing as npt
import tomli_w

from vhcap.formats.files import write_text_atomic
from vhcap.formats.grid import VoxelGrid

log = logging.getLogger(__name__)

BODY_FORMAT_VERSION = 2
#: Older body.toml versions :func:`read_body` still reads.
_READABLE_VERSIONS = (1, 2)
#: How a dimension was found (``[source]`` in body.toml).
SOURCES = ("measured", "refined", "rule", "given")

#: Fractions of stature used where the init pose measures nothing (see the module docstring).
_RATIO = {
    "head_centre_height": 0.935,  # head centre (between the ears) over stature
    "hip_height": 0.530,  # hip-joint centres (and the pelvis, their mid-point) over the floor
    "hip_half_width": 0.055,  # hip-joint centres ~11 % of stature apart
    "shoulder_drop": 0.013,  # shoulder joints below the neck base
    "shoulder_half_width": 0.106,  # glenohumeral centres ~21 % of stature apart (biacromial 0.259 less the acromia)
    "ankle_height": 0.039,  # lateral malleolus over the floor
    "foot_length": 0.152,
    "hand_length": 0.108,
    "head_top": 0.065,  # the crown over the head centre (1 - head_centre_height)
    "upper_arm_share": 0.56,  # upper arm / (upper arm + forearm): 0.186 / (0.186 + 0.146)
    "thigh_share": 0.50,  # thigh / (thigh + shank): 0.245 / (0.245 + 0.246)
    "hand_centre_share": 0.42,  # the skin-coloured hand's centre, as a fraction of the hand's length from the wrist
    "ankle_from_heel_share": 0.29,  # the ankle above this fraction of the foot's length from the heel
    "foot_centre_share": 0.50,
    "upper_arm_radius": 0.029,
    "forearm_radius": 0.023,
    "thigh_radius": 0.042,
    "shin_radius": 0.030,
    "chest_half_width": 0.098,
    "chest_half_depth": 0.064,
}


class BodyError(ValueError):
    """A body.toml, or init-pose data, from which no body can be made (the text names the file or field)."""


@dataclass(frozen=True)
class BodyDims:
    """The skeleton's dimensions, metres (see the module docstring for where each is measured from)."""

    neck_to_head: float = 0.15  # neck base to head centre, along the torso's axis
    torso: float = 0.539  # pelvis (the mid-hip) to neck base
    shoulder_half_width: float = 0.184
    shoulder_drop: float = 0.022
    hip_half_width: float = 0.093
    hip_drop: float = 0.0  # hip joints below the pelvis (0: the pelvis is their mid-point, vhcap's convention)
    upper_arm: float = 0.29
    forearm: float = 0.255
    thigh: float = 0.43
    shin: float = 0.42
    hand_offset: float = 0.071  # wrist to the hand centre, along the forearm
    hand_length: float = 0.17  # wrist to the fingertips
    foot_offset_down: float = 0.038  # ankle to the foot centre, along the shin
    foot_offset_forward: float = 0.053  # ankle to the foot centre, forward
    foot_length: float = 0.18  # ankle to the toes, forward (the BVH end site)
    upper_arm_radius: float = 0.05
    forearm_radius: float = 0.04
    thigh_radius: float = 0.072
    shin_radius: float = 0.052
    chest_half_width: float = 0.17  # the torso's half-width (the person's left-right), for its volume samples
    chest_half_depth: float = 0.11  # the torso's half-depth (front-back)
    height: float = 1.73  # stature (the crown over the floor)
    head_top: float = 0.112  # the crown over the head centre (the BVH's head end site)

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise BodyError(f"body: {f.name} must be a finite number of metres, got {value!r}")
            object.__setattr__(self, f.name, float(value))
        for name in ("neck_to_head", "torso", "shoulder_half_width", "hip_half_width", "upper_arm", "forearm",
                     "thigh", "shin", "hand_length", "foot_length", "upper_arm_radius", "forearm_radius",
                     "thigh_radius", "shin_radius", "chest_half_width", "chest_half_depth", "height", "head_top"):
            if getattr(self, name) <= 0:
                raise BodyError(f"body: {name} must be positive, got {getattr(self, name)!r}")

    @property
    def arm(self) -> float:
        return self.upper_arm + self.forearm

    @property
    def leg(self) -> float:
        return self.thigh + self.shin

    def as_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


def format_body(body: BodyDims, *, comment: str = "", uncertainty: Mapping[str, float] | None = None,
                sources: Mapping[str, str] | None = None) -> str:
    """``body.toml``'s text: header comments (``comment``'s lines among them), ``format_version``, ``[body]`` and,
    when given, ``[uncertainty]`` (metres, one standard deviation) and ``[source]``. Floats are written with repr(),
    so the file reads back to exactly ``body``."""
    header = ["# vhcap body dimensions, metres (see vhcap.fitter.body)"]
    header += [f"# {line}" for line in comment.splitlines() if line.strip()]
    document: dict = {"format_version": BODY_FORMAT_VERSION,
                      "body": {k: float(v) for k, v in body.as_dict().items()}}
    names = body.as_dict()
    if uncertainty:
        document["uncertainty"] = {k: float(uncertainty[k]) for k in names if k in uncertainty
                                   and math.isfinite(uncertainty[k])}
    if sources:
        document["source"] = {k: str(sources[k]) for k in names if k in sources}
    return "\n".join(header) + "\n" + tomli_w.dumps(document)


def write_body(path: str | Path, body: BodyDims, *, comment: str = "", uncertainty: Mapping[str, float] | None = None,
               sources: Mapping[str, str] | None = None) -> None:
    write_text_atomic(path, format_body(body, comment=comment, uncertainty=uncertainty, sources=sources))


def read_body(path: str | Path) -> BodyDims:
    """Read ``body.toml``; raise :class:`BodyError` naming the file and the field. Missing fields are an error."""
    return read_body_file(path)[0]


def read_body_file(path: str | Path) -> tuple[BodyDims, dict[str, float], dict[str, str]]:
    """Read ``body.toml``: the body, its ``[uncertainty]`` and its ``[source]`` tables (empty when absent)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise BodyError(f"{path}: no such body file") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise BodyError(f"{path}: not TOML ({exc})") from None
    version = data.get("format_version")
    if version not in _READABLE_VERSIONS:
        raise BodyError(f"{path}: format_version {version!r}, this vhcap reads "
                        f"{', '.join(str(v) for v in _READABLE_VERSIONS)}")
    table = data.get("body")
    if not isinstance(table, dict):
        raise BodyError(f"{path}: no [body] table")
    table = dict(table)
    if version == 1 and "head_top" not in table and isinstance(table.get("height"), (int, float)):
        table["head_top"] = _RATIO["head_top"] * table["height"]  # version 1 had no head_top
    names = [f.name for f in dataclasses.fields(BodyDims)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise BodyError(f"{path}: [body] has unknown fields {', '.join(unknown)} (expected {', '.join(names)})")
    missing = [n for n in names if n not in table]
    if missing:
        raise BodyError(f"{path}: [body] is missing {', '.join(missing)}")
    try:
        body = BodyDims(**table)
    except BodyError as exc:
        raise BodyError(f"{path}: {exc}") from None
    uncertainty, sources = data.get("uncertainty", {}), data.get("source", {})
    if not isinstance(uncertainty, dict) or not isinstance(sources, dict):
        raise BodyError(f"{path}: [uncertainty] and [source] must be tables")
    for table_name, entries in (("uncertainty", uncertainty), ("source", sources)):
        unknown = sorted(set(entries) - set(names))
        if unknown:
            raise BodyError(f"{path}: [{table_name}] has unknown fields {', '.join(unknown)}")
    for k, v in uncertainty.items():
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
            raise BodyError(f"{path}: [uncertainty] {k} must be a number of metres >= 0, got {v!r}")
    for k, v in sources.items():
        if v not in SOURCES:
            raise BodyError(f"{path}: [source] {k} must be one of {', '.join(SOURCES)}, got {v!r}")
    return body, {k: float(v) for k, v in uncertainty.items()}, dict(sources)


def apply_fixed(body: BodyDims, fixed: Mapping[str, float]) -> BodyDims:
    """``body`` with the values a user fixed by hand (``vhcap-fit --set NAME=METRES``): body fields by name, ``leg``
    (hip to ankle) and ``arm`` (shoulder to wrist) split in the body's own proportions. BodyError for an unknown
    name."""
    names = {f.name for f in dataclasses.fields(BodyDims)}
    changes: dict[str, float] = {}
    for name, value in fixed.items():
        if name == "leg":
            share = body.thigh / body.leg
            changes.update(thigh=share * value, shin=(1 - share) * value)
        elif name == "arm":
            share = body.upper_arm / body.arm
            changes.update(upper_arm=share * value, forearm=(1 - share) * value)
        elif name in names:
            changes[name] = value
        else:
            raise BodyError(f"body: no dimension {name!r} to fix (use leg, arm or one of {', '.join(sorted(names))})")
    return dataclasses.replace(body, **changes)


def fixed_fields(fixed: Mapping[str, float]) -> set[str]:
    """The body fields a user's fixed values set (``leg`` and ``arm`` set their two bones)."""
    out: set[str] = set()
    for name in fixed:
        out |= {"leg": {"thigh", "shin"}, "arm": {"upper_arm", "forearm"}}.get(name, {name})
    return out


# -- estimation from the init pose ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class InitPose:
    """What the estimate used, for reports: the init frames' median features, PART_NAMES order."""

    frames: tuple[int, int]  # first, last + 1
    features: npt.NDArray[np.float64]  # (5, 3)


def detect_init_frames(features3d: npt.NDArray[np.float64], *, tolerance_m: float = 0.05, max_frames: int = 90,
                       reference_frames: int = 10, leave_frames: int = 3) -> int:
    """How many leading frames show the init pose (METHOD.md "Every take starts with the init pose"; the person
    holds still): the frames before the first ``leave_frames`` in a row in which some feature lies more than
    ``tolerance_m`` from its median over the first ``reference_frames``; at least until every part has been measured
    once (the body needs each).

    The median, the run and the tolerance make it robust to the tracker's noise and to a part it gets wrong for a
    frame or two: the feet of the legs-together pose are often mislabelled in their first frames (measured: a foot
    13-15 cm off in frames 1-2 of a 30-frame init pose). The rule before (a reference of frames 0..2, 3 cm, one
    frame's step ending the pose) found a median of 4 init frames on 38 takes of 30 (``vhcap process`` at 320x240,
    session 15), 3 or fewer on 17 of them, so the body was measured from a frame or two, or not at all when those
    had lost a part; this one finds 33 (the motion's first 3 frames stay within 5 cm), at least 25 on 26 takes.
    Where a hand slid off in the still pose while a foot was lost in frame 0 (three takes of 135 recordings, with the
    hull's second look), the pose now holds the frame that has the foot, and those takes are fitted (4.13, 3.57,
    4.27 cm MPJPE) instead of refused."""
    feats = np.asarray(features3d, np.float64)
    if len(feats) == 0:
        raise BodyError("init pose: the recording has no frames")
    first = feats[: min(reference_frames, len(feats))]
    # the first frames must hold every part somewhere (nanmedian of an all-NaN column warns)
    ref = np.nanmedian(first, axis=0) if np.isfinite(first).any(axis=0).all() else np.full(first.shape[1:], np.nan)
    if not np.isfinite(ref).all():
        raise BodyError("init pose: head, hands or feet are not tracked in the first frames, so the init pose "
                        "cannot be measured (give --body body.toml)")
    n_max = min(len(feats), max_frames)
    # every part is measured on at least one frame: the pose lasts until each has been seen once
    seen_by = int(np.max(np.argmax(np.isfinite(first).all(axis=-1), axis=0))) + 1
    step = np.linalg.norm(feats[:n_max] - ref, axis=-1)
    away = ~np.all(np.nan_to_num(step, nan=0.0) < tolerance_m, axis=-1)  # a lost part does not end the pose
    run = 0
    for n in range(1, n_max):
        run = run + 1 if away[n] else 0
        if run >= leave_frames:
            return max(n - leave_frames + 1, seen_by)
    # the recording (or max_frames) ended first; a run cut short by the end still ends the pose
    return max(1, n_max - run, min(seen_by, n_max))


#: The spread assumed for a dimension taken from a ratio of stature: about that of such ratios among adults.
RULE_SPREAD = 0.04


@dataclass(frozen=True)
class BodyEstimate:
    """A body with, per field, its uncertainty (1 sd, metres) and how it was found (:data:`SOURCES`)."""

    body: BodyDims
    uncertainty: dict[str, float]
    sources: dict[str, str]


def estimate_body(features3d: npt.ArrayLike, occupancies: list[npt.NDArray[np.bool_]], grid: VoxelGrid, *,
                  fixed: Mapping[str, float] | None = None) -> BodyDims:
    """The body from the init pose: ``features3d`` ndarray of shape (N, 5, 3) (PART_NAMES order, NaN where lost) and
    the hulls of the same N init frames (bool arrays of ``grid.shape``). See the module docstring. ``fixed``: values
    the user measured (:func:`apply_fixed`'s names), kept as given; a fixed ``height`` scales every ratio."""
    return estimate_body_report(features3d, occupancies, grid, fixed=fixed).body


def estimate_body_report(features3d: npt.ArrayLike, occupancies: list[npt.NDArray[np.bool_]], grid: VoxelGrid, *,
                         fixed: Mapping[str, float] | None = None) -> BodyEstimate:
    """:func:`estimate_body` with each field's uncertainty and source."""
    fixed = dict(fixed or {})
    feats = np.asarray(features3d, np.float64)
    if feats.ndim != 3 or feats.shape[1:] != (5, 3) or len(feats) == 0:
        raise BodyError(f"init pose: features3d must have shape (N, 5, 3), got {feats.shape}")
    with np.errstate(all="ignore"):
        median = np.nanmedian(feats, axis=0)
    if not np.isfinite(median).all():
        missing = [n for n, ok in zip(("head", "l_hand", "r_hand", "l_foot", "r_foot"),
                                       np.isfinite(median).all(axis=1)) if not ok]
        raise BodyError(f"init pose: {', '.join(missing)} never tracked in the init frames (give --body body.toml)")
    head, l_hand, r_hand, l_foot, r_foot = median
    r = _RATIO
    height = head[2] / r["head_centre_height"]
    if "height" in fixed:
        height = float(fixed["height"])
    if not 1.0 < height < 2.4:
        raise BodyError(f"init pose: the head centre is {head[2]:.2f} m over the floor, a stature of {height:.2f} m; "
                        "is the person standing in the init pose, on the floor at z = 0?")
    if l_hand[0] - r_hand[0] < 0.5 * height:
        raise BodyError(f"init pose: the hands are only {l_hand[0] - r_hand[0]:.2f} m apart along x (the person's "
                        "left is world +x): the init pose spreads the arms sideways")
    occ = np.zeros(grid.shape, bool)
    for o in occupancies:
        occ |= grid.check_occupancy(o, "init-pose hull")
    centres = [grid.axis_centres(a) for a in range(3)]
    vox = grid.voxel_size
    measured: dict[str, float] = {}  # field -> 1 sd of what the hull or the features measured it from

    # Stature: the hull's crown over the head centre (the top voxel's centre is within half a voxel of it) and the
    # head centre's ratio, weighed by their variances.
    if "height" not in fixed:
        column = (np.abs(centres[0] - head[0]) <= 1.5 * vox[0])[:, None] & (np.abs(centres[1] - head[1])
                                                                             <= 1.5 * vox[1])[None, :]
        above = occ[column][:, centres[2] > head[2]].any(axis=0)
        if above.any():
            crown = float(centres[2][centres[2] > head[2]][np.flatnonzero(above).max()] + 0.5 * vox[2])
            var_hull = vox[2] ** 2 / 12.0
            var_rule = (0.01 * height) ** 2  # the head centre's share of stature varies by about 1 %
            if 0.9 * height < crown < 1.1 * height:
                height = float((crown / var_hull + height / var_rule) / (1 / var_hull + 1 / var_rule))
                measured["height"] = math.sqrt(1.0 / (1 / var_hull + 1 / var_rule))
    head_top = max(height - float(head[2]), 0.03)

    shoulder_z = 0.5 * (l_hand[2] + r_hand[2])
    neck = np.array([head[0], head[1], shoulder_z + r["shoulder_drop"] * height])
    neck_to_head = float(head[2] - neck[2])

    # Hand: the hull's end beyond each hand centre (the fingertips) along the arm; the wrist lies hand_centre_share of
    # the hand's length from it. Fall back on the ratio when the hull does not show it plausibly.
    prior_hand = r["hand_length"] * height
    tips = []
    for hand, sign in ((l_hand, 1.0), (r_hand, -1.0)):
        iy = np.abs(centres[1] - hand[1]) <= 1.5 * vox[1]
        iz = np.abs(centres[2] - hand[2]) <= 1.5 * vox[2]
        row = occ[:, iy][:, :, iz].any(axis=(1, 2))
        xs = centres[0][row] * sign
        if xs.size:
            tips.append(xs.max() + 0.5 * vox[0] - hand[0] * sign)
    tip = float(np.mean(tips)) if tips else math.nan
    share = r["hand_centre_share"]
    hand_length = tip / (1.0 - share) if math.isfinite(tip) else math.nan
    if not 0.6 * prior_hand < hand_length < 1.4 * prior_hand:
        log.info("init pose: hand length from the hull %.3f m is implausible; using %.3f m", hand_length, prior_hand)
        hand_length = prior_hand
    else:
        # The hull's tip is quantised to a voxel; weigh it against the ratio by their variances (a coarse grid's
        # fingertip is worse than the population's spread of hand lengths).
        var_hull = (vox[0] / (1.0 - share)) ** 2 / 12.0 / max(len(tips), 1)
        var_rule = (RULE_SPREAD * prior_hand) ** 2
        hand_length = (hand_length / var_hull + prior_hand / var_rule) / (1 / var_hull + 1 / var_rule)
        measured["hand_length"] = math.sqrt(1.0 / (1 / var_hull + 1 / var_rule))
    hand_offset = share * hand_length
    l_wrist = l_hand - np.array([hand_offset, 0.0, 0.0])
    r_wrist = r_hand + np.array([hand_offset, 0.0, 0.0])

    # Chest half-width: the hull's widest x extent between the hips and the arms (the torso's flank under the arm).
    pelvis_z_guess = r["hip_height"] * height
    band = (centres[2] > pelvis_z_guess + 0.1 * height) & (centres[2] < shoulder_z - 0.06 * height)
    near = np.abs(centres[1] - head[1]) < 0.2 * height
    halves = []
    for iz in np.flatnonzero(band):
        sl = occ[:, near, iz].any(axis=1)
        if sl.any():
            xs = centres[0][sl]
            halves.append(0.5 * (xs.max() - xs.min() + vox[0]))
    chest_half_width = float(np.median(halves)) if halves else r["chest_half_width"] * height
    chest_half_width = float(np.clip(chest_half_width, 0.07 * height, 0.14 * height))
    depths = []
    for iz in np.flatnonzero(band):
        sl = occ[np.abs(centres[0] - head[0]) < 0.5 * chest_half_width][:, near, iz].any(axis=0)
        if sl.any():
            ys = centres[1][near][sl]
            depths.append(0.5 * (ys.max() - ys.min() + vox[1]))
    chest_half_depth = float(np.median(depths)) if depths else r["chest_half_depth"] * height
    chest_half_depth = float(np.clip(chest_half_depth, 0.04 * height, 0.10 * height))
    # The shoulder joints: a ratio of stature, not the hull's chest width, which a 64^3 hull quantises to 5 cm and
    # which a visual hull overstates by as much as the true occupancy understates it.
    shoulder_half_width = r["shoulder_half_width"] * height
    l_shoulder = neck + np.array([shoulder_half_width, 0.0, -r["shoulder_drop"] * height])
    r_shoulder = neck + np.array([-shoulder_half_width, 0.0, -r["shoulder_drop"] * height])
    arm = 0.5 * (np.linalg.norm(l_wrist - l_shoulder) + np.linalg.norm(r_wrist - r_shoulder))

    # Feet: the ankle above a point a fixed share of the foot's length from the heel, at the ankle height.
    foot_length_total = r["foot_length"] * height
    forward = (r["foot_centre_share"] - r["ankle_from_heel_share"]) * foot_length_total
    ankle_z = r["ankle_height"] * height
    foot_down = float(max(ankle_z - 0.5 * (l_foot[2] + r_foot[2]), 0.005))
    l_ankle = l_foot + np.array([0.0, forward, foot_down])  # the person faces -y: back is +y
    r_ankle = r_foot + np.array([0.0, forward, foot_down])

    hip_half_width = r["hip_half_width"] * height
    hip_z = r["hip_height"] * height
    mid_ankle = 0.5 * (l_ankle + r_ankle)
    pelvis = np.array([mid_ankle[0], mid_ankle[1], hip_z])  # the mid-hip
    l_hip = pelvis + np.array([hip_half_width, 0.0, 0.0])
    r_hip = pelvis + np.array([-hip_half_width, 0.0, 0.0])
    leg = 0.5 * (np.linalg.norm(l_ankle - l_hip) + np.linalg.norm(r_ankle - r_hip))
    torso = float(neck[2] - pelvis[2])

    radii = _limb_radii(occ, grid, l_shoulder, l_wrist, r_shoulder, r_wrist, height)
    body = BodyDims(
        neck_to_head=neck_to_head, torso=torso, shoulder_half_width=shoulder_half_width,
        shoulder_drop=r["shoulder_drop"] * height, hip_half_width=hip_half_width, hip_drop=0.0,
        upper_arm=r["upper_arm_share"] * arm, forearm=(1 - r["upper_arm_share"]) * arm,
        thigh=r["thigh_share"] * leg, shin=(1 - r["thigh_share"]) * leg,
        hand_offset=hand_offset, hand_length=hand_length, foot_offset_down=foot_down,
        foot_offset_forward=forward, foot_length=(1.0 - r["ankle_from_heel_share"]) * foot_length_total,
        upper_arm_radius=radii[0], forearm_radius=radii[1],
        thigh_radius=r["thigh_radius"] * height, shin_radius=r["shin_radius"] * height,
        chest_half_width=chest_half_width, chest_half_depth=chest_half_depth, height=height, head_top=head_top,
    )
    # What the features measure directly (their triangulation, about a centimetre), what the hull measured (above),
    # and the rest from ratios of stature.
    feature_sd = 0.01
    measured.update(neck_to_head=feature_sd, upper_arm_radius=0.5 * vox[2], forearm_radius=0.5 * vox[2],
                    chest_half_width=vox[0] / math.sqrt(12), chest_half_depth=vox[1] / math.sqrt(12),
                    head_top=math.hypot(measured.get("height", RULE_SPREAD * height), feature_sd))
    uncertainty = {k: measured.get(k, RULE_SPREAD * v) for k, v in body.as_dict().items()}
    sources = {k: "measured" if k in measured else "rule" for k in uncertainty}
    sources["hip_drop"], uncertainty["hip_drop"] = "rule", 0.0  # the convention: the pelvis is the mid-hip
    if fixed:
        body = apply_fixed(body, fixed)
        for name in fixed_fields(fixed):
            uncertainty[name], sources[name] = 0.0, "given"
    log.info("body from the init pose: stature %.2f m, arm %.3f m, leg %.3f m, shoulders +-%.3f m, torso %.3f m",
             height, arm, leg, shoulder_half_width, torso)
    return BodyEstimate(body, uncertainty, sources)


def _limb_radii(occ: np.ndarray, grid: VoxelGrid, l_shoulder, l_wrist, r_shoulder, r_wrist, height: float
                ) -> tuple[float, float]:
    """Upper-arm and forearm radii from the init pose's horizontal arms: half the hull's vertical extent around the
    arm's axis (the front views see it), clamped to plausible ranges; the ratios where the hull shows nothing."""
    centres = [grid.axis_centres(a) for a in range(3)]
    vox = grid.voxel_size
    out = []
    for fraction, prior in (((0.3, 0.6), _RATIO["upper_arm_radius"]), ((0.6, 0.9), _RATIO["forearm_radius"])):
        extents = []
        for shoulder, wrist in ((l_shoulder, l_wrist), (r_shoulder, r_wrist)):
            for s in np.linspace(*fraction, 4):
                p = shoulder + s * (wrist - shoulder)
                ix = int(np.argmin(np.abs(centres[0] - p[0])))
                iy = np.abs(centres[1] - p[1]) <= vox[1]
                column = occ[ix, iy].any(axis=0) & (np.abs(centres[2] - p[2]) < 0.1 * height)
                if column.any():
                    extents.append(0.5 * (column.sum() * vox[2]))
        value = float(np.median(extents)) - 0.5 * vox[2] if extents else prior * height
        out.append(float(np.clip(value, 0.6 * prior * height, 1.6 * prior * height)))
    return out[0], out[1]
