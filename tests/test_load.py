"""Tests for diffshade.load (diffshade/mitsuba/_load.py): Mitsuba scenes in, diffshade Scenes out.

References are independent of the loader: values written into the scene and
converted by hand with DESIGN.md's units (``I_p = I_m / pi``, ...), numpy
transforms of the vertices in the test data files, and Mitsuba's own objects
(camera rays from ``sensor.sample_ray``, the emitting side of an area light
from ``emitter.sample_direction``, a rectangle's mesh buffers).

Tolerances: Mitsuba (``scalar_rgb``) stores float32, so a value read back is
within a relative 6e-8 of what was written, and a transformed coordinate of
size <= 10 within ~1e-6; ``RTOL = 1e-6`` and ``ATOL = 1e-5`` leave a factor of
a few over float32 rounding. Values that are exact in float32 (0.5, 3, ...) are
compared exactly.
"""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import mitsuba as mi
import numpy as np
import pytest

import diffshade as ds
from diffshade.scene.mesh import look_at_matrix, rotate, scale, translate

from helpers import tree_allclose, write_cbox_xml

DATA = Path(__file__).parent / "data"
RTOL = 1e-6
ATOL = 1e-5
PI = math.pi


@pytest.fixture(autouse=True)
def _scalar_variant(mitsuba_scalar):
    """Mitsuba transforms in the dicts below need a variant; load() sets (and restores) its own."""
    import diffshade.mitsuba  # noqa: F401  (registers the phong / attenuated_point plugins)


# --------------------------------------------------------------------------- dict helpers


def _T(matrix):
    return mi.ScalarTransform4f(np.asarray(matrix, dtype=np.float64).tolist())


def _rgb(v):
    return {"type": "rgb", "value": [float(x) for x in np.broadcast_to(np.asarray(v, float), (3,))]}


def _sensor(width=16, height=12, **extra):
    return {
        "type": "perspective",
        "fov": 40.0,
        "to_world": _T(look_at_matrix((0.0, 0.0, 5.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))),
        "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}},
        **extra,
    }


def _scene(**entries):
    """A scene dict with a camera and, unless given, one small cube (a Scene needs a shape)."""
    d = {"type": "scene", "camera": _sensor()}
    shape_types = ("sphere", "rectangle", "cube", "obj", "ply", "disk", "cylinder")
    if not any(isinstance(v, dict) and v.get("type") in shape_types for v in entries.values()):
        d["block"] = {"type": "cube", "to_world": _T(scale(0.1))}
    d.update(entries)
    return d


def _load(d):
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # these scenes have a box filter and no crop: nothing to warn about
        return ds.load(d)


def _shape(scene, name):
    (s,) = [s for s in scene.shapes if s.name == name]
    return s


def _obj(path):
    """Vertices and 0-based triangle indices of a simple OBJ file (``v`` and ``f a b c`` lines)."""
    v, f = [], []
    for line in Path(path).read_text().splitlines():
        p = line.split()
        if p and p[0] == "v":
            v.append([float(x) for x in p[1:4]])
        elif p and p[0] == "f":
            f.append([int(x.split("/")[0]) - 1 for x in p[1:4]])
    return np.array(v), np.array(f)


def _ply(path):
    """Vertices, normals and faces of the ASCII PLY test file."""
    lines = Path(path).read_text().splitlines()
    start = lines.index("end_header") + 1
    nv = int(next(ln.split()[2] for ln in lines if ln.startswith("element vertex")))
    rows = np.array([[float(x) for x in ln.split()] for ln in lines[start : start + nv]])
    faces = np.array([[int(x) for x in ln.split()[1:]] for ln in lines[start + nv :] if ln.strip()])
    return rows[:, :3], rows[:, 3:6], faces


def _apply(m, points):
    return points @ m[:3, :3].T + m[:3, 3]


def _same_points(a, b, atol=ATOL):
    """Whether point sets ``a`` (n, 3) and ``b`` (m, 3) are the same set, to ``atol``."""
    dist = np.linalg.norm(np.asarray(a, float)[:, None] - np.asarray(b, float)[None], axis=-1)
    return bool(np.all(dist.min(axis=1) <= atol) and np.all(dist.min(axis=0) <= atol))


# --------------------------------------------------------------------------- emitters


def test_point_light_intensity_is_divided_by_pi():
    # DESIGN.md: a Mitsuba point of intensity I_m is I_p = I_m / pi, inverse-square attenuation
    scene = _load(_scene(bulb={"type": "point", "position": [1.0, 2.0, 3.0], "intensity": _rgb((3 * PI, 6 * PI, 9 * PI))}))
    (light,) = scene.lights
    assert isinstance(light, ds.PointLight)
    np.testing.assert_allclose(light.intensity, (3.0, 6.0, 9.0), rtol=RTOL)
    np.testing.assert_array_equal(light.position, (1.0, 2.0, 3.0))
    assert (float(light.attenuation.c), float(light.attenuation.l), float(light.attenuation.q)) == (0.0, 0.0, 1.0)


def test_point_light_placed_by_to_world():
    # Mitsuba's point takes its position from to_world's translation when no position is given
    scene = _load(_scene(bulb={"type": "point", "to_world": _T(translate((-1.0, 0.5, 2.0))), "intensity": _rgb(PI)}))
    np.testing.assert_array_equal(scene.lights[0].position, (-1.0, 0.5, 2.0))


def test_attenuated_point():
    scene = _load(_scene(glow={"type": "attenuated_point", "position": [0.0, 1.0, 2.0], "intensity": _rgb(2 * PI),
                               "c": 0.5, "l": 0.25, "q": 0.125}))
    (light,) = scene.lights
    np.testing.assert_allclose(light.intensity, 2.0, rtol=RTOL)
    att = light.attenuation
    assert (float(att.c), float(att.l), float(att.q)) == (0.5, 0.25, 0.125)
    np.testing.assert_array_equal(light.position, (0.0, 1.0, 2.0))


def test_spot_light_frame_units_and_mitsuba_default_beam():
    origin, target = np.array([1.0, 2.0, 3.0]), np.zeros(3)
    scene = _load(_scene(torch={"type": "spot", "to_world": _T(look_at_matrix(origin, target, (0.0, 1.0, 0.0))),
                                "intensity": _rgb(5 * PI), "cutoff_angle": 24.0}))
    (light,) = scene.lights
    assert isinstance(light, ds.SpotLight) and light.profile == "mitsuba"
    np.testing.assert_allclose(light.position, origin, atol=ATOL)
    np.testing.assert_allclose(light.direction, (target - origin) / np.linalg.norm(target - origin), atol=ATOL)
    np.testing.assert_allclose(light.intensity, 5.0, rtol=RTOL)
    assert float(light.cutoff_angle) == 24.0
    assert float(light.beam_width) == pytest.approx(0.75 * 24.0, rel=RTOL)  # Mitsuba's documented default


