"""The residual problem of a fit: the fitted values, the pixels, the weights and the loss.

A fit minimises ``sum w (render(theta) - target)^2`` over the masked pixels of
every target. This module holds its typed records and the functions of them:

* ``Value``: one fitted value (its name, where it lives in each scene, its
  ``_maps`` map); ``Spec``: the static, hashable problem (a compile-cache key);
* ``Data``: the arrays the compiled pieces take (renderers of the fitted
  pixels alone, targets, square-root weights, Huber's delta, the solver's
  column scale);
* ``fitted_values``: names -> ``Value``s and their starts, with the scale
  convention for attenuation; ``pixel_data``: targets, masks and weights
  checked and gathered;
* ``residuals_xi`` (physical coordinates) and ``residuals_y`` (the solver's
  scaled coordinates, with a Jacobian-vector product that reuses one forward
  Jacobian: see its docstring).

Neighbours: _names.py (locations), _maps.py (the maps), _start.py, _loop.py
and _uncertainty.py (the consumers), render/ (``prepare``).
"""

from __future__ import annotations

import functools
import math
import warnings
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._numerics import safe_sqrt
from .._xla import device_array
from ._maps import AbstractMap, ScaledSimplex, Sigmoid, Softplus
from ._names import RGB_FIELDS, SCALAR_FIELDS, Loc, bounds_for, checked_bounds, replace, resolve, start_value

__all__ = ["Value", "Spec", "Data", "fitted_values", "pixel_data", "residuals_xi", "residuals_at", "residuals_y", "jacobian_xi", "huber_residual"]


class Value(NamedTuple):
    """One fitted value: its name, where it lives in each scene, and the map of its coordinates."""

    name: str
    field: str
    locs: tuple  # one _names.Loc per scene
    grey: bool
    map: AbstractMap
    components: int  # physical components: 3 (RGB, c l q) or 1 (n, a grey value)
    size: int  # solver coordinates (xi): ``map.free(components)``, stored as the loop reads it every step

    def labels(self) -> list:
        if self.size == 1:
            return [self.name]
        if self.field == "attenuation":
            return [f"{self.name}.{c}" for c in "clq"[: self.size]]
        return [f"{self.name}[{c}]" for c in "rgb"]

    def physical(self, xi, xp=jnp):
        """The renderer's value (shape (3,), () or the tuple (c, l, q)) from the coordinates ``xi`` (``xp``: jnp or numpy)."""
        full = self.map.expand(xi, xp)
        if self.field in SCALAR_FIELDS:
            return full[0]
        if self.field == "attenuation":
            return full[0], full[1], full[2]
        if self.grey:
            return xp.broadcast_to(full[0], (3,))
        return full


class Spec(NamedTuple):
    """The static, hashable description of a fit problem (a jit cache key)."""

    values: tuple
    huber: bool
    minimiser: bool

    @property
    def sizes(self) -> tuple:
        return tuple(v.size for v in self.values)

    def split(self, flat) -> list:
        """``flat`` (p,) cut into one piece per value."""
        out, k = [], 0
        for size in self.sizes:
            out.append(flat[k : k + size])
            k += size
        return out

    def xi_from_u(self, u, xp=jnp):
        """Physical coordinates from unconstrained ones, value by value (``xp``: jnp or numpy)."""
        return xp.concatenate([v.map.forward(uu, xp) for v, uu in zip(self.values, self.split(u))])

    def u_from_xi(self, xi) -> np.ndarray:
        return np.concatenate([v.map.inverse(x) for v, x in zip(self.values, self.split(np.asarray(xi, np.float64)))])

    def jacobian_u(self, u) -> np.ndarray:
        """(p, p) ``d xi / d u`` at ``u``: block diagonal, one block per value (numpy)."""
        p = sum(self.sizes)
        out, k = np.zeros((p, p)), 0
        for v, uu in zip(self.values, self.split(np.asarray(u, np.float64))):
            out[k : k + v.size, k : k + v.size] = v.map.jacobian(uu)
            k += v.size
        return out

    def jacobian_in_xi(self, u, J_u) -> np.ndarray | None:
        """``J_u (d xi / d u)^-1``: a Jacobian in ``u`` taken to ``xi``; None where a map is flat to rounding.

        The maps act value by value, so ``d xi / d u`` is block diagonal with
        blocks of at most 2 x 2 and its inverse exact to rounding (a diagonal
        block inverts entry by entry); where it is singular or leaves non-finite
        values (a coordinate saturated past float range) the caller evaluates in ``xi``.
        """
        with np.errstate(all="ignore"):
            try:
                out = np.asarray(J_u, np.float64) @ np.linalg.inv(self.jacobian_u(u))
            except np.linalg.LinAlgError:
                return None
        return out if np.all(np.isfinite(out)) else None

    def reported(self, xi) -> dict:
        """name -> reported value (``float`` for one component, else ``np.ndarray``)."""
        out = {}
        for v, x in zip(self.values, self.split(np.asarray(xi, np.float64))):
            L, off = v.map.report(v.size)
            r = L @ x + off
            out[v.name] = float(r[0]) if r.size == 1 else r
        return out

    def with_values(self, params, xi, scene_index: int, xp=jnp):
        """``params`` of scene ``scene_index`` with every fitted value set from ``xi``.

        ``xp=numpy`` computes the values on the host from a host ``xi`` and puts
        them on the device as JAX arrays of the default float, as ``jnp.asarray``
        of ``xi`` would: outside compiled code, eager ``jnp`` operations would
        each compile a small program (``_xla.device_array``).
        """
        if xp is np:
            xi = np.asarray(xi, dtype=jnp.result_type(float))
        for v, x in zip(self.values, self.split(xi)):
            value = v.physical(x, xp)
            if xp is np:
                value = jax.tree_util.tree_map(device_array, value)
            params = replace(params, v.locs[scene_index], value)
        return params


