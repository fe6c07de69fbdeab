"""diffshade.fit: recovery of known values, the hard cases of issue 4, uncertainty and errors.

References are independent of the fit: the values a target was rendered with
(noise-free targets must come back to 1e-6 relative in float64), a covariance
built from central differences of rendered images, and the noise draws' own
spread. Mitsuba-rendered targets are fitted in tests/test_fits.py
(fits/fit_phong_sphere.py).
"""

from __future__ import annotations

import importlib
import warnings

import jax
import numpy as np
import optimistix as optx
import pytest

import diffshade as ds
from diffshade import _xla
from diffshade.fit import SCAN_EXPONENTS, ScaledSimplex, Sigmoid, Softplus, fit

# The built-in sphere's material (scenes.py) is the truth of most tests.
TRUTH = {"ka": np.array([0.9, 0.3, 0.2]), "kd": np.array([0.7, 0.25, 0.15]), "ks": np.array([0.4, 0.4, 0.4]), "n": 50.0}

# Noise-free targets rendered by the same shading stage: the optimum is exact, so LM's
# quadratic convergence leaves only rounding (~1e-14); 1e-6 is the requirement.
EXACT = 1e-6


def _sphere(size=48, n=50.0):
    return ds.scenes.builtin("sphere", width=size, height=size, n=n)


def _with_material(scene, k=0, **kw):
    return scene.with_material(k, ds.Phong(**kw))


