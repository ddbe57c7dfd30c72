"""The capture server's handshake, in process: a real CaptureServer on 127.0.0.1 and a DEALER for a client."""

from __future__ import annotations

import time

import pytest
import zmq

from vhcap.formats import wire
from vhcap.formats.grid import VoxelGrid
from vhcap.server.server import CaptureServer, ServerSettings
from vhcap.synth.studio import studio_rig


@pytest.fixture
def server_and_client():
    ctx = zmq.Context()
    grid = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=(8, 8, 8))
    server = CaptureServer(studio_rig((160, 120)), grid, ServerSettings(bind="tcp://127.0.0.1:*", clients=1),
                           context=ctx)
    dealer = ctx.socket(zmq.DEALER)
    dealer.setsockopt(zmq.IDENTITY, b"front")
    dealer.setsockopt(zmq.LINGER, 0)
    dealer.connect(server.endpoint)
    yield server, dealer
    dealer.close()
    server.socket.close(linger=0)
    ctx.term()


def _say(server, dealer, kind, **header):
    dealer.send_multipart(wire.pack(kind, {"client": "front", **header}))
    deadline = time.monotonic() + 5
    while time.monotonic() < deadline:
        got = server._receive(100)
        if got and got[1] is not None:
            server._handshake(*got)
            return
    raise AssertionError(f"the server did not receive the {kind}")


def _hello(server, dealer, instance):
    _say(server, dealer, "hello", views=["cam_0", "cam_1"], sizes=[[160, 120], [160, 120]], instance=instance)
    assert wire.unpack(dealer.recv_multipart()).kind == "welcome"


def test_a_hello_again_from_the_same_process_keeps_the_client_ready(server_and_client):
    server, dealer = server_and_client
    _hello(server, dealer, "process-1")
    _say(server, dealer, "ready")
    client = server.clients["front"]
    client.frames = 12
    _hello(server, dealer, "process-1")  # quiet for a while, so it says hello again
    assert server.clients["front"] is client and client.ready and client.frames == 12


def test_a_hello_from_a_restarted_client_registers_it_afresh(server_and_client):
    server, dealer = server_and_client
    _hello(server, dealer, "process-1")
    _say(server, dealer, "ready")
    server.clients["front"].frames = 12
    _hello(server, dealer, "process-2")  # a new process under the same name: not ready until it says so
    client = server.clients["front"]
    assert not client.ready and client.frames == 0 and client.instance == "process-2"
    _say(server, dealer, "ready")
    assert server.clients["front"].ready
