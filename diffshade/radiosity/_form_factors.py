"""Form factors: point-to-polygon exactly, patch-to-patch by adaptive quadrature, with visibility.

The form factor from a patch ``a`` to a patch ``b`` is the fraction of the
light leaving ``a`` (diffusely) that arrives at ``b``:

    F_ab = 1/A_a  int_a int_b  max(0, cos t_a) max(0, cos t_b) / (pi r^2)  V(x, y)  dA_y dA_x.

Three layers, each exact where the layer below is:

1. ``point_to_polygon(x, n_x, poly)``: the inner integral over a polygon, in
   closed form by Lambert's contour formula
   ``F = 1/(2 pi) sum_edges gamma_e n_x . unit(r_{e+1} x r_e)`` (``r`` the
   vectors from ``x`` to the corners, ``gamma_e`` the angle between them),
   after clipping the polygon to ``x``'s upper hemisphere (Sutherland-Hodgman
   against one plane: the formula is the projected solid angle, which is the
   integral only above the horizon), and 0 when ``x`` is not in front of the
   (one-sided) polygon: ``diffshade/_lambert.py``'s ``projected_solid_angle``
   over ``pi``, the kernel that area lights use too. It keeps x, y, z in
   separate arrays (XLA's CPU back-end runs it ~7x faster so). The quadrature
   kernels below take a target polygon as its fan of triangles (projected
   solid angle is additive; shared fan edges cancel), so that targets of any
   corner count share one compiled shape.
2. ``form_factor(a, b)``: the outer integral over ``a`` by adaptive
   quadrature. ``a`` is first clipped to the half-space in front of ``b``
   (where the integrand is not 0): that turns the integrand's jump across
   ``b``'s plane into a boundary of the domain, so what is left is smooth
   inside and singular (in its derivative, like ``d log d``) only where ``a``
   touches ``b``: a shared edge, a shared vertex, a contact line. The clipped
   polygon's fan triangles are refined (midpoint split into 4) wherever a
   7-point degree-5 rule (Radon) and the sum over the 4 children disagree by
   more than ``tol A_a sqrt(|T| / A_a)``: along a singular edge a triangle of
   size ``h`` has error ``~ h^3`` against an allowance ``~ tol h``, so the
   refinement stops at ``h ~ sqrt(tol)`` and the accepted errors add up to
   ``~ tol`` (the children's sum, which is kept, is more accurate still).
3. ``form_factor_matrix(patches)``: all pairs, by a rule chosen per pair
   from ``r`` = centroid distance / larger patch diameter: ``r >= far``
   (default 4): Strang and Fix's 3-point rule over the receiver (degree 2);
   ``near <= r < far``: Radon's 7-point rule; ``r < near`` (default 2): the
   adaptive rule of 2. Measured on random triangle pairs, the 3-point rule's
   error is ~1e-4 relative at ``r = 4`` (falling as ``r^-4``), the 7-point
   rule's ~2e-5 absolute at worst at ``r = 2``; the one-point centroid rule
   (~0.1 / r^2 relative) left 4e-4 in the row sums of a closed cube of 1728
   patches, these tiers leave 8e-6. Only the pairs from the smaller patch are
   computed (the quadrature is over the receiver, whose size sets its error)
   and the others follow by reciprocity ``A_i F_ij = A_j F_ji``. Visibility:
   the fraction of ``samples`` segments between stratified points of the two
   patches that no patch blocks (shadow rays through the geometry stage's
   back-ends), multiplying the unoccluded factor -- the standard
   approximation, exact when a pair is fully visible or fully hidden; for a
   partly hidden pair the product of the averages is not the average of the
   product, so a row can exceed 1 by a little (measured up to 0.5 % with 16
   samples, behind the Cornell box's large box). The product is also biased low
   where it matters more: the near points of a partly hidden pair have both the
   larger kernel and the clearer view, and a patch partly under a box counts as
   uniformly lit, so each bounce between partly hidden patches loses light (2 %
   on the Cornell box's walls at 1000 patches, more with more samples; none
   without occluders). This is ``Contour(...)``; ``Hemicube(resolution)``
   (_hemicube.py), a collocation at each centroid without that bias, is the
   renderer's default. Each method is
   an object holding only its own options, and ``"contour"`` / ``"hemicube"``
   are shorthands for the defaults (``as_form_factor_method``).

Neighbours: _patches.py (what the matrix is over), _hemicube.py,
``diffshade.visibility`` (the segments' ``occluded`` query through its one
ray-query interface, and the ray offsets), ``diffshade/_lambert.py`` (the
Lambert-contour kernel, which ``shading.illumination.lambert_polygon`` uses
for area lights too: pi times ``point_to_polygon``), _shorthand.py (the
``"contour"`` / ``"hemicube"`` names), _solve.py (uses the matrix).
"""

from __future__ import annotations

import abc
import math
import time
import warnings
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._lambert import components, projected_solid_angle
from .._numerics import safe_normalize
from .._validate import flag, positive_int
from ..visibility import GEOMETRY_BACKENDS, SHADOW_TMAX_SHRINK, ray_backend, shadow_ray_offset
from ._hemicube import hemicube_matrix
from ._patches import Patches, _cells
from ._shorthand import from_shorthand

__all__ = [
    "point_to_polygon",
    "form_factor",
    "form_factor_matrix",
    "FormFactorInfo",
    "AbstractFormFactorMethod",
    "Contour",
    "Hemicube",
    "as_form_factor_method",
    "METHODS",
    "DEFAULT_TOL",
    "MATRIX_TOL",
    "NEAR_DISTANCE",
    "FAR_DISTANCE",
    "PLANARITY_RTOL",
    "POLYGON_TURN_RTOL",
    "MAX_DEPTH",
    "HEMICUBE_RESOLUTION",
]

#: ``form_factor_matrix``'s method shorthands (``as_form_factor_method``).
METHODS = ("contour", "hemicube")

#: ``form_factor``'s default absolute accuracy.
DEFAULT_TOL = 1e-5

#: ``form_factor_matrix``'s default accuracy of its near pairs (absolute, per pair).
MATRIX_TOL = 1e-5
#: ``Contour``'s kernel-weighted visibility samples per partly blocked pair (``visibility_samples``), and their seed.
VISIBILITY_LEVELS = (16, 64, 256)
VISIBILITY_SEED = 0
#: ``Contour.visibility_tol``'s default: 1e-3 of a factor (3e-4 and 3e-3 measured the same on the Cornell box).
VISIBILITY_TOL = 1e-3
#: Fewer segments than this are not measured again (``Contour``'s docstring: the bias of measuring only the pairs
#: a segment found blocked is ``P(every segment passes) (1 - v)``, up to 1/4 with one segment).
REMEASURE_MIN_SEGMENTS = 4

#: Pairs whose centroid distance is below ``NEAR_DISTANCE`` times the larger
#: patch diameter use the adaptive rule (module docstring: the 7-point rule's worst
#: measured error at 2 diameters is 2e-5; 1.5, 2 and 3 gave the same closure).
NEAR_DISTANCE = 2.0

#: A polygon is planar if no corner is further than ``PLANARITY_RTOL`` times its
#: diameter from its mean plane (float32 input rounds at ~1e-7; a real kink is larger).
PLANARITY_RTOL = 1e-6

