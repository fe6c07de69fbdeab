"""Image error measures (metrics.py), checked on images whose errors are known in closed form.

Also the Monte Carlo agreement statistics of tests/helpers.py (``mc_agreement``),
which every Mitsuba comparison uses: checked on synthetic renders whose noise
and bias are known, for calibration (a noise-only difference passes at the rate
4 standard errors promise) and power (a 0.4 % bias fails).
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from diffshade.io.metrics import image_errors, interior_mask
from helpers import mc_agreement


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


def _noisy_render(rng, truth, sigma, heavy=False):
    """``truth`` plus zero-mean per-pixel noise of relative size ``sigma``, channels correlated as in Mitsuba."""
    shape = truth.shape[:2] + (1,)
    # Student-t with 3 degrees of freedom (scaled to unit variance) stands in for the heavy
    # tails of Monte Carlo pixels; the shared factor correlates a pixel's channels.
    z = rng.standard_t(3, size=shape) / np.sqrt(3.0) if heavy else rng.normal(size=shape)
    return truth * (1.0 + sigma * (0.8 * z + 0.2 * rng.normal(size=truth.shape)))


@pytest.mark.parametrize("heavy", [False, True])
def test_mc_agreement_is_calibrated_and_catches_a_small_bias(heavy):
    rng = np.random.default_rng(3)
    H = W = 48
    yy, xx = np.mgrid[0:H, 0:W] / H
    truth = np.stack([0.2 + xx, 0.3 + yy, 0.5 + xx * yy], axis=-1)
    mask = np.ones((H, W), dtype=bool)
    mask[:4] = False
    trials, sigma = 200, 0.02
    passed, caught, biases = 0, 0, []
    for _ in range(trials):
        b1, b2 = _noisy_render(rng, truth, sigma, heavy), _noisy_render(rng, truth, sigma, heavy)
        exact = mc_agreement(truth, b1, mask, b2=b2)
        passed += exact.within(bias=0.0, rmse=0.0)
        biases.append(exact.bias / exact.bias_se)
        caught += not mc_agreement(1.004 * truth, b1, mask, b2=b2).within(bias=0.0, rmse=0.0)
        # two noisy sides: both noises count
        a1, a2 = _noisy_render(rng, truth, sigma, heavy), _noisy_render(rng, truth, sigma, heavy)
        passed += mc_agreement(a1, b1, mask, a2=a2, b2=b2).within(bias=0.0, rmse=0.0)
    # Noise alone: each of the two 4-sigma bounds fails about 6e-5 of the time for a Gaussian
    # estimate; heavy tails and the estimated standard errors make it larger, still below
    # 1 % over 400 comparisons (binomial: 4 failures are already unlikely at the nominal rate).
    assert passed >= 2 * trials - 4, passed
    # The bias in units of its standard error is a standard normal (mean 0, sd 1 to 15 %).
    assert abs(np.mean(biases)) < 0.3 and 0.85 < np.std(biases) < 1.15, (np.mean(biases), np.std(biases))
    # A 0.4 % bias is 0.004 / (0.02 / sqrt(2 x 1920 pixels) ~ 3e-4) ~ 12 standard errors: always caught.
    assert caught == trials


def test_mc_agreement_excess_estimates_the_systematic_rmse():
    # A known systematic error, 1 % relative RMSE of alternating sign (no mean), under 2 %
    # pixel noise: the excess recovers 1e-2 ** 2 to within its standard error.
    rng = np.random.default_rng(5)
    truth = np.full((64, 64, 3), 0.5)
    pattern = np.where((np.arange(64)[:, None] + np.arange(64)[None]) % 2 == 0, 1.01, 0.99)[..., None]
    b1, b2 = _noisy_render(rng, truth, 0.02), _noisy_render(rng, truth, 0.02)
    agreement = mc_agreement(truth * pattern, b1, np.ones((64, 64), bool), b2=b2)
    assert abs(agreement.excess - 1e-4) < 4 * agreement.excess_se and agreement.excess_se < 2e-5, agreement
    assert abs(agreement.bias) < 4 * agreement.bias_se  # the pattern has no mean
    assert agreement.within(bias=0.0, rmse=1.2e-2) and not agreement.within(bias=0.0, rmse=0.5e-2)
