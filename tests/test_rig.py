"""Rig files: exact write-then-read, the files aniposelib / Pose2Sim / FreeMoCap write, and every bad case."""

from __future__ import annotations

import datetime
import json
import logging
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from vhcap.calib import Camera, Rig, RigError, dumps_rig, load_rig, save_rig
from vhcap.clients import cli as client_cli
from vhcap.server import cli as server_cli

RIGS = Path(__file__).resolve().parents[1] / "fixtures" / "rigs"


def make_rig() -> Rig:
    cameras = tuple(
        Camera.look_at(
            f"cam{number}",
            (1280, 1024),
            fov_deg=55.0 + number * 1.1,
            eye=(3.0 * np.cos(angle), 3.0 * np.sin(angle), 1.7 + 0.1 / 3),
            target=(0.1, 0.2, 1.0 / 3),
            distortions=(-0.1 / 3, 0.02 + 1e-17, 1e-3 / 7, -2e-4 / 3, 1e-5 / 9),
            principal_offset=(0.1 + 0.2, -1.0 / 7),
        )
        for number, angle in enumerate(np.linspace(0.0, 2 * np.pi, 4, endpoint=False) + 0.3)
    )
    return Rig(cameras=cameras, metadata={"adjusted": False, "error": 0.37})


def assert_same_cameras(actual: Rig, expected: Rig) -> None:
    assert actual.names == expected.names
    for camera, reference in zip(actual, expected, strict=True):
        assert camera.size == reference.size
        for key in ("matrix", "distortions", "rotation", "translation"):
            np.testing.assert_array_equal(getattr(camera, key), getattr(reference, key), err_msg=f"{camera.name} {key}")
    assert actual.cameras == expected.cameras


# aniposelib's CameraGroup.dump goes through toml.dump, which writes arrays like this.
ANIPOSE_TEXT = """\
[cam_0]
name = "A"
size = [ 1280, 1024,]
matrix = [ [ 1000.5, 0.0, 639.5,], [ 0.0, 1001.25, 511.5,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.05, 0.01, 0.0, 0.0, 0.0,]
rotation = [ 0.1, -0.2, 0.3,]
translation = [ 120.0, -250.0, 3000.0,]

[cam_1]
name = "B"
size = [ 1280, 1024,]
matrix = [ [ 990.0, 0.0, 640.0,], [ 0.0, 990.0, 512.0,], [ 0.0, 0.0, 1.0,],]
distortions = [ -0.04, 0.0, 0.001, -0.001, 0.0,]
rotation = [ -1.5, 0.5, 0.25,]
translation = [ -400.0, 100.0, 2500.0,]

[metadata]
adjusted = false
error = 0.5
"""


def write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


# -- round trip ------------------------------------------------------------------------------------


def test_save_then_load_is_exact(tmp_path: Path) -> None:
    rig = make_rig()
    metadata = {
        "note": 'quotes " and \\ backslash, tab\t, newline\n, and ünïcode',
        "count": 7,
        "weights": [1, 2.5, True, "x"],
        "board": {"rows": 5, "square_m": 0.04, "size": {"w": 7, "h": 5}},
        "spaced key": 1e-17,
    }
    path = tmp_path / "studio.toml"
    save_rig(rig, path, metadata=metadata)
    loaded = load_rig(path)
    assert_same_cameras(loaded, rig)
    assert loaded.metadata == {**rig.metadata, **metadata}
    assert loaded == Rig(cameras=rig.cameras, metadata={**rig.metadata, **metadata})
    # The file is plain TOML in the aniposelib layout, and states its unit.
    document = tomllib.loads(path.read_text(encoding="utf-8"))
    assert sorted(document) == ["cam_0", "cam_1", "cam_2", "cam_3", "metadata"]
    assert document["metadata"]["units"] == "m"
    assert document["cam_0"]["size"] == [1280, 1024]
    # Saving what was loaded gives the same file again.
    save_rig(loaded, tmp_path / "again.toml")
    save_rig(load_rig(tmp_path / "again.toml"), tmp_path / "again2.toml")
    assert (tmp_path / "again.toml").read_text() == (tmp_path / "again2.toml").read_text()


