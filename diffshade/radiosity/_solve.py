"""Radiosity solvers: ``(I - diag(rho) F) B = W`` five ways, as objects, differentiable implicitly.

The radiosity equation ``B_i = W_i + rho_i sum_j F_ij B_j`` (per colour channel) is
a linear system ``(I - K) B = W`` with ``K = diag(rho) F``. ``solve`` solves it
with a solver object, in the style of lineax: a small frozen Module whose
fields are its options (tolerance, iteration budgets), which owns both the
solve and the solve of the transposed system that the backward pass needs:

- ``Direct()``: LU, one factorisation per channel, O(N^3); the transpose reuses
  the factors;
- ``Jacobi()``: ``B <- W + K B`` from ``B = 0``, one matrix product a sweep;
- ``GaussSeidel(block_size=64)``: exact Gauss-Seidel (row ``i`` uses the already
  updated ``B_j``, ``j < i``, in natural row order), computed in blocks of
  ``block_size`` rows: one ``(block, N) @ (N, C)`` product gathers every row of a
  block at once, and the inverse of the block's lower triangle (formed once per
  solve) does the in-block sequential part exactly (see ``_gauss_seidel``);
- ``Progressive()``: progressive refinement (Cohen, Chen, Wallace and Greenberg
  1988), shooting from the patch with the most unshot power;
- ``CG()``: Jacobi-preconditioned conjugate gradients on the symmetrised system
  ``(diag(A / rho) - diag(A) F) B = diag(A / rho) W`` (symmetric by reciprocity),
  in a form that never divides by rho (``rho = 0`` patches drop out; see ``_cg``).

The names ``"direct"``, ``"jacobi"``, ``"gauss_seidel"``, ``"progressive"`` and
``"cg"`` (``METHODS``) are shorthands for these at the public edge
(``as_solver``). Tolerances and budgets enter the compiled solve as arrays, so
changing them does not recompile it.

Convergence: every method reports ``SolveInfo`` (iterations, residual, whether it
converged); an unconverged solve returns its last iterate *and* warns (or raises,
``on_unconverged``): never a silently unconverged answer. The input conditions
every method relies on are checked: ``0 <= rho <= 1``, ``F >= 0`` and
``q = max_i rho_i sum_j F_ij < 1`` (by ``SINGULAR_MARGIN_EPS`` eps). With
``q < 1``, ``||K||_inf = q``, so ``I - K`` is invertible, Jacobi and Gauss-Seidel
contract by at least ``q`` a sweep, and ``||B - B*||_inf <= ||r||_inf / (1 - q)``
for a residual ``r``. A closed enclosure (rows summing to 1) with ``rho = 1`` has
``q = 1``: singular (the furnace ``B = W / (1 - rho)`` diverges), so it is an error.

Gradients w.r.t. ``rho``, ``emission`` and ``F`` come from implicit
differentiation, never from unrolled iterations: ``jax.lax.custom_linear_solve``
with ``matvec(B) = B - rho * (F @ B)``, the solver's ``compute`` as ``solve``
and its ``transpose`` (the transposed system ``(I - F^T diag(rho)) x = g``) as
``transpose_solve``. So a backward pass costs one more solve (for ``Direct``,
two triangular solves with the same factors), whatever the forward's iteration
count, and its gradient is the derivative of the exact solution evaluated at
the returned ``B``.

Neighbours: ``_form_factors.py`` and ``_patches.py`` (make ``F`` and the patch
areas; nothing here depends on how), ``diffshade/_numerics.py`` (``safe_div``),
``diffshade/_xla.py`` (the XLA CPU workarounds used here: the LU one channel at
a time, the packed argmax, callbacks only when unconverged), ``_render.py``
(the radiosity display).
"""

from __future__ import annotations

import abc
import dataclasses
import functools
import warnings
from collections.abc import Callable
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from .._numerics import safe_div
from .._validate import positive_int
from .._xla import argmax_nonnegative, callback_unless, map_unbatched
from ._shorthand import from_shorthand

__all__ = [
    "solve",
    "as_solver",
    "AbstractSolver",
    "Direct",
    "Jacobi",
    "GaussSeidel",
    "Progressive",
    "CG",
    "SolveInfo",
    "FormFactorOperator",
    "SolveConvergenceWarning",
    "SolveConvergenceError",
    "METHODS",
    "DEFAULT_TOL",
    "DEFAULT_MAX_ITERATIONS",
    "PROGRESSIVE_SHOTS_PER_PATCH",
    "GAUSS_SEIDEL_BLOCK",
    "RECIPROCITY_RTOL",
    "SINGULAR_MARGIN_EPS",
]

#: Default relative residual per float dtype: 1e-5 in float32 (the rounding floor of
#: a float32 residual of an N ~ 1000 system is near sqrt(N) eps / (1 - q), ~1e-5 at
#: q = 0.7), 1e-6 in float64 (form factors from quadrature are good to ~1e-4, so a
#: tighter solve buys nothing in a render). Other float dtypes: 100 eps.
DEFAULT_TOL = {"float64": 1e-6, "float32": 1e-5}

#: Default iteration budgets (sweeps; CG steps). Jacobi needs about
#: ``log(tol) / log(q)`` sweeps: 1.4e4 at q = 0.999, tol = 1e-6; raise it for such rooms.
DEFAULT_MAX_ITERATIONS = {"jacobi": 10_000, "gauss_seidel": 10_000, "cg": 1_000}

#: Progressive refinement's default budget is this many shots per patch (a shot
#: is O(N), a sweep of the other methods O(N^2); in a random closed room with
#: rho ~ 0.7, 20 rounds of N shots reached tol = 1e-6 at N = 1000 ... 4000).
PROGRESSIVE_SHOTS_PER_PATCH = 200

#: Rows per block in blocked Gauss-Seidel. Each block's gather is a ``(block, N) @
#: (N, C)`` product; 32 ... 256 ran the same at N = 4000 (``benchmarks/radiosity.py``,
#: ~2.5x a Jacobi sweep: the small products run on one thread and copy the row
#: block), while the block inverses cost O(N block^2) once per solve.
GAUSS_SEIDEL_BLOCK = 64

#: ``CG`` needs ``A_i F_ij = A_j F_ji``: per patch ``i``,
#: ``sum_j |A_i F_ij - A_j F_ji| <= rtol * sum_j (A_i F_ij + A_j F_ji)`` with
#: ``rtol = max(RECIPROCITY_RTOL, 64 eps, 8 sqrt(N) eps)``: 1e-6 is what
#: ``form_factor_matrix`` guarantees (it imposes reciprocity, so only rounding
#: is left); the eps terms leave float32 room for the rounding of
#: ``F_ji = A_i F_ij / A_j`` and of the probe sums (``_input_problems``).
RECIPROCITY_RTOL = 1e-6

#: Power steps and the floor of ``FormFactorOperator.contraction``'s vector (a leaf that
#: receives nothing keeps ``x_i`` at the floor and a ratio of 0).
POWER_STEPS = 40
POWER_FLOOR = 1e-9

#: ``q = max rho_i sum_j F_ij`` must stay below ``1 - SINGULAR_MARGIN_EPS * eps``: the
#: condition number of ``I - K`` grows as ``1 / (1 - q)``, and a closed room with
#: rho = 1 has rows summing to 1 only up to rounding (q = 1 - 1e-16 in float64), which is
#: singular in floating point all the same.
SINGULAR_MARGIN_EPS = 64

