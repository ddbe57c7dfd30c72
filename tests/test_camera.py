"""Camera geometry against OpenCV and against answers known exactly (round trips, look_at)."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from vhcap.calib import Camera

SIZE = (1280, 1024)


def random_camera(rng: np.random.Generator, *, name: str = "cam") -> Camera:
    """A camera with random pose, intrinsics and moderate distortion of every kind."""
    fx = rng.uniform(600.0, 1600.0)
    matrix = np.array(
        [
            [fx, 0.0, SIZE[0] / 2 + rng.uniform(-40, 40)],
            [0.0, fx * rng.uniform(0.98, 1.02), SIZE[1] / 2 + rng.uniform(-40, 40)],
            [0.0, 0.0, 1.0],
        ]
    )
    distortions = rng.uniform([-0.3, -0.1, -2e-3, -2e-3, -0.02], [0.3, 0.1, 2e-3, 2e-3, 0.02])
    return Camera(
        name=name,
        size=SIZE,
        matrix=matrix,
        distortions=distortions,
        rotation=rng.normal(size=3),
        translation=rng.uniform(-3.0, 3.0, size=3),
    )


def mild_camera() -> Camera:
    """The brief's mild lens: k1 = -0.1, k2 = 0.02, p1 = p2 = 1e-3, k3 = 0."""
    return Camera.look_at(
        "mild",
        SIZE,
        fov_deg=65.0,
        eye=(2.0, -4.0, 1.5),
        target=(0.0, 0.0, 1.0),
        distortions=(-0.1, 0.02, 1e-3, 1e-3, 0.0),
        principal_offset=(7.0, -5.0),
    )


def points_in_front(camera: Camera, rng: np.random.Generator, count: int, *, spread: float = 0.7) -> np.ndarray:
    """Random points_in_world, ndarray of shape (count, 3), 0.5-20 m in front of the camera."""
    depth = rng.uniform(0.5, 20.0, size=count)
    points_in_camera = np.stack(
        [rng.uniform(-spread, spread, count) * depth, rng.uniform(-spread, spread, count) * depth, depth], axis=-1
    )
    return (points_in_camera - camera.translation) @ camera.R  # R^T (X_cam - t) for each row


def image_grid(camera: Camera, step: int = 16) -> np.ndarray:
    """pixels_uv, ndarray of shape (N, 2), covering the whole image including its borders and corners."""
    width, height = camera.size
    u, v = np.meshgrid(np.r_[np.arange(0, width, step), width - 1], np.r_[np.arange(0, height, step), height - 1])
    return np.stack([u.ravel(), v.ravel()], axis=-1).astype(np.float64)


# -- projection ------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", range(10))
def test_project_matches_opencv(seed: int) -> None:
    rng = np.random.default_rng(seed)
    camera = random_camera(rng)
    points_in_world = points_in_front(camera, rng, 500)
    expected_uv, _ = cv2.projectPoints(points_in_world, camera.rotation, camera.translation, camera.matrix, camera.distortions)
    np.testing.assert_allclose(camera.project(points_in_world), expected_uv.reshape(-1, 2), rtol=0, atol=1e-6)


def test_project_without_distortion_is_the_pinhole_formula() -> None:
    rng = np.random.default_rng(1)
    camera = dataclasses.replace(random_camera(rng), distortions=np.zeros(5))
    points_in_world = points_in_front(camera, rng, 50)
    homogeneous = camera.camera_from_world(points_in_world) @ camera.matrix.T
    np.testing.assert_allclose(camera.project(points_in_world), homogeneous[:, :2] / homogeneous[:, 2:], atol=1e-9)


def test_project_is_vectorised_over_leading_axes() -> None:
    rng = np.random.default_rng(2)
    camera = random_camera(rng)
    points_in_world = points_in_front(camera, rng, 24).reshape(2, 3, 4, 3)
    pixels_uv = camera.project(points_in_world)
    assert pixels_uv.shape == (2, 3, 4, 2)
    np.testing.assert_array_equal(pixels_uv.reshape(-1, 2), camera.project(points_in_world.reshape(-1, 3)))
    assert camera.project(points_in_world[0, 0, 0]).shape == (2,)
    assert camera.depth(points_in_world).shape == (2, 3, 4)


