"""Skin colour of one camera view, and its probability image (METHOD.md step 4; paper section 3.3).

From the pixels of head, hands and feet in the init pose (the GVD decomposition's terminal regions in the front views;
discs around the parts' projections in the other views) a :class:`SkinModel` holds:

- the average skin colour in HSV and tolerance intervals around it (robust: median and median absolute deviation,
  since a region cut at an expected length rather than at a constriction also holds some sleeve or trouser pixels);
- a hue-saturation histogram of the pixels inside the intervals, for back-projection.

Each frame, :meth:`SkinModel.probability` gives the grey-level probability image the trackers run on: the histogram
back-projected on the background-subtracted frame (pixels outside the silhouette are 0), or with ``mode="interval"``
the paper's faster alternative, 255 where the pixel lies in all three intervals.

**Skin against the clothes, where the intervals cannot tell them apart.** Beige, khaki and brown cloth has the hue
of every skin tone, and dark skin in dim light or under a webcam's noise has no stable hue at all: the intervals
then hold the clothes too, or not the skin, and are refused. With ``SkinParams.learned="fallback"`` (the default) a
refused view learns its skin against its own clothes instead, in full colour with brightness included
(:func:`fit_learned_skin_model`): the init pose gives both classes (head, hands and feet against the rest of the
silhouette), and a 3D histogram ratio over two log-chromaticities and a log-brightness (Jones and Rehg's Bayes skin
detector, learned per person) separates them, baked into a (64, 64, 64) BGR table for one ``cv2.calcBackProject`` a
frame. Light skin and brown cloth of one hue differ in brightness; dark skin and black trousers too. Its
separability (skin samples kept, clothes called skin, the classes' overlap) is measured on the init frames, logged
and kept on the model; it is refused only when the classes overlap, with a message that says what to wear. Views the
intervals separate keep them: on the studio's own look the intervals' histogram tracks the side views' feet better
than the learned table did (issue 16's first attempt, reverted: the live path's median 1.45 -> 2.92 cm).
``learned="always"`` and ``"never"`` measure either alone.

HSV is OpenCV's 8-bit convention: hue 0..179 (degrees / 2, red at 0 wrapping to 179), saturation and value 0..255.
"""

from __future__ import annotations

import functools
import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import numpy.typing as npt
from scipy import ndimage

from vhcap import PART_NAMES
from vhcap.stages.extremities import (
    ExtremityError,
    ExtremityModel,
    ExtremityParams,
    fit_extremity_model,
)

log = logging.getLogger(__name__)

HUE_RANGE = 180
#: The learned model: added to each 8-bit channel before the log-chromaticities and the log-brightness ...
LOG_OFFSET = 4.0
#: ... the (u, v) log-chromaticity range its histograms cover (colours beyond fall in the edge bins): 1/4.5..4.5 ...
CHROMA_RANGE = (-1.5, 1.5)
#: ... the log-brightness range, black to white ...
LUMA_RANGE = (float(np.log(3 * LOG_OFFSET)), float(np.log(3 * 255 + 3 * LOG_OFFSET)))
#: ... and the levels per BGR channel of its lookup table (256 / LUT_LEVELS 8-bit values a cell).
LUT_LEVELS = 64
#: SkinParams.learned: the intervals, the learned table where they are refused; the table alone; the intervals alone.
LEARNED_MODES = ("fallback", "always", "never")


class SkinError(ValueError):
    """The skin colour cannot be learned or is not distinctive (no skin pixels, skin-coloured clothes)."""


