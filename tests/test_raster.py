"""Tests of the tiled z-buffer (``diffshade.visibility._raster``) against independent references.

1. A brute-force reference written here: every pixel ray against every triangle
   with textbook Moller-Trumbore in float64 numpy.
2. Mitsuba 3's own ray casting (``scene.ray_intersect``) on the same rays.
3. Invariants with closed-form answers (empty scene, a triangle behind the
   camera, a view-filling triangle, a ground plane crossing the camera plane, a
   camera inside a closed mesh, rays exactly on shared edges and vertices, exact
   ties), independence of the tile and chunk sizes, and input validation.
"""

from __future__ import annotations

import numpy as np
import pytest

from diffshade import geometry
from diffshade.visibility import T_MIN_REL_EPS, Fragments, rasterize
from diffshade.scene.camera import Camera

# ----------------------------------------------------------------------------
# Scenes
# ----------------------------------------------------------------------------

def geodesic_sphere(n, radius=1.0, centre=(0.0, 0.0, 0.0)):
    """``(vertices, faces)`` of a closed geodesic sphere with ``20 n**2`` faces."""
    mesh = geometry.geodesic_sphere(centre, radius, frequency=n)
    return mesh.vertices, mesh.faces


def quad(corner, e1, e2):
    """Two triangles covering the parallelogram ``corner + [0, 1] e1 + [0, 1] e2``."""
    c, e1, e2 = (np.asarray(x, np.float64) for x in (corner, e1, e2))
    return np.stack([c, c + e1, c + e1 + e2, c + e2]), np.array([[0, 1, 2], [0, 2, 3]])


def merge(*meshes):
    vs, fs, offset = [], [], 0
    for v, f in meshes:
        vs.append(v)
        fs.append(np.asarray(f) + offset)
        offset += len(v)
    return np.concatenate(vs), np.concatenate(fs)


def triangle_soup(rng, camera, n, size_log10=(-1.3, -0.3), depth=(2.0, 8.0)):
    """``n`` random, overlapping triangles in and around the view, of sizes 10**U(size_log10)."""
    o, left, up, fwd = (np.asarray(x) for x in (camera.origin, camera.left, camera.up, camera.direction))
    z = rng.uniform(*depth, n)
    lateral = rng.uniform(-1.2, 1.2, (n, 2)) * z[:, None] * camera.tan_half_fov_x  # a little beyond the view
    centre = o + z[:, None] * fwd + lateral @ np.stack([left, up])
    size = 10.0 ** rng.uniform(*size_log10, n)
    v = centre[:, None, :] + size[:, None, None] * rng.normal(size=(n, 3, 3))
    return v.reshape(-1, 3), np.arange(3 * n).reshape(n, 3)


def tiny_triangles_on_rays(rng, camera, n, size=1e-4):
    """``n`` tiny triangles each centred on a pixel ray, so that they are hit."""
    o, dirs = camera.rays()
    i = rng.integers(0, camera.height, n)
    j = rng.integers(0, camera.width, n)
    centre = o + rng.uniform(1.0, 2.0, n)[:, None] * dirs[i, j]
    ang = np.linspace(0, 2 * np.pi, 4)[:3] + rng.uniform(0, 2 * np.pi, (n, 1))
    local = np.stack([np.cos(ang), np.sin(ang), rng.normal(scale=0.3, size=ang.shape)], axis=-1)
    v = centre[:, None, :] + size * local
    return v.reshape(-1, 3), np.arange(3 * n).reshape(n, 3)


def camera_plane_crossers(rng, camera, n):
    """``n`` triangles wholly behind the camera and ``n`` long thin ones crossing its plane."""
    o, left, up, fwd = (np.asarray(x) for x in (camera.origin, camera.left, camera.up, camera.direction))
    centre = o - rng.uniform(0.5, 3.0, (n, 1)) * fwd + rng.normal(scale=1.5, size=(n, 3))
    behind = centre[:, None, :] + rng.normal(scale=0.7, size=(n, 3, 3))
    behind -= np.maximum(0.0, (behind - o) @ fwd + 0.05)[..., None] * fwd  # every vertex behind the camera
    # One vertex behind the camera, two in front; thin, so that each covers part of the view.
    depth = np.stack([rng.uniform(-3, -0.1, n), rng.uniform(1, 6, n), rng.uniform(1, 6, n)], axis=1)
    lateral = rng.uniform(-1.0, 1.0, (n, 1, 2)) * 2.0 + rng.normal(scale=0.15, size=(n, 3, 2))
    crossing = o + depth[..., None] * fwd + lateral @ np.stack([left, up])
    v = np.concatenate([behind.reshape(-1, 3), crossing.reshape(-1, 3)])
    return v, np.arange(6 * n).reshape(2 * n, 3)