class Data(NamedTuple):
    """The arrays of a fit (a pytree: the compiled pieces take it as an argument)."""

    renderers: tuple  # per scene, shading the fitted pixels alone (``at_pixels``): images (pixels, 3)
    base: tuple  # each scene's ShadingParams, in the shading dtype
    targets: tuple  # (pixels, 3) per scene
    sqrtw: tuple  # (pixels, 3) square-root weights, per scene
    huber_delta: jax.Array
    scale: jax.Array  # (p,): the solver's y = u * scale


# --------------------------------------------------------------------------- building the problem


def _scale_partners(names, fields, locs, light_index) -> bool:
    """Whether something fitted trades off with the attenuation of light ``light_index``."""
    for name in names:
        f, loc = fields[name], locs[name]
        if f == "kd" or (f == "intensity" and loc.owner == "light" and loc.index == light_index):
            return True
    return False


def _map_for(fld: str, lo: float, hi: float) -> AbstractMap:
    return Softplus(lo) if math.isinf(hi) else Sigmoid(lo, hi)


def fitted_values(scenes, params, grey, bounds) -> tuple:
    """``(values, xi0, conventions)`` for the names ``params`` (module docstring of ``_fit``).

    Attenuation fitted with something it trades off against (a ``kd``, that
    light's intensity) gets a ``ScaledSimplex`` at its start's ``c + l + q``, and
    a ``kd`` with a default range loses its upper bound, as it carries the scale.
    """
    locs = {name: tuple(resolve(s, name, f"scene {k}") for k, s in enumerate(scenes)) for name in params}
    seen: dict = {}
    for name in params:  # "kd" and "sphere.kd" are one value of a one-shape scene: one name for it
        for k, loc in enumerate(locs[name]):
            if seen.get((k, loc), name) != name:
                raise ValueError(f"params {seen[k, loc]!r} and {name!r} name the same value; give it once")
            seen[k, loc] = name
    fields = {name: name.rpartition(".")[2] for name in params}
    bounds = checked_bounds(bounds, list(params))
    for name in grey:
        if fields[name] not in RGB_FIELDS:
            raise ValueError(f"grey applies to colour values ({', '.join(RGB_FIELDS)}), not {name!r}")
    first: dict[str, Loc] = {n: locs[n][0] for n in params}
    held = [n for n in params if fields[n] == "attenuation" and _scale_partners(params, fields, first, first[n].index)]
    values, xi0, conventions = [], [], []
    for name in params:
        fld = fields[name]
        lo, hi = bounds_for(bounds, name, fld)
        if held and fld == "kd" and not (fld in bounds or name in bounds) and not math.isinf(hi):
            # kd now carries the attenuation's scale: a reflectance times 1 / (c + l + q) is not bounded by 1
            hi = math.inf
            conventions.append(f"{name}: not bounded above, since it carries the scale of {', '.join(held)}")
        start = start_value(scenes[0], first[name], name in grey, name)
        fmap = _map_for(fld, lo, hi)
        if name in held:
            fmap = ScaledSimplex(float(start.sum()))
            conventions.append(
                f"{name}: c + l + q is held at its start value {fmap.total:g}, because its scale trades off "
                "against kd and the light's intensity (only the shape of the fall-off and their product are seen)"
            )
            start = start[:2]
        components = 1 if fld in SCALAR_FIELDS or name in grey else 3
        value = Value(name, fld, locs[name], name in grey, fmap, components, fmap.free(components))
        inside = fmap.interior(start)
        if not np.array_equal(inside, start):
            warnings.warn(
                f"{name} starts at {np.round(start, 6).tolist()}, on or outside its range ({lo:g}, {hi:g}); "
                f"starting from {np.round(inside, 6).tolist()} instead",
                stacklevel=3,
            )
        values.append(value)
        xi0.append(inside)
    return tuple(values), np.concatenate(xi0), conventions


