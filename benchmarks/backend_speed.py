#!/usr/bin/env python
"""The geometry stage's two back-ends, timed: JAX (z-buffer, brute force) vs Mitsuba/Dr.Jit (BVH).

1. **Primary visibility.** ``diffshade.visibility._raster.rasterize`` (float64, as the
   G-buffer uses it under x64) against ``diffshade.visibility._mitsuba.trace_primary``
   on unit icospheres of levels 0..7 (20 .. 327,680 triangles) seen from
   ``(0, 0.5, 3)`` with fov 45 (the sphere covers ~55% of the film), on films of
   64^2, 256^2 and 512^2. Both produce the same ``Fragments``; the number of
   pixels whose face ids differ is recorded too (float32 edge calls in Mitsuba).
   Mitsuba's scene (BVH) build is timed apart, on an empty cache
   (``build_ms``, median of 3 builds per mesh), and then cached: ``median_ms`` is a call on a built scene;
   ``once_ms = build_ms + median_ms`` is what a geometry stage that runs once
   pays. ``cast_ms`` is Mitsuba's cast alone (``_cast_primary``, float32 hits,
   no float64 refinement), to show where the rest of ``trace_primary`` goes.
2. **Shadow rays.** ``MitsubaBackend.occluded`` against the brute-force JAX
   ``JaxBackend.occluded`` (``diffshade.visibility``'s one ray-query interface), for
   N rays from points on a floor under the sphere toward a point light, with
   tmax the distance to the light, over N x F.

Timing (benchmarks/common.py): each compared pair is timed interleaved (A, B,
A, B, ...) after two warm-up calls (compilation excluded; ``first_call_ms``
has it), median of ``--repeats`` (default 5) calls.

Budget rule (keeps the run under ~5 minutes on 2 cores): a JAX cell is run only
if its predicted median is at most ``--budget`` seconds (default 3.0). The
prediction scales the time of the largest measured cell on the same film
linearly in the triangle count (primary rays), or divides rays x triangles by
the pair rate (pairs per second) of the latest measured cell, the one with the
most triangles so far (shadow rays, whose brute-force rate falls as the
triangle count grows, and is low for tiny meshes padded to a chunk). Skipped cells are listed
in the JSON with their prediction.

``crossover``: per film (primary) or ray count (shadow), the smallest triangle
count from which Mitsuba is faster in every larger cell measured, and that
count times the pixels (rays); ``steady`` compares per-call medians,
``once`` adds Mitsuba's scene build to its side; ``primary_once_faces_x_pixels``
is the largest such product over the films (a default threshold for a
geometry stage that runs once; ``upper_bound`` where Mitsuba already wins in
the smallest cell). ``mitsuba_startup_ms`` is Mitsuba's one-time start-up in a
process (variant, LLVM, first kernels), kept out of every cell; the JAX
rasterizer's one-time compilation is in ``jax_first_call_ms`` of the first cell.

Usage:
    python benchmarks/backend_speed.py [--repeats 5] [--budget 2.0] [--out benchmarks/results]

Writes ``<out>/backend_speed.json`` and prints a table.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)  # the geometry stage in float64, as in the tests and fits

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import GEOMETRY_STAGE, load_average, machine_info, time_interleaved, write_json  # noqa: E402

#: The sources whose change could change these figures (recorded and hashed in the JSON).
MEASURES = GEOMETRY_STAGE

from diffshade.visibility import _mitsuba as drjit_backend  # noqa: E402
from diffshade import geometry  # noqa: E402
from diffshade.visibility import JaxBackend, MitsubaBackend, rasterize  # noqa: E402
from diffshade.scene.camera import Camera  # noqa: E402

LEVELS = (0, 1, 2, 3, 4, 5, 6, 7)  # icosphere: 20 * 4**level triangles, 20 .. 327,680
FILMS = (64, 256, 512)
SHADOW_RAYS = (1_024, 16_384, 262_144)
SHADOW_LEVELS = (0, 2, 4, 6, 7)
LIGHT = np.array([2.0, 4.0, 1.5])
RESULTS = Path(__file__).resolve().parent / "results"


def sphere(level):
    m = geometry.icosphere(level=level)
    return np.asarray(m.vertices, np.float64), np.asarray(m.faces, np.int64)


def build_ms(vertices, faces, repeats=3):
    """Mitsuba scene build time (ms), median of ``repeats`` builds each on an empty cache; leaves it cached."""
    times = []
    for _ in range(repeats):
        drjit_backend._scenes.clear()
        t0 = time.perf_counter()
        drjit_backend.build_scene(vertices, faces)
        times.append(time.perf_counter() - t0)
    return 1e3 * float(np.median(times))


def jax_occluded():
    """The JAX back-end's brute-force ``occluded`` query, as a function of (o, d, tmax, v, f)."""
    return lambda o, d, tmax, v, f: JaxBackend(v, f).occluded(o, d, tmax)


def mitsuba_occluded(o, d, tmax, v, f):
    """The Mitsuba back-end's ``occluded`` query (its BVH found in the scene cache)."""
    return MitsubaBackend(v, f).occluded(o, d, tmax)


