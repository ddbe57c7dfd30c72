"""The fitter's kernels against slow, obviously-right references, and against answers known exactly."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import cylinder_occupancy

from vhcap.fitter.body import BodyDims
from vhcap.fitter.layer2 import (
    SEARCH_GLOBAL,
    SEARCH_LOCAL,
    SEARCH_NONE,
    Layer2Params,
    chain_count,
    chain_counts,
    fit_limbs,
    sample_cylinders,
    twist_of,
)
from vhcap.fitter.skeleton import rotation_about, torso_rotation
from vhcap.fitter.torso import (
    TorsoParams,
    _rigid_counts,
    torso_rotations,
    torso_samples,
)
from vhcap.formats.grid import VoxelGrid, occupancy_at

GRID = VoxelGrid(lower=np.array([-1.0, -1.0, 0.0]), upper=np.array([1.0, 1.0, 2.0]), shape=(20, 22, 24))
REST_DIR = np.array([[1.0, 0, 0], [-1.0, 0, 0], [0, 0, -1.0], [0, 0, -1.0]])
REST_BEND = np.array([[0, 1.0, 0], [0, 1.0, 0], [0, -1.0, 0], [0, -1.0, 0]])


# -- the slow reference of METHOD.md steps 9 and 10 --------------------------------------------------------------
# The kernels and the references compute sample points with their own arithmetic (numpy's matmul and floor of a
# division against numba's loops and a multiplication by the inverse), so a point's coordinates differ in the last
# bits, some 1e-15 m, and which way is up to the CPU and its libraries. A count decides on a voxel's faces, the torso
# capsule's surface and the bent ratio: a point within MARGIN (in voxels, or relative) of one may fall either way.
# 1e-9 is five orders of magnitude above the rounding; the cases below are built off those thresholds (checked), so
# the counts agree exactly and so do the twists that follow from them.
MARGIN = 1e-9


def voxel_margin(grid, points):
    """(n,) how far each point is from the nearest face between voxels (or of the grid), in voxels; inf outside."""
    f = (np.asarray(points) - grid.lower) / grid.voxel_size
    inside = np.all((f > -0.5) & (f < np.array(grid.shape) + 0.5), axis=-1)
    return np.where(inside, np.abs(f - np.round(f)).min(axis=-1), np.inf)


def _unit(v):
    return v / np.linalg.norm(v)


def _shortest_rotation(a, b):
    axis = np.cross(a, b)
    s = np.linalg.norm(axis)
    angle = math.atan2(s, float(a @ b))
    return np.eye(3) if s < 1e-12 else rotation_about(axis / s, angle)


def _reference_limb(occ, root, part, side_ref, along, side, a, b, rest_dir, rest_bend, theta_prev, mode, was_bent,
                    samples, p: Layer2Params, capsule, margins=None):
    """One limb, plainly: (theta, middle, end, bent, filled). Appends to ``margins`` how far each decision it took
    was from its threshold (see MARGIN)."""
    margins = [] if margins is None else margins

    def chain(end, theta):
        v = end - root
        vh = _unit(v)
        d = float(np.clip(np.linalg.norm(v), abs(a - b) + 1e-6, (a + b) * (1 - 1e-9)))
        e0 = _shortest_rotation(rest_dir, vh) @ rest_bend
        e0 = _unit(e0 - (e0 @ vh) * vh)
        e = rotation_about(vh, theta) @ e0
        alpha = math.acos(np.clip((a * a + d * d - b * b) / (2 * a * d), -1, 1))  # law of cosines at the root
        middle = root + a * (math.cos(alpha) * vh + math.sin(alpha) * e)
        return middle, root + d * vh, np.cross(vh, e)

    def end_from(lower):
        return part - along * lower - side * _unit(np.cross(lower, side_ref))

    def count(end, theta):
        middle, end_c, hinge = chain(end, theta)
        n = 0
        for bone, s, q, r in samples:
            base, tip, length = (root, middle, a) if bone < 0.5 else (middle, end_c, b)
            u = (tip - base) / length
            point = base + s * length * u + q * np.cross(hinge, u) + r * hinge
            ab = capsule[1] - capsule[0]
            t = np.clip((point - capsule[0]) @ ab / (ab @ ab), 0, 1)
            distance = np.linalg.norm(point - capsule[0] - t * ab)
            margins.append(abs(distance - capsule[2]) / capsule[2])
            if distance < capsule[2]:
                continue
            margins.append(float(voxel_margin(GRID, point[None])[0]))
            n += int(occupancy_at(GRID, occ, point[None])[0])
        return n

    end = end_from(_unit(part - root))
    theta = theta_prev
    end = end_from(_unit(part - chain(end, theta)[0]))
    bent = np.linalg.norm(end - root) < p.bent_ratio * (a + b)
    margins.append(abs(np.linalg.norm(end - root) - p.bent_ratio * (a + b)) / (a + b))
    if bent and mode == SEARCH_GLOBAL and not was_bent:
        counts = [count(end, 2 * math.pi * i / p.global_steps) for i in range(p.global_steps)]
        theta = 2 * math.pi * int(np.argmax(counts)) / p.global_steps
    if bent and mode != SEARCH_NONE:
        delta = math.radians(p.interval_deg)
        thetas = theta + delta * np.linspace(-1, 1, p.steps)
        weights = np.array([count(end, t) for t in thetas], float) ** p.exponent
        if weights.sum() > 0:
            theta = float((weights * thetas).sum() / weights.sum())
    theta = math.atan2(math.sin(theta), math.cos(theta))
    end = end_from(_unit(part - chain(end, theta)[0]))
    middle, end_c, hinge = chain(end, theta)
    return theta, middle, end_c, bent, count(end, theta) / len(samples)


def test_twist_of_inverts_the_kernels_parameterisation():
    """theta -> bend direction by the reference's carried rest bend, then back by twist_of; also near the singular
    segment (the opposite of the rest direction), where the carried frame swings round."""
    rng = np.random.default_rng(7)
    segments = rng.normal(size=(40, 3))
    segments[:5] = -REST_DIR[1] + rng.normal(0, 0.02, (5, 3))  # right arm's rest is -x: near +x is singular
    thetas = rng.uniform(-math.pi, math.pi, 40)
    bends = []
    for v, theta in zip(segments, thetas):
        vh = _unit(v)
        e0 = _shortest_rotation(REST_DIR[1], vh) @ REST_BEND[1]
        e0 = _unit(e0 - (e0 @ vh) * vh)
        bends.append(rotation_about(vh, theta) @ e0)
    got = twist_of(np.array(bends), segments * rng.uniform(0.1, 2.0, (40, 1)), REST_DIR[1], REST_BEND[1])
    np.testing.assert_allclose(np.angle(np.exp(1j * (got - thetas))), 0.0, atol=1e-7)


def test_torso_samples_fill_the_cylinder_then_a_ball_about_each_shoulder():
    body = BodyDims()
    p = TorsoParams(samples=100, shoulder_samples=30, shoulder_radius=1.2)
    s = torso_samples(body, p)
    assert s.shape == (160, 3)
    cyl = s[:100]
    assert ((cyl[:, 0] / body.chest_half_width) ** 2 + (cyl[:, 1] / body.chest_half_depth) ** 2
            <= p.width_fraction ** 2 + 1e-12).all()
    shoulder_z = -body.neck_to_head - body.shoulder_drop
    for side, ball in ((1.0, s[100:130]), (-1.0, s[130:])):
        offset = ball - (side * body.shoulder_half_width, 0.0, shoulder_z)
        radius = np.linalg.norm(offset, axis=1)
        assert radius.max() <= 1.2 * body.upper_arm_radius + 1e-12
        assert radius.max() > 0.8 * 1.2 * body.upper_arm_radius  # filled out to the surface, not a clump
        assert np.linalg.norm(offset.mean(axis=0)) < 0.3 * body.upper_arm_radius
    assert len(torso_samples(body, TorsoParams(samples=100, shoulder_samples=0))) == 100


def _random_limbs(rng):
    roots = np.array([[0.18, 0, 1.45], [-0.18, 0, 1.45], [0.09, 0, 0.93], [-0.09, 0, 0.93]]) + rng.normal(0, 0.02, (4, 3))
    lengths = np.array([[0.29, 0.255], [0.29, 0.255], [0.43, 0.42], [0.43, 0.42]])
    directions = REST_DIR + rng.normal(0, 0.6, (4, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    reach = rng.uniform(0.55, 1.05, 4) * lengths.sum(axis=1)  # some bent, some straight, some out of reach
    parts = roots + reach[:, None] * directions
    return roots, parts, lengths


@pytest.mark.parametrize("seed", range(6))
def test_layer2_kernel_matches_the_slow_reference(seed):
    rng = np.random.default_rng(seed)
    occ = rng.uniform(size=GRID.shape) < rng.uniform(0.2, 0.8)
    roots, parts, lengths = _random_limbs(rng)
    p = Layer2Params(samples=24, steps=int(rng.integers(1, 9)), interval_deg=float(rng.uniform(5, 60)),
                     exponent=float(rng.uniform(0, 6)), global_steps=int(rng.integers(3, 12)), bent_ratio=0.97)
    samples = np.stack([sample_cylinders(p.samples, (0.05, 0.04)) for _ in range(4)])
    side_ref = np.tile(_unit(np.array([1.0, 0.1, 0.0])), (4, 1))
    offsets = np.array([[0.07, 0.0], [0.07, 0.0], [0.038, 0.053], [0.038, 0.053]])
    theta_prev = rng.uniform(-math.pi, math.pi, 4)
    search = rng.integers(0, 3, 4).astype(np.int8)
    was_bent = rng.uniform(size=4) < 0.5
    capsule = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.4]), 0.12)
    got = fit_limbs(occ, GRID, roots=roots, parts=parts, side_ref=side_ref, part_offsets=offsets, lengths=lengths,
                    rest_dir=REST_DIR, rest_bend=REST_BEND, theta_prev=theta_prev, search=search, was_bent=was_bent,
                    samples=samples, params=p, torso=capsule)
    for k in range(4):
        margins = []
        theta, middle, end, bent, filled = _reference_limb(
            occ, roots[k], parts[k], side_ref[k], *offsets[k], *lengths[k], REST_DIR[k], REST_BEND[k],
            theta_prev[k], search[k], was_bent[k], samples[k], p, capsule, margins)
        assert min(margins) > MARGIN, f"limb {k}: a sample on a threshold ({min(margins)}): move the case off it"
        assert got.bent[k] == bent
        # With the same counts, the twist, the joints and the fill follow by a few dozen operations on numbers of
        # size one (acos and sqrt near the reach limit amplify by up to 1e4): 1e-15 to 1e-12, and 1e-9 is far above.
        assert got.theta[k] == pytest.approx(theta, abs=1e-9)
        np.testing.assert_allclose(got.middle[k], middle, atol=1e-9)
        np.testing.assert_allclose(got.end[k], end, atol=1e-9)
        assert got.filled[k] == pytest.approx(filled)
        # the chain keeps its bone lengths whatever the target (clamped when out of reach)
        assert np.linalg.norm(got.middle[k] - roots[k]) == pytest.approx(lengths[k, 0])
        assert np.linalg.norm(got.end[k] - got.middle[k]) == pytest.approx(lengths[k, 1])


def test_layer2_on_an_empty_hull_keeps_the_previous_twist_and_counts_nothing():
    rng = np.random.default_rng(1)
    roots, parts, lengths = _random_limbs(rng)
    parts = roots + 0.6 * (parts - roots)  # all bent
    theta_prev = np.array([0.3, -1.0, 2.0, 0.0])
    samples = np.stack([sample_cylinders(64, (0.05, 0.04)) for _ in range(4)])
    got = fit_limbs(np.zeros(GRID.shape, bool), GRID, roots=roots, parts=parts, side_ref=np.tile([1.0, 0, 0], (4, 1)),
                    part_offsets=np.zeros((4, 2)), lengths=lengths, rest_dir=REST_DIR, rest_bend=REST_BEND,
                    theta_prev=theta_prev, search=np.full(4, SEARCH_LOCAL, np.int8), was_bent=np.ones(4, bool),
                    samples=samples, params=Layer2Params(), torso=(np.zeros(3), np.zeros(3), 0.0))
    np.testing.assert_allclose(got.theta, theta_prev)
    assert (got.filled == 0).all() and got.bent.all()
    # without offsets the end joint is the part itself when it is within reach
    np.testing.assert_allclose(got.end, parts, atol=1e-12)


@pytest.mark.parametrize("mode, start_offset_deg", [(SEARCH_LOCAL, 30.0), (SEARCH_GLOBAL, 150.0)])
def test_layer2_search_recovers_a_known_elbow(mode, start_offset_deg):
    """An arm of two cylinders bent at a known elbow, voxelised at 3 cm: the twist search finds the elbow (a local
    search from 30 degrees off, in a few frames; the whole-circle search from the far side)."""
    grid = VoxelGrid(lower=np.array([-0.2, -0.6, 0.9]), upper=np.array([1.0, 0.6, 2.1]), shape=40)
    shoulder = np.array([0.0, 0.0, 1.5])
    a, b = 0.29, 0.255
    wrist = shoulder + np.array([0.42, 0.0, 0.0])
    v = _unit(wrist - shoulder)
    cos_alpha = (a * a + 0.42 ** 2 - b * b) / (2 * a * 0.42)
    true_theta = math.radians(70.0)
    e = rotation_about(v, true_theta) @ np.array([0.0, 1.0, 0.0])  # rest bend (+y) carried by the identity
    elbow = shoulder + a * (cos_alpha * v + math.sqrt(1 - cos_alpha ** 2) * e)
    occ = cylinder_occupancy(grid, [(shoulder, elbow), (elbow, wrist)], 0.05)
    samples = np.stack([sample_cylinders(256, (0.05, 0.04))] * 4)
    kwargs = dict(roots=np.stack([shoulder] * 4), parts=np.stack([wrist] * 4), side_ref=np.tile([1.0, 0, 0], (4, 1)),
                  part_offsets=np.zeros((4, 2)), lengths=np.tile([a, b], (4, 1)), rest_dir=np.tile([1.0, 0, 0], (4, 1)),
                  rest_bend=np.tile([0, 1.0, 0], (4, 1)), samples=samples, params=Layer2Params(),
                  torso=(np.zeros(3), np.zeros(3), 0.0))
    theta = np.full(4, true_theta + math.radians(start_offset_deg))
    was_bent = np.zeros(4, bool)
    for _ in range(6):
        got = fit_limbs(occ, grid, theta_prev=theta, search=np.full(4, mode, np.int8), was_bent=was_bent, **kwargs)
        theta, was_bent = got.theta, got.bent
    error = math.degrees(abs(math.atan2(math.sin(theta[0] - true_theta), math.cos(theta[0] - true_theta))))
    assert error < 6.0, f"twist off by {error:.1f} degrees"
    assert np.linalg.norm(got.middle[0] - elbow) < 0.025
    # the search must matter: without it the elbow stays where it started
    still = fit_limbs(occ, grid, theta_prev=np.full(4, true_theta + math.radians(start_offset_deg)),
                      search=np.full(4, SEARCH_NONE, np.int8), was_bent=np.zeros(4, bool), **kwargs)
    assert np.linalg.norm(still.middle[0] - elbow) > 0.05


def test_volume_samples_lie_in_their_cylinders():
    s = sample_cylinders(101, (0.05, 0.03), radius_fraction=0.7, span=(0.1, 0.9))
    assert s.shape == (101, 4)
    assert set(np.unique(s[:, 0])) == {0.0, 1.0}
    radius = np.hypot(s[:, 2], s[:, 3])
    assert (radius <= 0.7 * np.where(s[:, 0] == 0, 0.05, 0.03) + 1e-12).all()
    assert (s[:, 1] >= 0.1).all() and (s[:, 1] <= 0.9).all()
    assert abs(np.mean(s[:, 0]) - 0.5) < 0.01  # half on each bone


def test_torso_rotations_match_the_single_rotation_and_its_conventions():
    rng = np.random.default_rng(3)
    angles = rng.uniform(-2, 2, (10, 3))
    batch = torso_rotations(angles[:, 0], angles[:, 1], angles[:, 2])
    for k in range(10):
        np.testing.assert_allclose(batch[k], torso_rotation(*angles[k]), atol=1e-12)
        np.testing.assert_allclose(batch[k] @ batch[k].T, np.eye(3), atol=1e-12)
    lean = torso_rotation(0.0, math.radians(30), 0.0) @ np.array([0, 0, 1.0])
    assert lean[1] < -0.4 and abs(lean[0]) < 1e-12  # positive pitch leans forward (towards -y)
    turned = torso_rotation(math.radians(90), 0.0, 0.0) @ np.array([0, -1.0, 0])
    np.testing.assert_allclose(turned, [1.0, 0, 0], atol=1e-12)  # positive yaw turns the front towards +x


def test_torso_counts_match_the_slow_reference():
    rng = np.random.default_rng(4)
    occ = rng.uniform(size=GRID.shape) < 0.5
    origin = np.array([0.1, -0.2, 1.6])
    samples = rng.normal(0, 0.3, (50, 3))
    rotations = torso_rotations(*rng.uniform(-1, 1, (3, 7)))
    out = np.empty(7, np.int64)
    _rigid_counts(np.ascontiguousarray(occ).view(np.uint8), GRID.lower, 1.0 / GRID.voxel_size,
                  np.ascontiguousarray(rotations), origin, samples, out)
    for k in range(7):
        points = origin + samples @ rotations[k].T
        # A sample on a voxel's face may be counted in either voxel (see MARGIN): the counts may differ by those
        # (none, in this case).
        on_a_face = voxel_margin(GRID, points) <= MARGIN
        assert on_a_face.mean() < 0.02
        assert abs(out[k] - occupancy_at(GRID, occ, points).sum()) <= on_a_face.sum()


def test_chain_counts_are_chain_count_per_end():
    rng = np.random.default_rng(3)
    occ = rng.uniform(size=GRID.shape) < 0.5
    samples = sample_cylinders(64, (0.05, 0.04))
    root, direction = np.array([0.1, 0.0, 1.2]), _unit(np.array([0.1, -0.2, -1.0]))
    bend = _unit(np.cross(direction, [1.0, 0.0, 0.0]))
    ends = root + np.outer([0.80, 0.78, 0.75], direction)
    capsule = (np.array([0.0, 0.0, 1.0]), np.array([0.0, 0.0, 1.4]), 0.12)
    got = chain_counts(occ, GRID, root, ends, (0.43, 0.42), bend, samples, capsule)
    want = [chain_count(occ, GRID, root, end, (0.43, 0.42), bend, samples, capsule) for end in ends]
    assert list(got) == want and max(want) > 0


def _bent_leg(bend_deg: float, grid: VoxelGrid, body: BodyDims):
    """Hip, knee and ankle of a left leg bent forward (-y) by ``bend_deg`` in its sagittal plane, the shin vertical
    below the knee's line, and the hull of its two cylinders."""
    a, b = body.thigh, body.shin
    hip = np.array([body.hip_half_width, 0.0, 0.93])
    half = math.radians(bend_deg) / 2
    knee = hip + a * np.array([0.0, -math.sin(half), -math.cos(half)])
    ankle = knee + b * np.array([0.0, math.sin(half), -math.cos(half)])
    occ = cylinder_occupancy(grid, [(hip, knee)], body.thigh_radius) | cylinder_occupancy(
        grid, [(knee, ankle)], body.shin_radius)
    return hip, knee, ankle, occ


