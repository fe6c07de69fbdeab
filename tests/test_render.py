"""The renderer against independent references: the exact sphere computed here in
numpy, hand-written shading algorithms, float64 central differences of image
losses, and the effect specialisation seen in the compiled code."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import geometry
from diffshade.scene.builtin import DEFAULT_SPHERE_LEVEL
from helpers import all_finite


# ---------------------------------------------------------------------------
# An independent numpy reference: classic Phong at given points, point lights.
# ---------------------------------------------------------------------------
def np_phong(p, n, eye, ka, kd, ks, shininess, lights, ambient):
    """Seed formula, written out in numpy: p, n (..., 3); lights = [(pos, I_p (3,))]."""
    v = eye - p
    v = v / np.linalg.norm(v, axis=-1, keepdims=True)
    out = np.asarray(ka) * ambient * np.ones_like(p)
    for pos, intensity in lights:
        d = pos - p
        dist = np.linalg.norm(d, axis=-1, keepdims=True)
        l = d / dist
        cos_t = np.sum(n * l, axis=-1, keepdims=True)
        r = 2 * cos_t * n - l
        cos_a = np.clip(np.sum(r * v, axis=-1, keepdims=True), 0, None)
        lit = cos_t > 0
        term = kd * np.clip(cos_t, 0, None) + np.where(lit, ks * cos_a**shininess, 0.0)
        out = out + np.asarray(intensity) / dist**2 * term
    return out


def exact_sphere_hits(camera, center=np.zeros(3), radius=1.0):
    """Ray/sphere intersection for every pixel ray, in numpy: (hit mask, points, normals)."""
    o, d = camera.rays(np.float64)
    oc = o - center
    b = d @ oc
    disc = b * b - (oc @ oc - radius**2)
    hit = disc > 0
    t = -b - np.sqrt(np.where(hit, disc, 0))
    p = o + t[..., None] * d
    return hit, p, (p - center) / radius


def sphere_scene(width=96, height=96, level=DEFAULT_SPHERE_LEVEL, n=50.0, ks=0.4, lights=None, ambient=0.05):
    material = ds.Phong(ka=(0.9, 0.3, 0.2), kd=(0.7, 0.25, 0.15), ks=ks, n=n)
    camera = ds.Camera.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), fov=40.0, width=width, height=height)
    lights = lights if lights is not None else [ds.PointLight(position=(3.0, 4.0, 5.0), intensity=40.0)]
    return ds.Scene(camera, [ds.Shape(geometry.icosphere(level=level), material, name="ball")], lights, ds.AmbientLight(ambient))


def interior(camera, margin=0.2):
    """Pixels well inside the exact sphere's silhouette: N.V > margin."""
    hit, p, n = exact_sphere_hits(camera)
    o, _ = camera.rays(np.float64)
    v = o - p
    v /= np.linalg.norm(v, axis=-1, keepdims=True)
    return hit & (np.sum(n * v, axis=-1) > margin)


def rel_rmse(a, b, mask):
    a, b = np.asarray(a)[mask], np.asarray(b)[mask]
    return np.sqrt(np.mean((a - b) ** 2)) / np.sqrt(np.mean(b**2))


