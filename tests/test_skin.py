"""Skin colour: learned from drawn parts of known colour, its probability image, hue wrapping, and refusals."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.stages.gvd import LABEL_BODY, decompose
from vhcap.stages.skin import SkinError, SkinParams, fit_skin_model

H, W = 120, 160


def hsv_to_bgr(h: int, s: int, v: int) -> tuple[int, int, int]:
    return tuple(int(x) for x in cv2.cvtColor(np.uint8([[[h, s, v]]]), cv2.COLOR_HSV2BGR)[0, 0])


def scene(skin_hsv=(12, 110, 170), clothes_hsv=(110, 150, 120), noise=4.0, seed=0):
    """Five skin discs on a clothes rectangle, on a grey background; returns frame, parts (5, H, W), clothes, sil."""
    rng = np.random.default_rng(seed)
    frame = np.full((H, W, 3), 128, np.uint8)
    clothes = np.zeros((H, W), np.uint8)
    cv2.rectangle(clothes, (50, 20), (110, 110), 1, -1)
    frame[clothes != 0] = hsv_to_bgr(*clothes_hsv)
    parts = np.zeros((5, H, W), bool)
    for k, (u, v) in enumerate(((80, 15), (115, 40), (45, 40), (95, 112), (65, 112))):
        disc = np.zeros((H, W), np.uint8)
        cv2.circle(disc, (u, v), 5, 1, -1)
        parts[k] = disc != 0
        frame[parts[k]] = hsv_to_bgr(*skin_hsv)
    noisy = np.clip(frame + rng.normal(0.0, noise, frame.shape), 0, 255).astype(np.uint8)
    body = (clothes != 0) & ~parts.any(axis=0)
    return noisy, parts, body, parts.any(axis=0) | body


def test_model_covers_the_skin_and_not_the_clothes():
    frame, parts, body, sil = scene()
    model = fit_skin_model([frame], [parts], [body], camera="cam_0")
    assert abs(model.mean_hsv[0] - 12) < 2 and model.lower[0] <= 12 <= model.upper[0]
    assert model.part_fraction > 0.9 and model.clothes_fraction < 0.01
    for mode in ("histogram", "interval"):
        prob = model.probability(frame, sil, mode=mode)
        skin = parts.any(axis=0)
        assert prob[skin].mean() > 100, mode
        assert prob[body].max() == 0 and prob[~sil].max() == 0, mode
    # Outside the silhouette nothing counts, even skin colour (a poster behind the person).
    assert model.probability(frame, np.zeros((H, W), np.uint8)).max() == 0


def test_probability_in_a_box_equals_the_full_image_there():
    frame, parts, body, sil = scene(seed=1)
    model = fit_skin_model([frame], [parts], [body])
    full = model.probability(frame, sil)
    roi = (40, 10, 60, 70)
    boxed = model.probability(frame, sil, roi=roi)
    x, y, w, h = roi
    np.testing.assert_array_equal(boxed[y:y + h, x:x + w], full[y:y + h, x:x + w])
    assert boxed.sum() == boxed[y:y + h, x:x + w].sum()


def test_hue_intervals_wrap_through_red():
    frame, parts, body, sil = scene(skin_hsv=(178, 150, 180), noise=6.0, seed=2)
    model = fit_skin_model([frame], [parts], [body])
    assert model.lower[0] > model.upper[0]  # e.g. 172..4
    prob = model.probability(frame, sil, mode="interval")
    assert (prob[parts.any(axis=0)] == 255).mean() > 0.9
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    skin_hues = hsv[parts.any(axis=0)][:, 0]
    assert (skin_hues < 10).any() and (skin_hues > 170).any()  # the noise really crossed 0


def test_skin_coloured_clothes_are_refused():
    frame, parts, body, _ = scene(clothes_hsv=(13, 105, 160))
    with pytest.raises(SkinError, match=r"cam_1.*clothes pixels.*skin colour"):
        fit_skin_model([frame], [parts], [body], camera="cam_1")


def test_no_usable_skin_is_refused():
    frame, parts, body, _ = scene(skin_hsv=(12, 5, 2), noise=1.0)  # black: no colour to learn, either way
    with pytest.raises(SkinError, match="bright and coloured.*HSV intervals were refused first.*bright and coloured"):
        fit_skin_model([frame], [parts], [body], camera="cam_0")
    frame, parts, body, _ = scene(skin_hsv=(12, 5, 10))  # greyish and dark: no hue for the intervals
    with pytest.raises(SkinError, match="bright and coloured"):
        fit_skin_model([frame], [parts], [body], camera="cam_0", params=SkinParams(learned="never"))
    frame, parts, body, _ = scene()
    with pytest.raises(SkinError, match="same number"):
        fit_skin_model([frame], [parts, parts], [body])


def test_parameters_are_checked():
    with pytest.raises(SkinError, match="hue_bins"):
        SkinParams(hue_bins=1)
    with pytest.raises(SkinError, match="chroma_bins"):
        SkinParams(chroma_bins=1)
    with pytest.raises(SkinError, match="operating_point"):
        SkinParams(operating_point=1.0)
    with pytest.raises(SkinError, match="learned 'sometimes'"):
        SkinParams(learned="sometimes")


def test_distinct_skin_keeps_the_intervals():
    # The studio's case: the intervals separate, so the view keeps them (the learned table is the fallback).
    frame, parts, body, _ = scene()
    assert fit_skin_model([frame], [parts], [body]).kind == "intervals"
    learned = fit_skin_model([frame], [parts], [body], params=SkinParams(learned="always"))
    assert learned.kind == "learned" and learned.part_fraction > 0.9 and learned.clothes_fraction < 0.01


def test_very_dark_skin_is_told_from_clothes_by_brightness():
    # Skin VI at 65 % light on a webcam is about RGB (15, 10, 5): almost no hue (the intervals are refused), but far
    # darker than the shirt.
    frame, parts, body, sil = scene(skin_hsv=(10, 170, 15), clothes_hsv=(12, 40, 60), noise=2.0, seed=3)
    with pytest.raises(SkinError):
        fit_skin_model([frame], [parts], [body], camera="cam_0", params=SkinParams(learned="never"))
    model = fit_skin_model([frame], [parts], [body], camera="cam_0")
    assert model.kind == "learned" and model.part_fraction > 0.9 and model.clothes_fraction < 0.02
    prob = model.probability(frame, sil)
    assert prob[parts.any(axis=0)].mean() > 200 and prob[body].mean() < 5


def test_light_skin_against_brown_trousers_same_hue_told_apart_by_brightness():
    # Issue 16's failure: dark green shirt, brown trousers, light skin. Brown cloth has the skin's hue. Shading
    # spreads the clothes' brightness by a factor 1.5 and the skin's (hands and feet turned from the lamp) by 2.3,
    # which made the HSV intervals V 16..255: they held 45 % of the clothes and were refused.
    rng = np.random.default_rng(4)
    frame, parts, body, sil = scene(skin_hsv=(12, 90, 220), clothes_hsv=(60, 150, 70), noise=3.0, seed=4)
    hsv = cv2.cvtColor(frame, cv2.COLOR_BGR2HSV)
    legs = body & (np.arange(H)[:, None] >= 70)
    hsv[legs] = (12, 110, 90)
    shade = rng.uniform(0.7, 1.05, (H, W))
    skin = parts.any(axis=0)
    shade[skin] = rng.uniform(0.55, 1.05, int(skin.sum()))
    hsv[..., 2] = np.clip(hsv[..., 2] * shade, 0, 255).astype(np.uint8)
    frame = cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)
    with pytest.raises(SkinError, match="clothes pixels"):
        fit_skin_model([frame], [parts], [body], camera="cam_0", params=SkinParams(learned="never"))
    model = fit_skin_model([frame], [parts], [body], camera="cam_0")
    # The skin shaded darkest (V 120-140) lies one brightness bin from the trousers' brightest and is called
    # clothes, which outnumber it ten to one: 77 % of the skin is kept.
    assert model.kind == "learned"
    assert model.part_fraction > 0.7 and model.clothes_fraction < 0.01 and model.overlap_fraction < 0.02
    prob = model.probability(frame, sil)
    assert prob[skin].mean() > 170 and prob[legs].mean() < 8


def test_learned_probability_image_is_the_table_lookup_of_each_pixel():
    # The slow reference: each pixel's table cell, (b, g, r) // 4, rounded as OpenCV saturates to 8 bits.
    frame, parts, body, sil = scene(seed=5)
    model = fit_skin_model([frame], [parts], [body], params=SkinParams(learned="always"))
    rng = np.random.default_rng(5)
    noise = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)  # every colour, not only the scene's
    for image in (frame, noise):
        expected = np.zeros((H, W), np.uint8)
        for row in range(H):
            for col in range(W):
                if sil[row, col]:
                    b, g, r = (int(x) // 4 for x in image[row, col])
                    expected[row, col] = min(255, int(np.floor(model.table[b, g, r] + 0.5)))
        got = model.probability(image, sil.astype(np.uint8))
        assert np.abs(got.astype(int) - expected).max() <= 1  # rounding of exact halves
        roi = (40, 10, 60, 70)
        boxed = model.probability(image, sil, roi=roi)
        x, y, w, h = roi
        np.testing.assert_array_equal(boxed[y:y + h, x:x + w], got[y:y + h, x:x + w])


def test_tiny_take_skin_from_the_gvd_regions(tiny_take):
    take = Take(tiny_take)
    truth = take.truth
    frame = read_video(take.video_path("cam_0"), frames=[0])[0]
    sil = truth.silhouettes(0)[0]
    dec = decompose(sil, camera="cam_0")
    model = fit_skin_model([frame], [np.stack([dec.labels == k for k in range(5)])], [dec.labels == LABEL_BODY],
                           camera="cam_0")
    later = truth.init_frames + 4
    frame = read_video(take.video_path("cam_0"), frames=[later])[0]
    sil = truth.silhouettes(later)[0]
    true_skin = truth.part_masks(later)[0].any(axis=0)
    prob = model.probability(frame, sil)
    assert prob[true_skin].mean() > 8 * max(prob[sil & ~true_skin].mean(), 1.0)
