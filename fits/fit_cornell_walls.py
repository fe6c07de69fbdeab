#!/usr/bin/env python
"""The Cornell box's wall reflectances (RGB) from one path-traced image, through radiosity.

Mitsuba's own Cornell box (``mitsuba.cornell_box()``, loaded by
``diffshade.load``) is rendered by Mitsuba's path tracer (``path``, unlimited
depth, box filter); that image is the target. diffshade then fits the five
walls' reflectances (``floor.kd``, ``ceiling.kd``, ``back.kd``,
``green-wall.kd``, ``red-wall.kd``: 15 values) from a grey 0.5 start with
``diffshade.fit(..., method="radiosity")`` at radiosity's defaults: the
patches, their form factors (hemicubes) and each pixel's final-gather factors
are computed once, and each Gauss-Newton step solves the radiosity system (LU)
and its forward-mode derivatives (implicit differentiation: more solves with
the same factors). The boxes and the light keep their true values. The fit uses
the interior pixels (``metrics.scene_interior_mask``): edges, where the two
renderers' pixel filtering differs, are left out.

The display is the final gather (the default): direct light per pixel, the
patches' reflected light gathered at each pixel's own point. What limits the
accuracy is the patch count (``--count``, default ``radiosity.DEFAULT_COUNT``):
radiosity's per-wall radiance converges to the path tracer's as the patches
shrink (docs/radiosity.md); the standard errors reflect only Mitsuba's noise,
not this discretisation error. ``--shading flat`` or ``gouraud`` fits the
patches' own display instead (with ``--count 4000``, as before the gather).

Usage:
    python fits/fit_cornell_walls.py              # 64 x 64, 1024 spp, radiosity's defaults
    python fits/fit_cornell_walls.py --quick      # 32 x 32, 512 spp (tests)

Writes ``fit.json`` (FitResult.as_dict(), the truth, the errors) and
``residuals.png`` into ``--out`` (default ``out/fits/fit_cornell_walls``).

Neighbours: diffshade/radiosity/ (the renderer), fit_phong_sphere.py (the same
idea for local illumination).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

import diffshade as ds
from diffshade.cli import positive_int_arg as _positive_int
from diffshade.fit import plots as fitplots

NAME = "fit_cornell_walls"
WALLS = ("floor", "ceiling", "back", "green-wall", "red-wall")
#: The fit's relative tolerance: Mitsuba's noise sets the target's precision, and a
#: step below 1e-4 of a reflectance is far below its standard error (>= 1e-3 of it here).
RTOL = 1e-4
#: The absolute tolerance beside it: the solver's coordinates of a reflectance near 0.5 are
#: near 0, where a relative test alone can never pass.
ATOL = 1e-6
#: Gauss-Newton: the reflectances enter the image almost linearly, so undamped steps reach
#: the optimum's loss in 5 steps (7 with the stopping test), where Levenberg-Marquardt's
#: damping took 27 to the same loss and values (each step is one radiosity solve and its
#: forward-mode derivatives).
SOLVER = "gauss_newton"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"python fits/{NAME}.py",
        description="Fit the Cornell box's five wall reflectances to Mitsuba's path-traced image by radiosity.",
    )
    p.add_argument("--out", default=os.path.join("out", "fits", NAME), metavar="DIR", help="output folder (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="32 x 32, 512 spp (for tests)")
    p.add_argument("--size", type=_positive_int, default=None, help="film N x N (default 64; 32 with --quick)")
    p.add_argument("--spp", type=_positive_int, default=None, help="Mitsuba samples per pixel (default 1024; 512 with --quick)")
    p.add_argument("--count", type=_positive_int, default=None, help="radiosity patches (default radiosity.DEFAULT_COUNT)")
    p.add_argument("--shading", choices=("gather", "flat", "gouraud"), default="gather",
                   help="radiosity display (default gather)")
    p.add_argument("--seed", type=int, default=0, help="Mitsuba's seed (default 0)")
    return p


def cornell(size: int):
    """Mitsuba's Cornell box dict at ``size`` x ``size`` with a box filter, and its diffshade scene."""
    import mitsuba as mi  # optional dependency: only this script's target needs it

    mi.set_variant("llvm_ad_rgb")
    d = mi.cornell_box()
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = int(size)
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    d["integrator"] = {"type": "path", "max_depth": -1}
    return d, ds.load(d)


def path_traced(d, spp: int, seed: int) -> np.ndarray:
    """Mitsuba's path-traced image of scene dict ``d``."""
    import mitsuba as mi  # optional dependency, as in cornell()

    mi.set_variant("llvm_ad_rgb")
    return np.asarray(mi.render(mi.load_dict(d), spp=int(spp), seed=int(seed)), dtype=np.float64)


def main(argv=None) -> dict:
    args = _parser().parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)

    size = args.size or (32 if args.quick else 64)
    spp = args.spp or (512 if args.quick else 1024)
    count = args.count
    os.makedirs(args.out, exist_ok=True)

    d, scene = cornell(size)
    t0 = time.perf_counter()
    target = path_traced(d, spp, args.seed)
    t_mitsuba = time.perf_counter() - t0
    names = [s.name for s in scene.shapes]
    truth = {f"{w}.kd": np.asarray(scene.shapes[names.index(w)].material.kd, dtype=np.float64) for w in WALLS}
    start = scene
    for w in WALLS:
        start = start.with_material(w, ds.lambertian(0.5))
    mask = ds.metrics.scene_interior_mask(scene)
    print(f"{NAME}: {size}x{size}, Mitsuba path tracer {spp} spp ({t_mitsuba:.1f} s), "
          f"radiosity with {count or ds.radiosity.DEFAULT_COUNT} patches asked, {args.shading} display")
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = ds.fit(
            start,
            target,
            list(truth),
            method="radiosity",
            method_options={"count": count},
            shading=args.shading,
            mask=mask,
            rtol=RTOL,
            atol=ATOL,
            solver=SOLVER,
            progress=lambda k, loss, p: print(f"  step {k:3d}  loss {loss:.4e}", file=sys.stderr),
        )
    for w in caught:
        if "fit" in str(w.message):
            print(f"  warning: {w.message}")
    errors = {k: np.abs(result.params[k] - v) / v for k, v in truth.items()}
    print(result.summary(truth=truth))
    worst = max(float(np.max(e)) for e in errors.values())
    print(f"largest relative error over the 15 reflectances: {worst:.2%}")

    renders = result.images()
    fitplots.residual_figure([target], renders, os.path.join(args.out, "residuals.png"), masks=[mask], title=f"{NAME}: {result.renderers[0].count} patches")
    out = {
        "size": size,
        "spp": spp,
        "count": result.renderers[0].count,
        "truth": {k: v.tolist() for k, v in truth.items()},
        "errors": {k: v.tolist() for k, v in errors.items()},
        "largest_error": worst,
        "mitsuba_seconds": t_mitsuba,
        "fit": result.as_dict(),
    }
    path = os.path.join(args.out, "fit.json")
    ds.io.write_json(path, out)
    print(f"wrote {path} and residuals.png in {args.out}")
    return {
        "truth": truth,
        "fitted": result.params,
        "stderr": result.stderr,
        "errors": errors,
        "largest_error": worst,
        "seconds": result.seconds,
        "converged": result.converged,
        "result": result,  # the FitResult: its renderer (result.renderers) renders other values of this scene
    }


if __name__ == "__main__":
    main()