class TestAgainstExactSphere:
    def test_phong_default_tessellation_under_0p1_percent(self):
        # Done-when: a Phong-shaded sphere at the default tessellation matches the exact
        # sphere to < 0.1% relative RMSE on interior pixels (silhouette band N.V < 0.2 excluded,
        # where the faceted outline differs from the circle by construction).
        scene = sphere_scene(width=128, height=128)
        image = np.asarray(ds.render(scene, shading="phong", supersample=1))  # the closed form is at pixel centres
        hit, p, n = exact_sphere_hits(scene.camera)
        m = scene.materials[0]
        ref = np_phong(p, n, np.array(scene.camera.origin), m.ka, m.kd, m.ks, 50.0, [(np.array([3.0, 4.0, 5.0]), 40.0)], 0.05)
        mask = interior(scene.camera)
        err = rel_rmse(image, ref, mask)
        assert err < 1e-3, err

    def test_exact_gbuffer_matches_numpy_to_roundoff(self):
        # Same shading code over the analytic G-buffer: only arithmetic differs from numpy.
        scene = sphere_scene(width=64, height=48)
        renderer = ds.prepare(scene)
        exact = eqx.tree_at(lambda r: r.gbuffer, renderer, ds.visibility.sphere_gbuffer(scene.camera))
        image = np.asarray(exact(scene.params))
        hit, p, n = exact_sphere_hits(scene.camera)
        m = scene.materials[0]
        ref = np_phong(p, n, np.array(scene.camera.origin), m.ka, m.kd, m.ks, 50.0, [(np.array([3.0, 4.0, 5.0]), 40.0)], 0.05)
        ref = np.where(hit[..., None], ref, 0.0)
        np.testing.assert_allclose(image, ref, rtol=1e-10, atol=1e-13)

    def test_lambert_sphere_directional(self):
        # Lambert sphere under a directional light: I = k_d E max(N.L, 0), N exact.
        light = ds.DirectionalLight(direction=(-1.0, -0.5, -1.0), intensity=1.3)
        scene = sphere_scene(width=96, height=96, ks=0.0, lights=[light], ambient=0.0)
        image = np.asarray(ds.render(scene, supersample=1))
        _, _, n = exact_sphere_hits(scene.camera)
        l = -np.array([-1.0, -0.5, -1.0]) / np.linalg.norm([-1.0, -0.5, -1.0])
        ref = 1.3 * np.asarray(scene.materials[0].kd) * np.clip(n @ l, 0, None)[..., None]
        mask = interior(scene.camera) & (n @ l > 0.05)  # also away from the terminator's kink
        assert rel_rmse(image, ref, mask) < 1e-3

    @pytest.mark.parametrize("shading", ["flat", "gouraud", "phong"])
    def test_error_falls_with_tessellation(self, shading):
        errs = []
        for level in (1, 2, 3, 4):
            scene = sphere_scene(width=96, height=96, level=level, n=10.0)
            image = np.asarray(ds.render(scene, shading=shading, supersample=1))
            hit, p, n = exact_sphere_hits(scene.camera)
            m = scene.materials[0]
            ref = np_phong(p, n, np.array(scene.camera.origin), m.ka, m.kd, m.ks, 10.0, [(np.array([3.0, 4.0, 5.0]), 40.0)], 0.05)
            errs.append(rel_rmse(image, ref, interior(scene.camera)))
        assert all(b < a for a, b in zip(errs, errs[1:])), errs
        # second-order for normal interpolation, first-order for flat faces (h halves per level)
        rate = np.log2(errs[-2] / errs[-1])
        assert rate > (0.7 if shading == "flat" else 1.5), (errs, rate)


