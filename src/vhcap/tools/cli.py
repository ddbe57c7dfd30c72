"""``vhcap``: the umbrella command (demo, process, eval, bench, keys, soak)."""

from __future__ import annotations

import argparse
import platform
import sys
import textwrap
from dataclasses import replace
from pathlib import Path

from vhcap import __version__, console
from vhcap.console import Row
from vhcap.formats.keys import make_keys
from vhcap.formats.take import Take
from vhcap.stages.shadow import ShadowParams
from vhcap.tools.bench import STAGES
from vhcap.tools.demo import run_demo
from vhcap.tools.evaluate import evaluate
from vhcap.tools.feature_matrix import (
    MASKS,
    feature_matrix_rows,
    format_feature_table,
    run_feature_matrix,
)
from vhcap.tools.matrix import format_table, matrix_rows, run_matrix
from vhcap.tools.process import HULL_LOOK, ProcessInputError, open_take, process_take
from vhcap.tools.soak import main_soak
from vhcap.tools.timing import machine


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap",
        description="vhcap: marker-free motion capture from a few calibrated cameras. Tools: vhcap-synth (synthetic "
                    "studio), vhcap-calib, vhcap-client, vhcap-server, vhcap-fit; this command runs the demo, "
                    "scores takes and benchmarks stages.",
    )
    p.add_argument("--version", action="version", version=f"vhcap {__version__}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")
    de = sub.add_parser("demo", help="the whole live pipeline on the built-in synthetic take",
                        description="Make (or reuse) the default synthetic take, run vhcap-server and two "
                                    "vhcap-client processes on 127.0.0.1 (ZeroMQ over TCP), record, fit the skeleton "
                                    "with vhcap-fit, save rerun recordings, and report the fps and the accuracy "
                                    "against the take's truth.")
    de.add_argument("--out", type=Path, default=Path("demo"), help="output folder (default: demo)")
    de.add_argument("--motion", default="mix", help="built-in motion or BVH file for the take (default: mix)")
    de.add_argument("--size", default="320x240", help="image size of the take (default: 320x240)")
    de.add_argument("--grid", type=int, default=64, help="voxels per axis (default: 64)")
    de.add_argument("--frames", type=int, default=None, help="motion frames (default: the whole motion)")
    de.add_argument("--json", action="store_true", help="print the figures as JSON rows")
    pr = sub.add_parser(
        "process", help="recorded videos to a skeleton, offline, in one process",
        description=textwrap.fill(
            "The offline path for videos recorded beforehand (as FreeMoCap and Pose2Sim users work): in one "
            "process, segment every camera's frames against its empty studio (shadows told from cloth by the "
            "other views), carve the visual hull of all cameras on the capture server's grid over the rig's "
            "capture box, track head, hands and feet (the offline FeatureTracker: identities from the 3D "
            "tracks, swap checks), write OUT/recording.npz (as vhcap-server would, at the videos' frame "
            "rate), then fit the two-layer skeleton to it as vhcap-fit does: OUT/body.toml (the body "
            "measured from the init pose), OUT/joints.npz (world metres, vhcap's 15 joints, a validity "
            "mask), OUT/pose.bvh (Y up, centimetres, Frame Time 1/fps) and OUT/fit.rrd (rerun). The person "
            "starts in the init pose (facing the rig's first two cameras, legs together, arms spread "
            "sideways) and holds it for a moment. Exit code 2 for bad input, 1 when a stage refuses the "
            "take (it says why).", 100),
        epilog="the take folder:\n"
               "  TAKE/rig.toml                   the calibrated cameras (vhcap-calib; aniposelib's TOML layout)\n"
               "  TAKE/videos/<camera>.avi        one video per camera of rig.toml, by its name (.mp4, .mkv, .mov\n"
               "                                  too), synchronised: frame i of every video is one moment\n"
               "  TAKE/background/<camera>.avi    the empty studio seen by the same camera (a second or more)\n"
               "  TAKE/truth.npz                  not needed (synthetic takes only; vhcap eval scores against it)\n"
               "\nexamples:\n  vhcap process take1 --out take1_fit\n"
               "  vhcap process take1 --out quick --frames 60 --no-rrd     (a quick look)\n"
               "  vhcap process take1 --out fine --resolution 128 --fps 25",
        formatter_class=argparse.RawDescriptionHelpFormatter)
    pr.add_argument("take", type=Path, help="take folder (see the layout below)")
    pr.add_argument("--out", type=Path, default=Path("fit"), help="output folder (default: fit)")
    pr.add_argument("--resolution", type=int, default=64, metavar="N",
                    help="voxels per axis of the capture box, as vhcap-server --grid (default: 64)")
    pr.add_argument("--fps", type=float, default=None,
                    help="the cameras' frame rate (default: the videos' own, CAP_PROP_FPS)")
    pr.add_argument("--frames", type=int, default=None, metavar="N", help="only the first N frames")
    pr.add_argument("--init-frames", type=int, default=None, metavar="N",
                    help="frames of the init pose at the start (default: detected)")
    pr.add_argument("--hull-look", action="store_true",
                    help="tell shadows by the hull of all views too (a pixel taken for shadow whose ray meets the "
                         "hull is body): for grey or white trousers in bright light, whose legs are otherwise taken "
                         "for shadow; about twice the segmentation's time (default: the other views alone, as the "
                         "live clients)")
    pr.add_argument("--hull-trim", action="store_true",
                    help="take off the silhouettes what the other views' hull does not reach (a shadow on a wall, on "
                         "the floor beyond the capture box): cleaner silhouettes, though no better fits in our "
                         "studio (default: off)")
    pr.add_argument("--no-rrd", action="store_true", help="do not write fit.rrd")
    pr.add_argument("-v", "--verbose", action="store_true")
    ev = sub.add_parser("eval", help="score a take against its truth, or the whole appearance matrix",
                        description="Score what the pipeline produces on a synthetic take against truth.npz. "
                                    "With --matrix, render (once, into the take cache) every look of the studio's "
                                    "appearance matrix (vhcap-synth --list-looks: clothes, skin tones, hair, lamps, "
                                    "floors, a webcam-like camera) and score silhouettes and hulls on each, with the "
                                    "paper's shadow test and with the test by the other views: one table row per "
                                    "variant, figures under the targets marked *. With --matrix --features, track "
                                    "head, hands and feet on each look instead (the offline path of vhcap process) "
                                    "and score them against the truth's part centres.",
                        epilog="examples:\n  vhcap eval take\n  vhcap eval --matrix\n"
                               "  vhcap eval --matrix --size 160x120 --frames 20 --variants studio,charcoal_navy\n"
                               "  vhcap eval --matrix --features --masks segmentation,truth",
                        formatter_class=argparse.RawDescriptionHelpFormatter)
    ev.add_argument("take", type=Path, nargs="?", help="take folder (from vhcap-synth); not with --matrix")
    ev.add_argument("--matrix", action="store_true", help="score the appearance matrix instead of one take")
    ev.add_argument("--size", type=console.pair_arg("WIDTHxHEIGHT", "320x240"), default=(320, 240), metavar="WxH",
                    help="--matrix: image size of the rendered variants (default: 320x240)")
    ev.add_argument("--frames", type=int, default=60,
                    help="--matrix: motion frames per variant after the 1 s init pose (default: 60)")
    ev.add_argument("--variants", default=None, metavar="A,B,...",
                    help="--matrix: only these variants (default: all)")
    ev.add_argument("--cache", type=Path, default=None,
                    help="--matrix: where rendered variants are kept (default: $VHCAP_CACHE/takes or "
                         "~/.cache/vhcap/takes)")
    ev.add_argument("--features", action="store_true",
                    help="--matrix: score head, hands and feet (how the init pose was labelled, lost, 3D error) "
                         "instead of silhouettes and hulls")
    ev.add_argument("--masks", default="segmentation", metavar="A,B",
                    help=f"--matrix --features: whose silhouettes the tracker runs on, any of {', '.join(MASKS)} "
                         "(truth is a diagnostic: it tells the tracker's failures from the segmentation's; "
                         "default: segmentation)")
    ev.add_argument("--json", action="store_true", help="print a JSON list of {name, value, unit} rows")
    ke = sub.add_parser("keys", help="make CURVE keys for an authenticated capture network",
                        description="Make a server key pair and client key pairs for vhcap-server/vhcap-client "
                                    "--keys DIR. Copy DIR/server/server.key_secret and DIR/authorized/ to the server "
                                    "PC, and to client PC i DIR/server/server.key and DIR/clients/client_<i>.key_secret.")
    ke.add_argument("dir", type=Path, help="folder to create the keys in")
    ke.add_argument("--clients", type=int, default=2, help="client key pairs to make (default: 2)")
    so = sub.add_parser("soak", help="run the live system under faults and report what it lost",
                        description="A server and two clients on 127.0.0.1 play a synthetic take in a loop while "
                                    "clients are killed and restarted, one is stalled, garbage reaches the server's "
                                    "port and the server is killed once and recovered; then every recording is read "
                                    "back and matched against what the clients sent. Exit code 1 when a frame was "
                                    "lost, a recording is unreadable or has gaps.")
    so.add_argument("--seconds", type=float, default=180.0, help="how long to run (default: 180)")
    so.add_argument("--fps", type=float, default=15.0, help="trigger rate (default: 15)")
    so.add_argument("--seed", type=int, default=0, help="seed of the fault schedule (default: 0)")
    so.add_argument("--out", type=Path, default=Path("soak"), help="folder for recordings and logs (default: soak)")
    so.add_argument("--json", action="store_true", help="print a JSON list of {name, value, unit} rows")
    be = sub.add_parser("bench", help="benchmark one stage",
                        description="Measure a stage's speed on this machine; baselines run in the same process.")
    be.add_argument("stage", choices=sorted(STAGES), help="the stage to benchmark")
    be.add_argument("--json", action="store_true", help="print a JSON list of {name, value, unit} rows")
    return p


