"""The body refined from the motion: what the init pose cannot show (METHOD.md step 7, beyond the paper).

In the init pose the limbs are straight, so neither the elbow nor the knee shows where it splits its chain, and the
hip joints hide inside the trousers: :func:`vhcap.fitter.body.estimate_body` takes those from anthropometric ratios of
stature, which miss a long-legged or a short-legged person by several centimetres. Once the person moves, the hull
shows them: a thigh hung from a hip joint that is too low, or a knee placed too far down the chain, leaves part of the
layer-2 volume samples of a bent leg outside the hull.

:func:`refine_body` fits a sample of the recording's frames (those after the init pose, at an even stride) with
candidate bodies and keeps, one dimension after another, the candidate whose bent limbs fill the hull best:

- ``pelvis_shift``: the pelvis moved down the torso's axis (the torso longer and the legs shorter by the same amount,
  since the init pose's straight legs fix the hip-to-ankle distance as the leg's length);
- ``leg_share``: the thigh's share of the leg;
- ``hip_half_width``;
- ``shoulder_half_width`` (the arm's length shrinks by as much as the shoulder moves out: the init pose's horizontal
  arms fix the shoulder-to-wrist span);
- ``arm_share``: the upper arm's share of the arm.

The score of a candidate is the mean, over the sampled frames and the limbs of its group (legs or arms), of the fraction
of the limb's volume samples inside the hull (:attr:`vhcap.fitter.fit.FitResult.filled`), counted only in the frames
where the first fit found that limb bent: a straight limb scores alike for every split (and for the pelvis and the
splits, clearly bent: :attr:`RefineParams.clear_bend`, since a slight bend hides in the hull's phantom volume). A visual
hull holds the body and more (the phantom volume the cameras cannot carve away), so the fill is one-sided: it rises
while a candidate moves the limb into the body's volume, then levels off and creeps on through the phantom volume around
it, and its peak lies beyond the truth (on the tall body through ``vhcap process``: the truth at -5.9 cm, the fill still
rising at the search's edge, -8 cm). Each dimension's value is therefore where the rise levels off: walking from the
init pose's value towards the best candidate, the first point within :attr:`RefineParams.plateau` of the way from the
init value's fill to the best (``plateau`` 0: the parabola's peak through the best candidate and its neighbours, as
before).
Its uncertainty is the standard deviation of that value over bootstrap resamples of the frames, with a quarter voxel
added in quadrature for the hull's own error. A dimension the motion does not show (a flat score, a fill still rising
at the search's edge, or an uncertainty over the search's step) keeps the init pose's value, and the log says why.
"""

from __future__ import annotations

import dataclasses
import logging
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import numpy.typing as npt

from vhcap.fitter.body import BodyDims
from vhcap.fitter.fit import FitParams, Fitter
from vhcap.formats.grid import VoxelGrid

log = logging.getLogger(__name__)

#: The refined quantities, the limbs (LIMB_NAMES indices) whose fill scores them, and their search grid: offsets from
#: the init pose's value (metres) or absolute shares.
_SEARCH = (
    ("pelvis_shift", (2, 3), np.linspace(-0.08, 0.08, 9)),
    ("leg_share", (2, 3), np.linspace(0.44, 0.56, 7)),
    ("hip_half_width", (2, 3), np.linspace(-0.04, 0.04, 5)),
    ("shoulder_half_width", (0, 1), np.linspace(-0.06, 0.06, 7)),
    ("arm_share", (0, 1), np.linspace(0.47, 0.59, 7)),
)
#: The quantities searched again in the second round (the legs' two interact: a lower pelvis and a longer thigh both
#: move the knee down).
_SECOND_ROUND = ("pelvis_shift", "leg_share")
#: The quantities scored only on frames where the limb clearly bends (:attr:`RefineParams.clear_bend`); the widths
#: are told by any bend.
_CLEAR_BEND = ("arm_share", "pelvis_shift", "leg_share")
#: Which body fields each refined quantity moves (a user-fixed field keeps its quantity out of the search).
MOVES = {
    "pelvis_shift": ("torso", "thigh", "shin"),
    "leg_share": ("thigh", "shin"),
    "hip_half_width": ("hip_half_width",),
    "shoulder_half_width": ("shoulder_half_width", "upper_arm", "forearm"),
    "arm_share": ("upper_arm", "forearm"),
}