def crossover(rows, size_key, faces_key="faces", mitsuba="mitsuba_ms", jax_key="jax_ms"):
    """Per ``size_key`` value: the smallest face count from which Mitsuba wins in every larger measured cell."""
    out = []
    for size in sorted({r[size_key] for r in rows}):
        cells = sorted((r for r in rows if r[size_key] == size and r.get(jax_key) is not None), key=lambda r: r[faces_key])
        wins = [r[mitsuba] < r[jax_key] for r in cells]
        first = None
        for k in range(len(cells)):
            if all(wins[k:]):
                first = k
                break
        entry = {size_key: size, "measured_up_to_faces": cells[-1][faces_key] if cells else None}
        if first is None:
            entry.update(faces=None, note="JAX faster in the largest measured cell")
        else:
            entry.update(faces=cells[first][faces_key], faces_x_size=cells[first][faces_key] * size,
                         jax_faster_below=cells[first - 1][faces_key] if first > 0 else None,
                         # Mitsuba already wins in the smallest cell: the crossover is at or below it.
                         upper_bound=first == 0)  # fmt: skip
        out.append(entry)
    return out


def primary(repeats, budget):
    rows, skipped = [], []
    meshes = {level: sphere(level) for level in LEVELS}
    builds = {level: build_ms(*meshes[level]) for level in LEVELS}  # once per mesh, whatever the film
    for res in FILMS:
        camera = Camera.look_at((0.0, 0.5, 3.0), (0.0, 0.0, 0.0), fov=45.0, width=res, height=res)
        last = None  # (faces, median s) of the largest JAX cell on this film
        for level in LEVELS:
            v, f = meshes[level]
            F = len(f)
            b_ms = builds[level]
            drjit_backend.build_scene(v, f)  # cached again (the cache holds only a few scenes)
            predicted = None if last is None else last[1] * F / last[0]
            fns = {
                "mitsuba": lambda: drjit_backend.trace_primary(camera, v, f),
                "cast": lambda: drjit_backend._cast_primary(camera, v, f),
            }
            run_jax = predicted is None or predicted <= budget
            if run_jax:
                fns["jax"] = lambda: rasterize(camera, v, f)
            t = time_interleaved(fns, repeats=repeats)
            row = {
                "film": res, "pixels": res * res, "faces": F, "level": level,
                "mitsuba_ms": t["mitsuba"]["median_ms"], "mitsuba_min_ms": t["mitsuba"]["min_ms"],
                "mitsuba_first_call_ms": t["mitsuba"]["first_call_ms"], "cast_ms": t["cast"]["median_ms"],
                "build_ms": b_ms, "mitsuba_once_ms": b_ms + t["mitsuba"]["median_ms"],
            }  # fmt: skip
            if run_jax:
                a = drjit_backend.trace_primary(camera, v, f)
                r = rasterize(camera, v, f)
                row.update(
                    jax_ms=t["jax"]["median_ms"], jax_min_ms=t["jax"]["min_ms"], jax_first_call_ms=t["jax"]["first_call_ms"],
                    face_id_mismatch=int(np.sum(a.face_id != np.asarray(r.face_id))),
                    coverage=float(np.mean(a.face_id >= 0)),
                )  # fmt: skip
                last = (F, t["jax"]["median_ms"] / 1e3)
            else:
                row["jax_ms"] = None
                skipped.append({"film": res, "faces": F, "predicted_jax_s": predicted})
            rows.append(row)
            jax_txt = f"{row['jax_ms']:9.1f}" if run_jax else f"  skipped (predicted {predicted:.1f} s)"
            print(
                f"primary {res:4d}^2 x {F:7d} tris: jax {jax_txt} ms   mitsuba {row['mitsuba_ms']:8.1f} ms"
                f" (cast {row['cast_ms']:7.1f}, build {b_ms:7.1f})   mismatch {row.get('face_id_mismatch', '-')}",
                flush=True,
            )
    return rows, skipped