@pytest.mark.parametrize("bend_deg", [20.0, 25.0])
def test_a_leg_whose_target_lies_beyond_reach_bends_where_the_hull_bends(bend_deg):
    """A knee bent by 20-25 degrees puts the ankle only 1.5-2.5 % nearer the hip; with the foot feature 3 cm too far
    the target lies beyond the leg's reach and the cosine law makes the chain straight, its knee 8-10 cm behind the
    true one. Tried bent with the ankle pulled in, the knee goes back where the hull bends; a straight leg stays."""
    from vhcap.fitter.fit import Fitter

    grid = VoxelGrid(lower=np.array([-0.4, -0.6, -0.1]), upper=np.array([0.6, 0.4, 1.1]), shape=(32, 32, 38))
    body = BodyDims()
    fitter = Fitter(body, grid)
    for bend, moves in ((bend_deg, True), (0.0, False)):
        hip, knee, ankle, occ = _bent_leg(bend, grid, body)
        target = hip + (np.linalg.norm(ankle - hip) + 0.03) * _unit(ankle - hip)
        roots = np.stack([hip] * 4)
        limbs = fit_limbs(occ, grid, roots=roots, parts=np.stack([target] * 4), side_ref=np.tile([1.0, 0, 0], (4, 1)),
                          part_offsets=np.zeros((4, 2)), lengths=fitter.lengths, rest_dir=REST_DIR,
                          rest_bend=REST_BEND, theta_prev=np.zeros(4), search=np.full(4, SEARCH_LOCAL, np.int8),
                          was_bent=np.zeros(4, bool), samples=fitter.samples, params=Layer2Params(),
                          torso=(np.zeros(3), np.zeros(3), 0.0))
        straight_error = np.linalg.norm(limbs.middle[2] - knee)
        got = fitter._bend_reached_legs(limbs, occ, roots, (np.zeros(3), np.zeros(3), 0.0), np.eye(3))
        error = np.linalg.norm(got.middle[2] - knee)
        if moves:
            assert straight_error > 0.06, f"the case must start straight and wrong ({straight_error * 100:.1f} cm)"
            assert error < 0.03, f"knee {error * 100:.1f} cm off (straight: {straight_error * 100:.1f} cm)"
            assert np.linalg.norm(got.middle[2] - got.end[2]) == pytest.approx(body.shin)
        else:
            np.testing.assert_allclose(got.middle[2], limbs.middle[2])


def test_cross3_is_numpys_cross():
    """The written-out cross product of the fit's per-frame Python (vhcap.fitter.skeleton.cross3) against np.cross,
    for single vectors and stacks: the same three products and a difference each, so equal to rounding."""
    from vhcap.fitter.skeleton import cross3

    rng = np.random.default_rng(3)
    for shape in ((3,), (4, 3), (2, 5, 3)):
        a, b = rng.normal(size=shape), rng.normal(size=shape)
        np.testing.assert_allclose(cross3(a, b), np.cross(a, b), rtol=0, atol=1e-15)
        assert cross3(a, b).shape == shape
