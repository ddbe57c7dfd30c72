"""The head's centre, not the face's (issue 16, item 3): where hair or a cap covers the top and back of the head, the
head's skin is the face, in front of the centre; the trackers report the head's centre from the silhouette
(:func:`vhcap.stages.track.head_centre`)."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from vhcap.formats.take import Take
from vhcap.stages.features import FeatureParams, track_take
from vhcap.stages.track import head_centre
from vhcap.synth.appearance import Appearance, Look

H, W = 120, 160
CENTRE = (80.0, 40.0)
RADIUS = 10  # the head's vertical radius, px


def _person(hand_on_head: bool = False, arm_beside: bool = False) -> np.ndarray:
    """A silhouette: an elliptic head on a neck and a torso; optionally an arm raised across the head and above it,
    or an arm raised beside the head, touching it."""
    sil = np.zeros((H, W), np.uint8)
    cv2.ellipse(sil, (80, 40), (8, RADIUS), 0, 0, 360, 1, -1)
    cv2.rectangle(sil, (76, 48), (84, 56), 1, -1)  # neck
    cv2.rectangle(sil, (64, 56), (96, 110), 1, -1)  # torso
    if hand_on_head:
        cv2.line(sil, (96, 58), (78, 0), 1, 5)
    if arm_beside:
        cv2.line(sil, (96, 58), (90, 15), 1, 5)
    return sil


def test_the_centre_lies_a_radius_below_the_crown_midway_across():
    # The face: the front (lower) part of the head, its centroid below and beside the head's centre.
    got = head_centre(_person(), (82.0, 45.0), RADIUS)
    np.testing.assert_allclose(got, CENTRE, atol=0.75)


def test_an_arm_beside_the_head_does_not_pull_the_centre():
    got = head_centre(_person(arm_beside=True), (82.0, 45.0), RADIUS)
    assert got is not None and abs(got[1] - CENTRE[1]) < 0.75 and abs(got[0] - CENTRE[0]) < 2.0


def test_an_arm_over_the_head_gives_no_centre():
    # The silhouette runs up from the face into the arm: no crown in reach, so the caller keeps the face's centroid.
    # (A hand resting on the crown is not caught: it lifts the centre by the hand's thickness.)
    assert head_centre(_person(hand_on_head=True), (82.0, 45.0), RADIUS) is None


def test_no_centre_off_the_silhouette_or_without_a_radius():
    sil = _person()
    assert head_centre(sil, (5.0, 5.0), RADIUS) is None
    assert head_centre(sil, (82.0, 45.0), 0.5) is None
    assert head_centre(sil, (np.nan, 45.0), RADIUS) is None


@pytest.mark.parametrize("hair", ["short_dark", "none"])
def test_the_head_centre_holds_with_hair(take_factory, hair):
    # Short dark hair over the top and back of the head (the matrix's `overhead` look, 90 frames: 5.07 cm median
    # from the face's skin, 1.99 cm from the silhouette); a bare head stays where it was (studio: 0.65 and 0.80 cm).
    # The studio's clothes: the khaki trousers of `overhead` are too close to skin for the skin model.
    look = Appearance(look=Look(hair=hair))
    take = Take(take_factory(motion="wave", size=(320, 240), fps=10.0, frames=8, init_seconds=0.5,
                             background_frames=3, appearance=look))
    truth = take.truth

    def head_errors_cm(params):
        masks = iter(enumerate(truth.silhouettes().astype(np.uint8)))
        tracked = track_take(take, masks, params=params)
        return np.linalg.norm(tracked.points[:, 0] - truth["part_centres"][: len(tracked.points), 0], axis=-1) * 100

    silhouette = head_errors_cm(FeatureParams())
    skin = head_errors_cm(replace(FeatureParams(), track=replace(FeatureParams().track, head_from_silhouette=False),
                                  visible_offset=((0.0, 0.013),) + FeatureParams().visible_offset[1:]))
    assert np.median(silhouette) < 2.0, np.median(silhouette)
    if hair != "none":
        assert np.median(skin) > 3.0, np.median(skin)  # the face's centroid: the test can tell them apart
