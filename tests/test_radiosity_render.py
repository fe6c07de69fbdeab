"""Radiosity as a renderer: the furnace in an image, Mitsuba's Cornell box, gradients, fits.

References: the furnace's closed form ``L = L_e / (1 - rho)``; Mitsuba's path
tracer (``path``, unlimited depth, box filter) on the same scene; float64
central differences; the reflectances a target was rendered with.
"""

from __future__ import annotations

import dataclasses
import importlib

import equinox as eqx
import jax
import jax.numpy as jnp
import mitsuba as mi
import numpy as np
import pytest

import diffshade as ds
from diffshade import radiosity as rad
from diffshade.render import Film
from diffshade.scene.mesh import box, scale
from helpers import fits_script, write_cbox_xml

WALLS = ("floor", "ceiling", "back", "green-wall", "red-wall")


def _furnace(rho=0.5, le=2.0, width=24):
    """A closed 2 x 2 x 2 box seen from inside, every face emitting L_e and reflecting rho."""
    outside = box(scale(1.0))
    inside = ds.geometry.Mesh(outside.vertices, np.asarray(outside.faces)[:, ::-1])  # normals inward
    camera = ds.Camera.look_at((0.0, 0.0, 0.5), (0.0, 0.0, -1.0), (0.0, 1.0, 0.0), fov=90.0, width=width, height=width)
    light = ds.AreaLight(np.array([[-1.0, -1.0, 1.0], [1.0, -1.0, 1.0], [1.0, 1.0, 1.0], [-1.0, 1.0, 1.0]]), le, shape="room")
    return ds.Scene(camera, [ds.Shape(inside, ds.lambertian(rho), name="room")], [light])


@pytest.mark.parametrize("shading", ["flat", "gouraud", "gather"])
@pytest.mark.parametrize("rho", [0.5, 0.9])
def test_furnace_image(shading, rho):
    """Every pixel shows L_e / (1 - rho): the form factors' row sums (1 to ~1e-5) over 1 - rho.

    With the gather, every sample's own form factors to the patches sum to 1 as
    well, on the room's edges and corners too (where a point lies in the plane
    of the wall it meets: ``_gather_points`` moves it into its own patch).
    """
    scene = _furnace(rho)
    image = np.asarray(ds.render(scene, method="radiosity", shading=shading, count=300))
    expected = 2.0 / (1.0 - rho)
    # closure error 1e-5 amplified by 1 / (1 - rho) <= 10: 1e-4 relative; 1e-3 leaves margin
    np.testing.assert_allclose(image, expected, rtol=1e-3)


@pytest.fixture(scope="module")
def cornell():
    mi.set_variant("llvm_ad_rgb")
    d = mi.cornell_box()
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = 32
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    d["integrator"] = {"type": "path", "max_depth": -1}
    scene = ds.load(d)
    refs = [np.asarray(mi.render(mi.load_dict(d), spp=1024, seed=s), dtype=np.float64) for s in (0, 1)]
    return scene, refs


@pytest.fixture(scope="module")
def cornell_500(cornell):
    """The Cornell box's radiosity renderer at 500 patches: its form factors serve three tests."""
    return rad.prepare(cornell[0], count=500)


def _wall_errors(scene, image, refs):
    mask = ds.metrics.scene_interior_mask(scene)
    material = np.asarray(ds.prepare(scene).gbuffer.material_id)
    names = [s.name for s in scene.shapes]
    ref = 0.5 * (refs[0] + refs[1])
    errors, noise = {}, {}
    for w in WALLS:
        m = mask & (material == names.index(w))
        a, b = image[m].mean(axis=0), ref[m].mean(axis=0)
        errors[w] = float(np.max(np.abs(a - b) / b))
        noise[w] = float(np.max(np.abs(refs[0][m].mean(0) - refs[1][m].mean(0)) / (2 * b)))
    return errors, noise


