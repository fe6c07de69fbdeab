"""Mitsuba/Dr.Jit back-end of the geometry stage: BVH ray casting for large meshes and many rays.

The geometry stage has one ray-query interface with two implementations
(``_backends.py``): the pure-JAX one (``_raster.rasterize`` for primary
visibility, the brute-force kernel of ``_jax_rays.py`` for other rays) costs
``O(rays x triangles)`` (per tile for primary rays) and runs wherever JAX runs;
this one, ``MitsubaBackend``'s casting, hands the triangles to Mitsuba 3
(variant ``llvm_ad_rgb``: vectorised over rays; this build's BVH is
Embree's, ``mi.MI_ENABLE_EMBREE``), whose cost grows with ``log(triangles)``,
for large meshes and many shadow rays.

- ``trace_primary(camera, vertices, faces) -> Fragments``: what each pixel ray
  of ``camera`` hits first, the same ``Fragments`` as ``_raster.rasterize``
  (numpy arrays here).
- ``closest_hit(scene, origins, directions, tmax)``: first hits of any rays.
- ``occluded(scene, origins, directions, tmax) -> (N,) bool``: shadow rays.

``mesh_scene`` builds one ``mi.Mesh`` / ``mi.Scene`` per distinct
``(vertices, faces, spheres)`` (content-hashed, a few kept), so the queries of several
lights, passes and renderers reuse one BVH. Mitsuba's variant is switched to
``llvm_ad_rgb`` for each call and restored afterwards. This is the only place
that casts rays with Dr.Jit.

Accuracy. Mitsuba stores vertices and rays in float32 and intersects in
float32. Which face a ray hits can therefore differ from the float64 JAX
rasterizer only for rays that pass within float32 rounding of an edge or a
silhouette (relative ``~1e-7`` of the distance): measured 0 to 4 pixels of
262,144 on spheres of up to 327,680 faces (benchmarks/backend_speed.py). Mitsuba's own hit distance and barycentrics carry
float32 error ``~ eps32 (|o| + t) / cos(incidence)`` in ``t`` and that divided
by the triangle's size in the weights (``_cast_primary`` returns these raw
values; ``tests/test_drjit_backend.py`` checks them to the derived bounds).
``trace_primary`` does not return them: for the face Mitsuba found it
recomputes ``t`` and the barycentrics in float64 from the same edge functions
as ``_raster`` (exact ray/plane and ray/edge arithmetic on the float64
vertices), so where both back-ends pick the same face they agree to float64
rounding; float32 only decides *which* face.

Spheres. A back-end's analytic spheres are Mitsuba ``sphere`` shapes
(``center``, ``radius``) in the same scene as the mesh; ``ray_test`` sees them,
and ``closest_hit`` maps a first hit back through the
``PreliminaryIntersection``'s ``shape_index`` (the position of the shape in
``scene.shapes()``; the mesh's hits keep ``prim_index`` as their face id).
Mitsuba intersects spheres in float32 (its ``t`` is off by ``~eps32 |o - c|``,
more near the silhouette), so ``t`` of a sphere hit is recomputed in float64
from the ray and the sphere (``_jax_rays.sphere_roots``, the JAX kernel's
stable roots), taking the root nearest Mitsuba's ``t``; float32 only decides
*which* sphere, or whether at all, as it decides which face.

Barycentric convention: without texture coordinates Mitsuba's
``prim_uv = (u, v)`` is Moller-Trumbore's, i.e. the weights of the face's
vertices 0, 1, 2 are ``(1 - u - v, u, v)`` (checked against ``_raster``).

Clip interval. Primary rays follow Mitsuba's ``perspective`` sensor: the ray
starts on the near plane, ``o + t_near d``, with ``maxt = t_far - t_near``
(``camera.clip_range()``), and the returned ``t`` is measured from the pinhole.
Shadow rays see ``RAY_EPSILON``-shrunk intervals (``occluded``; the constant is in
``_epsilons.py``).

Neighbours: ``scene/camera.py`` makes the rays; ``_raster.py`` and
``_jax_rays.py`` are the JAX back-end it must agree with; ``_backends.py`` is
the interface and the rule that chooses between the back-ends.
"""

from __future__ import annotations

import contextlib
import hashlib
from collections import OrderedDict

import numpy as np

from .._validate import validate_mesh
from ._epsilons import RAY_EPSILON
from ._jax_rays import sphere_roots
from ._raster import Fragments, edge_records

