"""Build and execute ``01_local_illumination.ipynb`` (the local-illumination tutorial).

    .venv/bin/python notebooks/make_01.py            # build, execute, save with outputs
    .venv/bin/python notebooks/make_01.py --no-run   # build only (no outputs)

The harness (building, executing in this interpreter's kernel, writing) is
``_nbbuild.py``.
"""

from __future__ import annotations

from _nbbuild import Notebook

NB = Notebook("01_local_illumination.ipynb", "Build and execute the local-illumination tutorial.", __file__)
md, code = NB.md, NB.code


# ------------------------------------------------------------------------------------
md(r"""
# 01 · Local illumination: the classic models, three shading algorithms, and gradients

This tutorial walks through what `diffshade` computes at a single surface point
(the *local illumination model*), where the shading algorithms evaluate it (flat,
Gouraud, Phong), how a scene decides which terms get compiled into its renderer,
and how gradients with respect to material values flow through the shading stage.

Everything here uses the public API: `import diffshade as ds` and its submodules.
Renders are small (160 x 160) so the whole notebook runs in well under a minute on
a laptop CPU.
""")

code(r"""
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import diffshade as ds
from diffshade.shading.illumination import local_illumination, specular_lobe

%config InlineBackend.figure_formats = ["png"]
plt.rcParams.update({"figure.dpi": 80, "axes.grid": True, "grid.alpha": 0.3})
T_START = time.perf_counter()
SIZE = 160  # every render is SIZE x SIZE: one geometry-stage compilation per mesh size
print("diffshade", ds.__version__, "| jax", jax.__version__, "|", jax.devices()[0].platform)
""")

code(r"""
# Renders are linear radiance; for display, clip to [0, 1] and apply the sRGB transfer curve (8 bits).
srgb = ds.imageio.to_srgb8


def show(images, titles, *, rows=1, size=2.6, suptitle=None):
    cols = -(-len(images) // rows)
    fig, axes = plt.subplots(rows, cols, figsize=(size * cols, size * rows + (0.3 if suptitle else 0)), squeeze=False)
    for ax, img, title in zip(axes.flat, images, titles):
        ax.imshow(srgb(img), interpolation="nearest")
        ax.set_title(title, fontsize=9)
        ax.axis("off")
    for ax in list(axes.flat)[len(images):]:
        ax.axis("off")
    if suptitle:
        fig.suptitle(suptitle)
    fig.tight_layout()
    plt.show()


def camera(origin=(0.0, 0.0, 4.0), target=(0.0, 0.0, 0.0), fov=40.0):
    return ds.Camera.look_at(origin, target, (0.0, 1.0, 0.0), fov=fov, width=SIZE, height=SIZE)
""")

