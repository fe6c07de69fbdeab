"""Build and execute ``03_material_fitting.ipynb`` (fitting k_a, k_d, k_s, n and light values to images).

    .venv/bin/python notebooks/make_03.py            # build, execute, save with outputs
    .venv/bin/python notebooks/make_03.py --no-run   # build only (no outputs)

The harness is ``_nbbuild.py``; the API the notebook teaches is ``diffshade.fit``
(``diffshade/fit.py``). Neighbours: make_01.py (local illumination), make_02.py
(the Mitsuba references the targets here come from).
"""

from __future__ import annotations

from _nbbuild import Notebook

NB = Notebook("03_material_fitting.ipynb", "Build and execute the material-fitting tutorial.", __file__)
md, code = NB.md, NB.code

# ------------------------------------------------------------------------------------
md(r"""
# 03 · Material fitting: recovering $k_a$, $k_d$, $k_s$, $n$ from images, with error bars

`ds.fit(scene, target, params=[...])` recovers material and light values from a
reference image by least squares,

$$\min_\theta \sum_{\text{pixels}} w\,\bigl(\text{render}(\theta) - \text{target}\bigr)^2 ,$$

with an optimistix solver (Levenberg-Marquardt by default). The geometry stage
(which pixel sees which point of which surface) runs once; the solver then calls
only the shading stage and its exact Jacobian (forward mode: a few parameters,
many pixels). The fit owns the maps from the solver's unconstrained coordinates to
physical values (a sigmoid for $k \in (0, 1)$, $n = 1 + \mathrm{softplus}$, a
softplus for intensities), so the renderer only ever sees valid materials.

This notebook fits Mitsuba renders and diffshade's own, and looks at:

1. the target and the starting guess;
2. a fit of $k_a, k_d, k_s, n$, its convergence and its residual image;
3. standard errors and correlations from the Gauss-Newton covariance;
4. identifiability: what happens when the images cannot separate two values;
5. the hard case $n = 200$ from $n = 5$, and the exponent scan;
6. what accuracy costs: film size and float32 / float64;
7. noise, and whether the error bars are calibrated.

Films are small (32 to 128 pixels a side) so that the whole notebook runs in
about a minute on a laptop CPU.
""")

code(r"""
import time
import warnings

import jax

# float64 for the shading stage unless a fit asks for float32 (section 6 compares the two).
# A notebook's choice: the library never changes JAX's configuration itself.
jax.config.update("jax_enable_x64", True)

import matplotlib.pyplot as plt
import numpy as np

import diffshade as ds
import diffshade.mitsuba  # noqa: F401  (ds.mitsuba.reference: Mitsuba renders in diffshade's units)
from diffshade.fit import SCAN_EXPONENTS
from diffshade.io.metrics import scene_interior_mask

%config InlineBackend.figure_formats = ["png"]
plt.rcParams.update({"figure.dpi": 80})
T_START = time.perf_counter()
SIZE, SUPERSAMPLE, SPP = 64, 2, 256
print("diffshade", ds.__version__, "| jax", jax.__version__, "|", jax.devices()[0].platform)
""")

code(r"""
# Renders are linear radiance; for display, clip to [0, 1] and apply the sRGB transfer curve (8 bits).
srgb = ds.imageio.to_srgb8


def with_material(scene, material):
    # the same one-shape scene (camera, mesh, lights) with another material: a starting guess
    shape = scene.shapes[0]
    return ds.Scene(scene.camera, [ds.Shape(shape.mesh, material, name=shape.name)], scene.lights, ambient=scene.ambient)


def material_values(material):
    return {"ka": np.asarray(material.ka), "kd": np.asarray(material.kd), "ks": np.asarray(material.ks), "n": float(material.n)}


def max_rel_error(result, truth):
    # largest relative error over every fitted coordinate (R, G, B of each colour value)
    return max(float(np.max(np.abs(np.atleast_1d(result.params[k]) - truth[k]) / np.abs(truth[k]))) for k in result.params)


def fit_quietly(*args, **kwargs):
    # ds.fit, with the warnings it emits returned as strings (printed where they are the point)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        result = ds.fit(*args, **kwargs)
    return result, [str(w.message) for w in caught]
""")

