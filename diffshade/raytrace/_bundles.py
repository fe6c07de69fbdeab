"""Ray bundles from the lights (the seed's light-side algorithm): a caustic map, traced once, gathered differentiably.

Whitted's camera tree sees a light only along its shadow rays, straight lines:
a diffuse floor under a glass ball, or beside a mirror, gets no light *through*
the ball or *off* the mirror. The seed's remedy is to discretise each light
into a bundle of rays and trace them from the light through their reflections
and refractions; where one ends on a diffuse surface it lights that surface.

**Emission** (``emit``, the geometry stage). Each light sends ``rays`` rays,
only towards the shapes that reflect or transmit (``kr`` or ``kt``), each
bounded by a sphere: from a point or spot light (and from each sample of an
area light) a cone about each such sphere, filled by a Fibonacci spiral of
equal solid angles; from a directional light a disk across each. A ray's
*measure* is what it carries per unit of the light's intensity: its solid
angle (times an area sample's share ``A / (S pi)`` and its cosine ``n_e . w``;
or for a directional light its disk's share of area), divided by the number
of cones or disks it lies in, so that overlapping ones count each direction
once. Its flux is ``measure * I(w)``, with the spot profile at its direction.

**Trace.** The rays go through the camera tree's loop (``_tree.trace_rays``:
the same ray queries, weights, Fresnel, total internal reflection, depth and
cutoff). A node after at least one reflection or refraction, hit from the
front on a shape with ``kd > 0``, is a *deposit*: the flux of the light that
came to it (the ray's flux times the weights along its path). Only deposits
and their ancestors are kept; nodes on level 0 are the direct light, which the
shadow rays already count.

**Gather** (the shading stage, ``irradiance``). At every lit node of the
camera tree on a diffuse shape the caustic irradiance is the kernel estimate

    E(x) = sum_q Phi_q K(|x - x_q|),   K(r) = 3 / (pi h^2) (1 - r^2 / h^2)^2  (r < h)

over the deposits ``q`` on the same shape and side, and the node's local
term gains ``k_d E`` (the diffuse term's units: a point light's direct term
is ``k_d I_p cos / r^2``, the same ``E``). ``K`` is the 2-D biweight: it
integrates to 1 over a plane, and is smooth with its first derivative at
``r = h``, so the estimate is differentiable in every deposit's position and
flux, hence in ``ior``, ``kr``, ``kt`` and the lights' intensities. The
deposits and the receivers that pair (within ``PAIR_MARGIN h``) are found
once, with the tree; a pair beyond ``h`` adds 0.

The width ``h`` (``bundle_width``) is the knob that trades the estimate's
bias (it blurs a caustic's edge over ``h``) against its ripple (fewer rays per
kernel); ``None`` gives a light's deposits the distance that holds about
``WIDTH_NEIGHBOURS`` of its rays where they are dense (its median), and a
wider one of their own where they are sparse (the few rays a glass ball's
surface reflects over a floor: ``kernel_widths``). Each deposit's kernel
integrates to its flux whatever its width, so the light is conserved.
Light from a point light spreads by the inverse-square law by itself (the
rays' density): a light with another ``Attenuation`` is carried as if it had
the default (a warning). The estimate lights the diffuse term only (``k_d``).

Neighbours: ``_tree.py`` (``trace_rays``, ``Primitives``), ``_fold.py``
(``descend``, ``node_arrays``; ``fold`` adds ``k_d E``), ``_render.py``
(``prepare(bundles=, bundle_width=)``).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from scipy.spatial import cKDTree

from .._numerics import dot3, safe_normalize
from .._xla import device_array
from ..scene import AreaLight, DirectionalLight, MeshAreaLight, PointLight, Scene, SpotLight
from ._fold import _pad, bucket, descend, node_arrays
from ._tree import Primitives, RayTree, node_paths, trace_rays

__all__ = ["Emission", "BundleTrace", "Bundles", "emit", "trace_bundles", "bundle_arrays", "irradiance", "receives",
           "node_normals", "kernel_widths", "pairs", "node_keys", "moved", "deposit_keys", "WIDTH_NEIGHBOURS", "WIDTH_SPARSE", "WIDTH_CAP", "PAIR_MARGIN", "DEFAULT_BUNDLES"]

#: ``bundles=True``: rays per light. On a mirror beside a floor it leaves 0.1 % relative RMSE against the closed form
#: (benchmarks/raytrace.py, docs/benchmarks.md §10).
DEFAULT_BUNDLES = 65536
#: ``bundle_width=None``: a deposit's kernel reaches its this-many-th nearest deposit of the same light ...
WIDTH_NEIGHBOURS = 32
#: ... where the deposits are this many times sparser than the light's median (``kernel_widths``) ...
WIDTH_SPARSE = 2.0
#: ... and no farther than this many times the light's median reach.
WIDTH_CAP = 8.0
#: Receivers and deposits pair within this many kernel widths (a pair beyond 1 adds 0): the slack that lets the
#: deposits move a little (a fit's steps) before the pairs must be found again (``changed``).
PAIR_MARGIN = 1.5
_GOLDEN = (math.sqrt(5.0) - 1.0) / 2.0


class Emission(NamedTuple):
    """The bundles' rays (numpy): ``origins``, unit ``directions`` (N, 3), ``light`` (N,) the light each leaves,
    ``measure`` (N,) its flux per unit of that light's intensity (module docstring)."""

    origins: np.ndarray
    directions: np.ndarray
    light: np.ndarray
    measure: np.ndarray


