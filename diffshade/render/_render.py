"""``render``: geometry once, shading many times.

``prepare(scene)`` runs the geometry stage (rasterisation to a G-buffer and,
when the scene calls for ``"shadows"``, shadow rays from every shading point to
every light or light sample) and returns a ``Renderer``: a pure, differentiable
function of the shading parameters (``scene.params``) that is jit-compiled once
per effect set, shading algorithm and supersampling factor and cached.
``render(scene, supersample=s)`` is ``prepare(scene, supersample=s)(scene.params)``;
the default ``render(scene)`` also renders the image's edge pixels again at
4 x 4 samples (``_accuracy.py``), the cheap way to what Mitsuba's film gives.
A material fit calls ``prepare`` once (one sample per pixel unless told) and
the renderer (and its Jacobian) in a loop.

Shadow visibility is a geometry-stage result: it is computed for the light
positions (and area-light corners) of the scene given to ``prepare`` and
stays fixed; the lights' intensities remain differentiable. The Renderer keeps
those lights (``shadow_lights``) so that ``with_shading`` can trace the shadow
rays again from the new algorithm's points (pixels, vertices or faces).

Neighbours: ``diffshade.visibility`` (geometry stage: the G-buffer and shadow
rays, through its one ray-query interface), ``diffshade.shading`` (shading
stage: reads V and everything else from the G-buffer), ``diffshade.scene``
(``effects``).
"""

from __future__ import annotations

import dataclasses
import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._validate import flag, positive_int, shading_dtype
from .._xla import device_array, enable_compilation_cache
from ..scene import AREA_LIGHTS, ReconstructionFilter, as_rfilter
from ..scene import EFFECTS, SECONDARY_EFFECTS, TERM_COEFFICIENTS, Scene, ShadingParams, effects as scene_effects, shading_terms
from ..shading import SHADING_ALGORITHMS, shade_components, shading_points
from ..visibility import GEOMETRY_BACKENDS, GBuffer, SceneGeometry, gbuffer, scene_geometry, shadow_visibility
from ._film import Film, box_filter

__all__ = [
    "Renderer",
    "prepare",
    "render",
    "cast_floats",
    "METHODS",
    "RADIOSITY_SHADINGS",
    "radiosity_display",
    "box_filter",
]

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


