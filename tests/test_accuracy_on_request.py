"""``render(scene, rtol=...)``: the settings it picks reach the error asked for, and it says what it did.

References: a converged render (supersample 16; for the area light,
supersample 8 and 256 light samples) of the same scene, for the true relative RMSE over covered pixels;
the closed form of a plane that fills the film under a directional light
(``k_d I cos(theta)``, the same at every pixel).
"""

from __future__ import annotations

import dataclasses
import importlib
import warnings

import numpy as np
import pytest

import diffshade as ds
from diffshade.render._accuracy import AREA_SAMPLES, EDGE_SUPERSAMPLE, SUPERSAMPLES, edge_pixels, relative_rmse
from diffshade.scene.mesh import rectangle, rotate, scale, translate


def _floor_under(light, width=24, fov=40.0):
    floor = rectangle(translate((0.0, -1.0, 0.0)) @ rotate((1.0, 0.0, 0.0), -90.0) @ scale(4.0))
    camera = ds.Camera.look_at((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0), fov=fov, width=width, height=width)
    return ds.Scene(camera, [ds.Shape(floor, ds.lambertian(0.5), name="floor")], [light])


def test_nothing_to_refine_costs_one_render():
    """A plane filling the film under a directional light: one render, no pilot, and the closed form."""
    scene = _floor_under(ds.DirectionalLight(direction=(0.0, -1.0, -1.0), intensity=2.0))
    image, info = ds.render(scene, rtol=1e-3, return_info=True)
    assert info.renders == 1 and info.supersample == 1 and info.met and info.steps == ()
    np.testing.assert_allclose(image, 0.5 * 2.0 * np.cos(np.pi / 4), rtol=1e-6)  # k_d I cos 45 deg
    assert info.error_estimate == 0.0


def test_the_error_reached_is_the_error_asked_for():
    """A ball and its hard shadow on a floor: the true error against the converged render is within rtol, and so is the estimate.

    The choice is also no dearer than it needs be: the next coarser supersampling
    misses rtol (or the choice is already the coarsest).
    """
    scene = ds.scenes.builtin("three_lights", width=24, height=24)
    converged = np.asarray(ds.render(scene, supersample=16))
    for rtol in (0.02,):
        image, info = ds.render(scene, rtol=rtol, return_info=True)
        true = relative_rmse(image, converged)
        assert info.met and info.error_estimate <= rtol
        assert true <= rtol, (rtol, true, info)
        k = SUPERSAMPLES.index(info.supersample)
        if k > 0:
            coarser = relative_rmse(ds.render(scene, supersample=SUPERSAMPLES[k - 1]), converged)
            assert coarser > 0.5 * rtol, (rtol, coarser, info)  # within 2x of what the coarser level gets


def test_area_light_samples_are_chosen_too():
    """An area light's penumbra: the light samples are a knob, and the true error is within rtol."""
    v = np.array([[-0.3, 1.5, -0.3], [0.3, 1.5, -0.3], [0.3, 1.5, 0.3], [-0.3, 1.5, 0.3]])
    ball = ds.Shape(ds.geometry.icosphere((0.0, -0.6, 0.0), 0.4, level=3), ds.lambertian(0.7), name="ball")
    scene = _floor_under(ds.AreaLight(v, 20.0), width=12, fov=60.0)
    scene = ds.Scene(scene.camera, [scene.shapes[0], ball], scene.lights)
    assert "shadows" in scene.effects and "area" in scene.effects
    # converged: finer in both knobs than what rtol = 5% reaches (supersample 2 and 16 samples, measured)
    converged = np.asarray(ds.render(scene.with_light(0, ds.AreaLight(v, 20.0, samples=256)), supersample=4))
    image, info = ds.render(scene, rtol=0.05, return_info=True)
    assert info.area_samples in AREA_SAMPLES and info.met
    assert info.supersample <= 2 and info.area_samples <= 64, info
    assert relative_rmse(image, converged) <= 0.05, info


def test_a_tolerance_out_of_reach_warns_with_the_best_estimate():
    scene = ds.scenes.builtin("sphere", width=16, height=16)
    with pytest.warns(ds.RtolNotReachedWarning, match=r"rtol=1e-06 is not reached .* best estimate is a relative RMSE of"):
        image, info = ds.render(scene, rtol=1e-6, return_info=True)
    assert not info.met and info.supersample == SUPERSAMPLES[-1] and info.error_estimate > 1e-6
    assert np.all(np.isfinite(image))


