"""Mitsuba 3 scenes (XML files or scene dicts) as diffshade ``Scene``s: ``load``.

Mitsuba does the reading: its own parser (``mitsuba.parser``: XML or dict,
``$param`` defaults, ``ref`` ids, version upgrades) builds the scene graph and
its own plugins are instantiated (``obj``/``ply`` readers, ``to_world``, default
BSDFs), in ``scalar_rgb``. diffshade then reads the instantiated objects through
``mi.traverse`` and their methods, so a value means here what it means to
Mitsuba. The parsed graph is kept alongside because it knows what the objects
do not: each object's plugin name and id (for errors), whether a sensor was
declared at all, and the sensor's ``fov_axis``.

Conversions (units as in DESIGN.md):

==========================  =====================================================
Mitsuba                      diffshade
==========================  =====================================================
``sphere``                   ``scene.icosphere(center, radius)`` from its ``to_world``;
                             ``Shape.sphere = (center, radius)`` for the ray tracer
``rectangle``                ``scene.rectangle(to_world)``
``cube``, ``obj``, ``ply``    ``Mesh`` of Mitsuba's buffers (``to_world`` applied) and
                             vertex normals (``face_normals``: flat faces)
``diffuse`` (rho)            ``lambertian(rho)``
``phong`` (diffshade's)      ``Phong(kd, ks, n, ka, form=...)``
``conductor``, material      a perfect mirror: ``Phong(kd=ka=ks=0, kr=specular_reflectance,
``none`` (its default)       kt=0)``; any other material (``Au``, or ``eta``/``k``) is refused
``dielectric``               ``Phong(kd=ka=ks=0, kr=0, kt=1, ior=int_ior/ext_ior,
                             fresnel=True)``: reflected F, transmitted 1 - F at each angle
                             (the ratio Mitsuba resolved, named materials such as ``bk7``
                             included); ``specular_reflectance``/``_transmittance`` other
                             than 1 are refused
``thindielectric``           a thin slab, rays not bent: ``Phong(kd=ka=ks=0, kr=R',
                             kt=1-R', ior=1)`` with ``R' = 2R/(1+R)`` the slab's total
                             reflectance (inter-reflections summed) and ``R`` the Fresnel
                             reflectance of ``int_ior/ext_ior`` at *normal incidence*:
                             constants, an approximation Mitsuba does not make (it
                             evaluates R per angle): for n = 1.5 it is 0.6 % below
                             Mitsuba's R' at 20 deg, 3.5 % at 30, 12 % at 40
``mask`` (opacity alpha)     the nested BSDF's material with ``ka, kd, ks, kr`` times alpha
                             and ``kt = (1 - alpha) + alpha kt_nested``, ``ior = 1``: the
                             seed's interpolated transparency. alpha one number (a texture
                             is refused); a ``dielectric`` inside is refused
``twosided``                 the nested (front) BSDF's material, with one warning per
                             ``load``: diffshade's materials are one-sided, so pixels that
                             see a face's back (``GBuffer.front`` false) are black where
                             Mitsuba shades them with the same (or the back) BSDF
``point`` (I_m)              ``PointLight(I_p = I_m / pi)``, inverse square
``attenuated_point``         ``PointLight(I_m / pi, Attenuation(c, l, q))``
``spot`` (I_m)               ``SpotLight(I_m / pi, profile="mitsuba")``
``directional`` (E)          ``DirectionalLight(E / pi)``
``constant`` (L)             ``AmbientLight(L)`` (Mitsuba allows one)
``area`` on a ``rectangle``  ``AreaLight`` (radiance L_e); the rectangle stays a
                             visible, reflecting ``Shape`` named by ``AreaLight.shape``
``area`` on an obj/ply quad  the same (``AreaLight.from_mesh``): a mesh that is one
                             planar parallelogram, as a luminaire made in a modeller is
``area`` on another mesh,    ``MeshAreaLight`` (``MeshAreaLight.from_mesh``): its triangles,
a ``sphere`` or a ``cube``   sampled by area; the shape stays visible and reflecting
``perspective``              ``Camera`` (fov, fov_axis, to_world, film size and filter, clips)
==========================  =====================================================

Anything else that the scene uses is a ``ValueError`` naming the plugin type
and its id. A plugin declared at the top level (a BSDF or texture by id) that
no shape, emitter or sensor references is left out with one warning naming
each, whatever its type: real scene files declare materials they never use.

Neighbours: _export.py (the way back, and reference renders), _plugins.py (the
``phong`` and ``attenuated_point`` plugins), scene/mesh.py, scene/lights.py,
scene/materials.py, scene/camera.py (the parts built here), scene/_scene.py.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import re
import warnings

import mitsuba as mi
import mitsuba.parser as parser
import numpy as np

from ..scene import Camera, ReconstructionFilter
from ..scene import Mesh, icosphere, rectangle
from ..scene import AmbientLight, AreaLight, Attenuation, DirectionalLight, MeshAreaLight, PointLight, SpotLight
from ..scene import Phong, lambertian
from ..scene import Scene, Shape
from ..scene import DEFAULT_SPHERE_LEVEL
from .._numerics import fresnel_dielectric
from ._plugins import register

__all__ = ["load", "LOAD_VARIANT", "SHAPE_TYPES", "BSDF_TYPES", "EMITTER_TYPES", "SENSOR_TYPES"]

_log = logging.getLogger(__name__)

#: The Mitsuba variant scenes are loaded in (a dict holding Mitsuba objects of
#: another variant, as ``to_mitsuba`` makes, is loaded in theirs).
LOAD_VARIANT = "scalar_rgb"

#: Plugin types ``load`` understands, by kind. ``area`` only on a ``rectangle``.
SHAPE_TYPES = ("sphere", "rectangle", "cube", "obj", "ply")
BSDF_TYPES = ("diffuse", "phong", "conductor", "dielectric", "thindielectric", "mask", "twosided")
EMITTER_TYPES = ("point", "attenuated_point", "spot", "directional", "constant", "area")

#: The shapes an ``area`` emitter may sit on: a ``rectangle`` or an obj/ply quad (an ``AreaLight``,
#: ``AreaLight.from_mesh``), any other obj/ply mesh, a ``sphere`` or a ``cube`` (a ``MeshAreaLight``).
AREA_HOSTS = SHAPE_TYPES + ("mesh",)
_AREA_HOSTS_RULE = f"area emitters may sit on the shapes {AREA_HOSTS}"
SENSOR_TYPES = ("perspective",)

# Textures that are one colour everywhere (value read as ``<name>.value``).
_CONSTANT_TEXTURES = ("uniform", "srgb", "srgb_d65", "d65", "regular", "irregular", "blackbody")

# Plugin kinds of Mitsuba objects handed over inside a dict (they have no parsed
# node, so only their class tells what they are); "mesh" is a user-built mi.Mesh.
_CLASS_KINDS = {
    "Mesh": "mesh",
    "Cube": "cube",
    "OBJMesh": "obj",
    "PLYMesh": "ply",
    "Rectangle": "rectangle",
    "Sphere": "sphere",
    "SmoothDiffuse": "diffuse",
    "PhongBSDF": "phong",
    "SmoothConductor": "conductor",
    "SmoothDielectric": "dielectric",
    "ThinDielectric": "thindielectric",
    "MaskBSDF": "mask",
    "TwoSidedBRDF": "twosided",
    "PointLight": "point",
    "AttenuatedPointEmitter": "attenuated_point",
    "SpotLight": "spot",
    "DirectionalEmitter": "directional",
    "ConstantBackgroundEmitter": "constant",
    "AreaLight": "area",
    "PerspectiveCamera": "perspective",
}

# Parsed nodes get this id prefix + their index before instantiation, so every
# instantiated object can be traced back to its node (user ids are kept aside:
# nested dict entries all share ids such as "bsdf" or "film").
_TAG = "__diffshade_node_"

# Relative tolerance on "equal" float32 quantities read back from Mitsuba
# (scale factors of a sphere's to_world, the resolved field of view): float32
# rounding is ~6e-8 per operation, so 1e-5 is far above it and far below any
# intended difference.
_F32_RTOL = 1e-5


# --------------------------------------------------------------------------- public


def load(
    source, *, sphere_level: int = DEFAULT_SPHERE_LEVEL, rectangle_resolution: int = 1, area_samples: int = 16,
    **params,
) -> Scene:
    """A Mitsuba scene (XML file or scene dict) as a diffshade ``Scene``.

    Mitsuba's own parser and plugins read the scene (in ``scalar_rgb``; the
    caller's variant is restored), so ``to_world`` chains, ``obj``/``ply``
    files, ``$param`` defaults and references by id behave exactly as in
    Mitsuba. The table in the module docstring lists the conversions and their
    units; ``mi.load_dict`` input gives the same ``Scene`` as the equivalent XML.

    Rules worth knowing:

    - Shape names are the Mitsuba ids; an unnamed shape is ``_unnamed_<k>``
      (``k`` its position in Mitsuba's parsed scene graph), kept unique.
    - A shape without a BSDF gets Mitsuba's default, ``diffuse`` 0.5.
    - Mesh vertex normals are Mitsuba's (from the file, or Mitsuba's smooth
      ones). A mesh Mitsuba holds without vertex normals (``face_normals=true``)
      is shaded flat by Mitsuba, so each of its faces gets its own three
      vertices, whose (diffshade) normals are the face normal.
    - ``flip_normals`` is honoured on meshes and rectangles (faces reversed,
      normals negated, an area light emitting to the other side); a sphere
      with flipped normals (seen from inside) is refused.
    - Two ``constant`` emitters are an error: Mitsuba allows one environment
      emitter per scene, and its message is passed on.
    - The integrator is ignored (diffshade computes direct illumination);
      so are the sampler and the film's pixel format. The film's
      reconstruction filter (``box``, ``tent``, ``gaussian``; Mitsuba's
      default is ``gaussian``) becomes the camera's ``rfilter``, which
      ``render`` applies. Other filters (``mitchell``, ``catmullrom``,
      ``lanczos``) are modelled as ``gaussian`` with a warning; so is a crop
      window (the full film is rendered) and ``sample_border`` (border pixels
      see only the samples inside the image).
    - Exactly one ``perspective`` sensor is required.
    - A top-level declaration that no shape, emitter or sensor uses (a
      ``roughconductor`` declared by id and never referenced, say) is ignored with
      a warning naming it, even where diffshade does not model its type.

    Args:
        source: path (str or ``os.PathLike``) of a Mitsuba XML file, or a
            Mitsuba scene dict (``{"type": "scene", ...}``).
        **params: values of the file's ``$name`` parameters, as
            ``mi.load_file(path, res=64)`` takes them (they replace its
            ``<default name="res" .../>``). A name the file does not declare,
            or a value its property cannot take, is Mitsuba's error, passed on;
            a scene dict has no parameters.
        sphere_level: icosphere subdivision level of ``sphere`` shapes.
        rectangle_resolution: quads per side of ``rectangle`` shapes (1 is
            Mitsuba's two triangles; more give Gouraud and flat shading vertices
            to evaluate at).
        area_samples: stratified samples (a perfect square) of each ``area`` light
            (``AreaLight.samples``: the accuracy-vs-time knob of docs/benchmarks.md).

    Returns:
        the ``Scene``.

    Raises:
        FileNotFoundError: the XML file does not exist.
        ValueError: Mitsuba cannot read the scene (malformed XML, a missing
            mesh file, a bad property: the message names the file and quotes
            Mitsuba), or the scene uses something diffshade does not model
            (the message names the plugin type and its id).
    """
    if isinstance(source, dict):
        if params:
            raise TypeError(f"load: parameters {sorted(params)} fill an XML file's $name defaults; a scene dict has none")
        # the integrator is ignored; leaving it out lets a dict made for an AD variant
        # (an integrator "prb", registered only there) load in scalar_rgb too
        source = {k: v for k, v in source.items() if not (isinstance(v, dict) and v.get("type") in INTEGRATOR_TYPES)}
        variant = _dict_variant(source)
        label = "Mitsuba scene dict"
    elif isinstance(source, (str, os.PathLike)):
        variant = LOAD_VARIANT
        path = os.fspath(source)
        label = f"Mitsuba scene file {path!r}"
        if not os.path.isfile(path):
            raise FileNotFoundError(f"{label} does not exist")
    else:
        raise TypeError(f"load: expected a Mitsuba XML path or a scene dict, got {type(source).__name__}")
    register(variant)  # the phong / attenuated_point plugins, for the variant the scene loads in
    folder = None if isinstance(source, dict) else os.path.dirname(os.path.abspath(os.fspath(source)))
    with _mitsuba_variant(variant) as mi, _resolving(mi, folder):
        graph = _Graph.parse(mi, source, variant, label, params)
        graph.check_supported()
        mi_scene = graph.instantiate()
        return _Converter(mi, graph, mi_scene, sphere_level, rectangle_resolution, area_samples).scene()


# --------------------------------------------------------------------------- Mitsuba plumbing


@contextlib.contextmanager
def _mitsuba_variant(variant):
    """Mitsuba with ``variant`` set for the block; the caller's variant is restored after."""
    previous = mi.variant()
    if previous != variant:
        mi.set_variant(variant)
    try:
        yield mi
    finally:
        if previous is not None and previous != variant:
            mi.set_variant(previous)


