"""Calibration boards: their geometry, their printed image, and finding their corners in a picture.

The board frame, the same for checkerboards and ChArUco boards (and, for the board lying on the floor, the world
frame of the rig that ``vhcap-calib`` writes):

- the origin is the inner corner at the bottom left of the printed board (the printed board's top-left square is
  black, as OpenCV draws ChArUco boards);
- x runs to the right along the bottom row of inner corners, y up the printed board, z = x × y out of the printed face,
  so a board lying face up on the floor has z up and the floor at z = 0;
- corner ``id`` k is OpenCV's: row r = k // columns from the top, column c = k % columns from the left.

A plain checkerboard looks the same turned half a turn when its numbers of inner corners are both odd or both even,
so its corners cannot be numbered the same way by every camera: such a board is fine for intrinsics, but the floor
board has to be a ChArUco board or a checkerboard with one odd and one even count (e.g. 7x6, 9x6).
"""

from __future__ import annotations

import functools
import logging
from dataclasses import dataclass

import cv2
import numpy as np
import numpy.typing as npt

log = logging.getLogger(__name__)

BOARD_KINDS = ("checkerboard", "charuco")

#: Printed albedo of the board's black squares and of its paper (used by the synthetic studio too).
BLACK, WHITE = 0.06, 0.86


class BoardError(ValueError):
    """A board description that cannot be used; the message names the field."""


