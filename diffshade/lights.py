"""Light sources: a closed set of equinox Modules, each answering one question.

A local light answers "what intensity arrives at point p, and from which
direction?" (`illuminate`), already including its distance attenuation and spot
falloff; `illumination.py` turns that into reflected light. Intensities are RGB
``I_p`` in the seed formula's units (DESIGN.md): a Mitsuba ``point``/``spot`` of
intensity ``I_m`` is ``I_p = I_m / pi``, a ``directional`` of irradiance ``E`` is
``E / pi``, a ``constant`` emitter of radiance ``L`` is an ambient ``I_a = L``.

Every field that is a number is a differentiable leaf; what selects code paths
(the spot profile) is static. Construction validates values (negative
intensities, negative attenuation coefficients, bad angles) and names the field.

Neighbours: _numerics.py (all clamps), illumination.py (uses `illuminate`),
scene.py (derives `effects` from which light types are present).
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from ._numerics import MIN_LIGHT_DISTANCE, clamp_min, dot3, safe_acos, safe_norm, safe_normalize, safe_pow

__all__ = [
    "AmbientLight",
    "DirectionalLight",
    "PointLight",
    "SpotLight",
    "Attenuation",
    "DepthCue",
    "AbstractLight",
    "rgb",
]


def _concrete(x):
    """``np.asarray(x)`` if ``x`` holds concrete values, else None (a tracer)."""
    try:
        return np.asarray(x, dtype=np.float64)
    except Exception:  # jax tracers refuse conversion; their values are checked elsewhere
        return None


def as_float(value):
    """``jnp.asarray`` keeping a floating dtype (float32 stays float32), else the default float."""
    arr = jnp.asarray(value)
    if not jnp.issubdtype(arr.dtype, jnp.floating):
        arr = arr.astype(jnp.result_type(float))
    return arr


def _checked(arr, name: str, shape: tuple, what: str):
    if arr.shape != shape:
        raise ValueError(f"{name} must be {what}, got shape {arr.shape}")
    c = _concrete(arr)
    if c is not None and not np.all(np.isfinite(c)):
        raise ValueError(f"{name} must be finite, got {c.tolist()}")
    return arr


def rgb(value, name: str):
    """An RGB triple from a scalar or a length-3 value, as a float array; checked finite."""
    arr = as_float(value)
    if arr.ndim == 0:
        arr = jnp.broadcast_to(arr, (3,))
    return _checked(arr, name, (3,), "a scalar or an RGB triple")


def vec3(value, name: str):
    """A finite 3-vector as a float array."""
    return _checked(as_float(value), name, (3,), "a 3-vector")


def direction3(value, name: str):
    """A finite, non-zero 3-vector (a direction; its length does not matter)."""
    arr = vec3(value, name)
    c = _concrete(arr)
    if c is not None and np.linalg.norm(c) == 0.0:
        raise ValueError(f"{name} must be non-zero")
    return arr


def scalar(value, name: str):
    """A finite scalar as a float array."""
    return _checked(as_float(value), name, (), "a scalar")


def nonnegative(arr, name: str):
    c = _concrete(arr)
    if c is not None and np.any(c < 0):
        raise ValueError(f"{name} must be non-negative, got {c.tolist()}")
    return arr


class Attenuation(eqx.Module):
    """Distance attenuation ``f_att(d) = 1 / (c + l d + q d^2)``.

    The default ``c = 0, l = 0, q = 1`` is the inverse-square law, which is what a
    Mitsuba point light does. The overall scale of (c, l, q) trades off exactly
    against the light's intensity and the material's k_d (only their ratio is
    seen), so a fit must fix one of them.

    ``d`` is clamped to at least ``MIN_LIGHT_DISTANCE`` (1e-4) so that a light at
    the surface with ``c = 0`` gives a large finite value instead of inf.
    """

    c: jnp.ndarray
    l: jnp.ndarray
    q: jnp.ndarray

    def __init__(self, c=0.0, l=0.0, q=1.0):
        self.c = nonnegative(scalar(c, "Attenuation.c"), "Attenuation.c")
        self.l = nonnegative(scalar(l, "Attenuation.l"), "Attenuation.l")
        self.q = nonnegative(scalar(q, "Attenuation.q"), "Attenuation.q")
        vals = [_concrete(x) for x in (self.c, self.l, self.q)]
        if all(v is not None for v in vals) and all(float(v) == 0.0 for v in vals):
            raise ValueError("Attenuation: c, l and q are all zero; f_att = 1/(c + l d + q d^2) would be infinite")

    def __call__(self, d):
        d = clamp_min(d, MIN_LIGHT_DISTANCE)
        return 1.0 / (self.c + self.l * d + self.q * d * d)


class AmbientLight(eqx.Module):
    """Uniform ambient light ``I_a`` (RGB): contributes ``I_a k_a`` everywhere."""

    intensity: jnp.ndarray

    def __init__(self, intensity=0.1):
        self.intensity = nonnegative(rgb(intensity, "AmbientLight.intensity"), "AmbientLight.intensity")


class AbstractLight(eqx.Module):
    """A light with a direction at each point: directional, point or spot.

    ``illuminate(p) -> (l, I)``: ``l`` the unit vector from ``p`` towards the
    light, ``I`` the RGB intensity arriving (``f_att * falloff * I_p``).
    ``effects`` names what evaluating it costs (``attenuation``, ``spot``).
    """

    intensity: eqx.AbstractVar[jnp.ndarray]

    def illuminate(self, p):
        raise NotImplementedError

    @property
    def effects(self) -> frozenset:
        return frozenset()


class DirectionalLight(AbstractLight):
    """Light from infinitely far away, travelling along ``direction`` (Mitsuba's convention)."""

    direction: jnp.ndarray
    intensity: jnp.ndarray

    def __init__(self, direction=(0.0, 0.0, -1.0), intensity=1.0):
        self.direction = direction3(direction, "DirectionalLight.direction")
        self.intensity = nonnegative(rgb(intensity, "DirectionalLight.intensity"), "DirectionalLight.intensity")

    def illuminate(self, p):
        return -safe_normalize(self.direction), self.intensity


class PointLight(AbstractLight):
    """An isotropic point light at ``position`` with distance ``attenuation``."""

    position: jnp.ndarray
    intensity: jnp.ndarray
    attenuation: Attenuation

    def __init__(self, position=(0.0, 0.0, 5.0), intensity=1.0, attenuation=None):
        self.position = vec3(position, "PointLight.position")
        self.intensity = nonnegative(rgb(intensity, "PointLight.intensity"), "PointLight.intensity")
        self.attenuation = Attenuation() if attenuation is None else attenuation

    def illuminate(self, p):
        to_light = self.position - p
        return safe_normalize(to_light), self.attenuation(safe_norm(to_light)) * self.intensity

    @property
    def effects(self):
        return frozenset({"attenuation"})


_SPOT_PROFILES = ("warn", "mitsuba")


class SpotLight(AbstractLight):
    """A point light restricted to a cone about ``direction``.

    Two falloff profiles, picked by value (``profile``, static):

    - ``"warn"`` (Warn 1983): ``cos^p(gamma)`` where ``gamma`` is the angle between
      the spot axis and the direction to the lit point, and 0 outside
      ``cutoff_angle``.
    - ``"mitsuba"`` (Mitsuba 3's ``spot``): 1 inside ``beam_width``, falling linearly
      *in angle* to 0 at ``cutoff_angle``.

    Angles in degrees. Mitsuba's defaults: ``cutoff_angle = 20``,
    ``beam_width = 0.75 * cutoff_angle``.
    """

    position: jnp.ndarray
    direction: jnp.ndarray
    intensity: jnp.ndarray
    attenuation: Attenuation
    exponent: jnp.ndarray
    cutoff_angle: jnp.ndarray
    beam_width: jnp.ndarray
    profile: str = eqx.field(static=True)

    def __init__(
        self,
        position=(0.0, 0.0, 5.0),
        direction=(0.0, 0.0, -1.0),
        intensity=1.0,
        attenuation=None,
        *,
        profile="mitsuba",
        cutoff_angle=20.0,
        beam_width=None,
        exponent=1.0,
    ):
        if profile not in _SPOT_PROFILES:
            raise ValueError(f"SpotLight.profile must be one of {_SPOT_PROFILES}, got {profile!r}")
        self.position = vec3(position, "SpotLight.position")
        self.direction = direction3(direction, "SpotLight.direction")
        self.intensity = nonnegative(rgb(intensity, "SpotLight.intensity"), "SpotLight.intensity")
        self.attenuation = Attenuation() if attenuation is None else attenuation
        self.profile = profile
        self.cutoff_angle = scalar(cutoff_angle, "SpotLight.cutoff_angle")
        bw = 0.75 * self.cutoff_angle if beam_width is None else beam_width
        self.beam_width = scalar(bw, "SpotLight.beam_width")
        self.exponent = nonnegative(scalar(exponent, "SpotLight.exponent"), "SpotLight.exponent")
        co, bwc = _concrete(self.cutoff_angle), _concrete(self.beam_width)
        if co is not None and not (0.0 < co <= 90.0):
            raise ValueError(f"SpotLight.cutoff_angle must be in (0, 90] degrees, got {float(co)}")
        if co is not None and bwc is not None and profile == "mitsuba" and not (0.0 <= bwc < co):
            raise ValueError(f"SpotLight.beam_width must be in [0, cutoff_angle) = [0, {float(co)}), got {float(bwc)}")

    def falloff(self, cos_gamma):
        """Spot profile as a function of the cosine of the off-axis angle."""
        cos_cutoff = jnp.cos(jnp.deg2rad(self.cutoff_angle))
        inside = cos_gamma > cos_cutoff
        if self.profile == "warn":
            shape = safe_pow(cos_gamma, self.exponent)
        else:
            gamma = safe_acos(cos_gamma)
            cutoff = jnp.deg2rad(self.cutoff_angle)
            beam = jnp.deg2rad(self.beam_width)
            ramp = (cutoff - gamma) / (cutoff - beam)
            shape = jnp.where(gamma <= beam, 1.0, ramp)
        return jnp.where(inside, shape, 0.0)

    def illuminate(self, p):
        to_light = self.position - p
        l = safe_normalize(to_light)
        cos_gamma = -dot3(l, safe_normalize(self.direction))
        f = self.attenuation(safe_norm(to_light)) * self.falloff(cos_gamma)
        return l, f * self.intensity

    @property
    def effects(self):
        return frozenset({"attenuation", "spot"})


class DepthCue(eqx.Module):
    """Depth cueing: ``I' = alpha(d) I + (1 - alpha(d)) I_dc`` with ``d`` the distance to the eye.

    ``alpha`` is ``alpha_near`` up to ``near``, ``alpha_far`` beyond ``far`` and linear
    in between, like OpenGL's linear fog. ``color`` (``I_dc``) defaults to black,
    which gives ``I' = alpha(d) I``.
    """

    near: jnp.ndarray
    far: jnp.ndarray
    alpha_near: jnp.ndarray
    alpha_far: jnp.ndarray
    color: jnp.ndarray

    def __init__(self, near=1.0, far=10.0, alpha_near=1.0, alpha_far=0.0, color=0.0):
        self.near = scalar(near, "DepthCue.near")
        self.far = scalar(far, "DepthCue.far")
        self.alpha_near = scalar(alpha_near, "DepthCue.alpha_near")
        self.alpha_far = scalar(alpha_far, "DepthCue.alpha_far")
        self.color = nonnegative(rgb(color, "DepthCue.color"), "DepthCue.color")
        n, f = _concrete(self.near), _concrete(self.far)
        if n is not None and f is not None and not (0.0 <= n < f):
            raise ValueError(f"DepthCue: need 0 <= near < far, got near={float(n)}, far={float(f)}")
        for name in ("alpha_near", "alpha_far"):
            a = _concrete(getattr(self, name))
            if a is not None and not (0.0 <= a <= 1.0):
                raise ValueError(f"DepthCue.{name} must be in [0, 1], got {float(a)}")

    def alpha(self, d):
        s = jnp.clip((d - self.near) / (self.far - self.near), 0.0, 1.0)
        return self.alpha_near + s * (self.alpha_far - self.alpha_near)

