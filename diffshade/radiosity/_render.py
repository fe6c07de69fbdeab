"""Radiosity as a renderer: patches and form factors once, a differentiable solve and display per call.

``prepare(scene)`` is radiosity's geometry stage: the scene's surfaces split
into patches (``make_patches``), the form factors between them with visibility
(``form_factor_matrix``), and the camera's G-buffer with each pixel's patch and
its barycentrics in it (``locate``). None of that depends on the reflectances
or the emission, so a fit builds it once. The returned ``RadiosityRenderer``
takes the same ``ShadingParams`` as the local-illumination renderer:

- the reflectance of every patch is its shape's ``kd`` (a Mitsuba ``diffuse``
  loads as ``kd = reflectance``);
- the patches of a shape an ``AreaLight`` is attached to (``AreaLight.shape``)
  emit ``W = pi L_e`` (their front side, as Mitsuba's ``area`` emitter does);
- ``B = solve(F, rho, W)`` (``_solve.py``; implicit gradients);
- by default each pixel is a **final gather** (``gather=True``): the light that
  arrives straight from the area lights is the local-illumination renderer's
  (``render.prepare``: Lambert's exact formula times the visible share of the
  light's samples), and the light reflected once or more arrives from the
  converged patches, ``L = L_direct + k_d / pi sum_j G_xj (B_j - W_j)``,
  with ``G_xj`` the form factor from the pixel's own point to patch ``j`` times
  its visibility (``gather_factors``). The image is then no longer limited by
  the patch size: shadows and corners are per pixel.
- with ``gather=False`` each pixel shows the outgoing radiance ``L = B / pi``
  of the patch it sees: constant per patch (``interpolate=False``, flat) or the
  vertex radiosities (``vertex_average``) interpolated across the patches
  (``interpolate=True``, Gouraud-style). A visible emitter shows ``L_e`` plus
  what it reflects, as in Mitsuba.

How the form factors are computed (``Hemicube(resolution)``, the default, or
``Contour(...)``) and how the system is solved (``Direct()``, ``Jacobi(...)``, ...) are objects
holding their own options; their names are shorthands. The seconds the
geometry stage took are measurement data, so they are not part of the
renderer (whose treedef a fit's compile cache keys on): ``prepare_with_timings``
returns them beside it.

Only diffuse transport is simulated: point, spot and directional lights have no
patches and are an error; an ambient light or depth cue would be ignored, so it
is an error too. Back faces show black (materials are one-sided).

Neighbours: _patches.py, _form_factors.py, _solve.py (the three stages),
``diffshade.render`` (``render(scene, method="radiosity")``), ``diffshade.fit``
(fits reflectances through this renderer).
"""

from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validate import check_memory, flag, positive_int, positive_number, shading_dtype
from ..render import RADIOSITY_COUNTS, RADIOSITY_MAX_SUPERSAMPLE, Film, Renderer, cast_floats, render_to_rtol
from ..render import prepare as prepare_raster
from ..scene import as_rfilter
from ..scene import AREA_LIGHTS, Scene
from ..visibility import GBuffer, gbuffer, scene_geometry, shadow_ray_offset, take_samples
from ._form_factors import AbstractFormFactorMethod, _newell, as_form_factor_method, form_factor_matrix, gather_factors
from ._hierarchy import (DEFAULT_ELEMENTS, DEFAULT_EPS, SparseGather, gather_links, regathered_operator,
                         scene_hierarchy, shape_values)
from ._patches import locate, make_patches
from ._solve import AbstractSolver, as_solver, solve

__all__ = ["RadiosityRenderer", "RadiosityTimings", "prepare", "prepare_with_timings"]


class RadiosityTimings(NamedTuple):
    """Seconds spent by radiosity's geometry stage (``prepare_with_timings``).

    Attributes:
        patches: making the patches.
        form_factors: the unoccluded form factors (``FormFactorInfo.seconds_unoccluded``).
        visibility: their ray casting (``FormFactorInfo.seconds_visibility``).
        gbuffer: the camera's G-buffer and the pixel-to-patch map, and with the
            gather its factors, visibility and direct renderer.
    """

    patches: float
    form_factors: float
    visibility: float
    gbuffer: float


