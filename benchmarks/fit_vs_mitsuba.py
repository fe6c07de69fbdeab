#!/usr/bin/env python
"""Material fitting, diffshade against Mitsuba 3's own inverse rendering, on the same target, in one run.

Issue 4's headline number: how much sooner diffshade's Levenberg-Marquardt fit
(``diffshade.fit``: noise-free shading stage, exact forward-mode Jacobian) gets
within 1 % of the true material than Mitsuba's inverse-rendering loop (the
``prb`` integrator and ``mi.ad.Adam``, as in Mitsuba's gradient-based
optimisation tutorial) does, both started from the same wrong material and
fitted to the same Mitsuba-rendered image.

Two problems, 128 x 128, a unit sphere (Mitsuba's analytic ``sphere``; diffshade
loads it as a level-5 icosphere) seen from (0, 0, 4), ``box`` filter:

1. **diffuse**: ``diffuse`` reflectance rho = (0.7, 0.35, 0.2) under a ``point``
   light (intensity 100 at (3, 4, 5)) and a ``constant`` emitter of radiance
   0.05. The constant emitter over ``diffuse`` is exactly diffshade's ambient
   term k_a I_a with k_a = rho (docs/mitsuba.md), so the fitted values are
   k_a and k_d (both rho). Fitted from rho = 0.3 (grey).
2. **phong**: diffshade's ``phong`` BSDF (classic form; registered with Mitsuba
   by ``import diffshade.mitsuba``) with k_d = (0.6, 0.3, 0.2), k_s = 0.4 (all
   channels), n = 30, under the point light alone. No constant emitter here: under
   one, Mitsuba's Phong lobe also reflects the environment (a term
   k_s L integral cos^n), which diffshade's classic ambient term k_a I_a does not
   have, so the two fitters would be fitting different models. Fitted from
   k_d = 0.3, k_s = 0.1 (RGB: three channels each, on both sides), n = 10.

**Target** (the same array for both fitters): Mitsuba's render of the true
scene dict, one emitter per pass (``direct`` integrator; the point light by
emitter sampling, the constant emitter by BSDF sampling, which is noise-free on
a convex diffuse object), 1024 samples per pixel (256 with ``--quick``), float64 sum.

**Mitsuba's loop** (written after the tutorial): the start scene with
``prb`` (``max_depth=2``: direct light, all this scene has; ``hide_emitters``
so the background is black as in the target), ``params = mi.traverse(scene)``,
``opt = mi.ad.Adam(lr)``; every iteration ``img = mi.render(scene, params,
spp, seed=it)``, ``loss = dr.mean(dr.square(img - target))`` over the whole
image, ``dr.backward(loss)``, ``opt.step()``, reflectances clamped to [0, 1],
``params.update(opt)``. The exponent is optimised as ``log n`` (clamped to
``log n >= 0``): Adam's step is about ``lr`` in the variable's own units, so a
step of 0.05 in ``log n`` is a 5 % change of n, as a step of 0.05 in k_d is for
k_d ~ 1, where a step of 0.05 in n itself would need ~400 steps from 10 to 30.
Learning rates 0.01, 0.02, 0.05, 0.1 x 4 and 16 samples per pixel, 300 iterations
each (``--quick``: 0.02 and 0.05, 100 iterations), each with a constant rate and
with one that decays exponentially to ``DECAY`` (0.1) of it by the last
iteration, so that Adam gets its best chance: large steps early, small ones
once the gradient's Monte Carlo noise dominates.
Before the loops the script checks that ``prb`` differentiates the Python
``phong`` BSDF: the AD gradient of the mean image against a central finite
difference of two renders with the same seed (common random numbers).

**diffshade** (``diffshade.fit``, LM): ``diffshade.load`` of the same dict
(start values), the target, ``mask=metrics.scene_interior_mask(scene)``
(silhouette pixels are a pixel-area mean in Mitsuba and a pixel-centre sample
in diffshade), float64.

**Metric**: the maximum relative error over every fitted value (each channel of
k_a and k_d, or of k_d and k_s, and n), per iteration. "Reaches 1 %": the first
iteration from which the error stays <= 1 % for the rest of the run, with at
least 10 iterations left to show it (and, separately, for at least the next 10
iterations); diffshade's solver stops by itself, so its last step is its answer.
Mitsuba's time to 1 %: wall time from just after ``mi.load_dict`` to the end of
that iteration, kernel compilation included (Dr.Jit's on-disk kernel cache and
diffshade's persistent JAX cache are pointed at empty directories, so both
compile from scratch; set ``DRJIT_CACHE_DIR`` / ``DIFFSHADE_JAX_CACHE`` to use
others); "warm": iteration 1 counted at the median iteration time instead.
Every configuration runs ``--repeats`` times (default 3) and its times are the
medians (a run that never reaches 1 % counts as infinitely late); diffshade's
cold time is its first fit's (later fits in the process reuse what it
compiled), its warm times are medians. diffshade's: the whole ``fit`` call with the interior
mask (geometry stage, compilation, start, solve, standard errors); "warm": its
start and solve. Process CPU time is recorded beside wall time (less sensitive
to other work on a shared machine). The ratios divide Mitsuba's best (learning
rate, spp) by diffshade's best (supersampling 2 or 1) that ends within 1 %.

Usage:
    python benchmarks/fit_vs_mitsuba.py            # ~12 min on 2 idle cores (3 repeats)
    python benchmarks/fit_vs_mitsuba.py --quick    # 64 x 64, two learning rates, 100 iterations (< 1 min)
    python benchmarks/fit_vs_mitsuba.py --wait-load 3     # on a shared machine: time only while it is quiet

Writes ``benchmarks/results/fit_vs_mitsuba.json`` and ``docs/fit_vs_mitsuba.png``
(``fit_vs_mitsuba_quick.*`` in ``benchmarks/results/`` with --quick).

Neighbours: fit_accuracy.py (the fit's own accuracy against cost), common.py,
report.py (the tables of docs/benchmarks.md section 6).
"""

