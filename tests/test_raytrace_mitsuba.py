"""The Whitted ray tracer against Mitsuba 3: a mirror ball and a glass ball on a diffuse floor, before a wall.

The issue's "agreement with Mitsuba within its noise" check of ``method="raytrace"``.
The scene is written as a Mitsuba scene dict (``conductor`` with ``material``
``none``, ``dielectric`` with ``int_ior`` 1.5, two ``diffuse`` rectangles) and,
independently, as a diffshade ``Scene`` by hand (``Phong(kr=1)``, ``Phong(kt=1,
ior=1.5, fresnel=True)``, ``lambertian``, the analytic spheres), under (a) a point
light and (b) a rectangle area light.

The reference is written here on Mitsuba's own ray casts and BSDFs (``llvm_ad_rgb``,
vectorised over every sample): per pixel ``SPP`` jittered sub-pixel positions
(stratified, a box filter), camera rays from the sensor (``Sensor.sample_ray``),
``Scene.ray_intersect``, and at each hit:

- a delta BSDF (mirror, glass) spawns its lobes with Mitsuba's ``BSDF.sample``, the
  one lobe forced at a time (``sample1`` 0 picks reflection, just below 1
  refraction, or reflection under total internal reflection): each child carries
  ``pdf x weight``, so the tree is the *mean* of Mitsuba's stochastic choice, the
  Fresnel-weighted tree, traced deterministically to the same depth as
  diffshade's (``DEPTH``). Mitsuba's refraction weight holds the radiance scaling
  ``eta^-2`` at each crossing; every path here ends outside the glass, so the
  factors of entering and leaving cancel, as diffshade (which has none) assumes.
- a non-delta BSDF (the diffuse floor and wall) adds the direct light and ends the
  path: ``Scene.sample_emitter_direction`` (its shadow ray, ``ray_test``, is blocked
  by the glass as diffshade's default ``transparent_shadows="opaque"`` is) times
  ``BSDF.eval``; for the area light the mean of ``m x m`` emitter samples per
  camera sample (``LIGHT_STRATA``: stratified over the luminaire, which Mitsuba's
  ``rectangle`` samples uniformly by area). Direct light only: diffshade's local
  model has no indirect bounce.
- a ray that escapes returns 0 (no environment emitter in either).

Two conventions are set alike on both sides:

- ``ext_ior`` 1 (Mitsuba's default is air, 1.000277; diffshade's outside is vacuum).
- The luminaire is not seen: no emission is added where a ray hits the emitter,
  and diffshade's ``AreaLight`` has no shape (``shape=""``). Seen, it would be a
  spot ~40 times the floor's radiance and about a pixel wide in the mirror ball,
  an edge that 4 x 4 samples resolve to a quarter of a pixel: a sampling error
  far above the bound, not a model error. The rectangle stays in Mitsuba's scene
  (nothing lies beyond it, so a ray that hits it is black either way, as
  diffshade's ray that misses everything is).

Measures (``io.metrics``, ``helpers.mc_agreement``) on interior pixels
(``scene_interior_mask``: primary silhouettes excluded), against the mean of two
references of independent seeds, whose difference measures the reference's noise:
the issue's bounds ``rel_rmse < 3 %`` and ``median_rel < 0.5 %``, and the noise
itself well below them.
"""

from __future__ import annotations

import functools
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import raytrace
from diffshade.mitsuba import whitted_reference
from diffshade.io.metrics import image_errors, scene_interior_mask

import mitsuba as mi

from helpers import mc_agreement

g = ds.geometry
VARIANT = "llvm_ad_rgb"
WIDTH, HEIGHT = 48, 32
FOV = 50.0  # degrees, along x
EYE, TARGET = (0.0, 1.4, 4.6), (0.0, 0.45, 0.0)
DEPTH = 4  # levels 0 .. 4 on both sides
SPP = 64  # jittered sub-pixel positions per pixel (8 x 8 strata)
LIGHT_STRATA = {"point": 1, "area": 3}  # m: m x m stratified emitter samples per camera sample
#: Samples per pixel per axis: a mirror ball minifies the whole room, and 4 x 4 leaves ~1% of pixel integration on
#: its pixels under the point light's sharp shadows; under the area light's soft ones 4 x 4 holds its bounds, and
#: 8 x 8 with 144 light samples per node would take over 2 GB.
SUPERSAMPLE = {"point": 8, "area": 4}
AREA_SAMPLES = 144  # diffshade's deterministic 12 x 12 grid on the luminaire
SEEDS = (0, 1)
MEDIAN_BOUND = 0.005
RMSE_BOUND = 0.03
#: |sum(diffshade - reference)| / sum(reference): the edges that 4 x 4 point samples resolve
#: to a quarter pixel (in the mirror ball most), which move the mean far less than the RMSE.
#: Measured: -3.4e-4 +- 0.7e-4 (point), +0.9e-4 +- 0.7e-4 (area).
BIAS_ALLOWANCE = 2e-3
IOR = 1.5

