"""The ``fits/`` scripts, run in-process in ``--quick`` mode, against the truth they hide.

Each script's ``main(argv)`` renders a target whose material or light values
are known (the built-in scenes), fits them from a wrong start with
``diffshade.fit`` and returns what it found. References and tolerances:

- noise-free diffshade targets: the truth, to 1e-6 relative (issue 4's bar for
  float64; measured ~1e-14, float64 rounding through ~10 LM steps);
- Mitsuba targets: the truth within 3 % (issue 4's bar), and the fit's
  residual against Mitsuba's own noise, measured from two independently seeded
  renders (the fit must explain everything but the noise, up to the
  pixel-filter bias in the highlight);
- noisy targets: the z-scores ``(fitted - true) / stderr`` against the standard
  normal (binomial bounds on the coverage of +-2 stderr, chi-type bounds on
  the spread), and the joint two-image standard errors against the
  information-sum prediction from the single-image fits.

The scripts' compiled fits are cached by problem structure inside
``diffshade.fit``, so the second run of a script (another target, same
structure) costs no compilation. ``--help`` runs each script as ``__main__``
in this process (``runpy``): its argument parser and its entry point.
"""

from __future__ import annotations

import json
import math
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest
from helpers import FITS, fits_script

ROOT = Path(__file__).resolve().parent.parent
SCRIPTS = ("fit_phong_sphere", "fit_attenuation_floor", "fit_two_lights", "fit_noisy")

#: Issue 4: Mitsuba-rendered targets recovered within 3 %.
MITSUBA_TOLERANCE = 0.03
#: Issue 4: noise-free synthetic targets recovered to 1e-6 relative in float64.
SYNTHETIC_TOLERANCE = 1e-6


def _max_rel(values, truth) -> float:
    v, t = np.atleast_1d(np.asarray(values, float)), np.atleast_1d(np.asarray(truth, float))
    return float(np.max(np.abs(v - t) / np.abs(t)))


def _check_noise_ratio(out):
    """The fit's residual RMS over Mitsuba's per-render noise RMS (both on the fitted pixels).

    residual^2 = noise^2 + model^2, so the ratio is >= 1 up to the uncertainty of
    the noise estimate. For Gaussian noise, the rms of ~1400 pixels' differences
    (the channels' noise is correlated: same sample positions) is known to
    1/sqrt(2 * 1400) ~ 2 %; Mitsuba's is heavy-tailed (a few highlight pixels
    carry much of it) and the estimate pools seeds 0 and 1 while the residual
    sees seed 0 only (measured 0.978 at 128^2), hence the lower bound 0.9 (5 of
    the Gaussian uncertainties). The upper bound 1.25 allows a
    systematic model error of up to 0.75 of the noise (sqrt(1.25^2 - 1)): the
    2 x 2 supersampling against Mitsuba's box-filter integral in the highlight
    measures 0.48 of it at 64^2, 256 spp (ratio 1.11), the floor 0.2 (1.02).
    """
    ratio = out["residual_rms"] / out["noise_rms"]
    assert 0.9 <= ratio <= 1.25, ratio


def _binomial_cdf(k: int, n: int, p: float) -> float:
    return sum(math.comb(n, j) * p**j * (1.0 - p) ** (n - j) for j in range(k + 1))


@pytest.mark.parametrize("name", SCRIPTS)
def test_help_exits_zero(name, monkeypatch, capsys):
    """``python fits/<name>.py --help`` prints the options and exits 0 (run as ``__main__``, in this process)."""
    path = FITS / f"{name}.py"
    monkeypatch.setattr(sys, "argv", [str(path), "--help"])
    monkeypatch.chdir(ROOT)
    with pytest.raises(SystemExit) as exit_:
        runpy.run_path(str(path), run_name="__main__")
    assert exit_.value.code in (0, None), capsys.readouterr().err
    stdout = capsys.readouterr().out
    for option in ("--out", "--quick"):
        assert option in stdout


@pytest.mark.slow
def test_phong_sphere_mitsuba(tmp_path):
    out = fits_script("fit_phong_sphere").main(["--quick", "--out", str(tmp_path)])
    assert out["converged"]
    for name in ("ka", "kd", "ks", "n"):
        # measured at 64^2, 256 spp, seed 0: ka 0.07 %, kd 0.02 %, ks 0.79 %, n 0.79 %; over 6 seeds
        # the largest was 1.0 % (ks): the bias of 2 x 2 samples against the box filter, not noise
        assert _max_rel(out["fitted"][name], out["truth"][name]) <= MITSUBA_TOLERANCE, name
    _check_noise_ratio(out)
    # the seed-to-seed spread of a value is the noise's effect on it; below 1 % the 3 % bar is
    # "within Mitsuba's noise" with room (measured over 6 seeds at 64^2, 256 spp: ks 0.27 %, n 0.07 %)
    for name in ("ks", "n"):
        assert np.all(np.atleast_1d(out["seed_spread"][name]) / np.atleast_1d(out["truth"][name]) < 0.01)
    data = json.loads((tmp_path / "fit.json").read_text())
    assert data["params"]["n"] == pytest.approx(out["fitted"]["n"], rel=1e-12)  # the file holds the returned fit
    assert data["truth"]["n"] == 50.0
    assert (tmp_path / "residuals.png").stat().st_size > 0 and (tmp_path / "convergence.png").stat().st_size > 0


def test_phong_sphere_synthetic(tmp_path):
    out = fits_script("fit_phong_sphere").main(["--quick", "--target", "diffshade", "--out", str(tmp_path)])
    for name in ("ka", "kd", "ks", "n"):
        assert _max_rel(out["fitted"][name], out["truth"][name]) <= SYNTHETIC_TOLERANCE, name


