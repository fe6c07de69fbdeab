"""The hemicube: form factors from each patch's centroid, one ray per hemicube pixel.

Cohen and Greenberg's hemicube replaces the hemisphere above a patch's
centroid by half a cube of half-width 1: the top face ``z = 1`` (``R x R``
pixels over ``[-1, 1]^2``) and four half side faces (``R x R/2`` each, ``z``
in ``[0, 1]``), ``3 R^2`` pixels in all (``R = resolution``, even). Each
pixel's *delta form factor* is the form factor from the centroid (a
differential area, normal ``z``) to the pixel's square. The textbook values
are the pixel-centre approximations ``dA / (pi (x^2 + y^2 + 1)^2)`` (top) and
``z dA / (pi (y^2 + z^2 + 1)^2)`` (sides); here they are exact, by Lambert's
formula (``point_to_polygon``) on each square, so that they sum to 1 over the
hemicube to rounding: the hemicube's only errors are then its pixels
(aliasing: a patch is counted by whole pixels) and the centroid (every row is
seen from one point). The item seen through a pixel is the patch the ray
through its centre hits first (the geometry stage's ``closest_hit`` query,
cast against the patches themselves, so the triangle hit *is* the patch);
visibility is inherent. A patch hit from behind blocks the ray but receives
nothing (one-sided patches). Rows sum to at most 1 (equality in a closed
scene). Each patch's hemicube is turned about the normal by its own angle
``2 pi frac((i + 1) phi)`` (``phi`` the golden ratio) so that pixel grids of
neighbouring patches do not alias alike.

The rays go through the geometry stage's one ray-query interface
(``visibility.ray_backend(backend, ..., query="closest_hit")``: brute force in
JAX or Mitsuba's BVH, chosen by the same rule as every other ray query); they
start ``visibility.shadow_ray_offset`` off the patch along its normal.

Neighbours: _form_factors.py (``form_factor_matrix(method="hemicube")``
calls ``hemicube_matrix``; ``point_to_polygon``), _patches.py,
``diffshade.visibility`` (the rays and their offsets).
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..visibility import ray_backend, shadow_ray_offset

__all__ = ["hemicube_pixels", "hemicube_matrix"]

#: Rays per back-end call (as for shadow rays, visibility/_gbuffer.py: few calls, ~200 MiB of rays).
_RAY_BATCH = 1 << 22
#: Golden-ratio step of the per-patch rotation about the normal.
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


@functools.lru_cache(maxsize=8)
def hemicube_pixels(resolution: int):
    """Pixel-centre directions and exact delta form factors of a hemicube, in its own frame.

    Args:
        resolution: ``R``, pixels across a full face (even, >= 2).

    Returns:
        ``(directions (3 R^2, 3) unit, delta (3 R^2,), centres (3 R^2, 3), corners (3 R^2, 4, 3))``:
        read-only float64; the frame's ``z`` is the patch normal; ``centres``
        and ``corners`` are the pixels on the cube of half-width 1.
    """
    from ._form_factors import point_to_polygon  # noqa: PLC0415 (cycle: _form_factors imports this module)

    R = int(resolution)
    if R < 2 or R % 2:
        raise ValueError(f"hemicube_pixels: resolution must be an even integer >= 2, got {resolution!r}")
    edges = np.linspace(-1.0, 1.0, R + 1)
    half = np.linspace(0.0, 1.0, R // 2 + 1)
    quads = []
    # top face z = 1: pixel (i, j) spans x in edges[i:i+2], y in edges[j:j+2]
    x0, y0 = np.meshgrid(edges[:-1], edges[:-1], indexing="ij")
    x1, y1 = x0 + 2.0 / R, y0 + 2.0 / R
    one = np.ones_like(x0)
    corner = lambda x, y: np.stack([x, y, one], -1)  # noqa: E731
    quads.append(np.stack([corner(x0, y0), corner(x1, y0), corner(x1, y1), corner(x0, y1)], -2).reshape(-1, 4, 3))
    # side faces at (axis a = +-1): in-plane coordinate s over [-1, 1] (R pixels), z over [0, 1] (R / 2)
    s0, z0 = np.meshgrid(edges[:-1], half[:-1], indexing="ij")
    s1, z1 = s0 + 2.0 / R, z0 + 2.0 / R
    for axis in (0, 1):
        for sign in (1.0, -1.0):
            def point(s, z, axis=axis, sign=sign):
                fixed = np.full_like(s, sign)
                return np.stack([fixed, s, z], -1) if axis == 0 else np.stack([s, fixed, z], -1)

            quads.append(np.stack([point(s0, z0), point(s1, z0), point(s1, z1), point(s0, z1)], -2).reshape(-1, 4, 3))
    corners = np.concatenate(quads)
    centres = corners.mean(axis=1)
    # orient every square counter-clockwise seen from the origin (its front faces the centroid)
    normal = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    flip = np.einsum("kc,kc->k", normal, centres) > 0.0
    corners[flip] = corners[flip][:, ::-1]
    with jax.enable_x64(True):
        delta = np.asarray(point_to_polygon(jnp.zeros((corners.shape[0], 3)), jnp.array([0.0, 0.0, 1.0]), jnp.asarray(corners)))
    directions = centres / np.linalg.norm(centres, axis=1, keepdims=True)
    out = (directions, delta, centres, corners)
    for a in out:
        a.setflags(write=False)
    return out


# ----------------------------------------------------------------------------------
# The matrix
# ----------------------------------------------------------------------------------


def _frames(patches):
    """(N, 3, 3) rows (u, v, n): each patch's hemicube frame, turned by its golden-ratio angle."""
    n = patches.normals
    t = patches.corners[:, 1] - patches.corners[:, 0]
    t = t - np.einsum("nc,nc->n", t, n)[:, None] * n
    t /= np.linalg.norm(t, axis=1, keepdims=True)
    w = np.cross(n, t)
    phi = 2.0 * math.pi * np.mod((np.arange(patches.count) + 1) * _GOLDEN, 1.0)  # i + 1: patch 0 not axis-aligned
    u = np.cos(phi)[:, None] * t + np.sin(phi)[:, None] * w
    v = np.cross(n, u)
    return np.stack([u, v, n], axis=1)


