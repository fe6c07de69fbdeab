"""Light sources: a closed set of equinox Modules, each answering one question.

A local light answers "what intensity arrives at point p, and from which
direction?" (`illuminate`), already including its distance attenuation and spot
falloff; `shading/illumination.py` turns that into reflected light. Intensities are RGB
``I_p`` in the seed formula's units (DESIGN.md): a Mitsuba ``point``/``spot`` of
intensity ``I_m`` is ``I_p = I_m / pi``, a ``directional`` of irradiance ``E`` is
``E / pi``, a ``constant`` emitter of radiance ``L`` is an ambient ``I_a = L``.

An ``AreaLight`` (Mitsuba's ``area`` emitter on a ``rectangle``) is not a delta
light: it answers the same question once per sample point of its surface
(``illuminate_samples``), each sample acting as a point light, and it also
exposes its corners so that shading/illumination.py can integrate its diffuse term
exactly (Lambert's polygon formula). A ``MeshAreaLight`` is the same for an
emitting triangle mesh (``area`` on an obj/ply mesh, a ``sphere`` or a ``cube``):
its samples are spread over the triangles by area, and its exact diffuse term
is Lambert's formula summed over its triangles.

Every field that is a number is a differentiable leaf; what selects code paths
(the spot profile) is static. Construction validates values (negative
intensities, negative attenuation coefficients, bad angles) and names the field.

Each light also answers where its shadow rays go (``shadow_targets``), so
that the geometry stage (``visibility.shadow_visibility``) traces them without
asking which type of light it has.

Neighbours: _numerics.py (all clamps), shading/illumination.py (uses `illuminate`),
_scene.py (derives `effects` from which light types are present),
visibility/_gbuffer.py (uses `shadow_targets`).
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax.numpy as jnp
import numpy as np

from .._numerics import MIN_LIGHT_DISTANCE, clamp_min, cross3, dot3, safe_acos, safe_norm, safe_normalize, safe_pow

__all__ = [
    "AmbientLight",
    "DirectionalLight",
    "PointLight",
    "SpotLight",
    "AreaLight",
    "MeshAreaLight",
    "AREA_LIGHTS",
    "Attenuation",
    "DepthCue",
    "AbstractLight",
    "ShadowTargets",
    "rgb",
    "concrete",
    "as_float",
    "vec3",
    "direction3",
    "scalar",
    "nonnegative",
]


def concrete(x):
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
    c = concrete(arr)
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
    c = concrete(arr)
    if c is not None and np.linalg.norm(c) == 0.0:
        raise ValueError(f"{name} must be non-zero")
    return arr


def scalar(value, name: str):
    """A finite scalar as a float array."""
    return _checked(as_float(value), name, (), "a scalar")


def nonnegative(arr, name: str):
    c = concrete(arr)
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
        vals = [concrete(x) for x in (self.c, self.l, self.q)]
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


class ShadowTargets(NamedTuple):
    """Where a light's shadow rays go: the geometry stage's (float64 numpy) view of the light.

    Attributes:
        targets: (S, 3) the points the rays end at (just short of them), or,
            for a light at infinity, (1, 3) the unit vector towards it.
        at_infinity: the rays go in the direction ``targets[0]`` out of the scene.
        sampled: visibility is kept per target ((P, S): an area light's
            samples) rather than as one value per point ((P,)).
        plane: None, or ``(point (3,), unit normal (3,))`` of a one-sided
            emitter: nothing arrives at ``x`` with ``(x - point) . normal <= 0``.
    """

    targets: np.ndarray
    at_infinity: bool = False
    sampled: bool = False
    plane: tuple | None = None

    def reaches(self, x):
        """(P,) bool: which points ``x`` (P, 3) the light can reach at all (in front of a one-sided emitter)."""
        x = np.asarray(x, dtype=np.float64)
        if self.plane is None:
            return np.ones(x.shape[0], dtype=bool)
        point, normal = self.plane
        return (x - point) @ normal > 0.0


def _point_targets(position) -> ShadowTargets:
    return ShadowTargets(np.asarray(position, dtype=np.float64).reshape(1, 3))


class AbstractLight(eqx.Module):
    """A local light: directional, point, spot (delta lights) or area.

    ``illuminate(p) -> (l, I)``: ``l`` the unit vector from ``p`` towards the
    light, ``I`` the RGB intensity arriving (``f_att * falloff * I_p``).
    ``illuminate_samples(p) -> (l (S, 3), I (S, 3))``: the same per light sample;
    a delta light has one sample (``num_samples = 1``), an ``AreaLight`` many.
    ``effects`` names what evaluating it costs (``attenuation``, ``spot``, ``area``).
    ``shadow_targets() -> ShadowTargets``: where its shadow rays go (positions
    are read as fixed values: shadows belong to the geometry stage).
    """

    intensity: eqx.AbstractVar[jnp.ndarray]

    #: The fields ``shadow_targets`` reads: shadows traced at ``prepare`` hold for a light that keeps them.
    shadow_fields: ClassVar[tuple] = ()

    def illuminate(self, p):
        raise NotImplementedError

    def shadow_targets(self) -> ShadowTargets:
        raise TypeError(f"shadow rays: {type(self).__name__} does not say where its shadow rays go")

    def illuminate_samples(self, p):
        l_hat, intensity = self.illuminate(p)
        return l_hat[None, :], intensity[None, :]

    @property
    def num_samples(self) -> int:
        return 1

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

    shadow_fields: ClassVar[tuple] = ("direction",)

    def shadow_targets(self) -> ShadowTargets:
        d = np.asarray(self.direction, dtype=np.float64)
        return ShadowTargets((-d / np.linalg.norm(d)).reshape(1, 3), at_infinity=True)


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

    shadow_fields: ClassVar[tuple] = ("position",)

    def shadow_targets(self) -> ShadowTargets:
        return _point_targets(self.position)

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
        co, bwc = concrete(self.cutoff_angle), concrete(self.beam_width)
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

    shadow_fields: ClassVar[tuple] = ("position",)

    def shadow_targets(self) -> ShadowTargets:
        return _point_targets(self.position)

    @property
    def effects(self):
        return frozenset({"attenuation", "spot"})


#: Relative tolerance of the parallelogram test ``v0 + v2 == v1 + v3`` of ``AreaLight``.
PARALLELOGRAM_RTOL = 1e-6


def _set_emitter_fields(light, intensity, samples, shape) -> None:
    """An area light's ``intensity`` (L_e), ``samples`` (checked by the caller) and ``shape``, checked and set."""
    name = type(light).__name__
    if not isinstance(shape, str):
        raise ValueError(f"{name}.shape must be a shape name (str), got {type(shape).__name__}")
    light.intensity = nonnegative(rgb(intensity, f"{name}.intensity"), f"{name}.intensity")
    light.samples = int(samples)
    light.shape = shape


