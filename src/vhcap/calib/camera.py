"""A calibrated pinhole camera with OpenCV's five-coefficient distortion model.

Conventions (the same as OpenCV and aniposelib):

- the camera frame has x to the right of the image, y down and z forward (along the optical axis);
- ``rotation`` is the Rodrigues vector of the world-to-camera rotation R and ``translation`` is t,
  so ``point_in_camera = R @ point_in_world + t`` with t in metres;
- pixel coordinates are (u, v) = (column, row), the centre of the top-left pixel being (0, 0);
- ``distortions`` are (k1, k2, p1, p2, k3), applied to normalised coordinates (x/z, y/z).
"""

from __future__ import annotations

import dataclasses
import functools
import logging
import math
import numbers
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

FloatArray = npt.NDArray[np.float64]

# Newton on the distortion function converges quadratically for mild lenses; the cap only
# matters for points where the model folds over (strong distortion far outside the image).
UNDISTORT_MAX_ITERATIONS = 30
UNDISTORT_TOLERANCE = 1e-15


@dataclass(frozen=True, eq=False)
class Camera:
    """One calibrated camera: intrinsics, distortion and world-to-camera pose.

    Arrays are stored as read-only contiguous float64; ``distortions`` given with four
    coefficients (k1, k2, p1, p2), as Pose2Sim writes them, get k3 = 0.
    """

    name: str
    size: tuple[int, int]  # (width, height) in pixels
    matrix: FloatArray  # (3, 3) K
    distortions: FloatArray  # (5,) k1, k2, p1, p2, k3
    rotation: FloatArray  # (3,) Rodrigues vector, world -> camera
    translation: FloatArray  # (3,) metres, world -> camera

    def __post_init__(self) -> None:
        if not isinstance(self.name, str):
            raise ValueError(f"camera name must be a string, got {type(self.name).__name__}: {self.name!r}")
        set_field = functools.partial(object.__setattr__, self)
        set_field("size", _as_size(self.name, self.size))
        matrix = _as_array(self.name, "matrix", self.matrix, ((3, 3),))
        if not np.array_equal(matrix[2], [0.0, 0.0, 1.0]):
            raise ValueError(f"camera {self.name!r}: matrix: last row must be [0, 0, 1], got {matrix[2].tolist()}")
        if matrix[0, 0] <= 0 or matrix[1, 1] <= 0 or matrix[1, 0] != 0:
            raise ValueError(
                f"camera {self.name!r}: matrix: expected fx > 0, fy > 0 and K[1, 0] = 0, got {matrix.tolist()}"
            )
        set_field("matrix", _frozen(matrix))
        distortion_shapes = ((5,), (4,), (1, 5), (5, 1), (1, 4), (4, 1))
        distortions = _as_array(self.name, "distortions", self.distortions, distortion_shapes)
        set_field("distortions", _frozen(np.pad(distortions.ravel(), (0, 5 - distortions.size))))
        vector_shapes = ((3,), (3, 1), (1, 3))  # cv2 hands out (3, 1) vectors
        set_field("rotation", _frozen(_as_array(self.name, "rotation", self.rotation, vector_shapes).ravel()))
        set_field("translation", _frozen(_as_array(self.name, "translation", self.translation, vector_shapes).ravel()))

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def look_at(
        cls,
        name: str,
        size: tuple[int, int],
        *,
        fov_deg: float,
        eye: npt.ArrayLike,
        target: npt.ArrayLike,
        up: npt.ArrayLike = (0.0, 0.0, 1.0),
        distortions: npt.ArrayLike = (0.0, 0.0, 0.0, 0.0, 0.0),
        principal_offset: tuple[float, float] = (0.0, 0.0),
    ) -> Camera:
        """A camera at ``eye`` looking at ``target`` with world ``up`` appearing up in the image.

        ``fov_deg`` is the horizontal field of view: fx = fy = (width / 2) / tan(fov / 2). The
        principal point is the image centre ((w - 1) / 2, (h - 1) / 2) plus ``principal_offset``.
        """
        width, height = _as_size(name, size)
        if not 0.0 < fov_deg < 180.0:
            raise ValueError(f"camera {name!r}: fov_deg must be in (0, 180), got {fov_deg!r}")
        eye_in_world = _as_array(name, "eye", eye, ((3,),))
        target_in_world = _as_array(name, "target", target, ((3,),))
        up_in_world = _as_array(name, "up", up, ((3,),))
        forward = target_in_world - eye_in_world
        if np.linalg.norm(forward) == 0.0:
            raise ValueError(f"camera {name!r}: eye and target are the same point {eye_in_world.tolist()}")
        forward /= np.linalg.norm(forward)
        # x = forward × up points to the image right for a right-handed world; y = z × x is then
        # image-down, which has a negative dot product with world up (the image is not mirrored).
        right = np.cross(forward, up_in_world)
        if np.linalg.norm(right) < 1e-9 * max(np.linalg.norm(up_in_world), 1e-300):
            raise ValueError(f"camera {name!r}: viewing direction {forward.tolist()} is parallel to up")
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)
        camera_from_world_rotation = np.stack([right, down, forward])
        focal = (width / 2.0) / math.tan(math.radians(fov_deg) / 2.0)
        matrix = np.array(
            [
                [focal, 0.0, (width - 1) / 2.0 + principal_offset[0]],
                [0.0, focal, (height - 1) / 2.0 + principal_offset[1]],
                [0.0, 0.0, 1.0],
            ]
        )
        rotation, _ = cv2.Rodrigues(camera_from_world_rotation)
        return cls(
            name=name,
            size=(width, height),
            matrix=matrix,
            distortions=np.asarray(distortions, dtype=np.float64),
            rotation=rotation.ravel(),
            translation=-camera_from_world_rotation @ eye_in_world,
        )

    def scaled(self, factor: float) -> Camera:
        """The same camera with its translation (and so its world) scaled by ``factor``, e.g. 1e-3 for mm -> m."""
        return dataclasses.replace(self, translation=self.translation * float(factor))

    def with_name(self, name: str) -> Camera:
        return dataclasses.replace(self, name=name)

    # -- derived quantities -------------------------------------------------------------------

    @property
    def K(self) -> FloatArray:  # noqa: N802 - the usual name of the intrinsic matrix
        return self.matrix

    @functools.cached_property
    def R(self) -> FloatArray:  # noqa: N802 - the usual name of the rotation matrix
        """ndarray of shape (3, 3): the world-to-camera rotation."""
        camera_from_world_rotation, _ = cv2.Rodrigues(self.rotation)
        return _frozen(camera_from_world_rotation)

    @functools.cached_property
    def centre_in_world(self) -> FloatArray:
        """ndarray of shape (3,): the optical centre, -R^T t."""
        return _frozen(-self.R.T @ self.translation)

    # -- geometry -----------------------------------------------------------------------------

    def camera_from_world(self, points_in_world: npt.ArrayLike) -> FloatArray:
        """ndarray of shape (..., 3) -> ndarray of shape (..., 3): points in the camera frame."""
        points = _points(points_in_world, 3, "points_in_world")
        return points @ self.R.T + self.translation

    def depth(self, points_in_world: npt.ArrayLike) -> FloatArray:
        """ndarray of shape (..., 3) -> ndarray of shape (...): z in the camera frame (> 0 in front)."""
        return self.camera_from_world(points_in_world)[..., 2]

    def project(self, points_in_world: npt.ArrayLike) -> FloatArray:
        """ndarray of shape (..., 3) -> pixels_uv, ndarray of shape (..., 2), (u, v), distortion applied.

        Matches ``cv2.projectPoints``. Points behind the camera get the formula's value (mirrored
        through the centre, inf or nan on the z = 0 plane); mask them with :meth:`depth`.
        """
        points_in_camera = self.camera_from_world(points_in_world)
        with np.errstate(divide="ignore", invalid="ignore"):
            normalised = points_in_camera[..., :2] / points_in_camera[..., 2:3]
        return self._pixels_from_distorted(distort_normalised(normalised, self.distortions))

    def undistort(self, pixels_uv: npt.ArrayLike) -> FloatArray:
        """pixels_uv, ndarray of shape (..., 2), (u, v) -> ndarray of shape (..., 2): (x/z, y/z) undistorted.

        Inverts the distortion model by Newton's method; for mild lenses the result is exact to
        about 1e-15 in normalised coordinates.
        """
        pixels = _points(pixels_uv, 2, "pixels_uv")
        (fx, skew, cx), (_, fy, cy) = self.matrix[0], self.matrix[1]
        distorted_y = (pixels[..., 1] - cy) / fy
        distorted_x = (pixels[..., 0] - cx - skew * distorted_y) / fx
        return _undistort(np.stack([distorted_x, distorted_y], axis=-1), self.distortions)

    def rays(self, pixels_uv: npt.ArrayLike) -> FloatArray:
        """pixels_uv, ndarray of shape (..., 2) -> directions_in_world, ndarray of shape (..., 3).

        Unit vectors from :attr:`centre_in_world` through the (undistorted) pixels.
        """
        normalised = self.undistort(pixels_uv)
        directions_in_camera = np.concatenate([normalised, np.ones_like(normalised[..., :1])], axis=-1)
        directions_in_camera /= np.linalg.norm(directions_in_camera, axis=-1, keepdims=True)
        return directions_in_camera @ self.R  # R^T d for each row d

    def _pixels_from_distorted(self, distorted: FloatArray) -> FloatArray:
        (fx, skew, cx), (_, fy, cy) = self.matrix[0], self.matrix[1]
        u = fx * distorted[..., 0] + skew * distorted[..., 1] + cx
        v = fy * distorted[..., 1] + cy
        return np.stack([u, v], axis=-1)

    # -- value semantics (fields hold arrays, so the generated ones would not work) ------------

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (
            self.name == other.name
            and self.size == other.size
            and all(
                np.array_equal(getattr(self, key), getattr(other, key))
                for key in ("matrix", "distortions", "rotation", "translation")
            )
        )

    def __hash__(self) -> int:
        return hash((self.name, self.size, self.matrix.tobytes(), self.rotation.tobytes(), self.translation.tobytes()))

    def __repr__(self) -> str:
        return (
            f"Camera(name={self.name!r}, size={self.size}, matrix={self.matrix.tolist()}, "
            f"distortions={self.distortions.tolist()}, rotation={self.rotation.tolist()}, "
            f"translation={self.translation.tolist()})"
        )


