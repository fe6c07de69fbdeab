#!/usr/bin/env python
"""What Mitsuba's samples per pixel and diffshade's area-light samples buy, and what they cost.

Two accuracy-vs-time studies (DESIGN.md: every knob measured against a reference,
side by side with its wall time):

1. **Mitsuba spp vs diffshade.** The scene: a classic-Phong unit sphere
   (k_d = (0.5, 0.3, 0.2), k_s = 0.4, n = 30) under one point light, 128 x 128,
   written as a Mitsuba dict with Mitsuba's *analytic* ``sphere``. The truth is
   independent of both renderers' sampling: the same local model on the exact
   ray/sphere G-buffer (``sphere_gbuffer``), supersampled 8 x 8 and box-filtered,
   i.e. the pixel-area mean a box-filtered Mitsuba render converges to. Rows:
   Mitsuba (``llvm_ad_rgb``, ``direct``, one emitter sample per spp) at
   spp = 1 ... 4096, and diffshade (``diffshade.load`` of the dict: a level-5
   icosphere, Phong shading) at supersampling 1 and 2. Error: relative RMSE on
   interior pixels (metrics.py). Time: wall seconds of one render, warm
   (Mitsuba's kernel compilation and diffshade's JIT in a separate column).
   ``spp_to_match`` interpolates, on the log-log line of Mitsuba's error
   (noise ~ spp^-1/2), the spp at which Mitsuba reaches diffshade's error.

2. **The area-light samples knob.** A square area light above a floor with a
   small square occluder between (a penumbra and an umbra), 96 x 96, diffuse.
   diffshade's stratified k x k samples (1 ... 1024) against a Mitsuba render of
   the same dict at 4096 spp (MIS, box filter) whose own noise is reported
   (two seeds), and against which Mitsuba's spp rows are also measured. diffshade
   is supersampled 2 x 2 here (its shadow edges are then resolved like Mitsuba's
   box filter). Time: the geometry stage (shadow rays: grows with the samples)
   and the warm shading call, separately.

Usage:
    python benchmarks/mitsuba_spp.py            # ~3 min on 2 cores
    python benchmarks/mitsuba_spp.py --quick    # smaller films and spp ranges (< 1 min)

Writes ``benchmarks/results/mitsuba_spp.json`` (``mitsuba_spp_quick.json`` with --quick).
"""

from __future__ import annotations

import dataclasses
import math
import sys
import time
from pathlib import Path

import numpy as np

import jax

jax.config.update("jax_enable_x64", True)

import mitsuba as mi  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.render import Film  # noqa: E402
import diffshade.mitsuba  # noqa: E402,F401  (registers the phong plugin)
from diffshade.io.metrics import image_errors, interior_mask, scene_interior_mask  # noqa: E402
from diffshade.visibility import sphere_gbuffer  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, arguments, machine_info, time_call, time_once, write_json  # noqa: E402

#: The sources whose change could change these figures (recorded and hashed in the JSON).
MEASURES = (*RENDER_PIPELINE, "diffshade/mitsuba", "diffshade/io")

VARIANT = "llvm_ad_rgb"


def log(msg):
    print(msg, flush=True)


def T(matrix):
    return mi.ScalarTransform4f(np.asarray(matrix, dtype=np.float64).tolist())


def rgb(v):
    return {"type": "rgb", "value": list(map(float, np.broadcast_to(v, 3)))}


def sensor(size, origin, target, fov):
    return {
        "type": "perspective",
        "fov": fov,
        "to_world": T(ds.geometry.look_at_matrix(origin, target, (0.0, 1.0, 0.0))),
        "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}},
    }


def mitsuba_timed(d, spp, seed=0):
    """(image, seconds) of a warm Mitsuba render of ``d`` (one emitter: no passes needed).

    The render is done twice with the same seed: Dr.Jit compiles a kernel per
    sample count, so the first call of each spp includes compilation; the second
    is what is timed.
    """
    scene = mi.load_dict(d)
    np.asarray(mi.render(scene, spp=spp, seed=seed))  # evaluated here: Dr.Jit is lazy
    t0 = time.perf_counter()
    image = np.asarray(mi.render(scene, spp=spp, seed=seed), dtype=np.float64)[..., :3]
    return image, time.perf_counter() - t0


