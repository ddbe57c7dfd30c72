"""A camera client: handshake with the server, then on every trigger grab, segment, carve, track and send.

Protocol (all messages :mod:`vhcap.wire`, over a DEALER socket to the server's ROUTER):

- client -> ``hello`` {client, views, sizes, track}; server -> ``welcome`` {grid_lo, grid_hi, grid_shape, ...} or
  ``refuse`` {reason}, which the client prints before it exits; the client builds its tables, warms up its kernels,
  then sends ``ready`` {client}: only then does the server trigger it;
- server -> ``trigger`` {frame, time}, with the buffer ``predicted3d`` (5, 3) float64 (the parts' predicted 3D
  positions for the frame, NaN where unknown) from a server that triangulates; client -> ``result`` {client, frame, views, capture_times, timings_ms, eof}
  with buffers ``hull`` (the RLE partial hull), ``features2d`` (V, 5, 2) and ``confidence2d`` (V, 5), and every
  few frames ``preview_jpeg_<k>`` / ``silhouette_png_<k>`` for the live view;
- server -> ``bye``: the capture is over.
"""

from __future__ import annotations

import logging
import secrets
import time
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import zmq

from vhcap import wire
from vhcap.background import BackgroundModel
from vhcap.calib import Rig
from vhcap.grid import VoxelGrid
from vhcap.pipeline import ClientPipeline, FeaturePredictor, TrackerFactory
from vhcap.segment import SegmentParams
from vhcap.video import FrameSource, grab_all

log = logging.getLogger(__name__)

#: The server's messages are small; anything bigger is refused by ZeroMQ before it is read.
CLIENT_MAX_MESSAGE = 1024 * 1024


class Refused(RuntimeError):
    """The server refused this client (the text is the server's reason)."""


@dataclass(frozen=True)
class ClientSettings:
    name: str
    server: str = "tcp://127.0.0.1:5555"
    hello_timeout: float = 10.0  # seconds to wait for the welcome before giving up
    idle_timeout: float = 30.0  # seconds without a trigger before the client assumes the server is gone
    preview_every: int = 5  # send each view's image and silhouette for the live view every N frames (0: never)
    keys: str | None = None  # CURVE key folder (vhcap.keys); None: plain TCP
    key_name: str | None = None  # this client's key in keys/clients (default: the only one there)
    rehello_after: float = 3.0  # seconds without a trigger before saying hello again (a restarted server learns us)
    loop: bool = False  # files: start again from the first frame at the end (soak tests, demos)
    sent_log: str | None = None  # append "SESSION FRAME" for every result sent (soak tests, debugging lost frames)


def _hello(socket: zmq.Socket, hello: list, settings: ClientSettings) -> wire.Message:
    socket.send_multipart(hello, copy=False)
    deadline = time.monotonic() + settings.hello_timeout
    while True:
        if not socket.poll(max(0, int((deadline - time.monotonic()) * 1000))):
            raise TimeoutError(f"client {settings.name}: no answer from {settings.server} within "
                               f"{settings.hello_timeout:g} s (is vhcap-server running there?)")
        msg = wire.unpack(socket.recv_multipart(copy=False), expect={"welcome", "refuse", "trigger", "bye"})
        if msg.kind in ("welcome", "refuse"):
            break
        # A client restarted under the same name can receive triggers meant for its predecessor until the server
        # has read this hello: they are not for us yet.
    if msg.kind == "refuse":
        raise Refused(f"server {settings.server} refused client {settings.name}: {msg.header.get('reason')}")
    return msg


def _newest(socket: zmq.Socket, pending: deque[wire.Message]) -> wire.Message:
    """The next message, but if triggers queued up while this client was busy, only the newest of them: a late
    frame is worth nothing to the server, and answering stale triggers would keep the client behind for good. A
    message of another kind behind a trigger (the welcome answering a hello again) waits in ``pending`` until the
    trigger is answered: neither is dropped."""
    msg = pending.popleft() if pending else wire.unpack(socket.recv_multipart(copy=False), expect=_FROM_SERVER)
    while msg.kind == "trigger" and socket.poll(0):
        newer = wire.unpack(socket.recv_multipart(copy=False), expect=_FROM_SERVER)
        if newer.kind != "trigger":
            pending.append(newer)
            break
        log.debug("skipping trigger %s: a newer one is waiting", msg.header.get("frame"))
        msg = newer
    return msg


