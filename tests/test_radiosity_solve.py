"""Radiosity solvers (diffshade.radiosity._solve): closed forms, numpy references, implicit gradients.

References, independent of the solver code: the furnace ``B = W / (1 - rho)``
(an enclosure with ``F_ij = A_j / A_total``, exact for patches of a sphere, so
every row sums to 1 and reciprocity holds), ``numpy.linalg.solve`` on random
reciprocal systems, the implicit derivative ``dL/dW = (I - K)^-T g``,
``dL/drho = lambda * (F B)`` computed with numpy, float64 central differences of
a numpy solve, and a row-by-row numpy Gauss-Seidel.

Error bounds used below: with ``q = max_i rho_i sum_j F_ij < 1``,
``||(I - K)^-1||_inf <= 1 / (1 - q)``, so a residual ``r`` gives
``||B - B*||_inf <= ||r||_inf / (1 - q)``; in the furnace (``B* = W / (1 - rho)``,
uniform ``W``) that is ``||B - B*|| / ||B*|| <= ||r|| / ||W||``, the relative residual.
"""

import warnings

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from helpers import all_finite, central_difference

from diffshade._xla import argmax_nonnegative
from diffshade.radiosity._solve import (
    CG,
    METHODS,
    Direct,
    GaussSeidel,
    Jacobi,
    Progressive,
    SolveConvergenceError,
    SolveConvergenceWarning,
    _solve_arrays,
    as_solver,
    solve,
)

ITERATIVE = tuple(m for m in METHODS if m != "direct")
N = 10  # one system size throughout, so each method compiles once per kind of call
EPS64 = np.finfo(np.float64).eps
# Iteration budgets that suffice for tol = 1e-10 at rho = 0.999 in the N = 10
# furnace: Jacobi needs log(1e-10) / log(0.999) = 23015 sweeps, progressive at
# most log(1e-10) / log(1 - 0.001 / N) = 2.3e5 shots (test_furnace), CG at most N steps.
BUDGET = {"direct": None, "jacobi": 30_000, "gauss_seidel": 30_000, "progressive": 300_000, "cg": 100}
TRACED_ERRORS = (jax.errors.JaxRuntimeError, eqx.EquinoxRuntimeError)


# ----------------------------------------------------------------- systems


def furnace(rho, n=N, channels=(1.0, 2.0, 0.5), seed=1, equal_areas=False):
    """A closed enclosure, ``F_ij = A_j / A_total``, uniform rho and per-channel uniform emission."""
    areas = np.ones(n) if equal_areas else np.random.default_rng(seed).uniform(0.5, 2.0, n)
    F = np.tile(areas / areas.sum(), (n, 1))
    W = np.ones((n, 1)) * np.asarray(channels)[None, :]
    return F, np.full(W.shape, rho), W, areas


def random_system(seed, n=N, channels=3, closed=True, rho_range=(0.1, 0.9)):
    """Random areas, symmetric ``G = A_i F_ij``; closed (rows sum to 1) or open (rows sum <= 0.95)."""
    rng = np.random.default_rng(seed)
    areas = rng.uniform(0.2, 3.0, n)
    G = rng.uniform(0.0, 1.0, (n, n)) ** 3  # skewed: a few strong couplings
    G = G + G.T
    if closed:
        # Symmetric Sinkhorn scaling d_i sum_j G_ij d_j = A_i: rows of F = G / A sum to 1.
        d = np.ones(n)
        for _ in range(2000):
            d = np.sqrt(d * areas / (G @ d))
        G = d[:, None] * G * d[None, :]
    else:
        G = G * 0.95 / (G.sum(axis=1) / areas).max()
    F = G / areas[:, None]
    rho = rng.uniform(*rho_range, (n, channels))
    W = rng.uniform(0.0, 1.0, (n, channels)) * (rng.uniform(size=(n, 1)) < 0.4)
    W[0] = 1.0  # at least one emitter in every channel
    return F, rho, W, areas


def np_solve(F, rho, W):
    """``(I - rho_c F) B_c = W_c`` per channel with numpy (LAPACK)."""
    n = F.shape[0]
    return np.stack([np.linalg.solve(np.eye(n) - rho[:, c, None] * F, W[:, c]) for c in range(W.shape[1])], axis=1)


def np_adjoint(F, rho, g):
    """``lambda = (I - rho_c F)^-T g_c`` per channel: ``dL/dW`` for ``L = sum(g * B)``."""
    n = F.shape[0]
    return np.stack([np.linalg.solve((np.eye(n) - rho[:, c, None] * F).T, g[:, c]) for c in range(g.shape[1])], axis=1)


