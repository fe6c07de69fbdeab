"""Tests for the ray tracer's part of diffshade.load and to_mitsuba: mirror, glass, mask, twosided BSDFs; analytic spheres.

References are independent of the loader:

- indices of refraction from Mitsuba's documentation table ("bk7" 1.5046,
  "water" 1.3330, "air" 1.000277), and numbers written into the scene;
- a thin slab's reflectance from the textbook: ``R = ((n - 1) / (n + 1))^2`` at
  normal incidence, and the slab's total ``R' = R + (1 - R)^2 R / (1 - R^2)``
  (both faces, inter-reflections summed);
- a mask's blend written out here: ``alpha`` times the nested values, and
  ``kt = (1 - alpha) + alpha kt_nested``;
- the sphere's centre and radius from the numpy matrix written as its ``to_world``.

Tolerances: Mitsuba (``scalar_rgb``) stores float32, so a value read back
(an index, a ratio of two, a reflectance) is within a relative ~1e-7 of the
float64 one; ``RTOL = 1e-6`` leaves a factor of a few. A value that is a
difference from 1 (``kt = 1 - alpha``) is within an absolute ~6e-8, so
``ATOL = 1e-7``. Values exact in float32 (0, 1, 0.25, 0.75) are compared exactly.
"""

from __future__ import annotations

import warnings

import mitsuba as mi
import numpy as np
import pytest

import diffshade as ds
import diffshade.mitsuba  # noqa: F401  (registers the phong plugin)
from diffshade.scene.mesh import icosphere, look_at_matrix, rotate, scale, translate

RTOL = 1e-6
ATOL = 1e-7

#: Mitsuba's documented indices of refraction (the table of its ``dielectric`` plugin).
BK7, WATER, AIR = 1.5046, 1.3330, 1.000277

FIELDS = ("ka", "kd", "ks", "n", "kr", "kt", "ior")


# Mitsuba transforms in the dicts below need a variant; load() sets (and restores) its own.
pytestmark = pytest.mark.usefixtures("mitsuba_scalar")


def _T(matrix):
    """A numpy 4x4 as Mitsuba's ``to_world``."""
    return mi.ScalarTransform4f(np.asarray(matrix, dtype=np.float64).tolist())


def _rgb(v):
    """An RGB value (one number or three) as a Mitsuba ``rgb`` entry."""
    return {"type": "rgb", "value": np.broadcast_to(np.asarray(v, dtype=np.float64), (3,)).tolist()}


def _scene(bsdf, **shape):
    """A scene dict: a camera and one sphere ``ball`` of ``bsdf``."""
    return {
        "type": "scene",
        "camera": {
            "type": "perspective",
            "fov": 40.0,
            "to_world": _T(look_at_matrix((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))),
            "film": {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "box"}},
        },
        "ball": {"type": "sphere", "bsdf": bsdf, **shape},
    }


