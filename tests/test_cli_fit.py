"""``diffshade fit`` and ``diffshade demo`` on the command line (cli.py), and the fit figures (fitplots.py).

References are independent of the code under test: the target is rendered by
``diffshade.render`` from ``tests/data/basic.xml`` with the ball's material
replaced by known values (``TRUTH``), and the CLI fits it back from the XML's
own values; the sRGB quantisation figures are recomputed here from IEC
61966-2-1 written out scalar by scalar; the demo's printed fits are compared
with the built-in sphere's material read here, not with the printed "true"
column.

Every fit here uses the same parameters, mask, film and progress reporting, so
the solver compiles once for the whole file (fit.py caches it by problem and
shapes; ``--quiet`` would compile a loop without the progress callback).
"""

from __future__ import annotations

import json
import math
import os
import re
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import diffshade as ds
from diffshade import imageio
from diffshade.cli import main
from diffshade.scene.materials import Phong

DATA = Path(__file__).resolve().parent / "data"
XML = DATA / "basic.xml"
PARAMS = "ball.ka,ball.kd,ball.ks,ball.n"

# The ball's true material (basic.xml starts it at ka (0.1, 0.2, 0.3), kd (0.6, 0.4, 0.2),
# ks 0.3, n 40). Chosen so that no ball pixel exceeds 1 (max 0.70: a PNG does not clip it)
# and ka, which only the 0.05 ambient light shows, still moves every pixel by >= 0.03.
TRUTH = {
    "ball.ka": (0.6, 0.7, 0.8),
    "ball.kd": (0.2, 0.15, 0.1),
    "ball.ks": (0.03, 0.025, 0.02),
    "ball.n": 20.0,
}
CONTRACT_KEYS = ("params", "stderr", "loss", "iterations", "seconds", "converged")


def _iec_encode(x: float) -> float:
    """IEC 61966-2-1 sRGB encoding of one linear value in [0, 1]."""
    return 12.92 * x if x <= 0.0031308 else 1.055 * math.pow(x, 1.0 / 2.4) - 0.055


def _iec_decode(v: float) -> float:
    """IEC 61966-2-1 sRGB decoding of one encoded value in [0, 1]."""
    return v / 12.92 if v <= 0.04045 else math.pow((v + 0.055) / 1.055, 2.4)


@pytest.fixture(scope="module")
def targets(tmp_path_factory):
    """The true render of basic.xml as .exr, .npy and .png, and the ball's pixels as a mask file."""
    folder = tmp_path_factory.mktemp("targets")
    scene = ds.load(XML)
    names = [s.name for s in scene.shapes]
    k = names.index("ball")
    materials = list(scene.params.materials)
    old = materials[k]
    materials[k] = Phong(
        kd=TRUTH["ball.kd"], ks=TRUTH["ball.ks"], n=TRUTH["ball.n"], ka=TRUTH["ball.ka"], form=old.form
    )
    truth_scene = scene.with_params(scene.params._replace(materials=tuple(materials)))
    renderer = ds.prepare(truth_scene)
    image = np.asarray(renderer(truth_scene.params))
    ball = (np.asarray(renderer.gbuffer.material_id) == k) & np.asarray(renderer.gbuffer.hit)
    assert ball.sum() >= 20 and image[ball].max() < 1.0  # the premises of TRUTH's comment
    paths = {ext: folder / f"target.{ext}" for ext in ("exr", "npy", "png")}
    for path in paths.values():
        imageio.write_image(path, image)
    mask = folder / "ball.npy"
    np.save(mask, ball)
    return SimpleNamespace(image=image, paths=paths, mask=mask, shape=image.shape, ball=ball)


def _fit(tmp_path, target, *extra, out="fit.json"):
    out = tmp_path / out
    argv = ["fit", str(XML), str(target), "--params", PARAMS, "--out", str(out), *extra]
    return main(argv), out


def _run_error(capsys, argv):
    code = main(argv)
    captured = capsys.readouterr()
    assert code == 2, captured.err
    assert "Traceback" not in captured.err
    assert not re.search(r"^step ", captured.err, flags=re.M), "the fit must not have started"
    error_lines = [line for line in captured.err.splitlines() if line.startswith("diffshade: error")]
    assert len(error_lines) == 1, captured.err
    return error_lines[0]


def _relative_errors(params: dict) -> dict:
    return {k: np.abs(np.asarray(params[k]) - np.asarray(v)) / np.abs(np.asarray(v)) for k, v in TRUTH.items()}


# --------------------------------------------------------------------------- fits that work


