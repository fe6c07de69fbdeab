"""Area lights against closed forms and numerical integrals: Lambert's polygon formula
against Gauss-Legendre quadrature and Howell's catalogue, the midpoint-rule sampling's
convergence rate, per-sample units against point lights, Mitsuba's rectangle
orientation, visible emitters, gradients against float64 central differences, and
bad input. The singular helper of the edge formula is checked at its singular point."""

import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import _numerics as nm
from diffshade import geometry
from diffshade.shading.illumination import lambert_polygon, local_illumination
from helpers import all_finite, central_difference

SQUARE_DOWN = np.array([(-1.0, -1.0, 1.0), (-1.0, 1.0, 1.0), (1.0, 1.0, 1.0), (1.0, -1.0, 1.0)])  # at z = 1, emits to -z
DIFFUSE_AREA = frozenset({"diffuse", "area"})
SAMPLED = frozenset({"diffuse", "area", "shadows"})


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def quadrature(p, n, corners, order=400, t_split=()):
    """``integral max(0, cos) max(0, cos') / r^2 dA`` by tensor Gauss-Legendre over the parallelogram.

    ``y = v0 + u (v1 - v0) + t (v3 - v0)``; ``t_split`` cuts the t-range where the integrand
    has a kink (the receiver's tangent plane), so that each piece is smooth and the rule
    converges exponentially.
    """
    v = np.asarray(corners, dtype=np.float64)
    e1, e2 = v[1] - v[0], v[3] - v[0]
    n_e = unit(np.cross(e1, e2))
    area = np.linalg.norm(np.cross(e1, e2))
    x, w = np.polynomial.legendre.leggauss(order)
    u, wu = (x + 1) / 2, w / 2
    cuts = [0.0, *t_split, 1.0]
    total = 0.0
    for a, b in zip(cuts, cuts[1:]):
        t, wt = a + (b - a) * (x + 1) / 2, w * (b - a) / 2
        y = v[0] + u[:, None, None] * e1 + t[None, :, None] * e2
        d = y - p
        r2 = np.sum(d * d, axis=-1)
        r = np.sqrt(r2)
        cos_r = np.clip(d @ n / r, 0.0, None)
        cos_e = np.clip(-(d @ n_e) / r, 0.0, None)
        total += area * np.sum(wu[:, None] * wt[None, :] * cos_r * cos_e / r2)
    return total


def howell_corner(a, b, c):
    """Howell's catalogue: form factor from a differential area to a parallel a x b rectangle
    at distance c, the element's normal through one corner of the rectangle."""
    A, B = a / c, b / c
    a_term = A / np.sqrt(1 + A * A) * np.arctan(B / np.sqrt(1 + A * A))
    b_term = B / np.sqrt(1 + B * B) * np.arctan(A / np.sqrt(1 + B * B))
    return (a_term + b_term) / (2 * np.pi)


def lambert(p, n, light):
    return float(lambert_polygon(jnp.asarray(p, dtype=jnp.float64), jnp.asarray(unit(n)), light.vertices, light.normal))


# ---------------------------------------------------------------------------
# _numerics.angle_over_sin: the singular edge term
# ---------------------------------------------------------------------------
class TestAngleOverSin:
    def test_values_match_atan2_over_s(self):
        s = np.array([0.5, 1e-2, 2e-3, 1.0, 0.3])
        c = np.array([0.8, 1.0, 1.0, -0.5, -0.95])
        np.testing.assert_allclose(nm.angle_over_sin(jnp.asarray(s), jnp.asarray(c)), np.arctan2(s, c) / s, rtol=1e-14)

    def test_limit_at_zero_sine(self):
        # atan2(s, c)/s -> 1/c as s -> 0 with c > 0 (a zero-length edge); its derivative in s is 0 there
        # (the function is even in s) and in c it is -1/c^2.
        for c in (1.0, 0.25, 3.0):
            assert float(nm.angle_over_sin(0.0, c)) == pytest.approx(1.0 / c, rel=1e-15)
            gs, gc = jax.grad(nm.angle_over_sin, argnums=(0, 1))(0.0, c)
            assert float(gs) == 0.0
            assert float(gc) == pytest.approx(-1.0 / c**2, rel=1e-12)

    def test_series_and_quotient_agree_at_the_switch(self):
        # Just below and above s = ANGLE_SERIES_REL * c: the series' omitted term is ~(s/c)^6/7 = 1.4e-19.
        c = 0.9
        for s in (nm.ANGLE_SERIES_REL * c * (1 - 1e-9), nm.ANGLE_SERIES_REL * c * (1 + 1e-9), 1e-6, 1e-9):
            assert float(nm.angle_over_sin(s, c)) == pytest.approx(np.arctan2(s, c) / s, rel=1e-14)
            # derivative in s: d/ds atan2(s,c)/s = c/(s (s^2 + c^2)) - atan2(s,c)/s^2 = -2 s/(3 c^3) + O(s^3)
            expected = -2 * s / (3 * c**3) + 4 * s**3 / (5 * c**5)
            g = float(jax.grad(nm.angle_over_sin)(s, c))
            assert g == pytest.approx(expected, rel=1e-6, abs=1e-12)

    def test_antiparallel_and_zero_vectors_give_zero_finite(self):
        for s, c in ((0.0, -1.0), (0.0, 0.0), (1e-12, -0.5)):
            assert float(nm.angle_over_sin(s, c)) == 0.0
            assert all_finite(jax.grad(nm.angle_over_sin, argnums=(0, 1))(s, c))

    def test_cross3_is_the_cross_product(self):
        a, b = np.random.default_rng(0).normal(size=(2, 5, 3))
        np.testing.assert_allclose(nm.cross3(jnp.asarray(a), jnp.asarray(b)), np.cross(a, b), rtol=1e-14)


