"""``vhcap bench STAGE``: measured speed of each stage, as a table or JSON rows.

Every figure is measured in the run that prints it, with its baseline (where there is one) measured in the same run
on the same data, since these machines are shared and noisy: compare ratios, not absolute times across runs.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path
from typing import Callable

import numpy as np

from vhcap import CAMERA_FPS, PART_NAMES
from vhcap.console import Row
from vhcap.formats import rle
from vhcap.formats.grid import STUDIO_BOX_LOWER, STUDIO_BOX_UPPER, VoxelGrid
from vhcap.formats.keys import make_keys
from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.server.merge import LiveParts
from vhcap.stages.background import background_from_video
from vhcap.stages.carve import (
    HIERARCHICAL_VOXELS_PER_PIXEL,
    Carver,
    build_projection_tables,
    choose_method,
    projection_table,
)
from vhcap.stages.extremities import fit_extremity_model
from vhcap.stages.features import FeatureParams, FeatureTracker
from vhcap.stages.gvd import LABEL_BODY, decompose
from vhcap.stages.segment import Segmenter, SegmentParams, ViewsSegmenter
from vhcap.stages.shadow import FloorViews
from vhcap.stages.track import ViewTracker
from vhcap.stages.triangulate import triangulate
from vhcap.synth.appearance import WEBCAM, Appearance, CameraModel
from vhcap.synth.body import BodyShape, dress
from vhcap.synth.motions import procedural_motion, with_init
from vhcap.synth.render import LABEL_CLOTHES, Light, render_body, trace_room
from vhcap.synth.studio import (
    ROOM_HALF_SIZE,
    ROOM_HEIGHT,
    TakeSettings,
    cached_take,
    make_take,
    studio_albedo,
    studio_rig,
    trace_studio,
)
from vhcap.tools.evaluate import SilhouetteTally
from vhcap.tools.live import capture_take
from vhcap.tools.score_fit import bench_rows
from vhcap.tools.timing import best_ms


def bench_synth() -> list[Row]:
    """Rendering one camera's frame of the synthetic studio (body + shadows; the room is traced once per take)."""
    rows = []
    shape, light = BodyShape(), Light()
    pose = procedural_motion("wave", CAMERA_FPS, 20, shape)[10]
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


HULL_GRIDS = (32, 48, 64, 96, 128, 256)
HULL_SIZES = ((320, 240), (640, 480))


