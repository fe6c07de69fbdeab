#!/usr/bin/env python
"""The shading stage's performance goals, measured.

Scene: ``diffshade.scene.builtin.builtin("three_lights", width=512, height=512)`` (a
classic-Phong sphere on a Lambertian floor under a point, a directional and a
spot light, plus ambient), renderer from ``diffshade.prepare`` with the scene's
effects less ``"shadows"`` (the bare expression below has no visibility
factors; geometry stage excluded from every time below).

1. **Shading vs a bare expression.** ``renderer(params)`` against a hand-written
   ``jnp`` expression doing the same arithmetic over the same G-buffer arrays
   (``position``, ``shading_normal``, ``material_id``, ``front`` of
   ``renderer.gbuffer``; the eye; the three lights' formulas of lights.py and
   illumination.py), jit-compiled, taking the parameter values as arguments. The
   two images must agree to ~1e-5 (relative to the image's peak) or the
   comparison is not honest and the script says so. Goal: diffshade within 3x.
2. **Forward + Jacobian.** ``jax.jacfwd`` over a flat 8-vector (sphere k_d (3),
   k_s (3), n, and a scalar scale of the point light's intensity) mapped into the
   parameter pytree with ``eqx.tree_at``, returning image and Jacobian
   ``(512, 512, 3, 8)``, against the forward pass through the same map. Goal:
   within 10x.

Each in float32 (JAX's default, in this process) and float64 (a child process
with ``jax_enable_x64``). Times: compile excluded (one call first), median of
``--repeats`` calls with ``block_until_ready``; the compared functions are timed
interleaved (A, B, A, B, ...) so that load from other processes on a shared
machine hits both alike.

Usage:
    python benchmarks/perf_shading.py [--repeats 25] [--size 512] [--out benchmarks/results]

Writes ``<out>/perf_shading.json``.
"""

from __future__ import annotations

import argparse
import functools
import json
import subprocess
import sys
import tempfile
from pathlib import Path

SHADING_GOAL = 3.0
JACOBIAN_GOAL = 10.0


