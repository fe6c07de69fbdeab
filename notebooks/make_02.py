"""Build and execute ``02_mitsuba_cross_validation.ipynb`` (diffshade against Mitsuba 3, side by side).

    .venv/bin/python notebooks/make_02.py            # build, execute, save with outputs
    .venv/bin/python notebooks/make_02.py --no-run   # build only (no outputs)

The harness is ``_nbbuild.py``.
"""

from __future__ import annotations

from _nbbuild import Notebook

NB = Notebook("02_mitsuba_cross_validation.ipynb", "Build and execute the Mitsuba cross-validation gallery.", __file__)
md, code = NB.md, NB.code

# ------------------------------------------------------------------------------------
md(r"""
# 02 · Cross-validation against Mitsuba 3: a gallery

diffshade's numbers are only worth something if they agree with an independent
renderer on the same scene. This notebook loads Mitsuba scenes into diffshade
(`ds.load`), renders each one with both renderers, and shows them side by side
with their difference, for every kind of light diffshade models, the Phong
forms, hard shadows and an area light's soft shadows.

How the comparison is made (the same rules as `tests/test_mitsuba.py` and
`diffshade compare`):

- **Units.** diffshade's pixels are Mitsuba's radiance. A Mitsuba `point` light of
  intensity $I_m$ is the seed formula's $I_p = I_m/\pi$, a `directional` of
  irradiance $E$ is $I_p = E/\pi$, a `constant` emitter of radiance $L$ is the
  ambient $I_a = L$, an `area` light keeps its radiance $L_e$ (DESIGN.md).
- **Reference.** `ds.mitsuba.reference(scene, spp)` renders with `llvm_ad_rgb`, the
  `direct` integrator and a box filter, **one emitter per pass** (light transport
  is linear in the emitters; Mitsuba picks one emitter per sample, so a joint
  render would be noisy where the lighting is deterministic), and the ambient
  term $k_a I_a$ as a pass of its own.
- **Measures** on *interior* pixels (silhouettes excluded: Mitsuba averages a
  pixel's area, diffshade samples its centre): relative RMSE and median relative
  difference, against the mean of two independent Mitsuba renders, whose
  difference estimates Mitsuba's own Monte Carlo noise.
""")

code(r"""
import tempfile
import time
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import diffshade as ds
import diffshade.mitsuba as dsm
from diffshade.io.metrics import image_errors, interior_mask

%config InlineBackend.figure_formats = ["png"]
plt.rcParams.update({"figure.dpi": 80})
T_START = time.perf_counter()
SIZE, SPP = 96, 256
print("diffshade", ds.__version__)
""")

code(r"""
# Renders are linear radiance; for display, clip to [0, 1] and apply the sRGB transfer curve (8 bits).
srgb = ds.imageio.to_srgb8


def gallery(rows, title):
    # rows: (label, Comparison). Columns: diffshade | Mitsuba | signed difference (same colour scale per row)
    fig, axes = plt.subplots(len(rows), 3, figsize=(7.8, 2.5 * len(rows)), squeeze=False)
    for (label, c), ax in zip(rows, axes):
        diff = (c.image - c.reference).mean(axis=-1)
        lim = max(float(np.abs(c.reference).max()) * 0.05, 1e-12)  # +-5 % of the image's peak
        ax[0].imshow(srgb(c.image), interpolation="nearest")
        ax[1].imshow(srgb(c.reference), interpolation="nearest")
        im = ax[2].imshow(diff, cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest")
        ax[0].set_ylabel(label, fontsize=9)
        e = c.errors
        ax[2].set_title(f"rel RMSE {e.rel_rmse:.2%} | median {e.median_rel:.2%}\nMitsuba noise {e.noise_rel_rmse:.2%}", fontsize=8)
        fig.colorbar(im, ax=ax[2], shrink=0.8)
        for a in ax:
            a.set_xticks([]), a.set_yticks([])
    axes[0, 0].set_title("diffshade", fontsize=9)
    axes[0, 1].set_title("Mitsuba (2 renders)", fontsize=9)
    fig.suptitle(title + "   (difference scale: +-5 % of the peak)", fontsize=10)
    fig.tight_layout()
    plt.show()


def table(rows):
    print(dsm.error_table(rows))
""")

