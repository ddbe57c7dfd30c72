"""The other views follow the front pair (issue 5, CMU 131_01): a foot stepping towards the front cameras moves along
their depth, the constant-velocity prediction lags the step, and the side views, which follow the 3D track, lost the
foot behind the other leg and took the other foot's blob. They now follow the prediction corrected by the frame's
front-pair point. And the filter pieces that serve it: the previewed update, and points that pass without the gate."""

from __future__ import annotations

import numpy as np
import pytest

from vhcap import MEASURED, PART_NAMES, PREDICTED
from vhcap.stages.features import FeatureParams, FeatureTracker
from vhcap.stages.motion_filter import FilterParams, TrackFilters
from vhcap.stages.track import ViewObservation
from vhcap.synth.studio import studio_rig

_L_FOOT = 3
PARTS = np.array([[0.0, 0.0, 1.62], [0.75, 0.0, 1.4], [-0.75, 0.0, 1.4], [0.1, 0.0, 0.06], [-0.1, 0.0, 0.06]])


class _Recorder:
    """Stands in for a view's ViewTracker: reports the true projections and records the predictions it is handed."""

    def __init__(self, camera) -> None:
        self.camera = camera
        self.truth = PARTS
        self.predicted_uv: list[np.ndarray | None] = []
        self.frames_since_seen = np.zeros(len(PART_NAMES), np.int64)

    def update(self, frame, silhouette, *, predicted_uv=None, identity_uv=None) -> ViewObservation:
        self.predicted_uv.append(None if predicted_uv is None else np.array(predicted_uv))
        n = len(PART_NAMES)
        return ViewObservation(camera=self.camera.name, centres_uv=self.camera.project(self.truth),
                               status=np.full(n, MEASURED, np.int8), windows=np.tile([0, 0, 8, 8], (n, 1)),
                               mass_px=np.full(n, 30.0), axis_uv=np.tile([1.0, 0.0], (n, 1)),
                               elongation=np.ones(n), length_px=np.full(n, 8.0))

    def restart_part(self, k, centre_uv) -> None:
        pass

    def swap_parts(self, a, b) -> None:
        pass


def _step_forward(side_guide: bool):
    """The left foot, lifted, swings down and towards the front cameras (and a little sideways) at 3 m/s for six
    frames and stops on the floor, as in a step (CMU 131_01, frames 195-200). Returns, for the frame it stops, the
    side views' pixel errors of the predictions they were handed and of the filter's own prediction (lists over the
    side views)."""
    rig = studio_rig((320, 240), 4)
    cams = list(rig.cameras)
    tracker = FeatureTracker(cams, fps=30.0, params=FeatureParams(side_guide_from_front=side_guide))
    tracker.trackers = [_Recorder(cam) for cam in cams]
    tracker.init = True  # the stubs need no initialisation
    frames = [None] * len(cams)
    side = np.cross([0.0, 0.0, 1.0], tracker.solver.forward)
    velocity = 2.5 * tracker.solver.forward + 1.0 * side + np.array([0.0, 0.0, -1.3])  # about 3 m/s
    for f in range(13):  # moving on frames 6-11, stopped on frame 12
        parts = PARTS.copy()
        parts[_L_FOOT] += np.array([0.0, 0.0, 0.26]) + np.clip(f - 5, 0, 6) / 30.0 * velocity
        for rec in tracker.trackers:
            rec.truth = parts
        predicted = tracker.solver.predicted()
        tracker.update(frames, frames)
    guided, plain = [], []
    for c in range(2, len(cams)):
        true_uv = cams[c].project(parts[_L_FOOT])
        guided.append(float(np.hypot(*(tracker.trackers[c].predicted_uv[-1][_L_FOOT] - true_uv))))
        plain.append(float(np.hypot(*(cams[c].project(predicted[_L_FOOT]) - true_uv))))
    return guided, plain


def test_side_views_follow_the_front_pair_through_a_step():
    guided, plain = _step_forward(True)
    # The prediction overshoots the stopped foot by 4.6 and 6.9 px in the side views (their jump limit is about 7
    # px); the front pair sees the stop across its rays, which takes a third to a half of that off (to 3.1, 3.4).
    assert min(plain) > 4.0, plain
    for g, p in zip(guided, plain):
        assert g < 0.75 * p, (guided, plain)


def test_without_the_guide_the_side_views_get_the_prediction():
    guided, plain = _step_forward(False)
    np.testing.assert_allclose(guided, plain, atol=1e-6)


def test_preview_is_the_update_without_advancing():
    filters = TrackFilters(1, 30.0, FilterParams())
    filters.step(np.array([[0.0, 0.0, 1.0]]))
    filters.step(np.array([[0.01, 0.0, 1.0]]))
    state, cov = filters.state.copy(), filters.cov.copy()
    z = np.array([[0.03, 0.01, 1.0]])
    preview = filters.preview(z)
    np.testing.assert_array_equal(filters.state, state)  # nothing moved
    np.testing.assert_array_equal(filters.cov, cov)
    points, status, accepted = filters.step(z)
    assert accepted[0] and status[0] == MEASURED
    np.testing.assert_allclose(preview, points, atol=1e-12)


def test_preview_of_an_outlier_is_the_prediction():
    filters = TrackFilters(1, 30.0, FilterParams())
    filters.step(np.array([[0.0, 0.0, 1.0]]))
    predicted = filters.predicted()
    np.testing.assert_array_equal(filters.preview(np.array([[1.0, 0.0, 1.0]])), predicted)
    np.testing.assert_array_equal(filters.preview(np.full((1, 3), np.nan)), predicted)


@pytest.mark.parametrize("trusted", [False, True])
def test_a_trusted_point_passes_the_gate(trusted):
    filters = TrackFilters(1, 30.0, FilterParams())
    filters.step(np.array([[0.0, 0.0, 1.0]]))
    filters.step(np.array([[0.0, 0.0, 1.0]]))
    # 20 cm in a frame from a standing start: far outside the gate (a kick outruns the motion model).
    points, status, accepted = filters.step(np.array([[0.2, 0.0, 1.0]]), trusted=np.array([trusted]))
    assert bool(accepted[0]) == trusted
    assert status[0] == (MEASURED if trusted else PREDICTED)
    if trusted:
        assert points[0, 0] > 0.1  # the filter went most of the way (a Kalman update, not a restart)


def test_a_point_below_the_floor_is_no_measurement():
    # A foot paired with the other foot's blob in one front view meets the other ray below the floor (CMU 131_01,
    # frame 202: z = -0.07 m); no visible skin lies there.
    rig = studio_rig((320, 240), 4)
    cams = list(rig.cameras)
    tracker = FeatureTracker(cams, fps=30.0)
    tracker.trackers = [_Recorder(cam) for cam in cams]
    tracker.init = True
    parts = PARTS.copy()
    parts[_L_FOOT, 2] = -0.07
    for rec in tracker.trackers:
        rec.truth = parts
    result = tracker.update([None] * len(cams), [None] * len(cams))
    assert np.isnan(result.points_measured[_L_FOOT]).all()
    assert np.isfinite(np.delete(result.points_measured, _L_FOOT, axis=0)).all()
