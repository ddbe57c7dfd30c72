"""The per-frame fit of the two-layer skeleton (METHOD.md steps 8 to 10) and the whole-recording driver.

:class:`Fitter` keeps the state that carries from frame to frame (the feature filter, the torso's angles, each limb's
twist theta and whether it was bent), so :meth:`Fitter.fit_frame` runs live, frame by frame, as well as offline.
Each frame:

1. the features go through the causal motion filter (:mod:`vhcap.stages.motion_filter`, configured by
   :meth:`~vhcap.stages.motion_filter.FilterParams.for_fitter`): lost parts are predicted for a few frames, then held;
2. layer 1: the root is put at the head; the torso's yaw, pitch and roll are searched in the hull about their last
   values (:mod:`vhcap.fitter.torso`; ``TorsoParams(fit=False)`` keeps it upright, the paper's assumption), which
   places neck, pelvis, shoulders and hips as a rigid body hanging from the head; each shoulder-to-wrist and
   hip-to-ankle segment takes the measured length and the shortest rotation onto its target;
   a pair whose exchanged labels fill the hull clearly better, at this yaw and at yaws about it, in two frames
   running, is exchanged from then on (``FitParams.side_swap_gain``: a tracker swaps left and right while the person
   turns, and crossed limbs run through empty space; with one part of the pair lost, its label often sits on the
   other part, and that point is scored on both limbs);
3. layer 2 (:mod:`vhcap.fitter.layer2`): elbows and knees by the law of cosines, the twist searched in the hull for
   bent limbs, each search starting from the limb's last bend carried onto its new segment (theta's own reference
   swings round near the opposite of the rest direction); wrists and ankles come from the hand and foot centres and
   the chain's own lower bones;
4. the global bone rotations of the output skeleton (:mod:`vhcap.fitter.skeleton`) and, by forward kinematics from
   them, the 15 joints: ``joints.npz`` and ``pose.bvh`` therefore agree exactly.

A joint is *valid* when every feature it depends on was measured in this frame (the filter's status
:data:`vhcap.MEASURED`; the head for all joints, the hand or foot for its limb's middle and end joints). A limb whose
part is lost beyond the filter's prediction (:data:`vhcap.LOST`) holds its last pose relative to the torso.
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
from dataclasses import dataclass, field, replace

import numpy as np
import numpy.typing as npt

from vhcap import JOINT_NAMES, LOST, MEASURED, PART_NAMES
from vhcap.fitter.body import BodyDims
from vhcap.fitter.layer2 import (
    SEARCH_GLOBAL,
    SEARCH_LOCAL,
    SEARCH_NONE,
    Layer2Params,
    LimbResult,
    chain_count,
    chain_counts,
    fit_limbs,
    sample_cylinders,
    twist_of,
)
from vhcap.fitter.skeleton import (
    BONE,
    BONE_NAMES,
    JOINT_BONES,
    bone_frame,
    cross3,
    forward_kinematics,
    local_from_global,
    rest_skeleton,
    rotation_about,
)
from vhcap.fitter.torso import TorsoParams, fit_torso, torso_rotations, torso_samples
from vhcap.formats.grid import VoxelGrid
from vhcap.stages.motion_filter import FilterParams, TrackFilters

log = logging.getLogger(__name__)

J = {name: i for i, name in enumerate(JOINT_NAMES)}
_PART = {name: i for i, name in enumerate(PART_NAMES)}
#: Per limb (LIMB_NAMES order): the tracked part, the root / middle / end joints and bones, rest direction and
#: rest bend direction (world axes, the T-pose facing -y).
_LIMBS = (
    ("l_hand", "l_shoulder", "l_elbow", "l_wrist", "LeftArm", "LeftForeArm", "LeftHand", (1, 0, 0), (0, 1, 0)),
    ("r_hand", "r_shoulder", "r_elbow", "r_wrist", "RightArm", "RightForeArm", "RightHand", (-1, 0, 0), (0, 1, 0)),
    ("l_foot", "l_hip", "l_knee", "l_ankle", "LeftUpLeg", "LeftLeg", "LeftFoot", (0, 0, -1), (0, -1, 0)),
    ("r_foot", "r_hip", "r_knee", "r_ankle", "RightUpLeg", "RightLeg", "RightFoot", (0, 0, -1), (0, -1, 0)),
)
REST_DIR = np.array([limb[7] for limb in _LIMBS], np.float64)
REST_BEND = np.array([limb[8] for limb in _LIMBS], np.float64)
_REST_HINGE = np.cross(REST_DIR, REST_BEND)
_REST_FRAMES = bone_frame(REST_DIR, _REST_HINGE)
#: The foot bone's rest frame: forward, down, their cross product (columns).
_FOOT_REST = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]).T
#: The limbs tried straight (LIMB_NAMES indices): the legs. The arms too measured no better (2.30 -> 2.29 cm on the
#: studio body through vhcap process, elbows unchanged).
STRAIGHTEN_LIMBS = (2, 3)
#: The pairs whose labels the fit may exchange (``FitParams.side_swap_gain``): (part, part), (limb, limb).
_SIDE_PAIRS = (((_PART["l_hand"], _PART["r_hand"]), (0, 1)), ((_PART["l_foot"], _PART["r_foot"]), (2, 3)))
_SIDE_PAIR_NAMES = ("hands", "feet")
_TORSO_JOINTS = [J[n] for n in ("head", "neck", "pelvis", "l_shoulder", "r_shoulder", "l_hip", "r_hip")]


@dataclass(frozen=True)
class FitParams:
    layer2: Layer2Params = field(default_factory=Layer2Params)
    torso: TorsoParams = field(default_factory=TorsoParams)
    #: The fitter's configuration of the motion filter (see :meth:`FilterParams.for_fitter` for why it differs from
    #: the feature tracker's).
    filter: FilterParams = field(default_factory=FilterParams.for_fitter)
    #: False: no twist search (theta stays at its rest-bend prior): "without layer 2" in ``vhcap eval``.
    twist_search: bool = True
    #: Layer-2 samples inside a capsule along the torso of this fraction of its half-width count for nothing.
    torso_exclusion: float = 0.8
    fps: float = 30.0
    #: A knee bent more than this from its natural forward bend (theta from the rest bend, degrees) is searched again
    #: around the natural bend: a knee cannot point backwards, but the whole-circle search can find the standing
    #: leg's volume behind a lifted one (measured: knees 28-58 cm off in a stepping take). 0: no limit.
    knee_limit_deg: float = 100.0
    #: A leg whose layer-1 length is at least this fraction of its full length is also tried straight, and kept
    #: straight when that fills more of its samples: a hip a few centimetres low otherwise bends a straight standing
    #: leg's knee by 10 cm (d = 0.97 (a + b) puts the knee 10 cm off the line). 1: never.
    straighten_ratio: float = 0.9
    #: A leg whose target lies at or beyond its reach (the layer-1 length at least ``reach_from`` of the full length)
    #: is straight by the cosine law, whatever the hull shows. It is also tried with the ankle pulled in along the
    #: segment to these fractions of the full length, the knee bent forward, and bent when that fills more than
    #: ``reach_margin`` more of its samples: a knee bent by 20-25 degrees puts the ankle only 1.5-2.5 % nearer the
    #: hip, within the foot feature's error, so the chain came out straight with the knee 10-17 cm behind the true
    #: one (the tall body's right knee, a third of its frames). () turns it off.
    reach_bend: tuple[float, ...] = (0.985, 0.97, 0.955)
    reach_from: float = 0.995
    reach_margin: float = 0.02
    #: A pair's labels (the hands; the feet) are exchanged when the exchanged targets fill this much more of the two
    #: limbs' volume samples (the sum of both limbs' fractions; with one part measured, of the one limb's on the
    #: measured point) than the labelled ones, in ``side_swap_frames``
    #: frames in a row: a tracker that swapped left and right while the person turned crosses the fitted limbs
    #: through empty space, where the hull shows them uncrossed. The exchange holds (the motion filter's tracks
    #: exchanged with it) until the same evidence turns it back. 0: off.
    side_swap_gain: float = 0.3
    side_swap_frames: int = 2
    #: ... and than the labelled ones with the torso turned by each of these angles (degrees) about its axis: the
    #: fitted yaw lags a fast turn (by up to 105 degrees in CMU 131_01 when the yaw was searched over +-24 degrees a
    #: frame), and a hull that fits crossed limbs at the wrong yaw fits the labelled ones at the right yaw.
    side_swap_yaws_deg: tuple[float, ...] = (-45.0, -20.0, 20.0, 45.0)
    #: Nor in a fit's first seconds: the init pose gave the tracker its labels, and the torso's yaw is settling.
    side_swap_settle_s: float = 1.0
    #: Nor for two measured feet that stand apart in their natural order, the left one at least this far (metres)
    #: to the person's left of the right one: exchanged, they would stand crossed by as much. A hull fills crossed
    #: legs as well as straight ones where the fitted pelvis lies off to one side: live, on the heavy body walking
    #: CMU 131_01 with its feet near one line, the pelvis 5 cm off sideways, the exchanged feet filled the hull 0.34
    #: better in every turned yaw and the fit crossed the legs for 50 frames (MPJPE 4.66 -> 6.82 cm). The tracker's
    #: real swaps that the exchange undoes left the labelled feet crossed (CMU 131_01 charcoal_navy and
    #: cap_stripes_webcam, offline and live: the same figures for any value from 0.05 to 0.15; 0.2 lets the heavy
    #: body's through). Hands cross often, and are not held to it.
    side_swap_cross_m: float = 0.1


@dataclass(frozen=True)
class FitResult:
    """One fitted frame. Joints in :data:`vhcap.JOINT_NAMES` order, world metres."""

    joints: npt.NDArray[np.float64]  # (15, 3)
    valid: npt.NDArray[np.bool_]  # (15,)
    global_rotations: npt.NDArray[np.float64]  # (B, 3, 3) world_from_bone relative to the rest pose, BONE_NAMES
    pelvis: npt.NDArray[np.float64]  # (3,) the BVH root
    theta: npt.NDArray[np.float64]  # (4,) layer-2 twist per limb (LIMB_NAMES), radians
    bent: npt.NDArray[np.bool_]  # (4,) limbs noticeably bent (searched)
    torso_angles: npt.NDArray[np.float64]  # (3,) yaw, pitch, roll, radians
    filled: npt.NDArray[np.float64]  # (4,) fraction of each limb's samples in the hull
    features: npt.NDArray[np.float64]  # (5, 3) the filtered features used
    feature_status: npt.NDArray[np.int8]  # (5,) vhcap.MEASURED / PREDICTED / LOST (the motion filter's)

    @property
    def local_rotations(self) -> npt.NDArray[np.float64]:
        return local_from_global(self.global_rotations)


class Fitter:
    """The per-frame fit, with its state. ``Fitter(body, grid, params).fit_frame(occupancy, features3d,
    confidence3d)`` -> :class:`FitResult`; see the module docstring."""

    def __init__(self, body: BodyDims, grid: VoxelGrid, params: FitParams | None = None) -> None:
        self.body = body
        self.grid = grid
        self.params = params or FitParams()
        self.rest = rest_skeleton(body)
        b = body
        lp = self.params.layer2
        radii = ((b.upper_arm_radius, b.forearm_radius),) * 2 + ((b.thigh_radius, b.shin_radius),) * 2
        self.samples = np.ascontiguousarray(np.stack([
            sample_cylinders(lp.samples, r, radius_fraction=lp.radius_fraction, span=lp.bone_span) for r in radii]))
        self.torso_samples = np.ascontiguousarray(torso_samples(body, self.params.torso))
        self.lengths = np.array([[b.upper_arm, b.forearm]] * 2 + [[b.thigh, b.shin]] * 2)
        self.part_offsets = np.array([[b.hand_offset, 0.0]] * 2 + [[b.foot_offset_down, b.foot_offset_forward]] * 2)
        self.filter = TrackFilters(len(PART_NAMES), self.params.fps, self.params.filter)
        mode = SEARCH_NONE
        if self.params.twist_search:
            mode = SEARCH_GLOBAL if lp.global_steps > 0 else SEARCH_LOCAL
        self.search = np.full(4, mode, np.int8)
        self.reset()

    def reset(self) -> None:
        """Forget the motion so far (the next frame starts from the init pose)."""
        self.filter = TrackFilters(len(PART_NAMES), self.params.fps, self.params.filter)
        self.torso_angles = np.zeros(3)
        self.theta = np.zeros(4)
        self.was_bent = np.zeros(4, bool)
        # Each limb's last segment direction and bend direction, in the torso's frame (NaN before the first fit).
        self.limb_dir = np.full((4, 3), np.nan)
        self.limb_bend = np.full((4, 3), np.nan)
        self.previous: FitResult | None = None
        self.frames = 0
        #: The fit's order of the tracker's parts (PART_NAMES indices; see ``FitParams.side_swap_gain``), and per pair
        #: how many frames in a row the exchanged labels filled the hull better.
        self.part_order = np.arange(len(PART_NAMES))
        self.side_evidence = np.zeros(len(_SIDE_PAIRS), np.int64)

    # -- the steps ------------------------------------------------------------------------------------------------

    def layer1(self, head: npt.NDArray[np.float64], torso_angles: npt.NDArray[np.float64]
               ) -> tuple[npt.NDArray[np.float64], dict[str, npt.NDArray[np.float64]]]:
        """The torso's rotation and its joints hanging from the root at ``head``: a chain of 4x4 transforms, root
        (head) -> neck -> pelvis -> hips, neck -> shoulders. Returns (world_from_torso (3, 3), joints by name)."""
        b = self.body
        r = torso_rotations(*torso_angles)
        root = np.eye(4)
        root[:3, :3], root[:3, 3] = r, head  # world_from_head: the root's rotation is the torso's
        neck = root @ _translation((0.0, 0.0, -b.neck_to_head))
        pelvis = neck @ _translation((0.0, 0.0, -b.torso))
        joints = {
            "head": root[:3, 3], "neck": neck[:3, 3], "pelvis": pelvis[:3, 3],
            "l_shoulder": (neck @ _translation((b.shoulder_half_width, 0.0, -b.shoulder_drop)))[:3, 3],
            "r_shoulder": (neck @ _translation((-b.shoulder_half_width, 0.0, -b.shoulder_drop)))[:3, 3],
            "l_hip": (pelvis @ _translation((b.hip_half_width, 0.0, -b.hip_drop)))[:3, 3],
            "r_hip": (pelvis @ _translation((-b.hip_half_width, 0.0, -b.hip_drop)))[:3, 3],
        }
        return r, joints

    def fit_frame(self, occupancy: npt.NDArray[np.bool_] | None, features3d: npt.ArrayLike,
                  confidence3d: npt.ArrayLike | None = None) -> FitResult:
        """Fit one frame: ``occupancy`` the hull (bool of ``grid.shape``, or None when no hull was made),
        ``features3d`` (5, 3) PART_NAMES order with NaN where lost, ``confidence3d`` (5,)."""
        features = np.asarray(features3d, np.float64)
        if features.shape != (len(PART_NAMES), 3):
            raise ValueError(f"fit_frame: features3d must have shape (5, 3), got {features.shape}")
        have_hull = occupancy is not None
        if have_hull:
            occupancy = self.grid.check_occupancy(occupancy, "fit_frame: occupancy")
            have_hull = bool(occupancy.any())
        features = features[self.part_order]
        if confidence3d is not None:
            confidence3d = np.asarray(confidence3d, np.float64)[self.part_order]
        parts, status, _ = self.filter.step(features, confidence=confidence3d)
        self.frames += 1
        prev = self.previous
        if status[_PART["head"]] == LOST:
            if prev is None:
                return self._empty(parts, status)
            held = FitResult(**{**prev.__dict__, "valid": np.zeros(len(JOINT_NAMES), bool), "features": parts,
                                "feature_status": status})
            self.previous = held
            return held
        head = parts[_PART["head"]]
        p = self.params
        if have_hull and p.torso.fit:
            angles, _ = fit_torso(occupancy, self.grid, head, self.torso_samples, self.torso_angles, p.torso,
                                  self.body)
        else:
            angles = self.torso_angles.copy() if p.torso.fit else np.zeros(3)
        # The search runs in the hull's own yaw, which the camera layout skews (TorsoParams.yaw_offset_deg); the
        # body is turned back by the skew, and the state carries the search's value on.
        offset = math.radians(p.torso.yaw_offset_deg) if p.torso.fit else 0.0
        angles = angles.copy()
        angles[0] -= offset
        r_torso, layer1 = self.layer1(head, angles)
        roots = np.stack([layer1[limb[1]] for limb in _LIMBS])
        left = r_torso[:, 0]
        side_ref = np.stack([left] * 4)
        radius = p.torso_exclusion * min(self.body.chest_half_width, self.body.chest_half_depth * 1.5)
        torso_capsule = (layer1["pelvis"] + r_torso @ np.array([0.0, 0.0, 0.1 * self.body.torso]),
                         layer1["neck"] - r_torso @ np.array([0.0, 0.0, 0.05 * self.body.torso]), radius)
        targets = self._targets(parts, status, roots, r_torso, have_hull)
        fit = functools.partial(fit_limbs, occupancy if have_hull else np.zeros(self.grid.shape, bool), self.grid,
                                roots=roots, side_ref=side_ref, part_offsets=self.part_offsets, lengths=self.lengths,
                                was_bent=self.was_bent, samples=self.samples, params=p.layer2, torso=torso_capsule)
        limbs = fit(**targets)
        if p.side_swap_gain > 0 and have_hull and self._exchange_sides(fit, limbs, targets, parts, status, roots,
                                                                       r_torso, layer1):
            targets = self._targets(parts, status, roots, r_torso, have_hull)
            limbs = fit(**targets)
        limb_parts, search = targets["parts"], targets["search"]
        carry = (search != SEARCH_NONE) & np.isfinite(self.limb_bend).all(axis=1)
        segments = limbs.end - roots
        if carry.any():  # report theta in the usual frame (from the rest bend)
            theta = limbs.theta.copy()
            theta[carry] = twist_of(limbs.bend[carry], segments[carry], REST_DIR[carry], REST_BEND[carry])
            limbs = replace(limbs, theta=theta)
        limbs = self._unflip_knees(limbs, occupancy if have_hull else None, roots, limb_parts, side_ref,
                                   torso_capsule)
        limbs = self._straighten_legs(limbs, occupancy if have_hull else None, roots, torso_capsule)
        limbs = self._bend_reached_legs(limbs, occupancy if have_hull else None, roots, torso_capsule, r_torso)
        segments = limbs.end - roots
        self.limb_dir = (segments / np.linalg.norm(segments, axis=1, keepdims=True)) @ r_torso
        self.limb_bend = limbs.bend @ r_torso
        self.theta = limbs.theta
        if p.torso.fit and p.torso.knee_yaw_gain > 0 and have_hull:
            angles = angles.copy()
            angles[0] += p.torso.knee_yaw_gain * self._knee_yaw_error(limbs, angles[0])
        self.was_bent = limbs.bent & (search != SEARCH_NONE) | (self.was_bent & (search == SEARCH_NONE))
        self.torso_angles = angles.copy()
        self.torso_angles[0] += offset
        rotations = self._global_rotations(r_torso, roots, limbs, left)
        world_from_bone = forward_kinematics(self.rest, local_from_global(rotations)[None], layer1["pelvis"][None])[0]
        joints = world_from_bone[JOINT_BONES, :3, 3]
        valid = np.ones(len(JOINT_NAMES), bool)
        if status[_PART["head"]] != MEASURED:
            valid[:] = False
        for k, limb in enumerate(_LIMBS):
            if status[_PART[limb[0]]] != MEASURED:
                valid[[J[limb[2]], J[limb[3]]]] = False
        features_used = parts.copy()
        for k, limb in enumerate(_LIMBS):
            features_used[_PART[limb[0]]] = limb_parts[k]
        result = FitResult(joints=joints, valid=valid, global_rotations=rotations, pelvis=layer1["pelvis"].copy(),
                           theta=limbs.theta.copy(), bent=limbs.bent.copy(), torso_angles=angles.copy(),
                           filled=limbs.filled.copy(), features=features_used, feature_status=status)
        self.previous = result
        return result

    def _targets(self, parts, status, roots, r_torso, have_hull) -> dict[str, np.ndarray]:
        """Layer 2's per-limb inputs from the filtered parts: ``parts`` (each limb's target: a lost part's last
        target carried with the torso, a part never seen the limb hung straight), ``search`` (none for those) and
        the carried ``rest_dir``, ``rest_bend`` and ``theta_prev``."""
        prev = self.previous
        limb_parts = np.stack([parts[_PART[limb[0]]] for limb in _LIMBS])
        search = self.search.copy() if have_hull else np.zeros(4, np.int8)
        lost = np.array([status[_PART[limb[0]]] == LOST or not np.isfinite(limb_parts[k]).all()
                         for k, limb in enumerate(_LIMBS)])
        if prev is not None and lost.any():
            r_prev = torso_rotations(*prev.torso_angles)
            for k in np.flatnonzero(lost):
                prev_root = prev.joints[J[_LIMBS[k][1]]]
                prev_part = prev.features[_PART[_LIMBS[k][0]]]
                if np.isfinite(prev_part).all():
                    limb_parts[k] = roots[k] + r_torso @ r_prev.T @ (prev_part - prev_root)
                search[k] = SEARCH_NONE
        for k in np.flatnonzero(~np.isfinite(limb_parts).all(axis=1)):  # never seen: hang the limb straight
            limb_parts[k] = roots[k] + r_torso @ REST_DIR[k] * (self.lengths[k].sum() + self.part_offsets[k, 0])
            search[k] = SEARCH_NONE
        # A searched limb starts from its last bend carried onto this frame's segment (the shortest rotation from the
        # last segment, both moved with the torso), not from its last theta: theta is measured from the rest bend
        # carried from the rest direction, which swings round fast where a segment nears the opposite of the rest
        # direction (a right arm pointing to the world's +x when the person has turned), so the same theta there
        # means a different elbow from one frame to the next and the local search would start on the wrong side.
        rest_dir, rest_bend, theta_prev = REST_DIR.copy(), REST_BEND.copy(), self.theta.copy()
        carry = (search != SEARCH_NONE) & np.isfinite(self.limb_bend).all(axis=1)
        rest_dir[carry] = self.limb_dir[carry] @ r_torso.T
        rest_bend[carry] = self.limb_bend[carry] @ r_torso.T
        theta_prev[carry] = 0.0
        return {"parts": limb_parts, "search": search, "rest_dir": rest_dir, "rest_bend": rest_bend,
                "theta_prev": theta_prev}

    def _exchange_sides(self, fit, limbs: LimbResult, targets: dict[str, np.ndarray], parts, status, roots, r_torso,
                        layer1) -> bool:
        """Count the frames in which a pair's exchanged labels fill the hull clearly better (``side_swap_gain``), and
        exchange them in ``parts``, ``status``, the filter and :attr:`part_order` once they make ``side_swap_frames``
        in a row; True if any pair was exchanged (the caller then rebuilds the limbs' targets).

        With both parts measured, the pair's two limbs are scored together, each on the other's target. With one
        measured and the other not (lost, or predicted), the measured point is scored on its own limb and on the
        other: a tracker that lost one hand often reports the other hand's blob under its label. Two measured feet
        that the exchange would cross (``side_swap_cross_m``) are not exchanged."""
        p = self.params
        limb_parts, search = targets["parts"], targets["search"]
        measured = status == MEASURED
        scored: dict[int, tuple[int, int, bool]] = {}  # pair -> (its limb measured, the other, both measured)
        if self.frames > p.side_swap_settle_s * p.fps:
            for k, ((i, j), (a, b)) in enumerate(_SIDE_PAIRS):
                if measured[i] and measured[j] and search[a] != SEARCH_NONE and search[b] != SEARCH_NONE:
                    scored[k] = (a, b, True)
                elif measured[i] != measured[j]:
                    own, other = (a, b) if measured[i] else (b, a)
                    if search[own] != SEARCH_NONE:
                        scored[k] = (own, other, False)
        self.side_evidence[[k for k in range(len(_SIDE_PAIRS)) if k not in scored]] = 0
        if not scored:
            return False
        swapped_parts, swapped_search = limb_parts.copy(), search.copy()
        for own, other, both in scored.values():
            swapped_parts[other] = limb_parts[own]
            if both:
                swapped_parts[own] = limb_parts[other]
            else:  # the measured point on the other limb, searched there like any measured one
                swapped_search[other] = self.search[other]
        exchanged = fit(**{**targets, "parts": swapped_parts, "search": swapped_search})

        def labelled(result: LimbResult, k: int) -> float:
            own, other, both = scored[k]
            return float(result.filled[own] + (result.filled[other] if both else 0.0))

        def swapped(k: int) -> float:
            own, other, both = scored[k]
            return float(exchanged.filled[other] + (exchanged.filled[own] if both else 0.0))

        gains = {k: swapped(k) - labelled(limbs, k) for k in scored}
        feet = _SIDE_PAIR_NAMES.index("feet")
        if feet in scored and scored[feet][2]:
            a, b = _SIDE_PAIRS[feet][1]
            if float((limb_parts[a] - limb_parts[b]) @ r_torso[:, 0]) > p.side_swap_cross_m:
                gains[feet] = 0.0  # exchanged, they would stand crossed (FitParams.side_swap_cross_m)
        if p.side_swap_yaws_deg and max(gains.values()) > p.side_swap_gain:
            # the labelled targets may fit better at another yaw: the exchanged ones must beat them there too
            centres = np.stack([layer1["neck"]] * 2 + [layer1["pelvis"]] * 2)
            for delta in np.radians(p.side_swap_yaws_deg):
                turn = rotation_about(r_torso[:, 2], float(delta))
                turned = fit(**{**targets, "roots": centres + (roots - centres) @ turn.T})
                gains = {k: min(g, swapped(k) - labelled(turned, k)) for k, g in gains.items()}
        changed = False
        for k, gain in gains.items():
            self.side_evidence[k] = self.side_evidence[k] + 1 if gain > p.side_swap_gain else 0
            if self.side_evidence[k] < p.side_swap_frames:
                continue
            self.side_evidence[k] = 0
            i, j = _SIDE_PAIRS[k][0]
            for array in (parts, status, self.part_order):
                array[[i, j]] = array[[j, i]]
            self.filter.swap(i, j)
            log.debug("frame %d: the %s exchanged (they fill the hull %.2f better)", self.frames,
                      _SIDE_PAIR_NAMES[k], gain)
            changed = True
        return changed

    def _unflip_knees(self, limbs: LimbResult, occupancy, roots, parts, side_ref, torso_capsule) -> LimbResult:
        """Search a knee bent backwards (``knee_limit_deg`` from its rest bend) again, locally about the natural
        bend; ``limbs.theta`` is measured from the rest bend here."""
        p = self.params
        if p.knee_limit_deg <= 0 or occupancy is None:
            return limbs
        flipped = np.zeros(4, bool)
        flipped[2:] = limbs.bent[2:] & (np.abs(limbs.theta[2:]) > math.radians(p.knee_limit_deg))
        if not flipped.any():
            return limbs
        search = np.where(flipped, SEARCH_LOCAL, SEARCH_NONE).astype(np.int8)
        again = fit_limbs(occupancy, self.grid, roots=roots, parts=parts, side_ref=side_ref,
                          part_offsets=self.part_offsets, lengths=self.lengths, rest_dir=REST_DIR, rest_bend=REST_BEND,
                          theta_prev=np.zeros(4), search=search, was_bent=np.ones(4, bool), samples=self.samples,
                          params=p.layer2, torso=torso_capsule)
        merged = {}
        for f in dataclasses.fields(LimbResult):
            mine, theirs = getattr(limbs, f.name), getattr(again, f.name)
            pick = flipped.reshape((4,) + (1,) * (mine.ndim - 1))
            merged[f.name] = np.where(pick, theirs, mine)
        return LimbResult(**merged)

    def _straighten_legs(self, limbs: LimbResult, occupancy, roots, torso_capsule) -> LimbResult:
        """Keep a nearly straight leg straight (its bones along the segment, the ankle where they reach) when the
        straight chain fills more of its volume samples than the cosine law's bent one."""
        ratio = self.params.straighten_ratio
        if ratio >= 1.0 or occupancy is None:
            return limbs
        full = self.lengths.sum(axis=1)
        out = None
        for k in STRAIGHTEN_LIMBS:
            d = float(limbs.length[k])
            if not ratio * full[k] <= d < full[k]:
                continue
            a, b = self.lengths[k]
            straight = chain_count(occupancy, self.grid, roots[k], limbs.target[k], (a * d / full[k], b * d / full[k]),
                                   limbs.bend[k], self.samples[k], torso_capsule)
            if straight <= limbs.filled[k] * self.samples.shape[1]:
                continue
            if out is None:
                out = {f.name: getattr(limbs, f.name).copy() for f in dataclasses.fields(LimbResult)}
            direction = (limbs.target[k] - roots[k]) / d
            out["middle"][k] = roots[k] + a * direction
            out["end"][k] = roots[k] + full[k] * direction
            out["filled"][k] = straight / self.samples.shape[1]
        return limbs if out is None else LimbResult(**out)

    def _bend_reached_legs(self, limbs: LimbResult, occupancy, roots, torso_capsule, r_torso) -> LimbResult:
        """Bend a leg that its target put at or beyond its reach, when a knee bent forward with the ankle pulled in
        along the segment (``reach_bend``) fills clearly more of its samples than the straight chain."""
        p = self.params
        if not p.reach_bend or occupancy is None:
            return limbs
        full = self.lengths.sum(axis=1)
        n = self.samples.shape[1]
        out = None
        for k in STRAIGHTEN_LIMBS:
            d = float(limbs.length[k])
            if d < p.reach_from * full[k]:
                continue
            direction = (limbs.target[k] - roots[k]) / d
            forward = r_torso @ REST_BEND[k]  # the knee's natural bend, the person's front
            bend = forward - (forward @ direction) * direction
            if np.linalg.norm(bend) < 1e-6:
                continue
            bend = bend / np.linalg.norm(bend)
            a, b = self.lengths[k]
            fractions = np.asarray(p.reach_bend, np.float64)
            counts = chain_counts(occupancy, self.grid, roots[k], roots[k] + np.outer(fractions * full[k], direction),
                                  (a, b), bend, self.samples[k], torso_capsule)
            i = int(np.argmax(counts))
            if counts[i] <= limbs.filled[k] * n + p.reach_margin * n:
                continue
            best, best_f = float(counts[i]), float(fractions[i])
            if out is None:
                out = {f.name: getattr(limbs, f.name).copy() for f in dataclasses.fields(LimbResult)}
            reach = best_f * full[k]
            cos_alpha = float(np.clip((a * a + reach * reach - b * b) / (2.0 * a * reach), -1.0, 1.0))
            out["middle"][k] = roots[k] + a * (cos_alpha * direction + math.sqrt(1.0 - cos_alpha ** 2) * bend)
            out["end"][k] = roots[k] + reach * direction
            out["bend"][k] = bend
            out["hinge"][k] = cross3(direction, bend)
            out["filled"][k] = best / n
            out["theta"][k] = float(twist_of(bend[None], direction[None], REST_DIR[k], REST_BEND[k])[0])
        return limbs if out is None else LimbResult(**out)

    def _knee_yaw_error(self, limbs: LimbResult, yaw: float) -> float:
        """The wrapped angle from the torso's front to the mean horizontal direction of the clearly bent knees."""
        ratio = self.params.torso.knee_ratio
        s = c = 0.0
        for k in (2, 3):
            if not limbs.bent[k] or limbs.length[k] > ratio * self.lengths[k].sum():
                continue
            bend = limbs.bend[k]
            weight = math.hypot(bend[0], bend[1])
            if weight < 0.5:
                continue
            knee_yaw = math.atan2(bend[0], -bend[1])  # the front at yaw psi is (sin psi, -cos psi, 0)
            if math.cos(knee_yaw - yaw) < math.cos(math.radians(self.params.torso.knee_gate_deg)):
                continue  # a knee found pointing sideways or back is a failed twist search, not a turn
            s += weight * math.sin(knee_yaw - yaw)
            c += weight * math.cos(knee_yaw - yaw)
        if s == 0.0 and c == 0.0:
            return 0.0
        return math.atan2(s, c)

    def _global_rotations(self, r_torso: np.ndarray, roots: np.ndarray, limbs: LimbResult, left: np.ndarray
                          ) -> np.ndarray:
        rotations = np.broadcast_to(np.eye(3), (len(BONE_NAMES), 3, 3)).copy()
        for name in ("Hips", "Spine", "Neck", "Head"):
            rotations[BONE[name]] = r_torso
        for k, limb in enumerate(_LIMBS):
            upper = _unit(limbs.middle[k] - roots[k])
            lower = _unit(limbs.end[k] - limbs.middle[k])
            hinge = limbs.hinge[k]
            rotations[BONE[limb[4]]] = bone_frame(upper, hinge) @ _REST_FRAMES[k].T
            lower_rot = bone_frame(lower, hinge) @ _REST_FRAMES[k].T
            rotations[BONE[limb[5]]] = lower_rot
            if k < 2:
                rotations[BONE[limb[6]]] = lower_rot  # the hand continues the forearm
            else:
                forward = _unit(cross3(lower, left))
                world = np.stack([forward, lower, cross3(forward, lower)], axis=-1)
                rotations[BONE[limb[6]]] = world @ _FOOT_REST.T
        return rotations

    def _empty(self, parts, status) -> FitResult:
        nan = np.full((len(JOINT_NAMES), 3), np.nan)
        return FitResult(joints=nan, valid=np.zeros(len(JOINT_NAMES), bool),
                         global_rotations=np.broadcast_to(np.eye(3), (len(BONE_NAMES), 3, 3)).copy(),
                         pelvis=np.full(3, np.nan), theta=self.theta.copy(), bent=np.zeros(4, bool),
                         torso_angles=self.torso_angles.copy(), filled=np.zeros(4), features=parts,
                         feature_status=status)


def _translation(t) -> np.ndarray:
    m = np.eye(4)
    m[:3, 3] = t
    return m


def _unit(v: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v)
    return v / n if n > 1e-12 else v


def measure_yaw_offset(body: BodyDims, grid: VoxelGrid, params: FitParams, hulls, features3d, confidence3d, *,
                       min_span_fraction: float = 0.8, settle_frames: int = 24, min_frames: int = 2) -> float | None:
    """The hull's skew of the torso's yaw (:attr:`vhcap.fitter.torso.TorsoParams.yaw_offset_deg`, degrees),
    measured on the init pose: its frames fitted with no offset, over and over until ``settle_frames`` have been
    fitted (the search starts facing the front and turns a degree or so a frame), then once more, the fitted yaw
    against the yaw of the line between the hands (the arms are horizontal, so that line is the shoulders' to the
    hands' accuracy: 1 cm over a 1.7 m span is 0.3 degrees); the median over the frames. None when fewer than
    ``min_frames`` frames hold both hands measured and at least ``min_span_fraction`` of the arm span apart, or
    without a hull."""
    if not params.torso.fit:
        return None
    # the init pose gave the tracker its labels: nothing to exchange (FitParams.side_swap_gain) in its frames
    fitter = Fitter(body, grid, dataclasses.replace(params, side_swap_gain=0.0, torso=dataclasses.replace(
        params.torso, yaw_offset_deg=0.0)))
    span = 2.0 * (body.shoulder_half_width + body.arm + body.hand_offset)
    differences = []
    n = sum(occ is not None for occ in hulls)
    passes = 1 + (-(-settle_frames // n) if n else 0)
    for last in [False] * (passes - 1) + [True]:
        for occ, feats, conf in zip(hulls, features3d, confidence3d):
            if occ is None:
                continue
            result = fitter.fit_frame(occ, feats, conf)
            hands = np.asarray(feats)[[_PART["l_hand"], _PART["r_hand"]]]
            line = hands[0] - hands[1]
            if (not last or not np.isfinite(line).all() or min(conf[_PART["l_hand"]], conf[_PART["r_hand"]]) <= 0
                    or np.hypot(line[0], line[1]) < min_span_fraction * span or not result.valid.any()):
                continue
            difference = result.torso_angles[0] - math.atan2(line[1], line[0])
            differences.append(math.atan2(math.sin(difference), math.cos(difference)))
    if len(differences) < min_frames:
        return None
    return float(math.degrees(np.median(differences)))
