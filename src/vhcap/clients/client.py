"""A camera client: handshake with the server, then on every trigger grab, segment, carve, track and send.

The messages are :mod:`vhcap.formats.messages` (their records, and the protocol), over a DEALER socket to the
server's ROUTER: hello, welcome (or refuse), warming while the kernels compile, ready; then a result for every trigger,
until bye.
"""

from __future__ import annotations

import logging
import math
import secrets
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Sequence

import cv2
import numpy as np
import zmq
from zmq.utils.monitor import recv_monitor_message

from vhcap.calib import Rig
from vhcap.clients.pipeline import ClientPipeline, TrackerFactory
from vhcap.formats import wire
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.keys import secure_client
from vhcap.formats.messages import (
    FROM_SERVER,
    Bye,
    Hello,
    Ready,
    Refuse,
    Result,
    ServerMessage,
    Trigger,
    Warming,
    Welcome,
    from_server,
)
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
    warming = Warming(client=name).pack()
    while True:
        thread.join(WARMING_EVERY_S)
        if not thread.is_alive():
            break
        socket.send_multipart(warming, copy=False)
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
        while self._monitor.poll(0):
            event = recv_monitor_message(self._monitor)["event"]
            if event == zmq.EVENT_HANDSHAKE_SUCCEEDED:
                self.connected, self.failure, self.auth_failed = True, None, False
                self.connections += 1
            elif event == zmq.EVENT_DISCONNECTED:
                if self.connected:
                    self._lost_since = time.monotonic()
                self.connected = False
            else:
                self.auth_failed = event == zmq.EVENT_HANDSHAKE_FAILED_AUTH
                self.failure = "the handshake failed" + (
                    " (authentication: is this client's key in the server's authorized/ folder, and is "
                    "server.key the server's?)" if self.auth_failed else "")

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


def _receive(socket: zmq.Socket) -> ServerMessage:
    """The next message from the server, as its record (:class:`vhcap.formats.wire.WireError` if it is none)."""
    return from_server(wire.unpack(socket.recv_multipart(copy=False), expect=FROM_SERVER))


def _newest(socket: zmq.Socket, pending: deque[ServerMessage]) -> ServerMessage:
    """The next message, but if triggers queued up while this client was busy, only the newest of them: a late
    frame is worth nothing to the server, and answering stale triggers would keep the client behind for good. A
    message of another kind behind a trigger (the welcome answering a hello again) waits in ``pending`` until the
    trigger is answered: neither is dropped."""
    msg = pending.popleft() if pending else _receive(socket)
    while isinstance(msg, Trigger) and socket.poll(0):
        try:
            newer = _receive(socket)
        except wire.WireError as exc:  # answer the trigger in hand rather than lose it to garbage behind it
            log.warning("dropped a bad message from the server: %s", exc)
            break
        if not isinstance(newer, Trigger):
            pending.append(newer)
            break
        log.debug("skipping trigger %d: a newer one is waiting", msg.frame)
        msg = newer
    return msg


def previews(frames: Sequence[np.ndarray], masks: np.ndarray) -> dict[int, tuple[bytes, bytes]]:
    """Each view's frame as JPEG and silhouette as PNG bytes, by view index (:attr:`Result.previews`), for the
    server's live view: a few kB a view, sent every few frames."""
    out = {}
    for k, (frame, mask) in enumerate(zip(frames, masks)):
        ok_j, jpeg = cv2.imencode(".jpg", frame, [cv2.IMWRITE_JPEG_QUALITY, 70])
        ok_p, png = cv2.imencode(".png", mask)
        if ok_j and ok_p:
            out[k] = (jpeg.tobytes(), png.tobytes())
    return out


def prediction_from_trigger(msg: wire.Message) -> np.ndarray | None:
    """The trigger's 3D prediction (:attr:`Trigger.predicted3d`), or None when it brings none, or a malformed one
    (logged): for callers that want only the prediction of a message; the client reads whole triggers."""
    try:
        return Trigger.from_message(msg).predicted3d
    except wire.WireError as exc:
        log.warning("ignored the prediction of a trigger: %s", exc)
        return None


