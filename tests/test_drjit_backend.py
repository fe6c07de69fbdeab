"""Tests of the Mitsuba/Dr.Jit geometry back-end (``MitsubaBackend``, ``diffshade.visibility._mitsuba``) and of the camera's near/far clip.

References, all independent of the code under test:

1. The JAX rasterizer (``_raster.rasterize``, itself checked against brute-force
   float64 Moller-Trumbore in ``tests/test_raster.py``) on shared scenes: face
   ids, ``t`` and barycentrics, with the float32 tolerances derived below.
2. Closed forms for shadow rays (a plane, the bounding and inscribed balls of a
   sphere mesh) and a brute-force float64 Moller-Trumbore written here.
3. Mitsuba 3 renders (``aov`` integrator, ``llvm_ad_rgb``) for the near clip.

Float32 tolerances. Mitsuba rounds vertices, ray origins and directions to
float32 (relative ``eps32 / 2 = 6e-8``) and intersects in float32. The hit
point is then off by ``~ c eps32 (|o| + t)`` (``o`` the origin: its rounding is
``eps32 |o|``, the direction's rounding moves the point by ``eps32 t``, a few
more roundings in the test itself) and, measured along the ray, that divided by
``cos`` of the angle between the ray and the face normal. So
``|t_mitsuba - t| <= C_T eps32 (|o|_max + t) / cos`` and, since a barycentric
weight changes by ``|dp| / h`` for a point moved by ``dp`` in a triangle of
altitude ``h``, ``|w_mitsuba - w| <= C_T eps32 (|o|_max + t) / (cos h_min)``.
Measured ratios on the scenes below stay under 1.1 (t) and 0.5 (w); ``C_T = 8``
leaves a factor of 7 while staying far below any real disagreement (a wrong
barycentric convention is off by O(1), a wrong clip by the clip distance).
"""

from __future__ import annotations

import mitsuba as mi
import numpy as np
import pytest

from diffshade import geometry
from diffshade.visibility import RAY_EPSILON, MitsubaBackend, rasterize
from diffshade.visibility._mitsuba import _cast_primary, _scene, _scenes, build_scene, trace_primary
from diffshade.scene.camera import Camera


def occluded(origins, directions, tmax, vertices, faces):
    """The Mitsuba back-end's ``occluded`` query over the mesh (what these tests check)."""
    return MitsubaBackend(vertices, faces).occluded(origins, directions, tmax)


EPS32 = float(np.finfo(np.float32).eps)
C_T = 8.0  # see the module docstring


# ----------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------


def _mesh(m):
    return np.asarray(m.vertices), np.asarray(m.faces)


def merge(*meshes):
    vs, fs, offset = [], [], 0
    for v, f in meshes:
        vs.append(np.asarray(v, np.float64))
        fs.append(np.asarray(f, np.int64) + offset)
        offset += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def sphere_and_floor():
    """Icosphere level 4 (5120 faces) on a 8 x 8 floor rectangle at y = -1.2."""
    floor = geometry.rectangle(geometry.translate((0.0, -1.2, 0.0)) @ geometry.rotate((1, 0, 0), -90.0) @ geometry.scale(4.0))
    return merge(_mesh(geometry.icosphere(level=4)), _mesh(floor))


def cube_at_an_angle():
    return _mesh(geometry.box(geometry.rotate((1.0, 1.0, 0.0), 30.0) @ geometry.scale(0.8)))


def with_degenerate_faces():
    """A quad, and in front of it zero-area faces: a repeated vertex, three collinear points, a point."""
    v = np.array(
        [[-1.0, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0],  # the quad at z = 0
         [-0.5, -0.5, 0.5], [0.5, 0.5, 0.5], [0.0, 0.0, 0.5],  # collinear, in front of it
         [0.2, -0.3, 0.7]],
    )  # fmt: skip
    f = np.array([[0, 1, 2], [4, 5, 6], [4, 5, 5], [0, 2, 3], [7, 7, 7], [4, 6, 5]])
    return v, f


