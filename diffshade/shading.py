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

Neighbours: illumination.py (what light leaves a point), visibility.py (the
G-buffer), render.py (compiles and caches these).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from .illumination import apply_depth_cue, local_illumination

__all__ = ["SHADING_ALGORITHMS", "shade_components"]

SHADING_ALGORITHMS = ("flat", "gouraud", "phong")


class _PointMaterial(NamedTuple):
    ka: jnp.ndarray
    kd: jnp.ndarray
    ks: jnp.ndarray
    n: jnp.ndarray
    form: str


def evaluate(points, normals, material_ids, params, eye, effects):
    """``local_illumination`` at many points: three (N, 3) arrays (ambient, diffuse, specular).

    Materials are stacked along a leading axis and gathered by ``material_ids``.
    Scenes mixing Phong forms evaluate each form present and select per point.
    The depth cue is left out here: ``shade_components`` applies it per pixel.
    """
    mats = params.materials
    stack = {k: jnp.stack([getattr(m, k) for m in mats]) for k in ("ka", "kd", "ks", "n")}
    forms = tuple(dict.fromkeys(m.form for m in mats))
    form_of = jnp.asarray([forms.index(m.form) for m in mats], dtype=jnp.int32)

    def one(p, n_hat, mid):
        fields = {k: v[mid] for k, v in stack.items()}
        terms = [
            local_illumination(
                p, n_hat, eye, _PointMaterial(form=f, **fields), params.lights, params.ambient, None, effects
            )
            for f in forms
        ]
        if len(terms) == 1:
            return terms[0]
        k = form_of[mid]
        return tuple(jnp.select([k == i for i in range(len(forms))], [t[c] for t in terms]) for c in range(3))

    return jax.vmap(one)(points, normals, material_ids)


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


def shade_components(gbuf, geometry, params, eye, *, shading, effects):
    """Ambient, diffuse and specular images ``(H, W, 3)`` and the depth-cue blend term.

    Returns ``(ambient, diffuse, specular, fog)``; ``fog`` is the depth cue's
    ``(1 - alpha) I_dc`` (zero without a depth cue). Pixels that see no front
    face are zero in all four.
    """
    H, W = gbuf.shape
    if shading == "phong":
        flat = lambda a: a.reshape(H * W, *a.shape[2:])  # noqa: E731
        terms = evaluate(flat(gbuf.position), flat(gbuf.shading_normal), flat(gbuf.material_id), params, eye, effects)
        terms = tuple(t.reshape(H, W, 3) for t in terms)
    elif shading == "gouraud":
        per_vertex = evaluate(geometry.vertices, geometry.vertex_normals, geometry.vertex_material, params, eye, effects)
        terms = tuple(_interpolate_vertices(t, gbuf, geometry) for t in per_vertex)
    elif shading == "flat":
        per_face = evaluate(geometry.face_centroids, geometry.face_normals, geometry.face_material, params, eye, effects)
        terms = tuple(_gather_faces(t, gbuf, geometry) for t in per_face)
    else:
        raise ValueError(f"unknown shading algorithm {shading!r}; choose one of {SHADING_ALGORITHMS}")
    fog = jnp.zeros_like(terms[0])
    if "depth_cue" in effects and params.depth_cue is not None:
        # per pixel, at the pixel's eye distance, for every algorithm (like OpenGL fog)
        *terms, fog = apply_depth_cue(terms, gbuf.depth, params.depth_cue)
    mask = gbuf.front[..., None]
    return tuple(jnp.where(mask, t, 0.0) for t in (*terms, fog))
