"""The camera client's message handling, over a real ZeroMQ socket pair."""

from __future__ import annotations

import time
from collections import deque

import zmq

from vhcap.clients.client import _newest
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.messages import Trigger, Welcome

GRID = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=(8, 8, 8))


def _pair(ctx, name):
    server, client = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    server.bind(f"inproc://{name}")
    client.connect(f"inproc://{name}")
    return server, client


def _queued(client):
    deadline = time.monotonic() + 5
    while not client.poll(10) and time.monotonic() < deadline:
        pass
    time.sleep(0.05)  # everything sent is queued


def test_a_welcome_behind_a_trigger_waits_and_stale_triggers_are_skipped():
    """A trigger followed by the welcome that answers a hello again: both are handled, the trigger first; of
    several queued triggers only the newest is answered."""
    ctx = zmq.Context()
    server, client = _pair(ctx, "client-test")
    try:
        for msg in (Trigger(frame=5, time=0.0), Trigger(frame=6, time=0.0), Welcome(grid=GRID, session="s"),
                    Trigger(frame=7, time=0.0)):
            server.send_multipart(msg.pack())
        _queued(client)
        pending: deque = deque()
        got = [_newest(client, pending) for _ in range(3)]
        assert [(type(m).__name__, getattr(m, "frame", None)) for m in got] == [
            ("Trigger", 6), ("Welcome", None), ("Trigger", 7)]
        assert got[1].session == "s" and got[1].grid == GRID
        assert not pending and not client.poll(0)
    finally:
        server.close(linger=0)
        client.close(linger=0)
        ctx.term()


def test_garbage_behind_a_trigger_does_not_cost_the_trigger():
    ctx = zmq.Context()
    server, client = _pair(ctx, "client-garbage")
    try:
        server.send_multipart(Trigger(frame=3, time=0.0).pack())
        server.send_multipart([b"not a message"])
        server.send_multipart(Trigger(frame=4, time=0.0).pack())
        _queued(client)
        pending: deque = deque()
        assert _newest(client, pending).frame == 3  # the garbage is logged and dropped, the trigger answered
        assert _newest(client, pending).frame == 4
    finally:
        server.close(linger=0)
        client.close(linger=0)
        ctx.term()
