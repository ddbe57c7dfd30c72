"""Carving: projection tables and both kernels against a plain loop, a sphere against its exact volume, a take."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vhcap.calib import Camera
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.take import Take
from vhcap.stages.carve import (
    OUTSIDE,
    CarveError,
    Carver,
    build_projection_tables,
    carve,
    choose_method,
    projection_table,
)
from vhcap.synth.body import inside_body

KERNELS = ("dense", "hierarchical")


# -- the slow, obviously right reference -------------------------------------------------------------


def reference_carve(silhouettes, cameras, grid, *, keep_outside=False, sampling="bilinear"):
    """A voxel is occupied when its centre falls in the silhouette in every view (outside an image: keep_outside).

    "bilinear": one of the four pixels around the projection is foreground; "nearest": the pixel holding it is.
    """
    occupancy = np.zeros(grid.shape, bool)
    for ix in range(grid.shape[0]):
        for iy in range(grid.shape[1]):
            for iz in range(grid.shape[2]):
                centre = grid.lower + (np.array([ix, iy, iz]) + 0.5) * (grid.upper - grid.lower) / grid.shape
                occupied = True
                for mask, camera in zip(silhouettes, cameras):
                    width, height = camera.size
                    u, v = camera.project(centre)
                    col, row = math.floor(u + 0.5), math.floor(v + 0.5)
                    if not (camera.depth(centre) > 0 and 0 <= col < width and 0 <= row < height):
                        if keep_outside:
                            continue
                        occupied = False
                        break
                    if sampling == "nearest":
                        inside = mask[row, col]
                    else:
                        inside = any(mask[r, c] for r in (math.floor(v), math.floor(v) + 1)
                                     for c in (math.floor(u), math.floor(u) + 1) if 0 <= r < height and 0 <= c < width)
                    if not inside:
                        occupied = False
                        break
                occupancy[ix, iy, iz] = occupied
    return occupancy


# The projection tables' kernel (carve._project_kernel) and Camera.project round differently, by some 1e-13 px here
# (EPS times the pixel coordinates, the focal length and the lens's growth of relative errors: pixel_rounding in
# test_triangulate_kernel.py derives it), and which way is up to the CPU and its libraries. A voxel centre that
# projects within BORDER_PX of a sampling edge (an integer u or v for bilinear sampling, a half-integer for nearest
# and for the image's bounds) may fall on either side; everywhere else the kernels must agree with the reference
# exactly. 1e-9 px is four orders of magnitude above the rounding, and holds a centre once in some 1e8 projections.
BORDER_PX = 1e-9


def near_a_border(cameras, grid, margin_px=BORDER_PX):
    """(nx, ny, nz) bool: the voxels whose centre (computed as reference_carve does) projects within ``margin_px``
    of a sampling edge of one of the cameras' images (far outside an image no edge is near), or lies within a
    nanometre of a camera's plane."""
    index = np.stack(np.meshgrid(*(np.arange(n) for n in grid.shape), indexing="ij"), axis=-1).reshape(-1, 3)
    centres = grid.lower + (index + 0.5) * (grid.upper - grid.lower) / grid.shape
    border = np.zeros(len(centres), bool)
    for camera in cameras:
        with np.errstate(invalid="ignore"):
            uv = camera.project(centres)
            on_an_edge = np.abs(2 * uv - np.round(2 * uv)) < 2 * margin_px
            border |= np.any(on_an_edge & (uv >= -1.0) & (uv <= np.array(camera.size, float)), axis=1)
        border |= np.abs(camera.depth(centres)) < 1e-9
    return border.reshape(grid.shape)


def assert_equal_off_the_borders(hull, expected, cameras, grid, what=""):
    """hull == expected except, possibly, at voxels on a sampling edge (:data:`BORDER_PX`), which must be rare."""
    border = near_a_border(cameras, grid)
    assert border.mean() < 1e-3, f"{border.sum()} voxels on a sampling edge: move the case off them"
    differ = hull != expected
    assert not (differ & ~border).any(), f"{what}: {np.count_nonzero(differ & ~border)} voxels differ off the edges"


def sphere_masks(cameras, centres, radii):
    """Silhouettes of a union of spheres, by casting a ray through every pixel centre: (C, H, W) bool."""
    width, height = cameras[0].size
    cols, rows = np.meshgrid(np.arange(width), np.arange(height))
    pixels_uv = np.stack([cols, rows], axis=-1).astype(np.float64)
    masks = np.zeros((len(cameras), height, width), bool)
    for c, camera in enumerate(cameras):
        directions = camera.rays(pixels_uv)
        for centre, radius in zip(centres, radii):
            to_centre = centre - camera.centre_in_world
            along = directions @ to_centre
            miss = np.linalg.norm(to_centre - along[..., None] * directions, axis=-1)
            masks[c] |= (miss <= radius) & ((along > 0) | (np.linalg.norm(to_centre) <= radius))
    return masks


