"""A full disk while recording (issue 13): the writer keeps every whole frame, the server stops cleanly, recovery
onto another volume gets them all back, and the server warns beforehand when the free space is short.

The disk is made full two ways: a file object that runs out of room after N records (always), and a real tmpfs a few
pages big (where this process may mount one: root or CAP_SYS_ADMIN; skipped with the reason otherwise).
"""

from __future__ import annotations

import errno
import json
import logging
import os
import re
import shutil
import subprocess
import sys
import threading
import time
from collections import namedtuple
from pathlib import Path

import numpy as np
import pytest
import zmq
from conftest import cylinder_occupancy, registered_server

from vhcap.calib import dumps_rig
from vhcap.formats import rle, wire
from vhcap.formats.grid import VoxelGrid
from vhcap.formats.recording import (
    _MAGIC,
    STATUS_COMPLETE,
    FrameRecord,
    RecordingError,
    RecordingFull,
    RecordingWriter,
    estimate_frame_bytes,
    journal_dir,
    read_journal,
    read_recording,
    recover,
)
from vhcap.synth.studio import studio_rig

VIEWS = ["cam_0", "cam_1", "cam_2", "cam_3"]


def _meta(grid_shape=(16, 16, 16)):
    return {"rig_toml": dumps_rig(studio_rig((160, 120))), "grid_lo": [-1.2, -1.2, 0.0], "grid_hi": [1.2, 1.2, 2.2],
            "grid_shape": list(grid_shape), "views": VIEWS, "settings": {"fps": 30}}


def _record(f: int) -> FrameRecord:
    rng = np.random.default_rng(f)
    return FrameRecord(
        frame=f, status=STATUS_COMPLETE, trigger_time=0.1 * f,
        hull_rle=bytes(rng.integers(0, 255, size=200 + 7 * f, dtype=np.uint8)), features3d=rng.normal(size=(5, 3)),
        confidence3d=rng.uniform(size=5), features2d=rng.normal(size=(4, 5, 2)).astype(np.float32),
        confidence2d=rng.uniform(size=(4, 5)).astype(np.float32), capture_times=0.1 * f + rng.uniform(0, 0.01, size=4),
    )


def _assert_frames_equal(path: Path, records: list[FrameRecord]) -> None:
    rec = read_recording(path)
    assert rec.n_frames == len(records)
    assert rec["frame_index"].tolist() == [r.frame for r in records]
    for f, r in enumerate(records):
        assert rec.hull_rle(f) == r.hull_rle
        np.testing.assert_array_equal(rec["features3d"][f], r.features3d)
        np.testing.assert_array_equal(rec["features2d"][f], r.features2d)
        np.testing.assert_array_equal(rec["capture_times"][f], r.capture_times)


def _enospc() -> OSError:
    return OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))


