"""Radiosity patches: every scene triangle split uniformly into ``m x m`` sub-triangles.

Radiosity solves for one radiosity per patch, so the patches are its accuracy
knob (DESIGN.md: every approximation has one): ``make_patches(scene, size=...)`` or ``count=...`` picks, per
shape, a subdivision level ``m`` and splits each of the shape's triangles on
the barycentric grid ``{(a, b) / m : a, b >= 0, a + b <= m}`` into ``m^2``
similar sub-triangles (``m (m + 1) / 2`` "upward" ones, with the parent's
orientation, and ``m (m - 1) / 2`` "downward" ones, also counter-clockwise).
The split is uniform per shape for two reasons:

- two triangles of one shape that share an edge get the same ``m``, so their
  grid points on that edge coincide: the patches are conforming (no T-joints),
  which the vertex welding and the interpolated display need;
- the map "pixel (shape, face, barycentrics) -> patch and barycentrics inside
  it" is analytic (``locate``): with ``u = m b_1``, ``v = m b_2`` the patch is
  the grid cell ``(floor u, floor v)``, upward if ``frac u + frac v < 1``.

Patch corners are stored as indices into ``vertices``, welded per shape and
smooth side (vertices at the same position within one shape are one vertex,
unless they lie on a crease sharper than ``CREASE_ANGLE``, such as a cube's
edge: then one per side; shapes are never welded together), so vertex
radiosities can be interpolated across patches, Gouraud-style: ``vertex_average`` gives them (area-weighted means of
the adjacent patches' values), and a pixel's value is then
``sum_k sub_bary_k * vertex_values[vertex_index[patch, k]]``.

Neighbours: scene/mesh.py (``Mesh``: vertices, counter-clockwise faces),
scene/_scene.py (``Scene.shapes``), _form_factors.py and _hemicube.py (what is
computed between patches), _solve.py (the radiosity system over them).
"""

from __future__ import annotations

import dataclasses
import math
import numbers
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .._validate import positive_int
from ..scene import Mesh, Scene, Shape

__all__ = [
    "Patches",
    "make_patches",
    "locate",
    "vertex_average",
    "DEFAULT_COUNT",
    "DEGENERATE_AREA_REL",
    "WELD_REL",
]

#: ``make_patches`` with neither ``size`` nor ``count`` aims at this many patches.
DEFAULT_COUNT = 1000

#: A face whose area is at most ``DEGENERATE_AREA_REL * (longest edge)^2`` is
#: degenerate (a zero-area face, or one flat to within rounding: a sliver whose
#: height is 2e-12 of its length has no meaningful normal) and is dropped, with
#: a warning naming its shape.
DEGENERATE_AREA_REL = 1e-12

#: Vertices of one shape closer than ``WELD_REL * (1 + max |coordinate|)`` (per
#: coordinate, after rounding to that grid) are welded into one. 1e-9 is ~1e7
#: float64 ulps at unit scale: it merges copies of one point computed by
#: different transforms (a Mitsuba cube has three copies of each corner) and
#: nothing that is meant to be apart.
WELD_REL = 1e-9


