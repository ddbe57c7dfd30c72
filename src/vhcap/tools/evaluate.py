"""``vhcap eval``: score what the pipeline produces on a take against the take's truth.

The first rows are the user's offline path (``vhcap process``: :func:`score_user_path`) against the truth; then the
take's own consistency, and each stage's scorer (hull, silhouettes, features) and the truth-fed fit as diagnostics.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterable, Iterator, Sequence
from dataclasses import dataclass, replace

import numpy as np

from vhcap import JOINT_NAMES, PART_NAMES
from vhcap.console import Row
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import STATUS_COMPLETE
from vhcap.formats.take import Take
from vhcap.stages.carve import Carver, build_projection_tables
from vhcap.stages.segment import SegmentParams, segment_take
from vhcap.synth.body import inside_body
from vhcap.tools.score_features import score_features as score_feature_take
from vhcap.tools.score_fit import score_fit as fit_rows
from vhcap.tools.score_fit import score_fit_tracked as fit_tracked_rows
from vhcap.tools.score_fit import score_user, user_path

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


# -- visual hull (METHOD.md step 6) -----------------------------------------------------------------------------

#: The hull scorers' grid: 64^3 over the studio box (2.4 x 2.4 x 2.2 m), the paper's resolution.
HULL_RESOLUTION = 64
#: Frames scored per take, spread evenly over it (each costs one carve and an exact body test).
HULL_MAX_FRAMES = 60


class HullScoreError(ValueError):
    """The hull cannot be scored on this take (missing stage, cameras that do not match the truth)."""


@dataclass(frozen=True)
class HullCounts:
    """Voxel counts summed over the scored frames, at the voxel centres of the scoring grid."""

    body: int  # voxels whose centre lies inside the true body
    kept: int  # of those, the voxels the hull keeps
    hull: int  # voxels in the hull
    frames: int

    @property
    def kept_fraction(self) -> float:
        return self.kept / max(self.body, 1)

    @property
    def excess_ratio(self) -> float:
        """Hull voxels outside the true body per true-body voxel."""
        return (self.hull - self.kept) / max(self.body, 1)


def hull_frames(take: Take, max_frames: int = HULL_MAX_FRAMES) -> list[int]:
    """The frames the hull scorers use: at most ``max_frames``, evenly spread over the take."""
    n = take.truth.n_frames
    return sorted({int(round(f)) for f in np.linspace(0, n - 1, min(n, max_frames))})


def hull_counts(take: Take, masks_by_frame: Iterable[tuple[int, np.ndarray]], *,
                resolution: int = HULL_RESOLUTION, frames: Sequence[int] | None = None,
                sampling: str = "bilinear") -> HullCounts:
    """Carve each frame's masks ((C, H, W), rig camera order) and count against the true body; other frames skipped.

    ``sampling`` is :mod:`vhcap.stages.carve`'s rule for a voxel centre between mask pixels."""

    truth = take.truth
    if tuple(take.rig.names) != truth.camera_names:
        raise HullScoreError(f"{take.root}: rig cameras {list(take.rig.names)} are not the truth's "
                             f"{list(truth.camera_names)}")
    wanted = set(hull_frames(take) if frames is None else frames)
    grid = VoxelGrid.studio(resolution)
    carver = Carver(build_projection_tables(take.rig.cameras, grid, sampling=sampling))
    hull = np.empty(grid.shape, bool)
    body_total = kept = hull_total = scored = 0
    for frame, masks in masks_by_frame:
        if frame not in wanted:
            continue
        carver(masks, out=hull)
        body = _true_body(truth, frame, grid)
        body_total += int(body.sum())
        kept += int((hull & body).sum())
        hull_total += int(hull.sum())
        scored += 1
        wanted.discard(frame)
        if not wanted:
            break
    if scored == 0:
        raise HullScoreError(f"{take.root}: no frame to score the hull on")
    return HullCounts(body=body_total, kept=kept, hull=hull_total, frames=scored)


