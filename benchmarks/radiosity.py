#!/usr/bin/env python
"""Radiosity on Mitsuba's Cornell box: what patch count, form factors, visibility samples and solver cost and buy.

The scene is ``mitsuba.cornell_box()`` at 64 x 64 (box filter), loaded by
``diffshade.load``; the reference is Mitsuba's own path tracer on the same dict
(``path``, ``max_depth = -1``, ``llvm_ad_rgb``), two renders with different seeds
whose mean is the reference and whose difference measures its noise
(``metrics.py``: ``noise_rel_rmse``; per wall ``|m_1 - m_2| / (m_1 + m_2)``, the
relative standard error of the mean of the two). Light transport in the box is
diffuse only, so the radiosity solution converges to what the path tracer
estimates as the patches shrink: what is left is discretisation (patches, form
factor quadrature, visibility sampling) and the solver's tolerance.

Error measures (radiosity displayed Gouraud-style, ``interpolate=True``, unless
the row says flat):

- ``wall_max``: the largest ``|mean_ds / mean_ref - 1|`` over the five walls
  (floor, ceiling, back, red and green walls) and the three channels, each mean
  over the wall's interior pixels (``metrics.scene_interior_mask`` and the
  G-buffer's ``material_id``); the issue's acceptance test is ``wall_max < 3 %``;
- ``box_max``: the same over the two boxes (their faces are small and lit at
  grazing angles: coarser in patches);
- ``rel_rmse``: image relative RMSE over all interior pixels (``metrics.image_errors``).

Times (wall seconds, on a shared 2-core machine; ``loadavg`` is recorded):
form factors split into the unoccluded factors and visibility
(``FormFactorInfo``), and the solve ``first`` (compilation included: a new N is
a new compiled shape) and ``warm`` (``common.time_call``: median of later calls).

Sweeps (not the full cross product, which would take hours on 2 cores):

0. **default**: what ``ds.render(scene, method="radiosity")`` does, by patch
   count: hemicube form factors (``HEMICUBE_RESOLUTION``), the final gather,
   LU; its errors (gather, and the patches shown Gouraud-style and flat) and
   its seconds (``total_s``: the geometry stage and the first render, which
   compiles the solve for its N, after one warm-up prepare of the kernels);
   then, at ``DEFAULT_COUNT``, the form-factor knob: hemicube resolutions and
   contour visibility samples, each with the gather (``default_method``);
   and **cbox**: mitsuba-tutorials' ``cbox.xml`` layout (OBJ quads, an OBJ
   luminaire, a tent film: ``tests/helpers.write_cbox_xml``) loaded by
   ``ds.load`` and rendered at the defaults, against Mitsuba's path tracer on
   the same file, with the wall time of ``ds.render`` (first call in the
   process after the warm-up, and a second call);
1. **count**: N ~ 100 ... 5000 with contour form factors, 4 visibility samples,
   the direct solve (LU): the solver and cost study (contour's F is
   reciprocal, so all five solvers run on it);
2. **solvers**: all five solvers on each count's F (solve only): iterations,
   residual, ``max |B - B_direct| / max |B_direct|``, times;
3. **samples**: 1, 4, 16 visibility segments per pair at ``sweep_count`` patches;
4. **method**: contour against hemicubes of three resolutions at ``sweep_count``.

Power laws ``t = c N^p`` are fitted (least squares in log-log) to the times of
the counts from ``FIT_FROM`` patches on, where fixed overheads no longer
dominate, and between the two largest counts: the form factors are O(N^2)
pairs (the pair count is fitted too), LU is O(N^3) flops, a Jacobi or CG solve
O(N^2) times an iteration count that does not grow with N. Measured times grow
more slowly than the work up to 5000 patches: the O(N) parts of the form
factors (near pairs, per-block kernel calls) still weigh, and the BLAS runs
larger LUs at more GFLOP/s (tabulated), so the asymptotic exponents show only
towards the largest counts.

Usage:
    python benchmarks/radiosity.py            # ~3 min on 2 cores
    python benchmarks/radiosity.py --quick    # counts up to 1000, fewer spp (~1 min)
    python benchmarks/radiosity.py --replot   # plot and tables again from the JSON

Writes ``benchmarks/results/radiosity.json`` and ``docs/radiosity.png``
(``--quick``: ``radiosity_quick.json`` / ``.png`` in ``benchmarks/results``).
``tables(results)`` turns the JSON into markdown tables (standard library only,
for ``benchmarks/report.py``).

Neighbours: common.py (timing, JSON), mitsuba_spp.py (the same study for
Mitsuba's samples), diffshade/radiosity/ (what is measured),
notebooks/make_04.py (the narrative version).
"""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

__all__ = ["tables", "main", "WALLS", "BOXES", "FIT_FROM"]

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent

#: The five walls of the issue's acceptance test, by Mitsuba id.
WALLS = ("floor", "ceiling", "back", "green-wall", "red-wall")
#: The two boxes (reported apart: small faces at grazing light).
BOXES = ("small-box", "large-box")
#: Power laws are fitted to the counts from this many patches on: below, fixed
#: costs (dispatch, Python loops over row blocks) hide the growth (measured: the
#: 100- and 300-patch form factors take about as long as 1000).
FIT_FROM = 1000

