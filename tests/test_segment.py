"""Segmentation: the kernel against a plain NumPy reference, cleanup steps against known answers, the drift update,
the take iterator, and the errors."""

from __future__ import annotations

import math
import tracemalloc

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import ndimage

from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.stages.background import (
    BackgroundError,
    BackgroundModel,
    background_from_frames,
    background_from_video,
)
from vhcap.stages.segment import (
    LABEL_BACKGROUND,
    LABEL_FOREGROUND,
    LABEL_SHADOW,
    Segmenter,
    SegmentError,
    SegmentParams,
    ViewsSegmenter,
    _drop_small_components,
    _ranges_kernel,
    load_params,
    segment_frame,
    segment_take,
)
from vhcap.stages.shadow import _BLACK, FloorViews
from vhcap.tools.evaluate import SilhouetteTally

# --- the reference -----------------------------------------------------------------------------------------------------


def reference_labels(frame, mean, sigma, p: SegmentParams):
    """METHOD.md step 2 written out on whole arrays, float64, as plainly as possible (0 bg, 1 shadow, 2 fg)."""
    image = frame.astype(np.float64)
    mu = mean.astype(np.float64)
    s = np.maximum(sigma, np.float32(p.sigma_floor)).astype(np.float64)
    diff = np.abs(image - mu)
    background = np.all(diff < p.tau_lower * s, axis=-1)
    beyond_upper = np.any(diff > p.tau_upper * s, axis=-1)
    dot = image[..., 0] * mu[..., 0] + image[..., 1] * mu[..., 1] + image[..., 2] * mu[..., 2]
    nb2 = mu[..., 0] ** 2 + mu[..., 1] ** 2 + mu[..., 2] ** 2
    norm_i = np.sqrt(image[..., 0] ** 2 + image[..., 1] ** 2 + image[..., 2] ** 2)
    norm_b = np.sqrt(nb2)
    with np.errstate(divide="ignore", invalid="ignore"):
        cosine = dot / (norm_i * norm_b)
        angle = np.where((norm_i > 0) & (norm_b > 0), np.arccos(np.clip(cosine, -1.0, 1.0)), 0.0)  # no hue: 0
        noise = np.sqrt(np.mean(s ** 2, axis=-1))  # per pixel, the RMS over channels of the floored sigma
        hue_min = np.maximum(p.hue_min_levels, p.hue_min_sigma * noise)
        hue_changed = (angle > math.radians(p.tau_hue_deg)) & (norm_i * np.sin(angle) > hue_min)
        if p.shadow_brightness is None:
            not_a_shadow = np.zeros_like(background)
        else:
            lo, hi = p.shadow_brightness
            brightness = dot / nb2
            not_a_shadow = (nb2 > 0) & ((brightness < lo) | (brightness > hi))
    return np.where(background, 0, np.where(beyond_upper | hue_changed | not_a_shadow, 2, 1)).astype(np.uint8)


# The range tests (|I - mu| < tau sigma, on integers and float32 means) are single correctly rounded operations in
# both the kernel and the reference, so they agree bit for bit on any IEEE CPU. The hue and brightness tests are not:
# the kernel compares dot^2 with cos^2(tau) |I|^2 |M|^2, |I|^2 |M|^2 - dot^2 with hue_min^2 |M|^2 and dot with alpha
# |M|^2 in float64, the reference goes through arccos, sin and a division. Each rounds by a few EPS (2.2e-16) of
# |I|^2 |M|^2 (or |M|^2 for the brightness): the products and sums by EPS each; arccos moves the angle by 2 EPS /
# sin(angle), and sin(angle)^2 by 4 EPS, relative to |I|^2 (the hue threshold is 3 degrees or more, where arccos is
# well conditioned). A pixel whose test lies within HUE_MARGIN of that scale from its threshold may be labelled either
# way; 1e-12 is some 4500 EPS, a thousand times the rounding, and holds a pixel about once in 1e12.
HUE_MARGIN = 1e-12


def undecided_pixels(frame, mean, sigma, p: SegmentParams, margin=HUE_MARGIN):
    """(H, W) bool: the in-between pixels (neither background nor beyond tau_upper) whose hue or brightness test lies
    within ``margin`` (relative) of its threshold, where reference_labels may say shadow and the kernel foreground or
    the other way round."""
    image = frame.astype(np.float64)
    mu = mean.astype(np.float64)
    s = np.maximum(sigma, np.float32(p.sigma_floor)).astype(np.float64)
    diff = np.abs(image - mu)
    between = ~np.all(diff < p.tau_lower * s, axis=-1) & ~np.any(diff > p.tau_upper * s, axis=-1)
    dot = (image * mu).sum(axis=-1)
    ni2, nb2 = (image ** 2).sum(axis=-1), (mu ** 2).sum(axis=-1)
    scale = ni2 * nb2 + 1.0
    near = np.abs(dot ** 2 - math.cos(math.radians(p.tau_hue_deg)) ** 2 * ni2 * nb2) <= margin * scale
    hue_min = np.maximum(p.hue_min_levels, p.hue_min_sigma * np.sqrt(np.mean(s ** 2, axis=-1)))
    near |= np.abs(ni2 * nb2 - dot ** 2 - hue_min ** 2 * nb2) <= margin * scale
    if p.shadow_brightness is not None:
        for alpha in p.shadow_brightness:
            near |= np.abs(dot - alpha * nb2) <= margin * (nb2 + 1.0)
    # A black pixel or mean has no hue and no brightness ratio in either: exact zeros, decided.
    return between & near & (ni2 > 0) & (nb2 > 0)


