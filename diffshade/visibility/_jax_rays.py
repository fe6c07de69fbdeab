"""Brute-force ray/triangle queries in pure JAX: the one kernel behind ``JaxBackend``'s rays.

``_cast_block`` tests a block of rays against every triangle and reduces over
the triangles with one of two switches: ``closest=False`` answers "does any
triangle lie on the ray between ``t = 0`` and ``t = tmax``?" (shadow rays,
radiosity's visibility segments) and ``closest=True`` "which triangle does the
ray hit first, where, at which barycentrics?" (hemicube pixels, a ray
tracer's secondary rays). Every ray is tested against every triangle:
O(rays x triangles) work, fine for the small scenes of tests and tutorials;
``ray_backend`` (``_backends.py``) sends larger queries to the Mitsuba/Dr.Jit
back-end (its BVH), which answers the same queries.

The test (a precomputed-plane form of Moller-Trumbore). Per triangle
``(a, e1 = b - a, e2 = c - a)`` with normal ``n = e1 x e2``, numpy precomputes
``n``, ``n . a`` and the two rows ``r1 = (e2 x n) / |n|^2``,
``r2 = (n x e1) / |n|^2`` that give the barycentrics of a point ``q`` of the
plane as ``u = r1 . (q - a)``, ``v = r2 . (q - a)``. Per (ray, triangle):
``t = (n . a - n . o) / (n . d)``, ``q = o + t d``, hit iff ``u, v >= -BARY_EPS``,
``u + v <= 1 + BARY_EPS`` and ``0 < t < tmax``. Two-sided (a shadow ray is
blocked by a back face too); the edges are widened by ``BARY_EPS`` so that a
ray through the shared edge of a closed mesh cannot slip between its two
triangles through rounding. A ray within ``DET_REL_EPS`` of parallel to the
plane does not hit (both in ``_epsilons.py``). The closest hit is the
smallest ``t``; an exact tie goes to the smaller face index. Its weights are
``(1 - u - v, u, v)`` of the face's vertices 0, 1, 2 (Mitsuba's and the
z-buffer's convention). All quantities are laid out as separate x, y, z
arrays (no trailing axis of 3, which XLA's CPU back-end handles slowly; see
``_xla.xyz_columns``).

Memory stays bounded: rays are processed in blocks of ``RAY_BLOCK`` and, inside
one jit-compiled kernel, the triangles are scanned in chunks of
``TRIANGLE_CHUNK``, so no intermediate is larger than ``RAY_BLOCK x
TRIANGLE_CHUNK`` (2^19 pairs: 4 MiB per float64 array, a few tens of MiB in
all). Padded rays have ``tmax = 0`` and padded triangles never pass the
parallel test, so neither can report a hit. The kernel compiles once per
padded triangle count (a power of two of chunks) and switch. Throughput:
~1.5e8 ray-triangle tests per second (float64, any-hit;
benchmarks/backend_speed.py, docs/benchmarks.md).

Computed in float64 whatever JAX's x64 setting (the geometry stage is float64
numpy and is never differentiated).

Neighbours: _backends.py (the interface, ``JaxBackend``), _epsilons.py,
_raster.py (primary rays, the same two-sided inclusive test organised as a
z-buffer), _mitsuba.py (the BVH back-end).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._xla import xyz_columns
from ._epsilons import BARY_EPS, DET_REL_EPS

__all__ = ["TriangleTable", "triangle_table", "cast", "RAY_BLOCK", "TRIANGLE_CHUNK"]

#: Rays per kernel call (at TRIANGLE_CHUNK triangles per step; more for fewer triangles).
RAY_BLOCK = 1024
#: Triangles per step of the kernel's scan (RAY_BLOCK x TRIANGLE_CHUNK = 2^19 pairs).
TRIANGLE_CHUNK = 512

_FIELDS = 13  # n (3), n . a, r1 (3), -r1 . a, r2 (3), -r2 . a, parallel threshold


@functools.partial(jax.jit, static_argnames="closest")
def _cast_block(origins, directions, tmax, tris, *, closest):
    """One ray block ``(R,)`` against all triangles, ``tris`` of shape (chunks, _FIELDS, T).

    ``closest=False``: (R,) bool, some triangle is hit in ``(0, tmax)``.
    ``closest=True``: ``(t, face, u, v)`` of the nearest such hit, each (R,)
    (``t = inf``, ``face = -1`` where none).
    """
    ox, oy, oz = xyz_columns(origins)
    dx, dy, dz = xyz_columns(directions)
    t_end = tmax[:, None]
    width = tris.shape[2]

    def step(carry, item):
        f, chunk = item
        nx, ny, nz, n_a, ux, uy, uz, u0, vx, vy, vz, v0, eps = (f[k][None, :] for k in range(_FIELDS))
        den = nx * dx + ny * dy + nz * dz  # (R, T)
        ok = jnp.abs(den) > eps
        t = (n_a - (nx * ox + ny * oy + nz * oz)) / jnp.where(ok, den, 1.0)
        qx, qy, qz = ox + t * dx, oy + t * dy, oz + t * dz
        u = ux * qx + uy * qy + uz * qz + u0
        v = vx * qx + vy * qy + vz * qz + v0
        hit = ok & (u >= -BARY_EPS) & (v >= -BARY_EPS) & (u + v <= 1.0 + BARY_EPS) & (t > 0.0) & (t < t_end)
        if not closest:
            return carry | jnp.any(hit, axis=1), None
        best_t, best_i, best_u, best_v = carry
        t_hit = jnp.where(hit, t, jnp.inf)
        k = jnp.argmin(t_hit, axis=1)[:, None]  # the first of exact ties: the smaller face index
        pick = lambda a: jnp.take_along_axis(a, k, axis=1)[:, 0]  # noqa: E731
        t_k = pick(t_hit)
        better = t_k < best_t  # strict: an earlier chunk (smaller indices) keeps a tie
        return (
            jnp.where(better, t_k, best_t),
            jnp.where(better, chunk * width + k[:, 0], best_i),
            jnp.where(better, pick(u), best_u),
            jnp.where(better, pick(v), best_v),
        ), None

    n = origins.shape[0]
    if closest:
        init = (jnp.full(n, jnp.inf), jnp.full(n, -1, dtype=jnp.int64), jnp.zeros(n), jnp.zeros(n))
    else:
        init = jnp.zeros(n, dtype=bool)
    out, _ = jax.lax.scan(step, init, (tris, jnp.arange(tris.shape[0], dtype=jnp.int64)))
    return out


class TriangleTable(NamedTuple):
    """The kernel's per-triangle rows of one mesh, padded and chunked (built once per mesh).

    Attributes:
        tris: (chunks, _FIELDS, width) float64, chunks a power of two.
        count: the mesh's number of triangles.
        ray_block: rays per kernel call (``RAY_BLOCK`` scaled up for narrow chunks).
    """

    tris: np.ndarray
    count: int
    ray_block: int


def _triangle_fields(vertices, faces):
    """Per-triangle plane and barycentric rows, (F, _FIELDS) float64; degenerate triangles never hit."""
    tri = vertices[faces]
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    n = np.cross(e1, e2)
    nn = np.sum(n * n, axis=1)
    good = nn > 0.0
    inv = np.divide(1.0, nn, out=np.zeros_like(nn), where=good)
    r1 = np.cross(e2, n) * inv[:, None]
    r2 = np.cross(n, e1) * inv[:, None]
    eps = np.where(good, DET_REL_EPS * np.sqrt(nn), np.inf)  # |n . d| vs |n|: unit d
    offset = lambda r: np.sum(r * a, axis=1, keepdims=True)  # noqa: E731
    return np.concatenate([n, offset(n), r1, -offset(r1), r2, -offset(r2), eps[:, None]], axis=1)


def triangle_table(vertices, faces) -> TriangleTable:
    """The kernel's table of the mesh ``(vertices (V, 3), faces (F, 3))`` (already validated)."""
    f = np.asarray(faces).reshape(-1, 3)
    fields = _triangle_fields(np.asarray(vertices, dtype=np.float64), f) if f.size else np.zeros((0, _FIELDS))
    n_tri = fields.shape[0]
    # A few triangles get a narrow chunk and a longer ray block (the same 2^19 pairs per
    # step), so a 6-triangle scene does not pay for 512 padded ones.
    width = min(TRIANGLE_CHUNK, 1 << max(0, n_tri - 1).bit_length())
    chunks = 1 << max(0, -(-n_tri // width) - 1).bit_length()  # a power of two: few compiled shapes
    padded = np.zeros((chunks * width, _FIELDS))
    padded[:, -1] = np.inf  # padding: |n . d| = 0 is never above an infinite threshold
    padded[:n_tri] = fields
    tris = padded.reshape(chunks, width, _FIELDS).transpose(0, 2, 1)
    return TriangleTable(np.ascontiguousarray(tris), n_tri, RAY_BLOCK * (TRIANGLE_CHUNK // width))


def cast(origins, directions, tmax, table: TriangleTable, *, closest: bool):
    """Rays ``origins + t directions``, ``0 < t < tmax``, against the table's triangles.

    Args:
        origins, directions: (N, 3) float64 (unit directions, so ``t`` is a distance).
        tmax: (N,) float64 (``inf`` allowed).
        table: from ``triangle_table``.
        closest: the switch (see ``_cast_block``).

    Returns:
        ``closest=False``: (N,) bool, True where the segment is blocked.
        ``closest=True``: ``(t (N,) float64 (inf: miss), face (N,) int64 (-1: miss),
        barycentric (N, 3) float64 (0: miss))``.
    """
    n = origins.shape[0]
    if n == 0 or table.count == 0:
        if not closest:
            return np.zeros(n, dtype=bool)
        return np.full(n, np.inf), np.full(n, -1, dtype=np.int64), np.zeros((n, 3))
    ray_block = table.ray_block
    blocks = -(-n // ray_block)
    # padded rays: direction 0 is parallel to every plane (and tmax 0): never a hit
    ob, db, tb = np.zeros((blocks * ray_block, 3)), np.zeros((blocks * ray_block, 3)), np.zeros(blocks * ray_block)
    ob[:n], db[:n], tb[:n] = origins, directions, tmax
    with jax.enable_x64(True):
        tris = jnp.asarray(table.tris)
        # dispatch every block before reading any back, so JAX's async dispatch keeps the CPU busy
        parts = [
            _cast_block(
                jnp.asarray(ob[k : k + ray_block]), jnp.asarray(db[k : k + ray_block]), jnp.asarray(tb[k : k + ray_block]),
                tris, closest=closest,
            )
            for k in range(0, blocks * ray_block, ray_block)
        ]
        if not closest:
            return np.concatenate([np.asarray(p) for p in parts])[:n]
        t, face, u, v = (np.concatenate([np.asarray(p[c]) for p in parts])[:n] for c in range(4))
    hit = face >= 0
    # inside the BARY_EPS slack a weight can be ~-1e-9: clamp and renormalise, so that the
    # weights are non-negative and sum to 1 as the G-buffer's are
    w = np.maximum(np.stack([1.0 - u - v, u, v], axis=1), 0.0)
    bary = np.where(hit[:, None], w / np.where(hit, w.sum(axis=1), 1.0)[:, None], 0.0)
    return t, face.astype(np.int64), bary