@pytest.fixture(scope="module")
def cornell_script(tmp_path_factory):
    """fits/fit_cornell_walls.py run once (``--quick``: 32 x 32, 512 spp; radiosity's defaults).

    Its output holds the ``FitResult``, whose renderer (radiosity's defaults:
    1000 patches, hemicube form factors, the final gather) also serves the
    forward checks against Mitsuba: its form factors and gather do not depend
    on the reflectances it was made with.
    """
    return fits_script("fit_cornell_walls").main(["--quick", "--out", str(tmp_path_factory.mktemp("fit_cornell_walls"))])


@pytest.fixture(scope="module")
def cornell_default(cornell_script):
    """The Cornell box's radiosity renderer at the defaults (1000 patches, hemicubes, the final gather)."""
    renderer = cornell_script["result"].renderers[0]
    assert isinstance(renderer, rad.RadiosityRenderer) and renderer.gather is not None
    assert abs(renderer.count - rad.DEFAULT_COUNT) < 0.1 * rad.DEFAULT_COUNT
    return renderer


def test_cornell_box_patches_match_mitsuba_and_converge(cornell, cornell_500, cornell_default):
    """The patches' own flat display: each wall's mean within 3% of Mitsuba's path tracer at 1000 patches, and closer than at 500.

    One radiosity per patch, no gather: the discretisation error falls with the
    patch size (measured, 32^2, hemicubes: worst wall 6.2% at 500 patches, 1.2%
    at 1000; the reference's noise 0.6%).
    """
    scene, refs = cornell
    e = {}
    for name, r in (("500", cornell_500), ("1000", cornell_default)):
        flat = dataclasses.replace(r, interpolate=False)
        e[name], noise = _wall_errors(scene, np.asarray(flat.display(r.radiosities(scene.params)[0])), refs)
    assert max(noise.values()) < 1e-2  # the reference's own noise (measured <= 0.6%, the dim ceiling) is below the bound
    for w in WALLS:
        assert e["1000"][w] < 0.03, (w, e["1000"][w])
    assert max(e["1000"].values()) < 0.5 * max(e["500"].values()), e


def test_a_cbox_xml_cornell_box_meets_the_radiosity_targets_at_the_defaults(tmp_path):
    """mitsuba-tutorials' cbox.xml layout (OBJ quads, an OBJ luminaire, a tent film), ``ds.render(ds.load(xml), method="radiosity")``.

    Issue 11's targets against Mitsuba's path tracer on the same file: every
    wall's mean within 1% and the image's relative RMSE (interior pixels)
    under 3%, at radiosity's defaults (1000 patches, hemicubes, the final
    gather, the file's tent film). Measured (64^2, 2 x 1024 spp): worst wall
    0.76% (the green wall), RMSE 1.65% of which the reference's noise is 1.30%;
    each wall's mean is known to 0.22% (the two seeds' difference). The time
    (under 10 s) is benchmarks/radiosity.py's.
    """
    mi.set_variant("llvm_ad_rgb")
    path = write_cbox_xml(tmp_path, size=64, integrator=True)
    mi_scene = mi.load_file(str(path))
    refs = [np.asarray(mi.render(mi_scene, spp=1024, seed=s), dtype=np.float64)[..., :3] for s in (0, 1)]
    with pytest.warns(Warning, match=r"no shape, emitter or sensor uses: bsdf type 'dielectric' \(id 'glass'"):
        scene = ds.load(path)
    assert scene.camera.rfilter == ds.ReconstructionFilter("tent") and scene.camera.width == 64
    image = np.asarray(ds.render(scene, method="radiosity"))
    errors, noise = _wall_errors(scene, image, refs)
    assert max(noise.values()) < 4e-3, noise  # the means' noise, well below the 1% bound
    assert max(errors.values()) < 0.01, errors
    mask = ds.metrics.scene_interior_mask(scene)
    assert ds.metrics.image_errors(image, refs[0], mask, reference2=refs[1]).rel_rmse < 0.03


