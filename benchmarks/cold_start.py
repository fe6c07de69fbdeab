"""Cold start: a fresh ``diffshade fit`` process on the demo problem, with an empty and a warm compile cache.

What a user feels the first time, and every time after: each process of
``diffshade fit`` runs the geometry stage, compiles the fit's programs and
solves. The first ``prepare``/``fit`` of a process switches on JAX's
persistent compilation cache (``diffshade._xla.enable_compilation_cache``,
``$XDG_CACHE_HOME/diffshade/jax``), so a second process reads what the first
compiled; the fit's own pieces are also kept there as ``jax.export`` programs
(``exported/``, ``diffshade/fit/_compile.py``), so that the second process
does not trace them either (serialising them needs the ``flatbuffers`` package).

The problem is ``diffshade demo``'s (diffshade/cli/_main.py): the built-in
``sphere`` at 128 x 128, its Phong material the hidden truth, rendered by
Mitsuba (2 x 256 spp, averaged; made once, not timed); the fit recovers ka, kd,
ks and n from the demo's wrong start (ka = kd = 0.5, ks = 0.1, n = 5) on the
interior pixels, 2 x 2 samples per pixel. The start is written as a Mitsuba
scene file (``start.xml`` and the sphere's mesh as ``sphere.ply``), so each
timed process is exactly the command a user types::

    diffshade fit start.xml target.npy --params ka,kd,ks,n --mask interior \\
        --supersample 2 --out fit.json --quiet

Per repeat, with a new empty cache folder (``XDG_CACHE_HOME``): the first
process (``first``: compiles and fills the cache), the second
(``second``: reads it), one with the cache off (``DIFFSHADE_JAX_CACHE=0``,
``uncached``), and one with the cache off and XLA's default CPU emitters
(``uncached_xla_defaults``: ``diffshade.fit._compile.COMPILER_OPTIONS``
emptied), the knob's other side: its compile and solve seconds against
``uncached``'s show what the classic emitters save in compiling and cost in
running. Reported, as medians over the repeats: the fitting part (the
fit's own ``seconds``: geometry, start scan, compile, solve, uncertainty;
``fit_s``) and the whole process's wall time (``process_s``: Python start,
imports, scene loading, the fit, writing the JSON).

Usage: ``python benchmarks/cold_start.py [--repeats 5] [--out benchmarks/results]``.

Neighbours: common.py (``write_json``), fit_vs_mitsuba.py (the fit against
Mitsuba's inverse rendering), docs/benchmarks.md (the figures).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import jax  # noqa: E402
import numpy as np  # noqa: E402

from common import RENDER_PIPELINE, load_average, machine_info, write_json  # noqa: E402
from report import ROOT  # noqa: E402

import diffshade as ds  # noqa: E402
import diffshade.mitsuba as dsm  # noqa: E402

#: The sources these figures measure (for ``report.py --check``).
MEASURES = (*RENDER_PIPELINE, "diffshade/fit", "diffshade/cli", "diffshade/io", "diffshade/mitsuba", "benchmarks/cold_start.py")

SIZE = 128
SPP = 256
SUPERSAMPLE = 2
START = {"ka": 0.5, "kd": 0.5, "ks": 0.1, "n": 5.0}  # the demo's (cli/_main.py DEMO_START)
PARAMS = "ka,kd,ks,n"

#: The phases of ``FitResult.seconds`` that make up the fitting part.
PHASES = ("geometry", "init", "compile", "solve", "uncertainty", "total")


def _xml(light_intensity: float, ambient: float) -> str:
    s = START
    return f"""<scene version="3.0.0">
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm">
            <integer name="width" value="{SIZE}"/>
            <integer name="height" value="{SIZE}"/>
            <rfilter type="box"/>
        </film>
    </sensor>
    <emitter type="point">
        <point name="position" x="3" y="4" z="5"/>
        <rgb name="intensity" value="{light_intensity!r}"/>
    </emitter>
    <emitter type="constant"><rgb name="radiance" value="{ambient!r}"/></emitter>
    <shape type="ply" id="sphere">
        <string name="filename" value="sphere.ply"/>
        <bsdf type="phong">
            <rgb name="ambient_reflectance" value="{s['ka']}"/>
            <rgb name="diffuse_reflectance" value="{s['kd']}"/>
            <rgb name="specular_reflectance" value="{s['ks']}"/>
            <float name="exponent" value="{s['n']}"/>
        </bsdf>
    </shape>
