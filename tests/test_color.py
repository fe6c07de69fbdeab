"""Colour models against independent references: BT.601 written out here, and `colorsys`.

Tolerances, and why:
- 1e-12 (float64) where the reference is the same maths evaluated another way
  (BT.601 / NTSC definitions, colorsys's HSV, round trips): the only difference
  is rounding, ~1e-16 per operation.
- colorsys's YIQ rounds every constant to two decimals, so there the tolerance is
  the exact worst case of that rounding over the RGB cube, computed below from the
  two coefficient matrices (0.004 forward, 0.0053 inverse), and a test also pins that it is
  rounding and nothing else.
- Gradients: float64 central differences with h = 1e-6 have truncation error
  ~h^2 and rounding error ~1e-16/h = 1e-10, hence rel 1e-6 (atol 1e-9 for zeros).
"""

from __future__ import annotations

import colorsys
import itertools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from diffshade import color
from helpers import all_finite, central_difference

KR, KG, KB = 0.299, 0.587, 0.114
COS33, SIN33 = np.cos(np.radians(33.0)), np.sin(np.radians(33.0))

GRID = np.array(list(itertools.product(np.linspace(0.0, 1.0, 9), repeat=3)))  # includes ties
RANDOM = np.random.default_rng(601).random((400, 3))
COLOURS = np.concatenate([GRID, RANDOM])
PRIMARIES = {  # rgb: colorsys hue
    "red": ((1, 0, 0), 0.0),
    "yellow": ((1, 1, 0), 1 / 6),
    "green": ((0, 1, 0), 2 / 6),
    "cyan": ((0, 1, 1), 3 / 6),
    "blue": ((0, 0, 1), 4 / 6),
    "magenta": ((1, 0, 1), 5 / 6),
}
ALL = [
    color.rgb_to_yuv,
    color.yuv_to_rgb,
    color.rgb_to_yiq,
    color.yiq_to_rgb,
    color.rgb_to_hsv,
    color.hsv_to_rgb,
    color.luminance,
]


def bt601_yuv(rgb):
    """PAL YUV from its definition (BT.601 luma, U_max = 0.436, V_max = 0.615)."""
    r, g, b = rgb[..., 0], rgb[..., 1], rgb[..., 2]
    y = KR * r + KG * g + KB * b
    u = 0.436 * (b - y) / (1 - KB)
    v = 0.615 * (r - y) / (1 - KR)
    return np.stack([y, u, v], axis=-1)


def ntsc_yiq(rgb):
    """NTSC YIQ from its definition: (I, Q) is (V, U) turned by 33 degrees."""
    y, u, v = np.moveaxis(bt601_yuv(rgb), -1, 0)
    return np.stack([y, v * COS33 - u * SIN33, v * SIN33 + u * COS33], axis=-1)


def hue_distance(a, b):
    """Distance on the hue circle (H = 1 is H = 0)."""
    d = np.abs(np.asarray(a) - np.asarray(b)) % 1.0
    return np.minimum(d, 1.0 - d)


def apply_colorsys(fn, x):
    return np.array([fn(*p) for p in np.asarray(x, dtype=np.float64)])


def cube_bound(d):
    """max over x in [0, 1]^3 of |d x|, per row of the 3x3 matrix ``d``."""
    return np.maximum(np.clip(d, 0, None).sum(1), -np.clip(d, None, 0).sum(1))


# --- linear models: definitions ------------------------------------------------


def test_yuv_matches_bt601_definition():
    np.testing.assert_allclose(color.rgb_to_yuv(COLOURS), bt601_yuv(COLOURS), rtol=0, atol=1e-12)
    np.testing.assert_allclose(color.luminance(COLOURS), bt601_yuv(COLOURS)[:, 0], rtol=0, atol=1e-12)