class Renderer(eqx.Module):
    """The shading stage of one scene and camera, specialised and compiled.

    Call it with a ``ShadingParams`` (``scene.params``, or a modified copy) to get
    the linear-radiance image ``(H, W, 3)``; ``components`` gives the ambient,
    diffuse and specular images separately (the image is their sum plus the
    depth cue's fog and the emission of visible area lights, ``emission``).

    Attributes:
        eye: the camera's origin, in the shading dtype (which ``dtype`` reports).
            The shading stage does not read it: V comes from the G-buffer
            (``GBuffer.view_dir``, ``GBuffer.eye``).
        visibility: None without ``"shadows"``; else one array per light at the
            points of this shading algorithm (``shading.shading_points``):
            (N,) for a delta light, (N, S) for an area light; 1 = lit.
        shadow_lights: the lights the visibility was traced to (None without
            ``"shadows"``); their positions are fixed, read by ``with_shading``.
        emitters: static ``(light index, shape index)`` of area lights with a
            visible shape.
        film: how the shaded samples become pixels (``render.Film``: the
            camera's reconstruction filter over ``supersample x supersample``
            samples per pixel). ``supersample`` and ``pixels`` are its.
        pixels: None for the whole image; else the number of pixels a renderer
            from ``at_pixels`` shades (its images are then ``(pixels, 3)``).
        shape_count, light_kinds: what it was prepared for: the number of
            shapes (one material each) and the class of each light.

    Every call checks its ``params`` against what the renderer was prepared
    for, outside the compiled function (``_checked``): a ``ShadingParams`` (a
    ``Scene`` is taken as its ``params``) with one material per shape and the
    same kinds of light, and, where shadows were traced, every light where its
    shadow rays went (``AbstractLight.shadow_fields``: a moved light's shadows
    would be the old ones), and no term the renderer was compiled without
    (``ks > 0`` on a renderer prepared where every ``ks`` was 0 and not
    ``fitted``, an ambient light added, ...: its term would be silently left
    out; a renderer given ``effects=`` explicitly is taken at its word). A
    mismatch is a ``ValueError`` saying what changed; prepare again for the new
    scene, or, for lights that moved, ``update(params)``, which traces their
    shadow rays again and keeps the rest of the geometry stage. Values inside a
    traced function (a fit's) are not compared: only their structure is known there.
    """

    gbuffer: GBuffer
    geometry: SceneGeometry
    eye: jnp.ndarray
    visibility: tuple | None
    shadow_lights: tuple | None
    film: Film
    shading: str = eqx.field(static=True)
    effects: frozenset = eqx.field(static=True)
    emitters: tuple = eqx.field(static=True, default=())
    shadow_backend: str = eqx.field(static=True, default="auto")
    shape_count: int | None = eqx.field(static=True, default=None)
    light_kinds: tuple | None = eqx.field(static=True, default=None)
    effects_given: bool = eqx.field(static=True, default=False)

    @property
    def dtype(self):
        return self.eye.dtype

    @property
    def supersample(self) -> int:
        return self.film.supersample

    @property
    def pixels(self) -> int | None:
        return self.film.pixels

    @property
    def covered(self) -> np.ndarray:
        """Which samples of the film's layout see a surface (``gbuffer.hit``): what a fit's default mask reads."""
        return np.asarray(self.gbuffer.hit)

    def at_pixels(self, idx) -> "Renderer":
        """The same shading stage run on the pixels ``idx`` alone: its images are ``(len(idx), 3)``.

        ``idx`` are flat indices into the ``(H, W)`` image (``np.flatnonzero(mask)``),
        in the order the result takes. The G-buffer keeps only the samples
        those pixels read (their own under the pixel box, their neighbours' too
        under a wider filter: ``Film.at_pixels``), and per-sample shadow
        visibility (Phong shading) with them; flat and Gouraud shading still
        evaluate every face or vertex. A fit shades only its masked pixels so.
        On a renderer from ``at_pixels``, ``idx`` index its ``pixels``.
        """
        index, film = self.film.at_pixels(idx, self.dtype)
        visibility = self.visibility
        if visibility is not None and self.shading == "phong":  # one entry per sample: keep the chosen ones
            visibility = tuple(device_array(np.asarray(v)[index.reshape(-1)]) for v in visibility)
        return dataclasses.replace(self, gbuffer=self.gbuffer.at_samples(index), visibility=visibility, film=film)

    def with_shading(self, shading: str) -> "Renderer":
        """The same geometry stage shaded with another algorithm (no re-rasterisation).

        With shadows, the shadow rays are traced again from the new algorithm's
        points (vertices for Gouraud, face centroids for flat, pixels for Phong)
        to the lights the renderer was prepared with.
        """
        if shading not in SHADING_ALGORITHMS:
            raise ValueError(f"unknown shading algorithm {shading!r}; choose one of {SHADING_ALGORITHMS}")
        visibility = self.visibility
        if self.shadow_lights is not None and shading != self.shading:
            visibility = _trace_shadows(shading, self.gbuffer, self.geometry, self.shadow_lights, self.shadow_backend, self.dtype)
        return dataclasses.replace(self, shading=shading, visibility=visibility)

    def update(self, params: ShadingParams) -> "Renderer":
        """This renderer for ``params`` whose lights moved: their shadow rays traced again, the rest kept.

        The G-buffer, the film and the compiled shading stage stay; only the
        shadow visibility (``visibility``) is traced again, at this renderer's
        points, to the lights of ``params``, for those whose ``shadow_fields``
        changed (all of them, as one trace). The result renders ``params`` as a
        fresh ``prepare`` of the changed scene does. What needs more than the
        shadow rays is still refused: another kind or number of lights, another
        scene's materials, a term compiled out, or an area light whose own
        surface is in the image (its shape is part of the geometry stage).
        Without shadows nothing depends on the lights' positions: ``self``.
        """
        params = _checked_structure(self, params)
        moved = _moved_lights(self, params)
        if not moved:
            return self
        for k, name in moved:
            if any(k == light for light, _ in self.emitters):
                raise ValueError(
                    f"light {k}'s {name} changed, but its emitting surface is part of the image's geometry: prepare again"
                )
        visibility = _trace_shadows(self.shading, self.gbuffer, self.geometry, params.lights, self.shadow_backend, self.dtype)
        return dataclasses.replace(self, visibility=visibility, shadow_lights=tuple(params.lights))

    def components(self, params: ShadingParams):
        """``(ambient, diffuse, specular)`` images; the fog colour and emission are in none of them."""
        a, d, s, _, _ = _shade(self, _checked(self, params))
        return a, d, s

    def emission(self, params: ShadingParams):
        """The emitted radiance of visible area-light surfaces ``(H, W, 3)``."""
        return _shade(self, _checked(self, params))[4]

    def __call__(self, params: ShadingParams):
        return _shade_total(self, _checked(self, params))

    def jaxpr(self, params: ShadingParams):
        """The traced shading stage (for inspecting what was compiled in)."""
        return jax.make_jaxpr(lambda p: _shade_total_impl(self, p))(_checked(self, params))


