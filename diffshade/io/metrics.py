"""Image error measures for comparing a render against a reference (Mitsuba, an exact image).

Every comparison in diffshade (``diffshade compare``, ``tests/test_mitsuba.py``,
the benchmarks) states its measure with these definitions, over the
*interior* pixels: pixels whose whole ``(2b+1) x (2b+1)`` neighbourhood sees the
front of one and the same shape, with no crease (normals turning by more than
``CREASE_ANGLE``) in it. Silhouettes, contact lines and creases are left out
because there a pixel's colour depends on how much of its area each surface
covers: Mitsuba integrates that over the pixel (box filter), a G-buffer samples
the pixel centre, and the difference says nothing about the shading.

- ``rel_rmse = sqrt(mean |a - b|^2) / sqrt(mean |b|^2)`` over interior pixels and channels;
- ``median_rel``: the median over interior pixels of ``sum_c |a_c - b_c| / sum_c b_c``,
  counting only pixels where the reference is brighter than ``1e-3`` of its
  interior maximum (a relative difference of black pixels is undefined; such
  pixels still count in ``rel_rmse`` and ``max_abs``);
- ``max_abs``: the largest absolute difference over *all* pixels and channels;
- ``noise_rel_rmse``: with two independent reference renders ``b1``, ``b2`` of
  the same scene, the relative RMSE of the Monte Carlo noise of their mean
  ``(b1 + b2) / 2``, estimated as ``rms(b1 - b2) / 2 / rms(b)`` (each render's
  noise is ``rms(b1 - b2) / sqrt(2)``; the mean of two has ``1 / sqrt(2)`` of that).

Neighbours: visibility/ (the G-buffer the mask comes from), cli/
(``diffshade compare``), mitsuba/ (the references).
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from .._validate import validate_image
from ..visibility import gbuffer, scene_geometry

__all__ = ["ImageErrors", "interior_mask", "scene_interior_mask", "image_errors", "RELATIVE_FLOOR", "CREASE_ANGLE"]

#: Pixels darker than this fraction of the interior maximum are left out of ``median_rel``.
RELATIVE_FLOOR = 1e-3

#: Neighbouring pixels whose normals differ by more than this (degrees) lie across a
#: crease. A smooth sphere filling 45 pixels turns its normal by ~4 degrees a pixel.
CREASE_ANGLE = 30.0


class ImageErrors(NamedTuple):
    """The error measures of one comparison (see the module docstring)."""

    rel_rmse: float
    median_rel: float
    max_abs: float
    noise_rel_rmse: float  # nan without a second reference render
    interior_pixels: int

    def as_dict(self) -> dict:
        return {k: float(v) if k != "interior_pixels" else int(v) for k, v in self._asdict().items()}


def interior_mask(gbuffer, border: int = 1, crease_angle: float | None = CREASE_ANGLE) -> np.ndarray:
    """``(H, W)`` bool: pixels whose ``(2 border + 1)^2`` neighbourhood sees the front of one smooth surface.

    Edges of what the camera sees are left out: silhouettes, boundaries between
    shapes and, with ``crease_angle``, creases (a cube's edges), where the
    shading normals of neighbouring pixels differ by more than that angle.

    Args:
        gbuffer: a ``GBuffer`` at the image's resolution (``prepare(scene).gbuffer``
            without supersampling), or anything with ``front`` and ``material_id``
            (and ``shading_normal`` for creases).
        border: how many pixels to stay away from those edges.
        crease_angle: degrees; None keeps creases in.
    """
    front = np.asarray(gbuffer.front, dtype=bool)
    material = np.where(front, np.asarray(gbuffer.material_id), -1)
    H, W = front.shape
    b = int(border)
    if b < 0:
        raise ValueError(f"border must be >= 0, got {border}")
    mask = front.copy()
    if b == 0:
        return mask
    normals = getattr(gbuffer, "shading_normal", None) if crease_angle is not None else None
    if normals is not None:
        normals = np.pad(np.asarray(normals, dtype=np.float64), ((b, b), (b, b), (0, 0)))
        cos_crease = np.cos(np.deg2rad(float(crease_angle)))
    padded = np.pad(material, b, constant_values=-1)
    for di in range(-b, b + 1):
        for dj in range(-b, b + 1):
            mask &= padded[b + di : b + di + H, b + dj : b + dj + W] == material
            if normals is not None:
                cos = np.sum(normals[b + di : b + di + H, b + dj : b + dj + W] * normals[b : b + H, b : b + W], axis=-1)
                mask &= cos >= cos_crease
    return mask


def scene_interior_mask(scene, border: int = 1, crease_angle: float | None = CREASE_ANGLE) -> np.ndarray:
    """``interior_mask`` of ``scene``'s camera view: primary visibility only (no shadow rays, no shading)."""
    return interior_mask(gbuffer(scene.camera, scene_geometry(scene.shapes)), border, crease_angle)


def _checked_image(x, name, shape=None):
    a = validate_image(x, name)
    if shape is not None and a.shape != shape:
        raise ValueError(f"{name} has shape {a.shape}, but the render has shape {shape}")
    return a


def image_errors(image, reference, mask=None, reference2=None) -> ImageErrors:
    """Error measures of ``image`` against ``reference`` (module docstring), on ``mask``.

    Args:
        image, reference: ``(H, W, 3)`` linear images.
        mask: ``(H, W)`` bool interior pixels (default: every pixel).
        reference2: an independent second render of the reference, for the noise
            estimate; the measures then compare against the mean of the two.
    """
    a = _checked_image(image, "image")
    b = _checked_image(reference, "reference", a.shape)
    noise = float("nan")
    if mask is None:
        mask = np.ones(a.shape[:2], dtype=bool)
    mask = np.asarray(mask, dtype=bool)
    if mask.shape != a.shape[:2]:
        raise ValueError(f"mask has shape {mask.shape}, the images are {a.shape[:2]}")
    if not mask.any():
        raise ValueError("the interior mask is empty: no pixel sees the front of a shape away from its silhouette")
    if reference2 is not None:
        b2 = _checked_image(reference2, "reference2", a.shape)
        diff = b[mask] - b2[mask]
        b = 0.5 * (b + b2)
        rms_b = np.sqrt(np.mean(b[mask] ** 2))
        noise = float(np.sqrt(np.mean(diff**2)) / 2.0 / rms_b) if rms_b > 0 else float("nan")
    am, bm = a[mask], b[mask]
    rms_b = np.sqrt(np.mean(bm**2))
    rel_rmse = float(np.sqrt(np.mean((am - bm) ** 2)) / rms_b) if rms_b > 0 else float("inf")
    total = bm.sum(axis=-1)
    lit = total > RELATIVE_FLOOR * total.max() if total.max() > 0 else np.zeros_like(total, dtype=bool)
    rel = np.abs(am - bm).sum(axis=-1)[lit] / total[lit]
    median_rel = float(np.median(rel)) if rel.size else float("nan")
    return ImageErrors(
        rel_rmse=rel_rmse,
        median_rel=median_rel,
        max_abs=float(np.max(np.abs(a - b))),
        noise_rel_rmse=noise,
        interior_pixels=int(mask.sum()),
    )
