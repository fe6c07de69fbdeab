"""The Whitted ray tracer (``diffshade.raytrace``) against closed forms, at its hard cases, and its gradients.

References are independent of the tracer's code: geometric series (a hall of
mirrors, a glass slab's internal reflections), the textbook normal-incidence
reflectance ``((n - 1) / (n + 1))^2``, the inverse-square law through sheets
of known transmittance, the rasterizer's own image (a scene with no mirror and
no glass), and float64 central differences for gradients.
"""

import contextlib

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import raytrace
from helpers import central_difference, fresnel_angles

g = ds.geometry
BIG = 100.0  # half-size of the planes that stand in for infinite ones


def plane(z, facing, size=BIG):
    """A square in the plane ``z``, its normal ``+z`` (``facing=+1``) or ``-z``."""
    m = g.translate((0.0, 0.0, z)) @ g.scale(size)
    return g.rectangle(m if facing > 0 else g.translate((0.0, 0.0, z)) @ g.rotate((1, 0, 0), 180) @ g.scale(size))


def looking_down(z=3.0, size=3, fov=5.0):
    """A small camera on the z axis looking down ``-z``; its centre pixel's ray is the axis."""
    return ds.Camera.look_at((0.0, 0.0, z), (0.0, 0.0, z - 1.0), (0.0, 1.0, 0.0), fov=fov, width=size, height=size)


