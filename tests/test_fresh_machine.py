"""What a new user meets first, with real processes on 127.0.0.1: a cold numba cache on a loaded machine, a client
started before its server, a capture whose clients die, a server PC without a display, and errors without
tracebacks."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zmq
from conftest import wait_for

from vhcap.clients.client import WAIT_REPORT_S
from vhcap.formats import wire
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.messages import Bye, Trigger, Welcome
from vhcap.formats.recording import STATUS_COMPLETE, read_recording
from vhcap.tools.live import LiveRun, capture_take, free_port

GRID = 32


@pytest.mark.slow
def test_a_cold_cache_capture_on_a_loaded_machine_records_every_frame(tiny_take, tmp_path):
    """An empty numba cache (a fresh install) and two busy processes on this machine's cores: the server compiles
    every kernel of a frame, the live fit's included, before its first trigger, and the clients wait for it however
    long that takes. Before, the clients gave up after 30 s without a trigger and 15 of 16 frames were lost."""
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(2)]
    try:
        summary = capture_take(tiny_take, tmp_path / "rec.npz", server_args=["--grid", str(GRID), "--fit"],
                               client_args=["--track"], timeout=1200,
                               env={"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")})
    finally:
        for p in busy:
            p.kill()
            p.wait()
    rec = read_recording(tmp_path / "rec.npz")
    assert summary["frames"] == rec.n_frames == 16
    assert summary["complete"] == 16 and np.all(rec["status"] == STATUS_COMPLETE), rec["status"].tolist()
    assert summary["enough_complete"] and summary["missing_clients"] == []
    assert summary["warm_up_s"] > 1.0, "a cold cache compiles: the warm-up must have taken a while"
    assert any((tmp_path / "numba-cache").rglob("*.nbi")), "the kernels were compiled into the given cache"


def test_a_client_started_before_its_server_joins_and_every_frame_is_complete(tiny_take, tmp_path):
    run = LiveRun(take=tiny_take, record=tmp_path / "rec.npz", port=free_port(), logs=tmp_path)
    with run:
        run.start_client(["cam_0", "cam_1"], name="early")
        time.sleep(WAIT_REPORT_S + 0.5)  # long enough for its first "waiting for the server" line
        assert run.clients["early"].poll() is None, run.log_text("early")
        run.start_server("--clients", "2", "--grid", str(GRID))
        run.start_client(["cam_2", "cam_3"], name="late")
        assert run.wait_server(300) == 0, run.log_text()
    rec = read_recording(tmp_path / "rec.npz")
    assert rec.n_frames == 16 and np.all(rec["status"] == STATUS_COMPLETE), rec["status"].tolist()
    assert "waiting for the server at" in run.log_text("early")


def test_a_capture_whose_clients_all_die_ends_loudly(tiny_take, tmp_path):
    run = LiveRun(take=tiny_take, record=tmp_path / "rec.npz", port=free_port(), logs=tmp_path)
    with run:
        run.start_server("--clients", "2", "--grid", str(GRID), "--fps", "5", "--frames", "12", "--timeout", "0.2")
        front = run.start_client(["cam_0", "cam_1"], name="front")
        side = run.start_client(["cam_2", "cam_3"], name="side")
        wait_for(lambda: "server kernels ready" in run.log_text() and run.log_text().count("is ready") >= 2, 300,
                  "the server and both clients to be ready")
        time.sleep(0.6)  # a few frames complete
        for p in (front, side):
            p.kill()
            p.wait()
        code = run.wait_server(900)
    summary = run.summary()
    assert code == 1, run.log_text()
    assert summary["frames"] == 12 and summary["complete"] < 12 and not summary["enough_complete"]
    missing = summary["missing_clients"]
    assert len(missing) == 2 and {m.split(" ")[1] for m in missing} == {"front", "side"}, missing
    log = run.log_text()
    assert "error: only " in log and "frames are complete" in log and "Traceback" not in log
    assert "WARNING vhcap.server: client front (cam_0, cam_1) missing from" in log
    rec = read_recording(tmp_path / "rec.npz")  # the frames before stay a readable recording
    assert rec.n_frames == 12 and (rec["status"] == STATUS_COMPLETE).sum() == summary["complete"]


def _listening_ports(pid: int) -> set[tuple[str, int]]:
    """(address, port) of the TCP sockets process ``pid`` listens on, from /proc."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:
            continue
        if target.startswith("socket:["):
            inodes.add(target[8:-1])
    found = set()
    for table, width in (("/proc/net/tcp", 8), ("/proc/net/tcp6", 32)):
        if not Path(table).is_file():
            continue
        for line in Path(table).read_text().splitlines()[1:]:
            fields = line.split()
            local, state, inode = fields[1], fields[3], fields[9]
            if state == "0A" and inode in inodes:  # 0A: LISTEN
                address, port = local.split(":")
                found.add(("0.0.0.0" if set(address) == {"0"} else address, int(port, 16)))
    return found


def _children(pid: int) -> list[int]:
    out = []
    for task in Path(f"/proc/{pid}/task").iterdir():
        children = (task / "children").read_text().split() if (task / "children").is_file() else []
        out += [int(c) for c in children]
    return out


