"""``vhcap-client``: one capture PC's camera client."""

from __future__ import annotations

import argparse
import logging
import socket
import sys
from dataclasses import replace
from pathlib import Path

from vhcap import console
from vhcap.calib import RigError, load_rig
from vhcap.clients.client import ClientSettings, Refused, run_client
from vhcap.clients.tracking import tracker_factory as make_tracker_factory
from vhcap.formats.take import Take
from vhcap.formats.video import FrameSource, VideoError, parse_source
from vhcap.formats.wire import WireError
from vhcap.stages import background as bg
from vhcap.stages.background import BackgroundError
from vhcap.stages.segment import SegmentError, SegmentParams, load_params
from vhcap.stages.shadow import SHADOW_METHODS

log = logging.getLogger("vhcap.client")


def _list(text: str) -> list[str]:
    return [t.strip() for t in text.split(",") if t.strip()]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="vhcap-client",
        description=(
            "Camera client for one capture PC: on every trigger from vhcap-server it grabs its cameras, cuts the "
            "person's silhouette out of each view (cast shadows removed), carves its partial voxel hull, tracks head, "
            "hands and feet by skin colour (--track), and sends the run-length-encoded hull and the 2D features back."
        ),
        epilog="examples:\n"
               "  vhcap-client --cams 0,1 --calib rig.toml --server tcp://192.0.2.10:5555 --background bg0.avi,bg1.avi\n"
               "  vhcap-client --cams rtsp://cam-a/stream,rtsp://cam-b/stream --views cam_2,cam_3 --calib rig.toml\n"
               "  vhcap-client --take take --views cam_0,cam_1 --track     (a recorded or synthetic take's videos)",
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--cams", type=_list, default=None,
                   help="OpenCV sources, comma-separated: device indices (0,1), video files or stream URLs")
    p.add_argument("--views", type=_list, default=None,
                   help="the rig cameras these sources are (default: cam_<index> for devices, the file stem for files)")
    p.add_argument("--calib", type=Path, help="rig.toml of the studio")
    p.add_argument("--take", type=Path, default=None,
                   help="read a take folder: --calib TAKE/rig.toml, --cams and --background from its videos")
    p.add_argument("--server", default="tcp://127.0.0.1:5555", help="server address (default: tcp://127.0.0.1:5555)")
    p.add_argument("--background", type=_list, default=None,
                   help="per view, a video or image folder of the empty studio, or a saved model (.npz); without it "
                        "the client learns the background from each camera's first frames")
    p.add_argument("--background-frames", type=int, default=30,
                   help="frames to learn the background from when --background is not given (default: 30)")
    p.add_argument("--track", action="store_true", help="track head, hands and feet in these views")
    p.add_argument("--size", type=console.pair_arg("WIDTHxHEIGHT", "640x480"), default=None,
                   help="ask live cameras for this mode, e.g. 640x480")
    p.add_argument("--fps", type=float, default=None, help="ask live cameras for this frame rate")
    p.add_argument("--name", default=None, help="client name (default: HOST-VIEW+VIEW)")
    p.add_argument("--keys", type=Path, default=None, metavar="DIR",
                   help="CURVE keys from `vhcap keys` (server/server.key and clients/<name>.key_secret)")
    p.add_argument("--key-name", default=None, help="this client's key in DIR/clients (default: the only one)")
    p.add_argument("--segment-config", type=Path, default=None, help="TOML with a [segment] table of thresholds")
    p.add_argument("--shadows", choices=SHADOW_METHODS, default=None,
                   help="how a cast shadow is told from dark or grey cloth: 'paper' (hue and brightness) or 'views' "
                        "(also the floor point behind the pixel as this client's other camera sees it); default: the "
                        "--segment-config's, else views")
    p.add_argument("--wait", type=float, default=60.0, metavar="SECONDS",
                   help="give up when the server has been unreachable this long at the start (default: 60; the "
                        "client may start before its server). A server that is reachable but busy is always waited "
                        "for; during a capture the client stops once the server has been unreachable for 30 s")
    p.add_argument("--loop", action="store_true", help="video files: play them again from the start at their end")
    p.add_argument("--sent-log", type=Path, default=None, metavar="FILE",
                   help="append 'SESSION FRAME' for every result sent (to find frames lost between client and server)")
    p.add_argument("-v", "--verbose", action="store_true")
    return p


