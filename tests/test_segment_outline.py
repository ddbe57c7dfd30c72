"""The outline's mixed pixels decided by how much of them is body (issue 15): the coverage from the luma
(``SegmentParams.edge_luma``), the colour fit where the luma cannot tell. The kernel's whole-image reference is
``reference_refine`` in test_segment.py."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from test_segment import _disc_scene
from vhcap.formats.take import Take
from vhcap.stages.background import BackgroundModel, background_from_frames
from vhcap.stages.segment import SegmentError, SegmentParams, segment_frame, segment_take
from vhcap.tools.evaluate import SilhouetteTally

BODY = np.array([40.0, 60.0, 200.0])  # BGR: luma 86, the background's 145
WALL = np.array([120.0, 150.0, 150.0])


def _edge_frame(alpha: float, side: int):
    """A 16x20 block of BODY on WALL whose outline column on one side (``side`` quarter turns from the right) is
    alpha * BODY + (1 - alpha) * WALL, as a camera blends a pixel the body covers by alpha; no noise. Returns the
    frame, the model, and the outline pixels (bool), corners excluded."""
    h, w = 40, 44
    frame = np.tile(WALL, (h, w, 1))
    frame[12:28, 10:30] = BODY
    edge = np.zeros((h, w), bool)
    frame[12:28, 30] = alpha * BODY + (1 - alpha) * WALL
    edge[13:27, 30] = True
    frame, edge = np.rot90(frame, side), np.rot90(edge, side)
    frame = np.ascontiguousarray(np.round(frame)).astype(np.uint8)
    h, w = edge.shape
    model = BackgroundModel("cam_e", np.tile(WALL, (h, w, 1)).astype(np.float32), np.full((h, w, 3), 2.0, np.float32),
                            30)
    return frame, model, np.ascontiguousarray(edge)


@pytest.mark.parametrize("edge_luma", [20.0, 0.0])
@pytest.mark.parametrize("side", range(4))
@pytest.mark.parametrize("alpha", [0.3, 0.4, 0.45, 0.55, 0.6, 0.8])
def test_an_outline_pixel_stays_foreground_iff_the_body_covers_half_of_it(alpha, side, edge_luma):
    # The classification calls the column foreground at every alpha here (even 0.3 is 27 levels off the wall, over
    # 5 sigma); the refinement keeps it iff alpha >= 0.5. With the default 3x3 smoothing a straight edge keeps
    # that rule: across it the blur is 0.29 * 1 + 0.41 * alpha + 0.29 * 0, over 0.5 iff alpha is.
    frame, model, edge = _edge_frame(alpha, side)
    raw = segment_frame(frame, model, params=SegmentParams(refine_edges=False))
    assert raw[edge].all()
    for smoothing in (0.0, SegmentParams().edge_smoothing):
        mask = segment_frame(frame, model, params=SegmentParams(edge_luma=edge_luma, edge_smoothing=smoothing))
        assert (mask[edge] == (alpha >= 0.5)).all(), (alpha, side, smoothing)


def _jpeg_420(image: np.ndarray) -> np.ndarray:
    flags = [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420]
    return cv2.imdecode(cv2.imencode(".jpg", image, flags)[1], cv2.IMREAD_COLOR)


@pytest.mark.parametrize("seed", range(3))
def test_the_luma_keeps_the_outline_through_chroma_subsampling(seed):
    # MJPG and H.264 keep the chroma at half resolution: an outline pixel's colour is partly its neighbours', and the
    # colour fit moves the edge with it; the luma is at full resolution. Measured on these discs: IoU 0.967-0.974 from
    # the colours, 0.976-0.980 from the luma; both >= 0.997 without the codec.
    frame, truth, backgrounds, _ = _disc_scene(seed=seed)
    model = background_from_frames([_jpeg_420(b) for b in backgrounds], camera="cam_d")
    compressed = _jpeg_420(frame)

    def iou(params: SegmentParams, image: np.ndarray, m: BackgroundModel = model) -> float:
        mask = segment_frame(image, m, params=params).astype(bool)
        return (mask & truth).sum() / (mask | truth).sum()

    colour, luma = iou(SegmentParams(edge_luma=0.0), compressed), iou(SegmentParams(), compressed)
    assert luma > colour + 0.002 and luma > 0.975
    clean = background_from_frames(backgrounds, camera="cam_d")
    assert iou(SegmentParams(), frame, clean) > 0.995 and iou(SegmentParams(edge_luma=0.0), frame, clean) > 0.995


def test_the_luma_outline_moves_iou_on_the_tiny_take(tiny_take):
    # The committed 160x120 take (MJPG, a person ~50 px tall, so IoU is mostly the outline): measured over its 64
    # frame-camera pairs, IoU median 0.850 from the colours, 0.865 from the luma; the band (which ignores the pixel
    # ring on the true outline) within 0.002 of each other.
    take = Take(tiny_take)
    truth = take.truth
    medians = {}
    for name, params in (("colour", SegmentParams(edge_luma=0.0)), ("luma", SegmentParams())):
        tally = SilhouetteTally.empty()
        for index, masks in segment_take(take, params=params):
            tally.add(masks, truth.silhouettes(index), truth.shadows(index))
        rows = {r.name: r.value for r in tally.rows()}
        medians[name] = rows["silhouette_iou_median"], rows["silhouette_band_iou_median"]
    assert medians["luma"][0] > medians["colour"][0] + 0.008
    assert medians["luma"][1] > 0.99 and medians["colour"][1] > 0.99


def test_outline_parameters_are_checked():
    with pytest.raises(SegmentError, match="edge_luma"):
        SegmentParams(edge_luma=-1.0)
    with pytest.raises(SegmentError, match="edge_passes"):
        SegmentParams(edge_passes=0)


def test_a_second_pass_refines_the_outline_the_first_one_left():
    # Two columns too fat (alpha 0.3, then 0.25 outside it): the first pass sees only the outer one as outline and
    # drops it; the inner one is the outline the second pass sees (its luma is 18 levels off the wall's, under
    # edge_luma: the colour fit against the body 2 px inside decides).
    frame, model, edge = _edge_frame(0.3, 0)
    frame[12:28, 31] = np.round(0.25 * BODY + 0.75 * WALL)
    raw = segment_frame(frame, model, params=SegmentParams(refine_edges=False))
    one = segment_frame(frame, model, params=SegmentParams(edge_smoothing=0.0))
    two = segment_frame(frame, model, params=SegmentParams(edge_smoothing=0.0, edge_passes=2))
    assert raw[13:27, 30:32].all()
    assert one[edge].all() and not one[13:27, 31].any()
    assert not two[edge].any()
    assert one[12:28, 29].all() and two[12:28, 29].all()  # the body's own column stays
