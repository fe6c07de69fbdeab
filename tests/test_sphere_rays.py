"""Analytic spheres in the ray-query interface: ``closest_hit`` and ``occluded`` over a mesh and spheres, both back-ends.

References, independent of the code under test:

1. Closed forms of ray/sphere distances: through the centre from outside
   ``t = |o - c| - r``, from inside ``t = r - |o - c|`` (the exit point); a ray
   whose closest approach to the centre is ``h r`` at distance ``L`` along it
   (built that way here) hits at ``t = L - r sqrt(1 - h^2)``, tangent at ``t = L``.
2. Ray/plane distances of axis-aligned rectangles, written out here.
3. The two back-ends against each other (the JAX kernel in float64; Mitsuba's
   ``sphere`` shape and BVH in float32, with sphere distances recomputed in float64).

Tolerances. JAX: ``1e-12`` relative on far (1e4 away) and tiny (radius 1e-3)
spheres: the kernel's discriminant and roots keep ``t`` to a few ulps there
(measured 4e-16; the textbook discriminant ``b^2 - cc`` loses 9e-12 and 1e-11 on
these rays, near the silhouette). Mitsuba: which primitive a ray hits may differ
only within float32 rounding (relative ~1e-7) of a silhouette or an edge: at
most 0.1 % of the random rays (measured: none). Where both hit the same sphere
``t`` agrees to ``1e-9`` relative (both float64 from the same ray and sphere;
measured 2e-15); on the same triangle Mitsuba's own float32 ``t`` is within the
bound derived in tests/test_drjit_backend.py, ``8 eps32 (max |o| + t) / cos``
(``cos`` between the ray and the face normal; measured up to 9e-6 relative).
"""

from __future__ import annotations

import numpy as np
import pytest

from diffshade import geometry
from diffshade.visibility import JaxBackend, MitsubaBackend, ray_backend

BACKENDS = (JaxBackend, MitsubaBackend)
NO_MESH = (np.zeros((0, 3)), np.zeros((0, 3), np.int64))
EPS32 = float(np.finfo(np.float32).eps)


def _unit(v):
    v = np.asarray(v, np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def _quad(z, half=1.0):
    """The square ``|x|, |y| <= half`` in the plane ``z`` (two triangles), facing +z."""
    r = geometry.rectangle(geometry.translate((0.0, 0.0, z)) @ geometry.scale(half))
    return np.asarray(r.vertices), np.asarray(r.faces)


# ----------------------------------------------------------------------------
# Closed forms, case by case
# ----------------------------------------------------------------------------
CENTRES = np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, -10.0, 0.0]])
RADII = np.array([1.0, 0.5, 2.0])
Z = np.array([0.0, 0.0, 1.0])
# (origin, direction, tmax, expected t (inf: no hit), expected sphere, what)
CASES = [
    ((0.0, 0.0, 5.0), -Z, np.inf, 4.0, 0, "through the centre from outside: |o - c| - r"),
    ((0.0, 0.0, 0.25), -Z, np.inf, 1.25, 0, "from inside, toward the centre: the exit, r + |o - c|"),
    ((0.0, 0.0, 0.25), Z, np.inf, 0.75, 0, "from inside, away from the centre: the exit, r - |o - c|"),
    ((10.0, 0.0, 0.0), Z, np.inf, 0.5, 1, "from the centre: t = r"),
    ((0.0, 3.0, 5.0), -Z, np.inf, np.inf, -1, "a miss, passing 3 from the centre"),
    ((-5.0, 1.0, 0.0), (1.0, 0.0, 0.0), np.inf, 5.0, 0, "tangent (disc = 0 exactly): the tangent point"),
    ((0.0, 0.0, 5.0), -Z, 3.999, np.inf, -1, "the hit lies beyond tmax"),
    ((0.0, 0.0, 1.5), Z, np.inf, np.inf, -1, "the sphere lies behind the origin"),
    ((13.0, 0.0, 0.0), (1.0, 0.0, 0.0), np.inf, np.inf, -1, "a sphere behind the origin, on the ray's line"),
    ((0.0, -10.0, 5.0), -Z, np.inf, 3.0, 2, "the third sphere"),
]


