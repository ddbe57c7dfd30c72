"""The triangulation kernel against the slow reference it replaced: the vectorised numpy ``_solve`` that goes through
:class:`vhcap.calib.Camera`'s methods, kept here (split in two, so that the tests see the points before the
behind-the-camera check).

What the kernel promises, and what these tests hold it to, on any CPU (issue 13): the kernel and the reference do the
same maths in a different order, through different libraries (numba's LAPACK and loops against numpy's, whose BLAS and
SIMD loops are picked per CPU), so they round differently, and which CPU rounds how is nobody's promise. So:

- *Decisions* (which views a point is triangulated from, whether it has a point at all, whether its covariance is
  defined, which subset :func:`triangulate_consistent` picks) are the same as the reference's wherever the quantity
  decided on is further from its threshold than its rounding error can reach (a point further from a camera's plane
  than its tolerance, a residual further from the gate than its tolerance, two subsets' errors further apart). Within
  that margin either side is right, and the kernel's answer must then be the reference's answer for the side it took.
- *Numbers* (points, residuals, RMS, covariance) are within tolerances derived from the conditioning of each point's
  problem (:func:`promise`): machine epsilon times the scale of the numbers rounded, times the condition that carries
  the rounding into the answer, times :data:`SAFETY`; plus the Gauss-Newton step tolerance, since the two may stop an
  iteration apart.
- Where the problem itself is chaotic (Gauss-Newton started from a point behind a camera, or from views tens of pixels
  apart, wanders, and two rounding-noise trajectories part), the kernel promises only self-consistency: its point is
  in front of the cameras it uses and its residuals are that point's.
"""

from __future__ import annotations

import dataclasses
import itertools
import os

import numpy as np
import pytest

from vhcap.calib import Camera
from vhcap.stages import triangulate as tri_module
from vhcap.stages.triangulate import (
    Triangulation,
    _camera_parameters,
    _solve,
    _undistort_kernel,
    triangulate_consistent,
)
from vhcap.synth.studio import studio_rig

# NUMBA_DISABLE_JIT runs (tests/test_portable_kernels.py) set this to run the pure-Python kernels on fewer points.
SMALL = os.environ.get("VHCAP_SMALL_KERNEL_TESTS") == "1"


# --- the slow reference (the Python path before the kernel) ----------------------------------------------------------

def _largest_sigma(covariance: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N,) square root of the largest eigenvalue; inf where the covariance is undefined."""
    out = np.full(covariance.shape[0], np.inf)
    good = np.isfinite(covariance).all(axis=(1, 2))
    if good.any():
        out[good] = np.sqrt(np.maximum(np.linalg.eigvalsh(covariance[good])[:, -1], 0.0))
    return out


def reference_solve(pixels, cameras, used, *, min_views, refine, iterations, normalised=None) -> Triangulation:
    return _reference_solve(pixels, cameras, used, min_views=min_views, refine=refine, iterations=iterations)[0]


def _reference_rows(pixels, cameras, used, undistorted=None) -> np.ndarray:
    """The DLT's rows (N, 2V, 4), x P3 - P1 and y P3 - P2 per view used, zero for the others (not normalised);
    ``undistorted`` (V, N, 2) the pixels through Camera.undistort already (for callers that solve many subsets)."""
    n_views, n_points = pixels.shape[:2]
    rows = np.zeros((n_points, 2 * n_views, 4))
    for c, cam in enumerate(cameras):
        seen = used[c]
        if not seen.any():
            continue
        xy = np.zeros((n_points, 2))
        xy[seen] = cam.undistort(pixels[c, seen]) if undistorted is None else undistorted[c, seen]
        projection = np.hstack([cam.R, cam.translation[:, None]])
        w = seen[:, None].astype(np.float64)
        rows[:, 2 * c] = w * (xy[:, :1] * projection[2] - projection[0])
        rows[:, 2 * c + 1] = w * (xy[:, 1:] * projection[2] - projection[1])
    return rows


def _reference_points(pixels, cameras, used, *, min_views, refine, iterations, undistorted=None):
    """DLT and Gauss-Newton: (points (N, 3) before the behind-the-camera check, used (V, N), enough (N,))."""
    n_points = pixels.shape[1]
    used = used & np.isfinite(pixels).all(axis=-1)
    enough = used.sum(axis=0) >= min_views
    used = used & enough[None, :]
    rows = _reference_rows(pixels, cameras, used, undistorted)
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
    return points, used, enough


def _reference_solve(pixels, cameras, used, *, min_views, refine, iterations, undistorted=None):
    """reference_solve's Triangulation, and the points and views before the behind-the-camera check."""
    n_views, n_points = pixels.shape[:2]
    points, used, enough = _reference_points(pixels, cameras, used, min_views=min_views, refine=refine,
                                             iterations=iterations, undistorted=undistorted)
    before, used_before = points.copy(), used.copy()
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
    return (Triangulation(points_in_world=points, reprojection_px=rms, residuals_px=residuals, used=used,
                          covariance=covariance), before, used_before)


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


