"""Head, hands and feet as the silhouette's extremities, where colour cannot decide (issue 16, item 2): the geodesic
kernel against a slow reference, the ends of a drawn person, refusals, and a take in skin-coloured clothes that is
labelled and tracked by geometry."""

from __future__ import annotations

from collections import deque

import cv2
import numpy as np
import pytest

from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.stages.extremities import (
    ExtremityError,
    ExtremityModel,
    ExtremityParams,
    _geodesic,
    extremity_image,
    fit_extremity_model,
)
from vhcap.stages.features import FeatureParams, track_take
from vhcap.stages.gvd import LABEL_BODY, decompose
from vhcap.stages.skin import SkinError, SkinParams, fit_skin_model
from vhcap.synth.appearance import Appearance, Look

H, W = 240, 200


def geodesic_reference(sil: np.ndarray, seed: tuple[int, int]) -> np.ndarray:
    """Breadth-first search, pixel by pixel, in plain Python (8-connected, unit steps)."""
    out = np.full(sil.shape, -1, np.int64)
    if not sil[seed]:
        return out
    out[seed] = 0
    queue = deque([seed])
    while queue:
        r, c = queue.popleft()
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr or dc) and 0 <= rr < sil.shape[0] and 0 <= cc < sil.shape[1] and sil[rr, cc] \
                        and out[rr, cc] < 0:
                    out[rr, cc] = out[r, c] + 1
                    queue.append((rr, cc))
    return out


def person(arms: str = "spread") -> tuple[np.ndarray, np.ndarray]:
    """A drawn person, 200 px tall (rows 20..219): silhouette (H, W) uint8 and its five parts' masks (5, H, W)."""
    sil = np.zeros((H, W), np.uint8)
    cv2.ellipse(sil, (100, 40), (11, 14), 0, 0, 360, 1, -1)  # head, crown at row 26
    cv2.rectangle(sil, (82, 54), (118, 130), 1, -1)  # torso
    cv2.line(sil, (92, 130), (88, 215), 1, 14)  # legs, feet on row ~219
    cv2.line(sil, (108, 130), (112, 215), 1, 14)
    if arms == "spread":
        hands = ((185, 62), (15, 62))
        cv2.line(sil, (118, 62), hands[0], 1, 9)
        cv2.line(sil, (82, 62), hands[1], 1, 9)
    else:  # hands on the hips: no extremity
        hands = ((124, 128), (76, 128))
        cv2.line(sil, (118, 60), (128, 95), 1, 9)
        cv2.line(sil, (128, 95), hands[0], 1, 9)
        cv2.line(sil, (82, 60), (72, 95), 1, 9)
        cv2.line(sil, (72, 95), hands[1], 1, 9)
    parts = np.zeros((5, H, W), bool)
    rows, cols = np.mgrid[0:H, 0:W]
    for k, (u, v) in enumerate(((100, 36), *hands, (112, 212), (88, 212))):
        parts[k] = ((cols - u) ** 2 + (rows - v) ** 2 <= 10 ** 2) & (sil != 0)
    return sil, parts


def test_the_kernel_is_its_reference():
    rng = np.random.default_rng(0)
    for trial in range(20):
        sil = (rng.random((37, 53)) < 0.62).astype(np.uint8)  # many components, holes and corridors
        seed = tuple(int(x) for x in np.argwhere(sil)[trial])
        got = np.zeros(sil.shape, np.int32)
        far = _geodesic(sil, *seed, got)
        want = geodesic_reference(sil != 0, seed)
        np.testing.assert_array_equal(got, want)  # integer steps: exact on any CPU
        assert far == want.max()
    got = np.zeros((5, 5), np.int32)
    assert _geodesic(np.zeros((5, 5), np.uint8), 2, 2, got) == -1 and (got == -1).all()


def test_the_ends_are_head_hands_and_feet():
    sil, parts = person()
    ends = extremity_image(sil) != 0
    for k in range(5):
        assert (ends & parts[k]).sum() >= 0.3 * parts[k].sum(), k
    # Nothing on the torso, the shoulders or the thighs; the feet's ends are shallower than the hands'.
    assert not ends[60:126, 80:121].any() and not ends[135:190].any()
    # Measured at every second row and column (a person taller than max_height_px), the same parts, cut to the
    # silhouette.
    coarse = extremity_image(sil, params=ExtremityParams(max_height_px=100)) != 0
    assert not (coarse & (sil == 0)).any()
    for k in range(5):
        assert (coarse & parts[k]).sum() >= 0.3 * parts[k].sum(), k
    assert (coarse != ends).mean() < 0.01
    feet_rows = np.flatnonzero(ends[:, 80:120].any(axis=1) & (np.arange(H) > 150))
    hand_cols = np.flatnonzero(ends[50:75, 120:].any(axis=0))
    assert feet_rows.max() - feet_rows.min() < len(hand_cols)
    # A box: the image is written inside the box only, and equals the full image there.
    out = np.full((H, W), 7, np.uint8)
    box = cv2.boundingRect(sil)
    extremity_image(sil, roi=box, out=out)
    x, y, w, h = box
    np.testing.assert_array_equal(out[y:y + h, x:x + w], extremity_image(sil)[y:y + h, x:x + w])
    assert out[0, 0] == 7


