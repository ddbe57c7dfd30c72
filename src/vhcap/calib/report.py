"""What a calibration tells the user: figures per camera, a picture per camera, a 3-D view, and truth comparisons.

The picture of a camera is its view of the reference floor frame (or of the first floor frame it saw) with the
detected corners (green), the corners reprojected through the calibrated rig (red) and the world axes drawn from the
origin (x red, y green, z blue, each 0.5 m): if the axes stand on the board's corner and z points straight up, the
calibration is right. The rerun recording shows every camera's frustum over the floor board.
"""

from __future__ import annotations

import json
import logging
import math
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from vhcap.calib.board import Board
from vhcap.calib.calibrate import read_frames
from vhcap.calib.camera import Camera
from vhcap.calib.rig import Rig
from vhcap.console import Row
from vhcap.formats.files import atomic_path, write_text_atomic

log = logging.getLogger(__name__)

AXIS_LENGTH_M = 0.5


# -- comparison with a known rig ------------------------------------------------------------------------------------------


def camera_errors(camera: Camera, truth: Camera) -> dict[str, float]:
    """Focal error (%, worst of fx and fy), principal point error (px), centre error (cm), orientation error (deg)."""
    focal = max(abs(camera.matrix[0, 0] / truth.matrix[0, 0] - 1.0), abs(camera.matrix[1, 1] / truth.matrix[1, 1] - 1.0))
    principal = float(np.linalg.norm(camera.matrix[:2, 2] - truth.matrix[:2, 2]))
    centre = float(np.linalg.norm(camera.centre_in_world - truth.centre_in_world))
    relative = camera.R @ truth.R.T
    angle = math.degrees(float(np.linalg.norm(cv2.Rodrigues(relative)[0])))  # acos(trace) is poor near 0
    return {"focal_pct": 100.0 * focal, "principal_px": principal, "centre_cm": 100.0 * centre, "rotation_deg": angle}


def compare_rigs(rig: Rig, truth: Rig, *, reprojection_rms_px: dict[str, float] | None = None,
                 lenses_only: bool = False) -> list[Row]:
    """Rows of the worst camera's errors against ``truth`` (same world frame, cameras matched by name), then one row
    per camera and figure. ``reprojection_rms_px`` (camera -> RMS) adds ``calib_reproj_rms_px``; ``lenses_only``
    compares focal lengths and principal points only (for a rig whose cameras are not placed)."""
    missing = sorted(set(rig.names) - set(truth.names))
    if missing:
        raise ValueError(f"the true rig has no camera named {missing}; its cameras: {list(truth.names)}")
    for camera in rig.cameras:
        if camera.size != truth[camera.name].size:
            raise ValueError(f"camera {camera.name!r}: calibrated at {camera.size} but the true rig's is "
                             f"{truth[camera.name].size}")
    errors = {camera.name: camera_errors(camera, truth[camera.name]) for camera in rig.cameras}
    specs = (("calib_focal_err_pct", "focal_pct", "%"), ("calib_principal_err_px", "principal_px", "px"),
             ("calib_center_err_cm", "centre_cm", "cm"), ("calib_rotation_err_deg", "rotation_deg", "deg"))
    if lenses_only:
        specs = specs[:2]
    rows = []
    for row_name, key, unit in specs:
        worst = max(errors, key=lambda name: errors[name][key])
        rows.append(Row(row_name, float(errors[worst][key]), unit, f"worst camera: {worst}"))
    if reprojection_rms_px:
        worst = max(reprojection_rms_px, key=reprojection_rms_px.get)
        rows.append(Row("calib_reproj_rms_px", float(reprojection_rms_px[worst]), "px", f"worst camera: {worst}"))
    for name, figures in errors.items():
        for row_name, key, unit in specs:
            rows.append(Row(f"{row_name}_{name}", float(figures[key]), unit))
    return rows


# -- the figures --------------------------------------------------------------------------------------------------------


def summary_rows(calibration) -> list[Row]:
    """Per camera: reprojection RMS, frames used, coverage, floor frames."""
    rows = []
    for s in calibration.cameras:
        rows += [
            Row(f"{s.name}_reproj_rms_px", s.rms_px, "px", "all corners, after bundle adjustment"),
            Row(f"{s.name}_floor_rms_px", s.floor_rms_px, "px", f"floor frames {list(s.floor_frames)}; {s.placed}"),
            Row(f"{s.name}_intrinsic_frames", float(s.intrinsic_frames_used), "frames",
                f"used, of {s.intrinsic_frames_detected} with the board, {s.intrinsic_frames_tried} tried; "
                f"{len(s.rejected)} rejected"),
            Row(f"{s.name}_coverage", s.coverage, "fraction", "image cells (8x6) holding a used corner"),
        ]
    return rows


