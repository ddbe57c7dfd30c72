"""The capture server's handshake, in process: a real CaptureServer on 127.0.0.1 and a DEALER for a client."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest
import zmq

from vhcap.formats import rle, wire
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.messages import Refuse, Result, Trigger, Welcome
from vhcap.server.cli import build_parser
from vhcap.server.merge import live_parts
from vhcap.server.server import DEFAULT_WAIT_CLIENTS_S, CaptureServer, ServerSettings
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


def _refusal(dealer) -> str:
    msg = wire.unpack(dealer.recv_multipart())
    return Refuse.from_message(msg).reason


@pytest.mark.parametrize("header, field", [
    ({"views": "cam_0"}, "'views'"),
    ({"views": ["cam_0", "cam_1"], "sizes": [[160, 120]]}, "'sizes'"),
    ({"views": ["cam_0"], "sizes": [[160, 120]], "instance": 3}, "'instance'"),
])
def test_a_malformed_hello_is_refused_naming_the_field(server_and_client, header, field):
    server, dealer = server_and_client
    _say(server, dealer, "hello", **header)
    assert field in _refusal(dealer) and server.stats.refused == 1 and "front" not in server.clients


def test_a_hello_the_rig_cannot_take_is_refused_by_the_server_with_its_reason(server_and_client):
    server, dealer = server_and_client
    _say(server, dealer, "hello", views=["cam_9"], sizes=[[160, 120]])
    assert "unknown view 'cam_9'" in _refusal(dealer)
    _say(server, dealer, "hello", views=["cam_0"], sizes=[[320, 240]])
    assert "320x240" in _refusal(dealer) and server.stats.refused == 2


def test_the_welcome_and_the_trigger_read_as_their_records(server_and_client):
    server, dealer = server_and_client
    _say(server, dealer, "hello", views=["cam_0", "cam_1"], sizes=[[160, 120], [160, 120]])
    welcome = Welcome.from_message(wire.unpack(dealer.recv_multipart()))
    assert welcome.grid == server.grid and welcome.session == server.session and welcome.views == server.rig.names
    _say(server, dealer, "ready")
    server.settings = ServerSettings(bind="tcp://127.0.0.1:*", clients=1, timeout=0.05, first_frame_timeout=0.05)
    server.capture_frame(0)
    trigger = Trigger.from_message(wire.unpack(dealer.recv_multipart()))
    assert trigger.frame == 0 and trigger.predicted3d is None  # no triangulator: no prediction


def _registered(server, dealer):
    _hello(server, dealer, "p")
    _say(server, dealer, "ready")
    server.settings = ServerSettings(bind="tcp://127.0.0.1:*", clients=1, timeout=0.5, first_frame_timeout=0.5)


def _answer(dealer, server, frame, **changes):
    occupancy = np.ones(server.grid.shape, bool)
    result = Result(client="front", frame=frame, views=("cam_0", "cam_1"), capture_times=(1.0, 1.0),
                    hull_rle=rle.encode(occupancy, server.grid), features2d=np.zeros((2, 5, 2), np.float32),
                    confidence2d=np.ones((2, 5), np.float32), timings_ms={"carve": 2.0})
    frames = result.pack()
    if changes:
        header = {**json.loads(bytes(frames[0])), **changes}
        frames = [json.dumps(header).encode(), *frames[1:]]
    dealer.send_multipart(frames)


def test_results_in_time_late_and_malformed(server_and_client, caplog):
    server, dealer = server_and_client
    _registered(server, dealer)
    _answer(dealer, server, 0)
    record = server.capture_frame(0)
    assert record.hull_rle and np.isfinite(record.capture_times[:2]).all() and server.stats.bad_messages == 0
    assert server.clients["front"].frames == 1 and list(server.stats.latency_ms["carve"]) == [2.0]
    _answer(dealer, server, 0)  # frame 0 again, while the server collects frame 1: late
    server.capture_frame(1)
    assert server.stats.late_results == 1 and server.stats.bad_messages == 0
    with caplog.at_level("WARNING", logger="vhcap.server.server"):
        _answer(dealer, server, 2, views=["cam_1", "cam_0"])
        record = server.capture_frame(2)
    assert server.stats.bad_messages == 1 and not record.hull_rle
    assert "field 'views'" in caplog.text


def test_the_default_wait_for_clients_is_the_command_lines():
    assert ServerSettings().wait_clients == DEFAULT_WAIT_CLIENTS_S == build_parser().parse_args([]).wait_clients


def test_the_live_view_logs_the_hull_surface_and_parts_to_an_rrd(tmp_path):
    """LiveView with the real rerun SDK saving to a file: the hull as its surface voxels, parts partly lost, frames
    with no hull; the .rrd grows with every frame."""
    import rerun as rr

    from vhcap.formats.grid import surface_voxels
    from vhcap.formats.recording import STATUS_COMPLETE, STATUS_INCOMPLETE, FrameRecord
    from vhcap.server.merge import warm_up_scene
    from vhcap.server.view import LiveView

    grid = VoxelGrid.studio(64)  # the box person's torso is 9 voxels wide: it has an inside
    occupancy, features3d = warm_up_scene(grid)
    rig = studio_rig((160, 120))
    path = tmp_path / "view.rrd"
    recording = rr.RecordingStream("vhcap-test-view")
    recording.save(path)

    class OneRecording:  # rerun's module functions, bound to this test's own recording stream
        def __getattr__(self, name):
            attribute = getattr(rr, name)
            return (lambda *a, **k: attribute(*a, recording=recording, **k)) if name in ("log", "set_time") \
                else attribute

    view = LiveView(OneRecording(), rig, grid)
    sizes = []
    for frame in range(4):
        features = features3d.copy()
        features[frame % 5] = np.nan
        record = FrameRecord(frame=frame, status=STATUS_COMPLETE if frame < 3 else STATUS_INCOMPLETE,
                             trigger_time=float(frame), hull_rle=rle.encode(occupancy, grid) if frame != 2 else b"",
                             features3d=features, confidence3d=np.ones(5), features2d=np.zeros((4, 5, 2), np.float32),
                             confidence2d=np.ones((4, 5), np.float32),
                             capture_times=np.array([0.0, 0.0, 0.0, np.nan]) if frame == 3 else np.zeros(4))
        view(record)
        recording.flush()
        sizes.append(path.stat().st_size)
    assert len(view._hull_centres(record)) == surface_voxels(occupancy).sum() < occupancy.sum()
    assert all(later > earlier for earlier, later in zip(sizes, sizes[1:])), sizes


def test_the_clients_camera_rates_go_into_the_recording_and_the_prediction(tmp_path):
    import json

    from vhcap.formats.messages import Hello
    from vhcap.formats.recording import journal_dir
    from vhcap.server.livefit import LiveFit, chain

    ctx = zmq.Context()
    grid = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=(8, 8, 8))
    record = tmp_path / "rec.npz"
    live_fit = LiveFit(grid, fps=30.0)
    server = CaptureServer(studio_rig((160, 120)), grid, ServerSettings(bind="tcp://127.0.0.1:*", clients=2),
                           context=ctx, record=record, triangulate=live_parts, on_frame=chain(live_fit))
    try:
        server._note_rates(Hello(client="front", views=("cam_0", "cam_1"), sizes=((160, 120),) * 2,
                                 rates=(25.0, 0.0)))  # cam_1 does not say: not counted
        server._note_rates(Hello(client="sides", views=("cam_2", "cam_3"), sizes=((160, 120),) * 2,
                                 rates=(25.0, 25.0)))
        meta = json.loads((journal_dir(record) / "meta.json").read_text())
        assert meta["settings"]["camera_fps"] == 25.0
        assert meta["settings"]["camera_fps_source"] == "the clients' cameras: cam_0 25, cam_2 25, cam_3 25"
        server._predict_at_camera_rate()  # no --fps: the parts are predicted at the cameras' rate
        assert server._predict_fps == 25.0 and server.triangulate.solver.filters.dt == 1 / 25.0
        assert live_fit._params.fps == 25.0  # and the live fit's motion filter runs at it too
    finally:
        server.writer.close()
        server.socket.close(linger=0)
        ctx.term()
