#!/usr/bin/env python
"""Fit the distance attenuation (c, l, q) of a point light from the floor it lights: alone, and with k_d.

The built-in ``floor`` scene: a diffuse floor (``kd = 0.6``) at y = -1 under a
point light at the origin, one unit above it, with ``f_att = 1 / (c + l d + q d^2)``,
``(c, l, q) = (0.2, 0.5, 0.3)``. The floor spans distances d = 1 ... ~6 from the
light, so the image sees the fall-off's shape: the constant term near the foot
of the light, the quadratic one far away. The target is Mitsuba's render
(diffshade's ``attenuated_point`` emitter plugin, through
``diffshade.mitsuba.reference``; box filter) or, with ``--target diffshade``,
diffshade's own noise-free render.

Two fits, both from ``(c, l, q) = (0.3, 0.3, 0.3)``:

1. **c, l, q alone** (``kd`` held at its true value): the image determines all
   three, scale included, since ``kd`` and the intensity are known.
2. **kd with c, l, q**: now the scale is not determined. ``kd / (c + l d + q d^2)``
   is unchanged when ``kd`` and (c, l, q) are multiplied by the same factor, so
   ``diffshade.fit`` holds ``c + l + q`` at its start value ``S`` (here 0.9) and
   fits the shape ``c : l : q`` and ``kd``; the scale goes into ``kd``, which
   must come out as ``kd_true * S / S_true`` (0.54 here, not 0.6). The script
   prints ``FitResult.conventions`` (the fit's own statement of this), compares
   the recovered shape ``(c, l, q) / (c + l + q)`` with the truth's, and ``kd``
   with ``kd_true * S / S_true``. ``kd`` gets the range (0, inf) here, because a
   start with ``S > S_true`` would push it above the default upper bound 1.

Usage:
    python fits/fit_attenuation_floor.py                      # 128 x 128, Mitsuba, 256 spp
    python fits/fit_attenuation_floor.py --target diffshade   # noise-free: recovered to ~1e-15
    python fits/fit_attenuation_floor.py --quick              # 64 x 64 (what tests/test_fits.py runs)

Writes ``fit.json`` (both fits' ``FitResult.as_dict()``, the truth, the
errors), ``residuals.png`` (target | fitted | residual of the kd fit) and
``convergence.png`` / ``convergence_alone.png`` into ``--out`` (default
``out/fits/fit_attenuation_floor``).

Neighbours: fit_phong_sphere.py (the same layout for a material), diffshade's
diffshade/fit/ (the scale convention of the attenuation fits), diffshade/scene/lights.py
(``Attenuation``).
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
from diffshade import metrics
from diffshade.cli import positive_int_arg
from diffshade.fit import plots as fitplots
from diffshade.io import write_json

NAME = "fit_attenuation_floor"
#: The wrong start of (c, l, q): flat instead of 2 : 5 : 3, and c + l + q = 0.9 instead of 1.
START_ATTENUATION = (0.3, 0.3, 0.3)
#: The wrong start of kd in the second fit.
START_KD = 0.3
#: The accuracy bar for Mitsuba targets (tests/test_fits.py holds every Mitsuba fit to it).
TOLERANCE = 0.03
#: diffshade's samples per pixel side. Mitsuba's box filter integrates each pixel; under
#: the light f_att curves fast, and 2 x 2 samples leave a bias of +1.7 % in c at 64^2
#: (+0.26 % at 128^2), 4 x 4 samples +0.6 % (-0.01 %): means over 4 seeds at 256 spp,
#: whose spread is ~0.4 % (~0.04 %). A flat floor is cheap to shade, so 4.
SUPERSAMPLE = 4


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog=f"python fits/{NAME}.py",
        description="Fit the attenuation c, l, q of the point light of the built-in 'floor' scene to a Mitsuba "
        "(or diffshade) render: alone, and together with kd (then c + l + q is held at its start).",
    )
    p.add_argument("--out", default=os.path.join("out", "fits", NAME), metavar="DIR", help="output folder (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="64 x 64 pixels (for tests)")
    p.add_argument("--target", choices=("mitsuba", "diffshade"), default="mitsuba", help="who renders the target (default: mitsuba)")
    p.add_argument("--size", type=positive_int_arg, default=None, metavar="N", help="film N x N pixels (default 128; 64 with --quick)")
    p.add_argument("--spp", type=positive_int_arg, default=256, help="Mitsuba samples per pixel per pass (default: 256)")
    p.add_argument("--supersample", type=positive_int_arg, default=SUPERSAMPLE, metavar="S",
                   help=f"diffshade's S x S samples per pixel (default: {SUPERSAMPLE})")
    return p


def _with(scene, attenuation, kd=None):
    """``scene`` with its light's attenuation replaced (and the floor's kd, if given)."""
    p = scene.params
    light = p.lights[0]
    lights = (ds.PointLight(position=light.position, intensity=light.intensity, attenuation=ds.Attenuation(*attenuation)),)
    materials = p.materials if kd is None else (ds.lambertian(kd),)
    return scene.with_params(p._replace(lights=lights, materials=materials))


def _rel(a, b) -> np.ndarray:
    a, b = np.atleast_1d(np.asarray(a, float)), np.atleast_1d(np.asarray(b, float))
    return np.abs(a - b) / np.abs(b)


def _target(args, truth_scene, mask):
    """The target image, one Mitsuba render's noise (None for diffshade's), a description and the seconds."""
    t0 = time.perf_counter()
    noise_rms = None
    if args.target == "mitsuba":
        # Mitsuba on first use (it costs seconds, and a diffshade target does not need it);
        # importing diffshade.mitsuba registers the attenuated_point emitter with Mitsuba
        import diffshade.mitsuba  # noqa: F401

        target = ds.mitsuba.reference(truth_scene, spp=args.spp, seed=0)
        second = ds.mitsuba.reference(truth_scene, spp=args.spp, seed=1)
        # one render's noise per pixel and channel: the difference of two has twice its variance
        noise_rms = float(np.sqrt(np.mean((target - second)[mask] ** 2)) / math.sqrt(2.0))
        what = f"Mitsuba (attenuated_point, {args.spp} spp, box filter)"
    else:
        target = np.asarray(ds.render(truth_scene, supersample=args.supersample), np.float64)
        what = f"diffshade ({args.supersample}x{args.supersample} samples per pixel, noise-free)"
    return target, noise_rms, what, time.perf_counter() - t0


def _figures(out, target, fitted_image, mask, what, alone, both, S, worst, reference_both, reference_alone) -> None:
    """residuals.png (the kd fit), convergence.png (the kd fit) and convergence_alone.png in ``out``."""
    fitplots.residual_figure(
        target, fitted_image, os.path.join(out, "residuals.png"), masks=mask,
        titles=[f"target: {what.split(' (')[0]}"],
        title=f"{NAME}: kd and (c, l, q) with c + l + q = {S:g}; largest error {worst:.2%}",
    )
    fitplots.convergence_figure(both, os.path.join(out, "convergence.png"), reference=reference_both)
    fitplots.convergence_figure(alone, os.path.join(out, "convergence_alone.png"), reference=reference_alone)


def main(argv=None) -> dict:
    """Run both fits; print and write the results. Returns truth, fitted, stderr, errors, seconds per fit."""
    args = _parser().parse_args(argv)
    size = args.size or (64 if args.quick else 128)

    jax.config.update("jax_enable_x64", True)  # the 1e-6 recovery of synthetic targets is a float64 claim

    os.makedirs(args.out, exist_ok=True)
    truth_scene = ds.scenes.builtin("floor", width=size, height=size)
    light = truth_scene.lights[0]
    att = light.attenuation
    true_att = np.array([float(att.c), float(att.l), float(att.q)])
    true_kd = np.asarray(truth_scene.shapes[0].material.kd, float)
    mask = metrics.scene_interior_mask(truth_scene)

    target, noise_rms, what, render_s = _target(args, truth_scene, mask)
    print(
        f"{NAME}: the built-in 'floor', {size}x{size}, point light at {np.asarray(light.position).tolist()} with "
        f"(c, l, q) = {true_att.tolist()}, kd = {true_kd[0]:g}; target by {what} in {render_s:.2f} s; "
        f"{int(mask.sum())} interior pixels, supersample {args.supersample}",
        flush=True,
    )

    # ---- 1. c, l, q alone: all three determined (kd and the intensity are known)
    alone = ds.fit(_with(truth_scene, START_ATTENUATION), target, ["attenuation"], mask=mask, supersample=args.supersample)
    fa, sa = np.asarray(alone.params["attenuation"]), np.asarray(alone.stderr["attenuation"])
    err_alone = _rel(fa, true_att)
    print(f"\n1. c, l, q alone from {START_ATTENUATION} (kd held at {true_kd[0]:g}): "
          f"{'converged' if alone.converged else 'NOT converged'} in {alone.iterations} steps, {alone.seconds['total']:.2f} s")
    print(f"   {'':<3} {'true':>7} {'fitted':>10} {'stderr':>9} {'rel. err':>9}")
    for k, name in enumerate("clq"):
        print(f"   {name:<3} {true_att[k]:>7.4g} {fa[k]:>10.6g} {sa[k]:>9.2g} {err_alone[k]:>9.2e}")

    # ---- 2. kd with c, l, q: the scale is held, the shape and kd are fitted
    both = ds.fit(
        _with(truth_scene, START_ATTENUATION, kd=START_KD), target, ["kd", "attenuation"], mask=mask,
        supersample=args.supersample, bounds={"kd": (0.0, math.inf)},
    )
    fb, sb = np.asarray(both.params["attenuation"]), np.asarray(both.stderr["attenuation"])
    kd, kd_se = np.asarray(both.params["kd"]), np.asarray(both.stderr["kd"])
    S, S_true = float(np.sum(START_ATTENUATION)), float(true_att.sum())
    shape, true_shape = fb / fb.sum(), true_att / S_true
    kd_expected = true_kd * S / S_true  # the scale S / S_true goes into kd
    err_shape, err_kd = _rel(shape, true_shape), _rel(kd, kd_expected)
    print(f"\n2. kd and c, l, q from kd = {START_KD}, {START_ATTENUATION}: "
          f"{'converged' if both.converged else 'NOT converged'} in {both.iterations} steps, {both.seconds['total']:.2f} s")
    for c in both.conventions:
        print(f"   convention: {c}")
    print(f"   so the fall-off's shape (c, l, q) / (c + l + q) is compared with the truth's, and kd with "
          f"kd_true * S / S_true = {true_kd[0]:g} * {S:g} / {S_true:g} = {kd_expected[0]:.6g}")
    print(f"   {'':<9} {'true':>9} {'fitted':>10} {'stderr':>9} {'rel. err':>9}")
    for k, name in enumerate("clq"):
        print(f"   {name + ' / sum':<9} {true_shape[k]:>9.4g} {shape[k]:>10.6g} {sb[k] / S:>9.2g} {err_shape[k]:>9.2e}")
    for k, ch in enumerate("rgb"):
        print(f"   {'kd[' + ch + ']':<9} {kd_expected[k]:>9.4g} {kd[k]:>10.6g} {kd_se[k]:>9.2g} {err_kd[k]:>9.2e}")
    print(f"   c + l + q = {fb.sum():.12g} (held at S = {S:g})")

    worst = max(float(err_alone.max()), float(err_shape.max()), float(err_kd.max()))
    fitted_image = np.asarray(ds.render(both.scene, supersample=args.supersample), np.float64)
    residual_rms = float(np.sqrt(np.mean((fitted_image - target)[mask] ** 2)))
    if args.target == "mitsuba":
        print(f"\nlargest relative error {worst:.2%} ({'within' if worst <= TOLERANCE else 'NOT within'} {TOLERANCE:.0%}); "
              f"Mitsuba's noise per render {noise_rms:.3g}, the kd fit's residual {residual_rms:.3g} "
              f"(ratio {residual_rms / noise_rms:.3f})")
    else:
        print(f"\nlargest relative error {worst:.2e} (noise-free target: float64 rounding expected)")

    _figures(args.out, target, fitted_image, mask, what, alone, both, S, worst,
             {"kd": kd_expected, "attenuation": true_shape * S}, {"attenuation": true_att})

    data = {
        "alone": alone.as_dict(),
        "with_kd": both.as_dict(),
        "truth": {"attenuation": true_att, "kd": true_kd, "intensity": np.asarray(light.intensity, float)},
        "start": {"attenuation": list(START_ATTENUATION), "kd": START_KD},
        "errors": {
            "alone": {"attenuation": err_alone},
            "with_kd": {"shape": err_shape, "kd_scaled": err_kd},
        },
        "expected_kd": kd_expected,
        "size": size,
        "supersample": args.supersample,
        "target": {"renderer": args.target, "spp": args.spp if args.target == "mitsuba" else None, "seconds": render_s},
        "noise": {"render_rms": noise_rms, "residual_rms": residual_rms},
        "mask": {"kind": "interior", "pixels": int(mask.sum())},
    }
    write_json(os.path.join(args.out, "fit.json"), data)
    print(f"wrote fit.json, residuals.png, convergence.png, convergence_alone.png in {args.out}")
    return {
        "truth": {"attenuation": true_att, "kd": true_kd, "shape": true_shape, "kd_expected": kd_expected},
        "fitted": {"alone": dict(alone.params), "with_kd": dict(both.params), "shape": shape},
        "stderr": {"alone": dict(alone.stderr), "with_kd": dict(both.stderr)},
        "errors": {"alone": err_alone, "shape": err_shape, "kd": err_kd},
        "seconds": {"alone": dict(alone.seconds), "with_kd": dict(both.seconds), "render": render_s},
        "converged": {"alone": alone.converged, "with_kd": both.converged},
        "conventions": list(both.conventions),
        "held_sum": float(fb.sum()),
        "noise_rms": noise_rms,
        "residual_rms": residual_rms,
    }


if __name__ == "__main__":
    main(sys.argv[1:])
    sys.exit(0)
