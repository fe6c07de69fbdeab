"""Shared helpers of the benchmark scripts: timing, machine description, JSON output.

Timing rule used everywhere: the function is called once first (compilation and
first-call dispatch excluded), then ``repeats`` times, each call ended with
``jax.block_until_ready``; we report the median (and the minimum, which is less
sensitive to other processes on a shared machine) in milliseconds.

Neighbours: shading_accuracy.py, perf_shading.py.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import numpy as np

__all__ = ["time_call", "time_interleaved", "time_once", "machine_info", "load_average", "write_json"]


def time_once(fn, *args, **kwargs):
    """``(result, seconds)`` of one blocking call (used for the geometry stage)."""
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - t0


def time_call(fn, *args, repeats: int = 7, **kwargs) -> dict:
    """Median/min wall time of ``fn(*args)`` over ``repeats`` calls, compile excluded.

    Returns a dict with ``median_ms``, ``min_ms``, ``first_call_ms`` (compilation
    included) and ``repeats``.
    """
    t0 = time.perf_counter()
    jax.block_until_ready(fn(*args, **kwargs))
    first = time.perf_counter() - t0
    times = []
    for _ in range(max(1, int(repeats))):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args, **kwargs))
        times.append(time.perf_counter() - t0)
    return {
        "median_ms": 1e3 * statistics.median(times),
        "min_ms": 1e3 * min(times),
        "first_call_ms": 1e3 * first,
        "repeats": len(times),
    }


def time_interleaved(fns: dict, repeats: int = 7) -> dict:
    """``time_call`` for several zero-argument functions, timed in turn (A, B, C, A, B, C, ...).

    On a machine shared with other work, load comes and goes; interleaving makes
    it fall on every function alike, so their *ratios* stay meaningful even when
    the absolute times drift. Each function is called twice before timing
    (compilation, first-run allocations).
    """
    first = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first[name] = time.perf_counter() - t0
        jax.block_until_ready(fn())
    times = {name: [] for name in fns}
    for _ in range(max(1, int(repeats))):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t0)
    return {
        name: {
            "median_ms": 1e3 * statistics.median(t),
            "min_ms": 1e3 * min(t),
            "first_call_ms": 1e3 * first[name],
            "repeats": len(t),
        }
        for name, t in times.items()
    }


def load_average():
    """The 1, 5 and 15 minute load averages (None where the OS has none)."""
    try:
        return list(os.getloadavg())
    except OSError:
        return None


def machine_info() -> dict:
    """What the numbers were measured on (CPU count, load, versions)."""
    info = {
        "platform": platform.platform(),
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_backend": jax.default_backend(),
        "devices": [str(d) for d in jax.devices()],
        "cpu_count": os.cpu_count(),
        "processor": platform.processor() or platform.machine(),
    }
    info["loadavg_at_start"] = load_average()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    info["cpu_model"] = line.split(":", 1)[1].strip()
                    break
    except OSError:
        pass
    return info


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, (frozenset, set)):
        return sorted(_jsonable(v) for v in x)
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if np.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, (np.bool_,)):
        return bool(x)
    if isinstance(x, (np.ndarray, jax.Array)):
        return _jsonable(np.asarray(x).tolist())
    return x


def write_json(path, data) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(_jsonable(data), indent=2) + "\n")
    return path
