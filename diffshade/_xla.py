"""The places where diffshade works around XLA's CPU back-end, in one file.

Each entry says what XLA does, what diffshade does instead, and the benchmark
that justifies it (``benchmarks/``; figures in ``docs/benchmarks.md``). Code
elsewhere calls these helpers instead of repeating the workaround, so that a
fixed XLA needs one change here.
"""

from __future__ import annotations

import os
import warnings

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


# ------------------------------------------------------------------ radiosity's solves

def map_unbatched(fn, *xs):
    """``jax.vmap(fn)(*xs)``, one slice of the leading axis at a time (``lax.map``).

    What XLA does: a vmapped (batched) LAPACK ``getrf`` / ``trsm`` (an LU solve per
    colour channel) deadlocked XLA's CPU thread pool when every worker thread sat
    inside a batched kernel waiting for work queued behind another. What diffshade
    does: the channels go through one unbatched kernel each, in sequence, which
    never deadlocked; for 3 channels the lost parallelism is at most 3x on the
    factorisation, and the LU is no longer the cost of a radiosity fit. Seen in
    ``fits/fit_cornell_walls.py`` (the Jacobian of a radiosity fit through the
    LU solve) and timed in ``benchmarks/radiosity.py`` (section "solvers", the
    ``direct`` rows).
    """
    return lax.map(lambda args: fn(*args), xs)


def argmax_nonnegative(score):
    """Index of a maximum of a nonnegative ``(N,)`` score, in one integer max-reduction.

    What XLA does: its CPU ``argmax`` (a two-operand reduction) took 2.5x as long
    as everything else in a progressive-refinement shot together
    (``benchmarks/radiosity.py``, the ``progressive`` rows). What diffshade does:
    for nonnegative IEEE floats the bit pattern read as an integer orders like
    the value, so the index is packed into the pattern's low ``ceil(log2 N)``
    bits and one integer ``max`` finds both. The winner is a maximum up to a
    relative ``2^(log2 N - mantissa bits)`` (1e-12 in float64, 5e-4 in float32
    at N = 4096), which is all progressive refinement needs: any patch within
    that of the most unshot power is as good a shooter.
    """
    n = score.shape[0]
    if score.dtype.itemsize < 4:  # float16 / bfloat16: pack in float32
        score = score.astype(jnp.float32)
    int_type = jnp.int64 if score.dtype == jnp.float64 else jnp.int32
    bits = max(1, int(np.ceil(np.log2(n))))
    low = (1 << bits) - 1
    key = lax.bitcast_convert_type(score, int_type) & int_type(~low) | jnp.arange(n, dtype=int_type)
    return jnp.max(key) & int_type(low)


def callback_unless(condition, callback, *args):
    """``jax.debug.callback(callback, *args)``, run only when ``condition`` is False.

    What XLA does: host callbacks from its CPU runtime can hang with asynchronous
    dispatch (jax-ml/jax#25861); a ``benchmarks/radiosity.py`` run hung once with
    every thread waiting in one. What diffshade does: a solve that converged
    never calls back to the host, so the path every converged solve takes has no
    callback. (Under ``vmap`` the condition is batched and the callback runs;
    the callback then sees the whole batch.)
    """
    lax.cond(jnp.all(condition), lambda *a: None, lambda *a: jax.debug.callback(callback, *a), *args)


# ------------------------------------------------------------------ the geometry stage's ray kernels

