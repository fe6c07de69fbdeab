#!/usr/bin/env python
"""Are the fit's standard errors right? Many noisy copies of one image, one fit each, and their z-scores.

diffshade renders the built-in ``sphere`` (the hidden truth ``ka = (0.9, 0.3,
0.2)``, ``kd = (0.7, 0.25, 0.15)``, ``ks = 0.4``, ``n = 50``); each draw adds
Gaussian noise of relative level ``sigma`` (pixel ``x`` becomes ``x (1 + sigma
e)``, ``e ~ N(0, 1)`` independent per pixel and channel) and ``diffshade.fit``
recovers ``ka``, ``kd``, ``ks``, ``n`` from a wrong start (``ka = 0.5, kd = 0.3,
ks = 0.1, n = 10``), weighting each pixel by its inverse variance ``1 / x^2``
(known up to ``sigma^2``, which the fit estimates from its residuals).

If the standard errors are calibrated, the z-score ``(fitted - true) / stderr``
of every fitted coordinate is close to standard normal over the draws, so:

- ``|fitted - true| <= 2 stderr`` in ``P(|Z| <= 2) = 95.45 %`` of the draws
  (the calibration bar: at least 90 % over 100 draws);
- the mean reported ``stderr`` equals the empirical standard deviation of the
  fitted values over the draws;
- a histogram of the z-scores follows the standard normal density.

With N draws the coverage count is binomial (N, 0.9545): its standard
deviation is 2.1 % at N = 100 and 3.3 % at N = 40, and the empirical
standard deviation of the fitted values is uncertain by ``1 / sqrt(2 (N - 1))``
(7 % at N = 100), which is the scale on which the printed numbers should be
read. The printout also gives, per coordinate, the binomial tail probability
of a coverage count that low.

Every draw has the same scene and camera, so ``diffshade.fit`` compiles its
functions on the first draw and reuses them (``fit`` caches them by problem
structure): the first fit takes seconds, the later ones ~0.2 s.

Usage:
    python fits/fit_noisy.py                # 64 x 64, sigma 2 %, 100 draws (~40 s)
    python fits/fit_noisy.py --draws 400
    python fits/fit_noisy.py --quick        # 32 x 32, 40 draws (what tests/test_fits.py runs)

Writes ``fit.json`` (draw 0's ``FitResult.as_dict()``, the truth, every draw's
fitted values and standard errors, the coverage table), ``z_scores.png``
(histograms against the standard normal, and the coverage per coordinate),
``residuals.png`` and ``convergence.png`` (draw 0) into ``--out`` (default
``out/fits/fit_noisy``).

Neighbours: fit_two_lights.py (the same noise model), fit_phong_sphere.py (the
same material from a Mitsuba image), diffshade/fit/ (``stderr``: the
Gauss-Newton covariance).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

import jax
import numpy as np

import diffshade as ds
from diffshade.cli import number_arg, positive_int_arg
from diffshade.fit import plots as fitplots
from diffshade.io import write_figure, write_json

NAME = "fit_noisy"
PARAMS = ("ka", "kd", "ks", "n")
START = {"ka": 0.5, "kd": 0.3, "ks": 0.1, "n": 10.0}
#: P(|Z| <= 2) for a standard normal Z: the coverage of +-2 stderr when the errors are calibrated.
COVERAGE_2SIGMA = math.erf(2.0 / math.sqrt(2.0))


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"python fits/{NAME}.py",
        description="Fit ka, kd, ks, n to many seeded noisy copies of one diffshade render and check that the "
        "standard errors are calibrated: coverage of +-2 stderr, mean stderr vs spread, z-score histogram.",
    )
    p.add_argument("--out", default=os.path.join("out", "fits", NAME), metavar="DIR", help="output folder (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="32 x 32 pixels, 40 draws (for tests)")
    p.add_argument("--size", type=positive_int_arg, default=None, metavar="N", help="film N x N pixels (default 64; 32 with --quick)")
    p.add_argument("--draws", type=positive_int_arg, default=None, help="seeded noise draws (default 100; 40 with --quick)")
    p.add_argument("--sigma", type=_fraction, default=0.02, help="relative noise level of each pixel (default: 0.02)")
    p.add_argument("--seed", type=int, default=0, help="seed of the first draw's noise (default: 0)")
    return p


def _fraction(text: str) -> float:
    value = number_arg(text)
    if not 0.0 < value < 0.2:
        # noise must exist to be calibrated against, and stay far from making pixels negative
        # (x (1 + sigma e) < 0 needs e < -1 / sigma: a 5-sigma event at 0.2)
        raise argparse.ArgumentTypeError(f"sigma must be in (0, 0.2), got {value}")
    return value


def _flat(values: dict) -> np.ndarray:
    """The fitted coordinates in ``FitResult.labels`` order."""
    return np.concatenate([np.atleast_1d(np.asarray(values[k], float)) for k in PARAMS])


def binomial_cdf(k: int, n: int, p: float) -> float:
    """``P(X <= k)`` for ``X ~ Binomial(n, p)`` (exact sum)."""
    return float(sum(math.comb(n, j) * p**j * (1.0 - p) ** (n - j) for j in range(0, k + 1)))


def _z_figure(path, z, labels, coverage, draws, sigma, size):
    """Pooled z-score histogram against N(0, 1) | per-parameter histograms | coverage per coordinate."""
    from matplotlib.figure import Figure  # matplotlib: an optional dependency, needed for this figure only

    fig = Figure(figsize=(15.0, 4.4), dpi=100, layout="constrained")
    ax_all, ax_par, ax_cov = fig.subplots(1, 3)
    grid = np.linspace(-4.0, 4.0, 241)
    pdf = np.exp(-0.5 * grid**2) / math.sqrt(2.0 * math.pi)
    bins = np.linspace(-4.0, 4.0, 33)
    ax_all.hist(np.clip(z.reshape(-1), -4.0, 4.0), bins=bins, density=True, color="0.7", edgecolor="0.4")
    ax_all.plot(grid, pdf, "k-", lw=1.5, label="N(0, 1)")
    ax_all.set_title(f"all {z.shape[1]} coordinates x {draws} draws (clipped to +-4)", fontsize=9)
    ax_all.set_xlabel("(fitted - true) / stderr")
    ax_all.legend(fontsize=8)
    groups = {}
    for j, lab in enumerate(labels):
        groups.setdefault(lab.split("[")[0], []).append(j)
    coarse = np.linspace(-4.0, 4.0, 17)  # fewer samples per parameter than pooled: wider bins
    for name, cols in groups.items():
        ax_par.hist(np.clip(z[:, cols].reshape(-1), -4.0, 4.0), bins=coarse, density=True, histtype="step", lw=1.3, label=name)
    ax_par.plot(grid, pdf, "k-", lw=1.0, label="N(0, 1)")
    ax_par.set_title("per parameter (channels pooled)", fontsize=9)
    ax_par.set_xlabel("(fitted - true) / stderr")
    ax_par.legend(fontsize=8)
    x = np.arange(len(labels))
    ax_cov.bar(x, 100.0 * coverage, color="0.55", zorder=2)
    band = 100.0 * 2.0 * math.sqrt(COVERAGE_2SIGMA * (1.0 - COVERAGE_2SIGMA) / draws)
    ax_cov.axhline(100.0 * COVERAGE_2SIGMA, color="k", lw=1.2, zorder=4, label="95.45 % (calibrated)")
    ax_cov.axhspan(100.0 * COVERAGE_2SIGMA - band, min(100.0, 100.0 * COVERAGE_2SIGMA + band), color="g", alpha=0.2,
                   zorder=3, label="+-2 binomial s.d.")
    ax_cov.axhline(90.0, color="r", lw=1.0, ls="--", zorder=4, label="bar: >= 90 %")
    ax_cov.set_xticks(x, labels, rotation=45, fontsize=8)
    ax_cov.set_ylim(max(0.0, 100.0 * float(coverage.min()) - 10.0), 100.5)
    ax_cov.set_ylabel("% of draws with |fitted - true| <= 2 stderr")
    ax_cov.legend(fontsize=7, loc="lower right")
    write_figure(fig, path, (), f"{NAME}: {draws} draws of {sigma:.1%} relative noise on a {size}x{size} sphere")


def _print_calibration(labels, true, values, mean_se, spread, z, covered) -> list:
    """The calibration table, one row per coordinate; returns each coordinate's binomial tail probability."""
    draws = values.shape[0]
    coverage = covered.mean(axis=0)
    print(f"{'value':<7} {'true':>6} {'mean fitted':>12} {'mean stderr':>12} {'spread':>10} {'ratio':>6} "
          f"{'mean z':>7} {'sd z':>6} {'|z|<=2':>7} {'P(count <= this)':>17}")
    tails = []
    for j, label in enumerate(labels):
        count = int(covered[:, j].sum())
        tail = binomial_cdf(count, draws, COVERAGE_2SIGMA)
        tails.append(tail)
        print(f"{label:<7} {true[j]:>6.3g} {values[:, j].mean():>12.6g} {mean_se[j]:>12.3g} {spread[j]:>10.3g} "
              f"{mean_se[j] / spread[j]:>6.3f} {z[:, j].mean():>7.3f} {z[:, j].std(ddof=1):>6.3f} "
              f"{coverage[j]:>7.1%} {tail:>17.3g}")
    return tails


