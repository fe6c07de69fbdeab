"""``fit``: recover material and light values from images by Gauss-Newton-type least squares.

A fit runs the geometry stage once per scene (``prepare``) and then solves

    min_theta  sum_pixels  w * (render(theta) - target)^2

over a mask (default: every pixel that sees geometry) with an optimistix solver:
Levenberg-Marquardt by default, Gauss-Newton, Dogleg, BFGS, or any optimistix
solver object. The shading stage is noise-free and its Jacobian exact (forward
mode: a few parameters, many pixels), so Gauss-Newton methods converge in tens
of iterations where a stochastic-gradient loop on a Monte Carlo renderer takes
hundreds (docs/benchmarks.md, section 6).

Parameters and their maps
-------------------------
Names (DESIGN.md): ``ka``, ``kd``, ``ks`` (RGB, or one grey value shared by the
channels: ``grey=("ks",)``), ``n``, ``attenuation`` (c, l, q) and light
``intensity``. With several shapes a material value is ``"<id>.kd"`` (the
shape's name, which is the Mitsuba id); with several lights a light value is
``"light<k>.intensity"`` (``k`` indexes ``scene.lights``) and the ambient light
is ``"ambient.intensity"``. A bare name is accepted where it is unambiguous.

The renderer takes physical values; the fit owns the maps from unconstrained
coordinates ``u`` (what the solver moves) to them:

=============== ================= ==========================================
value            default range     map
=============== ================= ==========================================
ka, kd, ks       (0, 1)            lo + (hi - lo) sigmoid(u)
n                (1, inf)          1 + softplus(u)
intensity        (0, inf)          softplus(u)
attenuation      (0, inf) each     softplus(u); or, when the scale is fixed,
                                   (c, l, q) = S softmax(u_c, u_l, 0)
=============== ================= ==========================================

``bounds={"kd": (0, 2)}`` (by field or full name) changes a range; an infinite
upper bound selects the softplus map. A start on or outside a range is moved
inside it with a warning. The solver's coordinates are ``u`` scaled by the
Jacobian's column norms at the start, so that LM's damping treats every
parameter alike whatever its units.

Scale convention for attenuation: ``f_att = 1 / (c + l d + q d^2)`` scaled by
``s`` is the same image as ``k_d`` (and the light's intensity) scaled by
``1/s``. When ``attenuation`` is fitted together with something it trades off
against (a ``kd`` or that light's ``intensity``), the fit holds ``c + l + q``
at its starting value ``S`` and recovers the shape of the fall-off; the scale
goes into ``kd`` / ``intensity``. ``FitResult.conventions`` says so. Fitted
alone, c, l and q are all free.

Hard cases
----------
* A high exponent from a low start (n = 200 from n = 5): the gradient in n
  vanishes away from the highlight and a wrong ``ks`` can drive the fit to
  ``ks -> 0``, where n has no effect. So when ``n`` is fitted the start is
  improved first (``init="scan"``, the default with ``n``): ``n`` is scanned
  over ``SCAN_EXPONENTS`` (log-spaced 1 ... 1024) and at each value the
  material coefficients, in which the image is linear, are solved by linear
  least squares; the fit starts from the best pair. Attenuation is scanned the
  same way over shapes (c : l : q) on a grid of the simplex: from the
  inverse-square default, a joint fit with kd otherwise slides into a corner.
* A solver step that produces non-finite values (an undamped Gauss-Newton
  step through a near-singular system) ends the fit at the last finite
  iterate, with ``converged=False`` and a warning.
* Degenerate problems (``kd`` with the light's intensity; ``ka`` with no
  ambient light; ``ks`` with the highlight out of view): the Jacobian at the
  optimum is rank-deficient. ``FitResult.diagnostics`` names the combination
  the images do not determine (e.g. "kd and light0.intensity: only their
  product is determined"), the standard errors of the values involved are
  ``inf`` and a warning is emitted. Nothing is NaN.
* Targets that are all zero, hold NaN or negative values, or have the wrong
  size are rejected with an error naming the problem.

Uncertainty
-----------
``stderr`` is the Gauss-Newton covariance ``s^2 (J^T W J)^-1`` at the optimum,
with ``s^2 = RSS / (m - p)`` estimated from the residuals (m residuals, p
identified coordinates), propagated to each reported value. It is the
standard error of a least-squares estimate under independent noise of equal
variance (or variance ``s^2 / w``); ``tests/test_fit.py`` checks its
calibration over 100 seeded noise draws.

Neighbours: render.py (``prepare``, the shading stage this differentiates),
scene.py (``ShadingParams``), metrics.py (masks), cli.py (``diffshade fit``),
fits/ (one script per problem).
"""

from __future__ import annotations

import functools
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from .._numerics import safe_sqrt
from ..scene import PointLight, SpotLight
from ..render import cast_floats, prepare
from ..scene import Scene

__all__ = ["fit", "FitResult", "PARAMETERS", "SOLVERS", "SCAN_EXPONENTS", "DEFAULT_BOUNDS"]

#: The fields a fit can recover (a name is a field, or ``"<owner>.<field>"``).
PARAMETERS = ("ka", "kd", "ks", "n", "attenuation", "intensity")

#: Solver names accepted by ``fit(solver=...)``.
SOLVERS = ("lm", "gauss_newton", "dogleg", "bfgs")

#: Physical ranges of each field (lower, upper); an infinite upper bound means softplus.
DEFAULT_BOUNDS = {
    "ka": (0.0, 1.0),
    "kd": (0.0, 1.0),
    "ks": (0.0, 1.0),
    "n": (1.0, math.inf),
    "intensity": (0.0, math.inf),
    "attenuation": (0.0, math.inf),
}

#: Exponents tried by the ``"scan"`` start (log-spaced, ratio sqrt 2).
SCAN_EXPONENTS = tuple(float(x) for x in np.geomspace(1.0, 1024.0, 21))

#: Attenuation shapes tried by the ``"scan"`` start: the interior points of a triangular grid of
#: this many steps per side on the simplex c + l + q = S (36 shapes).
SIMPLEX_STEPS = 10

#: A start closer than this fraction of its range to a bound is moved inside (with a warning).
_EDGE = 1e-3

_RGB_FIELDS = ("ka", "kd", "ks", "intensity")
_LINEAR_FIELDS = ("ka", "kd", "ks")  # the image is jointly linear in these at fixed n, lights


# --------------------------------------------------------------------------- the problem


class _Loc(NamedTuple):
    """Where a value lives in one scene's ``ShadingParams``."""

    owner: str  # "material" | "light" | "ambient"
    index: int
    field: str


class _Block(NamedTuple):
    """One fitted value: its name, where it lives in each scene, and its coordinates."""

    name: str
    field: str
    locs: tuple  # one _Loc per scene
    grey: bool
    lo: float
    hi: float
    fixed_sum: float  # attenuation only: c + l + q held at this value (0.0 = free)

    @property
    def size(self) -> int:
        """Number of free physical coordinates (xi) of this value."""
        if self.field == "n" or (self.grey and self.field in _RGB_FIELDS):
            return 1
        if self.field == "attenuation" and self.fixed_sum:
            return 2
        return 3

    def labels(self) -> list:
        if self.size == 1:
            return [self.name]
        if self.field == "attenuation":
            return [f"{self.name}.{c}" for c in "clq"[: self.size]]
        return [f"{self.name}[{c}]" for c in "rgb"]

    def report_map(self):
        """(L, offset): the reported value is ``L @ xi + offset`` (attenuation reports c, l and q)."""
        if self.field == "attenuation" and self.fixed_sum:
            return np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, -1.0]]), np.array([0.0, 0.0, self.fixed_sum])
        return np.eye(self.size), np.zeros(self.size)


