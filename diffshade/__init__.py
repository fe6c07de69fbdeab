"""diffshade: a differentiable renderer in JAX for material fitting.

Classic illumination models (ambient, Lambert, Phong, attenuation, directional,
point and spot lights, depth cueing) and shading algorithms (flat, Gouraud,
Phong) over a geometry stage that runs once, and a shading stage that is
jit-compiled, specialised by ``scene.effects`` and differentiable in every
material and light value.

    >>> import diffshade as ds
    >>> scene = ds.scenes.builtin("sphere")
    >>> image = ds.render(scene, shading="phong")      # (H, W, 3) linear radiance

See DESIGN.md for the design and the public contract, and docs/architecture.md
for the map of the packages (scene/, visibility/, shading/, render/, radiosity/,
fit/, mitsuba/, io/, cli/) and the way their imports point.
"""

from . import color as color
from . import radiosity as radiosity
from .fit import FitResult as FitResult, fit as fit
from .io import images as imageio, metrics as metrics
from .render import Renderer as Renderer, prepare as prepare, render as render
from .render import RenderInfo as RenderInfo, RtolNotReachedWarning as RtolNotReachedWarning
from .scene import (
    AmbientLight as AmbientLight,
    AreaLight as AreaLight,
    MeshAreaLight as MeshAreaLight,
    Attenuation as Attenuation,
    Camera as Camera,
    DepthCue as DepthCue,
    DirectionalLight as DirectionalLight,
    Phong as Phong,
    PointLight as PointLight,
    ReconstructionFilter as ReconstructionFilter,
    Scene as Scene,
    ShadingParams as ShadingParams,
    Shape as Shape,
    SpotLight as SpotLight,
    builtin as scenes,
    effects as effects,
    lambertian as lambertian,
    mesh as geometry,
)

__version__ = "0.1.0"


def load(source, **options):
    """A Mitsuba scene (XML file path or scene dict) as a diffshade ``Scene``.

    A thin wrapper of ``diffshade.mitsuba.load`` (see there for the supported
    plugins, units and errors); Mitsuba is imported on first use only.
    ``options`` are its keywords: the loader's own (``sphere_level``,
    ``rectangle_resolution``, ``area_samples``) and the values of an XML file's
    ``$name`` parameters, as ``mi.load_file(path, res=64)`` takes them:
    ``ds.load("scene.xml", res=64, area_samples=64)``.
    """
    # Mitsuba on first use: importing it costs seconds and registers plugins, which
    # rendering and fitting a diffshade scene never need
    from .mitsuba import load as _load

    return _load(source, **options)
