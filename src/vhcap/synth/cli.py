"""``vhcap-synth``: render a synthetic take of the four-camera studio, with its truth and a contact sheet."""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

from vhcap import CAMERA_FPS, console
from vhcap.synth.appearance import (
    CAMERA_MODELS,
    CLOTH_BGR,
    CODECS,
    FLOORS,
    HAIR_STYLES,
    LAMP_POSITIONS,
    LIGHT_LEVELS,
    MATRIX,
    MATRIX_NOTES,
    SHIRT_PATTERNS,
    SKIN_TONES,
    Appearance,
)
from vhcap.synth.bodies import BODIES, BODY_NAMES, BODY_NOTES, body_summary
from vhcap.synth.calibration import CalibrationTakeSettings, make_calibration_take
from vhcap.synth.motions import BUILTIN_MOTIONS, INIT_LEG_SPREAD_DEG
from vhcap.synth.render import Light
from vhcap.synth.sheet import contact_sheet
from vhcap.synth.studio import LAYOUT_CAMERAS, LAYOUTS, TakeSettings, check_layout, make_take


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


def _level(text: str) -> float:
    lo, hi = LIGHT_LEVELS
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number in {lo}..{hi}, got {text!r}") from None
    if not lo <= value <= hi:
        raise argparse.ArgumentTypeError(f"must be in {lo}..{hi}, got {value:g}")
    return value