def _physical(block: _Block, xi):
    """The renderer's value (shape (3,), () or the tuple (c, l, q)) from the block's xi."""
    if block.field == "n":
        return xi[0]
    if block.field == "attenuation":
        if block.fixed_sum:
            return xi[0], xi[1], block.fixed_sum - xi[0] - xi[1]
        return xi[0], xi[1], xi[2]
    if block.grey:
        return jnp.broadcast_to(xi[0], (3,))
    return xi


def _sigmoid(u, xp):
    return 0.5 * (1.0 + xp.tanh(0.5 * u))  # = 1 / (1 + exp(-u)), without overflow


def _xi_from_u(block: _Block, u, xp=jnp):
    """The block's physical coordinates from the solver's unconstrained ones (``xp``: jnp or numpy)."""
    if block.field == "attenuation" and block.fixed_sum:
        z = xp.concatenate([u, xp.zeros((1,), u.dtype)])
        e = xp.exp(z - xp.max(z))
        return block.fixed_sum * (e / xp.sum(e))[:2]
    if math.isinf(block.hi):
        return block.lo + xp.logaddexp(0.0, u)  # softplus
    return block.lo + (block.hi - block.lo) * _sigmoid(u, xp)


def _dxi_du(block: _Block, u: np.ndarray) -> np.ndarray:
    """Jacobian of ``_xi_from_u`` (numpy), for scaling the solver's coordinates."""
    if block.field == "attenuation" and block.fixed_sum:
        z = np.concatenate([u, [0.0]])
        e = np.exp(z - z.max())
        p = e / e.sum()
        return block.fixed_sum * (np.diag(p) - np.outer(p, p))[:2, :2]
    if math.isinf(block.hi):
        return np.diag(_sigmoid(u, np))
    sg = _sigmoid(u, np)
    return np.diag((block.hi - block.lo) * sg * (1.0 - sg))


def _u_from_xi(block: _Block, xi: np.ndarray) -> np.ndarray:
    """Inverse of ``_xi_from_u`` (numpy, at a start already inside the range)."""
    xi = np.asarray(xi, dtype=np.float64)
    if block.field == "attenuation" and block.fixed_sum:
        q = block.fixed_sum - xi.sum()
        return np.log(xi / q)
    if math.isinf(block.hi):
        x = xi - block.lo
        return x + np.log(-np.expm1(-x))  # softplus^-1, stable for large and small x
    t = (xi - block.lo) / (block.hi - block.lo)
    return np.log(t) - np.log1p(-t)


def _interior(block: _Block, xi: np.ndarray) -> np.ndarray:
    """``xi`` moved at least ``_EDGE`` of the range inside it (the linear scan's clip)."""
    if block.field == "attenuation" and block.fixed_sum:
        lo = _EDGE * block.fixed_sum
        xi = np.clip(xi, lo, None)
        total = xi.sum()
        if total > (1.0 - _EDGE) * block.fixed_sum:
            xi = xi * (1.0 - _EDGE) * block.fixed_sum / total
        return xi
    span = block.hi - block.lo if not math.isinf(block.hi) else max(1.0, float(np.max(np.abs(xi))))
    lo = block.lo + _EDGE * span
    hi = block.hi - _EDGE * span if not math.isinf(block.hi) else np.inf
    return np.clip(xi, lo, hi)


def _get(params, loc: _Loc):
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


def _where(loc: _Loc):
    def where(params):
        return _get(params, loc)

    return where


def _set(params, blocks, xis, scene_index: int):
    """``params`` of scene ``scene_index`` with every block's value replaced."""
    for block, xi in zip(blocks, xis):
        loc = block.locs[scene_index]
        value = _physical(block, xi)
        params = eqx.tree_at(_where(loc), params, value)
    return params


class _Spec(NamedTuple):
    """The static, hashable description of a fit problem (a jit cache key)."""

    blocks: tuple
    huber: bool
    minimiser: bool

    @property
    def sizes(self):
        return tuple(b.size for b in self.blocks)


def _split(spec: _Spec, flat):
    out, k = [], 0
    for size in spec.sizes:
        out.append(flat[k : k + size])
        k += size
    return out


def _residuals_xi(xi_flat, args, spec: _Spec):
    """Weighted residuals over every scene's masked pixels, as one vector (in xi coordinates)."""
    xis = _split(spec, xi_flat)
    parts = []
    for k, (renderer, base, target, idx, sqrtw) in enumerate(
        zip(args["renderers"], args["base"], args["targets"], args["idx"], args["sqrtw"])
    ):
        params = _set(base, spec.blocks, xis, k)
        image = renderer(params).reshape(-1, 3)[idx]
        parts.append(((image - target) * sqrtw).reshape(-1))
    r = jnp.concatenate(parts) if len(parts) > 1 else parts[0]
    if spec.huber:
        r = _huber_residual(r, args["huber_delta"])
    return r


def _huber_residual(r, delta):
    """``sign(r) sqrt(2 rho(r))`` for Huber's rho: least squares on it minimises the Huber loss.

    ``rho(r) = r^2 / 2`` for ``|r| <= delta``, ``delta (|r| - delta / 2)`` beyond;
    the transform is ``r`` itself inside (so it is smooth through 0) and
    ``sign(r) sqrt(2 delta |r| - delta^2)`` outside, whose argument is >= delta^2 > 0
    where it is used (``safe_sqrt`` guards the discarded branch).
    """
    a = jnp.abs(r)
    outer = jnp.sign(r) * safe_sqrt(2.0 * delta * a - delta * delta)
    return jnp.where(a <= delta, r, outer)


def _xi_of_y(y, args, spec: _Spec):
    u = y / args["scale"]  # one u per xi coordinate (the softmax keeps its last logit at 0)
    parts = [_xi_from_u(b, uu) for b, uu in zip(spec.blocks, _split(spec, u))]
    return jnp.concatenate(parts)


def _objective(y, args, spec: _Spec):
    # residuals in the solver's dtype (the renderer's may be float32): lineax wants one dtype throughout
    r = _residuals_xi(_xi_of_y(y, args, spec), args, spec).astype(y.dtype)
    if spec.minimiser:
        return 0.5 * jnp.sum(r * r), None
    return r, None


# --------------------------------------------------------------------------- compiled pieces

_CACHE: dict = {}
_CACHE_LIMIT = 32


def _shape_key(tree):
    leaves, treedef = jax.tree_util.tree_flatten(tree)
    return treedef, tuple((tuple(np.shape(x)), str(jnp.result_type(x))) for x in leaves)


def _compiled(kind: str, fn, static, *example):
    """``jax.jit(fn)`` lowered and compiled for ``example``'s shapes, cached; (compiled, seconds compiling)."""
    key = (kind, static, _shape_key(example))
    try:
        hit = _CACHE.get(key)
    except TypeError:  # an unhashable user solver: compile every time
        key, hit = None, None
    if hit is not None:
        return hit, 0.0
    t0 = time.perf_counter()
    compiled = jax.jit(fn).lower(*example).compile()
    seconds = time.perf_counter() - t0
    if key is not None:
        if len(_CACHE) >= _CACHE_LIMIT:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = compiled
    return compiled, seconds