# Form factors a few ulps below zero (rounding in a contour integral of a
# back-facing pair) are harmless; anything more negative is a bug upstream.
_NEGATIVE_SLACK_EPS = 100

_ON_UNCONVERGED = ("warn", "raise", "ignore")


class SolveConvergenceWarning(RuntimeWarning):
    """A radiosity solve (or its adjoint, in a backward pass) stopped before reaching ``tol``."""


class SolveConvergenceError(RuntimeError):
    """``on_unconverged="raise"``: a radiosity solve stopped before reaching ``tol``."""


class SolveInfo(eqx.Module):
    """What a radiosity solve did. Arrays, so that ``solve`` can run under ``jit``.

    Attributes:
        method: the solver's name (``AbstractSolver.name``, static).
        iterations: int array: sweeps (Jacobi, Gauss-Seidel), CG steps, shots
            (progressive), 1 for direct.
        residual: the max relative residual ``max_c ||(I - rho_c F) B_c - W_c||_inf
            / ||W_c||_inf`` of the returned ``B``, recomputed from it (0 for a
            channel whose emission and radiosity are both 0).
        converged: bool array: ``criterion <= tol`` and ``B`` finite.
        criterion: what ``converged`` compares with ``tol``: the residual above for
            every method but progressive, whose criterion is the unshot power
            fraction ``max_c sum_i A_i |dB_ic| / sum_i A_i |W_ic|`` (Cohen et al.).
            For reciprocal F with rows summing to at most 1 it bounds the
            area-weighted L1 relative residual, not the max-norm one, so a
            converged progressive solve may show ``residual > tol``.
        tol: the tolerance used.
        max_iterations: the forward budget.
    """

    method: str = eqx.field(static=True)
    iterations: jax.Array
    residual: jax.Array
    converged: jax.Array
    criterion: jax.Array
    tol: jax.Array
    max_iterations: jax.Array


# ------------------------------------------------------------------ solver objects


def _tol_option(tol):
    """A solver's ``tol``: None (the dtype's ``DEFAULT_TOL``) or a positive finite float."""
    if tol is None:
        return None
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.floating, np.integer)):
        raise ValueError(f"tol must be a positive number, got {tol!r}")
    if not (np.isfinite(tol) and tol > 0):
        raise ValueError(f"tol must be positive and finite, got {tol}")
    return float(tol)


def _budget_option(name):
    """Converter of an iteration budget: None (the solver's default) or an integer >= 1."""
    return lambda x: None if x is None else positive_int(x, name)


def _tol_field():
    return eqx.field(static=True, default=None, converter=_tol_option)


def _budget_field(name):
    return eqx.field(static=True, default=None, converter=_budget_option(name))


class FormFactorOperator(eqx.Module):
    """Form factors as a linear operator instead of an ``(N, N)`` array (hierarchical radiosity's links).

    ``solve`` takes one in place of ``F`` with the solvers that only multiply
    by ``F`` (``supports_operator``: ``Jacobi``). Subclasses give ``shape``
    ``(N, N)``, ``dtype``, ``astype(dtype)``, ``F @ x`` for ``x`` (N, C), ``.T``
    (the adjoint operator) and ``entries()`` (the stored non-negative values, for
    the input checks).

    The bound ``q < 1`` that the input checks need is ``contraction``'s: for an
    operator the row sums can exceed 1 where the spectral radius is far below it
    (a hierarchy's coarse link gives all its receiver's leaves its mean factor,
    and a leaf in a corner gets more than its own), so ``q`` is the
    Collatz-Wielandt bound ``max_i (K x)_i / x_i`` at a positive ``x`` near
    ``K``'s Perron vector, which bounds the spectral radius of any non-negative ``K``.
    """

    @property
    @abc.abstractmethod
    def shape(self): ...

    @property
    @abc.abstractmethod
    def dtype(self): ...

    @abc.abstractmethod
    def astype(self, dtype): ...

    @property
    @abc.abstractmethod
    def T(self): ...

    @abc.abstractmethod
    def __matmul__(self, x): ...

    @abc.abstractmethod
    def entries(self): ...

    def contraction(self, rho):
        """(N, C) ``(K x)_i / x_i`` with ``K = diag(rho) F`` and ``x`` after ``POWER_STEPS`` power steps from 1.

        Their maximum bounds ``K``'s spectral radius (Collatz-Wielandt), so Jacobi
        contracts when it is below 1; ``x`` is kept ``>= POWER_FLOOR`` of its maximum.
        """
        def step(x, _):
            y = rho * (self @ x)
            return jnp.maximum(safe_div(y, jnp.max(y, axis=0)), POWER_FLOOR), None

        x, _ = lax.scan(step, jnp.ones_like(rho), None, length=POWER_STEPS)
        return rho * (self @ x) / x

    @property
    def ndim(self):
        return 2


class AbstractSolver(eqx.Module):
    """A radiosity solver: ``(I - K) x = b`` and its transpose, with the solver's own options.

    Subclasses are final: ``Direct``, ``Jacobi``, ``GaussSeidel``, ``Progressive``,
    ``CG``. Their fields are static options (hashable, so a solver is a valid
    static argument and two equal solvers give equal treedefs). ``solve`` calls

    - ``init(F, rho, areas)`` once per system: what ``compute`` and ``transpose``
      share (the LU factors for ``Direct``; None otherwise);
    - ``compute(state, F, rho, areas, b, tol, max_iterations, progress)``: the
      forward solve, ``(x, (iterations, criterion, converged))``;
    - ``transpose(state, F, rho, areas, g, tol, max_iterations)``: the same for
      ``(I - K)^T x = g``, the backward pass's adjoint system.

    ``tol`` and ``max_iterations`` arrive there as arrays (resolved by
    ``budgets`` and ``solve`` from the options and the dtype), so that they
    never enter a compiled program's key.
    """

    name: eqx.AbstractClassVar[str]
    tol: eqx.AbstractVar[float | None]
    #: Whether the solver needs the patch areas (``solve(areas=...)``).
    needs_areas: ClassVar[bool] = False
    #: Whether it needs reciprocal form factors (checked with the inputs).
    needs_reciprocity: ClassVar[bool] = False
    #: Whether it takes ``F`` as a ``FormFactorOperator`` (it only multiplies by ``F`` and ``F^T``).
    supports_operator: ClassVar[bool] = False

    def init(self, F, rho, areas):
        return None

    @abc.abstractmethod
    def compute(self, state, F, rho, areas, b, tol, max_iterations, progress):
        """Solve ``(I - K) x = b``: ``(x, (iterations, criterion, converged))``."""

    @abc.abstractmethod
    def transpose(self, state, F, rho, areas, g, tol, max_iterations):
        """Solve ``(I - K)^T x = g``: ``(x, (iterations, criterion, converged))``."""

    def default_max_iterations(self, n: int) -> int:
        """The forward budget when ``max_iterations`` is None, for ``n`` patches."""
        return 1

    def budgets(self, n: int) -> tuple[int, int]:
        """``(forward, adjoint)`` iteration budgets for ``n`` patches.

        The adjoint's default is ``max(forward, the default)``, so that a cheap
        truncated forward (a preview) still gets an accurate gradient of the
        solution it approximates.
        """
        default = self.default_max_iterations(n)
        forward = getattr(self, "max_iterations", None)
        forward = default if forward is None else forward
        adjoint = getattr(self, "adjoint_max_iterations", None)
        return forward, (max(forward, default) if adjoint is None else adjoint)


