"""Periodic uv textures: checkerboard (Mitsuba 3's), stripes, sine grating, bricks.

Each takes ``uv`` of shape ``(..., 2)`` and returns ``(...)`` (a scalar
pattern, or colours that are scalars) or ``(..., C)`` (colours of shape
``(C,)``). Phases are in periods (a phase of 1/2 turns a stripe pattern into
its complement); ``direction`` is an angle in radians from the u axis.

**Checkerboard** (Mitsuba 3, src/textures/checkerboard.cpp, ``eval``): with
``(fu, fv) = uv - floor(uv)``, the colour is ``color0`` where
``(fu > 1/2) == (fv > 1/2)`` and ``color1`` elsewhere; its defaults are 0.4
and 0.2. Mitsuba's ``to_uv`` transform comes first
(``transform_uv(uv, to_uv)``); ``scale`` and ``phase`` here map
``uv -> scale uv + phase`` before the rule. (Mitsuba's scalar ``eval_1``
keeps a legacy, swapped rule, ``!=``; the colour ``eval`` is the one followed.)

**Soft edges.** A hard edge is a step: its derivative with respect to where
the edge is (a phase, a frequency) is zero almost everywhere, which gives a fit
nothing to follow. With ``smooth = w > 0`` each step is replaced by a cubic
smoothstep across a band of width ``w`` (uv units) centred on the edge: with
``d`` the signed distance to the nearest edge (positive on the ``color0``
side of a stripe), the square wave ``a = +-1`` becomes
``a = z (3 - z^2) / 2``, ``z = clip(2 d / w, -1, 1)``. Away from the edges
the colours are exact; inside the band ``a`` is C1 in ``d``. The checkerboard
is ``(1 + a_u a_v) / 2`` of ``color0``, the product of two such waves.
``smooth = 0`` (the default) is the hard, exact rule. Keep ``smooth`` below half
a period (``1 / (2 scale)``, ``1 / (2 frequency)``): wider bands overlap, never
reach the colours, and leave a kink mid-check.

Neighbours: ``_noise.py`` (gradient noise), ``_bitmap.py`` (image textures),
``_mapping.py`` (where uv comes from).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import safe_div
from ..scene import concrete
from ._mapping import _points

__all__ = ["checkerboard", "stripes", "sine_grating", "bricks"]


def _smooth_width(smooth, where: str) -> float:
    if isinstance(smooth, bool) or not isinstance(smooth, (int, float, np.integer, np.floating)) or not (
        math.isfinite(smooth) and smooth >= 0
    ):
        raise ValueError(f"{where}: smooth must be a finite number >= 0 (an edge width in uv units), got {smooth!r}")
    return float(smooth)


def _edge_distance(s):
    """Signed distance, in periods, from ``s`` to the nearest edge of the square wave: > 0 where ``frac(s) < 1/2``.

    A triangle wave: ``1/4 - |frac(s + 1/4) - 1/2|``, zero at the edges
    ``frac(s) = 0`` and ``1/2``, +-1/4 in the middle of each half.
    """
    t = s + 0.25
    return 0.25 - jnp.abs(t - jnp.floor(t) - 0.5)


def _square_wave(s, width):
    """+1 where ``frac(s) <= 1/2`` and -1 where ``frac(s) > 1/2`` (Mitsuba's strict ``>``); soft across ``width`` periods."""
    if width is None:
        return jnp.where(s - jnp.floor(s) > 0.5, -1.0, 1.0).astype(s.dtype)
    z = jnp.clip(safe_div(2.0 * _edge_distance(s), width), -1.0, 1.0)
    return 0.5 * z * (3.0 - z * z)


def _colours(color0, color1, where: str):
    c0, c1 = jnp.asarray(color0), jnp.asarray(color1)
    if c0.ndim > 1 or c1.ndim > 1:
        raise ValueError(f"{where}: colours must be scalars or (C,) arrays, got shapes {c0.shape} and {c1.shape}")
    return c0, c1


def _mix(w, c0, c1):
    """``w c0 + (1 - w) c1``, with the colours' trailing shape (``()`` or ``(C,)``) appended to ``w``'s."""
    w = w.reshape(w.shape + (1,) * max(c0.ndim, c1.ndim))
    return w * c0 + (1.0 - w) * c1


def _width(smooth, period_scale):
    """The soft band in periods (``smooth`` uv units times periods per uv unit), or None for hard edges."""
    return None if smooth == 0 else smooth * jnp.abs(period_scale)


def checkerboard(uv, color0=0.4, color1=0.2, scale=1.0, phase=0.0, *, smooth=0.0):
    """Mitsuba 3's checkerboard on ``scale uv + phase`` (module docstring), optionally soft-edged.

    Args:
        uv: ``(..., 2)``, after Mitsuba's ``to_uv`` if the scene has one.
        color0, color1: scalars or ``(C,)`` colours.
        scale: checker periods per uv unit, ``()`` or ``(2,)``; 1 is Mitsuba's
            two-by-two checks per unit square.
        phase: shift in periods, ``()`` or ``(2,)``.
        smooth: edge width in uv units (static); 0 is the hard rule.

    Returns:
        ``(...)`` or ``(..., C)``.
    """
    uv = _points(uv, "uv", (2,), "checkerboard")
    smooth = _smooth_width(smooth, "checkerboard")
    c0, c1 = _colours(color0, color1, "checkerboard")
    scale = jnp.broadcast_to(jnp.asarray(scale, dtype=uv.dtype), (2,))
    return _checkerboard(uv, c0, c1, scale, jnp.asarray(phase, dtype=uv.dtype), smooth)


# The cores are jitted (one program per shape, not dozens of small operations dispatched
# one by one), with the static edge width: 0 compiles the hard rule only.
@functools.partial(jax.jit, static_argnums=5)
def _checkerboard(uv, c0, c1, scale, phase, smooth: float):
    s = uv * scale + phase
    a = [_square_wave(s[..., k], _width(smooth, scale[k])) for k in range(2)]
    return _mix(0.5 * (1.0 + a[0] * a[1]), c0, c1)


def _along(uv, direction):
    return uv[..., 0] * jnp.cos(direction) + uv[..., 1] * jnp.sin(direction)


def stripes(uv, color0=1.0, color1=0.0, frequency=1.0, phase=0.0, direction=0.0, *, smooth=0.0):
    """Stripes: ``color0`` where ``frac(frequency x + phase) <= 1/2``, else ``color1``; ``x = u cos(direction) + v sin(direction)``.

    The thresholded ``sine_grating`` of the same arguments: ``color0`` where
    the grating is above its mean (on the edges, where it equals the mean: as
    the rule says). ``direction = 0`` gives stripes across
    u (bands of constant u), ``pi/2`` across v.

    Args:
        uv: ``(..., 2)``.
        color0, color1: scalars or ``(C,)``.
        frequency: stripe pairs per uv unit (differentiable; with ``smooth > 0``
            usefully so).
        phase: shift in periods.
        direction: radians from the u axis.
        smooth: edge width in uv units (static); 0 is hard.

    Returns:
        ``(...)`` or ``(..., C)``.
    """
    uv = _points(uv, "uv", (2,), "stripes")
    smooth = _smooth_width(smooth, "stripes")
    c0, c1 = _colours(color0, color1, "stripes")
    return _stripes(uv, c0, c1, frequency, phase, direction, smooth)


@functools.partial(jax.jit, static_argnums=6)
def _stripes(uv, c0, c1, frequency, phase, direction, smooth: float):
    a = _square_wave(frequency * _along(uv, direction) + phase, _width(smooth, frequency))
    return _mix(0.5 * (1.0 + a), c0, c1)


def sine_grating(uv, frequency=1.0, phase=0.0, direction=0.0, *, mean=0.5, amplitude=0.5):
    """A sinusoidal grating ``mean + amplitude sin(2 pi (frequency x + phase))``, ``x`` as in ``stripes``.

    Smooth in every argument, so frequency, phase and direction can be fitted
    without soft edges. Its default range is [0, 1].

    Returns:
        ``(...)``.
    """
    return _sine_grating(_points(uv, "uv", (2,), "sine_grating"), frequency, phase, direction, mean, amplitude)


@jax.jit
def _sine_grating(uv, frequency, phase, direction, mean, amplitude):
    return mean + amplitude * jnp.sin(2.0 * math.pi * (frequency * _along(uv, direction) + phase))


def bricks(uv, brick_color, mortar_color, size=(0.25, 0.125), mortar=0.01, offset=0.5, *, smooth=0.0):
    """A running-bond brick wall: bricks of ``size`` in uv units, joints ``mortar`` wide, row ``r`` shifted ``offset r`` bricks.

    With ``r = floor(v / h)``, ``fx = frac(u / w + offset r)`` and
    ``fy = frac(v / h)``, the distance to the nearest joint line is
    ``d = min(w min(fx, 1 - fx), h min(fy, 1 - fy))`` (uv units), and a point is
    brick where ``d > mortar / 2``: each brick is ``w - mortar`` by
    ``h - mortar`` with a joint of ``mortar`` between neighbours. ``offset = 1/2``
    is the stretcher bond, each row shifted by half a brick.

    Args:
        uv: ``(..., 2)``.
        brick_color, mortar_color: scalars or ``(C,)``.
        size: ``(w, h)``, brick pitch in u and v, each > 0 (static).
        mortar: joint width in uv units, in ``[0, min(w, h))``.
        offset: shift of each row over the one below it, in bricks.
        smooth: width of the soft brick edge in uv units (static); 0 is hard.

    Returns:
        ``(...)`` or ``(..., C)``.
    """
    uv = _points(uv, "uv", (2,), "bricks")
    smooth = _smooth_width(smooth, "bricks")
    w, h = (float(x) for x in np.broadcast_to(np.asarray(size, dtype=np.float64), (2,)))
    if not (math.isfinite(w) and math.isfinite(h) and w > 0 and h > 0):
        raise ValueError(f"bricks: size must be two finite numbers > 0, got {size!r}")
    c = concrete(mortar)
    if c is not None and not (c.shape == () and 0 <= c < min(w, h)):
        raise ValueError(f"bricks: mortar must be a number in [0, min(size)) = [0, {min(w, h)}), got {mortar!r}")
    c0, c1 = _colours(brick_color, mortar_color, "bricks")
    return _bricks(uv, c0, c1, mortar, offset, w, h, smooth)


@functools.partial(jax.jit, static_argnums=(5, 6, 7))
def _bricks(uv, c0, c1, mortar, offset, w: float, h: float, smooth: float):
    row = jnp.floor(uv[..., 1] / h)
    x = uv[..., 0] / w + offset * row
    fx = x - jnp.floor(x)
    fy = uv[..., 1] / h - row
    d = jnp.minimum(w * jnp.minimum(fx, 1.0 - fx), h * jnp.minimum(fy, 1.0 - fy)) - 0.5 * mortar
    if smooth == 0:
        inside = jnp.where(d > 0, 1.0, 0.0).astype(uv.dtype)
    else:
        z = jnp.clip(2.0 * d / smooth, -1.0, 1.0)
        inside = 0.5 + 0.25 * z * (3.0 - z * z)
    return _mix(inside, c0, c1)
