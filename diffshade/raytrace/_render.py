"""``prepare``: the ray tree traced once, and its compiled fold (a function of the shading parameters).

``prepare(scene, depth=D)`` traces the tree of every film sample
(``_tree.trace_tree``) and returns a ``RayTracer``, which, called with
``scene.params`` (or a modified copy), folds it (``_fold.fold``) and passes the
samples through the film (``render.Film``: the camera's reconstruction filter
over ``supersample x supersample`` samples per pixel), as the raster's
``Renderer`` does. The fold is jit-compiled once per tree shape and effect set.

The structure of the tree (which primitive each node hits, which nodes are
totally reflected, which lights each node sees) was traced with the
parameters given to ``prepare``; a call with other values recomputes every hit
point, direction and weight on that structure. ``RayTracer.changed(params)``
traces the tree again with those values (on the host, the geometry stage's
cost) and counts the samples whose tree differs (``_tree.changed_samples``: a
ray that hits another primitive or nothing, total internal reflection that
starts or stops, a branch the cutoff now keeps, a shadow ray blocked or
cleared): prepare again where it is not zero. A ray-traced ``fit`` does so.

Neighbours: _tree.py, _fold.py, ``diffshade.render`` (``Film``, and
``render(method="raytrace")``, which comes here).
"""

from __future__ import annotations

import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validate import positive_int, shading_dtype
from .._xla import device_array, enable_compilation_cache
from ..render import Film, cast_floats
from ..scene import AREA_LIGHTS, EFFECTS, Scene, ShadingParams, as_rfilter, effects as scene_effects
from ..visibility import checked_pixel_indices
from ._bundles import (
    DEFAULT_BUNDLES,
    PAIR_MARGIN,
    kernel_widths,
    bundle_arrays,
    deposit_keys,
    moved,
    node_keys,
    node_normals,
    pairs,
    receives,
    trace_bundles,
)
from ._fold import descend, fold, local_arrays, node_arrays
from ._tree import DEFAULT_CUTOFF, DEFAULT_DEPTH, REFLECTED, RayTree, changed_samples, check_options, trace_tree

__all__ = ["RayTracer", "prepare", "CUT_WARNING"]

#: ``prepare`` warns when the path weight the depth and cutoff leave out, RMS over the samples, is above this. It
#: is an indicator of the relative RMSE the cut leaves, not a bound (that would need the radiance the rays not
#: traced carry): benchmarks/raytrace.py sets the two side by side, docs/benchmarks.md §10. The largest value is no guide (a ray trapped in a glass block by total internal
#: reflection keeps a weight near 1 however deep the tree, while it sees only the block's dark inside).
CUT_WARNING = 0.01