FULL = dict(
    size=64,
    spp=2048,
    counts=(100, 300, 1000, 2000, 4000, 5000),
    sweep_count=2000,
    samples=(1, 4, 16),
    hemicube=(32, 64, 128),
    samples_default=4,
    default_counts=(300, 1000, 2000, 4000),
    default_hemicube=(16, 32, 64),
    default_samples=(1, 4),
    cbox_spp=1024,
    hierarchical_counts=(2500, 5000, 10000, 20000),
    hierarchical_eps=(5e-3, 1e-3),
)
QUICK = dict(
    size=64,
    spp=256,
    counts=(100, 300, 1000),
    sweep_count=300,
    samples=(1, 4, 16),
    hemicube=(16, 32),
    samples_default=4,
    default_counts=(300, 1000),
    default_hemicube=(16, 32),
    default_samples=(4,),
    cbox_spp=256,
    hierarchical_counts=(2500,),
    hierarchical_eps=(),
)
SOLVERS = ("direct", "jacobi", "gauss_seidel", "progressive", "cg")


def log(msg):
    print(msg, flush=True)


# ----------------------------------------------------------------------------------
# The measurements (heavy imports inside: ``tables`` must import with the standard library only)
# ----------------------------------------------------------------------------------


def _modules():
    """Import JAX (float64), Mitsuba (``llvm_ad_rgb``) and diffshade; a namespace of them."""
    import types

    import jax

    jax.config.update("jax_enable_x64", True)  # the solve and the errors in float64: a script's choice
    import mitsuba as mi
    import numpy as np

    mi.set_variant("llvm_ad_rgb")
    import diffshade as ds
    import diffshade.radiosity as rad
    from diffshade.io.metrics import image_errors, scene_interior_mask

    sys.path.insert(0, str(HERE))
    from common import RENDER_PIPELINE, load_average, machine_info, time_call, write_json

    return types.SimpleNamespace(
        jax=jax, mi=mi, np=np, ds=ds, rad=rad, image_errors=image_errors, scene_interior_mask=scene_interior_mask,
        load_average=load_average, machine_info=machine_info, time_call=time_call, write_json=write_json,
        measures=(*RENDER_PIPELINE, "diffshade/radiosity", "diffshade/mitsuba", "diffshade/io"),
    )


def cornell_dict(M, size):
    """``mitsuba.cornell_box()`` at ``size^2`` with a box filter and an unbiased path tracer."""
    d = M.mi.cornell_box()
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = int(size)
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    d["integrator"] = {"type": "path", "max_depth": -1}
    return d


def reference(M, d, spp):
    """Two path-traced renders (seeds 0, 1) of ``d``: ``(mean, first, second, seconds per render)``.

    Dr.Jit compiles the kernel on the first render; the second (another seed,
    the same kernel) is the one timed.
    """
    np = M.np
    scene = M.mi.load_dict(d)
    t0 = time.perf_counter()
    a = np.asarray(M.mi.render(scene, spp=spp, seed=0), dtype=np.float64)[..., :3]
    first = time.perf_counter() - t0
    t0 = time.perf_counter()
    b = np.asarray(M.mi.render(scene, spp=spp, seed=1), dtype=np.float64)[..., :3]
    warm = time.perf_counter() - t0
    return 0.5 * (a + b), a, b, {"first_s": first, "warm_s": warm}


class Truth:
    """The reference and what every comparison with it needs: masks per wall, noise."""

    def __init__(self, M, scene, ref, ref1, ref2):
        np = M.np
        self.M, self.ref, self.ref1, self.ref2 = M, ref, ref1, ref2
        self.mask = M.scene_interior_mask(scene)
        material = np.asarray(M.ds.prepare(scene).gbuffer.material_id)
        names = [s.name for s in scene.shapes]
        self.select = {}
        for name in WALLS + BOXES:
            if name not in names:
                raise ValueError(f"the Cornell box has no shape {name!r} (shapes: {names})")
            sel = self.mask & (material == names.index(name))
            if not sel.any():
                raise ValueError(f"no interior pixel sees {name!r}: the camera or the mask changed")
            self.select[name] = sel
        self.noise = {
            name: np.abs(ref1[sel].mean(0) - ref2[sel].mean(0)) / (ref1[sel].mean(0) + ref2[sel].mean(0))
            for name, sel in self.select.items()
        }

    def errors(self, image):
        """Per-shape relative errors of the channel means, the wall/box maxima, the image's rel. RMSE."""
        np = self.M.np
        image = np.asarray(image, dtype=np.float64)
        per = {name: image[sel].mean(0) / self.ref[sel].mean(0) - 1.0 for name, sel in self.select.items()}
        e = self.M.image_errors(image, self.ref1, self.mask, reference2=self.ref2)
        return {
            "wall_max": max(float(np.max(np.abs(per[w]))) for w in WALLS),
            "box_max": max(float(np.max(np.abs(per[b]))) for b in BOXES),
            "rel_rmse": e.rel_rmse,
            "per_shape": {name: v.tolist() for name, v in per.items()},
        }

    def summary(self):
        np = self.M.np
        e = self.M.image_errors(self.ref1, self.ref2, self.mask)
        return {
            "interior_pixels": int(self.mask.sum()),
            "wall_noise_max": max(float(np.max(self.noise[w])) for w in WALLS),
            "box_noise_max": max(float(np.max(self.noise[b])) for b in BOXES),
            # the mean of two renders: rms(b1 - b2) / 2 / rms(b) (metrics.py)
            "noise_rel_rmse": 0.5 * e.rel_rmse,
            "per_shape_noise": {name: v.tolist() for name, v in self.noise.items()},
        }


def _timed_solve(M, F, rho, W, areas, method, repeats):
    """``(B, info, times)`` of ``rad.solve``: the first call (compilation) and warm calls."""

    def call():
        return M.rad.solve(F, rho, W, areas=areas, method=method)

    t = M.time_call(lambda: call()[0], repeats=repeats)
    B, info = call()
    return B, info, {"first_s": t["first_call_ms"] / 1e3, "warm_s": t["median_ms"] / 1e3}


