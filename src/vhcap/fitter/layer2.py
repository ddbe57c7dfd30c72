"""Layer 2 (METHOD.md steps 9 and 10): elbows and knees by the law of cosines, the twist about each layer-1 segment
searched in the voxel hull.

Each limb is a two-bone chain from its root (shoulder or hip) to its end joint (wrist or ankle), bone lengths ``a``
(upper) and ``b`` (lower). The layer-1 segment from root to end has length ``d``; the joint angle follows from
``cos(gamma) = (a^2 + b^2 - d^2) / (2ab)``, so the middle joint lies on a circle about the segment; the angle theta on
that circle is the one free parameter. Theta is measured from the *rest bend direction* carried along by the layer-1
rotation (the shortest rotation of the rest direction onto the segment, the paper's shoulder and hip rotation):
theta = 0 puts the elbow behind the arm and the knee in front of the leg, the natural bends.

Volume samples are points in cylinders around both bones (``sample_cylinders``). For limbs noticeably bent
(``d < bent_ratio * (a + b)``), K equidistant thetas in ``[theta_prev - delta, theta_prev + delta]`` are tried, each
scored by the count ``n_i`` of samples in occupied voxels, and the new theta is the mean weighted by ``n_i ** p``.
Samples inside the torso (a capsule) count for no theta: the torso's voxels would otherwise pull an arm against the
body. A limb that has just become bent first gets a search over the whole circle (``global_steps`` angles, best
count) to start from.

Parts are not joints: the end joint is estimated from the tracked part's centre (hand or foot), ``offset_along``
back along the lower bone and ``offset_side`` back along the direction ``lower x side_ref`` (the foot's forward for a
leg, with ``side_ref`` the person's left). The lower bone's direction comes from the chain itself, so the estimate is
refined once before the search and once after it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

from vhcap.fitter.skeleton import cross3
from vhcap.formats.grid import VoxelGrid

#: Limb order in every array of this module.
LIMB_NAMES: tuple[str, ...] = ("l_arm", "r_arm", "l_leg", "r_leg")

SEARCH_NONE, SEARCH_LOCAL, SEARCH_GLOBAL = 0, 1, 2


@dataclass(frozen=True)
class Layer2Params:
    """The search of METHOD.md step 10. Defaults are tuned on synthetic takes (``vhcap eval``)."""

    samples: int = 256  # volume samples per limb, half on each bone
    steps: int = 15  # K angles per search
    interval_deg: float = 40.0  # delta: the search covers theta_prev +- delta
    exponent: float = 6.0  # p in m_i = n_i ** p
    bent_ratio: float = 0.97  # search when d < bent_ratio * (a + b)
    global_steps: int = 24  # angles of the whole-circle search when a limb starts bending (0: never)
    radius_fraction: float = 0.7  # samples fill this fraction of each bone's radius
    bone_span: tuple[float, float] = (0.15, 0.95)  # samples from/to these fractions of each bone's length

    def __post_init__(self) -> None:
        if self.samples < 2 or self.steps < 1 or self.global_steps < 0:
            raise ValueError(f"layer 2: samples >= 2, steps >= 1 and global_steps >= 0, got {self.samples}, "
                             f"{self.steps}, {self.global_steps}")
        if not 0 <= self.interval_deg <= 180 or self.exponent < 0 or not 0 < self.bent_ratio <= 1:
            raise ValueError(f"layer 2: interval_deg in [0, 180], exponent >= 0, bent_ratio in (0, 1], got "
                             f"{self.interval_deg}, {self.exponent}, {self.bent_ratio}")


def sample_cylinders(n: int, radii: tuple[float, float], *, radius_fraction: float = 0.7,
                     span: tuple[float, float] = (0.15, 0.95)) -> npt.NDArray[np.float64]:
    """Volume samples of one limb, ndarray of shape (n, 4): (bone 0 upper / 1 lower, fraction along the bone,
    offset along ``hinge x bone``, offset along the hinge), metres. A deterministic low-discrepancy fill of both
    cylinders (radius ``radius_fraction * radii[bone]``), uniform in volume."""
    out = np.empty((n, 4))
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    for i in range(n):
        bone = i % 2
        k = i // 2
        m = (n - bone + 1) // 2
        t = (k + 0.5) / m
        u = math.fmod(0.5 + k * golden, 1.0)
        w = math.fmod(0.5 + k * golden * golden * 3.0, 1.0)
        r = radius_fraction * radii[bone] * math.sqrt(u)
        phi = 2.0 * math.pi * w
        out[i] = (bone, span[0] + (span[1] - span[0]) * t, r * math.cos(phi), r * math.sin(phi))
    return out


@dataclass(frozen=True)
class LimbResult:
    """Per limb (LIMB_NAMES order): theta (4,) radians; the middle joint (4, 3); the end joint of the chain (4, 3),
    which is the estimated target pulled in to reach when the limb is too short for it; the target itself (4, 3);
    the bend direction and hinge (4, 3) unit vectors; the layer-1 length d root-to-target (4,); whether the limb
    counted as bent (4,); the fraction of its samples in occupied voxels at theta (4,)."""

    theta: npt.NDArray[np.float64]
    middle: npt.NDArray[np.float64]
    end: npt.NDArray[np.float64]
    target: npt.NDArray[np.float64]
    bend: npt.NDArray[np.float64]
    hinge: npt.NDArray[np.float64]
    length: npt.NDArray[np.float64]
    bent: npt.NDArray[np.bool_]
    filled: npt.NDArray[np.float64]


def fit_limbs(occupancy: npt.NDArray[np.bool_], grid: VoxelGrid, *, roots: npt.NDArray[np.float64],
              parts: npt.NDArray[np.float64], side_ref: npt.NDArray[np.float64],
              part_offsets: npt.NDArray[np.float64], lengths: npt.NDArray[np.float64],
              rest_dir: npt.NDArray[np.float64], rest_bend: npt.NDArray[np.float64],
              theta_prev: npt.NDArray[np.float64], search: npt.NDArray[np.int8], was_bent: npt.NDArray[np.bool_],
              samples: npt.NDArray[np.float64], params: Layer2Params,
              torso: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]) -> LimbResult:
    """Fit the four limbs of one frame.

    Shapes: ``roots``, ``parts``, ``side_ref``, ``rest_dir``, ``rest_bend`` (4, 3); ``part_offsets`` (4, 2) (along,
    side) and ``lengths`` (4, 2) (a, b); ``theta_prev`` (4,); ``search`` (4,) int8: SEARCH_NONE (cosine law only),
    SEARCH_LOCAL (search when bent) or SEARCH_GLOBAL (also the whole circle when the limb was not bent in the last
    frame, ``was_bent``); ``samples`` (4, N, 4) from :func:`sample_cylinders`; ``torso`` = (capsule end, other end,
    radius) inside which samples count for nothing. ``occupancy``: the hull, bool of ``grid.shape``.
    """
    occ = grid.check_occupancy(occupancy, "layer 2: occupancy")
    occ = np.ascontiguousarray(occ).view(np.uint8)
    out = {k: np.empty((4, 3)) for k in ("middle", "end", "target", "bend", "hinge")}
    out_theta, out_d, out_filled = np.empty(4), np.empty(4), np.empty(4)
    out_bent = np.empty(4, np.bool_)
    f64 = np.float64
    _limbs_kernel(occ, grid.lower, 1.0 / grid.voxel_size, np.ascontiguousarray(roots, f64),
                  np.ascontiguousarray(parts, f64), np.ascontiguousarray(side_ref, f64),
                  np.ascontiguousarray(part_offsets, f64), np.ascontiguousarray(lengths, f64),
                  np.ascontiguousarray(rest_dir, f64), np.ascontiguousarray(rest_bend, f64),
                  np.ascontiguousarray(theta_prev, f64), np.ascontiguousarray(search, np.int8),
                  np.ascontiguousarray(was_bent, np.bool_), float(params.bent_ratio),
                  np.ascontiguousarray(samples, f64), int(params.steps), math.radians(params.interval_deg),
                  float(params.exponent), int(params.global_steps), np.ascontiguousarray(torso[0], f64),
                  np.ascontiguousarray(torso[1], f64), float(torso[2]),
                  out_theta, out["middle"], out["end"], out["bend"], out["hinge"], out_d, out_filled, out_bent,
                  out["target"])
    return LimbResult(theta=out_theta, length=out_d, bent=out_bent, filled=out_filled, **out)


def _chain_inputs(occupancy, grid: VoxelGrid, root, end, bend, samples, torso) -> tuple:
    """The kernels' arguments for one limb's chain from ``root`` towards ``end`` bent towards ``bend``: the hull as
    uint8, the grid's corner and inverse voxel size, the contiguous vectors, e1 = segment x bend, the samples and the
    torso capsule."""
    occ = np.ascontiguousarray(grid.check_occupancy(occupancy, "layer 2: occupancy")).view(np.uint8)
    root, end, bend = (np.ascontiguousarray(v, np.float64) for v in (root, end, bend))
    seg = end - root
    e1 = cross3(seg / max(float(np.linalg.norm(seg)), 1e-12), bend)
    return (occ, grid.lower, 1.0 / grid.voxel_size, root, bend, e1, np.ascontiguousarray(samples, np.float64),
            np.ascontiguousarray(torso[0], np.float64), np.ascontiguousarray(torso[1], np.float64), float(torso[2]))


def chain_count(occupancy: npt.NDArray[np.bool_], grid: VoxelGrid, root, end, lengths: tuple[float, float], bend,
                samples: npt.NDArray[np.float64], torso: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float],
                theta: float = 0.0) -> int:
    """How many of one limb's ``samples`` lie in the hull (outside the torso capsule) for the chain root -> end of
    bone ``lengths`` bent towards ``bend`` (a unit vector perpendicular to the segment) turned by ``theta``."""
    occ, lo, inv, root, bend, e1, samples, ta, tb, tr = _chain_inputs(occupancy, grid, root, end, bend, samples, torso)
    return int(_count(occ, lo, inv, root, np.ascontiguousarray(end, np.float64), float(lengths[0]), float(lengths[1]),
                      bend, e1, float(theta), samples, ta, tb, tr))


def chain_counts(occupancy: npt.NDArray[np.bool_], grid: VoxelGrid, root, ends, lengths: tuple[float, float], bend,
                 samples: npt.NDArray[np.float64],
                 torso: tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]) -> npt.NDArray[np.int64]:
    """:func:`chain_count` for several ends ``ends`` (K, 3) of one limb, all bent towards ``bend`` (perpendicular to
    every segment, which must share a direction) at twist 0, in one call."""
    ends = np.ascontiguousarray(ends, np.float64).reshape(-1, 3)
    occ, lo, inv, root, bend, e1, samples, ta, tb, tr = _chain_inputs(occupancy, grid, root, ends[0], bend, samples,
                                                                      torso)
    out = np.empty(len(ends), np.int64)
    _counts_kernel(occ, lo, inv, root, ends, float(lengths[0]), float(lengths[1]), bend, e1, samples, ta, tb, tr, out)
    return out


def twist_of(bend: npt.NDArray[np.float64], segment: npt.NDArray[np.float64], rest_dir: npt.NDArray[np.float64],
             rest_bend: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """The twist theta (L,) radians of bend directions ``bend`` (L, 3) about layer-1 segments ``segment`` (L, 3, any
    length), measured from ``rest_bend`` carried by the shortest rotation of ``rest_dir`` onto each segment: the
    inverse of the kernel's parameterisation, so a chain fitted in one reference frame can be reported in another."""
    bend = np.ascontiguousarray(bend, np.float64).reshape(-1, 3)
    segment = np.ascontiguousarray(segment, np.float64).reshape(-1, 3)
    rest_dir = np.ascontiguousarray(np.broadcast_to(rest_dir, segment.shape), np.float64)
    rest_bend = np.ascontiguousarray(np.broadcast_to(rest_bend, segment.shape), np.float64)
    out = np.empty(len(segment))
    e0, e1, zero = np.empty(3), np.empty(3), np.zeros(3)
    for k in range(len(segment)):
        _carried_bend(zero, segment[k], rest_dir[k], rest_bend[k], e0, e1)
        out[k] = math.atan2(float(bend[k] @ e1), float(bend[k] @ e0))
    return out