def test_yiq_matches_ntsc_definition_and_textbook_matrix():
    np.testing.assert_allclose(color.rgb_to_yiq(COLOURS), ntsc_yiq(COLOURS), rtol=0, atol=1e-12)
    # The matrix printed in textbooks, to its three decimals.
    textbook = np.array([[0.299, 0.587, 0.114], [0.596, -0.274, -0.322], [0.211, -0.523, 0.312]])
    matrix = np.asarray(color.rgb_to_yiq(np.eye(3))).T
    np.testing.assert_allclose(matrix, textbook, rtol=0, atol=1e-3)


def test_greys_have_zero_chroma_and_white_is_one():
    greys = np.linspace(0.0, 1.0, 101)[:, None] * np.ones(3)
    for to_y_chroma in (color.rgb_to_yuv, color.rgb_to_yiq):
        out = np.asarray(to_y_chroma(greys))
        assert np.abs(out[:, 1:]).max() < 1e-15
        np.testing.assert_allclose(out[:, 0], greys[:, 0], rtol=0, atol=1e-15)
        assert abs(out[-1, 0] - 1.0) < 1e-15
    assert abs(float(color.luminance(np.ones(3))) - 1.0) < 1e-15
    # The misprint 0.229 for the red weight would fail exactly this.
    assert abs(0.229 + KG + KB - 1.0) > 0.05


# --- linear models: colorsys ----------------------------------------------------


def colorsys_yiq_matrices():
    """colorsys's YIQ maps as matrices (both are linear, the inverse before its clip)."""
    forward = apply_colorsys(colorsys.rgb_to_yiq, np.eye(3)).T
    base, d = np.array([0.5, 0.0, 0.0]), 0.1  # mid grey; +-0.1 stays inside the clip
    inverse = np.stack(
        [
            (apply_colorsys(colorsys.yiq_to_rgb, [base + d * e])[0] - apply_colorsys(colorsys.yiq_to_rgb, [base - d * e])[0])
            / (2 * d)
            for e in np.eye(3)
        ],
        axis=1,
    )
    return forward, inverse


def test_colorsys_yiq_is_the_ntsc_definition_rounded_to_two_decimals():
    # I = a (R - Y) + b (B - Y) and Q likewise; colorsys prints a, b and the luma
    # weights to two decimals: Y = 0.30 R + 0.59 G + 0.11 B,
    # I = 0.74 (R-Y) - 0.27 (B-Y), Q = 0.48 (R-Y) + 0.41 (B-Y).
    su, sv = 0.436 / (1 - KB), 0.615 / (1 - KR)
    derived = {"Kr": KR, "Kg": KG, "Kb": KB, "I_r": sv * COS33, "I_b": -su * SIN33, "Q_r": sv * SIN33, "Q_b": su * COS33}
    fcc = {"Kr": 0.30, "Kg": 0.59, "Kb": 0.11, "I_r": 0.74, "I_b": -0.27, "Q_r": 0.48, "Q_b": 0.41}
    assert {k: round(v, 2) for k, v in derived.items()} == fcc
    forward, _ = colorsys_yiq_matrices()
    y = np.array([fcc["Kr"], fcc["Kg"], fcc["Kb"]])
    rebuilt = np.stack(
        [y, fcc["I_r"] * (np.eye(3)[0] - y) + fcc["I_b"] * (np.eye(3)[2] - y), fcc["Q_r"] * (np.eye(3)[0] - y) + fcc["Q_b"] * (np.eye(3)[2] - y)]
    )
    np.testing.assert_allclose(forward, rebuilt, rtol=0, atol=1e-15)


def test_rgb_to_yiq_matches_colorsys_up_to_its_rounding():
    forward, _ = colorsys_yiq_matrices()
    bound = cube_bound(np.asarray(color.rgb_to_yiq(np.eye(3))).T - forward)
    assert bound.max() < 0.006
    err = np.abs(np.asarray(color.rgb_to_yiq(COLOURS)) - apply_colorsys(colorsys.rgb_to_yiq, COLOURS))
    assert np.all(err <= bound + 1e-12)
    assert err.max() > 0.5 * bound.max()  # the bound is tight: the difference is real