FAR = Camera.look_at((0.3, 0.8, 4.0), (0.0, 0.0, 0.0), fov=40.0, width=64, height=64)
SCENES = {
    "sphere-floor-64": (FAR, sphere_and_floor()),
    "sphere-floor-80x48-y": (
        Camera.look_at((0.3, 0.8, 4.0), (0.0, 0.0, 0.0), fov=30.0, fov_axis="y", width=80, height=48),
        sphere_and_floor(),
    ),
    "cube": (Camera.look_at((2.5, 1.5, 3.0), (0.0, 0.0, 0.0), fov=35.0, width=64, height=48), cube_at_an_angle()),
    "degenerate": (Camera.look_at((0.1, 0.2, 3.0), (0.0, 0.0, 0.0), fov=45.0, width=48, height=48), with_degenerate_faces()),
    # 32000 faces a pixel or so wide: many rays near edges, where float32 can choose differently.
    "dense-sphere": (Camera.look_at((0.2, 0.6, 3.0), (0.0, 0.0, 0.0), fov=45.0, width=160, height=160),
                     _mesh(geometry.geodesic_sphere(frequency=40))),
}  # fmt: skip
# Pixels whose face may differ between the back-ends (rays within float32
# rounding of an edge or silhouette, each checked to be one below): measured
# 0 on every scene but dense-sphere (1 of 25600).
MAX_FACE_MISMATCH = {"dense-sphere": 5}


def float32_scale(camera, vertices, faces, face_id, t):
    """``eps32 (|o|_max + t) / cos`` and the face's smallest altitude ``h``, at pixels with ``face_id >= 0``."""
    _, dirs = camera.rays()
    hit = face_id >= 0
    tri = vertices[faces[face_id[hit]]]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area2 = np.linalg.norm(n, axis=1)
    cos = np.abs(np.sum(n * dirs[hit], axis=1)) / area2
    longest = np.max([np.linalg.norm(tri[:, (k + 2) % 3] - tri[:, (k + 1) % 3], axis=1) for k in range(3)], axis=0)
    return EPS32 * (np.max(np.abs(camera.origin)) + t[hit]) / cos, area2 / longest


def moller_trumbore(o, d, vertices, faces):
    """Textbook float64 Moller-Trumbore: ``(u, v, t)`` of rays ``o, d (N, 3)`` against faces, ``(N, F)`` each."""
    o, d = np.broadcast_to(o, d.shape), d
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = v1 - v0, v2 - v0
    p = np.cross(d[:, None, :], e2[None])
    det = np.sum(e1[None] * p, axis=-1)
    s = o[:, None, :] - v0[None]
    q = np.cross(s, e1[None])
    with np.errstate(divide="ignore", invalid="ignore"):
        u = np.sum(s * p, axis=-1) / det
        v = np.sum(d[:, None, :] * q, axis=-1) / det
        t = np.sum(e2[None] * q, axis=-1) / det
    bad = ~np.isfinite(t) | (det == 0)
    return np.where(bad, -1.0, u), np.where(bad, -1.0, v), np.where(bad, np.nan, t)


