"""``vhcap process``: a take folder's videos to recording.npz and the fit, without the truth; its refusals; and
``vhcap eval``'s user rows, which score the same function."""

from __future__ import annotations

import json
import math
import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from vhcap import JOINT_NAMES
from vhcap.fitter.body import read_body
from vhcap.fitter.run import read_joints
from vhcap.formats.grid import floor_box
from vhcap.formats.recording import read_recording
from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.tools import cli as vhcap_cli
from vhcap.tools.score_fit import USER_ROWS, score_user, user_path

#: Issue 17's target for the user's path at 320x240 / 64^3. The wave take below measured 2.88 cm when written (2.51
#: with the init pose's length given: the tracked feet jitter by up to 10 cm in the init pose, so the fitter detects
#: only its first 3 of 15 frames); the target leaves 0.6 cm for changes in the stages that keep within it.
MPJPE_BOUND_CM = 3.5


def _copy_without_truth(take: Path, where: Path) -> Path:
    """The take folder as a user has it after recording: rig, videos and backgrounds, no truth.npz."""
    shutil.copytree(take, where, ignore=shutil.ignore_patterns("truth.npz"))
    assert not (where / "truth.npz").exists()
    return where


@pytest.fixture(scope="module")
def wave_take(take_factory) -> Take:
    """320x240, 30 fps, 15 init-pose frames and 36 of waving (the feature tests' take, cached)."""
    return Take(take_factory(motion="wave", frames=36, init_seconds=0.5))


