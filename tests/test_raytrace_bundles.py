"""The ray bundles from the lights (``raytrace/_bundles.py``) against the method of images and closed forms.

References are independent of the bundles' code:

- a plane mirror: what it reflects onto a floor is what the light's mirror image
  (a point, spot or area light reflected in the mirror's plane, of ``kr`` times its
  intensity) sends to the floor with no mirror, rendered by the rasterizer (its
  exact point-light and Lambert-polygon terms);
- an index-matched ball (``ior = 1``, ``kt = 1``): the light the bundles carry
  through it is exactly what its opaque shadow took away, so the floor is the
  image with no ball;
- float64 central differences for the gradient in ``ior`` through a caustic.
"""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.ndimage import binary_erosion

import diffshade as ds
from diffshade import raytrace
from helpers import central_difference

g = ds.geometry
KR = 0.8
MIRROR_X = 1.0  # the mirror stands in the plane x = 1, facing -x, 6 high


def _mirror(kr=KR):
    m = g.translate((MIRROR_X, 0.0, 3.0)) @ g.rotate((0.0, 1.0, 0.0), -90.0) @ g.scale((3.0, 3.0, 1.0))
    return ds.Shape(g.rectangle(m), ds.Phong(kd=0.0, ks=0.0, ka=0.0, kr=kr), name="mirror")


def _floor():
    return ds.Shape(g.rectangle(g.scale(4.0)), ds.Phong(kd=0.5, ks=0.0, ka=0.0), name="floor")


def _camera(res=48):
    return ds.Camera.look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov=40.0, width=res, height=res)


def _reflected(v):
    v = np.array(v, float)
    v[..., 0] = 2.0 * MIRROR_X - v[..., 0]
    return v


def _flipped(d):
    d = np.array(d, float)
    d[..., 0] = -d[..., 0]
    return d


AREA = np.array([(-0.2, -0.2, 1.2), (-0.2, 0.2, 1.2), (0.2, 0.2, 1.2), (0.2, -0.2, 1.2)])  # facing -z

#: Each light, and its image in the mirror (of ``kr`` times its intensity).
LIGHTS = {
    "point": (ds.PointLight((0.0, 0.0, 1.0), intensity=1.0), ds.PointLight(_reflected((0.0, 0.0, 1.0)), intensity=KR)),
    "spot": (ds.SpotLight((0.0, 0.3, 1.5), (0.5, 0.0, -1.0), intensity=2.0, profile="warn", cutoff_angle=90.0, exponent=2.0),
             ds.SpotLight(_reflected((0.0, 0.3, 1.5)), _flipped((0.5, 0.0, -1.0)), intensity=2.0 * KR, profile="warn",
                          cutoff_angle=90.0, exponent=2.0)),
    "directional": (ds.DirectionalLight((1.0, 0.0, -1.5), intensity=1.0), ds.DirectionalLight(_flipped((1.0, 0.0, -1.5)), intensity=KR)),
    "area": (ds.AreaLight(AREA, intensity=5.0), ds.AreaLight(_reflected(AREA)[::-1], intensity=5.0 * KR)),
}


def _floor_points(camera):
    o, d = camera.rays(np.float64)
    d = d.reshape(camera.height, camera.width, 3)
    return np.asarray(o) + (-np.asarray(o)[2] / d[..., 2])[..., None] * d


#: Relative RMSE and bias allowed, per light, at the default bundles (``bundles=True``). Measured (48 x 48): point
#: 0.39 % / 0.30 %, spot 0.25 % / 0.24 %, directional 0.17 % / 0.00 %, area 1.6 % / 0.40 %. The area light's
#: rays leave from its 16 samples, each a spiral of 4096 rays: their sum ripples more than one spiral's.
ALLOWED = {"point": (6e-3, 4.5e-3), "spot": (4e-3, 3.6e-3), "directional": (3e-3, 5e-4), "area": (2.5e-2, 6e-3)}


def _only(params, k):
    """``params`` with every light but ``k`` switched off (the images are linear in the lights: no new compile)."""
    lights = tuple(light if j == k else eqx.tree_at(lambda x: x.intensity, light, jnp.zeros_like(light.intensity))
                   for j, light in enumerate(params.lights))
    return params._replace(lights=lights)


