#!/usr/bin/env python
"""Accuracy on request: ``render(scene, rtol=...)``'s choices against the true error and the cheapest setting.

For each scene of a matrix (every light type, hard and soft shadows, Phong
exponents 40 to 200) and each requested ``rtol``, the settings ``rtol`` chose
(supersample, area-light samples), its error estimate, the **true** relative
RMSE over covered pixels against a converged render, and the **cheapest**
setting of the grid that meets ``rtol``, found by exhaustive search over the
same grid with the same reference.

Reference: diffshade's own converged render (supersample 16; for the area
light, supersample 8 and 256 light samples, its search capped at supersample
4 and 64 samples so that the reference stays finer than every choice). It
measures the discretisation error the knobs control. Mitsuba's agreement with
diffshade's converged images is docs/mitsuba.md's subject.

Cost model: shaded samples per pixel, ``supersample^2`` times the area light's
samples (1 without one): the work both knobs scale. Radiosity's case (the lower
half of Mitsuba's Cornell box, its luminaire out of view) searches patch counts
250 and 1000 and supersampling 1, 2 and 4 against 4000 patches at supersample 8,
at its own tolerances (``RADIOSITY_RTOLS``); its cost is ``supersample^2`` times
the patches each pixel gathers.

Usage:
    python benchmarks/accuracy_on_request.py            # 24 x 24, ~5 min on 2 cores
    python benchmarks/accuracy_on_request.py --quick    # 16 x 16, two tolerances

Writes ``benchmarks/results/accuracy_on_request.json`` (``_quick`` with --quick).
"""

from __future__ import annotations

import sys
import time
import warnings
from pathlib import Path

import numpy as np

import diffshade as ds
from diffshade.render._accuracy import AREA_SAMPLES, SUPERSAMPLES, relative_rmse, render_to_rtol
from diffshade.scene.mesh import rectangle, rotate, scale, translate

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, arguments, machine_info, write_json  # noqa: E402

MEASURES = (*RENDER_PIPELINE, "diffshade/radiosity", "diffshade/mitsuba")  # the radiosity case, loaded from Mitsuba's Cornell box
RTOLS = (0.05, 0.02, 0.01, 0.005)


def log(msg):
    print(msg, flush=True)


def _area_scene(width):
    floor = rectangle(translate((0.0, -1.0, 0.0)) @ rotate((1.0, 0.0, 0.0), -90.0) @ scale(4.0))
    camera = ds.Camera.look_at((0.0, 1.0, 0.0), (0.0, -1.0, 0.0), (0.0, 0.0, -1.0), fov=60.0, width=width, height=width)
    v = np.array([[-0.3, 1.5, -0.3], [0.3, 1.5, -0.3], [0.3, 1.5, 0.3], [-0.3, 1.5, 0.3]])
    ball = ds.Shape(ds.geometry.icosphere((0.0, -0.6, 0.0), 0.4, level=3), ds.Phong(kd=0.6, ks=0.3, n=40.0), name="ball")
    return ds.Scene(camera, [ds.Shape(floor, ds.lambertian(0.5), name="floor"), ball], [ds.AreaLight(v, 20.0)])


def scenes(width):
    """name -> (scene, description)."""
    sharp = ds.scenes.builtin("sphere", width=width, height=width, n=200.0)
    return {
        "sphere_point_n50": (ds.scenes.builtin("sphere", width=width, height=width), "point light, Phong n = 50, silhouette"),
        "sphere_point_n200": (sharp, "point light, Phong n = 200 (a sharp highlight)"),
        "three_lights": (ds.scenes.builtin("three_lights", width=width, height=width),
                         "point, directional and spot lights, hard shadows on a floor"),
        "floor_attenuated": (ds.scenes.builtin("floor", width=width, height=width),
                             "attenuated point light over a floor that fills the film"),
        "diffuse_directional": (ds.scenes.builtin("diffuse", width=width, height=width),
                                "directional light, diffuse sphere"),
        "area_soft_shadow": (_area_scene(width), "area light: a ball's soft shadow, Phong n = 40"),
    }


def _has_area(scene):
    return "area" in scene.effects


def _render(scene, s, S):
    return np.asarray(ds.render(scene if S is None else scene.with_area_samples(S), supersample=s))


def _cornell_lower(width):
    """Mitsuba's Cornell box, its lower half: the luminaire out of view (seen, its edge pixels would be the error)."""
    import mitsuba as mi  # noqa: PLC0415 (only this case needs it)

    mi.set_variant("llvm_ad_rgb")
    d = mi.cornell_box()
    d["sensor"]["film"].update(width=width, height=width, rfilter={"type": "box"})
    d["sensor"]["fov"] = 30.0
    d["sensor"]["to_world"] = mi.ScalarTransform4f().look_at(origin=[0, -0.2, 3.9], target=[0, -0.5, 0], up=[0, 1, 0])
    return ds.load(d)


#: Radiosity's case: the counts and supersampling searched (the reference is finer than both).
RADIOSITY_SEARCH = {"counts": (250, 1000), "max_supersample": 4, "reference": (8, 4000)}
#: Its tolerances: radiosity's images are asked for percents, not tenths of one (at 24^2 the boxes'
#: edges alone are several percent at one sample per pixel).
RADIOSITY_RTOLS = (0.1, 0.05, 0.03)


