"""Colour models: RGB <-> YUV (PAL), YIQ (NTSC) and HSV, and BT.601 luminance.

Every function takes an array of shape ``(..., 3)`` (channels last, values in
[0, 1]; hue in [0, 1)), keeps its floating dtype, is vectorised over the leading
axes, jit-able and differentiable. Each pair is an exact inverse (to float
precision). The references the tests hold these to are Python's ``colorsys`` and
the BT.601 definitions written out independently (``tests/test_color.py``).

Derivation of the linear models (DESIGN.md, "Conventions: Colour"). Everything
follows from the BT.601 luma weights ``Kr = 0.299, Kg = 0.587, Kb = 0.114``::

    Y = Kr R + Kg G + Kb B                      (Kr + Kg + Kb = 1: white -> Y = 1)
    U = U_max (B - Y) / (1 - Kb),  U_max = 0.436
    V = V_max (R - Y) / (1 - Kr),  V_max = 0.615
    I = V cos 33deg - U sin 33deg              (NTSC: the (V, U) plane turned by 33deg)
    Q = V sin 33deg + U cos 33deg

U and V are multiples of the colour differences ``B - Y`` and ``R - Y``, which
are 0 for every grey, so greys have zero chroma by construction, in all four
chroma rows. The scales work out to ``U = 0.492099 (B - Y)`` and
``V = 0.877318 (R - Y)``; the often-printed 0.492111 and 0.877283 come from the
older ``1/2.03``, ``1/1.14`` definitions and differ by < 4e-5. Expanding,
``I = 0.735781 (R - Y) - 0.268017 (B - Y)`` and
``Q = 0.477822 (R - Y) + 0.412709 (B - Y)``, i.e. the YIQ matrix::

    [0.299       0.587       0.114     ]
    [0.59591933 -0.27457769 -0.32134164]     textbook: 0.596 -0.274 -0.322
    [0.21155295 -0.52274164  0.31118869]               0.211 -0.523  0.312

(within 8.2e-4 of the three-decimal textbook matrix). Python's ``colorsys``
uses the same formula with every constant rounded to two decimals (the "FCC"
constants): ``Y = 0.30 R + 0.59 G + 0.11 B``, ``I = 0.74 (R-Y) - 0.27 (B-Y)``,
``Q = 0.48 (R-Y) + 0.41 (B-Y)``; so it differs from ours by up to 0.004 in
``rgb_to_yiq`` (in Y: 0.30 + 0.59 + 0.11 vs 0.299 + 0.587 + 0.114) and 0.0053 in
``yiq_to_rgb`` over the RGB cube, and its
``yiq_to_rgb`` also clips to [0, 1], which this module does not (a clip would
break the exact inverse and zero the gradient).

The forward matrices are built in float64 numpy at import and the inverses are
their ``np.linalg.inv``, so round trips are exact to float precision rather than
to the three or four printed decimals of a textbook inverse.

HSV follows ``colorsys.rgb_to_hsv`` / ``hsv_to_rgb`` (hexcone model, same tie
order: red wins, then green) written with ``jnp.where``. Its singular points
are greys (``max == min``: hue undefined, colorsys returns H = 0) and black
(``max == 0``: saturation undefined, colorsys returns S = 0); there the value is
colorsys's and the gradient of the undefined component is 0, through the
double-where pattern with ``_numerics.safe_div`` as the inner guard. Two tiny
deliberate differences from colorsys: a hue that rounds up to 1.0 (colorsys
gives ``(-1e-17) % 1.0 == 1.0``) is returned as 0.0, keeping H in [0, 1); and
channel differences below ``sqrt(tiny)`` (1e-19 in float32) count as grey.

Neighbours: ``_numerics.py`` holds the safe maths used here. Colour sits with
the numerics at the bottom of the import order (DESIGN.md): everything above may
import this module, and it imports nothing else of diffshade.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from ._numerics import safe_div, tiny

__all__ = [
    "luminance",
    "rgb_to_yuv",
    "yuv_to_rgb",
    "rgb_to_yiq",
    "yiq_to_rgb",
    "rgb_to_hsv",
    "hsv_to_rgb",
]

# BT.601 luma weights. Some lecture notes print 0.229 for the red weight: that is
# a typo (0.229 + 0.587 + 0.114 = 0.93, so white would map to Y = 0.93 and every
# grey would pick up chroma).
KR, KG, KB = 0.299, 0.587, 0.114
U_MAX, V_MAX = 0.436, 0.615  # PAL chroma extents: |U| <= 0.436, |V| <= 0.615
IQ_ANGLE_DEG = 33.0  # NTSC I/Q axes are the V/U axes turned by 33 degrees


def _linear_models():
    """Forward and inverse matrices (float64), derived from the luma weights."""
    e_r, e_b = np.eye(3)[0], np.eye(3)[2]
    y = np.array([KR, KG, KB])
    u = U_MAX / (1.0 - KB) * (e_b - y)
    v = V_MAX / (1.0 - KR) * (e_r - y)
    c, s = np.cos(np.deg2rad(IQ_ANGLE_DEG)), np.sin(np.deg2rad(IQ_ANGLE_DEG))
    i = c * v - s * u
    q = s * v + c * u
    yuv = np.stack([y, u, v])
    yiq = np.stack([y, i, q])
    return yuv, np.linalg.inv(yuv), yiq, np.linalg.inv(yiq)


_RGB_TO_YUV, _YUV_TO_RGB, _RGB_TO_YIQ, _YIQ_TO_RGB = _linear_models()


def _as_colour(x, name):
    """``jnp.asarray(x)``, checked to be ``(..., 3)``; non-float input becomes float."""
    x = jnp.asarray(x)
    if x.ndim == 0 or x.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (..., 3), got shape {tuple(x.shape)}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _apply(matrix, x):
    # HIGHEST: on GPUs/TPUs a default-precision float32 matmul may run in
    # TF32/bfloat16 (~1e-3), which would break the exact round trips.
    m = jnp.asarray(matrix.T, dtype=x.dtype)
    return jnp.matmul(x, m, precision=jax.lax.Precision.HIGHEST)


def luminance(rgb):
    """BT.601 luma ``Y = 0.299 R + 0.587 G + 0.114 B``.

    Args:
        rgb: ``(..., 3)`` linear RGB.

    Returns:
        ``(...)`` array, the Y channel of ``rgb_to_yuv`` / ``rgb_to_yiq``.
    """
    rgb = _as_colour(rgb, "rgb")
    return _apply(_RGB_TO_YUV[:1], rgb)[..., 0]


def rgb_to_yuv(rgb):
    """RGB -> YUV (PAL, BT.601): ``U = 0.436 (B-Y)/(1-Kb)``, ``V = 0.615 (R-Y)/(1-Kr)``.

    Args:
        rgb: ``(..., 3)``, values in [0, 1].

    Returns:
        ``(..., 3)`` YUV with Y in [0, 1], |U| <= 0.436, |V| <= 0.615; greys have
        U = V = 0.
    """
    return _apply(_RGB_TO_YUV, _as_colour(rgb, "rgb"))


def yuv_to_rgb(yuv):
    """YUV (PAL) -> RGB, the exact inverse of `rgb_to_yuv` (no clipping).

    Args:
        yuv: ``(..., 3)``.

    Returns:
        ``(..., 3)`` RGB; in [0, 1] for YUV that came from RGB in [0, 1].
    """
    return _apply(_YUV_TO_RGB, _as_colour(yuv, "yuv"))


def rgb_to_yiq(rgb):
    """RGB -> YIQ (NTSC): Y as BT.601, (I, Q) = the PAL (V, U) turned by 33 degrees.

    Args:
        rgb: ``(..., 3)``, values in [0, 1].

    Returns:
        ``(..., 3)`` YIQ with |I| <= 0.596, |Q| <= 0.523; greys have I = Q = 0.
        Agrees with ``colorsys.rgb_to_yiq`` to 0.004 (it rounds the constants).
    """
    return _apply(_RGB_TO_YIQ, _as_colour(rgb, "rgb"))


def yiq_to_rgb(yiq):
    """YIQ (NTSC) -> RGB, the exact inverse of `rgb_to_yiq` (no clipping).

    Args:
        yiq: ``(..., 3)``.

    Returns:
        ``(..., 3)`` RGB; in [0, 1] for YIQ that came from RGB in [0, 1].
    """
    return _apply(_YIQ_TO_RGB, _as_colour(yiq, "yiq"))


def _grey_threshold(x):
    # Below sqrt(tiny) a channel difference is treated as zero, as in
    # `safe_normalize`: it keeps 1/eps^2 finite, so the discarded branch of each
    # `safe_div` has a finite (hence zero after the mask) gradient.
    return tiny(x) ** 0.5


def rgb_to_hsv(rgb):
    """RGB -> HSV, as ``colorsys.rgb_to_hsv`` (hexcone), vectorised.

    ``V = max``, ``S = (max - min) / max``, and the hue is the position on the
    hexagon, ``H = (k + (a - b) / (max - min)) / 6 mod 1`` with ``k = 0, 2, 4`` and
    ``(a, b) = (G, B), (B, R), (R, G)`` for a red, green or blue maximum. Greys
    give H = 0, black S = 0, both with zero gradient in the undefined component.

    Args:
        rgb: ``(..., 3)``, values in [0, 1].

    Returns:
        ``(..., 3)`` HSV, H in [0, 1), S and V in [0, 1].
    """
    rgb = _as_colour(rgb, "rgb")
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    eps = _grey_threshold(rgb)
    v = jnp.max(rgb, axis=-1)
    chroma = v - jnp.min(rgb, axis=-1)

    s = jnp.where(v > eps, safe_div(chroma, v, eps), 0.0)

    red_max = r == v
    green_max = ~red_max & (g == v)
    diff = jnp.where(red_max, g - b, jnp.where(green_max, b - r, r - g))
    sector = jnp.where(red_max, 0.0, jnp.where(green_max, 2.0, 4.0))
    h = jnp.mod((sector + safe_div(diff, chroma, eps)) / 6.0, 1.0)
    h = jnp.where(h < 1.0, h, 0.0)  # a tiny negative hue mod 1 rounds to 1.0
    h = jnp.where(chroma > eps, h, 0.0)
    return jnp.stack([h, s, v], axis=-1)


def hsv_to_rgb(hsv):
    """HSV -> RGB, as ``colorsys.hsv_to_rgb``; the inverse of `rgb_to_hsv`.

    The hue picks one of six sectors ``i = floor(6 H) mod 6`` with fraction
    ``f = 6 H - floor(6 H)``; the channels are ``V``, ``p = V (1 - S)``,
    ``q = V (1 - S f)`` and ``t = V (1 - S (1 - f))`` in the sector's order.
    The map is continuous in H and periodic (H = 1 is H = 0). Exact inverse of
    `rgb_to_hsv` wherever S > 0 and V > 0 (elsewhere the hue, or the hue and
    saturation, carry no information).

    Args:
        hsv: ``(..., 3)``, H in [0, 1), S and V in [0, 1].

    Returns:
        ``(..., 3)`` RGB in [0, 1].
    """
    hsv = _as_colour(hsv, "hsv")
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    h6 = 6.0 * h
    whole = jnp.floor(h6)
    f = h6 - whole
    i = jnp.mod(whole, 6.0).astype(jnp.int32)
    p = v * (1.0 - s)
    q = v * (1.0 - s * f)
    t = v * (1.0 - s * (1.0 - f))
    sectors = [i == k for k in range(5)]  # sector 5 is the default
    r = jnp.select(sectors, [v, q, p, p, t], v)
    g = jnp.select(sectors, [t, v, v, q, p], p)
    b = jnp.select(sectors, [p, p, t, v, v], q)
    return jnp.stack([r, g, b], axis=-1)
