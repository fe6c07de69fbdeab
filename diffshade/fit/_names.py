"""Parameter names: where ``"kd"``, ``"sphere.ks"``, ``"light1.intensity"`` live in a scene.

A name is a field (``PARAMETERS``) or ``"<owner>.<field>"``: a shape's id (the
Mitsuba id) for material values, ``"light<k>"`` (``k`` indexes
``scene.lights``) or ``"ambient"`` for light values. A bare field is accepted
where it is unambiguous. ``resolve`` turns a name into a ``Loc``; ``get`` and
``replace`` read and write the value there in a ``ShadingParams``.

Neighbours: _problem.py (builds the fitted values from these locations),
scene/ (``ShadingParams``, the lights).
"""

from __future__ import annotations

import math
import warnings
from typing import NamedTuple

import equinox as eqx
import numpy as np

from ..scene import PointLight, Scene, SpotLight

__all__ = ["PARAMETERS", "DEFAULT_BOUNDS", "RGB_FIELDS", "SCALAR_FIELDS", "RAYTRACE_FIELDS", "LINEAR_FIELDS", "Loc", "resolve", "get", "replace", "start_value", "bounds_for", "checked_bounds"]

#: The fields a fit can recover (a name is a field, or ``"<owner>.<field>"``).
PARAMETERS = ("ka", "kd", "ks", "n", "attenuation", "intensity", "kr", "kt", "ior")

#: Physical ranges of each field (lower, upper); an infinite upper bound means softplus.
DEFAULT_BOUNDS = {
    "ka": (0.0, 1.0),
    "kd": (0.0, 1.0),
    "ks": (0.0, 1.0),
    "n": (1.0, math.inf),
    "intensity": (0.0, math.inf),
    "attenuation": (0.0, math.inf),
    "kr": (0.0, 1.0),
    "kt": (0.0, 1.0),
    "ior": (1.0, 3.0),  # vacuum to past diamond's 2.42; below 1 (a bubble): bounds={"ior": (lo, hi)}
}

#: Colour values: RGB, or one grey value shared by the channels.
RGB_FIELDS = ("ka", "kd", "ks", "intensity", "kr", "kt")

#: The ray tracer's values: a fit of them needs ``method="raytrace"``.
RAYTRACE_FIELDS = ("kr", "kt", "ior")

#: One number per material, not a colour.
SCALAR_FIELDS = ("n", "ior")

#: The image is jointly linear in these at fixed exponent and lights (the start scan solves them).
LINEAR_FIELDS = ("ka", "kd", "ks")

_MATERIAL_FIELDS = ("ka", "kd", "ks", "n", "kr", "kt", "ior")


class Loc(NamedTuple):
    """Where a value lives in one scene's ``ShadingParams``."""

    owner: str  # "material" | "light" | "ambient"
    index: int
    field: str


def _material(scene: Scene, name: str, owner: str, fld: str, where: str) -> Loc:
    shape_names = [s.name for s in scene.shapes]
    if not owner:
        if len(scene.shapes) != 1:
            raise ValueError(
                f"{where}: parameter {name!r} is ambiguous, the scene has {len(scene.shapes)} shapes; "
                f"name one as '<id>.{fld}' with an id among {shape_names}"
            )
        return Loc("material", 0, fld)
    if owner not in shape_names:
        raise ValueError(f"{where}: parameter {name!r} names no shape; shape ids are {shape_names}")
    return Loc("material", shape_names.index(owner), fld)


def _light_index(scene: Scene, name: str, owner: str, fld: str, where: str) -> int:
    count = len(scene.lights)
    if not owner:
        if count != 1:
            raise ValueError(
                f"{where}: parameter {name!r} is ambiguous, the scene has {count} local lights; "
                f"name one as 'light<k>.{fld}' (k in 0..{max(count - 1, 0)}) or 'ambient.intensity'"
            )
        return 0
    if not (owner.startswith("light") and owner[5:].isdigit()):
        raise ValueError(f"{where}: parameter {name!r}: a light is named 'light<k>' or 'ambient', got {owner!r}")
    k = int(owner[5:])
    if not 0 <= k < count:
        raise ValueError(f"{where}: parameter {name!r}: the scene has {count} lights")
    return k


