#!/usr/bin/env python
"""The film's reconstruction filter: what modelling it buys against Mitsuba, and what it costs.

For each of Mitsuba's ``box``, ``tent`` and ``gaussian`` films (their default
sizes), one scene dict is rendered by Mitsuba (the reference: ``llvm_ad_rgb``,
``direct``, two seeds, whose difference is its noise) and by diffshade after
``ds.load`` of the same dict:

- **modelled**: the camera's filter, as a default ``ds.render`` applies it;
- **box model**: ``rfilter="box"``, the cheap mode (each pixel its own samples).

at supersampling 1 to 4. The scene: a classic-Phong sphere (k_s = 0.4, n = 30)
on a diffuse floor under one point light, 96 x 96, so the image has a
highlight, a silhouette and a hard shadow edge. Error: relative RMSE on interior
pixels (``metrics.scene_interior_mask``: silhouettes left out, shadow edges
kept). Time: a warm call of the whole-image renderer, and of the renderer a fit
uses (``at_pixels`` of the interior pixels), with the samples it shades per
fitted pixel (a wider filter reads its neighbours' samples too).

Usage:
    python benchmarks/film.py            # ~1 min on 2 cores
    python benchmarks/film.py --quick    # 48 x 48, fewer spp (< 30 s)

Writes ``benchmarks/results/film.json`` (``film_quick.json`` with --quick).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

import jax

jax.config.update("jax_enable_x64", True)

import mitsuba as mi  # noqa: E402

import diffshade as ds  # noqa: E402
import diffshade.mitsuba  # noqa: E402,F401  (registers the phong plugin)
from diffshade.io.metrics import image_errors, scene_interior_mask  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, arguments, machine_info, time_call, write_json  # noqa: E402

#: The sources whose change could change these figures (recorded and hashed in the JSON).
MEASURES = (*RENDER_PIPELINE, "diffshade/mitsuba", "diffshade/io")

VARIANT = "llvm_ad_rgb"
FILTERS = ("box", "tent", "gaussian")


def log(msg):
    print(msg, flush=True)


def scene_dict(size, rfilter):
    T = lambda m: mi.ScalarTransform4f(np.asarray(m, float).tolist())  # noqa: E731
    rgb = lambda v: {"type": "rgb", "value": list(map(float, np.broadcast_to(v, 3)))}  # noqa: E731
    return {
        "type": "scene",
        "integrator": {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0},
        "sensor": {"type": "perspective", "fov": 40.0,
                   "to_world": T(ds.geometry.look_at_matrix((0.0, 1.5, 4.5), (0.0, -0.2, 0.0), (0.0, 1.0, 0.0))),
                   "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": rfilter}}},
        "ball": {"type": "sphere", "bsdf": {"type": "phong", "diffuse_reflectance": rgb((0.5, 0.3, 0.2)),
                                            "specular_reflectance": rgb(0.4), "exponent": 30.0}},
        "floor": {"type": "rectangle", "bsdf": {"type": "diffuse", "reflectance": rgb(0.6)},
                  "to_world": T(ds.geometry.translate((0.0, -1.0, 0.0)) @ ds.geometry.rotate((1.0, 0.0, 0.0), -90.0)
                                @ ds.geometry.scale(3.0))},
        "light": {"type": "point", "position": [2.0, 4.0, 2.5], "intensity": rgb(60.0)},
    }


def study(size, spp, supersamples, repeats):
    rows = []
    for kind in FILTERS:
        d = scene_dict(size, kind)
        t0 = time.perf_counter()
        a, b = (np.asarray(mi.render(mi.load_dict(d), spp=spp, seed=k), np.float64)[..., :3] for k in (0, 1))
        mitsuba_s = (time.perf_counter() - t0) / 2
        scene = ds.load(d)
        mask = scene_interior_mask(scene)
        idx = np.flatnonzero(mask)
        for model in ("modelled", "box model"):
            rfilter = None if model == "modelled" else "box"
            for s in supersamples:
                renderer = ds.prepare(scene, supersample=s, rfilter=rfilter)
                e = image_errors(np.asarray(renderer(scene.params)), a, mask, b)
                fitted = renderer.at_pixels(idx)
                row = {
                    "filter": kind, "model": model, "supersample": s,
                    "rel_rmse": e.rel_rmse, "noise_rel_rmse": e.noise_rel_rmse, "median_rel": e.median_rel,
                    "render": time_call(renderer, scene.params, repeats=repeats),
                    "fitted_pixels": int(idx.size),
                    "samples_per_fitted_pixel": float(np.prod(fitted.gbuffer.shape)) / idx.size,
                    "fitted_render": time_call(fitted, scene.params, repeats=repeats),
                }
                rows.append(row)
                log(f"  {kind:8s} {model:9s} s={s}: rel RMSE {e.rel_rmse:.4f} (noise {e.noise_rel_rmse:.4f}), "
                    f"render {row['render']['median_ms']:.1f} ms, fitted {row['fitted_render']['median_ms']:.1f} ms "
                    f"at {row['samples_per_fitted_pixel']:.1f} samples/pixel")
        rows.append({"filter": kind, "mitsuba_seconds_per_render": mitsuba_s, "mitsuba_spp": spp})
    return rows


def main(argv=None):
    ap = arguments(__doc__, "48 x 48, fewer spp")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    config = dict(size=48, spp=256, supersamples=(1, 2), repeats=3) if args.quick else dict(
        size=96, spp=1024, supersamples=(1, 2, 3, 4), repeats=7)
    log(f"== the film: {config} ==")
    rows = study(**config)
    out = Path(args.out) / ("film_quick.json" if args.quick else "film.json")
    write_json(out, {
        "machine": machine_info(),
        "mitsuba": mi.__version__,
        "variant": VARIANT,
        "config": {k: v for k, v in config.items()},
        "rows": [r for r in rows if "model" in r],
        "mitsuba_renders": {r["filter"]: r for r in rows if "model" not in r},
        "wall_s": time.perf_counter() - t_start,
    }, script=__file__, measures=MEASURES)
    log(f"wrote {out} ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