def random_setup(rng, n_cameras=3, *, inside=False):
    """A random grid, cameras around it (with ``inside``, the last one in the box) and the silhouettes of a few
    random spheres, some views with speckle or a spurious disc, so that the hull is neither empty nor full."""
    lower = rng.uniform(-1.0, 0.0, 3)
    grid = VoxelGrid(lower=lower, upper=lower + rng.uniform(0.5, 1.5, 3), shape=tuple(rng.integers(3, 19, 3)))
    centre = (grid.lower + grid.upper) / 2
    extent = grid.upper - grid.lower
    size = (int(rng.integers(24, 64)), int(rng.integers(18, 48)))
    cameras = []
    for c in range(n_cameras):
        direction = rng.normal(size=3)
        direction[2] = 0.3 * abs(direction[2])
        eye = centre + rng.uniform(1.2, 2.5) * direction / np.linalg.norm(direction)
        if inside and c == n_cameras - 1:
            eye = centre + rng.uniform(-0.1, 0.1, 3) * extent  # inside the box: voxels behind it
        target = centre + rng.uniform(-0.2, 0.2, 3) * extent
        cameras.append(Camera.look_at(
            f"cam_{c}", size, fov_deg=float(rng.uniform(30, 70)), eye=eye, target=target,
            distortions=(rng.uniform(-0.1, 0.05), rng.uniform(0, 0.02), rng.uniform(-1e-3, 1e-3),
                         rng.uniform(-1e-3, 1e-3), 0.0),
        ))
    n_spheres = int(rng.integers(1, 4))
    masks = sphere_masks(cameras, centre + rng.uniform(-0.2, 0.2, (n_spheres, 3)) * extent,
                         rng.uniform(0.2, 0.45, n_spheres) * extent.min())
    cols, rows = np.meshgrid(np.arange(size[0]), np.arange(size[1]))
    for c in range(n_cameras):
        if rng.random() < 0.3:
            cx, cy, r = rng.uniform(0, size[0]), rng.uniform(0, size[1]), rng.uniform(3, size[0] / 3)
            masks[c] |= (cols - cx) ** 2 + (rows - cy) ** 2 <= r * r
        if rng.random() < 0.3:
            masks[c] ^= rng.random(masks[c].shape) < 0.02
    return grid, cameras, masks


# -- projection tables -------------------------------------------------------------------------------


@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_projection_table_follows_the_rule_of_camera_project(sampling):
    rng = np.random.default_rng(1)
    grid, cameras, _ = random_setup(rng, inside=True)
    centres = grid.centres()
    for camera in cameras:
        table = projection_table(camera, grid, sampling)
        width, height = camera.size
        uv = camera.project(centres)
        seen = (camera.depth(centres) > 0) & np.all(np.isfinite(uv), axis=1)
        col, row = np.floor(uv[:, 0] + 0.5), np.floor(uv[:, 1] + 0.5)
        seen &= (col >= 0) & (col < width) & (row >= 0) & (row < height)
        if sampling == "nearest":
            expected = np.where(seen, row * width + col, OUTSIDE)
        else:
            expected = np.where(seen, (np.floor(uv[:, 1]) + 1) * (width + 1) + np.floor(uv[:, 0]) + 1, OUTSIDE)
        # The kernel's arithmetic may differ in the last bit; only a projection on a pixel border could flip.
        on_border = np.any(np.abs(2 * uv - np.round(2 * uv)) < 1e-9, axis=1)
        assert np.array_equal(table[~on_border], expected[~on_border])
        assert not table.flags.writeable
    assert (projection_table(cameras[-1], grid, sampling) == OUTSIDE).any()  # the camera inside the box
    assert projection_table(cameras[0], grid, sampling) is projection_table(cameras[0], grid, sampling)  # cached


def test_tables_refuse_cameras_of_different_sizes():
    a = Camera.look_at("a", (32, 24), fov_deg=50, eye=(0, -3, 1), target=(0, 0, 1))
    b = Camera.look_at("b", (64, 48), fov_deg=50, eye=(0, 3, 1), target=(0, 0, 1))
    with pytest.raises(CarveError, match="share one image size"):
        build_projection_tables([a, b], VoxelGrid.studio(4))
    with pytest.raises(CarveError, match="no cameras"):
        build_projection_tables([], VoxelGrid.studio(4))


# -- kernels against the reference ---------------------------------------------------------------------


