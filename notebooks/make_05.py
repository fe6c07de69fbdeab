"""Build and execute ``05_ray_tracing.ipynb`` (Whitted ray tracing: the tree, the seed's scene, Mitsuba, TIR, a fit of ior).

    .venv/bin/python notebooks/make_05.py            # build, execute, save with outputs
    .venv/bin/python notebooks/make_05.py --no-run   # build only (no outputs)

The harness is ``_nbbuild.py``; the API the notebook teaches is
``diffshade.render(method="raytrace")``, ``diffshade.raytrace.prepare``
(``RayTracer``, ``paths``, ``changed``), ``diffshade.mitsuba.whitted_reference``
and ``diffshade.fit(..., method="raytrace")``.
Neighbours: make_02.py (Mitsuba cross-validation of the local models), benchmarks/raytrace.py
(the depth, cutoff and back-end sweep this notebook samples), tests/test_raytrace*.py.
"""

from __future__ import annotations

from _nbbuild import Notebook

NB = Notebook("05_ray_tracing.ipynb", "Build and execute the ray-tracing tutorial.", __file__)
md, code = NB.md, NB.code

# ------------------------------------------------------------------------------------
md(r"""
# 05 · Whitted ray tracing: mirrors, refraction, total internal reflection, and a fit of the index of refraction

The local models of notebook 01 shade the first surface a camera ray meets.
Whitted's ray tracer (1980) follows the light further: at every surface a ray
hits, a *reflected* ray leaves where the material mirrors ($k_r$) and a
*transmitted* one where it lets light through ($k_t$), bent by Snell's law
$\eta_1 \sin\theta_1 = \eta_2 \sin\theta_2$; past the critical angle
$\arcsin(1/n)$ there is no transmitted ray (total internal reflection) and all
of the light is reflected. At every node, shadow rays to every light give the
local model; the node values are summed up the tree:

$$I = I_\text{local} + w_r\, I_\text{reflected} + w_t\, I_\text{transmitted},$$

with the seed's constants $w_r = k_r$, $w_t = k_t$, or, for glass
(`fresnel=True`), the exact unpolarised Fresnel reflectance $F(\theta, n)$:
$w_r = F$, $w_t = 1 - F$.

diffshade splits this in its two stages. The *geometry stage* traces the tree
once and records its structure: which primitive each node hits (a triangle, or
an analytic sphere: a glass ball must not refract through facets), from which
side, whether it is totally reflected, which lights it sees. The *shading stage*
recomputes every hit point, direction and weight on those recorded primitives as
a differentiable function of the parameters, $n$ included, and folds the tree.
So the image has exact, finite gradients in $k_r$, $k_t$ and the index of
refraction, at the critical angle too, which Mitsuba does not offer (its
dielectric's $\eta$ is not differentiable).

1. the seed's scene, `whitted`: six objects, each showing one behaviour, and the tree's depth;
2. one pixel's ray tree, drawn in 3-D;
3. diffshade against Mitsuba on a mirror and a glass ball, with difference images;
4. total internal reflection: the image across the critical angle, and its gradient;
5. fitting the index of refraction from Mitsuba's image.
""")

code(r"""
import math
import time
import warnings

import jax

# float64: the gradients at the critical angle and the fit below compare against finite differences.
# A notebook's choice: the library never changes JAX's configuration itself.
jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp
import matplotlib.pyplot as plt
import mitsuba as mi
import numpy as np

import diffshade as ds
from diffshade import raytrace
from diffshade.mitsuba import to_mitsuba, whitted_reference

%config InlineBackend.figure_formats = ["png"]
plt.rcParams.update({"figure.dpi": 80})
mi.set_variant("llvm_ad_rgb")
T_START = time.perf_counter()
g = ds.geometry


def show(ax, image, title):
    ax.imshow(np.clip(np.asarray(image) ** (1 / 2.2), 0, 1))
    ax.set_title(title, fontsize=9)
    ax.axis("off")


print("diffshade", ds.__version__, "| jax", jax.__version__, "| mitsuba", mi.__version__)
""")

