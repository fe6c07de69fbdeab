"""Bad input, one case per line: the exception type and a phrase of its message (issue "nothing silent").

Each case was once accepted silently or with a misleading answer (an integer
image fitted as radiance, an integer dtype rendering zeros, a fractional
supersample truncated, a negative tolerance, one value under two names); the
reference is the message a user needs, checked by its phrase. The CLI's cases
check the exit code, the one-line message and that no output file is left.
"""

from __future__ import annotations

import dataclasses

import io
import math
import re
import warnings
from contextlib import redirect_stderr

import jax.numpy as jnp
import numpy as np
import pytest

import diffshade as ds
from diffshade.cli import main


@pytest.fixture(scope="module")
def sphere():
    scene = ds.scenes.builtin("sphere", width=16, height=16)
    return scene, np.asarray(ds.render(scene, supersample=1))


def _counts(image, dtype):
    return np.round(np.clip(image, 0, 1) * 255).astype(dtype)


_TWO = ds.scenes.builtin("three_lights", width=16, height=16)
_TARGET = np.full((16, 16, 3), 0.2)
_LEFT = np.arange(16)[None, :].repeat(16, 0) < 8

# (label, call(scene, target), exception type, message phrase)
CASES = [
    ("uint8 target", lambda s, t: ds.fit(s, _counts(t, np.uint8), ["kd"]), ValueError, r"dtype uint8.*floating point.*srgb_decode"),
    ("int64 target", lambda s, t: ds.fit(s, _counts(t, np.int64), ["kd"]), ValueError, r"dtype int64.*floating point"),
    ("bool target", lambda s, t: ds.fit(s, t > 0.1, ["kd"]), ValueError, r"dtype bool.*floating point"),
    ("render dtype int32", lambda s, t: ds.render(s, dtype=jnp.int32), ValueError, r"dtype must be float32 or float64, got int32"),
    ("render dtype uint8", lambda s, t: ds.render(s, dtype=np.uint8), ValueError, r"dtype must be float32 or float64, got uint8"),
    ("render dtype complex64", lambda s, t: ds.render(s, dtype=jnp.complex64), ValueError, r"float32 or float64, got complex64"),
    ("render dtype float16", lambda s, t: ds.render(s, dtype=jnp.float16), ValueError, r"float32 or float64, got float16"),
    ("render dtype nonsense", lambda s, t: ds.render(s, dtype="nonsense"), ValueError, r"float32 or float64, got 'nonsense'"),
    ("prepare dtype int32", lambda s, t: ds.prepare(s, dtype=jnp.int32), ValueError, r"prepare: dtype must be float32"),
    ("fit dtype int32", lambda s, t: ds.fit(s, t, ["kd"], dtype=jnp.int32), ValueError, r"fit: dtype must be float32"),
    ("render supersample 2.5", lambda s, t: ds.render(s, supersample=2.5), ValueError, r"supersample must be an integer >= 1, got 2.5"),
    ("render supersample True", lambda s, t: ds.render(s, supersample=True), ValueError, r"supersample must be an integer >= 1, got True"),
    ("render supersample 0", lambda s, t: ds.render(s, supersample=0), ValueError, r"supersample must be an integer >= 1, got 0"),
    ("fit supersample 2.5", lambda s, t: ds.fit(s, t, ["kd"], supersample=2.5), ValueError, r"fit: supersample must be an integer"),
    ("fit rtol -1", lambda s, t: ds.fit(s, t, ["kd"], rtol=-1), ValueError, r"fit: rtol must be a finite number > 0, got -1"),
    ("fit rtol 0", lambda s, t: ds.fit(s, t, ["kd"], rtol=0), ValueError, r"rtol must be a finite number > 0, got 0"),
    ("fit rtol nan", lambda s, t: ds.fit(s, t, ["kd"], rtol=float("nan")), ValueError, r"rtol must be a finite number > 0, got nan"),
    ("fit atol -1", lambda s, t: ds.fit(s, t, ["kd"], atol=-1.0), ValueError, r"fit: atol must be a finite number > 0"),
    ("fit max_steps 2.5", lambda s, t: ds.fit(s, t, ["kd"], max_steps=2.5), ValueError, r"max_steps must be an integer >= 1, got 2.5"),
    ("aliased names", lambda s, t: ds.fit(s, t, ["kd", "sphere.kd"]), ValueError, r"params 'kd' and 'sphere.kd' name the same value"),
    ("aliased light names", lambda s, t: ds.fit(s, t, ["intensity", "light0.intensity"]), ValueError, r"'intensity' and 'light0.intensity' name the same"),
    ("load a dict with $params", lambda s, t: ds.load({"type": "scene"}, res=64), TypeError, r"\['res'\].*scene dict has none"),
    ("film of 100000^2", lambda s, t: ds.render(ds.scenes.builtin("sphere", width=100000, height=100000)), ValueError,
     r"a 100000 x 100000 film at 1 x 1 samples per pixel needs about .* TiB .*lower the film's width and height, or supersample"),
    ("radiosity count 10^7", lambda s, t: ds.render(_furnace(), method="radiosity", count=10**7), ValueError,
     r"radiosity with 10,00\d,\d{3} patches .* needs about .* PiB .*: lower count or raise size"),
    ("Shape(None, material)", lambda s, t: ds.Shape(None, ds.lambertian(0.5)), TypeError, r"Shape.mesh must be a diffshade Mesh .*got NoneType"),
    ("Shape(mesh, None)", lambda s, t: ds.Shape(s.shapes[0].mesh, None), TypeError, r"Shape.material must be a Phong material .*got NoneType"),
    ("Shape(mesh, material, 3)", lambda s, t: ds.Shape(s.shapes[0].mesh, ds.lambertian(0.5), 3), TypeError, r"Shape.name must be a string"),
    ("phong BSDF kd < 0", lambda s, t: ds.load(_phong_dict(diffuse_reflectance={"type": "rgb", "value": [-0.5, 0.2, 0.2]})), ValueError,
     r"bsdf type 'phong' \(id 'bsdf', in shape 'sphere' 'ball'\): phong BSDF: property 'diffuse_reflectance' must be non-negative"),
    ("mask of floats", lambda s, t: ds.fit(_TWO, _TARGET, ["floor.kd"], mask=np.full((16, 16), 0.5)), ValueError,
     r"mask must be a boolean array .*got dtype float64; for per-pixel weights pass weights="),
    ("param name not a string", lambda s, t: ds.fit(s, t, [3]), TypeError, r"params must be names .*got 3 \(int\)"),
    ("bounds for no parameter", lambda s, t: ds.fit(s, t, ["kd"], bounds={"shininess": (0, 1)}), ValueError,
     r"bounds names 'shininess', which is not a parameter"),
    ("bounds not a pair", lambda s, t: ds.fit(s, t, ["kd"], bounds={"kd": 0.5}), ValueError, r"bounds for 'kd' must be a pair \(lower, upper\), got 0.5"),
    ("bounds not a dict", lambda s, t: ds.fit(s, t, ["kd"], bounds=[(0, 1)]), TypeError, r"bounds must be a dict .*got list"),
    ("weights all zero", lambda s, t: ds.fit(_TWO, _TARGET, ["floor.kd"], weights=np.zeros((16, 16))), ValueError,
     r"weights are zero everywhere: no pixel would be fitted"),
    ("weights zero where the mask is", lambda s, t: ds.fit(_TWO, _TARGET, ["floor.kd"], mask=_LEFT, weights=~_LEFT * 1.0), ValueError,
     r"every pixel the mask selects has weight 0"),
    ("mesh without faces", lambda s, t: ds.geometry.Mesh(np.eye(3), np.zeros((0, 3), int)), ValueError,
     r"Mesh: has no faces \(3 vertices, 0 triangles\)"),
    ("phong BSDF kd NaN", lambda s, t: ds.load(_phong_dict(diffuse_reflectance={"type": "rgb", "value": [math.nan, 0.2, 0.2]})), ValueError,
     r"'ball'\): phong BSDF: property 'diffuse_reflectance' must be 3 finite values, got \[nan, 0.2, 0.2\]"),
    ("radiosity solver unknown", lambda s, t: ds.render(_furnace(), method="radiosity", solver="nope"), ValueError,
     r"radiosity solver: unknown method 'nope'; choose one of \('direct', 'jacobi'"),
    ("radiosity gather not a bool", lambda s, t: ds.radiosity.prepare(_furnace(), count=50, gather="no"), TypeError,
     r"radiosity.prepare: gather must be True or False, got 'no'"),
    ("contour visibility not a bool", lambda s, t: ds.radiosity.Contour(visibility="yes"), TypeError,
     r"Contour: visibility must be True or False, got 'yes'"),
    ("contour visibility_tol negative", lambda s, t: ds.radiosity.Contour(visibility_tol=-1e-3), ValueError,
     r"Contour: visibility_tol must be"),
    ("radiosity prepare rtol nan", lambda s, t: ds.radiosity.prepare(_furnace(), rtol=float("nan")), ValueError,
     r"prepare: rtol must be a finite number > 0, got nan"),
    ("render return_info not a bool", lambda s, t: ds.render(s, rtol=0.01, return_info="yes"), TypeError,
     r"render: return_info must be True or False, got 'yes'"),
    ("render supersample zero", lambda s, t: ds.render(s, supersample=0), ValueError,
     r"render: supersample must be"),
    ("prepare pixels outside the film", lambda s, t: ds.prepare(s, pixels=[0, 16 * 16]), ValueError,
     r"pixel indices must be 1 or more integers from 0 to 255 \(a 16 x 16 image\), got 2 of dtype int64 from 0 to 256"),
    ("radiosity cg with hemicubes", lambda s, t: ds.radiosity.prepare(_furnace(), count=50, solver="cg"), ValueError,
     r"solver 'cg' needs reciprocal form factors .*form_factors='hemicube' does not give; use solver='direct'"),
    ("one light too many", lambda s, t: _TWO.with_light(3, ds.DirectionalLight()), ValueError, r"with_light: light index 3 is out of range \(the scene has 3 lights\)"),
    ("phong BSDF exponent 0", lambda s, t: ds.load(_phong_dict(exponent=0.0)), ValueError,
     r"^cannot load Mitsuba scene dict: bsdf type 'phong' .*'ball'\): phong BSDF: property 'exponent' must be >= 1, got 0.0$"),
]


