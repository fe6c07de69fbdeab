"""The ray tracer's geometry stage: Whitted's ray tree, traced once, with its discrete structure recorded.

Per (sub)pixel, a tree of rays of fixed depth ``D``: the camera ray (level 0),
and at every surface it hits, a reflected ray where the material reflects and a
transmitted one where it transmits (Snell's law through ``ior``; under total
internal reflection the transmitted share goes to the reflected ray), up to
level ``D``. Every ray is cast through the one ray-query interface
(``visibility.ray_backend(...).closest_hit``), over the scene's triangles and
its analytic spheres (``Shape.sphere``: a glass ball is not seen through its
facets). At every node that a lit term needs, shadow rays go to every light and
light sample (``visibility.shadow_visibility``, the raster's shadow rays, with
the spheres).

What is recorded is the tree's *structure*: for every node its parent and
branch (reflected or transmitted), the primitive it hits (a face, or a sphere
and which of its two roots), its material, whether it was hit from the front,
whether it was totally reflected, and its shadow visibility. The positions,
directions and weights are *not* kept: the shading stage (``_fold.py``)
recomputes them as differentiable functions of the parameters on the recorded
primitives, so that ``ior`` moves the hit points.

Adaptive depth (Hall and Greenberg): a branch is not traced when its path
weight (the product of the largest channel of the weights along it) is below
``cutoff``; the path weights of the branches cut (and of those the depth
stopped) are summed per sample into ``RayTree.cut``, the bound on the share of
radiance left out: the radiance cut at a sample is at most ``cut`` times the
largest radiance any ray returns.

Transparent shadows: ``"opaque"`` (as Mitsuba: anything blocks) or
``"attenuate"`` (Whitted's k_t: each transparent shape on a shadow ray
multiplies the light by its ``kt``, once per shape however many of its surfaces
the ray crosses). The second is recorded as the opaque shapes' visibility and,
per transparent shape, whether it lies on the ray; the shading stage multiplies
in the ``kt`` values, so they stay differentiable.

Neighbours: ``diffshade.visibility`` (``ray_backend``, ``shadow_visibility``,
``scene_geometry``, the epsilons), ``_fold.py`` (reads the tree),
``_numerics.py`` (``reflect``, ``refract``, ``fresnel_dielectric``, whose numpy
twins here decide the structure with the parameters' current values).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import numpy as np

from .._numerics import fresnel_dielectric, reflect, refract, total_internal_reflection
from ..scene import Scene
from ..visibility import (
    GEOMETRY_BACKENDS,
    ray_backend,
    scene_geometry,
    shadow_ray_offset,
    shadow_visibility,
    sphere_extent,
)

__all__ = ["Primitives", "Level", "RayTree", "primitives", "trace_tree", "trace_rays", "node_paths", "changed_samples", "check_options", "TRANSPARENT_SHADOWS", "DEFAULT_DEPTH",
           "DEFAULT_CUTOFF", "REFLECTED", "TRANSMITTED"]

#: ``render(method="raytrace", transparent_shadows=...)``: Mitsuba's convention, or Whitted's k_t.
TRANSPARENT_SHADOWS = ("opaque", "attenuate")
#: The tree's default depth: levels 0 (camera rays) to 8. On the built-in ``whitted`` scene depth 5 leaves over ten
#: times the error of depth 8 against a depth-12 tree, for about 30 % less time (benchmarks/raytrace.py, docs/benchmarks.md §10).
DEFAULT_DEPTH = 8
#: Branches whose path weight is below this are not traced (their weight is reported in ``RayTree.cut``).
DEFAULT_CUTOFF = 1e-4
#: ``Level.branch`` of a camera ray, a reflected ray and a transmitted ray.
CAMERA, REFLECTED, TRANSMITTED = 0, 1, 2


class Primitives(NamedTuple):
    """What rays hit: the mesh shapes' triangles and the analytic spheres, with their shapes.

    Attributes:
        vertices (V, 3), vertex_normals (V, 3), faces (F, 3): the triangles of the
            shapes without ``Shape.sphere`` (``scene_geometry`` of those).
        face_normals (F, 3): unit geometric normals; face_shape (F,): index into ``scene.shapes``.
        centres (S, 3), radii (S,), sphere_shape (S,): the analytic spheres.
        eps: the offset secondary and shadow rays leave a surface by (``shadow_ray_offset``
            of the whole scene's extent).
        face_plane (F,): faces that a ray may hit one for another with the same result share an
            id: flat faces (vertex normals the face's) of one shape in one plane, such as a floor's
            triangles; every other face is its own. ``changed_samples`` compares these.
    """

    vertices: np.ndarray
    vertex_normals: np.ndarray
    faces: np.ndarray
    face_normals: np.ndarray
    face_shape: np.ndarray
    centres: np.ndarray
    radii: np.ndarray
    sphere_shape: np.ndarray
    eps: float
    face_plane: np.ndarray = np.zeros(0, np.int64)

    @property
    def spheres(self):
        """``(centres, radii)`` for the ray queries, None without spheres."""
        return (self.centres, self.radii) if self.radii.size else None

    def of_shapes(self, keep) -> "Primitives":
        """These primitives restricted to the shapes ``keep`` ((n_shapes,) bool): the occluders of one kind."""
        keep = np.asarray(keep, bool)
        f, s = keep[self.face_shape], keep[self.sphere_shape]
        return self._replace(faces=self.faces[f], face_normals=self.face_normals[f], face_shape=self.face_shape[f],
                             centres=self.centres[s], radii=self.radii[s], sphere_shape=self.sphere_shape[s],
                             face_plane=self.face_plane[f] if self.face_plane.size else self.face_plane)


def primitives(scene: Scene) -> Primitives:
    """The scene's triangles (shapes without an analytic sphere) and spheres."""
    mesh_shapes = [k for k, s in enumerate(scene.shapes) if s.sphere is None]
    sphere_shapes = [k for k, s in enumerate(scene.shapes) if s.sphere is not None]
    if mesh_shapes:
        g = scene_geometry([scene.shapes[k] for k in mesh_shapes])
        vertices, vnormals, faces, fnormals = (np.asarray(a) for a in (g.vertices, g.vertex_normals, g.faces, g.face_normals))
        face_shape = np.asarray(mesh_shapes, np.int64)[np.asarray(g.face_material)]
    else:
        vertices, vnormals, fnormals = np.zeros((0, 3)), np.zeros((0, 3)), np.zeros((0, 3))
        faces, face_shape = np.zeros((0, 3), np.int64), np.zeros(0, np.int64)
    centres = np.array([np.asarray(scene.shapes[k].sphere[0], np.float64) for k in sphere_shapes]).reshape(-1, 3)
    radii = np.array([float(scene.shapes[k].sphere[1]) for k in sphere_shapes], np.float64)
    extent = np.concatenate([vertices, *sphere_extent(centres, radii)])
    faces = np.asarray(faces, np.int64)
    return Primitives(vertices, vnormals, faces, fnormals, face_shape, centres, radii, np.asarray(sphere_shapes, np.int64),
                      shadow_ray_offset(extent), _face_planes(vertices, vnormals, faces, fnormals, face_shape))


def _face_planes(vertices, vnormals, faces, fnormals, face_shape) -> np.ndarray:
    """``Primitives.face_plane``: one id per plane of a shape's flat faces, the face's own index otherwise."""
    ids = np.arange(faces.shape[0], dtype=np.int64)
    if not faces.size:
        return ids
    flat = np.all(np.abs(vnormals[faces] - fnormals[:, None, :]).max(axis=-1) < 1e-9, axis=1)
    offset = np.einsum("fc,fc->f", fnormals, vertices[faces[:, 0]])
    scale = 1e-9 * (1.0 + np.abs(vertices).max())
    key = np.column_stack([face_shape, np.round(fnormals / 1e-9), np.round(offset / scale)])[flat]
    _, first, inverse = np.unique(key, axis=0, return_index=True, return_inverse=True)
    ids[flat] = np.flatnonzero(flat)[first][inverse.reshape(-1)]
    return ids


class Level(NamedTuple):
    """One level of the tree: ``N`` rays and what each hits (numpy; nothing differentiated).

    Attributes:
        parent (N,): the node of the previous level this ray leaves (-1 on level 0).
        branch (N,): ``CAMERA``, ``REFLECTED`` or ``TRANSMITTED``.
        sample (N,): the film sample the ray's tree belongs to.
        face (N,): the face hit (-1: none); sphere (N,): the sphere hit (-1: none).
        root (N,): for a sphere, -1 for the near root, +1 for the far one (the ray
            starts inside); 0 otherwise.
        shape (N,): index into ``scene.shapes`` of the surface hit (0 where nothing is).
        hit (N,) bool; front (N,) bool: hit from the side its normal points to.
        tir (N,) bool: total internal reflection at this node (with the ``ior`` traced for).
        visibility: None, or one array per light at these nodes ((N,) or (N, S), 1 = lit):
            the opaque occluders' visibility.
        crossed: None, or per light an (N, T) / (N, S, T) array, 1 where transparent
            shape ``Primitives``-order ``t`` lies on the shadow ray (``"attenuate"`` only).
    """

    parent: np.ndarray
    branch: np.ndarray
    sample: np.ndarray
    face: np.ndarray
    sphere: np.ndarray
    root: np.ndarray
    shape: np.ndarray
    hit: np.ndarray
    front: np.ndarray
    tir: np.ndarray
    visibility: tuple | None
    crossed: tuple | None


class RayTree(NamedTuple):
    """The traced tree: its levels, the primitives, and the bound on what the depth and cutoff left out.

    Attributes:
        levels: tuple of ``Level``, level 0 the camera rays (one per film sample, in
            the order of the samples traced).
        prims: the ``Primitives`` hit.
        origin (3,): the camera rays' origin; directions (N0, 3): their unit directions.
        cut (N0,): per sample, the summed path weights of the branches not traced
            (depth or cutoff); 0 where the tree is complete.
        transparent (T,): the shapes whose ``kt`` attenuates shadow rays (``"attenuate"``).
        depth, cutoff: what it was traced with.
        points: per level, the hit points (numpy, float64) of its rays as traced (where they miss, meaningless).
    """

    levels: tuple
    prims: Primitives
    origin: np.ndarray
    directions: np.ndarray
    cut: np.ndarray
    transparent: np.ndarray
    depth: int
    cutoff: float
    points: tuple = ()


def _hit_geometry(prims: Primitives, o, d, hits):
    """Hit points, geometric and shading normals (numpy) of ``closest_hit``'s ``hits``; sphere root signs."""
    face, sph = np.asarray(hits.face_id), np.asarray(hits.sphere_id)
    t = np.where(np.isfinite(hits.t), hits.t, 0.0)
    p = o + t[:, None] * d
    n_geo, n_shade = np.zeros_like(p), np.zeros_like(p)
    root = np.zeros(face.shape, np.int64)
    on_face = face >= 0
    if on_face.any():
        f = face[on_face]
        n_geo[on_face] = prims.face_normals[f]
        bary = np.asarray(hits.barycentric)[on_face]
        n = np.einsum("nk,nkc->nc", bary, prims.vertex_normals[prims.faces[f]])
        length = np.linalg.norm(n, axis=1, keepdims=True)
        n_shade[on_face] = np.where(length > 0, n / np.where(length > 0, length, 1.0), n_geo[on_face])
    on_sphere = sph >= 0
    if on_sphere.any():
        s = sph[on_sphere]
        c, r = prims.centres[s], prims.radii[s]
        n = (p[on_sphere] - c) / r[:, None]
        n_geo[on_sphere] = n_shade[on_sphere] = n
        oc = o[on_sphere] - c
        inside = np.einsum("nc,nc->n", oc, oc) < r**2
        root[on_sphere] = np.where(inside, 1, -1)
    return p, n_geo, n_shade, root


@functools.lru_cache(maxsize=None)
def _jitted(f):
    return jax.jit(f)


def _float64(f, *args):
    """``f`` of numpy ``args`` (the ``_numerics`` kernels) in float64 whatever JAX's x64 setting, as numpy.

    The leading axis is padded to a power of two (edge values), so that each
    kernel compiles once per size bucket, not once per level's ray count.
    """
    n = np.shape(args[0])[0]
    size = max(256, 1 << max(n - 1, 0).bit_length())
    padded = [np.pad(np.asarray(a, np.float64), [(0, size - n)] + [(0, 0)] * (np.ndim(a) - 1), mode="edge") if n
              else np.zeros((size, *np.shape(a)[1:])) for a in args]
    with jax.enable_x64(True):
        out = _jitted(f)(*padded)
        return tuple(np.asarray(x)[:n] for x in out) if isinstance(out, tuple) else np.asarray(out)[:n]


def _weights(material, cos_i, front):
    """Per-node ``(w_r (N, 3), w_t (N, 3), tir (N,))`` of one material: numpy, as ``_fold`` computes them.

    ``F`` is the Fresnel reflectance (``fresnel=True``), else 1 under total
    internal reflection and 0 elsewhere; ``w_r = kr + kt F``, ``w_t = kt (1 - F)``.
    """
    kr, kt = (np.asarray(getattr(material, k), np.float64) for k in ("kr", "kt"))
    ior = float(np.asarray(material.ior))
    eta = np.where(front, 1.0 / ior, ior)  # n_i / n_t: entering from the outside (vacuum), or leaving
    tir = _float64(total_internal_reflection, cos_i, eta)
    F = _float64(fresnel_dielectric, cos_i, eta) if material.fresnel else np.where(tir, 1.0, 0.0)
    w_r = kr[None, :] + kt[None, :] * F[:, None]
    w_t = kt[None, :] * (1.0 - F[:, None])
    return w_r, w_t, tir


def check_options(depth=DEFAULT_DEPTH, cutoff=DEFAULT_CUTOFF, transparent_shadows="opaque", backend="auto", bundles=0,
                  bundle_width=None):
    """A ValueError naming the first bad option of the ray tracer (``prepare``'s and ``render``'s)."""
    if isinstance(depth, bool) or not isinstance(depth, (int, np.integer)) or depth < 0:
        raise ValueError(f"raytrace: depth must be an integer >= 0 (0: camera rays only), got {depth!r}")
    if not (isinstance(cutoff, (int, float)) and np.isfinite(cutoff) and 0.0 <= cutoff < 1.0):
        raise ValueError(f"raytrace: cutoff must be a number in [0, 1) (a branch's path weight below it is cut), got {cutoff!r}")
    if transparent_shadows not in TRANSPARENT_SHADOWS:
        raise ValueError(f"raytrace: transparent_shadows must be one of {TRANSPARENT_SHADOWS}, got {transparent_shadows!r}")
    if backend not in GEOMETRY_BACKENDS:
        raise ValueError(f"raytrace: unknown geometry back-end {backend!r}; choose one of {GEOMETRY_BACKENDS}")
    if not isinstance(bundles, (int, np.integer)) or bundles < 0:  # True: the default count
        raise ValueError(f"raytrace: bundles must be an integer >= 0 (rays per light; 0: none) or True, got {bundles!r}")
    if bundle_width is not None and not (isinstance(bundle_width, (int, float)) and np.isfinite(bundle_width) and bundle_width > 0):
        raise ValueError(f"raytrace: bundle_width must be a number > 0 (the kernel's radius, in scene units) or None, got {bundle_width!r}")
    if bundle_width is not None and not bundles:
        raise ValueError("raytrace: bundle_width= is the ray bundles' kernel width; it needs bundles= (rays per light, or True)")
    if bundles and transparent_shadows == "attenuate":
        raise ValueError("raytrace: bundles= and transparent_shadows='attenuate' both bring the light through transparent "
                         "shapes (the bundles refracted, the shadow rays straight): choose one")


def _visibility(prims, n_shapes, transparent, p, n_geo, n_shade, mask, lights, backend, mode):
    """``(visibility, crossed)`` of ``Level`` at the nodes ``p`` (module docstring's two shadow modes)."""
    if not lights:
        return None, None
    occluders = prims if mode == "opaque" else prims.of_shapes(~np.isin(np.arange(n_shapes), transparent))

    def trace(sub):
        return shadow_visibility(p, n_geo, lights, sub, backend=backend, shading_normals=n_shade, mask=mask,
                                 spheres=sub.spheres)

    vis = trace(occluders)
    if mode == "opaque" or not transparent.size:
        return vis, None
    per_shape = []
    for t in transparent:
        keep = np.zeros(n_shapes, bool)
        keep[t] = True
        per_shape.append(trace(prims.of_shapes(keep)))
    crossed = tuple(np.stack([1.0 - per_shape[j][k] for j in range(len(transparent))], axis=-1) for k in range(len(lights)))
    return vis, crossed


def trace_tree(scene: Scene, *, depth: int = DEFAULT_DEPTH, cutoff: float = DEFAULT_CUTOFF, supersample: int = 1,
               samples=None, shadows: bool = True, transparent_shadows: str = "opaque",
               backend: str = "auto") -> RayTree:
    """Trace the ray tree of every film sample of ``scene`` (module docstring).

    Args:
        depth: the deepest level (0: camera rays only).
        cutoff: path weight below which a branch is not traced.
        supersample: ``s`` x ``s`` samples per pixel (the film ``s H x s W``).
        samples: None for every sample; else flat indices into the ``(s H, s W)`` film.
        shadows: trace shadow rays at the nodes (a scene that calls for ``"shadows"``).
        transparent_shadows: ``"opaque"`` or ``"attenuate"``.
        backend: ``"auto"``, ``"jax"`` or ``"mitsuba"`` (``ray_backend``).
    """
    check_options(depth, cutoff, transparent_shadows, backend)
    prims = primitives(scene)
    materials = scene.materials
    n_shapes = len(scene.shapes)
    transparent = np.array([k for k, m in enumerate(materials) if m.has_transmission], np.int64)
    cam = scene.camera
    s = int(supersample)
    cam = cam if s == 1 else cam.with_film(cam.width * s, cam.height * s)
    origin, dirs = cam.rays(np.float64, pixels=samples)
    dirs = dirs.reshape(-1, 3)
    _, t_far = cam.clip_range(dirs)
    lights = scene.lights if shadows else ()

    o = np.broadcast_to(np.asarray(origin, np.float64), dirs.shape).copy()
    levels, cut, points = trace_rays(prims, materials, n_shapes, transparent, o, dirs, np.asarray(t_far, np.float64),
                                depth=depth, cutoff=cutoff, lights=lights, backend=backend, mode=transparent_shadows)
    return RayTree(tuple(levels), prims, np.asarray(origin, np.float64), dirs, cut, transparent, int(depth), float(cutoff),
                   points)


def trace_rays(prims: Primitives, materials, n_shapes: int, transparent, o, d, tmax, *, depth: int, cutoff: float,
               lights=(), backend: str = "auto", mode: str = "opaque"):
    """The tree of the rays ``o + t d`` (``t < tmax``): its levels, the weight cut per ray, and the hit points per level.

    The loop of ``trace_tree``, for any first rays: the camera's, or the ray
    bundles' from the lights (``_bundles.py``, with no ``lights``: no shadow
    rays). Returns ``(levels, cut (N0,), points)``, ``points[k]`` the hit points
    (numpy, float64) of level ``k``'s rays (meaningless where they miss).
    """
    n_prims = prims.faces.shape[0] + prims.radii.size
    n0 = d.shape[0]
    # one back-end for every level, chosen by the first level's work (the JAX one builds its triangle table once)
    rays = ray_backend(backend, prims.vertices, prims.faces, work=float(n0) * n_prims, query="closest_hit",
                       spheres=prims.spheres) if n_prims else None
    parent, branch = np.full(n0, -1), np.full(n0, CAMERA)
    sample, weight = np.arange(n0), np.ones(n0)
    cut = np.zeros(n0)
    levels, points = [], []
    for level in range(depth + 1):
        n = d.shape[0]
        hits = rays.closest_hit(o, d, tmax) if rays is not None else None
        hit = np.zeros(n, bool) if hits is None else np.asarray(hits.face_id >= 0) | np.asarray(hits.sphere_id >= 0)
        face = np.full(n, -1) if hits is None else np.asarray(hits.face_id)
        sph = np.full(n, -1) if hits is None else np.asarray(hits.sphere_id)
        shape = np.zeros(n, np.int64)
        shape[face >= 0] = prims.face_shape[face[face >= 0]]
        shape[sph >= 0] = prims.sphere_shape[sph[sph >= 0]]
        if hits is None:
            p = n_geo = n_shade = np.zeros((n, 3))
            root = np.zeros(n, np.int64)
        else:
            p, n_geo, n_shade, root = _hit_geometry(prims, o, d, hits)
        front = hit & (np.einsum("nc,nc->n", d, n_geo) < 0)
        side = np.where(front, 1.0, -1.0)[:, None]
        n_face = side * n_shade  # the shading normal on the ray's side
        cos_i = np.clip(-np.einsum("nc,nc->n", d, n_face), 0.0, 1.0)
        w_r, w_t = np.zeros((n, 3)), np.zeros((n, 3))
        tir = np.zeros(n, bool)
        for k, m in enumerate(materials):
            at = hit & (shape == k)
            if at.any() and (m.has_reflection or m.has_transmission):
                w_r[at], w_t[at], tir[at] = _weights(m, cos_i[at], front[at])
        lit = hit & front
        vis, crossed = _visibility(prims, n_shapes, transparent, p, n_geo, n_shade, lit, lights, backend, mode)
        points.append(p)
        levels.append(Level(parent, branch, sample, face, sph, root, shape, hit, front, tir & hit, vis, crossed))
        # the next level's rays: a branch of weight 0 is not there; one below the cutoff, or past the depth, is cut
        children = []
        for kind, w in ((REFLECTED, w_r), (TRANSMITTED, w_t)):
            path = weight * w.max(axis=1)
            alive = hit & (w.max(axis=1) > 0)
            if kind == TRANSMITTED:
                alive &= ~tir
            traced = alive & (path >= cutoff) & (level < depth)
            np.add.at(cut, sample[alive & ~traced], path[alive & ~traced])
            idx = np.flatnonzero(traced)
            if idx.size:
                if kind == REFLECTED:
                    new_d, leave = _float64(reflect, d[idx], n_face[idx]), 1.0
                else:
                    eta = _etas(materials, shape[idx], front[idx])
                    new_d, leave = _float64(refract, d[idx], n_face[idx], eta)[0], -1.0
                new_d = new_d / np.linalg.norm(new_d, axis=1, keepdims=True)
                new_o = p[idx] + (leave * prims.eps) * (side[idx] * n_geo[idx])
                children.append((idx, kind, new_o, new_d, path[idx]))
        if not children:
            break
        parent = np.concatenate([c[0] for c in children])
        branch = np.concatenate([np.full(c[0].size, c[1]) for c in children])
        o = np.concatenate([c[2] for c in children])
        d = np.concatenate([c[3] for c in children])
        weight = np.concatenate([c[4] for c in children])
        sample = sample[parent]
        tmax = np.full(d.shape[0], np.inf)
    return tuple(levels), cut, tuple(points)


def _etas(materials, shape, front):
    """``n_i / n_t`` at nodes on ``shape`` (indices into ``materials``), entering where ``front``."""
    ior = np.array([float(np.asarray(m.ior)) for m in materials])[shape]
    return np.where(front, 1.0 / ior, ior)


def node_paths(levels) -> list:
    """Per level, ``(N_k,)`` int64 names of its nodes within their sample's tree: the parent's times 3 plus the branch
    (1 reflected, 2 transmitted), 0 on level 0, wrapping in int64. A node keeps its name in a trace whose structure is
    the same along its path."""
    out = []
    for k, lv in enumerate(levels):
        out.append(np.zeros(lv.parent.shape, np.int64) if k == 0 else out[-1][lv.parent] * 3 + lv.branch)
    return out


def _records(tree: RayTree) -> np.ndarray:
    """One int64 row per node: sample, level, path, and everything the tree records of it (``changed_samples``).

    ``path`` names the node within its sample's tree: the parent's times 3 plus
    the branch (1 reflected, 2 transmitted), wrapping in int64; a face enters by
    its ``Primitives.face_plane`` (a ray that crosses from one of a floor's
    triangles to the next hits the same plane: nothing the fold computes changes);
    the shadow visibilities enter as a hash of their 0/1 entries.
    """
    rows = []
    rng = np.random.default_rng(0)
    for k, (lv, path) in enumerate(zip(tree.levels, node_paths(tree.levels))):
        plane = np.where(lv.face >= 0, tree.prims.face_plane[np.maximum(lv.face, 0)], -1) if tree.prims.face_plane.size else lv.face
        fields = [lv.sample, np.full(lv.parent.shape, k), path, plane, lv.sphere, lv.root, lv.shape, lv.hit, lv.front, lv.tir]
        for block in (lv.visibility or ()) + (lv.crossed or ()):
            bits = (np.asarray(block).reshape(block.shape[0], -1) > 0.5).astype(np.uint64)
            weights = rng.integers(1, 2**62, size=bits.shape[1], dtype=np.int64).astype(np.uint64)
            fields.append((bits * weights[None, :]).sum(axis=1, dtype=np.uint64).view(np.int64))
        rows.append(np.stack([np.asarray(f, np.int64) for f in fields], axis=1))
    return np.concatenate(rows)


def changed_samples(old: RayTree, new: RayTree) -> np.ndarray:
    """``(N0,)`` bool: the samples whose tree differs between two traces of the same samples.

    A node added, lost or different (another primitive, side, total internal
    reflection, a shadow ray blocked or cleared) in a sample's tree changes it;
    the two traces must be of the same film samples (``trace_tree``'s ``samples``).
    """
    a, b = _records(old), _records(new)
    if a.shape[1] != b.shape[1] or old.directions.shape != new.directions.shape:
        raise ValueError("changed_samples compares two traces of the same samples and lights")
    _, inverse, counts = np.unique(np.concatenate([a, b]), axis=0, return_inverse=True, return_counts=True)
    lonely = counts[inverse.reshape(-1)] == 1  # a row in one tree only
    out = np.zeros(old.directions.shape[0], bool)
    out[np.concatenate([a[:, 0], b[:, 0]])[lonely]] = True
    return out