class RadiosityRenderer(eqx.Module):
    """Radiosity's shading stage: reflectances and emission in, image out (differentiable).

    Call it with ``scene.params`` (or a modified copy) for the ``(H, W, 3)``
    image; ``radiosities(params)`` gives ``(B (N, 3), SolveInfo)``.

    Attributes:
        gbuffer: the camera's G-buffer (as ``Renderer.gbuffer``: ``hit`` is what a fit masks by).
        F: (N, N) form factors from patch i to patch j.
        areas: (N,) patch areas.
        patch_shape: (N,) shape index of each patch; emitter: (N,) index of the
            area light a patch emits for, -1 for none.
        pixel_patch: (Hs, Ws) patch seen by each (super)sample, -1 for none or a back face.
        pixel_bary: (Hs, Ws, 3) barycentrics inside that patch.
        vertex_index: (N, 3) patch corners (welded vertices), for interpolation.
        vertex_weight: (N, 3) ``A_p / sum of the areas at that vertex``.
        film: the camera's film (``render.Film``): how the samples become pixels,
            the whole image or, from ``at_pixels``, some pixels (images ``(pixels, 3)``).
        solver: the radiosity solver (an ``AbstractSolver``, static).
        gather: (Hs, Ws, N) the final gather's form factors from each sample's
            point to each patch, with visibility (``gather_factors``; 0 where the
            sample sees nothing or a back face); None without the gather.
        direct: the local-illumination ``Renderer`` of the light straight from
            the area lights (the gather's first term); None without the gather,
            or where a light's polygons are not its shape's surface (then the
            emitting patches' light is gathered with the rest, ``_lights_are_their_shapes``).
    """

    gbuffer: GBuffer
    F: jnp.ndarray
    areas: jnp.ndarray
    patch_shape: jnp.ndarray
    emitter: jnp.ndarray
    pixel_patch: jnp.ndarray
    pixel_bary: jnp.ndarray
    vertex_index: jnp.ndarray
    vertex_weight: jnp.ndarray
    num_vertices: int = eqx.field(static=True)
    interpolate: bool = eqx.field(static=True)
    film: Film
    solver: AbstractSolver = eqx.field(static=True)
    gather: jnp.ndarray | None = None
    direct: Renderer | None = None

    @property
    def dtype(self):
        return self.F.dtype

    def at_pixels(self, idx) -> "RadiosityRenderer":
        """The same solve displayed on the pixels ``idx`` alone (as ``Renderer.at_pixels``): images ``(len(idx), 3)``.

        On a renderer from ``at_pixels``, ``idx`` index its ``pixels`` (a ``1 x pixels`` image).
        """
        index, film = self.film.at_pixels(idx, self.dtype)
        gathered = {}
        if self.gather is not None:
            take = self.gather.take(index) if isinstance(self.gather, SparseGather) else take_samples(self.gather, index)
            gathered = {"gather": take, "direct": None if self.direct is None else self.direct.at_pixels(idx)}
        return dataclasses.replace(
            self,
            gbuffer=self.gbuffer.at_samples(index),
            pixel_patch=take_samples(self.pixel_patch, index),
            pixel_bary=take_samples(self.pixel_bary, index),
            film=film,
            **gathered,
        )

    @property
    def count(self) -> int:
        """Number of patches."""
        return int(self.areas.shape[0])

    def reflectance(self, params):
        """(N, 3) patch reflectances: each patch's shape's ``kd``."""
        kd = jnp.stack([jnp.asarray(m.kd) for m in params.materials])
        return kd[self.patch_shape]

    def emission(self, params):
        """(N, 3) emitted radiosity ``W = pi L_e`` of each patch."""
        if not params.lights:
            return jnp.zeros((self.count, 3), self.dtype)
        le = jnp.stack([jnp.asarray(light.intensity) for light in params.lights])
        w = jnp.pi * le[jnp.clip(self.emitter, 0, None)]
        return jnp.where((self.emitter >= 0)[:, None], w, 0.0)

    def radiosities(self, params):
        """``(B (N, 3), SolveInfo)``: the radiosity of every patch.

        Called eagerly, an unconverged iterative solve warns (``solve``). Under a
        trace (a fit's compiled steps) it does not report from inside: host
        callbacks in compiled loops can hang JAX's CPU runtime (jax#25861), and
        optimistix evaluates its zero-filled initial state, whose "solve" is not
        meant to converge. ``fit`` re-solves eagerly at the optimum, which reports.
        """
        traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(params))
        params = cast_floats(params, self.dtype)
        return solve(
            self.F,
            self.reflectance(params),
            self.emission(params),
            areas=self.areas,
            method=self.solver,
            check_inputs=not traced,
            on_unconverged="ignore" if traced else "warn",
        )

    def gathered(self, params, B):
        """The final gather's image of radiosities ``B`` (N, 3) under ``params``.

        ``L_direct + k_d / pi sum_j G_xj (B_j - W_j)`` per sample: the
        direct renderer's image (which shows visible emitters' ``L_e``) plus the
        light the patches reflect, gathered at each sample's own point.
        """
        params = cast_floats(params, self.dtype)
        W = self.emission(params)
        kd = jnp.stack([jnp.asarray(m.kd) for m in params.materials])[self.gbuffer.material_id]
        if self.direct is None:  # the patches emit too: gather all of B, and show the emission seen
            seen = self.pixel_patch >= 0
            emitted = jnp.where(seen[..., None], W[jnp.where(seen, self.pixel_patch, 0)], 0.0) / jnp.pi
            return self.film(emitted + kd / jnp.pi * self._gather(B))
        reflected = B - W  # what the patches reflect; the direct renderer has the emission
        indirect = kd / jnp.pi * self._gather(reflected)
        return self.direct(params) + self.film(indirect)

    def _gather(self, values):
        """(Hs, Ws, C) ``sum_j G_xj values_j``: dense over the patches, or sparse over the hierarchy's elements."""
        if isinstance(self.gather, SparseGather):
            return self.gather.apply(self.F.pull(values))
        return jnp.einsum("hwn,nc->hwc", self.gather, values)

    @property
    def covered(self) -> np.ndarray:
        """Which samples of the film's layout see a surface (``gbuffer.hit``): what a fit's default mask reads."""
        return np.asarray(self.gbuffer.hit)

    def display(self, B):
        """The patch image of radiosities ``B`` (N, 3): radiance ``B / pi`` of the patch each pixel sees (no gather)."""
        L = B / jnp.pi
        seen = self.pixel_patch >= 0
        patch = jnp.where(seen, self.pixel_patch, 0)
        if self.interpolate:
            per = (L[:, None, :] * self.vertex_weight[..., None]).reshape(-1, 3)
            Lv = jax.ops.segment_sum(per, self.vertex_index.reshape(-1), num_segments=self.num_vertices)
            corners = Lv[self.vertex_index[patch]]  # (Hs, Ws, 3 corners, 3 channels)
            image = jnp.einsum("hwk,hwkc->hwc", self.pixel_bary, corners)
        else:
            image = L[patch]
        return self.film(jnp.where(seen[..., None], image, 0.0))

    def __call__(self, params):
        B, _ = self.radiosities(params)
        return self.display(B) if self.gather is None else self.gathered(params, B)


