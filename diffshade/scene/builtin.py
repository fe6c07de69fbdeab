"""Built-in scenes, by name: what the CLI, the demo, the notebooks and the benchmarks use.

``builtin(name, **overrides)`` returns a ``Scene``; ``NAMES`` lists them:

- ``sphere``: a classic-Phong unit sphere under one point light and an ambient light.
- ``floor``: a diffuse floor lit by an attenuated point light from just above it
  (what attenuation fits look at).
- ``three_lights``: a Phong sphere on a floor under a point, a directional and a
  spot light (the performance scene of the benchmarks).
- ``diffuse``: a Lambertian sphere under a directional light only (the cheapest
  effect set: no pow, no attenuation).
- ``whitted``: the seed's ray-tracing scene, six objects under two point lights,
  each showing one behaviour: a glass ball reflects and refracts, a glass block
  totally reflects inside its sides, a mirror ball reflects, a diffuse floor
  diffuses, a box blocks a light, and a transparent sheet attenuates the light
  through it without blocking it (its shadow shows with
  ``transparent_shadows="attenuate"``). Rendered with ``method="raytrace"``.

Neighbours: mesh.py (meshes), _scene.py (``Scene``), cli/ (``diffshade scenes``).
"""

from __future__ import annotations

import inspect

from .camera import Camera
import numpy as np

from .mesh import box, icosphere, rectangle, rotate, scale, translate
from .lights import AmbientLight, Attenuation, DirectionalLight, PointLight, SpotLight
from .materials import Phong, lambertian
from ._scene import Scene, Shape

__all__ = ["builtin", "NAMES", "DEFAULT_SPHERE_LEVEL"]

#: Icosphere subdivision level of the built-in spheres: the level at which Phong
#: shading of the mesh matches the exact sphere to < 0.1% relative RMSE on interior
#: pixels (docs/benchmarks.md).
DEFAULT_SPHERE_LEVEL = 5

#: Floors are ``rectangle``s split into this many quads per side, so that Gouraud and
#: flat shading have vertices and faces to evaluate the lighting at.
FLOOR_RESOLUTION = 32


def _camera(width, height, origin=(0.0, 0.0, 4.0), target=(0.0, 0.0, 0.0), fov=40.0):
    return Camera.look_at(origin, target, (0.0, 1.0, 0.0), fov=fov, width=width, height=height)


def _floor():
    """An 8 x 8 floor at y = -1, facing up."""
    return rectangle(translate((0.0, -1.0, 0.0)) @ rotate((1.0, 0.0, 0.0), -90.0) @ scale(4.0), resolution=FLOOR_RESOLUTION)


def _sphere_scene(width=256, height=256, level=DEFAULT_SPHERE_LEVEL, form="classic", n=50.0):
    material = Phong(ka=(0.9, 0.3, 0.2), kd=(0.7, 0.25, 0.15), ks=(0.4, 0.4, 0.4), n=n, form=form)
    return Scene(
        camera=_camera(width, height),
        shapes=[Shape(icosphere(level=level), material, name="sphere")],
        lights=[PointLight(position=(3.0, 4.0, 5.0), intensity=40.0)],
        ambient=AmbientLight(0.05),
    )


def _floor_scene(width=256, height=256):
    floor = _floor()
    return Scene(
        camera=_camera(width, height, origin=(0.0, 2.5, 5.0), target=(0.0, -1.0, 0.0), fov=50.0),
        shapes=[Shape(floor, lambertian((0.6, 0.6, 0.6)), name="floor")],
        lights=[PointLight(position=(0.0, 0.0, 0.0), intensity=2.0, attenuation=Attenuation(c=0.2, l=0.5, q=0.3))],
    )


