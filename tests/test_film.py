"""The film's reconstruction filter (``render.Film``): closed forms, the fitted pixels, and Mitsuba's ``hdrfilm``.

References independent of the code under test:

- the cell means of a tent and of a Gaussian, integrated by hand (a tent's
  are piecewise-linear integrals, a Gaussian's ``erf`` differences);
- a step edge whose filtered value is that same closed form;
- the whole image, for ``at_pixels`` (a subset of the pixels must read the
  same values the whole film does);
- float64 finite differences, for the gradient through a wide filter;
- Mitsuba 3 rendering the same scene dict with that film.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.io.metrics import image_errors, scene_interior_mask
from diffshade.render import Film, axis_weights

KINDS = ("box", "tent", "gaussian")
#: The film averages the filter over a sample's cell at 256 points (midpoint rule): exact for a
#: tent (piecewise linear, kinks on the points' borders); a Gaussian's error is its curvature
#: and its cut-off kink at 4 stddev inside a cell, 2.3e-6 at most (measured; stddev 0.3 and 0.5, s 1 to 3).
ATOL = {"tent": 1e-12, "gaussian": 4e-6}


def _with_filter(scene, rfilter, size=None):
    camera = scene.camera if size is None else scene.camera.with_film(*size)
    return dataclasses.replace(scene, camera=dataclasses.replace(camera, rfilter=rfilter))


def _gaussian_integral(f, a, b):
    """``int_a^b w(x) dx`` of Mitsuba's windowed Gaussian ``w`` (``a, b`` inside its support)."""
    sd = f.stddev
    bias = math.exp(-(f.radius**2) / (2 * sd * sd))
    c = sd * math.sqrt(math.pi / 2)
    return c * (math.erf(b / (sd * math.sqrt(2))) - math.erf(a / (sd * math.sqrt(2)))) - bias * (b - a)


def _tent_integral(f, a, b):
    """``int_a^b max(0, 1 - |x| / r) dx``, by the antiderivative on each side of 0."""
    r = f.radius

    def F(x):  # antiderivative of the tent, odd, constant beyond the support
        x = max(-r, min(r, x))
        return x - math.copysign(x * x, x) / (2 * r)

    return F(b) - F(a)


def _integral(f, a, b):
    a, b = max(a, -f.radius), min(b, f.radius)
    if b <= a:
        return 0.0
    if f.kind == "box":
        return b - a
    return _tent_integral(f, a, b) if f.kind == "tent" else _gaussian_integral(f, a, b)


# --------------------------------------------------------------------------- the weights, closed form


@pytest.mark.parametrize("kind, size", [("tent", 1.5), ("tent", 1.0), ("gaussian", 0.5), ("gaussian", 0.3)])
@pytest.mark.parametrize("s", [1, 2, 3])
def test_axis_weights_are_the_filters_integral_over_each_sample_cell(kind, size, s):
    f = ds.ReconstructionFilter(kind, **({"radius": size} if kind == "tent" else {"stddev": size}))
    n = 7
    m, W = axis_weights(f, n, s)
    for i in range(n):
        expected = np.zeros(W.shape[1])
        for t in range(W.shape[1]):
            j = i * s - m + t  # sample index on the axis
            if 0 <= j < n * s:
                lo = j / s - (i + 0.5)  # the sample's cell, relative to the pixel centre
                expected[t] = _integral(f, lo, lo + 1.0 / s)
        # every tap of non-zero closed-form weight is there (none was trimmed), and only those
        assert W.shape[1] == s + 2 * m
        np.testing.assert_allclose(W[i], expected / expected.sum(), rtol=0, atol=ATOL[kind])


def test_the_pixel_box_reads_a_pixels_own_samples_alone():
    m, W = axis_weights(ds.ReconstructionFilter("box"), 4, 3)
    assert m == 0
    np.testing.assert_array_equal(W, np.full((4, 3), 1.0 / 3.0))


@pytest.mark.parametrize("kind", ["tent", "gaussian"])
def test_a_step_edge_on_sample_cell_borders_is_filtered_as_its_closed_form(kind):
    """A vertical step at a sample-cell border is exactly constant per cell: each pixel is the closed form."""
    f = ds.ReconstructionFilter(kind)
    H, W, s = 2, 9, 4
    x0 = 3.0 + 3.0 / s  # the edge, on a cell border
    x = (np.arange(W * s) + 0.5) / s
    samples = np.broadcast_to((x > x0)[None, :, None], (H * s, W * s, 1)).astype(np.float64)
    got = np.asarray(jax.jit(Film.whole(f, s, H, W))(jnp.asarray(samples)))[..., 0]
    for j in range(W):
        c = j + 0.5
        inside = _integral(f, -c, W - c)  # only samples inside the image count (hdrfilm's border)
        expected = _integral(f, x0 - c, W - c) / inside
        np.testing.assert_allclose(got[:, j], expected, rtol=0, atol=3e-5)


