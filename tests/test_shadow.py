"""The view-based shadow test (vhcap.stages.shadow): tables against geometry, the kernel against a plain loop, and a
rendered case of dark trousers whose silhouettes the paper's test loses and the views recover."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vhcap.stages.shadow import (
    _BLACK,
    NOT_SEEN,
    FloorViews,
    ShadowError,
    ShadowParams,
    ShadowTest,
    _box_mean_kernel,
    _ratios_kernel,
    _span_box,
    _vote_kernel,
    brightness_planes,
    resolve_shadows,
)
from vhcap.synth.studio import studio_rig


@pytest.fixture(scope="module")
def views():
    rig = studio_rig((64, 48))
    return rig, FloorViews.of(rig.cameras)


def test_tables_send_each_floor_point_to_where_the_other_camera_sees_it(views):
    rig, fv = views
    w, h = fv.size
    rng = np.random.default_rng(1)
    floor_in_world = np.column_stack([rng.uniform(-1.5, 1.5, 200), rng.uniform(-1.5, 1.5, 200), np.zeros(200)])
    for a, cam_a in enumerate(rig.cameras):
        uv_a = np.round(cam_a.project(floor_in_world))
        ok = (uv_a[:, 0] >= 0) & (uv_a[:, 0] < w) & (uv_a[:, 1] >= 0) & (uv_a[:, 1] < h)
        pixels_a = (uv_a[ok, 1] * w + uv_a[ok, 0]).astype(int)
        # the floor point behind each of camera a's pixel centres, found independently of the tables
        rays = cam_a.rays(uv_a[ok])
        centre = cam_a.centre_in_world
        behind = centre + (-centre[2] / rays[:, 2])[:, None] * rays
        for b, cam_b in enumerate(rig.cameras):
            q = fv.floor_pixel[a, b, pixels_a]
            if b == a:
                assert (q == NOT_SEEN).all()
                continue
            assert (q >= 0).mean() > 0.9  # the studio's cameras all see the middle of the floor
            uv_b = cam_b.project(behind[q >= 0])
            # nearest pixel: within half a pixel on each axis (plus rounding of the float maths)
            assert np.abs(q[q >= 0] % w - uv_b[:, 0]).max() <= 0.5 + 1e-6
            assert np.abs(q[q >= 0] // w - uv_b[:, 1]).max() <= 0.5 + 1e-6


def test_a_ray_that_meets_no_floor_within_reach_is_far(views):
    rig, fv = views
    w, h = fv.size
    # the top row of a front camera looks at the far wall above the floor
    assert fv.far[0, :w].all()
    # the pixel of the floor's centre is near in every camera; the image centre (aimed at the body's middle, 0.9 m
    # up) reaches the floor beyond the room in the front cameras
    for a, cam in enumerate(rig.cameras):
        u, v = np.round(cam.project(np.zeros((1, 3)))[0]).astype(int)
        assert fv.far[a, v * w + u] == 0
    assert fv.far[0, (h // 2) * w + w // 2] == 1


def _brightness(frame, mean):
    """The texture test's brightness planes: OpenCV's BGR2GRAY of the frame (8-bit) and of the mean (float)."""
    return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY).astype(np.float32), cv2.cvtColor(mean, cv2.COLOR_BGR2GRAY)


def _ncc(frame, mean, r, c, half):
    """(ncc, background variance) of brightness over the window, cut at the edges."""
    h, w = frame.shape[:2]
    lum_f, lum_b = _brightness(frame, mean)
    win = (slice(max(r - half, 0), min(r + half + 1, h)), slice(max(c - half, 0), min(c + half + 1, w)))
    lf = lum_f[win].astype(np.float64).ravel()
    lb = lum_b[win].astype(np.float64).ravel()
    var_f, var_b = lf.var(), lb.var()
    cov = ((lf - lf.mean()) * (lb - lb.mean())).mean()
    return cov / np.sqrt(var_f * var_b) if var_f * var_b > 0 else 0.0, var_b


def _reference_lit(labels, half):
    """1 where a camera's labels are background over the (2 half + 1) square, the square cut at the image's edges
    (the erosion of the background with replicated edges)."""
    n, h, w = labels.shape
    lit = np.zeros((n, h, w), np.uint8)
    for b in range(n):
        for r in range(h):
            for c in range(w):
                window = labels[b, max(r - half, 0): r + half + 1, max(c - half, 0): c + half + 1]
                lit[b, r, c] = (window == 0).all()
    return lit


def _reference_votes(labels, floor_pixel, far, wide, frames, means, p: ShadowParams):
    """The vote of every pixel, and where a float comparison lies within 1e-9 of its threshold (either is right).
    The brightness ratios are brightness_planes' (OpenCV's box filters; tested on their own below)."""
    n, h, w = labels.shape
    lit = _reference_lit(labels, p.lit_erode_px // 2)
    ratio = brightness_planes(frames, means)[1].reshape(n, -1)
    out = np.zeros((n, h * w), np.uint8)
    undecided = np.zeros((n, h * w), bool)
    for a in range(n):
        for q_a in range(h * w):
            code = labels[a].ravel()[q_a]
            if code != 1:
                out[a, q_a] = code == 2
                continue
            r, c = divmod(q_a, w)
            seen = [(b, floor_pixel[a, b, q_a]) for b in range(n) if floor_pixel[a, b, q_a] >= 0]
            if any(lit[b].ravel()[q] for b, q in seen):
                out[a, q_a] = 1
                continue
            wide_between = [(b, q) for b, q in seen if wide[a, b, q_a] and labels[b].ravel()[q] == 1]
            diffs = [abs(float(ratio[b, q]) - float(ratio[a, q_a])) for b, q in wide_between]
            if not far[a, q_a]:
                if p.near_tolerance > 0:
                    agree = sum(d <= p.near_tolerance for d in diffs)
                    out[a, q_a] = (len(diffs) - agree) > agree
                    undecided[a, q_a] = any(abs(d - p.near_tolerance) < 1e-9 for d in diffs)
                continue
            ncc, var_b = _ncc(frames[a], means[a], r, c, p.texture_window // 2)
            textured = var_b >= p.texture_min_var and ncc > p.texture_min_ncc
            undecided[a, q_a] = abs(ncc - p.texture_min_ncc) < 1e-9 or abs(var_b - p.texture_min_var) < 1e-9
            if textured:
                continue
            out[a, q_a] = not any(d <= p.ratio_tolerance for d in diffs)
            undecided[a, q_a] |= any(abs(d - p.ratio_tolerance) < 1e-9 for d in diffs)
    return out, undecided


def _spans_of(codes, value=1):
    """(H, 2) int32: each row's columns (first, last + 1) of ``value``, (0, 0) if none."""
    spans = np.zeros((codes.shape[0], 2), np.int32)
    for r, row in enumerate(codes):
        cols = np.flatnonzero(row == value)
        if cols.size:
            spans[r] = cols[0], cols[-1] + 1
    return spans


