"""Tests for diffshade.camera against Mitsuba 3's ``perspective`` sensor.

Mitsuba runs in ``scalar_rgb`` (float32), so directions agree to ~1e-7 per
component; the tolerance 1e-6 leaves a factor of a few for float32 rounding in
Mitsuba's projection matrices.
"""

from __future__ import annotations

import math

import mitsuba as mi
import numpy as np
import pytest

from diffshade.scene.camera import Camera, look_at
from diffshade.scene.mesh import look_at_matrix, rectangle, rotate, scale, translate

FILMS = [(8, 8), (12, 5), (5, 12)]
FOV_AXES = ["x", "y", "smaller", "larger"]
LOOK_AT = dict(origin=(1.0, 2.0, 3.0), target=(0.0, 0.5, -1.0), up=(0.0, 0.0, 1.0))
TO_WORLD = translate((0.5, -1.0, 2.0)) @ rotate((1.0, 2.0, 0.5), 37.0) @ rotate((0.0, 1.0, 0.0), 180.0)


def _sensor(to_world, fov, fov_axis, width, height, **extra):
    return mi.load_dict(
        {
            "type": "perspective",
            "fov": fov,
            "fov_axis": fov_axis,
            "to_world": mi.ScalarTransform4f(np.asarray(to_world).tolist()),
            "film": {"type": "hdrfilm", "width": width, "height": height, "rfilter": {"type": "box"}},
            **extra,
        }
    )


def _mitsuba_rays(sensor, width, height):
    """Mitsuba's ray through each pixel centre: origins and directions, (H, W, 3)."""
    o = np.zeros((height, width, 3))
    d = np.zeros((height, width, 3))
    for i in range(height):
        for j in range(width):
            ray, _ = sensor.sample_ray(0.0, 0.5, mi.Point2f((j + 0.5) / width, (i + 0.5) / height), mi.Point2f(0.5, 0.5))
            o[i, j], d[i, j] = np.array(ray.o), np.array(ray.d)
    return o, d


def _assert_rays_match(camera, sensor):
    W, H = camera.width, camera.height
    mo, md = _mitsuba_rays(sensor, W, H)
    origin, dirs = camera.rays()
    assert dirs.shape == (H, W, 3)
    np.testing.assert_allclose(dirs, md, atol=1e-6)
    # Mitsuba starts each ray on the near plane: o + d * near_clip / (d . dir).
    near = sensor.near_clip()
    expected_o = origin + dirs * (near / (dirs @ np.asarray(camera.direction)))[..., None]
    np.testing.assert_allclose(mo, expected_o, atol=1e-5)


@pytest.mark.parametrize("film", FILMS)
@pytest.mark.parametrize("fov_axis", FOV_AXES)
def test_look_at_rays_match_mitsuba(mitsuba_scalar, film, fov_axis):
    W, H = film
    camera = Camera.look_at(LOOK_AT["origin"], LOOK_AT["target"], LOOK_AT["up"], fov=50.0, fov_axis=fov_axis, width=W, height=H)
    m = mi.ScalarTransform4f().look_at(**{k: list(v) for k, v in LOOK_AT.items()})
    sensor = _sensor(np.array(m.matrix), 50.0, fov_axis, W, H)
    _assert_rays_match(camera, sensor)


@pytest.mark.parametrize("film", FILMS)
@pytest.mark.parametrize("fov_axis", FOV_AXES)
def test_to_world_rays_match_mitsuba(mitsuba_scalar, film, fov_axis):
    W, H = film
    camera = Camera.from_to_world(TO_WORLD, fov=35.0, fov_axis=fov_axis, width=W, height=H)
    _assert_rays_match(camera, _sensor(TO_WORLD, 35.0, fov_axis, W, H))


def test_look_at_frame_is_mitsubas(mitsuba_scalar):
    o, left, up, d = look_at(**LOOK_AT)
    m = np.array(mi.ScalarTransform4f().look_at(**{k: list(v) for k, v in LOOK_AT.items()}).matrix)
    np.testing.assert_allclose(np.stack([left, up, d, o], axis=1), m[:3], atol=1e-6)
    np.testing.assert_allclose(look_at_matrix(**LOOK_AT), m, atol=1e-6)
    frame = np.stack([left, up, d])
    np.testing.assert_allclose(frame @ frame.T, np.eye(3), atol=1e-15)
    np.testing.assert_allclose(np.cross(left, up), d, atol=1e-15)  # right-handed (left, up, dir)


