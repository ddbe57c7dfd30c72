"""Triangulation of tracked 2D points from two or more calibrated views (METHOD.md step 5; paper section 3.3).

Pixels are undistorted (:meth:`vhcap.calib.Camera.undistort`) and the point is found by the linear DLT on the
normalised image coordinates, then refined by Gauss-Newton on the pixel reprojection error (through the full camera
model, distortion included). The maths runs in numba kernels (:func:`_solve_kernel`) on the cameras' parameters
packed once per camera tuple; the tests keep the vectorised numpy version it replaced as the reference. Every
function takes any number of views >= 2; a view whose pixel is NaN does not count.

:func:`triangulate` also gives the point's covariance from the reprojection Jacobian, ``sigma_px^2 (J^T J)^-1``: the
two front cameras of the studio, 0.7 m apart at 4 m, leave the depth about ten times less certain than the lateral
position (one pixel of disparity is some 8 cm of depth), which the covariance says and the Kalman filter uses.

:func:`triangulate_consistent` picks, per point, the largest set of views whose observations agree (every view's
reprojection error below a gate), so that a tracker that latched onto the wrong blob in one view does not pull the
point away; among sets of the same size the one with the lowest error wins.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numba
import numpy as np
import numpy.typing as npt

from vhcap.calib import Camera
from vhcap.calib.camera import (  # Camera.undistort's, kept in step
    UNDISTORT_MAX_ITERATIONS,
    UNDISTORT_TOLERANCE,
)


class TriangulationError(ValueError):
    """Bad triangulation input (shapes, fewer than two cameras)."""


@dataclass(frozen=True)
class Triangulation:
    """Triangulated points, N of them, from V views."""

    points_in_world: npt.NDArray[np.float64]  # (N, 3), nan where fewer than min_views views were usable, or the
    # point would lie behind one of its cameras
    reprojection_px: npt.NDArray[np.float64]  # (N,) RMS reprojection error over the views used
    residuals_px: npt.NDArray[np.float64]  # (V, N) per-view reprojection error, nan for views not used
    used: npt.NDArray[np.bool_]  # (V, N) the views each point was triangulated from
    covariance: npt.NDArray[np.float64]  # (N, 3, 3) for one pixel of noise per coordinate; nan where no point

    @property
    def n_views(self) -> npt.NDArray[np.int64]:
        return self.used.sum(axis=0)


def triangulate(pixels_uv: npt.ArrayLike, cameras: Sequence[Camera], *, min_views: int = 2, refine: bool = True,
                iterations: int = 3) -> Triangulation:
    """Triangulate N points seen in V views.

    pixels_uv: ndarray of shape (V, N, 2) or (V, 2), (u, v) distorted pixels, NaN where a view does not see the point.
    Returns a :class:`Triangulation`; points with fewer than ``min_views`` usable views are NaN.
    """
    pixels, squeeze = _check(pixels_uv, cameras, min_views)
    used = np.isfinite(pixels).all(axis=-1)  # (V, N)
    result = _solve(pixels, cameras, used, min_views=min_views, refine=refine, iterations=iterations)
    return _squeezed(result) if squeeze else result


def triangulate_consistent(pixels_uv: npt.ArrayLike, cameras: Sequence[Camera], *, gate_px: float = 3.0,
                           min_views: int = 2, required: Sequence[int] = (), refine: bool = True,
                           max_sigma_m: float | None = None, anchors: Sequence[int] = (),
                           anchored: npt.ArrayLike | None = None) -> Triangulation:
    """Like :func:`triangulate`, but each point uses the largest subset of its views (at least ``min_views``, and
    always the views in ``required`` when they see it) whose every reprojection error is below ``gate_px``, and whose
    geometry pins the point down: the largest standard deviation of the point for one pixel of noise must be below
    ``max_sigma_m`` (two cameras facing each other agree on anything along their common axis). With ``anchors``, a
    subset must hold at least one of those views: views that know which part is which (the front views, labelled by
    the GVD decomposition), where the others only follow the 3D prediction and can agree with each other on a wrong
    blob. ``anchored`` (N,) bool says which points need an anchor view (default: all); a point none of the anchor
    views can see (hidden there behind another point) may go without.

    A point whose every candidate subset fails the gate is triangulated from the required views (if they see it) or
    left NaN. For V views this tries at most 2^V subsets per point; V is 2 to 8 here.
    """
    pixels, squeeze = _check(pixels_uv, cameras, min_views)
    n_views, n_points = pixels.shape[:2]
    seen = np.isfinite(pixels).all(axis=-1)
    required_mask = np.zeros(n_views, bool)
    required_mask[list(required)] = True
    anchor_set = set(int(a) for a in anchors)
    need_anchor = np.ones(n_points, bool) if anchored is None else np.asarray(anchored, bool).reshape(n_points)
    anchor_mask = np.zeros(n_views, bool)
    anchor_mask[list(anchor_set)] = True
    parameters = _camera_parameters(cameras)
    normalised = _undistort_kernel(pixels, parameters)  # once per view, not once per subset
    # Larger subsets first: the first passing size is the answer; smaller ones only for points still without one.
    # The linear solution is within a small fraction of a pixel of the optimum for agreeing views; only the winner
    # is refined, below. (One kernel call tries every subset; tests/test_triangulate_kernel.py holds the NumPy loop
    # it replaced.)
    best_used, best_size = _consistent_kernel(
        np.ascontiguousarray(pixels, np.float64), normalised, np.ascontiguousarray(seen), required_mask, anchor_mask,
        np.ascontiguousarray(need_anchor), float(gate_px), int(min_views), max_sigma_m is not None,
        float(max_sigma_m) if max_sigma_m is not None else 0.0, parameters)
    fallback = best_size == 0
    if fallback.any() and required_mask.any():
        best_used[:, fallback] = seen[:, fallback] & required_mask[:, None]
    result = _solve(pixels, cameras, best_used, min_views=min_views, refine=refine, iterations=3,
                    normalised=normalised)
    return _squeezed(result) if squeeze else result


# --- the maths -------------------------------------------------------------------------------------------------------

def _check(pixels_uv, cameras, min_views) -> tuple[np.ndarray, bool]:
    pixels = np.asarray(pixels_uv, np.float64)
    squeeze = pixels.ndim == 2
    if squeeze:
        pixels = pixels[:, None, :]
    if pixels.ndim != 3 or pixels.shape[-1] != 2:
        raise TriangulationError(f"pixels_uv: expected shape (V, N, 2) or (V, 2), got {np.shape(pixels_uv)}")
    if len(cameras) != pixels.shape[0]:
        raise TriangulationError(f"pixels_uv has {pixels.shape[0]} views but {len(cameras)} cameras were given")
    if len(cameras) < 2 or min_views < 2:
        raise TriangulationError(f"triangulation needs at least two views, got {len(cameras)} cameras, "
                                 f"min_views={min_views}")
    return pixels, squeeze


def _solve(pixels: np.ndarray, cameras: Sequence[Camera], used: np.ndarray, *, min_views: int, refine: bool,
           iterations: int, normalised: np.ndarray | None = None) -> Triangulation:
    """Triangulate pixels (V, N, 2) from the views in ``used`` (V, N); ``normalised`` (V, N, 2) are the pixels already
    undistorted by :func:`_undistort_kernel` (callers that solve many subsets undistort once)."""
    parameters = _camera_parameters(cameras)
    pixels = np.ascontiguousarray(pixels, np.float64)
    if normalised is None:
        normalised = _undistort_kernel(pixels, parameters)
    points, residuals, used_out, rms, covariance = _solve_kernel(
        pixels, np.ascontiguousarray(normalised, np.float64), np.ascontiguousarray(used, np.bool_), parameters,
        int(min_views), bool(refine), int(iterations))
    return Triangulation(points_in_world=points, reprojection_px=rms, residuals_px=residuals, used=used_out,
                         covariance=covariance)


# Packed camera parameters, one row per view: R (row-major, 9), t (3), fx, skew, cx, fy, cy, k1, k2, p1, p2, k3.
_N_PARAMETERS = 22
# Keyed by the cameras' ids; the entry holds the cameras, so an id cannot be reused while its entry lives.
_PACKED: dict[tuple[int, ...], tuple[tuple[Camera, ...], np.ndarray]] = {}
_PACKED_MAX = 64


def rays_in_world(pixels_uv: npt.ArrayLike, cameras: Sequence[Camera]) -> npt.NDArray[np.float64]:
    """pixels_uv (V, N, 2) of V views -> (V, N, 3) unit directions in world from each camera's centre through its
    (undistorted) pixels, NaN for NaN pixels: :meth:`vhcap.calib.Camera.rays` for many views in one kernel call."""
    pixels = np.ascontiguousarray(pixels_uv, np.float64)
    if pixels.ndim != 3 or pixels.shape[-1] != 2 or len(pixels) != len(cameras):
        raise TriangulationError(f"rays_in_world: pixels_uv {pixels.shape} do not fit {len(cameras)} views")
    normalised = _undistort_kernel(pixels, _camera_parameters(cameras))
    directions = np.concatenate([normalised, np.ones_like(normalised[..., :1])], axis=-1)
    directions /= np.linalg.norm(directions, axis=-1, keepdims=True)
    rotations = np.stack([cam.R for cam in cameras])  # (V, 3, 3); world = R^T d
    return np.einsum("vnj,vjk->vnk", directions, rotations)


def _camera_parameters(cameras: Sequence[Camera]) -> np.ndarray:
    """ndarray of shape (V, 22): the cameras' parameters for the kernels, cached per tuple of cameras (Camera is
    frozen with read-only arrays, so a packing stays valid)."""
    key = tuple(id(cam) for cam in cameras)
    hit = _PACKED.get(key)
    if hit is not None and all(a is b for a, b in zip(hit[0], cameras)):
        return hit[1]
    packed = np.zeros((len(cameras), _N_PARAMETERS))
    for c, cam in enumerate(cameras):
        packed[c, 0:9] = cam.R.ravel()
        packed[c, 9:12] = cam.translation
        packed[c, 12:17] = cam.matrix[0, 0], cam.matrix[0, 1], cam.matrix[0, 2], cam.matrix[1, 1], cam.matrix[1, 2]
        packed[c, 17:22] = cam.distortions
    packed.setflags(write=False)
    if len(_PACKED) >= _PACKED_MAX:  # a rig changes rarely; forgetting everything is simplest (and thread-safe)
        _PACKED.clear()
    _PACKED[key] = (tuple(cameras), packed)
    return packed


# --- kernels ---------------------------------------------------------------------------------------------------------
# error_model="numpy": a point on a camera's z = 0 plane projects to inf/nan, as in Camera.project, instead of raising.

_JACOBIAN_EPS = 1e-6  # forward differences through the full camera model: the function is smooth, eps is a micrometre
_STEP_TOLERANCE_M = 1e-9


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _undistort_kernel(pixels_uv, parameters):
    """pixels_uv (V, N, 2) -> normalised (V, N, 2), (x/z, y/z) undistorted; Camera.undistort's Newton iteration, run
    per point (NaN pixels give NaN)."""
    n_views, n_points = pixels_uv.shape[0], pixels_uv.shape[1]
    out = np.empty((n_views, n_points, 2))
    for c in range(n_views):
        fx, skew, cx = parameters[c, 12], parameters[c, 13], parameters[c, 14]
        fy, cy = parameters[c, 15], parameters[c, 16]
        k1, k2, p1, p2 = parameters[c, 17], parameters[c, 18], parameters[c, 19], parameters[c, 20]
        k3 = parameters[c, 21]
        distorted = k1 != 0.0 or k2 != 0.0 or p1 != 0.0 or p2 != 0.0 or k3 != 0.0
        for n in range(n_points):
            target_y = (pixels_uv[c, n, 1] - cy) / fy
            target_x = (pixels_uv[c, n, 0] - cx - skew * target_y) / fx
            x, y = target_x, target_y
            if distorted:
                for _ in range(UNDISTORT_MAX_ITERATIONS):
                    r2 = x * x + y * y
                    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
                    radial_slope = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)
                    residual_x = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - target_x
                    residual_y = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - target_y
                    dxd_dx = radial + 2.0 * x * x * radial_slope + 2.0 * p1 * y + 6.0 * p2 * x
                    dyd_dy = radial + 2.0 * y * y * radial_slope + 6.0 * p1 * y + 2.0 * p2 * x
                    cross = 2.0 * x * y * radial_slope + 2.0 * p1 * x + 2.0 * p2 * y
                    determinant = dxd_dx * dyd_dy - cross * cross
                    step_x = (dyd_dy * residual_x - cross * residual_y) / determinant
                    step_y = (dxd_dx * residual_y - cross * residual_x) / determinant
                    x -= step_x
                    y -= step_y
                    if not abs(step_x) > UNDISTORT_TOLERANCE and not abs(step_y) > UNDISTORT_TOLERANCE:
                        break  # nan steps, where the model folds over, count as done (as in Camera.undistort)
            out[c, n, 0] = x
            out[c, n, 1] = y
    return out


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _project_one(parameters, c, px, py, pz):
    """Camera.project of one world point through view c -> (u, v, depth)."""
    xc = parameters[c, 0] * px + parameters[c, 1] * py + parameters[c, 2] * pz + parameters[c, 9]
    yc = parameters[c, 3] * px + parameters[c, 4] * py + parameters[c, 5] * pz + parameters[c, 10]
    zc = parameters[c, 6] * px + parameters[c, 7] * py + parameters[c, 8] * pz + parameters[c, 11]
    x = xc / zc
    y = yc / zc
    k1, k2, p1, p2, k3 = parameters[c, 17], parameters[c, 18], parameters[c, 19], parameters[c, 20], parameters[c, 21]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = x * y
    distorted_x = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
    distorted_y = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
    u = parameters[c, 12] * distorted_x + parameters[c, 13] * distorted_y + parameters[c, 14]
    v = parameters[c, 15] * distorted_y + parameters[c, 16]
    return u, v, zc


@numba.njit(cache=True, nogil=True, error_model="numpy", inline="always")
def _jacobian_one(parameters, c, px, py, pz, jacobian):
    """d pixel / d point of view c, into jacobian (2, 3), by forward differences; returns the point's (u, v)."""
    u0, v0, _ = _project_one(parameters, c, px, py, pz)
    u, v, _ = _project_one(parameters, c, px + _JACOBIAN_EPS, py, pz)
    jacobian[0, 0] = (u - u0) / _JACOBIAN_EPS
    jacobian[1, 0] = (v - v0) / _JACOBIAN_EPS
    u, v, _ = _project_one(parameters, c, px, py + _JACOBIAN_EPS, pz)
    jacobian[0, 1] = (u - u0) / _JACOBIAN_EPS
    jacobian[1, 1] = (v - v0) / _JACOBIAN_EPS
    u, v, _ = _project_one(parameters, c, px, py, pz + _JACOBIAN_EPS)
    jacobian[0, 2] = (u - u0) / _JACOBIAN_EPS
    jacobian[1, 2] = (v - v0) / _JACOBIAN_EPS
    return u0, v0


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _solve_3x3(a, b, x):
    """LU with partial pivoting (LAPACK's gesv, for 3x3) of a copy of a: x = a^-1 b; returns det(a)."""
    m = a.copy()
    rhs = b.copy()
    det = 1.0
    for k in range(3):
        pivot = k
        for i in range(k + 1, 3):
            if abs(m[i, k]) > abs(m[pivot, k]):
                pivot = i
        if pivot != k:
            det = -det
            for j in range(3):
                m[k, j], m[pivot, j] = m[pivot, j], m[k, j]
            rhs[k], rhs[pivot] = rhs[pivot], rhs[k]
        det *= m[k, k]
        for i in range(k + 1, 3):
            factor = m[i, k] / m[k, k]
            for j in range(k + 1, 3):
                m[i, j] -= factor * m[k, j]
            rhs[i] -= factor * rhs[k]
    for i in range(2, -1, -1):
        s = rhs[i]
        for j in range(i + 1, 3):
            s -= m[i, j] * x[j]
        x[i] = s / m[i, i]
    return det


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _solve_kernel(pixels_uv, normalised, used_in, parameters, min_views, refine, iterations):
    """DLT on the undistorted normalised coordinates, Gauss-Newton on the pixel error, the behind-camera check,
    residuals and covariance, for all N points from the views in used_in (V, N).

    Returns points_in_world (N, 3), residuals_px (V, N), used (V, N), reprojection_px (N,), covariance (N, 3, 3)."""
    n_views, n_points = pixels_uv.shape[0], pixels_uv.shape[1]
    used = np.zeros((n_views, n_points), np.bool_)
    enough = np.zeros(n_points, np.bool_)
    for n in range(n_points):
        count = 0
        for c in range(n_views):
            if used_in[c, n] and np.isfinite(pixels_uv[c, n, 0]) and np.isfinite(pixels_uv[c, n, 1]):
                used[c, n] = True
                count += 1
        if count >= min_views:
            enough[n] = True
        else:
            for c in range(n_views):
                used[c, n] = False
    points = np.full((n_points, 3), np.nan)
    # DLT: x P3 - P1 = 0, y P3 - P2 = 0 for each view, P = [R | t]; rows of views not used stay zero.
    rows = np.zeros((2 * n_views, 4))
    for n in range(n_points):
        if not enough[n]:
            continue
        rows[:] = 0.0
        finite = True
        for c in range(n_views):
            if not used[c, n]:
                continue
            for axis in range(2):
                xy = normalised[c, n, axis]
                for j in range(4):
                    third = parameters[c, 6 + j] if j < 3 else parameters[c, 11]
                    own = parameters[c, 3 * axis + j] if j < 3 else parameters[c, 9 + axis]
                    rows[2 * c + axis, j] = xy * third - own
        # Row scaling does not change the null space; normalising keeps the SVD well conditioned.
        for r in range(2 * n_views):
            norm = np.sqrt(rows[r, 0] ** 2 + rows[r, 1] ** 2 + rows[r, 2] ** 2 + rows[r, 3] ** 2)
            norm = max(norm, 1e-300)
            for j in range(4):
                rows[r, j] /= norm
                if not np.isfinite(rows[r, j]):
                    finite = False
        if not finite:
            continue  # an undistortion that diverged: no point
        _, _, vt = np.linalg.svd(rows)
        for i in range(3):
            points[n, i] = vt[3, i] / vt[3, 3]
    jacobian = np.zeros((2, 3))
    jtj = np.zeros((3, 3))
    jtr = np.zeros(3)
    step = np.zeros((n_points, 3))
    if refine:
        for _ in range(iterations):
            largest = -1.0  # max |step| over the points, nan ignored (np.nanmax)
            for n in range(n_points):
                if not enough[n]:
                    continue
                jtj[:] = 0.0
                jtr[:] = 0.0
                for c in range(n_views):
                    if not used[c, n]:
                        continue
                    u, v = _jacobian_one(parameters, c, points[n, 0], points[n, 1], points[n, 2], jacobian)
                    ru = pixels_uv[c, n, 0] - u
                    rv = pixels_uv[c, n, 1] - v
                    for i in range(3):
                        for j in range(3):
                            jtj[i, j] += jacobian[0, i] * jacobian[0, j] + jacobian[1, i] * jacobian[1, j]
                        jtr[i] += jacobian[0, i] * ru + jacobian[1, i] * rv
                x = step[n]
                det = _solve_3x3(jtj, jtr, x)
                if not abs(det) > 1e-30:
                    x[:] = 0.0
                for i in range(3):
                    points[n, i] += x[i]
                    if abs(x[i]) > largest:
                        largest = abs(x[i])
            if 0.0 <= largest < _STEP_TOLERANCE_M:
                break  # over all points at once, as the vectorised reference does
    # A point behind a camera that sees it is no intersection of its rays (two rays diverging from a wrong pairing
    # meet behind the cameras, or nearly at infinity).
    for n in range(n_points):
        if not (np.isfinite(points[n, 0]) and np.isfinite(points[n, 1]) and np.isfinite(points[n, 2])):
            continue
        for c in range(n_views):
            if used[c, n]:
                _, _, depth = _project_one(parameters, c, points[n, 0], points[n, 1], points[n, 2])
                if depth <= 0.0:
                    points[n, :] = np.nan
                    used[:, n] = False
                    enough[n] = False
                    break
    residuals = np.full((n_views, n_points), np.nan)
    rms = np.full(n_points, np.nan)
    covariance = np.full((n_points, 3, 3), np.nan)
    for n in range(n_points):
        if not enough[n]:
            continue
        jtj[:] = 0.0
        squared = 0.0
        count = 0
        for c in range(n_views):
            if not used[c, n]:
                continue
            u, v = _jacobian_one(parameters, c, points[n, 0], points[n, 1], points[n, 2], jacobian)
            residual = np.sqrt((u - pixels_uv[c, n, 0]) ** 2 + (v - pixels_uv[c, n, 1]) ** 2)
            residuals[c, n] = residual
            if np.isnan(residual):
                residual = 0.0  # np.nan_to_num, as the reference's RMS
            squared += residual * residual
            count += 1
            for i in range(3):
                for j in range(3):
                    jtj[i, j] += jacobian[0, i] * jacobian[0, j] + jacobian[1, i] * jacobian[1, j]
        rms[n] = np.sqrt(squared / count)
        if np.isfinite(jtj).all() and np.linalg.cond(jtj) < 1e12:
            covariance[n] = np.linalg.inv(jtj)
    return points, residuals, used, rms, covariance


