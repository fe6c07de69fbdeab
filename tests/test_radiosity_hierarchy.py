"""Hierarchical radiosity: the link operator, the furnace, exposure, gradients, fits, bad input.

References: the operator expanded by hand from its links (each leaf gathers what
its ancestors' links carry, each link's source is the area-weighted mean of its
leaves); the furnace's closed form ``L = L_e / (1 - rho)``; a box's footprint
area; float64 central differences; the reflectances a target was rendered with;
the Collatz-Wielandt bound in a closed room with ``rho = 1`` (singular).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import radiosity as rad
from diffshade.radiosity import _hierarchy as H
from diffshade.scene.mesh import box, scale, translate

from test_radiosity_render import _furnace


def _room_with_a_box(width=16):
    """A closed room lit from its ceiling, with a 0.6-wide box standing through its floor (5 cm below it)."""
    outside = box(scale(1.0))
    room = ds.geometry.Mesh(outside.vertices, np.asarray(outside.faces)[:, ::-1])  # normals inward
    block = box(translate((0.0, -0.75, 0.0)) @ scale((0.3, 0.3, 0.3)))
    camera = ds.Camera.look_at((0.0, 0.0, 0.9), (0.0, -0.3, -1.0), (0.0, 1.0, 0.0), fov=80.0, width=width, height=width)
    quad = np.array([[-0.3, 0.99, -0.3], [0.3, 0.99, -0.3], [0.3, 0.99, 0.3], [-0.3, 0.99, 0.3]])  # facing down
    light = ds.AreaLight(quad, 5.0, shape="lamp")
    lamp = ds.geometry.Mesh(quad, np.array([[0, 1, 2], [0, 2, 3]]))
    shapes = [ds.Shape(room, ds.lambertian(0.6), name="room"), ds.Shape(block, ds.lambertian(0.5), name="block"),
              ds.Shape(lamp, ds.lambertian(0.0), name="lamp")]
    return ds.Scene(camera, shapes, [light])




@pytest.fixture(scope="module")
def small():
    """The furnace's room with a coarse hierarchy: a few hundred leaves."""
    scene = _furnace(0.5)
    return scene, H.scene_hierarchy(scene, eps=0.05, elements=400)


def _leaves_under(h, e):
    if h.children[e, 0] < 0:
        return [int(h.leaf_of[e])]
    return [leaf for c in h.children[e] for leaf in _leaves_under(h, c)]


def _by_hand(h, receiver, source, factor):
    """The operator of links ``receiver <- source``: each leaf under a receiver gathers the source's exposed-area mean."""
    out = np.zeros((h.count, h.count))
    weight = h.areas[h.leaves] * np.where(np.isnan(h.exposure), 1.0, h.exposure)
    for p, q, f in zip(receiver, source, factor):
        sources = _leaves_under(h, q)
        w = weight[sources] / weight[sources].sum()
        for leaf in _leaves_under(h, p):
            out[leaf, sources] += f * w
    return out


def test_operator_is_its_links_pushed_to_the_leaves_and_pulled_from_them(small):
    _, h = small
    with jax.enable_x64(True):
        op = H.hierarchical_operator(h, jnp.float64)
        dense = np.asarray(op @ jnp.eye(h.count))
        dense_t = np.asarray(op.T @ jnp.eye(h.count))
    by_hand = _by_hand(h, h.receiver, h.source, h.factor)
    assert h.links > h.count  # a hierarchy, not one link per leaf
    np.testing.assert_allclose(dense, by_hand, rtol=0, atol=1e-15)
    np.testing.assert_allclose(dense_t, by_hand.T, rtol=0, atol=1e-15)


def test_regathered_rows_are_each_leaf_centroid_gathering_the_elements(small):
    """The solve's operator: a wholly exposed leaf's row is its centroid's gather links; in a closed box they sum to 1.

    References: the links expanded by hand (as above); a point inside a closed
    convex room sees all of it, so its point-to-element factors sum to 1 (exact
    contour integrals, nothing to block); the other rows are the hierarchy's.
    """
    scene, h = small
    kd = np.full((h.count, 3), 0.5)
    with jax.enable_x64(True):
        op = H.regathered_operator(h, kd, h.element_estimate, h.eps * h.b_ref, jnp.float64)
        dense = np.asarray(op @ jnp.eye(h.count))
        dense_t = np.asarray(op.T @ jnp.eye(h.count))
    whole = h.exposure >= 1.0
    assert whole.all()  # nothing encloses any part of an empty room
    x = h.corners[h.leaves].mean(axis=1)
    rows, els, vals = H.gather_links(h, x, h.normals[h.leaves], kd, h.element_estimate, h.eps * h.b_ref)
    np.testing.assert_allclose(dense, _by_hand(h, h.leaves[rows], els, vals), rtol=0, atol=1e-14)
    np.testing.assert_allclose(dense_t, dense.T, rtol=0, atol=1e-14)
    np.testing.assert_allclose(dense.sum(axis=1), 1.0, atol=1e-6)