class Direct(AbstractSolver):
    """LU per channel: ``M_c = I - rho_c F`` differs between channels, so ``C`` factorisations.

    The factors are made once (``init``, ``jax.scipy.linalg.lu_factor``) and
    serve the forward solve, every tangent solve of a forward-mode Jacobian and
    the transposed solve of a backward pass (``lu_solve(..., trans=1)``), as
    ``jnp.linalg.solve`` does internally. Not lineax here: lineax's tangent
    solves always throw on non-finite output, and optimistix's Gauss-Newton
    state starts from a zero-filled linearisation, whose "solve" with ``M = 0``
    is inf; a singular M gives non-finite B, which ``SolveInfo`` reports.
    One channel at a time (``_xla.map_unbatched``).

    Attributes:
        tol: the relative residual within which the solve reports converged
            (default ``DEFAULT_TOL`` for the dtype).
    """

    name: ClassVar[str] = "direct"
    tol: float | None = _tol_field()

    def init(self, F, rho, areas):
        # Constants of the implicit solve: gradients flow through matvec, never through the factors.
        F, rho = lax.stop_gradient(F), lax.stop_gradient(rho)
        eye = jnp.eye(F.shape[0], dtype=F.dtype)
        return map_unbatched(lambda rho_c: jax.scipy.linalg.lu_factor(eye - rho_c[:, None] * F), rho.T)

    def _lu_solve(self, state, b, trans):
        lu, piv = state
        x = map_unbatched(lambda lu_c, piv_c, b_c: jax.scipy.linalg.lu_solve((lu_c, piv_c), b_c, trans=trans),
                          lu, piv, b.T).T
        return x, (jnp.asarray(1, jnp.int32), jnp.zeros((), b.dtype), jnp.asarray(True))

    def compute(self, state, F, rho, areas, b, tol, max_iterations, progress):
        return self._lu_solve(state, b, 0)

    def transpose(self, state, F, rho, areas, g, tol, max_iterations):
        return self._lu_solve(state, g, 1)


class Jacobi(AbstractSolver):
    """Jacobi sweeps ``x <- x + (b - (I - K) x)`` from ``x = 0`` (``_jacobi``), O(N^2 C) a sweep.

    Attributes:
        tol: relative residual to stop at (default ``DEFAULT_TOL`` for the dtype).
        max_iterations: sweeps (default ``DEFAULT_MAX_ITERATIONS["jacobi"]``).
        adjoint_max_iterations: sweeps of a backward pass's transposed solve
            (default ``max(max_iterations, the default)``).
    """

    name: ClassVar[str] = "jacobi"
    supports_operator: ClassVar[bool] = True
    tol: float | None = _tol_field()
    max_iterations: int | None = _budget_field("max_iterations")
    adjoint_max_iterations: int | None = _budget_field("adjoint_max_iterations")

    def default_max_iterations(self, n):
        return DEFAULT_MAX_ITERATIONS["jacobi"]

    def compute(self, state, F, rho, areas, b, tol, max_iterations, progress):
        return _jacobi(F, rho, b, tol, max_iterations, False, progress)

    def transpose(self, state, F, rho, areas, g, tol, max_iterations):
        return _jacobi(F, rho, g, tol, max_iterations, True, None)


class GaussSeidel(AbstractSolver):
    """Exact Gauss-Seidel in natural row order, in blocks of rows (``_gauss_seidel``).

    Attributes:
        tol, max_iterations, adjoint_max_iterations: as ``Jacobi``'s (sweeps).
        block_size: rows per block (``GAUSS_SEIDEL_BLOCK``); the result does not
            depend on it beyond rounding.
    """

    name: ClassVar[str] = "gauss_seidel"
    tol: float | None = _tol_field()
    max_iterations: int | None = _budget_field("max_iterations")
    adjoint_max_iterations: int | None = _budget_field("adjoint_max_iterations")
    block_size: int = eqx.field(static=True, default=GAUSS_SEIDEL_BLOCK,
                                converter=lambda x: positive_int(x, "block_size"))

    def default_max_iterations(self, n):
        return DEFAULT_MAX_ITERATIONS["gauss_seidel"]

    def compute(self, state, F, rho, areas, b, tol, max_iterations, progress):
        return _gauss_seidel(F, rho, b, tol, max_iterations, False, self.block_size, progress)

    def transpose(self, state, F, rho, areas, g, tol, max_iterations):
        return _gauss_seidel(F, rho, g, tol, max_iterations, True, self.block_size, None)


class Progressive(AbstractSolver):
    """Progressive refinement, one shooting patch a step (``_progressive``); needs the areas.

    Its criterion is the unshot power fraction (``SolveInfo.criterion``).

    Attributes:
        tol: unshot power fraction to stop at (default ``DEFAULT_TOL`` for the dtype).
        max_iterations: shots (default ``PROGRESSIVE_SHOTS_PER_PATCH * N``).
        adjoint_max_iterations: shots of a backward pass's transposed solve.
    """

    name: ClassVar[str] = "progressive"
    needs_areas: ClassVar[bool] = True
    tol: float | None = _tol_field()
    max_iterations: int | None = _budget_field("max_iterations")
    adjoint_max_iterations: int | None = _budget_field("adjoint_max_iterations")

    def default_max_iterations(self, n):
        return PROGRESSIVE_SHOTS_PER_PATCH * n

    def compute(self, state, F, rho, areas, b, tol, max_iterations, progress):
        return _progressive(F, rho, areas, b, tol, max_iterations, False, progress)

    def transpose(self, state, F, rho, areas, g, tol, max_iterations):
        return _progressive(F, rho, areas, g, tol, max_iterations, True, None)


class CG(AbstractSolver):
    """Jacobi-preconditioned CG on the symmetrised system (``_cg``); needs areas and reciprocity.

    Its transpose is a forward CG solve through reciprocity (``_cg_transposed``).

    Attributes:
        tol: relative residual to stop at (default ``DEFAULT_TOL`` for the dtype).
        max_iterations: CG steps (default ``DEFAULT_MAX_ITERATIONS["cg"]``).
        adjoint_max_iterations: steps of a backward pass's transposed solve.
    """

    name: ClassVar[str] = "cg"
    needs_areas: ClassVar[bool] = True
    needs_reciprocity: ClassVar[bool] = True
    tol: float | None = _tol_field()
    max_iterations: int | None = _budget_field("max_iterations")
    adjoint_max_iterations: int | None = _budget_field("adjoint_max_iterations")

    def default_max_iterations(self, n):
        return DEFAULT_MAX_ITERATIONS["cg"]

    def compute(self, state, F, rho, areas, b, tol, max_iterations, progress):
        return _cg(F, rho, areas, b, tol, max_iterations, progress)

    def transpose(self, state, F, rho, areas, g, tol, max_iterations):
        return _cg_transposed(F, rho, areas, g, tol, max_iterations)


_SOLVERS = {cls.name: cls for cls in (Direct, Jacobi, GaussSeidel, Progressive, CG)}

#: The string shorthands of the solvers (``as_solver``).
METHODS = tuple(_SOLVERS)