def checked_target(target, shape, where, allow_negative=False) -> np.ndarray:
    """``target`` as a float64 ``shape`` image, or a ValueError naming what is wrong with it.

    A target is linear radiance, so it must be floating point: an integer
    image (8- or 16-bit pixels) is refused with how to convert it, since its
    counts taken as radiance fit nothing.
    """
    raw = np.asarray(target)
    if not np.issubdtype(raw.dtype, np.floating):
        hint = ("an 8- or 16-bit image: divide by 255 (or 65535) and undo the sRGB curve "
                "(diffshade.io.srgb_decode), or read the file with diffshade.io.read_image")
        raise ValueError(f"{where} has dtype {raw.dtype}; a target is linear radiance in floating point. "
                         + (f"For {hint}" if np.issubdtype(raw.dtype, np.integer) or raw.dtype == bool else "Convert it to float"))
    t = raw.astype(np.float64)
    if t.ndim != 3 or t.shape[-1] != 3:
        raise ValueError(f"{where} must be an (H, W, 3) image, got shape {t.shape}")
    if t.shape != shape:
        raise ValueError(
            f"{where} is {t.shape[1]} x {t.shape[0]} pixels but the scene's camera renders "
            f"{shape[1]} x {shape[0]}: render the target at the scene's film size"
        )
    bad = ~np.isfinite(t)
    if bad.any():
        raise ValueError(f"{where} holds {int(bad.sum())} non-finite values (NaN or inf)")
    if np.any(t < 0) and not allow_negative:
        raise ValueError(
            f"{where} holds {int(np.sum(t < 0))} negative values (min {t.min():.3g}); radiance is >= 0 "
            "(for measurements with zero-mean noise pass allow_negative=True)"
        )
    if not np.any(t > 0):
        raise ValueError(f"{where} is all zero: there is nothing to fit")
    return t


def _checked_mask(mask, shape, where):
    m = np.asarray(mask)
    if m.shape != shape:
        raise ValueError(f"{where} has shape {m.shape}, the target is {shape}")
    if m.dtype != bool:
        raise ValueError(
            f"{where} must be a boolean array (True: fit the pixel), got dtype {m.dtype}; "
            "for per-pixel weights pass weights=, for a 0/1 array pass mask > 0"
        )
    return m


