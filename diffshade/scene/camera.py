"""Perspective pinhole camera whose pixel rays are exactly Mitsuba 3's ``perspective`` sensor.

Convention (DESIGN.md, checked against Mitsuba renders in ``tests/test_camera.py``):
``look_at(origin, target, up)`` gives ``dir = normalize(target - origin)``,
``left = normalize(cross(up, dir))``, ``up' = cross(dir, left)``. Pixel (row i,
column j) of a W x H film has ``u = (j + 0.5) / W``, ``v = (i + 0.5) / H`` and ray
direction ``normalize(t (1 - 2u) left + t (1 - 2v) / a up' + dir)`` with
``t = tan(fov_x / 2)`` and ``a = W / H``. Row 0 is the top of the image.

Near and far clip (Mitsuba's ``near_clip``, default 0.01, and ``far_clip``,
default 1e4): a ray sees only surfaces whose depth (distance along ``dir``) lies
in ``[near_clip, far_clip]``, i.e. for the unit direction ``d`` the ray
parameter ``t`` lies in ``[near_clip, far_clip] / (d . dir)``. Mitsuba's
``perspective.cpp`` does exactly this: it starts the ray at ``t = near_clip /
d.z`` (camera space) and sets ``maxt = (far_clip - near_clip) / d.z`` from there.
``rays()`` keeps the pinhole as the origin; ``clip_range()`` gives the interval,
which both back-ends of the geometry stage apply.

Neighbours: mesh.py builds meshes; visibility/ casts these rays (visibility/_raster.py
and visibility/_jax_rays.py in JAX, visibility/_mitsuba.py in Mitsuba).
"""

from __future__ import annotations

import math

import equinox as eqx
import numpy as np

from .._validate import positive_int

__all__ = ["Camera", "ReconstructionFilter", "FILTER_KINDS", "as_rfilter", "look_at"]

_FOV_AXES = ("x", "y", "smaller", "larger")

#: The film reconstruction filters diffshade models (Mitsuba's ``rfilter`` plugins of these names).
FILTER_KINDS = ("box", "tent", "gaussian")


def _normalize(v):
    v = np.asarray(v, dtype=np.float64)
    n = np.linalg.norm(v)
    if not np.isfinite(n) or n == 0.0:
        raise ValueError(f"cannot normalise the zero or non-finite vector {v.tolist()}")
    return v / n


def _clip_value(x, name):
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"Camera: {name} must be a number, got {x!r}") from None
    if not math.isfinite(x):
        raise ValueError(f"Camera: {name} must be finite, got {x}")
    return x