from __future__ import annotations

import atexit
import math
import os
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

import jax

jax.config.update("jax_enable_x64", True)

# Dr.Jit keeps compiled kernels on disk (~/.drjit) across processes, and diffshade keeps JAX's
# compiled programs (~/.cache/diffshade/jax, diffshade._xla.enable_compilation_cache). So that both
# fitters compile from scratch, as in a first run, each gets an empty cache directory of its own
# unless DRJIT_CACHE_DIR / DIFFSHADE_JAX_CACHE is set (read at drjit's import, at diffshade's first fit).


def _fresh_cache(variable: str, prefix: str) -> str:
    if variable in os.environ:
        return f"{variable}={os.environ[variable]} (may hold compiled code of earlier runs)"
    folder = tempfile.mkdtemp(prefix=prefix)
    os.environ[variable] = folder
    atexit.register(shutil.rmtree, folder, True)
    return "fresh (an empty temporary directory: everything compiled in this process)"


DRJIT_CACHE = _fresh_cache("DRJIT_CACHE_DIR", "drjit-cache-")
JAX_CACHE = _fresh_cache("DIFFSHADE_JAX_CACHE", "diffshade-jax-cache-")

import drjit as dr  # noqa: E402
import mitsuba as mi  # noqa: E402

import diffshade as ds  # noqa: E402
import diffshade.mitsuba  # noqa: E402,F401  (registers the phong plugin)
from diffshade.fit import fit  # noqa: E402
from diffshade.io.metrics import scene_interior_mask  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, arguments, load_average, machine_info, write_json  # noqa: E402

#: The sources whose change could change these figures (recorded and hashed in the JSON).
MEASURES = (*RENDER_PIPELINE, "diffshade/fit", "diffshade/mitsuba", "diffshade/io")

VARIANT = "llvm_ad_rgb"
ROOT = Path(__file__).resolve().parent.parent

#: The accuracy that counts as "fitted" (issue 4): max relative error over the fitted values.
THRESHOLD = 0.01
#: "Stays below" for at least this many iterations after first reaching THRESHOLD (the weaker criterion).
HOLD = 10
#: The learning-rate-decay variant of Mitsuba's Adam: the rate falls exponentially to this factor of its
#: start by the last iteration, so that late iterations average out the Monte Carlo gradient's noise.
DECAY = 0.1

LIGHT_POSITION = (3.0, 4.0, 5.0)
LIGHT_INTENSITY = 100.0  # Mitsuba units: I_p = 100 / pi in diffshade's
SKY_RADIANCE = 0.05


def log(msg):
    print(msg, flush=True)


#: ``--wait-load``: (1-minute load average to wait for, seconds left to wait); None: never wait.
_WAIT = [None, 0.0]


def wait_for_quiet():
    """Before a timed block: wait (polling) until the load average is below ``--wait-load``, within its budget.

    The machine is shared with other work; a timed loop that runs while it is
    busy runs several times slower. Waiting is bounded by ``--wait-max``
    seconds over the whole run; what the load was is recorded either way.
    """
    limit, left = _WAIT
    if limit is None:
        return
    while left > 0 and (load_average() or [0.0])[0] > limit:
        time.sleep(5.0)
        left -= 5.0
    _WAIT[1] = left


# ----------------------------------------------------------------------------------
# The two problems
# ----------------------------------------------------------------------------------