def test_a_gaussian_film_and_a_one_pixel_film():
    scene = ds.scenes.builtin("sphere", width=16, height=16)
    camera = ds.Camera.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov=10.0, width=1, height=1,
                               rfilter="gaussian")
    one = ds.Scene(camera, scene.shapes, scene.lights, ambient=scene.ambient)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        image, info = ds.render(one, rtol=0.01, return_info=True)
    assert image.shape == (1, 1, 3) and np.all(np.isfinite(np.asarray(image))) and info.met
    np.testing.assert_allclose(image, ds.render(one, supersample=info.supersample), rtol=1e-12)


@pytest.mark.parametrize("rtol", [0.0, -0.01, float("nan"), "1%"])
def test_bad_rtol_is_an_error(rtol):
    with pytest.raises(ValueError, match="render: rtol must be a finite number > 0"):
        ds.render(ds.scenes.builtin("sphere", width=8, height=8), rtol=rtol)


def test_rtol_and_explicit_settings_do_not_mix():
    scene = ds.scenes.builtin("sphere", width=8, height=8)
    with pytest.raises(TypeError, match="return_info=True reports the settings rtol= chose"):
        ds.render(scene, return_info=True)
    with pytest.raises(TypeError, match="rtol= chooses supersample itself"):
        ds.render(scene, rtol=0.01, supersample=2)
    # a scene with no mirror and no glass: the ray tracer's rtol render is the rasterizer's (its depth: tests/test_raytrace_rtol.py)
    np.testing.assert_array_equal(ds.render(scene, rtol=0.05, method="raytrace"), ds.render(scene, rtol=0.05))


def _midpoint_coverage_errors(normals, offsets, s):
    """Errors of the ``s x s`` midpoint grid's estimate of the area below each line ``n . (x - 1/2) < c`` in the unit pixel.

    The exact area is by a 128 x 128 grid: its own RMS error is 1/30 of the 4 x 4 grid's, negligible in quadrature.
    """
    def covered(k):
        x = (np.arange(k) + 0.5) / k
        X, Y = (a.ravel() - 0.5 for a in np.meshgrid(x, x))
        return np.mean(normals[:, :1] * X + normals[:, 1:] * Y < offsets[:, None], axis=1)

    return covered(s) - covered(128)


@pytest.mark.parametrize("orientation", ["axis", "any"])
def test_the_difference_between_two_levels_is_the_modelled_multiple_of_the_error(orientation):
    """``_difference_over_error``'s two regimes, by Monte Carlo over straight edges through a pixel.

    Along a grid axis the error of an ``s x s`` midpoint grid halves per step and ``d_k = sqrt(3/2) e_k``;
    at uniformly random orientations it falls 2.84x and ``d_k = 1.08 e_k`` (the constants of ``_accuracy``).
    """
    acc = importlib.import_module("diffshade.render._accuracy")
    rng = np.random.default_rng(3)
    n = 4000
    angle = rng.uniform(0.0, 2.0 * np.pi, n) if orientation == "any" else rng.integers(0, 4, n) * (np.pi / 2)
    normals = np.stack([np.cos(angle), np.sin(angle)], axis=1)
    offsets = rng.uniform(-0.5, 0.5, n)
    coarse, fine = (_midpoint_coverage_errors(normals, offsets, s) for s in (2, 4))
    e, e_fine, d = (float(np.sqrt(np.mean(x * x))) for x in (coarse, fine, coarse - fine))
    ratio, difference = ((acc._AXIS_RATIO, acc._AXIS_DIFFERENCE) if orientation == "axis"
                         else (acc._ANY_RATIO, acc._ANY_DIFFERENCE))
    assert e / e_fine == pytest.approx(ratio, rel=0.05)
    assert d / e == pytest.approx(difference, rel=0.03)
    assert acc._difference_over_error(ratio) == pytest.approx(difference, rel=1e-12)
    assert acc._difference_over_error(None) == pytest.approx(np.sqrt(1.25), rel=1e-12)


# --------------------------------------------------------------------------- the default render: edges refined


