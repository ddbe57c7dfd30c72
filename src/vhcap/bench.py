"""``vhcap bench STAGE``: measured speed of each stage, as a table or JSON rows.

Every figure is measured in the run that prints it, with its baseline (where there is one) measured in the same run
on the same data, since these machines are shared and noisy: compare ratios, not absolute times across runs.
"""

from __future__ import annotations

import time
from typing import Callable

import numpy as np

from vhcap.console import Row


def best_ms(fn: Callable[[], object], *, repeat: int = 5, min_time: float = 0.2) -> float:
    """Best-of-``repeat`` milliseconds per call, each round running ``fn`` for at least ``min_time`` seconds."""
    fn()  # warm up (numba compilation, caches)
    best = float("inf")
    for _ in range(repeat):
        n, t0 = 0, time.perf_counter()
        while True:
            fn()
            n += 1
            elapsed = time.perf_counter() - t0
            if elapsed >= min_time:
                break
        best = min(best, elapsed / n)
    return best * 1e3


def bench_synth() -> list[Row]:
    """Rendering one camera's frame of the synthetic studio (body + shadows; the room is traced once per take)."""
    from vhcap.synth.body import BodyShape, dress
    from vhcap.synth.motions import procedural_motion
    from vhcap.synth.render import Light, render_body
    from vhcap.synth.studio import studio_rig, trace_studio

    rows = []
    shape, light = BodyShape(), Light()
    pose = procedural_motion("wave", 30.0, 20, shape)[10]
    prims = dress(pose, shape)
    for w, h in ((320, 240), (640, 480)):
        t0 = time.perf_counter()
        view = trace_studio(studio_rig((w, h), 4), light)[0]
        trace_ms = (time.perf_counter() - t0) * 1e3 / 4
        image, label = np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.uint8)

        def render() -> None:
            render_body(view, prims.capsules, prims.capsule_albedo, prims.capsule_part, prims.ellipsoids,
                        prims.ellipsoid_albedo, prims.ellipsoid_part, light, out_image=image, out_label=label)

        rows.append(Row(f"synth_render_ms_{w}x{h}", best_ms(render), "ms", "one camera, one frame"))
        rows.append(Row(f"synth_trace_room_ms_{w}x{h}", trace_ms, "ms", "one camera, once per take"))
    return rows


def bench_calib() -> list[Row]:
    """Projecting points through a distorted camera: ours against cv2.projectPoints on the same points."""
    import cv2

    from vhcap.synth.studio import studio_rig

    cam = studio_rig((640, 480), 4)[0]
    rng = np.random.default_rng(0)
    points = rng.uniform([-1.2, -1.2, 0.0], [1.2, 1.2, 2.2], size=(100_000, 3))
    ours = best_ms(lambda: cam.project(points))
    theirs = best_ms(lambda: cv2.projectPoints(points, cam.rotation, cam.translation, cam.matrix, cam.distortions))
    uv = cam.project(points[:10_000])
    undist = best_ms(lambda: cam.undistort(uv))
    return [
        Row("project_ms_100k", ours, "ms"),
        Row("cv2_project_ms_100k", theirs, "ms"),
        Row("project_speedup_vs_cv2", theirs / ours, "x"),
        Row("undistort_ms_10k", undist, "ms"),
    ]


STAGES: dict[str, Callable[[], list[Row]]] = {"synth": bench_synth, "calib": bench_calib}
