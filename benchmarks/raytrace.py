#!/usr/bin/env python
"""Whitted ray tracing: what the ray depth, the branch cutoff and the back-end cost and buy, and what a fit of ior costs.

The scene is the built-in ``whitted`` (six objects, two point lights: a glass
ball, a glass block that totally reflects inside, a mirror ball, a floor, a
box, a transparent sheet) at 96 x 72, one sample per pixel (the knobs here are
the tree's; the pixel integral is the raster's film, measured elsewhere).

Error measure: relative RMSE over the covered pixels (``metrics.relative_rmse``
with the tree's own reference: depth ``REFERENCE_DEPTH`` with no cutoff, which
the deeper rows converge to; what is left at that depth is bounded by its
``cut``), and ``cut``: the largest share of a pixel's radiance, relative to the
brightest ray, that the depth and cutoff leave out (``RayTracer.cut_bound``: a
bound, not the error).

Times (wall seconds, shared 2-core machine): ``trace_s`` the geometry stage
(the tree, with its shadow rays), ``first_s`` the first call (compilation
included), ``warm_ms`` the median of later calls (``common.time_call``).

Sweeps:

1. **depth**: 0 ... ``REFERENCE_DEPTH`` at the default cutoff;
2. **cutoff**: Hall and Greenberg's adaptive depth at depth 8: the cutoffs
   ``CUTOFFS``, with the nodes traced;
3. **backend**: the JAX and Mitsuba back-ends of the ray queries for the tree
   at the default depth: trace time, and the two images' difference (Mitsuba
   casts in float32);
4. **fit**: ``fit(method="raytrace")`` of a glass ball's ``ior`` from a
   diffshade render at 1.5, starting at 1.4, 32 x 24: the re-traces (the
   tree traced again at an optimum), ``|ior - 1.5|`` and the seconds;
5. **bundles**: the ray bundles from the lights (``bundles=``, rays per light,
   and ``bundle_width=``, the kernel's radius) on a plane mirror beside a
   floor under a point light, 48 x 48, where the light the mirror reflects onto
   the floor is exactly what the light's mirror image sends (rendered by the
   rasterizer, no mirror): the error is the relative RMSE of the bundles' light
   (the image with them minus the image without) over the floor's pixels
   ``BUNDLE_MARGIN`` clear of the mirror, and its mean bias; ``trace_s`` is
   ``prepare`` with its bundles, ``warm_ms`` a call. And the cost of the
   default bundles on ``whitted``.

Usage:
    python benchmarks/raytrace.py            # ~2 min on 2 cores
    python benchmarks/raytrace.py --quick    # 48 x 36, fewer depths

Writes ``benchmarks/results/raytrace.json``; ``benchmarks/report.py`` makes its tables.

Neighbours: common.py (timing, JSON), diffshade/raytrace/ (what is measured),
tests/test_raytrace_mitsuba.py (the agreement with Mitsuba).
"""

from __future__ import annotations

import time
import warnings
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from common import RENDER_PIPELINE, arguments, machine_info, time_call, write_json  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade import raytrace  # noqa: E402

MEASURES = (*RENDER_PIPELINE, "diffshade/raytrace", "diffshade/fit")

#: The depth of the reference tree (cutoff 0).
REFERENCE_DEPTH = 12
DEPTHS = (0, 1, 2, 3, 4, 5, 6, 8)
CUTOFFS = (1e-1, 1e-2, 1e-3, 1e-4, 0.0)
CUTOFF_DEPTH = 8


def log(msg):
    print(msg, flush=True)


def covered_rmse(image, reference, covered):
    d = (np.asarray(image) - reference)[covered]
    return float(np.sqrt(np.mean(d**2)) / np.sqrt(np.mean(reference[covered] ** 2)))


def one(scene, **options):
    """``(row, image)``: the tree traced, its fold compiled and timed."""
    t0 = time.perf_counter()
    tracer = raytrace.prepare(scene, dtype=jnp.float64, **options)
    trace_s = time.perf_counter() - t0
    timing = time_call(lambda: tracer(scene.params), repeats=5)
    image = np.asarray(tracer(scene.params))
    return {"trace_s": trace_s, "first_s": timing["first_call_ms"] / 1e3, "warm_ms": timing["median_ms"],
            "cut": tracer.cut_bound, "cut_rms": tracer.cut_rms, "bundle_width": tracer.bundle_width}, image