def _true_body(truth, frame: int, grid) -> np.ndarray:
    """Voxels of ``grid`` whose centre lies inside the true body of ``frame`` (tested only in the body's box)."""
    capsules, ellipsoids = truth["capsules"][frame], truth["ellipsoids"][frame]
    radii = np.concatenate([capsules[:, 6], capsules[:, 6], ellipsoids[:, 12:15].max(axis=1)])[:, None]
    centres = np.concatenate([capsules[:, 0:3], capsules[:, 3:6], ellipsoids[:, 0:3]])
    low, high = (centres - radii).min(axis=0), (centres + radii).max(axis=0)
    shape = np.array(grid.shape)
    first = np.clip(np.floor((low - grid.lower) / grid.voxel_size - 0.5), 0, shape).astype(int)
    stop = np.clip(np.ceil((high - grid.lower) / grid.voxel_size + 0.5), 0, shape).astype(int)
    body = np.zeros(grid.shape, bool)
    axes = [grid.axis_centres(axis)[first[axis]:stop[axis]] for axis in range(3)]
    points_in_world = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    body[first[0]:stop[0], first[1]:stop[1], first[2]:stop[2]] = inside_body(capsules, ellipsoids, points_in_world)
    return body


def true_mask_frames(take: Take, frames: Sequence[int]) -> Iterator[tuple[int, np.ndarray]]:
    for frame in frames:
        yield frame, take.truth.silhouettes(frame)


def _segmented_frames(take: Take, params=None) -> Iterator[tuple[int, np.ndarray]]:
    return segment_take(take, params=params)


def hull_body_voxels_kept_true_masks(take: Take, *, resolution: int = HULL_RESOLUTION,
                                     frames: Sequence[int] | None = None) -> float:
    """Of the voxels whose centre lies inside the true body, the fraction the hull of the *true* masks keeps."""
    frames = hull_frames(take) if frames is None else frames
    return hull_counts(take, true_mask_frames(take, frames), resolution=resolution, frames=frames).kept_fraction


def hull_body_voxels_kept(take: Take, *, resolution: int = HULL_RESOLUTION, frames: Sequence[int] | None = None,
                          params=None) -> float:
    """Of the voxels whose centre lies inside the true body, the fraction the hull of *our* silhouettes keeps."""
    return hull_counts(take, _segmented_frames(take, params), resolution=resolution, frames=frames).kept_fraction


def hull_excess_volume_ratio(take: Take, *, resolution: int = HULL_RESOLUTION,
                             frames: Sequence[int] | None = None) -> float:
    """(hull - true body) / true body in voxels, with the true masks: what the views cannot carve away."""
    frames = hull_frames(take) if frames is None else frames
    return hull_counts(take, true_mask_frames(take, frames), resolution=resolution, frames=frames).excess_ratio


def score_hull(take: Take) -> list[Row]:
    """The visual hull against the true body: what it keeps with the true and with our masks, and its excess."""
    frames = hull_frames(take)
    true = hull_counts(take, true_mask_frames(take, frames), frames=frames)
    nearest = hull_counts(take, true_mask_frames(take, frames), frames=frames, sampling="nearest")
    ours = hull_counts(take, _segmented_frames(take), frames=frames)
    where = f"{HULL_RESOLUTION}^3 voxels over the studio box, {true.frames} frames"
    return [
        Row("hull_body_voxels_kept_true_masks", true.kept_fraction, "fraction", f"true silhouettes; {where}"),
        Row("hull_body_voxels_kept", ours.kept_fraction, "fraction", f"our silhouettes (vhcap.stages.segment); {where}"),
        Row("hull_excess_volume_ratio", true.excess_ratio, "ratio", "(hull - body) / body voxels, true silhouettes"),
        Row("hull_excess_volume_ratio_segmented", ours.excess_ratio, "ratio", "the same with our silhouettes"),
        Row("hull_body_voxels_kept_true_masks_nearest", nearest.kept_fraction, "fraction",
            "true silhouettes sampled at the nearest pixel instead of bilinearly"),
        Row("hull_excess_volume_ratio_nearest", nearest.excess_ratio, "ratio", "the same, nearest-pixel sampling"),
    ]