# ----------------------------------------------------------------------------
# trace_primary vs the JAX rasterizer
# ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(SCENES))
def test_trace_primary_matches_rasterizer(name):
    camera, (vertices, faces) = SCENES[name]
    ours = trace_primary(camera, vertices, faces)
    ref = rasterize(camera, vertices, faces)
    fid, fref = ours.face_id, np.asarray(ref.face_id)
    t_ref, w_ref = np.asarray(ref.t), np.asarray(ref.barycentric)
    assert isinstance(fid, np.ndarray) and fid.dtype == np.int32 and fid.shape == (camera.height, camera.width)
    assert ours.t.dtype == np.float64 and ours.barycentric.dtype == np.float64
    assert np.mean(fref >= 0) > 0.15  # the scene is seen

    differ = fid != fref
    assert differ.sum() <= MAX_FACE_MISMATCH.get(name, 0), f"{differ.sum()} pixels see another face"
    # Every differing pixel is a float32 call: the ray passes within float32
    # rounding of an edge of the face each back-end reports (float64 weights of
    # that face >= -tol), at the same distance where both hit (a shared edge).
    o, dirs = camera.rays()
    for i, j in zip(*np.nonzero(differ)):
        d = dirs[i, j][None]
        for k in (fid[i, j], fref[i, j]):
            if k >= 0:
                u, v, t = (x[0, 0] for x in moller_trumbore(o, d, vertices, faces[[k]]))
                scale, h = float32_scale(camera, vertices, faces, np.array([k]), np.array([t]))
                tol = C_T * scale[0] / h[0]
                assert min(1 - u - v, u, v) >= -tol, f"pixel {(i, j)}: face {k} is not hit, even within float32"
        if fid[i, j] >= 0 and fref[i, j] >= 0:
            np.testing.assert_allclose(ours.t[i, j], t_ref[i, j], rtol=C_T * EPS32 * 10)

    same = ~differ
    hit = same & (fref >= 0)
    # Same face: both compute t and the weights in float64 from the same edge
    # functions (ours in numpy, the rasterizer in XLA), so only float64 rounding
    # differs: t ~ 1e-15 relative, weights ~ 1e-15 / (relative size of the face)
    # (a ~0.05-wide face at distance 4: ~1e-13); 1e-11 leaves a factor of 100.
    np.testing.assert_allclose(ours.t[hit], t_ref[hit], rtol=1e-11)
    np.testing.assert_allclose(ours.barycentric[hit], w_ref[hit], rtol=0, atol=1e-11)
    assert np.all(np.isinf(ours.t[fid < 0])) and np.all(ours.barycentric[fid < 0] == 0)
    assert np.all(ours.barycentric >= 0)
    np.testing.assert_allclose(ours.barycentric[fid >= 0].sum(-1), 1.0, rtol=1e-14)


@pytest.mark.parametrize("name", ["sphere-floor-64", "sphere-floor-80x48-y", "cube", "dense-sphere"])
def test_mitsuba_raw_hits_and_barycentric_convention(name):
    """Mitsuba's own float32 t and prim_uv: within the derived float32 bound, and (1 - u - v, u, v) is the convention."""
    camera, (vertices, faces) = SCENES[name]
    v, f = vertices.astype(np.float64), faces.astype(np.int64)
    prim, t_mi, uv = _cast_primary(camera, v, f)
    ref = rasterize(camera, vertices, faces)
    fref, t_ref, w_ref = np.asarray(ref.face_id), np.asarray(ref.t), np.asarray(ref.barycentric)
    same = (prim == fref) & (fref >= 0)
    assert same.mean() > 0.15
    scale, h = float32_scale(camera, v, f, np.where(same, fref, -1), t_ref)
    assert np.all(np.abs(t_mi[same] - t_ref[same]) <= C_T * scale)
    w_mi = np.stack([1.0 - uv[..., 0] - uv[..., 1], uv[..., 0], uv[..., 1]], axis=-1)[same]
    assert np.all(np.abs(w_mi - w_ref[same]).max(axis=1) <= C_T * scale / h)
    # The other orders are wrong by O(1) somewhere (a check that the test can tell them apart).
    assert np.abs(np.stack([uv[..., 0], uv[..., 1], 1.0 - uv[..., 0] - uv[..., 1]], -1)[same] - w_ref[same]).max() > 0.1


def test_degenerate_faces_are_never_hit():
    """Zero-area faces have no interior: neither back-end reports them, and the quad behind is seen."""
    camera, (vertices, faces) = SCENES["degenerate"]
    for frags in (trace_primary(camera, vertices, faces), rasterize(camera, vertices, faces)):
        fid = np.asarray(frags.face_id)
        assert set(np.unique(fid)) <= {-1, 0, 3}
        # The quad spans |x|, |y| <= 1 at z = 0: which pixel rays hit it, from the closed form.
        o, dirs = camera.rays()
        t = -o[2] / dirs[..., 2]
        p = o + t[..., None] * dirs
        inside = (np.abs(p[..., 0]) < 1) & (np.abs(p[..., 1]) < 1)
        margin = (np.abs(np.abs(p[..., 0]) - 1) > 1e-6) & (np.abs(np.abs(p[..., 1]) - 1) > 1e-6)
        np.testing.assert_array_equal((fid >= 0)[margin], inside[margin])
        np.testing.assert_allclose(np.asarray(frags.t)[inside], t[inside], rtol=1e-12)
    # Only degenerate faces: all misses, no crash.
    frags = trace_primary(camera, vertices, faces[[1, 2, 4, 5]])
    assert np.all(frags.face_id == -1) and np.all(np.isinf(frags.t))
    assert not occluded(np.zeros((1, 3)) + [0.1, 0.0, 2.0], [[0.0, 0.0, -1.0]], np.inf, vertices, faces[[1, 2, 4, 5]])[0]


