"""Accuracy on request: ``render(scene, rtol=...)`` picks the cheapest settings that reach a relative error.

The error is the **relative RMSE over covered pixels** (pixels where either
image is non-zero) of the returned image against the converged one, the
limit of infinitely many samples per pixel and per area light:
``sqrt(mean |I - I_inf|^2) / sqrt(mean |I_inf|^2)``. Two knobs are chosen:

- ``supersample`` (1, 2, 4, 8): the pixel integral and the film's filter,
  which matter at edges, shadow edges and sharp highlights;
- the area lights' ``samples`` (16, 64, 256, 1024): their penumbrae and
  highlights (the diffuse term is exact outside penumbrae).

**How it chooses.** Each knob's error at a level is estimated from the
difference to the next level, ``d_k = relative RMSE(I_k, I_{k+1})``.
The next level's samples are not nested in this level's (a 2 x 2 grid of pixel
samples is not part of the 4 x 4 one, nor a 4 x 4 grid of light samples of the
8 x 8), so their errors add roughly in quadrature: ``d_k ~ sqrt(e_k^2 + e_{k+1}^2)``,
with ``e_{k+1} ~ e_k / 2`` (both knobs converge at first order in the spacing of
their samples: an edge crossing a pixel is found to ``1/s`` of it, a penumbra to
``1/k`` for ``k^2`` light samples), so ``d_k`` is ``sqrt(1 + 1/4) = 1.12`` times
``e_k``, and the estimate is ``e_k ~ d_k / 1.12``. (Taking ``d_k`` itself, a
20-30 % high estimate, chose a level 4x too dear in 4 of 24 cases.) That is the
first step's estimate. From the second step on, the ratio of the last two
differences ``d_{k-1} / d_k`` refines it, because the two grids are nested
midpoint rules and their errors are correlated, in a way that depends on the
edges: for an edge along a grid axis (a horizon, a wall) each step halves the
error and the two levels' errors correlate by -1/4 (the coarse grid's samples
lie midway between the fine grid's), so ``d_k = sqrt(3/2) e_k``; for straight
edges at every orientation the error falls 2.84x per step with almost no
correlation, ``d_k = 1.08 e_k``. The measured ratio places the image between the
two, and ``d_k / e_k`` is interpolated (``_difference_over_error``). Where the
errors of the two levels have the same sign, ``d_k`` can be as low as
``e_k / 2``; ``benchmarks/accuracy_on_request.py`` measures how the estimate
compares with the true error on a matrix of scenes. The
finest level's own error is estimated as ``d / sqrt(1 + 2^2)``. The area
samples are chosen first, at supersample 1, to a share ``1/sqrt(2)`` of
``rtol``; then the supersampling to what is left, ``sqrt(rtol^2 - e_area^2)``.
The image returned is the one at the chosen levels (the finer pilot is not
returned: the settings are the cheapest estimated to meet ``rtol``), and its
estimate is ``sqrt(e_area^2 + e_ss^2)``.

**Nothing to refine.** An image in which no pixel differs from a neighbour by
more than ``rtol`` times the image's RMS has no edge for supersampling to
resolve: it is returned after the one render, with half that largest
difference as its estimate.

**Not reached.** When the finest levels do not reach ``rtol``, a
``RtolNotReachedWarning`` says so with the best estimate, and the finest image is
returned.

Measured in ``benchmarks/accuracy_on_request.py`` (docs/benchmarks.md): the
estimate against the true error, and the chosen settings against the cheapest.

**The ray tree's depth** (``render(method="raytrace", rtol=)``) is chosen first,
at one sample per pixel, from ``RAYTRACE_DEPTHS``. It is not a sample spacing:
a deeper tree only adds light (every node's term is >= 0), so the images grow
towards the converged one and the differences ``d_k`` between successive
levels are the terms of a series. The error of stopping at level ``k`` is
``d_k`` plus the tail after it, estimated as a geometric one from the next
difference, ``d_{k+1} / (1 - q)`` with ``q = d_{k+1} / d_k`` (capped at
``DEPTH_RATIO_CAP``): a slow tail behind a fast first drop (rays that total
internal reflection traps in a glass block) shows in ``d_{k+1}``, not in
``d_k``. At the next-to-last level it is ``d_k / (1 - q)`` with the ratio before
it; the last level's own error is taken as half its difference. It takes the share
``rtol / sqrt(3)``; the area samples and the supersampling share what is left
as above.

**The default render** (``render(scene)``, no ``supersample``, no ``rtol``)
refines without pilots: one sample per pixel, then ``EDGE_SUPERSAMPLE x
EDGE_SUPERSAMPLE`` samples at the pixels where that image has an edge
(``edge_pixels``). A pixel's point sample errs at first order only where the
image is not smooth across the pixel: a silhouette, a shadow edge, a spot's
cone, a highlight a pixel wide. Where it is smooth the point sample is the
midpoint rule, whose error is the image's second difference over 24. So a
pixel is refined where a second difference of the one-sample image (along
rows, columns or either diagonal, any colour channel) exceeds
``EDGE_THRESHOLD`` times the image's RMS over covered pixels; both pixels of
a step see it. A filter wider than the pixel reads its neighbours' samples,
so the refined set grows by the filter's reach. Measured against Mitsuba in
``tests/test_mitsuba.py`` (every delta light and an area light, hard and soft
shadows, box, tent and gaussian films) and in ``benchmarks/default_render.py``.

Neighbours: _render.py (``render``, ``prepare``: what is called per level).
"""

