"""The sentences of a fit's diagnostics, built from _uncertainty's numbers.

One sentence per thing the images do not determine:

* a value whose column of the Jacobian is zero: "ks does not change the fitted
  pixels (no highlight falls on the fitted pixels): the images do not determine
  it", with a hint per field (``HINTS``);
* a null direction shared by two values with equal relative weights: their
  product (opposite signs: "kd and intensity: only their product is
  determined") or their ratio (equal signs);
* within one value: "only a combination of its channels is determined";
* fewer residuals than coordinates: no uncertainty can be estimated.

And one that is determined but constrained (``bound_sentences``, not counted
against ``identifiable``): a value that ends within ``EDGE`` of its range of a
bound, where the best fit lies at the bound or beyond it (a target in other
units than radiance, a range too narrow).

Neighbours: _uncertainty.py (the numbers), _fit.py (warns with these).
"""

from __future__ import annotations

import math

import numpy as np

from ._maps import EDGE, Sigmoid, Softplus
from ._problem import Spec
from ._uncertainty import NullDirection, Uncertainty

__all__ = ["HINTS", "diagnostics", "bound_sentences"]

HINTS = {
    "ka": "no ambient light reaches the fitted pixels, or it is zero",
    "ks": "no highlight falls on the fitted pixels",
    "n": "no highlight falls on the fitted pixels, or ks is 0",
    "kd": "no light reaches the fitted pixels",
    "intensity": "the light reaches none of the fitted pixels",
    "attenuation": "the light reaches none of the fitted pixels",
    "kr": "no fitted pixel sees a mirror ray of this material (method='raytrace'), or what it reflects is black",
    "kt": "no fitted pixel sees through this material (method='raytrace'), or what is behind it is black",
    "ior": "no fitted pixel sees a ray refracted or Fresnel-weighted by this material (method='raytrace')",
}

#: Two values whose relative weights in a null direction agree to this are a product or a ratio.
_EQUAL_SHARE = 0.95


def _dead_sentences(owner, labels, dead) -> list:
    out = []
    for value in dict.fromkeys(owner[j] for j in np.flatnonzero(dead)):
        cols = [j for j in np.flatnonzero(dead) if owner[j] is value]
        which = "" if len(cols) == value.size else " (" + ", ".join(labels[j] for j in cols) + ")"
        out.append(
            f"{value.name}{which} does not change the fitted pixels ({HINTS.get(value.field, 'no effect')}): "
            "the images do not determine it"
        )
    return out


def _kind(owner, d: NullDirection, names: tuple) -> str:
    mags = np.abs(d.relative) / np.max(np.abs(d.relative))
    if len(names) == 2 and np.all(mags > _EQUAL_SHARE):
        first = [owner[j].name == names[0] for j in d.coords]
        signs = np.sign(d.relative)
        opposite = all(signs[a] != signs[b] for a in range(len(first)) for b in range(len(first)) if first[a] != first[b])
        return "only their product is determined" if opposite else "only their ratio is determined"
    if len(names) == 1:
        return "only a combination of its channels is determined"
    return "only a combination of them is determined"


def diagnostics(spec: Spec, labels: list, u: Uncertainty) -> list:
    """The sentences for what ``u`` finds undetermined (empty when everything is determined)."""
    owner = [v for v in spec.values for _ in range(v.size)]
    out = _dead_sentences(owner, labels, u.dead)
    groups: dict = {}
    for d in u.null:
        names = tuple(dict.fromkeys(owner[j].name for j in d.coords))
        groups.setdefault((names, _kind(owner, d, names)), []).extend(labels[j] for j in d.coords)
    for (names, kind), labs in groups.items():
        out.append(f"{' and '.join(names)}: {kind} (coordinates {', '.join(dict.fromkeys(labs))})")
    if not np.isfinite(u.sigma):
        out.append(f"{u.residuals} residuals for {u.identified} coordinates: too few pixels to estimate the uncertainty")
    return out


def bound_sentences(spec: Spec, labels: list, xi) -> list:
    """A sentence for each coordinate of an element-wise map (sigmoid, softplus) that ends within ``EDGE`` of a bound."""
    out, offset = [], 0
    for v, x in zip(spec.values, spec.split(np.asarray(xi, np.float64))):
        if isinstance(v.map, (Sigmoid, Softplus)):
            lo, hi = v.map.range
            span = hi - lo if math.isfinite(hi) else max(1.0, float(np.max(np.abs(x))))
            for j, value in enumerate(x):
                side = "lower" if value - lo <= EDGE * span else "upper" if math.isfinite(hi) and hi - value <= EDGE * span else None
                if side:
                    out.append(
                        f"{labels[offset + j]} ends at {value:.6g}, at the {side} bound of its range ({lo:g}, {hi:g}): "
                        "the best fit lies there or beyond; check the target's scale, or widen the range with bounds="
                    )
        offset += v.size
    return out