def _rel(a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    return float(np.max(np.abs(a - b) / np.abs(b)))


def _render(scene):
    return np.asarray(ds.render(scene, supersample=1))  # the fit's own model (one sample per pixel): reproducible exactly


@pytest.fixture(scope="module")
def sphere_target():
    scene = _sphere()
    return scene, _render(scene)


def test_recovers_ka_kd_ks_n_from_a_wrong_start(sphere_target):
    scene, target = sphere_target
    start = _with_material(scene, ka=0.5, kd=0.5, ks=0.1, n=5.0)
    r = fit(start, target, ["ka", "kd", "ks", "n"])
    assert r.converged and r.identifiable
    for k, v in TRUTH.items():
        assert _rel(r.params[k], v) < EXACT, k
    # the fitted scene renders the target back, through a fresh render and the fit's own renderer
    assert np.max(np.abs(_render(r.scene) - target)) < 1e-9
    assert np.max(np.abs(r.images()[0] - target)) < 1e-9
    # the history starts at the solver's start: the scene's values with init="start" (the loss
    # computed here from a render of the start), the exponent scan's best otherwise
    covered = np.asarray(ds.prepare(start).gbuffer.hit)
    start_loss = np.mean((_render(start) - target)[covered] ** 2)
    plain = fit(start, target, ["ka", "kd", "ks", "n"], init="start")
    assert plain.history[0]["loss"] == pytest.approx(start_loss, rel=1e-9)
    assert r.start_loss == pytest.approx(start_loss, rel=1e-9)
    assert r.history[0]["loss"] < start_loss
    # Levenberg-Marquardt accepts only steps that lower the loss
    losses = [h["loss"] for h in plain.history]
    assert all(b <= a * (1 + 1e-12) for a, b in zip(losses, losses[1:]))
    assert set(r.seconds) >= {"geometry", "compile", "solve", "total"}


@pytest.fixture(scope="module")
def sharp_target():
    scene = _sphere(64, n=200.0)
    return scene, _render(scene)


def test_high_exponent_from_a_low_start(sharp_target):
    """n = 200 fitted from n = 5: the exponent scan starts LM next to the answer."""
    scene, target = sharp_target
    start = _with_material(scene, ka=0.5, kd=0.5, ks=0.1, n=5.0)
    r = fit(start, target, ["ka", "kd", "ks", "n"])
    assert r.converged
    assert _rel(r.params["n"], 200.0) < EXACT
    assert _rel(r.params["ks"], TRUTH["ks"]) < EXACT
    # the scan's grid brackets 200 (ratio sqrt 2), so LM starts within 19% of it
    grid = np.array(SCAN_EXPONENTS)
    assert grid.min() < 200 < grid.max()
    assert abs(np.log(r.history[0]["params"]["n"] / 200.0)) <= 0.5 * np.log(np.sqrt(2.0)) + 1e-9


def test_high_exponent_from_a_low_start_scanning_a_subsample(sharp_target, monkeypatch):
    """The same fit when the scan sees only every k-th fitted pixel (``_start.SCAN_PIXELS``; here 256 of ~1500).

    A large fit scans a subsample with the shading stage alone (the linear
    coordinates' columns as differences); the solver then fits every pixel, so
    the answer must be as exact, and the scan's start as close.
    """
    start_mod = importlib.import_module("diffshade.fit._start")
    loop_mod = importlib.import_module("diffshade.fit._loop")
    monkeypatch.setattr(start_mod, "SCAN_PIXELS", 256)
    used = []
    real = loop_mod.Pieces.residuals_on
    monkeypatch.setattr(loop_mod.Pieces, "residuals_on", lambda self, data, count: used.append(data.targets[0].shape[0]) or real(self, data, count))
    scene, target = sharp_target
    start = _with_material(scene, ka=0.5, kd=0.5, ks=0.1, n=5.0)
    r = fit(start, target, ["ka", "kd", "ks", "n"])
    assert used and 128 < used[0] <= 256 and r.residuals > 3 * 256 * 3  # the scan saw a subsample, the fit all pixels
    assert r.converged
    assert _rel(r.params["n"], 200.0) < EXACT
    assert _rel(r.params["ks"], TRUTH["ks"]) < EXACT
    assert abs(np.log(r.history[0]["params"]["n"] / 200.0)) <= 0.5 * np.log(np.sqrt(2.0)) + 1e-9


def test_solver_step_evaluates_residuals_and_jacobian(sphere_target):
    """``Pieces.evaluate`` (the Jacobian the solver's state holds after its first step) against float64 central differences.

    The same program serves the scan, the start's scale and the uncertainty, so
    its Jacobian in the physical coordinates must be the residuals' own
    derivative: checked column by column against (r(xi + h) - r(xi - h)) / 2h of
    the forward Jacobian's residuals, and its residuals against those.
    """
    fit_mod = importlib.import_module("diffshade.fit._fit")
    loop_mod = importlib.import_module("diffshade.fit._loop")
    problem = importlib.import_module("diffshade.fit._problem")
    scene, target = sphere_target
    start = _with_material(scene, ka=0.5, kd=0.4, ks=0.2, n=20.0)
    opts = fit_mod._options(start, target, ["ka", "kd", "ks", "n"], (), "l2", "start", None, "lm", None, None, None)
    values, xi0, _ = problem.fitted_values(opts.scenes, opts.params, (), {})
    spec = problem.Spec(values, False, False)
    renderers = fit_mod._renderers(opts, "raster", None, 1, "auto", None)
    _, data = fit_mod._data(opts, spec, renderers, None, None, 1, False, None)
    pieces = loop_mod.Pieces(spec, opts.solver, data, jax.numpy.asarray(spec.u_from_xi(xi0)), opts.dtype)
    r, J = pieces.evaluate(xi0)
    residual = pieces.jacobian_on(data)
    r_ref, _ = residual(xi0)
    np.testing.assert_allclose(r, r_ref, rtol=0, atol=1e-13)
    for k in range(xi0.size):
        h = 1e-6 * max(1.0, abs(xi0[k]))
        e = np.zeros_like(xi0)
        e[k] = h
        fd = (residual(xi0 + e)[0] - residual(xi0 - e)[0]) / (2 * h)
        scale = np.abs(fd).max()
        assert scale > 0
        assert np.abs(J[:, k] - fd).max() <= 1e-6 * scale, k


@pytest.mark.parametrize("solver", ["lm", "bfgs"])
def test_the_first_state_traces_no_shading_and_the_step_traces_it_once(sphere_target, monkeypatch, solver):
    """``_loop._state``: the Gauss-Newton family's ``init`` sees a shaped stand-in, so tracing the pieces shades once in all.

    Counted: the shading stage's traces (``_problem.residuals_xi``) while the
    first state and one step are traced. Before the stand-in, Levenberg-Marquardt
    traced it once for the first state and twice in the step (its ``init`` again,
    then the step's own evaluation). BFGS keeps the real objective in ``init``,
    which only reads ``f_struct``. And the stand-in must not change the step: from
    the same start, the first step's residuals and Jacobian equal the forward
    Jacobian's (``Pieces.jacobian_on``).
    """
    fit_mod = importlib.import_module("diffshade.fit._fit")
    loop_mod = importlib.import_module("diffshade.fit._loop")
    problem = importlib.import_module("diffshade.fit._problem")
    scene, target = sphere_target
    start = _with_material(scene, ka=0.5, kd=0.4, ks=0.2, n=20.0)
    opts = fit_mod._options(start, target, ["ka", "kd", "ks", "n"], (), "l2", "start", None, solver, None, None, None)
    values, xi0, _ = problem.fitted_values(opts.scenes, opts.params, (), {})
    spec = problem.Spec(values, False, opts.solver.minimiser)
    renderers = fit_mod._renderers(opts, "raster", None, 1, "auto", None)
    _, data = fit_mod._data(opts, spec, renderers, None, None, 1, False, None)
    y0 = jax.numpy.asarray(spec.u_from_xi(xi0))
    traced = []
    real = problem.residuals_xi
    monkeypatch.setattr(problem, "residuals_xi", lambda *a, **k: traced.append(1) or real(*a, **k))
    first = lambda y, d: loop_mod._first(y, d, spec=spec, solver=opts.solver.solver)  # noqa: E731
    leaves = jax.jit(first)(y0, data)[0]
    assert len(traced) == 0
    step = lambda lv, d: loop_mod._step(lv, d, spec=spec, solver=opts.solver.solver)  # noqa: E731
    out = jax.jit(step)(leaves, data)
    assert len(traced) == 1
    if opts.solver.minimiser:
        return
    _, _, _, loss, r, J = out
    r_ref, J_ref = jax.jit(lambda y, d: problem.jacobian_xi_y(y, d, spec))(y0, data)
    np.testing.assert_allclose(np.asarray(r), np.asarray(r_ref), rtol=0, atol=1e-13)
    np.testing.assert_allclose(np.asarray(J), np.asarray(J_ref), rtol=0, atol=1e-12 * float(np.abs(J_ref).max()))
    assert float(loss) == pytest.approx(float(np.sum(np.asarray(r_ref) ** 2)), rel=1e-12)


def test_jacobian_in_xi_inverts_the_maps_and_refuses_a_flat_one():
    """``Spec.jacobian_in_xi``: ``J_u (d xi/d u)^-1`` against a Jacobian built in ``xi`` (float64), None where a map is flat.

    Reference: J_xi chosen at random, J_u = J_xi D from each map's own ``jacobian``
    (a sigmoid, a softplus and a held simplex, whose 2 x 2 block is not diagonal);
    converting back must give J_xi to rounding, also for a sigmoid at u = 30
    (derivative 1e-13). At u = 800 the sigmoid's derivative is 0 in float64: the
    conversion must refuse (the fit then evaluates in xi) rather than return inf.
    """
    problem = importlib.import_module("diffshade.fit._problem")
    values = (
        problem.Value("kd", "kd", (), False, Sigmoid(0.0, 1.0), 3, 3),
        problem.Value("n", "n", (), False, Softplus(1.0), 1, 1),
        problem.Value("attenuation", "attenuation", (), False, ScaledSimplex(1.0), 3, 2),
    )
    spec = problem.Spec(values, False, False)
    J_xi = np.random.default_rng(3).normal(size=(40, 6))
    for u in (np.array([0.3, -1.0, 30.0, 2.0, 0.5, -0.7]), np.array([-30.0, 4.0, 0.1, -3.0, 1.5, 1.5])):
        J_u = J_xi @ spec.jacobian_u(u)
        np.testing.assert_allclose(spec.jacobian_in_xi(u, J_u), J_xi, rtol=1e-9, atol=1e-12)
    flat = np.array([800.0, 0.0, 0.0, 1.0, 0.0, 0.0])
    assert spec.jacobian_in_xi(flat, J_xi @ spec.jacobian_u(flat)) is None


def test_with_values_on_the_host_matches_the_traced_path():
    """``Spec.with_values(..., np)`` (the fit's result, on the host) sets the same values as the ``jnp`` path, as JAX arrays.

    Reference: the ``jnp`` path, which the compiled pieces trace. Covered: an
    RGB value, a grey one (one coordinate broadcast to R, G and B), the exponent
    (a scalar) and attenuation under a held sum (two coordinates expanded to c, l, q).
    """
    problem = importlib.import_module("diffshade.fit._problem")
    scene = _sphere(16)
    values, xi0, _ = problem.fitted_values([scene], ["kd", "ks", "n", "attenuation"], ["ks"], {})
    spec = problem.Spec(values, False, False)
    assert [v.size for v in values] == [3, 1, 1, 2]  # the held simplex: two free coordinates
    xi = xi0 + np.random.default_rng(5).uniform(0.01, 0.05, xi0.shape)
    traced = spec.with_values(scene.params, jax.numpy.asarray(xi), 0)
    host = spec.with_values(scene.params, xi, 0, np)
    t_leaves, t_def = jax.tree_util.tree_flatten(traced)
    h_leaves, h_def = jax.tree_util.tree_flatten(host)
    assert t_def == h_def
    for a, b in zip(t_leaves, h_leaves):
        assert isinstance(b, jax.Array) and b.dtype == a.dtype and b.shape == a.shape
        np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=1e-15, atol=0)
    m, light = host.materials[0], host.lights[0]
    np.testing.assert_allclose(np.asarray(m.ks), np.full(3, xi[3]), rtol=1e-15)
    assert float(m.n) == xi[4]
    def total(a):  # c + l + q, which the held simplex keeps at the start's
        return float(a.c + a.l + a.q)

    assert total(light.attenuation) == pytest.approx(total(scene.params.lights[0].attenuation), rel=1e-12)


