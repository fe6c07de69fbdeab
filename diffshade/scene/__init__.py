"""Scene data: camera, meshes, lights, materials, the ``Scene`` and its effects.

Everything here is plain data (frozen ``eqx.Module``s and numpy meshes); the
geometry stage (``diffshade.visibility``) reads it, the shading stage
(``diffshade.shading``) evaluates its parameters. ``builtin`` holds the
built-in scenes (``ds.scenes``), ``mesh`` the mesh generators (``ds.geometry``).
"""

from . import builtin as builtin, mesh as mesh
from ._scene import (
    CONVEXITY_RTOL as CONVEXITY_RTOL,
    EFFECTS as EFFECTS,
    SECONDARY_EFFECTS as SECONDARY_EFFECTS,
    Scene as Scene,
    ShadingParams as ShadingParams,
    Shape as Shape,
    can_occlude as can_occlude,
    TERM_COEFFICIENTS as TERM_COEFFICIENTS,
    effects as effects,
    shading_terms as shading_terms,
    mesh_is_convex as mesh_is_convex,
)
from .camera import FILTER_KINDS as FILTER_KINDS, Camera as Camera, ReconstructionFilter as ReconstructionFilter, as_rfilter as as_rfilter, look_at as look_at
from .lights import (
    AbstractLight as AbstractLight,
    AmbientLight as AmbientLight,
    AREA_LIGHTS as AREA_LIGHTS,
    AreaLight as AreaLight,
    MeshAreaLight as MeshAreaLight,
    Attenuation as Attenuation,
    DepthCue as DepthCue,
    DirectionalLight as DirectionalLight,
    PointLight as PointLight,
    SpotLight as SpotLight,
    as_float as as_float,
    concrete as concrete,
    direction3 as direction3,
    nonnegative as nonnegative,
    rgb as rgb,
    scalar as scalar,
    vec3 as vec3,
)
from .materials import PHONG_FORMS as PHONG_FORMS, Phong as Phong, lambertian as lambertian
from .mesh import Mesh as Mesh, concatenate as concatenate, icosphere as icosphere, normalize_rows as normalize_rows, rectangle as rectangle
from .builtin import DEFAULT_SPHERE_LEVEL as DEFAULT_SPHERE_LEVEL