def as_solver(method, **options) -> AbstractSolver:
    """A solver object from a solver or a name in ``METHODS`` with its options.

    ``as_solver("jacobi", tol=1e-8)`` is ``Jacobi(tol=1e-8)``. Options that are
    None count as not given. A solver object comes back as it is, and options
    given with it are an error (they belong on the object), as is an option
    the named solver does not have (``max_iterations`` for ``"direct"``).
    """
    return from_shorthand(method, _SOLVERS, AbstractSolver, "radiosity solver", options)


def _compiled_solver(solver):
    """``solver`` without its tolerance and budgets: all the compiled solve depends on (they enter as arrays)."""
    names = {f.name for f in dataclasses.fields(solver)} & {"tol", "max_iterations", "adjoint_max_iterations"}
    return dataclasses.replace(solver, **dict.fromkeys(names))


def solve(
    F,
    rho,
    emission,
    *,
    areas=None,
    method: str | AbstractSolver = "direct",
    tol: float | None = None,
    max_iterations: int | None = None,
    adjoint_max_iterations: int | None = None,
    block_size: int | None = None,
    on_unconverged: str = "warn",
    progress: Callable[[int, float], None] | None = None,
    check_inputs: bool = True,
):
    """Radiosities ``B`` with ``B = emission + rho * (F @ B)`` per channel, and a ``SolveInfo``.

    Differentiable (``jax.grad``, ``jax.jvp``) w.r.t. ``F``, ``rho`` and
    ``emission`` by implicit differentiation (module docstring); jit- and
    vmap-compatible. Inputs are promoted to one float dtype.

    Convergence and input reports: called eagerly with concrete arrays, bad input
    raises ``ValueError`` naming the field, patch and channel, and an unconverged
    solve warns ``SolveConvergenceWarning`` (or raises ``SolveConvergenceError``)
    on return. Under a trace (``jit``, ``grad``, ``vmap``) the same checks run
    inside the computation: bad input raises through ``equinox.error_if`` (a
    runtime error carrying the message), the warning comes from
    ``jax.debug.callback`` when the computation runs (``block_until_ready`` to
    see it at a given point). The backward pass's adjoint solve reports the same
    way, from its callback.

    Args:
        F: ``(N, N)`` form factors, ``F[i, j]`` from patch ``i`` to patch ``j``;
            ``F >= 0``; rows may sum to less than 1 (open scenes).
        rho: ``(N, C)`` reflectances in ``[0, 1]``, with ``rho_ic sum_j F_ij < 1``.
        emission: ``(N, C)`` emitted radiosity ``W`` (``pi L_e``). Any sign is solved
            (the system is linear in it); physical emission is ``>= 0``.
        areas: ``(N,)`` patch areas ``> 0``: needed by ``Progressive`` (which
            patch has the most unshot power) and ``CG`` (the symmetrisation,
            which needs reciprocity ``A_i F_ij = A_j F_ji``, checked); ignored
            by the others.
        method: a solver (``Direct()``, ``Jacobi(tol=...)``, ...) or its name in
            ``METHODS``.
        tol, max_iterations, adjoint_max_iterations, block_size: with a name,
            the solver's options (``as_solver``; see the solver classes); with a
            solver object they must be left None.
        on_unconverged: ``"warn"`` (default), ``"raise"`` or ``"ignore"``.
        progress: optional ``progress(iteration, criterion)`` called on the host
            (``jax.debug.callback``) after every sweep / CG step, or every ``N``
            shots for progressive; by the forward solve (and forward-mode
            tangent solves), not by a backward pass's adjoint solve.
        check_inputs: check the input values (finite, ranges, ``q < 1``,
            reciprocity for CG); shapes are always checked. Turn off only for
            inputs already checked.

    Returns:
        ``(B, info)``: ``B`` the ``(N, C)`` radiosities in ``emission``'s units,
        ``info`` a ``SolveInfo``.
    """
    solver = as_solver(method, tol=tol, max_iterations=max_iterations,
                       adjoint_max_iterations=adjoint_max_iterations, block_size=block_size)
    if on_unconverged not in _ON_UNCONVERGED:
        raise ValueError(f"on_unconverged must be one of {_ON_UNCONVERGED}, got {on_unconverged!r}")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress must be a callable progress(iteration, criterion) or None, "
                        f"got {type(progress).__name__}")

    F, rho, emission, areas = _as_arrays(F, rho, emission, areas, solver)
    N = emission.shape[0]
    dtype = emission.dtype
    tol = solver.tol
    if tol is None:
        tol = DEFAULT_TOL.get(jnp.dtype(dtype).name, 100 * float(jnp.finfo(dtype).eps))
    max_iterations, adjoint_max_iterations = solver.budgets(N)

    traced = any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves((F, rho, emission, areas)))
    if check_inputs:
        F = _check_values(F, rho, emission, areas, solver.needs_reciprocity, traced)

    B, info = _solve_arrays(
        F,
        rho,
        emission,
        areas,
        jnp.asarray(tol, dtype),
        jnp.asarray(max_iterations, jnp.int32),
        jnp.asarray(adjoint_max_iterations, jnp.int32),
        solver=_compiled_solver(solver),
        progress=progress,
        on_unconverged=on_unconverged,
    )
    if isinstance(info.converged, jax.core.Tracer):
        B = _report_traced(B, info, on_unconverged)
    else:
        _report_host(info.method, on_unconverged, "solve", info.iterations, info.max_iterations, info.criterion,
                     info.residual, info.converged, info.tol)
    return B, info


# ---------------------------------------------------------------- input handling


def _as_arrays(F, rho, emission, areas, solver):
    """The inputs as arrays of one float dtype, with their shapes checked."""
    operator = isinstance(F, FormFactorOperator)
    if operator and not solver.supports_operator:
        raise ValueError(f"method={solver.name!r} needs the form factors as an (N, N) array; with a "
                         f"{type(F).__name__} (hierarchical radiosity's links) use method='jacobi'")
    arrays = {"rho": rho, "emission": emission} if operator else {"F": F, "rho": rho, "emission": emission}
    for name, x in arrays.items():
        if not hasattr(x, "shape"):
            arrays[name] = x = np.asarray(x)
        if not (jnp.issubdtype(x.dtype, jnp.floating) or jnp.issubdtype(x.dtype, jnp.integer)):
            raise TypeError(f"{name} must be a real array, got dtype {x.dtype}")
    rho, emission = arrays["rho"], arrays["emission"]
    F = F if operator else arrays["F"]
    dtype = jnp.result_type(F.dtype, rho, emission)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    if F.ndim != 2 or F.shape[0] != F.shape[1]:
        raise ValueError(f"F must be a square (N, N) form-factor matrix, got shape {tuple(F.shape)}")
    N = F.shape[0]
    if N == 0:
        raise ValueError("F is empty: a radiosity system needs at least one patch")
    if emission.ndim != 2 or emission.shape[0] != N:
        raise ValueError(f"emission must have shape (N, C) = ({N}, C) for F of shape {tuple(F.shape)}, "
                         f"got {tuple(emission.shape)}")
    if emission.shape[1] == 0:
        raise ValueError("emission has no colour channels (shape (N, 0))")
    if tuple(rho.shape) != tuple(emission.shape):
        raise ValueError(f"rho must have the shape of emission {tuple(emission.shape)} (one reflectance per patch "
                         f"and channel), got {tuple(rho.shape)}")
    if areas is None:
        if solver.needs_areas:
            raise ValueError(f"method={solver.name!r} needs the patch areas: pass areas=(N,) array")
        areas = np.ones(N)
    elif not hasattr(areas, "shape"):
        areas = np.asarray(areas)
    if tuple(areas.shape) != (N,):
        raise ValueError(f"areas must have shape ({N},), one per patch, got {tuple(areas.shape)}")
    F = F.astype(dtype) if operator else jnp.asarray(F, dtype)
    return (F,) + tuple(jnp.asarray(x, dtype) for x in (rho, emission, areas))