# --- what the kernel promises ----------------------------------------------------------------------------------------
# Rounding errors are bounded the textbook way (Higham, "Accuracy and Stability of Numerical Algorithms", ch. 2-3:
# each operation on numbers of size s errs by at most EPS s / 2), the bounds carried to the answer by the condition of
# the step that amplifies them; SAFETY stands for the operation counts these first-order bounds leave out (some tens
# of operations per rounded quantity, each error at most half an ulp). Measured on every CPU setting tried (native
# AMD EPYC, NUMBA_CPU_NAME=generic, and the pure-Python kernels of NUMBA_DISABLE_JIT), the points differ by less than
# 1/50 of their bounds and the covariances by less than 1/100; a residual is held to what its point's actual
# difference moves it by (|J| |dp|, reached when dp lies along the view's gradient), plus its rounding. A kernel that
# does other maths (another gate or cond limit, Jacobian step, stopping rule, a lens term dropped, rows not
# normalised) misses them by orders of magnitude.

EPS = float(np.finfo(np.float64).eps)
SAFETY = 4.0


@dataclasses.dataclass(frozen=True)
class Promise:
    """Per point (N of them, V views): how far the kernel may be from the reference, and its decisions' margins."""

    point_m: np.ndarray  # (N,) how far the point may be (Euclidean); inf where the point is undetermined
    rounding_px: np.ndarray  # (N,) rounding error of its pixels (:func:`pixel_rounding`), the largest
    jacobian_px_per_m: np.ndarray  # (V, N) |d pixel / d point| of each view used (spectral norm), 0 for the others
    depth_m: np.ndarray  # (N,) the point's smallest depth in a view used (the behind-the-camera decision)
    jacobian_noise: np.ndarray  # (N,) bound on the forward-difference Jacobian's rounding (spectral norm), px/m
    s_min: np.ndarray  # (N,) the smallest and largest singular values of the Jacobian J (2k, 3), px/m
    s_max: np.ndarray

    def residual_px(self, difference_m: np.ndarray) -> np.ndarray:
        """(V, N) how far each view's residual may be from the reference's, for points difference_m (N,) apart: its
        own rounding, and what the point's difference moves it by (first order, plus 1 % for the second)."""
        with np.errstate(invalid="ignore", over="ignore"):  # views not used: 0 whatever the difference
            moved = np.where(self.jacobian_px_per_m > 0, self.jacobian_px_per_m * difference_m[None, :], 0.0)
        return SAFETY * self.rounding_px[None, :] + 1.01 * moved

    def jacobian_change(self, difference_m: np.ndarray) -> np.ndarray:
        """(N,) bound on the difference of J for points difference_m (N,) apart: its rounding, and its change, about
        |J| / depth per metre (a pinhole's Jacobian goes as 1 / depth)."""
        with np.errstate(invalid="ignore", over="ignore"):
            moved = np.where(difference_m > 0, self.s_max * difference_m / np.abs(self.depth_m), 0.0)
        return SAFETY * self.jacobian_noise + moved

    def covariance_abs(self, difference_m: np.ndarray) -> np.ndarray:
        """(N,) bound on the difference of any covariance entry, cov = J^+ J^+^T, for points difference_m apart:
        Wedin's theorem moves the pseudo-inverse by at most sqrt(2) |J^+| |(J + dJ)^+| |dJ| (full column rank), and
        forming and inverting J^T J adds its rounding, EPS cond |cov| each; inf where dJ may reach s_min / 2."""
        change = self.jacobian_change(difference_m)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            sigma = 1.0 / self.s_min
            pinv = np.sqrt(2.0) * sigma ** 2 * change / (1.0 - sigma * change)
            rounding = SAFETY * EPS * (self.s_max * sigma) ** 2 * sigma ** 2
            return np.where(sigma * change < 0.5, pinv * (2.0 * sigma + pinv) + rounding, np.inf)

    def covariance_undecided(self, limit: float = 1e12) -> np.ndarray:
        """(N,) whether cond(J^T J) = (s_max / s_min)^2 < limit (the covariance is defined) may go either way:
        Weyl's inequality moves each singular value of J by at most |dJ|, and forming J^T J and its condition number
        round by EPS cond."""
        change = self.jacobian_change(self.point_m)
        with np.errstate(invalid="ignore", over="ignore", divide="ignore"):
            cond = (self.s_max / self.s_min) ** 2
            slack = 1.0 + SAFETY * EPS * cond
            low = ((self.s_max - change) / (self.s_min + change)) ** 2 / slack  # the smallest the kernel can see
            high = ((self.s_max + change) / np.maximum(self.s_min - change, 0.0)) ** 2 * slack
        return ~(low >= limit) & ~(high < limit)  # nan (no point): undecided