def _case(scene, kind):
    """``(levels s, levels K, render(s, K), reference, rtol(rtol) -> (image, info), K of info)`` for one scene.

    ``K`` is the second knob: the area light's samples (None without one) or radiosity's patch count.
    Cost: shaded samples per pixel, ``s^2`` times ``K`` (light samples, or the patches each pixel gathers).
    """
    if kind == "radiosity":
        counts, max_s = RADIOSITY_SEARCH["counts"], RADIOSITY_SEARCH["max_supersample"]

        def render(s, K):
            return np.asarray(ds.render(scene, method="radiosity", supersample=s, count=K))

        ref_s, ref_K = RADIOSITY_SEARCH["reference"]
        return ([x for x in SUPERSAMPLES if x <= max_s], list(counts), render, render(ref_s, ref_K),
                lambda rtol: render_to_rtol(scene, rtol, lambda sc, s, count: render(s, count), max_supersample=max_s,
                                            counts=counts), lambda info: info.count)
    area = _has_area(scene)
    max_s, max_S = (4, 64) if area else (SUPERSAMPLES[-1], None)
    reference = _render(scene, 8, 256) if area else _render(scene, 16, None)
    return ([x for x in SUPERSAMPLES if x <= max_s], [x for x in AREA_SAMPLES if x <= max_S] if area else [None],
            lambda s, K: _render(scene, s, K), reference,
            lambda rtol: render_to_rtol(scene, rtol, lambda sc, s: np.asarray(ds.render(sc, supersample=s)),
                                        max_supersample=max_s, **({"max_area_samples": max_S} if area else {})),
            lambda info: info.area_samples)


def study(width, rtols):
    rows, grids = [], {}
    cases = {name: (scene, what, "raster") for name, (scene, what) in scenes(width).items()}
    cases["cornell_radiosity"] = (_cornell_lower(width), "radiosity: the Cornell box's lower half, patch count and gather",
                                  "radiosity")
    for name, (scene, what, kind) in cases.items():
        t0 = time.perf_counter()
        levels_s, levels_K, render, reference, ask, knob_of = _case(scene, kind)
        log(f"  {name}: reference {time.perf_counter() - t0:.1f} s")
        grid = {(s, K): relative_rmse(render(s, K), reference) for s in levels_s for K in levels_K}
        second = "count" if kind == "radiosity" else "area_samples"
        grids[name] = [{"supersample": s, second: K, "true": e, "cost": s * s * (K or 1)} for (s, K), e in grid.items()]
        for rtol in (RADIOSITY_RTOLS if kind == "radiosity" else rtols):
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always", ds.RtolNotReachedWarning)
                t0 = time.perf_counter()
                image, info = ask(rtol)
                seconds = time.perf_counter() - t0
            true = relative_rmse(image, reference)
            meeting = [(s * s * (K or 1), s, K) for (s, K), e in grid.items() if e <= rtol]
            cheapest = min(meeting) if meeting else None
            K = knob_of(info)
            cost = info.supersample ** 2 * (K or 1)
            row = {
                "scene": name, "what": what, "method": kind, "rtol": rtol, "supersample": info.supersample,
                "area_samples": info.area_samples, "count": info.count, "estimate": info.error_estimate, "true": true,
                "within": true <= rtol, "met": info.met, "warned": bool(caught), "renders": info.renders,
                "search_s": seconds, "cost": cost,
                "cheapest": None if cheapest is None else {"supersample": cheapest[1], second: cheapest[2],
                                                           "cost": cheapest[0]},
                "cost_over_cheapest": None if cheapest is None else cost / cheapest[0],
            }
            rows.append(row)
            log(f"    rtol {rtol:g}: ss {info.supersample} {second} {K} est {info.error_estimate:.2e} "
                f"true {true:.2e} {'ok' if row['within'] else 'MISS'}; cheapest {row['cheapest']} "
                f"(x{row['cost_over_cheapest'] if cheapest else float('nan'):.2f}); {info.renders} renders {seconds:.1f} s")
    return rows, grids


def summary(rows):
    """The two criteria over the cases some setting of the grid meets (``judged``); the others must warn."""
    judged = [r for r in rows if r["cheapest"] is not None]
    unreachable = [r for r in rows if r["cheapest"] is None]
    return {
        "cases": len(rows),
        "within": sum(r["within"] for r in judged),
        "within_share": sum(r["within"] for r in judged) / len(judged) if judged else None,
        "unreachable": len(unreachable),
        "unreachable_warned": sum(r["warned"] for r in unreachable),
        "cost_ratio_max": max(r["cost_over_cheapest"] for r in judged) if judged else None,
        "cost_within_2x": sum(r["cost_over_cheapest"] <= 2.0 for r in judged),
        "cost_within_2x_share": sum(r["cost_over_cheapest"] <= 2.0 for r in judged) / len(judged) if judged else None,
        "judged": len(judged),
    }


def main(argv=None):
    ap = arguments(__doc__, "16 x 16, two tolerances")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    config = dict(width=16, rtols=(0.05, 0.01)) if args.quick else dict(width=24, rtols=RTOLS)
    log(f"== accuracy on request: {config} ==")
    rows, grids = study(**config)
    out = Path(args.out) / ("accuracy_on_request_quick.json" if args.quick else "accuracy_on_request.json")
    s = summary(rows)
    write_json(out, {"machine": machine_info(), "config": config, "rows": rows, "grids": grids, "summary": s,
                     "wall_s": time.perf_counter() - t_start}, script=__file__, measures=MEASURES)
    log(f"summary: {s}")
    log(f"wrote {out} ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