class Problem:
    """One fitting problem: its Mitsuba dict, true and start values, and the names of what is fitted.

    ``values`` are dicts ``name -> np.ndarray`` with diffshade's parameter names
    (``ka``, ``kd``, ``ks`` of shape (3,), ``n`` of shape (1,)).
    ``mitsuba_keys`` maps Mitsuba's traversed key to the diffshade names it
    determines (a ``diffuse`` reflectance is both k_a and k_d).
    """

    def __init__(self, name, bsdf, sky, truth, start, mitsuba_keys, fitted):
        self.name, self.bsdf, self.sky = name, bsdf, sky
        self.truth = {k: np.atleast_1d(np.asarray(v, dtype=np.float64)) for k, v in truth.items()}
        self.start = {k: np.atleast_1d(np.asarray(v, dtype=np.float64)) for k, v in start.items()}
        self.mitsuba_keys, self.fitted = mitsuba_keys, fitted

    def dict(self, values, size, integrator, lights=("light", "sky")):
        """The Mitsuba scene dict with material ``values``, the emitters in ``lights`` and ``integrator``."""
        d = {
            "type": "scene",
            "integrator": integrator,
            "sensor": {
                "type": "perspective",
                "fov": 40.0,
                "to_world": _transform(ds.geometry.look_at_matrix((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))),
                "film": {"type": "hdrfilm", "width": size, "height": size, "rfilter": {"type": "box"}},
            },
            "ball": {"type": "sphere", "bsdf": self.bsdf(values)},
        }
        if "light" in lights:
            d["light"] = {"type": "point", "position": list(LIGHT_POSITION), "intensity": _rgb(LIGHT_INTENSITY)}
        if "sky" in lights and self.sky:
            d["sky"] = {"type": "constant", "radiance": _rgb(SKY_RADIANCE)}
        return d

    def error(self, values) -> float:
        """Max relative error over every fitted channel of ``values`` (name -> array) against the truth."""
        return max(float(np.max(np.abs(np.asarray(values[k], dtype=np.float64).reshape(-1) - self.truth[k]) / self.truth[k]))
                   for k in self.fitted)


def _rgb(v):
    return {"type": "rgb", "value": [float(x) for x in np.broadcast_to(v, 3)]}


def _transform(m):
    return mi.ScalarTransform4f(np.asarray(m, dtype=np.float64).tolist())


def _diffuse(values):
    return {"type": "diffuse", "reflectance": _rgb(values["kd"])}


def _phong(values):
    return {"type": "phong", "diffuse_reflectance": _rgb(values["kd"]), "specular_reflectance": _rgb(values["ks"]),
            "exponent": float(values["n"][0]), "form": "classic"}


PROBLEMS = {
    "diffuse": Problem(
        "diffuse", _diffuse, sky=True,
        truth={"ka": (0.7, 0.35, 0.2), "kd": (0.7, 0.35, 0.2)},
        start={"ka": (0.3, 0.3, 0.3), "kd": (0.3, 0.3, 0.3)},
        mitsuba_keys={"ball.bsdf.reflectance.value": ("ka", "kd")},
        fitted=("ka", "kd"),
    ),
    "phong": Problem(
        "phong", _phong, sky=False,
        truth={"kd": (0.6, 0.3, 0.2), "ks": (0.4, 0.4, 0.4), "n": 30.0},
        start={"kd": (0.3, 0.3, 0.3), "ks": (0.1, 0.1, 0.1), "n": 10.0},
        mitsuba_keys={"ball.bsdf.diffuse_reflectance": ("kd",), "ball.bsdf.specular_reflectance": ("ks",),
                      "ball.bsdf.exponent": ("n",)},
        fitted=("kd", "ks", "n"),
    ),
}

#: Mitsuba's integrator in the fitting loop: path replay backpropagation, direct light only.
PRB = {"type": "prb", "max_depth": 2, "hide_emitters": True}


# ----------------------------------------------------------------------------------
# Mitsuba: target, gradient check, Adam loop
# ----------------------------------------------------------------------------------


def mitsuba_target(problem, size, spp, seed=1_000_003):
    """Mitsuba's render of the true scene, one emitter per pass: ``(H, W, 3)`` float64, and its seconds.

    The point light by emitter sampling only (a BSDF sample never hits a delta
    light), the constant emitter by BSDF sampling only (cosine sampling of a
    diffuse BSDF under a constant emitter returns exactly rho L per sample).
    ``seed`` is far from the loop's seeds 0, 1, 2, ... so the target's noise is
    independent of every iteration's.
    """
    passes = [("light", {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0, "hide_emitters": True})]
    if problem.sky:
        passes.append(("sky", {"type": "direct", "emitter_samples": 0, "bsdf_samples": 1, "hide_emitters": True}))
    t0 = time.perf_counter()
    total = np.zeros((size, size, 3))
    for k, (emitter, integrator) in enumerate(passes):
        scene = mi.load_dict(problem.dict(problem.truth, size, integrator, lights=(emitter,)))
        total += np.asarray(mi.render(scene, spp=spp, seed=seed + k), dtype=np.float64)[..., :3]
    return total, time.perf_counter() - t0


