"""diffshade scenes as Mitsuba 3 scene dicts (``to_mitsuba``) and Mitsuba reference renders (``reference``).

``to_mitsuba(scene)`` is the way back of ``load``: meshes become ``mi.Mesh``
objects of diffshade's own vertices, faces and normals (so Mitsuba renders the
same tessellation), except that a mirror or transparent shape recording an
analytic sphere (``Shape.sphere``, as ``load`` makes of Mitsuba's ``sphere``)
becomes that sphere, which is what the ray tracer intersects (an opaque one
keeps the tessellation the rasterizer draws); materials ``diffuse``, diffshade's ``phong``, ``conductor``,
``dielectric`` or a ``mask`` over one of the first three; lights the
Mitsuba emitters of DESIGN.md's units (``I_m = pi I_p``, ``E = pi I_p``,
``L = I_a``, ``L_e`` kept), the camera a ``perspective`` sensor with the
camera's reconstruction filter, and the integrator ``direct``.

``reference(scene, spp)`` renders it in diffshade's units. Light transport is
linear in the emitters and Mitsuba's ``direct`` integrator picks one emitter per
sample, so several emitters in one render are noisy even where the lighting is
deterministic: each light gets its own pass and the passes are summed. The
ambient term ``k_a I_a`` has no BSDF that expresses it, so it is a pass of its
own too: a ``constant`` emitter of radiance ``I_a`` over ``diffuse(k_a)``
everywhere, emitters hidden (diffshade's background is black). Each pass uses
the sampling that is exact or best for it (``_pass_integrator``).

Neighbours: _load.py (``load``, the inverse), _plugins.py (the ``phong`` BSDF and
``attenuated_point`` emitter), _compare.py (uses ``reference``), scene/lights.py,
scene/materials.py, scene/camera.py (what is converted).
"""

from __future__ import annotations

import math

import numpy as np

from .._validate import positive_int
from ..scene import AREA_LIGHTS, AreaLight, Attenuation, DirectionalLight, MeshAreaLight, Mesh, PointLight, SpotLight, Phong, Scene, concrete
from ._load import _mitsuba_variant
from ._plugins import register

__all__ = ["to_mitsuba", "reference", "reference_passes", "REFERENCE_VARIANT", "PASS_MODES"]

#: The Mitsuba variant of reference renders (vectorised, on the CPU).
REFERENCE_VARIANT = "llvm_ad_rgb"

#: ``reference(passes=...)``: ``"separate"`` renders one light per pass (low noise,
#: the default); ``"joint"`` renders all local lights in one pass, as a plain
#: Mitsuba render of ``to_mitsuba(scene)`` does (the ambient term stays a pass of
#: its own, since it needs other BSDFs).
PASS_MODES = ("separate", "joint")

# Relative tolerance of "this mesh is exactly that parallelogram" (an area light's
# shape): float64 geometry built from the same corners agrees to ~1e-15; 1e-9
# leaves room for transforms and stays far below any visible difference.
_COINCIDE_RTOL = 1e-9


# --------------------------------------------------------------------------- public