# ------------------------------------------------------------------------------------
md(r"""
## 1 · The target and the start

The target is Mitsuba's render of the built-in Phong sphere (classic Phong, one
point light and an ambient light), made by `ds.mitsuba.reference`: Mitsuba's
`direct` integrator, one emitter per pass, a box filter, in diffshade's units. Its
material values are the truth the fit should find. The start is the same scene
with a grey material and a low exponent.

Two choices follow from comparing a Mitsuba render (each pixel the mean over its
area) with diffshade's (point samples): the fit samples each pixel 2 x 2 times
(`supersample=2`), and it uses only *interior* pixels
(`ds.metrics.scene_interior_mask`), away from the silhouette where the two
renderers necessarily differ.
""")

code(r"""
truth_scene = ds.scenes.builtin("sphere", width=SIZE, height=SIZE)
truth = material_values(truth_scene.shapes[0].material)
start_scene = with_material(truth_scene, ds.Phong(ka=0.5, kd=0.5, ks=0.1, n=10.0))
start = material_values(start_scene.shapes[0].material)

t0 = time.perf_counter()
target = ds.mitsuba.reference(truth_scene, spp=SPP)
print(f"Mitsuba target: {SIZE} x {SIZE} pixels, {SPP} spp, {time.perf_counter() - t0:.2f} s")
mask = scene_interior_mask(truth_scene)
print(f"interior pixels fitted: {int(mask.sum())} of {mask.size}")
for k in truth:
    print(f"  {k:<3} truth {np.round(truth[k], 3)}   start {np.round(start[k], 3)}")

start_image = np.asarray(ds.render(start_scene, supersample=SUPERSAMPLE))
fig, axes = plt.subplots(1, 3, figsize=(8.4, 2.9))
for ax, img, title in zip(axes, (target, start_image), ("target (Mitsuba)", "start (diffshade)")):
    ax.imshow(srgb(img), interpolation="nearest")
    ax.set_title(title, fontsize=9)
axes[2].imshow(mask, cmap="gray", interpolation="nearest")
axes[2].set_title("fitted pixels (interior mask)", fontsize=9)
for ax in axes:
    ax.set_xticks([]), ax.set_yticks([])
fig.tight_layout()
plt.show()
""")

# ------------------------------------------------------------------------------------
md(r"""
## 2 · Fitting $k_a$, $k_d$, $k_s$, $n$

Ten unknowns: $k_a$, $k_d$, $k_s$ in RGB and the exponent $n$. Because $n$ is among
them, the fit first improves its start with an exponent scan (section 5 shows
what that does). `FitResult.summary(truth=...)` prints each value with its
standard error and, given the truth, its relative error; `result.seconds` splits
the time into the geometry stage, the start, the compilation and the solve.
""")

code(r"""
result = ds.fit(start_scene, target, params=["ka", "kd", "ks", "n"], mask=mask, supersample=SUPERSAMPLE)
print(result.summary(truth=truth))
print({k: round(v, 3) for k, v in result.seconds.items()})
""")

md(r"""
`result.history` holds the loss (mean squared residual per pixel channel) and the
values at the solver's start (step 0, after the exponent scan) and after every
step. The residual image is the fitted scene
(`result.scene`) rendered again, minus the target, on the fitted pixels.
""")

