"""Shared test helpers: float64 central differences, tree comparison, Monte Carlo agreement of two images, and scripts of fits/, benchmarks/ and notebooks/ as modules.

``mc_agreement`` is the statistics of every comparison with a Monte Carlo
reference (tests/test_mitsuba.py, tests/test_export.py): each side is one image or the mean of
two independent renders, and the two renders' difference measures the noise.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np


#: The fitting scripts' folder (not a package: ``fits_script`` loads them by path).
FITS = Path(__file__).resolve().parent.parent / "fits"


def module_from_path(path, name: str, search=None):
    """The Python file ``path`` as a module called ``name``, with folder ``search`` on ``sys.path`` while it runs.

    For the scripts of folders that are not packages (``fits/``, ``benchmarks/``,
    ``notebooks/``); ``search`` is the folder whose siblings the file imports.
    """
    if search is not None:
        sys.path.insert(0, str(search))
    try:
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
    finally:
        if search is not None:
            sys.path.remove(str(search))
    return module


def fits_script(name: str):
    """The script ``fits/<name>.py`` as a module (``fits/`` is not a package)."""
    return module_from_path(FITS / f"{name}.py", f"fits_{name}")


def central_difference(f, x, h=1e-6):
    """Central-difference gradient of scalar ``f`` at array ``x`` (float64)."""
    x = np.asarray(x, dtype=np.float64)
    g = np.zeros_like(x)
    flat = x.reshape(-1)
    for k in range(flat.size):
        e = np.zeros_like(flat)
        e[k] = h
        g.reshape(-1)[k] = (float(f((flat + e).reshape(x.shape))) - float(f((flat - e).reshape(x.shape)))) / (2 * h)
    return g


def tree_allclose(a, b, rtol=1e-7, atol=0.0):
    la, ta = jax.tree_util.tree_flatten(a)
    lb, tb = jax.tree_util.tree_flatten(b)
    if ta != tb:
        return False
    return all(np.allclose(np.asarray(x), np.asarray(y), rtol=rtol, atol=atol) for x, y in zip(la, lb))


def all_finite(tree) -> bool:
    return all(bool(jnp.all(jnp.isfinite(jnp.asarray(x)))) for x in jax.tree_util.tree_leaves(tree))


class Agreement(NamedTuple):
    """How two images of one scene differ, split into a systematic part and Monte Carlo noise.

    ``bias`` is the relative mean error ``sum(a - b) / sum(b)``; ``excess`` the
    part of the squared relative RMSE that noise does not explain,
    ``(sum |a - b|^2 - E[noise^2]) / sum b^2``, an unbiased estimate of the
    squared relative RMSE of the systematic error. Each comes with its standard
    error (``*_se``), so a bound can be "allowance + 4 standard errors".
    ``model_rmse`` is ``sqrt(max(excess, 0))``, for reports.
    """

    bias: float
    bias_se: float
    excess: float
    excess_se: float
    pixels: int

    @property
    def model_rmse(self) -> float:
        return float(np.sqrt(max(self.excess, 0.0)))

    def within(self, bias: float, rmse: float, sigmas: float = 4.0) -> bool:
        """True if |bias| and the excess are within their allowances plus ``sigmas`` standard errors."""
        return abs(self.bias) <= bias + sigmas * self.bias_se and self.excess <= rmse**2 + sigmas * self.excess_se

    def __str__(self):
        return (f"bias {self.bias:+.2e} +- {self.bias_se:.1e}, model rel. RMSE {self.model_rmse:.2e} "
                f"(excess {self.excess:.2e} +- {self.excess_se:.1e}), {self.pixels} pixels")


def mc_agreement(a, b, mask, a2=None, b2=None) -> Agreement:
    """``Agreement`` of image ``a`` with reference ``b`` on the ``(H, W)`` bool ``mask``.

    ``a2`` / ``b2`` are optional independent second renders of the same sides;
    each side is then the mean of its two, and half their difference,
    ``d = (x1 - x2) / 2``, has the variance of that mean's noise. A side without
    a second render counts as noise-free (a deterministic render).

    Pixels are independent samples (Mitsuba's box filter gives each sample to one
    pixel); channels of one pixel are not (they share the sample paths), so the
    sums run over a pixel's channels first and the standard errors over pixels:

    - bias: ``s_p = sum_c (a - b)``, whose noise variance ``sum_c d``'s square
      estimates; ``se = sqrt(sum_p (sum_c d)^2) / sum b``.
    - excess: ``D_p = sum_c (a - b)^2 - sum_c d^2`` has mean ``sum_c bias_pc^2``
      (the squared noise is subtracted in expectation); its standard error is the
      spread of the ``D_p``, ``sqrt(sum_p (D_p - mean D)^2) / sum b^2``, which
      needs no Gaussian assumption (Monte Carlo pixels are heavy-tailed).

    So the allowed noise shrinks with the pixel count as it should: an RMS over
    n pixels is n samples, not one.
    """
    mask = np.asarray(mask, dtype=bool)
    sides = []
    for x1, x2 in ((a, a2), (b, b2)):
        x1 = np.asarray(x1, dtype=np.float64)[mask]
        if x2 is None:
            sides.append((x1, np.zeros_like(x1)))
        else:
            x2 = np.asarray(x2, dtype=np.float64)[mask]
            sides.append((0.5 * (x1 + x2), 0.5 * (x1 - x2)))
    (ma, da), (mb, db) = sides
    e = ma - mb
    # The two sides' noises are independent: their variances add.
    noise_sum_var = np.sum(da, axis=-1) ** 2 + np.sum(db, axis=-1) ** 2
    noise_sq = np.sum(da**2, axis=-1) + np.sum(db**2, axis=-1)
    total, total_sq = float(np.sum(mb)), float(np.sum(mb**2))
    if total <= 0.0:
        raise ValueError("the reference is black on the mask: relative errors are undefined")
    d = np.sum(e**2, axis=-1) - noise_sq
    return Agreement(
        bias=float(np.sum(e)) / total,
        bias_se=float(np.sqrt(np.sum(noise_sum_var))) / total,
        excess=float(np.sum(d)) / total_sq,
        excess_se=float(np.sqrt(np.sum((d - d.mean()) ** 2))) / total_sq,
        pixels=int(mask.sum()),
    )


def _obj_of(shape, path) -> str:
    """Mitsuba's mesh buffers of an instantiated shape (world space), as an OBJ with its vertex normals."""
    v = np.asarray(shape.vertex_positions_buffer(), np.float64).reshape(-1, 3)
    n = np.asarray(shape.vertex_normals_buffer(), np.float64).reshape(-1, 3)
    f = np.asarray(shape.faces_buffer(), np.int64).reshape(-1, 3) + 1
    lines = [f"v {x!r} {y!r} {z!r}" for x, y, z in v.tolist()] + [f"vn {x!r} {y!r} {z!r}" for x, y, z in n.tolist()]
    lines += ["f " + " ".join(f"{i}//{i}" for i in face) for face in f.tolist()]
    path.write_text("\n".join(lines) + "\n")
    return path.name


