"""Scenes, and the set of effects a scene calls for.

A ``Scene`` is a camera, shapes (a mesh with a material and a name), local lights,
an optional ambient light and an optional depth cue. Its *shading parameters*
(``scene.params``: materials, lights, ambient, depth cue) are the differentiable
pytree the shading stage takes; everything else belongs to the geometry stage.

``effects(scene, fitted=())`` names what must be simulated, from the scene's
structure and from values that are exactly zero and not being fitted:

=============  ============================================================
``ambient``    an ambient light of non-zero intensity and some k_a != 0
``diffuse``    a local light and some k_d != 0
``specular``   a local light and some k_s != 0
``attenuation`` a point or spot light (distance attenuation)
``spot``       a spot light (cone falloff)
``depth_cue``  a depth cue
``area``       an area light (sampled, or Lambert's exact polygon formula)
``shadows``    a local light, a diffuse or specular term, and something that
               can cast a shadow: more than one shape, or one shape whose
               mesh is not convex (``mesh_is_convex``)
``reflection`` some material sends a mirror ray (``kr != 0``, or Fresnel on
               a transparent surface): the ray tracer's reflected rays
``transmission`` some material has ``kt != 0``: the ray tracer's transmitted rays
=============  ============================================================

The renderer compiles one shading function per effect set, so a diffuse scene
under a directional light traces no ``pow`` and no attenuation; and a scene of
one convex shape traces no shadow rays (a convex surface cannot shadow itself:
the faces that face a light all see it unobstructed).

Neighbours: lights.py and materials.py (the parts), render/ (uses ``effects``).
"""

from __future__ import annotations

import dataclasses
import weakref
from typing import NamedTuple

import equinox as eqx
import numpy as np

from .camera import Camera
from .lights import AREA_LIGHTS, AbstractLight, AmbientLight, DepthCue, concrete
from .materials import Phong
from .mesh import Mesh

__all__ = [
    "Scene",
    "Shape",
    "ShadingParams",
    "effects",
    "shading_terms",
    "TERM_COEFFICIENTS",
    "EFFECTS",
    "SECONDARY_EFFECTS",
    "mesh_is_convex",
    "CONVEXITY_RTOL",
    "can_occlude",
]

EFFECTS = frozenset(
    {"ambient", "diffuse", "specular", "attenuation", "spot", "depth_cue", "area", "shadows", "reflection", "transmission"}
)

#: The ray tracer's secondary rays (``diffshade.raytrace``); the rasterizer simulates neither.
SECONDARY_EFFECTS = frozenset({"reflection", "transmission"})

#: ``mesh_is_convex`` tolerance, relative to the mesh's bounding-box diagonal: how
#: far in front of a neighbour's plane a vertex may lie (a concavity that small
#: casts no visible shadow) and how close two vertices must be to count as one.
CONVEXITY_RTOL = 1e-6


class ShadingParams(NamedTuple):
    """The differentiable inputs of the shading stage (a pytree)."""

    materials: tuple
    lights: tuple
    ambient: AmbientLight | None
    depth_cue: DepthCue | None


class Shape(eqx.Module):
    """A triangle mesh with one material. ``name`` is the Mitsuba id where there is one.

    ``sphere``: None, or ``(centre (3,), radius)`` when the mesh tessellates an
    analytic sphere (Mitsuba's ``sphere``): the rasterizer draws the mesh, the
    ray tracer intersects the sphere itself (a glass ball must not refract
    through facets).
    """

    mesh: Mesh
    material: Phong
    name: str = eqx.field(static=True, default="")
    sphere: tuple | None = None

    def __check_init__(self):
        if self.sphere is not None:
            ok = isinstance(self.sphere, tuple) and len(self.sphere) == 2
            c, r = (np.asarray(x, dtype=np.float64) for x in self.sphere) if ok else (None, None)
            if not ok or c.shape != (3,) or r.shape != () or not np.isfinite(c).all() or not (np.isfinite(r) and r > 0):
                raise ValueError(f"Shape.sphere must be None or (centre (3,), radius > 0), finite, got {self.sphere!r}")
        if not isinstance(self.mesh, Mesh):
            raise TypeError(f"Shape.mesh must be a diffshade Mesh (ds.geometry.icosphere(), ...), got {type(self.mesh).__name__}")
        if not isinstance(self.material, Phong):
            raise TypeError(f"Shape.material must be a Phong material (ds.Phong, ds.lambertian), got {type(self.material).__name__}")
        if not isinstance(self.name, str):
            raise TypeError(f"Shape.name must be a string (the Mitsuba id), got {type(self.name).__name__}")