def assert_labels_agree(labels, expected, undecided):
    """The kernel's labels are the reference's, except that an undecided pixel may be shadow or foreground (and
    such pixels are rare)."""
    assert undecided.mean() < 1e-3, f"{undecided.sum()} pixels on a hue or brightness threshold: move the case off them"
    np.testing.assert_array_equal(labels[~undecided], expected[~undecided])
    assert np.isin(labels[undecided], (LABEL_SHADOW, LABEL_FOREGROUND)).all()


def reference_ranges(mean, sigma, tau, strict):
    """(lo, width) of {I in 0..255 : |I - mu| < t (or <=)} by trying every value."""
    values = np.arange(256, dtype=np.float64)
    t = tau * float(sigma)
    inside = (np.abs(values - float(mean)) < t) if strict else (np.abs(values - float(mean)) <= t)
    idx = np.nonzero(inside)[0]
    return int(idx[0]), int(idx[-1] - idx[0])


def random_scene(seed, h=37, w=53):
    """A model and a frame whose pixels fall in every class: noise, shadows, hue changes, anything."""
    rng = np.random.default_rng(seed)
    mean = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    mean[0, :5] = np.round(mean[0, :5])  # integer means (ties on the range ends)
    mean[1, :3] = (0, 0, 0)
    mean[1, 3:6] = (255, 255, 255)
    sigma = rng.uniform(0, 6, (h, w, 3)).astype(np.float32)
    sigma[2, :7] = 0
    kind = rng.integers(0, 4, (h, w))
    noise = rng.normal(0, 1, (h, w, 3)) * sigma * rng.uniform(0, 8, (h, w, 1))
    gain = rng.uniform(0.05, 1.3, (h, w, 1))
    tint = rng.normal(0, 1, (h, w, 3)) * rng.uniform(0, 0.15, (h, w, 1)) * mean
    candidates = np.stack([mean + noise, mean * gain + noise * 0.3, mean * gain + tint,
                           rng.uniform(0, 255, (h, w, 3))])
    frame = np.take_along_axis(candidates, kind[None, ..., None], axis=0)[0]
    frame = np.clip(np.round(frame), 0, 255).astype(np.uint8)
    frame[3, :4] = 0  # black pixels: no hue
    return BackgroundModel("cam_t", mean, sigma, 30), frame


PARAM_SETS = [
    SegmentParams(),
    SegmentParams(tau_upper=20.0),  # the upper test active (12 range planes)
    SegmentParams(tau_lower=2.5, tau_upper=8.0, tau_hue_deg=15.0, sigma_floor=1.0, hue_min_levels=6.0),
    SegmentParams(shadow_brightness=None, tau_hue_deg=3.0),
]


# --- the kernel against the reference -----------------------------------------------------------------------------------

@pytest.mark.parametrize("params", PARAM_SETS, ids=["defaults", "upper", "tight", "no-brightness"])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_labels_agree_exactly_with_the_reference(params, seed):
    model, frame = random_scene(seed)
    seg = Segmenter(model, params)
    labels = np.empty(frame.shape[:2], np.uint8)
    mask = seg.classify(frame, labels=labels, update=False)
    expected = reference_labels(frame, model.mean, model.sigma, params)
    counts = np.bincount(expected.ravel(), minlength=3)
    assert np.all(counts > 0.05 * expected.size), f"the scene must exercise every class, got {counts}"
    assert_labels_agree(labels, expected, undecided_pixels(frame, model.mean, model.sigma, params))
    np.testing.assert_array_equal(mask, (labels == LABEL_FOREGROUND).astype(np.uint8))
    # without labels the kernel takes another path to the mask
    np.testing.assert_array_equal(seg.classify(frame, update=False), mask)


def test_label_codes():
    assert (LABEL_BACKGROUND, LABEL_SHADOW, LABEL_FOREGROUND) == (0, 1, 2)


def test_range_ends_are_exact_on_ties():
    # mu = 100, sigma = 2, tau = 5: t = 10 exactly. Background is strict (91..109), not-foreground is not (90..110).
    mean = np.full((1, 1, 3), 100.0, np.float32)
    sigma = np.full((1, 1, 3), 2.0, np.float32)
    ranges = np.empty((12, 1), np.uint8)
    _ranges_kernel(mean, sigma, 5.0, 5.0, ranges)
    assert (ranges[0, 0], ranges[1, 0]) == (91, 18)
    assert (ranges[6, 0], ranges[7, 0]) == (90, 20)
    frame = np.array([[[90, 91, 109]]], np.uint8)
    labels = np.empty((1, 1), np.uint8)
    params = SegmentParams(tau_lower=5.0, tau_upper=5.0, shadow_brightness=None, tau_hue_deg=90)
    Segmenter(BackgroundModel("c", mean, sigma, 30), params).classify(frame, labels=labels)
    assert labels[0, 0] == LABEL_SHADOW  # 90 is exactly tau sigma away: not background, not beyond tau_upper


