"""``vhcap-calib``: calibrate the studio's cameras from a board, or import a rig from another tool."""

from __future__ import annotations

import argparse
import collections
import logging
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

from vhcap import console
from vhcap.calib.board import Board, BoardError
from vhcap.calib.calibrate import (
    THOROUGH_MAX_FRAMES,
    calibrate,
    find_recordings,
    lens_rig,
    measure_lenses,
    recording_sizes,
)
from vhcap.calib.errors import CalibrationError
from vhcap.calib.importers import import_rig, save_easymocap, save_pose2sim
from vhcap.calib.report import (
    compare_rigs,
    lens_rows,
    summary_rows,
    write_lens_report,
    write_report,
)
from vhcap.calib.rig import load_rig, save_rig
from vhcap.formats.video import VideoError

log = logging.getLogger(__name__)

_BOARD_KEYS = ("kind", "corners", "square", "marker", "dictionary")


_grid = console.pair_arg("COLUMNSxROWS of inner corners", "7x6")
_size = console.pair_arg("WIDTHxHEIGHT", "640x480")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-calib",
        description=(
            "Calibrate the studio: intrinsics per camera from a checkerboard or ChArUco board moved in front of it, "
            "extrinsics from the board lying on the floor (world origin at the board's origin corner, x and y along "
            "the board, z up, floor at z = 0; cameras that do not see that board are chained through frames shared "
            "with placed cameras), refined by bundle adjustment; writes rig.toml in aniposelib's layout with a report "
            "and a picture per camera. Or import a rig from EasyMocap or Pose2Sim files (--import)."
        ),
        epilog=(
            "recordings: TAKE/intrinsics/<camera>.avi and TAKE/floor/<camera>.avi (or image folders "
            "<camera>/*.png); frame k of every floor recording is the same moment. The floor may also be one still "
            "per camera (floor/<camera>.png). Camera names come from the file and folder names, without role words "
            "at their ends (Pose2Sim's int_cam01_img/ and cam01_ext.png are both camera cam01). The boards are read "
            "from TAKE/boards.toml ([intrinsics] and [floor] tables of kind, corners, square, marker, dictionary) "
            "when it exists; options override it.\n\n"
            "in steps: --intrinsics DIR alone writes a rig of lenses only (extrinsics missing: clients and server "
            "refuse it); --lenses THAT_RIG --floor DIR then places the cameras, keeping the lenses.\n\n"
            "examples:\n"
            "  vhcap-synth --calibration --out calib_take\n"
            "  vhcap-calib calib_take --out rig.toml --against calib_take/true_rig.toml\n"
            "  vhcap-calib --intrinsics rec/intr --floor rec/floor --corners 9x6 --square 0.05 "
            "--floor-corners 7x6 --floor-square 0.2\n"
            "  vhcap-calib --intrinsics calibration/intrinsics --corners 4x7 --square 0.06 --out lenses.toml\n"
            "  vhcap-calib --lenses lenses.toml --floor calibration/extrinsics --corners 4x7 --square 0.06\n"
            "  vhcap-calib --import easymocap/intri.yml easymocap/extri.yml --out rig.toml\n"
            "  vhcap-calib --import freemocap_camera_calibration.toml --unit mm --out rig.toml"
        ),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("take", nargs="?", type=Path, help="calibration take folder (with intrinsics/ and floor/)")
    p.add_argument("--intrinsics", type=Path, metavar="DIR", help="folder of intrinsics recordings, one per camera")
    p.add_argument("--floor", type=Path, metavar="DIR",
                   help="folder of floor recordings, one per camera (videos, image folders, or one still each)")
    p.add_argument("--lenses", type=Path, metavar="RIG",
                   help="keep the lenses of this rig (e.g. one of lenses only) and find only where the cameras are, "
                        "from --floor")
    p.add_argument("--boards", type=Path, metavar="TOML", help="board description file (default: TAKE/boards.toml)")
    g = p.add_argument_group("intrinsics board (also the floor board unless --floor-* says otherwise)")
    g.add_argument("--board", dest="kind", choices=("checkerboard", "charuco"), help="board kind")
    g.add_argument("--corners", type=_grid, metavar="CxR", help="inner corners, columns x rows (e.g. 9x6)")
    g.add_argument("--square", type=float, metavar="M", help="square side in metres")
    g.add_argument("--marker", type=float, metavar="F", help="ChArUco marker side as a fraction of the square (0.75)")
    g.add_argument("--dictionary", metavar="NAME", help="ChArUco dictionary (default DICT_4X4_250)")
    f = p.add_argument_group("floor board")
    f.add_argument("--floor-board", dest="floor_kind", choices=("checkerboard", "charuco"))
    f.add_argument("--floor-corners", type=_grid, metavar="CxR")
    f.add_argument("--floor-square", type=float, metavar="M")
    f.add_argument("--floor-marker", type=float, metavar="F")
    f.add_argument("--floor-dictionary", metavar="NAME")
    p.add_argument("--max-frames", type=int, default=40, help="intrinsics frames used per camera (default: 40)")
    p.add_argument("--min-frames", type=int, default=6, help="fewest usable intrinsics frames (default: 6)")
    p.add_argument("--origin-frame", type=int, default=None,
                   help="floor frame whose board is the world (default: the one most cameras see)")
    p.add_argument("--k3", action="store_true", help="also fit the radial k3 term (off: k3 = 0, for mild lenses)")
    p.add_argument("--out", type=Path, default=Path("rig.toml"), help="rig file to write (default: rig.toml)")
    p.add_argument("--report", type=Path, default=None, metavar="DIR",
                   help="report folder: report.json, <camera>.png, rig.rrd (default: beside --out, <out>_report)")
    p.add_argument("--no-report", action="store_true", help="write no report folder")
    p.add_argument("--no-rrd", action="store_true", help="no rerun recording in the report")
    p.add_argument("--against", type=Path, metavar="TRUE_RIG",
                   help="compare the result with this rig (same world frame, cameras matched by name; lenses only when "
                        "--intrinsics is given alone)")
    p.add_argument("--import", dest="import_files", type=Path, nargs="+", metavar="FILE",
                   help="import a rig instead of calibrating: an aniposelib / Anipose / FreeMoCap / Pose2Sim .toml, "
                        "EasyMocap's intri.yml and extri.yml (or their folder), or OpenCV FileStorage .xml/.yml files, "
                        "one per camera (CameraMatrix, DistortionCoeffs, RotationVector, TranslationVector)")
    p.add_argument("--unit", choices=("m", "cm", "mm"), default=None,
                   help="the imported file's length unit, where it does not say (aniposelib and FreeMoCap files "
                        "never do; FreeMoCap measures in mm); default: the file's own, else metres")
    p.add_argument("--size", type=_size, metavar="WxH", help="image size for imported cameras that lack one")
    p.add_argument("--export-easymocap", type=Path, metavar="DIR", help="also write the rig as EasyMocap yml files")
    p.add_argument("--export-pose2sim", type=Path, metavar="TOML", help="also write the rig as Pose2Sim's Calib.toml")
    p.add_argument("--json", action="store_true", help="print a JSON list of {name, value, unit} rows")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    return p