def gradient_check(problem, size, spp, seed=7):
    """prb's AD gradient of the mean image against a central finite difference, at the start values.

    F(p) = mean over pixels and channels of the image. Both renders of the
    difference use seed ``seed``, and prb's adjoint pass does too
    (``seed_grad=seed``; Mitsuba requires the primal pass to use another seed),
    so all three see the same camera samples: for the point light the image
    is then a smooth function of the parameters with no noise between the
    evaluations, and AD and FD estimate the same derivative.
    Steps: 1e-2 for reflectances (the image is linear in them: no truncation
    error), 1e-2 relative for n (truncation ~ h^2 F''' / 6, below 1e-4 relative).
    Returns one row per scalar parameter: ad, fd, rel_diff.
    """
    d = problem.dict(problem.start, size, PRB)
    scene = mi.load_dict(d)
    params = mi.traverse(scene)
    rows = []
    for key, names in problem.mitsuba_keys.items():
        base = np.asarray(params[key], dtype=np.float64).reshape(-1)
        for c in range(base.size):
            # AD: gradient of F with respect to this one channel
            params = mi.traverse(scene)
            value = type(params[key])(*base.tolist()) if base.size > 1 else mi.Float(base[0])
            dr.enable_grad(value)
            params[key] = value
            params.update()
            image = mi.render(scene, params, spp=spp, seed=seed + 1, seed_grad=seed)
            dr.backward(dr.mean(image, axis=None))
            grad = np.asarray(dr.grad(value), dtype=np.float64).reshape(-1)[c]
            # FD: two plain renders, same seed
            h = 1e-2 * (base[c] if "exponent" in key else 1.0)
            f = []
            for sign in (1.0, -1.0):
                p = base.copy()
                p[c] += sign * h
                params = mi.traverse(scene)
                params[key] = type(params[key])(*p.tolist()) if base.size > 1 else mi.Float(p[0])
                params.update()
                with dr.suspend_grad():
                    f.append(float(np.mean(np.asarray(mi.render(scene, spp=spp, seed=seed), dtype=np.float64))))
            fd = (f[0] - f[1]) / (2 * h)
            params = mi.traverse(scene)
            params[key] = type(params[key])(*base.tolist()) if base.size > 1 else mi.Float(base[0])
            params.update()
            rows.append({"key": key, "channel": c, "at": base[c], "ad": grad, "fd": fd,
                         "rel_diff": abs(grad - fd) / abs(fd) if fd != 0 else float("inf")})
    return rows


def mitsuba_fit(problem, target, size, lr, spp, iterations, decay=None):
    """Mitsuba's Adam loop (module docstring); per-iteration wall time, error and parameter values.

    ``decay``: None for a constant learning rate, or the factor it falls to by the
    last iteration, exponentially (``lr decay^(it / (iterations - 1))``): large steps
    early, small ones once the noise of the gradient dominates (``DECAY``).

    Iteration 0 is the start. Times are cumulative seconds from just after
    ``mi.load_dict`` (traversal, optimiser set-up, every render, backward pass,
    step and parameter read-back included): wall time ``t`` and the process's
    CPU time ``cpu`` (all threads; less sensitive than wall time to other work
    on a shared machine).
    """
    scene = mi.load_dict(problem.dict(problem.start, size, PRB))
    t0, c0 = time.perf_counter(), time.process_time()
    params = mi.traverse(scene)
    target_t = mi.TensorXf(np.ascontiguousarray(target, dtype=np.float32))
    opt = mi.ad.Adam(lr=lr)
    n_key = next((k for k, names in problem.mitsuba_keys.items() if names == ("n",)), None)
    for key in problem.mitsuba_keys:
        if key != n_key:
            opt[key] = params[key]
    if n_key is not None:
        opt["log_n"] = mi.Float(math.log(float(problem.start["n"][0])))
        params[n_key] = dr.exp(opt["log_n"])
    params.update(opt)

    def read():
        out = {}
        for key, names in problem.mitsuba_keys.items():
            v = np.asarray(params[key], dtype=np.float64).reshape(-1)
            for name in names:
                out[name] = v.copy()
        return out

    history = {"t": [0.0], "cpu": [0.0], "err": [problem.error(problem.start)],
               "params": {k: [problem.start[k].tolist()] for k in problem.fitted}}
    for it in range(iterations):
        if decay is not None:
            opt.set_learning_rate(lr * decay ** (it / max(1, iterations - 1)))
        image = mi.render(scene, params, spp=spp, seed=it)
        loss = dr.mean(dr.square(image - target_t), axis=None)
        dr.backward(loss)
        opt.step()
        for key in opt.keys():
            # the tutorial's clamp: reflectances in [0, 1]; n = exp(log n) >= 1
            opt[key] = dr.maximum(opt[key], 0.0) if key == "log_n" else dr.clip(opt[key], 0.0, 1.0)
        if n_key is not None:
            params[n_key] = dr.exp(opt["log_n"])
        params.update(opt)
        values = read()
        history["t"].append(time.perf_counter() - t0)
        history["cpu"].append(time.process_time() - c0)
        history["err"].append(problem.error(values))
        for k in problem.fitted:
            history["params"][k].append(values[k].tolist())
    return history