@dataclass(frozen=True)
class SkinParams:
    """How the skin model is learned and applied."""

    hue_bins: int = 30
    saturation_bins: int = 32
    #: Pixels darker or greyer than this have no reliable hue and are never skin.
    min_value: int = 30
    min_saturation: int = 25
    #: Interval half-width in robust standard deviations (1.4826 * MAD) ...
    interval_sigmas: float = 3.0
    #: ... and at least this much (hue, saturation, value).
    min_half_width: tuple[float, float, float] = (5.0, 30.0, 60.0)
    #: Back-projection values are scaled so that the histogram's peak is 255.
    #: A skin model fails when its hue interval would be wider than this either side (OpenCV hue units) ...
    max_hue_half_width: float = 30.0
    #: ... or fewer of the parts' pixels than this fall in its intervals (no common skin colour) ...
    min_part_fraction: float = 0.35
    #: ... or when more of the clothes pixels (the silhouette outside head, hands and feet) than this do.
    max_clothes_fraction: float = 0.12
    #: Where the intervals are refused, learn the skin against the clothes (LEARNED_MODES; see the module's notes).
    learned: str = "fallback"
    #: The learned model's histogram bins per log-chromaticity axis (over CHROMA_RANGE: 0.094 a bin) and along
    #: log-brightness (over LUMA_RANGE: a factor of 1.3 a bin) ...
    chroma_bins: int = 32
    luma_bins: int = 16
    #: ... their Gaussian blur in bins (u, v, w) ...
    blur_bins: tuple[float, float, float] = (1.0, 1.0, 1.0)
    #: ... the "neither" class's density relative to the skin density's peak (a colour neither class showed, the
    #: floor or a shadow, stays under 1/2) ...
    other_density: float = 0.02
    #: ... the probability at which a pixel is skin (the separability is measured there) ...
    operating_point: float = 0.5
    #: ... and below which a colour is 0 in the image (a faint probability over the clothes adds up, in a tracker's
    #: window, to a part's mass).
    min_probability: float = 0.35
    #: The classes' priors: 0 equal, 1 their pixel counts in the init frames (clothes outnumber skin ten to one,
    #: which keeps a colour between them, a shaded sleeve by a light hand, out of the skin), or in between.
    prior_weight: float = 1.0
    #: Skin samples: the part pixels within interval_sigmas robust standard deviations of the parts' median colour
    #: in (u, v, w) and at least this far (log units) ...
    min_sample_half_width: tuple[float, float, float] = (0.12, 0.12, 0.45)
    #: ... and no darker than this (the brightest channel): black has no colour. Skin VI at 65 % light is about RGB
    #: (15, 10, 5) on a webcam.
    min_sample_value: int = 6
    #: The learned model is refused when it keeps fewer of the skin samples than this (or calls more than
    #: max_clothes_fraction of the clothes skin).
    learned_min_part_fraction: float = 0.4
    #: Where the learned model is refused too (clothes of the skin's colour), and the silhouettes are given, the parts
    #: are the silhouette's extremities (:mod:`vhcap.stages.extremities`); False: refuse.
    geometry: bool = True
    extremities: ExtremityParams = field(default_factory=ExtremityParams)

    def __post_init__(self) -> None:
        if not (2 <= self.hue_bins <= HUE_RANGE and 2 <= self.saturation_bins <= 256):
            raise SkinError(f"skin parameters: hue_bins {self.hue_bins} must be in 2..180 and saturation_bins "
                            f"{self.saturation_bins} in 2..256")
        if not 0 < self.max_clothes_fraction < 1 or not 0 < self.min_part_fraction < 1:
            raise SkinError("skin parameters: min_part_fraction and max_clothes_fraction must be in (0, 1)")
        if self.learned not in LEARNED_MODES:
            raise SkinError(f"skin parameters: learned {self.learned!r} must be one of {', '.join(LEARNED_MODES)}")
        if not (4 <= self.chroma_bins <= 256 and 2 <= self.luma_bins <= 256):
            raise SkinError(f"skin parameters: chroma_bins {self.chroma_bins} must be in 4..256 and luma_bins "
                            f"{self.luma_bins} in 2..256")
        if not 0 <= self.min_probability <= self.operating_point < 1 or not self.other_density > 0:
            raise SkinError(f"skin parameters: need 0 <= min_probability {self.min_probability} <= operating_point "
                            f"{self.operating_point} < 1 and other_density {self.other_density} > 0")
        if len(self.blur_bins) != 3 or min(self.blur_bins) < 0:
            raise SkinError(f"skin parameters: blur_bins {self.blur_bins} must be three sigmas >= 0")