class TestShadingAlgorithms:
    """Each algorithm evaluates the model where it says it does (reference written here)."""

    def _setup(self, shading):
        scene = sphere_scene(width=48, height=48, level=1, n=8.0)
        renderer = ds.prepare(scene, shading=shading)
        image = np.asarray(renderer(scene.params))
        g = renderer.gbuffer
        geo = ds.visibility.scene_geometry(scene.shapes)
        m = scene.materials[0]
        eye = np.array(scene.camera.origin)
        model = lambda p, n: np_phong(p, n, eye, m.ka, m.kd, m.ks, 8.0, [(np.array([3.0, 4.0, 5.0]), 40.0)], 0.05)  # noqa: E731
        return image, g, geo, model

    def test_flat_is_centroid_with_face_normal(self):
        image, g, geo, model = self._setup("flat")
        tri = geo.vertices[geo.faces]
        centroid = tri.mean(axis=1)
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.linalg.norm(fn, axis=-1, keepdims=True)
        per_face = model(centroid, fn)
        front = np.asarray(g.front)
        fid = np.asarray(g.face_id)
        np.testing.assert_allclose(image[front], per_face[fid[front]], rtol=1e-12)
        assert np.all(image[~front] == 0)

    def test_gouraud_interpolates_vertex_colours(self):
        image, g, geo, model = self._setup("gouraud")
        # the classic rule: vertex normal = normalised mean of the adjacent unit face normals
        tri = geo.vertices[geo.faces]
        fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        fn /= np.linalg.norm(fn, axis=-1, keepdims=True)
        vn = np.zeros_like(geo.vertices)
        for k in range(3):
            np.add.at(vn, geo.faces[:, k], fn)
        vn /= np.linalg.norm(vn, axis=-1, keepdims=True)
        per_vertex = model(geo.vertices, vn)
        front = np.asarray(g.front)
        fid, bary = np.asarray(g.face_id)[front], np.asarray(g.barycentric)[front]
        expected = np.einsum("pk,pkc->pc", bary, per_vertex[geo.faces[fid]])
        np.testing.assert_allclose(image[front], expected, rtol=1e-10)

    def test_phong_renormalises_interpolated_normals(self):
        image, g, geo, model = self._setup("phong")
        front = np.asarray(g.front)
        fid, bary = np.asarray(g.face_id)[front], np.asarray(g.barycentric)[front]
        p = np.einsum("pk,pkc->pc", bary, geo.vertices[geo.faces[fid]])
        n = np.einsum("pk,pkc->pc", bary, geo.vertex_normals[geo.faces[fid]])
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        np.testing.assert_allclose(image[front], model(p, n), rtol=1e-10)

    def test_with_shading_reuses_the_geometry_stage(self):
        scene = sphere_scene(width=24, height=24, level=2)
        phong = ds.prepare(scene, shading="phong")
        for shading in ("flat", "gouraud"):
            np.testing.assert_array_equal(
                np.asarray(phong.with_shading(shading)(scene.params)), np.asarray(ds.render(scene, shading=shading, supersample=1))
            )
        with pytest.raises(ValueError, match="shading"):
            phong.with_shading("toon")

    def test_algorithms_differ_on_coarse_mesh_agree_on_fine(self):
        coarse = [np.asarray(ds.render(sphere_scene(48, 48, level=1), shading=s, supersample=1)) for s in ("flat", "gouraud", "phong")]
        assert np.abs(coarse[0] - coarse[2]).max() > 0.05
        fine = [np.asarray(ds.render(sphere_scene(48, 48, level=5, n=10.0), shading=s, supersample=1)) for s in ("flat", "gouraud", "phong")]
        mask = interior(sphere_scene(48, 48).camera)
        assert rel_rmse(fine[1], fine[2], mask) < 2e-3


class TestSupersampling:
    def test_box_filter_of_finer_film(self):
        scene = sphere_scene(width=32, height=24, level=3)
        s2 = np.asarray(ds.render(scene, supersample=2))
        fine_cam = scene.camera.with_film(64, 48)
        fine = np.asarray(ds.render(eqx.tree_at(lambda sc: sc.camera, scene, fine_cam), supersample=1))
        expected = fine.reshape(24, 2, 32, 2, 3).mean(axis=(1, 3))
        np.testing.assert_allclose(s2, expected, rtol=1e-12, atol=1e-15)

    def test_supersampled_silhouette_approaches_coverage(self):
        # An unlit-by-light, ambient-only sphere: the pixel value is ka I_a times covered area.
        scene = sphere_scene(width=16, height=16, level=4, lights=[], ambient=1.0)
        img = np.asarray(ds.render(scene, supersample=8))[..., 0]
        ka = float(scene.materials[0].ka[0])
        # total covered area in pixels vs the projected disc area of the exact sphere
        cam = scene.camera
        dist, r = 4.0, 1.0
        half_angle = np.arcsin(r / dist)
        disc_radius_px = np.tan(half_angle) / cam.tan_half_fov_x * cam.width / 2
        expected_area = np.pi * disc_radius_px**2
        assert abs(img.sum() / ka - expected_area) / expected_area < 0.02