@contextlib.contextmanager
def _resolving(mi, folder):
    """Mitsuba's file resolver with ``folder`` first for the block (relative mesh paths of an XML file).

    ``mi.load_file`` does the same; Mitsuba's parser API leaves it to the caller.
    """
    if folder is None:
        yield
        return
    resolver = mi.file_resolver()
    saved = [resolver[i] for i in range(len(resolver))]
    resolver.prepend(folder)
    try:
        yield
    finally:
        resolver.clear()
        for path in saved:
            resolver.append(path)


#: Mitsuba 3.9 integrator plugin names: a scene dict's top-level entry of one of these types
#: is dropped before parsing (diffshade ignores the integrator).
INTEGRATOR_TYPES = frozenset(
    {
        "aov", "depth", "direct", "direct_projective", "moment", "path", "prb", "prb_basic",
        "prb_projective", "prbvolpath", "ptracer", "stokes", "volpath", "volpathmis",
    }
)  # fmt: skip


def _dict_variant(d) -> str:
    """The variant of the Mitsuba objects inside dict ``d`` (they only load in it), else ``LOAD_VARIANT``."""
    found = set()

    def walk(x):
        if isinstance(x, dict):
            for v in x.values():
                walk(v)
        elif hasattr(x, "variant_name") and hasattr(x, "class_name"):
            try:
                found.add(str(x.variant_name()))
            except Exception:  # noqa: BLE001  (an object without a variant: a transform, a colour)
                pass

    walk(d)
    if len(found) > 1:
        raise ValueError(f"the Mitsuba scene dict holds objects of several variants {sorted(found)}; use one")
    return found.pop() if found else LOAD_VARIANT


