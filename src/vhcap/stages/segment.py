"""Silhouettes with cast shadows removed (METHOD.md step 2), from a per-camera background model (step 1).

Classification, for pixel colour I and the background's mean mu and sigma (per channel, sigma floored at
``sigma_floor``), as the paper describes:

- **foreground** if in at least one channel |I_c - mu_c| > tau_upper * sigma_c;
- **background** if in every channel |I_c - mu_c| < tau_lower * sigma_c;
- otherwise the pixel changed, but maybe only in brightness: a **shadow** (so background) unless the hue
  difference, the angle between the colour vectors I and mu, exceeds tau_hue, in which case it is foreground.
  A zero colour vector has no hue; its angle counts as 0.

vhcap adds two conditions to the in-between case, both switchable: the hue test also needs the colour to have moved
``hue_min_levels`` 8-bit levels off the background's colour line (0: off), and a shadow only darkens, so a candidate
whose brightness along the background colour, alpha = (I . mu) / |mu|^2, lies outside ``shadow_brightness`` (lo, hi)
is foreground (None: off). Shadows in the studio are ~0.3 of the lit brightness, more than 100 sigma away on a
bright floor, so tau_upper must be large for them to reach the hue test at all: the default (128 sigma, with the
2-level floor beyond any 8-bit change) leaves foreground to the hue and brightness tests. A camera with more noise,
or a studio with lighter shadows, can use a smaller tau_upper.

The kernel does not compare floats per pixel: since I is an 8-bit integer, "|I_c - mu_c| < t" is exactly
"lo_c <= I_c <= lo_c + width_c" for integers computed once per model (and again where the model drifts) with that
very float comparison, so the kernel agrees exactly with the float test, and the test is a branch-free range check
that the compiler vectorises. Only the few in-between pixels take the hue test.

Cleanup of the 0/1 silhouette, each step switchable and of bounded cost (a pass over the image, or over the box
around the foreground):

1. a 3x3 majority vote (speckle and one-pixel holes);
2. outline refinement: pixels on the outline are partly body, partly background; their coverage is estimated from
   the colours a little inside and outside (:func:`_outline_kernel`), smoothed over 3x3, and thresholded at
   ``edge_alpha``, which puts the outline where a pixel is half covered instead of where a few percent of body first
   shows above the noise (the classification alone makes the silhouette a third of a pixel too fat all round, which
   at 320x240 costs ~10 % IoU). The coverage comes from the luma where the body and the background differ in it
   (``edge_luma``): MJPG and H.264 halve the chroma's resolution, which smears the outline's colours by a pixel;
3. dropping 8-connected foreground blobs below ``min_blob_px`` (union-find over runs, :func:`_drop_small_components`);
4. filling 4-connected background holes below ``max_hole_px`` that do not touch the border.

A slow lighting drift (auto-exposure, daylight) is followed by moving the mean towards the frame where the pixel is
background (pure background, not shadow), on every ``drift_every``-th row per frame so the cost stays small.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import TYPE_CHECKING

import cv2
import numba
import numpy as np
import numpy.typing as npt

from vhcap.formats.video import iter_frames
from vhcap.stages.background import (
    BackgroundError,
    BackgroundModel,
    background_from_video,
)
from vhcap.stages.shadow import (
    SHADOW_METHODS,
    FloorViews,
    HullRefiner,
    HullTrim,
    ShadowParams,
    ShadowTest,
)

if TYPE_CHECKING:
    from vhcap.formats.take import Take

log = logging.getLogger(__name__)

#: A global gain that has crept this far from the background is folded into it (its mean scaled, its ranges
#: recomputed: ~1 ms at 640x480, so not every frame).
_FOLD_GAIN = 0.05
#: A global gain nearer 1 than this is left uncorrected: the background's sigma, learned from frames that jitter too,
#: already covers it, and correcting it costs a pass over the frame (~1 ms at 640x480).
_CORRECT_GAIN = 0.02
#: The 8-bit levels as a column, for the gain's lookup table (256, 3).
_LEVELS = np.arange(256, dtype=np.float64)[:, None]

#: Codes of the three-way labels (:meth:`Segmenter.segment` with ``labels=``).
LABEL_BACKGROUND, LABEL_SHADOW, LABEL_FOREGROUND = 0, 1, 2
LABEL_NAMES = ("background", "shadow", "foreground")


class SegmentError(ValueError):
    """Bad segmentation parameters or inputs."""


@dataclass(frozen=True)
class SegmentParams:
    """Thresholds and cleanup switches. The defaults work on the synthetic studio and on ordinary webcams.

    ``tau_lower`` and ``tau_upper`` are in units of the background's sigma (per pixel and channel), ``tau_hue_deg``
    in degrees, ``shadow_brightness`` in fractions of the background's brightness, ``sigma_floor`` and
    ``hue_min_levels`` in 8-bit levels.
    """

    tau_lower: float = 5.0
    tau_upper: float = 128.0
    tau_hue_deg: float = 6.0
    #: The hue test also needs |I| sin(angle) > hue_min_levels (in the dark a few levels of noise are a large angle).
    hue_min_levels: float = 0.0
    #: ... and > hue_min_sigma times the pixel's noise (the RMS over channels of the floored sigma): the threshold
    #: follows each camera's measured noise, so chroma noise in dim light is not taken for a change of hue (0: off).
    hue_min_sigma: float = 3.0
    #: Floor on sigma: MJPG and sensor noise of a static pixel is rarely below 2 levels.
    sigma_floor: float = 2.0
    #: A shadow darkens by a factor in this range (the studio's umbra is ~0.3 of lit); None: no such condition.
    shadow_brightness: tuple[float, float] | None = (0.15, 1.05)
    #: 3x3 majority vote after classification.
    majority: bool = True
    #: Put the outline where pixels are half covered (see the module docstring).
    refine_edges: bool = True
    #: Coverage above which a pixel is foreground after refinement: half covered, the rule a camera's truth follows
    #: (its pixel centre is inside the body).
    edge_alpha: float = 0.5
    #: Sigma (px) of the 3x3 Gaussian that smooths the coverage before the threshold (0: none).
    edge_smoothing: float = 1.2
    #: The foreground's outline pixels take their coverage from the luma against the pixel 1 px inside where the two
    #: differ in luma by at least this many 8-bit levels, from the colour fit elsewhere (0: the colour fit
    #: everywhere, the behaviour before issue 15's outline work). See :func:`_outline_kernel`.
    edge_luma: float = 20.0
    #: Outline refinements in a row: each one looks at the outline the last one left (where the silhouette was two
    #: pixels too fat, the second finds the inner one). A pass costs ~0.3-0.5 ms a camera at 640x480; on the
    #: appearance matrix a second one moved IoU by -0.010..+0.013 a look (median +0.001) and cost most looks a
    #: little hull (see BENCHMARKS.md), so the default is one.
    edge_passes: int = 1
    #: Drop 8-connected foreground blobs with fewer pixels than this (0: off).
    min_blob_px: int = 8
    #: Fill 4-connected holes with fewer pixels than this that do not touch the border (0: off). Small: the gap
    #: between an arm and the body is a real hole.
    max_hole_px: int = 8
    #: Per-frame rate at which the mean follows the frame where the pixel is background (0: no drift update).
    drift_rate: float = 0.01
    #: The drift update visits every ``drift_every``-th row per frame (its rate scaled to match).
    drift_every: int = 32
    #: How an in-between pixel is told from a cast shadow: "paper" (hue and brightness alone, one camera) or
    #: "views" (also the floor point behind it as the other cameras see it, :mod:`vhcap.stages.shadow`; on the
    #: appearance matrix its median IoU is 0.92 against the paper's 0.83). A :class:`Segmenter` is one camera and
    #: applies the paper's test; the multi-camera callers (:func:`segment_take`, the capture client) apply "views".
    shadows: str = "views"
    #: Follow the camera's global gain frame by frame (exposure and white-balance jitter, mains flicker): the
    #: per-channel median ratio of frame to background over pixels that were background in the previous frame.
    follow_gain: bool = True
    #: A global change beyond this fraction (a lamp switched on or off, an exposure jump) relearns the background
    #: (its mean scaled by the measured gain) instead of turning the frame into foreground.
    relearn_gain: float = 0.12

    def __post_init__(self) -> None:
        def bad(field: str, why: str) -> SegmentError:
            return SegmentError(f"segment parameter {field} = {getattr(self, field)!r}: {why}")

        if not 0 < self.tau_lower <= self.tau_upper:
            raise bad("tau_lower", f"need 0 < tau_lower <= tau_upper ({self.tau_upper})")
        if not 0 <= self.tau_hue_deg <= 90:
            raise bad("tau_hue_deg", "need 0 <= tau_hue_deg <= 90")
        if not self.hue_min_levels >= 0:
            raise bad("hue_min_levels", "must be >= 0")
        if not self.hue_min_sigma >= 0:
            raise bad("hue_min_sigma", "must be >= 0")
        if not self.sigma_floor > 0:
            raise bad("sigma_floor", "must be positive (it keeps a noiseless pixel from making every change "
                                     "foreground)")
        if not self.tau_lower * self.sigma_floor > 0.5:
            # then every pixel's background range holds at least its rounded mean
            raise bad("tau_lower", f"tau_lower * sigma_floor must exceed 0.5 level (sigma_floor {self.sigma_floor})")
        if self.shadow_brightness is not None:
            lo, hi = self.shadow_brightness
            if not 0 <= lo <= hi:
                raise bad("shadow_brightness", "need 0 <= lo <= hi")
        if not 0 < self.edge_alpha < 1:
            raise bad("edge_alpha", "need 0 < edge_alpha < 1")
        if not self.edge_smoothing >= 0:
            raise bad("edge_smoothing", "must be >= 0")
        if not self.edge_luma >= 0:
            raise bad("edge_luma", "must be >= 0 (0: off)")
        if self.edge_passes < 1:
            raise bad("edge_passes", "must be >= 1 (refine_edges switches the refinement off)")
        if self.min_blob_px < 0:
            raise bad("min_blob_px", "must be >= 0")
        if self.max_hole_px < 0:
            raise bad("max_hole_px", "must be >= 0")
        if not 0 <= self.drift_rate < 1:
            raise bad("drift_rate", "need 0 <= drift_rate < 1")
        if self.drift_every < 1:
            raise bad("drift_every", "must be >= 1")
        if not 0 < self.relearn_gain < 1:
            raise bad("relearn_gain", "need 0 < relearn_gain < 1")
        if self.shadows not in SHADOW_METHODS:
            raise bad("shadows", f"must be one of {', '.join(SHADOW_METHODS)}")

    @classmethod
    def from_dict(cls, table: dict, *, where: str = "segment parameters") -> SegmentParams:
        """Parameters from a TOML table (keys as the field names; missing keys keep their defaults)."""
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise SegmentError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(sorted(known))}")
        values = dict(table)
        sb = values.get("shadow_brightness")
        if sb is not None:
            if isinstance(sb, str) and sb.lower() == "none":
                values["shadow_brightness"] = None
            elif isinstance(sb, (list, tuple)) and len(sb) == 2:
                values["shadow_brightness"] = (float(sb[0]), float(sb[1]))
            else:
                raise SegmentError(f"{where}: shadow_brightness must be [lo, hi] or \"none\", got {sb!r}")
        try:
            return replace(cls(), **values)
        except TypeError as exc:
            raise SegmentError(f"{where}: {exc}") from None


def load_params(path: str | Path, *, table: str = "segment") -> SegmentParams:
    """Read :class:`SegmentParams` from the ``[segment]`` table of a TOML file."""
    import tomllib

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SegmentError(f"{path}: no such file") from None
    except tomllib.TOMLDecodeError as exc:
        raise SegmentError(f"{path}: not valid TOML ({exc})") from None
    return SegmentParams.from_dict(data.get(table, {}), where=f"{path} [{table}]")


# --- the per-camera segmenter ----------------------------------------------------------------------------------------

class Segmenter:
    """One camera's segmenter: a drifting copy of the background mean, its range table, and cleanup buffers.

    ``segment(frame, out=mask)`` allocates nothing per frame when ``out`` (and ``labels``) are given.
    """

    def __init__(self, model: BackgroundModel, params: SegmentParams | None = None) -> None:
        self.model = model
        self.params = params if params is not None else SegmentParams()
        p = self.params
        h, w = model.mean.shape[:2]
        self.camera = model.camera
        self.sigma = np.ascontiguousarray(np.maximum(model.sigma, np.float32(p.sigma_floor)), np.float32)
        #: (12, H W) uint8 planes, per channel c: [2c], [2c + 1] (lo, width) of the background range, [6 + 2c],
        #: [7 + 2c] of the not-foreground range of 8-bit values. Planes, not per-pixel records: they vectorise.
        #: When tau_upper * sigma_floor >= 255 no pixel can be foreground by the upper test, and only the first
        #: six planes are kept (half the memory the kernel reads).
        self._upper = p.tau_upper * p.sigma_floor < 255.0
        self.ranges = np.empty((12 if self._upper else 6, h * w), np.uint8)
        self.mean: npt.NDArray[np.float32] | None = None
        #: 1 on the rows where :attr:`mean` changed (drift, a folded gain, a reset) since a :class:`ViewsSegmenter`
        #: last brought its copy of the background's brightness up to date (and cleared them).
        self._mean_rows_changed = np.ones(h, np.uint8)
        self.reset()
        self._cos2_hue = math.cos(math.radians(p.tau_hue_deg)) ** 2
        noise = np.sqrt(np.mean(self.sigma.astype(np.float64) ** 2, axis=2)).reshape(-1)
        #: per pixel, the square of the least chroma distance the hue test counts (8-bit levels squared)
        self._hue_min2 = np.maximum(float(p.hue_min_levels), float(p.hue_min_sigma) * noise) ** 2
        if p.shadow_brightness is None:
            self._alpha_lo, self._alpha_hi = 0.0, math.inf
        else:
            self._alpha_lo, self._alpha_hi = (float(v) for v in p.shadow_brightness)
        self._drift = (1.0 - (1.0 - p.drift_rate) ** p.drift_every) if p.drift_rate > 0 else 0.0
        self._scratch = np.empty((h, w), np.uint8)
        self._range_buffer = np.empty((2, w))
        self._row_flags = np.empty(h, np.uint8)
        self._row_span = np.empty((h, 2), np.int32)
        self._codes = np.empty((h, w), np.uint8)
        self._col_flags = np.empty(w, np.uint8)
        n_runs = h * ((w + 1) // 2) + 1  # the most runs an image can hold (every other pixel)
        self._cc_runs = np.empty((n_runs, 3), np.int32)
        self._cc_parent = np.empty(n_runs, np.int32)
        self._cc_area = np.empty(n_runs, np.int32)
        self._cc_edge = np.empty(n_runs, np.uint8)
        self._coverage = np.empty((h, w), np.float32)
        self._edge_luma_min = float(p.edge_luma)
        if p.edge_smoothing > 0:  # the 3-tap Gaussian (centre, side), normalised
            side = math.exp(-1.0 / (2.0 * p.edge_smoothing**2))
            self._edge_weights = (1.0 / (1.0 + 2.0 * side), side / (1.0 + 2.0 * side))
        else:
            self._edge_weights = (1.0, 0.0)
        self._smoothed = np.empty((h, w), np.float32)
        #: per row, the columns (first, last + 1) of the mask's 1s, and those of the 1s of the rows within k grown by
        #: k columns (k = 4, 3, 2: where the outline refinement writes the coverage, blurs it along the row, and
        #: writes the mask)
        self._ones_span = np.empty((h, 2), np.int32)
        self._cover_span = np.empty((h, 2), np.int32)
        self._smooth_span = np.empty((h, 2), np.int32)
        self._mask_span = np.empty((h, 2), np.int32)
        self.frames_seen = 0
        # gain samples: a sparse grid of about 1500 pixels (a median of that many ratios is good to ~0.1 %)
        step = max(3, int(math.sqrt(h * w / 1500)))
        rows, cols = np.mgrid[step // 2:h:step, step // 2:w:step]
        self._gain_pixels = (rows * w + cols).ravel().astype(np.int64)
        self._gain_codes = np.empty(len(self._gain_pixels), np.uint8)
        self._gain_ratios = np.empty((3, len(self._gain_pixels)), np.float32)
        self._gain_buffer = np.ones(3)
        self._gain_histogram = np.zeros(_GAIN_BINS, np.int64)
        self._gain_lut = np.empty((1, 256, 3), np.uint8)
        self._gain_table = np.empty((256, 3))
        self._scaled = np.empty((h, w, 3), np.uint8)
        self._have_codes = False
        #: Global gain of the last frame against the background, per channel (B, G, R).
        self.gain = np.ones(3)
        #: How many times a sudden global change relearned the background.
        self.relearned = 0

    def reset(self) -> None:
        """Forget the drift and any relearning: back to the model's mean."""
        self._have_codes = False
        if self.mean is None:
            self.mean = np.array(self.model.mean, np.float32, order="C")
        else:  # in place: a ViewsSegmenter may hold this array as a slice of its stacked means
            np.copyto(self.mean, self.model.mean)
        self._mean_rows_changed[:] = 1
        _ranges_kernel(self.mean, self.sigma, float(self.params.tau_lower), float(self.params.tau_upper),
                       self.ranges)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of this camera's images."""
        return self.mean.shape[0], self.mean.shape[1]

    def classify(self, frame: npt.NDArray[np.uint8], *, out: npt.NDArray[np.uint8] | None = None,
                 labels: npt.NDArray[np.uint8] | None = None, update: bool = True) -> npt.NDArray[np.uint8]:
        """The raw 0/1 silhouette ``(H, W)`` uint8 of a BGR uint8 frame (no cleanup); the three-way labels (see
        ``LABEL_*``) into ``labels`` if given. ``update`` applies the drift update (if switched on)."""
        return self._classify(self._frame_in(frame), out, labels, update)

    def segment(self, frame: npt.NDArray[np.uint8], *, out: npt.NDArray[np.uint8] | None = None,
                labels: npt.NDArray[np.uint8] | None = None, update: bool = True) -> npt.NDArray[np.uint8]:
        """The cleaned 0/1 silhouette ``(H, W)`` uint8 of a BGR uint8 frame ``(H, W, 3)``; optionally the
        three-way labels of the classification (before cleanup) into ``labels``."""
        out = self._classify(self._frame_in(frame), out, labels, update)
        self._clean(out, self.frame_used)
        return out

    def clean(self, mask: npt.NDArray[np.uint8], frame: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
        """Apply the switched-on cleanup steps to the 0/1 ``mask`` of ``frame``, in place."""
        return self._clean(self._out(mask, "mask"), self._frame_in(frame))

    def _clean(self, mask: np.ndarray, frame: np.ndarray) -> np.ndarray:
        # Every step after the majority vote works in the box around the foreground (the rest is 0 and stays 0):
        # the cost follows the person's size, not the image's.
        p = self.params
        h = self.shape[0]
        if p.majority:
            cv2.medianBlur(mask, 3, dst=self._scratch)  # on 0/1 pixels the 3x3 median is the majority vote
            np.copyto(mask, self._scratch)
        r0, r1, c0, c1 = _foreground_box(mask, self._row_flags, self._col_flags)
        if r1 <= r0:
            return mask
        for _ in range(p.edge_passes if p.refine_edges else 0):
            # The outline lies within 1 px of the 1s, its blur within 2, and the blur reads 2 px further: the person
            # fills a fraction of the box (whose corners reach any stray blob), so both passes follow each row's
            # span of the nearby 1s instead of the box. Outside the spans the coverage is 0, as it is in the box.
            y0, y1 = max(r0 - 3, 0), min(r1 + 3, h)
            _rows_between_kernel(mask, r0, r1, c0, c1, self._ones_span)  # the other rows' spans are not read
            _grown_spans_kernel(self._ones_span, r0, r1, y0, y1, self._cover_span, self._smooth_span,
                                self._mask_span)
            _outline_kernel(frame, self.mean, mask, self._coverage, self._ones_span, r0, r1, self._cover_span, y0,
                            y1, _EDGE_REACH, _EDGE_MIN_SIN2, _EDGE_MIN_CONTRAST2, self._edge_luma_min)
            _smooth_threshold_kernel(self._coverage, self._smoothed, self._smooth_span, self._mask_span,
                                     self._edge_weights[0], self._edge_weights[1], float(p.edge_alpha), mask, y0, y1)
            r0, r1, c0, c1 = _foreground_box(mask, self._row_flags, self._col_flags)
            if r1 <= r0:
                return mask
        if p.min_blob_px > 1:
            _rows_between_kernel(mask, r0, r1, c0, c1, self._ones_span)
            _drop_small_components(mask, 1, True, p.min_blob_px, False, r0, r1, c0, c1, self._ones_span, False,
                                   self._cc_runs, self._cc_parent, self._cc_area, self._cc_edge)
            r0, r1, c0, c1 = _foreground_box(mask, self._row_flags, self._col_flags)
            if r1 <= r0:
                return mask
        if p.max_hole_px > 1:
            # background pixels on the box's border are connected to the outside: those components are no holes
            _rows_between_kernel(mask, r0, r1, c0, c1, self._ones_span)
            _drop_small_components(mask, 0, False, p.max_hole_px, True, r0, r1, c0, c1, self._ones_span, True,
                                   self._cc_runs, self._cc_parent, self._cc_area, self._cc_edge)
        return mask

    def _frame_in(self, frame: np.ndarray) -> np.ndarray:
        self.model.check_frame(frame)
        if not frame.flags.c_contiguous:
            frame = np.ascontiguousarray(frame)
        return frame

    def _classify(self, frame: np.ndarray, out: np.ndarray | None, labels: np.ndarray | None,
                  update: bool) -> np.ndarray:
        out = self._out(out, "out")
        codes = self._out(labels, "labels") if labels is not None else self._codes
        if self.params.follow_gain:
            frame = self._follow_gain(frame, update)
        #: The frame the last classification saw (divided by the measured gain): what cleanup compares.
        self.frame_used = frame
        if self._upper:
            _range_codes_kernel(frame, self.ranges, codes)
        else:
            _lower_codes_kernel(frame, self.ranges, codes)
        h, w = codes.shape
        _rows_between_kernel(codes, 0, h, 0, w, self._row_span)
        _hue_kernel(frame, self.mean, self._cos2_hue, self._hue_min2, self._alpha_lo, self._alpha_hi, codes,
                    self._row_span)
        if update and self._drift > 0:
            p = self.params
            first = self.frames_seen % p.drift_every
            _drift_kernel(frame, codes, self.mean, self._drift, first, p.drift_every)
            self._mean_rows_changed[first::p.drift_every] = 1
            _stripe_ranges_kernel(self.mean, self.sigma, float(p.tau_lower), float(p.tau_upper), self.ranges, first,
                                  p.drift_every, self._range_buffer)
        _codes_to_mask(codes, out)
        self.frames_seen += 1
        # the next frame's gain is measured where this one was background: keep the samples' codes (not the image's)
        np.take(codes.reshape(-1), self._gain_pixels, out=self._gain_codes, mode="clip")  # clip: unbuffered
        self._have_codes = True
        return out

    def _follow_gain(self, frame: np.ndarray, update: bool) -> np.ndarray:
        """The frame divided by its global gain against the background (or the background relearned if the gain
        jumped); see ``follow_gain`` and ``relearn_gain``."""
        if not self._have_codes:
            return frame
        gain = self._gain_buffer
        if not _gain_kernel(frame, self.mean, self._gain_codes, self._gain_pixels, self._gain_ratios, 50,
                            self._gain_histogram, gain):
            # the person (or a change) fills the view, or it is dark: too little background to measure the gain on
            return frame
        gain = gain.copy()
        # three numbers: plain floats (the same float64 arithmetic, a tenth of numpy's per-call cost)
        g, before = gain.tolist(), self.gain.tolist()
        sudden = max(abs(g[c] / before[c] - 1.0) for c in range(3)) > self.params.relearn_gain
        off = max(abs(v - 1.0) for v in g)
        self.gain = gain
        if update and (sudden or off > _FOLD_GAIN):
            # fold the gain into the background: at once after a jump, quietly once a creep has added up
            self.mean *= gain.astype(np.float32)
            self._mean_rows_changed[:] = 1
            _ranges_kernel(self.mean, self.sigma, float(self.params.tau_lower), float(self.params.tau_upper),
                           self.ranges)
            self.gain = np.ones(3)
            if sudden:
                self.relearned += 1
                log.warning("camera %s: the light changed at once (gain %s against the background): background "
                            "relearned", self.camera, np.round(gain, 3).tolist())
            return frame
        if off < _CORRECT_GAIN:
            return frame
        table = self._gain_table  # levels / gain, rounded: in place, no temporaries
        np.divide(_LEVELS, gain, out=table)
        np.add(table, 0.5, out=table)
        np.clip(table, 0, 255, out=table)
        self._gain_lut[0] = table  # truncated to uint8, as astype(np.uint8) does
        cv2.LUT(frame, self._gain_lut, dst=self._scaled)
        return self._scaled

    def _out(self, array: np.ndarray | None, name: str) -> np.ndarray:
        h, w = self.shape
        if array is None:
            return np.empty((h, w), np.uint8)
        if not isinstance(array, np.ndarray) or array.shape != (h, w) or array.dtype != np.uint8 \
                or not array.flags.c_contiguous:
            raise SegmentError(f"camera {self.camera!r}: {name} must be a C-contiguous ({h}, {w}) uint8 array, got "
                               f"{getattr(array, 'shape', None)} {getattr(array, 'dtype', type(array).__name__)}")
        return array


def segment_frame(frame: npt.NDArray[np.uint8], model: BackgroundModel, *, params: SegmentParams | None = None,
                  labels: npt.NDArray[np.uint8] | None = None) -> npt.NDArray[np.uint8]:
    """One frame against a model, no drift: the cleaned 0/1 silhouette ``(H, W)`` uint8 (a convenience; a video
    wants one :class:`Segmenter` per camera)."""
    return Segmenter(model, params).segment(frame, labels=labels, update=False)


def segment_take(take: Take, *, params: SegmentParams | None = None, cameras: list[str] | None = None,
                 shadow_params: ShadowParams | None = None) -> Iterator[tuple[int, np.ndarray]]:
    """Build each camera's background model from take.background_path(cam) and yield (frame_index, masks) with masks
    of shape (C, H, W) uint8 0/1, cameras in rig order, for every frame of the take's videos.

    ``cameras`` picks a subset (still yielded in rig order). ``shadow_params`` tune the views' shadow test (when
    ``params.shadows`` is "views"). Every yielded ``masks`` is a new array. If the videos
    differ in length, iteration stops at the shortest and logs a warning naming the cameras.
    """
    names = camera_order(take, cameras)
    segmenters = [Segmenter(background_from_video(take.background_path(n), camera=n), params) for n in names]
    h, w = segmenters[0].shape
    for n, s in zip(names, segmenters):
        if s.shape != (h, w):
            raise BackgroundError(f"camera {n!r}: background is {s.shape[1]}x{s.shape[0]}, camera {names[0]!r}'s is "
                                  f"{w}x{h}; the take's cameras must share one image size")
    streams = [iter_frames(take.video_path(n)) for n in names]
    views = None
    if segmenters[0].params.shadows == "views":
        rig_cameras = [take.rig[n] for n in names]
        shadow_params = shadow_params if shadow_params is not None else ShadowParams()
        refiner = HullRefiner(rig_cameras, shadow_params) if shadow_params.hull_refine and len(rig_cameras) >= 3 \
            else None
        trimmer = HullTrim(rig_cameras, shadow_params) if shadow_params.hull_trim and len(rig_cameras) >= 3 else None
        views = ViewsSegmenter(segmenters, FloorViews.of(rig_cameras, shadow_params), shadow_params, refiner=refiner,
                               trimmer=trimmer)
    index = 0
    try:
        while True:
            frames = [next(s, None) for s in streams]
            if any(f is None for f in frames):
                ended = [n for n, f in zip(names, frames) if f is None]
                if len(ended) < len(names):
                    log.warning("%s: the videos of camera(s) %s end after %d frames, the others go on; stopping there",
                                take.root, ", ".join(ended), index)
                elif index == 0:
                    raise BackgroundError(f"{take.root}: the take's videos have no frames")
                return
            masks = np.empty((len(names), h, w), np.uint8)
            if views is None:
                for c, (s, frame) in enumerate(zip(segmenters, frames)):
                    s.segment(frame, out=masks[c])
            else:
                views.segment(frames, out=masks)
            yield index, masks
            index += 1
    finally:
        for s in streams:
            s.close()


class ViewsSegmenter:
    """Several cameras' :class:`Segmenter` s with cast shadows told from cloth by the views
    (:class:`vhcap.stages.shadow.ShadowTest`, the test of :func:`vhcap.stages.shadow.resolve_shadows`): classify
    each, resolve, clean.

    It keeps the cameras' background means stacked: each segmenter's ``mean`` becomes a slice of :attr:`means` (it
    drifts and is relearned in place, and the shadow test's copy of its brightness follows the rows that changed:
    change a mean through its segmenter, e.g. :meth:`Segmenter.reset`, so that the change is seen).
    """

    def __init__(self, segmenters: Sequence[Segmenter], views: FloorViews,
                 shadow_params: ShadowParams | None = None, *, refiner: HullRefiner | None = None,
                 trimmer: HullTrim | None = None) -> None:
        self.segmenters = list(segmenters)
        #: The hull's second look (:class:`vhcap.stages.shadow.HullRefiner`), for three or more cameras; None: off.
        self.refiner = refiner
        #: The hull's trim (:class:`vhcap.stages.shadow.HullTrim`), for three or more cameras; None: off.
        self.trimmer = trimmer
        self.views = views
        self.shadow_params = shadow_params if shadow_params is not None else ShadowParams()
        if len(self.segmenters) != len(views.names):
            raise SegmentError(f"{len(self.segmenters)} segmenters but floor views of {len(views.names)} cameras "
                               f"({', '.join(views.names)})")
        w, h = views.size
        for seg in self.segmenters:
            if seg.shape != (h, w):
                raise SegmentError(f"camera {seg.camera!r} is {seg.shape[1]}x{seg.shape[0]}, the floor views are "
                                   f"{w}x{h}")
        n = len(self.segmenters)
        self.means = np.empty((n, h, w, 3), np.float32)
        for c, seg in enumerate(self.segmenters):
            self.means[c] = seg.mean
            seg.mean = self.means[c]
            seg._mean_rows_changed[:] = 1
        self.shadow_test = ShadowTest(views, self.shadow_params)
        self.labels = np.empty((n, h, w), np.uint8)

    def segment(self, frames: Sequence[np.ndarray], *, out: np.ndarray, update: bool = True) -> np.ndarray:
        """Cleaned 0/1 silhouettes ``(C, H, W)`` uint8 into ``out`` of one frame per camera (BGR uint8)."""
        if len(frames) != len(self.segmenters):
            raise SegmentError(f"{len(frames)} frames for {len(self.segmenters)} cameras")
        for c, (seg, frame) in enumerate(zip(self.segmenters, frames)):
            # out[c] is now the foreground, 0 in between (and labels[c] the three-way labels); the frames stay where
            # they are (the caller's, or the segmenter's gain-corrected copy): the shadow test reads them in place
            seg.classify(frame, out=out[c], labels=self.labels[c], update=update)
            self.shadow_test.background_changed(c, seg.mean, seg._mean_rows_changed)
        self.shadow_test.resolve(self.labels, [seg.frame_used for seg in self.segmenters],
                                 [seg._row_span for seg in self.segmenters], out)
        for c, seg in enumerate(self.segmenters):
            seg._clean(out[c], seg.frame_used)
        if self.refiner is not None and self.refiner.refine(self.labels, out):
            for c, seg in enumerate(self.segmenters):
                seg._clean(out[c], seg.frame_used)
        if self.trimmer is not None:
            self.trimmer.trim(out)
        return out


def camera_order(take: Take, cameras: Sequence[str] | None) -> list[str]:
    rig_names = list(take.rig.names)
    if cameras is None:
        return rig_names
    if not cameras:
        raise SegmentError(f"{take.root}: empty camera list")
    unknown = [c for c in cameras if c not in rig_names]
    if unknown:
        raise SegmentError(f"{take.root}: no camera {unknown[0]!r} in the rig (cameras: {', '.join(rig_names)})")
    return [n for n in rig_names if n in set(cameras)]


# --- kernels ---------------------------------------------------------------------------------------------------------

@numba.njit(cache=True, inline="always")
def _inside(i, mu, t, strict):
    d = abs(i - mu)
    return np.float64(d < t) if strict else np.float64(d <= t)


@numba.njit(cache=True, inline="always")
def _range(mu, t, strict):
    """(lo, width) of the 8-bit values I with |I - mu| < t (``strict``) or <= t; the float test is the definition.

    SegmentParams guarantees t > 0.5, so the range is never empty, holding round(mu). The true bounds are within one
    of ceil(mu - t) and floor(mu + t) as rounded, and the range is contiguous, so counting which of the two nearest
    candidates pass the test gives each bound exactly, and branch-free.
    """
    c = np.ceil(mu - t)
    lo = c + 1.0 - _inside(c, mu, t, strict) - _inside(c - 1.0, mu, t, strict)
    c = np.floor(mu + t)
    hi = c - 1.0 + _inside(c, mu, t, strict) + _inside(c + 1.0, mu, t, strict)
    lo = min(max(lo, 0.0), 255.0)
    hi = min(max(hi, lo), 255.0)
    return np.uint8(np.int32(lo)), np.uint8(np.int32(hi - lo))


@numba.njit(cache=True, inline="always")
def _row_ranges(mean, sigma, tau_lower, tau_upper, ranges, base, n, buf):
    """Ranges of the flat pixels base .. base + n - 1 from the flat (3 N) mean and floored sigma (the upper ones only
    if ``ranges`` has 12 planes). Channel by channel (not pixel by pixel): that loop order runs twice as fast; and
    each channel's mean and threshold are first copied out of the interleaved pixels into ``buf`` (2, K) float64,
    K pixels at a time, so that the range's loop runs over contiguous arrays and vectorises (measured 2.5x faster
    again)."""
    size = buf.shape[1]
    for start in range(0, n, size):
        count = min(size, n - start)
        first = base + start
        for c in range(3):
            for k in range(ranges.shape[0] // 6):
                tau = tau_lower if k == 0 else tau_upper
                at = 2 * c + 6 * k
                strict = k == 0  # background: strictly within tau_lower sigma; not foreground: within tau_upper sigma
                for q in range(count):
                    p = first + q
                    buf[0, q] = float(mean[3 * p + c])
                    buf[1, q] = tau * float(sigma[3 * p + c])
                lo_plane = ranges[at, first: first + count]
                width_plane = ranges[at + 1, first: first + count]
                for q in range(count):
                    lo, width = _range(buf[0, q], buf[1, q], strict)
                    lo_plane[q] = lo
                    width_plane[q] = width


@numba.njit(cache=True)
def _ranges_kernel(mean, sigma, tau_lower, tau_upper, ranges):
    """ranges (12 or 6, N) from mean and sigma (H, W, 3), N = H W."""
    buf = np.empty((2, 1024))
    _row_ranges(mean.reshape(-1), sigma.reshape(-1), tau_lower, tau_upper, ranges, 0, ranges.shape[1], buf)


# The kernels are serial on purpose: written branch-free over flat arrays, LLVM vectorises them and they run at
# memory speed (~0.1 ms for a 320x240 frame); numba's prange loses that vectorisation (measured 20x slower per
# thread), and threads do not pay at these sizes. Cameras run in parallel one level up (a client per PC).

# Each loop is its own kernel, called in turn from Python: fused into one function, LLVM stopped vectorising all
# but the first loop (measured: 4x slower).

@numba.njit(cache=True)
def _range_codes_kernel(frame, ranges, codes):
    """Codes from the range tests alone, branch-free: 0 background, 1 in between, 2 foreground (beyond tau_upper)."""
    f = frame.reshape(-1)
    code = codes.reshape(-1)
    for p in range(code.size):
        b, g, r = f[3 * p], f[3 * p + 1], f[3 * p + 2]
        # lo <= v <= lo + width as one unsigned comparison: values below lo wrap around to large numbers
        bg = ((((b - ranges[0, p]) & 255) <= ranges[1, p]) & (((g - ranges[2, p]) & 255) <= ranges[3, p])
              & (((r - ranges[4, p]) & 255) <= ranges[5, p]))
        near = ((((b - ranges[6, p]) & 255) <= ranges[7, p]) & (((g - ranges[8, p]) & 255) <= ranges[9, p])
                & (((r - ranges[10, p]) & 255) <= ranges[11, p]))
        code[p] = 2 - np.uint8(bg) - np.uint8(near)  # bg implies near


@numba.njit(cache=True)
def _lower_codes_kernel(frame, ranges, codes):
    """Like :func:`_range_codes_kernel` when no pixel can fail the upper test: 0 background, 1 in between."""
    f = frame.reshape(-1)
    code = codes.reshape(-1)
    for p in range(code.size):
        b, g, r = f[3 * p], f[3 * p + 1], f[3 * p + 2]
        bg = ((((b - ranges[0, p]) & 255) <= ranges[1, p]) & (((g - ranges[2, p]) & 255) <= ranges[3, p])
              & (((r - ranges[4, p]) & 255) <= ranges[5, p]))
        code[p] = 1 - np.uint8(bg)


@numba.njit(cache=True)
def _rows_between_kernel(codes, r0, r1, c0, c1, row_span):
    """row_span[row] (rows r0..r1-1) = (first, last + 1) columns of the row's in-between (code 1) pixels among columns
    c0..c1-1; (0, 0) if none. Codes are 0, 1, 2 (or a 0/1 mask), so bit 0 is code 1. The ends are branch-free min
    and max reductions over the row, which vectorise (measured 0.035 ms at 640x480, against 0.086 for an OR pass and
    a search from each end)."""
    for row in range(r0, r1):
        r = codes[row, c0:c1]
        n = c1 - c0
        lo = np.int32(n)
        hi = np.int32(0)
        for q in range(n):  # from 0: LLVM does not vectorise a loop from c0
            one = (r[q] & 1) != 0
            lo = min(lo, np.int32(q) if one else np.int32(n))
            hi = max(hi, np.int32(q + 1) if one else np.int32(0))
        if hi == 0:
            row_span[row, 0] = 0
            row_span[row, 1] = 0
        else:
            row_span[row, 0] = c0 + lo
            row_span[row, 1] = c0 + hi


@numba.njit(cache=True)
def _hue_kernel(frame, mean, cos2_hue, hue_min2, alpha_lo, alpha_hi, codes, row_span):
    """The in-between pixels (code 1) become shadow (1) or foreground (2) by the hue and brightness tests, within each
    row's span of in-between pixels. Only the code-1 pixels are computed: with a webcam's noise they are a quarter
    of the spans' pixels, and skipping the rest ran faster than the span's branch-free vectorised form (measured
    0.095 against 0.114 ms at 640x480)."""
    h, w = codes.shape
    f = frame.reshape(-1)
    m = mean.reshape(-1)
    code = codes.reshape(-1)
    for row in range(h):
        first, stop = row_span[row, 0], row_span[row, 1]
        base = row * w + first
        for q in range(stop - first):
            p = base + q
            if code[p] != 1:
                continue
            m0, m1, m2 = float(m[3 * p]), float(m[3 * p + 1]), float(m[3 * p + 2])
            i0, i1, i2 = float(f[3 * p]), float(f[3 * p + 1]), float(f[3 * p + 2])
            dot = i0 * m0 + i1 * m1 + i2 * m2
            nb2 = m0 * m0 + m1 * m1 + m2 * m2
            ni2 = i0 * i0 + i1 * i1 + i2 * i2
            dot2 = dot * dot
            # angle > tau_hue (dot >= 0 for colours) and |I|^2 sin^2(angle) = (ni2 nb2 - dot^2) / nb2 > hue_min^2
            hue = (dot2 < cos2_hue * ni2 * nb2) & (ni2 * nb2 - dot2 > hue_min2[p] * nb2)
            brightness = (nb2 > 0.0) & ((dot < alpha_lo * nb2) | (dot > alpha_hi * nb2))
            if hue or brightness:
                code[p] = 2


@numba.njit(cache=True)
def _gain_samples_kernel(frame, mean, sample_codes, pixels, ratios):
    """ratios[c, :counts[c]] = frame / mean in channel c at the sample ``pixels`` (flat) whose code (``sample_codes``,
    one per sample) is background and whose mean is above 16 levels (dark pixels are all noise); returns counts (3,)
    int64."""
    f = frame.reshape(-1)
    m = mean.reshape(-1)
    counts = np.zeros(3, np.int64)
    for k in range(pixels.size):
        p = pixels[k]
        if sample_codes[k] != 0:
            continue
        for c in range(3):
            mu = m[3 * p + c]
            if mu > 16.0:
                ratios[c, counts[c]] = np.float32(f[3 * p + c]) / mu
                counts[c] += 1
    return counts


#: The gain's median is read off a histogram of the ratios: bins of 1/1024 over 0..4 (0.1 % of a gain of 1; the
#: thresholds that use it are 2 % and more), in O(samples) where sorting them cost ~0.3 ms a frame.
_GAIN_BINS_PER_UNIT = 1024
_GAIN_BINS = 4 * _GAIN_BINS_PER_UNIT


@numba.njit(cache=True)
def _gain_kernel(frame, mean, sample_codes, pixels, ratios, min_samples, histogram, gain):
    """gain[c] = the median of :func:`_gain_samples_kernel`'s ratios in channel c, to the histogram's bin (the centre
    of the bin holding the sample of rank count // 2; ratios beyond the last bin count in it); False (and ``gain``
    untouched) when a channel has fewer than ``min_samples``. ``histogram`` (_GAIN_BINS,) int64 is scratch."""
    counts = _gain_samples_kernel(frame, mean, sample_codes, pixels, ratios)
    for c in range(3):
        if counts[c] < min_samples:
            return False
    top = histogram.size - 1
    for c in range(3):
        histogram[:] = 0
        for k in range(counts[c]):
            b = int(ratios[c, k] * _GAIN_BINS_PER_UNIT)
            histogram[min(max(b, 0), top)] += 1
        rank = counts[c] // 2
        seen = 0
        for b in range(histogram.size):
            seen += histogram[b]
            if seen > rank:
                gain[c] = (b + 0.5) / _GAIN_BINS_PER_UNIT
                break
    return True


@numba.njit(cache=True)
def _drift_kernel(frame, codes, mean, drift, first_row, row_step):
    """On rows first_row, first_row + row_step, ...: background pixels (code 0) pull the mean towards the frame by
    the fraction ``drift`` (float32 arithmetic). The caller then recomputes those rows' ranges."""
    h, w = codes.shape
    f = frame.reshape(-1)
    m = mean.reshape(-1)
    code = codes.reshape(-1)
    d = np.float32(drift)
    for row in range(first_row, h, row_step):
        base = row * w
        for q in range(w):
            p = base + q
            keep = code[p] != 0
            for c in range(3):
                old = m[3 * p + c]
                new = old + d * (np.float32(f[3 * p + c]) - old)
                m[3 * p + c] = old if keep else new


@numba.njit(cache=True)
def _stripe_ranges_kernel(mean, sigma, tau_lower, tau_upper, ranges, first_row, row_step, buf):
    """Recompute the ranges of rows first_row, first_row + row_step, ... (all their pixels: unchanged means give
    the same ranges back); ``buf`` (2, K) float64 is scratch."""
    h, w = mean.shape[0], mean.shape[1]
    m = mean.reshape(-1)
    s = sigma.reshape(-1)
    for row in range(first_row, h, row_step):
        _row_ranges(m, s, tau_lower, tau_upper, ranges, row * w, w, buf)


@numba.njit(cache=True)
def _codes_to_mask(codes, mask):
    c = codes.reshape(-1)
    out = mask.reshape(-1)
    for p in range(c.size):
        out[p] = c[p] >> 1


#: Outline refinement: colours sampled ``_EDGE_REACH`` px inside and outside; the two-colour fit needs the two
#: colours ~8 degrees apart (sin^2 > 0.02), the one-colour fallback a contrast of 10 levels.
_EDGE_REACH = 2
_EDGE_MIN_SIN2 = 0.02
_EDGE_MIN_CONTRAST2 = 100.0
#: Luma weights of BGR (ITU-R BT.601, the Y of JPEG and of H.264's YCbCr). Both codecs keep luma at full resolution
#: and chroma at half (4:2:0): the chroma of an outline pixel is partly its neighbours', so a coverage from the colours
#: is pulled towards the pixel's 2x2 block. On the appearance matrix the outline pixels' luma is off its uncompressed
#: value by 4-5 levels RMS, their chroma by 5-10 (1.3-2.2 away from it).
_LUMA_B, _LUMA_G, _LUMA_R = 0.114, 0.587, 0.299


@numba.njit(cache=True, inline="always")
def _grown_span(ones_span, k, r0, r1, y0, y1, span):
    for r in range(y0, y1):
        lo, hi = 1 << 30, 0
        for rr in range(max(r - k, r0), min(r + k + 1, r1)):
            if ones_span[rr, 1] > ones_span[rr, 0]:
                lo = min(lo, ones_span[rr, 0])
                hi = max(hi, ones_span[rr, 1])
        if hi <= lo:
            span[r, 0], span[r, 1] = 0, 0
        else:
            span[r, 0], span[r, 1] = max(lo - k, 0), hi + k


@numba.njit(cache=True)
def _grown_spans_kernel(ones_span, r0, r1, y0, y1, span4, span3, span2):
    """span_k[r] (rows y0..y1-1; k = 4, 3, 2) = the columns (first, last + 1) of the 1s of rows r - k .. r + k, grown
    by k columns and cut at 0 on the left (the caller cuts at the width); (0, 0) where there are none. ``ones_span``
    (H, 2) int32 holds each row's 1s (as :func:`_rows_between_kernel` gives them), rows r0..r1-1 all there are."""
    _grown_span(ones_span, 4, r0, r1, y0, y1, span4)
    _grown_span(ones_span, 3, r0, r1, y0, y1, span3)
    _grown_span(ones_span, 2, r0, r1, y0, y1, span2)


@numba.njit(cache=True)
def _outline_kernel(frame, mean, mask, coverage, ones_span, r0, r1, cover_span, y0, y1, reach, min_sin2,
                    min_contrast2, luma_min):
    """Foreground coverage in rows y0..y1-1 of ``coverage`` (H, W) float32, on each row's columns ``cover_span`` (H, 2)
    (first, last + 1; cut at the width here): the mask's 0/1, except on its outline, where it is estimated. The
    outline is looked for within a column of the 1s of the row and its two neighbours (``ones_span``, each row's
    1s, all of them in rows r0..r1-1), where every outline pixel is; ``cover_span`` must hold those columns.

    An outline pixel (one with a 4-neighbour of the other value) mixes the foreground colour F, sampled ``reach`` px
    further inside, with the background B: the model's mean at the pixel scaled by the brightness ratio seen
    ``reach`` px outside (so a background in shadow is a darker B). Shading darkens a limb towards its outline, so
    I is fitted as u F + v B (least squares over the channels), and the coverage is 1 - v; where F and B have
    nearly the same hue, it is the projection of I - B on F - B. Clipped to 0..1. Pixels whose samples fall off the
    image or on the wrong side, or whose F and B are too alike, keep their 0/1.

    With ``luma_min`` > 0 (``SegmentParams.edge_luma``), the coverage of an outline pixel of the foreground is
    first taken from the luma alone, Y(I - B) / Y(F1 - B), with F1 the pixel 1 px inside (a foreground pixel, so
    shaded as the outline is), wherever |Y(F1 - B)| >= luma_min 8-bit levels; elsewhere, and on the background's
    outline, the colour fit above decides (see ``_LUMA_B``).
    """
    h, w = mask.shape
    for r in range(y0, y1):
        m = mask[r]
        cov = coverage[r]
        for c in range(cover_span[r, 0], min(cover_span[r, 1], w)):
            cov[c] = m[c]
        lo, hi = w, 0
        for rr in range(max(r - 1, r0), min(r + 2, r1)):
            if ones_span[rr, 1] > ones_span[rr, 0]:
                lo = min(lo, ones_span[rr, 0])
                hi = max(hi, ones_span[rr, 1])
        above = mask[r - 1] if r > 0 else m
        below = mask[r + 1] if r < h - 1 else m
        for c in range(max(lo - 1, 0), min(hi + 1, w)):
            v = m[c]
            dr = np.int64(below[c] != v) - np.int64(above[c] != v)
            dc = (np.int64(c < w - 1 and m[c + 1] != v)) - np.int64(c > 0 and m[c - 1] != v)
            if dr == 0 and dc == 0:
                continue  # inside, outside, or a one-pixel line (no direction)
            if v == 1:  # (dr, dc) points to the other side; make it point inwards
                dr, dc = -dr, -dc
            fr, fc = r + reach * dr, c + reach * dc
            br, bc = r - reach * dr, c - reach * dc
            if fr < 0 or fr >= h or fc < 0 or fc >= w or br < 0 or br >= h or bc < 0 or bc >= w:
                continue
            if mask[fr, fc] != 1 or mask[br, bc] != 0:
                continue
            m0, m1, m2 = float(mean[br, bc, 0]), float(mean[br, bc, 1]), float(mean[br, bc, 2])
            nb = m0 * m0 + m1 * m1 + m2 * m2
            ratio = (frame[br, bc, 0] * m0 + frame[br, bc, 1] * m1 + frame[br, bc, 2] * m2) / nb if nb > 0.0 else 1.0
            b0, b1, b2 = ratio * mean[r, c, 0], ratio * mean[r, c, 1], ratio * mean[r, c, 2]
            i0, i1, i2 = float(frame[r, c, 0]), float(frame[r, c, 1]), float(frame[r, c, 2])
            # the luma decides whether a foreground pixel stays, never whether a background one joins: a cast shadow
            # darkens the luma as dark cloth does (a shadow beside a dark trouser leg would join), the colour fit
            # tells them apart by hue (measured: the tiny take's shadow as background 0.9984 with both, 0.9995 so)
            if luma_min > 0.0 and v == 1 and mask[r + dr, c + dc] == 1:
                yb = _LUMA_B * b0 + _LUMA_G * b1 + _LUMA_R * b2
                yf = _LUMA_B * frame[r + dr, c + dc, 0] + _LUMA_G * frame[r + dr, c + dc, 1] \
                    + _LUMA_R * frame[r + dr, c + dc, 2]
                if abs(yf - yb) >= luma_min:
                    yi = _LUMA_B * i0 + _LUMA_G * i1 + _LUMA_R * i2
                    cov[c] = min(1.0, max(0.0, (yi - yb) / (yf - yb)))
                    continue
            f0, f1, f2 = float(frame[fr, fc, 0]), float(frame[fr, fc, 1]), float(frame[fr, fc, 2])
            ff = f0 * f0 + f1 * f1 + f2 * f2
            bb = b0 * b0 + b1 * b1 + b2 * b2
            fb = f0 * b0 + f1 * b1 + f2 * b2
            det = ff * bb - fb * fb
            if det > min_sin2 * ff * bb:
                fi = f0 * i0 + f1 * i1 + f2 * i2
                bi = b0 * i0 + b1 * i1 + b2 * i2
                alpha = 1.0 - (ff * bi - fb * fi) / det
            else:
                d0, d1, d2 = f0 - b0, f1 - b1, f2 - b2
                den = d0 * d0 + d1 * d1 + d2 * d2
                if den < min_contrast2:
                    continue
                alpha = ((i0 - b0) * d0 + (i1 - b1) * d1 + (i2 - b2) * d2) / den
            cov[c] = min(1.0, max(0.0, alpha))


@numba.njit(cache=True)
def _smooth_threshold_kernel(coverage, scratch, smooth_span, mask_span, centre, side, edge_alpha, mask, y0, y1):
    """mask = (3x3 separable Gaussian of coverage) > edge_alpha, the image's edge replicated: along each row r of
    y0..y1-1 on the columns ``smooth_span`` (H, 2) into ``scratch`` (H, W) float32, then across the rows on the
    columns ``mask_span`` (H, 2), where the mask is written (both cut at the width here). The coverage must be
    written one column beyond every smooth span, the smooth spans must hold the mask spans of the rows next to
    theirs, and the mask must be 0 outside its spans: :func:`_grown_spans_kernel` with k = 4, 3, 2 gives such
    spans."""
    h, w = mask.shape
    for r in range(y0, y1):
        for c in range(smooth_span[r, 0], min(smooth_span[r, 1], w)):
            left = coverage[r, max(c - 1, 0)]
            right = coverage[r, min(c + 1, w - 1)]
            scratch[r, c] = side * left + centre * coverage[r, c] + side * right
    for r in range(y0, y1):
        up = max(r - 1, 0)
        down = min(r + 1, h - 1)
        for c in range(mask_span[r, 0], min(mask_span[r, 1], w)):
            value = side * scratch[up, c] + centre * scratch[r, c] + side * scratch[down, c]
            mask[r, c] = 1 if value > edge_alpha else 0


@numba.njit(cache=True)
def _foreground_box(mask, row_flags, col_flags):
    """(r0, r1, c0, c1): rows r0..r1-1 and cols c0..c1-1 hold every 1 of the mask; r1 = r0 = 0 if it has none."""
    h, w = mask.shape
    for c in range(w):
        col_flags[c] = 0
    for r in range(h):
        seen = np.uint8(0)
        for c in range(w):  # vectorised ORs
            seen |= mask[r, c]
            col_flags[c] |= mask[r, c]
        row_flags[r] = seen
    r0, r1, c0, c1 = 0, 0, 0, 0
    for r in range(h):
        if row_flags[r]:
            r0 = r
            break
    else:
        return 0, 0, 0, 0
    for r in range(h - 1, -1, -1):
        if row_flags[r]:
            r1 = r + 1
            break
    for c in range(w):
        if col_flags[c]:
            c0 = c
            break
    for c in range(w - 1, -1, -1):
        if col_flags[c]:
            c1 = c + 1
            break
    return r0, r1, c0, c1


@numba.njit(cache=True, inline="always")
def _find(parent, x):
    root = x
    while parent[root] != root:
        root = parent[root]
    while parent[x] != root:  # path compression
        nxt = parent[x]
        parent[x] = root
        x = nxt
    return root


@numba.njit(cache=True, inline="always")
def _join(parent, a, b):
    """Union of the sets of labels a and b (a may be -1: none yet); returns the root."""
    rb = _find(parent, b)
    if a < 0:
        return rb
    ra = _find(parent, a)
    if ra == rb:
        return ra
    if ra < rb:
        parent[rb] = ra
        return ra
    parent[ra] = rb
    return rb


@numba.njit(cache=True, inline="always")
def _add_run(runs, parent, n, r, start, stop, prev_first, prev_end, reach):
    """Append the run (r, start, stop) as label n, joined to the previous row's runs it touches; returns n + 1."""
    runs[n, 0], runs[n, 1], runs[n, 2] = r, start, stop
    parent[n] = n
    root = n
    for k in range(prev_first, prev_end):  # the previous row's runs overlapping this one
        if runs[k, 2] + reach > start and runs[k, 1] < stop + reach:
            root = _join(parent, root, k)
    return n + 1


@numba.njit(cache=True)
def _drop_small_components(mask, value, eight, below, holes_only, r0, r1, c0, c1, row_span, outside, runs, parent,
                           area, edge):
    """Flip the pixels of every connected component of ``value`` pixels inside the box (rows r0..r1-1, cols
    c0..c1-1) that has fewer than ``below`` pixels; 8- or 4-connected. With ``holes_only``, components touching the
    box's border are kept. Each row r is scanned on the columns row_span[r] = (first, last + 1) only (``row_span``
    (H, 2) int32): without ``outside`` they must hold all the row's ``value`` pixels in the box (the blobs' pass is
    given the spans of the 1s: a fraction of the box, whose corners reach every stray blob); with ``outside``, the
    pixels outside them are all ``value`` (the holes' pass is given the spans of the 1s too: a row's 0s left and
    right of them are one run each, added without a scan, and a row without 1s is one run).

    Labels runs, not pixels (union-find over the runs of each row joined to the overlapping runs of the row above),
    so the cost is one pass over the box plus a little per run. ``runs`` (K, 3) int32 (row, start, end),
    ``parent``, ``area`` (K,) int32 and ``edge`` (K,) uint8 are scratch; K >= (box pixels + 1) // 2 + 1.
    """
    n = 0
    prev_first, prev_end = 0, 0  # runs of the previous row: prev_first .. prev_end - 1
    reach = 1 if eight else 0  # 8-connected runs also touch diagonally
    for r in range(r0, r1):
        first = n
        c = max(c0, row_span[r, 0])
        stop = min(c1, row_span[r, 1])
        if outside:
            if stop <= c:
                c, stop = c1, c1  # nothing to scan: the whole row is one run
            if c > c0:
                n = _add_run(runs, parent, n, r, c0, c, prev_first, prev_end, reach)
        while c < stop:
            if mask[r, c] != value:
                c += 1
                continue
            start = c
            while c < stop and mask[r, c] == value:
                c += 1
            n = _add_run(runs, parent, n, r, start, c, prev_first, prev_end, reach)
        if outside and stop < c1:
            n = _add_run(runs, parent, n, r, stop, c1, prev_first, prev_end, reach)
        prev_first, prev_end = first, n
    if n == 0:
        return
    for k in range(n):
        area[k] = 0
        edge[k] = 0
    for k in range(n):
        root = _find(parent, k)
        parent[k] = root
        area[root] += runs[k, 2] - runs[k, 1]
        if runs[k, 0] == r0 or runs[k, 0] == r1 - 1 or runs[k, 1] == c0 or runs[k, 2] == c1:
            edge[root] = 1
    flip = 1 - value
    for k in range(n):
        root = parent[k]
        if area[root] < below and not (holes_only and edge[root]):
            for c in range(runs[k, 1], runs[k, 2]):
                mask[runs[k, 0], c] = flip
