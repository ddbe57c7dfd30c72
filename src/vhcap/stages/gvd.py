"""Generalised Voronoi diagram (GVD) decomposition of an init-pose silhouette (METHOD.md step 3; paper section 3.2).

The GVD of a silhouette is the set of its points equidistant to at least two boundary points (a medial axis). vhcap
computes it in three steps over the Euclidean distance transform (the *clearance*) and its feature transform (the
nearest background pixel of every silhouette pixel):

1. **anchors**: pixels p whose nearest boundary pixel differs from a neighbour's by at least
   ``max(min_separation_px, separation_ratio * 2 * clearance(p))`` -- the two nearest boundary points lie on opposite
   sides of p. The ratio is what keeps one-pixel bumps of a noisy boundary from growing branches: their two feature
   points are close together compared with the clearance;
2. **homotopic thinning** ordered by clearance (lowest first): every pixel that is not an anchor and whose removal
   keeps the topology (a simple point, Yokoi's 8-connectivity number = 1) is removed; then the anchors are thinned to
   one pixel the same way, keeping end points. The result is a connected, one-pixel-wide diagram along the ridge of the
   clearance, with one loop per hole of the (hole-filled) silhouette;
3. **pruning**: a terminal branch shorter than ``prune_ratio * clearance(junction) + prune_px`` is a spur (the bump it
   comes from does not stick out of the junction's inscribed disc) and is removed, repeatedly.

**Critical points** are diagram points that locally minimise the clearance along a branch, by at least
``max(min_prominence_px, prominence_ratio * clearance)`` on both sides. Through each, the **border line** joins the two
boundary pixels nearest to it (on opposite sides), and the border lines cut the silhouette into **regions**, joined in
the **region-connectivity graph** (two regions are adjacent when a border line separates them). In the init pose
(standing, legs together, arms spread sideways) the graph has five terminal regions: head, hands and feet.

Hands and feet do not always show a constriction at the wrist and ankle (a hand seen edge-on, a foot pointing at the
camera; the synthetic studio's body has none at all, its hands and feet being narrower than the forearm and shin). A
terminal branch with no critical point within ``search_window`` (0.4 to 2) times its part's expected length from the tip is
therefore cut at that expected length (``part_length_fraction`` of the silhouette's height, anthropometric defaults),
by the same kind of border line through the diagram point there. Critical points nearer the tip than that are ignored:
they would cut off a sliver of the part.

Pixel conventions: masks are (row, col) arrays; points handed out are (u, v) = (col, row) pixels, like
:meth:`vhcap.calib.Camera.project`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import cv2
import numba
import numpy as np
import numpy.typing as npt
from scipy import ndimage

from vhcap import PART_NAMES

log = logging.getLogger(__name__)

#: Label of the silhouette outside the five terminal parts in :attr:`Decomposition.labels` (outside: -1).
LABEL_BODY = len(PART_NAMES)
LABEL_OUTSIDE = -1

class GvdError(ValueError):
    """The silhouette cannot be decomposed into head, hands and feet (not the init pose, no person, cut off...)."""


@dataclass(frozen=True)
class GvdParams:
    """Parameters of :func:`decompose`. Lengths in pixels are for any resolution unless named ``_px``."""

    #: Fewest silhouette pixels for a person (the largest blob); below, "no person".
    min_person_px: int = 150
    #: Holes (background blobs not touching the image border) smaller than this are filled (segmentation noise).
    max_hole_px: int = 40
    #: Morphological opening (3x3, this many times) before taking the largest blob, which detaches noise blobs hanging
    #: on by a thin neck. Off by default: it also cuts a hand off at a one-pixel crack of the silhouette at the wrist,
    #: which colour segmentation produces where skin meets sleeve.
    opening: int = 0
    #: Anchor test: the feature points of p and a neighbour at least this far apart ...
    min_separation_px: float = 3.5
    #: ... and at least this fraction of the local width 2 * clearance.
    separation_ratio: float = 0.55
    #: A terminal branch shorter than prune_ratio * clearance(junction) + prune_px is a spur.
    prune_ratio: float = 1.0
    prune_px: float = 3.0
    #: Beyond five terminal branches, the least protruding ones (arc length + clearance at the tip - clearance at the
    #: junction) are spurs too while they protrude less than this fraction of the silhouette's height (a shadow or
    #: noise blob on a foot looks like a small limb locally).
    max_spur_fraction: float = 0.06
    #: A clearance minimum is critical when the clearance rises by max(px, ratio * clearance) on both sides.
    min_prominence_px: float = 0.9
    prominence_ratio: float = 0.2
    #: Expected length of each part along its branch from the tip, as a fraction of the silhouette's height
    #: (PART_NAMES order). Head: crown to chin; hands: finger tips to wrist; feet: sole to ankle seen from the front.
    part_length_fraction: tuple[float, float, float, float, float] = (0.13, 0.085, 0.085, 0.06, 0.06)
    #: Critical points are searched in [lo, hi] times the expected part length from the tip.
    search_window: tuple[float, float] = (0.4, 2.0)

    def __post_init__(self) -> None:
        for name in ("min_separation_px", "separation_ratio", "prune_px", "min_prominence_px"):
            if not getattr(self, name) >= 0:
                raise GvdError(f"gvd parameter {name} = {getattr(self, name)!r}: must be >= 0")
        if len(self.part_length_fraction) != len(PART_NAMES) or min(self.part_length_fraction) <= 0:
            raise GvdError(f"gvd parameter part_length_fraction = {self.part_length_fraction!r}: need "
                           f"{len(PART_NAMES)} positive fractions ({', '.join(PART_NAMES)})")
        lo, hi = self.search_window
        if not 0 <= lo <= 1 <= hi:
            raise GvdError(f"gvd parameter search_window = {self.search_window!r}: need 0 <= lo <= 1 <= hi")


@dataclass(frozen=True)
class Decomposition:
    """The GVD decomposition of one silhouette.

    Arrays are full-image sized, (row, col). ``labels`` holds :data:`vhcap.PART_NAMES` indices 0..4 for the terminal
    parts, :data:`LABEL_BODY` for the rest of the person and :data:`LABEL_OUTSIDE` elsewhere (and on border lines).
    """

    camera: str
    silhouette: npt.NDArray[np.bool_]  # (H, W) the cleaned silhouette (largest blob, small holes filled)
    clearance: npt.NDArray[np.float32]  # (H, W) distance to the nearest background pixel, 0 outside
    diagram: npt.NDArray[np.bool_]  # (H, W) the pruned GVD, one pixel wide
    critical_points_uv: npt.NDArray[np.float64]  # (K, 2) (u, v); includes the part-length cuts
    critical_is_minimum: npt.NDArray[np.bool_]  # (K,) False for part-length cuts (no constriction there)
    border_lines_uv: npt.NDArray[np.float64]  # (K, 2, 2) the two boundary pixels of each border line, (u, v)
    regions: npt.NDArray[np.int32]  # (H, W) region ids 0..R-1, -1 outside and on border lines
    region_edges: tuple[tuple[int, int], ...]  # adjacent region pairs (the connectivity graph)
    part_regions: tuple[int, int, int, int, int]  # region id of each part, PART_NAMES order
    labels: npt.NDArray[np.int8]  # (H, W)
    tips_uv: npt.NDArray[np.float64]  # (5, 2) end of each part's diagram branch
    height_px: int  # silhouette height, rows

    @property
    def n_regions(self) -> int:
        return int(self.regions.max()) + 1

    def part_mask(self, part: int | str) -> npt.NDArray[np.bool_]:
        k = PART_NAMES.index(part) if isinstance(part, str) else int(part)
        return self.labels == k

    @property
    def part_centroids_uv(self) -> npt.NDArray[np.float64]:
        """ndarray of shape (5, 2): mean (u, v) of each part's pixels."""
        out = np.zeros((len(PART_NAMES), 2))
        for k in range(len(PART_NAMES)):
            rows, cols = np.nonzero(self.labels == k)
            out[k] = cols.mean(), rows.mean()
        return out

    @property
    def part_boxes(self) -> npt.NDArray[np.int64]:
        """ndarray of shape (5, 4): each part's bounding box (x, y, w, h) in pixels, as OpenCV windows."""
        out = np.zeros((len(PART_NAMES), 4), np.int64)
        for k in range(len(PART_NAMES)):
            rows, cols = np.nonzero(self.labels == k)
            out[k] = cols.min(), rows.min(), cols.max() - cols.min() + 1, rows.max() - rows.min() + 1
        return out