@pytest.mark.skipif(not Path("/proc/self/fd").is_dir(), reason="reads listening sockets from Linux's /proc")
def test_a_server_without_a_display_spawns_no_viewer_and_opens_only_its_port(tiny_take, tmp_path):
    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    port = free_port()
    cmd = [sys.executable, "-m", "vhcap.server.cli", "--calib", str(tiny_take / "rig.toml"), "--grid", "16",
           "--bind", f"tcp://127.0.0.1:{port}", "--clients", "1", "--wait-clients", "4"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**env, "PYTHONUNBUFFERED": "1"})
    try:
        wait_for(lambda: any(p == port for _, p in _listening_ports(proc.pid)), 60, "the server to listen")
        time.sleep(1.0)  # where a viewer would have been spawned by now
        ports = _listening_ports(proc.pid)
        children = _children(proc.pid)
    finally:
        out, _ = proc.communicate(timeout=60)
    assert ports == {("0100007F", port)}, ports  # 127.0.0.1 in /proc's little-endian hex, and nothing else
    assert children == [], f"the server started processes: {children}"
    assert out.count("no display here") == 1 and "--save" in out and "--serve" in out, out
    assert "Traceback" not in out
    assert proc.returncode == 2 and "error: no client got ready within 4 s" in out, out


@pytest.mark.parametrize("argv", [
    ["vhcap.clients.cli", "--cams", "0", "--calib", "missing.toml"],
    ["vhcap.server.cli", "--calib", "missing.toml", "--headless"],
    ["vhcap.fitter.cli", "missing.npz"],
    ["vhcap.server.cli", "--recover", "missing.npz"],
], ids=lambda a: a[0])
def test_a_missing_file_is_one_error_line_naming_it(argv, tmp_path):
    got = subprocess.run([sys.executable, "-m", *argv], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert got.returncode == 2, got
    lines = [line for line in got.stderr.splitlines() if not line.startswith(("INFO", "WARNING"))]
    assert len(lines) == 1 and lines[0].startswith("error: ") and "missing." in lines[0], got.stderr
    assert "Traceback" not in got.stderr and "[Errno" not in got.stderr


def _fake_server(ctx, *, silent_for: float, then: str):
    """A ROUTER that welcomes one client, stays silent for ``silent_for`` seconds with the client's ready unanswered
    (a server busy compiling), then either triggers frame 0 and says bye (``then="trigger"``) or closes its socket
    (``then="vanish"``). Returns (endpoint, thread, what it received)."""
    router = ctx.socket(zmq.ROUTER)
    router.setsockopt(zmq.LINGER, 0)
    router.bind("tcp://127.0.0.1:*")
    endpoint = router.getsockopt_string(zmq.LAST_ENDPOINT)
    got: list[str] = []

    def serve() -> None:
        try:
            identity, *parts = router.recv_multipart()
            got.append(wire.unpack(parts).kind)
            router.send_multipart([identity, *Welcome(grid=VoxelGrid.studio(8), session="fake").pack()])
            time.sleep(silent_for)
            if then == "vanish":
                return
            router.send_multipart([identity, *Trigger(frame=0, time=0.0).pack()])
            deadline = time.monotonic() + 60
            while time.monotonic() < deadline and "result" not in got:
                if router.poll(100):
                    got.append(wire.unpack(router.recv_multipart()[1:]).kind)
            router.send_multipart([identity, *Bye().pack()])
            time.sleep(0.2)
        finally:
            router.close(linger=0)

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    return endpoint, thread, got


def _client_on_tiny_take(tiny_take, endpoint: str, **settings):
    from vhcap.clients.client import ClientSettings, run_client
    from vhcap.formats.take import Take
    from vhcap.formats.video import FrameSource
    from vhcap.stages.background import background_from_video

    take = Take(tiny_take)
    views = ["cam_0"]
    sources = [FrameSource(str(take.video_path(v)), name=v) for v in views]
    backgrounds = [background_from_video(take.background_path(v), camera=v) for v in views]
    return run_client(take.rig, views, sources, backgrounds, ClientSettings(name="c", server=endpoint, **settings))


def test_a_client_waits_for_a_busy_server_and_gives_up_on_a_vanished_one(tiny_take):
    """The idle timeout counts only while the server is unreachable: silent for three times the timeout but alive
    (its ZeroMQ I/O thread answers the heartbeats), the client waits and answers the trigger; gone, the client
    stops after about the timeout and the heartbeat's."""
    ctx = zmq.Context()
    try:
        endpoint, thread, got = _fake_server(ctx, silent_for=6.0, then="trigger")
        sent = _client_on_tiny_take(tiny_take, endpoint, idle_timeout=2.0)
        thread.join(10)
        assert sent == 1 and got[0] == "hello" and "result" in got, got

        endpoint, thread, got = _fake_server(ctx, silent_for=0.5, then="vanish")
        t0 = time.monotonic()
        sent = _client_on_tiny_take(tiny_take, endpoint, idle_timeout=2.0)
        assert sent == 0 and 2.0 <= time.monotonic() - t0 < 20.0
    finally:
        ctx.term()