code(r"""
steps = [h["step"] for h in result.history]
losses = [h["loss"] for h in result.history]
fitted_image = np.asarray(ds.render(result.scene, supersample=SUPERSAMPLE))
residual = np.where(mask, (fitted_image - target).mean(axis=-1), np.nan)
lim = float(np.nanmax(np.abs(residual)))

fig, (ax0, ax1, ax2) = plt.subplots(1, 3, figsize=(11, 3.2), gridspec_kw={"width_ratios": [1.4, 1, 1.2]})
ax0.semilogy(steps, losses, "o-", ms=3)
ax0.set_xlabel("step"), ax0.set_ylabel("loss (mean squared residual)")
ax0.set_title(f"{result.solver}: {result.iterations} steps from the scanned start", fontsize=9)
ax0.grid(alpha=0.3)
ax1.imshow(srgb(fitted_image), interpolation="nearest")
ax1.set_title("fitted (diffshade)", fontsize=9)
im = ax2.imshow(residual, cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest")
ax2.set_title("fitted - target (mean of RGB)", fontsize=9)
fig.colorbar(im, ax=ax2, shrink=0.85)
for ax in (ax1, ax2):
    ax.set_xticks([]), ax.set_yticks([])
fig.tight_layout()
plt.show()
rms_target = float(np.sqrt(np.mean(target[mask] ** 2)))
scene_start_loss = float(np.mean((start_image - target)[mask] ** 2))  # the loss's definition, at the scene's values
print(f"loss {scene_start_loss:.3e} at the scene's values -> {losses[0]:.3e} after the exponent scan "
      f"(n = {result.history[0]['params']['n']:.1f}) -> {losses[-1]:.3e} after {result.iterations} solver steps")
print(f"residual RMS {np.sqrt(result.loss):.2e} = {np.sqrt(result.loss) / rms_target:.2%} of the target's RMS; "
      f"largest |residual| {lim:.2e}")
""")

# ------------------------------------------------------------------------------------
md(r"""
## 3 · Standard errors and correlations

At the optimum the residuals are nearly linear in the parameters, $r(\theta) \approx
r(\hat\theta) + J\,(\theta - \hat\theta)$. If the target's pixels carry independent
noise of one variance $\sigma^2$, the least-squares estimate then has the
Gauss-Newton covariance

$$\operatorname{Cov}(\hat\theta) \approx s^2\,(J^\top J)^{-1}, \qquad s^2 = \frac{\mathrm{RSS}}{m - p},$$

with $m$ residuals and $p$ parameters; $s^2$ estimates $\sigma^2$ from the residuals
themselves. `result.stderr` holds the square roots of its diagonal (carried to each
reported value), `result.correlation` the normalised matrix, `result.labels` its
rows. The correlation shows which values the image trades against each other.
""")

code(r"""
labels = result.labels
corr = result.correlation
fig, ax = plt.subplots(figsize=(5.4, 4.6))
im = ax.imshow(corr, cmap="RdBu_r", vmin=-1, vmax=1)
ax.set_xticks(range(len(labels)), labels, rotation=60, fontsize=8)
ax.set_yticks(range(len(labels)), labels, fontsize=8)
for i in range(len(labels)):
    for j in range(len(labels)):
        ax.text(j, i, f"{corr[i, j]:.2f}", ha="center", va="center", fontsize=6,
                color="white" if abs(corr[i, j]) > 0.6 else "black")
fig.colorbar(im, ax=ax, shrink=0.8)
ax.set_title("correlation of the fitted coordinates", fontsize=9)
fig.tight_layout()
plt.show()

off = np.abs(corr - np.eye(len(labels)))
i, j = np.unravel_index(np.argmax(off), off.shape)
print(f"strongest correlation: {labels[i]} with {labels[j]}: {corr[i, j]:+.3f}")
print(f"condition number of the column-scaled Jacobian: {result.condition:.1f}")
print(f"noise estimate s = {result.sigma:.2e} (radiance units), from {result.residuals} residuals")
""")