def _targets(prims: Primitives, materials) -> tuple:
    """``(centres (T, 3), radii (T,))``: a bounding sphere of every shape that reflects or transmits."""
    centres, radii = [], []
    for k, m in enumerate(materials):
        if not (m.has_reflection or m.has_transmission):
            continue
        s = np.flatnonzero(prims.sphere_shape == k)
        if s.size:
            centres.append(prims.centres[s[0]])
            radii.append(prims.radii[s[0]] * (1.0 + 1e-6))
            continue
        v = prims.vertices[np.unique(prims.faces[prims.face_shape == k])]
        if v.size:
            c = 0.5 * (v.min(axis=0) + v.max(axis=0))
            centres.append(c)
            radii.append(np.linalg.norm(v - c, axis=1).max() * (1.0 + 1e-6) + prims.eps)
    return np.array(centres).reshape(-1, 3), np.array(radii, np.float64)


def _frame(axis):
    """Two unit vectors orthogonal to the unit ``axis`` and to each other."""
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = np.cross(axis, helper)
    t1 /= np.linalg.norm(t1)
    return t1, np.cross(axis, t1)


def _spiral(n: int):
    """``(a (n,), phi (n,))``: a Fibonacci spiral's equal-area fractions in (0, 1) and its angles."""
    i = np.arange(n)
    return (i + 0.5) / n, 2.0 * np.pi * np.mod(i * _GOLDEN, 1.0)


def _cone_rays(e, centres, radii, n: int):
    """From the point ``e``: ``(directions (m, 3), solid angle per ray (m,))``, about ``n`` rays over the cones."""
    to = centres - e
    dist = np.linalg.norm(to, axis=1)
    inside = dist <= radii
    cos_a = np.where(inside, -1.0, np.sqrt(np.clip(1.0 - (radii / np.maximum(dist, 1e-300)) ** 2, 0.0, 1.0)))
    omega = 2.0 * np.pi * (1.0 - cos_a)
    axes = np.where(inside[:, None], np.array([0.0, 0.0, 1.0]), to / np.maximum(dist, 1e-300)[:, None])
    dirs, measure = [], []
    for c_a, om, axis, m in zip(cos_a, omega, axes, np.maximum(1, np.round(n * omega / omega.sum())).astype(int)):
        a, phi = _spiral(m)
        cos_t = 1.0 - (1.0 - c_a) * a
        sin_t = np.sqrt(np.clip(1.0 - cos_t**2, 0.0, 1.0))
        t1, t2 = _frame(axis)
        dirs.append(sin_t[:, None] * (np.cos(phi)[:, None] * t1 + np.sin(phi)[:, None] * t2) + cos_t[:, None] * axis)
        measure.append(np.full(m, om / m))
    d = np.concatenate(dirs)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    covers = (d @ axes.T >= cos_a[None, :] - 1e-12) | inside[None, :]  # the cones each direction lies in
    return d, np.concatenate(measure) / np.maximum(covers.sum(axis=1), 1)


