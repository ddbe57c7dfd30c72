"""The feature pipeline's 3D half: from every view's 2D observation of head, hands and feet to the parts in 3D, and
what each view's trackers must correct (METHOD.md step 5).

One implementation for every path: the offline :class:`vhcap.stages.features.FeatureTracker` drives it with all views
at once, and the live server (:class:`vhcap.server.merge.LiveParts`) with what the clients send. The 2D half (the
views' CamShift trackers, :mod:`vhcap.stages.track`) runs where the frames are; :class:`PartSolver` needs only each
view's observation (centres, status, blob axis and elongation) and hands back, with the frame's 3D parts, the
corrections the views' trackers apply before their next frame (:data:`CORRECTION_COLUMNS`: swap two parts' labels,
restart a part at a pixel, or re-seat it there). Applied before the next frame, a correction has the same effect
whether the solver ran in the same process or on the server one trigger earlier.

Per frame (:meth:`PartSolver.solve`; the module notes of :mod:`vhcap.stages.features` give the reasons):

1. the part-swap check on hands and feet against the 3D predictions, and each view's labels set the way the chosen
   points say (corrections: swaps);
2. parts hidden behind another part by the predictions are no observation in the front views;
3. triangulation from the largest set of agreeing views, anchored in a front view, kept within the front pair's own
   uncertainty unless that point lies off the body (the frame's silhouettes offline, the merged hull live:
   :class:`SilhouetteBody`, :class:`HullBody`); nothing outside the capture box; two parts measured at one place
   are one, and no hand lies inside the head or out of the init pose's reach from it; a head's and a hand's tracks
   that exchanged labels are swapped back (the torso lies below the head);
4. the constant-velocity filter per part (:mod:`vhcap.stages.motion_filter`);
5. corrections: a view that disagreed with a measured point re-seats that part at its projection; a duplicate's
   trackers and a hidden part's restart;
6. part centres (``visible_offset``) and joints along each part's 3D axis, from the views' blob axes.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt

from vhcap import LOST, MEASURED, PART_NAMES, PREDICTED, REACQUIRED
from vhcap.calib import Camera
from vhcap.formats.grid import VoxelGrid
from vhcap.stages.motion_filter import TrackFilters
from vhcap.stages.track import ViewObservation, ViewTracker
from vhcap.stages.triangulate import (
    Triangulation,
    rays_in_world,
    triangulate,
    triangulate_consistent,
)

if TYPE_CHECKING:
    from vhcap.stages.features import FeatureParams

log = logging.getLogger(__name__)

_HEAD, _L_HAND, _R_HAND, _L_FOOT, _R_FOOT = range(len(PART_NAMES))
_HANDS, _FEET = (_L_HAND, _R_HAND), (_L_FOOT, _R_FOOT)

#: A correction is one row (float64) of these columns: the view (rig index), the kind, the part, the other part (a
#: swap's; else -1) and a pixel (u, v; NaN for none).
CORRECTION_COLUMNS = ("view", "kind", "part", "other", "u", "v")
#: Kinds: exchange two parts' labels and tracker state; restart a part's search about (u, v) (or, with NaN, from the
#: silhouette's extremities); re-seat a part at (u, v), predicting from there next frame.
SWAP, RESTART, RESEAT = 0, 1, 2
#: Confidence a view's part carries in the wire format (:class:`vhcap.formats.messages.ClientFrame`): tracked on,
#: re-acquired by a search, lost.
CONFIDENCE_MEASURED, CONFIDENCE_REACQUIRED = 1.0, 0.7
#: Pixel coordinates beyond this (either axis) are no observation (they come from the network).
MAX_PIXEL = 1e5
#: The head's support (:meth:`PartSolver._support`): a horizontal disc of 8 cm radius as its centre and eight points
#: on its rim, (9, 3) metres.
_RIM = np.linspace(0.0, 2.0 * np.pi, 8, endpoint=False)
_DISC = np.vstack([np.zeros((1, 3)), np.column_stack([0.08 * np.cos(_RIM), 0.08 * np.sin(_RIM), np.zeros(8)])])


def no_corrections() -> npt.NDArray[np.float64]:
    return np.zeros((0, len(CORRECTION_COLUMNS)), np.float64)


@dataclass(frozen=True)
class SolvedParts:
    """One frame's parts from every view. Views in rig order; PART_NAMES order."""

    observations: tuple[ViewObservation | None, ...]  # per view, relabelled by the swap check (None: not tracked)
    points_measured: npt.NDArray[np.float64]  # (5, 3) triangulated this frame, nan where no agreeing views
    views_used: npt.NDArray[np.bool_]  # (V, 5)
    reprojection_px: npt.NDArray[np.float64]  # (5,)
    points_visible: npt.NDArray[np.float64]  # (5, 3) filtered (or measured) visible-skin points, nan where lost
    points: npt.NDArray[np.float64]  # (5, 3) the parts' centres (visible_offset applied)
    status: npt.NDArray[np.int8]  # (5,) vhcap.MEASURED / PREDICTED / LOST (the motion filter's)
    confidence: npt.NDArray[np.float64]  # (5,) 0..1
    joints: npt.NDArray[np.float64]  # (5, 3) PART_JOINTS, nan where lost
    corrections: npt.NDArray[np.float64]  # (N, 6) CORRECTION_COLUMNS, to apply in order before the next frame


