"""The side views in live capture: the server's 3D prediction goes out with each trigger, the side client starts and
follows its views' trackers from its projections (before: the side client sent nothing, and live 3D came from the
front pair alone)."""

from __future__ import annotations

import numpy as np
import pytest
import zmq
from conftest import registered_server

from vhcap import PART_NAMES
from vhcap.clients.client import prediction_from_trigger
from vhcap.clients.tracking import tracker_factory
from vhcap.formats import rle, wire
from vhcap.formats.grid import VoxelGrid, floor_box
from vhcap.formats.take import Take
from vhcap.server.merge import LiveParts, live_parts
from vhcap.stages.parts3d import forward_direction
from vhcap.synth.studio import studio_rig
from vhcap.tools.single_process import process_take


def _side_pixel_errors(take: Take, records) -> np.ndarray:
    """(F, 2, 5) pixels between the side views' features and the true visible part centroids -- the head's: the
    projection of its centre, which the trackers report (TrackParams.head_from_silhouette) -- (NaN where either is
    missing or the part shows fewer than 4 pixels)."""
    truth = take.truth
    part_masks = truth.part_masks(slice(0, len(records)))
    out = np.full((len(records), 2, len(PART_NAMES)), np.nan)
    for f, record in enumerate(records):
        for i, c in enumerate((2, 3)):
            for k in range(len(PART_NAMES)):
                rows, cols = np.nonzero(part_masks[f, c, k])
                if len(rows) >= 4:
                    target = take.rig.cameras[c].project(truth["part_centres"][f, 0]) if k == 0 else \
                        (cols.mean(), rows.mean())
                    out[f, i, k] = np.hypot(*(record.features2d[c, k] - target))
    return out


@pytest.fixture(scope="module")
def demo_take(take_factory) -> Take:
    """The demo's take (vhcap demo), shortened: 320x240, 30 init-pose frames and 60 of the mixed motion."""
    return Take(take_factory(motion="mix", size=(320, 240), frames=60))


def _run(take: Take, *, predict: bool) -> list:
    grid = VoxelGrid(lower=np.array(floor_box(take.rig)[0]), upper=np.array(floor_box(take.rig)[1]), shape=16)
    return list(process_take(take, grid, tracker_factory=tracker_factory(), triangulate=live_parts,
                             predict=predict))


def _feature_errors_cm(take: Take, records) -> np.ndarray:
    features3d = np.stack([r.features3d for r in records])
    return np.linalg.norm(features3d - take.truth["part_centres"][: len(records)], axis=-1) * 100


def _depth_errors_cm(take: Take, records) -> np.ndarray:
    """(F, 5) the features' error along the front cameras' viewing direction (horizontal), cm."""
    forward = forward_direction(list(take.rig.cameras), (0, 1))
    delta = np.stack([r.features3d for r in records]) - take.truth["part_centres"][: len(records)]
    return np.abs(delta @ forward) * 100


def test_the_side_client_tracks_from_the_servers_prediction(demo_take):
    records = _run(demo_take, predict=True)
    features2d = np.stack([r.features2d for r in records])
    # Frame 0 has no prediction yet (nothing triangulated): from frame 1 on, the side views start from the front
    # pair's 3D points and report the parts through the init pose and the motion after it.
    assert np.isnan(features2d[0, 2:]).all()
    # Of the parts a side view can see: in the init pose's T, seen from the side, one hand hides the other (5 % of
    # the side views' parts show fewer than 4 pixels; they are reported 0-7 % of the time, the rest 91-95 %).
    seen = np.isfinite(features2d[2:, 2:]).all(axis=-1)
    visible = demo_take.truth.part_masks(slice(2, len(records)))[:, 2:].sum(axis=(-1, -2)) >= 4
    assert seen[visible].mean() > 0.9, seen.mean(axis=(0, 1))
    errors = _side_pixel_errors(demo_take, records)[2:]
    # The blob centroid of a part's visible skin against the true one; the feet, one behind the other from the side,
    # are the worst (the offline tracker's side views: about 2-3 px median on the feet, 6 px p95).
    assert np.nanmedian(errors) < 1.5 and np.nanpercentile(errors, 95) < 6.0, np.nanpercentile(errors, [50, 95])
    # Depth from the side views: the 3D features beat the front pair's alone (the side client sending nothing).
    front_records = _run(demo_take, predict=False)
    with_side = _feature_errors_cm(demo_take, records)
    front_only = _feature_errors_cm(demo_take, front_records)
    assert np.isfinite(with_side[2:]).all()
    # Measured with the server running the offline tracker's 3D half (swap checks, corrections, part centres): 1.44
    # against 3.23 cm (before it, with raw triangulated skin centroids: 2.92 against 3.19).
    assert np.median(with_side) < 0.7 * np.median(front_only), (np.median(with_side), np.median(front_only))
    # And along the front cameras' depth, where the front pair is weak: p95 4.3 against 6.6 cm. (The whole error's
    # p95 is the right foot's height, 7 cm either way: its centre is placed along a foot axis the views get wrong.)
    depth = [_depth_errors_cm(demo_take, r) for r in (records, front_records)]
    assert np.percentile(depth[0], 95) < 0.8 * np.percentile(depth[1], 95), [np.percentile(d, 95) for d in depth]


