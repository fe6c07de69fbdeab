"""Shadow rays against analytic geometry: hard shadows of a tessellated sphere against the
exact sphere's, soft shadows of a square occluder against a brute-force integral with
exact ray/square tests (and Howell's closed form), no acne at grazing light, no leak at
contact, the brute-force ray caster against an independent numpy test, the convexity
rule behind the ``shadows`` effect, and shadowed images against sums of unshadowed ones."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade import geometry
from diffshade.visibility import _backends, _jax_rays
from diffshade.visibility import JaxBackend, MitsubaBackend, ray_backend
from diffshade.shading.illumination import local_illumination
from diffshade.scene import mesh_is_convex
from diffshade.shading import shading_points
from diffshade.visibility import scene_geometry, shadow_visibility
from helpers import all_finite

FLOOR_Y = -1.0


def floor_mesh(half=2.5, resolution=16):
    to_world = geometry.translate((0.0, FLOOR_Y, 0.0)) @ geometry.rotate((1, 0, 0), -90.0) @ geometry.scale(half)
    return geometry.rectangle(to_world, resolution)


# ---------------------------------------------------------------------------
# Analytic references (numpy)
# ---------------------------------------------------------------------------
def segment_distance(x, y, c):
    """Distance from the point ``c`` to each segment ``[x_i, y_i]`` (y may be (3,) or (N, 3))."""
    d = y - x
    t = np.clip(np.sum((c - x) * d, axis=-1) / np.sum(d * d, axis=-1), 0.0, 1.0)
    return np.linalg.norm(x + t[:, None] * d - c, axis=-1)


def ray_distance(x, l, c):
    """Distance from ``c`` to each ray ``x_i + t l``, t >= 0."""
    t = np.clip((c - x) @ l, 0.0, None)
    return np.linalg.norm(x + t[:, None] * l - c, axis=-1)


def inradius(mesh, c):
    """Smallest distance from ``c`` to a face plane: the mesh contains the ball of this radius."""
    tri = mesh.vertices[mesh.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return float(np.min(np.abs(np.sum((tri[:, 0] - c) * n, axis=1))))


# ---------------------------------------------------------------------------
# Hard shadows: tessellated sphere vs the exact sphere
# ---------------------------------------------------------------------------
CENTRE, RADIUS = np.array([0.0, -0.1, 0.0]), 0.6


def sphere_on_floor_scene(lights, width=48, height=48, level=3):
    ball = geometry.icosphere(center=CENTRE, radius=RADIUS, level=level)
    cam = ds.Camera.look_at((0.0, 2.5, 4.0), (0.0, -0.8, 0.0), fov=55.0, width=width, height=height)
    shapes = [ds.Shape(ball, ds.Phong(kd=0.6, ks=0.3, n=20.0), name="ball"), ds.Shape(floor_mesh(), ds.lambertian(0.5), name="floor")]
    return ds.Scene(cam, shapes, lights, ds.AmbientLight(0.05))


def floor_points(renderer, shading):
    """The floor's shading points under ``shading`` and their visibility entries (light 0)."""
    vis = np.asarray(renderer.visibility[0])
    g, geo = renderer.gbuffer, renderer.geometry
    if shading == "phong":
        keep = (np.asarray(g.front) & (np.asarray(g.material_id) == 1)).reshape(-1)
        return np.asarray(g.position).reshape(-1, 3)[keep], vis[keep]
    if shading == "gouraud":
        keep = np.asarray(geo.vertex_material) == 1
        return np.asarray(geo.vertices)[keep], vis[keep]
    keep = np.asarray(geo.face_material) == 1
    return np.asarray(geo.face_centroids)[keep], vis[keep]