def _info(info):
    """``SolveInfo`` as plain numbers."""
    import numpy as np

    return {
        "iterations": int(np.asarray(info.iterations)),
        "residual": float(np.asarray(info.residual)),
        "criterion": float(np.asarray(info.criterion)),
        "converged": bool(np.asarray(info.converged)),
        "tol": float(np.asarray(info.tol)),
    }


def _remeasure(M, method) -> dict:
    """A contour row's visibility: its ``visibility_tol``, and whether its pairs are measured again at all
    (from ``REMEASURE_MIN_SEGMENTS`` segments on)."""
    from diffshade.radiosity._form_factors import REMEASURE_MIN_SEGMENTS

    return {"visibility_tol": method.visibility_tol,
            "remeasured": method.visibility_tol is not None and method.samples >= REMEASURE_MIN_SEGMENTS}


def run_config(M, scene, truth, *, count, form_factors="contour", samples=4, resolution=64, repeats=2, gather=False):
    """Prepare (patches, form factors, G-buffer), solve directly, compare with the reference: one row.

    With ``gather``, the renderer also makes the final gather (the default
    display), and the row has its errors and the seconds it added.
    """
    np = M.np
    t0 = time.perf_counter()
    method = M.rad.Contour(samples=samples) if form_factors == "contour" else M.rad.Hemicube(resolution)
    renderer, timings = M.rad.prepare_with_timings(scene, count=count, form_factors=method, gather=gather)
    prepare_s = time.perf_counter() - t0
    params = scene.params
    rho, W = renderer.reflectance(params), renderer.emission(params)
    B, info, t_solve = _timed_solve(M, renderer.F, rho, W, renderer.areas, "direct", repeats)
    F = np.asarray(renderer.F)
    row = {
        "count_asked": count,
        "patches": renderer.count,
        "form_factors": form_factors,
        "samples": samples if form_factors == "contour" else None,
        **(_remeasure(M, method) if form_factors == "contour" else {}),
        "hemicube_resolution": resolution if form_factors == "hemicube" else None,
        "prepare_s": prepare_s,
        "patches_s": timings.patches,
        "unoccluded_s": timings.form_factors,
        "visibility_s": timings.visibility,
        "gbuffer_s": timings.gbuffer,
        "form_factors_s": timings.form_factors + timings.visibility,
        "solve_first_s": t_solve["first_s"],
        "solve_warm_s": t_solve["warm_s"],
        "row_sum_max": float(F.sum(axis=1).max()),
        # the O(N^2) work: pairs that exchange light (each has samples shadow segments)
        "pairs_nonzero": int(np.count_nonzero(np.triu(F, 1) + np.tril(F, -1).T)),
        # LU of (I - rho_c F) per channel: 2/3 N^3 flops each (and 2 N^2 per solve, negligible)
        "lu_gflops": 3 * (2 / 3) * renderer.count**3 / t_solve["warm_s"] / 1e9,
        "solve": _info(info),
        **_patch_display_errors(renderer, B, truth),
    }
    if gather:
        t0 = time.perf_counter()
        image = M.np.asarray(renderer.gathered(params, B))
        row["gather"] = truth.errors(image)
        row["gather_display_s"] = time.perf_counter() - t0
    row["total_s"] = row["prepare_s"] + row["solve_warm_s"]
    return renderer, B, row


def _patch_display_errors(renderer, B, truth) -> dict:
    """The errors of the two patch displays of radiosities ``B``: ``{"gouraud": ..., "flat": ...}``."""
    import dataclasses

    return {"gouraud": truth.errors(renderer.display(B)),
            "flat": truth.errors(dataclasses.replace(renderer, interpolate=False).display(B))}


def default_row(M, scene, truth, count=None, form_factors="hemicube", **options):
    """One render at radiosity's defaults (but ``count`` / ``form_factors``): errors of the gather and the patches, seconds."""
    np = M.np
    params = scene.params
    t0 = time.perf_counter()
    renderer, timings = M.rad.prepare_with_timings(scene, count=count, form_factors=form_factors, **options)
    prepare_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    image = np.asarray(renderer(params))  # the solve (compiled for this N) and the gather
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    image = np.asarray(renderer(params))
    warm_s = time.perf_counter() - t0
    B, info = renderer.radiosities(params)
    F = np.asarray(renderer.F)
    method = M.rad.as_form_factor_method(form_factors, **options)
    return {
        "count_asked": count,
        "patches": renderer.count,
        "form_factors": method.name,
        "samples": getattr(method, "samples", None),
        **(_remeasure(M, method) if method.name == "contour" else {}),
        "hemicube_resolution": getattr(method, "resolution", None),
        "prepare_s": prepare_s,
        "unoccluded_s": timings.form_factors,
        "visibility_s": timings.visibility,
        "form_factors_s": timings.form_factors + timings.visibility,
        "gbuffer_s": timings.gbuffer,
        "render_first_s": first_s,
        "render_warm_s": warm_s,
        "total_s": prepare_s + first_s,
        "row_sum_max": float(F.sum(axis=1).max()),
        "solve": _info(info),
        "gather": truth.errors(image),
        **_patch_display_errors(renderer, B, truth),
        "loadavg_1min": (M.load_average() or [None])[0],
    }