@pytest.mark.parametrize("how", ["direction", "to_world"])
def test_directional_light(how):
    travel = np.array([1.0, -2.0, -2.0]) / 3.0
    if how == "direction":
        entry = {"direction": (3 * travel).tolist()}
    else:  # Mitsuba's directional emits along to_world's +z
        entry = {"to_world": _T(look_at_matrix((0.0, 0.0, 0.0), travel, (0.0, 1.0, 0.0)))}
    scene = _load(_scene(sun={"type": "directional", "irradiance": _rgb((PI, 2 * PI, 0.5 * PI)), **entry}))
    (light,) = scene.lights
    d = np.asarray(light.direction)
    np.testing.assert_allclose(d / np.linalg.norm(d), travel, atol=ATOL)
    np.testing.assert_allclose(light.intensity, (1.0, 2.0, 0.5), rtol=RTOL)  # E / pi


def test_constant_emitter_is_the_ambient_light():
    scene = _load(_scene(sky={"type": "constant", "radiance": _rgb((0.1, 0.2, 0.3))}))
    assert scene.lights == ()
    np.testing.assert_allclose(scene.ambient.intensity, (0.1, 0.2, 0.3), rtol=RTOL)  # I_a = L


def test_two_constant_emitters_are_an_error():
    # Mitsuba itself allows one environment emitter per scene; load passes its reason on
    with pytest.raises(ValueError, match="Mitsuba scene dict.*Only one environment emitter"):
        ds.load(_scene(sky={"type": "constant"}, fill={"type": "constant"}))


def _emits_towards(emitter, p):
    """Whether Mitsuba's area emitter sends light to point ``p`` (its one-sided emission)."""
    import drjit as dr

    it = dr.zeros(mi.SurfaceInteraction3f)
    it.p = mi.Point3f(*p)
    _, weight = emitter.sample_direction(it, mi.Point2f(0.5, 0.5))
    return float(np.max(np.asarray(weight))) > 0.0


RECT_TO_WORLD = translate((0.3, 2.0, -0.5)) @ rotate((1.0, 0.2, 0.0), 100.0) @ scale((0.5, 0.3, 1.0))


@pytest.mark.parametrize("variant", ["plain", "flip_normals", "mirrored"])
def test_area_light_on_a_rectangle(variant):
    m = RECT_TO_WORLD @ (scale((1.0, -1.0, 1.0)) if variant == "mirrored" else np.eye(4))
    entry = {"type": "rectangle", "to_world": _T(m), "emitter": {"type": "area", "radiance": _rgb((5.0, 4.0, 3.0))},
             "bsdf": {"type": "diffuse", "reflectance": _rgb(0.25)}}
    if variant == "flip_normals":
        entry["flip_normals"] = True
    d = _scene(lamp=entry)
    scene = _load(d)
    (light,) = scene.lights
    assert isinstance(light, ds.AreaLight) and light.shape == "lamp"
    np.testing.assert_array_equal(light.intensity, (5.0, 4.0, 3.0))  # radiance L_e is kept as is
    corners = _apply(m, np.array([(-1.0, -1.0, 0.0), (1.0, -1.0, 0.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 0.0)]))
    # the same four corners, in one of the two cyclic orders of the parallelogram
    v = np.asarray(light.vertices)
    assert _same_points(v, corners)
    # the emitting side is Mitsuba's: light reaches a point in front of the normal, none behind it
    mi_scene = mi.load_dict(d)  # kept alive: the emitter refers to its shape
    emitter = mi_scene.emitters()[0]
    centre, n = corners.mean(axis=0), np.asarray(light.normal)
    assert _emits_towards(emitter, centre + 0.7 * n)
    assert not _emits_towards(emitter, centre - 0.7 * n)
    # the rectangle stays a visible, reflecting shape facing the same way
    lamp = _shape(scene, "lamp")
    np.testing.assert_allclose(lamp.material.kd, 0.25)
    np.testing.assert_allclose(lamp.mesh.normals, np.broadcast_to(n, lamp.mesh.normals.shape), atol=ATOL)


