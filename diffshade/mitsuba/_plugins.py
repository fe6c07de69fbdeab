"""Mitsuba 3 Python plugins for the models Mitsuba lacks: a ``phong`` BSDF and an ``attenuated_point`` emitter.

They let Mitsuba render exactly what diffshade computes, so diffshade's Phong
forms and its ``1 / (c + l d + q d^2)`` attenuation can be cross-checked
against Mitsuba renders, and so a scene that uses them loads in both.
``register(variant)`` registers both for one Mitsuba variant
(``PLUGIN_VARIANTS`` are the ones diffshade uses); ``import diffshade.mitsuba``
calls it.

``phong`` (BSDF). Properties: ``diffuse_reflectance`` k_d (rgb, default 0.5),
``specular_reflectance`` k_s (rgb, default 0.2), ``exponent`` n (float >= 1,
default 30), ``ambient_reflectance`` k_a (rgb, default k_d; stored for
diffshade's loader, not used in rendering) and ``form`` (``"classic"``,
``"modified"`` or ``"blinn"``). Reflectances are constants (a float, an rgb, or
a texture that is not spatially varying) and must be >= 0. In the local
shading frame, with ``wi`` towards the viewer, ``wo`` towards the light,
``cos_theta = wo.z`` and R the mirror image of ``wo``, ``eval`` returns
BRDF x cos_theta (Mitsuba's convention)::

    classic:  k_d/pi cos_theta + k_s/pi cos^n(alpha)                  cos(alpha) = max(0, R . wi)
    modified: k_d/pi cos_theta + k_s (n+2)/(2 pi) cos^n(alpha) cos_theta
    blinn:    k_d/pi cos_theta + k_s/pi (N . H)^n                     H = normalize(wi + wo)

which is DESIGN.md's ``I_p [k_d cos(theta) + k_s cos^n(alpha)]`` under a Mitsuba
point light of intensity I_m = pi I_p. It is one-sided like Mitsuba's
``diffuse``: 0 when either direction is below the surface.

``mi.traverse`` keys of a ``phong`` BSDF (under the usual ``<shape id>.bsdf.``
prefix in a scene): ``diffuse_reflectance``, ``specular_reflectance``,
``ambient_reflectance`` (``Color3f``, all three), ``exponent`` (``Float``).
``ambient_reflectance`` is flagged non-differentiable (nothing renders with
it). The form, a string, cannot be a traversed parameter: read it as the
Python attribute ``bsdf.form`` (``scene.shapes()[i].bsdf()`` returns the Python
object, so the attribute is there).

``attenuated_point`` (emitter). Properties: ``position`` (point; or a
``to_world`` whose translation is the position, as for Mitsuba's ``point``),
``intensity`` I_m (rgb, Mitsuba's point-light units, default 1), ``c``, ``l``,
``q`` (floats >= 0, default 0, 0, 1, not all 0). Radiance arriving from it at
distance d is ``I_m / (c + l d + q d^2)``, with d clamped to at least
``MIN_LIGHT_DISTANCE`` (diffshade's 1e-4) so a light at the surface is finite.
With the default (0, 0, 1) it is exactly Mitsuba's ``point``. Its
``mi.traverse`` keys: ``position`` (``Point3f``), ``intensity`` (``Color3f``),
``c``, ``l``, ``q`` (``Float``).

All singular maths here (pow at 0, normalising a zero vector, dividing by a
vanishing pdf or distance) goes through the small Dr.Jit helpers below, which
mirror diffshade/_numerics.py (same placeholder-in-the-unsafe-branch pattern);
they cannot reuse it because these functions run on Dr.Jit arrays.

Neighbours: _load.py (reads the traversed values back into diffshade's
``Phong`` and ``PointLight``), _export.py (writes scenes that use these
plugins), materials.py and lights.py (the same models in JAX).
"""

from __future__ import annotations

import importlib
import math
import types

import drjit as dr
import mitsuba as mi
import numpy as np

from .._numerics import MIN_LIGHT_DISTANCE

__all__ = ["register", "PLUGIN_VARIANTS", "PHONG_FORMS"]

