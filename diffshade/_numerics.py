"""Gradient-safe elementary maths: every singular operation in diffshade lives here.

Each helper is finite in value *and* gradient at its singular point, using the
"double where" pattern: the unsafe branch is fed a harmless placeholder where it
would be singular, so its (discarded) derivative is never NaN or inf. Elsewhere
each function equals the plain expression exactly, so gradients match finite
differences. `tests/test_numerics.py` checks every helper at its singular point
(`tests/test_optics.py` the optics kernels).

Optics conventions (``reflect``, ``refract``, ``fresnel_dielectric``): directions
are unit vectors over a trailing axis of 3; the incident direction ``d`` points
*toward* the surface, the normal ``n`` points to the incident side (``d . n <= 0``),
so ``cos_i = -d . n >= 0``; ``eta = n_incident / n_transmitted`` (air to glass
1 / 1.5, glass to air 1.5). The caller orients ``n`` and picks ``eta`` for the
side the ray comes from.

Neighbours: everything else imports from here; nothing here imports diffshade.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = [
    "dot3",
    "tiny",
    "safe_sqrt",
    "safe_norm",
    "safe_normalize",
    "safe_div",
    "safe_pow",
    "safe_acos",
    "clamped_dot",
    "clamp_min",
    "cross3",
    "angle_over_sin",
    "reflect",
    "refract",
    "total_internal_reflection",
    "fresnel_dielectric",
    "fresnel_dielectric_sp",
    "MIN_LIGHT_DISTANCE",
]

#: Distances from a point or spot light to a shaded point are clamped to at least
#: this (in scene units) before the attenuation ``1 / (c + l d + q d^2)`` is
#: evaluated, so a light *at* the surface (d -> 0, c = 0) gives a large but finite
#: value. 1e-4 is far below any scene scale diffshade is used at (unit spheres,
#: rooms of a few units) yet keeps 1/d^2 <= 1e8, well inside float32.
MIN_LIGHT_DISTANCE = 1e-4


def _float_dtype(x):
    """``x``'s floating dtype; JAX's default float for integers and Python numbers."""
    dt = jnp.asarray(x).dtype
    return dt if jnp.issubdtype(dt, jnp.floating) else jnp.result_type(float)


def tiny(x):
    """Smallest positive normal number of ``x``'s floating dtype."""
    return jnp.finfo(_float_dtype(x)).tiny


def dot3(a, b):
    """``a . b`` over a trailing axis of length 3, written out as three products.

    Not singular, but here because every cosine goes through it: XLA's CPU
    back-end runs a length-3 reduction (``jnp.sum(a * b, -1)``, ``jnp.dot`` under
    ``vmap``) 3-5x slower than the written-out sum; with reductions the shading
    stage was 3.2x a bare expression, with ``dot3`` 1.6x (docs/benchmarks.md).
    """
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1] + a[..., 2] * b[..., 2]


def _sum_sq(v, axis, keepdims):
    if v.shape[axis] == 3 and axis in (-1, v.ndim - 1):
        sq = dot3(v, v)
        return sq[..., None] if keepdims else sq
    return jnp.sum(v * v, axis=axis, keepdims=keepdims)


def safe_sqrt(x):
    """``sqrt(max(x, 0))`` with a finite gradient (0) at and below 0.

    d/dx sqrt(x) = 1 / (2 sqrt x) is infinite at 0; the placeholder 1 keeps the
    discarded branch finite.
    """
    x = jnp.asarray(x)
    ok = x > 0
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, x, 1.0)), 0.0)


def safe_norm(v, axis=-1, keepdims=False):
    """Euclidean norm along ``axis``; value and gradient 0 for a zero vector."""
    return safe_sqrt(_sum_sq(jnp.asarray(v), axis, keepdims))


def safe_normalize(v, axis=-1):
    """``v / |v|``, or the zero vector where ``|v|`` is 0 (or below ``tiny``).

    A zero-length normal or light vector has no direction; returning zero makes
    every cosine built from it 0, so such a point receives only ambient light,
    instead of NaN spreading through an image and its gradient.
    """
    v = jnp.asarray(v)
    sq = _sum_sq(v, axis, True)
    # |v|^2 > tiny^0.6 (~2e-23 in f32, 3e-185 in f64) keeps 1/|v| *and* the
    # derivative of 1/sqrt(|v|^2), which goes as |v|^-3, finite.
    ok = sq > tiny(v) ** 0.6
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return v * inv


