"""The fitter's eval rows on the real pipeline's inputs (``*_tracked``), and recordings carved from given masks."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from vhcap.formats.recording import read_recording
from vhcap.formats.take import Take
from vhcap.tools.score_fit import TRACKED_ROWS, score_fit, score_fit_tracked
from vhcap.tools.synthetic import recording_from_take, truth_features


def test_recording_from_given_masks_carves_those_masks(tiny_take, tmp_path):
    take = Take(tiny_take)
    truth = take.truth
    default = read_recording(recording_from_take(take, tmp_path / "a.npz", n_frames=4))
    same = read_recording(recording_from_take(take, tmp_path / "b.npz", n_frames=4,
                                              masks=[truth.silhouettes(f) for f in range(4)]))
    empty = read_recording(recording_from_take(take, tmp_path / "c.npz", n_frames=4,
                                               masks=np.zeros((4,) + truth.silhouettes(0).shape, np.uint8)))
    default.grid  # a valid grid
    for f in range(4):
        hull = default.hull(f)
        assert hull.any()
        np.testing.assert_array_equal(same.hull(f), hull)
        assert empty.hull(f) is None or not empty.hull(f).any()


def test_tracked_rows_fit_the_trackers_features_on_the_segmentation(tiny_take, monkeypatch):
    """The plumbing, with the tracker replaced by the truth's features (the real one refuses the tiny take's 160x120
    parts): every row is there and finite, and on hulls of the segmentation the fit stays close."""
    import vhcap.tools.score_fit

    take = Take(tiny_take)
    feats, conf = truth_features(take)
    seen = {}

    def fake_track_take(take_, masks, **kwargs):
        frames = list(masks)
        seen["frames"] = len(frames)
        seen["mask_shape"] = frames[0][1].shape
        return SimpleNamespace(points=feats[: len(frames)], confidence=conf[: len(frames)])

    monkeypatch.setattr(vhcap.tools.score_fit, "track_take", fake_track_take)
    rows = {r.name: r for r in score_fit_tracked(take)}
    assert tuple(rows) == TRACKED_ROWS
    assert seen["frames"] == take.truth.n_frames
    assert seen["mask_shape"] == take.truth.silhouettes(0).shape
    assert all(math.isfinite(r.value) for r in rows.values())
    # the same features on hulls of the true silhouettes are exactly the truth-fed fit without noise or losses
    clean = {r.name: r.value for r in score_fit(take, noise_m=0.0, loss_rate=0.0)}
    assert rows["mpjpe_cm_tracked_true_hulls"].value == pytest.approx(clean["mpjpe_cm"], abs=1e-9)
    assert rows["elbow_knee_err_cm_tracked_true_hulls"].value == pytest.approx(clean["elbow_knee_err_cm"], abs=1e-9)
    # vhcap.stages.segment's hulls of the tiny take cost the fit a little (2.1 cm against 1.9 cm when written)
    assert rows["mpjpe_cm_tracked"].value < clean["mpjpe_cm"] + 1.0
    assert rows["fit_valid_fraction_tracked"].value == 1.0


def test_tracked_rows_say_why_when_the_tracker_refuses_the_take(tiny_take, monkeypatch):
    import vhcap.tools.score_fit

    def refuse(*args, **kwargs):
        raise vhcap.stages.features.FeatureError("no skin here")

    monkeypatch.setattr(vhcap.tools.score_fit, "track_take", refuse)
    rows = score_fit_tracked(Take(tiny_take))
    assert tuple(r.name for r in rows) == TRACKED_ROWS
    assert all(math.isnan(r.value) and "no skin here" in r.note for r in rows)
