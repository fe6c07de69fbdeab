"""The fit's iterations: an optimistix solver stepped from Python, restarts, and the history.

Python drives the compiled step one call at a time, so a progress line per step
needs no host callback inside compiled code. The solver's first state and its
step are compiled once per problem structure (``_compile``); the first state
holds no evaluation of the shading stage (the step makes the first one).

After the solve, a coordinate driven into the flat tail of its map (a sigmoid
or softmax saturated by a long first step) has no gradient left to come back:
those are restarted from where they started, the others from the optimum, and
the restart is kept if it fits better (``MAX_RESTARTS``). A step that produces
non-finite values ends the fit at the last finite iterate, not converged.

At the optimum, rounding can make every trial step look no better than the
iterate: a trust-region solver then rejects step after step, shrinking its
region, and tests its tolerance only on an accepted step (a float32-rounded
target took 10 such steps after the optimum). So ``STALL`` rejected steps in a
row after an accepted step that gained less than the solver's ``rtol`` end the
fit as converged: the iterate cannot change at working precision.

Neighbours: _problem.py (the objective), _maps.py (``saturated``), _fit.py.
"""

from __future__ import annotations

import functools
import time
import warnings
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import lineax as lx
import numpy as np
import optimistix as optx

from ._compile import compiled
from ._problem import Data, Spec, objective

__all__ = ["SOLVERS", "MAX_RESTARTS", "Solver", "solver_from", "Solve", "solve"]

#: Solver shorthands accepted by ``fit(solver=...)``.
SOLVERS = ("lm", "gauss_newton", "dogleg", "bfgs")

#: Restarts of saturated coordinates after the solve (module docstring).
MAX_RESTARTS = 2


class Solver(NamedTuple):
    """An optimistix solver and the name the fit reports for it."""

    solver: optx.AbstractLeastSquaresSolver | optx.AbstractMinimiser
    name: str

    @property
    def minimiser(self) -> bool:
        """A scalar minimiser (BFGS) sees half the squared residual norm, not the residuals."""
        return isinstance(self.solver, optx.AbstractMinimiser)


def solver_from(solver, rtol: float, atol: float) -> Solver:
    """The solver for ``fit(solver=...)``: a shorthand of ``SOLVERS`` or an optimistix solver object."""
    if not isinstance(solver, str):
        if isinstance(solver, (optx.AbstractLeastSquaresSolver, optx.AbstractMinimiser)):
            return Solver(solver, type(solver).__name__)
        raise TypeError(f"solver must be one of {SOLVERS} or an optimistix solver, got {type(solver).__name__}")
    name = solver.lower()
    # Normal equations (J^T J + lambda I) d = -J^T r by Cholesky instead of QR of the tall J: XLA's
    # CPU QR of an (m x p) matrix with m ~ 1e5 costs ~30x the Jacobian itself, the p x p Cholesky
    # nothing. Squaring the condition number is harmless here: the coordinates are column-scaled
    # (condition ~ 1-100) and an ill-posed problem is diagnosed from the SVD at the optimum.
    normal = lx.Normal(lx.Cholesky())
    if name in ("lm", "levenberg_marquardt"):
        return Solver(optx.LevenbergMarquardt(rtol=rtol, atol=atol, linear_solver=normal), "lm")
    if name in ("gn", "gauss_newton"):
        return Solver(optx.GaussNewton(rtol=rtol, atol=atol, linear_solver=normal), "gauss_newton")
    if name == "dogleg":
        return Solver(optx.Dogleg(rtol=rtol, atol=atol, linear_solver=normal), "dogleg")
    if name == "bfgs":
        return Solver(optx.BFGS(rtol=rtol, atol=atol), "bfgs")
    raise ValueError(f"unknown solver {solver!r}; choose one of {SOLVERS} or pass an optimistix solver")


def _state(y, data: Data, spec: Spec, solver):
    fn = functools.partial(objective, spec=spec)
    f_struct, aux_struct = jax.eval_shape(lambda: fn(y, data))
    return fn, solver.init(fn, y, data, {}, f_struct, aux_struct, frozenset())


def _leaves(y, state) -> tuple:
    return tuple(jax.tree_util.tree_leaves(eqx.filter((y, state), eqx.is_array)))


