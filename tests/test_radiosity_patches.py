"""Radiosity patches (diffshade/radiosity/_patches.py): subdivision, welding, locate, vertex averages.

References are independent of the code under test: closed-form counts
(an ``m x m`` split of a rectangle's two triangles has ``(m + 1)^2`` welded
vertices, a closed box ``6 m^2 + 2`` by Euler's formula), areas of the source
meshes, points rebuilt from barycentrics, brute-force loops, and a grid search
for the patch count.
"""

from __future__ import annotations

import math
import warnings

import jax
import jax.numpy as jnp
import mitsuba as mi
import numpy as np
import pytest

import diffshade
from diffshade._numerics import safe_normalize, safe_unit3
from diffshade.scene import Shape
from diffshade.scene.materials import lambertian
from diffshade.scene.mesh import Mesh, box, icosphere, rectangle, scale, translate
from diffshade.radiosity._patches import locate, make_patches, vertex_average


def _area(mesh):
    tri = mesh.vertices[mesh.faces]
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


@pytest.fixture(scope="module")
def cornell():
    previous = mi.variant()
    mi.set_variant("scalar_rgb")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the Cornell box's Gaussian film filter
        scene = diffshade.load(mi.cornell_box())
    if previous is not None and previous != "scalar_rgb":
        mi.set_variant(previous)
    return scene


# ----------------------------------------------------------------------------------
# subdivision
# ----------------------------------------------------------------------------------


@pytest.mark.parametrize("m", [1, 2, 5])
def test_rectangle_split_by_size(m):
    # Mitsuba's rectangle: two right triangles with legs 2, so size = 2 / m gives level m,
    # m^2 patches per triangle with legs 2 / m, and (m + 1)^2 distinct grid points.
    p = make_patches([rectangle()], size=2.0 / m)
    assert p.count == 2 * m * m
    assert p.m.tolist() == [m]
    assert p.vertices.shape[0] == (m + 1) ** 2
    legs = np.sort(np.linalg.norm(p.corners - np.roll(p.corners, -1, axis=1), axis=2), axis=1)[:, :2]
    np.testing.assert_allclose(legs, 2.0 / m, rtol=1e-12)
    np.testing.assert_allclose(p.areas, 2.0 / m**2, rtol=1e-12)  # (2/m)^2 / 2
    np.testing.assert_allclose(p.normals, np.tile([0.0, 0.0, 1.0], (p.count, 1)), atol=1e-15)


def test_patches_are_counter_clockwise_and_cover_the_mesh(cornell):
    p = make_patches(cornell, count=500)
    # every patch's winding normal is the face normal (counter-clockwise seen from the front)
    c = p.corners
    n = np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0])
    np.testing.assert_allclose(n / np.linalg.norm(n, axis=1, keepdims=True), p.normals, atol=1e-12)
    np.testing.assert_allclose(p.corners, p.vertices[p.vertex_index], atol=0.0)
    np.testing.assert_allclose(p.centroids, c.mean(axis=1), atol=1e-15)
    # areas add up to the meshes' (rounding only: 1e-12 relative)
    for k, shape in enumerate(cornell.shapes):
        assert math.isclose(p.areas[p.shape == k].sum(), _area(shape.mesh).sum(), rel_tol=1e-12)
        # a level-m split of a face has m^2 patches of equal area A_face / m^2
        m = int(p.m[k])
        sel = p.shape == k
        np.testing.assert_allclose(p.areas[sel], _area(shape.mesh)[p.face[sel]] / m**2, rtol=1e-9)