# ----------------------------------------------------------------------------
# Brute-force reference: every ray against every triangle, textbook Moller-Trumbore
# ----------------------------------------------------------------------------


def moller_trumbore(o, dirs, vertices, faces):
    """``(u, v, t, det)`` of every ray ``dirs (N, 3)`` against every face: arrays ``(N, F)``."""
    v0, v1, v2 = (vertices[faces[:, k]] for k in range(3))
    e1, e2 = v1 - v0, v2 - v0
    pvec = np.cross(dirs[:, None, :], e2[None, :, :])
    det = np.einsum("fk,nfk->nf", e1, pvec)
    tvec = o - v0
    qvec = np.cross(tvec, e1)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / det
        u = np.einsum("fk,nfk->nf", tvec, pvec) * inv
        v = (dirs @ qvec.T) * inv
        t = np.sum(e2 * qvec, axis=1)[None, :] * inv
    return u, v, t, det


def reference_check(camera, vertices, faces, frags, *, tol=1e-9, max_ambiguous=0.02, block=256):
    """Compare ``frags`` with brute-force Moller-Trumbore; returns the number of hit pixels.

    A pixel is *ambiguous* when a face other than the reference's winner is hit
    within ``tol`` of its edges and not more than ``tol`` behind the winner (a ray
    through a shared edge, or within rounding of one): there any such face, or a
    miss where the strict reference misses, is accepted. Everywhere else the face
    must be identical. ``t`` and the barycentrics of the face that ``frags``
    reports must equal the reference's for that face to ``tol``.
    """
    o, dirs = camera.rays()
    dirs = dirs.reshape(-1, 3)
    fid = np.asarray(frags.face_id).reshape(-1)
    assert fid.dtype == np.int32
    r = np.max(np.linalg.norm(vertices[faces] - o, axis=-1), axis=1)
    t_min = T_MIN_REL_EPS * np.finfo(np.float64).eps * r[None, :]
    n_ambiguous = 0
    ref = np.zeros((len(fid), 3))  # reference (t, u, v) of the face that frags reports
    for lo in range(0, len(dirs), block):  # rays in blocks: bounded memory
        d, fb = dirs[lo : lo + block], fid[lo : lo + block]
        u, v, t, det = moller_trumbore(o, d, vertices, faces)
        valid = (det != 0) & np.isfinite(t) & (t > t_min)
        strict = valid & (u >= 0) & (v >= 0) & (u + v <= 1)
        loose = valid & (u >= -tol) & (v >= -tol) & (u + v <= 1 + tol)
        t_strict = np.where(strict, t, np.inf)
        t_best = t_strict.min(axis=1)
        best = np.where(np.isfinite(t_best), np.argmin(t_strict, axis=1), -1)  # argmin: the smallest index
        allowed = loose & (t <= t_best[:, None] + tol * np.maximum(1.0, np.abs(t_best[:, None])))
        allowed[np.arange(len(best)), best] |= best >= 0
        ambiguous = (allowed.sum(1) > 1) | ((best < 0) & allowed.any(1))
        n_ambiguous += int(ambiguous.sum())
        np.testing.assert_array_equal(fb[~ambiguous], best[~ambiguous])
        k = np.maximum(fb, 0)
        ok = np.where(fb >= 0, allowed[np.arange(len(fb)), k], best < 0)
        assert np.all(ok), f"pixels {(lo + np.flatnonzero(~ok)).tolist()} report a face the reference does not hit"
        ref[lo : lo + block] = np.stack([t, u, v], axis=-1)[np.arange(len(fb)), k]
    assert n_ambiguous <= max_ambiguous * len(fid), "too many ambiguous pixels: the comparison would say little"

    hit = fid >= 0
    t_ours = np.asarray(frags.t).reshape(-1)
    w_ours = np.asarray(frags.barycentric).reshape(-1, 3)
    assert np.all(np.isinf(t_ours[~hit])) and np.all(w_ours[~hit] == 0)
    np.testing.assert_allclose(t_ours[hit], ref[hit, 0], rtol=tol, atol=tol)
    uu, vv = ref[hit, 1], ref[hit, 2]
    np.testing.assert_allclose(w_ours[hit], np.stack([1 - uu - vv, uu, vv], axis=1), rtol=0, atol=tol)
    return int(hit.sum())


