"""The ray tracer's shading stage: the tree's nodes recomputed on their recorded primitives, and folded.

With the tree's structure fixed (``_tree.py``), every continuous quantity is a
differentiable function of the parameters, computed level by level from the
camera rays down:

- the hit of a ray ``o + t d`` on its recorded primitive: on a triangle's
  plane ``t = (v0 - o) . n / (d . n)``, with the barycentrics of the hit for the
  shading normal; on a sphere the recorded root of ``|o + t d - c| = r``, normal
  ``(p - c) / r``;
- its children: the mirror direction ``reflect(d, n)`` and Snell's
  ``refract(d, n, eta)`` (``_numerics``), ``n`` the shading normal on the
  ray's side and ``eta = 1 / ior`` entering, ``ior`` leaving; each starts
  ``eps`` off the surface on its side, as traced;
- the weights ``w_r = kr + kt F`` and ``w_t = kt (1 - F)``, ``F`` the exact
  dielectric reflectance (``fresnel=True``), else 1 under total internal
  reflection and 0 elsewhere (the seed's constants).

Then, from the deepest level up, ``I = local + w_r I_reflected + w_t I_transmitted``
(a ``segment_sum`` of the children into their parents): ``local`` is the
raster's local model (``shading.evaluate``: ambient, Lambert, the Phong forms,
attenuation, spot, area lights) at front-facing hits, with the shadow
visibility traced for the node, plus the radiance of an area light's own
surface. A ray that hits nothing returns 0 (no environment), as a primary ray does.

Neighbours: ``_tree.py`` (the structure), ``diffshade.shading`` (``evaluate``),
``_numerics.py`` (every singular formula: ``safe_div``, ``safe_sqrt``,
``safe_normalize``, ``refract``, ``fresnel_dielectric``).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import (
    dot3,
    fresnel_dielectric,
    reflect,
    refract,
    safe_div,
    safe_normalize,
    safe_sqrt,
    total_internal_reflection,
)
from .._xla import device_array
from ..shading import evaluate
from ._tree import REFLECTED, RayTree

__all__ = ["NodeArrays", "Node", "node_arrays", "descend", "fold", "changed", "BARY_SLACK"]


class NodeArrays(eqx.Module):
    """One level's recorded structure as device arrays (the shading stage's constants).

    Per node: ``parent``, ``reflected`` (bool: a reflected, not a transmitted, ray),
    ``shape``, ``hit``, ``front``, ``tir`` (totally reflected when traced), ``transmits``
    (its material's ``kt`` is not zero), ``on_sphere``; the triangle's ``v0``,
    ``normal``, edges ``e1``, ``e2``, the inverse of their Gram determinant
    ``inv_gram`` and ``vertex_normals`` (N, 3, 3); the sphere's ``centre``,
    ``radius`` and ``root`` (-1 near, +1 far); ``visibility`` and ``crossed`` as in ``_tree.Level``.
    """

    parent: jnp.ndarray
    reflected: jnp.ndarray
    shape: jnp.ndarray
    hit: jnp.ndarray
    front: jnp.ndarray
    tir: jnp.ndarray
    transmits: jnp.ndarray
    on_sphere: jnp.ndarray
    v0: jnp.ndarray
    normal: jnp.ndarray
    e1: jnp.ndarray
    e2: jnp.ndarray
    gram: jnp.ndarray
    inv_gram: jnp.ndarray
    vertex_normals: jnp.ndarray
    centre: jnp.ndarray
    radius: jnp.ndarray
    root: jnp.ndarray
    visibility: tuple | None
    crossed: tuple | None


def node_arrays(tree: RayTree, materials, dtype) -> tuple:
    """The tree's levels as ``NodeArrays`` of ``dtype`` (floats) on the device."""
    prims = tree.prims
    transmits = np.array([m.has_transmission for m in materials])
    out = []
    for lv in tree.levels:
        n = lv.face.shape[0]
        f = np.where(lv.face >= 0, lv.face, 0)
        s = np.where(lv.sphere >= 0, lv.sphere, 0)
        on_face = lv.face >= 0
        if prims.faces.shape[0]:
            tri = prims.vertices[prims.faces[f]]  # (N, 3, 3)
            vn = prims.vertex_normals[prims.faces[f]]
            normal = prims.face_normals[f]
        else:
            tri, vn, normal = np.zeros((n, 3, 3)), np.zeros((n, 3, 3)), np.zeros((n, 3))
        mask3 = on_face[:, None]
        v0 = np.where(mask3, tri[:, 0], 0.0)
        e1 = np.where(mask3, tri[:, 1] - tri[:, 0], 0.0)
        e2 = np.where(mask3, tri[:, 2] - tri[:, 0], 0.0)
        d00, d01, d11 = (np.einsum("nc,nc->n", a, b) for a, b in ((e1, e1), (e1, e2), (e2, e2)))
        det = d00 * d11 - d01 * d01
        inv = np.where(det > 0, 1.0 / np.where(det > 0, det, 1.0), 0.0)
        if prims.radii.size:
            centre, radius = prims.centres[s], prims.radii[s]
        else:
            centre, radius = np.zeros((n, 3)), np.ones(n)
        on_sphere = lv.sphere >= 0
        fl = lambda a: device_array(np.asarray(a, np.float64), dtype)  # noqa: E731
        out.append(NodeArrays(
            parent=device_array(np.maximum(lv.parent, 0), np.int32),
            reflected=device_array(lv.branch == REFLECTED),
            shape=device_array(lv.shape, np.int32),
            hit=device_array(lv.hit),
            front=device_array(lv.front),
            tir=device_array(lv.tir),
            transmits=device_array(transmits[lv.shape]),
            on_sphere=device_array(on_sphere),
            v0=fl(v0), normal=fl(np.where(mask3, normal, 0.0)), e1=fl(e1), e2=fl(e2),
            gram=fl(np.stack([d00, d01, d11], axis=1)), inv_gram=fl(inv),
            vertex_normals=fl(np.where(on_face[:, None, None], vn, 0.0)),
            centre=fl(np.where(on_sphere[:, None], centre, 0.0)), radius=fl(np.where(on_sphere, radius, 1.0)),
            root=fl(lv.root),
            visibility=None if lv.visibility is None else tuple(fl(v) for v in lv.visibility),
            crossed=None if lv.crossed is None else tuple(fl(c) for c in lv.crossed),
        ))  # fmt: skip
    return tuple(out)


def _hits(a: NodeArrays, o, d):
    """``(p, n_geo, n_shade)`` of rays ``o + t d`` on their recorded primitives (module docstring)."""
    # triangle: the plane, and the barycentrics of the hit for the interpolated normal
    t_plane = safe_div(dot3(a.v0 - o, a.normal), dot3(d, a.normal))
    # sphere: the recorded root of t^2 - 2 b t + c = 0
    oc = o - a.centre
    b = -dot3(oc, d)
    disc = b * b - (dot3(oc, oc) - a.radius * a.radius)
    t_sphere = b + a.root * safe_sqrt(disc)
    t = jnp.where(a.on_sphere, t_sphere, t_plane)
    p = o + t[:, None] * d
    w = p - a.v0
    d20, d21 = dot3(w, a.e1), dot3(w, a.e2)
    d00, d01, d11 = a.gram[:, 0], a.gram[:, 1], a.gram[:, 2]
    b1 = (d11 * d20 - d01 * d21) * a.inv_gram
    b2 = (d00 * d21 - d01 * d20) * a.inv_gram
    bary = jnp.stack([1.0 - b1 - b2, b1, b2], axis=1)
    n_interp = jax.vmap(safe_normalize)(jnp.einsum("nk,nkc->nc", bary, a.vertex_normals))
    n_sphere = (p - a.centre) / a.radius[:, None]
    n_geo = jnp.where(a.on_sphere[:, None], n_sphere, a.normal)
    n_shade = jnp.where(a.on_sphere[:, None], n_sphere, n_interp)
    return p, n_geo, n_shade


def _visibility(a: NodeArrays, params, transparent):
    """Per light the nodes' visibility: the opaque one, times each crossed transparent shape's ``kt`` (RGB then)."""
    if a.visibility is None:
        return None
    if a.crossed is None:
        return a.visibility
    kts = jnp.stack([params.materials[int(t)].kt for t in transparent])  # (T, 3)
    out = []
    for vis, crossed in zip(a.visibility, a.crossed):
        through = jnp.prod(1.0 - crossed[..., None] * (1.0 - kts), axis=-2)  # (..., 3)
        out.append(vis[..., None] * through)
    return tuple(out)


def _weights(params, shape, cos_i, front, dtype):
    """``(w_r (N, 3), w_t (N, 3), eta (N,), tir (N,))`` at the nodes: module docstring's weights."""
    mats = params.materials
    kr = jnp.stack([m.kr for m in mats])[shape]
    kt = jnp.stack([m.kt for m in mats])[shape]
    ior = jnp.stack([jnp.asarray(m.ior, dtype) for m in mats])[shape]
    eta = jnp.where(front, 1.0 / ior, ior)
    tir = total_internal_reflection(cos_i, eta)
    F = jnp.where(tir, 1.0, 0.0)
    fresnel = np.array([m.fresnel for m in mats])
    if fresnel.any():
        F = jnp.where(jnp.asarray(fresnel)[shape], fresnel_dielectric(cos_i, eta), F)
    return kr + kt * F[:, None], kt * (1.0 - F[:, None]), eta, tir


class Node(NamedTuple):
    """One level's rays and hits, recomputed from the parameters (``descend``)."""

    o: jnp.ndarray
    d: jnp.ndarray
    p: jnp.ndarray
    n_geo: jnp.ndarray
    n_shade: jnp.ndarray
    w_r: jnp.ndarray
    w_t: jnp.ndarray
    tir: jnp.ndarray


def descend(levels: tuple, params, *, origin, directions, eps):
    """Every level's ``Node``, from the camera rays down (module docstring)."""
    dtype = directions.dtype
    o, d = jnp.broadcast_to(origin, directions.shape), directions
    out, above = [], None
    for k, a in enumerate(levels):
        if k:  # this level's rays leave their parents' hits
            d_p, p_p, g_p, n_p, eta_p, side_p = (x[a.parent] for x in above)
            transmitted, _ = refract(d_p, n_p, eta_p)
            d = jax.vmap(safe_normalize)(jnp.where(a.reflected[:, None], reflect(d_p, n_p), transmitted))
            o = p_p + (eps * jnp.where(a.reflected, 1.0, -1.0) * side_p)[:, None] * g_p
        p, n_geo, n_shade = _hits(a, o, d)
        side = jnp.where(a.front, 1.0, -1.0)
        n_face = side[:, None] * n_shade  # the shading normal on the ray's side
        cos_i = jnp.clip(-dot3(d, n_face), 0.0, 1.0)
        w_r, w_t, eta, tir = _weights(params, a.shape, cos_i, a.front, dtype)
        out.append(Node(o, d, p, n_geo, n_shade, w_r, w_t, tir))
        above = (d, p, n_geo, n_face, eta, side)
    return out


def fold(levels: tuple, params, *, effects, origin, directions, eps, transparent, emitters):
    """The radiance ``(N0, 3)`` of every camera ray: the tree folded (module docstring)."""
    nodes = descend(levels, params, origin=origin, directions=directions, eps=eps)
    radiance = None
    for k in range(len(levels) - 1, -1, -1):  # deepest level first
        a, x = levels[k], nodes[k]
        amb, dif, spe = evaluate(x.p, x.n_shade, -x.d, a.shape, params, effects, _visibility(a, params, transparent))
        local = amb + dif + spe
        for light_index, shape_index in emitters:  # an area light's own surface
            local = local + jnp.where((a.shape == shape_index)[:, None], params.lights[light_index].intensity, 0.0)
        local = jnp.where((a.hit & a.front)[:, None], local, 0.0)
        if radiance is not None:
            child = levels[k + 1]
            w = jnp.where(child.reflected[:, None], x.w_r[child.parent], x.w_t[child.parent])
            local = local + jax.ops.segment_sum(w * radiance, child.parent, num_segments=local.shape[0])
        radiance = local
    return radiance


#: ``changed``'s slack on a recomputed hit's barycentrics: a hit this far outside its triangle still counts as on it.
BARY_SLACK = 1e-6


def changed(levels: tuple, params, *, origin, directions, eps):
    """How many hit nodes' structure ``params`` change: a hit off its triangle or sphere, or total internal reflection flipped."""
    count = jnp.zeros((), jnp.int32)
    for a, x in zip(levels, descend(levels, params, origin=origin, directions=directions, eps=eps)):
        w = x.p - a.v0
        d20, d21 = dot3(w, a.e1), dot3(w, a.e2)
        b1 = (a.gram[:, 2] * d20 - a.gram[:, 1] * d21) * a.inv_gram
        b2 = (a.gram[:, 0] * d21 - a.gram[:, 1] * d20) * a.inv_gram
        off_face = ~a.on_sphere & ((b1 < -BARY_SLACK) | (b2 < -BARY_SLACK) | (b1 + b2 > 1.0 + BARY_SLACK))
        oc = x.o - a.centre
        b = -dot3(oc, x.d)
        off_sphere = a.on_sphere & (b * b - (dot3(oc, oc) - a.radius * a.radius) < 0)
        flipped = a.transmits & (x.tir != a.tir)
        count = count + jnp.sum(a.hit & (off_face | off_sphere | flipped))
    return count