def _disk_rays(u, centres, radii, n: int, reach: float):
    """Along the unit ``u``: ``(origins, area per ray)``, about ``n`` parallel rays across the targets' disks."""
    area = np.pi * radii**2
    origins, measure = [], []
    for c, r, a_k, m in zip(centres, radii, area, np.maximum(1, np.round(n * area / area.sum())).astype(int)):
        a, phi = _spiral(m)
        rho = r * np.sqrt(a)
        t1, t2 = _frame(u)
        origins.append(c + rho[:, None] * (np.cos(phi)[:, None] * t1 + np.sin(phi)[:, None] * t2) - reach * u)
        measure.append(np.full(m, a_k / m))
    o = np.concatenate(origins)
    off = (centres[None, :, :] - o[:, None, :]) - ((centres[None, :, :] - o[:, None, :]) @ u)[..., None] * u
    covers = np.linalg.norm(off, axis=-1) <= radii[None, :] * (1.0 + 1e-9)
    return o, np.concatenate(measure) / np.maximum(covers.sum(axis=1), 1)


def _sample_normals(light, points):
    """The emitting normal at each of an area light's sample points: that of the triangle the point lies in."""
    tri, normals = (np.asarray(a, np.float64) for a in light.polygons())
    if tri.shape[1] != 3:  # a parallelogram
        return np.broadcast_to(normals[0], points.shape)
    a, e1, e2 = tri[:, 0], tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    w = points[:, None, :] - a[None]
    d00, d01, d11 = (np.einsum("tc,tc->t", x, y) for x, y in ((e1, e1), (e1, e2), (e2, e2)))
    det = np.where(d00 * d11 - d01 * d01 > 0, d00 * d11 - d01 * d01, 1.0)
    d20, d21 = np.einsum("stc,tc->st", w, e1), np.einsum("stc,tc->st", w, e2)
    b1, b2 = (d11 * d20 - d01 * d21) / det, (d00 * d21 - d01 * d20) / det
    off_plane = np.abs(np.einsum("stc,tc->st", w, normals))
    miss = np.maximum(np.maximum(-b1, -b2), b1 + b2 - 1.0).clip(0.0) + off_plane  # 0 inside the triangle
    return normals[np.argmin(miss, axis=1)]


def emit(scene: Scene, prims: Primitives, rays: int) -> Emission:
    """About ``rays`` rays per light, towards the shapes that reflect or transmit (module docstring)."""
    centres, radii = _targets(prims, scene.materials)
    out = []
    if not radii.size:
        return Emission(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0))
    extent = np.concatenate([prims.vertices, prims.centres - prims.radii[:, None], prims.centres + prims.radii[:, None]])
    for k, light in enumerate(scene.lights):
        if isinstance(light, (PointLight, SpotLight)):
            e = np.asarray(light.position, np.float64)
            d, m = _cone_rays(e, centres, radii, rays)
            out.append((np.broadcast_to(e, d.shape), d, k, m))
        elif isinstance(light, DirectionalLight):
            u = np.asarray(light.direction, np.float64)
            u = u / np.linalg.norm(u)
            reach = 2.0 * np.linalg.norm(extent - centres.mean(axis=0), axis=1).max() + 1.0
            o, m = _disk_rays(u, centres, radii, rays, reach)
            out.append((o, np.broadcast_to(u, o.shape), k, m))
        elif isinstance(light, (AreaLight, MeshAreaLight)):
            points = np.asarray(light.sample_points(), np.float64)
            normals = _sample_normals(light, points)
            share = float(light.area) / (points.shape[0] * np.pi)
            per_point = max(1, rays // points.shape[0])
            for e, n_e in zip(points, normals):
                d, m = _cone_rays(e, centres, radii, per_point)
                cos_e = d @ n_e
                keep = cos_e > 0.0
                out.append((np.broadcast_to(e, d.shape)[keep] + prims.eps * n_e, d[keep], k, (m * share * cos_e)[keep]))
    if not out:
        return Emission(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0))
    return Emission(np.concatenate([np.asarray(o, np.float64) for o, *_ in out]),
                    np.concatenate([np.asarray(d, np.float64) for _, d, *_ in out]),
                    np.concatenate([np.full(len(m), k, np.int64) for *_, k, m in out]),
                    np.concatenate([m for *_, m in out]))


def receives(materials) -> np.ndarray:
    """``(n_shapes,)`` bool: the shapes whose diffuse term the bundles light (``kd > 0`` where traced)."""
    return np.array([float(np.max(np.asarray(m.kd))) > 0.0 for m in materials])


def node_normals(prims: Primitives, level, points) -> np.ndarray:
    """The geometric normals (numpy) at a level's hit points ``points``: the face's, or the sphere's at the point."""
    n = np.zeros_like(points)
    f, s = level.face >= 0, level.sphere >= 0
    n[f] = prims.face_normals[level.face[f]]
    if s.any():
        n[s] = (points[s] - prims.centres[level.sphere[s]]) / prims.radii[level.sphere[s], None]
    return n


