"""Read, write and pose BVH motion files.

A BVH file has a HIERARCHY (a tree of joints, each with an OFFSET from its parent and a list of CHANNELS) and a
MOTION section (one line of channel values per frame). This module parses it strictly into a :class:`Bvh` record,
computes forward kinematics in file units and axes, guesses the file's length unit and up axis (BVH records neither),
converts to vhcap's world (metres, right-handed, z up) and writes the record back out.

Conventions (those of the original Biovision format, which the CMU conversions follow):

- Rotation channels are Euler angles in degrees, applied in the order written: ``Zrotation Xrotation Yrotation``
  means ``R_local = Rz @ Rx @ Ry`` (each an active rotation about the parent-frame-fixed axis of the joint).
- A joint's local translation is its OFFSET plus its position channels (if any); for the root this gives
  ``root position = OFFSET + (Xposition, Yposition, Zposition)``.
- ``R_global = R_parent @ R_local`` and ``p_global = p_parent + R_parent @ t_local``.
- End Sites become joints named ``<parent>_end`` with no channels; their rotation is their parent's.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import os
import re
from pathlib import Path

import numpy as np
import numpy.typing as npt

from vhcap.formats.files import write_text_atomic

log = logging.getLogger(__name__)

__all__ = [
    "UNITS",
    "Bvh",
    "BvhError",
    "detect_units",
    "detect_up_axis",
    "format_bvh",
    "forward_kinematics",
    "parse_bvh",
    "read_bvh",
    "rest_positions",
    "to_world_matrix",
    "unit_scale",
    "world_positions",
    "write_bvh",
]

#: Metres per file unit for the length units BVH files are seen in. "cmu" is the CMU ASF unit (1/0.45 inch).
UNITS: dict[str, float] = {"m": 1.0, "cm": 0.01, "mm": 0.001, "inch": 0.0254, "cmu": 0.0254 / 0.45}

#: Rest-pose standing height (m) the unit guess aims for: a typical adult.
_TYPICAL_HEIGHT_M = 1.7

_CHANNEL_NAMES = ("Xposition", "Yposition", "Zposition", "Xrotation", "Yrotation", "Zrotation")
_CANONICAL_CHANNEL = {name.lower(): name for name in _CHANNEL_NAMES}

# Tokens that end a CHANNELS list; anything else after CHANNELS n is taken as a channel name.
_STRUCTURE_WORDS = frozenset({"{", "}", "joint", "end", "offset", "channels", "root", "motion", "hierarchy"})

_FRAMES_RE = re.compile(r"^\s*Frames\s*:\s*(\S+)\s*$", re.IGNORECASE)
_FRAME_TIME_RE = re.compile(r"^\s*Frame\s+Time\s*:\s*(\S+)\s*$", re.IGNORECASE)


class BvhError(ValueError):
    """A BVH text or record is malformed; the message names the source, line and the offending value."""


@dataclasses.dataclass(frozen=True)
class Bvh:
    """A parsed BVH file: skeleton tree plus per-frame channel values, in file units and axes.

    Joints are in file (depth-first) order, so ``parents[j] < j`` and joint 0 is the root.

    Attributes:
        names: joint names, unique; End Sites are named ``<parent>_end``.
        parents: int ndarray of shape (J,), parent index per joint, -1 for the root.
        offsets: float64 ndarray of shape (J, 3), OFFSET of each joint in its parent's frame (file units).
        channels: channel names per joint, in file order (canonical spelling, e.g. "Zrotation"); () for End Sites.
        is_end_site: bool ndarray of shape (J,).
        frame_time: seconds per frame, > 0.
        motion: float64 ndarray of shape (F, C), C = total channel count; columns follow joints then channels in
            file order. Rotations in degrees, positions in file units.
        unit: metres per file unit if the caller stated it (``read_bvh(..., unit=)``); None means guess it.
    """

    names: tuple[str, ...]
    parents: npt.NDArray[np.int64]
    offsets: npt.NDArray[np.float64]
    channels: tuple[tuple[str, ...], ...]
    is_end_site: npt.NDArray[np.bool_]
    frame_time: float
    motion: npt.NDArray[np.float64]
    unit: float | None = None

    def __post_init__(self) -> None:
        names = tuple(str(n) for n in self.names)
        n_joints = len(names)
        if n_joints == 0:
            raise BvhError("Bvh: skeleton has no joints")
        if len(set(names)) != n_joints:
            raise BvhError(f"Bvh: joint names are not unique: {names}")
        parents = _frozen(np.asarray(self.parents, dtype=np.int64).reshape(-1))
        offsets = _frozen(np.asarray(self.offsets, dtype=np.float64))
        is_end_site = _frozen(np.asarray(self.is_end_site, dtype=bool).reshape(-1))
        channels = tuple(tuple(_canonical_channel(c) for c in chans) for chans in self.channels)
        if parents.shape != (n_joints,) or offsets.shape != (n_joints, 3) or is_end_site.shape != (n_joints,):
            raise BvhError(
                f"Bvh: {n_joints} names but parents {parents.shape}, offsets {offsets.shape}, "
                f"is_end_site {is_end_site.shape} (expected ({n_joints},), ({n_joints}, 3), ({n_joints},))"
            )
        if len(channels) != n_joints:
            raise BvhError(f"Bvh: {n_joints} joints but {len(channels)} channel lists")
        if parents[0] != -1 or np.any(parents[1:] < 0) or np.any(parents >= np.arange(n_joints)):
            raise BvhError(f"Bvh: parents must be -1 for joint 0 only and parents[j] < j, got {parents.tolist()}")
        # Depth-first order (each joint's parent is the previous joint or one of its ancestors) is what lets the
        # writer emit the tree without reordering the motion columns.
        ancestors: list[int] = [0]
        for j in range(1, n_joints):
            while ancestors and ancestors[-1] != parents[j]:
                ancestors.pop()
            if not ancestors:
                raise BvhError(f"Bvh: joints are not in depth-first order at joint {j} ({names[j]!r})")
            ancestors.append(j)
        for j in np.flatnonzero(is_end_site):
            if channels[j] or np.any(parents == j) or j == 0:
                raise BvhError(f"Bvh: end site {names[j]!r} must be a non-root leaf without channels")
        n_channels = sum(len(c) for c in channels)
        motion = _frozen(np.asarray(self.motion, dtype=np.float64))
        if motion.ndim != 2 or motion.shape[1] != n_channels:
            raise BvhError(f"Bvh: motion must have shape (F, {n_channels}), got {motion.shape}")
        if not np.all(np.isfinite(offsets)) or not np.all(np.isfinite(motion)):
            raise BvhError("Bvh: offsets and motion must be finite")
        frame_time = float(self.frame_time)
        if not (math.isfinite(frame_time) and frame_time > 0):
            raise BvhError(f"Bvh: frame_time must be positive and finite, got {self.frame_time!r}")
        unit = None if self.unit is None else unit_scale(self.unit)
        for field, value in (("names", names), ("parents", parents), ("offsets", offsets), ("channels", channels),
                             ("is_end_site", is_end_site), ("frame_time", frame_time), ("motion", motion),
                             ("unit", unit)):
            object.__setattr__(self, field, value)

    @property
    def n_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def n_joints(self) -> int:
        return len(self.names)

    @property
    def fps(self) -> float:
        return 1.0 / self.frame_time

    def index(self, name: str) -> int:
        """Index of the joint called ``name``; KeyError listing the names if there is none."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f"no joint {name!r}; joints are {', '.join(self.names)}") from None

    def children(self, j: int) -> tuple[int, ...]:
        """Indices of joint ``j``'s children, in file order."""
        return tuple(int(c) for c in np.flatnonzero(self.parents == j))

    def channel_columns(self, j: int) -> slice:
        """Columns of ``motion`` holding joint ``j``'s channels."""
        start = sum(len(c) for c in self.channels[:j])
        return slice(start, start + len(self.channels[j]))