def contraction(F, rho):
    """``q_c = max_i rho_ic sum_j F_ij`` per channel."""
    return (rho * F.sum(axis=1)[:, None]).max(axis=0)


def np_relative_residual(F, rho, W, B):
    """``max_c ||(I - rho_c F) B_c - W_c||_inf / ||W_c||_inf``, the documented measure."""
    r = B - rho * (F @ B) - W
    return float(np.max(np.abs(r).max(axis=0) / np.abs(W).max(axis=0)))


def run(method, F, rho, W, areas, **kw):
    kw.setdefault("max_iterations", BUDGET[method])
    return solve(F, rho, W, areas=areas, method=method, **kw)


# ----------------------------------------------------------------- the furnace


@pytest.mark.parametrize("rho", [0.5, 0.9, 0.99, 0.999])
@pytest.mark.parametrize("method", METHODS)
def test_furnace(method, rho):
    tol = 1e-10
    F, rho_arr, W, areas = furnace(rho)
    B, info = run(method, F, rho_arr, W, areas, tol=tol)
    exact = W / (1.0 - rho)
    assert bool(info.converged) and info.method == method
    assert float(info.criterion) <= tol
    # Furnace: the relative residual bounds the relative error (module docstring); in
    # the furnace progressive's residual is rho * (unshot fraction) <= tol as well.
    # Rounding adds ~eps * cond, cond_inf(I - rho F) <= (1 + rho) / (1 - rho); 64 eps / (1 - rho) covers it.
    assert float(info.residual) <= tol
    assert np.abs(np.asarray(B) / exact - 1.0).max() <= tol + 64 * EPS64 / (1.0 - rho)

    k = int(info.iterations)
    k_jacobi = int(np.ceil(np.log(tol) / np.log(rho)))  # Jacobi from 0: residual after k sweeps is exactly rho^k
    if method == "direct":
        assert k == 1
    elif method == "jacobi":
        assert abs(k - k_jacobi) <= 1  # +-1: rho^k rounds near the threshold
    elif method == "gauss_seidel":
        # Stein-Rosenberg: for nonnegative K, the Gauss-Seidel iteration matrix has
        # ||(I - L)^-1 U||_inf <= ||K||_inf = rho, so it needs no more sweeps than Jacobi (+1 rounding).
        assert 1 <= k <= k_jacobi + 1
    elif method == "progressive":
        # A shot of power P from a patch lowers the unshot power U by (1 - rho) P (all of
        # it lands in the enclosure), and U / N <= P <= U: rho^k <= U_k / U_0 <= (1 - (1 - rho) / N)^k.
        assert np.log(tol) / np.log(rho) - 1 <= k <= np.log(tol) / np.log(1.0 - (1.0 - rho) / N) + 1
    else:
        assert 1 <= k <= N  # CG terminates in at most N steps (exact arithmetic)


def test_cg_furnace_equal_areas_takes_one_step():
    # Equal areas: the preconditioned operator is c1 I - c2 11^T and the right-hand side
    # is constant, an eigenvector, so the Krylov space is one-dimensional: one CG step.
    F, rho, W, areas = furnace(0.999, equal_areas=True)
    B, info = solve(F, rho, W, areas=areas, method="cg", tol=1e-10)
    assert int(info.iterations) == 1 and bool(info.converged)
    assert np.abs(np.asarray(B) * (1 - 0.999) / W - 1).max() <= 1e-10 + 64 * EPS64 / (1 - 0.999)


@pytest.mark.parametrize("method", ITERATIVE)
def test_furnace_default_tolerance(method):
    F, rho, W, areas = furnace(0.9)
    B, info = solve(F, rho, W, areas=areas, method=method)
    assert bool(info.converged) and float(info.tol) == 1e-6  # the float64 default
    assert float(info.residual) <= 1e-6  # furnace: also for progressive (see test_furnace)
    assert np.abs(np.asarray(B) * 0.1 / W - 1).max() <= 1e-6 + 64 * EPS64 / 0.1