@pytest.mark.parametrize("cls", BACKENDS, ids=lambda c: c.name)
def test_spheres_match_the_closed_forms(cls):
    o, d, tmax, t_ref, s_ref, what = (np.array(x) for x in zip(*CASES))
    rays = cls(*NO_MESH, spheres=(CENTRES, RADII))
    hits = rays.closest_hit(o, d, tmax)
    # Mitsuba's float32 test may take or miss the tangent ray; the float64 kernel takes it
    check = np.ones(len(CASES), bool) if cls is JaxBackend else ~np.char.startswith(what, "tangent")
    rtol = 1e-15 if cls is JaxBackend else 1e-12  # Mitsuba: float64 recomputed from float32-picked roots
    for k in np.flatnonzero(check):
        assert hits.sphere_id[k] == s_ref[k], what[k]
        np.testing.assert_allclose(hits.t[k], t_ref[k], rtol=rtol, err_msg=what[k])
    assert np.all(hits.face_id == -1) and not hits.barycentric.any()
    blocked = rays.occluded(o, d, tmax)
    np.testing.assert_array_equal(blocked[check], (s_ref >= 0)[check])


def _aimed_rays(centre, radius, distance, n, seed):
    """Rays passing ``h r`` (h in [0, 0.99]) from ``centre`` at ``distance`` along them, and ``t = L - r sqrt(1 - h^2)``."""
    rng = np.random.default_rng(seed)
    d = _unit(rng.normal(size=(n, 3)))
    side = _unit(np.cross(d, rng.normal(size=(n, 3))))  # perpendicular to d
    h = rng.uniform(0.0, 0.99, n)
    h[:4] = (0.0, 0.5, 0.9, 0.99)
    o = centre + (h * radius)[:, None] * side - distance * d
    return o, d, distance - radius * np.sqrt(1.0 - h * h)


@pytest.mark.parametrize(
    "centre, radius, distance",
    [((2.0, -1.0, 0.5), 1.0, 1e4), ((0.3, 0.2, -0.1), 1e-3, 10.0)],
    ids=["far sphere", "tiny sphere"],
)
def test_far_and_tiny_spheres_keep_float64_accuracy(centre, radius, distance):
    o, d, t_ref = _aimed_rays(np.array(centre), radius, distance, 200, seed=3)
    hits = JaxBackend(*NO_MESH, spheres=(np.array([centre]), np.array([radius]))).closest_hit(o, d)
    assert np.all(hits.sphere_id == 0)
    np.testing.assert_allclose(hits.t, t_ref, rtol=1e-12)


# ----------------------------------------------------------------------------
# Triangles and spheres together
# ----------------------------------------------------------------------------
def test_the_nearer_of_triangle_and_sphere_is_hit_and_a_tie_goes_to_the_triangle():
    v, f = _quad(0.0)
    centres = np.array([[0.0, 0.0, -3.0], [0.3, 0.1, -1.0]])
    radii = np.array([1.0, 1.0])  # the second touches the quad's plane at (0.3, 0.1, 0)
    # down onto the quad above both spheres; up into the first sphere below the quad;
    # exact ties (below); down onto the quad above the second sphere
    o = np.array([[0.2, 0.6, 5.0], [0.0, 0.0, -10.0], [0.3, 0.1, 5.0], [0.3, 0.1, -0.5], [0.7, -0.6, 3.0]])
    d = np.array([-Z, Z, -Z, Z, -Z])
    clear = [0, 1, 4]  # the rays without a tie
    for cls in BACKENDS:
        hits = cls(v, f, spheres=(centres, radii)).closest_hit(o, d)
        mesh_only = cls(v, f).closest_hit(o, d)
        np.testing.assert_allclose(hits.t[clear], [5.0, 6.0, 3.0], rtol=1e-6, err_msg=cls.name)
        np.testing.assert_array_equal(hits.sphere_id[clear], [-1, 0, -1], err_msg=cls.name)
        assert hits.face_id[0] >= 0 and hits.face_id[4] >= 0 and hits.face_id[1] == -1, cls.name
        assert not hits.barycentric[1].any(), cls.name
        # the triangle hits are the mesh-only back-end's (exactly so in the float64 kernel)
        rtol = 0.0 if cls is JaxBackend else 1e-6
        np.testing.assert_array_equal(hits.face_id[[0, 4]], mesh_only.face_id[[0, 4]], err_msg=cls.name)
        np.testing.assert_allclose(hits.t[[0, 4]], mesh_only.t[[0, 4]], rtol=rtol, err_msg=cls.name)
        np.testing.assert_allclose(hits.barycentric[[0, 4]], mesh_only.barycentric[[0, 4]], rtol=rtol, err_msg=cls.name)
    # Exact ties in the float64 kernel go to the triangle: down onto the second sphere's top,
    # which lies on the quad (t = 5 for both), and from inside it up to that point (t = 0.5).
    hits = JaxBackend(v, f, spheres=(centres, radii)).closest_hit(o, d)
    np.testing.assert_array_equal(hits.t[[2, 3]], [5.0, 0.5])
    np.testing.assert_array_equal(hits.sphere_id[[2, 3]], -1)
    assert np.all(hits.face_id[[2, 3]] >= 0)
    # without the quad, the same two rays hit the sphere at the same t
    alone = JaxBackend(*NO_MESH, spheres=(centres, radii)).closest_hit(o[2:4], d[2:4])
    np.testing.assert_array_equal(alone.t, [5.0, 0.5])
    np.testing.assert_array_equal(alone.sphere_id, [1, 1])