# ------------------------------------------------------------------------------------
md(r"""
## 1 · The model

The seed formula of the classic illumination model is kept literally:

$$
I \;=\; I_a\,k_a \;+\; \sum_{\text{lights}} f_{att}\, I_p \left[\,k_d \cos\theta \;+\; k_s \cos^n\alpha\,\right]
$$

- $I_a$ ambient intensity, $k_a$ ambient reflectance: a constant floor that stands in for all indirect light;
- $I_p$ the intensity of a light, $f_{att}$ its distance attenuation;
- $\cos\theta = \hat N\cdot\hat L$ (Lambert's cosine law; $k_d$ the diffuse reflectance);
- $\cos\alpha = \hat R\cdot\hat V$, with $\hat R = 2(\hat N\cdot\hat L)\hat N - \hat L$ the mirror direction of the light
  and $\hat V$ the direction to the eye; $n$ the Phong exponent (larger $n$: smaller, sharper highlight).

Both light terms vanish when the light is below the surface ($\hat N\cdot\hat L \le 0$), and $\cos^n\alpha$ is
clamped at zero. The specular term comes in three forms (`ds.Phong(..., form=...)`):

| form | specular bracket term | note |
|---|---|---|
| `"classic"` (default) | $k_s \cos^n\alpha$ | the seed formula, no cosine factor |
| `"modified"` | $k_s\,\frac{n+2}{2}\cos^n\alpha\,\cos\theta$ | physically plausible (energy-normalised) Phong, Mitsuba 0.6's `phong` |
| `"blinn"` | $k_s\,(\hat N\cdot\hat H)^n$, $\hat H = \frac{\hat L + \hat V}{\lVert\hat L + \hat V\rVert}$ | Blinn's half-vector form |

Pixel values are linear radiance in Mitsuba's units: a Mitsuba `point` light of intensity $I_m$ is $I_p = I_m/\pi$
(see DESIGN.md). A Lambertian material (`ds.lambertian(rho)`) is $k_a = k_d = \rho$, $k_s = 0$.

### Lights and attenuation

- `ds.DirectionalLight(direction, intensity)`: parallel light travelling along `direction`, no attenuation;
- `ds.PointLight(position, intensity, attenuation)`: $f_{att}(d) = \dfrac{1}{c + l\,d + q\,d^2}$
  (`ds.Attenuation(c, l, q)`; the default $c = l = 0, q = 1$ is the inverse-square law, which is what Mitsuba's point light does);
- `ds.SpotLight(...)`: a point light times a cone falloff of the angle $\gamma$ between the spot axis and the direction
  to the lit point, with two profiles:
  - `"warn"` (Warn 1983): $\cos^p\gamma$ inside `cutoff_angle`, 0 outside;
  - `"mitsuba"` (Mitsuba 3's `spot`): 1 inside `beam_width`, falling linearly *in angle* to 0 at `cutoff_angle`;
- `ds.AmbientLight(I_a)` and `ds.DepthCue(near, far, alpha_near, alpha_far, color)`:
  $I' = \alpha(d)\,I + (1-\alpha(d))\,I_{dc}$ with $\alpha$ linear in the eye distance $d$ between `near` and `far`.

The attenuation laws and both spot profiles, as functions (these are the same methods the renderer calls):
""")

code(r"""
d = jnp.linspace(0.05, 6.0, 300)
spot_angles = jnp.linspace(0.0, 45.0, 451)
cos_gamma = jnp.cos(jnp.deg2rad(spot_angles))
fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.4))
for c, l, q in [(0, 0, 1), (1, 0, 0), (1, 0.5, 0), (0.2, 0.5, 0.3), (1, 0.1, 0.05)]:
    ax0.plot(d, ds.Attenuation(c, l, q)(d), label=f"c={c}, l={l}, q={q}")
ax0.set(xlabel="distance d", ylabel=r"$f_{att}(d)$", ylim=(0, 2.0), title=r"$f_{att} = 1/(c + l\,d + q\,d^2)$")
ax0.legend(fontsize=8)
for p in (1, 10, 50):
    warn = ds.SpotLight(profile="warn", cutoff_angle=40.0, exponent=p)
    ax1.plot(spot_angles, warn.falloff(cos_gamma), label=f"warn, p={p}, cutoff 40°")
mitsuba = ds.SpotLight(profile="mitsuba", cutoff_angle=30.0, beam_width=20.0)
ax1.plot(spot_angles, mitsuba.falloff(cos_gamma), "k", lw=2, label="mitsuba, beam 20°, cutoff 30°")
mitsuba_default = ds.SpotLight(profile="mitsuba")  # Mitsuba's defaults: cutoff 20°, beam 15°
ax1.plot(spot_angles, mitsuba_default.falloff(cos_gamma), "k--", label="mitsuba defaults (15°, 20°)")
ax1.set(xlabel=r"off-axis angle $\gamma$ (degrees)", ylabel="falloff", title="spot light profiles")
ax1.legend(fontsize=8, loc="lower left")
fig.tight_layout()
plt.show()
""")

md(r"""
The same three kinds of local light on a diffuse floor (seen from above and in front), with the two spot
profiles side by side. The Warn spot's $\cos^p\gamma$ has no flat top; Mitsuba's has a plateau of full
intensity and a linear ramp, hence its sharper rim. The point light's pool shows the inverse-square law.
""")

