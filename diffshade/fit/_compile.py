"""The fit's compiled pieces, cached in this process by the problem's structure.

A piece is ``jax.jit(fn)`` lowered and compiled for its example arguments'
shapes; the key is the piece's kind, the static problem (``_problem.Spec``, the
solver) and those shapes, so that refitting the same problem with another
target or start compiles nothing. Across processes, the persistent JAX cache
(``diffshade._xla.enable_compilation_cache``) makes the compile itself a read.

Neighbours: _start.py (the scan), _loop.py (the step), _fit.py (the Jacobian).
"""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["compiled"]

_CACHE: dict = {}
_CACHE_LIMIT = 32


def _shape_key(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((tuple(np.shape(x)), str(jnp.result_type(x))) for x in leaves)


def compiled(kind: str, fn, static, *example):
    """``jax.jit(fn)`` compiled for ``example``'s shapes, cached: ``(compiled, seconds compiling)``."""
    key = (kind, static, _shape_key(example))
    try:
        hit = _CACHE.get(key)
    except TypeError:  # an unhashable user solver: compile every time
        key, hit = None, None
    if hit is not None:
        return hit, 0.0
    t0 = time.perf_counter()
    out = jax.jit(fn).lower(*example).compile()
    seconds = time.perf_counter() - t0
    if key is not None:
        if len(_CACHE) >= _CACHE_LIMIT:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = out
    return out, seconds
