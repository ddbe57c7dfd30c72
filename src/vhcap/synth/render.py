"""Ray-cast renderer of the synthetic studio: a box room, one or more lamps with soft shadows, the body's primitives.

The room is static, so what each camera sees of it is traced once (:func:`trace_room`); each frame then only
intersects the pixel rays with the body and the room points' light paths with the body (:func:`render_body`).
Each pixel averages ``S`` sub-pixel rays (sample 0 at the pixel centre), which gives the partial-coverage pixels a real
camera shows along the outline; the truth labels are those of the centre ray.

Several lamps add up: the ambient of the room is the sum of the lamps' ambients, and each lamp's direct light reaches a
point unless the body hides that lamp. A room point hidden from at least one lamp is labelled shadow.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

from vhcap.calib.camera import Camera

#: Sub-pixel offsets (du, dv) of the rays of one pixel; the first is the pixel centre (OpenCV: pixel centres at integers).
SUBPIXEL_OFFSETS = np.array([[0.0, 0.0], [-0.3, -0.3], [0.3, -0.3], [-0.3, 0.3], [0.3, 0.3]])

LABEL_ROOM, LABEL_SHADOW, LABEL_CLOTHES, LABEL_SKIN0 = 0, 1, 2, 3
_FAR = 1e30  # fastmath assumes no infinities
#: Period (metres along the body) of a striped shirt's bands, when render_body is not told otherwise.
STRIPE_PERIOD = 0.05


@dataclass(frozen=True)
class Light:
    """A lamp: a small sphere (soft shadows) plus ambient light, radiance factors in 0..1 of full scale.

    Direct light falls off as (reference_distance / d) ** falloff: a studio lamp with a diffuser is far gentler than
    the inverse square of a bare bulb, and a gentle falloff keeps the person unsaturated while the floor where the
    shadow falls is still lit well above ambient (so the shadow is much darker than its surroundings).
    """

    position: tuple[float, float, float] = (0.8, -1.8, 3.1)
    radius: float = 0.12
    intensity: float = 0.70  # direct light at normal incidence, at ``reference_distance``
    ambient: float = 0.28
    reference_distance: float = 3.5
    falloff: float = 0.5

    def direct(self, cos: npt.NDArray[np.float64], distance: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
        """Direct irradiance for incidence cosines and distances (same formula as the kernel's)."""
        return self.intensity * np.maximum(cos, 0.0) * (self.reference_distance / np.maximum(distance, 1.0)) ** self.falloff

    def sample_positions(self, n: int) -> npt.NDArray[np.float64]:
        """Points on the lamp, one per sub-pixel ray (the first at its centre), ``ndarray of shape (n, 3)``."""
        angles = np.arange(n - 1) * (2 * np.pi / max(n - 1, 1))
        offsets = np.zeros((n, 3))
        offsets[1:, 0] = self.radius * np.cos(angles)
        offsets[1:, 1] = self.radius * np.sin(angles)
        offsets[1:, 2] = self.radius * 0.5 * np.cos(2 * angles)
        return np.asarray(self.position) + offsets


@dataclass(frozen=True)
class RoomView:
    """What one camera sees of the empty room, per pixel and sub-pixel ray ``(H, W, S, ...)``."""

    camera: Camera
    rays_in_world: npt.NDArray[np.float32]  # (H, W, S, 3) unit directions
    room_points_in_world: npt.NDArray[np.float32]  # (H, W, S, 3)
    room_lit: npt.NDArray[np.float32]  # (H, W, S, 3) BGR radiance, lamp visible
    room_dark: npt.NDArray[np.float32]  # (H, W, S, 3) BGR radiance, every lamp hidden by the body (ambient only)
    room_direct: npt.NDArray[np.float32]  # (H, W, S, L, 3) BGR radiance each lamp adds where it is not hidden
    lights: tuple[Light, ...]  # the L lamps the room was lit with; render_body must be given the same

    def empty_image(self) -> npt.NDArray[np.float32]:
        """The empty studio, ``(H, W, 3)`` BGR float radiance (0..1)."""
        return self.room_lit.mean(axis=2)


def pixel_rays(camera: Camera, offsets: npt.NDArray[np.float64] = SUBPIXEL_OFFSETS) -> npt.NDArray[np.float64]:
    """Unit world directions of every pixel's sub-pixel rays, ``ndarray of shape (H, W, S, 3)``."""
    w, h = camera.size
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    uv = np.stack([u[..., None] + offsets[:, 0], v[..., None] + offsets[:, 1]], axis=-1)
    return camera.rays(uv)


def lamp_tuple(light: Light | Sequence[Light]) -> tuple[Light, ...]:
    """One lamp or several, as a non-empty tuple."""
    lights = (light,) if isinstance(light, Light) else tuple(light)
    if not lights or not all(isinstance(lamp, Light) for lamp in lights):
        raise ValueError(f"expected a Light or a non-empty sequence of Lights, got {light!r}")
    return lights


def trace_room(
    camera: Camera, room_half_size: tuple[float, float], room_height: float,
    albedo_at: "callable", light: Light | Sequence[Light], *, offsets: npt.NDArray[np.float64] = SUBPIXEL_OFFSETS,
) -> RoomView:
    """Trace the camera's rays to the walls, floor and ceiling of the box room, lit by one lamp or several.

    ``albedo_at(surface, points (N, 3)) -> (N, 3)`` gives the texture; surfaces are 0 floor, 1 ceiling, 2 wall x-,
    3 wall x+, 4 wall y-, 5 wall y+.
    """
    lights = lamp_tuple(light)
    rays = pixel_rays(camera, offsets)
    origin = camera.centre_in_world
    hx, hy = room_half_size
    flat = rays.reshape(-1, 3)
    with np.errstate(divide="ignore", invalid="ignore"):
        candidates = np.stack([
            np.where(flat[:, 2] < 0, (0.0 - origin[2]) / flat[:, 2], np.inf),
            np.where(flat[:, 2] > 0, (room_height - origin[2]) / flat[:, 2], np.inf),
            np.where(flat[:, 0] < 0, (-hx - origin[0]) / flat[:, 0], np.inf),
            np.where(flat[:, 0] > 0, (hx - origin[0]) / flat[:, 0], np.inf),
            np.where(flat[:, 1] < 0, (-hy - origin[1]) / flat[:, 1], np.inf),
            np.where(flat[:, 1] > 0, (hy - origin[1]) / flat[:, 1], np.inf),
        ], axis=1)
    surface = np.argmin(candidates, axis=1)
    t = candidates[np.arange(len(flat)), surface]
    points = origin + t[:, None] * flat
    normals = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0]], float)[surface]
    albedo = np.zeros_like(points)
    for s in range(6):
        sel = surface == s
        if sel.any():
            albedo[sel] = albedo_at(s, points[sel])
    n_sub = rays.shape[2]
    directs = []
    for lamp_light in lights:
        lamp = np.tile(lamp_light.sample_positions(n_sub), (rays.shape[0] * rays.shape[1], 1))
        to_lamp = lamp - points
        dist = np.sqrt(np.sum(to_lamp**2, axis=1))
        directs.append(lamp_light.direct(np.sum(normals * to_lamp, axis=1) / dist, dist))
    ambient = sum(lamp_light.ambient for lamp_light in lights)
    # summed in this order, one lamp gives exactly the radiance the single-lamp renderer gave
    total = ambient + directs[0]
    for direct in directs[1:]:
        total = total + direct
    lit = albedo * total[:, None]
    dark = albedo * ambient
    direct_each = albedo[:, None, :] * np.stack(directs, axis=1)[:, :, None]
    shape = rays.shape
    return RoomView(
        camera=camera,
        rays_in_world=rays.astype(np.float32),
        room_points_in_world=points.reshape(shape).astype(np.float32),
        room_lit=lit.reshape(shape).astype(np.float32),
        room_dark=dark.reshape(shape).astype(np.float32),
        room_direct=direct_each.reshape(shape[:3] + (len(lights), 3)).astype(np.float32),
        lights=lights,
    )