class RayTracer(eqx.Module):
    """The shading stage of one traced ray tree: call it with ``ShadingParams`` for the image ``(H, W, 3)``.

    Attributes:
        levels: the tree's levels as device arrays (``_fold.NodeArrays``, padded to a bucket).
        local: every node's local-model inputs, the levels end to end (``_fold.LocalArrays``).
        origin, directions: the camera rays (level 0; padded as ``levels``).
        film: how the samples become pixels (``render.Film``).
        effects: the effect set compiled in; ``depth``, ``cutoff``: the tree's.
        shape_count: the number of shapes (one material each) it was traced for.
        bundles: None, or the ray bundles from the lights and their kernel (``_bundles.Bundles``).
        host: the scene, the options and the traced tree (``_Host``): what tracing
            again (``at_pixels``, ``changed``) needs, kept out of the compiled function.
    """

    levels: tuple
    local: object
    origin: jnp.ndarray
    directions: jnp.ndarray
    film: Film
    eps: float = eqx.field(static=True)
    transparent: tuple = eqx.field(static=True)
    emitters: tuple = eqx.field(static=True)
    effects: frozenset = eqx.field(static=True)
    depth: int = eqx.field(static=True)
    cutoff: float = eqx.field(static=True)
    shape_count: int = eqx.field(static=True)
    host: object = eqx.field(static=True, default=None)
    bundles: object = None

    @property
    def bundle_width(self) -> float | None:
        """The ray bundles' kernel width ``h`` in scene units (``bundle_width=``, or the largest light's median of the
        deposits' own); None without bundles."""
        return None if self.bundles is None else float(np.nanmax(self.bundles.light_widths))

    @property
    def bundle_widths(self) -> tuple | None:
        """Each light's median kernel width (``bundle_width=``, or of its deposits' own); None without bundles."""
        return None if self.bundles is None else self.bundles.light_widths

    @property
    def dtype(self):
        return self.directions.dtype

    @property
    def cut_rms(self) -> float:
        """The path weight the depth and cutoff left out, RMS over the samples (what ``prepare`` warns of)."""
        cut = self.host.tree.cut
        return float(np.sqrt(np.mean(cut**2))) if cut.size else 0.0

    @property
    def cut_bound(self) -> float:
        """The largest path weight of a sample that the depth and cutoff left out (``_tree.RayTree.cut``).

        The share of its radiance, relative to the brightest ray, that may be missing.
        """
        return float(self.host.tree.cut.max(initial=0.0))

    @property
    def pixels(self) -> int | None:
        """None for the whole image; else the number of pixels a tracer from ``at_pixels`` shades."""
        return self.film.pixels

    @property
    def covered(self) -> np.ndarray:
        """Which of the film's samples (its layout) see a surface: bool numpy, what a fit's default mask reads."""
        return np.asarray(self.levels.hit[0, : int(np.prod(self.film.layout))]).reshape(self.film.layout)

    def at_pixels(self, idx) -> "RayTracer":
        """The tree of the pixels ``idx`` alone (flat indices into this tracer's image, or its ``pixels``): traced again there."""
        return self.host.at_pixels(np.asarray(idx))

    def __call__(self, params: ShadingParams):
        return _trace(self, self._checked(params))

    def paths(self, params: ShadingParams) -> list:
        """The tree's rays with ``params``, per level: ``{"origin", "hit", "point", "parent", "reflected"}`` (numpy).

        ``origin`` and ``point`` (N, 3): where each ray starts and the point it
        hits (meaningless where ``hit`` is False), ``parent`` the index of its
        ray in the level above, ``reflected`` whether it is the reflected (not
        the transmitted) child. For drawing a pixel's ray tree (``prepare(...,
        pixels=[i])``); the fold itself never leaves the device.
        """
        nodes = _descend(self, self._checked(params))
        out = []
        for k, level in enumerate(self.host.tree.levels):
            n = level.parent.shape[0]
            out.append({"origin": np.asarray(nodes.o[k, :n]), "hit": level.hit, "point": np.asarray(nodes.p[k, :n]),
                        "parent": level.parent, "reflected": level.branch == REFLECTED})
        return out

    def changed(self, params: ShadingParams) -> int:
        """How many samples' trees differ when traced again with ``params`` (module docstring); 0: this tree holds."""
        return int(np.sum(self.changed_samples(params)))

    def changed_samples(self, params: ShadingParams) -> np.ndarray:
        """``(samples,)`` bool: the film samples whose tree differs when traced again with ``params``."""
        return self.host.changed(self._checked(params))

    def changed_pixels(self, params: ShadingParams) -> np.ndarray:
        """Which pixels read a sample whose tree ``params`` change: bool, the image's ``(H, W)`` or ``(pixels,)``."""
        flags = jnp.asarray(self.changed_samples(params), self.dtype)  # (samples,), unpadded
        return np.asarray(self.film(flags.reshape(*self.film.layout, 1)))[..., 0] > 0  # the film's weights are >= 0

    def _checked(self, params) -> ShadingParams:
        if isinstance(params, Scene):
            params = params.params
        if not isinstance(params, ShadingParams):
            raise TypeError(f"a RayTracer takes ShadingParams (scene.params), got {type(params).__name__}")
        if len(params.materials) != self.shape_count:
            raise ValueError(f"this RayTracer was traced for {self.shape_count} shapes, got {len(params.materials)} materials")
        return params