class BundleTrace(NamedTuple):
    """The bundles traced (numpy): the emission, the kept tree, and its deposits.

    Attributes:
        emission: every ray emitted (``Emission``).
        tree: the kept nodes (deposits and their ancestors) as a ``RayTree``;
            level 0's ``sample`` indexes ``emission``.
        deposit (Q,): flat indices ``level * width + node`` of the deposits into the
            tree's levels padded to ``width`` (``_fold.bucket`` of the widest level).
        points (Q, 3), normals (Q, 3), shape (Q,), ray (Q,): where each deposit is, its
            surface's normal, its shape and the emitted ray it descends from.
    """

    emission: Emission
    tree: RayTree
    deposit: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    shape: np.ndarray
    ray: np.ndarray


def _prune(levels, points, deposit):
    """The levels and points restricted to the deposits and their ancestors, with parents re-indexed."""
    keep = [d.copy() for d in deposit]
    for k in range(len(levels) - 1, 0, -1):
        keep[k - 1][levels[k].parent[keep[k]]] = True
    out_levels, out_points, out_deposit, new_index = [], [], [], None
    for k, (lv, p, kp) in enumerate(zip(levels, points, keep)):
        if not kp.any():
            break
        fields = {name: (value[kp] if isinstance(value, np.ndarray) else value) for name, value in lv._asdict().items()}
        if k:
            fields["parent"] = new_index[lv.parent[kp]]
        out_levels.append(type(lv)(**fields))
        out_points.append(p[kp])
        out_deposit.append(deposit[k][kp])
        new_index = np.cumsum(kp) - 1
    return tuple(out_levels), tuple(out_points), out_deposit


def trace_bundles(scene: Scene, prims: Primitives, *, rays: int, depth: int, cutoff: float, backend: str) -> BundleTrace:
    """Emit and trace the bundles of every light (module docstring); deposits on shapes that ``receives``."""
    emission = emit(scene, prims, rays)
    n_shapes = len(scene.shapes)
    levels, cut, points = trace_rays(prims, scene.materials, n_shapes, np.zeros(0, np.int64), emission.origins,
                                     emission.directions, np.full(emission.origins.shape[0], np.inf), depth=depth,
                                     cutoff=cutoff, backend=backend) if emission.light.size else ((), np.zeros(0), ())
    diffuse = receives(scene.materials)
    deposit = [np.zeros(lv.hit.shape, bool) if k == 0 else (lv.hit & lv.front & diffuse[lv.shape])
               for k, lv in enumerate(levels)]
    levels, points, deposit = _prune(levels, points, deposit)
    tree = RayTree(levels, prims, emission.origins, emission.directions, cut, np.zeros(0, np.int64), int(depth),
                   float(cutoff), points)
    if not levels:
        empty = np.zeros((0, 3))
        return BundleTrace(emission, tree, np.zeros(0, np.int64), empty, empty, np.zeros(0, np.int64), np.zeros(0, np.int64))
    width = bucket(max(lv.parent.shape[0] for lv in levels))
    flat = np.concatenate([k * width + np.flatnonzero(d) for k, d in enumerate(deposit)])
    pts = np.concatenate([p[d] for p, d in zip(points, deposit)])
    nrm = np.concatenate([node_normals(prims, lv, p)[d] for lv, p, d in zip(levels, points, deposit)])
    shape = np.concatenate([lv.shape[d] for lv, d in zip(levels, deposit)])
    ray = np.concatenate([lv.sample[d] for lv, d in zip(levels, deposit)])
    return BundleTrace(emission, tree, flat, pts, nrm, shape, ray)