def _floats(value) -> np.ndarray:
    """A Mitsuba / Dr.Jit value (scalar, colour, vector; scalar or width-1 JIT array) as float64."""
    return np.asarray(value, dtype=np.float64).reshape(-1)


def _rgb(value) -> np.ndarray:
    """A colour value (1 or 3 numbers) as an RGB triple."""
    v = _floats(value)
    if v.size == 1:
        return np.repeat(v, 3)
    if v.size != 3:
        raise ValueError(f"expected an RGB colour, got {v.size} values")
    return v


def _nested_bsdfs(mi, obj) -> dict:
    """The BSDFs that Mitsuba object ``obj`` holds, by property name (``nested_bsdf``, ``brdf_0``, ...), from ``traverse``."""

    class Collect(mi.TraversalCallback):
        def __init__(self):
            super().__init__()
            self.found = {}

        def put(self, name, value, flags):
            if isinstance(value, mi.BSDF):
                self.found[name] = value

    collect = Collect()
    obj.traverse(collect)
    return collect.found


def _matrix(transform) -> np.ndarray:
    """A Mitsuba transform (or its matrix) as a float64 4x4."""
    m = getattr(transform, "matrix", transform)
    return np.asarray(m, dtype=np.float64).reshape(4, 4)


def _class_name(obj) -> str:
    """The C++ class name of a Mitsuba object, or the Python class of a Python plugin."""
    name = obj.class_name()
    if name in ("BSDF", "Emitter", "Shape", "Sensor", "Object"):  # a Python plugin reports its base class
        name = type(obj).__name__
    return name