def _trace_impl(tracer: RayTracer, params):
    params = cast_floats(params, tracer.dtype)
    radiance = fold(tracer.levels, tracer.local, params, effects=tracer.effects, origin=tracer.origin, directions=tracer.directions,
                    eps=tracer.eps, transparent=tracer.transparent, emitters=tracer.emitters, bundles=tracer.bundles)
    samples = int(np.prod(tracer.film.layout))
    return tracer.film(radiance[:samples].reshape(*tracer.film.layout, 3))


def _descend_impl(tracer: RayTracer, params):
    params = cast_floats(params, tracer.dtype)
    return descend(tracer.levels, params, origin=tracer.origin, directions=tracer.directions, eps=tracer.eps)


_trace = eqx.filter_jit(_trace_impl)
_descend = eqx.filter_jit(_descend_impl)


def _pad_rays(directions, n):
    """``(n, 3)``: the camera rays' unit directions, padded with ``+z`` (rays that hit nothing, by the tree's padding)."""
    pad = np.zeros((n - directions.shape[0], 3))
    pad[:, 2] = 1.0
    return np.concatenate([directions, pad])


class _Host:
    """What a ``RayTracer`` traces again with, on the host: the scene, ``prepare``'s options, the tree, the pixels.

    A static field of the tracer that the compiled fold never reads: all hosts
    compare equal, so that a tree traced again (a fit's) with the same padded
    sizes reuses the compiled fold instead of compiling it anew.
    """

    def __eq__(self, other):
        return isinstance(other, _Host)

    def __hash__(self):
        return 0

    def __init__(self, scene, options, tree, pixels, trace_options):
        self.scene, self.options, self.tree, self.pixels, self.trace_options = scene, options, tree, pixels, trace_options
        self.bundles = None  # ``_BundleState`` of the bundles traced, where there are some

    def at_pixels(self, idx):
        whole = idx if self.pixels is None else self.pixels[checked_pixel_indices(idx, 1, self.pixels.size)]
        return prepare(self.scene, **self.options, pixels=whole)

    def changed(self, params) -> np.ndarray:
        o = self.options
        scene = self.scene.with_params(params)
        again = trace_tree(scene, depth=o["depth"], cutoff=o["cutoff"], supersample=o["supersample"],
                           transparent_shadows=o["transparent_shadows"], backend=o["backend"], **self.trace_options)
        out = changed_samples(self.tree, again)
        if self.bundles is not None:
            out |= self.bundles.changed(scene, again, o)
        return out


class _BundleState:
    """What ``changed`` needs of the bundles traced: the trace, the kernel width, the pairs and their receivers."""

    def __init__(self, trace, width, h, receiver, source, receivers):
        self.trace, self.width, self.h, self.receiver, self.source, self.receivers = trace, width, h, receiver, source, receivers

    def changed(self, scene, tree, o) -> np.ndarray:
        """``(N0,)`` bool: the camera samples whose light from the bundles the traced pairs no longer model.

        Those that paired with a deposit of an emitted ray whose path changed,
        and those whose receiver is now within ``h`` of a deposit that is new, or
        that it (or the deposit) moved more than half the pairs' slack
        ``(PAIR_MARGIN - 1) h`` towards (``h`` the deposit's width; a receiver's, the smallest): a pair the trace could
        not have found.
        """
        out = np.zeros(tree.directions.shape[0], bool)
        new = trace_bundles(scene, tree.prims, rays=o["bundles"], depth=o["depth"], cutoff=o["cutoff"], backend=o["backend"])
        old = self.trace
        rays = (changed_samples(old.tree, new.tree) if old.tree.levels and new.tree.levels
                else np.full(old.emission.light.size, bool(old.tree.levels) != bool(new.tree.levels)))
        out[self.receivers.sample[self.receiver[rays[old.ray[self.source]]]]] = True
        now = _receivers(scene, tree)
        slack = 0.5 * (PAIR_MARGIN - 1.0)
        h_new = kernel_widths(new, self.width)
        dep_moved = moved(deposit_keys(old), old.points, deposit_keys(new), new.points) > slack * h_new
        recv_moved = moved(self.receivers.keys, self.receivers.points, now.keys, now.points) > slack * float(np.min(self.h))
        r, q = pairs(now.points, now.normals, now.shapes, new, h_new, margin=1.0)
        out[now.sample[r[dep_moved[q] | rays[new.ray[q]] | recv_moved[r]]]] = True
        return out