@pytest.fixture(scope="module")
def mirror_images():
    """Per light of ``LIGHTS``: the light the bundles add (with them minus without) and its mirror image's render.

    One scene holds the four lights; each is rendered alone by switching the others off in the
    parameters. Each light's kernel widths are its own deposits' (``kernel_widths``), so each
    light's image is what a scene with that light alone gives.
    """
    kinds = sorted(LIGHTS)
    cam = _camera()
    scene = ds.Scene(cam, [_floor(), _mirror()], lights=[LIGHTS[k][0] for k in kinds])
    plain = raytrace.prepare(scene, supersample=1)
    tracer = raytrace.prepare(scene, supersample=1, bundles=True)
    images = ds.Scene(cam, [_floor()], lights=[LIGHTS[k][1] for k in kinds])
    reference = ds.prepare(images, supersample=1)
    out = {}
    for j, kind in enumerate(kinds):
        caustic = np.asarray(tracer(_only(scene.params, j))) - np.asarray(plain(_only(scene.params, j)))
        out[kind] = caustic, np.asarray(reference(_only(images.params, j))), tracer.bundle_widths[j]
    return out


@pytest.mark.parametrize("kind", sorted(LIGHTS))
def test_a_mirror_lights_the_floor_as_the_lights_mirror_image(kind, mirror_images):
    caustic, reference, width = mirror_images[kind]
    inside = (_floor_points(_camera())[..., 0] < MIRROR_X - 0.3)[..., None] & (reference > 0.02 * reference.max())
    err = (caustic - reference)[np.broadcast_to(inside, reference.shape)]
    ref = reference[np.broadcast_to(inside, reference.shape)]
    rel_rmse = np.sqrt(np.mean(err**2) / np.mean(ref**2))
    bias = err.mean() / ref.mean()
    assert inside.mean() > 0.3
    assert rel_rmse < ALLOWED[kind][0], (kind, rel_rmse, width)
    assert abs(bias) < ALLOWED[kind][1], (kind, bias)


def test_more_rays_and_a_narrower_kernel_converge_to_the_mirror_image():
    light, image = LIGHTS["point"]
    cam = _camera(32)
    scene = ds.Scene(cam, [_floor(), _mirror()], lights=[light])
    plain = np.asarray(raytrace.prepare(scene, supersample=1)(scene.params))
    reference = np.asarray(ds.render(ds.Scene(cam, [_floor()], lights=[image]), supersample=1))
    inside = np.broadcast_to((_floor_points(cam)[..., 0] < MIRROR_X - 0.3)[..., None], reference.shape)

    def error(rays, width):
        caustic = np.asarray(raytrace.prepare(scene, supersample=1, bundles=rays, bundle_width=width)(scene.params)) - plain
        return np.sqrt(np.mean((caustic - reference)[inside] ** 2) / np.mean(reference[inside] ** 2))

    coarse, fine = error(4096, 0.3), error(262144, 0.1)
    assert fine < coarse / 3, (coarse, fine)
    assert fine < 3e-3


