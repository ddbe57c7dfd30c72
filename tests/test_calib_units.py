"""Calibration pieces on answers known exactly: board geometry, detection on rendered boards, the bundle adjustment
on exact observations, the importers' round trips."""

from __future__ import annotations

import numpy as np
import pytest

from vhcap.calib import Rig
from vhcap.calib.board import Board, BoardError, detect
from vhcap.calib.bundle import Observations, adjust, project, rotation_matrices
from vhcap.calib.importers import (
    ImportError_,
    import_rig,
    load_easymocap,
    save_easymocap,
    save_pose2sim,
)
from vhcap.synth.calibration import (
    BoardView,
    floor_poses,
    intrinsics_poses,
    render_board,
)
from vhcap.synth.render import Light
from vhcap.synth.studio import sensor_image, studio_rig


def test_board_frame_is_right_handed_with_z_out_of_the_face():
    board = Board("checkerboard", (7, 6), 0.1)
    points = board.points_in_board
    assert points.shape == (42, 3)
    # id 0 is the printed top-left inner corner: x = 0, y = (rows - 1) * square; the origin is the bottom-left one.
    np.testing.assert_allclose(points[0], [0.0, 0.5, 0.0])
    np.testing.assert_allclose(points[35], [0.0, 0.0, 0.0])
    np.testing.assert_allclose(points[6], [0.6, 0.5, 0.0])
    image = board.image(10)
    assert image.shape == ((6 + 1 + 2) * 10, (7 + 1 + 2) * 10)
    assert image[15, 15] < 0.5  # the printed top-left square is black
    assert image[5, 5] > 0.5  # the margin is white


@pytest.mark.parametrize("corners, message", [((6, 6), "square board"), ((2, 5), "at least 3x2")])
def test_board_refuses_ambiguous_or_tiny_grids(corners, message):
    with pytest.raises(BoardError, match=message):
        Board("checkerboard", corners, 0.1)


def test_symmetric_checkerboard_is_flagged():
    assert Board("checkerboard", (7, 5), 0.1).symmetric
    assert not Board("checkerboard", (7, 6), 0.1).symmetric
    assert not Board("charuco", (7, 5), 0.1).symmetric


@pytest.fixture(scope="module")
def front_view():
    camera = studio_rig((320, 240), 4)["cam_2"]
    return camera, BoardView.of(camera, Light(), 3)


@pytest.mark.parametrize("kind", ["checkerboard", "charuco"])
def test_detection_numbers_corners_as_the_board_does(front_view, kind):
    """Detected corner k must be where board corner k projects, whatever the board's turn in the image."""
    camera, view = front_view
    board = Board(kind, (9, 6), 0.06)
    texture = board.image(32)
    rng = np.random.default_rng(3)
    poses = intrinsics_poses(camera, board, 4, rng)
    # Half a turn and a quarter turn about the board's own normal: the numbering must follow the print, not the image.
    spin = np.diag([-1.0, -1.0, 1.0, 1.0])
    poses.append(poses[0] @ spin)
    found = 0
    for pose in poses:
        image = sensor_image(render_board(view, board, texture, pose, Light()), 1.0, 0.5, rng)
        detection = detect(image, board)
        if detection is None:
            continue
        found += 1
        truth = camera.project(board.points_in_board[detection.ids] @ pose[:3, :3].T + pose[:3, 3])
        error = np.linalg.norm(detection.pixels_uv - truth, axis=1)
        # Renumbered wrongly would be a square (10-40 px) off; ChArUco corners are the less accurate (markers crowd
        # the refinement window) but still well under a pixel.
        assert np.sqrt(np.mean(error**2)) < (0.35 if kind == "checkerboard" else 1.0), kind
    assert found >= 4


def test_floor_board_far_away_is_found_and_numbered_at_320x240():
    rig = studio_rig((320, 240), 4)
    board = Board("checkerboard", (7, 6), 0.2)
    pose = floor_poses(board, 1, np.random.default_rng(0))[0]
    rng = np.random.default_rng(4)
    for camera in rig.cameras:
        view = BoardView.of(camera, Light(), 2)
        image = sensor_image(render_board(view, board, board.image(32), pose, Light()), 1.0, 1.0, rng)
        detection = detect(image, board)
        assert detection is not None, camera.name
        truth = camera.project(board.points_in_board @ pose[:3, :3].T + pose[:3, 3])
        assert np.sqrt(np.mean(np.sum((detection.pixels_uv - truth) ** 2, axis=1))) < 0.3, camera.name


def test_no_board_no_detection(front_view):
    _, view = front_view
    image = sensor_image(view.room, 1.0, 1.0, np.random.default_rng(0))
    assert detect(image, Board("checkerboard", (9, 6), 0.06), scales=(1, 2)) is None


def test_rotation_matrices_match_opencv():
    import cv2

    rng = np.random.default_rng(0)
    vectors = np.concatenate([rng.normal(size=(20, 3)), np.zeros((1, 3)), 1e-9 * np.ones((1, 3))])
    for vector, matrix in zip(vectors, rotation_matrices(vectors)):
        expected, _ = cv2.Rodrigues(vector)
        np.testing.assert_allclose(matrix, expected, atol=1e-12)


