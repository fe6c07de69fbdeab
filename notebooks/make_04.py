"""Build and execute ``04_radiosity.ipynb`` (radiosity: closed forms, the Cornell box against Mitsuba, gradients, a fit).

    .venv/bin/python notebooks/make_04.py            # build, execute, save with outputs
    .venv/bin/python notebooks/make_04.py --no-run   # build only (no outputs)

The harness is ``_nbbuild.py``; the API the notebook teaches is
``diffshade.radiosity`` (patches, form factors by hemicube and by contour, the
five solvers, ``prepare``) and ``diffshade.fit(..., method="radiosity")``.
Neighbours: make_02.py (Mitsuba cross-validation of the local models), make_03.py (fitting),
benchmarks/radiosity.py (the full accuracy-vs-time sweep this notebook samples).
"""

from __future__ import annotations

from _nbbuild import Notebook

NB = Notebook("04_radiosity.ipynb", "Build and execute the radiosity tutorial.", __file__)
md, code = NB.md, NB.code

# ------------------------------------------------------------------------------------
md(r"""
# 04 · Radiosity: diffuse interreflection as a differentiable linear solve

Between diffuse surfaces light bounces until it is absorbed. Split the surfaces
into patches $i$ (area $A_i$, reflectance $\rho_i$, emission $W_i = \pi L_{e,i}$);
the radiosity $B_i$ (power leaving per unit area) then satisfies

$$B_i = W_i + \rho_i \sum_j F_{ij} B_j, \qquad\text{i.e.}\qquad (I - \operatorname{diag}(\rho)\,F)\,B = W,$$

per colour channel, with the *form factor* $F_{ij}$ the fraction of the light
leaving $i$ that arrives at $j$:

$$F_{ij} = \frac{1}{A_i}\int_{A_i}\int_{A_j} \frac{\cos\theta_i \cos\theta_j}{\pi r^2}\, V(x, y)\; dA_j\, dA_i .$$

A pixel that sees patch $i$ shows the radiance $L = B_i / \pi$. `diffshade.radiosity`
builds the patches and $F$ once (the geometry stage: nothing there depends on
$\rho$ or $W$) and solves the system in the shading stage, which is
differentiable by implicit differentiation, so reflectances can be fitted to images.

1. the furnace: a closed room where the answer is known, for every solver;
2. form factors against Howell's closed forms;
3. Mitsuba's Cornell box by radiosity (final gather, flat and Gouraud display) next to Mitsuba's
   path tracer, and why the form factors are hemicubes by default;
4. convergence with the patch count, and what each stage costs;
5. the five solvers on one $F$;
6. gradients of the image with respect to a wall's reflectance;
7. fitting the Cornell box's wall reflectances to the path-traced image.

The full accuracy-vs-time sweep (up to 5000 patches, every knob) is
`benchmarks/radiosity.py`; its tables are in `docs/benchmarks.md`.
""")

code(r"""
import dataclasses
import math
import time
import warnings

import jax

# float64: the furnace at rho -> 1 and the finite differences below need it.
# A notebook's choice: the library never changes JAX's configuration itself.
jax.config.update("jax_enable_x64", True)

import equinox as eqx
import jax.numpy as jnp
import matplotlib.pyplot as plt
import mitsuba as mi
import numpy as np

import diffshade as ds
import diffshade.radiosity as rad
from diffshade.scene.mesh import Mesh, box

%config InlineBackend.figure_formats = ["png"]
plt.rcParams.update({"figure.dpi": 80})
mi.set_variant("llvm_ad_rgb")
T_START = time.perf_counter()
SOLVERS = ("direct", "jacobi", "gauss_seidel", "progressive", "cg")
print("diffshade", ds.__version__, "| jax", jax.__version__, "| mitsuba", mi.__version__)
""")

code(r"""
# Renders are linear radiance; for display, clip to [0, 1] and apply the sRGB transfer curve (8 bits).
srgb = ds.imageio.to_srgb8


def timed(fn, *args, **kwargs):
    # (result, seconds) of one call, waiting for JAX's asynchronous dispatch
    t0 = time.perf_counter()
    out = jax.block_until_ready(fn(*args, **kwargs))
    return out, time.perf_counter() - t0


def caught_warnings(fn, *args, **kwargs):
    # fn's result and the messages of the warnings it emitted (printed where they are the point)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = jax.block_until_ready(fn(*args, **kwargs))
    return out, [str(w.message) for w in caught]
""")

# ------------------------------------------------------------------------------------
md(r"""
## 1 · The furnace: a closed room with a known answer

Inside a closed room every row of $F$ sums to 1 (all light leaving a patch lands
somewhere). With the same reflectance $\rho$ and emission $W$ everywhere, every
patch then has the same radiosity, and the energy balance $B = W + \rho B$ gives

$$B = \frac{W}{1 - \rho},$$

which grows without bound as $\rho \to 1$: the system becomes singular, and the
iterative solvers, which contract by about $\rho$ a sweep, slow down. The room is
a cube seen from the inside (the triangles' winding flipped so their normals
point inwards), cut into patches; the form factors need no visibility here (a
convex room hides nothing). The three colour channels carry three reflectances
at once: $\rho$ = 0.5, 0.9 and 0.99.

The computed rows sum to 1 only up to the quadrature's accuracy $\delta$; a row
sum of $1 + \delta$ changes the answer by about $\rho\,\delta / (1 - \rho)$
relative, which the cell prints as the bound the solvers' errors should stay
under (besides their own tolerance, $10^{-6}$ in float64).
""")

