"""Show what the segmenter does, to tune its thresholds by eye: ``python -m vhcap.tools.segment_view TAKE``.

One row per camera: the frame; the three-way labels of the classification (background black, shadow green,
foreground white); the cleaned silhouette over the frame; and, for a synthetic take, its errors against the truth
(red: ours but not the truth's, blue: the truth's but not ours, green: true shadow we kept as background). Written as
a PNG, or logged to rerun (``--rerun`` plus rerun's own flags: ``--save FILE.rrd``, ``--connect``, ...).
"""

from __future__ import annotations

import argparse
import logging
import sys
from dataclasses import fields, replace
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from vhcap import console
from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.stages.background import background_from_video
from vhcap.stages.segment import (
    LABEL_NAMES,
    Segmenter,
    SegmentParams,
    camera_order,
    load_params,
)

log = logging.getLogger(__name__)

#: BGR colours of the three-way labels (LABEL_BACKGROUND, LABEL_SHADOW, LABEL_FOREGROUND).
LABEL_COLOURS_BGR = np.array([[0, 0, 0], [40, 170, 40], [255, 255, 255]], np.uint8)


def label_image(labels: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """Three-way labels ``(H, W)`` as a BGR picture ``(H, W, 3)``."""
    return LABEL_COLOURS_BGR[np.minimum(labels, 2)]


def overlay_image(frame: npt.NDArray[np.uint8], mask: npt.NDArray[np.uint8]) -> npt.NDArray[np.uint8]:
    """The frame, darkened outside the silhouette, with the silhouette's outline in yellow."""
    out = (frame.astype(np.uint16) * np.where(mask[..., None] > 0, 4, 1) // 4).astype(np.uint8)
    edge = cv2.morphologyEx(mask, cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)) > 0
    out[edge & (mask > 0)] = (0, 230, 255)
    return out


def error_image(mask: npt.NDArray[np.uint8], true_mask: npt.NDArray[np.bool_],
                true_shadow: npt.NDArray[np.bool_]) -> npt.NDArray[np.uint8]:
    """Grey: agreed silhouette; red: ours only; blue: the truth's only; green: true shadow kept as background."""
    ours = mask > 0
    out = np.zeros(mask.shape + (3,), np.uint8)
    out[ours & true_mask] = (170, 170, 170)
    out[ours & ~true_mask] = (0, 0, 255)
    out[~ours & true_mask] = (255, 80, 0)
    out[true_shadow & ~ours] = (40, 120, 40)
    return out


def view_rows(take, frame_index: int, params, cameras: list[str] | None = None) -> list[dict[str, np.ndarray]]:
    """Per camera (rig order): ``frame``, ``labels``, ``mask``, and ``truth`` / ``shadow`` for synthetic takes."""
    names = camera_order(take, cameras)
    truth = take.truth if take.has_truth else None
    rows = []
    for c, name in enumerate(take.rig.names):
        if name not in names:
            continue
        segmenter = Segmenter(background_from_video(take.background_path(name), camera=name), params)
        frame = read_video(take.video_path(name), frames=[frame_index])[0]
        labels = np.empty(frame.shape[:2], np.uint8)
        mask = segmenter.segment(frame, labels=labels, update=False)
        row = {"camera": name, "frame": frame, "labels": labels, "mask": mask}
        if truth is not None and frame_index < truth.n_frames:
            row["truth"] = truth.silhouettes(frame_index)[c]
            row["shadow"] = truth.shadows(frame_index)[c]
        rows.append(row)
    return rows


def contact_picture(rows: list[dict[str, np.ndarray]], *, title: str = "", scale: int | None = None) -> np.ndarray:
    """The rows of :func:`view_rows` as one BGR picture, panels side by side, cameras one below the other."""
    h, w = rows[0]["frame"].shape[:2]
    scale = scale if scale is not None else (3 if w <= 200 else 2 if w <= 400 else 1)
    header = 24
    panels_per_row = 4 if any("truth" in r for r in rows) else 3
    names = ["frame", "labels: background / shadow / foreground", "silhouette (cleaned)", "errors vs truth"]
    cw, ch = w * scale, h * scale
    sheet = np.full((header + len(rows) * (ch + 18), panels_per_row * cw, 3), 24, np.uint8)
    for i, row in enumerate(rows):
        panels = [row["frame"], label_image(row["labels"]), overlay_image(row["frame"], row["mask"])]
        if "truth" in row:
            panels.append(error_image(row["mask"], row["truth"], row["shadow"]))
        y = header + i * (ch + 18)
        for k, panel in enumerate(panels):
            big = cv2.resize(panel, (cw, ch), interpolation=cv2.INTER_NEAREST)
            sheet[y + 18: y + 18 + ch, k * cw: (k + 1) * cw] = big
            label = f"{row['camera']}: {names[k]}" if k == 0 else names[k]
            cv2.putText(sheet, label, (k * cw + 4, y + 13), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (230, 230, 230), 1,
                        cv2.LINE_AA)
    if title:
        cv2.putText(sheet, title, (4, 16), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (230, 230, 230), 1, cv2.LINE_AA)
    return sheet


def log_to_rerun(rows: list[dict[str, np.ndarray]], frame_index: int) -> None:
    import rerun as rr


    rr.log("/", rr.AnnotationContext([(k, name, tuple(int(v) for v in LABEL_COLOURS_BGR[k][::-1]))
                                      for k, name in enumerate(LABEL_NAMES)]), static=True)
    rr.set_time("frame", sequence=frame_index)
    for row in rows:
        cam = row["camera"]
        rr.log(f"{cam}/frame", rr.Image(row["frame"][..., ::-1]))
        rr.log(f"{cam}/labels", rr.SegmentationImage(row["labels"]))
        rr.log(f"{cam}/silhouette", rr.SegmentationImage(row["mask"] * 2))
        if "truth" in row:
            rr.log(f"{cam}/errors", rr.Image(error_image(row["mask"], row["truth"], row["shadow"])[..., ::-1]))


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m vhcap.tools.segment_view",
        description="Show the segmenter's three-way labels (background / shadow / foreground) beside the frame, the "
                    "cleaned silhouette and, for synthetic takes, its errors, so thresholds can be tuned by eye.",
    )
    p.add_argument("take", type=Path, help="take folder (videos/, background/, rig.toml)")
    p.add_argument("--frame", type=int, action="append", default=None,
                   help="frame index (repeatable; default: the middle frame)")
    p.add_argument("--camera", action="append", default=None, help="camera name (repeatable; default: all)")
    p.add_argument("--out", type=Path, default=None, help="PNG to write (default: TAKE/segment_view_FRAME.png)")
    p.add_argument("--params", type=Path, default=None, help="TOML file with a [segment] table of parameters")
    defaults = SegmentParams()
    for f in fields(SegmentParams):
        value = getattr(defaults, f.name)
        if isinstance(value, bool):
            p.add_argument(f"--{f.name.replace('_', '-')}", type=_boolean, default=None, metavar="on|off",
                           help=f"(default: {'on' if value else 'off'})")
        elif isinstance(value, (int, float)):
            p.add_argument(f"--{f.name.replace('_', '-')}", type=type(value), default=None,
                           help=f"(default: {value})")
    p.add_argument("--rerun", action="store_true", help="log to rerun instead of writing a PNG (see rerun's flags)")
    try:
        import rerun as rr

        rr.script_add_args(p)
    except ImportError:  # rerun is optional for the PNG
        pass
    return p


