"""Fit a whole recording offline and write the fitter's files (``vhcap-fit``'s work, without the command line).

Outputs in the folder given (METHOD.md step 11):

- ``pose.bvh``: the skeleton and per-frame rotations (convention: :mod:`vhcap.fitter.skeleton`);
- ``joints.npz``: ``joints`` (F, 15, 3) world metres, ``joint_names`` (:data:`vhcap.JOINT_NAMES`), ``valid``
  (F, 15) bool, ``frame_index`` (F,), ``fps``, ``theta`` (F, 4) the layer-2 twists (``limb_names``), ``bent`` (F, 4),
  ``torso_angles`` (F, 3) yaw/pitch/roll radians, ``features`` (F, 5, 3) the filtered features, ``init_frames``,
  ``format_version`` 1;
- ``body.toml``: the body dimensions used (:mod:`vhcap.fitter.body`);
- ``fit.rrd``: a rerun recording of the hull, the features and the skeleton over time (:mod:`vhcap.fitter.view`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np
import numpy.typing as npt

from vhcap import JOINT_NAMES, PART_NAMES
from vhcap.fitter.body import BodyDims, BodyEstimate, detect_init_frames, estimate_body_report, write_body
from vhcap.fitter.fit import FitParams, FitResult, Fitter, measure_yaw_offset
from vhcap.fitter.layer2 import LIMB_NAMES
from vhcap.fitter.refine import RefineParams, refine_body
from vhcap.fitter.skeleton import rest_skeleton, to_bvh
from vhcap.fitter.view import write_rrd
from vhcap.formats.bvh import write_bvh
from vhcap.formats.files import atomic_path, load_npz
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import Recording

log = logging.getLogger(__name__)

JOINTS_FORMAT_VERSION = 1


@dataclass(frozen=True)
class FitOutput:
    """A fitted recording (F frames)."""

    body: BodyDims
    body_source: str
    init_frames: int
    fps: float
    frame_index: npt.NDArray[np.int64]  # (F,)
    joints: npt.NDArray[np.float64]  # (F, 15, 3)
    valid: npt.NDArray[np.bool_]  # (F, 15)
    global_rotations: npt.NDArray[np.float64]  # (F, B, 3, 3)
    pelvis: npt.NDArray[np.float64]  # (F, 3)
    theta: npt.NDArray[np.float64]  # (F, 4)
    bent: npt.NDArray[np.bool_]  # (F, 4)
    torso_angles: npt.NDArray[np.float64]  # (F, 3)
    features: npt.NDArray[np.float64]  # (F, 5, 3)
    fps_source: str = ""  # where ``fps`` came from (see recording_fps)
    body_uncertainty: dict = field(default_factory=dict)  # field -> 1 sd, metres
    body_sources: dict = field(default_factory=dict)  # field -> vhcap.fitter.body.SOURCES


def _is_rate(value) -> bool:
    """A frame rate as a recording's settings (JSON) hold one: a number above 0, not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value > 0


def recording_fps(recording: Recording, fps: float | None = None) -> tuple[float, str]:
    """The frame rate the recording's frames were taken at, and where it comes from: ``fps`` when given (``vhcap-fit
    --fps``), else the cameras' rate the server recorded (``camera_fps``), else the server's fixed trigger rate
    (``--fps``), else the median interval of its triggers. The last follows the server's pace, not the cameras', so
    the same frames would be fitted otherwise on a busier machine: it is a last resort, and said to be one."""
    if fps is not None:
        if not (np.isfinite(fps) and fps > 0):
            raise ValueError(f"--fps must be a frame rate above 0, got {fps!r}")
        return float(fps), "given"
    settings = recording.settings
    if _is_rate(settings.get("camera_fps")):
        return float(settings["camera_fps"]), str(settings.get("camera_fps_source", "the cameras"))
    if _is_rate(settings.get("fps")):
        return float(settings["fps"]), "the server's trigger rate (--fps)"
    t = recording["trigger_time"]
    steps = np.diff(t[np.isfinite(t)])
    steps = steps[steps > 0]
    rate = float(1.0 / np.median(steps)) if steps.size else 30.0
    log.warning("%s records no camera frame rate: using the server's trigger intervals, %.2f fps, which follow its "
                "pace rather than the cameras'; give the cameras' rate with --fps", recording.path, rate)
    return rate, "the server's trigger intervals (no camera rate recorded)"