def _check_scene(scene: Scene):
    if not isinstance(scene, Scene):
        raise TypeError(f"radiosity.prepare takes a diffshade Scene, got {type(scene).__name__}")
    for k, light in enumerate(scene.lights):
        if not isinstance(light, AREA_LIGHTS):
            raise ValueError(
                f"radiosity simulates diffuse transport between surfaces: light {k} is a "
                f"{type(light).__name__}, which has no surface; use area lights (Mitsuba 'area' emitters)"
            )
        if not light.shape:
            raise ValueError(
                f"radiosity: area light {k} is not attached to a shape (AreaLight.shape is empty), "
                "so it has no patches to emit from"
            )
    if scene.ambient is not None:
        raise ValueError("radiosity: the scene has an ambient light, which radiosity would ignore; remove it")
    if scene.depth_cue is not None:
        raise ValueError("radiosity: the scene has a depth cue, which radiosity would ignore; remove it")
    for s in scene.shapes:
        if np.any(np.asarray(s.material.ks) != 0):
            raise ValueError(
                f"radiosity: shape {s.name!r} has a specular term (ks != 0); radiosity is diffuse only"
            )


def _gather_points(x, centroids, vertices):
    """(M, 3) the points ``x`` the front samples gather at: each moved ``shadow_ray_offset`` towards ``centroids``, its patch's.

    A hit on the line where two walls meet lies in the plane of the other wall,
    which it would then not see at all (a point must be strictly in front of a
    polygon): half of what it gathers lost on the line, and all of it just off
    it. Moved into its own patch by far less than a pixel, it sees the other
    wall as its neighbours do, so the gather is continuous across the corner.
    """
    towards = centroids - x
    length = np.linalg.norm(towards, axis=1, keepdims=True)
    step = np.minimum(shadow_ray_offset(vertices), 0.5 * length)
    return x + towards * (step / np.where(length > 0.0, length, 1.0))