@dataclass(frozen=True)
class RefineParams:
    frames: int = 72  # frames sampled at an even stride over the motion after the init pose
    eval_frames: int = 36  # of those, the ones where a group's limbs bend, fitted per candidate
    max_voxels: int = 40_000_000  # frames x voxels kept decoded at once (bounds the memory at fine grids)
    min_bent_frames: int = 8  # a group's limbs must be found bent in this many sampled frames to be refined
    bootstrap: int = 200
    rounds: int = 2  # passes over the quantities (the second over _SECOND_ROUND only)
    seed: int = 0
    #: A quantity moves only when its best candidate fills the bent limbs' samples better than the init pose's value
    #: by this fraction. A visual hull's phantom volume and the features' bias shift a flat score's peak by a few
    #: centimetres: measured on the studio body through vhcap process, +3.2 cm for a gain of 0.006, where real errors
    #: of 4-6 cm gained 0.010 (a short-legged body, 2026-12-18), 0.042 (the tall one) and 0.09 (exact occupancy).
    #: Since the clear-bend scoring (session 11, 320x240): wrong moves of the studio body's pelvis gained 0.002-0.008
    #: (mix and step takes), the real corrections 0.029-0.082 (tall, child, long_torso, mix and step); 0.008 let the
    #: step take's 0.008 through (2.7 cm the wrong way). A threshold between them, chosen on those takes: read it as
    #: such.
    min_gain: float = 0.012
    #: The same gate for the shoulders' width. An arm raised and bent (a wave) swings about the shoulder joint, and
    #: thin arms seen against the background by every camera leave little phantom volume about them, so the fill is
    #: near 1 for every candidate and a real error gains less: measured through vhcap process, shoulders 4.0 cm too
    #: narrow (the broad body) gained 0.0036 and 2.7 cm too wide (the child) 0.0056, where the bodies whose
    #: shoulders the ratio put within 1.5 cm gained 0.000-0.0011, and a take that only steps 0.000.
    min_gain_shoulders: float = 0.003
    #: The pelvis and the splits are scored only on frames where the limb clearly bends: its end nearer its root than
    #: this fraction of its length (a knee or elbow bent by 50 degrees or more). A slightly bent limb puts its
    #: middle joint barely off the root-end line and inside the hull's phantom volume (the knee's filled concavity,
    #: the gap between a hanging arm and the torso), whichever body is tried: on a stepping take such arms moved the
    #: split 3 cm the wrong way, and such legs the studio body's pelvis 4.4 cm (MPJPE 2.95 cm; 2.12 without them).
    clear_bend: float = 0.9
    #: On those frames the arms' split moves on the shoulders' smaller gain: measured through vhcap process, splits
    #: 2.0 cm (the studio body) and 2.8 cm (the heavy one) off gained 0.004 and 0.003 on the wave's bent arms.
    min_gain_split: float = 0.003
    #: The value is where the fill's rise levels off: the first point, walking from the init pose's value towards
    #: the best candidate, within this fraction of the way from the init value's fill to the best. A visual hull
    #: holds the body, so a limb's samples fill it more as the limb moves into the body's volume, and then hardly
    #: change while it moves on through the hull's phantom volume around it: the fill's peak lies beyond the
    #: truth (see the module docstring). 0: the parabola's peak through the best candidate.
    plateau: float = 0.1
    #: The torso's samples in the candidates' fits (:attr:`vhcap.fitter.torso.TorsoParams.span`), whatever the
    #: fit's own: the samples near the pelvis, which steady the fit's torso, move the pelvis's candidates with it
    #: (live jumping jacks: the pelvis refined 4 cm low, MPJPE 3.30 -> 3.92 cm with the fit's span).
    torso_span: tuple[float, float] = (0.15, 0.85)