def test_the_gather_is_continuous_across_a_leaf_border_and_into_a_concave_corner(small):
    """Gathering a smooth field over the elements: the same on both sides of two leaves' shared edge, and towards a corner.

    References: continuity (each side's links are exact point-to-polygon
    factors, so a border point's value is the limit from either leaf); a point
    inside a closed room sees all of it (factors summing to 1); at the corner
    where three walls meet, the value approaches the corner's as the point does
    (the difference shrinks with the distance, no jump), and is finite there.
    """
    from diffshade.radiosity._render import _gather_points

    _, h = small
    B = (1.0 + h.corners.mean(axis=1) @ np.array([0.3, 0.5, 0.7]))[:, None] * np.ones(3)
    bound = 1e-3 * h.b_ref  # finer than the hierarchy's own: links down to the leaves near the point

    def gathered(x, normal):
        rows, els, vals = H.gather_links(h, x, np.tile(normal, (len(x), 1)), np.ones(3), B, bound)
        E, F = np.zeros(len(x)), np.zeros(len(x))
        np.add.at(E, rows, vals * B[els, 0])
        np.add.at(F, rows, vals)
        return E, F

    back = h.leaves[np.abs(h.normals[h.leaves][:, 2] - 1.0) < 1e-9]  # the wall z = -1, facing +z
    edges = {}
    for e in back:
        for k in range(3):
            mid = 0.5 * (h.corners[e][k] + h.corners[e][(k + 1) % 3])
            edges.setdefault(tuple(np.round(mid, 9)), []).append(e)
    (mid, (e1, e2)), *_ = [(np.array(m), v) for m, v in edges.items() if len(v) == 2]
    sides = np.stack([mid + 1e-7 * (h.corners[e].mean(axis=0) - mid) for e in (e1, e2)] + [mid])
    E, F = gathered(sides, [0.0, 0.0, 1.0])
    np.testing.assert_allclose(F, 1.0, atol=1e-6)
    np.testing.assert_allclose(E, E[2], rtol=1e-6)
    toward = np.array([[-1.0 + d, -1.0 + d, -1.0] for d in (0.0, 1e-2, 1e-3)])
    x = _gather_points(toward, np.tile(h.corners[back[0]].mean(axis=0), (3, 1)), h.roots.vertices)
    E, F = gathered(x, [0.0, 0.0, 1.0])
    assert np.isfinite(E).all()
    np.testing.assert_allclose(F, 1.0, atol=1e-6)
    assert abs(E[2] - E[0]) < 0.3 * abs(E[1] - E[0])


def test_hierarchical_furnace_shows_the_closed_form():
    """A closed room: every leaf's links see the whole room once, so B = W / (1 - rho) to the quadrature's accuracy."""
    scene = _furnace(0.7)
    image = np.asarray(ds.render(scene, method="radiosity", hierarchical=True, count=800, eps=0.02,
                                 dtype=np.float64))
    expected = 2.0 / (1.0 - 0.7)
    # the links' factors are quadratures good to ~1e-4; amplified by 1 / (1 - rho) = 3.3
    np.testing.assert_allclose(image, expected, rtol=2e-3)
    flat = np.asarray(ds.render(scene, method="radiosity", shading="flat", hierarchical=True, count=800, eps=0.02,
                                dtype=np.float64))
    np.testing.assert_allclose(flat, expected, rtol=2e-3)


def test_exposure_finds_the_floor_under_a_box_and_the_box_below_the_floor():
    scene = _room_with_a_box()
    h = H.scene_hierarchy(scene, eps=0.02, elements=3000)
    names = [s.name for s in scene.shapes]
    shape = h.roots.shape[h.root[h.leaves]]
    area = h.areas[h.leaves]
    floor = (shape == names.index("room")) & (h.normals[h.leaves][:, 1] > 0.5)
    exposed_floor = float((area * h.exposure)[floor].sum())
    # the floor is 2 x 2; the box covers 0.6 x 0.6 of it
    assert exposed_floor == pytest.approx(4.0 - 0.36, rel=0.02)
    # the box's sides reach 5 cm below the floor: of their 0.6 x 0.6 each, 0.6 x 0.05 is hidden
    side = (shape == names.index("block")) & (np.abs(h.normals[h.leaves][:, 1]) < 0.5)
    hidden = float((area * (1.0 - h.exposure))[side].sum())
    assert hidden == pytest.approx(4 * 0.6 * 0.05, rel=0.25)


