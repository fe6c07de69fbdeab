"""Tests for diffshade.geometry: sphere meshes against the sphere, vertex-normal rules
against hand-computed values and finite differences, and rectangle/cube against Mitsuba.

Tolerances: our meshes are float64, so closed-form checks are to ~1e-12; Mitsuba's
``scalar_rgb`` variant stores float32, so comparisons with it are to 1e-5 (a few
float32 ulps of coordinates of size <= 10).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import mitsuba as mi
import numpy as np
import pytest

from diffshade import geometry as g
from diffshade.scene.mesh import (
    Mesh,
    box,
    concatenate,
    face_normals,
    icosphere,
    look_at_matrix,
    rectangle,
    rotate,
    scale,
    translate,
    uv_sphere,
    vertex_normals,
)

from helpers import all_finite, central_difference

CENTER = np.array([0.3, -0.2, 0.5])
RADIUS = 1.7


# Cached, and with analytic normals, so that tests of positions and topology compile
# no vertex-normal kernels; tests of the normal rules compute them explicitly.
@functools.lru_cache(maxsize=None)
def _ico(level):
    return icosphere(CENTER, RADIUS, level, analytic_normals=True)


@functools.lru_cache(maxsize=None)
def _uv(n):
    return uv_sphere(CENTER, RADIUS, rings=n, segments=2 * n, analytic_normals=True)


SPHERES = [("ico", L) for L in range(4)] + [("uv", n) for n in (2, 3, 8, 16)]


def _sphere(kind, size):
    return _ico(size) if kind == "ico" else _uv(size)


def _np_face_normals(mesh):
    """Unit face normals and areas in plain numpy (an independent reference)."""
    v = mesh.vertices[mesh.faces]
    c = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    length = np.linalg.norm(c, axis=1)
    return c / length[:, None], 0.5 * length


def _enclosed_volume(mesh):
    """Divergence theorem: V = (1/3) sum_f A_f n_f . c_f (c_f the centroid), any origin."""
    n, a = _np_face_normals(mesh)
    centroids = mesh.vertices[mesh.faces].mean(axis=1)
    return np.sum(a * np.sum(n * centroids, axis=1)) / 3.0


def _order(hs, errors):
    """Least-squares slope of log(error) against log(h): the observed order of convergence."""
    return np.polyfit(np.log(hs), np.log(errors), 1)[0]


def _max_edge(mesh):
    v, f = mesh.vertices, mesh.faces
    return max(np.linalg.norm(v[f[:, k]] - v[f[:, (k + 1) % 3]], axis=1).max() for k in range(3))


# ----------------------------------------------------------------------------------
# Spheres: positions, topology, area, volume, orientation
# ----------------------------------------------------------------------------------


@pytest.mark.parametrize("kind,size", SPHERES)
def test_sphere_vertices_lie_on_the_sphere(kind, size):
    m = _sphere(kind, size)
    np.testing.assert_allclose(np.linalg.norm(m.vertices - CENTER, axis=1), RADIUS, rtol=1e-14)


@pytest.mark.parametrize("kind,size", SPHERES)
def test_sphere_is_a_closed_consistently_oriented_surface(kind, size):
    m = _sphere(kind, size)
    f = m.faces.astype(np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    # Each directed edge once, and its reverse once: every edge is shared by exactly
    # two faces that traverse it in opposite directions (closed, oriented manifold).
    uniq, counts = np.unique(directed, axis=0, return_counts=True)
    assert counts.max() == 1
    rev = {tuple(e) for e in uniq[:, ::-1]}
    assert rev == {tuple(e) for e in uniq}
    num_edges = len(uniq) // 2
    assert m.num_vertices - num_edges + m.num_faces == 2  # Euler characteristic of the sphere
    assert np.array_equal(np.unique(f), np.arange(m.num_vertices))  # no stray vertices
    if kind == "uv":  # single pole vertices: the two extreme z values occur once each
        z = m.vertices[:, 2]
        assert np.sum(z == z.max()) == 1 and np.sum(z == z.min()) == 1


@pytest.mark.parametrize("kind,size", SPHERES)
def test_sphere_face_normals_point_outward(kind, size):
    m = _sphere(kind, size)
    n, a = _np_face_normals(m)
    centroids = m.vertices[m.faces].mean(axis=1)
    assert np.all(a > 0)
    assert np.all(np.sum(n * (centroids - CENTER), axis=1) > 0)


def test_sphere_area_and_volume_converge_quadratically():
    """Inscribed polyhedra: area and volume approach 4 pi r^2 and 4/3 pi r^3 from below, O(h^2)."""
    area_exact, vol_exact = 4 * math.pi * RADIUS**2, 4 / 3 * math.pi * RADIUS**3
    for meshes in ([_ico(L) for L in range(1, 6)], [_uv(n) for n in (8, 16, 32, 64)]):
        hs = np.array([_max_edge(m) for m in meshes])
        area_err = np.array([area_exact - _np_face_normals(m)[1].sum() for m in meshes])
        vol_err = np.array([vol_exact - _enclosed_volume(m) for m in meshes])
        assert np.all(area_err > 0) and np.all(vol_err > 0)
        assert np.all(np.diff(area_err) < 0) and np.all(np.diff(vol_err) < 0)
        assert 1.8 < _order(hs, area_err) < 2.2
        assert 1.8 < _order(hs, vol_err) < 2.2
        assert area_err[-1] / area_exact < 2e-3 and vol_err[-1] / vol_exact < 2e-3


def test_icosphere_counts():
    for level in range(4):
        m = _ico(level)
        assert (m.num_vertices, m.num_faces) == (10 * 4**level + 2, 20 * 4**level)


# ----------------------------------------------------------------------------------
# Vertex normals on spheres: convergence to the analytic normals
# ----------------------------------------------------------------------------------


def _normal_error(mesh, weighting):
    n = np.asarray(vertex_normals(mesh.vertices, mesh.faces, weighting))
    return np.linalg.norm(n - (mesh.vertices - CENTER) / RADIUS, axis=1)


def test_sphere_default_normals_are_the_mean_rule_and_analytic_option_is_exact():
    for default, analytic in ((uv_sphere(CENTER, RADIUS, 16, 32), _uv(16)), (icosphere(CENTER, RADIUS, 3), _ico(3))):
        np.testing.assert_array_equal(default.vertices, analytic.vertices)
        mean = np.asarray(vertex_normals(default.vertices, default.faces, "mean"))
        np.testing.assert_allclose(default.normals, mean, atol=1e-15)
        assert np.linalg.norm(default.normals - analytic.normals, axis=1).max() > 1e-3  # really not analytic
        np.testing.assert_allclose(analytic.normals, (analytic.vertices - CENTER) / RADIUS, atol=1e-15)


def test_uv_sphere_vertex_normals_converge_as_h_squared():
    """On the smooth latitude-longitude grid every rule is O(h^2) away from the poles.

    Next to a pole the fan is lopsided (thin triangles towards the pole, wide ones
    away), so the mean and area rules are only O(h) on the first rings (Meek and
    Walton 2000: O(h^2) needs a locally symmetric neighbourhood); the angle rule
    stays O(h^2) there too.
    """
    meshes = [_uv(n) for n in (16, 32, 64)]
    hs = np.array([_max_edge(m) for m in meshes])
    band = [np.abs(m.vertices[:, 2] - CENTER[2]) < 0.8 * RADIUS for m in meshes]
    for weighting in ("mean", "area", "angle"):
        errs = [_normal_error(m, weighting) for m in meshes]
        away = np.array([e[b].max() for e, b in zip(errs, band)])
        assert 1.8 < _order(hs, away) < 2.2, weighting
        everywhere = np.array([e.max() for e in errs])
        expected = (1.8, 2.2) if weighting == "angle" else (0.9, 1.2)
        assert expected[0] < _order(hs, everywhere) < expected[1], weighting
    # At the finest mesh, the angle rule is the most accurate and the area rule the least.
    e = {w: _normal_error(meshes[-1], w).max() for w in g.WEIGHTINGS}
    assert e["angle"] < e["mean"] < e["area"]


def test_icosphere_vertex_normals_converge_at_least_linearly():
    """Icosphere normals converge, but only O(h) in the max norm, for every rule.

    Midpoint subdivision followed by projection gives a mesh whose spacing has a
    kink across each of the 30 original icosahedron edges; the vertices there keep an
    asymmetric neighbourhood at every level, which costs a factor h. The 12 valence-5
    vertices are symmetric and exact.
    """
    meshes = [_ico(L) for L in range(3, 6)]  # level 2 is still pre-asymptotic
    hs = np.array([_max_edge(m) for m in meshes])
    for weighting in g.WEIGHTINGS:
        errs = np.array([_normal_error(m, weighting).max() for m in meshes])
        assert 0.9 < _order(hs, errs) < 1.2, weighting
        assert errs[-1] < 5e-3
        # The original 12 vertices (indices 0..11 survive subdivision) are exact.
        assert _normal_error(meshes[-1], weighting)[:12].max() < 1e-14


# ----------------------------------------------------------------------------------
# Weighting rules on known configurations
# ----------------------------------------------------------------------------------


def _pyramid_apex_fan(k):
    """A regular k-sided cone fan: apex at (0, 0, 1), rim on the unit circle; CCW from above."""
    phi = 2 * np.pi * np.arange(k) / k
    rim = np.stack([np.cos(phi), np.sin(phi), np.zeros(k)], axis=1)
    vertices = np.concatenate([[[0.0, 0.0, 1.0]], rim])
    faces = np.array([(0, 1 + j, 1 + (j + 1) % k) for j in range(k)])
    return vertices, faces


@pytest.mark.parametrize("k", [3, 4, 5, 7])
def test_weightings_agree_on_symmetric_fans(k):
    vertices, faces = _pyramid_apex_fan(k)
    normals = {w: np.asarray(vertex_normals(vertices, faces, w)) for w in g.WEIGHTINGS}
    for w in g.WEIGHTINGS:
        np.testing.assert_allclose(normals[w][0], (0.0, 0.0, 1.0), atol=1e-15)


def test_weightings_agree_on_the_icosahedron():
    m = _ico(0)
    expected = (m.vertices - CENTER) / RADIUS
    for w in g.WEIGHTINGS:
        np.testing.assert_allclose(np.asarray(vertex_normals(m.vertices, m.faces, w)), expected, atol=1e-14)


def test_weightings_on_an_asymmetric_fan():
    """Two faces meet at the origin: A in z = 0 (normal +z, area 1, angle pi/2 at the
    origin) and B in x = 0 (normal +x, area 3/2, angle pi/4 at the origin).

    At the origin: mean = (x + z)/sqrt 2; area = (3/2 x + 1 z) -> (3, 0, 2)/sqrt 13;
    angle = (pi/4 x + pi/2 z) -> (1, 0, 2)/sqrt 5. At the shared vertex (0, 1, 0)
    the angles are acos(1/sqrt 5) in A and acos(-2/sqrt 13) in B.
    """
    vertices = np.array([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 3.0, 3.0)])
    faces = np.array([(0, 1, 2), (0, 2, 3)])
    x, z = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, 1.0])
    n_a, a_a = face_normals(vertices, faces)
    np.testing.assert_allclose(np.asarray(n_a), [z, x], atol=1e-15)
    np.testing.assert_allclose(np.asarray(a_a), [1.0, 1.5], rtol=1e-15)

    def unit(v):
        return v / np.linalg.norm(v)

    alpha_a, alpha_b = math.acos(1 / math.sqrt(5)), math.acos(-2 / math.sqrt(13))
    expected = {
        "mean": [unit(x + z), z, unit(x + z), x],
        "area": [np.array([3, 0, 2]) / math.sqrt(13), z, np.array([3, 0, 2]) / math.sqrt(13), x],
        "angle": [np.array([1, 0, 2]) / math.sqrt(5), z, unit(alpha_b * x + alpha_a * z), x],
    }
    for w, exp in expected.items():
        np.testing.assert_allclose(np.asarray(vertex_normals(vertices, faces, w)), np.array(exp), atol=1e-14, err_msg=w)


def test_angle_rule_ignores_how_a_fan_is_triangulated():
    """Splitting a face of the fan in two changes the mean and area sums, not the angle one."""
    vertices = np.array([(0.0, 0.0, 0.0), (2.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 3.0, 3.0), (1.0, 0.5, 0.0)])
    coarse = np.array([(0, 1, 2), (0, 2, 3)])
    fine = np.array([(0, 1, 4), (0, 4, 2), (0, 2, 3)])  # vertex 4 lies on edge 1-2
    n = {(w, k): np.asarray(vertex_normals(vertices, f, w))[0] for w in g.WEIGHTINGS for k, f in (("c", coarse), ("f", fine))}
    np.testing.assert_allclose(n["angle", "c"], n["angle", "f"], atol=1e-14)
    np.testing.assert_allclose(n["area", "c"], n["area", "f"], atol=1e-14)  # areas add up too
    assert np.linalg.norm(n["mean", "c"] - n["mean", "f"]) > 0.1


def test_unknown_weighting_lists_the_options():
    vertices, faces = _pyramid_apex_fan(4)
    with pytest.raises(ValueError, match=r"unknown weighting 'median'.*'mean', 'area', 'angle'"):
        vertex_normals(vertices, faces, "median")
    with pytest.raises(ValueError, match="unknown weighting"):
        Mesh(vertices, faces).with_normals("cotangent")


# ----------------------------------------------------------------------------------
# Degenerate input: finite values and gradients
# ----------------------------------------------------------------------------------

DEGENERATE_VERTICES = np.array(
    [
        (0.0, 0.0, 0.0),  # 0
        (1.0, 0.0, 0.0),  # 1
        (0.0, 1.0, 0.0),  # 2
        (2.0, 0.0, 0.0),  # 3: collinear with 0, 1
        (5.0, 5.0, 5.0),  # 4: isolated
        (0.0, 1.0, 0.0),  # 5: coincides with 2
        (0.0, 0.0, 1.0),  # 6: only in a face with a repeated index
        (3.0, 3.0, 0.0),  # 7, 8, 9: a folded (back-to-back) pair whose normals cancel
        (4.0, 3.0, 0.0),
        (3.0, 4.0, 0.0),
        (7.0, 7.0, 7.0),  # 10, 11, 12: one face collapsed to a point
        (7.0, 7.0, 7.0),
        (7.0, 7.0, 7.0),
    ]
)
DEGENERATE_FACES = np.array([(0, 1, 2), (0, 1, 3), (1, 2, 5), (0, 0, 6), (7, 8, 9), (7, 9, 8), (10, 11, 12)])


@pytest.mark.parametrize("weighting", ["mean", "area", "angle"])
@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_degenerate_faces_and_isolated_vertices_give_zero_normals_and_finite_gradients(weighting, dtype):
    v = DEGENERATE_VERTICES.astype(dtype)
    n = vertex_normals(v, DEGENERATE_FACES, weighting)
    assert n.dtype == dtype
    expected = np.zeros((13, 3))
    expected[[0, 1, 2]] = (0.0, 0.0, 1.0)  # only the ordinary face counts
    np.testing.assert_allclose(np.asarray(n), expected, atol=1e-6 if dtype == np.float32 else 1e-15)

    w = jnp.asarray(np.random.default_rng(0).normal(size=(13, 3)), dtype=dtype)
    # Gradients jitted: one compiled program each instead of every primitive compiled eagerly
    # (the eager values are checked above).
    grad = jax.jit(jax.grad(lambda x: jnp.sum(w * vertex_normals(x, DEGENERATE_FACES, weighting))))(jnp.asarray(v))
    assert all_finite(grad)
    np.testing.assert_array_equal(np.asarray(grad)[4], 0.0)  # the isolated vertex does not matter

    fn, area = face_normals(v, DEGENERATE_FACES)
    np.testing.assert_array_equal(np.asarray(area)[[1, 2, 3, 6]], 0.0)
    np.testing.assert_array_equal(np.asarray(fn)[[1, 2, 3, 6]], 0.0)
    g_faces = jax.jit(jax.grad(lambda x: jnp.sum(w[:7] * face_normals(x, DEGENERATE_FACES)[0]) + jnp.sum(face_normals(x, DEGENERATE_FACES)[1])))(
        jnp.asarray(v)
    )
    assert all_finite(g_faces)


def test_fully_collapsed_mesh_is_finite():
    v = np.zeros((4, 3))
    f = np.array([(0, 1, 2), (0, 2, 3), (1, 3, 2)])
    for w in g.WEIGHTINGS:
        np.testing.assert_array_equal(np.asarray(vertex_normals(v, f, w)), 0.0)
        assert all_finite(jax.grad(lambda x: jnp.sum(vertex_normals(x, f, w)))(jnp.asarray(v)))
    np.testing.assert_array_equal(Mesh(v, f).normals, 0.0)


def _ordinary_mesh():
    """A jittered icosahedron plus the asymmetric fan: no symmetry, no degeneracy."""
    ico = icosphere(level=0)
    v = ico.vertices + 0.05 * np.random.default_rng(1).normal(size=ico.vertices.shape)
    fan_v = np.array([(0.0, 0.0, 0.0), (2.0, 0.1, 0.0), (0.1, 1.0, 0.2), (0.0, 3.0, 3.0)]) + 5.0
    fan_f = np.array([(0, 1, 2), (0, 2, 3)]) + len(v)
    return np.concatenate([v, fan_v]), np.concatenate([ico.faces, fan_f])


@pytest.mark.parametrize("weighting", ["mean", "area", "angle"])
def test_vertex_normal_gradient_matches_central_difference(weighting):
    v, f = _ordinary_mesh()
    w = np.random.default_rng(2).normal(size=v.shape)

    def loss(x):
        return jnp.sum(w * vertex_normals(x, f, weighting))

    grad = np.asarray(jax.grad(loss)(jnp.asarray(v)))
    fd = central_difference(loss, v, h=1e-6)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_face_normal_and_area_gradients_match_central_difference():
    v, f = _ordinary_mesh()
    w = np.random.default_rng(3).normal(size=(len(f), 4))

    def loss(x):
        n, a = face_normals(x, f)
        return jnp.sum(w[:, :3] * n) + jnp.sum(w[:, 3] * a)

    grad = np.asarray(jax.grad(loss)(jnp.asarray(v)))
    fd = central_difference(loss, v, h=1e-6)
    np.testing.assert_allclose(grad, fd, rtol=1e-6, atol=1e-6 * np.abs(fd).max())


def test_vertex_normals_under_jit_and_dtypes():
    v, f = _ordinary_mesh()
    eager = vertex_normals(v, f, "angle")
    assert eager.dtype == jnp.float64 and isinstance(eager, jax.Array)
    jitted = jax.jit(vertex_normals, static_argnames="weighting")(jnp.asarray(v), jnp.asarray(f), weighting="angle")
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(eager), atol=1e-15)
    assert vertex_normals(v.astype(np.float32), f).dtype == jnp.float32
    assert vertex_normals(np.array([(0, 0, 0), (1, 0, 0), (0, 1, 0)]), [(0, 1, 2)]).dtype == jnp.float64  # ints -> default float


def test_mesh_normals_are_float64_without_x64():
    """Mesh computes its normals in float64 even when JAX's x64 mode is off."""
    m64 = uv_sphere(CENTER, RADIUS, rings=8, segments=16)
    with jax.enable_x64(False):
        assert vertex_normals(m64.vertices, m64.faces).dtype == jnp.float32
        m32 = uv_sphere(CENTER, RADIUS, rings=8, segments=16)
        angle = m32.with_normals("angle")
    assert m32.normals.dtype == np.float64
    np.testing.assert_allclose(m32.normals, m64.normals, atol=1e-15)
    np.testing.assert_allclose(angle.normals, m64.with_normals("angle").normals, atol=1e-15)