def _default_view(source) -> str:
    if isinstance(source, int):
        return f"cam_{source}"
    if "://" in source:
        raise ValueError(f"{source}: give --views for stream URLs (which rig camera is it?)")
    return Path(source).stem


def _background(spec: str | None, source, view: str, n_frames: int):
    if spec is None:
        log.warning("camera %s: no --background given; learning the empty studio from its first %d frames "
                    "(keep the studio empty until the capture starts)", view, n_frames)
        return bg.background_from_source(source, camera=view, n_frames=n_frames)
    path = Path(spec)
    if path.suffix == ".npz":
        return bg.load_background(path)
    if path.is_dir():
        images = sorted(q for q in path.iterdir() if q.suffix.lower() in (".png", ".jpg", ".jpeg", ".bmp", ".tif"))
        return bg.background_from_images(images, camera=view)
    return bg.background_from_video(path, camera=view)


@console.guarded
def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    console.setup_logging(args.verbose)

    try:
        if args.take is not None:
            take = Take(args.take)
            views = args.views or list(take.rig.names)
            calib = args.calib or args.take / "rig.toml"
            cams = args.cams or [str(take.video_path(v)) for v in views]
            backgrounds = args.background or [str(take.background_path(v)) for v in views]
        else:
            if args.cams is None or args.calib is None:
                return console.fail("give --cams and --calib (or --take)")
            calib, cams, backgrounds = args.calib, args.cams, args.background
            views = args.views
        sources = [parse_source(c) for c in cams]
        views = views or [_default_view(s) for s in sources]
        if len(views) != len(sources):
            return console.fail(f"{len(sources)} sources in --cams but {len(views)} names in --views")
        if backgrounds is not None and len(backgrounds) != len(sources):
            return console.fail(f"{len(sources)} sources in --cams but {len(backgrounds)} in --background")
        rig = load_rig(calib, placed=True)
        unknown = [v for v in views if v not in rig.names]
        if unknown:
            return console.fail(f"{calib} has no camera {', '.join(unknown)} (it has {', '.join(rig.names)})")
        params = load_params(args.segment_config) if args.segment_config else None
        if args.shadows is not None:
            params = replace(params if params is not None else SegmentParams(), shadows=args.shadows)
        models = [_background(backgrounds[i] if backgrounds else None, s, v, args.background_frames)
                  for i, (s, v) in enumerate(zip(sources, views))]
        frame_sources = [FrameSource(s, name=v, size=args.size, fps=args.fps) for s, v in zip(sources, views)]
        for fs, v in zip(frame_sources, views):
            w, h, fps = fs.mode
            if not fs.is_file:
                log.info("camera %s: the device delivers %dx%d at %.1f fps", v, w, h, fps)
            if (w, h) != tuple(rig[v].size):
                return console.fail(f"camera {v}: the source gives {w}x{h} images, {calib} says "
                                    f"{rig[v].size[0]}x{rig[v].size[1]}")
        tracker_factory = None
        if args.track:
            tracker_factory = make_tracker_factory()
        name = args.name or f"{socket.gethostname()}-{'+'.join(views)}"
        sent = run_client(rig, views, frame_sources, models, ClientSettings(
            name=name, server=args.server, wait=args.wait, keys=args.keys, key_name=args.key_name, loop=args.loop,
            sent_log=str(args.sent_log) if args.sent_log else None),
                          params=params, tracker_factory=tracker_factory)
    except Refused as exc:
        return console.fail(str(exc))
    except (BackgroundError, RigError, SegmentError, VideoError, WireError, TimeoutError, ValueError) as exc:
        return console.fail(str(exc))
    except KeyboardInterrupt:
        return 130
    console.say(f"client {name}: sent {sent} frames")
    return 0


if __name__ == "__main__":
    sys.exit(main())