def _random_vote_case(seed, n=3, h=9, w=11):
    rng = np.random.default_rng(seed)
    # mostly background, so that the erosion leaves some lit floor to see
    labels = rng.choice(3, (n, h, w), p=[0.6, 0.3, 0.1]).astype(np.uint8)
    floor_pixel = rng.integers(-1, h * w, (n, n, h * w)).astype(np.int32)
    for a in range(n):
        floor_pixel[a, a] = NOT_SEEN
    far = (rng.random((n, h * w)) < 0.5).astype(np.uint8)
    wide = (rng.random((n, n, h * w)) < 0.7).astype(np.uint8)
    means = rng.uniform(40, 200, (n, h, w, 3)).astype(np.float32)
    # frames: the background darkened by a smooth factor (shadow-like) plus noise, so that all rules fire
    frames = np.clip(means * rng.uniform(0.3, 1.1, (n, h, w, 1)) + rng.normal(0, 15, (n, h, w, 3)), 0, 255)
    return labels, floor_pixel, far, wide, means, frames.astype(np.uint8)


@pytest.mark.parametrize("seed", range(4))
def test_vote_kernel_matches_the_plain_loop(seed):
    n, h, w = 3, 9, 11
    labels, floor_pixel, far, wide, means, frames = _random_vote_case(seed, n, h, w)
    p = ShadowParams(texture_window=3, texture_min_var=50.0, ratio_tolerance=0.15, lit_erode_px=(1, 3)[seed % 2])
    _, ratios = brightness_planes(frames, means)
    expected, undecided = _reference_votes(labels, floor_pixel, far, wide, frames, means, p)
    assert undecided.mean() < 0.01
    whole_rows = np.array([[0, w]] * h, np.int32)
    for spans in ("whole rows", "spans of the in-between pixels"):
        out = np.full((n, h * w), 7, np.uint8)  # the kernel writes the in-between pixels only
        for a in range(n):
            grey = cv2.cvtColor(frames[a], cv2.COLOR_BGR2GRAY)
            lum_mean = cv2.cvtColor(means[a], cv2.COLOR_BGR2GRAY).reshape(-1)
            row_span = whole_rows if spans == "whole rows" else _spans_of(labels[a])
            _vote_kernel(a, labels.reshape(n, -1), floor_pixel, far, wide, ratios.reshape(n, -1), grey, 0, 0,
                         lum_mean, row_span, p.lit_erode_px // 2, p.ratio_tolerance, True, p.near_tolerance,
                         p.texture_window // 2, p.texture_min_ncc, p.texture_min_var, out[a])
        between = labels.reshape(n, -1) == 1
        np.testing.assert_array_equal(out[between & ~undecided], expected[between & ~undecided])
        assert (out[~between] == 7).all()
    # the whole test as the public function runs it (the frame's brightness from OpenCV into its buffers)
    tables = FloorViews(names=("a", "b", "c"), size=(w, h), floor_pixel=floor_pixel, far=far, wide=wide)
    got = resolve_shadows(labels, frames, means, tables, p).reshape(n, -1)
    np.testing.assert_array_equal(got[~undecided], expected[~undecided])
    # the case exercises every rule: some in-between pixels end as shadow, some as body, near and far, and lit floor
    for where in (far == 1, far == 0):
        assert 0 < expected[between & where].mean() < 1
    assert _reference_lit(labels, p.lit_erode_px // 2).any()


@pytest.mark.parametrize("seed", range(3))
def test_ratios_kernel_is_brightness_planes_at_the_in_between_pixels(seed):
    # The same arithmetic as OpenCV's blur (a float64 sum, exact for these values, times 1/9) and divide, from the
    # frame's grey over the box around the spans: equal to float32 rounding (1e-6), edges (reflected) included.
    rng = np.random.default_rng(seed)
    h, w = 13, 17
    means = rng.uniform(0, 220, (1, h, w, 3)).astype(np.float32)
    means[0, :2, :3] = 0  # a black background: the floor of _BLACK
    frames = rng.integers(0, 256, (1, h, w, 3)).astype(np.uint8)
    codes = rng.choice(3, (h, w), p=[0.5, 0.3, 0.2]).astype(np.uint8)
    if seed == 1:
        codes[:, :] = 0
        codes[4:7, 5:9] = 1  # in-between pixels away from the edges: the box is smaller than the image
    _, want = brightness_planes(frames, means)
    lum_mean = cv2.cvtColor(means[0], cv2.COLOR_BGR2GRAY)
    box_mean = np.empty((h, w), np.float32)
    _box_mean_kernel(lum_mean, np.ones(h, np.uint8), box_mean, np.empty(w))
    spans = _spans_of(codes)
    box = np.zeros(4, np.int64)
    assert _span_box(spans, 1, w, box)
    y0, y1, x0, x1 = box
    if seed == 1:
        assert (y0, y1, x0, x1) == (3, 8, 4, 10)
    grey = np.ascontiguousarray(cv2.cvtColor(frames[0], cv2.COLOR_BGR2GRAY)[y0:y1, x0:x1])
    ratios = np.full(h * w, -1.0, np.float32)
    _ratios_kernel(grey, y0, x0, box_mean, codes, spans, ratios)
    between = codes.reshape(-1) == 1
    np.testing.assert_allclose(ratios[between], want[0].reshape(-1)[between], rtol=1e-6)
    assert (ratios[~between] == -1).all()
    assert not _span_box(np.zeros((h, 2), np.int32), 1, w, box)


def test_background_brightness_follows_the_rows_that_changed():
    # OpenCV's blur of the mean's grey, floored at _BLACK, kept up to date row by row: after a change of a few rows
    # (the drift's stripes), updating the rows within one of them gives the whole image's blur again.
    rng = np.random.default_rng(4)
    h, w = 20, 16
    lum = rng.uniform(0, 200, (h, w)).astype(np.float32)
    lum[5:7, 3:6] = 0

    def whole(lum):
        return np.maximum(cv2.blur(lum, (3, 3)), np.float32(_BLACK))

    box = np.full((h, w), -1.0, np.float32)
    rows = np.ones(h, np.uint8)
    _box_mean_kernel(lum, rows, box, np.empty(w))
    np.testing.assert_allclose(box, whole(lum), rtol=1e-6)
    for changed in ([0], [h - 1], [3, 11], list(range(2, h, 6))):
        lum[changed] = rng.uniform(0, 200, (len(changed), w))
        rows = np.zeros(h, np.uint8)
        rows[changed] = 1
        _box_mean_kernel(lum, rows, box, np.empty(w))
        np.testing.assert_allclose(box, whole(lum), rtol=1e-6)


def test_shadow_test_keeps_the_backgrounds_and_equals_resolve_shadows(views):
    # A stream through one ShadowTest (backgrounds changed on some rows between frames, tight spans) decides like
    # resolve_shadows on each frame's whole images.
    rig, fv = views
    w, h = fv.size
    n = len(rig.cameras)
    rng = np.random.default_rng(6)
    means = rng.uniform(40, 200, (n, h, w, 3)).astype(np.float32)
    test = ShadowTest(fv)
    for c in range(n):
        test.background_changed(c, means[c], np.ones(h, np.uint8))
    for step in range(3):
        rows = np.zeros(h, np.uint8)
        rows[step::5] = 1
        means[:, step::5] *= np.float32(0.9)
        for c in range(n):
            flags = rows.copy()
            test.background_changed(c, means[c], flags)
            assert not flags.any()
        labels = rng.choice(3, (n, h, w), p=[0.7, 0.2, 0.1]).astype(np.uint8)
        labels[:, :, : w // 3] = 0  # spans narrower than the rows
        frames = np.clip(means * rng.uniform(0.3, 1.1, (n, h, w, 1)) + rng.normal(0, 10, (n, h, w, 3)), 0, 255)
        frames = frames.astype(np.uint8)
        want = resolve_shadows(labels, frames, means, fv)
        out = labels >> 1
        test.resolve(labels, list(frames), [_spans_of(labels[c]) for c in range(n)], out)
        np.testing.assert_array_equal(out, want)
        assert 0 < want[labels == 1].mean() < 1
        for c in range(n):
            np.testing.assert_allclose(test.lum_means[c], cv2.cvtColor(means[c], cv2.COLOR_BGR2GRAY), rtol=1e-6)


def test_brightness_ratio_is_the_darkening_of_a_shadow():
    # a shadow darkens the background by one factor: the ratio plane is that factor (to 8-bit rounding)
    rng = np.random.default_rng(2)
    means = rng.uniform(40, 220, (2, 12, 16, 3)).astype(np.float32)
    frames = np.clip(means * np.array([0.4, 0.8])[:, None, None, None] + 0.5, 0, 255).astype(np.uint8)
    luminance, ratios = brightness_planes(frames, means)
    np.testing.assert_allclose(luminance[1], (means * [0.114, 0.587, 0.299]).sum(-1), rtol=1e-3)
    # the frame's brightness is rounded to 8 bits, its channels were too: within 1.5 levels over at least 40
    assert np.abs(ratios[0] - 0.4).max() < 1.5 / 40 and np.abs(ratios[1] - 0.8).max() < 1.5 / 40
    _, dark = brightness_planes(frames, np.zeros_like(means))
    assert np.isfinite(dark).all() and (dark > 1e3).all()  # a black background: a huge ratio, no division by zero


def test_kernel_texture_test_is_the_whole_image_one_away_from_edges():
    from vhcap.stages.shadow import _keeps_texture_at, keeps_texture

    rng = np.random.default_rng(7)
    h, w = 20, 24
    mean = rng.uniform(30, 220, (h, w, 3)).astype(np.float32)
    frame = np.clip(mean * 0.5 + rng.normal(0, 8, (h, w, 3)), 0, 255).astype(np.uint8)
    frame[:, w // 2:] = 90  # cloth: flat, no texture kept
    p = ShadowParams()
    whole = keeps_texture(frame, mean, p)
    half = p.texture_window // 2
    grey = cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    lum_b = _brightness(frame, mean)[1].reshape(-1)
    for r in range(half, h - half):
        for c in range(half, w - half):
            at = _keeps_texture_at(grey, 0, 0, lum_b, r, c, w, h, half, p.texture_min_ncc, p.texture_min_var)
            assert at == bool(whole[r, c]), (r, c)
            # the frame's grey over a box that holds the window only: the same decision
            y0, x0 = r - half, c - half
            box = np.ascontiguousarray(grey[y0: r + half + 1, x0: c + half + 1])
            assert _keeps_texture_at(box, y0, x0, lum_b, r, c, w, h, half, p.texture_min_ncc,
                                     p.texture_min_var) == at
    assert whole[half:-half, half: w // 2 - half].all() and not whole[:, w // 2 + half:].any()


def test_edges_no_in_between_pixels_and_nothing_seen(views):
    rig, fv = views
    w, h = fv.size
    n = len(rig.cameras)
    frames = np.full((n, h, w, 3), 100, np.uint8)
    means = np.full((n, h, w, 3), 100, np.float32)
    labels = np.zeros((n, h, w), np.uint8)
    labels[:, 10:20, 10:20] = 2
    out = resolve_shadows(labels, frames, means, fv)
    np.testing.assert_array_equal(out, labels // 2)
    # every pixel in between, darkened alike everywhere, no camera showing lit floor: every pixel is shadow, except
    # far ones (no texture to keep here) that no wide-angle view sees
    labels[:] = 1
    out = resolve_shadows(labels, frames, means, fv)
    confirmable = ((fv.floor_pixel >= 0) & (fv.wide > 0)).any(axis=1)
    np.testing.assert_array_equal(out.reshape(n, -1), fv.far & ~confirmable)
    assert (fv.far & ~confirmable).any() and (fv.far & confirmable).any()


def test_bad_inputs_are_refused(views):
    rig, fv = views
    w, h = fv.size
    with pytest.raises(ShadowError, match="labels must be"):
        resolve_shadows(np.zeros((2, h, w), np.uint8), np.zeros((2, h, w, 3), np.uint8),
                        np.zeros((2, h, w, 3), np.float32), fv)
    with pytest.raises(ShadowError, match="lit_erode_px"):
        ShadowParams(lit_erode_px=2)
    small = studio_rig((32, 24)).cameras[0]
    with pytest.raises(ShadowError, match="share one size"):
        FloorViews.of([rig.cameras[0], small])


def test_hull_refiner_kernels_match_plain_loops():
    from vhcap.stages.shadow import _add_kernel, _seen_kernel

    rng = np.random.default_rng(5)
    n_voxels, n_pixels = 500, 120
    hull = rng.random(n_voxels) < 0.3
    above = rng.random(n_voxels) < 0.7
    pixel_of_voxel = rng.integers(-1, n_pixels, n_voxels).astype(np.int32)
    seen = np.full(n_pixels, 7, np.uint8)
    _seen_kernel(hull, above, pixel_of_voxel, seen)
    expected = np.zeros(n_pixels, np.uint8)
    for v in range(n_voxels):
        if hull[v] and above[v] and pixel_of_voxel[v] >= 0:
            expected[pixel_of_voxel[v]] = 1
    np.testing.assert_array_equal(seen, expected)
    labels = rng.integers(0, 3, n_pixels).astype(np.uint8)
    mask = rng.integers(0, 2, n_pixels).astype(np.uint8)
    new = (labels == 1) & (seen == 1) & (mask == 0)
    want = mask | new
    added = _add_kernel(labels, seen, mask)
    np.testing.assert_array_equal(mask, want)
    assert added == int(new.sum())


def test_hull_refiner_puts_a_missed_leg_back_and_leaves_the_floor(views):
    # Four views of a standing cylinder (a leg, 0-0.9 m) and its "shadow" on the floor beside it. Camera 0 lost the
    # leg (in-between, left as shadow): the other three views' hull puts it back; the floor shadow stays shadow.
    from vhcap.stages.shadow import HullRefiner

    rig, _ = views
    cams = rig.cameras
    w, h = cams[0].size
    refiner = HullRefiner(cams, ShadowParams(hull_resolution=48))
    leg = np.array([[0.0, 0.0, z] for z in np.linspace(0.25, 0.9, 30)])
    shadow = np.array([[x, 0.5, 0.0] for x in np.linspace(-0.2, 0.2, 30)])
    masks = np.zeros((len(cams), h, w), np.uint8)
    labels = np.zeros_like(masks)
    for c, cam in enumerate(cams):
        for points, code in ((leg, 2), (shadow, 1)):
            uv = np.round(cam.project(points)).astype(int)
            for u, v in uv:
                labels[c, max(v - 1, 0): v + 2, max(u - 1, 0): u + 2] = code
    masks[:] = labels == 2
    labels[0][labels[0] == 2] = 1  # camera 0 saw the leg as in between, and left it as shadow
    masks[0] = 0
    added = refiner.refine(labels, masks)
    assert added > 0
    leg_uv = np.round(cams[0].project(leg)).astype(int)
    assert masks[0, leg_uv[:, 1], leg_uv[:, 0]].mean() > 0.8
    shadow_uv = np.round(cams[0].project(shadow)).astype(int)
    assert masks[0, shadow_uv[:, 1], shadow_uv[:, 0]].mean() < 0.2


def _cylinder_silhouettes(cams, radius, bottom, top, step):
    """A standing cylinder's points (N, 3) on a ``step`` lattice and its silhouettes (C, H, W) uint8 in ``cams``
    (each point's nearest pixel)."""
    points = np.mgrid[-radius:radius:step, -radius:radius:step, bottom:top:step].reshape(3, -1).T
    points = points[np.hypot(points[:, 0], points[:, 1]) <= radius]
    w, h = cams[0].size
    masks = np.zeros((len(cams), h, w), np.uint8)
    for c, cam in enumerate(cams):
        uv = np.round(cam.project(points)).astype(int)
        inside = (uv[:, 0] >= 0) & (uv[:, 0] < w) & (uv[:, 1] >= 0) & (uv[:, 1] < h)
        masks[c, uv[inside, 1], uv[inside, 0]] = 1
    return points, masks


def test_hull_refiner_erosion_takes_the_rim_beside_a_leg_and_keeps_the_leg():
    # A leg (a cylinder 6 cm in radius, 0.3-0.9 m) that every view segments 1 px too fat, as an outline is; camera 0
    # saw the leg and a 2 px ring around it as in between (the leg standing in its own shadow). The others' hull is
    # fatter than the leg and its rim covers most of the ring; eroding their silhouettes by a pixel takes most of it,
    # and the leg still comes back whole.
    from vhcap.stages.shadow import HullRefiner

    cams = studio_rig((320, 240)).cameras
    _, true = _cylinder_silhouettes(cams, 0.06, 0.3, 0.9, 0.004)
    around = cv2.dilate(true[0], np.ones((5, 5), np.uint8)) > 0
    leg, ring = true[0] > 0, around & (true[0] == 0)
    kept = {}
    for erode in (0, 1):
        masks = np.stack([cv2.dilate(t, np.ones((3, 3), np.uint8)) for t in true])
        labels = masks * 2
        labels[0] = around.astype(np.uint8)  # in between
        masks[0] = 0
        HullRefiner(cams, ShadowParams(hull_erode_px=erode)).refine(labels, masks)
        assert masks[0][leg].mean() > 0.95
        kept[erode] = masks[0][ring].mean()
    assert kept[0] > 0.8, kept
    assert kept[1] < 0.5 and kept[1] < kept[0] - 0.3, kept
    with pytest.raises(ShadowError, match="hull_erode_px"):
        ShadowParams(hull_erode_px=-1)


def reference_trim_seen(pixel_of_voxel, masks, missing, xs, ys, zs, centres, cos_wide):
    """Plain loops of :func:`vhcap.stages.shadow._trim_seen_kernel`."""
    n_cams, n_voxels = pixel_of_voxel.shape
    seen = np.zeros(masks.shape, np.uint8)
    points = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1).reshape(-1, 3)
    for v in range(n_voxels):
        holds = [pixel_of_voxel[c, v] < 0 or masks[c, pixel_of_voxel[c, v]] != 0 for c in range(n_cams)]
        rays = points[v] - centres
        rays /= np.linalg.norm(rays, axis=1, keepdims=True)
        for a in range(n_cams):
            if pixel_of_voxel[a, v] < 0:
                continue
            others = [c for c in range(n_cams) if c != a and holds[c]]
            if len(others) < n_cams - 1 - missing:
                continue
            wide = n_cams - 1 - missing < 2 or any(rays[b] @ rays[c] <= cos_wide for i, b in enumerate(others)
                                                     for c in others[i + 1:])
            if wide:
                seen[a, pixel_of_voxel[a, v]] = 1
    return seen


def test_trim_kernel_matches_plain_loops():
    from vhcap.stages.shadow import _trim_seen_kernel

    rng = np.random.default_rng(11)
    xs, ys, zs = np.linspace(-1, 1, 6), np.linspace(-1, 1, 5), np.linspace(0, 2, 4)
    n_voxels, n_pixels = 6 * 5 * 4, 40
    centres = rng.uniform(-4, 4, (4, 3))
    for missing in (0, 1, 2):
        pixel_of_voxel = rng.integers(-1, n_pixels, (4, n_voxels)).astype(np.int32)
        masks = (rng.random((4, n_pixels)) < 0.7).astype(np.uint8)
        seen = np.full((4, n_pixels), 9, np.uint8)
        cos_wide = float(np.cos(np.radians(20.0)))
        _trim_seen_kernel(pixel_of_voxel, masks, missing, xs, ys, zs, centres, cos_wide, seen)
        expected = reference_trim_seen(pixel_of_voxel, masks, missing, xs, ys, zs, centres, cos_wide)
        np.testing.assert_array_equal(seen, expected)
        assert 0 < expected.sum() < expected.size  # the rules decide both ways here


def test_hull_trim_takes_a_blob_off_the_hull_and_keeps_a_part_another_view_lost():
    # Four views of a standing body (a cylinder 0.15 m in radius, 0-1.7 m). Camera 2 also sees a false blob (a
    # shadow on the far wall, say) where no ray of it meets the body; camera 1 lost the body's lower half (its legs
    # taken for shadow). The trim takes camera 2's blob, keeps every view's body, and keeps camera 0's legs: the side
    # views, wide apart, still hold them.
    from vhcap.stages.shadow import HullTrim

    cams = studio_rig((160, 120)).cameras
    points, masks = _cylinder_silhouettes(cams, 0.15, 0.0, 1.7, 0.01)
    body = masks.copy()
    legs_uv = np.round(cams[1].project(points[points[:, 2] < 0.8])).astype(int)
    masks[1, legs_uv[:, 1], legs_uv[:, 0]] = 0
    masks[2, 5:20, 5:25] = 1  # far from the body's projection
    trimmed = masks.copy()
    removed = HullTrim(cams, ShadowParams()).trim(trimmed)
    assert trimmed[2, 5:20, 5:25].sum() == 0
    assert removed >= 15 * 20
    for c in range(len(cams)):
        kept = masks[c] & body[c]
        assert trimmed[c][kept > 0].mean() > 0.99, c
    with pytest.raises(ShadowError, match="at least 3 cameras"):
        HullTrim(cams[:2], ShadowParams())
    with pytest.raises(ShadowError, match="trim_min_angle_deg"):
        ShadowParams(trim_min_angle_deg=95)
