"""The geometry stage's products: the G-buffer of primary visibility and the shadow-ray visibility.

Produces a ``GBuffer`` (per pixel: face id, barycentrics, depth, position,
geometric and interpolated normal, view direction, material id, coverage), the
``SceneGeometry`` (all shapes' meshes concatenated) that flat and Gouraud
shading evaluate on, and the shadow-ray visibility of every light (or light
sample) at the points where the shading stage evaluates the model
(``shadow_visibility``). Nothing here is differentiated: material fitting keeps
geometry, camera and light positions fixed, so the shading stage
(``diffshade.shading``) takes these arrays as constants.

Every ray goes through the one ray-query interface (``_backends.py``):
``gbuffer`` asks ``ray_backend(backend, ..., query="primary").primary(camera,
pixels=samples)`` (the whole film, or some of its samples),
``shadow_visibility`` asks ``occluded`` of the rays it builds from each light's
own ``shadow_targets()`` (no dispatch on the light's type here), over the mesh
and any analytic spheres it is given (the ray tracer's); the offsets
come from ``_epsilons.py``. ``sphere_gbuffer`` is the exact analytic sphere
(ray/sphere per pixel, no mesh): the reference that tessellated spheres are
measured against.

Neighbours: scene/camera.py (pixel rays), scene/mesh.py (meshes),
scene/lights.py (``shadow_targets``), _backends.py (the ray queries),
_epsilons.py, ``diffshade.shading`` (``shading_points``: where shadow rays
start; reads the G-buffer).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._validate import check_memory, shading_dtype
from .._xla import device_array
from ..scene import concatenate, normalize_rows
from ._backends import GEOMETRY_BACKENDS, ray_backend
from ._epsilons import SHADOW_TMAX_SHRINK, shadow_ray_offset

__all__ = [
    "GBuffer",
    "SceneGeometry",
    "scene_geometry",
    "gbuffer",
    "sphere_gbuffer",
    "shadow_visibility",
    "pixel_samples",
    "checked_pixel_indices",
    "take_samples",
    "sphere_extent",
]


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
        view_dir (H, W, 3): unit vector from the hit back along the ray (= -ray
            direction): the ``V`` of the shading model at the hit.
        eye (3,): the point the primary rays start from (the camera's origin).
            Flat and Gouraud shading evaluate at face centroids and vertices,
            not at hits, so their ``V`` is the direction from there to ``eye``.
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
    eye: jnp.ndarray
    material_id: jnp.ndarray
    hit: jnp.ndarray
    front: jnp.ndarray

    @property
    def shape(self):
        return self.face_id.shape

    def at_samples(self, index) -> "GBuffer":
        """The G-buffer at the (super)samples ``index`` (flat indices into ``shape``; any shape, e.g. ``pixel_samples``'s)."""
        fields = {f: take_samples(getattr(self, f), index) for f in _PER_SAMPLE}
        return GBuffer(eye=self.eye, **fields)


#: The GBuffer fields with one entry per (super)sample (all but ``eye``).
_PER_SAMPLE = ("face_id", "barycentric", "depth", "position", "geometric_normal", "shading_normal", "view_dir", "material_id", "hit", "front")


def take_samples(a, index):
    """``a`` (H, W, ...) per (super)sample at the flat sample indices ``index``: ``index.shape + a.shape[2:]``.

    Gathered on the host (a geometry-stage array is a constant): an eager JAX
    gather dispatches a small compiled program per array (``_xla.device_array``).
    """
    host = np.asarray(a)
    return device_array(host.reshape(-1, *host.shape[2:])[np.asarray(index)])


def pixel_samples(idx, supersample: int, film) -> np.ndarray:
    """(s, P s) flat indices into the ``(s H, s W)`` film ``film`` of the ``s x s`` samples of the pixels ``idx``.

    ``idx`` (P,) are flat indices into the ``H x W`` image. Sample (i, j) of
    pixel ``idx[p]`` is at ``[i, p s + j]``, so that an ``s x s`` box filter of
    an array laid out so gives ``(1, P)`` in the order of ``idx``: a shading
    stage run on those samples alone shades those pixels alone
    (``Renderer.at_pixels``, a fit's masked pixels).
    """
    s = int(supersample)
    H, W = film[0] // s, film[1] // s
    py, px = np.divmod(checked_pixel_indices(idx, H, W), W)
    rows = py[None, :, None] * s + np.arange(s)[:, None, None]  # (s, P, 1)
    cols = px[None, :, None] * s + np.arange(s)[None, None, :]  # (1, P, s)
    return (rows * (W * s) + cols).reshape(s, -1)


#: Memory a render needs per (super)sample, for the estimate before the G-buffer is made: the
#: G-buffer (~140 B in float64), the rays and the shading stage's temporaries. 560 B measured
#: (peak resident memory of a 2048 x 2048 ``three_lights`` render, three lights with shadows).
BYTES_PER_SAMPLE = 600


def checked_pixel_indices(idx, H: int, W: int) -> np.ndarray:
    """``idx`` as int64 flat pixel indices into an ``H x W`` image: a ValueError unless 1 or more, all inside."""
    idx = np.asarray(idx).reshape(-1)
    if idx.size == 0 or not np.issubdtype(idx.dtype, np.integer) or idx.min() < 0 or idx.max() >= H * W:
        got = f"{idx.size} of dtype {idx.dtype}" + (f" from {idx.min()} to {idx.max()}" if idx.size else "")
        raise ValueError(f"pixel indices must be 1 or more integers from 0 to {H * W - 1} (a {W} x {H} image), got {got}")
    return idx.astype(np.int64)


def _float_dtype(dtype):
    return shading_dtype(dtype, "gbuffer")


def _as_gbuffer(face_id, bary, depth, position, n_geo, n_shade, view, eye, material, dtype) -> GBuffer:
    hit = face_id >= 0
    front = hit & (np.sum(n_geo * view, axis=-1) > 0)
    f = lambda a: device_array(a, dtype)  # noqa: E731
    return GBuffer(
        face_id=device_array(face_id, np.int32),
        barycentric=f(bary),
        depth=f(depth),
        position=f(position),
        geometric_normal=f(n_geo),
        shading_normal=f(n_shade),
        view_dir=f(view),
        eye=f(eye),
        material_id=device_array(material, np.int32),
        hit=device_array(hit),
        front=device_array(front),
    )


def gbuffer(camera, geometry: SceneGeometry, *, supersample: int = 1, backend: str = "auto", dtype=None,
            samples=None) -> GBuffer:
    """Primary visibility of ``geometry`` seen by ``camera``, as a G-buffer.

    With ``supersample = s`` the film is ``s W x s H`` (the sub-pixel centres of an
    ``s x s`` grid in every pixel); the renderer box-filters the shaded result.
    ``backend``: ``"auto"``, ``"jax"`` or ``"mitsuba"`` (module docstring).
    ``samples``: None for the whole film; else flat indices into the ``(s H, s W)``
    film (any shape, as ``Film.at_pixels`` gives them): the G-buffer at those
    samples alone, ``gbuffer(...).at_samples(samples)``, for which the Mitsuba
    back-end casts those samples' rays only (the default render's edge pixels).
    """
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    check_memory(
        BYTES_PER_SAMPLE * float(camera.width * s) * float(camera.height * s),
        f"a {camera.width} x {camera.height} film at {s} x {s} samples per pixel", "the film's width and height, or supersample",
    )
    cam = camera if s == 1 else camera.with_film(camera.width * s, camera.height * s)
    # the whole film's work: the JAX z-buffer rasterises it all, some samples or not
    work = float(geometry.faces.shape[0]) * cam.width * cam.height
    rays = ray_backend(backend, geometry.vertices, geometry.faces, work=work, query="primary")
    if samples is not None:
        samples = np.asarray(samples)
        checked_pixel_indices(samples, cam.height, cam.width)
    frag = rays.primary(cam, pixels=samples)  # float64 t and barycentrics in both
    face_id = np.asarray(frag.face_id)
    hit = face_id >= 0
    fid = np.where(hit, face_id, 0)
    bary = np.where(hit[..., None], np.asarray(frag.barycentric, dtype=np.float64), 0.0)
    tri = geometry.faces[fid]  # (..., 3) vertex indices
    position = np.einsum("...k,...kc->...c", bary, geometry.vertices[tri])
    n_shade = normalize_rows(np.einsum("...k,...kc->...c", bary, geometry.vertex_normals[tri]))
    n_geo = geometry.face_normals[fid]
    _, dirs = cam.rays(np.float64, pixels=samples)
    hit3 = hit[..., None]
    return _as_gbuffer(
        face_id,
        bary,
        np.where(hit, np.asarray(frag.t, dtype=np.float64), 0.0),
        np.where(hit3, position, 0.0),
        np.where(hit3, n_geo, 0.0),
        np.where(hit3, n_shade, 0.0),
        np.where(hit3, -dirs, 0.0),
        np.asarray(cam.origin, dtype=np.float64),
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
        origin,
        np.zeros(hit.shape, dtype=np.int32),
        _float_dtype(dtype),
    )


#: Points per block when shadow rays are built (bounds the (points, samples, 3) temporaries).
_POINT_BLOCK = 1 << 14
#: Rays handed to the back-end per call: few calls (the Mitsuba back-end builds its BVH per
#: call) while the batch's arrays stay near 200 MiB (7 float64 per ray).
_RAY_BATCH = 1 << 22


def sphere_extent(centres, radii) -> tuple:
    """The two corners of each sphere's bounding box ``(S, 3)`` each: what a sphere adds to a scene's extent."""
    c = np.asarray(centres, np.float64).reshape(-1, 3)
    r = np.asarray(radii, np.float64).reshape(-1, 1)
    return c - r, c + r


def _towards(aim, x):
    """(c, S, 3) vectors from the points ``x`` (c, 3) towards the light's targets (unit for a light at infinity)."""
    if aim.at_infinity:
        return np.broadcast_to(aim.targets[None, :, :], (x.shape[0], *aim.targets.shape))
    return aim.targets[None, :, :] - x[:, None, :]


def _needed(to, n_shade, keep):
    """(c, S) bool: rays worth tracing, where the shading normal sees the light (``N.L > 0``)."""
    return keep[:, None] & (np.einsum("pc,psc->ps", n_shade, to) > 0.0)


def _shadow_rays(aim, x, n_off, need, to, eps, far):
    """``(origins, unit directions, tmax)`` of the needed rays, leaving each surface on the light's side."""
    side = np.where(np.einsum("pc,psc->ps", n_off, to) >= 0.0, 1.0, -1.0)
    idx = np.nonzero(need)
    start = x[idx[0]] + eps * side[idx][:, None] * n_off[idx[0]]
    if aim.at_infinity:
        return start, to[idx], np.full(start.shape[0], far)
    seg = aim.targets[idx[1]] - start
    length = np.linalg.norm(seg, axis=-1)
    d = seg / np.where(length > 0.0, length, 1.0)[:, None]
    return start, d, (1.0 - SHADOW_TMAX_SHRINK) * length  # 0 for a light at the origin: nothing in between


def shadow_visibility(points, normals, lights, geometry, *, backend="auto", shading_normals=None, mask=None,
                      spheres=None) -> tuple:
    """Shadow-ray visibility of every light (per sample for area lights) at ``points``.

    A point ``x`` sees light sample ``y`` (or a directional light's direction
    ``l``) unless a triangle of ``geometry`` lies on the segment between them.
    The ray starts at ``x + eps s n`` (``eps = shadow_ray_offset``; ``n`` the
    offset normal, ``s = +-1`` the side of its plane facing the light) and ends
    at ``(1 - SHADOW_TMAX_SHRINK)`` of the distance to ``y``, or at twice the
    scene's diameter (plus one) for a directional light.

    Each light says where its rays go (``light.shadow_targets()``: its
    position, its direction, or its samples and emitting plane). No ray is
    traced where the light cannot contribute anyway: outside ``mask``, where
    the shading normal faces away from the light or sample (``N.L <= 0``), and
    where the light does not reach (behind a one-sided area light); those
    entries are 1 (they multiply a term that is zero). The rays are cast by
    ``ray_backend(backend, ..., query="occluded")``, chosen once from their
    total number.

    Args:
        points: (P, 3) where the model is evaluated; normals: (P, 3) offset normals
            (geometric normals where there are any).
        lights: the scene's local lights (positions are read as fixed values).
        geometry: a ``SceneGeometry`` (its ``vertices`` and ``faces`` occlude).
        backend: ``"auto"``, ``"jax"`` or ``"mitsuba"`` (``ray_backend``).
        shading_normals: (P, 3) normals deciding ``N.L > 0`` (default ``normals``).
        mask: (P,) bool, points to trace at all (default all).
        spheres: None, or analytic spheres ``(centres (S, 3), radii (S,))`` that occlude
            too (the ray tracer's; ``ray_backend``'s ``spheres``).

    Returns:
        A tuple with one float64 numpy array per light: (P,) for a delta light,
        (P, S) for a light of S samples (``ShadowTargets.sampled``); 1 = visible, 0 = in shadow.
    """
    if backend not in GEOMETRY_BACKENDS:
        raise ValueError(f"unknown shadow back-end {backend!r}; choose one of {GEOMETRY_BACKENDS}")
    x = np.asarray(points, dtype=np.float64).reshape(-1, 3)
    n_off = np.asarray(normals, dtype=np.float64).reshape(-1, 3)
    n_shade = n_off if shading_normals is None else np.asarray(shading_normals, dtype=np.float64).reshape(-1, 3)
    P = x.shape[0]
    if n_off.shape[0] != P or n_shade.shape[0] != P:
        raise ValueError(f"shadow_visibility: points {x.shape}, normals {n_off.shape}, shading normals {n_shade.shape} disagree")
    keep = np.ones(P, dtype=bool) if mask is None else np.asarray(mask, dtype=bool).reshape(-1)
    if keep.shape[0] != P:
        raise ValueError(f"shadow_visibility: mask has {keep.shape[0]} entries for {P} points")
    vertices = np.asarray(geometry.vertices, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(geometry.faces).reshape(-1, 3)
    extent = vertices if spheres is None else np.concatenate([vertices, *sphere_extent(*spheres)])
    eps = shadow_ray_offset(extent)
    both = np.concatenate([extent, x[keep]])
    diameter = float(np.linalg.norm(both.max(axis=0) - both.min(axis=0))) if both.size else 0.0
    far = 2.0 * diameter + 1.0

    aims = [light.shadow_targets() for light in lights]
    plans = [(aim, keep & aim.reaches(x)) for aim in aims]
    blocks = [(lo, min(lo + _POINT_BLOCK, P)) for lo in range(0, P, _POINT_BLOCK)]

    def needed(plan, lo, hi):
        aim, keep_l = plan
        to = _towards(aim, x[lo:hi])
        return to, _needed(to, n_shade[lo:hi], keep_l[lo:hi])

    # the back-end is chosen once, from the total number of rays that will be traced
    n_prims = faces.shape[0] + (0 if spheres is None else len(spheres[1]))
    n_rays = sum(int(needed(plan, lo, hi)[1].sum()) for plan in plans for lo, hi in blocks) if n_prims else 0
    rays = None
    if n_rays:
        rays = ray_backend(backend, vertices, faces, work=float(n_rays) * n_prims, query="occluded", spheres=spheres)
    vis = [np.ones((P, aim.targets.shape[0])) for aim in aims]
    pending, pending_rays = [], 0

    def flush():
        nonlocal pending, pending_rays
        if pending:
            cat = lambda i: np.concatenate([item[i] for item in pending])  # noqa: E731
            blocked = rays.occluded(cat(3), cat(4), cat(5))
            at = 0
            for k, lo, need, start, _, _ in pending:
                count = start.shape[0]
                part = vis[k][lo : lo + need.shape[0]]
                part[need] = np.where(blocked[at : at + count], 0.0, 1.0)
                at += count
        pending, pending_rays = [], 0

    if rays is not None:
        for k, plan in enumerate(plans):
            for lo, hi in blocks:
                to, need = needed(plan, lo, hi)
                if need.any():
                    start, d, t_end = _shadow_rays(plan[0], x[lo:hi], n_off[lo:hi], need, to, eps, far)
                    pending.append((k, lo, need, start, d, t_end))
                    pending_rays += start.shape[0]
                    if pending_rays >= _RAY_BATCH:
                        flush()
        flush()
    return tuple(v if aim.sampled else v[:, 0] for v, aim in zip(vis, aims))