def _lights_are_their_shapes(scene: Scene, patches) -> bool:
    """Whether every area light's polygons cover its shape's surface (areas equal to 1e-6): then the
    direct light can come from the lights themselves (the local-illumination renderer), exactly.

    A loaded scene's lights are their shapes. A light declared on a shape it
    covers only part of (one face of a glowing room) is not: its shape's patches
    emit, so the gather takes their light from the patches.
    """
    names = [s.name for s in scene.shapes]
    for light in scene.lights:
        shape_area = float(patches.areas[patches.shape == names.index(light.shape)].sum())
        # half the norm of each polygon's vector area (Newell's normal)
        light_area = float(0.5 * np.linalg.norm(_newell(np.asarray(light.polygons()[0], dtype=np.float64)), axis=-1).sum())
        if not abs(light_area - shape_area) <= 1e-6 * shape_area:
            return False
    return True


#: Bytes per patch pair: the form factors, their visibility and the solve's copy, in float64.
BYTES_PER_PATCH_PAIR = 3 * 8

#: Bytes per (sample, patch) pair of the final gather: its factors in float64, and the renderer's copy.
BYTES_PER_GATHER_PAIR = 2 * 8


def _check_matrix_memory(n: int):
    check_memory(BYTES_PER_PATCH_PAIR * float(n) ** 2, f"radiosity with {n:,} patches ({n:,} x {n:,} form factors)", "count or raise size")


def _emitters(scene, shape):
    """(n,) the area light each patch or element (of shapes ``shape``) emits for, -1 for none."""
    names = [s.name for s in scene.shapes]
    emitter = np.full(shape.shape[0], -1, dtype=np.int32)
    for k, light in enumerate(scene.lights):
        emitter[shape == names.index(light.shape)] = k
    return emitter


def prepare(scene: Scene, *, rtol: float | None = None, **options) -> RadiosityRenderer:
    """Radiosity's geometry stage for ``scene``: the renderer of ``prepare_with_timings`` (same options).

    With ``rtol``, the renderer ``prepare_to_rtol`` chooses: the patch count and
    the gather's supersampling estimated to reach that relative RMSE.
    """
    if rtol is not None:
        return prepare_to_rtol(scene, rtol, **options)[0]
    return prepare_with_timings(scene, **options)[0]


#: How many of its pilots' renderers ``prepare_to_rtol`` keeps, so that the chosen one is seldom prepared twice.
KEPT_PILOTS = 3


def prepare_to_rtol(scene: Scene, rtol, *, where: str = "prepare", **options) -> tuple:
    """``(renderer, image, RenderInfo)``: the cheapest patch count and gather supersampling estimated to reach ``rtol``.

    ``rtol`` is the relative RMSE over covered pixels against the converged
    image, estimated from pilot renders at ``render.RADIOSITY_COUNTS`` patches
    and supersampling up to ``render.RADIOSITY_MAX_SUPERSAMPLE``
    (``render.render_to_rtol``; docs/accuracy.md). ``image`` is the renderer's
    image of ``scene.params``; the other ``options`` are ``prepare_with_timings``'s.
    ``render(scene, method="radiosity", rtol=)`` is this renderer's image.
    """
    rtol = positive_number(rtol, "rtol", where=where)
    if options.get("hierarchical"):
        raise TypeError(f"{where}: rtol= chooses the uniform patches' count; hierarchical radiosity refines by its "
                        "own eps=, so pass one or the other")
    chosen = sorted({"count", "size", "supersample"} & set(options))
    if chosen:
        raise TypeError(f"{where}: rtol= chooses radiosity's patch count itself; pass rtol= or {chosen[0]}=, not both")
    kept = {}

    def renderer_at(supersample, count):
        if (supersample, count) not in kept:
            kept[(supersample, count)] = prepare_with_timings(scene, supersample=supersample, count=count, **options)[0]
            while len(kept) > KEPT_PILOTS:
                kept.pop(next(iter(kept)))
        return kept[(supersample, count)]

    image, info = render_to_rtol(scene, rtol, lambda s, supersample, count: renderer_at(supersample, count)(s.params),
                                 max_supersample=RADIOSITY_MAX_SUPERSAMPLE, counts=RADIOSITY_COUNTS)
    return renderer_at(info.supersample, info.count), image, info