from __future__ import annotations

import math
import time
import warnings
from typing import NamedTuple

import numpy as np

from .._validate import positive_number
from ..io.metrics import image_errors
from ..scene import AREA_LIGHTS, Scene

__all__ = [
    "RenderInfo", "RtolNotReachedWarning", "SUPERSAMPLES", "AREA_SAMPLES", "RADIOSITY_COUNTS", "RAYTRACE_DEPTHS", "render_to_rtol", "relative_rmse",
    "EDGE_SUPERSAMPLE", "EDGE_THRESHOLD", "edge_pixels", "render_refining_edges",
]  # fmt: skip

#: The supersampling levels ``render(rtol=)`` tries, in order.
SUPERSAMPLES = (1, 2, 4, 8)
#: The area-light sample counts it tries (perfect squares, as ``AreaLight`` needs).
AREA_SAMPLES = (16, 64, 256, 1024)
#: ``render(method="radiosity", rtol=)``: the patch counts tried (4x apart: the patches' edge halves,
#: and radiosity's first-order error in it with them), and the finest supersampling of the gather.
RADIOSITY_COUNTS = (250, 1000, 4000)
RADIOSITY_MAX_SUPERSAMPLE = 4
#: ``render(method="raytrace", rtol=)``: the tree depths tried (each twice the last), and what the ratio of two
#: successive differences is capped at in the tail's estimate (module docstring).
RAYTRACE_DEPTHS = (1, 2, 4, 8, 16)
DEPTH_RATIO_CAP = 0.9
#: What one step of either knob divides the error by (first-order convergence, a doubled sample spacing).
STEP_FACTOR = 2.0
#: ``d_k / e_k`` for errors that add in quadrature, the finer one ``1 / STEP_FACTOR`` of the coarser.
_QUADRATURE = math.sqrt(1.0 + 1.0 / STEP_FACTOR**2)
#: ``d_k / e_k`` of nested midpoint grids (module docstring) for an edge along a grid axis: the
#: error halves per step, and the two levels' errors correlate by -1/4, so ``d_k = sqrt(3/2) e_k``.
_AXIS_RATIO, _AXIS_DIFFERENCE = 2.0, math.sqrt(1.5)
#: The same for straight edges at uniformly random orientations and offsets (a Monte Carlo over
#: 2e5 edges through a pixel): the error falls 2.84x per step, correlation -0.05, ``d_k = 1.08 e_k``.
_ANY_RATIO, _ANY_DIFFERENCE = 2.84, 1.08


def _difference_over_error(ratio) -> float:
    """``d_k / e_k``, from the ratio ``d_{k-1} / d_k`` of the last two differences (None at the first step).

    The ratio says which regime of the module docstring the image is in: 2 for
    edges along the grid's axes, 2.84 for edges at every orientation; between,
    ``d_k / e_k`` is interpolated, and at the first step (no ratio yet) it is
    ``_QUADRATURE``, which lies between the two.
    """
    if ratio is None:
        return _QUADRATURE
    t = min(max((ratio - _AXIS_RATIO) / (_ANY_RATIO - _AXIS_RATIO), 0.0), 1.0)
    return _AXIS_DIFFERENCE + t * (_ANY_DIFFERENCE - _AXIS_DIFFERENCE)


