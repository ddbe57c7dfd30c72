"""Skin colour of one camera view, learned against the person's clothes, and its probability image (METHOD.md step 4;
paper section 3.3).

The init pose gives two classes of pixels in a view: the skin (head, hands and feet: the GVD decomposition's terminal
regions in the front views, discs around the parts' projections in the other views) and the clothes (the rest of the
silhouette). A :class:`SkinModel` separates them in full colour, brightness included, so that light skin and brown
cloth of the same hue, or dark skin and black trousers, are told apart by how bright they are:

- **Colour space**: two log-chromaticities and a log-brightness of the 8-bit BGR value c (each channel plus
  :data:`LOG_OFFSET`, which keeps the noise of dark pixels from blowing up the ratios):
  u = ln(R / G), v = ln(B / G), w = ln(R + G + B). Shading and a dimmer lamp scale c, which leaves (u, v) as they are
  and shifts w: the model keeps chromaticity finely binned and brightness coarsely (a factor of about 1.3 a bin).
- **Classifier**: a 3D histogram ratio (Jones and Rehg's Bayes skin detector, learned per person). Each class's
  histogram over (u, v, w) is blurred a little (a few hundred skin pixels leave holes that real skin fills) and
  normalised to a density; the skin probability of a colour is N_s p_s / (N_s p_s + N_c p_c + N_s p_other), the
  priors N the classes' pixel counts (``prior_weight``: clothes outnumber skin ten to one, so a colour both show, a
  shaded white sleeve by a light hand, counts as clothes), and a uniform "neither" density p_other
  (``other_density`` times the skin density's peak) that keeps colours neither class showed (the floor, a shadow)
  at 0.
- **Skin samples**: the part pixels within ``interval_sigmas`` robust standard deviations (median and MAD) of the
  parts' median colour in (u, v, w): a region cut at an expected length rather than at a constriction also holds
  sleeve or trouser pixels, and hair or a cap covers part of the head. **Clothes samples**: the rest of the
  silhouette, less a pixel's ring about the parts (colours mixed at the cut).
- **Separability** at the operating point (probability >= ``operating_point``): the fraction of the skin samples the
  model keeps and of the clothes pixels it calls skin, measured on the init frames, logged and kept on the model,
  with the classes' overlap (the clothes pixels of a colour as typical of skin as of clothes, equal priors). A
  model is refused only when the classes overlap: fewer skin samples kept than ``min_part_fraction`` or more clothes
  pixels called skin than ``max_clothes_fraction``. The message names the camera, both colours, the overlap and
  what to wear. (Beige, khaki and brown cloth have the chroma of every skin tone; only brightness, beyond the
  shading, can tell them apart.)
- **Lookup**: the probability of every BGR colour is baked once into a (64, 64, 64) table (4 levels a cell), so a
  frame costs one 3-channel ``cv2.calcBackProject`` inside the region of interest and no colour conversion. The
  image is 255 * probability, and 0 below ``min_probability``: the trackers' loss test counts the skin mass in a
  window, which a faint probability spread over the clothes would fill.

With ``mode="interval"`` :meth:`SkinModel.probability` is the paper's faster alternative, unchanged: 255 where the
pixel lies in all three HSV tolerance intervals about the average skin colour. It does not see the clothes: its own
overlap with them is kept as ``interval_clothes_fraction`` (and logged), and is not a reason to refuse, since the
default tracker uses the learned model.

HSV is OpenCV's 8-bit convention: hue 0..179 (degrees / 2, red at 0 wrapping to 179), saturation and value 0..255.
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import numpy.typing as npt
from scipy import ndimage

from vhcap import PART_NAMES

log = logging.getLogger(__name__)

HUE_RANGE = 180
#: Added to each 8-bit channel before the log-chromaticities and the log-brightness.
LOG_OFFSET = 4.0
#: The (u, v) log-chromaticity range the histograms cover (colours beyond fall in the edge bins): ratios of 1/4.5..4.5.
CHROMA_RANGE = (-1.5, 1.5)
#: The log-brightness range: black to white.
LUMA_RANGE = (float(np.log(3 * LOG_OFFSET)), float(np.log(3 * 255 + 3 * LOG_OFFSET)))
#: Levels per BGR channel of the lookup table (256 / LUT_LEVELS 8-bit values a cell).
LUT_LEVELS = 64


class SkinError(ValueError):
    """The skin colour cannot be learned or is not distinctive (no skin pixels, skin-coloured clothes)."""


@dataclass(frozen=True)
class SkinParams:
    """How the skin model is learned and applied."""

    #: Histogram bins per log-chromaticity axis (over CHROMA_RANGE: 0.094 a bin) and along log-brightness
    #: (over LUMA_RANGE: a factor of 1.3 a bin).
    chroma_bins: int = 32
    luma_bins: int = 16
    #: The histograms' Gaussian blur, in bins (u, v, w).
    blur_bins: tuple[float, float, float] = (1.0, 1.0, 1.0)
    #: The "neither" class's density, relative to the skin density's peak: a colour whose skin density is below it
    #: has a probability under 1/2 even where the clothes showed none of it.
    other_density: float = 0.02
    #: A pixel is skin at this probability (the separability is measured there).
    operating_point: float = 0.5
    #: Below this probability a colour is 0 in the image: the faint probability a histogram ratio leaves over the
    #: clothes would otherwise add up, in a tracker's window, to the mass of a part that has gone. (0.25 and 0.35
    #: measured alike on the appearance matrix; the wave take's fit, tests/test_process.py, 3.50 against 3.19 cm.)
    min_probability: float = 0.35
    #: The classes' priors: 0 for equal ones, 1 for their pixel counts in the init frames (clothes outnumber skin by
    #: ten or so, which keeps a colour between them, a shaded sleeve say, out of the skin), or in between (exponent).
    prior_weight: float = 1.0
    #: Skin samples: the part pixels within this many robust standard deviations (1.4826 * MAD) of the parts' median
    #: colour ...
    interval_sigmas: float = 3.0
    #: ... and at least this far in (u, v, w) (log units) ...
    min_sample_half_width: tuple[float, float, float] = (0.12, 0.12, 0.45)
    #: ... and no darker than this (the brightest channel, 8-bit): black has no colour. Skin VI at 65 % light is
    #: about RGB (15, 10, 5) on a webcam, so only real black is left out.
    min_sample_value: int = 6
    #: The paper's HSV intervals (``mode="interval"``): pixels darker or greyer than this have no reliable hue ...
    min_value: int = 30
    min_saturation: int = 25
    #: ... the interval half-width is at least this much (hue, saturation, value).
    min_half_width: tuple[float, float, float] = (5.0, 30.0, 60.0)
    #: A skin model fails when the model keeps fewer of the skin samples than this ...
    min_part_fraction: float = 0.4
    #: ... or calls more of the clothes pixels (the silhouette outside head, hands and feet) skin than this.
    max_clothes_fraction: float = 0.12

    def __post_init__(self) -> None:
        if not (4 <= self.chroma_bins <= 256 and 2 <= self.luma_bins <= 256):
            raise SkinError(f"skin parameters: chroma_bins {self.chroma_bins} must be in 4..256 and luma_bins "
                            f"{self.luma_bins} in 2..256")
        if not 0 < self.max_clothes_fraction < 1 or not 0 < self.min_part_fraction < 1:
            raise SkinError("skin parameters: min_part_fraction and max_clothes_fraction must be in (0, 1)")
        if not 0 <= self.min_probability <= self.operating_point < 1 or not self.other_density > 0:
            raise SkinError(f"skin parameters: need 0 <= min_probability {self.min_probability} <= operating_point "
                            f"{self.operating_point} < 1 and other_density {self.other_density} > 0")
        if len(self.blur_bins) != 3 or min(self.blur_bins) < 0:
            raise SkinError(f"skin parameters: blur_bins {self.blur_bins} must be three sigmas >= 0")


@dataclass(frozen=True)
class SkinModel:
    """The skin colour of one view.

    ``table`` is the skin probability (0..255) of every BGR colour, indexed by (b, g, r) // (256 / LUT_LEVELS).
    ``lower``/``upper`` are the paper's inclusive HSV bounds (``mode="interval"``); the hue interval wraps through 0
    when ``lower[0] > upper[0]``.
    """

    camera: str
    mean_hsv: npt.NDArray[np.float64]  # (3,) the average skin colour (hue as a circular mean)
    lower: npt.NDArray[np.int64]  # (3,)
    upper: npt.NDArray[np.int64]  # (3,)
    table: npt.NDArray[np.float32]  # (LUT_LEVELS,) * 3, skin probability * 255 by (b, g, r) cell
    part_mean_hsv: npt.NDArray[np.float64]  # (5, 3) per part, in PART_NAMES order (nan where a part had no pixel)
    part_fraction: float  # of the skin samples the model keeps at the operating point
    clothes_fraction: float  # of the clothes pixels the model calls skin at the operating point
    head_hand_foot_fraction: float  # of all the parts' pixels (hair, sleeves and all) the model calls skin
    overlap_fraction: float  # of the clothes pixels whose colour is as typical of skin as of clothes (equal priors)
    interval_clothes_fraction: float  # of the clothes pixels inside the HSV intervals (the paper's test)
    params: SkinParams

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

    def in_interval(self, hsv: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
        """hsv (..., 3) uint8 -> (...) bool: inside all three intervals (and above the value/saturation floors)."""
        luts = self._luts
        return (luts[0][hsv[..., 0]] & luts[1][hsv[..., 1]] & luts[2][hsv[..., 2]]) != 0

    def skin_probability(self, pixels_bgr: npt.NDArray[np.uint8]) -> npt.NDArray[np.float32]:
        """pixels_bgr (..., 3) uint8 -> (...) the learned skin probability * 255 (no silhouette)."""
        cells = np.asarray(pixels_bgr, np.uint8) >> _CELL_SHIFT
        return self._table32[cells[..., 0], cells[..., 1], cells[..., 2]]

    def probability(self, frame_bgr: npt.NDArray[np.uint8], silhouette: npt.NDArray, *, mode: str = "histogram",
                    roi: tuple[int, int, int, int] | None = None,
                    out: npt.NDArray[np.uint8] | None = None) -> npt.NDArray[np.uint8]:
        """The skin probability image (H, W) uint8 of a BGR frame, 0 outside ``silhouette`` (background-subtracted).

        ``roi`` (x, y, w, h) restricts the work to a box (the silhouette's bounding box, say); outside it ``out`` is
        left as it was (zero it once). ``mode`` is ``"histogram"`` (the learned skin-against-clothes table,
        probability * 255) or ``"interval"`` (the paper's HSV box test, 0 / 255).
        """
        h, w = frame_bgr.shape[:2]
        if out is None:
            out = np.zeros((h, w), np.uint8)
        x, y, bw, bh = roi if roi is not None else (0, 0, w, h)
        if bw <= 0 or bh <= 0:
            return out
        patch = frame_bgr[y: y + bh, x: x + bw]
        target = out[y: y + bh, x: x + bw]
        if mode == "histogram":
            prob = cv2.calcBackProject([patch], [0, 1, 2], self._table_mat, [0, 256] * 3, 1.0)
        elif mode == "interval":
            hsv = cv2.cvtColor(patch, cv2.COLOR_BGR2HSV)
            lo, hi = self._sv_floor_lower(), self.upper
            if self.lower[0] <= hi[0]:
                prob = cv2.inRange(hsv, (int(self.lower[0]), lo[1], lo[2]), (int(hi[0]), int(hi[1]), int(hi[2])))
            else:  # the hue interval wraps through 0: two boxes
                prob = cv2.inRange(hsv, (int(self.lower[0]), lo[1], lo[2]), (HUE_RANGE - 1, int(hi[1]), int(hi[2])))
                cv2.bitwise_or(prob, cv2.inRange(hsv, (0, lo[1], lo[2]), (int(hi[0]), int(hi[1]), int(hi[2]))),
                               dst=prob)
        else:
            raise SkinError(f"skin probability mode {mode!r}: expected 'histogram' or 'interval'")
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
    prior: SkinModel | None = None,
) -> SkinModel:
    """Learn a view's skin colour against its clothes from init-pose frames.

    frames_bgr: BGR frames (H, W, 3); part_masks: per frame, ndarray of shape (5, H, W) bool, the pixels of each part
    (PART_NAMES order); clothes_masks: per frame, (H, W) bool, the rest of the silhouette. With ``prior`` (another
    view's model) only part pixels the prior finds skin-like are used: for views where the parts are taken from discs
    around their projections rather than from a decomposition.

    Raises :class:`SkinError` naming the camera when the parts hold no usable skin colour, or when skin and clothes
    overlap (the model keeps too few skin samples or calls too many clothes pixels skin).
    """
    p = params if params is not None else SkinParams()
    where = f"camera {camera!r}" if camera else "skin model"
    if not (len(frames_bgr) == len(part_masks) == len(clothes_masks)) or len(frames_bgr) == 0:
        raise SkinError(f"{where}: need the same number (>= 1) of frames, part masks and clothes masks, got "
                        f"{len(frames_bgr)}, {len(part_masks)}, {len(clothes_masks)}")
    per_part: list[list[np.ndarray]] = [[] for _ in PART_NAMES]
    clothes: list[np.ndarray] = []
    ring = np.ones((3, 3), np.uint8)
    for frame, parts, body in zip(frames_bgr, part_masks, clothes_masks):
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise SkinError(f"{where}: frames must be (H, W, 3) uint8 BGR, got {frame.shape} {frame.dtype}")
        if parts.shape != (len(PART_NAMES),) + frame.shape[:2] or body.shape != frame.shape[:2]:
            raise SkinError(f"{where}: part masks {parts.shape} / clothes mask {body.shape} do not match the frame "
                            f"{frame.shape[:2]}")
        for k in range(len(PART_NAMES)):
            per_part[k].append(frame[parts[k]])
        # The pixels next to a part mix its colour with the sleeve's or the trouser's: neither class.
        near_parts = cv2.dilate(np.any(parts, axis=0).astype(np.uint8), ring) != 0
        clothes.append(frame[body & ~near_parts])
    part_pixels = [np.concatenate(px) if px else np.zeros((0, 3), np.uint8) for px in per_part]
    pixels = np.concatenate(part_pixels)
    clothes_pixels = np.concatenate(clothes) if clothes else np.zeros((0, 3), np.uint8)

    # Skin samples: bright enough to have a colour, near the parts' median colour (and skin-like to the prior).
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
    is_sample = usable & (np.abs(uvw - centre) <= half).all(axis=1)
    skin = pixels[is_sample]

    table = _probability_table(skin, clothes_pixels, p)
    cut = 255.0 * p.operating_point
    part_fraction = float((_lookup(table, skin) >= cut).mean())
    clothes_fraction = float((_lookup(table, clothes_pixels) >= cut).mean()) if len(clothes_pixels) else 0.0
    all_parts_fraction = float((_lookup(table, pixels) >= cut).mean())
    # The classes' overlap whatever the priors: the clothes pixels of a colour at least as typical of skin as of
    # clothes (equal priors).
    even = _probability_table(skin, clothes_pixels, p, prior_weight=0.0)
    skin_coloured = _lookup(even, clothes_pixels) >= cut
    overlap_fraction = float(skin_coloured.mean()) if len(clothes_pixels) else 0.0

    # The paper's HSV intervals about the skin samples (mode="interval").
    skin_hsv = _hsv(skin)
    coloured = (skin_hsv[:, 2] >= p.min_value) & (skin_hsv[:, 1] >= p.min_saturation)
    hue_centre, hsv_spread = _robust_hsv(skin_hsv[coloured] if coloured.sum() >= 10 else skin_hsv)
    hsv_half = np.maximum(p.interval_sigmas * hsv_spread, np.asarray(p.min_half_width))
    lower = np.array([int(np.floor(hue_centre[0] - hsv_half[0])) % HUE_RANGE,
                      int(max(np.floor(hue_centre[1] - hsv_half[1]), 0)),
                      int(max(np.floor(hue_centre[2] - hsv_half[2]), 0))])
    upper = np.array([int(np.ceil(hue_centre[0] + hsv_half[0])) % HUE_RANGE,
                      int(min(np.ceil(hue_centre[1] + hsv_half[1]), 255)),
                      int(min(np.ceil(hue_centre[2] + hsv_half[2]), 255))])
    if hsv_half[0] >= HUE_RANGE / 2:  # no common hue at all: the interval test passes every hue
        lower[0], upper[0] = 0, HUE_RANGE - 1
    clothes_hsv = _hsv(clothes_pixels)
    interval_clothes = (_inside(clothes_hsv, lower, upper) & (clothes_hsv[:, 2] >= p.min_value)
                        & (clothes_hsv[:, 1] >= p.min_saturation))
    interval_clothes_fraction = float(interval_clothes.mean()) if len(clothes_hsv) else 0.0
    interval = f"H {lower[0]}..{upper[0]}, S {lower[1]}..{upper[1]}, V {lower[2]}..{upper[2]}"

    skin_text = _colour_text(skin)
    if part_fraction < p.min_part_fraction or clothes_fraction > p.max_clothes_fraction:
        like = f" (around {_colour_text(clothes_pixels[skin_coloured])})" if skin_coloured.any() else ""
        raise SkinError(
            f"{where}: skin and clothes overlap in colour: {overlap_fraction:.0%} of the clothes pixels (the "
            f"silhouette outside head, hands and feet) have the skin colour{like} of the head, hands and feet "
            f"({skin_text}), so the model learned against the clothes keeps only {part_fraction:.0%} of the skin "
            f"(at least {p.min_part_fraction:.0%} needed) and calls {clothes_fraction:.0%} of the clothes skin (at "
            f"most {p.max_clothes_fraction:.0%} may): the trackers cannot tell the parts from the clothes. Wear "
            f"clothes that differ from the skin in colour or brightness (not skin-coloured beige, brown or khaki), "
            f"or light the person so that they do")

    part_mean = np.full((len(PART_NAMES), 3), np.nan)
    for k, px in enumerate(part_pixels):
        ok = _lookup(table, px) >= cut if len(px) else np.zeros(0, bool)
        if ok.any():
            part_mean[k] = _robust_hsv(_hsv(px[ok]))[0]
    mean = _circular_mean_hsv(skin_hsv)
    log.info("%s: skin %s against the clothes: keeps %.0f%% of the skin samples (%.0f%% of all head, hand and foot "
             "pixels), calls %.1f%% of the clothes skin; %.1f%% of the clothes have a skin colour; the paper's "
             "intervals %s hold %.1f%% of the clothes", where, skin_text, 100 * part_fraction,
             100 * all_parts_fraction, 100 * clothes_fraction, 100 * overlap_fraction, interval,
             100 * interval_clothes_fraction)
    return SkinModel(camera=camera, mean_hsv=mean, lower=lower, upper=upper, table=table, part_mean_hsv=part_mean,
                     part_fraction=part_fraction, clothes_fraction=clothes_fraction,
                     head_hand_foot_fraction=all_parts_fraction, overlap_fraction=overlap_fraction,
                     interval_clothes_fraction=interval_clothes_fraction,
                     params=p)


# --- the learned table ------------------------------------------------------------------------------------------------

_CELL_SHIFT = int(np.log2(256 // LUT_LEVELS))


def _uvw(pixels_bgr: np.ndarray) -> np.ndarray:
    """(N, 3) uint8 BGR -> (N, 3) float64 (u, v, w): ln(R/G), ln(B/G), ln(R+G+B), each channel + LOG_OFFSET."""
    c = np.asarray(pixels_bgr, np.float64).reshape(-1, 3) + LOG_OFFSET
    b, g, r = c[:, 0], c[:, 1], c[:, 2]
    return np.column_stack([np.log(r / g), np.log(b / g), np.log(b + g + r)])


def _bins(uvw: np.ndarray, p: SkinParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(N, 3) (u, v, w) -> the histogram bin of each axis (values beyond the ranges in the edge bins)."""
    lo_c, hi_c = CHROMA_RANGE
    lo_l, hi_l = LUMA_RANGE
    i = np.clip(((uvw[:, 0] - lo_c) * (p.chroma_bins / (hi_c - lo_c))).astype(np.int64), 0, p.chroma_bins - 1)
    j = np.clip(((uvw[:, 1] - lo_c) * (p.chroma_bins / (hi_c - lo_c))).astype(np.int64), 0, p.chroma_bins - 1)
    k = np.clip(((uvw[:, 2] - lo_l) * (p.luma_bins / (hi_l - lo_l))).astype(np.int64), 0, p.luma_bins - 1)
    return i, j, k


@functools.lru_cache(maxsize=4)
def _cell_bins(chroma_bins: int, luma_bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The histogram bins of every lookup-table cell's central colour, each (LUT_LEVELS,) * 3, (b, g, r) indexed."""
    step = 256 // LUT_LEVELS
    centre = np.arange(LUT_LEVELS) * step + (step - 1) / 2.0
    b, g, r = np.meshgrid(centre, centre, centre, indexing="ij")
    # _uvw adds LOG_OFFSET; the centres are given as 8-bit values.
    uvw = _uvw(np.column_stack([b.ravel(), g.ravel(), r.ravel()]))
    i, j, k = _bins(uvw, SkinParams(chroma_bins=chroma_bins, luma_bins=luma_bins))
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
    each BGR cell, P the priors (``prior_weight``, default the parameters')."""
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
    """The pixels another view's model finds skin-like: half its operating point, since this view's light and white
    balance differ a little; its intervals widened by half where that leaves too few."""
    likely = prior.skin_probability(pixels_bgr) >= 127.5 * prior.params.operating_point
    if likely.sum() >= 10:
        return likely
    return _inside(_hsv(pixels_bgr), *_widened(prior, 1.5))


def _colour_text(pixels_bgr: np.ndarray) -> str:
    b, g, r = np.median(np.asarray(pixels_bgr, np.float64), axis=0)
    return f"median RGB {r:.0f}, {g:.0f}, {b:.0f}"


# --- the paper's HSV intervals -----------------------------------------------------------------------------------------

def _hsv(pixels_bgr: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(np.asarray(pixels_bgr, np.uint8).reshape(-1, 1, 3), cv2.COLOR_BGR2HSV).reshape(-1, 3)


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
    lower = np.array([int(np.floor(centre_h - half_h)) % HUE_RANGE,
                      *np.clip(np.floor(centre_sv - half_sv), 0, 255).astype(int)])
    upper = np.array([int(np.ceil(centre_h + half_h)) % HUE_RANGE,
                      *np.clip(np.ceil(centre_sv + half_sv), 0, 255).astype(int)])
    return lower, upper
