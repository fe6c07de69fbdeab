"""diffshade's Mitsuba plugins (``phong`` BSDF, ``attenuated_point`` emitter) against independent references.

References: the Phong closed forms written out again in numpy (float64, from the
float32-rounded inputs Mitsuba sees), Gauss-Legendre quadrature over the sphere,
Monte Carlo standard errors, Mitsuba's own chi^2 sampling test
(``mitsuba.chi2``), Mitsuba's ``diffuse`` and ``point`` plugins, and per-pixel
closed-form images from camera rays cast here in numpy (DESIGN.md's camera
convention) and intersected with the unit sphere analytically.

Renders use a ``stratified`` sampler with one unjittered sample per pixel: that
sample is the pixel centre, and with one delta light and the ``direct``
integrator the image is then deterministic, so renders are compared with the
closed form to float32 rounding instead of to Monte Carlo noise.
"""

from __future__ import annotations

import drjit as dr
import mitsuba as mi
import numpy as np
import pytest

from diffshade._numerics import MIN_LIGHT_DISTANCE
from diffshade.mitsuba._plugins import PLUGIN_VARIANTS, register

FORMS = ("classic", "modified", "blinn")
# Mitsuba wraps an exception raised in a plugin's constructor in a RuntimeError
# that carries the original message; a ValueError comes straight from Python code.
PLUGIN_ERRORS = (RuntimeError, ValueError)


@pytest.fixture(scope="module", autouse=True)
def _restore_variant():
    """The caller's Mitsuba variant, restored once after this file.

    The fixtures below set the variant a test needs and leave it set: each switch
    into a JIT variant makes Mitsuba re-import its AD integrators (7 ``drjit.syntax``
    transformations and ~0.1 s), so switching back after every test would double
    the switches for nothing.
    """
    previous = mi.variant()
    yield
    if previous is not None:
        mi.set_variant(previous)


@pytest.fixture(params=PLUGIN_VARIANTS)
def variant(request):
    """Each of diffshade's Mitsuba variants, set, with the plugins registered."""
    register(request.param)
    mi.set_variant(request.param)
    return request.param


@pytest.fixture
def llvm():
    register("llvm_ad_rgb")
    mi.set_variant("llvm_ad_rgb")
    return mi


# --- numpy references ---------------------------------------------------------


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def f32(x):
    """What Mitsuba's single-precision variants see: ``x`` rounded to float32, back in float64."""
    return np.asarray(x, dtype=np.float32).astype(np.float64)


def phong_reference(form, kd, ks, n, wi, wo):
    """BRDF x cos(theta_o) in the local frame, written out from the formulas in the task (float64).

    Returns (value (N, 3), lobe sensitivity (N,)): the second is
    |d value / d cos(alpha)| / 1, used to size the float32 tolerance.
    """
    kd, ks = np.broadcast_to(kd, 3), np.broadcast_to(ks, 3)
    cos_i, cos_o = wi[:, 2], wo[:, 2]
    up = (cos_i > 0) & (cos_o > 0)
    if form == "blinn":
        h = wi + wo
        h = h / np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-300)
        cos_a = np.maximum(h[:, 2], 0.0)
    else:
        r = wo * np.array([-1.0, -1.0, 1.0])  # mirror of the light direction about the normal
        cos_a = np.maximum(np.sum(r * wi, axis=1), 0.0)
    lobe = cos_a**n
    dlobe = n * cos_a ** (n - 1)
    if form == "modified":
        scale = (n + 2) / (2 * np.pi) * cos_o
    else:
        scale = np.full_like(cos_o, 1 / np.pi)
    value = kd[None] / np.pi * cos_o[:, None] + ks[None] * (scale * lobe)[:, None]
    sens = np.max(ks) * np.abs(scale) * dlobe
    return np.where(up[:, None], value, 0.0), np.where(up, sens, 0.0)