def prepare(
    scene: Scene,
    *,
    depth: int = DEFAULT_DEPTH,
    cutoff: float = DEFAULT_CUTOFF,
    supersample: int = 1,
    rfilter=None,
    dtype=None,
    backend: str = "auto",
    transparent_shadows: str = "opaque",
    effects=None,
    fitted=(),
    pixels=None,
    bundles: int = 0,
    bundle_width=None,
) -> RayTracer:
    """Trace ``scene``'s ray tree and return its compiled fold (module docstring).

    Args:
        depth: the tree's deepest level (0: camera rays only; default ``DEFAULT_DEPTH``).
        cutoff: a branch whose path weight is below this is not traced (reported in ``cut_bound``).
        supersample, rfilter, dtype, backend, pixels: as the raster's ``render.prepare``
            (``backend`` picks the ray queries' back-end for every ray).
        transparent_shadows: ``"opaque"`` (as Mitsuba) or ``"attenuate"`` (Whitted's k_t).
        effects, fitted: as the raster's (``effects`` default ``scene.effects`` widened by ``fitted``).
        bundles: rays per light of the ray bundles from the lights (``_bundles``: the light a
            diffuse surface gets off mirrors and through glass); ``True``: ``DEFAULT_BUNDLES``;
            0 (the default): none, Whitted's tree alone (what Mitsuba's path tracer shows of a point light).
        bundle_width: the bundles' kernel width ``h`` in scene units; None picks it from the rays' density.
    """
    enable_compilation_cache()
    if not isinstance(scene, Scene):
        raise TypeError(f"raytrace.prepare takes a diffshade Scene, got {type(scene).__name__}")
    if scene.depth_cue is not None:
        raise NotImplementedError("raytrace: a depth cue is not simulated by the ray tracer; remove it or use method='raster'")
    effects = frozenset(scene_effects(scene, fitted) if effects is None else effects)
    unknown = effects - EFFECTS
    if unknown:
        raise ValueError(f"unknown effects {sorted(unknown)}; known: {sorted(EFFECTS)}")
    dtype = shading_dtype(dtype, "raytrace.prepare")
    supersample = positive_int(supersample, "supersample", where="raytrace.prepare")
    rfilter = scene.camera.rfilter if rfilter is None else as_rfilter(rfilter, "raytrace.prepare")
    film = Film.whole(rfilter, supersample, scene.camera.height, scene.camera.width)
    index = None
    if pixels is not None:
        index, film = film.at_pixels(pixels, dtype)
    check_options(depth, cutoff, transparent_shadows, backend, bundles, bundle_width)
    bundles = DEFAULT_BUNDLES if bundles is True else int(bundles)
    shadows = "shadows" in effects and bool(scene.lights)
    tree: RayTree = trace_tree(scene, depth=depth, cutoff=cutoff, supersample=supersample, samples=index,
                               shadows=shadows, transparent_shadows=transparent_shadows, backend=backend)
    rms = float(np.sqrt(np.mean(tree.cut**2))) if tree.cut.size else 0.0
    if rms > CUT_WARNING:
        warnings.warn(
            f"raytrace: the depth {depth} and cutoff {cutoff:g} leave out {rms:.3g} of a sample's path weight, RMS over "
            f"the samples (up to {tree.cut.max():.3g}): the share of its radiance, relative to the brightest ray, that "
            "the rays not traced may carry; raise depth= for more",
            stacklevel=3,
        )
    emitters = ()
    if "area" in effects:
        names = [s.name for s in scene.shapes]
        emitters = tuple((k, names.index(light.shape)) for k, light in enumerate(scene.lights)
                         if isinstance(light, AREA_LIGHTS) and light.shape)
    host = _Host(scene, dict(depth=depth, cutoff=cutoff, supersample=supersample, rfilter=rfilter, dtype=dtype,
                             backend=backend, transparent_shadows=transparent_shadows, effects=effects,
                             bundles=bundles, bundle_width=bundle_width),
                 tree, None if pixels is None else np.asarray(film.ids[0] if film.ids is not None else pixels).reshape(-1),
                 dict(shadows=shadows, samples=index))
    levels = node_arrays(tree, dtype)
    return RayTracer(
        levels=levels,
        local=local_arrays(tree, dtype),
        origin=device_array(tree.origin, dtype),
        directions=device_array(_pad_rays(tree.directions, levels.width), dtype),
        film=film,
        eps=float(tree.prims.eps),
        transparent=tuple(int(t) for t in tree.transparent),
        emitters=emitters,
        effects=effects,
        depth=int(depth),
        cutoff=float(cutoff),
        shape_count=len(scene.shapes),
        host=host,
        bundles=_bundles(scene, tree, bundles, bundle_width, depth, cutoff, backend, dtype, host) if bundles else None,
    )


