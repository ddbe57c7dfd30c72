"""The estimated body against a synthetic take's true one, dimension by dimension (issue 17's "body measured from the
init pose").

The true dimensions come from the truth's joints in the init pose (vhcap's convention: hip, knee and ankle joint
centres, the pelvis at the mid-hip, the head at its centre; :mod:`vhcap.synth.body`) and from the head ellipsoid (the
crown). The fitted body's are what its chain puts there: the pelvis height is the head centre's less ``neck_to_head``
and ``torso``, as the fitter hangs the torso from the head.
"""

from __future__ import annotations

import numpy as np

from vhcap import JOINT_NAMES, PART_NAMES
from vhcap.console import Row

J = {name: i for i, name in enumerate(JOINT_NAMES)}

#: The dimensions scored, in the order of the rows.
DIMENSIONS = ("height", "head_top", "neck_to_head", "torso", "pelvis_height", "shoulder_half_width",
              "hip_half_width", "upper_arm", "forearm", "arm", "thigh", "shin", "leg")


def _pair(joints: np.ndarray, a: str, b: str) -> float:
    return 0.5 * sum(float(np.linalg.norm(joints[J[f"{s}_{a}"]] - joints[J[f"{s}_{b}"]])) for s in "lr")


def true_dimensions(truth) -> dict[str, float]:
    """The synthetic body's dimensions (metres) in the take's first frame (the init pose)."""
    joints = np.asarray(truth.joints[0], np.float64)
    head_index = PART_NAMES.index("head")
    ellipsoids = np.asarray(truth["ellipsoids"][0])
    head = ellipsoids[list(np.asarray(truth["ellipsoid_part"])).index(head_index)]
    crown = float(head[2] + head[14])  # upright in the init pose: the local z semi-axis is vertical
    d = {
        "height": crown, "head_top": crown - float(joints[J["head"], 2]),
        "neck_to_head": float(np.linalg.norm(joints[J["head"]] - joints[J["neck"]])),
        "torso": float(np.linalg.norm(joints[J["neck"]] - joints[J["pelvis"]])),
        "pelvis_height": float(joints[J["pelvis"], 2]),
        "shoulder_half_width": 0.5 * float(np.linalg.norm(joints[J["l_shoulder"]] - joints[J["r_shoulder"]])),
        "hip_half_width": 0.5 * float(np.linalg.norm(joints[J["l_hip"]] - joints[J["r_hip"]])),
        "upper_arm": _pair(joints, "shoulder", "elbow"), "forearm": _pair(joints, "elbow", "wrist"),
        "thigh": _pair(joints, "hip", "knee"), "shin": _pair(joints, "knee", "ankle"),
    }
    d["arm"], d["leg"] = d["upper_arm"] + d["forearm"], d["thigh"] + d["shin"]
    return d


def body_dimensions(body, head_height: float) -> dict[str, float]:
    """A :class:`vhcap.fitter.body.BodyDims`'s dimensions, its pelvis hung from a head centre at ``head_height``."""
    d = {name: float(getattr(body, name)) for name in DIMENSIONS if hasattr(body, name)}
    d["pelvis_height"] = head_height - body.neck_to_head - body.torso
    d["arm"], d["leg"] = float(body.arm), float(body.leg)
    return d


def body_rows(body, truth, *, prefix: str = "", uncertainty: dict[str, float] | None = None) -> list[Row]:
    """Rows ``<prefix>body_err_cm_<dimension>``: the estimate less the truth, centimetres, and the worst of them."""
    true = true_dimensions(truth)
    ours = body_dimensions(body, float(truth.joints[0, J["head"], 2]))
    uncertainty = uncertainty or {}
    rows = []
    for name in DIMENSIONS:
        sd = uncertainty.get(name)
        note = f"estimated {ours[name]:.3f} m, true {true[name]:.3f} m"
        if sd is not None:
            note += f", reported +-{sd * 100:.1f} cm"
        rows.append(Row(f"{prefix}body_err_cm_{name}", (ours[name] - true[name]) * 100, "cm", note))
    worst = max(DIMENSIONS, key=lambda n: abs(ours[n] - true[n]))
    rows.append(Row(f"{prefix}body_err_cm_worst", abs(ours[worst] - true[worst]) * 100, "cm", worst))
    return rows