def first_reaching(errors, threshold=THRESHOLD, hold=None, evidence=HOLD):
    """First index from which ``errors`` stay <= threshold: to the end (``hold=None``) or for ``hold`` more entries.

    None if there is none. An index counts only with at least ``evidence``
    entries after it (all below): reaching 1 % at the very last iteration of a
    noisy loop says nothing about staying there. A solver that stops (diffshade)
    passes ``evidence=0``: its last iterate is its answer.
    """
    e = np.asarray(errors) <= threshold
    for i in range(len(e) - evidence):
        window = e[i:] if hold is None else e[i : i + hold + 1]
        if window.all():
            return i
    return None


def summarise_mitsuba(history, lr, spp, jit_first, decay=None):
    """The numbers of one run: iteration and seconds to 1 % (both criteria), final and best error.

    ``jit_first``: ``{"t": s, "cpu": s}``, the first iteration of the problem's
    first run (which compiled the kernels); every run is charged at least that
    for its first iteration, as if it ran alone in a fresh process (later runs
    reuse Dr.Jit's kernel cache). "warm" counts the first iteration at the
    median iteration time instead.
    """
    out = {"lr": lr, "spp": spp, "decay": decay, "iterations": len(history["t"]) - 1,
           "final_error": history["err"][-1], "best_error": min(history["err"])}
    for clock, suffix in (("t", "s"), ("cpu", "cpu_s")):
        t = np.asarray(history[clock])
        durations = np.diff(t)
        median = float(statistics.median(durations[1:])) if len(durations) > 1 else float(durations[0])
        first = max(float(jit_first[clock]), float(durations[0]))
        out[f"median_iteration_{suffix}"] = median
        out[f"first_iteration_{suffix}"] = float(durations[0])
        out[f"charged_first_iteration_{suffix}"] = first
        for label, hold in (("rest", None), ("hold10", HOLD)):
            i = first_reaching(history["err"], hold=hold)
            out[f"reach_iter_{label}"] = i
            if i is None or i == 0:
                out[f"reach_{suffix}_{label}"] = out[f"reach_warm_{suffix}_{label}"] = None if i is None else 0.0
            else:
                warm = float(t[i] - durations[0] + median)
                out[f"reach_{suffix}_{label}"] = warm - median + first
                out[f"reach_warm_{suffix}_{label}"] = warm
    out["history"] = history
    return out


# ----------------------------------------------------------------------------------
# diffshade
# ----------------------------------------------------------------------------------


def diffshade_fit(problem, target, size, supersample, dtype="float64"):
    """``diffshade.fit`` (LM) of the problem from its start; wall times, error per solver step.

    ``diffshade.load`` of the dict is the counterpart of ``mi.load_dict`` and is
    timed apart; the interior mask (a primary-visibility pass) is counted in
    ``total_s`` with the fit call.
    """
    # diffshade.load parses the dict in scalar_rgb, where prb is not registered: give it "direct"
    d = problem.dict(problem.start, size, {"type": "direct"})
    t0 = time.perf_counter()
    scene = ds.load(d)
    load_s = time.perf_counter() - t0
    t0, c0 = time.perf_counter(), time.process_time()
    mask = scene_interior_mask(scene)
    result = fit(scene, target, params=list(problem.fitted), mask=mask, supersample=supersample, dtype=dtype)
    total_s, cpu_s = time.perf_counter() - t0, time.process_time() - c0
    errors = [problem.error({k: np.atleast_1d(v) for k, v in h["params"].items()}) for h in result.history]
    values = {k: np.atleast_1d(v) for k, v in result.params.items()}
    seconds = dict(result.seconds)
    return {
        "supersample": supersample,
        "dtype": dtype,
        "load_s": load_s,
        "mask_s": total_s - seconds["total"],
        "seconds": seconds,
        "total_s": total_s,
        "cpu_s": cpu_s,  # process CPU time of the same (all threads)
        "seconds_solve": seconds["solve"],
        # what a second fit with the compiled functions cached would take: the start (the exponent
        # scan), the iterations; not the geometry stage, compilation or the standard errors
        "warm_s": seconds["init"] + seconds["solve"],
        "iterations": result.iterations,
        "converged": result.converged,
        "final_error": problem.error(values),
        "reach_iter_rest": first_reaching(errors, evidence=0),
        "reach_iter_hold10": first_reaching(errors, hold=HOLD, evidence=0),
        "params": {k: v.tolist() for k, v in values.items()},
        "stderr": {k: np.atleast_1d(v).tolist() for k, v in result.stderr.items()},
        # do the error bars cover the truth? (they assume noise; a model difference is not noise)
        "channels_within_2_stderr": int(sum(np.sum(np.abs(values[k] - problem.truth[k]) <= 2 * np.atleast_1d(result.stderr[k]))
                                            for k in problem.fitted)),
        "channels": int(sum(problem.truth[k].size for k in problem.fitted)),
        "history_err": errors,
        "diagnostics": list(result.diagnostics),
    }


