#!/usr/bin/env python
"""Textures: what each filter of a ``Bitmap`` buys and costs, and the Markov texture's search against the naive loop.

1. **Filtering.** A 512 x 512 colour texture with detail at every scale (fBm
   noise times a checkerboard of 8-texel squares), repeated across a ground
   plane seen at a grazing angle in a 128 x 128 image: magnified at the
   bottom row (half a texel per pixel), minified towards the horizon at the
   top, where a pixel's footprint is hundreds of texels long. The uv of a pixel and its derivatives are closed forms
   (``_plane``). The reference is each pixel's footprint average: 16 x 16
   stratified samples of the bilinear level-0 lookup per pixel. For
   ``nearest``, ``bilinear`` and ``trilinear`` at one lookup per pixel: the
   relative RMSE against it, over all pixels and over the far (top) and near
   (bottom) halves, and the warm time of the lookup (the median of repeated calls, compile
   excluded).
2. **Efros and Leung** (``textures.efros_leung``): a 32 x 32 marble exemplar, a
   32 x 32 texture, window 9, one seed; the vectorised search against the
   naive loop on the same exemplar (the same texture, checked), seconds each.

Usage:
    python benchmarks/textures.py            # ~1 min on 2 cores
    python benchmarks/textures.py --quick    # smaller (a few seconds)

Writes ``benchmarks/results/textures.json`` (``textures_quick.json`` with --quick).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

jax.config.update("jax_enable_x64", True)  # the reference's mean of 256 lookups, and the errors, in float64

import diffshade.textures as tx  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import arguments, machine_info, time_call, write_json  # noqa: E402

#: The sources whose change could change these figures (recorded and hashed in the JSON).
MEASURES = ("diffshade/textures", "diffshade/io", "diffshade/_numerics.py", "diffshade/_validate.py",
            "diffshade/scene/__init__.py")

#: The plane's map (``_plane``): the horizon's offset above the top row, and the texels per pixel at the
#: bottom row (magnified there; towards the top a pixel covers hundreds of texels).
Y0, BOTTOM_TEXELS = 0.03, 0.5


def log(msg):
    print(msg, flush=True)


def texture_image(size):
    """``(size, size, 3)`` linear values: fBm noise in each channel, times a checkerboard of 8-texel squares."""
    t = (np.arange(size) + 0.5) / size
    p = np.stack(np.meshgrid(t * 16.0, t * 16.0, indexing="xy"), axis=-1)
    noise = np.stack([np.asarray(tx.fbm(p, octaves=6, seed=s)) for s in range(3)], axis=-1)
    check = np.asarray(tx.checkerboard(np.stack(np.meshgrid(t, t, indexing="xy"), axis=-1), 1.0, 0.3,
                                       scale=size / 16.0))
    return np.clip(0.5 + 0.5 * noise, 0.0, 1.0) * check[..., None]


def _plane(x, y, scale):
    """uv of screen point ``(x, y)`` in [0, 1]^2 (y down) on the ground plane, and its derivatives ``(..., 2, 2)`` per unit.

    ``u = scale (x - 1/2) / (y + Y0)``, ``v = scale / (y + Y0)``: a plane in
    perspective, its horizon just above the top row.
    """
    z = y + Y0
    uv = np.stack([scale * (x - 0.5) / z, scale / z], axis=-1)
    d_dx = np.stack([scale / z, np.zeros_like(z)], axis=-1)
    d_dy = np.stack([-scale * (x - 0.5) / z**2, -scale / z**2], axis=-1)
    return uv, np.stack([d_dx, d_dy], axis=-2)


def filtering(size, pixels, sub, repeats):
    img = texture_image(size)
    j, i = np.meshgrid(np.arange(pixels), np.arange(pixels), indexing="xy")
    scale = BOTTOM_TEXELS * pixels / size * (1.0 + Y0)  # a bottom-row pixel spans BOTTOM_TEXELS texels
    uv, duv = _plane((j + 0.5) / pixels, (i + 0.5) / pixels, scale)
    duv = duv / pixels  # per pixel step
    # the reference: the footprint average, sub x sub stratified bilinear lookups of level 0 per pixel
    reference = np.zeros((pixels, pixels, 3))
    exact = tx.Bitmap(img, filter="bilinear", raw=True)
    for a in range(sub):
        for b in range(sub):
            uv_s, _ = _plane((j + (b + 0.5) / sub) / pixels, (i + (a + 0.5) / sub) / pixels, scale)
            reference += np.asarray(exact.eval(jnp.asarray(uv_s)))
    reference /= sub * sub
    far = np.arange(pixels) < pixels // 2  # the top half, towards the horizon

    def rel_rmse(image, rows=slice(None)):
        d = (image - reference)[rows]
        return float(np.sqrt(np.mean(d * d)) / np.sqrt(np.mean(reference[rows] ** 2)))

    rows = []
    uv_j, duv_j = jnp.asarray(uv), jnp.asarray(duv)
    for filt in tx.FILTERS:
        bitmap = tx.Bitmap(img, filter=filt, raw=True)
        image = np.asarray(bitmap.eval(uv_j, duv_j))
        timing = time_call(bitmap.eval, uv_j, duv_j, repeats=repeats)
        rows.append({"filter": filt, "rel_rmse": rel_rmse(image), "rel_rmse_far": rel_rmse(image, far),
                     "rel_rmse_near": rel_rmse(image, ~far), "lookup": timing, "lookups": int(pixels * pixels)})
        log(f"  {filt:<9}: rel. RMSE {rows[-1]['rel_rmse']:.2%} (far half {rows[-1]['rel_rmse_far']:.2%}, "
            f"near half {rows[-1]['rel_rmse_near']:.2%}), {timing['median_ms']:.2f} ms")
    trilinear = tx.Bitmap(img, filter="trilinear", raw=True)
    texels = np.sqrt(np.max(np.sum((duv * [size, size]) ** 2, axis=-1), axis=-1))  # the footprint's longer side
    levels = np.asarray(trilinear.mip_level(duv_j))
    return rows, {"texture": size, "pixels": pixels, "reference_samples": sub * sub,
                  "texels_per_pixel_range": [float(texels.min()), float(texels.max())],
                  "mip_level_range": [float(levels.min()), float(levels.max())], "levels": trilinear.levels}


def markov(exemplar_size, output, window, seed):
    t = (np.arange(exemplar_size) + 0.5) / exemplar_size * 4.0
    p = np.stack(np.meshgrid(t, t, indexing="xy"), axis=-1)
    m = 0.5 + 0.5 * np.asarray(tx.marble(p, frequency=6.0, amplitude=3.0, octaves=4))
    exemplar = np.stack([0.9 * m, 0.8 * m + 0.1, 0.7 * m + 0.2], axis=-1)
    out, seconds = {}, {}
    for method in tx.EFROS_LEUNG_METHODS:
        t0 = time.perf_counter()
        out[method] = tx.efros_leung(exemplar, (output, output), window=window, seed=seed, method=method)
        seconds[method] = time.perf_counter() - t0
        log(f"  {method:<10}: {seconds[method]:.2f} s")
    return {"exemplar": exemplar_size, "output": output, "window": window, "seed": seed, "seconds": seconds,
            "speedup": seconds["naive"] / seconds["vectorised"],
            "identical": bool(np.array_equal(out["naive"], out["vectorised"]))}


def main(argv=None):
    ap = arguments(__doc__, "smaller: 128-texel texture, 48 pixels, a 16-pixel exemplar")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    if args.quick:
        config = {"size": 128, "pixels": 48, "sub": 8, "repeats": 3, "exemplar": 16, "output": 16, "window": 7}
    else:
        config = {"size": 512, "pixels": 128, "sub": 16, "repeats": 7, "exemplar": 32, "output": 32, "window": 9}
    log(f"== filtering a {config['size']}² texture on a plane, {config['pixels']}² pixels ==")
    rows, setup = filtering(config["size"], config["pixels"], config["sub"], config["repeats"])
    log(f"== Efros-Leung: {config['exemplar']}² exemplar, {config['output']}² output, window {config['window']} ==")
    el = markov(config["exemplar"], config["output"], config["window"], seed=0)
    out = Path(args.out) / ("textures_quick.json" if args.quick else "textures.json")
    write_json(out, {"machine": machine_info(), "config": config, "filtering": {"setup": setup, "rows": rows},
                     "efros_leung": el, "wall_s": time.perf_counter() - t_start}, script=__file__, measures=MEASURES)
    log(f"wrote {out} ({time.perf_counter() - t_start:.0f} s)")


if __name__ == "__main__":
    main()
