"""``vhcap-fit``: fit the two-layer skeleton to a recording, offline."""

from __future__ import annotations

import argparse
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

from vhcap import console
from vhcap.fitter.body import read_body
from vhcap.fitter.fit import FitParams
from vhcap.fitter.run import fit_recording, write_outputs
from vhcap.formats.recording import read_recording


def build_parser() -> argparse.ArgumentParser:
    d = FitParams()
    p = argparse.ArgumentParser(
        prog="vhcap-fit",
        description=(
            "Offline fitter: fits the two-layer kinematic skeleton (layer 1 hung from the tracked head with the torso's "
            "orientation searched in the hull, aimed at the wrists and ankles estimated from the hands and feet; layer "
            "2's elbow and knee twist searched in the voxel hull) to every frame of a recording, and writes "
            "OUT/pose.bvh (Y up, facing +Z, centimetres, root offset zero), OUT/joints.npz (world metres, "
            "vhcap's 15 joint names, a validity mask), OUT/body.toml and OUT/fit.rrd (rerun)."
        ),
        epilog="examples:\n  vhcap-fit take1.npz --out fit1\n  vhcap-fit take1.npz --out fit1 --body fit0/body.toml\n"
               "  vhcap-fit --from-take synthetic_take --out fit2     (hulls from the true silhouettes, truth "
               "features)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("recording", nargs="?", type=Path, help="recording.npz written by vhcap-server")
    p.add_argument("--out", type=Path, default=Path("fit"), help="output folder (default: fit)")
    p.add_argument("--body", type=Path, help="body.toml with the body dimensions (default: estimated from the init "
                                             "pose, then refined from the motion)")
    p.add_argument("--set", action="append", default=[], metavar="NAME=METRES", dest="fixed",
                   help="fix one body dimension you measured, e.g. --set height=1.82 --set leg=0.93 (repeatable; "
                        "leg is hip joint to ankle, arm shoulder joint to wrist; any field of body.toml's [body]); "
                        "the rest is estimated around it")
    p.add_argument("--no-refine", action="store_true",
                   help="keep the init pose's body: do not refine the hip height, the shoulder and hip widths and "
                        "the splits of the legs and arms from the motion (a few seconds)")
    p.add_argument("--init-frames", type=int, default=None,
                   help="frames of the init pose at the start (default: from the recording, else detected)")
    p.add_argument("--samples", type=int, default=d.layer2.samples, help=f"layer-2 volume samples per limb "
                                                                         f"(default: {d.layer2.samples})")
    p.add_argument("--steps", type=int, default=d.layer2.steps, help=f"layer-2 angles per search "
                                                                     f"(default: {d.layer2.steps})")
    p.add_argument("--interval", type=float, default=d.layer2.interval_deg,
                   help=f"layer-2 search half-interval, degrees (default: {d.layer2.interval_deg:g})")
    p.add_argument("--exponent", type=float, default=d.layer2.exponent,
                   help=f"layer-2 score exponent p (default: {d.layer2.exponent:g})")
    p.add_argument("--bent-ratio", type=float, default=d.layer2.bent_ratio,
                   help=f"search a limb when its layer-1 length is below this fraction of its full length "
                        f"(default: {d.layer2.bent_ratio:g})")
    p.add_argument("--no-twist", action="store_true", help="no layer-2 search (elbows and knees from the cosine law "
                                                           "with the rest bend direction)")
    p.add_argument("--upright", action="store_true",
                   help="keep the torso upright and facing the front cameras (the paper's layer 1) instead of "
                        "searching its orientation in the hull")
    p.add_argument("--bvh-unit", choices=("cm", "m"), default="cm", help="length unit of pose.bvh (default: cm)")
    p.add_argument("--from-take", type=Path, default=None, metavar="TAKE",
                   help="make the recording from a synthetic take first (hulls carved from its true silhouettes, "
                        "features from its truth) and fit that; RECORDING is then where to write it "
                        "(default: OUT/recording.npz)")
    p.add_argument("--noise", type=float, default=0.0, help="with --from-take: feature noise, metres per axis")
    p.add_argument("--fps", type=float, default=None,
                   help="the cameras' frame rate (the motion filter's, and the BVH's frame time); default: the rate "
                        "the server recorded from the clients' cameras")
    p.add_argument("--no-rrd", action="store_true", help="do not write fit.rrd")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


@console.guarded
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console.setup_logging(args.verbose)

    try:
        d = FitParams()
        params = replace(
            d, twist_search=not args.no_twist, torso=replace(d.torso, fit=not args.upright),
            layer2=replace(d.layer2, samples=args.samples, steps=args.steps, interval_deg=args.interval,
                           exponent=args.exponent, bent_ratio=args.bent_ratio))
    except ValueError as exc:
        return console.fail(str(exc))
    fixed: dict[str, float] = {}
    for item in args.fixed:
        name, sep, value = item.partition("=")
        try:
            fixed[name.strip()] = float(value)
        except ValueError:
            return console.fail(f"--set {item!r}: expected NAME=METRES, e.g. --set height=1.82")
        if not sep or not 0 < fixed[name.strip()] < 3:
            return console.fail(f"--set {item!r}: expected NAME=METRES with 0 < METRES < 3, e.g. --set height=1.82")
    if fixed and args.body is not None:
        return console.fail("--set and --body: give the whole body in body.toml, or fix single dimensions, not both")
    if args.init_frames is not None and args.init_frames < 1:
        return console.fail(f"--init-frames must be at least 1, got {args.init_frames}")
    path = args.recording
    try:
        if args.from_take is not None:
            path = path or args.out / "recording.npz"
            args.out.mkdir(parents=True, exist_ok=True)
            # The synthetic recording is a tool's file (vhcap.tools.synthetic): the fitter reads recordings and
            # imports no tools, so the tool runs as its own process and hands over the file.
            made = subprocess.run([sys.executable, "-m", "vhcap.tools.synthetic", str(args.from_take), str(path),
                                   "--noise", str(args.noise)])
            if made.returncode != 0:
                return made.returncode
        if path is None:
            return console.fail("give a recording.npz (or --from-take TAKE)")
        recording = read_recording(path)
        if recording.n_frames == 0:
            return console.fail(f"{path}: the recording has no frames")
        body = read_body(args.body) if args.body is not None else None
        fit = fit_recording(recording, body=body, params=params, init_frames=args.init_frames,
                            progress=console.Progress("fitting"), fps=args.fps, refine=not args.no_refine,
                            fixed=fixed, refine_progress=console.Progress("body from the motion"))
        paths = write_outputs(args.out, fit, recording, bvh_unit=0.01 if args.bvh_unit == "cm" else 1.0,
                              rerun=not args.no_rrd)
    except ValueError as exc:
        return console.fail(str(exc))
    valid = fit.valid.mean() if fit.valid.size else 0.0
    console.say(f"fitted {len(fit.joints)} frames ({100 * valid:.1f} % of joints valid; body {fit.body_source}; "
                f"{fit.fps:g} fps, from {fit.fps_source})")
    for name, p in paths.items():
        console.say(f"  {name:6s} {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