class Scene(eqx.Module):
    """Camera, shapes and lights: what ``render`` takes."""

    camera: Camera
    shapes: tuple
    lights: tuple
    ambient: AmbientLight | None = None
    depth_cue: DepthCue | None = None

    def __init__(self, camera, shapes, lights=(), ambient=None, depth_cue=None):
        if not isinstance(camera, Camera):
            raise TypeError(f"Scene.camera must be a diffshade Camera, got {type(camera).__name__}")
        shapes = tuple(shapes) if isinstance(shapes, (list, tuple)) else (shapes,)
        if not shapes:
            raise ValueError("Scene needs at least one shape")
        for s in shapes:
            if not isinstance(s, Shape):
                raise TypeError(f"Scene.shapes must hold Shape objects, got {type(s).__name__}")
        lights = tuple(lights) if isinstance(lights, (list, tuple)) else (lights,)
        for light in lights:
            if isinstance(light, AmbientLight):
                raise TypeError("pass an AmbientLight as Scene(ambient=...), not in lights")
            if not isinstance(light, AbstractLight):
                raise TypeError(f"Scene.lights must hold lights, got {type(light).__name__}")
        if ambient is not None and not isinstance(ambient, AmbientLight):
            raise TypeError(f"Scene.ambient must be an AmbientLight, got {type(ambient).__name__}")
        if depth_cue is not None and not isinstance(depth_cue, DepthCue):
            raise TypeError(f"Scene.depth_cue must be a DepthCue, got {type(depth_cue).__name__}")
        names = [s.name for s in shapes if s.name]
        if len(names) != len(set(names)):
            raise ValueError(f"Scene: shape names must be unique, got {names}")
        for light in lights:
            if isinstance(light, AREA_LIGHTS) and light.shape and light.shape not in names:
                raise ValueError(f"{type(light).__name__}.shape {light.shape!r} names no shape of the scene (shape names: {names})")
        self.camera, self.shapes, self.lights = camera, shapes, lights
        self.ambient, self.depth_cue = ambient, depth_cue

    @property
    def materials(self) -> tuple:
        return tuple(s.material for s in self.shapes)

    @property
    def params(self) -> ShadingParams:
        """The shading stage's differentiable inputs."""
        return ShadingParams(self.materials, self.lights, self.ambient, self.depth_cue)

    def with_params(self, params: ShadingParams) -> "Scene":
        """This scene with its materials and lights replaced by ``params``."""
        shapes = tuple(eqx.tree_at(lambda s: s.material, s, m) for s, m in zip(self.shapes, params.materials))
        return Scene(self.camera, shapes, params.lights, params.ambient, params.depth_cue)

    def with_material(self, shape, material: Phong) -> "Scene":
        """This scene with the material of ``shape`` (its name or index) replaced, e.g. a fit's start."""
        names = [s.name for s in self.shapes]
        if isinstance(shape, str):
            if shape not in names:
                raise ValueError(f"with_material: no shape named {shape!r}; shape names are {names}")
            shape = names.index(shape)
        if not 0 <= int(shape) < len(self.shapes):
            raise ValueError(f"with_material: shape index {shape} is out of range (the scene has {len(self.shapes)} shapes)")
        if not isinstance(material, Phong):
            raise TypeError(f"with_material takes a Phong material, got {type(material).__name__}")
        mats = list(self.materials)
        mats[int(shape)] = material
        return self.with_params(self.params._replace(materials=tuple(mats)))

    def with_light(self, index: int, light) -> "Scene":
        """This scene with light ``index`` of ``lights`` replaced."""
        if not 0 <= int(index) < len(self.lights):
            raise ValueError(f"with_light: light index {index} is out of range (the scene has {len(self.lights)} lights)")
        if not isinstance(light, AbstractLight) or isinstance(light, AmbientLight):
            raise TypeError(f"with_light takes a local light, got {type(light).__name__}")
        lights = list(self.lights)
        lights[int(index)] = light
        return self.with_params(self.params._replace(lights=tuple(lights)))

    def with_area_samples(self, samples: int) -> "Scene":
        """This scene with every area light sampled at ``samples`` points (an ``AreaLight`` takes a perfect square).

        The samples are a geometry-stage setting (a shadow ray goes to each), so
        a renderer prepared for the old count is prepared again for the new one.
        """
        lights = tuple(dataclasses.replace(light, samples=samples) if isinstance(light, AREA_LIGHTS) else light
                       for light in self.lights)
        return self.with_params(self.params._replace(lights=lights))

    @property
    def effects(self) -> frozenset:
        """What this scene calls for, with no parameter being fitted (see ``effects``)."""
        return effects(self)


