"""The appearance matrix: each option changes what it should, the default is the studio as it was, and the renderer's
new features (several lamps, stripes, hair) agree with a slow ray cast."""

from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, replace

import cv2
import numpy as np
import pytest

from vhcap import JOINT_NAMES, PART_NAMES
from vhcap.calib import Camera
from vhcap.formats.take import Take
from vhcap.formats.video import read_video
from vhcap.synth import cli as synth_cli
from vhcap.synth import motions
from vhcap.synth.appearance import (
    CLOTH_BGR,
    CODECS,
    FLOORS,
    HAIR_STYLES,
    LAMP_POSITIONS,
    MATRIX,
    MATRIX_NOTES,
    SKIN_TONES,
    WEBCAM,
    Appearance,
    CameraModel,
    Lighting,
    Look,
    matrix_settings,
)
from vhcap.synth.body import BodyShape, dress, inside_body
from vhcap.synth.render import (
    LABEL_CLOTHES,
    LABEL_SHADOW,
    LABEL_SKIN0,
    STRIPE_PERIOD,
    Light,
    render_body,
    trace_room,
)
from vhcap.synth.studio import (
    ROOM_HALF_SIZE,
    ROOM_HEIGHT,
    WALL_BASE,
    CameraEffects,
    TakeSettings,
    look_clothing,
    make_take,
    studio_albedo,
)

SHAPE = BodyShape()
HEAD = LABEL_SKIN0 + PART_NAMES.index("head")


def _tiny(**changes) -> TakeSettings:
    base = TakeSettings(motion="wave", size=(64, 48), fps=10.0, frames=3, background_frames=3, init_seconds=0.2, seed=3)
    return replace(base, **changes)


STUDIO_LOOK, STUDIO_LAMPS = Look(), (Light(),)


def _render(camera: Camera, look: Look = STUDIO_LOOK, lights=STUDIO_LAMPS, pose=None, floor: str = "tiles",
            offsets=None):
    """One frame of ``camera``: (radiance (H, W, 3), labels (H, W), primitives)."""
    kwargs = {} if offsets is None else {"offsets": offsets}
    view = trace_room(camera, ROOM_HALF_SIZE, ROOM_HEIGHT, lambda s, p: studio_albedo(s, p, floor=floor), lights,
                      **kwargs)
    prims = dress(motions.init_pose(SHAPE) if pose is None else pose, SHAPE, look_clothing(look))
    w, h = camera.size
    image, label = np.zeros((h, w, 3), np.float32), np.zeros((h, w), np.uint8)
    render_body(view, prims.capsules, prims.capsule_albedo, prims.capsule_part, prims.ellipsoids,
                prims.ellipsoid_albedo, prims.ellipsoid_part, lights, out_image=image, out_label=label,
                capsule_stripe_albedo=prims.capsule_stripe_albedo, capsule_striped=prims.capsule_striped,
                ellipsoid_stripe_albedo=prims.ellipsoid_stripe_albedo, ellipsoid_striped=prims.ellipsoid_striped)
    return image, label, prims


FRONT = Camera.look_at("front", (64, 48), fov_deg=45.0, eye=(0.0, -3.0, 1.1), target=(0.0, 0.0, 0.95))


# --- the default is the studio as it was -----------------------------------------------------------------------------

