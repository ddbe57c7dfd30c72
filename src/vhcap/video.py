"""Frames in through OpenCV: video files, image folders, and (later) live devices and stream URLs by the same path."""

from __future__ import annotations

from pathlib import Path
from typing import Iterator

import cv2
import numpy as np
import numpy.typing as npt


class VideoError(ValueError):
    """A video source is missing, unreadable, or not what was expected."""


def iter_frames(path: str | Path, *, start: int = 0, stop: int | None = None) -> Iterator[npt.NDArray[np.uint8]]:
    """Yield BGR uint8 frames ``(H, W, 3)`` of a video file, from frame ``start`` up to (not including) ``stop``."""
    path = Path(path)
    if not path.is_file():
        raise VideoError(f"{path}: no such video file")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise VideoError(f"{path}: OpenCV cannot open this video")
    try:
        index = 0
        while stop is None or index < stop:
            ok, frame = cap.read()
            if not ok:
                break
            if index >= start:
                yield frame
            index += 1
    finally:
        cap.release()


def read_video(path: str | Path, *, frames: list[int] | None = None) -> npt.NDArray[np.uint8]:
    """All frames (or the listed frame indices) of a video, ``ndarray of shape (F, H, W, 3)`` BGR uint8."""
    if frames is None:
        out = list(iter_frames(path))
    else:
        wanted = set(frames)
        got = {i: f for i, f in enumerate(iter_frames(path, stop=max(frames) + 1)) if i in wanted}
        missing = sorted(wanted - set(got))
        if missing:
            raise VideoError(f"{path}: has no frame {missing[0]} (the video is shorter)")
        out = [got[i] for i in frames]
    if not out:
        raise VideoError(f"{path}: the video has no frames")
    return np.stack(out)