_FROM_SERVER = frozenset({"trigger", "bye", "refuse", "welcome"})


def previews(frames: Sequence[np.ndarray], masks: np.ndarray) -> dict[str, np.ndarray]:
    """Each view's frame as JPEG and silhouette as PNG bytes (``preview_jpeg_<k>``, ``silhouette_png_<k>``), for
    the server's live view: a few kB a view, sent every few frames."""
    import cv2

    out = {}
    for k, (frame, mask) in enumerate(zip(frames, masks)):
        ok_j, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 70])
        ok_p, png = cv2.imencode(".png", mask)
        if ok_j and ok_p:
            out[f"preview_jpeg_{k}"] = jpeg.reshape(-1)
            out[f"silhouette_png_{k}"] = png.reshape(-1)
    return out


def prediction_from_trigger(msg: wire.Message) -> np.ndarray | None:
    """The trigger's 3D prediction (5, 3) float64 world metres, NaN where unknown (or beyond the range the server's
    predictor measures in); None when it brings none (an older server, or no features yet) or a malformed one
    (logged)."""
    from vhcap import PART_NAMES

    array = msg.arrays.get("predicted3d")
    if array is None:
        return None
    if array.dtype.kind != "f" or array.shape != (len(PART_NAMES), 3):
        log.warning("trigger %s: ignored a predicted3d buffer of %s %s (expected float (%d, 3))",
                    msg.header.get("frame"), array.dtype, list(array.shape), len(PART_NAMES))
        return None
    points = np.array(array, np.float64)
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(points) <= FeaturePredictor.MAX_RANGE_M).all(axis=1)  # NaN and inf too
    points[bad] = np.nan
    return points if np.isfinite(points).any() else None


def grid_from_welcome(msg: wire.Message) -> VoxelGrid:
    try:
        return VoxelGrid(lower=np.asarray(msg.header["grid_lo"], float), upper=np.asarray(msg.header["grid_hi"], float),
                         shape=tuple(int(v) for v in msg.header["grid_shape"]))
    except (KeyError, TypeError, ValueError) as exc:
        raise wire.WireError(f"welcome: bad grid ({exc})") from None