@dataclass(frozen=True)
class SkinModel:
    """The skin colour of one view. ``lower``/``upper`` are inclusive HSV bounds; the hue interval wraps through 0 when
    ``lower[0] > upper[0]``. A learned model (:func:`fit_learned_skin_model`) has ``table``, the skin probability
    (0..255) of every BGR colour indexed by (b, g, r) // (256 / LUT_LEVELS), which ``mode="histogram"`` then uses; its
    ``part_fraction`` / ``clothes_fraction`` are the table's at the operating point, and ``overlap_fraction`` the
    clothes pixels of a colour as typical of skin as of clothes (equal priors)."""

    camera: str
    mean_hsv: npt.NDArray[np.float64]  # (3,) the average skin colour (hue as a circular mean)
    lower: npt.NDArray[np.int64]  # (3,)
    upper: npt.NDArray[np.int64]  # (3,)
    histogram: npt.NDArray[np.float32]  # (hue_bins, saturation_bins), peak 255
    part_mean_hsv: npt.NDArray[np.float64]  # (5, 3) per part, in PART_NAMES order (nan where a part had no pixel)
    part_fraction: float  # of the parts' pixels inside the intervals
    clothes_fraction: float  # of the clothes pixels inside the intervals
    params: SkinParams
    table: npt.NDArray[np.float32] | None = None  # (LUT_LEVELS,) * 3 for a learned model
    overlap_fraction: float = math.nan

    @property
    def kind(self) -> str:
        """``"learned"`` (skin against the clothes, the BGR table) or ``"intervals"`` (the HSV intervals' histogram)."""
        return "intervals" if self.table is None else "learned"

    def __post_init__(self) -> None:
        # Per-channel lookup tables for the interval test (8-bit in, 0/255 out).
        luts = np.zeros((3, 256), np.uint8)
        values = np.arange(256)
        lo, hi = self.lower, self.upper
        luts[0] = 255 * (((values >= lo[0]) & (values <= hi[0])) if lo[0] <= hi[0]
                         else ((values >= lo[0]) | (values <= hi[0])))
        for c in (1, 2):
            luts[c] = 255 * ((values >= max(lo[c], self._floor(c))) & (values <= hi[c]))
        object.__setattr__(self, "_luts", luts)
        object.__setattr__(self, "_hist32", np.ascontiguousarray(self.histogram, np.float32))
        if self.table is not None:
            table = np.ascontiguousarray(self.table, np.float32)
            if table.shape != (LUT_LEVELS,) * 3:
                raise SkinError(f"camera {self.camera!r}: skin table {table.shape}, expected {(LUT_LEVELS,) * 3}")
            object.__setattr__(self, "_table32", table)
            # A plain (64, 64, 64) array would reach OpenCV as a 64 x 64 image of 64 channels.
            object.__setattr__(self, "_table_mat", cv2.Mat(table, wrap_channels=False))

    def _sv_floor_lower(self) -> tuple[int, int, int]:
        return (int(self.lower[0]), max(int(self.lower[1]), self.params.min_saturation),
                max(int(self.lower[2]), self.params.min_value))

    def _floor(self, channel: int) -> int:
        return self.params.min_saturation if channel == 1 else self.params.min_value

    def interval_text(self) -> str:
        (h0, s0, v0), (h1, s1, v1) = self.lower, self.upper
        return f"H {h0}..{h1}, S {s0}..{s1}, V {v0}..{v1}"

    def separability_text(self) -> str:
        return (f"keeps {self.part_fraction:.0%} of the skin samples, calls {self.clothes_fraction:.1%} of the "
                f"clothes pixels skin")

    def skin_probability(self, pixels_bgr: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
        """pixels_bgr (..., 3) uint8 -> (...) the learned skin probability * 255 (no silhouette); a learned model's."""
        if self.table is None:
            raise SkinError(f"camera {self.camera!r}: skin_probability needs a learned model")
        cells = np.asarray(pixels_bgr, np.uint8) >> _CELL_SHIFT
        return self._table32[cells[..., 0], cells[..., 1], cells[..., 2]]

    def in_interval(self, hsv: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
        """hsv (..., 3) uint8 -> (...) bool: inside all three intervals (and above the value/saturation floors)."""
        luts = self._luts
        return (luts[0][hsv[..., 0]] & luts[1][hsv[..., 1]] & luts[2][hsv[..., 2]]) != 0

    def probability(self, frame_bgr: npt.NDArray[np.uint8], silhouette: npt.NDArray, *, mode: str = "histogram",
                    roi: tuple[int, int, int, int] | None = None,
                    out: npt.NDArray[np.uint8] | None = None) -> npt.NDArray[np.uint8]:
        """The skin probability image (H, W) uint8 of a BGR frame, 0 outside ``silhouette`` (background-subtracted).

        ``roi`` (x, y, w, h) restricts the work to a box (the silhouette's bounding box, say); outside it ``out`` is
        left as it was (zero it once). ``mode`` is ``"histogram"`` (back-projection: the intervals' hue-saturation
        histogram, or a learned model's BGR table) or ``"interval"`` (0 / 255).
        """
        h, w = frame_bgr.shape[:2]
        if out is None:
            out = np.zeros((h, w), np.uint8)
        x, y, bw, bh = roi if roi is not None else (0, 0, w, h)
        if bw <= 0 or bh <= 0:
            return out
        patch = frame_bgr[y: y + bh, x: x + bw]
        target = out[y: y + bh, x: x + bw]
        if mode == "histogram" and self.table is not None:
            prob = cv2.calcBackProject([patch], [0, 1, 2], self._table_mat, [0, 256] * 3, 1.0)
            return _masked(prob, silhouette, (x, y, bw, bh), target, out)
        hsv = cv2.cvtColor(patch, cv2.COLOR_BGR2HSV)
        if mode == "histogram":
            p = self.params
            prob = cv2.calcBackProject([hsv], [0, 1], self._hist32, [0, HUE_RANGE, 0, 256], 1.0)
            # The value/saturation floors and the value interval, which the H-S histogram cannot express.
            valid = cv2.inRange(hsv, (0, p.min_saturation, max(int(self.lower[2]), p.min_value)),
                                (255, 255, int(self.upper[2])))
            cv2.bitwise_and(prob, valid, dst=prob)
        elif mode == "interval":
            lo, hi = self._sv_floor_lower(), self.upper
            if self.lower[0] <= hi[0]:
                prob = cv2.inRange(hsv, (int(self.lower[0]), lo[1], lo[2]), (int(hi[0]), int(hi[1]), int(hi[2])))
            else:  # the hue interval wraps through 0: two boxes
                prob = cv2.inRange(hsv, (int(self.lower[0]), lo[1], lo[2]), (HUE_RANGE - 1, int(hi[1]), int(hi[2])))
                cv2.bitwise_or(prob, cv2.inRange(hsv, (0, lo[1], lo[2]), (int(hi[0]), int(hi[1]), int(hi[2]))),
                               dst=prob)
        else:
            raise SkinError(f"skin probability mode {mode!r}: expected 'histogram' or 'interval'")
        return _masked(prob, silhouette, (x, y, bw, bh), target, out)


def _masked(prob: np.ndarray, silhouette: npt.NDArray, roi: tuple[int, int, int, int], target: np.ndarray,
            out: np.ndarray) -> np.ndarray:
    """``prob`` (the box's probability) into ``target`` (``out``'s box), 0 outside the silhouette; returns ``out``."""
    x, y, bw, bh = roi
    sil = silhouette[y: y + bh, x: x + bw]
    if sil.dtype != np.uint8:
        sil = sil.astype(np.uint8)
    np.multiply(prob, sil != 0, out=target, casting="unsafe")
    return out


def fit_skin_model(
    frames_bgr: Sequence[npt.NDArray[np.uint8]],
    part_masks: Sequence[npt.NDArray[np.bool_]],
    clothes_masks: Sequence[npt.NDArray[np.bool_]],
    *,
    camera: str = "",
    params: SkinParams | None = None,
    prior: SkinModel | ExtremityModel | None = None,
    silhouettes: Sequence[npt.NDArray] | None = None,
) -> SkinModel | ExtremityModel:
    """Learn a view's skin colour from init-pose frames: the HSV intervals, or where they are refused (and
    ``params.learned`` is ``"fallback"``) the skin learned against the clothes (:func:`fit_learned_skin_model`), or
    where colour cannot tell skin from clothes at all (and ``silhouettes``, each frame's (H, W), are given) the parts
    as the silhouette's extremities (:func:`vhcap.stages.extremities.fit_extremity_model`: ``params.geometry``).

    frames_bgr: BGR frames (H, W, 3); part_masks: per frame, ndarray of shape (5, H, W) bool, the pixels of each part
    (PART_NAMES order); clothes_masks: per frame, (H, W) bool, the rest of the silhouette. With ``prior`` (another
    view's model) only part pixels inside the prior's intervals widened by half (or, for a learned prior, the pixels
    it finds skin-like) are used: for views where the parts are taken from discs around their projections rather than
    from a decomposition.

    Raises :class:`SkinError` naming the camera when the parts share no skin colour or the clothes have it too (with
    the fallback: both models' reasons).
    """
    p = params if params is not None else SkinParams()
    _check_inputs(frames_bgr, part_masks, clothes_masks, camera)
    if isinstance(prior, ExtremityModel):  # another view that colour could not decide: no colour to start from
        prior = None
    try:
        return _fit_colour(frames_bgr, part_masks, clothes_masks, camera=camera, params=p, prior=prior)
    except SkinError as exc:
        if not p.geometry or silhouettes is None:
            raise
        why = exc
    log.info("%s; taking the parts as the silhouette's extremities instead", why)
    try:
        return fit_extremity_model(silhouettes, part_masks, clothes_masks, camera=camera, params=p.extremities)
    except ExtremityError as exc:
        raise SkinError(f"{why}. (Nor does geometry decide: {str(exc).split(': ', 1)[-1]})") from exc


def _fit_colour(frames_bgr, part_masks, clothes_masks, *, camera: str, params: SkinParams,
                prior: SkinModel | None) -> SkinModel:
    """The HSV intervals, or the skin learned against the clothes, as ``params.learned`` says (inputs checked)."""
    p = params
    if p.learned == "always":
        return _fit_learned(frames_bgr, part_masks, clothes_masks, camera=camera, params=p, prior=prior)
    try:
        return _fit_intervals(frames_bgr, part_masks, clothes_masks, camera=camera, params=p, prior=prior)
    except SkinError as exc:
        if p.learned == "never":
            raise
        why = str(exc)
    log.info("%s; learning the skin against the clothes instead", why)
    try:
        return _fit_learned(frames_bgr, part_masks, clothes_masks, camera=camera, params=p, prior=prior)
    except SkinError as exc:
        raise SkinError(f"{exc}. (The HSV intervals were refused first: {why.split(': ', 1)[-1]})") from exc


def _check_inputs(frames_bgr, part_masks, clothes_masks, camera: str) -> None:
    where = f"camera {camera!r}" if camera else "skin model"
    if not (len(frames_bgr) == len(part_masks) == len(clothes_masks)) or len(frames_bgr) == 0:
        raise SkinError(f"{where}: need the same number (>= 1) of frames, part masks and clothes masks, got "
                        f"{len(frames_bgr)}, {len(part_masks)}, {len(clothes_masks)}")
    for frame, parts, body in zip(frames_bgr, part_masks, clothes_masks):
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise SkinError(f"{where}: frames must be (H, W, 3) uint8 BGR, got {frame.shape} {frame.dtype}")
        if parts.shape != (len(PART_NAMES),) + frame.shape[:2] or body.shape != frame.shape[:2]:
            raise SkinError(f"{where}: part masks {parts.shape} / clothes mask {body.shape} do not match the frame "
                            f"{frame.shape[:2]}")


def _fit_intervals(frames_bgr, part_masks, clothes_masks, *, camera: str, params: SkinParams,
                   prior: SkinModel | None) -> SkinModel:
    """The paper's model: HSV intervals about the parts' robust colour, and a hue-saturation histogram inside them."""
    p = params
    where = f"camera {camera!r}" if camera else "skin model"
    per_part: list[list[np.ndarray]] = [[] for _ in PART_NAMES]
    clothes: list[np.ndarray] = []
    for frame, parts, body in zip(frames_bgr, part_masks, clothes_masks):
        hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
        for k in range(len(PART_NAMES)):
            per_part[k].append(hsv[parts[k]])
        clothes.append(hsv[body])
    part_pixels = [np.concatenate(px) if px else np.zeros((0, 3), np.uint8) for px in per_part]
    pixels = np.concatenate(part_pixels)
    clothes_pixels = np.concatenate(clothes) if clothes else np.zeros((0, 3), np.uint8)
    bright = (pixels[:, 2] >= p.min_value) & (pixels[:, 1] >= p.min_saturation)
    if prior is not None:
        bright &= _inside(pixels, *_widened(prior, 1.5))  # the learned prior's intervals too: they are its skin's
    usable = pixels[bright]
    if len(usable) < 10:
        raise SkinError(f"{where}: only {len(usable)} of the {len(pixels)} head, hand and foot pixels are bright and "
                        f"coloured enough to have a hue (need 10); is the person in view and lit?")

    centre, spread = _robust_hsv(usable)
    half = np.maximum(p.interval_sigmas * spread, np.asarray(p.min_half_width))
    lower, upper = _hsv_bounds(centre, half)
    if half[0] > p.max_hue_half_width:
        raise SkinError(f"{where}: the head, hand and foot pixels share no hue (their hue spreads +-{half[0]:.0f} "
                        f"about H {centre[0]:.0f}; at most +-{p.max_hue_half_width:.0f} is skin): are the parts too "
                        f"small or too compressed to keep their colour, or not bare?")
    inside = _inside(pixels, lower, upper) & (pixels[:, 2] >= p.min_value) & (pixels[:, 1] >= p.min_saturation)
    # With a prior, the part masks are discs that hold clothes too: judge the pixels the prior let through.
    part_fraction = float(inside[bright].mean()) if prior is not None else float(inside.mean())
    clothes_in = (_inside(clothes_pixels, lower, upper) & (clothes_pixels[:, 2] >= p.min_value)
                  & (clothes_pixels[:, 1] >= p.min_saturation))
    clothes_fraction = float(clothes_in.mean()) if len(clothes_pixels) else 0.0
    interval = f"H {lower[0]}..{upper[0]}, S {lower[1]}..{upper[1]}, V {lower[2]}..{upper[2]}"
    if part_fraction < p.min_part_fraction:
        raise SkinError(f"{where}: only {part_fraction:.0%} of the head, hand and foot pixels share one skin colour "
                        f"({interval}); expected at least {p.min_part_fraction:.0%} (bare skin on head, hands, feet)")
    if clothes_fraction > p.max_clothes_fraction:
        raise SkinError(f"{where}: {clothes_fraction:.0%} of the clothes pixels (the silhouette outside head, hands and "
                        f"feet) have the skin colour ({interval}); at most {p.max_clothes_fraction:.0%} may, or the "
                        f"trackers cannot tell the parts from the clothes: wear clothes that differ from skin")

    skin = pixels[inside]
    hist = np.zeros((p.hue_bins, p.saturation_bins), np.float32)
    h_bin = (skin[:, 0].astype(np.int64) * p.hue_bins) // HUE_RANGE
    s_bin = (skin[:, 1].astype(np.int64) * p.saturation_bins) // 256
    np.add.at(hist, (h_bin, s_bin), 1.0)
    # A little blur: a few hundred pixels leave holes in a 30 x 32 histogram that real skin fills.
    hist = cv2.GaussianBlur(hist, (3, 3), 0.7, borderType=cv2.BORDER_CONSTANT)
    hist *= 255.0 / max(float(hist.max()), 1e-9)
    part_mean = np.full((len(PART_NAMES), 3), np.nan)
    for k, px in enumerate(part_pixels):
        ok = _inside(px, lower, upper) if len(px) else np.zeros(0, bool)
        if ok.any():
            part_mean[k] = _robust_hsv(px[ok])[0]
    mean = _circular_mean_hsv(skin)
    log.debug("%s: skin %s, mean HSV %s, %.0f%% of part pixels, %.1f%% of clothes pixels", where, interval,
              np.round(mean, 1).tolist(), 100 * part_fraction, 100 * clothes_fraction)
    return SkinModel(camera=camera, mean_hsv=mean, lower=lower, upper=upper, histogram=hist, part_mean_hsv=part_mean,
                     part_fraction=part_fraction, clothes_fraction=clothes_fraction, params=p)


def fit_learned_skin_model(
    frames_bgr: Sequence[npt.NDArray[np.uint8]],
    part_masks: Sequence[npt.NDArray[np.bool_]],
    clothes_masks: Sequence[npt.NDArray[np.bool_]],
    *,
    camera: str = "",
    params: SkinParams | None = None,
    prior: SkinModel | None = None,
) -> SkinModel:
    """A view's skin learned against its clothes (the module's notes): arguments as :func:`fit_skin_model`'s.

    Skin samples are the part pixels near the parts' median colour in (u, v, w) (a region cut at an expected length
    holds sleeve or trouser pixels; hair or a cap covers part of the head), clothes samples the rest of the
    silhouette less a pixel's ring about the parts (colours mixed at the cut). Raises :class:`SkinError` when the
    parts hold no usable colour, or when skin and clothes overlap (too few skin samples kept, too many clothes
    pixels called skin), saying what to wear.
    """
    p = params if params is not None else SkinParams()
    _check_inputs(frames_bgr, part_masks, clothes_masks, camera)
    return _fit_learned(frames_bgr, part_masks, clothes_masks, camera=camera, params=p, prior=prior)


def _fit_learned(frames_bgr, part_masks, clothes_masks, *, camera: str, params: SkinParams,
                 prior: SkinModel | None) -> SkinModel:
    """:func:`fit_learned_skin_model` on inputs already checked."""
    p = params
    where = f"camera {camera!r}" if camera else "skin model"
    per_part: list[list[np.ndarray]] = [[] for _ in PART_NAMES]
    clothes: list[np.ndarray] = []
    ring = np.ones((3, 3), np.uint8)
    for frame, parts, body in zip(frames_bgr, part_masks, clothes_masks):
        for k in range(len(PART_NAMES)):
            per_part[k].append(frame[parts[k]])
        near_parts = cv2.dilate(np.any(parts, axis=0).astype(np.uint8), ring) != 0
        clothes.append(frame[body & ~near_parts])
    part_pixels = [np.concatenate(px) if px else np.zeros((0, 3), np.uint8) for px in per_part]
    pixels = np.concatenate(part_pixels)
    clothes_pixels = np.concatenate(clothes) if clothes else np.zeros((0, 3), np.uint8)

    uvw = _uvw(pixels)
    usable = pixels.max(axis=1) >= p.min_sample_value
    if prior is not None:
        usable &= _prior_says_skin(prior, pixels)
    if usable.sum() < 10:
        raise SkinError(f"{where}: only {int(usable.sum())} of the {len(pixels)} head, hand and foot pixels are bright "
                        f"and coloured enough to learn a skin colour from (need 10); is the person in view and lit?")
    centre = np.median(uvw[usable], axis=0)
    spread = 1.4826 * np.median(np.abs(uvw[usable] - centre), axis=0)
    half = np.maximum(p.interval_sigmas * spread, np.asarray(p.min_sample_half_width))
    skin = pixels[usable & (np.abs(uvw - centre) <= half).all(axis=1)]

    table = _probability_table(skin, clothes_pixels, p)
    cut = 255.0 * p.operating_point
    part_fraction = float((_lookup(table, skin) >= cut).mean())
    clothes_fraction = float((_lookup(table, clothes_pixels) >= cut).mean()) if len(clothes_pixels) else 0.0
    even = _probability_table(skin, clothes_pixels, p, prior_weight=0.0)
    skin_coloured = _lookup(even, clothes_pixels) >= cut
    overlap_fraction = float(skin_coloured.mean()) if len(clothes_pixels) else 0.0

    # The HSV intervals about the skin samples: the paper's mode="interval", and a prior for other views.
    skin_hsv = _hsv(skin)
    coloured = (skin_hsv[:, 2] >= p.min_value) & (skin_hsv[:, 1] >= p.min_saturation)
    hue_centre, hsv_spread = _robust_hsv(skin_hsv[coloured] if coloured.sum() >= 10 else skin_hsv)
    hsv_half = np.maximum(p.interval_sigmas * hsv_spread, np.asarray(p.min_half_width))
    lower, upper = _hsv_bounds(hue_centre, hsv_half)
    if hsv_half[0] >= HUE_RANGE / 2:  # no common hue at all: the interval test passes every hue
        lower[0], upper[0] = 0, HUE_RANGE - 1

    skin_text = _colour_text(skin)
    if part_fraction < p.learned_min_part_fraction or clothes_fraction > p.max_clothes_fraction:
        like = f" (around {_colour_text(clothes_pixels[skin_coloured])})" if skin_coloured.any() else ""
        raise SkinError(
            f"{where}: skin and clothes overlap in colour: {overlap_fraction:.0%} of the clothes pixels (the "
            f"silhouette outside head, hands and feet) have the skin colour{like} of the head, hands and feet "
            f"({skin_text}), so the model learned against the clothes keeps only {part_fraction:.0%} of the skin "
            f"(at least {p.learned_min_part_fraction:.0%} needed) and calls {clothes_fraction:.0%} of the clothes "
            f"skin (at most {p.max_clothes_fraction:.0%} may): the trackers cannot tell the parts from the clothes. "
            f"Wear clothes that differ from the skin in colour or brightness (not skin-coloured beige, brown or "
            f"khaki), or light the person so that they do")

    part_mean = np.full((len(PART_NAMES), 3), np.nan)
    for k, px in enumerate(part_pixels):
        ok = _lookup(table, px) >= cut if len(px) else np.zeros(0, bool)
        if ok.any():
            part_mean[k] = _robust_hsv(_hsv(px[ok]))[0]
    log.info("%s: skin %s learned against the clothes: keeps %.0f%% of the skin samples, calls %.1f%% of the "
             "clothes skin; %.1f%% of the clothes have a skin colour", where, skin_text, 100 * part_fraction,
             100 * clothes_fraction, 100 * overlap_fraction)
    hist = np.zeros((p.hue_bins, p.saturation_bins), np.float32)  # unused: the table replaces it
    return SkinModel(camera=camera, mean_hsv=_circular_mean_hsv(skin_hsv), lower=lower, upper=upper, histogram=hist,
                     part_mean_hsv=part_mean, part_fraction=part_fraction, clothes_fraction=clothes_fraction,
                     params=p, table=table, overlap_fraction=overlap_fraction)


# --- the learned table ------------------------------------------------------------------------------------------------

_CELL_SHIFT = int(np.log2(256 // LUT_LEVELS))


def _uvw(pixels_bgr: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 BGR -> (N, 3) float64 (u, v, w): ln(R/G), ln(B/G), ln(R+G+B), each channel + LOG_OFFSET."""
    c = np.asarray(pixels_bgr, np.float64).reshape(-1, 3) + LOG_OFFSET
    b, g, r = c[:, 0], c[:, 1], c[:, 2]
    return np.column_stack([np.log(r / g), np.log(b / g), np.log(b + g + r)])


def _bins(uvw: np.ndarray, chroma_bins: int, luma_bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) (u, v, w) -> the histogram bin of each axis (values beyond the ranges in the edge bins)."""
    lo_c, hi_c = CHROMA_RANGE
    lo_l, hi_l = LUMA_RANGE
    i = np.clip(((uvw[:, 0] - lo_c) * (chroma_bins / (hi_c - lo_c))).astype(np.int64), 0, chroma_bins - 1)
    j = np.clip(((uvw[:, 1] - lo_c) * (chroma_bins / (hi_c - lo_c))).astype(np.int64), 0, chroma_bins - 1)
    k = np.clip(((uvw[:, 2] - lo_l) * (luma_bins / (hi_l - lo_l))).astype(np.int64), 0, luma_bins - 1)
    return i, j, k


@functools.lru_cache(maxsize=4)
def _cell_bins(chroma_bins: int, luma_bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The histogram bins of every lookup-table cell's central colour, each (LUT_LEVELS,) * 3, (b, g, r) indexed."""
    step = 256 // LUT_LEVELS
    centre = np.arange(LUT_LEVELS) * step + (step - 1) / 2.0
    b, g, r = np.meshgrid(centre, centre, centre, indexing="ij")
    i, j, k = _bins(_uvw(np.column_stack([b.ravel(), g.ravel(), r.ravel()])), chroma_bins, luma_bins)
    shape = (LUT_LEVELS,) * 3
    return i.reshape(shape), j.reshape(shape), k.reshape(shape)


def _cell_of(pixels_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    cells = np.asarray(pixels_bgr, np.uint8).reshape(-1, 3) >> _CELL_SHIFT
    return cells[:, 0], cells[:, 1], cells[:, 2]


def _density(pixels_bgr: np.ndarray, p: SkinParams) -> np.ndarray:
    """The blurred histogram of the pixels' (u, v, w) bins (of their lookup cells), normalised to sum 1."""
    hist = np.zeros((p.chroma_bins, p.chroma_bins, p.luma_bins), np.float64)
    if len(pixels_bgr):
        ci, cj, ck = _cell_bins(p.chroma_bins, p.luma_bins)
        b, g, r = _cell_of(pixels_bgr)
        np.add.at(hist, (ci[b, g, r], cj[b, g, r], ck[b, g, r]), 1.0)
        hist = ndimage.gaussian_filter(hist, p.blur_bins, mode="constant", truncate=3.0)
        hist /= max(hist.sum(), 1e-12)
    return hist


def _probability_table(skin_bgr: np.ndarray, clothes_bgr: np.ndarray, p: SkinParams, *,
                       prior_weight: float | None = None) -> np.ndarray:
    """(LUT_LEVELS,) * 3 float32: 255 * P_skin p_skin / (P_skin p_skin + P_clothes p_clothes + P_skin p_other) at
    each BGR cell, P the priors (``prior_weight``, default the parameters'), 0 below ``min_probability``."""
    weight = p.prior_weight if prior_weight is None else prior_weight
    skin = _density(skin_bgr, p)
    cloth = _density(clothes_bgr, p) * (max(len(clothes_bgr), 1) / max(len(skin_bgr), 1)) ** weight
    ratio = skin / (skin + cloth + p.other_density * skin.max())
    ratio[ratio < p.min_probability] = 0.0
    ci, cj, ck = _cell_bins(p.chroma_bins, p.luma_bins)
    return np.ascontiguousarray(255.0 * ratio[ci, cj, ck], np.float32)


def _lookup(table: np.ndarray, pixels_bgr: np.ndarray) -> np.ndarray:
    b, g, r = _cell_of(pixels_bgr)
    return table[b, g, r]


def _prior_says_skin(prior: SkinModel, pixels_bgr: np.ndarray) -> np.ndarray:
    """The pixels another view's model finds skin-like: a learned prior's table at half its operating point (this
    view's light and white balance differ a little), else (or where that leaves too few) its intervals widened by
    half."""
    if prior.table is not None:
        likely = prior.skin_probability(pixels_bgr) >= 127.5 * prior.params.operating_point
        if likely.sum() >= 10:
            return likely
    return _inside(_hsv(pixels_bgr), *_widened(prior, 1.5))


def _colour_text(pixels_bgr: np.ndarray) -> str:
    b, g, r = np.median(np.asarray(pixels_bgr, np.float64), axis=0)
    return f"median RGB {r:.0f}, {g:.0f}, {b:.0f}"


def _hsv(pixels_bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.asarray(pixels_bgr, np.uint8).reshape(-1, 1, 3), cv2.COLOR_BGR2HSV).reshape(-1, 3)


# --- helpers ---------------------------------------------------------------------------------------------------------

def _hue_offset(hue: np.ndarray, centre: float) -> np.ndarray:
    """Signed hue difference to ``centre`` in -90..90 (hue is circular)."""
    return (hue.astype(np.float64) - centre + HUE_RANGE / 2) % HUE_RANGE - HUE_RANGE / 2


def _circular_mean_hsv(pixels: np.ndarray) -> np.ndarray:
    angle = pixels[:, 0].astype(np.float64) * (2 * np.pi / HUE_RANGE)
    hue = np.arctan2(np.sin(angle).mean(), np.cos(angle).mean()) * HUE_RANGE / (2 * np.pi) % HUE_RANGE
    return np.array([hue, pixels[:, 1].mean(), pixels[:, 2].mean()])


def _robust_hsv(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Median (hue circular) and robust standard deviation 1.4826 * MAD per channel."""
    rough = _circular_mean_hsv(pixels)[0]
    offsets = _hue_offset(pixels[:, 0], rough)
    hue = (rough + np.median(offsets)) % HUE_RANGE
    offsets = _hue_offset(pixels[:, 0], hue)
    sv = pixels[:, 1:].astype(np.float64)
    centre = np.array([hue, *np.median(sv, axis=0)])
    spread = 1.4826 * np.array([np.median(np.abs(offsets)), *np.median(np.abs(sv - centre[1:]), axis=0)])
    return centre, spread


def _inside(pixels: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> np.ndarray:
    h, s, v = pixels[:, 0].astype(np.int64), pixels[:, 1].astype(np.int64), pixels[:, 2].astype(np.int64)
    in_h = ((h >= lower[0]) & (h <= upper[0])) if lower[0] <= upper[0] else ((h >= lower[0]) | (h <= upper[0]))
    return in_h & (s >= lower[1]) & (s <= upper[1]) & (v >= lower[2]) & (v <= upper[2])


def _widened(model: SkinModel, factor: float) -> tuple[np.ndarray, np.ndarray]:
    """The model's intervals widened by ``factor`` about their centres (hue wrapping)."""
    lo, hi = model.lower.astype(np.float64), model.upper.astype(np.float64)
    width_h = (hi[0] - lo[0]) % HUE_RANGE
    centre_h = (lo[0] + width_h / 2) % HUE_RANGE
    half_h = min(factor * width_h / 2, HUE_RANGE / 2 - 1)
    centre_sv, half_sv = (lo[1:] + hi[1:]) / 2, factor * (hi[1:] - lo[1:]) / 2
    return _hsv_bounds(np.array([centre_h, *centre_sv]), np.array([half_h, *half_sv]))


def _hsv_bounds(centre: npt.ArrayLike, half: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Inclusive HSV bounds (lower, upper), int64 (3,), of the intervals ``centre`` +- ``half``: the hue wrapping
    through 0, saturation and value cut to 0..255."""
    c, h = np.asarray(centre, np.float64), np.asarray(half, np.float64)
    lower = np.array([int(np.floor(c[0] - h[0])) % HUE_RANGE,
                      int(max(np.floor(c[1] - h[1]), 0)), int(max(np.floor(c[2] - h[2]), 0))])
    upper = np.array([int(np.ceil(c[0] + h[0])) % HUE_RANGE,
                      int(min(np.ceil(c[1] + h[1]), 255)), int(min(np.ceil(c[2] + h[2]), 255))])
    return lower, upper
