"""Form factors (diffshade/radiosity/_form_factors.py, _hemicube.py) against closed forms.

References, none computed by the code under test:
- Howell, "A Catalog of Radiation Heat Transfer Configuration Factors"
  (thermalradiation.net): B-3 (differential area to a parallel rectangle, normal
  through a corner), C-11 (parallel opposed equal rectangles), C-14
  (perpendicular rectangles with a common edge), C-41 (coaxial parallel disks).
  The formulas are written out below from the catalogue; C-11 and C-41 are first
  checked against the values printed by Siegel and Howell, 4th ed. (pp. 843, 845:
  0.4756 and 0.1339) so a transcription error cannot hide.
- Gauss-Legendre integrals of cos cos / (pi r^2) for the horizon-clipped case.
- Closure (rows of a closed cube sum to 1), reciprocity between independent
  calls, exact zeros (coplanar, back-facing, hidden), finite differences.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffshade.scene.mesh import Mesh, box, rectangle, translate
from diffshade.radiosity._form_factors import (
    DEFAULT_TOL,
    Contour,
    Hemicube,
    form_factor,
    form_factor_matrix,
    point_to_polygon,
)
from diffshade.radiosity._hemicube import hemicube_pixels
from diffshade.radiosity._patches import make_patches
from helpers import central_difference

# ----------------------------------------------------------------------------------
# Howell's closed forms
# ----------------------------------------------------------------------------------


def howell_b3(a, b, c):
    """B-3: plane element to a parallel rectangle a x b at distance c, normal through a corner."""
    A, B = a / c, b / c
    sa, sb = math.sqrt(1 + A * A), math.sqrt(1 + B * B)
    return (A / sa * math.atan(B / sa) + B / sb * math.atan(A / sb)) / (2 * math.pi)


def howell_c11(a, b, c):
    """C-11: identical parallel directly opposed rectangles a x b at distance c."""
    X, Y = a / c, b / c
    return (2 / (math.pi * X * Y)) * (
        math.log(math.sqrt((1 + X * X) * (1 + Y * Y) / (1 + X * X + Y * Y)))
        + X * math.sqrt(1 + Y * Y) * math.atan(X / math.sqrt(1 + Y * Y))
        + Y * math.sqrt(1 + X * X) * math.atan(Y / math.sqrt(1 + X * X))
        - X * math.atan(X)
        - Y * math.atan(Y)
    )


def howell_c14(w, h, l):  # noqa: E741
    """C-14: from rectangle w x l to rectangle h x l, perpendicular, sharing the edge of length l."""
    H, W = h / l, w / l
    hw2 = H * H + W * W
    log_arg = (
        (1 + W * W) * (1 + H * H) / (1 + W * W + H * H)
        * (W * W * (1 + W * W + H * H) / ((1 + W * W) * hw2)) ** (W * W)
        * (H * H * (1 + H * H + W * W) / ((1 + H * H) * hw2)) ** (H * H)
    )
    s = math.sqrt(hw2)
    return (W * math.atan(1 / W) + H * math.atan(1 / H) - s * math.atan(1 / s) + 0.25 * math.log(log_arg)) / (math.pi * W)


def howell_c41(r1, r2, h):
    """C-41: from disk r1 to a coaxial parallel disk r2 at distance h."""
    R1, R2 = r1 / h, r2 / h
    X = 1 + (1 + R2 * R2) / (R1 * R1)
    return 0.5 * (X - math.sqrt(X * X - 4 * (R2 / R1) ** 2))


def test_closed_forms_match_printed_values():
    # Siegel & Howell's tables, 4 digits: a = 1, b = 1.5, c = 0.5 -> 0.4756; r1 = 0.1, r2 = 0.2, h = 0.5 -> 0.1339
    assert abs(howell_c11(1.0, 1.5, 0.5) - 0.4756) < 5e-5
    assert abs(howell_c41(0.1, 0.2, 0.5) - 0.1339) < 5e-5
    # C-14 and B-3 limits: two unit squares at a right angle share 0.20004 (Howell's
    # C-14 table); a corner element under a huge rectangle sees a quarter of the hemisphere
    assert abs(howell_c14(1.0, 1.0, 1.0) - 0.20004) < 5e-6
    assert abs(howell_b3(1e6, 1e6, 1.0) - 0.25) < 1e-6


def _rect(x0, x1, y0, y1, z, up=True):
    """Axis-aligned rectangle at height z, normal +z (up) or -z, counter-clockwise seen from its front."""
    r = np.array([[x0, y0, z], [x1, y0, z], [x1, y1, z], [x0, y1, z]], dtype=np.float64)
    return r if up else r[::-1].copy()


def _rotation(seed):
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


# ----------------------------------------------------------------------------------
# point_to_polygon
# ----------------------------------------------------------------------------------


@pytest.mark.parametrize("a, b, c", [(1.0, 2.0, 0.7), (0.3, 0.3, 2.0), (5.0, 0.1, 0.2), (1e-3, 2e-3, 1.0)])
def test_point_to_polygon_b3(a, b, c):
    with jax.enable_x64(True):
        got = float(point_to_polygon(np.zeros(3), np.array([0.0, 0.0, 1.0]), _rect(0, a, 0, b, c, up=False)))
    # Lambert's formula is exact: float64 rounding of ~10 terms of size <= 1
    assert abs(got - howell_b3(a, b, c)) < 1e-14


def test_point_to_polygon_superposition_and_rotation():
    # a rectangle over an interior point is four B-3 corner rectangles; the value is
    # invariant under a rigid motion of the whole configuration
    x0, x1, y0, y1, c = -0.4, 1.1, -0.7, 0.3, 0.5
    expected = howell_b3(-x0, -y0, c) + howell_b3(x1, -y0, c) + howell_b3(x1, y1, c) + howell_b3(-x0, y1, c)
    R, t = _rotation(3), np.array([0.2, -1.0, 3.0])
    poly = _rect(x0, x1, y0, y1, c, up=False) @ R.T + t
    with jax.enable_x64(True):
        got = float(point_to_polygon(t, R @ np.array([0.0, 0.0, 1.0]), poly))
        reverse = float(point_to_polygon(t, R @ np.array([0.0, 0.0, 1.0]), poly[::-1]))
    assert abs(got - expected) < 1e-14
    assert reverse == 0.0  # one-sided: the same rectangle facing away


def _gauss_legendre_rect(f, s0, s1, t0, t1, n=48):
    """int_{s0}^{s1} int_{t0}^{t1} f(s, t) dt ds by an n x n Gauss-Legendre rule."""
    g, w = np.polynomial.legendre.leggauss(n)
    s = 0.5 * (s1 - s0) * g + 0.5 * (s1 + s0)
    t = 0.5 * (t1 - t0) * g + 0.5 * (t1 + t0)
    S, T = np.meshgrid(s, t, indexing="ij")
    return 0.25 * (s1 - s0) * (t1 - t0) * np.sum(np.outer(w, w) * f(S, T))


@pytest.mark.parametrize("seed", [0, 1])
def test_point_to_polygon_clipped_at_the_horizon(seed):
    # A rectangle in the plane y = d (facing -y, towards x = 0) straddling x's tangent
    # plane z = 0: only its part z in [0, z1] is seen. There cos t_x = z / r and
    # cos t_y = d / r, so F = int_{x0}^{x1} int_0^{z1} d z / (pi r^4) dz dx, a smooth
    # integrand (r >= d) that a 48 x 48 Gauss-Legendre rule integrates to ~1e-15.
    d, x0, x1, z0, z1 = 0.8, -0.5, 0.7, -0.4, 0.9
    ref = _gauss_legendre_rect(lambda X, Z: d * Z / (math.pi * (X * X + d * d + Z * Z) ** 2), x0, x1, 0.0, z1)
    poly = np.array([[x0, d, z0], [x1, d, z0], [x1, d, z1], [x0, d, z1]])  # normal -y
    assert np.cross(poly[1] - poly[0], poly[2] - poly[0])[1] < 0
    R, t = _rotation(seed), np.array([0.3, 0.1, -0.2])
    with jax.enable_x64(True):
        got = float(point_to_polygon(t, R @ np.array([0.0, 0.0, 1.0]), poly @ R.T + t))
    assert abs(got - ref) < 1e-13
    # the same polygon seen as triangles: the clip is per triangle, the sum the same
    tri1, tri2 = poly[[0, 1, 2]], poly[[0, 2, 3]]
    with jax.enable_x64(True):
        parts = point_to_polygon(np.zeros((2, 3)), np.array([0.0, 0.0, 1.0]), np.stack([tri1, tri2]))
    assert abs(float(parts.sum()) - ref) < 1e-13


def test_point_to_polygon_hard_cases_are_finite_with_finite_gradients():
    square = _rect(0.0, 1.0, 0.0, 1.0, 0.0)  # z = 0, normal +z
    n_tilted = np.array([0.0, 0.6, 0.8])
    cases = {
        "on the plane, outside": np.array([2.0, 0.5, 0.0]),
        "on the plane, inside": np.array([0.5, 0.5, 0.0]),
        "at a vertex": np.array([0.0, 0.0, 0.0]),
        "on an edge": np.array([0.5, 0.0, 0.0]),
        "vertex on the horizon": np.array([0.0, 1.0, -0.75]),  # (v - x) . n = 0 for v = (0, 0, 0)
    }
    with jax.enable_x64(True):
        value_and_grad = jax.jit(jax.value_and_grad(point_to_polygon))  # d/dx; one compile for all calls
        for name, x in cases.items():
            value, grad = value_and_grad(jnp.asarray(x), jnp.asarray(n_tilted), jnp.asarray(square))
            value, grad = float(value), np.asarray(grad)
            assert math.isfinite(value) and 0.0 <= value <= 1.0, name
            assert np.all(np.isfinite(grad)), name
        # on the plane the polygon is seen edge-on: 0, the limit within the plane
        assert float(point_to_polygon(jnp.array([2.0, 0.5, 0.0]), jnp.array([-1.0, 0.0, 0.3]), square)) == 0.0
        # away from the hard cases the gradient is the float64 central difference's
        x, n_down, above = np.array([0.3, 0.2, 0.6]), np.array([0.0, 0.0, -1.0]), square  # x over the square, facing it
        g = np.asarray(value_and_grad(jnp.asarray(x), jnp.asarray(n_down), jnp.asarray(above))[1])
        fd = central_difference(lambda x_: point_to_polygon(x_, n_down, above), x, h=1e-6)
    assert np.linalg.norm(g) > 0.1  # a real gradient, not a masked zero
    # central difference error ~ h^2 f''' / 6 ~ 1e-12 plus rounding eps / h ~ 1e-10
    np.testing.assert_allclose(g, fd, atol=1e-9)


# ----------------------------------------------------------------------------------
# form_factor against Howell
# ----------------------------------------------------------------------------------

# form_factor's adaptive rule accepts a sub-triangle when its estimate and its four
# children's sum differ by less than tol * sqrt(|T| A) and keeps the (more accurate)
# children's sum, so the estimated errors add up to about tol: DEFAULT_TOL = 1e-5,
# ten times tighter than the 1e-4 the contract asks for.


@pytest.mark.parametrize("a, b, c", [(1.0, 1.5, 0.5), (1.0, 1.0, 1.0), (2.0, 0.5, 3.0), (1.0, 1.0, 0.05)])
def test_parallel_rectangles_c11(a, b, c):
    R, t = _rotation(7), np.array([1.0, 2.0, -0.5])
    lower, upper = _rect(0, a, 0, b, 0.0) @ R.T + t, _rect(0, a, 0, b, c, up=False) @ R.T + t
    assert abs(form_factor(lower, upper) - howell_c11(a, b, c)) < DEFAULT_TOL


@pytest.mark.parametrize("w, h, l", [(1.0, 1.0, 1.0), (0.5, 2.0, 1.0), (3.0, 1.0, 0.5), (1.0, 1.0, 5.0)])  # noqa: E741
def test_perpendicular_rectangles_sharing_an_edge_c14(w, h, l):  # noqa: E741
    # A1 in z = 0 (x in [0, w], normal +z), A2 in x = 0 (z in [0, h], normal +x), common edge on the y axis
    a1 = np.array([[0, 0, 0], [w, 0, 0], [w, l, 0], [0, l, 0]], dtype=np.float64)
    a2 = np.array([[0, 0, 0], [0, l, 0], [0, l, h], [0, 0, h]], dtype=np.float64)
    assert np.cross(a2[1] - a2[0], a2[2] - a2[0])[0] > 0
    assert abs(form_factor(a1, a2) - howell_c14(w, h, l)) < DEFAULT_TOL
    # and from A2: reciprocity of the closed form, F21 = A1 F12 / A2
    assert abs(form_factor(a2, a1) - w * howell_c14(w, h, l) / h) < DEFAULT_TOL


def _disk(r, n, z, up):
    """Regular n-gon of the disk's area (circumradius R with n R^2 sin(2 pi / n) / 2 = pi r^2)."""
    R = r * math.sqrt(2 * math.pi / (n * math.sin(2 * math.pi / n)))
    phi = 2 * math.pi * np.arange(n) / n
    poly = np.stack([R * np.cos(phi), R * np.sin(phi), np.full(n, z)], axis=1)
    return poly if up else poly[::-1].copy()


