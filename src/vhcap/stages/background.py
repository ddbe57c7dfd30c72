"""Background model per camera (METHOD.md step 1): per-pixel, per-channel mean and standard deviation of the empty studio.

A model is built from N frames of the empty scene (a video file, a list of images, or the first N frames of a live
source), and saved to / loaded from a small ``.npz`` file so a camera client can reuse it between runs.

The model stores the raw standard deviation. The floor on sigma (so a pixel that never changed, e.g. a saturated
one, does not make every later change foreground) is a threshold choice and lives with the other thresholds in
:class:`vhcap.stages.segment.SegmentParams`, so a saved model stays valid when the floor is tuned.

File layout (``format_version`` 1): ``camera`` (str), ``mean`` and ``sigma`` ``(H, W, 3)`` float32 BGR in 8-bit units,
``n_frames`` (int), ``source`` (str, where the frames came from).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import cv2
import numpy as np
import numpy.typing as npt

from vhcap.formats.files import atomic_path, load_npz
from vhcap.formats.video import VideoError, iter_frames

log = logging.getLogger(__name__)

BACKGROUND_FORMAT_VERSION = 1
#: Fewest empty-studio frames a model may be built from (a take's background videos have at least 30).
MIN_BACKGROUND_FRAMES = 30


class BackgroundError(ValueError):
    """A background source is empty, unreadable or too short, or a frame does not fit the model."""


@dataclass(frozen=True)
class BackgroundModel:
    """What one camera sees of the empty studio.

    ``mean`` and ``sigma`` are ``ndarray of shape (H, W, 3)`` float32, BGR channels in 8-bit units (0..255), indexed
    (row, col). ``sigma`` is the population standard deviation over the ``n_frames`` frames, without any floor.
    """

    camera: str
    mean: npt.NDArray[np.float32]
    sigma: npt.NDArray[np.float32]
    n_frames: int
    source: str = ""

    def __post_init__(self) -> None:
        for name in ("mean", "sigma"):
            a = getattr(self, name)
            if a.ndim != 3 or a.shape[2] != 3 or a.dtype != np.float32:
                raise BackgroundError(f"camera {self.camera!r}: background {name} must be (H, W, 3) float32, "
                                      f"got {a.shape} {a.dtype}")
        if self.sigma.shape != self.mean.shape:
            raise BackgroundError(f"camera {self.camera!r}: background sigma {self.sigma.shape} and mean "
                                  f"{self.mean.shape} differ in shape")

    @property
    def size(self) -> tuple[int, int]:
        """Image size (width, height)."""
        return int(self.mean.shape[1]), int(self.mean.shape[0])

    def check_frame(self, frame: np.ndarray) -> None:
        """Raise :class:`BackgroundError` naming the camera unless ``frame`` is an (H, W, 3) uint8 BGR image of
        this model's size."""
        h, w = self.mean.shape[:2]
        if not isinstance(frame, np.ndarray):
            raise BackgroundError(f"camera {self.camera!r}: a frame must be a NumPy array, got {type(frame).__name__}")
        if frame.ndim != 3 or frame.shape[2] != 3:
            channels = 1 if frame.ndim == 2 else (frame.shape[2] if frame.ndim == 3 else "?")
            raise BackgroundError(f"camera {self.camera!r}: frame has shape {frame.shape} ({channels} channels), "
                                  f"the background model is {w}x{h} with 3 channels (BGR)")
        if frame.shape[:2] != (h, w):
            raise BackgroundError(f"camera {self.camera!r}: frame is {frame.shape[1]}x{frame.shape[0]}, "
                                  f"the background model is {w}x{h}")
        if frame.dtype != np.uint8:
            raise BackgroundError(f"camera {self.camera!r}: frame dtype is {frame.dtype}, expected uint8")


class BackgroundAccumulator:
    """Running sums of empty-studio frames; :meth:`model` turns them into a :class:`BackgroundModel`.

    Frames are added one at a time, so a long source never has to sit in memory.
    """

    def __init__(self, camera: str, *, source: str = "") -> None:
        self.camera, self.source = camera, source
        self.n_frames = 0
        self._sum: np.ndarray | None = None
        self._sum_sq: np.ndarray | None = None

    def add(self, frame: np.ndarray) -> None:
        where = f"camera {self.camera!r}" + (f" ({self.source})" if self.source else "")
        if not isinstance(frame, np.ndarray) or frame.ndim != 3 or frame.shape[2] != 3:
            shape = getattr(frame, "shape", None)
            raise BackgroundError(f"{where}: background frame {self.n_frames} has shape {shape}, expected (H, W, 3) "
                                  f"BGR")
        if frame.dtype != np.uint8:
            raise BackgroundError(f"{where}: background frame {self.n_frames} has dtype {frame.dtype}, expected uint8")
        if self._sum is None:
            self._sum = np.zeros(frame.shape, np.float64)
            self._sum_sq = np.zeros(frame.shape, np.float64)
        elif frame.shape != self._sum.shape:
            h, w = self._sum.shape[:2]
            raise BackgroundError(f"{where}: background frame {self.n_frames} is {frame.shape[1]}x{frame.shape[0]}, "
                                  f"the first was {w}x{h}")
        f = frame.astype(np.float64)
        self._sum += f
        self._sum_sq += f * f
        self.n_frames += 1

    def model(self, *, min_frames: int = MIN_BACKGROUND_FRAMES) -> BackgroundModel:
        where = f"camera {self.camera!r}" + (f" ({self.source})" if self.source else "")
        if self._sum is None:
            raise BackgroundError(f"{where}: the background source gave no frames")
        if self.n_frames < min_frames:
            raise BackgroundError(f"{where}: only {self.n_frames} background frames, need at least {min_frames}")
        mean = self._sum / self.n_frames
        var = np.maximum(self._sum_sq / self.n_frames - mean * mean, 0.0)  # rounding can make it slightly negative
        return BackgroundModel(camera=self.camera, mean=mean.astype(np.float32), sigma=np.sqrt(var).astype(np.float32),
                               n_frames=self.n_frames, source=self.source)


