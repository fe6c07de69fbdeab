"""Texture parametrisations: surface points ``p`` (``(..., 3)``, the object's local frame) to ``uv`` (``(..., 2)``).

Each map is the one a Mitsuba 3 shape uses where Mitsuba has one (checked with
Mitsuba 3.9.1 in ``tests/test_textures.py``):

- ``sphere_uv``: Mitsuba's ``sphere`` (src/shapes/sphere.cpp). With
  ``theta = acos(z / |p|)`` the polar angle from +z and
  ``phi = atan2(y, x)`` moved to ``[0, 2 pi)``, ``u = phi / (2 pi)`` and
  ``v = theta / pi``: ``v = 0`` at the north pole (0, 0, 1), ``v = 1`` at
  the south pole, ``u = 0`` along +x, ``u = 1/4`` along +y.
- ``cylindrical_uv`` with its defaults: Mitsuba's ``cylinder``
  (src/shapes/cylinder.cpp): ``u = phi / (2 pi)``, ``v = z`` (length 1).
- ``planar_uv(p, (-1, -1, 0), (2, 0, 0), (0, 2, 0))``: Mitsuba's
  ``rectangle`` (``u = (x + 1) / 2``, ``v = (y + 1) / 2``).

``ellipsoid_point`` is the seed's parametrisation, kept literally::

    x = R_x cos(2 pi u) sin(v - pi/2)
    y = R_y sin(2 pi u) sin(v - pi/2)
    z = R_z cos(v - pi/2)

``v`` is an angle (radians) and ``v - pi/2`` is the polar angle from +z, so
``u`` in ``[0, 1)`` and ``v`` in ``[pi/2, 3 pi/2]`` cover the ellipsoid exactly
once (``v = pi/2`` the north pole, ``v = 3 pi/2`` the south pole). With unit
radii it is Mitsuba's sphere: ``u_mitsuba = u`` and ``v_mitsuba = v / pi - 1/2``.
(``v`` in ``[-pi/2, pi/2]``, the latitude, would cover it once too, but with
``sin(v - pi/2) <= 0`` every point turned half a turn about z: ``u`` off by 1/2.)
``ellipsoid_uv`` is its inverse onto those ranges.

The angles are singular on the axis: at a pole ``phi`` is undefined and
``theta``'s derivative is direction-dependent; at ``p = 0`` both are. There
``_safe_atan2`` gives angle 0 with gradient 0 (Mitsuba's ``atan2(0, 0) = 0``
too, so ``u = 0`` at the poles) and ``safe_norm`` gives the distance from the
axis gradient 0, so values and gradients stay finite everywhere.

Neighbours: ``_bitmap.py`` and ``_procedural.py`` take the ``uv`` made here;
``_numerics.py`` holds the shared safe maths.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import dot3, safe_norm, tiny
from ..scene import concrete

__all__ = ["sphere_uv", "ellipsoid_point", "ellipsoid_uv", "planar_uv", "cylindrical_uv", "transform_uv"]


def _points(x, name: str, dims: tuple, where: str):
    """``jnp.asarray(x)`` as floats, checked to have a trailing axis of one of ``dims``."""
    x = jnp.asarray(x)
    if x.ndim == 0 or x.shape[-1] not in dims:
        want = " or ".join(f"(..., {d})" for d in dims)
        raise ValueError(f"{where}: {name} must have shape {want}, got shape {tuple(x.shape)}")
    if not jnp.issubdtype(x.dtype, jnp.floating):
        x = x.astype(jnp.result_type(float))
    return x


def _safe_atan2(y, x):
    """``atan2(y, x)``, with value and gradient 0 where ``x^2 + y^2 <= tiny`` (the angle is undefined there).

    Double ``where``: the discarded branch sees ``atan2(0, 1)``, whose
    derivative ``(-y, x) / (x^2 + y^2)`` is finite. Above the threshold the
    derivative is at most ``1 / sqrt(tiny)`` (1e19 in float32): large, finite.
    """
    ok = x * x + y * y > tiny(x)
    return jnp.where(ok, jnp.arctan2(jnp.where(ok, y, 0.0), jnp.where(ok, x, 1.0)), 0.0)


def _azimuth(x, y):
    """``atan2(y, x) / (2 pi)`` moved to ``[0, 1)`` as Mitsuba does (``phi < 0``: ``+ 2 pi``)."""
    phi = _safe_atan2(y, x)
    return jnp.where(phi < 0, phi + 2.0 * math.pi, phi) / (2.0 * math.pi)


def _polar(x, y, z):
    """Polar angle from +z, ``atan2(sqrt(x^2 + y^2), z)`` in ``[0, pi]`` (``acos(z / |p|)`` without its ill-conditioning)."""
    rho = safe_norm(jnp.stack([x, y], axis=-1))
    return _safe_atan2(rho, z)


def sphere_uv(p):
    """Mitsuba 3's sphere parametrisation: ``u = phi / (2 pi)`` in ``[0, 1)``, ``v = theta / pi`` in ``[0, 1]``.

    ``theta`` is the angle from +z and ``phi = atan2(y, x)`` (module docstring);
    only the direction of ``p`` matters, so any radius works. At the poles
    ``u = 0``; at ``p = 0``, ``(0, 0)``; gradients are finite everywhere (zero
    where the angles are undefined).

    Args:
        p: ``(..., 3)`` points in the sphere's local frame (centre at 0).

    Returns:
        ``(..., 2)`` uv.
    """
    return _sphere_uv(_points(p, "p", (3,), "sphere_uv"))


# The cores are jitted, as the repository's kernels are: one program per shape instead of
# dozens of small operations dispatched (and, for each new shape, compiled) one by one.
@jax.jit
def _sphere_uv(p):
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    return jnp.stack([_azimuth(x, y), _polar(x, y, z) / math.pi], axis=-1)


def _radii(radii, where: str):
    r = jnp.asarray(radii)
    if r.shape != (3,):
        raise ValueError(f"{where}: radii must have shape (3,), got shape {tuple(r.shape)}")
    if not jnp.issubdtype(r.dtype, jnp.floating):
        r = r.astype(jnp.result_type(float))
    c = concrete(r)
    if c is not None and not (np.all(np.isfinite(c)) and np.all(c > 0)):
        raise ValueError(f"{where}: radii must be finite numbers > 0, got {c.tolist()}")
    return r


def ellipsoid_point(u, v, radii=(1.0, 1.0, 1.0)):
    """The seed's ellipsoid: ``(R_x cos(2 pi u) sin(v - pi/2), R_y sin(2 pi u) sin(v - pi/2), R_z cos(v - pi/2))``.

    ``u`` in ``[0, 1)`` and ``v`` in ``[pi/2, 3 pi/2]`` (radians) cover the
    ellipsoid once; see the module docstring for why, and for the relation to
    Mitsuba's sphere uv.

    Args:
        u, v: arrays broadcasting against each other, shape ``(...)``.
        radii: ``(3,)`` semi-axes ``(R_x, R_y, R_z)``, each > 0.

    Returns:
        ``(..., 3)`` points on the ellipsoid.
    """
    r = _radii(radii, "ellipsoid_point")
    return _ellipsoid_point(jnp.asarray(u, dtype=r.dtype), jnp.asarray(v, dtype=r.dtype), r)


@jax.jit
def _ellipsoid_point(u, v, r):
    s = jnp.sin(v - 0.5 * math.pi)
    return jnp.stack(
        [r[0] * jnp.cos(2.0 * math.pi * u) * s, r[1] * jnp.sin(2.0 * math.pi * u) * s, r[2] * jnp.cos(v - 0.5 * math.pi)],
        axis=-1,
    )


def ellipsoid_uv(p, radii=(1.0, 1.0, 1.0)):
    """The inverse of ``ellipsoid_point``: ``(u, v)`` with ``u`` in ``[0, 1)``, ``v`` in ``[pi/2, 3 pi/2]``.

    ``p / radii`` is a direction on the unit sphere, so ``u`` is its
    ``sphere_uv`` u and ``v = pi/2 + theta`` with ``theta`` its polar angle.
    Points off the ellipsoid map to the uv of their radial projection onto it.
    Finite gradients at the poles and at 0, as ``sphere_uv``.

    Args:
        p: ``(..., 3)`` points in the ellipsoid's local frame.
        radii: ``(3,)`` semi-axes, each > 0.

    Returns:
        ``(..., 2)``: ``u`` and ``v`` (radians).
    """
    p = _points(p, "p", (3,), "ellipsoid_uv")
    return _ellipsoid_uv(p, _radii(radii, "ellipsoid_uv").astype(p.dtype))


@jax.jit
def _ellipsoid_uv(p, r):
    q = p / r
    x, y, z = q[..., 0], q[..., 1], q[..., 2]
    return jnp.stack([_azimuth(x, y), 0.5 * math.pi + _polar(x, y, z)], axis=-1)


def planar_uv(p, origin=(0.0, 0.0, 0.0), axis_u=(1.0, 0.0, 0.0), axis_v=(0.0, 1.0, 0.0)):
    """Planar projection: the ``(u, v)`` with ``p ~ origin + u axis_u + v axis_v``.

    The axes need be neither unit nor orthogonal: ``(u, v)`` solves the normal
    equations ``G (u, v) = ((p - o) . a_u, (p - o) . a_v)`` with the Gram matrix
    ``G`` of the two axes, so ``planar_uv(o + u a_u + v a_v) = (u, v)`` exactly
    and a point off the plane gets the uv of its orthogonal projection onto it.
    An axis of length L makes one period of u span L scene units.

    Args:
        p: ``(..., 3)`` points.
        origin, axis_u, axis_v: ``(3,)`` each; the axes must not be parallel.

    Returns:
        ``(..., 2)`` uv.
    """
    p = _points(p, "p", (3,), "planar_uv")
    o, a, b = (
        _points(x, name, (3,), "planar_uv").astype(p.dtype)
        for x, name in ((origin, "origin"), (axis_u, "axis_u"), (axis_v, "axis_v"))
    )
    ca, cb = concrete(a), concrete(b)
    if ca is not None and cb is not None and not np.linalg.norm(np.cross(ca, cb)) > 1e-6 * np.linalg.norm(ca) * np.linalg.norm(cb):
        raise ValueError(f"planar_uv: axis_u and axis_v must span a plane, got {ca.tolist()} and {cb.tolist()}")
    return _planar_uv(p, o, a, b)


@jax.jit
def _planar_uv(p, o, a, b):
    aa, ab, bb = dot3(a, a), dot3(a, b), dot3(b, b)
    det = aa * bb - ab * ab
    d = p - o
    pu, pv = dot3(d, a), dot3(d, b)
    return jnp.stack([(bb * pu - ab * pv) / det, (aa * pv - ab * pu) / det], axis=-1)


def _frame(axis, reference):
    """Orthonormal ``(e1, e2, e3)`` with ``e3`` along ``axis`` and ``e1`` toward ``reference`` (numpy, float64)."""
    a = np.asarray(axis, dtype=np.float64)
    if a.shape != (3,) or not np.all(np.isfinite(a)) or np.linalg.norm(a) == 0:
        raise ValueError(f"cylindrical_uv: axis must be a finite nonzero (3,) vector, got {a.tolist()}")
    e3 = a / np.linalg.norm(a)
    if reference is None:  # the coordinate axis least aligned with the cylinder's: +x for the default +z
        reference = np.eye(3)[int(np.argmin(np.abs(e3)))]
    r = np.asarray(reference, dtype=np.float64)
    if r.shape != (3,) or not np.all(np.isfinite(r)):
        raise ValueError(f"cylindrical_uv: reference must be a finite (3,) vector, got {r.tolist()}")
    r = r - np.dot(r, e3) * e3
    if np.linalg.norm(r) <= 1e-12 * max(np.linalg.norm(reference), 1.0):
        raise ValueError(f"cylindrical_uv: reference must not be parallel to axis, got {np.asarray(reference).tolist()}")
    e1 = r / np.linalg.norm(r)
    return e1, np.cross(e3, e1), e3


def cylindrical_uv(p, axis=(0.0, 0.0, 1.0), origin=(0.0, 0.0, 0.0), *, reference=None, length=1.0):
    """Cylindrical projection: ``u`` the angle about ``axis`` over ``2 pi``, in ``[0, 1)``; ``v`` the height over ``length``.

    With ``q = p - origin``, ``e3`` the unit axis, ``e1`` the unit part of
    ``reference`` across the axis (default: the coordinate axis least aligned
    with ``axis``, +x for +z) and ``e2 = e3 x e1``:
    ``u = atan2(q . e2, q . e1) / (2 pi)`` (moved to ``[0, 1)``) and
    ``v = (q . e3) / length``. The defaults are Mitsuba's ``cylinder``
    (``u = phi / (2 pi)``, ``v = z``). On the axis ``u = 0`` with gradient 0.

    Args:
        p: ``(..., 3)`` points.
        axis, reference: concrete ``(3,)`` vectors (configuration, not fitted).
        origin: ``(3,)``, a point on the axis where ``v = 0``.
        length: the height that ``v`` spans from 0 to 1, > 0.

    Returns:
        ``(..., 2)`` uv.
    """
    p = _points(p, "p", (3,), "cylindrical_uv")
    e1, e2, e3 = (jnp.asarray(e, dtype=p.dtype) for e in _frame(axis, reference))
    c = concrete(length)
    if c is not None and not (c.shape == () and np.isfinite(c) and c > 0):
        raise ValueError(f"cylindrical_uv: length must be a finite number > 0, got {length!r}")
    return _cylindrical_uv(p, _points(origin, "origin", (3,), "cylindrical_uv").astype(p.dtype), e1, e2, e3, length)


@jax.jit
def _cylindrical_uv(p, origin, e1, e2, e3, length):
    q = p - origin
    return jnp.stack([_azimuth(dot3(q, e1), dot3(q, e2)), dot3(q, e3) / length], axis=-1)


def transform_uv(uv, to_uv):
    """Mitsuba's ``to_uv``: ``uv' = A uv + t`` for a ``(3, 3)`` affine matrix ``[[A, t], [0, 1]]`` (or its ``(2, 3)`` top).

    As Mitsuba's ``transform_affine``, the last row of a ``(3, 3)`` matrix is
    ignored (no projective divide). Textures take ``uv`` already transformed:
    ``checkerboard(transform_uv(uv, m), ...)`` is Mitsuba's checkerboard with
    ``to_uv = m``.

    Args:
        uv: ``(..., 2)``.
        to_uv: ``(3, 3)`` or ``(2, 3)``.

    Returns:
        ``(..., 2)``.
    """
    uv = _points(uv, "uv", (2,), "transform_uv")
    m = jnp.asarray(to_uv, dtype=uv.dtype)
    if m.shape not in ((3, 3), (2, 3)):
        raise ValueError(f"transform_uv: to_uv must have shape (3, 3) or (2, 3), got {tuple(m.shape)}")
    return _transform_uv(uv, m)


@jax.jit
def _transform_uv(uv, m):
    return uv[..., 0:1] * m[:2, 0] + uv[..., 1:2] * m[:2, 1] + m[:2, 2]