def resolve(scene: Scene, name: str, where: str) -> Loc:
    """The location of parameter ``name`` in ``scene`` (module docstring for the naming)."""
    owner, _, fld = name.rpartition(".")
    if fld not in PARAMETERS:
        raise ValueError(f"unknown parameter {name!r}: the field must be one of {', '.join(PARAMETERS)}")
    if fld in _MATERIAL_FIELDS:
        return _material(scene, name, owner, fld, where)
    if fld == "intensity" and owner == "ambient":
        if scene.ambient is None:
            raise ValueError(f"{where}: parameter {name!r}: the scene has no ambient light")
        return Loc("ambient", 0, fld)
    k = _light_index(scene, name, owner, fld, where)
    if fld == "attenuation" and not isinstance(scene.lights[k], (PointLight, SpotLight)):
        raise ValueError(
            f"{where}: parameter {name!r}: light {k} is a {type(scene.lights[k]).__name__}, which has no attenuation"
        )
    return Loc("light", k, fld)


def get(params, loc: Loc):
    """The value at ``loc`` (attenuation as the tuple ``(c, l, q)``)."""
    if loc.owner == "material":
        obj = params.materials[loc.index]
    elif loc.owner == "light":
        obj = params.lights[loc.index]
    else:
        obj = params.ambient
    if loc.field == "attenuation":
        a = obj.attenuation
        return (a.c, a.l, a.q)
    return getattr(obj, loc.field)


def replace(params, loc: Loc, value):
    """``params`` with the value at ``loc`` replaced (a pytree surgery, traceable)."""
    return eqx.tree_at(lambda p: get(p, loc), params, value)


def start_value(scene: Scene, loc: Loc, grey: bool, name: str) -> np.ndarray:
    """The scene's own value at ``loc`` as a float64 vector (a grey value: the channels' mean)."""
    v = get(scene.params, loc)
    if loc.field == "attenuation":
        return np.array([float(np.asarray(x)) for x in v])
    v = np.asarray(v, dtype=np.float64)
    if loc.field in SCALAR_FIELDS:
        return v.reshape(1)
    if grey:
        if not np.allclose(v, v[0]):
            warnings.warn(f"{name} is fitted as one grey value but starts at {v.tolist()}; starting from their mean")
        return np.array([float(v.mean())])
    return v.reshape(3)


def checked_bounds(bounds, params: list) -> dict:
    """``bounds`` as a dict of ``(lo, hi)`` floats, keyed by a field or one of ``params``.

    A key that is neither a field nor a name is an error; one for a field or a
    name that nothing in ``params`` has is a warning (it would be ignored).
    """
    if bounds is None:
        return {}
    if not isinstance(bounds, dict):
        raise TypeError(f"bounds must be a dict of name: (lower, upper), got {type(bounds).__name__}")
    fields = {p.rpartition(".")[2] for p in params}
    out = {}
    for key, pair in bounds.items():
        if not isinstance(key, str) or (key.rpartition(".")[2] not in PARAMETERS):
            raise ValueError(f"bounds names {key!r}, which is not a parameter; keys are fields ({', '.join(PARAMETERS)}) or names in params")
        if key not in params and key not in fields:
            warnings.warn(f"bounds for {key!r} are ignored: nothing fitted is {key!r} (params {params})", stacklevel=4)
        try:
            lo, hi = (float(x) for x in pair)
        except (TypeError, ValueError):
            raise ValueError(f"bounds for {key!r} must be a pair (lower, upper), got {pair!r}") from None
        out[key] = (lo, hi)
    return out


def bounds_for(bounds: dict, name: str, fld: str) -> tuple:
    """``(lo, hi)`` of ``name``: ``DEFAULT_BOUNDS`` overridden by field, then by full name (``bounds`` checked)."""
    lo, hi = DEFAULT_BOUNDS[fld]
    for key in (fld, name):
        if key in bounds:
            lo, hi = bounds[key]
    if not lo < hi:
        raise ValueError(f"bounds for {name!r} must have lower < upper, got ({lo}, {hi})")
    if fld in ("ka", "kd", "ks", "intensity", "attenuation", "kr", "kt") and lo < 0:
        raise ValueError(f"bounds for {name!r}: {fld} is non-negative, got a lower bound {lo}")
    if fld == "n" and lo < 1:
        raise ValueError(f"bounds for {name!r}: the exponent n is >= 1, got a lower bound {lo}")
    if fld == "ior" and lo <= 0:
        raise ValueError(f"bounds for {name!r}: an index of refraction is > 0, got a lower bound {lo}")
    return lo, hi
