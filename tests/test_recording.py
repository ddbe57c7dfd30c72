"""recording.npz: journal, clean close, recovery after a torn write, and the reader's refusals."""

from __future__ import annotations

import numpy as np
import pytest

from vhcap.calib import dumps_rig, loads_rig
from vhcap.formats.recording import (
    STATUS_COMPLETE,
    STATUS_INCOMPLETE,
    FrameRecord,
    RecordingError,
    RecordingWriter,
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
