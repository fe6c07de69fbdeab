"""The fit's start: the exponent and attenuation-shape scans, and the solver's column scale.

A high exponent from a low start (n = 200 from n = 5) has no gradient in n away
from the highlight, and a wrong ``ks`` can slide to 0, where n has no effect.
So, when an exponent or an attenuation is fitted (``init="scan"``), each such
value in turn is set to every point of a grid, and at each the material
coefficients, in which the image is linear, are solved by linear least
squares; the best point is kept. Exponents: ``SCAN_EXPONENTS`` (log-spaced 1 to
1024, ratio sqrt 2); attenuation: the interior of a triangular grid of the
simplex ``c + l + q = S`` (``SIMPLEX_STEPS``), since from the inverse-square
default a joint fit with kd otherwise slides into a corner.

``column_scale`` then sets the solver's coordinates ``y = u * scale`` from the
Jacobian's column norms at the start, so that Levenberg-Marquardt's damping
treats every coordinate alike whatever its units.

Neighbours: _problem.py (residuals, the records), _compile.py (the compiled
scan), _fit.py (the caller).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import device_array
from ._compile import compiled
from ._maps import ScaledSimplex
from ._names import LINEAR_FIELDS
from ._problem import Data, Spec, residuals_xi

__all__ = ["SCAN_EXPONENTS", "SIMPLEX_STEPS", "SCAN_PIXELS", "scan_start", "column_scale", "simplex_grid"]

#: Exponents tried by the ``"scan"`` start (log-spaced, ratio sqrt 2).
SCAN_EXPONENTS = tuple(float(x) for x in np.geomspace(1.0, 1024.0, 21))

#: Attenuation shapes tried by the ``"scan"`` start: the interior points of a triangular grid of
#: this many steps per side on the simplex c + l + q = S (36 shapes).
SIMPLEX_STEPS = 10

#: At most this many fitted pixels per target take part in the scan (module docstring): each
#: candidate costs a Jacobian, and 21 candidates on a 128 x 128 fit were most of its start.
SCAN_PIXELS = 2048


def _scan(xi, candidates, index, lin, lo, hi, data: Data, *, spec: Spec):
    """For every candidate value of ``xi[index]``: the linear coefficients by least squares (clipped), and the loss.

    The image is jointly linear in the material coefficients (ka, kd, ks) at fixed
    exponent and lights, so one Gauss-Newton step from anywhere is their exact
    least-squares solution; ``pinv`` gives the minimum-norm one when the pixels do
    not determine them all.

    Returns ``(best xi, losses)``; the first candidate is the current value.
    """

    def one(value):
        trial = xi.at[index].set(value)

        def r_of(values):
            return residuals_xi(trial.at[lin].set(values), data, spec)

        x = trial[lin]
        if lin.shape[0]:
            r, lin_fn = jax.linearize(r_of, x)  # one trace of the shading stage, its Jacobian by vmap
            J = jax.vmap(lin_fn, out_axes=1)(jnp.eye(x.shape[0], dtype=x.dtype))
            step = -jnp.linalg.pinv(J.T @ J, hermitian=True) @ (J.T @ r)
            new = jnp.clip(x + step, lo, hi)
            trial = trial.at[lin].set(new)
            r = r + J @ (new - x)  # exact: the residuals are linear in these (approximate under Huber)
        else:
            r = r_of(x)
        loss = jnp.sum(r * r)
        return jnp.where(jnp.isfinite(loss), loss, jnp.inf), trial

    losses, trials = jax.lax.map(one, candidates)
    return trials[jnp.argmin(losses)], losses


def simplex_grid(total: float, steps: int = SIMPLEX_STEPS) -> np.ndarray:
    """(K, 3) interior points of the simplex ``c + l + q = total`` on a triangular grid."""
    pts = [(i, j, steps - i - j) for i in range(1, steps) for j in range(1, steps - i)]
    return total * np.array(pts, dtype=np.float64) / steps


def _candidates(value, current: np.ndarray) -> np.ndarray | None:
    """(C, size) points a value is scanned over (its current value first), or None for no scan."""
    if value.field == "n":
        lo, hi = value.map.range
        grid = [n for n in SCAN_EXPONENTS if lo < n < hi]
        return np.array([[current[0]]] + [[n] for n in grid])
    if value.field == "attenuation":
        # a held sum scans shapes at that sum; free (c, l, q) scan shapes at the start's sum
        total = value.map.total if isinstance(value.map, ScaledSimplex) else float(np.sum(current))
        grid = simplex_grid(total)[:, : value.size]
        return np.concatenate([current[None, :], grid])
    return None


def _linear_coordinates(spec: Spec, dtype):
    """Indices of the linear coordinates (ka, kd, ks) and their clip bounds."""
    offsets = np.cumsum((0,) + spec.sizes)
    lin, lo, hi = [], [], []
    for i, v in enumerate(spec.values):
        if v.field in LINEAR_FIELDS:
            a, b = v.map.clip_bounds(v.size)
            lin.extend(range(offsets[i], offsets[i + 1]))
            lo.extend(a)
            hi.extend(b)
    return jnp.asarray(np.array(lin, dtype=np.int32)), jnp.asarray(np.array(lo), dtype), jnp.asarray(np.array(hi), dtype)


def _scan_pixels(data: Data, limit: int = SCAN_PIXELS) -> Data:
    """``data`` on every k-th fitted pixel of each target, at most ``limit`` of them (``Renderer.at_pixels``)."""
    if all(t.shape[0] <= limit for t in data.targets):
        return data
    renderers, targets, sqrtw = [], [], []
    for r, t, w in zip(data.renderers, data.targets, data.sqrtw):
        if t.shape[0] <= limit:
            renderers.append(r), targets.append(t), sqrtw.append(w)
            continue
        keep = np.arange(0, t.shape[0], -(-t.shape[0] // limit))
        renderers.append(r.at_pixels(keep))
        targets.append(device_array(np.asarray(t)[keep]))  # on the host: an eager gather would compile
        sqrtw.append(device_array(np.asarray(w)[keep]))
    return data._replace(renderers=tuple(renderers), targets=tuple(targets), sqrtw=tuple(sqrtw))


def scan_start(spec: Spec, xi, data: Data, dtype) -> tuple:
    """``(xi, seconds compiling)``: the start improved by the scans (module docstring), on at most ``SCAN_PIXELS`` pixels.

    ``xi`` is returned unchanged when no value is scanned.
    """
    data = _scan_pixels(data)
    offsets = np.cumsum((0,) + spec.sizes)
    lin, lo, hi = _linear_coordinates(spec, dtype)
    xi = jnp.asarray(xi, dtype)
    compile_s = 0.0
    for i, v in enumerate(spec.values):
        cands = _candidates(v, np.asarray(xi[offsets[i] : offsets[i + 1]], np.float64))
        if cands is None:
            continue
        index = jnp.arange(offsets[i], offsets[i + 1], dtype=jnp.int32)
        example = (xi, jnp.asarray(cands, dtype), index, lin, lo, hi, data)
        scan_fn, c = compiled("scan", functools.partial(_scan, spec=spec), spec, *example)
        compile_s += c
        xi, _ = scan_fn(*example)
    return np.asarray(xi, np.float64), compile_s


def column_scale(spec: Spec, u: np.ndarray, J_xi: np.ndarray) -> np.ndarray:
    """(p,) column norms of the Jacobian in ``u`` at the start (1 where a column is 0 or not finite)."""
    p = u.size
    dxi_du, k = np.zeros((p, p)), 0
    for v, uu in zip(spec.values, spec.split(u)):
        dxi_du[k : k + v.size, k : k + v.size] = v.map.jacobian(uu)
        k += v.size
    colnorm = np.linalg.norm(np.asarray(J_xi, np.float64) @ dxi_du, axis=0)
    scale = np.where(colnorm > 0, colnorm, 1.0)
    return np.where(np.isfinite(scale), scale, 1.0)