def test_bundle_adjustment_recovers_exact_cameras_from_a_perturbed_start():
    """Exact corners of known cameras and boards: the adjustment must land on the truth (to ~1e-6)."""
    rig = studio_rig((320, 240), 3)
    board = Board("checkerboard", (7, 6), 0.2)
    rng = np.random.default_rng(1)
    floor = floor_poses(board, 3, rng)
    lenses = np.array([[c.matrix[0, 0], c.matrix[1, 1], c.matrix[0, 2], c.matrix[1, 2], *c.distortions]
                       for c in rig.cameras])
    import cv2

    def pose_vector(transform):
        rvec, _ = cv2.Rodrigues(transform[:3, :3])
        return np.concatenate([rvec.ravel(), transform[:3, 3]])

    world_from_board0 = floor[0]
    board0_from_world = np.linalg.inv(world_from_board0)
    cameras_in_board = []
    for camera in rig.cameras:
        camera_from_world = np.eye(4)
        camera_from_world[:3, :3], camera_from_world[:3, 3] = camera.R, camera.translation
        cameras_in_board.append(pose_vector(camera_from_world @ world_from_board0))
    views, view_camera = [], []
    for c, camera in enumerate(rig.cameras):  # six intrinsics views per camera
        for pose in intrinsics_poses(camera, board, 6, rng):
            camera_from_world = np.eye(4)
            camera_from_world[:3, :3], camera_from_world[:3, 3] = camera.R, camera.translation
            views.append(pose_vector(camera_from_world @ pose))
            view_camera.append(c)
    reference = len(views)
    for pose in floor:
        views.append(pose_vector(board0_from_world @ pose))
        view_camera.append(-1)
    views, view_camera = np.array(views), np.array(view_camera)
    cam_index, view_index = [], []
    for v, owner in enumerate(view_camera):
        for c in ([owner] if owner >= 0 else range(len(rig))):
            cam_index += [c] * board.n_corners
            view_index += [v] * board.n_corners
    cam_index, view_index = np.array(cam_index), np.array(view_index)
    points = np.tile(board.points_in_board, (len(cam_index) // board.n_corners, 1))
    obs = Observations(cam_index, view_index, points, np.zeros((len(cam_index), 2)), view_camera)
    pixels = project(lenses, np.array(cameras_in_board), views, obs)
    obs = Observations(cam_index, view_index, points, pixels, view_camera)

    start_lenses = lenses * (1 + 0.003 * rng.normal(size=lenses.shape))
    start_lenses[:, 8] = 0.0
    start_cameras = np.array(cameras_in_board) + 0.003 * rng.normal(size=(len(rig), 6))
    start_views = views + 0.003 * rng.normal(size=views.shape)
    start_views[reference] = views[reference]
    result = adjust(start_lenses, start_cameras, start_views, obs, fixed_view=reference)
    np.testing.assert_allclose(result.lenses[:, :4], lenses[:, :4], rtol=1e-6)
    np.testing.assert_allclose(result.camera_from_world, np.array(cameras_in_board), atol=1e-6)
    assert np.abs(result.residuals_px).max() < 1e-5


# -- importers -------------------------------------------------------------------------------------------------------


def _rig_with_numeric_names() -> Rig:
    rig = studio_rig((640, 480), 3)
    return Rig(cameras=tuple(c.with_name(f"{k + 1:02d}") for k, c in enumerate(rig.cameras)))


def test_easymocap_round_trip(tmp_path):
    rig = _rig_with_numeric_names()
    intri, extri = save_easymocap(rig, tmp_path)
    back = load_easymocap(intri, extri)
    assert back.names == ("01", "02", "03")
    for a, b in zip(rig.cameras, back.cameras):
        assert a == b  # written with full precision, read back bit for bit
    assert import_rig([tmp_path]).names == back.names


def test_easymocap_without_sizes_needs_one(tmp_path):
    rig = _rig_with_numeric_names()
    intri, extri = save_easymocap(rig, tmp_path)
    text = intri.read_text()
    lines = [line for line in text.splitlines() if not line.startswith(("H_", "W_"))]
    intri.write_text("\n".join(lines) + "\n")
    with pytest.raises(ImportError_, match=r"W_01, H_01: the image size of camera '01'"):
        load_easymocap(intri, extri)
    assert load_easymocap(intri, extri, size=(640, 480))["01"].size == (640, 480)


def test_easymocap_missing_extrinsics_named(tmp_path):
    rig = _rig_with_numeric_names()
    intri, extri = save_easymocap(rig, tmp_path)
    extri.write_text(extri.read_text().replace("T_02:", "T_zz:"))
    with pytest.raises(ImportError_, match="T_02: missing"):
        load_easymocap(intri, extri)


def test_pose2sim_round_trip(tmp_path):
    rig = studio_rig((640, 480), 4)
    path = save_pose2sim(rig, tmp_path / "Calib.toml")
    back = import_rig([path])
    for a, b in zip(rig.cameras, back.cameras):
        assert a == b
    text = path.read_text().replace("fisheye = false", "fisheye = true", 1)
    path.write_text(text)
    with pytest.raises(ImportError_, match="fisheye"):
        import_rig([path])


def test_import_refuses_unknown_files(tmp_path):
    (tmp_path / "a.txt").write_text("x")
    with pytest.raises(ImportError_, match="cannot tell what"):
        import_rig([tmp_path / "a.txt"])


def test_camera_errors_against_itself_are_zero():
    from vhcap.calib.report import compare_rigs

    rig = studio_rig((320, 240), 4)
    rows = {row.name: row.value for row in compare_rigs(rig, rig, reprojection_rms_px={"cam_0": 0.1})}
    for name in ("calib_focal_err_pct", "calib_principal_err_px", "calib_center_err_cm", "calib_rotation_err_deg"):
        assert rows[name] == pytest.approx(0.0, abs=1e-6)
    import dataclasses

    camera = rig[0]
    shifted = dataclasses.replace(camera, translation=camera.translation - camera.R @ [0.01, 0.0, 0.0])
    moved = Rig(cameras=(shifted,))  # its centre 1 cm along world x
    rows = {row.name: row.value for row in compare_rigs(moved, rig)}
    assert rows["calib_center_err_cm"] == pytest.approx(1.0)


# -- the square-colour test of a found checkerboard: tolerant where real boards differ, strict where OpenCV errs ------


@pytest.fixture(scope="module")
def printed_board():
    """A fronto-parallel 7x6 checkerboard (48 px squares) as a grey image, and its corners as OpenCV finds them."""
    import cv2

    board = Board("checkerboard", (7, 6), 0.1)
    grey = np.round(board.image(48) * 255).astype(np.uint8)
    found, corners = cv2.findChessboardCornersSB(grey, board.corners)
    assert found
    corners = corners.reshape(6, 7, 2).astype(np.float64)
    if corners[0, 0, 0] > corners[-1, -1, 0]:  # OpenCV may start from either end: numbered from the top-left here
        corners = corners[::-1, ::-1]
    return board, grey, corners


def _square_centre(grid: np.ndarray, row: int, column: int) -> tuple[int, int]:
    """Pixel (u, v) of the centre of square (row, column) of the print, counted from its top-left square."""
    square = grid[0, 1, 0] - grid[0, 0, 0]
    u = grid[0, 0, 0] + (column - 0.5) * square
    v = grid[0, 0, 1] + (row - 0.5) * square
    return round(u), round(v)


def test_square_colours_orient_the_printed_board(printed_board):
    from vhcap.calib.board import _canonical_order

    board, grey, corners = printed_board
    for turned in (corners, corners[::-1, ::-1]):
        grid, why = _canonical_order(grey, turned, board)
        assert why == "" and grid is not None
        # Corner 0 is the printed top-left one (the image's top-left here), whichever end OpenCV started from.
        assert np.linalg.norm(grid[0, 0] - corners[0, 0]) < 1e-9 or np.linalg.norm(grid[0, 0] - corners[-1, -1]) < 1e-9
        assert grid[0, 0, 0] < grid[0, -1, 0] and grid[0, 0, 1] < grid[-1, 0, 1]


def test_an_outer_square_a_little_off_colour_is_tolerated(printed_board):
    """The real rejects of the issue: one or two extrapolated outer squares a few grey levels past the threshold."""
    import cv2

    from vhcap.calib.board import _canonical_order

    board, grey, corners = printed_board
    image = grey.copy()
    dark, light = float(np.round(0.06 * 255)), float(np.round(0.86 * 255))
    past_threshold = int(0.5 * (dark + light) + 8)  # a black square gone light grey: 8 levels past half way
    for row, column in ((0, 0), (0, 2)):  # two black squares of the outer ring (row + column even)
        u, v = _square_centre(corners, row, column)
        cv2.rectangle(image, (u - 10, v - 10), (u + 10, v + 10), past_threshold, -1)
    grid, why = _canonical_order(image, corners, board)
    assert grid is not None, why


def test_a_side_of_white_margin_or_a_wrong_inner_square_is_refused(printed_board):
    import cv2

    from vhcap.calib.board import _canonical_order

    board, grey, corners = printed_board
    margin = grey.copy()
    columns = board.squares[0]
    for column in range(columns):  # the top row of squares painted white: as if OpenCV took the board's edge for
        u, v = _square_centre(corners, 0, column)  # a row of corners and the white margin were the outer ring
        cv2.rectangle(margin, (u - 20, v - 20), (u + 20, v + 20), 219, -1)
    grid, why = _canonical_order(margin, corners, board)
    assert grid is None and "4 of the 8 outer squares along its" in why
    inner = grey.copy()
    u, v = _square_centre(corners, 2, 2)  # a black inner square painted white
    cv2.rectangle(inner, (u - 20, v - 20), (u + 20, v + 20), 219, -1)
    grid, why = _canonical_order(inner, corners, board)
    assert grid is None and "inner squares have the other colour" in why