def test_default_appearance_renders_the_studio_as_before(tmp_path):
    """Pinned from the renderer before the appearance matrix existed (commit fe3bc0a), same settings and seed."""
    take = Take(make_take(tmp_path / "t", _tiny()))
    truth = take.truth
    digest = hashlib.sha256()
    for key in ("silhouettes", "shadows", "part_masks"):
        digest.update(np.ascontiguousarray(truth[key]).tobytes())
    assert digest.hexdigest()[:16] == "6e334b7df144b21f"
    pinned = {  # camera: (mean BGR of the last frame, mean of the background, the centre pixel of the last frame)
        "cam_0": ((98.738, 103.241, 101.858), (100.545, 105.377, 105.151), (23, 49, 24)),
        "cam_1": ((99.718, 105.251, 104.325), (101.233, 107.331, 107.638), (45, 65, 40)),
        "cam_2": ((98.026, 104.773, 101.672), (102.176, 109.284, 106.165), (45, 56, 51)),
        "cam_3": ((97.0, 106.795, 109.297), (99.031, 108.75, 112.184), (37, 57, 38)),
    }
    for cam, (frame_mean, background_mean, centre) in pinned.items():
        video = read_video(take.video_path(cam))
        background = read_video(take.background_path(cam))
        assert take.video_path(cam).suffix == ".avi"
        # the same noise draws and the same JPEG codec: equal to well under a level (a decoder build may differ by 1)
        np.testing.assert_allclose(video[-1].mean(axis=(0, 1)), frame_mean, atol=0.05)
        np.testing.assert_allclose(background.mean(axis=(0, 1, 2)), background_mean, atol=0.05)
        np.testing.assert_allclose(video[-1, 24, 32], centre, atol=1)
    assert json.loads(str(truth["settings"]))["appearance"] == asdict(Appearance())


def test_default_lighting_keeps_an_explicit_lamp():
    lamp = Light(position=(1.0, -1.0, 2.5), intensity=0.6)
    assert Lighting().lamps(lamp) == (lamp,)
    dim = Lighting(level=0.5, direction="overhead", second_lamp=True).lamps(lamp)
    assert dim[0].position == LAMP_POSITIONS["overhead"] and dim[0].intensity == pytest.approx(0.3)
    assert dim[0].ambient == pytest.approx(0.5 * lamp.ambient) and dim[1].ambient == 0.0
    assert dim[1].intensity < dim[0].intensity


# --- the person ------------------------------------------------------------------------------------------------------