def centre(image):
    h, w = image.shape[:2]
    return np.asarray(image[h // 2, w // 2])


def traced(scene, **kw):
    tracer = raytrace.prepare(scene, **kw)
    return tracer, np.asarray(tracer(scene.params))


BLACK = ds.Phong(kd=0.0, ks=0.0, ka=0.0)


# -- closed forms --------------------------------------------------------------------------


@pytest.mark.parametrize("depth", [0, 3, 10])
def test_a_hall_of_mirrors_is_the_geometric_series(depth):
    # two parallel mirrors, the camera between them: every bounce adds k_a I_a, weighted kr^k
    kr, ka = 0.5, 0.3
    mirror = ds.Phong(kd=0.0, ks=0.0, ka=ka, kr=kr)
    scene = ds.Scene(looking_down(0.0), [ds.Shape(plane(-1.0, +1), mirror, "a"), ds.Shape(plane(1.0, -1), mirror, "b")],
                     ambient=ds.AmbientLight(1.0))
    with jax.enable_x64(True):
        # a cut above 1% of the radiance warns
        with pytest.warns(UserWarning, match="leave out") if kr ** (depth + 1) > 0.01 else contextlib.nullcontext():
            tracer, image = traced(scene, depth=depth, cutoff=0.0, dtype=jnp.float64)
    exact = ka * sum(kr**k for k in range(depth + 1))
    np.testing.assert_allclose(centre(image), exact, rtol=0, atol=1e-6)
    assert tracer.cut_bound == pytest.approx(kr ** (depth + 1), rel=1e-12)  # the one branch the depth cut


@pytest.mark.parametrize("depth", [2, 4, 8])
def test_a_glass_slab_transmits_the_truncated_series(depth):
    # camera -> slab (z 0 to -0.5, n = 1.5) -> a wall of radiance 1: (1 - R)^2 sum_k R^(2k), 2 + 2k <= depth
    n = 1.5
    R = ((n - 1) / (n + 1)) ** 2
    glass = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=n, fresnel=True)
    wall = ds.Phong(kd=0.0, ks=0.0, ka=1.0)
    scene = ds.Scene(looking_down(3.0), [ds.Shape(plane(0.0, +1), glass, "front"), ds.Shape(plane(-0.5, -1), glass, "back"),
                                         ds.Shape(plane(-2.0, +1), wall, "wall")], ambient=ds.AmbientLight(1.0))
    with jax.enable_x64(True):
        _, image = traced(scene, depth=depth, cutoff=0.0, dtype=jnp.float64)
    exact = (1 - R) ** 2 * sum(R ** (2 * k) for k in range((depth - 2) // 2 + 1))
    np.testing.assert_allclose(centre(image), exact, rtol=1e-9)


def test_attenuated_shadows_multiply_the_sheets_transmittances():
    # a floor under a point light, three sheets between them: the light arrives times kt1 kt2 kt3 ("attenuate"),
    # not at all ("opaque"); the sheets seen from above do not refract (ior 1) and show what is behind them
    kts = (0.5, 0.6, 0.7)
    floor = ds.Phong(kd=0.8, ks=0.0, ka=0.0)
    sheets = [ds.Shape(plane(0.5 + 0.5 * k, +1, size=0.3), ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=t), f"sheet{k}")
              for k, t in enumerate(kts)]
    light = ds.PointLight((0.0, 0.0, 2.5), intensity=4.0)
    cam = ds.Camera.look_at((3.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov=2.0, width=3, height=3)
    scene = ds.Scene(cam, [ds.Shape(plane(0.0, +1), floor, "floor"), *sheets], [light])
    hit = _floor_point(cam)
    r2 = float(np.sum((np.array([0.0, 0.0, 2.5]) - hit) ** 2))
    cos = 2.5 / np.sqrt(r2)
    lit = 0.8 * 4.0 * cos / r2  # k_d I_p cos(theta) / r^2
    # the centre pixel sees the floor point `hit` through no sheet (the camera looks past them)
    with jax.enable_x64(True):
        _, att = traced(scene, depth=2, cutoff=0.0, transparent_shadows="attenuate", dtype=jnp.float64)
        _, opq = traced(scene, depth=2, cutoff=0.0, transparent_shadows="opaque", dtype=jnp.float64)
    np.testing.assert_allclose(centre(att), lit * np.prod(kts), rtol=1e-9)
    np.testing.assert_allclose(centre(opq), 0.0, atol=0.0)


def _floor_point(cam):
    """Where the camera's centre ray meets the floor z = 0."""
    o, d = cam.rays(np.float64)
    ray = d[d.shape[0] // 2, d.shape[1] // 2]
    return o - (o[2] / ray[2]) * ray


@pytest.mark.parametrize("kt", [0.0, 1.0])
def test_kt_zero_is_opaque_and_one_is_invisible(kt):
    # a sheet of kd = 1 - kt in front of a wall: I = (1 - kt) I_sheet + kt I_wall (the seed's interpolated transparency)
    sheet = ds.Phong(kd=0.0, ks=0.0, ka=1.0 - kt, kt=kt)
    wall = ds.Phong(kd=0.0, ks=0.0, ka=0.25)
    scene = ds.Scene(looking_down(3.0), [ds.Shape(plane(0.0, +1), sheet, "sheet"), ds.Shape(plane(-1.0, +1), wall, "wall")],
                     ambient=ds.AmbientLight(1.0))
    with jax.enable_x64(True):
        _, image = traced(scene, depth=3, cutoff=0.0, dtype=jnp.float64)
    np.testing.assert_allclose(centre(image), (1.0 - kt) * 1.0 + kt * 0.25, rtol=1e-12)


def test_a_ray_leaving_the_scene_returns_nothing():
    mirror = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kr=1.0)
    scene = ds.Scene(looking_down(3.0), [ds.Shape(plane(0.0, +1), mirror, "m")], ambient=ds.AmbientLight(1.0))
    _, image = traced(scene, depth=4)
    np.testing.assert_array_equal(image, 0.0)


def test_index_matched_glass_is_no_interface():
    # ior = 1 with Fresnel: F = 0, the ray goes straight through, the wall behind shows undimmed
    glass = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=1.0, fresnel=True)
    wall = ds.Phong(kd=0.0, ks=0.0, ka=0.4)
    scene = ds.Scene(looking_down(3.0), [ds.Shape(plane(0.0, +1), glass, "g"), ds.Shape(plane(-1.0, +1), wall, "w")],
                     ambient=ds.AmbientLight(1.0))
    _, image = traced(scene, depth=3, cutoff=0.0)
    np.testing.assert_allclose(image, 0.4, rtol=1e-6)


def test_a_scene_without_mirrors_or_glass_is_the_rasterizers_image():
    scene = ds.scenes.builtin("three_lights")
    assert not scene.effects & {"reflection", "transmission"}
    np.testing.assert_array_equal(np.asarray(ds.render(scene, method="raytrace")), np.asarray(ds.render(scene)))


def test_the_rasterizer_warns_that_it_ignores_mirrors():
    mirror = ds.Phong(kd=0.2, kr=0.5)
    scene = ds.Scene(looking_down(3.0), [ds.Shape(plane(0.0, +1), mirror, "m")], ambient=ds.AmbientLight(1.0))
    with pytest.warns(UserWarning, match="does not simulate reflection"):
        ds.prepare(scene)


# -- spheres ------------------------------------------------------------------------------------


def test_a_mirror_ball_reflects_the_wall_behind_the_camera_on_its_axis():
    # the centre pixel's ray meets the ball head-on and returns along the axis to the wall behind the camera
    ball = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kr=0.9)
    wall = ds.Phong(kd=0.0, ks=0.0, ka=0.5)
    mesh = g.icosphere((0.0, 0.0, 0.0), 1.0, level=2)
    scene = ds.Scene(looking_down(3.0), [ds.Shape(mesh, ball, "ball", sphere=(np.zeros(3), 1.0)),
                                         ds.Shape(plane(5.0, -1), wall, "wall")], ambient=ds.AmbientLight(1.0))
    _, image = traced(scene, depth=2, cutoff=0.0)
    np.testing.assert_allclose(centre(image), 0.9 * 0.5, rtol=1e-6)


def test_a_glass_ball_on_its_axis_is_two_interfaces():
    # through the centre at normal incidence: (1 - R)^2 of the wall behind, plus the internal echoes the depth keeps
    n = 1.5
    R = ((n - 1) / (n + 1)) ** 2
    ball = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=n, fresnel=True)
    wall = ds.Phong(kd=0.0, ks=0.0, ka=1.0)
    mesh = g.icosphere((0.0, 0.0, 0.0), 1.0, level=1)
    scene = ds.Scene(looking_down(3.0), [ds.Shape(mesh, ball, "ball", sphere=(np.zeros(3), 1.0)),
                                         ds.Shape(plane(-3.0, +1), wall, "wall")], ambient=ds.AmbientLight(1.0))
    with jax.enable_x64(True):
        _, image = traced(scene, depth=2, cutoff=0.0, dtype=jnp.float64)
    np.testing.assert_allclose(centre(image), (1 - R) ** 2, rtol=1e-9)