# -- distortion model (OpenCV's, on normalised coordinates) -------------------------------------


def distort_normalised(normalised: FloatArray, distortions: FloatArray) -> FloatArray:
    """ndarray of shape (..., 2), (x, y) undistorted -> ndarray of shape (..., 2) distorted."""
    k1, k2, p1, p2, k3 = distortions
    x, y = normalised[..., 0], normalised[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xy = x * y
    distorted_x = x * radial + 2.0 * p1 * xy + p2 * (r2 + 2.0 * x * x)
    distorted_y = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * xy
    return np.stack([distorted_x, distorted_y], axis=-1)


def _undistort(distorted: FloatArray, distortions: FloatArray) -> FloatArray:
    """Solve distort_normalised(x) = distorted by Newton's method with the analytic 2x2 Jacobian."""
    k1, k2, p1, p2, k3 = distortions
    target_x, target_y = distorted[..., 0], distorted[..., 1]
    x, y = target_x.copy(), target_y.copy()
    if not distortions.any():
        return np.stack([x, y], axis=-1)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        for _ in range(UNDISTORT_MAX_ITERATIONS):
            r2 = x * x + y * y
            radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
            radial_slope = k1 + r2 * (2.0 * k2 + 3.0 * k3 * r2)  # d radial / d r2
            residual_x = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - target_x
            residual_y = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - target_y
            dxd_dx = radial + 2.0 * x * x * radial_slope + 2.0 * p1 * y + 6.0 * p2 * x
            dyd_dy = radial + 2.0 * y * y * radial_slope + 6.0 * p1 * y + 2.0 * p2 * x
            cross = 2.0 * x * y * radial_slope + 2.0 * p1 * x + 2.0 * p2 * y  # dxd/dy = dyd/dx
            determinant = dxd_dx * dyd_dy - cross * cross
            step_x = (dyd_dy * residual_x - cross * residual_y) / determinant
            step_y = (dxd_dx * residual_y - cross * residual_x) / determinant
            x -= step_x
            y -= step_y
            if not (np.abs(step_x) > UNDISTORT_TOLERANCE).any() and not (np.abs(step_y) > UNDISTORT_TOLERANCE).any():
                break  # "not any(> tol)": nan steps, where the model folds over, count as done
    return np.stack([x, y], axis=-1)


# -- input checks ----------------------------------------------------------------------------------


def _as_array(camera_name: str, field: str, value: Any, shapes: tuple[tuple[int, ...], ...]) -> FloatArray:
    try:
        array = np.array(value, dtype=np.float64)  # a copy: callers' arrays stay theirs
    except (TypeError, ValueError) as exc:
        raise ValueError(f"camera {camera_name!r}: {field}: expected numbers, got {value!r} ({exc})") from None
    if array.shape not in shapes:
        expected = " or ".join(str(shape) for shape in shapes[:2])
        raise ValueError(f"camera {camera_name!r}: {field}: expected shape {expected}, got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"camera {camera_name!r}: {field}: non-finite value in {array.tolist()}")
    return array


def _as_size(camera_name: str, size: Any) -> tuple[int, int]:
    try:
        width, height = size
    except (TypeError, ValueError):
        raise ValueError(f"camera {camera_name!r}: size: expected (width, height), got {size!r}") from None
    result = []
    for value in (width, height):
        integral = isinstance(value, numbers.Integral) or (
            isinstance(value, numbers.Real) and float(value).is_integer()
        )
        if isinstance(value, (bool, np.bool_)) or not integral or value <= 0:
            raise ValueError(f"camera {camera_name!r}: size: expected two positive integers, got {size!r}")
        result.append(int(value))
    return result[0], result[1]


def _points(values: npt.ArrayLike, dimension: int, what: str) -> FloatArray:
    points = np.asarray(values, dtype=np.float64)
    if points.ndim == 0 or points.shape[-1] != dimension:
        raise ValueError(f"{what}: expected an array of shape (..., {dimension}), got {points.shape}")
    return points


def _frozen(array: FloatArray) -> FloatArray:
    array = np.ascontiguousarray(array, dtype=np.float64)
    array.setflags(write=False)
    return array
