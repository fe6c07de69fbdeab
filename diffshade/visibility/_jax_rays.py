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

Spheres. ``_sphere_block`` is the same kernel for analytic spheres
``(centre c, radius r)``, tested by ``sphere_roots``: with ``oc = o - c``,
``a = d . d`` (1 for the interface's unit directions, kept so that ``t`` is
exact in the ray's own parametrisation, as the triangle test's is),
``b = d . oc`` and ``cc = |oc|^2 - r^2`` the ray meets the sphere where
``a t^2 + 2 b t + cc = 0``. The discriminant ``disc = b^2 - a cc`` is
evaluated as ``a (r^2 - |oc - (b / a) d|^2)`` (equal in exact arithmetic):
``b^2 - a cc`` subtracts two numbers of size ``|oc|^2`` and loses
``eps |oc|^2`` of a ``disc`` that near a far sphere's silhouette is small,
while the perpendicular offset ``oc - (b / a) d`` is accurate to
``eps |oc|`` (on a sphere 1e4 away, or of radius 1e-3 at 10, ``t`` keeps
~1e-16 relative where the textbook discriminant loses ~1e-11;
tests/test_sphere_rays.py). Roots without cancellation:
``q = -(b + copysign(sqrt(disc), b))``, ``t = q / a`` and ``t = cc / q``
(the textbook ``(-b +- sqrt(disc)) / a`` subtracts two nearly equal numbers
for the root near 0 of a ray that starts near the surface). The hit is the
smaller root in ``0 < t < tmax``, else the larger one: two-sided, a ray
starting inside hits the exit point. A tangent ray (``disc = 0``) hits:
inclusive, as the triangle edges are; no slack is added, since spheres share
no edges a ray could slip through. The same ``t > 0`` lower bound as
triangles (no tolerance: callers start rays off surfaces). Among spheres an
exact tie goes to the smaller sphere index; ``cast_spheres`` answers as
``cast`` does, and ``_backends.py`` merges the two (the smaller ``t``; an
exact tie goes to the triangle). Padded spheres have ``r^2 = -inf``: a
negative discriminant, never a hit.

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

__all__ = [
    "TriangleTable", "triangle_table", "cast", "SphereTable", "sphere_table", "cast_spheres", "sphere_roots",
    "RAY_BLOCK", "TRIANGLE_CHUNK",
]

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
        return _keep_nearest(carry, jnp.where(hit, t, jnp.inf), (u, v), chunk * width), None

    return _scan_chunks(step, origins.shape[0], tris, closest, extras=2)


def _keep_nearest(best, t_hit, extras, first_index):
    """The running nearest hit ``best = (t, index, *extras)`` (each (R,)) after one chunk's ``t_hit`` (R, T).

    ``t_hit`` is ``inf`` off the hits; ``extras`` (each (R, T)) are carried for the
    chosen column; ``first_index`` is the chunk's first primitive index.
    """
    k = jnp.argmin(t_hit, axis=1)[:, None]  # the first of exact ties: the smaller index
    pick = lambda a: jnp.take_along_axis(a, k, axis=1)[:, 0]  # noqa: E731
    t_k = pick(t_hit)
    better = t_k < best[0]  # strict: an earlier chunk (smaller indices) keeps a tie
    new = (t_k, first_index + k[:, 0], *(pick(e) for e in extras))
    return tuple(jnp.where(better, a, b) for a, b in zip(new, best))


def _scan_chunks(step, n, table, closest, extras):
    """``step`` scanned over the table's chunks, from "no hit": (n,) bool, or ``(t, index, *extras)`` (n,) each."""
    if closest:
        init = (jnp.full(n, jnp.inf), jnp.full(n, -1, dtype=jnp.int64), *(jnp.zeros(n) for _ in range(extras)))
    else:
        init = jnp.zeros(n, dtype=bool)
    out, _ = jax.lax.scan(step, init, (table, jnp.arange(table.shape[0], dtype=jnp.int64)))
    return out


