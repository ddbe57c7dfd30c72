"""Scoring head, hands and feet against a synthetic take's truth (``vhcap eval``): the GVD labels of the init pose,
2D tracking error, 3D feature and joint errors of :class:`vhcap.stages.features.FeatureTracker`."""

from __future__ import annotations

import logging
from dataclasses import replace

import numpy as np
import numpy.typing as npt

from vhcap import LOST, PART_NAMES, PREDICTED
from vhcap.console import Row
from vhcap.stages.features import (
    FeatureError,
    FeatureParams,
    TakeFeatures,
    joint_indices,
    track_take,
)
from vhcap.stages.gvd import Decomposition, GvdError, decompose
from vhcap.stages.segment import segment_take

log = logging.getLogger(__name__)


def part_labelled_correctly(dec: Decomposition, true_masks: npt.NDArray[np.bool_]) -> npt.NDArray[np.bool_]:
    """Per part (5,): the decomposition's region for the part is at the true part: its centroid lies within
    max(3 px, 0.75 x the true part's larger extent) of the true centroid, and no other true part's centroid is nearer.

    true_masks: ndarray of shape (5, H, W), the truth's visible skin per part. A part with no visible pixels counts as
    wrong (the init pose shows all five in both front views).
    """
    true_centres = np.full((len(PART_NAMES), 2), np.nan)
    extent = np.zeros(len(PART_NAMES))
    for k in range(len(PART_NAMES)):
        rows, cols = np.nonzero(true_masks[k])
        if len(rows):
            true_centres[k] = cols.mean(), rows.mean()
            extent[k] = max(np.ptp(rows), np.ptp(cols)) + 1
    found = dec.part_centroids_uv
    ok = np.zeros(len(PART_NAMES), bool)
    for k in range(len(PART_NAMES)):
        if not np.isfinite(true_centres[k]).all():
            continue
        d = np.hypot(*(true_centres - found[k]).T)
        ok[k] = d[k] <= max(3.0, 0.75 * extent[k]) and np.nanargmin(d) == k
    return ok


def visible_part_errors_px(part_masks: npt.NDArray[np.bool_], tracked: TakeFeatures, views, n_init: int
                           ) -> tuple[npt.NDArray[np.float64], int, int]:
    """The 2D tracker against the true parts in ``views``: the distance (px) from each tracked centre to its true
    part's centroid, over the frames where that part shows at least 30 % of its init-pose area and 4 px (a
    sliver's centroid is not the part's), and of those shown, how many the tracker had lost and how many there were.
    ``part_masks`` (F, V, 5, H, W) are the truth's, ``n_init`` its init frames."""
    errors, lost, shown = [], 0, 0
    for c in views:
        area = part_masks[:, c].sum(axis=(2, 3))  # (F, 5)
        reference = np.median(area[:n_init], axis=0)
        for f, k in zip(*np.nonzero(area >= np.maximum(4.0, 0.3 * reference))):
            shown += 1
            if tracked.status_2d[f, c, k] == LOST:
                lost += 1
                continue
            rows, cols = np.nonzero(part_masks[f, c, k])
            errors.append(np.hypot(cols.mean() - tracked.centres_uv[f, c, k, 0],
                                   rows.mean() - tracked.centres_uv[f, c, k, 1]))
    return np.asarray(errors), lost, shown