@pytest.mark.parametrize("r1, r2, h", [(0.1, 0.2, 0.5), (1.0, 1.0, 1.0), (1.0, 0.5, 0.2)])
def test_coaxial_disks_as_fine_polygons_c41(r1, r2, h):
    # Equal-area regular 64-gons: by axial symmetry the first variation of F under a
    # boundary perturbation is a constant times the area change, which is zero, so the
    # polygon's error is second order in its boundary deviation (pi / n)^2 / 2 ~ 1.2e-3:
    # ~1.5e-6, plus the quadrature's 1e-5 (measured total < 2e-6): within 1e-4.
    n = 64
    got = form_factor(_disk(r1, n, 0.0, up=True), _disk(r2, n, h, up=False))
    assert abs(got - howell_c41(r1, r2, h)) < 1e-4


# ----------------------------------------------------------------------------------
# form_factor: hard cases
# ----------------------------------------------------------------------------------


def test_reciprocity_between_independent_calls():
    # Each call is within ~tol of the truth, so
    # |A_a F_ab - A_b F_ba| / (A_a F_ab) <= tol (A_a + A_b) / (A_a F_ab); tol is chosen per
    # pair (from a first default-accuracy estimate) to make that bound 1e-7, and the
    # relative reciprocity error is asserted at 1e-6.
    rng = np.random.default_rng(11)
    pairs = [
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 0, 0], [0, 1, 0], [0, 0, 0.7]])),  # shared edge, 90 deg
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[0, 1, 0], [0.4, 0.8, 0.5], [0, 0, 0.0]][::-1])),  # shared edge, skew
        (np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]]), np.array([[1, 0, 0], [1.1, 0.5, 0.6], [1, 0.2, 0.9]])),  # shared vertex
    ]
    for _ in range(3):  # random nearby triangles
        pairs.append((rng.random((3, 3)), rng.random((3, 3)) + np.array([0.3, 0.0, 0.5])))
    for a, b in pairs:  # each turned to face the other's centroid
        for p, q in ((a, b), (b, a)):
            if np.cross(p[1] - p[0], p[2] - p[0]) @ (q.mean(axis=0) - p[0]) < 0:
                p[[1, 2]] = p[[2, 1]]
    checked = 0
    area = lambda p: 0.5 * np.linalg.norm(np.cross(p[1] - p[0], p[2] - p[0]))  # noqa: E731
    for a, b in pairs:
        rough = form_factor(a, b)
        if rough == 0.0:  # facing away: both directions are exactly 0
            assert form_factor(b, a) == 0.0
            continue
        tol = 1e-7 * area(a) * rough / (area(a) + area(b))
        fa, fb = form_factor(a, b, tol=tol), form_factor(b, a, tol=tol)
        assert abs(area(a) * fa - area(b) * fb) / (area(a) * fa) < 1e-6
        checked += 1
    assert checked >= len(pairs) - 1  # a random pair may still face away wholly


