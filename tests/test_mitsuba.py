"""Cross-validation against Mitsuba 3: every light x material with Phong shading, shadows, meshes, films.

Each case is written the way a user has it: a Mitsuba scene dict. diffshade
loads it (``diffshade.load``) and renders it; the reference is *Mitsuba rendering
that same dict* (``llvm_ad_rgb``, ``direct`` integrator, box filter), one emitter
per pass, summed: light transport is linear in the emitters, and Mitsuba picks
one emitter per sample, so a single pass over several emitters would be noisy
where the lighting is deterministic (DESIGN.md, Validation). So a wrong unit
conversion in ``load`` cannot be hidden by the same mistake made backwards in
``to_mitsuba``. The one exception is a ``constant`` emitter on a ``phong``
material: no BSDF can express the ambient term k_a I_a, so its reference is
``diffshade.mitsuba.reference`` (which renders the ambient term as a separate
``diffuse(k_a)`` pass); ``test_reference_matches_the_scene_dict`` checks that
route against the direct one where both apply.

Measures (metrics.py) on interior pixels (silhouettes excluded), against the
mean of two independent Mitsuba renders; their difference gives Mitsuba's noise.
Tolerances, per case:

- ``median_rel < 0.5 %`` and ``rel_rmse < 3 %``: the issue's acceptance bounds;
- ``rel_rmse < 3 * noise + model``: three standard deviations of the measured
  Monte Carlo noise of the reference, plus the error diffshade's model is
  *known* to have against it. Mitsuba's box filter makes a pixel the mean over
  its area; diffshade samples points. On a sharp, bright highlight (modified
  Phong, n = 30, at 64 x 64) pixel-centre sampling is 1.3e-2 off in relative
  RMSE (measured: a pure point-light case, 2048 spp); with 2 x 2 supersampling
  4e-3, with 4 x 4 2.4e-3. So diffshade renders at ``supersample=2`` here and
  ``MODEL_RMSE = 5e-3`` covers that plus the level-5 icosphere's tessellation
  (5.6e-4, docs/benchmarks.md). Shadow edges add ``EDGE_RMSE``
  (see ``test_hard_shadows``).
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

import diffshade as ds
from diffshade.mitsuba import load
from diffshade.io.metrics import image_errors, interior_mask, scene_interior_mask

import mitsuba as mi

VARIANT = "llvm_ad_rgb"
SIZE = 64
SPP = 128
# Area lights are sampled (with MIS) by Mitsuba, so its per-pixel noise is ~10x a delta
# light's; at 512 spp the median relative difference of pure noise was 0.4-0.5 %, at
# the acceptance bound. 2048 spp halves it.
AREA_SPP = 2048
MODEL_RMSE = 5e-3
SUPERSAMPLE = 2
MEDIAN_BOUND = 0.005
RMSE_BOUND = 0.03


@pytest.fixture(scope="module", autouse=True)
def _variant():
    import diffshade.mitsuba  # noqa: F401  (registers the phong BSDF and attenuated_point emitter)

    previous = mi.variant()
    mi.set_variant(VARIANT)
    yield
    if previous is not None:
        mi.set_variant(previous)


# --------------------------------------------------------------------------- scene dicts


def _T(matrix):
    return mi.ScalarTransform4f(np.asarray(matrix, dtype=np.float64).tolist())


def _rgb(v):
    return {"type": "rgb", "value": list(map(float, np.broadcast_to(v, 3)))}


def _look_at(origin, target, up=(0.0, 1.0, 0.0)):
    return _T(ds.geometry.look_at_matrix(origin, target, up))


def _sensor(width=SIZE, height=SIZE, fov=40.0, fov_axis="x", origin=(0.0, 0.0, 4.0), target=(0.0, 0.0, 0.0)):
    return {
        "type": "perspective",
        "fov": fov,
        "fov_axis": fov_axis,
        "to_world": _look_at(origin, target),
        "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}},
    }


MATERIALS = {
    "diffuse": {"type": "diffuse", "reflectance": _rgb((0.7, 0.5, 0.3))},
    "classic": {"type": "phong", "diffuse_reflectance": _rgb((0.5, 0.3, 0.2)), "specular_reflectance": _rgb(0.4),
                "exponent": 30.0, "form": "classic"},
    "modified": {"type": "phong", "diffuse_reflectance": _rgb((0.5, 0.3, 0.2)), "specular_reflectance": _rgb(0.4),
                 "exponent": 30.0, "form": "modified"},
    "blinn": {"type": "phong", "diffuse_reflectance": _rgb((0.5, 0.3, 0.2)), "specular_reflectance": _rgb(0.4),
              "exponent": 60.0, "form": "blinn"},
}


def _light(kind):
    """The emitter entries of the scene dict for one light kind."""
    if kind == "constant":
        return {"light": {"type": "constant", "radiance": _rgb(0.6)}}
    if kind == "directional":
        return {"light": {"type": "directional", "direction": [-1.0, -1.0, -1.0], "irradiance": _rgb(2.0)}}
    if kind == "point":
        return {"light": {"type": "point", "position": [3.0, 4.0, 5.0], "intensity": _rgb((100.0, 90.0, 80.0))}}
    if kind == "attenuated_point":
        return {"light": {"type": "attenuated_point", "position": [2.0, 3.0, 3.0], "intensity": _rgb(30.0),
                          "c": 0.5, "l": 0.3, "q": 0.1}}
    if kind == "spot":
        # cutoff 12 deg, beam 6 deg: the sphere (10 deg seen from the spot) crosses the linear ramp
        return {"light": {"type": "spot", "to_world": _look_at((2.0, 3.0, 4.0), (0.3, 0.3, 0.0)),
                          "intensity": _rgb(150.0), "cutoff_angle": 12.0, "beam_width": 6.0}}
    if kind == "area":
        # a 1 x 1 square facing the sphere, out of the camera's view
        return {"light": {"type": "rectangle", "to_world": _T(ds.geometry.look_at_matrix((2.5, 3.0, 3.0), (0, 0, 0), (0, 1, 0))
                                                              @ ds.geometry.scale(0.5)),
                          "bsdf": {"type": "diffuse", "reflectance": _rgb(0.0)},
                          "emitter": {"type": "area", "radiance": _rgb(12.0)}}}
    raise ValueError(kind)


def _sphere_scene(light, material, sensor=None):
    return {
        "type": "scene",
        "integrator": {"type": "direct"},
        "sensor": sensor or _sensor(),
        "ball": {"type": "sphere", "bsdf": MATERIALS[material]},
        **_light(light),
    }


# --------------------------------------------------------------------------- Mitsuba reference, from the dict


_EMITTERS = {"point", "spot", "directional", "constant", "attenuated_point"}


def _passes(scene_dict):
    """The dict split into one scene per emitter (area emitters included); other emitters removed."""
    keys = [k for k, v in scene_dict.items() if isinstance(v, dict) and (v.get("type") in _EMITTERS or "emitter" in v)]
    out = []
    for keep in keys:
        d = {}
        for k, v in scene_dict.items():
            if k in keys and k != keep:
                if "emitter" in v:  # an emitting shape stays (it occludes and reflects), without its emitter
                    d[k] = {kk: vv for kk, vv in v.items() if kk != "emitter"}
                continue
            d[k] = v
        d["integrator"] = _integrator(scene_dict[keep])
        out.append(d)
    return out


def _integrator(emitter):
    """``direct`` with the sampling that suits the pass (each choice is unbiased; they differ in noise).

    A constant emitter: BSDF samples only (cosine sampling of a diffuse BSDF under
    uniform light has zero variance) and the emitter hidden (diffshade's
    background is black). Delta lights: emitter samples only (a BSDF sample never
    hits them). An area light: both, with Mitsuba's multiple importance sampling.
    """
    if emitter.get("type") == "constant":
        return {"type": "direct", "emitter_samples": 0, "bsdf_samples": 1, "hide_emitters": True}
    if "emitter" in emitter:
        return {"type": "direct", "emitter_samples": 1, "bsdf_samples": 1}
    return {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0}


def mitsuba_render(scene_dict, spp=SPP, seed=0):
    """Mitsuba's render of ``scene_dict``: one emitter per pass, summed, as a float64 (H, W, 3) array."""
    total = 0.0
    for i, d in enumerate(_passes(scene_dict)):
        scene = mi.load_dict(d)
        image = mi.render(scene, spp=spp, seed=seed + 1000 * i)
        total = total + np.asarray(image, dtype=np.float64)[..., :3]
    return total