def _checked_weights(weights, shape, where):
    w = np.asarray(weights, dtype=np.float64)
    if w.shape == shape:
        w = np.repeat(w[..., None], 3, axis=-1)
    if w.shape != shape + (3,):
        raise ValueError(f"{where} must be (H, W) or (H, W, 3) = {shape + (3,)}, got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"{where} must be finite and >= 0")
    if not np.any(w > 0):
        raise ValueError(f"{where} are zero everywhere: no pixel would be fitted")
    return w


def _per_target(x, count: int) -> list:
    out = list(x) if isinstance(x, (list, tuple)) else [x] * count
    if len(out) != count:
        raise ValueError("mask and weights must be one array, or a list with one per target")
    return out


def covered_pixels(renderer, shape, supersample) -> np.ndarray:
    """``shape`` (H, W) bool: the pixels some geometry covers in one of their samples (a fit's default mask)."""
    return np.asarray(renderer.covered).reshape(shape[0], supersample, shape[1], supersample).any(axis=(1, 3))


def pixel_data(scenes, renderers, targets, mask, weights, *, supersample, allow_negative, dtype) -> tuple:
    """``(targets, idx, sqrtw)``, one entry per scene: the fitted pixels' values, indices and weights.

    The default mask is every pixel some geometry covers in one of its samples;
    pixels of weight 0 in every channel are left out.
    """
    masks, wlist = _per_target(mask, len(scenes)), _per_target(weights, len(scenes))
    idxs, tgts, sqrtws = [], [], []
    for k, (s, r, t) in enumerate(zip(scenes, renderers, targets)):
        shape = (s.camera.height, s.camera.width)
        where = "target" if len(scenes) == 1 else f"target {k}"
        tt = checked_target(t, shape + (3,), where, allow_negative)
        covered = covered_pixels(r, shape, supersample)
        m = covered if masks[k] is None else _checked_mask(masks[k], shape, "mask" if len(scenes) == 1 else f"mask {k}")
        w = np.ones(shape + (3,)) if wlist[k] is None else _checked_weights(wlist[k], shape, "weights")
        if not np.any(m):
            raise ValueError(f"{where}: the mask selects no pixel (nothing of the scene is covered there)")
        m = m & np.any(w > 0, axis=-1)
        idx = np.flatnonzero(m.reshape(-1))
        if idx.size == 0:
            raise ValueError(f"{where}: every pixel the mask selects has weight 0 (the weights are > 0 only outside it)")
        if not np.any(tt.reshape(-1, 3)[idx] > 0):
            raise ValueError(f"{where} is zero on every fitted pixel: there is nothing to fit")
        idxs.append(idx)
        tgts.append(device_array(tt.reshape(-1, 3)[idx], dtype))
        sqrtws.append(device_array(np.sqrt(w.reshape(-1, 3)[idx]), dtype))
    return tuple(tgts), tuple(idxs), tuple(sqrtws)


# --------------------------------------------------------------------------- residuals


def huber_residual(r, delta):
    """``sign(r) sqrt(2 rho(r))`` for Huber's rho: least squares on it minimises the Huber loss.

    ``rho(r) = r^2 / 2`` for ``|r| <= delta``, ``delta (|r| - delta / 2)`` beyond;
    the transform is ``r`` itself inside (so it is smooth through 0) and
    ``sign(r) sqrt(2 delta |r| - delta^2)`` outside, whose argument is >= delta^2 > 0
    where it is used (``safe_sqrt`` guards the discarded branch).
    """
    a = jnp.abs(r)
    outer = jnp.sign(r) * safe_sqrt(2.0 * delta * a - delta * delta)
    return jnp.where(a <= delta, r, outer)


def residuals_xi(xi, data: Data, spec: Spec):
    """Weighted residuals over every scene's masked pixels, as one vector (in xi coordinates)."""
    parts = []
    for k, (renderer, base, target, sqrtw) in enumerate(zip(data.renderers, data.base, data.targets, data.sqrtw)):
        image = renderer(spec.with_values(base, xi, k))  # (pixels, 3): the renderer shades the fitted pixels only
        parts.append(((image - target) * sqrtw).reshape(-1))
    r = jnp.concatenate(parts) if len(parts) > 1 else parts[0]
    if spec.huber:
        r = huber_residual(r, data.huber_delta)
    return r


def residuals_at(points, data: Data, spec: Spec):
    """(B, m) residuals at each row of ``points`` (B, p): the shading stage alone, no derivatives."""
    return jax.vmap(lambda xi: residuals_xi(xi, data, spec))(points)


def jacobian_xi(xi, data: Data, spec: Spec):
    """``(r, dr/dxi)`` at ``xi`` by forward mode (a few coordinates, many pixels)."""
    r, tangent = jax.linearize(lambda x: residuals_xi(x, data, spec), xi)
    return r, jax.vmap(tangent, out_axes=1)(jnp.eye(xi.shape[0], dtype=xi.dtype))


def _residuals_of_y(y, data: Data, spec: Spec):
    # residuals in the solver's dtype (the renderer's may be float32): lineax wants one dtype throughout
    return residuals_xi(spec.xi_from_u(y / data.scale), data, spec).astype(y.dtype)


@functools.partial(jax.custom_jvp, nondiff_argnums=(2,))
def residuals_y(y, data: Data, spec: Spec):
    """The residuals in the solver's coordinates ``y = u * scale``.

    Its JVP is ``J t`` with ``J`` the forward Jacobian, built once at ``y``. So a
    solver that linearises it (optimistix's Gauss-Newton family) holds ``J`` as a
    plain matrix: its normal equations ``J^T J`` are one matrix product, not a
    transpose of the shading stage, and the compiled step holds one traced copy
    of the shading stage instead of a primal, a tangent and a transposed one.
    The data are constants of the fit (no tangent is taken with respect to them).
    """
    return _residuals_of_y(y, data, spec)


@residuals_y.defjvp
def _residuals_y_jvp(spec, primals, tangents):
    y, data = primals
    ty, _ = tangents
    r, J = jacobian_xi_y(y, data, spec)
    return r, J @ ty


def jacobian_xi_y(y, data: Data, spec: Spec):
    """``(r, dr/dy)`` at ``y``: one forward Jacobian through the map and the shading stage."""
    r, tangent = jax.linearize(lambda yy: _residuals_of_y(yy, data, spec), y)
    return r, jax.vmap(tangent, out_axes=1)(jnp.eye(y.shape[0], dtype=y.dtype))


def objective(y, data: Data, spec: Spec):
    """What the optimistix solver sees: residuals (least squares) or half their squared norm (minimisers)."""
    r = residuals_y(y, data, spec)
    if spec.minimiser:
        return 0.5 * jnp.sum(r * r), None
    return r, None