def hierarchical_row(M, scene, truth, count, eps=None):
    """One render of hierarchical radiosity (``prepare(hierarchical=True)``): its elements, links, errors, seconds."""
    np = M.np
    params = scene.params
    t0 = time.perf_counter()
    renderer, timings = M.rad.prepare_with_timings(scene, hierarchical=True, count=count, eps=eps)
    prepare_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    image = np.asarray(renderer(params))
    first_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    image = np.asarray(renderer(params))
    warm_s = time.perf_counter() - t0
    B, info = renderer.radiosities(params)
    import dataclasses

    flat = dataclasses.replace(renderer, gather=None, direct=None)
    return {
        "count_asked": count,
        "eps": M.rad.DEFAULT_EPS if eps is None else eps,
        "elements": renderer.F.links.n_elements,
        "leaves": renderer.count,
        "links": int(renderer.F.links.receiver.shape[0]),
        # the solve's own rows of the wholly exposed leaves, gathered at their centroids (``regathered_operator``)
        "regather_pairs": int(renderer.F.gathered.receiver.shape[0]),
        "gather_pairs": renderer.gather.pairs,
        "prepare_s": prepare_s,
        "hierarchy_s": timings.form_factors,
        "rays_s": timings.visibility,
        "gbuffer_s": timings.gbuffer,
        "render_first_s": first_s,
        "render_warm_s": warm_s,
        "total_s": prepare_s + first_s,
        "solve": _info(info),
        "gather": truth.errors(image),
        "flat": truth.errors(flat.display(B)),
        "loadavg_1min": (M.load_average() or [None])[0],
    }


def cbox_row(M, spp):
    """mitsuba-tutorials' cbox.xml layout at the defaults against Mitsuba's path tracer on the same file."""
    import importlib.util
    import tempfile

    np = M.np
    spec = importlib.util.spec_from_file_location("_test_helpers", ROOT / "tests" / "helpers.py")
    helpers = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(helpers)
    with tempfile.TemporaryDirectory() as folder:
        path = helpers.write_cbox_xml(folder, size=FULL["size"], integrator=True)
        mi_scene = M.mi.load_file(str(path))
        refs = [np.asarray(M.mi.render(mi_scene, spp=spp, seed=s), dtype=np.float64)[..., :3] for s in (0, 1)]
        import warnings

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # the file's unused dielectric, declared on purpose
            scene = M.ds.load(path)
    truth = Truth(M, scene, 0.5 * (refs[0] + refs[1]), *refs)
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        image = np.asarray(M.ds.render(scene, method="radiosity"))
        times.append(time.perf_counter() - t0)
    return {"spp": spp, "rfilter": scene.camera.rfilter.kind, "first_s": times[0], "second_s": times[1],
            **truth.errors(image), "reference": truth.summary()}


def solver_sweep(M, scene, truth, renderer, B_direct, direct_row):
    """Every solver on ``renderer.F`` (solve only), against the direct solution and the reference."""
    np = M.np
    params = scene.params
    rho, W = renderer.reflectance(params), renderer.emission(params)
    Bd = np.asarray(B_direct)
    rows = [{
        "method": "direct", "patches": renderer.count, **direct_row["solve"],
        "first_s": direct_row["solve_first_s"], "warm_s": direct_row["solve_warm_s"],
        "b_rel_diff": 0.0, "wall_max": direct_row["gouraud"]["wall_max"],
    }]
    for method in SOLVERS[1:]:
        B, info, t = _timed_solve(M, renderer.F, rho, W, renderer.areas, method, repeats=3)
        rows.append({
            "method": method, "patches": renderer.count, **_info(info), **t,
            "b_rel_diff": float(np.max(np.abs(np.asarray(B) - Bd)) / np.max(np.abs(Bd))),
            "wall_max": truth.errors(renderer.display(B))["wall_max"],
        })
    return rows


def power_law(ns, ts, n_min=FIT_FROM):
    """Exponent ``p`` and prefactor of ``t = c N^p`` by least squares in log-log, over ``N >= n_min``."""
    pts = [(n, t) for n, t in zip(ns, ts) if n >= n_min and t and t > 0]
    if len(pts) < 2:
        return None
    xs = [math.log(n) for n, _ in pts]
    ys = [math.log(t) for _, t in pts]
    mx, my = sum(xs) / len(xs), sum(ys) / len(ys)
    sxx = sum((x - mx) ** 2 for x in xs)
    p = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sxx
    # the slope between the two largest counts: where the asymptotic growth shows most
    last = (ys[-1] - ys[-2]) / (xs[-1] - xs[-2])
    return {"exponent": p, "prefactor": math.exp(my - p * mx), "from": pts[0][0], "to": pts[-1][0],
            "points": len(pts), "last_exponent": last}


def crossover(ns, t_iter, t_direct):
    """Smallest N (log-interpolated between sweep points) from which ``t_iter < t_direct`` stays true; None if never."""
    below = [ti < td for ti, td in zip(t_iter, t_direct)]
    if not any(below):
        return None
    k = len(below)
    while k > 0 and below[k - 1]:
        k -= 1
    if k == 0:
        return {"n": ns[0], "at_or_below": True}
    # between ns[k-1] (slower) and ns[k] (faster): where log(t_iter / t_direct) crosses 0
    r0 = math.log(t_iter[k - 1] / t_direct[k - 1])
    r1 = math.log(t_iter[k] / t_direct[k])
    x0, x1 = math.log(ns[k - 1]), math.log(ns[k])
    return {"n": math.exp(x0 + (x1 - x0) * r0 / (r0 - r1)), "at_or_below": False}


