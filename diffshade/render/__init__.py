"""Rendering: ``prepare`` runs the geometry stage once and returns a ``Renderer`` of the parameters.

``render(scene, supersample=s)`` is ``prepare`` then one call; the default
``render(scene)`` also renders its edge pixels again, finer (``_accuracy.py``),
and ``render(scene, rtol=r)`` chooses the settings from pilot renders. Other methods (``radiosity``, and the
ray tracer, volumes to come) are siblings of this package and are reached
through ``render(method=...)``.
"""

from ._accuracy import (
    EDGE_SUPERSAMPLE as EDGE_SUPERSAMPLE,
    EDGE_THRESHOLD as EDGE_THRESHOLD,
    RADIOSITY_COUNTS as RADIOSITY_COUNTS,
    RADIOSITY_MAX_SUPERSAMPLE as RADIOSITY_MAX_SUPERSAMPLE,
    RenderInfo as RenderInfo,
    RtolNotReachedWarning as RtolNotReachedWarning,
    edge_pixels as edge_pixels,
    render_to_rtol as render_to_rtol,
)
from ._film import Film as Film, axis_weights as axis_weights
from ._render import (
    METHODS as METHODS,
    RADIOSITY_SHADINGS as RADIOSITY_SHADINGS,
    Renderer as Renderer,
    box_filter as box_filter,
    cast_floats as cast_floats,
    prepare as prepare,
    radiosity_display as radiosity_display,
    render as render,
)
