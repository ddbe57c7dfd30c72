"""2D tracking on drawn scenes with known answers (motion, hiding, merging, jumps), and the feature pipeline on the tiny
take and on one rendered take: 3D parts and joints against the truth, and the messages for bad input."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from vhcap import LOST, MEASURED, REACQUIRED
from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.stages.features import (
    FeatureParams,
    FeatureTracker,
    joint_indices,
    track_take,
)
from vhcap.stages.gvd import GvdError
from vhcap.stages.skin import SkinError, SkinParams, fit_skin_model
from vhcap.stages.track import TrackParams, ViewTracker
from vhcap.tools.score_features import score_features

H, W = 140, 200
SKIN = (80, 140, 215)  # BGR
CLOTHES = (160, 60, 30)
START = np.array([[100, 20], [150, 45], [50, 45], [112, 125], [88, 125]], np.float64)  # (u, v) per part
RADIUS = 5


def draw(centres: np.ndarray, hidden=()) -> tuple[np.ndarray, np.ndarray]:
    """A frame and its silhouette: a clothes body, arms to the hands, and a skin disc per visible part."""
    frame = np.full((H, W, 3), 110, np.uint8)
    sil = np.zeros((H, W), np.uint8)
    cv2.rectangle(sil, (85, 30), (115, 100), 1, -1)
    for k in range(5):
        if np.isfinite(centres[k]).all():
            cv2.line(sil, (100, 40 if k < 3 else 95), tuple(int(round(x)) for x in centres[k]), 1, 5)
    frame[sil != 0] = CLOTHES
    for k in range(5):
        if k in hidden or not np.isfinite(centres[k]).all():
            continue
        disc = np.zeros((H, W), np.uint8)
        cv2.circle(disc, tuple(int(round(x)) for x in centres[k]), RADIUS, 1, -1, lineType=cv2.LINE_8)
        frame[disc != 0] = SKIN
        sil |= disc
    rng = np.random.default_rng(int(centres[np.isfinite(centres)].sum() * 10) % 2 ** 32)
    frame = np.clip(frame + rng.normal(0.0, 3.0, frame.shape), 0, 255).astype(np.uint8)
    return frame, sil


def disc_centre(centre: np.ndarray) -> np.ndarray:
    disc = np.zeros((H, W), np.uint8)
    cv2.circle(disc, tuple(int(round(x)) for x in centre), RADIUS, 1, -1, lineType=cv2.LINE_8)
    rows, cols = np.nonzero(disc)
    return np.array([cols.mean(), rows.mean()])


def make_tracker(**params) -> ViewTracker:
    """A tracker of the drawn scene. Its head is a skin disc of the others' size, not a head: the tracker reports the
    disc's centroid, not a head centre from the silhouette (tests/test_head_centre.py tests that)."""
    params.setdefault("head_from_silhouette", False)
    frame, sil = draw(START)
    parts = np.zeros((5, H, W), bool)
    for k in range(5):
        cv2.circle(parts[k].view(np.uint8), tuple(int(x) for x in START[k]), RADIUS, 1, -1)
    model = fit_skin_model([frame], [parts], [(sil != 0) & ~parts.any(axis=0)], camera="cam_0")
    windows = np.column_stack([START - RADIUS - 1, np.full((5, 2), 2 * RADIUS + 3)]).astype(np.int64)
    return ViewTracker("cam_0", model, windows, person_height_px=110, image_size=(W, H),
                       params=TrackParams(**params))


def test_moving_parts_are_followed_to_their_centroids():
    tracker = make_tracker()
    velocity = np.array([[0, -0.5], [2.5, 1.5], [-2.5, 1.5], [1.0, 0], [-1.0, 0]])
    for f in range(12):
        centres = START + f * velocity
        ob = tracker.update(*draw(centres))
        assert (ob.status == MEASURED).all(), f
        truth = np.array([disc_centre(c) for c in centres])
        assert np.abs(ob.centres_uv - truth).max() < 0.6, f


