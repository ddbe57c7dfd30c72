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

from vhcap.formats.take import Take
from vhcap.server.merge import default_client_views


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
