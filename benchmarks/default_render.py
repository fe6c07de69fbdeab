#!/usr/bin/env python
"""The default render, ``ds.render(ds.load(d))``: its error against Mitsuba, and what its edge refinement costs.

The default render shades one sample per pixel, then ``EDGE_SUPERSAMPLE x
EDGE_SUPERSAMPLE`` at the pixels where that image has an edge
(``diffshade/render/_accuracy.py``). Two studies:

1. **Against Mitsuba.** The scenes of ``tests/test_mitsuba.py``'s
   ``test_a_default_render_matches_mitsuba_within_one_percent``, built by that
   module (``_shadow_case``, ``mitsuba_render``: one emitter per pass, two
   seeds): a Phong sphere over a floor, its shadow hard (point, spot,
   directional light) or soft (a rectangle area light at diffshade's default
   16 samples), under each of Mitsuba's ``box``, ``tent`` and ``gaussian``
   films, 64 x 64: all twelve pairs (the test checks eight of them). Relative RMSE on interior pixels (``metrics.scene_interior_mask``:
   shadow edges kept) of one sample per pixel, of the default, and of 4 x 4
   everywhere; Mitsuba's own noise; the share of pixels refined.
2. **The threshold.** ``EDGE_THRESHOLD``, the knob that decides which pixels
   are refined, swept on the box-film cases: the error against Mitsuba, the
   share of pixels refined and the warm time at each value.
3. **What it costs.** The built-in ``three_lights`` scene (hard shadows of
   three lights on a floor, a highlight) at growing film sizes: warm wall time
   of ``ds.render`` (geometry stage included, compilation excluded: the second
   call) at one sample per pixel, at the default and at 4 x 4, and their
   relative RMSE over covered pixels against diffshade's own 8 x 8 render.

Usage:
    python benchmarks/default_render.py            # ~3 min on 2 cores
    python benchmarks/default_render.py --quick    # box and gaussian films, two sizes

Writes ``benchmarks/results/default_render.json`` (``_quick`` with --quick).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import contextlib
import importlib

import numpy as np

import diffshade as ds  # noqa: E402
from diffshade.io.metrics import image_errors, scene_interior_mask  # noqa: E402
from diffshade.render._accuracy import EDGE_SUPERSAMPLE, EDGE_THRESHOLD, edge_pixels, relative_rmse  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, arguments, machine_info, time_once, write_json  # noqa: E402
from mitsuba_agreement import cases_module, mi  # noqa: E402  (tests/test_mitsuba.py; the suite's x64 setting)

#: The sources whose change could change these figures: the renderer, the loader, the metrics and the cases.
MEASURES = (*RENDER_PIPELINE, "diffshade/mitsuba", "diffshade/io", "tests/test_mitsuba.py")
LIGHTS = ("point", "spot", "directional", "area")
FILTERS = ("box", "tent", "gaussian")
#: The thresholds swept (the default among them).
THRESHOLDS = (0.02, EDGE_THRESHOLD, 0.1, 0.2)
#: The default render's module: its ``edge_pixels`` is what ``render_refining_edges`` calls.
ACCURACY = importlib.import_module("diffshade.render._accuracy")

#: The settings compared: one sample per pixel, the default, ``EDGE_SUPERSAMPLE`` everywhere (``ds.render``'s keywords).
SETTINGS = {"one_sample": {"supersample": 1}, "default": {}, "everywhere": {"supersample": EDGE_SUPERSAMPLE}}


def log(msg):
    print(msg, flush=True)


def refined_share(scene) -> float:
    """The share of the film's pixels the default render shades again (``edge_pixels`` of its one-sample image)."""
    one = np.asarray(ds.render(scene, supersample=1))
    return edge_pixels(one, reach=scene.camera.rfilter.reach).size / (one.shape[0] * one.shape[1])


def _warm_seconds(scene, settings) -> tuple[np.ndarray, float]:
    """``(image, seconds)``: ``ds.render(scene, **settings)`` called twice, the second call timed."""
    ds.render(scene, **settings)
    image, seconds = time_once(ds.render, scene, **settings)
    return np.asarray(image), seconds


