"""Shared helpers of the benchmark scripts: timing, machine description, JSON output with provenance.

Timing rule used everywhere: the function is called once first (compilation and
first-call dispatch excluded), then ``repeats`` times, each call ended with
``jax.block_until_ready``; we report the median (and the minimum, which is less
sensitive to other processes on a shared machine) in milliseconds.

Every result is written by ``write_json``, which adds a ``provenance`` record: the
commit, the sources the script declares it measures (its ``MEASURES``), and a
hash of each of those files, so that ``report.py --check`` can tell when a
result no longer describes the code. The hashing lives in ``report.py``, which
must run without JAX.

Neighbours: every ``benchmarks/*.py`` script imports this; ``report.py`` reads
what they write and regenerates the docs from it.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import statistics
import time
from pathlib import Path

import jax

from diffshade.io import atomic_output, json_ready
from report import ROOT, provenance

__all__ = ["time_call", "time_interleaved", "time_once", "machine_info", "load_average", "write_json",
           "GEOMETRY_STAGE", "RENDER_PIPELINE"]

#: What a geometry-stage figure measures: scene data, the ray back-ends and the G-buffer,
#: and the root modules they use (singular maths, the XLA CPU workarounds, mesh validation).
GEOMETRY_STAGE = ("diffshade/__init__.py", "diffshade/_numerics.py", "diffshade/_xla.py", "diffshade/_validate.py",
                  "diffshade/scene", "diffshade/visibility")
#: What any render measures: the geometry stage, the shading stage (with Lambert's contour
#: formula, which radiosity's form factors share) and the renderer.
RENDER_PIPELINE = (*GEOMETRY_STAGE, "diffshade/_lambert.py", "diffshade/shading", "diffshade/render")

#: Where the full results are written (``--out``'s default).
RESULTS = Path(__file__).resolve().parent / "results"


def arguments(doc: str, quick_help: str | None = None, **parser_options) -> argparse.ArgumentParser:
    """The parser every benchmark starts from: ``doc``'s first paragraph, ``--quick`` and ``--out`` (default ``RESULTS``).

    A script adds its own options to it; ``--out`` is a string, as each script
    has always read it (``Path(args.out) / ...``).
    """
    ap = argparse.ArgumentParser(description=doc.split("\n\n")[0], **parser_options)
    ap.add_argument("--quick", action="store_true", help=quick_help)
    ap.add_argument("--out", default=str(RESULTS), help="folder for the results (default: benchmarks/results)")
    return ap


# The scripts import this module first, so this is (near enough) when the run began.
_STARTED = time.perf_counter()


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


def _one_line(data, keys, digits):
    """``json.dumps(data, indent=2)`` with the values under ``keys`` on one line each, to ``digits`` significant digits."""
    stash = {}

    def rounded(x):
        if isinstance(x, list):
            return [rounded(v) for v in x]
        if isinstance(x, dict):
            return {k: rounded(v) for k, v in x.items()}
        return float(f"{x:.{digits}g}") if digits and isinstance(x, float) and x != 0 else x

    def pull(x):
        if isinstance(x, dict):
            return {k: (put(v) if k in keys else pull(v)) for k, v in x.items()}
        if isinstance(x, list):
            return [pull(v) for v in x]
        return x

    def put(v):
        key = f"@@one-line-{len(stash)}@@"
        stash[key] = json.dumps(rounded(v), separators=(",", ":"))
        return key

    text = json.dumps(pull(data), indent=2)
    for key, value in stash.items():
        text = text.replace(f'"{key}"', value)
    return text


def write_json(path, data, *, script, measures, one_line=(), digits=None) -> Path:
    """Write ``data`` as strict JSON to ``path``, with its ``provenance``; returns the path.

    The JSON rules (``diffshade.io.json_ready``: numpy and JAX values as Python
    ones, non-finite floats as null) and the atomic write are the library's own;
    ``diffshade.io.write_json`` itself is not used because of the one-line option.

    ``script`` is the benchmark's ``__file__``; ``measures`` the paths (relative to
    the repository root, files or folders) whose change could change its figures.
    Both are hashed, with this module (``report.provenance``). Values under the keys
    in ``one_line`` (long per-iteration histories) are written on one line each,
    rounded to ``digits`` significant digits when that is given.
    """
    record = provenance(ROOT, script, measures)
    record["finished_utc"] = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    record["wall_s"] = time.perf_counter() - _STARTED
    data = json_ready({**data, "provenance": record})
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    text = _one_line(data, set(one_line), digits) if one_line else json.dumps(data, indent=2)
    with atomic_output(path) as tmp:  # a run that dies while writing leaves the old result whole
        Path(tmp).write_text(text + "\n")
    return path