class CaptureClient:
    """One capture PC's client for ``views`` of ``rig``, reading ``sources`` against ``backgrounds``: :meth:`run`
    says hello to the server, builds and warms up its pipeline on the grid it is welcomed with, and answers every
    trigger with the frame's result, until the server says bye."""

    def __init__(self, rig: Rig, views: Sequence[str], sources: Sequence[FrameSource],
                 backgrounds: Sequence[BackgroundModel], settings: ClientSettings, *,
                 params: SegmentParams | None = None, tracker_factory: TrackerFactory | None = None,
                 context: zmq.Context | None = None) -> None:
        self.settings = settings
        self.views = tuple(views)
        self.cameras = [rig[v] for v in self.views]
        self.sources = list(sources)
        self.backgrounds = list(backgrounds)
        self.params, self.tracker_factory = params, tracker_factory
        self._context = context
        # ``instance`` tells the server a hello again from this process (keep me as I am) from a restarted one.
        self.hello = Hello(client=settings.name, views=self.views,
                           sizes=tuple((int(c.size[0]), int(c.size[1])) for c in self.cameras),
                           track=tracker_factory is not None, instance=secrets.token_hex(6),
                           rates=tuple(_rate(source) for source in self.sources))
        self.sent = 0  # results sent (not counting end-of-file notices)
        self.session = ""
        self.grid: VoxelGrid | None = None
        self.pipeline: ClientPipeline | None = None
        self._period: int | None = None  # frames in the files, once --loop has seen their end
        self._pending: deque[ServerMessage] = deque()  # messages read behind a trigger, handled after it
        self._socket: zmq.Socket | None = None
        self._link: ServerLink | None = None
        self._sent_log = None

    def run(self) -> int:
        """Serve triggers until the server says bye or is gone (returns the number of frames sent)."""
        self._connect()
        try:
            self._start(self._handshake())
            return self._serve()
        finally:
            self._close()

    # -- the connection ----------------------------------------------------------------------------------------------

    def _connect(self) -> None:
        socket = (self._context or zmq.Context.instance()).socket(zmq.DEALER)
        socket.setsockopt(zmq.IDENTITY, self.settings.name.encode())
        socket.setsockopt(zmq.MAXMSGSIZE, CLIENT_MAX_MESSAGE)
        socket.setsockopt(zmq.LINGER, 1000)
        if self.settings.keys is not None:
            secure_client(socket, self.settings.keys, name=self.settings.key_name)
        self._socket, self._link = socket, ServerLink(socket)
        socket.connect(self.settings.server)

    def _close(self) -> None:
        if self._sent_log is not None:
            self._sent_log.close()
        if self._link is not None:
            self._link.close()
        if self._socket is not None:
            self._socket.close(linger=500)
        for s in self.sources:
            s.close()

    def _send(self, frames: list) -> None:
        self._socket.send_multipart(frames, copy=False)  # type: ignore[union-attr]

    # -- the handshake -----------------------------------------------------------------------------------------------

    def _handshake(self) -> Welcome:
        """Send the hello and wait for the welcome; gives up only when the server has been unreachable for
        ``settings.wait`` seconds (a client may start before its server), saying every few seconds that it waits."""
        s, socket, link = self.settings, self._socket, self._link
        hello = self.hello.pack()
        self._send(hello)
        connections = link.connections
        last_report = time.monotonic()
        while True:
            if socket.poll(200):
                msg = wire.unpack(socket.recv_multipart(copy=False), expect=FROM_SERVER)
                if msg.kind == Welcome.KIND:
                    return Welcome.from_message(msg)
                if msg.kind == Refuse.KIND:
                    raise Refused(f"server {s.server} refused client {s.name}: {Refuse.from_message(msg).reason}")
                # A client restarted under the same name can receive triggers (and a bye) meant for its predecessor
                # until the server has read this hello: they are not for us yet.
                continue
            away = link.unreachable_for()
            if link.connections > max(connections, 1):
                # Reconnected (a server restarted while we waited): what was queued for the old connection is lost.
                self._send(hello)
            connections = link.connections
            if link.auth_failed:
                # The server's authenticator turned our key down: waiting will not change that.
                raise Refused(f"server {s.server} refused client {s.name}: {link.failure}")
            if away > s.wait:
                why = (f"; {link.failure}" if link.failure
                       else " (is vhcap-server running there, and the address right?)")
                raise TimeoutError(f"client {s.name}: no server at {s.server} for {s.wait:g} s{why}")
            if time.monotonic() - last_report >= WAIT_REPORT_S:
                last_report = time.monotonic()
                if link.connected:
                    log.info("client %s: connected to %s, waiting for its welcome (the server is busy)", s.name,
                             s.server)
                else:
                    log.info("client %s: waiting for the server at %s (%.0f s of %g s)%s", s.name, s.server, away,
                             s.wait, f": {link.failure}" if link.failure else "")

    def _start(self, welcome: Welcome) -> None:
        """The first welcome: build and warm up the pipeline, then say ready."""
        grid = welcome.grid
        log.info("client %s: welcomed by %s; grid %s over %s..%s", self.settings.name, self.settings.server,
                 grid.shape, grid.lower.tolist(), grid.upper.tolist())
        self._build(grid)
        self._send(Ready(client=self.settings.name).pack())
        self.session = welcome.session
        if self.settings.sent_log:
            self._sent_log = open(self.settings.sent_log, "a", encoding="utf-8")

    def _build(self, grid: VoxelGrid) -> None:
        self.grid = grid
        self.pipeline = ClientPipeline(self.cameras, self.backgrounds, grid, params=self.params,
                                       tracker_factory=self.tracker_factory)
        seconds = warm_up_in_touch(self._socket, self.pipeline, self.settings.name)
        log.info("client %s: kernels ready in %.2f s", self.settings.name, seconds)

    def _welcome(self, welcome: Welcome) -> None:
        """The answer to a hello again: (re)registered, perhaps by a new server, perhaps on another grid."""
        if welcome.grid != self.grid:
            self._build(welcome.grid)
        if welcome.session != self.session:
            self.session = welcome.session
            log.info("client %s: joined server session %s", self.settings.name, self.session)
        self._send(Ready(client=self.settings.name).pack())

    # -- the capture -------------------------------------------------------------------------------------------------

    def _serve(self) -> int:
        s, socket = self.settings, self._socket
        last_trigger = last_hello = time.monotonic()
        while True:
            if not self._pending and not socket.poll(500):
                now = time.monotonic()
                away = self._link.unreachable_for()
                if away > s.idle_timeout:
                    log.warning("client %s: the server has been unreachable for %.0f s; it is gone, stopping",
                                s.name, away)
                    return self.sent
                if now - max(last_trigger, last_hello) > s.rehello_after:
                    # Quiet for a while: the server may have restarted and not know us. Saying hello again is
                    # harmless to a server that does (it answers welcome, and we say ready again).
                    log.info("client %s: no trigger for %.0f s; saying hello again", s.name, now - last_trigger)
                    self._send(self.hello.pack())
                    last_hello = now
                continue
            try:
                msg = _newest(socket, self._pending)
            except wire.WireError as exc:
                log.warning("client %s: dropped a bad message from the server: %s", s.name, exc)
                continue
            if isinstance(msg, Bye):
                log.info("client %s: the server ended the capture after %d frames", s.name, self.sent)
                return self.sent
            if isinstance(msg, Refuse):
                raise Refused(f"server refused client {s.name}: {msg.reason}")
            if isinstance(msg, Welcome):
                self._welcome(msg)
                continue
            last_trigger = time.monotonic()
            self._trigger(msg)

    def _trigger(self, trigger: Trigger) -> None:
        """Grab, process and send the triggered frame (an end-of-file notice when the files have ended)."""
        s, frame = self.settings, trigger.frame
        t0 = time.perf_counter()
        frames, capture_times = grab_all(self.sources, frame % self._period if self._period else frame)
        if s.loop and self._period is None and frame > 0 and any(f is None for f in frames):
            # The files' length, not this frame's number: a client restarted mid-capture first reads past the
            # end at whatever frame the server has reached.
            counts = [n for n in (src.frame_count() for src in self.sources) if n]
            self._period = min(counts) if len(counts) == len(self.sources) else frame
            log.info("client %s: the files hold %d frames; playing them again", s.name, self._period)
            frames, capture_times = grab_all(self.sources, frame % self._period)
        decode_ms = (time.perf_counter() - t0) * 1e3
        if any(f is None for f in frames):
            self._send(Result.end_of_files(s.name, frame, self.views, capture_times).pack())
            return
        part = self.pipeline.process(frame, frames, predicted_in_world=trigger.predicted3d,
                                     corrections=trigger.corrections, corrections_frame=trigger.corrections_frame)
        shown = previews(frames, self.pipeline.masks) if s.preview_every and frame % s.preview_every == 0 else None
        self._send(Result.of_part(s.name, frame, capture_times, part,
                                  timings_ms={"decode": decode_ms, **part.timings_ms}, previews=shown).pack())
        self.sent += 1
        if self._sent_log is not None:
            self._sent_log.write(f"{self.session} {frame}\n")
            self._sent_log.flush()


def _rate(source: FrameSource) -> float:
    """The frames per second a source says it delivers (a file's container, a camera's mode; 0 when it does not)."""
    try:
        rate = float(source.mode[2])
    except (AttributeError, TypeError, ValueError):
        return 0.0
    return rate if math.isfinite(rate) and 0 < rate < 1000 else 0.0


def run_client(rig: Rig, views: Sequence[str], sources: Sequence[FrameSource],
               backgrounds: Sequence[BackgroundModel], settings: ClientSettings, *,
               params: SegmentParams | None = None, tracker_factory: TrackerFactory | None = None,
               context: zmq.Context | None = None) -> int:
    """Serve triggers until the server says bye (returns the number of frames sent): :meth:`CaptureClient.run`."""
    return CaptureClient(rig, views, sources, backgrounds, settings, params=params, tracker_factory=tracker_factory,
                         context=context).run()