def diffshade_timed(scene, supersample, repeats):
    """(image, times): the geometry stage once, then ``time_call`` of the shading stage (seconds)."""
    renderer, geometry_s = time_once(ds.prepare, scene, supersample=supersample)
    t = time_call(renderer, scene.params, repeats=repeats)
    image = np.asarray(renderer(scene.params))
    shade_s = t["median_ms"] / 1e3
    return image, {"geometry_s": geometry_s, "shade_s": shade_s, "compile_s": t["first_call_ms"] / 1e3 - shade_s}


def spp_to_match(rows, target):
    """spp where the log-log line through Mitsuba's (spp, error) rows crosses ``target``."""
    spp = np.array([r["spp"] for r in rows], dtype=float)
    err = np.array([r["rel_rmse"] for r in rows])
    slope, icept = np.polyfit(np.log(spp), np.log(err), 1)
    return float(np.exp((math.log(target) - icept) / slope)), float(slope)


def sphere_study(size, spps):
    d = {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": sensor(size, (0.0, 0.0, 4.0), (0.0, 0.0, 0.0), 40.0),
        "ball": {"type": "sphere", "bsdf": {"type": "phong", "diffuse_reflectance": rgb((0.5, 0.3, 0.2)),
                                            "specular_reflectance": rgb(0.4), "exponent": 30.0}},
        "light": {"type": "point", "position": [3.0, 4.0, 5.0], "intensity": rgb(100.0)},
    }
    scene = ds.load(d)
    renderer = ds.prepare(scene)
    exact = dataclasses.replace(
        renderer, gbuffer=sphere_gbuffer(scene.camera, supersample=8),
        film=Film.whole(renderer.film.rfilter, 8, scene.camera.height, scene.camera.width),
    )
    truth = np.asarray(exact(scene.params))
    mask = interior_mask(renderer.gbuffer) & interior_mask(sphere_gbuffer(scene.camera))

    rows_ds = []
    for s in (1, 2):
        image, t = diffshade_timed(scene, s, repeats=5)
        e = image_errors(image, truth, mask)
        rows_ds.append({"supersample": s, "rel_rmse": e.rel_rmse, "median_rel": e.median_rel, **t,
                        "total_s": t["geometry_s"] + t["shade_s"]})
        log(f"  diffshade s={s}: rel RMSE {e.rel_rmse:.2e}, geometry {t['geometry_s']:.3f} s, shading {t['shade_s'] * 1e3:.2f} ms")

    mi.set_variant(VARIANT)
    t0 = time.perf_counter()
    np.asarray(mi.render(mi.load_dict(d), spp=1))  # the first render in the process: kernel compilation
    first = time.perf_counter() - t0
    rows_mi = []
    for spp in spps:
        image, secs = mitsuba_timed(d, spp, seed=spp)
        e = image_errors(image, truth, mask)
        rows_mi.append({"spp": spp, "rel_rmse": e.rel_rmse, "median_rel": e.median_rel, "seconds": secs})
        log(f"  Mitsuba spp={spp}: rel RMSE {e.rel_rmse:.2e}, {secs:.3f} s")
    noisy = [r for r in rows_mi if r["spp"] <= 256]  # the noise-dominated regime (no bias floor yet)
    match, slope = spp_to_match(noisy, rows_ds[0]["rel_rmse"])
    seconds_per_spp = rows_mi[-1]["seconds"] / rows_mi[-1]["spp"]
    return {
        "size": size,
        "truth": "local model on sphere_gbuffer (exact ray/sphere), 8x8 supersampled, box filter",
        "interior_pixels": int(mask.sum()),
        "diffshade": rows_ds,
        "mitsuba": rows_mi,
        "mitsuba_first_render_s": first,
        "mitsuba_slope": slope,
        "spp_to_match": match,
        "seconds_to_match": match * seconds_per_spp,
    }