# ----------------------------------------------------------------------------------
# One problem, both fitters
# ----------------------------------------------------------------------------------


def best(rows, key):
    """The row with the smallest ``key`` (None-valued rows never win); None if no row has one."""
    ok = [r for r in rows if r.get(key) is not None]
    return min(ok, key=lambda r: r[key]) if ok else None


def _median_or_none(values):
    """Median with "never" (None) counted as infinitely late; None when the median itself is never."""
    x = statistics.median(math.inf if v is None else v for v in values)
    return None if math.isinf(x) else x


#: Per-run numbers of a Mitsuba configuration that repeats report as medians.
MITSUBA_TIMES = tuple(f"reach_{w}{c}_{label}" for w in ("", "warm_") for c in ("s", "cpu_s") for label in ("rest", "hold10")) + (
    "median_iteration_s", "median_iteration_cpu_s")


def mitsuba_row(rows):
    """One configuration's repeats as one row: the first run's history, medians of its times.

    Every repeat renders with the same seeds, so the errors (and the iteration that
    reaches 1 %) are the same; what varies is the machine's time.
    """
    out = dict(rows[0])
    for key in MITSUBA_TIMES:
        out[key] = _median_or_none(r[key] for r in rows)
        out[f"{key}_runs"] = [r[key] for r in rows]
    out["repeats"] = len(rows)
    out["loadavg_after"] = rows[-1]["loadavg_after"]
    return out


def diffshade_row(rows):
    """One supersampling's repeats as one row: the cold numbers are the first fit's, the warm ones medians.

    The first fit of a configuration in this process compiles (from an empty
    cache: ``JAX_CACHE``); later ones reuse the compiled pieces, so only the
    first is a cold sample, and ``warm_total_s`` is the median whole call of the
    others (geometry stage, start, solve, standard errors; nothing compiled).
    """
    out = dict(rows[0])
    for key in ("warm_s", "seconds_solve"):
        out[key] = statistics.median(r[key] for r in rows)
        out[f"{key}_runs"] = [r[key] for r in rows]
    out["warm_total_s"] = statistics.median(r["total_s"] for r in rows[1:]) if len(rows) > 1 else None
    out["repeats"] = len(rows)
    return out


