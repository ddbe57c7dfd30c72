"""Triangulation of tracked 2D points from two or more calibrated views (METHOD.md step 5; paper section 3.3).

Pixels are undistorted (:meth:`vhcap.calib.Camera.undistort`) and the point is found by the linear DLT on the
normalised image coordinates, then refined by Gauss-Newton on the pixel reprojection error (through the full camera
model, distortion included). Every function takes any number of views >= 2; a view whose pixel is NaN does not count.

:func:`triangulate` also gives the point's covariance from the reprojection Jacobian, ``sigma_px^2 (J^T J)^-1``: the
two front cameras of the studio, 0.7 m apart at 4 m, leave the depth about ten times less certain than the lateral
position (one pixel of disparity is some 8 cm of depth), which the covariance says and the Kalman filter uses.

:func:`triangulate_consistent` picks, per point, the largest set of views whose observations agree (every view's
reprojection error below a gate), so that a tracker that latched onto the wrong blob in one view does not pull the
point away; among sets of the same size the one with the lowest error wins.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import numpy.typing as npt

from vhcap.calib import Camera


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
    best_used = np.zeros((n_views, n_points), bool)
    best_size = np.zeros(n_points, np.int64)
    best_error = np.full(n_points, np.inf)
    # Larger subsets first: the first passing size is the answer; smaller ones only for points still without one.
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
            # The subset must contain every required view that sees the point, and all its views must see it.
            ok = open_points & usable[list(subset)].all(axis=0) & ~(seen & required_mask[:, None] & ~mask[:, None]).any(0)
            if unanchored:
                ok &= ~need_anchor
            if not ok.any():
                continue
            # The linear solution is within a small fraction of a pixel of the optimum for agreeing views; refine
            # only the winner.
            trial = _solve(pixels[:, ok], cameras, usable[:, ok], min_views=min_views, refine=False, iterations=0)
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
    result = _solve(pixels, cameras, best_used, min_views=min_views, refine=refine, iterations=3)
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
           iterations: int) -> Triangulation:
    n_views, n_points = pixels.shape[:2]
    used = used & np.isfinite(pixels).all(axis=-1)
    enough = used.sum(axis=0) >= min_views
    used = used & enough[None, :]
    # DLT on undistorted normalised coordinates: x P3 - P1 = 0, y P3 - P2 = 0 for each view, P = [R | t].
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
        # Row scaling does not change the null space; normalising keeps the SVD well conditioned.
        a = rows[enough]
        a /= np.maximum(np.linalg.norm(a, axis=-1, keepdims=True), 1e-300)
        _, _, vt = np.linalg.svd(a)
        homogeneous = vt[:, -1]
        with np.errstate(divide="ignore", invalid="ignore"):
            points[enough] = homogeneous[:, :3] / homogeneous[:, 3:4]
    if refine and enough.any():
        for _ in range(iterations):
            step = _gauss_newton_step(points, pixels, cameras, used, enough)
            points[enough] += step[enough]
            if np.nanmax(np.abs(step[enough])) < 1e-9:
                break
    # A point behind a camera that sees it is no intersection of its rays (two rays diverging from a wrong pairing
    # meet behind the cameras, or nearly at infinity).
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
        jacobians[seen, 2 * c: 2 * c + 2] = _projection_jacobian(cam, points[seen])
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


def _projection_jacobian(cam: Camera, points: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """d pixel / d point, ndarray of shape (N, 2, 3), by forward differences through the full camera model (one
    call for the four points of each: the function is smooth and eps is a micrometre)."""
    n = len(points)
    probes = np.concatenate([points[None], points[None] + eps * np.eye(3)[:, None, :]])  # (4, N, 3)
    projected = cam.project(probes.reshape(-1, 3)).reshape(4, n, 2)
    return np.transpose((projected[1:] - projected[0]) / eps, (1, 2, 0))


def _gauss_newton_step(points, pixels, cameras, used, enough) -> np.ndarray:
    n_points = points.shape[0]
    jtj = np.zeros((n_points, 3, 3))
    jtr = np.zeros((n_points, 3))
    for c, cam in enumerate(cameras):
        seen = used[c] & enough
        if not seen.any():
            continue
        jac = _projection_jacobian(cam, points[seen])
        residual = pixels[c, seen] - cam.project(points[seen])
        jtj[seen] += np.einsum("nki,nkj->nij", jac, jac)
        jtr[seen] += np.einsum("nki,nk->ni", jac, residual)
    step = np.zeros((n_points, 3))
    solvable = enough & (np.abs(np.linalg.det(jtj)) > 1e-30)
    if solvable.any():
        step[solvable] = np.linalg.solve(jtj[solvable], jtr[solvable][..., None])[..., 0]
    return step


def _largest_sigma(covariance: np.ndarray) -> np.ndarray:
    """(N, 3, 3) -> (N,) square root of the largest eigenvalue; inf where the covariance is undefined."""
    out = np.full(covariance.shape[0], np.inf)
    good = np.isfinite(covariance).all(axis=(1, 2))
    if good.any():
        out[good] = np.sqrt(np.maximum(np.linalg.eigvalsh(covariance[good])[:, -1], 0.0))
    return out


def _squeezed(t: Triangulation) -> Triangulation:
    return Triangulation(points_in_world=t.points_in_world[0], reprojection_px=t.reprojection_px[0],
                         residuals_px=t.residuals_px[:, 0], used=t.used[:, 0], covariance=t.covariance[0])