def node_count(scene, **options):
    tree = raytrace.trace_tree(scene, **options)
    return int(sum(lv.parent.shape[0] for lv in tree.levels))


def main(argv=None):
    ap = arguments(__doc__, "48 x 36, fewer depths")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    size = (48, 36) if args.quick else (96, 72)
    depths = (0, 1, 2, 4) if args.quick else DEPTHS
    scene = ds.scenes.builtin("whitted", width=size[0], height=size[1])
    config = {"scene": "whitted", "size": size, "reference_depth": REFERENCE_DEPTH, "cutoff_depth": CUTOFF_DEPTH,
              "default_depth": raytrace.DEFAULT_DEPTH, "default_cutoff": raytrace.DEFAULT_CUTOFF,
              "default_bundles": raytrace.DEFAULT_BUNDLES}
    with warnings.catch_warnings():  # the depth's "leave out" warning is what the sweep measures (``cut``)
        warnings.filterwarnings("ignore", message=".*leave out.*")
        rows = sweeps(scene, size, depths, config, args.quick)
    out = Path(args.out) / ("raytrace_quick.json" if args.quick else "raytrace.json")
    write_json(out, {"machine": machine_info(), "config": config, **rows, "wall_s": time.perf_counter() - t_start},
               script=__file__, measures=MEASURES)
    log(f"wrote {out} ({time.perf_counter() - t_start:.0f} s)")


def sweeps(scene, size, depths, config, quick) -> dict:
    log(f"== ray tracing: {config} ==")
    ref_row, reference = one(scene, depth=REFERENCE_DEPTH, cutoff=0.0)
    covered = np.asarray(raytrace.prepare(scene, depth=0).covered).reshape(size[1], size[0])
    log(f"reference: depth {REFERENCE_DEPTH}, cut {ref_row['cut']:.3g}, trace {ref_row['trace_s']:.1f} s")

    depth_rows = []
    for depth in depths:
        row, image = one(scene, depth=depth)
        row.update(depth=depth, rel_rmse=covered_rmse(image, reference, covered),
                   nodes=node_count(scene, depth=depth))
        depth_rows.append(row)
        log(f"depth {depth}: {row}")

    cutoff_rows = []
    for cutoff in CUTOFFS:
        row, image = one(scene, depth=CUTOFF_DEPTH, cutoff=cutoff)
        row.update(cutoff=cutoff, rel_rmse=covered_rmse(image, reference, covered),
                   nodes=node_count(scene, depth=CUTOFF_DEPTH, cutoff=cutoff))
        cutoff_rows.append(row)
        log(f"cutoff {cutoff}: {row}")

    backend_rows, images = [], {}
    for backend in ("jax", "mitsuba"):
        row, images[backend] = one(scene, backend=backend)
        row.update(backend=backend)
        backend_rows.append(row)
        log(f"backend {backend}: {row}")
    backend_diff = covered_rmse(images["mitsuba"], images["jax"], covered)

    fit_row = fit_ior(quick=quick)
    log(f"fit: {fit_row}")
    bundle_rows = bundle_sweep(quick)
    whitted = {}
    for rays in (0, raytrace.DEFAULT_BUNDLES):
        whitted[str(rays)], _ = one(scene, bundles=rays)
        log(f"whitted with bundles={rays}: {whitted[str(rays)]}")
    return {"reference": ref_row, "depth": depth_rows, "cutoff": cutoff_rows, "backend": backend_rows,
            "backend_rel_diff": backend_diff, "fit": fit_row, "bundles": bundle_rows, "whitted_bundles": whitted}


#: The bundles' sweep: rays per light, and kernel widths (None: the default, from the rays' density).
BUNDLE_RAYS = (4096, 16384, 65536, 262144)
BUNDLE_WIDTHS = (None, 0.05, 0.1, 0.2)
#: Floor pixels this far (scene units) from the mirror's foot are compared (a kernel there reaches past the floor's corner).
BUNDLE_MARGIN = 0.3