def test_the_model_fits_a_person_in_the_init_pose_and_refuses_one_who_is_not():
    sil, parts = person()
    clothes = (sil != 0) & ~parts.any(axis=0)
    model = fit_extremity_model([sil], [parts], [clothes], camera="cam_0")
    assert model.kind == "geometry" and model.part_fraction > 0.5 and model.clothes_fraction < 0.05
    np.testing.assert_array_equal(model.probability(np.zeros((H, W, 3), np.uint8), sil), extremity_image(sil))
    sil, parts = person(arms="hips")
    with pytest.raises(ExtremityError, match=r"camera 'cam_1'.*none of l_hand, r_hand"):
        fit_extremity_model([sil], [parts], [(sil != 0) & ~parts.any(axis=0)], camera="cam_1")
    with pytest.raises(ExtremityError, match="reach_fraction"):
        ExtremityParams(end_fraction=0.3, reach_fraction=0.2)


def test_skin_coloured_clothes_fall_back_to_geometry_only_with_silhouettes():
    # The person drawn in one colour: skin, clothes, all of it.
    sil, parts = person()
    frame = np.full((H, W, 3), 90, np.uint8)
    frame[sil != 0] = (70, 110, 160)
    noisy = np.clip(frame + np.random.default_rng(1).normal(0, 3, frame.shape), 0, 255).astype(np.uint8)
    clothes = (sil != 0) & ~parts.any(axis=0)
    with pytest.raises(SkinError, match="overlap in colour"):
        fit_skin_model([noisy], [parts], [clothes], camera="cam_0")
    model = fit_skin_model([noisy], [parts], [clothes], camera="cam_0", silhouettes=[sil])
    assert isinstance(model, ExtremityModel)
    with pytest.raises(SkinError, match="Nor does geometry decide"):
        arms_in, parts_in = person(arms="hips")
        frame_in = np.full((H, W, 3), 90, np.uint8)
        frame_in[arms_in != 0] = (70, 110, 160)
        fit_skin_model([frame_in], [parts_in], [(arms_in != 0) & ~parts_in.any(axis=0)], camera="cam_0",
                       silhouettes=[arms_in])
    with pytest.raises(SkinError, match="overlap in colour"):
        fit_skin_model([noisy], [parts], [clothes], camera="cam_0", silhouettes=[sil],
                       params=SkinParams(geometry=False))


@pytest.fixture(scope="module")
def skin_coloured_take(take_factory):
    """Colour deliberately useless: shirt and trousers of the skin's colour (beige on skin III, khaki over it),
    320x240, the 1 s init pose and 12 frames of waving."""
    look = Look(shirt="beige", trousers="khaki", skin="III")
    return Take(take_factory(motion="wave", size=(320, 240), frames=12, init_seconds=1.0, background_frames=3,
                             seed=3, appearance=Appearance(look=look)))


def test_geometry_labels_and_tracks_a_person_in_skin_coloured_clothes(skin_coloured_take):
    take = skin_coloured_take
    truth = take.truth
    sil = truth.silhouettes().astype(np.uint8)
    # The front views decompose into five parts whatever the colours; the skin model is refused there.
    for c in (0, 1):
        dec = decompose(sil[0, c], camera=take.rig.names[c])
        parts = np.stack([dec.labels == k for k in range(5)])
        assert parts.any(axis=(1, 2)).all()
        with pytest.raises(SkinError, match="overlap in colour"):
            fit_skin_model([read_video(take.video_path(take.rig.names[c]), frames=[0])[0]], [parts],
                           [dec.labels == LABEL_BODY], camera=take.rig.names[c])
    result = track_take(take, ((f, sil[f]) for f in range(truth.n_frames)), params=FeatureParams(), init_frames=5)
    kinds = [getattr(s, "kind", None) for s in result.init.skins]
    assert kinds[0] == kinds[1] == "geometry", kinds
    error_cm = np.linalg.norm(result.points - truth["part_centres"][: len(result.points)], axis=-1) * 100
    # measured (true silhouettes): nothing lost; median head 0.33 cm, hands 2.9 / 2.5, feet 1.7 / 2.8
    assert np.isfinite(error_cm).mean() >= 0.95
    median = np.nanmedian(error_cm, axis=0)
    assert median[0] <= 1.0 and (median[1:] <= 4.0).all(), median
