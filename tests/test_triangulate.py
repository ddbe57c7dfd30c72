"""Triangulation against answers known exactly, against a slow least-squares reference, and the Kalman filter."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import least_squares

from vhcap import LOST, MEASURED, PREDICTED
from vhcap.stages.motion_filter import FilterError, FilterParams, TrackFilters
from vhcap.stages.triangulate import (
    TriangulationError,
    rays_in_world,
    triangulate,
    triangulate_consistent,
)
from vhcap.synth.studio import studio_rig

RIG = studio_rig((320, 240), 4)
CAMERAS = list(RIG.cameras)


def points_in_volume(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.uniform([-0.8, -0.6, 0.05], [0.8, 0.6, 1.9], size=(n, 3))


def project_all(points: np.ndarray, cameras=CAMERAS) -> np.ndarray:
    return np.stack([cam.project(points) for cam in cameras])


def reference_triangulation(pixels: np.ndarray, cameras, start: np.ndarray) -> np.ndarray:
    """Slow and obviously right: minimise the pixel reprojection error of one point with scipy."""
    def residual(x):
        return np.concatenate([cam.project(x) - uv for cam, uv in zip(cameras, pixels) if np.isfinite(uv).all()])

    return least_squares(residual, start, xtol=1e-14, ftol=1e-14, gtol=1e-14).x


@pytest.mark.parametrize("views", [(0, 1), (0, 2), (0, 1, 3), (0, 1, 2, 3)])
def test_exact_pixels_give_the_points_back(views):
    rng = np.random.default_rng(1)
    points = points_in_volume(rng, 50)
    cams = [CAMERAS[v] for v in views]
    result = triangulate(project_all(points, cams), cams)
    # Distorted, noiseless pixels: the round trip is exact up to the undistortion's Newton tolerance.
    np.testing.assert_allclose(result.points_in_world, points, atol=1e-9)
    assert np.nanmax(result.reprojection_px) < 1e-7
    assert result.used.all() and (result.n_views == len(views)).all()


def test_noisy_pixels_match_the_least_squares_reference():
    rng = np.random.default_rng(2)
    points = points_in_volume(rng, 20)
    pixels = project_all(points) + rng.normal(0.0, 0.7, size=(4, 20, 2))
    result = triangulate(pixels, CAMERAS)
    for i in range(20):
        ref = reference_triangulation(pixels[:, i], CAMERAS, points[i])
        np.testing.assert_allclose(result.points_in_world[i], ref, atol=2e-6)
    # Refinement can only lower the reprojection error of the linear solution.
    linear = triangulate(pixels, CAMERAS, refine=False)
    assert (result.reprojection_px <= linear.reprojection_px + 1e-9).all()


def test_covariance_predicts_the_error_of_the_front_pair():
    rng = np.random.default_rng(3)
    points = points_in_volume(rng, 400)
    sigma = 0.5
    pixels = project_all(points, CAMERAS[:2]) + rng.normal(0.0, sigma, size=(2, 400, 2))
    result = triangulate(pixels, CAMERAS[:2])
    error = result.points_in_world - points
    # Squared Mahalanobis distance of a 3D Gaussian averages 3, whatever the covariance's shape.
    d2 = np.einsum("ni,nij,nj->n", error, np.linalg.inv(sigma ** 2 * result.covariance), error)
    assert 2.4 < d2.mean() < 3.6
    # And the front pair is far less sure in depth (y, towards the cameras) than across (x).
    assert np.median(result.covariance[:, 1, 1] / result.covariance[:, 0, 0]) > 20


def test_views_without_a_pixel_do_not_count():
    rng = np.random.default_rng(4)
    points = points_in_volume(rng, 6)
    pixels = project_all(points)
    pixels[2, :3] = np.nan
    pixels[[1, 2, 3], 5] = np.nan  # one view only: no point
    result = triangulate(pixels, CAMERAS)
    np.testing.assert_allclose(result.points_in_world[:5], points[:5], atol=1e-9)
    assert not result.used[2, :3].any() and (result.n_views[:3] == 3).all()
    assert np.isnan(result.points_in_world[5]).all() and np.isnan(result.reprojection_px[5])
    single = triangulate(pixels[:, 0], CAMERAS)  # (V, 2): one point
    np.testing.assert_allclose(single.points_in_world, points[0], atol=1e-9)


def test_consistent_subset_drops_the_view_that_disagrees():
    rng = np.random.default_rng(5)
    points = points_in_volume(rng, 30)
    pixels = project_all(points)
    pixels[3, :10] += np.array([9.0, -4.0])  # a tracker on the wrong blob in cam_3
    result = triangulate_consistent(pixels, CAMERAS, gate_px=2.0)
    assert not result.used[3, :10].any() and result.used[:, 10:].all()
    np.testing.assert_allclose(result.points_in_world, points, atol=1e-8)
    # Without the gate, the outlier pulls the points.
    plain = triangulate(pixels, CAMERAS)
    assert np.linalg.norm(plain.points_in_world[:10] - points[:10], axis=1).min() > 1e-3


def test_consistent_subsets_need_an_anchor_view():
    rng = np.random.default_rng(6)
    points = points_in_volume(rng, 8)
    pixels = project_all(points)
    pixels[[0, 1], :4] = np.nan  # only the side views see the first four
    result = triangulate_consistent(pixels, CAMERAS, anchors=(0, 1))
    assert np.isnan(result.points_in_world[:4]).all()
    np.testing.assert_allclose(result.points_in_world[4:], points[4:], atol=1e-9)
    free = triangulate_consistent(pixels, CAMERAS)
    np.testing.assert_allclose(free.points_in_world[:4], points[:4], atol=1e-9)


@pytest.mark.parametrize("bad, message", [
    (np.zeros((4, 3, 3)), "shape"),
    (np.zeros((3, 5, 2)), "3 views but 4 cameras"),
])
def test_bad_input_is_refused(bad, message):
    with pytest.raises(TriangulationError, match=message):
        triangulate(bad, CAMERAS)
    with pytest.raises(TriangulationError, match="at least two views"):
        triangulate(np.zeros((1, 2, 2)), CAMERAS[:1])


# --- the constant-velocity filter ------------------------------------------------------------------------------------

def moving_point(n: int, fps: float) -> np.ndarray:
    t = np.arange(n) / fps
    return np.column_stack([0.5 * t, 0.2 * np.sin(2 * t), 1.0 + 0.1 * t])


def test_filter_smooths_noise_and_bridges_a_short_gap():
    fps, n = 30.0, 120
    truth = moving_point(n, fps)
    rng = np.random.default_rng(7)
    measured = truth + rng.normal(0.0, 0.01, size=truth.shape)
    measured[60:63] = np.nan  # three frames without a measurement
    filters = TrackFilters(1, fps, FilterParams(acceleration_sigma=2.0, pixel_sigma=1.0, min_sigma_m=0.01))
    out, status = np.zeros_like(truth), np.zeros(n, np.int8)
    for f in range(n):
        positions, st, _ = filters.step(measured[f][None], None)
        out[f], status[f] = positions[0], st[0]
    assert (status[60:63] == PREDICTED).all() and (status[:60] == MEASURED).all() and (status[63:] == MEASURED).all()
    raw = np.linalg.norm(measured[20:60] - truth[20:60], axis=1).mean()
    filtered = np.linalg.norm(out[20:60] - truth[20:60], axis=1).mean()
    assert filtered < 0.8 * raw
    # The prediction across the gap stays near the true path (a slowly turning one).
    assert np.linalg.norm(out[60:63] - truth[60:63], axis=1).max() < 0.03


def test_filter_loses_a_track_after_the_bridge_and_never_reports_stale_positions():
    filters = TrackFilters(2, 30.0, FilterParams(max_bridge_frames=2))
    filters.step(np.array([[0.0, 0.0, 1.0], [np.nan] * 3]))
    seen = []
    for _ in range(4):
        positions, status, _ = filters.step(np.full((2, 3), np.nan))
        seen.append(status.copy())
        assert np.isnan(positions[1]).all() and status[1] == LOST  # never measured
    assert [s[0] for s in seen] == [PREDICTED, PREDICTED, LOST, LOST]
    assert np.isnan(filters.predicted()[0]).all()
    positions, status, accepted = filters.step(np.array([[1.0, 1.0, 1.0], [np.nan] * 3]))
    assert status[0] == MEASURED and accepted[0]
    np.testing.assert_allclose(positions[0], [1.0, 1.0, 1.0])  # a new track starts at the measurement


def test_filter_rejects_a_spike_and_follows_a_real_jump():
    params = FilterParams(acceleration_sigma=5.0, min_sigma_m=0.005, max_rejections=2)
    filters = TrackFilters(1, 30.0, params)
    for _ in range(20):
        filters.step(np.array([[0.0, 0.0, 1.0]]))
    positions, status, accepted = filters.step(np.array([[0.5, 0.0, 1.0]]))  # a wrong blob, once
    assert not accepted[0] and status[0] == PREDICTED and np.linalg.norm(positions[0] - [0, 0, 1]) < 0.01
    filters.step(np.array([[0.0, 0.0, 1.0]]))
    for i in range(3):  # it really moved
        positions, status, accepted = filters.step(np.array([[0.5, 0.0, 1.0]]))
    assert accepted[0] and np.linalg.norm(positions[0] - [0.5, 0, 1]) < 0.01


def test_filter_parameters_are_checked():
    with pytest.raises(FilterError, match="acceleration_sigma"):
        FilterParams(acceleration_sigma=0.0)
    with pytest.raises(FilterError, match="fps"):
        TrackFilters(5, 0.0)


def test_rays_that_meet_behind_the_cameras_give_no_point():
    point = np.array([[0.0, 0.0, 1.0]])
    pixels = project_all(point, CAMERAS[:2])
    pixels[1, 0, 0] = pixels[0, 0, 0] + 100.0  # a wrong pairing: the two rays diverge
    result = triangulate(pixels, CAMERAS[:2])
    assert np.isnan(result.points_in_world).all() and not result.used.any()
    assert np.isfinite(triangulate(project_all(point, CAMERAS[:2]), CAMERAS[:2]).points_in_world).all()


def test_a_baseline_too_short_to_pin_the_point_down_can_be_refused():
    import dataclasses

    near_twin = dataclasses.replace(CAMERAS[0], name="twin", translation=CAMERAS[0].translation + [0.01, 0.0, 0.0])
    cams = [CAMERAS[0], near_twin]
    points = points_in_volume(np.random.default_rng(8), 5)
    pixels = project_all(points, cams)
    assert np.isfinite(triangulate_consistent(pixels, cams).points_in_world).all()
    refused = triangulate_consistent(pixels, cams, max_sigma_m=0.2)  # 1 cm baseline: metres of depth per pixel
    assert np.isnan(refused.points_in_world).all()


def test_points_marked_unanchored_may_go_without_an_anchor_view():
    # A part neither front view sees (hidden behind another part) is triangulated from the side views alone when the
    # caller says it may; the other points still need an anchor.
    rng = np.random.default_rng(7)
    points = points_in_volume(rng, 6)
    pixels = project_all(points)
    pixels[[0, 1], :3] = np.nan
    anchored = np.array([True, False, False, True, True, True])
    result = triangulate_consistent(pixels, CAMERAS, anchors=(0, 1), anchored=anchored)
    assert np.isnan(result.points_in_world[0]).all()
    np.testing.assert_allclose(result.points_in_world[1:], points[1:], atol=1e-9)
    assert not result.used[[0, 1], 1:3].any()


def test_rays_in_world_are_the_cameras_rays():
    # The kernel's undistortion against Camera.rays (NumPy's Newton iteration, the reference): both iterate to 1e-15
    # in normalised coordinates, so directions agree far below 1e-9 (a micro-radian).
    from dataclasses import replace

    cams = [replace(cam, distortions=np.array([-0.2, 0.05, 0.001, -0.002, 0.0])) for cam in CAMERAS]
    rng = np.random.default_rng(4)
    pixels = rng.uniform([0, 0], cams[0].size, (len(cams), 7, 2))
    pixels[1, 3] = np.nan
    got = rays_in_world(pixels, cams)
    for c, cam in enumerate(cams):
        ok = np.isfinite(pixels[c]).all(axis=1)
        np.testing.assert_allclose(got[c, ok], cam.rays(pixels[c, ok]), atol=1e-9)
        assert np.isnan(got[c, ~ok]).all()
    with pytest.raises(TriangulationError):
        rays_in_world(pixels[:2], cams)
