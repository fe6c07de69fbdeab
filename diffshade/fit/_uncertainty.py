"""The numbers of a fit's uncertainty: covariance, standard errors, correlations, identifiability.

``stderr`` is the Gauss-Newton covariance ``s^2 (J^T W J)^-1`` at the optimum,
with ``s^2 = RSS / (m - p)`` from the residuals (m residuals, p identified
coordinates), propagated to each reported value through its map's ``report``
matrix (attenuation's ``q = S - c - l``). It is the standard error of a
least-squares estimate under independent noise of equal variance (or variance
``s^2 / w``).

A direction the images do not determine is a zero column of ``J`` (``dead``)
or a singular vector of the column-scaled ``J`` whose singular value is below
``RCOND_F64`` / ``RCOND_F32`` of the largest (``null``). Their coordinates get
``inf`` standard errors. This module only computes; _diagnostics.py turns the
same numbers into sentences.

Neighbours: _problem.py (``Spec``), _diagnostics.py, _fit.py (the caller).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ._problem import Spec

__all__ = ["RCOND_F64", "RCOND_F32", "NullDirection", "Uncertainty", "uncertainty"]

#: A direction whose column-scaled singular value is below this fraction of the largest is
#: undetermined by the images (float64; float32 Jacobians carry ~1e-7 rounding, so 1e-3 there).
RCOND_F64 = 1e-6
RCOND_F32 = 1e-3

#: A coordinate takes part in a null direction where its share of it is above this.
_INVOLVED = 0.05


class NullDirection(NamedTuple):
    """A combination of coordinates the images do not determine."""

    coords: np.ndarray  # global coordinate indices involved
    relative: np.ndarray  # their weights in the direction, relative to each value (d xi / xi)


class Uncertainty(NamedTuple):
    stderr: dict  # name -> standard error (float or (3,)), inf where undetermined
    correlation: np.ndarray  # (p, p)
    condition: float
    sigma: float  # residual noise estimate s
    dead: np.ndarray  # (p,) bool: zero columns of J
    null: tuple  # NullDirection, one per singular direction below the threshold
    undetermined: np.ndarray  # (p,) bool
    residuals: int  # m
    identified: int  # live coordinates


def _null_directions(J, colnorm, live, xi, rcond) -> tuple:
    """``(covariance of the live scaled coordinates, condition, null directions)`` by SVD."""
    Jn = J[:, live] / colnorm[live]
    _, s, Vt = np.linalg.svd(Jn, full_matrices=False)
    keep = s > rcond * s[0]
    condition = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    null = []
    for v in Vt[~keep]:
        v = v / np.max(np.abs(v))
        involved = np.flatnonzero(np.abs(v) > _INVOLVED)
        w = v[involved] / colnorm[live[involved]]
        x = xi[live[involved]]
        null.append(NullDirection(live[involved], np.where(x != 0, w / np.where(x != 0, x, 1.0), w)))
    Vk, sk = Vt[keep].T, s[keep]
    return (Vk / sk**2) @ Vk.T, condition, tuple(null)


def _reported_stderr(spec: Spec, cov, undetermined) -> dict:
    """Each value's standard error through its ``report`` map (inf where it needs an undetermined coordinate)."""
    stderr, k = {}, 0
    for v in spec.values:
        sl = slice(k, k + v.size)
        k += v.size
        L, _ = v.map.report(v.size)
        und = undetermined[sl]
        if np.any(und):
            e = np.where(np.any(L[:, und] != 0, axis=1), math.inf, 0.0)
            fin = ~np.isinf(e)
            if fin.any():
                Lc = L[fin][:, ~und]
                sub = cov[sl, sl][np.ix_(~und, ~und)]
                e[fin] = np.sqrt(np.clip(np.diag(Lc @ sub @ Lc.T), 0.0, None))
        else:
            e = np.sqrt(np.clip(np.diag(L @ cov[sl, sl] @ L.T), 0.0, None))
        stderr[v.name] = float(e[0]) if e.size == 1 else e
    return stderr


def uncertainty(spec: Spec, xi: np.ndarray, r: np.ndarray, J: np.ndarray, f64: bool) -> Uncertainty:
    """Standard errors, correlations and identifiability from the Jacobian ``J`` (m, p) at the optimum ``xi``."""
    m, p = J.shape
    colnorm = np.linalg.norm(J, axis=0)
    big = colnorm.max() if colnorm.size and np.isfinite(colnorm.max()) else 0.0
    dead = ~(colnorm > (1e-12 * big if big > 0 else 0.0))
    live = np.flatnonzero(~dead)
    undetermined = dead.copy()
    cov = np.zeros((p, p))
    condition, null = math.inf, ()
    s2 = float(np.sum(r**2)) / (m - live.size) if m > live.size else math.inf
    if live.size:
        cov_n, cond, null = _null_directions(J, colnorm, live, xi, RCOND_F64 if f64 else RCOND_F32)
        condition = math.inf if dead.any() else cond
        for d in null:
            undetermined[d.coords] = True
        cov[np.ix_(live, live)] = cov_n / np.outer(colnorm[live], colnorm[live]) * (s2 if np.isfinite(s2) else 0.0)
    if not np.isfinite(s2):
        undetermined[:] = True
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    sd[undetermined] = math.inf
    corr = np.eye(p)
    ok = np.flatnonzero(~undetermined & (sd > 0))
    if ok.size:
        corr[np.ix_(ok, ok)] = cov[np.ix_(ok, ok)] / np.outer(sd[ok], sd[ok])
    return Uncertainty(
        stderr=_reported_stderr(spec, cov, undetermined),
        correlation=corr,
        condition=condition,
        sigma=math.sqrt(s2) if np.isfinite(s2) else math.inf,
        dead=dead,
        null=null,
        undetermined=undetermined,
        residuals=m,
        identified=int(live.size),
    )