def test_final_gather_matches_mitsuba_far_better_than_the_patches(cornell, cornell_default):
    """At the defaults, the final gather against Mitsuba's path tracer: walls within 2%, relative RMSE under 3%.

    Measured (32^2, 1000 patches, hemicubes): worst wall 1.2% and RMSE 2.1%
    with the gather, against 3.5% on the walls for the same solve shown
    Gouraud-style. At 32^2 and 1024 spp a wall's mean is known to 0.6% only
    (asserted in the test above) and a pixel's to ~2%: the issue's 1% is
    checked at 64^2 (the cbox.xml test above).
    """
    scene, refs = cornell
    B, _ = cornell_default.radiosities(scene.params)
    gathered = np.asarray(cornell_default(scene.params))
    gouraud = np.asarray(cornell_default.display(B))
    e_gather, _ = _wall_errors(scene, gathered, refs)
    e_gouraud, _ = _wall_errors(scene, gouraud, refs)
    mask = ds.metrics.scene_interior_mask(scene)
    rmse = {name: ds.metrics.image_errors(img, refs[0], mask, reference2=refs[1]).rel_rmse
            for name, img in (("gather", gathered), ("gouraud", gouraud))}
    assert max(e_gather.values()) < 0.02, e_gather
    assert max(e_gather.values()) < 0.5 * max(e_gouraud.values()), (e_gather, e_gouraud)
    assert rmse["gather"] < 0.03 and rmse["gather"] < 0.5 * rmse["gouraud"], rmse


def test_final_gather_is_finite_and_continuous_at_a_concave_corner_and_a_patch_border():
    """Points approaching the line where two walls of a closed room meet, and points either side of a patch border.

    Reference: closure. In a closed room the form factors from any point to all
    patches sum to 1 (the hemisphere), however near the point is to the other
    wall; a point 1e-4 from that wall once lost the wall's whole edge term
    (``angle_over_sin`` dropped angles within 1e-3 of pi), and one on the line
    lost the wall itself. Across a patch border the factors are the same on
    either side to the step.
    """
    room = _furnace()
    patches = rad.make_patches(room, count=300)
    n = np.array([[1.0, 0.0, 0.0]])  # the wall x = -1, which meets the wall y = 1 at a concave edge
    for h in (1e-1, 1e-3, 1e-4, 1e-5):  # nearer than PLANE_TOL, the renderer first moves the point (test_furnace_image)
        G, _ = rad.gather_factors(np.array([[-1.0, 1.0 - h, 0.3]]), n, patches)
        assert np.all(np.isfinite(G)) and abs(G.sum() - 1.0) < 1e-6, (h, G.sum())
    # on a patch border of the wall x = -1 (a grid line of its patches) and 1e-9 either side
    corners = patches.corners[np.abs(patches.normals[:, 0] - 1.0) < 1e-9]
    y_border = float(np.unique(np.round(corners[..., 1], 12))[1])
    rows = [rad.gather_factors(np.array([[-1.0, y_border + d, 0.1]]), n, patches)[0] for d in (-1e-9, 0.0, 1e-9)]
    for r in rows[::2]:
        np.testing.assert_allclose(r, rows[1], atol=1e-7)
    assert abs(rows[1].sum() - 1.0) < 1e-6


def test_rtol_chooses_the_patch_count_and_meets_it_against_the_path_tracer():
    """``render(method="radiosity", rtol=)``: patch count and gather supersampling from pilots, within rtol of Mitsuba.

    The lower half of the Cornell box (the luminaire out of view: seen directly, its edge pixels, 70x
    brighter than the walls, would be most of the relative RMSE over covered pixels, the error rtol
    bounds). The reference is a 1024-spp path-traced image, its noise (from a second one) shown to be
    below half the bound.
    """
    mi.set_variant("llvm_ad_rgb")
    d = mi.cornell_box()
    d["sensor"]["film"].update(width=16, height=16, rfilter={"type": "box"})
    d["sensor"]["fov"] = 30.0
    d["sensor"]["to_world"] = mi.ScalarTransform4f().look_at(origin=[0, -0.2, 3.9], target=[0, -0.5, 0], up=[0, 1, 0])
    d["integrator"] = {"type": "path", "max_depth": -1}
    scene = ds.load(d)
    refs = [np.asarray(mi.render(mi.load_dict(d), spp=1024, seed=s), dtype=np.float64) for s in (0, 1)]
    rtol = 0.1
    renderer, image, info = ds.radiosity.prepare_to_rtol(scene, rtol)  # what render(method="radiosity", rtol=) shows
    np.testing.assert_allclose(renderer(scene.params), image, rtol=1e-6)  # the renderer chosen is the image's
    assert info.met and info.area_samples is None and info.error_count > 0.0, info
    assert info.count in (250, 1000) and info.steps[0][1] == 250 and info.renders >= 3, info
    acc = importlib.import_module("diffshade.render._accuracy")
    assert acc.relative_rmse(refs[1], refs[0]) < rtol / 2  # the reference resolves the bound
    assert acc.relative_rmse(image, refs[0]) < rtol, info
    with pytest.raises(TypeError, match="rtol= chooses radiosity's patch count itself"):
        ds.render(scene, method="radiosity", rtol=rtol, count=100)
    with pytest.raises(TypeError, match="prepare: rtol= chooses radiosity's patch count itself; pass rtol= or supersample="):
        ds.radiosity.prepare(scene, rtol=rtol, supersample=2)