def _check(scene, ref_a, ref_b, *, supersample=SUPERSAMPLE, model=MODEL_RMSE, label=""):
    image = np.asarray(ds.render(scene, supersample=supersample), dtype=np.float64)
    mask = scene_interior_mask(scene)
    e = image_errors(image, ref_a, mask, reference2=ref_b)
    tol = 3.0 * e.noise_rel_rmse + model
    msg = f"{label}: {e}, tolerance rel_rmse < {tol:.3g}"
    print(msg)
    assert e.median_rel < MEDIAN_BOUND, msg
    assert e.rel_rmse < min(RMSE_BOUND, tol), msg
    return e


# --------------------------------------------------------------------------- the matrix

# diffshade's area-light samples (a knob; benchmarks/mitsuba_spp.py measures it). The
# default 16 is 1.8e-2 off on the sharpest lobe here (modified Phong; 2.5e-3 on diffuse);
# 64 brings it to 1.5e-3, under MODEL_RMSE, so these cases test agreement, not the knob.
AREA_SAMPLES = 64


LIGHTS = ("constant", "directional", "point", "attenuated_point", "spot", "area")


@pytest.mark.parametrize("material", tuple(MATERIALS))
@pytest.mark.parametrize("light", LIGHTS)
def test_light_material_matrix(light, material):
    d = _sphere_scene(light, material)
    scene = ds.load(d) if light != "area" else load(d, area_samples=AREA_SAMPLES)
    spp = AREA_SPP if light == "area" else SPP
    if light == "constant" and material != "diffuse":
        from diffshade.mitsuba import reference

        ref_a, ref_b = (reference(scene, spp=spp, seed=s) for s in (0, 1))
    else:
        ref_a, ref_b = (mitsuba_render(d, spp=spp, seed=s) for s in (0, 7))
    _check(scene, ref_a, ref_b, label=f"{light} x {material}")