# -- gradients ------------------------------------------------------------------------------------


def _prism(ior):
    """Glass between z = 0 and the 45-degree plane y + z = -1: the axis ray meets the slope at 45 degrees inside.

    Reflected there (total internal reflection beyond ior = sqrt 2) it runs along +y to a red wall; transmitted it
    leaves through the slope towards a green floor. The pixel is a smooth function of ior except at sqrt 2.
    """
    glass = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=ior, fresnel=True)
    red = ds.Phong(kd=0.0, ks=0.0, ka=(1.0, 0.0, 0.0))
    green = ds.Phong(kd=0.0, ks=0.0, ka=(0.0, 1.0, 0.0))
    slope = g.rectangle(g.translate((0.0, 0.0, -1.0)) @ g.rotate((1, 0, 0), 135) @ g.scale(3.0))  # normal (0, -1, -1)/sqrt 2
    wall = g.rectangle(g.translate((0.0, 4.0, -1.0)) @ g.rotate((1, 0, 0), 90) @ g.scale((100.0, 0.5, 1.0)))  # normal -y
    floor = plane(-20.0, +1)
    cam = looking_down(3.0, size=1, fov=1.0)
    shapes = [ds.Shape(plane(0.0, +1, size=3.0), glass, "top"), ds.Shape(slope, glass, "slope"),
              ds.Shape(wall, red, "wall"), ds.Shape(floor, green, "floor")]
    return ds.Scene(cam, shapes, ambient=ds.AmbientLight(1.0))


