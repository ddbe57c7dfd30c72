"""``vhcap eval --matrix --features``: head, hands and feet scored on every look of the studio's appearance matrix.

Each variant of :data:`vhcap.synth.appearance.MATRIX` is rendered once into the take cache (the same takes as the
silhouette matrix, :mod:`vhcap.tools.matrix`) and run through the offline path a user runs on recorded videos
(``vhcap process``: :func:`vhcap.stages.segment.segment_take`, then :func:`vhcap.stages.features.track_take`), with
vhcap's own silhouettes or, as a diagnostic, the true ones. Per variant: how the init pose was labelled (the front
pair's decomposition, the hull, or the refusal and its reason), the views tracked, the 3D features' error against the
truth's part centres (median, p95; per part) and the frames x parts lost. Issue 16's targets: labelled on every
variant, lost <= 2 %, median <= 2.5 cm, p95 <= 7 cm, the head within 2 cm.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from vhcap import LOST, PART_NAMES
from vhcap.console import Row
from vhcap.formats.take import Take
from vhcap.stages.features import FeatureParams, track_take
from vhcap.stages.segment import segment_take
from vhcap.stages.shadow import ShadowParams
from vhcap.synth.appearance import MATRIX_NOTES
from vhcap.tools.matrix import matrix_takes

#: Issue 16's targets per variant: (figure, bound, True when the figure must stay at or below the bound).
TARGETS = {"lost_fraction": 0.02, "err_cm_median": 2.5, "err_cm_p95": 7.0, "head_err_cm_median": 2.0}
#: The part groups of the table's per-part columns.
GROUPS = (("head", (0,)), ("hands", (1, 2)), ("feet", (3, 4)))
MASKS = ("segmentation", "truth")


@dataclass(frozen=True)
class FeatureScore:
    variant: str
    size: tuple[int, int]
    frames: int
    masks: str
    started: str  # "decomposition", "hull" or "refused"
    views_tracked: int
    figures: dict[str, float] = field(default_factory=dict)  # lost_fraction, err_cm_median, err_cm_p95, <part>_...
    reason: str = ""  # the refusal's message
    #: Per view (rig order), how its parts were told apart: i the HSV intervals, l the skin learned against the
    #: clothes, g the silhouette's extremities, - not tracked.
    models: str = ""


def score_take_features(take: Take, *, masks: str = "segmentation", params: FeatureParams | None = None,
                        init_frames: int = 5, shadow_params: ShadowParams | None = None
                        ) -> tuple[str, int, dict[str, float], str, str]:
    """(how the init pose was labelled, views tracked, figures, refusal, models per view: :attr:`FeatureScore.models`)
    of one take on the offline path (``shadow_params``: the segmentation's, as ``vhcap process`` is given them)."""
    if masks == "segmentation":
        mask_sets = segment_take(take, shadow_params=shadow_params)  # as vhcap process segments
    elif masks == "truth":
        silhouettes = take.truth.silhouettes()
        mask_sets = ((f, silhouettes[f].astype(np.uint8)) for f in range(len(silhouettes)))
    else:
        raise ValueError(f"masks must be one of {', '.join(MASKS)}, got {masks!r}")
    try:
        result = track_take(take, mask_sets, params=params, init_frames=init_frames)
    except ValueError as exc:  # GvdError, SkinError, FeatureError, HullPartsError: the pipeline refuses and says why
        return "refused", 0, {}, str(exc), ""
    truth_centres = np.asarray(take.truth["part_centres"][: len(result.points)], np.float64)
    error_cm = np.linalg.norm(result.points - truth_centres, axis=-1) * 100.0  # (F, 5), nan where lost
    figures = {"lost_fraction": float((result.status == LOST).mean())}
    finite = error_cm[np.isfinite(error_cm)]
    figures["err_cm_median"] = float(np.median(finite)) if len(finite) else float("nan")
    figures["err_cm_p95"] = float(np.percentile(finite, 95)) if len(finite) else float("nan")
    for k, name in enumerate(PART_NAMES):
        e = error_cm[:, k][np.isfinite(error_cm[:, k])]
        figures[f"{name}_err_cm_median"] = float(np.median(e)) if len(e) else float("nan")
    for group, parts in GROUPS:
        e = error_cm[:, list(parts)]
        e = e[np.isfinite(e)]
        figures[f"{group}_err_cm_median"] = float(np.median(e)) if len(e) else float("nan")
        figures[f"{group}_err_cm_p95"] = float(np.percentile(e, 95)) if len(e) else float("nan")
    started = "hull" if result.init.decompositions is None else "decomposition"
    views = sum(s is not None for s in result.init.skins)
    models = "".join("-" if s is None else {"intervals": "i", "learned": "l", "geometry": "g"}.get(s.kind, "?")
                     for s in result.init.skins)
    return started, views, figures, "", models


def run_feature_matrix(variants: Sequence[str] | None = None, *, size: tuple[int, int] = (320, 240),
                       frames: int = 60, cache: str | Path | None = None, masks: Sequence[str] = ("segmentation",),
                       params: FeatureParams | None = None,
                       progress: Callable[[str, int, int], None] | None = None) -> list[FeatureScore]:
    """Render (cached) and score each variant with each mask source (``params``: the tracker's, default its
    defaults); ``progress(variant, done, total)`` before each."""
    bad = [m for m in masks if m not in MASKS]
    if bad:
        raise ValueError(f"unknown mask source {bad[0]!r}; known: {', '.join(MASKS)}")
    scores = []
    for name, take in matrix_takes(variants, size=size, frames=frames, cache=cache, progress=progress):
        for source in masks:
            started, views, figures, reason, models = score_take_features(take, masks=source, params=params)
            scores.append(FeatureScore(variant=name, size=size, frames=take.truth.n_frames, masks=source,
                                       started=started, views_tracked=views, figures=figures, reason=reason,
                                       models=models))
    return scores


def _misses(figures: dict[str, float]) -> list[str]:
    return [key for key, bound in TARGETS.items() if not figures.get(key, np.nan) <= bound]


def feature_matrix_rows(scores: Sequence[FeatureScore]) -> list[Row]:
    """JSON rows ``<variant>.features_<masks>.<figure>`` (``started`` 1 decomposition, 2 hull, 0 refused), then per
    mask source the variants labelled and the medians over the labelled variants."""
    code = {"refused": 0, "decomposition": 1, "hull": 2}
    rows: list[Row] = []
    for s in scores:
        prefix = f"{s.variant}.features_{s.masks}"
        note = f"{MATRIX_NOTES.get(s.variant, '')}; {s.size[0]}x{s.size[1]}, {s.frames} frames"
        rows.append(Row(f"{prefix}.started", code[s.started], "", f"{s.started}: {s.reason}" if s.reason else note))
        rows.append(Row(f"{prefix}.views_tracked", s.views_tracked, "views",
                        f"per camera: {s.models} (i intervals, l learned skin, g extremities, - none)"
                        if s.models else ""))
        for key, value in s.figures.items():
            rows.append(Row(f"{prefix}.{key}", value, "fraction" if key == "lost_fraction" else "cm"))
    for source in dict.fromkeys(s.masks for s in scores):
        mine = [s for s in scores if s.masks == source]
        labelled = [s for s in mine if s.started != "refused"]
        rows.append(Row(f"matrix.features_{source}.labelled", len(labelled), "variants", f"of {len(mine)}"))
        rows.append(Row(f"matrix.features_{source}.on_target", sum(not _misses(s.figures) for s in labelled),
                        "variants", f"of {len(mine)}: labelled, lost, median, p95 and head within issue 16's targets"))
        for key in ("err_cm_median", "err_cm_p95", "lost_fraction", "head_err_cm_median"):
            values = [s.figures[key] for s in labelled]
            if values:
                rows.append(Row(f"matrix.features_{source}.{key}_median", float(np.nanmedian(values)),
                                "fraction" if key == "lost_fraction" else "cm",
                                f"median over the {len(values)} labelled variants"))
    return rows


def format_feature_table(scores: Sequence[FeatureScore]) -> str:
    """One line per variant and mask source; figures outside issue 16's targets marked ``*``; refusals with why."""
    if not scores:
        return "no variants scored"
    width = max(len(s.variant) for s in scores)
    columns = [("lost", "lost_fraction"), ("median", "err_cm_median"), ("p95", "err_cm_p95"),
               ("head", "head_err_cm_median"), ("hands", "hands_err_cm_median"), ("feet", "feet_err_cm_median"),
               ("feet p95", "feet_err_cm_p95")]
    lines = [f"{'variant':<{width}}  {'masks':<12}  {'start':<13}  {'views':>6}  "
             + "  ".join(f"{t:>8}" for t, _ in columns)]
    refusals = []
    for s in scores:
        line = f"{s.variant:<{width}}  {s.masks:<12}  {s.started:<13}  {s.models or '-':>6}  "
        if s.started == "refused":
            refusals.append(f"  {s.variant} ({s.masks}): {s.reason}")
            lines.append(line + "  ".join(f"{'-':>8}" for _ in columns))
            continue
        cells = []
        for _, key in columns:
            value = s.figures[key]
            mark = "*" if key in TARGETS and not value <= TARGETS[key] else " "
            cells.append(f"{100 * value:7.1f}%{mark}" if key == "lost_fraction" else f"{value:7.2f}{mark}")
        lines.append(line + " ".join(cells))
    for source in dict.fromkeys(s.masks for s in scores):
        mine = [s for s in scores if s.masks == source]
        labelled = [s for s in mine if s.started != "refused"]
        on = sum(not _misses(s.figures) for s in labelled)
        lines.append(f"{source}: {len(labelled)} of {len(mine)} variants labelled, {on} within every target")
    lines.append("* outside issue 16's targets (lost 2 %, median 2.5 cm, p95 7 cm, head 2 cm); errors in cm against "
                 "the truth's part centres; views: per camera, the parts by the HSV intervals (i), the skin learned "
                 "against the clothes (l), the silhouette's extremities (g), not tracked (-)")
    if refusals:
        lines.append("refused:")
        lines.extend(refusals)
    return "\n".join(lines)