def pixel_rounding(cam: Camera, points: np.ndarray, pixels: np.ndarray) -> np.ndarray:
    """(n,) bound on the rounding error of the projections u of points (n, 3), and of their differences from the
    pixels (n, 2): the camera frame's coordinates err by EPS L (L = |p| + |t|), the normalised x = X / Z by EPS L
    (1 + |x|) / Z, the lens multiplies a relative error by 1 + |2 r^2 radial' / radial|, and u = f x_d + c adds EPS
    (|u| + |c|). So EPS (|u| + |c| + |pixel| + lens L / Z (f + |u - c|)), for the largest coordinate."""
    projected = cam.project(points)
    k1, k2, _, _, k3 = cam.distortions
    normalised = cam.camera_from_world(points)
    normalised = normalised[:, :2] / normalised[:, 2:]
    r2 = (normalised ** 2).sum(axis=1)
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    lens = 1.0 + np.abs(2.0 * r2 * (k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)) / radial)
    centre = np.abs(cam.matrix[:2, 2])
    frame = np.linalg.norm(points, axis=-1) + np.linalg.norm(cam.translation)
    size = (np.abs(projected) + centre + np.abs(pixels)
            + (lens * frame / np.abs(cam.depth(points)))[:, None] * (cam.matrix[0, 0] + np.abs(projected - centre)))
    return EPS * size.max(axis=-1)


def dlt_gap(pixels, cameras, used, undistorted=None) -> np.ndarray:
    """(N,) s3 - s4, the gap between the two smallest singular values of the row-normalised DLT matrix: what carries
    its rounding into the null vector (Wedin's theorem: |dv| <= |dA| / gap)."""
    rows = _reference_rows(pixels, cameras, used, undistorted)
    rows /= np.maximum(np.linalg.norm(rows, axis=-1, keepdims=True), 1e-300)
    s = np.linalg.svd(rows, compute_uv=False)
    return s[:, 2] - s[:, 3]


