"""The geometry stage: primary visibility, the G-buffer and every ray query, run once per scene.

Nothing here is differentiated. Every ray query goes through one interface
(``AbstractRayBackend``: ``primary(camera, pixels=None)``, ``closest_hit(origins,
directions, tmax)``, ``occluded(origins, directions, tmax)``) with two
implementations over one mesh and optional analytic spheres (seen by
``closest_hit`` and ``occluded``, not yet by ``primary``), ``JaxBackend``
(pure JAX: the tiled z-buffer ``_raster`` and the brute-force triangle and
sphere kernels ``_jax_rays``) and ``MitsubaBackend``
(Mitsuba's BVH, ``_mitsuba``), chosen by one rule, ``ray_backend``
(``_backends.py``). Every ray epsilon and offset is in ``_epsilons.py``.
``gbuffer`` gives per-pixel geometry and ``shadow_visibility`` the
shadow-ray visibility of every light sample (``_gbuffer.py``); radiosity's
segment visibility and hemicube use the interface directly. The shading
stage (``diffshade.shading``) takes these arrays as constants.
"""

from ._backends import (
    GEOMETRY_BACKENDS as GEOMETRY_BACKENDS,
    JAX_PRIMARY_LIMIT as JAX_PRIMARY_LIMIT,
    JAX_RAY_LIMIT as JAX_RAY_LIMIT,
    RAY_QUERIES as RAY_QUERIES,
    AbstractRayBackend as AbstractRayBackend,
    Hits as Hits,
    JaxBackend as JaxBackend,
    MitsubaBackend as MitsubaBackend,
    ray_backend as ray_backend,
)
from ._epsilons import (
    BARY_EPS as BARY_EPS,
    DET_REL_EPS as DET_REL_EPS,
    NEAR_PLANE_REL as NEAR_PLANE_REL,
    RAY_EPSILON as RAY_EPSILON,
    SHADOW_RAY_OFFSET as SHADOW_RAY_OFFSET,
    SHADOW_TMAX_SHRINK as SHADOW_TMAX_SHRINK,
    T_MIN_REL_EPS as T_MIN_REL_EPS,
    shadow_ray_offset as shadow_ray_offset,
)
from ._gbuffer import (
    GBuffer as GBuffer,
    SceneGeometry as SceneGeometry,
    checked_pixel_indices as checked_pixel_indices,
    gbuffer as gbuffer,
    pixel_samples as pixel_samples,
    scene_geometry as scene_geometry,
    shadow_visibility as shadow_visibility,
    sphere_extent as sphere_extent,
    sphere_gbuffer as sphere_gbuffer,
    take_samples as take_samples,
)
from ._raster import Fragments as Fragments, edge_records as edge_records, rasterize as rasterize
