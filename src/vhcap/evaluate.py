"""``vhcap eval``: score what the pipeline produces on a take against the take's truth.

Each stage adds a scorer here as it lands (silhouettes, hull, features, calibration, fit). Until then the only rows
check the take itself: that the truth and the videos agree, so that later scores are measured against a sound truth.
"""

from __future__ import annotations

import numpy as np

from vhcap import JOINT_NAMES
from vhcap.console import Row
from vhcap.take import Take

#: Joints that always lie inside the drawn body, so must project inside the true silhouette (METHOD.md's features).
FEATURE_JOINTS = ("head", "l_wrist", "r_wrist", "l_ankle", "r_ankle")


def score_truth(take: Take) -> list[Row]:
    """Self-consistency of a synthetic take: truth joints vs true silhouettes, person size, frame counts."""
    truth = take.truth
    rig = take.rig
    w, h = truth.image_size
    joints = truth.joints
    idx = [JOINT_NAMES.index(n) for n in FEATURE_JOINTS]
    inside = total = 0
    for c, cam in enumerate(rig.cameras):
        masks = truth.silhouettes()[:, c]
        uv = np.round(cam.project(joints[:, idx])).astype(int)  # (F, 5, 2)
        ok = (uv[..., 0] >= 0) & (uv[..., 0] < w) & (uv[..., 1] >= 0) & (uv[..., 1] < h)
        f_idx = np.broadcast_to(np.arange(len(joints))[:, None], ok.shape)
        inside += int(masks[f_idx[ok], uv[..., 1][ok], uv[..., 0][ok]].sum())
        total += int(ok.sum())
    head_top = joints[:, JOINT_NAMES.index("head"), 2] + 0.112
    sil = truth.silhouettes(slice(0, truth.init_frames))
    return [
        Row("truth_features_in_silhouette", inside / max(total, 1), "fraction",
            "head, wrists, ankles projected into the true masks"),
        Row("truth_person_height_m", float(np.median(head_top[: truth.init_frames])), "m", "in the init pose"),
        Row("truth_silhouette_px_init", float(sil.sum(axis=(2, 3)).mean()), "px", "mean area per camera, init pose"),
        Row("truth_frames", float(truth.n_frames), "frames"),
    ]


SCORERS = (score_truth,)


def evaluate(take: Take) -> list[Row]:
    rows: list[Row] = []
    for scorer in SCORERS:
        rows.extend(scorer(take))
    return rows