def test_rho_near_one_direct():
    rho = 0.999999
    F, rho_arr, W, areas = furnace(rho)
    B, info = solve(F, rho_arr, W, method="direct")
    # cond_inf(I - rho F) <= (1 + rho) / (1 - rho) = 2e6; LU's backward error ~ N eps, so the
    # relative forward error is at most ~ 2e6 * 10 * 2.2e-16 = 4.4e-9: allow 1e-8.
    assert bool(info.converged)
    assert np.abs(np.asarray(B) * (1 - rho) / W - 1).max() <= 1e-8
    # d/drho of sum_i B_ic with every rho_i moved together is N W_c / (1 - rho)^2: the
    # sum of the per-patch gradients. Same error budget, relative to 1/(1 - rho)^2 ~ 1e12.
    g = jax.grad(lambda r: jnp.sum(solve(F, r, W, method="direct")[0]))(jnp.asarray(rho_arr))
    assert all_finite(g)
    expected = N * W[0] / (1 - rho) ** 2
    np.testing.assert_allclose(np.asarray(g).sum(axis=0), expected, rtol=1e-7)


@pytest.mark.parametrize("method", ITERATIVE)
def test_iterative_methods_report_no_convergence_at_rho_near_one(method):
    # At rho = 0.999999 the default budgets cannot reach 1e-6 for Jacobi (1.4e7 sweeps
    # needed); the other methods are given 2 iterations. Either way: a warning, never silence.
    F, rho, W, areas = furnace(0.999999)
    budget = None if method == "jacobi" else 2
    with pytest.warns(SolveConvergenceWarning, match=f"method='{method}'.*did not converge"):
        _, info = solve(F, rho, W, areas=areas, method=method, max_iterations=budget)
    assert not bool(info.converged) and float(info.criterion) > float(info.tol)


# ----------------------------------------------------------------- unconverged reports


@pytest.mark.parametrize("method", ITERATIVE)
def test_unconverged_warns_raises_or_is_ignored(method):
    F, rho, W, areas = furnace(0.9)
    message = rf"method='{method}'.*did not converge: 1 iterations \(max_iterations=1\)"
    with pytest.warns(SolveConvergenceWarning, match=message):
        B, info = solve(F, rho, W, areas=areas, method=method, max_iterations=1)
    assert not bool(info.converged) and int(info.iterations) == 1
    assert float(info.criterion) > 1e-6 and all_finite(B)
    if method == "jacobi":
        # One Jacobi sweep from 0 gives B = W, whose furnace residual is rho * W: exactly 0.9.
        np.testing.assert_allclose(float(info.residual), 0.9, rtol=1e-14)
    with pytest.raises(SolveConvergenceError, match=f"method='{method}'.*did not converge"):
        solve(F, rho, W, areas=areas, method=method, max_iterations=1, on_unconverged="raise")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        _, info = solve(F, rho, W, areas=areas, method=method, max_iterations=1, on_unconverged="ignore")
    assert not bool(info.converged)


def test_unconverged_report_under_jit():
    # Under jit the info is traced: the warning comes from jax.debug.callback when the
    # computation runs, the error from equinox.error_if.
    F, rho, W, areas = furnace(0.9)
    f = jax.jit(lambda r: solve(F, r, W, method="jacobi", max_iterations=3))
    message = r"method='jacobi'.*did not converge: 3 iterations.*relative residual 0\.729"
    with pytest.warns(SolveConvergenceWarning, match=message):
        B, info = f(jnp.asarray(rho))
        jax.block_until_ready(B)
    assert not bool(info.converged)  # 0.9^3 = 0.729 > tol, checked in the message above
    g = jax.jit(lambda r: solve(F, r, W, method="jacobi", max_iterations=3, on_unconverged="raise")[0])
    with pytest.raises(TRACED_ERRORS, match="did not converge"):
        jax.block_until_ready(g(jnp.asarray(rho)))
    # Under grad (no jit) the forward's info is traced as well: the same callback reports it.
    with pytest.warns(SolveConvergenceWarning, match=r"solve\(method='jacobi'\) did not converge: 3 iterations"):
        jax.block_until_ready(jax.grad(lambda r: jnp.sum(solve(F, r, W, method="jacobi", max_iterations=3)[0]))(rho))


def test_constant_inputs_inside_jit():
    # Concrete arrays closed over by an outer jit are traced all the same inside it: the
    # checks and the report must take the traced path, and the result is the solve's.
    F, rho, W, areas = random_system(seed=22)
    out = jax.jit(lambda s: s * solve(F, rho, W, method="jacobi", tol=1e-12)[0])(2.0)
    np.testing.assert_allclose(np.asarray(out), 2.0 * np_solve(F, rho, W), rtol=0, atol=1e-10)
    nanF = F.copy()
    nanF[0, 0] = np.nan
    with pytest.raises(TRACED_ERRORS, match="F has non-finite"):
        jax.block_until_ready(jax.jit(lambda s: s * solve(nanF, rho, W, method="jacobi")[0])(2.0))