# -- kernels ------------------------------------------------------------------------------------------------------


@numba.njit(cache=True, nogil=True)
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(cache=True, nogil=True)
def _unit(x, y, z):
    n = math.sqrt(x * x + y * y + z * z)
    if n < 1e-12:
        return 0.0, 0.0, 0.0, 0.0
    return x / n, y / n, z / n, n


@numba.njit(cache=True, nogil=True)
def _occupied(occ, lo, inv, x, y, z):
    fx = (x - lo[0]) * inv[0]
    fy = (y - lo[1]) * inv[1]
    fz = (z - lo[2]) * inv[2]
    if fx < 0.0 or fy < 0.0 or fz < 0.0:
        return False
    ix, iy, iz = int(fx), int(fy), int(fz)
    if ix >= occ.shape[0] or iy >= occ.shape[1] or iz >= occ.shape[2]:
        return False
    return occ[ix, iy, iz] != 0


@numba.njit(cache=True, nogil=True)
def _in_capsule(x, y, z, ta, tb, tr):
    abx, aby, abz = tb[0] - ta[0], tb[1] - ta[1], tb[2] - ta[2]
    apx, apy, apz = x - ta[0], y - ta[1], z - ta[2]
    ab2 = abx * abx + aby * aby + abz * abz
    t = (apx * abx + apy * aby + apz * abz) / ab2 if ab2 > 1e-12 else 0.0
    t = min(max(t, 0.0), 1.0)
    dx, dy, dz = apx - t * abx, apy - t * aby, apz - t * abz
    return dx * dx + dy * dy + dz * dz < tr * tr