code(r"""
floor_mesh = ds.geometry.rectangle(
    ds.geometry.translate((0.0, -1.0, 0.0)) @ ds.geometry.rotate((1.0, 0.0, 0.0), -90.0) @ ds.geometry.scale(3.0)
)
floor_camera = camera(origin=(0.0, 3.0, 4.5), target=(0.0, -1.0, 0.0), fov=45.0)
lamp = (0.0, 1.5, 0.0)
floor_lights = {
    "point light": ds.PointLight(position=lamp, intensity=4.0),
    "directional light": ds.DirectionalLight(direction=(1.0, -1.0, -0.3), intensity=0.7),
    'spot, "warn" (p = 20, cutoff 30°)': ds.SpotLight(
        position=lamp, direction=(0.0, -1.0, 0.0), intensity=6.0, profile="warn", exponent=20.0, cutoff_angle=30.0
    ),
    'spot, "mitsuba" (beam 20°, cutoff 30°)': ds.SpotLight(
        position=lamp, direction=(0.0, -1.0, 0.0), intensity=6.0, profile="mitsuba", beam_width=20.0, cutoff_angle=30.0
    ),
}
floor_images = []
for light in floor_lights.values():
    floor_scene = ds.Scene(floor_camera, [ds.Shape(floor_mesh, ds.lambertian(0.7), name="floor")], [light])
    floor_images.append(ds.render(floor_scene))
show(floor_images, list(floor_lights))
""")

md(r"""
**Depth cueing** fades objects with their distance from the eye (here towards black, $\alpha$ from 1 at
$d = 9$ to 0.1 at $d = 22$): five identical spheres receding into the distance.
""")

code(r"""
balls = [
    ds.Shape(ds.geometry.icosphere(center=(1.5 * k - 2.4, 0.0, -3.0 * k), level=2),
             ds.Phong(kd=(0.8, 0.5, 0.3), ks=0.3, n=30.0), name=f"ball{k}")
    for k in range(1, 6)
]
cue_camera = camera(origin=(0.0, 2.0, 6.0), target=(1.8, 0.0, -9.0), fov=38.0)
sun = [ds.DirectionalLight(direction=(-0.5, -1.0, -1.0), intensity=1.0)]
fog = ds.DepthCue(near=9.0, far=22.0, alpha_near=1.0, alpha_far=0.1)
no_cue = ds.Scene(cue_camera, balls, sun, ambient=ds.AmbientLight(0.1))
cue = ds.Scene(cue_camera, balls, sun, ambient=ds.AmbientLight(0.1), depth_cue=fog)
print("effects with the depth cue:", sorted(cue.effects))
show([ds.render(no_cue), ds.render(cue)], ["no depth cue", "DepthCue(near=9, far=22, alpha_far=0.1)"], size=3.2)
""")

# ------------------------------------------------------------------------------------
md(r"""
## 2 · Flat, Gouraud and Phong shading

The illumination model says *what* light leaves a point; the shading algorithm says *where* it is evaluated:

- **flat**: once per triangle, at its centroid with the face normal. Every triangle is one colour: the mesh
  shows its facets, and the eye exaggerates each step into **Mach bands** (lateral inhibition makes an
  edge between two constant intensities look like a light/dark stripe pair).
- **Gouraud**: at the vertices, with the averaged vertex normals; the colours are interpolated across each
  triangle. Smooth, but a highlight that falls *inside* a triangle is missed (or smeared into a star shape
  along edges), because it exists at none of the vertices. Mach bands remain visible at the triangle edges,
  where the intensity's derivative jumps.
- **Phong**: the vertex normals are interpolated and renormalised, and the model is evaluated at every pixel.
  Highlights appear where they should, even inside large triangles; the silhouette stays polygonal.

The built-in `sphere` scene (classic Phong, $n = 50$, one point light, ambient) on a coarse icosphere
(level 1, 80 triangles) and a fine one (level 5, 20480 triangles):
""")

code(r"""
SHADINGS = ("flat", "gouraud", "phong")
LEVELS = (1, 5)
renderers, images, timings = {}, {}, {}
for level in LEVELS:
    scene = ds.scenes.builtin("sphere", width=SIZE, height=SIZE, level=level)
    for shading in SHADINGS:
        r = ds.prepare(scene, shading=shading)  # geometry stage: rasterise once
        r(scene.params).block_until_ready()      # compile the shading stage
        t0 = time.perf_counter()
        for _ in range(10):
            image = r(scene.params).block_until_ready()
        timings[level, shading] = (time.perf_counter() - t0) / 10
        renderers[level, shading], images[level, shading] = r, image

show([images[k] for k in images], [f"level {l} ({20 * 4**l} faces), {s}" for l, s in images], rows=2, size=3.0)
""")