def _ball_on_floor(ior=1.0, kt=1.0, fresnel=False, res=40, z=0.6, radius=0.4):
    ball = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=kt, ior=ior, fresnel=fresnel)
    shapes = [_floor(), ds.Shape(g.icosphere((0.0, 0.0, z), radius, level=3), ball, name="ball", sphere=((0.0, 0.0, z), radius))]
    cam = ds.Camera.look_at((0.0, -0.01, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov=30.0, width=res, height=res)
    return ds.Scene(cam, shapes, lights=[ds.PointLight((0.3, 0.2, 2.5), intensity=3.0)])


def test_an_index_matched_ball_gives_back_the_light_its_shadow_took():
    scene = _ball_on_floor()
    empty = ds.Scene(scene.camera, scene.shapes[:1], lights=scene.lights)
    reference = np.asarray(ds.render(empty, supersample=1))
    # depth 2 is the whole tree here: through the ball's two surfaces, unbent, onto the floor
    shadowed = np.asarray(raytrace.prepare(scene, supersample=1, depth=2)(scene.params))
    tracer = raytrace.prepare(scene, supersample=1, depth=2, bundles=True)
    filled = np.asarray(tracer(scene.params))
    shadow = shadowed[..., 0] < 0.5 * reference[..., 0]
    assert shadow.sum() > 100  # the opaque shadow of a ball that is not there
    # the kernel blurs the shadow's edge over its width: compare the shadow's inside, that far from its edge
    h_pixels = tracer.bundle_width / (2.0 * 4.0 * np.tan(np.radians(15.0)) / 40)
    inner = binary_erosion(shadow, iterations=int(np.ceil(h_pixels)) + 1)
    assert inner.sum() > 20
    np.testing.assert_allclose(filled[inner], reference[inner], rtol=5e-3)
    outside = binary_erosion(~shadow, iterations=int(np.ceil(h_pixels)) + 1)
    np.testing.assert_array_equal(filled[outside], shadowed[outside])  # no deposit pairs there: nothing added


def test_a_glass_ball_focuses_light_where_the_tree_alone_sees_its_shadow():
    """The seed's comparison: the camera-side tree alone, and with the bundles."""
    scene = _ball_on_floor(ior=1.5, fresnel=True)
    alone = np.asarray(raytrace.prepare(scene, supersample=1)(scene.params))
    both = np.asarray(raytrace.prepare(scene, supersample=1, bundles=True)(scene.params))
    lit = np.asarray(ds.render(ds.Scene(scene.camera, scene.shapes[:1], lights=scene.lights), supersample=1))
    assert np.all(both >= alone - 1e-6)
    assert both.max() > 3.0 * lit.max()  # a caustic: brighter than the floor with no ball at all
    assert alone[both > 3.0 * lit.max()].max() < 0.5 * lit.max()  # where the tree alone sees the ball's shadow


def test_the_gradient_in_ior_through_the_caustic_is_the_central_difference():
    scene = _ball_on_floor(ior=1.5, fresnel=True, res=16)
    with jax.enable_x64(True):  # depth 2: into the ball and out, onto the floor; the kernel wide enough for 4096 rays
        tracer = raytrace.prepare(scene, supersample=1, depth=2, bundles=4096, bundle_width=0.1, dtype=jnp.float64)

        def f(ior):
            mats = list(scene.params.materials)
            mats[1] = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=ior, fresnel=True)
            return jnp.sum(tracer(scene.params._replace(materials=tuple(mats))))

        grad = float(jax.grad(f)(jnp.float64(1.5)))
        fd = central_difference(lambda x: f(jnp.float64(x[0])), np.array([1.5]), h=1e-6)[0]
    assert np.isfinite(grad) and abs(grad) > 1e-3
    np.testing.assert_allclose(grad, fd, rtol=1e-5)


def test_a_structure_the_bundles_no_longer_have_is_counted():
    scene = _ball_on_floor(ior=1.5, fresnel=True, res=24)
    tracer = raytrace.prepare(scene, supersample=1, bundles=4096)
    assert tracer.changed(scene.params) == 0
    mats = list(scene.params.materials)
    mats[1] = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=2.2, fresnel=True)  # the focus moves
    again = scene.params._replace(materials=tuple(mats))
    alone = raytrace.prepare(scene, supersample=1).changed_samples(again)  # the ball's own pixels
    with_bundles = tracer.changed_samples(again)
    assert np.all(with_bundles >= alone)
    assert with_bundles.sum() > alone.sum() + 10  # and the floor's, where the caustic was or is now


@pytest.mark.parametrize("options, match", [
    (dict(bundles=-1), "bundles must be"),
    (dict(bundles=1.5), "bundles must be"),
    (dict(bundles=64, bundle_width=0.0), "bundle_width must be"),
    (dict(bundles=64, bundle_width=float("nan")), "bundle_width must be"),
    (dict(bundles=64, transparent_shadows="attenuate"), "choose one"),
    (dict(bundle_width=0.1), "it needs bundles="),
])
def test_bad_bundle_options_are_named(options, match):
    scene = _ball_on_floor(res=8)
    with pytest.raises(ValueError, match=match):
        raytrace.prepare(scene, **options)
    with pytest.raises(ValueError, match=match):
        ds.render(scene, method="raytrace", **options)


def test_bundles_with_nothing_to_carry_warn():
    scene = ds.Scene(_camera(8), [_mirror(kr=0.5)], lights=[ds.PointLight((0.0, 0.0, 1.0))])  # nothing diffuse to light
    with pytest.warns(UserWarning, match="reach no diffuse surface"):
        tracer = raytrace.prepare(scene, supersample=1, bundles=256)
    assert tracer.bundles is None
    non_default = ds.Scene(_camera(8), [_floor(), _mirror()], lights=[ds.PointLight((0.0, 0.0, 1.0), attenuation=ds.Attenuation(c=1.0))])
    with pytest.warns(UserWarning, match="inverse-square"):
        raytrace.prepare(non_default, supersample=1, bundles=256)