def bounding_spheres(capsules: npt.NDArray[np.float64], ellipsoids: npt.NDArray[np.float64]) -> tuple[np.ndarray, ...]:
    """Per-primitive and whole-body bounding spheres ``(N, 4)`` (centre, radius), for early exits."""
    cap = np.empty((len(capsules), 4))
    cap[:, :3] = 0.5 * (capsules[:, 0:3] + capsules[:, 3:6])
    cap[:, 3] = 0.5 * np.linalg.norm(capsules[:, 3:6] - capsules[:, 0:3], axis=1) + capsules[:, 6]
    ell = np.empty((len(ellipsoids), 4))
    ell[:, :3] = ellipsoids[:, 0:3]
    ell[:, 3] = ellipsoids[:, 12:15].max(axis=1)
    spheres = np.concatenate([cap, ell])
    lo = (spheres[:, :3] - spheres[:, 3:]).min(axis=0)
    hi = (spheres[:, :3] + spheres[:, 3:]).max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = np.max(np.linalg.norm(spheres[:, :3] - centre, axis=1) + spheres[:, 3])
    return cap, ell, np.array([centre[0], centre[1], centre[2], radius])


def render_body(
    view: RoomView, capsules: npt.NDArray[np.float64], capsule_albedo: npt.NDArray[np.float64],
    capsule_label: npt.NDArray[np.int8], ellipsoids: npt.NDArray[np.float64],
    ellipsoid_albedo: npt.NDArray[np.float64], ellipsoid_label: npt.NDArray[np.int8], light: Light | Sequence[Light],
    *, out_image: npt.NDArray[np.float32], out_label: npt.NDArray[np.uint8],
    capsule_stripe_albedo: npt.NDArray[np.float64] | None = None, capsule_striped: npt.NDArray[np.bool_] | None = None,
    ellipsoid_stripe_albedo: npt.NDArray[np.float64] | None = None,
    ellipsoid_striped: npt.NDArray[np.bool_] | None = None, stripe_period: float = STRIPE_PERIOD,
) -> None:
    """Render one frame of one camera into ``out_image`` ((H, W, 3) float32 BGR radiance) and ``out_label`` ((H, W)).

    Labels (centre ray): 0 room lit by every lamp, 1 room in the body's shadow of at least one lamp, 2 clothes,
    3 + k skin part k (PART_NAMES). Primitive labels: -1 clothes, k >= 0 skin part. ``light`` must be the lamp (or
    lamps) ``view`` was traced with.

    Striped primitives (``*_striped``, default none) alternate their albedo with ``*_stripe_albedo`` in bands
    ``stripe_period`` metres wide along the primitive: along a capsule's axis, along an ellipsoid's local z (up the
    torso), so the stripes are horizontal on a standing person and move with the body.
    """
    h, w, n_sub, _ = view.rays_in_world.shape
    if out_image.shape != (h, w, 3) or out_label.shape != (h, w):
        raise ValueError(f"output buffers must be ({h}, {w}, 3) and ({h}, {w}), got {out_image.shape}, {out_label.shape}")
    lights = lamp_tuple(light)
    if lights != view.lights:
        raise ValueError(f"render_body was given lamps {lights} but the room was traced with {view.lights}")
    if not stripe_period > 0:
        raise ValueError(f"stripe_period must be positive, got {stripe_period}")
    cap_stripes, cap_striped = _stripes_of(capsule_albedo, capsule_stripe_albedo, capsule_striped, "capsule")
    ell_stripes, ell_striped = _stripes_of(ellipsoid_albedo, ellipsoid_stripe_albedo, ellipsoid_striped, "ellipsoid")
    cap_bs, ell_bs, body_bs = bounding_spheres(capsules, ellipsoids)
    lamps = np.stack([lamp.sample_positions(n_sub) for lamp in lights])
    _render_kernel(
        view.rays_in_world, np.ascontiguousarray(view.camera.centre_in_world, np.float64),
        view.room_points_in_world, view.room_lit, view.room_dark, view.room_direct,
        np.ascontiguousarray(capsules, np.float64), np.ascontiguousarray(capsule_albedo, np.float64),
        np.ascontiguousarray(capsule_label, np.int64), cap_bs, cap_stripes, cap_striped,
        np.ascontiguousarray(ellipsoids, np.float64), np.ascontiguousarray(ellipsoid_albedo, np.float64),
        np.ascontiguousarray(ellipsoid_label, np.int64), ell_bs, ell_stripes, ell_striped, body_bs,
        lamps, np.array([lamp.intensity for lamp in lights]), float(sum(lamp.ambient for lamp in lights)),
        np.array([lamp.reference_distance for lamp in lights]), np.array([lamp.falloff for lamp in lights]),
        float(stripe_period), out_image, out_label,
    )


