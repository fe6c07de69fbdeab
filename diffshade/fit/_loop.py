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
target took 10 such steps after the optimum, and a float64 demo fit whose last
accepted step gained 4e-10 of the loss took 19). So ``STALL`` rejected steps in
a row after an accepted step that gained less than ``STALL_GAIN`` of the loss
(or the solver's ``rtol``, if larger) end the fit as converged: the iterate
cannot usefully change. A gain of 1e-8 of the loss ``L = s^2 (m - p)`` is a
parameter change of about ``1e-4 sqrt(m)`` standard errors, 1% of one at
m = 1e4 residuals.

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

from .._xla import device_array
from ._compile import compiled
from ._problem import Data, Spec, jacobian_xi, objective, residuals_at

__all__ = ["SOLVERS", "MAX_RESTARTS", "Solver", "solver_from", "Pieces", "Solve", "solve"]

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
    """``(fn, solver.init(...))``: the objective and the solver's first state at ``y``.

    optimistix's Gauss-Newton family traces its function in ``init`` only for
    the structure of what it holds (the residuals and the Jacobian operator), and
    fills that with zeros. So that family is given ``_shaped_objective``, which
    has the objective's structure without the shading stage: the first state
    traces no shading, and the step traces it once, not twice
    (``benchmarks/cold_start.py``). Other solvers get the objective itself.
    """
    fn = functools.partial(objective, spec=spec)
    # the objective's output structure, known without tracing the shading stage for it
    m = sum(int(t.size) for t in data.targets)
    f_struct = jax.ShapeDtypeStruct(() if spec.minimiser else (m,), y.dtype)
    shaped = functools.partial(_shaped_objective, m=m) if isinstance(solver, optx.AbstractGaussNewton) else fn
    return fn, solver.init(shaped, y, data, {}, f_struct, None, frozenset())


@functools.partial(jax.custom_jvp, nondiff_argnums=(1,))
def _shaped_residuals(y, m: int):
    """Zeros shaped as the residuals, whose JVP has ``_problem.residuals_y``'s form ``J t`` (a zero ``J``)."""
    return jnp.zeros((m,), y.dtype)


@_shaped_residuals.defjvp
def _shaped_residuals_jvp(m, primals, tangents):
    (y,), (ty,) = primals, tangents
    return jnp.zeros((m,), y.dtype), jnp.zeros((m, y.shape[0]), y.dtype) @ ty


def _shaped_objective(y, data, m: int):
    """The least-squares ``objective``'s structure, for ``solver.init`` alone (``_state``): its linearisation is the same program."""
    return _shaped_residuals(y, m), None


def _leaves(y, state) -> tuple:
    return tuple(jax.tree_util.tree_leaves(eqx.filter((y, state), eqx.is_array)))


#: The members of ``optx.RESULTS`` (optimistix's and lineax's) this module names in messages.
_RESULT_NAMES = tuple(
    n for n in ("successful", "max_steps_reached", "singular", "breakdown", "stagnation", "conlim", "nonfinite_input",
                "nonlinear_max_steps_reached", "nonlinear_divergence", "nonfinite") if hasattr(optx.RESULTS, n)
)


def _result_code(result):
    """A result as a plain integer array, its enumeration's one leaf (0: successful).

    The compiled pieces return plain arrays and tuples (what ``jax.export``
    serialises, ``_compile``); ``_result_message`` reads the code back.
    """
    return jax.tree_util.tree_leaves(result)[0].astype(jnp.int32)


def _result_message(code: int) -> str:
    """What a result code of the compiled pieces means: the member's name and optimistix's message."""
    for name in _RESULT_NAMES:
        member = getattr(optx.RESULTS, name)
        if int(jax.tree_util.tree_leaves(member)[0]) == int(code):
            message = optx.RESULTS[member]
            return f"{name}: {message}" if message else name
    return "an optimistix result this version of diffshade does not know"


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


def _residual_jacobian(state):
    """``(residuals, Jacobian)`` at the accepted iterate, where the state keeps them (the Gauss-Newton family); else ``(None, None)``."""
    f_info = getattr(state, "f_info", None)
    if isinstance(f_info, optx.FunctionInfo.ResidualJac):
        return f_info.residual, f_info.jac.as_matrix()
    return None, None


def _step(leaves, data: Data, *, spec: Spec, solver):
    """One solver step on the state's array leaves: ``(leaves, done, result code, loss, residuals, Jacobian)``.

    The state also holds static parts (the Jacobian operator's jaxpr), which cannot
    cross a jit boundary: they are rebuilt here by ``solver.init`` on the traced y
    and combined with the leaves, as optimistix's own loop does inside one trace.
    The residuals and their Jacobian in y at the accepted iterate are the
    state's own (``_residual_jacobian``; None for a minimiser): the fit reads its
    start's scale, its scan and its uncertainty from them (``Pieces.evaluate``),
    so that no other program traces the shading stage.
    """
    y = leaves[0]
    fn, state0 = _state(y, data, spec, solver)
    dynamic0, static = eqx.partition((y, state0), eqx.is_array)
    y, state = eqx.combine(jax.tree_util.tree_unflatten(jax.tree_util.tree_structure(dynamic0), leaves), static)
    y, state, _ = solver.step(fn, y, data, {}, state, frozenset())
    done, result = solver.terminate(fn, y, data, {}, state, frozenset())
    return (_leaves(y, state), done, _result_code(result), _loss(state, y, data, spec), *_residual_jacobian(state))


class _Run(NamedTuple):
    """One run of the solver from one start."""

    y: np.ndarray
    steps: int
    done: bool
    result: int  # the solver's result code (``_result_message``); 0: successful
    losses: np.ndarray  # (steps + 1,) sums of squared residuals
    iterates: np.ndarray  # (steps + 1, p) solver coordinates y
    residual: object  # at y, from the solver's state (a device array), or None
    jacobian: object  # dr/dy at y, likewise


def _first(y0, data: Data, *, spec: Spec, solver) -> tuple:
    """``(leaves, done, result code)`` of the solver's first state at ``y0``.

    ``solver.init`` only traces shapes and fills zeros; for the Gauss-Newton
    family that trace skips the shading stage (``_state``), and for the others
    it is compiled once per problem structure, so a refit skips it.
    """
    fn, state = _state(y0, data, spec, solver)
    done, result = solver.terminate(fn, y0, data, {}, state, frozenset())
    return _leaves(y0, state), done, _result_code(result)


#: Steps in a row that leave the iterate unchanged (rejected trial steps) before a fit whose last
#: accepted step changed the loss by less than ``STALL_GAIN`` (relative) is called converged (module docstring).
STALL = 3
STALL_GAIN = 1e-8


def _stalled(ys: list, losses: list, rtol) -> bool:
    """The last ``STALL`` steps were rejected, and the accepted one before them gained less than ``max(rtol, STALL_GAIN)``."""
    if rtol is None or len(ys) < STALL + 2:
        return False
    if not all(np.array_equal(ys[-1], y) for y in ys[-STALL - 1 : -1]):
        return False
    k = len(ys) - STALL - 1  # the last accepted iterate, and the one before it
    while k > 0 and np.array_equal(ys[k], ys[k - 1]):
        k -= 1
    return k > 0 and losses[k - 1] - losses[k] <= max(rtol, STALL_GAIN) * abs(losses[k])


def _iterate(first: tuple, step_fn, start_loss: float, data: Data, max_steps: int, on_step, rtol=None) -> _Run:
    leaves, done, result = first
    ys, losses, k, r, J = [np.asarray(leaves[0])], [start_loss], 0, None, None
    while not bool(done) and k < max_steps:
        leaves, done, result, loss, r, J = step_fn(leaves, data)
        k += 1
        ys.append(np.asarray(leaves[0]))
        losses.append(float(loss))
        if on_step is not None:
            on_step(k, losses[-1], ys[-1])
        if _stalled(ys, losses, rtol):
            done = True
    return _Run(np.asarray(leaves[0]), k, bool(done), int(result), np.array(losses), np.stack(ys), r, J)


class Pieces:
    """The compiled programs of one fit: the solver's first state and its step, and what they evaluate.

    ``evaluate(xi)`` gives the residuals and their Jacobian in the physical
    coordinates ``xi`` from the step itself: the first state at ``u(xi)`` (with
    the solver's scale at 1), whose first step is always accepted and leaves the
    residuals and the Jacobian at that point in the state (``_step``). So the
    scan, the start's scale and the uncertainty need no program of their own;
    a minimiser (BFGS), whose state holds no Jacobian, compiles the forward
    Jacobian (``_problem.jacobian_xi``) on first use instead. ``residuals_on``
    compiles the shading stage alone at a batch of points, for a large fit's scan.
    """

    def __init__(self, spec: Spec, solver: Solver, data: Data, y_example, dtype):
        self.spec, self.solver, self.dtype = spec, solver, dtype
        key = (spec, solver.solver)
        self.first, c1 = compiled("first", functools.partial(_first, spec=spec, solver=solver.solver), key, y_example, data)
        leaves = self.first(y_example, data)[0]
        self.step, c2 = compiled("step", functools.partial(_step, spec=spec, solver=solver.solver), key, leaves, data)
        self.compile_seconds = c1 + c2
        self._unit = data._replace(scale=device_array(np.ones(data.scale.shape), data.scale.dtype))

    def evaluate(self, xi) -> tuple:
        """``(r, J)`` as float64 numpy arrays: the residuals at ``xi`` and ``dr/dxi``."""
        xi = np.asarray(xi, np.float64)
        u = self.spec.u_from_xi(xi)
        if not self.solver.minimiser and np.all(np.isfinite(u)):
            y = device_array(u, self._unit.scale.dtype)
            leaves, _, _, _, r, J = self.step(self.first(y, self._unit)[0], self._unit)
            # a solver whose first step moved (not optimistix's Gauss-Newton family) holds them elsewhere
            if J is not None and np.array_equal(np.asarray(leaves[0]), np.asarray(y)):
                J_xi = self.spec.jacobian_in_xi(u, np.asarray(J, np.float64))
                if J_xi is not None:
                    return np.asarray(r, np.float64), J_xi
        return self.jacobian_on(self._unit)(xi)

    def jacobian_on(self, data: Data):
        """``xi -> (r, dr/dxi)`` by the forward Jacobian on ``data``, compiled now (once per shape)."""
        example = (device_array(np.zeros(sum(self.spec.sizes)), self.dtype), data)
        fn, c = compiled("jac", functools.partial(jacobian_xi, spec=self.spec), self.spec, *example)
        self.compile_seconds += c

        def evaluate(xi):
            r, J = fn(device_array(xi, self.dtype), data)
            return np.asarray(r, np.float64), np.asarray(J, np.float64)

        return evaluate

    def residuals_on(self, data: Data, count: int):
        """``points (count, p) -> (count, m)`` residuals on ``data`` (``_problem.residuals_at``), compiled now."""
        example = (device_array(np.zeros((count, sum(self.spec.sizes))), self.dtype), data)
        fn, c = compiled("residuals", functools.partial(residuals_at, spec=self.spec), self.spec, *example)
        self.compile_seconds += c
        return lambda points: np.asarray(fn(device_array(points, self.dtype), data), np.float64)


class Solve(NamedTuple):
    """What the iterations found: the optimum and the path there."""

    y: np.ndarray  # the solver's coordinates at the optimum
    steps: int
    converged: bool
    why: str  # why it stopped, when not converged
    losses: np.ndarray  # (steps + 1,) sums of squared residuals
    iterates: np.ndarray  # (steps + 1, p)
    seconds: float
    residual: np.ndarray | None  # at y, from the solver's state, where it keeps it
    jacobian: np.ndarray | None  # dr/dy at y, likewise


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
    return run._replace(y=iterates[last], steps=last, losses=run.losses[: last + 1], iterates=iterates, residual=None, jacobian=None), False


def solve(spec: Spec, pieces: Pieces, data: Data, y0, start_loss: float, u0: np.ndarray, max_steps: int, on_step) -> Solve:
    """Iterate from ``y0`` (``u0``: its unconstrained coordinates), restarting saturated coordinates."""
    solver = pieces.solver
    scale = np.asarray(data.scale, np.float64)
    offset = [0]  # steps already reported, so a restart's progress lines continue the count
    report = None if on_step is None else (lambda k, loss, y: on_step(k + offset[0], loss, y))
    t0 = time.perf_counter()
    rtol = getattr(solver.solver, "rtol", None)  # optimistix's solvers have one; a user's may not
    run = _iterate(pieces.first(y0, data), pieces.step, start_loss, data, max_steps, report, rtol)
    for _ in range(MAX_RESTARTS):
        u_now = np.asarray(run.y, np.float64) / scale
        stuck = _saturated(spec, u_now)
        if not stuck.any():
            break
        offset[0] = run.steps
        y_try = device_array(np.where(stuck, u0, u_now) * scale, y0.dtype)
        # the restart's own start loss is never reported: its history continues the first run's
        again = _iterate(pieces.first(y_try, data), pieces.step, np.nan, data, max_steps, report, rtol)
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
    held = run.steps > 0 and run.jacobian is not None  # after a step, the state's (r, J) are at run.y
    r, J = (np.asarray(run.residual, np.float64), np.asarray(run.jacobian, np.float64)) if held else (None, None)
    return Solve(np.asarray(run.y, np.float64), run.steps, bool(converged), why, run.losses, run.iterates, seconds, r, J)