# --- public functions ------------------------------------------------------------------------------------------------

def clean_silhouette(mask: npt.ArrayLike, *, camera: str = "", params: GvdParams | None = None) -> npt.NDArray[np.bool_]:
    """The largest 8-connected blob of ``mask`` with its small holes filled; raise :class:`GvdError` naming the camera
    when there is no person or the person touches the image border."""
    p = params if params is not None else GvdParams()
    where = f"camera {camera!r}" if camera else "silhouette"
    m = np.asarray(mask)
    if m.ndim != 2:
        raise GvdError(f"{where}: expected a (H, W) mask, got shape {m.shape}")
    m = np.ascontiguousarray(m != 0, np.uint8)
    n, cc, stats, _ = cv2.connectedComponentsWithStats(m, connectivity=8)
    if n <= 1:
        raise GvdError(f"{where}: the silhouette is empty; expected a person in the init pose")
    if p.opening > 0:
        opened = cv2.morphologyEx(m, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8), iterations=p.opening)
        n, cc, stats, _ = cv2.connectedComponentsWithStats(opened, connectivity=8)
        if n <= 1:
            raise GvdError(f"{where}: nothing of the silhouette survives a {p.opening}-pixel opening; expected a "
                           f"person in the init pose")
    biggest = 1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA]))
    area = int(stats[biggest, cv2.CC_STAT_AREA])
    if area < p.min_person_px:
        raise GvdError(f"{where}: the largest silhouette blob has {area} px; expected a person of at least "
                       f"{p.min_person_px} px in the init pose")
    x, y, w, h = (int(stats[biggest, i]) for i in range(4))
    height, width = m.shape
    touching = [side for side, hit in (("left", x == 0), ("top", y == 0), ("right", x + w == width),
                                       ("bottom", y + h == height)) if hit]
    if touching:
        raise GvdError(f"{where}: the silhouette touches the image border ({', '.join(touching)}); the whole person "
                       f"must be in view in the init pose")
    person = cc == biggest
    if p.max_hole_px > 0:
        n_bg, cc_bg, stats_bg, _ = cv2.connectedComponentsWithStats((~person).view(np.uint8), connectivity=4)
        small = np.zeros(n_bg, bool)
        small[1:] = stats_bg[1:, cv2.CC_STAT_AREA] < p.max_hole_px
        # The outside is the background blob holding the (border-free) image corner.
        small[cc_bg[0, 0]] = False
        person |= small[cc_bg]
    return person