def test_a_constant_image_stays_constant_to_the_border():
    for kind in KINDS:
        out = np.asarray(jax.jit(Film.whole(ds.ReconstructionFilter(kind), 3, 5, 6))(jnp.full((15, 18, 3), 0.25)))
        np.testing.assert_allclose(out, 0.25, rtol=1e-14)


# --------------------------------------------------------------------------- renders


@pytest.mark.parametrize("kind, shading", [("box", "phong"), ("tent", "phong"), ("gaussian", "phong"), ("gaussian", "gouraud")])
def test_at_pixels_reads_what_the_whole_film_shows(kind, shading):
    scene = _with_filter(ds.scenes.builtin("three_lights"), ds.ReconstructionFilter(kind), (48, 40))
    renderer = ds.prepare(scene, shading=shading, supersample=2, dtype=jnp.float64)
    whole = np.asarray(renderer(scene.params)).reshape(-1, 3)
    idx = np.random.default_rng(3).choice(whole.shape[0], 200, replace=False)
    idx[:3] = (0, 47, whole.shape[0] - 1)  # corners: the border's normalisation
    sub = renderer.at_pixels(idx)
    np.testing.assert_allclose(np.asarray(sub(scene.params)), whole[idx], rtol=0, atol=1e-13)
    nested = sub.at_pixels(np.arange(0, 200, 9))
    np.testing.assert_allclose(np.asarray(nested(scene.params)), whole[idx[::9]], rtol=0, atol=1e-13)
    if kind != "box":  # a wide filter reads the neighbours' samples too, and only the ones it needs
        assert 200 * 4 < sub.gbuffer.shape[1] < whole.shape[0] * 4


def test_a_1x1_film_with_a_gaussian_filter_is_the_weighted_mean_of_its_samples():
    f = ds.ReconstructionFilter("gaussian")
    one = _with_filter(ds.scenes.builtin("sphere"), f, (1, 1))
    s = 3
    got = np.asarray(ds.render(one, supersample=s, dtype=jnp.float64))
    # the 3 x 3 samples of the 1 x 1 film are the pixel centres of a 3 x 3 film of the same view
    samples = np.asarray(ds.render(_with_filter(one, ds.ReconstructionFilter("box"), (s, s)), dtype=jnp.float64, supersample=1))
    w = np.array([_integral(f, t / s - 0.5, (t + 1) / s - 0.5) for t in range(s)])
    expected = np.einsum("i,j,ijc->c", w, w, samples) / w.sum() ** 2
    assert got.shape == (1, 1, 3) and np.all(np.isfinite(got))
    np.testing.assert_allclose(got[0, 0], expected, rtol=1e-6)


def test_the_gradient_through_a_wide_filter_matches_finite_differences():
    scene = _with_filter(ds.scenes.builtin("sphere"), ds.ReconstructionFilter("gaussian"), (24, 24))
    renderer = ds.prepare(scene, supersample=2, dtype=jnp.float64, fitted=("kd", "ks", "n"))
    idx = np.arange(0, 24 * 24, 5)
    sub = renderer.at_pixels(idx)

    def loss(n):
        m = dataclasses.replace(scene.params.materials[0], n=n)
        p = scene.params._replace(materials=(m,))
        return jnp.sum(sub(p) ** 2) + jnp.sum(renderer(p) ** 2)

    n0 = jnp.asarray(float(scene.params.materials[0].n))
    g = float(jax.grad(loss)(n0))
    h = 1e-5 * float(n0)
    fd = (float(loss(n0 + h)) - float(loss(n0 - h))) / (2 * h)
    assert np.isfinite(g) and g == pytest.approx(fd, rel=1e-6)


def test_a_fit_models_the_cameras_film_by_default():
    """A target made with a gaussian film at 2 x 2 samples: the default fit recovers kd; the box model cannot."""
    truth = _with_filter(ds.scenes.builtin("sphere"), ds.ReconstructionFilter("gaussian"), (32, 32))
    target = np.asarray(ds.render(truth, supersample=2, dtype=jnp.float64))
    kd = np.asarray(truth.shapes[0].material.kd)
    start = truth.with_material(0, dataclasses.replace(truth.shapes[0].material, kd=(0.3, 0.3, 0.3)))
    modelled = ds.fit(start, target, ["kd"], supersample=2, dtype=jnp.float64)
    cheap = ds.fit(start, target, ["kd"], supersample=2, dtype=jnp.float64, rfilter="box")
    np.testing.assert_allclose(modelled.params["kd"], kd, rtol=1e-6)
    # the box model's kd is off at the silhouette's blurred pixels: measurably, not to rounding
    assert np.max(np.abs(np.asarray(cheap.params["kd"]) / kd - 1)) > 1e-3


# --------------------------------------------------------------------------- bad input


