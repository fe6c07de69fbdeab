"""Ray-traced fits (``fit(method="raytrace")``): kr, kt and ior recovered, and the tree traced again where it changes.

The targets are diffshade renders at known values (the fit must return those
values: the renderer is exact, so the residual at the truth is zero), and the
re-tracing is checked on a fit whose start and truth lie on either side of
the critical angle. Float64 throughout.
"""

import contextlib
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import raytrace

g = ds.geometry


@pytest.fixture(autouse=True)
def _x64():
    with jax.enable_x64(True):
        yield


def glass_ball(ior, width=16, height=12):
    """A glass ball over a lit floor, a blue wall behind: refraction moves the floor's and wall's image with ior."""
    glass = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=ior, fresnel=True)
    floor = g.rectangle(g.translate((0, -1, 0)) @ g.rotate((1, 0, 0), -90) @ g.scale(4))
    wall = g.rectangle(g.translate((0, 0, -3)) @ g.scale(4))
    cam = ds.Camera.look_at((0, 0.3, 4), (0, -0.2, 0), (0, 1, 0), fov=30, width=width, height=height)
    return ds.Scene(cam, [ds.Shape(g.icosphere((0, 0, 0), 0.8, level=2), glass, "ball", sphere=(np.zeros(3), 0.8)),
                          ds.Shape(floor, ds.lambertian(0.7), "floor"), ds.Shape(wall, ds.lambertian((0.3, 0.5, 0.8)), "wall")],
                    [ds.PointLight((2, 3, 2), intensity=10.0)], ambient=ds.AmbientLight(0.05))


@contextlib.contextmanager
def quiet():
    """The depth's "leave out" warning (light trapped by internal reflections) is not what these tests are about."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*leave out.*")
        yield


def render(scene, depth):
    with quiet():
        return np.asarray(raytrace.prepare(scene, depth=depth, dtype=jnp.float64)(scene.params))


def quiet_fit(*args, **kw):
    with quiet():
        return ds.fit(*args, **kw)


def test_ior_is_recovered_from_an_image_starting_a_tenth_away():
    target = render(glass_ball(1.5), depth=3)
    result = quiet_fit(glass_ball(1.4), target, ["ball.ior"], method="raytrace", method_options={"depth": 3},
                       dtype=jnp.float64)
    assert abs(result.params["ball.ior"] - 1.5) < 1e-8
    assert result.converged


def test_the_fits_tree_is_traced_again_when_the_optimum_changes_it():
    # from 1.4 the tree traced at the start is not the truth's: rays through the ball land on other primitives
    start = glass_ball(1.4)
    truth = glass_ball(1.5)
    tracer = raytrace.prepare(start, depth=3, dtype=jnp.float64)
    assert tracer.changed(truth.params) > 0  # what the fit must notice
    assert raytrace.prepare(truth, depth=3, dtype=jnp.float64).changed(truth.params) == 0


def test_kr_and_kt_with_the_seeds_constants_are_recovered():
    # a sheet that both mirrors and lets through, between a lit wall behind it and one behind the camera
    def scene(kr, kt):
        sheet = ds.Phong(kd=0.0, ks=0.0, ka=0.1, kr=kr, kt=kt)
        behind = g.rectangle(g.translate((0, 0, -1)) @ g.scale(5))
        front = g.rectangle(g.translate((0, 0, 6)) @ g.rotate((1, 0, 0), 180) @ g.scale(20))
        cam = ds.Camera.look_at((0, 0, 3), (0, 0, 0), (0, 1, 0), fov=40, width=8, height=8)
        return ds.Scene(cam, [ds.Shape(g.rectangle(g.scale(2)), sheet, "sheet"),
                              ds.Shape(behind, ds.lambertian((0.8, 0.4, 0.2)), "behind"),
                              ds.Shape(front, ds.lambertian((0.2, 0.5, 0.9)), "front")],
                        [ds.PointLight((0.5, 0.5, 2.0), intensity=3.0), ds.PointLight((0.3, -0.2, -0.5), intensity=1.0)],
                        ambient=ds.AmbientLight(0.2))

    target = render(scene(0.35, 0.45), depth=6)
    result = quiet_fit(scene(0.2, 0.7), target, ["sheet.kr", "sheet.kt"], method="raytrace", method_options={"depth": 6},
                       dtype=jnp.float64)
    np.testing.assert_allclose(result.params["sheet.kr"], 0.35, atol=1e-8)
    np.testing.assert_allclose(result.params["sheet.kt"], 0.45, atol=1e-8)


def test_a_ray_tracing_value_needs_the_ray_tracer():
    scene = glass_ball(1.5)
    with pytest.raises(ValueError, match="method='raytrace'"):
        ds.fit(scene, np.zeros((12, 16, 3)) + 0.1, ["ball.ior"])
