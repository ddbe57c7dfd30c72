"""Head, hands and feet as the silhouette's extremities, where colour cannot tell them from the clothes (issue 16,
item 2: geometry when colour cannot decide).

Beige, khaki and brown cloth has the colour of skin within the shading of either; when a view's skin model is refused
for that (:mod:`vhcap.stages.skin`), its trackers run on an image made from the silhouette alone:

- the geodesic distance g of every silhouette pixel from the torso, the silhouette's thickest point (the maximum of
  its distance transform), along 8-connected paths inside the silhouette (a breadth-first search, :func:`_geodesic`);
- a pixel is an *end* when no pixel within ``reach_fraction`` of the person's height, along paths inside the
  silhouette (:func:`geodesic_dilation`), lies more than ``end_fraction`` of it further from the torso: the last
  ``end_fraction`` of every limb whose tip is a local maximum of g, which the init pose's head, hands and feet are.
  Along a limb, g grows by the reach within it, so the rule needs ``reach_fraction > end_fraction``;
- ends nearer the torso than ``min_fraction`` are dropped (a shoulder's bump, the crotch).

The image is 255 on the ends and 0 elsewhere. A hand's end region, ``end_fraction`` 0.07 of a 1.75 m person's
height (12 cm), is about the hand (0.1 put the hands' centres 3.1-3.9 cm off, 0.07 2.5, on a khaki-trousered take
with true silhouettes); a foot's, an end on the floor, reaches ``foot_end_fraction`` up from the sole (0.05: the feet
1.7-2.3 cm off, 6.9-9.3 with the hands' depth). A part that touches the body (a hand on the hip, in front of the
chest) is no extremity and is lost until it leaves; the tracker's 3D prediction bridges it.

:class:`ExtremityModel` has the skin model's interface (``probability``) so that a :class:`vhcap.stages.track
.ViewTracker` runs on it unchanged; :func:`fit_extremity_model` measures on the init frames how much of the labelled
parts and of the clothes the ends cover, and refuses when the parts are not the silhouette's extremities.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES

log = logging.getLogger(__name__)


class ExtremityError(ValueError):
    """The init pose's parts are not the silhouette's extremities in this view."""


@dataclass(frozen=True)
class ExtremityParams:
    #: An end region reaches this fraction of the person's height (in the view) in from the limb's tip ...
    end_fraction: float = 0.07
    #: ... within a window reaching this fraction of it (must be larger) ...
    reach_fraction: float = 0.2
    #: ... and lies at least this fraction of it (geodesic) from the torso.
    min_fraction: float = 0.1
    #: Ends on the floor (their lowest pixel within ``floor_fraction`` of the silhouette's) are feet, which show
    #: less of the limb than a hand or a head: they reach in this fraction of the person's height.
    foot_end_fraction: float = 0.05
    floor_fraction: float = 0.03
    #: A person taller than this (pixels) is measured at a coarser step (``extremity_image``): the geodesic steps
    #: grow with the height, and at 640x480 half the rows tell the ends as well.
    max_height_px: int = 160
    #: The model is refused when the ends cover less than this of the labelled parts in the init frames, or any part
    #: not at all ...
    min_part_fraction: float = 0.3
    #: ... or more of the clothes (the silhouette outside the parts) than this.
    max_clothes_fraction: float = 0.12

    def __post_init__(self) -> None:
        if not 0 < self.end_fraction < self.reach_fraction < 1 or not 0 <= self.min_fraction < 1:
            raise ExtremityError(f"extremity parameters: need 0 < end_fraction {self.end_fraction} < reach_fraction "
                                 f"{self.reach_fraction} < 1 and 0 <= min_fraction {self.min_fraction} < 1")


@numba.njit(cache=True, nogil=True)
def _geodesic(sil: np.ndarray, seed_row: int, seed_col: int, out: np.ndarray) -> int:
    """Breadth-first 8-connected steps from the seed over ``sil`` (H, W) uint8 != 0 into ``out`` (H, W) int32, -1
    where unreached; returns the largest distance."""
    h, w = sil.shape
    out[:, :] = -1
    if sil[seed_row, seed_col] == 0:
        return -1
    queue = np.empty(h * w, np.int64)
    head, tail = 0, 0
    out[seed_row, seed_col] = 0
    queue[tail] = seed_row * w + seed_col
    tail += 1
    far = 0
    while head < tail:
        index = queue[head]
        head += 1
        r, c = index // w, index % w
        d = out[r, c] + 1
        for dr in (-1, 0, 1):
            rr = r + dr
            if rr < 0 or rr >= h:
                continue
            for dc in (-1, 0, 1):
                cc = c + dc
                if (dr == 0 and dc == 0) or cc < 0 or cc >= w:
                    continue
                if sil[rr, cc] != 0 and out[rr, cc] < 0:
                    out[rr, cc] = d
                    far = max(far, d)
                    queue[tail] = rr * w + cc
                    tail += 1
    return far


def geodesic_from_torso(silhouette: npt.NDArray[np.uint8]) -> tuple[npt.NDArray[np.int32], tuple[int, int]]:
    """(g (H, W) int32, -1 off the torso's component; the torso's (row, col)): 8-connected steps from the
    silhouette's thickest point."""
    sil = np.ascontiguousarray(silhouette != 0, np.uint8)
    g = np.full(sil.shape, -1, np.int32)
    if not sil.any():
        return g, (-1, -1)
    dist = cv2.distanceTransform(sil, cv2.DIST_L2, 3)
    row, col = np.unravel_index(int(np.argmax(dist)), dist.shape)
    _geodesic(sil, int(row), int(col), g)
    return g, (int(row), int(col))


