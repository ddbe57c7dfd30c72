"""vhcap: marker-free human motion capture from a few calibrated cameras.

The house, from the bottom floor up (ARCHITECTURE.md):

- ``vhcap.calib``   cameras, rig files (aniposelib TOML layout), calibration
- ``vhcap.formats`` the files and messages between processes and stages: wire messages, recordings, takes, BVH,
  video in, key files, the voxel grid and its run-length format
- ``vhcap.stages``  the pipeline's stages over arrays: silhouettes, visual hull, head, hands and feet
- ``vhcap.clients`` per-PC camera clients: silhouettes, partial hulls, 2D features
- ``vhcap.server``  merges partial hulls, triangulates features, records, shows live
- ``vhcap.fitter``  fits the two-layer skeleton to a recording, writes BVH
- ``vhcap.viz``     the rerun drawing the server and the fitter share
- ``vhcap.synth``   the synthetic capture studio: renders takes with their truth
- ``vhcap.tools``   demo, eval and the scorers, bench, soak, live helpers, segview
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

#: A camera's frame rate, frames per second: what the live system assumes where nothing says otherwise (a server that
#: triggers as fast as its clients answer, a recording without trigger times, the synthetic studio's default).
CAMERA_FPS = 30.0