def _state_loss(state, y, args, spec):
    """The loss at the accepted iterate ``y``, read from the solver state where it holds it."""
    f_info = getattr(state, "f_info", None)
    residual = getattr(f_info, "residual", None)
    if residual is not None:
        return jnp.sum(residual * residual)
    f = getattr(f_info, "f", None)
    if f is not None and spec.minimiser:
        return 2.0 * f
    out, _ = _objective(y, args, spec)
    return 2.0 * out if spec.minimiser else jnp.sum(out * out)


def _solver_state(y, args, spec: _Spec, solver):
    fn = functools.partial(_objective, spec=spec)
    f_struct, aux_struct = jax.eval_shape(lambda: fn(y, args))
    return fn, solver.init(fn, y, args, {}, f_struct, aux_struct, frozenset())


def _solve_init(y0, args, *, spec: _Spec, solver):
    """The solver's initial state, as its array leaves (the first is y), and the start's loss."""
    fn, state = _solver_state(y0, args, spec, solver)
    done, result = solver.terminate(fn, y0, args, {}, state, frozenset())
    out, _ = fn(y0, args)
    loss = 2.0 * out if spec.minimiser else jnp.sum(out * out)
    return tuple(jax.tree_util.tree_leaves(eqx.filter((y0, state), eqx.is_array))), done, result._value, loss


def _solve_step(leaves, args, *, spec: _Spec, solver):
    """One solver step on the state's array leaves (from ``_solve_init`` or a previous step).

    The state also holds static parts (the Jacobian operator's jaxpr), which cannot
    cross a jit boundary: they are rebuilt here by ``solver.init`` on the traced y
    and combined with the leaves, as optimistix's own loop does inside one trace.
    """
    y = leaves[0]
    fn, state0 = _solver_state(y, args, spec, solver)
    dynamic0, static = eqx.partition((y, state0), eqx.is_array)
    y, state = eqx.combine(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(dynamic0), leaves), static)
    y, state, _ = solver.step(fn, y, args, {}, state, frozenset())
    done, result = solver.terminate(fn, y, args, {}, state, frozenset())
    loss = _state_loss(state, y, args, spec)
    return tuple(jax.tree_util.tree_leaves(eqx.filter((y, state), eqx.is_array))), done, result._value, loss


def _iterate(init_fn, step_fn, y0, args, max_steps: int, on_step):
    """Run the compiled solver step by step from Python (progress lines, no host callbacks).

    Returns ``(y, steps, done, result, losses (steps + 1,), iterates (steps + 1, p))``.
    """
    leaves, done, result, loss = init_fn(y0, args)
    ys, losses, k = [np.asarray(y0)], [float(loss)], 0
    while not bool(done) and k < max_steps:
        leaves, done, result, loss = step_fn(leaves, args)
        k += 1
        ys.append(np.asarray(leaves[0]))
        losses.append(float(loss))
        if on_step is not None:
            on_step(k, losses[-1], ys[-1])
    return leaves[0], k, done, result, np.array(losses), np.stack(ys)


def _jacobian_xi(xi, args, *, spec: _Spec):
    r = _residuals_xi(xi, args, spec)
    return r, jax.jacfwd(lambda x: _residuals_xi(x, args, spec))(xi)


# --------------------------------------------------------------------------- result


@dataclass
class FitResult:
    """What ``fit`` found, how sure it is, and what it cost.

    Attributes:
        params: name -> fitted value (``np.ndarray`` (3,) for RGB values and
            attenuation's (c, l, q); ``float`` for n and grey values).
        stderr: name -> standard error, same shapes (``inf`` where the images do
            not determine the value: see ``diagnostics``).
        loss: mean squared weighted residual per pixel channel at the optimum
            (for the Huber loss, the mean of ``2 rho(r)``).
        iterations: solver steps taken (function and Jacobian evaluations).
        seconds: ``geometry`` (prepare), ``init`` (start and scan), ``compile``,
            ``solve`` (the iterations), ``uncertainty`` (Jacobian at the optimum)
            and ``total``.
        converged: the solver met its tolerance within ``max_steps``.
        history: one entry per step, ``{"step", "loss", "params"}`` (loss as in ``loss``).
        labels: the free coordinates, e.g. ``"kd[r]"``, ``"attenuation.c"``.
        correlation: (p, p) correlation matrix of those coordinates (rows and
            columns of undetermined coordinates are 0, with 1 on the diagonal).
        identifiable: every fitted value is determined by the images.
        diagnostics: one sentence per combination the images do not determine.
        condition: condition number of the column-scaled Jacobian at the optimum.
        conventions: the scale conventions this fit used (attenuation).
        start_loss: the loss at the scene's own values (``history[0]`` is the
            solver's start, after the exponent scan).
        sigma: the residual noise estimate ``s`` (in the weighted image units).
        scenes: the scenes with the fitted values in; ``images()`` renders them.
    """

    params: dict
    stderr: dict
    loss: float
    iterations: int
    seconds: dict
    converged: bool
    history: list = field(repr=False)
    labels: list = field(repr=False)
    correlation: np.ndarray = field(repr=False)
    identifiable: bool = True
    diagnostics: list = field(default_factory=list)
    condition: float = 1.0
    conventions: list = field(default_factory=list)
    sigma: float = 0.0
    solver: str = ""
    residuals: int = 0
    start_loss: float = math.nan
    scenes: tuple = field(default=(), repr=False)
    renderers: tuple = field(default=(), repr=False)

    @property
    def scene(self):
        """The (first) scene with the fitted values in."""
        return self.scenes[0]

    def images(self) -> list:
        """The fitted renders, one per target, from the fit's own geometry stage (no second ``prepare``)."""
        return [np.asarray(r(s.params)) for r, s in zip(self.renderers, self.scenes)]

    def as_dict(self) -> dict:
        """JSON-ready: colour values as ``[r, g, b]`` lists, inf standard errors as ``None``."""

        def js(v):
            a = np.asarray(v, dtype=np.float64)
            if a.ndim == 0:
                return float(a) if np.isfinite(a) else None
            return [float(x) if np.isfinite(x) else None for x in a]

        return {
            "params": {k: js(v) for k, v in self.params.items()},
            "stderr": {k: js(v) for k, v in self.stderr.items()},
            "loss": float(self.loss),
            "iterations": int(self.iterations),
            "seconds": {k: float(v) for k, v in self.seconds.items()},
            "converged": bool(self.converged),
            "identifiable": bool(self.identifiable),
            "diagnostics": list(self.diagnostics),
            "conventions": list(self.conventions),
            "condition": float(self.condition) if np.isfinite(self.condition) else None,
            "sigma": float(self.sigma) if np.isfinite(self.sigma) else None,
            "solver": self.solver,
            "residuals": int(self.residuals),
            "start_loss": float(self.start_loss) if np.isfinite(self.start_loss) else None,
            "history": [{"step": h["step"], "loss": float(h["loss"])} for h in self.history],
        }

    def summary(self, truth=None) -> str:
        """A table of fitted values with standard errors (and the truth, if given)."""
        rows = []
        for name, value in self.params.items():
            v, e = np.atleast_1d(value), np.atleast_1d(self.stderr[name])
            t = None if truth is None or name not in truth else np.broadcast_to(np.asarray(truth[name], float), v.shape)
            for c in range(v.size):
                label = name if v.size == 1 else f"{name}[{'rgb'[c] if name.split('.')[-1] != 'attenuation' else 'clq'[c]}]"
                line = f"  {label:<28} {v[c]:>12.6g} +- {e[c]:<10.3g}"
                if t is not None:
                    rel = abs(v[c] - t[c]) / abs(t[c]) if t[c] != 0 else abs(v[c] - t[c])
                    line += f"  truth {t[c]:<10.6g} rel err {rel:.2e}"
                rows.append(line)
        head = (
            f"fit ({self.solver}): {'converged' if self.converged else 'NOT converged'} in {self.iterations} steps, "
            f"loss {self.loss:.3e}, {self.seconds.get('total', 0.0):.2f} s "
            f"(geometry {self.seconds.get('geometry', 0.0):.2f}, compile {self.seconds.get('compile', 0.0):.2f}, "
            f"solve {self.seconds.get('solve', 0.0):.3f})"
        )
        tail = [f"  ! {d}" for d in self.diagnostics] + [f"  note: {c}" for c in self.conventions]
        return "\n".join([head] + rows + tail)