# ----------------------------------------------------------------------------------
# Mesh: transforms, merging, validation
# ----------------------------------------------------------------------------------

# det > 0 with non-uniform scale; and two reflections (det < 0).
TRANSFORMS = {
    "nonuniform": translate((1.0, -2.0, 0.5)) @ rotate((1.0, 1.0, 0.0), 30.0) @ scale((1.0, 2.0, 3.0)),
    "mirror": scale((-1.0, 2.0, 3.0)),
    "rotated_mirror": translate((0.5, 0.0, -1.0)) @ rotate((0.2, 1.0, 0.3), 70.0) @ scale((2.0, -0.5, 1.5)),
}


@pytest.mark.parametrize("name", list(TRANSFORMS))
def test_transformed_sphere_is_the_ellipsoid_with_outward_unit_normals(name):
    """The image of the unit sphere under M is {q : |A^-1 (q - t)| = 1}, whose normal is
    A^-T A^-1 (q - t): the analytic normals must map exactly to it."""
    m = TRANSFORMS[name]
    a, t = m[:3, :3], m[:3, 3]
    ainv = np.linalg.inv(a)
    sphere = icosphere(level=3, analytic_normals=True).transformed(m)
    expected = ((sphere.vertices - t) @ ainv.T) @ ainv  # rows: A^-T A^-1 (q - t)
    expected /= np.linalg.norm(expected, axis=1, keepdims=True)
    np.testing.assert_allclose(sphere.normals, expected, atol=1e-13)

    mean_sphere = _ico(3).with_normals("mean").transformed(m)  # mean-rule normals, transformed
    for mesh, centre in ((sphere, t), (mean_sphere, t + a @ CENTER)):
        np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, rtol=1e-14)
        assert np.all(np.sum(mesh.normals * (mesh.vertices - centre), axis=1) > 0)
        n, _ = _np_face_normals(mesh)
        centroids = mesh.vertices[mesh.faces].mean(axis=1)
        assert np.all(np.sum(n * (centroids - centre), axis=1) > 0)
    # Outward faces: the divergence theorem gives a positive volume, |det A| times the sphere's.
    np.testing.assert_allclose(_enclosed_volume(sphere), abs(np.linalg.det(a)) * _enclosed_volume(icosphere(level=3)), rtol=1e-12)