def _checked(renderer: Renderer, params) -> ShadingParams:
    """``params``, once they are what ``renderer`` was prepared for (``Renderer``'s docstring); a Scene gives its params.

    A function, not a method: an equinox module wraps a method on each attribute
    access, which cost 60 us a call, more than the checks themselves (4 us).
    """
    params = _checked_structure(renderer, params)
    moved = _moved_lights(renderer, params)
    if moved:
        k, name = moved[0]
        a, b = getattr(params.lights[k], name), getattr(renderer.shadow_lights[k], name)
        raise ValueError(
            f"light {k}'s {name} is {np.asarray(a).tolist()}, but its shadows were traced at prepare for "
            f"{np.asarray(b).tolist()}: renderer.update(params) traces them again (or prepare again)"
        )
    return params


def _checked_structure(renderer: Renderer, params) -> ShadingParams:
    """``_checked`` but for the lights' positions: the params' type, shape count, light kinds and compiled terms."""
    if isinstance(params, Scene):
        params = params.params
    if not isinstance(params, ShadingParams):
        raise TypeError(f"a Renderer takes a ShadingParams (scene.params), got {type(params).__name__}")
    if renderer.shape_count is not None and len(params.materials) != renderer.shape_count:
        raise ValueError(
            f"this renderer was prepared for {renderer.shape_count} shapes, got params with {len(params.materials)} "
            "materials (another scene's?): prepare the scene they belong to"
        )
    kinds = tuple(type(light).__name__ for light in params.lights)
    if renderer.light_kinds is not None and kinds != renderer.light_kinds:
        raise ValueError(
            f"this renderer was prepared for lights {list(renderer.light_kinds)}, got {list(kinds)}: "
            "prepare again for the new lights"
        )
    for k, (new, old) in enumerate(zip(params.lights, renderer.shadow_lights or ())):
        if new.num_samples != old.num_samples:
            raise ValueError(
                f"light {k} has {new.num_samples} samples, but its shadows were traced at prepare for {old.num_samples}: "
                "an area light's samples are a geometry-stage setting, so prepare again for the new count"
            )
    missing = [] if renderer.effects_given else _missing_terms(renderer.effects, params)
    if missing:
        raise ValueError(
            f"these params call for {', '.join(missing)}, which this renderer was compiled without (they were "
            "zero at prepare): prepare again, or name what will change in prepare(..., fitted=(...))"
        )
    return params


def _moved_lights(renderer: Renderer, params: ShadingParams) -> list:
    """``[(light index, field)]``: the shadow fields of ``params``' lights that differ from where the shadows were traced."""
    moved = []
    for k, (new, old) in enumerate(zip(params.lights, renderer.shadow_lights or ())):
        for name in () if new is old else type(old).shadow_fields:
            a, b = getattr(new, name), getattr(old, name)
            if a is b or isinstance(a, jax.core.Tracer):
                continue
            if not np.array_equal(np.asarray(a), np.asarray(b)):
                moved.append((k, name))
    return moved


def _missing_terms(effects, params: ShadingParams) -> list:
    """The terms ``params`` call for (named with their coefficient) that ``effects`` leaves out."""
    called = shading_terms(params, traced_nonzero=False, known=effects)
    return [t if TERM_COEFFICIENTS[t] is None else f"{t} ({TERM_COEFFICIENTS[t]})" for t in sorted(called - effects)]


def _trace_shadows(shading, gbuf, geometry, lights, backend, dtype):
    """Shadow visibility at ``shading``'s points, as arrays of the renderer's dtype (geometry stage)."""
    at = shading_points(shading, gbuf, geometry)
    f64 = lambda a: np.asarray(a, dtype=np.float64)  # noqa: E731
    vis = shadow_visibility(
        f64(at.points),
        f64(at.offset_normals),
        lights,
        geometry,
        backend=backend,
        shading_normals=f64(at.normals),
        mask=np.asarray(at.mask),
    )
    return tuple(device_array(v, dtype) for v in vis)


