"""The capture server: registers clients, triggers frames, assembles and merges them, records and shows them.

One ROUTER socket serves every client (the messages are :mod:`vhcap.formats.messages`). Each frame: send the trigger
to every active client, collect their results until all have answered or ``timeout`` passes, then merge what came
(:func:`vhcap.server.merge.merge_frame`), record it and show it. A result for an older frame is late: it is logged and
dropped, never mixed into another frame. A client that misses ``drop_after`` frames in a row is no longer waited for
(its views are missing, so frames are incomplete) until it says hello again.

With a triangulator, the server also keeps the parts' 3D state (:class:`vhcap.server.merge.LiveParts`, the feature
pipeline's 3D half) and sends each trigger with the parts' predicted 3D positions for that frame (buffer
``predicted3d``, float64 (5, 3), NaN where unknown) and, to each client, what its views' trackers must correct after
the frame before (buffer ``corrections``): the clients start, guide and correct their views' trackers from them. A
client that does not know the buffers ignores them.
"""

from __future__ import annotations

import json
import logging
import resource
import secrets
import signal
import threading
import time
from collections import deque
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable, Sequence

import numpy as np
import zmq

from vhcap import CAMERA_FPS
from vhcap.calib import Rig, dumps_rig
from vhcap.formats import wire
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.keys import secure_server
from vhcap.formats.messages import (
    FROM_CLIENT,
    Bye,
    ClientFrame,
    Hello,
    Ready,
    Refuse,
    Result,
    Trigger,
    Warming,
    Welcome,
    sender,
)
from vhcap.formats.recording import (
    LOW_DISK_SECONDS,
    STATUS_COMPLETE,
    FrameRecord,
    RecordingFull,
    RecordingWriter,
    estimate_frame_bytes,
    room_for,
)
from vhcap.server.merge import (
    LiveParts,
    merge_frame,
    warm_up_parts,
)

log = logging.getLogger(__name__)

#: Results carry a hull of at most the grid's voxel count in bytes (RLE never grows past one varint per voxel).
SERVER_MAX_MESSAGE_FLOOR = 4 * 1024 * 1024
#: Latency medians are over the last this many frames; at most this many named stages are kept.
LATENCY_WINDOW, MAX_STAGES = 4096, 32
#: Messages queued per peer in each direction (ZeroMQ's high-water marks).
RECEIVE_QUEUE = 256
#: A client that joined and is still compiling its kernels says ``warming`` every couple of seconds; while one has
#: been heard from within this many seconds, the server waits for it beyond ``wait_clients``.
WARMING_GRACE_S = 10.0
#: Seconds the server waits for its clients to get ready (``vhcap-server --wait-clients``).
DEFAULT_WAIT_CLIENTS_S = 60.0
#: Once this many frames are recorded (about a second in, at a camera's rate), the free space is checked again at
#: their measured size.
_MEASURED_AFTER_FRAMES = int(CAMERA_FPS)


@dataclass(frozen=True)
class ServerSettings:
    bind: str = "tcp://127.0.0.1:5555"
    clients: int = 2  # wait for this many clients before the first trigger
    wait_clients: float = DEFAULT_WAIT_CLIENTS_S  # seconds
    fps: float = 0.0  # trigger rate; 0 = as fast as the clients answer
    frames: int | None = None  # stop after this many frames
    timeout: float = 1.0  # seconds to wait for a frame's results
    first_frame_timeout: float = 20.0  # ... while a client has sent no frame yet (its first frames compile kernels)
    drop_after: int = 3  # consecutive missed frames before a client is no longer waited for
    catch_up: float = 0.1  # seconds to wait, once the active clients have answered, for a dropped one still talking


@dataclass
class _Client:
    identity: bytes
    views: tuple[str, ...]
    ready: bool = False
    active: bool = True
    missed: int = 0
    eof: bool = False
    frames: int = 0
    heard: float = 0.0  # time.monotonic() of its last result, in time or late
    instance: str | None = None  # the client process's own id (a restarted client has a new one)