md(r"""
The standard error describes only the scatter that independent pixel noise would
cause. Comparing the actual error with it, $z = (\hat\theta - \theta_{\text{true}}) /
\text{stderr}$, tells whether that is what the residual is: for independent noise
$|z|$ is rarely above 2. A second Mitsuba render with another seed measures how
much of the residual is Mitsuba's own noise; what it does not explain is a
systematic difference between the two renderers (a Mitsuba pixel is an area mean
over the exact sphere, a diffshade pixel 2 x 2 point samples of a tessellated
one), which the covariance formula does not know about. Section 7 checks the
calibration where the noise *is* independent.
""")

code(r"""
print(f"{'value':<8} {'fitted':>10} {'truth':>8} {'rel error':>10} {'stderr':>10} {'z':>8}")
for name, value in result.params.items():
    v, e, t = np.atleast_1d(value), np.atleast_1d(result.stderr[name]), np.atleast_1d(truth[name])
    for c in range(v.size):
        label = name if v.size == 1 else f"{name}[{'rgb'[c]}]"
        print(f"{label:<8} {v[c]:>10.5f} {t[c]:>8.3f} {abs(v[c] - t[c]) / t[c]:>10.2e} {e[c]:>10.2e} {(v[c] - t[c]) / e[c]:>8.1f}")

# Mitsuba's own per-pixel noise: two independent renders differ by sqrt(2) times it
second = ds.mitsuba.reference(truth_scene, spp=SPP, seed=1)
mitsuba_noise = float(np.sqrt(np.mean((second[mask] - target[mask]) ** 2) / 2.0))
print(f"residual RMS s = {result.sigma:.2e}; Mitsuba's noise alone = {mitsuba_noise:.2e} per pixel channel "
      f"({mitsuba_noise**2 / result.sigma**2:.0%} of the residual variance)")
""")

# ------------------------------------------------------------------------------------
md(r"""
## 4 · Identifiability: $k_d$ together with the light's intensity

Under one light with no highlight, a pixel's diffuse radiance is
$I_p\,k_d\cos\theta / d^2$: doubling $k_d$ and halving $I_p$ gives the same image,
so no fit can tell them apart. Here the target is Mitsuba's render of a
Lambertian sphere ($k_s = 0$) and the fit is asked for $k_d$ and the point
light's intensity (one grey value, `grey=("intensity",)`). The Jacobian at the
optimum is then rank-deficient; the fit says which combination the images do
not determine, reports `inf` for the standard errors involved (never a NaN, never
an arbitrary number), and warns.
""")

code(r"""
light = truth_scene.lights[0]
true_kd, true_intensity = np.array([0.6, 0.4, 0.2]), float(np.asarray(light.intensity)[0])
lambert = with_material(truth_scene, ds.Phong(ka=0.3, kd=true_kd, ks=0.0))
lambert_target = ds.mitsuba.reference(lambert, spp=SPP)

guess = ds.Scene(
    truth_scene.camera,
    [ds.Shape(truth_scene.shapes[0].mesh, ds.Phong(ka=0.3, kd=0.5, ks=0.0), name="sphere")],
    [ds.PointLight(light.position, intensity=0.5 * true_intensity)],
    ambient=truth_scene.ambient,
)
degenerate, caught = fit_quietly(
    guess, lambert_target, params=["kd", "intensity"], grey=("intensity",), mask=mask, supersample=SUPERSAMPLE
)
for w in caught:
    print("warning:", w)
print(degenerate.summary(truth={"kd": true_kd, "intensity": true_intensity}))
print("identifiable:", degenerate.identifiable, "| diagnostics:", degenerate.diagnostics)
product = degenerate.params["kd"] * degenerate.params["intensity"]
print(f"kd * intensity fitted {np.round(product, 4)}, true {true_kd * true_intensity}: "
      f"max rel error {np.max(np.abs(product / (true_kd * true_intensity) - 1)):.1e}")
""")

