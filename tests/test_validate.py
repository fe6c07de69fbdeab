"""The shared validators (``diffshade._validate``) and the JSON result files (``diffshade.io.results``).

References: the values each check must let through unchanged (written out
here), the exact messages callers in other packages rely on, and Python's own
``json`` module in strict mode (``allow_nan=False``) for what strict JSON is.
"""

from __future__ import annotations

import argparse
import json
import math

import jax.numpy as jnp
import numpy as np
import pytest

from diffshade import io as ds_io
from diffshade._validate import (
    json_ready,
    number_arg,
    positive_int,
    positive_int_arg,
    validate_image,
    validate_mesh,
)
from diffshade.cli import number_arg as cli_number_arg, positive_int_arg as cli_positive_int_arg

# --------------------------------------------------------------------------- counts and numbers


@pytest.mark.parametrize("x, minimum, expected", [(3, 1, 3), (np.int64(7), 1, 7), (2.0, 1, 2), (0, 0, 0)])
def test_positive_int_passes_integers_at_or_above_the_minimum(x, minimum, expected):
    value = positive_int(x, "n", minimum=minimum)
    assert value == expected and type(value) is int


@pytest.mark.parametrize("x", [True, 1.5, 0, -2, "3", None, [1]])
def test_positive_int_names_the_value_and_where_it_came_from(x):
    with pytest.raises(ValueError, match=r"^reference: spp must be an integer >= 1, got "):
        positive_int(x, "spp", where="reference")


@pytest.mark.parametrize("text, expected", [("1", 1), ("42", 42)])
def test_positive_int_arg(text, expected):
    assert positive_int_arg(text) == expected
    assert cli_positive_int_arg is positive_int_arg  # the public name is the same function


@pytest.mark.parametrize("text", ["0", "-3", "2.5", "ten"])
def test_positive_int_arg_refuses(text):
    with pytest.raises(argparse.ArgumentTypeError, match="expected a positive integer"):
        positive_int_arg(text)


def test_number_arg():
    assert number_arg("0.02") == 0.02 and number_arg("-1e-3") == -1e-3
    assert cli_number_arg is number_arg
    for text, match in (("abc", "expected a number"), ("nan", "finite"), ("inf", "finite")):
        with pytest.raises(argparse.ArgumentTypeError, match=match):
            number_arg(text)


# --------------------------------------------------------------------------- meshes


def test_validate_mesh_returns_float64_vertices_and_int64_faces_unchanged():
    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.int32)
    f = np.array([[0, 1, 2]], np.uint8)
    vv, ff = validate_mesh(v, f, "here")
    assert vv.dtype == np.float64 and ff.dtype == np.int64
    np.testing.assert_array_equal(vv, v)
    np.testing.assert_array_equal(ff, f)
    # an empty list of faces is a list of faces, with or without vertices
    vv, ff = validate_mesh([], [], "here")
    assert vv.shape == (0, 3) and ff.shape == (0, 3)


@pytest.mark.parametrize(
    "vertices, faces, match",
    [
        (np.zeros((3, 2)), [[0, 1, 2]], r"^here: vertices must have shape \(V, 3\), got \(3, 2\)$"),
        (np.zeros((3, 3)), [[0, 1]], r"^here: faces must have shape \(F, 3\), got \(1, 2\)$"),
        (np.zeros((3, 3)), [[0.0, 1.0, 2.0]], r"^here: faces must be an integer array of vertex indices"),
        (np.zeros((3, 3)), [[True, False, True]], "integer array"),
        ([["a", "b", "c"]], [[0, 0, 0]], "vertices must be a real numeric array"),
        ([[0, 0, 0], [np.inf, 0, 0], [0, 1, 0]], [[0, 1, 2]], r"vertices must be finite; vertex 1 is \[inf, 0.0, 0.0\]"),
        (np.zeros((3, 3)), [[0, 1, 3]], r"^here: face index 3 out of range for 3 vertices$"),
        (np.zeros((3, 3)), [[0, -1, 2]], r"^here: face index -1 out of range for 3 vertices$"),
    ],
)
def test_validate_mesh_names_the_problem(vertices, faces, match):
    with pytest.raises(ValueError, match=match):
        validate_mesh(vertices, faces, "here")


# --------------------------------------------------------------------------- images


def test_validate_image_casts_and_keeps_values():
    image = np.arange(2 * 3 * 3, dtype=np.int64).reshape(2, 3, 3)
    out = validate_image(image, "target", np.float32)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, image)
    np.testing.assert_array_equal(validate_image(jnp.asarray(image, jnp.float32), "target"), image)


@pytest.mark.parametrize(
    "image, match",
    [
        (np.ones((4, 4)), r"^target must be an \(H, W, 3\) image"),
        (np.ones((0, 4, 3)), r"H, W > 0"),
        (np.ones((2, 2, 3), bool), "must hold real numbers"),
        (
            np.where(np.arange(12).reshape(2, 2, 3) == 4, np.nan, np.where(np.arange(12).reshape(2, 2, 3) == 11, np.inf, 1.0)),
            r"^target holds 2 non-finite values \(1 NaN, 1 inf\) in 2 pixels, the first at \(row 0, column 1\)$",
        ),
    ],
)
def test_validate_image_names_the_problem(image, match):
    with pytest.raises(ValueError, match=match):
        validate_image(image, "target")


def test_validate_image_reports_what_overflows_the_dtype():
    with pytest.raises(ValueError, match=r"3 non-finite values \(0 NaN, 3 inf\)"):
        validate_image(np.full((1, 1, 3), 1e39), "image", np.float32)  # above float32's largest, ~3.4e38


# --------------------------------------------------------------------------- JSON


def test_json_ready_gives_strict_json():
    data = {
        "a": np.float32(0.5),
        "b": np.array([[1.0, np.nan], [np.inf, -2.0]]),
        "c": jnp.asarray([1, 2, 3]),
        "d": (np.int64(3), True, np.bool_(False), "text", None),
        "e": {3, 1, 2},
        4: float("-inf"),
    }
    ready = json_ready(data)
    assert ready == {
        "a": 0.5,
        "b": [[1.0, None], [None, -2.0]],
        "c": [1, 2, 3],
        "d": [3, True, False, "text", None],
        "e": [1, 2, 3],
        "4": None,
    }
    assert type(ready["d"][0]) is int and type(ready["d"][2]) is bool
    assert json.loads(json.dumps(ready, allow_nan=False)) == ready


def test_write_json_is_strict_and_atomic(tmp_path):
    path = tmp_path / "fit.json"
    ds_io.write_json(path, {"loss": np.float64(0.25), "stderr": [math.inf, 0.1]})
    assert json.loads(path.read_text(encoding="utf-8")) == {"loss": 0.25, "stderr": [None, 0.1]}
    before = path.read_text(encoding="utf-8")
    with pytest.raises(TypeError):  # an object JSON cannot hold: nothing replaces the old file
        ds_io.write_json(path, {"loss": object()})
    assert path.read_text(encoding="utf-8") == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fit.json"]