def lens_rows(intrinsics: dict) -> list[Row]:
    """Per camera: focal lengths, principal point, distortion coefficients, RMS, frames used (OpenCV's calibration on
    the camera's own board views)."""
    rows = []
    for name, lens in intrinsics.items():
        k = lens.matrix
        rows += [
            Row(f"{name}_fx_px", float(k[0, 0]), "px"), Row(f"{name}_fy_px", float(k[1, 1]), "px"),
            Row(f"{name}_cx_px", float(k[0, 2]), "px", f"image {lens.size[0]}x{lens.size[1]}"),
            Row(f"{name}_cy_px", float(k[1, 2]), "px"),
        ]
        rows += [Row(f"{name}_{term}", float(value), "") for term, value in zip(DISTORTION_TERMS, lens.distortions)]
        if lens.frames:
            rows += [
                Row(f"{name}_intrinsics_rms_px", float(lens.rms_px), "px", "the camera's own board views"),
                Row(f"{name}_intrinsic_frames", float(len(lens.frames)), "frames",
                    f"used, of {lens.frames_detected} with the board, {lens.frames_tried} tried"),
                Row(f"{name}_coverage", float(lens.coverage), "fraction", "image cells (8x6) holding a used corner"),
            ]
    return rows


#: The names of vhcap's five distortion coefficients, in OpenCV's order.
DISTORTION_TERMS = ("k1", "k2", "p1", "p2", "k3")


def _lens_document(lens, notes) -> dict:
    return {
        "size": list(lens.size), "fx_px": float(lens.matrix[0, 0]), "fy_px": float(lens.matrix[1, 1]),
        "cx_px": float(lens.matrix[0, 2]), "cy_px": float(lens.matrix[1, 2]),
        "distortions": dict(zip(DISTORTION_TERMS, map(float, lens.distortions))),
        "images": [{"image": note.label, "used": note.used, **({"why_not": note.reason} if note.reason else {})}
                   for note in notes],
    }


def write_lens_report(intrinsics: dict, notes: dict, folder: str | Path) -> Path:
    """``report.json`` of a calibration of lenses only: each camera's lens and each image searched."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    document = {"version": 1, "extrinsics": "missing",
                "cameras": [{"name": name, "intrinsics_rms_px": lens.rms_px, "coverage": lens.coverage,
                             **_lens_document(lens, notes.get(name, ()))} for name, lens in intrinsics.items()]}
    path = folder / "report.json"
    write_text_atomic(path, json.dumps(document, indent=1, allow_nan=True) + "\n")
    return path


def write_report(calibration, folder: str | Path, *, floor_board: Board, rrd: bool = True) -> list[Path]:
    """Write ``report.json``, ``<camera>.png`` per camera and ``rig.rrd`` (if ``rrd``) into ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    document = {
        "version": 1,
        "reference_floor_frame": calibration.reference_frame,
        "warnings": list(calibration.warnings),
        "cameras": [
            {
                "name": s.name, "reproj_rms_px": s.rms_px, "floor_rms_px": s.floor_rms_px,
                "intrinsics_rms_px": s.intrinsics_rms_px, "intrinsic_frames_used": s.intrinsic_frames_used,
                "intrinsic_frames_detected": s.intrinsic_frames_detected,
                "intrinsic_frames_tried": s.intrinsic_frames_tried, "intrinsic_frames": list(calibration.intrinsics[s.name].frames),
                "rejected": list(s.rejected), "coverage": s.coverage, "floor_frames": list(s.floor_frames),
                "placed": s.placed, "outlier_corners": s.outliers,
                "lens": _lens_document(calibration.rig[s.name], s.images),
            }
            for s in calibration.cameras
        ],
    }
    path = folder / "report.json"
    write_text_atomic(path, json.dumps(document, indent=1, allow_nan=True) + "\n")
    written.append(path)
    pictures = {}
    for camera in calibration.rig.cameras:
        picture = camera_picture(calibration, camera, floor_board)
        path = folder / f"{camera.name}.png"
        with atomic_path(path, suffix=".png") as tmp:
            if not cv2.imwrite(str(tmp), picture):
                raise OSError(f"{path}: OpenCV could not write the PNG")
        pictures[camera.name] = picture
        written.append(path)
    if rrd:
        path = folder / "rig.rrd"
        write_rerun(calibration.rig, path, floor_board=floor_board, pictures=pictures,
                    world_from_floor_board=calibration.world_from_floor_board[calibration.reference_frame])
        written.append(path)
    return written


def _floor_image(path: Path, frame: int) -> npt.NDArray[np.uint8] | None:
    for index, image in read_frames(path):
        if index == frame:
            return image
    return None


def _polyline(camera: Camera, start: npt.NDArray[np.float64], end: npt.NDArray[np.float64], n: int = 24):
    """Pixels of a world segment, sampled so that lens distortion bends it as the camera does; None if behind."""
    points = start + np.linspace(0.0, 1.0, n)[:, None] * (end - start)
    if (camera.depth(points) <= 0.05).any():
        return None
    return camera.project(points)


