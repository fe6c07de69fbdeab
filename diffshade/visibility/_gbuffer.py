"""The geometry stage: everything that depends only on geometry and camera, run once.

Produces a ``GBuffer`` (per pixel: face id, barycentrics, depth, position,
geometric and interpolated normal, view direction, material id, coverage), the
``SceneGeometry`` (all shapes' meshes concatenated) that flat and Gouraud
shading evaluate on, and the shadow-ray visibility of every light (or light
sample) at the points where the shading stage evaluates the model
(``shadow_visibility``). Nothing here is differentiated: material fitting keeps
geometry, camera and light positions fixed, so the shading stage (shading.py)
takes these arrays as constants.

Back-ends (``GEOMETRY_BACKENDS``), for primary visibility and shadow rays alike:
``"jax"`` (the z-buffer rasterizer of ``_raster.py``, exact pixel-ray casting
tiled so memory stays bounded; ``_rays.occluded``, brute-force shadow rays),
``"mitsuba"`` (``_drjit_backend``: Mitsuba's BVH ray casting) and ``"auto"``,
the default: JAX up to ``JAX_PRIMARY_LIMIT`` triangle x pixel pairs (primary)
and ``JAX_SHADOW_RAY_LIMIT`` ray x triangle pairs (shadows), Mitsuba beyond,
and JAX with a warning should Mitsuba fail to start. Both give the same
G-buffer on the test scenes (tests/test_drjit_backend.py); where each wins is
in docs/benchmarks.md. ``sphere_gbuffer`` is the exact analytic sphere
(ray/sphere per pixel, no mesh): the reference that tessellated spheres are
measured against.

Neighbours: camera.py (pixel rays), geometry.py (meshes), _raster.py, _rays.py,
_drjit_backend.py, shading.py (``shading_points``: where shadow rays start).
"""

from __future__ import annotations

import importlib
import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ..scene import normalize_rows, concatenate
from ..scene import AreaLight, DirectionalLight, PointLight, SpotLight

__all__ = [
    "GBuffer",
    "SceneGeometry",
    "scene_geometry",
    "gbuffer",
    "sphere_gbuffer",
    "shadow_visibility",
    "shadow_ray_offset",
    "GEOMETRY_BACKENDS",
    "SHADOW_BACKENDS",
    "JAX_PRIMARY_LIMIT",
    "JAX_SHADOW_RAY_LIMIT",
    "SHADOW_RAY_OFFSET",
    "SHADOW_TMAX_SHRINK",
]

#: Geometry-stage back-ends understood by ``gbuffer`` and ``shadow_visibility``.
GEOMETRY_BACKENDS = ("auto", "jax", "mitsuba")
SHADOW_BACKENDS = GEOMETRY_BACKENDS

#: ``backend="auto"`` rasterises with JAX while triangles x pixels is at most this.
#: Mitsuba's BVH is faster per call at every size measured (benchmarks/backend_speed.py:
#: 4.6 against 1.2 ms at 64^2 x 20 triangles), but starting Mitsuba costs ~0.4 s per
#: process and casts in float32; below 1e8 pairs the JAX rasterizer takes < ~60 ms,
#: needs nothing but JAX and picks faces in float64.
JAX_PRIMARY_LIMIT = 1e8

#: ``backend="auto"`` traces shadow rays by brute force in JAX while rays x triangles
#: is at most this (~0.3 s at the measured ~1.5e8 tests/s, comparable to Mitsuba's
#: start-up), and with Mitsuba's BVH beyond.
JAX_SHADOW_RAY_LIMIT = 5e7


def _backend_function(backend: str, work: float, limit: float, what: str, jax_fn, mitsuba_name):
    """The function that does ``what`` on the chosen back-end (see the module docstring).

    ``mitsuba_name`` names a function of ``_drjit_backend`` (imported only when
    called), or is the Mitsuba-side callable itself (radiosity's ray queries).
    """
    if backend not in GEOMETRY_BACKENDS:
        raise ValueError(f"unknown geometry back-end {backend!r} for {what}; choose one of {GEOMETRY_BACKENDS}")
    if backend == "jax" or (backend == "auto" and work <= limit):
        return jax_fn

    def mitsuba_fn(*args):
        if callable(mitsuba_name):
            return mitsuba_name(*args)
        # imported only when asked for (Mitsuba starts then), through sys.modules
        backend_module = importlib.import_module("diffshade.visibility._mitsuba")
        return getattr(backend_module, mitsuba_name)(*args)

    if backend == "mitsuba":
        return mitsuba_fn

    def auto_fn(*args):
        try:
            return mitsuba_fn(*args)
        except (ImportError, RuntimeError) as err:
            warnings.warn(
                f"{what}: {work:.3g} pairs exceed the JAX limit {limit:.3g}, but the Mitsuba back-end failed "
                f"({type(err).__name__}: {err}); using the JAX back-end",
                stacklevel=4,
            )
            return jax_fn(*args)

    return auto_fn