md(r"""
Numbers behind the picture: the peak of the specular image, the relative RMSE (on lit pixels) against the
fine-mesh Phong render, and the shading stage's time per call (after compilation):
""")

code(r"""
reference = images[5, "phong"]
mask = np.asarray(reference.sum(-1) > 0)
lines = [f"{'mesh':>8} {'shading':>8} {'peak specular':>14} {'rel. RMSE':>10} {'ms/call':>8}"]
for (level, shading), r in renderers.items():
    _, _, spec = r.components(scene.params)  # every level has the same materials and lights
    err = np.asarray(images[level, shading] - reference)[mask]
    rel = np.sqrt(np.mean(err**2) / np.mean(np.asarray(reference)[mask] ** 2))
    lines.append(f"level {level:>2} {shading:>8} {float(spec.max()):>14.2e} {rel:>10.4f} {1e3 * timings[level, shading]:>8.2f}")
print("\n".join(lines))
""")

md(r"""
On the coarse mesh Gouraud shading misses the highlight altogether: the point where the mirror direction
meets the eye falls inside a triangle, its normal about 18° from the nearest vertex normals. The mirror
direction turns twice as fast as the normal, so at the best vertex $\alpha \approx 41°$ and
$\cos^{50}\alpha \approx 5\cdot10^{-7}$: the interpolated specular peak is essentially zero (table above). Flat shading samples the highlight
at a single centroid, so it shows either as one bright facet or not at all. On the level-5 mesh the three
algorithms converge (Gouraud to a fraction of a percent of Phong, flat to a couple of percent); the
faceting of flat shading is still visible in the highlight, where the intensity changes fastest. The
time per call is the shading stage only: flat and Gouraud evaluate the model once per face or vertex,
Phong once per pixel (at 160 x 160 and a few milliseconds, these are dominated by fixed overheads).
""")

# ------------------------------------------------------------------------------------
md(r"""
## 3 · The intensity diagrams

The textbook way to look at the model: fix a surface point (normal $+z$), a directional light in the
$xz$-plane at incidence angle $\theta_i$ from the normal, and move the eye around a unit semicircle in
that plane (the *plane of incidence*). Plot each term's reflected intensity as the radius against the
viewing direction. `local_illumination` is written for one point; `jax.vmap` sweeps it over the eye angle.

The eye angle $\varphi$ is measured from the surface ($+x$ axis) so that $\varphi = 90°$ is the normal; the
light comes in from the $-x$ side (grey arrow) and its mirror direction is at $\varphi = 90° - \theta_i$ (dotted).
""")