def body_from_recording(recording: Recording, grid: VoxelGrid, init_frames: int | None = None, *,
                        fixed: dict[str, float] | None = None) -> tuple[BodyDims, int]:
    """The body estimated from the recording's init-pose frames, and their count (from the recording's settings,
    else detected: :func:`vhcap.fitter.body.detect_init_frames`)."""
    estimate, init_frames = init_body_of(recording, grid, init_frames, fixed=fixed)
    return estimate.body, init_frames


def init_body_of(recording: Recording, grid: VoxelGrid, init_frames: int | None = None, *,
                 fixed: dict[str, float] | None = None) -> tuple[BodyEstimate, int]:
    """:func:`body_from_recording` with the estimate's uncertainties and sources."""
    feats = recording["features3d"]
    if init_frames is None:
        given = recording.settings.get("init_frames")
        init_frames = int(given) if isinstance(given, int) and given > 0 else detect_init_frames(feats)
    init_frames = max(1, min(init_frames, recording.n_frames))
    hulls = [h for h in _leading_hulls(recording, init_frames) if h is not None]
    return estimate_body_report(feats[:init_frames], hulls, grid, fixed=fixed), init_frames


def _leading_hulls(recording: Recording, n: int) -> list[npt.NDArray[np.bool_] | None]:
    """The hulls of the recording's first ``n`` frames, each its own array (None where a frame has none)."""
    scratch = np.empty(recording.grid.shape, bool)
    return [None if (h := recording.hull(f, out=scratch)) is None else h.copy()
            for f in range(min(n, recording.n_frames))]


def fit_recording(recording: Recording, *, body: BodyDims | None = None, params: FitParams | None = None,
                  init_frames: int | None = None, progress: Callable[[int, int], None] | None = None,
                  frames: slice | None = None, fps: float | None = None, refine: RefineParams | bool = True,
                  fixed: dict[str, float] | None = None,
                  refine_progress: Callable[[int, int], None] | None = None) -> FitOutput:
    """Fit every frame of ``recording`` (or ``frames``); the body is estimated from the init pose unless given, and
    then refined from the motion (:mod:`vhcap.fitter.refine`; ``refine=False`` skips it, a
    :class:`~vhcap.fitter.refine.RefineParams` tunes it). ``fixed``: body values the user measured, kept as given.
    The frame rate (the motion filter's, and the BVH's frame time) is :func:`recording_fps`'s."""
    grid = recording.grid
    fps, fps_source = recording_fps(recording, fps)
    log.info("%s: %g fps, from %s", recording.path, fps, fps_source)
    params = params or FitParams()
    if params.fps != fps:
        params = replace(params, fps=fps)
    uncertainty: dict[str, float] = {}
    sources: dict[str, str] = {}
    if body is None:
        estimate, init_frames = init_body_of(recording, grid, init_frames, fixed=fixed)
        body, uncertainty, sources = estimate.body, dict(estimate.uncertainty), dict(estimate.sources)
        source = f"estimated from init frames 0..{init_frames - 1} of {recording.path}"
        params = with_yaw_offset(params, recording, body, init_frames)
        if refine is not False:
            scratch = np.empty(grid.shape, bool)
            refined = refine_body(
                body, grid, lambda f: recording.hull(f, out=scratch), recording["features3d"],
                recording["confidence3d"], init_frames=init_frames, fps=fps, fit_params=params,
                params=refine if isinstance(refine, RefineParams) else None,
                fixed=sorted(name for name, s in sources.items() if s == "given"), progress=refine_progress)
            if refined.uncertainty:
                body = refined.body
                uncertainty.update(refined.uncertainty)
                sources.update({name: "refined" for name in refined.uncertainty})
                source += f", refined from {refined.frames} frames of its motion"
    else:
        source = "given"
        init_frames = init_frames or 0
        if init_frames:
            params = with_yaw_offset(params, recording, body, init_frames)
    fitter = Fitter(body, grid, params)
    indices = range(recording.n_frames)[frames] if frames is not None else range(recording.n_frames)
    results: list[FitResult] = []
    scratch = np.empty(grid.shape, bool)
    feats, conf = recording["features3d"], recording["confidence3d"]
    for i, f in enumerate(indices):
        occ = recording.hull(f, out=scratch)
        results.append(fitter.fit_frame(occ, feats[f], conf[f]))
        if progress is not None:
            progress(i + 1, len(indices))
    return FitOutput(
        body=body, body_source=source, init_frames=int(init_frames), fps=fps, fps_source=fps_source,
        frame_index=np.asarray(recording["frame_index"])[list(indices)],
        joints=np.stack([r.joints for r in results]), valid=np.stack([r.valid for r in results]),
        global_rotations=np.stack([r.global_rotations for r in results]),
        pelvis=np.stack([r.pelvis for r in results]), theta=np.stack([r.theta for r in results]),
        bent=np.stack([r.bent for r in results]), torso_angles=np.stack([r.torso_angles for r in results]),
        features=np.stack([r.features for r in results]), body_uncertainty=uncertainty, body_sources=sources,
    )