def _reciprocity_rtol(dtype, n):
    eps = float(jnp.finfo(dtype).eps)
    return max(RECIPROCITY_RTOL, 64 * eps, 8 * np.sqrt(n) * eps)


def _check_values_eager(F, rho, emission, areas, reciprocity):
    """Raise ``ValueError`` naming the first problem in concrete inputs (numpy; see ``_input_problems``)."""
    operator = isinstance(F, FormFactorOperator)
    ratios = np.asarray(F.contraction(jnp.asarray(rho))) if operator else None
    F = np.asarray(F.entries()) if operator else np.asarray(F)
    rho, W, A = (np.asarray(x) for x in (rho, emission, areas))
    eps = float(np.finfo(F.dtype).eps)
    for name, x in (("F", F), ("rho", rho), ("emission", W), ("areas", A)):
        bad = ~np.isfinite(x)
        if bad.any():
            first = tuple(int(k) for k in np.argwhere(bad)[0])
            raise ValueError(f"{name} has {int(bad.sum())} non-finite (NaN or inf) entries, the first at index "
                             f"{first}: {x[first]}")
    if (A <= 0).any():
        i = int(np.argmax(A <= 0))
        raise ValueError(f"areas must be > 0: patch {i} has area {A[i]}")
    if (F < -_NEGATIVE_SLACK_EPS * eps).any():
        if operator:
            k = int(np.argmin(F))
            raise ValueError(f"form factors must be >= 0: link {k} has {F[k]}")
        i, j = (int(k) for k in np.unravel_index(np.argmin(F), F.shape))
        raise ValueError(f"form factors must be >= 0: F[{i}, {j}] = {F[i, j]}")
    for cond, what in ((rho < 0, "< 0"), (rho > 1, "> 1 (it would create energy)")):
        if cond.any():
            i, c = (int(k) for k in np.argwhere(cond)[0])
            raise ValueError(f"reflectances must lie in [0, 1]: rho[{i}, {c}] = {rho[i, c]} {what}")
    rows = None if operator else F.sum(axis=1)
    q = ratios if operator else rho * rows[:, None]
    if operator and (q >= 1 - SINGULAR_MARGIN_EPS * eps).any():
        i, c = (int(k) for k in np.unravel_index(np.argmax(q), q.shape))
        raise ValueError(
            f"the form-factor operator with these reflectances has a spectral-radius bound {q[i, c]:.6g} >= 1 "
            f"(Collatz-Wielandt, at patch {i}, channel {c}): (I - diag(rho) F) would create energy or is singular "
            "(a closed room with rho = 1); lower the reflectances"
        )
    if (q >= 1 - SINGULAR_MARGIN_EPS * eps).any():
        i, c = (int(k) for k in np.unravel_index(np.argmax(q), q.shape))
        row = float(rows[i])
        if row > 1.0 + SINGULAR_MARGIN_EPS * eps:  # the form factors, not the reflectance, break the bound
            raise ValueError(
                f"the form factors of patch {i} sum to {row:.6g} > 1 (a patch cannot see more than its whole "
                f"hemisphere: the form factors' discretisation error), so rho[{i}, {c}] = {rho[i, c]} gives "
                f"rho * sum_j F[{i}, j] = {q[i, c]:.6g} >= 1 and (I - diag(rho) F) would create energy; "
                "use more patches (count=) or visibility samples, or a lower reflectance"
            )
        raise ValueError(
            f"rho[{i}, {c}] * sum_j F[{i}, j] = {rho[i, c]} * {row} = {q[i, c]} >= 1 "
            f"(to {SINGULAR_MARGIN_EPS} eps): patch {i} loses no energy (a closed enclosure with rho = 1), so "
            "(I - diag(rho) F) is singular or no solver is guaranteed to converge; reflectances must keep "
            "rho_i sum_j F_ij < 1"
        )
    if reciprocity:
        G = A[:, None] * F
        asym = np.abs(G - G.T).sum(axis=1)
        scale = (np.abs(G) + np.abs(G.T)).sum(axis=1)
        rtol = _reciprocity_rtol(F.dtype, F.shape[0])
        bad = asym > rtol * scale
        if bad.any():
            i = int(np.argmax(np.where(bad, asym / np.where(scale > 0, scale, 1), 0)))
            raise ValueError(
                f"method='cg' needs reciprocal form factors (A_i F_ij = A_j F_ji): patch {i} has relative asymmetry "
                f"{asym[i] / scale[i]:.3g} > {rtol:.1g}; use method='direct', 'jacobi' or 'gauss_seidel'"
            )


_PROBLEMS = (
    "radiosity solve: F has non-finite (NaN or inf) entries",
    "radiosity solve: rho has non-finite (NaN or inf) entries",
    "radiosity solve: emission has non-finite (NaN or inf) entries",
    "radiosity solve: areas must be finite and > 0",
    "radiosity solve: form factors must be >= 0",
    "radiosity solve: reflectances rho must lie in [0, 1]",
    f"radiosity solve: some patch has rho_i * sum_j F_ij >= 1 (to {SINGULAR_MARGIN_EPS} eps; a closed enclosure "
    "with rho = 1): "
    "(I - diag(rho) F) is singular or no solver is guaranteed to converge",
    "radiosity solve: method='cg' needs reciprocal form factors (A_i F_ij = A_j F_ji)",
)


@functools.partial(jax.jit, static_argnames="reciprocity")
def _input_problems(F, rho, emission, areas, reciprocity):
    """One bool per entry of ``_PROBLEMS``: the value checks as a few fused XLA passes over F.

    Eagerly only these scalars come back to Python, and numpy looks for the
    details (``_check_values_eager``) only when one is set: the numpy checks alone
    took ~1 s at N = 4000, more than a CG solve.
    """
    eps = jnp.finfo(F.dtype).eps
    operator = isinstance(F, FormFactorOperator)
    q = F.contraction(rho) if operator else rho * jnp.sum(F, axis=1)[:, None]
    F_values = F.entries() if operator else F
    flags = [
        ~jnp.all(jnp.isfinite(F_values)),
        ~jnp.all(jnp.isfinite(rho)),
        ~jnp.all(jnp.isfinite(emission)),
        ~jnp.all(jnp.isfinite(areas) & (areas > 0)),
        jnp.any(F_values < -_NEGATIVE_SLACK_EPS * eps),
        jnp.any((rho < 0) | (rho > 1)),
        jnp.any(q >= 1 - SINGULAR_MARGIN_EPS * eps),
    ]
    if reciprocity:
        # Reciprocity by probes, not by forming G - G^T (transposing F took 0.3-0.7 s at
        # N = 4000, ten CG solves): with G = diag(A) F and fixed random signs z,
        # |((G - G^T) z)_i| <= sum_j |G_ij - G_ji|, so reciprocal input is never flagged,
        # and a row asymmetric beyond rtol is flagged unless four sign sums all cancel it.
        n = F.shape[0]
        Y = jnp.concatenate([jax.random.rademacher(jax.random.PRNGKey(0), (n, 4), F.dtype),
                             jnp.ones((n, 1), F.dtype)], axis=1)
        GY = areas[:, None] * (F @ Y)
        GtY = ((areas[:, None] * Y).T @ F).T  # G^T Y without a transposed copy of F
        scale = GY[:, 4] + GtY[:, 4]  # sum_j (G_ij + G_ji): F >= 0 is checked above
        asymmetry = jnp.max(jnp.abs(GY[:, :4] - GtY[:, :4]), axis=1)
        flags.append(jnp.any(asymmetry > _reciprocity_rtol(F.dtype, n) * scale))
    else:
        flags.append(jnp.asarray(False))
    return jnp.stack(flags)