CAM = Camera.look_at((0.4, 0.7, 4.0), (0.0, 0.1, 0.0), (0.1, 1.0, 0.0), fov=50.0, width=40, height=30)


def _scenes():
    rng = np.random.default_rng(20240611)
    sphere = geodesic_sphere(6, 1.1, (0.2, 0.0, -0.3))
    floor = quad((-6.0, -1.2, -6.0), (12.0, 0.0, 0.0), (0.0, 0.0, 12.0))
    yield "soup", CAM, triangle_soup(rng, CAM, 300)
    yield "soup-huge-tiny", CAM, merge(
        triangle_soup(rng, CAM, 150),
        triangle_soup(rng, CAM, 5, size_log10=(1.0, 1.5), depth=(15.0, 25.0)),  # huge, far behind the rest
        tiny_triangles_on_rays(rng, CAM, 40),
    )
    yield "camera-plane", CAM, merge(camera_plane_crossers(rng, CAM, 40), triangle_soup(rng, CAM, 100))
    yield "sphere-floor", CAM, merge(sphere, floor)
    side = Camera.look_at((3.0, 1.0, 1.5), (0.0, 0.0, 0.0), fov=30.0, fov_axis="y", width=37, height=41)
    yield "sphere-soup-side", side, merge(
        sphere, floor, triangle_soup(rng, side, 60), camera_plane_crossers(rng, side, 15)
    )
    # Long tile lists (several work items per tile): a dense sphere inside a soup.
    wide = Camera.look_at((0.5, 0.3, 2.6), (0.0, 0.0, 0.0), fov=60.0, width=48, height=36)
    yield "dense-sphere", wide, merge(triangle_soup(rng, wide, 100, depth=(0.5, 5.0)), geodesic_sphere(16, 1.0))


SCENES = list(_scenes())
SCENE = {name: (camera, mesh) for name, camera, mesh in SCENES}


@pytest.mark.parametrize("name,camera,mesh", SCENES, ids=[s[0] for s in SCENES])
def test_matches_brute_force(name, camera, mesh):
    vertices, faces = mesh
    frags = rasterize(camera, vertices, faces)
    n_hit = reference_check(camera, vertices, faces, frags)
    assert n_hit > 0.1 * camera.width * camera.height  # the scene is actually seen


def test_float32_close_to_float64_reference():
    camera, (vertices, faces) = SCENE["sphere-floor"]
    f64 = rasterize(camera, vertices, faces)
    f32 = rasterize(camera, vertices, faces, dtype=np.float32)
    assert f32.t.dtype == np.float32 and f32.barycentric.dtype == np.float32
    same = np.asarray(f32.face_id) == np.asarray(f64.face_id)
    # float32 differs from float64 only for rays within ~1e-6 of an edge.
    assert same.mean() > 0.99
    hit = same & (np.asarray(f64.face_id) >= 0)
    np.testing.assert_allclose(np.asarray(f32.t)[hit], np.asarray(f64.t)[hit], rtol=1e-5)
    np.testing.assert_allclose(np.asarray(f32.barycentric)[hit], np.asarray(f64.barycentric)[hit], atol=1e-4)


# ----------------------------------------------------------------------------
# Mitsuba 3 ray casting
# ----------------------------------------------------------------------------