def to_mitsuba(scene: Scene, variant: str = REFERENCE_VARIANT) -> dict:
    """The scene as a Mitsuba scene dict, for ``mi.load_dict`` in ``variant``.

    - Shapes: ``mi.Mesh`` objects (built in ``variant``, so load the dict in the
      same variant) of the shape's vertices, faces and vertex normals, keyed by
      the shape's name (``shape_<k>`` if it has none). A shape with
      ``Shape.sphere`` set whose material reflects or transmits (``kr``,
      ``kt``) is Mitsuba's analytic ``sphere`` (``center``, ``radius``)
      instead, so Mitsuba renders the exact sphere the ray tracer intersects
      (``load`` tessellates it again at its ``sphere_level``); an opaque one
      keeps the tessellation the rasterizer draws;
      one that carries a ``MeshAreaLight`` keeps its mesh, the light's triangles.
    - Materials, by what their values do (a field that changes nothing, such
      as ``ior`` of an opaque material, is not written):

      - opaque (kt = 0), no mirror (kr = 0): ``diffuse`` (reflectance k_d) when
        k_s = 0 and k_a = k_d, else diffshade's ``phong`` with every property
        (its ``ambient_reflectance`` is only read back by ``load``: Mitsuba
        has no ambient term);
      - a mirror and nothing else (kr != 0, ka = kd = ks = kt = 0, fresnel
        False): ``conductor`` of material ``none``, ``specular_reflectance`` kr;
      - fresnel=True, kt = 1, ka = kd = ks = kr = 0: ``dielectric`` with
        ``int_ior`` = ior, ``ext_ior`` = 1;
      - fresnel=False, ior = 1, kt one number in (0, 1]: ``mask`` of opacity
        alpha = 1 - kt over the opaque BSDF (the first two rules) of ka, kd,
        ks, kr divided by alpha (a black ``diffuse`` for alpha = 0), ``load``'s
        mask rule inverted. A ``thindielectric`` that ``load`` read (kr = R',
        kt = 1 - R') is written so, a mask of opacity R' over a mirror: what
        diffshade renders, not Mitsuba's per-angle thin slab.

      Anything else (a mirror with a diffuse part, a Fresnel surface with
      kt != 1, constant transmission that bends rays, an RGB kt) is a
      ``ValueError`` naming the shape and what cannot be written.
    - Lights, keyed ``light_<k>`` (k the index in ``scene.lights``): ``point``
      (I_m = pi I_p) or ``attenuated_point`` when the attenuation is not the
      inverse square; ``spot`` (profile ``"mitsuba"`` only); ``directional``
      (E = pi I_p); an ``AreaLight`` is an ``area`` emitter (radiance L_e) on a
      ``rectangle`` spanning its corners: the shape it names becomes that
      rectangle, with its material (it must be exactly that parallelogram),
      and a light without a shape gets a black rectangle of its own. The
      ambient light is a ``constant`` emitter (radiance I_a), keyed ``ambient``.
    - The camera: a ``perspective`` sensor (fov, fov_axis, clips, ``to_world``
      from its frame), film ``hdrfilm`` of its size with the camera's
      ``rfilter`` (``box`` unless the camera has another).
    - The integrator: ``direct``, with ``hide_emitters`` when there is an
      ambient light (diffshade's background is black; note that this also
      hides visible area-light surfaces, which ``reference`` handles per pass).

    ``load`` of this dict gives the scene back (to float32 precision), with its
    lights in the dict's order, in which an area light sits at its shape's place.

    Raises ValueError for what Mitsuba cannot express: a ``DepthCue``, a spot
    light with the ``"warn"`` profile or a non-inverse-square attenuation, an
    area light whose named shape is not its parallelogram, a material the
    rules above do not cover, a traced (JAX tracer) value.
    """
    _check_scene(scene)
    register(variant)
    with _mitsuba_variant(variant) as mi:
        return _scene_dict(mi, scene, lights=range(len(scene.lights)), ambient=True)


def reference_passes(scene: Scene, spp: int = 64, *, variant: str = REFERENCE_VARIANT, seed: int = 0, passes: str = "separate"):
    """Mitsuba's render of each light of ``scene`` separately: ``{key: (H, W, 3) float64}``.

    Keys: ``light_<k>`` for ``scene.lights[k]`` (``"lights"`` for all of them
    with ``passes="joint"``) and ``"ambient"`` for the ambient term. Their sum
    is ``reference(scene, ...)``. Arguments as for ``reference``.
    """
    _check_scene(scene)
    spp = positive_int(spp, "spp", where="reference")
    seed = positive_int(seed, "seed", where="reference", minimum=0)
    if passes not in PASS_MODES:
        raise ValueError(f"reference: passes must be one of {PASS_MODES}, got {passes!r}")
    register(variant)
    plan = []  # (key, dict-building keyword arguments)
    if passes == "separate":
        plan += [(f"light_{k}", dict(lights=[k])) for k in range(len(scene.lights))]
    elif scene.lights:
        plan.append(("lights", dict(lights=list(range(len(scene.lights))))))
    if scene.ambient is not None:
        plan.append(("ambient", dict(lights=[], ambient=True, ambient_pass=True)))
    out = {}
    with _mitsuba_variant(variant) as mi:
        for i, (key, kwargs) in enumerate(plan):
            d = _scene_dict(mi, scene, spp=spp, integrator=_pass_integrator(scene, **kwargs), **kwargs)
            image = mi.render(mi.load_dict(d), spp=spp, seed=_pass_seed(seed, i, len(plan)))
            out[key] = np.asarray(image, dtype=np.float64)[..., :3]
    return out