def _with_film(scene, rfilter):
    return dataclasses.replace(scene, camera=dataclasses.replace(scene.camera, rfilter=ds.scene.as_rfilter(rfilter, "test")))


@pytest.mark.parametrize("rfilter", ["box", "tent"])
def test_the_default_render_refines_its_edge_pixels_only(rfilter):
    """One sample per pixel where the image is smooth, the 4 x 4 render (of the whole film) at its edges.

    The silhouette of a sphere against the black background and its highlight are the edges.
    Against the converged render (supersample 16) the default is as close as
    supersample 4, and at most half as far as one sample per pixel.
    """
    scene = _with_film(ds.scenes.builtin("sphere", width=48, height=48), rfilter)
    one, four = (np.asarray(ds.render(scene, supersample=s)) for s in (1, EDGE_SUPERSAMPLE))
    default = np.asarray(ds.render(scene))
    refined = np.any(default != one, axis=-1)
    assert 0 < refined.sum() < 0.5 * refined.size
    np.testing.assert_allclose(default[refined], four[refined], rtol=1e-6, atol=1e-9)
    converged = np.asarray(ds.render(scene, supersample=16))
    e_default, e_four, e_one = (relative_rmse(x, converged) for x in (default, four, one))
    assert e_default < 1.05 * e_four and e_default < 0.5 * e_one, (e_default, e_four, e_one)


def test_a_smooth_image_costs_the_default_render_one_pass(monkeypatch):
    """A plane filling the film under a directional light has no edge: one prepare, and the closed form."""
    R = importlib.import_module("diffshade.render._render")  # (ds.render is the function, not the package)
    calls = []
    prepare = R.prepare
    monkeypatch.setattr(R, "prepare", lambda *a, **k: calls.append(k) or prepare(*a, **k))
    scene = _floor_under(ds.DirectionalLight(direction=(0.0, -1.0, -1.0), intensity=2.0))
    np.testing.assert_allclose(ds.render(scene), 0.5 * 2.0 * np.cos(np.pi / 4), rtol=1e-6)  # k_d I cos 45 deg
    assert [k["supersample"] for k in calls] == [1]


def test_edge_pixels_finds_steps_not_gradients():
    """A linear ramp has no second difference; a step is found on both of its sides, and ``reach`` grows the set."""
    ramp = np.broadcast_to(np.linspace(1.0, 2.0, 16)[None, :, None], (8, 16, 3))
    assert edge_pixels(ramp).size == 0
    step = ramp.copy()
    step[:, 8:] += 1.0
    cols = np.unique(np.divmod(edge_pixels(step), 16)[1])
    assert cols.tolist() == [7, 8]
    cols = np.unique(np.divmod(edge_pixels(step, reach=2), 16)[1])
    assert cols.tolist() == [5, 6, 7, 8, 9, 10]


@pytest.mark.parametrize("rfilter, backend", [("box", "jax"), ("gaussian", "jax"), ("gaussian", "mitsuba")])
def test_prepare_of_some_pixels_is_the_whole_renderer_at_those_pixels(rfilter, backend):
    """``prepare(pixels=)`` casts (Mitsuba) and traces shadow rays from those pixels' samples only, and renders
    what ``at_pixels`` does: its G-buffer is the whole film's at those samples, to the bit."""
    scene = _with_film(ds.scenes.builtin("three_lights", width=16, height=16), rfilter)
    assert "shadows" in scene.effects
    idx = np.array([5, 77, 130, 131, 255, 40])
    some = ds.prepare(scene, supersample=2, pixels=idx, backend=backend)
    whole = ds.prepare(scene, supersample=2, backend=backend)
    assert some.gbuffer.face_id.size < whole.gbuffer.face_id.size
    picked = whole.at_pixels(idx).gbuffer
    for field in ("face_id", "barycentric", "depth", "position", "shading_normal", "view_dir", "hit", "front"):
        np.testing.assert_array_equal(getattr(some.gbuffer, field), getattr(picked, field), err_msg=field)
    np.testing.assert_allclose(some(scene.params), whole.at_pixels(idx)(scene.params), rtol=1e-12)
    np.testing.assert_allclose(some(scene.params), np.asarray(whole(scene.params)).reshape(-1, 3)[idx], rtol=1e-6, atol=1e-12)