def area_scene(size):
    floor = ds.geometry.translate((0, -1, 0)) @ ds.geometry.rotate((1, 0, 0), -90) @ ds.geometry.scale(3.0)
    return {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 1},
        "sensor": sensor(size, (0.0, 3.0, 4.0), (0.0, -1.0, 0.0), 45.0),
        "floor": {"type": "rectangle", "to_world": T(floor), "bsdf": {"type": "diffuse", "reflectance": rgb(0.6)}},
        "blocker": {"type": "rectangle",
                    "to_world": T(ds.geometry.translate((0.2, 0.0, 0.0)) @ ds.geometry.rotate((1, 0, 0), -90)
                                  @ ds.geometry.scale(0.35)),
                    "bsdf": {"type": "diffuse", "reflectance": rgb(0.3)}},
        "lamp": {"type": "rectangle",
                 "to_world": T(ds.geometry.translate((0.0, 1.5, 0.0)) @ ds.geometry.rotate((1, 0, 0), 90)
                               @ ds.geometry.scale(0.6)),
                 "bsdf": {"type": "diffuse", "reflectance": rgb(0.0)},
                 "emitter": {"type": "area", "radiance": rgb(8.0)}},
    }


def area_study(size, sample_counts, ref_spp, spps):
    d = area_scene(size)
    mi.set_variant(VARIANT)
    mitsuba_timed(d, 1)
    ref_a, ref_secs = mitsuba_timed(d, ref_spp, seed=1)
    ref_b, _ = mitsuba_timed(d, ref_spp, seed=2)
    base = ds.load(d)
    mask = scene_interior_mask(base)
    noise = image_errors(ref_a, ref_a, mask, reference2=ref_b).noise_rel_rmse
    truth = 0.5 * (ref_a + ref_b)
    log(f"  Mitsuba reference: 2 x {ref_spp} spp, {ref_secs:.2f} s each, noise rel RMSE {noise:.2e}")

    rows_ds = []
    for k2 in sample_counts:
        scene = diffshade.mitsuba.load(d, area_samples=k2)
        image, t = diffshade_timed(scene, 2, repeats=3)
        e = image_errors(image, truth, mask)
        rows_ds.append({"samples": k2, "rel_rmse": e.rel_rmse, "median_rel": e.median_rel, **t})
        log(f"  diffshade samples={k2}: rel RMSE {e.rel_rmse:.2e}, geometry {t['geometry_s']:.2f} s, shading {t['shade_s'] * 1e3:.1f} ms")

    rows_mi = []
    for spp in spps:
        image, secs = mitsuba_timed(d, spp, seed=100 + spp)
        e = image_errors(image, truth, mask)
        rows_mi.append({"spp": spp, "rel_rmse": e.rel_rmse, "median_rel": e.median_rel, "seconds": secs})
        log(f"  Mitsuba spp={spp}: rel RMSE {e.rel_rmse:.2e}, {secs:.3f} s")
    return {
        "size": size,
        "reference": f"Mitsuba {VARIANT} direct (MIS), mean of 2 x {ref_spp} spp",
        "reference_noise_rel_rmse": noise,
        "reference_seconds": ref_secs,
        "interior_pixels": int(mask.sum()),
        "diffshade_supersample": 2,
        "diffshade": rows_ds,
        "mitsuba": rows_mi,
    }


def main(argv=None):
    ap = arguments(__doc__)
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    if args.quick:
        sphere = dict(size=64, spps=(1, 4, 16, 64, 256))
        area = dict(size=48, sample_counts=(1, 4, 16, 64), ref_spp=1024, spps=(4, 16, 64))
    else:
        sphere = dict(size=128, spps=(1, 4, 16, 64, 256, 1024, 4096))
        area = dict(size=96, sample_counts=(1, 4, 16, 64, 256, 1024), ref_spp=4096, spps=(4, 16, 64, 256, 1024))
    log("== Mitsuba spp vs diffshade: Phong sphere, point light ==")
    sphere_res = sphere_study(**sphere)
    log(f"  Mitsuba needs ~{sphere_res['spp_to_match']:.0f} spp ({sphere_res['seconds_to_match']:.2f} s) "
        f"to reach diffshade's error (slope {sphere_res['mitsuba_slope']:.2f})")
    log("== area-light samples: soft shadows ==")
    area_res = area_study(**area)
    out = Path(args.out) / ("mitsuba_spp_quick.json" if args.quick else "mitsuba_spp.json")
    write_json(out, {
        "machine": machine_info(),
        "mitsuba": mi.__version__,
        "variant": VARIANT,
        "sphere": sphere_res,
        "area": area_res,
        "wall_s": time.perf_counter() - t_start,
    }, script=__file__, measures=MEASURES)
    log(f"wrote {out} ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