class TestEffects:
    def _prims(self, jaxpr):
        names = set()

        def walk(j):
            for eqn in j.eqns:
                names.add(eqn.primitive.name)
                for v in eqn.params.values():
                    for sub in v if isinstance(v, (list, tuple)) else [v]:
                        if hasattr(sub, "jaxpr"):
                            walk(sub.jaxpr if hasattr(sub.jaxpr, "eqns") else sub.jaxpr.jaxpr)
                        elif hasattr(sub, "eqns"):
                            walk(sub)

        walk(jaxpr.jaxpr)
        return names

    def test_diffuse_only_has_no_pow(self):
        scene = ds.scenes.builtin("diffuse", width=16, height=16)
        assert scene.effects == frozenset({"diffuse"})
        renderer = ds.prepare(scene)
        prims = self._prims(renderer.jaxpr(scene.params))
        assert "pow" not in prims and "acos" not in prims, prims

    def test_specular_and_spot_scene_has_pow_and_acos(self):
        scene = ds.scenes.builtin("three_lights", width=16, height=16)
        assert {"specular", "attenuation", "spot", "diffuse", "ambient"} <= scene.effects
        prims = self._prims(ds.prepare(scene).jaxpr(scene.params))
        assert "pow" in prims and "acos" in prims

    def test_fitted_parameters_keep_terms(self):
        scene = sphere_scene(16, 16, ks=0.0)
        assert "specular" not in scene.effects
        assert "specular" in ds.effects(scene, fitted=("ks",))
        assert "specular" in ds.effects(scene, fitted=("ball.ks",))
        assert "specular" in ds.prepare(scene, fitted=("ks",)).effects

    def test_effects_do_not_change_the_image(self):
        # Dropping a term that is exactly zero must not change a pixel. "shadows" is not such a
        # term: forced onto a lone tessellated sphere it darkens the terminator band where the
        # face (geometric) normal already faces away from the light (tests/test_shadows.py).
        scene = sphere_scene(32, 32, ks=0.0)
        lean = np.asarray(ds.render(scene, supersample=1))
        full = np.asarray(ds.prepare(scene, effects=ds.scene.EFFECTS - {"shadows"})(scene.params))
        np.testing.assert_array_equal(lean, full)

    def test_unknown_effect(self):
        with pytest.raises(ValueError, match="unknown effects"):
            ds.prepare(sphere_scene(8, 8), effects={"caustics"})


def _loss_fn(renderer, scene, target):
    def loss(params):
        return jnp.sum((renderer(params) - target) ** 2 * jnp.linspace(0.5, 1.5, target.size).reshape(target.shape))

    return loss


PARAMETERS = {
    "ka": lambda p: p.materials[0].ka,
    "kd": lambda p: p.materials[0].kd,
    "ks": lambda p: p.materials[0].ks,
    "n": lambda p: p.materials[0].n,
    "point.intensity": lambda p: p.lights[0].intensity,
    "point.position": lambda p: p.lights[0].position,
    "att.c": lambda p: p.lights[0].attenuation.c,
    "att.l": lambda p: p.lights[0].attenuation.l,
    "att.q": lambda p: p.lights[0].attenuation.q,
    "dir.intensity": lambda p: p.lights[1].intensity,
    "dir.direction": lambda p: p.lights[1].direction,
    "spot.intensity": lambda p: p.lights[2].intensity,
    "spot.position": lambda p: p.lights[2].position,
    "spot.exponent": lambda p: p.lights[2].exponent,
    "ambient": lambda p: p.ambient.intensity,
}


def gradient_scene(config):
    n = {"ordinary": 12.0, "n200": 200.0, "n1": 1.0}.get(config, 12.0)
    point_pos = (2.0, 2.5, 3.0)
    dir_light = (-1.0, -0.3, -0.8)
    if config == "grazing":
        dir_light = (-1.0, 0.0, 0.0)  # terminator exactly through the middle of the view
    if config == "light_at_surface":
        point_pos = tuple(np.array([0.3, 0.2, 1.0]) / np.linalg.norm([0.3, 0.2, 1.0]))  # on the sphere
    lights = [
        ds.PointLight(point_pos, (20.0, 15.0, 10.0), ds.Attenuation(0.5, 0.3, 1.0)),
        ds.DirectionalLight(dir_light, (0.3, 0.4, 0.5)),
        ds.SpotLight((-2.0, 1.0, 3.0), (2.0, -1.0, -3.0), 25.0, profile="warn", exponent=3.0, cutoff_angle=40.0),
    ]
    material = ds.Phong(ka=(0.2, 0.3, 0.4), kd=(0.5, 0.4, 0.3), ks=(0.3, 0.3, 0.2), n=n)
    camera = ds.Camera.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), fov=35.0, width=20, height=16)
    return ds.Scene(camera, [ds.Shape(geometry.icosphere(level=2), material)], lights, ds.AmbientLight((0.1, 0.1, 0.2)))


