"""The ``diffshade`` command: render scenes, fit materials, compare with Mitsuba, run the demo, list scenes.

    diffshade render SCENE -o OUT [--shading phong|gouraud|flat] [--supersample S] [--width W --height H]
    diffshade fit SCENE TARGET --params ka,kd,ks,n --out FIT.json [--solver lm|gauss_newton|dogleg|bfgs]
                  [--grey ks] [--mask covered|interior|FILE.npy] [--loss l2|huber] [--supersample S]
                  [--shading ...] [--max-steps N] [--float32] [--plot DIR] [--quiet]
    diffshade compare SCENE [--spp N] [--out DIR] [--shading ...] [--supersample S]
    diffshade demo [--out DIR] [--scene NAME] [--fit-only]
    diffshade scenes

``SCENE`` is a built-in scene's name or a Mitsuba scene file (``.xml``, read by
``diffshade.load``); for ``fit`` its values are the starting point.

``OUT``'s extension picks the format (io/images.py): ``.png`` tone-mapped sRGB,
``.exr`` / ``.npy`` linear float32. A user error (unknown scene, unsupported
extension, unwritable path, a target the fit refuses) is one line on stderr and
exit status 2, never a traceback; anything else is a bug and keeps its
traceback.

``fit`` (DESIGN.md's contract) validates everything it can before the fit runs
(the output paths first: a typo must not cost a fit), prints a progress line
per solver step and the fit's warnings on stderr, writes FIT.json atomically
(``FitResult.as_dict()`` plus the options used) and prints
``FitResult.summary()``. A fit that did not converge, or values the images do
not determine, are warnings: the exit status stays 0 and FIT.json says
``"converged": false`` / lists the ``diagnostics``. Fits run with JAX's float64
enabled (the solver always works in float64; ``--float32`` shades in float32).

``demo`` is the fitting demo: Mitsuba renders the built-in ``sphere`` (its
Phong material is the hidden truth), diffshade fits ka, kd, ks and n from a
wrong start over the interior pixels, prints true / fitted / stderr / relative
error and writes ``demo.png`` (target | fit | residual, magnified | convergence |
error against the truth) and
``fit.json``; then, unless ``--fit-only``, the shading comparison of
``--scene`` (flat, Gouraud, Phong and Phong's three terms, timed) as
``shading.png`` and ``render_*.{png,exr}``. Hidden options ``--width``,
``--height``, ``--spp`` and ``--supersample`` shrink it for tests.

Every timing printed separates the two stages of DESIGN.md: the geometry stage
(``prepare``: rasterisation to a G-buffer, run once per scene and camera) and
the shading stage (the compiled, differentiable part a fit calls in a loop),
whose first call also pays the JIT compilation.

Neighbours: scene/builtin.py (the built-in scenes), render/ (``prepare``), fit/
(``fit``, ``FitResult``; fit/plots.py, the fit figures), io/images.py (files),
io/results.py (FIT.json), io/metrics.py (masks, error measures), mitsuba/
(``load``, ``reference``, ``compare``).

Mitsuba and matplotlib are imported inside the functions that use them: loading
Mitsuba costs seconds that ``render``, ``fit`` and ``scenes`` never need, and
matplotlib is only needed for figures.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import sys
import tempfile
import time
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from .. import __version__, load
from .._validate import nonnegative_int_arg, positive_int_arg
from ..fit import SOLVERS, convergence_figure, coordinates, demo_figure, fit, residual_figure
from ..io import (
    check_extension,
    image_errors,
    read_image,
    scene_interior_mask,
    srgb_decode,
    srgb_encode,
    to_srgb8,
    write_figure,
    write_image,
    write_json,
)
from ..raytrace import DEFAULT_BUNDLES, DEFAULT_DEPTH
from ..render import EDGE_SUPERSAMPLE, prepare, render as render_scene
from ..scene import Phong, Scene
from ..scene import builtin as scenes

__all__ = ["main"]

SHADINGS = ("flat", "gouraud", "phong")
DEFAULT_DEMO_SCENE = "three_lights"

# The fitting demo (``diffshade demo``): Mitsuba renders the built-in sphere, whose
# material is the hidden truth; the fit starts from DEMO_START. 256 spp per render
# (two renders, seeds 0 and 1, averaged) leave a Mitsuba noise of 0.058 % relative
# RMSE on the interior pixels at 128 x 128 (measured from the two renders), far
# below 1 %, and each render takes well under a second.
DEMO_FIT_SCENE = "sphere"
DEMO_PARAMS = ("ka", "kd", "ks", "n")
DEMO_START = {"ka": 0.5, "kd": 0.5, "ks": 0.1, "n": 5.0}
DEMO_SIZE = 128
DEMO_SPP = 256
# diffshade averages S x S point samples per pixel; Mitsuba's box filter integrates
# over the pixel, which matters where the highlight varies within one. Measured at
# 128^2, 2 x 256 spp (relative error of ks, n): S = 1: 0.71 %, 0.86 %; S = 2: 0.13 %,
# 0.23 %; S = 3: 0.01 %, 0.11 % at twice S = 2's solve time.
DEMO_SUPERSAMPLE = 2
#: The demo's accuracy claim: Mitsuba targets recovered within 3 % (the bar tests/test_fits.py holds the fits to).
DEMO_TOLERANCE = 0.03


class UserError(Exception):
    """A problem with what the user asked for: reported in one line, exit status 2."""


# --------------------------------------------------------------------------- helpers


def _scene(name: str, width=None, height=None):
    """A built-in scene by name, or a Mitsuba scene file (``.xml``) through ``diffshade.load``."""
    if name.lower().endswith(".xml"):
        try:
            scene = load(name)
        except FileNotFoundError as e:
            raise UserError(str(e)) from None
        if width is not None or height is not None:
            c = scene.camera
            camera = c.with_film(width or c.width, height or c.height)
            scene = Scene(camera, scene.shapes, scene.lights, scene.ambient, scene.depth_cue)
        return scene
    if name not in scenes.NAMES:
        raise UserError(
            f"unknown scene {name!r}; built-in scenes: {', '.join(scenes.NAMES)}, or a Mitsuba scene file (.xml)"
        )
    overrides = {k: v for k, v in (("width", width), ("height", height)) if v is not None}
    return scenes.builtin(name, **overrides)


def _make_folder(folder: str) -> None:
    if not folder:
        return
    if os.path.exists(folder) and not os.path.isdir(folder):
        raise UserError(f"cannot write into {folder!r}: it is a file, not a folder")
    try:
        os.makedirs(folder, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create output folder {folder!r}: {e.strerror or e}") from None
    if not os.path.isdir(folder):  # pragma: no cover - makedirs raises first
        raise UserError(f"output folder {folder!r} is not a directory")


def _write(path: str, image) -> None:
    try:
        write_image(path, image)
    except OSError as e:
        raise UserError(f"cannot write {path!r}: {e.strerror or e}") from None


def _block(x):
    return jax.block_until_ready(x)


class _Timed:
    """One shading algorithm on one scene: the renderer, its image and what each stage cost."""

    def __init__(self, scene, shading: str, supersample: int, repeats: int, geometry_of=None):
        t0 = time.perf_counter()
        if geometry_of is None:
            self.renderer = _block(prepare(scene, shading=shading, supersample=supersample))
        else:  # reuse another algorithm's geometry stage: it does not depend on the shading
            self.renderer = geometry_of.renderer.with_shading(shading)
        self.geometry_s = time.perf_counter() - t0

        params = scene.params
        t0 = time.perf_counter()
        self.image = _block(self.renderer(params))
        first_s = time.perf_counter() - t0

        # Median of warm calls: the per-frame cost a fit pays in its loop.
        runs = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            _block(self.renderer(params))
            runs.append(time.perf_counter() - t0)
        self.shade_s = statistics.median(runs) if runs else first_s
        # Compilation is what the first call took beyond a warm one.
        self.compile_s = max(first_s - self.shade_s, 0.0)
        self.shading = shading


def _device_line() -> str:
    devices = jax.devices()
    return f"jax {jax.__version__} on {jax.default_backend()} ({len(devices)} x {devices[0].device_kind})"


# --------------------------------------------------------------------------- render


def _cmd_render(args) -> int:
    check_extension(args.output)  # before any work: a typo costs nothing
    scene = _scene(args.name, args.width, args.height)
    _make_folder(os.path.dirname(args.output))

    t0 = time.perf_counter()
    if args.method == "raytrace":
        if args.shading != "phong":
            raise UserError("--method raytrace shades every ray's hit (phong shading); leave --shading out")
        image = _block(render_scene(scene, method="raytrace", depth=args.depth, supersample=args.supersample,
                                    bundles=args.bundles))
        t1 = t2 = time.perf_counter()
        samples = (f"1 sample/pixel, {EDGE_SUPERSAMPLE}x{EDGE_SUPERSAMPLE} at edges" if args.supersample is None
                   else f"{args.supersample}x{args.supersample} samples/pixel") + f", ray depth {args.depth}"
        samples += f", ray bundles of {args.bundles} rays per light" if args.bundles else ""
        timing = "ray tree and its fold incl. compilation"
    elif args.supersample is None:  # the default render: its edges refined (render/_accuracy.py)
        image = _block(render_scene(scene, shading=args.shading))
        t1 = t2 = time.perf_counter()
        samples = f"1 sample/pixel, {EDGE_SUPERSAMPLE}x{EDGE_SUPERSAMPLE} at edges"
        timing = "geometry and shading stages incl. compilation"
    else:
        renderer = _block(prepare(scene, shading=args.shading, supersample=args.supersample))
        t1 = time.perf_counter()
        image = _block(renderer(scene.params))
        t2 = time.perf_counter()
        samples = f"{args.supersample}x{args.supersample} samples/pixel"
        timing = f"geometry stage {t1 - t0:.2f} s, shading stage incl. compilation {t2 - t1:.2f} s"
    _write(args.output, image)
    t3 = time.perf_counter()

    H, W = image.shape[:2]
    print(f"wrote {args.output}: {args.name}, {W}x{H}, {args.shading} shading, {samples}")
    print(f"render time {t2 - t0:.2f} s ({timing}); writing {t3 - t2:.2f} s")
    return 0


# --------------------------------------------------------------------------- fit


def _enable_float64() -> None:
    """Fits run with JAX's float64 on: the solver's iterate and (by default) the shading stage."""
    # Not at import time (STYLE.md): only the commands that fit switch it on, before any array exists.
    jax.config.update("jax_enable_x64", True)


def _names(text: str, option: str) -> list:
    """A comma-separated list of names; an empty entry (``ka,,kd``) is an error naming the option."""
    names = [n.strip() for n in text.split(",")]
    if not text.strip() or any(not n for n in names):
        raise UserError(f"{option} takes a comma-separated list of names (e.g. ka,kd,ks,n), got {text!r}")
    return names


def _probe_folder(folder: str, what: str) -> None:
    """Create ``folder`` if needed and prove a file can be written in it (before any costly work)."""
    _make_folder(folder)
    try:
        fd, probe = tempfile.mkstemp(prefix=".diffshade-probe.", dir=folder or ".")
    except OSError as e:
        raise UserError(f"cannot write {what} in {folder or '.'!r}: {e.strerror or e}") from None
    os.close(fd)
    os.remove(probe)


def _check_output_file(path: str) -> None:
    """``--out`` must be a writable ``.json`` path: checked before the fit runs."""
    if os.path.splitext(path)[1].lower() != ".json":
        raise UserError(f"--out {path!r}: the fit result is written as JSON, give a file name ending in .json")
    if os.path.isdir(path):
        raise UserError(f"--out {path!r} is a folder; give a file name ending in .json")
    _probe_folder(os.path.dirname(path), f"--out {path!r}")


def _quantisation(x: float) -> float:
    """Largest relative error of linear value ``x`` stored as the nearest 8-bit sRGB level and decoded.

    The stored level is ``round(255 sRGB(x))``: at most half a level (0.5/255) from
    the encoded value, so the decoded value lies in ``decode(sRGB(x) +- 0.5/255)``.
    """
    v = float(srgb_encode(x))
    half = 0.5 / 255.0
    lo, hi = float(srgb_decode(max(v - half, 0.0))), float(srgb_decode(min(v + half, 1.0)))
    return max(x - lo, hi - x) / x


def _png_note(path: str, target) -> str:
    """The warning for a PNG target, with its quantisation error computed from the sRGB curve."""
    positive = target[target > 0]
    median = float(np.median(positive)) if positive.size else 0.5
    clipped = int(np.sum(np.any(target >= 1.0, axis=-1)))
    note = (
        f"{path} is an 8-bit sRGB PNG, decoded to linear: every value is quantised to the nearest of 256 "
        f"sRGB levels, a relative error of up to {100 * _quantisation(0.5):.2g}% at linear 0.5, "
        f"{100 * _quantisation(0.05):.2g}% at 0.05 and {100 * _quantisation(0.01):.2g}% at 0.01 "
        f"({100 * _quantisation(median):.2g}% at this image's median {median:.3g})"
    )
    if clipped:
        note += f"; {clipped} pixels are at the top level, where values above 1 were clipped when it was written"
    return note + ". Use .exr or .npy targets for quantitative fits."


def _read_target(path: str):
    """The target image (linear), or a one-line error naming the file; PNG: the quantisation warning."""
    with warnings.catch_warnings():
        # read_image's generic PNG warning is replaced by _png_note's, which quantifies it
        warnings.filterwarnings("ignore", message=r".*PNG holds 8-bit sRGB", category=UserWarning)
        try:
            target = read_image(path)
        except FileNotFoundError:
            raise UserError(f"target {path!r} does not exist") from None
        except (OSError, ValueError, RuntimeError) as e:
            raise UserError(f"cannot read target {path!r}: {e}") from None
    if path.lower().endswith(".png"):
        _warn_line(_png_note(path, target))
    return target


def _mask(spec: str, scene):
    """``--mask``: None (``covered``: the fit's default), the scene's interior pixels, or an ``(H, W)`` .npy file."""
    if spec == "covered":
        return None
    if spec == "interior":
        return scene_interior_mask(scene)
    if not spec.lower().endswith(".npy"):
        raise UserError(f"--mask must be 'covered', 'interior' or a .npy file of (H, W) booleans, got {spec!r}")
    try:
        m = np.load(spec, allow_pickle=False)
    except FileNotFoundError:
        raise UserError(f"mask file {spec!r} does not exist") from None
    except (OSError, ValueError) as e:
        raise UserError(f"cannot read mask file {spec!r}: {e}") from None
    shape = (scene.camera.height, scene.camera.width)
    if m.shape != shape:
        raise UserError(f"mask file {spec!r} holds shape {m.shape}; the scene's film needs (H, W) = {shape}")
    if m.dtype != bool and not np.all((m == 0) | (m == 1)):
        raise UserError(f"mask file {spec!r} holds values other than 0/1 (True/False)")
    return m.astype(bool)


def _warn_line(message: str) -> None:
    print(f"diffshade: warning: {message}", file=sys.stderr)


def _numbers(value) -> str:
    """``0.2,0.3,0.25``: a value's components to 4 significant digits."""
    return ",".join(f"{x:.4g}" for x in np.atleast_1d(np.asarray(value, dtype=float)))


def _compact(values: dict) -> str:
    """``ka=0.2,0.3,0.25 n=25.02``: every value to 4 significant digits."""
    return " ".join(f"{name}={_numbers(value)}" for name, value in values.items())


def _progress_line(step: int, loss: float, values: dict) -> None:
    print(f"step {step:>3}  loss {loss:.4e}  {_compact(values)}", file=sys.stderr, flush=True)


def _write_json(path: str, data: dict) -> None:
    try:
        write_json(path, data)
    except OSError as e:
        raise UserError(f"cannot write {path!r}: {e.strerror or e}") from None


def _run_fit(scene, target, names, **options):
    """``diffshade.fit`` with its ValueErrors as user errors and its warnings as stderr lines."""
    caught = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            # every UserWarning of the fit, even one already shown in this process; the
            # other categories keep the filters in force (no DeprecationWarning flood)
            warnings.simplefilter("always", UserWarning)
            return fit(scene, target, names, **options)
    except ValueError as e:
        raise UserError(str(e)) from None
    finally:
        # outside the ``with``: showwarning is Python's own again
        for w in caught:
            if issubclass(w.category, (UserWarning, RuntimeWarning)):
                _warn_line(str(w.message))
            else:  # library deprecations and the like: shown as Python would have
                warnings.showwarning(w.message, w.category, w.filename, w.lineno)


def _covered(renderer, supersample: int):
    """``(H, W)`` bool: pixels some geometry covers in at least one of their samples (the fit's default mask)."""
    hit = np.asarray(renderer.gbuffer.hit)
    H, W = hit.shape[0] // supersample, hit.shape[1] // supersample
    return hit.reshape(H, supersample, W, supersample).any(axis=(1, 3))


def _fitted_render(result, shading: str, supersample: int, dtype=None):
    """The render at the fitted values, and the pixels it covers."""
    scene = result.scene
    renderer = prepare(scene, shading=shading, supersample=supersample, dtype=dtype)
    return _block(renderer(scene.params)), _covered(renderer, supersample)


def _cmd_fit(args) -> int:
    names = _names(args.params, "--params")
    grey = _names(args.grey, "--grey") if args.grey else []
    _check_output_file(args.out)  # before any work: a typo in the output path costs nothing
    if args.plot:
        _probe_folder(args.plot, f"--plot {args.plot!r}")
    _enable_float64()
    scene = _scene(args.scene)
    target = _read_target(args.target)
    mask = _mask(args.mask, scene)
    dtype = jnp.float32 if args.float32 else jnp.float64
    c = scene.camera
    if not args.quiet:
        print(
            f"diffshade fit: {','.join(names)} of {args.scene} to {args.target} ({c.width}x{c.height}, "
            f"mask {args.mask}, solver {args.solver}, {'float32' if args.float32 else 'float64'} shading)",
            file=sys.stderr,
        )
    result = _run_fit(
        scene,
        target,
        names,
        solver=args.solver,
        mask=mask,
        loss=args.loss,
        grey=tuple(grey),
        shading=args.shading,
        supersample=args.supersample,
        dtype=dtype,
        max_steps=args.max_steps,
        progress=None if args.quiet else _progress_line,
    )

    data = result.as_dict()
    data["options"] = {
        "scene": args.scene,
        "target": args.target,
        "params": names,
        "grey": grey,
        "mask": args.mask,
        "fitted_pixels": result.residuals // 3,
        "solver": args.solver,
        "loss": args.loss,
        "shading": args.shading,
        "supersample": args.supersample,
        "dtype": "float32" if args.float32 else "float64",
        "max_steps": args.max_steps,
    }
    _write_json(args.out, data)

    written = [args.out]
    if args.plot:
        image, covered = _fitted_render(result, args.shading, args.supersample, dtype)
        shown = covered if mask is None else mask
        for name, draw in (
            ("convergence.png", lambda p: convergence_figure(result, p, title=f"{args.scene}: fit of {','.join(names)}")),
            (
                "residuals.png",
                lambda p: residual_figure(np.asarray(target), np.asarray(image), p, masks=shown, titles=[args.target]),
            ),
        ):
            path = os.path.join(args.plot, name)
            try:
                draw(path)
            except OSError as e:
                raise UserError(f"cannot write {path!r}: {e.strerror or e}") from None
            written.append(path)

    print(result.summary())
    print(f"wrote {', '.join(written)}")
    return 0


# --------------------------------------------------------------------------- demo


def _exposure(image):
    """A scale that brings a dim component image up to a visible range, and its label."""
    peak = float(np.max(image))
    if peak <= 0.0:
        return 1.0, " (zero)"
    if peak >= 0.5:
        return 1.0, ""
    scale = 1.0 / peak
    return scale, f" (exposure x{scale:.3g})"


def _shading_figure(path, scene_name, timed, components, components_s):
    """Shading algorithms side by side (top), Phong shading's three terms (bottom)."""
    # matplotlib is imported where a figure is drawn (an optional dependency: rendering and fitting
    # work without it); no pyplot: no global backend state, an Agg canvas
    from matplotlib.figure import Figure

    H, W = timed[0].image.shape[:2]
    aspect = H / W
    fig = Figure(figsize=(12.0, 8.0 * aspect + 1.2), dpi=100, layout="constrained")
    axes = fig.subplots(2, 3)
    for ax, t in zip(axes[0], timed):
        ax.imshow(to_srgb8(t.image), interpolation="nearest")
        geometry = f"geometry {t.geometry_s:.2f} s" if t is timed[0] else "geometry shared"
        ax.set_title(
            f"{t.shading} shading\n{geometry}, compile {t.compile_s:.2f} s, {t.shade_s * 1e3:.1f} ms/frame",
            fontsize=9,
        )
    for ax, name, image in zip(axes[1], ("ambient", "diffuse", "specular"), components):
        image = np.asarray(image)
        scale, label = _exposure(image)
        ax.imshow(to_srgb8(image * scale), interpolation="nearest")
        ax.set_title(f"{name} term, Phong shading{label}", fontsize=9)
    title = (
        f"diffshade shading: built-in scene '{scene_name}', {W}x{H}, linear radiance clipped to [0, 1], sRGB\n"
        f"{_device_line()}; components (compiled separately) {components_s:.2f} s"
    )
    write_figure(fig, path, axes.flat, title)


def _shading_demo(args, out) -> None:
    """Flat vs Gouraud vs Phong shading of ``--scene`` and Phong's three terms, timed (``shading.png``)."""
    width, height = args.width, args.height
    scene = _scene(args.scene, width, height)
    timed = []
    for shading in SHADINGS:
        t = _Timed(scene, shading, 1, repeats=args.repeats, geometry_of=timed[0] if timed else None)
        timed.append(t)
        for ext in (".png", ".exr"):
            _write(os.path.join(out, f"render_{shading}{ext}"), t.image)

    phong = timed[-1]
    t0 = time.perf_counter()
    components = _block(phong.renderer.components(scene.params))
    components_s = time.perf_counter() - t0

    figure = os.path.join(out, "shading.png")
    try:
        _shading_figure(figure, args.scene, timed, components, components_s)
    except OSError as e:
        raise UserError(f"cannot write {figure!r}: {e.strerror or e}") from None

    H, W = phong.image.shape[:2]
    print(f"\nshading algorithms: '{args.scene}', {W}x{H}, {_device_line()}")
    print(f"{'shading':<9} {'geometry [s]':>12} {'compile [s]':>12} {'shading [ms/frame]':>19}")
    for t in timed:
        print(f"{t.shading:<9} {t.geometry_s:>12.3f} {t.compile_s:>12.3f} {t.shade_s * 1e3:>19.2f}")
    print(f"components (ambient, diffuse, specular): {components_s:.3f} s incl. compilation")
    print(f"(shading: median of {args.repeats} warm calls; the geometry stage runs once, for {timed[0].shading}, and is shared)")
    print(f"wrote {figure} and render_{{{','.join(SHADINGS)}}}.{{png,exr}} in {out}")


def _demo_table(truth: dict, start: dict, result) -> list:
    """Rows ``label, true, start, fitted, stderr, relative error`` of every fitted coordinate."""
    labels, fitted = coordinates(result.params)
    _, err = coordinates(result.stderr)
    shape = {k: np.shape(v) for k, v in result.params.items()}
    _, true = coordinates({k: np.broadcast_to(np.asarray(truth[k], float), shape[k]) for k in result.params})
    _, first = coordinates({k: np.broadcast_to(np.asarray(start[k], float), shape[k]) for k in result.params})
    rel = np.abs(fitted - true) / np.abs(true)
    return list(zip(labels, true, first, fitted, err, rel))


def _demo_target(truth_scene, spp: int):
    """The demo's target, its interior mask, Mitsuba's noise on it and Mitsuba's time.

    Two independent Mitsuba renders (seeds 0, 1), averaged; their difference
    measures Mitsuba's noise (io/metrics.py, ``noise_rel_rmse``).
    """
    # Mitsuba is imported on first use: loading it costs seconds, and render and fit do not need it
    from ..mitsuba import reference

    t0 = time.perf_counter()
    first = reference(truth_scene, spp, seed=0)
    second = reference(truth_scene, spp, seed=1)
    target = 0.5 * (first + second)
    mitsuba_s = time.perf_counter() - t0
    mask = scene_interior_mask(truth_scene)
    noise = image_errors(first, first, mask, reference2=second).noise_rel_rmse
    return target, mask, noise, mitsuba_s


def _print_demo_result(rows: list, result, supersample: int, mitsuba_s: float):
    """The true / start / fitted / stderr table, the verdict and the fit's times; returns the worst row."""
    print(f"{'value':<7} {'true':>9} {'start':>9} {'fitted':>11} {'stderr':>10} {'rel. error':>11}")
    for label, t, s, f, e, r in rows:
        print(f"{label:<7} {t:>9.4g} {s:>9.4g} {f:>11.6g} {e:>10.2g} {r:>11.2e}")
    worst = max(rows, key=lambda row: row[5])
    verdict = "all within" if worst[5] <= DEMO_TOLERANCE else "NOT all within"
    print(
        f"{verdict} {100 * DEMO_TOLERANCE:g}% of the truth (largest: {worst[0]} {100 * worst[5]:.2f}%); "
        "stderr reflects Mitsuba's noise only, not the pixel-filter difference (box vs "
        f"{supersample}x{supersample} samples)"
    )
    s = result.seconds
    print(
        f"fit: {'converged' if result.converged else 'NOT converged'} in {result.iterations} steps, "
        f"{s['total']:.2f} s (geometry {s['geometry']:.2f}, compile {s['compile']:.2f}, "
        f"solve {s['solve']:.3f}, start scan {s['init']:.2f}); Mitsuba {mitsuba_s:.2f} s"
    )
    return worst


def _cmd_demo(args) -> int:
    out = args.out
    _make_folder(out)
    _enable_float64()
    t_demo = time.perf_counter()

    width = args.width or DEMO_SIZE
    height = args.height or DEMO_SIZE
    truth_scene = scenes.builtin(DEMO_FIT_SCENE, width=width, height=height)
    m = truth_scene.shapes[0].material
    truth = {"ka": np.asarray(m.ka), "kd": np.asarray(m.kd), "ks": np.asarray(m.ks), "n": float(m.n)}
    target, mask, noise, mitsuba_s = _demo_target(truth_scene, args.spp)

    # The wrong start: the same scene, every material value replaced.
    params = truth_scene.params
    start_material = Phong(
        kd=DEMO_START["kd"], ks=DEMO_START["ks"], n=DEMO_START["n"], ka=DEMO_START["ka"], form=m.form
    )
    start_scene = truth_scene.with_params(params._replace(materials=(start_material,)))
    print(
        f"diffshade demo: Mitsuba renders the built-in '{DEMO_FIT_SCENE}' ({width}x{height}, 2 x {args.spp} spp, "
        f"{mitsuba_s:.2f} s; noise {100 * noise:.3f}% rel. RMSE on {int(mask.sum())} interior pixels); "
        f"diffshade fits {', '.join(DEMO_PARAMS)} from a wrong start",
        flush=True,
    )
    result = _run_fit(
        start_scene,
        target,
        list(DEMO_PARAMS),
        mask=mask,
        supersample=args.supersample,
        progress=_progress_line,
    )
    fitted, _ = _fitted_render(result, "phong", args.supersample)
    fitted = np.asarray(fitted)

    worst = _print_demo_result(_demo_table(truth, DEMO_START, result), result, args.supersample, mitsuba_s)

    figure = os.path.join(out, "demo.png")
    title = (
        f"diffshade fits ka, kd, ks, n of the '{DEMO_FIT_SCENE}' scene to a Mitsuba render ({width}x{height}, "
        f"2 x {args.spp} spp) from a wrong start: {result.iterations} steps, {result.seconds['total']:.1f} s; "
        f"largest error {worst[0]} {100 * worst[5]:.2f}%\n"
        + ";  ".join(f"{k} {_numbers(result.params[k])} (true {_numbers(truth[k])})" for k in DEMO_PARAMS)
    )
    try:
        demo_figure(target, fitted, result, figure, mask=mask, truth=truth, title=title)
    except OSError as e:
        raise UserError(f"cannot write {figure!r}: {e.strerror or e}") from None
    _write(os.path.join(out, "target.exr"), target)
    _write(os.path.join(out, "fit.exr"), fitted)
    data = result.as_dict()
    data["truth"] = truth
    data["start"] = DEMO_START
    data["mitsuba"] = {"spp": args.spp, "renders": 2, "noise_rel_rmse": noise, "seconds": mitsuba_s}
    data["mask"] = {"kind": "interior", "pixels": int(mask.sum())}
    data["supersample"] = args.supersample
    _write_json(os.path.join(out, "fit.json"), data)
    print(f"wrote {figure}, fit.json, target.exr and fit.exr in {out}")

    if not args.fit_only:
        _shading_demo(args, out)
    print(f"demo total {time.perf_counter() - t_demo:.1f} s")
    return 0


# --------------------------------------------------------------------------- scenes


def _scene_summaries() -> dict:
    """One-line descriptions of the built-in scenes, from scene/builtin.py's docstring."""
    doc = scenes.__doc__ or ""
    found = {}
    for m in re.finditer(r"^- ``(\w+)``: (.*?)(?=^- ``|\n\s*\n|\Z)", doc, flags=re.M | re.S):
        found[m.group(1)] = " ".join(m.group(2).split())
    return found


def _cmd_scenes(args) -> int:
    summaries = _scene_summaries()
    width = max(len(n) for n in scenes.NAMES)
    for name in scenes.NAMES:
        scene = scenes.builtin(name)
        c = scene.camera
        effects = ", ".join(sorted(scene.effects)) or "none"
        summary = summaries.get(name, "")
        text = f"{summary} " if summary else ""
        print(f"{name:<{width}}  {c.width}x{c.height}  {text}[effects: {effects}]")
    return 0


# --------------------------------------------------------------------------- compare


def _scene_label(name: str) -> str:
    return os.path.splitext(os.path.basename(name))[0] if name.lower().endswith(".xml") else name


def _cmd_compare(args) -> int:
    scene = _scene(args.scene, args.width, args.height)
    out = args.out or os.path.join("out", "compare", _scene_label(args.scene))
    _make_folder(out)

    # Mitsuba is imported on first use: loading it costs seconds, and render and fit do not need it
    from ..mitsuba import compare, comparison_figure, error_table

    c = compare(scene, spp=args.spp, shading=args.shading, supersample=args.supersample, variant=args.variant)
    figure = os.path.join(out, "comparison.png")
    try:
        comparison_figure(c, figure, title=f"{_scene_label(args.scene)}:")
    except OSError as e:
        raise UserError(f"cannot write {figure!r}: {e.strerror or e}") from None
    _write(os.path.join(out, "diffshade.exr"), c.image)
    _write(os.path.join(out, "mitsuba.exr"), c.reference)

    H, W = c.image.shape[:2]
    print(
        f"diffshade compare: {args.scene}, {W}x{H}, diffshade {args.shading} shading "
        f"({args.supersample}x{args.supersample} samples/pixel) vs Mitsuba {args.variant}, 2 x {c.spp} spp"
    )
    print(error_table([("total", c.errors)]))
    print(
        "interior pixels: front of one shape in a 3x3 neighbourhood (silhouettes excluded); "
        "MC noise: rel. RMSE of the Mitsuba mean's noise, from its two independent renders"
    )
    print(f"time: diffshade {c.diffshade_seconds:.2f} s (incl. compilation), Mitsuba {c.mitsuba_seconds:.2f} s")
    print(f"wrote {figure}, diffshade.exr and mitsuba.exr in {out}")
    return 0


# --------------------------------------------------------------------------- main

_FIT_EPILOG = """\
Progress: one line per solver step on stderr (step, loss, the values); --quiet
turns them off. At the end the fitted values with their standard errors are
printed and FIT.json is written atomically (params, stderr, loss, iterations,
seconds, converged, and more; colour values as [r, g, b] lists, undetermined
standard errors as null).

Exit status: 0 when the fit ran, also when it did NOT converge or the images do
not determine some value: those are warnings on stderr, and FIT.json has
"converged": false or lists them in "diagnostics". 2 for a user error (bad
target, unknown parameter, unwritable --out), reported in one line before any
fitting work where it can be.
"""


def _add_fit_parser(sub) -> None:
    """``diffshade fit``'s options (DESIGN.md's contract: SCENE TARGET --params ... --out FIT.json)."""
    p = sub.add_parser(
        "fit",
        help="fit material and light values of a scene to a target image",
        description="Fit the named values of SCENE (its values are the start) to TARGET by least squares.",
        epilog=_FIT_EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("scene", metavar="SCENE", help="a Mitsuba scene file (.xml) or a built-in scene: the starting point")
    p.add_argument(
        "target", metavar="TARGET", help="the image to fit: .exr or .npy (linear), or .png (8-bit sRGB: quantised)"
    )
    p.add_argument(
        "--params",
        required=True,
        metavar="NAMES",
        help="comma list of values to fit: ka, kd, ks, n, attenuation, intensity; "
        "'<id>.kd' for a shape by Mitsuba id, 'light<k>.intensity', 'ambient.intensity'",
    )
    p.add_argument("--out", required=True, metavar="FIT.json", help="where to write the result (JSON, atomically)")
    p.add_argument("--solver", choices=SOLVERS, default="lm", help="optimistix solver (default: lm, Levenberg-Marquardt)")
    p.add_argument("--grey", default="", metavar="NAMES", help="comma list of colour values fitted as one grey value (e.g. ks)")
    p.add_argument(
        "--mask",
        default="covered",
        metavar="covered|interior|FILE.npy",
        help="pixels to fit: covered by geometry (default), interior (silhouettes and creases left out: "
        "for Mitsuba targets), or an (H, W) boolean .npy file",
    )
    p.add_argument("--loss", choices=("l2", "huber"), default="l2", help="least squares (default) or robust Huber loss")
    p.add_argument("--shading", choices=SHADINGS, default="phong", help="shading algorithm (default: phong)")
    p.add_argument(
        "--supersample", type=positive_int_arg, default=1, metavar="S", help="S x S samples per pixel (as the target was made)"
    )
    p.add_argument("--max-steps", type=positive_int_arg, default=None, metavar="N", help="solver step limit (default 100; BFGS 1000)")
    p.add_argument("--float32", action="store_true", help="shade in float32 (faster, ~1e-6 relative accuracy); default float64")
    p.add_argument("--plot", default=None, metavar="DIR", help="also write convergence.png and residuals.png into DIR")
    p.add_argument("--quiet", action="store_true", help="no progress lines (warnings and the final table still show)")
    p.set_defaults(run=_cmd_fit)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="diffshade",
        description="A differentiable renderer in JAX for material fitting, cross-checked against Mitsuba 3.",
    )
    parser.add_argument("--version", action="version", version=f"diffshade {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    def size(supersample, also):
        """The film options (a parser to inherit); each command its own, as argparse shares a parent's actions."""
        parent = argparse.ArgumentParser(add_help=False)
        parent.add_argument("--width", type=positive_int_arg, default=None, help="film width in pixels (scene default: 256)")
        parent.add_argument("--height", type=positive_int_arg, default=None, help="film height in pixels (scene default: 256)")
        parent.add_argument("--supersample", type=positive_int_arg, default=supersample, metavar="S",
                            help=f"S x S samples per pixel, combined by the film's reconstruction filter{also}")
        return parent

    p = sub.add_parser("render", parents=[size(None, " (default: 1, and 4 x 4 at the image's edges)")],
                       help="render a scene to .png, .exr or .npy")
    p.add_argument("name", metavar="SCENE", help="a built-in scene (see `diffshade scenes`) or a Mitsuba scene file (.xml)")
    p.add_argument("-o", "--output", required=True, metavar="OUT", help="output file: .png (sRGB), .exr or .npy (linear)")
    p.add_argument("--shading", choices=SHADINGS, default="phong", help="shading algorithm (default: phong)")
    p.add_argument("--method", choices=("raster", "raytrace"), default="raster",
                   help="raster (local models over a G-buffer, the default) or raytrace (Whitted's ray tree: mirrors, glass)")
    p.add_argument("--depth", type=nonnegative_int_arg, default=DEFAULT_DEPTH, metavar="D",
                   help=f"with --method raytrace: the ray tree's depth (default: {DEFAULT_DEPTH})")
    p.add_argument("--bundles", type=nonnegative_int_arg, default=0, metavar="N",
                   help=f"with --method raytrace: N rays per light traced from the lights through mirrors and glass onto "
                        f"diffuse surfaces (caustics; {DEFAULT_BUNDLES} is a good start; default: 0, none)")
    p.set_defaults(run=_cmd_render)

    _add_fit_parser(sub)

    p = sub.add_parser(
        "demo",
        help="Mitsuba renders a sphere, diffshade fits its material from a wrong start; then the shading algorithms, timed",
        description=(
            "The fitting demo: Mitsuba renders the built-in 'sphere' (its material is the hidden truth), diffshade "
            "fits ka, kd, ks and n from a wrong start and prints true / fitted / stderr; writes demo.png and "
            "fit.json. Then flat vs Gouraud vs Phong shading of --scene, timed (shading.png, render_*.png/.exr)."
        ),
    )
    p.add_argument("--out", default=os.path.join("out", "demo"), metavar="DIR", help="output folder (default: out/demo)")
    p.add_argument(
        "--scene", default=DEFAULT_DEMO_SCENE, metavar="NAME", help=f"built-in scene of the shading part (default: {DEFAULT_DEMO_SCENE})"
    )
    p.add_argument("--repeats", type=positive_int_arg, default=10, help="warm shading calls timed per algorithm (default: 10)")
    p.add_argument("--fit-only", action="store_true", help="only the fitting demo, no shading comparison")
    # Hidden: make the demo small for tests (fit at DEMO_SIZE^2 and the shading part at the scene's size by default).
    p.add_argument("--width", type=positive_int_arg, default=None, help=argparse.SUPPRESS)
    p.add_argument("--height", type=positive_int_arg, default=None, help=argparse.SUPPRESS)
    p.add_argument("--spp", type=positive_int_arg, default=DEMO_SPP, help=argparse.SUPPRESS)
    p.add_argument("--supersample", type=positive_int_arg, default=DEMO_SUPERSAMPLE, help=argparse.SUPPRESS)
    p.set_defaults(run=_cmd_demo)

    p = sub.add_parser("scenes", help="list the built-in scenes")
    p.set_defaults(run=_cmd_scenes)

    p = sub.add_parser(
        "compare", parents=[size(1, "")], help="diffshade vs Mitsuba on the same scene: error table and side-by-side figure"
    )
    p.add_argument("scene", metavar="SCENE", help="a built-in scene or a Mitsuba scene file (.xml)")
    p.add_argument("--spp", type=positive_int_arg, default=256, help="Mitsuba samples per pixel, per render (default: 256)")
    p.add_argument("--shading", choices=SHADINGS, default="phong", help="diffshade's shading algorithm (default: phong)")
    p.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default: llvm_ad_rgb)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: out/compare/<scene>)")
    p.set_defaults(run=_cmd_compare)
    return parser


def main(argv=None) -> int:
    """Run the ``diffshade`` command with ``argv`` (default ``sys.argv[1:]``); returns the exit status."""
    parser = _parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:  # --help, --version, or a usage error argparse already reported
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    if getattr(args, "run", None) is None:
        parser.print_help(sys.stderr)
        return 2
    try:
        return args.run(args)
    except (UserError, ValueError, NotImplementedError) as e:
        print(f"diffshade: error: {e}", file=sys.stderr)
        return 2
    except OSError as e:
        where = f" {e.filename!r}" if getattr(e, "filename", None) else ""
        print(f"diffshade: error:{where} {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: outputs are written atomically, so nothing partial is left
        print("diffshade: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