@console.guarded
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console.setup_logging(getattr(args, "verbose", False))
    if args.command == "demo":
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
            rows = run_demo(args.out, motion=args.motion, size=(w, h), grid=args.grid, frames=args.frames)
        except (ValueError, RuntimeError, OSError) as exc:
            return console.fail(str(exc))
        console.print_rows(rows, as_json=args.json, title=f"vhcap demo: figures against the truth ({args.out})")
        return 0
    if args.command == "process":
        return _process(args)
    if args.command == "keys":
        try:
            written = make_keys(args.dir, args.clients)
        except ValueError as exc:
            return console.fail(str(exc))
        console.say(f"wrote {len(written)} key files under {args.dir}: server/ (server.key to every PC, "
                    f"server.key_secret to the server only), authorized/ (to the server), clients/ (one "
                    f"client_<i>.key_secret to each client PC)")
        return 0
    if args.command == "eval" and args.matrix:
        if args.take is not None:
            return console.fail("give either a take folder or --matrix, not both")
        if args.frames < 1:
            return console.fail(f"--frames must be at least 1, got {args.frames}")
        variants = None if args.variants is None else [v.strip() for v in args.variants.split(",") if v.strip()]

        def progress(name: str, done: int, total: int) -> None:
            if name:  # on stderr, so that --json's stdout stays JSON
                print(f"[{done + 1}/{total}] {name}: rendering (if not cached) and scoring", file=sys.stderr,
                      flush=True)

        common = {"size": args.size, "frames": args.frames, "cache": args.cache, "progress": progress}
        if args.features:
            sources = [m.strip() for m in args.masks.split(",") if m.strip()]
            run, rows_of, table_of, title = (lambda: run_feature_matrix(variants, masks=sources, **common),
                                             feature_matrix_rows, format_feature_table, "vhcap eval --matrix --features")
        else:
            run, rows_of, table_of, title = (lambda: run_matrix(variants, **common), matrix_rows, format_table,
                                             "vhcap eval --matrix")
        try:
            scores = run()
        except ValueError as exc:
            return console.fail(str(exc))
        if args.json:
            console.print_rows(rows_of(scores), as_json=True)
        else:
            print(f"{title}: {len(scores)} rows at {args.size[0]}x{args.size[1]}, {args.frames} motion frames")
            print(table_of(scores))
        return 0
    if args.command == "eval":
        if args.features:
            return console.fail("--features scores the appearance matrix: give it with --matrix")
        if args.take is None:
            return console.fail("give a take folder (from vhcap-synth), or --matrix")
        try:
            bar = console.Progress("vhcap eval")

            def stage(name: str, done: int, total: int) -> None:
                bar.label = f"vhcap eval {args.take}: {name:<11}"  # stderr: --json's stdout stays JSON
                bar(done, total)

            rows = evaluate(Take(args.take), progress=stage)
        except ValueError as exc:
            return console.fail(str(exc))
        console.print_rows(rows, as_json=args.json, title=f"vhcap eval {args.take}")
        return 0
    if args.command == "soak":
        if args.seconds < 10:
            return console.fail(f"--seconds must be at least 10 (one of each fault), got {args.seconds:g}")
        return main_soak(args)
    if args.command == "bench":
        host = machine()
        rows = [Row("machine_cpu", host["cpu"], "", f"numba: {host['numba_cpu']}; {host['cores']} cores"),
                Row("machine_vector", host["vector"], "", host["versions"])] + STAGES[args.stage]()
        title = (f"vhcap bench {args.stage} on {platform.node()}: {host['cpu']}, {host['numba_cpu']}, "
                 f"{host['vector']}, {host['cores']} cores")
        console.print_rows(rows, as_json=args.json, title=title)
        return 0
    return 2