def with_yaw_offset(params: FitParams, recording: Recording, body: BodyDims, init_frames: int) -> FitParams:
    """``params`` with the hull's skew of the torso's yaw measured on the recording's init pose
    (:func:`vhcap.fitter.fit.measure_yaw_offset`), or unchanged where the init pose does not show it."""
    if not params.torso.fit or params.torso.yaw_offset_deg:
        return params  # no torso search, or an offset given
    hulls = _leading_hulls(recording, init_frames)
    offset = measure_yaw_offset(body, recording.grid, params, hulls, recording["features3d"][:len(hulls)],
                                recording["confidence3d"][:len(hulls)])
    if offset is None:
        log.info("%s: the init pose does not show the hull's skew of the torso's yaw (hands not spread); none "
                 "applied", recording.path)
        return params
    log.info("%s: the hull's skew of the torso's yaw, measured on the init pose against the hands' line: %+.1f "
             "degrees", recording.path, offset)
    return replace(params, torso=replace(params.torso, yaw_offset_deg=offset))


def write_joints(path: str | Path, fit: FitOutput) -> None:
    path = Path(path)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(
            tmp, format_version=np.int64(JOINTS_FORMAT_VERSION), joints=fit.joints,
            joint_names=np.array(JOINT_NAMES), valid=fit.valid, frame_index=fit.frame_index,
            fps=np.float64(fit.fps), theta=fit.theta, bent=fit.bent, limb_names=np.array(LIMB_NAMES),
            torso_angles=fit.torso_angles, features=fit.features, part_names=np.array(PART_NAMES),
            init_frames=np.int64(fit.init_frames))


def read_joints(path: str | Path) -> dict[str, np.ndarray]:
    """Read ``joints.npz``; ValueError naming the file and field."""
    path = Path(path)
    arrays = load_npz(path, version=JOINTS_FORMAT_VERSION, required=("joints", "joint_names", "valid"))
    if tuple(str(n) for n in arrays["joint_names"]) != JOINT_NAMES:
        raise ValueError(f"{path}: joint_names are not vhcap's vocabulary")
    return arrays


def write_outputs(out_dir: str | Path, fit: FitOutput, recording: Recording | None = None, *,
                  bvh_unit: float = 0.01, rerun: bool = True) -> dict[str, Path]:
    """Write pose.bvh, joints.npz, body.toml (and fit.rrd) into ``out_dir``; returns their paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"bvh": out / "pose.bvh", "joints": out / "joints.npz", "body": out / "body.toml"}
    bvh = to_bvh(rest_skeleton(fit.body), fit.global_rotations, fit.pelvis, frame_time=1.0 / fit.fps, unit=bvh_unit)
    write_bvh(paths["bvh"], bvh)
    write_joints(paths["joints"], fit)
    write_body(paths["body"], fit.body, comment=fit.body_source, uncertainty=fit.body_uncertainty,
               sources=fit.body_sources)
    if rerun and recording is not None:
        paths["rrd"] = out / "fit.rrd"
        write_rrd(paths["rrd"], recording, fit)
    return paths