@pytest.mark.parametrize("kind", ["point", "directional"])
def test_hard_shadow_of_a_sphere_matches_the_exact_sphere(kind):
    # A floor point is in the exact sphere's shadow iff its segment to the light (its ray, for a
    # directional light) passes within RADIUS of the centre. The level-3 icosphere lies between
    # the balls of radius r_in (its inradius, 0.9955 R) and R, so only points whose distance is
    # in [r_in, R] may go either way; the ray's offset off the floor (~3.5e-4) moves the
    # distance by less than 1e-3, which widens that band on each side.
    light_pos, light_dir = np.array([0.8, 2.5, 0.5]), np.array([-0.4, -1.0, -0.3])
    light = ds.PointLight(light_pos, 10.0) if kind == "point" else ds.DirectionalLight(light_dir, 1.0)
    scene = sphere_on_floor_scene([light])
    assert "shadows" in scene.effects
    renderer = ds.prepare(scene)
    r_in = inradius(scene.shapes[0].mesh, CENTRE)
    assert 0.98 * RADIUS < r_in < RADIUS
    for shading in ("phong", "gouraud", "flat"):
        rend = renderer if shading == "phong" else renderer.with_shading(shading)
        x, vis = floor_points(rend, shading)
        if kind == "point":
            dist = segment_distance(x, light_pos, CENTRE)
        else:
            dist = ray_distance(x, -light_dir / np.linalg.norm(light_dir), CENTRE)
        sure_shadow, sure_lit = dist < r_in - 1e-3, dist > RADIUS + 1e-3
        assert sure_shadow.sum() >= 5 and sure_lit.sum() >= 50, (shading, sure_shadow.sum(), sure_lit.sum())
        assert np.all(vis[sure_shadow] == 0.0), shading
        assert np.all(vis[sure_lit] == 1.0), shading
        assert set(np.unique(vis)) <= {0.0, 1.0}


def test_shadowed_image_is_the_sum_of_visible_lights():
    # Light transport is linear in the lights: with shadows, each pixel is the ambient term plus,
    # per light, its visibility there times the image that light alone makes without shadows.
    lights = [
        ds.PointLight((0.8, 2.5, 0.5), 10.0),
        ds.DirectionalLight((0.5, -1.0, -0.2), 0.6),
        ds.SpotLight((-1.5, 2.0, 1.0), (1.5, -3.0, -1.0), 15.0, cutoff_angle=35.0),
    ]
    scene = sphere_on_floor_scene(lights, width=32, height=32, level=2)
    renderer = ds.prepare(scene)
    shadowed = np.asarray(renderer(scene.params))
    lean = scene.effects - {"shadows"}
    ambient_only = ds.Scene(scene.camera, scene.shapes, [], scene.ambient)
    expected = np.asarray(ds.prepare(ambient_only)(ambient_only.params))
    vis = [np.asarray(v).reshape(32, 32) for v in renderer.visibility]
    for k, light in enumerate(lights):
        alone = ds.Scene(scene.camera, scene.shapes, [light], None)
        expected = expected + vis[k][..., None] * np.asarray(ds.prepare(alone, effects=lean - {"ambient"})(alone.params))
    assert all(float(v.min()) == 0.0 for v in vis)  # every light casts a shadow somewhere
    np.testing.assert_allclose(shadowed, expected, rtol=1e-12, atol=1e-15)
    # and where every light is visible the image is the unshadowed one
    lit = np.all([v == 1.0 for v in vis], axis=0)
    no_shadows = np.asarray(ds.prepare(scene, effects=lean)(scene.params))
    np.testing.assert_allclose(shadowed[lit], no_shadows[lit], rtol=1e-13, atol=1e-16)
    assert np.any(shadowed[~lit] < no_shadows[~lit] - 1e-6)


# ---------------------------------------------------------------------------
# Soft shadows: square light, square occluder
# ---------------------------------------------------------------------------
# z up: a 1 x 1 light at z = 2 facing down, a 0.8 x 0.8 occluder at z = 1, floor points at z = 0.
# Seen from a floor point p, the occluder covers the light-plane rectangle 2 q - p (q on the
# occluder), so the visible part of the light is known exactly.
LIGHT_TO_WORLD = geometry.translate((0.0, 0.0, 2.0)) @ geometry.rotate((1, 0, 0), 180.0) @ geometry.scale(0.5)
OCCLUDER_HALF = 0.4


def howell_rectangle(x0, x1, y0, y1, c):
    """pi x the form factor from a floor element at the origin (normal +z) to the parallel
    rectangle [x0, x1] x [y0, y1] at height c: Howell's corner formula, superposed."""

    def corner(X, Y):
        A, B = abs(X) / c, abs(Y) / c
        f = A / np.sqrt(1 + A * A) * np.arctan(B / np.sqrt(1 + A * A)) + B / np.sqrt(1 + B * B) * np.arctan(A / np.sqrt(1 + B * B))
        return np.sign(X) * np.sign(Y) * f / (2 * np.pi)

    return np.pi * (corner(x1, y1) - corner(x0, y1) - corner(x1, y0) + corner(x0, y0))


