"""The messages between the capture clients and the server, as Python records (see :mod:`vhcap.formats.wire` for
the bytes)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt


@dataclass
class ClientFrame:
    """What one client sends for one frame."""

    views: tuple[str, ...]
    hull_rle: bytes
    features2d: npt.NDArray[np.float32]  # (V, 5, 2) pixels (u, v), NaN where not tracked
    confidence2d: npt.NDArray[np.float32]  # (V, 5)
    timings_ms: dict[str, float] = field(default_factory=dict)


#: Points (triangulated features, the server's predictions) further than this from the world origin, metres, are no
#: measurements: a receiver treats them as unknown.
MAX_RANGE_M = 100.0