class _FillsUp:
    """The journal's file, on a disk with room for ``whole`` records: the next one is written half (``mode`` "write":
    the rest of it raises ENOSPC) or whole but its flush raises (``mode`` "flush"). ``truncate_fails``: cutting the
    torn record off fails too."""

    def __init__(self, real, whole: int, *, mode: str = "write", truncate_fails: bool = False) -> None:
        self.real, self.whole, self.mode, self.truncate_fails = real, whole, mode, truncate_fails
        self.records = 0
        self.torn = False

    def write(self, data) -> int:
        data = bytes(data)
        if data[:4] == _MAGIC:  # the writer hands each record over in one call first
            self.records += 1
        if self.records <= self.whole or self.mode == "flush":
            return self.real.write(data)
        if not self.torn:
            self.torn = True
            return self.real.write(data[: len(data) // 2])
        raise _enospc()

    def flush(self) -> None:
        if self.mode == "flush" and self.records > self.whole:
            raise _enospc()
        self.real.flush()

    def truncate(self, size: int) -> int:
        if self.truncate_fails:
            raise OSError(errno.EIO, os.strerror(errno.EIO))
        return self.real.truncate(size)

    def __getattr__(self, name):
        return getattr(self.real, name)


def _filling_writer(path: Path, whole: int, **kwargs) -> RecordingWriter:
    writer = RecordingWriter(path, _meta())
    writer._log = _FillsUp(writer._log, whole, **kwargs)
    return writer


def _append_until_full(writer: RecordingWriter, limit: int = 10_000) -> tuple[list[FrameRecord], RecordingFull]:
    appended = []
    for f in range(limit):
        record = _record(f)
        try:
            writer.append(record)
        except RecordingFull as exc:
            return appended, exc
        appended.append(record)
    raise AssertionError(f"{limit} frames fitted: the disk never filled up")


def _reference_log(tmp_path: Path, records: list[FrameRecord]) -> bytes:
    """frames.log as a writer with room to spare writes these records."""
    path = tmp_path / "reference" / "rec.npz"
    path.parent.mkdir()
    writer = RecordingWriter(path, _meta())
    for r in records:
        writer.append(r)
    writer._log.close()
    return (journal_dir(path) / "frames.log").read_bytes()


def _other_files(folder: Path) -> list[str]:
    return [p.name for p in folder.iterdir() if p.name != journal_dir("rec.npz").name]


# -- the writer, on a file that runs out of room -----------------------------------------------------------------------

@pytest.mark.parametrize("mode", ["write", "flush"])
@pytest.mark.parametrize("whole", [0, 3])
def test_a_full_disk_keeps_exactly_the_whole_frames(tmp_path, mode, whole):
    path = tmp_path / "rec.npz"
    writer = _filling_writer(path, whole, mode=mode)
    appended, full = _append_until_full(writer)
    assert len(appended) == whole == full.frames_safe == writer.n_frames
    assert full.disk_full and full.journal == journal_dir(path) and isinstance(full, RecordingError)
    assert f"{whole} frames are safe in {journal_dir(path)}" in str(full)
    assert f"vhcap-server --recover {path} --out OTHER.npz" in str(full) and "\n" not in str(full)
    # The torn record is cut off: the journal is byte for byte what a writer with room writes for the whole frames.
    assert (journal_dir(path) / "frames.log").read_bytes() == _reference_log(tmp_path, appended)
    with pytest.raises(RecordingFull):
        writer.append(_record(99))  # and it stays stopped
    assert writer.close() == journal_dir(path)  # no second error, no pack in place on the full disk
    assert writer.close() == journal_dir(path)
    assert not path.exists() and journal_dir(path).is_dir()
    other = tmp_path / "elsewhere" / "other.npz"
    other.parent.mkdir()
    assert recover(path, out=other) == other
    _assert_frames_equal(other, appended)
    assert journal_dir(path).is_dir() and not path.exists()  # with out, the journal stays for the user to delete


def test_a_torn_record_that_cannot_be_cut_off_is_dropped_by_recovery(tmp_path, caplog):
    path = tmp_path / "rec.npz"
    writer = _filling_writer(path, 4, truncate_fails=True)
    appended, full = _append_until_full(writer)
    assert full.frames_safe == 4 and "could not cut off the torn record" in caplog.text
    writer.close()
    assert len((journal_dir(path) / "frames.log").read_bytes()) > len(_reference_log(tmp_path, appended))
    with caplog.at_level(logging.WARNING):
        recover(path, out=tmp_path / "other.npz")
    assert "is torn" in caplog.text
    _assert_frames_equal(tmp_path / "other.npz", appended)


def _savez_fills_the_disk(monkeypatch) -> list[Path]:
    """np.savez writes part of its file, then the disk is full. Returns the paths it wrote to."""
    written = []

    def savez(file, **arrays):
        written.append(Path(file))
        Path(file).write_bytes(b"PK\x03\x04" + bytes(1000))
        raise _enospc()

    monkeypatch.setattr(np, "savez", savez)
    return written


def test_recovery_in_place_on_a_full_disk_says_to_give_out_and_leaves_no_partial_file(tmp_path, monkeypatch):
    path = tmp_path / "rec.npz"
    writer = _filling_writer(path, 5)
    appended, _ = _append_until_full(writer)
    writer.close()
    journal_bytes = (journal_dir(path) / "frames.log").read_bytes()
    with monkeypatch.context() as patch:
        written = _savez_fills_the_disk(patch)
        with pytest.raises(RecordingError, match=r"the disk is full .*give --out on another volume") as caught:
            recover(path)
    assert type(caught.value) is RecordingError and "\n" not in str(caught.value)
    assert written and not any(p.exists() for p in written)  # the partial .npz is gone
    assert _other_files(tmp_path) == []
    assert (journal_dir(path) / "frames.log").read_bytes() == journal_bytes  # untouched
    recover(path)  # the disk has room again: in place, and the journal goes
    _assert_frames_equal(path, appended)
    assert not journal_dir(path).exists()


def test_recovery_that_cannot_write_its_output_names_the_reason(tmp_path):
    path = tmp_path / "rec.npz"
    writer = _filling_writer(path, 2)
    _append_until_full(writer)
    with pytest.raises(RecordingError, match=r"cannot recover .*rec\.npz\.journal into .*No such file or directory"):
        recover(path, out=tmp_path / "no_such_folder" / "other.npz")
    assert journal_dir(path).is_dir()


def test_a_full_disk_while_packing_at_close_keeps_the_journal_without_raising(tmp_path, monkeypatch):
    path = tmp_path / "rec.npz"
    writer = RecordingWriter(path, _meta())
    records = [_record(f) for f in range(4)]
    for r in records:
        writer.append(r)
    with monkeypatch.context() as patch:
        _savez_fills_the_disk(patch)
        assert writer.close() == journal_dir(path)
    assert writer.stopped is not None and writer.stopped.frames_safe == 4 and writer.stopped.disk_full
    assert "while packing the recording" in str(writer.stopped) and "--out OTHER.npz" in str(writer.stopped)
    assert _other_files(tmp_path) == []
    recover(path, out=tmp_path / "other.npz")
    _assert_frames_equal(tmp_path / "other.npz", records)


def test_a_writer_that_cannot_start_says_so(tmp_path, monkeypatch):
    (tmp_path / "a_file").write_text("not a folder")
    with pytest.raises(RecordingError, match="a_file/rec.npz.journal: cannot start the recording"):
        RecordingWriter(tmp_path / "a_file" / "rec.npz", _meta())

    def no_room(path, text):
        raise _enospc()

    monkeypatch.setattr("vhcap.formats.recording.write_text_atomic", no_room)
    with pytest.raises(RecordingError, match=r"cannot start the recording \(No space left on device\)"):
        RecordingWriter(tmp_path / "rec.npz", _meta())
    assert not journal_dir(tmp_path / "rec.npz").exists()  # so that the next capture is not refused for it


# -- the writer on a real, tiny volume ---------------------------------------------------------------------------------

@pytest.fixture
def small_volume(tmp_path):
    """mount(kilobytes) -> the folder of a tmpfs that small; unmounted at the end. Skips where mounting is not
    permitted (it needs root or CAP_SYS_ADMIN; CI containers often have neither)."""
    mounted: list[Path] = []

    def mount(kilobytes: int) -> Path:
        where = tmp_path / f"volume_{len(mounted)}"
        where.mkdir()
        if shutil.which("mount") is None or os.geteuid() != 0:
            pytest.skip("mounting a tmpfs needs root and mount(8); the file-object tests cover the writer without it")
        done = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={kilobytes}k,mode=0755", "tmpfs", str(where)],
                              capture_output=True, text=True)
        if done.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here ({done.stderr.strip() or done.returncode}); the file-object tests "
                        "cover the writer without it")
        mounted.append(where)
        return where

    try:
        yield mount
    finally:
        for where in reversed(mounted):
            if subprocess.run(["umount", str(where)], capture_output=True).returncode != 0:
                subprocess.run(["umount", "-l", str(where)], capture_output=True)  # still busy: detach it now