def test_yiq_to_rgb_matches_colorsys_up_to_its_rounding():
    _, inverse = colorsys_yiq_matrices()
    ours_inverse = np.asarray(color.yiq_to_rgb(np.eye(3))).T
    ours_forward = np.asarray(color.rgb_to_yiq(np.eye(3))).T
    # Error at yiq = M x is (ours^-1 - colorsys^-1) M x for x in the cube; colorsys's
    # clip to [0, 1] only moves its answer towards ours, which lies in [0, 1].
    bound = cube_bound((ours_inverse - inverse) @ ours_forward)
    assert bound.max() < 0.006
    yiq = np.asarray(color.rgb_to_yiq(COLOURS))
    err = np.abs(np.asarray(color.yiq_to_rgb(yiq)) - apply_colorsys(colorsys.yiq_to_rgb, yiq))
    assert np.all(err <= bound + 1e-12)


# --- HSV ---------------------------------------------------------------------------


def test_rgb_to_hsv_matches_colorsys():
    ours = np.asarray(color.rgb_to_hsv(COLOURS))
    ref = apply_colorsys(colorsys.rgb_to_hsv, COLOURS)
    assert np.all((ours[:, 0] >= 0) & (ours[:, 0] < 1))
    assert hue_distance(ours[:, 0], ref[:, 0]).max() < 1e-12
    np.testing.assert_allclose(ours[:, 1:], ref[:, 1:], rtol=0, atol=1e-12)


def test_hsv_to_rgb_matches_colorsys():
    hsv = np.random.default_rng(1).random((400, 3))
    grid = np.array(list(itertools.product(np.arange(12) / 12, [0.0, 0.5, 1.0], [0.0, 0.5, 1.0])))  # sector edges
    hsv = np.concatenate([hsv, grid])
    np.testing.assert_allclose(color.hsv_to_rgb(hsv), apply_colorsys(colorsys.hsv_to_rgb, hsv), rtol=0, atol=1e-12)