# --------------------------------------------------------------------------- set-up


def _as_list(x, what):
    if isinstance(x, (list, tuple)):
        return list(x)
    return [x]


def _resolve(scene: Scene, name: str, where: str) -> _Loc:
    """The location of parameter ``name`` in ``scene`` (module docstring for the naming)."""
    owner, _, fld = name.rpartition(".")
    if fld not in PARAMETERS:
        raise ValueError(f"unknown parameter {name!r}: the field must be one of {', '.join(PARAMETERS)}")
    shape_names = [s.name for s in scene.shapes]
    local = [k for k, light in enumerate(scene.lights)]
    if fld in ("ka", "kd", "ks", "n"):
        if not owner:
            if len(scene.shapes) != 1:
                raise ValueError(
                    f"{where}: parameter {name!r} is ambiguous, the scene has {len(scene.shapes)} shapes; "
                    f"name one as '<id>.{fld}' with an id among {shape_names}"
                )
            return _Loc("material", 0, fld)
        if owner not in shape_names:
            raise ValueError(f"{where}: parameter {name!r} names no shape; shape ids are {shape_names}")
        return _Loc("material", shape_names.index(owner), fld)
    if fld == "intensity" and owner == "ambient":
        if scene.ambient is None:
            raise ValueError(f"{where}: parameter {name!r}: the scene has no ambient light")
        return _Loc("ambient", 0, fld)
    if not owner:
        if len(local) != 1:
            raise ValueError(
                f"{where}: parameter {name!r} is ambiguous, the scene has {len(local)} local lights; "
                f"name one as 'light<k>.{fld}' (k in 0..{max(len(local) - 1, 0)}) or 'ambient.intensity'"
            )
        k = 0
    else:
        if not (owner.startswith("light") and owner[5:].isdigit()):
            raise ValueError(f"{where}: parameter {name!r}: a light is named 'light<k>' or 'ambient', got {owner!r}")
        k = int(owner[5:])
        if not 0 <= k < len(scene.lights):
            raise ValueError(f"{where}: parameter {name!r}: the scene has {len(scene.lights)} lights")
    if fld == "attenuation" and not isinstance(scene.lights[k], (PointLight, SpotLight)):
        raise ValueError(
            f"{where}: parameter {name!r}: light {k} is a {type(scene.lights[k]).__name__}, which has no attenuation"
        )
    return _Loc("light", k, fld)


def _start_value(scene: Scene, loc: _Loc, grey: bool, name: str) -> np.ndarray:
    v = _get(scene.params, loc)
    if loc.field == "attenuation":
        return np.array([float(np.asarray(x)) for x in v])
    v = np.asarray(v, dtype=np.float64)
    if loc.field == "n":
        return v.reshape(1)
    if grey:
        if not np.allclose(v, v[0]):
            warnings.warn(f"{name} is fitted as one grey value but starts at {v.tolist()}; starting from their mean")
        return np.array([float(v.mean())])
    return v.reshape(3)


def _checked_target(target, shape, where, allow_negative=False) -> np.ndarray:
    t = np.asarray(target, dtype=np.float64)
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
    return m.astype(bool)


def _checked_weights(weights, shape, where):
    w = np.asarray(weights, dtype=np.float64)
    if w.shape == shape:
        w = np.repeat(w[..., None], 3, axis=-1)
    if w.shape != shape + (3,):
        raise ValueError(f"{where} must be (H, W) or (H, W, 3) = {shape + (3,)}, got {w.shape}")
    if not np.all(np.isfinite(w)) or np.any(w < 0):
        raise ValueError(f"{where} must be finite and >= 0")
    return w


def _solver(solver, rtol, atol):
    if not isinstance(solver, str):
        if isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
            return solver, type(solver).__name__, isinstance(solver, optx.AbstractMinimiser)
        raise TypeError(f"solver must be one of {SOLVERS} or an optimistix solver, got {type(solver).__name__}")
    name = solver.lower()
    # Normal equations (J^T J + lambda I) d = -J^T r by Cholesky instead of QR of the tall J: XLA's
    # CPU QR of an (m x p) matrix with m ~ 1e5 costs ~30x the Jacobian itself, the p x p Cholesky
    # nothing. Squaring the condition number is harmless here: the coordinates are column-scaled
    # (condition ~ 1-100) and an ill-posed problem is diagnosed from the SVD at the optimum.
    normal = lx.Normal(lx.Cholesky())
    if name in ("lm", "levenberg_marquardt"):
        return optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=normal), "lm", False
    if name in ("gn", "gauss_newton"):
        return optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=normal), "gauss_newton", False
    if name == "dogleg":
        return optx.Dogleg(rtol=rtol, atol=atol, linear_solver=normal), "dogleg", False
    if name == "bfgs":
        return optx.BFGS(rtol=rtol, atol=atol), "bfgs", True
    raise ValueError(f"unknown solver {solver!r}; choose one of {SOLVERS} or pass an optimistix solver")


def _bounds_for(bounds: dict, name: str, fld: str):
    lo, hi = DEFAULT_BOUNDS[fld]
    for key in (fld, name):
        if key in bounds:
            lo, hi = (float(x) for x in bounds[key])
    if not lo < hi:
        raise ValueError(f"bounds for {name!r} must have lower < upper, got ({lo}, {hi})")
    if fld in ("ka", "kd", "ks", "intensity", "attenuation") and lo < 0:
        raise ValueError(f"bounds for {name!r}: {fld} is non-negative, got a lower bound {lo}")
    if fld == "n" and lo < 1:
        raise ValueError(f"bounds for {name!r}: the exponent n is >= 1, got a lower bound {lo}")
    return lo, hi


def _scale_partners(block_names, fields_by_name, loc_by_name, light_index) -> bool:
    """Whether something fitted trades off with the attenuation of light ``light_index``."""
    for name in block_names:
        f, loc = fields_by_name[name], loc_by_name[name]
        if f == "kd" or (f == "intensity" and loc.owner == "light" and loc.index == light_index):
            return True
    return False