@dataclasses.dataclass(frozen=True, eq=False)
class Patches:
    """The scene's surfaces as ``N`` triangular patches (read-only float64 numpy arrays).

    Patches are ordered by shape, then by source face, then by sub-triangle
    (the ``m (m + 1) / 2`` upward cells row by row, then the downward ones; see
    ``locate``).

    Attributes:
        vertices: (V, 3) welded patch corners (per shape: shapes never share a vertex).
        vertex_index: (N, 3) int64 corners of each patch in ``vertices``,
            counter-clockwise seen from the side ``normals`` points to.
        corners: (N, 3, 3) ``vertices[vertex_index]``.
        centroids: (N, 3); normals: (N, 3) unit, the source face's normal
            ``normalize((v1 - v0) x (v2 - v0))``; areas: (N,).
        shape: (N,) int64 index of the patch's shape in the scene;
            face: (N,) int64 index of its source face in that shape's mesh.
        m: (S,) int64 subdivision level of each shape (``m^2`` patches per kept face).
        face_offsets: (S + 1,) int64: the faces of shape ``s`` are
            ``face_offsets[s]:face_offsets[s + 1]`` of all shapes' faces
            concatenated (as in ``SceneGeometry`` / ``GBuffer.face_id``).
        first_patch: (face_offsets[-1],) int64 index of the first patch of each
            (concatenated) face, -1 for a dropped (degenerate) face.
        shape_names: the shapes' names (``""`` where unnamed).
    """

    vertices: np.ndarray
    vertex_index: np.ndarray
    corners: np.ndarray
    centroids: np.ndarray
    normals: np.ndarray
    areas: np.ndarray
    shape: np.ndarray
    face: np.ndarray
    m: np.ndarray
    face_offsets: np.ndarray
    first_patch: np.ndarray
    shape_names: tuple

    @property
    def count(self) -> int:
        """The number of patches ``N``."""
        return int(self.areas.shape[0])

    def __len__(self) -> int:
        return self.count

    @property
    def diameters(self) -> np.ndarray:
        """(N,) longest edge of each patch."""
        c = self.corners
        return np.max(np.linalg.norm(c - np.roll(c, -1, axis=1), axis=2), axis=1)

    def mesh(self):
        """``(vertices (V, 3), faces (N, 3))``: the patches as one triangle mesh (face k = patch k)."""
        return self.vertices, self.vertex_index


def _frozen(a):
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


# ----------------------------------------------------------------------------------
# The barycentric grid of one face
# ----------------------------------------------------------------------------------


def _grid_offset(b, m):
    """Index of grid point ``(0, b)`` in the row-major (over ``b``) list of ``(a, b)``, ``a + b <= m``."""
    return b * (m + 1) - (b * (b - 1)) // 2


def _cells(m):
    """(m^2, 3) int grid-point indices of the sub-triangles (upward, then downward), and (m^2, 3, 2) their (a, b)."""
    up = [((i, j), (i + 1, j), (i, j + 1)) for j in range(m) for i in range(m - j)]
    down = [((i + 1, j + 1), (i, j + 1), (i + 1, j)) for j in range(m - 1) for i in range(m - 1 - j)]
    ab = np.array(up + down, dtype=np.int64).reshape(m * m, 3, 2)
    return _grid_offset(ab[..., 1], m) + ab[..., 0], ab


def _up_index(i, j, m):
    """Patch index (within its face) of the upward cell ``(i, j)``, ``i + j <= m - 1``."""
    return j * m - (j * (j - 1)) // 2 + i


def _down_index(i, j, m):
    """Patch index (within its face) of the downward cell ``(i, j)``, ``i + j <= m - 2``."""
    return m * (m + 1) // 2 + j * (m - 1) - (j * (j - 1)) // 2 + i


def _weld(points):
    """(n,) int ids: points equal after rounding to the ``WELD_REL`` grid get one id."""
    if points.shape[0] == 0:
        return np.zeros(0, dtype=np.int64)
    step = WELD_REL * (1.0 + float(np.abs(points).max()))
    keys = np.round(points / step).astype(np.int64)
    _, ids = np.unique(keys, axis=0, return_inverse=True)
    return ids.reshape(-1)


#: Faces of one shape whose normals differ by more than this (degrees) across a shared edge
#: are on two sides of a crease: their patches do not share vertices (``_smoothing_groups``).
CREASE_ANGLE = 30.0