def analyse(results):
    """Power-law exponents of each stage and solver, and each iterative solver's crossover with LU."""
    rows = results["count"]
    ns = [r["patches"] for r in rows]
    fits = {
        "unoccluded": power_law(ns, [r["unoccluded_s"] for r in rows]),
        "visibility": power_law(ns, [r["visibility_s"] for r in rows]),
        "form_factors": power_law(ns, [r["form_factors_s"] for r in rows]),
        "pairs": power_law(ns, [r["pairs_nonzero"] for r in rows]),
    }
    by = {}
    for r in results["solvers"]:
        by.setdefault(r["method"], []).append(r)
    t_direct = [r["warm_s"] for r in by["direct"]]
    cross = {}
    for method, rs in by.items():
        fits[f"solve_{method}"] = power_law([r["patches"] for r in rs], [r["warm_s"] for r in rs])
        if method != "direct":
            cross[method] = crossover([r["patches"] for r in rs], [r["warm_s"] for r in rs], t_direct)
    fastest = {}
    for k, n in enumerate(ns):
        times = {m: rs[k]["warm_s"] for m, rs in by.items()}
        fastest[str(n)] = min(times, key=times.get)
    return {"power_laws": fits, "crossover_with_direct": cross, "fastest": fastest}


# ----------------------------------------------------------------------------------
# Plot
# ----------------------------------------------------------------------------------


def plot(results, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = results["count"]
    ns = [r["patches"] for r in rows]
    fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(15, 4.4))

    ax0.loglog(ns, [r["gouraud"]["wall_max"] for r in rows], "o-", label="walls, max |rel. err| (gouraud)")
    ax0.loglog(ns, [r["flat"]["wall_max"] for r in rows], "o--", label="walls (flat)")
    ax0.loglog(ns, [r["gouraud"]["box_max"] for r in rows], "s-", label="boxes (gouraud)")
    ax0.loglog(ns, [r["gouraud"]["rel_rmse"] for r in rows], "^-", label="image rel. RMSE (gouraud)")
    ax0.loglog(ns, [r["flat"]["rel_rmse"] for r in rows], "^--", label="image rel. RMSE (flat)")
    ref = results["reference"]
    ax0.axhline(ref["wall_noise_max"], color="grey", lw=0.8, ls=":", label="reference noise (walls)")
    ax0.axhline(0.03, color="red", lw=0.8, ls="-.", label="3% (issue 5)")
    others = [r for r in results["samples"] + results["method"]
              if not (r["form_factors"] == "contour" and r["samples"] == results["config"]["samples_default"])]
    markers = iter("xX+P*")
    for r in others:  # the other form factors, all at one N: one marker each, named in the legend
        ax0.plot(r["patches"], r["gouraud"]["wall_max"], next(markers, "k."), color="k", ms=7, ls="none",
                 label=f"walls, {_config_label(r)}")
    ax0.set_xlabel("patches N"), ax0.set_ylabel("error against Mitsuba's path tracer")
    ax0.set_title("accuracy (lines: contour, 4 samples; black: other form factors)", fontsize=9)
    ax0.legend(fontsize=6.5, ncol=2), ax0.grid(alpha=0.3, which="both")

    fits = results["analysis"]["power_laws"]
    for key, style, label in (("unoccluded_s", "o-", "unoccluded"), ("visibility_s", "s-", "visibility"),
                              ("form_factors_s", "^-", "form factors total")):
        f = fits[key[:-2]]
        extra = f" (N^{f['exponent']:.2f})" if f else ""
        ax1.loglog(ns, [r[key] for r in rows], style, label=label + extra)
    n_ref = ns[-1]
    t_ref = rows[-1]["form_factors_s"]
    ax1.loglog(ns, [t_ref * (n / n_ref) ** 2 for n in ns], "k:", lw=0.8, label="N^2")
    ax1.set_xlabel("patches N"), ax1.set_ylabel("seconds")
    ax1.set_title("geometry stage: form factors", fontsize=9)
    ax1.legend(fontsize=7), ax1.grid(alpha=0.3, which="both")

    by = {}
    for r in results["solvers"]:
        by.setdefault(r["method"], []).append(r)
    for method, rs in by.items():
        f = fits[f"solve_{method}"]
        extra = f" (N^{f['exponent']:.2f})" if f else ""
        ax2.loglog([r["patches"] for r in rs], [r["warm_s"] for r in rs], "o-", label=method + extra)
    t_lu = by["direct"][-1]["warm_s"]
    ax2.loglog(ns, [t_lu * (n / n_ref) ** 3 for n in ns], "k:", lw=0.8, label="N^3")
    ax2.loglog(ns, [by["jacobi"][-1]["warm_s"] * (n / n_ref) ** 2 for n in ns], "k--", lw=0.8, label="N^2")
    ax2.set_xlabel("patches N"), ax2.set_ylabel("seconds (warm)")
    ax2.set_title("shading stage: the solve (same F, tol 1e-6)", fontsize=9)
    ax2.legend(fontsize=7), ax2.grid(alpha=0.3, which="both")
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


# ----------------------------------------------------------------------------------
# Tables (standard library only)
# ----------------------------------------------------------------------------------


