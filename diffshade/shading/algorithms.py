"""Shading algorithms: *where* the local illumination model is evaluated.

- ``flat``: once per face, at its centroid, with the face normal; every pixel of
  the face gets that colour.
- ``gouraud``: at the vertices, with the vertex normals; the colours are
  interpolated across each triangle with the pixel's barycentric weights (the
  classic scanline interpolation; ours is perspective-correct, as a ray caster's
  barycentrics are, which differs from screen-space interpolation only by the
  triangle's depth variation).
- ``phong``: normals interpolated and renormalised (in the G-buffer), the model
  evaluated at every pixel.

All three share one evaluation helper, which ``vmap``s ``local_illumination``
(illumination.py) over points. Pure functions of the G-buffer, the scene
geometry and the shading parameters: this is the differentiable stage.

The view direction ``V`` comes from the G-buffer, never from a camera: at a
pixel (``phong``) it is ``GBuffer.view_dir``, back along the ray that found the
hit, which is what a secondary ray's hit must be shaded with; at a vertex or
face centroid (``gouraud``, ``flat``), which no ray hit, it is the direction
from that point to the G-buffer's ``eye``, the origin of its primary rays.

Shadows: ``shading_points`` says where each algorithm evaluates the model
(pixels, vertices or face centroids), which is also where the geometry stage
traces shadow rays (``diffshade.render`` glues the two). The resulting visibility (one
array per light, leading axis = those points) multiplies each light's, or
light sample's, arriving intensity. An area light's visible surface adds its
emitted radiance ``L_e`` to the pixels of its shape (``emission``), as Mitsuba
shows an emitter to the camera.

Neighbours: illumination.py (what light leaves a point), ``diffshade.visibility``
(the G-buffer and shadow rays), ``diffshade.render`` (compiles and caches these).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .._numerics import safe_normalize
from .illumination import apply_depth_cue, local_illumination

__all__ = ["SHADING_ALGORITHMS", "shade_components", "shading_points", "ShadingPoints", "evaluate"]

SHADING_ALGORITHMS = ("flat", "gouraud", "phong")


class _PointMaterial(NamedTuple):
    ka: jnp.ndarray
    kd: jnp.ndarray
    ks: jnp.ndarray
    n: jnp.ndarray
    form: str


class ShadingPoints(NamedTuple):
    """Where an algorithm evaluates the local model (also where shadow rays start).

    Attributes:
        points (N, 3): positions; normals (N, 3): the shading normals used there;
        offset_normals (N, 3): the normals whose side a shadow ray leaves from
            (geometric where there is one: the face's, or the vertex normal);
        view_dirs (N, 3): unit ``V`` there (module docstring);
        material_ids (N,): shape index; mask (N,) bool: points that are shaded at all.
    """

    points: jnp.ndarray
    normals: jnp.ndarray
    offset_normals: jnp.ndarray
    view_dirs: jnp.ndarray
    material_ids: jnp.ndarray
    mask: jnp.ndarray


def shading_points(shading, gbuf, geometry) -> ShadingPoints:
    """The points ``shading`` evaluates the model at: pixels (phong), vertices (gouraud), faces (flat)."""
    if shading == "phong":
        H, W = gbuf.shape
        flat = lambda a: a.reshape(H * W, *a.shape[2:])  # noqa: E731
        return ShadingPoints(
            flat(gbuf.position),
            flat(gbuf.shading_normal),
            flat(gbuf.geometric_normal),
            flat(gbuf.view_dir),
            flat(gbuf.material_id),
            flat(gbuf.front),
        )
    if shading == "gouraud":
        mask = jnp.ones(geometry.vertices.shape[0], dtype=bool)
        v = geometry.vertices
        return ShadingPoints(v, geometry.vertex_normals, geometry.vertex_normals, _to_eye(v, gbuf), geometry.vertex_material, mask)
    if shading == "flat":
        mask = jnp.ones(geometry.face_centroids.shape[0], dtype=bool)
        c = geometry.face_centroids
        return ShadingPoints(c, geometry.face_normals, geometry.face_normals, _to_eye(c, gbuf), geometry.face_material, mask)
    raise ValueError(f"unknown shading algorithm {shading!r}; choose one of {SHADING_ALGORITHMS}")


def _to_eye(points, gbuf):
    """(N, 3) unit directions from mesh points to the G-buffer's eye (``V`` where no ray hit)."""
    return jax.vmap(safe_normalize)(gbuf.eye - points)


def evaluate(points, normals, view_dirs, material_ids, params, effects, visibility=None):
    """``local_illumination`` at many points: three (N, 3) arrays (ambient, diffuse, specular).

    ``view_dirs`` (N, 3) are the unit ``V`` at the points (``ShadingPoints.view_dirs``).
    Materials are stacked along a leading axis and gathered by ``material_ids``.
    Scenes mixing Phong forms evaluate each form present and select per point.
    The depth cue is left out here: ``shade_components`` applies it per pixel.
    ``visibility``: None, or one array per light with leading axis N ((N,) or (N, S)).
    """
    mats = params.materials
    stack = {k: jnp.stack([getattr(m, k) for m in mats]) for k in ("ka", "kd", "ks", "n")}
    forms = tuple(dict.fromkeys(m.form for m in mats))
    form_of = jnp.asarray([forms.index(m.form) for m in mats], dtype=jnp.int32)

    def one(p, n_hat, v_hat, mid, vis):
        fields = {k: v[mid] for k, v in stack.items()}
        # local_illumination takes a point towards the viewer and normalises ``it - p``;
        # p + V is such a point (the depth cue, which would read its distance, is off here)
        towards = p + v_hat
        terms = [
            local_illumination(
                p, n_hat, towards, _PointMaterial(form=f, **fields), params.lights, params.ambient, None, effects, vis
            )
            for f in forms
        ]
        if len(terms) == 1:
            return terms[0]
        k = form_of[mid]
        return tuple(jnp.select([k == i for i in range(len(forms))], [t[c] for t in terms]) for c in range(3))

    return jax.vmap(one)(points, normals, view_dirs, material_ids, visibility)


def _gather_faces(values, gbuf, geometry):
    """Per-pixel value of a per-face quantity: ``values[face_id]``."""
    fid = jnp.maximum(gbuf.face_id, 0)
    return values[fid]


def _interpolate_vertices(values, gbuf, geometry):
    """Per-pixel barycentric interpolation of a per-vertex quantity."""
    fid = jnp.maximum(gbuf.face_id, 0)
    tri = geometry.faces[fid]  # (H, W, 3)
    w = gbuf.barycentric
    # written out rather than an einsum over k: see _numerics.dot3
    return w[..., 0:1] * values[tri[..., 0]] + w[..., 1:2] * values[tri[..., 1]] + w[..., 2:3] * values[tri[..., 2]]


def shade_components(gbuf, geometry, params, *, shading, effects, visibility=None, emitters=()):
    """Ambient, diffuse and specular images ``(H, W, 3)``, the depth-cue blend term and emission.

    Returns ``(ambient, diffuse, specular, fog, emission)``; ``fog`` is the depth
    cue's ``(1 - alpha) I_dc`` (zero without a depth cue); ``emission`` is
    ``L_e`` of each area light on the front-facing pixels of its shape
    (``emitters``: static ``(light index, shape index)`` pairs). Pixels that
    see no front face are zero in all five. ``visibility``: per light, at the
    points of ``shading_points(shading, ...)`` (None: no shadows).
    """
    at = shading_points(shading, gbuf, geometry)
    terms = evaluate(at.points, at.normals, at.view_dirs, at.material_ids, params, effects, visibility)
    if shading == "phong":
        H, W = gbuf.shape
        terms = tuple(t.reshape(H, W, 3) for t in terms)
    elif shading == "gouraud":
        terms = tuple(_interpolate_vertices(t, gbuf, geometry) for t in terms)
    else:
        terms = tuple(_gather_faces(t, gbuf, geometry) for t in terms)
    emission = jnp.zeros_like(terms[0])
    for light_index, shape_index in emitters:
        shows = (gbuf.material_id == shape_index)[..., None]
        emission = emission + jnp.where(shows, params.lights[light_index].intensity, 0.0)
    terms = (*terms, emission)
    fog = jnp.zeros_like(terms[0])
    if "depth_cue" in effects and params.depth_cue is not None:
        # per pixel, at the pixel's eye distance, for every algorithm (like OpenGL fog)
        *terms, fog = apply_depth_cue(terms, gbuf.depth, params.depth_cue)
    a, d, s, e = terms
    mask = gbuf.front[..., None]
    return tuple(jnp.where(mask, t, 0.0) for t in (a, d, s, fog, e))