def test_stall_rule_ends_a_fit_stuck_behind_rejected_steps():
    """``_loop._stalled``: three rejected steps after an accepted gain below ``STALL_GAIN`` end the fit; a larger gain does not."""
    loop_mod = importlib.import_module("diffshade.fit._loop")
    a, b = np.array([1.0, 2.0]), np.array([1.0, 2.0 + 1e-9])
    stuck = [a, b, b, b, b]  # one accepted step (a -> b), then three rejected ones

    def losses(gain):
        return [1.0] + [1.0 - gain] * 4

    assert loop_mod._stalled(stuck, losses(0.5 * loop_mod.STALL_GAIN), 1e-10)
    assert not loop_mod._stalled(stuck, losses(1e-6), 1e-10)  # it still gained 1e-6
    assert not loop_mod._stalled(stuck[:-1], losses(0.0)[:-1], 1e-10)  # only two rejections
    assert loop_mod._stalled(stuck, losses(1e-7), 1e-6)  # a looser rtol is used as given
    assert not loop_mod._stalled(stuck, losses(0.0), None)  # a solver without rtol


def test_high_exponent_from_a_true_start_at_n_5(sharp_target):
    """n = 200 from the true ka, kd, ks and n = 5, without the scan: LM itself must climb to n = 200.

    With ka, kd, ks at the truth the only error is the lobe's width, so the residual
    in n is large exactly where the highlight is and LM follows it; every value is
    asserted, because a fit that trades ks against n would move ks too.
    """
    scene, target = sharp_target
    start = _with_material(scene, ka=TRUTH["ka"], kd=TRUTH["kd"], ks=TRUTH["ks"], n=5.0)
    r = fit(start, target, ["ka", "kd", "ks", "n"], init="start")
    assert r.converged
    assert r.history[0]["params"]["n"] == pytest.approx(5.0, rel=1e-12)  # no scan moved the start
    for k, v in {**TRUTH, "n": 200.0}.items():
        assert _rel(r.params[k], v) < EXACT, k


def test_fifty_random_starts_reach_the_truth():
    """From 50 starts across the whole box, with ``init="start"`` (no scan), LM alone reaches the truth.

    Starts: ka, kd, ks uniform in (0.01, 0.99) per channel, n log-uniform in [1, 1000].
    ``init="start"`` because the exponent scan would solve ka, kd, ks exactly and make
    the start almost irrelevant. Threshold: at least 48 of 50 to 1e-6. With this seed
    49 arrive; the one that does not parks a channel of ka at its lower bound, where the
    sigmoid is saturated by a long first step and the restart does not bring it back (a
    local minimum of the bounded problem, not an error of the solver). One more is
    allowed for rounding that differs between machines' BLAS.
    """
    scene = _sphere(32)
    target = _render(scene)
    rng = np.random.default_rng(2026)
    reached = 0
    for _ in range(50):
        ka, kd, ks = rng.uniform(0.01, 0.99, (3, 3))
        n = float(np.exp(rng.uniform(0.0, np.log(1000.0))))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a start on the far side may end unconverged: it counts as a miss
            r = fit(_with_material(scene, ka=ka, kd=kd, ks=ks, n=n), target, ["ka", "kd", "ks", "n"], init="start")
        reached += all(_rel(r.params[k], v) < EXACT for k, v in TRUTH.items())
    assert reached >= 48