def _stripes_of(albedo: npt.NDArray[np.float64], stripe_albedo: npt.NDArray[np.float64] | None,
                striped: npt.NDArray[np.bool_] | None, kind: str) -> tuple[np.ndarray, np.ndarray]:
    n = len(albedo)
    if (stripe_albedo is None) != (striped is None):
        raise ValueError(f"give both {kind}_stripe_albedo and {kind}_striped, or neither")
    if stripe_albedo is None:
        return np.ascontiguousarray(albedo, np.float64), np.zeros(n, np.int64)
    stripe_albedo, striped = np.asarray(stripe_albedo), np.asarray(striped)
    if stripe_albedo.shape != (n, 3) or striped.shape != (n,):
        raise ValueError(f"{kind}_stripe_albedo must be ({n}, 3) and {kind}_striped ({n},), "
                         f"got {stripe_albedo.shape} and {striped.shape}")
    return np.ascontiguousarray(stripe_albedo, np.float64), striped.astype(np.int64)


# --- kernel ----------------------------------------------------------------------------------------------------------

@numba.njit(cache=True, fastmath=True, inline="always")
def _sphere_on_ray(ox, oy, oz, dx, dy, dz, cx, cy, cz, r, tmax):
    """Does the ray segment o + t d, 0 <= t <= tmax (|d| = 1) touch the sphere?"""
    px, py, pz = ox - cx, oy - cy, oz - cz
    b = px * dx + py * dy + pz * dz
    c = px * px + py * py + pz * pz - r * r
    if c <= 0.0:
        return True
    if b > 0.0:
        return False
    h = b * b - c
    if h < 0.0:
        return False
    return -b - np.sqrt(h) <= tmax