def test_adjacent_coplanar_and_back_facing_pairs_are_zero():
    a = _rect(0, 1, 0, 1, 0.0)
    assert form_factor(a, _rect(1, 2, 0, 1, 0.0)) == 0.0  # coplanar neighbours
    assert form_factor(a, _rect(0, 1, 0, 1, 1.0, up=True)) == 0.0  # b's front faces away from a
    assert form_factor(_rect(0, 1, 0, 1, 0.0, up=False), _rect(0, 1, 0, 1, 1.0, up=False)) == 0.0  # a faces away
    assert form_factor(a, _rect(0, 1, 0, 1, -1.0, up=True)) == 0.0  # b below a, facing it
    # b straddles a's plane: only its upper half is seen; equal to the half rectangle's factor
    b = np.array([[2, 0, -0.5], [2, 0, 0.5], [2, 1, 0.5], [2, 1, -0.5]], dtype=np.float64)[::-1]  # normal -x
    b_half = np.array([[2, 0, 0.0], [2, 0, 0.5], [2, 1, 0.5], [2, 1, 0.0]], dtype=np.float64)[::-1]
    assert abs(form_factor(a, b) - form_factor(a, b_half)) < 2 * DEFAULT_TOL


def test_tiny_patch_next_to_a_large_one():
    # A tiny triangle (legs eps) at distance d in front of a unit square: F_tiny->big tends to
    # point_to_polygon at its centroid; the centroid rule's error is second order,
    # |E| <= 1/2 max|d^2 F / dx^2| E|dx|^2 <= H eps^2, H from finite differences of the closed form.
    big = np.array([[0, 0, 0], [0, 1, 0], [0, 1, 1], [0, 0, 1]], dtype=np.float64)  # x = 0, normal +x
    d, eps = 0.05, 1e-3
    tiny = np.array([[d, 0.5, 0.5], [d, 0.5, 0.5 + eps], [d, 0.5 + eps, 0.5]])  # normal -x
    n_t = np.array([-1.0, 0.0, 0.0])
    c = tiny.mean(axis=0)
    with jax.enable_x64(True):
        pp = lambda x: float(point_to_polygon(x, n_t, big))  # noqa: E731
        f0 = pp(c)
        k = 1e-3
        hess = max(abs(pp(c + k * e) - 2 * f0 + pp(c - k * e)) / k**2 for e in np.eye(3)[1:])
    got = form_factor(tiny, big, tol=1e-9)
    assert abs(got - f0) <= hess * eps**2 + 1e-9
    # the hard direction (a large receiver, the target a speck near it) by reciprocity
    area_tiny = 0.5 * eps * eps
    back = form_factor(big, tiny, tol=1e-12)
    assert abs(back - area_tiny * got) / (area_tiny * got) < 1e-4