#: The default render's supersampling at the pixels ``edge_pixels`` finds (4 x 4: a shadow edge to a quarter pixel).
EDGE_SUPERSAMPLE = 4
#: A pixel is an edge where a second difference of the one-sample image exceeds this times its RMS.
EDGE_THRESHOLD = 0.05
#: Above this share of refined pixels the whole image is rendered at ``EDGE_SUPERSAMPLE`` (one film, no gather).
_WHOLE_IMAGE_SHARE = 0.5


class RtolNotReachedWarning(UserWarning):
    """``render(rtol=)``: the finest settings tried do not reach the requested error."""


class RenderInfo(NamedTuple):
    """What ``render(..., rtol=, return_info=True)`` chose, and its error estimate.

    Attributes:
        rtol: the relative RMSE asked for.
        supersample: the supersampling chosen.
        area_samples: the area lights' samples chosen; None without area lights.
        error_estimate: the estimated relative RMSE of the returned image against the converged one.
        error_supersample, error_area: its two parts (``error_estimate`` is their root sum of squares).
        met: ``error_estimate <= rtol``.
        renders: how many images it rendered to choose.
        seconds: the wall time of all of them.
        steps: ``(supersample, area_samples or count, relative RMSE to the next level)`` of every pilot pair;
            with ``method="raytrace"`` the depth's come first, as ``(supersample, area_samples, depth, relative RMSE
            to the next depth)``.
        count: radiosity's patch count chosen (``method="radiosity"``); None for the raster.
        error_count: the patch count's part of ``error_estimate`` (0 for the raster).
        depth: the ray tree's depth chosen (``method="raytrace"``); None otherwise.
        error_depth: the depth's part of ``error_estimate`` (0 otherwise).
    """

    rtol: float
    supersample: int
    area_samples: int | None
    error_estimate: float
    error_supersample: float
    error_area: float
    met: bool
    renders: int
    seconds: float
    steps: tuple
    count: int | None = None
    error_count: float = 0.0
    depth: int | None = None
    error_depth: float = 0.0


def relative_rmse(image, reference) -> float:
    """``sqrt(mean |image - reference|^2) / sqrt(mean |reference|^2)`` over pixels where either is non-zero."""
    a, b = np.asarray(image), np.asarray(reference)
    covered = np.any(a != 0.0, axis=-1) | np.any(b != 0.0, axis=-1)
    if not covered.any():
        return 0.0
    return image_errors(a, b, covered).rel_rmse  # which checks both images (a NaN pilot is an error)


def _covered_rms(image) -> tuple[np.ndarray, float]:
    """``(image as float64, RMS over its covered pixels)``; the RMS is 0 where no pixel is covered."""
    a = np.asarray(image, dtype=np.float64)
    covered = np.any(a != 0.0, axis=-1)
    return a, (math.sqrt(float(np.mean(a[covered] ** 2))) if covered.any() else 0.0)


def _largest_neighbour_step(image) -> float:
    """The largest difference between 4-neighbouring pixels, relative to the image's RMS over covered pixels."""
    a, rms = _covered_rms(image)
    if rms == 0.0:
        return 0.0
    steps = [np.abs(np.diff(a, axis=axis)).max(initial=0.0) for axis in (0, 1)]
    return float(max(steps)) / rms


def edge_pixels(image, reach: int = 0, threshold: float = EDGE_THRESHOLD) -> np.ndarray:
    """Flat indices of the pixels of ``image`` ``(H, W, C)`` to refine: the module docstring's default render.

    A pixel is an edge where ``|I[p - d] - 2 I[p] + I[p + d]|`` for ``d`` a step
    along a row, a column or a diagonal, in any channel, exceeds ``threshold``
    times the RMS of the covered pixels (the image border repeats its last
    pixel); then every pixel within ``reach`` pixels (a square) of an edge.
    """
    a, rms = _covered_rms(image)
    if rms == 0.0:
        return np.zeros(0, np.int64)
    H, W = a.shape[:2]
    p = np.pad(a, ((1, 1), (1, 1), (0, 0)), mode="edge")
    centre = p[1 : H + 1, 1 : W + 1]
    second = np.zeros((H, W))
    for dy, dx in ((0, 1), (1, 0), (1, 1), (1, -1)):
        before = p[1 - dy : H + 1 - dy, 1 - dx : W + 1 - dx]
        after = p[1 + dy : H + 1 + dy, 1 + dx : W + 1 + dx]
        second = np.maximum(second, np.abs(before + after - 2.0 * centre).max(axis=-1))
    edge = second > threshold * rms
    if reach > 0:
        grown = np.pad(edge, reach)
        edge = np.zeros_like(edge)
        for dy in range(2 * reach + 1):
            for dx in range(2 * reach + 1):
                edge |= grown[dy : dy + H, dx : dx + W]
    return np.flatnonzero(edge)