def _frozen(array: np.ndarray) -> np.ndarray:
    array = np.array(array, copy=True)  # never freeze the caller's own array
    array.flags.writeable = False
    return array


def _canonical_channel(name: str) -> str:
    try:
        return _CANONICAL_CHANNEL[name.lower()]
    except KeyError:
        raise BvhError(f"Bvh: unknown channel {name!r}; expected one of {', '.join(_CHANNEL_NAMES)}") from None


# ----------------------------------------------------------------------------------------------------------- parsing


class _Tokens:
    """The HIERARCHY part of a BVH text as (token, line number) pairs, with error helpers naming the source."""

    def __init__(self, tokens: list[tuple[str, int]], source: str, end_line: int) -> None:
        self.tokens = tokens
        self.source = source
        self.end_line = end_line  # the line reported for "ran out of tokens" (the MOTION line or the last line)
        self.pos = 0

    def error(self, line: int, message: str) -> BvhError:
        return BvhError(f"{self.source}, line {line}: {message}")

    def peek(self) -> tuple[str, int] | None:
        return self.tokens[self.pos] if self.pos < len(self.tokens) else None

    def next(self, expected: str) -> tuple[str, int]:
        token = self.peek()
        if token is None:
            raise self.error(self.end_line, f"expected {expected}, found the end of the HIERARCHY section")
        self.pos += 1
        return token

    def expect(self, word: str) -> int:
        token, line = self.next(repr(word))
        if token.lower() != word.lower():
            raise self.error(line, f"expected {word!r}, found {token!r}")
        return line

    def number(self, what: str) -> float:
        token, line = self.next(what)
        try:
            value = float(token)
        except ValueError:
            raise self.error(line, f"expected {what} (a number), found {token!r}") from None
        if not math.isfinite(value):
            raise self.error(line, f"expected a finite {what}, found {token!r}")
        return value


