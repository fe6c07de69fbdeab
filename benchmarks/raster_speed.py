"""Speed and peak memory of the pure-JAX primary-visibility rasterizer (``diffshade.visibility._raster``).

For films of 128^2, 256^2 and 512^2 pixels and geodesic spheres of about 1k,
10k and 50k triangles (an icosahedron with each face cut into n^2 triangles,
n = 7, 22, 50), filling much of the view, this times ``rasterize`` (median of
3 calls after a warm-up call that compiles; the first call's time is reported
separately) in float32 and float64, and reads the process's peak resident
memory (``VmHWM`` in ``/proc/self/status``: XLA's buffers are invisible to
tracemalloc). Each configuration runs in its own process so that the peaks do
not mix. ``first_call_peak`` is the peak up to the end of the compiling call
(Python, JAX, the mesh, XLA's compiler); ``peak`` the peak during the 3 timed
calls (VmHWM is reset after the warm-up through ``/proc/self/clear_refs``), and
``peak_over_baseline`` what a call adds to the resident memory it starts from.

Results go to ``benchmarks/results/raster_speed.json``; a table is printed.

    python benchmarks/raster_speed.py             # all configurations
    python benchmarks/raster_speed.py --quick     # 128^2 and 256^2 only
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

RESOLUTIONS = (128, 256, 512)
FREQUENCIES = (7, 22, 50)  # 20 n^2 faces: 980, 9680, 50000
DTYPES = ("float32", "float64")
RESULTS = Path(__file__).resolve().parent / "results" / "raster_speed.json"


def geodesic_sphere(n):
    """Unit sphere with ``20 n**2`` faces: ``(vertices, faces)``."""
    from diffshade.scene.mesh import geodesic_sphere as make

    mesh = make(frequency=n)
    return mesh.vertices, mesh.faces


def _status_mb(field):
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith(field + ":"):
            return int(line.split()[1]) / 1024.0  # kB -> MiB
    return float("nan")


def _reset_peak():
    """Reset VmHWM to the current RSS (Linux >= 4.0: write 5 to clear_refs); False if not allowed."""
    try:
        Path("/proc/self/clear_refs").write_text("5")
        return True
    except OSError:
        return False


def run_one(resolution, frequency, dtype):
    """One configuration, in this process; returns a dict of measurements."""
    import jax

    if dtype == "float64":
        jax.config.update("jax_enable_x64", True)
    import numpy as np

    from diffshade.visibility import rasterize
    from diffshade.scene.camera import Camera

    vertices, faces = geodesic_sphere(frequency)
    camera = Camera.look_at((0.0, 0.5, 3.0), (0.0, 0.0, 0.0), fov=45.0, width=resolution, height=resolution)
    baseline = _status_mb("VmRSS")

    t0 = time.perf_counter()
    frags = rasterize(camera, vertices, faces, dtype=dtype)
    jax.block_until_ready(frags)
    first = time.perf_counter() - t0
    first_peak = _status_mb("VmHWM")
    del frags
    steady_baseline = _status_mb("VmRSS")
    reset = _reset_peak()
    times = []
    for _ in range(3):
        t0 = time.perf_counter()
        frags = rasterize(camera, vertices, faces, dtype=dtype)
        jax.block_until_ready(frags)
        times.append(time.perf_counter() - t0)
    peak = _status_mb("VmHWM")
    return {
        "pixels": resolution * resolution,
        "width": resolution,
        "height": resolution,
        "faces": int(len(faces)),
        "dtype": dtype,
        "seconds_median": float(np.median(times)),
        "seconds_all": times,
        "first_call_seconds": first,
        "coverage": float(np.mean(np.asarray(frags.face_id) >= 0)),
        "baseline_rss_mib": baseline,
        "first_call_peak_rss_mib": first_peak,
        "peak_rss_mib": peak if reset else first_peak,
        "peak_over_baseline_mib": (peak - steady_baseline) if reset else (first_peak - baseline),
        "peak_is_steady_state": reset,
    }


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="only 128^2 and 256^2")
    parser.add_argument("--dtype", choices=DTYPES, action="append", help="float32 and/or float64 (default both)")
    parser.add_argument("--one", nargs=3, metavar=("RES", "N", "DTYPE"), help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.one:
        print(json.dumps(run_one(int(args.one[0]), int(args.one[1]), args.one[2])))
        return

    resolutions = RESOLUTIONS[:2] if args.quick else RESOLUTIONS
    rows = []
    for dtype in args.dtype or DTYPES:
        for res in resolutions:
            for n in FREQUENCIES:
                out = subprocess.run(
                    [sys.executable, __file__, "--one", str(res), str(n), dtype],
                    check=True, capture_output=True, text=True,
                )  # fmt: skip
                row = json.loads(out.stdout.strip().splitlines()[-1])
                rows.append(row)
                print(
                    f"{dtype:8s} {res:4d}^2 x {row['faces']:6d} tris: {row['seconds_median'] * 1e3:8.1f} ms"
                    f"  (first call {row['first_call_seconds']:5.2f} s)"
                    f"  peak RSS {row['peak_rss_mib']:7.1f} MiB (+{row['peak_over_baseline_mib']:6.1f};"
                    f" first call {row['first_call_peak_rss_mib']:7.1f})",
                    flush=True,
                )
    import jax

    meta = {
        "what": "diffshade._raster.rasterize: median of 3 calls after a compiling warm-up call",
        "machine": {"platform": platform.platform(), "processor": platform.processor(), "cpus": os.cpu_count()},
        "jax": jax.__version__,
        "camera": "look_at((0, 0.5, 3), (0, 0, 0)), fov_x 45 deg; unit geodesic sphere",
        "memory": (
            "VmHWM (peak resident set), a fresh process per configuration: first_call_peak includes compiling;"
            " peak is over the 3 timed calls (VmHWM reset after warm-up); peak_over_baseline = peak - VmRSS before them"
        ),
        "load_average_at_start": os.getloadavg(),
    }
    # common imports JAX and diffshade: here, after the measurements, which run in child processes
    from common import GEOMETRY_STAGE, write_json  # noqa: PLC0415

    write_json(RESULTS, {"meta": meta, "results": rows}, script=__file__, measures=GEOMETRY_STAGE)

    print()
    print(
        f"{'dtype':8s} {'pixels':>8s} {'faces':>7s} {'median ms':>10s} {'min ms':>8s} {'first s':>8s}"
        f" {'peak MiB':>9s} {'+MiB':>7s} {'1st-call peak':>14s}"
    )
    for r in rows:
        print(
            f"{r['dtype']:8s} {r['width']:>4d}^2   {r['faces']:7d} {r['seconds_median'] * 1e3:10.1f}"
            f" {min(r['seconds_all']) * 1e3:8.1f} {r['first_call_seconds']:8.2f} {r['peak_rss_mib']:9.1f}"
            f" {r['peak_over_baseline_mib']:7.1f} {r['first_call_peak_rss_mib']:14.1f}"
        )
    print(f"\nwritten to {RESULTS}")


if __name__ == "__main__":
    main()