def _boards(args: argparse.Namespace, board_file: Path | None):
    settings: dict[str, dict[str, Any]] = {"intrinsics": {}, "floor": {}}
    if board_file is not None:
        try:
            document = tomllib.loads(board_file.read_text(encoding="utf-8"))
        except (OSError, tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
            raise BoardError(f"{board_file}: cannot read the board file: {exc}") from None
        for table in ("intrinsics", "floor"):
            values = document.get(table, {})
            if not isinstance(values, dict):
                raise BoardError(f"{board_file}: [{table}]: expected a table")
            unknown = sorted(set(values) - set(_BOARD_KEYS))
            if unknown:
                raise BoardError(f"{board_file}: [{table}]: unknown keys {unknown}; known: {list(_BOARD_KEYS)}")
            settings[table] = {k: tuple(v) if k == "corners" else v for k, v in values.items()}
        if not settings["floor"]:
            settings["floor"] = dict(settings["intrinsics"])
    given = {k: getattr(args, k) for k in _BOARD_KEYS if getattr(args, k) is not None}
    settings["intrinsics"].update(given)
    floor_given = {k: getattr(args, f"floor_{k}") for k in _BOARD_KEYS if getattr(args, f"floor_{k}") is not None}
    if given and not floor_given and board_file is None:
        settings["floor"].update(given)  # one board for both
    settings["floor"].update(floor_given)
    try:
        return Board(**settings["intrinsics"]), Board(**settings["floor"])
    except TypeError as exc:
        raise BoardError(f"board description: {exc}") from None


@console.guarded
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console.setup_logging(args.verbose)

    try:
        truth = load_rig(args.against) if args.against is not None else None
        if args.import_files:
            return _import(args, truth)
        return _calibrate(args, truth)
    except (CalibrationError, VideoError, ValueError, OSError) as exc:
        return console.fail(f"{exc}\nno rig was written")


def _import(args: argparse.Namespace, truth) -> int:
    rig = import_rig(args.import_files, size=args.size, unit=args.unit)
    rows = compare_rigs(rig, truth) if truth is not None else []
    _exports(args, rig)
    save_rig(rig, args.out)
    if not args.json:
        console.say(f"imported {len(rig)} cameras ({', '.join(rig.names)}) to {args.out}")
    if rows or args.json:
        console.print_rows(rows, as_json=args.json, title=f"{args.out} against {args.against}")
    return 0


def _exports(args: argparse.Namespace, rig) -> None:
    if args.export_easymocap is not None:
        save_easymocap(rig, args.export_easymocap)
    if args.export_pose2sim is not None:
        save_pose2sim(rig, args.export_pose2sim)


def _calibrate(args: argparse.Namespace, truth) -> int:
    intrinsics_dir, floor_dir = args.intrinsics, args.floor
    board_file = args.boards
    if args.take is not None:
        if not args.take.is_dir():
            raise CalibrationError(f"{args.take}: no such take folder")
        intrinsics_dir = intrinsics_dir or args.take / "intrinsics"
        floor_dir = floor_dir or args.take / "floor"
        if board_file is None and (args.take / "boards.toml").is_file():
            board_file = args.take / "boards.toml"
    if args.lenses is not None and intrinsics_dir is not None and args.take is None:
        raise CalibrationError("--lenses RIG and --intrinsics DIR both give the lenses: give one")
    if args.lenses is not None and floor_dir is None:
        raise CalibrationError("--lenses RIG: give the floor recordings (--floor DIR) that place the cameras")
    if intrinsics_dir is None and floor_dir is None:
        raise CalibrationError("give a calibration take folder, --intrinsics DIR (lenses only), --intrinsics DIR and "
                               "--floor DIR, or --lenses RIG and --floor DIR")
    if intrinsics_dir is None and args.lenses is None:
        raise CalibrationError("--floor DIR: give the lenses too, --intrinsics DIR or --lenses RIG")
    if args.max_frames < args.min_frames or args.min_frames < 3:
        raise CalibrationError(f"--max-frames {args.max_frames} / --min-frames {args.min_frames}: need "
                               "max-frames >= min-frames >= 3")
    intrinsics_board, floor_board = _boards(args, board_file)
    if not args.out.parent.is_dir():
        raise CalibrationError(f"--out {args.out}: the folder {args.out.parent} does not exist")
    lenses = load_rig(args.lenses) if args.lenses is not None else None
    intrinsic = find_recordings(intrinsics_dir) if lenses is None else None
    if floor_dir is None:
        return _lenses_only(args, intrinsic, intrinsics_board, truth)
    floor = find_recordings(floor_dir, stills=True)
    if not args.json:
        lens_text = f"intrinsics board: {intrinsics_board.describe()}" if lenses is None else f"lenses: {args.lenses}"
        console.say(f"{lens_text}; floor board: {floor_board.describe()}; cameras: {', '.join(sorted(floor))}")
    t0 = time.perf_counter()
    calibration = calibrate(
        intrinsic, floor, intrinsics_board=intrinsics_board, floor_board=floor_board, max_frames=args.max_frames,
        min_frames=args.min_frames, origin_frame=args.origin_frame, fix_k3=not args.k3, lenses=lenses,
        progress=None if args.json else console.say, frame_progress=None if args.json else console.Progress,
    )
    if not args.json:
        _say_images({s.name: s.images for s in calibration.cameras})
    rows = summary_rows(calibration)
    if truth is not None:
        rows = compare_rigs(calibration.rig, truth,
                            reprojection_rms_px={s.name: s.rms_px for s in calibration.cameras}) + rows
    report_dir = None
    if not args.no_report:
        report_dir = args.report or args.out.with_name(args.out.stem + "_report")
        write_report(calibration, report_dir, floor_board=floor_board, rrd=not args.no_rrd)
    _exports(args, calibration.rig)
    save_rig(calibration.rig, args.out)  # last: an error anywhere before leaves no rig (nor half of one)
    if args.json:
        console.print_rows(rows, as_json=True)
        return 0
    for warning in calibration.warnings:
        console.say(f"warning: {warning}")
    console.print_rows(rows, title=f"calibrated {len(calibration.rig)} cameras in "
                                   f"{time.perf_counter() - t0:.1f} s")
    console.say(f"rig written to {args.out}" + (f"; report, pictures and rerun view in {report_dir}"
                                                 if report_dir else ""))
    return 0


def _lenses_only(args: argparse.Namespace, intrinsic, board: Board, truth) -> int:
    """``--intrinsics DIR`` alone: a rig of lenses, its cameras not yet placed."""
    sizes = recording_sizes(intrinsic)  # intrinsics recordings need not be of one length, as floor ones must
    if not args.json:
        console.say(f"intrinsics board: {board.describe()}; cameras: {', '.join(sorted(intrinsic))}; no --floor: "
                    "lenses only")
    t0 = time.perf_counter()
    intrinsics, notes = measure_lenses(
        intrinsic, board, sizes=sizes, max_frames=args.max_frames, min_frames=args.min_frames, fix_k3=not args.k3,
        progress=None if args.json else console.say, frame_progress=None if args.json else console.Progress)
    rig = lens_rig(intrinsics, board=board)
    rows = lens_rows(intrinsics)
    if truth is not None:
        rows = compare_rigs(rig, truth, lenses_only=True) + rows
    report_dir = None
    if not args.no_report:
        report_dir = args.report or args.out.with_name(args.out.stem + "_report")
        write_lens_report(intrinsics, notes, report_dir)
    _exports(args, rig)
    save_rig(rig, args.out)
    if args.json:
        console.print_rows(rows, as_json=True)
        return 0
    _say_images(notes)
    console.print_rows(rows, title=f"lenses of {len(rig)} cameras in {time.perf_counter() - t0:.1f} s")
    console.say(f"rig of lenses only written to {args.out}: extrinsics are missing (the cameras are not placed yet); "
                f"place them with: vhcap-calib --lenses {args.out} --floor DIR"
                + (f"; report in {report_dir}" if report_dir else ""))
    return 0


def _say_images(notes: dict) -> None:
    """Per camera, the images not used and why (each one for a few stills, counted by reason for a video)."""
    for name, images in notes.items():
        unused = [note for note in images if not note.used]
        if not unused:
            continue
        used = len(images) - len(unused)
        if len(images) <= THOROUGH_MAX_FRAMES:
            console.say(f"{name}: {used} of {len(images)} images used; "
                        + "; ".join(f"{note.label}: {note.reason}" for note in unused))
        else:
            reasons = collections.Counter(note.reason.split(":")[0] for note in unused)
            console.say(f"{name}: {used} of {len(images)} frames used; "
                        + ", ".join(f"{count} {reason}" for reason, count in sorted(reasons.items())))


if __name__ == "__main__":
    sys.exit(main())