def _load(d):
    """``ds.load(d)``, any warning an error (these scenes have nothing to warn about)."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return ds.load(d)


def _material(bsdf):
    (shape,) = _load(_scene(bsdf)).shapes
    return shape.material


def _assert_fields(m, fresnel=False, **expected):
    """Material ``m`` has ``expected`` fields (RGB ones broadcast) and ``fresnel``; unnamed kd, ka, ks, kr, kt are 0, ior 1."""
    assert m.fresnel is fresnel
    defaults = {"ka": 0.0, "kd": 0.0, "ks": 0.0, "kr": 0.0, "kt": 0.0, "ior": 1.0}
    for name in FIELDS:
        if name == "n" and name not in expected:
            continue
        want = np.broadcast_to(np.asarray(expected.get(name, defaults.get(name)), float), np.shape(getattr(m, name)))
        np.testing.assert_allclose(np.asarray(getattr(m, name)), want, rtol=RTOL, atol=ATOL, err_msg=name)


def _slab(n):
    """Total reflectance of a thin slab of relative index ``n`` at normal incidence (textbook)."""
    r = ((n - 1.0) / (n + 1.0)) ** 2
    return r + (1.0 - r) ** 2 * r / (1.0 - r**2)


# --------------------------------------------------------------------------- spheres


def test_a_sphere_records_its_centre_and_radius():
    m = translate((1.0, 0.5, -1.0)) @ rotate((0.3, 1.0, 0.2), 40.0) @ scale(0.75)
    (ball,) = _load(_scene({"type": "diffuse"}, to_world=_T(m))).shapes
    centre, radius = ball.sphere
    np.testing.assert_allclose(centre, (1.0, 0.5, -1.0), rtol=RTOL)
    assert radius == pytest.approx(0.75, rel=RTOL)
    (ball,) = _load(_scene({"type": "diffuse"}, center=[0.0, -1.0, 2.0], radius=2.5)).shapes
    np.testing.assert_array_equal(ball.sphere[0], (0.0, -1.0, 2.0))  # exact in float32
    assert ball.sphere[1] == 2.5


def test_other_shapes_record_no_sphere():
    d = _scene({"type": "diffuse"})
    d["box"] = {"type": "cube", "to_world": _T(translate((3.0, 0.0, 0.0)))}
    shapes = {s.name: s for s in _load(d).shapes}
    assert shapes["box"].sphere is None and shapes["ball"].sphere is not None


# --------------------------------------------------------------------------- BSDFs in


def test_conductor_of_material_none_is_a_mirror():
    _assert_fields(_material({"type": "conductor"}), kr=1.0)  # "none" is Mitsuba's default
    tinted = _material({"type": "conductor", "material": "none", "specular_reflectance": _rgb((0.9, 0.6, 0.3))})
    _assert_fields(tinted, kr=(0.9, 0.6, 0.3))


@pytest.mark.parametrize(
    "props, shown",
    [({"material": "Au"}, r"material 'Au'"), ({"eta": 2.0, "k": 3.0}, r"eta \[2.0, 2.0, 2.0\], k \[3.0, 3.0, 3.0\]")],
    ids=["gold", "eta and k"],
)
def test_any_other_conductor_is_refused_by_name(props, shown):
    with pytest.raises(ValueError, match=rf"bsdf type 'conductor' \(id 'metal'.*'ball'.*{shown}.*only material=\"none\""):
        ds.load(_scene({"type": "conductor", "id": "metal", **props}))


@pytest.mark.parametrize(
    "props, ior",
    [
        ({"int_ior": "bk7"}, BK7 / AIR),
        ({}, BK7 / AIR),  # Mitsuba's defaults: bk7 in air
        ({"int_ior": "water", "ext_ior": "air"}, WATER / AIR),
        ({"int_ior": 1.7, "ext_ior": 1.2}, 1.7 / 1.2),
    ],
    ids=["bk7", "default", "water", "numbers"],
)
def test_dielectric_is_fresnel_glass_of_int_over_ext_ior(props, ior):
    _assert_fields(_material({"type": "dielectric", **props}), fresnel=True, kt=1.0, ior=ior)


@pytest.mark.parametrize("kind", ["dielectric", "thindielectric"])
@pytest.mark.parametrize("scaled", ["specular_reflectance", "specular_transmittance"])
def test_scaled_dielectrics_are_refused_by_name(kind, scaled):
    with pytest.raises(ValueError, match=rf"bsdf type '{kind}' \(id 'glass'.*{scaled} \[0.5, 0.5, 0.5\] != 1"):
        ds.load(_scene({"type": kind, "id": "glass", scaled: 0.5}))
    _material({"type": kind, scaled: 1.0})  # 1 is Mitsuba's default: no scaling, accepted


@pytest.mark.parametrize(
    "props, n", [({"int_ior": 1.5, "ext_ior": 1.0}, 1.5), ({"int_ior": "bk7"}, BK7 / AIR)], ids=["1.5", "bk7"]
)
def test_thindielectric_is_the_slab_at_normal_incidence(props, n):
    assert _slab(1.5) == pytest.approx(2 * 0.04 / 1.04)  # R = 0.04 for n = 1.5, and R' = 2R / (1 + R)
    slab = _slab(n)
    _assert_fields(_material({"type": "thindielectric", **props}), kr=slab, kt=1.0 - slab, ior=1.0)


def test_mask_scales_the_nested_phong_and_lets_the_rest_through():
    phong = {"type": "phong", "diffuse_reflectance": _rgb((0.4, 0.2, 0.6)), "specular_reflectance": _rgb(0.2),
             "ambient_reflectance": _rgb(0.1), "exponent": 30.0, "form": "modified"}
    m = _material({"type": "mask", "opacity": 0.25, "material": phong})
    _assert_fields(m, kd=(0.1, 0.05, 0.15), ks=0.05, ka=0.025, n=30.0, kt=0.75)
    assert m.form == "modified"


def test_mask_over_a_mirror_a_thin_slab_and_a_mask():
    _assert_fields(_material({"type": "mask", "opacity": 0.25, "material": {"type": "conductor", "specular_reflectance": 0.8}}),
                   kr=0.2, kt=0.75)
    slab = _slab(1.5)
    thin = {"type": "thindielectric", "int_ior": 1.5, "ext_ior": 1.0}
    _assert_fields(_material({"type": "mask", "opacity": 0.25, "material": thin}),
                   kr=0.25 * slab, kt=0.75 + 0.25 * (1.0 - slab))
    inner = {"type": "mask", "opacity": 0.5, "material": {"type": "diffuse", "reflectance": 0.8}}
    _assert_fields(_material({"type": "mask", "opacity": 0.5, "material": inner}), kd=0.2, ka=0.2, kt=0.5 + 0.5 * 0.5)


def test_mask_refusals_name_the_plugins():
    with pytest.raises(ValueError, match=r"bsdf type 'dielectric' \(id 'glass'.*inside bsdf type 'mask' \(id 'veil'"):
        ds.load(_scene({"type": "mask", "id": "veil", "opacity": 0.5, "material": {"type": "dielectric", "id": "glass"}}))
    with pytest.raises(ValueError, match=r"textured opacity.*texture type 'checkerboard'.*'veil'"):
        ds.load(_scene({"type": "mask", "id": "veil", "opacity": {"type": "checkerboard"}, "material": {"type": "diffuse"}}))
    with pytest.raises(ValueError, match=r"bsdf type 'mask' \(id 'veil'.*opacity \[0.25, 0.5, 0.75\] is not one number"):
        ds.load(_scene({"type": "mask", "id": "veil", "opacity": _rgb((0.25, 0.5, 0.75)), "material": {"type": "diffuse"}}))


def test_twosided_is_its_front_with_one_warning():
    """Two shapes share one twosided diffuse: each gets the diffuse, and one warning names the twosided BSDF."""
    both = {"type": "twosided", "id": "both", "material": {"type": "diffuse", "reflectance": _rgb(0.3)}}
    d = {"type": "scene", "both": both, **_scene({"type": "ref", "id": "both"})}
    d["box"] = {"type": "cube", "bsdf": {"type": "ref", "id": "both"}, "to_world": _T(translate((3.0, 0.0, 0.0)))}
    with pytest.warns(UserWarning, match=r"1 twosided BSDF read as the front side only.*black.*'twosided' \(id 'both'") as got:
        scene = ds.load(d)
    assert len(got) == 1
    for s in scene.shapes:
        _assert_fields(s.material, kd=0.3, ka=0.3)


def test_twosided_with_two_sides_says_the_back_is_ignored():
    bsdf = {"type": "twosided", "id": "card", "front": {"type": "conductor"}, "back": {"type": "diffuse", "id": "paper"}}
    with pytest.warns(UserWarning, match=r"'twosided' \(id 'card'.*its back side, bsdf type 'diffuse' \(id 'paper'.*ignored"):
        (ball,) = ds.load(_scene(bsdf)).shapes
    _assert_fields(ball.material, kr=1.0)


@pytest.mark.parametrize("kind", ["roughconductor", "roughdielectric", "plastic"])
def test_other_bsdfs_stay_refused_by_name(kind):
    with pytest.raises(ValueError, match=rf"unsupported bsdf type '{kind}' \(id 'other'.*'ball'"):
        ds.load(_scene({"type": kind, "id": "other"}))


# --------------------------------------------------------------------------- the way back


def _export(bsdf):
    """``to_mitsuba`` of the loaded sphere scene, in scalar_rgb: (the loaded scene, its dict)."""
    scene = _load(_scene(bsdf, center=[0.25, -0.5, 0.0], radius=0.75))
    return scene, ds.mitsuba.to_mitsuba(scene, variant="scalar_rgb")


ROUND_TRIPS = {
    "mirror": ({"type": "conductor", "specular_reflectance": _rgb((0.9, 0.6, 0.3))}, "conductor"),
    "bk7": ({"type": "dielectric", "int_ior": "bk7"}, "dielectric"),
    "water": ({"type": "dielectric", "int_ior": "water", "ext_ior": 1.0}, "dielectric"),
    "thin slab": ({"type": "thindielectric", "int_ior": 1.5, "ext_ior": 1.0}, "mask"),
    "masked phong": ({"type": "mask", "opacity": 0.3, "material": {
        "type": "phong", "diffuse_reflectance": _rgb((0.4, 0.2, 0.6)), "specular_reflectance": _rgb(0.2),
        "exponent": 30.0, "form": "blinn"}}, "mask"),
    "masked mirror": ({"type": "mask", "opacity": 0.3, "material": {"type": "conductor"}}, "mask"),
    "masked diffuse": ({"type": "mask", "opacity": 0.6, "material": {"type": "diffuse", "reflectance": 0.5}}, "mask"),
    "invisible": ({"type": "mask", "opacity": 0.0, "material": {"type": "diffuse"}}, "mask"),
}


@pytest.mark.parametrize("case", list(ROUND_TRIPS))
def test_export_then_load_gives_the_fields_back(case):
    bsdf, written = ROUND_TRIPS[case]
    scene, d = _export(bsdf)
    assert d["ball"]["type"] == "sphere" and d["ball"]["bsdf"]["type"] == written
    (ball,) = scene.shapes
    (back,) = _load(d).shapes
    m, b = ball.material, back.material
    assert (b.fresnel, b.form) == (m.fresnel, m.form)
    for name in FIELDS:
        np.testing.assert_allclose(np.asarray(getattr(b, name)), np.asarray(getattr(m, name)), rtol=RTOL, atol=ATOL, err_msg=name)
    np.testing.assert_array_equal(back.sphere[0], (0.25, -0.5, 0.0))
    assert back.sphere[1] == 0.75


def test_an_opaque_sphere_exports_the_tessellation_the_rasterizer_draws():
    scene, d = _export({"type": "diffuse"})
    assert isinstance(d["ball"], mi.Mesh) and d["ball"].face_count() == scene.shapes[0].mesh.num_faces


def test_export_writes_the_analytic_sphere():
    scene, d = _export({"type": "conductor"})
    assert d["ball"]["center"] == [0.25, -0.5, 0.0] and d["ball"]["radius"] == 0.75
    (ball,) = scene.shapes
    # the mesh is the loader's icosphere of that sphere: load tessellates it again the same way
    (back,) = _load(d).shapes
    reference = icosphere((0.25, -0.5, 0.0), 0.75, level=ds.scenes.DEFAULT_SPHERE_LEVEL)
    np.testing.assert_allclose(back.mesh.vertices, reference.vertices, atol=1e-6)
    np.testing.assert_allclose(ball.mesh.vertices, reference.vertices, atol=1e-6)


def test_an_emitting_sphere_keeps_its_mesh():
    """A sphere carrying an area emitter is a MeshAreaLight of its triangles: the export writes those triangles."""
    d = _scene({"type": "diffuse"}, center=[0.0, 0.0, 0.0], radius=0.5)
    d["ball"]["emitter"] = {"type": "area", "radiance": _rgb(2.0)}
    scene = _load(d)
    out = ds.mitsuba.to_mitsuba(scene, variant="scalar_rgb")
    assert isinstance(out["ball"], mi.Mesh)
    assert out["ball"].face_count() == scene.shapes[0].mesh.num_faces


def _sphere_scene(material):
    camera = ds.Camera.look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), fov=30.0, width=8, height=8)
    shape = ds.Shape(icosphere(level=1), material, name="ball", sphere=(np.zeros(3), 1.0))
    return ds.Scene(camera, [shape])


@pytest.mark.parametrize(
    "material, says",
    [
        (dict(kd=0.5, kr=0.5), r"mirror \(kr\) with a diffuse"),
        (dict(kd=0.0, ks=0.0, kt=0.5, fresnel=True, ior=1.5), r"fresnel=True with kt \[0.5, 0.5, 0.5\]"),
        (dict(kd=0.0, ks=0.0, kt=1.0, kr=0.0, ka=0.2, fresnel=True, ior=1.5), r"non-zero ka"),
        (dict(kd=0.0, ks=0.0, kt=0.5, ior=1.5), r"bends rays \(ior 1.5\) with constant kt"),
        (dict(kd=0.2, kt=(0.2, 0.5, 0.5)), r"kt \[0.2, 0.5, 0.5\]; Mitsuba's mask takes one opacity"),
        (dict(kd=0.0, ks=0.0, kr=0.3, fresnel=True, ior=1.5), r"opaque with fresnel=True and kr != 0"),
        (dict(kd=0.2, kt=1.0), r"kt = 1 and reflects as well"),
    ],
    ids=["mirror and diffuse", "fresnel kt 0.5", "fresnel with ambient", "constant bending", "rgb kt", "opaque fresnel mirror",
         "kt 1 and diffuse"],
)
def test_export_refuses_what_mitsuba_cannot_express_naming_the_shape(material, says):
    scene = _sphere_scene(ds.Phong(**material))
    with pytest.raises(ValueError, match=rf"scene.shapes\[0\].material \(shape 'ball'\).*{says}"):
        ds.mitsuba.to_mitsuba(scene, variant="scalar_rgb")