code(r"""
inner = box()
room = rad.make_patches([Mesh(inner.vertices, inner.faces[:, [0, 2, 1]])], size=0.5)
F_room, info = rad.form_factor_matrix(room, visibility=False)
row_sums = F_room.sum(axis=1)
delta = float(np.max(np.abs(row_sums - 1.0)))
print(f"{room.count} patches; {info.seconds_unoccluded:.2f} s; rows sum to 1 within {delta:.1e}")

rho_room = np.array([0.5, 0.9, 0.99])
rho = np.tile(rho_room, (room.count, 1))
W = np.ones_like(rho)
exact = 1.0 / (1.0 - rho_room)
bound = rho_room * delta / (1.0 - rho_room) + 1e-6  # closure error + solver tolerance
budgets = {"progressive": 3000 * room.count}  # shots: a round of N shots gains a factor ~rho, 0.99^1400 ~ 1e-6
print(f"exact B = {np.round(exact, 4)}; allowed relative error {np.array2string(bound, precision=1)}")
print(f"{'solver':<13} {'iterations':>10} {'max rel. error per channel (rho = 0.5, 0.9, 0.99)':>52} {'converged':>10}")
for method in SOLVERS:
    (B, sinfo), msgs = caught_warnings(rad.solve, F_room, rho, W, areas=room.areas, method=method,
                                       max_iterations=budgets.get(method))
    err = np.max(np.abs(np.asarray(B) / exact - 1.0), axis=0)
    print(f"{method:<13} {int(sinfo.iterations):>10} {np.array2string(err, precision=2):>52} "
          f"{bool(sinfo.converged)!s:>10}  within bound: {bool(np.all(err <= bound))}")
    for m in msgs:
        print("   warning:", m)
""")

md(r"""
Jacobi needs about $\log(10^{-6}) / \log(\rho)$ sweeps for the slowest channel,
Gauss-Seidel fewer, CG far fewer (its rate depends on $\sqrt{\text{condition
number}}$ rather than on the condition number); progressive refinement counts single
shots, about $N$ of them per round. A solver that runs out of iterations says so:
here Jacobi at $\rho = 0.999$ with a budget of 1000 sweeps, which it would need
about $\log(10^{-6}) / \log(0.999)$ for. The call returns its last iterate
*and* warns; `on_unconverged="raise"` makes that an error.
""")

code(r"""
rho_hot = np.full((room.count, 1), 0.999)
(B, sinfo), msgs = caught_warnings(rad.solve, F_room, rho_hot, np.ones_like(rho_hot), method="jacobi", max_iterations=1000)
print(f"jacobi, rho = 0.999: {int(sinfo.iterations)} sweeps, converged {bool(sinfo.converged)}, "
      f"residual {float(sinfo.residual):.2e}; sweeps needed ~ {math.log(1e-6) / math.log(0.999):.0f}")
for m in msgs:
    print("warning:", m)
(B, sinfo) = rad.solve(F_room, rho_hot, np.ones_like(rho_hot), method="direct")
print(f"direct, rho = 0.999: B / (W / (1 - rho)) - 1 = {float(np.max(np.abs(np.asarray(B) * (1 - 0.999) - 1))):.2e} "
      f"(closure bound {0.999 * delta / 0.001:.1e})")
""")

# ------------------------------------------------------------------------------------
md(r"""
## 2 · Form factors against Howell's closed forms

`ds.radiosity.form_factor(a, b)` is the unoccluded form factor between two convex
polygons: Lambert's contour formula for the inner integral (exact), adaptive
quadrature for the outer one, refined where the integrand is singular (patches
that touch). Howell's catalogue has closed forms to check it against:

- **C-11**, identical parallel rectangles $a \times b$ directly opposite at distance $c$ (no singularity);
- **C-14**, two rectangles at a right angle sharing an edge of length $l$ (the
  integrand is singular along the shared edge: the hard case for quadrature).

The goal is $10^{-4}$ absolute; `form_factor`'s own tolerance is $10^{-5}$.
""")

