"""The take folder and truth.npz: refusals name the file and the field; the writer round-trips."""

from __future__ import annotations

import numpy as np
import pytest

from vhcap.formats.take import Take, TakeError, read_truth, write_truth
from vhcap.formats.video import VideoError, read_video


def _arrays(tiny_take):
    with np.load(tiny_take / "truth.npz") as npz:
        return {k: npz[k] for k in npz.files if k != "format_version"}


def test_truth_round_trip(tiny_take, tmp_path):
    arrays = _arrays(tiny_take)
    write_truth(tmp_path / "truth.npz", **arrays)
    truth = read_truth(tmp_path / "truth.npz")
    for key, value in arrays.items():
        np.testing.assert_array_equal(truth[key], value)
    assert truth.silhouettes(slice(0, 2)).shape == (2, 4, 120, 160)


@pytest.mark.parametrize("change, message", [
    (lambda a: a.pop("silhouettes"), "missing silhouettes"),
    (lambda a: a.update(silhouettes=a["silhouettes"][:, :, :, :10]), "silhouettes has shape"),
    (lambda a: a.update(joint_names=a["joint_names"][::-1]), "joint_names"),
])
def test_malformed_truth_is_refused(tiny_take, tmp_path, change, message):
    arrays = _arrays(tiny_take)
    change(arrays)
    write_truth(tmp_path / "truth.npz", **arrays)
    with pytest.raises(TakeError, match=message) as exc:
        read_truth(tmp_path / "truth.npz")
    assert "truth.npz" in str(exc.value)


def test_other_versions_and_non_npz_are_refused(tiny_take, tmp_path):
    arrays = _arrays(tiny_take)
    np.savez(tmp_path / "truth.npz", format_version=np.int64(99), **arrays)
    with pytest.raises(TakeError, match="format_version 99"):
        read_truth(tmp_path / "truth.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip at all")
    with pytest.raises(TakeError, match="junk.npz: not a readable"):
        read_truth(tmp_path / "junk.npz")


def test_take_folder_checks(tiny_take, tmp_path):
    with pytest.raises(TakeError, match="no such directory"):
        Take(tmp_path / "missing")
    with pytest.raises(TakeError, match="no rig.toml"):
        Take(tmp_path)
    take = Take(tiny_take)
    with pytest.raises(TakeError, match="cam_9"):
        take.video_path("cam_9")


def test_videos_that_are_not_there_or_not_videos(tmp_path):
    with pytest.raises(VideoError, match="no such video"):
        read_video(tmp_path / "a.avi")
    (tmp_path / "b.avi").write_bytes(b"\x00" * 100)
    with pytest.raises(VideoError, match="b.avi"):
        read_video(tmp_path / "b.avi")


def test_reading_chosen_frames(tiny_take):
    take = Take(tiny_take)
    every = read_video(take.video_path("cam_1"))
    some = read_video(take.video_path("cam_1"), frames=[3, 0, 15])
    np.testing.assert_array_equal(some, every[[3, 0, 15]])
    with pytest.raises(VideoError, match="no frame 16"):
        read_video(take.video_path("cam_1"), frames=[16])