#: A polygon is convex if every turn ``(e_k x e_{k+1}) . n`` is at least
#: ``-POLYGON_TURN_RTOL * diameter^2``: a turn is an area (a cross product of two
#: edges), so the allowance is one too, relative to the diameter squared. Collinear
#: corners turn by ~eps diameter^2 (~1e-16) in float64, and a concavity below 1e-9
#: diameter^2 changes a form factor by less than any tolerance asked of it. (The
#: scene's ``CONVEXITY_RTOL`` is another measure: a length, relative to a mesh's
#: bounding-box diagonal, for whether a mesh can shadow itself.)
POLYGON_TURN_RTOL = 1e-9

#: ``Hemicube``'s default pixels across a full face (3 R^2 = 3072 rays a patch). On
#: Mitsuba's Cornell box at the default 1000 patches, with the final gather, 32, 48
#: and 64 put every wall within 0.53 %, 0.49 % and 0.46 % of Mitsuba's path tracer
#: (the floor's -0.4 % is the direct light's, the same at any resolution), at 2000
#: patches 32 was as good as 64 and 128 (docs/radiosity.md), in 40 % of 64's time.
HEMICUBE_RESOLUTION = 32

#: Refinement levels of the adaptive rule before it gives up with a warning:
#: ``4^-MAX_DEPTH`` of a patch (~1e-12 at 20) is far below any accuracy asked for.
MAX_DEPTH = 20

#: Pairs whose centroid distance is below ``FAR_DISTANCE`` (and at least
#: ``NEAR_DISTANCE``) times the larger patch diameter use Radon's 7-point rule over
#: the receiver; beyond, the 3-point rule (module docstring).
FAR_DISTANCE = 4.0

#: Points closer than ``PLANE_EPS`` times the pair's size to a plane count as on it
#: (rounding: the patches of one wall are coplanar only to ~1e-16).
PLANE_EPS = 1e-12


# ----------------------------------------------------------------------------------
# Layer 1: point to polygon (Lambert's contour formula), on component arrays
# ----------------------------------------------------------------------------------


def _contour(x, n, corners):
    """Form factor from points ``x`` (unit normals ``n``) to convex polygons ``corners``: component triples.

    ``projected_solid_angle / pi`` (``diffshade/_lambert.py``): clipped at
    ``x``'s horizon, zero unless ``x`` is strictly in front.
    """
    return projected_solid_angle(x, n, corners) / math.pi


def _fan(poly):
    """(..., k - 2, 3, 3) fan triangles ``(p_0, p_i, p_{i+1})`` of (..., k, 3) convex polygons."""
    k = poly.shape[-2]
    idx = np.stack([np.zeros(k - 2, dtype=np.int64), np.arange(1, k - 1), np.arange(2, k)], axis=1)
    return poly[..., idx, :]


def point_to_polygon(x, n_x, poly):
    """Form factor from a differential area at ``x`` (normal ``n_x``) to a convex polygon.

    ``F = 1/(2 pi) sum_edges gamma_e n_x . unit(r_{e+1} x r_e)`` over the
    polygon clipped to ``x``'s upper hemisphere (module docstring), i.e.
    ``int max(0, cos t_x) max(0, cos t_y) / (pi r^2) dA_y``. One-sided: 0 when
    ``x`` is not strictly in front of the polygon (its front is the side from
    which it is counter-clockwise). JAX, differentiable in all arguments, and
    finite in value and gradient at the hard cases: ``x`` on the polygon's
    plane (value 0: the polygon is seen edge-on), at a corner or on an edge
    (edge terms of zero length or of angle pi drop out, ``angle_over_sin``).

    Args:
        x: (..., 3) points.
        n_x: (..., 3) their normals (normalised here; a zero normal gives 0).
        poly: (k, 3) or (..., k, 3) convex polygon(s), ``k >= 3``, broadcast against ``x``.

    Returns:
        (...) form factors in [0, 1].
    """
    x, n_x, poly = jnp.asarray(x), jnp.asarray(n_x), jnp.asarray(poly)
    if x.shape[-1:] != (3,) or n_x.shape[-1:] != (3,):
        raise ValueError(f"point_to_polygon: x and n_x need a trailing axis of 3, got {x.shape} and {n_x.shape}")
    if poly.ndim < 2 or poly.shape[-1] != 3 or poly.shape[-2] < 3:
        raise ValueError(f"point_to_polygon: poly must have shape (..., k, 3) with k >= 3, got {poly.shape}")
    return _point_to_polygon(x, n_x, poly)


@jax.jit
def _point_to_polygon(x, n_x, poly):
    # jit: one compile per shape instead of ~200 eagerly dispatched primitives per call
    n_hat = safe_normalize(n_x)
    corners = [components(poly[..., v, :]) for v in range(poly.shape[-2])]
    return _contour(components(x), components(n_hat), corners)


# ----------------------------------------------------------------------------------
# Layer 2: adaptive quadrature over the receiver
# ----------------------------------------------------------------------------------

# Radon's 7-point rule, exact for polynomials of degree 5 on a triangle:
# barycentric points and weights (summing to 1).
_R1, _R2 = (6.0 - math.sqrt(15.0)) / 21.0, (6.0 + math.sqrt(15.0)) / 21.0
_RULE_POINTS = np.array(
    [[1 / 3, 1 / 3, 1 / 3]]
    + [[_R1, _R1, 1 - 2 * _R1], [_R1, 1 - 2 * _R1, _R1], [1 - 2 * _R1, _R1, _R1]]
    + [[_R2, _R2, 1 - 2 * _R2], [_R2, 1 - 2 * _R2, _R2], [1 - 2 * _R2, _R2, _R2]]
)
_RULE_WEIGHTS = np.array([9.0 / 40.0] + [(155.0 - math.sqrt(15.0)) / 1200.0] * 3 + [(155.0 + math.sqrt(15.0)) / 1200.0] * 3)

# Midpoint split of (p0, p1, p2) into 4: each child's corners as barycentric
# combinations of the parent's, (4, 3, 3).
_CHILDREN = np.array(
    [
        [[1, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5]],
        [[0.5, 0.5, 0], [0, 1, 0], [0, 0.5, 0.5]],
        [[0.5, 0, 0.5], [0, 0.5, 0.5], [0, 0, 1]],
        [[0, 0.5, 0.5], [0.5, 0, 0.5], [0.5, 0.5, 0]],
    ]
)
# the children's rule points in the parent's barycentrics, (4 * 7, 3)
_CHILD_POINTS = np.einsum("rk,ckl->crl", _RULE_POINTS, _CHILDREN).reshape(-1, 3)

#: Points per kernel call of the adaptive rule, for a one-triangle target (fewer for
#: larger fans, so the call's temporaries stay ~100 MiB). Every call is padded to
#: this size, so each fan size compiles once (~1 s); a padded small call
#: costs a few ms.
_POINT_CHUNK = 1 << 15


def _tri_area(corners):
    e1, e2 = corners[..., 1, :] - corners[..., 0, :], corners[..., 2, :] - corners[..., 0, :]
    return 0.5 * np.linalg.norm(np.cross(e1, e2), axis=-1)