@pytest.mark.parametrize("film", FILMS)
@pytest.mark.parametrize("fov_axis", FOV_AXES)
def test_fov_axis_resolves_like_mitsuba(mitsuba_scalar, film, fov_axis):
    """Mitsuba stores the resolved horizontal field of view as ``x_fov``."""
    W, H = film
    camera = Camera.look_at((0, 0, 0), (0, 0, 1), fov=40.0, fov_axis=fov_axis, width=W, height=H)
    x_fov = mi.traverse(_sensor(np.eye(4), 40.0, fov_axis, W, H))["x_fov"]
    x_fov = float(np.ravel(np.array(x_fov))[0])
    assert math.tan(math.radians(x_fov) / 2) == pytest.approx(camera.tan_half_fov_x, rel=1e-6)


@pytest.mark.parametrize("film", FILMS)
def test_project_inverts_rays(film):
    W, H = film
    camera = Camera.from_to_world(TO_WORLD, fov=60.0, fov_axis="smaller", width=W, height=H)
    origin, dirs = camera.rays()
    t = np.random.default_rng(0).uniform(0.5, 20.0, size=(H, W, 1))
    points = origin + t * dirs
    pixel, depth = camera.project(points)
    jj, ii = np.meshgrid(np.arange(W) + 0.5, np.arange(H) + 0.5)
    np.testing.assert_allclose(pixel, np.stack([jj, ii], axis=-1), atol=1e-10)
    np.testing.assert_allclose(depth, t[..., 0] * (dirs @ np.asarray(camera.direction)), rtol=1e-13)
    # The film corners are the ends of the field of view.
    t_x = camera.tan_half_fov_x
    corner = np.asarray(camera.origin) + t_x * np.asarray(camera.left) + t_x / camera.aspect * np.asarray(camera.up) + np.asarray(camera.direction)
    np.testing.assert_allclose(camera.project(corner)[0], (0.0, 0.0), atol=1e-12)


def test_rays_of_some_pixels_are_the_whole_films_at_those_pixels():
    """``rays(pixels=)`` (the default render's edge pixels): each pixel's direction, to the bit, in the indices' shape."""
    camera = Camera.from_to_world(TO_WORLD, fov=60.0, fov_axis="smaller", width=12, height=5)
    _, dirs = camera.rays()
    idx = np.array([[0, 11, 12], [59, 30, 30]])
    _, some = camera.rays(pixels=idx)
    assert some.shape == (2, 3, 3)
    np.testing.assert_array_equal(some, dirs.reshape(-1, 3)[idx])
    # pixel 11 is the top right corner: the ray through the film's top-right pixel centre
    pixel, _ = camera.project(camera.origin + some[0, 1])
    np.testing.assert_allclose(pixel, (11.5, 0.5), atol=1e-10)


@pytest.mark.parametrize("factor", [2, 3])
def test_with_film_supersamples_the_same_view(factor):
    """An s W x s H film has its pixel centres on the s x s sub-pixel grid of the original."""
    camera = Camera.look_at(**LOOK_AT, fov=45.0, fov_axis="y", width=7, height=4)
    fine = camera.with_film(factor * 7, factor * 4)
    assert fine.tan_half_fov_x == pytest.approx(camera.tan_half_fov_x, rel=1e-14)
    origin, dirs = fine.rays()
    pixel, _ = camera.project(origin + dirs)
    jj, ii = np.meshgrid(np.arange(factor * 7) + 0.5, np.arange(factor * 4) + 0.5)
    np.testing.assert_allclose(pixel, np.stack([jj, ii], axis=-1) / factor, atol=1e-10)


def test_with_film_keeps_the_horizontal_fov_on_another_aspect(mitsuba_scalar):
    camera = Camera.from_to_world(TO_WORLD, fov=30.0, fov_axis="y", width=12, height=5)
    other = camera.with_film(6, 9)
    assert other.tan_half_fov_x == pytest.approx(camera.tan_half_fov_x, rel=1e-14)
    fov_x = 2 * math.degrees(math.atan(camera.tan_half_fov_x))
    _assert_rays_match(other, _sensor(TO_WORLD, fov_x, "x", 6, 9))