def reference(scene: Scene, spp: int = 64, *, variant: str = REFERENCE_VARIANT, seed: int = 0, passes: str = "separate"):
    """Mitsuba's render of ``scene`` in the units of ``diffshade.render``: ``(H, W, 3)`` float64.

    The sum of ``reference_passes``: one ``direct``-integrator render per light
    and one for the ambient term (see the module docstring), each with the
    camera's reconstruction filter and ``spp`` samples per pixel: with the
    default box, a pixel is the mean radiance over its area (diffshade's
    film is the midpoint rule of the same integrals: compare interior pixels).

    Where the two models differ by design, this is Mitsuba's answer: shadows
    (diffshade has them only where the scene calls for them), ambient occlusion
    in the ambient pass (diffshade's ambient term is unoccluded), and a visible
    light-less ``AreaLight`` rectangle (``shape=""``; invisible in diffshade)
    that hides what is behind it in its own pass.

    Args:
        scene: a diffshade ``Scene`` (``to_mitsuba`` must be able to express it).
        spp: samples per pixel of each pass.
        variant: the Mitsuba variant (``llvm_ad_rgb``: vectorised on the CPU).
        seed: different seeds give independent renders (``diffshade compare``
            estimates the noise from two of them).
        passes: ``"separate"`` (one light per pass, the default) or ``"joint"``
            (all local lights in one render, noisier; for comparison).
    """
    images = reference_passes(scene, spp, variant=variant, seed=seed, passes=passes)
    total = np.zeros((scene.camera.height, scene.camera.width, 3))
    for image in images.values():
        total = total + image
    return total


# --------------------------------------------------------------------------- passes


def _pass_integrator(scene, lights, ambient=False, ambient_pass=False):
    """The ``direct`` integrator of one pass, with the sampling that suits its emitters.

    - Delta lights (point, spot, directional) only: ``emitter_samples=1,
      bsdf_samples=0``. BSDF samples can never hit a delta emitter, so they
      would add time and no light; the emitter sample is exact, and the only
      noise left is where in the pixel the camera ray lands.
    - An area light: ``emitter_samples=1, bsdf_samples=1`` with Mitsuba's
      multiple importance sampling: light sampling suits diffuse and broad
      lobes, BSDF sampling the sharp Phong lobes (n in the hundreds).
      ``hide_emitters`` for a light without a visible shape (``shape=""``).
    - The ambient pass: ``emitter_samples=0, bsdf_samples=1`` and hidden
      emitters. Cosine-weighted sampling of ``diffuse(k_a)`` under a constant
      emitter returns exactly ``k_a I_a`` for every sample that escapes, so an
      unoccluded point has no noise at all.
    """
    if ambient_pass:
        return {"type": "direct", "emitter_samples": 0, "bsdf_samples": 1, "hide_emitters": True}
    chosen = [scene.lights[k] for k in lights]
    areas = [light for light in chosen if isinstance(light, AREA_LIGHTS)]
    return {
        "type": "direct",
        "emitter_samples": 1,
        "bsdf_samples": 1 if areas else 0,
        "hide_emitters": any(light.shape == "" for light in areas),
    }


def _pass_seed(seed, i, n):
    """Mitsuba seed of pass ``i`` of ``n`` for user seed ``seed``: distinct for every (seed, pass)."""
    s = seed * n + i
    if s >= 2**32:
        raise ValueError(f"reference: seed {seed} is too large for {n} passes (Mitsuba seeds are 32-bit)")
    return s



# --------------------------------------------------------------------------- the dict


def _check_scene(scene):
    if not isinstance(scene, Scene):
        raise TypeError(f"expected a diffshade Scene, got {type(scene).__name__}")
    if scene.depth_cue is not None:
        raise ValueError("the scene has a DepthCue, which has no Mitsuba equivalent; remove it (Scene(depth_cue=None))")


def _values(x, what):
    """Concrete float64 values of ``x`` (a JAX or numpy array), or a clear error for a traced one."""
    c = concrete(x)
    if c is None:
        raise ValueError(f"to_mitsuba: {what} is a traced JAX value; Mitsuba needs concrete numbers")
    return c


def _rgb(x, what, scale=1.0):
    v = np.broadcast_to(_values(x, what), (3,)) * scale
    return {"type": "rgb", "value": [float(a) for a in v]}