code(r"""
EFFECTS = frozenset({"ambient", "diffuse", "specular"})
AMBIENT = ds.AmbientLight(1.0)
P, NORMAL = jnp.zeros(3), jnp.array([0.0, 0.0, 1.0])
phi = jnp.linspace(0.0, jnp.pi, 721)  # eye angle from the surface, in the plane of incidence


def light_at(incidence_deg):
    t = jnp.deg2rad(incidence_deg)
    # travels towards the surface from the -x side: the unit vector to the light is (-sin t, 0, cos t)
    return ds.DirectionalLight(direction=(jnp.sin(t), 0.0, -jnp.cos(t)), intensity=1.0)


@eqx.filter_jit  # one compilation per material form; the incidence angle is traced
def diagram(material, incidence_deg):
    light = light_at(incidence_deg)

    def at(angle):
        eye = jnp.stack([jnp.cos(angle), 0.0, jnp.sin(angle)])
        a, d, s = local_illumination(P, NORMAL, eye, material, (light,), AMBIENT, None, EFFECTS)
        return a[0], d[0], s[0]  # grey material: one channel is enough

    return jax.vmap(at)(phi)


material = ds.Phong(ka=0.15, kd=0.45, ks=0.6, n=10.0)
INCIDENCES = (60.0, 25.0, 0.0)
fig, axes = plt.subplots(3, 4, figsize=(12, 6.6), subplot_kw={"projection": "polar"})
diagrams = {inc: diagram(material, jnp.asarray(inc)) for inc in INCIDENCES}
for row, inc in zip(axes, INCIDENCES):
    amb, dif, spe = diagrams[inc]
    curves = {"ambient": amb, "diffuse": dif, "specular": spe, "total": amb + dif + spe}
    rmax = float(max(c.max() for c in curves.values())) * 1.1
    for ax, (name, radius) in zip(row, curves.items()):
        ax.plot(phi, radius, lw=2, color={"ambient": "C2", "diffuse": "C0", "specular": "C3", "total": "k"}[name])
        ax.fill_between(phi, 0, radius, alpha=0.15, color="grey")
        incoming = np.deg2rad(90.0 + inc)
        ax.annotate("", xy=(0, 0), xytext=(incoming, 0.95 * rmax), arrowprops=dict(arrowstyle="->", color="0.5", lw=1.5))
        ax.plot([np.deg2rad(90.0 - inc)] * 2, [0, rmax], ":", color="0.3")
        ax.set_thetalim(0, np.pi)
        ax.set_rlim(0, rmax)
        ax.set_rticks(np.round(np.linspace(0, rmax, 4)[1:], 2))
        ax.tick_params(labelsize=7)
        ax.set_title(f"{name}, incidence {inc:.0f}°", fontsize=10, pad=-4)
fig.suptitle(r"reflected intensity vs viewing direction: $k_a=0.15$, $k_d=0.45$, $k_s=0.6$, $n=10$, $I_a=I_p=1$")
fig.tight_layout()
plt.show()
""")

md(r"""
What the diagrams show:

- **ambient** is a semicircle of radius $I_a k_a$: the same from every direction and independent of the light;
- **diffuse** is also a semicircle (Lambert: the same from every viewing direction) but its radius is
  $I_p k_d \cos\theta_i$, so it shrinks as the light moves towards grazing ($0.45 \cos 60° = 0.225$);
- **specular** is a lobe about the mirror direction with peak $I_p k_s$ whatever the incidence (the classic form
  has no $\cos\theta$ factor), cut off by the surface at low $\varphi$ when the incidence is steep;
- **total** is their sum: a bulge on a half-disc.

A quick check of those values against the closed forms:
""")

code(r"""
for inc, (amb, dif, spe) in diagrams.items():
    k_mirror = int(np.argmin(np.abs(np.asarray(phi) - np.deg2rad(90.0 - inc))))
    print(f"incidence {inc:4.0f}°: ambient {float(amb.mean()):.4f} (expect {0.15:.4f}), "
          f"diffuse {float(dif.mean()):.4f} (expect {0.45 * np.cos(np.deg2rad(inc)):.4f}), "
          f"specular at mirror {float(spe[k_mirror]):.4f} (expect 0.6), at the normal {float(spe[360]):.4f} "
          f"(expect {0.6 * np.cos(np.deg2rad(inc)) ** 10:.4f})")
""")

md(r"""
The three specular forms at 25° incidence, each normalised to its own peak to compare shapes. In this
diagram the modified form is the classic lobe times the constant $\frac{n+2}{2}\cos\theta_i$ (the light is
fixed), so the two normalised curves coincide; Blinn's $(\hat N\cdot\hat H)^n$ is much wider for the same $n$
(the half vector turns by half the angle the mirror direction does, so near the peak it is like
$\cos^{n/4}\alpha$) and is not symmetric about the mirror direction. `specular_lobe` is
the function `local_illumination` calls for the bracket term:
""")

code(r"""
fig, ax = plt.subplots(figsize=(6, 3.8), subplot_kw={"projection": "polar"})
inc = 25.0
l_hat = -light_at(inc).direction
for form, style in [("classic", "C3-"), ("modified", "C1--"), ("blinn", "C4-.")]:
    def lobe(angle, form=form):
        v_hat = jnp.stack([jnp.cos(angle), 0.0, jnp.sin(angle)])
        return specular_lobe(form, NORMAL, l_hat, v_hat, jnp.dot(NORMAL, l_hat), 10.0)

    values = jax.vmap(lobe)(phi)
    ax.plot(phi, values / values.max(), style, lw=2, label=f"{form} (peak {float(values.max()):.2f})")
ax.plot([np.deg2rad(90.0 - inc)] * 2, [0, 1.05], ":", color="0.3")
ax.set_thetalim(0, np.pi)
ax.set_rlim(0, 1.05)
ax.set_rticks([0.5, 1.0])
ax.set_title("specular lobes, n = 10, incidence 25°, each / its peak", fontsize=10)
ax.legend(fontsize=8, loc="upper center", bbox_to_anchor=(0.5, 0.05), ncol=3)
fig.tight_layout()
plt.show()
""")