def _nonzero(x, unknown: bool = True) -> bool:
    """Whether ``x`` is non-zero; a traced value (not known) counts as ``unknown``."""
    c = concrete(x)
    return unknown if c is None else bool(np.any(c != 0.0))


def _is_fitted(fitted, field: str) -> bool:
    return any(f == field or f.endswith("." + field) for f in fitted)


#: The local model's terms, each with the coefficient that switches it on (for messages).
TERM_COEFFICIENTS = {"ambient": "ka", "diffuse": "kd", "specular": "ks", "depth_cue": None}


def shading_terms(params: ShadingParams, fitted=(), traced_nonzero: bool = True, known=frozenset()) -> frozenset:
    """The terms of ``TERM_COEFFICIENTS`` that shading values ``params`` call for, with the names in ``fitted`` varying.

    A term is left out only when it is *exactly* zero and not fitted: fitting
    ``ks`` of a material whose ``ks`` starts at 0 keeps ``specular``. A traced
    value counts as ``traced_nonzero`` (``effects`` keeps its term; a renderer's
    per-call check, which cannot know it, does not refuse it). Terms in
    ``known`` are not looked at (their values are not read; they are not in the
    result): a renderer's check asks only about the terms it lacks, since
    reading a value off the device costs microseconds per field.
    """
    nonzero = lambda x: _nonzero(x, traced_nonzero)  # noqa: E731
    mats, amb = params.materials, params.ambient
    out = set()
    if "ambient" not in known and amb is not None and (nonzero(amb.intensity) or _is_fitted(fitted, "intensity")):
        if any(nonzero(m.ka) for m in mats) or _is_fitted(fitted, "ka"):
            out.add("ambient")
    if params.lights:
        for term in ("diffuse", "specular"):
            k = TERM_COEFFICIENTS[term]
            if term not in known and (any(nonzero(getattr(m, k)) for m in mats) or _is_fitted(fitted, k)):
                out.add(term)
    if params.depth_cue is not None:
        out.add("depth_cue")
    return frozenset(out)


def effects(scene: Scene, fitted=()) -> frozenset:
    """The effects ``scene`` calls for when the parameters named in ``fitted`` vary.

    The local model's terms (``shading_terms``), each light's own effects,
    ``shadows`` where a lit term is on and something can occlude, and the ray
    tracer's ``reflection`` and ``transmission`` where a material calls for them.
    """
    out = set(shading_terms(scene.params, tuple(fitted)))
    mats = scene.materials
    if any(m.has_reflection for m in mats) or _is_fitted(fitted, "kr"):
        out.add("reflection")
    if any(m.has_transmission for m in mats) or _is_fitted(fitted, "kt"):
        out.add("transmission")
    if scene.lights:
        for light in scene.lights:
            out |= light.effects
        if out & {"diffuse", "specular"} and can_occlude(scene.shapes):
            out.add("shadows")
    return frozenset(out)


# mesh_is_convex results by the identity of a mesh's (read-only) arrays: ``effects`` runs on
# every ``prepare`` and the test costs ~0.2 s on a level-5 icosphere. Weak references make
# sure an entry is only used for the very arrays it was computed from.
_CONVEX_CACHE: dict = {}


def _mesh_is_convex_cached(mesh) -> bool:
    v, f = mesh.vertices, mesh.faces
    key = (id(v), id(f))
    hit = _CONVEX_CACHE.get(key)
    if hit is not None and hit[0]() is v and hit[1]() is f:
        return hit[2]
    result = mesh_is_convex(v, f)
    try:
        _CONVEX_CACHE[key] = (weakref.ref(v), weakref.ref(f), result)
    except TypeError:  # arrays that take no weak reference are just not cached
        pass
    if len(_CONVEX_CACHE) > 256:  # drop entries whose arrays are gone
        for k in [k for k, (rv, rf, _) in _CONVEX_CACHE.items() if rv() is None or rf() is None]:
            del _CONVEX_CACHE[k]
    return result


def can_occlude(shapes) -> bool:
    """Whether something in ``shapes`` can shadow something: several shapes, or one non-convex mesh."""
    shapes = tuple(shapes)
    if len(shapes) > 1:
        return True
    return not _mesh_is_convex_cached(shapes[0].mesh)


