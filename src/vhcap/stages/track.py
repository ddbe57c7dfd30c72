"""Tracking head, hands and feet in one camera view: one CamShift tracker per part (METHOD.md step 4; paper 3.3).

Each frame, :class:`ViewTracker` computes the skin probability image of the background-subtracted frame
(:meth:`vhcap.stages.skin.SkinModel.probability`, only inside the silhouette's bounding box) and runs OpenCV's continuously
adaptive mean shift (Bradski's CamShift) for each part, started from the part's predicted position: the last position
plus the last velocity, or a position handed in (the projection of the 3D prediction, for views without a GVD
initialisation). The part's position is the centroid of the probability inside the converged window. A part seen in
the last ``retry_frames`` frames that the prediction does not find is searched for again at its last position (it
stopped: a hand at the top of a swing).

A part is **lost** for the frame, and reported as NaN, never as its last position, when

- the converged window holds less than ``min_mass_px`` pixels' worth of skin probability (empty or tiny window: the
  part is hidden, or out of the search window);
- its position jumped more than ``max_jump_fraction`` of the person's height from the prediction;
- two trackers collapsed on one blob (centres closer than ``collapse_fraction`` of their mean size): the one further
  from its own prediction is lost.

Lost parts are re-acquired each frame from the skin blobs that no tracker holds, preferring blobs at the silhouette's
extremities in the part's place: the head's blob in the silhouette's top part, the feet's in the bottom part, hands
left or right of the head by the person's side; a part with a recent position takes the nearest such blob. Such a
position is fresh (measured in this frame) and flagged :data:`vhcap.REACQUIRED`; a part tracked on from its last
position is :data:`vhcap.MEASURED`, a lost one :data:`vhcap.LOST` (the status codes are vhcap's, shared with the 3D
motion filter).

**Which part is which.** Left and right by the image side only hold while the person faces the camera; a person who
turns, crosses the legs or puts a hand on the head breaks them. A caller with a 3D track hands in ``identity_uv``, the
projection of each part's 3D prediction: where it is known it decides, in place of the side rules, which of two
trackers on one blob keeps it, whether the two feet (or hands) are to be swapped back, and which free blob a lost part
takes. Without it (no 3D yet, a client on its own) the side rules apply.

Coordinates are (u, v) = (col, row) pixels; windows are OpenCV's (x, y, w, h).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt

from vhcap import LOST, MEASURED, PART_NAMES, REACQUIRED
from vhcap.stages.skin import SkinModel

log = logging.getLogger(__name__)

_HEAD, _L_HAND, _R_HAND, _L_FOOT, _R_FOOT = range(len(PART_NAMES))


class TrackError(ValueError):
    """Bad tracker input (shapes, windows, parameters)."""


@dataclass(frozen=True)
class TrackParams:
    """CamShift and loss-detection settings; lengths relative to the person's height in the view unless ``_px``."""

    mode: str = "histogram"  # the probability image: "histogram" back-projection or "interval" test
    max_iterations: int = 10
    epsilon_px: float = 0.5
    #: The search window: the part's last window grown by this factor, about the predicted position.
    search_scale: float = 1.5
    min_window_px: int = 5
    #: Windows are clipped to this fraction of the person's height (CamShift grows over a large skin area) ...
    max_window_fraction: float = 0.3
    #: ... and to this many times the part's reference size (the larger side of its initial window).
    max_window_scale: float = 1.6
    #: CamShift sees the search window plus this fraction of its size on each side.
    context_fraction: float = 0.25
    #: Fewer skin pixels (probability sum / 255) than this in the converged window: lost.
    min_mass_px: float = 2.5
    #: Further than this from the prediction (fraction of the person's height): lost.
    max_jump_fraction: float = 0.15
    #: A part seen in the last ``retry_frames`` frames (0: last frame only, -1: never) whose prediction (last position
    #: plus velocity, or the 3D track's) finds nothing is searched for again at its last position.
    retry_frames: int = 3
    #: Two parts whose centres are closer than this fraction of their mean window size have collapsed.
    collapse_fraction: float = 0.5
    #: Re-acquisition: skin blobs of probability >= this and at least this many pixels.
    blob_threshold: int = 64
    blob_min_px: int = 4
    #: A part seen in the last ``memory_frames`` frames re-acquires only blobs it could have reached since (the jump
    #: limit per frame it has been gone); after that, any free blob in its place.
    memory_frames: int = 15
    #: The head's blob must lie in this top fraction of the silhouette, the feet's in this bottom fraction.
    head_zone: float = 0.3
    foot_zone: float = 0.3
    #: The person's left foot stays on the person's left of the right foot (no crossed legs): restore that order.
    ordered_feet: bool = True
    #: Parts that may share one blob side by side (feet together): split it when it holds this many times the
    #: skin of one of them, instead of losing one.
    split_pairs: tuple[tuple[int, int], ...] = ((3, 4),)
    split_mass_ratio: float = 1.15
    #: A split pair is undone when a free blob in the foot zone holds this fraction of a part's reference skin.
    unsplit_mass_fraction: float = 0.5
    #: With ``identity_uv``: the parts of a pair (hands, feet) are swapped when the swapped labels lie closer to the
    #: identity positions by this fraction of the person's height (summed over both parts) ...
    swap_margin_fraction: float = 0.03
    #: ... and by this factor.
    swap_ratio: float = 0.6
    #: Report the head's centre from the silhouette rather than the centroid of its visible skin (hair or a cap
    #: covers the top and back of the head, so the skin is the face, in front: 4-5 cm off the centre): the crown is
    #: the top of the silhouette above the face, and the centre lies ``head_radius_fraction`` of the person's
    #: (init-pose) height below it (the studio adult's head: 0.112 m of 1.73 m), midway across the head's rows there.
    #: Falls back to the skin's centroid where the silhouette above the face does not end within reach (an arm raised
    #: over the head; a hand resting on the crown is not caught, and lifts the centre by its thickness).
    head_from_silhouette: bool = True
    head_radius_fraction: float = 0.0647

    def __post_init__(self) -> None:
        if self.mode not in ("histogram", "interval"):
            raise TrackError(f"track parameter mode = {self.mode!r}: expected 'histogram' or 'interval'")
        if self.search_scale < 1 or self.min_window_px < 1 or self.max_iterations < 1:
            raise TrackError("track parameters: need search_scale >= 1, min_window_px >= 1, max_iterations >= 1")


