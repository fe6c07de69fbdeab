"""The one ray-query interface of the geometry stage: two back-ends over one mesh (and spheres), one rule between them.

Every ray query of diffshade goes through an ``AbstractRayBackend`` built over
one triangle mesh ``(vertices (V, 3), faces (F, 3))`` and optionally a set of
analytic spheres ``spheres=(centres (S, 3), radii (S,))`` (Mitsuba's
``sphere``: a refracting ball is not to be seen through its facets), with
three methods:
``primary(camera, pixels=None)`` gives what each pixel-centre ray of the
camera (or of some of its pixels) hits first (``Fragments``: face id, distance,
barycentrics; the G-buffer is built from it), ``closest_hit(origins, directions, tmax)`` the first hit of arbitrary
rays in ``0 < t < tmax`` (``Hits``: distance, face id, barycentrics, with
``-1`` / ``inf`` / 0 where nothing is hit; the hemicube, a ray tracer's
secondary rays) and ``occluded(origins, directions, tmax)`` whether anything
lies on each segment (bool; shadow rays and radiosity's visibility segments).
Hits are two-sided; directions are unit, so ``t`` is a distance; ties go to the
smaller face index. ``closest_hit`` and ``occluded`` see the spheres too
(two-sided: a ray starting inside one hits its exit point; a tangent ray
hits): ``Hits.sphere_id`` names the sphere hit first (then ``face_id = -1``,
barycentrics 0), and between a triangle and a sphere at exactly the same
``t`` the triangle wins. ``primary`` is mesh-only for now: a back-end with
spheres raises ``NotImplementedError`` there. ``JaxBackend`` answers in pure
JAX and float64 (the tiled z-buffer ``_raster.rasterize`` for primary rays,
one brute-force ray/triangle kernel with an any/closest switch, ``_jax_rays``,
for the others, and its ray/sphere twin for spheres; runs wherever JAX runs,
O(rays x triangles)); ``MitsubaBackend`` answers with
Mitsuba 3's BVH (``_mitsuba``: float32 casting, O(rays x log triangles), ~0.4 s
to start Mitsuba once per process). Both give the same answers on shared
scenes up to float32 rounding of near-edge rays (tests/test_backends.py).
``ray_backend(name, vertices, faces, work=, query=, spheres=None)`` is the
one rule that picks: ``"jax"``, ``"mitsuba"``, or ``"auto"``: JAX while the
query's ray x primitive pairs ``work`` (rays x (faces + spheres)) stay within
``JAX_PRIMARY_LIMIT`` (primary) or ``JAX_RAY_LIMIT`` (the other two), Mitsuba
beyond, and JAX with a warning
should Mitsuba fail to start. Callers offset their rays off surfaces with the
constants of ``_epsilons.py``, where every ray tolerance lives.

Neighbours: _jax_rays.py, _raster.py, _mitsuba.py (the implementations),
_epsilons.py, _gbuffer.py (primary visibility and shadow rays through this),
``diffshade.radiosity`` (segment visibility and the hemicube through this).
"""

from __future__ import annotations

import abc
import warnings
from typing import NamedTuple, final

import numpy as np

from .._validate import validate_mesh
from . import _jax_rays, _mitsuba
from ._raster import Fragments, rasterize

__all__ = [
    "AbstractRayBackend",
    "JaxBackend",
    "MitsubaBackend",
    "Hits",
    "ray_backend",
    "GEOMETRY_BACKENDS",
    "RAY_QUERIES",
    "JAX_PRIMARY_LIMIT",
    "JAX_RAY_LIMIT",
]

#: Back-end names understood by ``ray_backend`` (and everything that takes ``backend=``).
GEOMETRY_BACKENDS = ("auto", "jax", "mitsuba")
#: The interface's queries; ``ray_backend``'s ``query`` picks the JAX limit by them.
RAY_QUERIES = ("primary", "closest_hit", "occluded")

#: ``"auto"`` rasterises with JAX while triangles x pixels is at most this.
#: Mitsuba's BVH is faster per call at every size measured (benchmarks/backend_speed.py:
#: 4.6 against 1.2 ms at 64^2 x 20 triangles), but starting Mitsuba costs ~0.4 s per
#: process and casts in float32; below 1e8 pairs the JAX rasterizer takes < ~60 ms,
#: needs nothing but JAX and picks faces in float64.
JAX_PRIMARY_LIMIT = 1e8