@numba.njit(cache=True, fastmath=True, inline="always")
def _capsule_hit(ox, oy, oz, dx, dy, dz, cap):
    """Entry distance of the ray into a capsule (|d| = 1), 0 if the origin is inside, -1 if it misses."""
    ax, ay, az, bx, by, bz, r = cap[0], cap[1], cap[2], cap[3], cap[4], cap[5], cap[6]
    bax, bay, baz = bx - ax, by - ay, bz - az
    oax, oay, oaz = ox - ax, oy - ay, oz - az
    baba = bax * bax + bay * bay + baz * baz
    s = (oax * bax + oay * bay + oaz * baz) / baba
    s = min(1.0, max(0.0, s))
    qx, qy, qz = oax - s * bax, oay - s * bay, oaz - s * baz
    if qx * qx + qy * qy + qz * qz <= r * r:
        return 0.0
    bard = bax * dx + bay * dy + baz * dz
    baoa = bax * oax + bay * oay + baz * oaz
    rdoa = dx * oax + dy * oay + dz * oaz
    oaoa = oax * oax + oay * oay + oaz * oaz
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    h = b * b - a * c
    if h >= 0.0 and a > 1e-12:
        t = (-b - np.sqrt(h)) / a
        y = baoa + t * bard
        if y > 0.0 and y < baba:
            return t if t > 0.0 else -1.0
    # the end caps
    best = -1.0
    for k in range(2):
        cx = oax if k == 0 else ox - bx
        cy = oay if k == 0 else oy - by
        cz = oaz if k == 0 else oz - bz
        b2 = dx * cx + dy * cy + dz * cz
        c2 = cx * cx + cy * cy + cz * cz - r * r
        h2 = b2 * b2 - c2
        if h2 > 0.0:
            t = -b2 - np.sqrt(h2)
            if t > 0.0 and (best < 0.0 or t < best):
                best = t
    return best


@numba.njit(cache=True, fastmath=True, inline="always")
def _ellipsoid_hit(ox, oy, oz, dx, dy, dz, e):
    """Entry distance of the ray into an ellipsoid, 0 if the origin is inside, -1 if it misses."""
    px, py, pz = ox - e[0], oy - e[1], oz - e[2]
    # local = R^T v, R row-major at e[3:12]
    qx = (e[3] * px + e[6] * py + e[9] * pz) / e[12]
    qy = (e[4] * px + e[7] * py + e[10] * pz) / e[13]
    qz = (e[5] * px + e[8] * py + e[11] * pz) / e[14]
    lx = (e[3] * dx + e[6] * dy + e[9] * dz) / e[12]
    ly = (e[4] * dx + e[7] * dy + e[10] * dz) / e[13]
    lz = (e[5] * dx + e[8] * dy + e[11] * dz) / e[14]
    c = qx * qx + qy * qy + qz * qz - 1.0
    if c <= 0.0:
        return 0.0
    a = lx * lx + ly * ly + lz * lz
    b = qx * lx + qy * ly + qz * lz
    h = b * b - a * c
    if h < 0.0:
        return -1.0
    t = (-b - np.sqrt(h)) / a
    return t if t > 0.0 else -1.0


