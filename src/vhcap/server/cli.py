"""``vhcap-server``: the capture server."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

import numpy as np

from vhcap import CAMERA_FPS, console
from vhcap.calib import RigError, load_rig
from vhcap.fitter.body import BodyError, read_body
from vhcap.formats.grid import VoxelGrid, floor_box
from vhcap.formats.recording import RecordingError, journal_dir, read_recording, recover
from vhcap.server.livefit import LiveFit, chain
from vhcap.server.merge import live_parts
from vhcap.server.server import (
    DEFAULT_WAIT_CLIENTS_S,
    CaptureServer,
    ServerSettings,
    summary_json,
)
from vhcap.server.view import LiveView, add_rerun_args, setup_viewer

log = logging.getLogger("vhcap.server")


def _bounds(text: str) -> tuple[list[float], list[float]]:
    try:
        v = [float(x) for x in text.split(",")]
    except ValueError:
        v = []
    if len(v) != 6:
        raise argparse.ArgumentTypeError(f"expected X0,Y0,Z0,X1,Y1,Z1 in metres, got {text!r}")
    return v[:3], v[3:]


def _fraction(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        v = float("nan")
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction from 0 to 1, got {text!r}")
    return v


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-server",
        description=(
            "Capture server: waits for the camera clients (vhcap-client), triggers every frame on all of them, ANDs "
            "their partial voxel hulls into the full hull, triangulates head, hands and feet, shows everything live "
            "in rerun and records recording.npz (crash-safe: a journal beside it is packed at the end, or by "
            "--recover after a crash)."
        ),
        epilog="example (two capture PCs, each running vhcap-client --server tcp://THIS_PC:5555):\n"
               "  vhcap-server --calib rig.toml --record take1.npz --bind tcp://0.0.0.0:5555 --clients 2\n"
               "  vhcap-server --recover take1.npz",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--calib", type=Path, help="rig.toml of the studio (all cameras of all clients)")
    p.add_argument("--record", type=Path, help="recording.npz to write (default: none, view only)")
    p.add_argument("--grid", type=int, default=64, help="voxels per axis of the capture box (default: 64)")
    p.add_argument("--bounds", type=_bounds, default=None, metavar="X0,Y0,Z0,X1,Y1,Z1",
                   help="capture box in metres (default: the floor area every camera sees, 2.2 m high)")
    p.add_argument("--bind", default="tcp://127.0.0.1:5555",
                   help="address to listen on (default: tcp://127.0.0.1:5555, this machine only; binding another "
                        "address is an explicit choice)")
    p.add_argument("--clients", type=int, default=2, help="clients to wait for before the first frame (default: 2)")
    p.add_argument("--wait-clients", type=float, default=DEFAULT_WAIT_CLIENTS_S,
                   help=f"seconds to wait for them (default: {DEFAULT_WAIT_CLIENTS_S:g})")
    p.add_argument("--fps", type=float, default=0.0, help="trigger rate; 0 = as fast as the clients answer (default)")
    p.add_argument("--frames", type=int, default=None, help="stop after this many frames")
    p.add_argument("--timeout", type=float, default=1.0,
                   help="seconds to wait for a frame's results before recording it incomplete (default: 1)")
    p.add_argument("--min-complete", type=_fraction, default=0.9, metavar="FRACTION",
                   help="exit with status 1 when fewer than this fraction of the frames are complete (every "
                        "camera's data present; default: 0.9); the clients that went missing are named either way")
    p.add_argument("--recover", type=Path, default=None, metavar="RECORDING",
                   help="pack the journal a crashed server left beside RECORDING into a valid recording, then exit")
    p.add_argument("--out", type=Path, default=None, metavar="OTHER.npz",
                   help="with --recover: write the recording here instead (on another volume when RECORDING's is "
                        "full); the journal is then kept, to delete once OTHER.npz is checked. Without --out it is "
                        "removed after a successful pack, and only then")
    p.add_argument("--summary", type=Path, default=None, help="write the capture's figures as JSON here")
    p.add_argument("--fit", action="store_true",
                   help="fit the skeleton to every frame as it arrives and show it (the body from --body, or "
                        "estimated from the init pose at the start of the capture)")
    p.add_argument("--body", type=Path, default=None, help="with --fit: body.toml (e.g. from vhcap-fit)")
    p.add_argument("--keys", type=Path, default=None, metavar="DIR",
                   help="authenticate and encrypt with CURVE: DIR from `vhcap keys` (server/server.key_secret and "
                        "authorized/*.key); only those clients are accepted")
    p.add_argument("-v", "--verbose", action="store_true")

    add_rerun_args(p)
    return p


@console.guarded
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console.setup_logging(args.verbose)

    if args.out is not None and args.recover is None:
        return console.fail("--out is for --recover RECORDING --out OTHER.npz")
    if args.recover is not None:
        try:
            path = recover(args.recover, out=args.out)
        except RecordingError as exc:
            return console.fail(str(exc))

        kept = journal_dir(args.recover)
        console.say(f"recovered {read_recording(path).n_frames} frames into {path}"
                    + (f"; the journal {kept} is kept: delete it once {path} is checked" if kept.is_dir() else ""))
        return 0
    if args.calib is None:
        return console.fail("--calib rig.toml is required")
    if args.grid < 4 or args.grid > 512:
        return console.fail(f"--grid must be 4..512 voxels per axis, got {args.grid}")

    try:
        rig = load_rig(args.calib, placed=True)
        lo, hi = args.bounds if args.bounds is not None else floor_box(rig)
        grid = VoxelGrid(lower=np.array(lo), upper=np.array(hi), shape=args.grid)
    except (RigError, ValueError) as exc:  # an OSError (no such file) is an error line from console.guarded
        return console.fail(str(exc))
    host = args.bind.split("://")[-1].split(":")[0]
    if host not in ("127.0.0.1", "localhost", "[::1]") and args.keys is None:
        log.warning("listening on %s without --keys: any machine that reaches this port can send frames to this "
                    "server and read what it sends; make keys with `vhcap keys DIR` and pass --keys DIR", args.bind)
    view = rr = fit = None

    rr = setup_viewer(args, "vhcap")
    if rr is not None:
        view = LiveView(rr, rig, grid)
    if args.fit:
        try:
            body = read_body(args.body) if args.body is not None else None
        except BodyError as exc:
            return console.fail(str(exc))
        fit = LiveFit(grid, body=body, rr=rr, fps=args.fps or CAMERA_FPS)

    on_frame = chain(view, fit)
    settings = ServerSettings(bind=args.bind, clients=args.clients, wait_clients=args.wait_clients, fps=args.fps,
                              frames=args.frames, timeout=args.timeout)
    try:
        server = CaptureServer(rig, grid, settings, record=args.record, triangulate=live_parts,
                               on_frame=on_frame, on_preview=view.preview if view is not None else None,
                               keys=args.keys)
    except (RecordingError, ValueError) as exc:
        return console.fail(str(exc))
    except Exception as exc:  # zmq.ZMQError on bind: say which address
        return console.fail(f"cannot listen on {args.bind}: {exc}")
    log.info("listening on %s; grid %s over %s .. %s", server.endpoint, grid.shape, lo, hi)
    try:
        stats = server.run()
    except TimeoutError as exc:
        return console.fail(str(exc))
    if fit is not None:
        stats.latency_ms["fit"] = fit.fit_ms
    stopped = server.writer.stopped if server.writer is not None else None
    if stopped is not None:  # the disk filled up, while capturing or packing: what is safe, and how to recover it
        if args.summary is not None:
            try:
                args.summary.write_text(summary_json(stats, session=server.session))
            except OSError as exc:  # likely on the same full volume: the error line below matters more
                args.summary.unlink(missing_ok=True)
                log.warning("could not write %s: %s", args.summary, exc.strerror or exc)
        return console.fail(str(stopped), code=1)
    missing = server.missing_report()
    for line in missing:
        log.warning("%s", line)
    enough = stats.frames > 0 and stats.complete_fraction >= args.min_complete
    extra = {} if fit is None else {"live_fit_frames": fit.fitted, "live_fit_skipped": fit.skipped}
    text = summary_json(stats, session=server.session, missing_clients=missing, min_complete=args.min_complete,
                        enough_complete=enough, **extra)
    if args.summary is not None:
        args.summary.write_text(text)
    console.say(f"captured {stats.frames} frames ({stats.complete} complete, {stats.incomplete} incomplete) "
                f"at {stats.fps:.1f} fps" + (f" into {args.record}" if args.record else "")
                + (f", after {stats.warm_up_s:.1f} s warming up" if stats.warm_up_s >= 1.0 else ""))
    if not enough:
        return console.fail(f"only {stats.complete} of {stats.frames} frames are complete "
                            f"({100 * stats.complete_fraction:.0f} %; --min-complete asks for "
                            f"{100 * args.min_complete:.0f} %)" + (f": {missing[0]}" if missing else ""), code=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