FLOOR_RHO = (0.6, 0.55, 0.45)
WALL_RHO = (0.35, 0.45, 0.6)
MIRROR = ((-0.75, 0.55, 0.0), 0.55)
GLASS = ((0.8, 0.5, 0.45), 0.5)
POINT = ((1.8, 3.2, 2.6), (40.0, 38.0, 34.0))  # Mitsuba's intensity
AREA_TO_WORLD = g.look_at_matrix((-0.6, 3.4, 1.4), (0.0, 0.0, 0.3), (0.0, 0.0, -1.0)) @ g.scale(0.5)
AREA_RADIANCE = (14.0, 13.0, 12.0)

FLOOR_TO_WORLD = g.rotate((1, 0, 0), -90) @ g.scale((3.0, 3.0, 1.0))
WALL_TO_WORLD = g.translate((0.0, 1.8, -1.6)) @ g.scale((3.0, 1.8, 1.0))


@pytest.fixture(scope="module", autouse=True)
def _llvm(_variant_before_the_module):
    """Mitsuba in ``VARIANT`` for the module (conftest restores the variant before it)."""
    _variant_before_the_module.set_variant(VARIANT)
    yield
    _case.cache_clear()


# --------------------------------------------------------------------------- the two scenes


def _T(matrix):
    return mi.ScalarTransform4f(np.asarray(matrix, dtype=np.float64).tolist())


def _rgb(v):
    return {"type": "rgb", "value": [float(x) for x in np.broadcast_to(v, 3)]}


def mitsuba_dict(light: str) -> dict:
    """The scene as a Mitsuba scene dict (the direct-light reference needs no integrator)."""
    d = {
        "type": "scene",
        "sensor": {"type": "perspective", "fov": FOV, "fov_axis": "x", "to_world": _T(g.look_at_matrix(EYE, TARGET, (0, 1, 0))),
                   "film": {"type": "hdrfilm", "width": WIDTH, "height": HEIGHT, "rfilter": {"type": "box"}}},
        "floor": {"type": "rectangle", "to_world": _T(FLOOR_TO_WORLD), "bsdf": {"type": "diffuse", "reflectance": _rgb(FLOOR_RHO)}},
        "wall": {"type": "rectangle", "to_world": _T(WALL_TO_WORLD), "bsdf": {"type": "diffuse", "reflectance": _rgb(WALL_RHO)}},
        "mirror": {"type": "sphere", "center": list(MIRROR[0]), "radius": MIRROR[1],
                   "bsdf": {"type": "conductor", "material": "none"}},
        "glass": {"type": "sphere", "center": list(GLASS[0]), "radius": GLASS[1],
                  "bsdf": {"type": "dielectric", "int_ior": IOR, "ext_ior": 1.0}},
    }
    if light == "point":
        d["light"] = {"type": "point", "position": list(POINT[0]), "intensity": _rgb(POINT[1])}
    else:
        d["light"] = {"type": "rectangle", "to_world": _T(AREA_TO_WORLD), "bsdf": {"type": "diffuse", "reflectance": _rgb(0.0)},
                      "emitter": {"type": "area", "radiance": _rgb(AREA_RADIANCE)}}
    return d


def diffshade_scene(light: str) -> ds.Scene:
    """The same scene written by hand in diffshade's terms (module docstring)."""
    camera = ds.Camera.look_at(EYE, TARGET, (0.0, 1.0, 0.0), fov=FOV, fov_axis="x", width=WIDTH, height=HEIGHT)
    mirror = ds.Phong(kd=0.0, ka=0.0, ks=0.0, kr=1.0)
    glass = ds.Phong(kd=0.0, ka=0.0, ks=0.0, kt=1.0, ior=IOR, fresnel=True)
    shapes = [
        ds.Shape(g.rectangle(FLOOR_TO_WORLD), ds.lambertian(FLOOR_RHO), "floor"),
        ds.Shape(g.rectangle(WALL_TO_WORLD), ds.lambertian(WALL_RHO), "wall"),
        ds.Shape(g.icosphere(*MIRROR), mirror, "mirror", sphere=MIRROR),
        ds.Shape(g.icosphere(*GLASS), glass, "glass", sphere=GLASS),
    ]
    if light == "point":
        lights = [ds.PointLight(POINT[0], intensity=np.asarray(POINT[1]) / math.pi)]
    else:  # the luminaire unseen (module docstring): no shape
        lights = [ds.AreaLight.from_to_world(AREA_TO_WORLD, intensity=AREA_RADIANCE, samples=AREA_SAMPLES)]
    return ds.Scene(camera, shapes, lights)


# --------------------------------------------------------------------------- the reference