def _smoothing_groups(fw, corners):
    """(F,) group label per face: faces joined across shared edges where the surface bends < ``CREASE_ANGLE``.

    Args:
        fw: (F, 3) welded corner ids; corners: (F, 3, 3) positions.
    """
    # scipy.sparse on first use: only the welding needs its graph routines, and importing
    # it would add to every ``import diffshade`` (the cold start)
    from scipy.sparse import coo_matrix  # noqa: PLC0415
    from scipy.sparse.csgraph import connected_components  # noqa: PLC0415

    F = fw.shape[0]
    n = np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), np.finfo(np.float64).tiny)
    edges = np.sort(np.concatenate([fw[:, [0, 1]], fw[:, [1, 2]], fw[:, [2, 0]]]), axis=1)
    face = np.tile(np.arange(F), 3)
    order = np.lexsort((edges[:, 1], edges[:, 0]))
    edges, face = edges[order], face[order]
    same = np.all(edges[1:] == edges[:-1], axis=1)
    i, j = face[:-1][same], face[1:][same]
    smooth = np.einsum("pc,pc->p", n[i], n[j]) >= np.cos(np.deg2rad(CREASE_ANGLE))
    graph = coo_matrix((np.ones(int(smooth.sum())), (i[smooth], j[smooth])), shape=(F, F))
    return connected_components(graph, directed=False)[1].astype(np.int64)


def _shape_patches(vertices, faces, m):
    """Subdivide one shape's (kept) faces; returns ``(vertices (V, 3), vertex_index (F m^2, 3))``.

    Grid points are keyed topologically, so shared ones get one id and exactly
    one position: a corner by its welded vertex, a point on an edge by the
    edge's welded end points (smaller id first) and its step from the first,
    an interior point by (face, a, b). Positions are computed from that key
    (edge points from the smaller-id end), so both faces of an edge agree bit
    for bit.
    """
    F = faces.shape[0]
    wid = _weld(vertices)
    fw = wid[faces]  # (F, 3) welded corner ids
    # A vertex on a crease (a cube's edge) is one vertex per smooth side, so interpolated
    # radiosity does not bleed from one face of the crease onto the other.
    group = _smoothing_groups(fw, vertices[faces])
    pair = np.stack([fw, np.broadcast_to(group[:, None], fw.shape)], axis=-1).reshape(-1, 2)
    _, fw = np.unique(pair, axis=0, return_inverse=True)
    fw = fw.reshape(F, 3)
    n_w = int(fw.max()) + 1 if fw.size else 0
    pos_w = np.zeros((n_w, 3))
    pos_w[fw.reshape(-1)] = vertices[faces].reshape(-1, 3)  # any copy: they agree to the weld tolerance
    a, b = (np.array(v, dtype=np.int64) for v in zip(*[(aa, bb) for bb in range(m + 1) for aa in range(m + 1 - bb)]))
    G = a.size
    w0, w1, w2 = (np.repeat(fw[:, k : k + 1], G, axis=1) for k in range(3))
    A, B = np.broadcast_to(a, (F, G)), np.broadcast_to(b, (F, G))
    fid = np.broadcast_to(np.arange(F)[:, None], (F, G))
    # key: (kind, k1, k2, k3); kind 0 corner, 1 edge, 2 interior
    kind = np.full((F, G), 2, dtype=np.int64)
    k1, k2, k3 = fid.copy(), A.copy(), B.copy()

    def set_key(mask, kd, p, q, r):
        kind[mask], k1[mask], k2[mask], k3[mask] = kd, p[mask], q[mask], r[mask]

    def edge(mask, lo_end, hi_end, step_from_lo):
        first = np.minimum(lo_end, hi_end)
        second = np.maximum(lo_end, hi_end)
        step = np.where(lo_end <= hi_end, step_from_lo, m - step_from_lo)
        set_key(mask, 1, first, second, step)

    # edges (v0 -> v1: b = 0), (v0 -> v2: a = 0), (v1 -> v2: a + b = m), then corners
    edge((B == 0) & (A > 0) & (A < m), w0, w1, A)
    edge((A == 0) & (B > 0) & (B < m), w0, w2, B)
    edge((A + B == m) & (A > 0) & (B > 0), w1, w2, B)
    zero = np.zeros_like(A)
    set_key((A == 0) & (B == 0), 0, w0, zero, zero)
    set_key((A == m) & (B == 0), 0, w1, zero, zero)
    set_key((A == 0) & (B == m), 0, w2, zero, zero)
    keys = np.stack([kind, k1, k2, k3], axis=-1).reshape(-1, 4)
    uniq, first, ids = np.unique(keys, axis=0, return_index=True, return_inverse=True)
    ids = ids.reshape(F, G)

    # one position per unique key
    kd, p, q, r = uniq.T
    pos = np.zeros((uniq.shape[0], 3))
    c = kd == 0
    pos[c] = pos_w[p[c]]
    e = kd == 1
    t = (r[e] / m)[:, None]
    pos[e] = pos_w[p[e]] + t * (pos_w[q[e]] - pos_w[p[e]])
    i = kd == 2
    face_of = p[i]
    wa, wb = (q[i] / m)[:, None], (r[i] / m)[:, None]
    v0, v1, v2 = (pos_w[fw[face_of, k]] for k in range(3))
    pos[i] = v0 + wa * (v1 - v0) + wb * (v2 - v0)

    cell_grid, _ = _cells(m)  # (m^2, 3) local grid indices
    vertex_index = ids[:, cell_grid].reshape(F * m * m, 3)
    return pos, vertex_index, pos_w[fw]


