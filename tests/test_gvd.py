"""GVD decomposition: kernels against slow references, drawn silhouettes with known parts, noise, bad input, and the
tiny take's init frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy import ndimage

from vhcap import PART_NAMES
from vhcap.formats.take import Take
from vhcap.stages import gvd
from vhcap.stages.gvd import LABEL_BODY, GvdError, GvdParams, decompose
from vhcap.tools.score_features import part_labelled_correctly

H, W = 180, 240
CX = 120
#: Points inside each drawn part (u, v), PART_NAMES order: the person's left is the image's right.
PART_POINTS = ((CX, 28), (CX + 84, 54), (CX - 84, 54), (CX + 10, 158), (CX - 10, 158))


def init_pose_mask(*, constrictions: bool = True) -> np.ndarray:
    """A person in the init pose, 160 px tall: head, neck, torso, arms spread sideways, legs together.

    With ``constrictions`` the wrists and ankles are narrower than hands and feet (a real person); without, the hands
    and feet are narrower than the limbs they end (the synthetic studio's body).
    """
    m = np.zeros((H, W), np.uint8)
    cv2.ellipse(m, (CX, 28), (9, 12), 0, 0, 360, 1, -1)  # head
    cv2.rectangle(m, (CX - 4, 38), (CX + 4, 48), 1, -1)  # neck
    cv2.rectangle(m, (CX - 18, 46), (CX + 18, 104), 1, -1)  # torso
    for side in (-1, 1):
        shoulder, elbow = CX + side * 18, CX + side * 70
        cv2.rectangle(m, (min(shoulder, elbow), 49), (max(shoulder, elbow), 58), 1, -1)  # arm, 10 px thick
        if constrictions:
            wrist = CX + side * 76
            cv2.rectangle(m, (min(elbow, wrist), 52), (max(elbow, wrist), 56), 1, -1)  # wrist, 5 px
            cv2.ellipse(m, (CX + side * 84, 54), (8, 6), 0, 0, 360, 1, -1)  # hand
        else:
            cv2.rectangle(m, (min(elbow, CX + side * 92), 51), (max(elbow, CX + side * 92), 57), 1, -1)  # 7 px
        hip, knee = CX + side * 10, CX + side * 10
        cv2.rectangle(m, (hip - 6, 100), (hip + 6, 148), 1, -1)  # leg, 13 px wide, 2 px gap between legs
        if constrictions:
            cv2.rectangle(m, (knee - 3, 148), (knee + 3, 152), 1, -1)  # ankle
            cv2.ellipse(m, (knee, 158), (8, 6), 0, 0, 360, 1, -1)  # foot
        else:
            cv2.rectangle(m, (knee - 4, 148), (knee + 4, 164), 1, -1)
    m[100:150, CX - 3: CX + 4] = 0  # keep the legs apart
    return m


def part_at(dec, k: int) -> bool:
    u, v = PART_POINTS[k]
    return dec.labels[v, u] == k


@pytest.mark.parametrize("constrictions", [True, False])
def test_drawn_init_pose_gives_five_labelled_parts(constrictions):
    dec = decompose(init_pose_mask(constrictions=constrictions), camera="cam_0")
    for k in range(len(PART_NAMES)):
        assert part_at(dec, k), PART_NAMES[k]
    assert dec.labels[75, CX] == LABEL_BODY
    # A star graph at least: each part region has exactly one neighbour.
    for region in dec.part_regions:
        assert sum(region in edge for edge in dec.region_edges) == 1
    # Constrictions are found as clearance minima; without them the hands and feet are cut at their expected length.
    is_min = dec.critical_is_minimum
    near_wrist = [np.hypot(*(dec.critical_points_uv[i] - (CX + s * 74, 54))) < 4 for i in range(len(is_min))
                  for s in (-1, 1)]
    if constrictions:
        assert sum(near_wrist) == 2
        assert is_min.all()
    else:
        assert (~is_min).sum() >= 4
    # The neck is a constriction in both.
    assert any(np.hypot(*(p - (CX, 43))) < 5 for p, m in zip(dec.critical_points_uv, is_min) if m)


def test_diagram_is_thin_connected_and_inside():
    mask = init_pose_mask()
    dec = decompose(mask)
    d = dec.diagram
    assert (d <= dec.silhouette).all()
    blocks = d[:-1, :-1] & d[1:, :-1] & d[:-1, 1:] & d[1:, 1:]
    assert not blocks.any()
    assert ndimage.label(d, structure=np.ones((3, 3)))[1] == 1
    # Its one-pixel ends are the five part tips (after pruning, nothing else sticks out).
    codes = gvd._neighbour_codes(d.astype(np.uint8))
    ends = d & (gvd._BRANCHES_LUT[codes] <= 1)
    assert ends.sum() == 5


def test_a_hole_gives_the_diagram_a_loop():
    ring = np.zeros((100, 100), np.uint8)
    cv2.circle(ring, (50, 50), 35, 1, -1)
    cv2.circle(ring, (50, 50), 18, 0, -1)
    person = ring.astype(bool)
    crop = ring.copy()
    clearance, (near_r, near_c) = ndimage.distance_transform_edt(crop, return_indices=True)
    anchors = np.zeros_like(crop)
    gvd._anchors_kernel(crop, near_r.astype(np.int32), near_c.astype(np.int32), clearance.astype(np.float32), 3.5, 0.55,
                        anchors)
    skeleton = crop.copy()
    order = np.argsort(clearance.ravel(), kind="stable").astype(np.int64)
    order = order[crop.ravel()[order] != 0]
    gvd._thin_kernel(skeleton, order, anchors, gvd._SIMPLE_LUT, gvd._NO_ENDS_LUT)
    gvd._thin_kernel(skeleton, order, np.zeros_like(anchors), gvd._SIMPLE_LUT, gvd._END_LUT)
    # Thinning keeps the topology: one loop around the hole, so the complement has two 4-connected pieces.
    assert ndimage.label(~skeleton.astype(bool))[1] == 2
    assert (skeleton.astype(bool) <= person).all()
    radius = np.hypot(*(np.argwhere(skeleton) - 50).T)
    assert abs(np.median(radius) - 26.5) < 1.5  # on the ridge, halfway between the two circles


def test_noise_on_the_boundary_and_small_holes_change_nothing():
    rng = np.random.default_rng(0)
    clean = init_pose_mask()
    noisy = clean.copy()
    boundary = np.argwhere(cv2.dilate(clean, np.ones((3, 3), np.uint8)) & ~clean.astype(bool))
    bumps = boundary[rng.random(len(boundary)) < 0.08]
    noisy[bumps[:, 0], bumps[:, 1]] = 1
    inside = np.argwhere(cv2.erode(clean, np.ones((7, 7), np.uint8)) != 0)
    holes = inside[rng.choice(len(inside), 12, replace=False)]
    noisy[holes[:, 0], holes[:, 1]] = 0
    noisy[holes[:, 0], np.minimum(holes[:, 1] + 1, W - 1)] = 0
    dec = decompose(noisy, camera="cam_1")
    for k in range(len(PART_NAMES)):
        assert part_at(dec, k), PART_NAMES[k]
    # A stray blob of background noise elsewhere is not the person.
    noisy[5:9, 5:9] = 1
    assert part_at(decompose(noisy), 0)


def test_a_shadow_blob_hanging_on_a_foot_is_pruned():
    mask = init_pose_mask(constrictions=False)
    cv2.ellipse(mask, (CX + 17, 151), (5, 2), -40, 0, 360, 1, -1)  # on the side of the left ankle, pointing up
    dec = decompose(mask)
    assert part_at(dec, 3) and part_at(dec, 4)


@pytest.mark.parametrize("make, message", [
    (lambda m: m * 0, "silhouette is empty"),
    (lambda m: np.pad(m[:, 40:], ((0, 0), (0, 40))), "touches the image border"),
    (lambda m: cv2.ellipse(np.zeros_like(m), (CX, 90), (20, 60), 0, 0, 360, 1, -1),
     "terminal regions|not in the init-pose arrangement"),
    (lambda m: np.where(np.arange(W)[None, :] < CX - 19, 0, m).astype(np.uint8), "found 4 terminal regions"),
])
def test_bad_input_says_what_was_found(make, message):
    with pytest.raises(GvdError, match=message):
        decompose(make(init_pose_mask()), camera="cam_1")


def test_arms_down_is_not_the_init_pose():
    m = np.zeros((H, W), np.uint8)
    cv2.ellipse(m, (CX, 28), (9, 12), 0, 0, 360, 1, -1)
    cv2.rectangle(m, (CX - 4, 38), (CX + 4, 48), 1, -1)
    cv2.rectangle(m, (CX - 18, 46), (CX + 18, 104), 1, -1)
    for side in (-1, 1):
        cv2.rectangle(m, (CX + side * 22 - 4, 50), (CX + side * 22 + 4, 110), 1, -1)  # arms hanging, apart
        cv2.rectangle(m, (CX + side * 10 - 6, 100), (CX + side * 10 + 6, 164), 1, -1)
    m[100:165, CX - 3: CX + 4] = 0
    m[50:110, CX - 19: CX - 17] = 0
    m[50:110, CX + 18: CX + 20] = 0
    with pytest.raises(GvdError, match="init.pose"):
        decompose(m, camera="cam_1")


def test_message_names_the_camera_and_the_count():
    m = np.zeros((H, W), np.uint8)
    cv2.rectangle(m, (115, 20), (125, 160), 1, -1)
    cv2.rectangle(m, (60, 20), (180, 30), 1, -1)  # a T: three ends
    with pytest.raises(GvdError, match=r"found 3 terminal regions in cam_1; .*init pose"):
        decompose(m, camera="cam_1")


def test_tiny_take_init_frames_are_labelled(tiny_take):
    take = Take(tiny_take)
    truth = take.truth
    masks = truth.silhouettes(slice(0, truth.init_frames))
    parts = truth.part_masks(slice(0, truth.init_frames))
    for f in range(0, truth.init_frames, 3):
        for c in (0, 1):
            dec = decompose(masks[f, c], camera=truth.camera_names[c])
            assert part_labelled_correctly(dec, parts[f, c]).all(), (f, c)


def test_parameters_are_checked():
    with pytest.raises(GvdError, match="part_length_fraction"):
        GvdParams(part_length_fraction=(0.1, 0.1))
    with pytest.raises(GvdError, match="search_window"):
        GvdParams(search_window=(0.5, 0.9))


# --- kernels against slow references ---------------------------------------------------------------------------------

def slow_is_simple(code: int) -> bool:
    """A pixel is simple (8-connected foreground, 4-connected background) iff its neighbours hold one 8-connected
    foreground piece and one 4-connected background piece 4-adjacent to it."""
    patch = np.zeros((3, 3), bool)
    for bit, (dr, dc) in enumerate(gvd._OFFSETS8):
        patch[1 + dr, 1 + dc] = bool(code >> bit & 1)
    fg = patch.copy()
    fg[1, 1] = False
    n_fg = ndimage.label(fg, structure=np.ones((3, 3)))[1]
    bg = ~patch
    bg[1, 1] = False
    labels, _ = ndimage.label(bg)
    touching = {labels[r, c] for r, c in ((0, 1), (1, 0), (1, 2), (2, 1)) if labels[r, c]}
    return n_fg == 1 and len(touching) == 1


def test_simple_point_table_matches_the_definition():
    for code in range(256):
        assert bool(gvd._SIMPLE_LUT[code]) == slow_is_simple(code), code


def slow_anchors(mask, near_r, near_c, clearance, min_separation, ratio):
    out = np.zeros_like(mask)
    h, w = mask.shape
    for r in range(h):
        for c in range(w):
            if not mask[r, c]:
                continue
            seps = [np.hypot(near_r[r, c] - near_r[rr, cc], near_c[r, c] - near_c[rr, cc])
                    for rr in range(r - 1, r + 2) for cc in range(c - 1, c + 2)
                    if (rr, cc) != (r, c) and 0 <= rr < h and 0 <= cc < w and mask[rr, cc]]
            out[r, c] = bool(seps) and max(seps) >= max(min_separation, ratio * 2 * clearance[r, c])
    return out


# The anchor test compares a neighbour's separation, sqrt of an integer (np.hypot here, ** 0.5 in the kernel, each
# within an ulp), with max(min_separation, ratio 2 clearance), which numpy computes in float32 (a Python float times a
# float32 stays float32) and the kernel in float64: the two needs differ by up to 6e-8, relative. A pixel whose
# largest separation is within ANCHOR_MARGIN of its need may be an anchor in one and not the other; 1e-6 is twenty
# times that, and the masks below have no such pixel (checked), so the anchors agree exactly.
ANCHOR_MARGIN = 1e-6


def anchor_threshold_gap(mask, near_r, near_c, clearance, min_separation, ratio):
    """The smallest relative distance, over foreground pixels with a foreground neighbour, between the largest
    separation and the need (inf if there is none)."""
    gap = np.inf
    h, w = mask.shape
    for r, c in zip(*np.nonzero(mask)):
        seps = [np.hypot(near_r[r, c] - near_r[rr, cc], near_c[r, c] - near_c[rr, cc])
                for rr in range(r - 1, r + 2) for cc in range(c - 1, c + 2)
                if (rr, cc) != (r, c) and 0 <= rr < h and 0 <= cc < w and mask[rr, cc]]
        if seps:
            need = max(min_separation, ratio * 2.0 * float(clearance[r, c]))
            gap = min(gap, abs(max(seps) - need) / need)
    return gap


def slow_thin(skel, order, keep, lut, end_lut):
    skel = skel.copy()
    h, w = skel.shape
    changed = True
    while changed:
        changed = False
        for idx in order:
            r, c = divmod(int(idx), w)
            if not skel[r, c] or keep[r, c]:
                continue
            code = sum(1 << bit for bit, (dr, dc) in enumerate(gvd._OFFSETS8)
                       if 0 <= r + dr < h and 0 <= c + dc < w and skel[r + dr, c + dc])
            if code == 0 or not lut[code] or end_lut[code]:
                continue
            skel[r, c] = 0
            changed = True
    return skel


@pytest.mark.parametrize("seed", range(4))
def test_kernels_match_slow_references(seed):
    rng = np.random.default_rng(seed)
    mask = (ndimage.gaussian_filter(rng.random((30, 34)), 2.0) > 0.5).astype(np.uint8)
    mask[0, :] = mask[-1, :] = mask[:, 0] = mask[:, -1] = 0
    if seed == 3:
        mask[:] = 0  # the empty edge case
    clearance, (near_r, near_c) = ndimage.distance_transform_edt(mask, return_indices=True)
    clearance = clearance.astype(np.float32)
    near_r, near_c = near_r.astype(np.int32), near_c.astype(np.int32)
    anchors = np.zeros_like(mask)
    gvd._anchors_kernel(mask, near_r, near_c, clearance, 3.5, 0.55, anchors)
    assert anchor_threshold_gap(mask, near_r, near_c, clearance, 3.5, 0.55) > ANCHOR_MARGIN  # off the threshold
    np.testing.assert_array_equal(anchors, slow_anchors(mask, near_r, near_c, clearance, 3.5, 0.55))
    order = np.argsort(clearance.ravel(), kind="stable").astype(np.int64)
    order = order[mask.ravel()[order] != 0]
    for keep, ends in ((anchors, gvd._NO_ENDS_LUT), (np.zeros_like(mask), gvd._END_LUT)):
        fast = mask.copy()
        gvd._thin_kernel(fast, order, keep, gvd._SIMPLE_LUT, ends)
        np.testing.assert_array_equal(fast, slow_thin(mask, order, keep, gvd._SIMPLE_LUT, ends))
        # Thinning never changes the number of pieces.
        assert ndimage.label(fast, structure=np.ones((3, 3)))[1] == ndimage.label(mask, structure=np.ones((3, 3)))[1]
