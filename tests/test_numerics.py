"""Every helper of _numerics at its singular point: finite value, finite gradient,
and the gradient equal to a float64 central difference wherever one exists."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from diffshade import _numerics as nm
from helpers import central_difference


def grad_fd(f, x, h=1e-6):
    return central_difference(f, np.asarray(x, dtype=np.float64), h=h)


class TestSafeSqrt:
    def test_values(self):
        x = jnp.array([-1.0, 0.0, 1e-300, 4.0])
        np.testing.assert_allclose(nm.safe_sqrt(x), [0.0, 0.0, np.sqrt(1e-300), 2.0], rtol=1e-15)

    def test_gradient_finite_at_zero(self):
        g = jax.grad(nm.safe_sqrt)(0.0)
        assert np.isfinite(g) and g == 0.0

    def test_gradient_matches_fd(self):
        x = 2.3
        assert np.isclose(jax.grad(nm.safe_sqrt)(x), 0.5 / np.sqrt(x), rtol=1e-12)
        assert np.isclose(jax.grad(nm.safe_sqrt)(x), grad_fd(nm.safe_sqrt, x), rtol=1e-7)


class TestSafeNormalize:
    def test_gradient_finite_just_above_threshold(self):
        for scale in (1e-80, 1e-90):
            J = jax.jacobian(nm.safe_normalize)(jnp.array([scale, 0.0, 0.0]))
            assert np.all(np.isfinite(J))

    def test_zero_vector_gives_zero(self):
        v = jnp.zeros(3)
        assert np.all(nm.safe_normalize(v) == 0.0)
        J = jax.jacobian(nm.safe_normalize)(v)
        assert np.all(np.isfinite(J))

    def test_tiny_vector_is_unit(self):
        v = jnp.array([1e-80, 0.0, 0.0])
        np.testing.assert_allclose(nm.safe_normalize(v), [1.0, 0.0, 0.0], rtol=1e-15)

    def test_jacobian_matches_closed_form(self):
        v = jnp.array([0.3, -1.2, 2.0])
        r = np.linalg.norm(v)
        expected = (np.eye(3) - np.outer(v, v) / r**2) / r
        np.testing.assert_allclose(jax.jacobian(nm.safe_normalize)(v), expected, rtol=1e-12)

    def test_norm_gradient_at_zero_finite(self):
        g = jax.grad(nm.safe_norm)(jnp.zeros(3))
        assert np.all(np.isfinite(g))
        v = np.array([1.0, 2.0, 2.0])
        np.testing.assert_allclose(jax.grad(nm.safe_norm)(jnp.asarray(v)), v / 3.0, rtol=1e-12)


class TestSafePow:
    @pytest.mark.parametrize("x", [0.0, 1e-30, 1e-7, 0.5, 1.0])
    @pytest.mark.parametrize("n", [1.0, 10.0, 200.0])
    def test_value_and_grads_finite(self, x, n):
        v = nm.safe_pow(x, n)
        gx, gn = jax.grad(nm.safe_pow, argnums=(0, 1))(x, n)
        assert np.isfinite(v) and np.isfinite(gx) and np.isfinite(gn)
        assert np.isclose(v, x**n, rtol=1e-13, atol=0)

    def test_n200_at_cos_zero_tiny_and_one(self):
        # cos(alpha) = 0, 1e-30 and 1 with n = 200: 0, 1e-6000 (underflows to 0), 1.
        vals = [float(nm.safe_pow(x, 200.0)) for x in (0.0, 1e-30, 1.0)]
        assert vals == [0.0, 0.0, 1.0]
        gx, gn = jax.grad(nm.safe_pow, argnums=(0, 1))(1.0, 200.0)
        assert np.isclose(gx, 200.0) and gn == 0.0  # d/dn x^n = x^n log x = 0 at x = 1

    def test_negative_base_is_zero(self):
        assert nm.safe_pow(-0.3, 3.0) == 0.0
        assert np.isfinite(jax.grad(nm.safe_pow, argnums=(0, 1))(-0.3, 3.0)).all()

    @pytest.mark.parametrize("x,n", [(0.7, 1.0), (0.9, 50.0), (0.99, 200.0), (0.3, 2.5)])
    def test_grads_match_fd(self, x, n):
        gx, gn = jax.grad(nm.safe_pow, argnums=(0, 1))(x, n)
        fx = grad_fd(lambda a: nm.safe_pow(a, n), x, h=1e-7)
        fn = grad_fd(lambda a: nm.safe_pow(x, a), n, h=1e-6)
        assert np.isclose(gx, fx, rtol=1e-6)
        assert np.isclose(gn, fn, rtol=1e-6)

    def test_n1_slope_near_zero(self):
        # n = 1: d/dx x = 1 just above tiny, as a central difference says.
        assert np.isclose(jax.grad(nm.safe_pow)(1e-7, 1.0), 1.0)


class TestSafeDiv:
    def test_zero_denominator(self):
        v = nm.safe_div(1.0, 0.0)
        ga, gb = jax.grad(nm.safe_div, argnums=(0, 1))(1.0, 0.0)
        assert np.isfinite(v) and np.isfinite(ga) and np.isfinite(gb)

    def test_explicit_eps_and_sign(self):
        assert np.isclose(nm.safe_div(1.0, -1e-9, eps=1e-3), -1e3)
        assert np.isclose(nm.safe_div(1.0, 1e-9, eps=1e-3), 1e3)

    def test_ordinary_grads_match_fd(self):
        a, b = 1.5, -0.7
        ga, gb = jax.grad(nm.safe_div, argnums=(0, 1))(a, b)
        assert np.isclose(ga, 1 / b, rtol=1e-12)
        assert np.isclose(gb, grad_fd(lambda t: nm.safe_div(a, t), b), rtol=1e-7)


class TestSafeAcos:
    @pytest.mark.parametrize("x", [-1.0, 1.0, 1.0 + 1e-9])
    def test_finite_at_ends(self, x):
        assert np.isfinite(nm.safe_acos(x)) and np.isfinite(jax.grad(nm.safe_acos)(x))

    def test_value_and_grad_interior(self):
        x = 0.3
        assert np.isclose(nm.safe_acos(x), np.arccos(x), rtol=1e-15)
        assert np.isclose(jax.grad(nm.safe_acos)(x), -1 / np.sqrt(1 - x * x), rtol=1e-12)


class TestClampedDot:
    def test_grazing_gradient_is_central_difference(self):
        # At a . b = 0 exactly, the gradient is the mean of the one-sided slopes,
        # which is what a central difference measures.
        a = jnp.array([0.0, 0.0, 1.0])
        b = jnp.array([1.0, 0.0, 0.0])
        g = jax.grad(nm.clamped_dot, argnums=1)(a, b)
        fd = grad_fd(lambda t: nm.clamped_dot(a, jnp.asarray(t)), b)
        np.testing.assert_allclose(g, fd, atol=1e-9)

    @pytest.mark.parametrize("eps", [1e-7, -1e-7])
    def test_either_side_of_grazing(self, eps):
        a = jnp.array([0.0, 0.0, 1.0])
        b = jnp.array([1.0, 0.0, eps])
        assert np.isclose(nm.clamped_dot(a, b), max(eps, 0.0))
        g = jax.grad(nm.clamped_dot, argnums=1)(a, b)
        np.testing.assert_allclose(g, [0.0, 0.0, 1.0 if eps > 0 else 0.0])