def test_bad_filters_are_clear_errors():
    with pytest.raises(ValueError, match="kind must be one of"):
        ds.ReconstructionFilter("mitchell")
    with pytest.raises(ValueError, match="radius must be a positive number"):
        ds.ReconstructionFilter("tent", radius=-1.0)
    with pytest.raises(ValueError, match="stddev must be a positive number"):
        ds.ReconstructionFilter("gaussian", stddev=float("nan"))
    with pytest.raises(ValueError, match="give stddev, not radius"):
        ds.ReconstructionFilter("gaussian", radius=2.0)
    with pytest.raises(TypeError, match="rfilter must be a ReconstructionFilter or a kind name"):
        ds.render(ds.scenes.builtin("sphere"), rfilter=2.0)
    with pytest.raises(TypeError, match="rfilter must be"):
        dataclasses.replace(ds.scenes.builtin("sphere").camera, rfilter=0.5)


# --------------------------------------------------------------------------- Mitsuba's hdrfilm


FILMS = [{"type": "box"}, {"type": "tent"}, {"type": "gaussian"}, {"type": "tent", "radius": 1.5}, {"type": "gaussian", "stddev": 0.3}]


def _phong_sphere_dict(mi, rfilter):
    T = lambda m: mi.ScalarTransform4f(np.asarray(m, float).tolist())  # noqa: E731
    rgb = lambda v: {"type": "rgb", "value": list(v)}  # noqa: E731
    return {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": {"type": "perspective", "fov": 40.0, "to_world": T(ds.geometry.look_at_matrix((0, 0.5, 4), (0, 0, 0), (0, 1, 0))),
                   "film": {"type": "hdrfilm", "width": 64, "height": 64, "rfilter": rfilter}},
        "ball": {"type": "sphere", "bsdf": {"type": "phong", "diffuse_reflectance": rgb((0.5, 0.3, 0.2)),
                                            "specular_reflectance": rgb((0.4, 0.4, 0.4)), "exponent": 30.0}},
        "light": {"type": "point", "position": [3.0, 4.0, 5.0], "intensity": rgb((100.0, 90.0, 80.0))},
    }


@pytest.mark.parametrize("rfilter", FILMS, ids=lambda f: "-".join(map(str, f.values())))
def test_a_default_render_of_a_loaded_film_matches_mitsubas(rfilter):
    """``ds.render(ds.load(d))`` against Mitsuba rendering ``d``: relative RMSE on interior pixels.

    Measured at 512 spp with one sample per pixel: 0.09 % to 0.27 % (mostly the
    highlight's point samples against Mitsuba's area integral), Mitsuba's own
    noise 0.04 % to 0.08 %; the default render refines the edges and highlight
    and is closer. At one sample per pixel the box model's error against a
    wider film is 2.1 (tent) to 5.7 (tent of radius 1.5) times the modelled
    film's, so that ratio, not the 0.35 % bound, is what shows the filter modelled.
    """
    mi = pytest.importorskip("mitsuba")
    import diffshade.mitsuba  # noqa: F401  (the phong BSDF)

    mi.set_variant("llvm_ad_rgb")
    d = _phong_sphere_dict(mi, rfilter)
    a, b = (np.asarray(mi.render(mi.load_dict(d), spp=512, seed=k), np.float64)[..., :3] for k in (0, 1))
    scene = ds.load(d)
    mask = scene_interior_mask(scene)
    modelled = image_errors(np.asarray(ds.render(scene)), a, mask, b)
    assert modelled.noise_rel_rmse < 0.0015
    assert modelled.rel_rmse < 0.0035
    if rfilter["type"] != "box":  # at one sample per pixel, where the film decides most (refined edges hide it)
        one = image_errors(np.asarray(ds.render(scene, supersample=1)), a, mask, b)
        box = image_errors(np.asarray(ds.render(scene, rfilter="box", supersample=1)), a, mask, b)
        assert box.rel_rmse > 1.8 * one.rel_rmse, (box.rel_rmse, one.rel_rmse)


@pytest.mark.parametrize("rfilter", [ds.ReconstructionFilter("tent", radius=1.5), ds.ReconstructionFilter("gaussian", stddev=0.3)])
def test_to_mitsuba_writes_the_cameras_filter(rfilter):
    pytest.importorskip("mitsuba")
    from diffshade.mitsuba import to_mitsuba

    scene = _with_filter(ds.scenes.builtin("sphere"), rfilter, (16, 16))
    back = ds.load(to_mitsuba(scene))
    assert back.camera.rfilter.kind == rfilter.kind
    assert back.camera.rfilter.radius == pytest.approx(rfilter.radius, rel=1e-7)
    with pytest.raises(ValueError, match="box filter has radius 0.5 only"):
        to_mitsuba(_with_filter(scene, ds.ReconstructionFilter("box", radius=1.0)))