@dataclass(frozen=True)
class ViewObservation:
    """One view's tracked parts in one frame, PART_NAMES order."""

    camera: str
    centres_uv: npt.NDArray[np.float64]  # (5, 2), nan where lost
    status: npt.NDArray[np.int8]  # (5,) vhcap.LOST / MEASURED / REACQUIRED
    windows: npt.NDArray[np.int64]  # (5, 4) x, y, w, h of the converged window (the last one where lost)
    mass_px: npt.NDArray[np.float64]  # (5,) skin pixels in the window
    axis_uv: npt.NDArray[np.float64]  # (5, 2) unit direction of the blob's major axis (sign arbitrary)
    elongation: npt.NDArray[np.float64]  # (5,) sqrt of the ratio of the blob's second moments (1 = round)
    length_px: npt.NDArray[np.float64]  # (5,) blob extent along the major axis (4 standard deviations)

    @property
    def found(self) -> npt.NDArray[np.bool_]:
        return self.status != LOST


class ViewTracker:
    """Five CamShift trackers on one camera's frames.

    ``windows`` (5, 4) are the parts' initial windows, ``person_height_px`` the person's height in this view (for the
    jump and size limits), ``person_left_is_image_right`` whether the person's left appears on the image's right (true
    for a camera the person faces).
    """

    def __init__(self, camera: str, skin: SkinModel, windows: npt.ArrayLike, *, person_height_px: float,
                 image_size: tuple[int, int], person_left_is_image_right: bool = True,
                 params: TrackParams | None = None) -> None:
        self.camera = camera
        self.skin = skin
        self.params = params if params is not None else TrackParams()
        w = np.array(windows, np.int64)
        if w.shape != (len(PART_NAMES), 4) or (w[:, 2:] <= 0).any():
            raise TrackError(f"camera {camera!r}: initial windows must be (5, 4) x, y, w, h with w, h > 0, got "
                             f"{w.tolist()}")
        if not person_height_px > 0:
            raise TrackError(f"camera {camera!r}: person_height_px must be positive, got {person_height_px!r}")
        self.width, self.height = image_size
        self.person_height_px = float(person_height_px)
        self.left_is_right = bool(person_left_is_image_right)
        self.windows = w
        self.reference_size = w[:, 2:].max(axis=1).astype(np.float64)
        # Skin pixels a part shows when alone: a running mean from its first frame (before: a filled ellipse).
        self.reference_mass = 0.6 * w[:, 2] * w[:, 3]
        self._mass_seen = np.zeros(len(PART_NAMES), bool)
        self.centres = np.column_stack([w[:, 0] + (w[:, 2] - 1) / 2.0, w[:, 1] + (w[:, 3] - 1) / 2.0])
        self.velocity = np.zeros((len(PART_NAMES), 2))
        self.frames_since_seen = np.zeros(len(PART_NAMES), np.int64)
        self.was_found = np.ones(len(PART_NAMES), bool)
        self.prob = np.zeros((self.height, self.width), np.uint8)
        self._last_roi = (0, 0, self.width, self.height)
        p = self.params
        self._criteria = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, p.max_iterations, p.epsilon_px)

    # -- one frame ------------------------------------------------------------------------------------------------

    def update(self, frame_bgr: npt.NDArray[np.uint8], silhouette: npt.NDArray, *,
               predicted_uv: npt.ArrayLike | None = None,
               identity_uv: npt.ArrayLike | None = None) -> ViewObservation:
        """Track the five parts in one frame (BGR (H, W, 3) uint8, silhouette (H, W) 0/1).

        ``predicted_uv`` (5, 2), NaN where unknown, replaces the tracker's own constant-velocity prediction (where the
        search starts). ``identity_uv`` (5, 2), NaN where unknown, is where each part is expected by a 3D track: it
        decides which part a blob belongs to (see the module's notes).
        """
        p = self.params
        if frame_bgr.shape[:2] != (self.height, self.width) or silhouette.shape != (self.height, self.width):
            raise TrackError(f"camera {self.camera!r}: frame {frame_bgr.shape[:2]} / silhouette {silhouette.shape} "
                             f"differ from the tracker's {self.height}x{self.width}")
        sil8 = silhouette if silhouette.dtype == np.uint8 else silhouette.astype(np.uint8)
        roi = cv2.boundingRect(sil8)
        x0, y0, rw, rh = self._last_roi
        self.prob[y0: y0 + rh, x0: x0 + rw] = 0
        self._last_roi = roi
        prob = self.skin.probability(frame_bgr, sil8, mode=p.mode, roi=roi, out=self.prob)

        guess = self.centres + self.velocity
        known = self.frames_since_seen <= p.memory_frames
        if predicted_uv is not None:
            pred = np.asarray(predicted_uv, np.float64).reshape(len(PART_NAMES), 2)
            have = np.isfinite(pred).all(axis=1)
            guess[have] = pred[have]
            known = known | have

        n = len(PART_NAMES)
        if identity_uv is not None:
            ident = np.asarray(identity_uv, np.float64).reshape(n, 2)
        else:
            ident = np.full((n, 2), np.nan)
        centres = np.full((n, 2), np.nan)
        status = np.full(n, LOST, np.int8)
        windows = self.windows.copy()
        mass = np.zeros(n)
        axis = np.tile([1.0, 0.0], (n, 1))
        elong = np.ones(n)
        length = np.zeros(n)
        max_win = max(p.min_window_px, int(round(p.max_window_fraction * self.person_height_px)))
        max_jump = p.max_jump_fraction * self.person_height_px
        for k in range(n):
            if not known[k]:
                continue
            limit = min(max_win, int(np.ceil(p.max_window_scale * self.reference_size[k])))
            found = self._camshift(prob, guess[k], self.windows[k, 2:], limit, max_jump)
            if found is None and self.frames_since_seen[k] <= p.retry_frames:
                # A part that stopped or turned (a hand at the top of a swing) is where it was, not where its
                # velocity or the 3D track points: try there when the prediction finds nothing.
                last = self.centres[k]
                if np.isfinite(last).all() and abs(last[0] - guess[k, 0]) + abs(last[1] - guess[k, 1]) >= 1:
                    found = self._camshift(prob, last, self.windows[k, 2:], limit, max_jump)
            if found is not None:
                win, m = found
                centres[k], status[k], windows[k], mass[k] = m[1:3], MEASURED, win, m[0]
                axis[k], elong[k], length[k] = m[3:5], m[5], m[6]

        self._split_now = np.zeros(n, bool)
        self._resolve_collapses(prob, centres, status, windows, mass, guess, ident)
        if self._split_now.any():
            self._unsplit(prob, roi, centres, status, windows, mass, axis, elong, length, ident)
        if (status == LOST).any():
            self._reacquire(prob, roi, centres, status, windows, mass, axis, elong, length, guess, known, ident)
        arrays = (centres, status, windows, mass, axis, elong, length)
        feet_by_identity = False
        for a, b in ((_L_HAND, _R_HAND), (_L_FOOT, _R_FOOT)):
            if status[a] == LOST or status[b] == LOST or not np.isfinite(ident[[a, b]]).all():
                continue
            feet_by_identity |= a == _L_FOOT
            if self._swapped(centres[a], centres[b], ident[a], ident[b]):
                for array in arrays:
                    array[[a, b]] = array[[b, a]]
        if p.ordered_feet and not feet_by_identity and status[_L_FOOT] != LOST and status[_R_FOOT] != LOST:
            # Feet do not cross: after they touch, two trackers may have swapped blobs. Swap them back.
            left_u, right_u = centres[_L_FOOT, 0], centres[_R_FOOT, 0]
            if (left_u < right_u) == self.left_is_right:
                for array in (centres, status, windows, mass, axis, elong, length):
                    array[[_L_FOOT, _R_FOOT]] = array[[_R_FOOT, _L_FOOT]]

        # Bookkeeping for the next frame's prediction.
        found = status != LOST
        new_velocity = np.where((found & self.was_found)[:, None], centres - self.centres, 0.0)
        self.velocity = np.where(found[:, None], np.nan_to_num(new_velocity), 0.0)
        self.centres = np.where(found[:, None], centres, self.centres)
        self.windows = np.where(found[:, None], windows, self.windows)
        self.frames_since_seen = np.where(found, 0, self.frames_since_seen + 1)
        self.was_found = found
        alone = (status == MEASURED) & (mass > 0) & ~self._split_now
        first = alone & ~self._mass_seen
        self.reference_mass = np.where(first, mass, np.where(alone, 0.9 * self.reference_mass + 0.1 * mass,
                                                             self.reference_mass))
        self._mass_seen |= alone
        if p.head_from_silhouette and status[_HEAD] != LOST:
            radius = p.head_radius_fraction * self.person_height_px
            head = head_centre(sil8, centres[_HEAD], radius)
            if head is not None:
                centres = centres.copy()
                centres[_HEAD] = head
        return ViewObservation(camera=self.camera, centres_uv=centres, status=status, windows=windows, mass_px=mass,
                               axis_uv=axis, elongation=elong, length_px=length)

    def swap_parts(self, a: int, b: int) -> None:
        """Exchange the state of parts ``a`` and ``b``: each tracker was following the other's part."""
        for array in (self.centres, self.velocity, self.windows, self.frames_since_seen, self.was_found,
                      self.reference_mass, self._mass_seen):
            array[[a, b]] = array[[b, a]]

    def restart_part(self, k: int, centre_uv: npt.ArrayLike | None) -> None:
        """Part ``k``'s tracker held something else: search afresh next frame, about ``centre_uv`` (NaN or None: with
        no recent position, from the silhouette's extremities)."""
        self.velocity[k] = 0.0
        self.was_found[k] = False
        uv = None if centre_uv is None else np.asarray(centre_uv, np.float64)
        if uv is not None and np.isfinite(uv).all():
            self.centres[k] = uv
            self.frames_since_seen[k] = max(int(self.frames_since_seen[k]), 1)
        else:
            self.frames_since_seen[k] = self.params.memory_frames + 1

    def reseat_part(self, k: int, centre_uv: npt.ArrayLike) -> None:
        """Part ``k``'s tracker disagreed with the 3D point the other views agreed on: next frame it predicts from
        ``centre_uv`` (the point's projection) and may re-acquire there."""
        self.centres[k] = np.asarray(centre_uv, np.float64)
        self.velocity[k] = 0.0
        self.frames_since_seen[k] = 1
        self.was_found[k] = False

    def _camshift(self, prob, start, size, limit: int, max_jump: float):
        """CamShift from ``start`` (u, v) with a window of ``size`` (w, h) grown by ``search_scale``: (window,
        moments) of the converged window, or None when it holds too little skin or ends more than ``max_jump`` from
        ``start``."""
        p = self.params
        window = self._search_window(start, size, limit)
        if window is None:
            return None
        # CamShift measures the blob in its window grown by 10 px (OpenCV's fixed tolerance), which at 320x240
        # reaches the other foot or the head: give it only the search window and a margin to look at.
        x, y, w, h = window
        margin = max(2, int(round(p.context_fraction * max(w, h))))
        xa, ya = max(x - margin, 0), max(y - margin, 0)
        xb, yb = min(x + w + margin, self.width), min(y + h + margin, self.height)
        try:
            _, win = cv2.CamShift(prob[ya:yb, xa:xb], (x - xa, y - ya, w, h), self._criteria)
        except cv2.error:
            return None
        win = self._clip_window((win[0] + xa, win[1] + ya, win[2], win[3]), limit)
        if win is None:
            return None
        m = _moments(prob, win)
        if m is None or m[0] < p.min_mass_px or np.hypot(*(m[1:3] - start)) > max_jump:
            return None
        return win, m

    def _swapped(self, ca, cb, ia, ib) -> bool:
        """Whether two parts found at ``ca``, ``cb`` are each nearer the other's identity position (ia, ib)."""
        p = self.params
        straight = np.hypot(*(ca - ia)) + np.hypot(*(cb - ib))
        crossed = np.hypot(*(ca - ib)) + np.hypot(*(cb - ia))
        return bool(crossed < p.swap_ratio * straight and
                    straight - crossed > p.swap_margin_fraction * self.person_height_px)

    # -- helpers --------------------------------------------------------------------------------------------------

    def _search_window(self, centre: np.ndarray, size: np.ndarray, max_win: int) -> tuple[int, int, int, int] | None:
        p = self.params
        if not np.isfinite(centre).all():
            return None
        w, h = (np.clip(size * p.search_scale, p.min_window_px, max_win)).astype(int)
        x = int(round(centre[0] - (w - 1) / 2))
        y = int(round(centre[1] - (h - 1) / 2))
        x0, y0 = max(x, 0), max(y, 0)
        x1, y1 = min(x + w, self.width), min(y + h, self.height)
        if x1 - x0 < 1 or y1 - y0 < 1:
            return None
        return x0, y0, x1 - x0, y1 - y0

    def _clip_window(self, win, max_win: int) -> tuple[int, int, int, int] | None:
        x, y, w, h = (int(v) for v in win)
        if w <= 0 or h <= 0:
            return None
        if w > max_win or h > max_win:  # shrink about the centre
            cx, cy = x + w / 2, y + h / 2
            w, h = min(w, max_win), min(h, max_win)
            x, y = int(round(cx - w / 2)), int(round(cy - h / 2))
        x0, y0 = max(x, 0), max(y, 0)
        x1, y1 = min(x + w, self.width), min(y + h, self.height)
        if x1 - x0 < 1 or y1 - y0 < 1:
            return None
        return x0, y0, x1 - x0, y1 - y0

    def _resolve_collapses(self, prob, centres, status, windows, mass, guess, ident) -> None:
        p = self.params
        tracked = np.flatnonzero(status != LOST)
        for a_i, a in enumerate(tracked):
            for b in tracked[a_i + 1:]:
                if status[a] == LOST or status[b] == LOST:
                    continue
                size = 0.25 * (windows[a, 2] + windows[a, 3] + windows[b, 2] + windows[b, 3])
                if np.hypot(*(centres[a] - centres[b])) >= p.collapse_fraction * size:
                    continue
                if (a, b) in p.split_pairs and self._split(prob, a, b, centres, windows, mass, guess):
                    continue
                # Both on one blob: the part the 3D track puts further from it, else the one that had to move
                # further from its own prediction, lost it.
                ref = ident if np.isfinite(ident[[a, b]]).all() else guess
                da = np.hypot(*(centres[a] - ref[a])) if np.isfinite(ref[a]).all() else np.inf
                db = np.hypot(*(centres[b] - ref[b])) if np.isfinite(ref[b]).all() else np.inf
                loser = a if da > db else b
                status[loser] = LOST
                centres[loser] = np.nan

    def _split(self, prob, a, b, centres, windows, mass, guess) -> bool:
        """Two parts side by side on one blob (feet together): if the blob holds skin for both, cut it across the line
        between their predictions at its centroid and give each part its half. Returns whether it did."""
        p = self.params
        if not (np.isfinite(guess[a]).all() and np.isfinite(guess[b]).all()):
            return False
        apart = guess[a] - guess[b]
        gap = np.hypot(*apart)
        if gap < 1.0:
            return False
        apart /= gap
        x0 = int(min(windows[a, 0], windows[b, 0]))
        y0 = int(min(windows[a, 1], windows[b, 1]))
        x1 = int(max(windows[a, 0] + windows[a, 2], windows[b, 0] + windows[b, 2]))
        y1 = int(max(windows[a, 1] + windows[a, 3], windows[b, 1] + windows[b, 3]))
        patch = prob[y0:y1, x0:x1].astype(np.float64)
        total = patch.sum() / 255.0
        if total < p.split_mass_ratio * max(self.reference_mass[a], self.reference_mass[b]):
            return False
        rows, cols = np.mgrid[y0:y1, x0:x1]
        weight = patch.ravel()
        u, v = cols.ravel().astype(np.float64), rows.ravel().astype(np.float64)
        centre = np.array([np.sum(weight * u), np.sum(weight * v)]) / max(weight.sum(), 1e-9)
        side = (u - centre[0]) * apart[0] + (v - centre[1]) * apart[1] >= 0  # a's side
        halves = []
        for mine in (side, ~side):
            w = weight * mine
            if w.sum() <= 0:
                return False
            halves.append((np.array([np.sum(w * u), np.sum(w * v)]) / w.sum(), w.sum() / 255.0))
        for k, (c, m) in zip((a, b), halves):
            centres[k], mass[k] = c, m
            self._split_now[k] = True
        return True

    def _free_blobs(self, prob, roi, centres, status) -> list:
        """The skin blobs (probability >= ``blob_threshold``, at least ``blob_min_px``) no found part lies in, as
        (window, moments) pairs."""
        p = self.params
        x0, y0, rw, rh = roi
        if rw <= 0 or rh <= 0:
            return []
        blobs = (prob[y0: y0 + rh, x0: x0 + rw] >= p.blob_threshold).astype(np.uint8)
        n, labels, stats, _ = cv2.connectedComponentsWithStats(blobs, connectivity=8)
        candidates = []
        for b in range(1, n):
            bx, by, bw, bh, area = stats[b]
            if area < p.blob_min_px:
                continue
            win = (int(bx + x0), int(by + y0), int(bw), int(bh))
            m = _moments(prob, win, labels=labels, label=b, offset=(x0, y0))
            if m is None:
                continue
            held = any(status[k] != LOST and _inside_window(centres[k], win, grow=1) for k in range(len(status)))
            if not held:
                candidates.append((win, m))
        return candidates

    def _unsplit(self, prob, roi, centres, status, windows, mass, axis, elong, length, ident) -> None:
        """Two feet split on one blob while a foot-sized skin blob lies free in the silhouette's foot zone: one foot
        was hidden behind the other and has come out (the split was wrong). The foot nearer the free blob takes it;
        the other keeps the whole blob."""
        p = self.params
        for a, b in p.split_pairs:
            if not (self._split_now[a] and self._split_now[b]):
                continue
            x0, y0, rw, rh = roi
            foot_line = y0 + rh - p.foot_zone * rh
            free = [(win, m) for win, m in self._free_blobs(prob, roi, centres, status)
                    if m[2] >= foot_line and m[0] >= p.unsplit_mass_fraction * min(self.reference_mass[[a, b]])]
            if not free:
                continue
            middle = 0.5 * (centres[a] + centres[b])
            win, m = min(free, key=lambda wm: np.hypot(*(wm[1][1:3] - middle)))
            # The foot the 3D track puts nearer the free blob moves there (by the split halves without one).
            ref = ident if np.isfinite(ident[[a, b]]).all() else centres
            mover = a if np.hypot(*(ref[a] - m[1:3])) <= np.hypot(*(ref[b] - m[1:3])) else b
            stay = b if mover == a else a
            whole = _moments(prob, tuple(int(v) for v in windows[stay]))
            centres[mover], status[mover], windows[mover], mass[mover] = m[1:3], REACQUIRED, win, m[0]
            axis[mover], elong[mover], length[mover] = m[3:5], m[5], m[6]
            if whole is not None:
                centres[stay], mass[stay] = whole[1:3], whole[0]
                axis[stay], elong[stay], length[stay] = whole[3:5], whole[5], whole[6]
            self._split_now[[a, b]] = False

    def _reacquire(self, prob, roi, centres, status, windows, mass, axis, elong, length, guess, known,
                   ident) -> None:
        p = self.params
        x0, y0, rw, rh = roi
        candidates = self._free_blobs(prob, roi, centres, status)
        if not candidates:
            return
        top, bottom = y0, y0 + rh
        head_line = top + p.head_zone * rh
        foot_line = bottom - p.foot_zone * rh
        head_u = centres[_HEAD, 0] if status[_HEAD] != LOST else x0 + rw / 2
        max_jump = p.max_jump_fraction * self.person_height_px
        taken: set[int] = set()
        # Parts with a recent position first, then by role: head, feet, hands.
        order = sorted(np.flatnonzero(status == LOST), key=lambda k: (not known[k], (0, 3, 4, 1, 2).index(k)))
        for k in order:
            best, best_cost = None, np.inf
            by_identity = bool(np.isfinite(ident[k]).all())
            for i, (win, m) in enumerate(candidates):
                if i in taken:
                    continue
                u, v = m[1], m[2]
                if by_identity:
                    # The 3D track says where the part is: the nearest free blob within a frame's jump of it.
                    cost = np.hypot(u - ident[k, 0], v - ident[k, 1])
                    if cost <= max_jump and cost < best_cost:
                        best, best_cost = i, cost
                    continue
                if k == _HEAD and v > head_line:
                    continue
                if k in (_L_FOOT, _R_FOOT) and v < foot_line:
                    continue
                if k in (_L_FOOT, _R_FOOT) and p.ordered_feet and status[_L_FOOT + _R_FOOT - k] != LOST:
                    other_u = centres[_L_FOOT + _R_FOOT - k, 0]
                    if ((u > other_u) == self.left_is_right) != (k == _L_FOOT):
                        continue
                if k in (_L_HAND, _R_HAND, _L_FOOT, _R_FOOT) and status[_HEAD] != LOST:
                    # The person's left is on the image's right in a view the person faces.
                    on_left = (u > head_u) == self.left_is_right
                    if k in (_L_HAND, _R_HAND) and on_left != (k == _L_HAND) and abs(u - head_u) > 0.05 * rw:
                        continue
                if known[k] and np.isfinite(guess[k]).all():
                    cost = np.hypot(u - guess[k, 0], v - guess[k, 1])
                    # As far as the part may jump in a frame, for each frame it has been gone.
                    if cost > max_jump * (1 + self.frames_since_seen[k]):
                        continue
                else:
                    # No recent position: the blob furthest out from the silhouette's middle (an extremity).
                    cost = -np.hypot(u - (x0 + rw / 2), v - (y0 + rh / 2))
                if cost < best_cost:
                    best, best_cost = i, cost
            if best is None:
                continue
            taken.add(best)
            win, m = candidates[best]
            centres[k], status[k], windows[k], mass[k] = m[1:3], REACQUIRED, win, m[0]
            axis[k], elong[k], length[k] = m[3:5], m[5], m[6]