@pytest.mark.parametrize("config", ["ordinary", "n200", "n1", "grazing", "light_at_surface"])
def test_image_gradients_match_central_differences(config):
    """jax.grad of an image loss w.r.t. every parameter equals a float64 central difference."""
    scene = gradient_scene(config)
    renderer = ds.prepare(scene)
    # Strongly typed leaves: the differences below replace a leaf by a float64 array, and a
    # weakly typed scalar leaf (n, c, l, q, ...) replaced by a strong one is a new
    # signature for the compiled renderer (one compilation per such parameter otherwise).
    params = jax.tree_util.tree_map(lambda x: jnp.asarray(x, dtype=jnp.result_type(x)), scene.params)
    target = np.asarray(renderer(params)) * 0.7 + 0.01
    loss = _loss_fn(renderer, scene, target)
    grads = jax.grad(loss)(params)
    assert all_finite(grads)
    for name, where in PARAMETERS.items():
        x0 = np.asarray(where(params), dtype=np.float64)
        g = np.asarray(where(grads))
        fd = np.zeros_like(x0)
        h = 1e-6 * max(1.0, float(np.abs(x0).max()))
        for k in range(x0.size):
            e = np.zeros(x0.size)
            e[k] = h
            e = e.reshape(x0.shape)
            up = float(loss(eqx.tree_at(where, params, jnp.asarray(x0 + e))))
            dn = float(loss(eqx.tree_at(where, params, jnp.asarray(x0 - e))))
            fd.reshape(-1)[k] = (up - dn) / (2 * h)
        scale = max(np.abs(fd).max(), 1e-8)
        np.testing.assert_allclose(g, fd, rtol=1e-5, atol=1e-5 * scale, err_msg=f"{config}: {name}")


def test_float32_matches_float64():
    scene = sphere_scene(width=64, height=64, n=20.0)
    f64 = np.asarray(ds.render(scene, dtype=jnp.float64))
    f32 = np.asarray(ds.render(scene, dtype=jnp.float32))
    assert f32.dtype == np.float32 and f64.dtype == np.float64
    mask = interior(scene.camera)
    rel = np.abs(f32 - f64)[mask] / np.maximum(np.abs(f64)[mask], 1e-3)
    assert rel.max() < 1e-5, rel.max()


@pytest.mark.parametrize("shading", ["flat", "gouraud", "phong"])
def test_depth_cue_weights_add_up_to_one(shading):
    # An ambient-only white plane fogged towards white is exactly white at every depth:
    # alpha I + (1 - alpha) I_dc with I = I_dc = 1, whatever the shading algorithm.
    floor = geometry.rectangle(geometry.translate((0, -1, 0)) @ geometry.rotate((1, 0, 0), -90.0) @ geometry.scale(4.0))
    cam = ds.Camera.look_at((0, 1.0, 5.0), (0, -1, 0), fov=50.0, width=32, height=32)
    cue = ds.DepthCue(near=2.0, far=9.0, alpha_far=0.0, color=1.0)
    scene = ds.Scene(cam, [ds.Shape(floor, ds.Phong(ka=1.0, kd=0.0))], ambient=ds.AmbientLight(1.0), depth_cue=cue)
    renderer = ds.prepare(scene, shading=shading)
    img = np.asarray(renderer(scene.params))
    front = np.asarray(renderer.gbuffer.front)
    np.testing.assert_allclose(img[front], 1.0, rtol=1e-12)
    # and with a black cue colour the image is alpha(d) itself, d the pixel's eye distance
    dark = eqx.tree_at(lambda p: p.depth_cue.color, scene.params, jnp.zeros(3))
    d = np.asarray(renderer.gbuffer.depth)[front]
    np.testing.assert_allclose(np.asarray(renderer(dark))[front][:, 0], np.clip(1 - (d - 2.0) / 7.0, 0, 1), rtol=1e-12)