md(r"""
The values themselves are wherever the solver stopped along the valley of equal
images; their product is what the images fix, and it matches the truth. To
recover $k_d$ itself, fix the light's intensity (a calibrated lamp) or add an
image that separates them.

## 5 · The hard case: $n = 200$ from $n = 5$

A sharp highlight covers a few pixels. Away from it, $\cos^n\alpha$ is all but zero
for every $n$ near the truth, and at a low starting exponent the model's broad,
dim highlight looks nothing like the target's, so the loss says little about where
the true $n$ is. The fit's remedy (`init="scan"`, the default whenever `n` is
fitted): try each exponent of `SCAN_EXPONENTS` (log-spaced from 1 to 1024) and at
each one solve the material coefficients, in which the image is linear, by linear
least squares; start the solver from the best pair. `init="start"` skips the scan
and starts from the scene's values.

The target here is diffshade's own render at $n = 200$ (noise-free, the fit's own
model), so both runs can be judged exactly: did they reach the optimum, and in
how many steps?
""")

code(r"""
hard_truth = dict(truth, n=200.0)
hard_target = np.asarray(ds.render(with_material(truth_scene, ds.Phong(**hard_truth)), supersample=SUPERSAMPLE))
hard_start = with_material(truth_scene, ds.Phong(ka=0.5, kd=0.5, ks=0.1, n=5.0))
print(f"SCAN_EXPONENTS: {len(SCAN_EXPONENTS)} values, {SCAN_EXPONENTS[0]:g} ... {SCAN_EXPONENTS[-1]:g}")
hard = {}
for init in ("scan", "start"):
    hard[init], caught = fit_quietly(
        hard_start, hard_target, params=["ka", "kd", "ks", "n"], mask=mask, supersample=SUPERSAMPLE, init=init
    )
    r = hard[init]
    first = r.history[0]
    print(f"init={init!r:8} solver starts at n = {first['params']['n']:7.2f}, ks = {np.round(first['params']['ks'], 3)}, "
          f"loss {first['loss']:.2e}")
    print(f"{'':14}ends at n = {r.params['n']:.6g} after {r.iterations} steps, loss {r.loss:.2e}, "
          f"converged {r.converged}, max rel error {max_rel_error(r, hard_truth):.1e}, solve {r.seconds['solve']:.2f} s")
    for w in caught:
        print(f"{'':14}warning: {w}")
""")

code(r"""
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.2))
for init, r in hard.items():
    ax0.semilogy([h["step"] for h in r.history], [h["loss"] for h in r.history], "o-", ms=3, label=f"init={init!r}")
    ax1.semilogy([h["step"] for h in r.history], [h["params"]["n"] for h in r.history], "o-", ms=3, label=f"init={init!r}")
ax1.axhline(200.0, color="k", lw=0.8, ls="--", label="true n")
ax0.set_ylabel("loss"), ax1.set_ylabel("n")
for ax in (ax0, ax1):
    ax.set_xlabel("step"), ax.grid(alpha=0.3), ax.legend(fontsize=8)
fig.suptitle("n = 200 from n = 5", fontsize=10)
fig.tight_layout()
plt.show()
""")

md(r"""
The scan puts the solver's first iterate at the scanned exponent nearest the
optimum, with the coefficients that best match it there, so the iterations that
remain only polish. Without it the solver climbs the exponent from the start, a
damped step at a time; the printout above shows how many steps each took here and
where each ended, and the plot the path of $n$.

## 6 · What accuracy costs: film size and float32 / float64

Two targets per film size, each fitted on the interior pixels with one sample per
pixel, from the start of section 2 as it is (`init="start"`: the exponent scan is
compiled per film size too, and LM does not need it from this start, as the
`converged` column shows):

- **Mitsuba** (64 spp): what a user has. Its error is Mitsuba's noise plus what
  the two renderers do differently at the pixel scale;
- **diffshade** (its own float64 render): no noise and no model difference, so
  what is left is the solver's and the arithmetic's error.

Each film size and dtype is a new compiled function (shapes are part of a JAX
compilation), so the first fit of each pays `compile`; the second fit at the same
size reuses it. That is also why float32 is tried at the two ends of the range
only: every extra pair costs a compilation, and this notebook is meant to run in
about a minute. The time plotted is the fit without compilation (geometry stage,
start, solve, standard errors).
""")