def parse_bvh(text: str, *, source: str = "<string>") -> Bvh:
    """Parse BVH text into a :class:`Bvh`.

    Accepts tabs, CRLF, any spacing, braces on the JOINT line or their own, case-insensitive keywords and channel
    names, and numbers like ``.03333``. Rejects, with a :class:`BvhError` naming ``source`` and the line: a missing
    HIERARCHY or MOTION section, unbalanced braces, more than one ROOT, unknown or repeated channels, a CHANNELS count
    that does not match the names given, a data line count that differs from ``Frames:`` (either way), a data line
    with the wrong number of values, non-numeric or non-finite values and a frame time that is not positive.
    Memory use is bounded by the size of ``text`` whatever the header claims.
    """
    lines = text.removeprefix("\ufeff").split("\n")
    motion_index = next((i for i, ln in enumerate(lines) if ln.lstrip()[:6].lower() == "motion"
                         and ln.split()[0].lower() == "motion"), None)
    header_end = len(lines) if motion_index is None else motion_index
    tokens = [(tok, i + 1) for i, ln in enumerate(lines[:header_end]) for tok in ln.split()]
    stream = _Tokens(tokens, source, header_end + 1 if motion_index is not None else max(len(lines), 1))

    first = stream.peek()
    if first is None or first[0].lower() != "hierarchy":
        found = "nothing" if first is None else repr(first[0])
        raise stream.error(1 if first is None else first[1], f"expected 'HIERARCHY', found {found}")
    stream.pos += 1
    names, parents, offsets, channels, is_end = _parse_hierarchy(stream)
    if motion_index is None:
        raise BvhError(f"{source}, line {len(lines)}: expected a 'MOTION' section after the HIERARCHY, found none")
    if lines[motion_index].split()[1:]:
        raise BvhError(f"{source}, line {motion_index + 1}: expected 'MOTION' alone on its line, "
                       f"found {lines[motion_index].strip()!r}")
    n_channels = sum(len(c) for c in channels)
    if n_channels == 0:
        raise BvhError(f"{source}, line {motion_index + 1}: the HIERARCHY declares no channels")
    frame_time, motion = _parse_motion(lines, motion_index + 1, n_channels, source)
    return Bvh(names=tuple(names), parents=np.array(parents, dtype=np.int64), offsets=np.array(offsets),
               channels=tuple(channels), is_end_site=np.array(is_end, dtype=bool), frame_time=frame_time,
               motion=motion)