@numba.njit(cache=True, fastmath=True)
def _lamp_hidden(px, py, pz, lx, ly, lz, caps, cap_bs, ells, ell_bs, body_bs):
    """Is the segment from point p to lamp point l blocked by the body?"""
    dx, dy, dz = lx - px, ly - py, lz - pz
    dist = np.sqrt(dx * dx + dy * dy + dz * dz)
    dx, dy, dz = dx / dist, dy / dist, dz / dist
    if not _sphere_on_ray(px, py, pz, dx, dy, dz, body_bs[0], body_bs[1], body_bs[2], body_bs[3], dist):
        return False
    for i in range(caps.shape[0]):
        if _sphere_on_ray(px, py, pz, dx, dy, dz, cap_bs[i, 0], cap_bs[i, 1], cap_bs[i, 2], cap_bs[i, 3], dist):
            t = _capsule_hit(px, py, pz, dx, dy, dz, caps[i])
            if t >= 0.0 and t < dist:
                return True
    for i in range(ells.shape[0]):
        if _sphere_on_ray(px, py, pz, dx, dy, dz, ell_bs[i, 0], ell_bs[i, 1], ell_bs[i, 2], ell_bs[i, 3], dist):
            t = _ellipsoid_hit(px, py, pz, dx, dy, dz, ells[i])
            if t >= 0.0 and t < dist:
                return True
    return False