def test_rtol_beyond_the_finest_patch_count_warns_with_its_estimate(cornell):
    """Asked for more than the finest count gives: a warning naming the estimate, never a silent pass."""
    acc = importlib.import_module("diffshade.render._accuracy")
    scene, _ = cornell
    at = lambda sc, s, count: ds.render(sc, method="radiosity", shading="flat", supersample=s, count=count)  # noqa: E731
    with pytest.warns(ds.RtolNotReachedWarning, match=r"rtol=0.0001 is not reached within supersample 1 and 120 patches"):
        _, info = acc.render_to_rtol(scene, 1e-4, at, max_supersample=1, counts=(30, 120))
    assert not info.met and info.count == 120 and info.error_estimate > 1e-4


def test_image_gradient_matches_finite_differences(cornell, cornell_500):
    scene, _ = cornell
    renderer = cornell_500
    k = [s.name for s in scene.shapes].index("red-wall")
    weights = jnp.asarray(np.random.default_rng(0).uniform(0.0, 1.0, (32, 32, 3)))

    def loss(kd):
        params = eqx.tree_at(lambda p: p.materials[k].kd, scene.params, kd)
        return jnp.sum(renderer(params) * weights)

    kd0 = jnp.asarray(scene.shapes[k].material.kd, dtype=jnp.float64)
    g = np.asarray(jax.grad(loss)(kd0))
    h = 1e-6
    fd = np.array([(float(loss(kd0 + h * e)) - float(loss(kd0 - h * e))) / (2 * h) for e in np.eye(3)])
    # central differences of a float64 linear solve: O(h^2) truncation and ~1e-10 rounding
    np.testing.assert_allclose(g, fd, rtol=1e-6)
    J = np.asarray(jax.jacfwd(loss)(kd0))  # forward mode, what a fit uses
    np.testing.assert_allclose(J, fd, rtol=1e-6)


def test_fit_recovers_wall_reflectances_from_its_own_render(cornell, cornell_500):
    scene, _ = cornell
    target = np.asarray(cornell_500(scene.params))
    start = scene
    for w in WALLS:
        start = start.with_material(w, ds.lambertian(0.5))
    r = ds.fit(start, target, [f"{w}.kd" for w in WALLS], method="radiosity", method_options={"count": 500})
    names = [s.name for s in scene.shapes]
    for w in WALLS:
        truth = np.asarray(scene.shapes[names.index(w)].material.kd, dtype=np.float64)
        # noise-free and the same renderer: exact up to LM's tolerance
        np.testing.assert_allclose(r.params[f"{w}.kd"], truth, rtol=1e-6)


def test_fit_cornell_walls_script_within_two_percent(cornell_script):
    """fits/fit_cornell_walls.py: the 15 reflectances from Mitsuba's path-traced image within 2%."""
    out = cornell_script
    assert out["converged"]
    assert out["largest_error"] < 0.02, out["errors"]


