"""The ray-query interface: both back-ends answer primary, closest_hit and occluded alike; ``auto`` picks by size.

References: the JAX back-end (float64 rasterizer, brute-force kernel) and the
Mitsuba/Dr.Jit back-end (BVH ray casting) are independent implementations of
the same queries, so each is the other's reference here, and both are checked
against closed forms: ray/plane hits for primary rays, the slab test of an
axis-aligned box for closest_hit and occluded (``tests/test_drjit_backend.py``
and ``tests/test_raster.py`` check each further).
Tolerances: face choices may differ only where a pixel ray passes within
float32 rounding of an edge (none on these scenes); the Mitsuba back-end
recomputes t and barycentrics of its face in float64, so where the faces agree
positions agree to ~1e-12.
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.shading import local_illumination
from diffshade.visibility import _backends, _mitsuba
from diffshade.visibility import JaxBackend, MitsubaBackend, gbuffer, ray_backend, scene_geometry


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
        (p, s): np.asarray(ds.render(scene, backend=p, shadow_backend=s, supersample=1)) for p, s in (("jax", "jax"), ("mitsuba", "mitsuba"))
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
    for cls in (JaxBackend, MitsubaBackend):
        orig = cls.primary
        monkeypatch.setattr(cls, "primary", lambda self, cam, pixels=None, orig=orig: calls.append(self.name) or orig(self, cam, pixels))
    gbuffer(scene.camera, geometry)  # 16 x 12 pixels x ~1300 triangles: far below the limit
    monkeypatch.setattr(_backends, "JAX_PRIMARY_LIMIT", 0.0)
    gbuffer(scene.camera, geometry)
    assert calls == ["jax", "mitsuba"]
    mesh = (geometry.vertices, geometry.faces)
    assert type(ray_backend("auto", *mesh, work=_backends.JAX_RAY_LIMIT, query="closest_hit")) is JaxBackend
    assert type(ray_backend("auto", *mesh, work=2 * _backends.JAX_RAY_LIMIT, query="closest_hit")) is MitsubaBackend
    with pytest.raises(ValueError, match="unknown ray query 'any_hit'"):
        ray_backend("jax", *mesh, work=1.0, query="any_hit")


def test_auto_falls_back_to_jax_with_a_warning(monkeypatch):
    scene = _scene(16, 12)
    geometry = scene_geometry(scene.shapes)

    def broken(*args):
        raise RuntimeError("llvm_ad_rgb unavailable")

    monkeypatch.setattr(_mitsuba, "mesh_scene", broken)
    monkeypatch.setattr(_backends, "JAX_PRIMARY_LIMIT", 0.0)
    with pytest.warns(UserWarning, match="Mitsuba back-end failed.*using the JAX back-end"):
        g = gbuffer(scene.camera, geometry)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ref = gbuffer(scene.camera, geometry, backend="jax")
    np.testing.assert_array_equal(np.asarray(g.face_id), np.asarray(ref.face_id))
    with pytest.raises(RuntimeError, match="unavailable"):
        gbuffer(scene.camera, geometry, backend="mitsuba")  # asked for by name: no silent fallback


# ---------------------------------------------------------------------------
# Both back-ends against closed forms, query by query
# ---------------------------------------------------------------------------
BACKENDS = (JaxBackend, MitsubaBackend)


def test_primary_both_backends_match_the_ray_plane_hit():
    # a tilted 8 x 8-quad plane through (0, -0.5, 0) seen from above: every pixel ray that
    # hits it does so at t = n . (p0 - o) / (n . d), its face is the quad cell the point lies in
    n = np.array([0.0, 1.0, 0.3]) / np.linalg.norm([0.0, 1.0, 0.3])
    plane = ds.geometry.rectangle(
        ds.geometry.translate((0, -0.5, 0)) @ ds.geometry.rotate((1, 0, 0), -90 + np.degrees(np.arctan(0.3)))
        @ ds.geometry.scale(1.5), resolution=8
    )
    cam = ds.Camera.look_at((0.3, 2.0, 3.0), (0.0, -0.5, 0.0), fov=50.0, width=24, height=20)
    origin, dirs = cam.rays(np.float64)
    t_ref = ((np.array([0.0, -0.5, 0.0]) - origin) @ n) / (dirs @ n)
    frags = {cls.name: cls(plane.vertices, plane.faces).primary(cam) for cls in BACKENDS}
    hit = np.asarray(frags["jax"].face_id) >= 0
    assert 0.2 < hit.mean() < 1.0  # the plane's edge is in view
    np.testing.assert_array_equal(np.asarray(frags["jax"].face_id), np.asarray(frags["mitsuba"].face_id))
    for name, fr in frags.items():
        t = np.asarray(fr.t)
        np.testing.assert_allclose(t[hit], t_ref[hit], rtol=1e-12, err_msg=name)  # float64 t in both
        w = np.asarray(fr.barycentric)[hit]
        tri = plane.vertices[plane.faces[np.asarray(fr.face_id)[hit]]]
        q = np.einsum("nk,nkc->nc", w, tri)
        np.testing.assert_allclose(q, origin + t_ref[hit, None] * dirs[hit], atol=1e-12, err_msg=name)


def _box_rays(n, seed):
    """Rays from outside the cube [-1, 1]^3 and the slab test's answer, ambiguous rays left out."""
    rng = np.random.default_rng(seed)
    o = rng.uniform(-3, 3, size=(4 * n, 3))
    o = o[np.abs(o).max(axis=1) > 1.2][:n]
    d = rng.uniform(-1.4, 1.4, size=o.shape) - o  # aimed near the cube: hits and misses
    d /= np.linalg.norm(d, axis=1, keepdims=True)

    def slab(half):
        t1, t2 = (-half - o) / d, (half - o) / d
        return np.minimum(t1, t2).max(axis=1), np.maximum(t1, t2).min(axis=1)

    t_in, t_out = slab(1.0)
    hit = (t_in < t_out) & (t_out > 0)
    q = o + t_in[:, None] * d
    # clear of the cube's edges (1e-4), and misses that also miss a cube grown by 1e-4
    sure_hit = hit & (np.sort(np.abs(q), axis=1)[:, 1] < 1.0 - 1e-4)
    grown_in, grown_out = slab(1.0 + 1e-4)
    sure_miss = ~((grown_in < grown_out) & (grown_out > 0))
    return o, d, t_in, sure_hit, sure_miss