def bench_hull() -> list[Row]:
    """Carving, dense and hierarchical, at several grids, view counts and image sizes on one set of masks and
    cameras; the run-length wire format; and, on the same grid, masks and cameras, a vectorised NumPy carve and
    Open3D's ``VoxelGrid.carve_silhouette``."""
    rows: list[Row] = []
    keep: dict[str, object] = {}
    for size in HULL_SIZES:
        width, height = size
        rig = studio_rig(size, 4)
        masks = _hull_bench_masks(rig)
        times: dict[tuple[int, int, str], float] = {}
        for n in HULL_GRIDS:
            grid = VoxelGrid.studio(n)
            projection_table.cache_clear()  # measure the build, and keep memory bounded at 256^3
            t0 = time.perf_counter()
            tables = {4: build_projection_tables(rig.cameras, grid)}
            build_ms = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
            tables[4].hierarchy  # noqa: B018 - built on first use; timed here
            hierarchy_ms = (time.perf_counter() - t0) * 1e3
            tables[2] = build_projection_tables(rig.cameras[:2], grid)  # the front pair: a client's partial hull
            tag = f"{n}_4views_{width}x{height}"
            rows.append(Row(f"projection_build_ms_{tag}", build_ms, "ms",
                            f"tables + hierarchy ({hierarchy_ms:.0f} ms more), once per static rig"))
            rows.append(Row(f"projection_mbytes_{tag}", (tables[4].nbytes + tables[4].hierarchy_nbytes) / 1e6, "MB",
                            "int32 sample index per voxel and view, plus block rectangles"))
            out = np.empty(grid.shape, bool)
            for views in (2, 4):
                view_masks = np.ascontiguousarray(masks[:views])
                for method in ("dense", "hierarchical"):
                    carver = Carver(tables[views], method=method)
                    times[n, views, method] = best_ms(lambda: carver(view_masks, out=out), min_time=0.1)
                auto = choose_method(grid, size)
                tag = f"{n}_{views}views_{width}x{height}"
                rows.append(Row(f"carve_ms_{tag}", times[n, views, auto], "ms", f"auto = {auto}"))
                rows.append(Row(f"carve_dense_ms_{tag}", times[n, views, "dense"], "ms"))
                rows.append(Row(f"carve_hierarchical_ms_{tag}", times[n, views, "hierarchical"], "ms"))
            if n == 128 and size == (640, 480):
                keep.update(grid=grid, masks=masks, rig=rig, tables=tables,
                            carve_ms=times[n, 4, choose_method(grid, size)])
        faster = [n for n in HULL_GRIDS if times[n, 4, "hierarchical"] < times[n, 4, "dense"]]
        rows.append(Row(f"carve_crossover_n_4views_{width}x{height}", float(faster[0]) if faster else float("nan"),
                        "voxels per axis", f"smallest grid measured where hierarchical beats dense; auto switches "
                        f"at {HIERARCHICAL_VOXELS_PER_PIXEL} voxels per pixel = "
                        f"{(HIERARCHICAL_VOXELS_PER_PIXEL * width * height) ** (1 / 3):.0f}^3"))

    grid, masks, rig, tables = keep["grid"], keep["masks"], keep["rig"], keep["tables"]
    carve_ms = float(keep["carve_ms"])
    hull = Carver(tables[4])(masks)
    front = Carver(tables[2])(masks[:2])
    sides = Carver(build_projection_tables(rig.cameras[2:], grid))(masks[2:])
    encoded = rle.encode(hull, grid)
    partials = [rle.encode(front, grid), rle.encode(sides, grid)]
    merged_ok = (np.array_equal(rle.merge(partials, grid), hull)
                 and rle.merge_encoded(partials, grid) == rle.encode(hull, grid))
    encode_ms = best_ms(lambda: rle.encode(hull, grid))
    decode_ms = best_ms(lambda: rle.decode(encoded, grid))
    rows += [
        Row("rle_encode_ms_128", encode_ms, "ms", "the 4-view hull at 640x480"),
        Row("rle_decode_ms_128", decode_ms, "ms"),
        Row("rle_roundtrip_ms_128", encode_ms + decode_ms, "ms", "encode + decode"),
        Row("rle_bytes_128", float(len(encoded)), "bytes", f"{int(hull.sum())} occupied voxels"),
        Row("rle_bytes_ratio_128", len(encoded) / (grid.n_voxels / 8), "ratio", "encoded / bit-packed size"),
        Row("rle_merge_ms_128_2partials", best_ms(lambda: rle.merge_encoded(partials, grid)), "ms",
            f"the server's merge: check and AND two clients' 2-view partial hulls ({len(partials[0])} + "
            f"{len(partials[1])} bytes) on their runs, to the full hull's bytes; equal to the 4-view hull: "
            f"{'yes' if merged_ok else 'NO'}"),
        Row("rle_merge_dense_ms_128_2partials",
            best_ms(lambda: rle.encode(rle.merge(partials, grid), grid)), "ms",
            "the same through a dense 128^3 grid (decode, AND, encode): what the server did before"),
    ]

    numpy_hull = _hull_numpy_carve(masks, tables[4])
    numpy_ms = best_ms(lambda: _hull_numpy_carve(masks, tables[4]), repeat=3)
    rows += [
        Row("numpy_ms_128_4views_640x480", numpy_ms, "ms", "the same rule and tables, vectorised NumPy; equal to "
            f"ours: {'yes' if np.array_equal(numpy_hull, hull) else 'NO'}"),
        Row("speedup_vs_numpy_128", numpy_ms / carve_ms, "x"),
    ]
    rows += _hull_open3d_rows(masks, rig, carve_ms)
    return rows


