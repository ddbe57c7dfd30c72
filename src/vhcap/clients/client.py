"""A camera client: handshake with the server, then on every trigger grab, segment, carve, track and send.

Protocol (all messages :mod:`vhcap.formats.wire`, over a DEALER socket to the server's ROUTER):

- client -> ``hello`` {client, views, sizes, track}; server -> ``welcome`` {grid_lo, grid_hi, grid_shape, ...} or
  ``refuse`` {reason}, which the client prints before it exits; the client builds its tables, warms up its kernels
  (saying ``warming`` {client} every few seconds meanwhile: on a fresh install compiling takes a minute or more),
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
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import zmq

from vhcap import PART_NAMES
from vhcap.calib import Rig
from vhcap.clients.pipeline import ClientPipeline, TrackerFactory
from vhcap.formats import wire
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.keys import secure_client
from vhcap.formats.messages import MAX_RANGE_M
from vhcap.formats.video import FrameSource, grab_all
from vhcap.stages.background import BackgroundModel
from vhcap.stages.segment import SegmentParams

log = logging.getLogger(__name__)

#: The server's messages are small; anything bigger is refused by ZeroMQ before it is read.
CLIENT_MAX_MESSAGE = 1024 * 1024


class Refused(RuntimeError):
    """The server refused this client (the text is the server's reason)."""


@dataclass(frozen=True)
class ClientSettings:
    name: str
    server: str = "tcp://127.0.0.1:5555"
    wait: float = 60.0  # seconds the server may be unreachable at the start before the client gives up
    idle_timeout: float = 30.0  # seconds the server may be unreachable during a capture before the client stops
    preview_every: int = 5  # send each view's image and silhouette for the live view every N frames (0: never)
    keys: str | None = None  # CURVE key folder (vhcap.formats.keys); None: plain TCP
    key_name: str | None = None  # this client's key in keys/clients (default: the only one there)
    rehello_after: float = 3.0  # seconds without a trigger before saying hello again (a restarted server learns us)
    loop: bool = False  # files: start again from the first frame at the end (soak tests, demos)
    sent_log: str | None = None  # append "SESSION FRAME" for every result sent (soak tests, debugging lost frames)


#: ZeroMQ heartbeats on the client's connection (ms): the server's ZeroMQ I/O thread answers them even while its
#: Python is busy (compiling kernels on a fresh install, fitting), so a server that stops answering them is gone
#: (killed, stopped, or its machine unreachable), and one that answers is alive, however long it takes to trigger.
HEARTBEAT_INTERVAL_MS, HEARTBEAT_TIMEOUT_MS = 1000, 5000
#: While waiting for the server, a line every this many seconds.
WAIT_REPORT_S = 5.0
#: While compiling its kernels, the client tells the server it is alive this often (seconds); the server waits for
#: a joined client as long as it hears from it (:data:`vhcap.server.server.WARMING_GRACE_S`).
WARMING_EVERY_S = 2.0


def warm_up_in_touch(socket: zmq.Socket, pipeline: ClientPipeline, name: str) -> float:
    """``pipeline.warm_up()`` in a thread, while this one sends the server ``warming`` every
    :data:`WARMING_EVERY_S`: with an empty numba cache on a loaded machine the warm-up took over a minute, longer
    than a server waits for clients it does not hear from. Returns the warm-up's seconds."""
    result: dict[str, object] = {}

    def work() -> None:
        try:
            result["seconds"] = pipeline.warm_up()
        except BaseException as exc:  # noqa: BLE001 - raised again in the calling thread
            result["error"] = exc

    thread = threading.Thread(target=work, name="vhcap-client-warm-up", daemon=True)
    thread.start()
    while True:
        thread.join(WARMING_EVERY_S)
        if not thread.is_alive():
            break
        socket.send_multipart(wire.pack("warming", {"client": name}), copy=False)
    if "error" in result:
        raise result["error"]  # type: ignore[misc]
    return float(result["seconds"])  # type: ignore[arg-type]


class ServerLink:
    """Whether the server can be reached right now, from the socket's own connection events (with heartbeats, see
    :data:`HEARTBEAT_TIMEOUT_MS`). The client's patience counts only the time the server is unreachable: a server
    that is alive but busy is waited for, one that is gone is not. Attach before ``connect``."""

    _EVENTS = zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_DISCONNECTED | zmq.EVENT_HANDSHAKE_FAILED_NO_DETAIL \
        | zmq.EVENT_HANDSHAKE_FAILED_PROTOCOL | zmq.EVENT_HANDSHAKE_FAILED_AUTH

    def __init__(self, socket: zmq.Socket) -> None:
        socket.setsockopt(zmq.HEARTBEAT_IVL, HEARTBEAT_INTERVAL_MS)
        socket.setsockopt(zmq.HEARTBEAT_TIMEOUT, HEARTBEAT_TIMEOUT_MS)
        self._socket = socket
        self._monitor = socket.get_monitor_socket(self._EVENTS)
        self.connected = False
        self.connections = 0  # handshakes so far: a new one after the first is a reconnection
        self.failure: str | None = None  # why the last handshake failed (e.g. CURVE authentication), if it did
        self.auth_failed = False  # ... and whether the server's authenticator refused our key
        self._lost_since = time.monotonic()

    def poll(self) -> None:
        from zmq.utils.monitor import recv_monitor_message

        while self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)["event"]
            if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self.connected, self.failure = True, None
                self.connections += 1
            elif event == zmq.EVENT_DISCONNECTED:
                if self.connected:
                    self._lost_since = time.monotonic()
                self.connected = False
            else:
                self.auth_failed = event == zmq.EVENT_HANDSHAKE_FAILED_AUTH
                self.failure = "the handshake failed" + (
                    " (authentication: is this client's key in the server's authorized/ folder, and is "
                    "server.key the server's?)" if event == zmq.EVENT_HANDSHAKE_FAILED_AUTH else "")

    def unreachable_for(self) -> float:
        """Seconds since the server was last reachable (0 while it is)."""
        self.poll()
        return 0.0 if self.connected else time.monotonic() - self._lost_since

    def close(self) -> None:
        try:
            self._socket.disable_monitor()
        except zmq.ZMQError:
            pass
        self._monitor.close(linger=0)