def test_closest_hit_both_backends_match_the_slab_test():
    box = ds.geometry.box()
    o, d, t_ref, sure_hit, sure_miss = _box_rays(400, 11)
    assert sure_hit.sum() > 50 and sure_miss.sum() > 50
    hits = {cls.name: cls(box.vertices, box.faces).closest_hit(o, d) for cls in BACKENDS}
    for name, h in hits.items():
        rtol = 1e-12 if name == "jax" else 1e-5  # Mitsuba casts in float32
        assert np.all(h.face_id[sure_hit] >= 0) and np.all(h.face_id[sure_miss] == -1), name
        assert np.all(np.isinf(h.t[sure_miss])) and not h.barycentric[sure_miss].any(), name
        np.testing.assert_allclose(h.t[sure_hit], t_ref[sure_hit], rtol=rtol, err_msg=name)
        w = h.barycentric[sure_hit]
        assert np.all(w >= 0) and np.allclose(w.sum(axis=1), 1.0), name
        q = np.einsum("nk,nkc->nc", w, box.vertices[box.faces[h.face_id[sure_hit]]])
        np.testing.assert_allclose(q, o[sure_hit] + t_ref[sure_hit, None] * d[sure_hit], atol=30 * rtol, err_msg=name)
    # the same faces: off the cube's edges, and two triangles of one side meet only along its diagonal
    same = hits["jax"].face_id == hits["mitsuba"].face_id
    assert same[sure_hit | sure_miss].mean() > 0.98
    # a tmax short of the hit hides it
    short = JaxBackend(box.vertices, box.faces).closest_hit(o, d, np.where(sure_hit, t_ref * (1 - 1e-3), np.inf))
    assert np.all(short.face_id[sure_hit] == -1)


def test_occluded_both_backends_match_the_slab_test():
    box = ds.geometry.box()
    o, d, t_ref, sure_hit, sure_miss = _box_rays(400, 12)
    for cls in BACKENDS:
        rays = cls(box.vertices, box.faces)
        blocked = rays.occluded(o, d, np.inf)
        assert np.all(blocked[sure_hit]) and not np.any(blocked[sure_miss]), cls.name
        t = np.where(sure_hit, t_ref, 1.0)
        assert not np.any(rays.occluded(o, d, t * (1 - 1e-3))[sure_hit]), cls.name
        # past the hit by more than Mitsuba's end margin RAY_EPSILON (1 + |x|) < 4e-4 here
        assert np.all(rays.occluded(o, d, t * (1 + 1e-3) + 1e-3)[sure_hit]), cls.name
    with pytest.raises(ValueError, match=r"jax occluded: directions must be unit vectors; ray 0"):
        JaxBackend(box.vertices, box.faces).occluded(o[:2], 2 * d[:2], 1.0)