def test_empty_mesh():
    frags = trace_primary(FAR, np.zeros((0, 3)), np.zeros((0, 3), np.int64))
    assert np.all(frags.face_id == -1) and np.all(np.isinf(frags.t)) and np.all(frags.barycentric == 0)
    assert not occluded(np.zeros((2, 3)), np.eye(3)[:2], 1.0, np.zeros((3, 3)), []).any()


# ----------------------------------------------------------------------------
# Near / far clip: both back-ends and a Mitsuba render
# ----------------------------------------------------------------------------


def facing_quad(camera, depth, half=50.0):
    """A quad perpendicular to the view axis at ``depth``, far wider than the view."""
    o, left, up, fwd = (np.asarray(x) for x in (camera.origin, camera.left, camera.up, camera.direction))
    c = o + depth * fwd
    v = np.stack([c - half * left - half * up, c + half * left - half * up, c + half * left + half * up, c - half * left + half * up])
    return v, np.array([[0, 1, 2], [0, 2, 3]])


def mitsuba_depth_render(camera, vertices, faces):
    """Depth along the view axis of what Mitsuba's ``perspective`` sensor sees per pixel (0: nothing), ``(H, W)``.

    The ``aov`` integrator's ``position`` output, one sample per pixel: the
    scenes here are planes facing the camera, so the depth does not depend on
    where in the pixel the sample falls.
    """
    import mitsuba as mi  # noqa: PLC0415

    previous = mi.variant()
    mi.set_variant("llvm_ad_rgb")
    try:
        to_world = np.eye(4)
        to_world[:3, 0], to_world[:3, 1], to_world[:3, 2], to_world[:3, 3] = (
            camera.left, camera.up, camera.direction, camera.origin
        )  # fmt: skip
        mesh = mi.Mesh("m", vertex_count=len(vertices), face_count=len(faces))
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
        params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
        params.update()
        scene = mi.load_dict({
            "type": "scene",
            "integrator": {"type": "aov", "aovs": "p:position"},
            "sensor": {
                "type": "perspective", "fov": 2.0 * np.degrees(np.arctan(camera.tan_half_fov_x)), "fov_axis": "x",
                "near_clip": camera.near_clip, "far_clip": camera.far_clip,
                "to_world": mi.ScalarTransform4f(to_world.tolist()),
                "film": {"type": "hdrfilm", "width": camera.width, "height": camera.height, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": 1},
            },
            "mesh": mesh,
        })  # fmt: skip
        img = np.array(mi.render(scene, spp=1))
    finally:
        if previous is not None:
            mi.set_variant(previous)
    p = img[..., :3]  # the position AOV (0 where nothing is hit)
    depth = (p - np.asarray(camera.origin)) @ np.asarray(camera.direction)
    return np.where(np.any(p != 0, axis=-1), depth, 0.0)


@pytest.mark.parametrize("near_clip", [1e-2, 0.3])
def test_near_clip_hides_nearer_surfaces_in_both_back_ends_and_mitsuba(near_clip):
    camera = Camera.look_at((0.3, 0.8, 4.0), (0.0, 0.0, 0.0), fov=40.0, width=16, height=12, near_clip=near_clip)
    back = facing_quad(camera, 2.0)
    for factor, visible in ((0.9, False), (1.1, True)):
        depth = factor * near_clip  # 10% either side of the near plane: far beyond float32 rounding (1e-7 |o|)
        vertices, faces = merge(facing_quad(camera, depth), back)
        expected_depth = depth if visible else 2.0
        for frags in (trace_primary(camera, vertices, faces), rasterize(camera, vertices, faces)):
            np.testing.assert_array_equal(np.asarray(frags.face_id) < 2, visible)  # faces 0, 1: the near quad
            _, dirs = camera.rays()
            np.testing.assert_allclose(np.asarray(frags.t) * (dirs @ np.asarray(camera.direction)), expected_depth, rtol=1e-9)
        # Mitsuba's float32 position of a hit ~4 from the origin: ~1e-6 absolute.
        np.testing.assert_allclose(mitsuba_depth_render(camera, vertices, faces), expected_depth, rtol=0, atol=1e-5)


def test_far_clip_hides_farther_surfaces():
    camera = Camera.look_at((0.3, 0.8, 4.0), (0.0, 0.0, 0.0), fov=40.0, width=16, height=12, far_clip=5.0)
    for depth, visible in ((4.9, True), (5.1, False)):
        vertices, faces = facing_quad(camera, depth)
        for frags in (trace_primary(camera, vertices, faces), rasterize(camera, vertices, faces)):
            np.testing.assert_array_equal(np.asarray(frags.face_id) >= 0, visible)
        np.testing.assert_allclose(mitsuba_depth_render(camera, vertices, faces), depth if visible else 0.0, rtol=0, atol=1e-5)


def test_near_clip_cuts_a_tilted_plane_where_its_depth_crosses_it():
    """A floor through the near plane: visible exactly where the hit's depth is >= near_clip (closed form)."""
    camera = Camera.look_at((0.0, 0.2, 0.0), (0.0, -0.6, -1.0), fov=70.0, width=40, height=30, near_clip=0.5)
    vertices, faces = np.array([[-9.0, 0, 9], [9, 0, 9], [9, 0, -9], [-9, 0, -9]]), np.array([[0, 1, 2], [0, 2, 3]])
    o, dirs = camera.rays()
    with np.errstate(divide="ignore"):
        t = np.where(dirs[..., 1] < 0, -o[1] / dirs[..., 1], np.inf)
    depth = t * (dirs @ np.asarray(camera.direction))
    p = o + np.where(np.isfinite(t), t, 0)[..., None] * dirs
    on_floor = np.isfinite(t) & np.all(np.abs(p[..., [0, 2]]) < 9, axis=-1)
    seen = on_floor & (depth >= 0.5)
    assert 0.1 < seen.mean() < 0.9 and (on_floor & ~seen).mean() > 0.1  # both sides of the cut are in view
    clear = np.abs(depth - 0.5) > 1e-5  # float32 rounding at the cut itself
    for frags in (trace_primary(camera, vertices, faces), rasterize(camera, vertices, faces)):
        np.testing.assert_array_equal((np.asarray(frags.face_id) >= 0)[clear], seen[clear])


def test_camera_clip_fields_are_validated_and_kept():
    cam = Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), near_clip=0.2, far_clip=50.0, width=8, height=6)
    assert (cam.near_clip, cam.far_clip) == (0.2, 50.0)
    fine = cam.with_film(16, 12)
    assert (fine.near_clip, fine.far_clip) == (0.2, 50.0)
    m = geometry.look_at_matrix((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    assert Camera.from_to_world(m, near_clip=0.5).near_clip == 0.5
    assert (Camera.look_at((0, 0, 3), (0, 0, 0)).near_clip, Camera.look_at((0, 0, 3), (0, 0, 0)).far_clip) == (1e-2, 1e4)
    # clip_range is the depth interval over d . dir.
    _, dirs = cam.rays()
    t_near, t_far = cam.clip_range()
    np.testing.assert_allclose(t_near * (dirs @ np.asarray(cam.direction)), 0.2, rtol=1e-14)
    np.testing.assert_allclose(t_far * (dirs @ np.asarray(cam.direction)), 50.0, rtol=1e-14)
    for bad in ({"near_clip": 0.0}, {"near_clip": -1.0}, {"near_clip": 2.0, "far_clip": 1.0},
                {"far_clip": np.inf}, {"near_clip": np.nan}, {"near_clip": "a"}):  # fmt: skip
        with pytest.raises(ValueError, match="near_clip|far_clip"):
            Camera.look_at((0, 0, 3), (0, 0, 0), **bad)


# ----------------------------------------------------------------------------
# occluded: closed forms
# ----------------------------------------------------------------------------

# Tolerances for where a blocker is: the interval is pulled in by RAY_EPSILON
# (1 + |x|) ~ 9e-5 (1 + |x|) at each end, and Mitsuba's float32 t is good to
# ~1e-6 here; a margin of 1e-3 (relative) on either side of a hit is far beyond both.
MARGIN = 1e-3


def test_occluded_single_triangle_closed_form():
    """A triangle in the plane z = 0 (x > -3, y > -3, x + y < 3): hit at t = z0 / (-d_z) iff that point is inside."""
    vertices, faces = np.array([[-3.0, -3, 0], [6, -3, 0], [-3, 6, 0]]), np.array([[0, 1, 2]])
    rng = np.random.default_rng(1)
    n = 200
    o = np.c_[rng.uniform(-2, 2, (n, 2)), rng.uniform(0.5, 3.0, n)]
    d = rng.normal(size=(n, 3))
    d[:, 2] = -np.abs(d[:, 2]) - 0.3  # downwards, so it meets the plane
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    t_hit = o[:, 2] / -d[:, 2]
    p = o + t_hit[:, None] * d
    inside = (p[:, 0] > -3 + 1e-3) & (p[:, 1] > -3 + 1e-3) & (p[:, 0] + p[:, 1] < 3 - 1e-3)
    outside = (p[:, 0] < -3 - 1e-3) | (p[:, 1] < -3 - 1e-3) | (p[:, 0] + p[:, 1] > 3 + 1e-3)
    assert inside.sum() > 50 and outside.sum() > 20
    np.testing.assert_array_equal(occluded(o, d, np.inf, vertices, faces)[inside | outside], inside[inside | outside])
    before = occluded(o, d, t_hit * (1 - MARGIN), vertices, faces)
    after = occluded(o, d, t_hit * (1 + MARGIN), vertices, faces)
    assert not before.any()
    np.testing.assert_array_equal(after[inside | outside], inside[inside | outside])
    # Pointing up (away from the plane): never occluded.
    assert not occluded(o, d * [1, 1, -1], np.inf, vertices, faces).any()
    # Starting on the plane (inside the triangle), leaving it on either side at
    # >= 5 degrees from the plane: no self-hit; tmax = 0 is an empty interval.
    on = np.c_[rng.uniform(-2.5, 1.0, (n, 2)), np.zeros(n)]
    up = rng.normal(size=(n, 3))
    up[:, 2] = np.abs(up[:, 2]) + np.tan(np.radians(5)) * np.linalg.norm(up[:, :2], axis=1)
    up /= np.linalg.norm(up, axis=1, keepdims=True)
    assert not occluded(on, up, np.inf, vertices, faces).any()
    assert not occluded(on, up * [1, 1, -1], np.inf, vertices, faces).any()
    assert not occluded(o, d, 0.0, vertices, faces).any()


def test_occluded_sphere_mesh_bounding_balls():
    """A unit icosphere's mesh lies between its inscribed ball (radius r_in) and the unit ball.

    So a ray whose line passes farther than 1 from the centre misses; one
    passing nearer than r_in hits, the first time somewhere in
    ``[t_ball(1), t_ball(r_in)]``: occluded for tmax beyond, not before.
    """
    vertices, faces = _mesh(geometry.icosphere(level=3))
    tri = vertices[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    r_in = np.min(np.abs(np.sum(n * tri[:, 0], 1)) / np.linalg.norm(n, axis=1))
    assert 0.98 < r_in < 1.0
    rng = np.random.default_rng(2)
    N = 400
    o = rng.normal(size=(N, 3))
    o *= rng.uniform(1.5, 4.0, (N, 1)) / np.linalg.norm(o, axis=1, keepdims=True)
    aim = rng.normal(size=(N, 3)) * rng.uniform(0, 1.0, (N, 1))  # points near the centre
    d = aim - o
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    b = np.sum(o * d, 1)
    dist2 = np.sum(o * o, 1) - b**2  # squared distance of the line from the centre
    miss = dist2 > 1.0 + 1e-4
    hit = (dist2 < r_in**2 - 1e-4) & (b < 0)  # the ball is ahead (|o| > 1.5: b < 0 if it is hit at all)
    assert miss.sum() > 50 and hit.sum() > 150
    t_outer = -b[hit] - np.sqrt(1.0 - dist2[hit])  # first hit of the unit sphere
    t_inner = -b[hit] - np.sqrt(r_in**2 - dist2[hit])  # first hit of the inscribed ball
    assert not occluded(o[miss], d[miss], np.inf, vertices, faces).any()
    assert occluded(o[hit], d[hit], np.inf, vertices, faces).all()
    assert not occluded(o[hit], d[hit], t_outer * (1 - MARGIN), vertices, faces).any()
    assert occluded(o[hit], d[hit], t_inner * (1 + MARGIN), vertices, faces).all()
    # From points on the mesh: outward (within 80 degrees of the face normal)
    # nothing is in the way of a convex mesh; inward (within 60 degrees of the
    # inward normal) the far side is.
    k = rng.integers(0, len(faces), N)
    w = rng.dirichlet((2.0, 2.0, 2.0), N)
    p = np.einsum("nk,nkc->nc", w, tri[k])
    nk = n[k] / np.linalg.norm(n[k], axis=1, keepdims=True)
    tangent = np.cross(nk, rng.normal(size=(N, 3)))
    tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
    angle = np.radians(rng.uniform(0, 80, (N, 1)))
    assert not occluded(p, np.cos(angle) * nk + np.sin(angle) * tangent, np.inf, vertices, faces).any()
    angle = np.radians(rng.uniform(0, 60, (N, 1)))
    assert occluded(p, -np.cos(angle) * nk + np.sin(angle) * tangent, np.inf, vertices, faces).all()
    # Between two points on the mesh (a light sample on a surface), tmax their
    # exact distance: the chord of a convex mesh crosses no face, and neither
    # end's own face counts as a blocker.
    k2 = rng.integers(0, len(faces), N)
    q = np.einsum("nk,nkc->nc", rng.dirichlet((2.0, 2.0, 2.0), N), tri[k2])
    chord = q - p
    dist = np.linalg.norm(chord, axis=1)
    far = dist > 0.2  # not two points on one face
    assert far.sum() > 300
    assert not occluded(p[far], chord[far] / dist[far, None], dist[far], vertices, faces).any()
    # ... and beyond the end point the ray leaves through that face: occluded.
    assert occluded(p[far], chord[far] / dist[far, None], dist[far] * (1 + MARGIN) + 1e-3, vertices, faces).all()


def test_occluded_matches_brute_force_moller_trumbore():
    """Random rays against a random small mesh: the float64 reference, except where it is a float32 call."""
    rng = np.random.default_rng(3)
    F = 60
    centre = rng.uniform(-1, 1, (F, 1, 3))
    vertices = (centre + 0.4 * rng.normal(size=(F, 3, 3))).reshape(-1, 3)
    faces = np.arange(3 * F).reshape(F, 3)
    N = 3000
    o = rng.uniform(-1.5, 1.5, (N, 3))
    d = rng.normal(size=(N, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmax = np.where(rng.uniform(size=N) < 0.2, np.inf, rng.uniform(0.0, 3.0, N))
    ours = occluded(o, d, tmax, vertices, faces)

    u, v, t = moller_trumbore(o, d, vertices, faces)
    wmin = np.minimum(np.minimum(u, v), 1 - u - v)
    eps0 = RAY_EPSILON * (1 + np.max(np.abs(o), axis=1))[:, None]
    with np.errstate(invalid="ignore"):
        end = o + np.where(np.isfinite(tmax), tmax, 0)[:, None] * d
    eps1 = np.where(np.isfinite(tmax), RAY_EPSILON * (1 + np.max(np.abs(end), axis=1)), 0)[:, None]
    # Float32 margins: weights to 1e-5 (~100 eps32 x size 3 / altitude 0.03 of
    # thin random faces), t to 1e-5 on top of the end offsets.
    tol_w, tol_t = 1e-5, 1e-5
    certain = (wmin > tol_w) & (t > eps0 + tol_t) & (t < tmax[:, None] - eps1 - tol_t)
    possible = (wmin > -tol_w) & (t > eps0 - tol_t) & (t < tmax[:, None] - eps1 + tol_t)
    sure_hit, sure_miss = certain.any(1), ~possible.any(1)
    assert sure_hit.sum() > 500 and sure_miss.sum() > 500
    assert (~sure_hit & ~sure_miss).sum() <= 10  # rays that are float32 calls: few
    np.testing.assert_array_equal(ours[sure_hit], True)
    np.testing.assert_array_equal(ours[sure_miss], False)
    # The reference without the end offsets agrees too (they are far below the sampling).
    plain = (wmin >= 0) & (t > 0) & (t < tmax[:, None])
    assert np.sum(plain.any(1) != ours) <= 10


# ----------------------------------------------------------------------------
# Caching, variants, errors
# ----------------------------------------------------------------------------


def test_scene_cache_follows_the_mesh_contents():
    """Same contents: one BVH; the arrays edited in place: a new one (a stale BVH would answer for the old mesh)."""
    vertices, faces = np.array([[-1.0, -1, 0], [1, -1, 0], [0, 1, 0]]), np.array([[0, 1, 2]])
    o, d = np.array([[0.0, 0.0, 1.0]]), np.array([[0.0, 0.0, -1.0]])
    assert occluded(o, d, 2.0, vertices, faces)[0]
    build_scene(vertices, faces)
    key_count = len(_scenes)
    import mitsuba as mi  # noqa: PLC0415

    prev = mi.variant()
    mi.set_variant("llvm_ad_rgb")
    try:
        assert _scene(mi, vertices.copy(), faces.copy()) is _scene(mi, vertices, faces)
    finally:
        if prev is not None:
            mi.set_variant(prev)
    assert len(_scenes) == key_count
    vertices += [5.0, 0.0, 0.0]  # in place: same array object, moved away from the ray
    assert not occluded(o, d, 2.0, vertices, faces)[0]


def test_caller_variant_is_restored(mitsuba_scalar):
    vertices, faces = cube_at_an_angle()
    occluded(np.array([[0.0, 0, 3]]), np.array([[0.0, 0, -1]]), np.inf, vertices, faces)
    trace_primary(SCENES["cube"][0], vertices, faces)
    assert mi.variant() == "scalar_rgb"


@pytest.mark.parametrize(
    "kwargs,match",
    [
        ({"origins": np.zeros((2, 2))}, r"origins must have shape \(N, 3\)"),
        ({"directions": np.zeros((3, 3))}, "directions must have the origins' shape"),
        ({"directions": np.array([[0.0, 0, 2], [0, 0, 1]])}, r"unit vectors; ray 0 has \|d\| = 2"),
        ({"directions": np.array([[0.0, 0, 1], [0, np.nan, 1]])}, "directions must be finite; ray 1"),
        ({"tmax": np.array([1.0, -1.0])}, "tmax must be >= 0.*ray 1"),
        ({"tmax": np.array([1.0, np.nan])}, "tmax must be >= 0.*ray 1"),
        ({"tmax": np.ones(3)}, r"tmax must be a scalar or have shape \(2,\)"),
        ({"faces": np.array([[0, 1, 3]])}, "face index 3 out of range"),
        ({"faces": np.array([[0.0, 1, 2]])}, "faces must be an integer array"),
        ({"vertices": np.array([[0.0, 0, 0], [1, 0, 0], [0, np.inf, 0]])}, "vertices must be finite; vertex 2"),
    ],
)
def test_invalid_input_is_a_clear_error(kwargs, match):
    args = {
        "origins": np.zeros((2, 3)),
        "directions": np.array([[0.0, 0, 1], [0, 0, 1]]),
        "tmax": 1.0,
        "vertices": np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]),
        "faces": np.array([[0, 1, 2]]),
    } | kwargs
    with pytest.raises(ValueError, match=match):
        occluded(**args)


def test_trace_primary_invalid_mesh_is_a_clear_error():
    with pytest.raises(ValueError, match=r"trace_primary: vertices must have shape \(V, 3\)"):
        trace_primary(FAR, np.zeros((3, 2)), [[0, 1, 2]])
    with pytest.raises(ValueError, match="trace_primary: face index -1 out of range"):
        trace_primary(FAR, np.zeros((3, 3)), [[0, -1, 2]])