#: Shadow rays start ``eps = SHADOW_RAY_OFFSET * (1 + max |vertex coordinate|)``
#: off the surface (see ``shadow_ray_offset``).
SHADOW_RAY_OFFSET = 1e-4

#: A shadow ray to a point at distance ``r`` stops at ``(1 - SHADOW_TMAX_SHRINK) r``,
#: so the surface the light sits on (an area light's own shape) does not block it.
SHADOW_TMAX_SHRINK = 1e-4


class SceneGeometry(eqx.Module):
    """All shapes' triangles in one set of arrays (what flat and Gouraud shading evaluate on).

    Attributes:
        vertices (V, 3), vertex_normals (V, 3): positions and unit shading normals.
        faces (F, 3): vertex indices, counter-clockwise seen from outside.
        face_normals (F, 3), face_centroids (F, 3): unit geometric normals and centroids.
        face_material (F,), vertex_material (V,): index into the scene's shapes.
    """

    vertices: np.ndarray
    vertex_normals: np.ndarray
    faces: np.ndarray
    face_normals: np.ndarray
    face_centroids: np.ndarray
    face_material: np.ndarray
    vertex_material: np.ndarray


def scene_geometry(shapes) -> SceneGeometry:
    """Concatenate the shapes' meshes; material index = position in ``shapes``."""
    meshes = [shape.mesh for shape in shapes]
    merged, _ = concatenate(meshes)
    k = np.arange(len(meshes))
    tri = merged.vertices[merged.faces]
    return SceneGeometry(
        vertices=merged.vertices,
        vertex_normals=merged.normals,
        faces=merged.faces,
        face_normals=normalize_rows(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])),
        face_centroids=tri.mean(axis=1),
        face_material=np.repeat(k, [m.num_faces for m in meshes]).astype(np.int32),
        vertex_material=np.repeat(k, [m.num_vertices for m in meshes]).astype(np.int32),
    )


class GBuffer(eqx.Module):
    """Per-pixel geometry at the (supersampled) film resolution ``(H, W)``.

    Attributes:
        face_id (H, W) int32: index into ``SceneGeometry.faces``, -1 where nothing is hit.
        barycentric (H, W, 3): weights of the face's vertices at the hit.
        depth (H, W): distance along the pixel ray (0 where nothing is hit).
        position (H, W, 3): hit point, interpolated from the face's vertices.
        geometric_normal (H, W, 3): the face's unit normal (winding order, not flipped).
        shading_normal (H, W, 3): interpolated vertex normal, renormalised (zero if degenerate).
        view_dir (H, W, 3): unit vector from the hit towards the eye (= -ray direction).
        material_id (H, W) int32: shape index (0 where nothing is hit).
        hit (H, W) bool: a surface is hit.
        front (H, W) bool: a surface is hit *from the side its normal points to*.
            Materials are one-sided, as in Mitsuba: a back face reflects nothing.
    """

    face_id: jnp.ndarray
    barycentric: jnp.ndarray
    depth: jnp.ndarray
    position: jnp.ndarray
    geometric_normal: jnp.ndarray
    shading_normal: jnp.ndarray
    view_dir: jnp.ndarray
    material_id: jnp.ndarray
    hit: jnp.ndarray
    front: jnp.ndarray

    @property
    def shape(self):
        return self.face_id.shape


def _float_dtype(dtype):
    return jnp.dtype(dtype) if dtype is not None else jnp.result_type(float)


