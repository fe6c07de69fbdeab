"""Brute-force ray/triangle occlusion in pure JAX: the ``"jax"`` shadow-ray back-end.

``occluded(origins, directions, tmax, vertices, faces)`` answers, per ray, "does
any triangle lie on the ray between ``t = 0`` and ``t = tmax``?" -- the one
query shadow rays need (visibility.py). Every ray is tested against every
triangle: O(rays x triangles) work, fine for the small scenes of tests and
tutorials; ``visibility.JAX_SHADOW_RAY_LIMIT`` sends larger queries to the
Mitsuba/Dr.Jit back-end (its BVH), which has the same signature.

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
plane does not hit. All quantities are laid out as separate x, y, z arrays
(no trailing axis of 3, which XLA's CPU back-end handles slowly; see
``_numerics.dot3``).

Memory stays bounded: rays are processed in blocks of ``RAY_BLOCK`` and, inside
one jit-compiled kernel, the triangles are scanned in chunks of
``TRIANGLE_CHUNK``, so no intermediate is larger than ``RAY_BLOCK x
TRIANGLE_CHUNK`` (2^19 pairs: 4 MiB per float64 array, a few tens of MiB in
all). Padded rays have ``tmax = 0`` and padded triangles never pass the
parallel test, so neither can report a hit. The kernel compiles once per
padded triangle count (a power of two of chunks). Measured on 2 CPU cores:
~1.5e8 ray-triangle tests per second (float64).

Computed in float64 whatever JAX's x64 setting (the geometry stage is float64
numpy and is never differentiated).

Neighbours: visibility.py (builds the shadow rays, picks the back-end),
_drjit_backend.py (the Mitsuba back-end, same signature), _raster.py (primary
rays, the same two-sided inclusive test organised as a z-buffer).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["occluded", "RAY_BLOCK", "TRIANGLE_CHUNK", "DET_REL_EPS", "BARY_EPS"]

#: Rays per kernel call (at TRIANGLE_CHUNK triangles per step; more for fewer triangles).
RAY_BLOCK = 1024
#: Triangles per step of the kernel's scan (RAY_BLOCK x TRIANGLE_CHUNK = 2^19 pairs).
TRIANGLE_CHUNK = 512
#: A ray whose direction has ``|n_hat . d| <= DET_REL_EPS`` (``n_hat`` the triangle's
#: unit normal) runs parallel to the triangle's plane and does not hit it: there
#: the hit point would be decided by rounding (and a ray grazing a plane it starts
#: on is exactly the case shadow rays must not report).
DET_REL_EPS = 1e-12
#: Barycentric slack: triangles are widened by this (relative to their own size)
#: so shared edges leave no cracks. 1e-9 is ~1e7 float64 ulps, far above the
#: rounding of ``u, v`` and far below any visible size.
BARY_EPS = 1e-9

_FIELDS = 13  # n (3), n . a, r1 (3), -r1 . a, r2 (3), -r2 . a, parallel threshold


@jax.jit
def _block(origins, directions, tmax, tris):
    """Occlusion of one ray block ``(R,)`` by all triangles, ``tris`` of shape (chunks, _FIELDS, T)."""
    ox, oy, oz = (origins[:, k : k + 1] for k in range(3))
    dx, dy, dz = (directions[:, k : k + 1] for k in range(3))
    t_end = tmax[:, None]

    def step(blocked, f):
        nx, ny, nz, n_a, ux, uy, uz, u0, vx, vy, vz, v0, eps = (f[k][None, :] for k in range(_FIELDS))
        den = nx * dx + ny * dy + nz * dz  # (R, T)
        ok = jnp.abs(den) > eps
        t = (n_a - (nx * ox + ny * oy + nz * oz)) / jnp.where(ok, den, 1.0)
        qx, qy, qz = ox + t * dx, oy + t * dy, oz + t * dz
        u = ux * qx + uy * qy + uz * qz + u0
        v = vx * qx + vy * qy + vz * qz + v0
        hit = ok & (u >= -BARY_EPS) & (v >= -BARY_EPS) & (u + v <= 1.0 + BARY_EPS) & (t > 0.0) & (t < t_end)
        return blocked | jnp.any(hit, axis=1), None

    blocked, _ = jax.lax.scan(step, jnp.zeros(origins.shape[0], dtype=bool), tris)
    return blocked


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


def occluded(origins, directions, tmax, vertices, faces) -> np.ndarray:
    """Whether each ray ``origins + t directions``, ``0 < t < tmax``, hits a triangle.

    Args:
        origins: (N, 3) ray origins (already offset off their surface by the caller).
        directions: (N, 3) ray directions (unit length, so ``t`` is a distance).
        tmax: (N,) the far end of each segment (``inf`` allowed).
        vertices: (V, 3) and faces: (F, 3): the occluding triangles.

    Returns:
        (N,) bool numpy array, True where the segment is blocked.
    """
    o = np.asarray(origins, dtype=np.float64).reshape(-1, 3)
    d = np.asarray(directions, dtype=np.float64).reshape(-1, 3)
    tm = np.asarray(tmax, dtype=np.float64).reshape(-1)
    if not (o.shape[0] == d.shape[0] == tm.shape[0]):
        raise ValueError(f"occluded: origins {o.shape}, directions {d.shape} and tmax {tm.shape} disagree in length")
    n = o.shape[0]
    f = np.asarray(faces)
    if n == 0 or f.size == 0:
        return np.zeros(n, dtype=bool)
    fields = _triangle_fields(np.asarray(vertices, dtype=np.float64), f.reshape(-1, 3))
    n_tri = fields.shape[0]
    # A few triangles get a narrow chunk and a longer ray block (the same 2^19 pairs per
    # step), so a 6-triangle scene does not pay for 512 padded ones.
    width = min(TRIANGLE_CHUNK, 1 << max(0, n_tri - 1).bit_length())
    ray_block = RAY_BLOCK * (TRIANGLE_CHUNK // width)
    chunks = -(-n_tri // width)
    chunks = 1 << max(0, chunks - 1).bit_length()  # a power of two: few distinct compiled shapes
    padded = np.zeros((chunks * width, _FIELDS))
    padded[:, -1] = np.inf  # padding: |n . d| = 0 is never above an infinite threshold
    padded[:n_tri] = fields
    tris = padded.reshape(chunks, width, _FIELDS).transpose(0, 2, 1)
    blocks = -(-n // ray_block)
    # padded rays: direction 0 is parallel to every plane (and tmax 0): never a hit
    ob, db, tb = np.zeros((blocks * ray_block, 3)), np.zeros((blocks * ray_block, 3)), np.zeros(blocks * ray_block)
    ob[:n], db[:n], tb[:n] = o, d, tm
    with jax.enable_x64(True):
        tris = jnp.asarray(tris)
        # dispatch every block before reading any back, so JAX's async dispatch keeps the CPU busy
        parts = [
            _block(jnp.asarray(ob[k : k + ray_block]), jnp.asarray(db[k : k + ray_block]), jnp.asarray(tb[k : k + ray_block]), tris)
            for k in range(0, blocks * ray_block, ray_block)
        ]
        out = np.concatenate([np.asarray(x) for x in parts])
    return out[:n]