def test_without_a_prediction_the_side_views_report_nothing(tiny_take):
    # An older server sends triggers without ``predicted3d``: the clients track as before, the side views not at all.
    from vhcap.formats.video import read_video

    take = Take(tiny_take)
    truth = take.truth
    client = tracker_factory()(list(take.rig.cameras))
    frames = [read_video(take.video_path(name)) for name in take.rig.names]
    sil = truth.silhouettes().astype(np.uint8)
    for f in range(truth.n_frames):
        features2d = client.update(f, [frames[c][f] for c in range(4)], list(sil[f])).features2d
        assert np.isnan(features2d[2:]).all()
    assert np.isfinite(features2d[:2]).all()
    # The same frames with the truth's part centres for prediction: the side views start from them.
    client = tracker_factory()(list(take.rig.cameras))
    for f in range(truth.n_frames):
        features2d = client.update(f, [frames[c][f] for c in range(4)], list(sil[f]),
                                   predicted_in_world=truth["part_centres"][f]).features2d
    # (At 160x120 a side view's hands are a few pixels: one of them may find too little skin and keep trying.)
    assert client.from_3d[:2] == [False, False] and any(client.from_3d[2:])
    started = [c for c in (2, 3) if client.from_3d[c]]
    assert np.isfinite(features2d[started]).all(axis=-1).mean() >= 0.6


def test_a_view_that_cannot_start_tries_less_and_less_often(tiny_take):
    # A side view's start from the prediction fails (here: the prediction lies outside its image; for clothes of the
    # skin's colour, the skin fit): it waits 5, 10, 20, 40 frames, then every 40, since each try costs the client's
    # frame.
    from vhcap.formats.video import read_video

    take = Take(tiny_take)
    client = tracker_factory()(list(take.rig.cameras))
    frame = read_video(take.video_path(take.rig.names[2]), frames=[0])[0]
    mask = take.truth.silhouettes(0)[2].astype(np.uint8)
    away = np.full((len(PART_NAMES), 3), 50.0)
    waits, f = [], 0
    for _ in range(6):
        client._start_from_3d(2, f, frame, mask, away)
        waits.append(client._next_start[2] - f)
        f = client._next_start[2]
    assert waits == [5, 10, 20, 40, 40, 40] and client.trackers[2] is None


def test_the_prediction_extrapolates_a_constant_velocity_and_ignores_bad_pixels():
    cameras = list(studio_rig((320, 240), 4).cameras)
    parts = LiveParts(cameras, fps=30.0)
    assert np.isnan(parts.predicted()).all()  # nothing seen yet
    start = np.array([[0.0, 0.0, 1.7], [0.8, 0.0, 1.4], [-0.8, 0.0, 1.4], [0.1, 0.0, 0.05], [-0.1, 0.0, 0.05]])
    step = np.array([0.0, 0.01, 0.0])  # 1 cm per frame along y
    confidence = np.ones((len(cameras), len(PART_NAMES)))
    for f in range(6):
        parts.solve(np.stack([cam.project(start + f * step) for cam in cameras]), confidence, frame=f)
    # The filter smooths, so the extrapolation lags an exact one by well under a millimetre after six frames.
    np.testing.assert_allclose(parts.predicted(), start + 6 * step, atol=2e-3)
    bad = np.stack([cam.project(start + 6 * step) for cam in cameras])
    bad[:, 0] = np.inf
    bad[:, 1] = 1e300
    bad[:, 2] = np.nan
    confidence[:, 3] = 0.0  # a part a client did not find is no measurement
    features3d, confidence3d = parts.solve(bad, confidence, frame=6)
    assert np.isfinite(features3d[4]).all() and confidence3d[4] > 0.5
    predicted = parts.predicted()
    assert np.isfinite(predicted).all()  # the parts without a measurement are bridged, not lost or poisoned
    np.testing.assert_allclose(predicted[4], start[4] + 7 * step, atol=2e-3)


