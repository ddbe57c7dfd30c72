"""``vhcap-server --fit``: fit the skeleton to each frame as it arrives and show it in the live view.

The body comes from ``--body`` or is estimated from the init-pose frames at the start of the capture (the first
frames in which head, hands and feet hold still), exactly as ``vhcap-fit`` does offline; until then nothing is
fitted. The per-frame fit (about 1-2 ms) is :meth:`vhcap.fitter.Fitter.fit_frame`.

The fit runs on its own thread, off the capture loop: the loop hands each frame over and goes on to trigger the next
one, so the live skeleton does not slow the capture (its kernels release the GIL, and the loop mostly waits on the
clients). The hand-over is a bounded queue that drops rather than stalls: a fit that falls behind (a loaded machine)
skips frames of the live view, never of the recording, which ``vhcap-fit`` fits whole afterwards.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import deque
from dataclasses import replace

import numpy as np

from vhcap import CAMERA_FPS, PART_NAMES
from vhcap.fitter import FitParams, Fitter
from vhcap.fitter.body import BodyDims, BodyError, estimate_body
from vhcap.fitter.fit import measure_yaw_offset
from vhcap.formats import rle
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import FrameRecord
from vhcap.server.server import LATENCY_WINDOW
from vhcap.viz import log_skeleton

log = logging.getLogger(__name__)


class LiveFit:
    """An ``on_frame`` hook: fits every frame and logs the skeleton (``rr`` is the rerun module, or None).

    With ``threaded`` (the default) the frames are fitted on a worker thread, which the first frame starts and
    :meth:`close` ends once it has fitted what it was handed; at most ``queue_frames`` frames wait for it, and a
    frame handed over while they do is skipped (counted in :attr:`skipped`). Without, each call fits its frame."""

    def __init__(self, grid: VoxelGrid, *, body=None, rr=None, init_frames: int = 30, fps: float = CAMERA_FPS,
                 threaded: bool = True, queue_frames: int = 8) -> None:

        self.grid, self.rr = grid, rr
        self.threaded = threaded
        self.skipped = 0
        self._queue: queue.Queue[FrameRecord | None] = queue.Queue(maxsize=max(1, queue_frames))
        self._thread: threading.Thread | None = None
        self._lock = threading.Lock()  # the fitter and its parameters: the worker's, and camera_rate's
        self._params = FitParams(fps=fps)
        self._make = lambda b: Fitter(b, grid, self._params)
        self.fitter = self._make(body) if body is not None else None
        self.init_frames = init_frames
        self._init_features: list[np.ndarray] = []
        self._init_hulls: list[np.ndarray] = []
        self.fitted = 0

        self.fit_ms: deque[float] = deque(maxlen=LATENCY_WINDOW)  # the recent frames: a long capture stays flat

    def warm_up(self, record: FrameRecord) -> None:
        """Compile the fit's kernels before the capture: estimate a body from ``record`` (a made-up init-pose frame,
        see :meth:`vhcap.server.server.CaptureServer.warm_up`) and fit it a few times with a throwaway fitter; the
        capture's own state is not touched."""

        occupancy = self._occupancy(record)
        try:
            body = estimate_body(record.features3d[None], [occupancy] if occupancy is not None else [], self.grid)
        except BodyError:
            body = BodyDims()
        fitter = self._make(body)
        for _ in range(2):
            fitter.fit_frame(occupancy, record.features3d, record.confidence3d)

    def camera_rate(self, fps: float) -> None:
        """Fit at the rate the clients' cameras deliver (the server tells it when they say it, and no trigger rate
        was fixed): the motion filter's time step. A fit already under way keeps its rate."""
        with self._lock:
            self._camera_rate(fps)

    def _camera_rate(self, fps: float) -> None:
        if fps == self._params.fps:
            return
        if self.fitted:
            log.warning("live fit: the cameras say %g fps after %d frames were fitted at %g; keeping %g", fps,
                        self.fitted, self._params.fps, self._params.fps)
            return
        log.info("live fit: fitting at the cameras' %g fps", fps)
        self._params = replace(self._params, fps=fps)
        if self.fitter is not None:
            self.fitter = self._make(self.fitter.body)

    def _occupancy(self, record: FrameRecord) -> np.ndarray | None:
        return rle.decode(record.hull_rle, self.grid) if record.hull_rle else None

    def __call__(self, record: FrameRecord) -> None:
        if not self.threaded:
            self._fit(record)
            return
        if self._thread is None:
            self._thread = threading.Thread(target=self._work, name="vhcap-live-fit", daemon=True)
            self._thread.start()
        try:
            self._queue.put_nowait(record)
        except queue.Full:
            self.skipped += 1
            if self.skipped == 1:
                log.warning("live fit: frame %d skipped, the fit is %d frames behind the capture (the recording "
                            "keeps every frame; vhcap-fit fits them all)", record.frame, self._queue.maxsize)

    def close(self, timeout: float = 10.0) -> None:
        """Let the worker fit the frames it was handed, then end it (waiting at most ``timeout`` seconds); a
        summary line says how many frames the live view skipped."""
        if self._thread is not None:
            try:
                self._queue.put(None, timeout=timeout)
            except queue.Full:
                log.warning("live fit: the worker did not take the end of the capture within %g s", timeout)
            self._thread.join(timeout)
            self._thread = None
        if self.skipped:
            log.warning("live fit: %d frames skipped in the live view (fitted %d); the recording holds them all",
                        self.skipped, self.fitted)

    def _work(self) -> None:
        while (record := self._queue.get()) is not None:
            try:
                with self._lock:
                    self._fit(record)
            except Exception:  # the live skeleton is a preview: a frame it cannot fit must not end it
                log.exception("live fit: frame %d could not be fitted", record.frame)

    def _fit(self, record: FrameRecord) -> None:
        occupancy = self._occupancy(record)
        if self.fitter is None:
            self._collect(record, occupancy)
            return
        t0 = time.perf_counter()
        result = self.fitter.fit_frame(occupancy, record.features3d, record.confidence3d)
        self.fit_ms.append((time.perf_counter() - t0) * 1e3)
        self.fitted += 1
        if self.rr is not None:
            if self.threaded:  # rerun's time is per thread: the worker says which frame it logs
                self.rr.set_time("frame", sequence=record.frame)
                self.rr.set_time("capture_time", timestamp=record.trigger_time)
            log_skeleton(self.rr, result.joints, result.valid)

    def _collect(self, record: FrameRecord, occupancy: np.ndarray | None) -> None:
        if occupancy is None or not np.isfinite(record.features3d).all():
            return
        self._init_features.append(np.array(record.features3d))
        self._init_hulls.append(occupancy)
        if len(self._init_features) < self.init_frames:
            return
        try:
            body = estimate_body(np.stack(self._init_features), self._init_hulls, self.grid)
        except BodyError as exc:
            log.warning("live fit: cannot estimate the body from the first %d frames (%s); trying the next ones",
                        self.init_frames, exc)
            self._init_features.pop(0)
            self._init_hulls.pop(0)
            return
        log.info("live fit: body estimated from %d init-pose frames; fitting from frame %d on", self.init_frames,
                 record.frame + 1)
        if not self._params.torso.yaw_offset_deg:  # the hull's skew of the torso's yaw (vhcap-fit measures it too)
            offset = measure_yaw_offset(body, self.grid, self._params, self._init_hulls, self._init_features,
                                        np.ones((len(self._init_features), len(PART_NAMES))))
            if offset is not None:
                log.info("live fit: the hull's skew of the torso's yaw, against the init pose's hands: %+.1f degrees",
                         offset)
                self._params = replace(self._params, torso=replace(self._params.torso, yaw_offset_deg=offset))
        self.fitter = self._make(body)
        self._init_features, self._init_hulls = [], []


class _Chain:
    def __init__(self, hooks) -> None:
        self.hooks = hooks

    def __call__(self, record: FrameRecord) -> None:
        for h in self.hooks:
            h(record)

    def warm_up(self, record: FrameRecord) -> None:
        for h in self.hooks:
            if hasattr(h, "warm_up"):
                h.warm_up(record)

    def camera_rate(self, fps: float) -> None:
        for h in self.hooks:
            if hasattr(h, "camera_rate"):
                h.camera_rate(fps)

    def close(self) -> None:
        for h in self.hooks:
            if hasattr(h, "close"):
                h.close()


def chain(*hooks):
    """One ``on_frame`` hook calling several in turn (None entries skipped), and their ``warm_up`` where they have
    one; None when there are none."""
    hooks = [h for h in hooks if h is not None]
    return _Chain(hooks) if hooks else None