def xyz_columns(a):
    """The x, y, z components of ``a`` (N, 3) as three (N, 1) columns, for kernels written per component.

    What XLA does: on its CPU back-end an elementwise expression over arrays with
    a trailing axis of length 3, and any length-3 reduction, runs several times
    slower than the same arithmetic on separate component arrays (measured: the
    Lambert contour kernel 1.2e7 against 1.6e6 triangle pairs/s,
    ``radiosity/_form_factors.py``; ``_numerics.dot3`` in the shading stage,
    docs/benchmarks.md). What diffshade does: the brute-force ray/triangle
    kernel (``visibility/_jax_rays.py``) keeps every ray and triangle quantity
    as separate x, y, z arrays, broadcast (rays, 1) against (1, triangles),
    and the z-buffer (``visibility/_raster.py``) lays its blocks out with the
    pixels innermost, so that the reduction over triangles runs across rows.
    Throughput of both: ``benchmarks/backend_speed.py`` (``jax_ms``) and
    ``benchmarks/raster_speed.py``.
    """
    return tuple(a[:, k : k + 1] for k in range(3))


# ------------------------------------------------------------------ the fit's cold start

def device_array(a, dtype=None):
    """``a`` (array-like) as a JAX array of ``dtype`` (default: its own), copied in by ``jax.device_put``.

    What JAX does: ``jnp.asarray`` of a host array dispatches a small compiled
    conversion, which in a fresh process is compiled once per shape and dtype,
    milliseconds each; the geometry stage hands over tens of arrays, and a warm
    ``diffshade fit`` is about a second (``benchmarks/cold_start.py``). What
    diffshade does: the host array is converted by numpy and put on the device
    as it is, which compiles nothing. Use it for geometry-stage constants, not
    inside traced code.
    """
    return jax.device_put(np.asarray(a, dtype=None if dtype is None else np.dtype(dtype)))


#: Environment variable: ``0`` (or ``off``, ``false``, ``no``) keeps the persistent cache off;
#: a path puts it there instead of ``$XDG_CACHE_HOME/diffshade/jax``.
CACHE_ENV = "DIFFSHADE_JAX_CACHE"

_cache = {"checked": False, "dir": None}


def _default_cache_dir() -> str:
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "diffshade", "jax")


def enable_compilation_cache() -> str | None:
    """Switch JAX's persistent compilation cache on (once per process); returns its folder, or None.

    What XLA does: every new process compiles every program again; in a cold
    ``diffshade fit`` of the demo problem compilation was most of the time
    (``benchmarks/cold_start.py``, docs/benchmarks.md). What diffshade does: the
    first ``prepare`` or ``fit`` of a process points JAX's persistent cache at
    ``$XDG_CACHE_HOME/diffshade/jax`` (``~/.cache/diffshade/jax``), so that a
    second process reads the compiled programs instead of compiling them. JAX
    caches only programs that took at least a second to compile by default; the
    geometry stage's and the fit's pieces take less each, so the threshold is
    set to 0 here. JAX still traces and lowers a program before it can look it
    up; the fit's pieces skip that too, as ``jax.export`` programs kept in the
    folder's ``exported/`` (``diffshade/fit/_compile.py``).

    Called lazily, never at import (no ``jax.config.update`` at import time). A
    cache folder the user configured (``jax_compilation_cache_dir``, or the
    ``JAX_COMPILATION_CACHE_DIR`` variable) is kept with all its settings.
    ``DIFFSHADE_JAX_CACHE=0`` opts out; ``DIFFSHADE_JAX_CACHE=/path`` picks the
    folder.
    """
    if _cache["checked"]:
        return _cache["dir"]
    _cache["checked"] = True
    configured = jax.config.jax_compilation_cache_dir
    if configured:
        _cache["dir"] = configured
        return configured
    choice = os.environ.get(CACHE_ENV, "").strip()
    if choice.lower() in ("0", "off", "false", "no"):
        return None
    folder = choice or _default_cache_dir()
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as err:  # a read-only home, say: compile as without a cache, and say so
        warnings.warn(
            f"diffshade: cannot create the compilation cache folder {folder!r} ({err.strerror or err}); "
            f"every process compiles again. Set {CACHE_ENV}=/a/writable/folder, or {CACHE_ENV}=0 to silence this.",
            stacklevel=3,
        )
        return None
    jax.config.update("jax_compilation_cache_dir", folder)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    _cache["dir"] = folder
    return folder