def test_noisy_targets_have_calibrated_standard_errors():
    """Over 100 seeded noise draws the truth lies within 2 stderr in >= 90% of fits, per coordinate.

    For Gaussian noise and a locally linear model the coverage of +- 2 stderr is 95.4%;
    with 100 draws its binomial spread is 2.1 points, so 90% is 2.6 sigma below.
    """
    scene = _sphere(32)
    clean = _render(scene)
    covered = np.asarray(ds.prepare(scene).gbuffer.hit)
    sigma = 0.02 * float(np.mean(clean[covered]))
    start = _with_material(scene, ka=0.6, kd=0.4, ks=0.3, n=30.0)
    rng = np.random.default_rng(7)
    names = ["ka", "kd", "ks", "n"]
    Z, sigmas = [], []
    for _ in range(100):
        noisy = clean + rng.normal(0.0, sigma, clean.shape) * covered[..., None]
        # the error bars at the optimum are the subject, not the start: from this near start LM
        # needs no exponent scan (the scan's own tests: fifty random starts, a high exponent from a low start)
        r = fit(start, noisy, names, mask=covered, allow_negative=True, init="start")
        assert r.converged
        sigmas.append(r.sigma)
        Z.append(np.concatenate([np.atleast_1d((r.params[k] - TRUTH[k]) / r.stderr[k]) for k in names]))
    Z = np.array(Z)  # (draws, 10 coordinates): ka rgb, kd rgb, ks rgb, n
    assert Z.shape == (100, 10)
    assert np.all(np.mean(np.abs(Z) <= 2.0, axis=0) >= 0.90)
    # the z-scores have unit spread (a calibrated error bar): the sample std of 100 normal
    # draws has a standard error of 1/sqrt(200) = 0.07, so 0.25 is 3.5 of them
    assert np.all(np.abs(np.std(Z, axis=0) - 1.0) < 0.25)
    # the residual noise estimate recovers the noise level (sampling error ~1/sqrt(2 m), m ~ 1e3)
    assert np.median(sigmas) == pytest.approx(sigma, rel=0.03)


def test_standard_errors_match_a_finite_difference_covariance():
    """stderr = sqrt(diag(s^2 (J^T J)^-1)) with J from central differences of rendered images."""
    scene = _sphere(32)
    clean = _render(scene)
    covered = np.asarray(ds.prepare(scene).gbuffer.hit)
    rng = np.random.default_rng(1)
    noisy = clean + rng.normal(0.0, 0.01, clean.shape) * covered[..., None]
    r = fit(scene, noisy, ["kd", "n"], mask=covered, allow_negative=True)
    kd, n = np.asarray(r.params["kd"]), r.params["n"]

    def image(x):
        s = _with_material(scene, ka=TRUTH["ka"], kd=x[:3], ks=TRUTH["ks"], n=x[3])
        return _render(s)[covered].reshape(-1)

    x0, h = np.concatenate([kd, [n]]), 1e-6
    J = np.stack([(image(x0 + h * e) - image(x0 - h * e)) / (2 * h) for e in np.eye(4)], axis=1)
    resid = image(x0) - noisy[covered].reshape(-1)
    s2 = resid @ resid / (resid.size - 4)
    ref = np.sqrt(np.diag(s2 * np.linalg.inv(J.T @ J)))
    # central differences in float64 at h = 1e-6: ~1e-8 relative in J, so 1e-5 on the errors
    np.testing.assert_allclose(r.stderr["kd"], ref[:3], rtol=1e-5)
    assert r.stderr["n"] == pytest.approx(ref[3], rel=1e-5)
    corr = r.correlation
    assert corr.shape == (4, 4) and np.allclose(np.diag(corr), 1.0) and np.allclose(corr, corr.T)


@pytest.mark.parametrize("solver", ["gauss_newton", "dogleg", "bfgs", "object"])
def test_other_solvers(sphere_target, solver):
    scene, target = sphere_target
    start = _with_material(scene, ka=TRUTH["ka"], kd=0.4, ks=0.2, n=20.0)
    if solver == "object":
        solver = optx.LevenbergMarquardt(rtol=1e-10, atol=1e-12)  # optimistix's own QR solve
    r = fit(start, target, ["kd", "ks", "n"], solver=solver, grey=("ks",))
    assert r.converged
    assert _rel(r.params["kd"], TRUTH["kd"]) < EXACT
    assert isinstance(r.params["ks"], float) and _rel(r.params["ks"], 0.4) < EXACT
    assert _rel(r.params["n"], 50.0) < EXACT


def test_float32_recovers_to_its_precision(sphere_target):
    scene, target = sphere_target
    start = _with_material(scene, ka=TRUTH["ka"], kd=0.4, ks=0.2, n=20.0)
    r = fit(start, target, ["kd", "ks", "n"], dtype="float32")
    # float32 rounding of the image (~6e-8) over the residuals' conditioning: ~1e-5 on n
    assert _rel(r.params["kd"], TRUTH["kd"]) < 1e-4
    assert _rel(r.params["n"], 50.0) < 1e-4


def test_attenuation_alone_and_with_kd():
    scene = ds.scenes.builtin("floor", width=48, height=48)
    target = _render(scene)
    light = scene.lights[0]
    start = scene.with_params(
        scene.params._replace(lights=(ds.PointLight(light.position, light.intensity, ds.Attenuation(0.6, 0.1, 0.3)),))
    )
    truth = np.array([0.2, 0.5, 0.3])
    r = fit(start, target, ["attenuation"])
    assert not r.conventions
    assert _rel(r.params["attenuation"], truth) < EXACT
    # with kd the scale is held: c + l + q = 1.0 at the start, which is also the truth's sum
    start2 = _with_material(start, kd=0.3, ka=0.6)
    r2 = fit(start2, target, ["attenuation", "kd"])
    assert r2.conventions and "c + l + q" in r2.conventions[0]
    assert _rel(r2.params["attenuation"], truth) < EXACT
    assert _rel(r2.params["kd"], 0.6) < EXACT
    # a start of another sum: the shape c:l:q comes back and kd absorbs the scale 1/2
    start3 = scene.with_params(
        scene.params._replace(lights=(ds.PointLight(light.position, light.intensity, ds.Attenuation(1.0, 0.6, 0.4)),))
    )
    r3 = fit(_with_material(start3, kd=0.3, ka=0.6), target, ["attenuation", "kd"], bounds={"kd": (0, 2)})
    assert _rel(r3.params["attenuation"], 2.0 * truth) < EXACT
    assert _rel(r3.params["kd"], 1.2) < EXACT