def visible_integral_closed_form(p):
    """integral over the unblocked light of cos cos' / r^2, from Howell's formula."""
    px, py = p[0], p[1]
    full = howell_rectangle(-0.5 - px, 0.5 - px, -0.5 - py, 0.5 - py, 2.0)
    x0, x1 = max(-0.5, -2 * OCCLUDER_HALF - px), min(0.5, 2 * OCCLUDER_HALF - px)
    y0, y1 = max(-0.5, -2 * OCCLUDER_HALF - py), min(0.5, 2 * OCCLUDER_HALF - py)
    blocked = howell_rectangle(x0 - px, x1 - px, y0 - py, y1 - py, 2.0) if (x1 > x0 and y1 > y0) else 0.0
    return full - blocked


def visible_integral_brute_force(p, k=2000):
    """The same integral by a k x k midpoint grid over the light, each sample tested exactly
    against the occluder square (the segment meets z = 1 at its midpoint)."""
    t = -0.5 + (np.arange(k) + 0.5) / k
    y = np.stack(np.meshgrid(t, t, indexing="ij"), -1).reshape(-1, 2)
    q = 0.5 * (y + p[:2])
    free = ~((np.abs(q[:, 0]) <= OCCLUDER_HALF) & (np.abs(q[:, 1]) <= OCCLUDER_HALF))
    r2 = np.sum((y - p[:2]) ** 2, axis=1) + 4.0
    return float(np.sum(free * 4.0 / r2**2) / k**2)  # cos = cos' = 2 / r


def sampled_integral(p, samples):
    light = ds.AreaLight.from_to_world(LIGHT_TO_WORLD, intensity=1.0, samples=samples)
    occluder = geometry.rectangle(geometry.translate((0.0, 0.0, 1.0)) @ geometry.scale(OCCLUDER_HALF))
    # the emitter's own rectangle is in the scene too (as in Mitsuba): the samples lie on it, and
    # the rays stopping short of them (SHADOW_TMAX_SHRINK) must not be blocked by it
    emitter = geometry.rectangle(LIGHT_TO_WORLD)
    geo = scene_geometry([ds.Shape(occluder, ds.lambertian(0.5)), ds.Shape(emitter, ds.lambertian(0.5))])
    n = np.array([0.0, 0.0, 1.0])
    (vis,) = shadow_visibility(np.asarray(p)[None], n[None], (light,), geo, backend="jax")
    effects = frozenset({"diffuse", "area", "shadows"})
    eye = jnp.array([0.0, 0.0, 5.0])
    _, d, _ = local_illumination(jnp.asarray(p), jnp.asarray(n), eye, ds.Phong(kd=1.0), (light,), None, None, effects, (jnp.asarray(vis[0]),))
    return float(d[0]) * np.pi, light, vis[0]


@pytest.mark.parametrize(
    "p", [(0.0, 0.1, 0.0), (0.9, 0.1, 0.0), (0.7, -0.6, 0.0)], ids=["umbra", "penumbra", "penumbra_corner"]
)
def test_soft_shadow_against_brute_force(p):
    p = np.asarray(p, dtype=np.float64)
    ref = visible_integral_brute_force(p)
    # the brute force itself: its grid is aligned with every shadow edge here (multiples of
    # 0.05), so its error is the smooth midpoint error, C h^2: measured 1.2e-8 relative at k = 2000
    assert ref == pytest.approx(visible_integral_closed_form(p), rel=1e-7, abs=1e-12)
    # 20 x 20 samples: the projected occluder's edges (x = -0.1, 0.1; y = -0.2) fall on cell
    # boundaries, so visibility is constant on every cell and only the smooth midpoint error
    # remains, as for the unoccluded light (measured 0.9e-4 to 1.8e-4 relative at k = 20 over
    # these floor points): 1e-3.
    got, _, vis = sampled_integral(p, 400)
    if p[0] == 0.0:
        assert ref == 0.0 and got == 0.0 and np.all(vis == 0.0)  # the umbra: the light is hidden
    else:
        assert 0.0 < vis.mean() < 1.0
        assert got == pytest.approx(ref, rel=1e-3)