__all__ = ["trace_primary", "occluded", "closest_hit", "mesh_scene", "build_scene", "VARIANT"]

#: Mitsuba variant used: vectorised over rays on the CPU (LLVM), float32, Embree BVH.
VARIANT = "llvm_ad_rgb"

# Built scenes kept: building one costs ~0.3-1 s at 300k triangles
# (benchmarks/results/backend_speed.json); a renderer needs one or two meshes
# (all shapes are concatenated into one).
_CACHE_SIZE = 4
_scenes: OrderedDict = OrderedDict()


@contextlib.contextmanager
def _mitsuba_variant():
    """Mitsuba with ``VARIANT`` set for the block; the caller's variant is restored after."""
    import mitsuba as mi  # noqa: PLC0415 (keeps diffshade importable without a working Mitsuba)

    previous = mi.variant()
    if previous != VARIANT:
        try:
            mi.set_variant(VARIANT)
        except Exception as err:  # Mitsuba raises ImportError/AttributeError; both mean "no LLVM"
            raise RuntimeError(
                f"the Mitsuba geometry back-end needs the variant {VARIANT!r}, which failed to load ({err}); "
                "Dr.Jit's LLVM back-end needs libLLVM: set DRJIT_LIBLLVM_PATH to it"
            ) from err
    try:
        yield mi
    finally:
        # Without a previous variant there is nothing to go back to; leave VARIANT set.
        if previous is not None and previous != VARIANT:
            mi.set_variant(previous)


def _drjit():
    """Dr.Jit (imported lazily, like Mitsuba)."""
    import drjit  # noqa: PLC0415 (optional, like Mitsuba: imported only when its back-end is used)

    return drjit


def validate_mitsuba_mesh(vertices, faces, where):
    """``_validate.validate_mesh``, plus Mitsuba's uint32 limit on vertex and face counts."""
    v, f = validate_mesh(vertices, faces, where)
    if f.shape[0] >= 2**32 or v.shape[0] >= 2**32:
        raise ValueError(f"{where}: Mitsuba indexes vertices and faces with uint32; got {v.shape[0]} / {f.shape[0]}")
    return v, f


def _mesh_key(v, f, spheres=None):
    """Content hash of the mesh (and spheres): an in-place edit of the arrays must not reuse a stale BVH."""
    h = hashlib.blake2b(digest_size=16)
    h.update(np.asarray(v.shape, np.int64).tobytes())
    arrays = (v, f) if spheres is None else (v, f, np.asarray(spheres[0].shape, np.int64), *spheres)
    for a in arrays:
        if a.size:  # (an empty mesh next to spheres: nothing to add, and memoryview refuses it)
            h.update(memoryview(np.ascontiguousarray(a)).cast("B"))
    return h.digest()


def _sphere_name(k):
    return f"diffshade_sphere_{k}"


def _scene(mi, v, f, spheres=None):
    """The Mitsuba scene holding the one mesh ``(v, f)`` and the spheres (cached by content); ``F > 0`` or spheres."""
    key = _mesh_key(v, f, spheres)
    scene = _scenes.get(key)
    if scene is not None:
        _scenes.move_to_end(key)
        return scene
    shapes = {}
    if f.shape[0]:
        mesh = mi.Mesh(
            "diffshade", vertex_count=len(v), face_count=len(f), has_vertex_normals=False, has_vertex_texcoords=False
        )
        params = mi.traverse(mesh)
        params["vertex_positions"] = mi.Float(np.ascontiguousarray(v, np.float32).ravel())
        params["faces"] = mi.UInt32(np.ascontiguousarray(f, np.uint32).ravel())
        params.update()
        shapes["mesh"] = mesh
    for k, (c, r) in enumerate(zip(*spheres) if spheres is not None else ()):
        shapes[_sphere_name(k)] = {"type": "sphere", "center": c.tolist(), "radius": float(r)}
    scene = mi.load_dict({"type": "scene", **shapes})  # builds the BVH
    _scenes[key] = scene
    while len(_scenes) > _CACHE_SIZE:
        _scenes.popitem(last=False)
    return scene


def mesh_scene(v, f, spheres=None):
    """Mitsuba's scene of the validated mesh ``(v, f)`` and spheres (from the cache), None when both are empty.

    ``spheres``: None or validated ``(centres (S, 3), radii (S,))``, ``S > 0``.
    """
    if f.shape[0] == 0 and spheres is None:
        return None
    with _mitsuba_variant() as mi:
        return _scene(mi, v, f, spheres)