# ---------------------------------------------------------------------------
# Lambert's polygon formula (exact unoccluded diffuse)
# ---------------------------------------------------------------------------
class TestLambertPolygon:
    light = ds.AreaLight(SQUARE_DOWN)

    @pytest.mark.parametrize(
        "p, n, split",
        [
            ((0.0, 0.0, 0.0), (0, 0, 1), ()),  # facing, centred
            ((1.7, -0.4, 0.2), (0, 0, 1), ()),  # facing, off to the side
            ((0.3, 0.2, 0.0), (0.3, -0.2, 1.0), ()),  # tilted, the whole light above the tangent plane
            # straddling the tangent plane, which cuts the light (z = 1) along x = 0.3 - 0.2 * 0.5 = 0.2,
            # i.e. t = (x + 1) / 2 = 0.6 (t runs along v3 - v0 = +x)
            ((0.3, 0.2, 0.5), (1.0, 0.0, 0.2), (0.6,)),
            ((-0.5, 0.1, 0.9), (-1.0, 0.0, 0.05), (0.2525,)),  # clipped at x = -0.5 + 0.05 * 0.1 = -0.495
            ((0.4, 0.4, 0.95), (0.0, 0.0, 1.0), ()),  # near the light (r = 0.05 at the nearest point)
        ],
    )
    def test_against_gauss_legendre(self, p, n, split):
        # Tensor Gauss-Legendre on pieces where the integrand is smooth (the kink at the
        # receiver's tangent plane is a piece boundary) converges exponentially: orders 200
        # and 300 agree to < 2e-9 relative (1.2e-9 for the point nearest the light, 1e-14
        # elsewhere), so order 300 is good to far below the 1e-10 required.
        p, n = np.asarray(p, dtype=np.float64), unit(n)
        ref = quadrature(p, n, SQUARE_DOWN, 300, split)
        assert abs(quadrature(p, n, SQUARE_DOWN, 200, split) - ref) < 2e-9 * ref
        assert lambert(p, n, self.light) == pytest.approx(ref, rel=1e-10)

    def test_oblique_clip_line(self):
        # A clip line not along a grid axis: the quadrature's error on the kink falls only
        # algebraically with the order (measured 2.8e-7, 1.4e-7, 1.6e-8 relative at orders 200,
        # 400, 800), so Q(800) is good to about |Q(400) - Q(800)| < 3e-7, the tolerance.
        p, n = np.array([0.3, 0.2, 0.5]), unit((1.0, 0.7, 0.2))
        ref = quadrature(p, n, SQUARE_DOWN, 800)
        assert abs(quadrature(p, n, SQUARE_DOWN, 400) - ref) < 3e-7 * ref
        assert lambert(p, n, self.light) == pytest.approx(ref, rel=3e-7)

    def test_zero_behind_and_in_the_emitter_plane(self):
        # One-sided: nothing arrives behind the emitter (z > 1) or in its plane; nor where
        # the whole light is below the receiver's tangent plane.
        assert lambert((0.0, 0.0, 1.5), (0, 0, -1), self.light) == 0.0
        assert lambert((0.2, 0.0, 1.0), (0, 0, 1), self.light) == 0.0
        assert lambert((3.0, 0.0, 1.0), (-1, 0, 0), self.light) == 0.0
        assert lambert((0.0, 0.0, 0.0), (0, 0, -1), self.light) == 0.0

    @pytest.mark.parametrize("c", [0.1, 0.5, 1.0, 3.0])
    def test_howell_corner_aligned_parallel_rectangle(self, c):
        # The integral is pi times the form factor; Howell's closed form for a 2 x 1.2 rectangle
        # at height c seen from below one corner. Both are closed forms: round-off only.
        a, b = 2.0, 1.2
        light = ds.AreaLight([(0.0, 0.0, c), (0.0, b, c), (a, b, c), (a, 0.0, c)])
        assert lambert((0.0, 0.0, 0.0), (0, 0, 1), light) == pytest.approx(np.pi * howell_corner(a, b, c), rel=1e-12)

    def test_infinite_plane_limit(self):
        # Under a huge parallel emitter the integral tends to pi (irradiance pi L of a half-space):
        # for a 2R x 2R square at height 1 the deficit is ~ 2/R (Howell's formula), 2e-4 at R = 1e4.
        R = 1e4
        light = ds.AreaLight([(-R, -R, 1.0), (-R, R, 1.0), (R, R, 1.0), (R, -R, 1.0)])
        expected = np.pi * 4 * howell_corner(R, R, 1.0)
        assert lambert((0.0, 0.0, 0.0), (0, 0, 1), light) == pytest.approx(expected, rel=1e-9)
        assert expected == pytest.approx(np.pi, rel=3e-4)


