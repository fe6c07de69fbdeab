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
