"""``vhcap-synth``: render a synthetic take of the four-camera studio, with its truth and a contact sheet."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from vhcap import CAMERA_FPS, console
from vhcap.synth.calibration import CalibrationTakeSettings, make_calibration_take
from vhcap.synth.motions import BUILTIN_MOTIONS
from vhcap.synth.render import Light
from vhcap.synth.sheet import contact_sheet
from vhcap.synth.studio import TakeSettings, make_take


def _size(text: str) -> tuple[int, int]:
    w, h = console.pair_arg("WIDTHxHEIGHT", "320x240")(text)
    if w < 32 or h < 24 or w % 8:
        raise argparse.ArgumentTypeError(f"{text}: need width >= 32 and a multiple of 8, height >= 24")
    return w, h


def _point(text: str) -> tuple[float, float, float]:
    try:
        x, y, z = (float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected X,Y,Z in metres, got {text!r}") from None
    return x, y, z


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-synth",
        description=(
            "Render a synthetic take of vhcap's four-camera studio: a person of realistic size in clothes of two "
            "colours with skin-coloured head, hands and bare feet, lit by a lamp that casts a shadow on the floor, seen "
            "by two front and two side cameras with mild lens distortion, sensor noise and MJPG compression. The take "
            "starts with 1 s of the init pose. Writes OUT/rig.toml, OUT/videos/*.avi, OUT/background/*.avi and "
            "OUT/truth.npz (joints, silhouettes, shadows, skin parts, body primitives)."
        ),
        epilog="examples:\n  vhcap-synth --out take --sheet\n"
               "  vhcap-synth --motion ../shared/data/bvh/jumping_jacks.bvh --out jj --size 640x480\n"
               "  vhcap-synth --sheet-only take",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--motion", default="mix", metavar="NAME|FILE.bvh",
                   help=f"built-in motion ({', '.join(BUILTIN_MOTIONS)}) or a BVH file (default: mix)")
    p.add_argument("--out", type=Path, default=Path("take"), help="take folder to write (default: take)")
    p.add_argument("--size", type=_size, default=(320, 240), metavar="WxH", help="image size (default: 320x240)")
    p.add_argument("--fps", type=float, default=CAMERA_FPS, help=f"frame rate (default: {CAMERA_FPS:g})")
    p.add_argument("--frames", type=int, default=None,
                   help="motion frames after the init pose (default: the whole clip; 9 s for built-ins)")
    p.add_argument("--cameras", type=int, default=4, choices=(2, 3, 4), help="number of cameras (default: 4)")
    p.add_argument("--seed", type=int, default=0, help="noise seed; the same seed gives the same take (default: 0)")
    p.add_argument("--noise", type=float, default=1.0, help="sensor noise scale, 0 for none (default: 1)")
    p.add_argument("--exposure-drift", type=float, default=0.0,
                   help="relative gain change over the take, like auto-exposure creeping (default: 0)")
    p.add_argument("--light", type=_point, default=None, metavar="X,Y,Z", help="lamp position in metres")
    p.add_argument("--light-intensity", type=float, default=None, help="direct light (default: 0.7)")
    p.add_argument("--ambient", type=float, default=None, help="ambient light, i.e. how light shadows are (default: 0.28)")
    p.add_argument("--background-frames", type=int, default=40, help="frames of the empty studio (default: 40)")
    p.add_argument("--init-seconds", type=float, default=1.0, help="length of the init pose (default: 1 s)")
    p.add_argument("--bvh-unit", default=None, help="override the BVH file's detected unit (m, cm, mm, inch, cmu)")
    p.add_argument("--sheet", nargs="?", const=True, default=None, metavar="PNG",
                   help="also write a contact sheet (default path: OUT/sheet.png)")
    p.add_argument("--sheet-scale", type=float, default=None,
                   help="enlarge each frame on the sheet (default: 2 below 400 px wide, else 1)")
    p.add_argument("--sheet-only", type=Path, default=None, metavar="TAKE",
                   help="only write the contact sheet of an existing take (to --sheet PNG or TAKE/sheet.png)")
    p.add_argument("--calibration", action="store_true",
                   help="render a calibration take instead (see vhcap.synth.calibration): OUT/intrinsics/*.avi, "
                        "OUT/floor/*.avi, OUT/boards.toml, OUT/true_rig.toml; --frames is then the number of "
                        "intrinsics frames per camera (default 36)")
    p.add_argument("-v", "--verbose", action="store_true", help="log more")
    return p


@console.guarded
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console.setup_logging(args.verbose)
    from dataclasses import replace


    try:
        if args.sheet_only is not None:
            png = args.sheet if isinstance(args.sheet, str) else args.sheet_only / "sheet.png"
            console.say(f"contact sheet: {contact_sheet(args.sheet_only, png, scale=args.sheet_scale)}")
            return 0
        if args.frames is not None and args.frames < 1:
            return console.fail(f"--frames must be at least 1, got {args.frames}")
        if args.calibration:
            settings = CalibrationTakeSettings(size=args.size, n_cameras=args.cameras, seed=args.seed,
                                               noise=args.noise, intrinsic_frames=args.frames or 36)
            t0 = time.perf_counter()
            out = make_calibration_take(args.out, settings, progress=console.Progress(f"rendering {args.out}"))
            console.say(f"calibration take written to {out} in {time.perf_counter() - t0:.1f} s")
            return 0
        if args.background_frames < 30:
            return console.fail(f"--background-frames must be at least 30 (a background model needs them), "
                                f"got {args.background_frames}")
        light = Light()
        for key, value in (("position", args.light), ("intensity", args.light_intensity), ("ambient", args.ambient)):
            if value is not None:
                light = replace(light, **{key: value})
        settings = TakeSettings(
            motion=args.motion, size=args.size, fps=args.fps, frames=args.frames, n_cameras=args.cameras,
            seed=args.seed, init_seconds=args.init_seconds, background_frames=args.background_frames,
            noise=args.noise, exposure_drift=args.exposure_drift, light=light, bvh_unit=args.bvh_unit,
        )
        t0 = time.perf_counter()
        out = make_take(args.out, settings, progress=console.Progress(f"rendering {args.out}"))
        console.say(f"take written to {out} in {time.perf_counter() - t0:.1f} s")
        if args.sheet is not None:
            png = args.sheet if isinstance(args.sheet, str) else out / "sheet.png"
            console.say(f"contact sheet: {contact_sheet(out, png, scale=args.sheet_scale)}")
    except (ValueError, OSError, RuntimeError) as exc:
        return console.fail(str(exc))
    return 0


if __name__ == "__main__":
    sys.exit(main())