# ---------------------------------------------------------------------------
# Sampling: midpoint rule, per-sample units
# ---------------------------------------------------------------------------
@jax.jit
def _sampled_diffuse(p, n, light):
    l_hat, intensity = light.illuminate_samples(p)  # the samples' sum, which shadows and specular use
    return jnp.sum(intensity * jnp.maximum(l_hat @ n, 0.0)[:, None], axis=0)


def sampled_diffuse(p, n, light):
    d = _sampled_diffuse(jnp.asarray(p, dtype=jnp.float64), jnp.asarray(unit(n)), light)
    return float(d[0]) * np.pi  # L_e / pi * integral -> the integral


@pytest.mark.parametrize("p, n", [((0.3, 0.2, 0.0), (0.3, 0.0, 1.0)), ((1.5, 0.2, 0.3), (0.0, 0.0, 1.0))])
def test_sampled_sum_converges_at_the_midpoint_rate(p, n):
    # The k x k midpoint rule on a smooth integrand has error C h^2 + O(h^4), h = 1/k, so each
    # quadrupling of S = k^2 divides the error by 4. Measured ratios 3.83-4.25 at S = 4 -> 16 and
    # 4.00-4.06 beyond (the h^4 term); required: 3.5-4.5 from S = 4 on.
    p = np.asarray(p, dtype=np.float64)
    exact = lambert(p, n, ds.AreaLight(SQUARE_DOWN))
    errors = [abs(sampled_diffuse(p, n, ds.AreaLight(SQUARE_DOWN, samples=S)) - exact) / exact for S in (1, 4, 16, 64, 256)]
    assert all(b < a for a, b in zip(errors, errors[1:])), errors
    ratios = [a / b for a, b in zip(errors[1:], errors[2:])]
    assert all(3.5 < r < 4.5 for r in ratios), (errors, ratios)
    assert errors[-1] < 3e-3, errors


def test_exact_diffuse_is_used_without_shadows():
    p, n = np.array([0.3, 0.2, 0.0]), (0.3, 0.0, 1.0)
    light = ds.AreaLight(SQUARE_DOWN, intensity=(1.0, 2.0, 0.5), samples=4)
    m = ds.Phong(kd=(0.6, 0.5, 0.4))
    _, d, _ = local_illumination(jnp.asarray(p), jnp.asarray(unit(n)), jnp.full(3, 5.0), m, (light,), None, None, DIFFUSE_AREA)
    # k_d L_e / pi times the integral, against the quadrature reference (see TestLambertPolygon)
    expected = np.array([0.6, 1.0, 0.2]) / np.pi * quadrature(p, unit(n), SQUARE_DOWN, 400)
    np.testing.assert_allclose(d, expected, rtol=1e-10)


#: ``local_illumination`` compiled as one program per light structure and effect set: called
#: eagerly on hundreds of samples, every primitive of it is compiled on its own, per shape.
shade = jax.jit(local_illumination, static_argnums=(7,))