@pytest.mark.parametrize("name", PRIMARIES)
def test_hsv_primaries_and_secondaries(name):
    rgb, hue = PRIMARIES[name]
    np.testing.assert_allclose(color.rgb_to_hsv(np.array(rgb, float)), [hue, 1.0, 1.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(color.hsv_to_rgb(np.array([hue, 1.0, 1.0])), rgb, rtol=0, atol=1e-15)


def test_hsv_black_white_greys():
    levels = np.linspace(0.0, 1.0, 11)
    greys = levels[:, None] * np.ones(3)
    np.testing.assert_array_equal(color.rgb_to_hsv(greys), np.stack([0 * levels, 0 * levels, levels], -1))
    # Any hue and saturation at V = 0 is black; any hue at S = 0 is a grey.
    hs = np.random.default_rng(2).random((50, 2))
    np.testing.assert_array_equal(color.hsv_to_rgb(np.c_[hs, np.zeros(50)]), np.zeros((50, 3)))
    np.testing.assert_array_equal(color.hsv_to_rgb(np.c_[hs[:, 0], np.zeros(50), hs[:, 1]]), hs[:, 1:2] * np.ones(3))


def test_hue_wraps_around_one():
    # Red with a trace of blue has hue just below 1; colorsys is the reference...
    for blue in (1e-3, 1e-9):
        h = float(color.rgb_to_hsv(np.array([1.0, 0.0, blue]))[0])
        assert abs(h - colorsys.rgb_to_hsv(1.0, 0.0, blue)[0]) < 1e-12
        assert h == pytest.approx(1.0 - blue / 6, abs=1e-15)
    # ...except where its (h / 6) % 1.0 rounds a tiny negative hue up to 1.0:
    # the contract is H in [0, 1), and 0 is the same hue.
    rgb = (1.0, 0.5, 0.5000000000000001)
    assert colorsys.rgb_to_hsv(*rgb)[0] == 1.0
    assert float(color.rgb_to_hsv(np.array(rgb))[0]) == 0.0
    # hsv_to_rgb is continuous and periodic across H = 1.
    below, at = color.hsv_to_rgb(np.array([[1 - 1e-12, 0.8, 0.9], [1.0, 0.8, 0.9]]))
    np.testing.assert_allclose(below, at, rtol=0, atol=1e-10)
    np.testing.assert_allclose(at, color.hsv_to_rgb(np.array([0.0, 0.8, 0.9])), rtol=0, atol=1e-15)


# --- round trips -------------------------------------------------------------------


PAIRS = {
    "yuv": (color.rgb_to_yuv, color.yuv_to_rgb),
    "yiq": (color.rgb_to_yiq, color.yiq_to_rgb),
    "hsv": (color.rgb_to_hsv, color.hsv_to_rgb),
}


@pytest.mark.parametrize("name", PAIRS)
def test_round_trip_grid(name):
    forward, inverse = PAIRS[name]
    np.testing.assert_allclose(inverse(forward(COLOURS)), COLOURS, rtol=0, atol=1e-12)


def colour_arrays(lo=0.0):
    shapes = hnp.array_shapes(min_dims=0, max_dims=2, max_side=3).map(lambda s: (*s, 3))
    return hnp.arrays(np.float64, shapes, elements=st.floats(lo, 1.0, allow_nan=False))


#: Rows the jitted round trips see: every drawn array (at most 3 x 3 colours) is padded
#: to this many, so each round trip compiles once instead of once per drawn shape. The
#: colour functions act on each colour alone (batch shapes are test_jit_float32_and_batch_shape's).
_ROWS = 9


def _one_shape(fn):
    """``fn`` jitted and applied to ``x``'s colours padded to ``(_ROWS, 3)``, the result in ``x``'s shape."""
    jitted = jax.jit(fn)

    def call(x):
        flat = np.asarray(x, dtype=np.float64).reshape(-1, 3)
        padded = np.concatenate([flat, np.full((_ROWS - len(flat), 3), 0.5)])
        return np.asarray(jitted(padded))[: len(flat)].reshape(np.shape(x))

    return call


_ROUND_TRIPS = {name: _one_shape(lambda x, f=f, g=g: g(f(x))) for name, (f, g) in PAIRS.items()}


@settings(max_examples=40, deadline=None)
@given(rgb=colour_arrays(), name=st.sampled_from(sorted(PAIRS)))
def test_round_trip_property_rgb(rgb, name):
    np.testing.assert_allclose(_ROUND_TRIPS[name](rgb), rgb, rtol=0, atol=1e-12)


_YUV_YIQ_FROM = {
    "yuv": _one_shape(lambda x: color.rgb_to_yuv(color.yuv_to_rgb(x))),
    "yiq": _one_shape(lambda x: color.rgb_to_yiq(color.yiq_to_rgb(x))),
}
_HSV_FROM = _one_shape(lambda x: color.rgb_to_hsv(color.hsv_to_rgb(x)))


_FORWARD = {name: _one_shape(PAIRS[name][0]) for name in _YUV_YIQ_FROM}


@settings(max_examples=40, deadline=None)
@given(rgb=colour_arrays(), name=st.sampled_from(sorted(_YUV_YIQ_FROM)))
def test_round_trip_property_from_yuv_yiq(rgb, name):
    y_chroma = _FORWARD[name](rgb)  # in-gamut Y, chroma
    np.testing.assert_allclose(_YUV_YIQ_FROM[name](y_chroma), y_chroma, rtol=0, atol=1e-12)


@settings(max_examples=40, deadline=None)
@given(hsv=colour_arrays(lo=0.05))
def test_round_trip_property_from_hsv(hsv):
    # S, V >= 0.05: at S = 0 the hue, at V = 0 hue and saturation are lost. The
    # hue comes back through (a - b) / (V S), so its error grows like 1e-16 / (V S).
    hsv = hsv.copy()
    hsv[..., 0] = np.minimum(hsv[..., 0], np.nextafter(1.0, 0.0))  # H in [0, 1)
    out = np.asarray(_HSV_FROM(hsv))
    assert hue_distance(out[..., 0], hsv[..., 0]).max(initial=0) < 1e-12
    np.testing.assert_allclose(out[..., 1:], hsv[..., 1:], rtol=0, atol=1e-12)


# --- gradients -----------------------------------------------------------------------

WEIGHTS = np.array([0.7, -1.3, 2.1])


def scalar(fn, dtype=np.float64):
    w = jnp.asarray(WEIGHTS, dtype)
    if fn is color.luminance:
        return lambda x: fn(x)
    return lambda x: jnp.sum(w * fn(x))


SINGULAR_INPUTS = {  # per function: where HSV's hue / saturation are undefined
    "rgb": [(0.0, 0.0, 0.0), (0.5, 0.5, 0.5), (1.0, 1.0, 1.0), (1.0, 1.0, 0.0)],
    "hsv": [(0.3, 0.0, 0.5), (0.3, 0.7, 0.0), (0.0, 0.0, 0.0), (1 / 6, 1.0, 1.0)],
}


def input_kind(fn):
    return "hsv" if fn is color.hsv_to_rgb else "rgb"


@pytest.mark.parametrize("dtype", [np.float32, np.float64])
@pytest.mark.parametrize("fn", ALL, ids=lambda f: f.__name__)
def test_grad_finite_at_greys_and_black(fn, dtype):
    grad = jax.jit(jax.grad(scalar(fn, dtype)))
    for x in SINGULAR_INPUTS[input_kind(fn)]:
        g = grad(jnp.asarray(x, dtype))
        assert g.dtype == dtype
        assert all_finite(g), (fn.__name__, x, g)


def test_hsv_undefined_components_have_zero_gradient():
    jac = jax.jit(jax.jacobian(color.rgb_to_hsv))
    np.testing.assert_array_equal(jac(jnp.full(3, 0.5))[0], 0.0)  # grey: no hue
    np.testing.assert_array_equal(jac(jnp.zeros(3))[:2], 0.0)  # black: no hue, no saturation


ORDINARY_INPUTS = {  # distinct channels, off sector edges and off the hue seam
    "rgb": [(0.8, 0.3, 0.1), (0.2, 0.7, 0.4), (0.3, 0.2, 0.9), (0.6, 0.1, 0.4), (0.05, 0.02, 0.01)],
    "hsv": [(0.1, 0.6, 0.8), (0.45, 0.3, 0.5), (0.77, 0.9, 0.6), (0.95, 0.2, 0.3)],
}


@pytest.mark.parametrize("fn", ALL, ids=lambda f: f.__name__)
def test_grad_matches_central_difference(fn):
    f = scalar(fn)
    grad = jax.jit(jax.grad(f))
    f_np = jax.jit(f)
    for x in ORDINARY_INPUTS[input_kind(fn)]:
        x = np.array(x)
        np.testing.assert_allclose(grad(x), central_difference(f_np, x), rtol=1e-6, atol=1e-9)


# --- dtypes, jit, shapes ------------------------------------------------------------


@pytest.mark.parametrize("fn", ALL, ids=lambda f: f.__name__)
def test_jit_float32_and_batch_shape(fn):
    x64 = np.array(ORDINARY_INPUTS[input_kind(fn)])[None].repeat(2, axis=0)  # (2, k, 3)
    eager = np.asarray(fn(x64))
    np.testing.assert_allclose(jax.jit(fn)(x64), eager, rtol=0, atol=1e-15)
    out32 = jax.jit(fn)(x64.astype(np.float32))
    assert out32.dtype == jnp.float32
    assert out32.shape == eager.shape
    # float32 rounding (6e-8) through a handful of operations.
    np.testing.assert_allclose(out32, eager, rtol=0, atol=1e-6)


def test_integer_input_becomes_float():
    out = color.rgb_to_hsv(np.array([0, 1, 1]))
    assert jnp.issubdtype(out.dtype, jnp.floating)
    np.testing.assert_allclose(out, [0.5, 1.0, 1.0], atol=1e-15)


@pytest.mark.parametrize("fn", ALL, ids=lambda f: f.__name__)
@pytest.mark.parametrize("shape", [(), (4,), (3, 2), (5, 4)])
def test_wrong_shape_raises(fn, shape):
    with pytest.raises(ValueError, match=re.escape(str(shape))):
        fn(np.zeros(shape))
