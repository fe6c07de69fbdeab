#!/usr/bin/env python
"""One material seen under two lights: fitting both images at once gives smaller error bars than either alone.

Two scenes share the camera, the sphere and its material (the built-in
``sphere``'s ``kd = (0.7, 0.25, 0.15)``, ``ks = 0.4``, ``n = 50``; ``ka`` and the
ambient light as built in, not fitted) and differ in where the point light is:
``(3, 4, 5)`` (the built-in one) and ``(-4, 1, 4)``. Each image is diffshade's
render with Gaussian noise of relative level ``sigma`` (``--sigma``, default
2 %): pixel ``x`` becomes ``x (1 + sigma e)``, ``e ~ N(0, 1)`` independent per
pixel and channel, and the fit weights each pixel by its inverse variance
``1 / x^2`` (up to the unknown ``sigma^2``, which the fit estimates), so that its
standard errors are the right ones for this noise.

Three fits of ``kd``, ``ks``, ``n`` from ``kd = 0.3``, ``ks = 0.1``, ``n = 10``:
image A alone, image B alone, and both together (``diffshade.fit([scene_a,
scene_b], [target_a, target_b], ...)``: one parameter set, the residuals of
both images). The two lights put the highlight and the terminator in
different places; each image alone determines all three values, and about
equally well (the stderr of A and B agree to ~3 %), so the joint fit's standard
errors come out near ``1 / sqrt 2`` of either (measured 0.71 - 0.72: slightly
above, because the two images' information is not exactly alike).

The joint standard errors are also predicted from the single fits: the
Gauss-Newton information of independent images adds, ``F = J^T W J =
s^2 C^-1`` for each single fit (``C`` its covariance, from ``stderr`` and
``correlation``, ``s`` its ``sigma``), so ``C_joint = s_joint^2 (F_a + F_b)^-1``.
The joint fit's own standard errors must agree with that to the difference of
the Jacobians at the three optima (a fraction of a percent here).

Usage:
    python fits/fit_two_lights.py               # 128 x 128, sigma 2 %
    python fits/fit_two_lights.py --sigma 0     # noise-free: the truth to float64 rounding
    python fits/fit_two_lights.py --quick       # 48 x 48 (what tests/test_fits.py runs)

Writes ``fit.json`` (the three fits' ``FitResult.as_dict()``, the truth, the
predicted standard errors), ``residuals.png`` (both targets | fitted |
residual, joint fit) and ``convergence.png`` into ``--out`` (default
``out/fits/fit_two_lights``).

Neighbours: fit_phong_sphere.py (the same sphere from one Mitsuba image),
fit_noisy.py (the calibration of these standard errors), diffshade/fit/.
"""

from __future__ import annotations

import argparse
import os
import sys

import jax
import numpy as np

import diffshade as ds
from diffshade.cli import number_arg, positive_int_arg
from diffshade.fit import plots as fitplots
from diffshade.io import write_json