code(r"""
rows = []
SIZES = (32, 64, 128)
DTYPES = {32: ("float64", "float32"), 64: ("float64",), 128: ("float64", "float32")}
for size in SIZES:
    scene = ds.scenes.builtin("sphere", width=size, height=size)
    size_mask = scene_interior_mask(scene)
    targets = {"mitsuba": ds.mitsuba.reference(scene, spp=64), "diffshade": np.asarray(ds.render(scene, dtype="float64", supersample=1))}
    start_s = with_material(scene, ds.Phong(ka=0.5, kd=0.5, ks=0.1, n=10.0))
    for dtype in DTYPES[size]:
        for kind, tgt in targets.items():
            r, caught = fit_quietly(start_s, tgt, params=["ka", "kd", "ks", "n"], mask=size_mask, dtype=dtype, init="start")
            s = r.seconds
            rows.append(dict(size=size, dtype=dtype, target=kind, error=max_rel_error(r, truth), steps=r.iterations,
                             converged=r.converged, compile=s["compile"], fit=s["total"] - s["compile"], warnings=len(caught)))
            for w in caught:
                print(f"{size}² {dtype} {kind}: warning: {w}")

print(f"{'film':>5} {'dtype':>8} {'target':>10} {'max rel err':>12} {'steps':>6} {'converged':>10} {'compile s':>10} {'fit s':>7}")
for row in rows:
    print(f"{row['size']:>5} {row['dtype']:>8} {row['target']:>10} {row['error']:>12.2e} {row['steps']:>6} "
          f"{str(row['converged']):>10} {row['compile']:>10.2f} {row['fit']:>7.3f}")
""")

code(r"""
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.6))
styles = {("mitsuba", "float64"): "o-", ("mitsuba", "float32"): "s--", ("diffshade", "float64"): "o-", ("diffshade", "float32"): "s--"}
for (kind, dtype), style in styles.items():
    sel = [row for row in rows if row["target"] == kind and row["dtype"] == dtype]
    ax = ax0 if kind == "mitsuba" else ax1
    ax.loglog([row["fit"] for row in sel], [row["error"] for row in sel], style, label=dtype)
    for row in sel:
        offset = (3, 3) if dtype == "float64" else (3, -10)
        ax.annotate(f"{row['size']}²", (row["fit"], row["error"]), fontsize=7, textcoords="offset points", xytext=offset)
for ax, kind in ((ax0, "Mitsuba target (64 spp)"), (ax1, "diffshade target (noise-free)")):
    ax.set_xlabel("fit time without compilation [s]"), ax.set_ylabel("max relative error of ka, kd, ks, n")
    ax.set_title(kind, fontsize=9), ax.grid(alpha=0.3, which="both"), ax.legend(fontsize=8)
fig.tight_layout()
plt.show()

by = {(row["target"], row["dtype"], row["size"]): row for row in rows}
both = [s for s in SIZES if "float32" in DTYPES[s]]
print(f"Mitsuba target, float64: error {by['mitsuba', 'float64', SIZES[0]]['error']:.1e} at {SIZES[0]}² -> "
      f"{by['mitsuba', 'float64', SIZES[-1]]['error']:.1e} at {SIZES[-1]}²; float32 differs from float64 by at most "
      f"{max(abs(by['mitsuba', 'float32', s]['error'] - by['mitsuba', 'float64', s]['error']) for s in both):.1e}")
print(f"diffshade target: float64 error <= {max(by['diffshade', 'float64', s]['error'] for s in SIZES):.1e}, "
      f"float32 <= {max(by['diffshade', 'float32', s]['error'] for s in both):.1e}")
print(f"float32 machine epsilon: {np.finfo(np.float32).eps:.1e}")
print(f"compilation: {min(row['compile'] for row in rows if row['compile'] > 0):.1f} ... "
      f"{max(row['compile'] for row in rows):.1f} s per film size and dtype")
""")