@settings(max_examples=300, deadline=None)
@given(mu=st.floats(0, 255, width=32), sigma=st.floats(0.0, 60.0, width=32), tau=st.floats(0.26, 12.0))
def test_ranges_match_trying_every_value(mu, sigma, tau):
    floor = 2.0
    s = max(np.float32(sigma), np.float32(floor))
    mean = np.full((1, 1, 3), mu, np.float32)
    sig = np.full((1, 1, 3), s, np.float32)
    ranges = np.empty((12, 1), np.uint8)
    _ranges_kernel(mean, sig, tau, tau * 3, ranges)
    assert (ranges[0, 0], ranges[1, 0]) == reference_ranges(mean[0, 0, 0], s, tau, True)
    assert (ranges[6, 0], ranges[7, 0]) == reference_ranges(mean[0, 0, 0], s, tau * 3, False)


def test_drift_update_agrees_with_the_reference():
    model, frame = random_scene(5)
    params = SegmentParams(drift_rate=0.05, drift_every=3, tau_upper=20.0)
    seg = Segmenter(model, params)
    seg.frames_seen = 1  # rows 1, 4, 7, ... this frame
    labels0 = reference_labels(frame, model.mean, model.sigma, params)
    seg.classify(frame)
    d = np.float32(1.0 - (1.0 - 0.05) ** 3)
    expected = model.mean.copy()
    rows = np.zeros(frame.shape[:2], bool)
    rows[1::3] = True
    update = rows & (labels0 == LABEL_BACKGROUND)  # background is decided by the range tests: exact
    moved = model.mean + d * (frame.astype(np.float32) - model.mean)
    expected[update] = moved[update]
    # The pixels not updated keep their mean bit for bit. The updated ones are mean + d (frame - mean) in float32,
    # each operation correctly rounded on any IEEE CPU; a compiler that fuses the multiply-add (numba with fastmath,
    # or a target that contracts by default) rounds once instead of twice, and with d <= 1/2 the product is no larger
    # than the result: the two differ by at most one ulp.
    np.testing.assert_array_equal(seg.mean[~update], model.mean[~update])
    np.testing.assert_array_max_ulp(seg.mean[update], expected[update], maxulp=1)
    assert np.count_nonzero(seg.mean != model.mean) > 100
    # the next frame is classified against the moved mean: the kernel's recomputed ranges must agree
    _, frame2 = random_scene(6)
    labels = np.empty(frame.shape[:2], np.uint8)
    seg.classify(frame2, labels=labels, update=False)
    assert_labels_agree(labels, reference_labels(frame2, seg.mean, model.sigma, params),
                        undecided_pixels(frame2, seg.mean, model.sigma, params))
    seg.reset()
    np.testing.assert_array_equal(seg.mean, model.mean)


def test_no_drift_when_switched_off():
    model, frame = random_scene(7)
    seg = Segmenter(model, SegmentParams(drift_rate=0.0))
    for _ in range(40):
        seg.classify(frame)
    np.testing.assert_array_equal(seg.mean, model.mean)


def _empty_studio_under(tiny_take, gains, params=None, each=None):
    """Segment cam_0's empty studio, frame i brightened by gains[i]; returns the segmenter and the foreground
    fraction of every frame. ``each(i, segmenter)`` runs after each frame."""
    background = read_video(Take(tiny_take).background_path("cam_0"))
    seg = Segmenter(background_from_frames(background, camera="cam_0"), params)
    out = np.empty(background.shape[1:3], np.uint8)
    fractions = []
    for i, gain in enumerate(gains):
        frame = np.clip(background[i % len(background)] * gain + 0.5, 0, 255).astype(np.uint8)
        seg.segment(frame, out=out)
        fractions.append(out.mean())
        if each is not None:
            each(i, seg)
    return seg, np.array(fractions)


def test_a_slow_exposure_drift_does_not_turn_the_frame_foreground(tiny_take):
    # The empty studio, brightening by 12 % over 400 frames (auto-exposure creeping up): should stay empty.
    creep = 1.0 + 0.12 * np.arange(400) / 399

    def last_fraction(params):
        return _empty_studio_under(tiny_take, creep, params)[1][-1]

    assert last_fraction(SegmentParams()) < 0.01
    # either the drift update or the gain following alone keeps up with a global creep; without both it fails
    assert last_fraction(SegmentParams(follow_gain=False)) < 0.01
    assert last_fraction(SegmentParams(drift_rate=0.0)) < 0.01
    assert last_fraction(SegmentParams(drift_rate=0.0, follow_gain=False)) > 0.3


# --- cleanup ---------------------------------------------------------------------------------------------------------

def _flat_model(h, w, colour=(120, 130, 140), sigma=1.0):
    return BackgroundModel("cam_c", np.full((h, w, 3), colour, np.float32), np.full((h, w, 3), sigma, np.float32),
                           30)


