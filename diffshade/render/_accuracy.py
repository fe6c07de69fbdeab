"""Accuracy on request: ``render(scene, rtol=...)`` picks the cheapest settings that reach a relative error.

The error is the **relative RMSE over covered pixels** (pixels where either
image is non-zero) of the returned image against the converged one, the
limit of infinitely many samples per pixel and per area light:
``sqrt(mean |I - I_inf|^2) / sqrt(mean |I_inf|^2)``. Two knobs are chosen:

- ``supersample`` (1, 2, 4, 8): the pixel integral and the film's filter,
  which matter at edges, shadow edges and sharp highlights;
- the area lights' ``samples`` (16, 64, 256, 1024): their penumbrae and
  highlights (the diffuse term is exact outside penumbrae).

**How it chooses.** Each knob's error at a level is estimated by the
difference to the next level, ``e(level k) ~ d_k = relative RMSE(I_k, I_{k+1})``.
The next level's samples are not nested in this level's (a 2 x 2 grid of pixel
samples is not part of the 4 x 4 one, nor a 4 x 4 grid of light samples of the
8 x 8), so their errors add roughly in quadrature: ``d_k ~ sqrt(e_k^2 + e_{k+1}^2)``,
with ``e_{k+1} ~ e_k / 2`` (both knobs converge at first order in the spacing of
their samples: an edge crossing a pixel is found to ``1/s`` of it, a penumbra to
``1/k`` for ``k^2`` light samples), so ``d_k`` is about 1.1 ``e_k``: a slightly
high estimate. Where the errors of the two levels have the same sign, ``d_k``
can be as low as ``e_k / 2``; ``benchmarks/accuracy_on_request.py`` measures
how the estimate compares with the true error on a matrix of scenes. The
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

Neighbours: _render.py (``render``, ``prepare``: what is called per level).
"""

from __future__ import annotations

import dataclasses
import math
import time
import warnings
from typing import NamedTuple

import numpy as np

from .._validate import positive_number
from ..scene import AREA_LIGHTS, Scene

__all__ = ["RenderInfo", "RtolNotReachedWarning", "SUPERSAMPLES", "AREA_SAMPLES", "render_to_rtol", "relative_rmse"]

#: The supersampling levels ``render(rtol=)`` tries, in order.
SUPERSAMPLES = (1, 2, 4, 8)
#: The area-light sample counts it tries (perfect squares, as ``AreaLight`` needs).
AREA_SAMPLES = (16, 64, 256, 1024)
#: What one step of either knob divides the error by (first-order convergence, a doubled sample spacing).
STEP_FACTOR = 2.0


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
        steps: ``(supersample, area_samples, relative RMSE to the next level)`` of every pilot pair.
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


def relative_rmse(image, reference) -> float:
    """``sqrt(mean |image - reference|^2) / sqrt(mean |reference|^2)`` over pixels where either is non-zero."""
    a, b = np.asarray(image, dtype=np.float64), np.asarray(reference, dtype=np.float64)
    covered = np.any(a != 0.0, axis=-1) | np.any(b != 0.0, axis=-1)
    if not covered.any():
        return 0.0
    den = math.sqrt(float(np.mean(b[covered] ** 2)))
    return math.sqrt(float(np.mean((a[covered] - b[covered]) ** 2))) / den if den > 0.0 else math.inf


def _largest_neighbour_step(image) -> float:
    """The largest difference between 4-neighbouring pixels, relative to the image's RMS over covered pixels."""
    a = np.asarray(image, dtype=np.float64)
    covered = np.any(a != 0.0, axis=-1)
    if not covered.any():
        return 0.0
    rms = math.sqrt(float(np.mean(a[covered] ** 2)))
    steps = [np.abs(np.diff(a, axis=axis)).max(initial=0.0) for axis in (0, 1)]
    return float(max(steps)) / rms


def _with_area_samples(scene: Scene, samples: int) -> Scene:
    lights = [dataclasses.replace(light, samples=samples) if isinstance(light, AREA_LIGHTS) else light
              for light in scene.lights]
    return dataclasses.replace(scene, lights=lights)


def render_to_rtol(scene: Scene, rtol, render_at, *, max_supersample: int = SUPERSAMPLES[-1],
                   max_area_samples: int = AREA_SAMPLES[-1]):
    """``(image, RenderInfo)``: the cheapest levels whose estimated error is within ``rtol`` (module docstring).

    Args:
        scene: the scene.
        rtol: the relative RMSE asked for (a positive number).
        render_at: ``callable(scene, supersample) -> image``, the render at one level.
        max_supersample, max_area_samples: the finest levels tried.
    """
    rtol = positive_number(rtol, "rtol", where="render")
    t0 = time.perf_counter()
    supersamples = [s for s in SUPERSAMPLES if s <= max_supersample]
    has_area = any(isinstance(light, AREA_LIGHTS) and "area" in scene.effects for light in scene.lights)
    area_levels = [S for S in AREA_SAMPLES if S <= max_area_samples] if has_area else [None]
    renders, steps = 0, []

    def image(s, S):
        nonlocal renders
        renders += 1
        return np.asarray(render_at(scene if S is None else _with_area_samples(scene, S), s))

    def choose(levels, at, share):
        """The first level whose estimated error is within ``share``: ``(level, image, error)``."""
        current = at(levels[0])
        for k in range(len(levels) - 1):
            finer = at(levels[k + 1])
            d = relative_rmse(current, finer)
            steps.append((levels[k], d))
            if d <= share:
                return levels[k], current, d
            current = finer
        if len(levels) == 1:
            return levels[0], current, math.inf
        # the finest level: the last difference, of which its own error is about 1 / sqrt(1 + STEP^2)
        return levels[-1], current, steps[-1][1] / math.sqrt(1.0 + STEP_FACTOR**2)

    first = image(supersamples[0], area_levels[0])
    if _largest_neighbour_step(first) <= rtol:  # nothing for finer samples to resolve
        est = 0.5 * _largest_neighbour_step(first)
        info = RenderInfo(rtol, supersamples[0], area_levels[0], est, est, 0.0, True, renders,
                          time.perf_counter() - t0, ())
        return first, info

    cache = {(supersamples[0], area_levels[0]): first}

    def at(s, S):
        if (s, S) not in cache:
            cache[(s, S)] = image(s, S)
        return cache[(s, S)]

    e_area = 0.0
    S = area_levels[0]
    if has_area:
        S, _, e_area = choose(area_levels, lambda S_: at(supersamples[0], S_), rtol / math.sqrt(2.0))
        area_steps = [(supersamples[0], S_, d) for S_, d in steps]
        steps.clear()
    else:
        area_steps = []
    left = math.sqrt(max(rtol * rtol - e_area * e_area, 0.0)) if e_area < rtol else 0.0
    s, result, e_ss = choose(supersamples, lambda s_: at(s_, S), max(left, 0.0))
    ss_steps = [(s_, S, d) for s_, d in steps]
    estimate = math.sqrt(e_area * e_area + e_ss * e_ss)
    met = estimate <= rtol
    if not met:
        warnings.warn(
            f"render: rtol={rtol:g} is not reached within supersample {supersamples[-1]} and "
            f"{area_levels[-1] if has_area else 'no'} area samples; the best estimate is a relative RMSE of "
            f"{estimate:.3g} (supersampling {e_ss:.3g}, area samples {e_area:.3g})",
            RtolNotReachedWarning,
            stacklevel=3,
        )
    info = RenderInfo(rtol, s, S, estimate, e_ss, e_area, met, renders, time.perf_counter() - t0,
                      tuple(area_steps + ss_steps))
    return result, info