def _sample_terms(renderer: Renderer, params):
    """The five terms (ambient, diffuse, specular, fog, emission) at the renderer's samples, before the film."""
    # cast under the trace, where it costs nothing per call (eagerly, walking the params' tree took 70 us)
    params = cast_floats(params, renderer.dtype)
    return shade_components(
        renderer.gbuffer,
        renderer.geometry,
        params,
        shading=renderer.shading,
        effects=renderer.effects,
        visibility=renderer.visibility,
        emitters=renderer.emitters,
    )


def _shade_impl(renderer: Renderer, params):
    return tuple(renderer.film(x) for x in _sample_terms(renderer, params))


def _shade_total_impl(renderer: Renderer, params):
    # the film is linear: filter the sum once, not each term (a wide filter's gather is most of a fit's call)
    a, d, s, fog, emission = _sample_terms(renderer, params)
    return renderer.film(a + d + s + fog + emission)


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
    backend: str = "auto",
    shadow_backend: str = "auto",
    rfilter: ReconstructionFilter | str | None = None,
    pixels=None,
) -> Renderer:
    """Run the geometry stage for ``scene`` and return its compiled shading stage.

    Args:
        scene: the scene (its camera and meshes are used here; its materials and
            lights are what the returned renderer is called with).
        shading: ``"flat"``, ``"gouraud"`` or ``"phong"``.
        supersample: ``s`` for an ``s x s`` grid of samples per pixel, which the
            film's reconstruction filter turns into pixels (``render.Film``).
        rfilter: that filter: default the camera's (``Camera.rfilter``; a loaded
            scene's is its film's), or a ``ReconstructionFilter`` or kind name
            (``"box"``: the cheapest, each pixel its own samples' mean).
        effects: the effect set to compile in; default ``scene.effects`` widened by
            ``fitted``. Passing fewer effects than the scene has drops those terms.
        fitted: names of parameters that will vary (e.g. ``("ks", "n")``), so that
            terms which are zero now but fitted stay compiled in.
        dtype: float dtype of the shading stage (default: JAX's default float).
        backend: primary-visibility (G-buffer) back-end: ``"auto"`` (default: the JAX
            rasterizer for small scenes, Mitsuba's BVH beyond
            ``visibility.JAX_PRIMARY_LIMIT`` triangles x pixels), ``"jax"`` or ``"mitsuba"``.
        shadow_backend: shadow-ray back-end, ``"auto"`` (default: brute-force JAX
            for small scenes, Mitsuba's BVH beyond ``visibility.JAX_RAY_LIMIT``),
            ``"jax"`` or ``"mitsuba"``. Used only with ``"shadows"``.
        pixels: None for the whole image; else flat indices into the ``(H, W)``
            image of the pixels to shade, the renderer's images ``(len(pixels), 3)``
            in their order: ``prepare(...).at_pixels(pixels)``, but with primary
            rays (Mitsuba back-end) and shadow rays traced from those pixels'
            samples alone (Phong shading).
    """
    enable_compilation_cache()  # lazily, at the first prepare of a process (diffshade/_xla.py)
    _check_scene(scene)
    if shading not in SHADING_ALGORITHMS:
        raise ValueError(f"unknown shading algorithm {shading!r}; choose one of {SHADING_ALGORITHMS}")
    effects_given = effects is not None
    if effects is None:
        effects = scene_effects(scene, fitted)
    effects = frozenset(effects)
    unknown = effects - EFFECTS
    if unknown:
        raise ValueError(f"unknown effects {sorted(unknown)}; known: {sorted(EFFECTS)}")
    if effects & SECONDARY_EFFECTS:
        warnings.warn(
            f"the rasterizer does not simulate {', '.join(sorted(effects & SECONDARY_EFFECTS))} (kr, kt, ior): mirrors "
            "and transparent surfaces show their local terms alone; render(scene, method='raytrace') traces them",
            stacklevel=2,
        )
        effects = effects - SECONDARY_EFFECTS
    for name, value in (("backend", backend), ("shadow_backend", shadow_backend)):
        if value not in GEOMETRY_BACKENDS:
            raise ValueError(f"unknown geometry back-end {name}={value!r}; choose one of {GEOMETRY_BACKENDS}")
    dtype = shading_dtype(dtype, "prepare")
    supersample = positive_int(supersample, "supersample", where="prepare")
    rfilter = scene.camera.rfilter if rfilter is None else as_rfilter(rfilter, "prepare")
    film = Film.whole(rfilter, supersample, scene.camera.height, scene.camera.width)
    geometry = scene_geometry(scene.shapes)
    index = None
    if pixels is not None:  # primary and shadow rays of the samples these pixels read, alone
        index, film = film.at_pixels(pixels, dtype)
    gbuf = gbuffer(scene.camera, geometry, supersample=supersample, backend=backend, dtype=dtype, samples=index)
    geometry_j = jax.tree_util.tree_map(lambda a: device_array(a, dtype if np.issubdtype(a.dtype, np.floating) else None), geometry)
    visibility = shadow_lights = None
    if "shadows" in effects and scene.lights:
        shadow_lights = scene.lights
        visibility = _trace_shadows(shading, gbuf, geometry_j, shadow_lights, shadow_backend, dtype)
    emitters = ()
    if "area" in effects:
        names = [s.name for s in scene.shapes]
        emitters = tuple(
            (k, names.index(light.shape)) for k, light in enumerate(scene.lights) if isinstance(light, AREA_LIGHTS) and light.shape
        )
    return Renderer(
        gbuffer=gbuf,
        geometry=geometry_j,
        eye=device_array(scene.camera.origin, dtype),
        visibility=visibility,
        shadow_lights=shadow_lights,
        film=film,
        shading=shading,
        effects=effects,
        emitters=emitters,
        shadow_backend=shadow_backend,
        shape_count=len(scene.shapes),
        light_kinds=tuple(type(light).__name__ for light in scene.lights),
        effects_given=effects_given,
    )