def _hull_bench_masks(rig) -> np.ndarray:
    """True silhouettes (C, H, W) bool of one mid-motion pose, by casting each pixel centre's ray (no room shading)."""
    shape, light = BodyShape(), Light()
    prims = dress(procedural_motion("wave", CAMERA_FPS, 20, shape)[10], shape)
    masks = []
    for camera in rig.cameras:
        view = trace_room(camera, ROOM_HALF_SIZE, ROOM_HEIGHT, studio_albedo, light, offsets=np.zeros((1, 2)))
        width, height = camera.size
        image, label = np.zeros((height, width, 3), np.float32), np.zeros((height, width), np.uint8)
        render_body(view, prims.capsules, prims.capsule_albedo, prims.capsule_part, prims.ellipsoids,
                    prims.ellipsoid_albedo, prims.ellipsoid_part, light, out_image=image, out_label=label)
        masks.append(label >= LABEL_CLOTHES)
    return np.stack(masks)


def _hull_numpy_carve(masks: np.ndarray, tables) -> np.ndarray:
    """vhcap.stages.carve's rule (bilinear samples, then one gather per view) in plain vectorised NumPy: the baseline."""
    occupancy = np.ones(tables.grid.n_voxels, bool)
    for view in range(len(masks)):
        padded = np.pad(masks[view], 1)
        samples = padded[:-1, :-1] | padded[1:, :-1] | padded[:-1, 1:] | padded[1:, 1:]
        occupancy &= np.append(samples.ravel(), False)[tables.sample_index[view]]  # OUTSIDE (-1) reads False
    return occupancy.reshape(tables.grid.shape)


def _hull_open3d_rows(masks: np.ndarray, rig, carve_ms: float) -> list[Row]:
    """Open3D's VoxelGrid.carve_silhouette on the same masks and cameras, 128 voxels along x (cubic voxels)."""
    what = ("Open3D VoxelGrid.carve_silhouette, 4 views at 640x480: any-corner rule (a voxel stays when one of its "
            "8 corners falls in the mask), pinhole without distortion, float32 masks")
    try:
        import open3d as o3d
    except Exception as exc:  # ImportError, or a missing system library (libusb) raising OSError
        missing = (f"not measured: open3d cannot be imported here ({type(exc).__name__}: {exc}); "
                   "pip install vhcap[bench]")
        return [Row("open3d_ms_128_4views_640x480", float("nan"), "ms", missing),
                Row("speedup_vs_open3d_128", float("nan"), "x", missing)]
    lower, upper = np.array([-1.2, -1.2, 0.0]), np.array([1.2, 1.2, 2.2])
    voxel = 2.4 / 128
    images, parameters = [], []
    for view, camera in enumerate(rig.cameras):
        width, height = camera.size
        (fx, _, cx), (_, fy, cy) = camera.matrix[0], camera.matrix[1]
        parameter = o3d.camera.PinholeCameraParameters()
        parameter.intrinsic = o3d.camera.PinholeCameraIntrinsic(width, height, fx, fy, cx, cy)
        camera_from_world = np.eye(4)
        camera_from_world[:3, :3], camera_from_world[:3, 3] = camera.R, camera.translation
        parameter.extrinsic = camera_from_world
        parameters.append(parameter)
        images.append(o3d.geometry.Image(np.ascontiguousarray(masks[view], dtype=np.float32)))

    def dense():
        return o3d.geometry.VoxelGrid.create_dense(lower, np.zeros(3), voxel, *(upper - lower))

    best, kept = float("inf"), 0
    for _ in range(3):  # seconds per run: a fresh dense grid each time, its creation not timed
        voxel_grid = dense()
        t0 = time.perf_counter()
        for image, parameter in zip(images, parameters):
            voxel_grid.carve_silhouette(image, parameter, keep_voxels_outside_image=False)
        best = min(best, (time.perf_counter() - t0) * 1e3)
        kept = len(voxel_grid.get_voxels())
    dims = np.round((upper - lower) / voxel).astype(int)
    note = f"{what}; {dims[0]}x{dims[1]}x{dims[2]} voxels of {voxel * 1e3:.2f} mm, {kept} kept; best of 3"
    return [Row("open3d_ms_128_4views_640x480", best, "ms", note),
            Row("speedup_vs_open3d_128", best / carve_ms, "x", "Open3D time / ours (carve_ms_128_4views_640x480)")]


