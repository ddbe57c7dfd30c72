"""``vhcap eval --matrix``: silhouettes and hulls scored on every look of the studio's appearance matrix.

Each variant of :data:`vhcap.synth.appearance.MATRIX` (clothes, skin, hair, lamps, floor, camera model) is rendered
once into the take cache and scored with each shadow test (:data:`vhcap.stages.shadow.SHADOW_METHODS`: the paper's
hue-and-brightness test, and the test by the other views, all four cameras), with the views' test and the hull's
second look (``views_hull``, :class:`vhcap.stages.shadow.HullRefiner`) or its trim (``views_trim``,
:class:`vhcap.stages.shadow.HullTrim`), and with the views' test as the live clients apply it (``client_views``: each
client's own pair of cameras, :func:`vhcap.server.merge.default_client_views`):
silhouette IoU (median and worst 5 % of frame-camera pairs), band IoU (1 px around the true outline is don't-care),
true cast-shadow pixels kept as background, and the fraction of true-body voxels the 64^3 hull keeps with the true
masks and with ours."""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from vhcap.console import Row
from vhcap.formats.take import Take
from vhcap.server.merge import default_client_views
from vhcap.stages.segment import SegmentParams, segment_take
from vhcap.stages.shadow import SHADOW_METHODS, ShadowParams
from vhcap.synth.appearance import MATRIX, MATRIX_NOTES, matrix_settings
from vhcap.synth.studio import cached_take
from vhcap.tools.evaluate import (
    hull_counts,
    hull_frames,
    tally_silhouettes,
    true_mask_frames,
)

#: The figures of one variant and method, in table order: (key, column title).
COLUMNS = (
    ("silhouette_iou_median", "IoU"),
    ("silhouette_iou_p5", "IoU p5"),
    ("silhouette_band_iou_median", "band"),
    ("shadow_as_background", "shadow bg"),
    ("hull_kept", "hull kept"),
)
#: The targets of issue 15 at 320x240, per variant (the median over variants of the IoU must also reach 0.94).
TARGETS = {"silhouette_iou_median": 0.92, "silhouette_band_iou_median": 0.985, "shadow_as_background": 0.97,
           "hull_kept": 0.97, "hull_kept_true_masks": 0.99}


@dataclass(frozen=True)
class VariantScore:
    variant: str
    size: tuple[int, int]
    frames: int
    hull_kept_true_masks: float
    by_method: dict[str, dict[str, float]]


#: The methods scored: each shadow test over all cameras, the views' test with the hull's second look, and the
#: views' test within each client's pair.
METHODS = (*SHADOW_METHODS, "views_hull", "views_trim", "client_views")


def masks_by_method(take: Take, method: str, params: SegmentParams):
    """(frame, masks (C, H, W)) of the take with ``method`` (a :data:`METHODS` name)."""
    if method in ("views_hull", "views_trim"):
        look = ShadowParams(hull_refine=True) if method == "views_hull" else ShadowParams(hull_trim=True)
        return segment_take(take, params=replace(params, shadows="views"), shadow_params=look)
    if method != "client_views":
        return segment_take(take, params=replace(params, shadows=method))
    groups = default_client_views(take.rig)
    streams = [segment_take(take, params=replace(params, shadows="views"), cameras=g) for g in groups]
    return ((items[0][0], np.concatenate([m for _, m in items])) for items in zip(*streams))


def score_take_methods(take: Take, methods: Sequence[str] = METHODS,
                       params: SegmentParams | None = None) -> tuple[float, dict[str, dict[str, float]]]:
    """(true-mask hull kept, {method: figures}) of one take, each method's masks scored frame by frame."""
    frames = hull_frames(take)
    true_hull = hull_counts(take, true_mask_frames(take, frames), frames=frames)
    base = params if params is not None else SegmentParams()
    by_method: dict[str, dict[str, float]] = {}
    for method in methods:
        tally, kept = tally_silhouettes(take, masks_by_method(take, method, base), keep=set(frames))
        figures = {r.name: float(r.value) for r in tally.rows()}
        figures["hull_kept"] = hull_counts(take, iter(kept), frames=frames).kept_fraction
        by_method[method] = figures
    return true_hull.kept_fraction, by_method