code(r"""
def howell_c11(a, b, c):
    # Howell C-11: identical, parallel, directly opposed rectangles a x b at distance c
    X, Y = a / c, b / c
    return 2 / (math.pi * X * Y) * (
        math.log(math.sqrt((1 + X * X) * (1 + Y * Y) / (1 + X * X + Y * Y)))
        + X * math.sqrt(1 + Y * Y) * math.atan(X / math.sqrt(1 + Y * Y))
        + Y * math.sqrt(1 + X * X) * math.atan(Y / math.sqrt(1 + X * X))
        - X * math.atan(X) - Y * math.atan(Y))


def howell_c14(w, h, l):
    # Howell C-14: from rectangle w x l to rectangle h x l, perpendicular, sharing the edge of length l
    H, Wr = h / l, w / l
    hw2 = H * H + Wr * Wr
    log_arg = ((1 + Wr * Wr) * (1 + H * H) / (1 + Wr * Wr + H * H)
               * (Wr * Wr * (1 + Wr * Wr + H * H) / ((1 + Wr * Wr) * hw2)) ** (Wr * Wr)
               * (H * H * (1 + H * H + Wr * Wr) / ((1 + H * H) * hw2)) ** (H * H))
    s = math.sqrt(hw2)
    return (Wr * math.atan(1 / Wr) + H * math.atan(1 / H) - s * math.atan(1 / s) + 0.25 * math.log(log_arg)) / (math.pi * Wr)


def opposed(a, b, c):
    # the lower rectangle faces +z, the upper one (at z = c) faces -z: each counter-clockwise seen from its front
    lower = np.array([[0, 0, 0], [a, 0, 0], [a, b, 0], [0, b, 0]], float)
    upper = np.array([[0, 0, c], [0, b, c], [a, b, c], [a, 0, c]], float)
    return lower, upper


def perpendicular(w, h, l):
    # floor w x l (normal +z) and wall h x l (normal +x) sharing the edge x = 0, z = 0 along y
    floor = np.array([[0, 0, 0], [w, 0, 0], [w, l, 0], [0, l, 0]], float)
    wall = np.array([[0, 0, 0], [0, l, 0], [0, l, h], [0, 0, h]], float)
    return floor, wall


rows = []
for a, b, c in ((1, 1, 0.1), (1, 1, 1), (1, 1, 5), (2, 1, 0.5), (3, 0.5, 2)):
    (got, sec) = timed(rad.form_factor, *opposed(a, b, c))
    rows.append((f"C-11 {a} x {b} at c = {c}", got, howell_c11(a, b, c), sec))
for w, h, l in ((1, 1, 1), (0.2, 1, 1), (1, 3, 0.5), (2, 0.1, 1)):
    (got, sec) = timed(rad.form_factor, *perpendicular(w, h, l))
    rows.append((f"C-14 w = {w}, h = {h}, l = {l}", got, howell_c14(w, h, l), sec))
print(f"{'configuration':<26} {'form_factor':>12} {'Howell':>10} {'|error|':>9} {'seconds':>8}")
for name, got, ref, sec in rows:
    print(f"{name:<26} {got:>12.6f} {ref:>10.6f} {abs(got - ref):>9.1e} {sec:>8.3f}")
print(f"largest |error| {max(abs(g - r) for _, g, r, _ in rows):.1e} (goal: 1e-4)")
""")

# ------------------------------------------------------------------------------------
md(r"""
## 3 · The Cornell box: radiosity against Mitsuba's path tracer

`mitsuba.cornell_box()` is all diffuse: five walls, two boxes, one area light under
the ceiling. Loaded by `ds.load`, each shape keeps its Mitsuba id and its
reflectance as `kd`; the light becomes an `AreaLight` attached to the `light`
rectangle, whose patches emit $W = \pi L_e$. Mitsuba's `path` integrator with
unlimited depth (`max_depth = -1`) solves the same light transport by Monte Carlo,
so it is an independent reference; two renders with different seeds give its
noise. Films are 64 x 64 with a box filter.

`rad.prepare(scene)` makes the patches (`rad.DEFAULT_COUNT` of them by default;
`count=` or `size=` change that), their form factors, the pixel-to-patch map and
the final gather's per-pixel factors; calling the renderer with `scene.params`
solves and displays. The form factors are **hemicubes** by default
(`form_factors="hemicube"`, i.e. `rad.Hemicube(32)`): at each patch's centroid, one
hemicube of $R = 32$ pixels across a full face, $3R^2$ rays (the top face $R^2$,
four half faces $R^2/2$ each), every pixel crediting its delta form factor to the
patch it sees; visibility is built in. The alternative, `form_factors="contour"`
(`rad.Contour(samples=4)`), integrates section 2's contour formula over each pair
and multiplies it by the fraction of a few shadow segments between the two patches
that get through; a cell below compares the two.

The default display is the final gather; the renderer can also show the patches
themselves: `interpolate=True` (Gouraud-style) interpolates vertex radiosities
across patches, `interpolate=False` (flat) shows one value per patch. Per-wall
errors are the relative errors of the mean radiance over each wall's *interior*
pixels (`ds.metrics.scene_interior_mask`: away from edges, where a box-filtered
Mitsuba pixel mixes two surfaces).
""")

