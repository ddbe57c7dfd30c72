"""The torso's orientation from the hull: a rigid body hanging from the head (the layer-1 root).

METHOD.md step 8 assumes an upright upper body that barely turns about the vertical. vhcap instead searches the
torso's yaw, pitch and roll (:func:`vhcap.fitter.skeleton.torso_rotation`) about the head: volume samples fill an
elliptic cylinder from just above the pelvis to just below the neck, and each angle in turn is set, like layer 2's
twist, to the mean of ``K`` equidistant candidates about its last value weighted by ``n_i ** p`` (``n_i`` = the
samples in occupied voxels). At the studio's 64^3 voxels that cylinder's section is nearly round, so it tells the
pitch and roll but hardly the yaw of an upright person; balls of samples about the two shoulders, which a wrong yaw
swings into the empty space in front of and behind the chest, tell it (issue 8: the CMU clip 131_01 turns by up to
104 degrees). The angles carry over from frame to frame; a sweep over the three angles is repeated with half the
interval. With ``fit=False`` the torso stays upright and facing the front cameras (the paper's model).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt

from vhcap.fitter.body import BodyDims
from vhcap.formats.grid import VoxelGrid, occupied_centres


@dataclass(frozen=True)
class TorsoParams:
    fit: bool = True  # search the torso's orientation in the hull (False: upright, facing the front cameras)
    samples: int = 256
    steps: int = 7  # candidates per angle and sweep
    #: yaw, pitch, roll: +- this in the first sweep. The yaw's is wide so that it follows a fast turn: at +-24 the
    #: fitted yaw lagged CMU 131_01's turn of 115 degrees in 18 frames by up to 105 degrees (the weighted mean moves
    #: a fraction of the interval a frame), and the fit crossed the legs there.
    interval_deg: tuple[float, float, float] = (40.0, 16.0, 10.0)
    exponent: float = 6.0
    sweeps: int = 2
    width_fraction: float = 0.6  # samples fill this fraction of the torso's half-width and half-depth
    #: The cylinder's samples from/to these fractions of the torso, pelvis to neck. From the pelvis itself: from 0.15
    #: up, nothing held the torso's lower end in the hull, and the fitted pelvis lay 2.0-2.7 cm from the truth on
    #: average in motion (`mix` on four bodies, `step`), 1.6-2.4 cm from 0.0 (BENCHMARKS.md, session 14).
    span: tuple[float, float] = (0.0, 0.85)
    limits_deg: tuple[float, float, float] = (180.0, 60.0, 45.0)  # |yaw|, |pitch|, |roll| never exceed these
    #: Yaw from the hull's cross-section: the major axis of the second moments of the occupied voxels in the
    #: torso's band (perpendicular to its axis) is the shoulders' line; the nearer of its two directions corrects
    #: the yaw by this gain per frame, when the section is at least ``yaw_min_anisotropy`` times longer than wide.
    yaw_from_section: bool = False  # tried: the hull's sections are skewed by the camera layout, so it hurts
    yaw_gain: float = 0.5
    yaw_min_anisotropy: float = 1.25
    section_band: tuple[float, float] = (0.3, 0.8)  # of the torso, from the neck down
    #: Yaw from the knees: a bent knee points to the person's front, and layer 2 finds its direction in the hull
    #: without using the torso's yaw; the yaw moves by this gain per frame towards the mean of the bent knees'
    #: horizontal directions (knees bent to less than ``knee_ratio`` of the leg's length). 0 turns it off.
    knee_yaw_gain: float = 0.3
    knee_ratio: float = 0.92
    #: Knees farther than this from the torso's front are ignored (a failed twist search, not a turn). At 45 the
    #: knees could not pull back a yaw that had run more than 45 degrees past a fast turn's end (CMU 131_01: live
    #: cap_stripes_webcam 123 degrees off at frame 138); measured over 60-90 alike (see BENCHMARKS.md, session 14).
    knee_gate_deg: float = 75.0
    #: Samples in a ball about each shoulder joint (this many per shoulder, radius = ``shoulder_radius`` x the upper
    #: arm's): the torso's cross-section is nearly round in a bloated 4-view hull, so the cylinder alone hardly
    #: tells the yaw of an upright person, but the shoulders stick out sideways and a wrong yaw puts them in the
    #: empty space in front of and behind the chest. 0 turns them off.
    shoulder_samples: int = 32
    shoulder_radius: float = 1.0
    #: The yaw at which the hull fills the torso's samples best lies this far (degrees) from the body's: the visual
    #: hull's sections are parallelograms of the views' tangents, skewed by the camera layout, and the shoulders'
    #: balls follow the skew (the studio's side cameras look 6-10 degrees off the x axis, both the same way: the
    #: yaw came out 6-7 degrees off on every body, in the init pose too). :func:`vhcap.fitter.fit.measure_yaw_offset`
    #: measures it in the init pose against the line between the hands; the search keeps running in the hull's yaw
    #: and the body is turned back by it.
    yaw_offset_deg: float = 0.0


def torso_samples(body: BodyDims, params: TorsoParams) -> npt.NDArray[np.float64]:
    """Samples of shape (M, 3), metres, in the rest pose relative to the head (world axes, facing -y): ``samples``
    in the elliptic cylinder, then ``shoulder_samples`` in a ball about each shoulder (left first)."""
    n = params.samples
    golden = (math.sqrt(5.0) - 1.0) / 2.0
    out = np.empty((n, 3))
    for i in range(n):
        t = (i + 0.5) / n
        u = math.fmod(0.5 + i * golden, 1.0)
        phi = 2.0 * math.pi * math.fmod(0.5 + i * golden * golden * 3.0, 1.0)
        r = math.sqrt(u) * params.width_fraction
        s = params.span[0] + (params.span[1] - params.span[0]) * t
        out[i] = (r * math.cos(phi) * body.chest_half_width, r * math.sin(phi) * body.chest_half_depth,
                  -body.neck_to_head - (1.0 - s) * body.torso)
    m = params.shoulder_samples
    if m <= 0:
        return out
    radius = params.shoulder_radius * body.upper_arm_radius
    ball = np.empty((m, 3))
    for i in range(m):  # a Fibonacci sphere at radii uniform in volume
        z = 1.0 - 2.0 * (i + 0.5) / m
        phi = 2.0 * math.pi * math.fmod(i * golden, 1.0)
        r = radius * math.fmod(0.5 + i * golden * golden * 3.0, 1.0) ** (1.0 / 3.0)
        ball[i] = (r * math.sqrt(1.0 - z * z) * math.cos(phi), r * math.sqrt(1.0 - z * z) * math.sin(phi), r * z)
    shoulder_z = -body.neck_to_head - body.shoulder_drop
    left = ball + (body.shoulder_half_width, 0.0, shoulder_z)
    right = ball + (-body.shoulder_half_width, 0.0, shoulder_z)
    return np.concatenate([out, left, right])


def torso_rotations(yaw: npt.NDArray[np.float64], pitch: npt.NDArray[np.float64], roll: npt.NDArray[np.float64]
                    ) -> npt.NDArray[np.float64]:
    """:func:`vhcap.fitter.skeleton.torso_rotation` for arrays of angles (broadcast), shape (..., 3, 3)."""
    yaw, pitch, roll = np.broadcast_arrays(yaw, pitch, roll)
    cr, sr, cp, sp, cy, sy = np.cos(roll), np.sin(roll), np.cos(pitch), np.sin(pitch), np.cos(yaw), np.sin(yaw)
    # r_yaw @ r_pitch @ r_roll written out
    out = np.empty(yaw.shape + (3, 3))
    out[..., 0, 0] = cy * cr - sy * sp * sr
    out[..., 0, 1] = -sy * cp
    out[..., 0, 2] = cy * sr + sy * sp * cr
    out[..., 1, 0] = sy * cr + cy * sp * sr
    out[..., 1, 1] = cy * cp
    out[..., 1, 2] = sy * sr - cy * sp * cr
    out[..., 2, 0] = -cp * sr
    out[..., 2, 1] = sp
    out[..., 2, 2] = cp * cr
    return out


def section_yaw(occupancy: npt.NDArray[np.bool_], grid: VoxelGrid, head: npt.NDArray[np.float64],
                angles: npt.NDArray[np.float64], body: BodyDims, params: TorsoParams) -> float:
    """The yaw correction (radians, within +-90 degrees) that turns the torso at ``angles`` onto the major axis of
    the hull's cross-section in the torso's band; 0 when the section is too round to tell."""
    rotation = torso_rotations(*angles)
    neck = head - rotation[:, 2] * body.neck_to_head
    local = (occupied_centres(grid, occupancy) - neck) @ rotation  # torso frame: left, back, up (columns)
    lo_band, hi_band = params.section_band
    keep = ((local[:, 2] < -lo_band * body.torso) & (local[:, 2] > -hi_band * body.torso)
            & (np.hypot(local[:, 0], local[:, 1]) < 1.6 * body.chest_half_width))
    xy = local[keep, :2]
    if len(xy) < 8:
        return 0.0
    xy = xy - xy.mean(axis=0)
    cov = xy.T @ xy / len(xy)
    values, vectors = np.linalg.eigh(cov)
    if values[0] <= 0 or math.sqrt(values[1] / values[0]) < params.yaw_min_anisotropy:
        return 0.0
    major = vectors[:, 1]
    turn = math.atan2(major[1], major[0])  # from the torso's left axis, mod pi
    return (turn + math.pi / 2) % math.pi - math.pi / 2


def fit_torso(occupancy: npt.NDArray[np.bool_], grid: VoxelGrid, head: npt.NDArray[np.float64],
              samples: npt.NDArray[np.float64], previous: npt.NDArray[np.float64], params: TorsoParams,
              body: BodyDims | None = None) -> tuple[npt.NDArray[np.float64], float]:
    """(yaw, pitch, roll) radians of the torso hanging from ``head`` (3,) in this frame's hull, searched about
    ``previous`` (3,); and the fraction of samples in occupied voxels at the result."""
    occ = np.ascontiguousarray(grid.check_occupancy(occupancy, "torso: occupancy")).view(np.uint8)
    angles = np.array(previous, np.float64)
    if not params.fit:
        return np.zeros(3), math.nan
    lo, inv = grid.lower, 1.0 / grid.voxel_size
    head = np.ascontiguousarray(head, np.float64)
    if params.yaw_from_section and body is not None:
        angles[0] += params.yaw_gain * section_yaw(occupancy, grid, head, angles, body, params)
    limits = np.radians(params.limits_deg)
    counts = np.empty(params.steps, np.int64)
    scale = 1.0
    for _ in range(params.sweeps):
        for axis in range(3):
            delta = math.radians(params.interval_deg[axis]) * scale
            if delta <= 0:
                continue
            cand = angles[axis] + np.linspace(-delta, delta, params.steps) if params.steps > 1 else angles[axis:axis + 1]
            if axis > 0:
                cand = np.clip(cand, -limits[axis], limits[axis])
            grid_angles = np.repeat(angles[None], len(cand), axis=0)
            grid_angles[:, axis] = cand
            rotations = np.ascontiguousarray(torso_rotations(grid_angles[:, 0], grid_angles[:, 1], grid_angles[:, 2]))
            _rigid_counts(occ, lo, inv, rotations, head, samples, counts[: len(cand)])
            m = counts[: len(cand)].astype(np.float64) ** params.exponent
            if m.sum() > 0:
                angles[axis] = float((cand * m).sum() / m.sum())
        scale *= 0.5
    angles[0] = math.atan2(math.sin(angles[0]), math.cos(angles[0]))
    final = np.empty(1, np.int64)
    _rigid_counts(occ, lo, inv, np.ascontiguousarray(torso_rotations(*angles)[None]), head, samples, final)
    return angles, float(final[0]) / max(len(samples), 1)


@numba.njit(cache=True, nogil=True)
def _rigid_counts(occ, lo, inv, rotations, origin, samples, out):
    """For each rotation R (K, 3, 3): the samples (M, 3) at origin + R s that fall in occupied voxels."""
    nx, ny, nz = occ.shape
    for k in range(rotations.shape[0]):
        r = rotations[k]
        n = 0
        for i in range(samples.shape[0]):
            sx, sy, sz = samples[i, 0], samples[i, 1], samples[i, 2]
            x = origin[0] + r[0, 0] * sx + r[0, 1] * sy + r[0, 2] * sz
            y = origin[1] + r[1, 0] * sx + r[1, 1] * sy + r[1, 2] * sz
            z = origin[2] + r[2, 0] * sx + r[2, 1] * sy + r[2, 2] * sz
            fx, fy, fz = (x - lo[0]) * inv[0], (y - lo[1]) * inv[1], (z - lo[2]) * inv[2]
            if fx < 0.0 or fy < 0.0 or fz < 0.0:
                continue
            ix, iy, iz = int(fx), int(fy), int(fz)
            if ix < nx and iy < ny and iz < nz and occ[ix, iy, iz] != 0:
                n += 1
        out[k] = n