def sphere_roots(o, d, c, r2, xp):
    """Both roots of ray/sphere, ``(near, far, real)``: the stable quadratic of the module docstring.

    Written once for the JAX kernel (``xp = jnp``, rays (R, 1) against spheres
    (1, S)) and for the float64 recomputation of Mitsuba's sphere hits
    (``xp = np``, (N,) arrays).

    Args:
        o, d: ray origins and directions, each a tuple of x, y, z arrays.
        c: sphere centres, a tuple of x, y, z arrays; r2: squared radii.
        xp: ``numpy`` or ``jax.numpy``.

    Returns:
        ``near <= far``, the two ``t`` of the ray's line on the sphere, and ``real``
        (``disc >= 0``, tangent inclusive); where not ``real`` the roots are those of
        ``disc = 0`` (the line's nearest point to the centre).
    """
    ocx, ocy, ocz = o[0] - c[0], o[1] - c[1], o[2] - c[2]
    dx, dy, dz = d
    a = dx * dx + dy * dy + dz * dz  # per ray; 0 only for padded rays
    inv_a = 1.0 / xp.where(a > 0.0, a, 1.0)
    b = dx * ocx + dy * ocy + dz * ocz
    cc = ocx * ocx + ocy * ocy + ocz * ocz - r2
    h = b * inv_a  # the foot of the perpendicular from the centre, along the ray
    px, py, pz = ocx - h * dx, ocy - h * dy, ocz - h * dz
    disc = a * (r2 - (px * px + py * py + pz * pz))  # = b^2 - a cc, without its cancellation
    q = -(b + xp.copysign(xp.sqrt(xp.maximum(disc, 0.0)), b))
    # q = 0 only where b = disc = 0, i.e. cc = 0: both roots are 0
    t1, t2 = q * inv_a, xp.where(q != 0.0, cc / xp.where(q != 0.0, q, 1.0), 0.0)
    return xp.minimum(t1, t2), xp.maximum(t1, t2), disc >= 0.0


@functools.partial(jax.jit, static_argnames="closest")
def _sphere_block(origins, directions, tmax, spheres, *, closest):
    """One ray block ``(R,)`` against all spheres, ``spheres`` of shape (chunks, 4, S): centre x, y, z and r^2.

    ``closest=False``: (R,) bool, some sphere is hit in ``(0, tmax)``.
    ``closest=True``: ``(t, sphere)`` of the nearest such hit, each (R,)
    (``t = inf``, ``sphere = -1`` where none).
    """
    o, d = xyz_columns(origins), xyz_columns(directions)
    t_end = tmax[:, None]
    width = spheres.shape[2]

    def step(carry, item):
        f, chunk = item
        near, far, real = sphere_roots(o, d, (f[0][None, :], f[1][None, :], f[2][None, :]), f[3][None, :], jnp)
        t = jnp.where(near > 0.0, near, far)  # from inside: the exit point
        hit = real & (t > 0.0) & (t < t_end)
        if not closest:
            return carry | jnp.any(hit, axis=1), None
        return _keep_nearest(carry, jnp.where(hit, t, jnp.inf), (), chunk * width), None

    return _scan_chunks(step, origins.shape[0], spheres, closest, extras=0)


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