def decompose(mask: npt.ArrayLike, *, camera: str = "", params: GvdParams | None = None) -> Decomposition:
    """GVD decomposition of one front view's init-pose silhouette ``mask`` (H, W) into head, hands, feet and the rest.

    Raises :class:`GvdError` naming the camera when the silhouette is empty or cut off by the image border, or when
    the diagram does not have exactly five terminal branches in the init-pose arrangement.
    """
    p = params if params is not None else GvdParams()
    where = f"camera {camera!r}" if camera else "silhouette"
    person = clean_silhouette(mask, camera=camera, params=p)
    height, width = person.shape

    # Work in the person's bounding box plus a background margin (the distance transforms dominate the cost).
    rows, cols = np.nonzero(person)
    r0, c0 = max(rows.min() - 2, 0), max(cols.min() - 2, 0)
    r1, c1 = min(rows.max() + 3, height), min(cols.max() + 3, width)
    crop = np.ascontiguousarray(person[r0:r1, c0:c1], np.uint8)
    clearance, (near_r, near_c) = ndimage.distance_transform_edt(crop, return_indices=True)
    clearance = clearance.astype(np.float32)
    near_r, near_c = near_r.astype(np.int32), near_c.astype(np.int32)

    anchors = np.zeros_like(crop)
    _anchors_kernel(crop, near_r, near_c, clearance, p.min_separation_px, p.separation_ratio, anchors)
    skeleton = crop.copy()
    order = np.argsort(clearance.ravel(), kind="stable").astype(np.int64)
    order = order[crop.ravel()[order] != 0]
    _thin_kernel(skeleton, order, anchors, _SIMPLE_LUT, _NO_ENDS_LUT)
    _thin_kernel(skeleton, order, np.zeros_like(anchors), _SIMPLE_LUT, _END_LUT)
    height_px = int(rows.max() - rows.min() + 1)
    _prune(skeleton, clearance, order, p)
    _prune_to_parts(skeleton, clearance, order, p.max_spur_fraction * height_px)

    graph = _skeleton_graph(skeleton, clearance)
    terminals = [e for e in graph.edges if e.terminal]
    if len(terminals) != len(PART_NAMES):
        raise GvdError(f"found {len(terminals)} terminal regions in {camera or 'the silhouette'}; expected "
                       f"{len(PART_NAMES)} (head, hands, feet): is the person in the init pose (standing, legs "
                       f"together, arms spread sideways)?")
    by_part = _label_tips(terminals, height_px, where)

    # Border lines. Each part is cut on the diagram's path from its tip to the body's root (the widest point): at the
    # most prominent critical point within its search window, else at its expected length. Every other critical point
    # of the diagram cuts too (the paper's region graph), except those inside a part (nearer its tip than its cut).
    cuts: list[tuple[int, int, bool]] = []  # (row, col) in the crop, is a clearance minimum
    directions: list[np.ndarray] = []  # the diagram's direction at each cut, (row, col)

    def add_cut(r: int, c: int, minimum: bool, direction: np.ndarray) -> None:
        if all(np.hypot(r - r2, c - c2) > 2.0 for r2, c2, _ in cuts):
            cuts.append((r, c, minimum))
            directions.append(direction)

    on_diagram = np.argwhere(skeleton != 0)
    root = tuple(on_diagram[np.argmax(clearance[skeleton != 0])])
    distances, cut_arcs = [], []
    for k, edge in enumerate(by_part):
        tip = tuple(edge.pixels[0])
        dist, previous = _geodesic(skeleton, tip)
        distances.append(dist)
        path = [root]
        while path[-1] != tip and path[-1] in previous:
            path.append(previous[path[-1]])
        path = np.array(path[::-1], np.int64)
        chain = _Edge(path, np.array([dist[tuple(q)] for q in path]), True, edge.junction_clearance)
        extension = _tip_extension(crop, edge)
        arc = chain.arc + extension
        expected = p.part_length_fraction[k] * height_px
        lo, hi = p.search_window[0] * expected, p.search_window[1] * expected
        found = [(i, prominence) for i, prominence in _critical_indices(chain.clearance(clearance), p,
                                                                        prominences=True) if lo <= arc[i] <= hi]
        if found:
            i = max(found, key=lambda item: item[1])[0]
            add_cut(int(path[i, 0]), int(path[i, 1]), True, _direction(chain, i))
        else:
            # Stay out of the junction's inscribed disc: the line must cross the limb, not the body it joins.
            reach = min(expected, edge.arc[-1] + extension - 0.8 * edge.junction_clearance - 1.0)
            i = int(np.clip(np.searchsorted(arc, reach), 1, max(len(arc) - 2, 1)))
            add_cut(int(path[i, 0]), int(path[i, 1]), False, _direction(chain, i))
        cut_arcs.append(chain.arc[i])
    for edge in graph.edges:
        for i in _critical_indices(edge.clearance(clearance), p):
            q = (int(edge.pixels[i, 0]), int(edge.pixels[i, 1]))
            if any(dist.get(q, np.inf) < arc_k + 2.0 for dist, arc_k in zip(distances, cut_arcs)):
                continue
            add_cut(q[0], q[1], True, _direction(edge, i))

    lines = np.array([_border_line(crop, clearance, r, c, minimum, d)
                      for (r, c, minimum), d in zip(cuts, directions)], np.float64).reshape(-1, 2, 2)
    line_ids = np.zeros(crop.shape, np.int32)  # 1 + index of the border line drawn there, 0 elsewhere
    for i, (a, b) in enumerate(lines):
        pa, pb = _extend(a, b, 1.0)
        one = np.zeros(crop.shape, np.uint8)
        cv2.line(one, (int(round(pa[1])), int(round(pa[0]))), (int(round(pb[1])), int(round(pb[0]))), 1,
                 thickness=1, lineType=cv2.LINE_8)
        line_ids[(one != 0) & (line_ids == 0)] = i + 1
    inside = (crop != 0) & (line_ids == 0)
    n_regions, regions_crop = cv2.connectedComponents(inside.view(np.uint8), connectivity=4)
    regions_crop = regions_crop.astype(np.int32) - 1  # background and border lines -> -1
    # Regions are the pieces that hold some of the diagram; the rest are slivers a line cuts off the boundary beside
    # the limb it crosses (they join no region and count as the body).
    holds = np.zeros(n_regions - 1, bool)
    holds[np.unique(regions_crop[(skeleton != 0) & (regions_crop >= 0)])] = True
    slivers = (regions_crop >= 0) & ~holds[np.maximum(regions_crop, 0)]
    keep = np.nonzero(holds)[0]
    remap = np.full(n_regions - 1, -1, np.int32)
    remap[keep] = np.arange(len(keep), dtype=np.int32)
    regions_crop = np.where(regions_crop >= 0, remap[np.maximum(regions_crop, 0)], -1).astype(np.int32)

    # The connectivity graph: regions touching the same border line (4-adjacent to its pixels) are adjacent.
    edges = set()
    cross = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
    for i in range(len(lines)):
        near = cv2.dilate((line_ids == i + 1).astype(np.uint8), cross)
        touching = np.unique(regions_crop[(near != 0) & (regions_crop >= 0)])
        edges.update((int(x), int(y)) for j, x in enumerate(touching) for y in touching[j + 1:])
    part_regions = []
    for k, edge in enumerate(by_part):
        tip_r, tip_c = edge.pixels[0]
        region = int(regions_crop[tip_r, tip_c])
        if region < 0:
            raise GvdError(f"{where}: the {PART_NAMES[k]} branch tip at (u, v) = ({tip_c + c0}, {tip_r + r0}) lies on "
                           f"a border line; the silhouette is too thin there")
        part_regions.append(region)
    degree = np.zeros(len(keep), np.int64)
    for a, b in edges:
        degree[a] += 1
        degree[b] += 1
    if len(set(part_regions)) != len(PART_NAMES) or any(degree[r] != 1 for r in part_regions):
        bad = [PART_NAMES[k] for k, r in enumerate(part_regions) if degree[r] != 1 or part_regions.count(r) > 1]
        raise GvdError(f"{where}: the border lines do not cut off {', '.join(bad)} as terminal regions of the "
                       f"connectivity graph; is the person in the init pose (arms spread, clear of the body)?")

    labels_crop = np.where((regions_crop >= 0) | slivers, LABEL_BODY, LABEL_OUTSIDE).astype(np.int8)
    for k, region in enumerate(part_regions):
        labels_crop[regions_crop == region] = k

    def full(array, fill):
        out = np.full((height, width), fill, dtype=array.dtype)
        out[r0:r1, c0:c1] = array
        return out

    offset = np.array([c0, r0], np.float64)
    critical_uv = np.array([(c + c0, r + r0) for r, c, _ in cuts], np.float64).reshape(-1, 2)
    lines_uv = lines[..., ::-1] + offset
    tips_uv = np.array([(e.pixels[0, 1] + c0, e.pixels[0, 0] + r0) for e in by_part], np.float64)
    return Decomposition(
        camera=camera, silhouette=person, clearance=full(clearance, np.float32(0)),
        diagram=full(skeleton.astype(bool), False), critical_points_uv=critical_uv,
        critical_is_minimum=np.array([m for *_, m in cuts], bool), border_lines_uv=lines_uv,
        regions=full(regions_crop, np.int32(-1)), region_edges=tuple(sorted(edges)),
        part_regions=tuple(part_regions), labels=full(labels_crop, np.int8(LABEL_OUTSIDE)), tips_uv=tips_uv,
        height_px=height_px,
    )


