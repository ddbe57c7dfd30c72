"""vhcap-calib on real images: two phone cameras of Pose2Sim's demo (fixtures/pose2sim_demo, BSD-3, downscaled by 1/2),
held against the demo's Qualisys reference calibration."""

from __future__ import annotations

import contextlib
import io
import json
import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import pytest

from vhcap.calib import load_rig
from vhcap.calib.board import Board, detect
from vhcap.calib.cli import main

DEMO = Path(__file__).resolve().parents[1] / "fixtures" / "pose2sim_demo"
BOARD = Board("checkerboard", (4, 7), 0.06)
#: The fixture's images are the demo's at half size (cv2.INTER_AREA): pixel centre u becomes u / 2 - 1/4.
SCALE = 0.5


def _qualisys_lenses() -> dict[str, tuple[float, float, float, float]]:
    """(fx, fy, cx, cy) per camera of Calib.qca.txt, in the fixture's half-size pixels (Qualisys keeps 1/64 px)."""
    lenses = {}
    for camera in ET.parse(DEMO / "Calib.qca.txt").getroot().findall("cameras/camera"):
        intrinsic, fov = camera.find("intrinsic"), camera.find("fov_video")
        fx, fy = (float(intrinsic.get(k)) / 64 * SCALE for k in ("focalLengthU", "focalLengthV"))
        cx = (float(intrinsic.get("centerPointU")) / 64 - float(fov.get("left"))) * SCALE - 0.25
        cy = (float(intrinsic.get("centerPointV")) / 64 - float(fov.get("top"))) * SCALE - 0.25
        lenses[camera.get("serial")] = (fx, fy, cx, cy)
    return lenses


def _images() -> list[Path]:
    return sorted((DEMO / "intrinsics").glob("int_cam*_img/*.jpg"))


def test_the_fixture_is_there():
    assert len(_images()) == 14, "fixtures/pose2sim_demo should hold cam01's and cam02's 7 images each"


def test_boards_are_found_at_least_as_often_as_by_opencv_at_its_most_permissive():
    ours = opencv = 0
    for path in _images():
        grey = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        found, _ = cv2.findChessboardCornersSB(grey, BOARD.corners, flags=cv2.CALIB_CB_EXHAUSTIVE)
        opencv += bool(found)
        detection = detect(grey, BOARD, thorough=True)
        ours += detection is not None
        if found:
            assert detection is not None, f"{path.name}: OpenCV finds the board, vhcap does not"
    # cam02_06 shows the board edge-on; every other image holds the whole board.
    assert ours == 13 and ours >= opencv


@pytest.fixture(scope="module")
def lenses(tmp_path_factory) -> tuple[Path, str]:
    """The demo's two cameras calibrated by ``vhcap-calib --intrinsics`` alone (once: it takes seconds)."""
    out = tmp_path_factory.mktemp("demo") / "lenses.toml"
    stdout = io.StringIO()
    with contextlib.redirect_stdout(stdout):
        code = main(["--intrinsics", str(DEMO / "intrinsics"), "--corners", "4x7", "--square", "0.06", "--out",
                     str(out)])
    assert code == 0
    return out, stdout.getvalue()


def test_lenses_of_real_phone_cameras_match_the_qualisys_reference(lenses):
    out, _ = lenses
    rig = load_rig(out)
    assert rig.names == ("cam01", "cam02")  # from the folders int_cam01_img, int_cam02_img
    assert rig.metadata["extrinsics"] == "missing"
    report = json.loads((out.with_name("lenses_report") / "report.json").read_text())
    reference = _qualisys_lenses()
    for camera, reported in zip(rig.cameras, report["cameras"]):
        fx, fy, cx, cy = reference[camera.name]
        # The target: focal within 1 % of Qualisys on every camera (measured: -0.43 %, -0.09 %).
        assert abs(camera.matrix[0, 0] / fx - 1) < 0.01, camera.name
        assert abs(camera.matrix[1, 1] / fy - 1) < 0.01, camera.name
        # Seven views of a small board pin the principal point down only to tens of pixels (Qualisys differs from
        # OpenCV by 15-30 px at full size here): within 5 % of the image, not a wrong image size or a swapped axis.
        assert abs(camera.matrix[0, 2] - cx) < 0.05 * camera.size[0], camera.name
        assert abs(camera.matrix[1, 2] - cy) < 0.05 * camera.size[1], camera.name
        assert reported["name"] == camera.name and reported["intrinsics_rms_px"] < 0.5
        assert reported["cx_px"] == camera.matrix[0, 2] and set(reported["distortions"]) == {"k1", "k2", "p1", "p2",
                                                                                             "k3"}
    images = {image["image"]: image for camera in report["cameras"] for image in camera["images"]}
    assert len(images) == 14
    assert images["cam02_06_int.jpg"] == {"image": "cam02_06_int.jpg", "used": False, "why_not": "board not found"}
    assert sum(image["used"] for image in images.values()) == 13


def test_a_rig_of_lenses_only_says_what_is_missing_and_which_images_were_not_used(lenses):
    _, stdout = lenses
    assert "extrinsics are missing" in stdout and "--lenses" in stdout
    assert "cam02: 6 of 7 images used; cam02_06_int.jpg: board not found" in stdout
    assert "cam01_fx_px" in stdout  # the lens table


def test_loose_images_are_refused_for_intrinsics(tmp_path, capsys):
    for path in _images()[:3]:
        (tmp_path / path.name).write_bytes(path.read_bytes())
    code = main(["--intrinsics", str(tmp_path), "--corners", "4x7", "--square", "0.06", "--out",
                 str(tmp_path / "rig.toml")])
    assert code != 0
    assert "put each camera's images in a folder of its own" in capsys.readouterr().err


@pytest.mark.parametrize("stem, name", [("int_cam01_img", "cam01"), ("cam01_ext", "cam01"), ("cam_0", "cam_0"),
                                        ("ext_cam03_img", "cam03"), ("floor", "floor"), ("Cam-2_Intrinsics", "Cam-2")])
def test_camera_names_drop_role_words(stem, name):
    from vhcap.calib.calibrate import camera_name

    assert camera_name(stem) == name


def test_cameras_with_different_numbers_of_images_calibrate_alone(tmp_path, capsys):
    """Intrinsics recordings are one camera's each: unlike floor recordings, they need not be of one length."""
    for camera, n in (("int_cam01_img", 3), ("int_cam02_img", 4)):
        (tmp_path / camera).mkdir()
        for path in sorted((DEMO / "intrinsics" / camera).glob("*.jpg"))[:n]:
            (tmp_path / camera / path.name).write_bytes(path.read_bytes())
    out = tmp_path / "lenses.toml"
    code = main(["--intrinsics", str(tmp_path), "--corners", "4x7", "--square", "0.06", "--min-frames", "3",
                 "--max-frames", "3", "--out", str(out), "--no-report", "--json"])
    assert code == 0, capsys.readouterr().err
    assert load_rig(out).names == ("cam01", "cam02")