def test_transformed_composes_and_keeps_zero_normals():
    mesh = Mesh(DEGENERATE_VERTICES, DEGENERATE_FACES)
    a, b = TRANSFORMS["nonuniform"], TRANSFORMS["rotated_mirror"]
    ab = mesh.transformed(a).transformed(b)
    direct = mesh.transformed(b @ a)
    np.testing.assert_allclose(ab.vertices, direct.vertices, atol=1e-12)
    np.testing.assert_allclose(ab.normals, direct.normals, atol=1e-12)
    np.testing.assert_array_equal(ab.faces, direct.faces)
    np.testing.assert_array_equal(direct.normals[3:], 0.0)  # undefined normals stay undefined


def test_concatenate_keeps_each_object():
    parts = [rectangle(translate((0.0, 0.0, -3.0))), box(scale(0.5)), _ico(1)]
    merged, offsets = concatenate(parts)
    np.testing.assert_array_equal(offsets, np.cumsum([0] + [p.num_faces for p in parts]))
    assert merged.num_vertices == sum(p.num_vertices for p in parts)
    face_ids = np.arange(merged.num_faces)
    object_ids = np.searchsorted(offsets, face_ids, side="right") - 1
    for k, p in enumerate(parts):
        sel = merged.faces[object_ids == k]
        np.testing.assert_allclose(merged.vertices[sel], p.vertices[p.faces], atol=0)
    # Objects share no vertices, so recomputing the normals of the merged mesh changes nothing.
    np.testing.assert_allclose(merged.with_normals("mean").normals, merged.normals, atol=1e-15)