def test_light_intensities():
    scene = _sphere()
    target = _render(scene)
    light = scene.lights[0]
    start = scene.with_params(
        scene.params._replace(lights=(ds.PointLight(light.position, 10.0),), ambient=ds.AmbientLight(0.2))
    )
    r = fit(start, target, ["intensity", "ambient.intensity"], grey=("intensity",))
    assert _rel(r.params["intensity"], 40.0) < EXACT
    assert _rel(r.params["ambient.intensity"], 0.05) < EXACT


def test_several_materials_by_id():
    scene = ds.scenes.builtin("three_lights", width=40, height=40)
    target = _render(scene)
    start = _with_material(_with_material(scene, 0, ka=0.5, kd=0.5, ks=0.5, n=40.0), 1, kd=0.2, ka=0.5)
    r = fit(start, target, ["sphere.ka", "sphere.kd", "floor.kd"])
    assert _rel(r.params["sphere.kd"], [0.15, 0.35, 0.8]) < EXACT
    assert _rel(r.params["sphere.ka"], [0.2, 0.4, 0.9]) < EXACT
    assert _rel(r.params["floor.kd"], 0.5) < EXACT
    with pytest.raises(ValueError, match="ambiguous.*sphere.*floor"):
        fit(start, target, ["kd"])


def test_two_targets_share_the_parameters():
    """One material under two lights: two images, one fit, tighter errors than either alone."""
    base = _sphere(32)
    scenes = [
        base,
        ds.Scene(base.camera, base.shapes, [ds.PointLight((-4.0, 1.0, 3.0), 30.0)], base.ambient),
    ]
    targets = [_render(s) for s in scenes]
    rng = np.random.default_rng(3)
    covered = np.asarray(ds.prepare(base).gbuffer.hit)[..., None]
    # noise 2e-3 on covered pixels only: the darkest (ambient 0.05 x ka_b = 0.01) stay > 0
    noisy = [t + rng.normal(0, 0.002, t.shape) * covered for t in targets]
    starts = [_with_material(s, ka=TRUTH["ka"], kd=0.4, ks=0.2, n=20.0) for s in scenes]
    exact = fit(starts, targets, ["kd", "ks", "n"])
    assert _rel(exact.params["n"], 50.0) < EXACT and _rel(exact.params["kd"], TRUTH["kd"]) < EXACT
    both = fit(starts, noisy, ["kd", "ks", "n"])
    one = fit(starts[0], noisy[0], ["kd", "ks", "n"])
    assert np.all(np.asarray(both.stderr["kd"]) < np.asarray(one.stderr["kd"]))
    with pytest.raises(ValueError, match="2 scenes and 1 targets"):
        fit(starts, targets[:1], ["kd"])


def test_huber_resists_outliers(sphere_target):
    scene, target = sphere_target
    covered = np.asarray(ds.prepare(scene).gbuffer.hit)
    rng = np.random.default_rng(5)
    bad = target.copy()
    pix = np.argwhere(covered)
    hot = pix[rng.choice(len(pix), size=len(pix) // 50, replace=False)]
    bad[hot[:, 0], hot[:, 1]] += 2.0  # 2% hot pixels
    start = _with_material(scene, ka=TRUTH["ka"], kd=0.4, ks=TRUTH["ks"], n=50.0)
    l2 = fit(start, bad, ["kd"])
    hub = fit(start, bad, ["kd"], loss="huber", huber_delta=0.01)
    # Huber's influence is bounded (delta per outlier), l2's grows with the outlier
    assert _rel(hub.params["kd"], TRUTH["kd"]) < 0.2 * _rel(l2.params["kd"], TRUTH["kd"])
    assert _rel(hub.params["kd"], TRUTH["kd"]) < 1e-2


def test_start_on_a_boundary_warns_and_still_converges(sphere_target):
    scene, target = sphere_target
    start = _with_material(scene, ka=TRUTH["ka"], kd=TRUTH["kd"], ks=0.0, n=50.0)
    with pytest.warns(UserWarning, match="ks starts at .* on or outside its range"):
        r = fit(start, target, ["ks"])
    assert _rel(r.params["ks"], TRUTH["ks"]) < EXACT


# --------------------------------------------------------------------------- degenerate problems


def _no_nan(r):
    for d in (r.params, r.stderr):
        for v in d.values():
            assert not np.any(np.isnan(v))
    assert not np.any(np.isnan(r.correlation))


def test_kd_with_intensity_only_their_product():
    scene = ds.scenes.builtin("diffuse", width=32, height=32)
    target = _render(scene)
    start = _with_material(scene, kd=0.5, ka=0.5)
    with pytest.warns(UserWarning, match="kd and intensity: only their product is determined"):
        r = fit(start, target, ["kd", "intensity"])
    assert not r.identifiable
    _no_nan(r)
    assert np.all(np.isinf(r.stderr["kd"])) and np.all(np.isinf(r.stderr["intensity"]))
    # what the images do determine, the product, is right
    np.testing.assert_allclose(r.params["kd"] * r.params["intensity"], [0.8, 0.5, 0.3], rtol=1e-6)


def test_ka_without_ambient_light():
    scene = ds.scenes.builtin("diffuse", width=32, height=32)
    target = _render(scene)
    with pytest.warns(UserWarning, match="ka does not change the fitted pixels .*ambient"):
        r = fit(_with_material(scene, kd=0.5, ka=0.5), target, ["ka", "kd"])
    _no_nan(r)
    assert np.all(np.isinf(r.stderr["ka"])) and np.all(np.isfinite(r.stderr["kd"]))
    assert _rel(r.params["kd"], [0.8, 0.5, 0.3]) < EXACT


def test_ks_with_the_highlight_out_of_view(sphere_target):
    """Fit only pixels whose mirror direction points away from the eye: the classic lobe is exactly 0 there."""
    scene, target = sphere_target
    g = ds.prepare(scene).gbuffer
    p, nrm, v = (np.asarray(x) for x in (g.position, g.shading_normal, g.view_dir))
    light = np.asarray(scene.lights[0].position)
    to_l = light - p
    to_l /= np.linalg.norm(to_l, axis=-1, keepdims=True) + 1e-30
    refl = 2 * np.sum(nrm * to_l, -1, keepdims=True) * nrm - to_l
    mask = np.asarray(g.hit) & (np.sum(refl * v, -1) < -0.05)
    assert mask.sum() > 100
    start = _with_material(scene, ka=TRUTH["ka"], kd=0.5, ks=0.2, n=50.0)
    with pytest.warns(UserWarning, match="ks does not change the fitted pixels .*highlight"):
        r = fit(start, target, ["kd", "ks"], mask=mask)
    _no_nan(r)
    assert np.all(np.isinf(r.stderr["ks"]))
    assert _rel(r.params["kd"], TRUTH["kd"]) < EXACT


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda t: np.zeros_like(t), "all zero"),
        (lambda t: np.where(np.arange(t.size).reshape(t.shape) == 7, np.nan, t), "non-finite"),
        (lambda t: t[:-1], "48 x 47 pixels but the scene's camera renders 48 x 48"),
        (lambda t: t - 1.0, "negative values .*allow_negative=True"),
        (lambda t: t[..., 0], r"\(H, W, 3\) image"),
    ],
)
def test_bad_targets(sphere_target, make, match):
    scene, target = sphere_target
    with pytest.raises(ValueError, match=match):
        fit(scene, make(target), ["kd"])


