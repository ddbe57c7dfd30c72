"""``vhcap soak``: the live system under faults, for a bounded time, and what it lost.

A real server and two real clients (``vhcap-server``, ``vhcap-client --loop``) on 127.0.0.1 play a synthetic take in a
loop while faults are injected on a schedule drawn from ``seed``:

- a client is killed (SIGKILL) and started again a moment later, several times;
- a client is stalled (SIGSTOP for a few seconds, then SIGCONT): its answers come late and are dropped;
- bursts of garbage reach the server's port: random bytes, truncated and oversized messages, deeply nested and
  non-finite JSON, hellos for unknown views, results from strangers and from a stranger using a client's name;
- the server is killed once (SIGKILL) in the middle, its journal recovered with ``vhcap-server --recover``, and a new
  server started on the same port (the clients notice the silence and say hello again).

Every client logs each result it sends (``--sent-log``: server session and frame). Afterwards each session's
recording is read and matched against the logs. A frame is **lost** when every client sent its result to a server
session but that session's recording does not hold the frame at all (results that came late are not lost: the frame
is recorded incomplete). The one frame the killed server was assembling when it died is counted apart, as in flight.
The server's memory (VmRSS) is sampled every second; its growth over the run is reported.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import zmq

from vhcap import console
from vhcap.console import Row
from vhcap.formats import wire
from vhcap.formats.recording import (
    STATUS_COMPLETE,
    RecordingError,
    journal_dir,
    read_recording,
)
from vhcap.synth.studio import TakeSettings, cached_take
from vhcap.tools.live import LiveRun, free_port, process_env

CLIENTS = (("soak_a", ("cam_0", "cam_1")), ("soak_b", ("cam_2", "cam_3")))


@dataclass(frozen=True)
class SoakSettings:
    seconds: float = 180.0
    seed: int = 0
    fps: float = 15.0  # trigger rate (the clients' files loop, so any length of run works)
    size: tuple[int, int] = (320, 240)
    frames: int = 120  # frames of the take that loops
    grid: int = 48
    client_kills: int = 0  # 0: one every 25 s or so (at least two)
    garbage_every: float = 6.0  # seconds between bursts
    stall_seconds: float = 4.0
    restart_delay: float = 1.5  # seconds between a client's death and its restart


@dataclass
class Faults:
    client_kills: int = 0
    client_restarts: int = 0
    stalls: int = 0
    garbage_messages: int = 0
    server_kills: int = 0
    log: list[str] = field(default_factory=list)

    def note(self, t: float, what: str) -> None:
        self.log.append(f"{t:7.1f} s  {what}")


@dataclass
class SoakReport:
    seconds: float
    faults: Faults
    sessions: list[dict]
    rss_mb: list[tuple[float, float]]  # (seconds since start, server VmRSS)

    @property
    def lost(self) -> int:
        return sum(s["lost"] for s in self.sessions)

    @property
    def valid(self) -> bool:
        return all(s["valid"] for s in self.sessions)

    def rows(self) -> list[Row]:
        total = lambda key: sum(s[key] for s in self.sessions)  # noqa: E731
        f = self.faults
        rss = np.array([r for _, r in self.rss_mb]) if self.rss_mb else np.zeros(1)
        rows = [
            Row("soak_seconds", self.seconds, "s", f"{len(self.sessions)} server sessions (one killed and recovered)"),
            Row("soak_results_sent", total("results_sent"), "results", "results the clients sent (their logs)"),
            Row("soak_frames_recorded", total("recorded"), "frames", "in the recordings, after recovery"),
            Row("soak_frames_complete", total("complete"), "frames", "every view present"),
            Row("soak_frames_incomplete", total("incomplete"), "frames", "a view missing (client dead, stalled, late)"),
            Row("soak_frames_lost", self.lost, "frames",
                "every client sent it, the recording of that session lacks it (target 0)"),
            Row("soak_frames_in_flight_at_kill", total("in_flight"), "frames",
                "being assembled when the server was killed"),
            Row("soak_longest_incomplete_s", max(s["longest_incomplete_s"] for s in self.sessions), "s",
                "longest stretch of incomplete frames: how long the worst fault took to heal"),
            Row("soak_frame_gaps", total("gaps"), "frames", "frame numbers missing inside a recording (target 0)"),
            Row("soak_recordings_valid", float(self.valid), "bool", "every session's recording reads back"),
            Row("soak_client_kills", f.client_kills, "faults", f"SIGKILL; {f.client_restarts} restarts"),
            Row("soak_client_stalls", f.stalls, "faults", "SIGSTOP ... SIGCONT"),
            Row("soak_garbage_messages", f.garbage_messages, "faults", "sent to the server's port"),
            Row("soak_server_kills", f.server_kills, "faults", "SIGKILL, then vhcap-server --recover"),
            Row("soak_server_bad_messages", total("bad_messages"), "messages",
                "dropped by the servers that ended cleanly"),
            Row("soak_server_peak_rss_mb", float(rss.max()), "MB", "server VmRSS, highest sample"),
            Row("soak_server_rss_growth_mb", _growth(self.rss_mb), "MB",
                "median RSS of the last quarter of the run less that of the second quarter"),
        ]
        return rows


def _growth(samples: list[tuple[float, float]]) -> float:
    if len(samples) < 8:
        return 0.0
    rss = np.array([r for _, r in samples])
    q = len(rss) // 4
    return float(np.median(rss[-q:]) - np.median(rss[q: 2 * q]))


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    except (OSError, ValueError, IndexError):
        return None
    return None


class _Sampler(threading.Thread):
    """VmRSS of whichever server process is current, once a second."""

    def __init__(self, t0: float) -> None:
        super().__init__(daemon=True)
        self.t0, self.pid, self.samples = t0, None, []
        self._halt = threading.Event()

    def run(self) -> None:
        while not self._halt.wait(1.0):
            if self.pid is not None and (rss := _rss_mb(self.pid)) is not None:
                self.samples.append((time.monotonic() - self.t0, rss))

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=2)


#: Seconds for the server and clients to start sending frames before the soak gives up.
START_TIMEOUT_S = 600.0


def _garbage(rng: np.random.Generator, client_name: str) -> list[list[bytes]]:
    """One burst of bad messages, of every kind the server must shrug off."""
    valid = [bytes(p) for p in wire.pack("result", {"client": client_name, "frame": 10**9, "views": ["cam_0"]},
                                         {"hull": np.zeros(8, np.uint8)})]
    burst = [
        [rng.bytes(int(rng.integers(1, 200)))],
        [valid[0][: int(rng.integers(1, len(valid[0])))]],  # truncated header
        valid[:1],  # a buffer missing
        [b'{"kind":"hello","version":1,"x":' + b"[" * 20000 + b"]" * 20000 + b"}"],
        [b'{"kind":"result","version":1,"client":NaN,"frame":Infinity}'],
        [json.dumps({"kind": "hello", "version": 1, "client": "intruder", "views": ["cam_9"],
                     "sizes": [[1, 1]]}).encode()],
        [json.dumps({"kind": "hello", "version": 1, "client": [1], "views": 5, "sizes": "x"}).encode()],
        [bytes(p) for p in wire.pack("result", {"client": "stranger", "frame": 0, "views": ["cam_0"]})],
        valid,  # a client's name from another connection: refused by identity
        [json.dumps({"kind": "ready", "version": 1, "client": client_name}).encode()],
        [b"x" * (5 * 1024 * 1024)],  # over the server's message size: ZeroMQ drops the connection
    ]
    return [burst[int(i)] for i in rng.permutation(len(burst))]


def _send_garbage(ctx: zmq.Context, address: str, messages: list[list[bytes]], identity: bytes) -> None:
    sock = ctx.socket(zmq.DEALER)
    sock.setsockopt(zmq.IDENTITY, identity)
    sock.setsockopt(zmq.LINGER, 200)
    sock.connect(address)
    for msg in messages:
        try:
            sock.send_multipart(msg, flags=zmq.NOBLOCK)
        except zmq.Again:
            pass
    sock.close()


def _read_sent(path: Path) -> set[tuple[str, int]]:
    sent = set()
    if path.is_file():
        for line in path.read_text().splitlines():
            parts = line.split()
            if len(parts) == 2 and parts[1].isdigit():
                sent.add((parts[0], int(parts[1])))
    return sent


def _longest_run(times: np.ndarray, flag: np.ndarray) -> float:
    """The longest stretch of time over which every frame was flagged (from its first frame to the next unflagged)."""
    longest, start = 0.0, None
    for t, f in zip(times.tolist(), flag.tolist()):
        if f and start is None:
            start = t
        elif not f and start is not None:
            longest, start = max(longest, t - start), None
    if start is not None and len(times):
        longest = max(longest, float(times[-1]) - start)
    return float(longest)


def _session_report(record: Path, sent: dict[str, set[tuple[str, int]]], killed: bool) -> dict:
    out = {"record": str(record), "killed": killed, "valid": False, "recorded": 0, "complete": 0, "incomplete": 0,
           "lost": 0, "in_flight": 0, "gaps": 0, "results_sent": 0, "bad_messages": 0, "session": None,
           "longest_incomplete_s": 0.0}
    try:
        rec = read_recording(record)
        rec.grid  # checks the grid, raising RecordingError
        for f in range(rec.n_frames):
            rec.hull(f)
        settings = rec.settings
    except (RecordingError, ValueError) as exc:
        out["error"] = str(exc)
        return out
    session = settings.get("session")
    frames = rec["frame_index"].astype(int)
    status = rec["status"]
    out.update(valid=True, session=session, recorded=int(rec.n_frames), complete=int((status == STATUS_COMPLETE).sum()),
               incomplete=int((status != STATUS_COMPLETE).sum()))
    if len(frames):
        out["gaps"] = int(frames.max() + 1 - len(set(frames.tolist())))
    out["longest_incomplete_s"] = _longest_run(rec["trigger_time"], status != STATUS_COMPLETE)
    by_client = [{f for s, f in results if s == session} for results in sent.values()]
    out["results_sent"] = sum(len(b) for b in by_client)
    everyone = set.intersection(*by_client) if by_client else set()
    missing = everyone - set(frames.tolist())
    last = int(frames.max()) if len(frames) else -1
    in_flight = {f for f in missing if killed and f > last}
    out["in_flight"], out["lost"] = len(in_flight), len(missing - in_flight)
    summary = Path(str(record) + ".summary.json")
    if summary.is_file():
        out["bad_messages"] = json.loads(summary.read_text()).get("bad_messages", 0)
    return out


def run_soak(settings: SoakSettings, out: str | Path, *, take: str | Path | None = None, say=print,
             progress=None) -> SoakReport:
    """Run the soak into ``out`` (recordings, logs, sent logs) and report what was sent, recorded and lost.

    ``take``: the take the clients play (default: the built-in ``mix`` motion at ``settings.size``, rendered once
    into the user's cache); ``progress(done, total)`` is called about once a second with seconds run."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if take is None:
        take = cached_take(TakeSettings(motion="mix", size=settings.size, frames=settings.frames))
    take = Path(take)
    rng = np.random.default_rng(settings.seed)
    port = free_port()
    records = [out / "session_0.npz", out / "session_1.npz"]
    for r in records:
        for stale in (r, Path(str(r) + ".summary.json")):
            stale.unlink(missing_ok=True)
        shutil.rmtree(journal_dir(r), ignore_errors=True)
    sent_logs = {name: out / f"sent-{name}.log" for name, _ in CLIENTS}
    for p in sent_logs.values():
        p.unlink(missing_ok=True)
    run = LiveRun(take=take, record=records[0], port=port, logs=out / "logs")
    server_args = ["--clients", "2", "--fps", str(settings.fps), "--timeout", "0.5", "--grid", str(settings.grid),
                   "--wait-clients", "120"]
    client_args = {name: ["--loop", "--sent-log", str(sent_logs[name])] for name, _ in CLIENTS}
    views = dict(CLIENTS)
    faults = Faults()
    clock = {"t0": time.monotonic()}  # restarted once the capture runs: the schedule counts from its first frames
    sampler = _Sampler(clock["t0"])
    now = lambda: time.monotonic() - clock["t0"]  # noqa: E731

    # The schedule, in seconds from the start: (time, action, argument).
    d = settings.seconds
    n_kills = settings.client_kills or max(2, int(d / 25))
    events = [(d * (0.1 + 0.8 * (i + rng.uniform(0.2, 0.8)) / n_kills), "kill", CLIENTS[i % 2][0])
              for i in range(n_kills)]
    events.append((d * 0.2, "stall", CLIENTS[1][0]))
    events.append((d * 0.5, "kill_server", None))
    t = settings.garbage_every * rng.uniform(0.5, 1.0)
    while t < d - 2:
        events.append((t, "garbage", None))
        t += settings.garbage_every * rng.uniform(0.7, 1.3)
    events.sort(key=lambda e: e[0])
    restarts: list[tuple[float, str]] = []
    ctx = zmq.Context()
    try:
        sampler.pid = run.start_server(*server_args).pid
        sampler.start()
        for name, v in CLIENTS:
            run.start_client(list(v), *client_args[name], name=name)
        # Faults begin once both clients are sending: on a loaded machine, or with a cold numba cache, starting
        # takes from seconds to minutes, and a fault that lands before the first frame tests nothing it means to.
        deadline = time.monotonic() + START_TIMEOUT_S
        while not all(_read_sent(p) for p in sent_logs.values()):
            if time.monotonic() > deadline or run.server.poll() is not None:
                raise RuntimeError(f"soak: the capture did not start within {START_TIMEOUT_S:g} s:\n"
                                   f"{run.log_text()[-3000:]}")
            time.sleep(0.1)
        clock["t0"] = sampler.t0 = time.monotonic()
        say(f"soak: server and clients up on {run.address}; {len(events)} faults over {d:g} s")
        shown = -1
        while now() < d:
            if progress is not None and int(now()) != shown:
                shown = int(now())
                progress(min(shown, int(d) - 1), int(d))
            while restarts and restarts[0][0] <= now():
                _, name = restarts.pop(0)
                run.start_client(list(views[name]), *client_args[name], name=name)
                faults.client_restarts += 1
                faults.note(now(), f"restarted {name}")
            if events and events[0][0] <= now():
                _, action, arg = events.pop(0)
                if action == "kill" and run.clients[arg].poll() is None:
                    run.clients[arg].kill()
                    run.clients[arg].wait()
                    faults.client_kills += 1
                    faults.note(now(), f"killed {arg}")
                    restarts.append((now() + settings.restart_delay, arg))
                    restarts.sort()
                elif action == "stall" and run.clients[arg].poll() is None:
                    run.clients[arg].send_signal(signal.SIGSTOP)
                    faults.note(now(), f"stalled {arg}")
                    time.sleep(settings.stall_seconds)
                    run.clients[arg].send_signal(signal.SIGCONT)
                    faults.stalls += 1
                    faults.note(now(), f"resumed {arg}")
                elif action == "garbage":
                    burst = _garbage(rng, CLIENTS[0][0])
                    _send_garbage(ctx, run.address, burst, b"garbage-%d" % faults.garbage_messages)
                    faults.garbage_messages += len(burst)
                    faults.note(now(), f"{len(burst)} garbage messages")
                elif action == "kill_server":
                    run.server.kill()
                    run.server.wait()
                    faults.server_kills += 1
                    faults.note(now(), "killed the server")
                    rec = subprocess.run([sys.executable, "-m", "vhcap.server.cli", "--recover", str(records[0])],
                                         capture_output=True, text=True, env=process_env(), timeout=120)
                    faults.note(now(), f"recovered: {(rec.stdout or rec.stderr).strip()}")
                    run.record = records[1]
                    sampler.pid = run.start_server(*server_args).pid
                    faults.note(now(), "started a new server on the same port")
            time.sleep(0.05)
        if progress is not None:
            progress(int(d), int(d))
        say("soak: stopping")
    finally:
        sampler.stop()
        for proc in run.clients.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGCONT)
        run.stop()
        ctx.destroy(linger=0)
    sent = {name: _read_sent(path) for name, path in sent_logs.items()}
    sessions = [_session_report(records[0], sent, killed=True), _session_report(records[1], sent, killed=False)]
    report = SoakReport(seconds=now(), faults=faults, sessions=sessions, rss_mb=sampler.samples)
    (out / "soak.json").write_text(json.dumps({"sessions": sessions, "faults": faults.log,
                                               "rss_mb": sampler.samples}, indent=1))
    return report


def main_soak(args) -> int:
    """``vhcap soak``: run, print the table (or JSON rows), exit 1 when a frame was lost or a recording is bad."""
    settings = SoakSettings(seconds=args.seconds, seed=args.seed, fps=args.fps)
    say = (lambda m: print(m, file=sys.stderr, flush=True)) if args.json else console.say
    report = run_soak(settings, args.out, say=say, progress=console.Progress("soak"))
    console.print_rows(report.rows(), as_json=args.json, title=f"vhcap soak ({args.out}, pid {os.getpid()})")
    if not args.json:
        console.say("faults:\n  " + "\n  ".join(report.faults.log))
    bad = report.lost or not report.valid or any(s["gaps"] for s in report.sessions)
    return 1 if bad else 0