@dataclass(frozen=True)
class Refinement:
    """What :func:`refine_body` found: the body, each refined field's uncertainty (1 sd, metres) and, per
    quantity, its value, uncertainty and a note (why it was not refined, when it was not)."""

    body: BodyDims
    uncertainty: dict[str, float]
    quantities: dict[str, tuple[float, float, str]] = field(default_factory=dict)
    frames: int = 0
    gains: dict[str, float] = field(default_factory=dict)  # per searched quantity: the best fill less the init's


def _apply(base: BodyDims, values: dict[str, float]) -> BodyDims:
    """The candidate body for quantity ``values`` (missing ones at the base body's own, :func:`_current`)."""
    v = {name: values.get(name, _current(base, name)) for name in MOVES}
    leg = base.thigh + base.shin - v["pelvis_shift"]
    arm = base.upper_arm + base.forearm - v["shoulder_half_width"]
    return dataclasses.replace(
        base, torso=base.torso + v["pelvis_shift"], thigh=v["leg_share"] * leg, shin=(1.0 - v["leg_share"]) * leg,
        hip_half_width=base.hip_half_width + v["hip_half_width"],
        shoulder_half_width=base.shoulder_half_width + v["shoulder_half_width"],
        upper_arm=v["arm_share"] * arm, forearm=(1.0 - v["arm_share"]) * arm)


#: Each limb's root and end joints (vhcap.JOINT_NAMES indices), in LIMB_NAMES order: shoulders to wrists, hips to
#: ankles.
_LIMB_ROOTS, _LIMB_ENDS = (3, 6, 9, 12), (5, 8, 11, 14)
_STATE = ("torso_angles", "theta", "was_bent", "limb_dir", "limb_bend", "previous")


def _fill(body: BodyDims, grid: VoxelGrid, params: FitParams, hulls, features, confidence, *,
          states: list[dict] | None = None, keep_states: bool = False
          ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.bool_], list[dict], npt.NDArray[np.float64]]:
    """Per frame and limb: the fraction of volume samples in the hull, and whether the limb is bent. Frames are
    fitted in sequence; with ``states`` each starts from the fitter's state that the sequence had before it (so a
    candidate body meets every frame as the whole fit would, with its torso turned and its limbs' last twist),
    and ``keep_states`` returns those states; last, each limb's reach (root to end over its full length)."""
    fitter = Fitter(body, grid, params)
    filled = np.zeros((len(hulls), 4))
    bent = np.zeros((len(hulls), 4), bool)
    reach = np.ones((len(hulls), 4))
    full = np.array([body.arm, body.arm, body.leg, body.leg])
    kept: list[dict] = []
    for i, (occ, feats, conf) in enumerate(zip(hulls, features, confidence)):
        if states is not None:
            for name, value in states[i].items():
                setattr(fitter, name, value.copy() if isinstance(value, np.ndarray) else value)
        elif keep_states:
            kept.append({name: (v.copy() if isinstance(v := getattr(fitter, name), np.ndarray) else v)
                         for name in _STATE})
        r = fitter.fit_frame(occ, feats, conf)
        filled[i], bent[i] = r.filled, r.bent
        reach[i] = np.linalg.norm(r.joints[list(_LIMB_ENDS)] - r.joints[list(_LIMB_ROOTS)], axis=1) / full
    return filled, bent, kept, reach


def _current(body: BodyDims, name: str) -> float:
    """A quantity's value in ``body`` itself (offsets are 0, shares the body's own)."""
    if name == "leg_share":
        return body.thigh / (body.thigh + body.shin)
    if name == "arm_share":
        return body.upper_arm / (body.upper_arm + body.forearm)
    return 0.0


def _peak(grid_values: npt.NDArray[np.float64], scores: npt.NDArray[np.float64]) -> float:
    """The best value: a parabola's vertex through the best score and its two neighbours (the grid's end if the
    best is there)."""
    k = int(np.argmax(scores))
    if k == 0 or k == len(scores) - 1:
        return float(grid_values[k])
    y0, y1, y2 = scores[k - 1], scores[k], scores[k + 1]
    denom = y0 - 2.0 * y1 + y2
    step = grid_values[k + 1] - grid_values[k]
    offset = 0.5 * (y0 - y2) / denom if denom < 0 else 0.0
    return float(grid_values[k] + np.clip(offset, -0.5, 0.5) * step)


