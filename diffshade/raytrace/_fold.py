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

__all__ = ["NodeArrays", "LocalArrays", "Node", "node_arrays", "local_arrays", "descend", "fold", "bucket"]


def bucket(n: int) -> int:
    """``n`` rounded up to a power of two (at least 64): the padded sizes, so that a tree traced again reuses the compiled fold."""
    return max(64, 1 << max(int(n) - 1, 0).bit_length())


class NodeArrays(eqx.Module):
    """The tree's recorded structure as device arrays (the shading stage's constants), ``(L, N, ...)``.

    Level ``k``'s nodes are row ``k``, padded to a common ``N = bucket(largest
    level)`` with nodes that hit nothing. Per node: ``parent`` (its index in
    row ``k - 1``), ``reflected`` (bool: a reflected, not a transmitted, ray),
    ``shape``, ``hit``, ``front``, ``on_sphere``; the triangle's ``v0``,
    ``normal``, edges ``e1``, ``e2``, their Gram entries ``gram`` and its
    inverse determinant ``inv_gram``, ``vertex_normals`` (3, 3); the sphere's
    ``centre``, ``radius`` and ``root`` (-1 near, +1 far).
    """

    parent: jnp.ndarray
    reflected: jnp.ndarray
    shape: jnp.ndarray
    hit: jnp.ndarray
    front: jnp.ndarray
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

    @property
    def width(self) -> int:
        return int(self.parent.shape[1])


class LocalArrays(eqx.Module):
    """What the local model reads at every node, the levels end to end (one ``evaluate`` call), padded to a bucket.

    ``index`` into the flattened ``(L * N)`` nodes of ``NodeArrays``; ``shape``
    and ``lit`` (hit from the front; False on padding) per node; ``visibility``
    and ``crossed`` per light as in ``_tree.Level``.
    """

    index: jnp.ndarray
    shape: jnp.ndarray
    lit: jnp.ndarray
    visibility: tuple | None
    crossed: tuple | None


def _pad(x, n, value):
    """``x`` padded along its first axis to ``n`` with ``value``."""
    x = np.asarray(x)
    return np.concatenate([x, np.full((n - x.shape[0], *x.shape[1:]), value, dtype=x.dtype)]) if n > x.shape[0] else x


def local_arrays(tree: RayTree, dtype) -> LocalArrays:
    """The tree's nodes, all levels end to end, as ``LocalArrays``."""
    levels = tree.levels
    width = bucket(max(lv.shape.shape[0] for lv in levels))
    index = np.concatenate([k * width + np.arange(lv.shape.shape[0]) for k, lv in enumerate(levels)])
    m = bucket(index.size)
    cat = lambda xs, fill: device_array(_pad(np.concatenate(xs), m, fill), dtype)  # noqa: E731
    per_light = lambda field, fill: None if getattr(levels[0], field) is None else tuple(  # noqa: E731
        cat([getattr(lv, field)[k] for lv in levels], fill) for k in range(len(getattr(levels[0], field))))
    return LocalArrays(
        index=device_array(_pad(index, m, 0), np.int32),
        shape=device_array(_pad(np.concatenate([lv.shape for lv in levels]), m, 0), np.int32),
        lit=device_array(_pad(np.concatenate([lv.hit & lv.front for lv in levels]), m, False)),
        visibility=per_light("visibility", 1.0),
        crossed=per_light("crossed", 0.0),
    )


