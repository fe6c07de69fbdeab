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

Each grid point needs the residuals and their derivatives in the linear
coordinates, ``evaluate(xi) -> (r, J_lin)``; the linear least squares are a
few-by-few problem solved here in numpy. A small fit takes them from the
solver's own step (``_loop.Pieces.evaluate``), which compiles nothing more.
The scan needs to find the right region, not the optimum, so a larger one
looks at no more than ``SCAN_PIXELS`` of the fitted pixels of each target
(``scan_pixels``: every k-th in raster order, an even spread over the image),
and takes ``J_lin``'s columns as differences of the residuals at ``xi`` and at
``xi`` plus one in each linear coordinate, all in one call of the shading
stage alone (``linear_columns``, ``_loop.Pieces.residuals_on``): the residuals
are affine in those coordinates, so the differences are their derivatives
exactly (a secant under Huber's loss, as good for a start), and the shading
stage without derivatives compiles in a fraction of the time a Jacobian does.

``column_scale`` then sets the solver's coordinates ``y = u * scale`` from the
Jacobian's column norms at the start, so that Levenberg-Marquardt's damping
treats every coordinate alike whatever its units.

Neighbours: _problem.py (the records), _loop.py (``Pieces``), _fit.py (the caller).
"""

from __future__ import annotations

import numpy as np

from .._xla import device_array
from ._maps import ScaledSimplex
from ._names import LINEAR_FIELDS
from ._problem import Data, Spec

__all__ = [
    "SCAN_EXPONENTS",
    "SIMPLEX_STEPS",
    "SCAN_PIXELS",
    "scan_start",
    "scan_pixels",
    "linear_columns",
    "linear_coordinates",
    "column_scale",
    "simplex_grid",
]

#: Exponents tried by the ``"scan"`` start (log-spaced, ratio sqrt 2).
SCAN_EXPONENTS = tuple(float(x) for x in np.geomspace(1.0, 1024.0, 21))

#: Attenuation shapes tried by the ``"scan"`` start: the interior points of a triangular grid of
#: this many steps per side on the simplex c + l + q = S (36 shapes).
SIMPLEX_STEPS = 10

#: At most this many fitted pixels per target take part in the scan (module docstring): each
#: grid point costs ten evaluations of the shading stage, and 22 of them on a 128 x 128 fit were most of its start.
SCAN_PIXELS = 1024


def scan_pixels(data: Data, limit: int | None = None) -> Data | None:
    """``data`` on every k-th fitted pixel of each target, at most ``limit`` (``SCAN_PIXELS``) of them; None where no target has more."""
    limit = SCAN_PIXELS if limit is None else int(limit)
    if all(t.shape[0] <= limit for t in data.targets):
        return None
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


def linear_coordinates(spec: Spec) -> np.ndarray:
    """Indices of the linear coordinates (ka, kd, ks): the columns ``scan_start``'s ``evaluate`` gives."""
    return _linear_coordinates(spec)[0]


def _linear_coordinates(spec: Spec) -> tuple:
    """Indices of the linear coordinates (ka, kd, ks) and their clip bounds."""
    offsets = np.cumsum((0,) + spec.sizes)
    lin, lo, hi = [], [], []
    for i, v in enumerate(spec.values):
        if v.field in LINEAR_FIELDS:
            a, b = v.map.clip_bounds(v.size)
            lin.extend(range(offsets[i], offsets[i + 1]))
            lo.extend(a)
            hi.extend(b)
    return np.array(lin, dtype=np.int64), np.array(lo, dtype=np.float64), np.array(hi, dtype=np.float64)


def linear_columns(spec: Spec, residuals_at):
    """``xi -> (r, J_lin)`` from ``residuals_at(points (1 + L, p)) -> (1 + L, m)``: residuals at ``xi`` and ``xi + e_j`` (module docstring)."""
    lin = linear_coordinates(spec)

    def evaluate(xi):
        xi = np.asarray(xi, np.float64)
        points = np.repeat(xi[None, :], 1 + lin.size, axis=0)
        points[1 + np.arange(lin.size), lin] += 1.0
        R = residuals_at(points)
        return R[0], (R[1:] - R[0]).T

    return evaluate


def _linear_solve(trial, r, Jl, lin, lo, hi) -> tuple:
    """``(trial, loss)`` with the linear coordinates at their least-squares values (clipped), from ``r``, ``Jl = dr/dxi[lin]`` at ``trial``.

    The image is jointly linear in the material coefficients (ka, kd, ks) at fixed
    exponent and lights, so one Gauss-Newton step from anywhere is their exact
    least-squares solution (approximate under Huber's loss); ``pinv`` gives the
    minimum-norm one when the pixels do not determine them all.
    """
    if lin.size:
        x = trial[lin]
        step = -np.linalg.pinv(Jl.T @ Jl, hermitian=True) @ (Jl.T @ r)
        new = np.clip(x + step, lo, hi)
        trial = trial.copy()
        trial[lin] = new
        r = r + Jl @ (new - x)
    loss = float(r @ r)
    return trial, loss if np.isfinite(loss) else np.inf


def scan_start(spec: Spec, xi, evaluate, at_xi=None) -> np.ndarray:
    """The start ``xi`` improved by the scans (module docstring); unchanged when no value is scanned.

    ``evaluate(xi) -> (r, J_lin)`` gives the residuals and their derivatives in
    the linear coordinates (``linear_coordinates``); ``at_xi``, if given, is its
    value at ``xi`` itself (the first candidate of the first scan), so that it
    is not evaluated twice.
    """
    offsets = np.cumsum((0,) + spec.sizes)
    lin, lo, hi = _linear_coordinates(spec)
    xi = np.asarray(xi, np.float64)
    for i, v in enumerate(spec.values):
        cands = _candidates(v, xi[offsets[i] : offsets[i + 1]])
        if cands is None:
            continue
        best, best_loss = xi, np.inf
        for k, c in enumerate(cands):
            trial = xi.copy()
            trial[offsets[i] : offsets[i + 1]] = c
            r, J = at_xi if (k == 0 and at_xi is not None) else evaluate(trial)
            trial, loss = _linear_solve(trial, r, J, lin, lo, hi)
            if loss < best_loss:  # the first of equal losses, as an argmin
                best, best_loss = trial, loss
        xi, at_xi = best, None
    return xi


def column_scale(spec: Spec, u: np.ndarray, J_xi: np.ndarray) -> np.ndarray:
    """(p,) column norms of the Jacobian in ``u`` at the start (1 where a column is 0 or not finite)."""
    colnorm = np.linalg.norm(np.asarray(J_xi, np.float64) @ spec.jacobian_u(u), axis=0)
    scale = np.where(colnorm > 0, colnorm, 1.0)
    return np.where(np.isfinite(scale), scale, 1.0)