class PartSolver:
    """The parts' 3D state over a take: a motion filter per part, the last axes, the frame count.

    ``front``: the two views the person faces (the anchors of every triangulation); ``fps``: the cameras' rate (the
    motion filter's time step).
    """

    def __init__(self, cameras: Sequence[Camera], *, fps: float, params: FeatureParams,
                 front: tuple[int, int] = (0, 1)) -> None:
        self.cameras = tuple(cameras)
        self.params = params
        self.front = tuple(int(i) for i in front)
        self.fps = float(fps)
        self.filters = TrackFilters(len(PART_NAMES), self.fps, params.filter)
        self.frame = 0
        self._axes = np.full((len(PART_NAMES), 3), np.nan)  # last 3D axis per part (towards wrist / toes)
        self._last_points = np.full((len(PART_NAMES), 3), np.nan)
        self.forward = forward_direction(self.cameras, self.front)
        #: The init pose's longest head-to-hand distance and its head's height (metres; NaN before :meth:`start`).
        self.reach_m = float("nan")
        self.head_height_m = float("nan")

    def start(self, points_in_world: npt.ArrayLike) -> None:
        """Begin at the init pose's parts (5, 3) (the prediction without the filter)."""
        self._last_points = np.array(points_in_world, np.float64).reshape(len(PART_NAMES), 3)
        self.frame = 0
        self._measure_init_pose(self._last_points, need_both_hands=False)

    def _measure_init_pose(self, points: npt.NDArray[np.float64], *, need_both_hands: bool) -> None:
        """:attr:`reach_m` and :attr:`head_height_m` from the init pose's parts (5, 3); with ``need_both_hands``, only
        when the head and both hands are there."""
        reach = np.linalg.norm(points[list(_HANDS)] - points[_HEAD], axis=1)
        if need_both_hands and not np.isfinite(reach).all():
            return
        self.reach_m = float(np.max(reach)) if np.isfinite(reach).any() else float("nan")
        self.head_height_m = float(points[_HEAD, 2])

    def predicted(self) -> npt.NDArray[np.float64]:
        """(5, 3): where the parts' visible skin will be in the next frame, NaN where unknown."""
        return self.filters.predicted() if self.params.use_filter else self._last_points.copy()

    def front_guide(self, observations: Sequence[ViewObservation | None], predicted: npt.NDArray[np.float64],
                    tracked: Sequence[bool]) -> np.ndarray:
        """(5, 3): the 3D predictions corrected by this frame's front-pair points (the filter's update, previewed).

        A foot that steps towards the front cameras moves along their depth, where the front pair is weak but not
        blind; the prediction alone lags a step's acceleration by the time the side views, which follow it, lose the
        foot behind the other leg and take the other foot's blob (CMU 131_01, frames 196-200). Only where the front
        views' observations of the frame are at hand before the other views track (one process)."""
        a, b = self.front
        pixels = np.full((2, len(PART_NAMES), 2), np.nan)
        for i, c in enumerate((a, b)):
            if observations[c] is not None:
                pixels[i] = observations[c].centres_uv
        if self.params.occlusion_check:
            pixels[:, self._hidden(predicted, tracked)[[a, b]].any(axis=0)] = np.nan
        if not np.isfinite(pixels).all(axis=-1).all(axis=0).any():
            return predicted
        front = triangulate(pixels, [self.cameras[a], self.cameras[b]])
        return self.filters.preview(front.points_in_world, front.covariance)

    def solve(self, observations: Sequence[ViewObservation | None], *,
              predicted: npt.NDArray[np.float64] | None = None, body: Body | None = None) -> SolvedParts:
        """One frame: every view's observation (None for a view that is not tracked) -> its 3D parts and the views'
        corrections. ``predicted``: :meth:`predicted` as it stood before the views tracked (default: now).
        ``body``: the frame's silhouettes or hull (:class:`SilhouetteBody`, :class:`HullBody`), which a measured
        point must lie on (``FeatureParams.body_tolerance_m``); None: no such test."""
        p = self.params
        n_views, n_parts = len(self.cameras), len(PART_NAMES)
        if len(observations) != n_views:
            raise ValueError(f"solve: {len(observations)} observations for {n_views} views")
        if predicted is None:
            predicted = self.predicted()
        tracked = [ob is not None for ob in observations]
        corrections: list[tuple[float, ...]] = []
        observations = list(observations)
        if p.swap_check:
            observations = self._resolve_swaps(observations, predicted, corrections)
        hidden = self._hidden(predicted, tracked) if p.occlusion_check else np.zeros((n_views, n_parts), bool)
        pixels = np.full((n_views, n_parts, 2), np.nan)
        for c, ob in enumerate(observations):
            if ob is not None:
                pixels[c] = ob.centres_uv
        # A part hidden behind another in a view: what that view's tracker holds is the other part.
        pixels[hidden] = np.nan
        a, b = self.front
        front_tri = _expand(triangulate(pixels[[a, b]], [self.cameras[a], self.cameras[b]]), (a, b), n_views)
        if p.use_side_views:
            # A part both front views cannot see may be triangulated from the other views alone (their trackers
            # follow its 3D track, which the front views started).
            anchored = np.isfinite(pixels[[a, b]]).all(axis=-1).any(axis=0)
            if not p.unanchored_when_front_blind:
                anchored[:] = True
            every = triangulate_consistent(pixels, self.cameras, gate_px=p.gate_px, anchors=self.front,
                                           anchored=anchored, max_sigma_m=None)
            tri = self._agree_with_front(every, front_tri)
        else:
            every = tri = front_tri
        measured = tri.points_in_world.copy()
        lo, hi = np.asarray(p.capture_box[0]), np.asarray(p.capture_box[1])
        outside = np.isfinite(measured).all(axis=1) & ((measured < lo) | (measured > hi)).any(axis=1)
        measured[outside] = np.nan  # rays paired wrongly meet far away: that is no measurement
        if body is not None and p.body_tolerance_m > 0:
            tri = self._keep_on_body(tri, every, measured, body)
        if not self.reach_m > 0:
            # Not started from an init pose (the live server's solver, whose views started on their own): the views
            # start in the init pose, so its reach is that of the first frame that measures the head and both hands.
            self._measure_init_pose(measured, need_both_hands=True)
        duplicates = self._duplicates(measured, predicted) | self._beyond_reach(measured, predicted)
        measured[duplicates] = np.nan
        if body is not None and p.head_support > 0:
            hand = self._hand_under_the_head(measured, body)
            if hand is not None:
                measured[[_HEAD, hand]] = measured[[hand, _HEAD]]
                rows = np.full(len(PART_NAMES), -1)
                rows[[_HEAD, hand]] = hand, _HEAD
                tri = _with_rows(tri, tri, rows)
                self.filters.swap(_HEAD, hand)
                for c, ob in enumerate(observations):
                    if ob is not None:
                        observations[c] = swap_observation(ob, _HEAD, hand)
                        corrections.append((c, SWAP, _HEAD, hand, np.nan, np.nan))
        if p.use_filter:
            trusted = (tri.used.sum(axis=0) >= p.gate_free_views) if p.gate_free_views > 0 else None
            points, status, _ = self.filters.step(measured, tri.covariance, trusted=trusted)
        else:
            points = measured.copy()
            status = np.where(np.isfinite(measured).all(axis=1), MEASURED, LOST).astype(np.int8)
        self._feedback(observations, tri.used, points, status, corrections)
        self._restart_duplicates(observations, duplicates, predicted, corrections)
        for c, k in zip(*np.nonzero(hidden)):
            if observations[c] is not None and observations[c].status[k] != LOST:
                uv = self.cameras[c].project(points[k]) if np.isfinite(points[k]).all() else (np.nan, np.nan)
                corrections.append((c, RESTART, k, -1, *uv))
        self._last_points = np.where(np.isfinite(points), points, self._last_points)
        confidence = self._confidence(tri, status, sum(tracked))
        centres, joints = self._centres_and_joints(points, observations, tri.used)
        self.frame += 1
        rows = np.array(corrections, np.float64).reshape(-1, len(CORRECTION_COLUMNS))
        return SolvedParts(observations=tuple(observations), points_measured=measured, views_used=tri.used,
                           reprojection_px=tri.reprojection_px, points_visible=points, points=centres, status=status,
                           confidence=confidence, joints=joints, corrections=rows)

    # -- the steps ------------------------------------------------------------------------------------------------

    def _agree_with_front(self, tri, front_tri):
        """Where both front views see a part, the other views may sharpen its depth but not move it outside the front
        pair's own uncertainty (``front_agreement_chi2`` on the front-pair covariance): a side view's tracker between
        two feet agrees with the front rays (it only shifts the depth) and would otherwise carry the point off."""
        p = self.params
        rows = np.full(len(PART_NAMES), -1)
        for k in range(len(PART_NAMES)):
            front_point = front_tri.points_in_world[k]
            if not np.isfinite(front_point).all() or not np.isfinite(front_tri.covariance[k]).all():
                continue
            if not np.isfinite(tri.points_in_world[k]).all():
                continue
            cov = (p.filter.pixel_sigma ** 2) * front_tri.covariance[k] + (p.filter.min_sigma_m ** 2) * np.eye(3)
            delta = tri.points_in_world[k] - front_point
            if delta @ np.linalg.solve(cov, delta) > p.front_agreement_chi2:
                rows[k] = k
        return _with_rows(tri, front_tri, rows)

    def _keep_on_body(self, tri, every, measured, body):
        """Points (``measured``, in place) off the ``body`` are none, unless the point of all agreeing
        views (``every``, before the front pair's veto) is on it: then that one, with its views. Returns the
        triangulation the kept points came from."""
        tolerance = self.params.body_tolerance_m
        off = np.isfinite(measured).all(axis=1) & ~body.near(measured, tolerance)
        if not off.any():
            return tri
        other = every.points_in_world
        swap = off & np.isfinite(other).all(axis=1) & (np.abs(other - measured) > 1e-9).any(axis=1)
        if swap.any():
            swap &= body.near(np.where(swap[:, None], other, np.nan), tolerance)
        for k in np.flatnonzero(off):
            log.debug("frame %d: %s measured off the body at %s%s", self.frame, PART_NAMES[k],
                      np.round(measured[k], 3).tolist(), "; all agreeing views' point taken" if swap[k] else "")
        measured[off & ~swap] = np.nan
        if not swap.any():
            return tri
        measured[swap] = other[swap]
        return _with_rows(tri, every, np.where(swap, np.arange(len(swap)), -1))

    def _resolve_swaps(self, observations, predicted, corrections):
        """The part-swap check: for each pair (hands, feet) whose 3D tracks both predict, triangulate the pair as
        labelled and with the labels exchanged in every view; when the exchanged labels land much nearer the two
        predictions, the trackers swapped parts (after the parts crossed or touched) and are swapped back. Then, per
        view, each pair's labels are set to the ones nearer the projections of the chosen 3D points, so that a view
        that swapped alone is corrected too. Returns the observations, relabelled where needed."""
        p = self.params
        cams = self.cameras
        out = list(observations)
        tracked = [c for c, ob in enumerate(out) if ob is not None]
        if len(tracked) < 2:
            return out
        anchors = self.front if p.use_side_views else ()
        views = tracked if p.use_side_views else [c for c in tracked if c in self.front]
        pairs = [pair for pair in (_HANDS, _FEET) if np.isfinite(predicted[list(pair)]).all()]
        if not pairs:
            return out
        # Every pair as labelled and crossed, in one triangulation (each point's views are chosen on their own).
        pixels = np.full((len(cams), 4 * len(pairs), 2), np.nan)
        for c in views:
            for i, (pa, pb) in enumerate(pairs):
                pixels[c, 4 * i: 4 * i + 4] = out[c].centres_uv[[pa, pb, pb, pa]]
        solved = triangulate_consistent(pixels, cams, gate_px=p.gate_px, anchors=anchors).points_in_world
        targets = []
        for i, (pa, pb) in enumerate(pairs):
            costs, points = [], []
            for crossed in (False, True):
                pts = solved[4 * i + 2 * crossed: 4 * i + 2 * crossed + 2]
                err = np.linalg.norm(pts - predicted[[pa, pb]], axis=1)
                costs.append(float(np.sum(np.where(np.isfinite(err), np.minimum(err, p.swap_cap_m), p.swap_cap_m))))
                points.append(pts)
            crossed = costs[1] < p.swap_ratio * costs[0] and costs[0] - costs[1] > p.swap_margin_m
            target = points[1] if crossed else points[0]
            targets.append(np.where(np.isfinite(target), target, predicted[[pa, pb]]))
        targets_in_world = np.concatenate(targets)  # (2 * pairs, 3)
        for c in views:
            uv_all = None
            for i, (pa, pb) in enumerate(pairs):
                ob = out[c]
                if ob.status[pa] == LOST or ob.status[pb] == LOST:
                    continue
                if uv_all is None:  # every pair's targets in this view at once
                    uv_all = cams[c].project(targets_in_world)
                uv = uv_all[2 * i: 2 * i + 2]
                here = ob.centres_uv[[pa, pb]]
                straight = np.hypot(*(here - uv).T).sum()
                other = np.hypot(*(here[::-1] - uv).T).sum()
                if other < p.swap_ratio * straight and straight - other > p.swap_margin_px:
                    out[c] = swap_observation(ob, pa, pb)
                    corrections.append((c, SWAP, pa, pb, np.nan, np.nan))
                    log.debug("frame %d: %s and %s swapped back in camera %r", self.frame, PART_NAMES[pa],
                              PART_NAMES[pb], cams[c].name)
        return out

    def _hidden(self, predicted, tracked) -> np.ndarray:
        """(V, 5) bool: by the 3D predictions, part k is hidden in view c behind another part j -- its projection lies
        within ``occlusion_fraction`` of its own image radius of j's and it is ``occlusion_depth_m`` further away
        (a foot behind the other one in the front views, as the person walks across them)."""
        p = self.params
        n_views, n_parts = len(self.cameras), len(PART_NAMES)
        hidden = np.zeros((n_views, n_parts), bool)
        have = np.isfinite(predicted).all(axis=1)
        if have.sum() < 2:
            return hidden
        radius_m = np.asarray(p.part_radius_m)
        for c, cam in enumerate(self.cameras):
            if not tracked[c] or (p.occlusion_front_only and c not in self.front):
                continue
            uv = np.full((n_parts, 2), np.nan)
            depth = np.full(n_parts, np.nan)
            uv[have] = cam.project(predicted[have])
            depth[have] = cam.depth(predicted[have])
            for k in np.flatnonzero(have):
                radius_px = radius_m[k] * cam.matrix[0, 0] / max(depth[k], 1e-6)
                for j in np.flatnonzero(have):
                    if j == k or depth[k] - depth[j] < p.occlusion_depth_m:
                        continue
                    if np.hypot(*(uv[k] - uv[j])) < p.occlusion_fraction * radius_px:
                        hidden[c, k] = True
        return hidden

    def _duplicates(self, measured, predicted) -> np.ndarray:
        """Parts measured at one place (closer than ``min_separation_m``: two trackers on one blob in every view) are
        one part: the other one, further from its own prediction (or with none), is no measurement; a hand closer to
        the head than ``head_hand_separation_m`` is none. (5,) bool."""
        p = self.params
        out = np.zeros(len(PART_NAMES), bool)
        ok = np.isfinite(measured).all(axis=1)
        for i in range(len(PART_NAMES)):
            for j in range(i + 1, len(PART_NAMES)):
                if not (ok[i] and ok[j]) or out[i] or out[j]:
                    continue
                if i == _HEAD and j in _HANDS:  # a hand inside the head is on the face's blob
                    if np.linalg.norm(measured[i] - measured[j]) < p.head_hand_separation_m:
                        out[j] = True
                    continue
                if np.linalg.norm(measured[i] - measured[j]) >= p.min_separation_m:
                    continue
                di = np.linalg.norm(measured[i] - predicted[i]) if np.isfinite(predicted[i]).all() else np.inf
                dj = np.linalg.norm(measured[j] - predicted[j]) if np.isfinite(predicted[j]).all() else np.inf
                out[j if dj >= di else i] = True
        return out

    def _support(self, points, body) -> np.ndarray:
        """(N,) the fraction of the shoulder discs below each point (``FeatureParams.head_support``) in the body."""
        scale = self.head_height_m if self.head_height_m > 0 else 1.5
        offsets = np.vstack([_DISC - (0.0, 0.0, f * scale) for f in (0.18, 0.23)])  # (18, 3)
        samples = np.asarray(points, np.float64)[:, None] + offsets[None]
        return body.inside(samples.reshape(-1, 3)).reshape(len(points), -1).mean(axis=1)

    def _hand_under_the_head(self, measured, body) -> int | None:
        """The hand whose point, and not the head's, has the torso below it (see ``FeatureParams.head_support``):
        the two tracks exchanged labels. None when the head's point stands on a torso or no hand's does."""
        p = self.params
        ok = np.isfinite(measured).all(axis=1)
        if ok[_HEAD]:
            hands = [k for k in _HANDS if ok[k] and measured[k, 2] > measured[_HEAD, 2] - 0.35]
        else:
            # The head lost and a hand's track where the head was: the hand's tracker took the head's blob.
            last = self._last_points[_HEAD]
            hands = [k for k in _HANDS if ok[k] and np.linalg.norm(measured[k] - last) < 0.2]
        if not hands:
            return None
        head = self._support(measured[[_HEAD]], body)[0] if ok[_HEAD] else 0.0
        if head >= p.head_support:  # the common case: one look below the head
            return None
        support = np.concatenate([[head], self._support(measured[hands], body)])
        best = int(np.argmax(support[1:]))
        if support[1 + best] < max(2.0 * p.head_support, 2.0 * support[0]):
            return None
        log.debug("frame %d: the head's point has %.0f %% of a torso below it, %s's %.0f %%: swapped", self.frame,
                  100 * support[0], PART_NAMES[hands[best]], 100 * support[1 + best])
        return hands[best]

    def _beyond_reach(self, measured, predicted) -> np.ndarray:
        """Hands measured further from the head (measured, else predicted) than ``hand_reach_factor`` times the init
        pose's reach: a hand tracker on a foot's blob, not the hand. (5,) bool."""
        out = np.zeros(len(PART_NAMES), bool)
        limit = self.params.hand_reach_factor * self.reach_m
        if not limit > 0:
            return out
        head = measured[_HEAD] if np.isfinite(measured[_HEAD]).all() else predicted[_HEAD]
        if not np.isfinite(head).all():
            return out
        for k in _HANDS:
            if np.isfinite(measured[k]).all() and np.linalg.norm(measured[k] - head) > limit:
                out[k] = True
                log.debug("frame %d: %s measured %.2f m from the head, beyond the reach %.2f m", self.frame,
                          PART_NAMES[k], np.linalg.norm(measured[k] - head), limit)
        return out

    def _restart_duplicates(self, observations, duplicates, predicted, corrections) -> None:
        """The trackers of a part dropped as a duplicate (or out of reach) search afresh (about its prediction, if it
        has one) in every view where they sit on the other part."""
        for k in np.flatnonzero(duplicates):
            for c, ob in enumerate(observations):
                if ob is None or ob.status[k] == LOST:
                    continue
                uv = self.cameras[c].project(predicted[k]) if np.isfinite(predicted[k]).all() else (np.nan, np.nan)
                corrections.append((c, RESTART, k, -1, *uv))

    def _feedback(self, observations, used, points, status, corrections) -> None:
        """A view whose observation of a part disagreed with the views that triangulated it re-seats that part's
        tracker at the projection of the 3D point next frame (it holds another part or clutter)."""
        for c, ob in enumerate(observations):
            if ob is None:
                continue
            for k in range(len(PART_NAMES)):
                if status[k] != MEASURED or used[c, k] or ob.status[k] == LOST:
                    continue
                corrections.append((c, RESEAT, k, -1, *self.cameras[c].project(points[k])))

    def _confidence(self, tri, status, n_views: int) -> np.ndarray:
        used = tri.used.sum(axis=0)
        err = np.nan_to_num(tri.reprojection_px, nan=np.inf)
        conf = (used / max(n_views, 1)) * np.exp(-((err / max(self.params.gate_px, 1e-6)) ** 2))
        conf = np.where(status == MEASURED, conf, np.where(status == PREDICTED, 0.25 * conf.clip(0, 1), 0.0))
        return np.clip(np.nan_to_num(conf), 0.0, 1.0)

    # -- centres and joints -----------------------------------------------------------------------------------------

    def _centres_and_joints(self, visible: np.ndarray, observations, used: np.ndarray
                            ) -> tuple[np.ndarray, np.ndarray]:
        """Part centres and joints (both (5, 3)) from the visible-skin points, along each part's axis."""
        p = self.params
        up = np.array([0.0, 0.0, 1.0])
        centres = np.full_like(visible, np.nan)
        joints = np.full_like(visible, np.nan)
        head = visible[_HEAD]
        shoulder_guess = head - 0.25 * up if np.isfinite(head).all() else None
        planes = self._axis_planes(observations)
        for k in range(len(PART_NAMES)):
            if not np.isfinite(visible[k]).all():
                continue
            along, lift = p.visible_offset[k]
            if k == _HEAD:
                centres[k] = visible[k] - lift * up
                joints[k] = centres[k]
                continue
            axis = self._part_axis(k, observations, used[:, k], planes)
            if axis is None and np.isfinite(self._axes[k]).all():
                axis = self._axes[k]
            if k in _HANDS:
                # Towards the finger tips: away from the shoulder where that is clear (the axis within 60 degrees of
                # the line from the shoulder), else the side the last frame's axis was on.
                away = visible[k] - shoulder_guess if shoulder_guess is not None else -up
                away = away / max(np.linalg.norm(away), 1e-9)
                if axis is None:
                    axis = away
                else:
                    last = self._axes[k]
                    if abs(axis @ away) >= 0.5 or not np.isfinite(last).all():
                        axis = axis if axis @ away >= 0 else -axis
                    else:
                        axis = axis if axis @ last >= 0 else -axis
                self._axes[k] = axis
                centres[k] = visible[k] - along * axis - lift * up
                joints[k] = centres[k] - p.hand_centre_to_wrist * axis
            else:
                # Towards the toes: forward (and down, as a standing foot slopes from ankle to toes).
                if axis is None:
                    axis = self.forward - p.foot_slope * up
                    axis /= np.linalg.norm(axis)
                elif axis @ self.forward < 0:
                    axis = -axis
                last = self._axes[k]
                if p.foot_axis_follow < 1 and np.isfinite(last).all():
                    axis = (1.0 - p.foot_axis_follow) * last + p.foot_axis_follow * axis
                    axis /= max(np.linalg.norm(axis), 1e-9)
                self._axes[k] = axis
                back, rise = p.foot_centre_to_ankle
                centres[k] = visible[k] - along * axis - lift * up
                joints[k] = centres[k] - back * axis + rise * up
        return centres, joints

    def _axis_planes(self, observations) -> np.ndarray:
        """(V, 5, 3): per view and part, the unit normal of the plane through the camera centre and the blob's 2D
        axis (NaN where the part is lost or round there): one undistortion per view for all its parts."""
        p = self.params
        n_parts = len(PART_NAMES)
        ends = np.full((len(self.cameras), 2 * n_parts, 2), np.nan)
        for c, ob in enumerate(observations):
            if ob is None:
                continue
            with np.errstate(invalid="ignore"):
                usable = (ob.status != LOST) & (ob.elongation >= p.min_elongation)
            ends[c, :n_parts][usable] = (ob.centres_uv - 2.0 * ob.axis_uv)[usable]
            ends[c, n_parts:][usable] = (ob.centres_uv + 2.0 * ob.axis_uv)[usable]
        if not np.isfinite(ends).any():
            return np.full((len(self.cameras), n_parts, 3), np.nan)
        rays = rays_in_world(ends, self.cameras)
        normal = np.cross(rays[:, :n_parts], rays[:, n_parts:])
        n = np.linalg.norm(normal, axis=-1, keepdims=True)
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(n >= 1e-12, normal / n, np.nan)

    def _part_axis(self, k: int, observations, used: np.ndarray, planes: np.ndarray | None = None
                   ) -> np.ndarray | None:
        """The part's 3D axis from the blob axes of the views where it looks elongated and that agreed on its position
        (``used``, per view); sign arbitrary. ``planes``: :meth:`_axis_planes` of ``observations``."""
        normals, weights = [], []
        p = self.params
        if planes is None:
            planes = self._axis_planes(observations)
        if k in _FEET and p.foot_sagittal_weight > 0:
            # A foot points forward: its axis lies in the person's sagittal plane (normal: the person's left), and the
            # front views, which see it end-on, say nothing more about it.
            normals.append(np.cross(np.array([0.0, 0.0, 1.0]), self.forward))
            weights.append(p.foot_sagittal_weight)
        for c, ob in enumerate(observations):
            if ob is None or ob.status[k] == LOST or not ob.elongation[k] >= p.min_elongation:
                continue
            if not used[c] or (k in _FEET and c in self.front and not p.foot_axis_front_views):
                continue
            if not np.isfinite(planes[c, k]).all():
                continue
            normals.append(planes[c, k])
            weights.append(ob.elongation[k] - 1.0)
        if len(normals) < 2:
            return None
        a = np.array(normals) * np.array(weights)[:, None]
        _, s, vt = np.linalg.svd(a)
        if s[1] < 0.05 * s[0]:  # the planes are (nearly) the same one: no intersection line
            return None
        axis = vt[-1]
        return axis / np.linalg.norm(axis)


