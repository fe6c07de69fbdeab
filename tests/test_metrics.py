"""Image error measures (metrics.py), checked on images whose errors are known in closed form."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from diffshade.io.metrics import image_errors, interior_mask


def _gbuffer(material, front):
    return SimpleNamespace(material_id=np.asarray(material), front=np.asarray(front))


def test_interior_mask_removes_silhouettes_and_shape_boundaries():
    # two shapes side by side (columns 0-4 shape 0, 5-9 shape 1), background in row 0
    material = np.zeros((6, 10), dtype=int)
    material[:, 5:] = 1
    front = np.ones((6, 10), dtype=bool)
    front[0] = False
    mask = interior_mask(_gbuffer(material, front), border=1)
    expected = np.zeros((6, 10), dtype=bool)
    # interior: rows 2..4 (row 1 touches the background, row 5 the image edge),
    # columns 1..3 and 6..8 (columns 4/5 touch the other shape, 0/9 the image edge)
    expected[2:5, 1:4] = True
    expected[2:5, 6:9] = True
    np.testing.assert_array_equal(mask, expected)
    np.testing.assert_array_equal(interior_mask(_gbuffer(material, front), border=0), front)


def test_interior_mask_removes_creases():
    # one shape, normals +z on the left half and turned by 40 degrees on the right: a crease
    H, W = 5, 8
    t = np.deg2rad(40.0)
    normals = np.zeros((H, W, 3))
    normals[:, :4] = (0.0, 0.0, 1.0)
    normals[:, 4:] = (np.sin(t), 0.0, np.cos(t))
    g = SimpleNamespace(material_id=np.zeros((H, W), int), front=np.ones((H, W), bool), shading_normal=normals)
    mask = interior_mask(g, border=1)
    expected = np.zeros((H, W), bool)
    expected[1:4, 1:3] = expected[1:4, 5:7] = True  # columns 3 and 4 straddle the crease
    np.testing.assert_array_equal(mask, expected)
    np.testing.assert_array_equal(interior_mask(g, border=1, crease_angle=45.0)[1:4, 1:7], True)
    np.testing.assert_array_equal(interior_mask(g, border=1, crease_angle=None)[1:4, 1:7], True)


def test_uniform_relative_error_gives_that_error_in_every_measure():
    rng = np.random.default_rng(0)
    b = rng.uniform(0.2, 1.0, size=(8, 9, 3))
    a = 1.01 * b  # 1 % everywhere
    e = image_errors(a, b)
    assert e.rel_rmse == pytest.approx(0.01, rel=1e-12)
    assert e.median_rel == pytest.approx(0.01, rel=1e-12)
    assert e.max_abs == pytest.approx(0.01 * b.max(), rel=1e-12)
    assert np.isnan(e.noise_rel_rmse)
    assert e.interior_pixels == 72


def test_median_ignores_a_few_outliers_and_dark_pixels():
    b = np.ones((10, 10, 3))
    a = b.copy()
    a[0, :3] = 3.0  # 3 outliers of 200 % out of 100 pixels
    b[9, 9] = 1e-6  # a black reference pixel: undefined relative difference, left out
    a[9, 9] = 0.5
    e = image_errors(a, b)
    assert e.median_rel == 0.0
    # rel RMSE counts everything: sqrt((3 * 3 * 4 + 3 * 0.5^2) / 300) / rms(b)
    rms_b = np.sqrt((297 * 1.0 + 3e-12) / 300)  # 99 pixels of 1, one of 1e-6, 3 channels
    assert e.rel_rmse == pytest.approx(np.sqrt((36 + 3 * (0.5 - 1e-6) ** 2) / 300) / rms_b, rel=1e-12)
    assert e.max_abs == pytest.approx(2.0)


def test_noise_estimate_recovers_the_noise_of_the_mean():
    rng = np.random.default_rng(1)
    truth = np.full((200, 200, 3), 2.0)
    sigma = 0.05
    b1 = truth + sigma * rng.standard_normal(truth.shape)
    b2 = truth + sigma * rng.standard_normal(truth.shape)
    e = image_errors(truth, b1, reference2=b2)
    # the mean of two renders has noise sigma / sqrt(2); relative to rms = 2
    expected = sigma / np.sqrt(2) / 2.0
    # 120k samples: the estimate's relative standard error is ~1/sqrt(2 * 120k) = 0.2 %
    assert e.noise_rel_rmse == pytest.approx(expected, rel=0.01)
    assert e.rel_rmse == pytest.approx(expected, rel=0.01)  # the truth differs from the mean by its noise


@pytest.mark.parametrize(
    "bad, match",
    [
        (np.ones((4, 4)), r"image must be an \(H, W, 3\) image"),
        (np.full((4, 4, 3), np.nan), "non-finite"),
    ],
)
def test_bad_images_are_named(bad, match):
    with pytest.raises(ValueError, match=match):
        image_errors(bad, np.ones((4, 4, 3)))


def test_wrong_size_reference_and_empty_mask_are_errors():
    with pytest.raises(ValueError, match="reference has shape"):
        image_errors(np.ones((4, 4, 3)), np.ones((5, 4, 3)))
    with pytest.raises(ValueError, match="mask is empty"):
        image_errors(np.ones((4, 4, 3)), np.ones((4, 4, 3)), mask=np.zeros((4, 4), bool))


def test_scene_interior_mask_is_the_prepared_gbuffers_mask():
    import diffshade as ds
    from diffshade.io.metrics import scene_interior_mask

    scene = ds.scenes.builtin("three_lights", width=24, height=20)
    expected = interior_mask(ds.prepare(scene).gbuffer)
    np.testing.assert_array_equal(scene_interior_mask(scene), expected)
    assert expected.sum() > 50
