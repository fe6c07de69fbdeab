"""Figures of a material fit: convergence, residual maps and the demo figure.

A ``FitResult`` (_result.py) carries its history: the loss and every reported value
after each solver step. These figures show it:

- ``convergence_figure``: the loss against the step (log scale, with its
  excess over the final loss, which a noise floor would otherwise hide), and each
  fitted coordinate's relative distance to a reference (the fit's own final
  value by default, or the truth when it is known), also on a log scale: a
  Gauss-Newton-type solver shows the quadratic drop near the optimum.
- ``residual_figure``: per target, the target | the fitted render | the signed
  residual (fitted - target, averaged over R, G, B) on a diverging colour scale
  symmetric about zero (to the 99th percentile of its size: outliers saturate);
  pixels outside the fitted mask are grey.
- ``demo_figure``: what ``diffshade demo`` writes, in one row: target | fit |
  residual x gain | convergence curve (| each value's error against the truth).
  The gain is a power of ten chosen by ``residual_gain`` so that the residual
  is visible: a fit to a Mitsuba render leaves ~0.1 % of the peak, which a
  fixed x10 would show as a blank panel.

Images are linear radiance; the image panels show them clipped to [0, 1] and
sRGB-encoded (``io.to_srgb8``), the residual panels show linear values.
Everything is drawn on a bare ``matplotlib.figure.Figure`` (no pyplot, so no
global backend state) and written atomically by ``io.write_figure``.

Neighbours: _result.py (``FitResult`` and its history), cli/ (``diffshade fit
--plot`` and ``diffshade demo``), io/ (writing, sRGB).
"""

from __future__ import annotations

import math

import numpy as np

from ..io import to_srgb8, write_figure

# _MATPLOTLIB: matplotlib is imported where a figure is drawn, not with diffshade: importing it
# takes a second or more of a fresh process, which a fit that draws nothing should not pay
# (benchmarks/cold_start.py times whole ``diffshade fit`` processes).

__all__ = [
    "coordinates",
    "relative_changes",
    "convergence_figure",
    "residual_figure",
    "residual_gain",
    "demo_figure",
]

#: Relative changes at or below this are drawn at it (a log axis cannot show 0):
#: float64 rounding of a value of order 1.
CHANGE_FLOOR = 1e-16


def coordinates(values: dict) -> tuple[list, np.ndarray]:
    """Labels and values of every scalar in a ``{name: value}`` dict (``FitResult.params`` layout).

    RGB values give ``name[r]``, ``name[g]``, ``name[b]``; attenuation gives
    ``name[c]``, ``name[l]``, ``name[q]``; a scalar keeps its name.

    Returns:
        (labels, values): a list of p strings and a (p,) float64 array.
    """
    labels, out = [], []
    for name, value in values.items():
        v = np.atleast_1d(np.asarray(value, dtype=np.float64)).reshape(-1)
        if v.size == 1:
            labels.append(name)
        else:
            letters = "clq" if name.rpartition(".")[2] == "attenuation" else "rgb"
            labels += [f"{name}[{letters[c]}]" for c in range(v.size)]
        out.append(v)
    return labels, np.concatenate(out) if out else np.zeros(0)


def relative_changes(result, reference: dict | None = None) -> tuple[list, np.ndarray, np.ndarray]:
    """Each fitted coordinate's relative distance to ``reference`` at every step of ``result.history``.

    ``|x_k - x_ref| / |x_ref|`` (the absolute distance where ``x_ref = 0``),
    with ``x_ref`` the fit's final values unless ``reference`` (e.g. the truth,
    same layout as ``result.params``; missing names fall back to the final
    values) is given.

    Returns:
        (labels, steps, changes): p labels, (K,) step numbers and a (K, p) array.
    """
    history = result.history
    if not history:
        raise ValueError("the fit result has no history to plot")
    labels, final = coordinates(result.params)
    ref_values = dict(result.params)
    for name, value in (reference or {}).items():
        if name in ref_values:
            ref_values[name] = np.broadcast_to(np.asarray(value, np.float64), np.shape(result.params[name]))
    _, ref = coordinates(ref_values)
    steps = np.array([h["step"] for h in history])
    xs = np.stack([coordinates(h["params"])[1] for h in history])
    if xs.shape[1] != final.size:
        raise ValueError(f"history entries hold {xs.shape[1]} values, the result {final.size}")
    scale = np.where(ref != 0, np.abs(ref), 1.0)
    return labels, steps, np.abs(xs - ref) / scale


def _losses(result) -> tuple[np.ndarray, np.ndarray]:
    steps = np.array([h["step"] for h in result.history])
    losses = np.array([h["loss"] for h in result.history], dtype=np.float64)
    return steps, losses