def test_save_overwrites_atomically_and_leaves_no_temporary_files(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text("old contents")
    save_rig(make_rig(), path)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.toml"]
    assert len(load_rig(path)) == 4


def test_save_refuses_metadata_toml_cannot_hold_and_keeps_the_old_file(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    save_rig(make_rig(), path)
    before = path.read_bytes()
    for bad in ({"when": None}, {"nested": {"obj": object()}}, {"list": [1, {2, 3}]}, {3: "int key"}):
        with pytest.raises(ValueError, match="metadata"):
            save_rig(make_rig(), path, metadata=bad)
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rig.toml"]


def test_metadata_of_numpy_dates_and_nan_is_written_as_plain_toml() -> None:
    metadata = {
        "rms_px": np.float32(0.25),
        "frames": np.int64(120),
        "adjusted": np.bool_(True),
        "origin": np.array([0.5, -1.0, 2.0]),
        "when": datetime.datetime(2024, 3, 1, 10, 5, 12),
        "day": datetime.date(2024, 3, 1),
        "worst": float("nan"),
        "limit": float("inf"),
        "per_camera": [{"name": "a", "rms": np.float64(0.1)}],
    }
    text = dumps_rig(make_rig(), metadata=metadata)
    assert "np." not in text and "array" not in text
    back = tomllib.loads(text)["metadata"]
    assert back["rms_px"] == 0.25 and back["frames"] == 120 and back["adjusted"] is True
    assert back["origin"] == [0.5, -1.0, 2.0] and back["per_camera"] == [{"name": "a", "rms": 0.1}]
    assert back["when"] == metadata["when"] and back["day"] == metadata["day"]
    assert math.isnan(back["worst"]) and back["limit"] == math.inf


@pytest.mark.parametrize(
    ("metadata", "named"),
    [
        ({"when": None}, "metadata.when"),
        ({"board": {"rows": 5, "obj": object()}}, "metadata.board.obj"),
        ({"list": [1, {2, 3}]}, "metadata.list[1]"),
        ({"board": {3: "int key"}}, "metadata.board: key 3"),
        ({"at": datetime.time(10, 5, tzinfo=datetime.UTC)}, "metadata.at"),
    ],
)
def test_unwritable_metadata_is_a_value_error_naming_the_key(metadata: dict, named: str) -> None:
    with pytest.raises(ValueError) as caught:
        dumps_rig(make_rig(), metadata=metadata)
    assert str(caught.value).startswith(named), caught.value


def test_saved_unit_keys_are_replaced_by_metres(tmp_path: Path) -> None:
    rig = Rig(cameras=make_rig().cameras, metadata={"unit": "mm", "length_unit": "cm"})
    save_rig(rig, tmp_path / "rig.toml")
    loaded = load_rig(tmp_path / "rig.toml")  # would raise if the stale keys disagreed with "m"
    assert_same_cameras(loaded, rig)
    assert loaded.metadata == {}


# -- files other tools write ------------------------------------------------------------------------


def test_loads_an_aniposelib_file(tmp_path: Path) -> None:
    rig = load_rig(write(tmp_path, ANIPOSE_TEXT))
    assert rig.names == ("A", "B")
    assert rig.metadata == {"adjusted": False, "error": 0.5}
    camera = rig["A"]
    assert camera.size == (1280, 1024)
    np.testing.assert_array_equal(camera.matrix, [[1000.5, 0.0, 639.5], [0.0, 1001.25, 511.5], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(camera.distortions, [-0.05, 0.01, 0.0, 0.0, 0.0])
    np.testing.assert_array_equal(camera.rotation, [0.1, -0.2, 0.3])
    np.testing.assert_array_equal(camera.translation, [120.0, -250.0, 3000.0])  # no unit stated: metres


def test_loads_a_pose2sim_file(tmp_path: Path) -> None:
    # Pose2Sim's Calib.toml: zero-padded table names, float sizes, four distortions, extra keys.
    text = """\
[cam_01]
name = "cam_01"
size = [ 1088.0, 1920.0]
matrix = [ [ 1681.2, 0.0, 532.9], [ 0.0, 1681.0, 948.1], [ 0.0, 0.0, 1.0]]
distortions = [ -0.0007, 0.0021, 9.5e-06, 1.07e-05]
rotation = [ 1.68, 1.04, -0.41]
translation = [ 0.32, 0.95, 2.89]
fisheye = false

[cam_02]
name = "cam_02"
size = [ 1088.0, 1920.0]
matrix = [ [ 1673.7, 0.0, 534.4], [ 0.0, 1673.7, 963.2], [ 0.0, 0.0, 1.0]]
distortions = [ -0.0007, 0.0021, 1.5e-05, 4.5e-06]
rotation = [ 1.34, 1.59, -1.19]
translation = [ -0.11, 0.77, 3.06]
fisheye = false

[metadata]
adjusted = false
error = 0.0
"""
    rig = load_rig(write(tmp_path, text, "Calib.toml"))
    assert rig.names == ("cam_01", "cam_02")
    assert rig["cam_02"].size == (1088, 1920)
    np.testing.assert_array_equal(rig[0].distortions, [-0.0007, 0.0021, 9.5e-06, 1.07e-05, 0.0])
    np.testing.assert_array_equal(rig[1].translation, [-0.11, 0.77, 3.06])


@pytest.mark.parametrize(
    ("metadata_line", "unit", "scale"),
    [
        ('units = "mm"', None, 1e-3),
        ('unit = "MM"', None, 1e-3),
        ('length_unit = "Millimetres"', None, 1e-3),
        ('units = "cm"', None, 1e-2),
        ('units = "meters"', None, 1.0),
        ("", "mm", 1e-3),  # FreeMoCap states no unit: the caller must
        ('units = "mm"', "m", 1.0),  # an explicit unit wins over the file
        ('units = "m"', "cm", 1e-2),
    ],
)
def test_translation_units_are_converted_to_metres(tmp_path: Path, metadata_line: str, unit: str | None, scale: float) -> None:
    text = ANIPOSE_TEXT.replace("[metadata]\n", f"[metadata]\n{metadata_line}\n")
    rig = load_rig(write(tmp_path, text), unit=unit)
    np.testing.assert_allclose(rig["A"].translation, np.array([120.0, -250.0, 3000.0]) * scale, rtol=1e-15)
    np.testing.assert_array_equal(rig["A"].rotation, [0.1, -0.2, 0.3])  # rotations have no unit
    assert rig.metadata == {"adjusted": False, "error": 0.5}  # the rig is in metres now


def test_freemocap_file_without_a_unit_warns(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    text = ANIPOSE_TEXT.replace("[metadata]\n", "[metadata]\ncharuco_square_size = 39\n")
    with caplog.at_level(logging.WARNING, logger="vhcap.calib.rig"):
        rig = load_rig(write(tmp_path, text))
    assert "unit='mm'" in caplog.text
    np.testing.assert_array_equal(rig["A"].translation, [120.0, -250.0, 3000.0])


CAMERA_BODY = ANIPOSE_TEXT.split("\n\n")[0].split("\n", 1)[1]  # the keys of [cam_0], without its header


def cameras_text(table_names: list[str]) -> str:
    """One camera table per name, in this order, each camera named after its table."""
    return "\n".join(
        f"[{table}]\n" + CAMERA_BODY.replace('name = "A"', f'name = "from {table}"') + "\n" for table in table_names
    )


def test_cameras_are_ordered_by_table_number_and_the_order_is_said(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    with caplog.at_level(logging.INFO, logger="vhcap.calib.rig"):
        rig = load_rig(write(tmp_path, cameras_text(["cam_0", "cam_2", "cam_10", "cam_9"])))
    assert rig.names == ("from cam_0", "from cam_2", "from cam_9", "from cam_10")
    assert rig.metadata == {}
    said = [r.getMessage() for r in caplog.records if "cameras ordered by the number" in r.getMessage()]
    assert len(said) == 1
    assert "[cam_0], [cam_2], [cam_9], [cam_10]" in said[0]
    # and what aniposelib would make of the same file, so that a user comparing the two sees why they differ
    assert "aniposelib" in said[0] and "[cam_0], [cam_10], [cam_2], [cam_9]" in said[0]


@pytest.mark.parametrize(
    ("tables", "expected"),
    [
        # Pose2Sim names tables after its cameras or their folders; the last number in the name counts.
        (["cam02", "cam01", "cam03"], ["cam01", "cam02", "cam03"]),
        (["int_cam02_img", "int_cam10_img", "int_cam01_img"], ["int_cam01_img", "int_cam02_img", "int_cam10_img"]),
        (["Camera_003", "cam_x1", "GoPro2"], ["cam_x1", "GoPro2", "Camera_003"]),
        # Without a number in every name, or with a number twice, the file's order is the only one there is.
        (["right", "left", "top"], ["right", "left", "top"]),
        (["cam_2", "side", "cam_1"], ["cam_2", "side", "cam_1"]),
        (["cam_1", "cam_01", "cam_0"], ["cam_1", "cam_01", "cam_0"]),
    ],
)
def test_any_table_name_is_a_camera(tmp_path: Path, tables: list[str], expected: list[str]) -> None:
    rig = load_rig(write(tmp_path, cameras_text(tables)))
    assert rig.names == tuple(f"from {table}" for table in expected)


def test_file_order_is_said_with_its_reason(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.INFO, logger="vhcap.calib.rig"):
        load_rig(write(tmp_path, cameras_text(["cam_2", "side", "cam_1"])))
    assert "cameras in file order, because [side] has no number in the name: [cam_2], [side], [cam_1]" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="vhcap.calib.rig"):
        load_rig(write(tmp_path, cameras_text(["cam_1", "cam_01"])))
    assert "[cam_1] and [cam_01] have the same number 1" in caplog.text


def eleven_cameras() -> Rig:
    return Rig(cameras=tuple(
        Camera.look_at(f"c{number}", (640, 480), fov_deg=50.0 + number, eye=(4.0, 0.3 * number - 1.5, 2.0),
                       target=(0.0, 0.0, 1.0))
        for number in range(11)
    ))


def aniposelib_order(text: str) -> list[str]:
    """Camera names in the order aniposelib's CameraGroup.load reads them (aniposelib 0.8.0, cameras.py):
    ``keys = sorted(master_dict.keys())``, then ``items = [master_dict[k] for k in keys if k != 'metadata']``."""
    document = tomllib.loads(text)
    return [document[key]["name"] for key in sorted(document) if key != "metadata"]


def test_eleven_cameras_write_and_read_in_the_same_order_here_and_in_aniposelib(tmp_path: Path) -> None:
    rig = eleven_cameras()
    path = tmp_path / "eleven.toml"
    save_rig(rig, path)
    text = path.read_text()
    assert list(tomllib.loads(text)) == [f"cam_{number:02d}" for number in range(11)] + ["metadata"]
    assert_same_cameras(load_rig(path), rig)
    assert aniposelib_order(text) == list(rig.names)  # unpadded [cam_10] would sort before [cam_2]


def test_an_eleven_camera_file_aniposelib_wrote_is_read_in_its_written_order() -> None:
    path = RIGS / "aniposelib_eleven_mm.toml"  # CameraGroup.dump of cam0..cam10: tables [cam_0]..[cam_10]
    rig = load_rig(path, unit="mm")
    assert rig.names == tuple(f"cam{number}" for number in range(11))
    # aniposelib itself reads this file back as cam0, cam1, cam10, cam2, ... (checked with aniposelib 0.8.0)
    assert aniposelib_order(path.read_text())[:4] == ["cam0", "cam1", "cam10", "cam2"]
    studio = json.loads((RIGS / "studio.json").read_text())["cameras"]
    for camera, truth in zip(rig, studio, strict=True):
        np.testing.assert_array_equal(camera.matrix, truth["matrix"])
        np.testing.assert_array_equal(camera.rotation, truth["rotation"])
        np.testing.assert_allclose(camera.translation, truth["translation"], rtol=1e-14, atol=1e-15)


def test_a_fisheye_camera_is_refused_by_load_rig() -> None:
    path = RIGS / "aniposelib_fisheye.toml"  # aniposelib's FisheyeCamera, dumped by CameraGroup.dump
    with pytest.raises(RigError) as caught:
        load_rig(path)
    assert str(caught.value) == (f"{path}: [cam_0] fisheye = true: vhcap has no fisheye lens model; calibrate with a "
                                 "pinhole model (k1 k2 p1 p2 k3)")


@pytest.mark.parametrize("tool", ["server", "client"])
def test_vhcap_server_and_client_refuse_a_fisheye_rig(tool: str, capsys: pytest.CaptureFixture[str]) -> None:
    path = str(RIGS / "aniposelib_fisheye.toml")
    if tool == "server":
        code = server_cli.main(["--calib", path, "--headless"])
    else:
        code = client_cli.main(["--cams", "0", "--views", "fish", "--calib", path])
    assert code == 2
    assert "[cam_0] fisheye = true: vhcap has no fisheye lens model" in capsys.readouterr().err


@pytest.mark.parametrize("tool", ["server", "client"])
def test_vhcap_server_and_client_refuse_a_rig_of_lenses_only(tool: str, tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    rig = load_rig(write(tmp_path, ANIPOSE_TEXT))
    lenses = tmp_path / "lenses.toml"
    save_rig(Rig(cameras=rig.cameras, metadata={"extrinsics": "missing"}), lenses)
    assert not load_rig(lenses).placed and load_rig(write(tmp_path, ANIPOSE_TEXT)).placed
    if tool == "server":
        code = server_cli.main(["--calib", str(lenses), "--headless"])
    else:
        code = client_cli.main(["--cams", "0", "--views", "A", "--calib", str(lenses)])
    assert code == 2
    err = capsys.readouterr().err
    assert "a rig of lenses only" in err and f"vhcap-calib --lenses {lenses} --floor DIR" in err


def test_a_rig_without_a_unit_far_from_its_origin_is_suspected_of_millimetres(
        caplog: pytest.LogCaptureFixture) -> None:
    path = RIGS / "aniposelib_eleven_mm.toml"  # CameraGroup.dump of a studio measured in millimetres: no unit key
    with caplog.at_level(logging.WARNING, logger="vhcap.calib.rig"):
        load_rig(path)
    assert "if they are millimetres, say so (unit='mm', --unit mm)" in caplog.text
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="vhcap.calib.rig"):
        rig = load_rig(path, unit="mm")
    assert "millimetres" not in caplog.text
    assert max(float(np.linalg.norm(camera.centre_in_world)) for camera in rig) < 20


def test_unrelated_tables_are_ignored_with_a_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    text = 'format = "anipose"\n' + ANIPOSE_TEXT + "\n[board]\nrows = 5\n"
    with caplog.at_level(logging.WARNING, logger="vhcap.calib.rig"):
        rig = load_rig(write(tmp_path, text))
    assert rig.names == ("A", "B")
    assert "[board]" in caplog.text and "[format]" in caplog.text


# -- bad files ----------------------------------------------------------------------------------------

BAD_CASES = {
    # case: (edit of ANIPOSE_TEXT as (old, new), substrings the message must contain)
    "unparsable": (("size = [ 1280, 1024,]\nmatrix", "size = [ 1280, 1024,\nmatrix"), ["line"]),
    "no cameras": ((ANIPOSE_TEXT.split("[metadata]")[0], ""), ["no camera tables"]),
    "missing key": (("matrix = [ [ 990.0", "matrices = [ [ 990.0"), ["[cam_1]", "matrix", "missing"]),
    "matrix 3x2": (
        ("[ [ 1000.5, 0.0, 639.5,], [ 0.0, 1001.25, 511.5,], [ 0.0, 0.0, 1.0,],]", "[ [ 1000.5, 0.0,], [ 0.0, 1001.25,], [ 0.0, 0.0,],]"),
        ["[cam_0]", "matrix", "3x3", "3x2"],
    ),
    "ragged matrix": (("[ 0.0, 1001.25, 511.5,]", "[ 0.0, 1001.25,]"), ["[cam_0]", "matrix", "ragged"]),
    "matrix last row": (("[ 0.0, 0.0, 1.0,],]\ndistortions = [ -0.05", "[ 0.0, 0.0, 2.0,],]\ndistortions = [ -0.05"), ["[cam_0]", "matrix", "[0, 0, 1]"]),
    "three distortions": (("[ -0.04, 0.0, 0.001, -0.001, 0.0,]", "[ -0.04, 0.0, 0.001,]"), ["[cam_1]", "distortions", "got 3"]),
    "scalar rotation": (("rotation = [ -1.5, 0.5, 0.25,]", "rotation = 1.5"), ["[cam_1]", "rotation", "single number"]),
    "string number": (("[ 120.0, -250.0, 3000.0,]", '[ 120.0, "-250.0", 3000.0,]'), ["[cam_0]", "translation", "'-250.0'"]),
    "bool number": (("rotation = [ 0.1, -0.2, 0.3,]", "rotation = [ 0.1, true, 0.3,]"), ["[cam_0]", "rotation", "True"]),
    "string size": (('size = [ 1280, 1024,]\nmatrix = [ [ 990', 'size = "1280x1024"\nmatrix = [ [ 990'), ["[cam_1]", "size", "1280x1024"]),
    "nan": (("[ -400.0, 100.0, 2500.0,]", "[ -400.0, nan, 2500.0,]"), ["[cam_1]", "translation", "finite"]),
    "inf": (("[ -0.05, 0.01, 0.0, 0.0, 0.0,]", "[ -0.05, inf, 0.0, 0.0, 0.0,]"), ["[cam_0]", "distortions", "finite"]),
    "zero size": (("size = [ 1280, 1024,]\nmatrix = [ [ 1000", "size = [ 0, 1024,]\nmatrix = [ [ 1000"), ["[cam_0]", "size", "positive"]),
    "fractional size": (("size = [ 1280, 1024,]\nmatrix = [ [ 1000", "size = [ 1280.5, 1024,]\nmatrix = [ [ 1000"), ["[cam_0]", "size", "integers"]),
    "name not string": (('name = "B"', "name = 2"), ["[cam_1]", "name", "string"]),
    "duplicate name": (('name = "B"', 'name = "A"'), ["[cam_1]", "name", "'A'", "[cam_0]"]),
    "camera not a table": ((ANIPOSE_TEXT, "cam_5 = 3\n" + ANIPOSE_TEXT), ["cam_5", "table"]),
    "camera table with only a matrix": (
        ("[metadata]\n", "[extra]\nmatrix = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]\n\n[metadata]\n"),
        ["[extra]", "name", "missing key"],
    ),
    "fisheye": (('name = "B"', 'name = "B"\nfisheye = true'), ["[cam_1]", "fisheye = true", "no fisheye lens model",
                                                               "k1 k2 p1 p2 k3"]),
    "fisheye not a bool": (('name = "B"', 'name = "B"\nfisheye = "yes"'), ["[cam_1]", "fisheye", "true or false"]),
    "unknown unit": (("[metadata]\n", '[metadata]\nunits = "furlong"\n'), ["[metadata]", "units", "'furlong'", "mm"]),
    "non-string unit": (("[metadata]\n", "[metadata]\nunit = 1000\n"), ["[metadata]", "unit", "1000"]),
    "conflicting units": (("[metadata]\n", '[metadata]\nunits = "mm"\nunit = "m"\n'), ["[metadata]", "units", "disagree"]),
    "metadata not a table": (("[metadata]\nadjusted = false\nerror = 0.5\n", ""), ["metadata", "table"]),
}
# A top-level key has to come before the first table, so this case rewrites the whole file.
BAD_CASES["metadata not a table"] = ((ANIPOSE_TEXT, 'metadata = "none"\n' + ANIPOSE_TEXT.split("[metadata]")[0]), ["metadata", "table"])


@pytest.mark.parametrize("case", sorted(BAD_CASES))
def test_bad_rig_files_raise_rig_error_naming_file_table_and_key(tmp_path: Path, case: str) -> None:
    (old, new), expected_parts = BAD_CASES[case]
    assert old in ANIPOSE_TEXT, "the edit must apply, or the test would pass for the wrong reason"
    path = write(tmp_path, ANIPOSE_TEXT.replace(old, new, 1), "broken_rig.toml")
    with pytest.raises(RigError) as caught:
        load_rig(path)
    message = str(caught.value)
    assert isinstance(caught.value, ValueError)
    for part in ["broken_rig.toml", *expected_parts]:
        assert part in message, f"{part!r} not in {message!r}"


def test_unknown_explicit_unit_is_a_value_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"unit='inch'.*accepted.*mm"):
        load_rig(write(tmp_path, ANIPOSE_TEXT), unit="inch")


def test_a_missing_file_is_file_not_found(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError):
        load_rig(tmp_path / "nowhere.toml")


# -- the Rig object -------------------------------------------------------------------------------------


def test_rig_lookup_by_name_and_index() -> None:
    rig = make_rig()
    assert len(rig) == 4 and rig.names == ("cam0", "cam1", "cam2", "cam3")
    assert rig["cam2"] is rig[2] is rig.cameras[2]
    assert rig[-1].name == "cam3" and rig[np.int64(1)].name == "cam1"
    assert rig.index("cam3") == 3
    assert [camera.name for camera in rig] == list(rig.names)
    with pytest.raises(KeyError, match="cam0.*cam3"):
        rig["nope"]
    with pytest.raises(KeyError, match="nope"):
        rig.index("nope")
    with pytest.raises(IndexError):
        rig[4]


def test_rig_refuses_duplicate_names_and_non_cameras() -> None:
    camera = make_rig()[0]
    with pytest.raises(ValueError, match="cam0"):
        Rig(cameras=(camera, camera.with_name("x"), camera))
    with pytest.raises(TypeError):
        Rig(cameras=(camera, "cam1"))  # type: ignore[arg-type]