def test_a_writer_on_a_tiny_volume_stops_at_the_last_whole_frame(small_volume, tmp_path):
    volume = small_volume(12)
    path = volume / "rec.npz"
    writer = RecordingWriter(path, _meta())
    appended, full = _append_until_full(writer)
    assert full.disk_full and full.frames_safe == len(appended) > 0
    assert writer.close() == journal_dir(path)
    meta, records = read_journal(journal_dir(path))
    assert [r.frame for r in records] == [r.frame for r in appended]  # no torn record left to drop
    with pytest.raises(RecordingError, match=r"the disk is full .*give --out on another volume"):
        recover(path)
    assert _other_files(volume) == []
    recover(path, out=tmp_path / "other.npz")
    _assert_frames_equal(tmp_path / "other.npz", appended)


# -- the server --------------------------------------------------------------------------------------------------------

@pytest.fixture
def full_disk_server(tmp_path):
    """A real CaptureServer with a registered DEALER as its client, recording to a journal with room for 5 frames."""
    ctx = zmq.Context()
    server, dealer = registered_server(ctx, "front", timeout=0.5, first_frame_timeout=5.0, frames=40)
    grid = server.grid
    server.writer = RecordingWriter(tmp_path / "rec.npz", {
        "rig_toml": dumps_rig(server.rig), "grid_lo": grid.lower.tolist(), "grid_hi": grid.upper.tolist(),
        "grid_shape": list(grid.shape), "views": list(server.rig.names), "settings": {}})
    server.writer._log = _FillsUp(server.writer._log, 5)
    yield server, dealer
    dealer.close()
    server.socket.close(linger=0)
    ctx.term()