#: The members of ``optx.RESULTS`` (optimistix's and lineax's), in the order of their codes: the
#: compiled pieces return a result as its index here (0: successful), a plain integer array, so
#: that their outputs are plain arrays and tuples (what ``jax.export`` serialises, ``_compile``).
_RESULT_NAMES = tuple(
    n for n in ("successful", "max_steps_reached", "singular", "breakdown", "stagnation", "conlim", "nonfinite_input",
                "nonlinear_max_steps_reached", "nonlinear_divergence", "nonfinite") if hasattr(optx.RESULTS, n)
)


def _result_code(result):
    """The index of ``result`` in ``_RESULT_NAMES`` (``len(_RESULT_NAMES)`` for a member not listed there)."""
    hits = jnp.stack([result == getattr(optx.RESULTS, n) for n in _RESULT_NAMES] + [jnp.array(True)])
    return jnp.argmax(hits).astype(jnp.int32)


def _result_message(code: int) -> str:
    """What a result code of the compiled pieces means: the member's name and optimistix's message."""
    code = int(code)
    if code >= len(_RESULT_NAMES):
        return "an optimistix result this version of diffshade does not know"
    name = _RESULT_NAMES[code]
    message = optx.RESULTS[getattr(optx.RESULTS, name)]
    return f"{name}: {message}" if message else name


def _loss(state, y, data: Data, spec: Spec):
    """The loss (sum of squared residuals) at the accepted iterate ``y``.

    Read from the state's ``optx.FunctionInfo`` where the solver keeps one (the
    Gauss-Newton family keeps the residuals, the minimisers ``f``), so the step
    evaluates nothing twice; otherwise evaluated here.
    """
    f_info = getattr(state, "f_info", None)
    if isinstance(f_info, (optx.FunctionInfo.Residual, optx.FunctionInfo.ResidualJac)):
        return jnp.sum(f_info.residual * f_info.residual)
    if spec.minimiser and isinstance(f_info, (optx.FunctionInfo.Eval, optx.FunctionInfo.EvalGrad,
                                               optx.FunctionInfo.EvalGradHessian, optx.FunctionInfo.EvalGradHessianInv)):
        return 2.0 * f_info.f
    out, _ = objective(y, data, spec)
    return 2.0 * out if spec.minimiser else jnp.sum(out * out)


def _step(leaves, data: Data, *, spec: Spec, solver):
    """One solver step on the state's array leaves: ``(leaves, done, result code, loss)``.

    The state also holds static parts (the Jacobian operator's jaxpr), which cannot
    cross a jit boundary: they are rebuilt here by ``solver.init`` on the traced y
    and combined with the leaves, as optimistix's own loop does inside one trace.
    """
    y = leaves[0]
    fn, state0 = _state(y, data, spec, solver)
    dynamic0, static = eqx.partition((y, state0), eqx.is_array)
    y, state = eqx.combine(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(dynamic0), leaves), static)
    y, state, _ = solver.step(fn, y, data, {}, state, frozenset())
    done, result = solver.terminate(fn, y, data, {}, state, frozenset())
    return _leaves(y, state), done, _result_code(result), _loss(state, y, data, spec)


class _Run(NamedTuple):
    """One run of the solver from one start."""

    y: np.ndarray
    steps: int
    done: bool
    result: int  # the solver's result code (``_result_message``); 0: successful
    losses: np.ndarray  # (steps + 1,) sums of squared residuals
    iterates: np.ndarray  # (steps + 1, p) solver coordinates y


def _first(y0, data: Data, *, spec: Spec, solver) -> tuple:
    """``(leaves, done, result code)`` of the solver's first state at ``y0``.

    ``solver.init`` only traces shapes and fills zeros, but that trace goes
    through the shading stage; compiled once per problem structure, a refit
    skips it.
    """
    fn, state = _state(y0, data, spec, solver)
    done, result = solver.terminate(fn, y0, data, {}, state, frozenset())
    return _leaves(y0, state), done, _result_code(result)


#: Steps in a row that leave the iterate unchanged (rejected trial steps) before a fit whose last
#: accepted step changed the loss by less than the solver's rtol is called converged (module docstring).
STALL = 3


def _stalled(ys: list, losses: list, rtol) -> bool:
    """The last ``STALL`` steps were rejected, and the accepted one before them gained less than ``rtol``."""
    if rtol is None or len(ys) < STALL + 2:
        return False
    if not all(np.array_equal(ys[-1], y) for y in ys[-STALL - 1 : -1]):
        return False
    k = len(ys) - STALL - 1  # the last accepted iterate, and the one before it
    while k > 0 and np.array_equal(ys[k], ys[k - 1]):
        k -= 1
    return k > 0 and losses[k - 1] - losses[k] <= rtol * abs(losses[k])