#: The Mitsuba variants diffshade uses: ``scalar_rgb`` (tests, one ray at a time)
#: and ``llvm_ad_rgb`` (reference renders).
PLUGIN_VARIANTS = ("scalar_rgb", "llvm_ad_rgb")

#: The ``form`` values of the ``phong`` BSDF (the same as diffshade.materials.PHONG_FORMS).
PHONG_FORMS = ("classic", "modified", "blinn")

# The plugin classes of each registered variant, (PhongBSDF, AttenuatedPointEmitter).
# Mitsuba keeps one plugin registry per variant; the classes are built once per
# variant, when it is registered, and every instance Mitsuba creates is one of
# them (building classes per instance would redefine the Dr.Jit code each time).
_CLASSES: dict[str, tuple[type, type]] = {}

# Smallest positive normal float32: Mitsuba's rgb variants compute in single
# precision, so this plays the role of _numerics.tiny.
_TINY32 = 1.1754944e-38


def register(variant: str | None = None) -> None:
    """Register diffshade's plugins ("phong" BSDF, "attenuated_point" emitter) for `variant` (default: the current one).

    Idempotent per variant; restores the previously set variant.

    ``mi.register_bsdf`` / ``mi.register_emitter`` register for the *current*
    variant, and a Python plugin must subclass that variant's ``mi.BSDF`` /
    ``mi.Emitter``, so the classes are built by a factory after the variant is
    set, binding that variant's module (so they keep working if the current
    variant changes later). If no variant was set before, the registered one
    stays set (Mitsuba cannot unset a variant).

    Args:
        variant: a Mitsuba variant name, e.g. ``"llvm_ad_rgb"``; None means
            ``mi.variant()``, which must then be set.
    """
    previous = mi.variant()
    if variant is None:
        if previous is None:
            raise ValueError(
                "register(): no Mitsuba variant is set; pass variant=... (diffshade uses "
                f"{PLUGIN_VARIANTS})"
            )
        variant = previous
    if not isinstance(variant, str) or variant not in mi.variants():
        raise ValueError(f"register(): unknown Mitsuba variant {variant!r}; available: {mi.variants()}")
    if not variant.endswith("_rgb"):
        # The plugins hold RGB colours (Color3f); spectral and mono variants would
        # need a spectral upsampling of k_d, k_s and I_m that diffshade does not model.
        raise ValueError(f"register(): diffshade's plugins support RGB variants only, got {variant!r}")
    if variant in _CLASSES:
        return
    try:
        try:
            mi.set_variant(variant)
        except ImportError as e:  # a variant built in but whose back-end is missing (cuda_* without a GPU)
            raise ValueError(
                f"Mitsuba variant {variant!r} cannot run on this machine ({str(e).splitlines()[0]}); "
                "use llvm_ad_rgb (the CPU) or scalar_rgb"
            ) from e
        m = importlib.import_module(f"mitsuba.{variant}")
        phong_cls, point_cls = _make_classes(m)
        m.register_bsdf("phong", phong_cls)
        m.register_emitter("attenuated_point", point_cls)
        _CLASSES[variant] = (phong_cls, point_cls)
    finally:
        if previous is not None and previous != variant:
            mi.set_variant(previous)


# --- property parsing (plain Python, run once per plugin instance) -----------


def _floats(value) -> list[float]:
    """A Dr.Jit / Mitsuba colour or vector (scalar or width-1 JIT) as a list of Python floats."""
    return [float(x) for x in np.asarray(value, dtype=np.float64).reshape(-1)]


def _constant_texture_value(m, tex, where: str) -> list[float]:
    """The RGB value of a texture that does not vary over the surface, else a clear error."""
    if not isinstance(tex, m.Texture):
        raise ValueError(f"{where} must be a float, an rgb value or a constant texture, got {type(tex).__name__}")
    if tex.is_spatially_varying():
        raise ValueError(
            f"{where} is a spatially varying texture ({tex.class_name()}); diffshade's phong supports "
            "constant reflectances only"
        )
    si = dr.zeros(m.SurfaceInteraction3f)
    rgb = _floats(tex.eval(si))
    return rgb * 3 if len(rgb) == 1 else rgb