# ------------------------------------------------------------------------------------
md(r"""
## 4 · Effects: the renderer compiles only what the scene needs

Each scene knows which terms it calls for (`scene.effects`), from its structure and from values that are
exactly zero. The built-in scenes:
""")

code(r"""
for name in ds.scenes.NAMES:
    print(f"{name:>13}: {sorted(ds.scenes.builtin(name, width=8, height=8).effects)}")
""")

md(r"""
`prepare` compiles one shading function per effect set. Counting primitives in the traced shading stage
(`renderer.jaxpr(params)`) shows the difference: the diffuse scene under a directional light has no `pow`
(the $\cos^n\alpha$ of the specular term), one `div` fewer (the attenuation's $1/(c + l d + q d^2)$; the
others are vector normalisations), fewer equations overall, and is faster for it. A term that is zero now but is going to be fitted stays compiled in (`fitted=`):
""")

code(r"""
from collections import Counter


def primitive_counts(closed_jaxpr):
    counts = Counter()

    def walk(jaxpr):
        for eqn in jaxpr.eqns:
            counts[eqn.primitive.name] += 1
            for value in eqn.params.values():
                for sub in value if isinstance(value, (tuple, list)) else (value,):
                    if hasattr(sub, "eqns"):
                        walk(sub)
                    elif hasattr(sub, "jaxpr") and hasattr(sub.jaxpr, "eqns"):
                        walk(sub.jaxpr)

    walk(closed_jaxpr.jaxpr)
    return counts


def time_call(r, params, repeats=20):
    r(params).block_until_ready()
    t0 = time.perf_counter()
    for _ in range(repeats):
        r(params).block_until_ready()
    return (time.perf_counter() - t0) / repeats


cases = {
    "diffuse": ds.scenes.builtin("diffuse", width=SIZE, height=SIZE),
    "sphere (Phong + point light)": ds.scenes.builtin("sphere", width=SIZE, height=SIZE),
}
diffuse_scene = cases["diffuse"]
lines = [f"{'scene':>30} {'pow':>4} {'div':>4} {'equations':>9} {'ms/call':>8}  effects"]
for label, scene, kw in [
    ("diffuse", diffuse_scene, {}),
    ("diffuse, fitted=('ks',)", diffuse_scene, {"fitted": ("ks",)}),
    ("sphere (Phong + point light)", cases["sphere (Phong + point light)"], {}),
]:
    r = ds.prepare(scene, **kw)
    counts = primitive_counts(r.jaxpr(scene.params))
    lines.append(f"{label:>30} {counts['pow']:>4} {counts['div']:>4} {sum(counts.values()):>9} "
                 f"{1e3 * time_call(r, scene.params):>8.2f}  {sorted(r.effects)}")
print("\n".join(lines))
""")

# ------------------------------------------------------------------------------------
md(r"""
## 5 · Gradients through the shading stage

A material fit keeps geometry and camera fixed. `ds.prepare(scene)` runs the geometry stage once and
returns a `Renderer`, a pure function of the shading parameters (`scene.params`, a pytree of materials and
lights). We swap a material value in with `eqx.tree_at` and differentiate an image loss with `jax.grad`.

Target: the sphere scene with a green diffuse reflectance. Start: the scene's own (reddish) $k_d$
(its $k_a$ is a separate field and stays reddish, which is why the shadow side of the target is red).
The image is linear in $k_d$, so the squared-error loss is a quadratic and one Newton step
(with the $3\times3$ Hessian from `jax.hessian`) lands on the answer.
""")

