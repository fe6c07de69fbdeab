"""Textures against independent references: Perlin's published hash and gradient rule, numpy rewrites of
Mitsuba 3's checkerboard and bitmap lookups, Mitsuba 3.9.1 itself, closed forms, and float64 finite differences.

Tolerances, and why:
- 1e-12 (float64) where the reference is the same arithmetic written another way (numpy bilinear
  weights, the checker rule, round trips): only rounding differs, ~1e-16 per operation.
- Mitsuba 3.9.1 in ``scalar_rgb`` computes in float32: 1e-5 absolute on texel values of order 1,
  1e-6 on uv in [0, 1].
- Gradients: float64 central differences with h = 1e-6 have truncation error ~h^2 f''' and rounding
  ~1e-16 / h = 1e-10, hence rel 1e-6 (atol 1e-8). Perlin's second derivatives (order 1) from central
  second differences with h = 1e-4: truncation ~h^2 f'''' / 12 ~ 1e-7, rounding ~1e-16 / h^2 = 1e-8,
  hence rel 1e-4 (atol 1e-6).
- Compiling, not running, is what these tests spend their time on, so the calls share a few shapes
  (N points, 4 x 5 and 8 x 8 textures) and every transformed function is jitted whole.
"""

from __future__ import annotations

import math

import jax
import equinox as eqx
import jax.numpy as jnp
import numpy as np
import pytest

from diffshade import textures as tx
from helpers import all_finite, central_difference

RNG = np.random.default_rng(20240607)


# --------------------------------------------------------------------------- Perlin noise


def _perlin_hash(corner, seed):
    """Perlin's hash ``P[(P[(P[i] + j) % 256] + k) % 256]`` with the documented table (numpy)."""
    perm = np.random.default_rng(seed).permutation(256)
    h = perm[int(corner[0]) % 256]
    for c in corner[1:]:
        h = perm[(h + int(c)) % 256]
    return h


def _perlin_gradient_3d(h):
    """The gradient Perlin's 2002 ``grad(hash, x, y, z)`` takes: his bit tests, written out."""
    h &= 15
    g = np.zeros(3)
    u = 0 if h < 8 else 1
    v = 1 if h < 4 else (0 if h in (12, 14) else 2)
    g[u] += -1.0 if h & 1 else 1.0
    g[v] += -1.0 if h & 2 else 1.0
    return g


_GRADIENTS_2D = [(1, 1), (-1, 1), (1, -1), (-1, -1), (1, 0), (-1, 0), (0, 1), (0, -1)]


# One batch size for every noise call (N points), so that each program compiles once per
# dimension and seed: compiling, not running, is what these tests spend their time on.
N = 12


def _perlin_grad(seed):
    return jax.jit(jax.vmap(jax.grad(lambda p: tx.perlin(p, seed))))


@pytest.mark.parametrize("dim", [2, 3])
def test_perlin_is_zero_on_the_lattice_with_the_hashed_gradient(dim):
    seed = 7
    points = RNG.integers(-300, 300, size=(N, dim)).astype(np.float64)
    assert np.array_equal(np.asarray(tx.perlin(points, 0)), np.zeros(N))
    assert np.array_equal(np.asarray(tx.perlin(points, seed)), np.zeros(N))
    grad = _perlin_grad(seed)
    for p, g in zip(points, np.asarray(grad(points))):
        h = _perlin_hash(p, seed)
        expected = _perlin_gradient_3d(h) if dim == 3 else np.array(_GRADIENTS_2D[h % 8], float)
        np.testing.assert_array_equal(g, expected)
    # elsewhere the gradient is the true one (the points are independent: FD of the sum gives each)
    p = RNG.uniform(-5, 5, (N, dim))
    fd = central_difference(lambda q: jnp.sum(tx.perlin(q, seed)), p)
    np.testing.assert_allclose(grad(p), fd, rtol=1e-6, atol=1e-8)