def test_a_hidden_part_is_lost_then_found_again_never_stale():
    tracker = make_tracker()
    centres = START.copy()
    for f in range(10):
        centres[1] += (1.0, 0.5)
        ob = tracker.update(*draw(centres, hidden=(1,) if 3 <= f < 6 else ()))
        if 3 <= f < 6:
            assert ob.status[1] == LOST and np.isnan(ob.centres_uv[1]).all()
        else:
            assert ob.status[1] in (MEASURED, REACQUIRED)
            assert np.hypot(*(ob.centres_uv[1] - disc_centre(centres[1]))) < 0.8
        assert (ob.status[[0, 2, 3, 4]] == MEASURED).all()


def test_two_hands_on_one_blob_lose_one_of_them():
    tracker = make_tracker()
    centres = START.copy()
    statuses = []
    for f in range(14):
        centres[2] = START[2] + min(f, 10) / 10 * (START[1] - START[2])  # the right hand goes onto the left one
        centres[2, 1] += 0.3  # not exactly
        ob = tracker.update(*draw(centres))
        statuses.append(ob.status[[1, 2]].copy())
        both = np.isfinite(ob.centres_uv[[1, 2]]).all(axis=1)
        if both.all():  # two reported positions are two different blobs
            assert np.hypot(*(ob.centres_uv[1] - ob.centres_uv[2])) > RADIUS
    assert (np.array(statuses[-3:]) == LOST).any(axis=1).all()
    # The one still reported is where the merged blob is.
    kept = 1 if ob.status[1] != LOST else 2
    assert np.hypot(*(ob.centres_uv[kept] - disc_centre(START[1]))) < 1.5


def test_feet_together_share_their_blob():
    tracker = make_tracker()
    centres = START.copy()
    for f in range(10):
        centres[3, 0] = START[3, 0] - min(f, 8) * 1.2  # the feet close up to 3 px apart ...
        centres[4, 0] = START[4, 0] + min(f, 8) * 1.2
        ob = tracker.update(*draw(centres))
    assert centres[3, 0] - centres[4, 0] < 2 * RADIUS  # ... so their discs overlap
    assert (ob.status[[3, 4]] != LOST).all()
    assert ob.centres_uv[3, 0] > ob.centres_uv[4, 0]  # left foot on the image's right
    assert np.abs(ob.centres_uv[3, 0] - centres[3, 0]) < 2.0 and np.abs(ob.centres_uv[4, 0] - centres[4, 0]) < 2.0
    split_off = make_tracker(split_pairs=())
    for f in range(10):
        ob = split_off.update(*draw(np.vstack([START[:3], [[104, 125], [96, 125]]])))
    assert (ob.status[[3, 4]] == LOST).any()


def test_a_jump_is_lost_until_the_part_is_reacquired():
    tracker = make_tracker()
    tracker.update(*draw(START))
    centres = START.copy()
    centres[0] = (40, 15)  # the head's blob leaps 60 px: implausible for one frame
    ob = tracker.update(*draw(centres))
    assert ob.status[0] == LOST and np.isnan(ob.centres_uv[0]).all()
    for _ in range(4):
        ob = tracker.update(*draw(centres))
    assert ob.status[0] in (MEASURED, REACQUIRED)
    assert np.hypot(*(ob.centres_uv[0] - disc_centre(centres[0]))) < 0.8


def test_tracker_input_is_checked():
    tracker = make_tracker()
    with pytest.raises(ValueError, match="cam_0"):
        tracker.update(np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10), np.uint8))
    with pytest.raises(ValueError, match="mode"):
        TrackParams(mode="magic")


# --- the feature pipeline --------------------------------------------------------------------------------------------

def true_masks(take: Take):
    sil = take.truth.silhouettes()
    return ((f, sil[f].astype(np.uint8)) for f in range(len(sil)))


def test_tiny_take_features(tiny_take):
    take = Take(tiny_take)
    truth = take.truth
    result = track_take(take, true_masks(take))
    n = truth.n_frames
    # 160 x 120 is below what the tracker is for: a hand is 2 px thick, and MJPG's chroma subsampling leaves it
    # hardly any skin colour (cam_1 loses the right hand until it turns). The head and feet must be there throughout.
    assert result.points.shape == (n, 5, 3) and (result.status[:, [0, 3, 4]] == MEASURED).all()
    assert (result.status != LOST).mean() > 0.8
    error = np.linalg.norm(result.points - truth["part_centres"], axis=-1)
    # A pixel is 1.4 cm across at 4 m, and the front pair's depth 16 cm per pixel of disparity.
    assert np.nanmedian(error) < 0.04
    joint_error = np.linalg.norm(result.joints - truth.joints[:, joint_indices()], axis=-1)
    assert np.nanmedian(joint_error) < 0.05
    assert result.views_used[:, 2:].any()  # the side views took part


