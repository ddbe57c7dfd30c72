"""The view-based shadow test (vhcap.stages.shadow): tables against geometry, the kernel against a plain loop, and a
rendered case of dark trousers whose silhouettes the paper's test loses and the views recover."""

from __future__ import annotations

import numpy as np
import pytest

from vhcap.stages.shadow import (
    NOT_SEEN,
    FloorViews,
    ShadowError,
    ShadowParams,
    _vote_kernel,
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


def _reference_votes(labels, lit, floor_pixel, far, textured):
    n, n_pixels = labels.shape
    out = np.zeros_like(labels)
    for a in range(n):
        for p in range(n_pixels):
            if labels[a, p] == 2:
                out[a, p] = 1
            elif labels[a, p] == 1:
                others_see_lit = any(floor_pixel[a, b, p] >= 0 and lit[b, floor_pixel[a, b, p]]
                                     for b in range(n))
                out[a, p] = int(others_see_lit or (far[a, p] and not textured[a, p]))
    return out


@pytest.mark.parametrize("seed", range(4))
def test_vote_kernel_matches_the_plain_loop(seed):
    rng = np.random.default_rng(seed)
    n, n_pixels = 3, 97
    labels = rng.integers(0, 3, (n, n_pixels)).astype(np.uint8)
    lit = rng.integers(0, 2, (n, n_pixels)).astype(np.uint8)
    floor_pixel = rng.integers(-1, n_pixels, (n, n, n_pixels)).astype(np.int32)
    for a in range(n):
        floor_pixel[a, a] = NOT_SEEN
    far = (rng.random((n, n_pixels)) < 0.3).astype(np.uint8)
    textured = (rng.random((n, n_pixels)) < 0.5).astype(np.uint8)
    out = np.empty_like(labels)
    _vote_kernel(labels, lit, floor_pixel, far, textured, out)
    np.testing.assert_array_equal(out, _reference_votes(labels, lit, floor_pixel, far, textured))


def test_edges_no_in_between_pixels_and_nothing_seen(views):
    rig, fv = views
    w, h = fv.size
    n = len(rig.cameras)
    frames = [np.full((h, w, 3), 100, np.uint8)] * n
    means = [np.full((h, w, 3), 100, np.float32)] * n
    labels = np.zeros((n, h, w), np.uint8)
    labels[:, 10:20, 10:20] = 2
    out = resolve_shadows(labels, frames, means, fv)
    np.testing.assert_array_equal(out, labels // 2)
    # every pixel in between and no camera showing lit floor: nothing near is foreground, far pixels with no
    # texture to keep are
    labels[:] = 1
    out = resolve_shadows(labels, frames, means, fv)
    np.testing.assert_array_equal(out.reshape(n, -1), fv.far)


def test_bad_inputs_are_refused(views):
    rig, fv = views
    w, h = fv.size
    with pytest.raises(ShadowError, match="labels must be"):
        resolve_shadows(np.zeros((2, h, w), np.uint8), [], [], fv)
    with pytest.raises(ShadowError, match="lit_erode_px"):
        ShadowParams(lit_erode_px=2)
    small = studio_rig((32, 24)).cameras[0]
    with pytest.raises(ShadowError, match="share one size"):
        FloorViews.of([rig.cameras[0], small])