def _as_gbuffer(face_id, bary, depth, position, n_geo, n_shade, view, material, dtype) -> GBuffer:
    hit = face_id >= 0
    front = hit & (np.sum(n_geo * view, axis=-1) > 0)
    f = lambda a: jnp.asarray(a, dtype=dtype)  # noqa: E731
    return GBuffer(
        face_id=jnp.asarray(face_id, dtype=jnp.int32),
        barycentric=f(bary),
        depth=f(depth),
        position=f(position),
        geometric_normal=f(n_geo),
        shading_normal=f(n_shade),
        view_dir=f(view),
        material_id=jnp.asarray(material, dtype=jnp.int32),
        hit=jnp.asarray(hit),
        front=jnp.asarray(front),
    )


def gbuffer(camera, geometry: SceneGeometry, *, supersample: int = 1, backend: str = "auto", dtype=None) -> GBuffer:
    """Primary visibility of ``geometry`` seen by ``camera``, as a G-buffer.

    With ``supersample = s`` the film is ``s W x s H`` (the sub-pixel centres of an
    ``s x s`` grid in every pixel); the renderer box-filters the shaded result.
    ``backend``: ``"auto"``, ``"jax"`` or ``"mitsuba"`` (module docstring).
    """
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    from ._raster import rasterize  # noqa: PLC0415 (keeps the package importable on its own)

    cam = camera if s == 1 else camera.with_film(camera.width * s, camera.height * s)
    work = float(geometry.faces.shape[0]) * cam.width * cam.height
    trace = _backend_function(backend, work, JAX_PRIMARY_LIMIT, "primary visibility", rasterize, "trace_primary")
    frag = trace(cam, geometry.vertices, geometry.faces)  # float64 face choice in both
    face_id = np.asarray(frag.face_id)
    hit = face_id >= 0
    fid = np.where(hit, face_id, 0)
    bary = np.where(hit[..., None], np.asarray(frag.barycentric, dtype=np.float64), 0.0)
    tri = geometry.faces[fid]  # (H, W, 3) vertex indices
    position = np.einsum("hwk,hwkc->hwc", bary, geometry.vertices[tri])
    n_shade = normalize_rows(np.einsum("hwk,hwkc->hwc", bary, geometry.vertex_normals[tri]))
    n_geo = geometry.face_normals[fid]
    _, dirs = cam.rays(np.float64)
    hit3 = hit[..., None]
    return _as_gbuffer(
        face_id,
        bary,
        np.where(hit, np.asarray(frag.t, dtype=np.float64), 0.0),
        np.where(hit3, position, 0.0),
        np.where(hit3, n_geo, 0.0),
        np.where(hit3, n_shade, 0.0),
        np.where(hit3, -dirs, 0.0),
        np.where(hit, geometry.face_material[fid], 0),
        _float_dtype(dtype),
    )


def sphere_gbuffer(camera, center=(0.0, 0.0, 0.0), radius=1.0, *, supersample: int = 1, dtype=None) -> GBuffer:
    """The exact G-buffer of an analytic sphere: per-pixel ray/sphere intersection.

    Normals are the exact ``(p - c) / r``; ``face_id`` is 0 on the sphere. Only
    ``phong`` shading (per-pixel evaluation) is meaningful on it. Used as the
    reference that tessellated spheres are measured against.
    """
    s = int(supersample)
    cam = camera if s == 1 else camera.with_film(camera.width * s, camera.height * s)
    origin, dirs = cam.rays(np.float64)
    c = np.asarray(center, dtype=np.float64)
    oc = origin - c
    b = dirs @ oc  # half the linear coefficient (dirs are unit)
    disc = b * b - (oc @ oc - radius * radius)
    hit = disc >= 0
    root = np.sqrt(np.where(hit, disc, 0.0))
    t_near, t_far = -b - root, -b + root
    t = np.where(t_near > 0, t_near, t_far)
    hit &= t > 0
    position = origin + t[..., None] * dirs
    normal = (position - c) / radius
    hit3 = hit[..., None]
    face_id = np.where(hit, 0, -1)
    bary = np.where(hit3, np.array([1.0, 0.0, 0.0]), 0.0)
    return _as_gbuffer(
        face_id,
        bary,
        np.where(hit, t, 0.0),
        np.where(hit3, position, 0.0),
        np.where(hit3, normal, 0.0),
        np.where(hit3, normal, 0.0),
        np.where(hit3, -dirs, 0.0),
        np.zeros(hit.shape, dtype=np.int32),
        _float_dtype(dtype),
    )


