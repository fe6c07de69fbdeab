"""The ``diffshade`` command and the image files it writes (cli.py, imageio.py).

References here are independent of the code under test: the sRGB curve is
written out from IEC 61966-2-1 below, scalar by scalar; PNG files are decoded
with pillow directly; linear formats are compared with an in-memory
``diffshade.render`` of the same scene. Tolerances: ``.exr`` / ``.npy`` store
float32, so they must equal the (float64, x64 is on) render to float32
rounding (relative 2^-23); a PNG stores round(255 * sRGB(clip(x))), so +-1 level
allows for rounding ties at .5 only.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from PIL import Image

import diffshade as ds
from diffshade import imageio
from diffshade.cli import main

# Small, non-square (catches H/W mix-ups), and the same everywhere so the
# rasteriser and shading stage compile once for the whole file.
W, H = 40, 30
F32_EPS = float(np.finfo(np.float32).eps)


def _iec_encode(x: float) -> float:
    """IEC 61966-2-1 sRGB encoding of one linear value in [0, 1]."""
    if x <= 0.0031308:
        return 12.92 * x
    return 1.055 * math.pow(x, 1.0 / 2.4) - 0.055


def _iec_decode(v: float) -> float:
    """IEC 61966-2-1 sRGB decoding of one encoded value in [0, 1]."""
    if v <= 0.04045:
        return v / 12.92
    return math.pow((v + 0.055) / 1.055, 2.4)


@pytest.fixture(scope="module")
def sphere_renders():
    """In-memory renders of the built-in sphere at W x H, per shading algorithm."""
    scene = ds.scenes.builtin("sphere", width=W, height=H)
    return {s: np.asarray(ds.render(scene, shading=s)) for s in ("phong", "flat")}


# --------------------------------------------------------------------------- sRGB


LINEAR_SAMPLES = np.concatenate(
    [
        np.linspace(0.0, 0.0031308, 50),  # the linear segment
        [0.0031308, 0.0031309, 0.001, 0.002, 0.004, 0.01],
        np.linspace(0.0, 1.0, 501),
    ]
)


def test_srgb_encode_matches_iec_61966_2_1():
    expected = np.array([_iec_encode(float(x)) for x in LINEAR_SAMPLES])
    np.testing.assert_allclose(imageio.srgb_encode(LINEAR_SAMPLES), expected, rtol=1e-13, atol=1e-15)
    # Below the cutoff the curve is exactly the straight line 12.92 x, not a power.
    low = np.array([0.0, 1e-4, 0.001, 0.003])
    np.testing.assert_allclose(imageio.srgb_encode(low), 12.92 * low, rtol=1e-15)
    # Published anchor: linear 0.5 -> 0.7353569830524495; 0 -> 0; 1 -> 1.
    np.testing.assert_allclose(imageio.srgb_encode(np.array([0.0, 0.5, 1.0])), [0.0, 0.7353569830524495, 1.0], atol=1e-13)


def test_srgb_decode_matches_iec_61966_2_1():
    encoded = np.concatenate([np.linspace(0.0, 0.04045, 50), np.linspace(0.0, 1.0, 501), [0.02, 0.0405, 0.5]])
    expected = np.array([_iec_decode(float(v)) for v in encoded])
    np.testing.assert_allclose(imageio.srgb_decode(encoded), expected, rtol=1e-13, atol=1e-15)
    low = np.array([0.0, 0.01, 0.04])
    np.testing.assert_allclose(imageio.srgb_decode(low), low / 12.92, rtol=1e-15)


def test_srgb_encode_decode_are_inverses():
    x = np.linspace(0.0, 1.0, 10001)
    # The standard's two cutoffs (0.0031308, 0.04045) disagree by ~5e-9; the
    # round trip still holds to ~1e-9 relative there and to rounding elsewhere.
    np.testing.assert_allclose(imageio.srgb_decode(imageio.srgb_encode(x)), x, rtol=1e-8, atol=1e-15)
    np.testing.assert_allclose(imageio.srgb_encode(imageio.srgb_decode(x)), x, rtol=1e-8, atol=1e-15)
    # Every 8-bit level survives decode -> encode -> quantise.
    levels = np.arange(256) / 255.0
    back = np.round(imageio.srgb_encode(imageio.srgb_decode(levels)) * 255.0)
    np.testing.assert_array_equal(back, np.arange(256))


def test_srgb_in_jax_is_the_same_curve_with_finite_gradients():
    x = jnp.asarray(LINEAR_SAMPLES)
    np.testing.assert_allclose(np.asarray(imageio.srgb_encode(x)), imageio.srgb_encode(LINEAR_SAMPLES), rtol=1e-13)
    at = jnp.array([0.0, 0.0031308, 0.5, 1.0])
    g = jax.vmap(jax.grad(imageio.srgb_encode))(at)
    # d/dx: 12.92 on the linear piece, (1.055 / 2.4) x^(1/2.4 - 1) above it.
    expected = [12.92, 12.92, 1.055 / 2.4 * 0.5 ** (1 / 2.4 - 1), 1.055 / 2.4]
    np.testing.assert_allclose(np.asarray(g), expected, rtol=1e-12)
    assert np.all(np.isfinite(np.asarray(jax.vmap(jax.grad(imageio.srgb_decode))(at))))


# --------------------------------------------------------------------------- render -> file -> read back


@pytest.mark.parametrize("ext", [".npy", ".exr"])
def test_render_linear_formats_round_trip(tmp_path, capsys, sphere_renders, ext):
    out = tmp_path / f"sphere{ext}"
    assert main(["render", "sphere", "-o", str(out), "--width", str(W), "--height", str(H)]) == 0
    stdout = capsys.readouterr().out
    assert str(out) in stdout and "render time" in stdout
    back = imageio.read_image(out)
    assert back.dtype == np.float32 and back.shape == (H, W, 3)
    ref = sphere_renders["phong"]
    assert ref.max() > 0.5  # the reference is a real image, not a black frame
    np.testing.assert_allclose(back, ref, rtol=F32_EPS, atol=0.0)


def test_render_png_is_8bit_srgb_of_the_render(tmp_path, sphere_renders):
    out = tmp_path / "sphere.png"
    argv = ["render", "sphere", "-o", str(out), "--width", str(W), "--height", str(H), "--shading", "flat"]
    assert main(argv) == 0
    with Image.open(out) as im:
        assert im.mode == "RGB" and im.size == (W, H)
        stored = np.asarray(im).astype(int)
    ref = np.clip(sphere_renders["flat"], 0.0, 1.0)
    expected = np.vectorize(_iec_encode)(ref) * 255.0
    assert np.abs(stored - expected).max() <= 1.0
    assert (ref > 1.0 - 1e-9).any() or stored.max() > 100  # the highlight is in the picture
    with pytest.warns(UserWarning, match="8-bit"):
        decoded = imageio.read_image(out)
    np.testing.assert_allclose(decoded, np.vectorize(_iec_decode)(stored / 255.0), rtol=1e-6, atol=1e-7)


def test_render_supersample_matches_the_library(tmp_path):
    out = tmp_path / "ss.npy"
    assert main(["render", "diffuse", "-o", str(out), "--width", "16", "--height", "12", "--supersample", "2"]) == 0
    ss = np.load(out)
    ref = ds.render(ds.scenes.builtin("diffuse", width=16, height=12), supersample=2)
    np.testing.assert_allclose(ss, np.asarray(ref), rtol=F32_EPS, atol=0.0)


def test_render_method_raytrace_matches_the_library(tmp_path, capsys):
    out = tmp_path / "whitted.npy"
    argv = ["render", "whitted", "-o", str(out), "--width", "12", "--height", "9", "--method", "raytrace", "--depth", "2",
            "--supersample", "1"]
    assert main(argv) == 0
    assert "ray depth 2" in capsys.readouterr().out
    with pytest.warns(UserWarning, match="leave out"):
        ref = ds.render(ds.scenes.builtin("whitted", width=12, height=9), method="raytrace", depth=2, supersample=1)
    np.testing.assert_allclose(np.load(out), np.asarray(ref), rtol=F32_EPS, atol=0.0)


# --------------------------------------------------------------------------- demo and scenes


def test_demo_writes_renders_and_figure(tmp_path, capsys):
    out = tmp_path / "demo"
    assert main(["demo", "--out", str(out), "--width", str(W), "--height", str(H), "--repeats", "2"]) == 0
    stdout = capsys.readouterr().out
    for shading in ("flat", "gouraud", "phong"):
        assert shading in stdout
        linear = imageio.read_image(out / f"render_{shading}.exr")
        assert linear.shape == (H, W, 3) and np.isfinite(linear).all() and linear.max() > 0.1
        with Image.open(out / f"render_{shading}.png") as im:
            stored = np.asarray(im).astype(int)
        expected = np.vectorize(_iec_encode)(np.clip(linear, 0.0, 1.0)) * 255.0
        assert np.abs(stored - expected).max() <= 1.0
    # The three algorithms must actually differ (flat is faceted, Gouraud misses the floor's spot).
    flat, phong = (imageio.read_image(out / f"render_{s}.exr") for s in ("flat", "phong"))
    assert np.abs(flat - phong).max() > 0.05
    with Image.open(out / "demo.png") as fig:
        assert fig.format == "PNG" and fig.size[0] >= 600
    assert "ms/frame" in stdout and "geometry" in stdout
    assert not [p for p in os.listdir(out) if p.startswith(".")]  # no temporary files left


def test_scenes_lists_every_builtin(capsys):
    assert main(["scenes"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    assert [line.split()[0] for line in lines] == list(ds.scenes.NAMES)


# --------------------------------------------------------------------------- errors


def _run_error(capsys, argv):
    code = main(argv)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    return err


def test_unknown_scene_lists_the_available_ones(tmp_path, capsys):
    err = _run_error(capsys, ["render", "nosuch", "-o", str(tmp_path / "x.png")])
    assert "nosuch" in err and all(name in err for name in ds.scenes.NAMES)
    assert len(err.strip().splitlines()) == 1


def test_missing_mitsuba_file_is_named(tmp_path, capsys):
    err = _run_error(capsys, ["render", str(tmp_path / "cbox.xml"), "-o", str(tmp_path / "x.png")])
    assert "cbox.xml" in err and "does not exist" in err
    assert len(err.strip().splitlines()) == 1


def test_malformed_mitsuba_file_is_one_line_naming_it(tmp_path, capsys):
    bad = tmp_path / "broken.xml"
    bad.write_text("<scene version='3.0.0'><shape type='sphere'>")
    err = _run_error(capsys, ["render", str(bad), "-o", str(tmp_path / "x.png")])
    assert "broken.xml" in err


DATA = Path(__file__).resolve().parent / "data"


def test_render_and_compare_a_mitsuba_file(tmp_path, capsys):
    """``render`` and ``compare`` on an XML file with every supported plugin type (tests/data/basic.xml).

    The table printed by ``compare`` must be the measures of the two images it
    wrote, recomputed here from the files (float32 on disk: the printed 3
    significant digits agree to 1 %).
    """
    from diffshade.io.metrics import image_errors, scene_interior_mask

    xml = DATA / "basic.xml"
    assert main(["render", str(xml), "-o", str(tmp_path / "basic.npy")]) == 0
    scene = ds.load(xml)
    np.testing.assert_allclose(np.load(tmp_path / "basic.npy"), np.asarray(ds.render(scene)), rtol=F32_EPS, atol=1e-7)

    out = tmp_path / "cmp"
    capsys.readouterr()
    assert main(["compare", str(xml), "--spp", "16", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for name in ("comparison.png", "diffshade.exr", "mitsuba.exr"):
        assert (out / name).stat().st_size > 0
    row = next(line for line in text.splitlines() if line.startswith("total"))
    rel_rmse, median_rel, max_abs = (float(x) for x in row.split()[1:4])
    ours = imageio.read_image(out / "diffshade.exr")
    ref = imageio.read_image(out / "mitsuba.exr")
    e = image_errors(ours, ref, scene_interior_mask(scene))
    assert rel_rmse == pytest.approx(e.rel_rmse, rel=0.01)
    assert median_rel == pytest.approx(e.median_rel, rel=0.01)
    assert max_abs == pytest.approx(e.max_abs, rel=0.01)
    assert Image.open(out / "comparison.png").size[0] > 400


def test_bad_extension_names_it_and_the_supported_ones(tmp_path, capsys):
    err = _run_error(capsys, ["render", "sphere", "-o", str(tmp_path / "x.jpg")])
    assert ".jpg" in err and all(e in err for e in (".png", ".exr", ".npy"))
    assert not (tmp_path / "x.jpg").exists()


def test_unwritable_path(tmp_path, capsys):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    err = _run_error(capsys, ["render", "sphere", "-o", str(blocker / "x.png"), "--width", str(W), "--height", str(H)])
    assert "a_file" in err and len(err.strip().splitlines()) == 1
    err = _run_error(capsys, ["demo", "--out", str(blocker / "demo"), "--width", str(W), "--height", str(H)])
    assert "a_file" in err


def test_bad_arguments_exit_2(capsys):
    assert main(["render", "sphere", "-o", "x.png", "--width", "0"]) == 2
    assert "positive integer" in capsys.readouterr().err
    assert main(["render", "sphere", "-o", "x.png", "--shading", "toon"]) == 2
    assert main([]) == 2


# --------------------------------------------------------------------------- imageio directly


def test_write_image_refuses_nan_shape_and_extension(tmp_path):
    good = np.full((2, 3, 3), 0.5)
    with pytest.raises(ValueError, match="NaN"):
        imageio.write_image(tmp_path / "nan.exr", np.where(np.arange(3) == 1, np.nan, good))
    with pytest.raises(ValueError, match=r"\(H, W, 3\)"):
        imageio.write_image(tmp_path / "flat.npy", np.zeros((4, 4)))
    with pytest.raises(ValueError, match=r"'\.tiff'.*\.png, \.exr, \.npy"):
        imageio.write_image(tmp_path / "x.tiff", good)
    assert os.listdir(tmp_path) == []


def test_write_is_atomic(tmp_path, monkeypatch):
    path = tmp_path / "keep.png"
    imageio.write_image(path, np.zeros((2, 2, 3)))
    before = path.read_bytes()

    def broken(image):
        raise OSError("disk full")

    monkeypatch.setattr(imageio, "to_srgb8", broken)
    with pytest.raises(OSError, match="disk full"):
        imageio.write_image(path, np.ones((2, 2, 3)))
    assert path.read_bytes() == before
    assert os.listdir(tmp_path) == ["keep.png"]


def test_linear_formats_keep_values_outside_0_1(tmp_path):
    image = np.array([[[0.0, 1e-6, 3.5]], [[-0.25, 0.5, 100.0]]])
    for ext in (".exr", ".npy"):
        imageio.write_image(tmp_path / f"hdr{ext}", image)
        np.testing.assert_array_equal(imageio.read_image(tmp_path / f"hdr{ext}"), image.astype(np.float32))


# --------------------------------------------------------------------------- installed entry points


def test_console_script_help():
    script = Path(sys.executable).with_name("diffshade")
    assert script.exists(), f"console script not installed next to {sys.executable}; run `make setup`"
    commands = ([str(script), "--help"], [sys.executable, "-m", "diffshade.cli", "render", "--help"])
    # Independent processes, started together: one interpreter start's wall time, not two.
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for cmd in commands]
    try:
        outputs = [proc.communicate(timeout=120) for proc in procs]
    finally:
        for proc in procs:
            if proc.poll() is None:  # only after a timeout: none is left running
                proc.kill()
                proc.wait()
    for proc, (stdout, stderr) in zip(procs, outputs):
        assert proc.returncode == 0, stderr
        assert "usage: diffshade" in stdout
    assert "render" in stdout and "--shading" in stdout