def _read_rgb(m, props, name: str, default, where: str) -> list[float]:
    """Property ``name`` as a non-negative RGB triple (a float is grey), or ``default``."""
    if name not in props:
        return list(default)
    t = props.type(name)
    T = mi.Properties.Type
    label = f"{where}: property {name!r}"
    if t in (T.Float, T.Integer):
        rgb = [float(props[name])] * 3
    elif t in (T.Color, T.Vector):
        rgb = _floats(props[name])
    elif t == T.Spectrum:
        try:
            tex = props.get_texture(name)
        except Exception as e:  # Mitsuba's message names the texture class, not the property
            raise ValueError(f"{label}: {e}") from e
        rgb = _constant_texture_value(m, tex, label)
    elif t == T.Object:
        rgb = _constant_texture_value(m, props[name], label)
    else:
        raise ValueError(f"{label} must be a float or an rgb value, got a {t.name}")
    if len(rgb) != 3 or not all(math.isfinite(x) for x in rgb):
        raise ValueError(f"{label} must be 3 finite values, got {rgb}")
    if any(x < 0 for x in rgb):
        raise ValueError(f"{label} must be non-negative, got {rgb}")
    return rgb


def _read_float(m, props, name: str, default: float, where: str) -> float:
    """Property ``name`` as a finite Python float, or ``default``."""
    if name not in props:
        return float(default)
    t = props.type(name)
    T = mi.Properties.Type
    if t not in (T.Float, T.Integer):
        raise ValueError(f"{where}: property {name!r} must be a float, got a {t.name}")
    value = float(props[name])
    if not math.isfinite(value):
        raise ValueError(f"{where}: property {name!r} must be finite, got {value}")
    return value


def _check_phong_values(where, kd, ks, ka, n):
    for name, rgb in (("diffuse_reflectance", kd), ("specular_reflectance", ks), ("ambient_reflectance", ka)):
        if any(not math.isfinite(x) or x < 0 for x in rgb):
            raise ValueError(f"{where}: property {name!r} must be finite and non-negative, got {rgb}")
    if not (math.isfinite(n) and n >= 1.0):
        raise ValueError(f"{where}: property 'exponent' must be >= 1, got {n}")


def _check_attenuation(where, c, l, q):
    for name, v in (("c", c), ("l", l), ("q", q)):
        if not (math.isfinite(v) and v >= 0.0):
            raise ValueError(f"{where}: property {name!r} must be finite and non-negative, got {v}")
    if c == 0.0 and l == 0.0 and q == 0.0:
        raise ValueError(
            f"{where}: properties 'c', 'l' and 'q' are all zero; the attenuation 1/(c + l d + q d^2) "
            "would be infinite"
        )


# --- the classes, built once per variant --------------------------------------


def _make_classes(m):
    """Build the ``phong`` BSDF and ``attenuated_point`` emitter classes for variant module ``m``.

    ``m`` (e.g. ``mitsuba.llvm_ad_rgb``) holds the variant's types; the
    variant-independent enums (BSDFFlags, ParamFlags, EmitterFlags, property
    types) are on ``mitsuba`` itself. The classes are defined inside functions
    because their bodies close over the variant's types.
    """
    h = _drjit_math(m)
    return _phong_class(m, h), _emitter_class(m, h)