def _parse_hierarchy(stream: _Tokens) -> tuple[list[str], list[int], list[tuple[float, float, float]],
                                               list[tuple[str, ...]], list[bool]]:
    """ROOT and its subtree, iteratively (a deep or hostile file cannot exhaust the Python stack)."""
    names: list[str] = []
    parents: list[int] = []
    offsets: list[tuple[float, float, float]] = []
    channels: list[tuple[str, ...]] = []
    is_end: list[bool] = []
    has_offset: list[bool] = []
    open_blocks: list[tuple[int, int]] = []  # (joint, line of its '{')

    def open_joint(name: str, parent: int, end_site: bool) -> None:
        brace_line = stream.expect("{")
        names.append(name)
        parents.append(parent)
        offsets.append((0.0, 0.0, 0.0))
        channels.append(())
        is_end.append(end_site)
        has_offset.append(False)
        open_blocks.append((len(names) - 1, brace_line))

    stream.expect("ROOT")
    open_joint(_joint_name(stream, "ROOT"), -1, False)
    while open_blocks:
        joint, brace_line = open_blocks[-1]
        token, line = stream.next(f"'}}' closing {names[joint]!r} (opened at line {brace_line})")
        word = token.lower()
        if word == "offset":
            if has_offset[joint]:
                raise stream.error(line, f"second OFFSET in {names[joint]!r}")
            offsets[joint] = tuple(stream.number(f"OFFSET {axis} of {names[joint]!r}") for axis in "xyz")
            has_offset[joint] = True
        elif word == "channels" and not is_end[joint]:
            if channels[joint]:
                raise stream.error(line, f"second CHANNELS in {names[joint]!r}")
            channels[joint] = _channel_list(stream, line, names[joint])
        elif word == "joint" and not is_end[joint]:
            open_joint(_joint_name(stream, "JOINT"), joint, False)
        elif word == "end" and not is_end[joint]:
            stream.expect("Site")
            open_joint(f"{names[joint]}_end", joint, True)
        elif word == "}":
            if not has_offset[joint]:
                raise stream.error(line, f"{names[joint]!r} (opened at line {brace_line}) has no OFFSET")
            open_blocks.pop()
        else:
            where = f"End Site of {names[parents[joint]]!r}" if is_end[joint] else repr(names[joint])
            allowed = "OFFSET or '}'" if is_end[joint] else "OFFSET, CHANNELS, JOINT, End Site or '}'"
            raise stream.error(line, f"expected {allowed} in {where}, found {token!r}")
    extra = stream.peek()
    if extra is not None:
        if extra[0].lower() == "root":
            raise stream.error(extra[1], "found a second ROOT; only files with one skeleton are supported")
        raise stream.error(extra[1], f"expected 'MOTION' after the ROOT block closed, found {extra[0]!r} "
                                     "(unbalanced braces?)")
    return _unique(names), parents, offsets, channels, is_end


def _joint_name(stream: _Tokens, keyword: str) -> str:
    name, line = stream.next(f"a name after {keyword}")
    if name in ("{", "}"):  # other keywords are fine as names: "ROOT Root" is common
        raise stream.error(line, f"expected a joint name after {keyword}, found {name!r}")
    return name


def _channel_list(stream: _Tokens, line: int, joint: str) -> tuple[str, ...]:
    count_token, _ = stream.next("a channel count")
    try:
        count = int(count_token)
    except ValueError:
        raise stream.error(line, f"expected a channel count after CHANNELS in {joint!r}, found {count_token!r}") \
            from None
    found: list[str] = []
    while (token := stream.peek()) is not None and token[0].lower() not in _STRUCTURE_WORDS:
        name, name_line = token
        canonical = _CANONICAL_CHANNEL.get(name.lower())
        if canonical is None:
            raise stream.error(name_line, f"unknown channel {name!r} in {joint!r}; expected one of "
                                          f"{', '.join(_CHANNEL_NAMES)}")
        if canonical in found:
            raise stream.error(name_line, f"channel {canonical} repeated in {joint!r}")
        found.append(canonical)
        stream.pos += 1
    if count != len(found):
        raise stream.error(line, f"CHANNELS of {joint!r} says {count} but {len(found)} channel names follow")
    return tuple(found)