@numba.njit(parallel=True, cache=True, fastmath=True)
def _render_kernel(rays, origin, room_points, room_lit, room_dark, room_direct, caps, cap_alb, cap_lab, cap_bs,
                   cap_alb2, cap_str, ells, ell_alb, ell_lab, ell_bs, ell_alb2, ell_str, body_bs,
                   lamp, intensity, ambient, d0, falloff, period, out_img, out_label):
    h, w, n_sub = rays.shape[0], rays.shape[1], rays.shape[2]
    n_lamps = lamp.shape[0]
    ox, oy, oz = origin[0], origin[1], origin[2]
    inv = 1.0 / n_sub
    for row in numba.prange(h):
        for col in range(w):
            acc0 = 0.0
            acc1 = 0.0
            acc2 = 0.0
            label = 0
            for s in range(n_sub):
                dx, dy, dz = rays[row, col, s, 0], rays[row, col, s, 1], rays[row, col, s, 2]
                best = _FAR
                kind = -1
                idx = -1
                if _sphere_on_ray(ox, oy, oz, dx, dy, dz, body_bs[0], body_bs[1], body_bs[2], body_bs[3], _FAR):
                    for i in range(caps.shape[0]):
                        if _sphere_on_ray(ox, oy, oz, dx, dy, dz, cap_bs[i, 0], cap_bs[i, 1], cap_bs[i, 2],
                                          cap_bs[i, 3], best):
                            t = _capsule_hit(ox, oy, oz, dx, dy, dz, caps[i])
                            if t > 0.0 and t < best:
                                best, kind, idx = t, 0, i
                    for i in range(ells.shape[0]):
                        if _sphere_on_ray(ox, oy, oz, dx, dy, dz, ell_bs[i, 0], ell_bs[i, 1], ell_bs[i, 2],
                                          ell_bs[i, 3], best):
                            t = _ellipsoid_hit(ox, oy, oz, dx, dy, dz, ells[i])
                            if t > 0.0 and t < best:
                                best, kind, idx = t, 1, i
                if kind < 0:
                    px, py, pz = room_points[row, col, s, 0], room_points[row, col, s, 1], room_points[row, col, s, 2]
                    n_hidden = 0
                    # direct light of the lamps the body does not hide, for the partly shadowed case
                    part0 = room_dark[row, col, s, 0]
                    part1 = room_dark[row, col, s, 1]
                    part2 = room_dark[row, col, s, 2]
                    for k in range(n_lamps):
                        if _lamp_hidden(px, py, pz, lamp[k, s, 0], lamp[k, s, 1], lamp[k, s, 2],
                                        caps, cap_bs, ells, ell_bs, body_bs):
                            n_hidden += 1
                        else:
                            part0 += room_direct[row, col, s, k, 0]
                            part1 += room_direct[row, col, s, k, 1]
                            part2 += room_direct[row, col, s, k, 2]
                    # fully lit and fully dark take the precomputed sums, as the one-lamp renderer did (same pixels)
                    if n_hidden == 0:
                        acc0 += room_lit[row, col, s, 0]
                        acc1 += room_lit[row, col, s, 1]
                        acc2 += room_lit[row, col, s, 2]
                    elif n_hidden == n_lamps:
                        acc0 += room_dark[row, col, s, 0]
                        acc1 += room_dark[row, col, s, 1]
                        acc2 += room_dark[row, col, s, 2]
                    else:
                        acc0 += part0
                        acc1 += part1
                        acc2 += part2
                    if s == 0:
                        label = 1 if n_hidden > 0 else 0
                    continue
                px, py, pz = ox + best * dx, oy + best * dy, oz + best * dz
                if kind == 0:
                    c = caps[idx]
                    bax, bay, baz = c[3] - c[0], c[4] - c[1], c[5] - c[2]
                    u = ((px - c[0]) * bax + (py - c[1]) * bay + (pz - c[2]) * baz) / (bax * bax + bay * bay + baz * baz)
                    u = min(1.0, max(0.0, u))
                    nx, ny, nz = px - (c[0] + u * bax), py - (c[1] + u * bay), pz - (c[2] + u * baz)
                    a0, a1, a2 = cap_alb[idx, 0], cap_alb[idx, 1], cap_alb[idx, 2]
                    part = cap_lab[idx]
                    if cap_str[idx] != 0:
                        along = u * np.sqrt(bax * bax + bay * bay + baz * baz)
                        if int(np.floor(along / period)) % 2 != 0:
                            a0, a1, a2 = cap_alb2[idx, 0], cap_alb2[idx, 1], cap_alb2[idx, 2]
                else:
                    e = ells[idx]
                    qx = (e[3] * (px - e[0]) + e[6] * (py - e[1]) + e[9] * (pz - e[2])) / (e[12] * e[12])
                    qy = (e[4] * (px - e[0]) + e[7] * (py - e[1]) + e[10] * (pz - e[2])) / (e[13] * e[13])
                    qz = (e[5] * (px - e[0]) + e[8] * (py - e[1]) + e[11] * (pz - e[2])) / (e[14] * e[14])
                    nx = e[3] * qx + e[4] * qy + e[5] * qz
                    ny = e[6] * qx + e[7] * qy + e[8] * qz
                    nz = e[9] * qx + e[10] * qy + e[11] * qz
                    a0, a1, a2 = ell_alb[idx, 0], ell_alb[idx, 1], ell_alb[idx, 2]
                    part = ell_lab[idx]
                    if ell_str[idx] != 0:
                        up = qz * e[14] * e[14]  # the local z of the hit point, metres
                        if int(np.floor(up / period)) % 2 != 0:
                            a0, a1, a2 = ell_alb2[idx, 0], ell_alb2[idx, 1], ell_alb2[idx, 2]
                nn = np.sqrt(nx * nx + ny * ny + nz * nz)
                nx, ny, nz = nx / nn, ny / nn, nz / nn
                shade = ambient
                for k in range(n_lamps):
                    lx, ly, lz = lamp[k, s, 0], lamp[k, s, 1], lamp[k, s, 2]
                    tx, ty, tz = lx - px, ly - py, lz - pz
                    d2 = tx * tx + ty * ty + tz * tz
                    cosl = (nx * tx + ny * ty + nz * tz) / np.sqrt(d2)
                    if cosl > 0.0:
                        qx2, qy2, qz2 = px + 2e-3 * nx, py + 2e-3 * ny, pz + 2e-3 * nz
                        if not _lamp_hidden(qx2, qy2, qz2, lx, ly, lz, caps, cap_bs, ells, ell_bs, body_bs):
                            shade += intensity[k] * cosl * (d0[k] / max(np.sqrt(d2), 1.0)) ** falloff[k]
                acc0 += a0 * shade
                acc1 += a1 * shade
                acc2 += a2 * shade
                if s == 0:
                    label = 2 if part < 0 else 3 + part
            out_img[row, col, 0] = acc0 * inv
            out_img[row, col, 1] = acc1 * inv
            out_img[row, col, 2] = acc2 * inv
            out_label[row, col] = label