def test_black_trousers_make_only_the_trouser_pixels_dark():
    studio, label_a, _ = _render(FRONT)
    black, label_b, _ = _render(FRONT, Look(trousers="black"))
    np.testing.assert_array_equal(label_a, label_b)  # the same geometry
    clothes = label_a == LABEL_CLOTHES
    changed = clothes & (np.abs(studio - black).max(axis=2) > 1e-4)
    rows = np.nonzero(changed.any(axis=1))[0]
    assert changed.sum() > 60
    pose = motions.init_pose(SHAPE)
    pelvis, neck = pose[JOINT_NAMES.index("pelvis")], pose[JOINT_NAMES.index("neck")]
    # the trousers end where the abdomen's ellipsoid does, 0.2 + 0.21 / 0.52 of the way up the torso
    waist_row = FRONT.project((pelvis + 0.61 * (neck - pelvis))[None])[0, 1]
    assert rows.min() >= waist_row - 1
    assert black[changed].mean() < 0.12 * studio[changed].mean() / 0.3  # albedo 0.035 against the green's ~0.3
    interior = changed & (cv2.erode(clothes.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0)  # no outline mixing
    assert interior.sum() > 20 and np.median(black[interior]) < 0.06  # a few interior pixels still touch the shirt
    near = cv2.dilate(changed.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0  # outline pixels mix in the trousers
    np.testing.assert_array_equal(studio[~near], black[~near])


def test_skin_tones_darken_the_skin_in_order():
    means = []
    for skin in ("I", "III", "VI"):
        image, label, _ = _render(FRONT, Look(skin=skin))
        means.append(image[label >= LABEL_SKIN0].mean())
    assert means[0] > means[1] > 3 * means[2]


def test_hair_removes_head_skin_seen_from_behind_but_keeps_the_face():
    behind = Camera.look_at("behind", (64, 48), fov_deg=12.0, eye=(0.0, 2.5, 2.2), target=(0.0, 0.0, 1.6))
    bare_back = _render(behind)[1]
    bare_front = _render(FRONT)[1]
    for hair, left_behind in (("short_dark", 0.35), ("long", 0.2), ("cap", 0.45)):
        back = _render(behind, Look(hair=hair))[1]
        _, front, prims = _render(FRONT, Look(hair=hair))
        assert (back == HEAD).sum() < left_behind * (bare_back == HEAD).sum(), hair
        assert (front == HEAD).sum() > 0.6 * (bare_front == HEAD).sum(), hair  # the face stays skin
        # hair is clothes: the silhouette grows (or stays), the skin never does
        assert (back >= LABEL_CLOTHES).sum() >= (bare_back >= LABEL_CLOTHES).sum()
        np.testing.assert_array_equal(prims.part_centres, dress(motions.init_pose(SHAPE), SHAPE).part_centres)


def test_stripes_alternate_the_shirt_with_the_second_colour():
    cam = Camera.look_at("chest", (48, 64), fov_deg=20.0, eye=(0.0, -2.5, 1.25), target=(0.0, 0.0, 1.25))
    image, label, _ = _render(cam, Look(shirt="red", shirt_pattern="stripes", stripe_colour="white"))
    column = image[:, 24][label[:, 24] == LABEL_CLOTHES]
    redness = column[:, 2] - column[:, 0]  # red stripes: R >> B; white: R ~ B
    red, white = redness > 0.2, np.abs(redness) < 0.08
    assert red.sum() > 5 and white.sum() > 5
    changes = np.count_nonzero(np.diff(red.astype(int)))
    # the chest spans about 0.35 m of the view's 64 rows: 0.35 / STRIPE_PERIOD ~ 7 bands, so about 6 changes
    assert 4 <= changes <= 10, changes


# --- lighting and floor ----------------------------------------------------------------------------------------------

FLOOR_CAM = Camera.look_at("floor", (64, 48), fov_deg=70.0, eye=(0.0, -3.0, 3.0), target=(0.0, 0.0, 0.0))


def test_two_lamps_cast_two_shadows():
    first, second = Lighting(second_lamp=True).lamps(Light())
    shadow_a = _render(FLOOR_CAM, lights=(first,))[1] == LABEL_SHADOW
    shadow_b = _render(FLOOR_CAM, lights=(second,))[1] == LABEL_SHADOW
    image, label, _ = _render(FLOOR_CAM, lights=(first, second))
    both = label == LABEL_SHADOW
    # a room point in shadow is one hidden from at least one lamp
    np.testing.assert_array_equal(both, shadow_a | shadow_b)
    assert shadow_a.sum() > 30 and shadow_b.sum() > 30 and (shadow_a & shadow_b).sum() < 0.5 * shadow_b.sum()
    n_regions, _ = cv2.connectedComponents(both.astype(np.uint8))
    assert n_regions - 1 >= 2
    # a floor point in the second lamp's shadow only is still lit by the first: brighter than ambient alone
    dark = trace_room(FLOOR_CAM, ROOM_HALF_SIZE, ROOM_HEIGHT, studio_albedo, (first, second)).room_dark.mean(axis=2)
    only_b = shadow_b & ~shadow_a
    assert np.all(image[only_b].sum(axis=1) > 1.5 * dark[only_b].sum(axis=1))


def test_light_level_scales_the_room():
    lights = Lighting(level=0.4).lamps(Light())
    normal = trace_room(FLOOR_CAM, ROOM_HALF_SIZE, ROOM_HEIGHT, studio_albedo, Light()).empty_image()
    dim = trace_room(FLOOR_CAM, ROOM_HALF_SIZE, ROOM_HEIGHT, studio_albedo, lights).empty_image()
    np.testing.assert_allclose(dim, 0.4 * normal, rtol=1e-5, atol=1e-7)


def test_dim_take_background_is_darker_by_the_level(tmp_path):
    a = Take(make_take(tmp_path / "a", _tiny(frames=1)))
    b = Take(make_take(tmp_path / "b", _tiny(frames=1, appearance=Appearance(lighting=Lighting(level=0.4)))))
    ratio = read_video(b.background_path("cam_0")).mean() / read_video(a.background_path("cam_0")).mean()
    assert ratio == pytest.approx(0.4, abs=0.02)  # rounding to levels and noise clipped at 0 shift it a little


@pytest.mark.parametrize("direction", [d for d in LAMP_POSITIONS if d != "default"])
def test_lamp_directions_move_the_shadow(direction):
    default = _render(FLOOR_CAM)[1] == LABEL_SHADOW
    moved = _render(FLOOR_CAM, lights=Lighting(direction=direction).lamps(Light()))[1] == LABEL_SHADOW
    assert moved.sum() > 10
    assert (moved & default).sum() < 0.7 * moved.sum()


def test_low_side_lamp_casts_a_long_shadow():
    wide = Camera.look_at("wide", (64, 48), fov_deg=100.0, eye=(0.0, -1.5, 3.1), target=(0.0, 0.0, 0.0))

    def reach(lights) -> float:
        """How far from the person (metres, horizontally) the shadow reaches, on the floor or a wall."""
        shadow = _render(wide, lights=lights)[1] == LABEL_SHADOW
        points = trace_room(wide, ROOM_HALF_SIZE, ROOM_HEIGHT, studio_albedo, lights).room_points_in_world[:, :, 0]
        return float(np.linalg.norm(points[shadow][:, :2], axis=1).max())

    # the default lamp, 3.1 m up, throws a 1.8 m person's shadow about 2.7 m; the low lamp throws it to the wall
    assert reach(Lighting(direction="low_side").lamps(Light())) > 4.3
    assert reach((Light(),)) < 3.2 and reach(Lighting(direction="overhead").lamps(Light())) < 2.0


@pytest.mark.parametrize("floor", FLOORS)
def test_floors_keep_the_board_and_differ_in_texture(floor):
    x, y = np.meshgrid(np.linspace(-2.0, -0.5, 80), np.linspace(-2.0, -0.5, 80))
    points = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    albedo = studio_albedo(0, points, floor=floor)
    contrast = albedo.mean(axis=1).std() / albedo.mean()
    assert contrast < 0.02 if floor == "plain" else contrast > 0.04
    board = np.array([[0.40, 0.30, 0.0], [0.51, 0.30, 0.0]])  # one black and one white square
    np.testing.assert_allclose(studio_albedo(0, board, floor=floor)[:, 0], [0.07, 0.88])
    with pytest.raises(ValueError, match="floor must be"):
        studio_albedo(0, board, floor="lava")


# --- the camera model ------------------------------------------------------------------------------------------------

def _effect_frames(model: CameraModel, n: int = 40, level: float = 0.4) -> np.ndarray:
    effects = CameraEffects(model, (64, 48), 30.0, np.random.default_rng(1))
    radiance = np.full((48, 64, 3), level, np.float32)
    return np.stack([effects.image(radiance, f, 1.0, 0.0, np.random.default_rng(2)) for f in range(n)]).astype(float)


def test_exposure_and_white_balance_jitter_vary_frames_by_their_sd():
    frames = _effect_frames(CameraModel(exposure_jitter=0.02))
    levels = frames.mean(axis=(1, 2, 3))
    assert np.std(levels) / np.mean(levels) == pytest.approx(0.02, rel=0.35)
    frames = _effect_frames(CameraModel(white_balance_jitter=0.02))
    per_channel = frames.mean(axis=(1, 2))
    chroma = per_channel / per_channel.mean(axis=1, keepdims=True)  # exposure cancels, balance stays
    assert np.std(chroma) == pytest.approx(0.02 * np.sqrt(2 / 3), rel=0.35)


def test_flicker_draws_moving_bands_and_changes_the_level():
    frames = _effect_frames(CameraModel(flicker=0.05))
    rows = frames.mean(axis=(2, 3)) / frames.mean()
    assert (rows.max(axis=1) - rows.min(axis=1)).mean() == pytest.approx(0.1, rel=0.15)  # +- the amplitude
    assert np.abs(np.diff(rows.argmax(axis=1))).max() > 3  # the bands move from frame to frame
    assert frames.mean(axis=(1, 2, 3)).std() > 0.1  # and each frame's mean level moves with them


def test_vignetting_darkens_the_corners_and_chroma_noise_is_coloured():
    frame = _effect_frames(CameraModel(vignetting=0.25), n=1, level=0.8)[0]
    assert frame[0, 0].mean() / frame[24, 32].mean() == pytest.approx(0.75, abs=0.02)
    frames = _effect_frames(CameraModel(chroma_noise=3.0), n=10)
    deviation = frames - 0.4 * 255
    assert np.std(deviation) == pytest.approx(3.0, rel=0.4)
    # low frequency: neighbouring pixels share their noise
    assert np.corrcoef(deviation[:, :, :-1].ravel(), deviation[:, :, 1:].ravel())[0, 1] > 0.8


def test_webcam_take_writes_inter_frame_videos_with_the_right_frame_count(tmp_path):
    take = Take(make_take(tmp_path / "w", _tiny(appearance=Appearance(camera=WEBCAM))))
    n = take.truth.n_frames
    for cam in take.rig.names:
        assert take.video_path(cam).suffix == ".mp4"
        assert len(read_video(take.video_path(cam))) == n
        background = read_video(take.background_path(cam)).astype(float)
        assert len(background) == 3
        assert background.mean(axis=(1, 2, 3)).std() > 0.05  # the background learns the camera's jitter too
    # a re-render in the studio camera into the same folder leaves no stale .mp4 for the reader to pick
    again = Take(make_take(tmp_path / "w", _tiny()))
    assert again.video_path("cam_0").suffix == ".avi" and not (tmp_path / "w/videos/cam_0.mp4").exists()


# --- the matrix ------------------------------------------------------------------------------------------------------

def test_matrix_covers_every_option_and_round_trips():
    looks = [a.look for a in MATRIX.values()]
    used = {c for lk in looks for c in (lk.shirt, lk.trousers)}
    assert set(CLOTH_BGR) <= used
    assert {lk.skin for lk in looks} == set(SKIN_TONES)
    assert {lk.hair for lk in looks} == set(HAIR_STYLES)
    assert {lk.shirt_pattern for lk in looks} == {"plain", "stripes"}
    assert {a.lighting.direction for a in MATRIX.values()} == set(LAMP_POSITIONS)
    assert {a.floor for a in MATRIX.values()} == set(FLOORS)
    assert {a.camera.codec for a in MATRIX.values()} == set(CODECS)
    levels = {a.lighting.level for a in MATRIX.values()}
    assert min(levels) == 0.4 and max(levels) == 1.5 and any(a.lighting.second_lamp for a in MATRIX.values())
    webcams = [name for name, a in MATRIX.items() if a.camera == WEBCAM]
    assert 0.35 * len(MATRIX) <= len(webcams) <= 0.65 * len(MATRIX)
    assert all("webcam" in MATRIX_NOTES[name] for name in webcams)
    assert MATRIX["studio"] == Appearance() and set(MATRIX_NOTES) == set(MATRIX)
    for name, appearance in MATRIX.items():
        again = Appearance.from_dict(json.loads(json.dumps(asdict(appearance))))
        assert again == appearance and hash(again) == hash(appearance), name
        settings = matrix_settings(name, size=(160, 120), frames=30, seed=4)
        assert settings.appearance == appearance and settings.size == (160, 120) and settings.frames == 30


def test_every_variant_stands_out_from_the_walls():
    for name, appearance in MATRIX.items():
        for colour in (appearance.look.shirt, appearance.look.trousers):
            for wall in WALL_BASE.values():
                assert np.abs(np.subtract(CLOTH_BGR[colour], wall)).max() > 0.07, (name, colour)


def test_unknown_names_are_refused_naming_the_choices():
    with pytest.raises(ValueError, match="unknown appearance variant 'nope'; known: studio, "):
        matrix_settings("nope")
    with pytest.raises(ValueError, match=r"Look.shirt must be one of .*; got 'pink'"):
        Look(shirt="pink")
    with pytest.raises(ValueError, match=r"Lighting.level must be in 0.4..1.5, got 2.0"):
        Lighting(level=2.0)
    with pytest.raises(ValueError, match=r"CameraModel.codec must be one of mjpg, h264; got 'vp9'"):
        CameraModel(codec="vp9")


def test_cli_applies_single_flags_on_top_of_a_look(capsys):
    args = synth_cli.build_parser().parse_args(
        ["--look", "dim_40", "--trousers", "black", "--hair", "cap", "--camera", "studio", "--codec", "h264",
         "--no-second-lamp", "--light-dir", "overhead"])
    appearance = synth_cli.appearance_from_args(args)
    assert appearance.look == replace(MATRIX["dim_40"].look, trousers="black", hair="cap")
    assert appearance.lighting == Lighting(level=0.4, direction="overhead")
    assert appearance.camera == CameraModel(codec="h264")
    default = synth_cli.appearance_from_args(synth_cli.build_parser().parse_args([]))
    assert default == Appearance()
    for argv, words in ((["--skin", "VII"], ["--skin", "invalid choice", "'VI'"]),
                        (["--light-level", "3"], ["--light-level", "0.4..1.5"]),
                        (["--floor", "lava"], ["--floor", "'wood'"])):
        with pytest.raises(SystemExit):
            synth_cli.build_parser().parse_args(argv)
        err = capsys.readouterr().err
        assert all(w in err for w in words), err
    assert synth_cli.main(["--look", "nope"]) != 0
    assert "--look: unknown variant 'nope'; choose from studio" in capsys.readouterr().err
    assert synth_cli.main(["--list-looks"]) == 0
    listing = capsys.readouterr().out
    assert all(name in listing for name in MATRIX)


# --- the renderer's new features against a slow ray cast -------------------------------------------------------------

def _first_inside(origin, direction, length, prims, step=2e-3):
    """Distance to the first point inside the body along a ray (bisected to 1 um), or None."""
    t = np.arange(step, length, step)
    inside = inside_body(prims.capsules, prims.ellipsoids, origin + t[:, None] * direction)
    if not inside.any():
        return None
    k = int(np.argmax(inside))
    lo, hi = t[k] - step, t[k]
    while hi - lo > 1e-6:
        mid = 0.5 * (lo + hi)
        if inside_body(prims.capsules, prims.ellipsoids, (origin + mid * direction)[None])[0]:
            hi = mid
        else:
            lo = mid
    return hi


def _surface_of(point, prims):
    """The primitive whose surface is at ``point``: (kind, index, outward normal), kind 0 capsule, 1 ellipsoid."""
    best = (np.inf, -1, -1, None)
    for i, c in enumerate(prims.capsules):
        a, b, r = c[0:3], c[3:6], c[6]
        s = np.clip(np.dot(point - a, b - a) / np.dot(b - a, b - a), 0, 1)
        offset = point - (a + s * (b - a))
        gap = abs(np.linalg.norm(offset) - r)
        if gap < best[0]:
            best = (gap, 0, i, offset / np.linalg.norm(offset))
    for i, e in enumerate(prims.ellipsoids):
        world_from_local, radii = e[3:12].reshape(3, 3), e[12:15]
        local = world_from_local.T @ (point - e[0:3])
        gap = abs(np.linalg.norm(local / radii) - 1.0) * radii.min()
        if gap < best[0]:
            n = world_from_local @ (local / radii**2)
            best = (gap, 1, i, n / np.linalg.norm(n))
    return best[1], best[2], best[3]


def _reference_pixel(origin, direction, prims, lights, floor):
    """Radiance of one pixel-centre ray, lamps as points at their centres: plain geometry, no kernel code."""
    ambient = sum(lamp.ambient for lamp in lights)
    # the box room's six planes, in studio_albedo's surface order: (axis, plane coordinate, inward normal)
    planes = [(2, 0.0, (0, 0, 1)), (2, ROOM_HEIGHT, (0, 0, -1)), (0, -ROOM_HALF_SIZE[0], (1, 0, 0)),
              (0, ROOM_HALF_SIZE[0], (-1, 0, 0)), (1, -ROOM_HALF_SIZE[1], (0, 1, 0)), (1, ROOM_HALF_SIZE[1], (0, -1, 0))]
    hits = [(value - origin[axis]) / direction[axis] if direction[axis] * np.dot(normal, np.eye(3)[axis]) < 0
            else np.inf for axis, value, normal in planes]
    surface = int(np.argmin(hits))
    t_room = hits[surface]
    t_body = _first_inside(origin, direction, t_room, prims)

    def lit_by(point, normal, lamp):
        to_lamp = np.asarray(lamp.position) - point
        dist = np.linalg.norm(to_lamp)
        cos = np.dot(normal, to_lamp) / dist
        if cos <= 0 or _first_inside(point + 2e-3 * normal, to_lamp / dist, dist, prims) is not None:
            return 0.0, True
        return lamp.intensity * cos * (lamp.reference_distance / max(dist, 1.0)) ** lamp.falloff, False

    if t_body is None:
        point = origin + t_room * direction
        albedo = studio_albedo(surface, point[None], floor=floor)[0]
        shades = [lit_by(point, np.array(planes[surface][2], float), lamp) for lamp in lights]
        return albedo * (ambient + sum(s for s, _ in shades)), LABEL_SHADOW if any(h for _, h in shades) else 0
    point = origin + t_body * direction
    kind, index, normal = _surface_of(point, prims)
    if kind == 0:
        c = prims.capsules[index]
        along = np.clip(np.dot(point - c[0:3], c[3:6] - c[0:3]) / np.dot(c[3:6] - c[0:3], c[3:6] - c[0:3]), 0, 1)
        coordinate = along * np.linalg.norm(c[3:6] - c[0:3])
        albedo, striped, part = prims.capsule_albedo[index], prims.capsule_striped[index], prims.capsule_part[index]
        second = prims.capsule_stripe_albedo[index]
    else:
        e = prims.ellipsoids[index]
        coordinate = (e[3:12].reshape(3, 3).T @ (point - e[0:3]))[2]
        albedo, striped, part = prims.ellipsoid_albedo[index], prims.ellipsoid_striped[index], prims.ellipsoid_part[index]
        second = prims.ellipsoid_stripe_albedo[index]
    if striped and int(np.floor(coordinate / STRIPE_PERIOD)) % 2 == 1:
        albedo = second
    shade = ambient + sum(lit_by(point, normal, lamp)[0] for lamp in lights)
    return albedo * shade, LABEL_CLOTHES if part < 0 else LABEL_SKIN0 + part


@pytest.mark.parametrize("hair", ["long", "cap"])
def test_stripes_two_lamps_and_hair_match_a_slow_ray_cast(hair):
    """Centre rays only (one sub-pixel sample, lamps sampled at their centres), so the reference is exact geometry.

    The bisection puts the hit point within 1 um of the surface, which moves the shading by ~1e-5; so pixels agree to
    1e-3 unless the two fall on different sides of a discrete edge (an outline grazed within the 2 mm march step, a
    stripe or shadow boundary through the hit point): at most a few percent of the pixels.
    """
    look = Look(shirt="red", trousers="navy", shirt_pattern="stripes", stripe_colour="white", skin="IV", hair=hair)
    lights = Lighting(second_lamp=True, direction="front_left").lamps(Light())
    pose = motions.procedural_motion("wave", 30.0, 30, SHAPE)[20]
    checks = []
    for cam in (
        # behind the person, looking at the head, the back and the striped shirt
        Camera.look_at("back", (16, 16), fov_deg=30.0, eye=(0.4, 2.6, 1.6), target=(0.0, 0.0, 1.35)),
        # the floor around the feet, where both lamps' shadows fall
        Camera.look_at("feet", (16, 12), fov_deg=70.0, eye=(0.0, -2.5, 2.8), target=(0.0, 0.3, 0.0)),
    ):
        image, label, prims = _render(cam, look, lights, pose=pose, offsets=np.zeros((1, 2)))
        rays = cam.rays(np.stack(np.meshgrid(np.arange(cam.size[0]), np.arange(cam.size[1])), axis=-1).astype(float))
        for v in range(cam.size[1]):
            for u in range(cam.size[0]):
                want, want_label = _reference_pixel(cam.centre_in_world, rays[v, u], prims, lights, "tiles")
                checks.append((np.abs(image[v, u] - want).max() < 1e-3, label[v, u] == want_label, want_label))
    close, same_label, labels = (np.array(x) for x in zip(*checks))
    assert np.mean(close) > 0.97 and np.mean(same_label) > 0.97
    assert {LABEL_CLOTHES, LABEL_SHADOW, 0} <= set(labels.tolist())  # the check did see clothes, shadow and floor