def test_welding_within_shapes_only():
    # a smooth closed surface (an icosphere: neighbouring faces turn by ~12 degrees, under
    # the 30 degree crease angle) split at level m: F = 20 4^L m^2 triangles and, once the
    # copies of each corner and edge point are welded, V = F / 2 + 2 (Euler, genus 0)
    m = 2
    sphere = icosphere(level=1)
    p = make_patches([sphere], size=0.5 * float(np.mean(np.linalg.norm(np.diff(sphere.vertices[sphere.faces][:, :2], axis=1), axis=-1))))
    assert p.count == sphere.num_faces * int(p.m[0]) ** 2
    assert p.vertices.shape[0] == p.count // 2 + 2
    edges = np.sort(np.concatenate([p.vertex_index[:, [0, 1]], p.vertex_index[:, [1, 2]], p.vertex_index[:, [2, 0]]]), axis=1)
    _, uses = np.unique(edges, axis=0, return_counts=True)
    assert np.all(uses == 2)  # closed and conforming: every edge has exactly two patches
    # a box's edges are creases (90 degrees): each side keeps its own (m + 1)^2 grid vertices,
    # so interpolated radiosity cannot bleed round a corner; inside a side the grid is conforming
    m = 3
    b = make_patches([box()], size=2.0 / m)
    assert b.count == 12 * m * m
    assert b.vertices.shape[0] == 6 * (m + 1) ** 2
    for side in range(6):
        tri = b.vertex_index[np.isin(b.face, [2 * side, 2 * side + 1])]
        e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
        _, uses = np.unique(e, axis=0, return_counts=True)
        assert np.sum(uses == 1) == 4 * m and np.all(uses <= 2)  # only the side's boundary is open
    # two rectangles sharing an edge but as separate shapes keep separate vertices
    left, right = rectangle(), rectangle(translate([2.0, 0.0, 0.0]))
    q = make_patches([left, right], size=1.0)
    assert q.vertices.shape[0] == 2 * 3**2
    assert set(q.vertex_index[q.shape == 0].ravel()).isdisjoint(q.vertex_index[q.shape == 1].ravel())


def test_count_is_the_closest_achievable(cornell):
    # Independent reference: scan a fine grid of global sizes, each giving levels
    # m_s = max(1, round(l_s / size)); the bisection must do at least as well.
    faces = np.array([s.mesh.num_faces for s in cornell.shapes])
    lengths = np.array([math.sqrt(2.0 * _area(s.mesh).mean()) for s in cornell.shapes])
    sizes = np.geomspace(1e-3, 10.0, 20001)
    totals = np.array([int(np.sum(faces * np.maximum(1, np.round(lengths / s)) ** 2)) for s in sizes])
    for count in (100, 1000, 4000):
        p = make_patches(cornell, count=count)
        assert abs(p.count - count) <= np.min(np.abs(totals - count))
        assert p.count == int(np.sum(faces * p.m**2))
    # count below the number of faces: one patch per face, with a warning
    with pytest.warns(UserWarning, match="below the number of faces"):
        p = make_patches(cornell, count=3)
    assert p.count == faces.sum()


def test_default_count(cornell):
    p = make_patches(cornell)
    q = make_patches(cornell, count=1000)
    assert p.count == q.count


def test_degenerate_faces_dropped_with_a_warning():
    v = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [2.0, 0.0, 0.0]])
    mesh = Mesh(v, np.array([[0, 1, 2], [0, 1, 3]]))  # the second face is a line: zero area
    with pytest.warns(UserWarning, match=r"shape 0 \('flat'\): dropped 1 degenerate"):
        p = make_patches([Shape(mesh, lambertian(0.5), name="flat")], size=0.5)
    assert np.all(p.face == 0)
    assert p.count == 4  # level round(1 / 0.5) = 2 on the one good face
    # a pixel on the dropped face locates to nothing
    patch, bary = locate(p, np.array([0]), np.array([1]), np.array([[0.2, 0.3, 0.5]]))
    assert patch.tolist() == [-1]
    np.testing.assert_array_equal(bary, 0.0)


@pytest.mark.parametrize(
    "kwargs, error, match",
    [
        ({"count": 0}, ValueError, "make_patches: count must be an integer >= 1, got 0"),
        ({"count": -5}, ValueError, "make_patches: count must be an integer >= 1, got -5"),
        ({"count": 2.5}, ValueError, "make_patches: count must be an integer >= 1, got 2.5"),
        ({"count": True}, ValueError, "make_patches: count must be an integer >= 1, got True"),
        ({"size": 0.0}, ValueError, "positive"),
        ({"size": -1.0}, ValueError, "positive"),
        ({"size": float("nan")}, ValueError, "positive"),
        ({"size": "big"}, TypeError, "size"),
        ({"size": 1.0, "count": 10}, ValueError, "not both"),
    ],
)
def test_bad_arguments(kwargs, error, match):
    with pytest.raises(error, match=match):
        make_patches([rectangle()], **kwargs)


def test_bad_scene():
    with pytest.raises(TypeError, match="Scene or a sequence"):
        make_patches("cornell")
    with pytest.raises(TypeError, match="shape 1 is a int"):
        make_patches([rectangle(), 3])
    with pytest.raises(ValueError, match="no shapes"):
        make_patches([])


# ----------------------------------------------------------------------------------
# locate
# ----------------------------------------------------------------------------------


