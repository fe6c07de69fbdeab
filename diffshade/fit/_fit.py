"""``fit``: recover material and light values from images by Gauss-Newton-type least squares.

A fit runs the geometry stage once per scene (``prepare``) and then solves

    min_theta  sum_pixels  w * (render(theta) - target)^2

over a mask (default: every pixel that sees geometry) with an optimistix solver:
Levenberg-Marquardt by default, Gauss-Newton, Dogleg, BFGS, or any optimistix
solver object. The shading stage is noise-free and its Jacobian exact (forward
mode: a few parameters, many pixels), so Gauss-Newton methods converge in tens
of iterations where a stochastic-gradient loop on a Monte Carlo renderer takes
hundreds (docs/benchmarks.md, section 6).

Parameters and their maps
-------------------------
Names (DESIGN.md; ``_names``): ``ka``, ``kd``, ``ks`` (RGB, or one grey value
shared by the channels: ``grey=("ks",)``), ``n``, ``attenuation`` (c, l, q) and
light ``intensity``. With several shapes a material value is ``"<id>.kd"`` (the
shape's name, which is the Mitsuba id); with several lights a light value is
``"light<k>.intensity"`` (``k`` indexes ``scene.lights``) and the ambient light
is ``"ambient.intensity"``. A bare name is accepted where it is unambiguous.

The renderer takes physical values; the fit owns the maps (``_maps``) from
unconstrained coordinates ``u`` (what the solver moves) to them:

=============== ================= ==========================================
value            default range     map
=============== ================= ==========================================
ka, kd, ks       (0, 1)            ``Sigmoid(lo, hi)``
n                (1, inf)          ``Softplus(1)``
intensity        (0, inf)          ``Softplus(0)``
attenuation      (0, inf) each     ``Softplus(0)``; or, when the scale is
                                   held, ``ScaledSimplex(S)``:
                                   (c, l, q) = S softmax(u_c, u_l, 0)
=============== ================= ==========================================

``bounds={"kd": (0, 2)}`` (by field or full name) changes a range; an infinite
upper bound selects the softplus map. A start on or outside a range is moved
inside it with a warning. The solver's coordinates are ``u`` scaled by the
Jacobian's column norms at the start (``_start.column_scale``), so that LM's
damping treats every parameter alike whatever its units.

Scale convention for attenuation: ``f_att = 1 / (c + l d + q d^2)`` scaled by
``s`` is the same image as ``k_d`` (and the light's intensity) scaled by
``1/s``. When ``attenuation`` is fitted together with something it trades off
against (a ``kd`` or that light's ``intensity``), the fit holds ``c + l + q``
at its starting value ``S`` and recovers the shape of the fall-off; the scale
goes into ``kd`` / ``intensity``. ``FitResult.conventions`` says so. Fitted
alone, c, l and q are all free.

The pieces
----------
``fit`` checks its arguments into ``_Options``, resolves the names
(``_problem.fitted_values``), runs the geometry stage, gathers the pixels
(``_problem.pixel_data``), improves the start (``_start``: the exponent and
attenuation-shape scans), iterates (``_loop.solve``: the compiled step driven
from Python, restarts), and reads the uncertainty at the optimum
(``_uncertainty``, sentences by ``_diagnostics``) into a ``FitResult``
(``_result``). The fitted pixels alone are shaded (``Renderer.at_pixels``).
Two programs are compiled per problem structure (``_loop.Pieces``): the
solver's first state and its step, which reuses one forward Jacobian for its
normal equations (``_problem.residuals_y``); the Jacobian its state holds
serves the start's loss and scale, a small fit's scan and the uncertainty.
A large fit's scan adds the shading stage alone on a subsample of its pixels
(``_start.SCAN_PIXELS``). The first ``fit`` or ``prepare``
of a process switches on JAX's persistent compilation cache
(``diffshade._xla.enable_compilation_cache``; opt out with
``DIFFSHADE_JAX_CACHE=0``), so that a second process reads them from disk,
and keeps the pieces there as exported programs, so that it does not trace
them either (``_compile``).

Hard cases
----------
* A high exponent from a low start (n = 200 from n = 5): ``init="scan"`` (the
  default with ``n``) scans the exponent first (``_start``).
* A solver step that produces non-finite values (an undamped Gauss-Newton
  step through a near-singular system) ends the fit at the last finite
  iterate, with ``converged=False`` and a warning.
* Degenerate problems (``kd`` with the light's intensity; ``ka`` with no
  ambient light; ``ks`` with the highlight out of view): the Jacobian at the
  optimum is rank-deficient. ``FitResult.diagnostics`` names the combination
  the images do not determine (e.g. "kd and light0.intensity: only their
  product is determined"), the standard errors of the values involved are
  ``inf`` and a warning is emitted. Nothing is NaN.
* Targets that are all zero, hold NaN or negative values, or have the wrong
  size are rejected with an error naming the problem.

Uncertainty: ``stderr`` is the Gauss-Newton covariance ``s^2 (J^T W J)^-1`` at
the optimum (``_uncertainty``); ``tests/test_fit.py`` checks its calibration
over 100 seeded noise draws.

Neighbours: render/ (``prepare``, the shading stage this differentiates),
radiosity/ (its ``prepare``), scene/ (``ShadingParams``), io/ (masks), cli/
(``diffshade fit``), plots.py (figures), fits/ (one script per problem).
"""