def test_mesh_arrays_are_read_only_copies():
    v, f = _pyramid_apex_fan(4)
    m = Mesh(v, f)
    v[0] = 99.0
    assert m.vertices[0, 2] == 1.0
    assert m.faces.dtype == np.int32 and m.vertices.dtype == np.float64
    with pytest.raises(ValueError):
        m.vertices[0, 0] = 1.0


def test_given_normals_are_normalised():
    v, f = _pyramid_apex_fan(4)
    n = np.zeros_like(v)
    n[0] = (0.0, 0.0, 5.0)
    m = Mesh(v, f, n)
    np.testing.assert_array_equal(m.normals[0], (0.0, 0.0, 1.0))
    np.testing.assert_array_equal(m.normals[1:], 0.0)


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: Mesh(np.zeros((4, 2)), [(0, 1, 2)]), r"vertices must have shape \(V, 3\)"),
        (lambda: Mesh(np.zeros((4, 3)), [(0, 1)]), r"faces must have shape \(F, 3\)"),
        (lambda: Mesh(np.zeros((4, 3)), [(0, 1, 4)]), "face index 4 out of range for 4 vertices"),
        (lambda: Mesh(np.zeros((4, 3)), [(0, -1, 2)]), "face index -1 out of range"),
        (lambda: Mesh(np.zeros((4, 3)), [(0.0, 1.0, 2.0)]), "faces must be an integer array"),
        (lambda: Mesh([(0, 0, 0), (1, 0, np.nan), (0, 1, 0)], [(0, 1, 2)]), r"vertices must be finite; vertex 1 is \[1.0, 0.0, nan\]"),
        (lambda: Mesh(np.eye(3), [(0, 1, 2)], np.zeros((2, 3))), "normals must have the shape of vertices"),
        (lambda: Mesh(np.eye(3), [(0, 1, 2)], np.full((3, 3), np.inf)), "normals contain non-finite"),
        (lambda: Mesh([("a", "b", "c")], np.zeros((0, 3), int)), "real numeric array"),
        (lambda: rectangle().transformed(np.eye(3)), "expected a 4x4 matrix"),
        (lambda: rectangle().transformed(scale((1.0, 0.0, 1.0))), "singular"),
        (lambda: rectangle(np.array([[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 1, 1]])), "not affine"),
        (lambda: box(np.full((4, 4), np.nan)), "non-finite"),
        (lambda: vertex_normals(np.zeros((3, 3)), [(0, 1, 3)]), "vertex_normals: face index 3 out of range for 3 vertices"),
        (lambda: face_normals(np.zeros((3, 4)), [(0, 1, 2)]), r"vertices must have shape \(V, 3\)"),
        (lambda: uv_sphere(rings=1), "rings must be an integer >= 2"),
        (lambda: uv_sphere(segments=2), "segments must be an integer >= 3"),
        (lambda: uv_sphere(radius=0.0), "radius must be positive"),
        (lambda: icosphere(radius=-1.0), "radius must be positive"),
        (lambda: icosphere(center=(0.0, 0.0)), "center must be 3 finite numbers"),
        (lambda: icosphere(level=1.5), "level must be an integer >= 0"),
        (lambda: icosphere(level=-1), "level must be an integer >= 0"),
        (lambda: rotate((0.0, 0.0, 0.0), 10.0), "non-zero finite vector"),
        (lambda: scale((1.0, 2.0)), "a number or 3 numbers"),
        (lambda: translate((1.0, 2.0)), "expected 3 numbers"),
        (lambda: look_at_matrix((0, 0, 0), (0, 1, 0), (0, 1, 0)), "parallel"),
        (lambda: concatenate([]), "at least one mesh"),
        (lambda: concatenate([rectangle(), "box"]), "item 1 is a str"),
    ],
)
def test_bad_input_raises_value_error_naming_the_problem(call, match):
    with pytest.raises(ValueError, match=match):
        call()