def _drjit_math(m):
    """The Dr.Jit counterparts of ``_numerics`` for variant module ``m``, as a namespace."""
    Vector3f = m.Vector3f

    # Dr.Jit counterparts of _numerics (same pattern: the unsafe branch gets a
    # harmless placeholder where it would be singular).

    def safe_pow(x, n):
        """``x^n`` for x >= 0, n >= 1; 0 for x <= tiny (and for negative x: a cosine behind)."""
        ok = x > _TINY32
        return dr.select(ok, dr.power(dr.select(ok, x, 1.0), n), 0.0)

    def safe_normalize(v):
        """``v / |v|``, or the zero vector where |v|^2 is below tiny^0.6 (as _numerics.safe_normalize)."""
        sq = dr.squared_norm(v)
        ok = sq > _TINY32**0.6
        return v * dr.select(ok, dr.rsqrt(dr.select(ok, sq, 1.0)), 0.0)

    def safe_div(a, b):
        """``a / b`` where b > 0, else 0 (a zero pdf means the direction is never drawn)."""
        ok = b > 0.0
        return dr.select(ok, a / dr.select(ok, b, 1.0), 0.0)

    def safe_sqrt(x):
        ok = x > 0.0
        return dr.select(ok, dr.sqrt(dr.select(ok, x, 1.0)), 0.0)

    def mirror_local(w):
        """Mirror image of ``w`` about the local normal z: (-x, -y, z)."""
        return Vector3f(-w.x, -w.y, w.z)

    def lobe_sample(u, n):
        """Direction about +z with density (n+1)/(2 pi) cos^n(alpha): cos(alpha) = u.x^(1/(n+1))."""
        cos_a = dr.power(u.x, dr.rcp(n + 1.0))  # u.x in [0, 1); 0^(positive) = 0, finite
        sin_a = safe_sqrt(1.0 - cos_a * cos_a)
        s, c = dr.sincos(dr.two_pi * u.y)
        return Vector3f(sin_a * c, sin_a * s, cos_a)

    return types.SimpleNamespace(
        safe_pow=safe_pow,
        safe_normalize=safe_normalize,
        safe_div=safe_div,
        safe_sqrt=safe_sqrt,
        mirror_local=mirror_local,
        lobe_sample=lobe_sample,
    )