def _unique(names: list[str]) -> list[str]:
    """Make names unique by suffixing repeats (``Head_end`` clashing with a real joint becomes ``Head_end_2``)."""
    seen: set[str] = set()
    out = []
    for name in names:
        candidate, k = name, 2
        while candidate in seen:
            candidate, k = f"{name}_{k}", k + 1
        if candidate != name:
            log.warning("BVH joint name %r repeated; renamed %r", name, candidate)
        seen.add(candidate)
        out.append(candidate)
    return out


def _parse_motion(lines: list[str], start: int, n_channels: int, source: str
                  ) -> tuple[float, npt.NDArray[np.float64]]:
    """``Frames:``, ``Frame Time:`` and the data lines from ``lines[start:]``; line numbers in errors are 1-based."""
    content = [(i, ln) for i, ln in enumerate(lines[start:], start) if ln.strip()]

    def header(k: int, pattern: re.Pattern[str], what: str) -> tuple[str, int]:
        if k >= len(content):
            raise BvhError(f"{source}, line {len(lines)}: expected '{what}' after MOTION, found the end of the file")
        i, ln = content[k]
        match = pattern.match(ln)
        if match is None:
            raise BvhError(f"{source}, line {i + 1}: expected '{what} <value>', found {ln.strip()[:80]!r}")
        return match.group(1), i + 1

    frames_token, frames_line = header(0, _FRAMES_RE, "Frames:")
    try:
        n_frames = int(frames_token)
    except ValueError:  # also the int() digit limit on absurdly long numbers
        n_frames = -1
    if n_frames < 0:
        raise BvhError(f"{source}, line {frames_line}: expected a frame count >= 0 after 'Frames:', "
                       f"found {frames_token[:40]!r}")
    time_token, time_line = header(1, _FRAME_TIME_RE, "Frame Time:")
    try:
        frame_time = float(time_token)
    except ValueError:
        frame_time = math.nan
    if not (math.isfinite(frame_time) and frame_time > 0):
        raise BvhError(f"{source}, line {time_line}: expected a positive frame time after 'Frame Time:', "
                       f"found {time_token[:40]!r}")

    # Count before converting: a header claiming 10**12 frames over two data lines fails here, allocating nothing.
    data = content[2:]
    if len(data) < n_frames:
        last = data[-1][0] + 1 if data else time_line
        raise BvhError(f"{source}, line {last}: truncated: 'Frames: {n_frames}' (line {frames_line}) but the file "
                       f"ends after {len(data)} data lines")
    if len(data) > n_frames:
        raise BvhError(f"{source}, line {data[n_frames][0] + 1}: more data lines than 'Frames: {n_frames}' "
                       f"(line {frames_line}); found {len(data)}")
    motion = np.empty((n_frames, n_channels), dtype=np.float64)
    for f, (i, ln) in enumerate(data):
        values = ln.split()
        if len(values) != n_channels:
            raise BvhError(f"{source}, line {i + 1}: frame {f} has {len(values)} values, expected {n_channels} "
                           "(one per channel)")
        for c, value in enumerate(values):
            try:
                motion[f, c] = float(value)
            except ValueError:
                raise BvhError(f"{source}, line {i + 1}: value {c + 1} of frame {f} is not a number: "
                               f"{value[:40]!r}") from None
        if not np.all(np.isfinite(motion[f])):
            c = int(np.flatnonzero(~np.isfinite(motion[f]))[0])
            raise BvhError(f"{source}, line {i + 1}: value {c + 1} of frame {f} is not finite: {values[c][:40]!r}")
    return frame_time, motion


