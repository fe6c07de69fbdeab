"""Triangle meshes for the geometry stage: shapes, vertex normals and ``to_world`` matrices.

A :class:`Mesh` is what every back-end of the geometry stage consumes (the JAX
rasterizer and ray caster, the Mitsuba bridge, radiosity patches). Conventions are
Mitsuba's, so that a mesh built here and the same shape loaded by Mitsuba agree:

- faces are counter-clockwise seen from outside: the face normal
  ``normalize(cross(v1 - v0, v2 - v0))`` points outward;
- ``rectangle`` is the square ``[-1, 1]^2`` in the plane z = 0 with normal +z, and
  ``box`` is the cube ``[-1, 1]^3`` (Mitsuba's ``cube``), each then mapped by a
  4x4 ``to_world``;
- spheres use z as the polar axis (Mitsuba's sphere parametrisation).

Vertex normals (the shading normals that Gouraud and Phong shading interpolate) are
computed by :func:`vertex_normals` with one of three classic rules: ``"mean"``
(Gouraud's average of the unit normals of the adjacent faces), ``"area"`` (area
weighted) and ``"angle"`` (weighted by the interior angle at the vertex). They are
written in ``jax.numpy`` on the gradient-safe helpers of :mod:`diffshade._numerics`,
so they are differentiable with respect to the vertex positions and stay finite, in
value and gradient, at zero-area triangles, repeated vertices and isolated vertices
(which get the zero normal, i.e. only ambient light).

Meshes themselves are plain float64 numpy data: the geometry stage is run once and
never differentiated. :class:`Mesh` always computes its normals in float64, whether
or not JAX's x64 mode is on (it enables x64 locally for that one computation).

Neighbours: ``camera.py`` makes the rays, ``visibility/`` intersects them with
these meshes, ``shading/algorithms.py`` interpolates the normals, ``mitsuba/``
converts Mitsuba shapes to and from meshes, ``diffshade/_validate.py`` checks
the arrays.
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import safe_acos, safe_norm, safe_normalize
from .._validate import check_face_range, check_mesh_shapes, face_index_array, positive_int, validate_mesh
from .camera import look_at as _look_at_frame

__all__ = [
    "Mesh",
    "WEIGHTINGS",
    "face_normals",
    "vertex_normals",
    "concatenate",
    "uv_sphere",
    "icosphere",
    "geodesic_sphere",
    "rectangle",
    "box",
    "translate",
    "scale",
    "rotate",
    "look_at_matrix",
    "normalize_rows",
]

#: The vertex-normal rules understood by :func:`vertex_normals`.
WEIGHTINGS = ("mean", "area", "angle")


# ----------------------------------------------------------------------------------
# Validation helpers (the mesh checks themselves live in diffshade/_validate.py)
# ----------------------------------------------------------------------------------


def _affine(matrix, where):
    """A validated 4x4 affine matrix (float64); accepts a Mitsuba transform's ``.matrix``."""
    m = np.asarray(getattr(matrix, "matrix", matrix), dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"{where}: expected a 4x4 matrix, got shape {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{where}: the matrix contains non-finite values")
    if not np.allclose(m[3], (0.0, 0.0, 0.0, 1.0), rtol=0.0, atol=1e-12):
        raise ValueError(f"{where}: the matrix is not affine (last row {m[3].tolist()} != [0, 0, 0, 1])")
    det = float(np.linalg.det(m[:3, :3]))
    scale = float(np.max(np.abs(m[:3, :3])))
    if scale == 0.0 or abs(det) <= 1e-12 * scale**3:
        raise ValueError(f"{where}: the matrix is singular (det = {det:.3g}); normals would be undefined")
    return m