@numba.njit(cache=True, nogil=True, error_model="numpy")
def _consistent_kernel(pixels_uv, normalised, seen, required_mask, anchor_mask, need_anchor, gate_px, min_views,
                       use_sigma, max_sigma, parameters):
    """triangulate_consistent's subset search: for sizes from all views down to ``min_views``, every subset of that
    size in itertools.combinations' order, the linear solution of each point still without a passing subset of a
    larger size (see triangulate_consistent for which subsets a point may take and when one passes); the lowest RMS
    of a size wins. Returns the chosen views (V, N) bool and each point's subset size (N,), 0 where none passed."""
    n_views, n_points = seen.shape[0], seen.shape[1]
    best_used = np.zeros((n_views, n_points), np.bool_)
    best_size = np.zeros(n_points, np.int64)
    best_error = np.full(n_points, np.inf)
    has_anchors = False
    for c in range(n_views):
        has_anchors = has_anchors or anchor_mask[c]
    every_needs_anchor = True
    for n in range(n_points):
        every_needs_anchor = every_needs_anchor and need_anchor[n]
    subset = np.zeros(n_views, np.int64)
    mask = np.zeros(n_views, np.bool_)
    trial_used = np.zeros((n_views, n_points), np.bool_)
    ok = np.zeros(n_points, np.bool_)
    open_points = np.zeros(n_points, np.bool_)
    for size in range(n_views, min_views - 1, -1):
        any_open = False
        for n in range(n_points):
            open_points[n] = best_size[n] == 0
            any_open = any_open or open_points[n]
        if not any_open:
            break
        for i in range(size):
            subset[i] = i
        while True:
            mask[:] = False
            anchored = False
            for i in range(size):
                mask[subset[i]] = True
                anchored = anchored or anchor_mask[subset[i]]
            unanchored = has_anchors and not anchored
            if not (unanchored and every_needs_anchor):
                any_ok = False
                for n in range(n_points):
                    # The subset must see the point with every view, hold every required view that sees it, and an
                    # anchor view where the point needs one.
                    good = open_points[n] and not (unanchored and need_anchor[n])
                    for i in range(size):
                        good = good and seen[subset[i], n]
                    for c in range(n_views):
                        good = good and not (seen[c, n] and required_mask[c] and not mask[c])
                    ok[n] = good
                    for c in range(n_views):
                        trial_used[c, n] = good and mask[c]
                    any_ok = any_ok or good
                if any_ok:
                    points, residuals, used, rms, covariance = _solve_kernel(pixels_uv, normalised, trial_used,
                                                                             parameters, min_views, False, 0)
                    for n in range(n_points):
                        if not ok[n]:
                            continue
                        passed = np.isfinite(points[n, 0]) and np.isfinite(points[n, 1]) and np.isfinite(points[n, 2])
                        for c in range(n_views):
                            if used[c, n] and not residuals[c, n] <= gate_px:
                                passed = False
                        if passed and use_sigma:
                            passed = _largest_sigma_one(covariance[n]) <= max_sigma
                        if passed and rms[n] < best_error[n]:
                            for c in range(n_views):
                                best_used[c, n] = used[c, n]
                            best_error[n] = rms[n]
                            best_size[n] = size
            # the next subset of this size, in lexicographic order
            i = size - 1
            while i >= 0 and subset[i] == n_views - size + i:
                i -= 1
            if i < 0:
                break
            subset[i] += 1
            for j in range(i + 1, size):
                subset[j] = subset[j - 1] + 1
    return best_used, best_size


@numba.njit(cache=True, nogil=True)
def _largest_sigma_one(covariance):
    """The square root of the largest eigenvalue of one (3, 3) covariance; inf where it is undefined (the point's
    largest standard deviation for one pixel of noise; tests/test_triangulate_kernel.py has the NumPy reference for
    many)."""
    for i in range(3):
        for j in range(3):
            if not np.isfinite(covariance[i, j]):
                return np.inf
    return np.sqrt(max(np.linalg.eigvalsh(covariance)[-1], 0.0))


def _squeezed(t: Triangulation) -> Triangulation:
    return Triangulation(points_in_world=t.points_in_world[0], reprojection_px=t.reprojection_px[0],
                         residuals_px=t.residuals_px[:, 0], used=t.used[:, 0], covariance=t.covariance[0])