@dataclass
class SilhouetteTally:
    """Silhouette figures gathered frame by frame: one IoU pair per (frame, camera), shadow pixels summed."""

    iou: list[float]
    band_iou: list[float]
    shadow_pixels: int = 0
    shadow_as_background: int = 0

    @classmethod
    def empty(cls) -> SilhouetteTally:
        return cls(iou=[], band_iou=[])

    def add(self, masks: np.ndarray, true_masks: np.ndarray, true_shadows: np.ndarray) -> None:
        """One frame: ``masks`` (C, H, W) 0/1 against the true silhouettes and cast shadows (C, H, W) bool.

        The band is the pixels within 1 px of the true outline (a 3x3 neighbour on the other side); it is
        don't-care for the band IoU and for the shadow figure."""
        import cv2

        kernel = np.ones((3, 3), np.uint8)
        for ours, true, shadow in zip(np.asarray(masks) != 0, true_masks, true_shadows):
            t8 = true.astype(np.uint8)
            keep = cv2.dilate(t8, kernel) == cv2.erode(t8, kernel)
            union = int(np.count_nonzero(ours | true))
            self.iou.append(np.count_nonzero(ours & true) / union if union else 1.0)
            union = int(np.count_nonzero((ours | true) & keep))
            self.band_iou.append(np.count_nonzero(ours & true & keep) / union if union else 1.0)
            shadow = shadow & keep
            self.shadow_pixels += int(np.count_nonzero(shadow))
            self.shadow_as_background += int(np.count_nonzero(shadow & ~ours))

    def rows(self, prefix: str = "", suffix: str = "", note: str = "") -> list[Row]:
        """The figures as rows named ``{prefix}silhouette_iou_median{suffix}`` and so on."""
        if not self.iou:
            raise ValueError("no frames were scored")
        where = f"{len(self.iou)} frame-camera pairs" + (f"; {note}" if note else "")
        return [
            Row(f"{prefix}silhouette_iou_median{suffix}", float(np.median(self.iou)), "fraction", where),
            Row(f"{prefix}silhouette_iou_p5{suffix}", float(np.percentile(self.iou, 5)), "fraction",
                "worst 5 % of frame-camera pairs"),
            Row(f"{prefix}silhouette_band_iou_median{suffix}", float(np.median(self.band_iou)), "fraction",
                "pixels within 1 px of the true outline are don't-care"),
            Row(f"{prefix}silhouette_band_iou_p5{suffix}", float(np.percentile(self.band_iou, 5)), "fraction",
                "worst 5 % of frame-camera pairs"),
            Row(f"{prefix}shadow_as_background{suffix}", self.shadow_as_background / max(self.shadow_pixels, 1),
                "fraction", f"of {self.shadow_pixels} true cast-shadow pixels outside the 1-px band"),
        ]


def tally_silhouettes(take: Take, masks_by_frame: Iterable[tuple[int, np.ndarray]], *,
                      keep: Collection[int] = ()) -> tuple[SilhouetteTally, list[tuple[int, np.ndarray]]]:
    """Every frame's masks ((C, H, W), rig camera order) against the truth, up to the truth's last frame; and the
    (frame, masks) of the frames in ``keep`` (for the hull scorers)."""
    truth = take.truth
    tally = SilhouetteTally.empty()
    kept: list[tuple[int, np.ndarray]] = []
    for frame, masks in masks_by_frame:
        if frame >= truth.n_frames:
            break
        tally.add(masks, truth.silhouettes(frame), truth.shadows(frame))
        if frame in keep:
            kept.append((frame, masks))
    return tally, kept


def score_silhouettes(take: Take) -> list[Row]:
    """Our silhouettes (vhcap.stages.segment, default parameters: the views' shadow test) against the true ones, every
    frame and camera; then the same with the paper's shadow test (``paper_`` rows)."""
    truth = take.truth
    if tuple(take.rig.names) != truth.camera_names:
        raise ValueError(f"{take.root}: rig cameras {list(take.rig.names)} are not the truth's "
                         f"{list(truth.camera_names)}")
    w, h = truth.image_size
    rows: list[Row] = []
    for prefix, params in (("", SegmentParams()), ("paper_", replace(SegmentParams(), shadows="paper"))):
        tally, _ = tally_silhouettes(take, segment_take(take, params=params))
        rows += tally.rows(prefix=prefix, note=f"{w}x{h}, shadows: {params.shadows}")
    return rows