def _check_values(F, rho, emission, areas, reciprocity, traced):
    """Check the input values; returns ``F``, tied to the checks when traced.

    Eager: ``ValueError`` with the details (``_check_values_eager``). Traced:
    ``equinox.error_if``, one static message per problem (``_PROBLEMS``).
    """
    flags = _input_problems(F, rho, emission, areas, reciprocity)
    # Concrete inputs inside an outer jit still give traced flags.
    if traced or isinstance(flags, jax.core.Tracer):
        for k, msg in enumerate(_PROBLEMS):
            F = eqx.error_if(F, flags[k], msg)
        return F
    flags = np.asarray(flags)
    if flags.any():
        _check_values_eager(F, rho, emission, areas, reciprocity)
        raise ValueError(_PROBLEMS[int(np.argmax(flags))])  # numpy saw nothing: rounding at a threshold
    return F


# ------------------------------------------------------------------- reporting


def _message(method, where, iterations, max_iterations, criterion, residual, finite, tol):
    what = "unshot power fraction" if method == "progressive" else "relative residual"
    if not finite:
        return (f"radiosity {where}(method={method!r}) produced non-finite values after {iterations} iterations: "
                "(I - diag(rho) F) is singular or too ill-conditioned for this dtype")
    if method == "direct":
        return (f"radiosity solve(method='direct'): relative residual {residual:.3g} > tol {tol:.3g}: "
                "(I - diag(rho) F) is too ill-conditioned for this dtype (its condition number grows as 1 / (1 - q))")
    tail = ("the returned radiosities are the last iterate" if where == "solve"
            else "gradients through this solve are inexact; raise adjoint_max_iterations")
    return (f"radiosity {where}(method={method!r}) did not converge: {iterations} iterations "
            f"(max_iterations={max_iterations}), {what} {criterion:.3g} > tol {tol:.3g} "
            f"(max relative residual {residual:.3g}); {tail}")


def _report_host(method, on_unconverged, where, iterations, max_iterations, criterion, residual, converged, tol):
    """Warn or raise about an unconverged solve, on the host with concrete values."""
    if on_unconverged == "ignore" or bool(np.all(converged)):
        return
    # Under vmap a callback sees the whole batch: report the worst member.
    criterion, residual = np.asarray(criterion), np.asarray(residual)
    finite = bool(np.all(np.isfinite(criterion)) and np.all(np.isfinite(residual)))
    msg = _message(method, where, int(np.max(iterations)), int(np.max(max_iterations)),
                   float(np.nanmax(criterion)) if finite else float("nan"),
                   float(np.nanmax(residual)) if finite else float("nan"), finite, float(np.max(tol)))
    if on_unconverged == "raise":
        raise SolveConvergenceError(msg)
    warnings.warn(msg, SolveConvergenceWarning, stacklevel=3)


def _report_traced(B, info, on_unconverged):
    """``_report_host`` for a traced solve: ``error_if`` to raise, a debug callback to warn."""
    if on_unconverged == "raise":
        return eqx.error_if(B, ~info.converged, f"radiosity solve(method={info.method!r}) did not converge within "
                            "max_iterations (on_unconverged='raise')")
    if on_unconverged == "warn":
        callback_unless(info.converged, functools.partial(_report_host, info.method, "warn", "solve"),
                         info.iterations, info.max_iterations, info.criterion, info.residual, info.converged, info.tol)
    return B


def _report_adjoint(x, aux, method, on_unconverged, tol, max_iterations):
    iterations, criterion, converged = aux
    if on_unconverged == "raise":
        return eqx.error_if(x, ~converged, f"radiosity adjoint solve(method={method!r}) in a backward pass did not "
                            "converge within adjoint_max_iterations (on_unconverged='raise')")
    if on_unconverged == "warn":
        callback_unless(converged, functools.partial(_report_host, method, "warn", "adjoint solve"), iterations,
                         max_iterations, criterion, criterion, converged, tol)
    return x


# ------------------------------------------------------------------ the solve


@functools.partial(jax.jit, static_argnames=("solver", "progress", "on_unconverged"))
def _solve_arrays(F, rho, W, areas, tol, max_iterations, adjoint_max_iterations, *, solver, progress, on_unconverged):
    """The jitted solve: ``(B, SolveInfo)`` with no host-side reporting of the forward."""
    state = solver.init(F, rho, areas)

    def matvec(x):
        return x - rho * (F @ x)

    def forward(_, b):
        return solver.compute(state, F, rho, areas, b, tol, max_iterations, progress)

    def adjoint(_, g):
        x, aux = solver.transpose(state, F, rho, areas, g, tol, adjoint_max_iterations)
        return _report_adjoint(x, aux, solver.name, on_unconverged, tol, adjoint_max_iterations), aux

    B, (iterations, criterion, _) = lax.custom_linear_solve(matvec, W, forward, adjoint, has_aux=True)
    Bc = lax.stop_gradient(B)
    residual = _relative(lax.stop_gradient(W) - Bc + lax.stop_gradient(rho) * (lax.stop_gradient(F) @ Bc),
                         _channel_max(lax.stop_gradient(W)))
    if not isinstance(solver, Progressive):
        # The residual recomputed from B is the criterion: it also catches a CG
        # recurrence residual that drifted from the true one.
        criterion = residual
    criterion = lax.stop_gradient(criterion)
    converged = jnp.all(jnp.isfinite(Bc)) & jnp.isfinite(criterion) & (criterion <= tol)
    info = SolveInfo(solver.name, lax.stop_gradient(iterations), residual, converged, criterion, tol, max_iterations)
    return B, info


def _channel_max(x):
    """``max_i |x_ic|``: the per-channel max norm, shape ``(C,)``."""
    return jnp.max(jnp.abs(x), axis=0)


def _relative(r, scale):
    """``max_c ||r_c||_inf / scale_c``; 0 where both are 0 (a channel with no emission)."""
    return jnp.max(safe_div(_channel_max(r), scale))


def _rows_of_K(F, transposed):
    """``F``, or ``F^T`` for the transposed system: the matrix whose rows are K's (up to rho).

    Called outside the iteration loops, so that XLA materialises ``F^T`` once: a
    ``F.T @ x`` inside a loop body transposed F every sweep (4.6x slower a sweep
    at N = 2000).
    """
    return F.T if transposed else F


