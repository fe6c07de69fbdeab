#!/usr/bin/env python
"""Draw ``docs/architecture.png``: diffshade's packages as stages, and the way imports point.

The picture summarises docs/architecture.md (the reference): scene data feeds the
geometry stage (``visibility/``, one ray-query interface, two back-ends), whose
constant arrays feed the differentiable shading stage (``shading/``); the
rendering methods compose the two, and ``fit/``, ``mitsuba/`` and ``cli/`` sit
on top. Dashed boxes are the methods still to come.

Usage:
    python scripts/architecture_figure.py [--out docs/architecture.png]

Neighbours: docs/architecture.md (the text this summarises).
"""

from __future__ import annotations

import argparse
import os

from matplotlib.figure import Figure
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch

# (name, x, y, width, height, lines under the name, style): axes units, y up
_W = 1.1  # one method's box
BOXES = [
    ("scene/", 0.5, 8.3, 7.0, 1.1, ["Camera, Mesh, lights (illuminate, shadow_targets), materials, Scene, ShadingParams, effects"], "data"),
    ("visibility/", 0.5, 6.2, 7.0, 1.5,
     ["the geometry stage: once per scene and camera, not differentiated",
      "AbstractRayBackend: primary(camera), closest_hit(...), occluded(...)",
      "JaxBackend (z-buffer, brute-force kernel) | MitsubaBackend (BVH); one rule picks"], "geometry"),
    ("shading/", 0.5, 4.1, 7.0, 1.5,
     ["the shading stage: jit-compiled per effect set, differentiable",
      "illumination.py: the local model at one point",
      "algorithms.py: flat, Gouraud, Phong (vmapped once; V from the G-buffer)"], "shading"),
    ("render/", 0.5, 2.3, _W, 1.2, ["raster", "Renderer"], "method"),
    ("radiosity/", 0.5 + 1.18, 2.3, _W, 1.2, ["patches,", "solvers"], "method"),
    ("raytrace/", 0.5 + 2 * 1.18, 2.3, _W, 1.2, ["to come"], "future"),
    ("textures/", 0.5 + 3 * 1.18, 2.3, _W, 1.2, ["to come"], "future"),
    ("volumes/", 0.5 + 4 * 1.18, 2.3, _W, 1.2, ["to come"], "future"),
    ("animation/", 0.5 + 5 * 1.18, 2.3, 1.1, 1.2, ["to come"], "future"),
    ("fit/", 0.5, 0.5, 2.25, 1.2, ["names, maps, problem, start,", "loop, uncertainty, result"], "top"),
    ("mitsuba/", 2.875, 0.5, 2.25, 1.2, ["load, to_mitsuba, reference,", "compare, plugins"], "top"),
    ("cli/", 5.25, 0.5, 2.25, 1.2, ["diffshade render, fit,", "compare, demo, scenes"], "top"),
    ("io/", 8.1, 0.5, 2.7, 3.0, ["images (ds.imageio)", "metrics (ds.metrics)", "results (JSON)", "", "used by fit, mitsuba, cli"], "edge"),
    ("root modules", 8.1, 4.1, 2.7, 5.3, ["_numerics: safe maths", "_lambert: Lambert contour", "_validate: input checks", "_xla: XLA CPU workarounds", "color: YUV, YIQ, HSV", "", "imported by any package,", "import none of them"], "edge"),
]

# Arrows between the rows of the flow: (from y, to y, label). Each stage builds on the one above.
ARROWS = [
    (8.3, 7.7, "meshes, camera, light positions"),
    (6.2, 5.6, "G-buffer, shadow visibility: constant arrays"),
    (4.1, 3.5, "(H, W, 3) linear radiance"),
    (2.3, 1.7, "Renderer(params): what a fit calls in its loop"),
]


COLOURS = {
    "data": "#e8eef7",
    "geometry": "#d6e9d5",
    "shading": "#fbe3c8",
    "method": "#f2d7e3",
    "future": "#ffffff",
    "top": "#e4e0f2",
    "edge": "#eeeeee",
}

def _box(ax, name, x, y, w, h, lines, style) -> None:
    dashed = style == "future"
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.05", facecolor=COLOURS[style],
                                edgecolor="0.3", linestyle="--" if dashed else "-", linewidth=1.0))
    ax.text(x + w / 2, y + h - 0.25, name, ha="center", va="top", fontsize=10, weight="bold", family="monospace")
    for k, line in enumerate(lines):
        ax.text(x + w / 2, y + h - 0.62 - 0.33 * k, line, ha="center", va="top", fontsize=7.5)


def draw(path: str) -> None:
    """The figure, written as a PNG at ``path``."""
    fig = Figure(figsize=(11.0, 8.0), dpi=110)
    ax = fig.add_axes((0.0, 0.0, 1.0, 0.94))
    ax.set_xlim(0.2, 11.1)
    ax.set_ylim(0.3, 9.6)
    ax.axis("off")
    for b in BOXES:
        _box(ax, *b)
    for y0, y1, label in ARROWS:
        ax.add_patch(FancyArrowPatch((4.0, y0 - 0.05), (4.0, y1 + 0.05), arrowstyle="-|>", mutation_scale=12,
                                     color="0.25", linewidth=1.0))
        ax.text(4.15, (y0 + y1) / 2, label, fontsize=7.5, style="italic", color="0.3", va="center")
    fig.suptitle("diffshade: scene -> geometry stage -> shading stage -> methods -> fit, mitsuba, cli "
                 "(each row builds on the row above)", fontsize=11)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    fig.savefig(path)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(prog="python scripts/architecture_figure.py", description=__doc__.splitlines()[0])
    p.add_argument("--out", default=os.path.join("docs", "architecture.png"), help="PNG to write (default: %(default)s)")
    args = p.parse_args(argv)
    draw(args.out)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