@pytest.mark.parametrize(
    "poly, match",
    [
        (np.zeros((2, 3)), "shape"),
        (np.zeros((4, 2)), "shape"),
        (np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0.0]]), "degenerate"),
        (np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0.3], [0, 1, 0.0]]), "not planar"),
        (np.array([[0, 0, 0], [2, 0, 0], [0.5, 0.5, 0], [0, 2, 0.0]]), "not convex"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), "non-finite"),
        (np.array([[math.cos(a), math.sin(a), 0.0] for a in 4 * math.pi * np.arange(5) / 5]), "winds"),
    ],
)
def test_bad_polygons(poly, match):
    good = _rect(0, 1, 0, 1, 1.0, up=False)
    with pytest.raises(ValueError, match=match):
        form_factor(poly, good)
    with pytest.raises(ValueError, match=match):
        form_factor(good, poly)
    with pytest.raises(TypeError, match="numbers"):
        form_factor([["a", "b", "c"]] * 3, good)
    with pytest.raises(ValueError, match="tol"):
        form_factor(good, good, tol=0.0)


# ----------------------------------------------------------------------------------
# form_factor_matrix
# ----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def inner_cube():
    """A closed cube seen from inside (winding flipped: normals inward), level 5: 300 patches."""
    b = box()
    return make_patches([Mesh(b.vertices, b.faces[:, [0, 2, 1]])], size=0.4)


