"""The shading stage: what light leaves a point (``illumination``) and where it is evaluated (``algorithms``).

Pure, differentiable functions of the G-buffer (``diffshade.visibility``) and the
parameter pytree; the renderer (``diffshade.render``) jit-compiles them,
specialised by ``scene.effects``.
"""

from .algorithms import (
    SHADING_ALGORITHMS as SHADING_ALGORITHMS,
    ShadingPoints as ShadingPoints,
    evaluate as evaluate,
    shade_components as shade_components,
    shading_points as shading_points,
)
from .illumination import (
    apply_depth_cue as apply_depth_cue,
    lambert_polygon as lambert_polygon,
    local_illumination as local_illumination,
    specular_lobe as specular_lobe,
)
