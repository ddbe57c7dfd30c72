"""Contact sheets: a take's cameras (rows) by frames (columns), truth joints drawn over the video frames."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from vhcap import JOINT_EDGES, JOINT_NAMES
from vhcap.formats.take import Take
from vhcap.formats.video import read_video

_J = {n: i for i, n in enumerate(JOINT_NAMES)}
_LEFT, _RIGHT, _MID = (60, 220, 255), (255, 120, 40), (80, 255, 80)  # BGR: person's left yellow, right blue


def _colour(a: str, b: str) -> tuple[int, int, int]:
    if a.startswith("l_") or b.startswith("l_"):
        return _LEFT
    if a.startswith("r_") or b.startswith("r_"):
        return _RIGHT
    return _MID


def draw_skeleton(image: npt.NDArray[np.uint8], joints_uv: npt.NDArray[np.float64], scale: float = 1.0) -> None:
    """Draw joints ``(J, 2)`` pixel (u, v) positions (already multiplied by ``scale``) onto ``image`` in place."""
    thickness = max(1, int(round(scale)))
    for a, b in JOINT_EDGES:
        pa, pb = joints_uv[_J[a]], joints_uv[_J[b]]
        if np.all(np.isfinite([pa, pb])):
            cv2.line(image, tuple(np.round(pa).astype(int)), tuple(np.round(pb).astype(int)), _colour(a, b),
                     thickness, cv2.LINE_AA)
    for name, p in zip(JOINT_NAMES, joints_uv):
        if np.all(np.isfinite(p)):
            cv2.circle(image, tuple(np.round(p).astype(int)), thickness + 1, (0, 0, 255), -1, cv2.LINE_AA)


def contact_sheet(
    take_dir: str | Path, out_png: str | Path, *, n_columns: int = 6, joints: bool = True, scale: float | None = None
) -> Path:
    """Write a PNG (or .jpg): one row per camera, ``n_columns`` frames from the first (init pose) to the last.

    ``scale`` enlarges each frame (default: 2 for images narrower than 400 px, else 1).
    """
    take = Take(Path(take_dir))
    rig = take.rig
    truth = take.truth if take.has_truth else None
    n_frames = truth.n_frames if truth is not None else None
    if n_frames is None:
        cap = cv2.VideoCapture(str(take.video_path(rig.names[0])))
        n_frames = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
        cap.release()
    columns = sorted(set(np.linspace(0, n_frames - 1, n_columns).round().astype(int).tolist()))
    w, h = rig.cameras[0].size
    if scale is None:
        scale = 2.0 if w < 400 else 1.0
    cw, ch = int(w * scale), int(h * scale)
    header = 22
    sheet = np.full((header + len(rig.cameras) * ch, len(columns) * cw, 3), 24, np.uint8)
    for c, cam in enumerate(rig.cameras):
        frames = read_video(take.video_path(cam.name), frames=columns)
        for k, (f, img) in enumerate(zip(columns, frames)):
            cell = cv2.resize(img, (cw, ch), interpolation=cv2.INTER_NEAREST if scale > 1 else cv2.INTER_AREA)
            if joints and truth is not None:
                draw_skeleton(cell, cam.project(truth.joints[f]) * scale, scale)
            label = f"{cam.name}  frame {f}" + ("  (init pose)" if truth is not None and f < truth.init_frames else "")
            cv2.putText(cell, label, (6, ch - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(cell, label, (6, ch - 8), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
            sheet[header + c * ch: header + (c + 1) * ch, k * cw: (k + 1) * cw] = cell
    title = f"{take.root.name}: {len(rig.cameras)} cameras x {len(columns)} frames"
    if truth is not None:
        title += f"  ({truth.n_frames} frames at {truth.fps:g} fps; truth joints drawn: left yellow, right blue)"
    cv2.putText(sheet, title, (6, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (230, 230, 230), 1, cv2.LINE_AA)
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_png), sheet):
        raise OSError(f"{out_png}: could not write the picture (use a .png or .jpg name)")
    return out_png