def prepare_with_timings(
    scene: Scene,
    *,
    count: int | None = None,
    size: float | None = None,
    form_factors: str | AbstractFormFactorMethod | None = None,
    samples: int | None = None,
    solver: str | AbstractSolver | None = None,
    tol: float | None = None,
    max_iterations: int | None = None,
    interpolate: bool = True,
    gather: bool = True,
    supersample: int = 1,
    rfilter=None,
    dtype=None,
    backend: str = "auto",
    progress=None,
    hierarchical: bool = False,
    eps: float | None = None,
) -> tuple[RadiosityRenderer, RadiosityTimings]:
    """Radiosity's geometry stage for ``scene`` (patches, form factors, the pixel-to-patch map), and its seconds.

    Args:
        scene: Lambertian shapes (``ks = 0``) and area lights attached to shapes.
        count, size: patch count or patch edge length (``make_patches``; default
            ``DEFAULT_COUNT`` patches): the main accuracy knob. With
            ``hierarchical``, ``count`` sets the smallest element (the scene's
            area over ``count``; default ``DEFAULT_ELEMENTS``), and ``size`` is refused.
        form_factors: ``Hemicube(resolution)`` (default, ``"hemicube"``: one
            hemicube of ``HEMICUBE_RESOLUTION`` pixels across at each patch's
            centroid) or ``Contour(...)`` (``"contour"``: quadrature of Lambert's
            formula, sampled visibility; reciprocal, as ``CG`` needs, but
            darker by a few % in a room with occluders: docs/radiosity.md).
        samples: with ``form_factors="contour"``, its visibility segments per
            patch pair (``Contour.samples``, default 4).
        solver: ``Direct()`` (default, ``"direct"``), ``Jacobi(...)``,
            ``GaussSeidel(...)``, ``Progressive(...)`` or ``CG(...)``, or a name.
        tol, max_iterations: with a solver name, its options (``_solve.as_solver``).
        interpolate: without the gather, Gouraud-style vertex interpolation (True)
            or one value per patch.
        gather: the per-pixel final gather (default True; module docstring):
            direct light per pixel, and the patches' reflected light gathered at
            each pixel's point with its own form factors and visibility. Costs
            one ray and one form factor per (sample, patch) pair. False shows
            the patches themselves (``interpolate``).
        supersample: ``s x s`` samples per pixel, made pixels by the film's filter.
        rfilter: that filter (default the camera's; ``render.prepare``'s argument).
        dtype: the solve's float dtype (default JAX's default float).
        backend: ray back-end for visibility and the G-buffer (``"auto"``, ``"jax"``, ``"mitsuba"``).
        progress: optional ``callable(done, total)`` for the form factors.
        hierarchical: hierarchical radiosity (``_hierarchy.py``): elements in a
            quadtree per triangle and links between levels, refined where a
            link's error bound exceeds ``eps``; solved by Jacobi over the leaves,
            displayed by the gather (over the hierarchy) or per leaf (``interpolate=False``).
        eps: with ``hierarchical``, the relative error bound per link (default ``DEFAULT_EPS``).

    Returns:
        ``(RadiosityRenderer, RadiosityTimings)``.
    """
    _check_scene(scene)
    gather = flag(gather, "gather", where="radiosity.prepare")
    interpolate = flag(interpolate, "interpolate", where="radiosity.prepare")
    hierarchical = flag(hierarchical, "hierarchical", where="radiosity.prepare")
    if hierarchical:
        return _prepare_hierarchical(scene, count=count, size=size, form_factors=form_factors, samples=samples,
                                     solver=solver, tol=tol, max_iterations=max_iterations, interpolate=interpolate,
                                     gather=gather, supersample=supersample, rfilter=rfilter, dtype=dtype,
                                     backend=backend, progress=progress, eps=eps)
    if eps is not None:
        raise ValueError("radiosity.prepare: eps= is hierarchical radiosity's option; pass hierarchical=True")
    method = as_form_factor_method("hemicube" if form_factors is None else form_factors, samples=samples)
    solver = as_solver("direct" if solver is None else solver, tol=tol, max_iterations=max_iterations)
    if solver.needs_reciprocity and not method.reciprocal:
        raise ValueError(
            f"radiosity.prepare: solver {solver.name!r} needs reciprocal form factors (A_i F_ij = A_j F_ji), which "
            f"form_factors={method.name!r} does not give; use solver='direct', 'jacobi' or 'gauss_seidel', "
            "or form_factors='contour'"
        )
    dtype = shading_dtype(dtype, "radiosity.prepare")
    supersample = positive_int(supersample, "supersample", where="radiosity.prepare")
    rfilter = scene.camera.rfilter if rfilter is None else as_rfilter(rfilter, "radiosity.prepare")
    film = Film.whole(rfilter, supersample, scene.camera.height, scene.camera.width)
    t0 = time.perf_counter()
    patches = make_patches(scene, size=size, count=count, check=_check_matrix_memory)
    t1 = time.perf_counter()
    F, info = form_factor_matrix(patches, method, backend=backend, progress=progress)
    t2 = time.perf_counter()
    geometry = scene_geometry(scene.shapes)
    gbuf = gbuffer(scene.camera, geometry, supersample=supersample, backend=backend, dtype=dtype)
    face = np.asarray(gbuf.face_id)
    patch, bary = locate(patches, None, face, np.asarray(gbuf.barycentric, dtype=np.float64))
    front = np.asarray(gbuf.front)
    patch = np.where(front, patch, -1)
    G, direct = None, None
    if gather:
        Hs, Ws = front.shape
        check_memory(BYTES_PER_GATHER_PAIR * float(Hs * Ws) * patches.count,
                     f"the final gather over {Hs * Ws:,} samples and {patches.count:,} patches",
                     "count or supersample, or pass gather=False")
        G = np.zeros((Hs, Ws, patches.count))
        x = np.asarray(gbuf.position, dtype=np.float64)[front]
        G[front], _ = gather_factors(_gather_points(x, patches.centroids[patch[front]], patches.vertices),
                                     np.asarray(gbuf.geometric_normal, dtype=np.float64)[front], patches, backend=backend)
        if _lights_are_their_shapes(scene, patches):
            direct = prepare_raster(scene, supersample=supersample, rfilter=rfilter, fitted=("kd", "intensity"),
                                    dtype=dtype, backend=backend)
    t3 = time.perf_counter()

    emitter = _emitters(scene, patches.shape)
    V = patches.vertices.shape[0]
    w = np.repeat(patches.areas, 3)
    w_sum = np.bincount(patches.vertex_index.reshape(-1), weights=w, minlength=V)
    vertex_weight = (w / w_sum[patches.vertex_index.reshape(-1)]).reshape(-1, 3)
    f = lambda a: jnp.asarray(a, dtype=dtype)  # noqa: E731
    renderer = RadiosityRenderer(
        gbuffer=gbuf,
        F=f(F),
        areas=f(patches.areas),
        patch_shape=jnp.asarray(patches.shape, dtype=jnp.int32),
        emitter=jnp.asarray(emitter),
        pixel_patch=jnp.asarray(patch, dtype=jnp.int32),
        pixel_bary=f(bary),
        vertex_index=jnp.asarray(patches.vertex_index, dtype=jnp.int32),
        vertex_weight=f(vertex_weight),
        num_vertices=int(V),
        interpolate=interpolate,
        film=film,
        solver=solver,
        gather=None if G is None else f(G),
        direct=direct,
    )
    timings = RadiosityTimings(t1 - t0, float(info.seconds_unoccluded), float(info.seconds_visibility), t3 - t2)
    return renderer, timings


