"""The camera client's message handling, over a real ZeroMQ socket pair."""

from __future__ import annotations

import time
from collections import deque

import zmq

from vhcap.clients.client import _newest
from vhcap.formats import wire


def test_a_welcome_behind_a_trigger_waits_and_stale_triggers_are_skipped():
    """A trigger followed by the welcome that answers a hello again: both are handled, the trigger first; of
    several queued triggers only the newest is answered."""
    ctx = zmq.Context()
    server, client = ctx.socket(zmq.PAIR), ctx.socket(zmq.PAIR)
    server.bind("inproc://client-test")
    client.connect("inproc://client-test")
    try:
        for msg in (wire.pack("trigger", {"frame": 5}), wire.pack("trigger", {"frame": 6}),
                    wire.pack("welcome", {"session": "s"}), wire.pack("trigger", {"frame": 7})):
            server.send_multipart(msg)
        deadline = time.monotonic() + 5
        while not client.poll(10) and time.monotonic() < deadline:
            pass
        time.sleep(0.05)  # all four queued
        pending: deque = deque()
        got = [_newest(client, pending) for _ in range(3)]
        assert [(m.kind, m.header.get("frame")) for m in got] == [("trigger", 6), ("welcome", None), ("trigger", 7)]
        assert not pending and not client.poll(0)
    finally:
        server.close(linger=0)
        client.close(linger=0)
        ctx.term()