def test_soft_shadow_misaligned_edge_within_the_cut_cell_bound():
    # An edge that cuts through cells (x = 0.42 with cells 0.05 wide): the midpoint rule counts
    # each cut cell as wholly lit or wholly shadowed, so the error is at most the weight of the
    # cells the edge cuts (each cell's integrand at its centre times its area, with 5 % for the
    # integrand's variation across a cell), plus the smooth error (1e-3 relative, see above).
    # Measured: 25 % of the thin visible strip's value, within that bound.
    p = np.array([0.38, 0.1, 0.0])
    ref = visible_integral_brute_force(p, k=2400)
    got, light, _ = sampled_integral(p, 400)
    y = np.asarray(light.sample_points())
    edge_x = 2 * OCCLUDER_HALF - p[0]  # 0.42
    cut = np.abs(y[:, 0] - edge_x) < 0.5 / 20
    weight = 4.0 / (np.sum((y[:, :2] - p[:2]) ** 2, axis=1) + 4.0) ** 2 / 400
    bound = 1.05 * weight[cut].sum() + 1e-3 * ref
    assert cut.sum() == 20
    assert abs(got - ref) <= bound, (got, ref, bound)
    assert abs(got - ref) > 1e-3 * ref  # the edge error is really there: the bound is what holds it


# ---------------------------------------------------------------------------
# No acne, no leaks, lights at the surface
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("height", [0.05, 0.2, 1.0])
def test_no_acne_on_a_plane_at_grazing_light(height):
    # A floor and a sphere far behind the camera (so "shadows" is on but nothing lies between
    # the floor and the light): no floor point that faces the light may be shadowed.
    light = ds.PointLight((6.0, FLOOR_Y + height, 0.3), 50.0)
    far_ball = ds.Shape(geometry.icosphere(center=(0.0, 3.0, 30.0), radius=1.0, level=1), ds.lambertian(0.5))
    cam = ds.Camera.look_at((0.0, 2.0, 5.0), (0.0, FLOOR_Y, 0.0), fov=50.0, width=32, height=32)
    scene = ds.Scene(cam, [ds.Shape(floor_mesh(resolution=8), ds.lambertian(0.5)), far_ball], [light])
    renderer = ds.prepare(scene)
    for shading in ("phong", "gouraud", "flat"):
        rend = renderer if shading == "phong" else renderer.with_shading(shading)
        at = shading_points(shading, rend.gbuffer, rend.geometry)
        x, keep = np.asarray(at.points), np.asarray(at.mask) & (np.asarray(at.material_ids) == 0)
        l = np.asarray(light.position) - x
        cos = l[:, 1] / np.linalg.norm(l, axis=1)
        faces_light = keep & (cos > 0.01)
        assert faces_light.sum() > 20 or height == 0.05
        vis = np.asarray(rend.visibility[0])
        assert np.all(vis[keep & (cos > 0.0)] == 1.0), (shading, height)


def test_no_acne_on_a_tessellated_sphere_at_grazing_light():
    # A convex mesh cannot shadow a point whose face looks at the light (N_g . L > 0.01), however
    # grazing. Where the face looks away but the interpolated normal still sees the light
    # (N_g . L < 0 < N_s . L, the terminator band of a coarse mesh), the ray leaves through the
    # back of the face into the closed mesh and must be blocked: the mesh's own shadow.
    light_dir = np.array([-1.0, -0.05, -0.3])
    scene = sphere_on_floor_scene([ds.DirectionalLight(light_dir, 1.0)], width=64, height=64, level=1)
    renderer = ds.prepare(scene)
    g = renderer.gbuffer
    on_ball = (np.asarray(g.front) & (np.asarray(g.material_id) == 0)).reshape(-1)
    l = -light_dir / np.linalg.norm(light_dir)
    cos_g = np.asarray(g.geometric_normal).reshape(-1, 3) @ l
    cos_s = np.asarray(g.shading_normal).reshape(-1, 3) @ l
    vis = np.asarray(renderer.visibility[0])
    lit_faces = on_ball & (cos_g > 0.01)
    band = on_ball & (cos_g < -0.01) & (cos_s > 0.0)
    assert lit_faces.sum() > 100 and band.sum() > 5
    assert np.all(vis[lit_faces] == 1.0)
    assert np.all(vis[band] == 0.0)