def _choices(values) -> str:
    return ", ".join(values)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-synth",
        description=(
            "Render a synthetic take of vhcap's four-camera studio: a person of realistic size in clothes of two "
            "colours with skin-coloured head, hands and bare feet, lit by a lamp that casts a shadow on the floor, seen "
            "by two front and two side cameras with mild lens distortion, sensor noise and MJPG compression; --look and the "
            "appearance flags change the clothes, skin, hair, lamps, floor and camera model. The take "
            "starts with 1 s of the init pose. Writes OUT/rig.toml, OUT/videos/*.avi (.mp4 with --codec h264), OUT/background/*.avi and "
            "OUT/truth.npz (joints, silhouettes, shadows, skin parts, body primitives)."
        ),
        epilog="examples:\n  vhcap-synth --out take --sheet\n"
               "  vhcap-synth --motion ../shared/data/bvh/jumping_jacks.bvh --out jj --size 640x480\n"
               "  vhcap-synth --look charcoal_navy --out dark --sheet\n"
               "  vhcap-synth --look dim_40 --trousers black --hair cap --camera webcam --out hard\n"
               "  vhcap-synth --list-looks\n"
               "  vhcap-synth --body child --out child --sheet\n"
               "  vhcap-synth --motion ../shared/data/bvh/131_01.bvh --body clip --out own\n"
               "  vhcap-synth --list-bodies\n"
               "  vhcap-synth --sheet-only take\n\n"
               "appearance: --look picks a variant of the standard matrix (vhcap.synth.appearance.MATRIX; default\n"
               "studio, the studio as it always was); the other appearance flags change single items on top of it.\n"
               "--light moves the base lamp; --light-dir other than default replaces that position.\n\n"
               "body: --body picks the person from the standard set (vhcap.synth.bodies.BODIES; default studio, the\n"
               "1.73 m body every take had), or 'clip' with a BVH --motion: the clip's own skeleton (bone lengths the\n"
               "median over its frames), played without retargeting. truth.npz stores the body's shape (body_shape).",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--motion", default="mix", metavar="NAME|FILE.bvh",
                   help=f"built-in motion ({', '.join(BUILTIN_MOTIONS)}) or a BVH file (default: mix)")
    p.add_argument("--out", type=Path, default=Path("take"), help="take folder to write (default: take)")
    p.add_argument("--size", type=_size, default=(320, 240), metavar="WxH", help="image size (default: 320x240)")
    p.add_argument("--fps", type=float, default=CAMERA_FPS, help=f"frame rate (default: {CAMERA_FPS:g})")
    p.add_argument("--frames", type=int, default=None,
                   help="motion frames after the init pose (default: the whole clip; 9 s for built-ins)")
    p.add_argument("--cameras", type=int, default=None,
                   help="number of cameras, the layout's first ones (default: studio 4, corners 4, ring6 6; the studio has "
                        "up to 8)")
    p.add_argument("--layout", default="studio", choices=tuple(LAYOUTS),
                   help="camera layout: studio (a front pair facing the person and two side views), corners (four "
                        "cameras high in the room's corners, every view diagonal) or ring6 (six round the person) "
                        "(default: studio)")
    p.add_argument("--init-legs", type=float, default=INIT_LEG_SPREAD_DEG, metavar="DEG",
                   help="each leg's angle from the vertical in the init pose, degrees; 0 stands with the feet together "
                        f"(default: {INIT_LEG_SPREAD_DEG:g})")
    p.add_argument("--seed", type=int, default=0, help="noise seed; the same seed gives the same take (default: 0)")
    p.add_argument("--noise", type=float, default=1.0, help="sensor noise scale, 0 for none (default: 1)")
    p.add_argument("--exposure-drift", type=float, default=0.0,
                   help="relative gain change over the take, like auto-exposure creeping (default: 0)")
    p.add_argument("--light", type=_point, default=None, metavar="X,Y,Z", help="lamp position in metres")
    p.add_argument("--light-intensity", type=float, default=None, help="direct light (default: 0.7)")
    p.add_argument("--ambient", type=float, default=None, help="ambient light, i.e. how light shadows are (default: 0.28)")
    look = p.add_argument_group("appearance (applied on top of --look)")
    look.add_argument("--look", default="studio", metavar="VARIANT",
                      help="a variant of the appearance matrix (see --list-looks; default: studio)")
    look.add_argument("--list-looks", action="store_true", help="list the appearance matrix and exit")
    look.add_argument("--shirt", choices=tuple(CLOTH_BGR), default=None, help="shirt colour")
    look.add_argument("--trousers", choices=tuple(CLOTH_BGR), default=None, help="trousers colour")
    look.add_argument("--pattern", choices=SHIRT_PATTERNS, default=None,
                      help="shirt pattern: stripes are horizontal bands of the shirt colour and --stripe-colour")
    look.add_argument("--stripe-colour", choices=tuple(CLOTH_BGR), default=None,
                      help="second colour of a striped shirt (default: white)")
    look.add_argument("--skin", choices=tuple(SKIN_TONES), default=None,
                      help="skin tone: studio, or Fitzpatrick type I (very light) .. VI (very dark)")
    look.add_argument("--hair", choices=HAIR_STYLES, default=None,
                      help="hair or cap over the top and back of the head (labelled clothes, not skin)")
    look.add_argument("--light-level", type=_level, default=None, metavar="X",
                      help=f"scale every lamp and the ambient by X, {LIGHT_LEVELS[0]}..{LIGHT_LEVELS[1]} (default: 1)")
    look.add_argument("--light-dir", choices=tuple(LAMP_POSITIONS), default=None,
                      help="where the lamp is (low_side: a low lamp at the side, long shadows)")
    look.add_argument("--second-lamp", action=argparse.BooleanOptionalAction, default=None,
                      help="add (or, with --no-second-lamp, remove) a second, weaker lamp: two shadows")
    look.add_argument("--floor", choices=FLOORS, default=None, help="floor covering; the calibration board stays")
    look.add_argument("--camera", choices=tuple(CAMERA_MODELS), default=None,
                      help="camera model: studio (sensor noise + MJPG) or webcam (mains flicker, exposure and white "
                           "balance jitter, chroma noise, vignetting, inter-frame codec)")
    look.add_argument("--codec", choices=CODECS, default=None,
                      help="video codec: mjpg (.avi) or h264 (.mp4; MPEG-4 part 2 where OpenCV has no H.264 encoder)")
    body = p.add_argument_group("body")
    body.add_argument("--body", default="studio", metavar="NAME",
                      help=f"the person: {_choices(BODY_NAMES)} (see --list-bodies; default: studio, 1.73 m); "
                           "clip = the BVH motion's own skeleton, not retargeted")
    body.add_argument("--list-bodies", action="store_true",
                      help="list the standard bodies with their height and main dimensions, and exit")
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
    try:
        if args.list_looks:
            width = max(map(len, MATRIX))
            console.say("\n".join(f"{name:<{width}}  {MATRIX_NOTES[name]}" for name in MATRIX))
            return 0
        if args.list_bodies:
            console.say(_body_table())
            return 0
        if args.body not in BODY_NAMES:
            return console.fail(f"--body: unknown body {args.body!r}; choose from {_choices(BODY_NAMES)}")
        if args.sheet_only is not None:
            png = args.sheet if isinstance(args.sheet, str) else args.sheet_only / "sheet.png"
            console.say(f"contact sheet: {contact_sheet(args.sheet_only, png, scale=args.sheet_scale)}")
            return 0
        if args.frames is not None and args.frames < 1:
            return console.fail(f"--frames must be at least 1, got {args.frames}")
        n_cameras = args.cameras if args.cameras is not None else LAYOUT_CAMERAS[args.layout]
        try:
            check_layout(args.layout, n_cameras)
        except ValueError as exc:
            return console.fail(f"--cameras: {exc}")
        if args.calibration:
            if args.layout != "studio":
                return console.fail(f"--calibration renders the studio's layout only, not {args.layout!r}")
            settings = CalibrationTakeSettings(size=args.size, n_cameras=n_cameras, seed=args.seed,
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
            motion=args.motion, size=args.size, fps=args.fps, frames=args.frames, n_cameras=n_cameras,
            layout=args.layout, seed=args.seed,
            init_leg_spread_deg=args.init_legs,
            init_seconds=args.init_seconds, background_frames=args.background_frames,
            noise=args.noise, exposure_drift=args.exposure_drift, light=light, bvh_unit=args.bvh_unit,
            appearance=appearance_from_args(args), body=args.body,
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


def _body_table() -> str:
    """The standard bodies, one a line: name, main dimensions in metres, and what they are."""
    columns = (("height", "height"), ("shoulders", "shoulders"), ("hips", "hips"), ("leg", "leg"),
               ("torso", "torso"), ("head", "head"), ("foot", "foot"), ("thigh_r", "thigh r"),
               ("chest_depth", "chest d"), ("waist", "waist"))
    width = max(map(len, BODIES))
    lines = [f"{'body':<{width}}  " + "  ".join(f"{title:>9}" for _, title in columns) + "  (metres)"]
    for name, shape in BODIES.items():
        dims = body_summary(shape)
        lines.append(f"{name:<{width}}  " + "  ".join(f"{dims[key]:9.3f}" for key, _ in columns)
                     + f"  {BODY_NOTES[name]}")
    lines.append(f"{'clip':<{width}}  the BVH motion's own skeleton (--motion FILE.bvh --body clip)")
    lines.append("shoulders and hips: joint centres apart; leg: hip to ankle; torso: pelvis to neck base; head: its "
                 "height; foot: ankle to toe; thigh r: thigh radius; chest d: chest depth; waist: abdomen width")
    return "\n".join(lines)


def appearance_from_args(args: argparse.Namespace) -> Appearance:
    """The appearance of ``--look``, changed by the single appearance flags given."""
    if args.look not in MATRIX:
        raise ValueError(f"--look: unknown variant {args.look!r}; choose from {_choices(MATRIX)}")
    appearance = MATRIX[args.look]
    look_changes = {key: value for key, value in (
        ("shirt", args.shirt), ("trousers", args.trousers), ("shirt_pattern", args.pattern),
        ("stripe_colour", args.stripe_colour), ("skin", args.skin), ("hair", args.hair)) if value is not None}
    light_changes = {key: value for key, value in (
        ("level", args.light_level), ("direction", args.light_dir), ("second_lamp", args.second_lamp))
        if value is not None}
    camera = CAMERA_MODELS[args.camera] if args.camera is not None else appearance.camera
    if args.codec is not None:
        camera = replace(camera, codec=args.codec)
    return replace(
        appearance, look=replace(appearance.look, **look_changes),
        lighting=replace(appearance.lighting, **light_changes),
        floor=args.floor if args.floor is not None else appearance.floor, camera=camera,
    )


if __name__ == "__main__":
    sys.exit(main())