# The cases that were already handled well, kept so: (label, call(tmp folder), exception type, message phrase).
MATRIX = [
    ("scene file missing", lambda d: ds.load(d / "nope.xml"), FileNotFoundError, r"Mitsuba scene file '.*nope.xml' does not exist"),
    ("scene file empty", lambda d: ds.load(_write(d / "e.xml", "")), ValueError, r"cannot read Mitsuba scene file .*No document element found"),
    ("scene file malformed", lambda d: ds.load(_write(d / "m.xml", "<scene version='3.0.0'><shape type='sphere'>")), ValueError,
     r"cannot read Mitsuba scene file .*Start-end tags mismatch"),
    ("scene unknown shape", lambda d: ds.load(_write(d / "u.xml", "<scene version='3.0.0'><shape type='disk' id='lid'/>"
                                                    "<sensor type='perspective'/></scene>")), ValueError,
     r"unsupported shape type 'disk' \(id 'lid', at .*u.xml \(line 1.*diffshade understands shapes"),
    ("scene without sensor", lambda d: ds.load(_write(d / "n.xml", "<scene version='3.0.0'><shape type='sphere'/></scene>")), ValueError,
     r"has no sensor; diffshade needs one 'perspective' sensor"),
    ("scene not a Scene", lambda d: ds.render("sphere"), TypeError, r"prepare/render take a diffshade Scene, got str"),
    ("scene without shapes", lambda d: ds.Scene(_TWO.camera, []), ValueError, r"Scene needs at least one shape"),
    ("mesh vertices (V, 2)", lambda d: ds.geometry.Mesh(np.zeros((3, 2)), np.array([[0, 1, 2]])), ValueError, r"vertices must have shape \(V, 3\), got \(3, 2\)"),
    ("mesh face out of range", lambda d: ds.geometry.Mesh(np.zeros((3, 3)), np.array([[0, 1, 5]])), ValueError, r"face index 5 out of range for 3 vertices"),
    ("mesh NaN vertex", lambda d: ds.geometry.Mesh(np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), np.array([[0, 1, 2]])), ValueError,
     r"vertices must be finite; vertex 2 is \[nan, 1.0, 0.0\]"),
    ("mesh float faces", lambda d: ds.geometry.Mesh(np.eye(3), np.array([[0.0, 1.0, 2.0]])), ValueError, r"faces must be an integer array .*float64"),
    ("target of the wrong size", lambda d: ds.fit(_TWO, _TARGET[:8], ["floor.kd"]), ValueError, r"target is 16 x 8 pixels but the scene's camera renders 16 x 16"),
    ("target NaN", lambda d: ds.fit(_TWO, np.where(_TARGET > 0, np.nan, 0), ["floor.kd"]), ValueError, r"target holds 768 non-finite values"),
    ("target negative", lambda d: ds.fit(_TWO, _TARGET - 1.0, ["floor.kd"]), ValueError, r"target holds 768 negative values .*allow_negative=True"),
    ("target 2-D", lambda d: ds.fit(_TWO, _TARGET[..., 0], ["floor.kd"]), ValueError, r"target must be an \(H, W, 3\) image, got shape \(16, 16\)"),
    ("target all zero", lambda d: ds.fit(_TWO, 0 * _TARGET, ["floor.kd"]), ValueError, r"target is all zero: there is nothing to fit"),
    ("mask of the wrong shape", lambda d: ds.fit(_TWO, _TARGET, ["floor.kd"], mask=np.ones((8, 8), bool)), ValueError, r"mask has shape \(8, 8\), the target is \(16, 16\)"),
    ("mask empty", lambda d: ds.fit(_TWO, _TARGET, ["floor.kd"], mask=np.zeros((16, 16), bool)), ValueError, r"the mask selects no pixel"),
    ("parameter unknown", lambda d: ds.fit(_TWO, _TARGET, ["shininess"]), ValueError, r"unknown parameter 'shininess': the field must be one of ka, kd"),
    ("parameter list empty", lambda d: ds.fit(_TWO, _TARGET, []), ValueError, r"fit needs at least one parameter name"),
    ("parameter ambiguous", lambda d: ds.fit(_TWO, _TARGET, ["kd"]), ValueError, r"'kd' is ambiguous, the scene has 2 shapes; .*\['sphere', 'floor'\]"),
    ("parameter names no shape", lambda d: ds.fit(_TWO, _TARGET, ["teapot.kd"]), ValueError, r"'teapot.kd' names no shape; shape ids are \['sphere', 'floor'\]"),
    ("bound lower > upper", lambda d: ds.fit(_TWO, _TARGET, ["floor.kd"], bounds={"kd": (0.9, 0.1)}), ValueError, r"bounds for 'floor.kd' must have lower < upper, got \(0.9, 0.1\)"),
    ("bound NaN", lambda d: ds.fit(_TWO, _TARGET, ["floor.kd"], bounds={"kd": (math.nan, 1.0)}), ValueError, r"bounds for 'floor.kd' must have lower < upper, got \(nan, 1.0\)"),
    ("weights negative", lambda d: ds.fit(_TWO, _TARGET, ["floor.kd"], weights=-np.ones((16, 16))), ValueError, r"weights must be finite and >= 0"),
    ("weights NaN", lambda d: ds.fit(_TWO, _TARGET, ["floor.kd"], weights=np.full((16, 16), np.nan)), ValueError, r"weights must be finite and >= 0"),
    ("weights of the wrong shape", lambda d: ds.fit(_TWO, _TARGET, ["floor.kd"], weights=np.ones((8, 8))), ValueError, r"weights must be \(H, W\) or \(H, W, 3\)"),
    ("output format unknown", lambda d: ds.imageio.write_image(d / "out.jpg", _TARGET), ValueError, r"unsupported image format '.jpg'.*supported: .png, .exr, .npy"),
    ("output image NaN", lambda d: ds.imageio.write_image(d / "nan.exr", np.full((4, 4, 3), np.nan)), ValueError, r"image holds 48 non-finite values \(48 NaN, 0 inf\)"),
    ("output folder missing", lambda d: ds.imageio.write_image(d / "no" / "out.npy", _TARGET), FileNotFoundError,
     r"cannot write '.*out.npy': its folder '.*no' does not exist"),
    ("output JSON folder missing", lambda d: ds.io.write_json(d / "no" / "fit.json", {}), FileNotFoundError,
     r"cannot write '.*fit.json': its folder '.*no' does not exist"),
    ("output image 2-D", lambda d: ds.imageio.write_image(d / "flat.npy", np.zeros((4, 4))), ValueError, r"image must be an \(H, W, 3\) image .*got shape \(4, 4\)"),
]