def _fresh(key, taken):
    """``key``, or ``key_1``, ``key_2``, ... if it is taken (the shapes' names come first)."""
    name, i = key, 1
    while name in taken:
        name, i = f"{key}_{i}", i + 1
    taken.add(name)
    return name


def _scene_dict(mi, scene, *, lights, ambient=False, ambient_pass=False, spp=64, integrator=None):
    """The Mitsuba dict of ``scene`` with only ``lights`` (indices) and, if ``ambient``, its ambient light.

    ``ambient_pass``: every material replaced by ``diffuse(k_a)`` (the ambient
    term's reference). ``integrator``: its dict (default: ``direct``, one
    emitter and one BSDF sample, emitters hidden under an ambient light). Runs
    with the variant set (the meshes are built in it).
    """
    lights = list(lights)
    taken = set()
    shape_keys = [_fresh(s.name or f"shape_{k}", taken) for k, s in enumerate(scene.shapes)]
    d = {"type": "scene"}
    if integrator is None:
        integrator = {
            "type": "direct",
            "emitter_samples": 1,
            "bsdf_samples": 1,
            "hide_emitters": bool(ambient and scene.ambient is not None),
        }
    d[_fresh("integrator", taken)] = integrator
    d[_fresh("sensor", taken)] = _sensor(mi, scene.camera, spp)

    # area lights that are a scene shape's emission: that shape is exported as their rectangle
    emitting = {}  # shape index -> light index
    names = {s.name: k for k, s in enumerate(scene.shapes) if s.name}
    for k, light in enumerate(scene.lights):
        if isinstance(light, AREA_LIGHTS) and light.shape:
            if light.shape not in names:
                raise ValueError(
                    f"scene.lights[{k}] is an {type(light).__name__} of shape {light.shape!r}, but the scene has no shape of "
                    f"that name (shapes: {sorted(names)})"
                )
            emitting[names[light.shape]] = k

    for k, shape in enumerate(scene.shapes):
        bsdf = _bsdf(shape, k, ambient_pass)
        if k in emitting and isinstance(scene.lights[emitting[k]], MeshAreaLight):  # the shape's own mesh emits
            j = emitting[k]
            _check_mesh_coincides(shape, scene.lights[j], k, j)
            emitter = _area_emitter(scene.lights[j], j) if j in lights else None
            d[shape_keys[k]] = _mesh(mi, shape.mesh, shape_keys[k], bsdf, emitter)
        elif k in emitting:
            j = emitting[k]
            light = scene.lights[j]
            _check_coincide(shape, light, k, j)
            entry = {"type": "rectangle", "to_world": _rectangle_to_world(mi, light), "bsdf": bsdf}
            if j in lights:
                entry["emitter"] = _area_emitter(light, j)
            d[shape_keys[k]] = entry
        elif shape.sphere is not None and (shape.material.has_reflection or shape.material.has_transmission):
            d[shape_keys[k]] = _sphere(shape, k, bsdf)  # what the ray tracer intersects
        else:
            d[shape_keys[k]] = _mesh(mi, shape.mesh, shape_keys[k], bsdf)

    for k in lights:
        light = scene.lights[k]
        key = _fresh(f"light_{k}", taken)
        if isinstance(light, MeshAreaLight):
            if light.shape:
                continue  # attached to its shape above
            tri = _values(light.triangles, "MeshAreaLight.triangles").reshape(-1, 3)
            mesh = Mesh(tri, np.arange(tri.shape[0]).reshape(-1, 3))
            d[key] = _mesh(mi, mesh, key, {"type": "diffuse", "reflectance": _rgb(0.0, "black")}, _area_emitter(light, k))
        elif isinstance(light, AreaLight):
            if light.shape:
                continue  # attached to its shape above
            d[key] = {
                "type": "rectangle",
                "to_world": _rectangle_to_world(mi, light),
                "bsdf": {"type": "diffuse", "reflectance": _rgb(0.0, "black")},
                "emitter": _area_emitter(light, k),
            }
        else:
            d[key] = _emitter(mi, light, k)
    if ambient and scene.ambient is not None:
        d[_fresh("ambient", taken)] = {"type": "constant", "radiance": _rgb(scene.ambient.intensity, "ambient intensity")}
    return d


