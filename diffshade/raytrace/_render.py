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
counts the nodes whose structure those values would change (a hit that leaves
its triangle, a ray that misses its sphere, total internal reflection that
starts or stops): prepare again where it is not zero.

Neighbours: _tree.py, _fold.py, ``diffshade.render`` (``Film``, and
``render(method="raytrace")``, which comes here).
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validate import positive_int, shading_dtype
from .._xla import device_array, enable_compilation_cache
from ..render import Film, cast_floats
from ..scene import AREA_LIGHTS, EFFECTS, Scene, ShadingParams, as_rfilter, effects as scene_effects
from ._fold import changed, fold, node_arrays
from ._tree import DEFAULT_CUTOFF, DEFAULT_DEPTH, RayTree, trace_tree

__all__ = ["RayTracer", "prepare"]


class RayTracer(eqx.Module):
    """The shading stage of one traced ray tree: call it with ``ShadingParams`` for the image ``(H, W, 3)``.

    Attributes:
        levels: the tree's levels as device arrays (``_fold.NodeArrays``).
        origin, directions: the camera rays (level 0).
        film: how the samples become pixels (``render.Film``).
        cut: (samples,) numpy: per sample, the path weight the depth and cutoff left
            out (``_tree.RayTree.cut``); ``cut_bound`` its largest value.
        effects: the effect set compiled in; ``depth``, ``cutoff``: the tree's.
        shape_count: the number of shapes (one material each) it was traced for.
    """

    levels: tuple
    origin: jnp.ndarray
    directions: jnp.ndarray
    film: Film
    cut: np.ndarray
    eps: float = eqx.field(static=True)
    transparent: tuple = eqx.field(static=True)
    emitters: tuple = eqx.field(static=True)
    effects: frozenset = eqx.field(static=True)
    depth: int = eqx.field(static=True)
    cutoff: float = eqx.field(static=True)
    shape_count: int = eqx.field(static=True)

    @property
    def dtype(self):
        return self.directions.dtype

    @property
    def cut_bound(self) -> float:
        """The largest share of a sample's radiance (relative to the brightest ray) the depth and cutoff left out."""
        return float(self.cut.max(initial=0.0))

    def __call__(self, params: ShadingParams):
        return _trace(self, self._checked(params))

    def changed(self, params: ShadingParams) -> int:
        """How many nodes' recorded structure ``params`` would change (module docstring); 0: this tree holds."""
        return int(_changed(self, self._checked(params)))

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
    radiance = fold(tracer.levels, params, effects=tracer.effects, origin=tracer.origin, directions=tracer.directions,
                    eps=tracer.eps, transparent=tracer.transparent, emitters=tracer.emitters)
    return tracer.film(radiance.reshape(*tracer.film.layout, 3))


def _changed_impl(tracer: RayTracer, params):
    params = cast_floats(params, tracer.dtype)
    return changed(tracer.levels, params, origin=tracer.origin, directions=tracer.directions, eps=tracer.eps)


_trace = eqx.filter_jit(_trace_impl)
_changed = eqx.filter_jit(_changed_impl)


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
) -> RayTracer:
    """Trace ``scene``'s ray tree and return its compiled fold (module docstring).

    Args:
        depth: the tree's deepest level (0: camera rays only; default ``DEFAULT_DEPTH``).
        cutoff: a branch whose path weight is below this is not traced (reported in ``cut``).
        supersample, rfilter, dtype, backend, pixels: as the raster's ``render.prepare``
            (``backend`` picks the ray queries' back-end for every ray).
        transparent_shadows: ``"opaque"`` (as Mitsuba) or ``"attenuate"`` (Whitted's k_t).
        effects, fitted: as the raster's (``effects`` default ``scene.effects`` widened by ``fitted``).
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
    shadows = "shadows" in effects and bool(scene.lights)
    tree: RayTree = trace_tree(scene, depth=depth, cutoff=cutoff, supersample=supersample, samples=index,
                               shadows=shadows, transparent_shadows=transparent_shadows, backend=backend)
    if tree.cut.max(initial=0.0) > 0.01:
        warnings.warn(
            f"raytrace: the depth {depth} and cutoff {cutoff:g} leave out up to {tree.cut.max():.3g} of a sample's "
            "radiance (the path weight of the rays not traced, relative to the brightest ray); raise depth= for more",
            stacklevel=3,
        )
    emitters = ()
    if "area" in effects:
        names = [s.name for s in scene.shapes]
        emitters = tuple((k, names.index(light.shape)) for k, light in enumerate(scene.lights)
                         if isinstance(light, AREA_LIGHTS) and light.shape)
    return RayTracer(
        levels=node_arrays(tree, scene.materials, dtype),
        origin=device_array(tree.origin, dtype),
        directions=device_array(tree.directions, dtype),
        film=film,
        cut=tree.cut,
        eps=float(tree.prims.eps),
        transparent=tuple(int(t) for t in tree.transparent),
        emitters=emitters,
        effects=effects,
        depth=int(depth),
        cutoff=float(cutoff),
        shape_count=len(scene.shapes),
    )
