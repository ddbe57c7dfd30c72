"""The triangulation kernel against the slow reference it replaced: the vectorised numpy ``_solve`` that goes through
:class:`vhcap.calib.Camera`'s methods, kept here verbatim. The kernel must give the same points (to 1e-9 m), the same
``used`` masks and the same residuals (to 1e-9 px), since the offline accuracy figures rest on them."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from vhcap.calib import Camera
from vhcap.stages import triangulate as tri_module
from vhcap.stages.triangulate import (
    Triangulation,
    _camera_parameters,
    _largest_sigma,
    _solve,
    _undistort_kernel,
    triangulate_consistent,
)
from vhcap.synth.studio import studio_rig

# --- the slow reference (the Python path before the kernel) ----------------------------------------------------------

def reference_solve(pixels, cameras, used, *, min_views, refine, iterations, normalised=None) -> Triangulation:
    n_views, n_points = pixels.shape[:2]
    used = used & np.isfinite(pixels).all(axis=-1)
    enough = used.sum(axis=0) >= min_views
    used = used & enough[None, :]
    rows = np.zeros((n_points, 2 * n_views, 4))
    for c, cam in enumerate(cameras):
        seen = used[c]
        if not seen.any():
            continue
        xy = np.zeros((n_points, 2))
        xy[seen] = cam.undistort(pixels[c, seen])
        projection = np.hstack([cam.R, cam.translation[:, None]])
        w = seen[:, None].astype(np.float64)
        rows[:, 2 * c] = w * (xy[:, :1] * projection[2] - projection[0])
        rows[:, 2 * c + 1] = w * (xy[:, 1:] * projection[2] - projection[1])
    points = np.full((n_points, 3), np.nan)
    if enough.any():
        a = rows[enough]
        a /= np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-300)
        _, _, vt = np.linalg.svd(a)
        homogeneous = vt[:, -1]
        with np.errstate(divide="ignore", invalid="ignore"):
            points[enough] = homogeneous[:, :3] / homogeneous[:, 3:4]
    if refine and enough.any():
        for _ in range(iterations):
            step = _reference_gauss_newton_step(points, pixels, cameras, used, enough)
            points[enough] += step[enough]
            if np.nanmax(np.abs(step[enough])) < 1e-9:
                break
    for c, cam in enumerate(cameras):
        seen = used[c] & np.isfinite(points).all(axis=1)
        if seen.any():
            behind = np.zeros(n_points, bool)
            behind[seen] = cam.depth(points[seen]) <= 0
            if behind.any():
                points[behind], used[:, behind], enough[behind] = np.nan, False, False
    residuals = np.full((n_views, n_points), np.nan)
    jacobians = np.zeros((n_points, 2 * n_views, 3))
    for c, cam in enumerate(cameras):
        seen = used[c]
        if not seen.any():
            continue
        projected = cam.project(points[seen])
        residuals[c, seen] = np.linalg.norm(projected - pixels[c, seen], axis=-1)
        jacobians[seen, 2 * c: 2 * c + 2] = _reference_jacobian(cam, points[seen])
    squared = np.where(used, np.nan_to_num(residuals), 0.0) ** 2
    rms = np.full(n_points, np.nan)
    rms[enough] = np.sqrt(squared[:, enough].sum(axis=0) / used[:, enough].sum(axis=0))
    covariance = np.full((n_points, 3, 3), np.nan)
    if enough.any():
        jtj = np.einsum("nki,nkj->nij", jacobians[enough], jacobians[enough])
        good = np.linalg.cond(jtj) < 1e12
        cov = np.full_like(jtj, np.nan)
        cov[good] = np.linalg.inv(jtj[good])
        covariance[enough] = cov
    return Triangulation(points_in_world=points, reprojection_px=rms, residuals_px=residuals, used=used,
                         covariance=covariance)


def _reference_jacobian(cam: Camera, points: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    n = len(points)
    probes = np.concatenate([points[None], points[None] + eps * np.eye(3)[:, None, :]])  # (4, N, 3)
    projected = cam.project(probes.reshape(-1, 3)).reshape(4, n, 2)
    return np.transpose((projected[1:] - projected[0]) / eps, (1, 2, 0))


def _reference_gauss_newton_step(points, pixels, cameras, used, enough) -> np.ndarray:
    n_points = points.shape[0]
    jtj = np.zeros((n_points, 3, 3))
    jtr = np.zeros((n_points, 3))
    for c, cam in enumerate(cameras):
        seen = used[c] & enough
        if not seen.any():
            continue
        jac = _reference_jacobian(cam, points[seen])
        residual = pixels[c, seen] - cam.project(points[seen])
        jtj[seen] += np.einsum("nki,nkj->nij", jac, jac)
        jtr[seen] += np.einsum("nki,nk->ni", jac, residual)
    step = np.zeros((n_points, 3))
    solvable = enough & (np.abs(np.linalg.det(jtj)) > 1e-30)
    if solvable.any():
        step[solvable] = np.linalg.solve(jtj[solvable], jtr[solvable][..., None])[..., 0]
    return step


# --- random rigs and observations ------------------------------------------------------------------------------------

def random_rig(rng: np.random.Generator, n_views: int) -> list[Camera]:
    """Cameras on a ring around the volume, some with lens distortion, a shifted principal point or skew."""
    cameras = []
    for c in range(n_views):
        angle = rng.uniform(0, 2 * np.pi)
        eye = [3.5 * np.cos(angle), 3.5 * np.sin(angle), rng.uniform(0.5, 2.5)]
        # Lenses like the studio's (k1 about -0.08), a little stronger either way; the model stays invertible
        # over the image.
        distortions = (rng.uniform(-0.12, 0.12), rng.uniform(-0.02, 0.02), rng.uniform(-1e-3, 1e-3),
                       rng.uniform(-1e-3, 1e-3), rng.uniform(-0.005, 0.005)) if rng.random() < 0.7 else (0.0,) * 5
        cam = Camera.look_at(f"cam_{c}", (320, 240), fov_deg=rng.uniform(50, 70), eye=eye,
                             target=rng.uniform([-0.2, -0.2, 0.7], [0.2, 0.2, 1.2]), distortions=distortions,
                             principal_offset=tuple(rng.uniform(-5, 5, 2)))
        if rng.random() < 0.3:
            matrix = cam.matrix.copy()
            matrix[0, 1] = rng.uniform(-2, 2)
            cam = dataclasses.replace(cam, matrix=matrix)
        cameras.append(cam)
    return cameras


def random_pixels(rng: np.random.Generator, cameras, n_points: int, far_px: float = 250.0) -> np.ndarray:
    """Noisy projections with outliers and NaNs; some points far outside the ring (behind some cameras)."""
    points = rng.uniform([-0.8, -0.8, 0.0], [0.8, 0.8, 2.0], size=(n_points, 3))
    outside = rng.random(n_points) < 0.2
    points[outside] = rng.uniform(-8, 8, size=(outside.sum(), 3))
    pixels = np.stack([cam.project(points) for cam in cameras])
    pixels += rng.normal(0.0, rng.choice([0.0, 0.5, 2.0]), size=pixels.shape)
    wrong = rng.random(pixels.shape[:2]) < 0.1
    pixels[wrong] += rng.uniform(-60, 60, size=(wrong.sum(), 2))
    pixels[rng.random(pixels.shape[:2]) < 0.15] = np.nan
    # Pixels far off the image (a point near a camera's z = 0 plane) are no observation here: the polynomial lens
    # model folds over out there and Newton's undistortion wanders, in both implementations but not the same way.
    # Within some 90 px of the image they count.
    with np.errstate(invalid="ignore"):
        pixels[~(np.abs(pixels - [160, 120]) <= far_px).all(axis=-1)] = np.nan
    return pixels


def assert_same(kernel: Triangulation, reference: Triangulation, *, noisy: bool = False) -> None:
    """Same masks, points to 1e-9 m, residuals to 1e-9 px (relative 1e-12 for the huge ones of wrong pairings), plus
    what the points' own rounding differences move them by.

    With ``noisy``, points may differ by the rounding noise of the reference itself, for views that disagree: its
    forward-difference Jacobian (eps = 1 micrometre) carries about ulp(u) / eps ~ 1e-7 px/m of rounding noise, which
    moves a Gauss-Newton step by about sigma^2 |r| 1e-7 (sigma in m per px, r the residual in px): up to 1e-8 m for
    two views 17 px apart on a point with sigma = 13 cm/px. Views that agree (what the consistent subsets refine)
    leave that far below 1e-9 m."""
    np.testing.assert_array_equal(kernel.used, reference.used)
    # 1e-9 m, relative for points metres outside the rig (the SVD's rounding).
    tolerance_m = 1e-9 * np.maximum(1.0, np.nan_to_num(np.linalg.norm(reference.points_in_world, axis=1)))
    tolerance_px = np.full(len(reference.points_in_world), 1e-9)
    sigma = _largest_sigma(reference.covariance)
    if noisy:
        noise_m = np.where(np.isfinite(sigma), 1e-6 * sigma ** 2 * (np.nan_to_num(reference.reprojection_px) + 1.0), 0)
        tolerance_m += noise_m
        tolerance_px += np.where(noise_m > 0, noise_m / np.where(np.isfinite(sigma), sigma, 1.0), 0.0)
    np.testing.assert_array_equal(np.isnan(kernel.points_in_world), np.isnan(reference.points_in_world))
    difference_m = np.nan_to_num(np.abs(kernel.points_in_world - reference.points_in_world)).max(axis=1, initial=0)
    worst = np.argmax(difference_m - tolerance_m) if len(difference_m) else 0
    assert (difference_m <= tolerance_m).all(), (difference_m[worst], tolerance_m[worst], reference.n_views[worst],
                                                 reference.reprojection_px[worst], reference.points_in_world[worst])
    np.testing.assert_array_equal(np.isnan(kernel.residuals_px), np.isnan(reference.residuals_px))
    difference_px = np.nan_to_num(np.abs(kernel.residuals_px - reference.residuals_px))
    # A residual moves with the point, by up to some 1000 px per metre (the focal length over the depth): views that
    # disagree by 50 px leave the point 1e-10 m noisy and their residuals some 1e-8 px.
    allowed_px = tolerance_px[None, :] + 1e-12 * np.nan_to_num(reference.residuals_px) + 1e3 * difference_m[None, :]
    assert (difference_px <= allowed_px).all(), difference_px.max()
    np.testing.assert_allclose(kernel.reprojection_px, reference.reprojection_px, rtol=1e-12,
                               atol=float(tolerance_px.max(initial=1e-9)))
    # The covariance comes from the forward differences too; its rounding noise grows with its size (a point
    # metres uncertain per pixel, on nearly parallel rays).
    np.testing.assert_array_equal(np.isnan(kernel.covariance), np.isnan(reference.covariance))
    pinned = sigma < 1.0
    np.testing.assert_allclose(kernel.covariance[pinned], reference.covariance[pinned], rtol=1e-5, atol=1e-12)


@pytest.mark.parametrize("n_views", range(2, 9))
@pytest.mark.parametrize("refine, iterations, min_views", [(True, 3, 2), (False, 0, 2), (True, 1, 3), (True, 8, 2)])
def test_kernel_matches_the_reference_on_random_rigs(n_views, refine, iterations, min_views):
    rng = np.random.default_rng(100 * n_views + iterations + min_views)
    for _ in range(4):
        cameras = random_rig(rng, n_views)
        pixels = random_pixels(rng, cameras, 40)
        used = np.isfinite(pixels).all(axis=-1) & (rng.random(pixels.shape[:2]) < 0.9)
        kwargs = dict(min_views=min_views, refine=refine, iterations=iterations)
        if refine:
            # Gauss-Newton from a linear solution tens of pixels off (views that cannot agree, a point near a
            # camera's plane) can wander off chaotically, and the two rounding-noise trajectories part: compare where it
            # converges. The consistent subsets only ever refine views within the gate.
            linear = reference_solve(pixels, cameras, used, min_views=min_views, refine=False, iterations=0)
            refined = reference_solve(pixels, cameras, used, **kwargs)
            keep = ~(linear.reprojection_px > 10.0) & ~(refined.reprojection_px > 10.0)
            pixels, used = pixels[:, keep], used[:, keep]
        assert_same(_solve(pixels, cameras, used, **kwargs), reference_solve(pixels, cameras, used, **kwargs),
                    noisy=refine)


def test_kernel_matches_the_reference_to_a_nanometre_in_the_studio():
    rng = np.random.default_rng(12)
    cameras = list(studio_rig((320, 240), 4).cameras)
    points = rng.uniform([-0.8, -0.6, 0.05], [0.8, 0.6, 1.9], size=(200, 3))
    pixels = np.stack([cam.project(points) for cam in cameras]) + rng.normal(0.0, 1.0, size=(4, 200, 2))
    pixels[rng.random((4, 200)) < 0.2] = np.nan
    used = np.isfinite(pixels).all(axis=-1)
    for n_views in (2, 3, 4):
        kwargs = dict(min_views=2, refine=True, iterations=3)
        args = (pixels[:n_views], cameras[:n_views], used[:n_views])
        assert_same(_solve(*args, **kwargs), reference_solve(*args, **kwargs))


def test_kernel_matches_the_reference_on_the_edges():
    cameras = list(studio_rig((320, 240), 4).cameras)
    point = np.array([[0.1, 0.0, 1.0]])
    exact = np.stack([cam.project(point) for cam in cameras])
    cases = []
    cases.append(np.full((4, 3, 2), np.nan))  # nothing seen
    one_view = exact.copy()
    one_view[1:] = np.nan
    cases.append(one_view)  # a single view: no point
    cases.append(np.zeros((4, 0, 2)))  # no points at all
    diverging = exact[:2].copy()
    diverging[1, 0, 0] = diverging[0, 0, 0] + 100.0  # rays that meet behind the cameras
    cases.append(np.concatenate([diverging, exact[2:]]))
    cases.append(exact)
    for pixels in cases:
        used = np.isfinite(pixels).all(axis=-1)
        for refine in (True, False):
            kwargs = dict(min_views=2, refine=refine, iterations=3)
            assert_same(_solve(pixels, cameras, used, **kwargs), reference_solve(pixels, cameras, used, **kwargs))
    # Two cameras at the same place: the rays are parallel, the covariance is undefined (cond > 1e12).
    twins = [cameras[0], cameras[0].with_name("twin")]
    pixels = np.stack([cameras[0].project(point)] * 2)
    used = np.ones((2, 1), bool)
    kernel = _solve(pixels, twins, used, min_views=2, refine=True, iterations=3)
    reference = reference_solve(pixels, twins, used, min_views=2, refine=True, iterations=3)
    np.testing.assert_array_equal(kernel.used, reference.used)
    np.testing.assert_array_equal(np.isnan(kernel.covariance), np.isnan(reference.covariance))


def test_undistortion_kernel_matches_the_camera():
    rng = np.random.default_rng(11)
    cameras = random_rig(rng, 6)
    pixels = rng.uniform([0, 0], [320, 240], size=(6, 50, 2))
    pixels[:, :5] = np.nan
    normalised = _undistort_kernel(pixels, _camera_parameters(cameras))
    for c, cam in enumerate(cameras):
        np.testing.assert_allclose(normalised[c], cam.undistort(pixels[c]), rtol=0, atol=1e-14)
    # And the round trip through the projection.
    points = np.concatenate([normalised[0, 5:], np.ones((45, 1))], axis=1) - cameras[0].translation
    np.testing.assert_allclose(cameras[0].project(points @ cameras[0].R), pixels[0, 5:], atol=1e-9)


def test_packed_parameters_are_cached_per_camera_tuple():
    cameras = list(studio_rig((320, 240), 4).cameras)
    first = _camera_parameters(cameras)
    assert _camera_parameters(list(cameras)) is first
    assert _camera_parameters(cameras[:2]) is not first
    np.testing.assert_array_equal(first[:, 9:12], np.stack([cam.translation for cam in cameras]))


@pytest.mark.parametrize("n_views", [2, 3, 4, 6, 8])
def test_consistent_subsets_match_the_reference(n_views, monkeypatch):
    rng = np.random.default_rng(50 + n_views)
    runs = []
    for trial in range(6):
        cameras = random_rig(rng, n_views)
        pixels = random_pixels(rng, cameras, 25)
        options = [dict(), dict(gate_px=2.0, anchors=(0, 1)), dict(required=(0,), max_sigma_m=0.05),
                   dict(anchors=(0,), anchored=rng.random(25) < 0.5, min_views=2 if n_views < 4 else 3)][trial % 4]
        runs.append((pixels, cameras, options, triangulate_consistent(pixels, cameras, **options)))
    monkeypatch.setattr(tri_module, "_solve", reference_solve)
    for pixels, cameras, options, kernel in runs:
        assert_same(kernel, triangulate_consistent(pixels, cameras, **options))


def test_consistent_subsets_match_the_reference_to_a_nanometre_in_the_studio(monkeypatch):
    # The server's case: five parts, four views, a tracker now and then on the wrong blob, views that lose a part.
    rng = np.random.default_rng(13)
    cameras = list(studio_rig((320, 240), 4).cameras)
    frames = []
    for _ in range(40):
        points = rng.uniform([-0.8, -0.6, 0.05], [0.8, 0.6, 1.9], size=(5, 3))
        pixels = np.stack([cam.project(points) for cam in cameras]) + rng.normal(0.0, 0.7, size=(4, 5, 2))
        wrong = rng.random((4, 5)) < 0.1
        pixels[wrong] += rng.uniform(-30, 30, size=(wrong.sum(), 2))
        pixels[rng.random((4, 5)) < 0.1] = np.nan
        frames.append(pixels)
    kernel = [triangulate_consistent(p, cameras, gate_px=3.0, anchors=(0, 1)) for p in frames]
    monkeypatch.setattr(tri_module, "_solve", reference_solve)
    for pixels, k in zip(frames, kernel):
        r = triangulate_consistent(pixels, cameras, gate_px=3.0, anchors=(0, 1))
        np.testing.assert_array_equal(k.used, r.used)
        np.testing.assert_allclose(k.points_in_world, r.points_in_world, rtol=0, atol=1e-9)
        np.testing.assert_allclose(k.residuals_px, r.residuals_px, rtol=0, atol=1e-9)
        np.testing.assert_allclose(k.reprojection_px, r.reprojection_px, rtol=0, atol=1e-9)