def build_scene(vertices, faces):
    """Build (or find in the cache) Mitsuba's scene for this mesh; returns nothing.

    Back-ends (``MitsubaBackend``) and ``trace_primary`` calls over the same
    arrays' contents reuse it. Benchmarks call this to time the BVH build
    apart from the casts.
    """
    mesh_scene(*validate_mitsuba_mesh(vertices, faces, "build_scene"))


def _rays(mi, origins, directions, maxt):
    """``mi.Ray3f`` from float64 ``(N, 3)`` origins and directions and ``(N,)`` maxt (rounded to float32)."""
    o = np.ascontiguousarray(np.asarray(origins, np.float64).T, np.float32)
    d = np.ascontiguousarray(np.asarray(directions, np.float64).T, np.float32)
    # float32 overflow of a finite maxt (the far clip is at most ~1e38 anyway) means "no bound".
    with np.errstate(over="ignore"):
        t = np.ascontiguousarray(np.minimum(np.asarray(maxt, np.float64), np.finfo(np.float32).max), np.float32)
    return mi.Ray3f(mi.Point3f(o), mi.Vector3f(d), mi.Float(t), mi.Float(0.0), mi.Color0f())


def _cast_primary(camera, v, f, dirs=None):
    """Mitsuba's raw first hits of the camera's pixel rays, near/far clip applied.

    Returns ``(prim (H, W) int64 (-1: miss), t (H, W) float64 from the pinhole,
    uv (H, W, 2) float64)``: Mitsuba's float32 ``t`` (plus ``t_near``, the
    ray's start on the near plane) and ``prim_uv``, converted to float64.
    ``dirs``: ``camera.rays()[1]`` if already computed, or some pixels' directions
    (``camera.rays(pixels=)``, shape ``S + (3,)``: the outputs are then ``S``-shaped).
    """
    o = np.asarray(camera.origin, np.float64)
    if dirs is None:
        _, dirs = camera.rays(np.float64)
    shape = dirs.shape[:-1]
    d = dirs.reshape(-1, 3)
    t_near, t_far = (x.reshape(-1) for x in camera.clip_range(dirs))
    if f.shape[0] == 0:
        return np.full(shape, -1, np.int64), np.full(shape, np.inf), np.zeros((*shape, 2))
    with _mitsuba_variant() as mi:
        scene = _scene(mi, v, f)
        # Mitsuba's perspective sensor: start on the near plane, stop on the far one.
        ray = _rays(mi, o + t_near[:, None] * d, d, t_far - t_near)
        prim, t, uv = _first_hits(scene, ray, coherent=True)
    hit = prim >= 0
    t[hit] += t_near[hit]
    return prim.reshape(shape), t.reshape(shape), uv.reshape(*shape, 2)


def _first_hits(scene, ray, coherent, shapes=False):
    """Mitsuba's preliminary first hits of ``ray``: ``(prim (N,) int64 (-1: miss), t (N,) (inf: miss), uv (N, 2))``.

    ``shapes=True`` adds ``shape (N,) int64``, the hit shape's index in ``scene.shapes()`` (-1: miss).
    """
    pi = scene.ray_intersect_preliminary(ray, coherent=coherent)
    valid = pi.is_valid()
    # One kernel for all outputs, then plain copies (reading each lazily
    # through np.asarray costs several times the cast itself).
    _drjit().eval(pi.t, pi.prim_index, pi.prim_uv, valid, *((pi.shape_index,) if shapes else ()))
    valid = valid.numpy().astype(bool)
    # Misses carry no meaningful index or uv (uninitialised memory, possibly
    # signalling-NaN bit patterns): mask before any arithmetic or cast.
    prim = np.where(valid, pi.prim_index.numpy().astype(np.int64), -1)
    t = np.where(valid, pi.t.numpy(), np.inf).astype(np.float64)
    uv = np.where(valid[:, None], pi.prim_uv.numpy().T, 0.0).astype(np.float64)
    if not shapes:
        return prim, t, uv
    return prim, t, uv, np.where(valid, pi.shape_index.numpy().astype(np.int64), -1)