def read_bvh(path: str | os.PathLike[str], *, unit: float | str | None = None) -> Bvh:
    """Read a BVH file; ``unit`` (metres per file unit, or a name in :data:`UNITS`) overrides the unit guess."""
    path = Path(path)
    raw = path.read_bytes()
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line = raw[: exc.start].count(b"\n") + 1
        raise BvhError(f"{path}, line {line}: not UTF-8 text (byte {exc.start})") from None
    bvh = parse_bvh(text, source=str(path))
    return bvh if unit is None else dataclasses.replace(bvh, unit=unit_scale(unit))


# ------------------------------------------------------------------------------------------------------- kinematics


def _axis_rotations(axis: str, degrees: npt.NDArray[np.float64]) -> npt.NDArray[np.float64]:
    """Rotation matrices of shape (F, 3, 3) about the x, y or z axis by ``degrees`` of shape (F,)."""
    radians = np.deg2rad(degrees)
    c, s = np.cos(radians), np.sin(radians)
    r = np.zeros(degrees.shape + (3, 3))
    i, j = {"X": (1, 2), "Y": (2, 0), "Z": (0, 1)}[axis]  # the plane the rotation turns, right-handed
    k = 3 - i - j
    r[:, k, k] = 1.0
    r[:, i, i] = c
    r[:, j, j] = c
    r[:, i, j] = -s
    r[:, j, i] = s
    return r


def forward_kinematics(bvh: Bvh, *, frames: npt.ArrayLike | slice | None = None
                       ) -> tuple[npt.NDArray[np.float64], npt.NDArray[np.float64]]:
    """Global joint positions and orientations, in file units and axes.

    Args:
        bvh: the clip.
        frames: frame indices or a slice to evaluate (default: all frames).

    Returns:
        positions_in_file: ndarray of shape (F, J, 3).
        file_from_joint: ndarray of shape (F, J, 3, 3), each joint's global rotation (End Sites: the parent's).
    """
    motion = bvh.motion if frames is None else bvh.motion[frames]
    motion = np.atleast_2d(motion)
    n_frames, n_joints = motion.shape[0], bvh.n_joints
    positions = np.zeros((n_frames, n_joints, 3))
    rotations = np.zeros((n_frames, n_joints, 3, 3))
    column = 0
    for j in range(n_joints):
        rotation = np.broadcast_to(np.eye(3), (n_frames, 3, 3))
        translation = np.broadcast_to(bvh.offsets[j], (n_frames, 3)).copy()
        for name in bvh.channels[j]:
            values = motion[:, column]
            column += 1
            axis = "XYZ".index(name[0])
            if name.endswith("position"):
                translation[:, axis] += values
            else:
                rotation = rotation @ _axis_rotations(name[0], values)
        parent = int(bvh.parents[j])
        if parent < 0:
            positions[:, j] = translation
            rotations[:, j] = rotation
        else:
            positions[:, j] = positions[:, parent] + np.einsum("fab,fb->fa", rotations[:, parent], translation)
            rotations[:, j] = rotations[:, parent] @ rotation
    return positions, rotations


def rest_positions(bvh: Bvh) -> npt.NDArray[np.float64]:
    """Joint positions of shape (J, 3) in the rest pose (all channels zero, root at its OFFSET), file units."""
    positions = np.zeros((bvh.n_joints, 3))
    for j in range(bvh.n_joints):
        parent = int(bvh.parents[j])
        positions[j] = bvh.offsets[j] + (positions[parent] if parent >= 0 else 0.0)
    return positions


# ------------------------------------------------------------------------------------------------ units and axes


def unit_scale(unit: float | str) -> float:
    """Metres per file unit from a name in :data:`UNITS` or a positive number."""
    if isinstance(unit, str):
        try:
            return UNITS[unit.lower()]
        except KeyError:
            raise BvhError(f"unknown unit {unit!r}; expected a number or one of {', '.join(UNITS)}") from None
    scale = float(unit)
    if not (math.isfinite(scale) and scale > 0):
        raise BvhError(f"unit must be a positive number of metres per file unit, got {unit!r}")
    return scale


