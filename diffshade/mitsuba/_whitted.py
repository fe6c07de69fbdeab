"""``whitted_reference``: the direct-light Whitted tree on Mitsuba's own ray casts and BSDFs, the ray tracer's reference.

Mitsuba has no Whitted integrator, and its path tracer adds the indirect
diffuse light the Whitted model leaves out, while ``direct`` stops at the
first surface (a mirror shows black). This reference follows what the model
follows, on Mitsuba's ray casts and BSDF plugins (``llvm_ad_rgb``, vectorised):

- camera rays from the sensor, ``k x k`` jittered strata per pixel (a box
  pixel: pass a scene whose film has a ``box`` filter);
- at a surface whose BSDF is a delta (``conductor``, ``dielectric``,
  ``thindielectric``): both lobes, each weighted by its probability times its
  weight (``BSDF.sample`` forced to reflect, then to refract), up to ``depth``:
  the mean of Mitsuba's random choice, traced deterministically, as the ray
  tree does;
- at any other surface: its direct light (``sample_emitter_direction``, whose
  shadow ray a glass blocks: diffshade's ``transparent_shadows="opaque"``),
  times ``BSDF.eval``, with ``light_strata x light_strata`` stratified emitter
  samples; no further bounce. A ray that leaves returns 0, as an emitter's
  surface does (pass scenes whose luminaires are not seen).

With one emitter the result has only the camera's and the emitter's sampling
noise; with several, ``sample_emitter_direction`` picks one at random.

Neighbours: _export.py (``to_mitsuba``, the variant helper), diffshade/raytrace/
(what it is the reference of), tests/test_raytrace_mitsuba.py.
"""

from __future__ import annotations

import math

import numpy as np

from ._load import _mitsuba_variant

__all__ = ["whitted_reference"]

#: ``BSDF.sample``'s ``sample1`` for each lobe: 0 picks reflection, just below 1 refraction
#: (reflection again under total internal reflection, or on the mirror: then dropped).
LOBE_SAMPLES = (0.0, float(np.nextafter(np.float32(1.0), np.float32(0.0))))


def _to_numpy(v) -> np.ndarray:
    """A Dr.Jit 3-vector (already evaluated) as an (N, 3) float64 array."""
    return np.stack([np.asarray(v[k], np.float64) for k in range(3)], axis=-1)


def whitted_reference(scene_dict: dict, *, spp: int = 64, depth: int = 5, seed: int = 0, light_strata: int = 1,
                      variant: str = "llvm_ad_rgb") -> np.ndarray:
    """The direct-light Whitted tree of a Mitsuba scene dict (module docstring): ``(H, W, 3)`` float64.

    Args:
        scene_dict: a Mitsuba scene dict (``to_mitsuba(scene)``, or one written by hand),
            loaded in ``variant``.
        spp: camera samples per pixel, a square (``k x k`` strata).
        depth: the deepest level of delta bounces (0: the first hit only).
        seed: the jitter's seed (independent seeds: independent references).
        light_strata: ``m`` for ``m x m`` stratified emitter samples per camera sample.
    """
    import drjit as dr  # noqa: PLC0415 (Mitsuba's: imported with it)

    k = math.isqrt(int(spp))
    if k < 1 or k * k != spp:
        raise ValueError(f"whitted_reference: spp must be a square (k x k strata), got {spp}")
    if isinstance(depth, bool) or not isinstance(depth, int) or depth < 0:
        raise ValueError(f"whitted_reference: depth must be an integer >= 0, got {depth!r}")
    if isinstance(light_strata, bool) or not isinstance(light_strata, int) or light_strata < 1:
        raise ValueError(f"whitted_reference: light_strata must be an integer >= 1, got {light_strata!r}")
    with _mitsuba_variant(variant) as mi:
        return _trace(mi, dr, mi.load_dict(scene_dict), k, depth, np.random.default_rng(seed), light_strata)


def _trace(mi, dr, scene, k, depth, rng, m):
    vector = lambda cls, a: cls(*(mi.Float(np.ascontiguousarray(a[:, c], np.float32)) for c in range(3)))  # noqa: E731
    sensor = scene.sensors()[0]
    W, H = (int(x) for x in sensor.film().size())
    # per pixel k x k strata, one jittered position in each
    row, col, a, b = (x.ravel() for x in np.meshgrid(np.arange(H), np.arange(W), np.arange(k), np.arange(k), indexing="ij"))
    u = (col + (a + rng.random(a.size)) / k) / W
    v = (row + (b + rng.random(b.size)) / k) / H
    pixel = row * W + col
    ray, _ = sensor.sample_ray(mi.Float(0.0), mi.Float(0.5), mi.Point2f(mi.Float(u), mi.Float(v)), mi.Point2f(0.5, 0.5))
    dr.eval(ray)
    o, d = _to_numpy(ray.o), _to_numpy(ray.d)
    weight = np.ones((pixel.size, 3))
    image = np.zeros((H * W, 3))
    ctx = mi.BSDFContext()
    for level in range(depth + 1):
        n = pixel.size
        if n == 0:
            break
        rays = mi.Ray3f(vector(mi.Point3f, o), vector(mi.Vector3f, d))
        si = scene.ray_intersect(rays)
        bsdf = si.bsdf(rays)
        valid = si.is_valid()
        delta = valid & mi.has_flag(bsdf.flags(), mi.BSDFFlags.Delta)
        smooth = valid & ~delta
        direct = mi.Color3f(0.0)
        for j in range(m * m):  # stratified: one jittered sample in each cell of an m x m grid
            sample = mi.Point2f(mi.Float((j % m + rng.random(n)) / m), mi.Float((j // m + rng.random(n)) / m))
            ds_, spec = scene.sample_emitter_direction(si, sample, True, smooth)
            direct += dr.select(smooth, bsdf.eval(ctx, si, si.to_local(ds_.d), smooth) * spec, 0.0)
        lobes = []
        if level < depth:
            for s1 in LOBE_SAMPLES:
                bs, w = bsdf.sample(ctx, si, mi.Float(s1), mi.Point2f(0.5, 0.5), delta)
                lobes.append((w * bs.pdf, mi.has_flag(bs.sampled_type, mi.BSDFFlags.Transmission), si.spawn_ray(si.to_world(bs.wo))))
        dr.eval(direct, delta, lobes)
        np.add.at(image, pixel, weight * _to_numpy(direct) / (m * m))
        children = []
        for j, (w, transmitted, spawned) in enumerate(lobes):
            w = _to_numpy(w)
            keep = np.asarray(delta, bool) & (w.max(axis=1) > 0)
            if j:  # the second lobe only where it is a refraction (the first gave the reflection, or the only lobe)
                keep &= np.asarray(transmitted, bool)
            idx = np.flatnonzero(keep)
            children.append((pixel[idx], weight[idx] * w[idx], _to_numpy(spawned.o)[idx], _to_numpy(spawned.d)[idx]))
        if not children:
            break
        pixel, weight, o, d = (np.concatenate([c[j] for c in children]) for j in range(4))
    return image.reshape(H, W, 3) / (k * k)