def test_shadowed_diffuse_is_the_exact_term_times_the_visible_share():
    """With shadows, the diffuse term is Lambert's exact formula scaled by the samples' visible share.

    References: the quadrature of the unshadowed integral (wholly visible), 0
    (wholly hidden), and, with samples blocked, the exact term times
    ``sum_visible w_j / sum_all w_j`` with ``w_j`` each sample's unshadowed
    contribution computed here from ``illuminate_samples``. Its gradient with
    respect to the point matches float64 central differences.
    """
    p, n = np.array([0.3, 0.2, 0.0]), unit((0.3, 0.0, 1.0))
    light = ds.AreaLight(SQUARE_DOWN, intensity=(1.0, 2.0, 0.5), samples=16)
    m = ds.Phong(kd=(0.6, 0.5, 0.4))

    def diffuse(point, vis):
        return local_illumination(point, jnp.asarray(n), jnp.full(3, 5.0), m, (light,), None, None, SAMPLED, (vis,))[1]

    exact = np.array([0.6, 1.0, 0.2]) / np.pi * quadrature(p, n, SQUARE_DOWN, 400)
    np.testing.assert_allclose(diffuse(jnp.asarray(p), jnp.ones(16)), exact, rtol=1e-10)
    np.testing.assert_allclose(diffuse(jnp.asarray(p), jnp.zeros(16)), 0.0, atol=0.0)
    vis = jnp.asarray((np.arange(16) % 3 == 0).astype(np.float64))
    l_hat, intensity = light.illuminate_samples(jnp.asarray(p))
    w = np.asarray(intensity[:, 0] * jnp.maximum(l_hat @ jnp.asarray(n), 0.0))
    share = float(np.sum(w * np.asarray(vis)) / np.sum(w))
    assert 0.2 < share < 0.5
    np.testing.assert_allclose(diffuse(jnp.asarray(p), vis), exact * share, rtol=1e-10)
    g = jax.grad(lambda q: diffuse(q, vis)[1])(jnp.asarray(p))
    h = 1e-6
    fd = [(float(diffuse(jnp.asarray(p + h * e), vis)[1]) - float(diffuse(jnp.asarray(p - h * e), vis)[1])) / (2 * h)
          for e in np.eye(3)]
    np.testing.assert_allclose(g, fd, rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("form", ["classic", "modified", "blinn"])
def test_one_sample_is_a_point_light(form):
    # Units: sample j acts as a point light of I_p = L_e cos(theta') A / (S pi) at its position.
    # With S = 1 the sample is the centre; every term must equal that point light's (round-off).
    light = ds.AreaLight(SQUARE_DOWN * [0.3, 0.3, 1.0] + [0.2, 0.0, 1.0], intensity=(3.0, 2.0, 1.0), samples=1)
    p, n, eye = np.array([0.1, -0.2, 0.0]), unit((0.2, 0.1, 1.0)), np.array([-1.0, 0.5, 2.0])
    centre = np.asarray(light.vertices).mean(axis=0)
    to_p = unit(p - centre)
    cos_emit = float(to_p @ np.asarray(light.normal))
    area = 0.6 * 0.6
    point = ds.PointLight(centre, np.array([3.0, 2.0, 1.0]) * cos_emit * area / np.pi)
    m = ds.Phong(kd=0.4, ks=0.5, n=12.0, form=form)
    effects = frozenset({"diffuse", "specular", "area", "shadows"})
    got = local_illumination(jnp.asarray(p), jnp.asarray(n), jnp.asarray(eye), m, (light,), None, None, effects)
    ref = local_illumination(jnp.asarray(p), jnp.asarray(n), jnp.asarray(eye), m, (point,), None, None, effects)
    np.testing.assert_allclose(got[2], ref[2], rtol=1e-12)  # the specular term is the sampled sum
    assert float(got[2][0]) > 0.0  # the highlight is really there
    # the diffuse term is exact (Lambert's formula times the visible share, here 1), not the one sample's
    exact = 0.4 * np.array([3.0, 2.0, 1.0]) / np.pi * quadrature(p, n, np.asarray(light.vertices), 400)
    np.testing.assert_allclose(got[1], exact, rtol=1e-9)


def test_visibility_multiplies_each_sample():
    # Half the samples blocked: the specular term is the sampled sum over the visible half only
    # (classic Phong, written out here: k_s sum_j v_j I_j max(R_j . V, 0)^n, R_j = 2 (N . L_j) N - L_j).
    light = ds.AreaLight(SQUARE_DOWN, samples=16)
    p, n, eye = jnp.zeros(3), jnp.array([0.0, 0.0, 1.0]), np.array([0.4, 0.1, 3.0])
    m = ds.Phong(kd=1.0, ks=0.3, n=5.0)
    effects = frozenset({"diffuse", "specular", "area", "shadows"})
    vis = jnp.asarray((np.arange(16) % 2).astype(float))
    _, _, s = local_illumination(p, n, jnp.asarray(eye), m, (light,), None, None, effects, (vis,))
    l_hat, intensity = (np.asarray(a) for a in light.illuminate_samples(p))
    cos = l_hat @ np.asarray(n)
    r = 2.0 * cos[:, None] * np.asarray(n) - l_hat
    lobe = np.where(cos > 0, np.clip(r @ unit(eye), 0, None) ** 5.0, 0.0)
    expected = 0.3 * np.sum(intensity[:, 0] * lobe * np.asarray(vis))
    assert expected > 0.0
    assert float(s[0]) == pytest.approx(expected, rel=1e-12)


# ---------------------------------------------------------------------------
# Mitsuba's rectangle: corners and emitting side
# ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    "matrix",
    [
        np.eye(4),
        geometry.scale((1.0, -1.0, 1.0)),  # a mirror: Mitsuba keeps the normal M^-T z
        geometry.translate((0.3, 1.0, 2.0)) @ geometry.rotate((1, 0, 0), 90.0) @ geometry.scale((2.0, 3.0, 1.0)),
        geometry.look_at_matrix((1.0, 3.0, 1.0), (0.0, -1.0, 0.0), (0.0, 1.0, 0.0)) @ geometry.scale(0.6),
    ],
)
def test_from_to_world_matches_mitsuba_rectangle(mitsuba_scalar, matrix):
    mi = mitsuba_scalar
    shape = mi.load_dict({"type": "rectangle", "to_world": mi.ScalarTransform4f(matrix.tolist()), "emitter": {"type": "area"}})
    light = ds.AreaLight.from_to_world(matrix)
    ps = shape.sample_position(0.0, mi.Point2f(0.3, 0.6))
    np.testing.assert_allclose(np.asarray(light.normal), np.asarray(ps.n), atol=1e-6)  # Mitsuba: float32
    assert float(light.area) == pytest.approx(shape.surface_area(), rel=1e-6)
    mitsuba_corners = [np.asarray(shape.sample_position(0.0, mi.Point2f(u, v)).p, dtype=np.float64) for u, v in ((0, 0), (1, 0), (1, 1), (0, 1))]
    corners = {tuple(np.round(c, 5)) for c in mitsuba_corners}
    assert corners == {tuple(np.round(c, 5)) for c in np.asarray(light.vertices)}
    # and Mitsuba's emitter shines on that side: radiance seen from +n, none from -n
    si = mi.SurfaceInteraction3f()
    si.wi = mi.Vector3f(0.0, 0.0, 1.0)  # local frame: along the shading normal
    assert float(shape.emitter().eval(si)[0]) > 0.0
    si.wi = mi.Vector3f(0.0, 0.0, -1.0)
    assert float(shape.emitter().eval(si)[0]) == 0.0