def test_renderers_of_one_structure_share_a_treedef():
    # A fit's compile cache keys on the renderer's treedef: measurement data (the
    # geometry stage's seconds) must not be in it, or no two renderers would match.
    a, timings_a = rad.prepare_with_timings(_furnace(0.5), count=50, form_factors="contour", samples=1)
    b, timings_b = rad.prepare_with_timings(_furnace(0.9, le=3.0), count=50, form_factors="contour", samples=1)
    assert isinstance(timings_a, rad.RadiosityTimings) and not hasattr(a, "timings")
    assert all(t >= 0.0 for t in (*timings_a, *timings_b)) and timings_a.form_factors > 0.0
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    np.testing.assert_array_equal(np.asarray(a.F), np.asarray(b.F))  # same geometry, same form factors
    # the solver is structure: another solver is another program
    c = rad.prepare(_furnace(0.5), count=50, form_factors="contour", samples=1, solver=rad.CG(tol=1e-10))
    assert jax.tree_util.tree_structure(c) != jax.tree_util.tree_structure(a)
    assert c.solver == rad.as_solver("cg", tol=1e-10)
    params = _furnace(0.5).params
    np.testing.assert_allclose(np.asarray(c(params)), np.asarray(a(params)), rtol=1e-8)


def test_form_factor_and_solver_objects_and_their_shorthands():
    scene = _furnace(0.5)
    by_name = rad.prepare(scene, count=50, form_factors="hemicube", solver="jacobi", tol=1e-10)
    by_object = rad.prepare(scene, count=50, form_factors=rad.Hemicube(32), solver=rad.Jacobi(tol=1e-10))
    by_default = rad.prepare(scene, count=50, solver="jacobi", tol=1e-10)  # the hemicube is the default
    for r in (by_object, by_default):
        np.testing.assert_array_equal(np.asarray(by_name.F), np.asarray(r.F))
    assert by_name.solver == by_object.solver
    with pytest.raises(ValueError, match=r"method 'hemicube' \(Hemicube\) has no option samples .*form_factors='contour'"):
        rad.prepare(scene, count=50, samples=4)
    # CG needs reciprocal form factors, which the hemicube's rows (one centroid each) are not
    with pytest.raises(ValueError, match=r"solver 'cg' needs reciprocal form factors.*form_factors='hemicube'"):
        rad.prepare(scene, count=50, solver="cg")
    assert rad.prepare(scene, count=50, form_factors="contour", samples=1, solver="cg").solver.name == "cg"
    with pytest.raises(ValueError, match=r"CG given with options \['tol'\]"):
        rad.prepare(scene, count=50, solver=rad.CG(), tol=1e-8)


def test_radiosity_bad_scenes():
    sphere = ds.scenes.builtin("sphere", width=8, height=8)
    with pytest.raises(ValueError, match="light 0 is a PointLight"):
        rad.prepare(sphere)
    furnace = _furnace()
    shiny = furnace.with_material("room", ds.Phong(kd=0.5, ks=0.2))
    with pytest.raises(ValueError, match="specular term"):
        rad.prepare(shiny)
    with pytest.raises(ValueError, match="radiosity shading is 'gather' .* 'gouraud' .* or 'flat' .* got 'phong'"):
        ds.render(furnace, method="radiosity", shading="phong")
    with pytest.raises(ValueError, match="reflectances \\(kd\\) and area-light intensities, not \\['room.n'\\]"):
        ds.fit(furnace, np.ones((24, 24, 3)), ["room.n"], method="radiosity")


def test_at_pixels_shows_exactly_those_pixels(cornell, cornell_500):
    """``RadiosityRenderer.at_pixels``: the same solve, shown on the chosen pixels alone (reference: the full image there)."""
    scene, _ = cornell
    image = np.asarray(cornell_500(scene.params)).reshape(-1, 3)
    idx = np.random.default_rng(1).permutation(image.shape[0])[:50]
    got = np.asarray(cornell_500.at_pixels(idx)(scene.params))
    assert got.shape == (50, 3) and np.any(got > 0)
    np.testing.assert_allclose(got, image[idx], rtol=1e-10, atol=1e-14)


def _with_rfilter(scene, rfilter, size=None):
    camera = scene.camera if size is None else scene.camera.with_film(*size)
    return dataclasses.replace(scene, camera=dataclasses.replace(camera, rfilter=rfilter))