def _boolean(text: str) -> bool:
    if text.lower() in ("on", "yes", "true", "1"):
        return True
    if text.lower() in ("off", "no", "false", "0"):
        return False
    raise argparse.ArgumentTypeError(f"expected on or off, got {text!r}")


@console.guarded
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console.setup_logging()

    try:
        params = load_params(args.params) if args.params is not None else SegmentParams()
        overrides = {f.name: getattr(args, f.name) for f in fields(SegmentParams)
                     if getattr(args, f.name, None) is not None}
        params = replace(params, **overrides)
        take = Take(args.take)
        if args.frame is None:
            cap = cv2.VideoCapture(str(take.video_path(take.rig.names[0])))
            n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
            cap.release()
            frames = [max(n // 2, 0)]
        else:
            frames = args.frame
        if args.rerun:
            import rerun as rr

            rr.script_setup(args, "vhcap_segment_view")
        for frame_index in frames:
            rows = view_rows(take, frame_index, params, args.camera)
            if args.rerun:
                log_to_rerun(rows, frame_index)
                continue
            out = args.out if args.out is not None and len(frames) == 1 else \
                (args.out.with_name(f"{args.out.stem}_{frame_index}{args.out.suffix}") if args.out is not None
                 else take.root / f"segment_view_{frame_index}.png")
            sheet = contact_picture(rows, title=f"{take.root.name}, frame {frame_index}")
            if not cv2.imwrite(str(out), sheet):
                raise OSError(f"{out}: could not write the PNG")
            console.say(f"wrote {out}")
        if args.rerun:
            import rerun as rr

            rr.script_teardown(args)
    except (ValueError, OSError) as exc:
        return console.fail(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