md(r"""
## 1. The seed's scene

`ds.scenes.builtin("whitted")` holds the six objects of the seed's slide and two
point lights: a glass ball (1, reflects and refracts), a glass block (2, totally
reflects inside its sides), a mirror ball (3, reflects), the floor (4, diffuses),
a red box (5, blocks a light) and a transparent sheet (6, attenuates the light
through it without blocking it: its shadow is lighter with
`transparent_shadows="attenuate"`, Whitted's $k_t$, than with Mitsuba's
`"opaque"`). Depth 0 is the local model alone, the rasterizer's image; each
level adds what the mirrors and the glass pass on.
""")

code(r"""
scene = ds.scenes.builtin("whitted", width=192, height=144)
depths = (0, 1, 2, 8)
fig, axes = plt.subplots(1, len(depths) + 1, figsize=(3.2 * (len(depths) + 1), 2.8))
for ax, depth in zip(axes, depths):
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*leave out.*")  # depths below the default: the cut is the point
        image = ds.render(scene, method="raytrace", depth=depth, supersample=2)
    show(ax, image, f"depth {depth} ({time.perf_counter() - t0:.1f} s)")
attenuated = ds.render(scene, method="raytrace", transparent_shadows="attenuate", supersample=2)
show(axes[-1], attenuated, 'depth 8, "attenuate" shadows')
plt.tight_layout()
""")

md(r"""
The sheet's shadow on the floor (right of the glass block) is dark with
Mitsuba's convention and lit at $k_t = 0.6$ of the light with Whitted's. The
tree stops at the depth asked for; `RayTracer.cut_bound` and `cut_rms` report
the path weight of the branches not traced (the largest, and the RMS over the
samples), and `prepare` warns when the RMS is above 1%.
""")

code(r"""
for depth in (2, 5, 8, 12):
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=".*leave out.*")
        tracer = raytrace.prepare(scene, depth=depth)
    print(f"depth {depth}: path weight left out, RMS {tracer.cut_rms:.2e}, largest {tracer.cut_bound:.2f}")
""")

md(r"""
The largest cut stays large: a ray trapped in the glass block by total internal
reflection keeps its weight however deep the tree, though it sees only the
block's dark inside. `benchmarks/raytrace.py` measures the error each depth
leaves against a depth-12 tree (`docs/benchmarks.md`).

## 2. One pixel's ray tree

`prepare(scene, pixels=[i])` traces the tree of one pixel; `RayTracer.paths`
gives its rays with the parameters' values: origins, hit points, parents and
branches. A pixel on the glass ball: the camera ray splits at the ball into a
reflected ray (orange) and a refracted one (blue), which crosses the ball and
splits again where it leaves.
""")

code(r"""
first_hits = raytrace.trace_tree(scene, depth=0).levels[0]
on_ball = np.flatnonzero(first_hits.hit & (first_hits.shape == 0))  # shape 0: the glass ball
pixel = int(on_ball[len(on_ball) // 3])
tracer = raytrace.prepare(scene, pixels=[pixel])
paths = tracer.paths(scene.params)

fig = plt.figure(figsize=(6, 5))
ax = fig.add_subplot(projection="3d")
for k, level in enumerate(paths):
    for j in range(len(level["hit"])):
        start = level["origin"][j]
        end = level["point"][j] if level["hit"][j] else start + 2.0 * (level["point"][j] - start) / max(
            np.linalg.norm(level["point"][j] - start), 1e-9)
        colour = "k" if k == 0 else ("tab:orange" if level["reflected"][j] else "tab:blue")
        ax.plot(*np.stack([start, end]).T, color=colour, lw=1.5, ls="-" if level["hit"][j] else ":")
        if level["hit"][j]:
            ax.scatter(*end, color=colour, s=10)
u, v = np.mgrid[0 : 2 * np.pi : 24j, 0 : np.pi : 12j]
centre, radius = scene.shapes[0].sphere
ax.plot_wireframe(centre[0] + radius * np.cos(u) * np.sin(v), centre[1] + radius * np.sin(u) * np.sin(v),
                  centre[2] + radius * np.cos(v), color="0.8", lw=0.4)
ax.set_xlabel("x"); ax.set_ylabel("y"); ax.set_zlabel("z")
ax.view_init(elev=20, azim=-60)
ax.set_title("camera ray (black), reflected (orange), transmitted (blue); dotted: leaves the scene", fontsize=9)
for k, level in enumerate(paths):
    print(f"level {k}: {len(level['hit'])} rays, {int(np.sum(level['hit']))} hit a surface")
""")