def test_radiosity_displays_through_the_cameras_film():
    """A Gaussian film on the furnace: constant to the border, and the samples filtered as the raster film filters them."""
    furnace = _with_rfilter(_furnace(0.5, width=20), ds.ReconstructionFilter("gaussian"))
    image = np.asarray(ds.render(furnace, method="radiosity", supersample=2, count=54, dtype=np.float64))
    np.testing.assert_allclose(image, 2.0 / 0.5, rtol=1e-4)  # L_e / (1 - rho) to the border: normalised
    # the same samples, as the pixel centres of a 40 x 40 box film, filtered by hand
    renderer = ds.radiosity.prepare(furnace, supersample=2, count=54, dtype=np.float64)
    fine = ds.radiosity.prepare(_with_rfilter(furnace, ds.ReconstructionFilter("box"), (40, 40)), count=54, dtype=np.float64)
    whole = np.asarray(renderer(furnace.params))
    by_hand = np.asarray(Film.whole(ds.ReconstructionFilter("gaussian"), 2, 20, 20)(fine(furnace.params)))
    np.testing.assert_allclose(whole, by_hand, rtol=1e-12)
    idx = np.array([0, 19, 210, 399])
    np.testing.assert_allclose(np.asarray(renderer.at_pixels(idx)(furnace.params)), whole.reshape(-1, 3)[idx], rtol=1e-12)


def test_an_emitting_mesh_emits_from_its_patches():
    """A flat hexagon lamp (a ``MeshAreaLight``, six triangles) over a floor: the floor's radiosity is the direct light.

    The lamp is black, so nothing comes back: each floor point's radiance is
    ``rho / pi L_e`` times Lambert's formula over the hexagon, which the raster
    renderer evaluates exactly without shadows (the reference). Measured: the
    floor's mean 2.8e-3 low, relative RMSE 1.9e-2 (the patches' piecewise-constant radiosity).
    """
    ang = np.linspace(0.0, 2.0 * np.pi, 7)[:-1]
    vertices = np.vstack([[0.0, 1.0, 0.0], np.c_[0.5 * np.cos(ang), np.ones(6), 0.5 * np.sin(ang)]])
    lamp = ds.geometry.Mesh(vertices, np.array([(0, 1 + i, 1 + (i + 1) % 6) for i in range(6)]))  # facing down
    floor = ds.geometry.rectangle(ds.geometry.rotate((1, 0, 0), -90.0) @ ds.geometry.scale(2.0), resolution=8)
    light = ds.MeshAreaLight.from_mesh(lamp.vertices, lamp.faces, lamp.normals, intensity=3.0, samples=64, shape="lamp")
    cam = ds.Camera.look_at((0.0, 2.5, 3.0), (0.0, 0.0, 0.0), fov=45.0, width=32, height=32)
    scene = ds.Scene(cam, [ds.Shape(lamp, ds.Phong(kd=0.0, ka=0.0), name="lamp"), ds.Shape(floor, ds.lambertian(0.5), name="floor")], [light])
    exact = np.asarray(ds.prepare(scene, effects=scene.effects - {"shadows"})(scene.params), np.float64)
    renderer = rad.prepare(scene)  # the defaults: 1000 patches and the final gather
    B, _ = renderer.radiosities(scene.params)
    image = np.asarray(renderer.display(B), np.float64)  # the patches themselves, Gouraud-style
    floor_px = (exact.sum(-1) > 0) & (exact.sum(-1) < 8.9)  # not the lamp (L_e = 3 per channel), not the background
    assert floor_px.sum() > 500
    assert abs(image[floor_px].mean() / exact[floor_px].mean() - 1) < 1e-2
    assert np.sqrt(np.mean((image[floor_px] / exact[floor_px] - 1) ** 2)) < 4e-2
    # the final gather takes the direct light per pixel, and the black lamp returns none: the exact image
    gathered = np.asarray(renderer(scene.params), np.float64)
    np.testing.assert_allclose(gathered[floor_px], exact[floor_px], rtol=1e-5)
