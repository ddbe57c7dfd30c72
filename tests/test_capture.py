"""Live capture with real processes on 127.0.0.1: equality with the single-process pipeline, refusals, faults."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import zmq
from conftest import compile_live_kernels, wait_for

from vhcap.formats import wire
from vhcap.formats.grid import VoxelGrid, floor_box
from vhcap.formats.recording import STATUS_COMPLETE, journal_dir, read_recording
from vhcap.formats.take import Take
from vhcap.tools.live import LiveRun, capture_take, free_port
from vhcap.tools.single_process import process_take

GRID = 32  # small grid: these tests are about processes and messages, the hull tests check carving


@pytest.fixture(scope="module", autouse=True)
def _live_kernels_in_the_cache(tiny_take):
    """The live processes below load their kernels from numba's cache instead of compiling them three at a time (the
    tracker's and the live fit's for the demo)."""
    compile_live_kernels(tiny_take, GRID, track=True, fit=True)


def _grid(take: Take) -> VoxelGrid:
    lo, hi = floor_box(take.rig)
    return VoxelGrid(lower=np.array(lo), upper=np.array(hi), shape=GRID)


def test_recording_equals_the_single_process_pipeline(tiny_take, tmp_path):
    record = tmp_path / "rec.npz"
    # The timeouts in these tests are hang guards: a cold numba cache on a loaded 2-core machine takes minutes.
    summary = capture_take(tiny_take, record, server_args=["--grid", str(GRID)], timeout=900)
    rec = read_recording(record)
    take = Take(tiny_take)
    reference = list(process_take(take, _grid(take)))
    assert summary["frames"] == rec.n_frames == len(reference) == take.truth.n_frames
    assert summary["late_results"] == 0 and summary["bad_messages"] == 0
    for f, ref in enumerate(reference):
        assert rec["status"][f] == STATUS_COMPLETE == ref.status
        assert rec.hull_rle(f) == ref.hull_rle, f"frame {f}: the live hull differs from the single-process one"
        np.testing.assert_array_equal(rec["features2d"][f], ref.features2d)
    assert np.all(np.isfinite(rec["capture_times"]))
    assert np.all(np.diff(rec["frame_index"]) == 1)
    # The frames' rate is the cameras' (the take's videos say 10 fps), not the server's pace (--fps 0: as fast as
    # the clients answer): the fit's motion filter and the BVH's frame time follow it.
    assert rec.settings["camera_fps"] == take.truth.fps == 10.0
    assert "the clients' cameras: cam_0 10" in rec.settings["camera_fps_source"]
    from vhcap.fitter.run import recording_fps

    assert recording_fps(rec)[0] == 10.0  # the triggers came as fast as the clients answered


def test_a_client_with_an_unknown_view_is_refused_with_the_reason(tiny_take, tmp_path):
    port = free_port()
    run = LiveRun(take=tiny_take, record=tmp_path / "rec.npz", port=port, logs=tmp_path)
    with run:
        # One client for two of the four cameras: every frame is incomplete, which is this test's point, not a fault
        run.start_server("--clients", "1", "--grid", str(GRID), "--wait-clients", "60", "--min-complete", "0")
        rig_file = tmp_path / "other_rig.toml"
        text = (tiny_take / "rig.toml").read_text().replace('name = "cam_3"', 'name = "cam_9"')
        rig_file.write_text(text)
        bad = subprocess.run(
            [sys.executable, "-m", "vhcap.clients.cli", "--cams", str(tiny_take / "videos" / "cam_3.avi"),
             "--views", "cam_9", "--calib", str(rig_file), "--background", str(tiny_take / "background" / "cam_3.avi"),
             "--server", run.address, "--name", "intruder"],
            capture_output=True, text=True, timeout=600)
        assert bad.returncode != 0
        assert "refused" in bad.stderr and "unknown view 'cam_9'" in bad.stderr
        run.start_client(["cam_0", "cam_1"])
        assert run.wait_server(900) == 0
    assert read_recording(tmp_path / "rec.npz").n_frames == 16
    assert "refused client 'intruder'" in run.log_text()
    assert run.summary()["missing_clients"] == [
        "camera(s) cam_2, cam_3 (no client joined) missing from 16 of 16 frames, first at frame 0, last from frame 0 "
        "to 15"]


def test_garbage_truncated_oversized_and_wrong_version_messages_are_dropped(tiny_take, tmp_path):
    run = LiveRun(take=tiny_take, record=tmp_path / "rec.npz", port=free_port(), logs=tmp_path)
    with run:
        run.start_server("--clients", "2", "--grid", str(GRID), "--fps", "8")
        ctx = zmq.Context()
        rogue = ctx.socket(zmq.DEALER)
        rogue.setsockopt(zmq.LINGER, 0)
        rogue.connect(run.address)
        good = wire.pack("result", {"client": "x", "frame": 0}, {"hull": np.zeros(10, np.uint8)})
        wrong_version = [b'{"kind": "hello", "version": 99, "buffers": []}']
        rogue.send_multipart([b"\x00\xffnot json"])
        rogue.send_multipart([bytes(good[0])])  # truncated: the header lists a buffer that is not there
        rogue.send_multipart(wrong_version)
        rogue.send_multipart([bytes(good[0]), b"\x00" * 5])  # wrong length
        run.start_client(["cam_0", "cam_1"])
        run.start_client(["cam_2", "cam_3"])
        time.sleep(0.5)
        rogue.send_multipart([b"{}", b"\x00" * (64 * 1024 * 1024)])  # oversized: ZeroMQ drops the peer
        assert run.wait_server(900) == 0
        rogue.close()
        ctx.term()
    summary = run.summary()
    assert summary["bad_messages"] >= 4
    rec = read_recording(tmp_path / "rec.npz")
    assert rec.n_frames == 16 and np.all(rec["status"] == STATUS_COMPLETE)


def test_a_killed_client_leaves_incomplete_frames_and_rejoins(tiny_take, tmp_path):
    run = LiveRun(take=tiny_take, record=tmp_path / "rec.npz", port=free_port(), logs=tmp_path)
    with run:
        run.start_server("--clients", "2", "--grid", str(GRID), "--fps", "1.5", "--timeout", "0.3",
                         "--min-complete", "0")  # incomplete frames are what this test makes
        run.start_client(["cam_0", "cam_1"], name="front")
        side = run.start_client(["cam_2", "cam_3"], name="side")
        wait_for(lambda: run.log_text().count("is ready") >= 2, 600, "clients ready")
        time.sleep(1.0)
        side.kill()
        side.wait()
        time.sleep(1.0)
        run.start_client(["cam_2", "cam_3"], name="side")  # takes a few seconds to start and warm up
        assert run.wait_server(900) == 0
    rec = read_recording(tmp_path / "rec.npz")
    status = rec["status"].tolist()
    assert rec.n_frames == 16, status  # the server went on through the whole take
    assert 1 in status, status  # frames without the side views are marked incomplete...
    first_gap = status.index(1)
    assert STATUS_COMPLETE in status[first_gap:], status  # ...and the restarted client rejoined
    missing = run.summary()["missing_clients"]
    assert len(missing) == 1 and missing[0].startswith("client side (cam_2, cam_3) missing from "), missing
    assert f"first at frame {first_gap}," in missing[0], (missing, status)
    assert "rejoined" in run.log_text()
    incomplete = [f for f, s in enumerate(status) if s != STATUS_COMPLETE]
    assert np.all(np.isnan(rec["capture_times"][incomplete, 2:])), "a missing view must not carry a time"


def test_sigint_finishes_the_recording_and_sigkill_leaves_a_recoverable_journal(tiny_take, tmp_path):
    for sig in (signal.SIGINT, signal.SIGKILL):
        record = tmp_path / f"rec-{sig.name}.npz"
        run = LiveRun(take=tiny_take, record=record, port=free_port(), logs=tmp_path / sig.name)
        with run:
            run.start_server("--clients", "2", "--grid", str(GRID), "--fps", "4")
            run.start_client(["cam_0", "cam_1"])
            run.start_client(["cam_2", "cam_3"])
            wait_for(lambda: (journal_dir(record) / "frames.log").is_file()
                      and (journal_dir(record) / "frames.log").stat().st_size > 0, 90, "recorded frames")
            time.sleep(1.0)
            run.server.send_signal(sig)
            run.wait_server(30)
        if sig == signal.SIGINT:
            assert record.is_file() and not journal_dir(record).exists()
        else:
            assert not record.is_file() and journal_dir(record).is_dir()
            out = subprocess.run([sys.executable, "-m", "vhcap.server.cli", "--recover", str(record)],
                                 capture_output=True, text=True, timeout=60)
            assert out.returncode == 0, out.stderr
            assert "recovered" in out.stdout
        rec = read_recording(record)
        assert 2 <= rec.n_frames < 16, sig.name
        assert np.all(np.diff(rec["frame_index"]) == 1)


def test_demo_runs_the_whole_system_and_scores_it(tmp_path, capsys):
    from vhcap.tools import cli

    assert cli.main(["demo", "--out", str(tmp_path / "demo"), "--frames", "12", "--json"]) == 0
    import json

    out = capsys.readouterr().out
    rows = {r["name"]: r["value"] for r in json.loads(out[out.index("["):])}
    assert rows["live_frames_complete"] == 1.0
    assert rows["live_hull_body_voxels_kept"] > 0.95
    assert rows["live_feature_lost_fraction"] < 0.1
    assert rows["live_feature_err_cm_median"] < 6.0
    assert rows["live_mpjpe_cm"] < 8.0
    assert rows["live_fit_ms"] > 0  # the server fitted frames live once the init pose gave it the body
    for rel in ("recording.npz", "capture.rrd", "fit/pose.bvh", "fit/joints.npz", "fit/body.toml"):
        assert (tmp_path / "demo" / rel).is_file(), rel


def test_previews_decode_to_the_views_image_and_silhouette(tiny_take):
    import cv2

    from vhcap.clients.client import previews
    from vhcap.formats.video import read_video

    take = Take(tiny_take)
    frame = read_video(take.video_path("cam_0"), frames=[3])[0]
    mask = take.truth.silhouettes(3)[0].astype(np.uint8)
    jpeg, png = previews([frame], mask[None])[0]
    image = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert image.shape == frame.shape and np.abs(image.astype(int) - frame).mean() < 6  # JPEG, not exact
    np.testing.assert_array_equal(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE), mask)  # exact


def test_curve_keys_let_known_clients_in_and_keep_strangers_out(tiny_take, tmp_path):
    from vhcap.formats.keys import make_keys

    make_keys(tmp_path / "keys", 2)
    make_keys(tmp_path / "other", 1)  # a client key the server has never seen...
    import shutil

    shutil.copy(tmp_path / "keys" / "server" / "server.key", tmp_path / "other" / "server" / "server.key")  # ...
    # with the server's public key, which every client PC holds: the handshake reaches the server, which refuses it
    run = LiveRun(take=tiny_take, record=tmp_path / "rec.npz", port=free_port(), logs=tmp_path)
    with run:
        run.start_server("--clients", "2", "--grid", str(GRID), "--keys", str(tmp_path / "keys"))
        stranger = subprocess.run(
            [sys.executable, "-m", "vhcap.clients.cli", "--take", str(tiny_take), "--views", "cam_0,cam_1",
             "--server", run.address, "--name", "stranger", "--keys", str(tmp_path / "other")],
            capture_output=True, text=True, timeout=600)
        assert stranger.returncode != 0 and "authentication" in stranger.stderr
        run.start_client(["cam_0", "cam_1"], "--keys", str(tmp_path / "keys"), "--key-name", "client_0")
        run.start_client(["cam_2", "cam_3"], "--keys", str(tmp_path / "keys"), "--key-name", "client_1")
        assert run.wait_server(900) == 0
    rec = read_recording(tmp_path / "rec.npz")
    assert rec.n_frames == 16 and np.all(rec["status"] == STATUS_COMPLETE)
    assert "refused a client at the CURVE handshake" in run.log_text()
