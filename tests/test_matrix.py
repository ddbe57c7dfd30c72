"""Silhouettes on the appearance matrix's failure classes, rendered small (160x120, the init pose and a few motion
frames), scored as `vhcap eval --matrix` scores them.

Floors are the figures measured at this size with the views' shadow test (issue 15's session: see BENCHMARKS.md),
less a margin for the noise of a few frames; where the paper's test loses the body (achromatic cloth taken for
shadow), the test also asserts that the views' test does clearly better, so that neither can regress unnoticed.
At 160x120 every IoU is lower than at 320x240 (the outline's pixels are a larger share of the body).
"""

from __future__ import annotations

import pytest
from conftest import CACHE

from vhcap.formats.take import Take
from vhcap.synth.appearance import matrix_settings
from vhcap.synth.studio import cached_take
from vhcap.tools.matrix import format_table, matrix_rows, run_matrix, score_take_methods

SIZE, FRAMES = (160, 120), 4


#: The two shadow tests the floors are about (the matrix's other methods cost a hull per camera and frame).
METHODS = ("paper", "views")


def scored(variant):
    take = Take(cached_take(matrix_settings(variant, size=SIZE, frames=FRAMES), CACHE))
    return score_take_methods(take, METHODS)


# variant: (failure class, views' IoU floor, paper's IoU ceiling or None when the paper's test copes)
CASES = {
    "charcoal_navy": ("dark clothes over a grey floor", 0.82, 0.83),
    "plain_floor_grey": ("grey trousers over a textureless floor", 0.72, 0.45),
    "grey_white_dark_dim": ("white trousers, grey shirt, dark skin, dim light", 0.60, 0.40),
}
SLOW_CASES = {
    "red_black_front_right": ("black trousers, lamp front-right (shadows on the back wall)", 0.78, None),
    "low_side_charcoal": ("a low side lamp: long shadows", 0.72, 0.55),
    "two_lamps": ("two lamps: two shadows", 0.84, None),
}


def _check(variant, floor, paper_ceiling):
    true_kept, by_method = scored(variant)
    assert true_kept > 0.99  # the true masks' hull keeps the body: the take itself is sound
    views, paper = by_method["views"], by_method["paper"]
    assert views["silhouette_iou_median"] >= floor, (variant, views)
    if paper_ceiling is not None:
        assert paper["silhouette_iou_median"] <= paper_ceiling, (variant, paper)
        assert views["silhouette_iou_median"] > paper["silhouette_iou_median"] + 0.03
        assert views["hull_kept"] > paper["hull_kept"]


@pytest.mark.parametrize("variant", sorted(CASES))
def test_failure_class_holds(variant):
    _check(variant, *CASES[variant][1:])


@pytest.mark.slow
@pytest.mark.parametrize("variant", sorted(SLOW_CASES))
def test_failure_class_holds_slow(variant):
    _check(variant, *SLOW_CASES[variant][1:])


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="issue 15 open: at 40 % light with the webcam model both shadow tests keep "
                                       "only ~0.6 IoU (shadows and body both lost in noise); strict, so a fix shows")
def test_dim_light_at_40_percent():
    _, by_method = scored("dim_40")
    assert by_method["views"]["silhouette_iou_median"] >= 0.80


def test_matrix_table_and_rows_name_every_variant():
    # a variant the floors above render anyway, so the table costs no render of its own
    scores = run_matrix(["charcoal_navy"], size=SIZE, frames=FRAMES, cache=CACHE, methods=("paper", "client_views"))
    table = format_table(scores)
    assert "charcoal_navy" in table and "[paper]" in table and "[client_views]" in table
    names = {r.name for r in matrix_rows(scores)}
    assert {"charcoal_navy.paper.silhouette_iou_median", "charcoal_navy.client_views.hull_kept",
            "charcoal_navy.hull_kept_true_masks", "matrix.client_views.silhouette_iou_median_median"} <= names
    with pytest.raises(ValueError, match="unknown appearance variant"):
        run_matrix(["no_such_look"], size=SIZE, frames=FRAMES, cache=CACHE)