# --- the 2D half's side: corrections, and observations in the wire format ---------------------------------------------

class SilhouetteBody:
    """The body as the frame's silhouettes give it (the offline tracker's, which has them). A view a point projects
    outside of, or lies behind, gives no evidence about it."""

    def __init__(self, cameras: Sequence[Camera], masks: Sequence[npt.NDArray]) -> None:
        self.views = [(cam, np.asarray(m)) for cam, m in zip(cameras, masks) if m is not None]

    def _pixels(self, cam: Camera, mask: np.ndarray, points: np.ndarray):
        """(index into points, u, v, depth) of the points that project into ``mask`` from in front of ``cam``."""
        h, w = mask.shape[:2]
        uv, depth = cam.project(points), cam.depth(points)
        with np.errstate(invalid="ignore"):
            ok = (depth > 0) & np.isfinite(uv).all(axis=1)
        uv = np.rint(np.where(ok[:, None], uv, -1.0)).astype(np.int64)
        ok &= (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        i = np.flatnonzero(ok)
        return i, uv[i, 0], uv[i, 1], depth[i]

    def near(self, points_in_world: npt.ArrayLike, tolerance_m: float) -> npt.NDArray[np.bool_]:
        """(N,) bool: in every view, some silhouette pixel lies within the tolerance of the point (a square of that
        half-width at its depth); NaN points count as near."""
        points = np.asarray(points_in_world, np.float64).reshape(-1, 3)
        on = np.ones(len(points), bool)
        for cam, mask in self.views:
            for k, u, v, depth in zip(*self._pixels(cam, mask, points)):
                if on[k]:
                    r = max(1, math.ceil(tolerance_m * cam.matrix[0, 0] / depth))
                    on[k] = bool(mask[max(v - r, 0): v + r + 1, max(u - r, 0): u + r + 1].any())
        return on

    def inside(self, points_in_world: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """(N,) bool: the point projects into every view's silhouette (it lies in the visual hull); NaN: inside."""
        points = np.asarray(points_in_world, np.float64).reshape(-1, 3)
        on = np.ones(len(points), bool)
        for cam, mask in self.views:
            i, u, v, _ = self._pixels(cam, mask, points)
            on[i] &= mask[v, u] > 0
        return on


class HullBody:
    """The body as the frame's visual hull gives it (the live server's, which has the hull and not the
    silhouettes). A point outside the grid gives no evidence, nor, for :meth:`near`, does a hull whose voxels are
    larger than half the tolerance: a part thinner than a voxel holds no voxel centre and may be missing from it
    (a 16^3 hull of the studio loses a standing foot)."""

    def __init__(self, occupancy: npt.NDArray[np.bool_], grid: VoxelGrid) -> None:
        self.occupancy = np.asarray(occupancy, bool)
        self.lower, self.size = np.asarray(grid.lower, np.float64), np.asarray(grid.voxel_size, np.float64)
        self.shape = np.asarray(self.occupancy.shape)

    def _voxels(self, points: np.ndarray):
        with np.errstate(invalid="ignore"):
            ijk = np.floor((points - self.lower) / self.size)
            ok = np.isfinite(ijk).all(axis=1) & ((ijk >= 0) & (ijk < self.shape)).all(axis=1)
        i = np.flatnonzero(ok)
        return i, ijk[i].astype(np.int64)

    def near(self, points_in_world: npt.ArrayLike, tolerance_m: float) -> npt.NDArray[np.bool_]:
        """(N,) bool: an occupied voxel lies within the tolerance (a cube of voxels of that half-width)."""
        points = np.asarray(points_in_world, np.float64).reshape(-1, 3)
        on = np.ones(len(points), bool)
        if self.size.max() > 0.5 * tolerance_m:
            return on
        reach = np.ceil(tolerance_m / self.size - 0.5).astype(int)
        for k, ijk in zip(*self._voxels(points)):
            lo, hi = np.maximum(ijk - reach, 0), np.minimum(ijk + reach + 1, self.shape)
            on[k] = bool(self.occupancy[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]].any())
        return on

    def inside(self, points_in_world: npt.ArrayLike) -> npt.NDArray[np.bool_]:
        """(N,) bool: the point's voxel is occupied; NaN or outside the grid: inside."""
        points = np.asarray(points_in_world, np.float64).reshape(-1, 3)
        on = np.ones(len(points), bool)
        i, ijk = self._voxels(points)
        on[i] = self.occupancy[ijk[:, 0], ijk[:, 1], ijk[:, 2]]
        return on


#: Either body: ``near(points, tolerance_m)`` and ``inside(points)``, each (N,) bool.
Body = SilhouetteBody | HullBody


def apply_corrections(trackers: Sequence[ViewTracker | None], corrections: npt.ArrayLike,
                      views: Sequence[int] | None = None) -> int:
    """Apply a solver's corrections (N, 6) to ``trackers``, in order. ``views``: the rig index of each tracker (default:
    their positions); rows for other views are skipped, as are malformed ones (the rows may come from the network).
    Returns how many were applied."""
    rows = np.asarray(corrections, np.float64).reshape(-1, len(CORRECTION_COLUMNS))
    index = {int(v): i for i, v in enumerate(views if views is not None else range(len(trackers)))}
    n_parts = len(PART_NAMES)
    applied = 0
    for view, kind, part, other, u, v in rows:
        if not (np.isfinite(view) and np.isfinite(kind) and np.isfinite(part)):
            continue
        i = index.get(int(view))
        k = int(part)
        if i is None or trackers[i] is None or not 0 <= k < n_parts:
            continue
        tracker = trackers[i]
        if kind == SWAP:
            if not (np.isfinite(other) and 0 <= int(other) < n_parts and int(other) != k):
                continue
            tracker.swap_parts(k, int(other))
        elif kind == RESTART:
            tracker.restart_part(k, (u, v) if np.isfinite(u) and np.isfinite(v) else None)
        elif kind == RESEAT:
            if not (np.isfinite(u) and np.isfinite(v)):
                continue
            tracker.reseat_part(k, (u, v))
        else:
            continue
        applied += 1
    return applied


def guidance_uv(cam: Camera, tracker: ViewTracker, target: npt.NDArray[np.float64], *, own_prediction: bool,
                identity_from_3d: bool) -> tuple[np.ndarray | None, np.ndarray | None]:
    """What a view's tracker is handed from the 3D state: ``(predicted_uv, identity_uv)`` for
    :meth:`ViewTracker.update`, the projections of ``target`` (5, 3) (NaN where unknown or behind the camera). With
    ``own_prediction`` (a view that labelled its own parts) the tracker keeps its own 2D prediction for the parts it
    holds."""
    if not np.isfinite(target).all(axis=1).any():
        return None, None
    uv = projections(cam, target)
    ident = uv.copy() if identity_from_3d else None
    if own_prediction:
        uv[tracker.frames_since_seen == 0] = np.nan
    return uv, ident


def projections(cam: Camera, points_in_world: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """(N, 2) pixels (u, v) of the parts ``points_in_world`` (N, 3), NaN where a point is unknown or behind the
    camera."""
    uv = np.full((len(points_in_world), 2), np.nan)
    have = np.isfinite(points_in_world).all(axis=1)
    if have.any():
        got = cam.project(points_in_world[have])
        got[~(cam.depth(points_in_world[have]) > 0)] = np.nan
        uv[have] = got
    return uv


def wire_arrays(observation: ViewObservation | None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A view's observation as a client sends it: features (5, 2), confidence (5,), axis (5, 2), elongation (5,)
    float32; an untracked view (None) has NaN features and zero confidence and elongation."""
    n = len(PART_NAMES)
    if observation is None:
        return (np.full((n, 2), np.nan, np.float32), np.zeros(n, np.float32), np.full((n, 2), np.nan, np.float32),
                np.zeros(n, np.float32))
    status = observation.status
    confidence = np.where(status == LOST, 0.0, np.where(status == REACQUIRED, CONFIDENCE_REACQUIRED,
                                                          CONFIDENCE_MEASURED))
    return (np.asarray(observation.centres_uv, np.float32), confidence.astype(np.float32),
            np.asarray(observation.axis_uv, np.float32), np.asarray(observation.elongation, np.float32))


def observation_from_wire(camera: str, features: npt.ArrayLike, confidence: npt.ArrayLike,
                          axis: npt.ArrayLike | None = None, elongation: npt.ArrayLike | None = None
                          ) -> ViewObservation:
    """The inverse of :func:`wire_arrays` for the solver: a part with confidence 0, a non-finite pixel or one beyond
    :data:`MAX_PIXEL` is lost; without ``axis``/``elongation`` (an older client) no part gives an axis."""
    n = len(PART_NAMES)
    centres = np.array(features, np.float64).reshape(n, 2)
    conf = np.nan_to_num(np.asarray(confidence, np.float64).reshape(n), nan=0.0, posinf=0.0, neginf=0.0)
    with np.errstate(invalid="ignore"):
        ok = (conf > 0) & (np.abs(centres) <= MAX_PIXEL).all(axis=1)
    centres[~ok] = np.nan
    status = np.where(ok, np.where(conf >= 0.5 * (CONFIDENCE_MEASURED + CONFIDENCE_REACQUIRED), MEASURED,
                                   REACQUIRED), LOST).astype(np.int8)
    ax = np.tile([1.0, 0.0], (n, 1)) if axis is None else np.array(axis, np.float64).reshape(n, 2)
    el = np.ones(n) if elongation is None else np.array(elongation, np.float64).reshape(n)
    bad_axis = ~np.isfinite(ax).all(axis=1) | ~(np.hypot(ax[:, 0], ax[:, 1]) > 1e-6)
    ax[bad_axis] = (1.0, 0.0)
    el[bad_axis | ~np.isfinite(el)] = 1.0
    return ViewObservation(camera=camera, centres_uv=centres, status=status, windows=np.zeros((n, 4), np.int64),
                           mass_px=np.zeros(n), axis_uv=ax, elongation=el, length_px=np.zeros(n))


# --- helpers ---------------------------------------------------------------------------------------------------------

def forward_direction(cameras: Sequence[Camera], front: tuple[int, int]) -> np.ndarray:
    """The person's forward direction: horizontal, towards the front cameras (from the capture volume's centre)."""
    a, b = front
    mid = 0.5 * (cameras[a].centre_in_world + cameras[b].centre_in_world)
    forward = np.array([mid[0], mid[1], 0.0])
    n = np.linalg.norm(forward)
    return forward / n if n > 0 else np.array([0.0, -1.0, 0.0])


def swap_observation(ob: ViewObservation, a: int, b: int) -> ViewObservation:
    """The observation with parts ``a`` and ``b`` exchanged."""
    fields = {}
    for name in ("centres_uv", "status", "windows", "mass_px", "axis_uv", "elongation", "length_px"):
        array = getattr(ob, name).copy()
        array[[a, b]] = array[[b, a]]
        fields[name] = array
    return replace(ob, **fields)


def _with_rows(tri: Triangulation, source: Triangulation, rows: npt.NDArray[np.int64]) -> Triangulation:
    """``tri`` with point k taken from ``source``'s point ``rows[k]`` wherever ``rows[k] >= 0`` (another
    triangulation's point, or two points exchanged)."""
    k = np.flatnonzero(rows >= 0)
    columns = {}
    for name in ("points_in_world", "reprojection_px", "covariance"):
        array = getattr(tri, name).copy()
        array[k] = getattr(source, name)[rows[k]]
        columns[name] = array
    for name in ("residuals_px", "used"):
        array = getattr(tri, name).copy()
        array[:, k] = getattr(source, name)[:, rows[k]]
        columns[name] = array
    return Triangulation(**columns)


def _expand(tri, views: tuple[int, int], n_views: int):
    """A two-view Triangulation padded to all views (views not used are empty)."""
    residuals = np.full((n_views,) + tri.residuals_px.shape[1:], np.nan)
    used = np.zeros((n_views,) + tri.used.shape[1:], bool)
    for i, c in enumerate(views):
        residuals[c], used[c] = tri.residuals_px[i], tri.used[i]
    return Triangulation(points_in_world=tri.points_in_world, reprojection_px=tri.reprojection_px,
                         residuals_px=residuals, used=used, covariance=tri.covariance)
