"""The fit exchanges a pair's left/right labels when the hull shows them crossed (FitParams.side_swap_gain).

The true body's exact occupancy (no cameras) in a stance with the legs spread and the arms out, the features its
part centres; the tracker's labels are then swapped for the rest of the take, as a tracker does while the person
turns. Without the exchange the fitted limbs cross through empty space; with it they are fitted uncrossed.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from vhcap import JOINT_NAMES, PART_NAMES
from vhcap.fitter.body import estimate_body
from vhcap.fitter.fit import FitParams, Fitter
from vhcap.formats.grid import VoxelGrid

FPS = 15.0
N_INIT = 4
#: Frames after the init pose: the legs spread over ``SPREAD_FRAMES`` and are held so; the labels are swapped from
#: ``SWAP_FROM`` on, after the exchange's settling second.
SPREAD_FRAMES, N_FRAMES, SWAP_FROM = 8, 40, 22
J = {name: i for i, name in enumerate(JOINT_NAMES)}
PART = {name: i for i, name in enumerate(PART_NAMES)}


def _swung_legs(shape, *, outward: bool) -> np.ndarray:
    """Poses (N_FRAMES, X, 3): the init pose, then each leg turned 20 degrees about its hip over SPREAD_FRAMES and
    held there, out to its own side (``outward``) or across to the other."""
    from vhcap.fitter.skeleton import rotation_about
    from vhcap.synth.body import P
    from vhcap.synth.motions import init_pose

    rest = init_pose(shape)
    poses = []
    for f in range(N_FRAMES):
        pose = rest.copy()
        angle = math.radians(20.0) * min(max(f - N_INIT, 0) / SPREAD_FRAMES, 1.0)
        for side, sign in (("l", -1.0), ("r", 1.0)):
            hip = rest[P[f"{side}_hip"]]
            turn = rotation_about(np.array([0.0, 1.0, 0.0]), (sign if outward else -sign) * angle)
            for name in (f"{side}_knee", f"{side}_ankle", f"{side}_toe"):
                pose[P[name]] = hip + turn @ (rest[P[name]] - hip)
        poses.append(pose)
    return np.array(poses)


@pytest.fixture(scope="module")
def spread_stance():
    """(grid, occupancies, features, joints, body): the studio body at 64^3, the init pose, then its legs turned 20
    degrees out about the hips (the feet 0.75 m apart) with the arms held out; the body estimated from the init
    pose."""
    from vhcap.formats.grid import floor_box
    from vhcap.synth.body import BodyShape, P
    from vhcap.synth.studio import studio_rig
    from vhcap.tools.synthetic import body_frames

    lo, hi = floor_box(studio_rig())
    grid = VoxelGrid(np.array(lo), np.array(hi), 64)
    shape = BodyShape()
    poses = _swung_legs(shape, outward=True)
    assert poses[-1, P["l_ankle"], 0] - poses[-1, P["r_ankle"], 0] > 0.6  # the feet are well apart
    occupancies, features = body_frames(poses, shape, grid)
    joints = poses[:, : len(JOINT_NAMES)].copy()
    joints[:, J["pelvis"]] = 0.5 * (joints[:, J["l_hip"]] + joints[:, J["r_hip"]])
    return grid, occupancies, features, joints, estimate_body(features[:N_INIT], occupancies[:N_INIT], grid)


def _fit(spread_stance, swapped: tuple[str, str] | None, params: FitParams, *, lose_second: bool = False):
    """Fit the stance with the pair ``swapped``'s labels exchanged from SWAP_FROM on (with ``lose_second``: the
    second part lost, its label on the first part's point, and the first part's label nowhere)."""
    grid, occupancies, features, _, body = spread_stance
    fitter = Fitter(body, grid, params)
    results = []
    for f, (occupancy, feats) in enumerate(zip(occupancies, features)):
        feats = feats.copy()
        confidence = np.ones(len(PART_NAMES))
        if swapped is not None and f >= SWAP_FROM:
            i, j = PART[swapped[0]], PART[swapped[1]]
            feats[[i, j]] = feats[[j, i]]
            if lose_second:
                feats[i], confidence[i] = np.nan, 0.0
        results.append(fitter.fit_frame(occupancy, feats, confidence))
    return fitter, results


@pytest.mark.parametrize("pair, ends", [(("l_foot", "r_foot"), ("l_ankle", "r_ankle")),
                                        (("l_hand", "r_hand"), ("l_wrist", "r_wrist"))])
def test_swapped_labels_are_exchanged_back_by_the_hull(spread_stance, pair, ends):
    _, _, features, joints, _ = spread_stance
    params = FitParams(fps=FPS)
    fitter, results = _fit(spread_stance, pair, params)
    _, plain = _fit(spread_stance, pair, FitParams(fps=FPS, side_swap_gain=0.0))
    # The fitter's motion filter refuses the labels' jump once, then follows it and overshoots for a frame; the
    # exchange then needs its side_swap_frames of evidence (measured: back in frame 26 for the feet, 28 the hands).
    settled = range(SWAP_FROM + 4 + params.side_swap_frames + 2, N_FRAMES)
    i, j = PART[pair[0]], PART[pair[1]]
    assert fitter.part_order[i] == j and fitter.part_order[j] == i
    for f in settled:  # the fit's features are the true parts again, each on its own side
        np.testing.assert_allclose(results[f].features[[i, j]], features[f, [i, j]], atol=0.03)
    err = [max(np.linalg.norm(results[f].joints[J[e]] - joints[f, J[e]]) for e in ends) for f in settled]
    err_plain = [max(np.linalg.norm(plain[f].joints[J[e]] - joints[f, J[e]]) for e in ends) for f in settled]
    assert max(err) < 0.05, f"{ends} up to {max(err) * 100:.1f} cm off with the exchange"
    assert min(err_plain) > 0.4, "the test needs labels that cross the fitted limbs without the exchange"


def test_labels_that_are_right_are_kept(spread_stance):
    joints = spread_stance[3]
    fitter, results = _fit(spread_stance, None, FitParams(fps=FPS))
    np.testing.assert_array_equal(fitter.part_order, np.arange(len(PART_NAMES)))
    err = np.linalg.norm(results[-1].joints - joints[-1], axis=-1)
    assert err.mean() < 0.04, f"mean joint error {err.mean() * 100:.1f} cm"


def test_no_exchange_while_the_fit_settles(spread_stance):
    """Labels swapped from a fit's first frame on stay as given for its settling second (the init pose gave the
    tracker its labels); without the settling, the same frames exchange them."""
    grid, occupancies, features, _, body = spread_stance
    spread = N_INIT + SPREAD_FRAMES
    orders = {}
    for settle in (FitParams().side_swap_settle_s, 0.0):
        fitter = Fitter(body, grid, FitParams(fps=FPS, side_swap_settle_s=settle))
        for f in range(int(FitParams().side_swap_settle_s * FPS)):
            k = spread + f % (N_FRAMES - spread)
            fitter.fit_frame(occupancies[k], features[k][[0, 2, 1, 4, 3]], np.ones(len(PART_NAMES)))
        orders[settle] = fitter.part_order.copy()
    np.testing.assert_array_equal(orders[FitParams().side_swap_settle_s], np.arange(len(PART_NAMES)))
    np.testing.assert_array_equal(orders[0.0], [0, 2, 1, 4, 3])


def test_a_lost_hands_label_on_the_other_hand_goes_back_to_its_limb(spread_stance):
    """The left hand lost and the right hand's label on it (a tracker that lost one hand takes the other's blob):
    the measured point is scored on both arms, and the left arm, which the hull shows there, gets it."""
    _, _, features, joints, _ = spread_stance
    fitter, results = _fit(spread_stance, ("l_hand", "r_hand"), FitParams(fps=FPS), lose_second=True)
    _, plain = _fit(spread_stance, ("l_hand", "r_hand"), FitParams(fps=FPS, side_swap_gain=0.0), lose_second=True)
    assert fitter.part_order[PART["l_hand"]] == PART["r_hand"]
    settled = range(SWAP_FROM + 8, N_FRAMES)
    for f in settled:
        np.testing.assert_allclose(results[f].features[PART["l_hand"]], features[f, PART["l_hand"]], atol=0.03)
        assert results[f].valid[J["l_wrist"]] and not results[f].valid[J["r_wrist"]]
    err = max(np.linalg.norm(results[f].joints[J["l_wrist"]] - joints[f, J["l_wrist"]]) for f in settled)
    err_plain = min(np.linalg.norm(plain[f].joints[J["r_wrist"]] - joints[f, J["r_wrist"]]) for f in settled)
    assert err < 0.05, f"the left wrist up to {err * 100:.1f} cm off"
    assert err_plain > 0.4, "without the exchange the right arm must reach across to the left hand"


def test_measured_feet_in_their_natural_order_are_not_exchanged_into_a_cross(spread_stance):
    """A hull that the crossed labels fill better, with two measured feet whose labels stand in the natural order
    (the left one on the person's left): the exchange would cross them, and FitParams.side_swap_cross_m keeps
    them. Here the legs really are crossed and the tracker swapped the feet, so the rule costs this stance its
    correction (a person standing cross-legged); without it, the same frames exchange them. The crossed labels
    fill these thick legs only 0.11 better (exact occupancy), so the gain's gate is lowered for both."""
    from vhcap.synth.body import BodyShape, P
    from vhcap.tools.synthetic import body_frames

    grid, _, _, _, body = spread_stance
    shape = BodyShape()
    poses = _swung_legs(shape, outward=False)  # each foot swung across to the other side
    assert poses[-1][P["r_ankle"]][0] - poses[-1][P["l_ankle"]][0] > 0.3  # crossed: the left foot on the right
    occupancies, features = body_frames(poses, shape, grid)
    orders = {}
    for cross_m in (FitParams().side_swap_cross_m, 10.0):
        fitter = Fitter(body, grid, FitParams(fps=FPS, side_swap_gain=0.05, side_swap_cross_m=cross_m))
        for f, (occupancy, feats) in enumerate(zip(occupancies, features)):
            feats = feats.copy()
            if f >= SWAP_FROM:  # the tracker's labels: each foot named after the side it stands on
                feats[[PART["l_foot"], PART["r_foot"]]] = feats[[PART["r_foot"], PART["l_foot"]]]
            fitter.fit_frame(occupancy, feats, np.ones(len(PART_NAMES)))
        orders[cross_m] = fitter.part_order.copy()
    np.testing.assert_array_equal(orders[FitParams().side_swap_cross_m], np.arange(len(PART_NAMES)))
    assert orders[10.0][PART["l_foot"]] == PART["r_foot"]  # the hull alone exchanges them
