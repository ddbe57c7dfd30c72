"""The fitter's figures: ``vhcap eval`` rows on a synthetic take, ``vhcap bench fit`` rows.

The headline is the user's offline path, :func:`vhcap.tools.process.process_take` (what ``vhcap process`` runs, with no
truth: segmentation, hulls, :class:`vhcap.stages.features.FeatureTracker`, the fit with the body measured from the
init pose), run once by :func:`user_path` and scored against the truth by :func:`score_user` (rows ``user_*``) and
:func:`score_fit_tracked` (rows ``*_tracked``, with the same features on hulls of the true silhouettes beside them).

Diagnostics, apart from the stages before the fitter: :func:`score_fit` fits hulls carved from the take's true
silhouettes and the truth's features (head centre, hand and foot skin centroids) with :data:`EVAL_NOISE_M` of noise
per axis and :data:`EVAL_LOSS_RATE` of each part's frames lost in bursts (:mod:`vhcap.tools.synthetic`).

Errors are over the frames after the init pose and the joints the fit marks valid.
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from vhcap import JOINT_NAMES, PART_NAMES
from vhcap.console import Row
from vhcap.fitter.body import BodyDims
from vhcap.fitter.fit import REST_BEND, REST_DIR, FitParams, Fitter
from vhcap.fitter.layer2 import SEARCH_LOCAL, Layer2Params, fit_limbs
from vhcap.fitter.run import fit_recording
from vhcap.fitter.torso import fit_torso
from vhcap.formats.grid import VoxelGrid, floor_box
from vhcap.formats.recording import read_recording
from vhcap.stages.features import track_take
from vhcap.synth.body import BodyShape
from vhcap.synth.motions import procedural_motion
from vhcap.synth.studio import studio_rig
from vhcap.tools.process import Processed, process_take
from vhcap.tools.score_body import DIMENSIONS, body_rows
from vhcap.tools.synthetic import body_frames, recording_from_take
from vhcap.tools.timing import best_ms

EVAL_NOISE_M = 0.01
EVAL_LOSS_RATE = 0.02
ELBOWS_KNEES = ("l_elbow", "r_elbow", "l_knee", "r_knee")
#: PCK's threshold: a joint within this of the truth counts as right.
PCK_M = 0.05


def _errors(fit, truth) -> tuple[np.ndarray, np.ndarray]:
    """(F', 15) errors in metres over the frames after the init pose, and their validity."""
    start = truth.init_frames
    err = np.linalg.norm(fit.joints[start:] - truth.joints[start: len(fit.joints)], axis=-1)
    valid = fit.valid[start:] & np.isfinite(err)
    return err, valid


def _mean(err: np.ndarray, valid: np.ndarray, joints=None) -> float:
    if joints is not None:
        idx = [JOINT_NAMES.index(n) for n in joints]
        err, valid = err[:, idx], valid[:, idx]
    return float(err[valid].mean() * 100) if valid.any() else float("nan")


def score_fit(take, *, features=None, confidence=None, noise_m: float = EVAL_NOISE_M,
               loss_rate: float = EVAL_LOSS_RATE) -> list[Row]:
    truth = take.truth
    d = FitParams()
    what = (f"hulls from the true silhouettes; truth features, {noise_m * 100:g} cm noise per axis, "
            f"{loss_rate * 100:g} % lost" if features is None else "hulls from the true silhouettes; given features")
    with tempfile.TemporaryDirectory(prefix="vhcap-fit-eval-") as tmp:
        path = recording_from_take(take, Path(tmp) / "recording.npz", features=features, confidence=confidence,
                                   noise_m=noise_m, loss_rate=loss_rate)
        rec = read_recording(path)
        t0 = time.perf_counter()
        fit = fit_recording(rec, params=d)
        seconds = time.perf_counter() - t0
        variants = {
            "no_layer2": fit_recording(rec, params=replace(d, twist_search=False)),
            "upright": fit_recording(rec, params=replace(d, torso=replace(d.torso, fit=False))),
        }
        clean = None
        if features is None and (noise_m > 0 or loss_rate > 0):
            clean_path = recording_from_take(take, Path(tmp) / "clean.npz")
            clean = fit_recording(read_recording(clean_path), params=d)
    err, valid = _errors(fit, truth)
    rows = [
        Row("mpjpe_cm", _mean(err, valid), "cm", f"all 15 joints; {what}"),
        Row("elbow_knee_err_cm", _mean(err, valid, ELBOWS_KNEES), "cm", "elbows and knees, with the layer-2 twist"),
    ]
    e2, v2 = _errors(variants["no_layer2"], truth)
    rows += [
        Row("mpjpe_cm_no_layer2", _mean(e2, v2), "cm", "no twist search: elbows/knees bent the rest way"),
        Row("elbow_knee_err_cm_no_layer2", _mean(e2, v2, ELBOWS_KNEES), "cm", "the same, elbows and knees"),
    ]
    e3, v3 = _errors(variants["upright"], truth)
    rows.append(Row("mpjpe_cm_upright_torso", _mean(e3, v3), "cm", "the paper's layer 1: torso upright, facing front"))
    if clean is not None:
        ec, vc = _errors(clean, truth)
        rows.append(Row("mpjpe_cm_clean_features", _mean(ec, vc), "cm", "truth features without noise or losses"))
        rows.append(Row("elbow_knee_err_cm_clean_features", _mean(ec, vc, ELBOWS_KNEES), "cm"))
    for j, name in enumerate(JOINT_NAMES):
        rows.append(Row(f"fit_err_cm_{name}", _mean(err[:, j:j + 1], valid[:, j:j + 1]), "cm"))
    rows.append(Row("fit_valid_fraction", float(valid.mean()) if valid.size else 0.0, "fraction",
                    "joints marked valid after the init pose"))
    rows.append(Row("fit_offline_fps", len(fit.joints) / seconds, "fps", "whole recording, this machine"))
    rows += _body_rows(fit.body, truth)
    return rows


def _pelvis_aligned_errors(fit, truth) -> tuple[np.ndarray, np.ndarray]:
    """Like :func:`_errors` with the pelvis subtracted from the fitted and the true joints of each frame; the pelvis
    itself (0 by construction) and the joints of frames whose fitted pelvis is not valid are left out."""
    start, p = truth.init_frames, JOINT_NAMES.index("pelvis")
    ours = fit.joints[start:]
    true = truth.joints[start: len(fit.joints)]
    err = np.linalg.norm((ours - ours[:, p: p + 1]) - (true - true[:, p: p + 1]), axis=-1)
    valid = fit.valid[start:] & fit.valid[start:, p: p + 1] & np.isfinite(err)
    valid[:, p] = False
    return err, valid


UserPath = Processed | Exception


def user_path(take) -> UserPath:
    """:func:`vhcap.tools.process.process_take` on ``take`` (into a scratch folder, without fit.rrd; the files are gone
    afterwards, the arrays kept), or the ``ValueError`` with which a stage refused it (an ``ImportError``: an optional
    dependency missing)."""
    with tempfile.TemporaryDirectory(prefix="vhcap-process-eval-") as tmp:
        try:
            # track_take looked up here, at the call: the tests stand a truth-fed tracker in for it.
            return process_take(take, tmp, rerun=False, track=track_take)
        except (ImportError, ValueError) as exc:
            return exc


USER_ROWS = ("user_mpjpe_cm", "user_pa_mpjpe_cm", "user_pck5", "user_elbow_knee_err_cm",
             *(f"user_joint_err_cm_{name}" for name in JOINT_NAMES), "user_fps",
             *(f"user_body_err_cm_{name}" for name in (*DIMENSIONS, "worst")))


def score_user(take, processed: UserPath | None = None) -> list[Row]:
    """The user's path (:func:`user_path`, run here unless given) against the truth: rows :data:`USER_ROWS`, NaN
    saying why when a stage refused the take."""
    processed = user_path(take) if processed is None else processed
    if isinstance(processed, Exception):
        return [Row(name, float("nan"), "", f"failed: {processed}") for name in USER_ROWS]
    truth, fit = take.truth, processed.fit
    err, valid = _errors(fit, truth)
    pa_err, pa_valid = _pelvis_aligned_errors(fit, truth)
    within = (err < PCK_M) & valid
    what = (f"vhcap process: our silhouettes, hulls {processed.grid.shape[0]}^3, FeatureTracker, the fit; "
            f"{err.shape[0]} frames after the init pose, no truth used")
    rows = [
        Row("user_mpjpe_cm", _mean(err, valid), "cm", f"all 15 joints; {what}"),
        Row("user_pa_mpjpe_cm", _mean(pa_err, pa_valid), "cm",
            "pelvis-aligned: the pelvis subtracted from the fitted and the true joints per frame; 14 joints"),
        Row("user_pck5", float(within.sum() / max(err.size, 1)), "fraction",
            f"joints within {PCK_M * 100:g} cm of the truth; a joint not valid counts as outside"),
        Row("user_elbow_knee_err_cm", _mean(err, valid, ELBOWS_KNEES), "cm", "elbows and knees"),
    ]
    for j, name in enumerate(JOINT_NAMES):
        e = err[:, j][valid[:, j]]
        rows.append(Row(f"user_joint_err_cm_{name}", float(np.median(e) * 100) if e.size else float("nan"), "cm",
                        "median" if j == 0 else ""))
    rows.append(Row("user_fps", processed.frames_per_second, "fps",
                    f"{processed.n_frames} frames, videos in to files out, this machine "
                    f"({processed.seconds['total']:.1f} s; a first run after an install or a change to a kernel "
                    f"includes compiling it)"))
    return rows + _body_rows(fit.body, truth, prefix="user_", uncertainty=fit.body_uncertainty)


TRACKED_ROWS = ("mpjpe_cm_tracked", "elbow_knee_err_cm_tracked", "mpjpe_cm_tracked_true_hulls",
                "elbow_knee_err_cm_tracked_true_hulls", "fit_valid_fraction_tracked")


def score_fit_tracked(take, processed: UserPath | None = None) -> list[Row]:
    """The fit on the real pipeline's inputs: the user's path (:func:`user_path`, run here unless given; its masks,
    hulls and :func:`vhcap.stages.features.track_take`'s features, the body estimated from them). Also the same
    features on hulls of the true silhouettes, to tell the segmentation's share from the tracker's. NaN rows, saying
    why, when a stage refuses the take."""
    truth = take.truth
    processed = user_path(take) if processed is None else processed
    if isinstance(processed, Exception):
        return [Row(name, float("nan"), "", f"failed: {processed}") for name in TRACKED_ROWS]
    fit = processed.fit
    n = min(processed.n_frames, truth.n_frames)
    features = np.full((truth.n_frames, len(PART_NAMES), 3), np.nan)
    confidence = np.zeros((truth.n_frames, len(PART_NAMES)))
    features[:n], confidence[:n] = processed.features3d[:n], processed.confidence3d[:n]
    with tempfile.TemporaryDirectory(prefix="vhcap-fit-eval-") as tmp:
        true_hulls = recording_from_take(take, Path(tmp) / "tracked_true_hulls.npz", features=features,
                                         confidence=confidence, n_frames=n, grid=processed.grid)
        fit_true_hulls = fit_recording(read_recording(true_hulls), params=FitParams())
    err, valid = _errors(fit, truth)
    e2, v2 = _errors(fit_true_hulls, truth)
    return [
        Row("mpjpe_cm_tracked", _mean(err, valid), "cm", "all 15 joints; the user's path (vhcap process): "
            "vhcap.stages.segment masks, their hulls and the FeatureTracker's features; the body estimated from them"),
        Row("elbow_knee_err_cm_tracked", _mean(err, valid, ELBOWS_KNEES), "cm", "the same, elbows and knees"),
        Row("mpjpe_cm_tracked_true_hulls", _mean(e2, v2), "cm", "tracked features, hulls of the true silhouettes "
            "(init pose from the truth)"),
        Row("elbow_knee_err_cm_tracked_true_hulls", _mean(e2, v2, ELBOWS_KNEES), "cm"),
        Row("fit_valid_fraction_tracked", float(valid.mean()) if valid.size else 0.0, "fraction",
            "joints marked valid after the init pose (the tracker's lost parts make them invalid)"),
    ]


def _body_rows(body, truth, **kwargs) -> list[Row]:
    """The estimated body against the synthetic body's true dimensions (:func:`vhcap.tools.score_body.body_rows`,
    which ``kwargs`` go to); none for a truth that cannot say them."""
    try:
        return body_rows(body, truth, **kwargs)
    except (KeyError, ValueError):  # a truth without the head ellipsoid (an older take)
        return []


# -- bench ------------------------------------------------------------------------------------------------------------


def bench_rows() -> list[Row]:
    """Per-frame fitting times on the true occupancy of a waving body (64^3 over the server's box)."""
    lo, hi = floor_box(studio_rig())
    grid = VoxelGrid(np.array(lo), np.array(hi), 64)
    shape = BodyShape()
    poses = procedural_motion("wave", 30.0, 40, shape)[::4]
    occupancies, features = body_frames(poses, shape, grid)
    body = BodyDims()
    d = FitParams()
    counter = [0]

    def frame_fn(fitter):
        def run():
            k = counter[0] % len(poses)
            counter[0] += 1
            fitter.fit_frame(occupancies[k], features[k])
        return run

    layer1 = Fitter(body, grid, replace(d, twist_search=False, torso=replace(d.torso, fit=False)))
    layer1_ms = best_ms(frame_fn(layer1))
    full = Fitter(body, grid, d)
    frame_ms = best_ms(frame_fn(full))
    # Layer 2 alone: all four limbs searched (bent_ratio 1), 256 samples, 15 steps, local search as in the paper.
    p2 = Layer2Params(samples=256, steps=15, bent_ratio=1.0, global_steps=0)
    fitter = Fitter(body, grid, replace(d, layer2=p2))
    fitter.fit_frame(occupancies[0], features[0])
    r_torso, l1 = fitter.layer1(features[0][0], np.zeros(3))
    roots = np.stack([l1[n] for n in ("l_shoulder", "r_shoulder", "l_hip", "r_hip")])
    parts = np.stack([features[0][k] for k in (1, 2, 3, 4)])

    kwargs = dict(roots=roots, parts=parts, side_ref=np.tile(r_torso[:, 0], (4, 1)), part_offsets=fitter.part_offsets,
                  lengths=fitter.lengths, rest_dir=REST_DIR, rest_bend=REST_BEND, theta_prev=np.zeros(4),
                  search=np.full(4, SEARCH_LOCAL, np.int8), was_bent=np.ones(4, bool), samples=fitter.samples,
                  params=p2, torso=(l1["pelvis"], l1["neck"], 0.1))
    layer2_ms = best_ms(lambda: fit_limbs(occupancies[0], grid, **kwargs))
    torso_ms = best_ms(lambda: fit_torso(occupancies[0], grid, features[0][0], fitter.torso_samples, np.zeros(3),
                                         d.torso))
    n_evals = 4 * 15 * 256
    return [
        Row("fit_layer1_ms", layer1_ms, "ms", "layer 1 per frame (upright torso, cosine-law limbs, no search): "
            "filter, rotations, forward kinematics; the paper: ~1 ms"),
        Row("fit_layer2_ms", layer2_ms, "ms", f"layer 2 per frame, 4 limbs x 15 steps x 256 samples "
            f"({n_evals} sample tests); the paper: 800 ms"),
        Row("fit_layer2_fps", 1e3 / layer2_ms, "fps", "target >= 500 on one core"),
        Row("fit_torso_ms", torso_ms, "ms", f"torso orientation search, {d.torso.sweeps} sweeps x 3 angles x "
            f"{d.torso.steps} candidates x {len(fitter.torso_samples)} samples (cylinder and shoulders)"),
        Row("fit_frame_ms", frame_ms, "ms", "the whole default per-frame fit (what vhcap-server --fit runs)"),
        Row("fit_frame_fps", 1e3 / frame_ms, "fps"),
    ]