def camera_picture(calibration, camera: Camera, floor_board: Board, *, scale: int | None = None) -> np.ndarray:
    """The camera's floor view with detected and reprojected corners and the world axes (BGR uint8)."""
    views = calibration.floor_views[camera.name]
    frame = calibration.reference_frame if calibration.reference_frame in views else min(views)
    image = _floor_image(calibration.floor_recordings[camera.name], frame)
    w, h = camera.size
    if image is None:
        image = np.zeros((h, w, 3), np.uint8)
    scale = scale or (2 if w < 500 else 1)
    picture = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST) if scale > 1 else image.copy()
    shift = 4  # fixed-point drawing: sub-pixel positions

    def pt(uv):
        return tuple(int(round(((c + 0.5) * scale - 0.5) * (1 << shift))) for c in uv)

    view = views[frame]
    world_from_board = calibration.world_from_floor_board[frame]
    points_in_world = floor_board.points_in_board @ world_from_board[:3, :3].T + world_from_board[:3, 3]
    for uv in view.detection.pixels_uv:
        cv2.circle(picture, pt(uv), 3 << shift, (0, 200, 0), 1, cv2.LINE_AA, shift)
    for uv in camera.project(points_in_world[view.detection.ids]):
        p = pt(uv)
        cv2.line(picture, (p[0] - (3 << shift), p[1]), (p[0] + (3 << shift), p[1]), (0, 0, 255), 1, cv2.LINE_AA, shift)
        cv2.line(picture, (p[0], p[1] - (3 << shift)), (p[0], p[1] + (3 << shift)), (0, 0, 255), 1, cv2.LINE_AA, shift)
    origin = np.zeros(3)
    for axis, colour in ((0, (0, 0, 255)), (1, (0, 200, 0)), (2, (255, 80, 0))):
        end = np.zeros(3)
        end[axis] = AXIS_LENGTH_M
        line = _polyline(camera, origin, end)
        if line is not None:
            cv2.polylines(picture, [np.array([pt(uv) for uv in line], np.int32)], False, colour, 2, cv2.LINE_AA, shift)
            label = pt(line[-1])
            cv2.putText(picture, "xyz"[axis], (label[0] >> shift, label[1] >> shift), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                        colour, 1, cv2.LINE_AA)
    s = calibration.summary(camera.name)
    lines = [f"{camera.name}  RMS {s.rms_px:.2f} px (floor {s.floor_rms_px:.2f})  floor frame {frame}",
             f"intrinsics: {s.intrinsic_frames_used} frames, coverage {100 * s.coverage:.0f} %"]
    for k, text in enumerate(lines):
        (width, height), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.45, 1)
        cv2.rectangle(picture, (2, 3 + 17 * k), (10 + width, 8 + height + 17 * k), (0, 0, 0), cv2.FILLED)
        cv2.putText(picture, text, (6, 5 + height + 17 * k), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1,
                    cv2.LINE_AA)
    return picture


def write_rerun(rig: Rig, path: str | Path, *, floor_board: Board | None = None,
                pictures: dict[str, np.ndarray] | None = None,
                world_from_floor_board: npt.NDArray[np.float64] | None = None) -> Path:
    """A rerun recording (.rrd) of the rig: each camera's frustum (with its report picture) over the floor board."""
    import rerun as rr

    path = Path(path)
    recording = rr.RecordingStream("vhcap_calib", recording_id="vhcap-calib-rig")
    with atomic_path(path, suffix=".rrd") as tmp:
        recording.save(str(tmp))
        recording.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        axes = np.eye(3) * AXIS_LENGTH_M
        recording.log("world/axes", rr.Arrows3D(origins=np.zeros((3, 3)), vectors=axes,
                                                colors=[(255, 0, 0), (0, 200, 0), (0, 80, 255)]), static=True)
        if floor_board is not None:
            pose = np.eye(4) if world_from_floor_board is None else world_from_floor_board
            x_min, x_max, y_min, y_max = floor_board.extent_in_board
            columns, rows = floor_board.squares
            strips = []
            for k in range(columns + 1):
                x = -floor_board.square + k * floor_board.square
                strips.append([[x, -floor_board.square, 0], [x, (rows - 1) * floor_board.square, 0]])
            for k in range(rows + 1):
                y = -floor_board.square + k * floor_board.square
                strips.append([[-floor_board.square, y, 0], [(columns - 1) * floor_board.square, y, 0]])
            outline = [[x_min, y_min, 0], [x_max, y_min, 0], [x_max, y_max, 0], [x_min, y_max, 0], [x_min, y_min, 0]]
            strips.append(outline)
            strips = [np.asarray(s) @ pose[:3, :3].T + pose[:3, 3] for s in strips]
            recording.log("world/floor_board", rr.LineStrips3D(strips, colors=[(200, 200, 200)]), static=True)
        for camera in rig.cameras:
            entity = f"world/{camera.name}"
            recording.log(entity, rr.Transform3D(translation=camera.centre_in_world, mat3x3=camera.R.T), static=True)
            recording.log(entity, rr.Pinhole(image_from_camera=camera.matrix, resolution=list(camera.size),
                                             camera_xyz=rr.ViewCoordinates.RDF, image_plane_distance=0.4), static=True)
            if pictures and camera.name in pictures:
                picture = cv2.resize(pictures[camera.name], camera.size, interpolation=cv2.INTER_AREA)
                recording.log(f"{entity}/image", rr.Image(picture[..., ::-1]), static=True)
        recording.flush()
        recording.disconnect()
    return path