# ------------------------------------------------------------------------------------
md(r"""
## 1 · A Mitsuba XML file, loaded

Users already have scenes in Mitsuba's format. `ds.load` reads them with
Mitsuba's own parser (so `to_world` chains, `obj`/`ply` files and references by
id behave exactly as in Mitsuba) and converts what it finds; anything diffshade
does not model is an error that names it. diffshade's `phong` BSDF is a Mitsuba
plugin, registered by `import diffshade.mitsuba`.
""")

code(r'''
XML = """
<scene version="3.0.0">
    <bsdf type="phong" id="red_plastic">
        <rgb name="diffuse_reflectance" value="0.6, 0.15, 0.1"/>
        <rgb name="specular_reflectance" value="0.35"/>
        <float name="exponent" value="40"/>
    </bsdf>
    <shape type="sphere" id="ball">
        <ref id="red_plastic"/>
    </shape>
    <emitter type="point" id="key">
        <point name="position" x="3" y="4" z="5"/>
        <rgb name="intensity" value="120"/>
    </emitter>
    <emitter type="constant" id="sky">
        <rgb name="radiance" value="0.04"/>
    </emitter>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0, 0, 4" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm">
            <integer name="width" value="%d"/><integer name="height" value="%d"/>
            <rfilter type="box"/>
        </film>
    </sensor>
</scene>
""" % (SIZE, SIZE)

folder = Path(tempfile.mkdtemp())
(folder / "ball.xml").write_text(XML)
scene = ds.load(folder / "ball.xml")
print(scene.shapes[0].name, scene.shapes[0].material)
print(scene.lights[0])
print("ambient:", scene.ambient, "| effects:", sorted(scene.effects))
''')

code(r"""
c = dsm.compare(scene, spp=SPP)
gallery([("ball.xml", c)], "A Mitsuba file: diffshade.load + render vs Mitsuba")
table([("ball.xml", c)])
print(f"diffshade {c.diffshade_seconds:.2f} s (incl. compilation), Mitsuba {c.mitsuba_seconds:.2f} s")
""")

md(r"""
From the shell, the same comparison is one command, which writes the figure and
both images: `diffshade compare ball.xml`.

## 2 · Every light

One classic-Phong sphere under each kind of light. For the `constant` emitter
the reference renders the ambient term $k_a I_a$ as its own pass (with
`diffuse(k_a)` BSDFs), since no BSDF expresses it.
""")

code(r"""
def sphere_scene(light, material=None, ambient=None):
    material = material or ds.Phong(kd=(0.5, 0.3, 0.2), ks=0.4, n=30.0)
    cam = ds.Camera.look_at((0.0, 0.0, 4.0), (0.0, 0.0, 0.0), fov=40.0, width=SIZE, height=SIZE)
    shapes = [ds.Shape(ds.geometry.icosphere(level=ds.scenes.DEFAULT_SPHERE_LEVEL), material, name="ball")]
    return ds.Scene(cam, shapes, [light] if light is not None else [], ambient=ambient)


square = ds.geometry.look_at_matrix((2.5, 3.0, 3.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0)) @ ds.geometry.scale(0.5)
lights = {
    "ambient": (None, ds.AmbientLight(0.6)),
    "directional": (ds.DirectionalLight((-1.0, -1.0, -1.0), intensity=2.0 / np.pi), None),
    "point": (ds.PointLight((3.0, 4.0, 5.0), intensity=30.0), None),
    "attenuated point": (ds.PointLight((2.0, 3.0, 3.0), intensity=10.0, attenuation=ds.Attenuation(0.5, 0.3, 0.1)), None),
    "spot": (ds.SpotLight((2.0, 3.0, 4.0), direction=(-1.7, -2.7, -4.0), intensity=50.0, cutoff_angle=12.0, beam_width=6.0), None),
    "area": (ds.AreaLight.from_to_world(square, intensity=40.0, samples=64), None),
}
# an area light is sampled by Mitsuba (MIS), so its noise is ~5x a delta light's: 4x the samples
rows = [
    (name, dsm.compare(sphere_scene(light, ambient=amb), spp=4 * SPP if name == "area" else SPP))
    for name, (light, amb) in lights.items()
]
gallery(rows, "Classic Phong under each light")
table(rows)
""")