def test_flip_normals_reverses_the_side():
    m = geometry.translate((0.0, 2.0, 0.0))
    np.testing.assert_allclose(ds.AreaLight.from_to_world(m, flip_normals=True).normal, [0.0, 0.0, -1.0])


# ---------------------------------------------------------------------------
# A visible emitter, gradients
# ---------------------------------------------------------------------------
def lamp_scene(width=24, height=24, *, eye=(0.0, 0.5, 3.0), black=True, extra_lights=()):
    # a 1 x 1 lamp above the ball, facing down and towards the camera: n_e = (0, -sin 60, cos 60)
    lamp_to_world = geometry.translate((0.0, 1.2, 0.5)) @ geometry.rotate((1.0, 0.0, 0.0), 60.0) @ geometry.scale(0.5)
    lamp = ds.AreaLight.from_to_world(lamp_to_world, intensity=(4.0, 3.0, 2.0), samples=9, shape="lamp")
    floor_to_world = geometry.translate((0.0, -1.0, 0.0)) @ geometry.rotate((1, 0, 0), -90.0) @ geometry.scale(2.0)
    floor = geometry.rectangle(floor_to_world, resolution=4)
    ball = geometry.icosphere(center=(0.3, -0.5, 0.2), radius=0.4, level=1)
    shapes = [
        ds.Shape(geometry.rectangle(lamp_to_world), ds.Phong(kd=0.0, ka=0.0) if black else ds.lambertian(0.3), name="lamp"),
        ds.Shape(ball, ds.Phong(kd=(0.6, 0.4, 0.3), ks=(0.3, 0.3, 0.3), n=15.0), name="ball"),
        ds.Shape(floor, ds.lambertian(0.5), name="floor"),
    ]
    cam = ds.Camera.look_at(eye, (0.0, -0.2, 0.0), fov=60.0, width=width, height=height)
    return ds.Scene(cam, shapes, [lamp, *extra_lights], ds.AmbientLight(0.05))


def test_visible_emitter_shows_its_radiance():
    # The lamp faces the camera: its black front pixels are exactly L_e; seen from behind, the
    # emitter is dark.
    scene = lamp_scene(32, 32)
    renderer = ds.prepare(scene)
    img = np.asarray(renderer(scene.params))
    g = renderer.gbuffer
    on_lamp = np.asarray(g.front) & (np.asarray(g.material_id) == 0)
    assert on_lamp.sum() > 10
    np.testing.assert_allclose(img[on_lamp], np.broadcast_to([4.0, 3.0, 2.0], (on_lamp.sum(), 3)), rtol=1e-13)
    np.testing.assert_allclose(np.asarray(renderer.emission(scene.params))[on_lamp], img[on_lamp], rtol=1e-13)
    behind = lamp_scene(32, 32, eye=(0.0, 2.5, -2.0))
    renderer_b = ds.prepare(behind)
    gb = renderer_b.gbuffer
    back = np.asarray(gb.hit) & ~np.asarray(gb.front) & (np.asarray(gb.material_id) == 0)
    assert back.sum() > 10
    assert float(np.abs(np.asarray(renderer_b(behind.params))[back]).max()) == 0.0