def test_unknown_backend_is_named():
    scene = _scene(8, 8)
    with pytest.raises(ValueError, match="backend='optix'"):
        ds.prepare(scene, backend="optix")
    with pytest.raises(ValueError, match="shadow_backend='gpu'"):
        ds.prepare(scene, shadow_backend="gpu")


# ---------------------------------------------------------------------------
# The shading stage reads V from the G-buffer
# ---------------------------------------------------------------------------
def _reference(scene, renderer, points, normals, eyes):
    """``local_illumination`` at each point with V towards ``eyes`` (N, 3): the model written out, no G-buffer V."""
    p = scene.params
    m = p.materials[0]

    def one(x, n, e):
        return sum(local_illumination(x, n, e, m, p.lights, p.ambient, None, renderer.effects))

    return np.asarray(jax.vmap(one)(points, normals, eyes))


@pytest.mark.parametrize("shading", ["phong", "gouraud", "flat"])
def test_view_direction_from_the_gbuffer_keeps_camera_images(shading):
    # For camera rays the G-buffer's V (-ray direction at a hit; towards GBuffer.eye at the
    # vertices and centroids flat and Gouraud evaluate at) is the direction to the eye, so the
    # image equals the model evaluated with V = normalize(eye - x), to float64 rounding.
    scene = ds.scenes.builtin("sphere", width=12, height=10, level=1)
    renderer = ds.prepare(scene, shading=shading)
    g, geo = renderer.gbuffer, renderer.geometry
    eye = jnp.asarray(scene.camera.origin)
    if shading == "phong":
        x, n = g.position.reshape(-1, 3), g.shading_normal.reshape(-1, 3)
        ref = _reference(scene, renderer, x, n, jnp.broadcast_to(eye, x.shape)).reshape(g.shape + (3,))
    else:
        x, n = (geo.vertices, geo.vertex_normals) if shading == "gouraud" else (geo.face_centroids, geo.face_normals)
        at = _reference(scene, renderer, x, n, jnp.broadcast_to(eye, x.shape))
        fid = np.maximum(np.asarray(g.face_id), 0)
        if shading == "flat":
            ref = at[fid]
        else:
            w = np.asarray(g.barycentric)
            ref = np.einsum("hwk,hwkc->hwc", w, at[np.asarray(geo.faces)[fid]])
    ref = np.where(np.asarray(g.front)[..., None], ref, 0.0)
    np.testing.assert_allclose(np.asarray(renderer(scene.params)), ref, rtol=1e-12, atol=1e-14)


def test_phong_shading_takes_v_from_the_gbuffer_not_the_camera():
    # A G-buffer from other rays (here: each hit seen along its mirror direction, as a
    # secondary ray's G-buffer would be) is shaded with its own V; moving the camera's eye
    # changes nothing.
    scene = ds.scenes.builtin("sphere", width=12, height=10, level=1)
    renderer = ds.prepare(scene)
    g = renderer.gbuffer
    n = g.shading_normal
    v = g.view_dir
    mirrored = 2.0 * jnp.sum(n * v, axis=-1, keepdims=True) * n - v  # the reflection of V about N
    other = eqx.tree_at(lambda r: r.gbuffer.view_dir, renderer, mirrored)
    x = g.position.reshape(-1, 3)
    ref = _reference(scene, renderer, x, n.reshape(-1, 3), x + mirrored.reshape(-1, 3)).reshape(g.shape + (3,))
    ref = np.where(np.asarray(g.front)[..., None], ref, 0.0)
    got = np.asarray(other(scene.params))
    np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-14)
    assert np.abs(got - np.asarray(renderer(scene.params))).max() > 1e-3  # V matters: specular moved
    moved = dataclasses.replace(renderer, eye=renderer.eye + 5.0)
    np.testing.assert_array_equal(np.asarray(moved(scene.params)), np.asarray(renderer(scene.params)))