def _hello(socket: zmq.Socket, hello: list, settings: ClientSettings, link: ServerLink) -> wire.Message:
    """Send the hello and wait for the welcome; gives up only when the server has been unreachable for
    ``settings.wait`` seconds (a client may start before its server), saying every few seconds that it waits."""
    socket.send_multipart(hello, copy=False)
    connections = link.connections
    last_report = time.monotonic()
    while True:
        if socket.poll(200):
            msg = wire.unpack(socket.recv_multipart(copy=False), expect={"welcome", "refuse", "trigger", "bye"})
            if msg.kind in ("welcome", "refuse"):
                break
            # A client restarted under the same name can receive triggers meant for its predecessor until the
            # server has read this hello: they are not for us yet.
            continue
        away = link.unreachable_for()
        if link.connections > max(connections, 1):
            # Reconnected (a server restarted while we waited): what was queued for the old connection is lost.
            socket.send_multipart(hello, copy=False)
        connections = link.connections
        if link.failure is not None and link.auth_failed:
            # The server's authenticator turned our key down: waiting will not change that.
            raise Refused(f"server {settings.server} refused client {settings.name}: {link.failure}")
        if away > settings.wait:
            why = f"; {link.failure}" if link.failure else " (is vhcap-server running there, and the address right?)"
            raise TimeoutError(f"client {settings.name}: no server at {settings.server} for {settings.wait:g} s{why}")
        if time.monotonic() - last_report >= WAIT_REPORT_S:
            last_report = time.monotonic()
            if link.connected:
                log.info("client %s: connected to %s, waiting for its welcome (the server is busy)", settings.name,
                         settings.server)
            else:
                log.info("client %s: waiting for the server at %s (%.0f s of %g s)%s", settings.name,
                         settings.server, away, settings.wait, f": {link.failure}" if link.failure else "")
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

    array = msg.arrays.get("predicted3d")
    if array is None:
        return None
    if array.dtype.kind != "f" or array.shape != (len(PART_NAMES), 3):
        log.warning("trigger %s: ignored a predicted3d buffer of %s %s (expected float (%d, 3))",
                    msg.header.get("frame"), array.dtype, list(array.shape), len(PART_NAMES))
        return None
    points = np.array(array, np.float64)
    with np.errstate(invalid="ignore"):
        bad = ~(np.abs(points) <= MAX_RANGE_M).all(axis=1)  # NaN and inf too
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

        secure_client(socket, settings.keys, name=settings.key_name)
    link = ServerLink(socket)
    socket.connect(settings.server)
    cameras = [rig[v] for v in views]
    sent_log = None
    # ``instance`` tells the server a hello again from this process (keep me as I am) from a restarted one.
    hello = wire.pack("hello", {"client": settings.name, "views": list(views), "sizes": [list(c.size) for c in cameras],
                                "track": tracker_factory is not None, "instance": secrets.token_hex(6)})
    try:
        welcome = _hello(socket, hello, settings, link)
        grid = grid_from_welcome(welcome)
        log.info("client %s: welcomed by %s; grid %s over %s..%s", settings.name, settings.server, grid.shape,
                 grid.lower.tolist(), grid.upper.tolist())
        pipeline = ClientPipeline(cameras, backgrounds, grid, params=params, tracker_factory=tracker_factory)
        log.info("client %s: kernels ready in %.2f s", settings.name, warm_up_in_touch(socket, pipeline, settings.name))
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
                away = link.unreachable_for()
                if away > settings.idle_timeout:
                    log.warning("client %s: the server has been unreachable for %.0f s; it is gone, stopping",
                                settings.name, away)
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
                    warm_up_in_touch(socket, pipeline, settings.name)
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
        link.close()
        socket.close(linger=500)
        for s in sources:
            s.close()