def _sensor(mi, camera, spp):
    """A ``perspective`` sensor of the camera: ``to_world`` columns (left, up, dir, origin), the camera's filter."""
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = camera.left, camera.up, camera.direction, camera.origin
    return {
        "type": "perspective",
        "fov": float(camera.fov),
        "fov_axis": camera.fov_axis,
        "near_clip": float(camera.near_clip),
        "far_clip": float(camera.far_clip),
        "to_world": mi.ScalarTransform4f(m.tolist()),
        "film": {
            "type": "hdrfilm",
            "width": int(camera.width),
            "height": int(camera.height),
            "pixel_format": "rgb",
            "rfilter": _rfilter(camera.rfilter),
        },
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def _rfilter(rfilter):
    """Mitsuba's ``rfilter`` dict of a ``ReconstructionFilter``."""
    if rfilter.kind == "box":
        if not rfilter.is_pixel_box:
            raise ValueError(f"to_mitsuba: Mitsuba's box filter has radius 0.5 only, the camera's is {rfilter!r}")
        return {"type": "box"}
    if rfilter.kind == "tent":
        return {"type": "tent", "radius": float(rfilter.radius)}
    return {"type": "gaussian", "stddev": float(rfilter.stddev)}


def _bsdf(shape, k, ambient_pass):
    """The Mitsuba BSDF dict of a shape's material (``diffuse(k_a)`` in the ambient pass); ``to_mitsuba`` lists the rules."""
    material = shape.material
    if not isinstance(material, Phong):
        raise ValueError(f"scene.shapes[{k}].material is a {type(material).__name__}; to_mitsuba knows Phong materials")
    where = f"scene.shapes[{k}].material"
    f = {name: _values(getattr(material, name), f"{where}.{name}") for name in ("ka", "kd", "ks", "kr", "kt")}
    if ambient_pass:
        return {"type": "diffuse", "reflectance": _rgb(f["ka"], f"{where}.ka")}
    what = f"{where} (shape {shape.name!r})"
    kt, ior = f["kt"], float(_values(material.ior, f"{where}.ior"))
    if np.all(kt == 0.0):  # opaque: ior changes nothing, and fresnel only what a mirror ray carries
        if material.fresnel and np.any(f["kr"] != 0.0):
            raise ValueError(
                f"to_mitsuba: {what} is opaque with fresnel=True and kr != 0, a Fresnel-weighted mirror; "
                "no Mitsuba BSDF is that (fresnel=False makes it a conductor of reflectance kr)"
            )
        return _opaque(f, material, what, where)
    if material.fresnel:
        others = [name for name in ("ka", "kd", "ks", "kr") if np.any(f[name] != 0.0)]
        if not np.all(kt == 1.0) or others:
            raise ValueError(
                f"to_mitsuba: {what} has fresnel=True with kt {kt.tolist()}"
                + (f" and non-zero {', '.join(others)}" if others else "")
                + "; Mitsuba's dielectric is fresnel=True with kt = 1 and ka = kd = ks = kr = 0 only"
            )
        return {"type": "dielectric", "int_ior": ior, "ext_ior": 1.0}
    # transparent with constant weights: Mitsuba's mask over an opaque BSDF of the values scaled back by 1/alpha
    if ior != 1.0:
        raise ValueError(f"to_mitsuba: {what} bends rays (ior {ior}) with constant kt, not Fresnel's; no Mitsuba BSDF does that")
    if np.ptp(kt) != 0.0 or kt[0] > 1.0:
        raise ValueError(f"to_mitsuba: {what} has kt {kt.tolist()}; Mitsuba's mask takes one opacity 1 - kt in [0, 1]")
    alpha = 1.0 - float(kt[0])
    if alpha == 0.0:  # nothing but the see-through part: any nested BSDF of reflectance 0 will do
        if any(np.any(f[name] != 0.0) for name in ("ka", "kd", "ks", "kr")):
            raise ValueError(f"to_mitsuba: {what} has kt = 1 and reflects as well: it returns more light than it receives")
        nested = {"type": "diffuse", "reflectance": _rgb(0.0, "black")}
    else:
        nested = _opaque({name: v / alpha for name, v in f.items()}, material, what, where)
    return {"type": "mask", "opacity": alpha, "material": nested}


def _opaque(f, material, what, where):
    """The BSDF of opaque values ``f`` (ka, kd, ks, kr): ``conductor`` (a mirror), ``diffuse`` or diffshade's ``phong``."""
    ka, kd, ks, kr = f["ka"], f["kd"], f["ks"], f["kr"]
    if np.any(kr != 0.0):
        if np.any(ka != 0.0) or np.any(kd != 0.0) or np.any(ks != 0.0):
            raise ValueError(
                f"to_mitsuba: {what} is a mirror (kr) with a diffuse, specular or ambient part as well; "
                "no single Mitsuba BSDF is both (the conductor mirrors only)"
            )
        return {"type": "conductor", "material": "none", "specular_reflectance": _rgb(kr, f"{where}.kr")}
    if np.all(ks == 0.0) and np.array_equal(ka, kd):
        return {"type": "diffuse", "reflectance": _rgb(kd, f"{where}.kd")}
    return {
        "type": "phong",
        "diffuse_reflectance": _rgb(kd, f"{where}.kd"),
        "specular_reflectance": _rgb(ks, f"{where}.ks"),
        "ambient_reflectance": _rgb(ka, f"{where}.ka"),
        "exponent": float(_values(material.n, f"{where}.n")),
        "form": material.form,
    }


def _sphere(shape, k, bsdf):
    """Mitsuba's analytic ``sphere`` of a shape whose mesh tessellates one (``Shape.sphere``)."""
    centre, radius = shape.sphere
    return {
        "type": "sphere",
        "center": [float(x) for x in _values(centre, f"scene.shapes[{k}].sphere centre")],
        "radius": float(_values(radius, f"scene.shapes[{k}].sphere radius")),
        "bsdf": bsdf,
    }


def _mesh(mi, mesh, name, bsdf, emitter=None):
    """An ``mi.Mesh`` (current variant) of diffshade's vertices, faces and vertex normals, with ``bsdf`` (and ``emitter``)."""
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf)
    if emitter is not None:
        props["emitter"] = mi.load_dict(emitter)
    m = mi.Mesh(name, mesh.num_vertices, mesh.num_faces, props, has_vertex_normals=True)
    params = mi.traverse(m)
    # the buffers' own array types: mi.Float in JIT variants, dr.scalar.ArrayXf in scalar ones
    for key, values, dtype in (
        ("vertex_positions", mesh.vertices, np.float32),
        ("faces", mesh.faces, np.uint32),
        ("vertex_normals", mesh.normals, np.float32),
    ):
        params[key] = type(params[key])(np.ravel(values).astype(dtype))
    params.update()
    return m