def mitsuba_cast(vertices, faces, origin, dirs):
    """Mitsuba's first hits of rays ``(origin, dirs (N, 3))``: ``(t, prim_index, prim_uv (N, 2), p (N, 3))``."""
    mi = pytest.importorskip("mitsuba")
    try:
        mi.set_variant("llvm_ad_rgb")
    except Exception:
        mi.set_variant("scalar_rgb")
    mesh = mi.Mesh("mesh", vertex_count=len(vertices), face_count=len(faces),
                   has_vertex_normals=False, has_vertex_texcoords=False)  # fmt: skip
    params = mi.traverse(mesh)
    params["vertex_positions"] = mi.Float(np.asarray(vertices, np.float32).ravel())
    params["faces"] = mi.UInt32(np.asarray(faces, np.uint32).ravel())
    params.update()
    scene = mi.load_dict({"type": "scene", "mesh": mesh})
    o = np.broadcast_to(np.asarray(origin, np.float32), dirs.shape)
    d = np.asarray(dirs, np.float32)
    if mi.variant().startswith("scalar"):
        out = []
        for a, b in zip(o, d):
            ray = mi.Ray3f(mi.Point3f(*a), mi.Vector3f(*b))
            pi = scene.ray_intersect_preliminary(ray)
            si = scene.ray_intersect(ray)
            out.append((si.t, pi.prim_index if si.is_valid() else -1, list(pi.prim_uv), list(si.p)))
        t, prim, uv, p = (np.array([x[k] for x in out], np.float64) for k in range(4))
        return t, prim.astype(np.int64), uv, p
    ray = mi.Ray3f(
        mi.Point3f(*(mi.Float(o[:, k]) for k in range(3))), mi.Vector3f(*(mi.Float(d[:, k]) for k in range(3)))
    )
    pi = scene.ray_intersect_preliminary(ray)
    si = scene.ray_intersect(ray)
    valid = np.array(si.is_valid())
    prim = np.where(valid, np.array(si.prim_index).astype(np.int64), -1)
    # With no texture coordinates the preliminary hit's prim_uv is the
    # barycentric (u, v) = (w1, w2) of Moller-Trumbore (checked below through p).
    return np.array(si.t, np.float64), prim, np.array(pi.prim_uv, np.float64).T, np.array(si.p, np.float64).T


def test_matches_mitsuba_ray_casting():
    camera = Camera.look_at((0.3, 0.8, 4.0), (0.0, 0.0, 0.0), fov=40.0, width=64, height=48)
    vertices, faces = merge(
        geodesic_sphere(5, 1.0),
        quad((-3.0, -1.0, -3.0), (6.0, 0.0, 0.0), (0.0, 0.0, 6.0)),  # floor, seen from above
        quad((0.4, -0.6, 1.3), (0.0, 1.0, 0.0), (1.0, 0.0, 0.4)),  # seen from its back side
    )
    frags = rasterize(camera, vertices, faces)
    o, dirs = camera.rays()
    t_mi, prim, uv, p = mitsuba_cast(vertices, faces, o, dirs.reshape(-1, 3))
    fid = np.asarray(frags.face_id).reshape(-1)
    t = np.asarray(frags.t).reshape(-1)
    w = np.asarray(frags.barycentric).reshape(-1, 3)

    # Mitsuba computes in float32 (vertices, rays, its intersection test): t and
    # hit points carry float32 rounding of distances up to ~7 here (eps 6e-8:
    # ~1e-6, up to ~1e-5 on the grazing floor), hence 1e-5. Barycentrics are that
    # rounding divided by the triangle size (~0.1 for the sphere): 10 x 1e-5.
    tol = 1e-5
    hit = (fid >= 0) & (prim >= 0)
    # Hit/miss and the face may differ only for rays within float32 rounding of a
    # silhouette or a shared edge: none in this scene, a few allowed.
    assert np.sum((fid >= 0) != (prim >= 0)) <= 3
    same = hit & (fid == prim)
    assert same.sum() >= hit.sum() - 3
    np.testing.assert_allclose(t[hit], t_mi[hit], rtol=tol, atol=tol)
    p_ours = o + t[:, None] * dirs.reshape(-1, 3)
    np.testing.assert_allclose(p_ours[hit], p[hit], atol=tol)
    # Barycentric interpolation of the face's vertices is the hit point.
    p_bary = np.einsum("nk,nkc->nc", w[hit], vertices[faces[fid[hit]]])
    np.testing.assert_allclose(p_bary, p[hit], atol=tol)
    np.testing.assert_allclose(w[same][:, 1:], uv[same], atol=10 * tol)
    assert hit.mean() > 0.5


def test_large_mesh_face_ids_match_mitsuba():
    camera = Camera.look_at((0.2, 0.6, 3.0), (0.0, 0.0, 0.0), fov=45.0, width=256, height=256)
    vertices, faces = geodesic_sphere(32)  # 20480 faces
    frags = rasterize(camera, vertices, faces)
    o, dirs = camera.rays()
    t_mi, prim, _, _ = mitsuba_cast(vertices, faces, o, dirs.reshape(-1, 3))
    fid = np.asarray(frags.face_id).reshape(-1)
    assert np.mean(fid == prim) > 0.999
    both = (fid >= 0) & (prim >= 0)
    assert both.mean() > 0.4
    np.testing.assert_allclose(np.asarray(frags.t).reshape(-1)[both], t_mi[both], rtol=1e-5)  # float32 Mitsuba


