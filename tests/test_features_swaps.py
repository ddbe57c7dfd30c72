"""Which part is which when the person turns or crosses the legs (issue 5, CMU 131_01): the 2D trackers follow the 3D
tracks' identities instead of the facing-the-camera side rules, and the part-swap check puts swapped labels back."""

from __future__ import annotations

import numpy as np
from test_track import START, disc_centre, draw, make_tracker

from vhcap import LOST, MEASURED, PART_NAMES
from vhcap.stages.features import FeatureParams, FeatureTracker
from vhcap.stages.parts3d import apply_corrections, swap_observation
from vhcap.stages.track import ViewObservation
from vhcap.synth.studio import studio_rig

_L_HAND, _R_HAND, _L_FOOT, _R_FOOT = 1, 2, 3, 4


def crossing_feet(f: int) -> np.ndarray:
    """The left foot walks across in front of the right one, from the image's right to its left (the legs cross, as
    in a turn), at 2.5 px per frame, passing the right foot 12 px higher so that the two blobs never merge."""
    centres = START.copy()
    centres[_L_FOOT] = (START[_L_FOOT, 0] - 2.5 * f, START[_L_FOOT, 1] - 12.0 * np.exp(-((2.5 * f - 24) / 10) ** 2))
    return centres


def test_crossed_feet_keep_their_labels_with_3d_identities():
    tracker = make_tracker()
    for f in range(22):
        centres = crossing_feet(f)
        # A 3D track's prediction, projected: where each part is (a pixel off, as predictions are).
        ob = tracker.update(*draw(centres), identity_uv=centres + 1.0)
        assert (ob.status[[_L_FOOT, _R_FOOT]] == MEASURED).all(), f
        for k in (_L_FOOT, _R_FOOT):
            assert np.hypot(*(ob.centres_uv[k] - disc_centre(centres[k]))) < 1.5, (f, PART_NAMES[k])  # a swap: >= 10
    assert centres[_L_FOOT, 0] < centres[_R_FOOT, 0] - 2 * 5  # the left foot ended on the image's left


def test_crossed_feet_without_identities_follow_the_side_rule():
    # Without a 3D track the tracker keeps the person's left foot on the image's right (the person faces the camera).
    tracker = make_tracker()
    for f in range(22):
        ob = tracker.update(*draw(crossing_feet(f)))
    assert ob.centres_uv[_L_FOOT, 0] > ob.centres_uv[_R_FOOT, 0]


def test_a_hand_swap_is_undone_by_the_3d_identities():
    tracker = make_tracker()
    centres = START.copy()
    tracker.update(*draw(centres))
    tracker.swap_parts(_L_HAND, _R_HAND)  # the trackers now follow each other's hand
    ob = tracker.update(*draw(centres), identity_uv=centres)
    for k in (_L_HAND, _R_HAND):
        assert np.hypot(*(ob.centres_uv[k] - disc_centre(centres[k]))) < 1.0
        assert np.hypot(*(tracker.centres[k] - disc_centre(centres[k]))) < 1.0  # and the state follows


# --- the part-swap check against the 3D tracks, on the synthetic studio's four cameras --------------------------------

class _Stub:
    """Stands in for a view's ViewTracker: records the swaps it is told to make."""

    def __init__(self) -> None:
        self.swaps: list[tuple[int, int]] = []

    def swap_parts(self, a: int, b: int) -> None:
        self.swaps.append((a, b))


def _observation(camera: str, uv: np.ndarray) -> ViewObservation:
    n = len(PART_NAMES)
    return ViewObservation(camera=camera, centres_uv=uv.copy(), status=np.full(n, MEASURED, np.int8),
                           windows=np.tile([0, 0, 8, 8], (n, 1)).astype(np.int64), mass_px=np.full(n, 30.0),
                           axis_uv=np.tile([1.0, 0.0], (n, 1)), elongation=np.ones(n), length_px=np.full(n, 8.0))


def _tracker_with_stubs():
    rig = studio_rig((320, 240), 4)
    tracker = FeatureTracker(list(rig.cameras), fps=30.0, params=FeatureParams())
    tracker.trackers = [_Stub() for _ in rig.cameras]
    return tracker, list(rig.cameras)


# A person turned away from the front cameras by 100 degrees: the right hand and foot are on the person's former left.
PARTS = np.array([[0.6, 0.45, 1.35], [0.05, 0.75, 0.75], [0.8, 0.35, 0.95], [0.05, 0.68, 0.15], [0.78, 0.3, 0.06]])


def test_parts_swapped_in_both_front_views_are_swapped_back():
    tracker, cams = _tracker_with_stubs()
    # Both front views hold the hands and the feet the wrong way round, consistently, so their rays meet (at the
    # other part's place); the side views are right. The 3D predictions are a few cm off the truth.
    predicted = PARTS + np.array([0.02, -0.03, 0.01])
    observations = []
    for c, cam in enumerate(cams):
        uv = cam.project(PARTS)
        if c in (0, 1):
            uv[[_L_HAND, _R_HAND, _L_FOOT, _R_FOOT]] = uv[[_R_HAND, _L_HAND, _R_FOOT, _L_FOOT]]
        observations.append(_observation(cam.name, uv))
    corrections = []
    fixed = tracker.solver._resolve_swaps(observations, predicted, corrections)
    apply_corrections(tracker.trackers, corrections)  # as FeatureTracker.update does (and a live client, next frame)
    for c, cam in enumerate(cams):
        np.testing.assert_allclose(fixed[c].centres_uv, cam.project(PARTS), atol=1e-9)
        assert sorted(tracker.trackers[c].swaps) == ([(_L_HAND, _R_HAND), (_L_FOOT, _R_FOOT)] if c in (0, 1) else [])


def test_a_pair_close_together_is_not_swapped_on_noise():
    tracker, cams = _tracker_with_stubs()
    parts = PARTS.copy()
    parts[_R_FOOT] = parts[_L_FOOT] + (0.12, 0.0, 0.0)  # feet together, side by side
    rng = np.random.default_rng(3)
    predicted = parts + rng.normal(0.0, 0.02, parts.shape)
    observations = [_observation(cam.name, cam.project(parts) + rng.normal(0.0, 0.7, (5, 2))) for cam in cams]
    corrections = []
    fixed = tracker.solver._resolve_swaps(observations, predicted, corrections)
    assert corrections == []
    for c in range(len(cams)):
        np.testing.assert_array_equal(fixed[c].centres_uv, observations[c].centres_uv)
        assert tracker.trackers[c].swaps == []


def test_swap_observation_exchanges_every_field():
    uv = np.arange(10.0).reshape(5, 2)
    ob = _observation("cam_0", uv)
    ob = ViewObservation(**{**ob.__dict__, "status": np.array([MEASURED, MEASURED, LOST, MEASURED, MEASURED], np.int8)})
    swapped = swap_observation(ob, _L_HAND, _R_HAND)
    np.testing.assert_array_equal(swapped.centres_uv[[1, 2]], uv[[2, 1]])
    assert swapped.status[_L_HAND] == LOST and swapped.status[_R_HAND] == MEASURED
    np.testing.assert_array_equal(ob.centres_uv, uv)  # the original is left alone