def test_reference_matches_the_scene_dict():
    """``reference(load(d))`` (via ``to_mitsuba``) and Mitsuba on ``d`` itself agree to noise."""
    from diffshade.mitsuba import reference

    d = _sphere_scene("point", "classic")
    d.update({"ambient": {"type": "constant", "radiance": _rgb(0.2)}})
    d["ball"]["bsdf"] = MATERIALS["diffuse"]  # diffuse: the constant pass is expressible directly
    scene = ds.load(d)
    direct = mitsuba_render(d, seed=0)
    via_export = reference(scene, spp=SPP, seed=3)
    e = image_errors(via_export, direct, scene_interior_mask(scene), reference2=mitsuba_render(d, seed=9))
    # both are Mitsuba renders of the same scene: they differ by noise alone (3 sigma)
    assert e.rel_rmse < 3.0 * math.sqrt(3.0) * e.noise_rel_rmse, e


@pytest.mark.parametrize("fov_axis", ("x", "y", "smaller", "larger", "diagonal"))
@pytest.mark.parametrize("width, height", [(72, 48), (40, 64)])
def test_non_square_films(fov_axis, width, height):
    sensor = _sensor(width=width, height=height, fov=35.0, fov_axis=fov_axis, origin=(0.5, 0.8, 4.5))
    d = _sphere_scene("point", "classic", sensor=sensor)
    scene = ds.load(d)
    assert scene.camera.width == width and scene.camera.height == height
    ref_a, ref_b = (mitsuba_render(d, seed=s) for s in (0, 7))
    _check(scene, ref_a, ref_b, label=f"{width}x{height} fov_axis={fov_axis}")


def _floor():
    return {"type": "rectangle", "to_world": _T(ds.geometry.translate((0, -1, 0)) @ ds.geometry.rotate((1, 0, 0), -90)
                                                @ ds.geometry.scale(4.0)),
            "bsdf": {"type": "diffuse", "reflectance": _rgb(0.6)}}


def _shadow_scene(light):
    d = _sphere_scene(light, "classic", sensor=_sensor(origin=(0.0, 2.0, 5.0), target=(0.0, -0.5, 0.0), fov=50.0))
    d["floor"] = _floor()
    return d