# --------------------------------------------------------------------------- the fit


def fit(
    scene,
    target,
    params=("kd",),
    *,
    solver="lm",
    mask=None,
    weights=None,
    loss: str = "l2",
    huber_delta=None,
    grey=(),
    bounds=None,
    init: str = "auto",
    shading: str | None = None,
    method: str = "raster",
    method_options=None,
    supersample: int = 1,
    dtype=None,
    backend: str = "auto",
    max_steps: int | None = None,
    rtol: float | None = None,
    atol: float | None = None,
    progress=None,
    allow_negative: bool = False,
) -> FitResult:
    """Fit the named material and light values of ``scene`` to ``target``.

    Args:
        scene: a ``Scene`` whose values are the starting point, or a list of
            scenes (one per target) sharing the fitted values by name, e.g. one
            material under different lights or seen from different cameras.
        target: ``(H, W, 3)`` linear-radiance image (or a list, one per scene)
            at the scene camera's film size.
        params: names to fit (module docstring): ``"kd"``, ``"sphere.ks"``,
            ``"light0.intensity"``, ``"attenuation"`` ...
        solver: ``"lm"`` (Levenberg-Marquardt, default), ``"gauss_newton"``,
            ``"dogleg"``, ``"bfgs"``, or an optimistix solver object.
        mask: ``(H, W)`` bool pixels to fit (a list, one per target); default:
            every pixel some geometry covers. For Mitsuba targets
            ``metrics.scene_interior_mask(scene)`` leaves out silhouettes.
        weights: ``(H, W)`` or ``(H, W, 3)`` non-negative per-pixel weights
            (inverse variances, if known), or a list, one per target.
        loss: ``"l2"`` or ``"huber"`` (robust to outliers).
        huber_delta: Huber's threshold in weighted image units; default 5% of
            the median target value over the mask.
        grey: names fitted as one value shared by R, G and B (e.g. ``("ks",)``).
        bounds: ``{field or name: (lo, hi)}`` ranges (``DEFAULT_BOUNDS``).
        init: ``"auto"`` (``"scan"`` when an exponent or an attenuation is
            fitted, else ``"start"``), ``"scan"`` or ``"start"`` (the scene's
            values as given).
        shading, supersample, backend: passed to ``prepare`` (use the
            supersampling the target was rendered with); ``shading`` defaults
            to ``"phong"`` (raster) or ``"gouraud"`` (radiosity).
        method: ``"raster"`` (local illumination, ``render.prepare``) or
            ``"radiosity"`` (``radiosity.prepare``: fits reflectances ``kd`` and
            area-light ``intensity`` through the radiosity solve, differentiated
            implicitly); ``method_options`` (dict) go to that ``prepare``
            (e.g. ``{"count": 2000, "samples": 4}``).
        dtype: the shading stage's float dtype (default JAX's default float).
        max_steps: solver step limit (default 100; 1000 for BFGS).
        rtol, atol: solver tolerances (default 1e-10 / 1e-12 in float64,
            1e-6 / 1e-8 in float32).
        progress: ``callable(step, loss, params)`` called after every step
            (``params``: name -> value), for progress lines.
        allow_negative: accept negative target values (noisy measurements);
            by default they are an error, as radiance is >= 0.

    Returns:
        ``FitResult``. Emits a warning when the fit did not converge or when the
        images do not determine some fitted value.
    """
    t_start = time.perf_counter()
    scenes = _as_list(scene, "scene")
    targets = _as_list(target, "target") if isinstance(target, (list, tuple)) else [target]
    for s in scenes:
        if not isinstance(s, Scene):
            raise TypeError(f"fit takes a diffshade Scene (or a list of them), got {type(s).__name__}")
    if len(targets) != len(scenes):
        raise ValueError(f"fit got {len(scenes)} scenes and {len(targets)} targets; give one target per scene")
    if isinstance(params, str):
        params = [p for p in params.split(",") if p]
    params = list(params)
    if not params:
        raise ValueError("fit needs at least one parameter name in params")
    if len(set(params)) != len(params):
        raise ValueError(f"params names a value twice: {params}")
    grey = tuple(grey)
    for g in grey:
        if g not in params:
            raise ValueError(f"grey names {g!r}, which is not among params {params}")
    if loss not in ("l2", "huber"):
        raise ValueError(f"loss must be 'l2' or 'huber', got {loss!r}")
    bounds = dict(bounds or {})
    if init not in ("auto", "scan", "start"):
        raise ValueError(f"init must be 'auto', 'scan' or 'start', got {init!r}")
    dtype = jnp.dtype(dtype) if dtype is not None else jnp.result_type(float)
    f64 = dtype == jnp.float64
    rtol = (1e-10 if f64 else 1e-6) if rtol is None else float(rtol)
    atol = (1e-12 if f64 else 1e-8) if atol is None else float(atol)
    solver_obj, solver_name, minimiser = _solver(solver, rtol, atol)
    if max_steps is None:
        max_steps = 1000 if minimiser else 100
    if int(max_steps) < 1:
        raise ValueError(f"max_steps must be >= 1, got {max_steps}")
    max_steps = int(max_steps)

    # ---- parameters: where each lives, its range, its start
    locs = {name: tuple(_resolve(s, name, f"scene {k}") for k, s in enumerate(scenes)) for name in params}
    fields = {name: name.rpartition(".")[2] for name in params}
    for name in grey:
        if fields[name] not in _RGB_FIELDS:
            raise ValueError(f"grey applies to colour values ({', '.join(_RGB_FIELDS)}), not {name!r}")
    conventions = []
    first_locs = {n: locs[n][0] for n in params}
    held = [n for n in params if fields[n] == "attenuation" and _scale_partners(params, fields, first_locs, first_locs[n].index)]
    blocks, xi0 = [], []
    for name in params:
        fld = fields[name]
        lo, hi = _bounds_for(bounds, name, fld)
        if held and fld == "kd" and not (fld in bounds or name in bounds) and not math.isinf(hi):
            # kd now carries the attenuation's scale: a reflectance times 1 / (c + l + q) is not bounded by 1
            hi = math.inf
            conventions.append(f"{name}: not bounded above, since it carries the scale of {', '.join(held)}")
        start = _start_value(scenes[0], locs[name][0], name in grey, name)
        fixed_sum = 0.0
        if name in held:
            fixed_sum = float(start.sum())
            conventions.append(
                f"{name}: c + l + q is held at its start value {fixed_sum:g}, because its scale trades off "
                "against kd and the light's intensity (only the shape of the fall-off and their product are seen)"
            )
            start = start[:2]
        block = _Block(name, fld, locs[name], name in grey, lo, hi, fixed_sum)
        inside = _interior(block, start)
        if not np.allclose(inside, start, rtol=0, atol=0):
            warnings.warn(
                f"{name} starts at {np.round(start, 6).tolist()}, on or outside its range ({lo:g}, {hi:g}); "
                f"starting from {np.round(inside, 6).tolist()} instead",
                stacklevel=2,
            )
        blocks.append(block)
        xi0.append(inside)
    spec = _Spec(tuple(blocks), loss == "huber", minimiser)
    labels = [lab for b in blocks for lab in b.labels()]

    # ---- geometry stage, targets, masks, weights
    t0 = time.perf_counter()
    fitted = tuple(params)
    options = dict(method_options or {})
    if method == "raster":
        renderers = [
            prepare(s, shading=shading or "phong", supersample=supersample, fitted=fitted, dtype=dtype, backend=backend, **options)
            for s in scenes
        ]
    elif method == "radiosity":
        from ..radiosity import prepare as prepare_radiosity  # noqa: PLC0415

        if shading not in (None, "flat", "gouraud"):
            raise ValueError(f"radiosity fits use 'flat' or 'gouraud' shading, got {shading!r}")
        bad = [n for n in params if fields[n] not in ("kd", "intensity")]
        if bad:
            raise ValueError(f"a radiosity fit recovers reflectances (kd) and area-light intensities, not {bad}")
        renderers = [
            prepare_radiosity(s, interpolate=shading != "flat", supersample=supersample, dtype=dtype, backend=backend, **options)
            for s in scenes
        ]
    else:
        raise ValueError(f"fit method must be 'raster' or 'radiosity', got {method!r}")
    renderers = jax.block_until_ready(renderers)
    t_geometry = time.perf_counter() - t0
    masks = _as_list(mask, "mask") if isinstance(mask, (list, tuple)) else [mask] * len(scenes)
    wlist = _as_list(weights, "weights") if isinstance(weights, (list, tuple)) else [weights] * len(scenes)
    if len(masks) != len(scenes) or len(wlist) != len(scenes):
        raise ValueError("mask and weights must be one array, or a list with one per target")
    idxs, tgts, sqrtws = [], [], []
    for k, (s, r, t) in enumerate(zip(scenes, renderers, targets)):
        shape = (s.camera.height, s.camera.width)
        where = "target" if len(scenes) == 1 else f"target {k}"
        tt = _checked_target(t, shape + (3,), where, allow_negative)
        covered = np.asarray(r.gbuffer.hit).reshape(shape[0], supersample, shape[1], supersample).any(axis=(1, 3))
        m = covered if masks[k] is None else _checked_mask(masks[k], shape, "mask" if len(scenes) == 1 else f"mask {k}")
        w = np.ones(shape + (3,)) if wlist[k] is None else _checked_weights(wlist[k], shape, "weights")
        m = m & np.any(w > 0, axis=-1)
        idx = np.flatnonzero(m.reshape(-1))
        if idx.size == 0:
            raise ValueError(f"{where}: the mask selects no pixel (nothing of the scene is covered there)")
        if not np.any(tt.reshape(-1, 3)[idx] > 0):
            raise ValueError(f"{where} is zero on every fitted pixel: there is nothing to fit")
        idxs.append(jnp.asarray(idx, dtype=jnp.int32))
        tgts.append(jnp.asarray(tt.reshape(-1, 3)[idx], dtype=dtype))
        sqrtws.append(jnp.asarray(np.sqrt(w.reshape(-1, 3)[idx]), dtype=dtype))
    m_res = sum(int(i.size) * 3 for i in idxs)
    if huber_delta is None:
        huber_delta = 0.05 * float(np.median(np.concatenate([np.asarray(t).reshape(-1) for t in tgts])))
        huber_delta = max(huber_delta, 1e-12)
    args = {
        "renderers": tuple(renderers),
        "base": tuple(cast_floats(s.params, dtype) for s in scenes),
        "targets": tuple(tgts),
        "idx": tuple(idxs),
        "sqrtw": tuple(sqrtws),
        "huber_delta": jnp.asarray(float(huber_delta), dtype=dtype),
        "scale": jnp.ones((sum(spec.sizes),), dtype=jnp.result_type(float)),
    }

    # ---- start: the scene's values, or the exponent scan
    t0 = time.perf_counter()
    compile_s = 0.0
    xi = np.concatenate(xi0)
    jac_fn, c = _compiled("jac", functools.partial(_jacobian_xi, spec=spec), spec, jnp.asarray(xi, dtype), args)
    compile_s += c
    r_start, _ = jac_fn(jnp.asarray(xi, dtype), args)
    start_loss = float(np.sum(np.asarray(r_start, np.float64) ** 2)) / m_res
    use_scan = init == "scan" or (init == "auto" and any(b.field in ("n", "attenuation") for b in blocks))
    if use_scan:
        xi, c = _scan_start(spec, xi, args, dtype)
        compile_s += c
    # the solver's coordinates: u scaled by the Jacobian's column norms (in u) at the start
    u0 = np.concatenate([_u_from_xi(b, x) for b, x in zip(blocks, _split(spec, xi))])
    _, J0 = jac_fn(jnp.asarray(xi, dtype), args)
    dxi_du = _block_diag([_dxi_du(b, uu) for b, uu in zip(blocks, _split(spec, u0))])
    colnorm = np.linalg.norm(np.asarray(J0, np.float64) @ dxi_du, axis=0)
    scale = np.where(colnorm > 0, colnorm, 1.0)
    scale = np.where(np.isfinite(scale), scale, 1.0)
    # The solver's own vector is in JAX's default float even for a float32 renderer: optimistix's
    # damping terms are default-float Python scalars, and a float64 y keeps its operator's
    # structure consistent (the residuals, the costly part, stay in ``dtype``).
    ydtype = jnp.result_type(float)
    args["scale"] = jnp.asarray(scale, dtype=ydtype)
    y0 = jnp.asarray(u0 * scale, dtype=ydtype)
    t_init = time.perf_counter() - t0 - compile_s

    # ---- the iterations
    init_fn, c1 = _compiled("solve_init", functools.partial(_solve_init, spec=spec, solver=solver_obj), (spec, solver_obj), y0, args)
    leaves0, _, _, _ = init_fn(y0, args)
    step_fn, c2 = _compiled("solve_step", functools.partial(_solve_step, spec=spec, solver=solver_obj), (spec, solver_obj), leaves0, args)
    compile_s += c1 + c2
    offset = [0]  # steps already reported, so a restart's progress lines continue the count

    def on_step(k, loss_value, y):
        u = np.asarray(y, np.float64) / scale
        values = _values(spec, np.concatenate([_xi_from_u(b, uu, np) for b, uu in zip(blocks, _split(spec, u))]))
        progress(k + offset[0], loss_value / m_res, values)

    callback = on_step if progress is not None else None
    t0 = time.perf_counter()
    y, steps, done, result, hist_loss, hist_y = _iterate(init_fn, step_fn, y0, args, max_steps, callback)
    # A coordinate driven into the flat tail of its map (a sigmoid or softmax saturated by a
    # long first step) has no gradient left to come back. Restart those from where they
    # started, the others from the optimum, and keep the restart if it fits better.
    for _ in range(MAX_RESTARTS):
        u_now = np.asarray(y, np.float64) / scale
        stuck = _saturated(spec, u_now)
        if not stuck.any():
            break
        u_try = np.where(stuck, u0, u_now)
        offset[0] = steps
        y2, steps2, done2, result2, hl2, hy2 = _iterate(init_fn, step_fn, jnp.asarray(u_try * scale, ydtype), args, max_steps, callback)
        if not hl2[-1] < hist_loss[-1] * (1.0 - 1e-9):
            break
        y, done, result = y2, done2, result2
        hist_loss = np.concatenate([hist_loss, hl2[1:]])
        hist_y = np.concatenate([hist_y, hy2[1:]])
        steps += steps2
    t_solve = time.perf_counter() - t0
    converged = bool(done) and int(result) == 0
    finite = np.all(np.isfinite(hist_y), axis=1) & np.isfinite(hist_loss)
    if not finite.all():
        last = int(np.flatnonzero(finite)[-1]) if finite.any() else 0
        warnings.warn(
            f"fit: the {solver_name} solver produced non-finite values at step {last + 1}; "
            f"returning step {last}, not converged",
            stacklevel=2,
        )
        hist_y, hist_loss = hist_y[: last + 1], hist_loss[: last + 1]
        y, steps, converged = jnp.asarray(hist_y[last]), last, False
        if not np.isfinite(hist_loss[last]):  # not even the start is finite: nothing to return
            raise FloatingPointError("fit: the loss is not finite at the start; check the scene and the target")

    # ---- uncertainty at the optimum
    t0 = time.perf_counter()
    u_opt = np.asarray(y, np.float64) / scale
    xi_opt = np.concatenate([_xi_from_u(b, uu, np) for b, uu in zip(blocks, _split(spec, u_opt))])
    r_opt, J = jac_fn(jnp.asarray(xi_opt, dtype), args)
    r_opt, J = np.asarray(r_opt, np.float64), np.asarray(J, np.float64)
    analysis = _uncertainty(spec, xi_opt, r_opt, J, labels, f64)
    t_unc = time.perf_counter() - t0

    if method == "radiosity":  # the solve at the optimum, eagerly: an unconverged one warns here
        for r, s, k in zip(renderers, scenes, range(len(scenes))):
            r.radiosities(_set(cast_floats(s.params, dtype), spec.blocks, [jnp.asarray(x, dtype) for x in _split(spec, xi_opt)], k))
    values = _values(spec, xi_opt)
    history = []
    scale_np = np.asarray(args["scale"], np.float64)
    for k in range(steps + 1):
        yk = np.asarray(hist_y[k], np.float64)
        xk = np.concatenate([_xi_from_u(b, uu, np) for b, uu in zip(blocks, _split(spec, yk / scale_np))])
        history.append({"step": k, "loss": float(hist_loss[k]) / m_res, "params": _values(spec, xk)})
    fitted_scenes = tuple(
        s.with_params(_set(s.params, spec.blocks, [jnp.asarray(x) for x in _split(spec, xi_opt)], k))
        for k, s in enumerate(scenes)
    )
    total = time.perf_counter() - t_start
    out = FitResult(
        params=values,
        stderr=analysis["stderr"],
        loss=float(np.sum(r_opt**2)) / m_res,
        iterations=steps,
        seconds={
            "geometry": t_geometry,
            "init": t_init,
            "compile": compile_s,
            "solve": t_solve,
            "uncertainty": t_unc,
            "total": total,
        },
        converged=converged,
        history=history,
        labels=labels,
        correlation=analysis["correlation"],
        identifiable=not analysis["diagnostics"],
        diagnostics=analysis["diagnostics"],
        condition=analysis["condition"],
        conventions=conventions,
        sigma=analysis["sigma"],
        solver=solver_name,
        residuals=m_res,
        start_loss=start_loss,
        scenes=fitted_scenes,
        renderers=tuple(renderers),
    )
    if not converged:
        why = "the step limit" if steps >= max_steps else f"solver result {int(result)}"
        warnings.warn(f"fit did not converge: stopped after {steps} steps by {why} (loss {out.loss:.3e})", stacklevel=2)
    for d in out.diagnostics:
        warnings.warn(f"fit: {d}", stacklevel=2)
    return out