def against_mitsuba(cases, filters):
    rows = []
    for light in LIGHTS:
        for rfilter in filters:
            d = cases._shadow_case(light)
            d["sensor"]["film"]["rfilter"] = {"type": rfilter}
            spp = cases.DEFAULT_SPP.get(light, 256)
            ref_a, ref_b = (cases.mitsuba_render(d, spp=spp, seed=s) for s in (0, 7))
            scene = ds.load(d)
            mask = scene_interior_mask(scene)
            row = {"light": light, "filter": rfilter, "spp": spp, "refined_share": refined_share(scene)}
            for name, settings in SETTINGS.items():
                image, seconds = _warm_seconds(scene, settings)
                e = image_errors(image.astype(np.float64), ref_a, mask, reference2=ref_b)
                row[name] = {"rel_rmse": e.rel_rmse, "median_rel": e.median_rel, "seconds": seconds}
                row["noise_rel_rmse"] = e.noise_rel_rmse
            log(f"{light:12s} {rfilter:9s} refined {row['refined_share']:.1%}: "
                + ", ".join(f"{n} {row[n]['rel_rmse']:.2%} in {row[n]['seconds']:.2f} s" for n in SETTINGS)
                + f"; Mitsuba's noise {row['noise_rel_rmse']:.2%}")
            rows.append(row)
    return rows


@contextlib.contextmanager
def _at_threshold(threshold):
    """The default render refining at ``threshold``: its ``edge_pixels`` swapped for the sweep, then restored."""
    original = ACCURACY.edge_pixels
    ACCURACY.edge_pixels = lambda image, reach=0: original(image, reach, threshold)
    try:
        yield
    finally:
        ACCURACY.edge_pixels = original


def threshold_sweep(cases):
    rows = []
    for light in LIGHTS:
        d = cases._shadow_case(light)
        ref_a, ref_b = (cases.mitsuba_render(d, spp=cases.DEFAULT_SPP.get(light, 256), seed=s) for s in (0, 7))
        scene = ds.load(d)
        mask = scene_interior_mask(scene)
        one = np.asarray(ds.render(scene, supersample=1))
        for threshold in THRESHOLDS:
            with _at_threshold(threshold):
                image, seconds = _warm_seconds(scene, {})
            e = image_errors(image.astype(np.float64), ref_a, mask, reference2=ref_b)
            share = ACCURACY.edge_pixels(one, 0, threshold).size / (one.shape[0] * one.shape[1])
            rows.append({"light": light, "threshold": threshold, "rel_rmse": e.rel_rmse, "refined_share": share,
                         "seconds": seconds})
            log(f"{light:12s} threshold {threshold:.2f}: refined {share:.1%}, {e.rel_rmse:.2%} in {seconds:.2f} s")
    return rows


def cost(sizes):
    rows = []
    for size in sizes:
        scene = ds.scenes.builtin("three_lights", width=size, height=size)
        reference = np.asarray(ds.render(scene, supersample=8))
        row = {"size": size, "refined_share": refined_share(scene)}
        for name, settings in SETTINGS.items():
            image, seconds = _warm_seconds(scene, settings)
            row[name] = {"rel_rmse": relative_rmse(image, reference), "seconds": seconds}
        log(f"three_lights {size}²: refined {row['refined_share']:.1%}: "
            + ", ".join(f"{n} {row[n]['rel_rmse']:.2%} in {row[n]['seconds']:.2f} s" for n in SETTINGS))
        rows.append(row)
    return rows


def main(argv=None):
    ap = arguments(__doc__, "box and gaussian films, two sizes")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    config = {"size": 64, "filters": ("box", "gaussian") if args.quick else FILTERS,
              "cost_sizes": (64, 128) if args.quick else (64, 128, 256),
              "edge_supersample": EDGE_SUPERSAMPLE, "edge_threshold": EDGE_THRESHOLD, "bound": None}
    cases = cases_module()
    mi.set_variant(cases.VARIANT)
    config["bound"] = cases.DEFAULT_BOUND
    log(f"== the default render: {config} ==")
    rows = against_mitsuba(cases, config["filters"])
    sweep_rows = threshold_sweep(cases)
    cost_rows = cost(config["cost_sizes"])
    summary = {
        "cases": len(rows),
        "within_bound": sum(r["default"]["rel_rmse"] < config["bound"] for r in rows),
        "worst_default": max(r["default"]["rel_rmse"] for r in rows),
        "worst_one_sample": max(r["one_sample"]["rel_rmse"] for r in rows),
        "noise_max": max(r["noise_rel_rmse"] for r in rows),
    }
    out = Path(args.out) / ("default_render_quick.json" if args.quick else "default_render.json")
    write_json(out, {"machine": machine_info(), "config": config, "rows": rows, "thresholds": sweep_rows, "cost": cost_rows, "summary": summary,
                     "wall_s": time.perf_counter() - t_start}, script=__file__, measures=MEASURES)
    log(f"summary: {summary}")
    log(f"wrote {out} ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
