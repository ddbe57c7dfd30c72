"""The feature pipeline: head, hands and feet from the init pose to 3D tracks and joints (METHOD.md steps 3 to 5).

:class:`FeatureTracker` is the per-frame object a live client or the offline tools drive:

1. :meth:`FeatureTracker.initialise` on init-pose frames: GVD decomposition of the two front views' silhouettes
   (:mod:`vhcap.stages.gvd`), a skin model per front view from the five terminal regions (:mod:`vhcap.stages.skin`), the parts'
   init 3D positions by triangulation (the two views must agree on every label), and -- with ``use_side_views`` -- a
   skin model and trackers for every other view, taken at the projections of those 3D positions;
2. :meth:`FeatureTracker.update` per frame: CamShift per part per view (:mod:`vhcap.stages.track`; the front views predict
   from their own last positions, the other views from the projection of the 3D prediction), triangulation from the
   largest set of agreeing views (:func:`vhcap.stages.triangulate.triangulate_consistent`), the constant-velocity filter
   (:mod:`vhcap.stages.motion_filter`, switchable), and the joints: head = root, wrists and ankles estimated from the parts.

The masks come in from outside (``vhcap.stages.segment`` or a take's truth), so any silhouette source plugs in.

**Depth from the other views.** Two front cameras 0.7 m apart at 4 m turn one pixel of disparity into about 8 cm of
depth. The other views track too, but they only follow the 3D prediction (they know no labels): a part found there
further than ``side_max_jump_fraction`` of the person's height from its predicted projection is lost in that view;
every triangulation holds at least one front view (two side views can agree on a wrong blob); and a part both front
views see may not move outside the front pair's own uncertainty (``front_agreement_chi2``): the other views sharpen
the depth, they do not carry the point off. A view whose observation disagreed restarts that tracker at the 3D point.
The other views are tracked after the front ones and follow the prediction corrected by the front pair's point of the
frame (``side_guide_from_front``: a step outruns the prediction); a point three views agree on passes the filter's
gate (``gate_free_views``: a kick outruns the motion model); nothing is measured below the floor (``capture_box``).

**Which part is which** (issue 5: a person who turns, crosses the legs, or puts a hand on the head). The views' side
rules (left foot on the image's right, hands by the head's side) hold only while the person faces the front cameras, so
every view is handed the projections of the 3D predictions as the parts' identities (``identity_from_3d``). Before
triangulating, the part-swap check (``swap_check``) triangulates each pair (hands, feet) as labelled and swapped and
keeps the labels nearer the two tracks' predictions, then puts each view's labels the way the chosen points say. A
part the predictions put behind another in a front view (``occlusion_check``: a foot behind the other as the person
walks across) is no observation there; a part neither front view sees is triangulated from the other views alone
(``unanchored_when_front_blind``), two parts measured at one place are one part (``min_separation_m``), and a hand
measured inside the head (``head_hand_separation_m``) or beyond the init pose's reach from it (``hand_reach_factor``)
is on another part's blob. A point the front pair puts off the body (``body_tolerance_m``: some view's silhouette is
further) gives way to the point of all agreeing views; and where the torso lies below a hand's point and not below the
head's (``head_support``), the two tracks had exchanged labels and are swapped back.

**Centres and joints from parts.** The trackers see a part's visible skin; the limb it joins hides its base (the
cuff the wrist, the shin the heel, the collar the chin), so that centroid lies towards the part's tip: ``visible_offset``
moves it back to the part's centre along the part's axis. The paper equates the hand centroid with the wrist and the
foot centroid with the ankle; vhcap moves on along the axis: the hand's axis is triangulated from the blob's major
axis in every agreeing view where the hand looks elongated (the plane through the camera centre and the 2D axis,
intersected over the views), pointing to the finger tips (away from the shoulder, taken 0.25 m below the head); the
wrist lies ``hand_centre_to_wrist`` back from the centre. A foot's axis comes from the blob axes
of every view where the foot looks elongated, with the sagittal plane as a light prior (``foot_sagittal_weight``: a
turned person's feet leave it), pointing forward (the person faces the front cameras); the ankle lies
``foot_centre_to_ankle`` back along it and up. Without an axis from the images, the last frame's is kept (or a
standing foot's slope). These offsets are body dimensions (METHOD.md step 7): the defaults fit the synthetic studio's
adult.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from typing import Iterator, Sequence

import numpy as np
import numpy.typing as npt

from vhcap import JOINT_NAMES, PART_NAMES, UNTRACKED
from vhcap.calib import Camera
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.video import iter_frames
from vhcap.stages.carve import build_projection_tables, carve
from vhcap.stages.extremities import ExtremityError, fit_extremity_model
from vhcap.stages.gvd import LABEL_BODY, Decomposition, GvdError, GvdParams, decompose
from vhcap.stages.hull_parts import HullPartsError, HullPartsParams, parts_from_hull
from vhcap.stages.motion_filter import FilterParams
from vhcap.stages.parts3d import (
    PartSolver,
    SilhouetteBody,
    apply_corrections,
    guidance_uv,
)
from vhcap.stages.skin import SkinError, SkinModel, SkinParams, fit_skin_model
from vhcap.stages.track import TrackParams, ViewObservation, ViewTracker
from vhcap.stages.triangulate import triangulate

log = logging.getLogger(__name__)

#: The joint each part stands for (the paper's choice: head = the model's root).
PART_JOINTS: tuple[str, ...] = ("head", "l_wrist", "r_wrist", "l_ankle", "r_ankle")
_HEAD, _L_HAND, _R_HAND, _L_FOOT, _R_FOOT = range(len(PART_NAMES))
_HANDS, _FEET = (_L_HAND, _R_HAND), (_L_FOOT, _R_FOOT)


class FeatureError(ValueError):
    """The feature pipeline cannot start or run on this input."""


@dataclass(frozen=True)
class FeatureParams:
    gvd: GvdParams = field(default_factory=GvdParams)
    skin: SkinParams = field(default_factory=SkinParams)
    track: TrackParams = field(default_factory=TrackParams)
    filter: FilterParams = field(default_factory=FilterParams)
    #: Track in the views other than the two front ones too, and triangulate from every view that agrees.
    use_side_views: bool = True
    #: The constant-velocity Kalman filter on each 3D track.
    use_filter: bool = True
    #: Views whose reprojection error exceeds this are left out of a part's triangulation.
    gate_px: float = 3.0
    #: Triangulated points outside this box (world metres, min and max corner) are no measurements. Its bottom is the
    #: floor (z = 0) less a few pixels' error: no visible skin lies below the floor, and a foot paired with the other
    #: foot's blob in one front view meets the other ray there (CMU 131_01, frame 202: z = -0.07 m).
    capture_box: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-3.0, -3.0, -0.02),
                                                                                  (3.0, 3.0, 2.8))
    #: A part both front views see keeps the front pair's point unless the other views' point lies within this
    #: chi-square (3 dof) of it, on the front pair's covariance.
    front_agreement_chi2: float = 11.34
    #: In the views other than the front ones, a part found further than this fraction of the person's height from
    #: the projection of its 3D prediction is lost there (it is hidden, and the tracker found something else).
    side_max_jump_fraction: float = 0.06
    #: The two labelled front views agree on the init pose when every part reprojects within this.
    init_agreement_px: float = 4.0
    #: Radius of each part (PART_NAMES order), metres: the windows and skin samples of the other views.
    part_radius_m: tuple[float, float, float, float, float] = (0.09, 0.06, 0.06, 0.1, 0.1)
    #: Body dimensions for the joints (metres): hand centre to wrist along the hand; foot centre to ankle, back along
    #: the foot and up.
    hand_centre_to_wrist: float = 0.071
    foot_centre_to_ankle: tuple[float, float] = (0.055, 0.0225)
    #: Where the centroid of a part's *visible* skin lies from the part's centre (metres, PART_NAMES order): along the
    #: part towards its tip, and up. The limb it joins hides the part's base from the cameras (the forearm's cuff the
    #: wrist, the shin the heel, the collar the chin), so the skin the trackers see is the tip's end of the part.
    #: Measured on the synthetic studio's body; ``(0, 0)`` for all reports the visible centroids themselves. The
    #: head's is (0, 0): its trackers report the head's centre from the silhouette (``TrackParams.head_from_silhouette``;
    #: (0, 0.013) without it, for a bare head).
    visible_offset: tuple[tuple[float, float], ...] = ((0.0, 0.0), (0.025, 0.0), (0.025, 0.0), (0.05, -0.017),
                                                       (0.05, -0.017))
    #: Where one front view takes the parts as its silhouette's extremities, so does the other (their centroids are
    #: then of the same regions).
    front_geometry_together: bool = True
    #: In a start from the hull, where no view has a skin model to sample the others by, each view first learns the
    #: skin from its head's disc alone and samples the hands' and feet's discs by it. Own masks, mix, 320x240:
    #: dim_40 5.87 / 52.3 -> 3.47 / 27.5 cm (median / p95), corners with the feet together 1.78 / 25.5 -> 1.81 /
    #: 19.2; corners on test_hull_parts' wave take, feet p95 10.4 / 14.8 -> 16.7 / 14.2. (For the side views the
    #: live clients start from the 3D prediction it was worse: studio 1.41 / 3.93 -> 1.52 / 3.75; not there.)
    head_prior: bool = True
    #: Whether a view started from the parts' projections (a side view, or every view of a hull start) may take the
    #: parts as its silhouette's extremities where colour cannot decide (SkinParams.geometry): off, since seen
    #: from the side the feet and the arms overlap the body (beige trousers, khaki shirt: feet 1.7 / 2.3 cm median
    #: with the front pair's geometry alone, 3.1 / 3.9 with the side views' too).
    geometry_side_views: bool = False
    #: A foot's slope (drop per unit forward) from ankle to toes, for feet whose axis the images do not give.
    foot_slope: float = 0.35
    #: The weight of a foot's sagittal plane (normal: the person's left, facing the front cameras) among the views'
    #: blob-axis planes when intersecting them into the foot's axis, and whether the front views' planes count. A
    #: person who turns turns the feet out of that plane, and the front views, which see a forward foot end-on, see
    #: a turned one side-on: a light prior, and every view (CMU 131_01: foot joints 6.6 / 9.5 cm median -> see
    #: tests/test_features_axes.py).
    foot_sagittal_weight: float = 0.5
    foot_axis_front_views: bool = True
    #: How far a foot's axis follows each frame's measurement (1: at once; less: a running mean). A foot's blob axes
    #: are noisy frame to frame, and its centre lies ``visible_offset`` along the axis, so the noise moved the centre
    #: up and down by 3-6 cm. 0.25 (a time constant of 4 frames at 30 fps), own masks, 3D p95 of all parts against
    #: 1: studio mix 5.97 -> 3.79 cm, white shirt on skin I 8.08 -> 5.18, charcoal on navy 9.32 -> 8.17, CMU 131_01
    #: walking 8.92 -> 8.73, jumping jacks 6.74 -> 5.03 (its left foot's p95 8.1 -> 10.4: the feet turn as they jump).
    foot_axis_follow: float = 0.25
    #: A blob is elongated enough to give an axis when the ratio of its standard deviations exceeds this. Each
    #: view's axis plane is weighted by its elongation less 1, so a rounder blob already counts for less; at 1.35 a
    #: hand whose blob hovered about the gate in one view had its 3D axis, and its centre 2.5 cm along it, switch
    #: between three states frame by frame in a still init pose (the studio's left hand: 0, 3.4 and 3.9 cm off).
    #: 1 (no gate), own masks: studio median 1.48 -> 1.33 cm (hands 0.87 -> 0.74), 12 of 14 labelled looks better.
    min_elongation: float = 1.0
    #: Hand the views the projections of the 3D predictions as the parts' identities (which tracker keeps a shared
    #: blob, swapped feet or hands, which free blob a lost part takes), in place of the left/right side rules.
    identity_from_3d: bool = True
    #: The part-swap check on the hands and the feet against their 3D predictions (see ``_resolve_swaps``): swap
    #: when the exchanged labels cost less than ``swap_ratio`` times, and ``swap_margin_m`` less than, the labels as
    #: they are (sum over the pair of the distances to the predictions, each capped at ``swap_cap_m``); per view,
    #: when the exchanged labels lie ``swap_margin_px`` nearer the chosen 3D points' projections (and by the ratio).
    swap_check: bool = True
    swap_ratio: float = 0.6
    swap_margin_m: float = 0.08
    swap_cap_m: float = 0.5
    swap_margin_px: float = 4.0
    #: No two parts' centres come closer than this (feet side by side: about 0.12 m): two parts measured closer are
    #: one part seen twice.
    min_separation_m: float = 0.07
    #: ... and no hand's centre comes this close to the head's (within the head: about 0.1 m radius, a hand's centre
    #: touching the face lies 0.13-0.15 m from it). Two tracks so close are on the face, and the hand's is dropped
    #: (CMU 131_01 with a cap: the only skin of the head is the face, and a hand's track sat on it beside the head's).
    head_hand_separation_m: float = 0.12
    #: A hand measured further from the head than this times the init pose's reach (its longest head-to-hand
    #: distance: the init pose holds the arms out straight) is no measurement, and its trackers search afresh (0:
    #: off). The hanging arm reaches about 10 % further than the sideways one, since the shoulders lie below the head.
    #: A hand tracker that took a foot's blob in the front views (CMU 131_01, a hand hidden in front of the face)
    #: meets the other front ray there, 1.3 m below the head, and its tracks then took the feet's.
    hand_reach_factor: float = 1.25
    #: A point measured further than this (metres, at its depth) from some view's silhouette is not on the body: the
    #: two front cameras 0.7 m apart turn a 4 px error into 30 cm of depth, and a foot whose blob merged with the
    #: other's there met the other front ray 40 cm in front of the feet (the CMU subject's own body in 131_01). The
    #: point of all agreeing views is taken instead where that one is on the body, else none (0: off). The true part
    #: centres lie within 3.8 cm of our silhouettes in every view (8.4 cm for a hand through the webcam model).
    body_tolerance_m: float = 0.1
    #: The head sits on the torso: of sample points in two discs of 8 cm radius, 18 and 23 % of the init pose's head
    #: height below the head (the shoulders), the body holds most. When it holds fewer than ``head_support`` of them
    #: below the head's point and at least twice as many and ``2 * head_support`` below a hand's, no more than 35 cm
    #: lower, the head's and the hand's tracks exchanged labels (a hand that passed in front of the face took the
    #: head's blob; CMU 131_01 with the heavy body or charcoal on navy: the head on a raised hand for the rest of the
    #: take) and are swapped back (0: off).
    head_support: float = 0.3
    #: Occlusion by the 3D predictions (see ``_hidden``): a part is hidden in a view behind a part at least
    #: ``occlusion_depth_m`` nearer the camera whose projection lies within ``occlusion_fraction`` of its image radius.
    occlusion_check: bool = True
    occlusion_fraction: float = 1.0
    occlusion_depth_m: float = 0.1
    occlusion_front_only: bool = True
    #: A part neither front view sees (lost there, or hidden by the 3D predictions) is triangulated from the other
    #: views alone, which follow its 3D track.
    unanchored_when_front_blind: bool = True
    #: The other views follow the 3D prediction corrected by this frame's front-pair point (see ``_front_guide``),
    #: not the prediction alone.
    side_guide_from_front: bool = True
    #: A point that this many views agree on passes the filter's gate whatever the prediction (0: never): three rays
    #: within ``gate_px`` of one point are no chance pairing, and a kick outruns the motion model (CMU 131_01, frame
    #: 212: measured 3 cm from the truth, rejected for the prediction 13 cm off, and the foot lost for five frames).
    gate_free_views: int = 3
    #: When no init frame's front pair decomposes into the five parts (a rig of diagonal views, feet together), find
    #: the parts in the init frames' visual hull (:mod:`vhcap.stages.hull_parts`), at voxels of this edge (metres),
    #: and start every view from their projections. 0: refuse instead.
    init_hull_voxel_m: float = 0.03
    hull_parts: HullPartsParams = field(default_factory=HullPartsParams)

    @property
    def tests_the_body(self) -> bool:
        """Whether the 3D half tests its points against the body (``body_tolerance_m`` or ``head_support`` on): the
        caller need only make the body (the silhouettes offline, the merged hull live) when it does."""
        return self.body_tolerance_m > 0 or self.head_support > 0


@dataclass(frozen=True)
class FrameFeatures:
    """The features of one frame. Views in rig order; PART_NAMES order."""

    frame: int
    observations: tuple[ViewObservation | None, ...]  # per view (None: the view is not tracked)
    points_measured: npt.NDArray[np.float64]  # (5, 3) triangulated this frame, nan where no agreeing views
    views_used: npt.NDArray[np.bool_]  # (V, 5)
    reprojection_px: npt.NDArray[np.float64]  # (5,)
    points_visible: npt.NDArray[np.float64]  # (5, 3) filtered (or measured) visible-skin points, nan where lost
    points: npt.NDArray[np.float64]  # (5, 3) the output: the parts' centres (visible_offset applied)
    status: npt.NDArray[np.int8]  # (5,) vhcap.MEASURED / PREDICTED / LOST (the motion filter's)
    confidence: npt.NDArray[np.float64]  # (5,) 0..1
    joints: npt.NDArray[np.float64]  # (5, 3) PART_JOINTS, nan where lost


@dataclass(frozen=True)
class InitResult:
    #: The two front views, on the first usable init frame; None when the parts were found in the hull instead.
    decompositions: tuple[Decomposition, Decomposition] | None
    init_frame: int  # index into the frames handed to initialise()
    skins: tuple[SkinModel | None, ...]  # per view (None: not tracked)
    points: npt.NDArray[np.float64]  # (5, 3) the parts' init positions
    reprojection_px: npt.NDArray[np.float64]  # (5,) the front pair's (NaN when found in the hull)


class FeatureTracker:
    """Head, hands and feet in 2D and 3D for a rig whose first two cameras (or ``front``) face the person."""

    def __init__(self, cameras: Sequence[Camera], *, fps: float, params: FeatureParams | None = None,
                 front: tuple[int, int] = (0, 1)) -> None:
        self.cameras = tuple(cameras)
        if len(self.cameras) < 2:
            raise FeatureError(f"the feature pipeline needs at least the two front cameras, got {len(self.cameras)}")
        self.params = params if params is not None else FeatureParams()
        self.front = tuple(int(i) for i in front)
        if len(set(self.front)) != 2 or not all(0 <= i < len(self.cameras) for i in self.front):
            raise FeatureError(f"front views {front} are not two different cameras of the {len(self.cameras)}")
        self.fps = float(fps)
        self.trackers: list[ViewTracker | None] = [None] * len(self.cameras)
        #: The 3D half (:mod:`vhcap.stages.parts3d`), the one the live server runs.
        self.solver = PartSolver(self.cameras, fps=self.fps, params=self.params, front=self.front)
        self.init: InitResult | None = None
        self._frame = 0

    # -- init -------------------------------------------------------------------------------------------------------

    def initialise(self, frames: Sequence[Sequence[npt.NDArray[np.uint8]]],
                   masks: Sequence[Sequence[npt.NDArray]]) -> InitResult:
        """Start from init-pose frames: ``frames[i][c]`` is frame i of camera c (BGR), ``masks[i][c]`` its silhouette.

        The first frame whose two front views both decompose into the five parts is used for the positions; all the
        given frames feed the skin colour. Raises :class:`~vhcap.stages.gvd.GvdError`, :class:`~vhcap.stages.skin.SkinError` or
        :class:`FeatureError` with what was found and what was expected.
        """
        p = self.params
        if not frames or len(frames) != len(masks):
            raise FeatureError(f"initialise: need as many mask sets as frame sets (>= 1), got {len(frames)} and "
                               f"{len(masks)}")
        a, b = self.front
        names = [cam.name for cam in self.cameras]
        first_error: GvdError | None = None
        chosen = None
        per_frame: list[tuple[Decomposition, Decomposition] | None] = []
        for i in range(len(frames)):
            try:
                pair = (decompose(masks[i][a], camera=names[a], params=p.gvd),
                        decompose(masks[i][b], camera=names[b], params=p.gvd))
            except GvdError as exc:
                if first_error is None:
                    first_error = exc
                log.info("init frame %d: %s", i, exc)
                per_frame.append(None)
                continue
            per_frame.append(pair)
            if chosen is None:
                chosen = i
        if chosen is None:
            if p.init_hull_voxel_m > 0 and first_error is not None:
                log.info("no init frame decomposes in both front views (%s); finding the parts in the hull", first_error)
                return self._initialise_from_hull(frames, masks, first_error)
            raise first_error if first_error is not None else FeatureError("initialise: no init frames")
        dec_a, dec_b = per_frame[chosen]
        centres = np.stack([dec_a.part_centroids_uv, dec_b.part_centroids_uv])
        tri = triangulate(centres, [self.cameras[a], self.cameras[b]])
        try:
            self._check_agreement(centres, tri.reprojection_px, names[a], names[b])
        except GvdError as exc:
            if p.init_hull_voxel_m <= 0:
                raise
            log.info("%s; finding the parts in the hull", exc)
            return self._initialise_from_hull(frames, masks, exc)

        skins: list[SkinModel | None] = [None] * len(self.cameras)
        samples = {}
        for c, dec_index in ((a, 0), (b, 1)):
            use = [i for i, pair in enumerate(per_frame) if pair is not None]
            part_masks = [np.stack([per_frame[i][dec_index].labels == k for k in range(len(PART_NAMES))]) for i in use]
            clothes = [per_frame[i][dec_index].labels == LABEL_BODY for i in use]
            samples[c] = ([masks[i][c] for i in use], part_masks, clothes)
            skins[c] = fit_skin_model([frames[i][c] for i in use], part_masks, clothes, camera=names[c],
                                      params=p.skin, silhouettes=samples[c][0])
        kinds = {getattr(skins[c], "kind", "") for c in (a, b)}
        if "geometry" in kinds and len(kinds) > 1 and p.front_geometry_together:
            # One front view sees the parts' ends and the other their skin: the two centroids are of different
            # regions (a hand's end takes in the cuff), and their disparity is depth. Both take the ends.
            for c in (a, b):
                if getattr(skins[c], "kind", "") != "geometry":
                    try:
                        skins[c] = fit_extremity_model(*samples[c], camera=names[c], params=p.skin.extremities)
                    except ExtremityError as exc:  # its parts are no extremities: it keeps its colour
                        log.info("%s; it keeps its skin colour beside the other front view's extremities", exc)
        for c, dec in ((a, dec_a), (b, dec_b)):
            self.trackers[c] = ViewTracker(names[c], skins[c], dec.part_boxes, person_height_px=dec.height_px,
                                           image_size=self.cameras[c].size, params=p.track)
        if p.use_side_views:
            for c in range(len(self.cameras)):
                if c in self.front:
                    continue
                try:
                    skins[c], self.trackers[c] = self._side_view(c, tri.points_in_world, frames, masks, skins[a])
                except (SkinError, FeatureError) as exc:
                    log.warning("camera %r is not tracked: %s", names[c], exc)
                    skins[c], self.trackers[c] = None, None
        self.init = InitResult(decompositions=(dec_a, dec_b), init_frame=chosen, skins=tuple(skins),
                               points=tri.points_in_world, reprojection_px=tri.reprojection_px)
        self.solver.start(tri.points_in_world)
        self._frame = 0
        return self.init

    def _initialise_from_hull(self, frames, masks, why: GvdError) -> InitResult:
        """The init pose's parts from the visual hull of the init frames (the first frame whose hull has them), every
        view started from their projections (:func:`view_from_projections`). Raises :class:`GvdError` naming the
        decomposition's failure and the hull's, or :class:`FeatureError` naming the front views that could not start."""
        p = self.params
        names = [cam.name for cam in self.cameras]
        grid = _init_grid(p)
        tables = build_projection_tables(self.cameras, grid)
        points, chosen, hull_error = None, -1, None
        for i in range(len(frames)):
            hull = carve(np.stack([np.asarray(m) != 0 for m in masks[i]]), tables)
            try:
                points = parts_from_hull(hull, grid, forward=self.solver.forward, params=p.hull_parts)
            except HullPartsError as exc:
                hull_error = hull_error or exc
                log.info("init frame %d: %s", i, exc)
                continue
            chosen = i
            break
        if points is None:  # the views' own error, with the hull's
            raise GvdError(f"{why}; nor are the init pose's parts in the views' hull: {hull_error}") from hull_error
        skins: list[SkinModel | None] = [None] * len(self.cameras)
        failed = []
        for c in range(len(self.cameras)):
            try:
                skins[c], self.trackers[c] = self._side_view(c, points, frames, masks, None,
                                                             head_prior=p.head_prior)
            except (SkinError, FeatureError) as exc:
                log.warning("camera %r is not tracked: %s", names[c], exc)
                failed.append(f"{names[c]}: {exc}")
        a, b = self.front
        if self.trackers[a] is None or self.trackers[b] is None:
            raise FeatureError(f"{why}; and the init pose's parts, found in the hull instead, could not start the "
                               "front views: " + "; ".join(failed))
        log.info("init frame %d: the parts found in the hull start every view (%d of %d tracked)", chosen,
                 sum(t is not None for t in self.trackers), len(self.cameras))
        self.init = InitResult(decompositions=None, init_frame=chosen, skins=tuple(skins), points=points,
                               reprojection_px=np.full(len(PART_NAMES), np.nan))  # not triangulated
        self.solver.start(points)
        self._frame = 0
        return self.init

    def _check_agreement(self, centres: np.ndarray, reprojection: np.ndarray, name_a: str, name_b: str) -> None:
        """The two front views must label the same parts: every part triangulates within ``init_agreement_px``.

        (Left and right swapped in one view cannot be told from reprojection alone when the two parts lie on one
        epipolar line, as feet do for a horizontal pair; the labels come from the same rule in both views, so a failure
        here means the views disagree on what they see.)
        """
        p = self.params
        a, b = self.front
        bad = [k for k in range(len(PART_NAMES)) if not reprojection[k] <= p.init_agreement_px]
        if not bad:
            return
        hint = ""
        for pair in (_HANDS, _FEET):
            if not set(pair) & set(bad):
                continue
            swapped = centres.copy()
            swapped[1, list(pair)] = centres[1, list(pair[::-1])]
            alt = triangulate(swapped[:, list(pair)], [self.cameras[a], self.cameras[b]]).reprojection_px
            if np.nanmax(alt) <= p.init_agreement_px:
                hint = (f"; with {PART_NAMES[pair[0]]} and {PART_NAMES[pair[1]]} swapped in {name_b} they would: the "
                        f"person must face the front cameras in the init pose")
        text = ", ".join(f"{PART_NAMES[k]} ({reprojection[k]:.1f} px)" for k in bad)
        raise GvdError(f"{name_a} and {name_b} disagree on the init pose: {text} do not triangulate within "
                       f"{p.init_agreement_px} px{hint or '; are both views of the same moment and is the rig right?'}")

    def _side_view(self, c: int, points: np.ndarray, frames, masks, prior: SkinModel | None, *,
                   head_prior: bool = False):
        cam = self.cameras[c]
        return view_from_projections(cam, points, [fs[c] for fs in frames], [ms[c] for ms in masks],
                                     params=self.params, prior=prior,
                                     person_left_is_image_right=self._personleft_is_image_right(cam),
                                     head_prior=head_prior)

    def _personleft_is_image_right(self, cam: Camera) -> bool:
        """Whether the person's left (forward x up) appears on the image's right in ``cam``, for views the person
        roughly faces; for side views it only decides re-acquisition preferences."""
        left = np.cross(np.array([0.0, 0.0, 1.0]), self.solver.forward)
        image_right_in_world = cam.R[0]
        return bool(left @ image_right_in_world >= 0)

    # -- per frame --------------------------------------------------------------------------------------------------

    def update(self, frames: Sequence[npt.NDArray[np.uint8]], masks: Sequence[npt.NDArray]) -> FrameFeatures:
        """Track one frame: ``frames[c]`` BGR and ``masks[c]`` silhouette of camera c (rig order)."""
        if self.init is None:
            raise FeatureError("update before initialise")
        p = self.params
        n_views = len(self.cameras)
        solver = self.solver
        predicted = solver.predicted()
        observations: list[ViewObservation | None] = [None] * n_views
        tracked = [t is not None for t in self.trackers]
        a, b = self.front
        # The front views first; the other views then follow the prediction corrected by the front pair's point.
        order = [a, b] + [c for c in range(n_views) if c not in self.front]
        guide = predicted
        for c in order:
            tracker = self.trackers[c]
            if c not in self.front and guide is predicted and p.side_guide_from_front and p.use_filter:
                guide = solver.front_guide(observations, predicted, tracked)
            if tracker is None:
                continue
            pred_uv, ident_uv = guidance_uv(self.cameras[c], tracker, predicted if c in self.front else guide,
                                            own_prediction=c in self.front, identity_from_3d=p.identity_from_3d)
            observations[c] = tracker.update(frames[c], np.asarray(masks[c]), predicted_uv=pred_uv,
                                             identity_uv=ident_uv)
        body = SilhouetteBody(self.cameras, masks) if p.tests_the_body else None
        solved = solver.solve(observations, predicted=predicted, body=body)
        apply_corrections(self.trackers, solved.corrections)
        frame = self._frame
        self._frame += 1
        return FrameFeatures(frame=frame, observations=solved.observations, points_measured=solved.points_measured,
                             views_used=solved.views_used, reprojection_px=solved.reprojection_px,
                             points_visible=solved.points_visible, points=solved.points, status=solved.status,
                             confidence=solved.confidence, joints=solved.joints)


def view_from_projections(cam: Camera, points_in_world: npt.NDArray[np.float64],
                          frames: Sequence[npt.NDArray[np.uint8]], masks: Sequence[npt.NDArray], *,
                          params: FeatureParams, prior: SkinModel | None = None,
                          person_left_is_image_right: bool = True,
                          head_prior: bool = False) -> tuple[SkinModel, ViewTracker]:
    """A skin model and trackers for a view the GVD decomposition does not label, from the parts' 3D positions.

    points_in_world: ndarray of shape (5, 3), the parts (PART_NAMES order) at the moment of ``frames`` / ``masks``
    (this camera's BGR frames and silhouettes; the person holds still across them). The skin samples are the
    silhouette pixels within ``part_radius_m`` of each part's projection, the clothes the silhouette beyond twice
    that; ``prior`` (another view's model) keeps only skin-like samples, and without one ``head_prior`` learns a
    first model from the head's disc alone to sample the others by. The trackers follow the 3D prediction:
    no blob splitting, no left/right order of the feet, ``side_max_jump_fraction``. Raises :class:`FeatureError`
    when a part does not project into the image, :class:`~vhcap.stages.skin.SkinError` when the samples hold no skin colour.
    """
    p = params
    w, h = cam.size
    uv = cam.project(points_in_world)
    depth = cam.depth(points_in_world)
    radius_px = np.asarray(p.part_radius_m) * cam.matrix[0, 0] / np.maximum(depth, 1e-6)
    if not ((uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h) & (depth > 0)).all():
        raise FeatureError(f"camera {cam.name!r}: the init parts do not all project into the image")
    rows, cols = np.mgrid[0:h, 0:w]
    part_masks, clothes = [], []
    for mask in masks:
        sil = np.asarray(mask) != 0
        discs = np.stack([((cols - uv[k, 0]) ** 2 + (rows - uv[k, 1]) ** 2 <= radius_px[k] ** 2) & sil
                          for k in range(len(PART_NAMES))])
        part_masks.append(discs)
        grown = np.stack([((cols - uv[k, 0]) ** 2 + (rows - uv[k, 1]) ** 2 <= (2 * radius_px[k]) ** 2)
                          for k in range(len(PART_NAMES))]).any(axis=0)
        clothes.append(sil & ~grown)
    if prior is None and head_prior:
        # No other view's colour to sample by (a start from the hull): the head's disc, mostly the head, gives a
        # first skin colour, which then keeps the hands' and feet's discs to their skin rather than their sleeves.
        head_only = [np.stack([d[0]] + [np.zeros_like(d[0])] * (len(PART_NAMES) - 1)) for d in part_masks]
        try:
            prior = fit_skin_model(list(frames), head_only, clothes, camera=cam.name, params=p.skin)
        except SkinError as exc:
            log.info("camera %r: no skin colour from the head alone (%s); the discs are sampled as they are",
                     cam.name, exc)
    skin = fit_skin_model(list(frames), part_masks, clothes, camera=cam.name, params=p.skin, prior=prior,
                          silhouettes=list(masks) if p.geometry_side_views else None)
    size = np.maximum(np.round(2 * radius_px), p.track.min_window_px).astype(np.int64)
    windows = np.column_stack([np.round(uv[:, 0] - size / 2), np.round(uv[:, 1] - size / 2), size, size])
    windows[:, 0] = np.clip(windows[:, 0], 0, w - 1)
    windows[:, 1] = np.clip(windows[:, 1], 0, h - 1)
    sil0 = np.asarray(masks[0]) != 0
    ys = np.flatnonzero(sil0.any(axis=1))
    height_px = float(ys[-1] - ys[0] + 1) if len(ys) else float(h) / 2
    # Seen from the side, feet are one behind the other, not side by side: no blob splitting, no left/right order.
    # And these views follow the 3D prediction: a blob far from it is another part or the occluder, not this one.
    side_params = replace(p.track, split_pairs=(), ordered_feet=False, max_jump_fraction=p.side_max_jump_fraction)
    tracker = ViewTracker(cam.name, skin, windows.astype(np.int64), person_height_px=height_px,
                          image_size=cam.size, person_left_is_image_right=person_left_is_image_right,
                          params=side_params)
    return skin, tracker


# --- a whole take ----------------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class TakeFeatures:
    """The features of every frame of a take (F frames, V views)."""

    camera_names: tuple[str, ...]
    init: InitResult
    centres_uv: npt.NDArray[np.float64]  # (F, V, 5, 2), nan where lost or the view is not tracked
    status_2d: npt.NDArray[np.int8]  # (F, V, 5) vhcap.LOST / MEASURED / REACQUIRED, UNTRACKED for views not tracked
    points_measured: npt.NDArray[np.float64]  # (F, 5, 3)
    views_used: npt.NDArray[np.bool_]  # (F, V, 5)
    points_visible: npt.NDArray[np.float64]  # (F, 5, 3)
    points: npt.NDArray[np.float64]  # (F, 5, 3) part centres
    status: npt.NDArray[np.int8]  # (F, 5) vhcap.MEASURED / PREDICTED / LOST
    confidence: npt.NDArray[np.float64]  # (F, 5)
    joints: npt.NDArray[np.float64]  # (F, 5, 3) PART_JOINTS


def track_take(take, masks: Iterator[tuple[int, np.ndarray]], *, params: FeatureParams | None = None,
               init_frames: int = 5, frames: Iterator | None = None, fps: float | None = None) -> TakeFeatures:
    """Run the feature pipeline over a take. ``masks`` yields (frame_index, masks (C, H, W)) in rig order, like
    :func:`vhcap.stages.segment.segment_take`; the first ``init_frames`` frames are the init pose. ``fps``: the
    cameras' rate, for the motion filter (default: the videos' own)."""

    rig = take.rig
    cameras = list(rig.cameras)
    names = [cam.name for cam in cameras]
    streams = [iter_frames(take.video_path(n)) for n in names] if frames is None else None
    fps = fps if fps is not None else _take_fps(take)
    tracker = FeatureTracker(cameras, fps=fps, params=params)

    def frame_sets():
        if frames is not None:
            yield from frames
            return
        while True:
            got = [next(s, None) for s in streams]
            if any(g is None for g in got):
                return
            yield got

    buffered_frames, buffered_masks = [], []
    results: list[FrameFeatures] = []
    frame_iter = frame_sets()
    try:
        for (index, mask_set), frame_set in zip(masks, frame_iter):
            if len(buffered_frames) < init_frames and tracker.init is None:
                buffered_frames.append(frame_set)
                buffered_masks.append(mask_set)
                if len(buffered_frames) < init_frames:
                    continue
                tracker.initialise(buffered_frames, buffered_masks)
                for fs, ms in zip(buffered_frames, buffered_masks):
                    results.append(tracker.update(fs, ms))
                continue
            results.append(tracker.update(frame_set, mask_set))
        if tracker.init is None and buffered_frames:
            tracker.initialise(buffered_frames, buffered_masks)
            for fs, ms in zip(buffered_frames, buffered_masks):
                results.append(tracker.update(fs, ms))
    finally:
        if streams is not None:
            for s in streams:
                s.close()
    if not results:
        raise FeatureError(f"{take.root}: no frames to track")
    n_views = len(cameras)
    centres = np.full((len(results), n_views, len(PART_NAMES), 2), np.nan)
    status_2d = np.full((len(results), n_views, len(PART_NAMES)), UNTRACKED, np.int8)
    for i, r in enumerate(results):
        for c, ob in enumerate(r.observations):
            if ob is not None:
                centres[i, c], status_2d[i, c] = ob.centres_uv, ob.status
    return TakeFeatures(
        camera_names=tuple(names), init=tracker.init, centres_uv=centres, status_2d=status_2d,
        points_measured=np.stack([r.points_measured for r in results]),
        views_used=np.stack([r.views_used for r in results]),
        points_visible=np.stack([r.points_visible for r in results]), points=np.stack([r.points for r in results]),
        status=np.stack([r.status for r in results]), confidence=np.stack([r.confidence for r in results]),
        joints=np.stack([r.joints for r in results]),
    )


def _init_grid(params: FeatureParams) -> VoxelGrid:
    """The grid the init pose's hull is carved in: the capture box above the floor at ``init_hull_voxel_m``."""
    lo, hi = np.array(params.capture_box[0], np.float64), np.array(params.capture_box[1], np.float64)
    lo[2] = max(lo[2], 0.0)
    shape = np.maximum(np.ceil((hi - lo) / params.init_hull_voxel_m), 1).astype(int)
    return VoxelGrid(lower=lo, upper=hi, shape=tuple(int(n) for n in shape))


def _take_fps(take) -> float:
    import cv2

    cap = cv2.VideoCapture(str(take.video_path(take.rig.cameras[0].name)))
    try:
        fps = float(cap.get(cv2.CAP_PROP_FPS))
    finally:
        cap.release()
    if not fps > 0 and take.has_truth:
        fps = take.truth.fps
    return fps if fps > 0 else 30.0


def joint_indices() -> list[int]:
    """Indices of :data:`PART_JOINTS` in :data:`vhcap.JOINT_NAMES`."""
    return [JOINT_NAMES.index(n) for n in PART_JOINTS]


def left_is_image_right(cam: Camera, points_in_world: npt.NDArray[np.float64]) -> bool:
    """Whether the person's left appears on the image's right in ``cam``, with the person's left taken from the
    hands (level with the shoulders in the init pose); for views started from 3D it only decides re-acquisition
    preferences."""
    left = points_in_world[_L_HAND] - points_in_world[_R_HAND]
    left[2] = 0.0
    return bool(left @ cam.R[0] >= 0)