def kernel_widths(trace: BundleTrace, width=None) -> np.ndarray:
    """``(Q,)``: each deposit's kernel width ``h``: ``width`` for all, or (None) from its neighbourhood's density.

    ``m``, the light's median distance from a deposit to its ``WIDTH_NEIGHBOURS``-th
    nearest deposit of the same light (about that many of its rays in a kernel),
    where its light is that dense or denser (a caustic, a mirror's reflection); where
    it is sparser than ``WIDTH_SPARSE`` times that spacing (the few rays a glass
    ball's surface reflects over a floor), ``1 / WIDTH_SPARSE`` of the deposit's own
    distance, so that sparse light is smooth, not dotted; at most ``WIDTH_CAP m``.
    One width where the light is dense: a kernel's reach that varies with a regular
    pattern's own spacing ripples (1.6 % against 0.5 % through an index-matched
    ball). Per light: each light's rays are a pattern of their own (the deposits of
    two lights together are not a finer one). A light with too few deposits for a
    neighbourhood gets the largest width of the others (it adds little light).
    """
    q = trace.points.shape[0]
    if width is not None:
        return np.full(q, float(width))
    light = trace.emission.light[trace.ray]
    out = np.full(q, np.nan)
    for k in np.unique(light):
        at = np.flatnonzero(light == k)
        if at.size > WIDTH_NEIGHBOURS:
            d = cKDTree(trace.points[at]).query(trace.points[at], k=WIDTH_NEIGHBOURS + 1)[0][:, WIDTH_NEIGHBOURS]
            m = np.median(d)
            out[at] = np.clip(d / WIDTH_SPARSE, m, WIDTH_CAP * m)
    if np.isfinite(out).any():
        return np.where(np.isfinite(out), out, np.nanmax(out))
    return np.full(q, float(np.linalg.norm(np.ptp(trace.points, axis=0))) or 1.0 if q else 1.0)


def pairs(receivers, normals, shape, trace: BundleTrace, h, margin: float = PAIR_MARGIN):
    """``(receiver (P,), deposit (P,))``: the receivers and deposits on the same shape and side within ``margin`` times
    the deposit's width ``h`` (Q,)."""
    h = np.asarray(h, np.float64)
    if not (trace.points.shape[0] and receivers.shape[0]):
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    # by bands of width a factor 2 apart: one query radius for all would take the widest kernel's for every deposit
    band = np.floor(np.log2(h / h.min())).astype(np.int64)
    near_tree, rs, qs = cKDTree(receivers), [], []
    for b in np.unique(band):
        at = np.flatnonzero(band == b)
        near = near_tree.sparse_distance_matrix(cKDTree(trace.points[at]), margin * float(h[at].max()), output_type="ndarray")
        r, q = near["i"].astype(np.int64), at[near["j"]]
        keep = ((shape[r] == trace.shape[q]) & (np.einsum("pc,pc->p", normals[r], trace.normals[q]) > 0.0)
                & (near["v"] < margin * h[q]))
        rs.append(r[keep])
        qs.append(q[keep])
    return np.concatenate(rs), np.concatenate(qs)


def node_keys(levels, masks) -> np.ndarray:
    """``(n, 3)`` int64 rows ``(sample, level, path)`` naming the nodes ``masks[k]`` of each level across traces.

    ``path`` is ``_tree.node_paths``'s, the name ``changed_samples`` compares nodes by.
    """
    rows = []
    for k, (lv, m, path) in enumerate(zip(levels, masks, node_paths(levels))):
        rows.append(np.stack([lv.sample[m], np.full(int(m.sum()), k), path[m]], axis=1))
    return np.concatenate(rows) if rows else np.zeros((0, 3), np.int64)


def moved(old_keys, old_points, new_keys, new_points) -> np.ndarray:
    """``(n_new,)``: how far each node of the new trace moved from the node of the old one with its key (inf: none)."""
    out = np.full(new_keys.shape[0], np.inf)
    if not (old_keys.size and new_keys.size):
        return out
    row = np.dtype([("s", np.int64), ("l", np.int64), ("p", np.int64)])
    a = np.ascontiguousarray(old_keys, np.int64).view(row).reshape(-1)
    b = np.ascontiguousarray(new_keys, np.int64).view(row).reshape(-1)
    _, ia, ib = np.intersect1d(a, b, assume_unique=True, return_indices=True)
    out[ib] = np.linalg.norm(new_points[ib] - old_points[ia], axis=1)
    return out


def deposit_keys(trace: BundleTrace) -> np.ndarray:
    """``node_keys`` of the deposits, in ``trace.deposit``'s order."""
    if not trace.tree.levels:
        return np.zeros((0, 3), np.int64)
    width = bucket(max(lv.parent.shape[0] for lv in trace.tree.levels))
    level, node = np.divmod(trace.deposit, width)
    masks = [np.isin(np.arange(lv.parent.shape[0]), node[level == k]) for k, lv in enumerate(trace.tree.levels)]
    return node_keys(trace.tree.levels, masks)