def trace_primary(camera, vertices, faces, pixels=None) -> Fragments:
    """First hit of every pixel-centre ray of ``camera``, by Mitsuba's BVH ray casting.

    The same rays (``camera.rays()``), clip interval (``camera.clip_range()``)
    and result as ``_raster.rasterize``, for meshes where a BVH beats the tiled
    z-buffer. Mitsuba (float32) picks the face; ``t`` and the barycentrics of
    that face are then recomputed in float64 as in ``_raster``: with ``A, B, C``
    the vertices relative to the camera origin, ``e0 = d . (B x C)``,
    ``e1 = d . (C x A)``, ``e2 = d . (A x B)``, ``w = e / (e0 + e1 + e2)`` and
    ``t = (n . A) / (n . d)``, ``n = (B - A) x (C - A)``. Where Mitsuba's float32
    test accepts a ray that in float64 passes just outside the face (within
    float32 rounding of an edge), a weight is negative by at most that rounding;
    it is set to 0 and the weights renormalised, so the ``Fragments`` contract
    (non-negative weights summing to 1) holds. A face that is degenerate in
    float64 but not after float32 rounding keeps Mitsuba's own ``t`` and
    ``(1 - u - v, u, v)``. Zero-area faces are never hit by the float64 test.

    Arguments:
        camera: a ``Camera``.
        vertices: ``(V, 3)`` finite world positions.
        faces: ``(F, 3)`` integer vertex indices (``F = 0``: nothing is hit).
        pixels: None, or flat indices into the ``(H, W)`` film (any shape ``S``):
            the rays of those pixels alone are cast.

    Returns:
        ``Fragments(face_id (H, W) int32 (-1: miss), t (H, W) float64 (+inf: miss),
        barycentric (H, W, 3) float64 (0: miss))`` as numpy arrays (``S`` for ``(H, W)``
        with ``pixels``).
    """
    v, f = validate_mitsuba_mesh(vertices, faces, "trace_primary")
    _, dirs = camera.rays(np.float64, pixels=pixels)
    prim, t_mi, uv = _cast_primary(camera, v, f, dirs)
    shape = dirs.shape[:-1]
    t = np.full(shape, np.inf)
    w = np.zeros((*shape, 3))
    hit = prim >= 0
    idx = np.flatnonzero(hit)  # flat pixel indices of the hits: cheaper to gather with than a mask
    if idx.size:
        # Components first ((3, n), (13, n)): contiguous rows make the arithmetic below vectorise.
        d = dirs.reshape(-1, 3)[idx].T
        k = prim.reshape(-1)[idx]
        rel = v - np.asarray(camera.origin)
        # Records of every face once, or of each hit pixel's face when faces outnumber the hits.
        rec = edge_records(rel, f).T[:, k] if f.shape[0] <= k.size else edge_records(rel, f[k]).T

        # (e0, e1, e2, n . d): d against the three edge vectors and the normal.
        e0, e1, e2, nd = np.einsum("cn,kcn->kn", d, rec[:12].reshape(4, 3, -1))
        e = np.stack([e0, e1, e2])
        with np.errstate(divide="ignore", invalid="ignore"):
            t64 = rec[12] / nd
            w64 = np.maximum(e / (e[0] + e[1] + e[2]), 0.0)
            w64 /= w64[0] + w64[1] + w64[2]
        ok = np.isfinite(t64) & np.all(np.isfinite(w64), axis=0)
        uv_hit = uv.reshape(-1, 2)[idx].T
        w_mi = np.stack([1.0 - uv_hit[0] - uv_hit[1], uv_hit[0], uv_hit[1]])
        t.reshape(-1)[idx] = np.where(ok, t64, t_mi.reshape(-1)[idx])
        w.reshape(-1, 3)[idx] = np.where(ok, w64, w_mi).T
    return Fragments(np.where(hit, prim, -1).astype(np.int32), t, w)


