"""Timing for benchmarks: the one way vhcap measures how long a call takes."""

from __future__ import annotations

import time
from typing import Callable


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