@pytest.fixture(scope="module")
def processed(wave_take, tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("process")
    videos = _copy_without_truth(wave_take.root, root / "take")
    out = root / "out"
    assert vhcap_cli.main(["process", str(videos), "--out", str(out)]) == 0
    return videos, out


def _bvh_frames(path: Path) -> tuple[int, float]:
    text = path.read_text()
    frames = re.search(r"^Frames:\s*(\d+)", text, re.MULTILINE)
    frame_time = re.search(r"^Frame Time:\s*([0-9.eE+-]+)", text, re.MULTILINE)
    assert frames and frame_time, f"{path} has no Frames / Frame Time lines"
    return int(frames.group(1)), float(frame_time.group(1))


def test_process_writes_the_recording_and_the_fit_without_truth(processed, wave_take):
    _videos, out = processed
    for name in ("recording.npz", "body.toml", "joints.npz", "pose.bvh", "fit.rrd"):
        assert (out / name).is_file(), name
    assert not list(out.glob("*.journal")) and not list(out.glob(".recording-*"))  # no scratch left behind
    truth = wave_take.truth
    rec = read_recording(out / "recording.npz")
    assert rec.n_frames == truth.n_frames
    np.testing.assert_array_equal(rec["frame_index"], np.arange(truth.n_frames))
    np.testing.assert_allclose(rec["trigger_time"], np.arange(truth.n_frames) / truth.fps)
    assert rec.settings["camera_fps"] == pytest.approx(truth.fps)
    assert "videos" in rec.settings["camera_fps_source"]
    assert "init_frames" not in rec.settings  # not known without the truth: the fitter detects it
    # The server's grid for the rig: 64^3 over floor_box.
    lo, hi = floor_box(wave_take.rig)
    assert rec.grid.shape == (64, 64, 64)
    np.testing.assert_allclose(rec.grid.lower, lo)
    np.testing.assert_allclose(rec.grid.upper, hi)
    assert all(rec.hull(f) is not None and rec.hull(f).sum() > 500 for f in (0, rec.n_frames - 1))
    assert np.isfinite(rec["features3d"]).all(axis=-1).mean() > 0.95
    assert np.isfinite(rec["features2d"][:, :2]).all(axis=-1).mean() > 0.9  # the front views' 2D tracks
    frames, frame_time = _bvh_frames(out / "pose.bvh")
    assert frames == truth.n_frames
    assert frame_time == pytest.approx(1.0 / truth.fps, rel=1e-6)  # the videos' 30 fps, not a trigger rate
    # The body measured from the init pose of the tracked features and hulls (0.4 cm off the thigh when written).
    body = read_body(out / "body.toml")
    shape = json.loads(str(truth["body_shape"]))
    assert abs(body.thigh - shape["thigh"]) < 0.03 and abs(body.shin - shape["shin"]) < 0.03


def test_process_fits_within_the_bound_against_the_truth(processed, wave_take):
    _, out = processed
    truth = wave_take.truth
    joints = read_joints(out / "joints.npz")
    start = truth.init_frames
    err = np.linalg.norm(joints["joints"][start:] - truth.joints[start:], axis=-1)
    valid = joints["valid"][start:]
    assert valid.mean() > 0.95
    mpjpe_cm = float(err[valid].mean() * 100)
    assert mpjpe_cm < MPJPE_BOUND_CM


def test_eval_user_rows_score_what_process_writes(processed, wave_take):
    """One implementation: vhcap eval's user path gives the very joints vhcap process wrote."""
    _, out = processed
    run = user_path(wave_take)
    assert not isinstance(run, Exception), run
    np.testing.assert_array_equal(run.fit.joints, read_joints(out / "joints.npz")["joints"])
    rows = {r.name: r for r in score_user(wave_take, run)}
    assert tuple(rows) == USER_ROWS
    assert all(math.isfinite(r.value) for r in rows.values())
    truth = wave_take.truth
    start = truth.init_frames
    err = np.linalg.norm(run.fit.joints[start:] - truth.joints[start:], axis=-1)
    valid = run.fit.valid[start:]
    assert rows["user_mpjpe_cm"].value == pytest.approx(err[valid].mean() * 100)
    assert rows["user_pck5"].value == pytest.approx(((err < 0.05) & valid).mean())
    elbow = JOINT_NAMES.index("l_elbow")
    assert rows["user_joint_err_cm_l_elbow"].value == pytest.approx(np.median(err[valid[:, elbow], elbow]) * 100)
    assert 0 < rows["user_pa_mpjpe_cm"].value < 2 * MPJPE_BOUND_CM
    assert rows["user_fps"].value > 0


def test_process_frames_and_fps_flags(processed, tmp_path):
    videos, _ = processed
    out = tmp_path / "quick"
    assert vhcap_cli.main(["process", str(videos), "--out", str(out), "--frames", "20", "--fps", "25",
                           "--no-rrd"]) == 0
    assert read_recording(out / "recording.npz").n_frames == 20
    assert read_joints(out / "joints.npz")["joints"].shape == (20, len(JOINT_NAMES), 3)
    assert _bvh_frames(out / "pose.bvh") == (20, pytest.approx(0.04))
    assert read_recording(out / "recording.npz").settings["camera_fps_source"] == "given (--fps)"
    assert not (out / "fit.rrd").exists()


def test_process_fps_reaches_the_tracker(processed, tmp_path):
    """--fps is the cameras' rate for every stage: the tracker's motion filter too, not only the fit's."""
    from vhcap.stages.features import track_take  # the real tracker, wrapped to see what it is given
    from vhcap.tools.process import process_take

    videos, _ = processed
    given = {}

    def tracker(*args, **kwargs):
        given.update(kwargs)
        return track_take(*args, **kwargs)

    process_take(Take(videos), tmp_path / "out", fps=25.0, n_frames=12, rerun=False, track=tracker)
    assert given["fps"] == 25.0


def test_process_help_says_what_it_does_and_the_layout(capsys):
    with pytest.raises(SystemExit) as exc:
        vhcap_cli.main(["process", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for words in ("rig.toml", "videos/<camera>", "background/<camera>", "truth.npz", "recording.npz", "pose.bvh",
                  "joints.npz", "body.toml", "--frames", "--resolution", "--fps"):
        assert words in text, words


def test_process_hull_flags_choose_the_shadow_test():
    from vhcap.tools.cli import _process_shadow_params, build_parser

    def params(*flags):
        return _process_shadow_params(build_parser().parse_args(["process", "take", *flags]))

    assert params() is None
    assert params("--hull-look").hull_refine and not params("--hull-look").hull_trim
    assert params("--hull-trim").hull_trim and not params("--hull-trim").hull_refine
    both = params("--hull-look", "--hull-trim")
    assert both.hull_refine and both.hull_trim


def _rewrite_shorter(video: Path, drop: int) -> None:
    frames = read_video(video)
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (frames.shape[2], frames.shape[1]))
    for frame in frames[:-drop]:
        writer.write(frame)
    writer.release()


def _break(take: Path, how: str) -> str:
    """Break a copy of a take folder one way; the words the refusal must hold."""
    if how == "missing video":
        (take / "videos" / "cam_2.avi").unlink()
        return "videos/cam_2.avi"
    if how == "missing background":
        (take / "background" / "cam_3.avi").unlink()
        return "background/cam_3.avi"
    if how == "no rig":
        (take / "rig.toml").unlink()
        return "no rig.toml"
    if how == "malformed rig":
        (take / "rig.toml").write_text("[cam_0]\nname = 'cam_0'\nsize = [160, 120\n")
        return "rig.toml"
    if how == "bad matrix":
        text = (take / "rig.toml").read_text()
        # the first camera's matrix, whether written on one line or one number per line
        bad = re.sub(r"^matrix = (\[\[.*?\]\]$|\[\n.*?^\]$)", "matrix = [[1.0, 2.0], [3.0]]", text, count=1,
                     flags=re.MULTILINE | re.DOTALL)
        assert bad != text
        (take / "rig.toml").write_text(bad)
        return "matrix"
    if how == "different lengths":
        _rewrite_shorter(take / "videos" / "cam_1.avi", 3)
        return "different lengths (cam_0.avi 16, cam_1.avi 13"
    if how == "not a video":
        (take / "videos" / "cam_0.avi").write_bytes(b"not a video at all")
        return "cam_0.avi"
    raise AssertionError(how)


@pytest.mark.parametrize("how", ["missing video", "missing background", "no rig", "malformed rig", "bad matrix",
                                 "different lengths", "not a video"])
def test_process_refuses_bad_input_naming_it(how, tiny_take, tmp_path, capsys):
    take = _copy_without_truth(tiny_take, tmp_path / "take")
    words = _break(take, how)
    assert vhcap_cli.main(["process", str(take), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and words in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()  # refused before any work


def test_process_refuses_no_folder_and_bad_flags(tiny_take, tmp_path, capsys):
    assert vhcap_cli.main(["process", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")]) == 2
    assert "nowhere: no such folder" in capsys.readouterr().err
    for flag, value, words in (("--fps", "0", "--fps must be"), ("--frames", "0", "--frames must be"),
                               ("--resolution", "2", "--resolution must be")):
        assert vhcap_cli.main(["process", str(tiny_take), "--out", str(tmp_path / "out"), flag, value]) == 2
        assert words in capsys.readouterr().err