def mirror_floor(res, with_mirror=True, image=False):
    """A floor (z = 0, kd 0.5) and a mirror (x = 1, kr 0.8) under a point light; or, ``image``, the floor alone under
    the light's mirror image (intensity 0.8, at x = 2): the closed form of what the mirror reflects."""
    g = ds.geometry
    floor = ds.Shape(g.rectangle(g.scale(4.0)), ds.Phong(kd=0.5, ks=0.0, ka=0.0), name="floor")
    mirror = ds.Shape(g.rectangle(g.translate((1.0, 0.0, 3.0)) @ g.rotate((0.0, 1.0, 0.0), -90.0) @ g.scale((3.0, 3.0, 1.0))),
                      ds.Phong(kd=0.0, ks=0.0, ka=0.0, kr=0.8), name="mirror")
    cam = ds.Camera.look_at((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0), fov=40.0, width=res, height=res)
    light = ds.PointLight((2.0, 0.0, 1.0), intensity=0.8) if image else ds.PointLight((0.0, 0.0, 1.0), intensity=1.0)
    return ds.Scene(cam, [floor, mirror] if with_mirror else [floor], lights=[light])


def bundle_sweep(quick: bool) -> list:
    res = 48
    scene = mirror_floor(res)
    plain = np.asarray(raytrace.prepare(scene, dtype=jnp.float64)(scene.params))
    reference = np.asarray(ds.render(mirror_floor(res, with_mirror=False, image=True), supersample=1, dtype=jnp.float64))
    o, d = scene.camera.rays(np.float64)
    d = d.reshape(res, res, 3)
    x = np.asarray(o)[0] + (-np.asarray(o)[2] / d[..., 2]) * d[..., 0]
    inside = np.broadcast_to((x < 1.0 - BUNDLE_MARGIN)[..., None], reference.shape)
    rows = []
    for rays in BUNDLE_RAYS[:2] if quick else BUNDLE_RAYS:
        for width in BUNDLE_WIDTHS:
            row, image = one(scene, bundles=rays, bundle_width=width)
            err = (image - plain - reference)[inside]
            row.update(rays=rays, width=width, width_used=row["bundle_width"],
                       rel_rmse=float(np.sqrt(np.mean(err**2) / np.mean(reference[inside] ** 2))),
                       bias=float(err.mean() / reference[inside].mean()))
            rows.append(row)
            log(f"bundles {rays}, width {width}: {row}")
    return rows


def glass_ball(ior, width, height):
    """A glass ball over a lit floor before a blue wall (``tests/test_raytrace_fit.py``'s scene)."""
    g = ds.geometry
    glass = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=ior, fresnel=True)
    floor = g.rectangle(g.translate((0, -1, 0)) @ g.rotate((1, 0, 0), -90) @ g.scale(4))
    wall = g.rectangle(g.translate((0, 0, -3)) @ g.scale(4))
    cam = ds.Camera.look_at((0, 0.3, 4), (0, -0.2, 0), (0, 1, 0), fov=30, width=width, height=height)
    return ds.Scene(cam, [ds.Shape(g.icosphere((0, 0, 0), 0.8, level=2), glass, "ball", sphere=(np.zeros(3), 0.8)),
                          ds.Shape(floor, ds.lambertian(0.7), "floor"), ds.Shape(wall, ds.lambertian((0.3, 0.5, 0.8)), "wall")],
                    [ds.PointLight((2, 3, 2), intensity=10.0)], ambient=ds.AmbientLight(0.05))


def fit_ior(quick: bool) -> dict:
    width, height = (16, 12) if quick else (32, 24)
    truth = glass_ball(1.5, width, height)
    target = np.asarray(raytrace.prepare(truth, depth=3, dtype=jnp.float64)(truth.params))
    t0 = time.perf_counter()
    result = ds.fit(glass_ball(1.4, width, height), target, ["ball.ior"], method="raytrace", method_options={"depth": 3},
                    dtype=jnp.float64)
    return {"size": (width, height), "start": 1.4, "truth": 1.5, "ior": float(result.params["ball.ior"]),
            "error": abs(float(result.params["ball.ior"]) - 1.5), "retraces": result.retraces, "iterations": result.iterations,
            "seconds": time.perf_counter() - t0}


if __name__ == "__main__":
    main()
