"""Image textures: ``Bitmap``, a texel array looked up as Mitsuba 3's ``bitmap`` texture, with an optional mip pyramid.

**Coordinates** (Mitsuba 3, src/textures/bitmap.cpp and Dr.Jit's
``Texture``, checked against Mitsuba 3.9.1 in ``tests/test_textures.py``). The
image is ``(H, W, C)`` with row 0 the image file's first (top) row; ``u`` runs
along a row (to the right) and ``v`` down the rows: the continuous texel
coordinates are ``(x, y) = (u W, v H)``. There is no ``1 - v`` flip in the
texture: Mitsuba's OBJ loader flips instead (an OBJ ``vt u v`` becomes
``(u, 1 - v)``, its ``flip_tex_coords`` being true by default; PLY texture
coordinates are read as they are, Mitsuba 3.9.1), so a mesh's uv must arrive
here as Mitsuba would load it. Texel
``(i, j)`` (row, column) covers ``[j, j+1) x [i, i+1)`` and its centre is at
``u = (j + 1/2) / W``, ``v = (i + 1/2) / H``.

- ``nearest``: the texel ``(floor(y), floor(x))``.
- ``bilinear``: with ``x' = u W - 1/2``, ``j0 = floor(x')``,
  ``s = x' - j0`` (and ``i0``, ``t`` from ``v H - 1/2``), the value
  ``(1-s)(1-t) T[i0, j0] + s (1-t) T[i0, j0+1] + (1-s) t T[i0+1, j0] + s t T[i0+1, j0+1]``:
  at a texel centre, that texel.
- ``trilinear``: bilinear on the two mip levels around a level of detail
  ``lambda`` chosen from the screen-space derivatives, blended linearly.

**Wrapping** acts on integer texel indices, per corner and per level, as
Dr.Jit does: ``repeat`` takes ``i mod n``; ``clamp`` ``clip(i, 0, n-1)``;
``mirror`` reflects with the edge texel repeated (``-1 -> 0``, ``n -> n-1``;
period ``2n``), which for bilinear lookups is the continuous mirror
``f(-u) = f(u)``.

**Mip pyramid.** Level 0 is the image; each next level halves both sides,
``n -> ceil(n / 2)``, down to 1 x 1. Each texel of the coarser level is the
mean of the area it covers on the finer one: a 2 x 2 box average for even
sides, and for an odd side ``n`` (texels ``n / ceil(n/2)`` wide) a three-tap
area-weighted average. Either way every level has exactly the image's mean, and
the last level *is* the mean.

**Level of detail.** ``duv[..., k, :]`` is ``d(u, v) / dx_k`` for the
screen axes ``x_0 = x``, ``x_1 = y``, in uv units per pixel. Scaled to texels
of level 0 (``(du W, dv H)``), the larger of the two lengths ``L`` gives
``lambda = log2(L)``, clamped to ``[0, levels - 1]``: ``L <= 1`` texel per pixel
(magnification) is level 0, a footprint the size of the image is the last.
It is written ``lambda = log2(max(L^2, 1)) / 2``, so that the gradient stays
finite (0) for zero derivatives.

**Seams.** A derivative found by differencing uv between neighbouring pixels
jumps by a whole period where ``u`` wraps from 1 to 0 (``sphere_uv``'s seam),
and would pick the coarsest level along that seam. ``seam_safe_derivatives``
replaces each component ``d`` by ``d - round(d)``, the shortest difference for a
texture of period 1 (a true derivative of over half a period per pixel is near
the last level anyway).

**Gradients** flow to the texels (the lookup is linear in them: the gradient of
one channel with respect to ``data`` is the filter's weights) and to ``uv``
through the bilinear fractions; nearest lookups have zero ``uv`` gradient.

``raw=False`` (Mitsuba's default) treats the image as sRGB-encoded and stores it
linearised with the exact IEC 61966-2-1 curve (``io.srgb_decode``), as Mitsuba's
RGB variants do on load; ``raw=True`` keeps the values.

Neighbours: ``_mapping.py`` (uv from surface points), ``_procedural.py``
(procedural patterns); io/images.py (the sRGB curves, reading image files).
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from ..io import srgb_decode
from ..scene import concrete
from ._mapping import _points

__all__ = ["Bitmap", "FILTERS", "WRAPS", "seam_safe_derivatives", "mip_sizes"]

#: Lookup filters: Mitsuba's ``nearest`` and ``bilinear`` (its default), and ``trilinear`` over the mip pyramid.
FILTERS = ("nearest", "bilinear", "trilinear")
#: Wrap modes outside [0, 1], Mitsuba's: ``repeat`` (its default), ``mirror``, ``clamp``.
WRAPS = ("repeat", "mirror", "clamp")


def mip_sizes(height: int, width: int) -> tuple:
    """``((H_0, W_0), (H_1, W_1), ...)``: each side ``n -> ceil(n / 2)`` down to ``(1, 1)``."""
    sizes = [(int(height), int(width))]
    while sizes[-1] != (1, 1):
        h, w = sizes[-1]
        sizes.append(((h + 1) // 2, (w + 1) // 2))
    return tuple(sizes)


def _box_taps(n: int):
    """``(index, weight)``, each ``(ceil(n/2), 3)``: output texel j is the input's mean over ``[j s, (j+1) s)``.

    ``s = n / ceil(n/2)`` input texels per output texel, so that every output
    texel covers the same area and the mean is kept exactly.
    """
    m = (n + 1) // 2
    s = n / m  # in [1, 2]: at most three input texels overlap one output texel
    lo = np.arange(m) * s
    k = np.floor(lo)[:, None] + np.arange(3)
    overlap = np.clip(np.minimum(lo[:, None] + s, k + 1) - np.maximum(lo[:, None], k), 0.0, None)
    return np.minimum(k, n - 1).astype(np.int32), overlap / s


def _downsample(x, axis: int):
    """One mip step along ``axis``: pairs averaged for an even side, ``_box_taps`` for an odd one."""
    n = x.shape[axis]
    if n % 2 == 0:  # the common case, as two strided slices: no gather, and no scatter in the gradient
        return 0.5 * (jax.lax.slice_in_dim(x, 0, n, 2, axis) + jax.lax.slice_in_dim(x, 1, n, 2, axis))
    idx, w = _box_taps(n)
    shape = [1] * x.ndim
    shape[axis] = idx.shape[0]
    taps = (jnp.take(x, idx[:, t], axis=axis) for t in range(3))
    return sum(tap * w[:, t].reshape(shape).astype(x.dtype) for t, tap in enumerate(taps))


def seam_safe_derivatives(duv):
    """Each component ``d`` of a uv difference as ``d - round(d)``: the shortest difference for a period-1 (``repeat``) texture.

    A difference of ``u`` taken across the seam where ``u`` wraps from 1 to 0
    (``0.02 - 0.98 = -0.96``) becomes the true step (``0.04``), so the mip level
    chosen at the seam is that of its neighbours. Exact for true derivatives of
    less than half a period per pixel. Any shape; gradient 1 almost everywhere.
    """
    duv = jnp.asarray(duv)
    return duv - jnp.round(duv)


def _wrap(i, n, mode: str):
    """Integer texel index ``i`` into ``[0, n)`` (``n`` an int or an int array broadcasting with ``i``)."""
    if mode == "clamp":
        return jnp.clip(i, 0, n - 1)
    if mode == "repeat":
        return jnp.mod(i, n)
    m = jnp.mod(i, 2 * n)
    return jnp.where(m < n, m, 2 * n - 1 - m)


def _texels(flat, offset, width, rows, cols):
    return jnp.take(flat, offset + rows * width + cols, axis=0)


def _nearest(flat, offset, height, width, uv, wrap):
    dt = uv.dtype
    cols = _wrap(jnp.floor(uv[..., 0] * jnp.asarray(width, dt)).astype(jnp.int32), width, wrap)
    rows = _wrap(jnp.floor(uv[..., 1] * jnp.asarray(height, dt)).astype(jnp.int32), height, wrap)
    return _texels(flat, offset, width, rows, cols)


def _bilinear(flat, offset, height, width, uv, wrap):
    dt = uv.dtype
    x = uv[..., 0] * jnp.asarray(width, dt) - 0.5
    y = uv[..., 1] * jnp.asarray(height, dt) - 0.5
    x0, y0 = jnp.floor(x), jnp.floor(y)
    s, t = (x - x0)[..., None], (y - y0)[..., None]
    j0, i0 = x0.astype(jnp.int32), y0.astype(jnp.int32)
    j = [_wrap(j0 + d, width, wrap) for d in (0, 1)]
    i = [_wrap(i0 + d, height, wrap) for d in (0, 1)]
    top = (1.0 - s) * _texels(flat, offset, width, i[0], j[0]) + s * _texels(flat, offset, width, i[0], j[1])
    bottom = (1.0 - s) * _texels(flat, offset, width, i[1], j[0]) + s * _texels(flat, offset, width, i[1], j[1])
    return (1.0 - t) * top + t * bottom


def _check_image(image, raw: bool):
    a = jnp.asarray(image)
    if a.ndim != 3 or 0 in a.shape:
        raise ValueError(f"Bitmap: image must be an (H, W, C) array with H, W, C > 0, got shape {tuple(a.shape)}")
    if not jnp.issubdtype(a.dtype, jnp.floating):
        raise ValueError(
            f"Bitmap: image must hold floats (sRGB-encoded values in [0, 1] unless raw=True), got dtype {a.dtype}; "
            "divide 8-bit values by 255"
        )
    c = concrete(a)
    if c is not None and not np.all(np.isfinite(c)):
        rows, cols = np.nonzero(~np.all(np.isfinite(c), axis=-1))
        raise ValueError(
            f"Bitmap: image holds {int((~np.isfinite(c)).sum())} non-finite values ({int(np.isnan(c).sum())} NaN), "
            f"the first at (row {rows[0]}, column {cols[0]})"
        )
    return a if raw else srgb_decode(a)


class Bitmap(eqx.Module):
    """An image texture: linear texels ``data`` ``(H, W, C)`` looked up at uv (module docstring for every convention).

    ``data`` is the one array a fit moves (per texel, as ``eqx.tree_at``
    replaces it); the mip pyramid is built from it at each trilinear lookup, so
    that gradients reach every texel through every level.

    Args:
        image: ``(H, W, C)`` floats, row 0 the top of the image; finite.
        filter: ``"nearest"``, ``"bilinear"`` (default, as Mitsuba) or ``"trilinear"``.
        wrap: ``"repeat"`` (default, as Mitsuba), ``"mirror"`` or ``"clamp"``.
        raw: False (default): ``image`` is sRGB-encoded and is linearised
            here; True: ``image`` is stored as it is (linear data, normal maps).
    """

    data: jnp.ndarray
    filter: str = eqx.field(static=True)
    wrap: str = eqx.field(static=True)
    raw: bool = eqx.field(static=True)

    def __init__(self, image, *, filter="bilinear", wrap="repeat", raw=False):
        if filter not in FILTERS:
            raise ValueError(f"Bitmap: filter must be one of {FILTERS}, got {filter!r}")
        if wrap not in WRAPS:
            raise ValueError(f"Bitmap: wrap must be one of {WRAPS}, got {wrap!r}")
        if not isinstance(raw, (bool, np.bool_)):
            raise TypeError(f"Bitmap: raw must be True or False, got {raw!r}")
        self.filter, self.wrap, self.raw = filter, wrap, bool(raw)
        self.data = _check_image(image, self.raw)

    @property
    def levels(self) -> int:
        """Number of mip levels, from ``H x W`` down to 1 x 1: ``1 + ceil(log2(max(H, W)))``."""
        return len(mip_sizes(*self.data.shape[:2]))

    def pyramid(self) -> tuple:
        """The mip levels ``(data, level 1, ..., 1 x 1)`` (module docstring), each ``(H_k, W_k, C)``."""
        return _pyramid(self.data)

    def mip_level(self, duv):
        """The level of detail ``lambda`` in ``[0, levels - 1]`` for uv derivatives ``duv`` ``(..., 2, 2)`` (module docstring).

        ``duv[..., k, :]`` is ``(du, dv)`` per pixel step along screen axis k.
        Returns ``(...)``, fractional: ``trilinear`` blends levels
        ``floor(lambda)`` and the one above.
        """
        return _mip_level(self.data.shape, _derivatives(duv, "Bitmap.mip_level"))

    def eval(self, uv, duv=None):
        """The filtered texture at ``uv`` ``(..., 2)``: ``(..., C)``.

        ``duv`` ``(..., 2, 2)`` (uv derivatives per pixel, see ``mip_level``)
        is used by ``trilinear`` only; without it ``trilinear`` is
        ``bilinear`` on level 0. For a ``repeat`` texture on a seamed
        parametrisation, pass differences through ``seam_safe_derivatives``.
        """
        uv = _points(uv, "uv", (2,), "Bitmap.eval")
        filt = self.filter
        if filt == "trilinear" and duv is None:
            filt = "bilinear"
        if filt != "trilinear":
            return _lookup(self.data, uv, filt, self.wrap)
        return _trilinear(self.data, uv, _derivatives(duv, "Bitmap.eval", uv.shape[:-1]), self.wrap)


def _derivatives(duv, where: str, points=None):
    """``duv`` as an array, checked to be ``(..., 2, 2)`` with ``...`` broadcasting to ``points`` (uv's leading shape)."""
    duv = jnp.asarray(duv)
    ok = duv.ndim >= 2 and duv.shape[-2:] == (2, 2)
    if ok and points is not None:
        try:
            ok = np.broadcast_shapes(duv.shape[:-2], points) == tuple(points)
        except ValueError:
            ok = False
    if not ok:
        want = "(..., 2, 2)" if points is None else f"{tuple(points) + (2, 2)} (uv's leading shape, then 2 x 2)"
        raise ValueError(f"{where}: duv must have shape {want}, got shape {tuple(duv.shape)}")
    return duv


# The lookups are jitted, as the repository's kernels are: one program per shape and mode
# instead of dozens of small operations dispatched one by one; inside a caller's jit, inlined.
@jax.jit
def _pyramid(data):
    levels = [data]
    for _ in range(len(mip_sizes(*data.shape[:2])) - 1):
        levels.append(_downsample(_downsample(levels[-1], 0), 1))
    return tuple(levels)


@functools.partial(jax.jit, static_argnums=0)
def _mip_level(shape, duv):
    h, w = shape[:2]
    texels = duv * jnp.asarray([w, h], dtype=duv.dtype)
    longest_sq = jnp.max(jnp.sum(texels * texels, axis=-1), axis=-1)
    # max(., 1) first: level 0 below one texel per pixel, and no log of 0 (or its infinite slope)
    return jnp.clip(0.5 * jnp.log2(jnp.maximum(longest_sq, 1.0)), 0.0, len(mip_sizes(h, w)) - 1.0)


@functools.partial(jax.jit, static_argnums=(2, 3))
def _lookup(data, uv, filt: str, wrap: str):
    h, w, c = data.shape
    return (_nearest if filt == "nearest" else _bilinear)(data.reshape(-1, c), 0, h, w, uv, wrap)


@functools.partial(jax.jit, static_argnums=3)
def _trilinear(data, uv, duv, wrap: str):
    h, w, c = data.shape
    level = jnp.broadcast_to(_mip_level(data.shape, duv), uv.shape[:-1])
    sizes = np.asarray(mip_sizes(h, w), dtype=np.int32)
    offsets = jnp.asarray(np.concatenate([[0], np.cumsum(sizes[:-1, 0] * sizes[:-1, 1])]), dtype=jnp.int32)
    heights, widths = jnp.asarray(sizes[:, 0]), jnp.asarray(sizes[:, 1])
    flat = jnp.concatenate([lv.reshape(-1, c) for lv in _pyramid(data)], axis=0)
    lo = jnp.floor(level)
    frac = (level - lo)[..., None].astype(uv.dtype)
    k0 = lo.astype(jnp.int32)
    k1 = jnp.minimum(k0 + 1, len(sizes) - 1)
    v0 = _bilinear(flat, offsets[k0], heights[k0], widths[k0], uv, wrap)
    v1 = _bilinear(flat, offsets[k1], heights[k1], widths[k1], uv, wrap)
    return (1.0 - frac) * v0 + frac * v1