def test_features_on_a_rendered_take(take_factory):
    take = Take(take_factory(motion="wave", frames=36, init_seconds=0.5))
    truth = take.truth
    shipped = track_take(take, true_masks(take))
    front = track_take(take, true_masks(take), params=FeatureParams(use_side_views=False))
    target = truth["part_centres"]
    error = np.linalg.norm(shipped.points - target, axis=-1)
    front_error = np.linalg.norm(front.points - target, axis=-1)
    assert np.median(error) < 0.03 and np.percentile(error, 95) < 0.08
    # The side views fix the front pair's depth.
    assert np.median(error) < 0.7 * np.median(front_error)
    joints = np.linalg.norm(shipped.joints - truth.joints[:, joint_indices()], axis=-1)
    centroid_as_joint = np.linalg.norm(shipped.points_visible - truth.joints[:, joint_indices()], axis=-1)
    assert np.median(joints) < 0.04 and np.median(joints[:, 1:]) < 0.7 * np.median(centroid_as_joint[:, 1:])
    # 2D: the front trackers sit on the true parts' centroids.
    masks = truth.part_masks()
    err_2d = []
    for f in range(truth.n_frames):
        for k in range(5):
            rows, cols = np.nonzero(masks[f, 0, k])
            if len(rows) >= 8 and shipped.status_2d[f, 0, k] != LOST:
                err_2d.append(np.hypot(cols.mean() - shipped.centres_uv[f, 0, k, 0],
                                       rows.mean() - shipped.centres_uv[f, 0, k, 1]))
    assert np.median(err_2d) < 1.5


def test_score_rows_have_their_names(tiny_take):
    rows = {r.name: r for r in score_features(Take(tiny_take), masks="truth")}
    for name in ("gvd_parts_labelled", "track2d_err_px_median", "feature_err_cm_median", "feature_err_cm_p95",
                 "feature_joint_err_cm_median", "feature_lost_fraction", "feature_err_cm_median_front_only",
                 "feature_err_cm_median_no_filter"):
        assert name in rows and np.isfinite(rows[name].value), name
    assert rows["gvd_parts_labelled"].value == 1.0
    assert "TRUTH" in rows["gvd_parts_labelled"].note


def init_frames(take: Take, n: int = 2):
    frames = [read_video(take.video_path(name), frames=list(range(n))) for name in take.rig.names]
    sil = take.truth.silhouettes(slice(0, n)).astype(np.uint8)
    return [[frames[c][i] for c in range(len(frames))] for i in range(n)], [list(sil[i]) for i in range(n)]


def test_bad_init_input_says_what_was_found(tiny_take):
    take = Take(tiny_take)
    cameras = list(take.rig.cameras)
    frames, masks = init_frames(take)
    empty = [[np.zeros_like(m) for m in ms] for ms in masks]
    with pytest.raises(GvdError, match="cam_0.*silhouette is empty.*init pose"):
        FeatureTracker(cameras, fps=10).initialise(frames, empty)
    shifted = [[np.roll(m, 70, axis=1) for m in ms] for ms in masks]
    with pytest.raises(GvdError, match="cam_0.*touches the image border"):
        FeatureTracker(cameras, fps=10).initialise(frames, shifted)
    painted = []
    for fs, ms, i in zip(frames, masks, range(len(frames))):
        parts = take.truth.part_masks(i).any(axis=1)
        out = []
        for c, (frame, m) in enumerate(zip(fs, ms)):
            frame = frame.copy()
            frame[(m != 0) & ~parts[c]] = frame[parts[c]].mean(axis=0).astype(np.uint8)  # skin-coloured clothes
            out.append(frame)
        painted.append(out)
    # Colour cannot decide: the front views take the parts as their silhouettes' extremities (issue 16) ...
    init = FeatureTracker(cameras, fps=10).initialise(painted, masks)
    assert init.skins[0].kind == init.skins[1].kind == "geometry"
    # Where only one front view's clothes look like skin, both front views take the ends (their centroids must be of
    # the same regions, or their disparity is a depth error).
    one_painted = [[fs[0], painted_fs[1], *fs[2:]] for fs, painted_fs in zip(frames, painted)]
    init = FeatureTracker(cameras, fps=10).initialise(one_painted, masks)
    assert init.skins[0].kind == init.skins[1].kind == "geometry"
    apart = FeatureParams(front_geometry_together=False)
    init = FeatureTracker(cameras, fps=10, params=apart).initialise(one_painted, masks)
    assert (init.skins[0].kind, init.skins[1].kind) == ("intervals", "geometry")
    # ... or, without geometry, refuse, saying so.
    no_geometry = FeatureParams(skin=SkinParams(geometry=False))
    with pytest.raises(SkinError, match="cam_0.*clothes"):
        FeatureTracker(cameras, fps=10, params=no_geometry).initialise(painted, masks)