@numba.njit(cache=True, nogil=True)
def _chain(root, end, a, b, e0, e1, theta):
    """Middle joint, clamped end, bend direction and hinge of the chain root -> end at twist theta.

    e0 = the rest bend direction carried onto the segment, e1 = segment x e0 (both unit, perpendicular to it)."""
    vx, vy, vz, d = _unit(end[0] - root[0], end[1] - root[1], end[2] - root[2])
    d = min(max(d, abs(a - b) + 1e-6), (a + b) * (1.0 - 1e-9))
    c, s = math.cos(theta), math.sin(theta)
    ex, ey, ez = c * e0[0] + s * e1[0], c * e0[1] + s * e1[1], c * e0[2] + s * e1[2]
    cos_alpha = min(max((a * a + d * d - b * b) / (2.0 * a * d), -1.0), 1.0)
    sin_alpha = math.sqrt(1.0 - cos_alpha * cos_alpha)
    mx = root[0] + a * (cos_alpha * vx + sin_alpha * ex)
    my = root[1] + a * (cos_alpha * vy + sin_alpha * ey)
    mz = root[2] + a * (cos_alpha * vz + sin_alpha * ez)
    hx, hy, hz = _cross(vx, vy, vz, ex, ey, ez)
    return (mx, my, mz, root[0] + d * vx, root[1] + d * vy, root[2] + d * vz, ex, ey, ez, hx, hy, hz, d)