def promise(pixels, cameras, used, points, *, refine, iterations, previous=None, undistorted=None) -> Promise:
    """What the kernel promises for the reference's ``points`` (N, 3) (before the behind-the-camera check) from the
    views ``used`` (V, N); ``previous`` the reference's points one Gauss-Newton iteration earlier.

    With k views used, 2k rows, a pixel's rounding error EPS s (:func:`pixel_rounding`), the Jacobian J (2k, 3)
    of the pixels by the point, sigma = 1 / s_min(J) (m per px) and residual vector r (px):

    - the linear DLT: its normalised rows err by about EPS per entry, and LAPACK's SVD is exact for a matrix
      within EPS m n |A| of its input (m n = 8k; Higham 2002, ch. 19), |A| = sqrt(2k): |dA| <= EPS 8k sqrt(2k); the
      null vector moves by |dA| / gap (Wedin), and the point v[:3] / v[3] by that times (1 + |p|^2);
    - a pixel errs by EPS s; the forward-difference Jacobian (step h) by 2 EPS s / h per entry;
    - Gauss-Newton's fixed point J^T r = 0 moves by (J^T J)^-1 (dJ^T r + J^T dr): sigma^2 |dJ| |r| + sigma EPS s
      sqrt(2k); where it has not converged, its last step also carries (J^T J)^-1 d(J^T J) times that step, with
      d(J^T J) <= 2 |J| |dJ|, |dJ| <= 2 EPS s / h sqrt(6k) (the earlier steps' errors are what the later ones
      correct);
    - both stop when a step is below 1e-9 m; stopping an iteration apart leaves them one step apart, less than that.
    """
    n_views, n_points = used.shape
    k = used.sum(axis=0)
    have = np.isfinite(points).all(axis=1) & (k > 0)
    p = np.where(have[:, None], points, 0.0)
    jtj = np.zeros((n_points, 3, 3))
    jacobian = np.zeros((n_views, n_points))
    rounding_px = np.zeros(n_points)
    residual2 = np.zeros(n_points)
    depth = np.full(n_points, np.inf)
    for c, cam in enumerate(cameras):
        on = used[c] & have
        if not on.any():
            continue
        j = _reference_jacobian(cam, p[on])  # (n, 2, 3)
        jtj[on] += np.einsum("nki,nkj->nij", j, j)
        jacobian[c, on] = np.linalg.norm(j, ord=2, axis=(1, 2))
        projected = cam.project(p[on])
        rounding_px[on] = np.maximum(rounding_px[on], pixel_rounding(cam, p[on], pixels[c, on]))
        residual2[on] += ((projected - pixels[c, on]) ** 2).sum(axis=1)
        depth[on] = np.minimum(depth[on], cam.depth(p[on]))
    eigenvalues = np.full((n_points, 3), np.nan)
    eigenvalues[have] = np.linalg.eigvalsh(jtj[have])
    lambda_min, lambda_max = eigenvalues[:, 0], eigenvalues[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        sigma = np.where(lambda_min > 0, 1.0 / np.sqrt(lambda_min), np.inf)
        j_norm = np.sqrt(lambda_max)
        rows = 2.0 * k
        jacobian_noise = 2.0 * rounding_px / tri_module._JACOBIAN_EPS * np.sqrt(3.0 * rows)  # |dJ|, px/m
        gap = dlt_gap(pixels, cameras, used, undistorted)
        point_m = EPS * 4.0 * rows * np.sqrt(rows) * (1.0 + (p ** 2).sum(axis=1)) / gap
        if refine and iterations > 0:
            last_step = (np.zeros(n_points) if previous is None
                         else np.nan_to_num(np.linalg.norm(points - previous, axis=1), nan=np.inf))
            point_m = point_m + sigma ** 2 * jacobian_noise * (np.sqrt(residual2) + 2.0 * j_norm * last_step)
            point_m = point_m + sigma * rounding_px * np.sqrt(rows)
        point_m = SAFETY * point_m
        if refine and iterations > 1:
            point_m = point_m + tri_module._STEP_TOLERANCE_M
        point_m = np.where(have, np.nan_to_num(point_m, nan=np.inf), np.inf)
    return Promise(point_m=point_m, rounding_px=rounding_px, jacobian_px_per_m=jacobian, depth_m=depth,
                   jacobian_noise=jacobian_noise, s_min=np.sqrt(np.maximum(lambda_min, 0.0)), s_max=j_norm)


def assert_self_consistent(kernel: Triangulation, pixels, cameras, used_in, which, *, min_views) -> None:
    """For the points ``which`` (N,) bool, where the kernel promises no particular answer: it uses views it was given
    that see the point, at least min_views of them or none; a point in front of every view it uses; residuals and
    RMS that are that point's (to their rounding); nothing where there is no point."""
    usable = used_in & np.isfinite(pixels).all(axis=-1)
    for n in np.flatnonzero(which):
        used = kernel.used[:, n]
        assert not (used & ~usable[:, n]).any(), (n, used, usable[:, n])
        point = kernel.points_in_world[n]
        if not np.isfinite(point).all():
            assert not used.any() and np.isnan(kernel.residuals_px[:, n]).all(), n
            assert np.isnan(kernel.reprojection_px[n]) and np.isnan(kernel.covariance[n]).all(), n
            continue
        assert used.sum() >= min_views, (n, used)
        assert np.isnan(kernel.residuals_px[~used, n]).all(), n
        residuals, roundings = [], []
        for c in np.flatnonzero(used):
            assert cameras[c].depth(point) > 0, (n, c)
            residuals.append(float(np.linalg.norm(cameras[c].project(point) - pixels[c, n])))
            roundings.append(SAFETY * float(pixel_rounding(cameras[c], point[None], pixels[c, n][None])[0]))
            assert abs(kernel.residuals_px[c, n] - residuals[-1]) <= roundings[-1], (n, c, kernel.residuals_px[c, n],
                                                                                     residuals[-1])
        rms = float(np.sqrt(np.mean(np.square(residuals))))
        assert abs(kernel.reprojection_px[n] - rms) <= max(roundings), (n, kernel.reprojection_px[n], rms)


def assert_kept_promise(kernel: Triangulation, pixels, cameras, used_in, *, min_views, refine, iterations,
                        well_posed=None) -> dict:
    """The kernel's ``_solve`` result against the reference's on the same input, as the module docstring says: the
    same decisions away from their thresholds, numbers within :func:`promise`; the points not ``well_posed`` (N,)
    and those on a threshold self-consistent. Returns what was checked (counts, and the worst difference over its
    tolerance)."""
    kwargs = dict(min_views=min_views, refine=refine, iterations=iterations)
    reference, before, used_before = _reference_solve(pixels, cameras, used_in, **kwargs)
    previous = _reference_points(pixels, cameras, used_in, min_views=min_views, refine=refine and iterations > 1,
                                 iterations=iterations - 1)[0]
    bound = promise(pixels, cameras, used_before, before, refine=refine, iterations=iterations, previous=previous)
    n_points = pixels.shape[1]
    well_posed = np.ones(n_points, bool) if well_posed is None else np.asarray(well_posed, bool)
    # Behind a camera or not: undecided within the point's tolerance of a camera's plane (depth errs as the point).
    on_a_plane = np.isfinite(bound.depth_m) & (np.abs(bound.depth_m) <= bound.point_m)
    decided = well_posed & ~on_a_plane
    np.testing.assert_array_equal(kernel.used[:, decided], reference.used[:, decided])
    np.testing.assert_array_equal(np.isnan(kernel.points_in_world[decided]),
                                  np.isnan(reference.points_in_world[decided]))
    # On a plane, the kernel's point (if it kept one) is the reference's before the check.
    compare_to = np.where((well_posed & on_a_plane)[:, None], before, reference.points_in_world)
    both = well_posed & np.isfinite(kernel.points_in_world).all(axis=1) & np.isfinite(compare_to).all(axis=1)
    difference_m = np.where(both, np.linalg.norm(np.nan_to_num(kernel.points_in_world - compare_to), axis=1), 0.0)
    over = difference_m / bound.point_m
    worst = int(np.argmax(np.where(both, over, -1.0))) if n_points else 0
    assert (difference_m[both] <= bound.point_m[both]).all(), (
        "point", worst, difference_m[worst], bound.point_m[worst], reference.n_views[worst],
        reference.reprojection_px[worst], compare_to[worst])
    checked = decided & both
    np.testing.assert_array_equal(np.isnan(kernel.residuals_px[:, checked]),
                                  np.isnan(reference.residuals_px[:, checked]))
    difference_px = np.abs(kernel.residuals_px - reference.residuals_px)[:, checked]
    allowed_px = bound.residual_px(difference_m)[:, checked]
    finite = np.isfinite(difference_px)
    assert (difference_px[finite] <= allowed_px[finite]).all(), (
        "residual", np.max(difference_px[finite] - allowed_px[finite], initial=0.0))
    difference_rms = np.abs(kernel.reprojection_px - reference.reprojection_px)[checked]
    assert (difference_rms <= np.where(finite, allowed_px, 0.0).max(axis=0, initial=0.0)).all(), "rms"
    # The covariance: defined or not as the reference's away from the cond limit, entries within their bound.
    defined = checked & ~bound.covariance_undecided()
    np.testing.assert_array_equal(np.isnan(kernel.covariance[defined]), np.isnan(reference.covariance[defined]))
    covariance = defined & np.isfinite(reference.covariance).all(axis=(1, 2))
    difference_cov = np.abs(kernel.covariance - reference.covariance).max(axis=(1, 2))[covariance]
    allowed_cov = bound.covariance_abs(difference_m)[covariance]
    assert (difference_cov <= allowed_cov).all(), ("covariance", np.max(difference_cov / allowed_cov, initial=0.0))
    assert_self_consistent(kernel, pixels, cameras, used_in, ~checked, min_views=min_views)
    return dict(decided=int(decided.sum()), checked=int(checked.sum()), points=n_points,
                refine=refine and iterations > 0,
                worst_point=float(np.max(over[both], initial=0.0)),
                worst_residual=float(np.max(np.where(finite, difference_px / allowed_px, 0.0), initial=0.0)),
                worst_covariance=float(np.max(difference_cov / allowed_cov, initial=0.0)))


def consistent_choices(pixels, cameras, *, gate_px=3.0, min_views=2, required=(), max_sigma_m=None, anchors=(),
                       anchored=None) -> list[set[tuple[bool, ...]]]:
    """The subsets :func:`triangulate_consistent` may choose for each point when every comparison within its rounding
    margin may go either way (one subset where the choice is decided), by its rules written out point by point on
    the reference's linear solutions: the largest subsets first; a subset must see the point, hold every required
    view that does, and (for an anchored point) an anchor view; it passes when its point is in front of its cameras,
    every residual is within the gate and (with max_sigma_m) the point is pinned down; the lowest RMS of the largest
    passing size wins; with none, the required views, if any, or nothing."""
    n_views, n_points = pixels.shape[:2]
    seen = np.isfinite(pixels).all(axis=-1)
    need_anchor = np.ones(n_points, bool) if anchored is None else np.asarray(anchored, bool).reshape(n_points)
    anchor_set, required_set = set(anchors), set(required)
    outcomes: list[set[tuple[bool, ...]]] = [set() for _ in range(n_points)]
    settled = np.zeros(n_points, bool)  # a size had a subset that surely passes: no smaller size is tried
    undistorted = np.stack([cam.undistort(pixels[c]) for c, cam in enumerate(cameras)])  # once, not per subset
    for size in range(n_views, min_views - 1, -1):
        level = [dict() for _ in range(n_points)]  # subset -> (surely passes, rms, margin)
        for subset in itertools.combinations(range(n_views), size):
            views = list(subset)
            eligible = [n for n in range(n_points)
                        if not settled[n] and seen[views, n].all()
                        and not any(seen[r, n] and r not in subset for r in required_set)
                        and not (anchor_set and not anchor_set & set(subset) and need_anchor[n])]
            if not eligible:
                continue
            mask = np.zeros(n_views, bool)
            mask[views] = True
            sub_pixels, usable = pixels[:, eligible], seen[:, eligible] & mask[:, None]
            trial, before, used_before = _reference_solve(sub_pixels, cameras, usable, min_views=min_views,
                                                          refine=False, iterations=0,
                                                          undistorted=undistorted[:, eligible])
            bound = promise(sub_pixels, cameras, used_before, before, refine=False, iterations=0,
                            undistorted=undistorted[:, eligible])
            margin_px = bound.residual_px(bound.point_m)[views]  # (size, n)
            residuals = trial.residuals_px[views]
            sigma = _largest_sigma(trial.covariance)
            covariance_undecided = bound.covariance_undecided()
            # sigma^2 is the largest eigenvalue of the covariance, which moves by at most 3 times its entries' bound
            # (Weyl, and the Frobenius norm of a 3x3 matrix).
            with np.errstate(invalid="ignore"):  # no sigma: the subset fails, below
                sigma_margin = 3.0 * bound.covariance_abs(bound.point_m) / (2.0 * sigma)
            for j, n in enumerate(eligible):
                if np.isfinite(bound.depth_m[j]) and abs(bound.depth_m[j]) <= bound.point_m[j]:
                    sure, fails = False, False  # in front of its cameras or behind one: undecided
                else:
                    fails = not np.isfinite(trial.points_in_world[j]).all()
                    sure = not fails
                if not fails:
                    fails = bool((residuals[:, j] > gate_px + margin_px[:, j]).any())
                    sure = sure and bool((residuals[:, j] <= gate_px - margin_px[:, j]).all())
                if not fails and max_sigma_m is not None:
                    if covariance_undecided[j]:
                        sure = False
                    elif not np.isfinite(sigma[j]):
                        fails = True
                    else:
                        fails = sigma[j] > max_sigma_m + sigma_margin[j]
                        sure = sure and sigma[j] <= max_sigma_m - sigma_margin[j]
                if not fails:
                    rms = float(trial.reprojection_px[j])
                    rms = rms if np.isfinite(rms) else -np.inf  # in front after all: it could win
                    level[n][tuple(bool(m) for m in mask)] = (sure, rms, float(np.max(margin_px[:, j])))
        for n in range(n_points):
            if settled[n] or not level[n]:
                continue
            sure = [rms + margin for ok, rms, margin in level[n].values() if ok]
            if sure:
                best = min(sure)
                outcomes[n] |= {s for s, (_, rms, margin) in level[n].items() if rms - margin <= best}
                settled[n] = True
            else:
                outcomes[n] |= set(level[n])  # each may pass or fail: this size or a smaller one
    for n in np.flatnonzero(~settled):
        outcomes[n].add(tuple(bool(seen[c, n] and c in required_set) for c in range(n_views)))
    return outcomes


def recorded_final_subsets(monkeypatch, pixels, cameras, **options):
    """triangulate_consistent (the subset kernel, then the refined solve), and the subsets (V, N) it gave the last
    solve, the refined one."""
    calls = []

    def recording(pixels_, cameras_, used_, **kwargs):
        calls.append(np.array(used_, bool))
        return _solve(pixels_, cameras_, used_, **kwargs)

    monkeypatch.setattr(tri_module, "_solve", recording)
    result = triangulate_consistent(pixels, cameras, **options)
    monkeypatch.setattr(tri_module, "_solve", _solve)
    return result, calls[-1]


def reference_consistent_subsets(pixels, cameras, *, gate_px=3.0, min_views=2, required=(), max_sigma_m=None,
                                 anchors=(), anchored=None, refine=True) -> np.ndarray:
    """The subsets (V, N) triangulate_consistent chose before its search became a kernel: the NumPy loop over
    itertools.combinations, each subset's points solved linearly by the reference solve."""
    pixels = np.asarray(pixels, np.float64)
    n_views, n_points = pixels.shape[:2]
    seen = np.isfinite(pixels).all(axis=-1)
    required_mask = np.zeros(n_views, bool)
    required_mask[list(required)] = True
    anchor_set = {int(a) for a in anchors}
    need_anchor = np.ones(n_points, bool) if anchored is None else np.asarray(anchored, bool).reshape(n_points)
    best_used = np.zeros((n_views, n_points), bool)
    best_size = np.zeros(n_points, np.int64)
    best_error = np.full(n_points, np.inf)
    for size in range(n_views, min_views - 1, -1):
        open_points = best_size == 0
        if not open_points.any():
            break
        for subset in itertools.combinations(range(n_views), size):
            unanchored = bool(anchor_set) and not anchor_set & set(subset)
            if unanchored and need_anchor.all():
                continue
            mask = np.zeros(n_views, bool)
            mask[list(subset)] = True
            usable = seen & mask[:, None]
            ok = (open_points & usable[list(subset)].all(axis=0)
                  & ~(seen & required_mask[:, None] & ~mask[:, None]).any(axis=0))
            if unanchored:
                ok &= ~need_anchor
            if not ok.any():
                continue
            trial = reference_solve(pixels[:, ok], cameras, usable[:, ok], min_views=min_views, refine=False,
                                    iterations=0)
            residual = np.where(trial.used, trial.residuals_px, 0.0)
            passed = (residual <= gate_px).all(axis=0) & np.isfinite(trial.points_in_world).all(axis=1)
            if max_sigma_m is not None:
                passed &= _largest_sigma(trial.covariance) <= max_sigma_m
            better = passed & (trial.reprojection_px < best_error[ok])
            idx = np.flatnonzero(ok)[better]
            best_used[:, idx] = trial.used[:, better]
            best_error[idx] = trial.reprojection_px[better]
            best_size[idx] = size
    fallback = best_size == 0
    if fallback.any() and required_mask.any():
        best_used[:, fallback] = seen[:, fallback] & required_mask[:, None]
    return best_used


def assert_consistent_subsets_kept_promise(monkeypatch, pixels, cameras, options) -> dict:
    """The kernel's triangulate_consistent against the reference's: the subset of each point decided where the
    reference's choice is (and the same as the reference's), one it may choose where not; the final solve on the
    kernel's subsets as :func:`assert_kept_promise` says."""
    kernel, kernel_subsets = recorded_final_subsets(monkeypatch, pixels, cameras, **options)
    reference_subsets = reference_consistent_subsets(pixels, cameras, **options)
    outcomes = consistent_choices(pixels, cameras, **options)
    decided = np.array([len(o) == 1 for o in outcomes])
    for n, possible in enumerate(outcomes):
        assert tuple(bool(m) for m in kernel_subsets[:, n]) in possible, (n, kernel_subsets[:, n], possible)
        assert tuple(bool(m) for m in reference_subsets[:, n]) in possible, (n, reference_subsets[:, n], possible)
        if decided[n]:
            # The rules written out agree with triangulate_consistent on the reference, and the kernel with both.
            np.testing.assert_array_equal(reference_subsets[:, n], np.array(next(iter(possible))), err_msg=str(n))
            np.testing.assert_array_equal(kernel_subsets[:, n], reference_subsets[:, n], err_msg=str(n))
    min_views = options.get("min_views", 2)
    stats = assert_kept_promise(kernel, pixels, cameras, kernel_subsets, min_views=min_views,
                                refine=options.get("refine", True), iterations=3)
    return dict(stats, decided=int(decided.sum()))


# --- the kernel against the reference ---------------------------------------------------------------------------------

@pytest.mark.parametrize("n_views", range(2, 9))
@pytest.mark.parametrize("refine, iterations, min_views", [(True, 3, 2), (False, 0, 2), (True, 1, 3), (True, 8, 2)])
def test_kernel_matches_the_reference_on_random_rigs(n_views, refine, iterations, min_views):
    rng = np.random.default_rng(100 * n_views + iterations + min_views)
    kwargs = dict(min_views=min_views, refine=refine, iterations=iterations)
    compared = total = 0
    for _ in range(4):
        cameras = random_rig(rng, n_views)
        pixels = random_pixels(rng, cameras, 12 if SMALL else 40)
        used = np.isfinite(pixels).all(axis=-1) & (rng.random(pixels.shape[:2]) < 0.9)
        well_posed = None
        if refine:
            # Gauss-Newton from a linear solution tens of pixels off (views that cannot agree) or behind a camera
            # (rays that meet behind it: no linear RMS) can wander off chaotically, and the two rounding-noise
            # trajectories part: there only self-consistency is promised. The consistent subsets only ever refine
            # views within the gate.
            linear = reference_solve(pixels, cameras, used, min_views=min_views, refine=False, iterations=0)
            refined = reference_solve(pixels, cameras, used, **kwargs)
            enough = (used & np.isfinite(pixels).all(axis=-1)).sum(axis=0) >= min_views
            well_posed = ~enough | ((linear.reprojection_px <= 10.0) & (refined.reprojection_px <= 10.0))
        stats = assert_kept_promise(_solve(pixels, cameras, used, **kwargs), pixels, cameras, used,
                                    well_posed=well_posed, **kwargs)
        compared, total = compared + stats["decided"], total + stats["points"]
    # The others' views disagree (eight views of a point often hold a wrong one, see random_pixels): about half of
    # them with six to eight views.
    assert compared >= 0.4 * total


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
        stats = assert_kept_promise(_solve(*args, **kwargs), *args, **kwargs)
        assert stats["checked"] >= 0.9 * (used[:n_views].sum(axis=0) >= 2).sum()
    # For points seen by three or four views the promise is some nanometres, what the offline accuracy figures can
    # rest on: the step tolerance, plus rounding below it. (The front pair alone leaves depth ten times less
    # certain, and its rounding a hundred times.)
    reference, before, used_before = _reference_solve(pixels, cameras, used, **kwargs)
    previous = _reference_points(pixels, cameras, used, min_views=2, refine=True, iterations=2)[0]
    bound = promise(pixels, cameras, used_before, before, refine=True, iterations=3, previous=previous)
    three = reference.n_views >= 3
    assert three.sum() > 100 and (bound.point_m[three] < 1e-8).all(), bound.point_m[three].max()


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
    # 5 mm in front of camera 0, on its axis: in front, however close (camera 1 sees it 16000 px off its image).
    at_the_lens = cameras[0].centre_in_world + 0.005 * cameras[0].R[2]
    cases.append(np.stack([cam.project(at_the_lens[None]) for cam in cameras]))
    for pixels in cases:
        used = np.isfinite(pixels).all(axis=-1)
        for refine in (True, False):
            kwargs = dict(min_views=2, refine=refine, iterations=3)
            kernel = _solve(pixels, cameras, used, **kwargs)
            assert_kept_promise(kernel, pixels, cameras, used, **kwargs)
    np.testing.assert_allclose(kernel.points_in_world[0], at_the_lens, atol=1e-12)
    assert kernel.used.all()
    # Two cameras 0.1 mm apart: nearly parallel rays, cond(J^T J) about 7e9, below the 1e12 limit however it rounds:
    # the covariance is defined (and huge along the rays).
    near = dataclasses.replace(cameras[0], name="near", translation=cameras[0].translation + [1e-4, 0.0, 0.0])
    pixels = np.stack([cam.project(point) for cam in (cameras[0], near)])
    used = np.ones((2, 1), bool)
    kwargs = dict(min_views=2, refine=True, iterations=3)
    kernel = _solve(pixels, [cameras[0], near], used, **kwargs)
    assert_kept_promise(kernel, pixels, [cameras[0], near], used, **kwargs)
    assert np.isfinite(kernel.covariance).all() and _largest_sigma(kernel.covariance)[0] > 10.0
    # Two cameras at the same place: the rays are parallel, the covariance is undefined (cond > 1e12). The two
    # views' Jacobians are the same numbers, so J^T J is singular to its rounding on any CPU.
    twins = [cameras[0], cameras[0].with_name("twin")]
    pixels = np.stack([cameras[0].project(point)] * 2)
    used = np.ones((2, 1), bool)
    kernel = _solve(pixels, twins, used, min_views=2, refine=True, iterations=3)
    reference = reference_solve(pixels, twins, used, min_views=2, refine=True, iterations=3)
    np.testing.assert_array_equal(kernel.used, reference.used)
    assert np.isnan(kernel.covariance).all() and np.isnan(reference.covariance).all()
    assert_self_consistent(kernel, pixels, twins, used, np.ones(1, bool), min_views=2)


def test_undistortion_kernel_matches_the_camera():
    rng = np.random.default_rng(11)
    cameras = random_rig(rng, 6)
    pixels = rng.uniform([0, 0], [320, 240], size=(6, 50, 2))
    pixels[:, :5] = np.nan
    normalised = _undistort_kernel(pixels, _camera_parameters(cameras))
    for c, cam in enumerate(cameras):
        # Both run Newton to a step below _UNDISTORT_TOLERANCE (1e-15) from coordinates below 1; quadratic
        # convergence leaves each at its rounding, a few ulp (2.2e-16 each) of the lens model's residual divided by
        # its Jacobian, which stays above 0.7 over the image for these lenses. 1e-14 is ten times the sum.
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
    n_points = 10 if SMALL else 25
    decided = total = 0
    for trial in range(6):
        cameras = random_rig(rng, n_views)
        pixels = random_pixels(rng, cameras, n_points)
        options = [dict(), dict(gate_px=2.0, anchors=(0, 1)), dict(required=(0,), max_sigma_m=0.05),
                   dict(anchors=(0,), anchored=rng.random(n_points) < 0.5, min_views=2 if n_views < 4 else 3)
                   ][trial % 4]
        stats = assert_consistent_subsets_kept_promise(monkeypatch, pixels, cameras, options)
        decided, total = decided + stats["decided"], total + n_points
    assert decided >= 0.9 * total  # few choices sit on a threshold


def test_consistent_subsets_match_the_reference_to_a_nanometre_in_the_studio(monkeypatch):
    # The server's case: five parts, four views, a tracker now and then on the wrong blob, views that lose a part.
    rng = np.random.default_rng(13)
    cameras = list(studio_rig((320, 240), 4).cameras)
    decided = total = 0
    for _ in range(40):
        points = rng.uniform([-0.8, -0.6, 0.05], [0.8, 0.6, 1.9], size=(5, 3))
        pixels = np.stack([cam.project(points) for cam in cameras]) + rng.normal(0.0, 0.7, size=(4, 5, 2))
        wrong = rng.random((4, 5)) < 0.1
        pixels[wrong] += rng.uniform(-30, 30, size=(wrong.sum(), 2))
        pixels[rng.random((4, 5)) < 0.1] = np.nan
        stats = assert_consistent_subsets_kept_promise(monkeypatch, pixels, cameras, dict(gate_px=3.0, anchors=(0, 1)))
        decided, total = decided + stats["decided"], total + 5
    assert decided >= 0.95 * total