# ----------------------------------------------------------------------------------
# Mitsuba: rectangle, cube and the to_world helpers
# ----------------------------------------------------------------------------------

UNIT_AXIS = np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)
MITSUBA_TO_WORLD = translate((0.5, -1.0, 2.0)) @ rotate(UNIT_AXIS, 40.0) @ scale((1.5, 0.5, 2.0))


def _mitsuba_transform(m):
    return mi.ScalarTransform4f(m.tolist())


def test_to_world_helpers_match_mitsuba(mitsuba_scalar):
    T = mi.ScalarTransform4f
    pairs = [
        (translate((1.0, -2.0, 3.0)), T().translate([1.0, -2.0, 3.0])),
        (scale((2.0, 3.0, -1.0)), T().scale([2.0, 3.0, -1.0])),
        (scale(0.5), T().scale(0.5)),
        (rotate((1.0, 2.0, 3.0), 40.0), T().rotate((np.array([1.0, 2.0, 3.0]) / math.sqrt(14.0)).tolist(), 40.0)),
        (rotate((0.0, 1.0, 0.0), -65.0), T().rotate([0.0, 1.0, 0.0], -65.0)),
        (look_at_matrix((1.0, 2.0, 3.0), (0.0, 0.5, -1.0), (0.0, 0.0, 1.0)), T().look_at(origin=[1.0, 2.0, 3.0], target=[0.0, 0.5, -1.0], up=[0.0, 0.0, 1.0])),
        (MITSUBA_TO_WORLD, T().translate([0.5, -1.0, 2.0]) @ T().rotate(UNIT_AXIS.tolist(), 40.0) @ T().scale([1.5, 0.5, 2.0])),
    ]
    for ours, theirs in pairs:
        np.testing.assert_allclose(ours, np.array(theirs.matrix), atol=2e-7)