def test_closure_of_a_closed_cube_contour(inner_cube):
    F, info = form_factor_matrix(inner_cube, visibility=False)
    # the rows of a closed enclosure sum to 1; measured max deviation ~1e-5 (the near
    # pairs' 1e-5 tolerance plus the 7- and 3-point rules' ~1e-6): asserted 1e-4, so
    # that a furnace image, which amplifies it by 1 / (1 - rho) <= 10, stays within its
    # 1e-3 (test_radiosity_render.test_furnace_image)
    assert np.max(np.abs(F.sum(axis=1) - 1.0)) < 1e-4
    assert np.all(np.diag(F) == 0.0)
    assert info.method == "contour" and info.near_pairs > 0 and info.rays_cast == 0
    # reciprocity holds for every pair (one side computed, the other derived)
    A = inner_cube.areas
    np.testing.assert_allclose(A[:, None] * F, (A[:, None] * F).T, rtol=1e-12, atol=1e-18)
    # nothing inside a convex room blocks anything: with visibility the matrix is unchanged
    # (a ray that hit its own end patch, "acne", would lower it)
    Fv, info_v = form_factor_matrix(inner_cube, visibility=True, samples=4, backend="jax")
    np.testing.assert_array_equal(Fv, F)
    assert info_v.rays_cast == 4 * np.count_nonzero(np.triu(F))


def test_matrix_entries_match_independent_form_factors(inner_cube):
    # Near pairs across a cube edge, both directions called independently (the matrix
    # derives one of them by reciprocity): each within 2 tol (the two calls' errors).
    p = inner_cube
    F, _ = form_factor_matrix(p, visibility=False)
    rng = np.random.default_rng(4)
    d = np.linalg.norm(p.centroids[:, None] - p.centroids[None], axis=-1)
    facing = (F > 0) & (d < 2 * p.diameters.max())
    ii, jj = np.nonzero(facing)
    pick = rng.choice(ii.size, 12, replace=False)
    far_i, far_j = np.nonzero(F > 0)
    pick_far = rng.choice(far_i.size, 12, replace=False)
    for i, j in list(zip(ii[pick], jj[pick])) + list(zip(far_i[pick_far], far_j[pick_far])):
        assert abs(F[i, j] - form_factor(p.corners[i], p.corners[j])) < 2 * DEFAULT_TOL


def test_hidden_patch_gets_nothing():
    # a -> c through an opaque square in between (larger than both): F = 0 with
    # visibility; without it, the C-11 value of the two squares at distance 1
    a = Mesh(_rect(0, 1, 0, 1, 0.0), [[0, 1, 2], [0, 2, 3]])
    c = Mesh(_rect(0, 1, 0, 1, 1.0, up=False), [[0, 1, 2], [0, 2, 3]])
    blocker = Mesh(_rect(-1, 2, -1, 2, 0.5), [[0, 1, 2], [0, 2, 3]])
    p = make_patches([a, c, blocker], size=0.5)
    ia, ic = p.shape == 0, p.shape == 1
    F0, _ = form_factor_matrix(p, visibility=False)
    # sum over c's patches, area-weighted mean over a's: the square-to-square factor
    f_ac = (p.areas[ia] @ F0[np.ix_(ia, ic)].sum(axis=1)) / p.areas[ia].sum()
    assert abs(f_ac - howell_c11(1.0, 1.0, 1.0)) < 1e-4
    for backend in ("jax", "mitsuba"):
        F, info = form_factor_matrix(p, visibility=True, samples=4, backend=backend)
        assert np.all(F[np.ix_(ia, ic)] == 0.0) and np.all(F[np.ix_(ic, ia)] == 0.0)
        assert info.rays_cast > 0
        # the blocker's underside is fully visible from a (nothing in between)
        ib = p.shape == 2
        np.testing.assert_array_equal(F[np.ix_(ia, ib)], F0[np.ix_(ia, ib)])