#: Restarts of saturated coordinates after the solve (see ``fit``).
MAX_RESTARTS = 2

#: A coordinate whose map's slope, relative to its range, is below this is saturated.
_SATURATED = 1e-8


def _saturated(spec: _Spec, u: np.ndarray) -> np.ndarray:
    """Per solver coordinate: its block's map is saturated there (no gradient to leave a bound)."""
    out = []
    for b, uu in zip(spec.blocks, _split(spec, u)):
        if b.field == "attenuation" and b.fixed_sum:
            z = np.concatenate([uu, [0.0]])
            p = np.exp(z - z.max())
            p /= p.sum()
            out.append(np.full(uu.shape, bool(np.any(p < _SATURATED))))
        elif math.isinf(b.hi):
            out.append(_sigmoid(uu, np) < _SATURATED)  # softplus' slope
        else:
            sg = _sigmoid(uu, np)
            out.append(sg * (1.0 - sg) < _SATURATED)
    return np.concatenate(out)


def _block_diag(mats) -> np.ndarray:
    n = sum(m.shape[0] for m in mats)
    out, k = np.zeros((n, n)), 0
    for m in mats:
        out[k : k + m.shape[0], k : k + m.shape[0]] = m
        k += m.shape[0]
    return out


def _values(spec: _Spec, xi: np.ndarray) -> dict:
    out = {}
    for b, x in zip(spec.blocks, _split(spec, np.asarray(xi, np.float64))):
        L, off = b.report_map()
        v = L @ x + off
        out[b.name] = float(v[0]) if v.size == 1 else v
    return out