def _process_shadow_params(args) -> ShadowParams | None:
    """The segmentation's shadow test as ``vhcap process``'s --hull-look and --hull-trim ask (None: the default)."""
    look = HULL_LOOK if args.hull_look else None
    if args.hull_trim:
        look = replace(look if look is not None else ShadowParams(), hull_trim=True)
    return look


def _process(args: argparse.Namespace) -> int:
    """``vhcap process``: exit code 2 for bad input, 1 when a stage refuses the take."""
    bars: dict[str, console.Progress] = {}

    def progress(phase: str, done: int, total: int) -> None:
        if phase not in bars:
            bars[phase] = console.Progress(f"{phase:<22}")
        if total:
            bars[phase](done, total)

    try:
        take = open_take(args.take)
        done = process_take(take, args.out, resolution=args.resolution, fps=args.fps, n_frames=args.frames,
                            init_frames=args.init_frames, rerun=not args.no_rrd, progress=progress,
                            shadow_params=_process_shadow_params(args))
    except ProcessInputError as exc:
        return console.fail(str(exc))
    except ValueError as exc:
        return console.fail(f"{args.take}: {exc}", code=1)
    fit = done.fit
    valid = fit.valid.mean() if fit.valid.size else 0.0
    console.say(f"processed {done.n_frames} frames of {args.take} in {done.seconds['total']:.1f} s "
                f"({done.frames_per_second:.1f} frames/s): {100 * valid:.1f} % of joints valid; {fit.fps:g} fps, "
                f"from {fit.fps_source}; hulls {done.grid.shape[0]}^3; body {fit.body_source}")
    for name, path in done.paths.items():
        console.say(f"  {name:9s} {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