def bench_fit() -> list[Row]:
    """The skeleton fitter per frame: layer 1, layer 2 (256 samples, 15 steps), the torso search, the whole fit."""
    return bench_rows()


def bench_segment() -> list[Row]:
    """Silhouettes: ours (vhcap.stages.segment, defaults) against OpenCV's MOG2 with shadow detection, on the same frames.

    The frames are a small synthetic take rendered here (two cameras, 12 poses of the built-in mix, MJPG like every
    take), at 320x240 and 640x480, once with the studio's camera and once with a webcam's (``_webcam`` rows: mains
    flicker, exposure and white-balance jitter, chroma noise, vignetting, inter-frame compression). MOG2 first
    learns from the same 30 empty-studio frames our model is built from. Times are per frame per camera on one
    thread (numba's kernels are serial; cv2 and MOG2 are set to one thread), plus MOG2 and our full pipeline on all
    threads, and the views' shadow test over the pair (``segment_views_*``,
    :class:`vhcap.stages.segment.ViewsSegmenter`); quality is scored as ``vhcap eval`` does.
    """
    from pathlib import Path

    import cv2


    rows: list[Row] = []
    threads = cv2.getNumThreads()
    cases = [((w, h), suffix, camera) for suffix, camera in (("", CameraModel()), ("_webcam", WEBCAM))
             for w, h in ((320, 240), (640, 480))]
    try:
        for (w, h), suffix, camera in cases:
            size = f"{w}x{h}{suffix}"
            with tempfile.TemporaryDirectory(prefix="vhcap-bench-segment-") as tmp:
                settings = TakeSettings(motion="mix", size=(w, h), fps=2.0, frames=12, n_cameras=2,
                                        init_seconds=0.1, background_frames=30,
                                        appearance=Appearance(camera=camera))
                take = Take(make_take(Path(tmp) / "take", settings))
                names = list(take.rig.names)
                backgrounds = [read_video(take.background_path(n)) for n in names]
                videos = [read_video(take.video_path(n)) for n in names]
                models = [background_from_video(take.background_path(n), camera=n) for n in names]
                truth = take.truth  # read while the folder exists
            n_frames = min(len(v) for v in videos)

            def mog2(c: int):
                sub = cv2.createBackgroundSubtractorMOG2(detectShadows=True)
                for frame in backgrounds[c]:
                    sub.apply(frame)
                return sub

            ours_tally, mog_tally = SilhouetteTally.empty(), SilhouetteTally.empty()
            segmenters = [Segmenter(m, SegmentParams(shadows="paper")) for m in models]
            subtractors = [mog2(c) for c in range(len(names))]
            mog_out = np.empty((h, w), np.uint8)
            for f in range(n_frames):
                ours = np.stack([s.segment(v[f]) for s, v in zip(segmenters, videos)])
                theirs = np.stack([sub.apply(v[f], mog_out) == 255 for sub, v in zip(subtractors, videos)])
                true_masks, true_shadows = truth.silhouettes(f), truth.shadows(f)
                ours_tally.add(ours, true_masks, true_shadows)
                mog_tally.add(theirs, true_masks, true_shadows)

            views_tally = SilhouetteTally.empty()
            pair = ViewsSegmenter([Segmenter(m, SegmentParams(shadows="views")) for m in models],
                                  FloorViews.of(take.rig.cameras))
            pair_out = np.empty((len(names), h, w), np.uint8)
            for f in range(n_frames):
                pair.segment([v[f] for v in videos], out=pair_out)
                views_tally.add(pair_out, truth.silhouettes(f), truth.shadows(f))
            step_pair = [0]

            def pair_frames() -> list[np.ndarray]:
                step_pair[0] += 1
                return [v[step_pair[0] % n_frames] for v in videos]

            frames = list(videos[0][:n_frames])  # one camera's frames through that camera's model
            seg = Segmenter(models[0], SegmentParams(shadows="paper"))
            out = np.empty((h, w), np.uint8)
            sub = mog2(0)
            step = [0]

            def next_frame() -> np.ndarray:
                step[0] += 1
                return frames[step[0] % len(frames)]

            cv2.setNumThreads(1)
            ours_ms = best_ms(lambda: seg.segment(next_frame(), out=out))
            views_pair_ms = best_ms(lambda: pair.segment(pair_frames(), out=pair_out))
            views_ms = views_pair_ms / len(names)
            classify_ms = best_ms(lambda: seg.classify(next_frame(), out=out))
            mog_ms = best_ms(lambda: sub.apply(next_frame(), mog_out))
            cv2.setNumThreads(threads)
            ours_all_ms = best_ms(lambda: seg.segment(next_frame(), out=out))
            mog_all_ms = best_ms(lambda: sub.apply(next_frame(), mog_out))

            rows += [
                Row(f"segment_ms_{size}", ours_ms, "ms", "per frame per camera, one thread, whole pipeline"),
                Row(f"segment_classify_ms_{size}", classify_ms, "ms", "classification only (no cleanup), one thread"),
                Row(f"segment_views_ms_{size}", views_ms, "ms",
                    "per camera, the views' shadow test over a pair of cameras, one thread"),
                Row(f"segment_views_pair_ms_{size}", views_pair_ms, "ms",
                    "a client's pair of cameras, the views' shadow test, one thread"),
                Row(f"mog2_ms_{size}", mog_ms, "ms", "cv2 MOG2 with shadow detection, one thread"),
                Row(f"speedup_vs_mog2_{size}", mog_ms / ours_ms, "x", "one thread each"),
                Row(f"speedup_views_vs_mog2_{size}", mog_ms / views_ms, "x",
                    "MOG2 per camera / the views' test per camera, one thread each"),
                Row(f"segment_ms_{size}_all_threads", ours_all_ms, "ms", f"cv2 on {threads} threads"),
                Row(f"mog2_ms_{size}_all_threads", mog_all_ms, "ms", f"cv2 on {threads} threads"),
            ]
            rows += ours_tally.rows(prefix="segment_", suffix=f"_{size}",
                                    note=f"{n_frames} frames x {len(names)} cameras")
            rows += views_tally.rows(prefix="segment_views_", suffix=f"_{size}", note="the views' shadow test")
            rows += mog_tally.rows(prefix="mog2_", suffix=f"_{size}", note="the same frames")
    finally:
        cv2.setNumThreads(threads)
    return rows