def mitsuba_reference(light: str, seed: int, spp: int = SPP, depth: int = DEPTH) -> np.ndarray:
    """The direct-light Whitted tree on Mitsuba's ray casts and BSDFs (``diffshade.mitsuba.whitted_reference``)."""
    return whitted_reference(mitsuba_dict(light), spp=spp, depth=depth, seed=seed, light_strata=LIGHT_STRATA[light],
                                        variant=VARIANT)


# --------------------------------------------------------------------------- the comparison


@functools.cache
def _case(light):
    scene = diffshade_scene(light)
    with warnings.catch_warnings():
        # the depth leaves out the deeper internal reflections of the glass: on both sides alike
        warnings.filterwarnings("ignore", "raytrace: the depth", UserWarning)
        tracer = raytrace.prepare(scene, depth=DEPTH, cutoff=0.0, supersample=SUPERSAMPLE[light], rfilter="box")
    image = np.asarray(tracer(scene.params), np.float64)
    refs = [mitsuba_reference(light, seed) for seed in SEEDS]
    return scene, image, refs


@pytest.mark.parametrize("light", ("point", "area"))
def test_raytrace_agrees_with_mitsuba(light):
    scene, image, (ref_a, ref_b) = _case(light)
    mask = scene_interior_mask(scene)
    assert mask.sum() > 0.5 * mask.size
    e = image_errors(image, ref_a, mask, reference2=ref_b)
    noise = image_errors(ref_a, ref_b, mask)  # two independent references: their difference is noise only
    agreement = mc_agreement(image, ref_a, mask, b2=ref_b)
    print(f"{light}: {e}; reference noise: rel. RMSE {e.noise_rel_rmse:.2e}, median {noise.median_rel / 2:.2e}; {agreement}")
    # the reference resolves the bounds: its own noise (of the mean of two: half their difference) is far below them
    assert e.noise_rel_rmse < RMSE_BOUND / 4, e
    assert noise.median_rel / 2 < MEDIAN_BOUND / 2, noise
    assert e.rel_rmse < RMSE_BOUND, e
    assert e.median_rel < MEDIAN_BOUND, e
    assert abs(agreement.bias) < BIAS_ALLOWANCE + 4 * agreement.bias_se, agreement


#: On a ball's own pixels: allowances for the bias (sum(diffshade - reference) / sum(reference)) and the model's
#: relative RMSE beyond the reference's noise (``mc_agreement``), each plus 4 standard errors. Measured (point light
#: at 8 x 8 samples, area light at 4 x 4): glass bias -0.01 % and -0.05 %, RMSE 0.27 % and 0.73 % (ior 1.45 instead
#: of 1.5, bias -0.52 %, and Fresnel off, +3.5 %, fail); mirror bias within +-0.1 %, RMSE 1.2 % and 1.3 %: its
#: minified reflection of the whole room, which those samples per pixel resolve to about 1 %.
OBJECT_ALLOWANCES = {"glass": (0.002, 0.01), "mirror": (0.005, 0.03)}


@pytest.mark.parametrize("light", ("point", "area"))
@pytest.mark.parametrize("shape", ("mirror", "glass"))
def test_the_mirror_and_the_glass_agree_on_their_own_pixels(light, shape):
    # the whole image's bounds hardly see the balls (about 70 of 1142 interior pixels each): a wrong index of
    # refraction or Fresnel off on the glass would pass them; the ball's own pixels do not
    scene, image, (ref_a, ref_b) = _case(light)
    seen = raytrace.trace_tree(scene, depth=0).levels[0]
    names = [s.name for s in scene.shapes]
    on = (seen.hit & (seen.shape == names.index(shape))).reshape(HEIGHT, WIDTH) & scene_interior_mask(scene)
    assert on.sum() >= 30
    agreement = mc_agreement(image, ref_a, on, b2=ref_b)
    print(f"{light}, {shape} ({int(on.sum())} pixels): {agreement}")
    assert agreement.within(*OBJECT_ALLOWANCES[shape]), agreement


def test_the_index_of_refraction_is_fitted_from_mitsubas_render():
    # Mitsuba's dielectric registers its eta as non-differentiable: diffshade recovers it from Mitsuba's image,
    # on the glass ball's own pixels, starting 0.1 away (the fit traces its tree again where the start's changes)
    scene, _, (ref_a, ref_b) = _case("point")
    seen = raytrace.trace_tree(scene, depth=0).levels[0]
    names = [s.name for s in scene.shapes]
    glass = (seen.hit & (seen.shape == names.index("glass"))).reshape(HEIGHT, WIDTH) & scene_interior_mask(scene)
    start = scene.with_material("glass", ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=IOR - 0.1, fresnel=True))
    with jax.enable_x64(True):
        result = ds.fit(start, 0.5 * (ref_a + ref_b), ["glass.ior"], method="raytrace", mask=glass, dtype=jnp.float64,
                        method_options={"depth": DEPTH, "cutoff": 0.0}, supersample=SUPERSAMPLE["point"], rfilter="box")
    print(result.params, result.stderr, result.retraces)
    assert abs(result.params["glass.ior"] - IOR) < 1e-3
    assert result.stderr["glass.ior"] < 1e-3