def hemicube_matrix(patches, *, resolution=64, backend="auto", progress=None):
    """Form factors by the hemicube: ``F[i, j]`` = sum of the delta form factors of i's pixels that see j's front.

    Args:
        patches: from ``make_patches``.
        resolution: pixels across a full hemicube face (even).
        backend: ``"auto"``, ``"jax"`` or ``"mitsuba"`` (``visibility.ray_backend``).
        progress: optional ``callable(done, total)`` in patches.

    Returns:
        ``(F (N, N) float64, FormFactorInfo)``.
    """
    from ._form_factors import FormFactorInfo  # noqa: PLC0415 (cycle: _form_factors imports this module)

    t0 = time.perf_counter()
    directions, delta, _, _ = hemicube_pixels(int(resolution))
    K, N = directions.shape[0], patches.count
    vertices, faces = patches.mesh()
    eps = shadow_ray_offset(vertices)
    frames = _frames(patches)
    origins = patches.centroids + eps * patches.normals
    F = np.zeros((N, N))
    rays = ray_backend(backend, vertices, faces, work=float(N) * K * faces.shape[0], query="closest_hit")
    block = max(1, _RAY_BATCH // K)
    cast = 0.0
    for lo in range(0, N, block):
        hi = min(lo + block, N)
        d = np.einsum("kc,bcx->bkx", directions, frames[lo:hi])  # (B, K, 3) world directions
        o = np.repeat(origins[lo:hi], K, axis=0)
        t = time.perf_counter()
        hit = rays.closest_hit(o, d.reshape(-1, 3)).face_id.reshape(hi - lo, K)
        cast += time.perf_counter() - t
        hit_safe = np.where(hit >= 0, hit, 0)
        front = (hit >= 0) & (np.einsum("bkx,bkx->bk", d, patches.normals[hit_safe]) < 0.0)
        rows = np.broadcast_to(np.arange(hi - lo)[:, None], hit.shape)
        F[lo:hi] = np.bincount(
            (rows * N + hit_safe)[front], weights=np.broadcast_to(delta, hit.shape)[front], minlength=(hi - lo) * N
        ).reshape(hi - lo, N)
        if progress is not None:
            progress(hi, N)
    info = FormFactorInfo("hemicube", time.perf_counter() - t0 - cast, cast, N * K, 0, N * K, backend)
    return F, info
