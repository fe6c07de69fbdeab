#!/usr/bin/env python
"""Fit k_a, k_d, k_s and n of a Phong sphere to a Mitsuba render of it, from a wrong start.

The built-in ``sphere`` scene (a level-5 icosphere, one point light and an
ambient light; classic Phong by default, ``--form modified|blinn``) holds the
hidden truth ``ka = (0.9, 0.3, 0.2)``, ``kd = (0.7, 0.25, 0.15)``, ``ks = 0.4``,
``n = 50``. Mitsuba renders it (``diffshade.mitsuba.reference``: one emitter
per pass, in diffshade's units, box pixel filter) and ``diffshade.fit`` recovers
the four values (three channels each for the coefficients) from
``ka = 0.5, kd = 0.3, ks = 0.1, n = 10`` by Levenberg-Marquardt.

How the fit matches the target:

- mask: ``metrics.scene_interior_mask`` (silhouette pixels are an area mean in
  Mitsuba and a point sample in diffshade: their difference is not shading);
- supersampling 2: Mitsuba's box filter integrates the radiance over each
  pixel, diffshade averages 2 x 2 samples of it (what ``diffshade compare
  --supersample 2`` does). What is left of that difference is a small bias
  where the image curves most, in the highlight: it shows in ``ks`` and ``n``
  (about -0.2 % at 128^2, -0.9 % at 64^2, measured; fits/README.md).

Mitsuba's noise is measured, not assumed: the target is rendered with
``--seeds`` independent seeds (the fit uses seed 0). The difference of two
renders gives the per-pixel noise (``rms(b0 - b1) / sqrt 2``), which the fit's
residual should match, and fitting every seed gives the spread of the fitted
values that the noise causes. (That spread exceeds the fit's ``stderr``: the
standard error assumes independent noise of equal variance in every pixel,
while Mitsuba's noise is largest where the image changes fastest inside a
pixel, the highlight, which is also where ``ks`` and ``n`` are decided.)

``--target diffshade`` fits diffshade's own noise-free render instead (at the
same supersampling): then the truth comes back to float64 rounding (1e-6 is
the bar tests/test_fits.py holds synthetic fits to).

Usage:
    python fits/fit_phong_sphere.py                 # 128 x 128, 256 spp, 3 seeds
    python fits/fit_phong_sphere.py --form blinn
    python fits/fit_phong_sphere.py --quick         # 64 x 64, 2 seeds (what tests/test_fits.py runs)

Writes ``fit.json`` (``FitResult.as_dict()`` with the truth, start, errors,
noise measures), ``residuals.png`` (target | fitted | residual) and
``convergence.png`` into ``--out`` (default ``out/fits/fit_phong_sphere``).

Neighbours: fit_two_lights.py and fit_noisy.py (the same sphere), diffshade's
fit/ (the solver), mitsuba/ (the reference), fit/plots.py (the figures).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import jax
import numpy as np

import diffshade as ds
from diffshade import metrics
from diffshade.cli import positive_int_arg
from diffshade.fit import plots as fitplots
from diffshade.io import write_json

NAME = "fit_phong_sphere"
PARAMS = ("ka", "kd", "ks", "n")
#: The wrong start (grey values, a low exponent): what the fit must recover from.
START = {"ka": 0.5, "kd": 0.3, "ks": 0.1, "n": 10.0}
FORMS = ("classic", "modified", "blinn")
#: The accuracy bar for Mitsuba targets (largest relative error of any fitted value; tests/test_fits.py).
TOLERANCE = 0.03


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"python fits/{NAME}.py",
        description="Mitsuba renders the built-in Phong sphere with hidden ka, kd, ks, n; diffshade fits them "
        "from a wrong start and prints true / fitted / stderr / relative error.",
    )
    p.add_argument("--out", default=os.path.join("out", "fits", NAME), metavar="DIR", help="output folder (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="64 x 64 pixels and 2 seeds (for tests: ~10 s)")
    p.add_argument("--form", choices=FORMS, default="classic", help="Phong form of the material (default: classic)")
    p.add_argument("--target", choices=("mitsuba", "diffshade"), default="mitsuba", help="who renders the target (default: mitsuba)")
    p.add_argument("--size", type=positive_int_arg, default=None, metavar="N", help="film N x N pixels (default 128; 64 with --quick)")
    p.add_argument("--spp", type=positive_int_arg, default=256, help="Mitsuba samples per pixel per pass (default: 256)")
    p.add_argument("--seeds", type=positive_int_arg, default=None, metavar="K",
                   help="independent Mitsuba renders: seed 0 is fitted, all K give the noise (default 3; 2 with --quick)")
    p.add_argument("--supersample", type=positive_int_arg, default=2, metavar="S", help="diffshade's S x S samples per pixel (default: 2)")
    return p


def _truth_and_start(size: int, form: str):
    """The built-in sphere (the truth), its material values, and the same scene with the START material."""
    truth_scene = ds.scenes.builtin("sphere", width=size, height=size, form=form)
    m = truth_scene.shapes[0].material
    truth = {"ka": np.asarray(m.ka, float), "kd": np.asarray(m.kd, float), "ks": np.asarray(m.ks, float), "n": float(m.n)}
    start_material = ds.Phong(ka=START["ka"], kd=START["kd"], ks=START["ks"], n=START["n"], form=form)
    start_scene = truth_scene.with_params(truth_scene.params._replace(materials=(start_material,)))
    return truth_scene, truth, start_scene


def relative_errors(fitted: dict, truth: dict) -> dict:
    """name -> largest relative error ``|fitted - true| / |true|`` over the value's channels."""
    return {
        k: float(np.max(np.abs(np.atleast_1d(fitted[k]) - np.atleast_1d(truth[k])) / np.abs(np.atleast_1d(truth[k]))))
        for k in fitted
    }