def _inside_convex(points, polygon):
    """Whether each point (..., 2) is strictly inside the convex polygon (k, 2), either winding."""
    edges = np.roll(polygon, -1, axis=0) - polygon
    rel = points[..., None, :] - polygon
    cross = edges[:, 0] * rel[..., 1] - edges[:, 1] * rel[..., 0]
    return np.all(cross > 0, axis=-1) | np.all(cross < 0, axis=-1)


def test_mitsuba_render_of_an_emissive_rectangle_lands_where_project_says(mitsuba_scalar):
    """Render a small emissive rectangle (radiance 1) with a box filter: pixels whose
    whole footprint lies inside the projected rectangle are exactly 1, pixels entirely
    outside are exactly 0, and the image sum is the projected area in pixels
    (Monte Carlo noise at the boundary pixels only: ~60 pixels x 64 spp gives a
    standard deviation of about 0.5 pixel^2, so a 2 pixel^2 tolerance)."""
    W, H = 40, 30
    rect_to_world = translate((0.3, -0.2, 0.0)) @ rotate((0.0, 0.0, 1.0), 20.0) @ scale((0.5, 0.3, 1.0))
    cam_to_world = look_at_matrix((0.5, 0.4, 4.0), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": "direct"},
            "sensor": {
                "type": "perspective",
                "fov": 30.0,
                "to_world": mi.ScalarTransform4f(cam_to_world.tolist()),
                "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"}},
                "sampler": {"type": "independent", "sample_count": 64},
            },
            "rect": {
                "type": "rectangle",
                "to_world": mi.ScalarTransform4f(rect_to_world.tolist()),
                "emitter": {"type": "area", "radiance": {"type": "rgb", "value": 1.0}},
            },
        }
    )
    image = np.array(mi.render(scene, seed=1))[..., 0]
    camera = Camera.from_to_world(cam_to_world, fov=30.0, width=W, height=H)
    quad, depth = camera.project(rectangle(rect_to_world).vertices)
    assert np.all(depth > 0)
    jj, ii = np.meshgrid(np.arange(W), np.arange(H))
    corners = np.stack([np.stack([jj + dx, ii + dy], axis=-1) for dx in (0, 1) for dy in (0, 1)])  # (4, H, W, 2)
    inside = _inside_convex(corners, quad)
    full, empty = inside.all(axis=0), ~inside.any(axis=0)
    assert full.sum() > 100
    np.testing.assert_allclose(image[full], 1.0, atol=1e-5)
    np.testing.assert_array_equal(image[empty & ~_touches(quad, W, H)], 0.0)
    x, y = quad[:, 0], quad[:, 1]
    area = 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))
    assert image.sum() == pytest.approx(area, abs=2.0)


def _touches(quad, W, H):
    """Pixels containing a vertex of the quad (its corners can poke into a pixel
    whose four corners are all outside)."""
    out = np.zeros((H, W), bool)
    for x, y in quad:
        if 0 <= x < W and 0 <= y < H:
            out[int(y), int(x)] = True
    return out


@pytest.mark.parametrize(
    "call,match",
    [
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 1), fov_axis="diagonal"), "fov_axis must be one of"),
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 1), fov=0.0), r"fov must be in \(0, 180\)"),
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 1), fov=180.0), r"fov must be in \(0, 180\)"),
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 1), width=0), "film's width must be an integer >= 1, got 0"),
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 1), height=2.5), "film's height must be an integer >= 1, got 2.5"),
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 1), width=True), "film's width must be an integer >= 1, got True"),
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 0)), "zero or non-finite vector"),
        (lambda: Camera.look_at((0, 0, 0), (0, 2, 0), up=(0, 1, 0)), "parallel"),
        (lambda: Camera.from_to_world(np.eye(3)), "expected a 4x4 matrix"),
        (lambda: Camera.from_to_world(np.diag([2.0, 2.0, 2.0, 1.0])), "orthonormal"),  # Mitsuba refuses scale too
        (lambda: Camera((0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, float("nan"))), "finite"),
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 1), width=4, height=2).rays(pixels=[0, 8]),
         r"Camera.rays: pixels must be integer flat indices from 0 to 7"),
        (lambda: Camera.look_at((0, 0, 0), (0, 0, 1), width=4, height=2).rays(pixels=[0.5]), "integer flat indices"),
    ],
)
def test_bad_input_raises_value_error(call, match):
    with pytest.raises(ValueError, match=match):
        call()