@pytest.mark.parametrize("ext", ["exr", "npy"])
def test_fit_recovers_the_values_a_linear_target_was_rendered_with(tmp_path, capsys, targets, ext):
    code, out = _fit(tmp_path, targets.paths[ext], "--mask", str(targets.mask))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    data = json.loads(out.read_text())
    for key in CONTRACT_KEYS:
        assert key in data, key
    assert data["converged"] is True and data["identifiable"] is True
    for name in ("ball.ka", "ball.kd", "ball.ks"):  # colour values as [r, g, b] lists
        assert isinstance(data["params"][name], list) and len(data["params"][name]) == 3
        assert isinstance(data["stderr"][name], list) and len(data["stderr"][name]) == 3
    assert isinstance(data["params"]["ball.n"], float)
    assert data["options"]["fitted_pixels"] == int(targets.ball.sum())
    # The target is stored in float32 (rounding <= 2^-24 relative a pixel); the fit's own
    # stderr, which measures that rounding's effect, is <= 2.6e-7 relative here, so 1e-6
    # is 4 standard errors: a noise-free target is recovered to float64 least squares.
    for name, rel in _relative_errors(data["params"]).items():
        assert np.all(rel < 1e-6), (name, rel)
    # One progress line per solver step on stderr, then the summary on stdout.
    steps = re.findall(r"^step +(\d+) +loss ", captured.err, flags=re.M)
    assert [int(s) for s in steps] == list(range(1, data["iterations"] + 1))
    assert "converged in" in captured.out and str(out) in captured.out
    assert not [p for p in os.listdir(tmp_path) if p.startswith(".")]  # atomic: no temporary left


def test_fit_png_target_warns_with_the_quantisation_and_recovers_to_it(tmp_path, capsys, targets):
    code, out = _fit(tmp_path, targets.paths["png"], "--mask", str(targets.mask))
    captured = capsys.readouterr()
    assert code == 0, captured.err
    warning = next(line for line in captured.err.splitlines() if "8-bit" in line)
    # Half a level of 8-bit sRGB at linear 0.5, from the IEC curve: decode(encode(0.5) +- 0.5/255).
    v = _iec_encode(0.5)
    q = max(0.5 - _iec_decode(v - 0.5 / 255), _iec_decode(v + 0.5 / 255) - 0.5) / 0.5
    assert 0.005 < q < 0.007  # what "about half a percent at mid-grey" means
    assert f"up to {100 * q:.2g}% at linear 0.5" in warning
    data = json.loads(out.read_text())
    rel = _relative_errors(data["params"])
    for name, value in data["params"].items():
        err = np.abs(np.asarray(value) - np.asarray(TRUTH[name]))
        # Quantisation acts as noise of about a third of a level RMS; the Gauss-Newton
        # stderr estimates its effect from the residuals (measured: errors <= 1.3 stderr).
        # 4 stderr: a chance failure over 10 coordinates has probability ~6e-4.
        assert np.all(err <= 4.0 * np.asarray(data["stderr"][name])), (name, err, data["stderr"][name])
        # A PNG's relative quantisation is 0.6% at linear 0.5 and 2.3% at 0.03, the ball's
        # shadowed pixels (ka alone): parameters must come back to that order, 2e-2.
        assert np.all(rel[name] < 2e-2), (name, rel[name])


def test_fit_plot_writes_convergence_and_residual_figures(tmp_path, capsys, targets):
    from matplotlib.image import imread

    plots = tmp_path / "plots"
    code, out = _fit(tmp_path, targets.paths["npy"], "--mask", str(targets.mask), "--plot", str(plots))
    assert code == 0, capsys.readouterr().err
    for name in ("convergence.png", "residuals.png"):
        image = imread(plots / name)
        # RGBA, landscape, and not a blank canvas
        assert image.ndim == 3 and image.shape[2] == 4 and image.shape[1] >= 1000 and image.shape[0] >= 250, image.shape
        assert image[..., :3].std() > 0.05
    assert out.exists()


# --------------------------------------------------------------------------- errors, before any fitting


def _write_npy(tmp_path, name, array):
    path = tmp_path / name
    np.save(path, np.asarray(array, dtype=np.float32))
    return path