def _rows(truth: dict, result, spread: dict | None):
    """(label, true, fitted, stderr, rel. error, seed spread) per fitted coordinate."""
    rows = []
    for name in result.params:
        v, e = np.atleast_1d(result.params[name]), np.atleast_1d(result.stderr[name])
        t = np.broadcast_to(np.asarray(truth[name], float), v.shape)
        s = np.broadcast_to(np.asarray(spread[name], float), v.shape) if spread else np.full(v.shape, np.nan)
        for c in range(v.size):
            label = name if v.size == 1 else f"{name}[{'rgb'[c]}]"
            rows.append((label, t[c], v[c], e[c], abs(v[c] - t[c]) / abs(t[c]), s[c]))
    return rows


def _targets(args, truth_scene, seeds: int):
    """The target images (one per seed; one for a diffshade target), a description and the seconds."""
    t0 = time.perf_counter()
    if args.target == "mitsuba":
        # Mitsuba on first use (it costs seconds, and a diffshade target does not need it);
        # importing diffshade.mitsuba registers the phong plugin with Mitsuba
        import diffshade.mitsuba  # noqa: F401

        targets = [ds.mitsuba.reference(truth_scene, spp=args.spp, seed=s) for s in range(seeds)]
        what = f"Mitsuba ({args.spp} spp per pass, box filter, seed 0 of {seeds})"
    else:
        targets = [np.asarray(ds.render(truth_scene, supersample=args.supersample), np.float64)]
        what = f"diffshade ({args.supersample}x{args.supersample} samples per pixel, noise-free)"
    return targets, what, time.perf_counter() - t0