def test_gradients_match_central_differences():
    # kd, ks, n of the ball and the area light's L_e (and a point light's intensity), with
    # shadows (~3 % of the (pixel, lamp sample) pairs are shadowed, by the ball) and the sampled
    # area light: jax.grad vs a float64 central difference with h = 1e-4. The image is linear in
    # kd, ks and the intensities (the loss quadratic: the difference is exact but for round-off);
    # in n the truncation error h^2 f'''/6 and the round-off eps |f| / h are each < 1e-9 of the
    # gradient (measured at most 1.1e-9), so 1e-7 holds both with margin.
    scene = lamp_scene(16, 16, black=False, extra_lights=(ds.PointLight((1.5, 2.0, 1.5), 6.0),))
    assert {"shadows", "area", "specular"} <= scene.effects
    renderer = ds.prepare(scene)
    assert 0.0 < float(np.mean(np.asarray(renderer.visibility[0]) == 0.0)) < 0.5
    params = scene.params
    weights = jnp.linspace(0.5, 1.5, 16 * 16 * 3).reshape(16, 16, 3)
    target = np.asarray(renderer(params)) * 0.8

    def loss(p):
        return jnp.sum(weights * (renderer(p) - target) ** 2)

    leaves = {
        "kd": lambda p: p.materials[1].kd,
        "ks": lambda p: p.materials[1].ks,
        "n": lambda p: p.materials[1].n,
        "area.intensity": lambda p: p.lights[0].intensity,
        "point.intensity": lambda p: p.lights[1].intensity,
    }

    def loss_of(values):  # the gradient of these leaves alone: the lights' positions' would triple the compile
        p = params
        for where, x in zip(leaves.values(), values):
            p = eqx.tree_at(where, p, x)
        return loss(p)

    grads = dict(zip(leaves, jax.grad(loss_of)(tuple(where(params) for where in leaves.values()))))
    assert all_finite(grads)
    for name, where in leaves.items():
        x0 = np.asarray(where(params), dtype=np.float64)
        fd = central_difference(lambda x: loss(eqx.tree_at(where, params, jnp.asarray(x))), x0, h=1e-4)
        g = np.asarray(grads[name])
        assert np.abs(fd).max() > 0, name
        np.testing.assert_allclose(g, fd, rtol=1e-7, atol=1e-7 * np.abs(fd).max(), err_msg=name)


def test_light_touching_the_floor_is_finite():
    # An area light standing on the floor (its lower edge in the floor's plane): floor points on
    # that edge see it at r -> 0. Values and gradients stay finite, with and without shadows.
    # The whole image and its gradient with every parameter: Gouraud (the floor's vertices on
    # the light's edge and corners are shaded) without shadows, flat with them; the gradient
    # once, with shadows (one compile of the full renderer's gradient takes ~10 s; the point
    # checks below take both effect sets to the singular points themselves).
    floor = geometry.rectangle(geometry.rotate((1, 0, 0), -90.0) @ geometry.scale(2.0), resolution=8)
    wall = ds.AreaLight([(-0.5, 0.0, 0.0), (0.5, 0.0, 0.0), (0.5, 1.0, 0.0), (-0.5, 1.0, 0.0)], intensity=2.0)  # faces +z
    cam = ds.Camera.look_at((0.0, 2.0, 3.0), (0.0, 0.0, 0.0), fov=50.0, width=16, height=16)
    scene = ds.Scene(cam, [ds.Shape(floor, ds.Phong(kd=0.5, ks=0.2, n=10.0))], [wall])
    for effects, shading in ((scene.effects, "gouraud"), (scene.effects | {"shadows"}, "flat")):
        renderer = ds.prepare(scene, effects=effects, shading=shading)
        assert all_finite(renderer(scene.params))
    assert all_finite(jax.grad(lambda p: renderer(p).sum())(scene.params))
    # and at the singular points themselves: floor points on the light's lower edge and at its
    # corners, for the parallelogram and for the same wall as an emitting mesh of two triangles
    # (its corner (-0.5, 0, 0) is a vertex of both, the end of their shared diagonal)
    m = ds.Phong(kd=0.5, ks=0.2, n=10.0)
    corners = np.asarray(wall.vertices)
    mesh_wall = ds.MeshAreaLight(np.array([corners[[0, 1, 2]], corners[[0, 2, 3]]]), intensity=2.0, samples=16)
    assert np.allclose(np.asarray(mesh_wall.normals), [0.0, 0.0, 1.0])  # facing +z, as the wall does
    for light0, eff in itertools.product((wall, mesh_wall), (frozenset({"diffuse", "specular", "area"}),
                                                              frozenset({"diffuse", "specular", "area", "shadows"}))):

        @jax.jit  # one compile per light and effect set, not an eager dispatch of every primitive per point
        def value_and_grads(kd, intensity, p, eff=eff, light0=light0):
            def f(kd, intensity):
                light = eqx.tree_at(lambda l: l.intensity, light0, intensity)
                a, d, s = local_illumination(p, jnp.array([0.0, 1.0, 0.0]), jnp.array([0.0, 2.0, 3.0]),
                                             eqx.tree_at(lambda q: q.kd, m, kd), (light,), None, None, eff)
                return jnp.sum(a + d + s)

            return jax.value_and_grad(f, argnums=(0, 1))(kd, intensity)

        for p in ((0.0, 0.0, 0.0), (0.5, 0.0, 0.0), (-0.5, 0.0, 0.0), (0.2, 0.0, 1e-9)):
            value, grads = value_and_grads(m.kd, light0.intensity, jnp.asarray(p, dtype=jnp.float64))
            assert np.isfinite(float(value)) and all_finite(grads), (type(light0).__name__, p, eff)
            # in the wall's plane the floor sees it edge-on (0); just in front it sees it
            assert (float(value) > 0.0) == (p[2] > 0.0), (type(light0).__name__, p, eff, float(value))


