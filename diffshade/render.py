"""``render``: geometry once, shading many times.

``prepare(scene)`` runs the geometry stage (rasterisation to a G-buffer) and
returns a ``Renderer``: a pure, differentiable function of the shading
parameters (``scene.params``) that is jit-compiled once per effect set, shading
algorithm and supersampling factor and cached. ``render(scene)`` is
``prepare(scene)(scene.params)``. A material fit calls ``prepare`` once and the
renderer (and its Jacobian) in a loop.

Neighbours: visibility.py (geometry stage), shading.py (shading stage),
scene.py (``effects``).
"""

from __future__ import annotations

import dataclasses

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .scene import EFFECTS, Scene, ShadingParams, effects as scene_effects
from .shading import SHADING_ALGORITHMS, shade_components
from .visibility import GBuffer, SceneGeometry, gbuffer, scene_geometry

__all__ = ["Renderer", "prepare", "render", "cast_floats", "METHODS"]

METHODS = ("raster", "raytrace", "radiosity")


def cast_floats(tree, dtype):
    """Every floating array leaf of ``tree`` cast to ``dtype`` (integers and bools kept)."""

    dtype = jnp.dtype(dtype)

    def cast(x):
        # leaves already of the right dtype pass untouched: this runs on every renderer call
        if isinstance(x, (jax.Array, np.ndarray)) and x.dtype != dtype and jnp.issubdtype(x.dtype, jnp.floating):
            return jnp.asarray(x, dtype=dtype)
        return x

    return jax.tree_util.tree_map(cast, tree)


def _box_filter(image, s):
    if s == 1:
        return image
    H, W = image.shape[0] // s, image.shape[1] // s
    return image.reshape(H, s, W, s, image.shape[-1]).mean(axis=(1, 3))


class Renderer(eqx.Module):
    """The shading stage of one scene and camera, specialised and compiled.

    Call it with a ``ShadingParams`` (``scene.params``, or a modified copy) to get
    the linear-radiance image ``(H, W, 3)``; ``components`` gives the ambient,
    diffuse and specular images separately.
    """

    gbuffer: GBuffer
    geometry: SceneGeometry
    eye: jnp.ndarray
    shading: str = eqx.field(static=True)
    effects: frozenset = eqx.field(static=True)
    supersample: int = eqx.field(static=True)

    @property
    def dtype(self):
        return self.eye.dtype

    def with_shading(self, shading: str) -> "Renderer":
        """The same geometry stage shaded with another algorithm (no re-rasterisation)."""
        if shading not in SHADING_ALGORITHMS:
            raise ValueError(f"unknown shading algorithm {shading!r}; choose one of {SHADING_ALGORITHMS}")
        return dataclasses.replace(self, shading=shading)

    def components(self, params: ShadingParams):
        """``(ambient, diffuse, specular)`` images; the depth cue's fog colour is in none of them."""
        a, d, s, _ = _shade(self, cast_floats(params, self.dtype))
        return a, d, s

    def __call__(self, params: ShadingParams):
        return _shade_total(self, cast_floats(params, self.dtype))

    def jaxpr(self, params: ShadingParams):
        """The traced shading stage (for inspecting what was compiled in)."""
        return jax.make_jaxpr(lambda p: _shade_total_impl(self, p))(cast_floats(params, self.dtype))


def _shade_impl(renderer: Renderer, params):
    a, d, s, fog = shade_components(
        renderer.gbuffer, renderer.geometry, params, renderer.eye, shading=renderer.shading, effects=renderer.effects
    )
    k = renderer.supersample
    return tuple(_box_filter(x, k) for x in (a, d, s, fog))


def _shade_total_impl(renderer: Renderer, params):
    a, d, s, fog = _shade_impl(renderer, params)
    return a + d + s + fog


_shade = eqx.filter_jit(_shade_impl)
_shade_total = eqx.filter_jit(_shade_total_impl)


def prepare(
    scene: Scene,
    *,
    shading: str = "phong",
    supersample: int = 1,
    effects=None,
    fitted=(),
    dtype=None,
    backend: str = "jax",
) -> Renderer:
    """Run the geometry stage for ``scene`` and return its compiled shading stage.

    Args:
        scene: the scene (its camera and meshes are used here; its materials and
            lights are what the returned renderer is called with).
        shading: ``"flat"``, ``"gouraud"`` or ``"phong"``.
        supersample: ``s`` for an ``s x s`` box-filtered grid of samples per pixel.
        effects: the effect set to compile in; default ``scene.effects`` widened by
            ``fitted``. Passing fewer effects than the scene has drops those terms.
        fitted: names of parameters that will vary (e.g. ``("ks", "n")``), so that
            terms which are zero now but fitted stay compiled in.
        dtype: float dtype of the shading stage (default: JAX's default float).
        backend: geometry back-end (``"jax"``).
    """
    if not isinstance(scene, Scene):
        raise TypeError(f"prepare/render take a diffshade Scene, got {type(scene).__name__}")
    if shading not in SHADING_ALGORITHMS:
        raise ValueError(f"unknown shading algorithm {shading!r}; choose one of {SHADING_ALGORITHMS}")
    if effects is None:
        effects = scene_effects(scene, fitted)
    effects = frozenset(effects)
    unknown = effects - EFFECTS
    if unknown:
        raise ValueError(f"unknown effects {sorted(unknown)}; known: {sorted(EFFECTS)}")
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.result_type(float)
    geometry = scene_geometry(scene.shapes)
    gbuf = gbuffer(scene.camera, geometry, supersample=supersample, backend=backend, dtype=dtype)
    geometry_j = cast_floats(jax.tree_util.tree_map(jnp.asarray, geometry), dtype)
    return Renderer(
        gbuffer=gbuf,
        geometry=geometry_j,
        eye=jnp.asarray(scene.camera.origin, dtype=dtype),
        shading=shading,
        effects=effects,
        supersample=int(supersample),
    )


def render(
    scene: Scene,
    *,
    shading: str = "phong",
    method: str = "raster",
    supersample: int = 1,
    dtype=None,
    backend: str = "jax",
):
    """Render ``scene`` to a linear-radiance image ``(H, W, 3)`` (row 0 at the top).

    ``method="raster"`` is the local illumination models over a rasterised
    G-buffer; ``"raytrace"`` and ``"radiosity"`` are reserved for the ray tracer
    and radiosity solver.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    if method != "raster":
        raise NotImplementedError(f"method={method!r} is not implemented yet; use method='raster'")
    renderer = prepare(scene, shading=shading, supersample=supersample, dtype=dtype, backend=backend)
    return renderer(scene.params)