@numba.njit(cache=True, nogil=True)
def _count(occ, lo, inv, root, end, a, b, e0, e1, theta, samples, ta, tb, tr):
    """Samples of one limb at twist theta that fall in occupied voxels (outside the torso capsule)."""
    mx, my, mz, wx, wy, wz, ex, ey, ez, hx, hy, hz, d = _chain(root, end, a, b, e0, e1, theta)
    ux, uy, uz = (mx - root[0]) / a, (my - root[1]) / a, (mz - root[2]) / a
    fx, fy, fz = (wx - mx) / b, (wy - my) / b, (wz - mz) / b
    pux, puy, puz = _cross(hx, hy, hz, ux, uy, uz)
    pfx, pfy, pfz = _cross(hx, hy, hz, fx, fy, fz)
    n = 0
    for i in range(samples.shape[0]):
        s, q, r = samples[i, 1], samples[i, 2], samples[i, 3]
        if samples[i, 0] < 0.5:
            x = root[0] + s * a * ux + q * pux + r * hx
            y = root[1] + s * a * uy + q * puy + r * hy
            z = root[2] + s * a * uz + q * puz + r * hz
        else:
            x = mx + s * b * fx + q * pfx + r * hx
            y = my + s * b * fy + q * pfy + r * hy
            z = mz + s * b * fz + q * pfz + r * hz
        if tr > 0.0 and _in_capsule(x, y, z, ta, tb, tr):
            continue
        if _occupied(occ, lo, inv, x, y, z):
            n += 1
    return n