def test_no_light_leaks_at_contact():
    # A box standing on the floor (its bottom face in the floor's plane), lit from low on +x.
    # Analytic reference: the segment to the light meets the box (slab test). Points where it
    # passes through the box shrunk by 1e-3 must be shadowed, points where it misses the box
    # grown by 1e-3 lit -- including the floor under the box and right at its foot.
    lo, hi = np.array([-0.5, FLOOR_Y, -0.5]), np.array([0.5, FLOOR_Y + 1.0, 0.5])
    box = geometry.box(geometry.translate((lo + hi) / 2) @ geometry.scale((hi - lo) / 2))
    light_pos = np.array([4.0, FLOOR_Y + 0.5, 0.2])
    geo = scene_geometry([ds.Shape(box, ds.lambertian(0.5)), ds.Shape(floor_mesh(), ds.lambertian(0.5))])
    s = np.concatenate([np.linspace(-1.2, 1.2, 49), [-0.5 - 1e-5, -0.5 + 1e-5, 0.5 - 1e-5, 0.5 + 1e-5]])
    X, Z = np.meshgrid(s, s, indexing="ij")
    x = np.stack([X.ravel(), np.full(X.size, FLOOR_Y), Z.ravel()], -1)
    up = np.tile([0.0, 1.0, 0.0], (x.shape[0], 1))
    (vis,) = shadow_visibility(x, up, (ds.PointLight(light_pos, 1.0),), geo, backend="jax")

    def hits(box_lo, box_hi):
        d = light_pos - x
        with np.errstate(divide="ignore", invalid="ignore"):
            t0, t1 = (box_lo - x) / d, (box_hi - x) / d
        near = np.nanmax(np.where(d != 0, np.minimum(t0, t1), -np.inf), axis=1)
        far = np.nanmin(np.where(d != 0, np.maximum(t0, t1), np.inf), axis=1)
        inside = np.all((d != 0) | ((x >= box_lo) & (x <= box_hi)), axis=1)
        return inside & (near < far) & (far > 0.0) & (near < 1.0)

    surely_blocked = hits(lo + 1e-3, hi - 1e-3) | np.all((x[:, [0, 2]] > lo[[0, 2]]) & (x[:, [0, 2]] < hi[[0, 2]]), axis=1)
    surely_free = ~hits(lo - 1e-3, hi + 1e-3)
    under = np.all(np.abs(x[:, [0, 2]]) < 0.5, axis=1)
    at_foot = (np.abs(x[:, 0] + 0.5 + 1e-5) < 1e-9) & (np.abs(x[:, 2]) < 0.4)  # just outside, shadow side
    assert under.sum() > 100 and at_foot.sum() >= 10 and surely_free.sum() > 500
    assert np.all(vis[surely_blocked] == 0.0)
    assert np.all(vis[under] == 0.0) and np.all(vis[at_foot] == 0.0)
    assert np.all(vis[surely_free] == 1.0)


def test_light_exactly_on_the_surface_is_finite():
    # A point light lying on the floor, on one of its vertices (the grid is 5/16 = 0.3125 wide):
    # floor points see it at N.L = 0 (no ray needed), that vertex at distance 0. Values and
    # gradients stay finite per pixel and per vertex.
    scene = sphere_on_floor_scene([ds.PointLight((0.9375, FLOOR_Y, 0.3125), 5.0)], width=24, height=24, level=1)
    assert "shadows" in scene.effects
    assert np.min(np.linalg.norm(scene.shapes[1].mesh.vertices - [0.9375, FLOOR_Y, 0.3125], axis=1)) < 1e-12
    renderer = ds.prepare(scene)
    for shading in ("phong", "gouraud"):
        rend = renderer if shading == "phong" else renderer.with_shading(shading)
        assert all(np.all(np.isfinite(np.asarray(v))) for v in rend.visibility)
        assert all_finite(rend(scene.params))
        assert all_finite(jax.grad(lambda p: rend(p).sum())(scene.params))