def safe_div(a, b, eps=None):
    """``a / b`` with ``|b|`` raised to at least ``eps`` (sign kept, 0 -> +eps).

    ``eps`` defaults to ``tiny ** 0.4`` (~1e-15 in float32, ~1e-123 in float64),
    small enough never to matter for a meaningful denominator and large enough
    that ``a / eps`` and its derivative ``a / eps^2`` stay finite. The gradient
    w.r.t. ``b`` is 0 where the clamp is active.
    """
    b = jnp.asarray(b, dtype=_float_dtype(b))
    eps = tiny(b) ** 0.4 if eps is None else eps
    small = jnp.abs(b) < eps
    return a / jnp.where(small, jnp.where(b < 0, -eps, eps), b)


def safe_pow(x, n):
    """``x ** n`` for ``x >= 0``, ``n >= 1`` (a Phong ``cos^n`` with fitted ``n``).

    ``d/dn x^n = x^n log x`` is ``0 * -inf = NaN`` at ``x = 0`` and
    ``d/dx x^n = n x^(n-1)`` is NaN for ``x < 0``; below ``tiny`` the value is 0
    and both gradients are 0 (for n = 1 the true d/dx is 1 there, but the jump is
    below ``tiny``). Negative ``x`` (a cosine behind the surface) gives 0.
    Implemented with ``jnp.power`` so that a compiled renderer that needs no
    specular term is visibly free of ``pow`` in its jaxpr.
    """
    x = jnp.asarray(x)
    ok = x > tiny(x)
    return jnp.where(ok, jnp.power(jnp.where(ok, x, 1.0), n), 0.0)


def safe_acos(x):
    """``arccos`` of ``x`` clipped to ``[-1, 1]``, with a finite gradient at +-1.

    d/dx acos x = -1/sqrt(1 - x^2) is infinite at |x| = 1; the argument is kept a
    hair inside so the gradient is large but finite (it is only used for spot
    light angles, where |x| = 1 means exactly on the axis).
    """
    x = jnp.asarray(x, dtype=_float_dtype(x))
    lim = 1.0 - jnp.finfo(x.dtype).eps
    return jnp.arccos(jnp.clip(x, -lim, lim))


def clamped_dot(a, b, axis=-1):
    """``max(a . b, 0)``: a cosine that is 0 when the light is below the horizon.

    At exactly 0 JAX's ``maximum`` takes the average of the two one-sided
    slopes, which is also what a central difference gives.
    """
    if jnp.shape(a)[axis] == 3 and axis == -1:
        return jnp.maximum(dot3(a, b), 0.0)
    return jnp.maximum(jnp.sum(a * b, axis=axis), 0.0)


def clamp_min(x, lo):
    """``max(x, lo)``; named so that every clamp in diffshade is greppable here."""
    return jnp.maximum(x, lo)


def cross3(a, b):
    """``a x b`` over a trailing axis of length 3, written out (see ``dot3`` for why)."""
    return jnp.stack(
        [
            a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
            a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
            a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0],
        ],
        axis=-1,
    )


#: Below ``s < ANGLE_SERIES_REL * c`` ``angle_over_sin`` uses its Taylor series.
#: At 1e-3 the first omitted term, ``(s/c)^6 / 7``, is ~1e-19 relative, while the
#: direct quotient's derivative, a difference of two terms ~1/s^2, loses only
#: ~eps (c/s)^2 <= 1e-10 relative just above the switch.
ANGLE_SERIES_REL = 1e-3