def _apply_K(Fm, rho, x, transposed):
    """``K x = rho * (F x)``, or with ``transposed`` ``K^T x = F^T (rho * x)``; ``Fm = _rows_of_K(F, transposed)``."""
    return Fm @ (rho * x) if transposed else rho * (Fm @ x)


def _progress(progress, k, criterion):
    if progress is not None:
        jax.debug.callback(lambda k, c: progress(int(np.max(k)), float(np.max(c))), k, criterion)


def _keep_going(criterion, tol):
    # A NaN criterion stops the loop at once (it would never fall below tol).
    return jnp.isfinite(criterion) & (criterion > tol)


def _jacobi(F, rho, b, tol, max_iterations, transposed, progress):
    """Jacobi from ``x = 0``: ``x <- x + r`` with ``r = b - (I - K) x``, the exact residual.

    After ``k`` sweeps ``x = sum_{m<k} K^m b`` and ``r = K^k b``; in the furnace
    (``F 1 = 1``, uniform rho and b) the relative residual is exactly ``rho^k``.
    """
    scale = _channel_max(b)
    Fm = _rows_of_K(F, transposed)

    def cond(state):
        return _keep_going(state[3], tol) & (state[2] < max_iterations)

    def body(state):
        x, r, k, _ = state
        x = x + r
        r = b - x + _apply_K(Fm, rho, x, transposed)
        criterion = _relative(r, scale)
        _progress(progress, k + 1, criterion)
        return x, r, k + 1, criterion

    init = (jnp.zeros_like(b), b, jnp.asarray(0, jnp.int32), _relative(b, scale))
    x, _, k, criterion = lax.while_loop(cond, body, init)
    return x, (k, criterion, criterion <= tol)


def _gauss_seidel(F, rho, b, tol, max_iterations, transposed, block_size, progress):
    """Exact Gauss-Seidel, natural row order, computed in blocks of rows.

    For a block of rows ``I`` at the current ``x`` (rows before ``I`` already
    updated in this sweep, ``I`` and after not yet), ``r_I = b_I - ((I - K) x)_I``
    is one ``(|I|, N) @ (N, C)`` product. Gauss-Seidel's in-block sequence (row
    ``i`` sees the new values of rows ``j < i`` of the block) is exactly the
    lower-triangular system ``T_I d = r_I``, ``T_I = tril(I - K_II)``, whose
    diagonal ``1 - K_ii >= 1 - q > 0``; then ``x_I += d``. Identical to the
    row-by-row sweep up to rounding. The ``T_I^-1`` are formed once per solve
    (one batched triangular solve; ``T_I`` is diagonally dominant, ``||T_I^-1||_inf
    <= 1 / (1 - q)``, so the explicit inverse is as accurate as substitution),
    because XLA's small triangular solves inside the sweep loop cost as much as
    the gathers. A sweep is O(N^2 C) (gathers) + O(N |I| C) (block products).

    Stopping: after a sweep with updates ``d``, row ``i``'s residual is
    ``sum_{j > i} K_ij d_j``, so ``||r||_inf <= ||K||_inf ||d||_inf < ||d||_inf``;
    when ``max |d| / ||b||_inf <= tol`` the true residual is computed (one product)
    and decides. (For the transposed system ``||K^T||_inf`` can exceed 1, hence
    the check.)
    """
    N, C = b.shape
    Fm = _rows_of_K(F, transposed)
    size = min(block_size, N)
    n_full, rem = divmod(N, size)
    scale = _channel_max(b)

    def block_inverse(start, n):
        """``T_I^-1``, ``(C, n, n)``, for the rows ``start:start + n``."""
        F_II = lax.dynamic_slice(Fm, (start, start), (n, n))
        rho_I = lax.dynamic_slice_in_dim(rho, start, n, axis=0)
        # (K^T)_ij = F_ji rho_j; K_ij = rho_i F_ij.
        K_II = F_II[None] * rho_I.T[:, None, :] if transposed else rho_I.T[:, :, None] * F_II[None]
        eye = jnp.eye(n, dtype=b.dtype)
        T = jnp.tril(eye[None] - K_II)
        return lax.linalg.triangular_solve(T, jnp.broadcast_to(eye, T.shape), left_side=True, lower=True)

    inv_full = jax.vmap(lambda k: block_inverse(k * size, size))(jnp.arange(n_full))  # (n_full, C, size, size)
    inv_rem = block_inverse(n_full * size, rem) if rem else None

    def update(start, n, T_inv, x, y, dmax):
        rows = lax.dynamic_slice_in_dim(Fm, start, n, axis=0)  # (n, N)
        rho_I = lax.dynamic_slice_in_dim(rho, start, n, axis=0)  # (n, C)
        x_I = lax.dynamic_slice_in_dim(x, start, n, axis=0)
        b_I = lax.dynamic_slice_in_dim(b, start, n, axis=0)
        # transposed: y = rho * x is kept up to date, so K^T x = F^T y.
        r = b_I - x_I + (rows @ y if transposed else rho_I * (rows @ x))
        d = jnp.einsum("cij,jc->ic", T_inv, r)
        x_I = x_I + d
        x = lax.dynamic_update_slice_in_dim(x, x_I, start, axis=0)
        if transposed:
            y = lax.dynamic_update_slice_in_dim(y, rho_I * x_I, start, axis=0)
        return x, y, jnp.maximum(dmax, _channel_max(d))

    def sweep(x, y):
        dmax = jnp.zeros((C,), b.dtype)
        x, y, dmax = lax.fori_loop(0, n_full, lambda k, s: update(k * size, size, inv_full[k], *s), (x, y, dmax))
        if rem:
            x, y, dmax = update(n_full * size, rem, inv_rem, x, y, dmax)
        return x, y, dmax

    def true_residual(x):
        return _relative(b - x + _apply_K(Fm, rho, x, transposed), scale)

    def cond(state):
        return ~state[4] & (state[2] < max_iterations)

    def body(state):
        x, y, k, _, _ = state
        x, y, dmax = sweep(x, y)
        bound = jnp.max(safe_div(dmax, scale))
        criterion = lax.cond(bound <= tol, true_residual, lambda _: bound, x)
        _progress(progress, k + 1, criterion)
        return x, y, k + 1, criterion, ~_keep_going(criterion, tol)

    zero = jnp.zeros_like(b)
    criterion0 = _relative(b, scale)
    init = (zero, zero, jnp.asarray(0, jnp.int32), criterion0, ~_keep_going(criterion0, tol))
    x, _, k, criterion, _ = lax.while_loop(cond, body, init)
    return x, (k, criterion, criterion <= tol)