md(r"""
On the Mitsuba target the error falls as the film grows, and float32 and float64
agree to within the difference printed above: what limits the recovered values
there is not rounding but the target itself, which differs from diffshade's model
(Mitsuba's noise, and its area-averaged pixels against one point sample here). On
the noise-free target, the fit's own model, the dtypes part: float64 recovers the
values to its rounding, float32 to the level printed above, which is what its
seven digits allow. Compilation is paid once per film size and dtype; compare its
column with the fit time.
The full curves, up to 512², are in `docs/benchmarks.md`.

## 7 · Noise, and whether the error bars are calibrated

The standard errors assume independent noise of one variance. To check them where
that holds, add Gaussian noise ($\sigma$ = 1% of the mean interior radiance) to
diffshade's own render on the fitted pixels, fit each of 30 seeded draws, and
collect $z = (\hat\theta - \theta_\text{true}) / \text{stderr}$ for all ten
coordinates. Calibrated error bars give $z \sim N(0, 1)$: about 95% of them within
$\pm 2$, a standard deviation of 1, and a noise estimate $s$ equal to the $\sigma$
that was added.
""")

code(r"""
scene = ds.scenes.builtin("sphere", width=64, height=64)
clean = np.asarray(ds.render(scene, dtype="float64", supersample=1))
noise_mask = scene_interior_mask(scene)
sigma = 0.01 * float(clean[noise_mask].mean())
noisy_start = with_material(scene, ds.Phong(ka=0.5, kd=0.5, ks=0.1, n=10.0))
print(f"sigma = {sigma:.2e}; the darkest fitted pixel is {clean[noise_mask].min() / sigma:.1f} sigma above 0")

rng = np.random.default_rng(2024)
zs, s_ratio, n_warn, lowest = [], [], 0, np.inf
t0 = time.perf_counter()
for draw in range(30):
    noisy = clean + noise_mask[..., None] * rng.normal(0.0, sigma, clean.shape)  # noise on the fitted pixels only
    r, caught = fit_quietly(noisy_start, noisy, params=["ka", "kd", "ks", "n"], mask=noise_mask, init="start")
    n_warn += len(caught)
    lowest = min(lowest, float(noisy[noise_mask].min()))  # > 0: no draw was clipped (fit rejects negative targets)
    zs.append(np.concatenate([(np.atleast_1d(r.params[k]) - truth[k]) / np.atleast_1d(r.stderr[k]) for k in truth]))
    s_ratio.append(r.sigma / sigma)
zs = np.array(zs)
print(f"30 fits in {time.perf_counter() - t0:.1f} s ({n_warn} warnings); lowest noisy pixel {lowest:.2e}")
print(f"|z| <= 2 for {np.mean(np.abs(zs) <= 2):.1%} of {zs.size} coordinates (normal: 95.4%); "
      f"z mean {zs.mean():+.2f}, std {zs.std(ddof=1):.2f}; s / sigma = {np.mean(s_ratio):.3f}")

grid = np.linspace(-4, 4, 200)
fig, ax = plt.subplots(figsize=(5.6, 3.2))
ax.hist(zs.ravel(), bins=np.linspace(-4, 4, 25), density=True, alpha=0.6, label=f"{zs.size} z-scores")
ax.plot(grid, np.exp(-0.5 * grid**2) / np.sqrt(2 * np.pi), "k", lw=1, label="N(0, 1)")
ax.set_xlabel("z = (fitted - true) / stderr"), ax.set_ylabel("density")
ax.legend(fontsize=8), ax.grid(alpha=0.3)
fig.tight_layout()
plt.show()
print(f"notebook ran in {time.perf_counter() - T_START:.0f} s")
""")


if __name__ == "__main__":
    NB.main()