# Shadow edges: Mitsuba integrates each pixel's area (box filter), so an edge pixel
# is partly lit; diffshade with s x s supersampling resolves the edge to 1/s of a
# pixel. With s = 4 the remaining edge error is measured at <= 1e-2 relative RMSE
# (the hard edge crosses ~2 % of the interior pixels); EDGE_RMSE allows for it.
EDGE_RMSE = 1e-2


@pytest.mark.parametrize("light", ("point", "spot", "directional"))
def test_hard_shadows(light):
    d = _shadow_scene(light)
    if light == "spot":
        d["light"] = {"type": "spot", "to_world": _look_at((1.5, 3.0, 1.0), (0.0, -1.0, 0.0)),
                      "intensity": _rgb(60.0), "cutoff_angle": 40.0, "beam_width": 30.0}
    scene = ds.load(d)
    assert "shadows" in scene.effects
    ref_a, ref_b = (mitsuba_render(d, seed=s) for s in (0, 7))
    _check(scene, ref_a, ref_b, supersample=4, model=MODEL_RMSE + EDGE_RMSE, label=f"hard shadow, {light}")


def test_soft_shadows_under_an_area_light():
    d = _shadow_scene("area")
    d["light"]["to_world"] = _T(ds.geometry.look_at_matrix((1.0, 3.0, 1.0), (0, -1, 0), (0, 1, 0)) @ ds.geometry.scale(0.6))
    scene = load(d, area_samples=AREA_SAMPLES)
    assert {"shadows", "area"} <= scene.effects
    ref_a, ref_b = (mitsuba_render(d, spp=AREA_SPP, seed=s) for s in (0, 7))
    _check(scene, ref_a, ref_b, model=MODEL_RMSE + EDGE_RMSE, label="soft shadows")


DATA = __import__("pathlib").Path(__file__).resolve().parent / "data"


def test_obj_mesh_with_a_scaled_rotated_to_world():
    d = _sphere_scene("point", "classic")
    del d["ball"]
    d["box"] = {
        "type": "obj",
        "filename": str(DATA / "cube.obj"),
        "face_normals": True,  # a cube: flat faces (Mitsuba's smooth normals would round it)
        "to_world": _T(ds.geometry.rotate((1.0, 1.0, 0.0), 35.0) @ ds.geometry.scale((0.8, 0.6, 0.7))),
        "bsdf": MATERIALS["classic"],
    }
    scene = ds.load(d)
    ref_a, ref_b = (mitsuba_render(d, seed=s) for s in (0, 7))
    _check(scene, ref_a, ref_b, label="obj cube")


def test_zero_intensity_emitter_and_one_sided_rectangle_seen_from_behind():
    d = _sphere_scene("point", "classic")
    d["dark"] = {"type": "point", "position": [-3.0, 1.0, 2.0], "intensity": _rgb(0.0)}
    # a rectangle beside the sphere whose front (+z of its frame) faces away from the camera
    d["card"] = {"type": "rectangle", "to_world": _T(ds.geometry.translate((1.7, 0.0, 0.0)) @ ds.geometry.rotate((0, 1, 0), 180)
                                                     @ ds.geometry.scale(0.4)),
                 "bsdf": {"type": "diffuse", "reflectance": _rgb(0.8)}}
    scene = ds.load(d)
    ref_a, ref_b = (mitsuba_render(d, seed=s) for s in (0, 7))
    _check(scene, ref_a, ref_b, label="zero emitter + back-facing card")
    # the card is seen from behind: one-sided materials reflect nothing there, in both renderers
    gbuf = ds.prepare(scene).gbuffer
    card = scene.shapes.index(next(s for s in scene.shapes if s.name == "card"))
    behind = np.asarray(gbuf.hit) & ~np.asarray(gbuf.front) & (np.asarray(gbuf.material_id) == card)
    assert behind.sum() > 50
    image = np.asarray(ds.render(scene))
    assert np.all(image[behind] == 0.0)
    # away from the card's edges (there Mitsuba's pixels mix in the sphere or the background)
    inside = interior_mask(SimpleNamespace(front=behind, material_id=np.zeros_like(behind, dtype=int)))
    assert inside.sum() > 10  # not vacuous (16 pixels here)
    assert np.max(0.5 * (ref_a + ref_b)[inside]) < 1e-6