class ReconstructionFilter(eqx.Module):
    """A film's reconstruction filter, as Mitsuba's ``rfilter`` plugins define it.

    A 1-D weight ``w(x)`` of the distance ``x`` (in pixels) from a pixel's
    centre, applied in x and in y: a sample at offset ``(dx, dy)`` counts
    ``w(dx) w(dy)`` towards the pixel, and the film divides each pixel by the
    sum of its weights (``render.Film``; Mitsuba's ``hdrfilm`` does the same,
    so near the image border only the samples inside the image count).

    - ``box``: ``w = 1`` for ``|x| <= radius`` (default 0.5: each sample counts
      for the pixel it falls in; the mean over the pixel's area).
    - ``tent``: ``w = max(0, 1 - |x| / radius)``, default radius 1.
    - ``gaussian`` (Mitsuba's default film filter): ``w = max(0, exp(-x^2 /
      (2 s^2)) - exp(-(4 s)^2 / (2 s^2)))`` with ``s = stddev`` (default 0.5),
      cut off at ``radius = 4 stddev``.

    Fields are static numbers: the film is part of the geometry stage.
    """

    kind: str = eqx.field(static=True)
    radius: float = eqx.field(static=True)
    stddev: float | None = eqx.field(static=True)

    def __init__(self, kind: str = "box", *, radius=None, stddev=None):
        if kind not in FILTER_KINDS:
            raise ValueError(f"ReconstructionFilter: kind must be one of {FILTER_KINDS}, got {kind!r}")
        if kind == "gaussian":
            if radius is not None:
                raise ValueError("ReconstructionFilter: a gaussian's radius is 4 stddev; give stddev, not radius")
            self.stddev = _positive_length(0.5 if stddev is None else stddev, "stddev")
            self.radius = 4.0 * self.stddev
        else:
            if stddev is not None:
                raise ValueError(f"ReconstructionFilter: a {kind} filter has a radius, not a stddev")
            self.stddev = None
            self.radius = _positive_length((0.5 if kind == "box" else 1.0) if radius is None else radius, "radius")
        self.kind = kind

    @property
    def reach(self) -> int:
        """How many pixels beyond its own a pixel's filter reads samples from: ``ceil(radius - 1/2)``, at least 0."""
        return max(0, math.ceil(self.radius - 0.5))

    @property
    def is_pixel_box(self) -> bool:
        """True for the box of radius 0.5: every sample counts for its own pixel alone."""
        return self.kind == "box" and self.radius == 0.5

    def weight(self, x) -> np.ndarray:
        """``w(x)`` for distances ``x`` in pixels (float64 numpy)."""
        a = np.abs(np.asarray(x, dtype=np.float64))
        if self.kind == "box":
            return (a <= self.radius).astype(np.float64)
        if self.kind == "tent":
            return np.maximum(0.0, 1.0 - a / self.radius)
        alpha = -1.0 / (2.0 * self.stddev**2)
        return np.maximum(0.0, np.exp(alpha * a * a) - math.exp(alpha * self.radius**2))

    def __repr__(self):
        size = f"stddev={self.stddev}" if self.kind == "gaussian" else f"radius={self.radius}"
        return f"ReconstructionFilter({self.kind!r}, {size})"


def as_rfilter(rfilter, where: str) -> ReconstructionFilter:
    """``rfilter`` as a ``ReconstructionFilter``: one already, a kind name with its defaults, or None (the pixel box)."""
    if rfilter is None:
        return ReconstructionFilter()
    if isinstance(rfilter, ReconstructionFilter):
        return rfilter
    if isinstance(rfilter, str):
        return ReconstructionFilter(rfilter)
    raise TypeError(f"{where}: rfilter must be a ReconstructionFilter or a kind name {FILTER_KINDS}, got {rfilter!r}")


def _positive_length(x, name):
    try:
        x = float(x)
    except (TypeError, ValueError):
        raise ValueError(f"ReconstructionFilter: {name} must be a number, got {x!r}") from None
    if not (math.isfinite(x) and x > 0.0):
        raise ValueError(f"ReconstructionFilter: {name} must be a positive number of pixels, got {x}")
    return float(x)


def look_at(origin, target, up):
    """Camera frame ``(origin, left, up', dir)`` as float64 arrays, Mitsuba's ``look_at``."""
    origin = np.asarray(origin, dtype=np.float64)
    direction = _normalize(np.asarray(target, dtype=np.float64) - origin)
    left = np.cross(np.asarray(up, dtype=np.float64), direction)
    if np.linalg.norm(left) < 1e-12:
        raise ValueError("look_at: 'up' is parallel to the viewing direction")
    left = _normalize(left)
    return origin, left, np.cross(direction, left), direction