def write_cbox_xml(folder, size: int = 32, integrator: bool = False) -> Path:
    """Mitsuba's Cornell box written as mitsuba-tutorials' ``cbox.xml`` lays it out; the file's path.

    Every wall and box an ``obj`` (Mitsuba's own buffers of
    ``mi.cornell_box()``'s shapes), the luminaire an obj quad just under the
    ceiling carrying the ``area`` emitter, the BSDFs declared at the top level
    by id and referenced, one (a ``dielectric``) declared and never used, and a
    ``size`` x ``size`` ``tent`` film. With ``integrator``, an unbiased path
    tracer (``max_depth`` -1) for Mitsuba's reference renders.
    """
    import mitsuba as mi

    folder = Path(folder)
    d = mi.cornell_box()
    mi_scene = mi.load_dict(d, optimize=False)
    names = {s.id(): _obj_of(s, folder / f"{s.id()}.obj") for s in mi_scene.shapes()}
    colours = {k: d[k]["reflectance"]["value"] for k in ("white", "green", "red")}
    bsdf_of = {k: v["bsdf"]["id"] for k, v in d.items() if isinstance(v, dict) and "bsdf" in v}
    to_world = np.asarray(d["sensor"]["to_world"].matrix, np.float64)
    sensor = d["sensor"]
    xml = ['<scene version="3.0.0">']
    if integrator:
        xml += ['<integrator type="path"><integer name="max_depth" value="-1"/></integrator>']
    xml += [f'<bsdf type="diffuse" id="{k}"><rgb name="reflectance" value="{", ".join(map(repr, map(float, c)))}"/></bsdf>'
            for k, c in colours.items()]
    xml += ['<bsdf type="dielectric" id="glass"/>']
    xml += [f'<sensor type="perspective"><string name="fov_axis" value="smaller"/><float name="fov" value="{sensor["fov"]!r}"/>',
            f'<transform name="to_world"><matrix value="{" ".join(map(repr, to_world.ravel().tolist()))}"/></transform>',
            f'<film type="hdrfilm"><integer name="width" value="{int(size)}"/><integer name="height" value="{int(size)}"/>'
            '<rfilter type="tent"/></film>',
            '</sensor>']
    radiance = ", ".join(map(repr, map(float, d["light"]["emitter"]["radiance"]["value"])))
    for name, filename in names.items():
        emitter = f'<emitter type="area"><rgb name="radiance" value="{radiance}"/></emitter>' if name == "light" else ""
        xml.append(f'<shape type="obj" id="{name}"><string name="filename" value="{filename}"/><ref id="{bsdf_of[name]}"/>{emitter}</shape>')
    xml.append("</scene>")
    path = folder / "cbox.xml"
    path.write_text("\n".join(xml))
    return path


def fresnel_angles(theta_i, n_rel):
    """(R_s, R_p) by Fresnel's sine and tangent laws, ``n_rel = n_t / n_i`` (numpy; 0 < theta_i < pi/2, no TIR)."""
    theta_t = np.arcsin(np.sin(theta_i) / n_rel)
    minus, plus = theta_i - theta_t, theta_i + theta_t
    return (np.sin(minus) / np.sin(plus)) ** 2, (np.tan(minus) / np.tan(plus)) ** 2