def _table(header, rows, align=None):
    align = align or ("l" + "r" * (len(header) - 1))
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" if a == "l" else "---:" for a in align) + "|"]
    lines += ["| " + " | ".join(str(c) for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _pct(x):
    return "–" if x is None else f"{100 * x:.2f}%"


def _s(x):
    if x is None:
        return "–"
    return f"{x:.3f}" if x < 1 else f"{x:.2f}" if x < 100 else f"{x:.0f}"


def _sci(x):
    return "–" if x is None else ("0" if x == 0 else f"{x:.1e}")


def _config_label(r):
    if r["form_factors"] == "hemicube":
        return f"hemicube, {r['hemicube_resolution']} px"
    label = f"contour, {r['samples']} sample{'s' if r['samples'] != 1 else ''}"
    if "remeasured" in r:  # rows from before the kernel-weighted visibility have no such key
        label += f", kernel samples to {r['visibility_tol']:g}" if r["remeasured"] else ", segments alone"
    return label


def tables(results: dict) -> dict[str, str]:
    """Markdown tables of a ``radiosity.json`` result: name -> table (names ``radiosity-*``).

    ``radiosity-count`` (accuracy and time against the patch count),
    ``radiosity-samples`` and ``radiosity-method`` (the form-factor knobs at one
    count), ``radiosity-solvers`` (warm solve seconds and iterations of the five
    solvers at every count), ``radiosity-solver-detail`` (the largest count:
    residuals, agreement with LU, first call), ``radiosity-growth`` (fitted
    exponents, crossovers with LU) and ``radiosity-reference`` (the Mitsuba
    reference and its noise).
    """
    out = {}
    if "default" in results:
        head = ["patches", "gather: walls", "gather: boxes", "gather: RMSE", "Gouraud: walls", "flat: walls",
                "form factors s", "G-buffer + gather s", "first render s", "total s", "load (1 min)"]

        def cells(r, first):
            return [first, _pct(r["gather"]["wall_max"]), _pct(r["gather"]["box_max"]), _pct(r["gather"]["rel_rmse"]),
                    _pct(r["gouraud"]["wall_max"]), _pct(r["flat"]["wall_max"]), _s(r["form_factors_s"]),
                    _s(r["gbuffer_s"]), _s(r["render_first_s"]), _s(r["total_s"]),
                    "–" if r.get("loadavg_1min") is None else f"{r['loadavg_1min']:.1f}"]

        out["radiosity-default"] = _table(head, [cells(r, r["patches"]) for r in results["default"]])
        out["radiosity-default-method"] = _table(["form factors (patches)"] + head[1:],
                                                 [cells(r, f"{_config_label(r)} ({r['patches']})")
                                                  for r in results["default_method"]])
        c = results["cbox"]
        out["radiosity-cbox"] = _table(
            ["scene", "film", "walls max err", "boxes max err", "image rel. RMSE", "reference: walls noise",
             "reference: image noise", "ds.render s (first / second)"],
            [["cbox.xml layout (OBJ quads), defaults", c["rfilter"], _pct(c["wall_max"]), _pct(c["box_max"]),
              _pct(c["rel_rmse"]), _pct(c["reference"]["wall_noise_max"]), _pct(c["reference"]["noise_rel_rmse"]),
              f"{_s(c['first_s'])} / {_s(c['second_s'])}"]])
    if results.get("hierarchical"):
        out["radiosity-hierarchical"] = _table(
            ["count (smallest element)", "eps", "leaves", "elements", "links", "re-gather pairs", "gather pairs",
             "gather: walls", "gather: boxes", "gather: RMSE", "leaves (flat): walls", "refinement + re-gather s",
             "of it rays s", "G-buffer + gather s", "first render s", "total s"],
            [[r["count_asked"], f"{r['eps']:g}", r["leaves"], r["elements"], r["links"], r.get("regather_pairs", "–"),
              r["gather_pairs"],
              _pct(r["gather"]["wall_max"]), _pct(r["gather"]["box_max"]), _pct(r["gather"]["rel_rmse"]),
              _pct(r["flat"]["wall_max"]), _s(r["hierarchy_s"] + r["rays_s"]), _s(r["rays_s"]), _s(r["gbuffer_s"]),
              _s(r["render_first_s"]), _s(r["total_s"])] for r in results["hierarchical"]],
        )
    rows = results["count"]
    out["radiosity-count"] = _table(
        ["patches", "walls max err", "walls (flat)", "boxes max err", "image rel. RMSE", "gather: walls",
         "gather: boxes", "gather: RMSE", "unoccluded s", "visibility s", "G-buffer + gather s",
         "LU solve s (warm / first)", "LU GFLOP/s", "geometry + solve s", "load (1 min)"],
        [[r["patches"], _pct(r["gouraud"]["wall_max"]), _pct(r["flat"]["wall_max"]), _pct(r["gouraud"]["box_max"]),
          _pct(r["gouraud"]["rel_rmse"]), _pct(r["gather"]["wall_max"]), _pct(r["gather"]["box_max"]),
          _pct(r["gather"]["rel_rmse"]), _s(r["unoccluded_s"]), _s(r["visibility_s"]), _s(r["gbuffer_s"]),
          f"{_s(r['solve_warm_s'])} / {_s(r['solve_first_s'])}", f"{r['lu_gflops']:.1f}", _s(r["total_s"]),
          "–" if r.get("loadavg_1min") is None else f"{r['loadavg_1min']:.1f}"]
         for r in rows],
    )
    for key, title in (("samples", "radiosity-samples"), ("method", "radiosity-method")):
        out[title] = _table(
            ["form factors", "patches", "walls max err", "boxes max err", "image rel. RMSE", "max row sum",
             "unoccluded s", "visibility s"],
            [[_config_label(r), r["patches"], _pct(r["gouraud"]["wall_max"]), _pct(r["gouraud"]["box_max"]),
              _pct(r["gouraud"]["rel_rmse"]), f"{r['row_sum_max']:.4f}", _s(r["unoccluded_s"]),
              _s(r["visibility_s"])] for r in results[key]],
        )
    by = {}
    for r in results["solvers"]:
        by.setdefault(r["method"], []).append(r)
    methods = list(by)
    fastest = results["analysis"]["fastest"]
    solver_rows = []
    for k, r0 in enumerate(by[methods[0]]):
        cells = [r0["patches"]]
        for m in methods:
            r = by[m][k]
            cells.append(f"{_s(r['warm_s'])} ({r['iterations']})" if m != "direct" else _s(r["warm_s"]))
        cells.append(fastest[str(r0["patches"])])
        solver_rows.append(cells)
    out["radiosity-solvers"] = _table(["patches"] + [f"{m} s (iter.)" if m != "direct" else "direct s" for m in methods]
                                      + ["fastest"], solver_rows)
    last = [by[m][-1] for m in methods]
    out["radiosity-solver-detail"] = _table(
        ["solver", "patches", "iterations", "criterion", "max rel. residual", "converged", "max |B - B_LU| / max B",
         "warm s", "first call s"],
        [[r["method"], r["patches"], r["iterations"], _sci(r["criterion"]), _sci(r["residual"]),
          "yes" if r["converged"] else "**no**", _sci(r["b_rel_diff"]), _s(r["warm_s"]), _s(r["first_s"])]
         for r in last],
    )
    an = results["analysis"]
    growth = []
    names = {"unoccluded": "form factors, unoccluded (time)", "visibility": "form factors, visibility (time)",
             "form_factors": "form factors, total (time)", "pairs": "pairs with F > 0 (work)"}
    for key, f in an["power_laws"].items():
        label = names.get(key, f"solve, {key[len('solve_'):]}" if key.startswith("solve_") else key)
        method = key[len("solve_"):] if key.startswith("solve_") else None
        c = an["crossover_with_direct"].get(method) if method else None
        if c is None:
            cross = "–" if method in (None, "direct") else "never in the sweep"
        elif c["at_or_below"]:
            cross = f"<= {c['n']:.0f} (every count)"
        else:
            cross = f"~{c['n']:.0f}"
        if key.startswith("solve_"):
            label += " (time)"
        growth.append([label, "–" if f is None else f"{f['exponent']:.2f}",
                       "–" if f is None else f"{f['last_exponent']:.2f}",
                       "–" if f is None else f"{f['from']}–{f['to']}", cross])
    out["radiosity-growth"] = _table(
        ["quantity", "fitted exponent p (~ N^p)", "between the two largest N", "fitted over N", "faster than LU from N"],
        growth)
    ref = results["reference"]
    out["radiosity-reference"] = _table(
        ["reference", "spp", "s per render (warm)", "walls: noise of the mean", "boxes", "image noise rel. RMSE",
         "interior pixels"],
        [[f"Mitsuba {results.get('mitsuba', '')} path, max_depth -1", ref["spp"], _s(ref["warm_s"]),
          _pct(ref["wall_noise_max"]), _pct(ref["box_noise_max"]), _pct(ref["noise_rel_rmse"]),
          ref["interior_pixels"]]],
    )
    return out


# ----------------------------------------------------------------------------------
# Main
# ----------------------------------------------------------------------------------


def run(cfg):
    M = _modules()
    results = {"config": {k: list(v) if isinstance(v, tuple) else v for k, v in cfg.items()},
               "machine": M.machine_info(), "mitsuba": M.mi.__version__}
    t_start = time.perf_counter()
    d = cornell_dict(M, cfg["size"])
    scene = M.ds.load(d)
    log(f"== Mitsuba reference: path tracer, {cfg['spp']} spp x 2 seeds ==")
    ref, ref1, ref2, t_ref = reference(M, d, cfg["spp"])
    truth = Truth(M, scene, ref, ref1, ref2)
    results["reference"] = {"spp": cfg["spp"], **t_ref, **truth.summary()}
    log(f"  {t_ref['warm_s']:.1f} s a render; noise of the mean: walls <= {truth.summary()['wall_noise_max']:.2%}, "
        f"image {truth.summary()['noise_rel_rmse']:.2%}")

    # the form-factor kernels compile once per padded shape (~1 s): not part of the first row
    warm = time.perf_counter()
    M.rad.prepare(scene, count=cfg["counts"][0], form_factors="contour", samples=cfg["samples_default"])
    results["first_prepare_s"] = time.perf_counter() - warm
    log(f"== warm-up: first prepare (kernel compilation) {results['first_prepare_s']:.1f} s ==")
    M.rad.prepare(scene, count=cfg["counts"][0])  # and the defaults' kernels (hemicube, gather)
    log("== the defaults (hemicube, final gather, LU) by patch count ==")
    results["default"] = []
    for count in cfg["default_counts"]:
        row = default_row(M, scene, truth, count=count)
        results["default"].append(row)
        log(f"  N={row['patches']}: gather walls {row['gather']['wall_max']:.2%}, boxes {row['gather']['box_max']:.2%}, "
            f"RMSE {row['gather']['rel_rmse']:.2%} (gouraud walls {row['gouraud']['wall_max']:.2%}, flat "
            f"{row['flat']['wall_max']:.2%}); {row['total_s']:.1f} s (form factors {row['form_factors_s']:.2f} s)")
    log("== form factors at the default count, with the gather ==")
    results["default_method"] = []
    for res in cfg["default_hemicube"]:
        row = default_row(M, scene, truth, form_factors=M.rad.Hemicube(res))
        results["default_method"].append(row)
        log(f"  hemicube {res}: gather walls {row['gather']['wall_max']:.2%}, RMSE {row['gather']['rel_rmse']:.2%}, "
            f"{row['total_s']:.1f} s")
    contours = [M.rad.Contour(samples=s) for s in cfg["default_samples"]]
    contours.append(M.rad.Contour(samples=cfg["samples_default"], visibility_tol=None))  # the segments' mean alone
    for method in contours:
        row = default_row(M, scene, truth, form_factors=method)
        results["default_method"].append(row)
        log(f"  {_config_label(row)}: gather walls {row['gather']['wall_max']:.2%}, boxes "
            f"{row['gather']['box_max']:.2%}, RMSE {row['gather']['rel_rmse']:.2%}, {row['total_s']:.1f} s")
    log(f"== mitsuba-tutorials' cbox.xml layout at the defaults ({cfg['cbox_spp']} spp x 2 reference) ==")
    results["cbox"] = cbox_row(M, cfg["cbox_spp"])
    c = results["cbox"]
    log(f"  walls {c['wall_max']:.2%}, RMSE {c['rel_rmse']:.2%} (reference noise {c['reference']['noise_rel_rmse']:.2%}); "
        f"ds.render {c['first_s']:.1f} s, again {c['second_s']:.1f} s")
    log("== hierarchical radiosity: smallest element by count, and eps ==")
    results["hierarchical"] = []
    settings = [(c, None) for c in cfg["hierarchical_counts"]]
    settings += [(cfg["hierarchical_counts"][-1], e) for e in cfg["hierarchical_eps"]]
    for count, eps in settings:
        row = hierarchical_row(M, scene, truth, count, eps)
        results["hierarchical"].append(row)
        log(f"  count {count}, eps {row['eps']:g}: {row['leaves']} leaves, {row['links']} links, "
            f"{row['gather_pairs']} gather pairs; walls {row['gather']['wall_max']:.2%}, boxes "
            f"{row['gather']['box_max']:.2%}, RMSE {row['gather']['rel_rmse']:.2%}; {row['total_s']:.1f} s")
    log("== patch count (contour, 4 samples, direct) and the five solvers on each F ==")
    results["count"], results["solvers"] = [], []
    if cfg["sweep_count"] not in cfg["counts"]:
        raise ValueError(f"sweep_count {cfg['sweep_count']} must be one of the counts {cfg['counts']}")
    for count in cfg["counts"]:
        repeats = 3 if count <= 2000 else 1  # LU at 4000+ patches takes seconds a call
        renderer, B, row = run_config(M, scene, truth, count=count, samples=cfg["samples_default"], repeats=repeats,
                                      gather=True)
        row["loadavg_1min"] = (M.load_average() or [None])[0]  # other work on a shared machine skews times
        results["count"].append(row)
        log(f"  N={row['patches']}: walls {row['gouraud']['wall_max']:.2%} (flat {row['flat']['wall_max']:.2%}, "
            f"gather {row['gather']['wall_max']:.2%}, its RMSE {row['gather']['rel_rmse']:.2%}), "
            f"boxes {row['gouraud']['box_max']:.2%}, rel RMSE {row['gouraud']['rel_rmse']:.2%}; "
            f"unoccluded {row['unoccluded_s']:.2f} s, visibility {row['visibility_s']:.2f} s, "
            f"LU {row['solve_warm_s']:.2f} s (first {row['solve_first_s']:.2f} s)")
        rows = solver_sweep(M, scene, truth, renderer, B, row)
        results["solvers"] += rows
        for r in rows[1:]:
            log(f"    {r['method']:<12} {r['warm_s']:.3f} s (first {r['first_s']:.2f} s), {r['iterations']} it., "
                f"residual {r['residual']:.1e}, converged {r['converged']}, |B - B_LU| {r['b_rel_diff']:.1e}")
        if row["count_asked"] == cfg["sweep_count"]:
            sweep_row = row
        del renderer, B
    log(f"== visibility samples and form-factor methods at {cfg['sweep_count']} patches ==")
    results["samples"], results["method"] = [], []
    for s in cfg["samples"]:
        if s == cfg["samples_default"]:
            row = sweep_row
        else:
            _, _, row = run_config(M, scene, truth, count=cfg["sweep_count"], samples=s)
        results["samples"].append(row)
        log(f"  samples {s}: walls {row['gouraud']['wall_max']:.2%}, boxes {row['gouraud']['box_max']:.2%}, "
            f"visibility {row['visibility_s']:.2f} s")
    results["method"].append(sweep_row)
    for res in cfg["hemicube"]:
        _, _, row = run_config(M, scene, truth, count=cfg["sweep_count"], form_factors="hemicube", resolution=res)
        results["method"].append(row)
        log(f"  hemicube {res}: walls {row['gouraud']['wall_max']:.2%}, boxes {row['gouraud']['box_max']:.2%}, "
            f"{row['unoccluded_s']:.2f} + {row['visibility_s']:.2f} s")
    results["analysis"] = analyse(results)
    results["machine"]["loadavg_at_end"] = M.load_average()
    results["total_seconds"] = time.perf_counter() - t_start
    return results, M


def main(argv=None):
    sys.path.insert(0, str(HERE))
    from common import arguments  # here, not at the top: report.py loads tables() with the standard library only

    ap = arguments(__doc__, "counts up to 1000 and 256 spp (about a minute)")
    ap.add_argument("--plot", default=None, help="where to save the plot (default docs/radiosity.png; "
                    "with --quick next to the JSON)")
    ap.add_argument("--replot", action="store_true", help="no measurements: redraw the plot and print the "
                    "tables from the existing JSON")
    args = ap.parse_args(argv)
    if args.replot:
        import json

        name = "radiosity_quick" if args.quick else "radiosity"
        results = json.loads((Path(args.out) / f"{name}.json").read_text())
        default = Path(args.out) / f"{name}.png" if args.quick else ROOT / "docs" / "radiosity.png"
        png = plot(results, args.plot or default)
        for title, text in tables(results).items():
            print(f"\n{title}\n{text}")
        log(f"\nredrew {png}")
        return
    cfg = QUICK if args.quick else FULL
    results, M = run(cfg)
    name = "radiosity_quick" if args.quick else "radiosity"
    out = M.write_json(Path(args.out) / f"{name}.json", results, script=__file__, measures=M.measures)
    png = plot(results, args.plot or (Path(args.out) / f"{name}.png" if args.quick else ROOT / "docs" / "radiosity.png"))
    for title, text in tables(results).items():
        print(f"\n{title}\n{text}")
    log(f"\nwrote {out} and {png} ({results['total_seconds']:.0f} s)")


if __name__ == "__main__":
    main()
