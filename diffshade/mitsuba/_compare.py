"""diffshade against Mitsuba on the same scene: the numbers and the picture of ``diffshade compare``.

``compare(scene, spp)`` renders the scene with diffshade and twice with Mitsuba
(``reference``, two independent seeds: their mean is the reference, their
difference the Monte Carlo noise estimate) and measures the difference on
interior pixels (io/metrics.py). ``comparison_figure`` draws diffshade, Mitsuba
and their difference side by side.

Neighbours: _export.py (``reference``), io/metrics.py (the measures), cli/ (``diffshade compare``).
"""

from __future__ import annotations

import time
from typing import NamedTuple

import numpy as np

from .._validate import positive_int
from ..io import ImageErrors, image_errors, interior_mask, scene_interior_mask, to_srgb8, write_figure
from ..render import prepare
from ._export import reference

__all__ = ["Comparison", "compare", "comparison_figure", "error_table"]


class Comparison(NamedTuple):
    """The outcome of ``compare``: both images, the interior mask, the errors and the timings."""

    image: np.ndarray  # (H, W, 3) diffshade
    reference: np.ndarray  # (H, W, 3) Mitsuba: mean of two independent renders
    mask: np.ndarray  # (H, W) interior pixels
    errors: ImageErrors
    spp: int
    diffshade_seconds: float  # geometry stage + first shading call (incl. compilation)
    mitsuba_seconds: float  # both Mitsuba renders


def compare(scene, *, spp: int = 256, shading: str = "phong", supersample: int = 1, variant: str = "llvm_ad_rgb", border: int = 1):
    """Render ``scene`` with diffshade and Mitsuba and measure the difference.

    Args:
        scene: a diffshade ``Scene`` (``diffshade.load`` gives one from a Mitsuba file).
        spp: Mitsuba samples per pixel of each of the two reference renders.
        shading, supersample: diffshade's shading algorithm and supersampling.
        variant: the Mitsuba variant of the reference.
        border: how far (pixels) interior pixels keep from silhouettes.
    """
    spp = positive_int(spp, "spp", where="compare")
    t0 = time.perf_counter()
    renderer = prepare(scene, shading=shading, supersample=supersample)
    image = np.asarray(renderer(scene.params), dtype=np.float64)
    t1 = time.perf_counter()
    # at the film's own resolution, whatever the supersampling
    mask = interior_mask(renderer.gbuffer, border=border) if supersample == 1 else scene_interior_mask(scene, border)
    t2 = time.perf_counter()
    ref_a = reference(scene, spp=spp, variant=variant, seed=0)
    ref_b = reference(scene, spp=spp, variant=variant, seed=1)
    t3 = time.perf_counter()
    errors = image_errors(image, ref_a, mask, reference2=ref_b)
    return Comparison(
        image=image,
        reference=0.5 * (ref_a + ref_b),
        mask=mask,
        errors=errors,
        spp=int(spp),
        diffshade_seconds=t1 - t0,
        mitsuba_seconds=t3 - t2,
    )


def error_table(rows) -> str:
    """A plain-text table of ``(label, errors)`` rows; ``errors`` an ``ImageErrors`` or a ``Comparison``."""
    rows = [(str(label), getattr(e, "errors", e)) for label, e in rows]
    w = max([12] + [len(label) for label, _ in rows])
    head = f"{'':<{w}} {'rel RMSE':>10} {'median rel':>11} {'max abs':>10} {'MC noise':>10} {'pixels':>8}"
    lines = [head, "-" * len(head)]
    for label, e in rows:
        lines.append(
            f"{label:<{w}} {e.rel_rmse:>10.2e} {e.median_rel:>11.2e} {e.max_abs:>10.2e} "
            f"{e.noise_rel_rmse:>10.2e} {e.interior_pixels:>8d}"
        )
    return "\n".join(lines)


def comparison_figure(comparison: Comparison, path, title: str = "") -> None:
    """diffshade | Mitsuba | signed difference (diverging colours) | interior mask, as a PNG at ``path``."""
    from matplotlib.figure import Figure  # matplotlib: an optional dependency, needed for figures only

    c = comparison
    H, W = c.image.shape[:2]
    diff = (c.image - c.reference).sum(axis=-1) / 3.0
    lim = float(np.max(np.abs(diff[c.mask]))) if c.mask.any() else float(np.max(np.abs(diff)))
    lim = lim if lim > 0 else 1.0
    fig = Figure(figsize=(14.0, 3.6 * H / W + 1.0), dpi=100, layout="constrained")
    axes = fig.subplots(1, 4)
    axes[0].imshow(to_srgb8(c.image), interpolation="nearest")
    axes[0].set_title(f"diffshade ({c.diffshade_seconds:.2f} s)", fontsize=9)
    axes[1].imshow(to_srgb8(c.reference), interpolation="nearest")
    axes[1].set_title(f"Mitsuba, 2 x {c.spp} spp ({c.mitsuba_seconds:.2f} s)", fontsize=9)
    im = axes[2].imshow(diff, cmap="RdBu_r", vmin=-lim, vmax=lim, interpolation="nearest")
    axes[2].set_title("diffshade - Mitsuba (mean over RGB)\nscale: max over interior pixels", fontsize=9)
    fig.colorbar(im, ax=axes[2], shrink=0.8)
    axes[3].imshow(c.mask, cmap="gray", interpolation="nearest")
    axes[3].set_title(f"interior pixels ({c.errors.interior_pixels})", fontsize=9)
    e = c.errors
    title = (
        f"{title}  rel RMSE {e.rel_rmse:.2%}, median rel {e.median_rel:.2%}, "
        f"max abs {e.max_abs:.3g}, Mitsuba noise {e.noise_rel_rmse:.2%}"
    )
    write_figure(fig, path, axes, title)
