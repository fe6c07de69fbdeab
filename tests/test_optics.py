"""The optics kernels of _numerics (reflect, refract, Fresnel) against closed forms and numpy, and at their singular points.

References are independent of the kernels' code: Fresnel's sine and tangent
laws in angles (numpy), the textbook values for glass (n = 1.5), Snell's law
checked with cross products, and float64 central differences for gradients.
Conventions are _numerics's: ``d`` toward the surface, ``n`` on the incident
side, ``eta = n_i / n_t``.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffshade import _numerics as nm
from helpers import central_difference, fresnel_angles

N_GLASS = 1.5
AIR_TO_GLASS = 1.0 / N_GLASS
GLASS_TO_AIR = N_GLASS
THETA_CRITICAL = np.arcsin(1.0 / N_GLASS)
#: Exactly on a critical angle in float64: n = 1.25 to 1, sin 0.8, cos 0.6
#: (a 3-4-5 triangle; test_the_345_critical_angle_is_exact).
ETA_345, COS_345 = 1.25, 0.6
NORMAL = jnp.array([0.0, 0.0, 1.0])
#: A fixed direction to project refracted vectors on: a scalar for jax.grad.
PROBE = jnp.array([0.3, -0.5, 0.7])


def incident(theta):
    """Unit direction toward the surface z = 0 (normal +z) at angle ``theta`` from the normal, in the x-z plane."""
    return jnp.stack([jnp.sin(theta), 0.0 * theta, -jnp.cos(theta)])


def random_pairs(n, seed):
    """``n`` unit normals and unit incident directions with ``d . n < 0`` (numpy)."""
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=(n, 3))
    normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d *= -np.sign(np.sum(d * normal, axis=-1, keepdims=True))
    return d, normal


def jitted(f):
    """``jax.jit(f)`` on float64 arrays: one compilation per shape, however the numbers are written (the file stays fast)."""
    f = jax.jit(f)
    return lambda *xs: f(*(jnp.asarray(x, dtype=jnp.float64) for x in xs))


refract = jitted(nm.refract)
reflect = jitted(nm.reflect)
fresnel = jitted(nm.fresnel_dielectric)
fresnel_sp = jitted(nm.fresnel_dielectric_sp)
fresnel_grad = jitted(jax.grad(nm.fresnel_dielectric, argnums=(0, 1)))
#: d t / d(d, n, eta), and d(R_s, R_p) / d(cos_i, eta)
refract_jacobian = jitted(jax.jacfwd(lambda d, n, eta: nm.refract(d, n, eta)[0], argnums=(0, 1, 2)))
sp_jacobian = jitted(jax.jacfwd(lambda c, e: jnp.stack(nm.fresnel_dielectric_sp(c, e)), argnums=(0, 1)))


def _refract_probe(theta, eta):
    """``t . PROBE`` for a ray at angle ``theta``: a scalar to take gradients of."""
    return nm.dot3(nm.refract(incident(theta), NORMAL, eta)[0], PROBE)


def _fresnel_at(theta, eta):
    return nm.fresnel_dielectric(jnp.cos(theta), eta)


refract_probe, fresnel_at = jitted(_refract_probe), jitted(_fresnel_at)
#: d/d(theta, eta) of each
GRADIENT = {refract_probe: jitted(jax.grad(_refract_probe, argnums=(0, 1))),
            fresnel_at: jitted(jax.grad(_fresnel_at, argnums=(0, 1)))}


class TestFresnelValues:
    def test_normal_incidence_air_to_glass_is_four_percent(self):
        assert abs(float(fresnel(1.0, AIR_TO_GLASS)) - 0.04) < 1e-12
        r_s, r_p = fresnel_sp(1.0, AIR_TO_GLASS)
        assert abs(float(r_s) - 0.04) < 1e-12 and abs(float(r_p) - 0.04) < 1e-12

    def test_eighty_degrees(self):
        theta = np.radians(80.0)
        r_s, r_p = fresnel_angles(theta, N_GLASS)
        f = float(fresnel(np.cos(theta), AIR_TO_GLASS))
        assert round(f, 4) == 0.3877
        assert abs(f - 0.5 * (r_s + r_p)) < 1e-13

    @pytest.mark.parametrize("eta", [AIR_TO_GLASS, GLASS_TO_AIR, 1.0 / 2.4, 1.33])
    def test_sp_match_sine_and_tangent_laws(self, eta):
        # angles short of the critical one where eta > 1
        top = np.arcsin(1.0 / eta) if eta > 1 else np.pi / 2
        theta = np.linspace(0.05, 0.98, 9) * top
        r_s, r_p = fresnel_sp(jnp.cos(theta), eta)
        e_s, e_p = fresnel_angles(theta, 1.0 / eta)
        np.testing.assert_allclose(r_s, e_s, rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose(r_p, e_p, rtol=1e-9, atol=1e-15)

    @pytest.mark.parametrize("eta", [AIR_TO_GLASS, GLASS_TO_AIR])
    def test_brewster_angle_p_vanishes(self, eta):
        theta_b = np.arctan(1.0 / eta)  # arctan(n_t / n_i)
        r_s, r_p = fresnel_sp(np.cos(theta_b), eta)
        assert abs(float(r_p)) < 1e-28
        assert float(r_s) > 0.05

    def test_glass_to_air_total_beyond_critical(self):
        beyond = np.cos(THETA_CRITICAL + np.array([1e-7, 1e-3, 0.1, 0.5]))
        np.testing.assert_array_equal(fresnel(jnp.asarray(beyond), GLASS_TO_AIR), 1.0)
        # at the float64 critical angle cos_t^2 is a rounding error, ~eps: F = 1 - 2 cos_t (eta + 1/eta) / cos_i
        # with cos_t ~ sqrt(eps) ~ 1.5e-8 is 1 - 9e-8 (the exact critical angle: TestCriticalAngle)
        assert float(fresnel(np.cos(THETA_CRITICAL), GLASS_TO_AIR)) == pytest.approx(1.0, abs=1e-6)
        before = float(fresnel(np.cos(THETA_CRITICAL - 1e-7), GLASS_TO_AIR))
        assert 0.99 < before < 1.0
        # and well before it, the sine and tangent laws
        theta = THETA_CRITICAL - 0.01
        assert float(fresnel(np.cos(theta), GLASS_TO_AIR)) == pytest.approx(
            0.5 * sum(fresnel_angles(theta, 1.0 / GLASS_TO_AIR)), rel=1e-10)


class TestSnell:
    @pytest.mark.parametrize("eta", [AIR_TO_GLASS, GLASS_TO_AIR, 0.9, 1.33])
    def test_random_directions(self, eta):
        d, normal = random_pairs(400, seed=int(eta * 100))
        t, tir = refract(jnp.asarray(d), jnp.asarray(normal), eta)
        t, tir = np.asarray(t), np.asarray(tir)
        sin_i = np.linalg.norm(np.cross(d, normal), axis=-1)
        np.testing.assert_array_equal(tir, eta * sin_i > 1.0)
        go = ~tir
        assert go.sum() > 50
        t, d, normal, sin_i = t[go], d[go], normal[go], sin_i[go]
        np.testing.assert_allclose(np.linalg.norm(np.cross(t, normal), axis=-1), eta * sin_i, atol=1e-13)
        np.testing.assert_allclose(np.linalg.norm(t, axis=-1), 1.0, atol=1e-14)
        assert np.all(np.sum(t * normal, axis=-1) < 0)  # on the far side
        np.testing.assert_allclose(np.sum(t * np.cross(d, normal), axis=-1), 0.0, atol=1e-14)  # in the plane
        # built another way: along the surface tangent of d, then down the normal
        cos_i = -np.sum(d * normal, axis=-1, keepdims=True)
        tangent = d + cos_i * normal
        tangent /= np.linalg.norm(tangent, axis=-1, keepdims=True)
        sin_t = eta * sin_i[:, None]
        np.testing.assert_allclose(t, sin_t * tangent - np.sqrt(1.0 - sin_t**2) * normal, atol=1e-12)

    def test_tir_returns_zero(self):
        t, tir = refract(incident(jnp.asarray(THETA_CRITICAL + 0.2)), NORMAL, GLASS_TO_AIR)
        assert bool(tir) and np.all(np.asarray(t) == 0.0)


class TestReflect:
    def test_angle_unit_plane_involution(self):
        d, normal = random_pairs(200, seed=3)
        r = np.asarray(reflect(jnp.asarray(d), jnp.asarray(normal)))
        np.testing.assert_allclose(np.sum(r * normal, axis=-1), -np.sum(d * normal, axis=-1), atol=1e-15)
        np.testing.assert_allclose(np.linalg.norm(r, axis=-1), 1.0, atol=1e-15)
        np.testing.assert_allclose(np.sum(r * np.cross(d, normal), axis=-1), 0.0, atol=1e-15)
        np.testing.assert_allclose(np.cross(r, normal), np.cross(d, normal), atol=1e-15)  # same tangential part
        np.testing.assert_allclose(reflect(jnp.asarray(r), jnp.asarray(normal)), d, atol=1e-15)


class TestCriticalAngle:
    """Glass to air (eta = 1.5), where cos_t = sqrt(.) has an infinite derivative."""

    @pytest.mark.parametrize("side", [-1.0, 1.0])
    def test_either_side_gradients_are_central_differences(self, side):
        # 1e-7 from the critical angle, steps of 1e-10 stay on that side
        theta, h = THETA_CRITICAL + side * 1e-7, 1e-10
        for f in (refract_probe, fresnel_at):
            assert np.isfinite(float(f(theta, GLASS_TO_AIR)))
            g_theta, g_eta = GRADIENT[f](theta, GLASS_TO_AIR)
            fd_theta = central_difference(lambda x: f(x, GLASS_TO_AIR), theta, h=h)
            fd_eta = central_difference(lambda x: f(theta, x), GLASS_TO_AIR, h=h)
            if side > 0:  # total internal reflection: t = 0, F = 1, flat
                assert float(g_theta) == 0.0 and float(g_eta) == 0.0 and fd_theta == 0.0 and fd_eta == 0.0
            else:
                assert abs(float(g_theta)) > 1e2  # steep: the sqrt's slope near its zero
                assert float(g_theta) == pytest.approx(float(fd_theta), rel=1e-5)
                assert float(g_eta) == pytest.approx(float(fd_eta), rel=1e-5)

    def test_the_345_critical_angle_is_exact(self):
        cos_t, tir = jitted(nm._cos_transmitted)(COS_345, ETA_345)  # as the kernels compute it
        assert float(cos_t) == 0.0 and not bool(tir)

    def test_exactly_critical_finite(self):
        d = jnp.array([0.8, 0.0, -COS_345])
        t, tir = refract(d, NORMAL, ETA_345)
        assert not bool(tir)
        np.testing.assert_allclose(t, [1.0, 0.0, 0.0], atol=1e-15)  # grazing along the surface
        jac = refract_jacobian(d, NORMAL, ETA_345)
        assert all(np.all(np.isfinite(j)) for j in jac)
        assert float(fresnel(COS_345, ETA_345)) == 1.0
        for g in sp_jacobian(COS_345, ETA_345):
            assert np.all(np.isfinite(g))

    def test_deep_in_tir_gradients_zero(self):
        d = jnp.asarray(incident(jnp.asarray(1.2)))
        jac = refract_jacobian(d, NORMAL, GLASS_TO_AIR)
        assert all(np.all(np.asarray(j) == 0.0) for j in jac)


class TestGrazingAndIndexMatched:
    @pytest.mark.parametrize("eta", [AIR_TO_GLASS, GLASS_TO_AIR, 1.0])
    def test_grazing_values_and_gradients(self, eta):
        f = float(fresnel(0.0, eta))
        g_cos, g_eta = fresnel_grad(0.0, eta)
        assert np.isfinite(float(g_cos)) and np.isfinite(float(g_eta))
        if eta == 1.0:
            assert f == 0.0  # the chosen value of the 0/0 limit
        else:
            assert f == 1.0
            assert abs(float(g_eta)) < 1e-14  # R = 1 for every eta at grazing: 0 up to rounding
        if eta < 1.0:
            # d/dcos_i of (R_s + R_p)/2 at cos_i = 0: -2 (eta + 1/eta) / sqrt(1 - eta^2)
            assert float(g_cos) == pytest.approx(-2.0 * (eta + 1.0 / eta) / np.sqrt(1.0 - eta**2), rel=1e-12)
        elif eta > 1.0:
            assert float(g_cos) == 0.0

    def test_grazing_refract(self):
        d = jnp.array([1.0, 0.0, 0.0])
        for eta in (AIR_TO_GLASS, 1.0):
            t, tir = refract(d, NORMAL, eta)
            assert not bool(tir)
            jac = refract_jacobian(d, NORMAL, eta)
            assert all(np.all(np.isfinite(j)) for j in jac)
        np.testing.assert_array_equal(refract(d, NORMAL, 1.0)[0], d)
        t_glass = refract(d, NORMAL, AIR_TO_GLASS)[0]
        np.testing.assert_allclose(t_glass, [AIR_TO_GLASS, 0.0, -np.sqrt(1.0 - AIR_TO_GLASS**2)], atol=1e-15)
        assert bool(refract(d, NORMAL, GLASS_TO_AIR)[1])

    def test_index_matched(self):
        cos_i = jnp.array([1.0, 0.9, 0.5, 0.1, 1e-3])
        np.testing.assert_array_equal(fresnel(cos_i, 1.0), 0.0)
        d, normal = random_pairs(50, seed=7)
        t, tir = refract(jnp.asarray(d), jnp.asarray(normal), 1.0)
        assert not np.any(tir)
        np.testing.assert_array_equal(t, d)
        # dF/deta = 0 at eta = 1 (F goes as (eta - 1)^2); refract's eta-gradient is the central difference
        g = fresnel_grad(0.5, 1.0)[1]
        assert abs(float(g)) < 1e-12
        theta = 0.6
        g_eta = GRADIENT[refract_probe](theta, 1.0)[1]
        fd = central_difference(lambda e: refract_probe(theta, e), 1.0)
        assert float(g_eta) == pytest.approx(float(fd), rel=1e-7)

    def test_normal_incidence_gradients(self):
        # cos_i = 1: the Fresnel slope in eta is d/deta ((eta - 1)/(eta + 1))^2 = 4 (eta - 1)/(eta + 1)^3
        eta = AIR_TO_GLASS
        g_cos, g_eta = fresnel_grad(1.0, eta)
        assert float(g_eta) == pytest.approx(4.0 * (eta - 1.0) / (eta + 1.0) ** 3, rel=1e-12)
        fd = central_difference(lambda c: fresnel(c, eta), 1.0, h=1e-6)
        assert float(g_cos) == pytest.approx(float(fd), rel=1e-6, abs=1e-12)