@jax.jit
def _items_to_fans(x, n, btris):
    """(M, p) ``point_to_polygon`` from points ``x`` (M, p, 3), unit normals ``n`` (M, 3) to fans ``btris`` (M, mb, 3, 3).

    Each item's ``p`` points share the item's normal and target, broadcast here
    rather than copied (copies of the targets dominated the run time).
    """
    xs = tuple(x[:, :, c][:, :, None] for c in range(3))  # (M, p, 1)
    ns = tuple(n[:, c][:, None, None] for c in range(3))
    tri = [tuple(btris[:, :, v, c][:, None, :] for c in range(3)) for v in range(3)]  # (M, 1, mb)
    return jnp.sum(_contour(xs, ns, tri), axis=-1)


def _item_values(x, n, btris):
    """``_items_to_fans`` in padded chunks (float64 whatever JAX's x64 setting); numpy in and out."""
    M, p, mb = x.shape[0], x.shape[1], btris.shape[1]
    size = max(16, _POINT_CHUNK // (p * (1 << max(0, mb - 1).bit_length())))
    out = np.zeros((M, p))
    with jax.enable_x64(True):
        parts = []
        for lo in range(0, M, size):
            hi = min(lo + size, M)
            pad = lambda a: np.concatenate([a, np.zeros((size - (hi - lo),) + a.shape[1:])])  # noqa: E731
            # padding: zero points, normals and triangles give 0
            args = (jnp.asarray(pad(a[lo:hi])) for a in (x, n, btris))
            parts.append((lo, hi, _items_to_fans(*args)))
        for lo, hi, res in parts:
            out[lo:hi] = np.asarray(res)[: hi - lo]
    return out


def _evaluate(corners, n, btris, children):
    """Rule estimates of ``int_T point_to_polygon(x, n, b) dA`` per item: (M,), or (M, 4) for the 4 children.

    corners: (M, 3, 3) sub-triangles T; n: (M, 3) unit receiver normals;
    btris: (M, mb, 3, 3) the target polygon as fan triangles.
    """
    points = _CHILD_POINTS if children else _RULE_POINTS  # (p, 3) barycentrics
    M = corners.shape[0]
    x = points @ corners  # (M, p, 3); batched matmul: ~5x np.einsum here
    f = _item_values(x, n, btris)
    area = _tri_area(corners)
    if children:
        return np.sum(f.reshape(M, 4, 7) * _RULE_WEIGHTS, axis=-1) * (area / 4.0)[:, None]
    return np.sum(f * _RULE_WEIGHTS, axis=-1) * area


def _subdivide(corners):
    """(M, 3, 3) -> (M, 4, 3, 3) midpoint children."""
    return _CHILDREN[None] @ corners[:, None]


def _integrate(roots, root_pair, n_pair, b_pair, area_pair, b_centre, b_diam, tol, max_depth=MAX_DEPTH):
    """``sum over roots of pair p of int_T point_to_polygon(x, n_p, b_p) dA``, adaptively; (P,) and stats.

    Before the adaptive loop, roots are split until each is no larger than
    ``max(2 diam_b, its gap to b)`` (the gap: centroid distance less both
    radii): the integrand varies on the scale of the distance to ``b``, so a
    root that is small against that distance cannot hide ``b``'s footprint
    between its rule points, while far parts of a large receiver stay coarse
    (a ring of roots per doubling of the distance).

    Args:
        roots: (R, 3, 3) triangles covering each pair's (clipped) receiver.
        root_pair: (R,) their pair index.
        n_pair: (P, 3) receiver normals; b_pair: (P, mb, 3, 3) target fans;
        area_pair: (P,) receiver areas ``A_a`` (the tolerance is on ``F = I / A_a``);
        b_centre: (P, 3), b_diam: (P,) the targets' centroids and diameters.
        tol: absolute tolerance on F.

    Returns:
        ``(integrals (P,), evaluations, unconverged)``: the number of rule
        points evaluated and of pairs whose sub-triangles left unconverged at
        ``max_depth`` have estimated errors adding up to more than ``tol``.
    """
    P = n_pair.shape[0]
    result = np.zeros(P)
    corners, pair = np.asarray(roots, dtype=np.float64), np.asarray(root_pair, dtype=np.int64)
    for _ in range(max_depth):
        centre = corners.mean(axis=1)
        radius = np.max(np.linalg.norm(corners - centre[:, None, :], axis=2), axis=1)
        gap = np.linalg.norm(centre - b_centre[pair], axis=1) - radius - 0.5 * b_diam[pair]
        big = 2.0 * radius > np.maximum(2.0 * b_diam[pair], gap)
        if not big.any():
            break
        kids = _subdivide(corners[big]).reshape(-1, 3, 3)
        corners = np.concatenate([corners[~big], kids])
        pair = np.concatenate([pair[~big], np.repeat(pair[big], 4)])
    if corners.shape[0] == 0:
        return result, 0, 0
    q = _evaluate(corners, n_pair[pair], b_pair[pair], children=False)
    evaluations, unconverged = 7 * corners.shape[0], 0
    for depth in range(max_depth + 1):
        q_kids = _evaluate(corners, n_pair[pair], b_pair[pair], children=True)
        evaluations += 28 * corners.shape[0]
        refined = q_kids.sum(axis=1)
        err = np.abs(refined - q)
        a_pair = area_pair[pair]
        allowed = tol * a_pair * np.sqrt(_tri_area(corners) / a_pair)
        done = err <= allowed
        if depth == max_depth:
            # what is left is accepted; it only matters if its estimated error exceeds the
            # pair's budget (a point where the integrand jumps, a shared corner, keeps one
            # sub-triangle per level unconverged while its error shrinks as its area)
            left = np.bincount(pair[~done], weights=err[~done], minlength=P)
            unconverged = int(np.sum(left > tol * area_pair))
            done[:] = True
        result += np.bincount(pair[done], weights=refined[done], minlength=P)
        todo = ~done
        if not todo.any():
            break
        corners = _subdivide(corners[todo]).reshape(-1, 3, 3)
        q = q_kids[todo].reshape(-1)
        pair = np.repeat(pair[todo], 4)
    return result, evaluations, unconverged


# ----------------------------------------------------------------------------------
# Polygons: validation and clipping
# ----------------------------------------------------------------------------------


def _newell(poly):
    """Newell's normal of (k, 3) polygons: twice the vector area, (3,)."""
    nxt = np.roll(poly, -1, axis=-2)
    return np.sum(np.cross(poly, nxt), axis=-2)


def _polygon(poly, name):
    """Validated ``(k, 3)`` float64 planar convex polygon, its unit normal and area."""
    try:
        p = np.asarray(poly, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise TypeError(f"form_factor: polygon {name} must be a (k, 3) array of numbers ({err})") from err
    if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 3:
        raise ValueError(f"form_factor: polygon {name} must have shape (k, 3) with k >= 3, got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise ValueError(f"form_factor: polygon {name} has non-finite corners")
    diam = float(np.max(np.linalg.norm(p[:, None] - p[None], axis=-1)))
    vec_area = 0.5 * _newell(p)
    area = float(np.linalg.norm(vec_area))
    if not area > 1e-12 * diam**2:
        raise ValueError(f"form_factor: polygon {name} is degenerate (area {area:.3g} for diameter {diam:.3g})")
    n = vec_area / area
    off_plane = float(np.max(np.abs((p - p.mean(axis=0)) @ n)))
    if off_plane > PLANARITY_RTOL * diam:
        raise ValueError(
            f"form_factor: polygon {name} is not planar (a corner is {off_plane:.3g} off its plane, diameter {diam:.3g})"
        )
    e = np.roll(p, -1, axis=0) - p
    turns = np.cross(e, np.roll(e, -1, axis=0)) @ n
    if np.any(turns < -POLYGON_TURN_RTOL * diam**2):
        raise ValueError(
            f"form_factor: polygon {name} is not convex (or not counter-clockwise around its normal): "
            f"corner {int(np.argmin(turns)) + 1} turns the wrong way"
        )
    # a convex polygon turns once around: exterior angles add up to 2 pi (a pentagram: 4 pi)
    angles = np.arctan2(turns, np.einsum("ij,ij->i", e, np.roll(e, -1, axis=0)))
    if abs(float(np.sum(angles)) - 2.0 * math.pi) > 1e-6:
        turns_total = float(np.sum(angles)) / (2 * math.pi)
        raise ValueError(f"form_factor: polygon {name} winds {turns_total:.3g} times; it must be simple and convex")
    return p, n, area


def _clip_polygons(poly, p0, n, eps):
    """Clip (M, k, 3) convex polygons to the open half-spaces ``(x - p0) . n > eps``; fan triangles.

    Sutherland-Hodgman against one plane, vectorised: each edge emits its
    start if inside and its crossing if it crosses, at most ``k + 1`` points.
    Returns ``(tris (M, k - 1, 3, 3), valid (M, k - 1))``.
    """
    M, k = poly.shape[:2]
    h = np.einsum("mkc,mc->mk", poly - p0[:, None, :], n) - eps[:, None]
    inside = h > 0.0
    nxt, h_nxt, in_nxt = np.roll(poly, -1, axis=1), np.roll(h, -1, axis=1), np.roll(inside, -1, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(inside != in_nxt, h / (h - h_nxt), 0.0)
    cross_pt = poly + t[..., None] * (nxt - poly)
    slots = np.stack([poly, cross_pt], axis=2).reshape(M, 2 * k, 3)
    keep = np.stack([inside, inside != in_nxt], axis=2).reshape(M, 2 * k)
    order = np.argsort(~keep, axis=1, kind="stable")  # kept slots first, in boundary order
    pts = np.take_along_axis(slots, order[..., None], axis=1)[:, : k + 1]
    count = keep.sum(axis=1)
    i = np.arange(1, k)
    tris = np.stack([np.broadcast_to(pts[:, :1], (M, k - 1, 3)), pts[:, i], pts[:, i + 1]], axis=2)
    valid = (i[None, :] + 1) < count[:, None]
    return tris, valid


def _pair_scale(a, b):
    return float(np.max(np.abs(np.concatenate([a, b])))) + 1.0


def form_factor(a, b, *, tol=DEFAULT_TOL) -> float:
    """Unoccluded form factor from planar convex polygon ``a`` to polygon ``b`` (public contract).

    ``F_ab = 1/A_a int_a point_to_polygon(x, n_a, b) dA_x``, by adaptive
    quadrature over ``a`` clipped to the half-space in front of ``b`` (module
    docstring), to an absolute accuracy ``tol``. Both polygons are one-sided:
    light leaves ``a`` on its normal side and only arrives at ``b``'s front, so
    back-facing and coplanar pairs give 0. Reciprocity ``A_a F_ab = A_b F_ba``
    holds to the quadrature accuracy.

    Args:
        a, b: (k, 3) and (l, 3) corners, each counter-clockwise seen from the
            side its normal points to (planar to ``PLANARITY_RTOL``, convex).
        tol: absolute accuracy asked for (default ``DEFAULT_TOL``).

    Returns:
        The form factor, a float in [0, 1].
    """
    if not (isinstance(tol, (int, float)) and not isinstance(tol, bool) and tol > 0 and math.isfinite(tol)):
        raise ValueError(f"form_factor: tol must be a positive number, got {tol!r}")
    a, n_a, area_a = _polygon(a, "a")
    b, n_b, _ = _polygon(b, "b")
    eps = PLANE_EPS * _pair_scale(a, b)
    # nothing of b in front of a, or nothing of a in front of b: no light passes
    if np.max((b - a[0]) @ n_a) <= eps or np.max((a - b[0]) @ n_b) <= eps:
        return 0.0
    tris, valid = _clip_polygons(a[None], b[0][None], n_b[None], np.array([eps]))
    roots = tris[valid]
    if roots.shape[0] == 0:
        return 0.0
    b_diam = float(np.max(np.linalg.norm(b[:, None] - b[None], axis=-1)))
    integral, _, unconverged = _integrate(
        roots,
        np.zeros(roots.shape[0], dtype=np.int64),
        n_a[None],
        _fan(b)[None],
        np.array([area_a]),
        b.mean(axis=0)[None],
        np.array([b_diam]),
        tol,
    )
    if unconverged:
        warnings.warn(
            f"form_factor: the quadrature did not reach tol={tol} within {MAX_DEPTH} levels of refinement", stacklevel=2
        )
    return float(integral[0] / area_a)


# ----------------------------------------------------------------------------------
# Layer 3: the matrix
# ----------------------------------------------------------------------------------


class FormFactorInfo(NamedTuple):
    """What ``form_factor_matrix`` did and what it cost.

    Attributes:
        method: ``"contour"`` or ``"hemicube"``.
        seconds_unoccluded: wall time of the unoccluded factors (contour: point-to-
            polygon and quadrature; hemicube: setting up and accumulating the
            delta form factors).
        seconds_visibility: wall time of ray casting (shadow segments, or hemicube pixels).
        pairs_evaluated: unordered pairs computed (contour), or patches x pixels (hemicube).
        near_pairs: pairs that went through the adaptive rule (contour; 0 for the hemicube).
        rays_cast: rays traced.
        backend: the ray back-end asked for (``"auto"``, ``"jax"``, ``"mitsuba"``).
        unconverged: near pairs that did not reach ``tol`` within ``MAX_DEPTH`` levels (warned).
    """

    method: str
    seconds_unoccluded: float
    seconds_visibility: float
    pairs_evaluated: int
    near_pairs: int
    rays_cast: int
    backend: str
    unconverged: int = 0


#: Row block and column chunk of the far-field kernel (64 x 3 points x 4096 = 2^19.6 pairs per call).
_ROW_BLOCK = 64
_COL_CHUNK = 4096
#: Rays per call of the ray back-end: 2^20 keeps each of the batch's arrays under
#: ~32 MiB, which malloc recycles instead of mapping fresh pages per batch (at 2^22
#: page faults took a third of the run's CPU time).
_RAY_BATCH = 1 << 20


# The far rule: Strang and Fix's 3-point rule, exact for degree 2 (barycentric
# points, equal weights 1/3). The centroid rule's error (second order,
# ~ 0.1 (diam / d)^2 relative, measured) left 4e-4 in the row sums of a closed
# cube of 1728 patches; this rule's, ~1e-4 relative at 4 diameters and falling
# as (diam / d)^4, leaves ~1e-6 for 3x the evaluations of a cheap kernel.
_FAR_POINTS = np.array([[2 / 3, 1 / 6, 1 / 6], [1 / 6, 2 / 3, 1 / 6], [1 / 6, 1 / 6, 2 / 3]])


@jax.jit
def _far_kernel(x, n, tris):
    """(B, C) mean over the q points of each receiver of point-to-triangle form factors.

    x: (B, q, 3) the receivers' rule points; n: (B, 3) their unit normals; tris: (C, 3, 3).
    """
    xs = tuple(x[:, :, c][:, :, None] for c in range(3))  # (B, q, 1)
    ns = tuple(n[:, c][:, None, None] for c in range(3))
    tri = [tuple(tris[:, v, c][None, None, :] for c in range(3)) for v in range(3)]  # (1, 1, C)
    return jnp.mean(_contour(xs, ns, tri), axis=1)


def _far_block(x, n, tris):
    """``_far_kernel`` with rows padded to ``_ROW_BLOCK`` and columns to ``_COL_CHUNK`` (one compiled shape)."""
    B, C = x.shape[0], tris.shape[0]
    out = np.zeros((B, C))
    xb = np.zeros((_ROW_BLOCK,) + x.shape[1:])
    nb = np.zeros((_ROW_BLOCK, 3))
    xb[:B], nb[:B] = x, n
    with jax.enable_x64(True):
        xj, nj = jnp.asarray(xb), jnp.asarray(nb)
        parts = []
        for lo in range(0, C, _COL_CHUNK):
            hi = min(lo + _COL_CHUNK, C)
            tb = np.zeros((_COL_CHUNK, 3, 3))  # padding: zero triangles give 0
            tb[: hi - lo] = tris[lo:hi]
            parts.append((lo, hi, _far_kernel(xj, nj, jnp.asarray(tb))))
        for lo, hi, res in parts:
            out[:, lo:hi] = np.asarray(res)[:B, : hi - lo]
    return out


def gather_factors(x, n, patches: Patches, *, backend: str = "auto"):
    """Form factors from points to every patch, times each patch's visibility from the point: the final gather's.

    ``G[m, j]`` is the form factor from a differential area at ``x[m]``
    (unit normal ``n[m]``) to patch ``j`` (Lambert's contour formula, the far
    rule's kernel with one point, exact for a planar patch), times 1 if the
    segment from ``x[m]`` to patch ``j``'s centroid is unblocked and 0 if it is
    blocked (each end lifted ``visibility.shadow_ray_offset`` along its normal,
    as the matrix's visibility segments are). Rows are done in blocks, each
    block's rays cast at once through the geometry stage's ``occluded`` query.

    Args:
        x, n: (M, 3) float64 points and their unit normals.
        patches: from ``make_patches``.
        backend: ray back-end (``"auto"``, ``"jax"``, ``"mitsuba"``).

    Returns:
        ``(G (M, N) float64 numpy, rays cast)``.
    """
    x, n = np.asarray(x, dtype=np.float64), np.asarray(n, dtype=np.float64)
    M, N = x.shape[0], patches.count
    G = np.zeros((M, N))
    if M == 0 or N == 0:
        return G, 0
    for lo in range(0, M, _ROW_BLOCK):
        hi = min(lo + _ROW_BLOCK, M)
        G[lo:hi] = _far_block(x[lo:hi, None, :], n[lo:hi], patches.corners)
    np.clip(G, 0.0, None, out=G)
    vertices, faces = patches.mesh()
    eps = shadow_ray_offset(vertices)
    start_all = x + eps * n
    end_all = patches.centroids + eps * patches.normals
    caster = ray_backend(backend, vertices, faces, work=float(np.count_nonzero(G)) * faces.shape[0], query="occluded")
    rows = max(1, _RAY_BATCH // N)
    rays = 0
    for lo in range(0, M, rows):
        hi = min(lo + rows, M)
        ii, jj = np.nonzero(G[lo:hi])
        if ii.size == 0:
            continue
        ii += lo
        blocked = points_blocked(caster, start_all[ii], end_all[jj])
        G[ii[blocked], jj[blocked]] = 0.0
        rays += int(ii.size)
    return G, rays


#: Per-patch shifts of the visibility sample pattern: the R2 low-discrepancy
#: sequence (powers of 1 / the plastic number), ``frac((i + 1) alpha)``.
_R2_ALPHA = np.array([0.7548776662466927, 0.5698402909980532])


def _sample_points(corners, samples, index=None):
    """(N, s, 3) stratified points on each triangle, one per equal-area stratum.

    ``s = m^2``: stratum ``k`` is the ``k``-th of the ``m x m`` barycentric
    sub-triangles; otherwise the strata are those of the Hammersley points
    ``((k + 1/2) / s, radical_inverse_2(k))`` in the unit square, folded into
    the triangle (``u + v > 1 -> (1 - u, 1 - v)``, area-preserving). Within its
    stratum each point sits at an offset that differs per patch (the R2
    sequence of the patch's index, a Cranley-Patterson shift): points at the
    same rational spot of every patch (centroids) make segments between
    parallel regular grids cross other grids exactly on their shared edges,
    where float32 ray casting can slip through (measured: Mitsuba's
    ``ray_test`` let such rays through a 6 x 6-patch blocker).

    Args:
        corners: (N, 3, 3) triangles; samples: ``s``; index: (N,) the patches'
            indices that choose the shifts (default ``arange(N)``).
    """
    N = corners.shape[0]
    index = np.arange(N) if index is None else np.asarray(index)
    shift = np.mod((index[:, None] + 1.0) * _R2_ALPHA, 1.0)  # (N, 2) in the unit square
    m = math.isqrt(samples)
    if m * m == samples:
        _, ab = _cells(m)  # (s, 3, 2) grid coordinates of the sub-triangles' corners
        sub = ab / m  # (s, 3, 2): corners' (b1, b2)
        u, v = shift[:, None, 0], shift[:, None, 1]  # (N, 1)
        fold = u + v > 1.0
        u, v = np.where(fold, 1.0 - u, u), np.where(fold, 1.0 - v, v)
        c0, c1, c2 = sub[None, :, 0], sub[None, :, 1], sub[None, :, 2]
        b12 = c0 + u[..., None] * (c1 - c0) + v[..., None] * (c2 - c0)
    else:
        k = np.arange(samples)
        levels = max(1, (samples - 1).bit_length())  # bits of the radical inverse
        rad = np.array([int(format(kk, f"0{levels}b")[::-1], 2) for kk in k]) / 2**levels
        # stratum of point k: [k / s, (k + 1) / s) x [rad_k, rad_k + 2^-levels), shifted by the patch
        u = (k[None, :] + shift[:, :1]) / samples
        v = rad[None, :] + shift[:, 1:] / 2**levels
        fold = u + v > 1.0
        b12 = np.stack([np.where(fold, 1.0 - u, u), np.where(fold, 1.0 - v, v)], axis=-1)
    w = np.concatenate([1.0 - b12.sum(axis=-1, keepdims=True), b12], axis=-1)  # (N, s, 3)
    return np.einsum("nsk,nkc->nsc", w, corners)


def _positive_number(value, name, where):
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)) or not (
        value > 0 and math.isfinite(value)
    ):
        raise ValueError(f"{where}: {name} must be a positive number, got {value!r}")
    return float(value)


class AbstractFormFactorMethod(eqx.Module):
    """How ``form_factor_matrix`` computes ``F``: ``Contour(...)`` or ``Hemicube(resolution)``.

    Each holds only its own options (static fields, so a method is hashable and
    carries no arrays) and computes the matrix with ``matrix(patches, backend,
    progress) -> (F, FormFactorInfo)``.
    """

    name: eqx.AbstractClassVar[str]
    #: Whether its ``F`` is reciprocal (``A_i F_ij = A_j F_ji``), as ``CG`` needs.
    reciprocal: eqx.AbstractClassVar[bool]

    @abc.abstractmethod
    def matrix(self, patches, backend, progress):
        """``(F (N, N) float64 numpy, FormFactorInfo)`` for ``patches``."""


class Contour(AbstractFormFactorMethod):
    """Lambert's contour formula with quadrature over the receiver, times sampled visibility.

    For each unordered pair the factor from the smaller patch ``i`` (ties: the
    lower index) is computed -- by the 3-point rule over ``i`` when the
    centroids are at least ``far`` times the larger diameter apart, by the
    7-point rule from ``near`` to ``far`` diameters, else by the adaptive rule
    to ``tol`` -- and ``F[j, i] = A_i F[i, j] / A_j`` (reciprocity). Pairs that
    cannot see each other (one wholly behind or on the other's plane) and the
    diagonal (planar patches) are 0. With ``visibility``, each pair's factor is
    multiplied by the fraction of its ``samples`` segments that no patch
    blocks: segment ``k`` joins stratified point ``k`` of ``i`` to point
    ``(k + i + j) mod samples`` of ``j`` (the shift decorrelates pairs;
    ``_sample_points``), each end lifted ``visibility.shadow_ray_offset`` off
    its patch along its normal and the ray stopped ``SHADOW_TMAX_SHRINK``
    short, so neither end patch blocks it. The visible fraction is symmetric,
    so reciprocity survives.

    **Visibility samples where their error enters.** A pair that one of its
    segments found blocked is measured again: its visible share by
    ``kernel_visibility`` (random point pairs weighted by ``cos cos / r^2``, so
    that the factor is the occluded integral, not the unoccluded factor times
    the rays' mean, which darkens every pair beside an occluder), with the
    fewest samples of ``VISIBILITY_LEVELS`` whose worst-case error on the factor,
    ``F / (2 sqrt(S))``, is within ``visibility_tol`` (``visibility_samples``).
    Pairs whose segments all pass cost no more rays. That choice has a bias: a
    partly hidden pair (visible share ``v``) whose segments all happen to pass
    keeps 1, while one they found blocked gets ``v``, so the expected factor is
    ``P(all pass) (1 - v)`` too high, ``v (1 - v)`` with one segment (measured:
    the Cornell box's boxes 29 % bright). Stratified segments make that
    probability fall fast with their number, so pairs are measured again only
    from ``REMEASURE_MIN_SEGMENTS`` (4, the default) segments on. Measured on
    Mitsuba's Cornell box at 1000 patches (docs/radiosity.md): walls 2.2 % ->
    1.1 % from the path tracer, for 1-2 s more.

    Attributes:
        samples: visibility segments per pair (default 4).
        visibility_tol: the factor error each partly blocked pair's samples are
            chosen for (default ``VISIBILITY_TOL``); None, or fewer than
            ``REMEASURE_MIN_SEGMENTS`` segments, keeps the segments' mean.
        visibility: trace shadow segments (default True; False gives the unoccluded factors).
        tol: absolute accuracy of the near pairs (``MATRIX_TOL``).
        near, far: the rule thresholds, in larger-patch diameters (``NEAR_DISTANCE``, ``FAR_DISTANCE``).
    """

    name: ClassVar[str] = "contour"
    reciprocal: ClassVar[bool] = True
    samples: int = eqx.field(static=True, default=4, converter=lambda x: positive_int(x, "samples", where="Contour"))
    visibility: bool = eqx.field(static=True, default=True)
    tol: float = eqx.field(static=True, default=MATRIX_TOL, converter=lambda x: _positive_number(x, "tol", "Contour"))
    near: float = eqx.field(static=True, default=NEAR_DISTANCE,
                            converter=lambda x: _positive_number(x, "near", "Contour"))
    far: float = eqx.field(static=True, default=FAR_DISTANCE, converter=lambda x: _positive_number(x, "far", "Contour"))
    visibility_tol: float | None = eqx.field(
        static=True, default=VISIBILITY_TOL,
        converter=lambda x: None if x is None else _positive_number(x, "visibility_tol", "Contour"))

    def __check_init__(self):
        flag(self.visibility, "visibility", where="Contour")
        if not self.far >= self.near:
            raise ValueError(f"Contour: far ({self.far}) must be at least near ({self.near})")

    def matrix(self, patches, backend, progress):
        return _contour_matrix(patches, self.samples, bool(self.visibility), backend, self.tol, self.near, self.far,
                               progress, self.visibility_tol)


class Hemicube(AbstractFormFactorMethod):
    """Cohen and Greenberg's hemicube at each patch's centroid (_hemicube.py).

    Each row from a hemicube of ``resolution`` pixels across a full face;
    visibility is inherent (the hemicube sees only what is visible), and
    reciprocity is not imposed. It is ``radiosity.prepare``'s default: as a
    collocation at each centroid it sees a partly hidden pair, and a patch
    partly under a box, as they are, where ``Contour``'s product of averaged
    visibility and unoccluded factor darkens every bounce (docs/radiosity.md).

    Attributes:
        resolution: pixels across a full hemicube face, even (default
            ``HEMICUBE_RESOLUTION``).
    """

    name: ClassVar[str] = "hemicube"
    reciprocal: ClassVar[bool] = False
    resolution: int = eqx.field(static=True, default=HEMICUBE_RESOLUTION,
                                converter=lambda x: positive_int(x, "resolution", where="Hemicube", minimum=2))

    def __check_init__(self):
        if self.resolution % 2:
            raise ValueError(f"Hemicube: resolution must be an even integer >= 2, got {self.resolution}")

    def matrix(self, patches, backend, progress):
        return hemicube_matrix(patches, resolution=self.resolution, backend=backend, progress=progress)


_FORM_FACTOR_METHODS = {cls.name: cls for cls in (Contour, Hemicube)}


def as_form_factor_method(method, **options) -> AbstractFormFactorMethod:
    """A form-factor method object from an object or a name in ``METHODS`` with its options.

    ``as_form_factor_method("contour", samples=16)`` is ``Contour(samples=16)``;
    options that are None count as not given. Options given with an object,
    or that the named method does not have (``samples`` for ``"hemicube"``),
    are an error.
    """
    hints = None
    if method == "hemicube":
        hints = {"visibility": "the hemicube sees only what is visible",
                 "samples": "visibility samples are Contour's: pass form_factors='contour' with them; "
                            "the hemicube's knob is its resolution"}
    return from_shorthand(method, _FORM_FACTOR_METHODS, AbstractFormFactorMethod, "form factors", options, hints)


def form_factor_matrix(patches: Patches, method="contour", *, backend: str = "auto", progress=None, **options):
    """All form factors ``F[i, j]`` from patch ``i`` to patch ``j``, with visibility.

    Args:
        patches: from ``make_patches``.
        method: ``Contour(...)`` (default ``"contour"``) or ``Hemicube(resolution)``
            (``"hemicube"``); see their docstrings.
        backend: ray back-end, ``"auto"``, ``"jax"`` or ``"mitsuba"`` (``diffshade.visibility``).
        progress: optional ``callable(done, total)``, called after each block of rows.
        options: with a method name, its options (``samples=``, ``visibility=``,
            ``tol=``, ``near=``, ``far=`` for ``"contour"``; ``resolution=`` for
            ``"hemicube"``).

    Returns:
        ``(F (N, N) float64 numpy, FormFactorInfo)``.
    """
    if not isinstance(patches, Patches):
        raise TypeError(f"form_factor_matrix: patches must be a Patches (from make_patches), got {type(patches).__name__}")
    method = as_form_factor_method(method, **options)
    if backend not in GEOMETRY_BACKENDS:
        raise ValueError(f"form_factor_matrix: unknown back-end {backend!r}; choose one of {GEOMETRY_BACKENDS}")
    if progress is not None and not callable(progress):
        raise TypeError(f"form_factor_matrix: progress must be callable(done, total) or None, got {type(progress).__name__}")
    return method.matrix(patches, backend, progress)


def _contour_matrix(patches, samples, visibility, backend, tol, near, far, progress, visibility_tol=None):
    t0 = time.perf_counter()
    N = patches.count
    order = np.argsort(patches.areas, kind="stable")  # smaller patch first; ties by index
    P = np.ascontiguousarray(patches.corners[order])
    c, n, A = patches.centroids[order], patches.normals[order], patches.areas[order]
    diam = patches.diameters[order]
    c2 = np.sum(c * c, axis=1)
    far_points = _FAR_POINTS @ P  # (N, 3, 3): the far rule's points on each receiver
    total = N * (2 if visibility else 1)
    F = np.zeros((N, N))
    near_i, near_j, mid_i, mid_j = [], [], [], []
    for lo in range(0, N, _ROW_BLOCK):
        hi = min(lo + _ROW_BLOCK, N)
        block = _far_block(far_points[lo:hi], n[lo:hi], P[lo:])  # (B, N - lo): columns lo..N
        rows = np.arange(lo, hi)[:, None]
        cols = np.arange(lo, N)[None, :]
        upper = cols > rows
        F[lo:hi, lo:] = np.where(upper, block, 0.0)
        # squared centroid distance over squared larger diameter (matmul: no (B, N, 3) temporary)
        dist2 = np.maximum(c2[lo:hi, None] + c2[None, lo:] - 2.0 * (c[lo:hi] @ c[lo:].T), 0.0)
        ratio2 = dist2 / np.maximum(diam[lo:hi, None], diam[None, lo:]) ** 2
        ii, jj = np.nonzero(upper & (ratio2 < near**2))
        near_i.append(ii + lo)
        near_j.append(jj + lo)
        ii, jj = np.nonzero(upper & (ratio2 >= near**2) & (ratio2 < far**2))
        mid_i.append(ii + lo)
        mid_j.append(jj + lo)
        if progress is not None:
            progress(hi, total)
    near_i, near_j = np.concatenate(near_i), np.concatenate(near_j)
    mid_i, mid_j = np.concatenate(mid_i), np.concatenate(mid_j)
    if mid_i.size:  # Radon's 7-point rule over the receiver
        F[mid_i, mid_j] = _evaluate(P[mid_i], n[mid_i], P[mid_j][:, None], children=False) / A[mid_i]
    F[near_i, near_j] = 0.0
    n_near, unconverged = 0, 0
    if near_i.size:
        F[near_i, near_j], n_near, unconverged = near_factors(
            P[near_i], n[near_i], A[near_i], c[near_i], P[near_j], n[near_j], c[near_j], diam[near_j], tol,
            PLANE_EPS * (np.abs(patches.vertices).max() + 1.0))
        if unconverged:
            warnings.warn(
                f"form_factor_matrix: {unconverged} near pairs did not reach tol={tol} within {MAX_DEPTH} levels "
                "of refinement",
                stacklevel=3,
            )
    np.clip(F, 0.0, None, out=F)  # the rules are sums of non-negative terms up to rounding (~1e-17)
    t1 = time.perf_counter()

    rays = 0
    if visibility:
        remeasure = visibility_tol if samples >= REMEASURE_MIN_SEGMENTS else None
        rays = _apply_visibility(F, P, n, order, samples, patches, backend, progress, N, remeasure)
    t2 = time.perf_counter()
    # reciprocity: F[j, i] = A_i F[i, j] / A_j for i < j (sorted order)
    F += (F * A[:, None]).T / A[:, None]
    inv = np.argsort(order)
    F = F[np.ix_(inv, inv)]
    info = FormFactorInfo("contour", t1 - t0, t2 - t1, N * (N - 1) // 2, n_near, rays, backend, unconverged)
    return F, info


def near_factors(Pa, na, Aa, ca, Pb, nb, cb, diam_b, tol, eps):
    """Unoccluded form factors from triangles ``a`` to triangles ``b``, pair by pair, by the adaptive rule.

    For pairs close against their size, where the fixed rules fail (a shared
    edge is singular): each receiver is clipped to the part strictly in front
    of ``b``'s plane (by ``eps``), and ``int_a point_to_polygon(x, n_a, b) dA / A_a``
    integrated to ``tol`` (``_integrate``). A pair where either lies wholly
    behind the other's plane is 0.

    Args:
        Pa, Pb: (P, 3, 3) the triangles; na, nb: (P, 3) unit normals; Aa: (P,) receiver areas;
        ca, cb: (P, 3) centroids; diam_b: (P,) the targets' diameters.

    Returns:
        ``(F (P,), pairs integrated, pairs unconverged)``.
    """
    out = np.zeros(Pa.shape[0])
    h_ba = np.einsum("mkc,mc->mk", Pb - ca[:, None, :], na)
    h_ab = np.einsum("mkc,mc->mk", Pa - cb[:, None, :], nb)
    sees = np.flatnonzero((h_ba.max(axis=1) > eps) & (h_ab.max(axis=1) > eps))
    if sees.size == 0:
        return out, 0, 0
    tris, valid = _clip_polygons(Pa[sees], cb[sees], nb[sees], np.full(sees.size, eps))
    integral, _, unconverged = _integrate(tris[valid], np.nonzero(valid)[0], na[sees], Pb[sees][:, None], Aa[sees],
                                          cb[sees], diam_b[sees], tol)
    out[sees] = integral / Aa[sees]
    return out, int(sees.size), unconverged


def random_points(rng, corners, n=1):
    """(P, n, 3) uniform random points on triangles ``corners`` (P, 1 or n, 3, 3)."""
    u = rng.random((corners.shape[0], n, 2))
    fold = u.sum(axis=-1) > 1.0
    u[fold] = 1.0 - u[fold]
    c0, c1, c2 = corners[..., 0, :], corners[..., 1, :], corners[..., 2, :]
    return c0 + u[..., :1] * (c1 - c0) + u[..., 1:] * (c2 - c0)


def kernel_visibility(rng, blocked, Pa, na, Pb, nb, samples, eps):
    """(P,) the visible share of each pair ``a <- b`` of triangles, weighted by the kernel ``cos cos / r^2``.

    ``samples`` random point pairs per pair of triangles (``random_points``), each
    weighted by the form factor's kernel, so that the share is the occluded
    factor over the unoccluded one (an unweighted mean of the rays would make the
    factor a product of two averages, darker beside an occluder). The ends are
    lifted ``eps`` along their normals; ``blocked(start (m, 3), end (m, 3)) -> (m,)
    bool`` casts the segments. NaN where no point pair faces each other.

    Args:
        Pa, Pb: (P, 3, 3) triangles; na, nb: (P, 3) their unit normals.
    """
    x = random_points(rng, Pa[:, None], samples)
    y = random_points(rng, Pb[:, None], samples)
    d = y - x
    r2 = np.sum(d * d, axis=-1)
    r2 = np.where(r2 > 0.0, r2, np.inf)
    w = np.clip(np.einsum("psd,pd->ps", d, na), 0.0, None) * np.clip(-np.einsum("psd,pd->ps", d, nb), 0.0, None) / (r2 * r2)
    ii, ss = np.nonzero(w > 0.0)
    seen = np.zeros_like(w)
    seen[ii, ss] = ~blocked(x[ii, ss] + eps * na[ii], y[ii, ss] + eps * nb[ii])
    total = w.sum(axis=1)
    return np.where(total > 0.0, (w * seen).sum(axis=1) / np.where(total > 0.0, total, 1.0), np.nan)


def points_blocked(caster, start, end):
    """``_segments_blocked`` for segment ends given as rows, ``start`` and ``end`` (m, 3): (m,) bool; none for m = 0."""
    if start.shape[0] == 0:
        return np.zeros(0, bool)
    return _segments_blocked(caster, np.ascontiguousarray(start.T), np.ascontiguousarray(end.T))


def _segments_blocked(caster, start, end):
    """Whether a triangle lies on each segment ``start -> end`` ((3, n) component arrays): (n,) bool.

    ``caster.occluded`` (the geometry stage's interface) on the segment's unit
    direction, stopped ``SHADOW_TMAX_SHRINK`` short of ``end`` so that the
    patch the segment ends on does not block it. A zero-length segment (two
    coincident sample points) has nothing in between.
    """
    seg = end - start
    length = np.sqrt(seg[0] * seg[0] + seg[1] * seg[1] + seg[2] * seg[2])
    d = np.where(length > 0.0, seg / np.where(length > 0.0, length, 1.0), np.array([[1.0], [0.0], [0.0]]))
    return caster.occluded(start.T, d.T, (1.0 - SHADOW_TMAX_SHRINK) * length)


def visibility_samples(F, tol):
    """(P,) the kernel-weighted samples ``Contour`` gives each partly blocked pair of unoccluded factor ``F`` (P,).

    The visible share ``v`` of ``S`` samples errs by up to ``sqrt(v (1 - v) / S)
    <= 1 / (2 sqrt(S))``, so the factor by ``F / (2 sqrt(S))``: each pair gets the
    fewest of ``VISIBILITY_LEVELS`` that bring that within ``tol``, the finest
    where none does.
    """
    out = np.full(F.shape, VISIBILITY_LEVELS[-1])
    for S in VISIBILITY_LEVELS[::-1]:
        out = np.where(F / (2.0 * math.sqrt(S)) <= tol, S, out)
    return out


def _apply_visibility(F, P, n, order, samples, patches, backend, progress, N, tol=None):
    """Multiply the upper triangle of ``F`` (sorted order) by each pair's visible fraction; rays cast.

    Sample points are kept as (3, s N) component arrays (sample-major), so a
    batch's segment ends are gathered straight into the (3, n) layout the
    back-ends cast from. With ``tol``, the pairs that a segment found blocked
    are measured again by ``kernel_visibility``, with ``visibility_samples(F, tol)``
    samples each (``Contour``).
    """
    vertices, faces = patches.mesh()
    eps = shadow_ray_offset(vertices)
    lifted = _sample_points(P, samples, order) + eps * n[:, None, :]  # (N, s, 3); shifts by original index
    lifted = np.ascontiguousarray(lifted.transpose(2, 1, 0).reshape(3, samples * N))  # [:, k N + i]
    n_pairs = int(np.count_nonzero(F))
    if n_pairs == 0:
        return 0
    caster = ray_backend(backend, vertices, faces, work=float(n_pairs) * samples * faces.shape[0], query="occluded")
    pair_batch = max(1, _RAY_BATCH // samples)
    k = np.arange(samples)
    rays = 0
    pending_i, pending_j, partial = [], [], []

    def flush():
        nonlocal rays
        if not pending_i:
            return
        ii, jj = np.concatenate(pending_i), np.concatenate(pending_j)
        pending_i.clear()
        pending_j.clear()
        shift = (order[ii] + order[jj]) % samples  # original indices: independent of the sort
        at_i = (k[:, None] * N + ii[None, :]).reshape(-1)  # (s P,): sample k of pair p at k P + p
        at_j = (((k[:, None] + shift[None, :]) % samples) * N + jj[None, :]).reshape(-1)
        blocked = _segments_blocked(caster, lifted[:, at_i], lifted[:, at_j]).reshape(samples, -1)
        if tol is not None:
            some = blocked.any(axis=0)
            partial.append((ii[some], jj[some], F[ii[some], jj[some]]))
        F[ii, jj] *= 1.0 - blocked.mean(axis=0)
        rays += at_i.size

    count = 0
    for lo in range(0, N, _ROW_BLOCK):
        hi = min(lo + _ROW_BLOCK, N)
        ii, jj = np.nonzero(F[lo:hi] > 0.0)
        pending_i.append(ii + lo)
        pending_j.append(jj)
        count += ii.size
        if count >= pair_batch:
            flush()
            count = 0
        if progress is not None:
            progress(N + hi, 2 * N)
    flush()
    if partial:
        rays += _measure_partial(F, P, n, [np.concatenate(a) for a in zip(*partial)], tol, caster, eps)
    return rays


def _measure_partial(F, P, n, pairs, tol, caster, eps):
    """``F[i, j] = F0 kernel_visibility`` for the partly blocked ``pairs = (i, j, F0)``, grouped by sample count; rays cast."""
    ii, jj, F0 = pairs
    rng = np.random.default_rng(VISIBILITY_SEED)
    counts = visibility_samples(F0, tol)
    rays = 0

    def blocked(start, end):
        nonlocal rays
        rays += start.shape[0]
        return points_blocked(caster, start, end)

    for S in VISIBILITY_LEVELS:
        at, batch = np.flatnonzero(counts == S), max(1, _RAY_BATCH // S)
        for lo in range(0, at.size, batch):
            k = at[lo : lo + batch]
            v = kernel_visibility(rng, blocked, P[ii[k]], n[ii[k]], P[jj[k]], n[jj[k]], S, eps)
            seen = np.isfinite(v)  # no facing point pair drawn: the segments' estimate stands
            F[ii[k][seen], jj[k][seen]] = F0[k][seen] * v[seen]
    return rays