def test_bad_arguments(sphere_target):
    scene, target = sphere_target
    with pytest.raises(ValueError, match="unknown parameter 'kx'"):
        fit(scene, target, ["kx"])
    with pytest.raises(ValueError, match="names no shape"):
        fit(scene, target, ["wall.kd"])
    with pytest.raises(ValueError, match="grey names 'ks'"):
        fit(scene, target, ["kd"], grey=("ks",))
    with pytest.raises(ValueError, match="weights must be"):
        fit(scene, target, ["kd"], weights=np.ones((3, 3)))
    with pytest.raises(ValueError, match="lower < upper"):
        fit(scene, target, ["kd"], bounds={"kd": (1, 0)})
    with pytest.raises(ValueError, match="unknown solver"):
        fit(scene, target, ["kd"], solver="adam")
    with pytest.raises(ValueError, match="no attenuation"):
        fit(ds.scenes.builtin("diffuse", width=8, height=8), np.ones((8, 8, 3)), ["attenuation"])
    with pytest.raises(ValueError, match="mask selects no pixel"):
        fit(scene, target, ["kd"], mask=np.zeros((48, 48), bool))


def test_progress_is_called_every_step(sphere_target):
    scene, target = sphere_target
    seen = []
    start = _with_material(scene, ka=TRUTH["ka"], kd=0.4, ks=TRUTH["ks"], n=50.0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        r = fit(start, target, ["kd"], progress=lambda k, loss, p: seen.append((k, loss, p["kd"])))
    assert [s[0] for s in seen] == list(range(1, r.iterations + 1))
    assert seen[-1][1] == pytest.approx(r.history[-1]["loss"], rel=1e-9, abs=1e-30)


def test_scene_with_material_and_light():
    scene = ds.scenes.builtin("three_lights", width=16, height=16)
    red = ds.Phong(kd=(0.9, 0.1, 0.1))
    s2 = scene.with_material("floor", red)
    np.testing.assert_array_equal(np.asarray(s2.shapes[1].material.kd), [0.9, 0.1, 0.1])
    np.testing.assert_array_equal(np.asarray(s2.shapes[0].material.kd), np.asarray(scene.shapes[0].material.kd))
    s3 = scene.with_light(1, ds.DirectionalLight((0, -1, 0), 2.0))
    assert float(s3.lights[1].intensity[0]) == 2.0 and s3.lights[0] is scene.lights[0]
    with pytest.raises(ValueError, match="no shape named 'wall'"):
        scene.with_material("wall", red)
    with pytest.raises(ValueError, match="out of range"):
        scene.with_light(5, ds.DirectionalLight())
    with pytest.raises(TypeError, match="local light"):
        scene.with_light(0, ds.AmbientLight(0.1))


def test_attenuation_shape_from_the_inverse_square_default():
    """A fall-off off the scan's grid (0.13 : 0.61 : 0.26), fitted with kd from c = l = 0, q = 1.

    Without the shape scan LM slides into a corner of the simplex (l -> S), where the
    softmax map has no gradient; kd, which carries the scale, is unbounded above.
    """
    scene = ds.scenes.builtin("floor", width=48, height=48)
    light = scene.lights[0]
    truth = scene.with_light(0, ds.PointLight(light.position, light.intensity, ds.Attenuation(0.13, 0.61, 0.26)))
    target = _render(truth)
    start = scene.with_light(0, ds.PointLight(light.position, light.intensity)).with_material(0, ds.Phong(kd=0.3, ka=0.3))
    with pytest.warns(UserWarning, match="attenuation starts at"):  # c = l = 0 lie on the range's edge
        r = fit(start, target, ["attenuation", "kd"])
    assert r.converged
    assert any("kd: not bounded above" in c for c in r.conventions)
    assert _rel(r.params["attenuation"], [0.13, 0.61, 0.26]) < EXACT
    assert _rel(r.params["kd"], 0.6) < EXACT


def test_a_non_finite_step_ends_the_fit_at_the_last_finite_iterate():
    """Undamped Gauss-Newton from (1, 1, 1) without the scan steps into NaN: no NaN comes out."""
    scene = ds.scenes.builtin("floor", width=48, height=48)
    light = scene.lights[0]
    target = _render(scene.with_light(0, ds.PointLight(light.position, light.intensity, ds.Attenuation(0.13, 0.61, 0.26))))
    start = scene.with_light(0, ds.PointLight(light.position, light.intensity, ds.Attenuation(1.0, 1.0, 1.0)))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        r = fit(start.with_material(0, ds.Phong(kd=0.3, ka=0.3)), target, ["attenuation", "kd"], solver="gauss_newton", init="start")
    messages = " | ".join(str(w.message) for w in caught)
    assert "non-finite values at step" in messages and "did not converge" in messages
    assert not r.converged
    _no_nan(r)
    assert np.isfinite(r.loss) and len(r.history) == r.iterations + 1


# --------------------------------------------------------------------------- maps and the compile cache


@pytest.mark.parametrize(
    "fmap, u",
    [
        (Sigmoid(0.0, 2.0), np.array([-3.0, 0.1, 4.0])),
        (Softplus(1.0), np.array([-5.0, 0.0, 30.0])),
        (ScaledSimplex(1.5), np.array([0.3, -1.2])),
    ],
)
def test_maps_invert_and_differentiate(fmap, u):
    """forward o inverse = id, the Jacobian against float64 central differences, report against forward."""
    xi = np.asarray(fmap.forward(u, np))
    np.testing.assert_allclose(fmap.inverse(xi), u, rtol=1e-9, atol=1e-9)
    h = 1e-6
    fd = np.stack([(np.asarray(fmap.forward(u + h * e, np)) - np.asarray(fmap.forward(u - h * e, np))) / (2 * h) for e in np.eye(u.size)], axis=1)
    # central differences at h = 1e-6 on O(1) values: ~1e-10 truncation and rounding
    np.testing.assert_allclose(fmap.jacobian(u), fd, rtol=1e-6, atol=1e-9)
    L, off = fmap.report(u.size)
    np.testing.assert_allclose(L @ xi + off, np.asarray(fmap.expand(xi, np)), rtol=1e-12)
    lo, hi = fmap.range
    full = L @ xi + off
    assert np.all(full > lo) and np.all(full < hi)
    assert not fmap.saturated(u).any()


def test_map_saturation_and_interior():
    sig, soft, simplex = Sigmoid(0.0, 1.0), Softplus(0.0), ScaledSimplex(1.0)
    # sigmoid'(40) = e^-40 ~ 4e-18, below the 1e-8 threshold; softplus' slope is the sigmoid
    np.testing.assert_array_equal(sig.saturated(np.array([40.0, -40.0, 3.0])), [True, True, False])
    np.testing.assert_array_equal(soft.saturated(np.array([-40.0, 40.0])), [True, False])
    # one vanishing part of the simplex freezes all its coordinates
    np.testing.assert_array_equal(simplex.saturated(np.array([0.0, 40.0])), [True, True])
    # starts on a bound move EDGE (1e-3) of the range inside
    np.testing.assert_allclose(sig.interior(np.array([0.0, 0.5, 1.0])), [1e-3, 0.5, 1.0 - 1e-3])
    np.testing.assert_allclose(soft.interior(np.array([0.0, 2.0])), [2e-3, 2.0])
    inside = simplex.interior(np.array([0.0, 1.0]))  # c = 0, l = 1 leaves q = 0
    # c is lifted to EDGE, then (c, l) shrunk until q = S - c - l is EDGE of the sum
    np.testing.assert_allclose(inside, np.array([1e-3, 1.0]) * (1.0 - 1e-3) / 1.001, rtol=1e-12)
    assert 1.0 - inside.sum() == pytest.approx(1e-3, rel=1e-9)
    with pytest.raises(ValueError, match="finite lo < hi"):
        Sigmoid(1.0, 1.0)
    with pytest.raises(ValueError, match="total > 0"):
        ScaledSimplex(0.0)


def test_compilation_cache_switch(tmp_path, monkeypatch):
    """On by default under $XDG_CACHE_HOME/diffshade/jax, off with DIFFSHADE_JAX_CACHE=0, a user's folder kept."""
    saved = {k: getattr(jax.config, k) for k in ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")}
    try:
        for env, user_dir, expected in [
            ({"XDG_CACHE_HOME": str(tmp_path)}, None, str(tmp_path / "diffshade" / "jax")),
            ({"XDG_CACHE_HOME": str(tmp_path), "DIFFSHADE_JAX_CACHE": "0"}, None, None),
            ({"DIFFSHADE_JAX_CACHE": str(tmp_path / "mine")}, None, str(tmp_path / "mine")),
            ({"XDG_CACHE_HOME": str(tmp_path)}, str(tmp_path / "user"), str(tmp_path / "user")),
        ]:
            monkeypatch.delenv("DIFFSHADE_JAX_CACHE", raising=False)
            for k, v in env.items():
                monkeypatch.setenv(k, v)
            monkeypatch.setattr(_xla, "_cache", {"checked": False, "dir": None})
            jax.config.update("jax_compilation_cache_dir", user_dir)
            jax.config.update("jax_persistent_cache_min_compile_time_secs", 1.0)
            assert _xla.enable_compilation_cache() == expected
            assert jax.config.jax_compilation_cache_dir == expected
            # diffshade lowers JAX's 1 s threshold only in a folder it set itself
            own = expected is not None and user_dir is None
            assert jax.config.jax_persistent_cache_min_compile_time_secs == (0.0 if own else 1.0)
            if own:
                assert (tmp_path / expected).is_dir()
    finally:
        for k, v in saved.items():
            jax.config.update(k, v)


def test_compilation_cache_folder_that_cannot_be_made_warns(tmp_path, monkeypatch):
    """A cache folder that cannot be created (under a file, here) is a warning naming it, and no cache; not silence."""
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    saved = jax.config.jax_compilation_cache_dir
    try:
        jax.config.update("jax_compilation_cache_dir", None)
        monkeypatch.setenv("DIFFSHADE_JAX_CACHE", str(blocker / "jax"))
        monkeypatch.setattr(_xla, "_cache", {"checked": False, "dir": None})
        with pytest.warns(UserWarning, match="cannot create the compilation cache folder .*a_file"):
            assert _xla.enable_compilation_cache() is None
        assert jax.config.jax_compilation_cache_dir is None
    finally:
        jax.config.update("jax_compilation_cache_dir", saved)


def test_exported_pieces_are_read_back_and_agree(tmp_path, monkeypatch):
    """The fit's pieces kept as ``jax.export`` programs: a later fit reads them (no export, no trace) and agrees.

    Reference: the same fit with the disk copies off (every piece traced and
    jitted). Exported and jitted programs are the same StableHLO, so the values
    agree to rounding (1e-9 relative; the fit itself is 1e-6 from the truth).
    A damaged file is exported again; a piece that cannot be exported is traced,
    and later fits do not try again; a solver known only by a function's name
    gets no key (two different functions would share it).
    """
    pieces = importlib.import_module("diffshade.fit._compile")  # by name: the function ds.fit shadows the package
    folder = tmp_path / "jax"
    monkeypatch.setattr(pieces, "enable_compilation_cache", lambda: str(folder))
    exports = []
    real_export = jax.export.export
    monkeypatch.setattr(jax.export, "export", lambda *a, **k: exports.append(1) or real_export(*a, **k))
    scene = _sphere(32)
    target = _render(scene)
    start = _with_material(scene, ka=0.5, kd=0.5, ks=0.1, n=5.0)

    def run():
        monkeypatch.setattr(pieces, "_CACHE", {})  # a fresh process's in-memory cache
        return fit(start, target, ["ka", "kd", "ks", "n"])

    monkeypatch.setitem(pieces._state, "flatbuffers", False)
    plain = run()
    assert not exports and not folder.exists()
    monkeypatch.setitem(pieces._state, "flatbuffers", None)
    written = run()
    # a small fit scans with the solver's own step: two pieces (a large one adds the scan's Jacobian)
    files = sorted(p.name.split("-")[0] for p in (folder / "exported").iterdir())
    assert files == ["first", "step"] and len(exports) == 2
    read = run()
    assert len(exports) == 2  # both read back
    step_file = next((folder / "exported").glob("step-*.bin"))
    step_file.write_bytes(b"not a program")
    again = run()
    assert len(exports) == 3 and step_file.stat().st_size > 100

    def refuse(*args, **kwargs):  # as for a program with a host callback
        exports.append(1)
        raise RuntimeError("this program cannot be exported")

    monkeypatch.setattr(jax.export, "export", refuse)
    monkeypatch.setattr(pieces, "enable_compilation_cache", lambda: str(tmp_path / "other"))
    traced = run()
    assert len(exports) == 5 and len(list((tmp_path / "other" / "exported").glob("*.none"))) == 2
    retraced = run()
    assert len(exports) == 5  # the refusal is remembered
    for r in (written, read, again, traced, retraced):
        assert r.converged and r.iterations == plain.iterations
        for k, v in plain.params.items():
            assert _rel(r.params[k], v) < 1e-9, k
    for k, v in TRUTH.items():
        assert _rel(read.params[k], v) < EXACT, k
    leaves, treedef = jax.tree_util.tree_flatten((np.zeros(2),))
    lm = optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8)
    assert pieces._disk_key("step", lm, treedef, leaves) is not None
    assert pieces._disk_key("step", optx.LevenbergMarquardt(rtol=1e-8, atol=1e-8, norm=lambda x: 0.0), treedef, leaves) is None


def test_compiler_options_reach_the_pieces_and_an_unknown_one_falls_back(monkeypatch):
    """``_compile.COMPILER_OPTIONS`` (XLA's classic CPU emitters) on every piece; a JAX that lacks an option compiles with its defaults.

    Reference: the same fit with the options emptied (XLA's defaults); the two
    compilers are to agree to rounding (1e-9 relative, the fit itself being
    1e-6 from the truth), in the same number of steps. The options are seen by
    ``Lowered.compile``; an option this XLA does not know is dropped once, and
    every later piece compiles without it.
    """
    pieces = importlib.import_module("diffshade.fit._compile")
    monkeypatch.setattr(pieces, "enable_compilation_cache", lambda: None)  # trace and compile every piece here
    scene = _sphere(32)
    target = _render(scene)
    start = _with_material(scene, ka=0.5, kd=0.5, ks=0.1, n=5.0)
    seen = []
    real = jax.stages.Lowered.compile
    monkeypatch.setattr(jax.stages.Lowered, "compile", lambda self, options=None, **k: seen.append(options) or real(self, options, **k))

    def run(options):
        monkeypatch.setattr(pieces, "_CACHE", {})
        monkeypatch.setattr(pieces, "COMPILER_OPTIONS", options)
        seen.clear()
        return fit(start, target, ["ka", "kd", "ks", "n"])

    classic = run({"xla_cpu_use_fusion_emitters": False})
    assert seen and all(o == {"xla_cpu_use_fusion_emitters": False} for o in seen)
    defaults = run({})
    assert seen and all(not o for o in seen)
    monkeypatch.setitem(pieces._state, "options_known", True)
    unknown = run({"xla_an_option_no_xla_has": True})
    assert seen[0] == {"xla_an_option_no_xla_has": True} and all(not o for o in seen[1:]) and len(seen) >= 3
    assert pieces._state["options_known"] is False
    for r in (classic, unknown):
        assert r.converged and r.iterations == defaults.iterations
        for k, v in defaults.params.items():
            assert _rel(r.params[k], v) < 1e-9, k
    for k, v in TRUTH.items():
        assert _rel(classic.params[k], v) < EXACT, k
