"""Tests for diffshade.mitsuba.to_mitsuba and reference (diffshade/mitsuba/_export.py).

- Round trips: ``load(to_mitsuba(scene))`` gives back the scene's parameters.
  Mitsuba stores float32, so values agree to a relative 1e-6 (RTOL) and
  coordinates of size <= 10 to 1e-5 (ATOL), a few float32 ulps.
- Reference renders against closed forms that share no code with either
  renderer: a Lambert sphere under directional lights (rho/pi E max(0, n.l),
  n from a ray-sphere intersection written here), the ambient pass on a plane
  (exactly k_a I_a), a floor under a square area light (rho L_e F with F the
  closed-form point-to-parallel-rectangle form factor), a visible emitter (L_e).
  Mitsuba's box filter averages each pixel, so the closed forms are averaged
  over an s x s grid of sub-pixel rays; the midpoint rule's error on these
  smooth integrands is ~ (1/s)^2 / 24 of the second derivative across a pixel,
  below 1e-4 relative here. Each tolerance is derived next to its assertion.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

import diffshade as ds
from diffshade.scene.mesh import icosphere, rectangle, rotate, scale, translate

from helpers import tree_allclose

RTOL = 1e-6
ATOL = 1e-5


@pytest.fixture(autouse=True)
def _plugins():
    import diffshade.mitsuba  # noqa: F401  (registers the phong / attenuated_point plugins)


from diffshade.mitsuba import load, reference, reference_passes, to_mitsuba  # noqa: E402


# --------------------------------------------------------------------------- round trips


def _unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


def _assert_same_light(a, b):
    assert type(a) is type(b)
    if isinstance(a, ds.DirectionalLight):  # Mitsuba keeps the direction, not its length
        np.testing.assert_allclose(_unit(a.direction), _unit(b.direction), atol=ATOL)
        np.testing.assert_allclose(a.intensity, b.intensity, rtol=RTOL)
        return
    if isinstance(a, ds.SpotLight):
        np.testing.assert_allclose(_unit(a.direction), _unit(b.direction), atol=ATOL)
        np.testing.assert_allclose(a.position, b.position, atol=ATOL)
        np.testing.assert_allclose(a.intensity, b.intensity, rtol=RTOL)
        np.testing.assert_allclose([a.cutoff_angle, a.beam_width], [b.cutoff_angle, b.beam_width], rtol=RTOL)
        assert a.profile == b.profile
        return
    if isinstance(a, ds.AreaLight):
        assert a.shape == b.shape and a.samples == b.samples
    assert tree_allclose(a, b, rtol=RTOL, atol=ATOL), (a, b)


def _assert_round_trip(scene, back):
    assert [s.name for s in back.shapes] == [s.name or f"shape_{k}" for k, s in enumerate(scene.shapes)]
    for s, t in zip(scene.shapes, back.shapes):
        np.testing.assert_allclose(t.mesh.vertices, s.mesh.vertices, atol=ATOL, err_msg=s.name)
        np.testing.assert_array_equal(t.mesh.faces, s.mesh.faces, err_msg=s.name)
        np.testing.assert_allclose(t.mesh.normals, s.mesh.normals, atol=ATOL, err_msg=s.name)
        assert t.material.form == s.material.form
        assert tree_allclose(t.material, s.material, rtol=RTOL), (s.material, t.material)
    assert len(back.lights) == len(scene.lights)
    for a, b in zip(scene.lights, back.lights):
        _assert_same_light(a, b)
    assert (back.ambient is None) == (scene.ambient is None)
    if scene.ambient is not None:
        np.testing.assert_allclose(back.ambient.intensity, scene.ambient.intensity, rtol=RTOL)
    c, d = scene.camera, back.camera
    for field in ("origin", "left", "up", "direction"):
        np.testing.assert_allclose(getattr(d, field), getattr(c, field), atol=ATOL, err_msg=field)
    assert (d.fov_axis, d.width, d.height) == (c.fov_axis, c.width, c.height)
    assert (d.fov, d.near_clip, d.far_clip) == pytest.approx((c.fov, c.near_clip, c.far_clip), rel=RTOL)


@pytest.mark.parametrize("name", ds.scenes.NAMES)
def test_round_trip_of_builtin_scenes(name):
    kwargs = {"level": 2} if name != "floor" else {}
    scene = ds.scenes.builtin(name, width=24, height=16, **kwargs)
    # a mirror or glass ball goes to Mitsuba as its analytic sphere: load tessellates it again, at its level
    _assert_round_trip(scene, load(to_mitsuba(scene), sphere_level=kwargs.get("level", ds.scenes.DEFAULT_SPHERE_LEVEL)))


LAMP_TO_WORLD = translate((0.0, 3.0, 0.5)) @ rotate((1.0, 0.0, 0.0), 90.0) @ scale((0.5, 0.3, 1.0))


def _mixed_scene():
    """Every light kind and Phong form to_mitsuba expresses, with an area light that is a shape."""
    camera = ds.Camera.look_at((0.5, 1.0, 5.0), (0.0, 0.0, 0.0), fov=30.0, fov_axis="smaller", width=20, height=14,
                               near_clip=0.05, far_clip=40.0)
    # load gives lights back in document order, where an area light sits at its shape:
    # so the lamp is the first shape and its light the first light, for an exact round trip
    shapes = [
        ds.Shape(rectangle(LAMP_TO_WORLD), ds.lambertian(0.0), name="lamp"),
        ds.Shape(icosphere(level=1), ds.Phong(kd=(0.5, 0.3, 0.2), ks=0.4, n=60.0, ka=0.1, form="blinn"), name="ball"),
        ds.Shape(rectangle(translate((0.0, -1.0, 0.0)) @ rotate((1.0, 0.0, 0.0), -90.0) @ scale(3.0), resolution=4),
                 ds.Phong(kd=0.6, ks=0.2, n=10.0, form="modified"), name="floor"),
    ]
    lights = [
        ds.AreaLight.from_to_world(LAMP_TO_WORLD, intensity=(5.0, 4.0, 3.0), shape="lamp"),
        ds.PointLight((2.0, 3.0, 4.0), (3.0, 2.0, 1.0)),
        ds.PointLight((-2.0, 1.0, 2.0), 2.0, attenuation=ds.Attenuation(0.5, 0.25, 0.125)),
        ds.SpotLight((-2.0, 3.0, 2.0), (2.0, -3.0, -2.0), 15.0, cutoff_angle=30.0, beam_width=10.0),
        ds.DirectionalLight((1.0, -2.0, -1.0), 0.4),
    ]
    return ds.Scene(camera, shapes, lights, ambient=ds.AmbientLight((0.05, 0.06, 0.07)))


def test_round_trip_of_every_light_and_form():
    scene = _mixed_scene()
    d = to_mitsuba(scene)
    assert d["lamp"]["type"] == "rectangle" and d["lamp"]["emitter"]["type"] == "area"  # the light is its shape
    assert d["light_2"]["type"] == "attenuated_point" and d["light_1"]["type"] == "point"
    _assert_round_trip(scene, load(d))


def test_an_area_light_without_a_shape_gets_a_black_rectangle():
    scene = _mixed_scene()
    scene = ds.Scene(scene.camera, scene.shapes[1:], [ds.AreaLight.from_to_world(LAMP_TO_WORLD, intensity=2.0)])
    back = load(to_mitsuba(scene))
    (light,) = back.lights
    np.testing.assert_allclose(light.vertices, scene.lights[0].vertices, atol=ATOL)
    assert light.shape == "light_0"
    np.testing.assert_array_equal(next(s for s in back.shapes if s.name == "light_0").material.kd, 0.0)


def test_to_mitsuba_refuses_what_mitsuba_cannot_express():
    base = _mixed_scene()

    def with_lights(*lights, **kw):
        return ds.Scene(base.camera, base.shapes, lights, **kw)

    with pytest.raises(ValueError, match="DepthCue"):
        to_mitsuba(ds.Scene(base.camera, base.shapes, depth_cue=ds.DepthCue()))
    with pytest.raises(ValueError, match=r"scene.lights\[0\].*profile 'warn'"):
        to_mitsuba(with_lights(ds.SpotLight(profile="warn", exponent=4.0)))
    with pytest.raises(ValueError, match=r"scene.lights\[0\].*attenuation"):
        to_mitsuba(with_lights(ds.SpotLight(attenuation=ds.Attenuation(1.0, 0.0, 0.0))))
    with pytest.raises(ValueError, match=r"'ball'.*not exactly the light's parallelogram"):
        to_mitsuba(with_lights(ds.AreaLight.from_to_world(LAMP_TO_WORLD, shape="ball")))


# --------------------------------------------------------------------------- references


def _subpixel_rays(camera, s):
    """Rays through an s x s grid in every pixel: origin (3,), directions (H, s, W, s, 3)."""
    origin, dirs = camera.with_film(camera.width * s, camera.height * s).rays()
    return origin, dirs.reshape(camera.height, s, camera.width, s, 3)


def _sphere_hits(origin, dirs, radius=1.0):
    """Hit mask and unit normals of rays against the sphere |x| = radius (nearest root)."""
    b = dirs @ origin
    disc = b * b - (origin @ origin - radius**2)
    hit = disc > 0.0
    t = -b - np.sqrt(np.where(hit, disc, 0.0))
    return hit, (origin + t[..., None] * dirs) / radius


def _erode(mask):
    """Pixels of ``mask`` whose 8 neighbours are in it too.

    An s x s sub-pixel grid can miss a sliver (< 1/s wide) of a pixel, so "all
    grid points inside" does not make a pixel full. But a boundary that is
    straight on the scale of a pixel (a sphere many pixels wide, a rectangle's
    edges and right-angled corners) that reaches into a pixel reaches, by one
    pixel further along its inward normal, a grid point of one of the 8
    neighbours; so a pixel whose neighbours all have their grid points on one
    side lies entirely on that side.
    """
    out = mask.copy()
    for di in (-1, 0, 1):
        for dj in (-1, 0, 1):
            out &= np.roll(np.roll(mask, di, 0), dj, 1)
    return out


def _noise_rms(a, b, mask, value):
    """Relative RMS noise of the mean of two independent renders: rms(a - b) / 2, per unit of ``value``."""
    return float(np.sqrt(np.mean(((a - b)[mask] / value[mask]) ** 2)) / 2.0)


def test_lambert_sphere_under_directional_lights_matches_the_closed_form():
    """Each light's pass is rho/pi E max(0, n.l), averaged over the pixel (Mitsuba's box filter)."""
    N, S, spp = 40, 8, 128
    rho = np.array([0.8, 0.5, 0.3])
    suns = [(np.array([-1.0, -1.0, -1.0]), 2.0), (np.array([1.0, 0.0, -0.5]), 0.7)]  # travel direction, irradiance E
    camera = ds.Camera.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), fov=40.0, width=N, height=N)
    scene = ds.Scene(camera, [ds.Shape(icosphere(level=ds.scenes.DEFAULT_SPHERE_LEVEL), ds.lambertian(rho), name="ball")],
                     [ds.DirectionalLight(d, E / math.pi) for d, E in suns])
    a = reference_passes(scene, spp, seed=0)
    b = reference_passes(scene, spp, seed=1)
    assert sorted(a) == ["light_0", "light_1"]

    origin, dirs = _subpixel_rays(camera, S)
    hit, n = _sphere_hits(origin, dirs)
    full = _erode(hit.all(axis=(1, 3)))
    background = _erode(~hit.any(axis=(1, 3)))
    for k, (travel, E) in enumerate(suns):
        cos = n @ -_unit(travel)
        closed = (rho / math.pi * E * np.where(hit, np.maximum(cos, 0.0), 0.0)[..., None]).mean(axis=(1, 3))
        lit = full & (cos > 0.05).all(axis=(1, 3))  # away from the terminator, where values go to 0
        assert lit.sum() > 300
        m = 0.5 * (a[f"light_{k}"] + b[f"light_{k}"])
        rel = (m - closed)[lit] / closed[lit]
        noise = _noise_rms(a[f"light_{k}"], b[f"light_{k}"], lit, closed)
        # Per pixel: 3 standard deviations of the measured noise plus the level-5
        # icosphere's shading error (5.6e-4 relative RMSE, docs/benchmarks.md; 1.5e-3
        # with margin). Measured: rel RMSE 3.1e-3 and 4.1e-3 against bounds 1.2e-2, 1.4e-2.
        assert np.sqrt(np.mean(rel**2)) < 3.0 * noise + 1.5e-3, (k, np.sqrt(np.mean(rel**2)), noise)
        # The mean over ~600 pixels: the noise averages down by sqrt(pixels), the
        # tessellation bias stays; a wrong unit (pi) or a flipped direction is O(1).
        # Measured: 1.4e-4 and 8e-5 against 2.0e-3 and 2.1e-3.
        assert abs(np.mean(rel)) < 3.0 * noise / math.sqrt(lit.sum()) + 1.5e-3, (k, np.mean(rel), noise)
        # Pixels whose 3x3 neighbourhood misses the sphere see the black background.
        np.testing.assert_array_equal(a[f"light_{k}"][background], 0.0)


def test_ambient_pass_is_exactly_ka_times_ia():
    """A plane facing the camera under the ambient light alone: ``k_a I_a`` on it, black elsewhere.

    Cosine-weighted sampling of ``diffuse(k_a)`` under a constant emitter of
    radiance I_a returns exactly k_a I_a for every sample that escapes, and on
    a plane every one does: the only error is float32 rounding (a few ulps,
    1e-6 relative). Emitters are hidden, so the background is 0.
    """
    N, S = 24, 4
    ka, ia = np.array([0.9, 0.3, 0.2]), np.array([0.5, 0.6, 0.7])
    camera = ds.Camera.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), fov=40.0, width=N, height=N)
    plane = ds.Shape(rectangle(scale(0.6)), ds.Phong(kd=0.4, ks=0.5, n=20.0, ka=ka), name="plane")
    scene = ds.Scene(camera, [plane], ambient=ds.AmbientLight(ia))
    passes = reference_passes(scene, 16, seed=0)
    assert list(passes) == ["ambient"]
    origin, dirs = _subpixel_rays(camera, S)
    p = origin + (-origin[2] / dirs[..., 2])[..., None] * dirs  # on z = 0
    inside = (np.abs(p[..., 0]) < 0.6) & (np.abs(p[..., 1]) < 0.6)
    full, empty = _erode(inside.all(axis=(1, 3))), _erode(~inside.any(axis=(1, 3)))
    assert full.sum() > 50 and empty.sum() > 50
    np.testing.assert_allclose(passes["ambient"][full], np.broadcast_to(ka * ia, (full.sum(), 3)), rtol=1e-6)
    np.testing.assert_array_equal(passes["ambient"][empty], 0.0)


def _rect_form_factor(x0, x1, z0, z1, h):
    """Form factor from a point to the parallel rectangle [x0, x1] x [z0, z1] at height h above it.

    Corner formula (Howell's catalogue, B-3: a differential area below a corner of
    an a x b rectangle): F = 1/(2 pi) [A/sqrt(1+A^2) atan(B/sqrt(1+A^2)) + B/sqrt(1+B^2)
    atan(A/sqrt(1+B^2))], A = a/h, B = b/h, odd in A and in B, so any rectangle is
    the signed sum over its four corners.
    """

    def corner(a, b):
        A, B = a / h, b / h
        sa, sb = np.sqrt(1 + A * A), np.sqrt(1 + B * B)
        return (A / sa * np.arctan(B / sa) + B / sb * np.arctan(A / sb)) / (2 * math.pi)

    return corner(x1, z1) - corner(x0, z1) - corner(x1, z0) + corner(x0, z0)


def test_floor_under_an_area_light_matches_the_form_factor():
    """L_o = rho/pi E = rho L_e F on a diffuse floor under a 1 x 1 square light at height 1.

    The light is invisible (shape ""), faces down, and every camera ray goes
    downwards, below it. Noise: Mitsuba's light + BSDF sampling (MIS) at 256 spp.
    """
    N, S, spp = 24, 4, 256
    rho, radiance, h = 0.6, np.array([3.0, 2.0, 1.0]), 1.0
    floor_to_world = rotate((1.0, 0.0, 0.0), -90.0) @ scale(4.0)  # y = 0, facing +y
    light_to_world = translate((0.0, h, 0.0)) @ rotate((1.0, 0.0, 0.0), 90.0) @ scale(0.5)  # facing -y
    camera = ds.Camera.look_at((0.0, 0.8, 2.5), (0.0, 0.0, 0.3), fov=25.0, width=N, height=N)
    scene = ds.Scene(camera, [ds.Shape(rectangle(floor_to_world), ds.lambertian(rho), name="floor")],
                     [ds.AreaLight.from_to_world(light_to_world, intensity=radiance)])
    a, b = (reference(scene, spp, seed=s) for s in (0, 1))
    origin, dirs = _subpixel_rays(camera, S)
    assert np.all(dirs[..., 1] < 0)  # every ray hits the floor (y = 0) without reaching the light's plane
    p = origin + (-origin[1] / dirs[..., 1])[..., None] * dirs
    F = _rect_form_factor(-0.5 - p[..., 0], 0.5 - p[..., 0], -0.5 - p[..., 2], 0.5 - p[..., 2], h).mean(axis=(1, 3))
    closed = rho * radiance * F[..., None]
    mask = np.ones((N, N), bool)
    rel = (0.5 * (a + b) - closed) / closed
    noise = _noise_rms(a, b, mask, closed)
    # 3 standard deviations of the measured noise (rel RMSE); the mean over 576
    # pixels has its noise reduced by sqrt(576) and must be unbiased to that level
    # (1e-4 for the sub-pixel midpoint rule). Measured: rel RMSE 2.1e-2 with noise
    # 2.1e-2 (bound 6.2e-2); mean 2e-4 against 1.6e-3.
    assert np.sqrt(np.mean(rel**2)) < 3.0 * noise, (np.sqrt(np.mean(rel**2)), noise)
    assert abs(np.mean(rel)) < 3.0 * noise / math.sqrt(rel.size) + 1e-4, (np.mean(rel), noise)


def test_a_visible_area_light_shows_its_radiance():
    """Seen from the front, an AreaLight's shape shows L_e (box average of a constant: exact in float32);
    a light without a shape is hidden (its black rectangle, 0), as diffshade shows nothing for it."""
    N = 16
    lamp_to_world = rotate((1.0, 0.0, 0.0), 180.0) @ scale(0.8)  # at z = 0, facing -z
    camera = ds.Camera.look_at((0.0, 0.0, -3.0), (0.0, 0.0, 0.0), fov=20.0, width=N, height=N)
    radiance = np.array([2.0, 3.0, 4.0])
    visible = ds.Scene(camera, [ds.Shape(rectangle(lamp_to_world), ds.lambertian(0.5), name="lamp")],
                       [ds.AreaLight.from_to_world(lamp_to_world, intensity=radiance, shape="lamp")])
    image = reference(visible, 4)
    # the lamp covers the whole view: tan(10 deg) * 3 = 0.53 < 0.8
    np.testing.assert_allclose(image, np.broadcast_to(radiance, image.shape), rtol=1e-6)
    other = ds.Shape(rectangle(translate((0.0, 0.0, 2.0)) @ scale(0.1)), ds.lambertian(0.5), name="far")
    hidden = ds.Scene(camera, [other], [ds.AreaLight.from_to_world(lamp_to_world, intensity=radiance)])
    np.testing.assert_array_equal(reference(hidden, 4), 0.0)


def test_seeds():
    """The same seed repeats a render exactly; another seed gives another (independent) one."""
    scene = ds.scenes.builtin("sphere", width=16, height=16, level=2)
    a, b, c = reference(scene, 4, seed=0), reference(scene, 4, seed=0), reference(scene, 4, seed=1)
    np.testing.assert_array_equal(a, b)
    assert np.abs(a - c).max() > 0.0
    with pytest.raises(ValueError, match="spp"):
        reference(scene, 0)
    with pytest.raises(ValueError, match="seed"):
        reference(scene, 4, seed=-1)
    with pytest.raises(ValueError, match="passes"):
        reference(scene, 4, passes="all")


def test_a_mesh_area_light_exports_as_its_shapes_emitter_and_comes_back():
    """A sphere emitter (``MeshAreaLight`` of its shape): exported as that mesh with an ``area`` emitter, loaded back alike.

    Seen from the front, Mitsuba's render shows L_e on the sphere (its pixels
    the lamp covers completely); without a shape, the light becomes a black mesh of its triangles.
    """
    ball = icosphere((0.0, 0.0, 0.0), 1.0, level=2)
    radiance = np.array([2.0, 3.0, 4.0])
    light = ds.MeshAreaLight.from_mesh(ball.vertices, ball.faces, ball.normals, intensity=radiance, samples=16, shape="lamp")
    camera = ds.Camera.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), fov=8.0, width=8, height=8)  # sees the ball's middle only
    scene = ds.Scene(camera, [ds.Shape(ball, ds.lambertian(0.5), name="lamp")], [light])
    d = to_mitsuba(scene)
    assert d["lamp"].emitter() is not None
    back = load(d)
    (got,) = back.lights
    assert isinstance(got, ds.MeshAreaLight) and got.shape == "lamp"
    np.testing.assert_allclose(float(got.area), float(light.area), rtol=RTOL)
    np.testing.assert_allclose(np.asarray(got.intensity), radiance, rtol=RTOL)
    np.testing.assert_allclose(reference(scene, 4), np.broadcast_to(radiance, (8, 8, 3)), rtol=1e-5)
    bare = ds.Scene(camera, [ds.Shape(rectangle(translate((0.0, 0.0, -3.0))), ds.lambertian(0.5), name="wall")],
                    [ds.MeshAreaLight(light.triangles, radiance)])
    (shapeless,) = load(to_mitsuba(bare)).lights
    assert isinstance(shapeless, ds.MeshAreaLight) and shapeless.shape == "light_0"
    np.testing.assert_allclose(float(shapeless.area), float(light.area), rtol=RTOL)