def _mitsuba_mesh(shape):
    params = mi.traverse(shape)
    v = np.array(params["vertex_positions"], dtype=np.float64).reshape(-1, 3)
    f = np.array(params["faces"], dtype=np.int64).reshape(-1, 3)
    vn = np.array(params["vertex_normals"], dtype=np.float64).reshape(-1, 3)
    return v, f, vn


def _assert_same_points(p, q, atol):
    """The two point sets coincide (every point of each has a partner in the other)."""
    d = np.linalg.norm(np.asarray(p)[:, None] - np.asarray(q)[None], axis=-1)
    assert d.min(axis=1).max() < atol and d.min(axis=0).max() < atol


def _sides(vertices, faces, normals, atol=1e-4):
    """Group triangles by face normal: a list of (normal, corner points of its triangles)."""
    sides = []
    for tri, n in zip(faces, normals):
        for normal, points in sides:
            if np.linalg.norm(normal - n) < atol:
                points.extend(vertices[tri])
                break
        else:
            sides.append((n, list(vertices[tri])))
    return sides


def _assert_same_sides(a, b, atol=1e-4):
    assert len(a) == len(b)
    for n, points in a:
        partners = [q for m, q in b if np.linalg.norm(m - n) < atol]
        assert len(partners) == 1, f"no unique side with normal {n}"
        _assert_same_points(points, partners[0], atol)


