"""Scenes, and the set of effects a scene calls for.

A ``Scene`` is a camera, shapes (a mesh with a material and a name), local lights,
an optional ambient light and an optional depth cue. Its *shading parameters*
(``scene.params``: materials, lights, ambient, depth cue) are the differentiable
pytree the shading stage takes; everything else belongs to the geometry stage.

``effects(scene, fitted=())`` names what must be simulated, from the scene's
structure and from values that are exactly zero and not being fitted:

=============  ============================================================
``ambient``    an ambient light of non-zero intensity and some k_a != 0
``diffuse``    a local light and some k_d != 0
``specular``   a local light and some k_s != 0
``attenuation`` a point or spot light (distance attenuation)
``spot``       a spot light (cone falloff)
``depth_cue``  a depth cue
=============  ============================================================

The renderer compiles one shading function per effect set, so a diffuse scene
under a directional light traces no ``pow`` and no attenuation.

Neighbours: lights.py and materials.py (the parts), render.py (uses ``effects``).
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import numpy as np

from .camera import Camera
from .lights import AbstractLight, AmbientLight, DepthCue, _concrete
from .materials import Phong

__all__ = ["Scene", "Shape", "ShadingParams", "effects", "EFFECTS"]

EFFECTS = frozenset({"ambient", "diffuse", "specular", "attenuation", "spot", "depth_cue"})


class ShadingParams(NamedTuple):
    """The differentiable inputs of the shading stage (a pytree)."""

    materials: tuple
    lights: tuple
    ambient: AmbientLight | None
    depth_cue: DepthCue | None


class Shape(eqx.Module):
    """A triangle mesh with one material. ``name`` is the Mitsuba id where there is one."""

    mesh: object
    material: Phong
    name: str = eqx.field(static=True, default="")


class Scene(eqx.Module):
    """Camera, shapes and lights: what ``render`` takes."""

    camera: Camera
    shapes: tuple
    lights: tuple
    ambient: AmbientLight | None = None
    depth_cue: DepthCue | None = None

    def __init__(self, camera, shapes, lights=(), ambient=None, depth_cue=None):
        if not isinstance(camera, Camera):
            raise TypeError(f"Scene.camera must be a diffshade Camera, got {type(camera).__name__}")
        shapes = tuple(shapes) if isinstance(shapes, (list, tuple)) else (shapes,)
        if not shapes:
            raise ValueError("Scene needs at least one shape")
        for s in shapes:
            if not isinstance(s, Shape):
                raise TypeError(f"Scene.shapes must hold Shape objects, got {type(s).__name__}")
        lights = tuple(lights) if isinstance(lights, (list, tuple)) else (lights,)
        for light in lights:
            if isinstance(light, AmbientLight):
                raise TypeError("pass an AmbientLight as Scene(ambient=...), not in lights")
            if not isinstance(light, AbstractLight):
                raise TypeError(f"Scene.lights must hold lights, got {type(light).__name__}")
        if ambient is not None and not isinstance(ambient, AmbientLight):
            raise TypeError(f"Scene.ambient must be an AmbientLight, got {type(ambient).__name__}")
        if depth_cue is not None and not isinstance(depth_cue, DepthCue):
            raise TypeError(f"Scene.depth_cue must be a DepthCue, got {type(depth_cue).__name__}")
        names = [s.name for s in shapes if s.name]
        if len(names) != len(set(names)):
            raise ValueError(f"Scene: shape names must be unique, got {names}")
        self.camera, self.shapes, self.lights = camera, shapes, lights
        self.ambient, self.depth_cue = ambient, depth_cue

    @property
    def materials(self) -> tuple:
        return tuple(s.material for s in self.shapes)

    @property
    def params(self) -> ShadingParams:
        """The shading stage's differentiable inputs."""
        return ShadingParams(self.materials, self.lights, self.ambient, self.depth_cue)

    def with_params(self, params: ShadingParams) -> "Scene":
        """This scene with its materials and lights replaced by ``params``."""
        shapes = tuple(eqx.tree_at(lambda s: s.material, s, m) for s, m in zip(self.shapes, params.materials))
        return Scene(self.camera, shapes, params.lights, params.ambient, params.depth_cue)

    @property
    def effects(self) -> frozenset:
        """What this scene calls for, with no parameter being fitted (see ``effects``)."""
        return effects(self)


def _nonzero(x) -> bool:
    c = _concrete(x)
    return c is None or bool(np.any(c != 0.0))


def _is_fitted(fitted, field: str) -> bool:
    return any(f == field or f.endswith("." + field) for f in fitted)


def effects(scene: Scene, fitted=()) -> frozenset:
    """The effects ``scene`` calls for when the parameters named in ``fitted`` vary.

    A term is left out only when it is *exactly* zero and not fitted: fitting
    ``ks`` of a material whose ``ks`` starts at 0 keeps ``specular``.
    """
    fitted = tuple(fitted)
    mats = scene.materials
    out = set()
    if scene.ambient is not None and (_nonzero(scene.ambient.intensity) or _is_fitted(fitted, "intensity")):
        if any(_nonzero(m.ka) for m in mats) or _is_fitted(fitted, "ka"):
            out.add("ambient")
    if scene.lights:
        if any(_nonzero(m.kd) for m in mats) or _is_fitted(fitted, "kd"):
            out.add("diffuse")
        if any(_nonzero(m.ks) for m in mats) or _is_fitted(fitted, "ks"):
            out.add("specular")
        for light in scene.lights:
            out |= light.effects
    if scene.depth_cue is not None:
        out.add("depth_cue")
    return frozenset(out)
