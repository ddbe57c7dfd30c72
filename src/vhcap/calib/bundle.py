"""Bundle adjustment of every camera (lens and pose) and every board pose, on all corners seen.

Two kinds of board views enter: the intrinsics views (the board in front of one camera, its pose free in that
camera's frame) and the floor views (the board of a floor frame, its pose free in the world except for the reference
frame's, which is the world and so fixed: that fixes the gauge, and the known square size fixes the scale). The cost is
the reprojection error in pixels through OpenCV's distortion model, with a Huber loss of 1 px against the odd bad
corner; scipy's ``least_squares`` solves it with a sparse Jacobian (finite differences grouped by its sparsity).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import scipy.sparse
from scipy.optimize import least_squares

from vhcap.calib.camera import distort_normalised

log = logging.getLogger(__name__)

#: Lens parameters per camera, in this order.
LENS = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
_N_LENS = len(LENS)


@dataclass(frozen=True, eq=False)
class Observations:
    """All corners seen, one row each.

    ``camera`` (M,) camera index; ``view`` (M,) board-view index; ``points_in_board`` (M, 3); ``pixels_uv`` (M, 2).
    A view is either an intrinsics view of one camera (``view_camera[v] >= 0``: its pose is camera_from_board) or a
    floor frame (``view_camera[v] == -1``: its pose is world_from_board).
    """

    camera: npt.NDArray[np.int64]
    view: npt.NDArray[np.int64]
    points_in_board: npt.NDArray[np.float64]
    pixels_uv: npt.NDArray[np.float64]
    view_camera: npt.NDArray[np.int64]


@dataclass(frozen=True, eq=False)
class BundleResult:
    lenses: npt.NDArray[np.float64]  # (C, 9) LENS
    camera_from_world: npt.NDArray[np.float64]  # (C, 6) rvec, tvec
    view_poses: npt.NDArray[np.float64]  # (V, 6) rvec, tvec
    residuals_px: npt.NDArray[np.float64]  # (M, 2) projected - detected, every observation
    inliers: npt.NDArray[np.bool_]  # (M,) kept by the final round
    cost_evaluations: int


def rotation_matrices(rvecs: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rodrigues vectors (..., 3) -> rotation matrices (..., 3, 3), stable for tiny angles."""
    theta2 = np.sum(rvecs * rvecs, axis=-1)[..., None, None]
    theta = np.sqrt(theta2)
    small = theta2 < 1e-12
    safe = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(safe) / safe)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(safe)) / (safe * safe))
    x, y, z = rvecs[..., 0], rvecs[..., 1], rvecs[..., 2]
    zero = np.zeros_like(x)
    skew = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    return np.eye(3) + a * skew + b * (skew @ skew)


def project(lenses, camera_from_world, view_poses, obs: Observations, cameras=None, views=None, points=None):
    """Pixels (M, 2) of the observations' board points under the given parameters."""
    cameras = obs.camera if cameras is None else cameras
    views = obs.view if views is None else views
    points = obs.points_in_board if points is None else points
    view_rotation = rotation_matrices(view_poses[:, :3])
    points_in_parent = np.einsum("mij,mj->mi", view_rotation[views], points) + view_poses[views, 3:]
    floor = obs.view_camera[views] < 0
    points_in_camera = points_in_parent.copy()
    if floor.any():
        camera_rotation = rotation_matrices(camera_from_world[:, :3])
        c = cameras[floor]
        points_in_camera[floor] = np.einsum("mij,mj->mi", camera_rotation[c], points_in_parent[floor]) \
            + camera_from_world[c, 3:]
    lens = lenses[cameras]
    with np.errstate(divide="ignore", invalid="ignore"):
        normalised = points_in_camera[:, :2] / points_in_camera[:, 2:3]
    distorted = np.empty_like(normalised)
    for k in np.unique(cameras):  # distort_normalised takes one camera's coefficients
        chosen = cameras == k
        distorted[chosen] = distort_normalised(normalised[chosen], lenses[k, 4:9])
    u = lens[:, 0] * distorted[:, 0] + lens[:, 2]
    v = lens[:, 1] * distorted[:, 1] + lens[:, 3]
    return np.stack([u, v], axis=-1)