def test_half_hidden_pair_sees_the_visible_fraction():
    # A blocker covering x < 0.5 halfway between two unit squares (one patch per
    # triangle): a segment between points at heights eps and 1 - eps crosses z = 0.5
    # at its midpoint, so it is blocked exactly when the midpoint has x < 0.5:
    # the visible fraction counted by hand.
    a = Mesh(_rect(0, 1, 0, 1, 0.0), [[0, 1, 2], [0, 2, 3]])
    c = Mesh(_rect(0, 1, 0, 1, 1.0, up=False), [[0, 1, 2], [0, 2, 3]])
    blocker = Mesh(_rect(-1, 0.5, -1, 2, 0.5), [[0, 1, 2], [0, 2, 3]])
    p = make_patches([a, c, blocker], size=2.0)
    s = 9
    F0, _ = form_factor_matrix(p, visibility=False)
    F, _ = form_factor_matrix(p, method=Contour(samples=s, visibility_tol=None), backend="jax")  # the segments alone
    from diffshade.radiosity._form_factors import _sample_points

    pts = _sample_points(p.corners, s)
    assert 0 < np.mean([F[i, j] / F0[i, j] for i in (0, 1) for j in (2, 3) if F0[i, j] > 0]) < 1  # partly hidden
    for i in np.flatnonzero(p.shape == 0):
        for j in np.flatnonzero(p.shape == 1):
            k = np.arange(s)
            q = pts[j][(k + i + j) % s]
            mid = 0.5 * (pts[i] + q)  # the segments cross z = 0.5 at their midpoints
            visible = np.mean(mid[:, 0] >= 0.5)
            assert abs(F[i, j] - visible * F0[i, j]) < 1e-15


def test_partly_hidden_pairs_are_measured_again_where_their_error_enters():
    """Contour's default: a pair a segment found blocked gets kernel-weighted samples, a pair all segments passed none.

    Reference: the blocker of the test above hides a segment exactly when its
    midpoint has x < 1/2, and the kernel is symmetric under x -> 1 - x on both
    squares, so the occluded factor is half the unoccluded one. The 4 segments'
    mean times the unoccluded factor is 12.5 % off it (the product of two
    averages); each triangle pair (F ~ 0.1) a segment found blocked gets 256
    kernel samples (``F / (2 sqrt(S)) > 1e-3`` for fewer), which bring those
    pairs nearer the truth, and 20000 samples show the estimate unbiased. A
    pair whose 4 segments all pass keeps its unoccluded factor, partly hidden
    or not: that is what 4 segments cannot see, and why fewer segments than
    ``REMEASURE_MIN_SEGMENTS`` are not measured again (the measured pairs would
    come out lighter while the missed ones stay at 1: biased high).
    """
    from diffshade.radiosity._form_factors import (REMEASURE_MIN_SEGMENTS, VISIBILITY_LEVELS, _segments_blocked,
                                                  kernel_visibility, visibility_samples)
    from diffshade.visibility import ray_backend

    a = Mesh(_rect(0, 1, 0, 1, 0.0), [[0, 1, 2], [0, 2, 3]])
    c = Mesh(_rect(0, 1, 0, 1, 1.0, up=False), [[0, 1, 2], [0, 2, 3]])
    blocker = Mesh(_rect(-1, 0.5, -1, 2, 0.5), [[0, 1, 2], [0, 2, 3]])
    p = make_patches([a, c, blocker], size=2.0)
    ia, ic, ib = p.shape == 0, p.shape == 1, p.shape == 2

    def total(F):  # the square-to-square factor: area-weighted over a, summed over c
        return (p.areas[ia] @ F[np.ix_(ia, ic)].sum(axis=1)) / p.areas[ia].sum()

    F0, _ = form_factor_matrix(p, visibility=False)
    half = 0.5 * total(F0)
    segments, _ = form_factor_matrix(p, method=Contour(visibility_tol=None), backend="jax")
    F, info = form_factor_matrix(p, method=Contour(), backend="jax")
    assert abs(total(segments) / half - 1.0) > 0.1
    # every segment of a -> blocker passes: no more rays, the unoccluded factor; a pair a segment found blocked: 256
    np.testing.assert_array_equal(F[np.ix_(ia, ib)], F0[np.ix_(ia, ib)])
    n_segments = 4 * int(np.count_nonzero(np.triu(F0 + F0.T, 1)))
    blocked = int(np.count_nonzero(segments[np.ix_(ia, ic)] < F0[np.ix_(ia, ic)]))
    assert blocked >= 2 and info.rays_cast == n_segments + blocked * VISIBILITY_LEVELS[-1]
    v, f = p.mesh()
    caster = ray_backend("jax", v, f, work=1.0, query="occluded")
    i, j = (x.ravel() for x in np.meshgrid(np.flatnonzero(ia), np.flatnonzero(ic), indexing="ij"))
    share = kernel_visibility(np.random.default_rng(1), lambda s, e: _segments_blocked(caster, s.T.copy(), e.T.copy()),
                              p.corners[i], p.normals[i], p.corners[j], p.normals[j], 20000, 1e-6)
    assert abs((p.areas[i] @ (F0[i, j] * share)) / p.areas[ia].sum() / half - 1.0) < 0.005
    # the pairs measured again: within their 256 samples' noise of the unbiased estimate, where the segments were not
    measured = segments[i, j] < F0[i, j]
    exact = p.areas[i][measured] @ (F0[i, j] * share)[measured]
    kernel_error = abs((p.areas[i][measured] @ F[i, j][measured]) / exact - 1.0)  # measured: 5.8 %
    segment_error = abs((p.areas[i][measured] @ segments[i, j][measured]) / exact - 1.0)  # measured: 10.8 %
    assert kernel_error < 0.08 and kernel_error < segment_error, (kernel_error, segment_error)
    # the samples each pair gets: the fewest whose worst-case error F / (2 sqrt(S)) is within 1e-3
    np.testing.assert_array_equal(visibility_samples(np.array([0.001, 0.012, 0.02, 0.5]), 1e-3), [16, 64, 256, 256])
    assert REMEASURE_MIN_SEGMENTS > 1
    # with fewer segments than REMEASURE_MIN_SEGMENTS, nothing is measured again: one segment's 0-or-1 mean stays
    one, info_one = form_factor_matrix(p, method=Contour(samples=1), backend="jax")
    alone, _ = form_factor_matrix(p, method=Contour(samples=1, visibility_tol=None), backend="jax")
    np.testing.assert_array_equal(one, alone)
    assert info_one.rays_cast == n_segments // 4