def shadow_ray_offset(vertices) -> float:
    """The distance shadow rays start off their surface: ``1e-4 (1 + max |vertex coordinate|)``.

    Why this size: the ray must start clear of its own triangle (no "acne": a
    ray re-hitting the surface it leaves at ``t ~ 0`` through rounding) on
    either side of a floating-point grid whose spacing grows with the
    coordinates' magnitude, hence the ``max |x|`` term; the ``1 +`` keeps it
    from vanishing for a scene around the origin. It must also be small
    against every gap light can pass through: at ~2e-4 scene units for unit
    scenes it is. Leaving along the normal on the side facing the light makes
    the offset ray start above a flat surface (no acne on planes at any
    grazing angle) and outside every neighbouring face's plane on a convex
    mesh (no acne on tessellated spheres); in a closed occluder resting on a
    surface a ray that starts inside the occluder still has to leave it
    through one of its faces (two-sided test), so no light leaks at contact.
    """
    v = np.asarray(vertices, dtype=np.float64)
    return SHADOW_RAY_OFFSET * (1.0 + (float(np.abs(v).max()) if v.size else 0.0))


def _occlusion_function(backend: str, work: float):
    from ._jax_rays import occluded  # noqa: PLC0415

    return _backend_function(backend, work, JAX_SHADOW_RAY_LIMIT, "shadow rays", occluded, "occluded")


def _light_targets(light, dtype=np.float64):
    """``(kind, targets)``: ``"direction"`` with the unit vector towards the light (1, 3), else points (S, 3)."""
    if isinstance(light, DirectionalLight):
        d = np.asarray(light.direction, dtype=dtype)
        return "direction", (-d / np.linalg.norm(d))[None, :]
    if isinstance(light, (PointLight, SpotLight)):
        return "point", np.asarray(light.position, dtype=dtype)[None, :]
    if isinstance(light, AreaLight):
        return "point", np.asarray(light.sample_points(), dtype=dtype)
    raise TypeError(f"shadow rays: unsupported light type {type(light).__name__}")


#: Points per block when shadow rays are built (bounds the (points, samples, 3) temporaries).
_POINT_BLOCK = 1 << 14
#: Rays handed to the back-end per call: few calls (the Mitsuba back-end builds its BVH per
#: call) while the batch's arrays stay near 200 MiB (7 float64 per ray).
_RAY_BATCH = 1 << 22


def _towards(kind, targets, x):
    """(c, S, 3) vectors from the points ``x`` (c, 3) towards the light or its samples (unit for a direction)."""
    if kind == "direction":
        return np.broadcast_to(targets[None, :, :], (x.shape[0], *targets.shape))
    return targets[None, :, :] - x[:, None, :]


def _needed(to, n_shade, keep):
    """(c, S) bool: rays worth tracing, where the shading normal sees the light (``N.L > 0``)."""
    return keep[:, None] & (np.einsum("pc,psc->ps", n_shade, to) > 0.0)


def _shadow_rays(kind, targets, x, n_off, need, to, eps, far):
    """``(origins, unit directions, tmax)`` of the needed rays, leaving each surface on the light's side."""
    side = np.where(np.einsum("pc,psc->ps", n_off, to) >= 0.0, 1.0, -1.0)
    idx = np.nonzero(need)
    start = x[idx[0]] + eps * side[idx][:, None] * n_off[idx[0]]
    if kind == "direction":
        return start, to[idx], np.full(start.shape[0], far)
    seg = targets[idx[1]] - start
    length = np.linalg.norm(seg, axis=-1)
    d = seg / np.where(length > 0.0, length, 1.0)[:, None]
    return start, d, (1.0 - SHADOW_TMAX_SHRINK) * length  # 0 for a light at the origin: nothing in between