class AbstractAreaLight(AbstractLight):
    """A light with a surface: ``samples`` points on it, each a point light (``illuminate_samples``).

    ``polygons() -> (corners (K, k, 3), normals (K, 3))``: its surface as ``K``
    one-sided convex polygons, counter-clockwise about their emitting normals,
    over which shading integrates the diffuse term exactly (Lambert's formula).
    """

    samples: eqx.AbstractVar[int]

    def polygons(self):
        raise NotImplementedError

    @property
    def num_samples(self) -> int:
        return self.samples

    def illuminate(self, p):
        raise TypeError(f"{type(self).__name__} has many samples: use illuminate_samples(p) (or the exact diffuse formula)")

    @property
    def effects(self):
        return frozenset({"area"})


class AreaLight(AbstractAreaLight):
    """A one-sided emitting parallelogram of radiance ``L_e`` (Mitsuba's ``area`` on a ``rectangle``).

    ``vertices`` (4, 3) are counter-clockwise seen from the emitting side, so the
    emitting normal is ``n_e = normalize((v1 - v0) x (v3 - v0))``. ``intensity``
    is the emitted radiance ``L_e`` (RGB; Mitsuba's ``radiance``), not an ``I_p``.

    Units (DESIGN.md): the light reflected by a diffuse point is
    ``k_d / pi * integral L_e cos(theta) cos(theta') / r^2 dA``. In the seed
    formula's terms, sample ``j`` of ``S`` acts as a point light of intensity
    ``I_p,j = L_e max(0, cos theta'_j) (A / S) / pi`` with inverse-square
    falloff (``theta'_j`` the angle at the emitter between ``n_e`` and the
    direction to the lit point, ``A`` the area), so every Phong form under an
    area light is the point-light formula summed over samples.

    Sampling is deterministic: ``samples = k^2`` (static) cell centres of a
    ``k x k`` grid in the parallelogram's own coordinates,
    ``y_ab = v0 + (a + 1/2)/k (v1 - v0) + (b + 1/2)/k (v3 - v0)``: the midpoint
    rule, whose error on a smooth integrand falls as ``h^2 ~ 1/S`` (no noise).

    ``shape`` (static) names the scene ``Shape`` that is the light's visible
    surface (pixels of its front faces show ``L_e``, as Mitsuba shows an
    emitter to the camera); ``""`` means an invisible emitter.

    The corners and ``n_e`` are fixed in a fit (the geometry stage traces shadow
    rays to the samples); ``intensity`` is differentiable.
    """

    vertices: jnp.ndarray
    intensity: jnp.ndarray
    samples: int = eqx.field(static=True)
    shape: str = eqx.field(static=True)

    def __init__(self, vertices, intensity=1.0, samples=16, shape=""):
        v = as_float(vertices)
        if v.shape != (4, 3):
            raise ValueError(f"AreaLight.vertices must be 4 corners of shape (4, 3), got shape {v.shape}")
        c = concrete(v)
        if c is not None:
            if not np.all(np.isfinite(c)):
                raise ValueError(f"AreaLight.vertices must be finite, got {c.tolist()}")
            e1, e2 = c[1] - c[0], c[3] - c[0]
            len1, len2 = float(np.linalg.norm(e1)), float(np.linalg.norm(e2))
            # relative to the light's own size, so a light far from the origin is held to the same standard
            gap = float(np.linalg.norm(c[0] + c[2] - c[1] - c[3]))
            if gap > PARALLELOGRAM_RTOL * max(len1, len2):
                raise ValueError(
                    "AreaLight.vertices must be a parallelogram (v0 + v2 == v1 + v3, corners in order), "
                    f"got {c.tolist()}"
                )
            area = float(np.linalg.norm(np.cross(e1, e2)))
            # the sine of the corner angle must be non-negligible: a sliver has no usable normal
            if not area > PARALLELOGRAM_RTOL * len1 * len2:
                raise ValueError(f"AreaLight.vertices span zero area (degenerate parallelogram), got {c.tolist()}")
        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)):
            raise ValueError(f"AreaLight.samples must be an integer perfect square k^2, got {samples!r}")
        k = int(round(np.sqrt(int(samples)))) if samples > 0 else 0
        if samples < 1 or k * k != samples:
            raise ValueError(f"AreaLight.samples must be a perfect square k^2 >= 1 (1, 4, 9, 16, ...), got {samples}")
        self.vertices = v
        _set_emitter_fields(self, intensity, samples, shape)

    @classmethod
    def from_to_world(cls, to_world, intensity=1.0, samples=16, shape="", *, flip_normals=False):
        """Mitsuba's ``rectangle`` mapped by ``to_world`` (4x4), as an area light.

        Corners ``to_world @ (-1,-1,0), (1,-1,0), (1,1,0), (-1,1,0)``. Mitsuba's
        area emitter emits on the side of the shape's normal, which for a
        rectangle is ``to_world``'s normal transform (inverse transpose) of +z,
        negated by ``flip_normals``. A mirroring ``to_world`` (det < 0) would
        turn the corners clockwise about that normal, so they are then taken in
        the opposite order (checked against Mitsuba 3 in tests/test_area_light.py).
        """
        m = np.asarray(getattr(to_world, "matrix", to_world), dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ValueError(f"AreaLight.from_to_world: to_world must be a finite 4x4 matrix, got shape {m.shape}")
        local = np.array([(-1.0, -1.0, 0.0, 1.0), (1.0, -1.0, 0.0, 1.0), (1.0, 1.0, 0.0, 1.0), (-1.0, 1.0, 0.0, 1.0)])
        corners = (local @ m.T)[:, :3]
        if (np.linalg.det(m[:3, :3]) < 0) != bool(flip_normals):
            corners = corners[[0, 3, 2, 1]]
        return cls(corners, intensity=intensity, samples=samples, shape=shape)

    @classmethod
    def from_mesh(cls, vertices, faces, normals=None, intensity=1.0, samples=16, shape="", *, flip_normals=False,
                  rtol=1e-5):
        """A mesh that is one planar parallelogram (an OBJ or PLY quad luminaire), as an area light.

        The mesh's distinct corners (closer than ``rtol`` times its size are one)
        must be four, on one plane, with every face turned the same way, and its
        faces must cover the parallelogram of those corners once (their areas
        sum to its area). Mitsuba's area emitter emits on the side of the shading
        normal: the faces' normal, or, where ``normals`` (per vertex) point the
        other way on average, theirs; ``flip_normals`` turns it. The corners are
        taken counter-clockwise about that side, and the fourth is completed
        from the other three (``v2 = v1 + v3 - v0``) once it is within ``rtol``
        of it, so float32 vertices give an exact parallelogram.

        Raises:
            ValueError: the mesh is not one parallelogram (the message says how).
        """
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        tri = v[f]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        twice_area = np.linalg.norm(n, axis=1)
        size = float(np.linalg.norm(v.max(axis=0) - v.min(axis=0))) if v.size else 0.0
        if not np.all(np.isfinite(v)):
            raise ValueError("the mesh's vertices are not all finite (NaN or infinite coordinates)")
        if not (size > 0 and np.any(twice_area > 0)):
            raise ValueError("the mesh has no face of non-zero area")
        tol = rtol * size
        corners = []
        for point in tri[twice_area > 0].reshape(-1, 3):
            if not any(np.linalg.norm(point - c) <= tol for c in corners):
                corners.append(point)
                if len(corners) > 4:
                    break
        if len(corners) != 4:
            raise ValueError(f"the mesh has {'more than 4' if len(corners) > 4 else len(corners)} distinct corners, not a parallelogram's 4")
        normal = n.sum(axis=0)
        normal /= np.linalg.norm(normal)
        unit = n[twice_area > 0] / twice_area[twice_area > 0, None]
        c = np.array(corners)
        if np.any(unit @ normal < 1.0 - rtol) or np.any(np.abs((c - c[0]) @ normal) > tol):
            raise ValueError("the mesh is not flat, or its faces do not all face the same way")
        if normals is not None and np.mean(np.asarray(normals, np.float64).reshape(-1, 3)[f], axis=(0, 1)) @ normal < 0:
            normal = -normal
        if flip_normals:
            normal = -normal
        centre = c.mean(axis=0)
        u = (c[0] - centre) / np.linalg.norm(c[0] - centre)
        w = np.cross(normal, u)
        c = c[np.argsort(np.arctan2((c - centre) @ w, (c - centre) @ u))]
        e1, e2 = c[1] - c[0], c[3] - c[0]
        gap = float(np.linalg.norm(c[0] + c[2] - c[1] - c[3]))
        spanned = float(np.linalg.norm(np.cross(e1, e2)))
        if gap > rtol * max(np.linalg.norm(e1), np.linalg.norm(e2)) or abs(0.5 * twice_area.sum() - spanned) > rtol * spanned:
            raise ValueError("the mesh's 4 corners are not a parallelogram its faces cover once")
        c[2] = c[1] + c[3] - c[0]
        return cls(c, intensity=intensity, samples=samples, shape=shape)

    @property
    def edges(self):
        """``(v1 - v0, v3 - v0)``: the parallelogram's two spanning edges."""
        return self.vertices[1] - self.vertices[0], self.vertices[3] - self.vertices[0]

    @property
    def normal(self):
        """The unit emitting normal ``n_e``."""
        e1, e2 = self.edges
        return safe_normalize(cross3(e1, e2))

    @property
    def area(self):
        e1, e2 = self.edges
        return safe_norm(cross3(e1, e2))

    def polygons(self):
        """One polygon, the parallelogram: ``(vertices[None], normal[None])``."""
        return self.vertices[None], self.normal[None]

    def sample_points(self):
        """The ``S = k^2`` cell centres (S, 3), row-major in (v1 - v0, v3 - v0)."""
        k = int(round(np.sqrt(self.samples)))
        t = (jnp.arange(k, dtype=self.vertices.dtype) + 0.5) / k
        a, b = jnp.meshgrid(t, t, indexing="ij")
        e1, e2 = self.edges
        return self.vertices[0] + a.reshape(-1, 1) * e1 + b.reshape(-1, 1) * e2

    shadow_fields: ClassVar[tuple] = ("vertices",)

    def shadow_targets(self) -> ShadowTargets:
        """Its sample points, per sample; one-sided: nothing arrives behind the emitter's plane."""
        plane = (np.asarray(self.vertices, dtype=np.float64)[0], np.asarray(self.normal, dtype=np.float64))
        return ShadowTargets(np.asarray(self.sample_points(), dtype=np.float64), sampled=True, plane=plane)

    def illuminate_samples(self, p):
        """Per sample: the unit direction to it (S, 3) and ``I_p,j / r_j^2`` (S, 3).

        ``I_p,j / r_j^2 = L_e max(0, -n_e . l_j) (A / S) / (pi r_j^2)``, with
        ``r_j`` clamped to at least ``MIN_LIGHT_DISTANCE`` (a point on the light).
        """
        to_light = self.sample_points() - p
        l_hat = safe_normalize(to_light)
        r = clamp_min(safe_norm(to_light), MIN_LIGHT_DISTANCE)
        cos_emit = clamp_min(-dot3(l_hat, self.normal), 0.0)
        weight = cos_emit * (self.area / (self.samples * jnp.pi)) / (r * r)
        return l_hat, weight[:, None] * self.intensity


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
        n, f = concrete(self.near), concrete(self.far)
        if n is not None and f is not None and not (0.0 <= n < f):
            raise ValueError(f"DepthCue: need 0 <= near < far, got near={float(n)}, far={float(f)}")
        for name in ("alpha_near", "alpha_far"):
            a = concrete(getattr(self, name))
            if a is not None and not (0.0 <= a <= 1.0):
                raise ValueError(f"DepthCue.{name} must be in [0, 1], got {float(a)}")

    def alpha(self, d):
        s = jnp.clip((d - self.near) / (self.far - self.near), 0.0, 1.0)
        return self.alpha_near + s * (self.alpha_far - self.alpha_near)


#: The golden ratio's fractional part: the second coordinate of ``MeshAreaLight``'s samples.
_GOLDEN = 0.6180339887498949


def _morton_order(points, bits: int = 10) -> np.ndarray:
    """The permutation that sorts ``points`` (N, 3) along the Z-order curve of their bounding box."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    q = ((points - lo) / np.where(hi > lo, hi - lo, 1.0) * (2**bits - 1)).astype(np.int64)
    code = np.zeros(points.shape[0], dtype=np.int64)
    for b in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> b) & 1) << (3 * b + axis)
    return np.argsort(code, kind="stable")


class MeshAreaLight(AbstractAreaLight):
    """A one-sided emitting triangle mesh of radiance ``L_e`` (Mitsuba's ``area`` on an obj/ply mesh, a sphere, a cube).

    ``triangles`` (T, 3, 3) are each counter-clockwise seen from their emitting
    side, so triangle ``t`` emits along ``normalize((b - a) x (c - a))``;
    ``intensity`` is the emitted radiance ``L_e`` (RGB), as for ``AreaLight``,
    whose units and per-sample formula this light shares: sample ``j`` of ``S``
    acts as a point light ``I_p,j = L_e max(0, cos theta'_j) (A / S) / pi``
    (``A`` the total area, ``theta'_j`` at the sample's triangle).

    Sampling is deterministic and stratified by area: sample ``j`` sits at
    ``u_j = (j + 1/2) / S`` of the mesh's cumulative area, in the triangle
    whose share holds ``u_j``, at the point of that triangle given by ``u_j``'s
    place within the share and by ``frac(j phi)`` (the golden ratio), folded
    into the triangle (an area-preserving map of the unit square). Every sample
    stands for the same area ``A / S``, so a triangle gets samples in
    proportion to its area, and the sum converges to the integral as ``S``
    grows (no noise; a triangle smaller than ``A / S`` may get none). The
    triangles are kept in the Morton (Z-curve) order of their centroids, so
    that an even spread along the cumulative area is an even spread over the
    surface: in a mesh's own face order (an icosphere's is by subdivision),
    every 20th triangle can be the same corner of each parent, and 1024
    samples on a level-5 sphere were 49% off.

    ``shape`` (static) names the scene ``Shape`` that is the light's visible
    surface, as for ``AreaLight``. The triangles are fixed in a fit (the
    geometry stage traces shadow rays to the samples); ``intensity`` is
    differentiable.
    """

    triangles: jnp.ndarray
    intensity: jnp.ndarray
    samples: int = eqx.field(static=True)
    shape: str = eqx.field(static=True)

    def __init__(self, triangles, intensity=1.0, samples=16, shape=""):
        t = as_float(triangles)
        if t.ndim != 3 or t.shape[1:] != (3, 3) or t.shape[0] < 1:
            raise ValueError(f"MeshAreaLight.triangles must have shape (T, 3, 3) with T >= 1, got shape {t.shape}")
        c = concrete(t)
        if c is not None:
            if not np.all(np.isfinite(c)):
                raise ValueError("MeshAreaLight.triangles must be finite (NaN or infinite coordinates)")
            twice = np.linalg.norm(np.cross(c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]), axis=1)
            if not twice.sum() > 0.0:
                raise ValueError("MeshAreaLight.triangles span zero area: nothing would emit")
            t = t[_morton_order(c.mean(axis=1))]
        if isinstance(samples, bool) or not isinstance(samples, (int, np.integer)) or samples < 1:
            raise ValueError(f"MeshAreaLight.samples must be an integer >= 1, got {samples!r}")
        self.triangles = t
        _set_emitter_fields(self, intensity, samples, shape)

    @classmethod
    def from_mesh(cls, vertices, faces, normals=None, intensity=1.0, samples=16, shape="", *, flip_normals=False):
        """The triangles of a mesh as an emitter, each turned to emit on its shading normals' side.

        Mitsuba's area emitter emits on the side of the shading normal: where a
        triangle's vertex ``normals`` point against its winding on average, it
        is taken the other way round; ``flip_normals`` turns every triangle.
        """
        v = np.asarray(vertices, dtype=np.float64).reshape(-1, 3)
        f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
        tri = v[f]
        if normals is not None:
            geometric = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
            shading = np.asarray(normals, dtype=np.float64).reshape(-1, 3)[f].sum(axis=1)
            against = np.einsum("tc,tc->t", geometric, shading) < 0.0
            tri[against] = tri[against][:, [0, 2, 1]]
        if flip_normals:
            tri = tri[:, [0, 2, 1]]
        return cls(tri, intensity=intensity, samples=samples, shape=shape)

    @property
    def normals(self):
        """(T, 3) the triangles' unit emitting normals."""
        t = self.triangles
        return safe_normalize(cross3(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))

    @property
    def areas(self):
        """(T,) the triangles' areas."""
        t = self.triangles
        return 0.5 * safe_norm(cross3(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]))

    @property
    def area(self):
        return jnp.sum(self.areas)

    def _samples(self):
        """``(points (S, 3), index (S,) of each one's triangle)`` (the class docstring's layout)."""
        t, areas = self.triangles, self.areas
        S = self.samples
        j = jnp.arange(S, dtype=t.dtype)
        u = (j + 0.5) / S
        cdf = jnp.cumsum(areas) / jnp.sum(areas)
        k = jnp.clip(jnp.searchsorted(cdf, u, side="right"), 0, t.shape[0] - 1)
        lo = jnp.concatenate([jnp.zeros(1, t.dtype), cdf])[k]
        r = jnp.clip((u - lo) / clamp_min(cdf[k] - lo, 1e-300), 0.0, 1.0)
        w = jnp.mod(j * _GOLDEN, 1.0)
        fold = r + w > 1.0
        r, w = jnp.where(fold, 1.0 - r, r), jnp.where(fold, 1.0 - w, w)
        a = t[k, 0]
        return a + r[:, None] * (t[k, 1] - a) + w[:, None] * (t[k, 2] - a), k

    def polygons(self):
        """Its triangles and their emitting normals."""
        return self.triangles, self.normals

    def sample_points(self):
        """The ``S`` sample points (S, 3)."""
        return self._samples()[0]

    shadow_fields: ClassVar[tuple] = ("triangles",)

    def shadow_targets(self) -> ShadowTargets:
        """Its sample points, per sample (a sample facing away weighs 0: its ray is traced all the same)."""
        return ShadowTargets(np.asarray(self.sample_points(), dtype=np.float64), sampled=True)

    def illuminate_samples(self, p):
        """Per sample: the unit direction to it (S, 3) and ``I_p,j / r_j^2`` (S, 3), as ``AreaLight.illuminate_samples``."""
        points, k = self._samples()
        to_light = points - p
        l_hat = safe_normalize(to_light)
        r = clamp_min(safe_norm(to_light), MIN_LIGHT_DISTANCE)
        cos_emit = clamp_min(-dot3(l_hat, self.normals[k]), 0.0)
        weight = cos_emit * (self.area / (self.samples * jnp.pi)) / (r * r)
        return l_hat, weight[:, None] * self.intensity


#: The lights with a surface (sampled, with radiance ``L_e``; radiosity's emitters).
AREA_LIGHTS = (AbstractAreaLight,)