def _answer_until_bye(dealer, grid: VoxelGrid, kinds: list[str]) -> None:
    hull = np.frombuffer(rle.encode(np.ones(grid.shape, bool), grid), np.uint8)
    while dealer.poll(60_000):  # the first trigger waits for the server's warm-up
        msg = wire.unpack(dealer.recv_multipart())
        kinds.append(msg.kind)
        if msg.kind == "bye":
            return
        if msg.kind == "trigger":
            dealer.send_multipart(wire.pack(
                "result", {"client": "front", "frame": msg.header["frame"], "views": ["cam_0", "cam_1"],
                           "capture_times": [0.0, 0.0]},
                {"hull": hull, "features2d": np.zeros((2, 5, 2), np.float32),
                 "confidence2d": np.ones((2, 5), np.float32)}))


def test_the_server_stops_cleanly_on_a_full_disk(full_disk_server, tmp_path):
    server, dealer = full_disk_server
    kinds: list[str] = []
    client = threading.Thread(target=_answer_until_bye, args=(dealer, server.grid, kinds))
    client.start()
    stats = server.run()  # in this thread: run() installs signal handlers
    client.join(30)
    assert not client.is_alive() and kinds[-1] == "bye"
    assert stats.disk_full and stats.frames_safe == 5
    assert stats.frames == 6  # the sixth was captured, and is the one that did not fit
    assert kinds.count("trigger") == 6  # and the capture stopped there
    summary = stats.summary()
    assert summary["disk_full"] is True and summary["frames_safe"] == 5
    assert not (tmp_path / "rec.npz").exists()
    recover(tmp_path / "rec.npz", out=tmp_path / "other.npz")
    assert read_recording(tmp_path / "other.npz")["frame_index"].tolist() == [0, 1, 2, 3, 4]


class _ServerOnAFullDisk:
    """Stands in for CaptureServer in vhcap-server's main: records 3 frames, then the disk is full."""

    def __init__(self, rig, grid, settings, *, record=None, **_kwargs) -> None:
        from vhcap.server.server import CaptureStats

        self.endpoint, self.session, self.stats = "tcp://127.0.0.1:0", "test", CaptureStats()
        self.writer = _filling_writer(Path(record), 3)

    def run(self):
        _append_until_full(self.writer)
        self.stats.frames = 4
        self.writer.close()
        # as CaptureServer.run does: the stats say what the recording's stop left
        self.stats.disk_full, self.stats.frames_safe = self.writer.stopped.disk_full, self.writer.stopped.frames_safe
        return self.stats