def _scan_impl(xi, candidates, index, lin, lo, hi, args, *, spec: _Spec):
    """For every candidate value of ``xi[index]``: the linear coefficients by least squares (clipped), and the loss.

    The image is jointly linear in the material coefficients (ka, kd, ks) at fixed
    exponent and lights, so one Gauss-Newton step from anywhere is their exact
    least-squares solution; ``pinv`` gives the minimum-norm one when the pixels do
    not determine them all.
    """

    def one(value):
        trial = xi.at[index].set(value)

        def r_of(values):
            return _residuals_xi(trial.at[lin].set(values), args, spec)

        x = trial[lin]
        if lin.shape[0]:
            r, lin_fn = jax.linearize(r_of, x)  # one trace of the shading stage, its Jacobian by vmap
            J = jax.vmap(lin_fn, out_axes=1)(jnp.eye(x.shape[0], dtype=x.dtype))
            step = -jnp.linalg.pinv(J.T @ J, hermitian=True) @ (J.T @ r)
            new = jnp.clip(x + step, lo, hi)
            trial = trial.at[lin].set(new)
            r = r + J @ (new - x)  # exact: the residuals are linear in these (approximate under Huber)
        else:
            r = r_of(x)
        loss = jnp.sum(r * r)
        return jnp.where(jnp.isfinite(loss), loss, jnp.inf), trial

    losses, trials = jax.lax.map(one, candidates)
    return trials[jnp.argmin(losses)], losses


def _simplex_grid(total: float, steps: int = SIMPLEX_STEPS) -> np.ndarray:
    """(K, 3) interior points of the simplex ``c + l + q = total`` on a triangular grid."""
    pts = [(i, j, steps - i - j) for i in range(1, steps) for j in range(1, steps - i)]
    return total * np.array(pts, dtype=np.float64) / steps


def _scan_candidates(block: _Block, current: np.ndarray) -> np.ndarray | None:
    """(C, size) values a block is scanned over (its current value first), or None for no scan."""
    if block.field == "n":
        grid = [n for n in SCAN_EXPONENTS if block.lo < n < block.hi]
        return np.array([[current[0]]] + [[n] for n in grid])
    if block.field == "attenuation":
        total = block.fixed_sum or float(np.sum(current))
        grid = _simplex_grid(total)
        grid = grid[:, :2] if block.fixed_sum else grid
        return np.concatenate([current[None, :], grid])
    return None