def _random_points_in_patches(p, rng, k):
    """k random (patch, sub-barycentrics) and their world points."""
    patch = rng.integers(0, p.count, k)
    w = rng.dirichlet([1.0, 1.0, 1.0], size=k)
    return patch, w, np.einsum("pk,pkc->pc", w, p.corners[patch])


def _face_bary(p, meshes, patch, points):
    """Barycentrics of ``points`` in the patches' source faces, solved from the source vertices."""
    out = np.zeros((patch.size, 3))
    for r, (pi, x) in enumerate(zip(patch, points)):
        mesh = meshes[p.shape[pi]]
        a, b, c = mesh.vertices[mesh.faces[p.face[pi]]]
        # x = a + u (b - a) + v (c - a): least squares on the (planar) face
        uv = np.linalg.lstsq(np.stack([b - a, c - a], axis=1), x - a, rcond=None)[0]
        out[r] = [1.0 - uv.sum(), uv[0], uv[1]]
    return out


@pytest.mark.parametrize("use_jax", [False, True])
def test_locate_is_exact(use_jax):
    meshes = [rectangle(scale([1.0, 0.5, 1.0])), box(translate([3.0, 0.0, 0.0])), rectangle(translate([0.0, 0.0, 2.0]))]
    p = make_patches(meshes, size=0.3)
    rng = np.random.default_rng(5)
    patch, w, x = _random_points_in_patches(p, rng, 400)
    bary = _face_bary(p, meshes, patch, x)
    args = (p.shape, p.face)
    shape_index, face_index = (a[patch] for a in args)
    if use_jax:
        with jax.enable_x64(True):
            got, sub = locate(p, jnp.asarray(shape_index), jnp.asarray(face_index), jnp.asarray(bary))
            got, sub = np.asarray(got), np.asarray(sub)
    else:
        got, sub = locate(p, shape_index, face_index, bary)
    # random interior points are in exactly one patch, and its barycentrics rebuild the point
    np.testing.assert_array_equal(got, patch)
    np.testing.assert_allclose(sub, w, atol=1e-9)  # the lstsq solve above loses ~1e-13 at most
    np.testing.assert_allclose(np.einsum("pk,pkc->pc", sub, p.corners[got]), x, atol=1e-12)


def test_locate_on_boundaries_and_concatenated_faces():
    meshes = [rectangle(), box(translate([3.0, 0.0, 0.0]))]
    p = make_patches(meshes, size=0.25)  # levels 8 and 4
    rng = np.random.default_rng(1)
    # points on the grid lines (edges and corners of patches) of shape 1's faces
    F = meshes[1].num_faces
    m = int(p.m[1])
    a, b = rng.integers(0, m + 1, 300), rng.integers(0, m + 1, 300)
    keep = a + b <= m
    a, b = a[keep], b[keep]
    t = rng.random(a.size) * 0.999
    along = rng.integers(0, 2, a.size)  # move along a grid line from the grid point
    u = (a + np.where(along == 0, t, 0.0) * (a + b < m)) / m
    v = (b + np.where(along == 1, t, 0.0) * (a + b < m)) / m
    bary = np.stack([1.0 - u - v, u, v], axis=1)
    face = rng.integers(0, F, a.size)
    flat = p.face_offsets[1] + face  # index into all shapes' faces (GBuffer.face_id)
    got, sub = locate(p, None, flat, bary)
    assert np.all(got >= 0)
    assert np.all(p.shape[got] == 1) and np.all(p.face[got] == face)
    corners = meshes[1].vertices[meshes[1].faces[face]]
    x = np.einsum("pk,pkc->pc", bary, corners)
    np.testing.assert_allclose(np.einsum("pk,pkc->pc", sub, p.corners[got]), x, atol=1e-12)
    assert np.all(sub >= -1e-12)  # inside (or on the edge of) the patch found
    # misses (face id -1) give -1
    got, _ = locate(p, None, np.array([-1, 0]), np.array([[1.0, 0.0, 0.0]] * 2))
    assert got.tolist() == [-1, 0]