def score_user_path(take: Take) -> list[Row]:
    """The user's offline path (:func:`vhcap.tools.process.process_take`, what ``vhcap process`` runs) once, scored
    against the truth: the ``user_*`` rows (MPJPE, pelvis-aligned, PCK, per joint, frames/s), then the ``*_tracked``
    rows of the same run (with its features on hulls of the true silhouettes), then the diagnostic fit on hulls of the
    true silhouettes and truth features with noise and losses (see :mod:`vhcap.tools.score_fit`)."""
    processed = user_path(take)
    return score_user(take, processed) + fit_tracked_rows(take, processed) + fit_rows(take)


def score_features(take: Take) -> list[Row]:
    """Head, hands and feet (issue 5, see :func:`vhcap.tools.score_features.score_features`): GVD labels on the init frames, 2D
    tracking in the front views, 3D parts against ``part_centres`` with and without side views and the filter, joints."""
    return score_feature_take(take)


SCORERS = (score_user_path, score_truth, score_hull, score_silhouettes, score_features)


def evaluate(take: Take, *, progress: Callable[[str, int, int], None] | None = None) -> list[Row]:
    """Every scorer's rows; ``progress(stage, done, total)`` is told before each scorer runs and when all have."""
    rows: list[Row] = []
    for done, scorer in enumerate(SCORERS):
        if progress is not None:
            progress(scorer.__name__.removeprefix("score_"), done, len(SCORERS))
        rows.extend(scorer(take))
    if progress is not None:
        progress("done", len(SCORERS), len(SCORERS))
    return rows


def score_recording(recording, take: Take, *, max_frames: int = HULL_MAX_FRAMES) -> list[Row]:
    """A live recording of a synthetic take against the take's truth: hull and 3D features, frame by frame."""
    truth = take.truth
    grid = recording.grid
    frames = [int(f) for f in recording["frame_index"]]
    if not frames or max(frames) >= truth.n_frames:
        raise HullScoreError(f"{recording.path}: frames {frames[:1]}..{frames[-1:]} do not fit the take's "
                             f"{truth.n_frames} frames")
    scored = sorted({int(round(i)) for i in np.linspace(0, len(frames) - 1, min(len(frames), max_frames))})
    occupancy = np.empty(grid.shape, bool)
    body_total = kept = hull_total = 0
    for i in scored:
        if recording.hull(i, out=occupancy) is None:
            continue
        body = _true_body(truth, frames[i], grid)
        body_total += int(body.sum())
        kept += int((occupancy & body).sum())
        hull_total += int(occupancy.sum())
    complete = float(np.mean(recording["status"] == STATUS_COMPLETE))
    rows = [
        Row("live_frames_complete", complete, "fraction", f"{len(frames)} frames recorded"),
        Row("live_hull_body_voxels_kept", kept / max(body_total, 1), "fraction",
            f"recorded hulls, {grid.shape[0]}^3 over {np.round(grid.lower, 2).tolist()}..{np.round(grid.upper, 2).tolist()}"),
        Row("live_hull_excess_volume_ratio", (hull_total - kept) / max(body_total, 1), "ratio"),
    ]
    features = recording["features3d"]
    if np.isfinite(features).any():
        true_parts = truth["part_centres"][frames]
        err = np.linalg.norm(features - true_parts, axis=-1) * 100
        found = np.isfinite(err)
        rows += [
            Row("live_feature_err_cm_median", float(np.median(err[found])), "cm", "3D features vs true part centres"),
            Row("live_feature_err_cm_p95", float(np.percentile(err[found], 95)), "cm"),
            Row("live_feature_lost_fraction", float(1 - found.mean()), "fraction", ", ".join(PART_NAMES)),
        ]
    return rows