md(r"""
The differences are Mitsuba's noise (a speckle that changes with the seed) plus,
at the silhouette, the pixel-coverage difference that the interior mask leaves
out of the numbers. Nothing systematic is left: no ring where the highlight is,
no gradient across the sphere.

## 3 · The Phong forms

`classic` (the seed formula, $k_s\cos^n\alpha$ with no cosine), `modified`
(Mitsuba 0.6's normalised $k_s\frac{n+2}{2\pi}\cos^n\alpha$ BRDF) and `blinn`
($(\hat N\cdot\hat H)^n$), all implemented as diffshade's own Mitsuba `phong`
plugin with exact evaluation and importance sampling of its lobe.
""")

code(r"""
point = ds.PointLight((3.0, 4.0, 5.0), intensity=30.0)
rows = [
    (form, dsm.compare(sphere_scene(point, ds.Phong(kd=(0.5, 0.3, 0.2), ks=0.4, n=n, form=form)), spp=SPP))
    for form, n in (("classic", 30.0), ("modified", 30.0), ("blinn", 60.0))
]
gallery(rows, "Phong forms under a point light")
table(rows)
""")

# ------------------------------------------------------------------------------------
md(r"""
## 4 · Shadows: hard and soft

A scene with more than one shape can shadow itself, so `scene.effects` gains
`"shadows"`: the geometry stage casts a shadow ray per pixel and light (per
light *sample* for an area light) once, and the shading stage multiplies each
light's contribution by that visibility, so it stays differentiable in every
material value. Hard shadow edges are a pixel-coverage effect too (Mitsuba
averages the pixel), so diffshade is supersampled 4 x 4 here.
""")

code(r"""
def floor_scene(light):
    cam = ds.Camera.look_at((0.0, 2.0, 5.0), (0.0, -0.5, 0.0), fov=50.0, width=SIZE, height=SIZE)
    floor = ds.geometry.rectangle(ds.geometry.translate((0, -1, 0)) @ ds.geometry.rotate((1, 0, 0), -90) @ ds.geometry.scale(4.0))
    shapes = [
        ds.Shape(ds.geometry.icosphere(level=ds.scenes.DEFAULT_SPHERE_LEVEL), ds.Phong(kd=(0.5, 0.3, 0.2), ks=0.4, n=30.0), name="ball"),
        ds.Shape(floor, ds.lambertian(0.6), name="floor"),
    ]
    return ds.Scene(cam, shapes, [light])


lamp = ds.geometry.look_at_matrix((1.0, 3.0, 1.0), (0.0, -1.0, 0.0), (0.0, 1.0, 0.0)) @ ds.geometry.scale(0.6)
cases = {
    "point light": (ds.PointLight((3.0, 4.0, 5.0), intensity=30.0), 4),
    "directional": (ds.DirectionalLight((-1.0, -1.0, -1.0), intensity=2.0 / np.pi), 4),
    "area light (64 samples)": (ds.AreaLight.from_to_world(lamp, intensity=12.0, samples=64), 2),
}
rows = []
for name, (light, s) in cases.items():
    scene = floor_scene(light)
    rows.append((name, dsm.compare(scene, spp=4 * SPP if "area" in name else SPP, supersample=s)))
print("effects:", sorted(scene.effects))
gallery(rows, "Shadows")
table(rows)
""")

md(r"""
## 5 · What the comparison costs

diffshade's time is the geometry stage plus the first shading call (which
includes the JIT compilation); a fit then pays only the warm shading call, in
milliseconds. Mitsuba's is two reference renders of every pass. The full
accuracy-vs-time curves (Mitsuba spp from 1 to 4096 against diffshade's
deterministic error, and the area light's samples knob) are in
`docs/benchmarks.md`.
""")

code(r"""
print(f"{'case':<26} {'diffshade [s]':>14} {'Mitsuba [s]':>12}")
for name, c in rows:
    print(f"{name:<26} {c.diffshade_seconds:>14.2f} {c.mitsuba_seconds:>12.2f}")
print(f"notebook ran in {time.perf_counter() - T_START:.0f} s")
""")


if __name__ == "__main__":
    NB.main()