@pytest.fixture(scope="module")
def boxed():
    scene = _room_with_a_box()
    # Jacobi to 1e-12: a finite difference of a solve stopped at 1e-6 differs by ~tol / h
    return scene, rad.prepare(scene, hierarchical=True, count=3000, eps=0.02, tol=1e-12, dtype=np.float64)


def test_hierarchical_gradient_matches_finite_differences(boxed):
    scene, renderer = boxed
    k = [s.name for s in scene.shapes].index("block")
    weights = jnp.asarray(np.random.default_rng(0).uniform(0.0, 1.0, (16, 16, 3)))

    def loss(kd):
        params = eqx.tree_at(lambda p: p.materials[k].kd, scene.params, kd)
        return jnp.sum(renderer(params) * weights)

    with jax.enable_x64(True):
        kd0 = jnp.asarray(scene.shapes[k].material.kd, dtype=jnp.float64)
        g = np.asarray(jax.grad(loss)(kd0))
        h = 1e-6
        fd = np.array([(float(loss(kd0 + h * e)) - float(loss(kd0 - h * e))) / (2 * h) for e in np.eye(3)])
        # the implicit gradient of a solve converged to 1e-12, against O(h^2) central differences
        np.testing.assert_allclose(g, fd, rtol=1e-6)
        assert np.all(np.abs(g) > 0)


def test_hierarchical_fit_recovers_reflectances_from_its_own_render(boxed):
    """The hierarchy is refined for the scene it is prepared from (its B estimates), so the target is rendered
    by the hierarchy the fit will build: the start scene's, with the true reflectances."""
    scene, _ = boxed
    start = scene.with_material("room", ds.lambertian(0.3)).with_material("block", ds.lambertian(0.3))
    options = {"hierarchical": True, "count": 3000, "eps": 0.02, "tol": 1e-12}
    target = np.asarray(rad.prepare(start, dtype=np.float64, **options)(scene.params))
    r = ds.fit(start, target, ["room.kd", "block.kd"], method="radiosity", dtype=np.float64, method_options=options)
    # noise-free, the same hierarchy (the geometry stage is seeded): exact up to LM's tolerance
    np.testing.assert_allclose(r.params["room.kd"], 0.6, rtol=1e-5)
    np.testing.assert_allclose(r.params["block.kd"], 0.5, rtol=1e-5)


def test_a_closed_room_with_rho_one_is_singular_by_the_contraction_bound(small):
    scene, h = small
    with jax.enable_x64(True):
        op = H.hierarchical_operator(h, jnp.float64)
        rho = jnp.ones((h.count, 3))
        W = jnp.ones((h.count, 3))
        with pytest.raises(ValueError, match="spectral-radius bound"):
            rad.solve(op, rho, W, method="jacobi")
        with pytest.raises(ValueError, match="needs the form factors as an"):
            rad.solve(op, 0.5 * rho, W, method="direct")
        q = float(np.max(np.asarray(op.contraction(0.5 * rho))))
    assert q == pytest.approx(0.5, rel=5e-3)  # rows sum to 1 in a closed room: the bound is rho


def test_hierarchical_bad_options():
    scene = _furnace(0.5)
    for bad, match in (({"size": 0.1}, "size= is the uniform"), ({"form_factors": "contour"}, "form_factors="),
                       ({"samples": 4}, "samples="), ({"solver": "direct"}, "needs a dense"),
                       ({"eps": 0.0}, "eps must be"), ({"eps": 2.0}, "eps must be"),
                       ({"gather": False}, "cannot be\n?.*interpolated|T-joints")):
        with pytest.raises(ValueError, match=match):
            rad.prepare(scene, hierarchical=True, **bad)
    with pytest.raises(ValueError, match="eps= is hierarchical"):
        rad.prepare(scene, eps=0.01)
    with pytest.raises(TypeError, match="rtol="):
        ds.render(scene, method="radiosity", hierarchical=True, rtol=0.05)
