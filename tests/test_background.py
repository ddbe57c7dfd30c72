"""Background models: statistics with known answers, every source, the file round trip, and the errors."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.stages.background import (
    BACKGROUND_FORMAT_VERSION,
    MIN_BACKGROUND_FRAMES,
    BackgroundError,
    BackgroundModel,
    background_from_frames,
    background_from_images,
    background_from_source,
    background_from_video,
    load_background,
    save_background,
    take_backgrounds,
)


def _write_video(path, frames, fps=10.0):
    h, w = frames[0].shape[:2]
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert writer.isOpened()
    for f in frames:
        writer.write(f)
    writer.release()
    return path


def _frames(n, h=12, w=16, seed=0):
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, (h, w, 3), dtype=np.uint8) for _ in range(n)]


def test_mean_and_sigma_are_exact_for_two_alternating_values():
    # half the frames a, half b: mean (a + b) / 2 and (population) sigma |a - b| / 2, exactly
    a = np.full((4, 6, 3), 10, np.uint8)
    b = np.full((4, 6, 3), 30, np.uint8)
    b[0, 0] = (10, 250, 0)
    model = background_from_frames([a, b] * 20, camera="c", min_frames=40)
    assert model.n_frames == 40
    np.testing.assert_array_equal(model.mean[1, 1], [20, 20, 20])
    np.testing.assert_array_equal(model.sigma[1, 1], [10, 10, 10])
    np.testing.assert_array_equal(model.mean[0, 0], [10, 130, 5])
    np.testing.assert_array_equal(model.sigma[0, 0], [0, 120, 5])
    assert model.mean.dtype == model.sigma.dtype == np.float32
    assert model.size == (6, 4)


def test_constant_frames_have_zero_sigma_not_negative():
    frame = np.full((5, 7, 3), 255, np.uint8)  # a saturated pixel: sum of squares minus square of sum rounds
    model = background_from_frames([frame] * 31, camera="c")
    assert np.all(model.sigma == 0) and np.all(model.mean == 255)


def test_random_frames_match_numpy():
    frames = _frames(33)
    model = background_from_frames(frames, camera="c")
    stack = np.stack(frames).astype(np.float64)
    np.testing.assert_allclose(model.mean, stack.mean(axis=0), rtol=0, atol=1e-4)
    np.testing.assert_allclose(model.sigma, stack.std(axis=0), rtol=0, atol=1e-3)


def test_first_n_frames_only():
    frames = _frames(40)
    model = background_from_frames(iter(frames), camera="c", n_frames=30)
    assert model.n_frames == 30
    np.testing.assert_allclose(model.mean, np.mean(frames[:30], axis=0), atol=1e-4)


def test_video_of_the_tiny_take(tiny_take):
    path = Take(tiny_take).background_path("cam_1")
    model = background_from_video(path)
    assert model.camera == "cam_1" and model.n_frames == 30 and model.source == str(path)
    np.testing.assert_allclose(model.mean, read_video(path).mean(axis=0), atol=1e-3)
    assert model.size == (160, 120)


def test_take_backgrounds_in_rig_order(tiny_take):
    take = Take(tiny_take)
    models = take_backgrounds(take)
    assert [m.camera for m in models] == list(take.rig.names)
    assert [m.camera for m in take_backgrounds(take, ["cam_3", "cam_0"])] == ["cam_3", "cam_0"]


def test_images_give_the_same_model_as_frames(tmp_path):
    frames = _frames(30)
    paths = []
    for i, f in enumerate(frames):
        paths.append(tmp_path / f"bg_{i:02d}.png")
        cv2.imwrite(str(paths[-1]), f)
    from_images = background_from_images(paths, camera="cam_x")
    from_frames = background_from_frames(frames, camera="cam_x")
    np.testing.assert_array_equal(from_images.mean, from_frames.mean)
    np.testing.assert_array_equal(from_images.sigma, from_frames.sigma)


def test_live_source_takes_the_first_frames_after_skip(tmp_path):
    # a video file is an OpenCV source like a device; MJPG changes pixels, so compare with the decoded frames
    path = _write_video(tmp_path / "live.avi", _frames(45))
    decoded = read_video(path)
    model = background_from_source(str(path), camera="webcam", n_frames=30, skip=5)
    assert model.camera == "webcam" and model.n_frames == 30
    np.testing.assert_allclose(model.mean, decoded[5:35].astype(np.float64).mean(axis=0), atol=1e-3)


def test_save_load_round_trip(tmp_path):
    model = background_from_frames(_frames(30), camera="cam_7", source="somewhere")
    path = save_background(model, tmp_path / "bg.npz")
    back = load_background(path)
    assert (back.camera, back.n_frames, back.source) == ("cam_7", 30, "somewhere")
    np.testing.assert_array_equal(back.mean, model.mean)
    np.testing.assert_array_equal(back.sigma, model.sigma)
    with np.load(path) as npz:
        assert int(npz["format_version"]) == BACKGROUND_FORMAT_VERSION


# --- bad input -------------------------------------------------------------------------------------------------------

def test_too_few_frames_names_the_camera_and_counts():
    with pytest.raises(BackgroundError, match=r"camera 'cam_2'.*only 29 background frames, need at least 30"):
        background_from_frames(_frames(29), camera="cam_2")
    assert MIN_BACKGROUND_FRAMES == 30


def test_asking_for_more_frames_than_the_source_has():
    with pytest.raises(BackgroundError, match=r"camera 'cam_2'.*asked for 40 .*has only 31"):
        background_from_frames(_frames(31), camera="cam_2", n_frames=40)
    with pytest.raises(BackgroundError, match=r"asked for 10 .*need at least 30"):
        background_from_frames(_frames(31), camera="cam_2", n_frames=10)


def test_empty_source():
    with pytest.raises(BackgroundError, match=r"camera 'cam_0'.*no frames"):
        background_from_frames([], camera="cam_0")


def test_missing_and_unreadable_video(tmp_path):
    with pytest.raises(BackgroundError, match=r"camera 'cam_9'.*nope\.avi: no such video file"):
        background_from_video(tmp_path / "nope.avi", camera="cam_9")
    junk = tmp_path / "cam_4.avi"
    junk.write_bytes(b"this is not a video")
    with pytest.raises(BackgroundError, match=r"camera 'cam_4'"):
        background_from_video(junk)


def test_short_video_names_the_file(tmp_path):
    path = _write_video(tmp_path / "cam_5.avi", _frames(12))
    with pytest.raises(BackgroundError, match=r"camera 'cam_5' \(.*cam_5\.avi\): only 12 background frames"):
        background_from_video(path)


def test_unopenable_live_source():
    with pytest.raises(BackgroundError, match=r"camera 'front'.*cannot open"):
        background_from_source("/nonexistent/device/or/url.avi", camera="front")


def test_unreadable_image(tmp_path):
    bad = tmp_path / "bg_03.png"
    bad.write_bytes(b"not a png")
    with pytest.raises(BackgroundError, match=r"camera 'cam_1'.*bg_03\.png: not a readable image"):
        background_from_images([bad], camera="cam_1")
    with pytest.raises(BackgroundError, match=r"camera 'cam_1': no background images"):
        background_from_images([], camera="cam_1")


def test_frames_of_changing_size_or_kind():
    frames = _frames(5) + [np.zeros((12, 17, 3), np.uint8)]
    with pytest.raises(BackgroundError, match=r"camera 'c'.*frame 5 is 17x12, the first was 16x12"):
        background_from_frames(frames, camera="c")
    with pytest.raises(BackgroundError, match=r"camera 'c'.*frame 0 has shape \(12, 16\)"):
        background_from_frames([np.zeros((12, 16), np.uint8)], camera="c")
    with pytest.raises(BackgroundError, match=r"camera 'c'.*dtype float32, expected uint8"):
        background_from_frames([np.zeros((12, 16, 3), np.float32)], camera="c")


def test_check_frame_names_camera_and_what_is_wrong():
    model = background_from_frames(_frames(30), camera="cam_3")
    model.check_frame(np.zeros((12, 16, 3), np.uint8))
    with pytest.raises(BackgroundError, match=r"camera 'cam_3': frame is 32x24, the background model is 16x12"):
        model.check_frame(np.zeros((24, 32, 3), np.uint8))
    with pytest.raises(BackgroundError, match=r"camera 'cam_3'.*1 channels.*3 channels"):
        model.check_frame(np.zeros((12, 16), np.uint8))
    with pytest.raises(BackgroundError, match=r"camera 'cam_3'.*4 channels"):
        model.check_frame(np.zeros((12, 16, 4), np.uint8))
    with pytest.raises(BackgroundError, match=r"camera 'cam_3'.*dtype is uint16"):
        model.check_frame(np.zeros((12, 16, 3), np.uint16))


def test_bad_model_files(tmp_path):
    with pytest.raises(BackgroundError, match="no such background file"):
        load_background(tmp_path / "none.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"junk")
    with pytest.raises(BackgroundError, match="junk.npz: not a readable .npz"):
        load_background(junk)
    old = tmp_path / "old.npz"
    np.savez(old, format_version=np.int64(0), camera=np.array("c"), mean=np.zeros((2, 2, 3), np.float32),
             sigma=np.zeros((2, 2, 3), np.float32), n_frames=np.int64(30))
    with pytest.raises(BackgroundError, match="old.npz: format_version 0"):
        load_background(old)
    partial = tmp_path / "partial.npz"
    np.savez(partial, format_version=np.int64(1), camera=np.array("c"), mean=np.zeros((2, 2, 3), np.float32))
    with pytest.raises(BackgroundError, match="partial.npz: missing sigma, n_frames"):
        load_background(partial)
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, format_version=np.int64(1), camera=np.array("c"), mean=np.zeros((2, 2, 3), np.float64),
             sigma=np.zeros((2, 2, 3), np.float32), n_frames=np.int64(30))
    with pytest.raises(BackgroundError, match=r"wrong.npz: camera 'c': background mean must be \(H, W, 3\) float32"):
        load_background(wrong)


def test_model_checks_its_arrays():
    with pytest.raises(BackgroundError, match="sigma .* and mean .* differ in shape"):
        BackgroundModel("c", np.zeros((2, 2, 3), np.float32), np.zeros((2, 3, 3), np.float32), 30)