@dataclass(frozen=True)
class Board:
    """A planar calibration board.

    ``corners`` is the number of inner corners (columns, rows), OpenCV's ``patternSize``; the board has one more
    square each way. ``square`` is the side of a square in metres. ChArUco boards have a marker of side
    ``marker * square`` in each white square, from the OpenCV dictionary ``dictionary``.
    """

    kind: str = "checkerboard"
    corners: tuple[int, int] = (7, 6)
    square: float = 0.1
    marker: float = 0.75
    dictionary: str = "DICT_4X4_250"

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise BoardError(f"board kind {self.kind!r}: expected one of {', '.join(BOARD_KINDS)}")
        try:
            columns, rows = (int(v) for v in self.corners)
        except (TypeError, ValueError):
            raise BoardError(f"board corners {self.corners!r}: expected (columns, rows) of inner corners") from None
        if columns < 3 or rows < 2 or (columns, rows) != tuple(self.corners):
            raise BoardError(f"board corners {self.corners!r}: need at least 3x2 inner corners, as whole numbers")
        if columns == rows:
            raise BoardError(
                f"board corners {columns}x{rows}: a square board looks the same turned a quarter turn; "
                "use different numbers of columns and rows"
            )
        object.__setattr__(self, "corners", (columns, rows))
        if not (isinstance(self.square, (int, float)) and 0.0 < float(self.square) < 10.0):
            raise BoardError(f"board square {self.square!r}: expected a side length in metres, e.g. 0.1")
        object.__setattr__(self, "square", float(self.square))
        if self.kind == "charuco":
            if not 0.2 <= self.marker <= 0.95:
                raise BoardError(f"board marker {self.marker!r}: expected the marker side as a fraction of the square")
            if not hasattr(cv2.aruco, self.dictionary) or not self.dictionary.startswith("DICT_"):
                raise BoardError(f"board dictionary {self.dictionary!r}: not an OpenCV ArUco dictionary name")
            needed = (columns + 1) * (rows + 1) // 2
            if needed > _dictionary_size(self.dictionary):
                raise BoardError(
                    f"board dictionary {self.dictionary}: has fewer markers than the {needed} a "
                    f"{columns}x{rows} ChArUco board needs"
                )

    # -- geometry ------------------------------------------------------------------------------------

    @property
    def n_corners(self) -> int:
        return self.corners[0] * self.corners[1]

    @property
    def squares(self) -> tuple[int, int]:
        """(columns, rows) of squares."""
        return self.corners[0] + 1, self.corners[1] + 1

    @property
    def symmetric(self) -> bool:
        """Does the board look the same turned half a turn (so that corner numbering is ambiguous)?"""
        return self.kind == "checkerboard" and sum(self.corners) % 2 == 0

    @functools.cached_property
    def points_in_board(self) -> npt.NDArray[np.float64]:
        """ndarray of shape (N, 3): every inner corner in the board frame (metres), indexed by corner id."""
        columns, rows = self.corners
        ids = np.arange(columns * rows)
        row, column = ids // columns, ids % columns
        points = np.stack([column * self.square, (rows - 1 - row) * self.square, np.zeros(len(ids))], axis=-1)
        points.setflags(write=False)
        return points

    @property
    def extent_in_board(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the printed board, its white margin of one square included."""
        columns, rows = self.corners
        return (-2 * self.square, (columns + 1) * self.square, -2 * self.square, (rows + 1) * self.square)

    def describe(self) -> str:
        text = f"{self.kind} {self.corners[0]}x{self.corners[1]} inner corners, {self.square * 100:g} cm squares"
        return text + (f", {self.dictionary} markers" if self.kind == "charuco" else "")

    # -- printing --------------------------------------------------------------------------------------

    def image(self, pixels_per_square: int = 48) -> npt.NDArray[np.float32]:
        """The printed board with a white margin of one square, albedo 0..1, ``(H, W)`` float32.

        Image rows run down the printed board. Pixel (col, row) centre = board point
        (x_min + (col + 0.5) * s, y_max - (row + 0.5) * s) with s = square / pixels_per_square and
        (x_min, _, _, y_max) = :attr:`extent_in_board`.
        """
        n = int(pixels_per_square)
        columns, rows = self.squares
        if self.kind == "charuco":
            size = ((columns + 2) * n, (rows + 2) * n)
            printed = self._opencv_board().generateImage(size, marginSize=n, borderBits=1)
            albedo = np.where(printed > 127, WHITE, BLACK).astype(np.float32)
        else:
            square_row, square_column = np.mgrid[0 : (rows + 2) * n, 0 : (columns + 2) * n] // n - 1
            inside = (square_row >= 0) & (square_row < rows) & (square_column >= 0) & (square_column < columns)
            black = inside & ((square_row + square_column) % 2 == 0)
            albedo = np.where(black, BLACK, WHITE).astype(np.float32)
        return albedo

    def _opencv_board(self) -> cv2.aruco.CharucoBoard:
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard(self.squares, self.square, self.marker * self.square, dictionary)


@functools.lru_cache(maxsize=None)
def _dictionary_size(name: str) -> int:
    dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))
    return int(dictionary.bytesList.shape[0])


# -- detection -----------------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class Detection:
    """The board's corners found in one image: ``ids`` (N,) int64 and ``pixels_uv`` (N, 2) float64, (u, v)."""

    ids: npt.NDArray[np.int64]
    pixels_uv: npt.NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.ids)


def detect(
    image: npt.NDArray[np.uint8], board: Board, *, min_corners: int = 6, scales: tuple[int, ...] = (1, 2, 3),
    thorough: bool = False, why: list[str] | None = None,
) -> Detection | None:
    """Find ``board`` in a BGR or grey uint8 image; None when it is not there (or too little of it is).

    Checkerboards are found whole or not at all (OpenCV's sector-based detector); ChArUco boards may be partly hidden:
    at least ``min_corners`` corners, not all on one line, are needed. The image is searched at each of ``scales`` in
    turn until the board is found (up to 1000 px a side): boards far away, with squares of a few pixels, are found
    only in the upsampled image. Corners are then refined by :func:`refine_corners`.

    ``thorough`` adds the passes that make a checkerboard as likely to be found as by OpenCV's most permissive
    settings (without image normalisation, and at half size for images over 1000 px): for folders of a few stills,
    where every image counts; a video's frames are many, and these passes would double the time of frames without
    the board. ``why``, when given, receives the reason a board found by OpenCV was not kept.
    """
    grey = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if grey.dtype != np.uint8:
        raise ValueError(f"detect: expected a uint8 image, got {grey.dtype}")
    scales = tuple(s for s in scales if s == 1 or max(grey.shape) * s <= _MAX_UPSAMPLED_SIDE) or (1,)
    _last_scale.clear()
    if board.kind == "charuco":
        return _detect_charuco(grey, board, min_corners, scales)
    return _detect_checkerboard(grey, board, scales, thorough, why)