def bench_track(*, sizes=((320, 240), (640, 480)), n_frames: int = 12) -> list[Row]:
    """``vhcap bench track``: 2D tracking of the five parts in both front views per frame, and the GVD
    decomposition, on frames of the synthetic studio rendered here (waving after the init pose)."""

    shape, light = BodyShape(), Light()
    fps = CAMERA_FPS
    poses, n_init = with_init(procedural_motion("wave", fps, 60, shape), fps, shape, init_seconds=0.1,
                              blend_seconds=0.5)
    picked = [0] + list(range(n_init + 15, n_init + 15 + n_frames))
    rng = np.random.default_rng(0)
    rows = []
    for w, h in sizes:
        rig = studio_rig((w, h), 2)
        views = trace_studio(rig, light)
        frames = np.zeros((len(picked), 2, h, w, 3), np.uint8)
        masks = np.zeros((len(picked), 2, h, w), np.uint8)
        image, label = np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.uint8)
        for i, f in enumerate(picked):
            prims = dress(poses[f], shape)
            for c, view in enumerate(views):
                render_body(view, prims.capsules, prims.capsule_albedo, prims.capsule_part, prims.ellipsoids,
                            prims.ellipsoid_albedo, prims.ellipsoid_part, light, out_image=image, out_label=label)
                noisy = image * 255.0 + rng.normal(0.0, 1.5, image.shape)
                frames[i, c] = np.clip(noisy + 0.5, 0, 255).astype(np.uint8)
                masks[i, c] = label >= LABEL_CLOTHES
        rows.append(Row(f"gvd_ms_{w}x{h}" if (w, h) != (320, 240) else "gvd_ms",
                        best_ms(lambda: decompose(masks[0, 0], camera=rig.names[0]), repeat=3, min_time=0.1), "ms",
                        f"one front view's init silhouette at {w}x{h}"))
        tracker = FeatureTracker(list(rig.cameras), fps=fps, params=FeatureParams(use_side_views=False))
        tracker.initialise([list(frames[0])], [list(masks[0])])
        view_trackers = [t for t in tracker.trackers if t is not None]
        # Forth and back through the frames, so that the motion stays continuous between rounds.
        order = list(range(1, len(picked))) + list(range(len(picked) - 2, 0, -1))

        def stepper(trackers, frames=frames, masks=masks, order=order) -> Callable[[], None]:
            """One frame of ``trackers`` (one per front view) a call."""
            state = {"i": 0}

            def one_frame() -> None:
                f = order[state["i"] % len(order)]
                state["i"] += 1
                for c, vt in enumerate(trackers):
                    vt.update(frames[f, c], masks[f, c])

            return one_frame

        rows.append(Row(f"track_ms_{w}x{h}", best_ms(stepper(view_trackers), repeat=5, min_time=0.2), "ms",
                        "five parts in both front views: probability image + CamShift + loss checks"))
        # The same views where colour cannot decide: the parts as the silhouette's extremities.
        geometric = []
        for c, dec in enumerate(tracker.init.decompositions):
            parts = np.stack([dec.labels == k for k in range(len(PART_NAMES))])
            model = fit_extremity_model([masks[0, c]], [parts], [dec.labels == LABEL_BODY], camera=rig.names[c])
            geometric.append(ViewTracker(rig.names[c], model, dec.part_boxes, person_height_px=dec.height_px,
                                         image_size=(w, h)))
        rows.append(Row(f"track_ms_{w}x{h}_geometry", best_ms(stepper(geometric), repeat=5, min_time=0.2), "ms",
                        "the same on the silhouettes' extremities (clothes of the skin's colour)"))
        pixels = np.stack([tracker.init.decompositions[0].part_centroids_uv,
                           tracker.init.decompositions[1].part_centroids_uv])
        cams = [rig.cameras[0], rig.cameras[1]]
        rows.append(Row(f"triangulate_ms_{w}x{h}", best_ms(lambda: triangulate(pixels, cams), repeat=3, min_time=0.1),
                        "ms", "five parts from two views, DLT + Gauss-Newton"))
        rows.append(Row(f"parts3d_ms_{w}x{h}", best_ms(_parts3d_frame(rig, fps), repeat=3, min_time=0.2), "ms",
                        "the 3D half (vhcap-server's, and the offline tracker's): four views' parts -> swap check, "
                        "triangulation, filter, centres, corrections"))
    return rows


