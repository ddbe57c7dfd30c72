"""Importers on files their own tools wrote (fixtures/rigs, made as its README says): each gives back the studio it was
made from, Pose2Sim's projects as Pose2Sim projects and puts the cameras where its Qualisys reference does; OpenCV
per-camera files with every key variant, units and sizes; and every refusal names the file and the key."""

from __future__ import annotations

import json
import logging
import shutil
import tomllib
from pathlib import Path
from xml.etree import ElementTree

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from test_fuzz import FUZZ, mutated, refuses_only

from vhcap.calib import Rig, load_rig, save_rig
from vhcap.calib.importers import (
    ImportError_,
    import_rig,
    load_opencv_camera,
    save_pose2sim,
)

RIGS = Path(__file__).resolve().parents[1] / "fixtures" / "rigs"
STUDIO = json.loads((RIGS / "studio.json").read_text())["cameras"]  # metres, the values every file was made from


def assert_is_the_studio(rig: Rig, *, atol: float = 0.0, rotation_atol: float = 0.0) -> None:
    """``rig``'s cameras are the studio's first ones, in order (names aside: each tool names them its way)."""
    assert len(rig) <= len(STUDIO)
    for camera, truth in zip(rig, STUDIO):
        assert camera.size == tuple(truth["size"]), camera.name
        np.testing.assert_allclose(camera.matrix, truth["matrix"], rtol=0, atol=atol, err_msg=camera.name)
        np.testing.assert_allclose(camera.distortions, truth["distortions"], rtol=0, atol=atol, err_msg=camera.name)
        np.testing.assert_allclose(camera.rotation, truth["rotation"], rtol=0, atol=max(atol, rotation_atol),
                                   err_msg=camera.name)
        # Files in mm come back through a multiplication by 1e-3: a last-bit difference, so 1e-15 m.
        np.testing.assert_allclose(camera.translation, truth["translation"], rtol=0, atol=max(atol, 1e-15),
                                   err_msg=camera.name)


# -- the files of each tool ------------------------------------------------------------------------------------------


def test_aniposelib_file_in_millimetres() -> None:
    rig = import_rig([RIGS / "aniposelib_eleven_mm.toml"], unit="mm")
    assert len(rig) == 11
    assert_is_the_studio(rig)