def _phong_class(m, h):
    """The ``phong`` BSDF class of variant module ``m`` (``h``: ``_drjit_math(m)``).

    Long only because it holds the class body (each method is short): the class
    closes over the variant's types, so it is defined in here.
    """
    Float, Color3f, Frame3f, UInt32 = m.Float, m.Color3f, m.Frame3f, m.UInt32
    safe_pow, safe_normalize, safe_div = h.safe_pow, h.safe_normalize, h.safe_div
    mirror_local, lobe_sample = h.mirror_local, h.lobe_sample
    diffuse_flags = mi.BSDFFlags.DiffuseReflection | mi.BSDFFlags.FrontSide
    glossy_flags = mi.BSDFFlags.GlossyReflection | mi.BSDFFlags.FrontSide

    class PhongBSDF(m.BSDF):
        """diffshade's Phong family as a Mitsuba BSDF (module docstring: properties and maths)."""

        def __init__(self, props):
            m.BSDF.__init__(self, props)
            where = f"phong BSDF {props.id()!r}" if props.id() else "phong BSDF"
            kd = _read_rgb(m, props, "diffuse_reflectance", (0.5, 0.5, 0.5), where)
            ks = _read_rgb(m, props, "specular_reflectance", (0.2, 0.2, 0.2), where)
            ka = _read_rgb(m, props, "ambient_reflectance", kd, where)
            n = _read_float(m, props, "exponent", 30.0, where)
            _check_phong_values(where, kd, ks, ka, n)
            if ("form" in props) and props.type("form") != mi.Properties.Type.String:
                raise ValueError(f"{where}: property 'form' must be a string, got a {props.type('form').name}")
            form = props.get("form", "classic")
            if form not in PHONG_FORMS:
                raise ValueError(f"{where}: property 'form' must be one of {PHONG_FORMS}, got {form!r}")
            self._where = where
            self.form = form
            self.diffuse_reflectance = Color3f(*kd)
            self.specular_reflectance = Color3f(*ks)
            self.ambient_reflectance = Color3f(*ka)
            self.exponent = Float(n)
            self.m_components = [diffuse_flags, glossy_flags]
            self.m_flags = diffuse_flags | glossy_flags

        # -- the two lobes --------------------------------------------------

        def _enabled(self, ctx):
            return (
                ctx.is_enabled(mi.BSDFFlags.DiffuseReflection, 0),
                ctx.is_enabled(mi.BSDFFlags.GlossyReflection, 1),
            )

        def _specular_value(self, wi, wo):
            """The specular factor of ``eval`` (times k_s): the per-form formula of the module docstring."""
            n = self.exponent
            if self.form == "blinn":
                cos_alpha = dr.maximum(safe_normalize(wi + wo).z, 0.0)
                return safe_pow(cos_alpha, n) * dr.inv_pi
            cos_alpha = dr.maximum(dr.dot(mirror_local(wo), wi), 0.0)
            lobe = safe_pow(cos_alpha, n)
            if self.form == "modified":
                return lobe * (n + 2.0) * (0.5 * dr.inv_pi) * Frame3f.cos_theta(wo)
            return lobe * dr.inv_pi

        def _specular_pdf(self, wi, wo):
            """Solid-angle density at ``wo`` of the specular lobe as ``sample`` draws it (upper hemisphere)."""
            n = self.exponent
            norm = (n + 1.0) * (0.5 * dr.inv_pi)
            if self.form == "blinn":
                h = safe_normalize(wi + wo)
                # p(wo) = p(H) / (4 |wo . H|), the Jacobian of wo = 2 (wi.H) H - wi.
                return safe_div(norm * safe_pow(h.z, n), 4.0 * dr.dot(wo, h))
            # classic / modified: a cos^n lobe about the mirror direction of wi
            return norm * safe_pow(dr.dot(mirror_local(wi), wo), n)

        def _p_specular(self, has_d, has_s):
            """Probability of sampling the specular lobe: mean(k_s) / (mean(k_d) + mean(k_s)), 0 if both 0."""
            if not has_s:
                return Float(0.0)
            if not has_d:
                return Float(1.0)
            kd, ks = self.diffuse_reflectance, self.specular_reflectance
            md = (kd[0] + kd[1] + kd[2]) / 3.0
            ms = (ks[0] + ks[1] + ks[2]) / 3.0
            return safe_div(ms, md + ms)

        def _eval(self, has_d, has_s, si, wo, active):
            wi = si.wi
            cos_i, cos_o = Frame3f.cos_theta(wi), Frame3f.cos_theta(wo)
            active = active & (cos_i > 0.0) & (cos_o > 0.0)
            value = Color3f(0.0)
            if has_d:
                value += self.diffuse_reflectance * (dr.inv_pi * dr.maximum(cos_o, 0.0))
            if has_s:
                value += self.specular_reflectance * self._specular_value(wi, wo)
            return dr.select(active, value, 0.0)

        def _pdf(self, has_d, has_s, si, wo, active):
            wi = si.wi
            cos_i, cos_o = Frame3f.cos_theta(wi), Frame3f.cos_theta(wo)
            active = active & (cos_i > 0.0) & (cos_o > 0.0)
            p_s = self._p_specular(has_d, has_s)
            pdf = Float(0.0)
            if has_d:
                pdf += (1.0 - p_s) * (dr.inv_pi * dr.maximum(cos_o, 0.0))
            if has_s:
                pdf += p_s * self._specular_pdf(wi, wo)
            return dr.select(active, pdf, 0.0)

        # -- the mi.BSDF interface -------------------------------------------

        def eval(self, ctx, si, wo, active=True):
            has_d, has_s = self._enabled(ctx)
            return self._eval(has_d, has_s, si, wo, active)

        def pdf(self, ctx, si, wo, active=True):
            has_d, has_s = self._enabled(ctx)
            return self._pdf(has_d, has_s, si, wo, active)

        def eval_pdf(self, ctx, si, wo, active=True):
            has_d, has_s = self._enabled(ctx)
            return self._eval(has_d, has_s, si, wo, active), self._pdf(has_d, has_s, si, wo, active)

        def sample(self, ctx, si, sample1, sample2, active=True):
            """Pick a lobe with ``sample1`` (probability ``_p_specular``), draw ``wo`` from it with ``sample2``.

            Diffuse: cosine-weighted hemisphere. Classic / modified: the cos^n
            lobe about the mirror direction of wi. Blinn: H from the cos^n lobe
            about the normal, wo = 2 (wi.H) H - wi. Directions below the surface
            are returned with pdf 0 and weight 0. Returns (BSDFSample3f,
            weight = eval / pdf), the pdf being the mixture density ``pdf``.
            """
            has_d, has_s = self._enabled(ctx)
            wi = si.wi
            bs = dr.zeros(m.BSDFSample3f)
            if not (has_d or has_s):
                return bs, Color3f(0.0)
            active = active & (Frame3f.cos_theta(wi) > 0.0)
            p_s = self._p_specular(has_d, has_s)
            pick_s = sample1 < p_s
            wo_d = m.warp.square_to_cosine_hemisphere(sample2)
            local = lobe_sample(sample2, self.exponent)
            if self.form == "blinn":
                h = local
                wo_s = 2.0 * dr.dot(wi, h) * h - wi
            else:
                wo_s = Frame3f(mirror_local(wi)).to_world(local)
            wo = dr.select(pick_s, wo_s, wo_d)
            value = self._eval(has_d, has_s, si, wo, active)
            pdf = self._pdf(has_d, has_s, si, wo, active)
            valid = active & (Frame3f.cos_theta(wo) > 0.0) & (pdf > 0.0)
            bs.wo = wo
            bs.pdf = dr.select(valid, pdf, 0.0)
            bs.eta = 1.0
            bs.sampled_component = dr.select(pick_s, UInt32(1), UInt32(0))
            bs.sampled_type = dr.select(pick_s, UInt32(+mi.BSDFFlags.GlossyReflection), UInt32(+mi.BSDFFlags.DiffuseReflection))
            weight = dr.select(valid, value * safe_div(1.0, pdf), 0.0)
            return bs, weight

        def eval_diffuse_reflectance(self, si, active=True):
            return Color3f(self.diffuse_reflectance)

        def traverse(self, callback):
            diff = +mi.ParamFlags.Differentiable
            callback.put("diffuse_reflectance", self.diffuse_reflectance, diff)
            callback.put("specular_reflectance", self.specular_reflectance, diff)
            callback.put("ambient_reflectance", self.ambient_reflectance, +mi.ParamFlags.NonDifferentiable)
            callback.put("exponent", self.exponent, diff)

        def parameters_changed(self, keys=None):
            # Values edited through mi.traverse are checked like the constructor's.
            _check_phong_values(
                self._where,
                _floats(self.diffuse_reflectance),
                _floats(self.specular_reflectance),
                _floats(self.ambient_reflectance),
                _floats(self.exponent)[0],
            )

        def to_string(self):
            return (
                f"PhongBSDF[form={self.form!r}, diffuse_reflectance={_floats(self.diffuse_reflectance)}, "
                f"specular_reflectance={_floats(self.specular_reflectance)}, exponent={_floats(self.exponent)[0]}, "
                f"ambient_reflectance={_floats(self.ambient_reflectance)}]"
            )

    return PhongBSDF


