"""The film: how shaded (super)samples become pixels, the way Mitsuba's ``hdrfilm`` makes them.

A pixel (row i, column j) is the filter-weighted mean of the samples around
its centre ``(j + 0.5, i + 0.5)``:

    L_ij = sum_s w(x_s - j - 0.5) w(y_s - i - 0.5) L_s / sum_s w(x_s - j - 0.5) w(y_s - i - 0.5),

``w`` the camera's ``ReconstructionFilter``, the sums over the samples inside
the image. Mitsuba draws its samples uniformly over the image, so its pixel is
the ratio of the two integrals; diffshade shades ``s x s`` samples at the
sub-pixel centres of every pixel and weighs each by the filter's mean over the
sample's cell (``axis_weights``): the exact film of the image that is constant
over each cell. With the box of radius 0.5 that is the plain mean of the
pixel's own samples (``box_filter``); a wider filter reaches across pixel
borders into the neighbours' samples.

The samples lie on a product grid and the weight is a product, so the
normaliser is too: each axis' weights are normalised on their own
(``axis_weights``), and the whole image is two 1-D filters, each a short sum of
strided slices (no gather, cheap to differentiate). A film of some pixels only
(``Film.at_pixels``, a fit's masked pixels) keeps just the samples those pixels
read, and combines them in two 1-D gathers (``_Taps``: Kx + Ky taps per pixel, not Kx Ky).

Neighbours: scene/camera.py (``ReconstructionFilter``), visibility/_gbuffer.py
(the sample layout: ``pixel_samples``, ``GBuffer.at_samples``), _render.py and
radiosity/_render.py (both renderers display through a ``Film``).
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from .._xla import device_array
from ..scene import ReconstructionFilter
from ..visibility import checked_pixel_indices, pixel_samples

__all__ = ["Film", "box_filter", "axis_weights"]


def box_filter(image, s):
    """The mean of each ``s x s`` block of ``image`` ``(s H, s W, C)``: ``(H, W, C)``."""
    if s == 1:
        return image
    H, W = image.shape[0] // s, image.shape[1] // s
    return image.reshape(H, s, W, s, image.shape[-1]).mean(axis=(1, 3))


@functools.lru_cache(maxsize=64)
def axis_weights(rfilter: ReconstructionFilter, n: int, s: int) -> tuple[int, np.ndarray]:
    """One axis of the film: ``(m, W)``, pixel ``i`` reading samples ``i s - m + t`` with weights ``W[i, t]``.

    ``W`` is ``(n, K)`` float64; taps outside the ``n s`` samples of the axis
    weigh 0 and every row sums to 1 (the film's normalisation). ``K = s + 2 m``
    taps are symmetric about the pixel centre; taps of zero weight at both ends
    are trimmed. A sample's weight is the filter's mean over the sample's cell
    (its ``1/s``-pixel share of the axis): the exact film of the image that is
    constant over each cell, better than the filter at the cell's centre where
    samples are few (a tent at one sample per pixel would see its own pixel alone).
    """
    m = int(np.ceil(rfilter.radius * s)) + 1
    w = _cell_means(rfilter, (np.arange(s + 2 * m) - m + 0.5) / s - 0.5, 1.0 / s)
    # the cells tile the axis, so the central ones always overlap the filter's support
    trim = int(np.flatnonzero(w > 0.0)[0])  # symmetric: as many zero taps at the end
    w, m = w[trim : w.size - trim], m - trim
    taps = np.arange(n)[:, None] * s - m + np.arange(w.size)[None, :]
    weights = np.where((taps >= 0) & (taps < n * s), w[None, :], 0.0)
    weights = weights / weights.sum(axis=1, keepdims=True)  # > 0: a pixel's own central samples always weigh
    weights.setflags(write=False)
    return m, weights


#: Points per sample cell at which ``_cell_means`` averages the filter.
_CELL_POINTS = 256


def _cell_means(rfilter, centres, width):
    """The filter's mean over each sample's cell ``[c - width / 2, c + width / 2]`` (midpoint rule)."""
    u = (np.arange(_CELL_POINTS) + 0.5) / _CELL_POINTS - 0.5
    return rfilter.weight(centres[:, None] + width * u[None, :]).mean(axis=1)


def _filter_axis(x, axis: int, m: int, weights: np.ndarray, s: int):
    """``x`` filtered along ``axis`` (``n s`` samples to ``n`` pixels): a sum of ``K`` strided slices."""
    n, K = weights.shape
    pad = [(0, 0)] * x.ndim
    pad[axis] = (m, m)
    padded = jnp.pad(x, pad) if m else x
    shape = [1] * x.ndim
    shape[axis] = n
    out = None
    for t in range(K):
        piece = jax.lax.slice_in_dim(padded, t, t + (n - 1) * s + 1, stride=s, axis=axis)
        term = piece * jnp.asarray(weights[:, t].reshape(shape), x.dtype)
        out = term if out is None else out + term
    return out


class _Taps(NamedTuple):
    """A film of some pixels under a wide filter, in two 1-D stages (``Film.at_pixels``).

    Stage 1 filters along x: each needed (sample row, pixel column) pair ``r`` is
    ``h[r] = sum_k row_weight[r, k] sample[row_index[r, k]]``. Stage 2 along y:
    pixel ``p`` is ``sum_k weight[p, k] h[index[p, k]]``. ``Kx + Ky`` taps per
    pixel where one 2-D stage would take ``Kx Ky``.
    """

    samples: np.ndarray  # (U,) sorted whole-film sample ids that stage 1 reads
    row_index: np.ndarray  # (R, Kx) into ``samples``
    row_weight: np.ndarray  # (R, Kx)
    index: np.ndarray  # (P, Ky) into the R pairs
    weight: np.ndarray  # (P, Ky)


class Film(eqx.Module):
    """How a renderer's shaded samples become its pixels (module docstring).

    Attributes:
        rfilter: the reconstruction filter.
        supersample: ``s``: the renderer shades ``s x s`` samples per pixel.
        image: ``(H, W)``, the whole image's size in pixels.
        layout: the shape ``(rows, cols)`` of the sample array the renderer shades:
            ``(s H, s W)`` for the whole image, ``(s, P s)`` for ``P`` pixels under
            the pixel box (``visibility.pixel_samples``), ``(1, U)`` for the ``U``
            samples ``P`` pixels read under a wider filter.
        pixels: None for the whole image, else ``P``: the film's images are ``(P, C)``.
        taps: under a wider filter on ``P`` pixels, the two 1-D stages that make
            them (``_Taps``: index and weight arrays), and ``ids``: the pixels'
            and the samples' ids in the whole film, for a subset of this subset; else None.
    """

    rfilter: ReconstructionFilter = eqx.field(static=True)
    supersample: int = eqx.field(static=True)
    image: tuple = eqx.field(static=True)
    layout: tuple = eqx.field(static=True)
    pixels: int | None = eqx.field(static=True, default=None)
    taps: tuple | None = None
    ids: tuple | None = None

    @classmethod
    def whole(cls, rfilter: ReconstructionFilter, supersample: int, height: int, width: int) -> "Film":
        """The film of the whole ``height x width`` image."""
        s = int(supersample)
        return cls(rfilter, s, (int(height), int(width)), (int(height) * s, int(width) * s))

    def __call__(self, samples):
        """The pixels of shaded ``samples`` ``(rows, cols, C)`` laid out as ``layout``: ``(H, W, C)`` or ``(P, C)``."""
        s = self.supersample
        if self.taps is not None:
            row_index, row_weight, index, weight = self.taps
            flat = samples.reshape(-1, samples.shape[-1])
            h = jnp.einsum("rk,rkc->rc", row_weight.astype(samples.dtype), flat[row_index])
            return jnp.einsum("pk,pkc->pc", weight.astype(samples.dtype), h[index])
        if self.rfilter.is_pixel_box:
            out = box_filter(samples, s)
            return out if self.pixels is None else out.reshape(self.pixels, samples.shape[-1])
        H, W = self.image
        my, wy = axis_weights(self.rfilter, H, s)
        mx, wx = axis_weights(self.rfilter, W, s)
        return _filter_axis(_filter_axis(samples, 0, my, wy, s), 1, mx, wx, s)

    def at_pixels(self, idx, dtype) -> tuple[np.ndarray, "Film"]:
        """``(samples, film)``: the samples the pixels ``idx`` read, and the film that combines them.

        ``samples`` are flat indices into ``layout`` (for ``GBuffer.at_samples``);
        ``idx`` index the whole image, or this film's ``pixels`` when it has some.
        """
        s = self.supersample
        if self.ids is not None:  # a subset of a subset: the pixels' whole-film ids, then their samples here
            pixel_ids, sample_ids = self.ids
            pix = pixel_ids[checked_pixel_indices(idx, 1, self.pixels)]
        elif self.rfilter.is_pixel_box:
            samples = pixel_samples(idx, s, self.layout)
            return samples, Film(self.rfilter, s, self.image, samples.shape, samples.size // s**2)
        else:
            pix, sample_ids = checked_pixel_indices(idx, *self.image), None
        taps = self._taps(pix)
        where = taps.samples if sample_ids is None else np.searchsorted(sample_ids, taps.samples)
        film = Film(
            self.rfilter, s, self.image, (1, taps.samples.size), int(pix.size),
            taps=(device_array(taps.row_index, np.int32), device_array(taps.row_weight, dtype),
                  device_array(taps.index, np.int32), device_array(taps.weight, dtype)),
            ids=(pix, taps.samples),  # numpy: only the host reads them (a jit leaves unused leaves out)
        )  # fmt: skip
        return where.reshape(1, -1), film

    def _taps(self, pix) -> _Taps:
        """The two stages (``_Taps``) of the whole film's pixels ``pix``; taps of zero weight point at a read sample."""
        s, (H, W) = self.supersample, self.image
        my, wy = axis_weights(self.rfilter, H, s)
        mx, wx = axis_weights(self.rfilter, W, s)
        py, px = np.divmod(pix, W)
        rows = py[:, None] * s - my + np.arange(wy.shape[1])[None, :]  # (P, Ky) sample rows
        weight = wy[py]
        rows = np.where(weight > 0.0, rows, (py * s)[:, None])  # outside the image: the pixel's own first row
        pairs, index = np.unique(rows * W + px[:, None], return_inverse=True)  # (sample row, pixel column)
        r, j = np.divmod(pairs, W)
        cols = j[:, None] * s - mx + np.arange(wx.shape[1])[None, :]  # (R, Kx) sample columns
        row_weight = wx[j]
        cols = np.where(row_weight > 0.0, cols, (j * s)[:, None])
        samples, row_index = np.unique(r[:, None] * (W * s) + cols, return_inverse=True)
        return _Taps(samples, row_index.reshape(cols.shape), row_weight, index.reshape(rows.shape), weight)