def matrix_takes(variants: Sequence[str] | None = None, *, size: tuple[int, int] = (320, 240), frames: int = 60,
                 cache: str | Path | None = None, progress: Callable[[str, int, int], None] | None = None
                 ) -> Iterator[tuple[str, Take]]:
    """(variant, take) for each variant (default: all of :data:`MATRIX`), rendered once into the take cache;
    ``progress(variant, done, total)`` before each and ``progress("", total, total)`` at the end. Raises ValueError
    naming an unknown variant before rendering any."""
    names = list(MATRIX) if variants is None else list(variants)
    unknown = [n for n in names if n not in MATRIX]
    if unknown:
        raise ValueError(f"unknown appearance variant {unknown[0]!r}; known: {', '.join(MATRIX)}")
    for i, name in enumerate(names):
        if progress is not None:
            progress(name, i, len(names))
        yield name, Take(cached_take(matrix_settings(name, size=size, frames=frames), cache))
    if progress is not None:
        progress("", len(names), len(names))


def run_matrix(variants: Sequence[str] | None = None, *, size: tuple[int, int] = (320, 240), frames: int = 60,
               cache: str | Path | None = None, methods: Sequence[str] = METHODS,
               progress: Callable[[str, int, int], None] | None = None) -> list[VariantScore]:
    """Render (cached) and score each variant; ``progress(variant, done, total)`` before each."""
    scores = []
    for name, take in matrix_takes(variants, size=size, frames=frames, cache=cache, progress=progress):
        true_kept, by_method = score_take_methods(take, methods)
        scores.append(VariantScore(variant=name, size=size, frames=take.truth.n_frames,
                                   hull_kept_true_masks=true_kept, by_method=by_method))
    return scores


def matrix_rows(scores: Sequence[VariantScore]) -> list[Row]:
    """JSON rows named ``<variant>.<method>.<figure>`` and ``<variant>.hull_kept_true_masks``, then per method the
    median over variants of the IoU and the worst variant's figures."""
    rows: list[Row] = []
    for s in scores:
        note = f"{MATRIX_NOTES.get(s.variant, '')}; {s.size[0]}x{s.size[1]}, {s.frames} frames"
        rows.append(Row(f"{s.variant}.hull_kept_true_masks", s.hull_kept_true_masks, "fraction", note))
        for method, figures in s.by_method.items():
            for key, _ in COLUMNS:
                rows.append(Row(f"{s.variant}.{method}.{key}", figures[key], "fraction"))
    if scores:
        for method in scores[0].by_method:
            for key, _ in COLUMNS:
                values = [s.by_method[method][key] for s in scores]
                rows.append(Row(f"matrix.{method}.{key}_median", float(np.median(values)), "fraction",
                                f"median over {len(scores)} variants"))
                worst = int(np.argmin(values))
                rows.append(Row(f"matrix.{method}.{key}_worst", values[worst], "fraction", scores[worst].variant))
    return rows


def format_table(scores: Sequence[VariantScore]) -> str:
    """One line per variant: the true-mask hull, then each method's figures; figures under target marked ``*``."""
    if not scores:
        return "no variants scored"
    methods = list(scores[0].by_method)
    width = max(len(s.variant) for s in scores + [VariantScore("median", (0, 0), 0, 0.0, {})])
    head = f"{'variant':<{width}}  {'true hull':>9}"
    for method in methods:
        head += "  | " + "  ".join(f"{title:>9}" for _, title in COLUMNS) + f"  [{method}]"
    lines = [head]

    def cell(key: str, value: float) -> str:
        mark = "*" if value < TARGETS.get(key, -1.0) else " "
        return f"{value:8.3f}{mark}"

    for s in scores:
        line = f"{s.variant:<{width}}  {cell('hull_kept_true_masks', s.hull_kept_true_masks)}"
        for method in methods:
            line += "  | " + "  ".join(cell(key, s.by_method[method][key]) for key, _ in COLUMNS)
        lines.append(line)
    line = f"{'median':<{width}}  {np.median([s.hull_kept_true_masks for s in scores]):8.3f} "
    for method in methods:
        line += "  | " + "  ".join(f"{np.median([s.by_method[method][k] for s in scores]):8.3f} "
                                   for k, _ in COLUMNS)
    lines.append(line)
    lines.append("* below the issue's target (IoU 0.92, band 0.985, shadow 0.97, hull kept 0.97, true hull 0.99)")
    return "\n".join(lines)