def _prism_pixel(ior0):
    """``f(ior)``: the prism's pixel (red + green) on the tree traced at ``ior0``, float64."""
    scene = _prism(ior0)
    tracer = raytrace.prepare(scene, depth=3, cutoff=0.0, dtype=jnp.float64)

    def f(ior):
        mats = list(scene.params.materials)
        for k in (0, 1):
            mats[k] = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=ior, fresnel=True)
        return jnp.sum(tracer(scene.params._replace(materials=tuple(mats)))[..., :2])

    return tracer, scene, f


@pytest.mark.parametrize("ior", [1.3, 1.6])
def test_the_gradient_in_ior_is_the_central_difference(ior):
    with jax.enable_x64(True):
        tracer, scene, f = _prism_pixel(ior)
        grad = float(jax.grad(f)(jnp.float64(ior)))
        fd = central_difference(lambda x: f(jnp.float64(x[0])), np.array([ior]), h=1e-6)[0]
        assert tracer.changed(scene.params) == 0
    assert np.isfinite(grad) and grad != 0.0
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


@pytest.mark.parametrize("offset", [0.0, 1e-7, -1e-7])
def test_at_the_critical_angle_values_and_gradients_are_finite(offset):
    ior = np.sqrt(2.0) + offset
    with jax.enable_x64(True):
        _, _, f = _prism_pixel(ior)
        value, grad = jax.value_and_grad(f)(jnp.float64(ior))
        _, _, f_far = _prism_pixel(np.sqrt(2.0) + 1e-3)
        beyond = float(f_far(jnp.float64(np.sqrt(2.0) + 1e-3)))
    assert np.isfinite(float(value)) and np.isfinite(float(grad))
    # continuity: at and just below the critical angle the slope reflects (nearly) everything, as beyond it
    assert abs(float(value) - beyond) < 1e-2


def test_a_structure_change_is_counted():
    with jax.enable_x64(True):
        tracer, scene, _ = _prism_pixel(1.3)  # transmits at the slope
        mats = list(scene.params.materials)
        for k in (0, 1):
            mats[k] = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=1.6, fresnel=True)  # now totally reflected
        assert tracer.changed(scene.params._replace(materials=tuple(mats))) > 0


def test_gradients_in_kr_and_kt_are_the_central_differences():
    wall = ds.Phong(kd=0.0, ks=0.0, ka=0.6)

    def scene_of(kr, kt):
        sheet = ds.Phong(kd=0.0, ks=0.0, ka=0.2, kr=kr, kt=kt)
        return ds.Scene(looking_down(3.0), [ds.Shape(plane(0.0, +1), sheet, "s"), ds.Shape(plane(-1.0, +1), wall, "w"),
                                            ds.Shape(plane(4.0, -1), wall, "above")], ambient=ds.AmbientLight(1.0))

    with jax.enable_x64(True):
        scene = scene_of(0.3, 0.4)
        tracer = raytrace.prepare(scene, depth=4, cutoff=0.0, dtype=jnp.float64)

        def f(x):
            mats = list(scene.params.materials)
            mats[0] = ds.Phong(kd=0.0, ks=0.0, ka=0.2, kr=x[0], kt=x[1])
            return jnp.sum(tracer(scene.params._replace(materials=tuple(mats))))

        x0 = np.array([0.3, 0.4])
        grad = np.asarray(jax.grad(f)(jnp.asarray(x0)))
        fd = central_difference(lambda x: f(jnp.asarray(x)), x0, h=1e-6)
    np.testing.assert_allclose(grad, fd, rtol=1e-6)