def test_locate_bad_indices():
    p = make_patches([rectangle()], size=1.0)
    with pytest.raises(ValueError, match="shape index"):
        locate(p, np.array([1]), np.array([0]), np.array([[1.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="face index 2 is out of range for shape 0"):
        locate(p, np.array([0]), np.array([2]), np.array([[1.0, 0.0, 0.0]]))
    with pytest.raises(ValueError, match="trailing axis of 3"):
        locate(p, np.array([0]), np.array([0]), np.array([[1.0, 0.0]]))


# ----------------------------------------------------------------------------------
# vertex_average
# ----------------------------------------------------------------------------------


def test_vertex_average_matches_brute_force():
    meshes = [rectangle(scale([1.0, 0.4, 1.0])), box(translate([3.0, 0.0, 0.0]))]
    p = make_patches(meshes, size=0.5)
    rng = np.random.default_rng(2)
    values = rng.random((p.count, 3))
    expected = np.zeros((p.vertices.shape[0], 3))
    weight = np.zeros(p.vertices.shape[0])
    for k in range(p.count):  # independent loop: each patch adds A_k values_k to its 3 corners
        for v in p.vertex_index[k]:
            expected[v] += p.areas[k] * values[k]
            weight[v] += p.areas[k]
    expected /= weight[:, None]
    np.testing.assert_allclose(vertex_average(p, values), expected, rtol=1e-13)
    with jax.enable_x64(True):
        got = np.asarray(vertex_average(p, jnp.asarray(values)))
    np.testing.assert_allclose(got, expected, rtol=1e-13)
    # constants stay constant (weights sum to 1)
    np.testing.assert_allclose(vertex_average(p, np.full(p.count, 0.7)), 0.7, rtol=1e-15)
    with pytest.raises(ValueError, match="leading axis"):
        vertex_average(p, values[:-1])


def test_vertex_average_reproduces_linear_fields_inside_a_uniform_grid():
    # Around an interior vertex of the uniform grid the six patches come in pairs
    # mirrored through the vertex, so the area-weighted mean of their centroids is
    # the vertex itself: a linear field sampled at centroids is exact there.
    p = make_patches([rectangle()], size=0.25)
    f = lambda x: 0.3 + x @ np.array([0.7, -1.1, 0.0])  # noqa: E731
    got = vertex_average(p, f(p.centroids))
    interior = np.all(np.abs(p.vertices[:, :2]) < 1.0 - 1e-9, axis=1)
    assert interior.sum() == 7 * 7
    np.testing.assert_allclose(got[interior], f(p.vertices[interior]), atol=1e-14)


def test_vertex_average_gradient():
    # linear map: d out[v] / d values[k] = A_k / sum of the areas around v, for k touching v
    p = make_patches([rectangle()], size=0.5)
    v = int(np.argmax(np.bincount(p.vertex_index.ravel())))  # an interior vertex
    with jax.enable_x64(True):
        grad = np.asarray(jax.grad(lambda x: vertex_average(p, x)[v])(jnp.ones(p.count)))
    touching = np.any(p.vertex_index == v, axis=1)
    expected = np.where(touching, p.areas, 0.0) / p.areas[touching].sum()
    np.testing.assert_allclose(grad, expected, rtol=1e-13, atol=1e-16)


# ----------------------------------------------------------------------------------
# _numerics.safe_unit3 (added for the form-factor kernels)
# ----------------------------------------------------------------------------------


def test_safe_unit3_at_zero_and_elsewhere():
    with jax.enable_x64(True):
        v = jnp.array([0.3, -1.2, 2.0])
        got = jnp.stack(safe_unit3(*v))
        np.testing.assert_allclose(got, safe_normalize(v), rtol=1e-15)
        # singular point: the zero vector gives zero, with a finite gradient
        zero = safe_unit3(jnp.array(0.0), jnp.array(0.0), jnp.array(0.0))
        assert all(float(c) == 0.0 for c in zero)
        g = jax.grad(lambda x: sum(safe_unit3(x[0], x[1], x[2])))(jnp.zeros(3))
        assert bool(jnp.all(jnp.isfinite(g)))
        # below the threshold (|v|^2 <= tiny^0.6) still zero and finite
        t = jnp.array([1e-200, 0.0, 0.0])
        assert float(safe_unit3(*t)[0]) == 0.0
        assert bool(jnp.all(jnp.isfinite(jax.grad(lambda x: safe_unit3(x[0], x[1], x[2])[0])(t))))
        # the gradient elsewhere is the unit vector's: d(x/|x|)/dx = (I - u u^T)/|x|
        gx = jax.jacobian(lambda x: jnp.stack(safe_unit3(x[0], x[1], x[2])))(v)
        u = v / jnp.linalg.norm(v)
        np.testing.assert_allclose(gx, (jnp.eye(3) - jnp.outer(u, u)) / jnp.linalg.norm(v), rtol=1e-12)