def _rectangle_to_world(mi, light):
    """``to_world`` of Mitsuba's ``rectangle`` whose corners are the light's and whose normal is its ``n_e``.

    Columns ``(v1 - v0) / 2``, ``(v3 - v0) / 2``, ``n_e`` and the centre: the
    square ``[-1, 1]^2`` maps onto the parallelogram with ``(-1, -1) -> v0``,
    and the determinant ``(e1 x e2) . n_e / 4`` is positive, so Mitsuba's normal
    (the inverse transpose of +z) is ``n_e`` (AreaLight.from_to_world inverts this).
    """
    v = _values(light.vertices, "AreaLight.vertices")
    e1, e2 = v[1] - v[0], v[3] - v[0]
    n = np.cross(e1, e2)
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2], m[:3, 3] = e1 / 2, e2 / 2, n / np.linalg.norm(n), v[0] + (e1 + e2) / 2
    return mi.ScalarTransform4f(m.tolist())


def _area_emitter(light, k):
    return {"type": "area", "radiance": _rgb(light.intensity, f"scene.lights[{k}].intensity")}


def _check_coincide(shape, light, k, j):
    """The shape an AreaLight names must be exactly its parallelogram (Mitsuba emits from the whole shape)."""
    v = _values(light.vertices, "AreaLight.vertices")
    e1, e2 = v[1] - v[0], v[3] - v[0]
    n = np.cross(e1, e2)
    area = np.linalg.norm(n)
    n = n / area
    size = max(np.linalg.norm(e1), np.linalg.norm(e2))
    p = shape.mesh.vertices - v[0]
    # coordinates in (e1, e2, n): inside the parallelogram means 0 <= s, t <= 1 and w = 0
    s, t, w = np.linalg.solve(np.stack([e1, e2, n], axis=1), p.T)
    tri = shape.mesh.vertices[shape.mesh.faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    mesh_area = 0.5 * np.linalg.norm(cross, axis=1).sum()
    facing = cross @ n
    tol = _COINCIDE_RTOL
    ok = (
        np.all(np.abs(w) <= tol * size)
        and np.all((s >= -tol) & (s <= 1 + tol) & (t >= -tol) & (t <= 1 + tol))
        and abs(mesh_area - area) <= tol * area
        and np.all(facing >= 0.0)
    )
    if not ok:
        raise ValueError(
            f"scene.lights[{j}] is an AreaLight of shape {shape.name!r}, but that shape (scene.shapes[{k}]) is "
            "not exactly the light's parallelogram facing its normal; Mitsuba would emit from the whole shape. "
            "Make the shape ds.geometry.rectangle of the light's corners, or give the light shape=''"
        )


def _check_mesh_coincides(shape, light, k, j):
    """The shape a MeshAreaLight names must be its triangles (Mitsuba emits from the whole shape, on its normals' side)."""
    tri = _values(light.triangles, "MeshAreaLight.triangles")
    mesh_tri = shape.mesh.vertices[shape.mesh.faces]
    area = lambda t: 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()  # noqa: E731
    if tri.shape != mesh_tri.shape or abs(area(tri) - area(mesh_tri)) > _COINCIDE_RTOL * area(tri):
        raise ValueError(
            f"scene.lights[{j}] is a MeshAreaLight of shape {shape.name!r}, but that shape (scene.shapes[{k}]) has "
            f"{mesh_tri.shape[0]} triangles of another area than the light's {tri.shape[0]}; Mitsuba would emit from "
            "the whole shape. Make the light MeshAreaLight.from_mesh of the shape's mesh, or give it shape=''"
        )


def _emitter(mi, light, k):
    """The Mitsuba emitter dict of a delta light (I_m = pi I_p, E = pi I_p)."""
    where = f"scene.lights[{k}]"
    if isinstance(light, PointLight):
        position = [float(x) for x in _values(light.position, f"{where}.position")]
        intensity = _rgb(light.intensity, f"{where}.intensity", math.pi)
        c, l, q = _attenuation(light.attenuation, where)
        if (c, l, q) == (0.0, 0.0, 1.0):
            return {"type": "point", "position": position, "intensity": intensity}
        return {"type": "attenuated_point", "position": position, "intensity": intensity, "c": c, "l": l, "q": q}
    if isinstance(light, SpotLight):
        if light.profile != "mitsuba":
            raise ValueError(
                f"{where} is a SpotLight with profile {light.profile!r}; Mitsuba's spot has only the 'mitsuba' "
                "profile (linear in angle between beam_width and cutoff_angle)"
            )
        if _attenuation(light.attenuation, where) != (0.0, 0.0, 1.0):
            raise ValueError(f"{where} is a SpotLight with non-inverse-square attenuation, which Mitsuba's spot lacks")
        position = _values(light.position, f"{where}.position")
        direction = _values(light.direction, f"{where}.direction")
        direction = direction / np.linalg.norm(direction)
        # the spot is symmetric about its axis: any up vector not along it will do
        up = (0.0, 1.0, 0.0) if abs(direction[1]) < 0.9 else (1.0, 0.0, 0.0)
        to_world = mi.ScalarTransform4f().look_at(
            origin=position.tolist(), target=(position + direction).tolist(), up=list(up)
        )
        return {
            "type": "spot",
            "to_world": to_world,
            "intensity": _rgb(light.intensity, f"{where}.intensity", math.pi),
            "cutoff_angle": float(_values(light.cutoff_angle, f"{where}.cutoff_angle")),
            "beam_width": float(_values(light.beam_width, f"{where}.beam_width")),
        }
    if isinstance(light, DirectionalLight):
        return {
            "type": "directional",
            "direction": [float(x) for x in _values(light.direction, f"{where}.direction")],
            "irradiance": _rgb(light.intensity, f"{where}.intensity", math.pi),
        }
    raise ValueError(f"{where} is a {type(light).__name__}, which to_mitsuba cannot express")


def _attenuation(att: Attenuation, where):
    return tuple(float(_values(getattr(att, f), f"{where}.attenuation.{f}")) for f in ("c", "l", "q"))