def score_features(take, *, masks: str = "segmentation", params: FeatureParams | None = None) -> list:
    """The feature rows of ``vhcap eval`` for a synthetic take (see :mod:`vhcap.tools.evaluate`).

    ``masks``: ``"segmentation"`` (vhcap.stages.segment, the default and what the figures are for) or ``"truth"``.
    """

    truth = take.truth
    names = take.rig.names
    n_frames = truth.n_frames
    p = params if params is not None else FeatureParams()
    a, b = 0, 1
    if masks == "segmentation":
        packed = [np.packbits(m.astype(bool), axis=-1) for _, m in segment_take(take)]
        width = truth.image_size[0]

        def mask_set(f):
            return np.unpackbits(packed[f], axis=-1, count=width)

        source = "masks: vhcap.stages.segment"
        n_frames = min(n_frames, len(packed))
    elif masks == "truth":
        true_sil = truth.silhouettes()

        def mask_set(f):
            return true_sil[f].astype(np.uint8)

        source = "masks: TRUTH silhouettes, not vhcap.stages.segment"
    else:
        raise FeatureError(f"score_features: masks must be 'segmentation' or 'truth', got {masks!r}")

    # GVD labelling on every init frame of both front views.
    n_init = min(truth.init_frames, n_frames)
    part_masks_init = truth.part_masks(slice(0, n_init))
    right = 0
    gvd_ms = []
    import time

    for f in range(n_init):
        ms = mask_set(f)
        for c in (a, b):
            try:
                t0 = time.perf_counter()
                dec = decompose(ms[c], camera=names[c], params=p.gvd)
                gvd_ms.append((time.perf_counter() - t0) * 1e3)
            except GvdError as exc:
                log.info("init frame %d: %s", f, exc)
                continue
            right += bool(part_labelled_correctly(dec, part_masks_init[f, c]).all())
    rows = [Row("gvd_parts_labelled", right / max(2 * n_init, 1), "fraction",
                f"front-view init frames with all five parts found and labelled; {source}")]

    def run(params: FeatureParams) -> TakeFeatures:
        return track_take(take, ((f, mask_set(f)) for f in range(n_frames)), params=params,
                          init_frames=min(5, n_init))

    try:
        shipped = run(p)
    except ValueError as exc:
        # The pipeline refuses this take (it says why): the other scorers' rows still count.
        log.warning("%s: no feature tracks: %s", take.root, exc)
        failed = ("track2d_err_px_median", "feature_err_cm_median", "feature_err_cm_p95",
                  "feature_joint_err_cm_median", "feature_lost_fraction")
        return rows + [Row(name, float("nan"), "", f"failed: {exc}") for name in failed]
    n = len(shipped.points)
    centres_true = truth["part_centres"][:n]
    joints_true = truth.joints[:n][:, joint_indices()]

    # 2D: the front views, where the true part shows (hidden parts are counted apart).
    errors_2d, lost_visible, visible_total = visible_part_errors_px(truth.part_masks(slice(0, n)), shipped, (a, b),
                                                                    n_init)
    w, h = truth.image_size
    rows += [
        Row("track2d_err_px_median", float(np.median(errors_2d)) if len(errors_2d) else float("nan"), "px",
            f"front views at {w}x{h}, tracked centroid vs true visible part centroid"),
        Row("track2d_err_px_p95", float(np.percentile(errors_2d, 95)) if len(errors_2d) else float("nan"), "px"),
        Row("track2d_lost_fraction", lost_visible / max(visible_total, 1), "fraction",
            "front-view parts visible in the truth but lost by the tracker"),
    ]

    def errors(points: np.ndarray, target: np.ndarray) -> np.ndarray:
        e = np.linalg.norm(points - target, axis=-1) * 100.0
        return e[np.isfinite(e)]

    def stats(prefix: str, result: TakeFeatures, suffix: str, note: str) -> list:
        e = errors(result.points, centres_true)
        lost = result.status == LOST
        out = [Row(f"{prefix}_err_cm_median{suffix}", float(np.median(e)), "cm", note),
               Row(f"{prefix}_err_cm_p95{suffix}", float(np.percentile(e, 95)), "cm"),
               Row(f"{prefix}_lost_fraction{suffix}", float(lost.mean()), "fraction", "frames x parts with no 3D")]
        return out

    rows += stats("feature", shipped, "", f"vs true part_centres; all views, Kalman filter; {source}")
    lost = shipped.status == LOST
    rows.append(Row("feature_lost_frames", float(lost.any(axis=1).sum()), "frames",
                    f"frames with at least one part lost, of {n}"))
    rows.append(Row("feature_bridged_fraction", float((shipped.status == PREDICTED).mean()), "fraction",
                    "frames x parts bridged by the filter's prediction"))
    je = errors(shipped.joints, joints_true)
    rows.append(Row("feature_joint_err_cm_median", float(np.median(je)), "cm",
                    "head, wrists, ankles estimated from the parts, vs true joints"))
    rows.append(Row("feature_joint_err_cm_p95", float(np.percentile(je, 95)), "cm"))
    paper_joint = errors(shipped.points_visible, joints_true)
    rows.append(Row("feature_joint_err_cm_median_centroid", float(np.median(paper_joint)), "cm",
                    "the paper's choice: visible part centroid = joint"))

    variants = (
        ("_front_only", replace(p, use_side_views=False), "front pair only, Kalman filter"),
        ("_no_filter", replace(p, use_filter=False), "all views, no filter"),
        ("_paper", replace(p, use_side_views=False, use_filter=False, visible_offset=((0.0, 0.0),) * len(PART_NAMES)),
         "the paper: front pair only, no filter, visible centroids as the parts' centres"),
    )
    for suffix, params_v, note in variants:
        rows += stats("feature", run(params_v), suffix, note)
    return rows