code(r"""
def cornell(size=64):
    d = mi.cornell_box()
    d["sensor"]["film"]["width"] = d["sensor"]["film"]["height"] = size
    d["sensor"]["film"]["rfilter"] = {"type": "box"}
    d["integrator"] = {"type": "path", "max_depth": -1}
    return d


SPP = 512
d = cornell()
scene = ds.load(d)
names = [s.name for s in scene.shapes]
mi_scene = mi.load_dict(d)
(ref1, t_ref) = timed(lambda: np.asarray(mi.render(mi_scene, spp=SPP, seed=0), dtype=np.float64)[..., :3])
ref2 = np.asarray(mi.render(mi_scene, spp=SPP, seed=1), dtype=np.float64)[..., :3]
reference = 0.5 * (ref1 + ref2)

mask = ds.metrics.scene_interior_mask(scene)
material = np.asarray(ds.prepare(scene).gbuffer.material_id)
WALLS = ("floor", "ceiling", "back", "green-wall", "red-wall")
SHAPES = WALLS + ("small-box", "large-box")
select = {n: mask & (material == names.index(n)) for n in SHAPES}
noise = {n: np.abs(ref1[s].mean(0) - ref2[s].mean(0)) / (ref1[s].mean(0) + ref2[s].mean(0)) for n, s in select.items()}
print(f"Mitsuba path tracer: {SPP} spp in {t_ref:.1f} s (first render, kernel compilation included); "
      f"{int(mask.sum())} interior pixels")
print("shapes:", names)
print(f"noise of the two renders' mean, per wall: <= {max(noise[w].max() for w in WALLS):.2%}; "
      f"boxes <= {max(noise[b].max() for b in SHAPES[5:]):.2%}")


def shape_errors(image):
    # relative error of the mean radiance of each shape's interior pixels, per channel
    image = np.asarray(image)
    return {n: image[s].mean(0) / reference[s].mean(0) - 1.0 for n, s in select.items()}


def wall_max(image):
    return max(float(np.max(np.abs(e))) for n, e in shape_errors(image).items() if n in WALLS)
""")


code(r"""
(renderer, tm), t_prep = timed(rad.prepare_with_timings, scene)  # radiosity's defaults: hemicube, final gather
(image_gather, t_first) = timed(renderer, scene.params)  # the default display: the per-pixel final gather
(image_gather, t_warm) = timed(renderer, scene.params)
B = renderer.radiosities(scene.params)[0]
image_gouraud = np.asarray(renderer.display(B))  # the patches themselves, interpolated
image_flat = np.asarray(dataclasses.replace(renderer, interpolate=False).display(B))
R = rad.Hemicube().resolution  # the default hemicube's resolution
print(f"{renderer.count} patches (rad.DEFAULT_COUNT = {rad.DEFAULT_COUNT} asked); hemicubes of {R} pixels across: "
      f"{3 * R * R} rays a patch, {3 * R * R * renderer.count:,} in all")
print(f"prepare {t_prep:.1f} s (patches {tm.patches:.2f}, hemicube set-up and accumulation {tm.form_factors:.2f}, "
      f"its rays {tm.visibility:.2f}, G-buffer and gather {tm.gbuffer:.2f}); "
      f"solve + gather {t_warm:.2f} s ({t_first:.1f} s the first time, compiling)")


def fmt(e):
    return " ".join(f"{100 * x:+6.2f}%" for x in e)


errs_g, errs_f, errs_x = shape_errors(image_gouraud), shape_errors(image_flat), shape_errors(image_gather)
print(f"\n{'shape':<11} {'flat (R, G, B)':>24} {'gouraud (R, G, B)':>24} {'gather (R, G, B)':>24} {'ref. noise':>10}")
for n in SHAPES:
    print(f"{n:<11} {fmt(errs_f[n]):>24} {fmt(errs_g[n]):>24} {fmt(errs_x[n]):>24} {100 * noise[n].max():>9.2f}%")
print(f"\nlargest wall error: flat {wall_max(image_flat):.2%}, gouraud {wall_max(image_gouraud):.2%}, "
      f"gather {wall_max(np.asarray(image_gather)):.2%}")
""")

code(r"""
rel = np.full(mask.shape, np.nan)
rel[mask] = (np.asarray(image_gather)[mask] - reference[mask]).sum(-1) / reference[mask].sum(-1)
fig, axes = plt.subplots(1, 5, figsize=(16, 3.4))
for ax, img, title in zip(axes, (reference, image_flat, image_gouraud, np.asarray(image_gather)),
                          ("Mitsuba path tracer", f"radiosity, flat ({renderer.count} patches)", "radiosity, gouraud",
                           "radiosity, final gather")):
    ax.imshow(srgb(img), interpolation="nearest")
    ax.set_title(title, fontsize=9)
im = axes[4].imshow(rel, cmap="RdBu_r", vmin=-0.15, vmax=0.15, interpolation="nearest")
axes[4].set_title("gather / Mitsuba - 1 (interior pixels)", fontsize=9)
fig.colorbar(im, ax=axes[4], shrink=0.85)
for ax in axes:
    ax.set_xticks([]), ax.set_yticks([])
fig.tight_layout()
plt.show()
print(f"per-pixel relative difference on interior pixels: median {np.nanmedian(rel):+.2%}, "
      f"5th-95th percentile {np.nanpercentile(rel, 5):+.2%} ... {np.nanpercentile(rel, 95):+.2%}")
""")