from __future__ import annotations

import contextvars
import functools
import time
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._validate import positive_int, positive_number, shading_dtype
from .._xla import device_array, enable_compilation_cache
from ..radiosity import prepare as prepare_radiosity
from ..raytrace import prepare as prepare_raytrace
from ..render import cast_floats, prepare, radiosity_display, render
from ..scene import Scene
from ._diagnostics import bound_sentences, diagnostics
from ._loop import Pieces, Solver, Solve, solve, solver_from
from ._names import RAYTRACE_FIELDS
from ._problem import Data, Spec, fitted_values, pixel_data
from ._result import FitResult
from ._start import column_scale, linear_columns, linear_coordinates, scan_pixels, scan_start
from ._uncertainty import uncertainty

__all__ = ["fit"]


class _Options(NamedTuple):
    """``fit``'s arguments, checked."""

    scenes: list
    targets: list
    params: list
    grey: tuple
    huber: bool
    init: str
    dtype: object
    f64: bool
    solver: Solver
    max_steps: int


def _as_list(x) -> list:
    return list(x) if isinstance(x, (list, tuple)) else [x]


def _options(scene, target, params, grey, loss, init, dtype, solver, max_steps, rtol, atol) -> _Options:
    scenes, targets = _as_list(scene), _as_list(target)
    for s in scenes:
        if not isinstance(s, Scene):
            raise TypeError(f"fit takes a diffshade Scene (or a list of them), got {type(s).__name__}")
    if len(targets) != len(scenes):
        raise ValueError(f"fit got {len(scenes)} scenes and {len(targets)} targets; give one target per scene")
    params = [p for p in params.split(",") if p] if isinstance(params, str) else list(params)
    if not params:
        raise ValueError("fit needs at least one parameter name in params")
    for p in params:
        if not isinstance(p, str):
            raise TypeError(f"params must be names (strings such as 'kd' or 'sphere.kd'), got {p!r} ({type(p).__name__})")
    if len(set(params)) != len(params):
        raise ValueError(f"params names a value twice: {params}")
    grey = tuple(grey)
    for g in grey:
        if g not in params:
            raise ValueError(f"grey names {g!r}, which is not among params {params}")
    if loss not in ("l2", "huber"):
        raise ValueError(f"loss must be 'l2' or 'huber', got {loss!r}")
    if init not in ("auto", "scan", "start"):
        raise ValueError(f"init must be 'auto', 'scan' or 'start', got {init!r}")
    dtype = shading_dtype(dtype, "fit")
    f64 = dtype == jnp.float64
    rtol = (1e-10 if f64 else 1e-6) if rtol is None else positive_number(rtol, "rtol", where="fit")
    atol = (1e-12 if f64 else 1e-8) if atol is None else positive_number(atol, "atol", where="fit")
    chosen = solver_from(solver, rtol, atol)
    if max_steps is None:
        max_steps = 1000 if chosen.minimiser else 100
    max_steps = positive_int(max_steps, "max_steps", where="fit")
    return _Options(scenes, targets, params, grey, loss == "huber", init, dtype, f64, chosen, max_steps)


