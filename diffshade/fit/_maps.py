"""Parameter maps: from the solver's unconstrained coordinates ``u`` to physical values ``xi``.

The renderer takes physical values; the fit owns these maps (STYLE.md). Each map
is a small frozen object, in the manner of optimistix's solvers, with

* ``forward(u, xp)``: ``xi`` from ``u`` (``xp`` is ``jax.numpy`` inside compiled
  code, ``numpy`` on the host),
* ``inverse(xi)``: ``u`` from a start already inside the range (numpy),
* ``jacobian(u)``: ``d xi / d u`` (numpy), for the solver's column scaling,
* ``saturated(u)``: per coordinate, the map's slope has vanished there, so the
  solver cannot move it back (a sigmoid or softmax driven into its flat tail),
* ``interior(xi)``: ``xi`` moved at least ``EDGE`` of its range inside it,
* ``clip_bounds(size)``: element-wise bounds for the linear start scan's clip,
* ``report(size)``: ``(L, offset)`` with the reported value ``L @ xi + offset``,
  and ``expand(xi, xp)``, the same map for traced values.

Three maps, chosen per fitted value by ``_names``/``_problem``:

=================== ================================= ==============================
map                  xi                                used for
=================== ================================= ==============================
``Sigmoid(lo, hi)``  ``lo + (hi - lo) sigmoid(u)``     ka, kd, ks (bounded ranges)
``Softplus(lo)``     ``lo + softplus(u)``              n, intensity, free attenuation
``ScaledSimplex(S)`` ``S softmax(u_1, ..., u_k, 0)``   attenuation with c + l + q = S
                     (the first k of k + 1 parts)
=================== ================================= ==============================

Neighbours: _problem.py (a fitted value holds its map), _start.py (the scan
clips with ``clip_bounds``), _loop.py (restarts where ``saturated``).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax.numpy as jnp
import numpy as np

__all__ = ["AbstractMap", "Sigmoid", "Softplus", "ScaledSimplex", "EDGE", "SATURATED", "sigmoid"]

#: A start closer than this fraction of its range to a bound is moved inside (with a warning).
EDGE = 1e-3

#: A coordinate whose map's slope, relative to its range, is below this is saturated.
SATURATED = 1e-8


def sigmoid(u, xp=jnp):
    """``1 / (1 + exp(-u))`` written with tanh, which does not overflow for large ``|u|``."""
    return 0.5 * (1.0 + xp.tanh(0.5 * u))


class AbstractMap(eqx.Module):
    """A smooth bijection from unconstrained ``u`` onto a physical range (module docstring)."""

    def free(self, components: int) -> int:
        """How many solver coordinates a value of ``components`` physical components has."""
        return components

    @property
    def range(self) -> tuple:
        """``(lo, hi)`` of each physical component."""
        raise NotImplementedError

    def forward(self, u, xp=jnp):
        raise NotImplementedError

    def inverse(self, xi: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def jacobian(self, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def saturated(self, u: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def interior(self, xi: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def clip_bounds(self, size: int) -> tuple:
        raise NotImplementedError

    def report(self, size: int) -> tuple:
        """``(L, offset)``: the reported value is ``L @ xi + offset`` (identity for element-wise maps)."""
        return np.eye(size), np.zeros(size)

    def expand(self, xi, xp=jnp):
        """Every physical component from the coordinates ``xi`` (``report``'s map, traceable)."""
        return xi


class Sigmoid(AbstractMap):
    """``xi = lo + (hi - lo) sigmoid(u)``: a bounded range ``(lo, hi)``, element-wise."""

    lo: float = eqx.field(static=True)
    hi: float = eqx.field(static=True)

    def __check_init__(self):
        if not (math.isfinite(self.lo) and math.isfinite(self.hi) and self.lo < self.hi):
            raise ValueError(f"Sigmoid needs finite lo < hi, got ({self.lo}, {self.hi})")

    @property
    def range(self):
        return self.lo, self.hi

    def forward(self, u, xp=jnp):
        return self.lo + (self.hi - self.lo) * sigmoid(u, xp)

    def inverse(self, xi):
        t = (np.asarray(xi, np.float64) - self.lo) / (self.hi - self.lo)
        return np.log(t) - np.log1p(-t)

    def jacobian(self, u):
        sg = sigmoid(np.asarray(u, np.float64), np)
        return np.diag((self.hi - self.lo) * sg * (1.0 - sg))

    def saturated(self, u):
        sg = sigmoid(np.asarray(u, np.float64), np)
        return sg * (1.0 - sg) < SATURATED

    def interior(self, xi):
        lo, hi = self.clip_bounds(1)
        return np.clip(np.asarray(xi, np.float64), lo[0], hi[0])

    def clip_bounds(self, size):
        span = self.hi - self.lo
        return np.full(size, self.lo + EDGE * span), np.full(size, self.hi - EDGE * span)


class Softplus(AbstractMap):
    """``xi = lo + softplus(u)``: a range ``(lo, inf)``, element-wise."""

    lo: float = eqx.field(static=True)

    @property
    def range(self):
        return self.lo, math.inf

    def forward(self, u, xp=jnp):
        return self.lo + xp.logaddexp(0.0, u)

    def inverse(self, xi):
        x = np.asarray(xi, np.float64) - self.lo
        return x + np.log(-np.expm1(-x))  # softplus^-1, stable for large and small x

    def jacobian(self, u):
        return np.diag(sigmoid(np.asarray(u, np.float64), np))

    def saturated(self, u):
        return sigmoid(np.asarray(u, np.float64), np) < SATURATED  # softplus' slope

    def interior(self, xi):
        # no upper end: the edge is measured against the value's own size (at least 1)
        xi = np.asarray(xi, np.float64)
        return np.clip(xi, self.lo + EDGE * max(1.0, float(np.max(np.abs(xi)))), None)

    def clip_bounds(self, size):
        return np.full(size, self.lo + EDGE), np.full(size, np.inf)


class ScaledSimplex(AbstractMap):
    """``(xi_1 .. xi_k, total - sum xi) = total softmax(u_1 .. u_k, 0)``: parts of a fixed sum.

    A value of ``k + 1`` components has ``k`` solver coordinates (the last logit is
    held at 0, which removes softmax's shift invariance) and reports all ``k + 1``.
    """

    total: float = eqx.field(static=True)

    def __check_init__(self):
        if not (math.isfinite(self.total) and self.total > 0):
            raise ValueError(f"ScaledSimplex needs a finite total > 0, got {self.total}")

    @property
    def range(self):
        return 0.0, self.total

    def free(self, components):
        return components - 1

    def _parts(self, u, xp):
        z = xp.concatenate([u, xp.zeros((1,), u.dtype)])
        e = xp.exp(z - xp.max(z))
        return e / xp.sum(e)

    def forward(self, u, xp=jnp):
        return self.total * self._parts(u, xp)[:-1]

    def inverse(self, xi):
        xi = np.asarray(xi, np.float64)
        return np.log(xi / (self.total - xi.sum()))

    def jacobian(self, u):
        p = self._parts(np.asarray(u, np.float64), np)
        k = p.size - 1
        return self.total * (np.diag(p) - np.outer(p, p))[:k, :k]

    def saturated(self, u):
        p = self._parts(np.asarray(u, np.float64), np)
        return np.full(np.shape(u), bool(np.any(p < SATURATED)))  # one part's slope gone: all stuck

    def interior(self, xi):
        xi = np.clip(np.asarray(xi, np.float64), EDGE * self.total, None)
        total = xi.sum()
        if total > (1.0 - EDGE) * self.total:
            xi = xi * (1.0 - EDGE) * self.total / total
        return xi

    def clip_bounds(self, size):
        return np.full(size, EDGE * self.total), np.full(size, (1.0 - EDGE) * self.total)

    def expand(self, xi, xp=jnp):
        return xp.concatenate([xi, self.total - xp.sum(xi, keepdims=True)])

    def report(self, size):
        L = np.vstack([np.eye(size), -np.ones((1, size))])
        offset = np.zeros(size + 1)
        offset[-1] = self.total
        return L, offset
