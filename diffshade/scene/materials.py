"""Materials: the Phong family (classic, modified, Blinn) and the Lambertian special case.

Materials hold *physical* values (k_a, k_d, k_s >= 0, n >= 1); the fit, not the
renderer, owns any map to unconstrained parameters. ``form`` picks the specular
lobe by value and is static, so a compiled renderer contains only the forms its
scene uses. The lobes themselves are in shading/illumination.py.

The ray tracer's values (``diffshade.raytrace``) sit on the same material:
``kr`` (ideal mirror reflection), ``kt`` (transmission) and the index of
refraction ``ior`` (of the inside, the outside being vacuum). With the static
``fresnel=False`` (the seed's constants) a node's reflected ray carries ``kr``
and its transmitted ray ``kt``; with ``fresnel=True`` they carry ``F`` and
``1 - F``, the exact unpolarised dielectric reflectance at that node's angle
(``kr``, ``kt`` unused but for ``kt != 0`` marking the surface transparent).
``ior = 1`` is a transparent surface that does not bend rays: the seed's
interpolated transparency ``I = (1 - k_t) I_1 + k_t I_2`` when ``kd = 1 - kt``.
The rasterizer ignores all three (it warns).

Neighbours: lights.py (shared validation helpers), shading/illumination.py (evaluates
these), mitsuba/ (a Mitsuba ``diffuse`` of reflectance rho is
``Phong(ka=rho, kd=rho, ks=0)``), raytrace/ (``kr``, ``kt``, ``ior``).
"""

from __future__ import annotations

import warnings

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .lights import concrete, nonnegative, rgb, scalar

__all__ = ["Phong", "lambertian", "PHONG_FORMS"]

#: ``classic``: k_s cos^n(alpha) (no cosine factor; the seed formula, the default).
#: ``modified``: Mitsuba 0.6's physically plausible phong, BRDF k_s (n+2)/(2 pi) cos^n(alpha),
#: which in the seed's units (I_p = I_m / pi) is the bracket term k_s (n+2)/2 cos^n(alpha) cos(theta).
#: ``blinn``: k_s (N.H)^n with the half vector H = normalize(L + V).
PHONG_FORMS = ("classic", "modified", "blinn")


class Phong(eqx.Module):
    """Phong material: ambient ``ka``, diffuse ``kd``, specular ``ks`` (RGB) and exponent ``n``.

    ``I = I_a k_a + sum_lights f_att I_p [k_d cos(theta) + k_s cos^n(alpha)]`` for the
    classic form; see ``PHONG_FORMS`` for the others. ``ka`` defaults to ``kd``,
    as Mitsuba's diffuse material implies under a constant emitter.
    """

    ka: jnp.ndarray
    kd: jnp.ndarray
    ks: jnp.ndarray
    n: jnp.ndarray
    kr: jnp.ndarray
    kt: jnp.ndarray
    ior: jnp.ndarray
    form: str = eqx.field(static=True)
    fresnel: bool = eqx.field(static=True)

    def __init__(self, kd=0.5, ks=0.0, n=10.0, ka=None, *, form="classic", kr=0.0, kt=0.0, ior=1.0, fresnel=False):
        if form not in PHONG_FORMS:
            raise ValueError(f"Phong.form must be one of {PHONG_FORMS}, got {form!r}")
        if not isinstance(fresnel, bool):
            raise TypeError(f"Phong.fresnel must be True or False, got {fresnel!r}")
        self.kr = nonnegative(rgb(kr, "Phong.kr"), "Phong.kr")
        self.kt = nonnegative(rgb(kt, "Phong.kt"), "Phong.kt")
        self.ior = scalar(ior, "Phong.ior")
        c = concrete(self.ior)
        if c is not None and c <= 0.0:
            raise ValueError(f"Phong.ior must be > 0 (the inside's index of refraction over the outside's), got {float(c)}")
        self.fresnel = fresnel
        self.kd = nonnegative(rgb(kd, "Phong.kd"), "Phong.kd")
        self.ka = nonnegative(rgb(self.kd if ka is None else ka, "Phong.ka"), "Phong.ka")
        self.ks = nonnegative(rgb(ks, "Phong.ks"), "Phong.ks")
        self.n = scalar(n, "Phong.n")
        c = concrete(self.n)
        if c is not None and c < 1.0:
            raise ValueError(f"Phong.n must be >= 1, got {float(c)}")
        self.form = form
        for name in ("kd", "ks", "kr", "kt") if ka is None else ("kd", "ka", "ks", "kr", "kt"):  # a default ka is kd: said once
            value = concrete(getattr(self, name))
            if value is not None and np.any(value > 1.0):
                warnings.warn(
                    f"Phong.{name} = {np.asarray(value).tolist()} exceeds 1: the material reflects more light "
                    "than it receives (a physical reflectance lies in [0, 1])",
                    UserWarning,
                    stacklevel=2,
                )

    @property
    def has_specular(self) -> bool:
        """False only when ks is concretely zero (a traced ks counts as present)."""
        c = concrete(self.ks)
        return c is None or bool(np.any(c != 0.0))

    @property
    def has_transmission(self) -> bool:
        """False only when kt is concretely zero: no ray goes through this surface."""
        c = concrete(self.kt)
        return c is None or bool(np.any(c != 0.0))

    @property
    def has_reflection(self) -> bool:
        """Whether a mirror ray leaves this surface: kr not concretely zero, or Fresnel on a transparent surface."""
        c = concrete(self.kr)
        return c is None or bool(np.any(c != 0.0)) or (self.fresnel and self.has_transmission)


def lambertian(reflectance=0.5) -> Phong:
    """A Lambertian (Mitsuba ``diffuse``) material: ``ka = kd = reflectance``, ``ks = 0``."""
    return Phong(kd=reflectance, ka=reflectance, ks=0.0)