@pytest.mark.parametrize("seed", [100, 101, 103, 104, 105])  # seeds whose hulls are neither empty nor full
@pytest.mark.parametrize("inside", [False, True])
@pytest.mark.parametrize("keep_outside", [False, True])
@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_kernels_equal_the_plain_loop_on_random_grids_and_cameras(seed, inside, keep_outside, sampling):
    rng = np.random.default_rng(seed)
    grid, cameras, masks = random_setup(rng, inside=inside)
    expected = reference_carve(masks, cameras, grid, keep_outside=keep_outside, sampling=sampling)
    assert 0 < expected.sum() < grid.n_voxels  # a case that tells kernels apart
    tables = build_projection_tables(cameras, grid, sampling=sampling)
    for method in KERNELS:
        hull = carve(masks, tables, method=method, keep_outside=keep_outside)
        assert hull.shape == grid.shape
        assert_equal_off_the_borders(hull, expected, cameras, grid, method)


@pytest.mark.parametrize("method", KERNELS)
def test_empty_full_and_unseen_edges(method):
    rng = np.random.default_rng(7)
    grid, cameras, masks = random_setup(rng, inside=True)
    tables = build_projection_tables(cameras, grid)
    assert not carve(np.zeros_like(masks), tables, method=method).any()
    full = np.ones_like(masks)
    seen_by_all = (tables.sample_index != OUTSIDE).all(axis=0).reshape(grid.shape)
    assert 0 < seen_by_all.sum() < grid.n_voxels  # the camera inside the box misses the voxels behind it
    assert np.array_equal(carve(full, tables, method=method), seen_by_all)
    assert carve(full, tables, method=method, keep_outside=True).all()
    # A camera looking away from the box sees no voxel: it carves everything, or (keep_outside) nothing.
    away = Camera.look_at("away", cameras[0].size, fov_deg=40, eye=grid.upper + 3.0, target=grid.upper + 6.0)
    tables_with_away = build_projection_tables([cameras[0], away], grid)
    assert (tables_with_away.sample_index[1] == OUTSIDE).all()
    with_away = np.stack([masks[0], np.ones_like(masks[0])])
    assert not carve(with_away, tables_with_away, method=method).any()
    assert_equal_off_the_borders(carve(with_away, tables_with_away, method=method, keep_outside=True),
                                 reference_carve(masks[:1], cameras[:1], grid, keep_outside=True), cameras[:1], grid)


def test_uint8_masks_of_any_nonzero_value_match_bool_masks():
    rng = np.random.default_rng(3)
    grid, cameras, masks = random_setup(rng)
    tables = build_projection_tables(cameras, grid)
    as_255 = masks.astype(np.uint8) * 255
    for method in KERNELS:
        assert np.array_equal(carve(as_255, tables, method=method), carve(masks, tables, method=method))


def test_carver_writes_into_out_and_checks_its_inputs():
    rng = np.random.default_rng(4)
    grid, cameras, masks = random_setup(rng)
    tables = build_projection_tables(cameras, grid)
    for method in KERNELS:
        carver = Carver(tables, method=method)
        out = np.ones(grid.shape, bool)
        assert carver(masks, out=out) is out
        assert_equal_off_the_borders(out, reference_carve(masks, cameras, grid), cameras, grid, method)
        with pytest.raises(CarveError, match="out must be"):
            carver(masks, out=np.zeros(grid.shape, np.uint8))
        with pytest.raises(CarveError, match="silhouettes must have shape"):
            carver(masks[:-1])
        with pytest.raises(CarveError, match="bool or uint8"):
            carver(masks.astype(np.float32))
    with pytest.raises(CarveError, match="method"):
        Carver(tables, method="octree")


def test_auto_picks_the_hierarchical_kernel_for_fine_grids():
    assert choose_method(VoxelGrid.studio(32), (320, 240)) == "dense"
    assert choose_method(VoxelGrid.studio(64), (320, 240)) == "hierarchical"
    assert choose_method(VoxelGrid.studio(64), (640, 480)) == "dense"
    assert choose_method(VoxelGrid.studio(128), (640, 480)) == "hierarchical"


# -- a sphere: an answer known exactly ------------------------------------------------------------------


def _fibonacci_directions(n):
    i = np.arange(n) + 0.5
    z = 0.8 * (1 - 2 * i / n)  # away from the poles, where look_at's up is ill-defined
    phi = i * math.pi * (3 - math.sqrt(5))
    return np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], axis=1)