@pytest.mark.parametrize("method", ITERATIVE)
def test_progress_callback(method):
    F, rho, W, areas = furnace(0.5)
    seen = []
    B, info = solve(F, rho, W, areas=areas, method=method, tol=1e-6, progress=lambda k, c: seen.append((k, c)))
    jax.block_until_ready(B)
    seen.sort()
    k = int(info.iterations)
    every = N if method == "progressive" else 1  # progressive reports once per N shots
    assert [s[0] for s in seen] == list(range(every, k + 1, every))
    if method == "jacobi":
        # Furnace, Jacobi from 0: the relative residual after sweep k is 0.5^k exactly; computed
        # as b - x + K x, a difference of O(1 / (1 - rho)) = O(2) numbers: a few eps absolute.
        np.testing.assert_allclose([s[1] for s in seen], 0.5 ** np.arange(1, k + 1), rtol=0, atol=8 * EPS64 / (1 - 0.5))


# ----------------------------------------------------------------- random reciprocal systems


@pytest.mark.parametrize("closed", [True, False])
@pytest.mark.parametrize("method", METHODS)
def test_random_reciprocal_rgb_against_numpy(method, closed):
    tol = 1e-10
    F, rho, W, areas = random_system(seed=3 if closed else 4, closed=closed)
    B, info = run(method, F, rho, W, areas, tol=tol)
    B = np.asarray(B)
    ref = np_solve(F, rho, W)
    assert bool(info.converged) and float(info.criterion) <= tol
    # The reported residual is the documented measure of the returned B (numpy recomputes
    # it; both carry rounding ~ N eps ||B|| / ||W|| <= 1e-13 here).
    residual = np_relative_residual(F, rho, W, B)
    assert abs(float(info.residual) - residual) <= 1e-12
    if method != "progressive":
        assert residual <= tol + 1e-13
    # ||B_c - B*_c||_inf <= residual ||W_c||_inf / (1 - q_c), plus rounding.
    bound = residual * np.abs(W).max(axis=0) / (1.0 - contraction(F, rho)) + 1e-13
    assert np.all(np.abs(B - ref).max(axis=0) <= bound)


@pytest.mark.parametrize("block_size", [1, 3, 4, 10, 64])
def test_blocked_gauss_seidel_is_row_by_row_gauss_seidel(block_size):
    # After k sweeps the blocked iterate must equal the textbook row-by-row sweep
    # x_i = (b_i + sum_{j != i} K_ij x_j) / (1 - K_ii), natural order, from x = 0:
    # up to rounding (~1e-15 per operation on O(1) values).
    F, rho, W, _ = random_system(seed=5)
    F = F.copy()
    F[np.diag_indices(N)] = 0.1  # a non-zero diagonal (concave patches) exercises the 1 - K_ii division
    F *= 0.9 / F.sum(axis=1, keepdims=True)
    x = np.zeros_like(W)
    for _ in range(3):
        for c in range(W.shape[1]):
            K = rho[:, c, None] * F
            for i in range(N):
                x[i, c] = (W[i, c] + K[i] @ x[:, c] - K[i, i] * x[i, c]) / (1 - K[i, i])
    B, info = solve(F, rho, W, method="gauss_seidel", max_iterations=3, block_size=block_size,
                    on_unconverged="ignore")
    assert int(info.iterations) == 3
    np.testing.assert_allclose(np.asarray(B), x, rtol=0, atol=1e-13)


def test_float32():
    F, rho, W, areas = furnace(0.9)
    for method in METHODS:
        B, info = solve(*(np.float32(x) for x in (F, rho, W)), areas=np.float32(areas), method=method)
        assert B.dtype == jnp.float32 and float(info.tol) == pytest.approx(1e-5)  # the float32 default
        assert bool(info.converged), method
        # Relative error <= residual <= tol (furnace), plus float32 rounding ~ 64 eps32 / (1 - rho).
        assert np.abs(np.asarray(B, np.float64) * 0.1 / W - 1).max() <= 1e-5 + 64 * np.finfo(np.float32).eps / 0.1


@pytest.mark.parametrize("dtype, mantissa", [(np.float64, 52), (np.float32, 23)])
def test_packed_argmax_finds_a_maximum(dtype, mantissa):
    # Progressive's shooter choice: the index packed into the score's low ceil(log2 N) bits
    # may lose a relative 2^(bits - mantissa) of the score, never more; distinct scores
    # further apart than that give exactly numpy's argmax.
    rng = np.random.default_rng(21)
    n = 1000
    bits = int(np.ceil(np.log2(n)))
    for score in (rng.uniform(size=n), rng.uniform(size=n) ** 8, np.r_[np.zeros(n - 1), 1e-30], np.zeros(n)):
        score = score.astype(dtype)
        i = int(argmax_nonnegative(jnp.asarray(score)))
        assert 0 <= i < n and score[i] >= score.max() * (1 - 2.0 ** (bits - mantissa))
    separated = rng.permutation(np.linspace(1.0, 2.0, n)).astype(dtype)  # spacing 1e-3 >> 2^(10 - 23)
    assert int(argmax_nonnegative(jnp.asarray(separated))) == int(np.argmax(separated))


