"""The geometry stage's two back-ends give the same G-buffer and the same shadows; ``auto`` picks by size.

References: the JAX back-end (float64 rasterizer, brute-force shadow rays) and
the Mitsuba/Dr.Jit back-end (BVH ray casting) are independent implementations
of the same queries, so each is the other's reference here;
``tests/test_drjit_backend.py`` checks each against closed forms.
Tolerances: face choices may differ only where a pixel ray passes within
float32 rounding of an edge (none on these scenes); the Mitsuba back-end
recomputes t and barycentrics of its face in float64, so where the faces agree
positions agree to ~1e-12.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import diffshade as ds
from diffshade.visibility import _gbuffer as visibility
from diffshade.visibility import gbuffer, scene_geometry


def _scene(width=48, height=40):
    floor = ds.geometry.rectangle(
        ds.geometry.translate((0, -1, 0)) @ ds.geometry.rotate((1, 0, 0), -90) @ ds.geometry.scale(3.0), resolution=4
    )
    cam = ds.Camera.look_at((0.5, 1.5, 4.0), (0.0, -0.3, 0.0), fov=45.0, width=width, height=height)
    lights = [
        ds.PointLight((2.0, 3.0, 2.0), 20.0),
        ds.DirectionalLight((-1.0, -2.0, -0.5), 0.5),
        ds.AreaLight.from_to_world(ds.geometry.look_at_matrix((-1.0, 2.5, 1.0), (0, -1, 0), (0, 1, 0)) @ ds.geometry.scale(0.5),
                                   intensity=5.0, samples=4),
    ]
    shapes = [
        ds.Shape(ds.geometry.icosphere(level=3), ds.Phong(kd=0.5, ks=0.3, n=20.0), name="ball"),
        ds.Shape(floor, ds.lambertian(0.6), name="floor"),
    ]
    return ds.Scene(cam, shapes, lights)


def test_gbuffers_agree():
    scene = _scene()
    geometry = scene_geometry(scene.shapes)
    a = gbuffer(scene.camera, geometry, backend="jax")
    b = gbuffer(scene.camera, geometry, backend="mitsuba")
    np.testing.assert_array_equal(np.asarray(a.face_id), np.asarray(b.face_id))
    for field in ("position", "barycentric", "depth", "shading_normal", "view_dir"):
        np.testing.assert_allclose(np.asarray(getattr(a, field)), np.asarray(getattr(b, field)), atol=1e-10, err_msg=field)


def test_renders_with_shadows_agree_across_backends():
    scene = _scene()
    images = {
        (p, s): np.asarray(ds.render(scene, backend=p, shadow_backend=s)) for p, s in (("jax", "jax"), ("mitsuba", "mitsuba"))
    }
    a, b = images[("jax", "jax")], images[("mitsuba", "mitsuba")]
    assert "shadows" in scene.effects
    # shadow answers may differ only for blockers within ~1e-4 of a ray's end (the two
    # back-ends' end margins): none here, so the images are equal to rounding
    np.testing.assert_allclose(a, b, rtol=1e-9, atol=1e-12)
    assert (a.sum(-1) == 0).sum() < a.shape[0] * a.shape[1]  # not all black


def test_auto_picks_by_size(monkeypatch):
    scene = _scene(16, 12)
    geometry = scene_geometry(scene.shapes)
    calls = []
    from diffshade.visibility import _raster
    from diffshade.visibility import _mitsuba as _drjit_backend

    orig_raster, orig_trace = _raster.rasterize, _drjit_backend.trace_primary
    monkeypatch.setattr(_raster, "rasterize", lambda *a, **k: calls.append("jax") or orig_raster(*a, **k))
    monkeypatch.setattr(_drjit_backend, "trace_primary", lambda *a: calls.append("mitsuba") or orig_trace(*a))
    gbuffer(scene.camera, geometry)  # 16 x 12 pixels x ~1300 triangles: far below the limit
    monkeypatch.setattr(visibility, "JAX_PRIMARY_LIMIT", 0.0)
    gbuffer(scene.camera, geometry)
    assert calls == ["jax", "mitsuba"]


def test_auto_falls_back_to_jax_with_a_warning(monkeypatch):
    scene = _scene(16, 12)
    geometry = scene_geometry(scene.shapes)
    from diffshade.visibility import _mitsuba as _drjit_backend

    def broken(*args):
        raise RuntimeError("llvm_ad_rgb unavailable")

    monkeypatch.setattr(_drjit_backend, "trace_primary", broken)
    monkeypatch.setattr(visibility, "JAX_PRIMARY_LIMIT", 0.0)
    with pytest.warns(UserWarning, match="Mitsuba back-end failed.*using the JAX back-end"):
        g = gbuffer(scene.camera, geometry)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ref = gbuffer(scene.camera, geometry, backend="jax")
    np.testing.assert_array_equal(np.asarray(g.face_id), np.asarray(ref.face_id))
    with pytest.raises(RuntimeError, match="unavailable"):
        gbuffer(scene.camera, geometry, backend="mitsuba")  # asked for by name: no silent fallback


def test_unknown_backend_is_named():
    scene = _scene(8, 8)
    with pytest.raises(ValueError, match="backend='optix'"):
        ds.prepare(scene, backend="optix")
    with pytest.raises(ValueError, match="shadow_backend='gpu'"):
        ds.prepare(scene, shadow_backend="gpu")