def main(argv=None) -> dict:
    """Fit every draw; print and write the calibration. Returns truth, fitted, stderr, errors (z), coverage, seconds."""
    args = _parser().parse_args(argv)
    size = args.size or (32 if args.quick else 64)
    draws = args.draws or (40 if args.quick else 100)

    jax.config.update("jax_enable_x64", True)

    os.makedirs(args.out, exist_ok=True)
    truth_scene = ds.scenes.builtin("sphere", width=size, height=size)
    m = truth_scene.shapes[0].material
    truth = {"ka": np.asarray(m.ka, float), "kd": np.asarray(m.kd, float), "ks": np.asarray(m.ks, float), "n": float(m.n)}
    start_material = ds.Phong(ka=START["ka"], kd=START["kd"], ks=START["ks"], n=START["n"], form=m.form)
    start_scene = truth_scene.with_params(truth_scene.params._replace(materials=(start_material,)))
    clean = np.asarray(ds.render(truth_scene, supersample=1), np.float64)  # the fit's model: its one sample per pixel
    # inverse variances of x (1 + sigma e), up to sigma^2; the background is black and carries nothing
    weights = np.where(clean > 0, 1.0 / np.where(clean > 0, clean, 1.0) ** 2, 0.0)
    print(
        f"{NAME}: the built-in 'sphere', {size}x{size}; {draws} draws of {args.sigma:.1%} relative Gaussian noise "
        f"(seed {args.seed}); fitting {', '.join(PARAMS)} from {START} with weights 1 / pixel^2",
        flush=True,
    )

    rng = np.random.default_rng(args.seed)
    values, errors, sigmas, seconds, steps, converged = [], [], [], [], [], []
    first = None
    t_all = time.perf_counter()
    for k in range(draws):
        target = clean * (1.0 + args.sigma * rng.standard_normal(clean.shape))
        r = ds.fit(start_scene, target, list(PARAMS), weights=weights)
        if k == 0:
            first, first_target = r, target
        values.append(_flat(r.params))
        errors.append(_flat(r.stderr))
        sigmas.append(r.sigma)
        seconds.append(r.seconds["total"])
        steps.append(r.iterations)
        converged.append(r.converged)
    t_all = time.perf_counter() - t_all
    values, errors = np.array(values), np.array(errors)
    labels = list(first.labels)
    true = _flat(truth)
    z = (values - true) / errors
    covered = np.abs(z) <= 2.0
    coverage = covered.mean(axis=0)
    mean_se = errors.mean(axis=0)
    spread = values.std(axis=0, ddof=1)

    tails = _print_calibration(labels, true, values, mean_se, spread, z, covered)
    print(
        f"coverage of +-2 stderr: {coverage.min():.1%} ... {coverage.max():.1%} over the coordinates, "
        f"pooled {covered.mean():.2%} (calibrated: {COVERAGE_2SIGMA:.2%}; bar: >= 90 %); "
        f"mean stderr / spread {np.min(mean_se / spread):.3f} ... {np.max(mean_se / spread):.3f} "
        f"(1 +- {1 / math.sqrt(2 * (draws - 1)):.3f} expected); the fit's noise estimate sigma "
        f"{np.mean(sigmas):.5f} (true {args.sigma})"
    )
    later = seconds[1:] if draws > 1 else seconds
    print(
        f"{draws} fits in {t_all:.1f} s: the first {seconds[0]:.2f} s (compile {first.seconds['compile']:.2f}), "
        f"the others {np.median(later):.3f} s median; steps {min(steps)} ... {max(steps)}; "
        f"{draws - sum(converged)} not converged"
    )

    _z_figure(os.path.join(args.out, "z_scores.png"), z, labels, coverage, draws, args.sigma, size)
    fitted_image = np.asarray(ds.render(first.scene, supersample=1), np.float64)
    fitplots.residual_figure(first_target, fitted_image, os.path.join(args.out, "residuals.png"), masks=clean[..., 0] > 0,
                             titles=["target (draw 0)"], title=f"{NAME}: draw 0 of {draws}")
    fitplots.convergence_figure(first, os.path.join(args.out, "convergence.png"), reference=truth)

    table = {
        lab: {"coverage": coverage[j], "mean_stderr": mean_se[j], "spread": spread[j], "mean_z": z[:, j].mean(),
              "sd_z": z[:, j].std(ddof=1), "binomial_tail": tails[j]}
        for j, lab in enumerate(labels)
    }
    data = first.as_dict()
    data.update(
        truth=truth, start=START, sigma=args.sigma, seed=args.seed, size=size, draws=draws, labels=labels,
        draw_values=values, draw_stderr=errors, calibration=table, pooled_coverage=float(covered.mean()),
        seconds_per_draw=seconds, converged_draws=int(sum(converged)),
    )
    write_json(os.path.join(args.out, "fit.json"), data)
    print(f"wrote fit.json, z_scores.png, residuals.png, convergence.png in {args.out}")
    return {
        "truth": truth,
        "labels": labels,
        "fitted": values,
        "stderr": errors,
        "errors": z,
        "coverage": dict(zip(labels, coverage.tolist())),
        "mean_stderr": dict(zip(labels, mean_se.tolist())),
        "spread": dict(zip(labels, spread.tolist())),
        "sigma_estimates": np.array(sigmas),
        "seconds": {"first": seconds[0], "median_later": float(np.median(later)), "total": t_all},
        "converged": int(sum(converged)),
        "draws": draws,
    }


if __name__ == "__main__":
    main(sys.argv[1:])
    sys.exit(0)