def run_client(rig: Rig, views: Sequence[str], sources: Sequence[FrameSource],
               backgrounds: Sequence[BackgroundModel], settings: ClientSettings, *,
               params: SegmentParams | None = None, tracker_factory: TrackerFactory | None = None,
               context: zmq.Context | None = None) -> int:
    """Serve triggers until the server says bye (returns the number of frames sent)."""
    ctx = context or zmq.Context.instance()
    socket = ctx.socket(zmq.DEALER)
    socket.setsockopt(zmq.IDENTITY, settings.name.encode())
    socket.setsockopt(zmq.MAXMSGSIZE, CLIENT_MAX_MESSAGE)
    socket.setsockopt(zmq.LINGER, 1000)
    if settings.keys is not None:
        from vhcap.keys import secure_client

        secure_client(socket, settings.keys, name=settings.key_name)
    socket.connect(settings.server)
    cameras = [rig[v] for v in views]
    sent_log = None
    # ``instance`` tells the server a hello again from this process (keep me as I am) from a restarted one.
    hello = wire.pack("hello", {"client": settings.name, "views": list(views), "sizes": [list(c.size) for c in cameras],
                                "track": tracker_factory is not None, "instance": secrets.token_hex(6)})
    try:
        welcome = _hello(socket, hello, settings)
        grid = grid_from_welcome(welcome)
        log.info("client %s: welcomed by %s; grid %s over %s..%s", settings.name, settings.server, grid.shape,
                 grid.lower.tolist(), grid.upper.tolist())
        pipeline = ClientPipeline(cameras, backgrounds, grid, params=params, tracker_factory=tracker_factory)
        log.info("client %s: kernels ready in %.2f s", settings.name, pipeline.warm_up())
        socket.send_multipart(wire.pack("ready", {"client": settings.name}), copy=False)
        session = str(welcome.header.get("session", ""))
        sent_log = open(settings.sent_log, "a", encoding="utf-8") if settings.sent_log else None
        sent = 0
        period: int | None = None  # frames in the files, once --loop has seen their end
        last_trigger = last_hello = time.monotonic()
        pending: deque[wire.Message] = deque()  # messages read behind a trigger, handled after it
        while True:
            if not pending and not socket.poll(500):
                now = time.monotonic()
                if now - last_trigger > settings.idle_timeout:
                    log.warning("client %s: no trigger for %.0f s; the server is gone, stopping", settings.name,
                                settings.idle_timeout)
                    return sent
                if now - max(last_trigger, last_hello) > settings.rehello_after:
                    # Quiet for a while: the server may have restarted and not know us. Saying hello again is
                    # harmless to a server that does (it answers welcome, and we say ready again).
                    log.info("client %s: no trigger for %.0f s; saying hello again", settings.name,
                             now - last_trigger)
                    socket.send_multipart(hello, copy=False)
                    last_hello = now
                continue
            try:
                msg = _newest(socket, pending)
            except wire.WireError as exc:
                log.warning("client %s: dropped a bad message from the server: %s", settings.name, exc)
                continue
            if msg.kind == "bye":
                log.info("client %s: the server ended the capture after %d frames", settings.name, sent)
                return sent
            if msg.kind == "refuse":
                raise Refused(f"server refused client {settings.name}: {msg.header.get('reason')}")
            if msg.kind == "welcome":  # the answer to a hello again: (re)registered, perhaps by a new server
                new_grid = grid_from_welcome(msg)
                if new_grid != grid:
                    grid = new_grid
                    pipeline = ClientPipeline(cameras, backgrounds, grid, params=params,
                                              tracker_factory=tracker_factory)
                    pipeline.warm_up()
                if str(msg.header.get("session", "")) != session:
                    session = str(msg.header.get("session", ""))
                    log.info("client %s: joined server session %s", settings.name, session)
                socket.send_multipart(wire.pack("ready", {"client": settings.name}), copy=False)
                continue
            last_trigger = time.monotonic()
            frame = int(wire.field_of(msg, "frame", int))
            if frame < 0:
                raise wire.WireError(f"trigger for frame {frame}")
            t0 = time.perf_counter()
            frames, capture_times = grab_all(list(sources), frame % period if period else frame)
            if settings.loop and period is None and frame > 0 and any(f is None for f in frames):
                # The files' length, not this frame's number: a client restarted mid-capture first reads past the
                # end at whatever frame the server has reached.
                counts = [n for n in (s.frame_count() for s in sources) if n]
                period = min(counts) if len(counts) == len(sources) else frame
                log.info("client %s: the files hold %d frames; playing them again", settings.name, period)
                frames, capture_times = grab_all(list(sources), frame % period)
            decode_ms = (time.perf_counter() - t0) * 1e3
            header = {"client": settings.name, "frame": frame, "views": list(views),
                      "capture_times": capture_times, "eof": False}
            if any(f is None for f in frames):
                header["eof"] = True
                socket.send_multipart(wire.pack("result", header), copy=False)
                continue
            result = pipeline.process(frame, frames, predicted_in_world=prediction_from_trigger(msg))
            header["timings_ms"] = {"decode": decode_ms, **result.timings_ms}
            buffers = {"hull": np.frombuffer(result.hull_rle, np.uint8), "features2d": result.features2d,
                       "confidence2d": result.confidence2d}
            if settings.preview_every and frame % settings.preview_every == 0:
                buffers.update(previews(frames, pipeline.masks))
            socket.send_multipart(wire.pack("result", header, buffers), copy=False)
            sent += 1
            if sent_log is not None:
                sent_log.write(f"{session} {frame}\n")
                sent_log.flush()
    finally:
        if sent_log is not None:
            sent_log.close()
        socket.close(linger=500)
        for s in sources:
            s.close()