def _write(path, text):
    path.write_text(text)
    return path


@pytest.mark.parametrize("label, call, kind, phrase", MATRIX, ids=[c[0] for c in MATRIX])
def test_the_inputs_handled_well_stay_so(tmp_path, label, call, kind, phrase):
    """One line per case: the exception type, a phrase of the message, and no file left behind but the inputs."""
    before = set(tmp_path.iterdir())
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(kind, match=phrase):
            call(tmp_path)
    assert set(tmp_path.iterdir()) - before <= {p for p in tmp_path.iterdir() if p.suffix == ".xml"}


def _furnace():
    from test_radiosity_render import _furnace as furnace

    return furnace()


def _phong_dict(**props):
    return {"type": "scene", "ball": {"type": "sphere", "bsdf": {"type": "phong", **props}}, "cam": {"type": "perspective"}}


@pytest.mark.parametrize(
    "name, content, phrase",
    [
        ("garbage.npy", b"\x00\x01junk" * 30, r"'.*garbage.npy' is not an .npy array: it does not start with the format's header \(the file is damaged"),
        ("garbage.exr", b"junk" * 30, r"is not an OpenEXR image: it does not start with the format's header"),
        ("empty.png", b"", r"is not a PNG: .*\(the file is empty\)"),
        ("cut.exr", b"\x76\x2f\x31\x01" + b"\x00" * 40, r"is not a readable OpenEXR image \(Mitsuba's reader: "),
    ],
)
def test_a_damaged_image_file_is_named_as_damaged(tmp_path, name, content, phrase):
    """Where numpy said "pickled data" and Mitsuba gave a seek offset, the message says what the file is not."""
    path = tmp_path / name
    path.write_bytes(content)
    with pytest.raises(ValueError, match=phrase):
        ds.imageio.read_image(path)


