"""Whitted ray tracing: the ray tree traced once (geometry stage), folded differentiably (shading stage).

``prepare(scene, depth=D)`` traces every film sample's tree of reflected and
transmitted rays through the one ray-query interface (``_tree.py``) and returns
a ``RayTracer``: a pure, compiled function of ``scene.params`` that recomputes
every hit, direction and Fresnel weight on the recorded primitives and folds
the tree, ``I = local + w_r I_r + w_t I_t`` (``_fold.py``). It is what
``diffshade.render(scene, method="raytrace", depth=D)`` runs.

Neighbours: ``diffshade.visibility`` (the ray queries), ``diffshade.shading``
(the local model at every node), ``diffshade.render`` (the film).
"""

from ._bundles import DEFAULT_BUNDLES as DEFAULT_BUNDLES
from ._render import CUT_WARNING as CUT_WARNING, RayTracer as RayTracer, prepare as prepare
from ._tree import (
    DEFAULT_CUTOFF as DEFAULT_CUTOFF,
    DEFAULT_DEPTH as DEFAULT_DEPTH,
    TRANSPARENT_SHADOWS as TRANSPARENT_SHADOWS,
    check_options as check_options,
    changed_samples as changed_samples,
    RayTree as RayTree,
    primitives as primitives,
    trace_tree as trace_tree,
)