def _prepare_hierarchical(scene, *, count, size, form_factors, samples, solver, tol, max_iterations, interpolate,
                          gather, supersample, rfilter, dtype, backend, progress, eps):
    """``prepare_with_timings(hierarchical=True)``: the hierarchy's leaves are the renderer's patches."""
    where = "radiosity.prepare(hierarchical=True)"
    for name, value in (("size", size), ("form_factors", form_factors), ("samples", samples)):
        if value is not None:
            raise ValueError(f"{where}: {name}= is the uniform patches' option; the hierarchy sets its elements "
                             "by count= (the smallest) and eps= (the error bound per link)")
    if not gather and interpolate:
        raise ValueError(f"{where}: the leaves of a hierarchy do not conform (T-joints), so they cannot be "
                         "interpolated Gouraud-style; use the gather (default) or shading='flat' (interpolate=False)")
    count = DEFAULT_ELEMENTS if count is None else positive_int(count, "count", where=where)
    eps = DEFAULT_EPS if eps is None else _positive_eps(eps, where)
    solver = as_solver("jacobi" if solver is None else solver, tol=tol, max_iterations=max_iterations)
    if not solver.supports_operator:
        raise ValueError(f"{where}: solver {solver.name!r} needs a dense form-factor matrix; the hierarchy's links "
                         "are an operator, solved by 'jacobi'")
    dtype = shading_dtype(dtype, "radiosity.prepare")
    supersample = positive_int(supersample, "supersample", where="radiosity.prepare")
    rfilter = scene.camera.rfilter if rfilter is None else as_rfilter(rfilter, "radiosity.prepare")
    film = Film.whole(rfilter, supersample, scene.camera.height, scene.camera.width)
    kd_shape, _ = shape_values(scene)
    t0 = time.perf_counter()
    h = scene_hierarchy(scene, eps=eps, elements=count, backend=backend, progress=progress)
    leaf_shape = h.roots.shape[h.root[h.leaves]]
    # the leaves' rows gathered at their centroids, refined by the hierarchy's last estimate (pulled up)
    F = regathered_operator(h, kd_shape[leaf_shape], h.element_estimate, eps * h.b_ref, dtype, backend=backend)
    t1 = time.perf_counter()
    geometry = scene_geometry(scene.shapes)
    gbuf = gbuffer(scene.camera, geometry, supersample=supersample, backend=backend, dtype=dtype)
    front = np.asarray(gbuf.front)
    leaf = h.locate(np.asarray(gbuf.face_id), np.asarray(gbuf.barycentric, dtype=np.float64))
    leaf = np.where(front, leaf, -1)
    G, direct = None, None
    if gather:
        Hs, Ws = front.shape
        x = np.asarray(gbuf.position, dtype=np.float64)[front]
        n = np.asarray(gbuf.geometric_normal, dtype=np.float64)[front]
        seen = h.leaves[leaf[front]]
        kd = kd_shape[h.roots.shape[h.root[seen]]]
        x = _gather_points(x, h.corners[seen].mean(axis=1), h.roots.vertices)
        rows, els, vals = gather_links(h, x, n, kd, h.element_estimate, eps * h.b_ref, backend=backend)
        sample = np.flatnonzero(front.reshape(-1))[rows]
        G = SparseGather(jnp.asarray(sample, jnp.int32), jnp.asarray(els, jnp.int32), jnp.asarray(vals, dtype),
                         (Hs, Ws))
        if _lights_are_their_shapes(scene, h.roots):
            direct = prepare_raster(scene, supersample=supersample, rfilter=rfilter, fitted=("kd", "intensity"),
                                    dtype=dtype, backend=backend)
    t2 = time.perf_counter()
    L = h.count
    f = lambda a: jnp.asarray(a, dtype=dtype)  # noqa: E731
    renderer = RadiosityRenderer(
        gbuffer=gbuf,
        F=F,
        areas=f(h.areas[h.leaves]),
        patch_shape=jnp.asarray(leaf_shape, dtype=jnp.int32),
        emitter=jnp.asarray(_emitters(scene, leaf_shape)),
        pixel_patch=jnp.asarray(leaf, dtype=jnp.int32),
        pixel_bary=f(np.zeros(front.shape + (3,))),
        vertex_index=jnp.zeros((L, 3), jnp.int32),
        vertex_weight=f(np.zeros((L, 3))),
        num_vertices=1,
        interpolate=False,
        film=film,
        solver=solver,
        gather=G,
        direct=direct,
    )
    rays = sum(p["ray_seconds"] for p in h.passes)
    return renderer, RadiosityTimings(0.0, t1 - t0 - rays, rays, t2 - t1)


def _positive_eps(eps, where):
    eps = positive_number(eps, "eps", where=where)
    if eps >= 1.0:
        raise ValueError(f"{where}: eps must be below 1 (a share of the mean radiosity), got {eps!r}")
    return eps