def test_vmap_over_emissions():
    F, rho, W, areas = random_system(seed=6)
    batch = np.stack([W, 2.0 * W[::-1], np.ones_like(W)])
    B, info = jax.vmap(lambda w: solve(F, rho, w, method="jacobi", tol=1e-12)[0:2])(jnp.asarray(batch))
    assert np.asarray(info.converged).all()
    for b, w in zip(np.asarray(B), batch):
        # residual <= 1e-12 -> error <= 1e-12 ||W|| / (1 - q) <= 1e-10 here
        np.testing.assert_allclose(b, np_solve(F, rho, w), rtol=0, atol=1e-10)


# ----------------------------------------------------------------- hard cases


@pytest.mark.parametrize("method", METHODS)
def test_rho_zero_patches(method):
    F, rho, W, areas = random_system(seed=7)
    rho[[2, 5]] = 0.0  # two black patches
    rho[7, 1] = 0.0  # and one channel of another
    zero = rho == 0
    B, info = run(method, F, rho, W, areas, tol=1e-12)
    B = np.asarray(B)
    assert bool(info.converged) and all_finite(B)
    # B_i = W_i is the equation of a rho = 0 patch; every method keeps it to the last bit.
    assert np.array_equal(B[zero], W[zero])
    # error <= residual ||W|| / (1 - q) <= 1e-12 * 1 / 0.1 (q <= 0.9)
    np.testing.assert_allclose(B, np_solve(F, rho, W), rtol=0, atol=1e-11)
    # Gradient w.r.t. rho at rho = 0 (a central difference would leave [0, 1]): the implicit
    # derivative dL/drho = lambda * (F B), lambda = (I - K)^-T g, with numpy.
    wts = np.random.default_rng(8).uniform(size=W.shape)
    grad = jax.grad(lambda r: jnp.sum(run(method, F, r, W, areas, tol=1e-12)[0] * wts))(jnp.asarray(rho))
    assert all_finite(grad)
    expected = np_adjoint(F, rho, wts) * (F @ np_solve(F, rho, W))
    np.testing.assert_allclose(np.asarray(grad), expected, rtol=0, atol=1e-9 * np.abs(expected).max())


@pytest.mark.parametrize("method", METHODS)
def test_all_black(method):
    F, rho, W, areas = random_system(seed=9)
    B, info = run(method, F, np.zeros_like(rho), W, areas)
    assert bool(info.converged) and np.array_equal(np.asarray(B), W)  # B = W + 0 * F B


@pytest.mark.parametrize("method", METHODS)
def test_zero_emission(method):
    F, rho, W, areas = random_system(seed=10)
    W0 = np.zeros_like(W)
    B, info = run(method, F, rho, W0, areas)
    assert np.array_equal(np.asarray(B), W0) and bool(info.converged)
    assert float(info.residual) == 0.0 and int(info.iterations) == (1 if method == "direct" else 0)
    wts = np.random.default_rng(11).uniform(size=W.shape)
    g_rho, g_w = jax.grad(lambda r, w: jnp.sum(run(method, F, r, w, areas, tol=1e-12)[0] * wts), argnums=(0, 1))(
        jnp.asarray(rho), jnp.asarray(W0)
    )
    assert all_finite((g_rho, g_w))
    assert np.array_equal(np.asarray(g_rho), np.zeros_like(rho))  # lambda * (F B) with B = 0
    # dL/dW = lambda regardless of W; adjoint residual <= 1e-12 -> error <= 1e-12 ||g|| / (1 - q)
    np.testing.assert_allclose(np.asarray(g_w), np_adjoint(F, rho, wts), rtol=0, atol=1e-10)


# ----------------------------------------------------------------- solver objects

SOLVER_OBJECTS = {
    "direct": Direct(tol=1e-12),
    "jacobi": Jacobi(tol=1e-12, max_iterations=30_000),
    "gauss_seidel": GaussSeidel(tol=1e-12, max_iterations=30_000, block_size=4),
    "progressive": Progressive(tol=1e-12, max_iterations=300_000),
    "cg": CG(tol=1e-12, max_iterations=100),
}


