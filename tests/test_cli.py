"""Command lines: help, refusals, stubs that say they are stubs, eval and bench rows, vhcap-synth end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from vhcap.calib import cli as calib_cli
from vhcap.clients import cli as client_cli
from vhcap.fitter import cli as fit_cli
from vhcap.server import cli as server_cli
from vhcap.synth import cli as synth_cli
from vhcap.tools import cli as vhcap_cli

SCRIPTS = ("vhcap", "vhcap-synth", "vhcap-calib", "vhcap-client", "vhcap-server", "vhcap-fit")


@pytest.mark.parametrize("script", SCRIPTS)
def test_console_scripts_are_installed_with_help(script):
    exe = Path(sys.executable).parent / script
    assert exe.is_file(), f"{script} is not installed beside {sys.executable} (pip install -e .)"
    out = subprocess.run([str(exe), "--help"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "usage:" in out.stdout and len(out.stdout) > 300  # a real description, not just the usage line


@pytest.mark.parametrize("main, argv, message", [
    (client_cli.main, [], "give --cams and --calib"),
    (client_cli.main, ["--cams", "0", "--calib", "missing.toml", "--views", "cam_0,cam_1"], "2 names in --views"),
    (server_cli.main, ["--headless"], "--calib rig.toml is required"),
    (server_cli.main, ["--recover", "nowhere.npz"], "no journal to recover"),
    (fit_cli.main, ["nowhere.npz", "--no-rrd"], "nowhere.npz"),
    (calib_cli.main, ["nowhere"], "nowhere"),
])
def test_tools_refuse_bad_input_with_the_reason(main, argv, message, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_bad_flags_are_refused_with_the_reason(capsys):
    with pytest.raises(SystemExit) as exc:
        synth_cli.main(["--size", "320by240"])
    assert exc.value.code == 2
    assert "expected WIDTHxHEIGHT" in capsys.readouterr().err
    assert synth_cli.main(["--background-frames", "10"]) == 2
    assert "at least 30" in capsys.readouterr().err
    assert synth_cli.main(["--motion", "moonwalk"]) == 2
    assert "moonwalk" in capsys.readouterr().err


def test_eval_scores_the_tiny_take(tiny_take, capsys):
    assert vhcap_cli.main(["eval", str(tiny_take), "--json"]) == 0
    captured = capsys.readouterr()
    rows = {r["name"]: r for r in json.loads(captured.out)}
    assert "vhcap eval" in captured.err and "5/5" in captured.err  # progress goes to stderr, stdout stays JSON
    assert rows["truth_features_in_silhouette"]["value"] == 1.0
    assert 1.6 < rows["truth_person_height_m"]["value"] < 1.9
    assert all(set(r) >= {"name", "value", "unit"} for r in rows.values())


def test_eval_refuses_what_is_not_a_take(tmp_path, capsys):
    assert vhcap_cli.main(["eval", str(tmp_path / "nowhere")]) == 2
    assert "nowhere: not a take folder" in capsys.readouterr().err


def test_bench_prints_json_rows(capsys):
    assert vhcap_cli.main(["bench", "calib", "--json"]) == 0
    rows = {r["name"]: r["value"] for r in json.loads(capsys.readouterr().out)}
    assert rows["project_ms_100k"] > 0 and rows["cv2_project_ms_100k"] > 0
    assert rows["machine_cpu"] and rows["machine_vector"]  # the machine the figures came from, with them
    assert rows["project_speedup_vs_cv2"] == pytest.approx(rows["cv2_project_ms_100k"] / rows["project_ms_100k"])


def test_synth_writes_a_take_and_its_contact_sheet(tmp_path, capsys):
    out = tmp_path / "take"
    assert synth_cli.main(["--out", str(out), "--size", "96x72", "--frames", "3", "--fps", "10",
                           "--motion", "squat", "--sheet", "--seed", "3"]) == 0
    for rel in ("rig.toml", "truth.npz", "sheet.png", "videos/cam_0.avi", "background/cam_3.avi"):
        assert (out / rel).is_file(), rel
    import cv2

    sheet = cv2.imread(str(out / "sheet.png"))
    assert sheet.shape[0] > 4 * 72 and sheet.shape[1] >= 4 * 96  # four camera rows of enlarged frames
    assert np.std(sheet) > 10  # a picture, not a blank