def occluded(scene, origins, directions, tmax) -> np.ndarray:
    """Shadow rays in ``scene``: does ``origin + t * direction`` hit a triangle for some ``0 < t < tmax``?

    ``MitsubaBackend.occluded`` (``_backends.py``) checks the rays and builds
    ``scene`` (``mesh_scene``). Both ends of the interval are pulled in by
    ``RAY_EPSILON * (1 + max_k |x_k|)`` of the end point ``x`` (Mitsuba's own
    spawn offset; with float32 vertices and rays a surface the ray starts on,
    or a light sample on a surface it ends at, can otherwise be hit at
    ``t ~ +-1e-7 |x|``): blockers nearer than that to either end are not seen.
    A ray that leaves its surface at a grazing angle ``theta`` (from the
    surface plane) can still hit it once ``sin(theta) < ~1 / 1500``.

    Arguments:
        scene: from ``mesh_scene``, or None for an empty mesh (nothing occludes).
        origins: ``(N, 3)`` finite float64 ray origins.
        directions: ``(N, 3)`` unit directions.
        tmax: ``(N,)``, ``>= 0`` (``inf`` allowed); ``tmax`` at or below the
            two offsets gives ``False``.

    Returns:
        ``(N,)`` bool numpy array.
    """
    o, d, tm = origins, directions, tmax
    N = o.shape[0]
    if N == 0 or scene is None:
        return np.zeros(N, bool)
    eps_start = RAY_EPSILON * (1.0 + np.max(np.abs(o), axis=1))
    with np.errstate(invalid="ignore"):  # inf tmax: the end point is at infinity, no end offset
        end = o + np.where(np.isfinite(tm), tm, 0.0)[:, None] * d
    eps_end = np.where(np.isfinite(tm), RAY_EPSILON * (1.0 + np.max(np.abs(end), axis=1)), 0.0)
    span = tm - eps_start - eps_end  # the Mitsuba ray's maxt, from its shifted origin
    active = span > 0.0
    out = np.zeros(N, bool)
    if not np.any(active):
        return out
    with _mitsuba_variant() as mi:
        oa, da = o[active], d[active]
        ray = _rays(mi, oa + eps_start[active][:, None] * da, da, span[active])
        hit = scene.ray_test(ray)
        _drjit().eval(hit)
        out[active] = hit.numpy().astype(bool)
    return out


def closest_hit(scene, origins, directions, tmax, spheres=None):
    """First hits in ``scene`` of ``origin + t * direction``, ``0 < t < tmax`` (Mitsuba's float32 BVH).

    No end offsets: the caller starts the rays off their surface (as the
    hemicube does, by ``shadow_ray_offset``). Barycentrics are Mitsuba's
    ``(1 - u - v, u, v)`` (module docstring), in float32 precision.

    Arguments:
        scene: from ``mesh_scene``, or None for an empty mesh without spheres (nothing is hit).
        origins, directions: ``(N, 3)`` float64, unit directions; tmax: ``(N,)`` (``inf`` allowed).
        spheres: None, or the ``(centres, radii)`` the scene was built with: then a sphere
            hit has face -1, barycentrics 0 and its ``t`` recomputed in float64 (module docstring).

    Returns:
        ``(t (N,) float64 (inf: miss), face (N,) int64 (-1: miss), barycentric (N, 3) float64 (0: miss))``,
        and with ``spheres`` a fourth, ``sphere (N,) int64`` (-1: no sphere hit).
    """
    N = origins.shape[0]
    if N == 0 or scene is None:
        none = (np.full(N, np.inf), np.full(N, -1, np.int64), np.zeros((N, 3)))
        return none if spheres is None else (*none, np.full(N, -1, np.int64))
    with _mitsuba_variant() as mi:
        ray = _rays(mi, origins, directions, tmax)
        if spheres is None:
            face, t, uv = _first_hits(scene, ray, coherent=False)
        else:
            face, t, uv, shape = _first_hits(scene, ray, coherent=False, shapes=True)
            names = {_sphere_name(k): k for k in range(len(spheres[1]))}
            sphere_of_shape = np.array([names.get(s.id(), -1) for s in scene.shapes()] + [-1], np.int64)
    bary = np.where((face >= 0)[:, None], np.stack([1.0 - uv[:, 0] - uv[:, 1], uv[:, 0], uv[:, 1]], axis=1), 0.0)
    if spheres is None:
        return t, face, bary
    sphere = sphere_of_shape[shape]  # shape -1 (a miss) reads the trailing -1
    on = np.flatnonzero(sphere >= 0)
    if on.size:
        c, r = spheres[0][sphere[on]].T, spheres[1][sphere[on]]
        near, far, _ = sphere_roots(tuple(origins[on].T), tuple(directions[on].T), tuple(c), r * r, np)
        t_mi = t[on]
        t[on] = np.where(np.abs(near - t_mi) <= np.abs(far - t_mi), near, far)
    face = np.where(sphere >= 0, -1, face)
    bary[on] = 0.0
    return t, face, bary, sphere