def _renderers(opts: _Options, method, shading, supersample, backend, method_options, rfilter=None) -> list:
    """The geometry stage of every scene: ``render.prepare`` or ``radiosity.prepare``."""
    options = dict(method_options or {})
    if rfilter is not None:
        if "rfilter" in options:
            raise TypeError("fit got rfilter both as an argument and in method_options")
        options["rfilter"] = rfilter
    traced = [n for n in opts.params if n.rpartition(".")[2] in RAYTRACE_FIELDS]
    if traced and method != "raytrace":
        raise ValueError(f"fit: {traced} are ray-tracing values (mirrors, glass): fit them with method='raytrace'")
    if method == "raster":
        return [
            prepare(s, shading=shading or "phong", supersample=supersample, fitted=tuple(opts.params), dtype=opts.dtype, backend=backend, **options)
            for s in opts.scenes
        ]
    if method == "raytrace":
        if shading not in (None, "phong"):
            raise ValueError(f"fit(method='raytrace') shades every ray's hit (phong); got shading={shading!r}")
        return [prepare_raytrace(s, supersample=supersample, fitted=tuple(opts.params), dtype=opts.dtype, backend=backend,
                                 **options) for s in opts.scenes]
    if method != "radiosity":
        raise ValueError(f"fit method must be 'raster', 'raytrace' or 'radiosity', got {method!r}")
    display = radiosity_display(shading)
    bad = [n for n in opts.params if n.rpartition(".")[2] not in ("kd", "intensity")]
    if bad:
        raise ValueError(f"a radiosity fit recovers reflectances (kd) and area-light intensities, not {bad}")
    return [
        prepare_radiosity(s, **display, supersample=supersample, dtype=opts.dtype, backend=backend, **options)
        for s in opts.scenes
    ]


#: How many times a ray-traced fit traces its tree again, at the optimum, when the structure changed there.
MAX_RETRACES = 3
_RETRACES = contextvars.ContextVar("diffshade_fit_retraces", default=0)


#: ``_straddling`` probes the tree this many standard errors on either side of the optimum.
STRADDLE_SIGMAS = 3.0


def _straddling(spec: Spec, data: Data, xi_opt, xi0, found, dtype) -> list:
    """Per scene, the fitted pixels whose ray tree changes within reach of the optimum: bool ``(pixels,)``.

    Reach: along each coordinate, ``max(STRADDLE_SIGMAS stderr, |optimum - start|)``
    on either side of the optimum (within its range), and the optimum itself: a
    neighbourhood that holds the true value, so that a pixel whose tree is the
    same all over it is one whose value the tree traced here models right.
    """
    xi_opt, xi0 = np.asarray(xi_opt, np.float64), np.asarray(xi0, np.float64)
    sigma = [np.broadcast_to(np.asarray(found.stderr[v.name], np.float64).reshape(-1), (v.size,)) if np.size(found.stderr[v.name]) in (1, v.size)
             else np.zeros(v.size) for v in spec.values]
    sigma = np.nan_to_num(np.concatenate(sigma), nan=0.0, posinf=0.0)
    reach = np.maximum(STRADDLE_SIGMAS * sigma, np.abs(xi_opt - xi0))
    lo = np.concatenate([np.broadcast_to(np.asarray(v.map.range[0], np.float64), (v.size,)) for v in spec.values])
    hi = np.concatenate([np.broadcast_to(np.asarray(v.map.range[1], np.float64), (v.size,)) for v in spec.values])
    probes = [xi_opt]
    for i in np.flatnonzero(reach > 0):
        for sign in (-1.0, 1.0):
            x = xi_opt.copy()
            x[i] = min(max(x[i] + sign * reach[i], lo[i] + 1e-9 * (1 + abs(lo[i]))), hi[i] * (1 - 1e-9) if np.isfinite(hi[i]) else np.inf)
            probes.append(x)
    out = []
    for k, (r, base) in enumerate(zip(data.renderers, data.base)):
        flags = np.zeros(r.pixels, bool)
        for x in probes:
            flags |= r.changed_pixels(spec.with_values(base, jnp.asarray(x, dtype), k))
        out.append(flags)
    return out