@numba.njit(cache=True, nogil=True)
def _counts_kernel(occ, lo, inv, root, ends, a, b, e0, e1, samples, ta, tb, tr, out):
    """_count at twist 0 for each end of ``ends`` (K, 3)."""
    for i in range(ends.shape[0]):
        out[i] = _count(occ, lo, inv, root, ends[i], a, b, e0, e1, 0.0, samples, ta, tb, tr)


@numba.njit(cache=True, nogil=True)
def _carried_bend(root, end, rest_dir, rest_bend, e0, e1):
    """e0 = the shortest rotation of rest_dir onto the segment applied to rest_bend; e1 = segment x e0."""
    vx, vy, vz, d = _unit(end[0] - root[0], end[1] - root[1], end[2] - root[2])
    if d < 1e-9:
        vx, vy, vz = rest_dir[0], rest_dir[1], rest_dir[2]
    cx, cy, cz = _cross(rest_dir[0], rest_dir[1], rest_dir[2], vx, vy, vz)
    c = rest_dir[0] * vx + rest_dir[1] * vy + rest_dir[2] * vz
    bx, by, bz = rest_bend[0], rest_bend[1], rest_bend[2]
    if c > -1.0 + 1e-9:
        # Rodrigues with k = rest_dir x v (|k| = sin): R b = b + k x b + k x (k x b) / (1 + c)
        kbx, kby, kbz = _cross(cx, cy, cz, bx, by, bz)
        kkbx, kkby, kkbz = _cross(cx, cy, cz, kbx, kby, kbz)
        k = 1.0 / (1.0 + c)
        bx, by, bz = bx + kbx + k * kkbx, by + kby + k * kkby, bz + kbz + k * kkbz
    else:  # opposite: a half turn about rest_bend leaves it
        pass
    dot = bx * vx + by * vy + bz * vz
    bx, by, bz, n = _unit(bx - dot * vx, by - dot * vy, bz - dot * vz)
    e0[0], e0[1], e0[2] = bx, by, bz
    e1[0], e1[1], e1[2] = _cross(vx, vy, vz, bx, by, bz)


@numba.njit(cache=True, nogil=True)
def _end_from_part(part, lower_dir, side_ref, along, side, out):
    """The end joint ``along`` behind the part centre on the lower bone and ``side`` behind it along lower x side_ref."""
    fx, fy, fz = lower_dir[0], lower_dir[1], lower_dir[2]
    sx, sy, sz = _cross(fx, fy, fz, side_ref[0], side_ref[1], side_ref[2])
    sx, sy, sz, n = _unit(sx, sy, sz)
    out[0] = part[0] - along * fx - side * sx
    out[1] = part[1] - along * fy - side * sy
    out[2] = part[2] - along * fz - side * sz


@numba.njit(cache=True, nogil=True)
def _refine_end(root, part, side_ref, along, side, a, b, rest_dir, rest_bend, theta, end, e0, e1, lower):
    """One refinement of the end joint from the part, with the chain's lower bone at twist theta."""
    _carried_bend(root, end, rest_dir, rest_bend, e0, e1)
    mx, my, mz, wx, wy, wz, ex, ey, ez, hx, hy, hz, d = _chain(root, end, a, b, e0, e1, theta)
    lx, ly, lz, n = _unit(part[0] - mx, part[1] - my, part[2] - mz)
    if n > 1e-9:
        lower[0], lower[1], lower[2] = lx, ly, lz
    _end_from_part(part, lower, side_ref, along, side, end)


