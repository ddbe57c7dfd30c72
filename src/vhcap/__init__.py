"""vhcap: marker-free human motion capture from a few calibrated cameras.

Pipeline (one module or subpackage per stage, files as the interfaces between them):

- ``vhcap.synth``   the synthetic capture studio: renders takes with their truth
- ``vhcap.calib``   cameras, rig files (aniposelib TOML layout), calibration
- ``vhcap.clients`` per-PC camera clients: silhouettes, partial hulls, 2D features
- ``vhcap.server``  merges partial hulls, triangulates features, records
- ``vhcap.fitter``  fits the two-layer skeleton offline, writes BVH
"""

from __future__ import annotations

__version__ = "0.1.0"

#: Joint vocabulary and order used by every file vhcap writes (l = the person's left).
JOINT_NAMES: tuple[str, ...] = (
    "head", "neck", "pelvis",
    "l_shoulder", "l_elbow", "l_wrist",
    "r_shoulder", "r_elbow", "r_wrist",
    "l_hip", "l_knee", "l_ankle",
    "r_hip", "r_knee", "r_ankle",
)

#: The skin-coloured parts tracked in 2D (METHOD.md step 4), in this order everywhere.
PART_NAMES: tuple[str, ...] = ("head", "l_hand", "r_hand", "l_foot", "r_foot")

#: Bones between the joints above, for drawing skeletons.
JOINT_EDGES: tuple[tuple[str, str], ...] = (
    ("head", "neck"), ("neck", "pelvis"),
    ("neck", "l_shoulder"), ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
    ("neck", "r_shoulder"), ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"),
    ("pelvis", "l_hip"), ("l_hip", "l_knee"), ("l_knee", "l_ankle"),
    ("pelvis", "r_hip"), ("r_hip", "r_knee"), ("r_knee", "r_ankle"),
)