def _level_fields(prims, lv) -> dict:
    """One level's ``NodeArrays`` fields as numpy (unpadded)."""
    n = lv.face.shape[0]
    f = np.where(lv.face >= 0, lv.face, 0)
    s = np.where(lv.sphere >= 0, lv.sphere, 0)
    on_face = lv.face >= 0
    if prims.faces.shape[0]:
        tri, vn, normal = prims.vertices[prims.faces[f]], prims.vertex_normals[prims.faces[f]], prims.face_normals[f]
    else:
        tri, vn, normal = np.zeros((n, 3, 3)), np.zeros((n, 3, 3)), np.zeros((n, 3))
    mask3 = on_face[:, None]
    v0 = np.where(mask3, tri[:, 0], 0.0)
    e1 = np.where(mask3, tri[:, 1] - tri[:, 0], 0.0)
    e2 = np.where(mask3, tri[:, 2] - tri[:, 0], 0.0)
    d00, d01, d11 = (np.einsum("nc,nc->n", a, b) for a, b in ((e1, e1), (e1, e2), (e2, e2)))
    det = d00 * d11 - d01 * d01
    centre, radius = (prims.centres[s], prims.radii[s]) if prims.radii.size else (np.zeros((n, 3)), np.ones(n))
    on_sphere = lv.sphere >= 0
    return dict(
        parent=np.maximum(lv.parent, 0), reflected=lv.branch == REFLECTED, shape=lv.shape, hit=lv.hit, front=lv.front,
        on_sphere=on_sphere, v0=v0, normal=np.where(mask3, normal, 0.0), e1=e1, e2=e2,
        gram=np.stack([d00, d01, d11], axis=1), inv_gram=np.where(det > 0, 1.0 / np.where(det > 0, det, 1.0), 0.0),
        vertex_normals=np.where(on_face[:, None, None], vn, 0.0),
        centre=np.where(on_sphere[:, None], centre, 0.0), radius=np.where(on_sphere, radius, 1.0), root=lv.root,
    )  # fmt: skip


#: The padding of each field: a node that hits nothing, of finite everything (its gradients must be finite too).
_PAD = dict(parent=0, reflected=False, shape=0, hit=False, front=False, on_sphere=False, v0=0.0, normal=0.0, e1=0.0,
            e2=0.0, gram=0.0, inv_gram=0.0, vertex_normals=0.0, centre=0.0, radius=1.0, root=0.0)


def node_arrays(tree: RayTree, dtype) -> NodeArrays:
    """The tree's levels as one ``NodeArrays`` of ``dtype`` (floats) on the device, each level padded to a bucket."""
    per_level = [_level_fields(tree.prims, lv) for lv in tree.levels]
    width = bucket(max(lv.shape.shape[0] for lv in tree.levels))
    fields = {}
    for name, fill in _PAD.items():
        stacked = np.stack([_pad(f[name], width, fill) for f in per_level])
        if stacked.dtype == bool:
            fields[name] = device_array(stacked)
        elif np.issubdtype(stacked.dtype, np.integer) and name != "root":
            fields[name] = device_array(stacked, np.int32)
        else:
            fields[name] = device_array(np.asarray(stacked, np.float64), dtype)
    return NodeArrays(**fields)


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


def _visibility(a: LocalArrays, params, transparent):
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
    """``(w_r (N, 3), w_t (N, 3), eta (N,))`` at the nodes: module docstring's weights."""
    mats = params.materials
    kr = jnp.stack([m.kr for m in mats])[shape]
    kt = jnp.stack([m.kt for m in mats])[shape]
    ior = jnp.stack([jnp.asarray(m.ior, dtype) for m in mats])[shape]
    eta = jnp.where(front, 1.0 / ior, ior)
    F = jnp.where(total_internal_reflection(cos_i, eta), 1.0, 0.0)
    fresnel = np.array([m.fresnel for m in mats])
    if fresnel.any():
        F = jnp.where(jnp.asarray(fresnel)[shape], fresnel_dielectric(cos_i, eta), F)
    return kr + kt * F[:, None], kt * (1.0 - F[:, None]), eta


class Node(NamedTuple):
    """The rays and hits of the nodes, recomputed from the parameters (``descend``): ``(L, N, ...)`` each."""

    o: jnp.ndarray
    d: jnp.ndarray
    p: jnp.ndarray
    n_geo: jnp.ndarray
    n_shade: jnp.ndarray
    w_r: jnp.ndarray
    w_t: jnp.ndarray