_STEP = np.ones((3, 3), np.uint8)


def geodesic_dilation(values: npt.NDArray[np.float32], inside: npt.NDArray[np.bool_], steps: int) -> np.ndarray:
    """The largest of ``values`` within ``steps`` 8-connected steps inside ``inside`` (-1 outside): one 3x3 dilation
    a step, cut back to ``inside`` after each, so that a raised arm beside the head is as far from it as the path
    through the shoulder, not as the pixels between."""
    cap = np.where(inside, np.float32(np.inf), np.float32(-1.0))
    out = np.where(inside, values, np.float32(-1.0)).astype(np.float32)
    for _ in range(steps):
        out = cv2.min(cv2.dilate(out, _STEP, borderType=cv2.BORDER_CONSTANT, borderValue=-1.0), cap)
    return out


def extremity_image(silhouette: npt.NDArray, *, params: ExtremityParams | None = None,
                    roi: tuple[int, int, int, int] | None = None,
                    out: npt.NDArray[np.uint8] | None = None) -> npt.NDArray[np.uint8]:
    """The ends of a silhouette (H, W): 255 on them, 0 elsewhere (the module's notes). ``roi`` (x, y, w, h), the
    silhouette's bounding box say, restricts the work; outside it ``out`` is left as it was. A person taller than
    ``max_height_px`` is measured on every k-th row and column (the image cut back to the full silhouette)."""
    p = params if params is not None else ExtremityParams()
    h, w = silhouette.shape[:2]
    if out is None:
        out = np.zeros((h, w), np.uint8)
    x, y, bw, bh = roi if roi is not None else (0, 0, w, h)
    if bw <= 0 or bh <= 0:
        return out
    target = out[y: y + bh, x: x + bw]
    sil = np.asarray(silhouette[y: y + bh, x: x + bw]) != 0
    rows = np.flatnonzero(sil.any(axis=1))
    if len(rows) == 0:
        target[:] = 0
        return out
    step = max(1, -(-int(rows[-1] - rows[0] + 1) // p.max_height_px))
    if step == 1:
        ends = _ends(sil, p)
    else:
        small = _ends(np.ascontiguousarray(sil[::step, ::step]), p).astype(np.uint8)
        ends = (np.repeat(np.repeat(small, step, axis=0), step, axis=1)[:bh, :bw] != 0) & sil
    np.multiply(ends, 255, out=target, casting="unsafe")
    return out


def _ends(sil: npt.NDArray[np.bool_], p: ExtremityParams) -> npt.NDArray[np.bool_]:
    """The ends of a (cropped, non-empty) silhouette, bool."""
    rows = np.flatnonzero(sil.any(axis=1))
    height = float(rows[-1] - rows[0] + 1)
    g, _ = geodesic_from_torso(sil)
    gf = g.astype(np.float32)
    furthest = geodesic_dilation(gf, g >= 0, max(1, round(p.reach_fraction * height)))
    ends = (g >= 0) & (gf >= furthest - p.end_fraction * height) & (gf >= p.min_fraction * height)
    if p.foot_end_fraction < p.end_fraction:
        _, labels, stats, _ = cv2.connectedComponentsWithStats(ends.astype(np.uint8), connectivity=8)
        bottom = stats[1:, cv2.CC_STAT_TOP] + stats[1:, cv2.CC_STAT_HEIGHT] - 1
        on_floor = np.flatnonzero(bottom >= rows[-1] - p.floor_fraction * height) + 1
        if len(on_floor):
            feet = np.isin(labels, on_floor)
            ends &= ~feet | (gf >= furthest - p.foot_end_fraction * height)
    return ends


@dataclass(frozen=True)
class ExtremityModel:
    """A view's parts as its silhouette's extremities, with the skin model's ``probability`` interface."""

    camera: str
    part_fraction: float  # of the labelled parts' pixels on the ends, in the init frames
    clothes_fraction: float  # of the clothes pixels on the ends
    params: ExtremityParams

    kind = "geometry"

    def separability_text(self) -> str:
        return (f"the silhouette's ends cover {self.part_fraction:.0%} of the parts and {self.clothes_fraction:.1%} "
                f"of the clothes")

    def probability(self, frame_bgr: npt.NDArray[np.uint8], silhouette: npt.NDArray, *, mode: str = "histogram",
                    roi: tuple[int, int, int, int] | None = None,
                    out: npt.NDArray[np.uint8] | None = None) -> npt.NDArray[np.uint8]:
        """The ends of ``silhouette`` (the frame's colours are not used; ``mode`` is accepted for the interface)."""
        return extremity_image(silhouette, params=self.params, roi=roi, out=out)


def fit_extremity_model(silhouettes: Sequence[npt.NDArray], part_masks: Sequence[npt.NDArray[np.bool_]],
                        clothes_masks: Sequence[npt.NDArray[np.bool_]], *, camera: str = "",
                        params: ExtremityParams | None = None) -> ExtremityModel:
    """The extremity model of a view from its init frames: ``silhouettes`` (H, W), ``part_masks`` (5, H, W) and
    ``clothes_masks`` (H, W) per frame, as for :func:`vhcap.stages.skin.fit_skin_model`. Raises
    :class:`ExtremityError` naming the camera and the parts the ends miss."""
    p = params if params is not None else ExtremityParams()
    where = f"camera {camera!r}" if camera else "extremity model"
    if not (len(silhouettes) == len(part_masks) == len(clothes_masks)) or len(silhouettes) == 0:
        raise ExtremityError(f"{where}: need the same number (>= 1) of silhouettes, part masks and clothes masks")
    on_part = np.zeros(len(PART_NAMES))
    part_total = np.zeros(len(PART_NAMES))
    on_clothes = clothes_total = 0
    for sil, parts, clothes in zip(silhouettes, part_masks, clothes_masks):
        ends = extremity_image(np.asarray(sil), params=p) != 0
        for k in range(len(PART_NAMES)):
            on_part[k] += (ends & parts[k]).sum()
            part_total[k] += parts[k].sum()
        on_clothes += int((ends & clothes).sum())
        clothes_total += int(clothes.sum())
    per_part = on_part / np.maximum(part_total, 1)
    part_fraction = float(on_part.sum() / max(part_total.sum(), 1))
    clothes_fraction = on_clothes / max(clothes_total, 1)
    missed = [PART_NAMES[k] for k in range(len(PART_NAMES)) if per_part[k] == 0]
    if missed or part_fraction < p.min_part_fraction or clothes_fraction > p.max_clothes_fraction:
        raise ExtremityError(
            f"{where}: the silhouette's ends cover {part_fraction:.0%} of the head, hands and feet (at least "
            f"{p.min_part_fraction:.0%} needed{'; none of ' + ', '.join(missed) if missed else ''}) and "
            f"{clothes_fraction:.0%} of the clothes (at most {p.max_clothes_fraction:.0%}): the parts are not the "
            f"silhouette's extremities here (is the person in the init pose, arms spread clear of the body?)")
    model = ExtremityModel(camera=camera, part_fraction=part_fraction, clothes_fraction=clothes_fraction, params=p)
    log.info("%s: head, hands and feet from the silhouette's ends: %s", where, model.separability_text())
    return model