#: OpenCV's sector-based detector, in the order tried: normalised and accurate at each scale (exhaustive at the last),
#: then, when thorough, exhaustive without normalisation (it finds boards under uneven light that normalisation
#: flattens), and exhaustive at half size (large images of near boards, whose squares are a hundred pixels and more).
_SB_FLAGS = cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_ACCURACY


def _checkerboard_passes(shape: tuple[int, ...], scales: tuple[int, ...], thorough: bool) -> list[tuple[float, int]]:
    passes = [(float(scale), _SB_FLAGS | (cv2.CALIB_CB_EXHAUSTIVE if scale == scales[-1] else 0)) for scale in scales]
    if thorough:
        passes.append((1.0, cv2.CALIB_CB_EXHAUSTIVE))
        if max(shape) > _MAX_UPSAMPLED_SIDE:
            passes.append((0.5, cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_NORMALIZE_IMAGE))
    return passes


def _detect_checkerboard(grey: npt.NDArray[np.uint8], board: Board, scales: tuple[int, ...], thorough: bool,
                         why: list[str] | None) -> Detection | None:
    columns, rows = board.corners
    grid = None
    for scale, flags in _checkerboard_passes(grey.shape, scales, thorough):
        if scale == 1.0:
            image = grey
        else:
            shrink = scale < 1.0
            image = cv2.resize(grey, None, fx=scale, fy=scale,
                               interpolation=cv2.INTER_AREA if shrink else cv2.INTER_CUBIC)
        found, corners = cv2.findChessboardCornersSB(image, (columns, rows), flags=flags)
        if not found:
            continue
        corners = _from_scaled(np.asarray(corners, np.float64).reshape(-1, 2), scale)
        grid, reason = _canonical_order(grey, corners.reshape(rows, columns, 2), board)
        if grid is not None:
            _last_scale.append(int(scale) if scale >= 1 else 1)
            break
        log.debug("checkerboard found at scale %g, but rejected: %s", scale, reason)
        if why is not None:
            why.append(reason)
    if grid is None:
        return None
    ids = np.arange(columns * rows, dtype=np.int64)
    return Detection(ids=ids, pixels_uv=refine_corners(grey, ids, grid.reshape(-1, 2), board))


_MAX_UPSAMPLED_SIDE = 1000
_last_scale: list[int] = []  # the scale the last detection succeeded at, for detection_scale()


def detection_scale() -> int | None:
    """The image scale at which the last :func:`detect` call found its board (None if it found none).

    Frames of one recording show the board at similar sizes, so callers try that scale first for the next frame.
    """
    return _last_scale[-1] if _last_scale else None


def scales_from(preferred: int | None, scales: tuple[int, ...] = (1, 2, 3)) -> tuple[int, ...]:
    """``scales`` with ``preferred`` first."""
    if preferred is None or preferred not in scales:
        return scales
    return (preferred,) + tuple(s for s in scales if s != preferred)
#: Corner refinement: a window of this fraction of the shortest neighbouring square side, in an image upsampled so
#: that this side is at least _REFINE_MIN_SIDE pixels (measured on the synthetic studio: 0.05-0.1 px where OpenCV's
#: own sub-pixel positions are 0.1-0.4 px off on small, foreshortened squares).
_REFINE_WINDOW_FRACTION = 0.4
_REFINE_MIN_SIDE = 8.0
_REFINE_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)


def _to_scaled(pixels_uv: np.ndarray, scale: float) -> np.ndarray:
    # cv2.resize by a factor keeps pixel areas: pixel centre u goes to scale * u + (scale - 1) / 2.
    return pixels_uv * scale + (scale - 1) / 2.0


def _from_scaled(pixels_uv: np.ndarray, scale: float) -> np.ndarray:
    return (pixels_uv - (scale - 1) / 2.0) / scale