def _quad_obj(path, corners, faces, normals=None):
    """A Wavefront OBJ of a quad: ``corners`` (4, 3), ``faces`` 1-based triangles, optional vertex normals."""
    lines = [f"v {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in corners]
    if normals is not None:
        lines += [f"vn {float(x)!r} {float(y)!r} {float(z)!r}" for x, y, z in normals]
        lines += ["f " + " ".join(f"{i}//{i}" for i in face) for face in faces]
    else:
        lines += ["f " + " ".join(str(i) for i in face) for face in faces]
    path.write_text("\n".join(lines) + "\n")
    return str(path)


@pytest.mark.parametrize("variant", ["plain", "reversed winding", "vertex normals", "normals against the winding",
                                     "flip_normals", "six vertices"])
def test_area_light_on_an_obj_quad(variant, tmp_path):
    """An OBJ quad luminaire (mitsuba-tutorials' cbox.xml has one) is an AreaLight: Mitsuba's corners and emitting side.

    References: the quad's corners as written (``RECT_TO_WORLD`` applied by
    hand), the side Mitsuba's own emitter lights (``_emits_towards``), and the
    rectangle of the same corners, whose AreaLight the conversion must equal
    (checked against Mitsuba renders in tests/test_mitsuba.py). Faces turned the
    other way emit to the other side; a quad's four corners listed once per
    triangle (six vertices) are the same four. Vertex normals against the
    winding turn the emitting side to theirs, as Mitsuba's shading normals do.
    """
    corners = _apply(RECT_TO_WORLD, np.array([(-1.0, -1.0, 0.0), (1.0, -1.0, 0.0), (1.0, 1.0, 0.0), (-1.0, 1.0, 0.0)]))
    faces = [(1, 2, 3), (1, 3, 4)]
    normals = None
    if variant == "reversed winding":
        faces = [(1, 3, 2), (1, 4, 3)]
    if variant in ("vertex normals", "normals against the winding"):
        n = np.cross(corners[1] - corners[0], corners[3] - corners[0])
        normals = np.tile(n / np.linalg.norm(n), (4, 1))
    if variant == "normals against the winding":  # Mitsuba emits on the shading normals' side
        faces = [(1, 3, 2), (1, 4, 3)]
    if variant == "six vertices":
        corners, faces = corners[[0, 1, 2, 0, 2, 3]], [(1, 2, 3), (4, 5, 6)]
    entry = {"type": "obj", "filename": _quad_obj(tmp_path / "quad.obj", corners, faces, normals),
             "emitter": {"type": "area", "radiance": _rgb((5.0, 4.0, 3.0))}, "bsdf": {"type": "diffuse", "reflectance": _rgb(0.25)}}
    if variant == "flip_normals":
        entry["flip_normals"] = True
    d = _scene(lamp=entry)
    scene = _load(d)
    (light,) = scene.lights
    assert isinstance(light, ds.AreaLight) and light.shape == "lamp" and light.samples == 16
    np.testing.assert_array_equal(light.intensity, (5.0, 4.0, 3.0))
    v = np.asarray(light.vertices)
    assert _same_points(v, np.unique(corners, axis=0))
    np.testing.assert_allclose(v[0] + v[2], v[1] + v[3], rtol=0, atol=1e-12)  # an exact parallelogram
    mi_scene = mi.load_dict(d)
    emitter = mi_scene.emitters()[0]
    centre, n = v.mean(axis=0), np.asarray(light.normal)
    assert _emits_towards(emitter, centre + 0.7 * n)
    assert not _emits_towards(emitter, centre - 0.7 * n)
    # the rectangle of those corners facing the same way gives the same light (corner order aside)
    rect = _load(_scene(lamp={"type": "rectangle", "to_world": _T(RECT_TO_WORLD), "flip_normals": bool(n @ np.asarray(
        ds.AreaLight.from_to_world(RECT_TO_WORLD).normal) < 0), "emitter": {"type": "area", "radiance": _rgb((5.0, 4.0, 3.0))}})).lights[0]
    assert _same_points(np.asarray(rect.vertices), v)
    np.testing.assert_allclose(np.asarray(rect.normal), n, atol=ATOL)
    np.testing.assert_allclose(float(rect.area), float(light.area), rtol=RTOL)


@pytest.mark.parametrize("host", ["folded obj", "triangle obj", "triangle obj, flip_normals", "sphere", "cube"])
def test_area_emitters_on_shapes_that_are_no_parallelogram_are_mesh_lights(host, tmp_path):
    """An obj that is not one flat quad, a sphere, a cube: a ``MeshAreaLight`` of the shape's triangles (was an error).

    Reference: Mitsuba's own shape and emitter. The triangles' area is the shape's
    ``surface_area()`` (the sphere's tessellation is inscribed: level 5 is 1.6e-3
    short of 4 pi R^2); an open mesh emits on the side Mitsuba's emitter sends
    light to; a closed one outward. The shape stays visible and reflecting.
    """
    folded = np.array([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.5), (0.0, 1.0, 0.0)])
    emitter = {"type": "area", "id": "glow", "radiance": _rgb((5.0, 4.0, 3.0))}
    entry = {
        "folded obj": {"type": "obj", "filename": _quad_obj(tmp_path / "folded.obj", folded, [(1, 2, 3), (1, 3, 4)])},
        "triangle obj": {"type": "obj", "filename": _quad_obj(tmp_path / "tri.obj", folded[:3] * (1, 1, 0), [(1, 2, 3)])},
        "triangle obj, flip_normals": {"type": "obj", "filename": _quad_obj(tmp_path / "tri.obj", folded[:3] * (1, 1, 0), [(1, 2, 3)]),
                                       "flip_normals": True},
        "sphere": {"type": "sphere", "center": [0.2, 0.1, -0.3], "radius": 0.5},
        "cube": {"type": "cube", "to_world": _T(translate((0.2, 0.1, -0.3)) @ rotate((0.0, 1.0, 0.0), 30.0) @ scale(0.4))},
    }[host]
    d = _scene(lamp={**entry, "emitter": emitter})
    scene = _load(d)
    (light,) = scene.lights
    assert isinstance(light, ds.MeshAreaLight) and light.shape == "lamp" and _shape(scene, "lamp") is not None
    np.testing.assert_allclose(np.asarray(light.intensity), (5.0, 4.0, 3.0))
    mi_shape = mi.load_dict(d).shapes()[0]
    tess = 2e-3 if host == "sphere" else RTOL
    np.testing.assert_allclose(float(light.area), float(np.asarray(mi_shape.surface_area()).reshape(-1)[0]), rtol=tess)
    tri, normals = np.asarray(light.triangles), np.asarray(light.normals)
    centroids = tri.mean(axis=1)
    if host in ("sphere", "cube"):
        assert np.all(np.einsum("tc,tc->t", normals, centroids - (0.2, 0.1, -0.3)) > 0)  # outward
    else:
        for c, n in zip(centroids, normals):
            assert _emits_towards(mi_shape.emitter(), c + 0.5 * n) and not _emits_towards(mi_shape.emitter(), c - 0.5 * n)


def test_a_quad_with_a_nan_vertex_is_named_as_such_not_as_a_zero_area():
    corners = np.array([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0), (1.0, 1.0, 0.0), (np.nan, 1.0, 0.0)])
    with pytest.raises(ValueError, match="vertices are not all finite"):
        ds.AreaLight.from_mesh(corners, [(0, 1, 2), (0, 2, 3)])
    with pytest.raises(ValueError, match="no face of non-zero area"):
        ds.AreaLight.from_mesh(np.zeros((4, 3)), [(0, 1, 2), (0, 2, 3)])


# --------------------------------------------------------------------------- shapes


def test_sphere_from_translate_and_scale():
    m = translate((1.0, 0.5, -1.0)) @ rotate((0.3, 1.0, 0.2), 40.0) @ scale(0.75)
    scene = _load(_scene(ball={"type": "sphere", "to_world": _T(m)}))
    mesh = _shape(scene, "ball").mesh
    r = np.linalg.norm(mesh.vertices - (1.0, 0.5, -1.0), axis=1)
    np.testing.assert_allclose(r, 0.75, rtol=RTOL)  # float32 to_world: its scale is 0.75 to ~1e-7
    assert mesh.num_faces == 20 * 4**ds.scenes.DEFAULT_SPHERE_LEVEL