md(r"""
The final gather (the default) computes each pixel's light from the lights directly
and gathers the patches' reflected light at the pixel's own point, with its own form
factors and visibility: shadows, corners and contact lines are per pixel, and its
errors are a fraction of the displays' (the table above). What it keeps is the
patches' error in light reflected twice or more.

Flat display shows the patches; Gouraud display hides them, but it averages each
vertex over all the patches around it, including floor patches hidden under the
boxes (dark) next to visible ones, so it darkens the floor near the contact lines:
compare the floor's two columns above (Gouraud is the darker of the two on every
wall there). The next section shows the patch displays' error shrinking with the
patch count. (The black pixels along the room's corner edges are pixel rays of
the geometry stage slipping through the seams between the wall rectangles, in
the raster as well; they lie outside the interior mask and do not enter any
error here.)

### Why hemicubes: the same patches with contour form factors

The cell below prepares the same box with `form_factors="contour"` at the same
patch count and compares the two final-gather images with Mitsuba's, wall by
wall; then the same for the box without its two boxes (`small-box` and
`large-box` removed from Mitsuba's scene), against a path-traced reference of
that scene.
""")

code(r"""
(renderer_contour, tm_c), t_prep_c = timed(rad.prepare_with_timings, scene, form_factors="contour")
image_contour = np.asarray(renderer_contour(scene.params))
errs_c = shape_errors(image_contour)
print(f"contour: {renderer_contour.count} patches, prepare {t_prep_c:.1f} s (unoccluded factors {tm_c.form_factors:.2f}, "
      f"visibility {tm_c.visibility:.2f}, G-buffer and gather {tm_c.gbuffer:.2f}); hemicube: {t_prep:.1f} s")

# the same box without its two boxes: Mitsuba's reference and both form factors again
d_empty = {k: v for k, v in d.items() if k not in ("small-box", "large-box")}
empty_scene, mi_empty = ds.load(d_empty), mi.load_dict(d_empty)
refs_e = [np.asarray(mi.render(mi_empty, spp=SPP, seed=seed), dtype=np.float64)[..., :3] for seed in (0, 1)]
reference_e = 0.5 * (refs_e[0] + refs_e[1])
mask_e, names_e = ds.metrics.scene_interior_mask(empty_scene), [s.name for s in empty_scene.shapes]
material_e = np.asarray(ds.prepare(empty_scene).gbuffer.material_id)
select_e = {w: mask_e & (material_e == names_e.index(w)) for w in WALLS}
noise_e = {w: np.abs(refs_e[0][s].mean(0) - refs_e[1][s].mean(0)) / (refs_e[0][s].mean(0) + refs_e[1][s].mean(0))
           for w, s in select_e.items()}
errs_e = {}
for ff in ("hemicube", "contour"):
    image = np.asarray(rad.prepare(empty_scene, form_factors=ff)(empty_scene.params))
    errs_e[ff] = {w: image[s].mean(0) / reference_e[s].mean(0) - 1.0 for w, s in select_e.items()}

print(f"\nfinal gather / Mitsuba - 1, per shape, {renderer.count} patches")
print(f"{'':<11} {'the Cornell box':^50} {'the empty box':^50}")
print(f"{'shape':<11} {'hemicube (R, G, B)':>24} {'contour (R, G, B)':>24} {'hemicube (R, G, B)':>24} "
      f"{'contour (R, G, B)':>24} {'its noise':>10}")
for n in SHAPES:
    empty_cols = (f"{fmt(errs_e['hemicube'][n]):>24} {fmt(errs_e['contour'][n]):>24} {100 * noise_e[n].max():>9.2f}%"
                  if n in WALLS else "")
    print(f"{n:<11} {fmt(errs_x[n]):>24} {fmt(errs_c[n]):>24} {empty_cols}")


def largest(errs):
    return max(float(np.max(np.abs(errs[w]))) for w in WALLS)


print(f"largest wall error, Cornell box: hemicube {largest(errs_x):.2%}, contour {largest(errs_c):.2%} "
      f"(mean over walls and channels: hemicube {np.mean([errs_x[w] for w in WALLS]):+.2%}, "
      f"contour {np.mean([errs_c[w] for w in WALLS]):+.2%})")
print(f"largest wall error, empty box:   hemicube {largest(errs_e['hemicube']):.2%}, contour "
      f"{largest(errs_e['contour']):.2%} (the reference's noise up to {max(noise_e[w].max() for w in WALLS):.2%})")
""")