def head_centre(silhouette: npt.NDArray, skin_uv: npt.ArrayLike, radius_px: float) -> npt.NDArray[np.float64] | None:
    """The head's centre (u, v) in a view from its silhouette: the crown is the top of the silhouette's column band
    (half a head radius either side) that runs up unbroken from the face's centroid ``skin_uv``; the centre lies
    ``radius_px`` below the crown, at the median midpoint of the silhouette runs through the band across the head's
    rows there (a row whose run goes on further than 1.8 radii from the band holds an arm or a hand, and is left
    out). None where the silhouette runs up further than 1.8 radii above the face (a hand or an arm raised above the
    head: the crown of a head under hair lies 1.0-1.6 radii above its face), where the centre would lie further than
    0.8 radii from the face, or where the face is not on the silhouette. (A numba kernel; tests/test_head_centre.py
    holds its NumPy reference.)"""
    u0, v0 = float(skin_uv[0]), float(skin_uv[1])  # type: ignore[index]
    r = float(radius_px)
    if not (r >= 1.0 and np.isfinite(u0) and np.isfinite(v0)):
        return None
    sil = silhouette if silhouette.dtype == np.uint8 else (np.asarray(silhouette) != 0).astype(np.uint8)
    found, u, v = _head_centre_kernel(np.ascontiguousarray(sil), u0, v0, r)
    return np.array([u, v]) if found else None