def refine_corners(
    grey: npt.NDArray[np.uint8], ids: npt.NDArray[np.int64], pixels_uv: npt.NDArray[np.float64], board: Board,
    *, window_fraction: float = _REFINE_WINDOW_FRACTION,
) -> npt.NDArray[np.float64]:
    """Sub-pixel corner positions (N, 2) by OpenCV's saddle-point refinement, with a window fitted to each corner.

    The window of each corner is ``window_fraction`` of the distance to its nearest detected neighbour on the board
    grid, so that it never reaches the next corner, however foreshortened the board is.
    """
    columns = board.corners[0]
    row, column = ids // columns, ids % columns
    position = {int(i): k for k, i in enumerate(ids)}
    nearest = np.full(len(ids), np.inf)
    for k, (r, c) in enumerate(zip(row, column)):
        for dr, dc in ((0, 1), (1, 0), (0, -1), (-1, 0)):
            if 0 <= c + dc < columns:
                other = position.get(int((r + dr) * columns + c + dc))
                if other is not None:
                    nearest[k] = min(nearest[k], float(np.linalg.norm(pixels_uv[other] - pixels_uv[k])))
    if not np.isfinite(nearest).all():
        return pixels_uv.copy()  # a lone corner: nothing to size the window on
    scale = int(np.clip(np.ceil(_REFINE_MIN_SIDE / max(nearest.min(), 1e-6)), 1, 3))
    image = grey if scale == 1 else cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
    scaled = _to_scaled(pixels_uv, scale)
    refined = np.empty_like(scaled)
    windows = np.clip(np.floor(window_fraction * nearest * scale), 2, 8).astype(int)
    for window in np.unique(windows):
        chosen = windows == window
        start = np.ascontiguousarray(scaled[chosen], np.float32).reshape(-1, 1, 2)
        refined[chosen] = cv2.cornerSubPix(image, start, (int(window), int(window)), (-1, -1),
                                           _REFINE_CRITERIA).reshape(-1, 2)
    refined = _from_scaled(refined, scale)
    moved = np.linalg.norm(refined - pixels_uv, axis=1) > 0.5 * nearest
    refined[moved] = pixels_uv[moved]  # a refinement that ran off to another feature is not kept
    return refined


#: The square-colour test of a found checkerboard: a square is miscoloured when its brightness lies on the wrong side
#: of the threshold between the two colours' medians by more than this fraction of their difference (so that glare,
#: vignetting or an extrapolated outer square slightly off the board do not count), and a found board is rejected
#: when any of its inner squares, or more than this fraction of the squares along one side of its outer ring, are.
_COLOUR_MARGIN = 0.25
_RING_SIDE_MAX_WRONG = 0.34
_MIN_CONTRAST = 15.0