def test_back_facing_pairs_are_zero_in_the_matrix():
    a = Mesh(_rect(0, 1, 0, 1, 0.0), [[0, 1, 2], [0, 2, 3]])
    up = Mesh(_rect(0, 1, 0, 1, 1.0, up=True), [[0, 1, 2], [0, 2, 3]])  # faces away from a
    p = make_patches([a, up], size=0.5)
    F, _ = form_factor_matrix(p, visibility=True, backend="jax")
    assert np.all(F == 0.0)


def test_matrix_progress_and_errors(inner_cube):
    calls = []
    form_factor_matrix(inner_cube, visibility=False, progress=lambda done, total: calls.append((done, total)))
    assert calls[-1] == (inner_cube.count, inner_cube.count) and all(d <= t for d, t in calls)
    with pytest.raises(TypeError, match="Patches"):
        form_factor_matrix(np.zeros((3, 3, 3)))
    with pytest.raises(ValueError, match="method"):
        form_factor_matrix(inner_cube, method="monte-carlo")
    with pytest.raises(ValueError, match="samples"):
        form_factor_matrix(inner_cube, samples=0)
    with pytest.raises(ValueError, match="Hemicube: resolution must be an even integer >= 2, got 15"):
        form_factor_matrix(inner_cube, method=Hemicube(15))
    with pytest.raises(ValueError, match=r"method 'contour' \(Contour\) has no option resolution"):
        form_factor_matrix(inner_cube, resolution=32)
    with pytest.raises(ValueError, match=r"Contour given with options \['samples'\]"):
        form_factor_matrix(inner_cube, method=Contour(), samples=4)
    with pytest.raises(ValueError, match="back-end"):
        form_factor_matrix(inner_cube, backend="optix")
    with pytest.raises(ValueError, match="no option visibility .the hemicube sees only what is visible"):
        form_factor_matrix(inner_cube, method="hemicube", visibility=False)
    with pytest.raises(TypeError, match="progress"):
        form_factor_matrix(inner_cube, progress=3)
    with pytest.raises(ValueError, match="far"):
        form_factor_matrix(inner_cube, near=4.0, far=2.0)


# ----------------------------------------------------------------------------------
# hemicube
# ----------------------------------------------------------------------------------


@pytest.mark.parametrize("R", [8, 32])
def test_hemicube_delta_form_factors(R):
    directions, delta, centres, _ = hemicube_pixels(R)
    assert delta.shape == (3 * R * R,)
    # exact pixel factors tile the hemisphere: they sum to 1 (rounding of 3 R^2 terms)
    assert abs(delta.sum() - 1.0) < 1e-12
    # against the textbook pixel-centre values dA / (pi (x^2 + y^2 + 1)^2) (top) and
    # z dA / (pi (s^2 + z^2 + 1)^2) (sides): the midpoint rule on a pixel of side
    # h = 2 / R errs by h^2 / 24 |f_xx + f_yy| / f <= h^2 / 3 relative (at the top's
    # centre f = (1 + r^2)^-2 / pi has f_xx + f_yy = -8 f); the z factor adds < h^2 / 3
    x, y, z = centres.T
    h = 2.0 / R
    top = np.isclose(z, 1.0)
    s2 = np.where(np.isclose(np.abs(x), 1.0), y * y, x * x)
    textbook = np.where(top, h * h / (math.pi * (x * x + y * y + 1) ** 2), z * h * h / (math.pi * (s2 + z * z + 1) ** 2))
    assert np.max(np.abs(delta / textbook - 1.0)) < 2 * h * h / 3
    np.testing.assert_allclose(np.linalg.norm(directions, axis=1), 1.0, rtol=1e-15)