# ---------------------------------------------------------------------------
# The brute-force ray caster against an independent test
# ---------------------------------------------------------------------------
def test_occluded_against_numpy_plane_test():
    # Reference: intersect each ray with each triangle's plane, then test the point against the
    # three edges by signed areas (a different algorithm from Moller-Trumbore). Rays within 1e-7
    # of an edge, of t = 0 or of t = tmax are left out (either answer is right there). Sizes
    # exceed one ray block and one triangle chunk, to exercise the padding.
    rng = np.random.default_rng(3)
    n_rays, n_tri = _jax_rays.RAY_BLOCK + 937, _jax_rays.TRIANGLE_CHUNK * 2 + 77
    centres = rng.uniform(-2, 2, size=(n_tri, 1, 3))
    tri = centres + rng.normal(scale=0.25, size=(n_tri, 3, 3))
    vertices, faces = tri.reshape(-1, 3), np.arange(3 * n_tri).reshape(-1, 3)
    o = rng.uniform(-3, 3, size=(n_rays, 3))
    d = rng.normal(size=(n_rays, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    tmax = rng.uniform(0.5, 4.0, size=n_rays)
    tmax[:50] = np.inf
    got = JaxBackend(vertices, faces).occluded(o, d, tmax)

    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    n = np.cross(b - a, c - a)
    denom = d @ n.T  # (R, T)
    t = np.einsum("tc,tc->t", a, n)[None, :] - o @ n.T
    t = t / np.where(denom == 0, np.nan, denom)
    q = o[:, None, :] + t[..., None] * d[:, None, :]
    nn = np.sum(n * n, axis=1)
    w = [np.einsum("rtc,tc->rt", np.cross(e1 - q, e2 - q), n) / nn for e1, e2 in ((b, c), (c, a), (a, b))]
    margin = 1e-7
    inside = (w[0] > margin) & (w[1] > margin) & (w[2] > margin)
    outside = (w[0] < -margin) | (w[1] < -margin) | (w[2] < -margin)
    in_range = (t > margin) & (t < tmax[:, None] - margin)
    out_range = (t < -margin) | (t > tmax[:, None] + margin) | np.isnan(t)
    hit = np.any(inside & in_range, axis=1)
    clear = np.all(outside | out_range, axis=1)
    assert hit.sum() > 100 and clear.sum() > 100
    assert np.all(got[hit]) and not np.any(got[clear])
    assert (hit | clear).mean() > 0.99


def test_lights_answer_their_own_shadow_targets():
    # each light's ShadowTargets against its definition: the unit vector towards a
    # directional light, the position of point and spot lights, the cell centres of an
    # area light (closed form for a 2 x 2 grid on a square) and its one-sided plane
    t = ds.DirectionalLight((1.0, -2.0, 2.0)).shadow_targets()
    assert t.at_infinity and not t.sampled and t.plane is None
    np.testing.assert_allclose(t.targets, [[-1.0 / 3.0, 2.0 / 3.0, -2.0 / 3.0]], rtol=1e-15)
    for light in (ds.PointLight((1.0, 2.0, 3.0)), ds.SpotLight((1.0, 2.0, 3.0), direction=(0.0, 0.0, -1.0))):
        t = light.shadow_targets()
        assert not t.at_infinity and not t.sampled
        np.testing.assert_array_equal(t.targets, [[1.0, 2.0, 3.0]])
        assert t.reaches(np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 9.0]])).all()
    # (v1 - v0) x (v3 - v0) = (0, 2, 0) x (2, 0, 0): the square at z = 2 emits towards -z
    square = np.array([[-1.0, -1.0, 2.0], [-1.0, 1.0, 2.0], [1.0, 1.0, 2.0], [1.0, -1.0, 2.0]])
    t = ds.AreaLight(square, samples=4).shadow_targets()
    assert t.sampled and not t.at_infinity
    np.testing.assert_allclose(t.targets, [[-0.5, -0.5, 2.0], [0.5, -0.5, 2.0], [-0.5, 0.5, 2.0], [0.5, 0.5, 2.0]], atol=1e-15)
    assert t.reaches(np.array([[0.0, 0.0, 0.0], [3.0, 0.0, 2.0 - 1e-9], [0.0, 0.0, 2.0], [0.0, 0.0, 3.0]])).tolist() == [
        True, True, False, False
    ]

    class SilentLight(ds.scene.AbstractLight):
        intensity: jnp.ndarray

    with pytest.raises(TypeError, match="SilentLight does not say where its shadow rays go"):
        SilentLight(jnp.ones(3)).shadow_targets()