@pytest.mark.parametrize("cls", BACKENDS, ids=lambda c: c.name)
def test_occluded_sees_spheres_only_triangles_only_and_both(cls):
    quad = _quad(0.0, half=0.5)  # covers |x|, |y| <= 0.5 in z = 0
    spheres = (np.array([[2.0, 0.0, 0.0]]), np.array([0.5]))
    # down from z = 3 through: the quad, the sphere, neither
    o = np.array([[0.0, 0.0, 3.0], [2.0, 0.0, 3.0], [-2.0, 0.0, 3.0]])
    d = np.tile(-Z, (3, 1))
    tmax = np.full(3, 10.0)
    expect = {
        "spheres only": (NO_MESH, spheres, [False, True, False]),
        "triangles only": (quad, None, [True, False, False]),
        "both": (quad, spheres, [True, True, False]),
    }
    for what, (mesh, s, blocked) in expect.items():
        rays = cls(*mesh, spheres=s)
        np.testing.assert_array_equal(rays.occluded(o, d, tmax), blocked, err_msg=what)
        np.testing.assert_array_equal(rays.occluded(o, d, np.full(3, 2.0)), False, err_msg=what)  # short of both
        if s is None:  # mesh-only back-ends say "no sphere" everywhere
            np.testing.assert_array_equal(rays.closest_hit(o, d).sphere_id, -1, err_msg=what)


# ----------------------------------------------------------------------------
# The two back-ends agree on random rays
# ----------------------------------------------------------------------------
def _agreement_scene():
    floor = geometry.rectangle(geometry.translate((0.0, -1.0, 0.0)) @ geometry.rotate((1, 0, 0), -90.0) @ geometry.scale(3.0))
    wall = geometry.rectangle(geometry.translate((0.0, 0.0, -2.0)) @ geometry.scale(2.0))
    v = np.concatenate([floor.vertices, wall.vertices])
    f = np.concatenate([floor.faces, np.asarray(wall.faces) + len(floor.vertices)])
    centres = np.array([[0.0, 0.0, 0.0], [1.5, -0.5, 0.5], [-1.2, 0.3, -0.8]])
    radii = np.array([0.8, 0.5, 0.6])
    return v, f, (centres, radii)


