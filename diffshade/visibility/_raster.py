"""Primary visibility in pure JAX: a tiled z-buffer that is exactly pixel-centre ray casting.

This is the pure-JAX back-end of the geometry stage (DESIGN.md, "Architecture"):
for every pixel it finds the triangle that the camera's pixel ray hits first,
the ray parameter of the hit and the hit's barycentric weights. It must give
what Mitsuba's ray casting gives on the same scene, so it *is* ray casting (a
Moller-Trumbore-equivalent test of the pixel-centre ray ``camera.rays()``
against the triangle, two-sided, inclusive edges), organised as a rasterizer
so that each pixel is only tested against the triangles that can cover it:

1. Binning (numpy, float64; the geometry stage is never differentiated).
   Vertices are projected with ``camera.project``. A triangle wholly behind the
   camera or wholly outside one side plane of the view frustum is dropped. A
   triangle in front of the camera projects to the convex hull of its projected
   vertices, so its screen bounding box, padded by one pixel against rounding,
   holds every pixel centre whose ray can hit it. A triangle with a vertex
   behind or (nearly) on the camera plane has no such bound, and goes to every
   tile instead of being clipped wrongly. Each triangle is listed in every
   ``tile x tile`` pixel tile its box touches (``np.repeat`` + a stable sort:
   within a tile, faces stay in ascending index order).
2. Tracing (jitted JAX). Each tile's list is cut into work items of ``chunk``
   triangles (the last one padded with a dummy that is never hit), so every
   item has one shape: a single kernel compiles once per (tile, chunk, dtype),
   whatever the scene, and no tile is padded to the worst tile's length. A
   kernel call takes a fixed batch of items, ``2**19`` (pixel, triangle) pairs,
   which bounds memory; it tests the item's pixel rays against its triangles
   and min-reduces over them. While the next call runs, numpy merges the
   previous results into a per-tile z-buffer of ``(t, face)``.
3. Barycentrics of the winning face at each hit pixel, from the same edge
   values as the hit test (numpy, in the compute dtype).

The ray/triangle test. All rays share the camera origin ``o``, so with the
vertices relative to it (``A, B, C = v0 - o, v1 - o, v2 - o``) the
Moller-Trumbore quantities are dot products of the ray direction ``d`` with
per-triangle vectors. The edge functions ``e0 = d . (B x C)``,
``e1 = d . (C x A)``, ``e2 = d . (A x B)`` are ``det`` times Moller-Trumbore's
``(1 - u - v, u, v)``, so the ray hits the triangle iff all three have one sign
(zeros included: inclusive edges) and then ``(w0, w1, w2) = (e0, e1, e2) / (e0 +
e1 + e2)``. The hit distance is ``t = (n . A) / (n . d)`` with the normal ``n =
(B - A) x (C - A)`` (accurate even for tiny far triangles, like Moller-Trumbore's
``t``). Each edge vector is computed as ``((P + Q) / 2) x (Q - P)`` (``= P x Q``),
which is symmetric in the edge's endpoints: the two triangles sharing an edge
get exactly negated edge vectors and so exactly negated edge values, and with
inclusive edges every ray through a closed mesh hits at least one of them (no
cracks). A hit needs ``t > t_min``, with ``t_min = 64 eps |v - o|_max`` of the
face (``eps`` of the compute dtype, ``T_MIN_REL_EPS`` in ``_epsilons.py``):
relative to the face's distance, it only rejects hits lost in rounding at the
camera origin. The camera's near/far clip
(``camera.clip_range()``, Mitsuba's perspective sensor) adds, per pixel,
``t_near <= t <= t_far``: surfaces nearer than the near plane or beyond the far
plane are not seen, and the ray goes on to what lies behind them. The nearest
hit wins; an exact tie in ``t`` goes to the smaller face index.

Neighbours: ``scene/camera.py`` makes the rays; ``_backends.py`` makes this
``JaxBackend.primary``; ``_gbuffer.py`` builds the G-buffer from these
fragments; ``_mitsuba.py`` is the back-end that must agree with it;
``_epsilons.py`` holds its tolerances.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._validate import validate_mesh
from ._epsilons import NEAR_PLANE_REL, T_MIN_REL_EPS

__all__ = ["Fragments", "rasterize", "edge_records"]

# Per-face record: three edge vectors, the normal, the plane offset n . A, t_min.
_N_FIELDS = 14
# (pixel, triangle) pairs per kernel call: a few MB per float64 intermediate,
# and enough work per call that dispatch overhead stays small.
_PAIRS_PER_CALL = 1 << 19


class Fragments(NamedTuple):
    """What the pixel-centre ray of every pixel hits first.

    Attributes:
        face_id: ``(H, W)`` int32, index of the face hit, ``-1`` where the ray
            hits nothing.
        t: ``(H, W)`` ray parameter of the nearest hit (directions are unit,
            so this is the distance from the camera origin); ``+inf`` where no hit.
        barycentric: ``(H, W, 3)`` weights ``(w0, w1, w2)`` of the face's
            vertices 0, 1, 2 at the hit (``w0 = 1 - u - v, w1 = u, w2 = v`` of
            Moller-Trumbore), non-negative, summing to 1; 0 where no hit.
    """

    face_id: jax.Array
    t: jax.Array
    barycentric: jax.Array


def _compute_dtype(dtype):
    default = jax.dtypes.canonicalize_dtype(jnp.float64)
    if dtype is None:
        return np.dtype(default)
    dtype = np.dtype(dtype)
    if dtype not in (np.dtype(np.float32), np.dtype(np.float64)):
        raise ValueError(f"rasterize: dtype must be float32 or float64, got {dtype}")
    if dtype == np.float64 and default != np.float64:
        raise ValueError("rasterize: dtype=float64 needs jax_enable_x64 (JAX would silently compute in float32)")
    return dtype


def _cross(a, b):
    """Row-wise ``a x b`` of ``(n, 3)`` arrays (written out: several times faster than ``np.cross``)."""
    x = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    y = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    z = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    return np.stack([x, y, z], axis=1)


def edge_records(rel, f):
    """Per face ``(F, 13)``: edge vectors ``B x C, C x A, A x B``, normal ``n``, ``n . A``.

    ``rel`` are the vertices relative to the ray origin (the camera's). Shared
    with the Mitsuba back-end, which recomputes ``t`` and the weights of the
    face it found with exactly these numbers, so both back-ends agree to
    float64 rounding.
    """
    A, B, C = rel[f[:, 0]], rel[f[:, 1]], rel[f[:, 2]]

    def edge(P, Q):
        # = P x Q, written symmetrically so that the edge (Q, P) of the
        # neighbouring face gets exactly the negated vector.
        return _cross((P + Q) * 0.5, Q - P)

    n = _cross(B - A, C - A)
    return np.concatenate([edge(B, C), edge(C, A), edge(A, B), n, np.sum(n * A, axis=1)[:, None]], axis=1)


def _face_records(camera, v, f, dtype):
    """Per-face ``(F + 1, 14)`` records in ``dtype`` (``edge_records`` and a ``t_min``); row ``F`` is never hit."""
    rel = v - np.asarray(camera.origin)
    r = np.sqrt(np.max(np.stack([np.sum(X * X, axis=1) for X in (rel[f[:, 0]], rel[f[:, 1]], rel[f[:, 2]])]), axis=0))
    t_min = T_MIN_REL_EPS * np.finfo(dtype).eps * r
    rec = np.zeros((f.shape[0] + 1, _N_FIELDS))
    rec[:-1] = np.concatenate([edge_records(rel, f), t_min[:, None]], axis=1)
    return rec.astype(dtype), r


def _bin(camera, v, f, r_face, tile):
    """Tile lists: ``(tile_of_pair, face_of_pair)`` sorted by tile, faces ascending within a tile."""
    W, H = camera.width, camera.height
    n_tx, n_ty = -(-W // tile), -(-H // tile)
    F = f.shape[0]
    rel = v - np.asarray(camera.origin)
    xc = (rel @ np.asarray(camera.left))[f]
    yc = (rel @ np.asarray(camera.up))[f]
    z = (rel @ np.asarray(camera.direction))[f]  # (F, 3) depths
    tx = camera.tan_half_fov_x
    ty = tx / camera.aspect
    # Side planes through the origin, opened by one pixel beyond the outermost
    # pixel centres (at slope t (1 - 1/W)): every pixel ray lies inside all four.
    sx, sy = tx * (1.0 + 1.0 / W), ty * (1.0 + 1.0 / H)
    # A triangle with every vertex nearer than the near plane (or beyond the far
    # plane) lies wholly in that half-space, so no pixel ray sees it.
    outside = (
        np.all(z <= 0.0, axis=1)
        | np.all(z < camera.near_clip, axis=1)
        | np.all(z > camera.far_clip, axis=1)
        | np.all(xc > sx * z, axis=1)
        | np.all(-xc > sx * z, axis=1)
        | np.all(yc > sy * z, axis=1)
        | np.all(-yc > sy * z, axis=1)
    )
    near = np.any(z <= NEAR_PLANE_REL * r_face[:, None], axis=1) & ~outside

    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        px, _ = camera.project(v)
        cols, rows = px[f, 0], px[f, 1]  # (F, 3); meaningless where `near`
        # Pixel j's centre is at column j + 0.5; it is in the padded box
        # [cmin - 1, cmax + 1] iff ceil(cmin - 1.5) <= j <= floor(cmax + 0.5).
        j0 = np.ceil(np.min(cols, axis=1) - 1.5)
        j1 = np.floor(np.max(cols, axis=1) + 0.5)
        i0 = np.ceil(np.min(rows, axis=1) - 1.5)
        i1 = np.floor(np.max(rows, axis=1) + 0.5)
    j0, j1 = np.clip(j0, 0, W - 1), np.clip(j1, -1, W - 1)
    i0, i1 = np.clip(i0, 0, H - 1), np.clip(i1, -1, H - 1)
    front = ~outside & ~near
    keep = front & (j0 <= j1) & (i0 <= i1)
    tx0 = np.where(near, 0, np.where(keep, j0, 0) // tile).astype(np.int64)
    tx1 = np.where(near, n_tx - 1, np.where(keep, j1, 0) // tile).astype(np.int64)
    ty0 = np.where(near, 0, np.where(keep, i0, 0) // tile).astype(np.int64)
    ty1 = np.where(near, n_ty - 1, np.where(keep, i1, 0) // tile).astype(np.int64)
    nx = tx1 - tx0 + 1
    count = np.where(keep | near, nx * (ty1 - ty0 + 1), 0)

    total = int(count.sum())
    face_of_pair = np.repeat(np.arange(F, dtype=np.int64), count)
    start = np.cumsum(count) - count
    k = np.arange(total, dtype=np.int64) - np.repeat(start, count)
    nxp = np.repeat(nx, count)
    tile_of_pair = (np.repeat(ty0, count) + k // nxp) * n_tx + np.repeat(tx0, count) + k % nxp
    order = np.argsort(tile_of_pair, kind="stable")  # stable: faces stay ascending
    return tile_of_pair[order], face_of_pair[order], n_tx, n_ty


def _edge_values(d, rec):
    """``(e0, e1, e2, n . d)`` of directions ``d[k]`` and face records ``rec[k]`` (components first, broadcast).

    One expression for the kernel's hit test and for the barycentrics of the winner.
    """

    def dot(k):
        return d[0] * rec[k] + d[1] * rec[k + 1] + d[2] * rec[k + 2]

    return dot(0), dot(3), dot(6), dot(9)


@jax.jit
def _trace_items(d, t_clip, rec):
    """Nearest hit of each item's rays ``d (B, P, 3)`` among its triangles ``rec (B, S, 14)``.

    Only hits with ``t_clip[..., 0] <= t <= t_clip[..., 1]`` count (the camera's
    near/far clip of each ray, ``t_clip (B, P, 2)``).

    Returns the hit distance ``(B, P)`` (inf: none) and the position of the hit
    triangle in the item's list ``(B, P)`` int32 (-1: none); an exact tie goes
    to the first position.
    """
    S = rec.shape[1]
    # (B, S, P) blocks, pixels innermost: the reduction over the triangles then
    # runs across rows of vectors, which XLA vectorises (several times faster
    # than reducing over the minor axis; _xla.py, "the geometry stage's ray kernels").
    d_t = jnp.moveaxis(d, -1, 0)[:, :, None, :]  # (3, B, 1, P)
    rc = jnp.moveaxis(rec, -1, 0)[..., None]  # (14, B, S, 1)
    e0, e1, e2, nd = _edge_values(d_t, rc)
    inside = ((e0 >= 0) & (e1 >= 0) & (e2 >= 0)) | ((e0 <= 0) & (e1 <= 0) & (e2 <= 0))
    t = rc[12] / nd
    inf = jnp.asarray(jnp.inf, t.dtype)
    t_near = jnp.moveaxis(t_clip, -1, 0)[:, :, None, :]  # (2, B, 1, P)
    hit = inside & (e0 + e1 + e2 != 0) & (t > rc[13]) & (t < inf) & (t >= t_near[0]) & (t <= t_near[1])
    t = jnp.where(hit, t, inf)
    t_best = jnp.min(t, axis=1)
    pos = jnp.arange(S, dtype=jnp.int32)[None, :, None]
    k_best = jnp.min(jnp.where(t == t_best[:, None, :], pos, S), axis=1)
    return t_best, jnp.where(t_best < inf, k_best, -1)


def _zbuffer(d_tiles, clip_tiles, rec, tile_of_pair, face_of_pair, n_tiles, P, S, F, dtype):
    """Per-tile z-buffer ``(t_best, f_best)``, each ``(n_tiles + 1, P)``: the kernel over work items, merged.

    ``f_best`` is ``F`` (the dummy face) where no face is hit.
    """
    # Work items: each tile's list cut into pieces of S triangles (the last one
    # padded with the dummy face F), in (tile, position) order. One shape for
    # every item keeps to one compiled kernel per (tile, chunk, dtype).
    count = np.bincount(tile_of_pair, minlength=n_tiles)
    start = np.cumsum(count) - count
    rank = np.arange(tile_of_pair.size) - start[tile_of_pair]
    n_items = -(-count // S)
    item_start = np.cumsum(n_items) - n_items
    B = max(1, _PAIRS_PER_CALL // (P * S))
    n_rows = -(-int(n_items.sum()) // B) * B
    item_faces = np.full((n_rows, S), F, np.int64)
    item_faces[item_start[tile_of_pair] + rank // S, rank % S] = face_of_pair
    item_tile = np.full(n_rows, n_tiles, np.int64)
    item_tile[: n_items.sum()] = np.repeat(np.arange(n_tiles), n_items)

    # Per-tile z-buffer (t, face), merged item by item. Items of a tile are
    # consecutive and in ascending face order, so "smaller t, then smaller face"
    # keeps the tie rule across items.
    t_best = np.full((n_tiles + 1, P), np.inf, dtype)
    f_best = np.full((n_tiles + 1, P), F, np.int64)

    def merge(b, out):
        t_b, k_b = (np.asarray(x) for x in out)
        ids = item_faces[b : b + B]
        f_b = np.where(k_b >= 0, np.take_along_axis(ids, np.maximum(k_b, 0), axis=1), F)
        tiles = item_tile[b : b + B]
        first = np.flatnonzero(np.r_[True, tiles[1:] != tiles[:-1]])
        t_g = np.minimum.reduceat(t_b, first, axis=0)
        group = np.repeat(np.arange(first.size), np.diff(np.r_[first, tiles.size]))
        f_g = np.minimum.reduceat(np.where(t_b == t_g[group], f_b, F), first, axis=0)
        ut = tiles[first]
        t_old, f_old = t_best[ut], f_best[ut]
        better = (t_g < t_old) | ((t_g == t_old) & (f_g < f_old))
        t_best[ut] = np.where(better, t_g, t_old)
        f_best[ut] = np.where(better, f_g, f_old)

    pending = None
    for b in range(0, n_rows, B):
        tiles_b = item_tile[b : b + B]
        out = _trace_items(d_tiles[tiles_b], clip_tiles[tiles_b], rec[item_faces[b : b + B]])
        if pending is not None:  # merge the previous call while this one runs
            merge(*pending)
        pending = (b, out)
    if pending is not None:
        merge(*pending)
    return t_best, f_best


def rasterize(camera, vertices, faces, *, tile=16, chunk=32, dtype=None) -> Fragments:
    """First hit of every pixel-centre ray of ``camera`` on the triangle mesh.

    Exactly ray casting (two-sided, inclusive edges, ``t > t_min``, inside the
    camera's near/far clip, nearest hit, exact ties to the smaller face index;
    see the module docstring), evaluated tile by tile on the triangles whose
    screen box covers the tile.

    Arguments:
        camera: a ``Camera``; rays are ``camera.rays()``, each seeing
            ``camera.clip_range()``.
        vertices: ``(V, 3)`` finite world positions.
        faces: ``(F, 3)`` integer vertex indices (``F = 0``: nothing is hit).
        tile: tile edge in pixels. Results do not depend on it; smaller tiles
            test fewer pixel/triangle pairs but cost more bookkeeping.
        chunk: triangles per work item (a tile's list is cut into items of
            this length). Results do not depend on it. Each kernel call holds
            about ``_PAIRS_PER_CALL = 2**19`` (pixel, triangle) pairs, whatever the scene.
        dtype: compute dtype, float32 or float64; default JAX's default float
            (float64 under ``jax_enable_x64``, else float32).

    Returns:
        ``Fragments(face_id (H, W) int32, t (H, W), barycentric (H, W, 3))``.
    """
    dtype = _compute_dtype(dtype)
    if isinstance(tile, bool) or int(tile) != tile or tile < 1:
        raise ValueError(f"rasterize: tile must be a positive integer, got {tile}")
    if isinstance(chunk, bool) or int(chunk) != chunk or chunk < 1:
        raise ValueError(f"rasterize: chunk must be a positive integer, got {chunk}")
    tile, S = int(tile), int(chunk)
    v, f = validate_mesh(vertices, faces, "rasterize")
    W, H = camera.width, camera.height
    F = f.shape[0]
    if F == 0:
        return Fragments(
            jnp.full((H, W), -1, jnp.int32), jnp.full((H, W), jnp.inf, dtype), jnp.zeros((H, W, 3), dtype)
        )

    rec, r_face = _face_records(camera, v, f, dtype)
    tile_of_pair, face_of_pair, n_tx, n_ty = _bin(camera, v, f, r_face, tile)
    n_tiles, P = n_tx * n_ty, tile * tile

    # Pixel rays grouped by tile, (n_tiles + 1, P, 3); pixels beyond the film and
    # the extra padding tile have d = 0, which hits nothing (all e_k = 0).
    _, dirs = camera.rays(np.float64)
    padded = np.zeros((n_ty * tile, n_tx * tile, 3))
    padded[:H, :W] = dirs
    d_tiles = np.zeros((n_tiles + 1, P, 3), dtype)
    d_tiles[:n_tiles] = padded.reshape(n_ty, tile, n_tx, tile, 3).transpose(0, 2, 1, 3, 4).reshape(n_tiles, P, 3)
    # Each ray's clip interval [t_near, t_far], tiled alike; padding pixels get
    # an empty one (they hit nothing anyway).
    padded_clip = np.full((n_ty * tile, n_tx * tile, 2), (np.inf, -np.inf))
    padded_clip[:H, :W] = np.stack(camera.clip_range(dirs), axis=-1)
    clip_tiles = np.tile(np.array([np.inf, -np.inf], dtype), (n_tiles + 1, P, 1))
    clip_tiles[:n_tiles] = (
        padded_clip.reshape(n_ty, tile, n_tx, tile, 2).transpose(0, 2, 1, 3, 4).reshape(n_tiles, P, 2)
    )

    t_best, f_best = _zbuffer(d_tiles, clip_tiles, rec, tile_of_pair, face_of_pair, n_tiles, P, S, F, dtype)

    def untile(a):
        a = a[:n_tiles].reshape((n_ty, n_tx, tile, tile) + a.shape[2:])
        return a.swapaxes(1, 2).reshape((n_ty * tile, n_tx * tile) + a.shape[4:])[:H, :W]

    t_img, f_img = untile(t_best), untile(f_best)
    hit = f_img < F
    face_id = np.where(hit, f_img, -1).astype(np.int32)
    # Barycentrics of the winning face, from the same edge values as the hit
    # test: on a hit the e_k share one sign, so |e_k| / sum |e| = e_k / (e0 + e1 + e2).
    e = np.abs(np.stack(_edge_values(dirs[hit].astype(dtype).T, rec[f_img[hit]].T)[:3], axis=1))
    w_img = np.zeros((H, W, 3), dtype)
    w_img[hit] = e / np.sum(e, axis=1, keepdims=True)
    return Fragments(jnp.asarray(face_id), jnp.asarray(t_img), jnp.asarray(w_img))