class _Graph:
    """Mitsuba's parsed scene graph: plugin names, ids, parents and file locations of the nodes."""

    def __init__(self, mi, parser, config, state, label):
        self.mi, self.parser, self.config, self.state, self.label = mi, parser, config, state, label
        self.nodes = list(state.nodes)
        T = mi.Properties.Type
        self.parent = {}  # child node index -> (parent index, property name)
        self.user_objects = set()  # .ptr of Mitsuba objects handed over in the dict
        for k, node in enumerate(self.nodes):
            for child, name in self._children(k):
                self.parent.setdefault(child, (k, name))
            props = node.props
            self.user_objects.update(
                props[name].ptr for name in props.keys() if props.type(name) == T.Object and hasattr(props[name], "ptr")
            )
        self.user_id = [node.props.id() for node in self.nodes]
        self.plugin = [node.props.plugin_name() for node in self.nodes]

    @classmethod
    def parse(cls, mi, source, variant, label, params=None):
        config = parser.ParserConfig(variant)
        # Keep every shape its own object with its own id: Mitsuba's default
        # optimisations merge meshes that share a BSDF (ids lost) and equal objects.
        config.merge_meshes = False
        config.merge_equivalent = False
        if isinstance(source, dict) and source.get("type") != "scene":
            raise ValueError(f"load: a scene dict needs 'type': 'scene', got type {source.get('type')!r}")
        try:
            if isinstance(source, dict):
                state = parser.parse_dict(config, source)
            else:
                state = parser.parse_file(config, os.fspath(source), **(params or {}))
            parser.transform_all(config, state)
        except (RuntimeError, TypeError, ValueError) as e:  # Mitsuba's parser errors, bad dict values
            raise ValueError(f"cannot read {label}: Mitsuba says: {e}") from e
        return cls(mi, parser, config, state, label)

    def instantiate(self):
        """The Mitsuba scene, every shape, BSDF, emitter and sensor tagged with its node's index as id."""
        O = self.mi.ObjectType
        for k, node in enumerate(self.nodes):
            if node.type in (O.Shape, O.BSDF, O.Emitter, O.Sensor):
                node.props.set_id(f"{_TAG}{k}")
        try:
            return self.parser.instantiate(self.config, self.state)
        except (RuntimeError, TypeError, ValueError) as e:  # plugin errors: missing files, bad properties
            raise ValueError(self.plugin_error(str(e))) from e

    def plugin_error(self, message: str) -> str:
        """Mitsuba's message for a plugin that failed to instantiate, in diffshade's words.

        A Python plugin's error (diffshade's ``phong`` with a negative reflectance,
        say) reaches us as Mitsuba's parser message around the plugin's whole
        traceback, naming the node by the id diffshade tagged it with. What the
        user needs is the plugin's own last line and the node as they wrote it:
        its type, id, the shape it belongs to and its file location.
        """
        lines = [line for line in message.splitlines() if line.strip()]
        tag = re.search(rf"'{_TAG}(\d+)'", message)
        if "Traceback (most recent call last)" not in message or tag is None:
            return f"cannot load {self.label}: Mitsuba says: {message}"
        k = int(tag.group(1))
        detail = re.sub(r"^\w+(Error|Exception): ", "", lines[-1]).replace(f" {tag.group(0)}", "")
        return f"cannot load {self.label}: {self.describe(k)}: {detail}"

    def node_of(self, obj):
        """Index of the parsed node ``obj`` was made from, or None (a default or user-made object)."""
        oid = obj.id()
        if oid.startswith(_TAG):
            return int(oid[len(_TAG):])
        return None

    def kind_of(self, obj) -> str:
        """The plugin type of an instantiated object (``"mesh"``: a user-built ``mi.Mesh``)."""
        k = self.node_of(obj)
        if k is not None:
            return self.plugin[k]
        return _CLASS_KINDS.get(_class_name(obj), _class_name(obj))

    def where(self, k) -> str:
        """``id 'x'`` (or ``no id``), the enclosing plugins and the file location of node ``k``."""
        uid = self.user_id[k]
        parts = [f"id {uid!r}" if uid else "no id"]
        p = self.parent.get(k)
        while p is not None and self.nodes[p[0]].type != self.mi.ObjectType.Scene:
            parent = p[0]
            puid = self.user_id[parent]
            parts.append(f"in {self._what(parent)} {self.plugin[parent]!r}" + (f" {puid!r}" if puid else ""))
            p = self.parent.get(parent)
        try:
            loc = self.parser.file_location(self.state, self.nodes[k])
        except Exception:  # noqa: BLE001  (dict nodes have no file location)
            loc = ""
        if loc and "line" in loc:
            parts.append(f"at {loc}")
        return ", ".join(parts)

    def describe(self, k) -> str:
        """``shape type 'disk' (id 'lid')``: what node ``k`` is, for messages."""
        return f"{self._what(k)} type {self.plugin[k]!r} ({self.where(k)})"

    def _what(self, k) -> str:
        O = self.mi.ObjectType
        return {
            O.Shape: "shape",
            O.BSDF: "bsdf",
            O.Emitter: "emitter",
            O.Sensor: "sensor",
            O.Texture: "texture",
            O.Film: "film",
            O.ReconstructionFilter: "rfilter",
            O.Sampler: "sampler",
            O.Integrator: "integrator",
            O.Medium: "medium",
            O.Volume: "volume",
            O.PhaseFunction: "phase",
            O.Scene: "scene",
        }.get(self.nodes[k].type, "plugin")

    def used(self, top=None) -> set:
        """Indices of the nodes the scene uses: its shapes, emitters, sensors and whatever they reference, and the scene.

        The roots are the scene's children (``top``, default ``references(0)``)
        other than declarations (BSDFs, textures, media and the like, which only
        matter through a reference).
        """
        O = self.mi.ObjectType
        declarations = (O.BSDF, O.Texture, O.Medium, O.Volume, O.PhaseFunction)
        top = self.references(0) if top is None else top
        stack = [c for c in top if self.nodes[c].type not in declarations]
        seen = {0}
        while stack:
            k = stack.pop()
            if k not in seen:
                seen.add(k)
                stack.extend(self.references(k))
        return seen

    def references(self, k) -> list:
        """Indices of the nodes node ``k`` holds (its children and its ``ref``s), in order."""
        return [child for child, _ in self._children(k)]

    def _children(self, k) -> list:
        """``(index, property name)`` of each node that node ``k`` holds, in order."""
        T, props = self.mi.Properties.Type, self.nodes[k].props
        return [(props[name].index(), name) for name in props.keys() if props.type(name) == T.ResolvedReference]

    def check_supported(self):
        """Refuse, naming type and id, every node diffshade cannot represent (before instantiating).

        Top-level declarations nothing uses are not checked; one warning names them (module docstring).
        """
        O = self.mi.ObjectType
        sensors = []
        top = self.references(0)
        used = self.used(top)
        unused = [k for k in top if k not in used]
        if unused:
            warnings.warn(
                f"{self.label}: ignoring {len(unused)} declaration{'s' if len(unused) > 1 else ''} that no shape, "
                f"emitter or sensor uses: {'; '.join(self.describe(k) for k in unused)}",
                stacklevel=4,
            )
        for k, node in enumerate(self.nodes):
            if k not in used:
                continue
            t, plugin = node.type, self.plugin[k]
            parent = self.parent.get(k)
            if t == O.Scene:
                if k != 0:
                    raise ValueError(f"unsupported nested scene ({self.where(k)})")
            elif t == O.Shape:
                if plugin not in SHAPE_TYPES:
                    raise ValueError(f"unsupported {self.describe(k)}; diffshade understands shapes {SHAPE_TYPES}")
            elif t == O.BSDF:
                if plugin not in BSDF_TYPES:
                    raise ValueError(f"unsupported {self.describe(k)}; diffshade understands BSDFs {BSDF_TYPES}")
            elif t == O.Emitter:
                if plugin not in EMITTER_TYPES:
                    raise ValueError(f"unsupported {self.describe(k)}; diffshade understands emitters {EMITTER_TYPES}")
                if plugin == "area":
                    host = parent[0] if parent else None
                    if host is None or self.nodes[host].type != O.Shape:
                        raise ValueError(f"an area emitter must be attached to a shape: {self.describe(k)}")
                    if self.plugin[host] not in AREA_HOSTS:
                        raise ValueError(f"unsupported {self.describe(k)} on {self.describe(host)}: {_AREA_HOSTS_RULE}")
            elif t == O.Sensor:
                if plugin not in SENSOR_TYPES:
                    raise ValueError(f"unsupported {self.describe(k)}; diffshade understands sensors {SENSOR_TYPES}")
                sensors.append(k)
            elif t == O.Texture:
                if plugin not in _CONSTANT_TEXTURES:
                    raise ValueError(
                        f"unsupported textured {parent[1] if parent else 'value'}: {self.describe(k)}; "
                        "diffshade's Mitsuba loader takes constant colours only"
                    )
            elif t in (O.Film, O.ReconstructionFilter, O.Sampler, O.Integrator):
                pass  # film size and filter are read from the sensor object; the rest does not apply
            else:
                raise ValueError(f"unsupported {self.describe(k)}")
        if len(sensors) > 1:
            raise ValueError(
                f"{self.label} has {len(sensors)} sensors ({', '.join(self.describe(k) for k in sensors)}); "
                "diffshade's Scene has exactly one camera"
            )