def _paint(h, w, where, colour=(40, 60, 200), background=(120, 130, 140)):
    frame = np.empty((h, w, 3), np.uint8)
    frame[...] = background
    frame[where] = colour
    return frame


def test_majority_vote_removes_speckle_and_pinholes_and_can_be_switched_off():
    h, w = 40, 50
    body = np.zeros((h, w), bool)
    body[10:30, 10:30] = True
    body[20, 20] = False  # a pinhole
    body[5, 40] = True  # a speck
    frame = _paint(h, w, body)
    off = dict(refine_edges=False, min_blob_px=0, max_hole_px=0)
    cleaned = segment_frame(frame, _flat_model(h, w), params=SegmentParams(**off))
    expected = np.zeros((h, w), np.uint8)
    expected[10:30, 10:30] = 1
    expected[[10, 10, 29, 29], [10, 29, 10, 29]] = 0  # a square corner has only 4 of 9 votes: the vote rounds it
    np.testing.assert_array_equal(cleaned, expected)
    raw = segment_frame(frame, _flat_model(h, w), params=SegmentParams(majority=False, **off))
    np.testing.assert_array_equal(raw, body.astype(np.uint8))


def reference_drop(mask, value, eight, below, holes_only):
    """Flip components of ``value`` with fewer than ``below`` pixels (scipy's labelling); keep border-touching
    ones with ``holes_only``."""
    structure = np.ones((3, 3)) if eight else None
    labels, n = ndimage.label(mask == value, structure=structure)
    out = mask.copy()
    border = set(np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))) - {0}
    for k in range(1, n + 1):
        component = labels == k
        if component.sum() < below and not (holes_only and k in border):
            out[component] = 1 - value
    return out


@pytest.mark.parametrize("seed", range(4))
@pytest.mark.parametrize("value, eight, holes_only", [(1, True, False), (1, False, False), (0, False, True),
                                                      (0, True, True)])