def shadow_visibility(points, normals, lights, geometry, *, backend="auto", shading_normals=None, mask=None) -> tuple:
    """Shadow-ray visibility of every light (per sample for area lights) at ``points``.

    A point ``x`` sees light sample ``y`` (or a directional light's direction
    ``l``) unless a triangle of ``geometry`` lies on the segment between them.
    The ray starts at ``x + eps s n`` (``eps = shadow_ray_offset``; ``n`` the
    offset normal, ``s = +-1`` the side of its plane facing the light) and ends
    at ``(1 - SHADOW_TMAX_SHRINK)`` of the distance to ``y``, or at twice the
    scene's diameter (plus one) for a directional light.

    No ray is traced where the light cannot contribute anyway: outside
    ``mask``, where the shading normal faces away from the light or sample
    (``N.L <= 0``), and behind a one-sided area light; those entries are 1
    (they multiply a term that is zero).

    Args:
        points: (P, 3) where the model is evaluated; normals: (P, 3) offset normals
            (geometric normals where there are any).
        lights: the scene's local lights (positions are read as fixed values).
        geometry: a ``SceneGeometry`` (its ``vertices`` and ``faces`` occlude).
        backend: ``"auto"``, ``"jax"`` or ``"mitsuba"`` (see ``SHADOW_BACKENDS``).
        shading_normals: (P, 3) normals deciding ``N.L > 0`` (default ``normals``).
        mask: (P,) bool, points to trace at all (default all).

    Returns:
        A tuple with one float64 numpy array per light: (P,) for a delta light,
        (P, S) for an area light of S samples; 1 = visible, 0 = in shadow.
    """
    if backend not in SHADOW_BACKENDS:
        raise ValueError(f"unknown shadow back-end {backend!r}; choose one of {SHADOW_BACKENDS}")
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n_off = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n_shade = n_off if shading_normals is None else np.asarray(shading_normals, dtype=np.float64).reshape(-1, 3)
    P = x.shape[0]
    if n_off.shape[0] != P or n_shade.shape[0] != P:
        raise ValueError(f"shadow_visibility: points {x.shape}, normals {n_off.shape}, shading normals {n_shade.shape} disagree")
    keep = np.ones(P, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
    if keep.shape[0] != P:
        raise ValueError(f"shadow_visibility: mask has {keep.shape[0]} entries for {P} points")
    vertices = np.asarray(geometry.vertices, dtype=np.float64)
    faces = np.asarray(geometry.faces).reshape(-1, 3)
    eps = shadow_ray_offset(vertices)
    both = np.concatenate([vertices, x[keep]])
    diameter = float(np.linalg.norm(both.max(axis=0) - both.min(axis=0))) if both.size else 0.0
    far = 2.0 * diameter + 1.0

    plans = []
    for light in lights:
        kind, targets = _light_targets(light)
        keep_l = keep
        if isinstance(light, AreaLight):  # one-sided: nothing arrives behind the emitter's plane
            n_e = np.asarray(light.normal, dtype=np.float64)
            keep_l = keep & ((x - np.asarray(light.vertices, dtype=np.float64)[0]) @ n_e > 0.0)
        plans.append((kind, targets, keep_l))
    blocks = [(lo, min(lo + _POINT_BLOCK, P)) for lo in range(0, P, _POINT_BLOCK)]

    def needed(plan, lo, hi):
        kind, targets, keep_l = plan
        to = _towards(kind, targets, x[lo:hi])
        return to, _needed(to, n_shade[lo:hi], keep_l[lo:hi])

    # the back-end is chosen once, from the total number of rays that will be traced
    n_rays = sum(int(needed(plan, lo, hi)[1].sum()) for plan in plans for lo, hi in blocks) if faces.size else 0
    occluded = _occlusion_function(backend, float(n_rays) * faces.shape[0]) if n_rays else None
    vis = [np.ones((P, plan[1].shape[0])) for plan in plans]
    pending, pending_rays = [], 0

    def flush():
        nonlocal pending, pending_rays
        if pending:
            cat = lambda i: np.concatenate([item[i] for item in pending])  # noqa: E731
            blocked = np.asarray(occluded(cat(3), cat(4), cat(5), vertices, faces), dtype=bool).reshape(-1)
            at = 0
            for k, lo, need, start, _, _ in pending:
                count = start.shape[0]
                part = vis[k][lo : lo + need.shape[0]]
                part[need] = np.where(blocked[at : at + count], 0.0, 1.0)
                at += count
        pending, pending_rays = [], 0

    if occluded is not None:
        for k, plan in enumerate(plans):
            for lo, hi in blocks:
                to, need = needed(plan, lo, hi)
                if need.any():
                    start, d, t_end = _shadow_rays(plan[0], plan[1], x[lo:hi], n_off[lo:hi], need, to, eps, far)
                    pending.append((k, lo, need, start, d, t_end))
                    pending_rays += start.shape[0]
                    if pending_rays >= _RAY_BATCH:
                        flush()
        flush()
    return tuple(v if isinstance(light, AreaLight) else v[:, 0] for v, light in zip(vis, lights))
