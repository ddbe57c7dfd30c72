"""Regressions of issue 8 (the fit on the CMU clip 131_01, where the person turns by up to 104 degrees and crouches):
the elbow lost where the twist's reference frame is singular, and the torso's yaw left where it started."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from conftest import cylinder_occupancy

from vhcap import JOINT_NAMES
from vhcap.fitter.body import BodyDims
from vhcap.fitter.fit import FitParams, Fitter
from vhcap.fitter.torso import TorsoParams, fit_torso, torso_samples
from vhcap.formats.grid import VoxelGrid


def _unit(v):
    return v / np.linalg.norm(v)


def test_the_elbow_is_kept_where_the_twist_frame_swings_round():
    """A bent right arm whose shoulder-to-wrist segment sweeps past +x, 2 degrees from the opposite of its rest
    direction (-x), with the elbow pointing forward all along: the rest bend carried onto the segment turns by about
    120 degrees in one frame there, so the same theta is another elbow. Starting each search from the last bend (not
    the last theta) keeps the elbow; from the last theta it ended up to 38 cm off."""
    body = BodyDims()
    grid = VoxelGrid(lower=np.array([-0.8, -0.8, 0.8]), upper=np.array([0.8, 0.8, 2.0]), shape=(48, 48, 36))
    fitter = Fitter(body, grid, FitParams(torso=TorsoParams(fit=False), torso_exclusion=0.0))
    head = np.array([0.0, 0.0, 1.65])
    _, layer1 = fitter.layer1(head, np.zeros(3))
    shoulder = layer1["r_shoulder"]
    a, b = body.upper_arm, body.forearm
    d = 0.7 * (a + b)
    cos_alpha = (a * a + d * d - b * b) / (2 * a * d)
    others = [layer1["l_shoulder"] + (0.6, 0.0, 0.0), layer1["l_hip"] + (0.0, 0.0, -0.85),
              layer1["r_hip"] + (0.0, 0.0, -0.85)]  # straight limbs in empty space: nothing to search
    errors, thetas = [], []
    for s in np.concatenate([np.full(3, -0.4), np.linspace(-0.4, 0.4, 17)]):
        along = _unit(np.array([1.0, 0.03, s]))
        bend = _unit(np.array([0.0, -1.0, 0.0]) - along * along[1])
        elbow = shoulder + a * (cos_alpha * along + math.sqrt(1 - cos_alpha ** 2) * bend)
        wrist = shoulder + d * along
        hand = wrist + body.hand_offset * _unit(wrist - elbow)
        occupancy = cylinder_occupancy(grid, [(shoulder, elbow), (elbow, wrist)], 0.045)
        result = fitter.fit_frame(occupancy, np.stack([head, others[0], hand, others[1], others[2]]), np.ones(5))
        errors.append(np.linalg.norm(result.joints[JOINT_NAMES.index("r_elbow")] - elbow))
        thetas.append(result.theta[1])
    swing = np.abs(np.angle(np.exp(1j * np.diff(thetas))))
    assert math.degrees(swing.max()) > 90  # the reported theta does swing round: the case is the singular one
    settled = np.array(errors[3:])  # after the whole-circle search and two local ones
    assert settled.max() < 0.03, f"elbow off by up to {settled.max() * 100:.1f} cm"


@pytest.fixture(scope="module")
def standing_body():
    from vhcap.formats.grid import floor_box
    from vhcap.synth.body import BodyShape
    from vhcap.synth.motions import procedural_motion
    from vhcap.synth.studio import studio_rig

    lo, hi = floor_box(studio_rig())
    shape = BodyShape()
    return VoxelGrid(np.array(lo), np.array(hi), 64), procedural_motion("step", 30.0, 10, shape)[0], shape


@pytest.mark.parametrize("yaw_deg", [60.0, -45.0, 100.0])
def test_torso_yaw_of_a_turned_upright_body_comes_from_its_shoulders(standing_body, yaw_deg):
    """The true body standing with its arms down, turned about the head, at the studio's 64^3 voxels; the search
    starts 30 degrees off. The torso cylinder's section is nearly round at this resolution and cannot tell the yaw
    (it stays about 28 degrees off); the samples about the shoulders bring it within 5 degrees in six frames."""
    from vhcap.fitter.skeleton import rotation_about
    from vhcap.synth.body import dress, inside_body

    grid, pose, shape = standing_body
    head = pose[0]
    turned = head + (pose - head) @ rotation_about(np.array([0, 0, 1.0]), math.radians(yaw_deg)).T
    prims = dress(turned, shape)
    occupancy = inside_body(prims.capsules, prims.ellipsoids, grid.centres()).reshape(grid.shape)
    body = BodyDims()
    off = {}
    for n in (TorsoParams().shoulder_samples, 0):
        params = replace(TorsoParams(), shoulder_samples=n)
        samples = torso_samples(body, params)
        angles = np.array([math.radians(yaw_deg - 30.0), 0.0, 0.0])
        for _ in range(6):
            angles, _ = fit_torso(occupancy, grid, head, samples, angles, params, body)
        off[n] = abs(math.degrees(math.atan2(math.sin(angles[0] - math.radians(yaw_deg)),
                                             math.cos(angles[0] - math.radians(yaw_deg)))))
    assert TorsoParams().shoulder_samples > 0
    assert off[TorsoParams().shoulder_samples] < 5.0
    assert off[0] > 15.0  # the cylinder alone: the test needs the shoulders