@pytest.mark.parametrize("method", METHODS)
def test_solver_object_is_its_shorthand(method):
    # The name plus options is a shorthand for the object: the same solver, the same answer.
    solver = SOLVER_OBJECTS[method]
    options = {f: getattr(solver, f) for f in ("tol", "max_iterations", "block_size") if hasattr(solver, f)}
    assert as_solver(method, **options) == solver
    F, rho, W, areas = random_system(seed=21)
    B_obj, info_obj = solve(F, rho, W, areas=areas, method=solver)
    B_str, info_str = solve(F, rho, W, areas=areas, method=method, **options)
    assert info_obj.method == info_str.method == method and bool(info_obj.converged)
    np.testing.assert_array_equal(np.asarray(B_obj), np.asarray(B_str))


@pytest.mark.parametrize("method", METHODS)
def test_transpose_solves_the_transposed_system(method):
    # Each solver owns the adjoint solve of the backward pass: (I - F^T diag(rho)) x = g per
    # channel, against numpy's LU. Tolerance 1e-12 on the residual, (1 - q) >= 0.1 here.
    F, rho, W, areas = random_system(seed=22, rho_range=(0.1, 0.9))
    g = np.random.default_rng(23).normal(size=W.shape)
    solver = SOLVER_OBJECTS[method]
    args = tuple(jnp.asarray(a) for a in (F, rho, areas))
    state = solver.init(*args)
    x, (iterations, _, converged) = solver.transpose(state, *args, jnp.asarray(g), jnp.asarray(1e-12),
                                                     jnp.asarray(solver.budgets(N)[1]))
    ref = np.stack([np.linalg.solve((np.eye(N) - rho[:, c, None] * F).T, g[:, c]) for c in range(3)], axis=1)
    assert bool(converged) and int(iterations) >= 1
    np.testing.assert_allclose(np.asarray(x), ref, rtol=0, atol=1e-10 * np.abs(ref).max())


def test_tolerance_and_budget_do_not_recompile():
    # Tolerances and budgets enter the compiled solve as arrays: a new tol is the same program.
    F, rho, W, _ = random_system(seed=24, n=7)  # a shape no other test compiles
    solve(F, rho, W, method=Jacobi(tol=1e-6))
    before = _solve_arrays._cache_size()
    solve(F, rho, W, method=Jacobi(tol=1e-9, max_iterations=500, adjoint_max_iterations=900))
    assert _solve_arrays._cache_size() == before


def test_solver_defaults():
    assert Jacobi().budgets(50) == (10_000, 10_000)
    assert Progressive().budgets(50) == (200 * 50, 200 * 50)
    # a truncated forward keeps the full adjoint budget, so its gradient stays accurate
    assert CG(max_iterations=3).budgets(50) == (3, 1_000)
    assert CG(max_iterations=3, adjoint_max_iterations=7).budgets(50) == (3, 7)
    assert Direct().budgets(50) == (1, 1)
    assert GaussSeidel().block_size == 64


# ----------------------------------------------------------------- gradients


@pytest.mark.parametrize("method", METHODS)
def test_gradients_match_finite_differences(method):
    # L = sum(B * wts). Reference: central differences (h = 1e-6) of a *numpy* solve, so
    # their error is truncation h^2 L''' ~ 1e-12 plus rounding eps |L| / h ~ 1e-9: relative
    # to gradients of order 1, 1e-7 is a safe bound. The solves run to tol = 1e-13, whose
    # effect on the gradient (~tol / (1 - q)) is far below that.
    F, rho, W, areas = random_system(seed=12, n=6)
    wts = np.random.default_rng(13).uniform(size=W.shape)
    kw = dict(areas=areas, method=method, tol=1e-13, max_iterations=BUDGET[method])
    if method == "gauss_seidel":
        kw["block_size"] = 4

    def loss(F_, r, w):
        return jnp.sum(solve(F_, r, w, **kw)[0] * wts)

    grads = jax.grad(loss, argnums=(0, 1, 2))(jnp.asarray(F), jnp.asarray(rho), jnp.asarray(W))
    refs = (
        central_difference(lambda F_: np.sum(np_solve(F_, rho, W) * wts), F),
        central_difference(lambda r: np.sum(np_solve(F, r, W) * wts), rho),
        central_difference(lambda w: np.sum(np_solve(F, rho, w) * wts), W),
    )
    for name, g, fd in zip(("F", "rho", "emission"), grads, refs):
        assert all_finite(g), name
        np.testing.assert_allclose(np.asarray(g), fd, rtol=0, atol=1e-7 * np.abs(fd).max(), err_msg=name)
    # Forward mode (the tangent solve is the forward method again): a directional derivative.
    t = np.random.default_rng(20).normal(size=rho.shape)
    _, jvp = jax.jvp(lambda r: loss(jnp.asarray(F), r, jnp.asarray(W)), (jnp.asarray(rho),), (jnp.asarray(t),))
    assert abs(float(jvp) - np.sum(refs[1] * t)) <= 1e-7 * np.abs(refs[1]).max() * np.abs(t).sum()