def test_jax_and_mitsuba_agree_on_random_rays():
    v, f, spheres = _agreement_scene()
    rng = np.random.default_rng(7)
    n = 4000
    o = rng.uniform(-3.0, 3.0, size=(n, 3))
    d = _unit(rng.uniform(-2.0, 2.0, size=(n, 3)) - o)
    inside = np.linalg.norm(o[:, None] - spheres[0][None], axis=2) < spheres[1]
    assert inside.any(axis=1).sum() > 20  # some rays start inside a sphere: the exit point
    hits = {cls.name: cls(v, f, spheres=spheres).closest_hit(o, d) for cls in BACKENDS}
    a, b = hits["jax"], hits["mitsuba"]
    on_sphere, on_face = a.sphere_id >= 0, a.face_id >= 0
    assert on_sphere.sum() > 500 and on_face.sum() > 500 and (~on_sphere & ~on_face).sum() > 200
    same = (a.sphere_id == b.sphere_id) & (a.face_id == b.face_id)
    assert (~same).sum() <= n // 1000, f"{(~same).sum()} rays hit different primitives"  # float32 silhouettes
    s, t = same & on_sphere, same & on_face
    np.testing.assert_allclose(b.t[s], a.t[s], rtol=1e-9)  # both float64 from the same sphere
    tri = v[f[a.face_id[t]]]
    normal = _unit(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]))
    cos = np.abs(np.einsum("nc,nc->n", normal, d[t]))
    bound = 8.0 * EPS32 * (np.abs(o[t]).max(axis=1) + a.t[t]) / cos  # Mitsuba's float32 triangle t
    assert np.all(np.abs(b.t[t] - a.t[t]) <= bound), np.max(np.abs(b.t[t] - a.t[t]) / bound)
    assert np.all(np.isinf(b.t[same & ~on_sphere & ~on_face]))
    # shadow rays: blocked without a bound exactly where something is hit, and not short of the first hit
    t_first = np.where(np.isfinite(a.t), a.t, 1.0)
    for cls in BACKENDS:
        rays = cls(v, f, spheres=spheres)
        blocked = rays.occluded(o, d, np.inf)
        assert (blocked != np.isfinite(a.t)).sum() <= n // 1000, cls.name
        assert rays.occluded(o, d, t_first * (1 - 1e-3)).sum() <= n // 1000, cls.name


# ----------------------------------------------------------------------------
# Construction: the scene cache, ray_backend, primary, bad input
# ----------------------------------------------------------------------------
def test_mitsuba_scenes_differ_by_their_spheres():
    v, f = _quad(0.0)
    o, d = np.array([[3.0, 0.0, 5.0]]), np.array([-Z])
    near = MitsubaBackend(v, f, spheres=(np.array([[3.0, 0.0, 0.0]]), np.array([1.0])))
    far = MitsubaBackend(v, f, spheres=(np.array([[3.0, 0.0, 0.0]]), np.array([2.0])))
    np.testing.assert_allclose([near.closest_hit(o, d).t[0], far.closest_hit(o, d).t[0]], [4.0, 3.0], rtol=1e-12)
    assert MitsubaBackend(v, f).closest_hit(o, d).face_id[0] == -1  # the mesh alone: its own scene


def test_ray_backend_passes_spheres_and_primary_refuses_them():
    v, f = _quad(0.0)
    spheres = (np.array([[0.0, 0.0, 2.0]]), np.array([0.5]))
    for name in ("jax", "mitsuba"):
        rays = ray_backend(name, v, f, work=1.0, query="closest_hit", spheres=spheres)
        assert rays.closest_hit(np.array([[0.0, 0.0, 5.0]]), np.array([-Z])).sphere_id[0] == 0, name
        with pytest.raises(NotImplementedError, match=f"{name} primary: spheres are not yet in primary visibility"):
            rays.primary(camera=None)


@pytest.mark.parametrize(
    "spheres, match",
    [
        ((np.array([[0.0, 0.0, 0.0]]), np.array([-1.0])), r"sphere radii must be finite and > 0; sphere 0 has radius -1.0"),
        ((np.zeros((2, 3)), np.array([1.0, 0.0])), r"sphere radii must be finite and > 0; sphere 1 has radius 0.0"),
        ((np.array([[0.0, 0.0, 0.0]]), np.array([np.inf])), r"sphere radii must be finite and > 0; sphere 0 has radius inf"),
        ((np.array([[0.0, np.nan, 0.0]]), np.array([1.0])), r"sphere centres must be finite; sphere 0 has centre \[0.0, nan, 0.0\]"),
        ((np.zeros((2, 2)), np.ones(2)), r"sphere centres must have shape \(S, 3\), got \(2, 2\)"),
        ((np.zeros((2, 3)), np.ones(3)), r"sphere radii must have shape \(2,\) \(one per centre\), got \(3,\)"),
        ((np.zeros((2, 3)), np.ones((2, 1))), r"sphere radii must have shape \(2,\)"),
        (np.zeros((2, 4)), r"spheres must be None or a pair \(centres \(S, 3\), radii \(S,\)\), got ndarray"),
        ((np.zeros((1, 3)), np.array(["1"])), r"sphere radii must be real numbers"),
    ],
)
def test_bad_spheres_are_named(spheres, match):
    v, f = _quad(0.0)
    for cls in BACKENDS:
        with pytest.raises(ValueError, match=f"{cls.__name__}: {match}"):
            cls(v, f, spheres=spheres)