@pytest.mark.parametrize("buffer, expect", [
    (np.zeros((5, 3)), "all"),
    (np.full((5, 3), np.nan), None),
    (np.array([[np.inf, 0, 0]] + [[0.0, 0.0, 1.0]] * 4), "rest"),
    (np.array([[1e6, 0, 0]] + [[0.0, 0.0, 1.0]] * 4, np.float32), "rest"),
    (np.zeros((4, 3)), None),
    (np.zeros((5, 3), np.int32), None),
    (np.zeros(15), None),
])
def test_a_trigger_prediction_is_checked_before_use(buffer, expect):
    msg = wire.unpack(wire.pack("trigger", {"frame": 3, "time": 0.0}, {"predicted3d": buffer}))
    got = prediction_from_trigger(msg)
    if expect is None:
        assert got is None
        return
    assert got.shape == (5, 3) and got.dtype == np.float64
    if expect == "all":
        assert np.isfinite(got).all()
    else:
        assert np.isnan(got[0]).all() and np.isfinite(got[1:]).all()
    assert prediction_from_trigger(wire.unpack(wire.pack("trigger", {"frame": 3, "time": 0.0}))) is None


@pytest.fixture
def triangulating_server():
    """A real CaptureServer with the triangulator (so with the 3D prediction) and a DEALER as its one client."""
    ctx = zmq.Context()
    server, dealer = registered_server(ctx, "front", triangulate=live_parts, timeout=0.5,
                                       first_frame_timeout=0.5, drop_after=10 ** 9)
    yield server, dealer
    dealer.close()
    server.socket.close(linger=0)
    ctx.term()


def _answer(dealer, grid: VoxelGrid, frame: int, features2d: np.ndarray) -> np.ndarray | None:
    """Send the result of ``frame`` (after the server's trigger has arrived); return that trigger's prediction."""
    trigger = wire.unpack(dealer.recv_multipart())
    assert trigger.kind == "trigger" and trigger.header["frame"] == frame
    dealer.send_multipart(wire.pack("result", {"client": "front", "frame": frame, "views": ["cam_0", "cam_1"],
                                               "capture_times": [0.0, 0.0]},
                                    {"hull": np.frombuffer(rle.encode(np.ones(grid.shape, bool), grid), np.uint8),
                                     "features2d": features2d.astype(np.float32),
                                     "confidence2d": np.ones((2, 5), np.float32)}))
    return trigger.arrays.get("predicted3d")


def test_the_server_sends_its_prediction_and_survives_features_of_any_value(triangulating_server):
    import threading

    server, dealer = triangulating_server
    rig = server.rig
    points = np.array([[0.0, 0.0, 1.6], [0.7, 0.0, 1.4], [-0.7, 0.0, 1.4], [0.1, 0.0, 0.1], [-0.1, 0.0, 0.1]])
    good = np.stack([rig.cameras[c].project(points) for c in (0, 1)])
    garbage = [good, good, np.full((2, 5, 2), np.inf), np.full((2, 5, 2), 1e30), np.full((2, 5, 2), -3e38),
               np.full((2, 5, 2), np.nan), good]
    predictions = []

    def client():
        for f, features in enumerate(garbage):
            predictions.append(_answer(dealer, server.grid, f, features))

    thread = threading.Thread(target=client)
    thread.start()
    for f in range(len(garbage)):
        record = server.capture_frame(f)
        assert record is not None
        server._keep(record)
    thread.join(10)
    assert not thread.is_alive()
    assert all(p is not None and p.shape == (5, 3) and p.dtype == np.float64 for p in predictions)
    assert np.isnan(predictions[0]).all()  # nothing triangulated before frame 0
    np.testing.assert_allclose(predictions[2], points, atol=0.01)  # two frames of a part standing still
    # Frames of garbage are no measurements: the parts are bridged where they stood, and the last frame measures
    # them there again.
    for p in predictions[3:]:
        np.testing.assert_allclose(p, points, atol=0.01)
    assert server.stats.frames == len(garbage)