# ----------------------------------------------------------------------------
# Invariants
# ----------------------------------------------------------------------------


def _misses(frags, shape):
    assert np.all(np.asarray(frags.face_id) == -1) and np.asarray(frags.face_id).shape == shape
    assert np.all(np.isinf(np.asarray(frags.t)))
    assert np.all(np.asarray(frags.barycentric) == 0) and np.asarray(frags.barycentric).shape == shape + (3,)


def test_empty_scene_is_all_misses():
    _misses(rasterize(CAM, np.zeros((0, 3)), np.zeros((0, 3), np.int64)), (30, 40))
    _misses(rasterize(CAM, np.zeros((4, 3)), []), (30, 40))


def test_triangle_behind_camera_is_never_hit():
    o, fwd = np.asarray(CAM.origin), np.asarray(CAM.direction)
    left, up = np.asarray(CAM.left), np.asarray(CAM.up)
    # A huge triangle facing the camera, one unit behind it.
    c = o - fwd
    vertices = np.stack([c - 50 * left - 50 * up, c + 50 * left - 50 * up, c + 100 * up])
    _misses(rasterize(CAM, vertices, [[0, 1, 2]]), (30, 40))
    _misses(rasterize(CAM, vertices, [[0, 2, 1]]), (30, 40))


def test_view_filling_triangle_hits_every_pixel_at_the_plane_distance():
    o, fwd = np.asarray(CAM.origin), np.asarray(CAM.direction)
    left, up = np.asarray(CAM.left), np.asarray(CAM.up)
    c = o + 2.0 * fwd
    vertices = np.stack([c - 20 * left - 20 * up, c + 20 * left - 20 * up, c + 40 * up])
    frags = rasterize(CAM, vertices, [[0, 1, 2]])
    _, dirs = CAM.rays()
    assert np.all(np.asarray(frags.face_id) == 0)
    np.testing.assert_allclose(np.asarray(frags.t), 2.0 / (dirs @ fwd), rtol=1e-12)  # plane at depth 2
    p = np.einsum("hwk,kc->hwc", np.asarray(frags.barycentric), vertices)
    np.testing.assert_allclose(p, o + np.asarray(frags.t)[..., None] * dirs, atol=1e-12)


def test_ground_plane_through_camera_plane():
    """A floor reaching behind the camera: hit exactly where the ray points down, at t = -h / d_y."""
    camera = Camera.look_at((0.0, 1.0, 0.0), (0.0, 0.6, -3.0), fov=70.0, width=40, height=30)
    vertices, faces = quad((-50.0, 0.0, 50.0), (100.0, 0.0, 0.0), (0.0, 0.0, -100.0))
    frags = rasterize(camera, vertices, faces)
    o, dirs = camera.rays()
    with np.errstate(divide="ignore"):
        t = np.where(dirs[..., 1] < 0, -1.0 / dirs[..., 1], np.inf)
    p = o + np.where(np.isfinite(t), t, 0.0)[..., None] * dirs
    down = np.isfinite(t) & (np.abs(p[..., 0]) < 50) & (np.abs(p[..., 2]) < 50)  # inside the finite floor
    assert 0.2 < down.mean() < 0.9
    fid = np.asarray(frags.face_id)
    np.testing.assert_array_equal(fid >= 0, down)
    np.testing.assert_allclose(np.asarray(frags.t)[down], t[down], rtol=1e-12)


def test_camera_inside_closed_mesh_hits_every_pixel():
    """Watertight: from inside a closed sphere every ray hits it, at t = distance to the mesh."""
    vertices, faces = geodesic_sphere(8, 2.0)
    camera = Camera.look_at((0.3, -0.2, 0.5), (1.0, 0.4, -2.0), fov=100.0, width=40, height=30)
    frags = rasterize(camera, vertices, faces)
    assert np.all(np.asarray(frags.face_id) >= 0)
    reference_check(camera, vertices, faces, frags)