def test_gradient_under_jit():
    F, rho, W, areas = random_system(seed=14)
    wts = np.random.default_rng(15).uniform(size=W.shape)
    grad = jax.jit(jax.grad(lambda r: jnp.sum(solve(F, r, W, method="cg", areas=areas, tol=1e-12)[0] * wts)))
    expected = np_adjoint(F, rho, wts) * (F @ np_solve(F, rho, W))  # implicit derivative, numpy
    np.testing.assert_allclose(np.asarray(grad(jnp.asarray(rho))), expected, rtol=0, atol=1e-9 * np.abs(expected).max())


@pytest.mark.parametrize("method", ITERATIVE)
def test_backward_pass_is_implicit_not_unrolled(method):
    # Forward stopped after 3 iterations (unconverged, on purpose). Implicit differentiation
    # gives dL/dW = lambda = (I - K)^-T g *exactly* (an adjoint solve with its own,
    # converged, budget) and dL/drho = lambda * (F B_3) at the returned iterate B_3;
    # differentiating the 3 unrolled Jacobi sweeps would give sum_{k<3} (K^T)^k g, which
    # differs from lambda by (K^T)^3 lambda, ~ q^3 = 0.5 relative here: a meaningful check.
    F, rho, W, areas = random_system(seed=16, closed=True, rho_range=(0.75, 0.85))
    wts = np.random.default_rng(17).uniform(size=W.shape)

    def loss(r, w):
        B, _ = solve(F, r, w, areas=areas, method=method, max_iterations=3, tol=1e-12, on_unconverged="ignore")
        return jnp.sum(B * wts), B

    (g_rho, g_w), B3 = jax.grad(loss, argnums=(0, 1), has_aux=True)(jnp.asarray(rho), jnp.asarray(W))
    lam = np_adjoint(F, rho, wts)
    # adjoint residual <= 1e-12 -> |error| <= 1e-12 ||g|| / (1 - q) <= 1e-11
    np.testing.assert_allclose(np.asarray(g_w), lam, rtol=0, atol=1e-10)
    np.testing.assert_allclose(np.asarray(g_rho), lam * (F @ np.asarray(B3)), rtol=0, atol=1e-10)
    unrolled = sum(np.stack([np.linalg.matrix_power((rho[:, c, None] * F).T, k) @ wts[:, c] for c in range(3)], 1)
                   for k in range(3))
    assert np.abs(unrolled - lam).max() > 0.1 * np.abs(lam).max()


@pytest.mark.parametrize("method", ITERATIVE)
def test_unconverged_adjoint_warns(method):
    F, rho, W, areas = random_system(seed=18)
    f = jax.grad(lambda r: jnp.sum(solve(F, r, W, areas=areas, method=method, tol=1e-12, adjoint_max_iterations=1)[0]))
    message = f"adjoint solve\\(method='{method}'\\) did not converge: 1 iterations"
    with pytest.warns(SolveConvergenceWarning, match=message):
        jax.block_until_ready(f(jnp.asarray(rho)))
    if method == "jacobi":
        g = jax.grad(lambda r: jnp.sum(solve(F, r, W, method=method, tol=1e-12, adjoint_max_iterations=1,
                                             on_unconverged="raise")[0]))
        with pytest.raises(TRACED_ERRORS, match="adjoint solve.*did not converge within adjoint_max_iterations"):
            jax.block_until_ready(g(jnp.asarray(rho)))


# ----------------------------------------------------------------- bad input