def angle_over_sin(s, c):
    """``atan2(s, c) / s`` for ``s >= 0``: the angle between two vectors over its sine's measure.

    With ``s = |a x b|`` and ``c = a . b`` this is ``gamma / |a x b|``, the weight
    that turns ``a x b`` into ``gamma * normalize(a x b)``: each edge term of
    Lambert's polygon formula (_lambert.py). It is singular where ``s = 0``:

    - ``c > 0`` (parallel edge vectors, a zero-length edge): the limit ``1 / c`` is
      finite; for ``s < ANGLE_SERIES_REL c`` the series
      ``(1 - (s/c)^2 / 3 + (s/c)^4 / 5) / c`` replaces the quotient, whose
      gradient would cancel catastrophically.
    - ``c <= 0`` (antiparallel: the point lies on the edge's line between its
      ends, or a zero vector): ``gamma -> pi`` and the direction of ``a x b`` is
      undefined, so the edge's contribution is undefined; this returns 0 where
      ``s < sqrt(eps) |c|`` (value and gradient finite), which drops that one
      edge: nearer, the direction of ``a x b`` is rounding noise. Above that
      the quotient is well conditioned (``gamma`` near ``pi``, not a difference
      of near-equal terms) and is used as it is: a point 1e-4 from a polygon's
      edge keeps that edge, whose term is most of the polygon's (a switch at
      ``s < 1e-3 |c|`` for both signs of ``c`` once dropped it).
    """
    s = jnp.asarray(s)
    c = jnp.asarray(c, dtype=s.dtype)
    series = (c > 0) & (s < ANGLE_SERIES_REL * c)
    antiparallel = (c <= 0) & (s < jnp.sqrt(jnp.finfo(s.dtype).eps) * jnp.abs(c))
    near_zero = series | antiparallel | (s <= tiny(s) ** 0.25)
    direct = jnp.arctan2(jnp.where(near_zero, 1.0, s), jnp.where(near_zero, 1.0, c)) / jnp.where(near_zero, 1.0, s)
    c_safe = jnp.where(series & (c > 0), c, 1.0)
    x2 = (s / c_safe) ** 2
    taylor = (1.0 - x2 / 3.0 + x2 * x2 / 5.0) / c_safe
    return jnp.where(near_zero, jnp.where(series & (c > 0), taylor, 0.0), direct)