@pytest.mark.parametrize("dim", [2, 3])
def test_perlin_is_c2_across_a_cell_face(dim):
    """Hessians on either side of the face x = 3 agree, and match value differences on each side.

    The quintic's ``fade'' = 0`` at 0 and 1 makes ``d2/dx2`` vanish on the face from both sides (the 1985
    cubic's jumps there by 12 times the ramps); the mixed and in-face second derivatives are what carry
    across, and they agree.
    """
    hess = jax.jit(jax.vmap(jax.hessian(lambda p: tx.perlin(p, 3))))
    e = np.eye(dim)[0]
    on_face = np.concatenate([np.full((2, 1), 3.0), RNG.uniform(-4, 4, (2, dim - 1))], axis=1)
    sides = np.array([-1.0, 1.0])
    H = np.asarray(hess(np.concatenate([on_face - 1e-9 * e, on_face + 1e-9 * e]))).reshape(2, 2, dim, dim)
    np.testing.assert_allclose(H[0], H[1], atol=1e-6)  # left and right of the face
    np.testing.assert_allclose(H[..., 0, 0], 0.0, atol=1e-6)
    assert np.abs(H).reshape(2, 2, -1).max(axis=-1).min() > 1e-2  # not trivially flat there
    # central second differences along y just left and right of the face: 2 face points x 2 sides x 3 steps
    h = 1e-4
    ey = np.eye(dim)[1]
    at = (on_face[:, None, :] + 1e-9 * sides[None, :, None] * e)[:, :, None, :] + h * np.arange(-1, 2)[:, None] * ey
    vals = np.asarray(tx.perlin(at.reshape(N, dim), 3)).reshape(2, 2, 3)
    fd = (vals[..., 2] - 2 * vals[..., 1] + vals[..., 0]) / h**2
    np.testing.assert_allclose(fd, H[..., 1, 1].T, rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_perlin_is_bounded_and_seeds_pick_the_table(dim):
    p = RNG.uniform(-50, 50, (20000, dim))
    n0 = np.asarray(tx.perlin(p, seed=0))
    assert np.abs(n0).max() <= 1.0 and np.abs(n0).max() > 0.6  # about [-1, 1], and not degenerate
    np.testing.assert_array_equal(n0, np.asarray(tx.perlin(p, seed=0)))
    assert np.mean(np.abs(n0 - np.asarray(tx.perlin(p, seed=1)))) > 0.1
    # every corner's hash goes mod 256: the noise has period 256 on each axis; jit changes nothing
    np.testing.assert_allclose(tx.perlin(p[:N] + 256.0, 0), n0[:N], atol=1e-9)
    np.testing.assert_allclose(jax.jit(tx.perlin)(p[:N]), n0[:N], rtol=1e-14, atol=1e-15)


def test_fbm_and_turbulence_closed_forms():
    p = RNG.uniform(-3, 3, (N, 3))
    n = lambda q: np.asarray(tx.perlin(q, 2))  # noqa: E731
    np.testing.assert_array_equal(tx.fbm(p, octaves=1, seed=2), n(p))
    np.testing.assert_array_equal(tx.turbulence(p, octaves=1, seed=2), np.abs(n(p)))
    for gain, lac in ((0.5, 2.0), (0.3, 1.7)):
        f3 = n(p) + gain * n(lac * p) + gain**2 * n(lac**2 * p)
        np.testing.assert_allclose(tx.fbm(p, 3, lac, gain, 2), f3, atol=1e-12)
        t3 = np.abs(n(p)) + gain * np.abs(n(lac * p)) + gain**2 * np.abs(n(lac**2 * p))
        np.testing.assert_allclose(tx.turbulence(p, 3, lac, gain, 2), t3, atol=1e-12)
    # d fbm / d gain = sum_k k gain^(k-1) noise(lac^k p), at gain = 0 too; d / d lacunarity and d / dp by FD
    grad = jax.jit(jax.vmap(jax.grad(lambda x, lac, g: tx.fbm(x, 3, lac, g, 2), argnums=(0, 1, 2)), in_axes=(0, None, None)))
    for gain in (0.4, 0.0):
        gp, dlac, dgain = grad(p, 1.7, gain)
        np.testing.assert_allclose(dgain, sum(k * gain ** (k - 1) * n(1.7**k * p) for k in (1, 2)), rtol=1e-10, atol=1e-15)
        total = lambda x, lac: float(jnp.sum(tx.fbm(x, 3, float(lac), gain, 2)))  # noqa: E731
        np.testing.assert_allclose(np.sum(dlac), central_difference(lambda lac: total(p, lac), 1.7), rtol=1e-6)
        np.testing.assert_allclose(gp, central_difference(lambda x: total(x, 1.7), p), rtol=1e-6, atol=1e-8)


def test_marble_and_wood_closed_forms_and_finite_gradients():
    p = RNG.uniform(-2, 2, (N, 3))
    n = np.asarray(tx.perlin(p, 2))
    np.testing.assert_allclose(tx.marble(p, 3.0, 2.0, octaves=1, seed=2), np.sin(3.0 * p[:, 0] + 2.0 * np.abs(n)), atol=1e-12)
    s = 5.0 * np.hypot(p[:, 0], p[:, 1]) + 0.7 * n
    np.testing.assert_allclose(tx.wood(p, 5.0, 0.7, seed=2), s - np.floor(s), atol=1e-12)
    # hard points: the origin and the axis (the norm), a lattice point (|noise| at 0), a ring edge
    p[:4] = [[0.0, 0.0, 0.0], [0.0, 0.0, 0.3], [1.0, 2.0, 3.0], [0.25, 0.0, 0.5]]
    # one program for all four: a NaN in any one would make the sum NaN
    every = lambda x, a: (tx.wood(x, 4.0, a, 3, seed=2) + tx.marble(x, 3.0, a, 3, seed=2)  # noqa: E731
                          + tx.turbulence(x, 3, seed=2) + tx.fbm(x, 3, seed=2))
    gp, ga = jax.jit(jax.vmap(jax.grad(every, argnums=(0, 1)), in_axes=(0, None)))(p, 2.0)
    assert all_finite((gp, ga)) and np.all(np.asarray(ga)[4:] != 0)


# --------------------------------------------------------------------------- procedural


def _mitsuba_checker(uv, c0, c1):
    """Mitsuba 3's checkerboard ``eval``, written out in numpy."""
    f = uv - np.floor(uv)
    mask = f > 0.5
    return np.where((mask[..., 0] == mask[..., 1])[..., None], c0, c1)


def test_checkerboard_is_mitsubas_rule():
    c0, c1 = np.array([0.9, 0.1, 0.2]), np.array([0.05, 0.6, 0.3])
    g = np.linspace(-1.5, 2.5, 33)  # includes the edges 0, 1/2, 1 exactly
    uv = np.stack(np.meshgrid(g, g), axis=-1)
    out = np.asarray(tx.checkerboard(uv, c0, c1))
    np.testing.assert_array_equal(out, _mitsuba_checker(uv, c0, c1))
    assert {tuple(x) for x in out.reshape(-1, 3)} == {tuple(c0), tuple(c1)}  # exactly two colours
    # scale and phase: the rule on scale uv + phase; Mitsuba's to_uv through transform_uv
    np.testing.assert_array_equal(tx.checkerboard(uv, c0, c1, scale=3.0, phase=(0.1, 0.3)),
                                  _mitsuba_checker(3.0 * uv + [0.1, 0.3], c0, c1))
    m = np.array([[2.0, 0.5, 0.1], [-0.3, 1.5, 0.2], [0.0, 0.0, 1.0]])
    moved = uv @ m[:2, :2].T + m[:2, 2]
    np.testing.assert_allclose(tx.transform_uv(uv, m), moved, atol=1e-14)
    moved = np.asarray(tx.transform_uv(uv, m))
    np.testing.assert_array_equal(tx.checkerboard(moved, c0, c1), _mitsuba_checker(moved, c0, c1))
    # defaults: Mitsuba's 0.4 and 0.2, scalar colours give (...)
    np.testing.assert_array_equal(tx.checkerboard(uv), _mitsuba_checker(uv, 0.4, 0.2)[..., 0])


def test_soft_checkerboard_and_stripes_give_phase_and_frequency_gradients():
    uv = jnp.asarray([[0.49, 0.2], [0.12, 0.51], [0.3, 0.3]])  # near an edge in u, in v, far from both
    jac = jax.jit(jax.jacobian(lambda ph, f: jnp.concatenate([
        tx.checkerboard(uv, 1.0, 0.0, phase=ph), tx.checkerboard(uv, 1.0, 0.0, phase=ph, smooth=0.05),
        tx.stripes(uv, 1.0, 0.0, frequency=f, smooth=0.05)]), argnums=(0, 1)))
    dph, df = (np.asarray(d) for d in jac(0.0, 1.0))
    assert np.array_equal(dph[:3], np.zeros(3))  # hard edges: nothing to follow
    assert np.all(np.isfinite(dph)) and abs(dph[3]) > 1 and abs(dph[4]) > 1 and dph[5] == 0
    fd = central_difference(lambda ph: tx.checkerboard(uv, 1.0, 0.0, phase=float(ph), smooth=0.05)[0], 0.0)
    np.testing.assert_allclose(dph[3], fd, rtol=1e-6)
    assert abs(df[6]) > 1 and df[8] == 0  # stripes: d/dfrequency near an edge, and 0 far from one
    fd = central_difference(lambda f: tx.stripes(uv, 1.0, 0.0, frequency=float(f), smooth=0.05)[0], 1.0)
    np.testing.assert_allclose(df[6], fd, rtol=1e-6)
    np.testing.assert_array_equal(tx.checkerboard(uv, 1.0, 0.0, smooth=0.05)[2], 1.0)  # exact away from edges


def test_stripes_are_the_thresholded_sine_grating():
    uv = RNG.uniform(-2, 2, (400, 2))
    f, ph, th = 2.3, 0.17, 0.6
    x = uv[:, 0] * np.cos(th) + uv[:, 1] * np.sin(th)
    grating = np.asarray(tx.sine_grating(uv, f, ph, th, mean=0.0, amplitude=1.0))
    np.testing.assert_allclose(grating, np.sin(2 * np.pi * (f * x + ph)), atol=1e-12)
    clear = np.abs(grating) > 1e-9
    s = np.asarray(tx.stripes(uv, 1.0, 0.0, f, ph, th))
    np.testing.assert_array_equal(s[clear], (grating[clear] > 0).astype(float))
    dfreq = jax.jit(jax.grad(lambda q: jnp.sum(tx.sine_grating(uv, q, ph, th))))(f)
    np.testing.assert_allclose(dfreq, np.sum(0.5 * 2 * np.pi * x * np.cos(2 * np.pi * (f * x + ph))), rtol=1e-12)


def test_bricks_at_known_points():
    w, h, m = 0.25, 0.125, 0.02
    brick, mortar = np.array([0.6, 0.2, 0.1]), np.array([0.8, 0.8, 0.8])
    pts = np.array([
        [0.125, 0.0625],   # centre of the first brick of row 0
        [0.25, 0.0625],    # vertical joint of row 0
        [0.125, 0.125],    # horizontal joint
        [0.25, 0.1875],    # row 1 is shifted half a brick: u = 0.25 is a brick centre there
        [0.125, 0.1875],   # ... and u = 0.125 its joint
        [0.25 - 0.011, 0.0625],  # just outside the joint (half width 0.01)
        [0.25 - 0.009, 0.0625],  # just inside
    ])  # fmt: skip
    out = np.asarray(tx.bricks(pts, brick, mortar, (w, h), m))
    expected = [brick, mortar, mortar, brick, mortar, brick, mortar]
    np.testing.assert_array_equal(out, np.array(expected))
    soft = jax.jit(jax.grad(lambda off: jnp.sum(tx.bricks(pts, 1.0, 0.0, (w, h), m, off, smooth=0.01))))(0.5)
    assert np.isfinite(soft)


# --------------------------------------------------------------------------- bitmap
# One texture shape (4 x 5, and 8 x 8 for the mip tests) and one batch (N) throughout, as for the noise.


def _image(h, w, c=3):
    return RNG.uniform(0.05, 0.95, size=(h, w, c))


def _bilinear_weights(uv, h, w):
    """The four ``(row, col, weight)`` of a bilinear lookup, by hand (no wrapping needed inside)."""
    x, y = uv[0] * w - 0.5, uv[1] * h - 0.5
    j0, i0 = int(np.floor(x)), int(np.floor(y))
    s, t = x - j0, y - i0
    return [(i0, j0, (1 - s) * (1 - t)), (i0, j0 + 1, s * (1 - t)), (i0 + 1, j0, (1 - s) * t), (i0 + 1, j0 + 1, s * t)]


def test_nearest_and_bilinear_against_hand_computation():
    img = _image(4, 5)
    near = tx.Bitmap(img, filter="nearest", raw=True)
    bil = tx.Bitmap(img, filter="bilinear", raw=True)
    texels = [(i, j) for i in range(4) for j in range(5)][::2][:N]  # N of the 20 texels
    centres = np.array([[(j + 0.5) / 5, (i + 0.5) / 4] for i, j in texels])
    expected = np.array([img[i, j] for i, j in texels])
    np.testing.assert_allclose(bil.eval(centres), expected, atol=1e-12)
    np.testing.assert_array_equal(near.eval(centres), expected)
    uv = RNG.uniform([0.1, 0.125], [0.9, 0.875], (N, 2))  # inside the border half texel of 4 x 5: no wrapping
    uv[:3] = [[0.01, 0.01], [0.99, 0.01], [0.01, 0.99]]
    # v runs down the rows: the top-left texel is at small u and small v (nearest)
    np.testing.assert_array_equal(np.asarray(near.eval(uv))[:3], [img[0, 0], img[0, 4], img[3, 0]])
    np.testing.assert_array_equal(near.eval(uv)[3:], img[(uv[3:, 1] * 4).astype(int), (uv[3:, 0] * 5).astype(int)])
    by_hand = [sum(wt * img[i, j] for i, j, wt in _bilinear_weights(q, 4, 5)) for q in uv[3:]]
    np.testing.assert_allclose(bil.eval(uv)[3:], by_hand, atol=1e-12)


@pytest.mark.parametrize("filt", ["nearest", "bilinear"])
def test_wrap_modes_outside_the_unit_square(filt):
    img = _image(4, 5)
    inside = RNG.uniform(0.02, 0.98, (N, 2))
    shift = RNG.integers(-3, 4, (N, 2)).astype(float)
    rep = tx.Bitmap(img, filter=filt, wrap="repeat", raw=True)
    np.testing.assert_allclose(rep.eval(inside + shift), rep.eval(inside), atol=1e-12)
    mir = tx.Bitmap(img, filter=filt, wrap="mirror", raw=True)
    np.testing.assert_allclose(mir.eval(-inside), mir.eval(inside), atol=1e-12)  # f(-u) = f(u)
    np.testing.assert_allclose(mir.eval(2.0 - inside), mir.eval(inside), atol=1e-12)  # f(1 + t) = f(1 - t)
    np.testing.assert_allclose(mir.eval(inside + 2.0), mir.eval(inside), atol=1e-12)  # period 2
    cla = tx.Bitmap(img, filter=filt, wrap="clamp", raw=True)
    outside = inside * 3.0 - 1.0
    edge = 0.5 / np.array([5, 4]) if filt == "bilinear" else np.array([0.0, 0.0])
    top = 1.0 - edge if filt == "bilinear" else 1.0 - 1e-9
    np.testing.assert_allclose(cla.eval(outside), cla.eval(np.clip(outside, edge, top)), atol=1e-12)


@pytest.mark.parametrize("filt", ["nearest", "bilinear"])
@pytest.mark.parametrize("wrap", ["repeat", "mirror", "clamp"])
def test_bitmap_matches_mitsuba(mitsuba_scalar, filt, wrap):
    mi = mitsuba_scalar
    img = _image(4, 5).astype(np.float32)
    ref = mi.load_dict({"type": "bitmap", "data": mi.TensorXf(img), "raw": True, "filter_type": filt, "wrap_mode": wrap})
    uv = RNG.uniform(-1.5, 2.5, (N, 2))
    si = mi.SurfaceInteraction3f()
    expected = []
    for u, v in uv:
        si.uv = mi.Point2f(float(u), float(v))
        expected.append(np.array(ref.eval(si)))
    ours = tx.Bitmap(img.astype(np.float64), filter=filt, wrap=wrap, raw=True).eval(uv)
    np.testing.assert_allclose(ours, np.array(expected), atol=1e-5)


@pytest.mark.parametrize("wrap", ["repeat", "mirror", "clamp"])
def test_a_one_texel_texture_is_constant(wrap):
    value = np.array([[[0.3, 0.6, 0.1]]])
    uv = RNG.uniform(-3, 3, (N, 2))
    duv = RNG.uniform(-2, 2, (N, 2, 2))
    for filt in tx.FILTERS:
        b = tx.Bitmap(value, filter=filt, wrap=wrap, raw=True)
        np.testing.assert_allclose(b.eval(uv, duv), np.broadcast_to(value[0, 0], (N, 3)), atol=1e-15)
        assert b.levels == 1


def test_mip_pyramid_levels():
    img = _image(6, 7, 3)
    levels = tx.Bitmap(img, filter="trilinear", raw=True).pyramid()
    assert [lv.shape[:2] for lv in levels] == [(6, 7), (3, 4), (2, 2), (1, 1)] == list(tx.mip_sizes(6, 7))
    for lv in levels:  # area-weighted: every level keeps the mean, the last is it
        np.testing.assert_allclose(np.mean(lv, axis=(0, 1)), img.mean(axis=(0, 1)), atol=1e-14)
    even = _image(8, 8)
    level1 = tx.Bitmap(even, filter="trilinear", raw=True).pyramid()[1]
    np.testing.assert_allclose(level1, even.reshape(4, 2, 4, 2, 3).mean(axis=(1, 3)), atol=1e-15)  # 2x2 boxes
    # an odd side, 7 -> 4: each output texel covers 7/4 input texels (row 0 of level 1, by hand)
    s = 7 / 4
    cover = [[(k, min(k + 1, (j + 1) * s) - max(k, j * s)) for k in range(7) if k + 1 > j * s and k < (j + 1) * s] for j in range(4)]
    rows01 = img[:2].mean(axis=0)  # the 6 rows pair up exactly
    by_hand = [sum(w * rows01[k] for k, w in c) / s for c in cover]
    np.testing.assert_allclose(levels[1][0], by_hand, atol=1e-14)


def test_trilinear_level_selection():
    img = _image(8, 8)
    tri = tx.Bitmap(img, filter="trilinear", raw=True)
    bil = tx.Bitmap(img, filter="bilinear", raw=True)
    uv = RNG.uniform(-0.5, 1.5, (N, 2))
    tiny = np.full((N, 2, 2), 1e-4)
    np.testing.assert_allclose(tri.eval(uv, tiny), bil.eval(uv), atol=1e-14)  # magnification: level 0
    np.testing.assert_allclose(tri.eval(uv), bil.eval(uv), atol=1e-14)
    huge = np.full((N, 2, 2), 50.0)
    np.testing.assert_allclose(tri.eval(uv, huge), np.broadcast_to(img.mean(axis=(0, 1)), (N, 3)), atol=1e-14)
    # lambda = log2 of the longer footprint in texels: 2 texels along x -> level 1, exactly level 1's bilinear
    duv = np.array([[2.0 / 8, 0.0], [0.0, 0.5 / 8]])
    assert float(tri.mip_level(duv)) == pytest.approx(1.0, abs=1e-14)
    pyramid = tri.pyramid()
    level1, level2 = (tx.Bitmap(np.asarray(pyramid[k]), raw=True) for k in (1, 2))
    np.testing.assert_allclose(tri.eval(uv, np.broadcast_to(duv, (N, 2, 2))), level1.eval(uv), atol=1e-14)
    # halfway between levels 1 and 2: the mean of both
    mid = np.array([[2.0 ** 1.5 / 8, 0.0], [0.0, 0.0]])
    np.testing.assert_allclose(tri.eval(uv, np.broadcast_to(mid, (N, 2, 2))), 0.5 * (level1.eval(uv) + level2.eval(uv)), atol=1e-14)
    const = tx.Bitmap(np.full((8, 8, 3), 0.42), filter="trilinear", raw=True)
    for d in (1e-3, 0.1, 0.3, 10.0):
        np.testing.assert_allclose(const.eval(uv, np.full((N, 2, 2), d)), 0.42, atol=1e-15)


def test_gradient_with_respect_to_texels_is_the_bilinear_weights():
    img = _image(4, 5)
    uv = RNG.uniform([0.1, 0.125], [0.9, 0.875], (N, 2))
    g = jax.jit(jax.grad(lambda data: tx.Bitmap(data, raw=True).eval(uv)[0, 1]))(jnp.asarray(img))
    expected = np.zeros_like(img)
    for i, j, wt in _bilinear_weights(uv[0], 4, 5):
        expected[i, j, 1] += wt
    np.testing.assert_allclose(g, expected, atol=1e-14)


def test_trilinear_gradients_reach_every_texel_and_are_finite():
    """Through the pyramid (``eqx.tree_at`` is how a fit replaces the texels), in uv, and in duv (zero duv too)."""
    img = _image(8, 8)
    tri = tx.Bitmap(img, filter="trilinear", raw=True)
    uv = RNG.uniform(-0.5, 1.5, (N, 2))
    f = lambda data, q, d: jnp.sum(eqx.tree_at(lambda t: t.data, tri, data).eval(q, d))  # noqa: E731
    grad = jax.jit(jax.grad(f, argnums=(0, 1, 2)))
    for d in (np.zeros((N, 2, 2)), RNG.uniform(-0.4, 0.4, (N, 2, 2))):
        gd, gq, gdd = grad(jnp.asarray(img), jnp.asarray(uv), jnp.asarray(d))
        assert all_finite((gd, gq, gdd))
        np.testing.assert_allclose(np.sum(gd), 3.0 * N)  # each lookup's weights over texels and levels sum to 1
        np.testing.assert_allclose(gq, central_difference(lambda q: f(img, q, d), uv), rtol=1e-6, atol=1e-8)
        np.testing.assert_allclose(gdd, central_difference(lambda x: f(img, uv, x), d), rtol=1e-6, atol=1e-8)


def test_srgb_linearisation_is_the_standard_curve():
    enc = np.array([0.0, 0.02, 0.04045, 0.05, 0.2, 0.5, 0.8, 1.0]).reshape(2, 4, 1)
    lin = np.where(enc <= 0.04045, enc / 12.92, ((enc + 0.055) / 1.055) ** 2.4)  # IEC 61966-2-1
    np.testing.assert_allclose(tx.Bitmap(enc).data, lin, rtol=1e-14)
    np.testing.assert_array_equal(tx.Bitmap(enc, raw=True).data, enc)


def test_seam_safe_derivatives_keep_the_mip_level_at_the_seam():
    """u along a row of pixels wraps from ~1 to ~0: the differenced derivative would pick the last level."""
    b = tx.Bitmap(_image(8, 8), filter="trilinear", raw=True)
    u = np.mod(0.8 + 0.03 * np.arange(N + 1), 1.0)  # 0.8 ... 0.98, 0.01, ...: the seam between pixels 6 and 7
    duv = np.zeros((N, 2, 2))
    duv[:, 0, 0] = np.diff(u)
    naive = np.asarray(b.mip_level(duv))
    safe = np.asarray(b.mip_level(tx.seam_safe_derivatives(duv)))
    assert naive[6] > b.levels - 1.1 and np.all(np.delete(naive, 6) == 0)  # the seam pixel alone: about the 1 x 1 level
    np.testing.assert_allclose(safe, np.zeros(N), atol=1e-12)  # 0.24 texels per pixel everywhere: level 0
    duv[:, 0, 0] = np.diff(np.mod(0.1 + 0.3 * np.arange(N + 1), 1.0))  # 2.4 texels per pixel, wrapping every few pixels
    np.testing.assert_allclose(b.mip_level(tx.seam_safe_derivatives(duv)), np.full(N, math.log2(0.3 * 8)), atol=1e-12)
    uv = np.stack([u[:-1], np.full(N, 0.5)], axis=-1)
    steady = np.broadcast_to([[0.3, 0.0], [0.0, 0.0]], (N, 2, 2))  # what every pixel's derivative really is
    np.testing.assert_allclose(b.eval(uv, tx.seam_safe_derivatives(duv)), b.eval(uv, steady), atol=1e-14)


# --------------------------------------------------------------------------- mapping


def test_sphere_uv_at_known_points():
    r2, r3 = np.sqrt(0.5), np.sqrt(1 / 3)
    pts = np.array([[0, 0, 1], [0, 0, -1], [1, 0, 0], [0, 1, 0], [-1, 0, 0], [0, -1, 0], [0, 0, 0], [0, 0, 5],
                    [r2, r2, 0], [r2, -r2, 0], [-1, -0.0, 0], [r3, r3, r3]])
    expected = [[0, 0], [0, 1], [0, 0.5], [0.25, 0.5], [0.5, 0.5], [0.75, 0.5], [0, 0], [0, 0],
                [0.125, 0.5], [0.875, 0.5], [0.5, 0.5], [0.125, np.arccos(r3) / np.pi]]
    np.testing.assert_allclose(tx.sphere_uv(pts), expected, atol=1e-15)


def test_sphere_uv_matches_mitsuba(mitsuba_scalar):
    mi = mitsuba_scalar
    sphere = mi.load_dict({"type": "sphere"})
    dirs = RNG.normal(size=(N, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    uv = []
    for d in dirs:
        si = sphere.ray_intersect(mi.Ray3f(mi.Point3f(*(3.0 * d)), mi.Vector3f(*(-d))))
        uv.append([si.uv[0], si.uv[1]])
    np.testing.assert_allclose(tx.sphere_uv(dirs), np.array(uv), atol=1e-6)


def test_checkerboard_matches_mitsuba(mitsuba_scalar):
    mi = mitsuba_scalar
    ref = mi.load_dict({"type": "checkerboard", "color0": {"type": "rgb", "value": [0.9, 0.1, 0.2]},
                        "color1": {"type": "rgb", "value": [0.05, 0.6, 0.3]}})
    uv = RNG.uniform(-2, 3, (N, 2))
    si = mi.SurfaceInteraction3f()
    expected = []
    for u, v in uv:
        si.uv = mi.Point2f(float(u), float(v))
        expected.append(np.array(ref.eval(si)))
    np.testing.assert_allclose(tx.checkerboard(uv, [0.9, 0.1, 0.2], [0.05, 0.6, 0.3]), np.array(expected), atol=1e-6)


def test_ellipsoid_round_trips_and_lies_on_the_ellipsoid():
    radii = np.array([2.0, 0.5, 1.3])
    u = RNG.uniform(0, 1, N)
    v = RNG.uniform(np.pi / 2 + 1e-3, 3 * np.pi / 2 - 1e-3, N)
    v[:2] = [np.pi / 2, 3 * np.pi / 2]  # the documented range's ends: the poles
    p = np.asarray(tx.ellipsoid_point(u, v, radii))
    np.testing.assert_allclose(np.sum((p / radii) ** 2, axis=-1), 1.0, atol=1e-14)
    np.testing.assert_allclose(p[:2], [[0, 0, radii[2]], [0, 0, -radii[2]]], atol=1e-15)
    back = np.asarray(tx.ellipsoid_uv(p, radii))
    np.testing.assert_allclose(back[2:], np.stack([u, v], -1)[2:], atol=1e-12)  # uv -> point -> uv
    np.testing.assert_allclose(back[:2, 1], v[:2], atol=1e-15)  # at the poles u is undefined (0 on the axis)
    np.testing.assert_allclose(tx.ellipsoid_point(back[:, 0], back[:, 1], radii), p, atol=1e-12)  # point -> uv -> point
    # unit radii: Mitsuba's sphere uv with v_mitsuba = v / pi - 1/2
    d = p / radii
    s = np.asarray(tx.sphere_uv(d))
    np.testing.assert_allclose(tx.ellipsoid_uv(d)[2:], np.stack([s[:, 0], np.pi * s[:, 1] + np.pi / 2], -1)[2:], atol=1e-12)


def test_planar_and_cylindrical_uv():
    o, a, b = np.array([0.5, -1.0, 2.0]), np.array([2.0, 0.3, 0.0]), np.array([0.4, 1.0, 0.7])  # not orthogonal
    uv = RNG.uniform(-2, 2, (N, 2))
    n = np.cross(a, b)
    p = o + uv[:, :1] * a + uv[:, 1:] * b + RNG.uniform(-1, 1, (N, 1)) * n  # off the plane along its normal
    np.testing.assert_allclose(tx.planar_uv(p, o, a, b), uv, atol=1e-12)
    # Mitsuba's rectangle: u = (x + 1) / 2, v = (y + 1) / 2
    rect = np.concatenate([2 * uv - 1, np.zeros((N, 1))], axis=1)
    np.testing.assert_allclose(tx.planar_uv(rect, (-1, -1, 0), (2, 0, 0), (0, 2, 0)), uv, atol=1e-15)
    # Mitsuba's cylinder: u = phi / 2 pi, v = z
    phi, z = RNG.uniform(0, 2 * np.pi, N), RNG.uniform(0, 1, N)
    pts = np.stack([np.cos(phi), np.sin(phi), z], -1)
    np.testing.assert_allclose(tx.cylindrical_uv(pts), np.stack([phi / (2 * np.pi), z], -1), atol=1e-12)
    # a tilted axis: rotate the points with the frame, u and v follow
    axis, ref = np.array([1.0, 1.0, 0.0]) / np.sqrt(2), np.array([0.0, 0.0, 1.0])
    e2 = np.cross(axis, ref)
    q = 2.0 * (np.cos(phi)[:, None] * ref + np.sin(phi)[:, None] * e2) + (3.0 * z)[:, None] * axis + [1.0, 0.0, 0.0]
    got = tx.cylindrical_uv(q, axis, (1.0, 0.0, 0.0), reference=ref, length=3.0)
    np.testing.assert_allclose(got, np.stack([phi / (2 * np.pi), z], -1), atol=1e-12)


def test_mapping_gradients_are_finite_at_the_hard_points():
    @jax.jit
    def every(p, r):  # one program for every map
        return jnp.concatenate([tx.sphere_uv(p), tx.ellipsoid_uv(p, r), tx.cylindrical_uv(p),
                                tx.planar_uv(p, (0, 0, 0), (1, 0, 0), (0, 1, 1))], axis=-1)

    jac = jax.jit(jax.vmap(jax.jacfwd(every, argnums=(0, 1)), in_axes=(0, None)))
    r = jnp.asarray([2.0, 1.0, 0.5])
    hard = jnp.asarray([[0, 0, 1.0], [0, 0, -1.0], [0, 0, 0.0], [1e-200, 0, 1.0], [-1.0, 0.0, 0.0], [0.3, -0.4, 0.5]])
    jp, jr = jac(hard, r)
    assert all_finite((jp, jr, every(hard, r)))
    # away from the poles (the last point) the jacobians are the true ones: central differences, same batch
    h, e = 1e-6, np.eye(3)
    last = np.eye(len(hard))[-1][:, None]  # moves the last point only
    fd_p = [(every(hard + h * last * e[c], r) - every(hard - h * last * e[c], r))[-1] / (2 * h) for c in range(3)]
    fd_r = [(every(hard, r + h * e[c]) - every(hard, r - h * e[c]))[-1] / (2 * h) for c in range(3)]
    np.testing.assert_allclose(jp[-1], np.stack(fd_p, axis=-1), rtol=1e-6, atol=1e-9)
    np.testing.assert_allclose(jr[-1], np.stack(fd_r, axis=-1), rtol=1e-6, atol=1e-9)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "call, message",
    [
        (lambda: tx.perlin(np.zeros((3, 4))), "perlin: p must have shape"),
        (lambda: tx.perlin(np.zeros(2), seed=-1), "seed must be an integer >= 0"),
        (lambda: tx.fbm(np.zeros(3), octaves=0), "fbm: octaves must be an integer >= 1"),
        (lambda: tx.turbulence(np.zeros(3), octaves=2.5), "octaves must be an integer"),
        (lambda: tx.fbm(np.zeros(3), lacunarity=0.0), "lacunarity must be a finite number > 0"),
        (lambda: tx.wood(np.zeros(3), frequency=np.nan), "wood: frequency must be a finite number"),
        (lambda: tx.checkerboard(np.zeros((2, 3))), "checkerboard: uv must have shape"),
        (lambda: tx.stripes(np.zeros(2), smooth=-0.1), "stripes: smooth must be a finite number >= 0"),
        (lambda: tx.bricks(np.zeros(2), 1.0, 0.0, size=(0.0, 0.1)), "bricks: size"),
        (lambda: tx.bricks(np.zeros(2), 1.0, 0.0, mortar=0.5), "bricks: mortar"),
        (lambda: tx.Bitmap(np.zeros((2, 2))), "Bitmap: image must be an (H, W, C) array"),
        (lambda: tx.Bitmap(np.zeros((2, 2, 3), np.uint8)), "Bitmap: image must hold floats"),
        (lambda: tx.Bitmap(np.full((2, 2, 3), np.nan)), "Bitmap: image holds 12 non-finite values"),
        (lambda: tx.Bitmap(np.zeros((2, 2, 3)), filter="cubic"), "Bitmap: filter must be one of"),
        (lambda: tx.Bitmap(np.zeros((2, 2, 3)), wrap="wrap"), "Bitmap: wrap must be one of"),
        (lambda: tx.Bitmap(np.zeros((2, 2, 3))).eval(np.zeros(3)), "Bitmap.eval: uv must have shape"),
        (lambda: tx.Bitmap(np.zeros((2, 2, 3)), filter="trilinear").eval(np.zeros(2), np.zeros(2)), "duv must have shape"),
        (lambda: tx.sphere_uv(np.zeros(2)), "sphere_uv: p must have shape"),
        (lambda: tx.ellipsoid_point(0.0, 1.0, (1.0, 0.0, 1.0)), "ellipsoid_point: radii must be finite numbers > 0"),
        (lambda: tx.ellipsoid_uv(np.zeros(3), (1.0, -2.0, 1.0)), "ellipsoid_uv: radii must be finite numbers > 0"),
        (lambda: tx.ellipsoid_uv(np.zeros(3), (1.0, 1.0)), "radii must have shape (3,)"),
        (lambda: tx.planar_uv(np.zeros(3), (0, 0, 0), (1, 0, 0), (2, 0, 0)), "axis_u and axis_v must span a plane"),
        (lambda: tx.cylindrical_uv(np.zeros(3), (0, 0, 0)), "axis must be a finite nonzero"),
        (lambda: tx.cylindrical_uv(np.zeros(3), length=0.0), "length must be a finite number > 0"),
        (lambda: tx.transform_uv(np.zeros(2), np.eye(2)), "to_uv must have shape"),
        (lambda: tx.efros_leung(np.zeros((8, 8)), (6, 6), window=4), "efros_leung: window must be odd"),
        (lambda: tx.efros_leung(np.zeros((8, 8)), (6, 6), window=9), "window 9 is larger than the exemplar 8 x 8"),
        (lambda: tx.efros_leung(np.full((8, 8), np.nan), (6, 6), window=3), "exemplar holds 64 non-finite values"),
        (lambda: tx.efros_leung(np.zeros((8, 8)), (6, 6), window=3, method="fast"), "method must be one of"),
        (lambda: tx.efros_leung(np.zeros((8, 8)), (2, 6), window=3), "shape must be an integer >= 3"),
    ],
)
def test_bad_input_names_the_argument(call, message):
    with pytest.raises(ValueError) as info:
        call()
    assert message in str(info.value)


def test_bitmap_raw_must_be_a_bool():
    with pytest.raises(TypeError, match="raw must be True or False"):
        tx.Bitmap(np.zeros((2, 2, 3)), raw="no")


def _stripes_exemplar(size=20, noise=0.05):
    """Vertical stripes two pixels wide (period 4), with a little noise so that matches are not all ties."""
    x = np.arange(size)
    return ((x[None, :] // 2) % 2).astype(float)[..., None] * np.ones((size, 1, 1)) + noise * RNG.random((size, size, 1))


def test_efros_leung_continues_the_exemplar_structure():
    """Stripes of period 4: the synthesised texture is stripes of period 4, every row the same, each value the exemplar's.

    Reference: the exemplar's own structure (the model's neighbourhoods are its
    windows, so a pixel beside a stripe edge can only continue it), and the
    sampler's rule that each output pixel copies an exemplar pixel.
    """
    ex = _stripes_exemplar()
    out = tx.efros_leung(ex, (14, 14), window=5, seed=1)
    bars = np.round(out[..., 0])
    assert np.all(bars == bars[0])  # every row the same
    assert np.all(bars[0, 4:] == bars[0, :-4]) and not np.all(bars[0, 2:] == bars[0, :-2])  # period 4, not 2
    assert np.isin(out, ex).all()


def test_efros_leung_vectorised_is_the_naive_loop_and_seeded():
    ex = _stripes_exemplar(16, noise=0.3)
    fast = tx.efros_leung(ex, (10, 12), window=5, seed=7)
    np.testing.assert_array_equal(fast, tx.efros_leung(ex, (10, 12), window=5, seed=7, method="naive"))
    np.testing.assert_array_equal(fast, tx.efros_leung(ex, (10, 12), window=5, seed=7))
    assert not np.array_equal(fast, tx.efros_leung(ex, (10, 12), window=5, seed=8))
    calls = []
    tx.efros_leung(ex[..., 0], (5, 5), window=3, progress=lambda done, total: calls.append((done, total)))
    assert calls[-1] == (25, 25) and all(a < b for (a, _), (b, _) in zip(calls, calls[1:]))