def test_sphere_from_center_and_radius():
    scene = _load(_scene(ball={"type": "sphere", "center": [0.0, -1.0, 2.0], "radius": 2.5}))
    mesh = _shape(scene, "ball").mesh
    np.testing.assert_allclose(np.linalg.norm(mesh.vertices - (0.0, -1.0, 2.0), axis=1), 2.5, rtol=RTOL)


def test_rectangle_is_mitsubas():
    """Same corners and normal as Mitsuba's rectangle mesh, every triangle facing that normal."""
    m = RECT_TO_WORLD
    d = _scene(panel={"type": "rectangle", "to_world": _T(m)})
    mesh = _shape(_load(d), "panel").mesh
    (mi_rect,) = [s for s in mi.load_dict(d, optimize=False).shapes() if s.id() == "panel"]
    mv = np.array(mi_rect.vertex_positions_buffer()).reshape(-1, 3)
    mn = np.array(mi_rect.vertex_normals_buffer()).reshape(-1, 3)
    assert mesh.num_vertices == 4 and _same_points(mesh.vertices, mv)
    np.testing.assert_allclose(mesh.normals, mn, atol=ATOL)
    tri = mesh.vertices[mesh.faces]
    facing = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]) @ mn[0]
    assert np.all(facing > 0)


def test_cube_with_to_world():
    m = translate((0.5, -0.5, 1.0)) @ rotate((0.0, 1.0, 0.0), 30.0) @ scale((0.3, 0.4, 0.5))
    mesh = _shape(_load(_scene(box={"type": "cube", "to_world": _T(m)})), "box").mesh
    corners = _apply(m, np.array([(x, y, z) for x in (-1.0, 1.0) for y in (-1.0, 1.0) for z in (-1.0, 1.0)]))
    assert _same_points(mesh.vertices, corners)
    assert mesh.num_faces == 12
    centre = (0.5, -0.5, 1.0)
    tri = mesh.vertices[mesh.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert np.all(np.einsum("ij,ij->i", face_n, tri.mean(axis=1) - centre) > 0)  # outward
    # flat sides: each vertex normal is its face's normal (normals map by the inverse transpose)
    face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
    np.testing.assert_allclose(mesh.normals[mesh.faces], np.repeat(face_n[:, None], 3, axis=1), atol=ATOL)


OBJ_TO_WORLD = translate((-1.5, -0.5, 0.0)) @ rotate((0.0, 1.0, 0.0), 30.0) @ scale((0.3, 0.4, 0.5))


def test_obj_vertices_are_the_transformed_file():
    d = _scene(box={"type": "obj", "filename": str(DATA / "cube.obj"), "to_world": _T(OBJ_TO_WORLD)})
    mesh = _shape(_load(d), "box").mesh
    v, f = _obj(DATA / "cube.obj")
    # Mitsuba may renumber vertices but keeps the faces in file order
    np.testing.assert_allclose(mesh.vertices[mesh.faces], _apply(OBJ_TO_WORLD, v)[f], atol=ATOL)
    # no normals in the file: Mitsuba's smooth ones, unit length and outward
    np.testing.assert_allclose(np.linalg.norm(mesh.normals, axis=1), 1.0, atol=ATOL)
    assert np.all(np.einsum("ij,ij->i", mesh.normals, mesh.vertices - OBJ_TO_WORLD[:3, 3]) > 0)


def test_obj_with_face_normals_is_flat():
    # Mitsuba shades face_normals meshes with their face normals: each face gets its own corners
    d = _scene(box={"type": "obj", "filename": str(DATA / "cube.obj"), "to_world": _T(OBJ_TO_WORLD), "face_normals": True})
    mesh = _shape(_load(d), "box").mesh
    v, f = _obj(DATA / "cube.obj")
    np.testing.assert_allclose(mesh.vertices[mesh.faces], _apply(OBJ_TO_WORLD, v)[f], atol=ATOL)
    tri = mesh.vertices[mesh.faces]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    face_n /= np.linalg.norm(face_n, axis=1, keepdims=True)
    np.testing.assert_allclose(mesh.normals[mesh.faces], np.repeat(face_n[:, None], 3, axis=1), atol=ATOL)


def test_ply_keeps_the_files_vertex_normals():
    m = translate((0.5, -0.6, 1.0)) @ rotate((0.0, 0.0, 1.0), 20.0) @ scale(0.4)
    d = _scene(tetra={"type": "ply", "filename": str(DATA / "tetra.ply"), "to_world": _T(m)})
    mesh = _shape(_load(d), "tetra").mesh
    v, n, f = _ply(DATA / "tetra.ply")
    np.testing.assert_allclose(mesh.vertices[mesh.faces], _apply(m, v)[f], atol=ATOL)
    # rotation and uniform scale: normals rotate (and are renormalised)
    np.testing.assert_allclose(mesh.normals[mesh.faces], (n @ m[:3, :3].T / 0.4)[f], atol=ATOL)


def test_flip_normals_on_a_mesh_turns_it_inside_out():
    d = _scene(box={"type": "cube", "flip_normals": True})
    mesh = _shape(_load(d), "box").mesh
    si = mi.load_dict(d, optimize=False).ray_intersect(mi.Ray3f(mi.Point3f(0.2, 0.1, 5.0), mi.Vector3f(0.0, 0.0, -1.0)))
    mi_n = np.array(si.sh_frame.n)  # Mitsuba's normal where a ray hits the top side: inward, -z
    top = np.all(np.isclose(mesh.vertices[mesh.faces][:, :, 2], 1.0), axis=1)
    tri = mesh.vertices[mesh.faces[top]]
    face_n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    np.testing.assert_allclose(face_n / np.linalg.norm(face_n, axis=1, keepdims=True), np.broadcast_to(mi_n, (2, 3)), atol=ATOL)
    np.testing.assert_allclose(mesh.normals[mesh.faces[top]].reshape(-1, 3), np.broadcast_to(mi_n, (6, 3)), atol=ATOL)


def test_shapes_sharing_a_bsdf_stay_separate_with_their_ids():
    d = _scene(
        mat={"type": "diffuse", "reflectance": _rgb((0.2, 0.4, 0.6))},
        a={"type": "cube", "bsdf": {"type": "ref", "id": "mat"}},
        b={"type": "cube", "to_world": _T(translate((3.0, 0.0, 0.0))), "bsdf": {"type": "ref", "id": "mat"}},
        c={"type": "cube", "to_world": _T(translate((-3.0, 0.0, 0.0)))},
    )
    scene = _load(d)
    assert sorted(s.name for s in scene.shapes) == ["a", "b", "c"]
    for name in "ab":
        np.testing.assert_allclose(_shape(scene, name).material.kd, (0.2, 0.4, 0.6), rtol=RTOL)
    np.testing.assert_allclose(_shape(scene, "b").mesh.vertices.mean(axis=0), (3.0, 0.0, 0.0), atol=ATOL)
    # no BSDF: Mitsuba's default, diffuse 0.5
    c = _shape(scene, "c").material
    np.testing.assert_array_equal(np.stack([c.ka, c.kd, c.ks]), [[0.5] * 3, [0.5] * 3, [0.0] * 3])


# --------------------------------------------------------------------------- BSDFs


def test_diffuse_is_lambertian():
    scene = _load(_scene(box={"type": "cube", "bsdf": {"type": "diffuse", "reflectance": _rgb((0.7, 0.5, 0.3))}}))
    mat = scene.shapes[0].material
    np.testing.assert_allclose(mat.kd, (0.7, 0.5, 0.3), rtol=RTOL)
    np.testing.assert_allclose(mat.ka, (0.7, 0.5, 0.3), rtol=RTOL)  # DESIGN.md: k_a = k_d = rho, k_s = 0
    np.testing.assert_array_equal(mat.ks, 0.0)


@pytest.mark.parametrize("form", ["classic", "modified", "blinn"])
def test_phong_properties(form):
    bsdf = {"type": "phong", "diffuse_reflectance": _rgb((0.5, 0.3, 0.2)), "specular_reflectance": _rgb((0.25, 0.5, 0.75)),
            "exponent": 42.0, "ambient_reflectance": _rgb((0.1, 0.2, 0.3)), "form": form}
    mat = _load(_scene(box={"type": "cube", "bsdf": bsdf})).shapes[0].material
    assert mat.form == form
    np.testing.assert_allclose(np.stack([mat.kd, mat.ks, mat.ka]), [[0.5, 0.3, 0.2], [0.25, 0.5, 0.75], [0.1, 0.2, 0.3]], rtol=RTOL)
    assert float(mat.n) == 42.0


def test_phong_ambient_defaults_to_diffuse():
    # DESIGN.md: ambient_reflectance defaults to the diffuse one; form defaults to classic
    bsdf = {"type": "phong", "diffuse_reflectance": _rgb((0.5, 0.3, 0.2)), "specular_reflectance": _rgb(0.1), "exponent": 8.0}
    mat = _load(_scene(box={"type": "cube", "bsdf": bsdf})).shapes[0].material
    np.testing.assert_allclose(mat.ka, (0.5, 0.3, 0.2), rtol=RTOL)
    assert mat.form == "classic"


# --------------------------------------------------------------------------- sensor


def _mitsuba_ray_directions(sensor, width, height):
    d = np.zeros((height, width, 3))
    for i in range(height):
        for j in range(width):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((j + 0.5) / width, (i + 0.5) / height), mi.Point2f(0.5, 0.5))
            d[i, j] = np.array(ray.d)
    return d


