"""The view-based shadow test (vhcap.stages.shadow): tables against geometry, the kernel against a plain loop, and a
rendered case of dark trousers whose silhouettes the paper's test loses and the views recover."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vhcap.stages.shadow import (
    NOT_SEEN,
    FloorViews,
    ShadowError,
    ShadowParams,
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


def _reference_votes(labels, lit, floor_pixel, far, wide, frames, means, p: ShadowParams):
    """The vote of every pixel, and where a float comparison lies within 1e-9 of its threshold (either is right).
    The brightness ratios are brightness_planes' (OpenCV's box filters; tested on their own below)."""
    n, h, w = labels.shape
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


@pytest.mark.parametrize("seed", range(4))
def test_vote_kernel_matches_the_plain_loop(seed):
    rng = np.random.default_rng(seed)
    n, h, w = 3, 9, 11
    p = ShadowParams(texture_window=3, texture_min_var=50.0, ratio_tolerance=0.15)
    labels = rng.integers(0, 3, (n, h, w)).astype(np.uint8)
    lit = (rng.random((n, h, w)) < 0.2).astype(np.uint8)
    floor_pixel = rng.integers(-1, h * w, (n, n, h * w)).astype(np.int32)
    for a in range(n):
        floor_pixel[a, a] = NOT_SEEN
    far = (rng.random((n, h * w)) < 0.5).astype(np.uint8)
    wide = (rng.random((n, n, h * w)) < 0.7).astype(np.uint8)
    means = rng.uniform(40, 200, (n, h, w, 3)).astype(np.float32)
    # frames: the background darkened by a smooth factor (shadow-like) plus noise, so that all rules fire
    frames = np.clip(means * rng.uniform(0.3, 1.1, (n, h, w, 1)) + rng.normal(0, 15, (n, h, w, 3)), 0, 255)
    frames = frames.astype(np.uint8)
    out = np.empty((n, h * w), np.uint8)
    luminance, ratios = brightness_planes(frames, means)
    _vote_kernel(labels.reshape(n, -1), lit.reshape(n, -1), floor_pixel, far, wide, ratios.reshape(n, -1),
                 luminance[0].reshape(n, -1), luminance[1].reshape(n, -1), w, p.ratio_tolerance, True,
                 p.near_tolerance, p.texture_window // 2, p.texture_min_ncc, p.texture_min_var, out)
    expected, undecided = _reference_votes(labels, lit, floor_pixel, far, wide, frames, means, p)
    assert undecided.mean() < 0.01
    np.testing.assert_array_equal(out[~undecided], expected[~undecided])
    # the case exercises every rule: some in-between pixels end as shadow, some as body, near and far
    between = labels.reshape(n, -1) == 1
    for where in (far == 1, far == 0):
        assert 0 < expected[between & where].mean() < 1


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
    lum_f, lum_b = (plane.reshape(-1) for plane in _brightness(frame, mean))
    for r in range(half, h - half):
        for c in range(half, w - half):
            at = _keeps_texture_at(lum_f, lum_b, r * w + c, w, half, p.texture_min_ncc, p.texture_min_var)
            assert at == bool(whole[r, c]), (r, c)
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
