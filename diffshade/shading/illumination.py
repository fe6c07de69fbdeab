"""The local illumination model at one point: what light leaves it towards the eye.

    I = I_a k_a + sum_lights f_att I_p [k_d cos(theta) + k_s cos^n(alpha)]      (classic Phong)

with ``cos(theta) = N.L`` and ``cos(alpha) = R.V``, ``R = 2 (N.L) N - L`` the mirror
direction of ``L``. Both light terms vanish when the light is below the surface
(``N.L <= 0``). The ``modified`` form replaces the specular term by
``k_s (n+2)/2 cos^n(alpha) cos(theta)`` (Mitsuba 0.6's normalised phong BRDF
``k_s (n+2)/(2 pi) cos^n(alpha)`` in the seed's units), and ``blinn`` uses
``(N.H)^n`` with the half vector ``H``. Depth cueing blends towards the cue
colour, ``I' = alpha(d_eye) I + (1 - alpha) I_dc`` (``apply_depth_cue``); the
renderer applies it per pixel, at the pixel's own eye distance, whatever the
shading algorithm, so the two weights always add up to one.

Area lights (``AreaLight``) are summed over their samples, each a point light
(lights.py gives the per-sample ``I_p,j / r_j^2``), so every specular form
follows from the same per-sample formula. Their *diffuse* term has a closed
form, used when shadows are not simulated: Lambert's polygon formula

    integral_A max(0, cos theta) cos theta' / r^2 dA = 1/2 sum_edges gamma_i (b_i x a_i)/|b_i x a_i| . N

(``a_i, b_i`` the unit vectors from the point to edge ``i``'s ends, ``gamma_i``
the angle between them; ``pi`` times the point-to-polygon form factor), with
the polygon clipped to the receiver's side of its tangent plane and zero
behind the (one-sided) emitter: ``lambert_polygon``. With shadows the
diffuse term is the sampled sum weighted by each sample's visibility.

``visibility`` (from the geometry stage, visibility.py): one entry per light,
a scalar for a delta light and ``(S,)`` for an area light, in {0, 1},
multiplying the intensity that arrives from that light or sample.

Written for one point and ``vmap``ped once by shading.py; the ``effects`` set
(static) decides which terms are traced at all, so a diffuse-only renderer has
no ``pow`` in its compiled code.

Neighbours: lights.py (``illuminate`` / ``illuminate_samples`` give L and the
arriving intensity), materials.py, _numerics.py (``angle_over_sin``: the
singular edge terms), shading.py (decides *where* this is evaluated).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._numerics import angle_over_sin, clamp_min, cross3, dot3, safe_div, safe_norm, safe_normalize, safe_pow
from ..scene import AreaLight

__all__ = ["local_illumination", "specular_lobe", "apply_depth_cue", "lambert_polygon"]


def specular_lobe(form, n_hat, l_hat, v_hat, cos_theta, exponent):
    """The specular factor multiplying ``k_s f_att I_p`` for one light (0 below the horizon).

    Args:
        form: ``"classic"``, ``"modified"`` or ``"blinn"``.
        n_hat, l_hat, v_hat: unit normal, direction to the light, direction to the eye.
        cos_theta: ``N.L`` (unclamped).
        exponent: the Phong exponent ``n``.
    """
    if form == "blinn":
        cos_alpha = dot3(n_hat, safe_normalize(l_hat + v_hat))
    else:
        r_hat = 2.0 * cos_theta * n_hat - l_hat
        cos_alpha = dot3(r_hat, v_hat)
    lobe = safe_pow(clamp_min(cos_alpha, 0.0), exponent)
    if form == "modified":
        lobe = 0.5 * (exponent + 2.0) * lobe * cos_theta
    return jnp.where(cos_theta > 0.0, lobe, 0.0)


def _edge_term(a, b, n_hat):
    """``gamma (b x a)/|b x a| . N`` for the edge seen from the origin as ``a -> b`` (relative vectors)."""
    a_hat, b_hat = safe_normalize(a), safe_normalize(b)
    c = cross3(b_hat, a_hat)
    return angle_over_sin(safe_norm(c), dot3(a_hat, b_hat)) * dot3(c, n_hat)


def lambert_polygon(p, n_hat, corners, n_emit):
    """``integral max(0, cos theta) cos theta' / r^2 dA`` over a one-sided convex polygon, exactly.

    Lambert's formula ``1/2 sum_i gamma_i u_i . N`` (see the module docstring)
    is the projected solid angle of the polygon, which equals the integral only
    for the part above the receiver's tangent plane; so the polygon is first
    clipped to ``(y - p) . N >= 0`` (Sutherland-Hodgman against one plane,
    written edge by edge with masks so it ``vmap``s: each original edge keeps
    its inside part, possibly empty, and one closing edge runs along the plane
    from the exit to the entry point; at most ``k + 1`` vertices). Zero when
    ``p`` is on or behind the emitter's plane (it emits on the ``n_emit`` side
    only).

    Args:
        p: (3,) receiving point; n_hat: (3,) its unit normal.
        corners: (k, 3) convex polygon, counter-clockwise seen from the side ``n_emit`` points to.
        n_emit: (3,) unit emitting normal.

    Returns:
        The scalar integral (``pi`` times the form factor from ``p`` to the polygon).
    """
    rel = corners - p  # (k, 3) corners relative to the receiver
    nxt = jnp.roll(rel, -1, axis=0)
    h, h_next = dot3(rel, n_hat), dot3(nxt, n_hat)  # heights above the tangent plane
    inside, inside_next = h >= 0.0, h_next >= 0.0
    t = safe_div(h, h - h_next)[:, None]  # where edge k crosses the plane (used only where it does)
    q = rel + t * (nxt - rel)
    start = jnp.where(inside[:, None], rel, q)
    end = jnp.where(inside_next[:, None], nxt, q)
    kept = inside | inside_next
    total = jnp.sum(jnp.where(kept, _edge_term(start, end, n_hat), 0.0))
    exits, entries = inside & ~inside_next, ~inside & inside_next
    q_exit = jnp.sum(jnp.where(exits[:, None], q, 0.0), axis=0)
    q_entry = jnp.sum(jnp.where(entries[:, None], q, 0.0), axis=0)
    total = total + jnp.where(jnp.any(exits), _edge_term(q_exit, q_entry, n_hat), 0.0)
    front = dot3(p - corners[0], n_emit) > 0.0
    return jnp.where(front, 0.5 * total, 0.0)


def local_illumination(p, n_hat, eye, material, lights, ambient, depth_cue, effects, visibility=None):
    """Ambient, diffuse and specular radiance leaving point ``p`` towards ``eye``.

    Args:
        p: (3,) the point (world space).
        n_hat: (3,) unit shading normal (a zero vector gives ambient only).
        eye: (3,) the camera's position.
        material: a ``Phong`` whose fields are this point's values.
        lights: tuple of ``AbstractLight``.
        ambient: an ``AmbientLight`` or None.
        depth_cue: a ``DepthCue`` or None.
        effects: frozenset of the terms to simulate (see ``scene.effects``). An
            ``AreaLight`` contributes only with ``"area"``; with ``"shadows"``
            its diffuse term is the sampled sum, else Lambert's exact formula.
        visibility: None (everything visible) or a tuple with one entry per
            light: a scalar for a delta light, (S,) for an area light.

    Returns:
        ``(ambient, diffuse, specular)``, each an RGB (3,) array.
    """
    zero = jnp.zeros(3, dtype=p.dtype)
    amb = ambient.intensity * material.ka if ("ambient" in effects and ambient is not None) else zero
    diff, spec = zero, zero
    to_eye = eye - p
    v_hat = safe_normalize(to_eye)
    want_diffuse, want_specular = "diffuse" in effects, "specular" in effects
    if want_diffuse or want_specular:
        for k, light in enumerate(lights):
            vis = None if visibility is None else visibility[k]
            if isinstance(light, AreaLight):
                if "area" not in effects:
                    continue
                d, s = _area_light(p, n_hat, v_hat, material, light, vis, effects)
                diff, spec = diff + d, spec + s
                continue
            l_hat, intensity = light.illuminate(p)
            if vis is not None:
                intensity = intensity * vis
            cos_theta = dot3(n_hat, l_hat)
            if want_diffuse:
                diff = diff + intensity * material.kd * clamp_min(cos_theta, 0.0)
            if want_specular:
                lobe = specular_lobe(material.form, n_hat, l_hat, v_hat, cos_theta, material.n)
                spec = spec + intensity * material.ks * lobe
    if "depth_cue" in effects and depth_cue is not None:
        amb, diff, spec, _ = apply_depth_cue((amb, diff, spec), safe_norm(to_eye), depth_cue)
    return amb, diff, spec


def _area_light(p, n_hat, v_hat, material, light, vis, effects):
    """Diffuse and specular from one ``AreaLight`` at ``p``: sampled sums, or the exact diffuse."""
    zero = jnp.zeros(3, dtype=p.dtype)
    diff, spec = zero, zero
    sampled_diffuse = "diffuse" in effects and "shadows" in effects
    if "diffuse" in effects and not sampled_diffuse:
        factor = lambert_polygon(p, n_hat, light.vertices, light.normal)
        diff = light.intensity * material.kd * (factor / jnp.pi)
    if sampled_diffuse or "specular" in effects:
        l_hat, intensity = light.illuminate_samples(p)  # (S, 3) each
        if vis is not None:
            intensity = intensity * vis[:, None]
        cos_theta = dot3(n_hat, l_hat)  # (S,)
        if sampled_diffuse:
            diff = material.kd * jnp.sum(intensity * clamp_min(cos_theta, 0.0)[:, None], axis=0)
        if "specular" in effects:
            lobe = jax.vmap(lambda l, c: specular_lobe(material.form, n_hat, l, v_hat, c, material.n))(l_hat, cos_theta)
            spec = material.ks * jnp.sum(intensity * lobe[:, None], axis=0)
    return diff, spec


def apply_depth_cue(terms, distance, depth_cue):
    """Depth cueing ``I' = alpha(d) I + (1 - alpha(d)) I_dc`` of ``(ambient, diffuse, specular)``.

    Returns the three terms scaled by ``alpha`` and the blend term
    ``(1 - alpha) I_dc`` separately, so that both use the same ``alpha``.
    ``distance`` may carry leading axes (a whole image of eye distances).
    """
    alpha = depth_cue.alpha(distance)[..., None]
    return (*(alpha * t for t in terms), (1.0 - alpha) * depth_cue.color)
