"""Lambert's contour formula: the projected solid angle of a convex polygon from a point, exactly.

    integral_A max(0, cos theta) cos theta' / r^2 dA = 1/2 sum_edges gamma_e N . unit(r_{e+1} x r_e)

(``r_e`` the vectors from the point to the corners, ``gamma_e`` the angle
between consecutive ones, ``N`` the receiving normal). The right-hand side is
the projected solid angle of the polygon, which equals the integral only for
the part above the receiver's tangent plane, so the polygon is first clipped
to that plane; and the polygon is one-sided: the value is 0 unless the point
is strictly in front of it. The integral is ``pi`` times the form factor from
a differential area at the point to the polygon.

One kernel for the two places that need it: area lights
(``shading.illumination.lambert_polygon``: the exact diffuse term) and
radiosity's form factors (``radiosity._form_factors``: ``point_to_polygon``
and the quadrature kernels over receivers).

Layout: points, normals and corners are component triples ``(x, y, z)`` of
arrays that broadcast against each other, not arrays with a trailing axis of
3: XLA's CPU back-end ran the form-factor kernel ~7x faster so (1.2e7 against
1.6e6 triangle pairs/s), and a caller holding ``(..., 3)`` arrays splits them
with ``components``.

Neighbours: ``_numerics.py`` (``angle_over_sin``, ``safe_unit3``: the singular
edge terms, finite in value and gradient at a corner or on an edge).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._numerics import angle_over_sin, safe_div, safe_sqrt, safe_unit3

__all__ = ["components", "projected_solid_angle", "PLANE_TOL"]

#: A point counts as in front of a polygon only when its height above the
#: polygon's plane exceeds ``PLANE_TOL (1 + |x|_1)`` (scene units): ~16 float32
#: ulps at unit scale. Nearer, the heights of the corners are rounding noise and
#: the value is 0, the limit of the projected solid angle of a polygon in the
#: receiver's own plane.
PLANE_TOL = 1e-6


def components(a):
    """``(a[..., 0], a[..., 1], a[..., 2])``: an array with a trailing axis of 3 as a component triple."""
    return tuple(a[..., c] for c in range(3))


def _dot(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]


def _sub(a, b):
    return tuple(a[c] - b[c] for c in range(3))


def _edge_term(a, b, n):
    """``gamma n . unit(b x a)`` for the edge seen from the origin as ``a -> b`` (component triples)."""
    ax, ay, az = safe_unit3(*a)
    bx, by, bz = safe_unit3(*b)
    cx, cy, cz = by * az - bz * ay, bz * ax - bx * az, bx * ay - by * ax  # b_hat x a_hat
    s = safe_sqrt(cx * cx + cy * cy + cz * cz)  # sin gamma
    c = ax * bx + ay * by + az * bz  # cos gamma
    # gamma / sin gamma turns b_hat x a_hat into gamma unit(b x a); singular at s = 0
    return angle_over_sin(s, c) * (cx * n[0] + cy * n[1] + cz * n[2])


def _twice_area_vector(corners):
    """Twice the vector area of a polygon (component triples): its fan's edge cross products, relative to corner 0.

    It points to the side the polygon is counter-clockwise from; relative to
    corner 0 (for a triangle ``(v1 - v0) x (v2 - v0)``), so that a polygon far
    from the origin loses no precision.
    """
    r = [_sub(v, corners[0]) for v in corners[1:]]
    total = (0.0, 0.0, 0.0)
    for a, b in zip(r[:-1], r[1:]):
        total = (total[0] + a[1] * b[2] - a[2] * b[1], total[1] + a[2] * b[0] - a[0] * b[2],
                 total[2] + a[0] * b[1] - a[1] * b[0])
    return total


def projected_solid_angle(x, n, corners, front=None):
    """``integral max(0, cos theta) cos theta' / r^2 dA`` from ``x`` over a one-sided convex polygon.

    The polygon is clipped to ``(y - x) . n >= 0`` (Sutherland-Hodgman against
    one plane, written edge by edge with masks so that it broadcasts and
    ``vmap``s): each edge keeps its part above the plane, possibly none, and
    one closing edge runs along the plane from where the boundary leaves to
    where it comes back (a convex polygon crosses a plane at most twice).

    Args:
        x: the receiving point(s), a component triple.
        n: their unit normal(s), a component triple (a zero normal gives 0).
        corners: the polygon's ``k >= 3`` corners, a sequence of component
            triples, counter-clockwise seen from its front.
        front: optional component triple along the polygon's front normal
            (any length); default twice its vector area, from the corners.

    Returns:
        The integral (``pi`` times the form factor from ``x`` to the polygon);
        0 unless ``x`` is in front of the polygon's plane by more than
        ``PLANE_TOL (1 + |x|_1)``.
    """
    k = len(corners)
    rel = [_sub(v, x) for v in corners]  # corners relative to the receiver
    h = [_dot(r, n) for r in rel]  # heights above the tangent plane
    up = [hk >= 0.0 for hk in h]
    total = 0.0
    q_exit, q_entry, leaves_any = (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), False
    for i in range(k):
        j = (i + 1) % k
        t = safe_div(h[i], h[i] - h[j])  # where edge i crosses the plane (used only where it does)
        q = tuple(rel[i][c] + t * (rel[j][c] - rel[i][c]) for c in range(3))
        start = tuple(jnp.where(up[i], rel[i][c], q[c]) for c in range(3))
        end = tuple(jnp.where(up[j], rel[j][c], q[c]) for c in range(3))
        total = total + jnp.where(up[i] | up[j], _edge_term(start, end, n), 0.0)
        leaves, enters = up[i] & ~up[j], ~up[i] & up[j]
        q_exit = tuple(q_exit[c] + jnp.where(leaves, q[c], 0.0) for c in range(3))
        q_entry = tuple(q_entry[c] + jnp.where(enters, q[c], 0.0) for c in range(3))
        leaves_any = leaves_any | leaves
    total = total + jnp.where(leaves_any, _edge_term(q_exit, q_entry, n), 0.0)
    normal = _twice_area_vector(corners) if front is None else front
    # strictly in front by more than rounding: a point on the polygon's own plane (a pixel on
    # the emitter itself) has all heights ~0, and the formula would read their signs' noise
    height = _dot(_sub(x, corners[0]), normal)
    scale = safe_sqrt(_dot(normal, normal)) * (1.0 + jnp.abs(x[0]) + jnp.abs(x[1]) + jnp.abs(x[2]))
    in_front = height > PLANE_TOL * scale
    return jnp.where(in_front, 0.5 * total, 0.0)
