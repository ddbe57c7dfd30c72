"""Skin colour of one camera view, and its probability image (METHOD.md step 4; paper section 3.3).

From the pixels of head, hands and feet in the init pose (the GVD decomposition's terminal regions in the front views;
discs around the parts' projections in the other views) a :class:`SkinModel` holds:

- the average skin colour in HSV and tolerance intervals around it (robust: median and median absolute deviation,
  since a region cut at an expected length rather than at a constriction also holds some sleeve or trouser pixels);
- a hue-saturation histogram of the pixels inside the intervals, for back-projection.

Each frame, :meth:`SkinModel.probability` gives the grey-level probability image the trackers run on: the histogram
back-projected on the background-subtracted frame (pixels outside the silhouette are 0), or with ``mode="interval"``
the paper's faster alternative, 255 where the pixel lies in all three intervals.

HSV is OpenCV's 8-bit convention: hue 0..179 (degrees / 2, red at 0 wrapping to 179), saturation and value 0..255.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import numpy.typing as npt

from vhcap import PART_NAMES

log = logging.getLogger(__name__)

HUE_RANGE = 180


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

    def __post_init__(self) -> None:
        if not (2 <= self.hue_bins <= HUE_RANGE and 2 <= self.saturation_bins <= 256):
            raise SkinError(f"skin parameters: hue_bins {self.hue_bins} must be in 2..180 and saturation_bins "
                            f"{self.saturation_bins} in 2..256")
        if not 0 < self.max_clothes_fraction < 1 or not 0 < self.min_part_fraction < 1:
            raise SkinError("skin parameters: min_part_fraction and max_clothes_fraction must be in (0, 1)")


@dataclass(frozen=True)
class SkinModel:
    """The skin colour of one view. ``lower``/``upper`` are inclusive HSV bounds; the hue interval wraps through 0 when
    ``lower[0] > upper[0]``."""

    camera: str
    mean_hsv: npt.NDArray[np.float64]  # (3,) the average skin colour (hue as a circular mean)
    lower: npt.NDArray[np.int64]  # (3,)
    upper: npt.NDArray[np.int64]  # (3,)
    histogram: npt.NDArray[np.float32]  # (hue_bins, saturation_bins), peak 255
    part_mean_hsv: npt.NDArray[np.float64]  # (5, 3) per part, in PART_NAMES order (nan where a part had no pixel)
    part_fraction: float  # of the parts' pixels inside the intervals
    clothes_fraction: float  # of the clothes pixels inside the intervals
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
        object.__setattr__(self, "_hist32", np.ascontiguousarray(self.histogram, np.float32))

    def _sv_floor_lower(self) -> tuple[int, int, int]:
        return (int(self.lower[0]), max(int(self.lower[1]), self.params.min_saturation),
                max(int(self.lower[2]), self.params.min_value))

    def _floor(self, channel: int) -> int:
        return self.params.min_saturation if channel == 1 else self.params.min_value

    def interval_text(self) -> str:
        (h0, s0, v0), (h1, s1, v1) = self.lower, self.upper
        return f"H {h0}..{h1}, S {s0}..{s1}, V {v0}..{v1}"

    def in_interval(self, hsv: npt.NDArray[np.uint8]) -> npt.NDArray[np.bool_]:
        """hsv (..., 3) uint8 -> (...) bool: inside all three intervals (and above the value/saturation floors)."""
        luts = self._luts
        return (luts[0][hsv[..., 0]] & luts[1][hsv[..., 1]] & luts[2][hsv[..., 2]]) != 0

    def probability(self, frame_bgr: npt.NDArray[np.uint8], silhouette: npt.NDArray, *, mode: str = "histogram",
                    roi: tuple[int, int, int, int] | None = None,
                    out: npt.NDArray[np.uint8] | None = None) -> npt.NDArray[np.uint8]:
        """The skin probability image (H, W) uint8 of a BGR frame, 0 outside ``silhouette`` (background-subtracted).

        ``roi`` (x, y, w, h) restricts the work to a box (the silhouette's bounding box, say); outside it ``out`` is
        left as it was (zero it once). ``mode`` is ``"histogram"`` (back-projection) or ``"interval"`` (0 / 255).
        """
        h, w = frame_bgr.shape[:2]
        if out is None:
            out = np.zeros((h, w), np.uint8)
        x, y, bw, bh = roi if roi is not None else (0, 0, w, h)
        if bw <= 0 or bh <= 0:
            return out
        hsv = cv2.cvtColor(frame_bgr[y: y + bh, x: x + bw], cv2.COLOR_BGR2HSV)
        target = out[y: y + bh, x: x + bw]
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
    """Learn a view's skin colour from init-pose frames.

    frames_bgr: BGR frames (H, W, 3); part_masks: per frame, ndarray of shape (5, H, W) bool, the pixels of each part
    (PART_NAMES order); clothes_masks: per frame, (H, W) bool, the rest of the silhouette. With ``prior`` (another
    view's model) only part pixels inside the prior's intervals widened by half are used: for views where the parts
    are taken from discs around their projections rather than from a decomposition.

    Raises :class:`SkinError` naming the camera when the parts share no skin colour or the clothes have it too.
    """
    p = params if params is not None else SkinParams()
    where = f"camera {camera!r}" if camera else "skin model"
    if not (len(frames_bgr) == len(part_masks) == len(clothes_masks)) or not frames_bgr:
        raise SkinError(f"{where}: need the same number (>= 1) of frames, part masks and clothes masks, got "
                        f"{len(frames_bgr)}, {len(part_masks)}, {len(clothes_masks)}")
    per_part: list[list[np.ndarray]] = [[] for _ in PART_NAMES]
    clothes: list[np.ndarray] = []
    for frame, parts, body in zip(frames_bgr, part_masks, clothes_masks):
        if frame.ndim != 3 or frame.shape[2] != 3 or frame.dtype != np.uint8:
            raise SkinError(f"{where}: frames must be (H, W, 3) uint8 BGR, got {frame.shape} {frame.dtype}")
        if parts.shape != (len(PART_NAMES),) + frame.shape[:2] or body.shape != frame.shape[:2]:
            raise SkinError(f"{where}: part masks {parts.shape} / clothes mask {body.shape} do not match the frame "
                            f"{frame.shape[:2]}")
        hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
        for k in range(len(PART_NAMES)):
            per_part[k].append(hsv[parts[k]])
        clothes.append(hsv[body])
    part_pixels = [np.concatenate(px) if px else np.zeros((0, 3), np.uint8) for px in per_part]
    pixels = np.concatenate(part_pixels)
    clothes_pixels = np.concatenate(clothes) if clothes else np.zeros((0, 3), np.uint8)
    bright = (pixels[:, 2] >= p.min_value) & (pixels[:, 1] >= p.min_saturation)
    if prior is not None:
        bright &= _inside(pixels, *_widened(prior, 1.5))
    usable = pixels[bright]
    if len(usable) < 10:
        raise SkinError(f"{where}: only {len(usable)} of the {len(pixels)} head, hand and foot pixels are bright and "
                        f"coloured enough to have a hue (need 10); is the person in view and lit?")

    centre, spread = _robust_hsv(usable)
    half = np.maximum(p.interval_sigmas * spread, np.asarray(p.min_half_width))
    lower = np.array([int(np.floor(centre[0] - half[0])) % HUE_RANGE,
                      int(max(np.floor(centre[1] - half[1]), 0)), int(max(np.floor(centre[2] - half[2]), 0))])
    upper = np.array([int(np.ceil(centre[0] + half[0])) % HUE_RANGE,
                      int(min(np.ceil(centre[1] + half[1]), 255)), int(min(np.ceil(centre[2] + half[2]), 255))])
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
    lower = np.array([int(np.floor(centre_h - half_h)) % HUE_RANGE,
                      *np.clip(np.floor(centre_sv - half_sv), 0, 255).astype(int)])
    upper = np.array([int(np.ceil(centre_h + half_h)) % HUE_RANGE,
                      *np.clip(np.ceil(centre_sv + half_sv), 0, 255).astype(int)])
    return lower, upper