def run_problem(problem, cfg):
    log(f"== {problem.name}: fitting {', '.join(problem.fitted)} ==")
    grad = gradient_check(problem, cfg["grad_size"], cfg["grad_spp"])
    for r in grad:
        log(f"  prb gradient {r['key']}[{r['channel']}]: AD {r['ad']:.6e}, FD {r['fd']:.6e}, rel diff {r['rel_diff']:.1e}")
    target, target_s = mitsuba_target(problem, cfg["size"], cfg["target_spp"])
    log(f"  target: Mitsuba, {cfg['target_spp']} spp per emitter pass, {target_s:.2f} s")

    rows_ds = []
    for s in cfg["supersample"]:
        rows = []
        for _ in range(cfg["repeats"]):
            wait_for_quiet()
            r = diffshade_fit(problem, target, cfg["size"], s)
            r["loadavg_after"] = load_average()
            rows.append(r)
        r = diffshade_row(rows)
        rows_ds.append(r)
        log(f"  diffshade LM supersample {s}: {r['iterations']} steps, error {r['final_error']:.2e} "
            f"(<= 1 % from step {r['reach_iter_rest']}), {r['total_s']:.2f} s total cold "
            f"(geometry {r['seconds']['geometry']:.2f}, compile {r['seconds']['compile']:.2f}, "
            f"init {r['seconds']['init']:.2f}, solve {r['seconds']['solve']:.3f}); warm {r['warm_s']:.3f} s "
            f"(median of {len(rows)})")

    runs, jit_first = [], {"t": 0.0, "cpu": 0.0}
    for spp in cfg["spps"]:
        first_of_spp = True
        for decay in cfg["decays"]:
            for lr in cfg["lrs"]:
                reps = []
                for _ in range(cfg["repeats"]):
                    wait_for_quiet()
                    history = mitsuba_fit(problem, target, cfg["size"], lr, spp, cfg["iterations"], decay)
                    if first_of_spp:
                        # the first run of each spp is the first to need its kernels: the slowest of those
                        # first iterations is the compilation every run is charged (summarise_mitsuba)
                        jit_first = {c: max(jit_first[c], history[c][1]) for c in jit_first}
                        first_of_spp = False
                    reps.append((history, load_average()))  # the machine is shared: a busy one slows these loops
                runs.append((lr, spp, decay, reps))
    rows_mi = []
    for lr, spp, decay, reps in runs:
        rows = []
        for history, load in reps:
            r = summarise_mitsuba(history, lr, spp, jit_first, decay)
            r["loadavg_after"] = load
            rows.append(r)
        r = mitsuba_row(rows)
        rows_mi.append(r)
        reach = "never" if r["reach_iter_rest"] is None else f"iteration {r['reach_iter_rest']}, {r['reach_s_rest']:.2f} s"
        log(f"  Mitsuba Adam lr={lr}{'' if decay is None else f' (decaying to x{decay:g})'} spp={spp}: 1 % for good at "
            f"{reach}; final error {r['final_error']:.2e}, {r['median_iteration_s'] * 1e3:.1f} ms/iteration")

    out = {"truth": problem.truth, "start": problem.start, "fitted": list(problem.fitted),
           "mitsuba_keys": {k: list(v) for k, v in problem.mitsuba_keys.items()},
           "gradient_check": grad, "target_s": target_s, "diffshade": rows_ds, "mitsuba": rows_mi}
    # each side's best configuration that gets within 1 %, by each clock: Mitsuba's over learning
    # rates and spp, diffshade's over supersampling (a diffshade fit that ends above 1 % never counts)
    ds_ok = {label: [r for r in rows_ds if r[f"reach_iter_{label}"] is not None] for label in ("rest", "hold10")}
    for label in ("rest", "hold10"):
        for kind, mi_key, ds_key in (("", f"reach_s_{label}", "total_s"), ("warm_", f"reach_warm_s_{label}", "warm_s"),
                                     ("cpu_", f"reach_cpu_s_{label}", "cpu_s")):
            m, d = best(rows_mi, mi_key), best(ds_ok[label], ds_key)
            out[f"best_{kind}{label}"] = None if m is None else {"lr": m["lr"], "spp": m["spp"], "decay": m["decay"], "seconds": m[mi_key],
                                                                 "iteration": m[f"reach_iter_{label}"]}
            out[f"diffshade_{kind}{label}"] = None if d is None else {"supersample": d["supersample"], "seconds": d[ds_key]}
            out[f"{kind}ratio_{label}"] = m[mi_key] / d[ds_key] if m and d else None
        m, d = best(rows_mi, f"reach_warm_s_{label}"), best(ds_ok[label], "seconds_solve")
        out[f"solve_ratio_{label}"] = m[f"reach_warm_s_{label}"] / d["seconds_solve"] if m and d else None
    fmt = lambda x: "–" if x is None else f"{x:.1f}"  # noqa: E731
    log(f"  ratio (Mitsuba best time to 1 % / diffshade total): {fmt(out['ratio_rest'])}; "
        f"warm: {fmt(out['warm_ratio_rest'])}")
    return out


# ----------------------------------------------------------------------------------
# Output (the JSON: common.write_json)
# ----------------------------------------------------------------------------------


