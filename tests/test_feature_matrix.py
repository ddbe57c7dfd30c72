"""`vhcap eval --matrix --features`: head, hands and feet tracked on the appearance matrix's looks and scored against
the truth's part centres, on a short take (the 1 s init pose and 10 motion frames at 320x240)."""

from __future__ import annotations

import math

import pytest
from conftest import CACHE

from vhcap.tools.cli import main
from vhcap.tools.feature_matrix import (
    feature_matrix_rows,
    format_feature_table,
    run_feature_matrix,
)

SIZE, FRAMES = (320, 240), 10


@pytest.fixture(scope="module")
def studio_scores():
    return run_feature_matrix(["studio"], size=SIZE, frames=FRAMES, cache=CACHE, masks=("segmentation", "truth"))


def test_studio_look_is_labelled_and_tracked(studio_scores):
    # measured 1.17 / 1.15 cm median, 5.4 / 3.9 cm p95, head 0.26 / 0.36 cm (own / true masks), nothing lost
    for score in studio_scores:
        assert score.started == "decomposition" and score.views_tracked == 4 and score.models == "iiii", score
        f = score.figures
        assert f["lost_fraction"] <= 0.02 and f["err_cm_median"] <= 2.0 and f["err_cm_p95"] <= 7.0, f
        assert f["head_err_cm_median"] <= 1.5, f
        assert math.isfinite(f["l_foot_err_cm_median"]) and f["feet_err_cm_median"] >= f["head_err_cm_median"]


def test_table_and_rows(studio_scores):
    table = format_feature_table(studio_scores)
    assert "studio" in table and "segmentation: 1 of 1 variants labelled" in table
    names = {r.name: r.value for r in feature_matrix_rows(studio_scores)}
    assert names["studio.features_segmentation.started"] == 1  # the front pair's decomposition
    assert names["matrix.features_truth.labelled"] == 1
    assert "studio.features_truth.feet_err_cm_p95" in names
    assert "iiii" in {r.name: r.note for r in feature_matrix_rows(studio_scores)}["studio.features_truth.views_tracked"]


def test_refusals_are_refused_with_their_reason():
    with pytest.raises(ValueError, match="unknown appearance variant"):
        run_feature_matrix(["no_such_look"], size=SIZE, frames=FRAMES, cache=CACHE)
    with pytest.raises(ValueError, match="unknown mask source 'mine'"):
        run_feature_matrix(["studio"], size=SIZE, frames=FRAMES, cache=CACHE, masks=("mine",))
    assert main(["eval", "--features", "some_take"]) != 0  # --features is the matrix's


def test_looks_the_hsv_intervals_refused_are_labelled_and_tracked():
    """Skin-coloured clothes (beige shirt, khaki trousers: the front views by the silhouette's extremities) and a cap
    on very dark skin under two lamps through the webcam model (the skin learned against the clothes): both were
    refused at the start of session 10. Our silhouettes, 10 motion frames."""
    scores = {s.variant: s for s in run_feature_matrix(["beige_khaki", "cap_stripes_webcam"], size=SIZE,
                                                        frames=FRAMES, cache=CACHE)}
    beige, cap = scores["beige_khaki"], scores["cap_stripes_webcam"]
    assert beige.started == cap.started == "decomposition", (beige.reason, cap.reason)
    # measured: beige 3.56 cm median (hands 7.6: two views only), head 1.38; cap 2.23 / 5.46, head 2.07 (the cap)
    assert beige.views_tracked >= 2 and beige.models[:2] == "gg" and beige.figures["lost_fraction"] <= 0.02
    assert "l" in cap.models
    assert beige.figures["err_cm_median"] <= 5.0 and beige.figures["head_err_cm_median"] <= 2.0
    assert cap.views_tracked == 4 and cap.figures["err_cm_median"] <= 3.0 and cap.figures["err_cm_p95"] <= 7.0