def sphere_frame(axis, n_t, n_phi):
    """Directions and weights of a product rule on the sphere with its pole at ``axis``.

    Gauss-Legendre in t = cos(angle to the axis) (nodes cluster at the pole, where
    a narrow lobe lives) times the trapezoid rule in phi (exact for the periodic
    direction). Returns (w (n_t n_phi, 3), weights summing to 4 pi).
    """
    axis = unit(axis)
    helper = np.array([1.0, 0.0, 0.0]) if abs(axis[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    t1 = unit(np.cross(axis, helper))
    t2 = np.cross(axis, t1)
    t, wt = np.polynomial.legendre.leggauss(n_t)
    phi = 2 * np.pi * (np.arange(n_phi) + 0.5) / n_phi
    T, P = np.meshgrid(t, phi, indexing="ij")
    s = np.sqrt(1 - T**2)
    w = (s * np.cos(P))[..., None] * t1 + (s * np.sin(P))[..., None] * t2 + T[..., None] * axis
    weights = (wt[:, None] * np.full(n_phi, 2 * np.pi / n_phi)[None]).reshape(-1)
    return w.reshape(-1, 3), weights


def p_specular(kd, ks):
    md, ms = np.mean(kd), np.mean(ks)
    return 0.0 if md + ms == 0 else ms / (md + ms)


_MASS_BELOW: dict = {}


def lobe_mass_below(form, n, wi, n_t, n_phi):
    """Probability that the specular lobe, as the task defines it, draws a direction below the surface.

    Memoised: the pdf and the sampling tests need the same fine quadrature of the same lobe.

    classic / modified: density (n+1)/(2 pi) max(0, R_i . w)^n about R_i = mirror(wi),
    integrated over w.z < 0. blinn: H with density (n+1)/(2 pi) (H.z)^n, and the
    probability that wo = 2 (wi.H) H - wi has wo.z <= 0.
    """
    key = (form, float(n), np.asarray(wi, dtype=np.float64).tobytes(), n_t, n_phi)
    if key not in _MASS_BELOW:
        _MASS_BELOW[key] = _lobe_mass_below(form, n, wi, n_t, n_phi)
    return _MASS_BELOW[key]


def _lobe_mass_below(form, n, wi, n_t, n_phi):
    if form == "blinn":
        h, wts = sphere_frame([0.0, 0.0, 1.0], n_t, n_phi)
        dens = (n + 1) / (2 * np.pi) * np.maximum(h[:, 2], 0.0) ** n
        wo = 2 * (h @ wi)[:, None] * h - wi
        return float(np.sum(wts * dens * (wo[:, 2] <= 0)))
    r = wi * np.array([-1.0, -1.0, 1.0])
    w, wts = sphere_frame(r, n_t, n_phi)
    dens = (n + 1) / (2 * np.pi) * np.maximum(w @ r, 0.0) ** n
    return float(np.sum(wts * dens * (w[:, 2] < 0)))


# --- calling the plugins --------------------------------------------------------


def make_phong(form="classic", kd=0.5, ks=0.2, n=30.0, **extra):
    return mi.load_dict(
        {
            "type": "phong",
            "form": form,
            "diffuse_reflectance": {"type": "rgb", "value": list(np.broadcast_to(kd, 3).astype(float))},
            "specular_reflectance": {"type": "rgb", "value": list(np.broadcast_to(ks, 3).astype(float))},
            "exponent": float(n),
            **extra,
        }
    )


def _si(wi):
    si = dr.zeros(mi.SurfaceInteraction3f, len(wi))
    si.wi = mi.Vector3f(*(wi[:, k] for k in range(3)))
    return si


def bsdf_eval_pdf(bsdf, wi, wo):
    """``(eval (N, 3), pdf (N,))`` of a Mitsuba BSDF at N local direction pairs (numpy, float64)."""
    ctx = mi.BSDFContext()
    if mi.variant().startswith("scalar"):
        vals, pdfs = [], []
        for a, b in zip(wi, wo):
            si = mi.SurfaceInteraction3f()
            si.wi = mi.Vector3f(*map(float, a))
            v, p = bsdf.eval_pdf(ctx, si, mi.Vector3f(*map(float, b)))
            vals.append(np.array(v, dtype=np.float64))
            pdfs.append(float(p))
        return np.array(vals), np.array(pdfs)
    v, p = bsdf.eval_pdf(ctx, _si(wi), mi.Vector3f(*(wo[:, k] for k in range(3))))
    return np.array(v, dtype=np.float64).T.reshape(-1, 3), np.array(p, dtype=np.float64).reshape(-1)


def random_pairs(rng, wi_count, n):
    """Direction pairs: wi mostly above the surface, wo half uniform and half near the mirror lobe."""
    wi = unit(rng.normal(size=(wi_count, 3)))
    # Three quarters forced above the surface; the rest (about half of them below) must give 0.
    wi[: 3 * wi_count // 4, 2] = np.abs(wi[: 3 * wi_count // 4, 2])
    wo = unit(rng.normal(size=(wi_count, 3)))
    near = np.arange(wi_count) % 2 == 0
    mirror = wi * np.array([-1.0, -1.0, 1.0])
    # Perturbations of ~1/sqrt(n) rad reach the whole width of the cos^n lobe.
    wo[near] = unit(mirror[near] + rng.normal(size=(near.sum(), 3)) / np.sqrt(n))
    return f32(wi), f32(wo)


# --- 1. eval against the closed forms ----------------------------------------


@pytest.mark.parametrize("form", FORMS)
def test_eval_matches_the_closed_forms(variant, form):
    rng = np.random.default_rng(FORMS.index(form))
    count = 60 if variant.startswith("scalar") else 3000
    kd, ks = f32([0.3, 0.5, 0.7]), f32([0.6, 0.2, 0.4])
    for n in (1.0, 30.0, 200.0):
        bsdf = make_phong(form, kd, ks, n)
        wi, wo = random_pairs(rng, count, n)
        got, _ = bsdf_eval_pdf(bsdf, wi, wo)
        ref, sens = phong_reference(form, kd, ks, n, wi, wo)
        # float32 arithmetic: ~1e-6 relative on each product, and cos(alpha) off by at most
        # ~16 ulps (1e-6: a dot product, plus the normalisation of H for blinn), which
        # the lobe turns into sens * 1e-6; 1e-7 absolute covers values that round near 0.
        tol = 1e-5 * np.abs(ref) + (sens * 1e-6)[:, None] + 1e-7
        assert np.all(np.isfinite(got))
        err = np.abs(got - ref)
        assert np.all(err <= tol), (form, n, float(np.max(err - tol)))
        # Pairs with wi or wo below the surface (about 1/8 by wi, ~1/4 more by wo): exactly 0.
        below = (wi[:, 2] <= 0) | (wo[:, 2] <= 0)
        assert below.sum() > count // 5 and np.all(got[below] == 0.0)


@pytest.mark.parametrize("form", FORMS)
def test_hard_cases_are_finite_and_right(variant, form):
    # n = 200 exactly at cos(alpha) = 0 (classic/modified: R(wo).wi = -0.48 + 0.48 = 0 in
    # float32 too; blinn: H = (1, 0, 1e-4)/|.| at grazing), grazing light (wo.z = 1e-7 and 0),
    # grazing view, and wi = -wo (H = 0 / 0).
    kd, ks, n = 0.5, 0.8, 200.0
    wi = f32([[0.6, 0.0, 0.8], [0.0, 0.0, 1.0], [1.0, 0.0, 1e-7], [0.6, 0.0, 0.8], [1.0, 0.0, 1e-4], [0.6, 0.0, 0.8]])
    wo = f32([[0.8, 0.0, 0.6], [1.0, 0.0, 1e-7], [-1.0, 0.0, 1e-7], [1.0, 0.0, 0.0], [1.0, 0.0, 1e-4], [-0.6, 0.0, -0.8]])
    bsdf = make_phong(form, kd, ks, n)
    got, pdf = bsdf_eval_pdf(bsdf, wi, wo)
    assert np.all(np.isfinite(got)) and np.all(np.isfinite(pdf))
    ref, sens = phong_reference(form, kd, ks, n, wi, wo)
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-7 + 1e-6 * float(sens.max()))  # as in the test above
    if form != "blinn":
        np.testing.assert_allclose(got[0], kd / np.pi * 0.6, rtol=1e-6)  # only the diffuse term at cos(alpha) = 0
    ctx = mi.BSDFContext()
    for a in wi:  # sampling at the same hard incidences: finite weights and pdfs
        si = dr.zeros(mi.SurfaceInteraction3f)
        si.wi = mi.Vector3f(*map(float, a))
        for u in ((0.1, (0.0, 0.0)), (0.9, (0.999999, 0.5)), (0.9, (0.0, 0.25))):
            bs, w = bsdf.sample(ctx, si, u[0], mi.Point2f(*u[1]))
            assert np.all(np.isfinite(np.array(w))) and np.all(np.isfinite(np.array(bs.pdf)))


def test_exponent_gradient_is_finite_at_the_singular_point(llvm):
    # d/dn [ks/pi cos^n(alpha)] = ks/pi cos^n ln(cos): 0 at cos(alpha) = 0 (where ln is -inf)
    # and the closed form at a regular point (tolerance below).
    bsdf = make_phong("classic", 0.5, 0.8, 200.0)
    params = mi.traverse(bsdf)
    wi = f32([[0.6, 0.0, 0.8], [0.6, 0.0, 0.8]])
    wo = f32([[0.8, 0.0, 0.6], unit([-0.59, 0.01, 0.8])])
    n = params["exponent"]
    dr.enable_grad(n)
    params.update()
    value = bsdf.eval(mi.BSDFContext(), _si(wi), mi.Vector3f(*(wo[:, k] for k in range(3))))
    dr.forward(n)  # forward mode: d value / d n in every lane at once
    grads = np.array(dr.grad(value[0]), dtype=np.float64)
    assert np.all(np.isfinite(grads))
    cos_a = float(np.sum(wo[1] * np.array([-1.0, -1.0, 1.0]) * wi[1]))
    # float32: cos(alpha) carries up to ~1e-6 of rounding (as in the eval test), which the
    # n = 200 lobe turns into 200 x 1e-6 = 2e-4 relative; 1e-3 leaves a 5x margin.
    np.testing.assert_allclose(grads, [0.0, 0.8 / np.pi * cos_a**200 * np.log(cos_a)], rtol=1e-3, atol=1e-12)


# --- 1b. the specular lobes against the literature ---------------------------------
#
# Written from the papers, in spherical angles (theta from the normal, phi about it),
# not in the local-frame vector form that phong_reference and the plugin share:
#
# - Phong, B. T. (1975), "Illumination for computer generated pictures", CACM 18(6),
#   311-317: the specular term is W(i) cos^n(s), s the angle between the reflected ray
#   and the line of sight (here W = k_s, no cos(theta) factor).
# - Blinn, J. F. (1977), "Models of light reflection for computer synthesized pictures",
#   SIGGRAPH '77, 192-198: the Phong-like distribution (N . H)^n, H the unit bisector of
#   the light and eye directions.
# - Lafortune, E. P. and Willems, Y. D. (1994), "Using the modified Phong reflectance
#   model for physically based rendering", report CW 197, KU Leuven:
#   f_r = k_d / pi + k_s (n + 2) / (2 pi) cos^n(alpha), alpha between the mirror
#   direction and the outgoing direction; the (n + 2) / (2 pi) makes the lobe's
#   albedo at normal incidence exactly k_s, which is its energy bound k_d + k_s <= 1.
#
# Mitsuba's eval is f_r cos(theta_o). Phong's and Blinn's intensities become radiance
# with DESIGN.md's unit conversion (a Mitsuba point light I_m is I_p = I_m / pi), which
# puts 1 / pi in front of their lobes.


def literature_lobe(form, n, theta_i, phi_i, theta_o, phi_o):
    """The specular part of eval (per unit k_s) from the papers above, in spherical angles."""
    # The mirror direction of (theta_i, phi_i) is (theta_i, phi_i + pi); the spherical law
    # of cosines gives the angle between two directions from their polar angles.
    cos_alpha = np.cos(theta_i) * np.cos(theta_o) + np.sin(theta_i) * np.sin(theta_o) * np.cos(phi_o - phi_i - np.pi)
    if form == "blinn":
        # |wi + wo| = sqrt(2 + 2 cos(gamma)), gamma the angle between wi and wo; N . (wi + wo)
        # is cos(theta_i) + cos(theta_o).
        cos_gamma = np.cos(theta_i) * np.cos(theta_o) + np.sin(theta_i) * np.sin(theta_o) * np.cos(phi_o - phi_i)
        cos_h = (np.cos(theta_i) + np.cos(theta_o)) / np.sqrt(2.0 + 2.0 * cos_gamma)
        return np.maximum(cos_h, 0.0) ** n / np.pi
    lobe = np.maximum(cos_alpha, 0.0) ** n
    if form == "modified":
        return (n + 2.0) / (2.0 * np.pi) * lobe * np.cos(theta_o)  # Lafortune and Willems' lobe times cos(theta_o)
    return lobe / np.pi  # Phong's cos^n(s)


def _direction(theta, phi):
    return np.stack([np.sin(theta) * np.cos(phi), np.sin(theta) * np.sin(phi), np.cos(theta)], axis=-1)


@pytest.mark.parametrize("form", FORMS)
def test_specular_lobes_match_the_papers(llvm, form):
    # k_d = 0 isolates the specular lobe; angles on a grid over both hemispheres' upper halves.
    ks, n = 0.7, 25.0
    bsdf = make_phong(form, 0.0, ks, n)
    ti, phii, to, po = np.meshgrid(np.radians([5.0, 30.0, 60.0, 85.0]), [0.0, 2.0], np.radians(np.linspace(1.0, 89.0, 23)),
                                  np.linspace(0.0, 2 * np.pi, 24, endpoint=False), indexing="ij")
    ti, phii, to, po = (f32(x).reshape(-1) for x in (ti, phii, to, po))
    wi, wo = _direction(ti, phii), _direction(to, po)
    got, _ = bsdf_eval_pdf(bsdf, f32(wi), f32(wo))
    ref = f32(ks) * literature_lobe(form, n, ti, phii, to, po)
    # float32: the plugin's directions are the float32-rounded unit vectors of these angles
    # (1e-7 relative), and cos(alpha) rounds to ~1e-6, which the n = 25 lobe amplifies to
    # 25 x 1e-6 relative near its peak; 1e-4 of the peak bounds both.
    assert np.max(ref) > 0.1  # the grid crosses the peak of every lobe
    np.testing.assert_allclose(got, np.repeat(ref[:, None], 3, axis=1), rtol=1e-4, atol=1e-4 * np.max(ref))


@pytest.mark.parametrize("form, albedo", [
    ("modified", lambda n: 1.0),  # Lafortune and Willems: exactly k_s at normal incidence
    ("classic", lambda n: 2.0 / (n + 1.0)),  # 1/pi integral of cos^n(theta) over the hemisphere
    ("blinn", lambda n: 8.0 / (n + 2.0) * (1.0 - 0.5 ** (n / 2.0 + 1.0))),  # cos^n(theta_o / 2): see below
])
def test_specular_albedo_at_normal_incidence(llvm, form, albedo):
    # Directional albedo of the lobe, the integral of eval over wo (k_d = 0, wi = the
    # normal), by Gauss-Legendre quadrature in t = cos(theta_o) on [0, 1], against the closed
    # form. At normal incidence alpha = theta_o for Phong's lobes; Blinn's H makes theta_o / 2
    # with the normal, and 1/pi int cos^n(theta/2) 2 pi sin(theta) dtheta over [0, pi/2]
    # = 8/(n+2) (1 - 2^-(n/2+1)) (substitute u = cos(theta/2)). eval does not depend on
    # phi_o here, so one phi suffices.
    ks = 0.6
    t, wt = np.polynomial.legendre.leggauss(200)
    t, wt = 0.5 * (t + 1.0), 0.5 * wt * 2.0 * np.pi
    wo = np.stack([np.sqrt(1.0 - t**2), np.zeros_like(t), t], axis=-1)
    for n in (1.0, 10.0, 100.0):
        got, _ = bsdf_eval_pdf(make_phong(form, 0.0, ks, n), np.broadcast_to(f32([0.0, 0.0, 1.0]), wo.shape).copy(), f32(wo))
        # The integrand is a polynomial-like smooth function of t on [0, 1] (exact to 1e-12 with
        # 200 nodes); float32 eval values are good to ~1e-6 relative.
        np.testing.assert_allclose(np.sum(wt * got[:, 0]), f32(ks) * albedo(n), rtol=1e-5)


# --- 2. pdf and sampling --------------------------------------------------------

SAMPLING_CASES = [
    # form, n, kd, ks, polar angle of wi (degrees)
    ("classic", 30.0, 0.5, 0.2, 40.0),
    ("modified", 200.0, 0.3, 0.6, 70.0),
    ("blinn", 10.0, 0.2, 0.7, 60.0),
    ("classic", 1.0, 0.0, 1.0, 80.0),  # pure specular, half the n = 1 lobe below the surface
    ("blinn", 200.0, 0.5, 0.5, 0.0),
    ("modified", 5.0, 0.4, 0.4, 85.0),
]


def _wi(theta_deg):
    t = np.radians(theta_deg)
    return f32([np.sin(t) * np.cos(0.3), np.sin(t) * np.sin(0.3), np.cos(t)])


def _pdf_integral(bsdf, wi, n_t, n_phi):
    """Quadrature of the plugin's pdf over the sphere (it is 0 below the surface), pole at mirror(wi)."""
    w, wts = sphere_frame(wi * np.array([-1.0, -1.0, 1.0]), n_t, n_phi)
    _, pdf = bsdf_eval_pdf(bsdf, np.broadcast_to(wi, w.shape).copy(), f32(w))
    return float(np.sum(wts * pdf))


@pytest.mark.parametrize("form, n, kd, ks, theta", SAMPLING_CASES)
def test_pdf_integrates_to_one_with_what_falls_below(llvm, form, n, kd, ks, theta):
    # Over the upper hemisphere the pdf integrates to 1 - p_s P(specular draw lands below);
    # P is an independent numpy quadrature of the lobe as the task defines it.
    bsdf = make_phong(form, kd, ks, n)
    wi = _wi(theta)
    p_s = p_specular(kd, ks)
    fine = _pdf_integral(bsdf, wi, 400, 256) + p_s * lobe_mass_below(form, n, wi, 800, 512)
    coarse = _pdf_integral(bsdf, wi, 200, 128) + p_s * lobe_mass_below(form, n, wi, 400, 256)
    # Tolerance: the quadrature error, estimated by halving the grid (the horizon cut makes
    # the rule first order, so the fine-grid error is about |fine - coarse|; x10 margin),
    # plus 1e-5 for float32 pdf values.
    tol = 10 * abs(fine - coarse) + 1e-5
    assert abs(fine - 1.0) <= tol, (fine, coarse)
    assert tol < 5e-3  # the check has teeth: a lost or doubled lobe moves the sum by >= 0.1 here


@pytest.mark.parametrize("form, n, kd, ks, theta", SAMPLING_CASES)
def test_sample_weights_and_moments(llvm, form, n, kd, ks, theta):
    bsdf = make_phong(form, [kd, 0.8 * kd, 0.6 * kd], [ks, ks, 0.5 * ks], n)
    kd3, ks3 = f32([kd, 0.8 * kd, 0.6 * kd]), f32([ks, ks, 0.5 * ks])
    wi = _wi(theta)
    count = 1 << 17
    rng = np.random.default_rng(7)
    u = rng.random((count, 3)).astype(np.float32)
    ctx = mi.BSDFContext()
    bs, weight = bsdf.sample(ctx, _si(np.broadcast_to(wi, (count, 3))), mi.Float(u[:, 0]), mi.Point2f(u[:, 1], u[:, 2]))
    weight = np.array(weight, dtype=np.float64).T.reshape(-1, 3)
    wo = np.array(bs.wo, dtype=np.float64).T.reshape(-1, 3)
    pdf = np.array(bs.pdf, dtype=np.float64).reshape(-1)
    assert np.all(np.isfinite(weight)) and np.all(np.isfinite(pdf))

    # weight == eval / pdf at the sampled directions (float32 division: 1e-5 relative).
    valid = pdf > 0
    ev, pd = bsdf_eval_pdf(bsdf, np.broadcast_to(wi, wo.shape).copy(), wo)
    np.testing.assert_allclose(pdf[valid], pd[valid], rtol=1e-5)
    np.testing.assert_allclose(weight[valid], ev[valid] / pd[valid, None], rtol=1e-5, atol=1e-8)
    assert np.all(weight[~valid] == 0.0) and np.all(wo[valid, 2] > 0)

    # The fraction of rejected (below-surface) samples is p_s P_below: binomial, 4 sigma + quadrature.
    p_rej = p_specular(kd3, ks3) * lobe_mass_below(form, n, wi, 800, 512)
    sigma = np.sqrt(max(p_rej * (1 - p_rej), 1e-12) / count)
    assert abs(np.mean(~valid) - p_rej) <= 4 * sigma + 1e-4

    # E[weight] = integral of eval over the hemisphere (numpy closed form, quadrature about
    # mirror(wi)): within 4 Monte Carlo standard errors plus 10x the quadrature error
    # estimated by halving the grid.
    def eval_integral(n_t, n_phi):
        w, wts = sphere_frame(wi * np.array([-1.0, -1.0, 1.0]), n_t, n_phi)
        ref, _ = phong_reference(form, kd3, ks3, n, np.broadcast_to(wi, w.shape), w)
        return np.sum(wts[:, None] * ref, axis=0)

    fine, coarse = eval_integral(800, 512), eval_integral(400, 256)
    se = np.std(weight, axis=0) / np.sqrt(count)
    err = np.abs(np.mean(weight, axis=0) - fine)
    assert np.all(err <= 4 * se + 10 * np.abs(fine - coarse) + 1e-6), (err, se, fine - coarse)


@pytest.mark.parametrize("form, n, theta", [("classic", 20.0, 50.0), ("modified", 3.0, 75.0), ("blinn", 40.0, 60.0)])
def test_sample_histogram_matches_pdf_chi2(llvm, tmp_path, monkeypatch, form, n, theta):
    # Mitsuba's own chi^2 test: a histogram of sample() over the sphere against the pdf
    # integrated over each cell; 1% significance with a Sidak correction over the 3 cases.
    from mitsuba import chi2

    monkeypatch.chdir(tmp_path)  # a failing test writes chi2_data.py to the working directory
    bsdf_dict = {
        "type": "phong",
        "form": form,
        "exponent": n,
        "diffuse_reflectance": {"type": "rgb", "value": [0.3, 0.3, 0.3]},
        "specular_reflectance": {"type": "rgb", "value": [0.5, 0.5, 0.5]},
    }
    sample_func, pdf_func = chi2.BSDFAdapter("phong", bsdf_dict, wi=mi.Vector3f(*map(float, _wi(theta))))
    test = chi2.ChiSquareTest(domain=chi2.SphericalDomain(), sample_func=sample_func, pdf_func=pdf_func, sample_dim=3, sample_count=400_000)
    assert test.run(0.01, test_count=3, quiet=True), test.messages


# --- 3. renders ----------------------------------------------------------------

W = H = 32
CAM_ORIGIN, CAM_TARGET, CAM_UP, FOV_X = np.array([0.0, 0.5, 4.0]), np.zeros(3), np.array([0.0, 1.0, 0.0]), 40.0


def camera_rays():
    """Pixel-centre rays of a ``perspective`` sensor, as DESIGN.md writes Mitsuba's convention."""
    d = unit(CAM_TARGET - CAM_ORIGIN)
    left = unit(np.cross(CAM_UP, d))
    up = np.cross(d, left)
    t = np.tan(np.radians(FOV_X) / 2)
    j, i = np.meshgrid(np.arange(W), np.arange(H))
    u, v = (j + 0.5) / W, (i + 0.5) / H
    dirs = t * (1 - 2 * u)[..., None] * left + (t * (1 - 2 * v) / (W / H))[..., None] * up + d
    return unit(dirs)


def sphere_hits():
    """Hit points on the unit sphere at the origin, and which pixels are safely inside its silhouette."""
    d = camera_rays()
    b = d @ CAM_ORIGIN
    disc = b**2 - (CAM_ORIGIN @ CAM_ORIGIN - 1.0)
    # Rays within ~0.1 rad of grazing hit a tangent, ill-conditioned spot: left out.
    inside = disc > 0.01
    t = -b - np.sqrt(np.maximum(disc, 0.0))
    return CAM_ORIGIN + t[..., None] * d, d, inside


def closed_form_image(form, kd, ks, n, light_pos, intensity, att=(0.0, 0.0, 1.0)):
    """Radiance per pixel: f(wi, l) I_m / (c + l d + q d^2), the sphere lit by one point light."""
    p, d, inside = sphere_hits()
    nrm = p  # unit sphere at the origin
    wi_w, to_l = -d, light_pos - p
    dist = np.linalg.norm(to_l, axis=-1)
    l_w = to_l / dist[..., None]
    # Local frame coordinates only enter through dot products with the normal: build a
    # frame per pixel so phong_reference (written in the local frame) can be reused.
    helper = np.where(np.abs(nrm[..., :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    s = unit(np.cross(nrm, helper))
    t = np.cross(nrm, s)
    to_local = lambda v: np.stack([np.sum(v * s, -1), np.sum(v * t, -1), np.sum(v * nrm, -1)], -1)
    f, _ = phong_reference(form, kd, ks, n, to_local(wi_w).reshape(-1, 3), to_local(l_w).reshape(-1, 3))
    c, l, q = att
    radiance = f.reshape(H, W, 3) * np.asarray(intensity) / (c + l * dist + q * dist**2)[..., None]
    return radiance, inside


def render(bsdf, emitter, integrator="direct"):
    scene = mi.load_dict(
        {
            "type": "scene",
            "integrator": {"type": integrator},
            "sensor": {
                "type": "perspective",
                "fov": FOV_X,
                "fov_axis": "x",
                "to_world": mi.ScalarTransform4f().look_at(origin=list(CAM_ORIGIN), target=list(CAM_TARGET), up=list(CAM_UP)),
                "film": {"type": "hdrfilm", "width": W, "height": H, "rfilter": {"type": "box"}, "pixel_format": "rgb"},
                # One unjittered stratum: the sample is the pixel centre, the image deterministic.
                "sampler": {"type": "stratified", "sample_count": 1, "jitter": False},
            },
            "sphere": {"type": "sphere", "bsdf": bsdf},
            "light": emitter,
        }
    )
    return np.array(mi.render(scene), dtype=np.float64)


LIGHT = [2.0, 2.5, 3.0]


def _rgb(v):
    return {"type": "rgb", "value": list(np.broadcast_to(np.asarray(v, dtype=float), 3))}


@pytest.mark.parametrize("form", FORMS)
def test_render_of_a_phong_sphere_matches_the_closed_form(llvm, form):
    kd, ks, n, intensity = f32([0.6, 0.4, 0.2]), f32([0.5, 0.5, 0.5]), 30.0, f32([8.0, 9.0, 10.0])
    bsdf = {"type": "phong", "form": form, "diffuse_reflectance": _rgb(kd), "specular_reflectance": _rgb(ks), "exponent": n}
    img = render(bsdf, {"type": "point", "position": LIGHT, "intensity": _rgb(intensity)})
    ref, inside = closed_form_image(form, kd, ks, n, np.array(LIGHT), intensity)
    err = np.abs(img - ref)[inside]
    # float32 ray/sphere intersection and shading: ~1e-6 relative in positions and cosines,
    # which the n = 30 lobe amplifies to at most ~30 x 1e-6 (measured: 1.2e-6 to 5.7e-6 of the
    # maximum). The highlight must be in the compared region for the check to bite.
    assert np.max(err) <= 3e-5 * np.max(ref[inside]), float(np.max(err))
    specular = ref - closed_form_image(form, kd, 0.0, n, np.array(LIGHT), intensity)[0]
    assert np.max(specular[inside]) > 0.2 * np.max(ref[inside])


def test_phong_without_specular_is_mitsubas_diffuse(llvm):
    # k_s = 0: every form reduces to k_d/pi cos(theta), Mitsuba's diffuse: identical images up to
    # float32 rounding of the same products (1e-6 relative).
    emitter = {"type": "point", "position": LIGHT, "intensity": 10.0}
    diffuse = render({"type": "diffuse", "reflectance": _rgb([0.7, 0.5, 0.3])}, emitter)
    assert diffuse.max() > 0.1
    for form in FORMS:
        phong = render({"type": "phong", "form": form, "diffuse_reflectance": _rgb([0.7, 0.5, 0.3]), "specular_reflectance": 0.0}, emitter)
        np.testing.assert_allclose(phong, diffuse, rtol=1e-6, atol=1e-7 * diffuse.max())


@pytest.mark.parametrize("integrator", ["direct", "path"])
def test_attenuated_point_default_is_mitsubas_point(llvm, integrator):
    # (c, l, q) = (0, 0, 1) is the inverse-square law: same image as Mitsuba's point under both
    # integrators (DeltaPosition is what they dispatch on), to float32 rounding: the light
    # direction differs from point's in its last bits (~2e-7), which the n = 20 lobe
    # amplifies ~20x (measured: 2.3e-6 at one highlight pixel), so 1e-5 relative.
    bsdf = {"type": "phong", "form": "modified", "diffuse_reflectance": _rgb(0.5), "specular_reflectance": _rgb(0.3), "exponent": 20.0}
    ref = render(bsdf, {"type": "point", "position": LIGHT, "intensity": _rgb([5.0, 6.0, 7.0])}, integrator)
    got = render(bsdf, {"type": "attenuated_point", "position": LIGHT, "intensity": _rgb([5.0, 6.0, 7.0])}, integrator)
    assert ref.max() > 0.1
    np.testing.assert_allclose(got, ref, rtol=1e-5, atol=1e-7 * ref.max())


def test_attenuated_point_matches_the_closed_form(llvm):
    kd, ks, n, intensity, att = f32([0.6, 0.5, 0.4]), f32([0.3, 0.3, 0.3]), 10.0, f32([3.0, 4.0, 5.0]), (0.5, 0.25, 0.125)
    bsdf = {"type": "phong", "form": "classic", "diffuse_reflectance": _rgb(kd), "specular_reflectance": _rgb(ks), "exponent": n}
    c, l, q = att
    # Given by to_world (its translation is the position), as Mitsuba's point allows.
    emitter = {"type": "attenuated_point", "to_world": mi.ScalarTransform4f().translate(LIGHT), "intensity": _rgb(intensity), "c": c, "l": l, "q": q}
    img = render(bsdf, emitter)
    ref, inside = closed_form_image("classic", kd, ks, n, np.array(LIGHT), intensity, att)
    # As for the phong render (float32 geometry, here an n = 10 lobe): 3e-5 of the maximum.
    err = np.abs(img - ref)[inside]
    assert np.max(err) <= 3e-5 * np.max(ref[inside]), float(np.max(err))
    # and it is not the inverse-square image (the attenuation is really applied)
    inv_sq, _ = closed_form_image("classic", kd, ks, n, np.array(LIGHT), intensity)
    assert np.max(np.abs(inv_sq - ref)[inside]) > 0.1 * np.max(ref[inside])


def test_attenuated_point_at_the_surface_is_finite(variant):
    # Light exactly at the shaded point: d is clamped to MIN_LIGHT_DISTANCE, so the value is
    # I / (c + l dmin + q dmin^2), finite (float32: 1e-6 relative).
    for c, l, q in ((0.0, 0.0, 1.0), (0.0, 2.0, 0.0), (0.1, 0.0, 1.0)):
        emitter = mi.load_dict({"type": "attenuated_point", "position": [0.5, -0.25, 1.0], "intensity": _rgb([1.0, 2.0, 3.0]), "c": c, "l": l, "q": q})
        it = dr.zeros(mi.Interaction3f)
        it.p = mi.Point3f(0.5, -0.25, 1.0)
        ds, value = emitter.sample_direction(it, mi.Point2f(0.5, 0.5))
        value = np.array(value, dtype=np.float64).reshape(-1)
        d = MIN_LIGHT_DISTANCE
        np.testing.assert_allclose(value, np.array([1.0, 2.0, 3.0]) / (c + l * d + q * d * d), rtol=1e-6)
        assert np.all(np.isfinite(np.array(ds.d))) and float(np.array(ds.pdf).reshape(-1)[0]) == 1.0


# --- traversal, registration ---------------------------------------------------


def test_traverse_exposes_the_values_and_the_form_is_an_attribute(variant):
    scene = mi.load_dict(
        {
            "type": "scene",
            "ball": {
                "type": "sphere",
                "bsdf": {
                    "type": "phong",
                    "form": "blinn",
                    "diffuse_reflectance": _rgb([0.1, 0.2, 0.3]),
                    "specular_reflectance": _rgb([0.4, 0.5, 0.6]),
                    "exponent": 42.0,
                    "ambient_reflectance": _rgb([0.05, 0.06, 0.07]),
                },
            },
            "lamp": {"type": "attenuated_point", "position": [1.0, 2.0, 3.0], "intensity": _rgb([4.0, 5.0, 6.0]), "c": 0.5, "l": 0.25},
            "plain": {"type": "sphere", "bsdf": {"type": "phong"}},
        }
    )
    params = mi.traverse(scene)
    got = lambda k: np.array(params[k], dtype=np.float64).reshape(-1)
    np.testing.assert_allclose(got("ball.bsdf.diffuse_reflectance"), [0.1, 0.2, 0.3], rtol=1e-7)
    np.testing.assert_allclose(got("ball.bsdf.specular_reflectance"), [0.4, 0.5, 0.6], rtol=1e-7)
    np.testing.assert_allclose(got("ball.bsdf.ambient_reflectance"), [0.05, 0.06, 0.07], rtol=1e-7)
    np.testing.assert_allclose(got("ball.bsdf.exponent"), [42.0])
    # Defaults: k_d 0.5, k_s 0.2, n 30, k_a = k_d.
    np.testing.assert_allclose(got("plain.bsdf.diffuse_reflectance"), [0.5] * 3)
    np.testing.assert_allclose(got("plain.bsdf.specular_reflectance"), [0.2] * 3, rtol=1e-7)
    np.testing.assert_allclose(got("plain.bsdf.ambient_reflectance"), [0.5] * 3)
    np.testing.assert_allclose(got("plain.bsdf.exponent"), [30.0])
    np.testing.assert_allclose(got("lamp.position"), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(got("lamp.intensity"), [4.0, 5.0, 6.0])
    np.testing.assert_allclose([got("lamp.c")[0], got("lamp.l")[0], got("lamp.q")[0]], [0.5, 0.25, 1.0])
    forms = {s.id(): s.bsdf().form for s in scene.shapes()}
    assert forms == {"ball": "blinn", "plain": "classic"}


def test_xml_properties_load(variant):
    # The XML spellings a Mitsuba scene file uses: <rgb>, <float>, <string>, <spectrum>, <point>.
    bsdf = mi.load_string(
        """<bsdf version="3.0.0" type="phong">
             <rgb name="diffuse_reflectance" value="0.1 0.2 0.3"/>
             <spectrum name="specular_reflectance" value="0.4"/>
             <float name="exponent" value="12"/>
             <string name="form" value="modified"/>
           </bsdf>"""
    )
    params = mi.traverse(bsdf)
    np.testing.assert_allclose(np.array(params["diffuse_reflectance"]).reshape(-1), [0.1, 0.2, 0.3], rtol=1e-7)
    np.testing.assert_allclose(np.array(params["specular_reflectance"]).reshape(-1), [0.4] * 3, rtol=1e-7)
    np.testing.assert_allclose(np.array(params["ambient_reflectance"]).reshape(-1), [0.1, 0.2, 0.3], rtol=1e-7)
    np.testing.assert_allclose(np.array(params["exponent"]).reshape(-1), [12.0])
    assert bsdf.form == "modified"
    lamp = mi.load_string(
        """<emitter version="3.0.0" type="attenuated_point">
             <point name="position" x="1" y="2" z="3"/>
             <rgb name="intensity" value="4 5 6"/>
             <float name="c" value="0.5"/>
           </emitter>"""
    )
    params = mi.traverse(lamp)
    np.testing.assert_allclose(np.array(params["position"]).reshape(-1), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(np.array(params["intensity"]).reshape(-1), [4.0, 5.0, 6.0])
    np.testing.assert_allclose([float(np.array(params[k]).reshape(-1)[0]) for k in "clq"], [0.5, 0.0, 1.0])


def test_traversal_edits_change_the_bsdf_and_are_validated(llvm):
    bsdf = make_phong("classic", 0.5, 0.0, 30.0)
    params = mi.traverse(bsdf)
    wi = wo = f32([[0.0, 0.0, 1.0]])
    params["diffuse_reflectance"] = mi.Color3f(0.2, 0.4, 0.8)
    params.update()
    got, _ = bsdf_eval_pdf(bsdf, wi, wo)
    np.testing.assert_allclose(got[0], np.array([0.2, 0.4, 0.8]) / np.pi, rtol=1e-6)  # k_d/pi at normal incidence
    params["exponent"] = mi.Float(0.5)
    with pytest.raises(ValueError, match="'exponent' must be >= 1"):
        params.update()


def test_register_is_idempotent_and_restores_the_variant():
    previous = mi.variant()
    mi.set_variant("llvm_ad_rgb")
    try:
        for v in PLUGIN_VARIANTS * 2:
            register(v)
            assert mi.variant() == "llvm_ad_rgb"
        mi.set_variant("scalar_rgb")
        assert mi.load_dict({"type": "phong"}).form == "classic"  # registered for this variant too
        with pytest.raises(ValueError, match="unknown Mitsuba variant 'no_such_variant'"):
            register("no_such_variant")
    finally:
        if previous is not None:
            mi.set_variant(previous)


# --- 4. bad properties ------------------------------------------------------------


@pytest.mark.parametrize(
    "props, message",
    [
        ({"type": "phong", "form": "phongish"}, r"property 'form' must be one of .*'phongish'"),
        ({"type": "phong", "form": 2}, r"property 'form' must be a string"),
        ({"type": "phong", "diffuse_reflectance": -0.1}, r"property 'diffuse_reflectance' must be non-negative"),
        ({"type": "phong", "specular_reflectance": {"type": "rgb", "value": [0.1, -0.2, 0.3]}}, r"property 'specular_reflectance' must be non-negative"),
        ({"type": "phong", "ambient_reflectance": -1.0}, r"property 'ambient_reflectance' must be non-negative"),
        ({"type": "phong", "exponent": 0.5}, r"property 'exponent' must be >= 1, got 0.5"),
        ({"type": "phong", "diffuse_reflectance": {"type": "checkerboard"}}, r"property 'diffuse_reflectance' is a spatially varying texture"),
        ({"type": "attenuated_point", "c": 0.0, "l": 0.0, "q": 0.0}, r"properties 'c', 'l' and 'q' are all zero"),
        ({"type": "attenuated_point", "l": -1.0}, r"property 'l' must be finite and non-negative"),
        ({"type": "attenuated_point", "intensity": -2.0}, r"property 'intensity' must be non-negative"),
        ({"type": "attenuated_point", "position": [0, 0, 1], "to_world": "identity"}, r"'position' or 'to_world', not both"),
    ],
)
def test_bad_properties_are_errors_that_name_them(variant, props, message):
    if props.get("to_world") == "identity":  # a transform needs the variant, set only now
        props = {**props, "to_world": mi.ScalarTransform4f()}
    with pytest.raises(PLUGIN_ERRORS, match=message):
        mi.load_dict(props)


def test_plugin_classes_are_built_once_per_variant(monkeypatch):
    """Registering again builds nothing, and every instance Mitsuba makes is of the variant's one class.

    The classes hold Dr.Jit code; building them per instance (or per
    registration) would redefine it each time. A counting ``drjit.syntax``
    checks that creating and rendering many plugin instances transforms no code.
    (Mitsuba itself re-imports its AD integrators, 7 ``drjit.syntax`` calls,
    each time the process switches into a JIT variant: that is what Dr.Jit's
    "called more than 1000 times" warning counts in a long run that switches
    variants often, and why only what follows the switch is counted here.)
    """
    from diffshade.mitsuba import _plugins

    built, transformed = [], []
    make_classes, syntax = _plugins._make_classes, dr.syntax
    monkeypatch.setattr(_plugins, "_make_classes", lambda m: built.append(m) or make_classes(m))
    monkeypatch.setattr(dr, "syntax", lambda *a, **k: transformed.append(a) or syntax(*a, **k))
    previous = mi.variant()
    try:
        for v in PLUGIN_VARIANTS:
            register(v)
            register(v)
            phong_cls, point_cls = _plugins._CLASSES[v]
            mi.set_variant(v)
            transformed.clear()
            bsdfs = [make_phong(form, 0.5, 0.2, 10.0 + k) for k in range(20) for form in FORMS]
            lamps = [mi.load_dict({"type": "attenuated_point", "c": 0.1 * k}) for k in range(20)]
            assert {type(b) for b in bsdfs} == {phong_cls} and {type(e) for e in lamps} == {point_cls}
            if v == "llvm_ad_rgb":
                render({"type": "phong", "form": "modified"}, {"type": "attenuated_point", "position": LIGHT})
            assert transformed == [], v
        assert built == []
        assert _plugins._CLASSES["scalar_rgb"][0] is not _plugins._CLASSES["llvm_ad_rgb"][0]  # one per variant
    finally:
        if previous is not None:
            mi.set_variant(previous)