# --- the diagram's graph ---------------------------------------------------------------------------------------------

@dataclass
class _Edge:
    """A chain of skeleton pixels (row, col) in the crop, ordered by geodesic distance from its first pixel; terminal
    chains start at their end point and end next to their junction."""

    pixels: np.ndarray  # (n, 2)
    arc: np.ndarray  # (n,) geodesic distance from pixels[0]
    terminal: bool
    junction_clearance: float  # clearance at the junction it joins (terminal edges), else 0
    junction: int = 0  # id of that junction (terminal edges), else 0

    def clearance(self, clearance: np.ndarray) -> np.ndarray:
        return clearance[self.pixels[:, 0], self.pixels[:, 1]].astype(np.float64)

    def arc_length(self) -> np.ndarray:
        return self.arc


@dataclass
class _Graph:
    edges: list[_Edge]
    n_junctions: int


_OFFSETS8 = ((-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1))
_EIGHT = np.ones((3, 3), bool)


def _skeleton_graph(skeleton: np.ndarray, clearance: np.ndarray, *, inner: bool = True) -> _Graph:
    """The diagram's branches: junctions (where three or more chains meet) split the skeleton into chains; a chain
    holding an end point (one branch, :data:`_BRANCHES_LUT`) is terminal. ``inner=False`` skips the other chains."""
    sk = skeleton != 0
    codes = _neighbour_codes(skeleton)
    ends = sk & (_BRANCHES_LUT[codes] <= 1)
    # Where branches meet, the one-pixel diagram often has two or three pixels of three neighbours and no single pixel
    # with three separate branches: take groups of such pixels, and keep those that three or more chains leave.
    crowded = sk & (_POPCOUNT[codes] >= 3) & ~ends
    groups, n_groups = ndimage.label(crowded, structure=_EIGHT)
    chains, _ = ndimage.label(sk & ~crowded, structure=_EIGHT)
    junction = np.zeros_like(sk)
    for g, box in enumerate(ndimage.find_objects(groups), start=1):
        r0, r1 = max(box[0].start - 1, 0), box[0].stop + 1
        c0, c1 = max(box[1].start - 1, 0), box[1].stop + 1
        around = ndimage.binary_dilation(groups[r0:r1, c0:c1] == g, structure=_EIGHT)
        leaving = np.unique(chains[r0:r1, c0:c1][around])
        if np.count_nonzero(leaving) >= 3:
            junction[r0:r1, c0:c1] |= groups[r0:r1, c0:c1] == g
    junction_ids, n_junctions = ndimage.label(junction, structure=_EIGHT)
    junction_clear = np.zeros(n_junctions + 1)
    np.maximum.at(junction_clear, junction_ids[junction], clearance[junction])
    junction_clear = junction_clear[1:]
    chain_ids, n_chains = ndimage.label(sk & ~junction, structure=_EIGHT)
    edges: list[_Edge] = []
    # Which junction each chain pixel touches (the largest id among its 8 neighbours; chains touch one or two).
    near_junction = ndimage.grey_dilation(junction_ids, footprint=_EIGHT) * (chain_ids > 0)
    for chain, box in enumerate(ndimage.find_objects(chain_ids), start=1):
        if box is None:
            continue
        member = chain_ids[box] == chain
        near = near_junction[box] * member
        touched = np.unique(near[near > 0])
        chain_ends = np.argwhere(member & ends[box])
        terminal = bool(len(chain_ends)) and len(touched) > 0
        if not terminal and not inner:
            continue
        if len(chain_ends):
            start = tuple(chain_ends[0])
        elif len(touched):
            start = tuple(np.argwhere(near > 0)[0])
        else:
            start = tuple(np.argwhere(member)[0])  # a ring with no junction: any start
        order, arc = _geodesic_order(member, start)
        order += (box[0].start, box[1].start)
        j_clear = float(junction_clear[touched - 1].max()) if terminal else 0.0
        edges.append(_Edge(order, arc, terminal, j_clear, int(touched[0]) if terminal else 0))
    return _Graph(edges, n_junctions)