def test_vhcap_server_ends_with_one_error_line_on_a_full_disk(tmp_path, monkeypatch, capsys):
    from vhcap.server import cli

    monkeypatch.setattr(cli, "CaptureServer", _ServerOnAFullDisk)
    record = tmp_path / "rec.npz"
    code = cli.main(["--calib", str(Path(__file__).parents[1] / "fixtures" / "tiny_take" / "rig.toml"), "--record",
                     str(record), "--grid", "8", "--headless", "--summary", str(tmp_path / "summary.json")])
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert code == 1 and len(errors) == 1 and "Traceback" not in err
    assert errors[0] == (f"error: {record}: the disk is full; 3 frames are safe in {journal_dir(record)}: recover "
                         f"them onto another volume with `vhcap-server --recover {record} --out OTHER.npz`")
    summary = json.loads((tmp_path / "summary.json").read_text())
    assert summary["disk_full"] is True and summary["frames_safe"] == 3 and summary["frames"] == 4

    with monkeypatch.context() as patch:  # the disk is still full: in place, recovery fails with one error line
        _savez_fills_the_disk(patch)
        assert cli.main(["--recover", str(record)]) != 0
    err = capsys.readouterr().err
    errors = [line for line in err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "Traceback" not in err, err
    assert re.fullmatch(r"error: .*the disk is full .*give --out on another volume, e\.g\. `vhcap-server --recover "
                        r".*rec\.npz --out OTHER\.npz`", errors[0]), errors[0]
    other = tmp_path / "other.npz"
    assert cli.main(["--recover", str(record), "--out", str(other)]) == 0
    out = capsys.readouterr().out
    assert f"recovered 3 frames into {other}" in out and "is kept" in out
    assert read_recording(other).n_frames == 3 and journal_dir(record).is_dir()
    assert cli.main(["--out", str(other)]) == 2
    assert "--out is for --recover" in capsys.readouterr().err


# -- the free-space warning --------------------------------------------------------------------------------------------

def test_the_frame_size_estimate_covers_a_person_sized_hull():
    """A T-posed body of 15 cm cylinders on the studio grids: the estimate is above what it takes, and not wildly."""
    body = [((0, 0, 0.9), (0, 0, 1.5)), ((0.1, 0, 0.05), (0.1, 0, 0.9)), ((-0.1, 0, 0.05), (-0.1, 0, 0.9)),
            ((-0.8, 0, 1.4), (0.8, 0, 1.4)), ((0, 0, 1.55), (0, 0, 1.75))]
    segments = [(np.array(a, float), np.array(b, float)) for a, b in body]
    from vhcap.formats.recording import _encode_record

    for n in (32, 64, 128):
        grid = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=n)
        hull = rle.encode(cylinder_occupancy(grid, segments, 0.15), grid)
        record = FrameRecord(frame=12345, status=STATUS_COMPLETE, trigger_time=time.time(), hull_rle=hull,
                             features3d=np.zeros((5, 3)), confidence3d=np.zeros(5),
                             features2d=np.zeros((4, 5, 2), np.float32), confidence2d=np.zeros((4, 5), np.float32),
                             capture_times=np.zeros(4))
        measured = len(_encode_record(record))
        estimate = estimate_frame_bytes(grid, n_views=4)
        assert measured <= estimate <= 4 * measured, (n, measured, estimate)
    assert estimate_frame_bytes(VoxelGrid(lower=(-1.2, -1.2, 0), upper=(1.2, 1.2, 2.2), shape=128), n_views=8) > estimate


_Usage = namedtuple("_Usage", "total used free")


@pytest.fixture
def recording_server(tmp_path):
    from vhcap.server.server import CaptureServer, ServerSettings

    ctx = zmq.Context()
    grid = VoxelGrid(lower=(-1.2, -1.2, 0.0), upper=(1.2, 1.2, 2.2), shape=(128, 128, 128))
    server = CaptureServer(studio_rig((160, 120)), grid, ServerSettings(bind="tcp://127.0.0.1:*"), context=ctx,
                           record=tmp_path / "rec.npz")
    yield server
    server.writer.close()
    server.socket.close(linger=0)
    ctx.term()