class Bundles(eqx.Module):
    """The bundles' shading-stage constants: their tree (``NodeArrays``), rays, deposits and the receiver pairs.

    ``lights``: static ``(light index, start, stop)`` slices of the padded rays;
    ``measure`` (N,) per ray; ``deposit`` (Q,) flat indices into the levels;
    ``receiver``, ``source``, ``paired`` (P,): the pairs (receiver index into the
    camera tree's ``LocalArrays``, deposit index), ``paired`` False on padding;
    ``widths`` (Q,) each deposit's kernel width ``h`` (``kernel_widths``); ``light_widths``
    each light's median (static, for reports).
    """

    levels: object
    origins: jnp.ndarray
    directions: jnp.ndarray
    measure: jnp.ndarray
    deposit: jnp.ndarray
    receiver: jnp.ndarray
    source: jnp.ndarray
    paired: jnp.ndarray
    widths: jnp.ndarray
    lights: tuple = eqx.field(static=True)
    light_widths: tuple = eqx.field(static=True)
    eps: float = eqx.field(static=True)


def bundle_arrays(trace: BundleTrace, receiver, source, h, n_lights: int, dtype) -> Bundles:
    """The traced bundles and their pairs on the device, padded to buckets."""
    levels = node_arrays(trace.tree, dtype)
    first = trace.tree.levels[0].sample
    n = levels.width
    light = trace.emission.light[first]
    spans = tuple((int(k), int(np.searchsorted(light, k)), int(np.searchsorted(light, k, side="right")))
                  for k in np.unique(light))  # rays are emitted light by light
    d = _pad(trace.emission.directions[first], n, 0.0)
    d[first.size:, 2] = 1.0  # padding: rays that hit nothing (their nodes are padding)
    m = bucket(receiver.size)
    return Bundles(
        levels=levels,
        origins=device_array(_pad(trace.emission.origins[first], n, 0.0), dtype),
        directions=device_array(d, dtype),
        measure=device_array(_pad(trace.emission.measure[first], n, 0.0), dtype),
        deposit=device_array(_pad(trace.deposit, bucket(trace.deposit.size), 0), np.int32),
        widths=device_array(_pad(h, bucket(trace.deposit.size), 1.0), dtype),
        receiver=device_array(_pad(receiver, m, 0), np.int32),
        source=device_array(_pad(source, m, 0), np.int32),
        paired=device_array(_pad(np.ones(receiver.size, bool), m, False)),
        lights=spans,
        light_widths=tuple(float(np.median(h[trace.emission.light[trace.ray] == k])) if np.any(trace.emission.light[trace.ray] == k)
                           else float("nan") for k in range(n_lights)),
        eps=float(trace.tree.prims.eps),
    )


def _emitted(light, directions):
    """``I(w)`` (N, 3): the light's intensity along its rays' directions (the spot profile; ``L_e``; ``E``)."""
    if isinstance(light, SpotLight):
        return light.falloff(dot3(directions, safe_normalize(light.direction)))[:, None] * light.intensity
    return jnp.broadcast_to(light.intensity, directions.shape)


def irradiance(b: Bundles, params, receivers):
    """``(M, 3)``: the kernel estimate ``E`` at the camera tree's nodes ``receivers`` (M, 3) (module docstring)."""
    nodes = descend(b.levels, params, origin=b.origins, directions=b.directions, eps=b.eps)
    flux = jnp.zeros(b.directions.shape, b.directions.dtype)
    for k, start, stop in b.lights:
        flux = flux.at[start:stop].set(b.measure[start:stop, None] * _emitted(params.lights[k], b.directions[start:stop]))
    carried = [flux]
    L = b.levels.parent.shape[0]
    for k in range(1, L):
        parent, reflected = b.levels.parent[k], b.levels.reflected[k]
        w = jnp.where(reflected[:, None], nodes.w_r[k - 1][parent], nodes.w_t[k - 1][parent])
        carried.append(carried[-1][parent] * w)
    n = b.levels.width
    phi = jnp.concatenate(carried)[b.deposit]  # (Q, 3)
    x = nodes.p.reshape(L * n, 3)[b.deposit]
    h2 = jnp.square(b.widths[b.source])
    r2 = jnp.sum((receivers[b.receiver] - x[b.source]) ** 2, axis=-1) / h2
    kernel = jnp.where(b.paired & (r2 < 1.0), 3.0 / (jnp.pi * h2) * jnp.square(1.0 - jnp.minimum(r2, 1.0)), 0.0)
    return jax.ops.segment_sum(kernel[:, None] * phi[b.source], b.receiver, num_segments=receivers.shape[0])