# ----------------------------------------------------------------------------------
# make_patches
# ----------------------------------------------------------------------------------


def _shape_list(scene):
    """``[(name, mesh)]`` from a ``Scene``, or a sequence of ``Shape``s or ``Mesh``es."""
    if isinstance(scene, Scene):
        items = scene.shapes
    elif isinstance(scene, (list, tuple)):
        items = scene
    else:
        raise TypeError(f"make_patches: expected a Scene or a sequence of Shape/Mesh objects, got {type(scene).__name__}")
    out = []
    for k, item in enumerate(items):
        if isinstance(item, Shape):
            mesh, name = item.mesh, item.name
        elif isinstance(item, Mesh):
            mesh, name = item, ""
        else:
            raise TypeError(f"make_patches: shape {k} is a {type(item).__name__}, not a Shape or Mesh")
        if not isinstance(mesh, Mesh):
            raise TypeError(f"make_patches: shape {k} ({name!r}) has a {type(mesh).__name__} mesh, not a diffshade Mesh")
        out.append((name, mesh))
    if not out:
        raise ValueError("make_patches: the scene has no shapes")
    return out


def _positive_size(value):
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        raise TypeError(f"make_patches: size must be a positive number, got {value!r}")
    if not (math.isfinite(float(value)) and float(value) > 0):
        raise ValueError(f"make_patches: size must be positive and finite, got {value!r}")
    return float(value)


def _levels(lengths, size):
    """Per-shape subdivision level ``m = max(1, round(length / size))``."""
    return np.maximum(1, np.round(lengths / size)).astype(np.int64)


def _size_for_count(lengths, n_faces, count):
    """The patch size whose total ``sum n_faces m^2`` is closest to ``count`` (bisection on log size)."""
    total = lambda s: int(np.sum(n_faces * _levels(lengths, s) ** 2))  # noqa: E731
    hi = 4.0 * float(lengths.max())  # every m = 1: the fewest patches there can be
    if total(hi) >= count:
        return hi
    lo = float(lengths.min()) / (math.sqrt(count) + 1.0)  # every m >= sqrt(count): total >= count
    for _ in range(200):  # total is a step function of size; bisect to its jump at count
        mid = math.sqrt(lo * hi)
        if total(mid) >= count:
            lo = mid
        else:
            hi = mid
        if hi / lo < 1.0 + 1e-12:
            break
    return lo if total(lo) - count <= count - total(hi) else hi


