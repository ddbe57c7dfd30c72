"""``vhcap demo``: the whole live system on the built-in synthetic take, with fps and accuracy at the end."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
import time
from dataclasses import asdict
from pathlib import Path

from vhcap import JOINT_NAMES, console
from vhcap.formats.grid import STUDIO_BOX_LOWER, STUDIO_BOX_UPPER
from vhcap.formats.recording import read_recording
from vhcap.formats.take import Take, TakeError
from vhcap.synth.studio import TakeSettings, make_take, settings_dict, studio_version
from vhcap.tools.evaluate import score_recording
from vhcap.tools.live import capture_take

log = logging.getLogger(__name__)


def ensure_take(path: Path, settings) -> Path:
    """Reuse the take at ``path`` if it was rendered with ``settings`` by today's studio code, else render it."""
    wanted = settings_dict(settings)
    marker = path / "studio_version.txt"  # the studio code the take was rendered with
    try:
        have = json.loads(str(Take(path).truth["settings"]))
        same_studio = marker.is_file() and marker.read_text().strip() == studio_version()
        if have == json.loads(json.dumps(wanted)) and same_studio:
            log.info("reusing the synthetic take in %s", path)
            return path
        if have == json.loads(json.dumps(wanted)):
            log.info("the synthetic take in %s was rendered by another version of the studio; rendering it again",
                     path)
    except (TakeError, KeyError, ValueError):
        pass
    take = make_take(path, settings, progress=console.Progress(f"rendering {path}"))
    marker.write_text(studio_version() + "\n")
    return take


def run_demo(out: Path, *, motion: str = "mix", size: tuple[int, int] = (320, 240), grid: int = 64,
             frames: int | None = None, rerun_save: bool = True) -> list[console.Row]:
    out.mkdir(parents=True, exist_ok=True)
    take = ensure_take(out / "take", TakeSettings(motion=motion, size=size, frames=frames))
    record = out / "recording.npz"
    for stale in (record, Path(str(record) + ".journal")):
        if stale.is_file():
            stale.unlink()

    # the box vhcap eval scores hulls in, so that the live and offline figures compare
    server_args = ["--grid", str(grid), "--fit",
                   "--bounds=" + ",".join(str(v) for v in (*STUDIO_BOX_LOWER, *STUDIO_BOX_UPPER))]
    if rerun_save:
        server_args += ["--save", str(out / "capture.rrd")]
    console.say(f"capturing {take} with vhcap-server and two vhcap-client processes on 127.0.0.1 ...")
    t0 = time.perf_counter()
    summary = capture_take(take, record, server_args=server_args, client_args=["--track"],
                           logs=out / "logs")
    console.say(f"recorded {summary['frames']} frames in {time.perf_counter() - t0:.1f} s "
                f"({summary['complete']} complete) at {summary['fps']:.1f} fps -> {record}")
    if rerun_save:
        console.say(f"rerun recording: {out / 'capture.rrd'} (open it with `rerun {out / 'capture.rrd'}`)")
    rows = [console.Row("capture_fps", float(summary["fps"]), "fps", "server and two clients on this machine")]
    if "fit" in summary["latency_ms"]:
        rows.append(console.Row("live_fit_ms", float(summary["latency_ms"]["fit"]), "ms",
                                "vhcap-server --fit: median per frame, after the body is estimated"))
    rows += score_recording(read_recording(record), Take(take))
    console.say(f"fitting the skeleton: vhcap-fit {record} --out {out / 'fit'}")
    fit = subprocess.run([sys.executable, "-m", "vhcap.fitter.cli", str(record), "--out", str(out / "fit")],
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    if fit.returncode != 0:
        raise RuntimeError(f"vhcap-fit failed:\n{fit.stdout[-3000:]}")
    rows += score_joints(out / "fit" / "joints.npz", Take(take))
    console.say(f"skeleton: {out / 'fit' / 'pose.bvh'}, {out / 'fit' / 'fit.rrd'}")
    (out / "demo.json").write_text(json.dumps([asdict(r) for r in rows], indent=1))
    return rows


def score_joints(joints_npz: Path, take) -> list[console.Row]:
    """Fitted joints (``joints.npz`` of vhcap-fit) against the truth, after the init pose, valid joints only."""
    import numpy as np


    with np.load(joints_npz) as npz:
        joints, valid = npz["joints"], npz["valid"]
    truth = take.truth
    start, n = truth.init_frames, min(len(joints), truth.n_frames)
    err = np.linalg.norm(joints[start:n] - truth.joints[start:n], axis=-1) * 100
    ok = valid[start:n] & np.isfinite(err)
    limbs = [JOINT_NAMES.index(j) for j in ("l_elbow", "r_elbow", "l_knee", "r_knee")]
    return [
        console.Row("live_mpjpe_cm", float(err[ok].mean()) if ok.any() else float("nan"), "cm",
                    "fitted joints vs truth, all 15, after the init pose"),
        console.Row("live_elbow_knee_err_cm", float(err[:, limbs][ok[:, limbs]].mean()) if ok[:, limbs].any()
                    else float("nan"), "cm"),
        console.Row("live_joints_valid", float(ok.mean()), "fraction"),
    ]