def shadow(repeats, budget):
    brute = jax_occluded()
    rows, skipped = [], []
    rng = np.random.default_rng(0)
    rate = None  # JAX pairs per second of the latest measured cell
    for level in SHADOW_LEVELS:
        v, f = sphere(level)
        F = len(f)
        b_ms = build_ms(v, f)
        for N in SHADOW_RAYS:
            # Points on the floor y = -1.2 around the sphere, toward a point light.
            o = np.c_[rng.uniform(-3, 3, N), np.full(N, -1.2), rng.uniform(-3, 3, N)]
            to_light = LIGHT - o
            tmax = np.linalg.norm(to_light, axis=1)
            d = to_light / tmax[:, None]
            fns = {"mitsuba": lambda: mitsuba_occluded(o, d, tmax, v, f)}
            predicted = None if rate is None else N * F / rate
            run_jax = brute is not None and (predicted is None or predicted <= budget)
            if run_jax:
                fns["jax"] = lambda: brute(o, d, tmax, v, f)
            t = time_interleaved(fns, repeats=repeats)
            ours = mitsuba_occluded(o, d, tmax, v, f)
            row = {
                "rays": N, "faces": F, "level": level, "build_ms": b_ms,
                "mitsuba_ms": t["mitsuba"]["median_ms"], "mitsuba_min_ms": t["mitsuba"]["min_ms"],
                "mitsuba_once_ms": b_ms + t["mitsuba"]["median_ms"], "occluded_fraction": float(ours.mean()),
            }  # fmt: skip
            if run_jax:
                ref = np.asarray(brute(o, d, tmax, v, f))
                row.update(jax_ms=t["jax"]["median_ms"], jax_min_ms=t["jax"]["min_ms"],
                           jax_first_call_ms=t["jax"]["first_call_ms"], disagree=int(np.sum(ref != ours)))  # fmt: skip
                # The latest cell's rate (the largest F so far): the rate falls as F grows.
                rate = N * F / (t["jax"]["median_ms"] / 1e3)
            else:
                row["jax_ms"] = None
                if brute is not None:
                    skipped.append({"rays": N, "faces": F, "predicted_jax_s": predicted})
            rows.append(row)
            jax_txt = f"{row['jax_ms']:9.1f}" if run_jax else ("  skipped" if brute is not None else "  (no JAX occluded)")
            print(
                f"shadow {N:7d} rays x {F:7d} tris: jax {jax_txt} ms   mitsuba {row['mitsuba_ms']:8.1f} ms"
                f" (build {b_ms:7.1f})   disagree {row.get('disagree', '-')}",
                flush=True,
            )
    return rows, skipped, brute is not None


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--budget", type=float, default=3.0, help="largest predicted JAX median (s) that is run")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args(argv)

    t_start = time.perf_counter()
    info = machine_info()
    # Mitsuba's one-time start-up (variant, LLVM, first kernels) outside every timed cell.
    t0 = time.perf_counter()
    v0, f0 = sphere(0)
    drjit_backend.build_scene(v0, f0)
    drjit_backend.trace_primary(Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 0.0), width=8, height=8), v0, f0)
    mitsuba_occluded(np.array([[0.0, 0.0, 3.0]]), np.array([[0.0, 0.0, -1.0]]), np.inf, v0, f0)
    mitsuba_startup_ms = 1e3 * (time.perf_counter() - t0)
    prim_rows, prim_skipped = primary(args.repeats, args.budget)
    shadow_rows, shadow_skipped, have_brute = shadow(args.repeats, args.budget)
    wall = time.perf_counter() - t_start

    import drjit as dr  # noqa: PLC0415
    import mitsuba as mi  # noqa: PLC0415

    data = {
        "what": __doc__.split("\n\n")[0],
        "machine": info | {"mitsuba": mi.__version__, "drjit": dr.__version__, "variant": drjit_backend.VARIANT,
                           "loadavg_at_end": load_average()},  # fmt: skip
        "settings": {"repeats": args.repeats, "budget_s": args.budget, "levels": LEVELS, "films": FILMS,
                     "shadow_rays": SHADOW_RAYS, "shadow_levels": SHADOW_LEVELS, "jax_dtype": "float64",
                     "camera": "look_at((0, 0.5, 3), (0, 0, 0)), fov_x 45; unit icosphere",
                     "shadow_setup": "origins uniform on the floor y = -1.2, |x|, |z| < 3; point light at (2, 4, 1.5)",
                     "jax_shadow_baseline": "diffshade.visibility.JaxBackend.occluded" if have_brute else None},  # fmt: skip
        "primary": prim_rows,
        "shadow": shadow_rows,
        "skipped_by_budget": {"primary": prim_skipped, "shadow": shadow_skipped},
        "crossover": {
            "primary_steady": crossover(prim_rows, "pixels"),
            "primary_once": crossover(prim_rows, "pixels", mitsuba="mitsuba_once_ms"),
            "shadow_steady": crossover(shadow_rows, "rays") if have_brute else None,
            "shadow_once": crossover(shadow_rows, "rays", mitsuba="mitsuba_once_ms") if have_brute else None,
        },
        "mitsuba_startup_ms": mitsuba_startup_ms,
        "wall_seconds": wall,
    }
    # One number for a default threshold: the geometry stage runs once per scene
    # and camera, so the build counts; faces x pixels at which Mitsuba (build
    # included) starts winning, the largest over the films where it does.
    once = [c for c in data["crossover"]["primary_once"] if c.get("faces")]
    data["crossover"]["primary_once_faces_x_pixels"] = max(c["faces_x_size"] for c in once) if once else None
    data["crossover"]["primary_once_is_upper_bound"] = bool(once) and all(c["upper_bound"] for c in once)
    path = write_json(args.out / "backend_speed.json", data, script=__file__, measures=MEASURES)
    print(f"\ncrossover (primary, scene cached): {data['crossover']['primary_steady']}")
    print(f"crossover (primary, build included): {data['crossover']['primary_once']}")
    print(f"crossover (shadow, scene cached): {data['crossover']['shadow_steady']}")
    print(f"crossover (shadow, build included): {data['crossover']['shadow_once']}")
    print(f"total {wall:.0f} s; written to {path}")


if __name__ == "__main__":
    main()