code(r"""
scene = ds.scenes.builtin("sphere", width=SIZE, height=SIZE)
renderer = ds.prepare(scene)  # geometry once
params = scene.params
kd_true = jnp.array([0.2, 0.6, 0.3])
target = renderer(eqx.tree_at(lambda p: p.materials[0].kd, params, kd_true))


def loss(kd):
    image = renderer(eqx.tree_at(lambda p: p.materials[0].kd, params, kd))
    return jnp.mean((image - target) ** 2)


kd0 = params.materials[0].kd
g = jax.grad(loss)(kd0)
h = 1e-2  # the loss is quadratic in kd: central differences are exact up to rounding
fd = jnp.array([(loss(kd0 + h * e) - loss(kd0 - h * e)) / (2 * h) for e in jnp.eye(3)])
print("kd0          ", np.round(np.asarray(kd0), 4), " loss", float(loss(kd0)))
print("jax.grad     ", np.asarray(g))
print("central diff.", np.asarray(fd))

kd1 = kd0 - jnp.linalg.solve(jax.hessian(loss)(kd0), g)
print("after one Newton step: kd =", np.round(np.asarray(kd1), 5), " loss", float(loss(kd1)), " (true", np.asarray(kd_true), ")")
show([renderer(params), target, renderer(eqx.tree_at(lambda p: p.materials[0].kd, params, kd1))],
     ["start (scene's kd)", "target", "after one Newton step"])
""")

md(r"""
The gradient flows through everything in `params`: light intensities, attenuation coefficients, the
exponent $n$, spot angles. The fitting module builds on exactly this (`prepare` once, then the renderer and
its Jacobian in a loop).
""")

md(r"""
## 6 · Ask for 1 %, get 1 %

Supersampling and the area lights' samples are accuracy knobs; `render(scene, rtol=...)`
turns them round: it asks for a relative error (RMSE over covered pixels, against the
converged image) and chooses the cheapest settings whose estimated error meets it, from
pilot renders (`docs/accuracy.md`). Here it is checked against a converged render
(supersample 16) of the three-light scene.
""")

code(r"""
from diffshade.render._accuracy import relative_rmse

scene_r = ds.scenes.builtin("three_lights", width=64, height=64)
converged = np.asarray(ds.render(scene_r, supersample=16))
print(f"{'rtol':>6} {'supersample':>11} {'estimate':>9} {'true error':>10} {'renders':>7} {'seconds':>7}")
for rtol in (0.05, 0.01):
    image_r, info = ds.render(scene_r, rtol=rtol, return_info=True)
    print(f"{rtol:>6.0%} {info.supersample:>11} {info.error_estimate:>9.2%} {relative_rmse(image_r, converged):>10.2%} "
          f"{info.renders:>7} {info.seconds:>7.1f}")
""")

md(r"""
### The default render: edges refined

Without `rtol` or `supersample`, `ds.render(scene)` shades one sample per pixel and then
the pixels where that image has an edge again at 4 x 4 (silhouettes, shadow edges, the
spot's cone, the highlight; `docs/accuracy.md`). Below: the pixels it refines, and the
error of each choice against the same converged render.
""")

code(r"""
from diffshade.render import EDGE_SUPERSAMPLE, edge_pixels

one_r = np.asarray(ds.render(scene_r, supersample=1))
refined = np.zeros(one_r.shape[:2], bool).reshape(-1)
refined[edge_pixels(one_r)] = True
refined = refined.reshape(one_r.shape[:2])
rows_r = {}
for name, kw in {"one sample": {"supersample": 1}, "default": {}, "4 x 4 everywhere": {"supersample": EDGE_SUPERSAMPLE}}.items():
    ds.render(scene_r, **kw)  # compiled once; the second call is timed
    t0 = time.perf_counter()
    rows_r[name] = np.asarray(ds.render(scene_r, **kw))
    print(f"{name:>17}: {relative_rmse(rows_r[name], converged):.2%} in {time.perf_counter() - t0:.2f} s")
print(f"{refined.mean():.0%} of the pixels refined")
show([one_r, np.where(refined[..., None], [1.0, 0.2, 0.1], one_r), rows_r["default"]],
     ["one sample per pixel", "the pixels refined (red)", "the default render"], size=3.0)
""")

code(r"""
print(f"notebook executed in {time.perf_counter() - T_START:.1f} s")
""")


if __name__ == "__main__":
    NB.main()