def _kept(scene, pixels) -> np.ndarray:
    """``(H, W)`` bool: the fitted ``pixels`` (flat indices), as a mask."""
    mask = np.zeros(scene.camera.height * scene.camera.width, bool)
    mask[pixels] = True
    return mask.reshape(scene.camera.height, scene.camera.width)


def _retrace(call: dict, provisional, masks, changed: int) -> "FitResult | None":
    """The fit again from ``provisional``'s values, on a tree traced there, without the pixels whose tree changed.

    A step of the fit moves the ray tree's hits and directions on the tree
    traced at the start; where a pixel's rays cross an edge, a sphere's
    silhouette or the critical angle between the start and the optimum, its
    tree no longer holds (``RayTracer.changed_pixels``): its value jumps there,
    which no derivative sees. Such pixels straddle a discontinuity of the image
    over the range the fit explores, so they are left out (``masks``: the fitted
    pixels less those), the geometry stage is run again at the optimum and the
    fit restarted from it, until no fitted pixel's tree changes;
    ``MAX_RETRACES`` times at most, then a warning. None: no further round.
    """
    rounds = _RETRACES.get()
    if rounds >= MAX_RETRACES:
        warnings.warn(f"fit: the ray tree of {changed} fitted pixels still changes at the optimum after {rounds} "
                      "re-traces; the result is the optimum on the last tree", stacklevel=3)
        return None
    several = isinstance(call["scene"], (list, tuple))
    scenes = list(provisional.scenes) if several else provisional.scenes[0]
    token = _RETRACES.set(rounds + 1)
    try:
        again = fit(**{**call, "scene": scenes, "mask": masks if several else masks[0], "init": "start"})
    finally:
        _RETRACES.reset(token)
    again.retraces += 1
    return again


class _Start(NamedTuple):
    """Where the solver starts."""

    y0: jax.Array  # the solver's coordinates
    u0: np.ndarray  # their unconstrained values (restarts go back to these)
    scale: np.ndarray  # y = u * scale
    loss: float  # sum of squared residuals at y0
    start_loss: float  # mean squared residual at the scene's own values
    seconds: float


def _columns(evaluated, lin) -> tuple:
    """``(r, J[:, lin])`` of an evaluation ``(r, J)``: what the scan reads."""
    r, J = evaluated
    return r, J[:, lin]