def render_refining_edges(scene: Scene, render_at, rfilter):
    """The default render (module docstring): ``render_at(scene, 1)``, its ``edge_pixels`` rendered again finer.

    ``render_at(scene, supersample, pixels=None)`` renders the whole image, or
    the pixels ``pixels`` alone as ``(P, C)``. ``rfilter``'s reach beyond the
    pixel (``ReconstructionFilter.reach``) grows the refined set.
    """
    image = render_at(scene, 1)
    idx = edge_pixels(image, reach=rfilter.reach)
    if idx.size == 0:
        return image
    if idx.size > _WHOLE_IMAGE_SHARE * image.shape[0] * image.shape[1]:
        return render_at(scene, EDGE_SUPERSAMPLE)
    fine = render_at(scene, EDGE_SUPERSAMPLE, pixels=idx)
    flat = image.reshape(-1, image.shape[-1])
    return flat.at[idx].set(fine.astype(flat.dtype)).reshape(image.shape)


def _choose(levels, at, share, steps):
    """The first level whose estimated error is within ``share``: ``(level, image, error)`` (module docstring).

    ``at(level)`` renders a level; each pilot pair's ``(level, d_k)`` is appended to ``steps``.
    """
    current, previous = at(levels[0]), None
    for k in range(len(levels) - 1):
        finer = at(levels[k + 1])
        d = relative_rmse(current, finer)
        steps.append((levels[k], d))
        e = d / _difference_over_error(None if previous is None or d == 0.0 else previous / d)
        if e <= share:
            return levels[k], current, e
        current, previous = finer, d
    if len(levels) == 1:
        return levels[0], current, math.inf
    # the finest level: the last difference, of which its own error is about 1 / sqrt(1 + STEP^2)
    return levels[-1], current, steps[-1][1] / math.sqrt(1.0 + STEP_FACTOR**2)


def _choose_depth(levels, at, share, steps):
    """The first depth whose tail's estimate is within ``share``: ``(depth, image, error)`` (module docstring).

    ``e_k = d_k + d_{k+1} / (1 - q)``, ``q = d_{k+1} / d_k``: the next difference is
    rendered before level ``k`` is accepted, so that a slow tail behind a fast
    first drop (rays trapped by total internal reflection) is seen; at the
    next-to-last level, ``e_k = d_k / (1 - q)`` with the ratio before it.
    """
    images, diffs = [at(levels[0])], []

    def diff(k):  # d_k, rendering level k + 1 when it is first needed
        while len(diffs) <= k:
            images.append(at(levels[len(images)]))
            diffs.append(relative_rmse(images[-2], images[-1]))
            steps.append((levels[len(diffs) - 1], diffs[-1]))
        return diffs[k]

    def ratio(a, b):
        return min(a / b, DEPTH_RATIO_CAP) if b > 0.0 else 0.0

    e = math.inf
    for k in range(len(levels) - 1):
        if k + 2 < len(levels):
            e = diff(k) + diff(k + 1) / (1.0 - ratio(diff(k + 1), diff(k)))
        else:
            e = diff(k) / (1.0 - (0.5 if k == 0 else ratio(diff(k), diff(k - 1))))
        if e <= share:
            return levels[k], images[k], e
    return levels[-1], images[-1], (diff(len(levels) - 2) * 0.5 if len(levels) > 1 else math.inf)


