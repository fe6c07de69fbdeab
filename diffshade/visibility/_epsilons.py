"""Every epsilon and offset of the ray queries, in one place, each with its reason.

The geometry stage's ray back-ends (``_backends.py``: the pure-JAX kernel of
``_jax_rays.py``, the z-buffer of ``_raster.py``, Mitsuba's BVH in
``_mitsuba.py``) and their callers (shadow rays in ``_gbuffer.py``,
radiosity's segment visibility and hemicube) read their tolerances from here,
so that a change of one is one edit and the reasons sit side by side.

Two kinds:

- *Offsets* move a ray's ends off the surfaces they lie on, so that the
  surface a ray leaves or aims at is not taken for a blocker
  (``shadow_ray_offset``, ``SHADOW_TMAX_SHRINK``, Mitsuba's ``RAY_EPSILON``).
- *Tolerances* of the ray/triangle tests themselves (``BARY_EPS``,
  ``DET_REL_EPS``, the z-buffer's ``T_MIN_REL_EPS`` and ``NEAR_PLANE_REL``).
  The ray/sphere test (``_jax_rays.sphere_roots``) needs none: its roots are
  stable, it has no shared edges to close (a tangent ray, ``disc = 0``, hits),
  and it bounds ``t`` as the triangle test does, ``0 < t < tmax``.

Neighbours: ``_backends.py`` (the interface), ``_jax_rays.py``, ``_raster.py``,
``_mitsuba.py``, ``_gbuffer.py``.
"""

from __future__ import annotations

import numpy as np

__all__ = [
    "SHADOW_RAY_OFFSET",
    "SHADOW_TMAX_SHRINK",
    "BARY_EPS",
    "DET_REL_EPS",
    "T_MIN_REL_EPS",
    "NEAR_PLANE_REL",
    "RAY_EPSILON",
    "shadow_ray_offset",
]

#: Shadow rays (and radiosity's visibility segments and hemicube rays) start
#: ``eps = SHADOW_RAY_OFFSET * (1 + max |vertex coordinate|)`` off the surface
#: (see ``shadow_ray_offset`` for why this size).
SHADOW_RAY_OFFSET = 1e-4

#: A shadow ray to a point at distance ``r`` stops at ``(1 - SHADOW_TMAX_SHRINK) r``,
#: so the surface the light sits on (an area light's own shape, the far patch
#: of a radiosity segment) does not block it.
SHADOW_TMAX_SHRINK = 1e-4

#: Barycentric slack of the brute-force ray/triangle test: triangles are
#: widened by this (relative to their own size) so that a ray through the
#: shared edge of a closed mesh cannot slip between its two triangles through
#: rounding. 1e-9 is ~1e7 float64 ulps, far above the rounding of ``u, v`` and
#: far below any visible size.
BARY_EPS = 1e-9

#: A ray whose direction has ``|n_hat . d| <= DET_REL_EPS`` (``n_hat`` the
#: triangle's unit normal) runs parallel to the triangle's plane and does not
#: hit it: there the hit point would be decided by rounding (and a ray grazing
#: a plane it starts on is exactly the case shadow rays must not report).
DET_REL_EPS = 1e-12

#: The z-buffer's ``t_min`` of a face is this many machine epsilons (of the
#: compute dtype) times the largest distance from the camera origin to one of
#: its vertices: relative to the face's distance it only rejects hits lost in
#: rounding at the camera origin.
T_MIN_REL_EPS = 64.0

#: A vertex with depth ``<= NEAR_PLANE_REL * |v - o|`` counts as on/behind the
#: camera plane: its projection is unbounded or unreliable, so the z-buffer
#: sends its triangle to every tile. (Above this the projection is at most
#: ~1e6 / tan(fov/2) film widths away and accurate to far below the one-pixel
#: padding.)
NEAR_PLANE_REL = 1e-6

#: Mitsuba's ``math::RayEpsilon<float>`` (1500 float32 epsilons, ~8.9e-5): the
#: relative offset with which Mitsuba spawns rays off surfaces, its margin for
#: float32 rounding of hit points. Mitsuba's ``occluded`` ignores hits within
#: ``RAY_EPSILON * (1 + max |coordinate|)`` of either end of a shadow ray, so
#: that the surface the ray starts or ends on, which float32 rounding can put
#: ``~1e-7 |x|`` to either side of the end point, is not taken for a blocker.
RAY_EPSILON = 1500.0 * float(np.finfo(np.float32).eps)


def shadow_ray_offset(vertices) -> float:
    """The distance shadow rays start off their surface: ``1e-4 (1 + max |vertex coordinate|)``.

    Why this size: the ray must start clear of its own triangle (no "acne": a
    ray re-hitting the surface it leaves at ``t ~ 0`` through rounding) on
    either side of a floating-point grid whose spacing grows with the
    coordinates' magnitude, hence the ``max |x|`` term; the ``1 +`` keeps it
    from vanishing for a scene around the origin. It must also be small
    against every gap light can pass through: at ~2e-4 scene units for unit
    scenes it is. Leaving along the normal on the side facing the light makes
    the offset ray start above a flat surface (no acne on planes at any
    grazing angle) and outside every neighbouring face's plane on a convex
    mesh (no acne on tessellated spheres); in a closed occluder resting on a
    surface a ray that starts inside the occluder still has to leave it
    through one of its faces (two-sided test), so no light leaks at contact.
    """
    v = np.asarray(vertices, dtype=np.float64)
    return SHADOW_RAY_OFFSET * (1.0 + (float(np.abs(v).max()) if v.size else 0.0))