# --------------------------------------------------------------------------- conversion


class _Converter:
    """Instantiated Mitsuba scene -> diffshade Scene, one object at a time."""

    def __init__(self, mi, graph, mi_scene, sphere_level, rectangle_resolution, area_samples):
        self.mi, self.graph, self.mi_scene = mi, graph, mi_scene
        self.sphere_level, self.rectangle_resolution = sphere_level, rectangle_resolution
        self.area_samples = area_samples
        self.area_lights = {}  # emitter .ptr -> AreaLight (made with its rectangle)
        self.twosided = {}  # descriptions of the twosided BSDFs read (an ordered set), for one warning

    def describe(self, obj, kind_word) -> str:
        k = self.graph.node_of(obj)
        if k is not None:
            return self.graph.describe(k)
        oid = obj.id()
        return f"{kind_word} type {self.graph.kind_of(obj)!r} ({f'id {oid!r}' if oid else 'no id'}, a Mitsuba object)"

    def user_id(self, obj) -> str:
        k = self.graph.node_of(obj)
        return self.graph.user_id[k] if k is not None else obj.id()

    def scene(self) -> Scene:
        integrator = self.mi_scene.integrator()
        if integrator is not None:
            _log.debug("ignoring the integrator %s: diffshade computes direct illumination", integrator.class_name())
        shapes = self.shapes()
        lights, ambient = self.lights()
        camera = self.camera()
        return Scene(camera, shapes, lights, ambient)

    # -- shapes ------------------------------------------------------------

    def shapes(self):
        out, taken = [], set()
        for obj in self.mi_scene.shapes():
            name = self.shape_name(obj, taken)
            taken.add(name)
            what = self.describe(obj, "shape")
            try:
                mesh, sphere = self.geometry(obj, name)
            except ValueError as e:  # e.g. a singular to_world, found by scene/mesh.py
                if what in str(e):
                    raise
                raise ValueError(f"{what}: {e}") from e
            material = self.material(obj.bsdf(), obj)
            out.append(Shape(mesh, material, name=name, sphere=sphere))
        if self.twosided:
            warnings.warn(
                f"{self.graph.label}: {len(self.twosided)} twosided BSDF{'s' if len(self.twosided) > 1 else ''} "
                "read as the front side only: diffshade's materials are one-sided, so pixels that see the back "
                "of a face are black (GBuffer.front), where Mitsuba shades them with the nested BSDF "
                "(the back one, if it has two): "
                + "; ".join(self.twosided),
                stacklevel=5,
            )
        if not out:
            raise ValueError(f"{self.graph.label} has no shapes; a diffshade Scene needs at least one")
        return out

    def shape_name(self, obj, taken) -> str:
        k = self.graph.node_of(obj)
        name = self.user_id(obj) or (f"_unnamed_{k}" if k is not None else "_unnamed")
        base, i = name, 1
        while name in taken:  # XML ids are unique; this only guards generated names
            name, i = f"{base}_{i}", i + 1
        return name

    def geometry(self, obj, name):
        """``(mesh, sphere)`` of shape ``obj``: its ``Mesh``, and ``(centre, radius)`` for a ``sphere`` (else None)."""
        kind = self.graph.kind_of(obj)
        what = self.describe(obj, "shape")
        flipped = bool(obj.has_flipped_normals())
        params = self.mi.traverse(obj)
        if kind == "sphere":
            if flipped:
                raise ValueError(f"{what} has flip_normals=true (seen from inside); diffshade's spheres face outward")
            m = _matrix(params["to_world"])
            scales = np.linalg.svd(m[:3, :3], compute_uv=False)
            if scales.max() - scales.min() > _F32_RTOL * scales.max():
                raise ValueError(
                    f"{what} has an anisotropic scale in its to_world (scale factors {scales.tolist()}); "
                    "an ellipsoid is not supported: use a mesh (obj/ply)"
                )
            centre, radius = m[:3, 3].copy(), float(scales.mean())
            mesh = icosphere(centre, radius, level=self.sphere_level)
            self.mesh_emitter(obj, mesh.vertices, mesh.faces, None, name, False)
            return mesh, (centre, radius)
        if kind == "rectangle":
            m = _matrix(params["to_world"])
            mesh = rectangle(m, resolution=self.rectangle_resolution)
            emitter = obj.emitter()
            if emitter is not None:
                radiance = self.value(emitter, "radiance", "emitter")
                self.area_lights[emitter.ptr] = AreaLight.from_to_world(
                    m, intensity=radiance, samples=self.area_samples, shape=name, flip_normals=flipped
                )
            return (_flip(mesh) if flipped else mesh), None
        if kind in ("cube", "obj", "ply", "mesh"):
            vertices = _floats(obj.vertex_positions_buffer()).reshape(-1, 3)
            faces = np.asarray(obj.faces_buffer(), dtype=np.int64).reshape(-1, 3)
            normals = None
            if obj.has_vertex_normals():
                normals = _floats(obj.vertex_normals_buffer()).reshape(-1, 3)
            else:
                # Mitsuba shades such a mesh (face_normals=true) with its face normals: give
                # every face its own corners, whose diffshade normals are then the face's.
                vertices, faces = vertices[faces].reshape(-1, 3), np.arange(3 * len(faces)).reshape(-1, 3)
            mesh = Mesh(vertices, faces, normals)
            self.mesh_emitter(obj, vertices, faces, normals, name, flipped)
            return (_flip(mesh) if flipped else mesh), None
        raise ValueError(f"unsupported {what}; diffshade understands shapes {SHAPE_TYPES}")

    def mesh_emitter(self, obj, vertices, faces, normals, name, flipped) -> None:
        """The area light of mesh shape ``obj``, if it has one: a parallelogram's ``AreaLight``, else a ``MeshAreaLight``."""
        emitter = obj.emitter()
        if emitter is None:
            return
        common = dict(intensity=self.value(emitter, "radiance", "emitter"), samples=self.area_samples, shape=name)
        try:  # a quad luminaire: the exact parallelogram (its diffuse term and sampling as a rectangle's)
            light = AreaLight.from_mesh(vertices, faces, normals, flip_normals=flipped, **common)
        except ValueError:
            light = MeshAreaLight.from_mesh(vertices, faces, normals, flip_normals=flipped, **common)
        self.area_lights[emitter.ptr] = light

    # -- materials ---------------------------------------------------------

    def material(self, bsdf, shape) -> Phong:
        """The material of Mitsuba BSDF ``bsdf`` on ``shape`` (the module docstring's table)."""
        if bsdf is None:  # Mitsuba always sets one; keep its documented default should that change
            return lambertian(0.5)
        kind = self.graph.kind_of(bsdf)
        what = self.describe(bsdf, "bsdf")
        if kind not in BSDF_TYPES:
            raise ValueError(f"unsupported {what}; diffshade understands BSDFs {BSDF_TYPES}")
        return getattr(self, f"bsdf_{kind}")(bsdf, shape, what)

    def phong(self, shape, what, **fields) -> Phong:
        """``Phong(**fields)``; its errors (a negative reflectance, say) name the BSDF and the shape."""
        try:
            return Phong(**fields)
        except ValueError as e:
            raise ValueError(f"{what} on shape {self.user_id(shape)!r}: {e}") from e

    def bsdf_diffuse(self, bsdf, shape, what) -> Phong:
        return lambertian(self.value(bsdf, "reflectance", "bsdf"))

    def bsdf_phong(self, bsdf, shape, what) -> Phong:
        p = self.mi.traverse(bsdf)
        return self.phong(
            shape,
            what,
            kd=_rgb(p["diffuse_reflectance"]),
            ks=_rgb(p["specular_reflectance"]),
            n=float(_floats(p["exponent"])[0]),
            ka=_rgb(p["ambient_reflectance"]),
            form=str(bsdf.form),
        )

    def bsdf_conductor(self, bsdf, shape, what) -> Phong:
        # Mitsuba's material "none" is eta = 0, k = 1: reflectance 1 at every angle (a perfect mirror)
        eta, k = self.value(bsdf, "eta", "bsdf"), self.value(bsdf, "k", "bsdf")
        if np.any(eta != 0.0) or np.any(k != 1.0):
            node = self.graph.node_of(bsdf)
            props = self.graph.nodes[node].props if node is not None else None
            preset = f"material {props['material']!r}, " if props is not None and "material" in props.keys() else ""
            raise ValueError(
                f"unsupported {what} ({preset}eta {eta.tolist()}, k {k.tolist()}): diffshade supports only "
                'material="none", a perfect mirror (its reflectance is specular_reflectance at every angle)'
            )
        kr = self.value(bsdf, "specular_reflectance", "bsdf")
        return self.phong(shape, what, kd=0.0, ka=0.0, ks=0.0, kr=kr, kt=0.0)

    def bsdf_dielectric(self, bsdf, shape, what) -> Phong:
        return self.phong(shape, what, kd=0.0, ka=0.0, ks=0.0, kr=0.0, kt=1.0, ior=self.eta(bsdf, what), fresnel=True)

    def bsdf_thindielectric(self, bsdf, shape, what) -> Phong:
        r = float(fresnel_dielectric(1.0, self.eta(bsdf, what)))  # normal incidence
        slab = 2.0 * r / (1.0 + r)  # R + (1 - R)^2 R / (1 - R^2): both faces, inter-reflections summed
        return self.phong(shape, what, kd=0.0, ka=0.0, ks=0.0, kr=slab, kt=1.0 - slab, ior=1.0, fresnel=False)

    def eta(self, bsdf, what) -> float:
        """``int_ior / ext_ior`` of a (thin) dielectric as Mitsuba resolved it; scaled reflection or transmission refused."""
        p = self.mi.traverse(bsdf)
        for name in ("specular_reflectance", "specular_transmittance"):
            key = f"{name}.value"
            if key in p.keys() and np.any(_rgb(p[key]) != 1.0):
                raise ValueError(
                    f"unsupported {what}: {name} {_rgb(p[key]).tolist()} != 1; diffshade's dielectrics reflect "
                    "and transmit what Fresnel's equations give, unscaled"
                )
        return float(_floats(p["eta"])[0])

    def bsdf_mask(self, bsdf, shape, what) -> Phong:
        alpha = self.value(bsdf, "opacity", "bsdf")
        if np.ptp(alpha) != 0.0:
            raise ValueError(f"unsupported {what}: opacity {alpha.tolist()} is not one number")
        a = float(alpha[0])
        nested = _nested_bsdfs(self.mi, bsdf)["nested_bsdf"]
        inner = self.material(nested, shape)
        if inner.fresnel or float(inner.ior) != 1.0:
            raise ValueError(
                f"unsupported {self.describe(nested, 'bsdf')} inside {what}: a partly opaque dielectric has no "
                "diffshade material (the mask's transparency does not bend rays, the dielectric's does)"
            )
        m = {f: np.asarray(getattr(inner, f), dtype=np.float64) for f in ("ka", "kd", "ks", "kr", "kt")}
        return self.phong(
            shape, what, kd=a * m["kd"], ka=a * m["ka"], ks=a * m["ks"], n=float(inner.n), form=inner.form,
            kr=a * m["kr"], kt=(1.0 - a) + a * m["kt"], ior=1.0, fresnel=False,
        )  # fmt: skip

    def bsdf_twosided(self, bsdf, shape, what) -> Phong:
        nested = _nested_bsdfs(self.mi, bsdf)
        front, back = nested["brdf_0"], nested.get("brdf_1")
        if back is not None and back.ptr != front.ptr:
            what += f" (its back side, {self.describe(back, 'bsdf')}, ignored)"
        self.twosided[what] = None
        return self.material(front, shape)

    def value(self, obj, name, kind_word) -> np.ndarray:
        """A constant colour property (``<name>.value`` in ``mi.traverse``) as RGB, else a clear error."""
        p = self.mi.traverse(obj)
        key = f"{name}.value"
        if key not in p.keys():
            raise ValueError(
                f"unsupported textured {name!r} of {self.describe(obj, kind_word)}: "
                "diffshade's Mitsuba loader takes constant colours only"
            )
        return _rgb(p[key])

    # -- lights ------------------------------------------------------------

    def lights(self):
        lights, ambient = [], None
        # document order (the parsed node's index); Mitsuba lists shape emitters first
        emitters = sorted(
            self.mi_scene.emitters(),
            key=lambda e: (self.graph.node_of(e) is None, self.graph.node_of(e) or 0),
        )
        for obj in emitters:
            kind = self.graph.kind_of(obj)
            what = self.describe(obj, "emitter")
            try:
                if kind == "area":
                    if obj.ptr not in self.area_lights:
                        shape = obj.get_shape()
                        on = self.describe(shape, "shape") if shape is not None else "no shape"
                        raise ValueError(f"unsupported area emitter on {on}: {_AREA_HOSTS_RULE}")
                    lights.append(self.area_lights[obj.ptr])
                elif kind == "constant":
                    if ambient is not None:  # Mitsuba refuses this already; kept for objects built by hand
                        raise ValueError("a second constant emitter: Mitsuba allows one environment emitter")
                    ambient = self.value(obj, "radiance", "emitter")
                else:
                    lights.append(self.light(obj, kind, what))
            except ValueError as e:  # e.g. a spot beam wider than its cutoff, found by scene/lights.py
                if what in str(e):
                    raise
                raise ValueError(f"{what}: {e}") from e
        return lights, (None if ambient is None else AmbientLight(ambient))

    def light(self, obj, kind, what):
        p = self.mi.traverse(obj)
        if kind == "point":
            return PointLight(_floats(p["position"]), self.value(obj, "intensity", "emitter") / math.pi)
        if kind == "attenuated_point":
            c, l, q = (float(_floats(p[k])[0]) for k in ("c", "l", "q"))
            return PointLight(_floats(p["position"]), _rgb(p["intensity"]) / math.pi, attenuation=Attenuation(c, l, q))
        if kind == "spot":
            m = _matrix(p["to_world"])
            # Mitsuba's spot multiplies its intensity by a texture over the beam (a constant here)
            scale = self.value(obj, "texture", "emitter")
            direction = m[:3, 2] / np.linalg.norm(m[:3, 2])
            return SpotLight(
                m[:3, 3],
                direction,
                self.value(obj, "intensity", "emitter") * scale / math.pi,
                profile="mitsuba",
                cutoff_angle=float(_floats(p["cutoff_angle"])[0]),
                beam_width=float(_floats(p["beam_width"])[0]),
            )
        if kind == "directional":
            m = _matrix(p["to_world"])
            return DirectionalLight(m[:3, 2], self.value(obj, "irradiance", "emitter") / math.pi)
        raise ValueError(f"unsupported {what}; diffshade understands emitters {EMITTER_TYPES}")

    # -- camera ------------------------------------------------------------

    def camera(self) -> Camera:
        graph = self.graph
        declared = []
        for obj in self.mi_scene.sensors():
            if graph.node_of(obj) is not None or obj.ptr in graph.user_objects:
                declared.append(obj)
        if not declared:
            raise ValueError(f"{graph.label} has no sensor; diffshade needs one 'perspective' sensor (the camera)")
        if len(declared) > 1:
            raise ValueError(f"{graph.label} has {len(declared)} sensors; diffshade's Scene has exactly one camera")
        sensor = declared[0]
        kind = graph.kind_of(sensor)
        what = self.describe(sensor, "sensor")
        if kind != "perspective":
            raise ValueError(f"unsupported {what}; diffshade understands sensors {SENSOR_TYPES}")
        p = self.mi.traverse(sensor)
        for key in ("principal_point_offset_x", "principal_point_offset_y"):
            if key in p.keys() and float(_floats(p[key])[0]) != 0.0:
                raise ValueError(f"{what}: {key} != 0 (an off-centre projection) is not supported")
        film = sensor.film()
        width, height = (int(x) for x in _floats(film.size()))
        crop_size = tuple(int(x) for x in _floats(film.crop_size()))
        crop_offset = tuple(int(x) for x in _floats(film.crop_offset()))
        if crop_size != (width, height) or crop_offset != (0, 0):
            warnings.warn(
                f"{what}: the film's crop window (size {crop_size}, offset {crop_offset}) is ignored; "
                f"the camera renders the full {width} x {height} film",
                stacklevel=4,
            )
        if bool(film.sample_border()):
            warnings.warn(
                f"{what}: the film samples beyond its border (sample_border=true); diffshade's border pixels "
                "average the samples inside the image only, so they differ slightly from Mitsuba's",
                stacklevel=4,
            )
        x_fov = float(_floats(p["x_fov"])[0])
        fov, fov_axis = x_fov, "x"
        k = graph.node_of(sensor)
        if k is not None:
            props = graph.nodes[k].props
            if "fov" in props.keys():
                fov = float(props["fov"])
                fov_axis = str(props["fov_axis"]) if "fov_axis" in props.keys() else "x"
                if fov_axis == "diagonal":  # Camera has no such axis; Mitsuba's resolved x_fov is equivalent
                    fov, fov_axis = x_fov, "x"
        kwargs = dict(
            width=width, height=height, near_clip=_f32(sensor.near_clip()), far_clip=_f32(sensor.far_clip()),
            rfilter=self.rfilter(film.rfilter(), what),
        )  # fmt: skip
        to_world = _orthonormal_frame(_matrix(p["to_world"]))
        try:
            camera = Camera.from_to_world(to_world, fov=fov, fov_axis=fov_axis, **kwargs)
            if not math.isclose(camera.tan_half_fov_x, math.tan(math.radians(x_fov) / 2), rel_tol=_F32_RTOL):
                # Not expected (Mitsuba resolves fov_axis as Camera does): trust Mitsuba's x_fov.
                camera = Camera.from_to_world(to_world, fov=x_fov, fov_axis="x", **kwargs)
        except ValueError as e:
            raise ValueError(f"{what}: {e}") from e
        return camera


    @staticmethod
    def rfilter(rfilter, what) -> ReconstructionFilter:
        """The film's reconstruction filter as a ``ReconstructionFilter`` (``load``'s docstring)."""
        kind = rfilter.class_name()
        radius = float(rfilter.radius())
        if kind == "BoxFilter":  # Mitsuba 3's box has a fixed radius of 0.5
            return ReconstructionFilter("box")
        if kind == "TentFilter":
            return ReconstructionFilter("tent", radius=_f32(radius))
        if kind != "GaussianFilter":
            warnings.warn(
                f"{what}: the film's reconstruction filter {kind} (radius {radius:g}) is not modelled; "
                "diffshade uses Mitsuba's default gaussian (stddev 0.5) instead, so edges differ slightly",
                stacklevel=5,
            )
            return ReconstructionFilter("gaussian")
        return ReconstructionFilter("gaussian", stddev=_f32(radius / 4.0))


def _f32(x) -> float:
    """A float32 Mitsuba stores, as the shortest decimal that rounds to it (0.01, not 0.009999999776)."""
    return float(str(np.float32(x)))


def _orthonormal_frame(m):
    """``m`` with its rotation columns made exactly orthonormal in float64 (Gram-Schmidt from ``dir``).

    Mitsuba stores the camera's ``to_world`` in float32; diffshade's Camera
    wants an orthonormal frame. The orientation (including a mirroring
    ``scale x=-1``, which flips the image) is kept.
    """
    m = np.array(m, dtype=np.float64)
    d = m[:3, 2] / np.linalg.norm(m[:3, 2])
    left = m[:3, 0] - (m[:3, 0] @ d) * d
    left /= np.linalg.norm(left)
    up = m[:3, 1] - (m[:3, 1] @ d) * d - (m[:3, 1] @ left) * left
    up /= np.linalg.norm(up)
    m[:3, 0], m[:3, 1], m[:3, 2] = left, up, d
    return m


def _flip(mesh: Mesh) -> Mesh:
    """``mesh`` facing the other way (Mitsuba's ``flip_normals``): faces reversed, normals negated."""
    return Mesh(mesh.vertices, mesh.faces[:, ::-1], -mesh.normals)