def _scan_start(spec: _Spec, xi, args, dtype):
    """Better start for the nonlinear values (exponents, attenuation shapes) by a scan.

    Each such block in turn is set to every value of its grid (exponents:
    ``SCAN_EXPONENTS``; attenuation: ``_simplex_grid`` shapes at the start's
    ``c + l + q``); at each, the material coefficients (in which the image is
    linear) are solved by least squares; the best pair is kept. Returns the
    improved xi and the seconds spent compiling.
    """
    offsets = np.cumsum((0,) + spec.sizes)
    lin, lo, hi = [], [], []
    for i, b in enumerate(spec.blocks):
        if b.field in _LINEAR_FIELDS:
            span = b.hi - b.lo if not math.isinf(b.hi) else 1.0
            for j in range(offsets[i], offsets[i + 1]):
                lin.append(j)
                lo.append(b.lo + _EDGE * span)
                hi.append(b.hi - _EDGE * span if not math.isinf(b.hi) else np.inf)
    lin = jnp.asarray(np.array(lin, dtype=np.int32))
    lo, hi = jnp.asarray(np.array(lo), dtype), jnp.asarray(np.array(hi), dtype)
    xi = jnp.asarray(xi, dtype)
    compile_s = 0.0
    for i, b in enumerate(spec.blocks):
        current = np.asarray(xi[offsets[i] : offsets[i + 1]], np.float64)
        cands = _scan_candidates(b, current)
        if cands is None:
            continue
        index = jnp.arange(offsets[i], offsets[i + 1], dtype=jnp.int32)
        example = (xi, jnp.asarray(cands, dtype), index, lin, lo, hi, args)
        scan_fn, c = _compiled("scan", functools.partial(_scan_impl, spec=spec), spec, *example)
        compile_s += c
        xi, _ = scan_fn(*example)
    return np.asarray(xi, np.float64), compile_s


#: A direction whose column-scaled singular value is below this fraction of the largest is
#: undetermined by the images (float64; float32 Jacobians carry ~1e-7 rounding, so 1e-3 there).
RCOND_F64 = 1e-6
RCOND_F32 = 1e-3

_HINTS = {
    "ka": "no ambient light reaches the fitted pixels, or it is zero",
    "ks": "no highlight falls on the fitted pixels",
    "n": "no highlight falls on the fitted pixels, or ks is 0",
    "kd": "no light reaches the fitted pixels",
    "intensity": "the light reaches none of the fitted pixels",
    "attenuation": "the light reaches none of the fitted pixels",
}


def _uncertainty(spec: _Spec, xi, r, J, labels, f64: bool) -> dict:
    """Standard errors, correlations and identifiability from the Jacobian ``J`` (m, p) at the optimum."""
    m, p = J.shape
    owner = [b for b in spec.blocks for _ in range(b.size)]
    colnorm = np.linalg.norm(J, axis=0)
    big = colnorm.max() if colnorm.size and np.isfinite(colnorm.max()) else 0.0
    rcond = RCOND_F64 if f64 else RCOND_F32
    dead = ~(colnorm > (1e-12 * big if big > 0 else 0.0))
    diagnostics, undetermined = [], np.zeros(p, dtype=bool)
    for blk in dict.fromkeys(owner[j] for j in np.flatnonzero(dead)):
        cols = [j for j in np.flatnonzero(dead) if owner[j] is blk]
        which = "" if len(cols) == blk.size else " (" + ", ".join(labels[j] for j in cols) + ")"
        diagnostics.append(
            f"{blk.name}{which} does not change the fitted pixels ({_HINTS.get(blk.field, 'no effect')}): "
            "the images do not determine it"
        )
        undetermined[cols] = True
    live = np.flatnonzero(~dead)
    cov = np.zeros((p, p))
    condition = math.inf if dead.any() else 1.0
    s2 = float(np.sum(r**2)) / (m - live.size) if m > live.size else math.inf
    if live.size:
        Jn = J[:, live] / colnorm[live]
        _, s, Vt = np.linalg.svd(Jn, full_matrices=False)
        keep = s > rcond * s[0]
        condition = float(s[0] / s[-1]) if s[-1] > 0 and not dead.any() else math.inf
        groups: dict = {}
        for v in Vt[~keep]:
            v = v / np.max(np.abs(v))
            involved = np.flatnonzero(np.abs(v) > 0.05)
            undetermined[live[involved]] = True
            w = v[involved] / colnorm[live[involved]]
            x = xi[live[involved]]
            rel = np.where(x != 0, w / np.where(x != 0, x, 1.0), w)
            names = tuple(dict.fromkeys(owner[live[j]].name for j in involved))
            mags = np.abs(rel) / np.max(np.abs(rel))
            if len(names) == 2 and np.all(mags > 0.95):
                first = [owner[live[j]].name == names[0] for j in involved]
                opposite = all(np.sign(rel[a]) != np.sign(rel[b]) for a in range(len(involved)) for b in range(len(involved)) if first[a] != first[b])
                kind = "only their product is determined" if opposite else "only their ratio is determined"
            elif len(names) == 1:
                kind = "only a combination of its channels is determined"
            else:
                kind = "only a combination of them is determined"
            groups.setdefault((names, kind), []).extend(labels[live[j]] for j in involved)
        for (names, kind), labs in groups.items():
            diagnostics.append(f"{' and '.join(names)}: {kind} (coordinates {', '.join(dict.fromkeys(labs))})")
        Vk, sk = Vt[keep].T, s[keep]
        cov_n = (Vk / sk**2) @ Vk.T
        cov[np.ix_(live, live)] = cov_n / np.outer(colnorm[live], colnorm[live]) * (s2 if np.isfinite(s2) else 0.0)
    if not np.isfinite(s2):
        diagnostics.append(f"{m} residuals for {live.size} coordinates: too few pixels to estimate the uncertainty")
        undetermined[:] = True
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    sd[undetermined] = math.inf
    corr = np.eye(p)
    ok = np.flatnonzero(~undetermined & (sd > 0))
    if ok.size:
        corr[np.ix_(ok, ok)] = cov[np.ix_(ok, ok)] / np.outer(sd[ok], sd[ok])
    stderr = {}
    offsets = np.cumsum((0,) + spec.sizes)
    for i, b in enumerate(spec.blocks):
        sl = slice(offsets[i], offsets[i + 1])
        L, _ = b.report_map()
        if np.any(undetermined[sl]):
            e = np.where(np.any(L[:, undetermined[sl]] != 0, axis=1), math.inf, 0.0)
            fin = ~np.isinf(e)
            if fin.any():
                Lc = L[fin][:, ~undetermined[sl]]
                sub = cov[sl, sl][np.ix_(~undetermined[sl], ~undetermined[sl])]
                e[fin] = np.sqrt(np.clip(np.diag(Lc @ sub @ Lc.T), 0.0, None))
        else:
            e = np.sqrt(np.clip(np.diag(L @ cov[sl, sl] @ L.T), 0.0, None))
        stderr[b.name] = float(e[0]) if e.size == 1 else e
    return {
        "stderr": stderr,
        "correlation": corr,
        "diagnostics": diagnostics,
        "condition": condition,
        "sigma": math.sqrt(s2) if np.isfinite(s2) else math.inf,
    }