@pytest.mark.parametrize("kw, match", [({"spp": 10}, "spp must be a square"), ({"depth": -1}, "depth must be"),
                                       ({"light_strata": 0}, "light_strata must be")])
def test_the_references_bad_options_are_named(kw, match):
    with pytest.raises(ValueError, match=match):
        whitted_reference(mitsuba_dict("point"), **kw)


def test_the_default_raytraced_render_agrees_with_mitsuba():
    # no knob set: ds.render(scene, method="raytrace") (depth 8, the edges refined at 4 x 4) against Mitsuba's tree
    # of the same depth; measured 0.78 % relative RMSE and 0.02 % median
    scene = diffshade_scene("point")
    image = np.asarray(ds.render(scene, method="raytrace"), np.float64)
    ref_a, ref_b = (mitsuba_reference("point", seed, depth=raytrace.DEFAULT_DEPTH) for seed in SEEDS)
    e = image_errors(image, ref_a, scene_interior_mask(scene), reference2=ref_b)
    assert e.noise_rel_rmse < RMSE_BOUND / 4, e
    assert e.rel_rmse < RMSE_BOUND, e
    assert e.median_rel < MEDIAN_BOUND, e


# --------------------------------------------------------------------------- the ray bundles against Mitsuba's particle tracer

#: The caustic check: a glass ball over a diffuse floor lit from the side, seen from above so that the caustic on the
#: floor is seen directly (Mitsuba's ``ptracer`` renders what is seen through smooth glass black, mitsuba3#916; it
#: renders a caustic on a diffuse surface seen directly exactly, by tracing from the light and connecting to the camera).
CAUSTIC_SIZE = 32
CAUSTIC_SPP = 4096  # per seed; two seeds
#: Allowances of bias and of model relative RMSE beyond the reference's noise (``mc_agreement``), each plus 4 standard
#: errors, on the floor's pixels. Measured (32 x 32, 4 x 4 samples per pixel, ``bundles=True``): bias -0.03 % +- 0.28 %,
#: model RMSE 3.2 % (the kernel's blur of the caustic's peak and of the shadow's edge); the tree alone: bias -34 %.
CAUSTIC_ALLOWANCES = (5e-3, 0.03)


def _caustic_scene():
    ball = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=IOR, fresnel=True)
    floor = ds.Shape(g.rectangle(g.scale(4.0)), ds.lambertian(0.5), name="floor")
    shapes = [floor, ds.Shape(g.icosphere((0.0, 0.0, 0.6), 0.4, level=3), ball, name="ball", sphere=((0.0, 0.0, 0.6), 0.4))]
    cam = ds.Camera.look_at((0.9, 0.0, 4.0), (0.9, 0.0, 0.0), (0.0, 1.0, 0.0), fov=30.0, width=CAUSTIC_SIZE, height=CAUSTIC_SIZE,
                            rfilter="box")
    return ds.Scene(cam, shapes, lights=[ds.PointLight((-2.0, 0.0, 2.0), intensity=3.0)])


def test_the_bundles_caustic_agrees_with_mitsubas_particle_tracer():
    from diffshade.mitsuba import to_mitsuba

    scene = _caustic_scene()
    d = to_mitsuba(scene, variant=VARIANT)
    d["integrator"] = {"type": "ptracer", "max_depth": 10, "hide_emitters": True}
    assert d["ball"]["type"] == "sphere" and d["ball"]["bsdf"]["type"] == "dielectric"
    mi_scene = mi.load_dict(d)
    ref_a, ref_b = (np.asarray(mi.render(mi_scene, spp=CAUSTIC_SPP, seed=s), np.float64) for s in SEEDS)
    first = raytrace.trace_tree(scene, depth=0).levels[0]
    floor = (first.hit & (first.shape == 0)).reshape(CAUSTIC_SIZE, CAUSTIC_SIZE)  # seen directly, not through the ball
    both = np.asarray(raytrace.prepare(scene, supersample=4, bundles=True)(scene.params))
    alone = np.asarray(raytrace.prepare(scene, supersample=4)(scene.params))
    agreement = mc_agreement(both, ref_a, floor, b2=ref_b)
    without = mc_agreement(alone, ref_a, floor, b2=ref_b)
    print(f"caustic, with bundles: {agreement}; the tree alone: {without}")
    assert agreement.within(*CAUSTIC_ALLOWANCES), agreement
    assert without.bias < -0.2  # the light through the ball is a third of the floor's: the tree alone misses it