def test_rotation_matrix_and_centre() -> None:
    rng = np.random.default_rng(3)
    camera = random_camera(rng)
    np.testing.assert_allclose(camera.R, cv2.Rodrigues(camera.rotation)[0], atol=1e-15)
    np.testing.assert_allclose(camera.R @ camera.R.T, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(camera.centre_in_world, -camera.R.T @ camera.translation, atol=1e-15)
    np.testing.assert_allclose(camera.camera_from_world(camera.centre_in_world), np.zeros(3), atol=1e-12)
    assert abs(camera.depth(camera.centre_in_world)) < 1e-12


def test_points_behind_the_camera_get_the_formula_value_and_negative_depth() -> None:
    camera = Camera.look_at("c", SIZE, fov_deg=60.0, eye=(0.0, -5.0, 1.0), target=(0.0, 0.0, 1.0))
    behind_in_world = np.array([[0.3, -8.0, 1.2]])  # 3 m behind the eye
    assert camera.depth(behind_in_world)[0] < 0
    pixels_uv = camera.project(behind_in_world)
    assert np.isfinite(pixels_uv).all()
    # Without distortion the formula mirrors the point through the centre: it lands where its reflection does.
    mirrored_in_world = 2 * camera.centre_in_world - behind_in_world
    np.testing.assert_allclose(pixels_uv, camera.project(mirrored_in_world), atol=1e-9)


# -- inverse: undistort and rays ---------------------------------------------------------------------


def test_undistort_round_trip_over_the_whole_image() -> None:
    camera = mild_camera()
    pixels_uv = image_grid(camera)
    normalised = camera.undistort(pixels_uv)
    points_in_camera = np.concatenate([normalised, np.ones_like(normalised[:, :1])], axis=-1) * 3.0
    points_in_world = (points_in_camera - camera.translation) @ camera.R
    np.testing.assert_allclose(camera.project(points_in_world), pixels_uv, rtol=0, atol=1e-6)


def test_undistort_recovers_normalised_coordinates_precisely() -> None:
    camera = mild_camera()
    rng = np.random.default_rng(4)
    points_in_world = points_in_front(camera, rng, 2000, spread=0.62)  # about the image's extent
    points_in_camera = camera.camera_from_world(points_in_world)
    expected = points_in_camera[:, :2] / points_in_camera[:, 2:]
    np.testing.assert_allclose(camera.undistort(camera.project(points_in_world)), expected, rtol=0, atol=1e-10)


def test_undistort_agrees_with_opencv() -> None:
    camera = mild_camera()
    pixels_uv = image_grid(camera, step=64)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    # OpenCV 5 folded undistortPointsIter's criteria into undistortPoints.
    expected = cv2.undistortPoints(pixels_uv.reshape(-1, 1, 2), camera.matrix, camera.distortions, criteria=criteria)
    np.testing.assert_allclose(camera.undistort(pixels_uv), expected.reshape(-1, 2), rtol=0, atol=1e-9)


def test_rays_point_from_the_centre_through_the_pixel() -> None:
    camera = mild_camera()
    pixels_uv = image_grid(camera, step=32)[:1350].reshape(-1, 5, 2)  # leading axes survive
    directions_in_world = camera.rays(pixels_uv)
    assert directions_in_world.shape == pixels_uv.shape[:-1] + (3,)
    np.testing.assert_allclose(np.linalg.norm(directions_in_world, axis=-1), 1.0, atol=1e-12)
    for distance in (0.5, 4.0, 30.0):
        points_in_world = camera.centre_in_world + distance * directions_in_world
        assert (camera.depth(points_in_world) > 0).all()
        np.testing.assert_allclose(camera.project(points_in_world), pixels_uv, rtol=0, atol=1e-6)


# -- look_at -------------------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("eye", "target"),
    [((0.0, -5.0, 1.5), (0.0, 0.0, 1.0)), ((4.0, 3.0, 2.5), (0.2, -0.1, 0.9)), ((-3.0, 0.5, 0.2), (1.0, 0.0, 1.8))],
)
def test_look_at_aims_at_the_target_with_world_up_image_up(eye: tuple, target: tuple) -> None:
    offset = (12.0, -8.0)
    camera = Camera.look_at("c", SIZE, fov_deg=70.0, eye=eye, target=target, principal_offset=offset)
    width, height = SIZE
    principal_uv = np.array([(width - 1) / 2 + offset[0], (height - 1) / 2 + offset[1]])
    np.testing.assert_allclose(camera.matrix[:2, 2], principal_uv)
    np.testing.assert_allclose(camera.project(np.array(target)), principal_uv, atol=1e-9)
    np.testing.assert_allclose(camera.centre_in_world, eye, atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(camera.R), 1.0, atol=1e-12)
    # Image y (down) in world coordinates is R's second row: it must point against world up.
    assert camera.R[1] @ np.array([0.0, 0.0, 1.0]) < 0
    above_uv = camera.project(np.array(target) + (0.0, 0.0, 0.1))
    assert above_uv[1] < principal_uv[1]


def test_look_at_is_not_mirrored() -> None:
    # Looking along world +y with z up, world +x is to the right, as in a photograph.
    camera = Camera.look_at("c", SIZE, fov_deg=60.0, eye=(0.0, -5.0, 1.0), target=(0.0, 0.0, 1.0))
    centre_uv = camera.project(np.array([0.0, 0.0, 1.0]))
    right_uv = camera.project(np.array([0.5, 0.0, 1.0]))
    assert right_uv[0] > centre_uv[0]
    np.testing.assert_allclose(right_uv[1], centre_uv[1], atol=1e-9)