@numba.njit(cache=True)
def _head_centre_kernel(sil, u0, v0, r):
    """head_centre on a uint8 silhouette: (found, u, v)."""
    h, w = sil.shape
    vi, ui = int(np.round(v0)), int(np.round(u0))
    if not (0 <= vi < h and 0 <= ui < w):
        return False, 0.0, 0.0
    half = max(int(np.round(0.5 * r)), 1)
    b0, b1 = max(ui - half, 0), min(ui + half + 1, w)

    def row_in_band(v):
        for x in range(b0, b1):
            if sil[v, x] != 0:
                return True
        return False

    if not row_in_band(vi):
        return False, 0.0, 0.0
    reach = int(np.ceil(1.8 * r))
    top = vi
    while top - 1 >= 0 and row_in_band(top - 1):
        top -= 1
        if vi - top > reach:
            return False, 0.0, 0.0
    crown = top - 0.5  # the top pixel's upper edge
    centre_v = crown + r
    reach_u = int(np.ceil(1.8 * r))
    lo, hi = max(b0 - reach_u, 0), min(b1 - 1 + reach_u, w - 1)
    last = min(int(np.floor(crown + 1.5 * r)), h - 1)
    mids = np.empty(max(last - top + 1, 0))
    n = 0
    for v in range(top, last + 1):
        start = -1
        for x in range(b0, b1):
            if sil[v, x] != 0:
                start = x
                break
        if start < 0:
            continue
        left, right = start, start
        while left - 1 >= lo and sil[v, left - 1] != 0:
            left -= 1
        while right + 1 <= hi and sil[v, right + 1] != 0:
            right += 1
        if (left == lo and lo > 0 and sil[v, lo - 1] != 0) or (right == hi and hi < w - 1 and sil[v, hi + 1] != 0):
            continue  # the run goes on beyond a head's width: an arm or a hand at the head, no head's row
        mids[n] = 0.5 * (left + right)
        n += 1
    if n == 0:
        return False, 0.0, 0.0
    centre_u = np.median(mids[:n])
    # The face lies on the head: a centre further than 0.8 radii from it is no head's (an arm along the head, a
    # raised hand that ends the run up at its own top).
    if np.hypot(centre_u - u0, centre_v - v0) > 0.8 * r:
        return False, 0.0, 0.0
    return True, centre_u, centre_v