def test_shadow_backend_dispatch(monkeypatch):
    # "jax" and small "auto" queries get the JAX back-end; "mitsuba" and large "auto" queries the
    # Mitsuba one, whose occluded is counted here (a stand-in that reports nothing blocked).
    calls = []

    def fake_occluded(self, origins, directions, tmax):
        calls.append(len(origins))
        return np.zeros(len(origins), dtype=bool)

    monkeypatch.setattr(MitsubaBackend, "_occluded", fake_occluded)
    ray = (np.zeros((1, 3)), np.array([[0.0, 0.0, 1.0]]), np.ones(1))
    mesh = (np.eye(3), np.array([[0, 1, 2]]))
    limit = _backends.JAX_RAY_LIMIT
    assert type(ray_backend("jax", *mesh, work=1e12, query="occluded")) is JaxBackend
    assert type(ray_backend("auto", *mesh, work=limit, query="occluded")) is JaxBackend
    ray_backend("auto", *mesh, work=2 * limit, query="occluded").occluded(*ray)
    ray_backend("mitsuba", *mesh, work=1.0, query="occluded").occluded(*ray)
    assert calls == [1, 1]  # both went to the Mitsuba back-end
    calls.clear()
    scene = sphere_on_floor_scene([ds.PointLight((0.8, 2.5, 0.5), 10.0)], width=8, height=8, level=0)
    renderer = ds.prepare(scene, shadow_backend="mitsuba")
    # one ray per front pixel whose shading normal faces the light, all reported unblocked
    g = renderer.gbuffer
    to_light = np.array([0.8, 2.5, 0.5]) - np.asarray(g.position).reshape(-1, 3)
    facing = np.asarray(g.front).reshape(-1) & (np.sum(np.asarray(g.shading_normal).reshape(-1, 3) * to_light, axis=1) > 0)
    assert sum(calls) == int(facing.sum()) > 0
    assert np.all(np.asarray(renderer.visibility[0]) == 1.0)
    with pytest.raises(ValueError, match="shadow_backend='optix'"):
        ds.prepare(scene, shadow_backend="optix")
    with pytest.raises(ValueError, match="shadow back-end"):
        shadow_visibility(np.zeros((1, 3)), np.array([[0.0, 1.0, 0.0]]), (), renderer.geometry, backend="embree")


# ---------------------------------------------------------------------------
# Convexity and the "shadows" effect
# ---------------------------------------------------------------------------
def _two_boxes():
    a = geometry.box(geometry.translate((-2.0, 0.0, 0.0)))
    b = geometry.box(geometry.translate((2.0, 0.0, 0.0)))
    merged, _ = geometry.concatenate([a, b])
    return merged


def _l_shape():
    """A floor (y = 0, x in [0, 2]) and a wall (x = 0, facing +x) sharing the edge x = y = 0."""
    v = np.array([(0, 0, 0), (2, 0, 0), (2, 0, 1), (0, 0, 1), (0, 2, 0), (0, 2, 1)], dtype=float)
    f = np.array([(0, 3, 2), (0, 2, 1), (0, 4, 5), (0, 5, 3)])  # floor normal +y, wall normal +x
    return geometry.Mesh(v, f)


def _roof():
    """Two planes meeting at a ridge, bent away from their normals' side: convex."""
    v = np.array([(-1, 0, 0), (0, 1, 0), (1, 0, 0), (-1, 0, 1), (0, 1, 1), (1, 0, 1)], dtype=float)
    f = np.array([(0, 4, 1), (0, 3, 4), (1, 5, 2), (1, 4, 5)])
    return geometry.Mesh(v, f)


def _dented_sphere():
    m = geometry.icosphere(level=2)
    v = np.array(m.vertices)
    v[0] *= 0.8  # push one vertex inwards: a dimple
    return geometry.Mesh(v, m.faces)