def _geodesic(skeleton: np.ndarray, start: tuple[int, int]) -> tuple[dict, dict]:
    """Chamfer (1, sqrt 2) distances along the diagram from ``start`` to each of its pixels, and each pixel's
    predecessor on the shortest path."""
    import heapq

    h, w = skeleton.shape
    dist = {start: 0.0}
    previous: dict = {}
    heap = [(0.0, start)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[(r, c)]:
            continue
        for dr, dc in _OFFSETS8:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and skeleton[rr, cc]:
                nd = d + (1.4142135623730951 if dr and dc else 1.0)
                if nd < dist.get((rr, cc), np.inf):
                    dist[(rr, cc)] = nd
                    previous[(rr, cc)] = (r, c)
                    heapq.heappush(heap, (nd, (rr, cc)))
    return dist, previous


def _geodesic_order(member: np.ndarray, start: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixels of ``member`` sorted by chamfer (1, sqrt 2) distance from ``start``, and those distances."""
    import heapq

    h, w = member.shape
    dist = {start: 0.0}
    heap = [(0.0, start)]
    done = []
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > dist[(r, c)]:
            continue
        done.append(((r, c), d))
        for dr, dc in _OFFSETS8:
            rr, cc = r + dr, c + dc
            if 0 <= rr < h and 0 <= cc < w and member[rr, cc]:
                nd = d + (1.4142135623730951 if dr and dc else 1.0)
                if nd < dist.get((rr, cc), np.inf):
                    dist[(rr, cc)] = nd
                    heapq.heappush(heap, (nd, (rr, cc)))
    return np.array([p for p, _ in done], np.int64).reshape(-1, 2), np.array([d for _, d in done])


def _neighbour_codes(skeleton: np.ndarray) -> np.ndarray:
    """Per pixel, the 8-bit code of its set neighbours (bit k = _OFFSETS8[k])."""
    padded = np.pad(skeleton != 0, 1)
    h, w = skeleton.shape
    codes = np.zeros((h, w), np.int64)
    for bit, (dr, dc) in enumerate(_OFFSETS8):
        codes |= padded[1 + dr: 1 + dr + h, 1 + dc: 1 + dc + w].astype(np.int64) << bit
    return codes


def _prune(skeleton: np.ndarray, clearance: np.ndarray, order: np.ndarray, p: GvdParams) -> None:
    """Remove spurs in place until every terminal branch sticks out of its junction's disc.

    Per round, only the least significant spur at each junction goes: removing it can turn the junction into a plain pixel and
    so lengthen its neighbour, which must then be judged again.
    """
    centre = np.argwhere(clearance > 0).mean(axis=0)
    while True:
        graph = _skeleton_graph(skeleton, clearance, inner=False)
        if graph.n_junctions == 0:
            return
        shortest: dict[int, tuple[float, _Edge]] = {}
        per_junction: dict[int, int] = {}
        for e in graph.edges:
            per_junction[e.junction] = per_junction.get(e.junction, 0) + 1
        for e in graph.edges:
            # A branch pointing away from the body counts double, one pointing back not at all: a foot's short tip
            # below a noise blob hanging on its side is the limb's continuation, the blob is not.
            weight = (e.arc[-1] + 1.0) * (1.0 + _outwardness(e, centre))
            limit = p.prune_ratio * e.junction_clearance + p.prune_px
            # Two short branches forking off one junction are the two corners of a blunt end: one of them goes.
            if per_junction[e.junction] >= 2:
                limit *= 2.0
            if weight < limit:
                if e.junction not in shortest or weight < shortest[e.junction][0]:
                    shortest[e.junction] = (weight, e)
        if not shortest:
            return
        for _, spur in shortest.values():
            skeleton[spur.pixels[:, 0], spur.pixels[:, 1]] = 0
        # A junction may now keep a redundant corner pixel: thin once more (keeping line ends).
        _thin_kernel(skeleton, order, np.zeros_like(skeleton), _SIMPLE_LUT, _END_LUT)


def _protrusion(edge: _Edge, clearance: np.ndarray) -> float:
    tip_r, tip_c = edge.pixels[0]
    return float(edge.arc[-1] + clearance[tip_r, tip_c] - edge.junction_clearance)


def _outwardness(edge: _Edge, centre: np.ndarray) -> float:
    """Cosine between the branch (junction end to tip) and the direction from the silhouette's centre to the tip:
    1 for a limb's continuation, 0 sideways, -1 pointing back at the body."""
    tip, base = edge.pixels[0].astype(np.float64), edge.pixels[-1].astype(np.float64)
    along, outward = tip - base, tip - centre
    n = np.hypot(*along) * np.hypot(*outward)
    return float(along @ outward / n) if n > 0 else 0.0


def _prune_to_parts(skeleton: np.ndarray, clearance: np.ndarray, order: np.ndarray, max_spur_px: float) -> None:
    """While there are more terminal branches than parts, remove the least significant one if it protrudes less than
    ``max_spur_px`` (in place). Significance is the protrusion weighted by how much the branch points away from the
    body (0.5 sideways): a noise blob on the side of a foot protrudes about as much as the foot's own tip does."""
    centre = np.argwhere(clearance > 0).mean(axis=0)
    while True:
        graph = _skeleton_graph(skeleton, clearance, inner=False)
        terminals = [e for e in graph.edges if e.terminal]
        if len(terminals) <= len(PART_NAMES) or graph.n_junctions == 0:
            return
        candidates = [e for e in terminals if _protrusion(e, clearance) < max_spur_px]
        if not candidates:
            return
        spur = min(candidates, key=lambda e: _protrusion(e, clearance) * (1.5 + _outwardness(e, centre)))
        skeleton[spur.pixels[:, 0], spur.pixels[:, 1]] = 0
        _thin_kernel(skeleton, order, np.zeros_like(skeleton), _SIMPLE_LUT, _END_LUT)


def _label_tips(terminals: list[_Edge], height_px: int, where: str) -> list[_Edge]:
    """Order the five terminal branches as PART_NAMES from their tips: head on top, feet at the bottom, hands between;
    the person's left is the image right (the person faces the front cameras). Check the init-pose arrangement."""
    tips = np.array([e.pixels[0] for e in terminals], np.float64)  # (row, col)
    order = np.argsort(tips[:, 0], kind="stable")
    head = order[0]
    feet = sorted(order[-2:], key=lambda i: -tips[i, 1])  # larger col first: the person's left
    hands = sorted(order[1:3], key=lambda i: -tips[i, 1])
    problems = []
    hr, hc = tips[head]
    for i, name in zip(hands, ("l_hand", "r_hand")):
        if abs(tips[i, 1] - hc) < 0.2 * height_px:
            problems.append(f"{name} tip is only {abs(tips[i, 1] - hc):.0f} px beside the head (arms not spread)")
    if not tips[hands[1], 1] < hc < tips[hands[0], 1]:
        problems.append("both hand tips are on one side of the head")
    if abs(tips[hands[0], 0] - tips[hands[1], 0]) > 0.25 * height_px:
        problems.append(f"the hand tips are {abs(tips[hands[0], 0] - tips[hands[1], 0]):.0f} px apart in height")
    lowest_hand = max(tips[hands[0], 0], tips[hands[1], 0])
    for i, name in zip(feet, ("l_foot", "r_foot")):
        if tips[i, 0] - lowest_hand < 0.35 * height_px:
            problems.append(f"{name} tip is only {tips[i, 0] - lowest_hand:.0f} px below the hands")
    if problems:
        raise GvdError(f"{where}: the five terminal regions are not in the init-pose arrangement (head on top, "
                       f"hands level and spread sideways, feet at the bottom): {'; '.join(problems)}")
    return [terminals[head], terminals[hands[0]], terminals[hands[1]], terminals[feet[0]], terminals[feet[1]]]


def _critical_indices(profile: np.ndarray, p: GvdParams, *, prominences: bool = False) -> list:
    """Indices of critical points along a branch: local minima of the (lightly smoothed) clearance that the clearance
    exceeds by the prominence on both sides, within a few widths. The chain's two ends are never critical. With
    ``prominences``, (index, prominence in px) pairs."""
    n = len(profile)
    if n < 5:
        return []
    smooth = profile.copy()
    smooth[1:-1] = 0.25 * profile[:-2] + 0.5 * profile[1:-1] + 0.25 * profile[2:]
    out = []
    i = 1
    while i < n - 1:
        # A plateau of equal values counts as one minimum at its middle.
        j = i
        while j + 1 < n - 1 and smooth[j + 1] == smooth[i]:
            j += 1
        if smooth[i] < smooth[i - 1] and smooth[i] < smooth[j + 1]:
            m = (i + j) // 2
            value = smooth[m]
            reach = int(np.ceil(3.0 * value + 3.0))
            left = smooth[max(m - reach, 0): m].max()
            right = smooth[m + 1: m + 1 + reach].max()
            need = max(p.min_prominence_px, p.prominence_ratio * value)
            if min(left, right) - value >= need:
                out.append((m, float(min(left, right) - value)))
        i = j + 1
    # Two minima within a width of each other are one constriction: keep the narrower.
    kept: list[tuple[int, float]] = []
    for m, prominence in sorted(out, key=lambda item: smooth[item[0]]):
        if all(abs(m - k) > 2.0 * smooth[k] + 2.0 for k, _ in kept):
            kept.append((m, prominence))
    kept.sort()
    return kept if prominences else [m for m, _ in kept]


def _tip_extension(crop: np.ndarray, edge: _Edge) -> float:
    """Distance from a terminal branch's end pixel to the silhouette's boundary, straight on along the branch."""
    tip = edge.pixels[0].astype(np.float64)
    out = tip - edge.pixels[min(5, len(edge.pixels) - 1)]
    n = np.hypot(*out)
    if n == 0:
        return 0.0
    out /= n
    t = 0.0
    while True:
        rr, cc = np.round(tip + (t + 0.5) * out).astype(int)
        if not (0 <= rr < crop.shape[0] and 0 <= cc < crop.shape[1]) or crop[rr, cc] == 0:
            return t
        t += 0.5


def _direction(edge: _Edge, i: int, reach: int = 3) -> np.ndarray:
    """Unit direction (row, col) of the diagram along ``edge`` at pixel ``i``."""
    a = edge.pixels[max(i - reach, 0)]
    b = edge.pixels[min(i + reach, len(edge.pixels) - 1)]
    d = (b - a).astype(np.float64)
    n = np.hypot(*d)
    return d / n if n > 0 else np.array([1.0, 0.0])


def _border_line(crop: np.ndarray, clearance: np.ndarray, r: int, c: int, minimum: bool,
                 direction: np.ndarray) -> np.ndarray:
    """The border line through diagram pixel (r, c), ``ndarray of shape (2, 2)``, (row, col) of its two ends.

    At a critical point, the line joins the two nearest background pixels on opposite sides (the paper's border
    line). Where that pair is not across the diagram (its two ends less than 120 degrees apart seen from the point, or
    not on the two sides of the diagram's direction), and at part-length cuts, the line is the chord along the normal
    of the diagram's direction.
    """
    if minimum:
        reach = int(np.ceil(clearance[r, c])) + 2
        h, w = crop.shape
        rr0, rr1, cc0, cc1 = max(r - reach, 0), min(r + reach + 1, h), max(c - reach, 0), min(c + reach + 1, w)
        br, bc = np.nonzero(crop[rr0:rr1, cc0:cc1] == 0)
        br, bc = br + rr0, bc + cc0
        d = np.hypot(br - r, bc - c)
        a = int(np.argmin(d))
        va = np.array([br[a] - r, bc[a] - c], np.float64)
        across = (br - r) * va[0] + (bc - c) * va[1] < -0.5 * np.hypot(*va) * d  # more than 120 degrees
        # Both ends must lie off the diagram's line, on its two sides (in a crack the nearest background pixel can
        # lie straight ahead along the diagram, and a line to it crosses nothing).
        side_a = direction[0] * va[1] - direction[1] * va[0]
        side = direction[0] * (bc - c) - direction[1] * (br - r)
        across &= (side * side_a < 0) & (np.abs(side) >= 0.3 * d)
        if across.any() and abs(side_a) >= 0.3 * np.hypot(*va):
            b = int(np.flatnonzero(across)[np.argmin(d[across])])
            return np.array([[br[a], bc[a]], [br[b], bc[b]]], np.float64)
    normal = np.array([-direction[1], direction[0]])
    longest = 2.0 * float(clearance[r, c]) + 3.0  # a chord this long has left the limb (it runs along the body)
    ends = []
    for sign in (1.0, -1.0):
        t = 0.0
        while t < longest:
            t += 0.5
            rr, cc = np.round(np.array([r, c]) + sign * t * normal).astype(int)
            if not (0 <= rr < crop.shape[0] and 0 <= cc < crop.shape[1]) or crop[rr, cc] == 0:
                break
        ends.append((rr, cc))
    return np.array(ends, np.float64)


def _extend(a: np.ndarray, b: np.ndarray, by: float) -> tuple[np.ndarray, np.ndarray]:
    d = b - a
    n = max(np.hypot(*d), 1e-9)
    return a - by * d / n, b + by * d / n


# --- kernels ---------------------------------------------------------------------------------------------------------

def _yokoi_lut() -> npt.NDArray[np.uint8]:
    """256 neighbourhood codes (bit k = neighbour _OFFSETS8[k] is set) -> 1 if the centre is a simple point for
    8-connected foreground: Yokoi's 8-connectivity number is 1."""
    lut = np.zeros(256, np.uint8)
    # Yokoi works on N8 in the order E, NE, N, NW, W, SW, S, SE; _OFFSETS8 is NW, N, NE, E, SE, S, SW, W.
    yokoi_order = (3, 2, 1, 0, 7, 6, 5, 4)
    for code in range(256):
        x = [(code >> yokoi_order[k]) & 1 for k in range(8)]
        xb = [1 - v for v in x]
        connectivity = sum(xb[k] - xb[k] * xb[(k + 1) % 8] * xb[(k + 2) % 8] for k in (0, 2, 4, 6))
        lut[code] = connectivity == 1
    return lut


def _end_lut() -> npt.NDArray[np.uint8]:
    """256 codes -> 1 if the centre is the end of a line: one neighbour, or two that are next to each other on the
    ring (so 4-adjacent: the centre is the tip of a corner). Thinning keeps these so that branches do not retract."""
    lut = np.zeros(256, np.uint8)
    for code in range(256):
        bits = [k for k in range(8) if code >> k & 1]
        lut[code] = len(bits) == 1 or (len(bits) == 2 and (bits[1] - bits[0]) in (1, 7))
    return lut


_SIMPLE_LUT = _yokoi_lut()
_END_LUT = _end_lut()


def _branches_lut() -> npt.NDArray[np.int64]:
    """256 codes -> number of branches leaving the centre: runs of consecutive set neighbours around the ring (ring
    neighbours are 4-adjacent to each other). A line pixel has 2, an end 1 (or 0), a crossing of k lines k."""
    lut = np.zeros(256, np.int64)
    for code in range(256):
        bits = [code >> k & 1 for k in range(8)]
        runs = sum(1 for k in range(8) if bits[k] and not bits[k - 1])
        lut[code] = runs if code != 255 else 1
    return lut


_BRANCHES_LUT = _branches_lut()
_POPCOUNT = np.array([bin(code).count("1") for code in range(256)], np.int64)
_NO_ENDS_LUT = np.zeros(256, np.uint8)


@numba.njit(cache=True)
def _anchors_kernel(mask, near_r, near_c, clearance, min_separation, ratio, out):
    h, w = mask.shape
    for r in range(h):
        for c in range(w):
            if mask[r, c] == 0:
                continue
            best = 0.0
            for dr in range(-1, 2):
                for dc in range(-1, 2):
                    rr, cc = r + dr, c + dc
                    if (dr == 0 and dc == 0) or rr < 0 or rr >= h or cc < 0 or cc >= w or mask[rr, cc] == 0:
                        continue
                    er = float(near_r[r, c] - near_r[rr, cc])
                    ec = float(near_c[r, c] - near_c[rr, cc])
                    sep = (er * er + ec * ec) ** 0.5
                    if sep > best:
                        best = sep
            need = max(min_separation, ratio * 2.0 * clearance[r, c])
            if best >= need:
                out[r, c] = 1


@numba.njit(cache=True)
def _neighbour_code(skel, r, c):
    h, w = skel.shape
    code = 0
    count = 0
    bit = 0
    for dr, dc in ((-1, -1), (-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1)):
        rr, cc = r + dr, c + dc
        if 0 <= rr < h and 0 <= cc < w and skel[rr, cc] != 0:
            code |= 1 << bit
            count += 1
        bit += 1
    return code, count


@numba.njit(cache=True)
def _thin_kernel(skel, order, keep, lut, end_lut):
    """Remove, in ``order`` (flat indices by rising clearance), every pixel not in ``keep`` that is a simple point
    and not a line end by ``end_lut``, sweeping until nothing changes."""
    h, w = skel.shape
    changed = True
    while changed:
        changed = False
        for k in range(order.shape[0]):
            idx = order[k]
            r = idx // w
            c = idx - r * w
            if skel[r, c] == 0 or keep[r, c] != 0:
                continue
            code, count = _neighbour_code(skel, r, c)
            if count == 0 or lut[code] == 0:
                continue
            if end_lut[code] != 0:
                continue
            skel[r, c] = 0
            changed = True