def test_an_image_mostly_edges_is_rendered_4x4_whole():
    """Above half of the pixels refined, the default is the whole film at 4 x 4 (one film, no gather of pixels)."""
    scene = ds.scenes.builtin("three_lights", width=12, height=12)
    one = np.asarray(ds.render(scene, supersample=1))
    assert edge_pixels(one).size > 0.5 * 12 * 12
    np.testing.assert_array_equal(np.asarray(ds.render(scene)), np.asarray(ds.render(scene, supersample=EDGE_SUPERSAMPLE)))


def _floor_with_highlight(ks, n, width=24):
    """A Phong floor filling the film under a point light near it: an edge-free image but for its highlight."""
    floor = rectangle(translate((0.0, -1.0, 0.0)) @ rotate((1.0, 0.0, 0.0), -90.0) @ scale(4.0))
    camera = ds.Camera.look_at((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0), fov=40.0, width=width, height=width)
    material = ds.Phong(ka=0.0, kd=0.4, ks=ks, n=n)
    return ds.Scene(camera, [ds.Shape(floor, material, name="floor")], [ds.PointLight(position=(0.1, 0.2, 0.05), intensity=1.0)])


def test_fit_render_rtol_chooses_again_at_the_optimum():
    """fit(render_rtol=): a dull start needs no supersampling, the sharp highlight it fits to does; the fit is redone finer.

    Reference: the true values behind a converged target (supersample 16). At
    supersample 1 the highlight's pixel integral biases ks and n (measured: ks
    0.54 for 0.6); the settings ``render(rtol=)`` picks at the optimum take the
    bias down to a third.
    """
    truth, start = _floor_with_highlight(0.6, 200.0), _floor_with_highlight(0.05, 10.0)
    target = np.asarray(ds.render(truth, supersample=16))
    rtol = 0.002
    assert ds.render(start, rtol=rtol, return_info=True)[1].supersample == 1  # the start calls for no supersampling
    at_truth = ds.render(truth, rtol=rtol, return_info=True)[1].supersample
    assert at_truth > 1
    names = ["kd", "ks", "n"]
    plain = ds.fit(start, target, names, grey=("ks",))
    chosen = ds.fit(start, target, names, grey=("ks",), render_rtol=rtol)
    (info,) = chosen.render_info
    assert info.supersample == at_truth == chosen.renderers[0].film.supersample and info.met
    assert "render_rtol" in chosen.seconds
    assert abs(plain.params["ks"] - 0.6) > 0.04  # the bias the knob is there for
    assert abs(chosen.params["ks"] - 0.6) < 0.02 and abs(chosen.params["n"] - 200.0) < 8.0, chosen.params


def test_fit_render_rtol_and_explicit_settings_do_not_mix():
    scene = _floor_with_highlight(0.3, 20.0, width=8)
    target = np.asarray(ds.render(scene, supersample=1))
    with pytest.raises(TypeError, match="render_rtol= chooses supersample"):
        ds.fit(scene, target, ["kd"], render_rtol=0.01, supersample=2)
    with pytest.raises(TypeError, match="method_options 'count'"):
        ds.fit(scene, target, ["kd"], method="radiosity", render_rtol=0.01, method_options={"count": 100})
    with pytest.raises(ValueError, match="render_rtol"):
        ds.fit(scene, target, ["kd"], render_rtol=-0.1)


def test_a_renderer_named_another_sample_count_says_so():
    """An area light's samples are where its shadow rays went: params with another count are a named error."""
    v = np.array([[-0.3, 1.5, -0.3], [0.3, 1.5, -0.3], [0.3, 1.5, 0.3], [-0.3, 1.5, 0.3]])
    ball = ds.Shape(ds.geometry.icosphere((0.0, -0.6, 0.0), 0.4, level=1), ds.lambertian(0.7), name="ball")
    scene = _floor_under(ds.AreaLight(v, 20.0), width=8)
    scene = ds.Scene(scene.camera, [scene.shapes[0], ball], scene.lights)
    renderer = ds.prepare(scene)
    with pytest.raises(ValueError, match="light 0 has 64 samples, but its shadows were traced at prepare for 16"):
        renderer(scene.with_area_samples(64).params)
    finer = scene.with_area_samples(64)
    np.testing.assert_allclose(ds.prepare(finer)(finer.params), ds.render(finer, supersample=1), rtol=1e-6)