def main(argv=None) -> dict:
    """Run the fit; print and write the results. Returns truth, fitted, stderr, errors, seconds (and the noise measures)."""
    args = _parser().parse_args(argv)
    size = args.size or (64 if args.quick else 128)
    seeds = args.seeds or (2 if args.quick else 3)
    if args.target == "diffshade":
        seeds = 1  # a noise-free target has no seeds

    jax.config.update("jax_enable_x64", True)  # the 1e-6 recovery of synthetic targets is a float64 claim

    os.makedirs(args.out, exist_ok=True)
    truth_scene, truth, start_scene = _truth_and_start(size, args.form)
    mask = metrics.scene_interior_mask(truth_scene)

    targets, what, render_s = _targets(args, truth_scene, seeds)
    print(
        f"{NAME}: the built-in 'sphere' ({args.form} Phong), {size}x{size}, target by {what} in {render_s:.2f} s; "
        f"diffshade fits {', '.join(PARAMS)} from {START} on {int(mask.sum())} interior pixels, "
        f"supersample {args.supersample}",
        flush=True,
    )

    fits = [
        ds.fit(start_scene, t, list(PARAMS), mask=mask, supersample=args.supersample) for t in targets
    ]
    result = fits[0]
    fitted_image = np.asarray(ds.render(result.scene, supersample=args.supersample), np.float64)
    residual_rms = float(np.sqrt(np.mean((fitted_image - targets[0])[mask] ** 2)))

    spread, noise_rms = None, None
    if len(fits) > 1:
        # the sample standard deviation of the fitted values over independent renders
        spread = {k: np.std(np.stack([np.atleast_1d(f.params[k]) for f in fits]), axis=0, ddof=1) for k in PARAMS}
        spread = {k: (float(v[0]) if v.size == 1 else v) for k, v in spread.items()}
        # the noise of one render, per pixel and channel: the difference of two has twice its variance
        noise_rms = float(np.sqrt(np.mean((targets[0] - targets[1])[mask] ** 2)) / np.sqrt(2.0))

    errors = relative_errors(result.params, truth)
    print(f"{'value':<7} {'true':>8} {'fitted':>10} {'stderr':>9} {'rel. err':>9}" + (f" {'seed spread':>12}" if spread else ""))
    for label, t, v, e, r, s in _rows(truth, result, spread):
        print(f"{label:<7} {t:>8.4g} {v:>10.6g} {e:>9.2g} {r:>9.2e}" + (f" {s:>12.2g}" if spread else ""))
    worst = max(errors, key=errors.get)
    if args.target == "mitsuba":
        verdict = "all within" if errors[worst] <= TOLERANCE else "NOT all within"
        print(f"{verdict} {TOLERANCE:.0%} of the truth (largest: {worst} {errors[worst]:.2%})")
        if noise_rms is not None:
            print(
                f"Mitsuba's noise per render {noise_rms:.3g} (rms(seed 0 - seed 1) / sqrt 2); the fit's residual "
                f"{residual_rms:.3g} (ratio {residual_rms / noise_rms:.3f}: 1 means the fit explains everything but the noise)"
            )
            ratios = {k: float(np.max(np.atleast_1d(spread[k]) / np.atleast_1d(result.stderr[k]))) for k in PARAMS}
            print(
                "seed spread / stderr (largest channel): "
                + ", ".join(f"{k} {ratios[k]:.1f}" for k in PARAMS)
                + "  (stderr assumes equal, independent pixel noise; Mitsuba's is largest in the highlight)"
            )
    else:
        print(f"largest relative error {worst} {errors[worst]:.2e} (noise-free target: float64 rounding expected)")
    s = result.seconds
    print(
        f"fit: {'converged' if result.converged else 'NOT converged'} in {result.iterations} steps, {s['total']:.2f} s "
        f"(geometry {s['geometry']:.2f}, compile {s['compile']:.2f}, exponent scan {s['init']:.2f}, solve {s['solve']:.3f})"
        + (f"; the fits of seeds 1..{len(fits) - 1}: {sum(f.seconds['total'] for f in fits[1:]):.2f} s" if len(fits) > 1 else "")
    )

    fitplots.residual_figure(
        targets[0], fitted_image, os.path.join(args.out, "residuals.png"), masks=mask,
        titles=[f"target: {what.split(' (')[0]}"],
        title=f"{NAME}: {args.form} Phong sphere, {size}x{size}; largest error {worst} {errors[worst]:.2%}",
    )
    fitplots.convergence_figure(result, os.path.join(args.out, "convergence.png"), reference=truth)

    data = result.as_dict()
    data.update(
        truth=truth, start=START, errors=errors, form=args.form, size=size, supersample=args.supersample,
        target={"renderer": args.target, "spp": args.spp if args.target == "mitsuba" else None, "seeds": seeds,
                "seconds": render_s},
        mask={"kind": "interior", "pixels": int(mask.sum())},
        noise={"render_rms": noise_rms, "residual_rms": residual_rms, "seed_spread": spread},
    )
    write_json(os.path.join(args.out, "fit.json"), data)
    print(f"wrote fit.json, residuals.png, convergence.png in {args.out}")
    return {
        "truth": truth,
        "fitted": dict(result.params),
        "stderr": dict(result.stderr),
        "errors": errors,
        "seconds": dict(result.seconds),
        "converged": result.converged,
        "noise_rms": noise_rms,
        "residual_rms": residual_rms,
        "seed_spread": spread,
        "render_seconds": render_s,
    }


if __name__ == "__main__":
    main(sys.argv[1:])
    sys.exit(0)