# -- bad input ------------------------------------------------------------------------------------


@pytest.mark.parametrize("kw, match", [
    ({"depth": -1}, "depth must be an integer"),
    ({"depth": 2.5}, "depth must be an integer"),
    ({"cutoff": 1.5}, "cutoff must be a number"),
    ({"transparent_shadows": "glass"}, "transparent_shadows must be one of"),
])
def test_bad_options_are_named(kw, match):
    scene = ds.Scene(looking_down(3.0), [ds.Shape(plane(0.0, +1), ds.Phong(kr=0.5), "m")])
    with pytest.raises(ValueError, match=match):
        raytrace.prepare(scene, **kw)


def test_bad_material_values_are_named():
    with pytest.raises(ValueError, match="Phong.ior must be > 0"):
        ds.Phong(ior=0.0)
    with pytest.raises(ValueError, match="Phong.kt must be non-negative"):
        ds.Phong(kt=-0.1)
    with pytest.raises(ValueError, match="Shape.sphere must be"):
        ds.Shape(g.icosphere(), ds.Phong(), "s", sphere=(np.zeros(3), -1.0))


# -- the built-in `whitted` scene: each of the seed's six behaviours on its object's pixels ----------------


@pytest.fixture(scope="module")
def whitted():
    scene = ds.scenes.builtin("whitted", width=32, height=24)
    tracer = raytrace.prepare(scene, transparent_shadows="attenuate")  # the default depth: no warning of a cut
    assert tracer.cut_rms < raytrace.CUT_WARNING
    tree = raytrace.trace_tree(scene, transparent_shadows="attenuate")
    names = [s.name for s in scene.shapes]
    top = tree.levels[0]
    seen = {name: top.hit & (top.shape == k) for k, name in enumerate(names)}
    return scene, tracer, tree, names, seen


def _with(scene, light_scale=(1.0, 1.0), ambient=1.0, **materials):
    """``scene.params`` with the lights' (and ambient light's) intensities scaled and some materials replaced (by name)."""
    names = [s.name for s in scene.shapes]
    mats = list(scene.params.materials)
    for name, m in materials.items():
        mats[names.index(name)] = m
    lights = tuple(dataclasses_replace(light, intensity=light.intensity * k) for light, k in zip(scene.lights, light_scale))
    amb = dataclasses_replace(scene.ambient, intensity=scene.ambient.intensity * ambient)
    return scene.params._replace(materials=tuple(mats), lights=lights, ambient=amb)


def dataclasses_replace(module, **kw):
    import equinox as eqx

    (name, value), = kw.items()
    return eqx.tree_at(lambda m: getattr(m, name), module, value)


def test_whitted_every_object_is_in_view(whitted):
    _, _, _, names, seen = whitted
    assert names == ["glass_ball", "glass_block", "mirror_ball", "floor", "blocker", "sheet"]
    assert all(seen[n].sum() >= 4 for n in names), {n: int(seen[n].sum()) for n in names}


def test_whitted_the_glass_ball_reflects_and_refracts(whitted):
    _, _, tree, names, seen = whitted
    first = np.flatnonzero(seen["glass_ball"])
    children = tree.levels[1]
    from_ball = np.isin(children.parent, first)
    assert {1, 2} <= set(children.branch[from_ball].tolist())  # both a reflected and a transmitted ray at every hit
    assert np.sum(from_ball) == 2 * first.size


def test_whitted_the_glass_block_totally_reflects_inside(whitted):
    _, _, tree, names, _ = whitted
    block = names.index("glass_block")
    inside = [lv.hit & (lv.shape == block) & ~lv.front for lv in tree.levels[1:]]
    tir = [lv.tir[m] for lv, m in zip(tree.levels[1:], inside)]
    assert sum(int(m.sum()) for m in inside) > 0 and sum(int(t.sum()) for t in tir) > 0


