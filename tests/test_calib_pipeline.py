"""vhcap-calib end to end on synthetic calibration takes: the accuracy figures, chaining, and every bad input.

One 320x240 take is rendered per session (the issue's accuracy targets are checked on it); the bad-input takes are
made from it by copying, trimming or replacing recordings, so that each fails before any slow work where it can.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from vhcap.calib import load_rig
from vhcap.calib.cli import main
from vhcap.synth.calibration import CalibrationTakeSettings, make_calibration_take

SETTINGS = CalibrationTakeSettings(size=(320, 240), intrinsic_frames=20, floor_frames=3, seed=11)


@pytest.fixture(scope="session")
def calib_take(tmp_path_factory) -> Path:
    return make_calibration_take(tmp_path_factory.mktemp("calib") / "take", SETTINGS)


def _run(capsys, *argv) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _copy_take(take: Path, to: Path, cameras: list[str] | None = None) -> Path:
    to.mkdir(parents=True)
    shutil.copy(take / "boards.toml", to / "boards.toml")
    shutil.copy(take / "true_rig.toml", to / "true_rig.toml")
    for kind in ("intrinsics", "floor"):
        (to / kind).mkdir()
        for video in sorted((take / kind).glob("*.avi")):
            if cameras is None or video.stem in cameras:
                shutil.copy(video, to / kind / video.name)
    return to


def _frames(video: Path) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(video))
    frames = []
    while True:
        ok, frame = capture.read()
        if not ok:
            break
        frames.append(frame)
    capture.release()
    return frames


def _image_folder(folder: Path, frames: list[np.ndarray]) -> Path:
    folder.mkdir(parents=True)
    for k, frame in enumerate(frames):
        cv2.imwrite(str(folder / f"{k:04d}.png"), frame)
    return folder


def _room_frames(take: Path, camera: str, n: int) -> list[np.ndarray]:
    """Frames of the empty studio (no board) as ``camera`` sees it, with sensor noise."""
    from vhcap.synth.calibration import BoardView
    from vhcap.synth.render import Light
    from vhcap.synth.studio import sensor_image

    rig = load_rig(take / "true_rig.toml")
    view = BoardView.of(rig[camera], Light(), 1)
    rng = np.random.default_rng(0)
    return [sensor_image(view.room, 1.0, 1.0, rng) for _ in range(n)]


# -- the figures ---------------------------------------------------------------------------------------------------


def test_accuracy_at_320x240(calib_take, tmp_path, capsys):
    out = tmp_path / "rig.toml"
    code, stdout, stderr = _run(capsys, calib_take, "--out", out, "--against", calib_take / "true_rig.toml", "--json")
    assert code == 0, stderr
    rows = {row["name"]: row["value"] for row in json.loads(stdout)}
    # The targets (worst camera each).
    assert rows["calib_focal_err_pct"] < 0.5
    assert rows["calib_principal_err_px"] < 2.0
    assert rows["calib_center_err_cm"] < 1.0
    assert rows["calib_rotation_err_deg"] < 0.2
    assert rows["calib_reproj_rms_px"] < 0.3
    rig = load_rig(out)
    assert rig.names == ("cam_0", "cam_1", "cam_2", "cam_3")
    for camera in rig.cameras:
        assert camera.centre_in_world[2] > 1.0  # above the floor, z up
    report = out.with_name("rig_report")
    for name in rig.names:
        picture = cv2.imread(str(report / f"{name}.png"))
        assert picture is not None and picture.shape[:2] == (480, 640)
    assert (report / "rig.rrd").stat().st_size > 1000
    document = json.loads((report / "report.json").read_text())
    assert [c["name"] for c in document["cameras"]] == list(rig.names)
    assert all(c["intrinsic_frames_used"] >= 15 for c in document["cameras"])


def test_chaining_places_a_camera_that_misses_the_reference_board(tmp_path, capsys):
    settings = CalibrationTakeSettings(size=(320, 240), n_cameras=3, intrinsic_frames=12, floor_frames=2, seed=5,
                                       chain=True)
    take = make_calibration_take(tmp_path / "chain", settings)
    truth = json.loads((take / "truth.json").read_text())
    assert 0 not in truth["floor_frames_shown"]["cam_2"]  # the last camera does not see the reference board
    code, stdout, stderr = _run(capsys, take, "--out", tmp_path / "rig.toml", "--against", take / "true_rig.toml",
                                "--json", "--no-report")
    assert code == 0, stderr
    rows = {row["name"]: row["value"] for row in json.loads(stdout)}
    assert "chained through floor frame" in next(r["note"] for r in json.loads(stdout)
                                                 if r["name"] == "cam_2_floor_rms_px")
    # Fewer frames and a chained pose: looser than the targets, but a wrong chain would be metres off.
    assert rows["calib_center_err_cm_cam_2"] < 3.0
    assert rows["calib_rotation_err_deg_cam_2"] < 0.5


# -- bad input: clear messages, and never a rig ---------------------------------------------------------------------


def _fails(capsys, take: Path, out: Path, *extra) -> str:
    code, _, stderr = _run(capsys, take, "--out", out, "--no-report", *extra)
    assert code != 0
    assert not out.exists(), "a failed calibration must not write a rig"
    assert "no rig was written" in stderr
    return stderr


def test_board_not_found_names_camera_and_frames(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_1"])
    (take / "intrinsics" / "cam_0.avi").unlink()
    _image_folder(take / "intrinsics" / "cam_0", _room_frames(calib_take, "cam_0", 3))
    stderr = _fails(capsys, take, tmp_path / "rig.toml")
    assert "camera 'cam_0'" in stderr and "found in 0 of 3 frames" in stderr
    assert "inner corners" in stderr  # says what to check


def test_too_few_usable_frames(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_1"])
    video = take / "intrinsics" / "cam_0.avi"
    frames = _frames(video)[:4]
    video.unlink()
    _image_folder(take / "intrinsics" / "cam_0", frames)
    stderr = _fails(capsys, take, tmp_path / "rig.toml")
    assert "camera 'cam_0'" in stderr and "found in 4 of 4 frames" in stderr and "at least 6" in stderr


def test_wrong_board_options_say_so(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_1"])
    video = take / "intrinsics" / "cam_0.avi"
    frames = _frames(video)[:3]
    video.unlink()
    _image_folder(take / "intrinsics" / "cam_0", frames)
    stderr = _fails(capsys, take, tmp_path / "rig.toml", "--corners", "8x6")
    assert "checkerboard 8x6 inner corners" in stderr and "found in 0 of 3" in stderr


def test_camera_that_never_sees_the_floor_board(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_3"])
    (take / "floor" / "cam_3.avi").unlink()
    _image_folder(take / "floor" / "cam_3", _room_frames(calib_take, "cam_3", SETTINGS.floor_frames))
    stderr = _fails(capsys, take, tmp_path / "rig.toml")
    assert "floor board was never found by cam_3 (3 frames tried)" in stderr


def test_inconsistent_image_sizes(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_1"])
    video = take / "floor" / "cam_1.avi"
    frames = [cv2.resize(f, (160, 120)) for f in _frames(video)]
    video.unlink()
    _image_folder(take / "floor" / "cam_1", frames)
    stderr = _fails(capsys, take, tmp_path / "rig.toml")
    assert "camera 'cam_1': inconsistent image sizes" in stderr and "320x240" in stderr and "160x120" in stderr


def test_inconsistent_sizes_within_one_camera(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_1"])
    video = take / "floor" / "cam_1.avi"
    frames = _frames(video)
    frames[1] = cv2.resize(frames[1], (160, 120))
    video.unlink()
    folder = _image_folder(take / "floor" / "cam_1", frames)
    stderr = _fails(capsys, take, tmp_path / "rig.toml")
    assert str(folder) in stderr and "inconsistent image sizes within one camera" in stderr


def test_floor_videos_of_different_lengths(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_1"])
    video = take / "floor" / "cam_1.avi"
    frames = _frames(video)[:-1]
    video.unlink()
    _image_folder(take / "floor" / "cam_1", frames)
    stderr = _fails(capsys, take, tmp_path / "rig.toml")
    assert "different lengths (cam_0: 3, cam_1: 2 frames)" in stderr


def test_cameras_missing_from_one_set(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_1"])
    (take / "floor" / "cam_1.avi").rename(take / "floor" / "cam_9.avi")
    stderr = _fails(capsys, take, tmp_path / "rig.toml")
    assert "['cam_1'] have intrinsics recordings but no floor recording" in stderr
    assert "['cam_9'] have floor recordings but no intrinsics recording" in stderr


def test_symmetric_floor_board_refused(calib_take, tmp_path, capsys):
    stderr = _fails(capsys, calib_take, tmp_path / "rig.toml", "--floor-corners", "7x5")
    assert "looks the same turned half a turn" in stderr


def test_failed_calibration_leaves_an_existing_rig_alone(calib_take, tmp_path, capsys):
    take = _copy_take(calib_take, tmp_path / "t", ["cam_0", "cam_1"])
    (take / "floor" / "cam_1.avi").unlink()
    out = tmp_path / "rig.toml"
    out.write_text("old rig\n")
    code, _, stderr = _run(capsys, take, "--out", out, "--no-report")
    assert code != 0 and "no floor recording" in stderr
    assert out.read_text() == "old rig\n"
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".rig.toml")] == []  # no temporary left


def test_import_cli_round_trip(calib_take, tmp_path, capsys):
    truth = calib_take / "true_rig.toml"
    code, _, stderr = _run(capsys, "--import", truth, "--out", tmp_path / "a.toml", "--export-easymocap",
                           tmp_path / "em", "--export-pose2sim", tmp_path / "Calib.toml")
    assert code == 0, stderr
    code, stdout, stderr = _run(capsys, "--import", tmp_path / "em" / "intri.yml", tmp_path / "em" / "extri.yml",
                                "--out", tmp_path / "b.toml", "--against", truth, "--json")
    assert code == 0, stderr
    rows = {row["name"]: row["value"] for row in json.loads(stdout)}
    assert rows["calib_center_err_cm"] == pytest.approx(0.0, abs=1e-9)
    assert load_rig(tmp_path / "b.toml").cameras == load_rig(truth).cameras


# -- in steps: lenses first, then the floor (one still per camera) --------------------------------------------------


def test_lenses_alone_then_one_floor_still_per_camera_place_the_cameras(calib_take, tmp_path, capsys):
    lenses = tmp_path / "lenses.toml"
    code, stdout, stderr = _run(capsys, "--intrinsics", calib_take / "intrinsics", "--boards",
                                calib_take / "boards.toml", "--out", lenses, "--no-report")
    assert code == 0, stderr
    assert "extrinsics are missing" in stdout
    assert load_rig(lenses).metadata["extrinsics"] == "missing"
    stills = tmp_path / "extrinsics"
    stills.mkdir()
    for video in sorted((calib_take / "floor").glob("*.avi")):
        cv2.imwrite(str(stills / f"{video.stem}_ext.png"), _frames(video)[0])  # Pose2Sim's naming: cam_0_ext.png
    out = tmp_path / "rig.toml"
    code, stdout, stderr = _run(capsys, "--lenses", lenses, "--floor", stills, "--boards", calib_take / "boards.toml",
                                "--out", out, "--against", calib_take / "true_rig.toml", "--json", "--no-report")
    assert code == 0, stderr
    rows = {row["name"]: row["value"] for row in json.loads(stdout)}
    # The lenses are not refined by the floor views here, and their focal error (0.24 % on this take, against 0.16 %
    # after the one-step bundle adjustment) moves each camera along its axis by as much of its 4-5 m distance:
    # measured 1.35 cm (one still) and 1.24 cm (the three floor frames), against 0.93 cm in one step. A camera placed
    # from a wrongly numbered board, or chained wrongly, would be metres off.
    assert rows["calib_center_err_cm"] < 2.0
    assert rows["calib_rotation_err_deg"] < 0.2
    assert rows["calib_focal_err_pct"] < 0.5
    rig = load_rig(out)
    assert "extrinsics" not in rig.metadata
    for name in rig.names:  # the lenses are kept as they were
        np.testing.assert_array_equal(rig[name].matrix, load_rig(lenses)[name].matrix)


def test_floor_without_lenses_and_lenses_without_floor_are_refused(calib_take, tmp_path, capsys):
    code, _, stderr = _run(capsys, "--floor", calib_take / "floor", "--out", tmp_path / "rig.toml")
    assert code != 0 and "give the lenses too" in stderr
    code, _, stderr = _run(capsys, "--lenses", calib_take / "true_rig.toml", "--out", tmp_path / "rig.toml")
    assert code != 0 and "give the floor recordings" in stderr
    assert not (tmp_path / "rig.toml").exists()


@pytest.mark.slow  # 13 s: a 640x480 take is rendered
def test_charuco_boards_end_to_end(tmp_path, capsys):
    from vhcap.calib.board import Board

    # At 320x240 a ChArUco board's markers on the floor are a few pixels and seldom decoded: 640x480, a 5x4 board.
    settings = CalibrationTakeSettings(
        size=(640, 480), n_cameras=2, intrinsic_frames=8, floor_frames=1, seed=7,
        intrinsics_board=Board("charuco", (9, 6), 0.06), floor_board=Board("charuco", (5, 4), 0.3))
    take = make_calibration_take(tmp_path / "charuco", settings)
    code, stdout, stderr = _run(capsys, take, "--out", tmp_path / "rig.toml", "--against", take / "true_rig.toml",
                                "--json", "--no-report")
    assert code == 0, stderr
    rows = {row["name"]: row["value"] for row in json.loads(stdout)}
    # Eight views and one floor frame per camera, ChArUco corners less sharp than a checkerboard's: looser than the
    # checkerboard take's targets, but a wrongly numbered board would be metres and degrees off.
    assert rows["calib_center_err_cm"] < 2.0
    assert rows["calib_rotation_err_deg"] < 0.5
    assert rows["calib_focal_err_pct"] < 1.0