def _emitter_class(m, h):
    """The ``attenuated_point`` emitter class of variant module ``m`` (``h``: ``_drjit_math(m)``).

    Long only because it holds the class body, as ``_phong_class``.
    """
    Float, Color3f = m.Float, m.Color3f
    # The scalar variant has no EmitterPtr (a direction sample holds the emitter
    # itself) and calls its bounding box BoundingBox3f.
    EmitterPtr = getattr(m, "EmitterPtr", lambda e: e)
    ScalarBoundingBox3f = getattr(m, "ScalarBoundingBox3f", None) or m.BoundingBox3f
    safe_div = h.safe_div

    class AttenuatedPointEmitter(m.Emitter):
        """A point light with attenuation ``1 / (c + l d + q d^2)`` (module docstring: properties)."""

        def __init__(self, props):
            m.Emitter.__init__(self, props)
            where = f"attenuated_point emitter {props.id()!r}" if props.id() else "attenuated_point emitter"
            has_pos, has_trafo = ("position" in props), ("to_world" in props)
            if has_pos and has_trafo:
                raise ValueError(f"{where}: give either property 'position' or 'to_world', not both")
            if has_pos:
                if props.type("position") not in (mi.Properties.Type.Vector, mi.Properties.Type.Color):
                    raise ValueError(f"{where}: property 'position' must be a point, got a {props.type('position').name}")
                pos = _floats(props["position"])
            elif has_trafo:
                pos = _floats(props["to_world"] @ m.ScalarPoint3f(0.0))
            else:
                pos = [0.0, 0.0, 0.0]
            if len(pos) != 3 or not all(math.isfinite(x) for x in pos):
                raise ValueError(f"{where}: property 'position' must be 3 finite values, got {pos}")
            intensity = _read_rgb(m, props, "intensity", (1.0, 1.0, 1.0), where)
            c = _read_float(m, props, "c", 0.0, where)
            l = _read_float(m, props, "l", 0.0, where)
            q = _read_float(m, props, "q", 1.0, where)
            _check_attenuation(where, c, l, q)
            self._where = where
            self.position = m.Point3f(*pos)
            self.intensity = Color3f(*intensity)
            self.c, self.l, self.q = Float(c), Float(l), Float(q)
            self.m_flags = +mi.EmitterFlags.DeltaPosition

        def _attenuation(self, dist):
            """``1 / (c + l d + q d^2)`` with d >= MIN_LIGHT_DISTANCE: finite, as not all of c, l, q are 0."""
            d = dr.maximum(dist, MIN_LIGHT_DISTANCE)
            return dr.rcp(self.c + self.l * d + self.q * d * d)

        def sample_direction(self, it, sample, active=True):
            """The one direction towards the light: pdf 1 (delta), value ``I_m f_att(d)``."""
            ds = m.DirectionSample3f()  # every field is set below
            ds.p = m.Point3f(self.position)
            ds.n = m.Normal3f(0.0)
            ds.uv = m.Point2f(0.0)
            ds.time = it.time
            ds.pdf = Float(1.0)
            ds.delta = m.Bool(True)
            ds.emitter = EmitterPtr(self)
            d = ds.p - it.p
            dist = dr.norm(d)
            ds.d = d * safe_div(1.0, dist)
            ds.dist = dist
            value = self.intensity * self._attenuation(dist)
            return ds, dr.select(active, value, 0.0)

        def pdf_direction(self, it, ds, active=True):
            return Float(0.0)  # a delta-position emitter has no density w.r.t. solid angle

        def eval_direction(self, it, ds, active=True):
            return dr.select(active, self.intensity * self._attenuation(ds.dist), 0.0)

        def eval(self, si, active=True):
            return Color3f(0.0)  # no surface: a ray can never hit it

        def sample_position(self, time, sample, active=True):
            ps = m.PositionSample3f()  # every field is set below
            ps.p = m.Point3f(self.position)
            ps.n = m.Normal3f(0.0)
            ps.uv = m.Point2f(0.5)
            ps.time = time
            ps.pdf = Float(1.0)
            ps.delta = m.Bool(True)
            return ps, Float(1.0)

        def pdf_position(self, ps, active=True):
            return Float(0.0)

        def sample_wavelengths(self, si, sample, active=True):
            # RGB variants carry no wavelengths: Mitsuba's own plugins return an
            # empty wavelength array and the colour as the weight.
            return dr.zeros(m.Color0f), Color3f(self.intensity)

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            """A ray from the light in a uniform direction, weight 4 pi I_m (Mitsuba ``point``'s).

            For completeness only (light tracing): the attenuation depends on
            where the ray ends, so only the inverse-square default is
            consistent with it, exactly as for Mitsuba's ``point``.
            """
            d = m.warp.square_to_uniform_sphere(sample3)
            ray = m.Ray3f(m.Point3f(self.position), d, time, dr.zeros(m.Color0f))
            return ray, dr.select(active, self.intensity * (4.0 * dr.pi), 0.0)

        def bbox(self):
            return ScalarBoundingBox3f(m.ScalarPoint3f(*_floats(self.position)))

        def traverse(self, callback):
            diff = +mi.ParamFlags.Differentiable
            callback.put("position", self.position, +mi.ParamFlags.NonDifferentiable)
            callback.put("intensity", self.intensity, diff)
            callback.put("c", self.c, diff)
            callback.put("l", self.l, diff)
            callback.put("q", self.q, diff)

        def parameters_changed(self, keys=None):
            _check_attenuation(self._where, *(_floats(x)[0] for x in (self.c, self.l, self.q)))

        def to_string(self):
            return (
                f"AttenuatedPointEmitter[position={_floats(self.position)}, intensity={_floats(self.intensity)}, "
                f"c={_floats(self.c)[0]}, l={_floats(self.l)[0]}, q={_floats(self.q)[0]}]"
            )

    return AttenuatedPointEmitter