def detect_up_axis(bvh: Bvh) -> npt.NDArray[np.float64]:
    """Guess the file's up axis, one of ±x, ±y, ±z as a unit vector of shape (3,) in file coordinates.

    Heuristic, on the rest pose and independent of joint names and of where the arms point (T-pose, A-pose or
    arms down): walk from the root to the first joint with several children (the pelvis; skipping e.g. a floor-level
    "Root" above it). Of its child subtrees, the upper body is the one with the most leaves (head and hands, versus
    one foot per leg). Up is the axis with the largest component of the vector from the pelvis to the upper body's
    first branching joint (the chest, where neck and arms part), signed by that component. If the tree gives no
    clear answer (no branching, a tie, a zero vector) it falls back to +y, the BVH custom, with a warning.
    """
    positions = rest_positions(bvh)
    children = [bvh.children(j) for j in range(bvh.n_joints)]
    leaves = np.array([0 if kids else 1 for kids in children])
    for j in range(bvh.n_joints - 1, 0, -1):  # children come after parents, so this sums leaves bottom-up
        leaves[bvh.parents[j]] += leaves[j]

    def first_branch(j: int) -> int:
        while len(children[j]) == 1:
            j = children[j][0]
        return j

    pelvis = first_branch(0)
    up = None
    if children[pelvis]:
        counts = sorted((int(leaves[c]), c) for c in children[pelvis])
        if len(counts) == 1 or counts[-1][0] > counts[-2][0]:
            chest = first_branch(counts[-1][1])
            pelvis_to_chest = positions[chest] - positions[pelvis]
            if np.max(np.abs(pelvis_to_chest)) > 1e-9 * max(1.0, float(np.max(np.abs(positions)))):
                up = pelvis_to_chest
    if up is None:
        log.warning("cannot tell the up axis of this BVH skeleton from its tree; assuming +y")
        return np.array([0.0, 1.0, 0.0])
    axis = int(np.argmax(np.abs(up)))
    result = np.zeros(3)
    result[axis] = np.sign(up[axis])
    return result


def detect_units(bvh: Bvh, *, up: npt.ArrayLike | str | None = None) -> tuple[float, str]:
    """Guess metres per file unit: ``(scale, name)`` with name a key of :data:`UNITS`.

    Heuristic: the rest-pose height (highest minus lowest joint along the up axis, from :func:`detect_up_axis`
    unless given) times each candidate scale is compared with a typical adult's 1.7 m in log distance,
    ``|log(height * scale / 1.7)|``, and the nearest candidate wins. The candidates differ by a factor of at least
    2.2 ("inch" vs "cmu"), so children and tall adults (1.0-2.1 m) get the right answer; the head End Site and the
    toe tips stand in for the crown and the soles, so CMU skeletons measure about 1.4 m.
    """
    up_axis = detect_up_axis(bvh) if up is None else _up_vector(up)
    heights = rest_positions(bvh) @ up_axis
    height = float(heights.max() - heights.min())
    if not height > 0:
        log.warning("BVH rest pose has no height; assuming metres")
        return 1.0, "m"
    name = min(UNITS, key=lambda n: abs(math.log(height * UNITS[n] / _TYPICAL_HEIGHT_M)))
    return UNITS[name], name


def _up_vector(up: npt.ArrayLike | str) -> npt.NDArray[np.float64]:
    if isinstance(up, str):
        text = up.strip().lower()
        sign = -1.0 if text.startswith("-") else 1.0
        axis = text.lstrip("+-")
        if axis not in ("x", "y", "z"):
            raise BvhError(f"up axis must be one of x, y, z, -x, -y, -z, got {up!r}")
        vector = np.zeros(3)
        vector["xyz".index(axis)] = sign
        return vector
    vector = np.asarray(up, dtype=np.float64).reshape(-1)
    if vector.shape != (3,) or np.count_nonzero(vector) != 1 or abs(float(np.sum(np.abs(vector))) - 1) > 1e-12:
        raise BvhError(f"up axis must be a unit coordinate vector such as (0, 1, 0), got {up!r}")
    return vector


