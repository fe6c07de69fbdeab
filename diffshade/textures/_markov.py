"""A Markov random field texture synthesised from an exemplar: Efros and Leung's non-parametric sampling (1999).

The model: a pixel's value, given its neighbourhood, is distributed as the
centres of the exemplar's windows that look like that neighbourhood. The
sampler grows the output from a seed patch:

1. A random 3 x 3 patch of the exemplar is put at the output's centre.
2. Each pass takes the unfilled pixels that touch a filled one (8-neighbours),
   those with the most filled pixels in their ``window`` x ``window``
   neighbourhood first, and fills them one by one, each seeing the ones filled
   before it.
3. A pixel's neighbourhood ``T`` is compared with every exemplar window ``E_q``
   that lies wholly inside the exemplar, over the filled pixels ``M`` only,
   weighted by a Gaussian ``G`` (sigma = ``window / 6.4``, the paper's):
   ``d(q) = sum_x w(x) |E_q(x) - T(x)|^2 / sum_x w(x)``, ``w = G M``.
4. The pixel takes the centre of a window drawn uniformly from those within
   ``(1 + epsilon)`` of the best, ``d(q) <= (1 + epsilon) min d`` (``epsilon``
   0.1, the paper's).

**The search, vectorised.** Expanding the square,
``sum_x w |E_q - T|^2 = sum_x w |E_q|^2 - 2 sum_x (w T) . E_q + sum_x w |T|^2``:
the first two terms are the exemplar's windows, flattened once into a matrix
(``numpy.lib.stride_tricks.sliding_window_view``), times two vectors, two
matrix-vector products per pixel (BLAS); the third does not depend on ``q``.
``method="naive"`` is the loop the paper describes, a window at a time; both
take the same random draws, so with one ``seed`` they give the same texture
(the distances agree to rounding; a tie at the threshold could differ).
``benchmarks/textures.py`` times them on one exemplar.

**Reproducible.** Every random choice comes from ``numpy.random.default_rng(seed)``:
the seed patch, then one draw per pixel.

Neighbours: ``_bitmap.py`` (a synthesised texture becomes a ``Bitmap``).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from .._validate import positive_int

__all__ = ["efros_leung", "EFROS_LEUNG_METHODS", "SEED_PATCH"]

#: ``efros_leung``'s searches: the vectorised one (default) and the loop it must agree with.
EFROS_LEUNG_METHODS = ("vectorised", "naive")
#: The side of the exemplar patch the output grows from.
SEED_PATCH = 3


def _gaussian(window: int) -> np.ndarray:
    """(window, window) the paper's Gaussian weights, sigma = window / 6.4."""
    r = np.arange(window) - (window - 1) / 2.0
    g = np.exp(-(r * r) / (2.0 * (window / 6.4) ** 2))
    return np.outer(g, g)


def _check(exemplar, shape, window, epsilon):
    E = np.asarray(exemplar, dtype=np.float64)
    if E.ndim == 2:
        E = E[..., None]
    if E.ndim != 3 or 0 in E.shape:
        raise ValueError(f"efros_leung: exemplar must be an (h, w) or (h, w, C) array, got shape {np.shape(exemplar)}")
    if not np.all(np.isfinite(E)):
        raise ValueError(f"efros_leung: exemplar holds {int((~np.isfinite(E)).sum())} non-finite values")
    window = positive_int(window, "window", where="efros_leung", minimum=3)
    if window % 2 == 0:
        raise ValueError(f"efros_leung: window must be odd (a pixel and its neighbours on each side), got {window}")
    if window > min(E.shape[:2]):
        raise ValueError(f"efros_leung: window {window} is larger than the exemplar {E.shape[0]} x {E.shape[1]}")
    if not (isinstance(shape, (tuple, list)) and len(shape) == 2):
        raise ValueError(f"efros_leung: shape must be (H, W), got {shape!r}")
    H, W = (positive_int(n, "shape", where="efros_leung", minimum=SEED_PATCH) for n in shape)
    if isinstance(epsilon, bool) or not isinstance(epsilon, (int, float)) or not (math.isfinite(epsilon) and epsilon >= 0):
        raise ValueError(f"efros_leung: epsilon must be a finite number >= 0, got {epsilon!r}")
    return E, (H, W), window, float(epsilon)


