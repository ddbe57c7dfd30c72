"""A foot's 3D axis when the person has turned (issue 5, CMU 131_01): the views' blob axes decide, the sagittal plane
of a person facing the front cameras is only a light prior."""

from __future__ import annotations

import numpy as np

from vhcap import MEASURED, PART_NAMES
from vhcap.stages.features import FeatureParams, FeatureTracker
from vhcap.stages.track import ViewObservation
from vhcap.synth.studio import studio_rig

_L_FOOT = 3


def _observations(cams, centre, axis):
    """Each view's observation of a foot at ``centre`` pointing along ``axis`` (unit, world): the 2D major axis is
    the projection of the foot's segment, elongated 2:1."""
    n = len(PART_NAMES)
    out = []
    for cam in cams:
        ends = cam.project(np.stack([centre - 0.05 * axis, centre + 0.05 * axis]))
        d = ends[1] - ends[0]
        uv = np.tile(cam.project(centre[None])[0], (n, 1))
        axis_uv = np.tile(d / np.linalg.norm(d), (n, 1))
        out.append(ViewObservation(camera=cam.name, centres_uv=uv, status=np.full(n, MEASURED, np.int8),
                                   windows=np.tile([0, 0, 8, 8], (n, 1)).astype(np.int64), mass_px=np.full(n, 30.0),
                                   axis_uv=axis_uv, elongation=np.full(n, 2.0), length_px=np.full(n, 8.0)))
    return out


def _angle_deg(a, b):
    return float(np.degrees(np.arccos(min(abs(a @ b) / np.linalg.norm(a) / np.linalg.norm(b), 1.0))))


def test_a_turned_foot_keeps_its_axis():
    cams = list(studio_rig((320, 240), 4).cameras)
    tracker = FeatureTracker(cams, fps=30.0, params=FeatureParams())
    forward = tracker.solver.forward
    left = np.cross([0.0, 0.0, 1.0], forward)
    # The person turned by 60 degrees about the vertical: the foot points between forward and the person's left, and
    # slopes down to the toes as a standing foot does.
    turned = np.cos(np.radians(60)) * forward + np.sin(np.radians(60)) * left
    axis = turned - 0.35 * np.array([0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    centre = np.array([0.1, 0.2, 0.06])
    found = tracker.solver._part_axis(_L_FOOT, _observations(cams, centre, axis), np.ones(len(cams), bool))
    assert found is not None
    # With the sagittal plane weighted above the views (and the front views left out) this came out 48 degrees off.
    assert _angle_deg(found, axis) < 10.0


def test_a_forward_foot_stays_forward():
    cams = list(studio_rig((320, 240), 4).cameras)
    tracker = FeatureTracker(cams, fps=30.0, params=FeatureParams())
    axis = tracker.solver.forward - 0.35 * np.array([0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    found = tracker.solver._part_axis(_L_FOOT, _observations(cams, np.array([-0.1, 0.1, 0.06]), axis),
                               np.ones(len(cams), bool))
    assert found is not None and _angle_deg(found, axis) < 3.0