def test_whitted_the_mirror_ball_shows_what_it_reflects(whitted):
    scene, tracer, _, _, seen = whitted
    image = np.asarray(tracer(scene.params)).reshape(-1, 3)
    matte = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kr=1e-12)  # the same tree, the mirror all but off: black
    dull = np.asarray(tracer(_with(scene, mirror_ball=matte))).reshape(-1, 3)
    m = seen["mirror_ball"]
    assert np.all(image[m].sum(axis=1) >= dull[m].sum(axis=1)) and np.mean(image[m] - dull[m]) > 0.01


def test_whitted_the_box_blocks_a_light_and_the_sheet_attenuates_it(whitted):
    # on the floor: where light 0's shadow ray crosses the sheet alone, the floor gets kt of that light; where
    # the box (an opaque shape) is in the way, none of it. Light is linear, so I = I_1 + kt I_0(kt = 1) there.
    scene, tracer, tree, names, seen = whitted
    sheet_t = list(tree.transparent).index(names.index("sheet"))
    top = tree.levels[0]
    opaque, crossed = top.visibility[0], top.crossed[0]
    others = np.delete(crossed, sheet_t, axis=1).max(axis=1)
    floor = seen["floor"]
    through_sheet = floor & (opaque == 1) & (crossed[:, sheet_t] == 1) & (others == 0)
    blocked = floor & (opaque == 0)
    assert through_sheet.sum() >= 2 and blocked.sum() >= 2
    kt = 0.6
    full = np.asarray(tracer(scene.params)).reshape(-1, 3)
    only_1 = np.asarray(tracer(_with(scene, light_scale=(0.0, 1.0)))).reshape(-1, 3)
    clear_sheet = ds.Phong(kd=(0.05, 0.15, 0.25), ka=0.0, ks=0.0, kt=1.0)
    only_0 = np.asarray(tracer(_with(scene, light_scale=(1.0, 0.0), ambient=0.0, sheet=clear_sheet))).reshape(-1, 3)
    np.testing.assert_allclose(full[through_sheet], only_1[through_sheet] + kt * only_0[through_sheet], rtol=1e-5)
    np.testing.assert_allclose(full[blocked], only_1[blocked], rtol=1e-5)
    assert np.all(only_0[through_sheet].sum(axis=1) > 0)


def test_whitted_the_floor_diffuses_as_the_rasterizer_shades_it(whitted):
    # the floor has no kr and no kt: its pixels' own local term is the raster's (in opaque mode, where only the
    # pixels whose shadow rays cross nothing transparent are compared)
    scene, tracer, tree, _, seen = whitted
    top = tree.levels[0]
    clean = seen["floor"] & np.all([c.max(axis=1) == 0 for c in top.crossed], axis=0)
    traced_img = np.asarray(tracer(scene.params)).reshape(-1, 3)
    with pytest.warns(UserWarning, match="does not simulate"):
        raster = np.asarray(ds.render(scene, supersample=1)).reshape(-1, 3)
    np.testing.assert_allclose(traced_img[clean], raster[clean], rtol=2e-3)


def test_the_default_raytraced_render_refines_only_its_edges():
    # as the raster's default: one ray tree per pixel, then 4 x 4 trees at the pixels where that image has an edge
    from diffshade.render import edge_pixels

    scene = ds.scenes.builtin("whitted", width=64, height=48)  # edges under half the image: refined alone
    coarse = np.asarray(ds.render(scene, method="raytrace", depth=3, supersample=1))
    default = np.asarray(ds.render(scene, method="raytrace", depth=3))
    edges = np.zeros(coarse.shape[:2], bool).reshape(-1)
    edges[edge_pixels(coarse, reach=scene.camera.rfilter.reach)] = True
    edges = edges.reshape(coarse.shape[:2])
    assert 0 < edges.sum() < edges.size
    np.testing.assert_array_equal(default[~edges], coarse[~edges])
    assert np.abs(default[edges] - coarse[edges]).max() > 0