@pytest.mark.parametrize("sampling", ["bilinear", "nearest"])
def test_a_sphere_carves_to_at_least_its_volume_and_within_the_voxel_error(sampling):
    centre, radius, distance = np.array([0.03, -0.02, 0.05]), 0.25, 3.0
    size = (160, 160)
    cameras = [
        Camera.look_at(f"cam_{k}", size, fov_deg=16.0, eye=centre + distance * d, target=centre,
                       distortions=(-0.05, 0.01, 0.0, 0.0, 0.0))
        for k, d in enumerate(_fibonacci_directions(12))
    ]
    masks = sphere_masks(cameras, [centre], [radius])  # a ray through every pixel centre, as a camera samples
    grid = VoxelGrid(lower=centre - 0.32 - 0.004, upper=centre + 0.32, shape=40)
    tables = build_projection_tables(cameras, grid, sampling=sampling)
    hulls = [carve(masks, tables, method=method) for method in KERNELS]
    assert np.array_equal(hulls[0], hulls[1])
    flat = hulls[0].reshape(-1)

    centres = grid.centres()
    in_sphere = np.linalg.norm(centres - centre, axis=1) <= radius
    sphere_volume = 4 / 3 * math.pi * radius**3
    hull_volume = flat.sum() * grid.voxel_volume
    voxel_error = 4 * math.pi * radius**2 * float(grid.voxel_size.max()) / 2  # a shell half a voxel thick
    # A visual hull contains the object, so its volume can only err upwards: 12 views add about 1.3 % (the cones'
    # intersection, by Monte Carlo), the voxels at most a half-voxel shell, bilinear sampling up to a pixel per view.
    assert sphere_volume <= hull_volume <= sphere_volume + voxel_error, (hull_volume, sphere_volume, voxel_error)
    assert (flat & ~in_sphere).sum() > 0  # few views: the hull is bigger than the sphere

    # Voxel by voxel, the hull is the intersection of the viewing cones, up to centres near a cone's surface.
    in_cones = np.ones(len(centres), bool)
    near_a_cone = np.zeros(len(centres), bool)
    far_outside_a_cone = np.zeros(len(centres), bool)
    for camera in cameras:
        to_centre = centre - camera.centre_in_world
        half_angle = math.asin(radius / np.linalg.norm(to_centre))
        to_voxel = centres - camera.centre_in_world
        cos_angle = to_voxel @ to_centre / np.linalg.norm(to_voxel, axis=1) / np.linalg.norm(to_centre)
        angle = np.arccos(np.clip(cos_angle, -1, 1))
        pixel_angle = 1.0 / camera.matrix[0, 0]
        in_cones &= angle <= half_angle
        near_a_cone |= np.abs(angle - half_angle) < 0.75 * pixel_angle
        far_outside_a_cone |= angle > half_angle + 1.5 * pixel_angle
    if sampling == "nearest":
        # Half a pixel either way of an outline can flip; the rest is exact, and it loses only those.
        assert np.array_equal(flat[~near_a_cone], in_cones[~near_a_cone])
        assert 0.99 <= flat[in_sphere].mean() < 1.0
    else:
        # Bilinear sampling keeps every centre inside the cones (so the whole sphere) and nothing a pixel and a half
        # (a cell's diagonal) outside one.
        assert flat[in_cones].all() and flat[in_sphere].all()
        assert not flat[far_outside_a_cone].any()


# -- the tiny take -------------------------------------------------------------------------------------------


def test_the_tiny_take_hull_keeps_the_body(tiny_take):
    take = Take(tiny_take)
    grid = VoxelGrid.studio(32)
    carver = Carver(build_projection_tables(take.rig.cameras, grid))
    frame = take.truth.n_frames - 1
    hull = carver(take.truth.silhouettes(frame))
    body = inside_body(take.truth["capsules"][frame], take.truth["ellipsoids"][frame], grid.centres())
    body = body.reshape(grid.shape)
    assert body.sum() > 100
    assert (hull & body).sum() / body.sum() >= 0.99  # true masks: the hull contains the body
    assert hull.sum() < 4 * body.sum()  # four views do not leave a blob


def test_the_hull_scores_of_vhcap_eval_on_the_tiny_take(tiny_take):
    from vhcap.synth.body import inside_body as exact
    from vhcap.tools import evaluate

    take = Take(tiny_take)
    frames = evaluate.hull_frames(take, max_frames=4)
    assert frames == [0, 5, 10, 15]
    grid = VoxelGrid.studio(32)
    for frame in frames:  # the body test restricted to the body's box misses nothing
        everywhere = exact(take.truth["capsules"][frame], take.truth["ellipsoids"][frame], grid.centres())
        assert np.array_equal(evaluate._true_body(take.truth, frame, grid).reshape(-1), everywhere)
    kept = evaluate.hull_body_voxels_kept_true_masks(take, resolution=32, frames=frames)
    excess = evaluate.hull_excess_volume_ratio(take, resolution=32, frames=frames)
    assert kept >= 0.99 and 0.0 < excess < 3.0
    counts = evaluate.hull_counts(take, ((f, take.truth.silhouettes(f)) for f in frames), resolution=32,
                                  frames=frames, sampling="nearest")
    assert counts.frames == 4 and counts.kept_fraction < kept  # nearest-pixel sampling loses rim voxels