@numba.njit(cache=True, nogil=True)
def _limbs_kernel(occ, lo, inv, roots, parts, side_ref, part_offsets, lengths, rest_dir, rest_bend, theta_prev,
                  search, was_bent, bent_ratio, samples, steps, delta, exponent, global_steps, ta, tb, tr,
                  out_theta, out_middle, out_end, out_bend, out_hinge, out_d, out_filled, out_bent, out_target):
    e0 = np.empty(3)
    e1 = np.empty(3)
    end = np.empty(3)
    lower = np.empty(3)
    for limb in range(roots.shape[0]):
        root, part = roots[limb], parts[limb]
        a, b = lengths[limb, 0], lengths[limb, 1]
        along, side = part_offsets[limb, 0], part_offsets[limb, 1]
        lx, ly, lz, n = _unit(part[0] - root[0], part[1] - root[1], part[2] - root[2])
        if n < 1e-9:
            lx, ly, lz = rest_dir[limb, 0], rest_dir[limb, 1], rest_dir[limb, 2]
        lower[0], lower[1], lower[2] = lx, ly, lz
        _end_from_part(part, lower, side_ref[limb], along, side, end)
        theta = theta_prev[limb]
        _refine_end(root, part, side_ref[limb], along, side, a, b, rest_dir[limb], rest_bend[limb], theta, end,
                    e0, e1, lower)
        _carried_bend(root, end, rest_dir[limb], rest_bend[limb], e0, e1)
        smp = samples[limb]
        d_end = math.sqrt((end[0] - root[0]) ** 2 + (end[1] - root[1]) ** 2 + (end[2] - root[2]) ** 2)
        bent = d_end < bent_ratio * (a + b)
        mode = search[limb] if bent else 0
        if mode == 2 and was_bent[limb]:
            mode = 1
        if mode == 2 and global_steps > 0:
            best, best_n = theta, -1
            for i in range(global_steps):
                th = 2.0 * math.pi * i / global_steps
                c = _count(occ, lo, inv, root, end, a, b, e0, e1, th, smp, ta, tb, tr)
                if c > best_n:
                    best, best_n = th, c
            theta = best
        if mode >= 1:
            total, weighted = 0.0, 0.0
            for i in range(steps):
                th = theta if steps == 1 else theta + delta * (2.0 * i / (steps - 1) - 1.0)
                c = _count(occ, lo, inv, root, end, a, b, e0, e1, th, smp, ta, tb, tr)
                m = float(c) ** exponent if c > 0 else 0.0
                total += m
                weighted += m * th
            if total > 0.0:
                theta = weighted / total
        theta = math.atan2(math.sin(theta), math.cos(theta))
        _refine_end(root, part, side_ref[limb], along, side, a, b, rest_dir[limb], rest_bend[limb], theta, end,
                    e0, e1, lower)
        _carried_bend(root, end, rest_dir[limb], rest_bend[limb], e0, e1)
        mx, my, mz, wx, wy, wz, ex, ey, ez, hx, hy, hz, d = _chain(root, end, a, b, e0, e1, theta)
        c = _count(occ, lo, inv, root, end, a, b, e0, e1, theta, smp, ta, tb, tr)
        out_target[limb, 0], out_target[limb, 1], out_target[limb, 2] = end[0], end[1], end[2]
        out_bent[limb] = bent
        out_d[limb] = math.sqrt((end[0] - root[0]) ** 2 + (end[1] - root[1]) ** 2 + (end[2] - root[2]) ** 2)
        out_theta[limb] = theta
        out_middle[limb, 0], out_middle[limb, 1], out_middle[limb, 2] = mx, my, mz
        out_end[limb, 0], out_end[limb, 1], out_end[limb, 2] = wx, wy, wz
        out_bend[limb, 0], out_bend[limb, 1], out_bend[limb, 2] = ex, ey, ez
        out_hinge[limb, 0], out_hinge[limb, 1], out_hinge[limb, 2] = hx, hy, hz
        out_filled[limb] = c / max(smp.shape[0], 1)
