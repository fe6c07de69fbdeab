"""The geometry stage: everything that depends only on geometry and camera, run once.

Produces a ``GBuffer`` (per pixel: face id, barycentrics, depth, position,
geometric and interpolated normal, view direction, material id, coverage) and
the ``SceneGeometry`` (all shapes' meshes concatenated) that flat and Gouraud
shading evaluate on. Nothing here is differentiated: material fitting keeps
geometry and camera fixed, so the shading stage (shading.py) takes these arrays
as constants.

Back-ends: ``"jax"`` (the z-buffer rasterizer of ``_raster.py``: exact pixel-ray
casting, tiled so memory stays bounded). ``sphere_gbuffer`` is the exact
analytic sphere (ray/sphere per pixel, no mesh): the reference that tessellated
spheres are measured against.

Neighbours: camera.py (pixel rays), geometry.py (meshes), _raster.py, shading.py.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .geometry import _normalize_rows, concatenate

__all__ = ["GBuffer", "SceneGeometry", "scene_geometry", "gbuffer", "sphere_gbuffer"]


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
        face_normals=_normalize_rows(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])),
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


def gbuffer(camera, geometry: SceneGeometry, *, supersample: int = 1, backend: str = "jax", dtype=None) -> GBuffer:
    """Rasterise ``geometry`` seen by ``camera`` into a G-buffer.

    With ``supersample = s`` the film is ``s W x s H`` (the sub-pixel centres of an
    ``s x s`` grid in every pixel); the renderer box-filters the shaded result.
    """
    if backend != "jax":
        raise ValueError(f"unknown geometry back-end {backend!r}; available: 'jax'")
    s = int(supersample)
    if s < 1:
        raise ValueError(f"supersample must be a positive integer, got {supersample}")
    from ._raster import rasterize  # noqa: PLC0415 (keeps the package importable on its own)

    cam = camera if s == 1 else camera.with_film(camera.width * s, camera.height * s)
    frag = rasterize(cam, geometry.vertices, geometry.faces)  # float64 when x64 is on
    face_id = np.asarray(frag.face_id)
    hit = face_id >= 0
    fid = np.where(hit, face_id, 0)
    bary = np.where(hit[..., None], np.asarray(frag.barycentric, dtype=np.float64), 0.0)
    tri = geometry.faces[fid]  # (H, W, 3) vertex indices
    position = np.einsum("hwk,hwkc->hwc", bary, geometry.vertices[tri])
    n_shade = _normalize_rows(np.einsum("hwk,hwkc->hwc", bary, geometry.vertex_normals[tri]))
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