# ---------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------
class TestErrors:
    def test_not_a_parallelogram(self):
        bad = SQUARE_DOWN.copy()
        bad[2] += [0.1, 0.0, 0.0]
        with pytest.raises(ValueError, match="AreaLight.vertices.*parallelogram"):
            ds.AreaLight(bad)
        with pytest.raises(ValueError, match="AreaLight.vertices"):
            ds.AreaLight(SQUARE_DOWN[:3])

    def test_zero_area(self):
        with pytest.raises(ValueError, match="AreaLight.vertices.*zero area"):
            ds.AreaLight([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (2.0, 0.0, 0.0), (1.0, 0.0, 0.0)])
        with pytest.raises(ValueError, match="AreaLight.vertices.*zero area"):
            ds.AreaLight(np.zeros((4, 3)))

    @pytest.mark.parametrize("samples", [0, 2, 15, -4, 2.5, True])
    def test_samples_not_a_perfect_square(self, samples):
        with pytest.raises(ValueError, match="AreaLight.samples"):
            ds.AreaLight(SQUARE_DOWN, samples=samples)

    def test_negative_intensity(self):
        with pytest.raises(ValueError, match="AreaLight.intensity"):
            ds.AreaLight(SQUARE_DOWN, intensity=(1.0, -0.1, 1.0))

    def test_unknown_shape_name(self):
        cam = ds.Camera.look_at((0, 0, 3.0), (0, 0, 0))
        with pytest.raises(ValueError, match="AreaLight.shape"):
            ds.Scene(cam, [ds.Shape(geometry.rectangle(), ds.lambertian(0.5), name="floor")], [ds.AreaLight(SQUARE_DOWN, shape="lamp")])
        with pytest.raises(ValueError, match="AreaLight.shape"):
            ds.AreaLight(SQUARE_DOWN, shape=3)

    def test_illuminate_points_to_samples(self):
        with pytest.raises(TypeError, match="illuminate_samples"):
            ds.AreaLight(SQUARE_DOWN).illuminate(jnp.zeros(3))


# ---------------------------------------------------------------------------
# Emitting meshes (MeshAreaLight): a sphere's closed form, a square as two triangles
# ---------------------------------------------------------------------------
def _sphere_light(samples, level=5, radius=0.3, centre=(0.0, 0.0, 2.0)):
    ball = geometry.icosphere(centre, radius, level=level)
    return ds.MeshAreaLight.from_mesh(ball.vertices, ball.faces, ball.normals, samples=samples), ball


@jax.jit
def _sampled_factor(light, p, n):
    l_hat, intensity = light.illuminate_samples(p)
    return jnp.sum(intensity[:, 0] * jnp.clip(l_hat @ n, 0.0, None)) * np.pi


def _factor(light, p, n):
    """``integral max(0, cos) cos' / r^2 dA`` from the light's samples (``I_p,j`` times ``pi``)."""
    return float(_sampled_factor(light, p, n))


@jax.jit
def _exact_factor(light, p, n):
    """Lambert's formula summed over the emitting mesh's triangles (``lambert_polygon``)."""
    return jnp.sum(jax.vmap(lambda t, m: lambert_polygon(p, n, t, m))(light.triangles, light.normals))


def test_a_sphere_emitter_gives_the_closed_form_irradiance():
    """A Lambertian sphere of radius R at distance d, seen by a point facing its centre: ``pi (R / d)^2``.

    Lambert's formula summed over the level-5 icosphere's 20480 triangles (the
    exact diffuse term) is that closed form to the tessellation's area deficit
    (the mesh is inscribed: its projected disc is smaller, by about 1e-3 at
    level 5); the stratified samples converge to it, and the Morton order keeps
    1024 samples within 1% (in the icosphere's own face order they were 49% off).
    """
    R, d = 0.3, 2.0
    p, n = jnp.array([0.0, 0.0, 0.0]), jnp.array([0.0, 0.0, 1.0])
    closed = np.pi * (R / d) ** 2
    light, _ = _sphere_light(1024)
    exact = float(_exact_factor(light, p, n))
    assert abs(exact / closed - 1) < 2e-3, exact / closed
    errors = {S: abs(_factor(_sphere_light(S)[0], p, n) / exact - 1) for S in (256, 1024, 16384)}
    assert errors[1024] < 1e-2 and errors[16384] < 1e-3, errors
    # through the shading stage: a diffuse point under the sphere, without shadows (exact) and with (sampled)
    mat = ds.lambertian(1.0)
    out = shade(p, n, jnp.array([0.0, 1.0, 1.0]), mat, (light,), None, None, DIFFUSE_AREA)
    np.testing.assert_allclose(float(out[1][0]), exact / np.pi, rtol=1e-9)
    out = shade(p, n, jnp.array([0.0, 1.0, 1.0]), mat, (light,), None, None, SAMPLED, (jnp.ones(1024),))
    np.testing.assert_allclose(float(out[1][0]), _factor(light, p, n) / np.pi, rtol=1e-9)