@pytest.mark.parametrize("to_world", [None, "scaled"])
def test_box_matches_mitsuba_cube(mitsuba_scalar, to_world):
    m = None if to_world is None else MITSUBA_TO_WORLD
    props = {"type": "cube"} if m is None else {"type": "cube", "to_world": _mitsuba_transform(m)}
    shape = mi.load_dict(props)
    mv, mf, mvn = _mitsuba_mesh(shape)
    ours = box(m)
    assert (ours.num_vertices, ours.num_faces) == (len(mv), len(mf)) == (24, 12)
    # Same set of vertices.
    _assert_same_points(ours.vertices, mv, atol=1e-5)
    # Same outward face normals, each with the same corners.
    our_n = np.asarray(face_normals(ours.vertices, ours.faces)[0])
    their_n = np.asarray(face_normals(mv, mf)[0])
    _assert_same_sides(_sides(ours.vertices, ours.faces, our_n), _sides(mv, mf, their_n))
    # Same (flat) vertex normals at matching vertices.
    d = np.linalg.norm(ours.vertices[:, None] - mv[None], axis=-1) + np.linalg.norm(ours.normals[:, None] - mvn[None], axis=-1)
    assert np.all(d.min(axis=1) < 1e-5)
    np.testing.assert_allclose(np.asarray(face_normals(ours.vertices, ours.faces)[1]).sum(), shape.surface_area(), rtol=1e-5)