def _start(spec: Spec, xi0, data: Data, pieces: Pieces, use_scan: bool, m_res: int) -> tuple:
    """``(start, data with the solver's scale)``: the scan (if asked), then the column scale at its result."""
    t0, compiling = time.perf_counter(), pieces.compile_seconds
    r, J = pieces.evaluate(xi0)
    start_loss = float(r @ r)
    xi = np.asarray(xi0, np.float64)
    if use_scan:
        lin = linear_coordinates(spec)
        few = scan_pixels(data)  # a large fit scans a subsample of its pixels (``_start``)
        if few is None:  # the solver's step, and its values at xi0 for the first grid point
            xi = scan_start(spec, xi0, lambda x: _columns(pieces.evaluate(x), lin), _columns((r, J), lin))
        else:  # the shading stage alone at xi and one step along each linear coordinate
            xi = scan_start(spec, xi0, linear_columns(spec, pieces.residuals_on(few, 1 + lin.size)))
        r, J = pieces.evaluate(xi)
    u0 = spec.u_from_xi(xi)
    scale = column_scale(spec, u0, J)
    # The solver's own vector is in JAX's default float even for a float32 renderer: optimistix's
    # damping terms are default-float Python scalars, and a float64 y keeps its operator's
    # structure consistent (the residuals, the costly part, stay in ``dtype``).
    ydtype = jnp.result_type(float)
    data = data._replace(scale=device_array(scale, ydtype))
    seconds = time.perf_counter() - t0 - (pieces.compile_seconds - compiling)
    return _Start(device_array(u0 * scale, ydtype), u0, scale, float(r @ r), start_loss / m_res, seconds), data


def _history(spec: Spec, run: Solve, scale: np.ndarray, m_res: int) -> list:
    return [
        {"step": k, "loss": float(run.losses[k]) / m_res, "params": spec.reported(spec.xi_from_u(np.asarray(run.iterates[k], np.float64) / scale, np))}
        for k in range(run.steps + 1)
    ]


def _data(opts: _Options, spec: Spec, renderers, mask, weights, supersample, allow_negative, huber_delta) -> tuple:
    """``(pixels, data)``: each target's fitted pixels (flat indices), and the fit's arrays: renderers of the fitted pixels alone, those pixels of every target, their weights, Huber's delta (default 5% of the median)."""
    tgts, idxs, sqrtws = pixel_data(
        opts.scenes, renderers, opts.targets, mask, weights, supersample=supersample, allow_negative=allow_negative, dtype=opts.dtype
    )
    if huber_delta is None:
        huber_delta = max(0.05 * float(np.median(np.concatenate([np.asarray(t).reshape(-1) for t in tgts]))), 1e-12)
    return idxs, Data(
        renderers=tuple(r.at_pixels(i) for r, i in zip(renderers, idxs)),
        base=tuple(cast_floats(s.params, opts.dtype) for s in opts.scenes),
        targets=tgts,
        sqrtw=sqrtws,
        huber_delta=device_array(float(huber_delta), opts.dtype),
        scale=device_array(np.ones(sum(spec.sizes)), jnp.result_type(float)),
    )


def _result(spec: Spec, opts: _Options, run: Solve, start: _Start, found, xi_opt, loss, m_res, conventions, renderers) -> FitResult:
    labels = [lab for v in spec.values for lab in v.labels()]
    sentences = diagnostics(spec, labels, found)
    constrained = bound_sentences(spec, labels, xi_opt)  # determined, but held by a bound: not against identifiable
    return FitResult(
        params=spec.reported(xi_opt),
        stderr=found.stderr,
        loss=loss,
        iterations=run.steps,
        seconds={},
        converged=run.converged,
        history=_history(spec, run, start.scale, m_res),
        labels=labels,
        correlation=found.correlation,
        identifiable=not sentences,
        diagnostics=sentences + constrained,
        condition=found.condition,
        conventions=conventions,
        sigma=found.sigma,
        solver=opts.solver.name,
        residuals=m_res,
        start_loss=start.start_loss,
        scenes=tuple(s.with_params(spec.with_values(s.params, xi_opt, k, np)) for k, s in enumerate(opts.scenes)),
        renderers=tuple(renderers),
    )


class _RenderSettings(NamedTuple):
    """What ``fit(render_rtol=)`` renders with: the finest of each knob ``render(rtol=)`` chose over the scenes."""

    supersample: int
    area_samples: int | None
    count: int | None
    depth: int | None

    @classmethod
    def chosen(cls, infos) -> "_RenderSettings":
        def finest(values):
            values = [v for v in values if v is not None]
            return max(values) if values else None

        return cls(*(finest([getattr(i, f) for i in infos]) for f in cls._fields))

    def covers(self, other: "_RenderSettings") -> bool:
        """Every knob of ``other`` is at most this one's (None: the knob does not apply)."""
        return all(b is None or (a is not None and a >= b) for a, b in zip(self, other))

    def finest_with(self, other: "_RenderSettings") -> "_RenderSettings":
        return _RenderSettings.chosen([self, other])