def test_component_filter_agrees_with_scipy(seed, value, eight, holes_only):
    rng = np.random.default_rng(seed)
    density = rng.uniform(0.2, 0.45) if value == 1 else rng.uniform(0.55, 0.8)  # many small components of value
    mask = (rng.uniform(size=(31, 45)) < density).astype(np.uint8)
    below = int(rng.integers(2, 12))
    expected = reference_drop(mask, value, eight, below, holes_only)
    assert not np.array_equal(expected, mask), "the case must change something"
    h, w = mask.shape
    n = h * ((w + 1) // 2) + 1
    whole_rows = np.array([[0, w]] * h, np.int32)

    def spans_of(v):
        spans = np.zeros((h, 2), np.int32)
        for r, row in enumerate(mask):
            cols = np.flatnonzero(row == v)
            spans[r] = (cols[0], cols[-1] + 1) if cols.size else (0, 0)
        return spans

    # the whole rows; the spans of the value's pixels (nothing outside them to scan); the spans of the other value's
    # pixels (all of the value outside them): the same result
    for row_span, outside in ((whole_rows, False), (spans_of(value), False), (spans_of(1 - value), True)):
        got = mask.copy()
        _drop_small_components(got, value, eight, below, holes_only, 0, h, 0, w, row_span, outside,
                               np.empty((n, 3), np.int32), np.empty(n, np.int32), np.empty(n, np.int32),
                               np.empty(n, np.uint8))
        np.testing.assert_array_equal(got, expected)


def test_blobs_and_holes_by_size_with_the_border_rule():
    h, w = 60, 80
    body = np.zeros((h, w), bool)
    body[10:50, 10:40] = True
    body[20:22, 20:23] = False  # a 6 px hole: filled
    body[30:34, 20:24] = False  # a 16 px hole: kept (bigger than the limit)
    body[40:50, 10:12] = False  # a notch at the body's edge, open to the outside: kept
    body[5:7, 60:63] = True  # a 6 px blob: dropped
    body[30:34, 60:64] = True  # a 16 px blob: kept
    frame = _paint(h, w, body)
    params = SegmentParams(majority=False, refine_edges=False, min_blob_px=10, max_hole_px=10)
    got = segment_frame(frame, _flat_model(h, w), params=params).astype(bool)
    expected = body.copy()
    expected[20:22, 20:23] = True
    expected[5:7, 60:63] = False
    np.testing.assert_array_equal(got, expected)
    kept = segment_frame(frame, _flat_model(h, w), params=SegmentParams(majority=False, refine_edges=False,
                                                                        min_blob_px=0, max_hole_px=0))
    np.testing.assert_array_equal(kept.astype(bool), body)


def _disc_scene(h=80, w=96, centre=(40.4, 47.7), radius=17.3, supersample=16, seed=0):
    """A disc of colour F over background B, pixels blended by their exact coverage (supersampled): the
    partial-coverage outline a camera shows. Truth: pixel centres inside the disc."""
    f, b = np.array([40.0, 60.0, 200.0]), np.array([120.0, 130.0, 140.0])
    offsets = (np.arange(supersample) + 0.5) / supersample - 0.5
    rows, cols = np.mgrid[0:h, 0:w].astype(np.float64)
    cover = np.zeros((h, w))
    for dy in offsets:
        for dx in offsets:
            cover += (rows + dy - centre[0]) ** 2 + (cols + dx - centre[1]) ** 2 < radius**2
    cover /= supersample**2
    rng = np.random.default_rng(seed)
    frame = cover[..., None] * f + (1 - cover[..., None]) * b + rng.normal(0, 1.0, (h, w, 3))
    truth = (rows - centre[0]) ** 2 + (cols - centre[1]) ** 2 < radius**2
    backgrounds = [np.clip(np.round(b + rng.normal(0, 1.0, (h, w, 3))), 0, 255).astype(np.uint8) for _ in range(30)]
    return np.clip(np.round(frame), 0, 255).astype(np.uint8), truth, backgrounds, math.pi * radius**2


def test_outline_refinement_puts_the_edge_where_pixels_are_half_covered():
    frame, truth, backgrounds, area = _disc_scene()
    model = background_from_frames(backgrounds, camera="cam_d")
    raw = segment_frame(frame, model, params=SegmentParams(refine_edges=False)).astype(bool)
    refined = segment_frame(frame, model, params=SegmentParams()).astype(bool)
    perimeter = 2 * math.pi * 17.3
    # the classification sees any visible coverage, so its disc is too big, by a third of a pixel all round
    assert raw.sum() - area > 0.2 * perimeter
    # half covered is the truth's rule (a pixel centre inside the disc): the area comes out right
    assert abs(int(refined.sum()) - area) < 0.05 * perimeter

    def iou(m):
        return (m & truth).sum() / (m | truth).sum()

    assert iou(refined) > 0.99 > 0.97 > iou(raw)


def reference_refine(frame, mean, mask, p: SegmentParams, reach=2, min_sin2=0.02, min_contrast2=100.0):
    """The outline refinement over the whole image, plainly: the coverage of every outline pixel from the luma
    against the pixel 1 px inside (foreground pixels, where the luma differs by ``p.edge_luma``) or the colours
    ``reach`` px inside and outside (as the module docstring says), the 3x3 Gaussian with replicated edges, the
    threshold. Returns the mask and where the blurred coverage lies within 1e-5 of the threshold (the kernels keep
    the coverage in float32: either side is right there)."""
    luma = np.array([0.114, 0.587, 0.299])  # BT.601 weights of B, G, R
    h, w = mask.shape
    frame, mean = frame.astype(np.float64), mean.astype(np.float64)
    coverage = mask.astype(np.float64)
    padded = np.pad(mask, 1, constant_values=7)
    for r in range(h):
        for c in range(w):
            v = mask[r, c]
            # a 4-neighbour of the other value (beyond the image there is none: 7 is neither value)
            dr = int(padded[r + 2, c + 1] == 1 - v) - int(padded[r, c + 1] == 1 - v)
            dc = int(padded[r + 1, c + 2] == 1 - v) - int(padded[r + 1, c] == 1 - v)
            if dr == 0 and dc == 0:
                continue
            if v == 1:
                dr, dc = -dr, -dc
            fr, fc, br, bc = r + reach * dr, c + reach * dc, r - reach * dr, c - reach * dc
            if not (0 <= fr < h and 0 <= fc < w and 0 <= br < h and 0 <= bc < w):
                continue
            if mask[fr, fc] != 1 or mask[br, bc] != 0:
                continue
            nb = mean[br, bc] @ mean[br, bc]
            ratio = frame[br, bc] @ mean[br, bc] / nb if nb > 0 else 1.0
            b, f, i = ratio * mean[r, c], frame[fr, fc], frame[r, c]
            if p.edge_luma > 0 and v == 1 and mask[r + dr, c + dc] == 1:
                y_contrast = luma @ (frame[r + dr, c + dc] - b)
                if abs(y_contrast) >= p.edge_luma:
                    coverage[r, c] = min(1.0, max(0.0, luma @ (i - b) / y_contrast))
                    continue
            det = (f @ f) * (b @ b) - (f @ b) ** 2
            if det > min_sin2 * (f @ f) * (b @ b):
                alpha = 1.0 - ((f @ f) * (b @ i) - (f @ b) * (f @ i)) / det
            elif (f - b) @ (f - b) >= min_contrast2:
                alpha = (i - b) @ (f - b) / ((f - b) @ (f - b))
            else:
                continue
            coverage[r, c] = min(1.0, max(0.0, alpha))
    side = math.exp(-1.0 / (2.0 * p.edge_smoothing**2))
    taps = np.array([side, 1.0, side]) / (1.0 + 2.0 * side)
    blurred = np.zeros((h, w))
    for r in range(h):
        for c in range(w):
            for i, dr in enumerate((-1, 0, 1)):
                for j, dc in enumerate((-1, 0, 1)):
                    blurred[r, c] += taps[i] * taps[j] * coverage[min(max(r + dr, 0), h - 1), min(max(c + dc, 0),
                                                                                               w - 1)]
    return (blurred > p.edge_alpha).astype(np.uint8), np.abs(blurred - p.edge_alpha) < 1e-5


def _blobs(rng, h, w, n):
    """A 0/1 mask of n random discs and boxes (some cut by the image's edges) and a few loose pixels."""
    rows, cols = np.mgrid[0:h, 0:w]
    mask = np.zeros((h, w), bool)
    for _ in range(n):
        r, c = rng.uniform(-3, h + 3), rng.uniform(-3, w + 3)
        if rng.random() < 0.5:
            mask |= (rows - r) ** 2 + (cols - c) ** 2 < rng.uniform(1, 8) ** 2
        else:
            mask |= (np.abs(rows - r) < rng.uniform(0.5, 6)) & (np.abs(cols - c) < rng.uniform(0.5, 6))
    mask.flat[rng.choice(h * w, 5, replace=False)] = True
    return mask.astype(np.uint8)


@pytest.mark.parametrize("edge_luma", [20.0, 0.0])
@pytest.mark.parametrize("seed", range(4))
def test_outline_refinement_kernels_match_the_whole_image_reference(seed, edge_luma):
    # The kernels visit each row's span of nearby 1s, not the image: the result must be the whole image's.
    rng = np.random.default_rng(seed)
    h, w = (29, 41) if seed < 3 else (12, 9)
    mean = rng.uniform(20, 230, (h, w, 3)).astype(np.float32)
    mask = _blobs(rng, h, w, 1 + seed * 2)
    body = rng.uniform(0, 255, 3)
    frame = np.where(mask[..., None] == 1, body, mean) + rng.normal(0, 12, (h, w, 3))
    frame = np.clip(np.round(frame), 0, 255).astype(np.uint8)
    params = SegmentParams(majority=False, min_blob_px=0, max_hole_px=0, edge_luma=edge_luma)
    seg = Segmenter(BackgroundModel("cam_t", mean, np.full((h, w, 3), 2.0, np.float32), 30), params)
    got = seg.clean(mask.copy(), frame)
    want, undecided = reference_refine(frame, mean, mask, params)
    assert undecided.mean() < 0.01
    np.testing.assert_array_equal(got[~undecided], want[~undecided])
    assert (got != mask).any()  # the refinement moved some outline pixels
    assert (seg.clean(np.zeros((h, w), np.uint8), frame) == 0).all()


def test_row_spans_kernel_matches_numpy():
    from vhcap.stages.segment import _rows_between_kernel

    rng = np.random.default_rng(8)
    codes = rng.choice(3, (40, 37), p=[0.9, 0.03, 0.07]).astype(np.uint8)
    codes[0] = 0
    codes[1] = 2  # foreground only: no span
    codes[2, :] = 0
    codes[2, 0] = codes[2, -1] = 1  # both ends
    codes[3, :] = 0
    codes[3, 17] = 1  # one pixel
    spans = np.full((40, 2), -1, np.int32)
    _rows_between_kernel(codes, 0, 40, 0, 37, spans)
    for r, row in enumerate(codes):
        cols = np.flatnonzero(row == 1)
        assert tuple(spans[r]) == ((cols[0], cols[-1] + 1) if cols.size else (0, 0)), r
    assert tuple(spans[2]) == (0, 37) and tuple(spans[3]) == (17, 18) and tuple(spans[1]) == (0, 0)
    # within a box: its rows only, and columns counted from the image's left edge
    spans[:] = -1
    _rows_between_kernel(codes, 2, 30, 5, 20, spans)
    assert (spans[:2] == -1).all() and (spans[30:] == -1).all()
    for r in range(2, 30):
        cols = 5 + np.flatnonzero(codes[r, 5:20] == 1)
        assert tuple(spans[r]) == ((cols[0], cols[-1] + 1) if cols.size else (0, 0)), r


def test_views_segmenter_keeps_the_background_brightness_current(tiny_take):
    # Drift (a stripe of rows a frame), a folded gain and a relearned jump all change the means: the shadow test's
    # brightness of each background must follow them (OpenCV's grey and 3x3 blur of the current mean).
    take = Take(tiny_take)
    names = ["cam_0", "cam_1"]
    backgrounds = [read_video(take.background_path(n)) for n in names]
    segs = [Segmenter(background_from_frames(b, camera=n)) for b, n in zip(backgrounds, names)]
    views = ViewsSegmenter(segs, FloorViews.of([take.rig[n] for n in names]))
    videos = [read_video(take.video_path(n)) for n in names]
    out = np.empty((2, *videos[0].shape[1:3]), np.uint8)
    for i, gain in enumerate([1.0] * 5 + [1.07] * 5 + [1.5] * 5):
        frames = [np.clip(v[i % len(v)] * gain + 0.5, 0, 255).astype(np.uint8) for v in videos]
        views.segment(frames, out=out)
    assert sum(s.relearned for s in segs) >= 1
    test = views.shadow_test
    for c, seg in enumerate(segs):
        assert not np.array_equal(seg.mean, seg.model.mean)
        lum = cv2.cvtColor(seg.mean, cv2.COLOR_BGR2GRAY)
        np.testing.assert_allclose(test.lum_means[c], lum, rtol=1e-6)
        np.testing.assert_allclose(test.box_means[c], np.maximum(cv2.blur(lum, (3, 3)), np.float32(_BLACK)),
                                   rtol=1e-6)


def test_segment_allocates_nothing_per_frame_with_an_output(tiny_take):
    take = Take(tiny_take)
    seg = Segmenter(background_from_video(take.background_path("cam_0"), camera="cam_0"))
    frames = read_video(take.video_path("cam_0"))
    out = np.empty(frames.shape[1:3], np.uint8)
    labels = np.empty_like(out)
    seg.segment(frames[0], out=out, labels=labels)  # warm up
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        tracemalloc.reset_peak()
        for frame in frames:
            seg.segment(frame, out=out, labels=labels)
        peak = tracemalloc.get_traced_memory()[1] - before
    finally:
        tracemalloc.stop()
    assert peak < out.size // 2, f"{peak} bytes allocated while segmenting (a mask is {out.size})"


# --- takes, figures, errors --------------------------------------------------------------------------------------------

def test_segment_take_on_the_tiny_take(tiny_take):
    take = Take(tiny_take)
    truth = take.truth
    tally = SilhouetteTally.empty()
    indices = []
    for index, masks in segment_take(take):
        assert masks.shape == (4, 120, 160) and masks.dtype == np.uint8
        assert set(np.unique(masks)) <= {0, 1}
        indices.append(index)
        tally.add(masks, truth.silhouettes(index), truth.shadows(index))
    assert indices == list(range(truth.n_frames))
    rows = {r.name: r.value for r in tally.rows()}
    # 160x120: a person ~50 px tall, so plain IoU is dominated by the outline; the band figures are not
    assert rows["silhouette_band_iou_median"] > 0.98
    assert rows["silhouette_band_iou_p5"] > 0.95
    assert rows["shadow_as_background"] > 0.98
    assert rows["silhouette_iou_median"] > 0.8


def test_segment_take_picks_cameras_in_rig_order(tiny_take):
    take = Take(tiny_take)
    # one camera's masks do not depend on the others' with the paper's shadow test (with the views' they do: the
    # other cameras vote)
    paper = SegmentParams(shadows="paper")
    full = next(iter(segment_take(take, params=paper)))[1]
    index, some = next(iter(segment_take(take, cameras=["cam_3", "cam_1"], params=paper)))
    assert index == 0
    np.testing.assert_array_equal(some, full[[1, 3]])
    views = next(iter(segment_take(take, cameras=["cam_3", "cam_1"])))[1]
    assert views.shape == some.shape
    with pytest.raises(SegmentError, match="no camera 'cam_9' in the rig"):
        next(iter(segment_take(take, cameras=["cam_9"])))


def test_tally_one_pixel_shift_costs_plain_iou_but_not_band_iou():
    true = np.zeros((1, 20, 20), bool)
    true[0, 5:15, 5:15] = True
    shifted = np.roll(true, 1, axis=2).astype(np.uint8)
    shadow = np.zeros_like(true)
    shadow[0, 15:18, 5:15] = True  # rows 15..17: 15 is in the band, 16 and 17 are not
    tally = SilhouetteTally.empty()
    tally.add(shifted, true, shadow)
    rows = {r.name: r.value for r in tally.rows()}
    assert rows["silhouette_iou_median"] == pytest.approx(90 / 110)
    assert rows["silhouette_band_iou_median"] == 1.0
    assert rows["shadow_as_background"] == 1.0
    tally.add(np.ones((1, 20, 20), np.uint8), true, shadow)  # everything foreground: the shadow is lost
    assert {r.name: r.value for r in tally.rows()}["shadow_as_background"] == 0.5


def test_frames_that_do_not_fit_the_model():
    model, frame = random_scene(0)
    seg = Segmenter(model)
    with pytest.raises(BackgroundError, match=r"camera 'cam_t': frame is 52x37, the background model is 53x37"):
        seg.segment(frame[:, :52])
    with pytest.raises(BackgroundError, match=r"camera 'cam_t'.*1 channels"):
        seg.segment(frame[..., 0])
    with pytest.raises(BackgroundError, match=r"camera 'cam_t': frame dtype is float64"):
        seg.segment(frame.astype(np.float64))
    with pytest.raises(SegmentError, match=r"camera 'cam_t': out must be a C-contiguous \(37, 53\) uint8"):
        seg.segment(frame, out=np.empty((37, 53), np.int32))
    # a strided view of the right size is fine (copied), and gives the same answer
    wide = np.zeros((37, 106, 3), np.uint8)
    wide[:, ::2] = frame
    np.testing.assert_array_equal(seg.classify(wide[:, ::2], update=False), seg.classify(frame, update=False))


def test_parameter_checks_name_the_field(tmp_path):
    with pytest.raises(SegmentError, match="tau_lower = 0"):
        SegmentParams(tau_lower=0)
    with pytest.raises(SegmentError, match="tau_hue_deg = 95"):
        SegmentParams(tau_hue_deg=95)
    with pytest.raises(SegmentError, match="sigma_floor"):
        SegmentParams(sigma_floor=0.0)
    with pytest.raises(SegmentError, match="tau_lower \\* sigma_floor must exceed 0.5"):
        SegmentParams(tau_lower=0.2, sigma_floor=2.0)
    with pytest.raises(SegmentError, match="unknown key\\(s\\) tau_middle"):
        SegmentParams.from_dict({"tau_middle": 3})
    toml = tmp_path / "studio.toml"
    toml.write_text('[segment]\ntau_lower = 4.5\nshadow_brightness = [0.2, 1.0]\nmajority = false\n')
    params = load_params(toml)
    assert (params.tau_lower, params.shadow_brightness, params.majority) == (4.5, (0.2, 1.0), False)
    assert params.tau_upper == SegmentParams().tau_upper
    toml.write_text('[segment]\nshadow_brightness = "none"\n')
    assert load_params(toml).shadow_brightness is None
    toml.write_text('[segment]\ntau_lower = [1\n')
    with pytest.raises(SegmentError, match="studio.toml: not valid TOML"):
        load_params(toml)


def test_a_lamp_switched_on_is_relearned_not_taken_as_the_person(tiny_take):
    # The empty studio; at frame 20 the light jumps by 40 % (a lamp switched on). The frame must not become
    # foreground: the jump is measured on the previous frame's background and the model relearned once.
    jump = np.where(np.arange(40) < 20, 1.0, 1.4)
    seg, followed = _empty_studio_under(tiny_take, jump, SegmentParams())
    assert seg.relearned == 1
    assert followed.max() < 0.01
    # without following the gain the whole frame turns foreground after the jump (what the relearning is for)
    _, blind = _empty_studio_under(tiny_take, jump, SegmentParams(follow_gain=False))
    assert blind[25:].min() > 0.5


def test_gain_samples_kernel_matches_numpy():
    from vhcap.stages.segment import _gain_samples_kernel

    rng = np.random.default_rng(3)
    h, w = 31, 43
    frame = rng.integers(0, 256, (h, w, 3)).astype(np.uint8)
    mean = rng.uniform(0, 255, (h, w, 3)).astype(np.float32)
    codes = rng.integers(0, 3, (h, w)).astype(np.uint8)
    pixels = rng.choice(h * w, 200, replace=False).astype(np.int64)
    ratios = np.full((3, len(pixels)), np.nan, np.float32)
    counts = _gain_samples_kernel(frame, mean, codes.reshape(-1)[pixels], pixels, ratios)
    for c in range(3):
        keep = pixels[(codes.reshape(-1)[pixels] == 0) & (mean.reshape(-1, 3)[pixels, c] > 16)]
        expected = frame.reshape(-1, 3)[keep, c] / mean.reshape(-1, 3)[keep, c]
        assert counts[c] == len(keep)
        # float32 division in both: equal to rounding of one operation
        np.testing.assert_allclose(ratios[c, : counts[c]], expected, rtol=1e-6)


def test_the_gain_of_a_jittering_camera_is_followed(tiny_take):
    # per-frame exposure jitter of 3 % (more than a webcam's): the measured gain follows it to within 1 %
    jitter = 1.0 + 0.03 * np.random.default_rng(0).standard_normal(30)
    errors = []

    def measured(i, seg):
        if i > 0:  # the gain against the (possibly relearned) background, times that background's own change
            errors.append(abs(seg.gain.mean() * seg.mean.mean() / seg.model.mean.mean() - jitter[i]))

    _, fractions = _empty_studio_under(tiny_take, jitter, each=measured)
    assert fractions.max() < 0.01
    assert np.median(errors) < 0.01


def test_gain_kernel_is_the_median_of_the_samples():
    from vhcap.stages.segment import _GAIN_BINS, _GAIN_BINS_PER_UNIT, _gain_kernel

    rng = np.random.default_rng(4)
    h, w = 31, 43
    mean = rng.uniform(20, 255, (h, w, 3)).astype(np.float32)
    frame = np.clip(mean * rng.normal(1.05, 0.02, (h, w, 3)), 0, 255).astype(np.uint8)
    codes = (rng.random((h, w)) < 0.2).astype(np.uint8)
    pixels = np.arange(0, h * w, 3, dtype=np.int64)
    ratios = np.empty((3, len(pixels)), np.float32)
    gain = np.zeros(3)
    histogram = np.zeros(_GAIN_BINS, np.int64)
    assert _gain_kernel(frame, mean, codes.reshape(-1)[pixels], pixels, ratios, 50, histogram, gain)
    for c in range(3):
        keep = pixels[codes.reshape(-1)[pixels] == 0]
        values = np.sort(frame.reshape(-1, 3)[keep, c] / mean.reshape(-1, 3)[keep, c])
        # the sample of rank n // 2, to within the histogram's bin (plus float32 rounding of the ratios)
        assert abs(gain[c] - values[len(values) // 2]) <= 0.5 / _GAIN_BINS_PER_UNIT + 1e-6
    assert not _gain_kernel(frame, mean, np.ones(len(pixels), np.uint8), pixels, ratios, 50, histogram, gain)