def _check_scene(scene):
    if not isinstance(scene, Scene):
        raise TypeError(f"prepare/render take a diffshade Scene, got {type(scene).__name__}")


#: Radiosity's displays (``render``'s and ``fit``'s ``shading`` with ``method="radiosity"``).
RADIOSITY_SHADINGS = ("gather", "gouraud", "flat")


def radiosity_display(shading) -> dict:
    """``radiosity.prepare``'s ``gather`` and ``interpolate`` for a radiosity ``shading`` (None: the gather)."""
    shading = "gather" if shading is None else shading
    if shading not in RADIOSITY_SHADINGS:
        raise ValueError(
            f"radiosity shading is 'gather' (per-pixel final gather, the default), 'gouraud' (interpolated patches) "
            f"or 'flat' (one value per patch), got {shading!r}"
        )
    return {"gather": shading == "gather", "interpolate": shading != "flat"}


def render(
    scene: Scene,
    *,
    shading: str | None = None,
    method: str = "raster",
    supersample: int | None = None,
    dtype=None,
    backend: str = "auto",
    shadow_backend: str = "auto",
    rfilter: ReconstructionFilter | str | None = None,
    rtol: float | None = None,
    return_info: bool = False,
    **options,
):
    """Render ``scene`` to a linear-radiance image ``(H, W, 3)`` (row 0 at the top).

    ``rtol`` asks for an accuracy instead of settings: the relative RMSE over
    covered pixels against the converged image. The cheapest ``supersample``
    and area-light ``samples`` (radiosity: patch ``count`` and the gather's
    ``supersample``; the ray tracer: its ``depth`` too) whose estimated error is
    within it are chosen from pilot renders (``_accuracy.py``); with
    ``return_info=True`` the result is ``(image, RenderInfo)``: the settings
    chosen and the error estimate. A ``rtol`` the finest settings miss is a
    ``RtolNotReachedWarning`` with the best estimate.

    ``method="raster"`` is the local illumination models over a rasterised
    G-buffer (``shading``: ``"phong"``, the default, ``"gouraud"`` or ``"flat"``).
    ``method="radiosity"`` solves diffuse interreflection between patches
    (``diffshade.radiosity.prepare``; ``shading``: ``"gather"``, the default, is
    the per-pixel final gather, ``"gouraud"`` interpolates vertex radiosities
    across patches, ``"flat"`` shows one value per patch; ``options`` such as
    ``count=``, ``samples=``, ``solver=`` go to it, and ``hierarchical=True``,
    ``eps=`` for hierarchical radiosity).
    ``method="raytrace"`` is Whitted's ray tree (``diffshade.raytrace``;
    ``options`` ``depth=``, ``cutoff=``, ``transparent_shadows=``, and
    ``bundles=``, ``bundle_width=`` for the ray bundles from the lights, the
    light a diffuse surface gets off mirrors and through glass): mirrors,
    refraction and transparency; a scene with no ``kr`` and no ``kt`` has no
    secondary rays, and is the rasterizer's image. ``supersample`` samples per
    pixel in x and y are combined by the film's ``rfilter`` (default the
    camera's, as Mitsuba's film does).

    The default ``supersample=None`` refines where it matters: one sample per
    pixel, then ``EDGE_SUPERSAMPLE x EDGE_SUPERSAMPLE`` at the pixels where that
    image has an edge (silhouettes, shadow edges, a spot's cone, a sharp
    highlight: ``edge_pixels``) and at the neighbours a wide filter reads
    them from. A scene with no edge costs one render. Radiosity's default is
    one sample per pixel (its final gather).
    """
    _check_scene(scene)
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {METHODS}")
    return_info = flag(return_info, "return_info", where="render")
    if return_info and rtol is None:
        raise TypeError("render: return_info=True reports the settings rtol= chose; pass rtol= as well")
    if rtol is not None and supersample is not None:
        raise TypeError("render: rtol= chooses supersample itself; pass one or the other")
    if method == "radiosity":
        from ..radiosity import prepare as prepare_radiosity, prepare_to_rtol  # noqa: PLC0415 (radiosity imports render)

        display = {**radiosity_display(shading), "dtype": dtype, "backend": backend, "rfilter": rfilter}
        if rtol is None:
            return prepare_radiosity(scene, **display, supersample=1 if supersample is None else supersample,
                                     **options)(scene.params)
        _, image, info = prepare_to_rtol(scene, rtol, where="render", **display, **options)
        return (image, info) if return_info else image
    traced = method == "raytrace" and bool(scene_effects(scene) & SECONDARY_EFFECTS)
    if method == "raytrace":
        if shading not in (None, "phong"):
            raise ValueError(f"render(method='raytrace') shades every node per ray (Phong shading); got shading={shading!r}")
        known = {"depth", "cutoff", "transparent_shadows", "bundles", "bundle_width"}
        if set(options) - known:
            raise TypeError(f"render(method='raytrace') got unexpected options {sorted(set(options) - known)}; "
                            f"it takes {sorted(known)}")
        from ..raytrace import check_options  # noqa: PLC0415 (raytrace imports render)

        check_options(**options, backend=backend)
        if not traced:  # no mirror, no transparency: no secondary rays, the rasterizer's image (and cost)
            options = {}
    if options and method == "raster":
        raise TypeError(f"render(method='raster') got unexpected options {sorted(options)}")
    rfilter = scene.camera.rfilter if rfilter is None else as_rfilter(rfilter, "render")

    def render_at(scene, supersample, pixels=None):
        if traced:
            from ..raytrace import prepare as prepare_raytrace  # noqa: PLC0415 (raytrace imports render)

            tracer = prepare_raytrace(scene, supersample=supersample, dtype=dtype, backend=backend, rfilter=rfilter,
                                      pixels=pixels, **options)
            return tracer(scene.params)
        renderer = prepare(
            scene,
            shading="phong" if shading is None else shading,
            supersample=supersample,
            dtype=dtype,
            backend=backend,
            shadow_backend=shadow_backend,
            rfilter=rfilter,
            pixels=pixels,
        )
        return renderer(scene.params)

    from ._accuracy import RAYTRACE_DEPTHS, render_refining_edges, render_to_rtol  # noqa: PLC0415

    if rtol is not None and traced:  # the tree's depth joins the knobs rtol chooses
        if "depth" in options:
            raise TypeError("render: rtol= chooses the ray tree's depth itself; pass rtol= or depth=, not both")
        from ..raytrace import prepare as prepare_raytrace  # noqa: PLC0415 (raytrace imports render)

        def raytrace_at(scene, supersample, depth):
            with warnings.catch_warnings():  # a shallow pilot's cut is what the depth's estimate measures
                warnings.filterwarnings("ignore", message="raytrace: the depth .* leave out")
                tracer = prepare_raytrace(scene, supersample=supersample, dtype=dtype, backend=backend, rfilter=rfilter,
                                          depth=depth, **options)
            return tracer(scene.params)

        image, info = render_to_rtol(scene, rtol, raytrace_at, depths=RAYTRACE_DEPTHS)
        return (image, info) if return_info else image
    if rtol is None:
        if supersample is not None:
            return render_at(scene, positive_int(supersample, "supersample", where="render"))
        return render_refining_edges(scene, render_at, rfilter)

    image, info = render_to_rtol(scene, rtol, render_at)
    return (image, info) if return_info else image