def _parts3d_frame(rig, fps: float) -> Callable[[], None]:
    """One frame of :class:`vhcap.server.merge.LiveParts` on four views' projections of a standing person, a little
    noisy (every part elongated, so that the axes are worked out too), forth and back through a slow sway."""
    cams = list(rig.cameras)
    parts = LiveParts(cams, fps=fps)
    points = np.array([[0.0, 0.0, 1.6], [0.7, 0.0, 1.4], [-0.7, 0.0, 1.4], [0.1, 0.0, 0.1], [-0.1, 0.0, 0.1]])
    rng = np.random.default_rng(0)
    frames = [np.stack([c.project(points + 0.01 * np.sin(f / 10)) for c in cams])
              + rng.normal(0.0, 0.5, (len(cams), 5, 2)) for f in range(40)]
    confidence = np.ones((len(cams), 5))
    axes, elongation = np.tile([0.6, 0.8], (len(cams), 5, 1)), np.full((len(cams), 5), 1.6)
    state = {"i": 0}

    def one_frame() -> None:
        i = state["i"]
        state["i"] += 1
        parts.solve(frames[i % len(frames)], confidence, axes, elongation, frame=i)

    return one_frame


#: Client stages (their own timings) and server stages, in pipeline order, for the latency rows.
CLIENT_STAGES = ("decode", "segment", "carve", "track", "encode")
SERVER_STAGES = ("merge", "parts", "record", "view")


#: The captures of ``vhcap bench capture``: (image size, grid, cameras, row suffix). The first two are the live targets;
#: the others show how the cost grows with the grid and with the cameras (four clients of two views each), all the
#: processes sharing this one machine's cores.
CAPTURES = (((320, 240), 64, 4, ""), ((640, 480), 128, 4, "_640x480"), ((640, 480), 256, 4, "_640x480_256"),
            ((320, 240), 64, 8, "_8cams"))