md(r"""
With the same patches, contour form factors make every wall of the Cornell box
darker than the path tracer (the last lines' means), where the hemicube's errors
are of either sign. In the empty box, with nothing but the light to hide
anything, contour's errors shrink to the hemicube's size (the table's last
columns and its last line). So the darkening comes from occlusion, and from how
`Contour` treats it. It multiplies a pair's *unoccluded* factor (exact, as
section 2 checked) by the *mean* visibility of a few segments between the two
patches. For a partly hidden pair (a floor patch and a wall patch with a box
partly between them) the near parts of the two patches have both the larger
kernel $\cos\theta_i \cos\theta_j / \pi r^2$ and the lesser chance of being
blocked, so kernel and visibility are correlated and the product of their
averages underestimates $F_{ij}$, the average of their product. So a pair that
one of its segments found blocked is measured again, with samples weighted by
that kernel (`Contour.visibility_tol`; without it the walls here are twice as
far off: docs/radiosity.md). But a partly hidden pair whose few segments all
pass keeps its unoccluded factor, and a patch partly covered by a box, or partly
hidden behind the light that hangs just under the ceiling, is treated as
uniformly lit and as seeing uniformly. Every bounce loses
a little light, and the losses compound over the bounces. The hemicube is a
collocation at each patch's centroid: it sees a partly hidden pair as it is from
there, with no such bias. Its price is reciprocity: its rows are not reciprocal
($A_i F_{ij} \ne A_j F_{ji}$), which matters for one solver (section 5).

## 4 · Convergence with the patch count, and what it costs

The patch count is radiosity's main accuracy knob; the study shows the patches
alone (Gouraud and flat display, no gather), with the default hemicubes. The
hemicube casts $3R^2$ rays from each patch whatever $N$ is: $O(N)$ rays (each a
little dearer as the patches it can hit multiply), against $O(N^2)$ entries of
$F$ to accumulate and store ($O(N^2)$ quadratures and shadow segments for
`Contour`, every pair); the direct solve is $O(N^3)$. LU's time can grow more
slowly than its $\tfrac{2}{3} N^3$ flops per channel at these sizes, because the
BLAS runs larger matrices closer to its peak speed (`benchmarks/radiosity.py`
tabulates the GFLOP/s up to 5000 patches), and at these small counts fixed costs
per call and per block of rays weigh in too. The cell prints the measured growth
rates.
""")

code(r"""
study = []
renderers = {rad.DEFAULT_COUNT: (renderer, tm, t_prep)}  # section 3's renderer (its gather is dropped below)
for count in (300, 2000):
    assert count not in renderers
    (r, tm_r), t = timed(rad.prepare_with_timings, scene, count=count, gather=False)  # the patches alone
    renderers[count] = (r, tm_r, t)
for count in sorted(renderers):
    r, tm_r, t = renderers[count]
    r = dataclasses.replace(r, gather=None, direct=None)  # the Gouraud display of the patches
    image = np.asarray(r(scene.params))
    B, t_solve = timed(lambda: r.radiosities(scene.params)[0])  # warm (compiled by the call above)
    study.append(dict(count=r.count, walls=wall_max(image), flat=wall_max(dataclasses.replace(r, interpolate=False)(scene.params)),
                      boxes=max(float(np.max(np.abs(shape_errors(image)[b]))) for b in SHAPES[5:]),
                      accumulate=tm_r.form_factors, rays=tm_r.visibility, solve=t_solve,
                      entries=int(np.count_nonzero(np.asarray(r.F)))))
print(f"{'patches':>8} {'walls max':>10} {'(flat)':>8} {'boxes max':>10} {'rays':>11} {'F entries > 0':>14} "
      f"{'rays s':>7} {'accumulate s':>13} {'LU solve s':>11}")
for s in study:
    print(f"{s['count']:>8} {s['walls']:>10.2%} {s['flat']:>8.2%} {s['boxes']:>10.2%} {3 * R * R * s['count']:>11,} "
          f"{s['entries']:>14,} {s['rays']:>7.2f} {s['accumulate']:>13.2f} {s['solve']:>11.3f}")

fig, (ax0, ax1) = plt.subplots(1, 2, figsize=(10, 3.4))
n = [s["count"] for s in study]
ax0.loglog(n, [s["walls"] for s in study], "o-", label="walls (gouraud)")
ax0.loglog(n, [s["flat"] for s in study], "o--", label="walls (flat)")
ax0.loglog(n, [s["boxes"] for s in study], "s-", label="boxes (gouraud)")
ax0.axhline(0.02, color="red", lw=0.8, ls="-.", label="2%")
ax0.set_xlabel("patches"), ax0.set_ylabel("max |mean radiance rel. error|"), ax0.legend(fontsize=8)
ax1.loglog(n, [s["rays"] + s["accumulate"] for s in study], "o-", label="form factors (hemicube)")
ax1.loglog(n, [s["solve"] for s in study], "s-", label="direct solve (warm)")
ax1.set_xlabel("patches"), ax1.set_ylabel("seconds"), ax1.legend(fontsize=8)
for ax in (ax0, ax1):
    ax.grid(alpha=0.3, which="both")
fig.tight_layout()
plt.show()


def growth(key):
    # log-log slope between the two largest counts
    values = [s[key] if isinstance(key, str) else key(s) for s in study]
    return math.log(values[2] / values[1]) / math.log(n[2] / n[1])


print(f"from {n[1]} to {n[2]} patches: nonzero entries of F grow as N^{growth('entries'):.2f}, the hemicubes' "
      f"ray time as N^{growth('rays'):.2f}, their accumulation as N^{growth('accumulate'):.2f}, "
      f"the LU solve as N^{growth('solve'):.2f}")
""")