def _moments(prob: np.ndarray, win, *, labels=None, label: int = 0, offset=(0, 0)):
    """(mass_px, u, v, axis_u, axis_v, elongation, length_px) of the probability in window ``win`` (x, y, w, h), or
    None if it is empty. With ``labels`` only the pixels of one connected component count."""
    x, y, w, h = win
    patch = prob[y: y + h, x: x + w]
    if labels is not None:
        ox, oy = offset
        patch = np.where(labels[y - oy: y - oy + h, x - ox: x - ox + w] == label, patch, 0).astype(np.uint8)
    m = cv2.moments(patch, binaryImage=False)
    if m["m00"] <= 0:
        return None
    mass = m["m00"] / 255.0
    u = m["m10"] / m["m00"] + x
    v = m["m01"] / m["m00"] + y
    mu20, mu02, mu11 = m["mu20"] / m["m00"], m["mu02"] / m["m00"], m["mu11"] / m["m00"]
    half_trace, det_term = 0.5 * (mu20 + mu02), np.hypot(0.5 * (mu20 - mu02), mu11)
    major, minor = half_trace + det_term, max(half_trace - det_term, 1e-6)
    angle = 0.5 * np.arctan2(2 * mu11, mu20 - mu02)
    # A pixel's own extent (variance 1/12 per axis) keeps one-pixel-wide blobs from counting as infinitely long.
    elongation = float(np.sqrt((major + 1 / 12) / (minor + 1 / 12)))
    return np.array([mass, u, v, np.cos(angle), np.sin(angle), elongation, 4.0 * np.sqrt(major)])


def _inside_window(centre: np.ndarray, win, *, grow: int = 0) -> bool:
    if not np.isfinite(centre).all():
        return False
    x, y, w, h = win
    return x - grow <= centre[0] <= x + w - 1 + grow and y - grow <= centre[1] <= y + h - 1 + grow