</scene>
"""


def make_problem(folder: Path) -> dict:
    """Write ``target.npy`` (Mitsuba, the truth), ``start.xml`` and ``sphere.ply``; check the file loads as the demo's start."""
    jax.config.update("jax_enable_x64", True)
    truth = ds.scenes.builtin("sphere", width=SIZE, height=SIZE)
    target = 0.5 * (dsm.reference(truth, SPP, seed=0) + dsm.reference(truth, SPP, seed=1))
    np.save(folder / "target.npy", np.asarray(target))
    dsm.to_mitsuba(truth)["sphere"].write_ply(str(folder / "sphere.ply"))
    light, ambient = truth.lights[0], truth.ambient
    # Mitsuba's point intensity is pi I_p (DESIGN.md, units); the constant emitter's radiance is I_a
    (folder / "start.xml").write_text(_xml(float(np.pi * np.asarray(light.intensity)[0]), float(np.asarray(ambient.intensity)[0])))
    start = ds.load(str(folder / "start.xml"))
    m = start.shapes[0].material
    got = {"ka": float(np.asarray(m.ka)[0]), "kd": float(np.asarray(m.kd)[0]), "ks": float(np.asarray(m.ks)[0]), "n": float(m.n)}
    if any(abs(got[k] - v) > 1e-6 for k, v in START.items()) or start.camera.width != SIZE:
        raise SystemExit(f"start.xml loads as {got}, not the demo's start {START}")
    return {"size": SIZE, "spp": f"2 x {SPP}", "supersample": SUPERSAMPLE, "start": START, "params": PARAMS}


#: ``diffshade fit`` with XLA's default compiler options for the fit's pieces (the ``uncached_xla_defaults`` runs).
XLA_DEFAULTS = ("import importlib, sys; importlib.import_module('diffshade.fit._compile').COMPILER_OPTIONS = {}; "
                "from diffshade.cli import main; sys.argv[0] = 'diffshade'; sys.exit(main())")


def run_fit(folder: Path, cache_home: Path, cache: bool, xla_defaults: bool = False) -> dict:
    """One fresh ``diffshade fit`` process: its wall time and the fit's own seconds."""
    env = dict(os.environ, XDG_CACHE_HOME=str(cache_home))
    env.pop("JAX_COMPILATION_CACHE_DIR", None)  # the cache must be diffshade's, in the fresh folder
    env["DIFFSHADE_JAX_CACHE"] = "" if cache else "0"
    out = folder / "fit.json"
    out.unlink(missing_ok=True)
    # the installed command where there is one (what a user runs), else the module
    script = Path(sys.executable).with_name("diffshade")
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "diffshade.cli"]
    if xla_defaults:
        cmd = [sys.executable, "-c", XLA_DEFAULTS]
    cmd += ["fit", "start.xml", "target.npy", "--params", PARAMS,
           "--mask", "interior", "--supersample", str(SUPERSAMPLE), "--out", str(out), "--quiet"]
    t0 = time.perf_counter()
    done = subprocess.run(cmd, cwd=folder, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise SystemExit(f"diffshade fit failed ({done.returncode}):\n{done.stderr}")
    result = json.loads(out.read_text())
    seconds = result["seconds"]
    return {
        "process_s": wall,
        "fit_s": seconds["total"],
        "seconds": {k: seconds[k] for k in PHASES},
        "iterations": result["iterations"],
        "converged": result["converged"],
        "params": result["params"],
    }


def _medians(runs: list) -> dict:
    return {
        "process_s": statistics.median(r["process_s"] for r in runs),
        "fit_s": statistics.median(r["fit_s"] for r in runs),
        "seconds": {k: statistics.median(r["seconds"][k] for r in runs) for k in PHASES},
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=5, help="fresh caches, 5 (each: a first, a second and two uncached processes)")
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args(argv)
    t_start, machine = time.perf_counter(), machine_info()  # the load average before the runs
    runs = {"first": [], "second": [], "uncached": [], "uncached_xla_defaults": []}
    with tempfile.TemporaryDirectory(prefix="diffshade-cold-") as tmp:
        folder = Path(tmp)
        problem = make_problem(folder)
        for k in range(args.repeats):
            home = folder / f"cache{k}"
            home.mkdir()
            runs["first"].append(run_fit(folder, home, cache=True))
            runs["second"].append(run_fit(folder, home, cache=True))
            runs["uncached"].append(run_fit(folder, home, cache=False))
            runs["uncached_xla_defaults"].append(run_fit(folder, home, cache=False, xla_defaults=True))
            print(" | ".join(f"{n} fit {r[-1]['fit_s']:.2f} s, process {r[-1]['process_s']:.2f} s" for n, r in runs.items()), flush=True)
    results = {
        "machine": machine,
        "problem": problem,
        "repeats": args.repeats,
        "median": {name: _medians(r) for name, r in runs.items()},
        "runs": runs,
        "goal": {"second_fit_s": 1.0, "first_fit_s": 2.5},
        "loadavg_at_end": load_average(),
        "wall_s": time.perf_counter() - t_start,
    }
    path = write_json(Path(args.out) / "cold_start.json", results, script=__file__, measures=MEASURES)
    for name, m in results["median"].items():
        print(f"{name:>21}: fit {m['fit_s']:.2f} s (compile {m['seconds']['compile']:.2f} s, solve {m['seconds']['solve']:.3f} s), "
              f"process {m['process_s']:.2f} s")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
