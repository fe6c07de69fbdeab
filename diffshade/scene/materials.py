"""Materials: the Phong family (classic, modified, Blinn) and the Lambertian special case.

Materials hold *physical* values (k_a, k_d, k_s >= 0, n >= 1); the fit, not the
renderer, owns any map to unconstrained parameters. ``form`` picks the specular
lobe by value and is static, so a compiled renderer contains only the forms its
scene uses. The lobes themselves are in shading/illumination.py.

Neighbours: lights.py (shared validation helpers), shading/illumination.py (evaluates
these), mitsuba/ (a Mitsuba ``diffuse`` of reflectance rho is
``Phong(ka=rho, kd=rho, ks=0)``).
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
    form: str = eqx.field(static=True)

    def __init__(self, kd=0.5, ks=0.0, n=10.0, ka=None, *, form="classic"):
        if form not in PHONG_FORMS:
            raise ValueError(f"Phong.form must be one of {PHONG_FORMS}, got {form!r}")
        self.kd = nonnegative(rgb(kd, "Phong.kd"), "Phong.kd")
        self.ka = nonnegative(rgb(self.kd if ka is None else ka, "Phong.ka"), "Phong.ka")
        self.ks = nonnegative(rgb(ks, "Phong.ks"), "Phong.ks")
        self.n = scalar(n, "Phong.n")
        c = concrete(self.n)
        if c is not None and c < 1.0:
            raise ValueError(f"Phong.n must be >= 1, got {float(c)}")
        self.form = form
        for name in ("kd", "ks") if ka is None else ("kd", "ka", "ks"):  # a default ka is kd: said once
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


def lambertian(reflectance=0.5) -> Phong:
    """A Lambertian (Mitsuba ``diffuse``) material: ``ka = kd = reflectance``, ``ks = 0``."""
    return Phong(kd=reflectance, ka=reflectance, ks=0.0)