def render_to_rtol(scene: Scene, rtol, render_at, *, max_supersample: int = SUPERSAMPLES[-1],
                   max_area_samples: int = AREA_SAMPLES[-1], counts=None, depths=None):
    """``(image, RenderInfo)``: the cheapest levels whose estimated error is within ``rtol`` (module docstring).

    Args:
        scene: the scene.
        rtol: the relative RMSE asked for (a positive number).
        render_at: ``callable(scene, supersample) -> image``, the render at one level
            (with ``counts``: ``callable(scene, supersample, count)``).
        max_supersample, max_area_samples: the finest levels tried.
        counts: None for the raster; radiosity's patch counts to try (``RADIOSITY_COUNTS``), the
            knob chosen first in place of the area samples (its light is the patches').
        depths: None, or the ray tree's depths to try (``RAYTRACE_DEPTHS``): ``render_at`` is then
            ``callable(scene, supersample, depth)``, and the depth is chosen before the other knobs.
    """
    rtol = positive_number(rtol, "rtol", where="render")
    t0 = time.perf_counter()
    supersamples = [s for s in SUPERSAMPLES if s <= max_supersample]
    has_area = counts is None and any(isinstance(light, AREA_LIGHTS) and "area" in scene.effects for light in scene.lights)
    if counts is not None:  # radiosity: the patch count, then the supersampling of its gather
        knob_levels, knob_name = list(counts), "patches"
    else:
        knob_levels, knob_name = ([S for S in AREA_SAMPLES if S <= max_area_samples] if has_area else [None]), "area samples"
    renders, steps = 0, []

    depth, e_depth, depth_steps = None, 0.0, []

    def image(s, K):
        nonlocal renders
        renders += 1
        if counts is not None:
            return np.asarray(render_at(scene, s, K))
        if depths is not None:
            return np.asarray(render_at(scene if K is None else scene.with_area_samples(K), s, depth))
        return np.asarray(render_at(scene if K is None else scene.with_area_samples(K), s))

    cache = {}

    def at(s, K):
        if (s, K, depth) not in cache:
            cache[(s, K, depth)] = image(s, K)
        return cache[(s, K, depth)]

    if depths is not None:  # the tree's depth first, at one sample per pixel and the fewest area samples

        def at_depth(d):
            nonlocal depth
            depth = d
            return at(supersamples[0], knob_levels[0])

        depth, _, e_depth = _choose_depth(list(depths), at_depth, rtol / math.sqrt(3.0), depth_steps)
        depth_steps = [(supersamples[0], knob_levels[0], d, diff) for d, diff in depth_steps]
    budget = math.sqrt(max(rtol * rtol - e_depth * e_depth, 0.0))

    first = at(supersamples[0], knob_levels[0])
    if counts is None and _largest_neighbour_step(first) <= budget:  # nothing for finer samples to resolve
        est = 0.5 * _largest_neighbour_step(first)
        total = math.sqrt(est * est + e_depth * e_depth)
        info = RenderInfo(rtol, supersamples[0], knob_levels[0], total, est, 0.0, total <= rtol, renders,
                          time.perf_counter() - t0, tuple(depth_steps), depth=depth, error_depth=e_depth)
        return first, info

    e_knob, K = 0.0, knob_levels[0]
    if len(knob_levels) > 1:
        K, _, e_knob = _choose(knob_levels, lambda K_: at(supersamples[0], K_), budget / math.sqrt(2.0), steps)
        knob_steps = [(supersamples[0], K_, d) for K_, d in steps]
        steps.clear()
    else:
        knob_steps = []
    left = math.sqrt(max(budget * budget - e_knob * e_knob, 0.0)) if e_knob < budget else 0.0
    s, result, e_ss = _choose(supersamples, lambda s_: at(s_, K), max(left, 0.0), steps)
    ss_steps = [(s_, K, d) for s_, d in steps]
    estimate = math.sqrt(e_knob * e_knob + e_ss * e_ss + e_depth * e_depth)
    met = estimate <= rtol
    if not met:
        has_knob = len(knob_levels) > 1
        deepest = "" if depths is None else f", depth {depths[-1]} (its part {e_depth:.3g})"
        warnings.warn(
            f"render: rtol={rtol:g} is not reached within supersample {supersamples[-1]} and "
            f"{knob_levels[-1] if has_knob else 'no'} {knob_name}{deepest}; the best estimate is a relative RMSE of "
            f"{estimate:.3g} (supersampling {e_ss:.3g}, {knob_name} {e_knob:.3g})",
            RtolNotReachedWarning,
            stacklevel=3,
        )
    area, e_area, count, e_count = (None, 0.0, K, e_knob) if counts is not None else (K, e_knob, None, 0.0)
    info = RenderInfo(rtol, s, area, estimate, e_ss, e_area, met, renders, time.perf_counter() - t0,
                      tuple(depth_steps + knob_steps + ss_steps), count, e_count, depth, e_depth)
    return result, info
