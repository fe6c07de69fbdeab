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
diffuse term is that exact term times the visible share of the sampled sum
(``sum_j w_j v_j / sum_j w_j``, ``w_j`` sample ``j``'s unshadowed diffuse
contribution, ``v_j`` its visibility): exact wherever the light is wholly
visible or wholly hidden, sampled only in penumbrae. A light with more
polygons than samples (a sphere emitter's triangles) keeps the sampled sum,
whose cost does not grow with its triangle count.

``visibility`` (from the geometry stage, ``diffshade.visibility.shadow_visibility``): one entry per light,
a scalar for a delta light and ``(S,)`` for an area light, in {0, 1},
multiplying the intensity that arrives from that light or sample.

Written for one point and ``vmap``ped once by shading.py; the ``effects`` set
(static) decides which terms are traced at all, so a diffuse-only renderer has
no ``pow`` in its compiled code.

Neighbours: ``diffshade.scene`` (lights: ``illuminate`` / ``illuminate_samples``
give L and the arriving intensity; materials), ``diffshade/_lambert.py``
(Lambert's contour kernel, shared with radiosity's form factors),
``_numerics.py``, ``algorithms.py`` (decides *where* this is evaluated, and
applies the depth cue per pixel in a rendered image).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from .._lambert import components, projected_solid_angle
from .._numerics import clamp_min, dot3, safe_div, safe_norm, safe_normalize, safe_pow
from ..scene import AREA_LIGHTS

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


def lambert_polygon(p, n_hat, corners, n_emit):
    """``integral max(0, cos theta) cos theta' / r^2 dA`` over a one-sided convex polygon, exactly.

    Lambert's formula ``1/2 sum_i gamma_i u_i . N`` (see the module docstring)
    over the polygon clipped to the receiver's side of its tangent plane
    (``_lambert.projected_solid_angle``, the kernel radiosity's form factors
    use too). Zero when ``p`` is on or behind the emitter's plane (it emits on
    the ``n_emit`` side only).

    Args:
        p: (3,) receiving point; n_hat: (3,) its unit normal.
        corners: (k, 3) convex polygon, counter-clockwise seen from the side ``n_emit`` points to.
        n_emit: (3,) unit emitting normal.

    Returns:
        The scalar integral (``pi`` times the form factor from ``p`` to the polygon).
    """
    polygon = [components(corners[i]) for i in range(corners.shape[0])]
    return projected_solid_angle(components(p), components(n_hat), polygon, components(n_emit))


def local_illumination(p, n_hat, eye, material, lights, ambient, depth_cue, effects, visibility=None):
    """Ambient, diffuse and specular radiance leaving point ``p`` towards ``eye``.

    Args:
        p: (3,) the point (world space).
        n_hat: (3,) unit shading normal (a zero vector gives ambient only).
        eye: (3,) the camera's position.
        material: a ``Phong`` whose fields are this point's values.
        lights: tuple of ``AbstractLight``.
        ambient: an ``AmbientLight`` or None.
        depth_cue: a ``DepthCue`` or None (the renderer passes None and applies
            it per pixel, ``algorithms.shade_components``, with the same formula).
        effects: frozenset of the terms to simulate (see ``scene.effects``). An
            ``AreaLight`` contributes only with ``"area"``; with ``"shadows"``
            its diffuse term is the sampled sum, else Lambert's exact formula.
        visibility: None (everything visible) or a tuple with one entry per
            light: a scalar for a delta light, (S,) for an area light; or, per
            channel, (3,) and (S, 3) (light through transparent shapes).

    Returns:
        ``(ambient, diffuse, specular)``, each an RGB (3,) array. With a depth
        cue each is scaled by ``alpha(|eye - p|)`` and the blend term
        ``(1 - alpha) I_dc`` is added to the ambient one (like ambient light it
        comes from no light and no direction), so that the sum is the cued
        intensity ``I' = alpha I + (1 - alpha) I_dc``.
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
            if isinstance(light, AREA_LIGHTS):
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
        amb, diff, spec, fog = apply_depth_cue((amb, diff, spec), safe_norm(to_eye), depth_cue)
        amb = amb + fog
    return amb, diff, spec


def _area_light(p, n_hat, v_hat, material, light, vis, effects):
    """Diffuse and specular from one area light (``AREA_LIGHTS``) at ``p``: sampled sums, or the exact diffuse."""
    zero = jnp.zeros(3, dtype=p.dtype)
    diff, spec = zero, zero
    shadowed = "diffuse" in effects and "shadows" in effects
    corners, normals = light.polygons()
    # the exact diffuse term, unless its polygons cost more than the samples (a sphere's 20480 triangles)
    exact = "diffuse" in effects and (not shadowed or corners.shape[0] <= light.num_samples)
    if exact:  # Lambert's formula per polygon, summed
        factor = jnp.sum(jax.vmap(lambda c, n: lambert_polygon(p, n_hat, c, n))(corners, normals))
        diff = light.intensity * material.kd * (factor / jnp.pi)
    if shadowed or "specular" in effects:
        l_hat, unshadowed = light.illuminate_samples(p)  # (S, 3) each
        # per sample, or per sample and channel (the ray tracer's shadows through transparent shapes)
        intensity = unshadowed if vis is None else unshadowed * (vis if vis.ndim == 2 else vis[:, None])
        cos_theta = dot3(n_hat, l_hat)  # (S,)
        if shadowed:
            cos_plus = clamp_min(cos_theta, 0.0)[:, None]
            sampled = jnp.sum(intensity * cos_plus, axis=0)
            if exact:  # the exact term times the samples' visible share of it (ratio estimator)
                diff = diff * safe_div(sampled, jnp.sum(unshadowed * cos_plus, axis=0))
            else:
                diff = material.kd * sampled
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
