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


def parse_source(spec: str) -> int | str:
    """An OpenCV source from a command-line word: a device index (``0``), a stream URL or a file path."""
    spec = spec.strip()
    if not spec:
        raise VideoError("empty camera source")
    if spec.isdigit():
        return int(spec)
    if "://" in spec:
        return spec
    if not Path(spec).exists():
        raise VideoError(f"{spec}: no such video file (and not a device index or a URL)")
    return spec


class FrameSource:
    """One camera, through OpenCV: a device, a stream URL, or a video file read frame by frame.

    Files are read in lockstep with the server's frame numbers (:meth:`read_at` skips ahead, or starts over when the
    number goes back, e.g. when a restarted client rejoins); live sources grab on the trigger, then retrieve, so that
    several cameras of one client are captured close together in time (:func:`grab_all`).
    """

    def __init__(self, source: int | str, *, name: str, size: tuple[int, int] | None = None,
                 fps: float | None = None) -> None:
        self.source, self.name = source, name
        self.is_file = isinstance(source, str) and "://" not in source
        self._cap = cv2.VideoCapture(source)
        if not self._cap.isOpened():
            raise VideoError(f"camera {name!r}: OpenCV cannot open {source!r}")
        if size is not None:
            self._cap.set(cv2.CAP_PROP_FRAME_WIDTH, size[0])
            self._cap.set(cv2.CAP_PROP_FRAME_HEIGHT, size[1])
        if fps is not None:
            self._cap.set(cv2.CAP_PROP_FPS, fps)
        self.position = 0  # index of the next frame a file gives

    @property
    def mode(self) -> tuple[int, int, float]:
        """What the source actually delivers: (width, height, fps)."""
        return (int(self._cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(self._cap.get(cv2.CAP_PROP_FRAME_HEIGHT)),
                float(self._cap.get(cv2.CAP_PROP_FPS)))

    def frame_count(self) -> int | None:
        """Frames in a file as its container states them (None for live sources, or when the container does not say)."""
        if not self.is_file:
            return None
        n = int(self._cap.get(cv2.CAP_PROP_FRAME_COUNT))
        return n if n > 0 else None

    def grab(self) -> bool:
        return bool(self._cap.grab())

    def retrieve(self) -> npt.NDArray[np.uint8] | None:
        ok, frame = self._cap.retrieve()
        return frame if ok else None

    def read_at(self, index: int) -> npt.NDArray[np.uint8] | None:
        """Frame ``index`` of a file (None past its end); for live sources, the next frame."""
        if not self.is_file:
            ok, frame = self._cap.read()
            return frame if ok else None
        if index < self.position:
            self._cap.release()
            self._cap = cv2.VideoCapture(self.source)
            self.position = 0
        while self.position < index:
            if not self._cap.grab():
                return None
            self.position += 1
        ok, frame = self._cap.read()
        self.position += 1
        return frame if ok else None

    def close(self) -> None:
        self._cap.release()


def grab_all(sources: list[FrameSource], index: int) -> tuple[list[npt.NDArray[np.uint8] | None], list[float]]:
    """One frame from every source and its capture time (``time.time()`` at the grab)."""
    import time

    if all(s.is_file for s in sources):
        frames, times = [], []
        for s in sources:
            times.append(time.time())
            frames.append(s.read_at(index))
        return frames, times
    times = []
    for s in sources:  # grab all first: the sensors are read out close together, decoding comes after
        s.grab()
        times.append(time.time())
    return [s.retrieve() for s in sources], times