#: ``"auto"`` casts other rays (shadow rays, segments, hemicube pixels) by brute force in
#: JAX while rays x triangles is at most this (~0.3 s at the measured ~1.5e8 tests/s,
#: comparable to Mitsuba's start-up), and with Mitsuba's BVH beyond.
JAX_RAY_LIMIT = 5e7


class Hits(NamedTuple):
    """First hits of ``N`` rays (``closest_hit``).

    Attributes:
        t: (N,) float64 distance along the ray, ``inf`` where nothing is hit.
        face_id: (N,) int64 index into the back-end's faces, -1 where no face is hit first.
        barycentric: (N, 3) float64 weights of the face's vertices 0, 1, 2
            (non-negative, summing to 1), 0 where no face is hit first.
        sphere_id: (N,) int64 index into the back-end's spheres, -1 where no sphere is hit
            first (always -1 without spheres).
    """

    t: np.ndarray
    face_id: np.ndarray
    barycentric: np.ndarray
    sphere_id: np.ndarray


def _no_sphere_hits(t, face, bary) -> Hits:
    """The mesh's hits as ``Hits``: no sphere hit."""
    return Hits(t, face, bary, np.full(face.shape, -1, np.int64))


def _check_spheres(spheres, where):
    """``spheres`` as ``(centres (S, 3) float64, radii (S,) float64)``, None for none, or a ValueError naming the fault."""
    if spheres is None:
        return None
    if not isinstance(spheres, (tuple, list)) or len(spheres) != 2:
        raise ValueError(f"{where}: spheres must be None or a pair (centres (S, 3), radii (S,)), got {type(spheres).__name__}")
    c, r = (np.asarray(x) for x in spheres)
    for name, x in (("centres", c), ("radii", r)):
        if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
            raise ValueError(f"{where}: sphere {name} must be real numbers, got dtype {x.dtype}")
    if c.ndim != 2 or c.shape[1] != 3:
        raise ValueError(f"{where}: sphere centres must have shape (S, 3), got {c.shape}")
    if r.shape != (c.shape[0],):
        raise ValueError(f"{where}: sphere radii must have shape ({c.shape[0]},) (one per centre), got {r.shape}")
    c, r = c.astype(np.float64), r.astype(np.float64)
    if not np.isfinite(c).all():
        bad = int(np.flatnonzero(~np.all(np.isfinite(c), axis=1))[0])
        raise ValueError(f"{where}: sphere centres must be finite; sphere {bad} has centre {c[bad].tolist()}")
    if not (np.isfinite(r) & (r > 0)).all():
        bad = int(np.flatnonzero(~(np.isfinite(r) & (r > 0)))[0])
        raise ValueError(f"{where}: sphere radii must be finite and > 0; sphere {bad} has radius {r[bad]}")
    return (c, r) if c.shape[0] else None  # no spheres: the mesh-only back-end


def _check_rays(origins, directions, tmax, where):
    """``(origins (N, 3), unit directions (N, 3), tmax (N,))`` as float64, or a ValueError naming the fault."""
    o = np.asarray(origins, np.float64)
    d = np.asarray(directions, np.float64)
    if o.ndim != 2 or o.shape[1] != 3:
        raise ValueError(f"{where}: origins must have shape (N, 3), got {o.shape}")
    if d.shape != o.shape:
        raise ValueError(f"{where}: directions must have the origins' shape {o.shape}, got {d.shape}")
    N = o.shape[0]
    tm = np.asarray(tmax, np.float64)
    if tm.ndim == 0:
        tm = np.full(N, float(tm))
    if tm.shape != (N,):
        raise ValueError(f"{where}: tmax must be a scalar or have shape ({N},), got {tm.shape}")
    for name, x in (("origins", o), ("directions", d)):
        if not np.isfinite(x).all():
            bad = int(np.flatnonzero(~np.all(np.isfinite(x), axis=1))[0])
            raise ValueError(f"{where}: {name} must be finite; ray {bad} has {x[bad].tolist()}")
    if N:
        length2 = np.einsum("nc,nc->n", d, d)
        worst = int(np.argmax(np.abs(length2 - 1.0)))
        if abs(np.sqrt(length2[worst]) - 1.0) > 1e-6:
            raise ValueError(f"{where}: directions must be unit vectors; ray {worst} has |d| = {np.sqrt(length2[worst])}")
    if np.isnan(tm).any() or (tm < 0).any():
        bad = int(np.flatnonzero(np.isnan(tm) | (tm < 0))[0])
        raise ValueError(f"{where}: tmax must be >= 0 (inf allowed); ray {bad} has tmax = {tm[bad]}")
    return o, d, tm