def _plateau_start(grid_values: npt.NDArray[np.float64], scores: npt.NDArray[np.float64], current: float,
                   fraction: float) -> float | None:
    """Where the score, walked from ``current`` towards its best candidate, first comes within ``fraction`` of the
    way from the current value's score to the best (linear between candidates); None when only the best candidate
    itself gets there at the search's edge (no plateau seen inside the search)."""
    k = int(np.argmax(scores))
    s_cur = float(np.interp(current, grid_values, scores))
    threshold = scores[k] - fraction * (scores[k] - s_cur)
    step = 1 if grid_values[k] > current else -1
    i = int(np.searchsorted(grid_values, current, side="right" if step > 0 else "left")) - (0 if step > 0 else 1)
    prev_v, prev_s = current, s_cur
    while 0 <= i < len(grid_values):
        if scores[i] >= threshold:
            if i in (0, len(grid_values) - 1) and fraction > 0:
                return None  # reached only at the search's edge: the rise may go on beyond it
            t = (threshold - prev_s) / (scores[i] - prev_s) if scores[i] > prev_s else 1.0
            return float(prev_v + np.clip(t, 0.0, 1.0) * (grid_values[i] - prev_v))
        prev_v, prev_s = float(grid_values[i]), float(scores[i])
        i += step
    return None


def _estimate(grid_values: npt.NDArray[np.float64], scores: npt.NDArray[np.float64], start: float,
              params: RefineParams) -> float | None:
    """A quantity's value from its candidates' scores: where the fill's rise from ``start`` levels off
    (:func:`_plateau_start`, with ``params.plateau``), or with ``plateau`` 0 the parabola's peak (None at the
    search's edge)."""
    if params.plateau > 0:
        return _plateau_start(grid_values, scores, start, params.plateau)
    k = int(np.argmax(scores))
    return None if k in (0, len(scores) - 1) else _peak(grid_values, scores)