@pytest.mark.parametrize("film", [(12, 5), (5, 12)])
@pytest.mark.parametrize("fov_axis", ["x", "y", "smaller", "larger"])
def test_camera_rays_are_mitsubas(film, fov_axis):
    W, H = film
    to_world = translate((0.5, -1.0, 2.0)) @ rotate((1.0, 2.0, 0.5), 37.0) @ rotate((0.0, 1.0, 0.0), 180.0)
    sensor = {"type": "perspective", "fov": 35.0, "fov_axis": fov_axis, "to_world": _T(to_world),
              "near_clip": 0.25, "far_clip": 80.0,
              "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"}}}
    camera = _load({"type": "scene", "cam": sensor, "block": {"type": "cube"}}).camera
    assert (camera.width, camera.height, camera.fov_axis, camera.fov) == (W, H, fov_axis, 35.0)
    assert (camera.near_clip, camera.far_clip) == (0.25, 80.0)
    _, dirs = camera.rays()
    # float32 projection matrices in Mitsuba: directions agree to ~1e-7 per component
    np.testing.assert_allclose(dirs, _mitsuba_ray_directions(mi.load_dict(sensor), W, H), atol=1e-6)
    np.testing.assert_allclose(camera.origin, to_world[:3, 3], atol=ATOL)


def test_film_crop_warns_and_the_default_filter_is_mitsubas_gaussian():
    film = {"type": "hdrfilm", "width": 20, "height": 10, "crop_width": 10, "crop_offset_x": 5}
    d = {"type": "scene", "block": {"type": "cube"}, "cam": {"type": "perspective", "film": film}}
    with pytest.warns(UserWarning) as record:
        camera = ds.load(d).camera
    messages = " ".join(str(w.message) for w in record)
    assert "crop window" in messages and "filter" not in messages
    assert (camera.width, camera.height) == (20, 10)
    # a film without an rfilter has Mitsuba's default, gaussian of stddev 0.5 (radius 2)
    assert camera.rfilter == ds.ReconstructionFilter("gaussian") and camera.rfilter.radius == 2.0