def test_the_paths_of_a_hall_of_mirrors_bounce_between_the_planes():
    mirror = ds.Phong(kd=0.0, ks=0.0, ka=0.3, kr=0.5)
    scene = ds.Scene(looking_down(0.0), [ds.Shape(plane(-1.0, +1), mirror, "a"), ds.Shape(plane(1.0, -1), mirror, "b")],
                     ambient=ds.AmbientLight(1.0))
    centre_pixel = 4  # of the 3 x 3 film: its ray is the axis
    with pytest.warns(UserWarning, match="leave out"):
        tracer = raytrace.prepare(scene, depth=4, cutoff=0.0, pixels=[centre_pixel])
    paths = tracer.paths(scene.params)
    assert [len(p["hit"]) for p in paths] == [1] * 5
    z = [float(p["point"][0, 2]) for p in paths]
    np.testing.assert_allclose(z, [-1.0, 1.0, -1.0, 1.0, -1.0], atol=1e-6)
    np.testing.assert_allclose(paths[1]["origin"][0, 2], -1.0 + tracer.eps, rtol=1e-9)  # leaves the mirror eps above it


def _grazing(theta_deg, ior, height=0.01, gap=0.05):
    """A camera ray ``theta`` from the normal onto a glass interface (z = 0), ``height`` above it, under a grey ceiling and
    above a darker floor, each ``gap`` from it. Small, so that the rays' offset (1e-4 of the scene's extent, about
    ``gap tan theta``) stays well inside the gaps."""
    theta = np.radians(theta_deg)
    d = np.array([np.sin(theta), 0.0, -np.cos(theta)])
    origin = np.array([0.0, 0.0, height])
    cam = ds.Camera.look_at(tuple(origin), tuple(origin + d), (0.0, 0.0, 1.0), fov=0.01, width=1, height=1)
    far = (height + gap) * np.tan(theta) + 1.0  # the planes reach past where the rays land
    glass = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=ior, fresnel=True)
    shapes = [ds.Shape(plane(0.0, +1, size=far), glass, "glass"), ds.Shape(plane(gap, -1, size=far), ds.Phong(kd=0.0, ks=0.0, ka=0.6), "ceiling"),
              ds.Shape(plane(-gap, +1, size=far), ds.Phong(kd=0.0, ks=0.0, ka=0.3), "floor")]
    return ds.Scene(cam, shapes, ambient=ds.AmbientLight(1.0))


@pytest.mark.parametrize("theta_deg", [89.0, 89.9])
def test_at_grazing_incidence_the_tree_reflects_fresnels_share_and_its_gradient_is_right(theta_deg):
    """Grazing incidence on a dielectric, through a rendered tree: F -> 1, the value Fresnel's, the gradient in ior finite."""
    ior = 1.5
    scene = _grazing(theta_deg, ior)
    with jax.enable_x64(True):
        tracer = raytrace.prepare(scene, depth=1, cutoff=0.0, dtype=jnp.float64)

        def f(n):
            mats = list(scene.params.materials)
            mats[0] = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=n, fresnel=True)
            return jnp.sum(tracer(scene.params._replace(materials=tuple(mats)))[..., 0])

        value, grad = jax.value_and_grad(f)(jnp.float64(ior))
        fd = central_difference(lambda x: f(jnp.float64(x[0])), np.array([ior]), h=1e-6)[0]
        assert tracer.changed(scene.params) == 0
    rs, rp = fresnel_angles(np.radians(theta_deg), ior)
    F = 0.5 * (rs + rp)
    assert F > 0.9
    np.testing.assert_allclose(float(value), 0.6 * F + 0.3 * (1.0 - F), rtol=1e-6)
    assert np.isfinite(float(grad)) and float(grad) != 0.0
    np.testing.assert_allclose(float(grad), fd, rtol=1e-5)
