#!/usr/bin/env python
"""What shading accuracy costs in time: every approximation knob against the exact sphere.

The scene is the built-in ``sphere`` (a unit sphere seen from distance 4, one
point light at (3, 4, 5) of intensity 40 with inverse-square attenuation, an
ambient light of 0.05, a classic-Phong material with k_d and k_s = 0.4). The
*reference* is the same shading code (``shading="phong"``) evaluated on the exact
analytic G-buffer ``sphere_gbuffer`` (per-pixel ray/sphere hit points and normals
``(p - c) / r``), in float64. Everything else is measured against it:

- tessellation (icosphere levels, uv-sphere resolutions) x shading algorithm
  (flat, gouraud, phong) x Phong exponent n: max abs error and relative RMSE on
  *interior* pixels, shading time per frame (float32 and float64) and the
  geometry-stage (``prepare``) time; log-log convergence slopes against the mean
  edge length h; the smallest icosphere level meeting < 0.1% relative RMSE;
- the effect set (``scene.effects``) at 512 x 512: a diffuse scene against the
  same geometry with specular, a point light (attenuation) and a spot light added,
  and the diffuse scene with every effect compiled in;
- supersampling s = 1..4 (whole image, silhouette included) against the exact
  sphere supersampled at s = 8;
- float32 against float64;
- a diagnostic family: the icospheres with *exact* vertex normals
  (``analytic_normals=True``), which separates the error of the mean-rule vertex
  normals from that of interpolating them.

Interior pixels: covered by the mesh *and* by the exact sphere (both seen from the
front), excluding the silhouette band where the exact normal has
``N . V < 0.2`` (``--cos-min``): there a pixel may be covered by one surface and
not the other, which is an edge-coverage error, not a shading error (the
supersampling benchmark measures that one).

Timing: shading stage only (``renderer(params)``), compile excluded (one call
first), median of ``--repeats`` calls with ``block_until_ready``. The exponent n
is a traced parameter, so one compiled renderer serves all n and the time is
measured once per (mesh, shading, dtype).

Usage:
    python benchmarks/shading_accuracy.py            # full run (~3-5 min on 2 cores)
    python benchmarks/shading_accuracy.py --quick    # fewer meshes and repeats (< 1 min)

Writes ``<out>/shading_accuracy.json`` and ``<out>/shading_accuracy.png``
(``shading_accuracy_quick.*`` with ``--quick``, so a quick run never replaces the full results).
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import jax

# The reference must be float64; this is a script, so the switch is set here and
# not in library code.
jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import diffshade as ds  # noqa: E402
from diffshade.render import Film  # noqa: E402
from diffshade.scene.mesh import icosphere, uv_sphere  # noqa: E402
from diffshade.render import cast_floats  # noqa: E402
from diffshade.scene import EFFECTS  # noqa: E402
from diffshade.visibility import sphere_gbuffer  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, arguments, load_average, machine_info, time_interleaved, time_once, write_json  # noqa: E402

#: The sources whose change could change these figures (recorded and hashed in the JSON).
MEASURES = RENDER_PIPELINE

F64, F32 = jnp.float64, jnp.float32
SHADINGS = ("flat", "gouraud", "phong")
EXPONENTS = (10.0, 50.0, 200.0)
TOLERANCE = 1e-3  # 0.1% relative RMSE on interior pixels


# ----------------------------------------------------------------------------------
# Scenes and error measures
# ----------------------------------------------------------------------------------


def sphere_scene(mesh, n, width, height):
    """The built-in sphere scene with its mesh replaced by ``mesh`` and exponent ``n``."""
    base = ds.scenes.builtin("sphere", width=width, height=height, n=n, level=0)
    return ds.Scene(base.camera, [ds.Shape(mesh, base.shapes[0].material, name="sphere")], base.lights, base.ambient)


def with_exponent(params, n, dtype=F64):
    return eqx.tree_at(lambda p: p.materials[0].n, params, jnp.asarray(n, dtype=dtype))


def mesh_stats(mesh):
    f = np.asarray(mesh.faces)
    e = np.unique(np.sort(np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]]), axis=1), axis=0)
    v = np.asarray(mesh.vertices)
    lengths = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    return {
        "faces": int(f.shape[0]),
        "vertices": int(v.shape[0]),
        "edges": int(e.shape[0]),
        "h_mean_edge": float(lengths.mean()),
        "h_max_edge": float(lengths.max()),
        "inv_sqrt_faces": float(1.0 / np.sqrt(f.shape[0])),
    }


def interior_mask(exact_gbuf, mesh_gbuf, cos_min):
    exact_front = np.asarray(exact_gbuf.front)
    cos_nv = np.sum(np.asarray(exact_gbuf.shading_normal) * np.asarray(exact_gbuf.view_dir), axis=-1)
    return exact_front & np.asarray(mesh_gbuf.front) & (cos_nv >= cos_min)


def error_measures(image, reference, mask=None):
    """Max abs error and relative RMSE ``sqrt(mean((a - b)^2)) / sqrt(mean(b^2))`` (all channels)."""
    a = np.asarray(image, dtype=np.float64)
    b = np.asarray(reference, dtype=np.float64)
    if mask is not None:
        a, b = a[mask], b[mask]
    d = a - b
    return {
        "max_abs": float(np.max(np.abs(d))),
        "rel_rmse": float(np.sqrt(np.mean(d * d)) / np.sqrt(np.mean(b * b))),
    }


def max_rel_diff(image, reference, mask):
    a = np.asarray(image, dtype=np.float64)[mask]
    b = np.asarray(reference, dtype=np.float64)[mask]
    return float(np.max(np.abs(a - b) / np.maximum(np.abs(b), np.finfo(np.float64).tiny)))


def slope(h, err):
    """Least-squares slope of log(err) against log(h)."""
    h, err = np.asarray(h, float), np.asarray(err, float)
    ok = err > 0
    if ok.sum() < 2:
        return None
    return float(np.polyfit(np.log(h[ok]), np.log(err[ok]), 1)[0])


def log(msg):
    print(msg, flush=True)


# ----------------------------------------------------------------------------------
# Benchmarks
# ----------------------------------------------------------------------------------


def tessellation_sweep(meshes, size, exponents, cos_min, repeats):
    """Every mesh x shading x exponent against the exact sphere (see module docstring)."""
    rows = []
    exact_renderer = None
    references = {}
    for family, knob, mesh in meshes:
        label = f"{family}(level={knob})" if family.startswith("icosphere") else f"uv_sphere({knob[0]}x{knob[1]})"
        scene = sphere_scene(mesh, exponents[0], size, size)
        params = scene.params
        renderer, t_first = time_once(ds.prepare, scene, shading="phong", dtype=F64)
        _, t_again = time_once(ds.prepare, scene, shading="phong", dtype=F64)
        if exact_renderer is None:
            exact_gbuf = sphere_gbuffer(scene.camera, (0.0, 0.0, 0.0), 1.0, dtype=F64)
            exact_renderer = eqx.tree_at(lambda r: r.gbuffer, renderer, exact_gbuf)
            references = {n: np.asarray(exact_renderer(with_exponent(params, n))) for n in exponents}
        mask = interior_mask(exact_renderer.gbuffer, renderer.gbuffer, cos_min)
        stats = mesh_stats(mesh)
        log(f"{label}: {stats['faces']} faces, prepare {t_first:.2f} s first / {t_again:.2f} s again")
        shadings = SHADINGS if family != "icosphere_analytic" else ("gouraud", "phong")
        r64 = {sh: dataclasses.replace(renderer, shading=sh) for sh in shadings}
        r32 = {sh: cast_floats(r, F32) for sh, r in r64.items()}
        p50_64 = with_exponent(params, 50.0, F64)
        p50_32 = cast_floats(p50_64, F32)
        fns = {}
        for sh in shadings:
            fns[(sh, "float64")] = lambda r=r64[sh]: r(p50_64)
            fns[(sh, "float32")] = lambda r=r32[sh]: r(p50_32)
        timing = time_interleaved(fns, repeats)
        for shading in shadings:
            t64, t32 = timing[(shading, "float64")], timing[(shading, "float32")]
            for n in exponents:
                img64 = np.asarray(r64[shading](with_exponent(params, n, F64)))
                img32 = np.asarray(r32[shading](with_exponent(params, n, F32)))
                err = error_measures(img64, references[n], mask)
                err32 = error_measures(img32, references[n], mask)
                rows.append(
                    {
                        "family": family,
                        "knob": knob,
                        "label": label,
                        **stats,
                        "shading": shading,
                        "n": n,
                        "interior_pixels": int(mask.sum()),
                        "max_abs_error": err["max_abs"],
                        "rel_rmse": err["rel_rmse"],
                        "rel_rmse_float32": err32["rel_rmse"],
                        "max_rel_diff_f32_vs_f64": max_rel_diff(img32, img64, mask),
                        "ms_per_frame_float64": t64["median_ms"],
                        "ms_per_frame_float32": t32["median_ms"],
                        "timing_float64": t64,
                        "timing_float32": t32,
                        # first call for this mesh (compiles any raster shapes not seen before) and a repeat
                        "prepare_s_first": t_first,
                        "prepare_s": t_again,
                    }
                )
            r = rows[-len(exponents) :]
            log(
                f"    {shading:8s} f32 {t32['median_ms']:7.2f} ms  f64 {t64['median_ms']:7.2f} ms  rel RMSE "
                + "  ".join(f"n={int(x['n'])}: {x['rel_rmse']:.2e}" for x in r)
            )
    return rows, exact_renderer


def convergence(rows, exponents):
    out = []
    for family in ("icosphere", "uv_sphere", "icosphere_analytic"):
        for shading in SHADINGS:
            for n in exponents:
                sel = sorted(
                    (r for r in rows if r["family"] == family and r["shading"] == shading and r["n"] == n),
                    key=lambda r: r["faces"],
                )
                if len(sel) < 2:
                    continue
                h = [r["h_mean_edge"] for r in sel]
                fine = sel[-3:]
                out.append(
                    {
                        "family": family,
                        "shading": shading,
                        "n": n,
                        "points": len(sel),
                        "slope_rel_rmse_all": slope(h, [r["rel_rmse"] for r in sel]),
                        "slope_rel_rmse_finest3": slope(
                            [r["h_mean_edge"] for r in fine], [r["rel_rmse"] for r in fine]
                        ),
                        "slope_max_abs_all": slope(h, [r["max_abs_error"] for r in sel]),
                        "slope_max_abs_finest3": slope(
                            [r["h_mean_edge"] for r in fine], [r["max_abs_error"] for r in fine]
                        ),
                    }
                )
    return out


def smallest_levels(rows, exponents, tolerance, family="icosphere"):
    """Smallest icosphere level meeting ``rel_rmse < tolerance``, per shading and n (None: none tried does)."""
    out = {}
    for shading in SHADINGS:
        for n in exponents:
            levels = sorted(
                (r["knob"], r["rel_rmse"])
                for r in rows
                if r["family"] == family and r["shading"] == shading and r["n"] == n
            )
            if not levels:
                continue
            ok = [lvl for lvl, e in levels if e < tolerance]
            out[f"{shading}/n={int(n)}"] = ok[0] if ok else None
    return out


def effects_benchmark(size, level, repeats):
    """The diffuse scene against the same geometry with more effects, ms per frame."""
    base = ds.scenes.builtin("diffuse", width=size, height=size, level=level)
    color = (0.8, 0.5, 0.3)
    specular = ds.Phong(kd=color, ka=color, ks=0.4, n=50.0)
    directional = base.lights[0]
    point = ds.PointLight(position=(3.0, 4.0, 5.0), intensity=40.0)
    spot = ds.SpotLight(position=(-3.0, 3.0, 2.0), direction=(3.0, -3.0, -2.0), intensity=20.0, cutoff_angle=25.0)
    mesh = base.shapes[0].mesh

    def scene(material, lights):
        return ds.Scene(base.camera, [ds.Shape(mesh, material, name="sphere")], lights)

    cases = [
        ("diffuse (Lambertian, directional)", base, None),
        ("diffuse scene, every effect compiled in", base, EFFECTS),
        ("+ specular (k_s = 0.4, n = 50)", scene(specular, [directional]), None),
        ("+ point light (attenuation)", scene(specular, [directional, point]), None),
        ("+ spot light", scene(specular, [directional, point, spot]), None),
    ]
    built = []
    for name, sc, forced in cases:
        renderer, t_prep = time_once(ds.prepare, sc, effects=forced, dtype=F64)
        params = sc.params
        built.append((name, sc, forced, renderer, params, cast_floats(renderer, F32), cast_floats(params, F32), t_prep))
    fns = {}
    for name, _, _, r64, p64, r32, p32, _ in built:
        fns[(name, "float32")] = lambda r=r32, p=p32: r(p)
        fns[(name, "float64")] = lambda r=r64, p=p64: r(p)
    timing = time_interleaved(fns, repeats)
    rows = []
    reference_image = None
    for name, sc, forced, renderer, params, r32, p32, t_prep in built:
        t32, t64 = timing[(name, "float32")], timing[(name, "float64")]
        jaxpr = str(r32.jaxpr(p32))
        img = np.asarray(renderer(params))
        row = {
            "case": name,
            "effects": sorted(renderer.effects),
            "lights": [type(light).__name__ for light in sc.lights],
            "ms_per_frame_float32": t32["median_ms"],
            "ms_per_frame_float64": t64["median_ms"],
            "timing_float32": t32,
            "timing_float64": t64,
            "prepare_s": t_prep,
            "jaxpr_has_pow": " pow " in jaxpr or "pow[" in jaxpr,
            "jaxpr_lines": jaxpr.count("\n"),
        }
        if reference_image is None:
            reference_image = img
        elif forced is not None:
            row["max_abs_diff_vs_specialised"] = float(np.max(np.abs(img - reference_image)))
        rows.append(row)
        log(f"  {name:42s} f32 {t32['median_ms']:7.2f} ms  f64 {t64['median_ms']:7.2f} ms  {sorted(renderer.effects)}")
    return rows


def supersampling_benchmark(size, level, factors, reference_factor, n, repeats):
    """Phong on icosphere(level) at s x s samples per pixel, whole image, against the exact sphere at s = 8."""
    scene = sphere_scene(icosphere(level=level), n, size, size)
    params = scene.params
    exact_ref_gbuf = sphere_gbuffer(scene.camera, supersample=reference_factor, dtype=F64)
    exact_ref = None
    built = []
    for s in factors:
        renderer, t_prep = time_once(ds.prepare, scene, shading="phong", supersample=s, dtype=F64)
        if exact_ref is None:
            exact_r = dataclasses.replace(renderer, gbuffer=exact_ref_gbuf, film=Film.whole(renderer.film.rfilter, reference_factor, size, size))
            exact_ref = np.asarray(exact_r(params))
        exact_s = dataclasses.replace(renderer, gbuffer=sphere_gbuffer(scene.camera, supersample=s, dtype=F64))
        img = np.asarray(renderer(params))
        img_exact_s = np.asarray(exact_s(params))
        built.append((s, renderer, t_prep, img, img_exact_s))
    p32 = cast_floats(params, F32)
    fns = {}
    for s, renderer, *_ in built:
        fns[(s, "float32")] = lambda r=cast_floats(renderer, F32): r(p32)
        fns[(s, "float64")] = lambda r=renderer: r(params)
    timing = time_interleaved(fns, repeats)
    rows = []
    for s, renderer, t_prep, img, img_exact_s in built:
        t32, t64 = timing[(s, "float32")], timing[(s, "float64")]
        total = error_measures(img, exact_ref)
        aliasing = error_measures(img_exact_s, exact_ref)
        tess = error_measures(img, img_exact_s)
        rows.append(
            {
                "s": s,
                "samples_per_pixel": s * s,
                "rel_rmse_vs_exact_s8": total["rel_rmse"],
                "max_abs_vs_exact_s8": total["max_abs"],
                "exact_s_rel_rmse_vs_exact_s8": aliasing["rel_rmse"],
                "mesh_vs_exact_same_s_rel_rmse": tess["rel_rmse"],
                "ms_per_frame_float32": t32["median_ms"],
                "ms_per_frame_float64": t64["median_ms"],
                "timing_float32": t32,
                "timing_float64": t64,
                "prepare_s": t_prep,
            }
        )
        log(
            f"  s={s}: rel RMSE vs exact s={reference_factor} {total['rel_rmse']:.2e} (exact at s: "
            f"{aliasing['rel_rmse']:.2e}, mesh vs exact at s: {tess['rel_rmse']:.2e}); "
            f"f32 {t32['median_ms']:.2f} ms, f64 {t64['median_ms']:.2f} ms, prepare {t_prep:.2f} s"
        )
    return rows


# ----------------------------------------------------------------------------------
# Plot
# ----------------------------------------------------------------------------------


def plot(results, path):
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.ticker  # noqa: PLC0415
    import matplotlib.pyplot as plt  # noqa: PLC0415

    rows = results["tessellation"]
    exps = results["config"]["exponents"]
    colors = {"flat": "tab:red", "gouraud": "tab:orange", "phong": "tab:blue"}
    styles = {"icosphere": ("-", "o"), "uv_sphere": ("--", "s"), "icosphere_analytic": (":", "^")}
    fig, axes = plt.subplots(2, 3, figsize=(16, 9.5))

    def plain_log_x(ax):
        ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())

    def lines(ax, n, xkey):
        for family, (ls, mk) in styles.items():
            for shading in SHADINGS:
                sel = sorted(
                    (r for r in rows if r["family"] == family and r["shading"] == shading and r["n"] == n),
                    key=lambda r: r["faces"],
                )
                if sel:
                    ax.loglog(
                        [r[xkey] for r in sel],
                        [r["rel_rmse"] for r in sel],
                        ls=ls,
                        marker=mk,
                        ms=4,
                        color=colors[shading],
                        label=f"{shading}, {family}",
                    )
        ax.axhline(TOLERANCE, color="k", lw=0.8, ls=":", label="0.1%")
        ax.grid(True, which="both", alpha=0.3)

    for k, n in enumerate(exps[:3]):
        ax = axes[0, k]
        lines(ax, n, "faces")
        ax.set_title(f"interior rel. RMSE vs faces, n = {int(n)}")
        ax.set_xlabel("faces")
        ax.set_ylabel("relative RMSE (interior pixels)")
        if k == 0:
            ax.legend(fontsize=7)

    ax = axes[1, 0]
    lines(ax, 50.0 if 50.0 in exps else exps[0], "ms_per_frame_float32")
    plain_log_x(ax)
    ax.set_title("error vs shading time (n = 50, float32)")
    ax.set_xlabel("ms per frame (shading stage, float32)")
    ax.set_ylabel("relative RMSE (interior pixels)")

    ax = axes[1, 1]
    ss = results["supersampling"]["rows"]
    t = [r["ms_per_frame_float32"] for r in ss]
    ax.loglog(t, [r["rel_rmse_vs_exact_s8"] for r in ss], "o-", label="mesh at s vs exact at s=8")
    ax.loglog(t, [r["exact_s_rel_rmse_vs_exact_s8"] for r in ss], "s--", label="exact at s vs exact at s=8")
    for r, x in zip(ss, t):
        ax.annotate(f"s={r['s']}", (x, r["rel_rmse_vs_exact_s8"]), textcoords="offset points", xytext=(4, 4), fontsize=8)
    plain_log_x(ax)
    ax.set_title(f"supersampling, whole image (phong, icosphere level {results['supersampling']['level']})")
    ax.set_xlabel("ms per frame (float32)")
    ax.set_ylabel("relative RMSE (whole image)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)

    ax = axes[1, 2]
    eff = results["effects"]["rows"]
    y = np.arange(len(eff))
    ax.barh(y - 0.2, [r["ms_per_frame_float32"] for r in eff], height=0.4, label="float32")
    ax.barh(y + 0.2, [r["ms_per_frame_float64"] for r in eff], height=0.4, label="float64")
    ax.set_yticks(y, [r["case"] for r in eff], fontsize=7)
    ax.invert_yaxis()
    ax.set_xlabel("ms per frame")
    ax.set_title(f"effects, {results['effects']['size']}x{results['effects']['size']}")
    ax.legend(fontsize=8)

    fig.suptitle(
        f"diffshade shading accuracy vs time ({results['config']['size']}x{results['config']['size']}, "
        f"{results['machine']['cpu_count']} CPU cores)"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------


def main(argv=None):
    ap = arguments(__doc__, "fewer meshes, repeats and supersampling factors (< 1 min)",
                   formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=256, help="film width = height of the accuracy scenes (256)")
    ap.add_argument("--effects-size", type=int, default=512, help="film size of the effects timing (512)")
    ap.add_argument("--repeats", type=int, default=None, help="timed calls per measurement (default 15, quick 5)")
    ap.add_argument("--cos-min", type=float, default=0.2, help="interior pixels: exact N.V >= this (0.2)")
    ap.add_argument("--ss-level", type=int, default=4, help="icosphere level of the supersampling benchmark (4)")
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    repeats = args.repeats or (5 if args.quick else 15)
    if args.quick:
        ico_levels = (1, 2, 3, 4, 5)
        uv_res = ((8, 16), (32, 64))
        factors = (1, 2, 4)
        analytic_levels = ()
    else:
        ico_levels = (1, 2, 3, 4, 5, 6)
        uv_res = ((8, 16), (16, 32), (32, 64), (64, 128), (128, 256))
        factors = (1, 2, 3, 4)
        analytic_levels = (1, 2, 3, 4, 5, 6)
    meshes = [("icosphere", lvl, icosphere(level=lvl)) for lvl in ico_levels]
    meshes += [("uv_sphere", res, uv_sphere(rings=res[0], segments=res[1])) for res in uv_res]
    # Diagnostic: the same icospheres with exact vertex normals, separating the error of
    # the mean-rule vertex normals from that of interpolating them.
    meshes += [("icosphere_analytic", lvl, icosphere(level=lvl, analytic_normals=True)) for lvl in analytic_levels]

    results = {
        "benchmark": "shading_accuracy",
        "machine": machine_info(),
        "config": {
            "quick": args.quick,
            "size": args.size,
            "exponents": list(EXPONENTS),
            "repeats": repeats,
            "tolerance_rel_rmse": TOLERANCE,
            "interior": f"covered by mesh and exact sphere (front), exact N.V >= {args.cos_min}",
            "cos_min": args.cos_min,
            "reference": "shading='phong' on sphere_gbuffer (exact ray/sphere hits and normals), float64",
            "timing": "shading stage renderer(params), compile excluded, median of repeats, block_until_ready",
            "scene": "diffshade.scenes.builtin('sphere') with the mesh replaced",
        },
    }

    log(f"== tessellation x shading x n at {args.size}x{args.size} ==")
    rows, _ = tessellation_sweep(meshes, args.size, EXPONENTS, args.cos_min, repeats)
    results["tessellation"] = rows
    results["convergence"] = convergence(rows, EXPONENTS)
    results["smallest_icosphere_level_below_tolerance"] = smallest_levels(rows, EXPONENTS, TOLERANCE)
    results["smallest_icosphere_level_below_tolerance_analytic_normals"] = smallest_levels(
        rows, EXPONENTS, TOLERANCE, "icosphere_analytic"
    )
    default = ds.scenes.DEFAULT_SPHERE_LEVEL
    results["default_sphere_level"] = {
        "DEFAULT_SPHERE_LEVEL": default,
        **{
            f"phong/n={int(n)}_rel_rmse": next(
                (
                    r["rel_rmse"]
                    for r in rows
                    if r["family"] == "icosphere" and r["knob"] == default and r["shading"] == "phong" and r["n"] == n
                ),
                None,
            )
            for n in EXPONENTS
        },
    }
    for c in results["convergence"]:
        log(
            f"  slope {c['family']:9s} {c['shading']:8s} n={int(c['n']):3d}: rel RMSE {c['slope_rel_rmse_all']:.2f} "
            f"(finest 3: {c['slope_rel_rmse_finest3']:.2f}), max abs {c['slope_max_abs_all']:.2f}"
        )
    log(f"  smallest icosphere level < {TOLERANCE:.1%}: {results['smallest_icosphere_level_below_tolerance']}")

    fp = [
        {
            "shading": r["shading"],
            "n": r["n"],
            "ms_per_frame_float32": r["ms_per_frame_float32"],
            "ms_per_frame_float64": r["ms_per_frame_float64"],
            "speedup_f32": r["ms_per_frame_float64"] / r["ms_per_frame_float32"],
            "max_rel_diff_f32_vs_f64": r["max_rel_diff_f32_vs_f64"],
            "rel_rmse_float32": r["rel_rmse_float32"],
            "rel_rmse_float64": r["rel_rmse"],
        }
        for r in rows
        if r["family"] == "icosphere" and r["knob"] == max(lvl for lvl in ico_levels if lvl <= default)
    ]
    results["float32_vs_float64"] = {"level": max(lvl for lvl in ico_levels if lvl <= default), "rows": fp}

    log(f"== effects at {args.effects_size}x{args.effects_size} ==")
    results["effects"] = {
        "size": args.effects_size,
        "level": default,
        "rows": effects_benchmark(args.effects_size, default, repeats),
    }

    log(f"== supersampling (phong, icosphere level {args.ss_level}, n=50) ==")
    results["supersampling"] = {
        "level": args.ss_level,
        "n": 50.0,
        "reference_s": 8,
        "measure": "relative RMSE over the whole image (silhouette and background included)",
        "rows": supersampling_benchmark(args.size, args.ss_level, factors, 8, 50.0, repeats),
    }

    results["total_seconds"] = time.perf_counter() - t_start
    results["machine"]["loadavg_at_end"] = load_average()
    out = Path(args.out)
    stem = "shading_accuracy_quick" if args.quick else "shading_accuracy"  # a quick run never overwrites the full one
    path = write_json(out / f"{stem}.json", results, script=__file__, measures=MEASURES)
    plot(results, out / f"{stem}.png")
    log(f"wrote {path} and {out / f'{stem}.png'} in {results['total_seconds']:.0f} s")
    return results


if __name__ == "__main__":
    main()