def test_a_square_as_two_triangles_is_the_parallelogram_light():
    """Split into two triangles, a square lamp's exact diffuse term is the AreaLight's; its samples converge to it."""
    square = ds.AreaLight(SQUARE_DOWN)
    light = ds.MeshAreaLight(np.array([SQUARE_DOWN[[0, 1, 2]], SQUARE_DOWN[[0, 2, 3]]]), samples=4096)
    np.testing.assert_allclose(np.asarray(light.normals), [[0, 0, -1], [0, 0, -1]], atol=1e-15)
    for p, n in ((jnp.array([0.3, -0.2, 0.0]), jnp.array([0.0, 0.0, 1.0])), (jnp.array([1.5, 0.0, 0.5]), jnp.array(unit((-1.0, 0.0, 1.0))))):
        reference = float(lambert_polygon(p, n, square.vertices, square.normal))
        out = shade(p, n, jnp.array([0.0, 0.0, 3.0]), ds.lambertian(1.0), (light,), None, None, DIFFUSE_AREA)
        np.testing.assert_allclose(float(out[1][0]) * np.pi, reference, rtol=1e-10)
        assert abs(_factor(light, p, n) / reference - 1) < 2e-3


def test_mesh_emitter_orientation_follows_the_shading_normals_and_flip():
    """Mitsuba emits on the shading normal's side: a triangle wound against its vertex normals is turned; flip_normals turns all."""
    v = np.array([(0.0, 0.0, 1.0), (1.0, 0.0, 1.0), (0.0, 1.0, 1.0)])  # wound to face +z
    down = np.tile((0.0, 0.0, -1.0), (3, 1))
    assert np.asarray(ds.MeshAreaLight.from_mesh(v, [(0, 1, 2)]).normals)[0, 2] == 1.0
    assert np.asarray(ds.MeshAreaLight.from_mesh(v, [(0, 1, 2)], down).normals)[0, 2] == -1.0
    assert np.asarray(ds.MeshAreaLight.from_mesh(v, [(0, 1, 2)], down, flip_normals=True).normals)[0, 2] == 1.0


@pytest.mark.parametrize(
    "triangles, samples, phrase",
    [
        (np.zeros((2, 3)), 16, r"triangles must have shape \(T, 3, 3\)"),
        (np.zeros((1, 3, 3)), 16, r"span zero area"),
        (np.full((1, 3, 3), np.nan), 16, r"must be finite"),
        (SQUARE_DOWN[None, :3], 0, r"samples must be an integer >= 1, got 0"),
        (SQUARE_DOWN[None, :3], 2.5, r"samples must be an integer >= 1, got 2.5"),
    ],
)
def test_mesh_emitter_bad_input(triangles, samples, phrase):
    with pytest.raises(ValueError, match=phrase):
        ds.MeshAreaLight(triangles, samples=samples)


def test_mesh_emitter_gradient_of_its_radiance_is_finite_and_right():
    """d(image)/d(L_e) through a sampled sphere emitter over a floor: float64 central differences."""
    light, ball = _sphere_light(64, level=2, radius=0.3, centre=(0.0, 0.6, 0.0))
    floor = geometry.rectangle(geometry.translate((0.0, -0.5, 0.0)) @ geometry.rotate((1, 0, 0), -90.0) @ geometry.scale(2.0), resolution=2)
    light = ds.MeshAreaLight.from_mesh(ball.vertices, ball.faces, ball.normals, intensity=2.0, samples=64, shape="lamp")
    shapes = [ds.Shape(ball, ds.Phong(kd=0.0, ka=0.0), name="lamp"), ds.Shape(floor, ds.lambertian(0.5), name="floor")]
    cam = ds.Camera.look_at((0.0, 1.5, 3.0), (0.0, -0.3, 0.0), fov=50.0, width=12, height=12)
    scene = ds.Scene(cam, shapes, [light])
    assert {"area", "shadows"} <= scene.effects
    r = ds.prepare(scene, dtype=jnp.float64)

    def loss(le):
        lights = (eqx.tree_at(lambda l: l.intensity, scene.params.lights[0], le),)
        return jnp.sum(r(scene.params._replace(lights=lights)) ** 2)

    le = jnp.array([2.0, 1.0, 0.5])
    g = jax.grad(loss)(le)
    assert all_finite(g)
    np.testing.assert_allclose(np.asarray(g), central_difference(loss, le, 1e-4), rtol=1e-6)