def _plot_loss(ax, result) -> None:
    """The loss per step, and its excess over the final loss, on one log axis.

    A target with noise (or pixels the model cannot match) leaves a floor that
    hides the decrease on a log scale; ``loss - final loss`` shows the solver's
    convergence towards it.
    """
    steps, losses = _losses(result)
    shown = np.isfinite(losses) & (losses > 0)  # a log axis: an exact zero has no place on it
    ax.semilogy(steps[shown], losses[shown], "o-", ms=3, lw=1.2, color="k", label="loss")
    excess = losses - losses[-1]
    above = np.isfinite(excess) & (excess > 0)
    if above.any():
        ax.semilogy(steps[above], excess[above], "s--", ms=2.5, lw=1.0, color="0.5", label="loss - final loss")
        ax.legend(fontsize=7, loc="best")
    ax.set_xlabel("solver step")
    ax.set_ylabel("mean squared residual")
    ax.grid(True, which="major", alpha=0.3)


def _plot_changes(ax, result, reference) -> None:
    labels, steps, changes = relative_changes(result, reference)
    for j, label in enumerate(labels):
        ax.semilogy(steps, np.maximum(changes[:, j], CHANGE_FLOOR), "o-", ms=2.5, lw=1.0, label=label)
    ax.set_xlabel("solver step")
    what = "truth" if reference else "final value"
    ax.set_ylabel(f"|value - {what}| / |{what}|")
    ax.set_title(f"each value's relative distance to the {what}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2 if len(labels) > 6 else 1, loc="best")


def convergence_figure(result, path, *, reference: dict | None = None, title: str | None = None) -> None:
    """Loss against step (log) beside each coordinate's relative distance to the final value (or ``reference``).

    Args:
        result: a ``FitResult`` with its ``history``.
        path: the PNG to write.
        reference: ``{name: value}`` to measure the distance to (e.g. the truth);
            default the fit's final values.
        title: the figure's title (default: solver, steps, convergence).
    """
    from matplotlib.figure import Figure  # noqa: PLC0415  (_MATPLOTLIB)

    fig = Figure(figsize=(11.0, 4.2), dpi=100, layout="constrained")
    ax_loss, ax_change = fig.subplots(1, 2)
    _plot_loss(ax_loss, result)
    ax_loss.set_title("loss", fontsize=9)
    _plot_changes(ax_change, result, reference)
    state = "converged" if result.converged else "NOT converged"
    write_figure(fig, path, (), title or f"fit ({result.solver}): {state} in {result.iterations} steps")


def _signed(residual, mask):
    """The channel mean of ``residual`` with pixels outside ``mask`` as NaN (drawn grey), and a symmetric limit.

    The limit is the 99th percentile of ``|residual|`` over the mask, not its
    maximum: a few pixels the model cannot match (a PNG's clipped highlights)
    would otherwise wash out the rest. Larger residuals saturate.
    """
    r = np.asarray(residual, dtype=np.float64).mean(axis=-1)
    if mask is not None:
        r = np.where(np.asarray(mask, dtype=bool), r, np.nan)
    finite = np.abs(r[np.isfinite(r)])
    limit = float(np.percentile(finite, 99)) if finite.size else 0.0
    if not limit > 0 and finite.size:
        limit = float(finite.max())
    return r, limit if limit > 0 else 1.0


def _residual_panel(fig, ax, residual, mask, limit=None, label="fitted - target"):
    import matplotlib  # noqa: PLC0415  (_MATPLOTLIB)

    r, auto = _signed(residual, mask)
    limit = auto if limit is None else float(limit)
    cmap = matplotlib.colormaps["RdBu_r"].with_extremes(bad="0.75")
    im = ax.imshow(r, cmap=cmap, vmin=-limit, vmax=limit, interpolation="nearest")
    cbar = fig.colorbar(im, ax=ax, shrink=0.8)
    cbar.set_label(f"{label} (linear, mean of R, G, B)", fontsize=7)
    cbar.ax.tick_params(labelsize=7)
    return limit


def residual_figure(targets, renders, path, *, masks=None, titles=None, title: str | None = None) -> None:
    """Per target one row: target | fitted render | signed residual (fitted - target).

    Args:
        targets, renders: one ``(H, W, 3)`` linear image each, or lists of them
            (one per target of the fit), the renders at the fitted values.
        path: the PNG to write.
        masks: ``(H, W)`` bool fitted pixels (or a list); pixels outside are
            grey in the residual panel. Default: every pixel.
        titles: a label per row (default ``target k``).
        title: the figure's title.
    """
    from matplotlib.figure import Figure  # noqa: PLC0415  (_MATPLOTLIB)

    targets = list(targets) if isinstance(targets, (list, tuple)) else [targets]
    renders = list(renders) if isinstance(renders, (list, tuple)) else [renders]
    if len(targets) != len(renders):
        raise ValueError(f"residual_figure: {len(targets)} targets but {len(renders)} renders")
    if masks is None or not isinstance(masks, (list, tuple)):
        masks = [masks] * len(targets)
    titles = list(titles) if titles is not None else [f"target {k}" if len(targets) > 1 else "target" for k in range(len(targets))]
    rows = len(targets)
    H, W = np.shape(targets[0])[:2]
    fig = Figure(figsize=(12.0, 3.6 * rows * max(H / W, 0.4) + 0.8), dpi=100, layout="constrained")
    axes = np.atleast_2d(fig.subplots(rows, 3))
    for row, (t, f, m, label) in zip(axes, zip(targets, renders, masks, titles)):
        t, f = np.asarray(t, np.float64), np.asarray(f, np.float64)
        if t.shape != f.shape:
            raise ValueError(f"residual_figure: {label} is {t.shape}, its render {f.shape}")
        row[0].imshow(to_srgb8(t), interpolation="nearest")
        row[0].set_title(label, fontsize=9)
        row[1].imshow(to_srgb8(f), interpolation="nearest")
        row[1].set_title("fitted render", fontsize=9)
        res = f - t
        limit = _residual_panel(fig, row[2], res, m)
        inside = np.asarray(m, bool) if m is not None else np.ones(t.shape[:2], bool)
        rms = float(np.sqrt(np.mean(res[inside] ** 2))) if inside.any() else float("nan")
        row[2].set_title(f"residual: RMS {rms:.3g} (fitted pixels); colours to +-{limit:.3g}", fontsize=9)
    write_figure(fig, path, axes.flat, title or "target, fitted render and residual (linear radiance)")


def residual_gain(residual, target, mask=None) -> float:
    """A power of ten that makes ``residual`` visible against ``target``'s peak: ``10^floor(log10(peak / r99))``.

    ``r99`` is the 99th percentile of ``|residual|`` over ``mask``; with this gain
    the colour range +-peak/gain puts 99% of the pixels inside it (the few
    largest may saturate). At least 1.
    """
    r = np.abs(np.asarray(residual, np.float64))
    t = np.asarray(target, np.float64)
    inside = np.asarray(mask, bool) if mask is not None else np.ones(t.shape[:2], bool)
    if not inside.any():
        return 1.0
    peak, r99 = float(t[inside].max()), float(np.percentile(r[inside], 99))
    if not (peak > 0 and r99 > 0):
        return 1.0
    return float(10.0 ** max(0, math.floor(math.log10(peak / r99))))


def demo_figure(target, fitted, result, path, *, mask=None, truth=None, gain=None, title: str | None = None) -> None:
    """One row: target | fitted render | residual x gain | convergence curve (| error against the truth).

    The residual panel's colour range is +-(peak of the target over the mask) /
    ``gain``: a residual of 1/gain of the brightest fitted pixel saturates it.
    ``gain=None`` picks it with ``residual_gain``.

    Args:
        target, fitted: ``(H, W, 3)`` linear images.
        result: the ``FitResult`` (its history gives the curves).
        path: the PNG to write.
        mask: ``(H, W)`` bool fitted pixels.
        truth: ``{name: value}``: adds a panel of each value's relative error per step.
        gain: the residual's magnification (default: ``residual_gain``).
        title: the figure's title.
    """
    from matplotlib.figure import Figure  # noqa: PLC0415  (_MATPLOTLIB)

    target, fitted = np.asarray(target, np.float64), np.asarray(fitted, np.float64)
    H, W = target.shape[:2]
    panels = 5 if truth else 4
    fig = Figure(figsize=(4.0 * panels, 4.0 * max(H / W, 0.5) + 1.0), dpi=100, layout="constrained")
    axes = fig.subplots(1, panels)
    ax_t, ax_f, ax_r, ax_c = axes[:4]
    ax_t.imshow(to_srgb8(target), interpolation="nearest")
    ax_t.set_title("target (Mitsuba)", fontsize=9)
    ax_f.imshow(to_srgb8(fitted), interpolation="nearest")
    ax_f.set_title("diffshade at the fitted values", fontsize=9)
    inside = np.asarray(mask, bool) if mask is not None else np.ones((H, W), bool)
    gain = residual_gain(fitted - target, target, mask) if gain is None else float(gain)
    peak = float(target[inside].max()) if inside.any() else float(target.max())
    _residual_panel(fig, ax_r, fitted - target, mask, limit=(peak if peak > 0 else 1.0) / gain)
    ax_r.set_title(f"residual x{gain:g}: range +-{100 / gain:g}% of the peak (grey: not fitted)", fontsize=9)
    _plot_loss(ax_c, result)
    scanned = any(name.rpartition(".")[2] == "n" for name in result.params)  # fit's init="auto" scans n
    ax_c.set_xlabel("solver step (0: the start after the exponent scan)" if scanned else "solver step")
    ax_c.set_title(f"convergence: {result.iterations} steps ({result.solver})", fontsize=9)
    if truth:
        _plot_changes(axes[4], result, truth)
    for ax in (ax_t, ax_f, ax_r):
        ax.set_xticks([])
        ax.set_yticks([])
    write_figure(fig, path, (), title)