#: The options ``fit(render_rtol=)`` chooses itself, so they may not be given with it.
_RTOL_CHOSEN = ("count", "size", "depth", "hierarchical")


def _fit_to_render_rtol(call: dict) -> FitResult:
    """``fit(render_rtol=r)``: fit with the settings ``render(rtol=r)`` chooses, at the start and again at the optimum.

    The settings are chosen by ``render``'s pilot renders (``render._accuracy``)
    at each scene's start values, the finest of each knob over the scenes:
    supersampling and area-light samples (raster), the patch count (radiosity),
    the tree's depth (ray tracing). A start can call for less than the optimum
    does (``ks = 0`` has no highlight to resolve), so they are chosen again at
    the optimum; where a knob must be finer there, the fit runs once more from
    the optimum at the finer settings. ``FitResult.render_info`` holds the
    choice at the optimum.
    """
    rtol = positive_number(call["render_rtol"], "render_rtol", where="fit")
    if call["supersample"] is not None:
        raise TypeError("fit: render_rtol= chooses supersample itself; pass one or the other")
    given = sorted(set(_RTOL_CHOSEN) & set(call["method_options"] or {}))
    if given:
        raise TypeError(f"fit: render_rtol= chooses the renders' settings itself; pass render_rtol= or "
                        f"method_options {given[0]!r}, not both")
    several = isinstance(call["scene"], (list, tuple))
    t0 = time.perf_counter()

    def choose(scenes):
        options = {k: v for k, v in (call["method_options"] or {}).items() if k != "rfilter"}
        infos = [render(s, method=call["method"], shading=call["shading"], rfilter=call["rfilter"], rtol=rtol,
                        dtype=call["dtype"], backend=call["backend"], return_info=True, **options)[1] for s in scenes]
        return infos, _RenderSettings.chosen(infos)

    def fit_with(scenes, settings, **changes):
        if settings.area_samples is not None:
            scenes = [s.with_area_samples(settings.area_samples) for s in scenes]
        options = dict(call["method_options"] or {})
        options.update({k: v for k, v in (("count", settings.count), ("depth", settings.depth)) if v is not None})
        return fit(**{**call, "scene": scenes if several else scenes[0], "render_rtol": None,
                      "supersample": settings.supersample, "method_options": options, **changes})

    infos, settings = choose(list(call["scene"]) if several else [call["scene"]])
    seconds = time.perf_counter() - t0
    result = fit_with(list(call["scene"]) if several else [call["scene"]], settings)
    t0 = time.perf_counter()
    infos, at_optimum = choose(result.scenes)
    seconds += time.perf_counter() - t0
    if not settings.covers(at_optimum):
        total = result.seconds["total"]
        result = fit_with(list(result.scenes), settings.finest_with(at_optimum), init="start")
        result.seconds["total"] += total
    result.render_info = tuple(infos)
    result.seconds["render_rtol"] = seconds
    result.seconds["total"] += seconds
    return result