def background_from_frames(
    frames: Iterable[np.ndarray], *, camera: str, n_frames: int | None = None,
    min_frames: int = MIN_BACKGROUND_FRAMES, source: str = "",
) -> BackgroundModel:
    """Model from BGR uint8 frames ``(H, W, 3)``: all of them, or the first ``n_frames``."""
    if n_frames is not None and n_frames < min_frames:
        raise BackgroundError(f"camera {camera!r}: asked for {n_frames} background frames, need at least {min_frames}")
    acc = BackgroundAccumulator(camera, source=source)
    for frame in frames:
        if n_frames is not None and acc.n_frames >= n_frames:
            break
        acc.add(frame)
    if n_frames is not None and 0 < acc.n_frames < n_frames:
        where = f"camera {camera!r}" + (f" ({source})" if source else "")
        raise BackgroundError(f"{where}: asked for {n_frames} background frames, the source has only {acc.n_frames}")
    return acc.model(min_frames=min_frames)


def background_from_video(
    path: str | Path, *, camera: str | None = None, n_frames: int | None = None,
    min_frames: int = MIN_BACKGROUND_FRAMES,
) -> BackgroundModel:
    """Model from a video file of the empty studio (all its frames, or the first ``n_frames``).

    ``camera`` defaults to the file's stem (a take names its videos after the cameras).
    """
    path = Path(path)
    camera = camera if camera is not None else path.stem
    try:
        return background_from_frames(iter_frames(path), camera=camera, n_frames=n_frames, min_frames=min_frames,
                                      source=str(path))
    except VideoError as exc:
        raise BackgroundError(f"camera {camera!r}: {exc}") from None


def background_from_images(
    paths: Sequence[str | Path], *, camera: str, min_frames: int = MIN_BACKGROUND_FRAMES,
) -> BackgroundModel:
    """Model from image files of the empty studio (any format OpenCV reads; read as 8-bit BGR)."""
    if not paths:
        raise BackgroundError(f"camera {camera!r}: no background images given")

    def frames():
        for p in paths:
            image = cv2.imread(str(p), cv2.IMREAD_COLOR)
            if image is None:
                raise BackgroundError(f"camera {camera!r}: {p}: not a readable image")
            yield image

    return background_from_frames(frames(), camera=camera, min_frames=min_frames, source=f"{len(paths)} images")


def background_from_source(
    source: int | str, *, camera: str | None = None, n_frames: int = MIN_BACKGROUND_FRAMES, skip: int = 0,
    min_frames: int = MIN_BACKGROUND_FRAMES,
) -> BackgroundModel:
    """Model from the first ``n_frames`` of a live OpenCV source (device index, stream URL or file), after
    dropping ``skip`` frames (webcams settle their exposure during the first second)."""
    camera = camera if camera is not None else str(source)
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        raise BackgroundError(f"camera {camera!r}: OpenCV cannot open the source {source!r}")

    def frames():
        index = 0
        while True:
            ok, frame = cap.read()
            if not ok:
                return
            if index >= skip:
                yield frame
            index += 1

    try:
        return background_from_frames(frames(), camera=camera, n_frames=n_frames, min_frames=min_frames,
                                      source=str(source))
    finally:
        cap.release()


def save_background(model: BackgroundModel, path: str | Path) -> Path:
    """Write ``model`` to ``path`` (``.npz``) atomically."""
    path = Path(path)
    with atomic_path(path, suffix=".npz") as tmp:
        np.savez_compressed(tmp, format_version=np.int64(BACKGROUND_FORMAT_VERSION), camera=np.array(model.camera),
                            mean=model.mean, sigma=model.sigma, n_frames=np.int64(model.n_frames),
                            source=np.array(model.source))
    log.debug("wrote background of camera %s to %s", model.camera, path)
    return path


def load_background(path: str | Path) -> BackgroundModel:
    """Read a model written by :func:`save_background`; raise :class:`BackgroundError` naming the file and field."""
    path = Path(path)
    arrays = load_npz(path, version=BACKGROUND_FORMAT_VERSION, required=("camera", "mean", "sigma", "n_frames"),
                      error=BackgroundError, missing_hint="no such background file")
    try:
        return BackgroundModel(camera=str(arrays["camera"]), mean=arrays["mean"], sigma=arrays["sigma"],
                               n_frames=int(arrays["n_frames"]), source=str(arrays.get("source", "")))
    except BackgroundError as exc:
        raise BackgroundError(f"{path}: {exc}") from None


def take_backgrounds(take, cameras: Sequence[str] | None = None) -> list[BackgroundModel]:
    """Models of a take's cameras (rig order, or the order of ``cameras``) from its background videos."""
    names = list(take.rig.names) if cameras is None else list(cameras)
    return [background_from_video(take.background_path(name), camera=name) for name in names]