@pytest.mark.parametrize(
    "mesh, convex",
    [
        (geometry.icosphere(level=0), True),
        (geometry.icosphere(level=3), True),
        (geometry.uv_sphere(rings=8, segments=16), True),
        (geometry.box(), True),
        (geometry.box(geometry.rotate((1, 2, 3), 37.0) @ geometry.scale((2.0, 0.5, 1.0))), True),
        (geometry.rectangle(), True),
        (geometry.rectangle(geometry.rotate((1, 0, 0), -90.0) @ geometry.scale(4.0), resolution=8), True),
        (_roof(), True),
        (_two_boxes(), False),
        (_l_shape(), False),
        (_dented_sphere(), False),
    ],
    ids=["ico0", "ico3", "uv", "box", "box_rotated", "rectangle", "floor", "roof", "two_boxes", "l_shape", "dent"],
)
def test_mesh_is_convex(mesh, convex):
    # Hand-classified meshes; the roof's outward normals make its two planes unable to see each other.
    assert mesh_is_convex(mesh.vertices, mesh.faces) is convex


def test_component_labels_match_scipy():
    # mesh_is_convex's one-piece test: its numpy connected components against scipy.sparse.csgraph
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    from diffshade.scene._scene import _component_labels

    rng = np.random.default_rng(0)
    graphs = [(int(rng.integers(1, 60)), int(rng.integers(0, 80))) for _ in range(200)]
    for n, m in graphs:
        a, b = rng.integers(0, n, m), rng.integers(0, n, m)
        label = _component_labels(n, a, b)
        count, ref = connected_components(coo_matrix((np.ones(m), (a, b)), shape=(n, n)), directed=False)
        assert np.unique(label).size == count
        assert all(np.unique(label[ref == c]).size == 1 for c in range(count))
    n = 5000  # a long shuffled path: one piece, the slowest case for label propagation
    order = rng.permutation(n)
    assert np.unique(_component_labels(n, order[:-1], order[1:])).size == 1


def test_roof_normals_point_away_from_each_other():
    # the reference classification of _roof: each face's normal points away from the other face
    m = _roof()
    tri = m.vertices[m.faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    assert n[0] @ np.array([-1.0, 1.0, 0.0]) > 0 and n[2] @ np.array([1.0, 1.0, 0.0]) > 0


def test_shadows_effect():
    cam = ds.Camera.look_at((0, 1, 4.0), (0, 0, 0), width=8, height=8)
    light = [ds.PointLight((2.0, 3.0, 2.0), 5.0)]
    mat = ds.lambertian(0.5)
    sphere = ds.Shape(geometry.icosphere(level=2), mat)
    floor = ds.Shape(floor_mesh(), mat)
    assert "shadows" not in ds.Scene(cam, [sphere], light).effects
    assert "shadows" in ds.Scene(cam, [sphere, floor], light).effects
    assert "shadows" in ds.Scene(cam, [ds.Shape(_l_shape(), mat)], light).effects
    assert "shadows" in ds.Scene(cam, [ds.Shape(_two_boxes(), mat)], light).effects
    assert "shadows" not in ds.Scene(cam, [sphere, floor]).effects  # no local light, nothing to shadow
    black = ds.Phong(kd=0.0, ka=0.5)
    dark = ds.Scene(cam, [ds.Shape(sphere.mesh, black), ds.Shape(floor.mesh, black)], light, ds.AmbientLight(1.0))
    assert "shadows" not in dark.effects  # no diffuse or specular term: a shadow would multiply zero
    assert "shadows" in ds.effects(dark, fitted=("kd",))


def test_diffuse_directional_convex_scene_traces_no_shadow_rays(monkeypatch):
    scene = ds.scenes.builtin("diffuse", width=16, height=16)
    assert scene.effects == frozenset({"diffuse"})

    def fail(*args, **kwargs):
        raise AssertionError("a shadow ray was traced")

    monkeypatch.setattr(JaxBackend, "_occluded", fail)
    monkeypatch.setattr(MitsubaBackend, "_occluded", fail)
    renderer = ds.prepare(scene)
    assert renderer.visibility is None and renderer.shadow_lights is None
    assert renderer.with_shading("gouraud").visibility is None