@pytest.mark.parametrize(
    "case, expected",
    [
        ("wrong_size", "40 x 24"),
        ("nan", "non-finite"),
        ("negative", "negative"),
        ("all_zero", "all zero"),
        ("garbage_exr", "cannot read target"),
        ("unknown_extension", "unsupported image format '.tiff'"),
        ("missing", "does not exist"),
        ("integer_npy", "holds uint8 values"),
    ],
)
def test_bad_targets_exit_2_naming_the_problem(tmp_path, capsys, targets, case, expected):
    good = targets.image
    if case == "wrong_size":
        target = _write_npy(tmp_path, "small.npy", good[:10, :12])
    elif case == "nan":
        bad = good.copy()
        bad[3, 4, 1] = np.nan
        target = _write_npy(tmp_path, "nan.npy", bad)
    elif case == "negative":
        target = _write_npy(tmp_path, "neg.npy", good - 0.5)
    elif case == "all_zero":
        target = _write_npy(tmp_path, "zero.npy", np.zeros_like(good))
    elif case == "garbage_exr":
        target = tmp_path / "garbage.exr"
        target.write_bytes(b"this is not an OpenEXR file")
    elif case == "integer_npy":  # 8-bit counts are not radiance: refused, not fitted
        target = tmp_path / "counts.npy"
        np.save(target, np.round(np.clip(good, 0, 1) * 255).astype(np.uint8))
    elif case == "unknown_extension":
        target = tmp_path / "target.tiff"
        target.write_bytes(b"\x00")
    else:
        target = tmp_path / "nowhere.npy"
    out = tmp_path / "fit.json"
    line = _run_error(capsys, ["fit", str(XML), str(target), "--params", PARAMS, "--out", str(out)])
    assert expected in line, line
    assert not out.exists()


def test_unknown_or_ambiguous_parameter_exits_2(tmp_path, capsys, targets):
    out = str(tmp_path / "fit.json")
    line = _run_error(capsys, ["fit", str(XML), str(targets.paths["npy"]), "--params", "ball.kd,ball.shine", "--out", out])
    assert "'ball.shine'" in line and "kd" in line  # names the bad name and the fields allowed
    # basic.xml has six shapes: a bare name must say which ids exist
    line = _run_error(capsys, ["fit", str(XML), str(targets.paths["npy"]), "--params", "kd", "--out", out])
    assert "ambiguous" in line and "ball" in line and "floor" in line
    line = _run_error(capsys, ["fit", str(XML), str(targets.paths["npy"]), "--params", "ball.kd,,ball.n", "--out", out])
    assert "--params" in line


