"""Skin on small rendered takes of the looks that broke the HSV intervals (issue 16): a very dark skin tone in dim
light, beige trousers, brown trousers on light skin, long hair, a cap. On each, the init pose labels the five parts
in both front views, the skin model fits there (the intervals where they separate, else learned against the clothes)
and separates skin from clothes on later frames, and the head, hands and feet are tracked."""

from __future__ import annotations

import numpy as np
import pytest

from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.stages.features import FeatureParams, track_take
from vhcap.stages.gvd import LABEL_BODY, decompose
from vhcap.stages.skin import SkinError, fit_skin_model
from vhcap.synth.appearance import Appearance, Lighting, Look
from vhcap.tools.score_features import part_labelled_correctly, visible_part_errors_px

#: One look per class of the issue, on top of the studio; light levels as in the appearance matrix.
LOOKS = {
    "dark_skin": Appearance(look=Look(shirt="mid_grey", trousers="white", skin="VI"), lighting=Lighting(level=0.65)),
    # Beige has the chroma of every skin tone (it is made to be close to skin): only brightness tells it apart, here
    # from very dark skin (beige on very light skin is refused below).
    "beige_trousers": Appearance(look=Look(shirt="white", trousers="beige", skin="VI")),
    # The failure: dark green shirt, brown trousers, light skin (same hue, brightness apart).
    "brown_trousers": Appearance(look=Look(shirt="green", trousers="brown", skin="II")),
    "long_hair": Appearance(look=Look(shirt="white", trousers="charcoal", skin="V", hair="long")),
    "cap": Appearance(look=Look(shirt="white", trousers="navy", skin="VI", hair="cap")),
}
FRONT = (0, 1)
INIT_FRAMES = 5


@pytest.fixture(scope="module", params=list(LOOKS))
def look_take(request, take_factory):
    """(look name, take): 160x120, 10 fps, half a second of init pose and eight frames of waving."""
    path = take_factory(motion="wave", size=(160, 120), fps=10.0, frames=8, init_seconds=0.5, background_frames=3,
                        seed=5, appearance=LOOKS[request.param])
    return request.param, Take(path)


def _init_models(take: Take):
    truth = take.truth
    sil = truth.silhouettes(slice(0, INIT_FRAMES))
    models, labelled = [], []
    for c in FRONT:
        name = take.rig.names[c]
        frames = read_video(take.video_path(name), frames=list(range(INIT_FRAMES)))
        decs = [decompose(sil[f, c], camera=name) for f in range(INIT_FRAMES)]
        labelled.append(part_labelled_correctly(decs[0], truth.part_masks(0)[c]))
        models.append(fit_skin_model(frames, [np.stack([d.labels == k for k in range(5)]) for d in decs],
                                     [d.labels == LABEL_BODY for d in decs], camera=name))
    return models, labelled


def test_skin_fits_and_separates_on_every_look(look_take):
    name, take = look_take
    truth = take.truth
    models, labelled = _init_models(take)
    for c, model, ok in zip(FRONT, models, labelled):
        assert ok.all(), (name, c, ok)
        # At 160x120 a hand is a few pixels, half of them mixed with the sleeve or the background: the model keeps
        # 51-81 % of the skin samples on these looks (the studio's: 90 %), and calls 0-1.5 % of the clothes skin.
        # With long hair the HSV intervals separate (3.5 % of the clothes inside them) and are kept; elsewhere they
        # are refused and the skin is learned against the clothes.
        assert model.kind == ("intervals" if name == "long_hair" else "learned"), (name, c, model.kind)
        bound = 0.03 if model.kind == "learned" else 0.05
        assert model.part_fraction >= 0.45 and model.clothes_fraction <= bound, (name, c, model.separability_text())
        # Later frames, waving: the model's image keeps the true skin and not the clothes (at the trackers' blob
        # threshold, 64). Truth masks count the neck and the skin at the cuts as clothes, hence not 0.
        later = list(range(truth.init_frames + 2, truth.n_frames, 3))
        frames = read_video(take.video_path(take.rig.names[c]), frames=later)
        kept, called = [], []
        for frame, f in zip(frames, later):
            sil = truth.silhouettes(f)[c]
            skin = truth.part_masks(f)[c].any(axis=0)
            prob = model.probability(frame, sil.astype(np.uint8))
            kept.append((prob[skin] >= 64).mean())
            called.append((prob[sil & ~skin] >= 64).mean())
        # Measured: 61-97 % of the true skin kept, 3-8 % of the rest called skin.
        assert np.mean(kept) >= 0.55 and np.mean(called) <= 0.10, (name, c, np.mean(kept), np.mean(called))


def test_features_hold_on_every_look(look_take, request):
    """The front views' tracked parts against the true visible parts' centroids, where a part shows at least 30 % of
    its init-pose area. (At 160x120 the front pair's short baseline turns a pixel along a row into tens of
    centimetres of depth, so the 3D figures are the appearance matrix's, at 320x240: see the report of issue 16.)"""
    name, take = look_take
    if name == "long_hair":
        request.applymarker(pytest.mark.xfail(strict=True, reason=(
            "issue 16 open: at 160x120 with long hair the right hand's tracker in cam_0 holds another blob (46 px "
            "median, 2D p95 36 px), with the HSV intervals and with the learned model alike")))
    truth = take.truth
    sil = truth.silhouettes().astype(np.uint8)
    result = track_take(take, ((f, sil[f]) for f in range(truth.n_frames)), params=FeatureParams(),
                        init_frames=INIT_FRAMES)
    errors_px, lost, shown = visible_part_errors_px(truth.part_masks(), result, FRONT, INIT_FRAMES)
    # Measured (160x120): median 0.22 px on the studio look, 0.27-0.47 px on these; p95 0.5-2.1 px; lost 0-25 %
    # (the most with long hair and on very dark skin in dim light, whose hands are a few mixed pixels here).
    assert lost <= 0.3 * shown, (name, lost, shown)
    assert np.median(errors_px) <= 0.8 and np.percentile(errors_px, 95) <= 4.0, (name, np.median(errors_px),
                                                                                 np.percentile(errors_px, 95))


def test_skin_coloured_trousers_are_refused_naming_camera_and_overlap(take_factory):
    """Beige trousers on very light skin: the same colour within the shading of either (beige is made to be close to
    skin). The model refuses, naming the camera, the overlap and what to do."""
    take = Take(take_factory(motion="wave", size=(160, 120), fps=10.0, frames=8, init_seconds=0.5,
                             background_frames=3, seed=5,
                             appearance=Appearance(look=Look(shirt="black", trousers="beige", skin="I"))))
    with pytest.raises(SkinError, match=r"camera 'cam_0': skin and clothes overlap in colour: \d+% of the clothes "
                                        r"pixels .* have the skin colour .*Wear clothes that differ"):
        _init_models(take)
