"""Gradient noise: Perlin's improved noise in 2-D and 3-D, and the fractal textures built on it.

Perlin noise (K. Perlin, "Improving Noise", SIGGRAPH 2002). Space is cut into
unit cells by the integer lattice; each lattice point ``c`` gets a pseudo-random
gradient ``g_c`` from a hash. Inside a cell, with ``f = p - floor(p)``, each of
the ``2^d`` corners ``c`` contributes the linear ramp ``g_c . (p - c)``, and the
ramps are blended multilinearly with the weights ``fade(f_k)`` or
``1 - fade(f_k)``, where the quintic ``fade(t) = 6 t^5 - 15 t^4 + 10 t^3`` has
``fade' = fade'' = 0`` at 0 and 1. Hence:

- at a lattice point the noise is 0 and its gradient is that point's ``g_c``
  (every other corner's weight, and the weight's derivative, vanish there);
- the noise is C2: across a cell face the first and second derivatives agree
  (the 1985 cubic ``3 t^2 - 2 t^3`` was only C1, whose jumping second
  derivative showed as creases in bump maps, Perlin's reason for the quintic).

The hash is Perlin's: a permutation ``P`` of 0..255 (here
``numpy.random.default_rng(seed).permutation(256)``, so ``seed`` picks the
table) and, for corner ``(i, j, k)``, ``h = P[(P[(P[i] + j) % 256] + k) % 256]``
with every index taken mod 256 (``h = P[(P[i] + j) % 256]`` in 2-D). The
gradient is ``G3[h % 16]`` in 3-D, Perlin's 12 cube-edge directions
``(+-1, +-1, 0), (+-1, 0, +-1), (0, +-1, +-1)`` followed by ``(1, 1, 0),
(0, -1, 1), (-1, 1, 0), (0, -1, -1)`` to make 16 (the order his ``grad``'s bit
tests give), and ``G2[h % 8]`` in 2-D, the four diagonals and the four axes.
Values lie in about [-1, 1]: 1 at a cell centre whose corner gradients all
point toward it.

The fractal sums over octaves ``k = 0 .. octaves - 1`` (all with the same table):

- ``fbm``: ``sum_k gain^k noise(lacunarity^k p)``, fractional Brownian motion;
- ``turbulence``: ``sum_k gain^k |noise(lacunarity^k p)|``;
- ``marble``: ``sin(frequency x + amplitude turbulence(p))``, in [-1, 1];
- ``wood``: rings ``frac(frequency r + amplitude fbm(p))``, in [0, 1), with
  ``r`` the distance from the z axis (from the origin in 2-D).

All are pure ``jnp`` and jit-able, and differentiable in ``p`` and in the float
parameters (``lacunarity``, ``gain``, ``frequency``, ``amplitude``). ``floor``
and ``frac`` have derivative 0 and 1 (the noise is continuous across the cell
faces where they jump; ``wood``'s rings really are discontinuous and
differentiate as a sawtooth); ``|.|`` has a finite derivative at 0 (JAX takes
1), and ``r``, a norm, has gradient 0 on the axis (``safe_norm``). So no
gradient is NaN.

Neighbours: ``_procedural.py`` (periodic uv patterns), ``_mapping.py`` (where
``p`` and ``uv`` come from).
"""

from __future__ import annotations

import functools
import itertools

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import safe_norm
from .._validate import positive_int
from ..scene import concrete
from ._mapping import _points

__all__ = ["perlin", "fbm", "turbulence", "marble", "wood", "GRADIENTS_2D", "GRADIENTS_3D"]

#: Perlin's 2002 gradient set, indexed by ``hash % 16``.
GRADIENTS_3D = np.array(
    [[1, 1, 0], [-1, 1, 0], [1, -1, 0], [-1, -1, 0],
     [1, 0, 1], [-1, 0, 1], [1, 0, -1], [-1, 0, -1],
     [0, 1, 1], [0, -1, 1], [0, 1, -1], [0, -1, -1],
     [1, 1, 0], [0, -1, 1], [-1, 1, 0], [0, -1, -1]],
    dtype=np.float64,
)  # fmt: skip

#: The 2-D set, indexed by ``hash % 8``: the diagonals, then the axes.
GRADIENTS_2D = np.array([[1, 1], [-1, 1], [1, -1], [-1, -1], [1, 0], [-1, 0], [0, 1], [0, -1]], dtype=np.float64)


@functools.lru_cache(maxsize=16)
def _permutation(seed: int) -> np.ndarray:
    """Perlin's table for ``seed``, doubled to 512 entries so that ``P[P[i] + j]`` needs no modulo."""
    perm = np.random.default_rng(seed).permutation(256).astype(np.int32)
    return np.concatenate([perm, perm])


def _fade(t):
    return t * t * t * (t * (6.0 * t - 15.0) + 10.0)


def _seed(seed, where: str) -> int:
    return positive_int(seed, "seed", where=where, minimum=0)


def perlin(p, seed=0):
    """Perlin's improved gradient noise at ``p`` (module docstring): 0 on the integer lattice, C2, in about [-1, 1].

    Args:
        p: ``(..., 2)`` or ``(..., 3)`` points.
        seed: integer >= 0 choosing the permutation table (static).

    Returns:
        ``(...)`` noise values, in ``p``'s floating dtype.
    """
    p = _points(p, "p", (2, 3), "perlin")
    return _perlin(p, _seed(seed, "perlin"))