NAME = "fit_two_lights"
PARAMS = ("kd", "ks", "n")
START = {"kd": 0.3, "ks": 0.1, "n": 10.0}
#: The second light's position (the first is the built-in sphere's, (3, 4, 5)).
LIGHT_B = (-4.0, 1.0, 4.0)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"python fits/{NAME}.py",
        description="Fit kd, ks, n of one sphere to two noisy images under two different lights, separately and "
        "jointly, and compare the standard errors.",
    )
    p.add_argument("--out", default=os.path.join("out", "fits", NAME), metavar="DIR", help="output folder (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="48 x 48 pixels (for tests)")
    p.add_argument("--size", type=positive_int_arg, default=None, metavar="N", help="film N x N pixels (default 128; 48 with --quick)")
    p.add_argument("--sigma", type=_fraction, default=0.02, help="relative noise level of each pixel (default: 0.02; 0: noise-free)")
    p.add_argument("--seed", type=int, default=0, help="seed of the noise (default: 0)")
    return p


def _fraction(text: str) -> float:
    value = number_arg(text)
    if not 0.0 <= value < 0.5:
        # at 0.5 a pixel would go negative once in ~40 draws: radiance targets must be >= 0
        raise argparse.ArgumentTypeError(f"sigma must be in [0, 0.5), got {value}")
    return value


def _flat(values: dict) -> np.ndarray:
    """The fitted coordinates in ``FitResult.labels`` order (kd[r, g, b], ks[r, g, b], n)."""
    return np.concatenate([np.atleast_1d(np.asarray(values[k], float)) for k in PARAMS])


def covariance(result) -> np.ndarray:
    """The covariance of the fitted coordinates: ``diag(stderr) correlation diag(stderr)``."""
    se = _flat(result.stderr)
    return se[:, None] * np.asarray(result.correlation) * se[None, :]


def predicted_joint_stderr(single_a, single_b, joint) -> np.ndarray:
    """Standard errors of the joint fit from the single ones: information adds over independent images.

    Each single fit's covariance is ``C = s^2 F^-1`` with ``F = J^T W J``; the
    joint fit's residual vector stacks both images, so its ``F`` is the sum and
    ``C_joint = s_joint^2 (F_a + F_b)^-1``.
    """
    info = sum(r.sigma**2 * np.linalg.inv(covariance(r)) for r in (single_a, single_b))
    return np.sqrt(np.diag(joint.sigma**2 * np.linalg.inv(info)))


def noisy(image: np.ndarray, sigma: float, rng) -> tuple[np.ndarray, np.ndarray]:
    """``image (1 + sigma e)`` with ``e ~ N(0, 1)``, and the inverse-variance weights ``1 / image^2`` (0 where black).

    Black pixels (the background) stay black and get weight 0, as they carry no
    information about the material.
    """
    target = image * (1.0 + sigma * rng.standard_normal(image.shape))
    weights = np.where(image > 0, 1.0 / np.where(image > 0, image, 1.0) ** 2, 0.0)
    return target, weights


def main(argv=None) -> dict:
    """Run the three fits; print and write the results. Returns truth, fitted, stderr (a, b, joint, predicted), errors, seconds."""
    args = _parser().parse_args(argv)
    size = args.size or (48 if args.quick else 128)

    jax.config.update("jax_enable_x64", True)

    os.makedirs(args.out, exist_ok=True)
    scene_a = ds.scenes.builtin("sphere", width=size, height=size)
    light_a = scene_a.lights[0]
    light_b = ds.PointLight(position=LIGHT_B, intensity=light_a.intensity, attenuation=light_a.attenuation)
    scene_b = scene_a.with_params(scene_a.params._replace(lights=(light_b,)))
    m = scene_a.shapes[0].material
    truth = {"kd": np.asarray(m.kd, float), "ks": np.asarray(m.ks, float), "n": float(m.n)}

    rng = np.random.default_rng(args.seed)
    clean = [np.asarray(ds.render(s, supersample=1), np.float64) for s in (scene_a, scene_b)]  # the fit's model
    targets, weights = zip(*(noisy(c, args.sigma, rng) for c in clean))

    start_material = ds.Phong(ka=m.ka, kd=START["kd"], ks=START["ks"], n=START["n"], form=m.form)
    starts = [s.with_params(s.params._replace(materials=(start_material,))) for s in (scene_a, scene_b)]
    print(
        f"{NAME}: the built-in 'sphere', {size}x{size}, light A at {np.asarray(light_a.position).tolist()}, "
        f"light B at {list(LIGHT_B)}; targets: diffshade renders with {args.sigma:.1%} relative Gaussian noise "
        f"(seed {args.seed}), weights 1 / pixel^2; fitting {', '.join(PARAMS)} from {START}",
        flush=True,
    )

    fit_a = ds.fit(starts[0], targets[0], list(PARAMS), weights=weights[0])
    fit_b = ds.fit(starts[1], targets[1], list(PARAMS), weights=weights[1])
    joint = ds.fit(list(starts), list(targets), list(PARAMS), weights=list(weights))

    true = _flat(truth)
    se_a, se_b, se_j = _flat(fit_a.stderr), _flat(fit_b.stderr), _flat(joint.stderr)
    se_pred = predicted_joint_stderr(fit_a, fit_b, joint) if args.sigma > 0 else np.full(true.shape, np.nan)
    fitted = _flat(joint.params)
    rel = np.abs(fitted - true) / np.abs(true)
    z = (fitted - true) / se_j
    print(f"{'value':<7} {'true':>6} {'fitted A+B':>11} {'rel. err':>9} {'stderr A':>9} {'stderr B':>9} "
          f"{'stderr A+B':>10} {'predicted':>9} {'A+B / best single':>17}")
    for k, label in enumerate(joint.labels):
        print(f"{label:<7} {true[k]:>6.3g} {fitted[k]:>11.6g} {rel[k]:>9.2e} {se_a[k]:>9.2g} {se_b[k]:>9.2g} "
              f"{se_j[k]:>10.2g} {se_pred[k]:>9.2g} {se_j[k] / min(se_a[k], se_b[k]):>17.3f}")
    smaller = bool(np.all(se_j < np.minimum(se_a, se_b)))
    print(f"the two-image fit's standard errors are {'all' if smaller else 'NOT all'} smaller than either single fit's "
          f"(largest ratio {np.max(se_j / np.minimum(se_a, se_b)):.3f})")
    if args.sigma > 0:
        print(f"joint stderr vs the information-sum prediction from the single fits: largest relative difference "
              f"{np.max(np.abs(se_j / se_pred - 1)):.2e}; noise estimate sigma: A {fit_a.sigma:.4f}, "
              f"B {fit_b.sigma:.4f}, A+B {joint.sigma:.4f} (true {args.sigma})")
        print(f"(fitted - true) / stderr of the joint fit: {np.array2string(z, precision=2)}")
    for label, r in (("A", fit_a), ("B", fit_b), ("A+B", joint)):
        s = r.seconds
        print(f"fit {label}: {'converged' if r.converged else 'NOT converged'} in {r.iterations} steps, {s['total']:.2f} s "
              f"(compile {s['compile']:.2f}, solve {s['solve']:.3f})")

    renders = [np.asarray(ds.render(s, supersample=1), np.float64) for s in joint.scenes]
    fitplots.residual_figure(
        list(targets), renders, os.path.join(args.out, "residuals.png"),
        masks=[w[..., 0] > 0 for w in weights], titles=["target A", "target B"],
        title=f"{NAME}: one material under two lights, one joint fit ({args.sigma:.1%} noise)",
    )
    fitplots.convergence_figure(joint, os.path.join(args.out, "convergence.png"), reference=truth)

    data = {
        "a": fit_a.as_dict(), "b": fit_b.as_dict(), "joint": joint.as_dict(),
        "truth": truth, "start": START, "labels": list(joint.labels),
        "stderr": {"a": se_a, "b": se_b, "joint": se_j, "predicted_joint": se_pred},
        "errors": {"relative": rel, "z": z},
        "lights": {"a": np.asarray(light_a.position, float), "b": list(LIGHT_B)},
        "sigma": args.sigma, "seed": args.seed, "size": size,
    }
    write_json(os.path.join(args.out, "fit.json"), data)
    print(f"wrote fit.json, residuals.png, convergence.png in {args.out}")
    return {
        "truth": truth,
        "labels": list(joint.labels),
        "fitted": {"a": dict(fit_a.params), "b": dict(fit_b.params), "joint": dict(joint.params)},
        "stderr": {"a": se_a, "b": se_b, "joint": se_j, "predicted_joint": se_pred},
        "errors": {"relative": rel, "z": z},
        "seconds": {"a": dict(fit_a.seconds), "b": dict(fit_b.seconds), "joint": dict(joint.seconds)},
        "converged": {"a": fit_a.converged, "b": fit_b.converged, "joint": joint.converged},
        "sigma_estimates": {"a": fit_a.sigma, "b": fit_b.sigma, "joint": joint.sigma},
    }


if __name__ == "__main__":
    main(sys.argv[1:])
    sys.exit(0)
