"""Timing for benchmarks: the one way vhcap measures how long a call takes."""

from __future__ import annotations

import os
import platform
import time
from typing import Callable

import llvmlite.binding as llvm
import numba
import numpy as np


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


#: The vector extensions a benchmark's figures depend on, in the order they are listed.
VECTOR_EXTENSIONS = ("sse4.2", "avx", "avx2", "fma", "avx512f", "avx512bw", "avx512vl", "neon", "asimd", "sve")


def machine() -> dict[str, str]:
    """What a benchmark ran on: the CPU (model, family/model/stepping, numba's name for it), its vector extensions,
    the cores this process may use, and the versions of the libraries the figures depend on."""
    info: dict[str, str] = {}
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as cpuinfo:
            for line in cpuinfo:
                key, _, value = line.partition(":")
                key = key.strip()
                if key in ("model name", "cpu family", "model", "stepping", "flags", "Features") and key not in info:
                    info[key] = value.strip()
                if not line.strip() and info:
                    break  # the first processor's block is enough
    except OSError:
        pass
    host = llvm.get_host_cpu_name()
    flags = set((info.get("flags") or info.get("Features") or "").replace("_", ".").split())
    flags |= {name for name, on in llvm.get_host_cpu_features().items() if on}
    model = info.get("model name") or platform.processor() or platform.machine()
    if "cpu family" in info:
        model += f" (family {info['cpu family']}, model {info.get('model', '?')}, stepping {info.get('stepping', '?')})"
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return {
        "cpu": model,
        "numba_cpu": host,
        "vector": " ".join(ext for ext in VECTOR_EXTENSIONS if ext in flags) or "none found",
        "cores": str(cores),
        "versions": f"python {platform.python_version()}, numpy {np.__version__}, numba {numba.__version__}",
    }