def test_look_at_field_of_view_sets_the_focal_length() -> None:
    camera = Camera.look_at("c", (640, 480), fov_deg=90.0, eye=(0, -2, 1), target=(0, 0, 1))
    assert camera.matrix[0, 0] == pytest.approx(320.0)  # (640 / 2) / tan(45 deg)
    assert camera.matrix[1, 1] == camera.matrix[0, 0]
    fov60 = Camera.look_at("c", SIZE, fov_deg=60.0, eye=(0, -2, 1), target=(0, 0, 1))
    assert fov60.matrix[0, 0] == pytest.approx(640.0 / math.tan(math.radians(30.0)))
    # The left and right image edges (pixel -0.5 and width - 0.5 at the borders) are fov apart.
    rays = fov60.rays(np.array([[-0.5, 511.5], [1279.5, 511.5]]))
    assert math.degrees(math.acos(rays[0] @ rays[1])) == pytest.approx(60.0)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"eye": (0, 0, 1), "target": (0, 0, 1)}, "same point"),
        ({"eye": (0, 0, 5), "target": (0, 0, 1)}, "parallel to up"),
        ({"eye": (0, -1, 1), "target": (0, 0, 1), "fov_deg": 180.0}, "fov_deg"),
        ({"eye": (0, -1), "target": (0, 0, 1)}, "eye"),
    ],
)
def test_look_at_rejects_degenerate_set_ups(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        Camera.look_at("c", SIZE, **{"fov_deg": 60.0, **kwargs})


# -- value object -------------------------------------------------------------------------------------


def test_scaled_and_with_name() -> None:
    rng = np.random.default_rng(5)
    camera = random_camera(rng)
    in_millimetres = camera.scaled(1000.0)
    np.testing.assert_array_equal(in_millimetres.translation, camera.translation * 1000.0)
    np.testing.assert_array_equal(in_millimetres.rotation, camera.rotation)
    points_in_world = points_in_front(camera, rng, 20)
    np.testing.assert_allclose(in_millimetres.project(points_in_world * 1000.0), camera.project(points_in_world), atol=1e-6)
    np.testing.assert_allclose(in_millimetres.centre_in_world, camera.centre_in_world * 1000.0)
    renamed = camera.with_name("other")
    assert renamed.name == "other" and renamed != camera and renamed.with_name("cam") == camera


def test_fields_are_normalised_and_frozen() -> None:
    camera = Camera(
        name="p2s",
        size=(1088.0, 1920.0),  # Pose2Sim writes sizes as floats
        matrix=[[1000, 0, 543.5], [0, 1000, 959.5], [0, 0, 1]],
        distortions=[0.01, -0.002, 1e-5, 2e-5],  # and four coefficients
        rotation=np.array([[0.1], [0.2], [0.3]]),  # cv2's (3, 1) vectors
        translation=(1, 2, 3),
    )
    assert camera.size == (1088, 1920) and all(type(length) is int for length in camera.size)
    np.testing.assert_array_equal(camera.distortions, [0.01, -0.002, 1e-5, 2e-5, 0.0])
    for key in ("matrix", "distortions", "rotation", "translation"):
        array = getattr(camera, key)
        assert array.dtype == np.float64 and array.flags.c_contiguous and not array.flags.writeable
    assert camera.rotation.shape == (3,) and camera.K is camera.matrix
    with pytest.raises(dataclasses.FrozenInstanceError):
        camera.name = "x"  # type: ignore[misc]
    assert camera == dataclasses.replace(camera) and hash(camera) == hash(dataclasses.replace(camera))


GOOD = dict(
    name="front",
    size=(640, 480),
    matrix=[[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]],
    distortions=[0.0] * 5,
    rotation=[0.0] * 3,
    translation=[0.0] * 3,
)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("matrix", [[1.0, 0.0], [0.0, 1.0], [0.0, 0.0]]),
        ("matrix", [[500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.1, 1.0]]),
        ("matrix", [[-500.0, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]),
        ("matrix", [[np.nan, 0.0, 319.5], [0.0, 500.0, 239.5], [0.0, 0.0, 1.0]]),
        ("distortions", [0.0] * 6),
        ("rotation", [0.0, 0.0, 0.0, 0.0]),
        ("rotation", "abc"),
        ("translation", [0.0, np.inf, 0.0]),
        ("translation", [[0.0, 0.0, 0.0]] * 2),
        ("size", (0, 480)),
        ("size", (640.5, 480)),
        ("size", (640,)),
        ("size", (True, 480)),
    ],
)
def test_bad_fields_raise_value_error_naming_camera_and_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"'front'.*{field}"):
        Camera(**{**GOOD, field: value})


def test_bad_point_arrays_are_refused() -> None:
    camera = Camera(**GOOD)
    with pytest.raises(ValueError, match="points_in_world"):
        camera.project(np.zeros((4, 2)))
    with pytest.raises(ValueError, match="pixels_uv"):
        camera.undistort(np.zeros((4, 3)))