# jit: one program per shape and seed instead of some 50 small operations dispatched one by one;
# inside a caller's jit it is inlined. The 2^d corners are one batch axis, so each level of the
# hash is one gather (a loop over the corners made 8x the gathers and took about 4x as long to compile).
@functools.partial(jax.jit, static_argnums=1)
def _perlin(p, seed: int):
    table = jnp.asarray(_permutation(seed))
    dim = p.shape[-1]
    grads = jnp.asarray(GRADIENTS_3D if dim == 3 else GRADIENTS_2D, dtype=p.dtype)
    corners = np.array(list(itertools.product((0, 1), repeat=dim)))  # (2^d, d)
    cell = jnp.floor(p)
    f = p - cell
    i = jnp.mod(cell, 256.0).astype(jnp.int32)[..., None, :] + corners  # mod: the period; keeps large |p| in range
    h = table[i[..., 0]]
    for k in range(1, dim):
        h = table[h + i[..., k]]
    ramp = jnp.sum(grads[h % grads.shape[0]] * (f[..., None, :] - corners), axis=-1)
    w = _fade(f)[..., None, :]
    weight = jnp.prod(jnp.where(corners == 1, w, 1.0 - w), axis=-1)
    return jnp.sum(weight * ramp, axis=-1)


def _finite(x, name: str, where: str, positive: bool = False):
    """``x``, checked finite (and > 0) when it is concrete; traced values pass (they are fitted)."""
    c = concrete(x)
    if c is not None and not (c.shape == () and np.isfinite(c) and (c > 0 or not positive)):
        raise ValueError(f"{where}: {name} must be a finite number{' > 0' if positive else ''}, got {x!r}")
    return x


def _octaves(p, octaves, lacunarity, gain, seed, where, fold):
    octaves = positive_int(octaves, "octaves", where=where)
    lacunarity = _finite(lacunarity, "lacunarity", where, positive=True)
    gain = _finite(gain, "gain", where)
    p = _points(p, "p", (2, 3), where)
    return _fractal(p, lacunarity, gain, octaves, _seed(seed, where), fold)


@functools.partial(jax.jit, static_argnums=(3, 4, 5))
def _fractal(p, lacunarity, gain, octaves: int, seed: int, fold: str):
    # every octave in one batch: scales and amplitudes as running products, so that
    # d/dgain is finite at gain = 0 too (gain ** k with k = 0 would give 0 * inf there)
    ones = jnp.ones((1,), p.dtype)
    scale = jnp.cumprod(jnp.concatenate([ones, jnp.full((octaves - 1,), lacunarity, p.dtype)]))
    amplitude = jnp.cumprod(jnp.concatenate([ones, jnp.full((octaves - 1,), gain, p.dtype)]))
    n = _perlin(scale.reshape((octaves,) + (1,) * p.ndim) * p, seed)
    n = jnp.abs(n) if fold == "abs" else n
    return jnp.sum(amplitude.reshape((octaves,) + (1,) * (n.ndim - 1)) * n, axis=0)


def fbm(p, octaves=5, lacunarity=2.0, gain=0.5, seed=0):
    """Fractional Brownian motion ``sum_{k < octaves} gain^k perlin(lacunarity^k p)``.

    Bounded by about ``sum_k |gain|^k`` (2 for the defaults, as ``octaves`` grows).

    Args:
        p: ``(..., 2)`` or ``(..., 3)``.
        octaves: integer >= 1 (static).
        lacunarity: frequency ratio of successive octaves, > 0.
        gain: amplitude ratio of successive octaves.
        seed: integer >= 0.

    Returns:
        ``(...)``.
    """
    return _octaves(p, octaves, lacunarity, gain, seed, "fbm", "none")


def turbulence(p, octaves=5, lacunarity=2.0, gain=0.5, seed=0):
    """Perlin's turbulence ``sum_{k < octaves} gain^k |perlin(lacunarity^k p)|`` (arguments as ``fbm``), >= 0 for gain >= 0."""
    return _octaves(p, octaves, lacunarity, gain, seed, "turbulence", "abs")


def marble(p, frequency=1.0, amplitude=1.0, octaves=5, lacunarity=2.0, gain=0.5, seed=0):
    """Marble veins ``sin(frequency x + amplitude turbulence(p))``, in [-1, 1].

    Stripes across x, bent by turbulence. Arguments after ``amplitude`` as ``turbulence``.

    Returns:
        ``(...)``.
    """
    frequency = _finite(frequency, "frequency", "marble")
    amplitude = _finite(amplitude, "amplitude", "marble")
    return _marble(_points(p, "p", (2, 3), "marble"), frequency, amplitude, turbulence(p, octaves, lacunarity, gain, seed))


@jax.jit
def _marble(p, frequency, amplitude, t):
    return jnp.sin(frequency * p[..., 0] + amplitude * t)


def wood(p, frequency=8.0, amplitude=1.0, octaves=1, lacunarity=2.0, gain=0.5, seed=0):
    """Wood rings ``frac(frequency r + amplitude fbm(p))``, in [0, 1).

    ``r`` is the distance from the z axis for ``(..., 3)`` points and from the
    origin for ``(..., 2)``; ``octaves=1`` (the default) makes ``fbm`` plain
    ``perlin``. The ring edges are jumps, which the derivative ignores
    (``frac``'s slope is 1 between them): gradients say how the rings move.

    Returns:
        ``(...)``.
    """
    frequency = _finite(frequency, "frequency", "wood")
    amplitude = _finite(amplitude, "amplitude", "wood")
    return _wood(_points(p, "p", (2, 3), "wood"), frequency, amplitude, fbm(p, octaves, lacunarity, gain, seed))


@jax.jit
def _wood(p, frequency, amplitude, n):
    s = frequency * safe_norm(p[..., :2]) + amplitude * n
    return s - jnp.floor(s)