def test_unwritable_out_is_refused_before_anything_else(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    missing_target = tmp_path / "not_there.exr"
    # The target does not exist either: the error must be about --out, found first.
    line = _run_error(capsys, ["fit", str(XML), str(missing_target), "--params", PARAMS, "--out", str(blocker / "fit.json")])
    assert "a_file" in line and "not_there" not in line
    line = _run_error(capsys, ["fit", str(XML), str(missing_target), "--params", PARAMS, "--out", str(tmp_path / "fit.jsn")])
    assert "fit.jsn" in line and ".json" in line
    line = _run_error(
        capsys,
        ["fit", str(XML), str(missing_target), "--params", PARAMS, "--out", str(tmp_path / "f.json"), "--plot", str(blocker)],
    )
    assert "a_file" in line
    assert not (tmp_path / "f.json").exists()


@pytest.mark.parametrize(
    "mask, expected",
    [("wrong_shape", "(24, 40)"), ("not_boolean", "0/1"), ("bogus", "covered"), ("absent.npy", "does not exist")],
)
def test_bad_masks_exit_2(tmp_path, capsys, targets, mask, expected):
    if mask == "wrong_shape":
        path = tmp_path / "m.npy"
        np.save(path, np.ones((24, 41), dtype=bool))
        mask = str(path)
    elif mask == "not_boolean":
        path = tmp_path / "m.npy"
        np.save(path, np.full((24, 40), 2.0))
        mask = str(path)
    elif mask == "absent.npy":
        mask = str(tmp_path / "absent.npy")
    line = _run_error(
        capsys, ["fit", str(XML), str(targets.paths["npy"]), "--params", PARAMS, "--out", str(tmp_path / "f.json"), "--mask", mask]
    )
    assert expected in line, line


# --------------------------------------------------------------------------- the demo


def test_demo_fits_a_mitsuba_render_within_three_percent(tmp_path, capsys):
    out = tmp_path / "demo"
    argv = ["demo", "--out", str(out), "--fit-only", "--width", "64", "--height", "48", "--spp", "64"]
    assert main(argv) == 0
    text = capsys.readouterr().out
    m = ds.scenes.builtin("sphere").shapes[0].material
    truth = {"ka": np.asarray(m.ka), "kd": np.asarray(m.kd), "ks": np.asarray(m.ks), "n": np.asarray([float(m.n)])}
    rows = dict(re.findall(r"^(k[ads]\[[rgb]\]|n) +\S+ +\S+ +(\S+) ", text, flags=re.M))
    assert len(rows) == 10, text
    for name, values in truth.items():
        for c, true in enumerate(values):
            label = name if name == "n" else f"{name}[{'rgb'[c]}]"
            fitted = float(rows[label])
            # Issue 4: Mitsuba targets are recovered within 3%. At 64x48, 2 x 64 spp the
            # measured worst is n at 0.5% (Mitsuba's noise 0.2%, the box filter vs 2x2 samples).
            assert abs(fitted - true) <= 0.03 * abs(true), (label, fitted, true)
    data = json.loads((out / "fit.json").read_text())
    assert data["converged"] is True and set(data["params"]) == {"ka", "kd", "ks", "n"}
    assert data["mitsuba"]["noise_rel_rmse"] < 0.01  # below 1%, as the demo claims
    from matplotlib.image import imread

    figure = imread(out / "demo.png")
    assert figure.shape[1] >= 1600 and figure[..., :3].std() > 0.05


# --------------------------------------------------------------------------- fitplots on known histories


def _history_result():
    """A FitResult-shaped record of three steps with values chosen by hand."""
    history = [
        {"step": 0, "loss": 1e-2, "params": {"kd": np.array([0.5, 0.5, 0.5]), "n": 5.0}},
        {"step": 1, "loss": 1e-4, "params": {"kd": np.array([0.7, 0.3, 0.1]), "n": 40.0}},
        {"step": 2, "loss": 0.0, "params": {"kd": np.array([0.8, 0.25, 0.2]), "n": 50.0}},
    ]
    return SimpleNamespace(history=history, params=history[-1]["params"], converged=True, iterations=2, solver="lm")


def test_relative_changes_of_a_known_history():
    from diffshade.fit.plots import relative_changes

    labels, steps, changes = relative_changes(_history_result())
    assert labels == ["kd[r]", "kd[g]", "kd[b]", "n"]
    np.testing.assert_array_equal(steps, [0, 1, 2])
    # |x_k - x_final| / |x_final| worked by hand
    expected = [[0.3 / 0.8, 0.25 / 0.25, 0.3 / 0.2, 45 / 50], [0.1 / 0.8, 0.05 / 0.25, 0.1 / 0.2, 10 / 50], [0, 0, 0, 0]]
    np.testing.assert_allclose(changes, expected, rtol=1e-12, atol=1e-15)
    # against a truth (n missing: the final value stands in)
    _, _, to_truth = relative_changes(_history_result(), {"kd": 0.4})
    np.testing.assert_allclose(to_truth[:, 0], [0.1 / 0.4, 0.3 / 0.4, 0.4 / 0.4], rtol=1e-12)
    np.testing.assert_allclose(to_truth[:, 3], [45 / 50, 10 / 50, 0.0], rtol=1e-12)


def test_residual_gain_is_the_power_of_ten_that_shows_the_residual():
    from diffshade.fit.plots import residual_gain

    target = np.ones((10, 10, 3))
    residual = np.full((10, 10, 3), 0.002)  # 99th percentile 0.002 of a peak of 1: 500 -> 100
    assert residual_gain(residual, target) == 100.0
    residual[0, 0] = 0.5  # one outlier pixel (1% of them) does not move the 99th percentile
    assert residual_gain(residual, target) == 100.0
    assert residual_gain(np.zeros_like(target), target) == 1.0  # exact fit: no magnification
    assert residual_gain(np.full_like(target, 3.0), target) == 1.0  # never below 1


def test_fit_figures_of_a_known_history_are_written(tmp_path):
    from matplotlib.image import imread

    from diffshade.fit.plots import convergence_figure, demo_figure, residual_figure

    result = _history_result()
    convergence_figure(result, tmp_path / "c.png")  # a zero loss must not break the log axis
    target = np.random.default_rng(0).uniform(0.1, 0.9, (12, 16, 3))
    fitted = target + 0.01
    mask = np.zeros((12, 16), bool)
    mask[2:10, 3:13] = True
    residual_figure(target, fitted, tmp_path / "r.png", masks=mask)
    demo_figure(target, fitted, result, tmp_path / "d.png", mask=mask, truth={"kd": 0.4, "n": 50.0})
    for name in ("c.png", "r.png", "d.png"):
        assert imread(tmp_path / name).shape[2] == 4
    with pytest.raises(ValueError, match="2 targets but 1 renders"):
        residual_figure([target, target], [fitted], tmp_path / "x.png")