def adjust(
    lenses: npt.NDArray[np.float64], camera_from_world: npt.NDArray[np.float64], view_poses: npt.NDArray[np.float64],
    obs: Observations, *, fixed_view: int, fix_k3: bool = True, fix_lenses: bool = False, outlier_px: float = 2.0,
    rounds: int = 2,
) -> BundleResult:
    """Refine all parameters; ``fixed_view`` is the reference floor frame's view (its pose stays the identity).

    After each round, corners more than max(``outlier_px``, 5 x RMS) off are dropped and the adjustment redone.
    """
    n_cameras, n_views = len(lenses), len(view_poses)
    lens_free = np.ones((n_cameras, _N_LENS), bool)
    if fix_k3:
        lens_free[:, 8] = False
    if fix_lenses:
        lens_free[:] = False
    camera_free = np.ones((n_cameras, 6), bool)
    floor_cameras = np.unique(obs.camera[obs.view_camera[obs.view] < 0])
    camera_free[np.setdiff1d(np.arange(n_cameras), floor_cameras)] = False  # no floor view: no pose to fit
    view_free = np.ones((n_views, 6), bool)
    view_free[fixed_view] = False
    free = np.concatenate([lens_free.ravel(), camera_free.ravel(), view_free.ravel()])
    start = np.concatenate([lenses.ravel(), camera_from_world.ravel(), view_poses.ravel()])
    n_lens, n_pose = n_cameras * _N_LENS, n_cameras * 6

    def unpack(x_free: npt.NDArray[np.float64]):
        full = start.copy()
        full[free] = x_free
        return (full[:n_lens].reshape(n_cameras, _N_LENS), full[n_lens : n_lens + n_pose].reshape(n_cameras, 6),
                full[n_lens + n_pose :].reshape(n_views, 6))

    inliers = np.ones(len(obs.camera), bool)
    evaluations = 0
    x = start[free]
    for round_ in range(rounds):
        kept = np.flatnonzero(inliers)
        cameras, views, points = obs.camera[kept], obs.view[kept], obs.points_in_board[kept]
        target = obs.pixels_uv[kept]

        def residuals(x_free: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
            lens_, camera_, views_ = unpack(x_free)
            return (project(lens_, camera_, views_, obs, cameras, views, points) - target).ravel()

        sparsity = _sparsity(cameras, views, obs.view_camera, n_cameras, n_views, free)
        solution = least_squares(residuals, x, jac_sparsity=sparsity, method="trf", loss="huber", f_scale=1.0,
                                 x_scale="jac", xtol=1e-8, ftol=1e-8, gtol=1e-8, max_nfev=100)
        x = solution.x
        evaluations += solution.nfev
        log.debug("least_squares: %s after %d evaluations", solution.message, solution.nfev)
        lens_, camera_, views_ = unpack(x)
        all_residuals = project(lens_, camera_, views_, obs) - obs.pixels_uv
        error = np.linalg.norm(all_residuals, axis=1)
        rms = float(np.sqrt(np.mean(error[inliers] ** 2)))
        new_inliers = error <= max(outlier_px, 5.0 * rms)
        log.info("bundle adjustment round %d: %d corners, RMS %.3f px, %d beyond the outlier limit", round_ + 1,
                    len(kept), rms, int((~new_inliers).sum()))
        if np.array_equal(new_inliers, inliers):
            break
        inliers = new_inliers
    lens_, camera_, views_ = unpack(x)
    residuals_px = project(lens_, camera_, views_, obs) - obs.pixels_uv
    return BundleResult(lenses=lens_, camera_from_world=camera_, view_poses=views_, residuals_px=residuals_px,
                        inliers=inliers, cost_evaluations=evaluations)


def _sparsity(cameras, views, view_camera, n_cameras: int, n_views: int, free) -> scipy.sparse.csr_matrix:
    """Which free parameters each residual (u and v of each corner) depends on."""
    m = len(cameras)
    columns_per_row = []
    lens_columns = cameras[:, None] * _N_LENS + np.arange(_N_LENS)
    pose_columns = n_cameras * _N_LENS + cameras[:, None] * 6 + np.arange(6)
    view_columns = n_cameras * (_N_LENS + 6) + views[:, None] * 6 + np.arange(6)
    floor = (view_camera[views] < 0)[:, None]
    columns_per_row = np.concatenate([lens_columns, np.where(floor, pose_columns, -1), view_columns], axis=1)
    rows = np.repeat(np.arange(m), columns_per_row.shape[1])
    columns = columns_per_row.ravel()
    keep = columns >= 0
    rows, columns = rows[keep], columns[keep]
    # Map full parameter columns to free ones (fixed columns drop out).
    free_index = np.full(len(free), -1)
    free_index[free] = np.arange(int(free.sum()))
    columns = free_index[columns]
    keep = columns >= 0
    rows, columns = rows[keep], columns[keep]
    both_rows = np.concatenate([2 * rows, 2 * rows + 1])
    both_columns = np.concatenate([columns, columns])
    data = np.ones(len(both_rows), np.int8)
    return scipy.sparse.csr_matrix((data, (both_rows, both_columns)), shape=(2 * m, int(free.sum())))