def bench_capture(*, frames: int = 150, captures=CAPTURES) -> list[Row]:
    """Sustained fps of the whole live system (server + two clients, four views from video files) and per-stage
    latency, as a user runs it: the views are a webcam's (:data:`vhcap.synth.appearance.WEBCAM`: mains flicker,
    exposure and white-balance jitter, chroma noise, vignetting, inter-frame compression), the clients and the server
    warm their kernels up before the first trigger (not counted), the live view saves an .rrd."""
    bounds = ",".join(str(v) for v in (*STUDIO_BOX_LOWER, *STUDIO_BOX_UPPER))
    rows = []

    def server_args(grid: int, tmp: str, *extra: str) -> list[str]:
        """The server's arguments for a capture at ``grid``^3 into ``tmp``, its view saved as an .rrd."""
        return ["--grid", str(grid), f"--bounds={bounds}", "--save", f"{tmp}/view.rrd", *extra]

    for (w, h), n, cameras, suffix in captures:
        take = cached_take(TakeSettings(motion="mix", size=(w, h), frames=frames, n_cameras=cameras,
                                        appearance=Appearance(camera=WEBCAM)))
        with tempfile.TemporaryDirectory() as tmp:
            summary = capture_take(take, Path(tmp) / "rec.npz", client_args=["--track"],
                                   server_args=server_args(n, tmp))
        clients = cameras // 2
        name = f"capture_fps_{w}x{h}_{n}" + ("_8cams" if cameras == 8 else "")
        rows.append(Row(name, summary["fps"], "fps",
                        f"{summary['frames']} frames, {summary['complete']} complete; {clients} clients of two webcam "
                        f"views and the server on this machine"))
        lat = summary["latency_ms"]
        client_ms = sum(lat.get(s, 0.0) for s in CLIENT_STAGES)
        for stage in CLIENT_STAGES + SERVER_STAGES:
            if stage in lat:
                rows.append(Row(f"latency_ms_{stage}{suffix}", lat[stage], "ms", "median per frame" +
                                (" per client" if stage in CLIENT_STAGES else "")))
        if "round_trip" in lat:
            rows.append(Row(f"latency_ms_transport{suffix}", max(0.0, lat["round_trip"] - client_ms), "ms",
                            "trigger to result, less the client's own work"))
        if (w, h, n, cameras) == (320, 240, 64, 4):  # the same capture authenticated and encrypted: what CURVE costs
            with tempfile.TemporaryDirectory() as tmp:
                make_keys(Path(tmp) / "keys", 2)
                keys = str(Path(tmp) / "keys")
                curve = capture_take(take, Path(tmp) / "rec.npz", client_views=[["cam_0", "cam_1"], ["cam_2", "cam_3"]],
                                     client_args=["--track", "--keys", keys], per_client_args=[
                                         ["--key-name", "client_0"], ["--key-name", "client_1"]],
                                     server_args=server_args(n, tmp, "--keys", keys))
            rows.append(Row(f"capture_fps_{w}x{h}_{n}_curve", curve["fps"], "fps",
                            f"the same with --keys (CURVE); {curve['complete']} of {curve['frames']} complete"))
            # The same with the live skeleton (vhcap-server --fit, on its own thread): what the live fit costs.
            with tempfile.TemporaryDirectory() as tmp:
                fitted = capture_take(take, Path(tmp) / "rec.npz", client_args=["--track"],
                                      server_args=server_args(n, tmp, "--fit"))
            rows.append(Row(f"capture_fps_{w}x{h}_{n}_fit", fitted["fps"], "fps",
                            f"the same with --fit; {fitted['complete']} of {fitted['frames']} complete"))
            if "fit" in fitted["latency_ms"]:
                rows.append(Row("latency_ms_fit", fitted["latency_ms"]["fit"], "ms",
                                "median per fitted frame, on the live fit's thread"))
    return rows


STAGES: dict[str, Callable[[], list[Row]]] = {"synth": bench_synth, "calib": bench_calib, "segment": bench_segment,
                                              "hull": bench_hull, "track": bench_track, "fit": bench_fit,
                                              "capture": bench_capture}