@dataclass
class CaptureStats:
    frames: int = 0
    complete: int = 0
    incomplete: int = 0
    late_results: int = 0
    bad_messages: int = 0
    refused: int = 0
    seconds: float = 0.0
    warm_up_s: float = 0.0  # compiling and loading the server's kernels, before the first trigger (not in fps)
    disk_full: bool = False  # the recording stopped the capture: its volume filled up
    frames_safe: int | None = None  # when the recording stopped the capture: the frames its journal keeps
    latency_ms: dict[str, deque[float]] = field(default_factory=dict)
    #: Per view that was missing from some frames: {"frames": how many, "first": the first such frame, "last": the
    #: last, "since": the frame its current (or last) gap began}.
    missing: dict[str, dict[str, int]] = field(default_factory=dict)

    def note_missing(self, frame: int, views: Sequence[str], present: Sequence[bool]) -> None:
        for view, here in zip(views, present):
            if here:
                continue
            gap = self.missing.setdefault(view, {"frames": 0, "first": frame, "last": frame, "since": frame})
            if gap["last"] != frame - 1 and gap["frames"]:
                gap["since"] = frame
            gap["frames"] += 1
            gap["last"] = frame

    @property
    def complete_fraction(self) -> float:
        return self.complete / self.frames if self.frames else 0.0

    def note(self, stage: str, ms: float) -> None:
        """One latency sample; only the last LATENCY_WINDOW per stage are kept, and at most MAX_STAGES stages (the
        clients name theirs), so that hours of capture do not grow the server."""
        if stage not in self.latency_ms:
            if len(self.latency_ms) >= MAX_STAGES:
                return
            self.latency_ms[stage] = deque(maxlen=LATENCY_WINDOW)
        self.latency_ms[stage].append(ms)

    @property
    def fps(self) -> float:
        return self.frames / self.seconds if self.seconds > 0 else 0.0

    def summary(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "latency_ms"}
        d["fps"] = self.fps
        d["complete_fraction"] = self.complete_fraction
        d["latency_ms"] = {k: float(np.median(list(v))) for k, v in self.latency_ms.items() if v}
        d["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # Linux: kilobytes
        return d


class CaptureServer:
    def __init__(self, rig: Rig, grid: VoxelGrid, settings: ServerSettings, *, record: str | Path | None = None,
                 triangulate: Callable[..., LiveParts] | None = None,
                 on_frame: Callable[[FrameRecord], None] | None = None,
                 on_preview: Callable[[int, str, bytes, bytes], None] | None = None,
                 keys: str | Path | None = None, context: zmq.Context | None = None,
                 predict: bool | None = None) -> None:
        self.rig, self.grid, self.settings = rig, grid, settings
        self.on_frame, self.on_preview = on_frame, on_preview
        #: The parts' 3D state (``triangulate(cameras, fps=...)``, e.g. :func:`vhcap.server.merge.live_parts`), and
        #: whether its prediction and corrections go with every trigger (``predict``; default: when there is one).
        #: Its motion model runs at the trigger rate, or the cameras' when the server triggers as fast as the
        #: clients answer.
        self._predict = triangulate is not None and (predict is None or bool(predict))
        self._predict_fps = settings.fps if settings.fps > 0 else CAMERA_FPS
        self.triangulate = triangulate(rig.cameras, fps=self._predict_fps) if triangulate is not None else None
        self.ctx = context or zmq.Context.instance()
        self.socket = self.ctx.socket(zmq.ROUTER)
        self.socket.setsockopt(zmq.MAXMSGSIZE, max(SERVER_MAX_MESSAGE_FLOOR, 2 * grid.n_voxels))
        self.socket.setsockopt(zmq.LINGER, 500)
        # A client restarted under its old name connects with its old identity before the server has noticed the
        # dead connection: the new connection takes the name over (ZeroMQ would otherwise ignore it).
        self.socket.setsockopt(zmq.ROUTER_HANDOVER, 1)
        # Bounded queues: a peer that floods the server fills its own pipe, not the server's memory.
        self.socket.setsockopt(zmq.RCVHWM, RECEIVE_QUEUE)
        self.socket.setsockopt(zmq.SNDHWM, RECEIVE_QUEUE)
        #: Names this run of the server: clients log it with what they send, so that results can be matched to the
        #: recording of the server that received them (a restarted server is a new session).
        self.session = secrets.token_hex(6)
        self.auth = None
        if keys is not None:
            self.auth = secure_server(self.socket, self.ctx, keys)
        self.socket.bind(settings.bind)
        self.endpoint = self.socket.getsockopt_string(zmq.LAST_ENDPOINT)
        self.clients: dict[str, _Client] = {}
        #: Frames per second each view's camera says it delivers (from the clients' hellos).
        self.camera_rates: dict[str, float] = {}
        self.stats = CaptureStats()
        self.writer = None
        if record is not None:
            self.writer = RecordingWriter(record, {
                "rig_toml": dumps_rig(rig), "grid_lo": grid.lower.tolist(), "grid_hi": grid.upper.tolist(),
                "grid_shape": list(grid.shape), "views": list(rig.names),
                "settings": {**asdict(settings), "session": self.session}})
        self._stop = False

    # -- messages ---------------------------------------------------------------------------------------------------

    def _send(self, identity: bytes, frames: list) -> None:
        try:
            self.socket.send_multipart([identity, *frames], copy=False, flags=zmq.NOBLOCK)
        except zmq.Again:
            log.warning("client %s is not keeping up: a message to it was dropped", identity.decode(errors="replace"))

    def _receive(self, timeout_ms: int) -> tuple[bytes, wire.Message] | None:
        if not self.socket.poll(max(0, timeout_ms)):
            return None
        parts = self.socket.recv_multipart(copy=False)
        identity = parts[0].bytes
        try:
            return identity, wire.unpack(parts[1:], max_buffer_bytes=max(SERVER_MAX_MESSAGE_FLOOR, 2 * self.grid.n_voxels),
                                         expect=FROM_CLIENT)
        except wire.WireError as exc:
            self.stats.bad_messages += 1
            log.warning("dropped a bad message from %r: %s", identity[:40], exc)
            return identity, None  # type: ignore[return-value]

    def _handshake(self, identity: bytes, msg: wire.Message) -> None:
        if msg.kind == Hello.KIND:
            self._hello(identity, msg)
            return
        try:
            note = Warming.from_message(msg) if msg.kind == Warming.KIND else Ready.from_message(msg)
        except wire.WireError as exc:
            self.stats.bad_messages += 1
            log.warning("dropped a bad %s: %s", msg.kind, exc)
            return
        name = note.client
        client = self.clients.get(name)
        if client is None or client.identity != identity:
            self.stats.bad_messages += 1
            log.warning("dropped a %s from an unknown client %r", msg.kind, name[:40])
            return
        client.heard = time.monotonic()
        if isinstance(note, Warming):
            log.debug("client %s is still warming up", name)
            return
        client.ready = True
        log.info("client %s is ready", name)

    def _hello(self, identity: bytes, msg: wire.Message) -> None:
        try:
            hello = Hello.from_message(msg)
        except wire.WireError as exc:
            self._refuse(identity, str(msg.header.get("client"))[:40], str(exc))
            return
        reason = self._check_hello(hello)
        if reason is not None:
            self._refuse(identity, hello.client, reason)
            return
        name, views, instance = hello.client, hello.views, hello.instance
        known = self.clients.get(name)
        if (known is not None and instance and known.instance == instance
                and known.identity == identity and known.views == views):
            # The same running client saying hello again (it heard no trigger for a while, e.g. while the server
            # waited for the others): welcome it, and keep it as it is, ready and counted.
            log.debug("client %s said hello again", name)
        else:
            for other in [n for n, c in self.clients.items() if n != name and set(c.views) & set(views)]:
                log.info("client %s takes over view(s) of client %s, which is gone", name, other)
                del self.clients[other]  # inactive (else the hello was refused): forget it, so names do not pile up
            self.clients[name] = _Client(identity=identity, views=views, heard=time.monotonic(), instance=instance)
            log.info("client %s %s with views %s", name, "rejoined" if known is not None else "joined",
                     ", ".join(views))
        self._note_rates(hello)
        self._send(identity, Welcome(grid=self.grid, fps=self.settings.fps, views=tuple(self.rig.names),
                                     session=self.session).pack())

    def _note_rates(self, hello: Hello) -> None:
        """Keep the frame rates the client's cameras say they deliver, and record their median as the recording's
        ``camera_fps`` (with ``camera_fps_source``): the rate the frames were taken at, whatever pace the triggers
        had, for the fit and the BVH's frame time."""
        rates = {view: rate for view, rate in zip(hello.views, hello.rates) if rate > 0}
        if not rates or all(self.camera_rates.get(view) == rate for view, rate in rates.items()):
            return
        self.camera_rates.update(rates)
        fps = self.camera_fps
        listed = ", ".join(f"{v} {r:g}" for v, r in sorted(self.camera_rates.items()))
        if max(self.camera_rates.values()) > 1.01 * min(self.camera_rates.values()):
            log.warning("the cameras deliver different frame rates (%s): recording %.3f fps, their median", listed, fps)
        if self.writer is not None and self.writer.stopped is None:
            source = f"the clients' cameras: {listed}"
            try:
                self.writer.update_settings(camera_fps=fps, camera_fps_source=source)
            except OSError as exc:  # a full disk: the frames matter more; the fit can be told the rate
                log.warning("could not record the cameras' frame rate (%s); give vhcap-fit --fps %g", exc, fps)
        self._predict_at_camera_rate()  # also for a client that joins once the capture runs

    def _refuse(self, identity: bytes, name: str, reason: str) -> None:
        self.stats.refused += 1
        log.warning("refused client %r: %s", name, reason)
        self._send(identity, Refuse(reason=reason).pack())

    def _check_hello(self, hello: Hello) -> str | None:
        """Why this server cannot take a well-formed hello (views its rig does not have or sees at other sizes,
        views an active client holds), or None."""
        name, views = hello.client, hello.views
        for view, size in zip(views, hello.sizes):
            if view not in self.rig.names:
                return f"unknown view {view!r}: the server's rig has {', '.join(self.rig.names)}"
            if tuple(size) != tuple(self.rig[view].size):
                return (f"view {view} sends {size[0]}x{size[1]} images, the rig says "
                        f"{self.rig[view].size[0]}x{self.rig[view].size[1]}")
        for other, client in self.clients.items():
            taken = set(views) & set(client.views)
            if other != name and client.active and taken:
                return f"view(s) {', '.join(sorted(taken))} already belong to client {other}"
        return None

    # -- the capture loop -------------------------------------------------------------------------------------------

    def request_stop(self, *_args) -> None:
        self._stop = True

    def _answer_handshakes(self, timeout_ms: int) -> None:
        """Before the capture: handle one hello, warming or ready arriving within ``timeout_ms`` (others are dropped:
        nothing has been triggered yet)."""
        got = self._receive(timeout_ms)
        if got and got[1] is not None and got[1].kind in (Hello.KIND, Warming.KIND, Ready.KIND):
            self._handle(*got, frame=-1, t_trigger=0.0)

    def wait_for_clients(self) -> None:
        """Until ``clients`` clients are ready. After ``wait_clients`` seconds, start with those that are, or give up
        when none is; but not while a client that joined is still warming up and saying so (its first start on a
        fresh install compiles for a minute or more)."""
        deadline = time.monotonic() + self.settings.wait_clients
        while sum(c.ready for c in self.clients.values()) < self.settings.clients and not self._stop:
            now = time.monotonic()
            warming = [n for n, c in self.clients.items() if not c.ready and now - c.heard < WARMING_GRACE_S]
            if now >= deadline and not warming:
                n_ready = sum(c.ready for c in self.clients.values())
                if not n_ready:
                    raise TimeoutError(f"no client got ready within {self.settings.wait_clients:g} s on {self.endpoint}")
                log.warning("only %d of %d clients are ready; starting anyway", n_ready, self.settings.clients)
                return
            self._answer_handshakes(500)

    def warm_up(self) -> float:
        """Run once every kernel a frame runs on the server (merge and RLE, triangulation, the prediction, and the
        ``on_frame`` hook's own through its ``warm_up(record)``: the live view's decoding, the live fit) on a made-up
        frame (:func:`vhcap.server.merge.warm_up_parts`), touching nothing of the capture. On a fresh install numba
        compiles them on first use, 16-30 s on two cores: inside the capture that stalled the first frame until the
        clients gave up. Returns the seconds it took."""
        t0 = time.perf_counter()
        parts = self.triangulate.afresh() if self.triangulate is not None else None  # the capture's own stays
        for _ in range(3 if parts is not None else 1):
            record = merge_frame(self.rig, self.grid, -1, 0.0, warm_up_parts(self.rig, self.grid), {},
                                 triangulate=parts)
            if parts is not None:
                parts.predicted()
                parts.corrections_for(range(len(self.rig.names)))
        hook_warm_up = getattr(self.on_frame, "warm_up", None)
        if hook_warm_up is not None:
            hook_warm_up(record)
        return time.perf_counter() - t0

    def _warm_up_while_waiting(self) -> None:
        """:meth:`warm_up` in a thread while the clients join (they warm up their own kernels meanwhile); returns
        once both are done, answering hellos all the while. A failing warm-up is logged, not fatal: the capture
        then compiles as it goes, as before."""
        result: dict[str, object] = {}

        def work() -> None:
            try:
                result["seconds"] = self.warm_up()
            except Exception as exc:  # noqa: BLE001 - logged with its traceback below, in the main thread
                result["error"] = exc

        thread = threading.Thread(target=work, name="vhcap-server-warm-up", daemon=True)
        t0 = time.monotonic()
        thread.start()
        self.wait_for_clients()
        said = time.monotonic()
        while thread.is_alive() and not self._stop:
            self._answer_handshakes(200)
            if time.monotonic() - said > 5.0:
                log.info("still compiling the server's kernels (%.0f s so far; once per install, later starts load "
                         "them from numba's cache)", time.monotonic() - t0)
                said = time.monotonic()
        if self._stop:
            return  # stopped while compiling: the thread is a daemon, and nothing waits for its result
        thread.join()
        if "error" in result:
            log.error("warming up the server's kernels failed; the first frames may be late", exc_info=result["error"])
        else:
            self.stats.warm_up_s = float(result.get("seconds", 0.0))
            log.info("server kernels ready in %.2f s", self.stats.warm_up_s)

    def capture_frame(self, frame: int) -> FrameRecord | None:
        """Trigger one frame, collect and merge it. None when every client has run out of frames."""
        s = self.settings
        trigger_time = time.time()
        t_trigger = time.perf_counter()
        targets = [n for n, c in self.clients.items() if c.ready and not c.eof]
        if not targets:
            return None
        # Dropped clients still get triggers (a slow one can catch up), but only active ones are waited for; with
        # none active, the whole timeout is theirs to come back in, which also paces the loop.
        predicted = self._prediction()
        trigger = Trigger(frame=frame, time=trigger_time, predicted3d=predicted).pack()
        for name in targets:
            corrections = self._corrections(self.clients[name].views)
            if corrections is None:
                self._send(self.clients[name].identity, trigger)
            else:
                self._send(self.clients[name].identity, Trigger(
                    frame=frame, time=trigger_time, predicted3d=predicted, corrections=corrections,
                    corrections_frame=self.triangulate.corrections_frame).pack())
        waiting = {n for n in targets if self.clients[n].active}
        idle = not waiting
        # A dropped client that is still sending (late) results gets a short while after the active ones have
        # answered: without it, one that fell a frame behind (a stall) would answer each frame just after the server
        # moved on, and never be in time again.
        now = time.monotonic()
        behind = {n for n in targets if not self.clients[n].active and now - self.clients[n].heard < 1.0}
        catch_up_until: float | None = None
        parts: list[ClientFrame] = []
        capture_times: dict[str, float] = {}
        fresh = any(self.clients[n].frames == 0 for n in waiting)
        deadline = time.monotonic() + (max(s.timeout, s.first_frame_timeout) if fresh else s.timeout)
        while not self._stop:
            until = deadline
            if not (waiting or idle):
                if not behind:
                    break
                if catch_up_until is None:
                    catch_up_until = min(deadline, time.monotonic() + s.catch_up)
                until = catch_up_until
            got = self._receive(int((until - time.monotonic()) * 1000))
            if got is None:
                break
            identity, msg = got
            if msg is None:
                continue
            name, result = self._handle(identity, msg, frame=frame, t_trigger=t_trigger)
            if name is None:
                continue
            waiting.discard(name)
            behind.discard(name)
            if result is None:  # a bye
                continue
            idle = False
            part = result.part
            if part is not None:  # else the end of its files
                parts.append(part)
                capture_times.update(zip(result.views, result.capture_times))
        for name in waiting:  # active clients that did not answer in time
            client = self.clients[name]
            client.missed += 1
            if client.missed >= s.drop_after and client.active:
                client.active = False
                log.warning("client %s missed %d frames in a row; not waiting for it until it answers a frame in time",
                            name, client.missed)
        triggered = [self.clients[n] for n in targets if n in self.clients]
        if not parts and any(c.eof for c in triggered) and all(c.eof or not c.active for c in triggered):
            return None  # the files have ended: no frame, rather than an empty one
        t_merge = time.perf_counter()
        try:
            record = merge_frame(self.rig, self.grid, frame, trigger_time, parts, capture_times,
                                 triangulate=self.triangulate)
        except Exception:  # the features come from the network: a bad frame must not end the capture
            if self.triangulate is None:
                raise
            log.exception("frame %d: the parts' 3D state could not be updated; starting it afresh", frame)
            self.triangulate = self.triangulate.afresh()
            record = merge_frame(self.rig, self.grid, frame, trigger_time, parts, capture_times)
        # The parts' 3D (the feature pipeline's 3D half) is its own stage; "merge" is the hulls' AND and the rest.
        parts_ms = self.triangulate.last_solve_ms if self.triangulate is not None and parts else 0.0
        self.stats.note("merge", (time.perf_counter() - t_merge) * 1e3 - parts_ms)
        if self.triangulate is not None and parts:
            self.stats.note("parts", parts_ms)
        return record

    def _prediction(self) -> np.ndarray | None:
        """The parts' predicted 3D positions for the frame, (5, 3) world metres (None without a prediction)."""
        if self.triangulate is None or not self._predict:
            return None
        return np.ascontiguousarray(self.triangulate.predicted(), np.float64)

    def _corrections(self, views: Sequence[str]) -> np.ndarray | None:
        """What a client's trackers (of ``views``) must correct after the frame before; None when nothing."""
        if self.triangulate is None or not self._predict or not len(self.triangulate.corrections):
            return None
        names = list(self.rig.names)
        rows = self.triangulate.corrections_for([names.index(v) for v in views if v in names])
        return rows if len(rows) else None

    def _handle(self, identity: bytes, msg: wire.Message, *, frame: int, t_trigger: float):
        """:meth:`_dispatch`, but a bug in handling one message must not end hours of capture: it is logged with its
        traceback, counted as a bad message and dropped ((None, None))."""
        try:
            return self._dispatch(identity, msg, frame, t_trigger)
        except Exception:
            self.stats.bad_messages += 1
            log.exception("a %s message from %r could not be handled; dropped it", msg.kind, identity[:40])
            return None, None

    def _dispatch(self, identity: bytes, msg: wire.Message, frame: int,
                  t_trigger: float) -> tuple[str | None, Result | None]:
        """Act on one message while frame ``frame`` is being collected: (client name, its result) for a result of
        this frame (perhaps the end of its files), (name, None) for a bye, (None, None) otherwise."""
        if msg.kind in (Hello.KIND, Warming.KIND, Ready.KIND):
            self._handshake(identity, msg)
            return None, None
        try:
            name = Bye.from_message(msg).client if msg.kind == Bye.KIND else sender(msg)
        except wire.WireError as exc:
            self.stats.bad_messages += 1
            log.warning("dropped a %s that names no client: %s", msg.kind, exc)
            return None, None
        client = self.clients.get(name) if name is not None else None
        if client is None or client.identity != identity:
            self.stats.bad_messages += 1
            log.warning("dropped a %s from an unregistered client %r", msg.kind, str(name)[:40])
            return None, None
        if msg.kind == Bye.KIND:
            client.active = False
            return name, None
        result = self._result(name, client, msg, frame, t_trigger)
        return (name, result) if result is not None else (None, None)

    def _result(self, name: str, client: _Client, msg: wire.Message, frame: int, t_trigger: float) -> Result | None:
        """The client's result of this frame (checked against its views and the grid, its hull too: here, inside
        the guarded handler, a bad hull must not reach the merge, outside it); None for a late or malformed one."""
        client.heard = time.monotonic()
        try:
            result = Result.from_message(msg, views=client.views, grid=self.grid)
        except wire.WireError as exc:
            self.stats.bad_messages += 1
            log.warning("dropped a malformed result from %s (now at frame %d): %s", name, frame, exc)
            return None
        if result.frame != frame:
            self.stats.late_results += 1
            log.info("late result of frame %d from %s (now at frame %d): dropped", result.frame, name, frame)
            return None
        client.missed, client.active = 0, True
        if result.eof:
            client.eof = True
            return result
        client.frames += 1
        if self.on_preview is not None:
            for k, (jpeg, png) in result.previews.items():
                self.on_preview(frame, client.views[k], jpeg, png)
        for stage, ms in result.timings_ms.items():
            self.stats.note(stage, ms)
        self._lap("round_trip", t_trigger)
        return result

    def _lap(self, stage: str, t0: float) -> None:
        self.stats.note(stage, (time.perf_counter() - t0) * 1e3)

    @property
    def camera_fps(self) -> float | None:
        """The median of the rates the clients' cameras say they deliver; None before any has said one."""
        return float(np.median(list(self.camera_rates.values()))) if self.camera_rates else None

    def _predict_at_camera_rate(self) -> None:
        """Without a fixed trigger rate, predict the parts at the rate the clients' cameras deliver (what the frames
        are apart in time), not at the default :data:`CAMERA_FPS`."""
        fps = self.camera_fps
        if self.settings.fps > 0 or fps is None:
            return
        if fps != self._predict_fps:
            log.info("predicting the parts at the cameras' %g fps", fps)
            self._predict_fps = fps
            if self.triangulate is not None:
                self.triangulate = self.triangulate.afresh(fps)
            camera_rate = getattr(self.on_frame, "camera_rate", None)  # the live fit's motion filter
            if camera_rate is not None:
                camera_rate(fps)

    def run(self) -> CaptureStats:
        """Capture until ``frames``, the end of every client's files, or SIGINT/SIGTERM; then close the recording,
        and the ``on_frame`` hook where it has a ``close()`` (the live fit's worker fits what it was handed)."""
        previous = {sig: signal.signal(sig, self.request_stop) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            self._warm_up_while_waiting()
            self._predict_at_camera_rate()
            self.check_disk()
            t0 = time.perf_counter()
            frame = 0
            period = 1.0 / self.settings.fps if self.settings.fps > 0 else 0.0
            while not self._stop and (self.settings.frames is None or frame < self.settings.frames):
                t_frame = time.perf_counter()
                record = self.capture_frame(frame)
                if record is None:
                    log.info("every client has run out of frames")
                    break
                self._keep(record)
                frame += 1
                self.stats.seconds = time.perf_counter() - t0
                if period:
                    time.sleep(max(0.0, period - (time.perf_counter() - t_frame)))
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
            for client in self.clients.values():
                self._send(client.identity, Bye().pack())
            if self.writer is not None:
                self.writer.close()
                stopped = self.writer.stopped  # appending or, at the close, packing ran out of room
                if stopped is not None:
                    self.stats.disk_full, self.stats.frames_safe = stopped.disk_full, stopped.frames_safe
            self.socket.close(linger=500)
            if self.auth is not None:
                self.auth.stop()
            close_hook = getattr(self.on_frame, "close", None)  # the live fit's worker: its last frames, then ends
            if close_hook is not None:
                close_hook()
        return self.stats

    def check_disk(self, frame_bytes: float | None = None) -> float | None:
        """Warn when the recording's volume holds less than LOW_DISK_SECONDS of capture at the trigger rate (a
        camera's, CAMERA_FPS, when triggering as fast as the clients answer), saying how long it lasts.
        ``frame_bytes``: as measured on the frames recorded so far, else a generous estimate from the grid. Returns the
        seconds the free space holds (None without a recording)."""
        if self.writer is None:
            return None
        how = "measured" if frame_bytes is not None else "estimated from the grid"
        if frame_bytes is None:
            frame_bytes = estimate_frame_bytes(self.grid, n_views=len(self.rig.names))
        try:
            free, seconds = room_for(self.writer.path, frame_bytes, fps=self._predict_fps)
        except OSError as exc:
            log.warning("cannot tell the free space for %s: %s", self.writer.path, exc)
            return None
        if seconds < LOW_DISK_SECONDS:
            log.warning("only %s free for %s: at %.1f kB a frame (%s) and %g fps that holds about %s of capture "
                        "(in the journal, and in the recording packed from it at the end); the recording stops the "
                        "capture when the disk is full",
                        f"{free / 1e6:.1f} MB" if free >= 1e6 else f"{free // 1000} kB", self.writer.path,
                        frame_bytes / 1e3, how, self._predict_fps,
                        f"{seconds / 60:.1f} min" if seconds >= 60 else f"{seconds:.2g} s")
        return seconds

    def _keep(self, record: FrameRecord) -> None:
        self.stats.frames += 1
        if record.status == STATUS_COMPLETE:
            self.stats.complete += 1
        else:
            self.stats.incomplete += 1
            self.stats.note_missing(record.frame, self.rig.names, np.isfinite(record.capture_times))
        if self.writer is not None and self.writer.stopped is None:
            t = time.perf_counter()
            try:
                self.writer.append(record)
            except RecordingFull:  # the journal is synced up to the last whole frame; run() closes the rest
                log.warning("frame %d could not be recorded; stopping the capture", record.frame)
                self._stop = True
            else:
                self._lap("record", t)
                if self.writer.n_frames == _MEASURED_AFTER_FRAMES:
                    self.check_disk(self.writer.n_bytes / self.writer.n_frames)
        if self.on_frame is not None:
            t = time.perf_counter()
            self.on_frame(record)
            self._lap("view", t)

    def missing_report(self) -> list[str]:
        """One line per client (or camera with no client) whose views were missing from frames of the capture:
        which, from which frame, and how many frames."""
        owner = {v: name for name, c in self.clients.items() for v in c.views}
        by_owner: dict[str, list[str]] = {}
        for view in self.stats.missing:
            by_owner.setdefault(owner.get(view, ""), []).append(view)
        lines = []
        for name, views in by_owner.items():
            gap = self.stats.missing[views[0]]
            who = f"client {name} ({', '.join(views)})" if name else f"camera(s) {', '.join(views)} (no client joined)"
            lines.append(f"{who} missing from {gap['frames']} of {self.stats.frames} frames, first at frame "
                         f"{gap['first']}, last from frame {gap['since']} to {gap['last']}")
        return lines


def summary_json(stats: CaptureStats, **extra) -> str:
    return json.dumps({**stats.summary(), **extra}, indent=1)
