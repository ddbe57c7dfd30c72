"""The voxel grid: its documented voxel order, point lookup, and the helpers for the viewer and the fitter."""

from __future__ import annotations

import numpy as np
import pytest

from vhcap.formats.grid import (
    GridError,
    VoxelGrid,
    occupancy_at,
    occupied_centres,
    surface_voxels,
)


def small_grid() -> VoxelGrid:
    return VoxelGrid(lower=(-1.0, 0.0, 0.5), upper=(1.0, 3.0, 1.5), shape=(4, 6, 5))


def test_studio_grid_is_the_default_box():
    grid = VoxelGrid.studio(64)
    assert grid.shape == (64, 64, 64)
    assert grid.lower.tolist() == [-1.2, -1.2, 0.0] and grid.upper.tolist() == [1.2, 1.2, 2.2]
    np.testing.assert_allclose(grid.voxel_size, [2.4 / 64, 2.4 / 64, 2.2 / 64])
    assert VoxelGrid.studio((8, 9, 10)).n_voxels == 720


def test_centres_are_in_c_order_of_x_y_z_with_z_fastest():
    grid = small_grid()
    centres = grid.centres()
    assert centres.shape == (grid.n_voxels, 3)
    np.testing.assert_allclose(centres[0], [-0.75, 0.25, 0.6])
    np.testing.assert_allclose(centres[1], [-0.75, 0.25, 0.8])  # z moves first
    ix, iy, iz = 2, 3, 4
    np.testing.assert_allclose(centres[(ix * 6 + iy) * 5 + iz], [0.25, 1.75, 1.4])
    np.testing.assert_allclose(grid.centres(7, 19), centres[7:19])
    np.testing.assert_allclose(centres.reshape(4, 6, 5, 3)[:, 0, 0, 0], grid.axis_centres(0))
    with pytest.raises(GridError, match="outside"):
        grid.centres(0, grid.n_voxels + 1)


def test_voxel_of_inverts_centres_and_flags_points_outside():
    grid = small_grid()
    indices = np.argwhere(np.ones(grid.shape, bool))
    found, inside = grid.voxel_of(grid.centres_of(indices))
    assert inside.all()
    assert np.array_equal(found, indices)
    _, inside = grid.voxel_of([[-1.01, 1.0, 1.0], [0.0, 3.0, 1.0], [np.nan, 1.0, 1.0], [0.0, 0.0, 0.5]])
    assert inside.tolist() == [False, False, False, True]  # the upper faces belong outside, the lower ones in


def test_occupancy_lookup_centres_and_surface():
    grid = small_grid()
    occupancy = np.zeros(grid.shape, bool)
    occupancy[1:4, 1:5, 1:4] = True  # a 3 x 4 x 3 block touching the +x border
    points = occupied_centres(grid, occupancy)
    assert len(points) == 36
    assert occupancy_at(grid, occupancy, points).all()
    empty_points = grid.centres_of(np.argwhere(~occupancy))
    assert not occupancy_at(grid, occupancy, empty_points).any()
    assert not occupancy_at(grid, occupancy, [[5.0, 1.0, 1.0]]).any()  # outside the box: not occupied
    shell = surface_voxels(occupancy)
    assert shell.sum() == 36 - 1 * 2 * 1  # the interior is x = 2 only (x = 3 lies on the grid border), y 2..3, z 2
    assert not shell[2, 2, 2] and not shell[2, 3, 2] and shell[3, 2, 2]
    assert not (shell & ~occupancy).any()
    assert not surface_voxels(np.zeros((3, 3, 3), bool)).any()
    assert surface_voxels(np.ones((3, 3, 3), bool)).sum() == 26  # all but the centre touch the grid's border


@pytest.mark.parametrize("kwargs, message", [
    ({"lower": (0, 0, 0), "upper": (1, 1, 0), "shape": 4}, "must exceed"),
    ({"lower": (0, 0), "upper": (1, 1, 1), "shape": 4}, "lower"),
    ({"lower": (0, 0, np.inf), "upper": (1, 1, 1), "shape": 4}, "finite"),
    ({"lower": (0, 0, 0), "upper": (1, 1, 1), "shape": (4, 0, 4)}, "positive"),
    ({"lower": (0, 0, 0), "upper": (1, 1, 1), "shape": (4, 4)}, "shape"),
    ({"lower": (0, 0, 0), "upper": (1, 1, 1), "shape": 2048}, "more than"),
])
def test_bad_grids_are_refused(kwargs, message):
    with pytest.raises(GridError, match=message):
        VoxelGrid(**kwargs)


def test_grids_compare_by_value_and_check_occupancies():
    assert VoxelGrid.studio(8) == VoxelGrid.studio(8) and hash(VoxelGrid.studio(8)) == hash(VoxelGrid.studio(8))
    assert VoxelGrid.studio(8) != VoxelGrid.studio(9)
    with pytest.raises(GridError, match="expected shape"):
        small_grid().check_occupancy(np.zeros((4, 6, 4), bool))
    with pytest.raises(GridError, match="bool"):
        small_grid().check_occupancy(np.zeros((4, 6, 5), np.float32))


@pytest.mark.parametrize("shape", [(4, 6, 5), (9, 7, 16), (3, 3, 8), (1, 1, 1), (2, 5, 24)])
def test_centres_kernel_matches_its_numpy_reference(shape):
    """occupied_centres' one-pass kernel (word-skipping rows when nz is a multiple of 8) against argwhere, all
    voxels and surface voxels, on random and on blocky occupancies: the same voxels in the same (voxel) order, and
    centres equal to the last bits but for the rounding of one multiply-add (2 ulp of the box's extent)."""
    grid = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=shape)
    rng = np.random.default_rng(sum(shape))
    blocky = np.zeros(shape, bool)
    blocky[tuple(slice(s // 4, max(s // 4 + 1, 3 * s // 4 + 1)) for s in shape)] = True
    for occupancy in (rng.random(shape) < 0.3, rng.random(shape) < 0.9, blocky, np.zeros(shape, bool),
                      np.ones(shape, bool)):
        for surface in (False, True):
            chosen = surface_voxels(occupancy) if surface else occupancy
            expected = grid.centres_of(np.argwhere(chosen))
            got = occupied_centres(grid, occupancy, surface=surface)
            assert got.shape == expected.shape, (shape, surface)
            np.testing.assert_allclose(got, expected, rtol=0, atol=1e-15 * 4)