def _iterate(first: tuple, step_fn, start_loss: float, data: Data, max_steps: int, on_step, rtol=None) -> _Run:
    leaves, done, result = first
    ys, losses, k = [np.asarray(leaves[0])], [start_loss], 0
    while not bool(done) and k < max_steps:
        leaves, done, result, loss = step_fn(leaves, data)
        k += 1
        ys.append(np.asarray(leaves[0]))
        losses.append(float(loss))
        if on_step is not None:
            on_step(k, losses[-1], ys[-1])
        if _stalled(ys, losses, rtol):
            done = True
    return _Run(np.asarray(leaves[0]), k, bool(done), int(result), np.array(losses), np.stack(ys))


class Solve(NamedTuple):
    """What the iterations found: the optimum and the path there."""

    y: np.ndarray  # the solver's coordinates at the optimum
    steps: int
    converged: bool
    why: str  # why it stopped, when not converged
    losses: np.ndarray  # (steps + 1,) sums of squared residuals
    iterates: np.ndarray  # (steps + 1, p)
    compile_seconds: float
    seconds: float


def _saturated(spec: Spec, u: np.ndarray) -> np.ndarray:
    return np.concatenate([v.map.saturated(uu) for v, uu in zip(spec.values, spec.split(u))])


def _finite_prefix(run: _Run, solver_name: str) -> tuple:
    """``(run, converged)`` cut back to the last finite iterate, with a warning, if a step went non-finite."""
    finite = np.all(np.isfinite(run.iterates), axis=1) & np.isfinite(run.losses)
    if finite.all():
        return run, bool(run.done and run.result == 0)
    last = int(np.flatnonzero(finite)[-1]) if finite.any() else 0
    if not np.isfinite(run.losses[last]):  # not even the start is finite: nothing to return
        raise FloatingPointError("fit: the loss is not finite at the start; check the scene and the target")
    warnings.warn(
        f"fit: the {solver_name} solver produced non-finite values at step {last + 1}; returning step {last}, not converged",
        stacklevel=4,
    )
    iterates = run.iterates[: last + 1]
    return run._replace(y=iterates[last], steps=last, losses=run.losses[: last + 1], iterates=iterates), False


def solve(spec: Spec, solver: Solver, data: Data, y0, start_loss: float, u0: np.ndarray, max_steps: int, on_step) -> Solve:
    """Iterate from ``y0`` (``u0``: its unconstrained coordinates), restarting saturated coordinates."""
    key = (spec, solver.solver)
    first_fn, c1 = compiled("first", functools.partial(_first, spec=spec, solver=solver.solver), key, y0, data)
    first = first_fn(y0, data)
    step_fn, c2 = compiled("step", functools.partial(_step, spec=spec, solver=solver.solver), key, first[0], data)
    compile_s = c1 + c2
    scale = np.asarray(data.scale, np.float64)
    offset = [0]  # steps already reported, so a restart's progress lines continue the count
    report = None if on_step is None else (lambda k, loss, y: on_step(k + offset[0], loss, y))
    t0 = time.perf_counter()
    rtol = getattr(solver.solver, "rtol", None)  # optimistix's solvers have one; a user's may not
    run = _iterate(first, step_fn, start_loss, data, max_steps, report, rtol)
    for _ in range(MAX_RESTARTS):
        u_now = np.asarray(run.y, np.float64) / scale
        stuck = _saturated(spec, u_now)
        if not stuck.any():
            break
        offset[0] = run.steps
        y_try = jnp.asarray(np.where(stuck, u0, u_now) * scale, y0.dtype)
        # the restart's own start loss is never reported: its history continues the first run's
        again = _iterate(first_fn(y_try, data), step_fn, np.nan, data, max_steps, report, rtol)
        if not (again.steps and again.losses[-1] < run.losses[-1] * (1.0 - 1e-9)):
            break
        run = again._replace(
            steps=run.steps + again.steps,
            losses=np.concatenate([run.losses, again.losses[1:]]),
            iterates=np.concatenate([run.iterates, again.iterates[1:]]),
        )
    seconds = time.perf_counter() - t0
    run, converged = _finite_prefix(run, solver.name)
    why = "the step limit" if run.steps >= max_steps else f"solver result {_result_message(run.result)!r}"
    return Solve(np.asarray(run.y, np.float64), run.steps, bool(converged), why, run.losses, run.iterates, compile_s, seconds)