# ------------------------------------------------------------------------------------
md(r"""
## 5 · Five solvers on one $F$

`rad.solve(F, rho, W, areas=..., method=...)` solves the same system five ways:

- `direct`: LU (lineax), $O(N^3)$, exact to rounding;
- `jacobi`: $B \leftarrow W + \rho F B$, one matrix-vector product a sweep;
- `gauss_seidel`: the same, using each updated $B_j$ at once (fewer sweeps, each dearer);
- `progressive`: progressive refinement, shooting from the patch with the most unshot power, $O(N)$ a shot;
- `cg`: conjugate gradients on the symmetrised system $\operatorname{diag}(A/\rho) - \operatorname{diag}(A) F$
  (symmetric by reciprocity $A_i F_{ij} = A_j F_{ji}$).

CG is the one that needs reciprocity. `Contour` has it by construction (it computes
each pair once and sets $F_{ji} = A_i F_{ij} / A_j$); the hemicube does not (each
row comes from its own patch's hemicube), so CG refuses the default renderer's
$F$, as the first lines below show, and the five solvers run on the contour $F$ of
section 3 (the same patches). Each reports its iterations, its residual and
whether it converged (for progressive refinement the stopping criterion is the
unshot power fraction). The times below are the second call (the first compiles).
""")

code(r"""
for what, call in (
    ("rad.solve(hemicube F, method='cg')",
     lambda: rad.solve(renderer.F, renderer.reflectance(scene.params), renderer.emission(scene.params),
                       areas=renderer.areas, method="cg")),
    ("rad.prepare(scene, solver='cg')", lambda: rad.prepare(scene, solver="cg")),
):
    try:
        call()
        print(f"{what}: no error")
    except ValueError as err:
        print(f"{what}: ValueError: {err}")

rc = renderer_contour
rho_c, W_c = rc.reflectance(scene.params), rc.emission(scene.params)
B_lu = np.asarray(rad.solve(rc.F, rho_c, W_c, method="direct")[0])
print(f"\ncontour F, {rc.count} patches, tol 1e-6")
print(f"{'solver':<13} {'iterations':>10} {'criterion':>10} {'residual':>10} {'converged':>10} {'|B - B_LU|/max B':>17} "
      f"{'first s':>8} {'warm s':>8}")
for method in SOLVERS:
    solve = lambda: rad.solve(rc.F, rho_c, W_c, areas=rc.areas, method=method)  # noqa: E731
    _, t_first = timed(solve)
    (B, sinfo), t_warm = timed(solve)
    diff = float(np.max(np.abs(np.asarray(B) - B_lu)) / np.max(np.abs(B_lu)))
    print(f"{method:<13} {int(sinfo.iterations):>10} {float(sinfo.criterion):>10.1e} {float(sinfo.residual):>10.1e} "
          f"{bool(sinfo.converged)!s:>10} {diff:>17.1e} {t_first:>8.2f} {t_warm:>8.3f}")
""")

md(r"""
In the Cornell box $\rho \sum_j F_{ij}$ is well below 1 (the box is open at the
front and the walls absorb), so every iterative solver needs only a few dozen
sweeps whatever $N$ is, at $O(N^2)$ each, against LU's $O(N^3)$;
`benchmarks/radiosity.py` measures how the gap grows with $N$. Their answers
differ from LU's by about their tolerance, far below the discretisation error of
section 4, so for rendering any of them will do; LU stays the reference (and the
default), and the only choice for rooms near $\rho = 1$ where iterations crawl.
LU, Jacobi and Gauss-Seidel take the hemicube's $F$ as it is (as the error
message above says).

## 6 · Gradients with respect to a wall's reflectance

The renderer is differentiable in `scene.params`. The gradient of $B = (I -
\operatorname{diag}(\rho) F)^{-1} W$ comes from implicit differentiation, one more
(transposed) solve, never from unrolling iterations. The test quantity: the total
radiance of the back wall's interior pixels in the final-gather image, as a
function of the red wall's reflectance (RGB): the back wall sees the red wall, so
its colour bleeds. It runs on both renderers of section 3: the default one
(hemicube) with LU, and the contour one with LU and with CG. Each renderer's
reference is a float64 central difference of its own LU version (step $10^{-5}$:
the truncation error is $\sim h^2 f'''$, about $10^{-10}$ of the value, and LU is
exact to rounding); the two renderers' derivatives themselves differ by a few
per cent, as their $F$ do. CG's `jax.grad` is the gradient of the exact solution, evaluated at
CG's answer, so it should agree to about the solver's tolerance ($10^{-6}$). A
finite difference of CG's own output is less trustworthy: its iteration count
jumps with the input, which puts an error of order tol / h (0.1 here) into a
difference quotient whenever the count changes between the two evaluations.
""")

code(r"""
k_red = names.index("red-wall")
back = jnp.asarray(select["back"])


def back_wall(kd_red, r):
    params = eqx.tree_at(lambda p: p.materials[k_red].kd, scene.params, kd_red)
    return jnp.sum(jnp.where(back[..., None], r(params), 0.0))


kd0 = jnp.asarray(scene.params.materials[k_red].kd)
h = 1e-5
for label, r, solvers in (("hemicube", renderer, (rad.Direct(),)), ("contour", renderer_contour, (rad.Direct(), rad.CG()))):
    lu = dataclasses.replace(r, solver=rad.Direct())
    fd = np.array([(back_wall(kd0.at[c].add(h), lu) - back_wall(kd0.at[c].add(-h), lu)) / (2 * h) for c in range(3)])
    print(f"{label + ':':<10} central difference (LU)  {np.array2string(fd, precision=6)}")
    for solver in solvers:
        g, t_grad = timed(jax.grad(back_wall), kd0, dataclasses.replace(r, solver=solver))
        rel = np.max(np.abs(np.asarray(g) - fd)) / np.max(np.abs(fd))
        print(f"{'':<10} jax.grad, {solver.name:<14} {np.array2string(np.asarray(g), precision=6)}  "
              f"max rel. difference {rel:.1e} ({t_grad:.1f} s incl. compilation)")
""")