def plot(results, path):
    """Max relative error against wall time, every Mitsuba (lr, spp) run and diffshade's LM; whole cost and warm."""
    import matplotlib  # noqa: PLC0415

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # noqa: PLC0415
    import matplotlib.ticker  # noqa: PLC0415

    problems = results["problems"]
    fig, axes = plt.subplots(2, len(problems), figsize=(7 * len(problems), 10.5), squeeze=False)
    lrs = sorted({r["lr"] for p in problems.values() for r in p["mitsuba"]})
    cmap = plt.get_cmap("viridis")
    colour = {lr: cmap(0.1 + 0.8 * k / max(1, len(lrs) - 1)) for k, lr in enumerate(lrs)}
    for col, (name, p) in enumerate(problems.items()):
        low = min(x["spp"] for x in p["mitsuba"])
        for row, warm in ((0, False), (1, True)):
            ax = axes[row, col]
            for r in p["mitsuba"]:
                t = np.asarray(r["history"]["t"], dtype=float)[1:]
                # cold: iteration 1 charged the compilation (summarise_mitsuba); warm: at the median
                first = r["median_iteration_s"] if warm else r["charged_first_iteration_s"]
                t = t - r["first_iteration_s"] + first
                ax.loglog(t, r["history"]["err"][1:], ls="-" if r["spp"] == low else "--", lw=1, color=colour[r["lr"]],
                          label=f"Mitsuba Adam lr {r['lr']:g}, {r['spp']} spp")
            for r, marker in zip(p["diffshade"], ("o", "s", "^")):
                s = r["seconds"]
                steps = max(1, len(r["history_err"]) - 1)
                # the solve is one compiled loop: its steps are spread evenly over the solve time,
                # after the start (cold: and the mask, geometry stage and compilation before it)
                t0 = s["init"] if warm else r["total_s"] - s["solve"] - s["uncertainty"]
                t = [t0 + s["solve"] * k / steps for k in range(steps + 1)]
                if not warm:
                    t[-1] = r["total_s"]  # the whole call, standard errors included
                ax.loglog(t, r["history_err"], marker=marker, ms=3.5, color="tab:red" if marker == "o" else "tab:orange",
                          lw=1.5, label=f"diffshade LM, supersample {r['supersample']}")
            ax.axhline(THRESHOLD, color="k", ls=":", lw=0.8, label="1 %")
            ax.xaxis.set_major_locator(matplotlib.ticker.LogLocator(subs=(1.0, 2.0, 5.0)))
            ax.xaxis.set_major_formatter(matplotlib.ticker.FormatStrFormatter("%g"))
            ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
            ax.set_xlabel("wall time [s]")
            ax.set_ylabel("max relative error of the fitted values")
            what = ("warm: Mitsuba's iteration 1 at the median time; diffshade's start + solve" if warm else
                    "whole cost: Mitsuba from load_dict, kernels compiled; diffshade's fit call")
            ax.set_title(f"{name} ({', '.join(p['fitted'])})\n{what}", fontsize=10)
            ax.grid(True, which="both", alpha=0.3)
    handles, labels = axes[0, 0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8)
    fig.tight_layout(rect=(0, 0.07, 1, 1))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def main(argv=None):
    ap = arguments(__doc__, "64 x 64, lr 0.02 and 0.05, 100 iterations")
    ap.add_argument("--plot", default=None, help="PNG path (default docs/fit_vs_mitsuba.png; with --quick next to the JSON)")
    ap.add_argument("--problems", default="diffuse,phong")
    ap.add_argument("--repeats", type=int, default=3, help="runs of every configuration (medians reported; --quick: 1)")
    ap.add_argument("--wait-load", type=float, default=None,
                    help="before each timed fit, wait until the 1-minute load average is below this (shared machines)")
    ap.add_argument("--wait-max", type=float, default=600.0, help="seconds of waiting allowed over the whole run")
    args = ap.parse_args(argv)
    _WAIT[:] = [args.wait_load, args.wait_max]
    t_start = time.perf_counter()
    if args.quick:
        cfg = dict(size=64, target_spp=256, lrs=(0.02, 0.05), spps=(4, 16), iterations=100, repeats=1, decays=(None, DECAY),
                   supersample=(2,), grad_size=32, grad_spp=64)
    else:
        cfg = dict(size=128, target_spp=1024, lrs=(0.01, 0.02, 0.05, 0.1), spps=(4, 16), iterations=300, repeats=args.repeats,
                   decays=(None, DECAY),
                   supersample=(2, 1), grad_size=64, grad_spp=256)
    mi.set_variant(VARIANT)
    names = [n for n in args.problems.split(",") if n]
    for n in names:
        if n not in PROBLEMS:
            raise SystemExit(f"unknown problem {n!r}; choose from {sorted(PROBLEMS)}")
    results = {"machine": machine_info(), "mitsuba": mi.__version__, "variant": VARIANT,
               "config": {**cfg, "threshold": THRESHOLD, "hold": HOLD, "integrator": PRB,
                          "light": {"position": LIGHT_POSITION, "intensity": LIGHT_INTENSITY},
                          "sky_radiance": SKY_RADIANCE, "optimiser": "mi.ad.Adam (beta1 0.9, beta2 0.999)",
                          "exponent": "optimised as log n, clamped to log n >= 0", "drjit_kernel_cache": DRJIT_CACHE,
                          "jax_compilation_cache": JAX_CACHE, "lr_decay": f"exponential, to x{DECAY:g} by the last iteration"},
               "problems": {}}
    for n in names:
        results["problems"][n] = run_problem(PROBLEMS[n], cfg)
    results["loadavg_at_end"] = load_average()
    results["wall_s"] = time.perf_counter() - t_start
    stem = "fit_vs_mitsuba_quick" if args.quick else "fit_vs_mitsuba"
    # the per-iteration histories are long: one line each, 5 significant digits
    path = write_json(Path(args.out) / f"{stem}.json", results, script=__file__, measures=MEASURES,
                      one_line=("history", "history_err"), digits=5)
    png = Path(args.plot) if args.plot else (Path(args.out) / f"{stem}.png" if args.quick else ROOT / "docs" / "fit_vs_mitsuba.png")
    plot(results, png)
    log(f"wrote {path} and {png} ({results['wall_s']:.0f} s)")


if __name__ == "__main__":
    main()
