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


# --- the kernel against its reference ---------------------------------------------------------------------------------

def head_centre_reference(silhouette: np.ndarray, skin_uv: object, radius_px: float) -> np.ndarray | None:
    """vhcap.stages.track.head_centre in NumPy and Python loops: the kernel's reference."""
    h, w = silhouette.shape
    u0, v0 = float(skin_uv[0]), float(skin_uv[1])  # type: ignore[index]
    r = float(radius_px)
    if not (r >= 1.0 and np.isfinite(u0) and np.isfinite(v0)):
        return None
    vi, ui = int(round(v0)), int(round(u0))
    if not (0 <= vi < h and 0 <= ui < w):
        return None
    half = max(int(round(0.5 * r)), 1)
    b0, b1 = max(ui - half, 0), min(ui + half + 1, w)
    band = silhouette[:, b0:b1] != 0
    rows = band.any(axis=1)
    if not rows[vi]:
        return None
    reach = int(np.ceil(1.8 * r))
    top = vi
    while top - 1 >= 0 and rows[top - 1]:
        top -= 1
        if vi - top > reach:
            return None
    crown = top - 0.5  # the top pixel's upper edge
    centre_v = crown + r
    reach_u = int(np.ceil(1.8 * r))
    mids = []
    for v in range(top, min(int(np.floor(crown + 1.5 * r)), h - 1) + 1):
        line = silhouette[v] != 0
        inside = np.flatnonzero(line[b0:b1])
        if not len(inside):
            continue
        start = b0 + int(inside[0])
        left, right = start, start
        lo, hi = max(b0 - reach_u, 0), min(b1 - 1 + reach_u, w - 1)
        while left - 1 >= lo and line[left - 1]:
            left -= 1
        while right + 1 <= hi and line[right + 1]:
            right += 1
        if (left == lo and lo > 0 and line[lo - 1]) or (right == hi and hi < w - 1 and line[hi + 1]):
            continue  # the run goes on beyond a head's width: an arm or a hand at the head, no head's row
        mids.append(0.5 * (left + right))
    if not mids:
        return None
    centre = np.array([float(np.median(mids)), centre_v])
    # The face lies on the head: a centre further than a radius from it is no head's (an arm along the head, a
    # raised hand that ends the run up at its own top).
    if np.hypot(centre[0] - u0, centre[1] - v0) > 0.8 * r:
        return None
    return centre


def test_the_kernel_is_its_reference():
    # Heads of several sizes on torsos, arms raised beside, across and over the head, hands on it, faces at several
    # places, and speckle: the same decision (a centre or none) and the same centre. Both take the same integer
    # steps over the same pixels and differ only in the order of float operations: 1e-9 px.
    rng = np.random.default_rng(7)
    decided = 0
    for trial in range(200):
        sil = np.zeros((H, W), np.uint8)
        r = float(rng.uniform(5, 16))
        cu, cv_ = float(rng.uniform(30, W - 30)), float(rng.uniform(r + 2, H - 40))
        cv2.ellipse(sil, (int(cu), int(cv_)), (int(0.75 * r), int(r)), float(rng.uniform(-20, 20)), 0, 360, 1, -1)
        cv2.rectangle(sil, (int(cu - 2 * r), int(cv_ + r)), (int(cu + 2 * r), H - 1), 1, -1)
        for _ in range(rng.integers(0, 3)):
            end = (int(cu + rng.uniform(-3, 3) * r), int(cv_ + rng.uniform(-3, 1) * r))
            cv2.line(sil, (int(cu + 2 * r), int(cv_ + r)), end, 1, int(rng.integers(2, 6)))
        sil[rng.random(sil.shape) < 0.01] ^= 1
        face = (cu + rng.uniform(-0.6, 0.6) * r, cv_ + rng.uniform(-0.3, 0.8) * r)
        radius = r * rng.uniform(0.8, 1.2)
        want, got = head_centre_reference(sil, face, radius), head_centre(sil, face, radius)
        assert (want is None) == (got is None), trial
        if want is not None:
            np.testing.assert_allclose(got, want, atol=1e-9)
            decided += 1
    assert 40 <= decided <= 190  # both outcomes are exercised