class _Receivers(NamedTuple):
    """The camera tree's lit nodes on shapes the bundles light (numpy): ``index`` into its ``LocalArrays``,
    ``points``, ``normals``, ``shapes``, ``sample`` (the film sample of each), ``keys`` (``_bundles.node_keys``)."""

    index: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    shapes: np.ndarray
    sample: np.ndarray
    keys: np.ndarray


def _receivers(scene: Scene, tree: RayTree) -> _Receivers:
    """The camera tree's ``_Receivers``."""
    diffuse = receives(scene.materials)
    masks = [lv.hit & lv.front & diffuse[lv.shape] for lv in tree.levels]
    offsets = np.cumsum([0] + [lv.parent.shape[0] for lv in tree.levels])
    cat = lambda xs: np.concatenate(list(xs))  # noqa: E731
    return _Receivers(
        index=cat(o + np.flatnonzero(m) for o, m in zip(offsets, masks)),
        points=cat(p[m] for p, m in zip(tree.points, masks)),
        normals=cat(node_normals(tree.prims, lv, p)[m] for lv, p, m in zip(tree.levels, tree.points, masks)),
        shapes=cat(lv.shape[m] for lv, m in zip(tree.levels, masks)),
        sample=cat(lv.sample[m] for lv, m in zip(tree.levels, masks)),
        keys=node_keys(tree.levels, masks),
    )


def _bundles(scene, tree, rays, width, depth, cutoff, backend, dtype, host):
    """The ray bundles (``_bundles``) traced from the lights and paired with the camera tree's receivers; None if they bring nothing."""
    odd = [k for k, light in enumerate(scene.lights) if getattr(light, "attenuation", None) is not None
           and any(float(np.asarray(getattr(light.attenuation, f))) != v for f, v in (("c", 0.0), ("l", 0.0), ("q", 1.0)))]
    if odd:
        warnings.warn(f"raytrace: the ray bundles spread the light of lights {odd} by the inverse-square law; their "
                      "Attenuation (not the default) is not applied to the light they carry", stacklevel=4)
    trace = trace_bundles(scene, tree.prims, rays=rays, depth=depth, cutoff=cutoff, backend=backend)
    if not trace.deposit.size:
        warnings.warn("raytrace: the ray bundles reach no diffuse surface off a mirror or through glass "
                      "(no shape reflects or transmits, or none lights a kd > 0 surface): they add nothing", stacklevel=4)
        return None
    h = kernel_widths(trace, width)
    receivers = _receivers(scene, tree)
    r, q = pairs(receivers.points, receivers.normals, receivers.shapes, trace, h)
    host.bundles = _BundleState(trace, width, h, r, q, receivers)
    return bundle_arrays(trace, receivers.index[r], q, h, len(scene.lights), dtype)
