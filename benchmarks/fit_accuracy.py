#!/usr/bin/env python
"""What a diffshade fit's accuracy costs: film resolution and float32 / float64 against recovered-parameter error and time.

The problem is fit_vs_mitsuba.py's ``phong`` one: a unit sphere with classic
Phong k_d = (0.6, 0.3, 0.2), k_s = 0.4, n = 30 under one point light, fitted
(``diffshade.fit``, Levenberg-Marquardt, k_d and k_s in RGB and n) from
k_d = 0.3, k_s = 0.1, n = 10. Knobs: the film, 32^2 ... 512^2, and the shading
stage's dtype. Two targets per film:

- **diffshade**: ``diffshade.render`` of the true scene in float64 at the
  fit's supersampling, i.e. the fit's own model with no noise. What is left is
  the solver's and the arithmetic's error: float64 should recover the values
  to 1e-6 relative or better (issue 4), float32 to about its own rounding;
- **mitsuba**: Mitsuba's render of the true scene dict (``llvm_ad_rgb``,
  ``direct``, box filter, ``--spp`` samples per pixel at every film), fitted
  on the interior pixels (``metrics.scene_interior_mask``). Here the error is
  Mitsuba's noise (which falls as more pixels see the sphere) plus what the two
  models do differently: pixel-area mean against diffshade's 2 x 2 samples
  per pixel, the level-5 icosphere against the exact sphere.

Both are fitted with ``supersample=2`` (docs/mitsuba.md: what matches a
box-filtered Mitsuba pixel) and the default mask otherwise. Times are
``FitResult.seconds`` (geometry stage, start with its exponent scan,
compilation, solve, standard errors) and the wall time of the call; every fit
compiles afresh (the film size and dtype are part of the compiled function).

Usage:
    python benchmarks/fit_accuracy.py            # ~2 min on 2 idle cores
    python benchmarks/fit_accuracy.py --wait-load 3     # on a shared machine: time only while it is quiet
    python benchmarks/fit_accuracy.py --quick    # films 32^2 ... 128^2, 256 spp (< 1 min)

Writes ``benchmarks/results/fit_accuracy.json`` (``fit_accuracy_quick.json`` with --quick).

Neighbours: fit_vs_mitsuba.py (the problem, the Mitsuba target), common.py,
report.py (docs/benchmarks.md section 6).
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import mitsuba as mi  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.fit import fit  # noqa: E402
from diffshade.io.metrics import scene_interior_mask  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, arguments, load_average, machine_info, write_json  # noqa: E402
import fit_vs_mitsuba  # noqa: E402
from fit_vs_mitsuba import PROBLEMS, VARIANT, mitsuba_target, wait_for_quiet  # noqa: E402

#: The sources whose change could change these figures (recorded and hashed in the JSON);
#: the problems and Mitsuba's targets come from fit_vs_mitsuba.py.
MEASURES = (*RENDER_PIPELINE, "diffshade/fit", "diffshade/mitsuba", "diffshade/io", "benchmarks/fit_vs_mitsuba.py")

ROOT = Path(__file__).resolve().parent.parent
SUPERSAMPLE = 2


def log(msg):
    print(msg, flush=True)


def one_fit(problem, target, size, dtype, mask):
    """``diffshade.fit`` of ``problem`` from its start at this film and dtype: a result row."""
    scene = ds.load(problem.dict(problem.start, size, {"type": "direct"}))
    t0 = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = fit(scene, target, params=list(problem.fitted), mask=mask, supersample=SUPERSAMPLE, dtype=dtype)
    wall = time.perf_counter() - t0
    values = {k: np.atleast_1d(v) for k, v in result.params.items()}
    rel = {k: (np.abs(values[k] - problem.truth[k]) / problem.truth[k]).tolist() for k in problem.fitted}
    return {
        "size": size,
        "dtype": dtype,
        "max_rel_error": problem.error(values),
        "rel_error": rel,
        "params": {k: v.tolist() for k, v in values.items()},
        "max_rel_stderr": max(float(np.max(np.atleast_1d(result.stderr[k]) / problem.truth[k])) for k in problem.fitted),
        "iterations": result.iterations,
        "converged": result.converged,
        "seconds": dict(result.seconds),
        "wall_s": wall,
        "residuals": result.residuals,
        "warnings": [str(w.message) for w in caught],
    }


def main(argv=None):
    ap = arguments(__doc__, "films 32, 64, 128; Mitsuba targets at 256 spp")
    ap.add_argument("--spp", type=int, default=None, help="Mitsuba target samples per pixel (default 1024; 256 with --quick)")
    ap.add_argument("--wait-load", type=float, default=None,
                    help="before each timed fit, wait until the 1-minute load average is below this (shared machines)")
    ap.add_argument("--wait-max", type=float, default=600.0, help="seconds of waiting allowed over the whole run")
    args = ap.parse_args(argv)
    fit_vs_mitsuba._WAIT[:] = [args.wait_load, args.wait_max]
    t_start = time.perf_counter()
    sizes = (32, 64, 128) if args.quick else (32, 64, 128, 256, 512)
    spp = args.spp or (256 if args.quick else 1024)
    dtypes = ("float64", "float32")
    problem = PROBLEMS["phong"]
    mi.set_variant(VARIANT)
    rows = []
    for size in sizes:
        true_scene = ds.load(problem.dict(problem.truth, size, {"type": "direct"}))
        # Mitsuba reads the dict's values in float32 (0.6 becomes 0.6 + 2.4e-8): the noise-free
        # target gets the true material in float64, so its error floor is the fit's, not the parser's
        t = problem.truth
        exact = ds.Phong(kd=t["kd"], ks=t["ks"], n=float(t["n"][0]), form="classic")
        self_scene = eqx.tree_at(lambda s: s.shapes[0].material, true_scene, exact)
        targets = {
            "diffshade": (np.asarray(ds.render(self_scene, supersample=SUPERSAMPLE, dtype="float64")), None, 0.0),
        }
        image, seconds = mitsuba_target(problem, size, spp)
        targets["mitsuba"] = (image, scene_interior_mask(true_scene), seconds)
        for kind, (target, mask, target_s) in targets.items():
            for dtype in dtypes:
                wait_for_quiet()
                row = {"target": kind, "target_s": target_s, "loadavg_before": load_average(),
                       **one_fit(problem, target, size, dtype, mask)}
                rows.append(row)
                s = row["seconds"]
                log(f"{size:4d}^2 {dtype} {kind:9s}: max rel error {row['max_rel_error']:.2e} in {row['iterations']} steps; "
                    f"{row['wall_s']:.2f} s (geometry {s['geometry']:.2f}, compile {s['compile']:.2f}, "
                    f"init {s['init']:.2f}, solve {s['solve']:.3f}, stderr {s['uncertainty']:.2f})")
    out = Path(args.out) / ("fit_accuracy_quick.json" if args.quick else "fit_accuracy.json")
    write_json(out, {
        "machine": machine_info(),
        "mitsuba": mi.__version__,
        "config": {"problem": "phong", "truth": problem.truth, "start": problem.start, "fitted": list(problem.fitted),
                   "sizes": sizes, "dtypes": dtypes, "supersample": SUPERSAMPLE, "mitsuba_spp": spp,
                   "solver": "lm"},
        "rows": rows,
        "loadavg_at_end": load_average(),
        "wall_s": time.perf_counter() - t_start,
    }, script=__file__, measures=MEASURES)
    log(f"wrote {out} ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