md(r"""
The red channel's derivative is the largest: raising the red wall's red
reflectance sends more red light to the back wall. The other two are smaller in
proportion to the light those channels carry. LU's gradient agrees with the
finite difference to the difference's own error, CG's to about its tolerance.

## 7 · Fitting the wall reflectances to the path-traced image

`ds.fit(..., method="radiosity")` fits reflectances through the radiosity
renderer: the geometry stage (patches, form factors, the gather's factors) runs
once, and each Gauss-Newton step solves the system and its exact Jacobian (by
implicit differentiation: more solves with the same matrix). Target: the Mitsuba
path-traced image above; unknowns: the RGB reflectances of the five walls (15
values), starting from grey; the boxes and the light keep their values. The solve
inside the fit is the default LU (CG would need contour form factors, section 5).

A fit can only be as right as its forward model: the fitted reflectances absorb
the renderer's error against Mitsuba (sections 3 and 4). A wall that radiosity
renders too dark tends to come out too bright, but the walls light each other, so
the errors are shared out among them rather than simply mirrored. So the fit is run
twice: at radiosity's defaults (`rad.DEFAULT_COUNT` patches, hemicubes, the final
gather: no `method_options` at all), and at 2000 patches with the flat display of
the patches alone. The largest error should follow the forward model's wall errors;
`fits/fit_cornell_walls.py` runs the same fit at the defaults.
""")

code(r"""
truth = {f"{w}.kd": np.asarray(scene.shapes[names.index(w)].material.kd) for w in WALLS}
start = scene
for w in WALLS:
    start = eqx.tree_at(lambda s: s.shapes[names.index(w)].material.kd, start, jnp.full(3, 0.5))


def fit_walls(count, shading):
    # (FitResult or None, warnings); a failure is printed, not hidden. count None: radiosity's default
    t0 = time.perf_counter()
    try:
        # Gauss-Newton, stopping at 1e-4 of a value (far below the standard errors): the
        # reflectances enter the image almost linearly, so undamped steps converge in a few
        return caught_warnings(ds.fit, start, reference, list(truth), method="radiosity", shading=shading,
                               method_options={} if count is None else {"count": count}, mask=mask,
                               solver="gauss_newton", rtol=1e-4, atol=1e-6)
    except Exception as err:
        print(f"ds.fit(method='radiosity', count={count}, shading={shading!r}) failed after "
              f"{time.perf_counter() - t0:.1f} s: {type(err).__name__}: {str(err).splitlines()[0][:300]}")
        return None, []


def largest_error(result):
    return max(float(np.max(np.abs(np.asarray(result.params[k]) / v - 1.0))) for k, v in truth.items())


CONFIGS = ((None, "gather"), (2000, "flat"))
label = {c: f"{c[0] or rad.DEFAULT_COUNT} patches{' (the default)' if c[0] is None else ''}, {c[1]}" for c in CONFIGS}
fits = {}
for config in CONFIGS:
    result, msgs = fit_walls(*config)
    for m in msgs:
        print(f"{label[config]}: warning: {m}")
    if result is not None:
        fits[config] = result
        print(f"{label[config]}: converged {result.converged} after {result.iterations} steps in "
              f"{result.seconds['total']:.1f} s (geometry {result.seconds['geometry']:.1f} s, compile "
              f"{result.seconds['compile']:.1f} s); largest relative error {largest_error(result):.2%}")

for config, result in fits.items():
    print(f"\n{label[config]}:\n{'value':<16} {'fitted':>26} {'truth':>26} {'rel. error':>24}")
    for name, value in truth.items():
        got = np.asarray(result.params[name])
        err = got / value - 1.0
        print(f"{name:<16} {np.array2string(got, precision=4):>26} {np.array2string(value, precision=4):>26} "
              f"{' '.join(f'{100 * e:+.2f}%' for e in err):>24}")
""")

md(r"""
The fit converges in a handful of Gauss-Newton steps in both configurations;
what limits its accuracy is the forward model (the patch count, the form factors
and the display, sections 3 and 4), not the optimisation. At radiosity's
defaults (hemicubes, the final gather) every fitted reflectance is well within a
2% goal; the patches' flat display misses it even at twice the patch count, its
fitted values absorbing the flat display's errors (the ceiling, too dark in
section 3's flat display, comes out too bright; the floor, too bright there, too
dark).
For recovering reflectances, use the defaults: the geometry stage is paid once.
""")

code(r"""
print(f"notebook ran in {time.perf_counter() - T_START:.0f} s")
""")


if __name__ == "__main__":
    NB.main()