def fit(
    scene,
    target,
    params=("kd",),
    *,
    solver="lm",
    mask=None,
    weights=None,
    loss: str = "l2",
    huber_delta=None,
    grey=(),
    bounds=None,
    init: str = "auto",
    shading: str | None = None,
    method: str = "raster",
    method_options=None,
    supersample: int | None = None,
    rfilter=None,
    dtype=None,
    backend: str = "auto",
    max_steps: int | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    progress=None,
    allow_negative: bool = False,
    render_rtol: float | None = None,
) -> FitResult:
    """Fit the named material and light values of ``scene`` to ``target``.

    Args:
        scene: a ``Scene`` whose values are the starting point, or a list of
            scenes (one per target) sharing the fitted values by name, e.g. one
            material under different lights or seen from different cameras.
        target: ``(H, W, 3)`` linear-radiance image (or a list, one per scene)
            at the scene camera's film size.
        params: names to fit (module docstring): ``"kd"``, ``"sphere.ks"``,
            ``"light0.intensity"``, ``"attenuation"`` ...
        solver: ``"lm"`` (Levenberg-Marquardt, default), ``"gauss_newton"``,
            ``"dogleg"``, ``"bfgs"``, or an optimistix solver object.
        mask: ``(H, W)`` bool pixels to fit (a list, one per target); default:
            every pixel some geometry covers. For Mitsuba targets
            ``metrics.scene_interior_mask(scene)`` leaves out silhouettes.
        weights: ``(H, W)`` or ``(H, W, 3)`` non-negative per-pixel weights
            (inverse variances, if known), or a list, one per target.
        loss: ``"l2"`` or ``"huber"`` (robust to outliers).
        huber_delta: Huber's threshold in weighted image units; default 5% of
            the median target value over the mask.
        grey: names fitted as one value shared by R, G and B (e.g. ``("ks",)``).
        bounds: ``{field or name: (lo, hi)}`` ranges (``DEFAULT_BOUNDS``).
        init: ``"auto"`` (``"scan"`` when an exponent or an attenuation is
            fitted, else ``"start"``), ``"scan"`` or ``"start"`` (the scene's
            values as given).
        shading, supersample, backend: passed to ``prepare`` (use the
            supersampling the target was rendered with; default 1); ``shading``
            defaults to ``"phong"`` (raster) or ``"gather"`` (radiosity).
        rfilter: the film's reconstruction filter, passed to ``prepare``:
            default the camera's, so a fit to a Mitsuba render of a loaded
            scene models that render's film; ``"box"`` is the cheap mode (each
            pixel its own samples only: fewer samples shaded per fitted pixel).
        method: ``"raster"`` (local illumination, ``render.prepare``),
            ``"raytrace"`` (Whitted's ray tree, ``raytrace.prepare``: fits
            ``kr``, ``kt`` and ``ior`` as well; the tree is traced again at the
            optimum, and the fit restarted there, should its structure have
            changed, ``MAX_RETRACES`` times at most) or
            ``"radiosity"`` (``radiosity.prepare``: fits reflectances ``kd`` and
            area-light ``intensity`` through the radiosity solve, differentiated
            implicitly); ``method_options`` (dict) go to that ``prepare``
            (e.g. ``{"count": 2000, "samples": 4}``).
        dtype: the shading stage's float dtype (default JAX's default float).
        max_steps: solver step limit (default 100; 1000 for BFGS).
        rtol, atol: solver tolerances (default 1e-10 / 1e-12 in float64,
            1e-6 / 1e-8 in float32).
        progress: ``callable(step, loss, params)`` called after every step
            (``params``: name -> value), for progress lines.
        allow_negative: accept negative target values (noisy measurements);
            by default they are an error, as radiance is >= 0.
        render_rtol: the relative RMSE asked of the fit's renders (as
            ``render(rtol=)``, which chooses them): the supersampling and
            area-light samples (raster), the patch count (radiosity) or the
            tree's depth (ray tracing), chosen at the start and checked at the
            optimum (``_fit_to_render_rtol``); ``FitResult.render_info`` says
            what was chosen. Not with ``supersample`` or those options.
            (``rtol`` is the solver's tolerance.)

    Returns:
        ``FitResult``. Emits a warning when the fit did not converge or when the
        images do not determine some fitted value.

    The first call in a process switches on JAX's persistent compilation cache
    under ``$XDG_CACHE_HOME/diffshade/jax`` (``~/.cache/diffshade/jax``), unless
    a cache folder is configured already; ``DIFFSHADE_JAX_CACHE=0`` opts out
    (``diffshade._xla.enable_compilation_cache``).

    The body is a sequence of calls to this module's helpers (module docstring,
    "The pieces"); its length is this docstring and the argument list.
    """
    call = dict(locals())  # the arguments, should the ray tree need tracing again at the optimum (``_retrace``)
    if render_rtol is not None:
        return _fit_to_render_rtol(call)
    t_start = time.perf_counter()
    enable_compilation_cache()
    opts = _options(scene, target, params, grey, loss, init, dtype, solver, max_steps, rtol, atol)
    supersample = 1 if supersample is None else positive_int(supersample, "supersample", where="fit")
    values, xi0, conventions = fitted_values(opts.scenes, opts.params, opts.grey, bounds)
    spec = Spec(values, opts.huber, opts.solver.minimiser)
    t0 = time.perf_counter()
    renderers = jax.block_until_ready(_renderers(opts, method, shading, supersample, backend, method_options, rfilter))
    t_geometry = time.perf_counter() - t0
    pixels, data = _data(opts, spec, renderers, mask, weights, supersample, allow_negative, huber_delta)
    m_res = sum(int(t.size) for t in data.targets)
    pieces = Pieces(spec, opts.solver, data, device_array(spec.u_from_xi(xi0), jnp.result_type(float)), opts.dtype)
    use_scan = opts.init == "scan" or (opts.init == "auto" and any(v.field in ("n", "attenuation") for v in values))
    start, data = _start(spec, xi0, data, pieces, use_scan, m_res)
    scale = start.scale

    def on_step(k, loss_value, y):
        progress(k, loss_value / m_res, spec.reported(spec.xi_from_u(np.asarray(y, np.float64) / scale, np)))

    run = solve(spec, pieces, data, start.y0, start.loss, start.u0, opts.max_steps, on_step if progress else None)
    t0, compiling = time.perf_counter(), pieces.compile_seconds
    u_opt = run.y / scale
    xi_opt = spec.xi_from_u(u_opt, np)
    # the state's residuals and Jacobian at the optimum (in y = u * scale), else evaluated there
    J = None if run.jacobian is None else spec.jacobian_in_xi(u_opt, run.jacobian * scale)
    r_opt, J = (run.residual, J) if J is not None else pieces.evaluate(xi_opt)
    found = uncertainty(spec, xi_opt, r_opt, J, opts.f64)
    seconds = {
        "geometry": t_geometry,
        "init": start.seconds,
        "compile": pieces.compile_seconds,
        "solve": run.seconds,
        "uncertainty": time.perf_counter() - t0 - (pieces.compile_seconds - compiling),
    }
    if method == "radiosity":  # the solve at the optimum, eagerly: an unconverged one warns here
        for k, (r, base) in enumerate(zip(renderers, data.base)):
            r.radiosities(spec.with_values(base, jnp.asarray(xi_opt, opts.dtype), k))
    if method == "raytrace":  # the ray tree traced at the start: does it hold around the optimum?
        changed = _straddling(spec, data, xi_opt, xi0, found, opts.dtype)
        if any(c.any() for c in changed):
            provisional = _result(spec, opts, run, start, found, xi_opt, 0.0, m_res, conventions, renderers)
            # a scene whose every fitted pixel straddles keeps them: the new tree decides
            kept = [_kept(s, p[~c] if (~c).any() else p) for s, p, c in zip(opts.scenes, pixels, changed)]
            again = _retrace(call, provisional, kept, sum(int(c.sum()) for c in changed))
            if again is not None:
                return again
    out = _result(spec, opts, run, start, found, xi_opt, float(np.sum(r_opt**2)) / m_res, m_res, conventions, renderers)
    out.seconds.update(seconds, total=time.perf_counter() - t_start)
    if not run.converged:
        warnings.warn(f"fit did not converge: stopped after {run.steps} steps by {run.why} (loss {out.loss:.3e})", stacklevel=2)
    for d in out.diagnostics:
        warnings.warn(f"fit: {d}", stacklevel=2)
    return out
