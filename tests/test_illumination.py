"""The local model at one point against closed forms written out by hand, and its
hard cases (grazing light, n = 200, a light at the surface) in value and gradient."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import AmbientLight, Attenuation, DepthCue, DirectionalLight, Phong, PointLight, SpotLight
from diffshade.shading.illumination import local_illumination
from diffshade.scene import EFFECTS
from helpers import central_difference

ALL = EFFECTS
ORIGIN = jnp.zeros(3)
UP = jnp.array([0.0, 0.0, 1.0])


def total(p, n_hat, eye, material, lights, ambient=None, depth_cue=None, effects=ALL):
    a, d, s = local_illumination(jnp.asarray(p), jnp.asarray(n_hat), jnp.asarray(eye), material, lights, ambient, depth_cue, effects)
    return a + d + s


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


class TestClosedForms:
    def test_lambert_inverse_square(self):
        # Point light straight above at height d: I = k_d I_p / d^2 (+ k_a I_a).
        m = Phong(kd=(0.2, 0.5, 0.8), ka=(0.1, 0.1, 0.1), ks=0.0)
        for d in (0.5, 1.0, 3.0):
            light = PointLight(position=(0.0, 0.0, d), intensity=(2.0, 3.0, 4.0))
            out = total(ORIGIN, UP, (1.0, 0.0, 1.0), m, (light,), AmbientLight(0.25))
            expected = np.array([0.2 * 2, 0.5 * 3, 0.8 * 4]) / d**2 + 0.1 * 0.25
            np.testing.assert_allclose(out, expected, rtol=1e-14)

    def test_lambert_cosine_law(self):
        m = Phong(kd=0.6, ks=0.0)
        for theta in (0.0, 30.0, 60.0, 89.0):
            t = np.radians(theta)
            light = DirectionalLight(direction=(-np.sin(t), 0.0, -np.cos(t)), intensity=1.5)
            out = total(ORIGIN, UP, (0.0, 0.0, 1.0), m, (light,))
            np.testing.assert_allclose(out, 0.6 * 1.5 * np.cos(t), rtol=1e-13, atol=1e-16)

    @pytest.mark.parametrize("form", ["classic", "modified", "blinn"])
    @pytest.mark.parametrize("n", [1.0, 7.0, 50.0])
    def test_specular_lobes(self, form, n):
        # Light at 40 degrees from the normal in the xz-plane, eye at 25 degrees on the other side
        # and out of the plane: expected values from the textbook formulas.
        L = unit([np.sin(np.radians(40)), 0.0, np.cos(np.radians(40))])
        V = unit([-np.sin(np.radians(25)), 0.2, np.cos(np.radians(25))])
        N = np.array([0.0, 0.0, 1.0])
        R = 2 * N.dot(L) * N - L
        H = unit(L + V)
        cos_t = N.dot(L)
        lobe = {
            "classic": max(R.dot(V), 0.0) ** n,
            "modified": (n + 2) / 2 * max(R.dot(V), 0.0) ** n * cos_t,
            "blinn": max(N.dot(H), 0.0) ** n,
        }[form]
        m = Phong(kd=0.3, ks=0.7, n=n, form=form)
        light = DirectionalLight(direction=-L, intensity=2.0)
        out = total(ORIGIN, N, V * 3.0, m, (light,))
        np.testing.assert_allclose(out, 2.0 * (0.3 * cos_t + 0.7 * lobe), rtol=1e-13)

    def test_mirror_configuration_gives_full_highlight(self):
        m = Phong(kd=0.0, ks=0.5, n=200.0)
        L = unit([1.0, 0.0, 1.0])
        light = DirectionalLight(direction=-L, intensity=1.0)
        out = total(ORIGIN, UP, np.array([-1.0, 0.0, 1.0]) * 5, m, (light,))
        np.testing.assert_allclose(out, 0.5, rtol=1e-12)

    def test_light_below_surface_contributes_nothing(self):
        m = Phong(kd=0.5, ks=0.5, n=3.0)
        light = DirectionalLight(direction=(0.3, 0.0, 1.0), intensity=1.0)  # travelling upwards: from below
        for form in ("classic", "modified", "blinn"):
            mm = Phong(kd=0.5, ks=0.5, n=3.0, form=form)
            np.testing.assert_array_equal(total(ORIGIN, UP, (0.0, 0.0, 2.0), mm, (light,)), 0.0)
        assert m.form == "classic"

    def test_attenuation_formula(self):
        att = Attenuation(c=0.5, l=0.25, q=0.125)
        for d in (0.1, 1.0, 4.0):
            assert np.isclose(att(d), 1.0 / (0.5 + 0.25 * d + 0.125 * d * d), rtol=1e-15)
        m = Phong(kd=1.0, ks=0.0)
        light = PointLight(position=(0.0, 0.0, 2.0), intensity=1.0, attenuation=att)
        np.testing.assert_allclose(total(ORIGIN, UP, (0, 0, 1.0), m, (light,)), 1 / (0.5 + 0.5 + 0.5), rtol=1e-14)

    def test_spot_mitsuba_profile(self):
        # Full inside beam_width, linear in angle to zero at cutoff_angle (Mitsuba 3's spot).
        spot = SpotLight(position=(0, 0, 0), direction=(0, 0, 1), cutoff_angle=20.0, beam_width=10.0)
        for gamma, expected in [(0.0, 1.0), (9.9, 1.0), (15.0, 0.5), (17.5, 0.25), (20.5, 0.0), (60.0, 0.0)]:
            assert np.isclose(spot.falloff(jnp.cos(jnp.deg2rad(gamma))), expected, atol=1e-12), gamma

    def test_spot_warn_profile(self):
        spot = SpotLight(direction=(0, 0, -1), profile="warn", exponent=8.0, cutoff_angle=60.0)
        for gamma in (0.0, 20.0, 45.0, 59.0):
            c = np.cos(np.radians(gamma))
            assert np.isclose(spot.falloff(c), c**8, rtol=1e-13)
        assert spot.falloff(np.cos(np.radians(61.0))) == 0.0

    def test_spot_light_irradiance(self):
        # A spot pointing straight down from height 2 at a point 2 tan(15 deg) off-axis.
        spot = SpotLight(position=(0, 0, 2.0), direction=(0, 0, -1), intensity=3.0, cutoff_angle=20.0, beam_width=10.0)
        x = 2.0 * np.tan(np.radians(15.0))
        d2 = 4.0 + x * x
        cos_t = 2.0 / np.sqrt(d2)
        out = total((x, 0.0, 0.0), UP, (0, 0, 5.0), Phong(kd=1.0, ks=0.0), (spot,))
        np.testing.assert_allclose(out, 3.0 * 0.5 * cos_t / d2, rtol=1e-12)

    def test_depth_cue(self):
        cue = DepthCue(near=1.0, far=5.0, alpha_near=1.0, alpha_far=0.2)
        m = Phong(kd=1.0, ks=0.0)
        light = DirectionalLight(direction=(0, 0, -1), intensity=1.0)
        for d, alpha in [(0.5, 1.0), (3.0, 0.6), (7.0, 0.2)]:
            out = total(ORIGIN, UP, (0, 0, d), m, (light,), depth_cue=cue)
            np.testing.assert_allclose(out, alpha, rtol=1e-13)

    @pytest.mark.parametrize("d, s", [(0.5, 0.9), (3.0, 0.6), (7.0, 0.3)])
    def test_depth_cue_blends_towards_the_cue_colour(self, d, s):
        # Foley, van Dam, Feiner and Hughes, Computer Graphics (2nd ed.), eq. 16.11:
        # I' = s_o I + (1 - s_o) I_dc, s_o linear in the distance between s_f (front)
        # and s_b (back). Here s = 0.9 up to distance 1, 0.3 beyond 5, linear between;
        # the eye straight above the lit point at height d, a light from straight
        # above: I = k_a I_a + k_d I_p + k_s I_p (R = V = N, cos(alpha) = 1).
        cue = DepthCue(near=1.0, far=5.0, alpha_near=0.9, alpha_far=0.3, color=(0.2, 0.4, 0.6))
        m = Phong(ka=0.5, kd=(0.2, 0.3, 0.4), ks=0.25, n=7.0)
        light = DirectionalLight(direction=(0, 0, -1), intensity=2.0)
        intensity = 0.5 * 0.1 + 2.0 * np.array([0.2, 0.3, 0.4]) + 2.0 * 0.25
        out = total(ORIGIN, UP, (0, 0, d), m, (light,), AmbientLight(0.1), depth_cue=cue)
        np.testing.assert_allclose(out, s * intensity + (1 - s) * np.array([0.2, 0.4, 0.6]), rtol=1e-13)

    def test_rendered_image_uses_the_same_depth_cue(self):
        # The renderer applies the depth cue per pixel (shading.algorithms); each pixel of a
        # Phong-shaded image must be local_illumination with the cue at that pixel's hit.
        floor = ds.geometry.rectangle(ds.geometry.rotate((1, 0, 0), -90.0) @ ds.geometry.scale(4.0))
        cam = ds.Camera.look_at((0, 2.0, 5.0), (0, 0, 0), fov=50.0, width=12, height=12)
        cue = ds.DepthCue(near=3.0, far=8.0, alpha_near=0.8, alpha_far=0.1, color=(0.3, 0.2, 0.1))
        m = Phong(ka=0.2, kd=0.6, ks=0.3, n=5.0)
        light = PointLight(position=(1.0, 3.0, 1.0), intensity=4.0)
        scene = ds.Scene(cam, [ds.Shape(floor, m)], [light], ambient=AmbientLight(0.5), depth_cue=cue)
        renderer = ds.prepare(scene, shading="phong")
        image = np.asarray(renderer(scene.params))
        g = renderer.gbuffer
        front = np.asarray(g.front)
        one = lambda p, n_hat: sum(local_illumination(p, n_hat, g.eye, m, (light,), AmbientLight(0.5), cue, ALL))  # noqa: E731
        expected = np.asarray(jax.vmap(jax.vmap(one))(g.position, g.shading_normal))
        assert front.sum() > 50
        np.testing.assert_allclose(image[front], expected[front], rtol=1e-12)

    def test_effects_drop_terms(self):
        m = Phong(kd=0.5, ks=0.5, n=2.0, ka=0.5)
        light = DirectionalLight(direction=(0, 0, -1), intensity=1.0)
        a, d, s = local_illumination(ORIGIN, UP, jnp.array([0, 0, 1.0]), m, (light,), AmbientLight(1.0), None, frozenset({"diffuse"}))
        assert float(a.sum()) == 0.0 and float(s.sum()) == 0.0 and float(d[0]) == 0.5


class TestHardCases:
    """Values finite, gradients finite and equal to float64 central differences."""

    material = Phong(kd=0.6, ks=0.4, n=20.0)

    def _grad_check(self, f, x, h=1e-6, rtol=1e-5, atol=1e-10):
        g = np.asarray(jax.grad(f)(jnp.asarray(x)))
        assert np.all(np.isfinite(g)), g
        fd = central_difference(f, x, h=h)
        np.testing.assert_allclose(g, fd, rtol=rtol, atol=atol)

    @pytest.mark.parametrize("eps", [0.0, 1e-7, -1e-7])
    def test_grazing_light(self, eps):
        # N.L = eps. The eye sits on the light's side, so R.V < 0 near grazing and the
        # specular term is 0 on both sides: the kink is the diffuse max(N.L, 0) alone.
        eye = jnp.array([3.0, 0.0, 1.0])

        def f(light_dir):
            light = DirectionalLight(direction=light_dir, intensity=1.0)
            return total(ORIGIN, UP, eye, self.material, (light,)).sum()

        d = np.array([-1.0, 0.0, -eps])
        value = float(f(jnp.asarray(d)))
        expected = 3 * 0.6 * max(eps, 0.0) / np.linalg.norm(d)
        assert np.isclose(value, expected, atol=1e-15)
        # h below |eps| so the difference does not straddle the kink (except at eps = 0,
        # where both the central difference and JAX's max() give the mean slope).
        self._grad_check(f, d, h=1e-9 if eps else 1e-6, rtol=1e-5, atol=1e-7)

    @pytest.mark.parametrize("cos_alpha", [0.0, 1e-30, 1.0])
    def test_n200(self, cos_alpha):
        # Put R.V = cos_alpha exactly: light along the normal, so R = N, and the eye direction
        # at angle acos(cos_alpha) from the normal.
        s = np.sqrt(1 - cos_alpha**2)
        eye = np.array([s, 0.0, cos_alpha]) * 2.0
        light = DirectionalLight(direction=(0.0, 0.0, -1.0), intensity=1.0)

        def f(n):
            m = Phong(kd=0.0, ks=1.0, n=n)
            return total(ORIGIN, UP, eye, m, (light,)).sum()

        value = float(f(200.0))
        assert np.isclose(value, 3 * cos_alpha**200, atol=1e-300)
        g = jax.grad(f)(200.0)
        assert np.isfinite(g)
        if cos_alpha == 1.0:
            assert g == 0.0  # d/dn 1^n = 0
        else:
            assert g == 0.0  # cos^200 underflows; its n-derivative cos^n log(cos) too

    def test_n1_and_n_gradient_match_fd(self):
        eye = np.array([-1.0, 0.3, 1.2])
        light = DirectionalLight(direction=(0.5, 0.1, -1.0), intensity=1.0)
        base = Phong(kd=0.2, ks=0.8, n=1.0)
        for n0 in (1.0, 13.0):
            # tree_at, as a fit does, so the difference may step just below n = 1.
            f = lambda n: total(ORIGIN, UP, eye, eqx.tree_at(lambda m: m.n, base, n), (light,)).sum()  # noqa: E731
            self._grad_check(f, np.array(n0), h=1e-6)

    def test_light_at_the_surface(self):
        # d -> 0 with c = 0: the distance is clamped at MIN_LIGHT_DISTANCE, so finite.
        for pos in ([0.0, 0.0, 0.0], [0.0, 0.0, 1e-9], [1e-12, 0.0, 1e-12]):

            def f(position):
                light = PointLight(position=position, intensity=1.0)
                return total(ORIGIN, UP, (0.0, 0.0, 1.0), self.material, (light,)).sum()

            value = f(jnp.asarray(pos))
            g = jax.grad(f)(jnp.asarray(pos))
            assert np.isfinite(value) and np.all(np.isfinite(np.asarray(g)))
            assert value <= 3 * (0.6 + 0.4) * 1e8  # 1/d^2 at d = 1e-4

    def test_light_position_gradient_matches_fd(self):
        eye = np.array([-1.0, 0.3, 2.0])
        f = lambda pos: total(ORIGIN, UP, eye, self.material, (PointLight(position=pos, intensity=2.0),)).sum()  # noqa: E731
        self._grad_check(f, np.array([0.7, -0.2, 1.5]))

    def test_attenuation_gradients_match_fd(self):
        def f(clq):
            light = PointLight(position=(0.5, 0.0, 1.5), intensity=2.0, attenuation=Attenuation(*clq))
            return total(ORIGIN, UP, (0.0, 0.0, 2.0), self.material, (light,)).sum()

        self._grad_check(f, np.array([0.3, 0.2, 0.7]))

    def test_zero_normal(self):
        out = total(ORIGIN, jnp.zeros(3), (0, 0, 1.0), self.material, (PointLight((0, 0, 1.0)),), AmbientLight(0.5))
        np.testing.assert_allclose(out, 0.5 * 0.6)  # ambient only (ka defaults to kd)


class TestValidation:
    @pytest.mark.parametrize(
        "kwargs,field",
        [
            (dict(kd=-0.1), "Phong.kd"),
            (dict(ks=(0.1, -0.2, 0.0)), "Phong.ks"),
            (dict(ka=-1.0), "Phong.ka"),
            (dict(n=0.5), "Phong.n"),
            (dict(kd=float("nan")), "Phong.kd"),
        ],
    )
    def test_phong(self, kwargs, field):
        with pytest.raises(ValueError, match=field.replace(".", r"\.")):
            Phong(**kwargs)

    def test_bad_form(self):
        with pytest.raises(ValueError, match="form"):
            Phong(form="cook-torrance")

    def test_lights(self):
        with pytest.raises(ValueError, match=r"PointLight\.intensity"):
            PointLight(intensity=-1.0)
        with pytest.raises(ValueError, match=r"Attenuation\.l"):
            Attenuation(l=-0.5)
        with pytest.raises(ValueError, match="all zero"):
            Attenuation(0.0, 0.0, 0.0)
        with pytest.raises(ValueError, match="cutoff_angle"):
            SpotLight(cutoff_angle=120.0)
        with pytest.raises(ValueError, match="beam_width"):
            SpotLight(cutoff_angle=20.0, beam_width=25.0)
        with pytest.raises(ValueError, match="direction"):
            DirectionalLight(direction=(0, 0, 0))
        with pytest.raises(ValueError, match="near < far"):
            DepthCue(near=3.0, far=1.0)