def safe_unit3(x, y, z):
    """``(x, y, z) / |(x, y, z)|`` for a vector given as three component arrays; zero where ``|v|`` is 0.

    The component-wise twin of ``safe_normalize`` (same threshold ``|v|^2 >
    tiny^0.6``, same zero vector below it, finite gradient there), for kernels
    that keep x, y and z in separate arrays because XLA's CPU back-end runs
    them several times faster than a trailing axis of 3 (radiosity's
    point-to-polygon form factors: 1.6e6 against 1.2e7 pairs/s measured).
    """
    x, y, z = jnp.asarray(x), jnp.asarray(y), jnp.asarray(z)
    sq = x * x + y * y + z * z
    ok = sq > tiny(sq) ** 0.6
    inv = jnp.where(ok, 1.0 / jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
    return x * inv, y * inv, z * inv


__all__ += ["safe_unit3"]


def reflect(d, n):
    """Mirror direction ``d - 2 (d . n) n`` of incident direction ``d`` about unit normal ``n``, shapes ``(..., 3)``.

    Not singular; here with ``refract`` so that the optics conventions (module
    docstring) are in one place. The result leaves the surface: ``r . n = -d . n``.
    """
    return d - 2.0 * dot3(d, n)[..., None] * n


def _cos_transmitted(cos_i, eta):
    """``(cos_t, tir)``: Snell's ``cos_t = sqrt(1 - eta^2 (1 - cos_i^2))``, and ``cos_t^2 < 0``.

    The square root's derivative is infinite at the critical angle
    (``cos_t^2 = 0``) and its argument negative beyond it (total internal
    reflection): ``safe_sqrt`` gives ``cos_t = 0`` with gradient 0 there, so a
    branch that uses ``cos_t`` and is then discarded by a ``where`` stays finite.
    The argument is written ``(1 - eta)(1 + eta) + (eta cos_i)^2``: the same
    number, but at ``eta = 1`` it is exactly ``cos_i^2``, so ``cos_t = cos_i``
    (an index-matched interface is no interface, to the last bit), where
    ``1 - (1 - cos_i^2)`` would lose ``eps / cos_i^2`` of it near grazing.
    """
    k = (1.0 - eta) * (1.0 + eta) + (eta * cos_i) ** 2
    return safe_sqrt(k), k < 0


def total_internal_reflection(cos_i, eta):
    """Whether light at ``cos_i`` from a medium ``eta = n_i / n_t`` times denser is totally reflected: bool.

    ``cos_t^2 < 0`` as ``refract`` and ``fresnel_dielectric_sp`` decide it, so
    the three agree at the critical angle to the last bit (there: False).
    """
    cos_i = jnp.asarray(cos_i, dtype=_float_dtype(cos_i))
    return _cos_transmitted(cos_i, jnp.asarray(eta, dtype=cos_i.dtype))[1]


def refract(d, n, eta):
    """Snell refraction ``(t, tir)`` of unit ``d`` through unit ``n`` (module docstring's conventions).

    ``t = eta d + (eta cos_i - cos_t) n`` with ``cos_i = -d . n`` and
    ``cos_t^2 = 1 - eta^2 (1 - cos_i^2)``: the unit transmitted direction, on the
    far side (``t . n = -cos_t``), in the plane of ``d`` and ``n``, with
    ``sin_t = eta sin_i``. Singular set and what is returned there:

    - ``cos_t^2 < 0``, total internal reflection: ``t = 0``, ``tir`` True, and
      the gradient of ``t`` is 0.
    - ``cos_t^2 = 0``, exactly the critical angle: ``tir`` False and ``t`` the
      grazing direction ``eta (d + cos_i n)``; the true derivative is infinite
      on the transmitting side, the one returned is that of ``cos_t = 0`` held
      fixed (finite). Index-matched grazing (``eta = 1``, ``cos_i = 0``) is this
      case, and gives ``t = d``.

    Elsewhere ``t`` is the plain formula. Arguments: ``d``, ``n`` ``(..., 3)``,
    ``eta`` broadcasting against ``(...)``; returns ``t`` ``(..., 3)`` and
    ``tir`` ``(...)`` bool.
    """
    cos_i = -dot3(d, n)
    eta = jnp.asarray(eta, dtype=cos_i.dtype)
    cos_t, tir = _cos_transmitted(cos_i, eta)
    t = eta[..., None] * d + (eta * cos_i - cos_t)[..., None] * n
    # one where suffices: the discarded t is finite, safe_sqrt saw to that
    return jnp.where(tir[..., None], 0.0, t), tir


def fresnel_dielectric_sp(cos_i, eta):
    """``(R_s, R_p)``: the exact dielectric Fresnel reflectances of s- and p-polarised light.

    ``R_s = ((eta cos_i - cos_t) / (eta cos_i + cos_t))^2`` and
    ``R_p = ((cos_i - eta cos_t) / (cos_i + eta cos_t))^2``, with
    ``eta = n_i / n_t``, ``cos_i`` in ``[0, 1]`` and ``cos_t`` from Snell's law
    (as in ``refract``). Singular set and what is returned there:

    - total internal reflection (``cos_t^2 < 0``): 1 and 1, gradient 0. At
      exactly the critical angle (``cos_t = 0``) the formula gives 1 as well, so
      the value is continuous; its derivative is infinite on the transmitting
      side and the one returned is that of ``cos_t = 0`` held fixed (finite).
    - grazing incidence ``cos_i = 0``: 1 and 1 for ``eta != 1`` (the formula;
      smooth in ``cos_i`` for ``eta < 1``, total internal reflection for
      ``eta > 1``).
    - ``cos_i = 0`` with ``eta = 1`` exactly: both quotients are ``0 / 0`` and the
      limit depends on the path (1 along ``cos_i = 0``, 0 along ``eta = 1``).
      This returns 0 and 0, gradient 0: an index-matched interface is no
      interface at every angle, as ``refract`` then transmits ``t = d``.

    ``cos_i`` and ``eta`` broadcast; returns two arrays of their shape.
    """
    cos_i = jnp.asarray(cos_i, dtype=_float_dtype(cos_i))
    eta = jnp.asarray(eta, dtype=cos_i.dtype)
    cos_t, tir = _cos_transmitted(cos_i, eta)
    # Both denominators vanish only where cos_i = cos_t = 0: grazing, eta >= 1.
    ok = eta * cos_i + cos_t > 0

    def quotient_sq(a, b):
        r = (a - b) / jnp.where(ok, a + b, 1.0)
        return jnp.where(tir, 1.0, jnp.where(ok, r * r, 0.0))

    return quotient_sq(eta * cos_i, cos_t), quotient_sq(cos_i, eta * cos_t)


def fresnel_dielectric(cos_i, eta):
    """Unpolarised dielectric Fresnel reflectance ``F = (R_s + R_p) / 2`` (``fresnel_dielectric_sp``).

    1 under total internal reflection and at grazing incidence (``eta != 1``),
    0 at every angle for ``eta = 1`` (grazing included, a choice:
    ``fresnel_dielectric_sp``); 1 - F is what ``refract``'s ``t`` carries.
    """
    r_s, r_p = fresnel_dielectric_sp(cos_i, eta)
    return 0.5 * (r_s + r_p)
