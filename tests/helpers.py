"""Shared test helpers: float64 central differences and tree comparison."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def central_difference(f, x, h=1e-6):
    """Central-difference gradient of scalar ``f`` at array ``x`` (float64)."""
    x = np.asarray(x, dtype=np.float64)
    g = np.zeros_like(x)
    flat = x.reshape(-1)
    for k in range(flat.size):
        e = np.zeros_like(flat)
        e[k] = h
        g.reshape(-1)[k] = (float(f((flat + e).reshape(x.shape))) - float(f((flat - e).reshape(x.shape)))) / (2 * h)
    return g


def tree_allclose(a, b, rtol=1e-7, atol=0.0):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        return False
    return all(np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol) for x, y in zip(la, lb))


def all_finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(jnp.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))
