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

#: What became of a tracked part in a frame: the int8 codes of every per-part status array, for a view's 2D tracker
#: (:attr:`vhcap.stages.track.ViewObservation.status`) and for the 3D motion filter (:mod:`vhcap.stages.motion_filter`,
#: the feature tracker's, the server's predictor's and the fitter's). Only arrays in memory carry them: no file or
#: message vhcap writes stores a status (recording.npz's ``status`` is a frame's completeness, not these).
LOST = 0  #: not found this frame: 2D and 3D positions NaN (the fitter's filter holds the last accepted position)
MEASURED = 1  #: measured this frame: 2D tracked on from the last frame; 3D a measurement the filter accepted
PREDICTED = 2  #: 3D only: no measurement accepted; the position is the filter's prediction, not a measurement
REACQUIRED = 3  #: 2D only: found again by a search after being lost; measured this frame, but trusted less
UNTRACKED = -1  #: 2D only: the view has no tracker (yet): no observation at all
STATUS_NAMES: dict[int, str] = {UNTRACKED: "untracked", LOST: "lost", MEASURED: "measured", PREDICTED: "predicted",
                                REACQUIRED: "reacquired"}