def efros_leung(exemplar, shape, *, window: int = 11, seed: int = 0, epsilon: float = 0.1,
                method: str = "vectorised", progress=None) -> np.ndarray:
    """A texture of ``shape`` ``(H, W)`` synthesised from ``exemplar`` by non-parametric sampling (module docstring).

    Args:
        exemplar: ``(h, w)`` or ``(h, w, C)`` finite values (linear or not: the
            distances are taken on them as given).
        shape: the output's ``(H, W)``, each at least ``SEED_PATCH``.
        window: the neighbourhood's side, odd, at most the exemplar's smaller side
            (default 11): the Markov model's order, the size of the structures kept.
        seed: the random generator's seed; the same seed gives the same texture.
        epsilon: the candidates' tolerance over the best match (default 0.1).
        method: ``"vectorised"`` (default) or ``"naive"`` (``EFROS_LEUNG_METHODS``).
        progress: optional ``callable(filled, total)``, after each pass.

    Returns:
        ``(H, W, C)`` float64 (``C = 1`` for a 2-D exemplar).
    """
    E, (H, W), k, epsilon = _check(exemplar, shape, window, epsilon)
    if method not in EFROS_LEUNG_METHODS:
        raise ValueError(f"efros_leung: method must be one of {EFROS_LEUNG_METHODS}, got {method!r}")
    if progress is not None and not callable(progress):
        raise TypeError(f"efros_leung: progress must be callable(filled, total) or None, got {type(progress).__name__}")
    rng = np.random.default_rng(seed)
    C, r = E.shape[2], k // 2
    windows = sliding_window_view(E, (k, k), axis=(0, 1))  # (h-k+1, w-k+1, C, k, k)
    windows = np.ascontiguousarray(windows.transpose(0, 1, 3, 4, 2)).reshape(-1, k * k, C)  # (Q, k k, C)
    centres = windows[:, (k * k) // 2]  # (Q, C): each window's middle pixel
    flat = windows.reshape(windows.shape[0], -1)  # (Q, k k C)
    squares = np.einsum("qxc,qxc->qx", windows, windows)  # (Q, k k)
    G = _gaussian(k).reshape(-1)

    # the output, padded by r so that every neighbourhood is a plain slice; padding counts as unfilled
    out = np.zeros((H + 2 * r, W + 2 * r, C))
    filled = np.zeros((H + 2 * r, W + 2 * r), bool)
    h0, w0 = rng.integers(0, E.shape[0] - SEED_PATCH + 1), rng.integers(0, E.shape[1] - SEED_PATCH + 1)
    top, left = r + (H - SEED_PATCH) // 2, r + (W - SEED_PATCH) // 2
    out[top : top + SEED_PATCH, left : left + SEED_PATCH] = E[h0 : h0 + SEED_PATCH, w0 : w0 + SEED_PATCH]
    filled[top : top + SEED_PATCH, left : left + SEED_PATCH] = True

    def distances(i, j):
        """(Q,) the weighted, masked SSD of every exemplar window to the neighbourhood of padded pixel (i, j)."""
        T = out[i - r : i + r + 1, j - r : j + r + 1].reshape(k * k, C)
        w = G * filled[i - r : i + r + 1, j - r : j + r + 1].reshape(-1)
        if method == "naive":
            d = np.empty(windows.shape[0])
            for q in range(windows.shape[0]):
                diff = windows[q] - T
                d[q] = np.sum(w[:, None] * diff * diff)
        else:
            d = squares @ w - 2.0 * (flat @ (w[:, None] * T).reshape(-1)) + np.sum(w[:, None] * T * T)
        return d / w.sum()

    total, done = H * W, SEED_PATCH * SEED_PATCH
    inside = np.zeros_like(filled)
    inside[r : r + H, r : r + W] = True
    ones = np.ones((3, 3))
    while done < total:
        touching = _count(filled, ones) > 0
        boundary = np.argwhere(inside & ~filled & touching)
        known = _count(filled, np.ones((k, k)))[boundary[:, 0], boundary[:, 1]]
        for i, j in boundary[np.argsort(-known, kind="stable")]:
            d = distances(i, j)
            best = max(d.min(), 0.0)  # rounding can take the expanded square a hair below 0
            candidates = np.flatnonzero(d <= best * (1.0 + epsilon) + 1e-12 * (1.0 + best))
            out[i, j] = centres[candidates[rng.integers(candidates.size)]]
            filled[i, j] = True
        done += boundary.shape[0]
        if progress is not None:
            progress(done, total)
    return out[r : r + H, r : r + W]


def _count(mask, kernel) -> np.ndarray:
    """``sum`` of ``mask`` over the window ``kernel`` (odd square) around each pixel; zero outside."""
    k = kernel.shape[0]
    padded = np.pad(mask.astype(np.int32), k // 2)
    return sliding_window_view(padded, (k, k)).sum(axis=(-1, -2))