def test_compare_with_a_variant_this_machine_cannot_run_is_one_line_and_exit_2(monkeypatch, capsys, tmp_path):
    """``compare --variant cuda_ad_rgb`` without a GPU raised Mitsuba's ImportError as a traceback.

    Mitsuba's own failure is reproduced (its ``set_variant`` raises that ImportError
    where the CUDA back-end is missing), so the test means the same on a machine with a GPU.
    """
    import mitsuba as mi

    real = mi.set_variant

    def set_variant(*variants):
        if any(str(v).startswith("cuda") for v in variants):
            raise ImportError("jit_init_thread_state(): the CUDA backend hasn't been initialized.")
        return real(*variants)

    monkeypatch.setattr(mi, "set_variant", set_variant)
    rc = main(["compare", "sphere", "--variant", "cuda_ad_rgb", "--width", "8", "--height", "8", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and "Traceback" not in err
    assert re.search(r"Mitsuba variant 'cuda_ad_rgb' cannot run on this machine .*use llvm_ad_rgb", err)


def test_a_reflectance_above_one_is_said_to_create_light():
    """``Phong(kd=5.0)`` was accepted without a word; a fit may still reach such values (its bounds allow it), so a warning."""
    with pytest.warns(UserWarning, match=r"Phong.kd = \[5.0, 5.0, 5.0\] exceeds 1: the material reflects more light") as record:
        ds.Phong(kd=5.0)
    assert len(record) == 1  # ka follows kd: one warning, not two
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ds.Phong(kd=1.0, ks=1.0, ka=1.0)  # the bound itself is physical


def test_a_16_bit_png_is_read_as_16_bit_and_said_to_be(tmp_path):
    from PIL import Image

    path = tmp_path / "deep.png"
    Image.fromarray(np.full((2, 3), 40000, np.uint16)).save(path)
    with pytest.warns(UserWarning, match="16-bit sRGB values .* 65536 sRGB levels"):
        image = ds.imageio.read_image(path)
    # the IEC sRGB curve at 40000 / 65535, computed here from its definition
    c = 40000 / 65535
    np.testing.assert_allclose(image, ((c + 0.055) / 1.055) ** 2.4, rtol=1e-6)


@pytest.mark.parametrize("label, call, kind, phrase", CASES, ids=[c[0] for c in CASES])
def test_bad_input_is_a_clear_error(sphere, label, call, kind, phrase):
    scene, target = sphere
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # a start moved inside its range, say: the error is what is tested
        with pytest.raises(kind, match=phrase):
            call(scene, target)


def test_an_integer_npy_image_is_refused_not_read_as_radiance(tmp_path, sphere):
    """``read_image`` of 8-bit counts saved as .npy: an error with how to convert, where it returned 0..255 as radiance."""
    _, target = sphere
    path = tmp_path / "counts.npy"
    np.save(path, _counts(target, np.uint8))
    with pytest.raises(ValueError, match=r"counts\.npy.*holds uint8 values.*srgb_decode"):
        ds.imageio.read_image(path)
    np.save(path, target.astype(np.float32))
    np.testing.assert_array_equal(ds.imageio.read_image(path), target.astype(np.float32))


def test_ctrl_c_in_the_cli_is_one_line_and_exit_130(monkeypatch, tmp_path):
    """A KeyboardInterrupt during a command: "diffshade: interrupted", status 130, no traceback, no output file."""
    cli = __import__("diffshade.cli._main", fromlist=["_main"])

    def interrupted(args):
        raise KeyboardInterrupt

    monkeypatch.setattr(cli, "_cmd_fit", interrupted)
    out = tmp_path / "fit.json"
    err = io.StringIO()
    with redirect_stderr(err):
        code = main(["fit", "start.xml", "target.npy", "--params", "kd", "--out", str(out)])
    assert code == 130
    assert err.getvalue().strip() == "diffshade: interrupted"
    assert not re.search("Traceback", err.getvalue()) and not out.exists()


def test_replacing_an_output_keeps_its_mode_and_writes_through_a_symlink(tmp_path, sphere):
    """``atomic_output`` (every image and JSON the package writes): a 0600 file stays 0600; a link keeps pointing at the new file."""
    _, image = sphere
    private = tmp_path / "private.npy"
    np.save(private, image)
    private.chmod(0o600)
    ds.imageio.write_image(private, image * 0.5)
    assert (private.stat().st_mode & 0o777) == 0o600
    np.testing.assert_allclose(np.load(private), (image * 0.5).astype(np.float32))
    target, link = tmp_path / "real.json", tmp_path / "link.json"
    target.write_text("{}")
    link.symlink_to(target)
    ds.io.write_json(link, {"a": 1})
    assert link.is_symlink() and link.resolve() == target.resolve()
    assert target.read_text().strip().replace(" ", "").replace("\n", "") == '{"a":1}'


@pytest.fixture(scope="module")
def three_lights():
    scene = ds.scenes.builtin("three_lights", width=24, height=24)
    return scene, ds.prepare(scene)


def test_a_renderer_refuses_what_it_was_not_prepared_for(three_lights):
    """``Renderer.__call__`` checks its params: a moved shadowing light, a light of another kind, another scene's params, not params.

    These rendered silently wrong (shadows of the old position 16% off, a point
    light swapped for a directional one 26% off). What needs no new geometry
    stage still renders, and equals a fresh ``render`` of the changed scene.
    """
    scene, renderer = three_lights
    assert "shadows" in renderer.effects
    point = scene.lights[0]
    moved = scene.with_light(0, ds.PointLight(position=np.asarray(point.position) + 1.0, intensity=point.intensity))
    with pytest.raises(ValueError, match=r"light 0's position is .* shadows were traced at prepare for .*prepare again"):
        renderer(moved.params)
    swapped = scene.with_light(0, ds.DirectionalLight(direction=(0.0, -1.0, 0.0)))
    with pytest.raises(ValueError, match=r"prepared for lights \['PointLight', .*got \['DirectionalLight'"):
        renderer(swapped.params)
    other = ds.scenes.builtin("sphere", width=24, height=24)
    with pytest.raises(ValueError, match=r"prepared for 2 shapes, got params with 1 materials"):
        renderer(other.params)
    with pytest.raises(TypeError, match=r"takes a ShadingParams \(scene.params\), got NoneType"):
        renderer(None)
    brighter = scene.with_light(0, ds.PointLight(position=point.position, intensity=2.0 * np.asarray(point.intensity)))
    np.testing.assert_allclose(np.asarray(renderer(brighter.params)), np.asarray(ds.render(brighter, supersample=1)), rtol=1e-6, atol=1e-7)


def test_without_shadows_a_moved_light_renders_right(three_lights):
    """No shadow rays were traced, so nothing of the geometry stage depends on the light: a moved light is shaded where it is now."""
    scene, _ = three_lights
    renderer = ds.prepare(scene, effects=scene.effects - {"shadows"})
    point = scene.lights[0]
    moved = scene.with_light(0, ds.PointLight(position=np.asarray(point.position) + 1.0, intensity=point.intensity))
    reference = ds.prepare(moved, effects=scene.effects - {"shadows"})(moved.params)
    np.testing.assert_allclose(np.asarray(renderer(moved.params)), np.asarray(reference), rtol=1e-6, atol=1e-7)


def test_a_term_the_renderer_was_compiled_without_is_an_error_not_dropped():
    """ks raised from 0, an ambient light added: the renderer had left those terms out, and would have rendered without them.

    Reference: a fresh render of the changed scene, which the renderer prepared
    with ``fitted=("ks",)`` matches; the one prepared at ks = 0 refuses instead
    of returning the image without the highlight.
    """
    scene = ds.scenes.builtin("diffuse", width=16, height=16)
    assert "specular" not in scene.effects
    shiny = scene.with_material(0, dataclasses.replace(scene.shapes[0].material, ks=(0.3, 0.3, 0.3), n=20.0))
    with pytest.raises(ValueError, match=r"call for specular \(ks\), which this renderer was compiled without"):
        ds.prepare(scene)(shiny.params)
    kept = ds.prepare(scene, fitted=("ks",))
    np.testing.assert_allclose(np.asarray(kept(shiny.params)), np.asarray(ds.render(shiny, supersample=1)), rtol=1e-6, atol=1e-7)
    lit = shiny.with_params(shiny.params._replace(ambient=ds.AmbientLight(0.2)))
    with pytest.raises(ValueError, match=r"ambient \(ka\)"):
        kept(lit.params)
    # a renderer given its effects explicitly is taken at its word: the term is left out, as asked
    chosen = ds.prepare(scene, effects=scene.effects)
    np.testing.assert_allclose(np.asarray(chosen(shiny.params)), np.asarray(ds.render(scene, supersample=1)), rtol=1e-6, atol=1e-7)


def test_a_value_that_ends_on_its_bound_is_named(sphere):
    """A target three times too bright: kd's red channel cannot follow past its range's top (1), and a diagnostic says so.

    Reference: the fit of the right target names no bound. The value is still
    determined (``identifiable`` is not about bounds); the sentence is what a
    user needs to see that the target's scale, not the material, is wrong.
    """
    scene, target = sphere
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        right = ds.fit(scene, target, ["kd"])
        bright = ds.fit(scene, 3.0 * target, ["kd"])
    assert not any("bound" in d for d in right.diagnostics)
    # the truth is kd = (0.7, 0.25, 0.15): three times it leaves only the red channel above 1
    said = [d for d in bright.diagnostics if "bound" in d]
    assert len(said) == 1 and said[0].startswith("kd[r] ends at") and "upper bound of its range (0, 1)" in said[0], said
    assert np.asarray(bright.params["kd"])[0] > 0.999 and np.all(np.asarray(bright.params["kd"])[1:] < 0.99)


def test_bounds_for_a_field_nothing_fitted_has_are_said_to_be_ignored(sphere):
    """``bounds={"ks": ...}`` in a fit of kd alone changed nothing and said nothing; now a warning names it (the fit goes on)."""
    scene, target = sphere
    with pytest.warns(UserWarning, match=r"bounds for 'ks' are ignored: nothing fitted is 'ks'"):
        r = ds.fit(scene, target, ["kd"], bounds={"ks": (0.0, 0.5)})
    np.testing.assert_allclose(np.asarray(r.params["kd"]), np.asarray(scene.shapes[0].material.kd), rtol=1e-5)


def test_update_traces_the_shadows_of_a_moved_light_again(three_lights):
    """``Renderer.update``: the refused moved light (above) rendered right, as a fresh ``render`` of the moved scene.

    Also on a renderer of some pixels (a fit's, ``at_pixels``): its pixels are
    those of the fresh whole render. The unmoved renderer is returned as is.
    """
    scene, renderer = three_lights
    point = scene.lights[0]
    moved = scene.with_light(0, ds.PointLight(position=np.asarray(point.position) + 1.0, intensity=point.intensity))
    reference = np.asarray(ds.render(moved, supersample=1))
    assert np.abs(reference - np.asarray(renderer(scene.params))).max() > 1e-2  # the move shows
    updated = renderer.update(moved.params)
    np.testing.assert_allclose(np.asarray(updated(moved.params)), reference, rtol=1e-6, atol=1e-7)
    idx = np.flatnonzero(reference.sum(-1) > 0)[::3]
    some = renderer.at_pixels(idx).update(moved.params)
    np.testing.assert_allclose(np.asarray(some(moved.params)), reference.reshape(-1, 3)[idx], rtol=1e-6, atol=1e-7)
    assert renderer.update(scene.params) is renderer
    swapped = scene.with_light(0, ds.DirectionalLight(direction=(0.0, -1.0, 0.0)))
    with pytest.raises(ValueError, match=r"prepared for lights \['PointLight'"):
        renderer.update(swapped.params)


def test_update_refuses_an_area_light_whose_surface_is_in_the_image():
    """The lamp's own rectangle is in the G-buffer: moving the light without it would shade a lamp where none is seen."""
    from test_area_light import lamp_scene

    scene = lamp_scene(12, 12)
    renderer = ds.prepare(scene)
    lamp = scene.lights[0]
    moved = scene.with_light(0, dataclasses.replace(lamp, vertices=np.asarray(lamp.vertices) + 0.1))
    with pytest.raises(ValueError, match=r"light 0's .* changed, but its emitting surface is part of the image's geometry"):
        renderer.update(moved.params)