def _bad_calls():
    F, rho, W, areas = random_system(seed=19)
    nanF = F.copy()
    nanF[3, 4] = np.nan
    negF = F.copy()
    negF[1, 2] = -1e-3
    asym = F.copy()
    asym[0, 1] *= 1.01
    neg_rho = rho.copy()
    neg_rho[4, 2] = -0.1
    big_rho = rho.copy()
    big_rho[4, 2] = 1.5
    Ff, rf, Wf, af = furnace(1.0)
    return [
        (dict(F=F[:, :-1]), "F must be a square"),
        (dict(rho=rho[:, :2]), r"rho must have the shape of emission \(10, 3\)"),
        (dict(emission=W[:-1]), r"emission must have shape \(N, C\) = \(10, C\)"),
        (dict(areas=areas[:-1], method="cg"), r"areas must have shape \(10,\)"),
        (dict(areas=None, method="progressive"), "method='progressive' needs the patch areas"),
        (dict(areas=None, method="cg"), "method='cg' needs the patch areas"),
        (dict(method="lu"), "radiosity solver: unknown method 'lu'; choose one of"),
        (dict(F=nanF), r"F has 1 non-finite \(NaN or inf\) entries, the first at index \(3, 4\)"),
        (dict(emission=np.where(W > 0.5, np.inf, W)), "emission has .* non-finite"),
        (dict(F=negF), r"form factors must be >= 0: F\[1, 2\] = -0.001"),
        (dict(rho=neg_rho), r"reflectances must lie in \[0, 1\]: rho\[4, 2\] = -0.1 < 0"),
        (dict(rho=big_rho), r"rho\[4, 2\] = 1.5 > 1"),
        (
            dict(F=Ff, rho=rf, emission=Wf, areas=af),
            r"rho\[\d, \d\] \* sum_j F\[\d, j\] = 1.0 \* [\d.]+ = [\d.]+ >= 1 \(to 64 eps\): patch \d loses no energy",
        ),
        (  # rho = 0.999 in a closed room whose form factors overshoot: the form factors are named, not "rho = 1"
            dict(F=Ff * 1.004, rho=np.full_like(rf, 0.999), emission=Wf, areas=af),
            r"the form factors of patch \d sum to 1.004 > 1 .* rho\[\d, \d\] = 0.999 gives .*use more patches",
        ),
        (dict(areas=np.where(np.arange(N) == 6, 0.0, areas)), "areas must be > 0: patch 6 has area 0.0"),
        (dict(F=asym, method="cg"), "method='cg' needs reciprocal form factors .* patch [01] has relative asymmetry"),
        (dict(tol=0.0), "tol must be positive"),
        (dict(max_iterations=0, method="jacobi"), "max_iterations must be an integer >= 1, got 0"),
        (dict(max_iterations=2.5, method="cg"), "max_iterations must be an integer >= 1, got 2.5"),
        (dict(block_size=True, method="gauss_seidel"), "block_size must be an integer >= 1, got True"),
        (dict(max_iterations=10), r"radiosity solver: method 'direct' \(Direct\) has no option max_iterations"),
        (dict(method=Jacobi(), tol=1e-8), r"Jacobi given with options \['tol'\]: set them on the object"),
        (dict(on_unconverged="shout"), "on_unconverged must be one of"),
    ], dict(F=F, rho=rho, emission=W, areas=areas)


@pytest.mark.parametrize("case", range(len(_bad_calls()[0])))
def test_bad_input_is_a_clear_error(case):
    cases, good = _bad_calls()
    change, message = cases[case]
    args = {**good, "method": "direct", **change}
    F, rho, W = args.pop("F"), args.pop("rho"), args.pop("emission")
    with pytest.raises(ValueError, match=message):
        solve(F, rho, W, **args)


def test_bad_values_under_jit_are_errors():
    # Traced inputs cannot be inspected in Python: the same checks run inside the
    # computation (equinox.error_if) and fail it with the message.
    cases, good = _bad_calls()
    F, rho, W, areas = good["F"], good["rho"], good["emission"], good["areas"]
    nanF = cases[7][0]["F"]
    f = jax.jit(lambda F_, r: solve(F_, r, W, areas=areas, method="jacobi")[0])
    with pytest.raises(TRACED_ERRORS, match="F has non-finite"):
        jax.block_until_ready(f(jnp.asarray(nanF), jnp.asarray(rho)))
    Ff, rf, Wf, _ = furnace(1.0)
    g = jax.jit(lambda r: solve(Ff, r, Wf, method="direct")[0])
    with pytest.raises(TRACED_ERRORS, match=r"rho_i \* sum_j F_ij >= 1"):
        jax.block_until_ready(g(jnp.asarray(rf)))
    h = jax.jit(lambda r: solve(F, r, W, method="direct")[0])
    with pytest.raises(TRACED_ERRORS, match=r"reflectances rho must lie in \[0, 1\]"):
        jax.block_until_ready(h(jnp.asarray(cases[10][0]["rho"])))
    assert all_finite(h(jnp.asarray(rho)))  # and good input passes the same checks