def test_box_under_a_reflection_keeps_outward_faces_where_mitsuba_does_not(mitsuba_scalar):
    """Mitsuba maps a cube's vertex normals by the inverse transpose (outward) but keeps
    its winding, so under a reflection its faces turn inward; ``Mesh.transformed``
    flips the winding so faces stay outward. The Mitsuba bridge must account for this."""
    m = TRANSFORMS["rotated_mirror"]
    mv, mf, mvn = _mitsuba_mesh(mi.load_dict({"type": "cube", "to_world": _mitsuba_transform(m)}))
    ours = box(m)
    our_n = np.asarray(face_normals(ours.vertices, ours.faces)[0])
    their_n = np.asarray(face_normals(mv, mf)[0])
    _assert_same_sides(_sides(ours.vertices, ours.faces, our_n), _sides(mv, mf, -their_n))
    centre = m[:3, 3]
    assert np.all(np.sum(our_n * (ours.vertices[ours.faces].mean(axis=1) - centre), axis=1) > 0)
    # Mitsuba's shading normals agree with ours (both outward).
    d = np.linalg.norm(ours.vertices[:, None] - mv[None], axis=-1) + np.linalg.norm(ours.normals[:, None] - mvn[None], axis=-1)
    assert np.all(d.min(axis=1) < 1e-5)


@pytest.mark.parametrize("to_world", [None, "scaled", "rotated_mirror"])
def test_rectangle_matches_mitsuba(mitsuba_scalar, to_world):
    """Mitsuba's rectangle is analytic; its corners are sample_position at uv in {0, 1}^2
    and its normal is that of every position sample."""
    m = {None: None, "scaled": MITSUBA_TO_WORLD, "rotated_mirror": TRANSFORMS["rotated_mirror"]}[to_world]
    props = {"type": "rectangle"} if m is None else {"type": "rectangle", "to_world": _mitsuba_transform(m)}
    shape = mi.load_dict(props)
    samples = [shape.sample_position(0.0, mi.Point2f(u, v)) for u, v in ((0, 0), (1, 0), (1, 1), (0, 1))]
    corners = np.array([np.array(s.p, dtype=np.float64) for s in samples])
    normal = np.array(samples[0].n, dtype=np.float64)
    ours = rectangle(m)
    np.testing.assert_allclose(ours.vertices, corners, atol=1e-5)  # same corners, same order
    n, area = face_normals(ours.vertices, ours.faces)
    np.testing.assert_allclose(np.asarray(n), [normal, normal], atol=1e-6)
    np.testing.assert_allclose(ours.normals, np.tile(normal, (4, 1)), atol=1e-6)
    np.testing.assert_allclose(float(np.sum(area)), shape.surface_area(), rtol=1e-5)


@pytest.mark.parametrize("k", [2, 5])
def test_subdivided_rectangle_is_the_same_square(k):
    """A k x k grid covers [-1, 1]^2 exactly (area 4), outward (+z), with shared vertices."""
    m = rectangle(resolution=k)
    assert m.num_vertices == (k + 1) ** 2 and m.num_faces == 2 * k * k
    n, area = (np.asarray(a) for a in face_normals(m.vertices, m.faces))
    np.testing.assert_allclose(n, np.tile([0.0, 0.0, 1.0], (2 * k * k, 1)), atol=1e-15)
    assert np.isclose(area.sum(), 4.0) and np.allclose(area, 4.0 / (2 * k * k))
    assert np.abs(m.vertices).max() == 1.0
    np.testing.assert_allclose(m.normals, np.tile([0.0, 0.0, 1.0], (m.num_vertices, 1)), atol=1e-15)


@pytest.mark.parametrize("n", [1, 3, 8])
def test_geodesic_sphere_is_closed_outward_on_the_sphere(n):
    m = g.geodesic_sphere(CENTER, RADIUS, frequency=n)
    assert m.num_faces == 20 * n * n and m.num_vertices == 10 * n * n + 2  # closed: V - E + F = 2
    np.testing.assert_allclose(np.linalg.norm(m.vertices - CENTER, axis=1), RADIUS, rtol=1e-14)
    fn, _ = g.face_normals(m.vertices, m.faces)
    centroid = m.vertices[m.faces].mean(axis=1)
    assert np.all(np.sum(np.asarray(fn) * (centroid - CENTER), axis=1) > 0)
    edges = np.sort(np.concatenate([m.faces[:, [0, 1]], m.faces[:, [1, 2]], m.faces[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert np.all(counts == 2)
