"""Textures: pure JAX functions from surface points or uv to values, differentiable in their parameters and texels.

Three kinds, and the maps that feed them:

- ``_mapping.py``: surface point -> uv (``sphere_uv`` as Mitsuba 3's sphere,
  the seed's ``ellipsoid_point`` and its inverse, ``planar_uv``,
  ``cylindrical_uv``, Mitsuba's ``to_uv`` as ``transform_uv``), with finite
  gradients at the poles and on the axis.
- ``_procedural.py``: periodic uv patterns (Mitsuba 3's ``checkerboard``,
  ``stripes``, ``sine_grating``, ``bricks``), with optional soft edges so that
  phases and frequencies can be fitted.
- ``_noise.py``: Perlin's improved gradient noise in 2-D and 3-D and the
  fractal textures on it (``fbm``, ``turbulence``, ``marble``, ``wood``).
- ``_bitmap.py``: ``Bitmap``, an image looked up as Mitsuba 3's ``bitmap``
  (nearest, bilinear, and trilinear over a mip pyramid; repeat, mirror,
  clamp), whose texels are the parameters a per-texel fit moves.
- ``_markov.py``: a Markov random field texture synthesised from an exemplar
  (``efros_leung``: Efros and Leung's non-parametric sampling, seeded, with a
  vectorised neighbourhood search); numpy, not differentiable.

Nothing here is wired into scenes or shading yet: these are the lookups the
shading stage will call at each G-buffer point (docs/architecture.md).
"""

from ._bitmap import (
    FILTERS as FILTERS,
    WRAPS as WRAPS,
    Bitmap as Bitmap,
    mip_sizes as mip_sizes,
    seam_safe_derivatives as seam_safe_derivatives,
)
from ._markov import EFROS_LEUNG_METHODS as EFROS_LEUNG_METHODS, efros_leung as efros_leung
from ._mapping import (
    cylindrical_uv as cylindrical_uv,
    ellipsoid_point as ellipsoid_point,
    ellipsoid_uv as ellipsoid_uv,
    planar_uv as planar_uv,
    sphere_uv as sphere_uv,
    transform_uv as transform_uv,
)
from ._noise import (
    GRADIENTS_2D as GRADIENTS_2D,
    GRADIENTS_3D as GRADIENTS_3D,
    fbm as fbm,
    marble as marble,
    perlin as perlin,
    turbulence as turbulence,
    wood as wood,
)
from ._procedural import bricks as bricks, checkerboard as checkerboard, sine_grating as sine_grating, stripes as stripes

__all__ = [
    "Bitmap",
    "FILTERS",
    "WRAPS",
    "mip_sizes",
    "seam_safe_derivatives",
    "sphere_uv",
    "ellipsoid_point",
    "ellipsoid_uv",
    "planar_uv",
    "cylindrical_uv",
    "transform_uv",
    "checkerboard",
    "stripes",
    "sine_grating",
    "bricks",
    "perlin",
    "fbm",
    "turbulence",
    "marble",
    "wood",
    "GRADIENTS_2D",
    "GRADIENTS_3D",
    "efros_leung",
    "EFROS_LEUNG_METHODS",
]