def test_exact_ties_go_to_the_smaller_face_index():
    v, f = quad((-5.0, -5.0, 0.0), (10.0, 0.0, 0.0), (0.0, 10.0, 0.0))
    faces = np.array([f[1], f[0], f[0], f[1], f[1]])  # duplicates: identical arithmetic, identical t
    for chunk in (64, 2, 1):  # ties within one chunk, and across chunks
        fid = np.asarray(rasterize(CAM, v, faces, chunk=chunk).face_id)
        assert set(np.unique(fid)) == {0, 1}


@pytest.mark.parametrize("scene", ["sphere-soup-side", "dense-sphere"])
def test_tile_and_chunk_do_not_change_results(scene):
    camera, (vertices, faces) = SCENE[scene]
    base = rasterize(camera, vertices, faces, tile=16)
    for kwargs in ({"tile": 8}, {"tile": 32}, {"tile": 5}, {"tile": 16, "chunk": 8}, {"tile": 4, "chunk": 200}):
        other = rasterize(camera, vertices, faces, **kwargs)
        np.testing.assert_array_equal(np.asarray(other.face_id), np.asarray(base.face_id))
        np.testing.assert_allclose(np.asarray(other.t), np.asarray(base.t), rtol=1e-14)
        np.testing.assert_allclose(np.asarray(other.barycentric), np.asarray(base.barycentric), rtol=0, atol=1e-14)


def test_returns_fragments_in_the_default_dtype():
    frags = rasterize(CAM, *SCENE["soup"][1])
    assert isinstance(frags, Fragments)
    assert frags.t.dtype == np.float64 and frags.barycentric.dtype == np.float64  # conftest enables x64


@pytest.mark.parametrize(
    "vertices,faces,match",
    [
        (np.array([[0.0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), [[0, 1, 2]], "finite"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), [[0, 1, 3]], "out of range"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), [[0, -1, 2]], "out of range"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0.0, 1.0, 2.0]]), "integer"),
        (np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]]), [[0, 1]], r"faces must have shape \(F, 3\)"),
        (np.zeros((3, 2)), [[0, 1, 2]], r"vertices must have shape \(V, 3\)"),
    ],
)
def test_invalid_input_is_a_clear_error(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        rasterize(CAM, vertices, faces)


def test_invalid_options_are_clear_errors():
    v, f = quad((0, 0, 0), (1, 0, 0), (0, 1, 0))
    with pytest.raises(ValueError, match="tile"):
        rasterize(CAM, v, f, tile=0)
    with pytest.raises(ValueError, match="chunk"):
        rasterize(CAM, v, f, chunk=0)
    with pytest.raises(ValueError, match="dtype"):
        rasterize(CAM, v, f, dtype=np.int32)


def test_shared_edges_and_vertices_leave_no_cracks():
    """Rays exactly on shared edges and through a shared vertex hit (inclusive edges), ties to the smaller index.

    Looking down -z with an odd film, the centre column's rays have x = 0 and the
    centre row's y = 0 exactly, so they lie exactly on the fan's shared edges
    x = 0 and y = 0; the centre pixel's ray goes through the shared vertex.
    """
    camera = Camera.look_at((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), fov=30.0, width=21, height=15)
    vertices = np.array([[0.0, 0, -3], [2, 0, -3], [0, 2, -3], [-2, 0, -3], [0, -2, -3]])
    faces = np.array([[0, 1, 2], [0, 2, 3], [0, 3, 4], [0, 4, 1]])
    frags = rasterize(camera, vertices, faces)
    fid = np.asarray(frags.face_id)
    assert np.all(fid >= 0)
    _, dirs = camera.rays()
    assert np.all(dirs[:, 10, 0] == 0) and np.all(dirs[7, :, 1] == 0)
    # On the edge x = 0 above the centre faces 0 and 1 tie; below, faces 2 and 3.
    np.testing.assert_array_equal(fid[:7, 10], 0)
    np.testing.assert_array_equal(fid[8:, 10], 2)
    np.testing.assert_array_equal(fid[7, :10], 1)  # y = 0, left of the centre: faces 1 and 2
    np.testing.assert_array_equal(fid[7, 11:], 0)  # right: faces 0 and 3
    assert fid[7, 10] == 0  # the shared vertex: all four tie
    np.testing.assert_allclose(np.asarray(frags.t), 3.0 / -dirs[..., 2], rtol=1e-14)
    reference_check(camera, vertices, faces, frags, max_ambiguous=0.2)
