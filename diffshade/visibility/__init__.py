"""The geometry stage: primary visibility, the G-buffer and every ray query, run once per scene.

Nothing here is differentiated. ``gbuffer`` gives per-pixel geometry,
``shadow_visibility`` the shadow-ray visibility of every light sample; both go
through the ray back-ends (pure JAX: ``_raster`` and ``_jax_rays``; Mitsuba's
BVH: ``_mitsuba``). The shading stage (``diffshade.shading``) takes these
arrays as constants.
"""

from ._gbuffer import (
    GBuffer as GBuffer,
    GEOMETRY_BACKENDS as GEOMETRY_BACKENDS,
    JAX_PRIMARY_LIMIT as JAX_PRIMARY_LIMIT,
    JAX_SHADOW_RAY_LIMIT as JAX_SHADOW_RAY_LIMIT,
    SHADOW_BACKENDS as SHADOW_BACKENDS,
    SHADOW_RAY_OFFSET as SHADOW_RAY_OFFSET,
    SHADOW_TMAX_SHRINK as SHADOW_TMAX_SHRINK,
    SceneGeometry as SceneGeometry,
    _backend_function as _backend_function,
    gbuffer as gbuffer,
    scene_geometry as scene_geometry,
    shadow_ray_offset as shadow_ray_offset,
    shadow_visibility as shadow_visibility,
    sphere_gbuffer as sphere_gbuffer,
)
from ._jax_rays import BARY_EPS as BARY_EPS, RAY_BLOCK as RAY_BLOCK, TRIANGLE_CHUNK as TRIANGLE_CHUNK, _FIELDS as _FIELDS, _triangle_fields as _triangle_fields, occluded as occluded
from ._raster import Fragments as Fragments, edge_records as edge_records, rasterize as rasterize