def _chunked(fields, pad):
    """Rows ``fields`` (P, K) padded with the row ``pad`` and chunked: ``((chunks, K, width), ray_block)``."""
    count, n_fields = fields.shape
    # A few primitives get a narrow chunk and a longer ray block (the same 2^19 pairs per
    # step), so a 6-triangle scene does not pay for 512 padded ones.
    width = min(TRIANGLE_CHUNK, 1 << max(0, count - 1).bit_length())
    chunks = 1 << max(0, -(-count // width) - 1).bit_length()  # a power of two: few compiled shapes
    padded = np.tile(np.asarray(pad, np.float64), (chunks * width, 1))
    padded[:count] = fields
    rows = padded.reshape(chunks, width, n_fields).transpose(0, 2, 1)
    return np.ascontiguousarray(rows), RAY_BLOCK * (TRIANGLE_CHUNK // width)


def triangle_table(vertices, faces) -> TriangleTable:
    """The kernel's table of the mesh ``(vertices (V, 3), faces (F, 3))`` (already validated)."""
    f = np.asarray(faces).reshape(-1, 3)
    fields = _triangle_fields(np.asarray(vertices, dtype=np.float64), f) if f.size else np.zeros((0, _FIELDS))
    pad = np.zeros(_FIELDS)
    pad[-1] = np.inf  # padding: |n . d| = 0 is never above an infinite threshold
    rows, ray_block = _chunked(fields, pad)
    return TriangleTable(rows, fields.shape[0], ray_block)


class SphereTable(NamedTuple):
    """The sphere kernel's rows (centre x, y, z, r^2) of a set of spheres, padded and chunked as ``TriangleTable``.

    Attributes:
        spheres: (chunks, 4, width) float64, chunks a power of two.
        count: the number of spheres.
        ray_block: rays per kernel call.
    """

    spheres: np.ndarray
    count: int
    ray_block: int


def sphere_table(centres, radii) -> SphereTable:
    """The sphere kernel's table of ``centres (S, 3)``, ``radii (S,)`` (already validated)."""
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    fields = np.concatenate([c, np.square(np.asarray(radii, np.float64)).reshape(-1, 1)], axis=1)
    rows, ray_block = _chunked(fields, [0.0, 0.0, 0.0, -np.inf])  # r^2 = -inf: never a real root
    return SphereTable(rows, c.shape[0], ray_block)


def _cast_blocks(kernel, origins, directions, tmax, rows, ray_block, closest):
    """``kernel`` over the rays in blocks of ``ray_block`` against the table ``rows``; its outputs concatenated."""
    n = origins.shape[0]
    blocks = -(-n // ray_block)
    # padded rays: direction 0 is parallel to every plane (and tmax 0): never a hit
    ob, db, tb = np.zeros((blocks * ray_block, 3)), np.zeros((blocks * ray_block, 3)), np.zeros(blocks * ray_block)
    ob[:n], db[:n], tb[:n] = origins, directions, tmax
    with jax.enable_x64(True):
        table = jnp.asarray(rows)
        # dispatch every block before reading any back, so JAX's async dispatch keeps the CPU busy
        parts = [
            kernel(
                jnp.asarray(ob[k : k + ray_block]), jnp.asarray(db[k : k + ray_block]), jnp.asarray(tb[k : k + ray_block]),
                table, closest=closest,
            )
            for k in range(0, blocks * ray_block, ray_block)
        ]
        if not closest:
            return np.concatenate([np.asarray(p) for p in parts])[:n]
        return tuple(np.concatenate([np.asarray(p[c]) for p in parts])[:n] for c in range(len(parts[0])))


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
    out = _cast_blocks(_cast_block, origins, directions, tmax, table.tris, table.ray_block, closest)
    if not closest:
        return out
    t, face, u, v = out
    hit = face >= 0
    # inside the BARY_EPS slack a weight can be ~-1e-9: clamp and renormalise, so that the
    # weights are non-negative and sum to 1 as the G-buffer's are
    w = np.maximum(np.stack([1.0 - u - v, u, v], axis=1), 0.0)
    bary = np.where(hit[:, None], w / np.where(hit, w.sum(axis=1), 1.0)[:, None], 0.0)
    return t, face.astype(np.int64), bary


def cast_spheres(origins, directions, tmax, table: SphereTable, *, closest: bool):
    """Rays ``origins + t directions``, ``0 < t < tmax``, against the table's spheres (as ``cast``).

    Returns:
        ``closest=False``: (N,) bool, True where a sphere lies on the segment.
        ``closest=True``: ``(t (N,) float64 (inf: miss), sphere (N,) int64 (-1: miss))``.
    """
    n = origins.shape[0]
    if n == 0 or table.count == 0:
        return np.zeros(n, dtype=bool) if not closest else (np.full(n, np.inf), np.full(n, -1, dtype=np.int64))
    out = _cast_blocks(_sphere_block, origins, directions, tmax, table.spheres, table.ray_block, closest)
    return out if not closest else (out[0], out[1].astype(np.int64))