def test_hemicube_closure_and_accuracy(inner_cube):
    p = inner_cube
    R = 16
    exact = None
    for backend in ("jax", "mitsuba"):
        F, info = form_factor_matrix(p, method=Hemicube(R), backend=backend)
        assert info.rays_cast == p.count * 3 * R * R and info.method == "hemicube"
        # every pixel of a closed cube sees some patch's front: rows sum to 1 (float64
        # JAX: to rounding); Mitsuba's float32 rays may slip through an edge, each lost
        # pixel costing at most the largest delta form factor h^2 / pi
        slack = 1e-12 if backend == "jax" else 2 * (2.0 / R) ** 2 / math.pi
        assert np.max(np.abs(F.sum(axis=1) - 1.0)) < slack
        assert np.all(np.diag(F) == 0.0)
        # per cube side, the hemicube row equals the exact differential factor from the
        # centroid to that side up to pixel aliasing: the side's outline crosses ~R pixels
        # whose deltas (<= h^2 / pi) are each half misassigned on average: ~ 2 / (pi R);
        # measured max 0.30 / R at R = 16 (0.26 / R at 32, 0.19 / R at 128), asserted 1 / R
        side = p.face // 2
        if exact is None:
            b = box()
            tri = b.vertices[b.faces[:, [0, 2, 1]]]
            with jax.enable_x64(True):
                per_side = [point_to_polygon(p.centroids, p.normals, tri[2 * k : 2 * k + 2][:, None]) for k in range(6)]
                exact = np.stack([np.asarray(f).sum(axis=0) for f in per_side], 1)
        got = np.stack([F[:, side == k].sum(axis=1) for k in range(6)], 1)
        assert np.max(np.abs(got - exact)) < 1.0 / R


def test_hemicube_ray_query_back_ends_agree():
    # the hemicube's query (closest_hit) from inside a cube towards random directions: each
    # ray leaves through the face its direction points to, at the slab test's exit distance
    from diffshade.visibility import ray_backend

    rng = np.random.default_rng(9)
    b = box()
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = 0.3 * rng.uniform(-1, 1, size=(500, 3))
    hits = {be: ray_backend(be, b.vertices, b.faces, work=1.0, query="closest_hit").closest_hit(o, d) for be in ("jax", "mitsuba")}
    t = np.min(np.where(d > 0, (1 - o) / np.where(d > 0, d, 1), (-1 - o) / np.where(d < 0, d, -1)), axis=1)
    exit_point = o + t[:, None] * d
    for be, h in hits.items():
        assert np.all(h.face_id >= 0), be
        np.testing.assert_allclose(h.t, t, rtol=1e-12 if be == "jax" else 1e-5, err_msg=be)
        v0, v1, v2 = (b.vertices[b.faces[h.face_id, k]] for k in range(3))
        n = np.cross(v1 - v0, v2 - v0)
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        # the hit face's plane contains the exit point (float32 in Mitsuba: 1e-6)
        off = np.abs(np.einsum("rc,rc->r", exit_point - v0, n))
        assert np.max(off) < 1e-6, be
    empty = ray_backend("jax", b.vertices[:0], b.faces[:0], work=0.0, query="closest_hit")
    assert empty.closest_hit(np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]])).face_id.tolist() == [-1]


def test_segment_visibility_matches_the_slab_test_on_both_back_ends():
    # radiosity's segments (_segments_blocked, through the ray interface) against a closed form:
    # a segment is blocked by the cube [-1, 1]^3 iff it enters or leaves it strictly between its
    # ends (slab test), or crosses the rectangle z = -1.5, |x|, |y| < 1. Segments within 1e-4 of
    # an edge or of the shortened end are left out (either answer is right there).
    from diffshade.radiosity._form_factors import _segments_blocked
    from diffshade.visibility import SHADOW_TMAX_SHRINK, ray_backend

    rng = np.random.default_rng(3)
    p = make_patches([box(), rectangle(translate([0.0, 0.0, -1.5]))], size=0.5)
    v, f = p.mesh()
    start = rng.uniform(-2.5, 2.5, size=(3, 3000))
    end = rng.uniform(-2.5, 2.5, size=(3, 3000))
    seg = (end - start).T
    o, length = start.T, np.linalg.norm(seg, axis=1)
    d, reach = seg / length[:, None], (1.0 - SHADOW_TMAX_SHRINK) * length

    def crossings(half):
        t1, t2 = (-half - o) / d, (half - o) / d
        t_in, t_out = np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)
        meets = t_in < t_out
        return [np.where(meets, t_in, np.nan), np.where(meets, t_out, np.nan)]

    def rect(half):
        t = (-1.5 - o[:, 2]) / d[:, 2]
        q = o + t[:, None] * d
        return np.where(np.abs(q[:, :2]).max(axis=1) < half, t, np.nan)

    def blocked_by(ts):
        return np.any([(t > 0) & (t < reach) for t in ts], axis=0)

    def ambiguous_t(ts):
        return np.any([np.abs(t) < 1e-4 for t in ts] + [np.abs(t - reach) < 1e-4 for t in ts], axis=0)

    inner, outer = crossings(1 - 1e-4) + [rect(1 - 1e-4)], crossings(1 + 1e-4) + [rect(1 + 1e-4)]
    sure = blocked_by(inner) == blocked_by(outer)
    sure &= ~ambiguous_t(crossings(1.0) + [rect(1.0)])
    expected = blocked_by(inner)
    assert sure.mean() > 0.95 and 0.2 < expected[sure].mean() < 0.8  # a real mix of blocked and free
    for be in ("jax", "mitsuba"):
        got = _segments_blocked(ray_backend(be, v, f, work=1.0, query="occluded"), start, end)
        np.testing.assert_array_equal(got[sure], expected[sure], err_msg=be)