md(r"""
## 3. diffshade against Mitsuba

Mitsuba has no Whitted integrator: its `path` adds diffuse interreflection the
model leaves out, and `direct` stops at the first surface. The reference
`diffshade.mitsuba.whitted_reference` follows what the model follows on
Mitsuba's own ray casts and BSDF plugins: at a delta surface both lobes of its
BSDF, each weighted by its probability (the mean of Mitsuba's random choice
between reflection and refraction), and at the first diffuse surface its
direct light. The scene is written in diffshade and exported with `to_mitsuba`
(a mirror is Mitsuba's `conductor`, a Fresnel glass its `dielectric`, an
analytic sphere its `sphere`). The test suite checks the same comparison
(`tests/test_raytrace_mitsuba.py`: relative RMSE < 3%, median < 0.5%).
""")

code(r"""
def balls(ior=1.5, width=96, height=64):
    floor = g.rectangle(g.rotate((1, 0, 0), -90) @ g.scale((3.0, 3.0, 1.0)))
    wall = g.rectangle(g.translate((0.0, 1.8, -1.6)) @ g.scale((3.0, 1.8, 1.0)))
    mirror_ball, glass_ball = ((-0.75, 0.55, 0.0), 0.55), ((0.8, 0.5, 0.45), 0.5)
    camera = ds.Camera.look_at((0.0, 1.4, 4.6), (0.0, 0.45, 0.0), (0.0, 1.0, 0.0), fov=50.0, width=width, height=height)
    return ds.Scene(camera, [
        ds.Shape(floor, ds.lambertian((0.6, 0.55, 0.45)), "floor"),
        ds.Shape(wall, ds.lambertian((0.35, 0.45, 0.6)), "wall"),
        ds.Shape(g.icosphere(*mirror_ball), ds.Phong(kd=0.0, ka=0.0, ks=0.0, kr=1.0), "mirror", sphere=mirror_ball),
        ds.Shape(g.icosphere(*glass_ball), ds.Phong(kd=0.0, ka=0.0, ks=0.0, kt=1.0, ior=ior, fresnel=True), "glass",
                 sphere=glass_ball),
    ], [ds.PointLight((1.8, 3.2, 2.6), intensity=np.array([40.0, 38.0, 34.0]) / math.pi)])


DEPTH = 4
truth = balls()
t0 = time.perf_counter()
reference = 0.5 * sum(whitted_reference(to_mitsuba(truth), spp=64, depth=DEPTH, seed=s) for s in (0, 1))
t_ref = time.perf_counter() - t0
t0 = time.perf_counter()
with warnings.catch_warnings():
    warnings.filterwarnings("ignore", message=".*leave out.*")
    ours = np.asarray(raytrace.prepare(truth, depth=DEPTH, cutoff=0.0, supersample=8, rfilter="box")(truth.params))
t_ours = time.perf_counter() - t0
mask = ds.metrics.scene_interior_mask(truth)
errors = ds.metrics.image_errors(ours, reference, mask)
print(f"Mitsuba reference {t_ref:.1f} s, diffshade {t_ours:.1f} s (8 x 8 samples, compilation included)")
print(f"interior pixels: relative RMSE {errors.rel_rmse:.2%}, median relative error {errors.median_rel:.3%}")

fig, axes = plt.subplots(1, 3, figsize=(11, 2.8))
show(axes[0], ours, "diffshade, depth 4")
show(axes[1], reference, "Mitsuba's ray casts and BSDFs")
diff = (ours - reference).sum(axis=-1) / np.maximum(reference.sum(axis=-1), 1e-3)
im = axes[2].imshow(np.where(mask, diff, np.nan), cmap="RdBu", vmin=-0.05, vmax=0.05)
axes[2].set_title("relative difference (interior)", fontsize=9)
axes[2].axis("off")
plt.colorbar(im, ax=axes[2], fraction=0.03)
plt.tight_layout()
""")