def _component_labels(n: int, a, b) -> np.ndarray:
    """(n,) the smallest vertex index of each vertex's connected component, edges ``a[k] -- b[k]``.

    Hooking and pointer jumping (Shiloach and Vishkin): every root takes the
    smallest root across its edges, then every vertex jumps to its root, until
    nothing changes; a few passes for a mesh. Plain numpy: scipy's graph
    routines would cost a fresh process 0.15 to 0.3 s to import for this one test.
    """
    label = np.arange(n)
    while True:
        la, lb = label[a], label[b]
        low = np.minimum(la, lb)
        hooked = label.copy()
        np.minimum.at(hooked, la, low)
        np.minimum.at(hooked, lb, low)
        while True:  # jump to the roots
            jumped = hooked[hooked]
            if np.array_equal(jumped, hooked):
                break
            hooked = jumped
        if np.array_equal(hooked, label):
            return label
        label = hooked


def mesh_is_convex(vertices, faces, rtol=CONVEXITY_RTOL) -> bool:
    """Whether a triangle mesh (closed or open) is convex, so that it cannot cast a shadow on itself.

    Convex here means: the mesh is one connected piece, and across every edge
    shared by two faces the vertex of each face opposite the edge lies on or
    behind the other face's plane (within ``rtol`` times the bounding-box
    diagonal). Faces are counter-clockwise seen from outside (the face normal
    ``(v1 - v0) x (v2 - v0)`` points out). A closed convex polyhedron
    (icosphere, box) and a flat or outward-bent open sheet (a rectangle) pass;
    a mesh of two separate boxes, or an L-shaped one, does not. An edge shared
    by more than two faces (non-manifold) counts as not convex.

    Vertices closer than ``rtol`` times the diagonal are merged first, so a
    mesh whose sides have their own copies of the corners (``mesh.box``)
    is judged by its shape, not its indexing. Zero-area faces are ignored.

    Args:
        vertices: (V, 3) positions; faces: (F, 3) vertex indices.
    """
    v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
    f = np.asarray(faces).reshape(-1, 3)
    if f.shape[0] == 0:
        return True
    diag = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0)))
    if diag == 0.0:
        return True
    tol = rtol * diag
    # weld: vertices on one grid cell of size tol are one vertex
    keys = np.round((v - v.min(axis=0)) / tol).astype(np.int64)
    _, weld = np.unique(keys, axis=0, return_inverse=True)
    weld = weld.reshape(-1)
    f = weld[f]
    tri = v[np.asarray(faces).reshape(-1, 3)]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1)
    good = (length > 0.0) & (f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])
    f, tri, normal = f[good], tri[good], normal[good] / length[good, None]
    if f.shape[0] == 0:
        return True
    n_vert = int(weld.max()) + 1
    # one connected piece (vertices joined by face edges)
    a = np.concatenate([f[:, 0], f[:, 1], f[:, 2]])
    b = np.concatenate([f[:, 1], f[:, 2], f[:, 0]])
    label = _component_labels(n_vert, a, b)
    if np.unique(label[np.unique(f)]).size > 1:
        return False
    # every edge with its face and the face's opposite corner
    face_of = np.repeat(np.arange(f.shape[0]), 3)
    lo = np.minimum(np.stack([f[:, 0], f[:, 1], f[:, 2]], 1), np.stack([f[:, 1], f[:, 2], f[:, 0]], 1)).reshape(-1)
    hi = np.maximum(np.stack([f[:, 0], f[:, 1], f[:, 2]], 1), np.stack([f[:, 1], f[:, 2], f[:, 0]], 1)).reshape(-1)
    opposite = tri[:, [2, 0, 1]].reshape(-1, 3)  # the corner not on edge (k, k+1)
    order = np.lexsort((hi, lo))
    lo, hi, face_of, opposite = lo[order], hi[order], face_of[order], opposite[order]
    same = (lo[1:] == lo[:-1]) & (hi[1:] == hi[:-1])
    run_start = np.concatenate([[True], ~same])
    run_id = np.cumsum(run_start) - 1
    run_len = np.bincount(run_id)
    if np.any(run_len > 2):
        return False
    pairs = np.flatnonzero(same)  # entries pairs, pairs + 1 share an edge
    i, j = pairs, pairs + 1
    fi, fj = face_of[i], face_of[j]
    ahead_j = np.einsum("pc,pc->p", opposite[j] - tri[fi, 0], normal[fi])  # j's far corner vs i's plane
    ahead_i = np.einsum("pc,pc->p", opposite[i] - tri[fj, 0], normal[fj])
    return bool(np.all(ahead_j <= tol) and np.all(ahead_i <= tol))