class AbstractRayBackend(abc.ABC):
    """Ray queries against one triangle mesh and optional spheres (module docstring); built by ``ray_backend``.

    Attributes:
        vertices: (V, 3) float64; faces: (F, 3) int64 (validated; ``F = 0``: no face is hit).
        spheres: None, or ``(centres (S, 3) float64, radii (S,) float64)`` (validated:
            finite centres, finite radii > 0; an empty set is None).
        name: ``"jax"`` or ``"mitsuba"``.
    """

    name: str
    vertices: np.ndarray
    faces: np.ndarray
    spheres: tuple | None

    def primary(self, camera, pixels=None) -> Fragments:
        """First hit of every pixel-centre ray of ``camera`` (``camera.rays()``, inside ``camera.clip_range()``).

        ``pixels``: None for the whole ``(H, W)`` film; else flat indices into it
        (any shape ``S``), and the ``Fragments`` are ``S``-shaped: the whole film's
        at those pixels. Mesh only: a back-end with spheres raises ``NotImplementedError``
        (spheres are not yet in primary visibility).
        """
        if self.spheres is not None:
            raise NotImplementedError(
                f"{self.name} primary: spheres are not yet in primary visibility; build the back-end without "
                "spheres for primary rays (closest_hit and occluded see them)"
            )
        return self._primary(camera, pixels)

    @abc.abstractmethod
    def _primary(self, camera, pixels) -> Fragments: ...

    @abc.abstractmethod
    def _closest_hit(self, o, d, tm) -> Hits: ...

    @abc.abstractmethod
    def _occluded(self, o, d, tm) -> np.ndarray: ...

    def closest_hit(self, origins, directions, tmax=np.inf) -> Hits:
        """First hit of each ray ``origins + t directions`` with ``0 < t < tmax``.

        Args:
            origins: (N, 3) finite ray origins (offset off their surface by the caller).
            directions: (N, 3) unit directions.
            tmax: scalar or (N,), ``>= 0`` (``inf``, the default, allowed).

        Returns:
            ``Hits(t (N,), face_id (N,), barycentric (N, 3), sphere_id (N,))``: the nearest
            triangle or sphere (an exact tie in ``t``: the triangle).
        """
        return self._closest_hit(*_check_rays(origins, directions, tmax, f"{self.name} closest_hit"))

    def occluded(self, origins, directions, tmax) -> np.ndarray:
        """Whether a triangle or sphere lies on each ray ``origins + t directions``, ``0 < t < tmax``: (N,) bool.

        Arguments as ``closest_hit``; ``tmax`` usually the distance to the
        light, shortened by ``SHADOW_TMAX_SHRINK``.
        """
        return self._occluded(*_check_rays(origins, directions, tmax, f"{self.name} occluded"))


@final
class JaxBackend(AbstractRayBackend):
    """Pure JAX, float64: the tiled z-buffer for primary rays, the brute-force kernel for the others."""

    name = "jax"

    def __init__(self, vertices, faces, spheres=None):
        self.vertices, self.faces = validate_mesh(vertices, faces, "JaxBackend")
        self.spheres = _check_spheres(spheres, "JaxBackend")
        self._table = None  # the kernel's triangle rows, built on the first non-primary query
        self._sphere_table = None if self.spheres is None else _jax_rays.sphere_table(*self.spheres)

    def _triangles(self):
        if self._table is None:
            self._table = _jax_rays.triangle_table(self.vertices, self.faces)
        return self._table

    def _primary(self, camera, pixels) -> Fragments:
        # The z-buffer works on whole tiles: some pixels are the whole film's, gathered
        # (``auto`` picks JAX for films it rasterises in milliseconds).
        frag = rasterize(camera, self.vertices, self.faces)
        if pixels is None:
            return frag
        flat = np.asarray(pixels)
        return Fragments(*(np.asarray(a).reshape(-1, *np.shape(a)[2:])[flat] for a in frag))

    def _closest_hit(self, o, d, tm):
        mesh = _no_sphere_hits(*_jax_rays.cast(o, d, tm, self._triangles(), closest=True))
        if self._sphere_table is None:
            return mesh
        t_s, sphere = _jax_rays.cast_spheres(o, d, tm, self._sphere_table, closest=True)
        first = t_s < mesh.t  # strict: an exact tie goes to the triangle
        return Hits(
            np.where(first, t_s, mesh.t), np.where(first, -1, mesh.face_id),
            np.where(first[:, None], 0.0, mesh.barycentric), np.where(first, sphere, -1),
        )

    def _occluded(self, o, d, tm):
        blocked = _jax_rays.cast(o, d, tm, self._triangles(), closest=False)
        if self._sphere_table is None:
            return blocked
        return blocked | _jax_rays.cast_spheres(o, d, tm, self._sphere_table, closest=False)