md(r"""
The difference is Mitsuba's sampling noise, and at the mirror ball's edges the
8 x 8 samples per pixel of a minified reflection of the whole room.

## 4. Total internal reflection, and the gradient at the critical angle

A ray inside glass meets a face at 45°: below $n = \sqrt 2$ part of it leaves,
above it all of it is reflected. The prism below sends the reflected light to a
red wall and the transmitted light to a green floor. The image is continuous
across the critical angle ($F \to 1$ there), and its derivative in $n$ is finite
on both sides and at $\sqrt 2$ itself, where a naive `refract` returns NaN
(`_numerics.refract` and `fresnel_dielectric` handle the singular set).
""")

code(r"""
def prism(ior):
    glass = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=ior, fresnel=True)
    slope = g.rectangle(g.translate((0.0, 0.0, -1.0)) @ g.rotate((1, 0, 0), 135) @ g.scale(3.0))
    wall = g.rectangle(g.translate((0.0, 4.0, -1.0)) @ g.rotate((1, 0, 0), 90) @ g.scale((100.0, 0.5, 1.0)))
    floor = g.rectangle(g.translate((0.0, 0.0, -20.0)) @ g.scale(100.0))
    camera = ds.Camera.look_at((0.0, 0.0, 3.0), (0.0, 0.0, 2.0), (0.0, 1.0, 0.0), fov=1.0, width=1, height=1)
    return ds.Scene(camera, [ds.Shape(g.rectangle(g.scale(3.0)), glass, "top"), ds.Shape(slope, glass, "slope"),
                             ds.Shape(wall, ds.Phong(kd=0.0, ks=0.0, ka=(1.0, 0.0, 0.0)), "wall"),
                             ds.Shape(floor, ds.Phong(kd=0.0, ks=0.0, ka=(0.0, 1.0, 0.0)), "floor")],
                    ambient=ds.AmbientLight(1.0))


def red_and_green(ior0):
    # the pixel's red (reflected) and green (transmitted) parts as a function of ior, on the tree traced at ior0
    scene = prism(ior0)
    tracer = raytrace.prepare(scene, depth=3, cutoff=0.0, dtype=jnp.float64)

    def f(ior):
        glass = ds.Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=ior, fresnel=True)
        mats = (glass, glass, *scene.params.materials[2:])
        return tracer(scene.params._replace(materials=mats))[0, 0, :2]

    return f


critical = math.sqrt(2.0)
iors = np.linspace(1.3, 1.55, 101)
values, grads = [], []
for n in iors:
    f = red_and_green(n)
    values.append(np.asarray(f(jnp.float64(n))))
    grads.append(np.asarray(jax.jacfwd(f)(jnp.float64(n))))
values, grads = np.array(values), np.array(grads)
for n in (critical - 1e-7, critical, critical + 1e-7):
    f = red_and_green(n)
    print(f"n = sqrt(2) {n - critical:+.0e}: red, green {np.asarray(f(jnp.float64(n))).round(6)}, "
          f"d/dn {np.asarray(jax.jacfwd(f)(jnp.float64(n))).round(4)}")

fig, axes = plt.subplots(1, 2, figsize=(10, 3))
axes[0].plot(iors, values[:, 0], "r", label="reflected (red wall)")
axes[0].plot(iors, values[:, 1], "g", label="transmitted (green floor)")
axes[1].plot(iors, grads[:, 0], "r", label="d red / dn")
axes[1].plot(iors, grads[:, 1], "g", label="d green / dn")
for ax in axes:
    ax.axvline(critical, color="0.5", ls=":")
    ax.set_xlabel("index of refraction n")
    ax.legend(fontsize=8)
axes[0].set_title("the pixel across the critical angle (dotted: n = sqrt 2)", fontsize=9)
axes[1].set_title("its derivative: finite everywhere", fontsize=9)
plt.tight_layout()
""")