def test_front_views_must_agree(tiny_take):
    take = Take(tiny_take)
    frames, masks = init_frames(take)
    cams = list(take.rig.cameras)
    moved = cams[1].with_name("cam_1")
    import dataclasses

    moved = dataclasses.replace(moved, translation=moved.translation + np.array([0.0, 0.3, 0.0]))  # a bad rig
    with pytest.raises(GvdError, match="disagree on the init pose"):
        FeatureTracker([cams[0], moved] + cams[2:], fps=10,
                       params=replace(FeatureParams(), use_side_views=False)).initialise(frames, masks)


def test_client_trackers_and_the_server_triangulator(tiny_take):
    from vhcap.clients.tracking import tracker_factory
    from vhcap.server.merge import LiveParts

    take = Take(tiny_take)
    truth = take.truth
    cameras = list(take.rig.cameras)
    client = tracker_factory()(cameras)
    frames = [read_video(take.video_path(name)) for name in take.rig.names]
    sil = truth.silhouettes().astype(np.uint8)
    for f in range(truth.init_frames):
        got = client.update(f, [frames[c][f] for c in range(4)], list(sil[f]))
    features2d, confidence2d = got.features2d, got.confidence2d
    assert features2d.shape == (4, 5, 2) and confidence2d.shape == (4, 5)
    assert got.axes2d.shape == (4, 5, 2) and (got.elongation2d[:2] >= 1).all() and (got.elongation2d[2:] == 0).all()
    # The front views decompose and track; the side views, with no init pose to decompose, report nothing.
    assert client.trackers[0] is not None and client.trackers[1] is not None
    assert client.trackers[2] is None and np.isnan(features2d[2]).all() and (confidence2d[2] == 0).all()
    points, confidence = LiveParts(cameras).solve(features2d, confidence2d, got.axes2d, got.elongation2d)
    error = np.linalg.norm(points - truth["part_centres"][truth.init_frames - 1], axis=-1)
    assert np.nanmedian(error) < 0.06 and (confidence[np.isfinite(error)] > 0).all()


@pytest.mark.parametrize("retry_frames", [3, -1])
def test_a_part_that_stops_dead_is_found_where_it_stopped(retry_frames):
    # The right hand swings down, up to 20 px per frame, and stops (the top or bottom of a swing, CMU 131_01 frame 90):
    # the constant-velocity guess lies beyond the search window's reach and the jump limit, so only a search at the
    # last position finds it; without one (retry_frames = -1) the hand is lost on the frame it stops.
    tracker = make_tracker(retry_frames=retry_frames)
    centres = START.copy()
    for f, down in enumerate((0.0, 5.0, 15.0, 30.0, 50.0)):  # speeding up to 20 px per frame
        centres[1] = START[1] + (0.0, down)
        ob = tracker.update(*draw(centres))
        assert ob.status[1] == MEASURED, f
    ob = tracker.update(*draw(centres))  # stopped
    if retry_frames >= 0:
        assert ob.status[1] == MEASURED
        assert np.hypot(*(ob.centres_uv[1] - disc_centre(centres[1]))) < 0.6
    else:
        assert ob.status[1] == LOST