def _usable_faces(shapes):
    """Per shape: the mask of its non-degenerate faces, its patch length scale ``sqrt(2 mean area)``, their count.

    Degenerate faces (area at most ``DEGENERATE_AREA_REL * longest edge^2``) are
    dropped with a warning naming the shape. Returns ``(kept, lengths (S,), n_faces (S,))``.
    """
    kept, lengths, n_faces = [], [], []
    for k, (name, mesh) in enumerate(shapes):
        v = np.asarray(mesh.vertices, dtype=np.float64)
        f = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        longest = np.max(np.linalg.norm(tri - np.roll(tri, -1, axis=1), axis=2), axis=1) if f.size else np.zeros(0)
        good = area > DEGENERATE_AREA_REL * longest**2
        if not good.all():
            bad = np.flatnonzero(~good)
            warnings.warn(
                f"make_patches: shape {k} ({name!r}): dropped {bad.size} degenerate (zero-area) face(s) "
                f"of {f.shape[0]}, e.g. faces {bad[:10].tolist()}",
                stacklevel=3,
            )
        kept.append(good)
        n_faces.append(int(good.sum()))
        lengths.append(math.sqrt(2.0 * float(area[good].mean())) if good.any() else 0.0)
    return kept, np.array(lengths), np.array(n_faces)


def make_patches(scene, *, size=None, count=None, check=None) -> Patches:
    """Split every triangle of every shape into ``m x m`` sub-triangles: the radiosity patches.

    Each shape ``s`` gets one level ``m_s = max(1, round(l_s / size))``, with
    ``l_s = sqrt(2 * mean face area)`` (the leg of a right isosceles triangle of
    that area, so patches of a Mitsuba ``rectangle`` of side ``2`` have legs
    ``2 / m_s ~ size``). With ``count`` instead, one global ``size`` is found
    (bisection) whose total ``sum_s F_s m_s^2`` is closest to ``count``; the
    total cannot go below one patch per face. Give at most one of the two;
    with neither, ``count = DEFAULT_COUNT``.

    Degenerate faces (area at most ``DEGENERATE_AREA_REL * longest edge^2``) are
    dropped with a warning naming the shape.

    Args:
        scene: a ``Scene`` (its ``shapes``), or a sequence of ``Shape`` or ``Mesh``.
        size: target patch edge length (scene units), > 0.
        count: target total number of patches, a positive integer.
        check: optional ``callable(N)``, called with the number of patches
            before any is built (``radiosity.prepare`` refuses there an ``N x N``
            form-factor matrix that cannot fit in memory).

    Returns:
        ``Patches``.
    """
    if size is not None and count is not None:
        raise ValueError(f"make_patches: give size or count, not both (got size={size!r}, count={count!r})")
    size = _positive_size(size)
    count = None if count is None else positive_int(count, "count", where="make_patches")
    if size is None and count is None:
        count = DEFAULT_COUNT
    shapes = _shape_list(scene)
    kept, lengths, n_faces = _usable_faces(shapes)
    if n_faces.sum() == 0:

        raise ValueError("make_patches: every face of every shape is degenerate; there is nothing to patch")
    live = n_faces > 0
    if count is not None:
        size = _size_for_count(lengths[live], n_faces[live], count)
        if int(n_faces.sum()) > count:
            warnings.warn(
                f"make_patches: count={count} is below the number of faces ({int(n_faces.sum())}); "
                "using one patch per face",
                stacklevel=2,
            )
    m_all = np.where(live, _levels(np.where(live, lengths, 1.0), size), 1)
    if check is not None:
        check(int(np.sum(n_faces * m_all.astype(np.int64) ** 2)))

    parts = {key: [] for key in ("vertices", "vertex_index", "normals", "shape", "face")}
    first_patch, face_offsets = [], [0]
    n_vertices, n_patches = 0, 0
    for k, ((name, mesh), good) in enumerate(zip(shapes, kept)):
        f_all = np.asarray(mesh.faces, dtype=np.int64).reshape(-1, 3)
        face_offsets.append(face_offsets[-1] + f_all.shape[0])
        m = int(m_all[k])
        fp = np.full(f_all.shape[0], -1, dtype=np.int64)
        fp[good] = n_patches + m * m * np.arange(int(good.sum()))
        first_patch.append(fp)
        if not good.any():
            continue
        pos, vidx, face_corners = _shape_patches(np.asarray(mesh.vertices, dtype=np.float64), f_all[good], m)
        n = np.cross(face_corners[:, 1] - face_corners[:, 0], face_corners[:, 2] - face_corners[:, 0])
        n /= np.linalg.norm(n, axis=1, keepdims=True)  # kept faces have area > 0
        parts["vertices"].append(pos)
        parts["vertex_index"].append(vidx + n_vertices)
        parts["normals"].append(np.repeat(n, m * m, axis=0))
        parts["shape"].append(np.full(vidx.shape[0], k, dtype=np.int64))
        parts["face"].append(np.repeat(np.flatnonzero(good), m * m))
        n_vertices += pos.shape[0]
        n_patches += vidx.shape[0]

    vertices = np.concatenate(parts["vertices"])
    vertex_index = np.concatenate(parts["vertex_index"])
    corners = vertices[vertex_index]
    areas = 0.5 * np.linalg.norm(np.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0]), axis=1)
    return Patches(
        vertices=_frozen(vertices),
        vertex_index=_frozen(vertex_index),
        corners=_frozen(corners),
        centroids=_frozen(corners.mean(axis=1)),
        normals=_frozen(np.concatenate(parts["normals"])),
        areas=_frozen(areas),
        shape=_frozen(np.concatenate(parts["shape"])),
        face=_frozen(np.concatenate(parts["face"])),
        m=_frozen(m_all),
        face_offsets=_frozen(np.array(face_offsets, dtype=np.int64)),
        first_patch=_frozen(np.concatenate(first_patch)),
        shape_names=tuple(name for name, _ in shapes),
    )


