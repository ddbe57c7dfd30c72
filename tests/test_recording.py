"""recording.npz: journal, clean close, recovery after a torn write, and the reader's refusals."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest

from vhcap.calib import dumps_rig, loads_rig
from vhcap.formats import wire
from vhcap.formats.recording import (
    JOURNAL_KIND,
    STATUS_COMPLETE,
    STATUS_INCOMPLETE,
    FrameRecord,
    RecordingError,
    RecordingWriter,
    _encode_record,
    journal_dir,
    read_recording,
    recover,
)
from vhcap.synth.studio import studio_rig

VIEWS = ["cam_0", "cam_1", "cam_2", "cam_3"]


def _meta():
    return {"rig_toml": dumps_rig(studio_rig((160, 120))), "grid_lo": [-1.2, -1.2, 0.0], "grid_hi": [1.2, 1.2, 2.2],
            "grid_shape": [16, 16, 16], "views": VIEWS, "settings": {"fps": 30}}


def _record(f: int, status: int = STATUS_COMPLETE) -> FrameRecord:
    rng = np.random.default_rng(f)
    return FrameRecord(
        frame=f, status=status, trigger_time=0.1 * f, hull_rle=bytes(rng.integers(0, 255, size=f + 3, dtype=np.uint8)),
        features3d=rng.normal(size=(5, 3)), confidence3d=rng.uniform(size=5),
        features2d=rng.normal(size=(4, 5, 2)).astype(np.float32), confidence2d=rng.uniform(size=(4, 5)).astype(
            np.float32), capture_times=0.1 * f + rng.uniform(0, 0.01, size=4),
    )


def test_write_close_read(tmp_path):
    path = tmp_path / "rec.npz"
    writer = RecordingWriter(path, _meta())
    records = [_record(f, STATUS_INCOMPLETE if f == 2 else STATUS_COMPLETE) for f in range(5)]
    for r in records:
        writer.append(r)
    writer.close()
    assert not journal_dir(path).exists()
    rec = read_recording(path)
    assert rec.n_frames == 5 and rec.views == tuple(VIEWS)
    assert rec["status"].tolist() == [0, 0, 1, 0, 0]
    for f, r in enumerate(records):
        assert rec.hull_rle(f) == r.hull_rle
        np.testing.assert_array_equal(rec["features3d"][f], r.features3d)
        np.testing.assert_array_equal(rec["features2d"][f], r.features2d)
    assert rec.rig().names == tuple(VIEWS)


def test_recover_after_a_torn_last_record(tmp_path):
    path = tmp_path / "rec.npz"
    writer = RecordingWriter(path, _meta())
    for f in range(4):
        writer.append(_record(f))
    writer._log.close()  # the process dies here: no close(), no .npz
    log = journal_dir(path) / "frames.log"
    data = log.read_bytes()
    log.write_bytes(data + data[: len(data) // 5])  # and a half-written fifth record
    with pytest.raises(RecordingError, match="--recover"):
        read_recording(path)
    recover(path)
    rec = read_recording(path)
    assert rec["frame_index"].tolist() == [0, 1, 2, 3]
    with pytest.raises(RecordingError, match="no journal"):
        recover(path)


def test_a_corrupt_record_is_skipped_and_the_records_after_it_are_kept(tmp_path):
    path = tmp_path / "rec.npz"
    writer = RecordingWriter(path, _meta())
    for f in range(6):
        writer.append(_record(f))
    writer._log.close()
    log = journal_dir(path) / "frames.log"
    data = bytearray(log.read_bytes())
    data[len(data) // 2] ^= 0xFF  # a flipped byte in the middle: the checksum catches it
    log.write_bytes(bytes(data))
    recover(path)
    kept = read_recording(path)["frame_index"].tolist()
    assert len(kept) == 5 and set(kept) < set(range(6)) and kept == sorted(kept)


def _old_journal_record(r: FrameRecord) -> bytes:
    """A journal record exactly as the previous release wrote it, by hand: the wire message of kind ``result`` (the
    client's message's kind) with frame/status/trigger_time and the six buffers, in the VHJ1 framing."""
    head = json.dumps({"frame": r.frame, "status": r.status, "trigger_time": r.trigger_time, "kind": "result",
                       "version": 1, "buffers": [
                           {"name": "hull", "dtype": "uint8", "shape": [len(r.hull_rle)]},
                           {"name": "features3d", "dtype": "float64", "shape": [5, 3]},
                           {"name": "confidence3d", "dtype": "float64", "shape": [5]},
                           {"name": "features2d", "dtype": "float32", "shape": [len(VIEWS), 5, 2]},
                           {"name": "confidence2d", "dtype": "float32", "shape": [len(VIEWS), 5]},
                           {"name": "capture_times", "dtype": "float64", "shape": [len(VIEWS)]}]},
                      separators=(",", ":")).encode()
    parts = [head, r.hull_rle, r.features3d.astype("<f8").tobytes(), r.confidence3d.astype("<f8").tobytes(),
             r.features2d.astype("<f4").tobytes(), r.confidence2d.astype("<f4").tobytes(),
             r.capture_times.astype("<f8").tobytes()]
    body = struct.pack("<I", len(parts)) + b"".join(struct.pack("<I", len(p)) + p for p in parts)
    return b"VHJ1" + body + struct.pack("<I", zlib.crc32(body))


def test_a_journal_of_the_previous_release_is_recovered(tmp_path):
    """Its records are of kind ``result``; today's are of the journal's own kind ``frame``: both are read, also
    mixed in one journal (a capture recovered by a newer server than the one that wrote it)."""
    path = tmp_path / "rec.npz"
    records = [_record(f, STATUS_INCOMPLETE if f == 1 else STATUS_COMPLETE) for f in range(4)]
    journal = journal_dir(path)
    journal.mkdir()
    (journal / "meta.json").write_text(json.dumps({"format_version": 1, **_meta()}))
    (journal / "frames.log").write_bytes(b"".join(_old_journal_record(r) for r in records[:3]))
    with open(journal / "frames.log", "ab") as log:
        log.write(_encode_record(records[3]))
    recover(path)
    rec = read_recording(path)
    assert rec["frame_index"].tolist() == [0, 1, 2, 3] and rec["status"].tolist() == [0, 1, 0, 0]
    for f, r in enumerate(records):
        assert rec.hull_rle(f) == r.hull_rle and rec["trigger_time"][f] == r.trigger_time
        for key in ("features3d", "confidence3d", "features2d", "confidence2d", "capture_times"):
            np.testing.assert_array_equal(rec[key][f], getattr(r, key))


def test_journal_records_are_of_their_own_kind_and_round_trip():
    r = _record(5)
    frames = r.pack()
    assert json.loads(bytes(frames[0]))["kind"] == JOURNAL_KIND == "frame"
    got = FrameRecord.unpack([bytes(p) for p in frames], n_views=len(VIEWS))
    assert (got.frame, got.status, got.trigger_time, got.hull_rle) == (r.frame, r.status, r.trigger_time, r.hull_rle)
    np.testing.assert_array_equal(got.features2d, r.features2d)
    with pytest.raises(wire.WireError, match="buffer 'features2d'"):
        FrameRecord.unpack([bytes(p) for p in frames], n_views=3)
    with pytest.raises(wire.WireError, match="unexpected 'trigger'"):
        FrameRecord.unpack([bytes(p) for p in wire.pack("trigger", {"frame": 1, "time": 0.0})], n_views=4)


def test_an_unfinished_journal_is_not_overwritten(tmp_path):
    path = tmp_path / "rec.npz"
    RecordingWriter(path, _meta()).append(_record(0))
    with pytest.raises(RecordingError, match="did not finish"):
        RecordingWriter(path, _meta())


@pytest.mark.parametrize("drop, match", [("features3d", "missing features3d"), ("format_version", "format_version")])
def test_reader_refuses_malformed_recordings(tmp_path, drop, match):
    path = tmp_path / "rec.npz"
    writer = RecordingWriter(path, _meta())
    writer.append(_record(0))
    writer.close()
    with np.load(path) as npz:
        arrays = {k: npz[k] for k in npz.files if k != drop}
    np.savez(tmp_path / "bad.npz", **arrays)
    with pytest.raises(RecordingError, match=match):
        read_recording(tmp_path / "bad.npz")


def test_rig_text_round_trip():
    rig = studio_rig((320, 240))
    assert loads_rig(dumps_rig(rig)).cameras == rig.cameras