@pytest.mark.parametrize(
    "rfilter, expected",
    [
        ({"type": "box"}, ("box", 0.5, None)),
        ({"type": "tent"}, ("tent", 1.0, None)),
        ({"type": "tent", "radius": 1.5}, ("tent", 1.5, None)),
        ({"type": "gaussian", "stddev": 0.3}, ("gaussian", 1.2, 0.3)),
    ],
)
def test_the_films_filter_becomes_the_cameras(rfilter, expected):
    film = {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": rfilter}
    camera = ds.load({"type": "scene", "block": {"type": "cube"}, "cam": {"type": "perspective", "film": film}}).camera
    got = camera.rfilter
    assert (got.kind, got.stddev) == (expected[0], expected[2])
    assert got.radius == pytest.approx(expected[1], rel=1e-7)


def test_a_filter_diffshade_does_not_model_warns_and_is_taken_as_gaussian():
    film = {"type": "hdrfilm", "width": 8, "height": 8, "rfilter": {"type": "mitchell"}}
    with pytest.warns(UserWarning, match="MitchellNetravaliFilter.*not modelled.*gaussian"):
        camera = ds.load({"type": "scene", "block": {"type": "cube"}, "cam": {"type": "perspective", "film": film}}).camera
    assert camera.rfilter == ds.ReconstructionFilter("gaussian")


# --------------------------------------------------------------------------- XML


def _basic_dict():
    """The dict twin of tests/data/basic.xml (a function: Mitsuba transforms need a variant set)."""
    return {
        "type": "scene",
        "shiny": {"type": "phong", "diffuse_reflectance": _rgb((0.6, 0.4, 0.2)), "specular_reflectance": _rgb(0.3),
                  "exponent": 40.0, "ambient_reflectance": _rgb((0.1, 0.2, 0.3)), "form": "modified"},
        "ball": {"type": "sphere", "to_world": _T(translate((1.0, 0.5, -1.0)) @ scale(0.5)), "bsdf": {"type": "ref", "id": "shiny"}},
        "floor": {"type": "rectangle", "to_world": _T(translate((0.0, -1.0, 0.0)) @ rotate((1.0, 0.0, 0.0), -90.0) @ scale(4.0)),
                  "bsdf": {"type": "diffuse", "reflectance": _rgb((0.5, 0.6, 0.7))}},
        "box": {"type": "obj", "filename": str(DATA / "cube.obj"), "to_world": _T(OBJ_TO_WORLD), "bsdf": {"type": "ref", "id": "shiny"}},
        "tetra": {"type": "ply", "filename": str(DATA / "tetra.ply"),
                  "to_world": _T(translate((0.5, -0.6, 1.0)) @ rotate((0.0, 0.0, 1.0), 20.0) @ scale(0.4))},
        "block": {"type": "cube", "to_world": _T(translate((-0.5, 1.0, -2.0)) @ scale(0.25))},
        "lamp": {"type": "rectangle", "to_world": _T(translate((0.0, 3.0, 0.0)) @ rotate((1.0, 0.0, 0.0), 90.0) @ scale((0.5, 0.3, 1.0))),
                 "bsdf": {"type": "diffuse", "reflectance": _rgb(0.0)}, "emitter": {"type": "area", "radiance": _rgb((5.0, 4.0, 3.0))}},
        "bulb": {"type": "point", "position": [2.0, 3.0, 4.0], "intensity": _rgb((30.0, 20.0, 10.0))},
        "glow": {"type": "attenuated_point", "position": [-2.0, 1.0, 2.0], "intensity": _rgb(6.0), "c": 0.5, "l": 0.25, "q": 0.125},
        "torch": {"type": "spot", "to_world": _T(look_at_matrix((-2.0, 3.0, 2.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))),
                  "intensity": _rgb(50.0), "cutoff_angle": 25.0},
        "sun": {"type": "directional", "direction": [1.0, -2.0, -1.0], "irradiance": _rgb(1.5)},
        "sky": {"type": "constant", "radiance": _rgb((0.05, 0.06, 0.07))},
        "camera": {"type": "perspective", "fov": 35.0, "fov_axis": "y", "near_clip": 0.1, "far_clip": 50.0,
                   "to_world": _T(look_at_matrix((0.0, 1.5, 6.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))),
                   "film": {"type": "hdrfilm", "width": 40, "height": 24, "rfilter": {"type": "box"}},
                   "sampler": {"type": "independent", "sample_count": 16}},
        "integrator": {"type": "path", "max_depth": 3},  # ignored: diffshade is direct illumination
    }


def _same_scene(a, b):
    assert [s.name for s in a.shapes] == [s.name for s in b.shapes]
    for sa, sb in zip(a.shapes, b.shapes):
        np.testing.assert_allclose(sa.mesh.vertices, sb.mesh.vertices, atol=ATOL, err_msg=sa.name)
        np.testing.assert_array_equal(sa.mesh.faces, sb.mesh.faces, err_msg=sa.name)
        np.testing.assert_allclose(sa.mesh.normals, sb.mesh.normals, atol=ATOL, err_msg=sa.name)
        assert sa.material.form == sb.material.form and tree_allclose(sa.material, sb.material, rtol=RTOL), sa.name
    assert [type(x) for x in a.lights] == [type(x) for x in b.lights]
    assert tree_allclose(a.lights, b.lights, rtol=RTOL, atol=ATOL)
    assert tree_allclose(a.ambient, b.ambient, rtol=RTOL)
    assert a.camera == b.camera


def test_xml_file_and_dict_give_the_same_scene():
    from_xml = _load(DATA / "basic.xml")
    _same_scene(from_xml, _load(_basic_dict()))
    # what the file says, by hand: $param defaults, references, units
    assert from_xml.camera.fov_axis == "y" and (from_xml.camera.width, from_xml.camera.height) == (40, 24)
    assert (from_xml.camera.near_clip, from_xml.camera.far_clip) == (0.1, 50.0)
    for name in ("ball", "box"):  # both refer to the phong "shiny"
        mat = _shape(from_xml, name).material
        assert mat.form == "modified"
        np.testing.assert_allclose(mat.kd, (0.6, 0.4, 0.2), rtol=RTOL)
    kinds = sorted(type(x).__name__ for x in from_xml.lights)
    assert kinds == ["AreaLight", "DirectionalLight", "PointLight", "PointLight", "SpotLight"]
    (bulb,) = [x for x in from_xml.lights if isinstance(x, ds.PointLight) and float(x.attenuation.c) == 0.0]
    np.testing.assert_allclose(bulb.intensity, np.array([30.0, 20.0, 10.0]) / PI, rtol=RTOL)
    np.testing.assert_allclose(from_xml.ambient.intensity, (0.05, 0.06, 0.07), rtol=RTOL)


def test_unnamed_shapes_get_unique_names(tmp_path):
    xml = tmp_path / "unnamed.xml"
    xml.write_text(
        '<scene version="3.0.0"><shape type="cube"/><shape type="cube"><transform name="to_world">'
        '<translate x="3"/></transform></shape><shape type="sphere" id="ball"/>'
        '<sensor type="perspective"><film type="hdrfilm"><rfilter type="box"/></film></sensor></scene>'
    )
    names = [s.name for s in _load(xml).shapes]
    assert len(names) == 3 and len(set(names)) == 3 and "ball" in names
    assert all(n.startswith("_unnamed_") for n in names if n != "ball")


def test_the_callers_variant_is_restored():
    previous = mi.variant()
    try:
        mi.set_variant("llvm_ad_rgb")
        _load(_scene())
        assert mi.variant() == "llvm_ad_rgb"
        with pytest.raises(ValueError):
            ds.load(_scene(lid={"type": "disk"}))
        assert mi.variant() == "llvm_ad_rgb"
    finally:
        if previous is not None:
            mi.set_variant(previous)


# --------------------------------------------------------------------------- errors


def _checkerboard():
    return {"type": "checkerboard", "color0": _rgb(0.1), "color1": _rgb(0.9)}


def _bitmap(tmp_path):
    path = tmp_path / "tex.exr"
    mi.Bitmap(np.full((2, 2, 3), 0.5, dtype=np.float32)).write(str(path))
    return {"type": "bitmap", "filename": str(path)}


UNSUPPORTED = {
    "disk": (lambda t: {"lid": {"type": "disk"}}, r"shape type 'disk' \(id 'lid'"),
    "cylinder": (lambda t: {"pipe": {"type": "cylinder"}}, r"shape type 'cylinder' \(id 'pipe'"),
    "roughconductor": (lambda t: {"box": {"type": "cube", "bsdf": {"type": "roughconductor", "id": "metal"}}},
                       r"bsdf type 'roughconductor' \(id 'metal'.*'box'"),
    "conductor of gold": (lambda t: {"box": {"type": "cube", "bsdf": {"type": "conductor", "id": "gold", "material": "Au"}}},
                          r"bsdf type 'conductor' \(id 'gold'.*material 'Au'.*only material=\"none\""),
    "checkerboard reflectance": (lambda t: {"box": {"type": "cube", "bsdf": {"type": "diffuse", "id": "chk",
                                                                           "reflectance": _checkerboard()}}},
                                 r"textured reflectance.*texture type 'checkerboard'.*'chk'"),
    "bitmap reflectance": (lambda t: {"box": {"type": "cube", "bsdf": {"type": "diffuse", "id": "img",
                                                                     "reflectance": _bitmap(t)}}},
                           r"textured reflectance.*texture type 'bitmap'.*'img'"),
    "textured phong": (lambda t: {"box": {"type": "cube", "bsdf": {"type": "phong", "id": "ph",
                                                                 "diffuse_reflectance": _checkerboard()}}},
                       r"textured diffuse_reflectance.*'checkerboard'.*'ph'"),
    "envmap": (lambda t: {"env": {"type": "envmap", "filename": _bitmap(t)["filename"]}}, r"emitter type 'envmap' \(id 'env'"),
    "textured area": (lambda t: {"lamp": {"type": "rectangle", "emitter": {"type": "area", "id": "tv",
                                                                         "radiance": _checkerboard()}}},
                      r"textured radiance.*'checkerboard'.*'tv'"),
    "textured spot": (lambda t: {"torch": {"type": "spot", "texture": _checkerboard()}}, r"textured texture.*'torch'"),
    "anisotropic sphere": (lambda t: {"egg": {"type": "sphere", "to_world": _T(scale((1.0, 1.0, 2.0)))}},
                           r"shape type 'sphere' \(id 'egg'.*anisotropic"),
    "flipped sphere": (lambda t: {"ball": {"type": "sphere", "flip_normals": True}}, r"shape type 'sphere' \(id 'ball'.*flip_normals"),
}


@pytest.mark.parametrize("case", list(UNSUPPORTED))
def test_unsupported_plugins_are_named(case, tmp_path):
    entries, match = UNSUPPORTED[case]
    with pytest.raises(ValueError, match=match):
        ds.load(_scene(**entries(tmp_path)))


@pytest.mark.parametrize("kind", ["thinlens", "orthographic"])
def test_unsupported_sensors_are_named(kind):
    d = {"type": "scene", "block": {"type": "cube"},
         "eye": {"type": kind, "film": {"type": "hdrfilm", "rfilter": {"type": "box"}}}}
    with pytest.raises(ValueError, match=rf"sensor type '{kind}' \(id 'eye'"):
        ds.load(d)


def test_zero_or_two_sensors():
    with pytest.raises(ValueError, match="has no sensor"):
        ds.load({"type": "scene", "block": {"type": "cube"}})
    with pytest.raises(ValueError, match=r"2 sensors.*'left'.*'right'"):
        ds.load({"type": "scene", "block": {"type": "cube"}, "left": _sensor(), "right": _sensor()})


def test_missing_mesh_file_names_it(tmp_path):
    xml = tmp_path / "missing.xml"
    xml.write_text('<scene version="3.0.0"><shape type="obj" id="bunny"><string name="filename" value="bunny.obj"/></shape></scene>')
    with pytest.raises(ValueError, match=r"missing\.xml.*bunny\.obj.*file not found"):
        ds.load(xml)


def test_malformed_xml_names_the_file_and_the_reason(tmp_path):
    xml = tmp_path / "broken.xml"
    xml.write_text('<scene version="3.0.0"><shape type="cube"></scene>')
    with pytest.raises(ValueError, match=r"broken\.xml.*mismatch"):
        ds.load(xml)


def test_missing_xml_file():
    with pytest.raises(FileNotFoundError, match="no_such_scene.xml"):
        ds.load(DATA / "no_such_scene.xml")


def test_bad_sources():
    with pytest.raises(ValueError, match="'type': 'scene'"):
        ds.load({"type": "cube"})
    with pytest.raises(TypeError, match="XML path or a scene dict"):
        ds.load(42)


PARAMETRISED = """<scene version="3.0.0">
    <default name="res" value="32"/>
    <default name="glow" value="2.0"/>
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0, 0, 5" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="$res"/><integer name="height" value="$res"/><rfilter type="box"/></film>
    </sensor>
    <shape type="sphere" id="ball"><float name="radius" value="0.5"/></shape>
    <shape type="rectangle" id="lamp">
        <transform name="to_world"><rotate x="1" angle="180"/><translate y="2"/></transform>
        <emitter type="area"><rgb name="radiance" value="$glow"/></emitter>
    </shape>
</scene>
"""


def test_parameters_fill_the_files_defaults_as_mitsubas_load_file_does(tmp_path):
    """``ds.load(path, res=48)``: the ``$name`` values, against ``mi.load_file`` of the same file and values.

    The loader's own keywords reach it through ``ds.load`` too: ``area_samples``
    (the area light's sample count) and ``sphere_level`` (an icosphere of level
    L has 10 4^L + 2 vertices). A name the file does not declare and a value its
    property cannot take are Mitsuba's errors, naming the file; a dict takes none.
    """
    xml = tmp_path / "param.xml"
    xml.write_text(PARAMETRISED)
    default, chosen = ds.load(xml), ds.load(xml, res=48, glow=5.0, area_samples=4, sphere_level=2)
    reference = mi.load_file(str(xml), res=48, glow=5.0)
    assert (default.camera.width, default.camera.height) == (32, 32)
    assert (chosen.camera.width, chosen.camera.height) == tuple(int(x) for x in reference.sensors()[0].film().size()) == (48, 48)
    lamp_ref = next(e for e in reference.emitters() if e.is_environment() is False)
    radiance = np.asarray(mi.traverse(lamp_ref)["radiance.value"], np.float64)
    np.testing.assert_allclose(np.asarray(chosen.lights[0].intensity), radiance, rtol=RTOL)
    np.testing.assert_allclose(np.asarray(default.lights[0].intensity), 2.0, rtol=RTOL)
    assert chosen.lights[0].samples == 4 and default.lights[0].samples == 16
    assert _shape(chosen, "ball").mesh.vertices.shape[0] == 10 * 4**2 + 2
    with pytest.raises(ValueError, match=r"(?s)param\.xml.*unused parameters.*\$resolution"):
        ds.load(xml, resolution=48)
    with pytest.raises(ValueError, match=r"(?s)param\.xml.*integer"):
        ds.load(xml, res=2.5)
    with pytest.raises(TypeError, match=r"\['res'\].*scene dict"):
        ds.load(_scene(), res=48)


DECLARED = """<scene version="3.0.0">
    <bsdf type="diffuse" id="white"><rgb name="reflectance" value="0.8"/></bsdf>
    {unused}
    <sensor type="perspective">
        <float name="fov" value="40"/>
        <transform name="to_world"><lookat origin="0, 0, 5" target="0, 0, 0" up="0, 1, 0"/></transform>
        <film type="hdrfilm"><integer name="width" value="16"/><integer name="height" value="16"/><rfilter type="box"/></film>
    </sensor>
    <emitter type="point"><point name="position" x="3" y="4" z="5"/><rgb name="intensity" value="10"/></emitter>
    <shape type="sphere" id="ball"><ref id="{material}"/></shape>
</scene>
"""

UNUSED = """<bsdf type="dielectric" id="glass"/>
    <bsdf type="roughconductor" id="metal"/>
    <bsdf type="twosided" id="both"><bsdf type="diffuse"/></bsdf>
    <texture type="checkerboard" id="chk"/>"""


def test_declarations_nothing_uses_are_ignored_with_a_warning(tmp_path):
    """Top-level BSDFs and textures no shape references: one warning naming each, and the scene of the file without them.

    Reference: the same file with the declarations deleted, which loads without
    a warning. A declaration a shape does use is checked as before: an
    unsupported one stays an error.
    """
    plain, declared, used = tmp_path / "plain.xml", tmp_path / "declared.xml", tmp_path / "used.xml"
    plain.write_text(DECLARED.format(unused="", material="white"))
    declared.write_text(DECLARED.format(unused=UNUSED, material="white"))
    used.write_text(DECLARED.format(unused=UNUSED, material="metal"))
    reference = _load(plain)
    with pytest.warns(UserWarning, match=r"declared\.xml.*ignoring 4 declarations that no shape, emitter or sensor uses") as got:
        scene = ds.load(declared)
    message = str(got[0].message)
    for kind, name in (("dielectric", "glass"), ("roughconductor", "metal"), ("twosided", "both"), ("checkerboard", "chk")):
        assert f"type '{kind}' (id '{name}'" in message, name
    assert "'white'" not in message
    assert [s.name for s in scene.shapes] == [s.name for s in reference.shapes]
    assert tree_allclose(scene.params, reference.params, rtol=0, atol=0)
    with pytest.raises(ValueError, match=r"bsdf type 'roughconductor' \(id 'metal'"):
        ds.load(used)


def test_a_dict_made_for_inverse_rendering_loads():
    """An integrator that only AD variants register (prb) is ignored, like any integrator."""
    import mitsuba as mi

    import diffshade as ds

    d = mi.cornell_box()
    d["integrator"] = {"type": "prb", "max_depth": 3}
    with_prb = ds.load(d)
    d["integrator"] = {"type": "path"}
    with_path = ds.load(d)
    assert [s.name for s in with_prb.shapes] == [s.name for s in with_path.shapes]
    np.testing.assert_array_equal(np.asarray(with_prb.shapes[1].mesh.vertices), np.asarray(with_path.shapes[1].mesh.vertices))


def test_a_cornell_box_of_obj_quads_loads_as_its_rectangles_do(tmp_path):
    """Mitsuba's Cornell box written as mitsuba-tutorials' cbox.xml writes it, against the same box as ``mi.cornell_box()`` builds it.

    The file: every wall and box an ``obj`` (Mitsuba's own buffers of
    ``mi.cornell_box()``'s shapes), the luminaire an obj quad carrying the
    ``area`` emitter, the BSDFs declared at the top level by id and referenced,
    one declared and never used, and a ``tent`` film. Reference: the dict with
    its rectangles and cubes. The two must give the same lights and the same
    raster image (rounding of the written vertices aside), and radiosity
    images within the two patch layouts' discretisation error.
    """
    d = mi.cornell_box()
    d["sensor"]["film"].update(width=32, height=32, rfilter={"type": "box"})
    reference = ds.load(d)
    path = write_cbox_xml(tmp_path, size=32)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = ds.load(path)
    messages = " | ".join(str(w.message) for w in caught)
    assert "bsdf type 'dielectric' (id 'glass'" in messages
    assert scene.camera.rfilter == ds.ReconstructionFilter("tent")
    assert sorted(s.name for s in scene.shapes) == sorted(s.name for s in reference.shapes)
    (light,), (ref_light,) = scene.lights, reference.lights
    assert light.shape == ref_light.shape == "light"
    assert _same_points(np.asarray(light.vertices), np.asarray(ref_light.vertices))
    np.testing.assert_allclose(np.asarray(light.normal), np.asarray(ref_light.normal), atol=ATOL)
    np.testing.assert_allclose(np.asarray(light.intensity), np.asarray(ref_light.intensity), rtol=RTOL)
    image, ref_image = np.asarray(ds.render(scene)), np.asarray(ds.render(reference, rfilter="tent"))
    assert np.sqrt(np.mean((image - ref_image) ** 2)) <= 1e-5 * np.sqrt(np.mean(ref_image**2))
    radiosity, ref_radiosity = (np.asarray(ds.render(s, method="radiosity", count=300, rfilter="tent")) for s in (scene, reference))
    # a rectangle and a mesh are cut into patches differently, so the two agree to the discretisation
    # error at 300 patches (0.8% measured), not to rounding; a luminaire that did not emit would be 100% off
    assert np.sqrt(np.mean((radiosity - ref_radiosity) ** 2)) <= 0.02 * np.sqrt(np.mean(ref_radiosity**2))