@pytest.mark.parametrize("free, warned", [(3_000_000, True), (2 * 10 ** 12, False)])
def test_the_server_warns_when_the_free_space_holds_only_minutes(recording_server, monkeypatch, caplog, free, warned):
    seen = []

    def disk_usage(folder):
        seen.append(Path(folder))
        return _Usage(10 ** 13, 10 ** 13 - free, free)

    monkeypatch.setattr(shutil, "disk_usage", disk_usage)
    with caplog.at_level(logging.WARNING, logger="vhcap.server.server"):
        seconds = recording_server.check_disk()
    assert seen == [recording_server.writer.path.absolute().parent]
    frame_bytes = estimate_frame_bytes(VoxelGrid(lower=(-1.2, -1.2, 0), upper=(1.2, 1.2, 2.2), shape=128), n_views=4)
    assert seconds == pytest.approx(free / (2 * frame_bytes * 30))  # 30 fps: triggering as fast as clients answer
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    if warned:
        assert len(warnings) == 1 and "only 3.0 MB free" in warnings[0] and "estimated from the grid" in warnings[0]
        assert f"holds about {seconds:.2g} s of capture" in warnings[0]
    else:
        assert not warnings


def test_the_server_warns_again_at_the_frames_measured_size(recording_server, monkeypatch, caplog):
    monkeypatch.setattr(shutil, "disk_usage", lambda folder: _Usage(10 ** 9, 10 ** 9 - 5_000_000, 5_000_000))
    with caplog.at_level(logging.WARNING, logger="vhcap.server.server"):
        for f in range(30):
            recording_server._keep(_record(f))
    warnings = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "(measured)" in warnings[0] and "5.0 MB free" in warnings[0]


# -- a real capture onto a tiny volume ---------------------------------------------------------------------------------

def test_a_live_capture_onto_a_tiny_volume_stops_with_one_error_and_recovers_elsewhere(tiny_take, small_volume,
                                                                                      tmp_path):
    """Real server and clients on the committed take (16 frames at 32^3, about 1.1 kB each) recording onto a 12 kB
    tmpfs: the journal fills up after a few frames."""
    from vhcap.formats.grid import floor_box
    from vhcap.formats.take import Take
    from vhcap.tools.live import LiveRun, free_port
    from vhcap.tools.single_process import process_take

    volume = small_volume(12)
    record = volume / "rec.npz"
    run = LiveRun(take=tiny_take, record=record, port=free_port(), logs=tmp_path / "logs")
    run.logs.mkdir()
    cmd = [sys.executable, "-m", "vhcap.server.cli", "--calib", str(tiny_take / "rig.toml"), "--record", str(record),
           "--bind", run.address, "--clients", "2", "--grid", "32", "--headless",
           "--summary", str(volume / "summary.json")]  # on the full volume too: it must not turn into a traceback
    with run, open(tmp_path / "server.err", "wb") as err:
        run.server = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        run.start_client(["cam_0", "cam_1"])
        run.start_client(["cam_2", "cam_3"])
        code = run.wait_server(240)
    stderr = (tmp_path / "server.err").read_text()
    errors = [line for line in stderr.splitlines() if line.startswith("error:")]
    assert code == 1 and len(errors) == 1 and "Traceback" not in stderr, stderr[-3000:]
    assert re.search(r"WARNING vhcap\.server\.server: only \d+ kB free for ", stderr)  # before the first trigger
    if (volume / "summary.json").exists():  # it fitted, or else no empty file is left behind
        assert json.loads((volume / "summary.json").read_text())["disk_full"] is True
    safe = int(re.search(r"; (\d+) frames are safe in ", errors[0]).group(1))
    assert 0 < safe < 16 and f"--recover {record} --out OTHER.npz" in errors[0]

    in_place = subprocess.run([sys.executable, "-m", "vhcap.server.cli", "--recover", str(record)],
                              capture_output=True, text=True, timeout=120)
    assert in_place.returncode != 0 and "Traceback" not in in_place.stderr
    errors = [line for line in in_place.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and re.fullmatch(r"error: .*the disk is full .*--out.*", errors[0]), in_place.stderr
    other = tmp_path / "other.npz"
    done = subprocess.run([sys.executable, "-m", "vhcap.server.cli", "--recover", str(record), "--out", str(other)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    rec = read_recording(other)
    assert rec["frame_index"].tolist() == list(range(safe))
    take = Take(tiny_take)
    lo, hi = floor_box(take.rig)
    reference = list(process_take(take, VoxelGrid(lower=np.array(lo), upper=np.array(hi), shape=32)))
    for f in range(safe):
        assert rec.hull_rle(f) == reference[f].hull_rle, f"frame {f}: the recovered hull differs"