def test_vhcap_calib_imports_with_the_unit_given(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from vhcap.calib.cli import main

    out = tmp_path / "rig.toml"
    assert main(["--import", str(RIGS / "aniposelib_eleven_mm.toml"), "--unit", "mm", "--out", str(out)]) == 0
    assert "imported 11 cameras" in capsys.readouterr().out
    assert_is_the_studio(load_rig(out), atol=1e-15)
    with pytest.raises(SystemExit) as exited:
        main(["--import", str(RIGS / "aniposelib_eleven_mm.toml"), "--unit", "inch", "--out", str(out)])
    assert exited.value.code == 2 and "--unit: invalid choice: 'inch'" in capsys.readouterr().err


def test_freemocap_file_in_millimetres_with_its_extra_keys(caplog: pytest.LogCaptureFixture) -> None:
    path = RIGS / "freemocap_camera_calibration.toml"
    rig = import_rig([path], unit="mm")
    assert rig.names[0] == "sesh_2024-03-01_10_00_00_calibration_Camera_000_synchronized"
    assert_is_the_studio(rig)
    assert rig.metadata["charuco_square_size"] == 39.0
    # FreeMoCap's world_position is the camera's centre in its millimetres: vhcap's -R^T t must land on it.
    document = tomllib.loads(path.read_text())
    for table, camera in zip(("cam_0", "cam_1", "cam_2"), rig):
        np.testing.assert_allclose(camera.centre_in_world * 1000.0, document[table]["world_position"], atol=1e-9)
    with caplog.at_level(logging.WARNING, logger="vhcap.calib.rig"):
        import_rig([path])  # no unit given, none in the file: read as metres, with a warning that says what to do
    assert "unit='mm'" in caplog.text


def test_opencv_yaml_files_need_the_size_and_take_the_unit() -> None:
    folder = RIGS / "opencv_yaml"  # CameraMatrix / DistortionCoeffs / RotationVector / TranslationVector, in mm
    with pytest.raises(ImportError_) as caught:
        import_rig([folder])
    assert "cam0.yml" in str(caught.value) and "image_width" in str(caught.value) and "--size" in str(caught.value)
    rig = import_rig([folder], size=(1280, 720), unit="mm")
    assert rig.names == ("cam0", "cam1", "cam2")
    assert_is_the_studio(rig)
    files = sorted(folder.glob("*.yml"), reverse=True)  # given out of order: still ordered by number
    assert import_rig(files, size=(1280, 720), unit="mm").names == ("cam0", "cam1", "cam2")


def test_opencv_xml_files_as_the_calibration_sample_writes_them() -> None:
    # image_width / image_height / camera_matrix / distortion_coefficients (5x1), fisheye_model 0, a 3x3 R, a tvec.
    rig = import_rig([RIGS / "opencv_xml"])
    assert rig.names == ("cam0", "cam1", "cam2")
    assert_is_the_studio(rig, rotation_atol=1e-12)  # through the 3x3 matrix and back to Rodrigues


def test_easymocap_files_as_easymocap_writes_them() -> None:
    rig = import_rig([RIGS / "easymocap"])  # CRLF line ends, six decimals, quoted names, H_/W_
    assert rig.names == ("01", "02", "03")
    assert_is_the_studio(rig, atol=5e-7)
    scaled = import_rig([RIGS / "easymocap" / "intri.yml", RIGS / "easymocap" / "extri.yml"], unit="cm")
    np.testing.assert_allclose(scaled[1].translation, rig[1].translation * 0.01, rtol=1e-15)


# -- Pose2Sim's demo, against its Qualisys reference -------------------------------------------------------------------


def qualisys_cameras() -> dict[str, ElementTree.Element]:
    root = ElementTree.parse(RIGS / "pose2sim" / "Calib.qca.txt").getroot()
    return {camera.get("serial"): camera for camera in root.findall("cameras/camera")}


def test_pose2sim_calib_projects_as_pose2sim_does() -> None:
    path = RIGS / "pose2sim" / "Calib.toml"  # Pose2Sim's calib_qca_fun + toml_write on its demo's Calib.qca.txt
    rig = import_rig([path])
    document = tomllib.loads(path.read_text())
    assert rig.names == ("cam01", "cam02", "cam03", "cam04") and rig[0].size == (1088, 1920)
    axis = np.linspace(-1.0, 1.0, 5)
    points_in_world = np.stack(np.meshgrid(axis, axis, np.linspace(0.0, 1.8, 4)), axis=-1).reshape(-1, 3)
    for camera in rig:
        table = document[camera.name]
        in_front = points_in_world[camera.depth(points_in_world) > 0.1]
        assert len(in_front) > 50
        # Pose2Sim's convention: cv2.projectPoints with the file's K, four distortions, Rodrigues R and T, as read.
        expected, _ = cv2.projectPoints(in_front, np.array(table["rotation"]), np.array(table["translation"]),
                                        np.array(table["matrix"]), np.array(table["distortions"]))
        assert np.abs(camera.project(in_front) - expected.reshape(-1, 2)).max() < 0.01


def test_pose2sim_calib_puts_the_cameras_where_qualisys_does() -> None:
    rig = import_rig([RIGS / "pose2sim" / "Calib.toml"])
    reference = qualisys_cameras()
    for camera in rig:
        qualisys = reference[camera.name]
        transform, intrinsic = qualisys.find("transform"), qualisys.find("intrinsic")
        # The .qca gives the camera's position in the world in mm; Pose2Sim's conversion moves the frame, not the
        # camera, so vhcap's centre -R^T t must be that position.
        position_m = np.array([float(transform.get(axis)) for axis in "xyz"]) / 1000.0
        np.testing.assert_allclose(camera.centre_in_world, position_m, atol=1e-9)
        # Qualisys stores focal lengths and principal points in 1/64 pixel (the fov starts at pixel 0 here).
        assert camera.matrix[0, 0] == pytest.approx(float(intrinsic.get("focalLengthU")) / 64, rel=1e-12)
        assert camera.matrix[1, 2] == pytest.approx(float(intrinsic.get("centerPointV")) / 64, rel=1e-12)


def test_pose2sim_export_escapes_names_and_reads_back(tmp_path: Path) -> None:
    cameras = tuple(camera.with_name(name) for camera, name in
                    zip(import_rig([RIGS / "pose2sim" / "Calib.toml"]), ['say "cheese"', "back\\slash", "tab\there"]))
    rig = Rig(cameras=cameras)
    path = save_pose2sim(rig, tmp_path / "Calib.toml")
    back = import_rig([path])
    assert back.cameras == rig.cameras
    document = tomllib.loads(path.read_text())
    assert document["cam_01"]["size"] == [1088.0, 1920.0] and document["cam_01"]["fisheye"] is False


# -- fisheye -----------------------------------------------------------------------------------------------------------


def test_fisheye_files_are_refused_by_every_importer(tmp_path: Path) -> None:
    no_fisheye = "vhcap has no fisheye lens model; calibrate with a pinhole model (k1 k2 p1 p2 k3)"
    with pytest.raises(ImportError_, match=r"aniposelib_fisheye\.toml: \[cam_0\] fisheye = true: ") as caught:
        import_rig([RIGS / "aniposelib_fisheye.toml"])
    assert no_fisheye in str(caught.value)

    sample = tmp_path / "cam0.xml"  # OpenCV's calibration sample run with fisheye: fisheye_model 1
    sample.write_text((RIGS / "opencv_xml" / "cam0.xml").read_text().replace(
        "<fisheye_model>0</fisheye_model>", "<fisheye_model>1</fisheye_model>"))
    with pytest.raises(ImportError_) as caught:
        import_rig([sample])
    assert str(caught.value) == f"{sample}: fisheye_model = 1.0: {no_fisheye}"

    ros = tmp_path / "wide.yaml"  # ROS camera_info: untagged matrices, distortion_model equidistant (= fisheye)
    ros.write_text(ROS_CAMERA_INFO.replace("plumb_bob", "equidistant"))
    with pytest.raises(ImportError_, match=r"wide\.yaml: distortion_model = 'equidistant': vhcap has no fisheye"):
        import_rig([ros])


ROS_CAMERA_INFO = """\
image_width: 640
image_height: 480
camera_name: left
camera_matrix:
  rows: 3
  cols: 3
  data: [500.0, 0.0, 319.5, 0.0, 501.0, 239.5, 0.0, 0.0, 1.0]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [-0.1, 0.01, 0.001, -0.002, 0.0]
rvec: [0.1, 0.2, 0.3]
tvec: [1.0, 2.0, 3.0]
"""


def test_ros_style_untagged_matrices_are_read(tmp_path: Path) -> None:
    path = tmp_path / "left.yaml"
    path.write_text(ROS_CAMERA_INFO)
    camera = load_opencv_camera(path)
    assert camera.name == "left" and camera.size == (640, 480)
    np.testing.assert_array_equal(camera.matrix, [[500.0, 0.0, 319.5], [0.0, 501.0, 239.5], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(camera.distortions, [-0.1, 0.01, 0.001, -0.002, 0.0])
    np.testing.assert_array_equal(camera.rotation, [0.1, 0.2, 0.3])


# -- OpenCV files: every variant and refusal ---------------------------------------------------------------------------


def write_storage(path: Path, nodes: dict[str, object]) -> Path:
    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in nodes.items():
        storage.write(key, value)
    storage.release()
    return path


def camera_nodes(**changes: object) -> dict[str, object]:
    """The studio's first camera in the keys lab code writes; ``changes`` replace (None removes) keys."""
    truth = STUDIO[0]
    nodes: dict[str, object] = {
        "CameraMatrix": np.array(truth["matrix"]),
        "DistortionCoeffs": np.array(truth["distortions"]).reshape(1, 5),
        "RotationVector": np.array(truth["rotation"]).reshape(3, 1),
        "TranslationVector": np.array(truth["translation"]).reshape(3, 1),
        "image_width": 1280,
        "image_height": 720,
    }
    nodes.update(changes)
    return {key: value for key, value in nodes.items() if value is not None}


def test_opencv_variants_give_the_same_camera(tmp_path: Path) -> None:
    truth = STUDIO[0]
    rotation = np.array(truth["rotation"]).reshape(3, 1)
    variants = {
        "plain": camera_nodes(),
        "snake": camera_nodes(CameraMatrix=None, camera_matrix=np.array(truth["matrix"]), RotationVector=None,
                              rvec=rotation, TranslationVector=None, tvec=np.array(truth["translation"])),
        "matrix and vector agree": camera_nodes(R=cv2.Rodrigues(rotation)[0]),
        "image size pair": camera_nodes(image_width=None, image_height=None, ImageSize=np.array([[1280, 720]])),
        "eight coefficients": camera_nodes(DistortionCoeffs=np.array(truth["distortions"] + [0.0, 0.0, 0.0])),
        "four coefficients": camera_nodes(DistortionCoeffs=np.array(truth["distortions"][:4])),
        "unit in the file": camera_nodes(units="mm", TranslationVector=np.array(truth["translation"]) * 1000.0),
    }
    for name, nodes in variants.items():
        camera = load_opencv_camera(write_storage(tmp_path / f"cam0_{name.replace(' ', '_')}.yml", nodes))
        assert camera.size == (1280, 720), name
        np.testing.assert_array_equal(camera.matrix, truth["matrix"], err_msg=name)
        np.testing.assert_array_equal(camera.rotation, truth["rotation"], err_msg=name)
        np.testing.assert_allclose(camera.translation, truth["translation"], rtol=0, atol=1e-15, err_msg=name)
        expected_distortions = truth["distortions"][:4] + [0.0] if name == "four coefficients" else truth["distortions"]
        np.testing.assert_array_equal(camera.distortions, expected_distortions, err_msg=name)


BAD_OPENCV = {
    # case: (changes to camera_nodes, substrings the message must hold beside the file's name)
    "no rotation": ({"RotationVector": None}, ["RotationVector: missing", "extrinsic_parameters"]),
    "no translation": ({"TranslationVector": None}, ["TranslationVector: missing", "tvec"]),
    "no matrix": ({"CameraMatrix": None}, ["CameraMatrix: missing", "camera_matrix"]),
    "no distortions": ({"DistortionCoeffs": None}, ["DistortionCoeffs: missing"]),
    "not a rotation": ({"RotationVector": None, "R": np.diag([1.0, 1.0, -1.0])}, ["R: not a rotation matrix"]),
    "rotations disagree": ({"R": np.eye(3)}, ["RotationVector, R", "differ by"]),
    "rational terms": ({"DistortionCoeffs": np.array([-0.1, 0.01, 0, 0, 0, 0.2, 0, 0])},
                       ["DistortionCoeffs", "beyond k3"]),
    "three coefficients": ({"DistortionCoeffs": np.array([-0.1, 0.01, 0.0])}, ["DistortionCoeffs", "got shape (3,)"]),
    "2x2 matrix": ({"CameraMatrix": np.eye(2)}, ["CameraMatrix", "expected 9 numbers"]),
    "negative focal length": ({"CameraMatrix": np.diag([-500.0, 500.0, 1.0])}, ["matrix", "fx > 0"]),
    "fractional width": ({"image_width": 1280.5}, ["image_width, image_height", "whole numbers"]),
    "unknown unit": ({"units": "furlong"}, ["units", "'furlong'", "mm"]),
    "string translation": ({"TranslationVector": "far"}, ["TranslationVector", "far"]),
}


@pytest.mark.parametrize("case", sorted(BAD_OPENCV))
def test_bad_opencv_files_name_the_file_and_the_key(tmp_path: Path, case: str) -> None:
    changes, expected = BAD_OPENCV[case]
    path = write_storage(tmp_path / "cam7.yml", camera_nodes(**changes))
    with pytest.raises(ImportError_) as caught:
        import_rig([path])
    for part in [str(path), *expected]:
        assert part in str(caught.value), f"{part!r} not in {caught.value}"


def test_what_import_rig_cannot_tell_apart(tmp_path: Path) -> None:
    garbage = tmp_path / "cam1.yml"
    garbage.write_text("this: [is not\n")
    with pytest.raises(ImportError_, match=r"cam1\.yml: (not an OpenCV|OpenCV cannot)"):
        import_rig([garbage])
    shutil.copy(RIGS / "opencv_xml" / "cam0.xml", tmp_path / "cam0.xml")
    shutil.copy(RIGS / "opencv_yaml" / "cam0.yml", tmp_path / "cam0.yml")
    with pytest.raises(ImportError_, match=r"two files for camera 'cam0'"):
        import_rig([tmp_path / "cam0.xml", tmp_path / "cam0.yml"], size=(1280, 720))
    with pytest.raises(ImportError_, match="intri.yml and extri.yml go together"):
        import_rig([RIGS / "easymocap" / "intri.yml"])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImportError_, match=r"empty: neither EasyMocap's intri.yml and extri.yml nor OpenCV camera"):
        import_rig([tmp_path / "empty"])
    with pytest.raises(ImportError_, match=r"unit='inch': unknown unit"):
        import_rig([RIGS / "opencv_xml"], unit="inch")


def test_cameras_of_many_files_are_ordered_by_number(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    for number in (10, 2, 1):
        write_storage(tmp_path / f"cam{number}.yml", camera_nodes())
    with caplog.at_level(logging.INFO, logger="vhcap.calib.importers"):
        rig = import_rig([tmp_path])
    assert rig.names == ("cam1", "cam2", "cam10")
    assert "cameras ordered by the number in their file names: cam1.yml, cam2.yml, cam10.yml" in caplog.text


def test_an_imported_rig_saved_by_vhcap_reads_back_the_same(tmp_path: Path) -> None:
    rig = import_rig([RIGS / "opencv_yaml"], size=(1280, 720), unit="mm")
    save_rig(rig, tmp_path / "rig.toml")
    assert load_rig(tmp_path / "rig.toml").cameras == rig.cameras


# -- fuzzing (the property and the mutations of tests/test_fuzz.py) ----------------------------------------------------

@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("importers-fuzz")


OPENCV_SEEDS = [(RIGS / "opencv_yaml" / "cam0.yml").read_bytes(), (RIGS / "opencv_xml" / "cam0.xml").read_bytes()]


@FUZZ
@given(st.data())
def test_opencv_importer_refuses_mutated_files(scratch: Path, data: st.DataObject) -> None:
    seed = data.draw(st.sampled_from([0, 1]))
    path = scratch / ("cam0.yml", "cam0.xml")[seed]
    path.write_bytes(data.draw(mutated(OPENCV_SEEDS[seed], max_ops=4)))
    refuses_only(ImportError_, import_rig, [path], size=(1280, 720))


@FUZZ
@given(st.data())
def test_easymocap_importer_refuses_mutated_files(scratch: Path, data: st.DataObject) -> None:
    which = data.draw(st.sampled_from(["intri.yml", "extri.yml"]))
    for name in ("intri.yml", "extri.yml"):
        seed = (RIGS / "easymocap" / name).read_bytes()
        (scratch / name).write_bytes(data.draw(mutated(seed, max_ops=4)) if name == which else seed)
    refuses_only(ImportError_, import_rig, [scratch])