def parse(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--size", type=int, default=512, help="film width = height (512)")
    ap.add_argument("--repeats", type=int, default=25, help="timed calls per measurement (25)")
    ap.add_argument("--dtype", choices=("float32", "float64", "both"), default="both", help="which precision(s) (both)")
    ap.add_argument("--out", default=str(Path(__file__).resolve().parent / "results"), help="output folder")
    ap.add_argument("--part", default=None, help=argparse.SUPPRESS)  # child process: write one dtype's result here
    return ap.parse_args(argv)


ARGS = parse() if __name__ == "__main__" else None
if ARGS is not None and ARGS.dtype == "float64":
    import jax

    jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

import diffshade as ds  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RENDER_PIPELINE, load_average, machine_info, time_interleaved, time_once, write_json  # noqa: E402

#: The sources whose change could change these figures (recorded and hashed in the JSON).
MEASURES = RENDER_PIPELINE


def log(msg):
    print(msg, flush=True)


# ----------------------------------------------------------------------------------
# The bare expression: the same arithmetic, written out by hand over (H, W, 3) arrays
# ----------------------------------------------------------------------------------


def bare_inputs(scene, renderer):
    """The G-buffer arrays and the parameter values, as plain arrays (the bare function's arguments)."""
    g = renderer.gbuffer
    dt = renderer.dtype
    mats = scene.materials
    point, directional, spot = scene.lights
    assert isinstance(point, ds.PointLight) and isinstance(directional, ds.DirectionalLight)
    assert isinstance(spot, ds.SpotLight) and spot.profile == "mitsuba"
    a = lambda x: jnp.asarray(x, dtype=dt)  # noqa: E731
    gbuf = {"position": g.position, "normal": g.shading_normal, "material_id": g.material_id, "front": g.front}
    values = {
        "eye": renderer.eye,
        "ka": a(jnp.stack([m.ka for m in mats])),
        "kd": a(jnp.stack([m.kd for m in mats])),
        "ks": a(jnp.stack([m.ks for m in mats])),
        "n": a(jnp.stack([m.n for m in mats])),
        "I_a": a(scene.ambient.intensity),
        "pt_pos": a(point.position),
        "pt_I": a(point.intensity),
        "pt_att": a(jnp.stack([point.attenuation.c, point.attenuation.l, point.attenuation.q])),
        "dir_dir": a(directional.direction),
        "dir_I": a(directional.intensity),
        "sp_pos": a(spot.position),
        "sp_dir": a(spot.direction),
        "sp_I": a(spot.intensity),
        "sp_att": a(jnp.stack([spot.attenuation.c, spot.attenuation.l, spot.attenuation.q])),
        "sp_cutoff": a(spot.cutoff_angle),
        "sp_beam": a(spot.beam_width),
    }
    return gbuf, values


def _dot_sum(a, b):
    return jnp.sum(a * b, axis=-1, keepdims=True)


def _dot_components(a, b):
    return a[..., 0:1] * b[..., 0:1] + a[..., 1:2] * b[..., 1:2] + a[..., 2:3] * b[..., 2:3]


#: The bare variants timed: how the 3-vector dot products are written, and how pow is.
BARE_VARIANTS = {
    "bare": ("components", "power"),
    "bare_sum_axis": ("sum", "power"),
    "bare_exp_log_pow": ("components", "exp_log"),
}


@functools.partial(jax.jit, static_argnames=("dot", "pow_impl"))
def bare_shade(gbuf, v, dot="components", pow_impl="power"):
    """``I = I_a k_a + sum_lights f_att I_p [k_d max(N.L, 0) + k_s max(R.V, 0)^n [N.L > 0]]`` per pixel.

    ``dot="components"`` writes each 3-vector dot product as ``x x' + y y' + z z'``;
    ``"sum"`` as ``jnp.sum(a * b, axis=-1)``, a reduction over the trailing axis of
    size 3 (what a vmapped ``jnp.dot`` becomes), which XLA's CPU back-end runs many
    times slower. ``pow_impl="power"`` is ``jnp.power`` (what diffshade's
    ``safe_pow`` uses); ``"exp_log"`` is ``exp(n log x)``, a diagnostic of what
    ``pow`` costs.
    """
    _dot = _dot_components if dot == "components" else _dot_sum

    def _unit(x):
        return x / jnp.sqrt(_dot(x, x))

    p, n_hat, mid, front = gbuf["position"], gbuf["normal"], gbuf["material_id"], gbuf["front"]
    ka, kd, ks, n = v["ka"][mid], v["kd"][mid], v["ks"][mid], v["n"][mid][..., None]
    v_hat = _unit(v["eye"] - p)

    def att(c, d):
        d = jnp.maximum(d, 1e-4)
        return 1.0 / (c[0] + c[1] * d + c[2] * d * d)

    # point light
    to_l = v["pt_pos"] - p
    d = jnp.sqrt(_dot(to_l, to_l))
    l_pt, I_pt = to_l / d, att(v["pt_att"], d) * v["pt_I"]
    # directional light
    l_dir, I_dir = jnp.broadcast_to(-_unit(v["dir_dir"]), p.shape), v["dir_I"]
    # spot light (Mitsuba profile: 1 inside the beam, linear in angle to 0 at the cutoff)
    to_l = v["sp_pos"] - p
    d = jnp.sqrt(_dot(to_l, to_l))
    l_sp = to_l / d
    cos_g = -_dot(l_sp, _unit(v["sp_dir"]))
    lim = 1.0 - jnp.finfo(p.dtype).eps
    gamma = jnp.arccos(jnp.clip(cos_g, -lim, lim))
    cutoff, beam = jnp.deg2rad(v["sp_cutoff"]), jnp.deg2rad(v["sp_beam"])
    falloff = jnp.where(cos_g > jnp.cos(cutoff), jnp.where(gamma <= beam, 1.0, (cutoff - gamma) / (cutoff - beam)), 0.0)
    I_sp = att(v["sp_att"], d) * falloff * v["sp_I"]

    out = v["I_a"] * ka
    for l_hat, I in ((l_pt, I_pt), (l_dir, I_dir), (l_sp, I_sp)):
        cos_t = _dot(n_hat, l_hat)
        cos_a = _dot(2.0 * cos_t * n_hat - l_hat, v_hat)
        x = jnp.maximum(cos_a, 0.0)
        if pow_impl == "power":
            lobe = jnp.power(x, n)
        else:
            ok = x > 0.0
            lobe = jnp.where(ok, jnp.exp(n * jnp.log(jnp.where(ok, x, 1.0))), 0.0)
        spec = jnp.where(cos_t > 0.0, lobe, 0.0)
        out = out + I * (kd * jnp.maximum(cos_t, 0.0) + ks * spec)
    return jnp.where(front[..., None], out, 0.0)


# ----------------------------------------------------------------------------------


def run_one(size, repeats):
    dtype = jnp.result_type(float)
    log(f"== {jnp.dtype(dtype).name} (jax_enable_x64={jax.config.jax_enable_x64}) ==")
    scene = ds.scenes.builtin("three_lights", width=size, height=size)
    # The bare expression has no shadow-ray visibility factors, so compare like with like:
    # the scene's effects without "shadows" (a sphere on a floor can shadow itself).
    renderer, t_prep = time_once(ds.prepare, scene, effects=scene.effects - {"shadows"})
    params = scene.params
    log(f"  prepare {t_prep:.2f} s; effects {sorted(renderer.effects)}; dtype {renderer.dtype}")

    # 1. shading stage vs the bare expression
    gbuf, values = bare_inputs(scene, renderer)
    image = np.asarray(renderer(params))
    peak = float(np.max(np.abs(image)))
    tol = 1e-5 if dtype == jnp.float32 else 1e-10
    agreement = {"peak": peak, "tolerance_rel_to_peak": tol}
    for name, (dot, pw) in BARE_VARIANTS.items():
        max_abs = float(np.max(np.abs(image - np.asarray(bare_shade(gbuf, values, dot=dot, pow_impl=pw)))))
        agreement[name] = {"max_abs_diff": max_abs, "max_abs_diff_rel_to_peak": max_abs / peak, "agrees": max_abs / peak <= tol}
        log(f"  {name} vs diffshade: max abs diff {max_abs:.2e} (peak {peak:.3f}; {'ok' if max_abs / peak <= tol else 'MISMATCH'})")

    jit_renderer = eqx.filter_jit(lambda r, p: r(p))
    t = time_interleaved(
        {
            "diffshade": lambda: renderer(params),
            "diffshade_inside_jit": lambda: jit_renderer(renderer, params),
            **{
                name: (lambda d=d, pw=pw: bare_shade(gbuf, values, dot=d, pow_impl=pw))
                for name, (d, pw) in BARE_VARIANTS.items()
            },
        },
        repeats,
    )
    shading = {
        "diffshade_ms": t["diffshade"]["median_ms"],
        "diffshade_inside_jit_ms": t["diffshade_inside_jit"]["median_ms"],
        "bare_ms": t["bare"]["median_ms"],
        "ratio": t["diffshade"]["median_ms"] / t["bare"]["median_ms"],
        "ratio_min": t["diffshade"]["min_ms"] / t["bare"]["min_ms"],
        "bare_sum_axis_ms": t["bare_sum_axis"]["median_ms"],
        "ratio_vs_bare_sum_axis": t["diffshade"]["median_ms"] / t["bare_sum_axis"]["median_ms"],
        "bare_exp_log_pow_ms": t["bare_exp_log_pow"]["median_ms"],
        "goal": SHADING_GOAL,
        "timings": t,
    }
    shading["meets_goal"] = shading["ratio"] <= SHADING_GOAL
    log(
        f"  shading: diffshade {shading['diffshade_ms']:.2f} ms, bare {shading['bare_ms']:.2f} ms, "
        f"ratio {shading['ratio']:.2f} (goal <= {SHADING_GOAL}); bare with sum-axis dots {shading['bare_sum_axis_ms']:.2f} ms "
        f"(ratio {shading['ratio_vs_bare_sum_axis']:.2f}); bare with exp(n log x) {shading['bare_exp_log_pow_ms']:.2f} ms"
    )

    # 2. forward + Jacobian over 8 parameters
    sphere = scene.materials[0]
    point = scene.lights[0]
    i0 = jnp.asarray(point.intensity, dtype=dtype)

    def to_params(x, p):
        return eqx.tree_at(
            lambda q: (q.materials[0].kd, q.materials[0].ks, q.materials[0].n, q.lights[0].intensity),
            p,
            (x[0:3], x[3:6], x[6], x[7] * i0),
        )

    x0 = jnp.concatenate([sphere.kd, sphere.ks, jnp.atleast_1d(sphere.n), jnp.ones(1)]).astype(dtype)

    @eqx.filter_jit
    def forward(r, x, p):
        return r(to_params(x, p))

    @eqx.filter_jit
    def forward_and_jacobian(r, x, p):
        def f(x):
            y = r(to_params(x, p))
            return y, y

        jac, y = jax.jacfwd(f, has_aux=True)(x)
        return y, jac

    y, jac = forward_and_jacobian(renderer, x0, params)
    assert jac.shape == (size, size, 3, 8), jac.shape
    # A check that the Jacobian is the derivative: central differences on two entries.
    rel_eps = 1e-3 if dtype == jnp.float32 else 1e-6
    fd = {}
    for k, name in ((0, "kd_r"), (6, "n")):
        eps = rel_eps * max(1.0, abs(float(x0[k])))
        e = jnp.zeros(8, dtype).at[k].set(eps)
        d = (forward(renderer, x0 + e, params) - forward(renderer, x0 - e, params)) / (2 * eps)
        fd[name] = float(jnp.max(jnp.abs(d - jac[..., k])) / jnp.max(jnp.abs(jac[..., k])))
    t = time_interleaved(
        {"forward": lambda: forward(renderer, x0, params), "forward_and_jacobian": lambda: forward_and_jacobian(renderer, x0, params)},
        repeats,
    )
    jacobian = {
        "parameters": ["sphere.kd (3)", "sphere.ks (3)", "sphere.n", "point light intensity scale"],
        "forward_ms": t["forward"]["median_ms"],
        "forward_and_jacobian_ms": t["forward_and_jacobian"]["median_ms"],
        "ratio": t["forward_and_jacobian"]["median_ms"] / t["forward"]["median_ms"],
        "ratio_min": t["forward_and_jacobian"]["min_ms"] / t["forward"]["min_ms"],
        "goal": JACOBIAN_GOAL,
        "finite_difference_rel_error": fd,
        "timings": t,
    }
    jacobian["meets_goal"] = jacobian["ratio"] <= JACOBIAN_GOAL
    log(
        f"  jacobian: forward {jacobian['forward_ms']:.2f} ms, forward+jacfwd(8) {jacobian['forward_and_jacobian_ms']:.2f} ms, "
        f"ratio {jacobian['ratio']:.2f} (goal <= {JACOBIAN_GOAL}); FD check {fd}"
    )
    # 3. what single operations cost on size x size pixels (where the time goes): one
    # channel for the element-wise maths, (size, size, 3) for the 3-vector dot products
    xs = jnp.asarray(np.random.default_rng(0).uniform(0.01, 1.0, (size, size)), dtype=dtype)
    n40 = jnp.asarray(40.0, dtype)
    xs3 = jnp.asarray(np.random.default_rng(1).uniform(-1.0, 1.0, (size, size, 3)), dtype=dtype)
    ops3 = {
        "dot3 as sum(a * b, axis=-1)": jax.jit(lambda a: jnp.sum(a * a, axis=-1)),
        "dot3 as vmap(jnp.dot)": jax.jit(lambda a: jax.vmap(jnp.dot)(a.reshape(-1, 3), a.reshape(-1, 3)).reshape(a.shape[:2])),
        "dot3 as x x + y y + z z": jax.jit(lambda a: a[..., 0] * a[..., 0] + a[..., 1] * a[..., 1] + a[..., 2] * a[..., 2]),
    }
    ops = {
        "multiply_add": jax.jit(lambda x: x * 1.5 + 0.5),
        "sqrt": jax.jit(jnp.sqrt),
        "power(x, n)": jax.jit(lambda x: jnp.power(x, n40)),
        "exp(n log x)": jax.jit(lambda x: jnp.exp(n40 * jnp.log(x))),
        "arccos": jax.jit(jnp.arccos),
        "cos": jax.jit(jnp.cos),
    }
    fns = {k: (lambda f=f: f(xs)) for k, f in ops.items()}
    fns.update({k: (lambda f=f: f(xs3)) for k, f in ops3.items()})
    t = time_interleaved(fns, repeats)
    elementwise = {k: v["median_ms"] for k, v in t.items()}
    log("  single ops: " + ", ".join(f"{k} {v:.2f} ms" for k, v in elementwise.items()))
    checks = call_checks(repeats)
    return {
        "elementwise_ms": elementwise,
        "call_checks": checks,
        "dtype": jnp.dtype(dtype).name,
        "size": size,
        "effects": sorted(renderer.effects),
        "prepare_s": t_prep,
        "agreement": agreement,
        "shading": shading,
        "jacobian": jacobian,
    }


def call_checks(repeats, size=64, calls=200):
    """What a Renderer's per-call input checks (``render._render._checked``) cost against its 64² shading call.

    The scene with shadows, so every check runs (shape count, light kinds, each
    shadowing light where its rays went, the terms compiled in). Each timing is
    ``calls`` back-to-back checks, divided by ``calls``: one check is microseconds.
    """
    from diffshade.render._render import _checked  # noqa: PLC0415 (private: what is measured)

    scene = ds.scenes.builtin("three_lights", width=size, height=size)
    renderer = ds.prepare(scene)
    params = scene.params

    def checks():
        for _ in range(calls):
            _checked(renderer, params)

    t = time_interleaved({"checks": checks, "call": lambda: renderer(params)}, repeats)
    check_us = 1e3 * t["checks"]["median_ms"] / calls
    log(f"  per-call checks at {size}²: {check_us:.1f} us against a {t['call']['median_ms']:.2f} ms call "
        f"({100 * check_us / (1e3 * t['call']['median_ms']):.2f} %)")
    return {"size": size, "effects": sorted(renderer.effects), "check_us": check_us, "call_ms": t["call"]["median_ms"],
            "share": check_us / (1e3 * t["call"]["median_ms"]), "timings": t}


def main(args):
    machine = machine_info()
    if args.dtype != "both":
        result = run_one(args.size, args.repeats)
        if args.part:
            Path(args.part).write_text(json.dumps(result))
            return result
        runs = [result]
    else:
        runs = [run_one(args.size, args.repeats)]
        with tempfile.TemporaryDirectory() as tmp:
            part = Path(tmp) / "float64.json"
            cmd = [sys.executable, __file__, "--dtype", "float64", "--size", str(args.size)]
            cmd += ["--repeats", str(args.repeats), "--part", str(part)]
            subprocess.run(cmd, check=True)
            runs.append(json.loads(part.read_text()))
    results = {
        "benchmark": "perf_shading",
        "scene": f"diffshade.scenes.builtin('three_lights', width={args.size}, height={args.size})",
        "machine": machine,
        "timing": "compile excluded, median of interleaved repeats, block_until_ready",
        "runs": {r["dtype"]: r for r in runs},
        "loadavg_at_end": load_average(),
    }
    path = write_json(Path(args.out) / "perf_shading.json", results, script=__file__, measures=MEASURES)
    log(f"wrote {path}")
    return results


if __name__ == "__main__":
    main(ARGS)