def _canonical_order(grey: npt.NDArray[np.uint8], grid: npt.NDArray[np.float64],
                     board: Board) -> tuple[np.ndarray | None, str]:
    """Renumber a checkerboard's corners ``(rows, columns, 2)`` so that corner 0 is the printed top-left one.

    Returns (grid, "") or (None, why) when the squares around the corners do not alternate black and white as the
    board's do: OpenCV sometimes takes the board's outer edge, against its white margin, for a row of corners in
    small images, and then one side of the outer ring of squares is all white.

    OpenCV numbers the grid from whichever end it finds first. Seen from the front, the printed board is not
    mirrored, so "right" along a row and "down" a column must turn clockwise in the image (v points down); then the
    colours of the inner squares (those between found corners, never extrapolated) tell the board from the board
    turned half a turn: square (i, j) of the print, counted from the top-left corner square, is black when i + j is
    even, and for a board with an odd and an even count of corners the half turn swaps the colours of all of them.
    """
    along_row = grid[0, -1] - grid[0, 0]
    down_column = grid[-1, 0] - grid[0, 0]
    if along_row[0] * down_column[1] - along_row[1] * down_column[0] < 0:
        grid = grid[::-1]
    # Every square of the board, the outer ones included (their far corners extrapolated a square out).
    extended = np.concatenate([2 * grid[:1] - grid[1:2], grid, 2 * grid[-1:] - grid[-2:-1]], axis=0)
    extended = np.concatenate([2 * extended[:, :1] - extended[:, 1:2], extended,
                               2 * extended[:, -1:] - extended[:, -2:-1]], axis=1)
    centres = 0.25 * (extended[:-1, :-1] + extended[1:, :-1] + extended[:-1, 1:] + extended[1:, 1:])
    blurred = cv2.GaussianBlur(grey, (3, 3), 0).astype(np.float64)
    h, w = blurred.shape
    u = np.clip(np.round(centres[..., 0]).astype(int), 0, w - 1)
    v = np.clip(np.round(centres[..., 1]).astype(int), 0, h - 1)
    brightness = blurred[v, u]
    i, j = np.mgrid[0 : centres.shape[0], 0 : centres.shape[1]]
    black = (i + j) % 2 == 0
    inner = np.zeros(black.shape, bool)
    inner[1:-1, 1:-1] = True
    if not board.symmetric and brightness[~black & inner].mean() < brightness[black & inner].mean():
        grid, brightness = grid[::-1, ::-1], brightness[::-1, ::-1]
    # Whatever the numbering, squares of one colour are those of one parity.
    dark_class = black if np.median(brightness[black & inner]) <= np.median(brightness[~black & inner]) else ~black
    dark, light = np.median(brightness[dark_class & inner]), np.median(brightness[~dark_class & inner])
    contrast = light - dark
    if contrast < _MIN_CONTRAST:
        return None, f"the squares differ by only {contrast:.0f} grey levels (at least {_MIN_CONTRAST:.0f} needed)"
    threshold = 0.5 * (dark + light)
    margin = _COLOUR_MARGIN * contrast
    wrong = np.where(dark_class, brightness > threshold + margin, brightness < threshold - margin)
    if wrong[inner].any():
        return None, f"{int(wrong[inner].sum())} of the {int(inner.sum())} inner squares have the other colour"
    for side, squares in (("top", wrong[0]), ("bottom", wrong[-1]), ("left", wrong[:, 0]), ("right", wrong[:, -1])):
        if squares.mean() > _RING_SIDE_MAX_WRONG:
            return None, (f"{int(squares.sum())} of the {squares.size} outer squares along its {side} side have the "
                          "other colour (its edge against the margin taken for a row of corners?)")
    return grid, ""


@functools.lru_cache(maxsize=8)
def _charuco_detector(board: Board) -> cv2.aruco.CharucoDetector:
    parameters = cv2.aruco.DetectorParameters()
    parameters.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_NONE  # the ChArUco corners are refined instead
    return cv2.aruco.CharucoDetector(board._opencv_board(), detectorParams=parameters)


def _detect_charuco(
    grey: npt.NDArray[np.uint8], board: Board, min_corners: int, scales: tuple[int, ...],
) -> Detection | None:
    detector = _charuco_detector(board)
    best_ids, best_corners = None, None
    for scale in scales:
        image = grey if scale == 1 else cv2.resize(grey, None, fx=scale, fy=scale, interpolation=cv2.INTER_CUBIC)
        corners, ids, _, _ = detector.detectBoard(image)
        if ids is not None and (best_ids is None or len(ids) > len(best_ids)):
            _last_scale.append(scale)
            best_ids = np.asarray(ids, np.int64).ravel()
            best_corners = _from_scaled(np.asarray(corners, np.float64).reshape(-1, 2), scale)
        if best_ids is not None and len(best_ids) == board.n_corners:
            break
    if best_ids is None or len(best_ids) < min_corners:
        return None
    if detector.getBoard().checkCharucoCornersCollinear(best_ids.astype(np.int32).reshape(-1, 1)):
        return None
    order = np.argsort(best_ids)
    ids, pixels_uv = best_ids[order], best_corners[order]
    # Markers sit in the white squares, 1/8 of a square from a corner for the usual 0.75 marker: a smaller window.
    fraction = min(_REFINE_WINDOW_FRACTION, 0.5 * (1.0 - board.marker))
    return Detection(ids=ids, pixels_uv=refine_corners(grey, ids, pixels_uv, board, window_fraction=fraction))