@final
class MitsubaBackend(AbstractRayBackend):
    """Mitsuba 3's BVH (float32; ``_mitsuba.py``). Building it starts Mitsuba and builds the BVH (cached by content).

    Raises ``RuntimeError`` (or ``ImportError``) when Mitsuba's LLVM variant cannot start.
    """

    name = "mitsuba"

    def __init__(self, vertices, faces, spheres=None):
        self.vertices, self.faces = _mitsuba.validate_mitsuba_mesh(vertices, faces, "MitsubaBackend")
        self.spheres = _check_spheres(spheres, "MitsubaBackend")
        # positional: the scene of the mesh alone is the same call (and cache entry) as before spheres
        self._scene = _mitsuba.mesh_scene(self.vertices, self.faces, self.spheres)

    def _primary(self, camera, pixels) -> Fragments:
        return _mitsuba.trace_primary(camera, self.vertices, self.faces, pixels)  # only those pixels' rays

    def _closest_hit(self, o, d, tm):
        if self.spheres is None:
            return _no_sphere_hits(*_mitsuba.closest_hit(self._scene, o, d, tm))
        return Hits(*_mitsuba.closest_hit(self._scene, o, d, tm, self.spheres))

    def _occluded(self, o, d, tm):
        return _mitsuba.occluded(self._scene, o, d, tm)


def ray_backend(name: str, vertices, faces, *, work: float, query: str, spheres=None) -> AbstractRayBackend:
    """The back-end that answers ``query`` over the mesh (and spheres): the one rule of the geometry stage.

    Args:
        name: ``"jax"``, ``"mitsuba"`` or ``"auto"`` (``GEOMETRY_BACKENDS``).
        vertices: (V, 3), faces: (F, 3) the mesh.
        work: ray x primitive pairs the caller will ask for, a sphere counting as a
            triangle: rays x (faces + spheres) (pixels x faces for primary rays).
        query: ``"primary"``, ``"closest_hit"`` or ``"occluded"``: which limit ``"auto"`` compares
            ``work`` with (``JAX_PRIMARY_LIMIT``, else ``JAX_RAY_LIMIT``).
        spheres: None, or ``(centres (S, 3), radii (S,))``: analytic spheres that
            ``closest_hit`` and ``occluded`` see with the mesh (not ``primary``).

    Returns:
        A ``JaxBackend`` for ``"jax"`` or for ``"auto"`` within the limit; else a
        ``MitsubaBackend`` (for ``"auto"``, a ``JaxBackend`` and a warning if
        Mitsuba fails to start; by name, the error).
    """
    if name not in GEOMETRY_BACKENDS:
        raise ValueError(f"unknown geometry back-end {name!r} for {query}; choose one of {GEOMETRY_BACKENDS}")
    if query not in RAY_QUERIES:
        raise ValueError(f"unknown ray query {query!r}; choose one of {RAY_QUERIES}")
    limit = JAX_PRIMARY_LIMIT if query == "primary" else JAX_RAY_LIMIT
    if name == "jax" or (name == "auto" and work <= limit):
        return JaxBackend(vertices, faces, spheres)
    if name == "mitsuba":
        return MitsubaBackend(vertices, faces, spheres)
    try:
        return MitsubaBackend(vertices, faces, spheres)
    except (ImportError, RuntimeError) as err:
        warnings.warn(
            f"{query}: {work:.3g} pairs exceed the JAX limit {limit:.3g}, but the Mitsuba back-end failed "
            f"({type(err).__name__}: {err}); using the JAX back-end",
            stacklevel=3,
        )
        return JaxBackend(vertices, faces, spheres)