class Camera(eqx.Module):
    """A perspective camera: a frame, a horizontal/vertical field of view and a film.

    Fields are plain (static) numbers: the camera belongs to the geometry stage,
    which is never differentiated.

    Attributes:
        origin, left, up, direction: the orthonormal camera frame (world space);
            ``left``, ``up``, ``direction`` are the columns of Mitsuba's
            ``to_world`` rotation (x, y, z axes).
        fov: field of view in degrees along ``fov_axis``.
        fov_axis: ``"x"``, ``"y"``, ``"smaller"`` or ``"larger"`` (Mitsuba's meaning).
        width, height: film size in pixels.
        near_clip, far_clip: the depth range seen, ``0 < near_clip < far_clip``
            (Mitsuba's defaults 1e-2 and 1e4); see ``clip_range``.
        rfilter: the film's ``ReconstructionFilter`` (default the box of
            radius 0.5: a pixel is the mean over its area). ``render`` applies
            it; ``ds.load`` reads it from the scene's film.
    """

    origin: tuple = eqx.field(static=True)
    left: tuple = eqx.field(static=True)
    up: tuple = eqx.field(static=True)
    direction: tuple = eqx.field(static=True)
    fov: float = eqx.field(static=True)
    fov_axis: str = eqx.field(static=True)
    width: int = eqx.field(static=True)
    height: int = eqx.field(static=True)
    near_clip: float = eqx.field(static=True)
    far_clip: float = eqx.field(static=True)
    rfilter: ReconstructionFilter = eqx.field(static=True)

    def __init__(
        self, origin, left, up, direction, *, fov=45.0, fov_axis="x", width=256, height=256,
        near_clip=1e-2, far_clip=1e4, rfilter=None,
    ):  # fmt: skip
        if fov_axis not in _FOV_AXES:
            raise ValueError(f"Camera: fov_axis must be one of {_FOV_AXES}, got {fov_axis!r}")
        if not (0.0 < float(fov) < 180.0):
            raise ValueError(f"Camera: fov must be in (0, 180) degrees, got {fov}")
        for name, value in (("width", width), ("height", height)):  # film must be at least 1 x 1 whole pixels
            positive_int(value, f"the film's {name}", where="Camera")
        near, far = _clip_value(near_clip, "near_clip"), _clip_value(far_clip, "far_clip")
        if not (0.0 < near < far):
            raise ValueError(f"Camera: need 0 < near_clip < far_clip, got near_clip={near}, far_clip={far}")
        frame = np.array([left, up, direction], dtype=np.float64)
        if frame.shape != (3, 3) or not np.all(np.isfinite(frame)) or not np.all(np.isfinite(np.asarray(origin, float))):
            raise ValueError("Camera: origin, left, up and direction must be finite 3-vectors")
        if np.abs(frame @ frame.T - np.eye(3)).max() > 1e-6:
            raise ValueError("Camera: (left, up, direction) must be orthonormal (no scale or shear in the camera frame)")
        self.origin = tuple(float(x) for x in origin)
        self.left = tuple(float(x) for x in left)
        self.up = tuple(float(x) for x in up)
        self.direction = tuple(float(x) for x in direction)
        self.fov = float(fov)
        self.fov_axis = fov_axis
        self.width = int(width)
        self.height = int(height)
        self.near_clip = near
        self.far_clip = far
        self.rfilter = as_rfilter(rfilter, "Camera")

    @classmethod
    def look_at(cls, origin, target, up=(0.0, 1.0, 0.0), **kwargs):
        """Camera at ``origin`` looking at ``target`` (Mitsuba's ``look_at``)."""
        o, left, up_, d = look_at(origin, target, up)
        return cls(o, left, up_, d, **kwargs)

    @classmethod
    def from_to_world(cls, matrix, **kwargs):
        """Camera from a 4x4 camera-to-world matrix as Mitsuba stores it.

        Columns 0-2 are (left, up, dir) and column 3 the origin. Like Mitsuba's
        perspective sensor, a matrix with scale factors is refused (ValueError).
        ``kwargs`` are the constructor's (``fov``, ..., ``near_clip``, ``far_clip``).
        """
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"Camera.from_to_world: expected a 4x4 matrix, got shape {m.shape}")
        return cls(m[:3, 3], m[:3, 0], m[:3, 1], m[:3, 2], **kwargs)

    @property
    def aspect(self) -> float:
        return self.width / self.height

    @property
    def tan_half_fov_x(self) -> float:
        """``tan(fov_x / 2)`` after resolving ``fov_axis`` (Mitsuba's rule)."""
        axis = self.fov_axis
        if axis == "smaller":
            axis = "x" if self.width <= self.height else "y"
        elif axis == "larger":
            axis = "x" if self.width >= self.height else "y"
        t = math.tan(math.radians(self.fov) / 2.0)
        return t if axis == "x" else self.aspect * t

    def with_film(self, width: int, height: int) -> "Camera":
        """The same camera (same horizontal field of view) on another film size.

        Used for supersampling: an ``s W x s H`` film has its pixel centres on the
        ``s x s`` sub-pixel grid of the original. The filter is kept.
        """
        fov_x = 2.0 * math.degrees(math.atan(self.tan_half_fov_x))
        return Camera(
            self.origin, self.left, self.up, self.direction, fov=fov_x, fov_axis="x", width=width, height=height,
            near_clip=self.near_clip, far_clip=self.far_clip, rfilter=self.rfilter,
        )  # fmt: skip

    def rays(self, dtype=np.float64, pixels=None):
        """Pixel-centre rays: ``(origin (3,), directions (H, W, 3))``, unit directions.

        Row 0 is the top of the image, column 0 the left, as in Mitsuba's film.
        ``pixels``: flat indices into the ``(H, W)`` film (any shape ``S``, as
        ``checked_pixel_indices`` takes them) for the directions of those pixels
        alone, ``S + (3,)``: the same numbers as the whole film's at those pixels.
        """
        W, H = self.width, self.height
        if pixels is None:
            rows, cols = np.arange(H)[:, None], np.arange(W)[None, :]
        else:
            pixels = np.asarray(pixels)
            if not np.issubdtype(pixels.dtype, np.integer) or (pixels.size and (pixels.min() < 0 or pixels.max() >= H * W)):
                raise ValueError(f"Camera.rays: pixels must be integer flat indices from 0 to {H * W - 1}, got {pixels.dtype} "
                                 f"from {pixels.min(initial=0)} to {pixels.max(initial=0)}")
            rows, cols = np.divmod(pixels.astype(np.int64), W)
        t = self.tan_half_fov_x
        x = t * (1.0 - 2.0 * ((cols + 0.5) / W))  # along `left`
        y = t * (1.0 - 2.0 * ((rows + 0.5) / H)) / self.aspect  # along `up`
        left, up, d = (np.asarray(a) for a in (self.left, self.up, self.direction))
        dirs = x[..., None] * left + y[..., None] * up + d
        dirs = dirs / np.linalg.norm(dirs, axis=-1, keepdims=True)
        return np.asarray(self.origin, dtype=dtype), dirs.astype(dtype)

    def clip_range(self, directions=None):
        """Ray-parameter interval ``(t_near, t_far)`` that each pixel ray sees, float64 ``(H, W)``.

        ``t = clip / (d . dir)`` for the unit pixel direction ``d``: the depth
        range ``[near_clip, far_clip]`` along ``dir`` (Mitsuba's ``mint``/``maxt``
        of a camera ray, measured from the pinhole). Pixel rays always have
        ``d . dir > 0`` (``dir`` has coefficient 1 before normalisation).

        Arguments:
            directions: optional ``(..., 3)`` unit directions; default ``rays()``'s.
        """
        if directions is None:
            _, directions = self.rays(np.float64)
        cos = np.asarray(directions, np.float64) @ np.asarray(self.direction)
        return self.near_clip / cos, self.far_clip / cos

    def project(self, points):
        """World points ``(..., 3)`` to continuous pixel coordinates ``(col, row)`` and depth.

        Inverse of ``rays``: pixel centre (i, j) maps to ``(j + 0.5, i + 0.5)``.
        ``depth`` is the distance along ``direction`` (camera-space z); points with
        ``depth <= 0`` are behind the camera and their pixel coordinates are
        meaningless.
        """
        p = np.asarray(points, dtype=np.float64) - np.asarray(self.origin)
        xc = p @ np.asarray(self.left)
        yc = p @ np.asarray(self.up)
        z = p @ np.asarray(self.direction)
        t = self.tan_half_fov_x
        with np.errstate(divide="ignore", invalid="ignore"):
            u = (1.0 - xc / (z * t)) / 2.0
            v = (1.0 - yc * self.aspect / (z * t)) / 2.0
        return np.stack([u * self.width, v * self.height], axis=-1), z
