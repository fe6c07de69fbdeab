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

Written for one point and ``vmap``ped once by shading.py; the ``effects`` set
(static) decides which terms are traced at all, so a diffuse-only renderer has
no ``pow`` in its compiled code.

Neighbours: lights.py (``illuminate`` gives L and the arriving intensity),
materials.py, shading.py (decides *where* this is evaluated).
"""

from __future__ import annotations

import jax.numpy as jnp

from ._numerics import clamp_min, dot3, safe_norm, safe_normalize, safe_pow

__all__ = ["local_illumination", "specular_lobe", "apply_depth_cue"]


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


def local_illumination(p, n_hat, eye, material, lights, ambient, depth_cue, effects):
    """Ambient, diffuse and specular radiance leaving point ``p`` towards ``eye``.

    Args:
        p: (3,) the point (world space).
        n_hat: (3,) unit shading normal (a zero vector gives ambient only).
        eye: (3,) the camera's position.
        material: a ``Phong`` whose fields are this point's values.
        lights: tuple of ``AbstractLight``.
        ambient: an ``AmbientLight`` or None.
        depth_cue: a ``DepthCue`` or None.
        effects: frozenset of the terms to simulate (see ``scene.effects``).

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
        for light in lights:
            l_hat, intensity = light.illuminate(p)
            cos_theta = dot3(n_hat, l_hat)
            if want_diffuse:
                diff = diff + intensity * material.kd * clamp_min(cos_theta, 0.0)
            if want_specular:
                lobe = specular_lobe(material.form, n_hat, l_hat, v_hat, cos_theta, material.n)
                spec = spec + intensity * material.ks * lobe
    if "depth_cue" in effects and depth_cue is not None:
        amb, diff, spec, _ = apply_depth_cue((amb, diff, spec), safe_norm(to_eye), depth_cue)
    return amb, diff, spec


def apply_depth_cue(terms, distance, depth_cue):
    """Depth cueing ``I' = alpha(d) I + (1 - alpha(d)) I_dc`` of ``(ambient, diffuse, specular)``.

    Returns the three terms scaled by ``alpha`` and the blend term
    ``(1 - alpha) I_dc`` separately, so that both use the same ``alpha``.
    ``distance`` may carry leading axes (a whole image of eye distances).
    """
    alpha = depth_cue.alpha(distance)[..., None]
    return (*(alpha * t for t in terms), (1.0 - alpha) * depth_cue.color)