@pytest.mark.slow
def test_attenuation_floor_mitsuba(tmp_path):
    out = fits_script("fit_attenuation_floor").main(["--quick", "--out", str(tmp_path)])
    assert out["converged"]["alone"] and out["converged"]["with_kd"]
    truth = out["truth"]
    # c, l, q alone: measured at 64^2, 4 x 4 samples: c 0.8 %, l 0.4 %, q 0.2 %
    assert _max_rel(out["fitted"]["alone"]["attenuation"], truth["attenuation"]) <= MITSUBA_TOLERANCE
    # with kd the sum is held at the start's 0.3 + 0.3 + 0.3 (exactly: it is the map's constant) ...
    assert out["held_sum"] == pytest.approx(0.9, rel=1e-12)
    assert any("c + l + q" in c for c in out["conventions"])
    # ... so the shape c:l:q is the truth's and kd carries the scale: kd_true * 0.9 / 1.0
    assert np.allclose(truth["kd_expected"], 0.6 * 0.9 / 1.0, rtol=1e-15)
    assert _max_rel(out["fitted"]["shape"], truth["shape"]) <= MITSUBA_TOLERANCE
    assert _max_rel(out["fitted"]["with_kd"]["kd"], truth["kd_expected"]) <= MITSUBA_TOLERANCE
    _check_noise_ratio(out)


def test_attenuation_floor_synthetic(tmp_path):
    out = fits_script("fit_attenuation_floor").main(["--quick", "--target", "diffshade", "--out", str(tmp_path)])
    truth = out["truth"]
    assert _max_rel(out["fitted"]["alone"]["attenuation"], truth["attenuation"]) <= SYNTHETIC_TOLERANCE
    assert _max_rel(out["fitted"]["shape"], truth["shape"]) <= SYNTHETIC_TOLERANCE
    assert _max_rel(out["fitted"]["with_kd"]["kd"], truth["kd_expected"]) <= SYNTHETIC_TOLERANCE
    data = json.loads((tmp_path / "fit.json").read_text())
    assert data["with_kd"]["conventions"] and data["truth"]["attenuation"] == [0.2, 0.5, 0.3]


@pytest.mark.slow
def test_two_lights(tmp_path):
    out = fits_script("fit_two_lights").main(["--quick", "--out", str(tmp_path)])
    assert all(out["converged"].values())
    se = out["stderr"]
    # the claim: the joint fit is tighter than either image alone, in every coordinate
    assert np.all(se["joint"] < np.minimum(se["a"], se["b"]))
    # independent images add information, F_joint = F_a + F_b (F = s^2 C^-1 of each single fit).
    # The Jacobians behind the three covariances are taken at three optima that differ by about a
    # standard error (~1e-3 relative), so F differs by ~1e-3: 1 % is ten times that (measured 1.5e-4).
    assert np.allclose(se["joint"], se["predicted_joint"], rtol=0.01)
    # calibrated errors: |z| > 4.5 has probability 7e-6 per coordinate for a normal z
    assert np.all(np.abs(out["errors"]["z"]) <= 4.5), out["errors"]["z"]
    # the noise estimate s from ~3000 weighted residuals: relative s.d. 1/sqrt(2 m) ~ 1.3 %, 5 % is ~4 of it
    for s in out["sigma_estimates"].values():
        assert s == pytest.approx(0.02, rel=0.05)


def test_two_lights_synthetic(tmp_path):
    out = fits_script("fit_two_lights").main(["--quick", "--sigma", "0", "--out", str(tmp_path)])
    assert np.max(out["errors"]["relative"]) <= SYNTHETIC_TOLERANCE


@pytest.mark.slow
def test_noisy_calibration(tmp_path):
    out = fits_script("fit_noisy").main(["--quick", "--out", str(tmp_path)])
    draws, labels = out["draws"], out["labels"]
    assert draws >= 40 and out["converged"] == draws
    # Coverage of +-2 stderr: for calibrated errors the count of covered draws is Binomial(draws,
    # 0.9545) per coordinate. Family-wise false-alarm rate 1e-3 over the coordinates: each count must
    # not lie in a tail of probability <= 1e-3 / p (at 40 draws and 10 coordinates: >= 32 of 40).
    p = math.erf(2.0 / math.sqrt(2.0))
    alpha = 1e-3 / len(labels)
    k_min = next(k for k in range(draws + 1) if _binomial_cdf(k, draws, p) > alpha)
    for label in labels:
        assert round(out["coverage"][label] * draws) >= k_min, (label, out["coverage"][label], k_min)
    # The mean stderr against the empirical spread of the fitted values: the sample s.d. of N normal
    # values has relative s.d. 1/sqrt(2 (N - 1)) (0.113 at N = 40); 4 of those on either side keeps
    # the family-wise false-alarm rate near 1e-3, and still fails for errors off by a factor ~2.
    band = 4.0 / math.sqrt(2.0 * (draws - 1))
    for label in labels:
        ratio = out["mean_stderr"][label] / out["spread"][label]
        assert 1.0 - band <= ratio <= 1.0 + band, (label, ratio)
    # the fit's noise estimate: each from ~1700 residuals (s.d. ~1.7 %), their mean over 40 draws ~0.3 %
    assert np.mean(out["sigma_estimates"]) == pytest.approx(0.02, rel=0.02)
    assert (tmp_path / "z_scores.png").stat().st_size > 0