def _node(a: NodeArrays, o, d, params, dtype):
    """``(Node of one level, what its children read)`` for rays ``o + t d`` on the level's recorded primitives."""
    p, n_geo, n_shade = _hits(a, o, d)
    side = jnp.where(a.front, 1.0, -1.0)
    n_face = side[:, None] * n_shade  # the shading normal on the ray's side
    cos_i = jnp.clip(-dot3(d, n_face), 0.0, 1.0)
    w_r, w_t, eta = _weights(params, a.shape, cos_i, a.front, dtype)
    return Node(o, d, p, n_geo, n_shade, w_r, w_t), (d, p, n_geo, n_face, eta, side)


def _rays(a: NodeArrays, above, eps):
    """``(o, d)`` of one level's rays, from their parents' hits ``above``."""
    d_p, p_p, g_p, n_p, eta_p, side_p = (x[a.parent] for x in above)
    transmitted, _ = refract(d_p, n_p, eta_p)
    d = jax.vmap(safe_normalize)(jnp.where(a.reflected[:, None], reflect(d_p, n_p), transmitted))
    o = p_p + (eps * jnp.where(a.reflected, 1.0, -1.0) * side_p)[:, None] * g_p
    return o, d


def descend(levels: NodeArrays, params, *, origin, directions, eps) -> Node:
    """Every level's ``Node``, from the camera rays down: level 0, then one ``lax.scan`` step per level."""
    dtype = directions.dtype
    first, above = _node(jax.tree_util.tree_map(lambda x: x[0], levels), jnp.broadcast_to(origin, directions.shape),
                         directions, params, dtype)

    def step(above, a):
        node, below = _node(a, *_rays(a, above, eps), params, dtype)
        return below, node

    rest = jax.tree_util.tree_map(lambda x: x[1:], levels)
    _, deeper = jax.lax.scan(step, above, rest)
    return jax.tree_util.tree_map(lambda x, y: jnp.concatenate([x[None], y]), first, deeper)


def fold(levels: NodeArrays, local: LocalArrays, params, *, effects, origin, directions, eps, transparent, emitters,
         bundles=None):
    """The radiance ``(N, 3)`` of every (padded) camera ray: the tree folded (module docstring).

    The local model runs once over every node of every level (``local``), the
    levels end to end; the fold is a reverse ``lax.scan`` over the levels.
    ``bundles`` (``_bundles.Bundles``): the light the ray bundles bring, ``k_d E``, joins the local term.
    """
    nodes = descend(levels, params, origin=origin, directions=directions, eps=eps)
    L, N = levels.parent.shape
    flat = lambda x: x.reshape(L * N, *x.shape[2:])[local.index]  # noqa: E731
    amb, dif, spe = evaluate(flat(nodes.p), flat(nodes.n_shade), -flat(nodes.d), local.shape, params, effects,
                             _visibility(local, params, transparent))
    own = amb + dif + spe
    if bundles is not None:
        from ._bundles import irradiance  # noqa: PLC0415 (_bundles builds on this module)

        kd = jnp.stack([m.kd for m in params.materials])[local.shape]
        own = own + kd * irradiance(bundles, params, flat(nodes.p))
    for light_index, shape_index in emitters:  # an area light's own surface
        own = own + jnp.where((local.shape == shape_index)[:, None], params.lights[light_index].intensity, 0.0)
    own = jnp.where(local.lit[:, None], own, 0.0)
    own = jnp.zeros((L * N, 3), own.dtype).at[local.index].add(own).reshape(L, N, 3)  # padding adds 0

    def up(below, level):  # a level's radiance, from the one below it
        own_k, w_r, w_t, parent, reflected = level
        w = jnp.where(reflected[:, None], w_r[parent], w_t[parent])
        return own_k + jax.ops.segment_sum(w * below, parent, num_segments=N), None

    deeper = (own[:-1], nodes.w_r[:-1], nodes.w_t[:-1], levels.parent[1:], levels.reflected[1:])
    radiance, _ = jax.lax.scan(up, own[-1], deeper, reverse=True)
    return radiance