# ----------------------------------------------------------------------------------
# Lookups
# ----------------------------------------------------------------------------------


def _is_jax(*xs):
    return any(isinstance(x, jax.Array) for x in xs)


def locate(patches: Patches, shape_index, face_index, bary):
    """The patch containing a surface point, and the point's barycentrics in that patch.

    For a point with barycentrics ``(b0, b1, b2)`` in face ``face_index`` of
    shape ``shape_index`` (level ``m``): ``u = m b1``, ``v = m b2``, cell
    ``(i, j) = (floor u, floor v)``, ``(s, t) = (u - i, v - j)``; the point is in
    the upward sub-triangle ``(i, j)`` when ``s + t < 1`` (its barycentrics
    ``(1 - s - t, s, t)``) and otherwise in the downward one (barycentrics
    ``(s + t - 1, 1 - s, 1 - t)``), in the corner order of ``vertex_index``.
    Points on a boundary between patches go to one of them (either is exact);
    cells are clamped into the grid so that rounding at the face's edges
    cannot leave it.

    Vectorised: numpy arrays in, numpy out; jax arrays in, jax out (jit-able).

    Args:
        patches: from ``make_patches``.
        shape_index: (...) int shape indices, or ``None``: then ``face_index``
            indexes all shapes' faces concatenated (``GBuffer.face_id``).
        face_index: (...) int face indices; negative (a pixel that hits
            nothing) gives patch -1 and barycentrics 0.
        bary: (..., 3) barycentric weights of the face's vertices 0, 1, 2.

    Returns:
        ``(patch_index (...) int, sub_bary (..., 3))``.
    """
    xp = jnp if _is_jax(shape_index, face_index, bary) else np
    face_index = xp.asarray(face_index)
    bary = xp.asarray(bary)
    if bary.shape[-1:] != (3,):
        raise ValueError(f"locate: bary must have a trailing axis of 3, got shape {bary.shape}")
    offsets = patches.face_offsets
    n_shapes = offsets.shape[0] - 1
    if shape_index is None:
        flat = face_index
        if xp is np and flat.size and int(flat.max()) >= offsets[-1]:
            raise ValueError(f"locate: face index {int(flat.max())} is out of range (the shapes have {int(offsets[-1])} faces)")
        shape_of = xp.clip(xp.searchsorted(xp.asarray(offsets), flat, side="right") - 1, 0, n_shapes - 1)
    else:
        shape_of = xp.asarray(shape_index)
        if xp is np:
            if shape_of.size and (int(shape_of.min()) < 0 or int(shape_of.max()) >= n_shapes):
                raise ValueError(f"locate: shape index out of range [0, {n_shapes}): got {shape_of.min()}..{shape_of.max()}")
            counts = np.diff(offsets)[shape_of]
            if face_index.size and np.any(face_index >= counts):
                bad = int(np.flatnonzero(np.broadcast_to(face_index >= counts, face_index.shape))[0])
                raise ValueError(
                    f"locate: face index {int(face_index.reshape(-1)[bad])} is out of range for shape "
                    f"{int(np.broadcast_to(shape_of, face_index.shape).reshape(-1)[bad])}"
                )
        flat = xp.where(face_index >= 0, xp.asarray(offsets)[shape_of] + face_index, -1)
    miss = flat < 0
    base = xp.asarray(patches.first_patch)[xp.where(miss, 0, flat)]
    m = xp.asarray(patches.m)[shape_of]
    mf = m.astype(bary.dtype)
    u, v = mf * bary[..., 1], mf * bary[..., 2]
    i = xp.clip(xp.floor(u), 0, mf - 1).astype(m.dtype)
    j = xp.clip(xp.floor(v), 0, mf - 1 - i).astype(m.dtype)
    s, t = u - i, v - j
    down = (s + t > 1.0) & (i + j <= m - 2)
    sub = xp.where(down, _down_index(i, j, m), _up_index(i, j, m))
    bary_up = xp.stack([1.0 - s - t, s, t], axis=-1)
    bary_down = xp.stack([s + t - 1.0, 1.0 - s, 1.0 - t], axis=-1)
    sub_bary = xp.where(down[..., None], bary_down, bary_up)
    gone = miss | (base < 0)
    patch = xp.where(gone, -1, base + sub)
    return patch, xp.where(gone[..., None], 0.0, sub_bary)