def normalize_rows(v):
    """Row-wise ``v / |v|`` in numpy, the zero vector where ``|v| = 0``."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.divide(v, n, out=np.zeros_like(v), where=n > 0)


def _float_vertices(x):
    """``x`` with a floating dtype (its own, or JAX's default float); numpy stays numpy."""
    if not isinstance(x, jax.Array):
        x = np.asarray(x)
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


# ----------------------------------------------------------------------------------
# Normals (differentiable, jax.numpy)
# ----------------------------------------------------------------------------------


def _prepare(vertices, faces, where):
    """Validated ``(vertices, faces)``: float vertices and int32 faces, numpy where given numpy."""
    v = _float_vertices(vertices)
    if isinstance(faces, jax.core.Tracer):
        f = faces.astype(jnp.int32)
        check_mesh_shapes(v, f, where)
    else:
        f = face_index_array(faces, where)
        check_mesh_shapes(v, f, where)
        check_face_range(f, v.shape[0], where)
        f = f.astype(np.int32)
    return v, f


def _bucket(n):
    """The padded size for ``n`` rows: a power of two, at least 64."""
    return max(64, 1 << max(0, n - 1).bit_length())


def _padded(v, f):
    """Pad ``(v, f)`` to bucketed sizes, so that meshes of similar size share one compilation.

    Padding vertices are zeros and padding faces are ``(0, 0, 0)``: a face with a
    repeated vertex has an exactly zero cross product, so it adds an exact zero to
    every sum below (vertex 0's normal is unchanged, bit for bit). Numpy input is
    padded in numpy (no per-size compilation of the padding itself).
    """
    xp = np if isinstance(v, np.ndarray) and isinstance(f, np.ndarray) else jnp
    nv, nf = v.shape[0], f.shape[0]
    v = xp.concatenate([v, xp.zeros((_bucket(nv) - nv, 3), v.dtype)])
    f = xp.concatenate([f, xp.zeros((_bucket(nf) - nf, 3), f.dtype)])
    return v, f


def _cross_products(corners):
    """``cross(v1 - v0, v2 - v0)`` per face: twice the area times the unit normal."""
    return jnp.cross(corners[:, 1] - corners[:, 0], corners[:, 2] - corners[:, 0])


def face_normals(vertices, faces):
    """Unit outward face normals and face areas.

    ``n = c / |c|`` and ``A = |c| / 2`` with ``c = (v1 - v0) x (v2 - v0)``; a
    zero-area face (collinear or repeated vertices) has ``n = 0`` and ``A = 0``, with
    finite gradients.

    Arguments:
        vertices: ``(V, 3)`` positions (numpy or JAX).
        faces: ``(F, 3)`` integer vertex indices, counter-clockwise seen from outside.

    Returns:
        ``(normals (F, 3), areas (F,))`` as JAX arrays in the float dtype of
        ``vertices``.
    """
    v, f = _prepare(vertices, faces, "face_normals")
    normals, areas = _face_normals(*_padded(v, f))
    return normals[: f.shape[0]], areas[: f.shape[0]]


@jax.jit
def _face_normals(v, f):
    c = _cross_products(v[f])
    return safe_normalize(c), 0.5 * safe_norm(c)


def _corner_angles(corners):
    """Interior angle of each face at each of its three corners, ``(F, 3)``.

    ``corners`` is ``(F, 3, 3)`` (face, corner, xyz). The angle at corner k is the
    ``acos`` of the cosine between the unit edge vectors to corners k + 1 and k + 2;
    a zero-length edge gives a zero edge vector, cosine 0 and a finite (irrelevant)
    angle, since such a face has a zero normal anyway.
    """
    e1 = safe_normalize(jnp.roll(corners, -1, axis=1) - corners)
    e2 = safe_normalize(jnp.roll(corners, -2, axis=1) - corners)
    return safe_acos(jnp.sum(e1 * e2, axis=-1))


def vertex_normals(vertices, faces, weighting="mean"):
    """Per-vertex shading normals by one of the classic averaging rules.

    With ``n_f`` the unit normal of face f, ``A_f`` its area and ``alpha_fv`` its
    interior angle at vertex v, the normal of v is the normalised sum over the faces
    adjacent to v of

    - ``"mean"``: ``n_f`` (Gouraud's rule; every face counts equally),
    - ``"area"``: ``2 A_f n_f = (v1 - v0) x (v2 - v0)`` (large faces count more),
    - ``"angle"``: ``alpha_fv n_f`` (Thürmer and Wüthrich; independent of how the
      faces around v are triangulated).

    All three agree where the faces around a vertex are congruent. Zero-area faces
    contribute nothing; a vertex with no (non-degenerate) faces, or whose
    contributions cancel, gets the zero normal. Values and gradients with respect to
    ``vertices`` are finite everywhere (normalisation, norms and ``acos`` go through
    :mod:`diffshade._numerics`). ``acos`` loses accuracy for angles within ~1e-8 of 0
    or pi (float64); the resulting normals are unaffected at that level.

    Arguments:
        vertices: ``(V, 3)`` positions (numpy or JAX; integers are promoted to JAX's
            default float).
        faces: ``(F, 3)`` integer vertex indices, counter-clockwise seen from outside.
            Index ranges are checked when ``faces`` is concrete.
        weighting: ``"mean"``, ``"area"`` or ``"angle"``.

    Returns:
        ``(V, 3)`` unit (or zero) normals, a JAX array in the float dtype of
        ``vertices`` (numpy float64 input gives float64 only when JAX's x64 mode is
        on; otherwise JAX computes in float32).
    """
    if weighting not in WEIGHTINGS:
        raise ValueError(f"vertex_normals: unknown weighting {weighting!r}; expected one of {WEIGHTINGS}")
    v, f = _prepare(vertices, faces, "vertex_normals")
    return _vertex_normals(*_padded(v, f), weighting)[: v.shape[0]]


# Jitted (on bucketed sizes, see _padded) so that a new mesh costs at most one
# compilation, not one per primitive.
@functools.partial(jax.jit, static_argnames="weighting")
def _vertex_normals(v, f, weighting):
    corners = v[f]  # (F, 3, 3)
    c = _cross_products(corners)
    if weighting == "area":
        contrib = jnp.broadcast_to(c[:, None, :], (f.shape[0], 3, 3))
    else:
        n = safe_normalize(c)
        if weighting == "mean":
            contrib = jnp.broadcast_to(n[:, None, :], (f.shape[0], 3, 3))
        else:
            contrib = _corner_angles(corners)[:, :, None] * n[:, None, :]
    total = jnp.zeros(v.shape, dtype=v.dtype).at[f.reshape(-1)].add(contrib.reshape(-1, 3))
    return safe_normalize(total)


def _vertex_normals_f64(vertices, faces, weighting):
    """:func:`vertex_normals` in float64 as numpy, whatever the global x64 setting."""
    with jax.enable_x64(True):
        return np.asarray(vertex_normals(np.asarray(vertices, np.float64), faces, weighting), dtype=np.float64)


# ----------------------------------------------------------------------------------
# Mesh
# ----------------------------------------------------------------------------------


def _frozen(a):
    a = np.array(a)  # a private copy
    a.setflags(write=False)
    return a


class Mesh(eqx.Module):
    """A triangle mesh with per-vertex shading normals (float64 numpy, geometry stage).

    Attributes:
        vertices: ``(V, 3)`` float64 positions (world space).
        faces: ``(F, 3)`` int32 vertex indices, counter-clockwise seen from outside,
            so ``normalize(cross(v1 - v0, v2 - v0))`` is the outward normal.
        normals: ``(V, 3)`` float64 unit shading normals, the zero vector where
            undefined (an isolated vertex).

    The arrays are read-only copies. If ``normals`` is not given, they are
    ``vertex_normals(vertices, faces, "mean")`` (computed in float64); given normals
    are normalised (zero rows stay zero).
    """

    vertices: np.ndarray
    faces: np.ndarray
    normals: np.ndarray

    def __init__(self, vertices, faces, normals=None):
        vertices, faces = validate_mesh(vertices, faces, "Mesh")
        if faces.shape[0] == 0:
            raise ValueError(f"Mesh: has no faces ({vertices.shape[0]} vertices, 0 triangles); a mesh needs at least one triangle")
        if vertices.shape[0] > np.iinfo(np.int32).max:
            raise ValueError(f"Mesh: too many vertices for int32 indices ({vertices.shape[0]})")
        faces = faces.astype(np.int32)
        if normals is None:
            normals = _vertex_normals_f64(vertices, faces, "mean")
        else:
            normals = np.asarray(normals, dtype=np.float64)
            if normals.shape != vertices.shape:
                raise ValueError(f"Mesh: normals must have the shape of vertices {vertices.shape}, got {normals.shape}")
            bad = ~np.all(np.isfinite(normals), axis=1)
            if bad.any():
                raise ValueError(f"Mesh: normals contain non-finite values (NaN or inf) at rows {np.flatnonzero(bad)[:10].tolist()}")
            normals = normalize_rows(normals)
        self.vertices = _frozen(vertices)
        self.faces = _frozen(faces)
        self.normals = _frozen(normals)

    @property
    def num_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def num_faces(self) -> int:
        return int(self.faces.shape[0])

    def with_normals(self, weighting="mean") -> "Mesh":
        """The same mesh with normals recomputed by :func:`vertex_normals` (float64)."""
        return Mesh(self.vertices, self.faces, _vertex_normals_f64(self.vertices, self.faces, weighting))

    def transformed(self, matrix) -> "Mesh":
        """The mesh mapped by a 4x4 affine ``matrix`` (e.g. a Mitsuba ``to_world``).

        Positions map by ``M``, normals by the inverse transpose of its linear part
        and are renormalised (the normal of a surface ``f(x) = 0`` is ``grad f``,
        which maps by ``M^-T``). A reflection (``det M < 0``) would turn
        counter-clockwise faces clockwise, so their winding is flipped to keep the
        face normals outward.
        """
        m = _affine(matrix, "Mesh.transformed")
        a = m[:3, :3]
        vertices = self.vertices @ a.T + m[:3, 3]
        normals = normalize_rows(self.normals @ np.linalg.inv(a))  # rows: (A^-T n)^T = n^T A^-1
        faces = self.faces[:, [0, 2, 1]] if np.linalg.det(a) < 0 else self.faces
        return Mesh(vertices, faces, normals)


def concatenate(meshes):
    """Merge meshes into one, keeping each one's normals.

    Returns:
        ``(mesh, face_offsets)``: ``face_offsets`` is an ``(n + 1,)`` int64 array;
        the faces of ``meshes[k]`` are ``face_offsets[k]:face_offsets[k + 1]`` of the
        merged mesh, so ``np.searchsorted(face_offsets, face_id, side="right") - 1``
        is the object a face id belongs to.
    """
    meshes = list(meshes)
    if not meshes:
        raise ValueError("concatenate: needs at least one mesh")
    for k, m in enumerate(meshes):
        if not isinstance(m, Mesh):
            raise ValueError(f"concatenate: item {k} is a {type(m).__name__}, not a Mesh")
    vertex_offsets = np.cumsum([0] + [m.num_vertices for m in meshes])
    face_offsets = np.cumsum([0] + [m.num_faces for m in meshes]).astype(np.int64)
    faces = np.concatenate([m.faces.astype(np.int64) + o for m, o in zip(meshes, vertex_offsets)])
    mesh = Mesh(
        np.concatenate([m.vertices for m in meshes]),
        faces,
        np.concatenate([m.normals for m in meshes]),
    )
    return mesh, face_offsets


# ----------------------------------------------------------------------------------
# Shapes
# ----------------------------------------------------------------------------------


def _sphere_args(center, radius, where):
    center = np.asarray(center, dtype=np.float64)
    if center.shape != (3,) or not np.all(np.isfinite(center)):
        raise ValueError(f"{where}: center must be 3 finite numbers, got {center.tolist()}")
    radius = float(radius)
    if not (math.isfinite(radius) and radius > 0.0):
        raise ValueError(f"{where}: radius must be positive and finite, got {radius}")
    return center, radius


def _sphere_mesh(unit_vertices, faces, center, radius, analytic_normals):
    vertices = center + radius * unit_vertices
    normals = normalize_rows(unit_vertices) if analytic_normals else None
    return Mesh(vertices, faces, normals)


def uv_sphere(center=(0.0, 0.0, 0.0), radius=1.0, rings=32, segments=64, *, analytic_normals=False):
    """A latitude-longitude sphere with z as the polar axis.

    Vertex ``(k, j)`` is at polar angle ``theta = pi k / rings`` and azimuth
    ``phi = 2 pi j / segments``; each pole is a single vertex and the seam at
    ``phi = 0`` is shared, so the mesh is closed and every vertex normal sees all
    its faces. ``2 + (rings - 1) segments`` vertices, ``2 (rings - 1) segments``
    faces.

    Arguments:
        rings: latitude bands (>= 2); segments: longitude segments (>= 3).
        analytic_normals: use the exact sphere normals ``(v - center) / radius``
            instead of the mean-rule vertex normals (the default, since the shading
            benchmarks measure the classic Gouraud rule).
    """
    center, radius = _sphere_args(center, radius, "uv_sphere")
    rings = positive_int(rings, "rings", where="uv_sphere", minimum=2)
    segments = positive_int(segments, "segments", where="uv_sphere", minimum=3)
    theta = np.pi * np.arange(1, rings) / rings
    phi = 2.0 * np.pi * np.arange(segments) / segments
    st, ct = np.sin(theta)[:, None], np.cos(theta)[:, None]
    ring_vertices = np.stack([st * np.cos(phi), st * np.sin(phi), np.broadcast_to(ct, (rings - 1, segments))], axis=-1)
    unit = np.concatenate([[[0.0, 0.0, 1.0]], ring_vertices.reshape(-1, 3), [[0.0, 0.0, -1.0]]])
    south = unit.shape[0] - 1

    j = np.arange(segments)
    jn = (j + 1) % segments

    def idx(k, jj):  # ring k in 1..rings-1
        return 1 + (k - 1) * segments + jj

    # Along +theta then +phi is counter-clockwise seen from outside: e_theta x e_phi = e_r.
    faces = [np.stack([np.zeros_like(j), idx(1, j), idx(1, jn)], axis=-1)]
    for k in range(1, rings - 1):
        a, b, c, d = idx(k, j), idx(k + 1, j), idx(k + 1, jn), idx(k, jn)
        faces += [np.stack([a, b, c], axis=-1), np.stack([a, c, d], axis=-1)]
    faces.append(np.stack([idx(rings - 1, j), np.full_like(j, south), idx(rings - 1, jn)], axis=-1))
    return _sphere_mesh(unit, np.concatenate(faces), center, radius, analytic_normals)


_T = (1.0 + math.sqrt(5.0)) / 2.0
_ICOSAHEDRON_VERTICES = np.array(
    [
        (-1, _T, 0), (1, _T, 0), (-1, -_T, 0), (1, -_T, 0),
        (0, -1, _T), (0, 1, _T), (0, -1, -_T), (0, 1, -_T),
        (_T, 0, -1), (_T, 0, 1), (-_T, 0, -1), (-_T, 0, 1),
    ],
    dtype=np.float64,
)  # fmt: skip
_ICOSAHEDRON_FACES = np.array(
    [
        (0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11),
        (1, 5, 9), (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8),
        (3, 9, 4), (3, 4, 2), (3, 2, 6), (3, 6, 8), (3, 8, 9),
        (4, 9, 5), (2, 4, 11), (6, 2, 10), (8, 6, 7), (9, 8, 1),
    ],
    dtype=np.int64,
)  # fmt: skip


def _subdivide(vertices, faces):
    """Split each triangle into four at its edge midpoints (shared per edge)."""
    num_faces = faces.shape[0]
    edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    unique_edges, inverse = np.unique(np.sort(edges, axis=1), axis=0, return_inverse=True)
    mid = vertices.shape[0] + inverse.reshape(3, num_faces).T  # columns: ab, bc, ca
    vertices = np.concatenate([vertices, 0.5 * (vertices[unique_edges[:, 0]] + vertices[unique_edges[:, 1]])])
    a, b, c = faces.T
    ab, bc, ca = mid.T
    # Corner triangles are the original scaled about a corner, the middle one its
    # medial triangle: all keep the original winding.
    faces = np.concatenate([np.stack(t, axis=-1) for t in ((a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca))])
    return vertices, faces


def icosphere(center=(0.0, 0.0, 0.0), radius=1.0, level=4, *, analytic_normals=False):
    """A subdivided icosahedron with its vertices projected onto the sphere.

    Level 0 is the icosahedron (12 vertices, 20 faces); each level splits every
    triangle into four, giving ``20 * 4**level`` faces and ``10 * 4**level + 2``
    vertices, all shared, with edge lengths within a factor ~1.2 of each other
    (more uniform than ``uv_sphere``). ``analytic_normals`` as in :func:`uv_sphere`.
    """
    center, radius = _sphere_args(center, radius, "icosphere")
    level = positive_int(level, "level", where="icosphere", minimum=0)
    unit = normalize_rows(_ICOSAHEDRON_VERTICES)
    faces = _ICOSAHEDRON_FACES
    for _ in range(level):
        unit, faces = _subdivide(unit, faces)
        unit = normalize_rows(unit)
    return _sphere_mesh(unit, faces, center, radius, analytic_normals)


def geodesic_sphere(center=(0.0, 0.0, 0.0), radius=1.0, frequency=8, *, analytic_normals=False):
    """A class-I geodesic sphere: every icosahedron face cut into ``frequency**2`` triangles.

    Unlike :func:`icosphere` (``20 * 4**level`` faces) any face count
    ``20 * frequency**2`` is reachable, which benchmarks that sweep triangle
    counts want. Vertices are shared (the mesh is closed) and faces outward.
    """
    center, radius = _sphere_args(center, radius, "geodesic_sphere")
    n = positive_int(frequency, "frequency", where="geodesic_sphere", minimum=1)
    ii, jj = np.meshgrid(np.arange(n + 1), np.arange(n + 1), indexing="ij")
    keep = ii + jj <= n
    ii, jj = ii[keep], jj[keep]
    index = -np.ones((n + 1, n + 1), np.int64)
    index[ii, jj] = np.arange(ii.size)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    up, down = i + j <= n - 1, i + j <= n - 2
    tri = np.concatenate(
        [
            np.stack([index[i[up], j[up]], index[i[up] + 1, j[up]], index[i[up], j[up] + 1]], axis=1),
            np.stack([index[i[down] + 1, j[down]], index[i[down] + 1, j[down] + 1], index[i[down], j[down] + 1]], axis=1),
        ]
    )
    corner = normalize_rows(_ICOSAHEDRON_VERTICES)
    a, b, c = (corner[_ICOSAHEDRON_FACES[:, k]][:, None, :] for k in range(3))
    # barycentric grid points of every face; (a, b, c) counter-clockwise keeps the winding
    p = normalize_rows(((n - ii - jj)[None, :, None] * a + ii[None, :, None] * b + jj[None, :, None] * c) / n).reshape(-1, 3)
    faces = (tri[None] + (np.arange(len(_ICOSAHEDRON_FACES)) * ii.size)[:, None, None]).reshape(-1, 3)
    # the copies of a vertex on an icosahedron edge (made from both faces) become one
    _, first, inverse = np.unique(np.round(p * 1e9).astype(np.int64), axis=0, return_index=True, return_inverse=True)
    return _sphere_mesh(p[first], inverse.reshape(-1)[faces], center, radius, analytic_normals)


def rectangle(to_world=None, resolution=1):
    """Mitsuba's ``rectangle``: the square ``[-1, 1]^2`` at z = 0, normal +z, then ``to_world``.

    ``resolution = k`` splits it into a ``k x k`` grid of quads (``2 k^2``
    triangles), which changes nothing for Phong shading but gives Gouraud and flat
    shading vertices and faces to evaluate at (a two-triangle floor under a point
    light is all one colour under Gouraud). ``resolution = 1`` is Mitsuba's two
    triangles.
    """
    k = positive_int(resolution, "resolution", where="rectangle", minimum=1)
    if k == 1:  # Mitsuba's own vertex order
        mesh = Mesh(np.array([(-1.0, -1.0, 0.0), (1.0, -1.0, 0.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 0.0)]), np.array([(0, 1, 2), (0, 2, 3)]))
        return mesh if to_world is None else mesh.transformed(_affine(to_world, "rectangle"))
    s = np.linspace(-1.0, 1.0, k + 1)
    x, y = np.meshgrid(s, s, indexing="xy")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=-1)
    idx = np.arange((k + 1) ** 2).reshape(k + 1, k + 1)  # idx[row (y), column (x)]
    v00, v10, v11, v01 = idx[:-1, :-1], idx[:-1, 1:], idx[1:, 1:], idx[1:, :-1]
    faces = np.concatenate([np.stack([v00, v10, v11], -1).reshape(-1, 3), np.stack([v00, v11, v01], -1).reshape(-1, 3)])
    mesh = Mesh(vertices, faces)
    return mesh if to_world is None else mesh.transformed(_affine(to_world, "rectangle"))