def refine_body(body: BodyDims, grid: VoxelGrid, hull_of: Callable[[int], npt.NDArray[np.bool_] | None],
                features3d: npt.ArrayLike, confidence3d: npt.ArrayLike, *, init_frames: int, fps: float,
                fit_params: FitParams | None = None, params: RefineParams | None = None,
                fixed: Sequence[str] = (), progress: Callable[[int, int], None] | None = None) -> Refinement:
    """Refine ``body`` (the init pose's estimate) from the frames after the init pose (see the module docstring).

    ``hull_of(f)`` returns frame f's hull (bool of ``grid.shape``, or None); ``features3d`` (F, 5, 3) and
    ``confidence3d`` (F, 5) are the recording's. ``fixed``: body fields the user gave, which stay as they are."""
    params = params or RefineParams()
    feats = np.asarray(features3d, np.float64)
    conf = np.asarray(confidence3d, np.float64)
    n_total = len(feats)
    budget = max(1, min(params.frames, params.max_voxels // max(grid.n_voxels, 1)))
    motion = np.arange(init_frames, n_total)
    quantities: dict[str, tuple[float, float, str]] = {}
    if len(motion) < params.min_bent_frames:
        note = f"only {len(motion)} frames after the init pose"
        return Refinement(body, {}, {name: (0.0, float("nan"), note) for name, _, _ in _SEARCH}, 0)
    stride = max(1, len(motion) // budget)
    chosen = motion[::stride][:budget]
    hulls = []
    for f in chosen:  # copied one by one: hull_of may decode into one scratch array
        h = hull_of(int(f))
        hulls.append(None if h is None else h.copy())
    # The candidates are scored without the knees' limit and without straightening the legs: a knee flipped into the
    # standing leg's volume fills its samples whichever body is tried, and the limit then moves the score's plateau,
    # not its peak (measured on the tall body: the peak went from -4.7 cm to the search's edge); the score and its
    # gate were measured without either. Nor do they exchange the sides (FitParams.side_swap_gain): on frames a
    # stride apart, with each candidate's state restarted, the exchange's evidence is too thin (measured: it crossed
    # the heavy body's feet in the walking clip's first seconds and moved its legs' refinement). Their torsos take
    # RefineParams.torso_span.
    fit_params = fit_params or FitParams()
    fit_params = dataclasses.replace(fit_params, fps=fps / stride, knee_limit_deg=0.0, straighten_ratio=1.0,
                                     side_swap_gain=0.0,
                                     torso=dataclasses.replace(fit_params.torso, span=params.torso_span))
    sub_feats, sub_conf = feats[chosen], conf[chosen]

    _, bent0, states, reach0 = _fill(body, grid, fit_params, hulls, sub_feats, sub_conf, keep_states=True)
    # Candidates are fitted on the frames where their limbs bend, each from the first pass's state before it, and
    # without the motion filter, which would smooth across the gaps.
    candidate_params = dataclasses.replace(fit_params, filter=dataclasses.replace(fit_params.filter, enabled=False))
    fixed = set(fixed)
    values: dict[str, float] = {}
    plan = [q for r in range(params.rounds) for q in _SEARCH if r == 0 or q[0] in _SECOND_ROUND]
    per_frame: dict[str, tuple[npt.NDArray[np.float64], npt.NDArray[np.float64], float]] = {}
    gains: dict[str, float] = {}
    total = sum(len(g) for _, _, g in plan)
    done = 0
    for name, limbs, values_grid in plan:
        if name in gains and name not in values:  # refused in the first round: not searched again
            done += len(values_grid)
            continue
        mask = bent0[:, list(limbs)]
        if name in _CLEAR_BEND:  # told only where the chain clearly bends (see RefineParams.clear_bend)
            mask = mask & (reach0[:, list(limbs)] < params.clear_bend)
        rows = np.flatnonzero(mask.any(axis=1))
        if len(rows) > params.eval_frames:  # spread over the motion
            rows = rows[np.unique(np.linspace(0, len(rows) - 1, params.eval_frames).round().astype(int))]
        if set(MOVES[name]) & fixed:
            quantities[name] = (values.get(name, 0.0), 0.0, "fixed by the user")
            done += len(values_grid)
            continue
        if len(rows) < params.min_bent_frames:
            quantities[name] = (values.get(name, 0.0), float("nan"),
                                f"the limbs bend in only {int(mask.any(axis=1).sum())} of {len(chosen)} sampled "
                                "frames")
            done += len(values_grid)
            continue
        mask = mask[rows]
        frame_scores = np.zeros((len(values_grid), len(rows)))  # per candidate: sum of fills over bent limbs
        for c, v in enumerate(values_grid):
            filled, *_ = _fill(_apply(body, {**values, name: float(v)}), grid, candidate_params,
                               [hulls[i] for i in rows], sub_feats[rows], sub_conf[rows],
                               states=[states[i] for i in rows])
            frame_scores[c] = np.where(mask, filled[:, list(limbs)], 0.0).sum(axis=1)
            done += 1
            if progress is not None:
                progress(done, total)
        counts = mask.sum(axis=1).astype(np.float64)
        scores = frame_scores.sum(axis=1) / counts.sum()
        k = int(np.argmax(scores))
        log.debug("body refined from the motion: %s candidates %s fill %s", name,
                  " ".join(f"{v:+.3f}" for v in values_grid), " ".join(f"{s:.4f}" for s in scores))
        if name not in gains:  # leaving the init pose's value must pay: the gate, in the first round only
            current = _current(body, name)
            on_grid = np.flatnonzero(np.isclose(values_grid, current, rtol=0.0, atol=1e-9))
            if on_grid.size:  # already fitted as a candidate
                current_score = float(scores[on_grid[0]])
            else:
                filled, *_ = _fill(_apply(body, {**values, name: current}), grid, candidate_params,
                                   [hulls[i] for i in rows], sub_feats[rows], sub_conf[rows],
                                   states=[states[i] for i in rows])
                current_score = float(np.where(mask, filled[:, list(limbs)], 0.0).sum() / counts.sum())
            gains[name] = float(scores[k]) - current_score
            gate = {"shoulder_half_width": params.min_gain_shoulders,
                    "arm_share": params.min_gain_split}.get(name, params.min_gain)
            if gains[name] < gate:
                quantities[name] = (current, float("nan"), f"no clear gain ({gains[name]:+.3f} of the samples at "
                                    f"{values_grid[k]:+.3f}); kept the init pose's value")
                continue
        start = _current(body, name)  # the rise is walked from the init pose's value in every round
        best = _estimate(values_grid, scores, start, params)
        if best is None:
            # The hull does not tell this dimension within the search (a visual hull fattened between the arms and
            # the torso, say, or a fill that still rises at the search's edge), so the init pose's value stays.
            values.pop(name, None)
            per_frame.pop(name, None)
            quantities[name] = (float(values_grid[k]), float("nan"),
                                f"the fill still rises at the search's edge ({values_grid[k]:+.3f}); kept the init "
                                "pose's value")
            continue
        values[name] = best
        per_frame[name] = (frame_scores, counts, start)
        quantities[name] = (best, float("nan"), "")
    if progress is not None:
        progress(total, total)
    rng = np.random.default_rng(params.seed)
    for name, (frame_scores, counts, start) in list(per_frame.items()):
        values_grid = next(g for n, _, g in _SEARCH if n == name)
        picks = []
        for _ in range(params.bootstrap):
            idx = rng.integers(0, len(counts), len(counts))
            resampled = frame_scores[:, idx].sum(axis=1) / max(counts[idx].sum(), 1.0)
            pick = _estimate(values_grid, resampled, start, params)
            picks.append(float(values_grid[int(np.argmax(resampled))]) if pick is None else pick)
        sd = float(np.std(picks))
        step = float(values_grid[1] - values_grid[0])
        if sd > step:
            values.pop(name)
            quantities[name] = (float(np.mean(picks)), sd, f"uncertain (+-{sd:.3f} over a {step:.3f} grid); kept the "
                                "init pose's value")
        else:
            quantities[name] = (values[name], sd, "")
    refined = _apply(body, values) if values else body
    accepted = {name: quantities[name] for name in values}
    uncertainty = _field_uncertainty(refined, accepted, systematic=0.25 * float(grid.voxel_size.mean()))
    for name, (value, sd, note) in quantities.items():
        log.info("body refined from the motion: %s %.3f +- %.3f (fill gain %+.3f) %s", name, value, sd,
                 gains.get(name, float("nan")), note)
    return Refinement(refined, uncertainty, quantities, len(chosen), gains)


def _field_uncertainty(refined: BodyDims, quantities: dict[str, tuple[float, float, str]], *,
                       systematic: float) -> dict[str, float]:
    """Each moved field's uncertainty (1 sd, metres) from its quantities' (shares converted by the chain's length),
    combined in quadrature where several quantities move one field, and with ``systematic`` (the hull's own error,
    which resampling the frames does not show: a quarter voxel)."""
    leg, arm = refined.thigh + refined.shin, refined.upper_arm + refined.forearm
    var: dict[str, float] = {}

    def add(name: str, sd: float) -> None:
        var[name] = var.get(name, 0.0) + sd * sd

    for name, (_, sd, _) in quantities.items():
        if not np.isfinite(sd):
            continue
        if name == "pelvis_shift":
            for f in ("torso", "thigh", "shin"):
                add(f, sd if f == "torso" else sd * (getattr(refined, f) / leg))
        elif name == "leg_share":
            add("thigh", sd * leg)
            add("shin", sd * leg)
        elif name == "arm_share":
            add("upper_arm", sd * arm)
            add("forearm", sd * arm)
        elif name == "shoulder_half_width":
            add("shoulder_half_width", sd)
            add("upper_arm", sd * refined.upper_arm / arm)
            add("forearm", sd * refined.forearm / arm)
        else:
            add(name, sd)
    return {k: float(np.sqrt(v + systematic ** 2)) for k, v in var.items()}