def vertex_average(patches: Patches, values):
    """Per-vertex values: the area-weighted mean of the adjacent patches' values.

    ``out[v] = sum_{p ∋ v} A_p values[p] / sum_{p ∋ v} A_p``: the vertex
    radiosities that "with interpolation" displays (Gouraud across patches).
    Linear in ``values``; with a jax array it is differentiable (a segment sum).

    Args:
        patches: from ``make_patches``.
        values: (N, ...) one value (or vector) per patch, numpy or jax.

    Returns:
        (V, ...) of the same kind.
    """
    N, V = patches.count, patches.vertices.shape[0]
    if np.shape(values)[:1] != (N,):
        raise ValueError(f"vertex_average: values must have a leading axis of {N} patches, got shape {np.shape(values)}")
    idx = patches.vertex_index.reshape(-1)
    w = np.repeat(patches.areas, 3)
    w_sum = np.bincount(idx, weights=w, minlength=V)  # > 0: every vertex is some patch's corner
    if _is_jax(values):
        vals = jnp.asarray(values)
        per = jnp.repeat(vals, 3, axis=0) * jnp.asarray(w).reshape((-1,) + (1,) * (vals.ndim - 1))
        total = jax.ops.segment_sum(per, jnp.asarray(idx), num_segments=V)
        return total / jnp.asarray(w_sum).reshape((-1,) + (1,) * (vals.ndim - 1))
    vals = np.asarray(values)
    per = np.repeat(vals, 3, axis=0) * w.reshape((-1,) + (1,) * (vals.ndim - 1))
    total = np.zeros((V,) + vals.shape[1:], dtype=np.result_type(vals.dtype, np.float64))
    np.add.at(total, idx, per)
    return total / w_sum.reshape((-1,) + (1,) * (vals.ndim - 1))