class TestHardGeometry:
    def test_degenerate_triangles_and_zero_normals_render_finite(self):
        # A quad plus a zero-area sliver and a vertex with a zero-length normal.
        v = np.array([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0], [0.5, 0.5, 0.0]], dtype=float)
        f = np.array([[0, 1, 2], [0, 2, 3], [0, 4, 2]])  # the last is degenerate (collinear)
        normals = np.array([[0, 0, 1], [0, 0, 1], [0, 0, 0], [0, 0, 1], [0, 0, 1]], dtype=float)
        mesh = geometry.Mesh(v, f, normals)
        cam = ds.Camera.look_at((0.2, 0.1, 3.0), (0, 0, 0), fov=60.0, width=24, height=24)
        scene = ds.Scene(cam, [ds.Shape(mesh, ds.Phong(kd=0.5, ks=0.5, n=30.0))], [ds.PointLight((0, 0, 2.0), 3.0)], ds.AmbientLight(0.1))
        for shading in ("flat", "gouraud", "phong"):
            renderer = ds.prepare(scene, shading=shading)
            img = renderer(scene.params)
            assert all_finite(img)
            g = jax.grad(lambda p: renderer(p).sum())(scene.params)
            assert all_finite(g)

    def test_back_faces_are_black(self):
        # A rectangle facing away from the camera reflects nothing (one-sided, as in Mitsuba).
        rect = geometry.rectangle()  # normal +z
        cam = ds.Camera.look_at((0, 0, -3.0), (0, 0, 0), fov=40.0, width=8, height=8)
        scene = ds.Scene(cam, [ds.Shape(rect, ds.lambertian(0.5))], [ds.DirectionalLight((0, 0, 1.0), 1.0)], ds.AmbientLight(1.0))
        renderer = ds.prepare(scene)
        assert bool(np.asarray(renderer.gbuffer.hit).all())
        assert float(np.abs(np.asarray(renderer(scene.params))).max()) == 0.0


class TestErrors:
    def test_bad_arguments(self):
        scene = sphere_scene(8, 8)
        with pytest.raises(ValueError, match="shading"):
            ds.render(scene, shading="toon")
        with pytest.raises(ValueError, match="method"):
            ds.render(scene, method="pathtrace")
        with pytest.raises(ValueError, match="depth must be an integer"):  # checked, mirrors in the scene or not
            ds.render(scene, method="raytrace", depth=-1)
        with pytest.raises(TypeError, match="unexpected options"):
            ds.render(scene, method="raytrace", count=4)
        with pytest.raises(ValueError, match="supersample"):
            ds.render(scene, supersample=0)
        with pytest.raises(TypeError, match="Scene"):
            ds.render("sphere")

    def test_scene_validation(self):
        cam = ds.Camera.look_at((0, 0, 3.0), (0, 0, 0))
        shape = ds.Shape(geometry.rectangle(), ds.lambertian(0.5))
        with pytest.raises(TypeError, match="AmbientLight"):
            ds.Scene(cam, [shape], [ds.AmbientLight(0.1)])
        with pytest.raises(ValueError, match="at least one shape"):
            ds.Scene(cam, [])
        with pytest.raises(ValueError, match="unique"):
            ds.Scene(cam, [ds.Shape(geometry.rectangle(), ds.lambertian(0.5), name="a")] * 2)

    def test_builtin_names(self):
        for name in ds.scenes.NAMES:
            assert isinstance(ds.scenes.builtin(name, width=8, height=8), ds.Scene)
        with pytest.raises(ValueError, match="available"):
            ds.scenes.builtin("teapot")
        with pytest.raises(ValueError, match="unknown level"):
            ds.scenes.builtin("floor", level=2)


@pytest.mark.parametrize("shading", ["flat", "gouraud", "phong"])
def test_at_pixels_shades_exactly_those_pixels_of_the_full_image(shading):
    """``Renderer.at_pixels``: the chosen pixels of the full image, in the order asked, with shadows and 2 x 2 samples.

    Reference: the full renderer's image (itself checked against closed forms and
    Mitsuba above), gathered at the same pixels. A restriction of a restriction
    (Phong, as a fit's scan makes) indexes its pixels; indices outside the image,
    none at all, or not integers are refused.
    """
    scene = ds.scenes.builtin("three_lights", width=24, height=20)
    assert "shadows" in scene.effects
    full = ds.prepare(scene, shading=shading, supersample=2)
    image = np.asarray(full(scene.params)).reshape(-1, 3)
    idx = np.random.default_rng(0).permutation(24 * 20)[:97]
    part = full.at_pixels(idx)
    got = np.asarray(part(scene.params))
    assert got.shape == (97, 3) and np.any(got > 0)
    np.testing.assert_allclose(got, image[idx], rtol=1e-12, atol=1e-15)
    if shading == "phong":  # what a fit's scan does: the per-sample visibility is gathered twice
        again = part.at_pixels([5, 0, 96])
        np.testing.assert_allclose(np.asarray(again(scene.params)), image[idx[[5, 0, 96]]], rtol=1e-12, atol=1e-15)
    for bad in ([24 * 20], [], [-1], [0.5]):
        with pytest.raises(ValueError, match="pixel indices"):
            full.at_pixels(np.asarray(bad))
