"""Running the live system on this machine: a server and camera clients as separate processes on 127.0.0.1.

Used by ``vhcap demo``, ``vhcap bench capture`` and the tests. Each process is the real command line tool
(``python -m vhcap.server.cli`` / ``python -m vhcap.clients.cli``) talking ZeroMQ over TCP.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from vhcap.console import Row
from vhcap.formats.grid import STUDIO_BOX_LOWER, STUDIO_BOX_UPPER
from vhcap.formats.keys import make_keys
from vhcap.formats.take import Take
from vhcap.server.merge import default_client_views
from vhcap.synth.studio import TakeSettings, cached_take


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    env = {**os.environ, **(extra or {})}
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


@dataclass
class LiveRun:
    """A server and its clients; stop them with :meth:`stop`, or use as a context manager."""

    take: Path
    record: Path
    port: int
    logs: Path
    server: subprocess.Popen | None = None
    clients: dict[str, subprocess.Popen] = field(default_factory=dict)
    env: dict[str, str] | None = None  # added to this process's environment for the server and the clients

    @property
    def address(self) -> str:
        return f"tcp://127.0.0.1:{self.port}"

    def start_server(self, *args: str) -> subprocess.Popen:
        self.logs.mkdir(parents=True, exist_ok=True)
        cmd = [sys.executable, "-m", "vhcap.server.cli", "--calib", str(self.take / "rig.toml"), "--record",
               str(self.record), "--bind", self.address, "--summary", str(self.record) + ".summary.json", *args]
        if not any(a in args for a in ("--save", "--connect", "--serve", "--stdout")):
            cmd.append("--headless")
        self.server = subprocess.Popen(cmd, stdout=open(self.logs / "server.log", "ab"), stderr=subprocess.STDOUT,
                                       env=process_env(self.env))
        return self.server

    def start_client(self, views: Sequence[str], *args: str, name: str | None = None) -> subprocess.Popen:
        name = name or "+".join(views)
        cmd = [sys.executable, "-m", "vhcap.clients.cli", "--take", str(self.take), "--views", ",".join(views),
               "--server", self.address, "--name", name, *args]
        log = open(self.logs / f"client-{name}.log", "ab")
        self.clients[name] = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=process_env(self.env))
        return self.clients[name]

    def wait_server(self, timeout: float) -> int:
        assert self.server is not None
        return self.server.wait(timeout=timeout)

    def summary(self) -> dict:
        return json.loads(Path(str(self.record) + ".summary.json").read_text())

    def stop(self) -> None:
        for proc in [*self.clients.values(), self.server]:
            if proc is not None and proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + 10
        for proc in [self.server, *self.clients.values()]:
            if proc is None:
                continue
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()

    def __enter__(self) -> LiveRun:
        return self

    def __exit__(self, *exc) -> None:
        self.stop()

    def log_text(self, name: str = "server") -> str:
        path = self.logs / (f"{name}.log" if name == "server" else f"client-{name}.log")
        return path.read_text(errors="replace") if path.is_file() else ""


def capture_take(take: str | Path, record: str | Path, *, client_views: Sequence[Sequence[str]] | None = None,
                 server_args: Sequence[str] = (), client_args: Sequence[str] = (), timeout: float = 600.0,
                 logs: str | Path | None = None, per_client_args: Sequence[Sequence[str]] | None = None,
                 env: dict[str, str] | None = None) -> dict:
    """Capture a take with a real server and clients on 127.0.0.1; returns the server's summary (``env``: added to
    the processes' environment)."""

    take = Path(take)
    views = [list(v) for v in (client_views or default_client_views(Take(take).rig))]
    record = Path(record)
    run = LiveRun(take=take, record=record, port=free_port(), logs=Path(logs or str(record) + ".logs"), env=env)
    with run:
        run.start_server("--clients", str(len(views)), *server_args)
        for i, v in enumerate(views):
            run.start_client(v, *client_args, *(per_client_args[i] if per_client_args else ()))
        code = run.wait_server(timeout)
        if code != 0:
            raise RuntimeError(f"vhcap-server exited with {code}:\n{run.log_text()[-3000:]}")
    return run.summary()


#: Client stages (their own timings) and server stages, in pipeline order, for the latency rows.
CLIENT_STAGES = ("decode", "segment", "carve", "track", "encode")
SERVER_STAGES = ("merge", "record", "view")


def bench_capture(*, frames: int = 150) -> list:
    """Sustained fps of the whole live system (server + two clients, four views from video files) and per-stage
    latency, at 320x240 / 64^3 and 640x480 / 128^3, the live view saving an .rrd as a user's would."""
    import tempfile


    bounds = ",".join(str(v) for v in (*STUDIO_BOX_LOWER, *STUDIO_BOX_UPPER))
    rows = []
    for (w, h), n in (((320, 240), 64), ((640, 480), 128)):
        take = cached_take(TakeSettings(motion="mix", size=(w, h), frames=frames))
        with tempfile.TemporaryDirectory() as tmp:
            summary = capture_take(take, Path(tmp) / "rec.npz", client_args=["--track"],
                                   server_args=["--grid", str(n), f"--bounds={bounds}", "--save", f"{tmp}/view.rrd"])
        suffix = "" if n == 64 else f"_{w}x{h}"
        rows.append(Row(f"capture_fps_{w}x{h}_{n}", summary["fps"], "fps",
                        f"{summary['frames']} frames, {summary['complete']} complete"))
        lat = summary["latency_ms"]
        client_ms = sum(lat.get(s, 0.0) for s in CLIENT_STAGES)
        for stage in CLIENT_STAGES + SERVER_STAGES:
            if stage in lat:
                rows.append(Row(f"latency_ms_{stage}{suffix}", lat[stage], "ms", "median per frame" +
                                (" per client" if stage in CLIENT_STAGES else "")))
        if "round_trip" in lat:
            rows.append(Row(f"latency_ms_transport{suffix}", max(0.0, lat["round_trip"] - client_ms), "ms",
                            "trigger to result, less the client's own work"))
        if n == 64:  # the same capture authenticated and encrypted (vhcap keys): what CURVE costs

            with tempfile.TemporaryDirectory() as tmp:
                make_keys(Path(tmp) / "keys", 2)
                keys = str(Path(tmp) / "keys")
                curve = capture_take(take, Path(tmp) / "rec.npz", client_views=[["cam_0", "cam_1"], ["cam_2", "cam_3"]],
                                     client_args=["--track", "--keys", keys], per_client_args=[
                                         ["--key-name", "client_0"], ["--key-name", "client_1"]],
                                     server_args=["--grid", str(n), f"--bounds={bounds}", "--save", f"{tmp}/view.rrd",
                                                  "--keys", keys])
            rows.append(Row(f"capture_fps_{w}x{h}_{n}_curve", curve["fps"], "fps",
                            f"the same with --keys (CURVE); {curve['complete']} of {curve['frames']} complete"))
    return rows