def to_world_matrix(up: npt.ArrayLike | str) -> npt.NDArray[np.float64]:
    """``world_from_file`` rotation of shape (3, 3), det +1, taking the file's ``up`` axis to world +z.

    It is the smallest rotation that does so (a quarter turn about the axis ``up x z``, or a half turn about x for
    -z), so for a Y-up file ``(x, y, z)_file -> (x, -z, y)_world``: left/right stays on x and the BVH +z (forward in
    CMU files) becomes world -y. Handedness is kept, so a person's left stays their left.
    """
    up_in_file = _up_vector(up)
    z = np.array([0.0, 0.0, 1.0])
    if up_in_file @ z > 0:
        return np.eye(3)
    if up_in_file @ z < 0:
        return np.diag([1.0, -1.0, -1.0])
    axis = np.cross(up_in_file, z)  # unit, as both are orthogonal unit vectors; Rodrigues for a quarter turn
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + cross + cross @ cross


def world_positions(bvh: Bvh, *, unit: float | str | None = None, up: npt.ArrayLike | str | None = None,
                    frames: npt.ArrayLike | slice | None = None) -> npt.NDArray[np.float64]:
    """Joint positions in vhcap's world: ndarray of shape (F, J, 3), metres, right-handed, z up.

    ``unit`` (metres per file unit or a :data:`UNITS` name) defaults to ``bvh.unit`` and then to
    :func:`detect_units`; ``up`` (e.g. "y", "-z" or a unit vector, in file axes) defaults to :func:`detect_up_axis`.
    """
    up_in_file = detect_up_axis(bvh) if up is None else _up_vector(up)
    if unit is not None:
        scale = unit_scale(unit)
    elif bvh.unit is not None:
        scale = bvh.unit
    else:
        scale = detect_units(bvh, up=up_in_file)[0]
    positions_in_file, _ = forward_kinematics(bvh, frames=frames)
    return scale * positions_in_file @ to_world_matrix(up_in_file).T


# ----------------------------------------------------------------------------------------------------------- writing


def format_bvh(bvh: Bvh) -> str:
    """The BVH text of ``bvh``: tab-indented HIERARCHY, then MOTION with values as ``%.6f``.

    End Site names are not stored in BVH; :func:`parse_bvh` names them ``<parent>_end`` again.
    """
    for name in bvh.names:
        if not name or any(ch.isspace() or ch in "{}" for ch in name):
            raise BvhError(f"joint name {name!r} cannot be written to BVH (empty, or has whitespace or braces)")
    out: list[str] = ["HIERARCHY"]
    depth_of = np.zeros(bvh.n_joints, dtype=int)
    open_joints: list[int] = []

    def close_until(parent: int) -> None:
        while open_joints and open_joints[-1] != parent:
            out.append("\t" * depth_of[open_joints.pop()] + "}")

    for j in range(bvh.n_joints):
        parent = int(bvh.parents[j])
        close_until(parent)
        depth = 0 if parent < 0 else depth_of[parent] + 1
        depth_of[j] = depth
        pad = "\t" * depth
        if parent < 0:
            out.append(f"ROOT {bvh.names[j]}")
        elif bvh.is_end_site[j]:
            out.append(f"{pad}End Site")
        else:
            out.append(f"{pad}JOINT {bvh.names[j]}")
        out.append(pad + "{")
        out.append(pad + "\tOFFSET " + " ".join(f"{v:.6f}" for v in bvh.offsets[j]))
        if not bvh.is_end_site[j]:
            out.append(pad + f"\tCHANNELS {len(bvh.channels[j])}" + "".join(f" {c}" for c in bvh.channels[j]))
        open_joints.append(j)
    close_until(-1)
    out += ["MOTION", f"Frames: {bvh.n_frames}", f"Frame Time: {bvh.frame_time!r}"]
    row_format = " ".join(["%.6f"] * bvh.motion.shape[1])
    out += [row_format % tuple(row) for row in bvh.motion]
    return "\n".join(out) + "\n"


def write_bvh(path: str | os.PathLike[str], bvh: Bvh) -> None:
    """Write ``bvh`` to ``path`` atomically (a temporary file beside it, then ``os.replace``)."""
    path = Path(path)
    text = format_bvh(bvh)
    write_text_atomic(path, text)