def box(to_world=None):
    """Mitsuba's ``cube``: ``[-1, 1]^3``, 6 sides x 2 triangles, then ``to_world``.

    Each side has its own 4 vertices (24 in all), so the mean-rule vertex normals
    are the flat side normals and the edges stay sharp.
    """
    vertices, faces = [], []
    for axis in range(3):
        for sign in (1.0, -1.0):
            n = np.zeros(3)
            n[axis] = sign
            u = np.zeros(3)
            u[(axis + 1) % 3] = 1.0
            w = np.cross(n, u)  # (u, w, n) right-handed: u x w = n, so CCW seen from outside
            base = len(vertices)
            vertices += [n - u - w, n + u - w, n + u + w, n - u + w]
            faces += [(base, base + 1, base + 2), (base, base + 2, base + 3)]
    mesh = Mesh(np.array(vertices), np.array(faces))
    return mesh if to_world is None else mesh.transformed(_affine(to_world, "box"))


# ----------------------------------------------------------------------------------
# to_world matrices (numpy, composable with @, as Mitsuba's ScalarTransform4f)
# ----------------------------------------------------------------------------------


def translate(v):
    """4x4 translation by ``v`` (3,)."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape != (3,):
        raise ValueError(f"translate: expected 3 numbers, got shape {v.shape}")
    m = np.eye(4)
    m[:3, 3] = v
    return m


def scale(s):
    """4x4 scale: a number (uniform) or 3 numbers (per axis)."""
    s = np.broadcast_to(np.asarray(s, dtype=np.float64), (3,)) if np.ndim(s) == 0 else np.asarray(s, np.float64)
    if s.shape != (3,):
        raise ValueError(f"scale: expected a number or 3 numbers, got shape {s.shape}")
    return np.diag([*s, 1.0])


def rotate(axis, angle_deg):
    """4x4 rotation by ``angle_deg`` degrees about ``axis``, counter-clockwise looking down the axis.

    Rodrigues' formula ``R = cos I + sin [k]x + (1 - cos) k k^T``, as Mitsuba's
    ``Transform4f.rotate``.
    """
    k = np.asarray(axis, dtype=np.float64)
    if k.shape != (3,):
        raise ValueError(f"rotate: axis must be 3 numbers, got shape {k.shape}")
    norm = np.linalg.norm(k)
    if not (np.isfinite(norm) and norm > 0.0):
        raise ValueError(f"rotate: axis must be a non-zero finite vector, got {k.tolist()}")
    k = k / norm
    a = math.radians(float(angle_deg))
    kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    m = np.eye(4)
    m[:3, :3] = math.cos(a) * np.eye(3) + math.sin(a) * kx + (1.0 - math.cos(a)) * np.outer(k, k)
    return m


def look_at_matrix(origin, target, up):
    """Mitsuba's ``look_at`` as a 4x4: columns ``left, up', dir, origin`` (see camera.py)."""
    o, left, up_, d = _look_at_frame(origin, target, up)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = left, up_, d, o
    return m