def _progressive(F, rho, areas, b, tol, max_iterations, transposed, progress):
    """Progressive refinement (Southwell): shoot the largest unshot quantity, one patch a shot.

    Forward: start with ``dB = b`` and nothing shot; a shot from patch ``i``
    adds to every ``j`` the radiosity it reflects, ``rho_j F_ji dB_i``: column
    ``i`` of ``F`` (``F[j, i]``, from ``j`` to ``i``, as the gathering equation
    ``B_j = W_j + rho_j sum_i F_ji B_i`` uses it, so the given F is used as is,
    without assuming reciprocity), to ``dB``, after ``dB_i`` drops to 0; the shot
    amounts ``s_i`` add up. Then ``B = b + K s`` (one product at the end, instead
    of updating B every shot) and ``b - (I - K) B = K dB``. The shooter is the
    patch with the most unshot power ``A_i sum_c |dB_ic| / U0_c`` (channels
    weighted by their initial unshot power ``U0_c = sum_i A_i |b_ic|``); stop when
    every channel's ``U_c = sum_i A_i |dB_ic| <= tol U0_c``. Each shot lowers
    ``U`` by at least ``(1 - q) A_i |dB_i|`` when ``F`` is reciprocal (``sum_j A_j
    F_ji = A_i sum_j F_ij``), so ``U`` falls geometrically.

    Transposed (``(I - F^T diag(rho)) x = g``): the same with column ``i`` of
    ``K^T``, ``rho_i F[i, :]``, and weights 1: shooting from ``i`` lowers
    ``sum |dB|`` by at least ``(1 - rho_i sum_j F_ij) |dB_i|`` without any
    reciprocity.

    The loop state is channel-major, ``(C, N)``: loops over ``(N, 3)`` arrays ran
    2.5x slower on the CPU (the short minor axis does not vectorise;
    ``benchmarks/radiosity.py``, the ``progressive`` rows).
    """
    N, C = b.shape
    shoot_rows = F if transposed else F.T  # row i = where a shot from i lands; contiguous
    w = jnp.ones_like(areas) if transposed else areas
    rho_t = rho.T  # (C, N)
    patch = jnp.arange(N)
    unshot0 = jnp.sum(w * jnp.abs(b.T), axis=1)  # (C,)

    def measures(dB):
        power = w * jnp.abs(dB)  # (C, N)
        score = jnp.sum(safe_div(power, unshot0[:, None]), axis=0)  # (N,)
        return score, jnp.max(safe_div(jnp.sum(power, axis=1), unshot0))

    def cond(state):
        return _keep_going(state[4], tol) & (state[2] < max_iterations)

    def body(state):
        shot_total, dB, k, score, _ = state
        i = argmax_nonnegative(score)
        d = lax.dynamic_index_in_dim(dB, i, axis=1, keepdims=False)  # (C,)
        row = lax.dynamic_index_in_dim(shoot_rows, i, axis=0, keepdims=False)  # (N,)
        if transposed:
            shot = (lax.dynamic_index_in_dim(rho_t, i, axis=1, keepdims=False) * d)[:, None] * row[None, :]
        else:
            shot = rho_t * (d[:, None] * row[None, :])
        dB = jnp.where(patch == i, 0.0, dB) + shot
        shot_total = lax.dynamic_update_index_in_dim(
            shot_total, lax.dynamic_index_in_dim(shot_total, i, axis=1, keepdims=False) + d, i, axis=1
        )
        score, criterion = measures(dB)
        if progress is not None:
            lax.cond((k + 1) % N == 0, lambda: _progress(progress, k + 1, criterion), lambda: None)
        return shot_total, dB, k + 1, score, criterion

    score0, criterion0 = measures(b.T)
    init = (jnp.zeros_like(b.T), b.T, jnp.asarray(0, jnp.int32), score0, criterion0)
    shot_total, _, k, _, criterion = lax.while_loop(cond, body, init)
    # B = b + K s (forward) or b + K^T s (transposed); once, after the loop.
    return b + _apply_K(_rows_of_K(F, transposed), rho, shot_total.T, transposed), (k, criterion, criterion <= tol)


def _cg(F, rho, areas, b, tol, max_iterations, progress):
    """Jacobi-preconditioned CG on the symmetrised system, with ``rho = 0`` patches eliminated.

    The symmetrised system ``M B = diag(A / rho) b``, ``M = diag(A / rho) -
    diag(A) F``, is ``diag(A / rho) (I - K) B = diag(A / rho) b``. ``diag(A) F``
    is symmetric by reciprocity, so M is; and M is positive definite when every
    ``rho_i s_i < 1`` (``s_i = sum_j F_ij``): for symmetric nonnegative ``G =
    diag(A) F``, ``|x^T G x| <= sum_ij G_ij (x_i^2 + x_j^2) / 2 = sum_i A_i s_i
    x_i^2``, so ``x^T M x >= sum_i A_i (1 / rho_i - s_i) x_i^2 > 0``.

    ``A / rho`` is infinite at ``rho = 0``, where ``B_i = b_i`` exactly. So CG
    runs on the congruent system ``S y = diag(rho) M diag(rho) y = rho A F b``
    for ``B = b + rho y``, with ``S v = rho A (v - F (rho v))``: no division by
    rho, and rows and columns of ``rho = 0`` patches are exactly zero, so those
    patches drop out (``B_i = b_i``, bit for bit) and CG runs on the rest. The
    Jacobi preconditioner ``diag(S)^-1 = 1 / (rho A (1 - rho F_ii))`` (through
    ``safe_div``: finite at ``rho = 0``, where it multiplies an exact zero)
    makes preconditioned CG on S the same iteration as on M (Jacobi-preconditioned
    CG is invariant under diagonal scaling), with condition number at most
    ``(1 + q) / (1 - q)``. The residual of the original system is ``r_S / A``,
    free each step, and is the stopping criterion (per channel, max norm).
    Channels run in lockstep; a converged channel is frozen.
    """
    A = areas[:, None]
    rho_A = rho * A
    precond = safe_div(1.0, rho_A * (1.0 - rho * jnp.diagonal(F)[:, None]))
    scale = _channel_max(b)

    def S(v):
        return rho_A * (v - F @ (rho * v))

    def channel_criteria(r):
        return safe_div(_channel_max(r / A), scale)  # (C,)

    r = rho_A * (F @ b)  # S-residual at y = 0
    z = precond * r
    crit = channel_criteria(r)
    active = _keep_going(crit, tol)
    init = (jnp.zeros_like(b), r, z, jnp.sum(r * z, axis=0), active, jnp.asarray(0, jnp.int32), jnp.max(crit))

    def cond(state):
        return jnp.any(state[4]) & (state[5] < max_iterations)

    def body(state):
        y, r, p, rz, active, k, _ = state
        Sp = S(p)
        alpha = jnp.where(active, safe_div(rz, jnp.sum(p * Sp, axis=0)), 0.0)
        y = y + alpha * p
        r = r - alpha * Sp
        crit = channel_criteria(r)
        active = active & _keep_going(crit, tol)
        z = precond * r
        rz_new = jnp.sum(r * z, axis=0)
        beta = jnp.where(active, safe_div(rz_new, rz), 0.0)
        p = z + beta * p
        _progress(progress, k + 1, jnp.max(crit))
        return y, r, p, rz_new, active, k + 1, jnp.max(crit)

    y, _, _, _, _, k, criterion = lax.while_loop(cond, body, init)
    return b + rho * y, (k, criterion, criterion <= tol)


def _cg_transposed(F, rho, areas, g, tol, max_iterations):
    """``(I - F^T diag(rho)) x = g`` by the forward CG, through reciprocity.

    With ``F^T = diag(A) F diag(A)^-1`` the system is ``diag(A) (I - F diag(rho))
    diag(A)^-1 x = g``; for ``x' = x / A`` and ``u = rho x'`` this is
    ``(I - K) u = rho g / A`` (a forward solve) and ``x = g + A (F u)``.
    """
    A = areas[:, None]
    u, aux = _cg(F, rho, areas, rho * g / A, tol, max_iterations, None)
    return g + A * (F @ u), aux