md(r"""
The transmitted part falls to zero at $\sqrt 2$ with an infinite slope on the
transmitting side (Fresnel's $\cos\theta_t \to 0$), which no finite sample of
$n$ reaches; the kernels return the one-sided derivative of $\cos\theta_t = 0$
held fixed there, so a fit that steps onto the critical angle gets a finite,
if steep, gradient.

## 5. Fitting the index of refraction from Mitsuba's image

`ds.fit(..., method="raytrace")` fits `kr`, `kt` and `ior` like any other value
(Gauss-Newton on the exact Jacobian). A step can change the tree's structure: a
refracted ray lands on another surface, or total internal reflection starts.
The fit checks the tree at the optimum (`RayTracer.changed` traces it again and
compares it node by node); where it changed, it traces it there, leaves out the
pixels whose tree changes within reach of the optimum (they straddle a
discontinuity no derivative sees) and fits again. `FitResult.retraces` counts
the rounds.
""")

code(r"""
first = raytrace.trace_tree(truth, depth=0).levels[0]  # what each pixel's centre sees
names = [s.name for s in truth.shapes]
glass_pixels = (first.hit & (first.shape == names.index("glass"))).reshape(mask.shape) & mask
start = balls(ior=1.4)
t0 = time.perf_counter()
result = ds.fit(start, reference, ["glass.ior"], method="raytrace", mask=glass_pixels, dtype=jnp.float64,
                method_options={"depth": DEPTH, "cutoff": 0.0}, supersample=8, rfilter="box")
print(f"ior: start 1.4, fitted {result.params['glass.ior']:.5f} +- {result.stderr['glass.ior']:.5f} (truth 1.5), "
      f"{result.retraces} re-trace(s), {result.iterations} steps in the last round, {time.perf_counter() - t0:.1f} s")
""")

md(r"""
The index comes back to a few parts in $10^4$ from a Monte Carlo image of 128
samples per pixel, on the 70 pixels of the glass ball: what limits it is
Mitsuba's noise, which the standard error reports.
""")

md(r"""
## 6. Ray bundles from the lights: the seed's comparison

The tree sees a light only along straight shadow rays, so the floor under the
glass ball is in its shadow and the floor beside the mirror ball gets nothing
off it. The seed's light-side method traces a bundle of rays from each light
through the mirrors and the glass; where one lands on a diffuse surface it
lights it (a caustic map, gathered with a smooth kernel: `bundles=True`, or
`bundles=N` rays per light, and `bundle_width=` its radius). Left the camera's
tree alone, middle with the bundles, right the light they add.
""")

code(r"""
scene = ds.scenes.builtin("whitted", width=192, height=144)
t0 = time.perf_counter()
alone = np.asarray(ds.render(scene, method="raytrace", supersample=2))
t1 = time.perf_counter()
tracer = raytrace.prepare(scene, supersample=2, bundles=True)
both = np.asarray(tracer(scene.params))
t2 = time.perf_counter()
fig, axes = plt.subplots(1, 3, figsize=(12, 3.2))
show(axes[0], alone, f"the tree alone ({t1 - t0:.1f} s)")
show(axes[1], both, f"with {raytrace.DEFAULT_BUNDLES} rays per light ({t2 - t1:.1f} s)")
show(axes[2], 4.0 * (both - alone), "the light the bundles add (x 4)")
plt.tight_layout()
print(f"kernel width {tracer.bundle_width:.3f} (scene units)")
""")

md(r"""
The glass ball focuses the second light into a bright spot inside its shadow,
the glass block lights the floor inside its own, and the mirror ball throws a
ring of reflected light around itself. The bundles' light is a differentiable
function of `ior`, `kr`, `kt` and the lights' intensities (the deposits are
recomputed on their recorded paths, like the tree's nodes); `docs/benchmarks.md`
§10 measures rays and kernel width against the closed form of a plane mirror's
reflected light.
""")

code(r"""
print(f"notebook ran in {time.perf_counter() - T_START:.0f} s")
""")


if __name__ == "__main__":
    NB.main()