def _three_lights_scene(width=256, height=256, level=DEFAULT_SPHERE_LEVEL):
    floor = _floor()
    ball = Phong(ka=(0.2, 0.4, 0.9), kd=(0.15, 0.35, 0.8), ks=0.5, n=40.0)
    return Scene(
        camera=_camera(width, height, origin=(0.0, 1.5, 5.0), target=(0.0, -0.2, 0.0)),
        shapes=[Shape(icosphere(level=level), ball, name="sphere"), Shape(floor, lambertian(0.5), name="floor")],
        lights=[
            PointLight(position=(3.0, 4.0, 3.0), intensity=(30.0, 28.0, 25.0)),
            DirectionalLight(direction=(1.0, -1.0, -0.5), intensity=(0.25, 0.3, 0.4)),
            SpotLight(position=(-3.0, 3.0, 2.0), direction=(3.0, -3.5, -2.0), intensity=20.0, cutoff_angle=25.0),
        ],
        ambient=AmbientLight(0.03),
    )


def _diffuse_scene(width=256, height=256, level=DEFAULT_SPHERE_LEVEL):
    return Scene(
        camera=_camera(width, height),
        shapes=[Shape(icosphere(level=level), lambertian((0.8, 0.5, 0.3)), name="sphere")],
        lights=[DirectionalLight(direction=(-1.0, -1.0, -1.0), intensity=1.0)],
    )


def _whitted_scene(width=256, height=192, level=DEFAULT_SPHERE_LEVEL):
    glass = Phong(kd=0.0, ks=0.0, ka=0.0, kt=1.0, ior=1.5, fresnel=True)

    def ball(centre, radius, material, name):
        return Shape(icosphere(centre, radius, level=level), material, name=name, sphere=(np.asarray(centre, float), radius))

    sheet = rectangle(translate((0.9, -0.05, 1.3)) @ rotate((0.0, 1.0, 0.0), -20.0) @ scale((0.55, 0.5, 1.0)))
    return Scene(
        camera=_camera(width, height, origin=(0.0, 2.2, 7.0), target=(0.0, -0.4, 0.0), fov=45.0),
        shapes=[
            ball((-1.7, -0.3, 0.2), 0.7, glass, "glass_ball"),  # 1: reflects and refracts
            # 2 (its bottom a hair above the floor: a face in the floor's plane would tie with it)
            Shape(box(translate((-0.1, -0.54, 1.9)) @ rotate((0.0, 1.0, 0.0), 30.0) @ scale(0.45)), glass, name="glass_block"),
            ball((1.8, -0.3, -0.3), 0.7, Phong(kd=0.0, ks=0.0, ka=0.0, kr=0.85), "mirror_ball"),  # 3: reflects
            Shape(_floor(), Phong(kd=(0.65, 0.6, 0.5), ks=0.1, n=20.0), name="floor"),  # 4: diffuses
            Shape(box(translate((0.2, -0.5, -1.6)) @ scale(0.5)), lambertian((0.7, 0.2, 0.15)), name="blocker"),  # 5
            Shape(sheet, Phong(kd=(0.05, 0.15, 0.25), ka=0.0, ks=0.0, kt=0.6), name="sheet"),  # 6: attenuates
        ],
        lights=[PointLight(position=(2.5, 5.0, 3.5), intensity=22.0), PointLight(position=(-3.5, 4.0, -1.0), intensity=12.0)],
        ambient=AmbientLight(0.04),
    )


_BUILDERS = {
    "sphere": _sphere_scene,
    "floor": _floor_scene,
    "three_lights": _three_lights_scene,
    "diffuse": _diffuse_scene,
    "whitted": _whitted_scene,
}
NAMES = tuple(_BUILDERS)


def builtin(name: str, **overrides) -> Scene:
    """The built-in scene ``name`` (see ``NAMES``); keywords such as ``width``, ``height`` (and ``level`` for spheres)."""
    try:
        build = _BUILDERS[name]
    except KeyError:
        raise ValueError(f"unknown built-in scene {name!r}; available: {', '.join(NAMES)}") from None
    accepted = tuple(inspect.signature(build).parameters)
    unknown = sorted(set(overrides) - set(accepted))
    if unknown:
        raise ValueError(f"built-in scene {name!r} takes {', '.join(accepted)}; got unknown {', '.join(unknown)}")
    return build(**overrides)
