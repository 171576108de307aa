"""ksbcore.whatif against closed forms (Gaussians give exact weighted moments)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

import closed_forms as cf
from ksbcore import correct, wfpc2
from ksbcore import flags as fl
from ksbcore.resolution import TOLERANCE, resolution, sampling_bias, table_breakdown
from ksbcore.whatif import weighted_ellipticity, what_if


def test_weighted_ellipticity_closed_form():
    # Round weight omega on a Gaussian of size d and ellipticity e along x:
    # e_w = e / [1 + (d / omega)^2 (1 - e^2)] (section "validity").
    d, e, omega = 1.7, 0.4, 2.3
    S = d**2 * np.diag([1 + e, 1 - e])
    e1, e2 = weighted_ellipticity(S, omega)
    expected = e / (1 + (d / omega) ** 2 * (1 - e**2))
    assert abs(e1 - expected) < 1e-12, f"e1 = {e1}, closed form {expected}"
    assert e2 == 0.0


@pytest.mark.parametrize("kw", [
    dict(d=1.5),
    dict(d=3.0, e_gal=(0.3, -0.2), e_psf=(-0.04, 0.06), gamma=(0.0, 0.04)),
    dict(d=2.0, phi=[[0.011, 0.006], [0.006, 0.011]]),
])
def test_stages_match_the_exact_gaussian(kw):
    out = what_if(**kw)
    t = out["stages"]
    assert list(t["stage"]) == ["raw", "d", "d,a", "d,a,i"]
    assert np.all(t["flags"] == 0), list(t["flags"])
    # raw and d: only sampling at pixel centres separates measurement and truth
    # (< 1e-6 for d' > 1.5 px); a and i: the anisotropic correction is exact to
    # first order in P^a, its second-order residual is ~1e-4 at |e^p| ~ 0.07
    # (ksbcore.correct docstring), the camera correction to first order in phi.
    for comp in ("e1", "e2"):
        measured, ideal = np.asarray(t[comp]), np.asarray(t[comp + "_ideal"])
        assert_allclose(measured[:2], ideal[:2], rtol=0, atol=2e-4,
                        err_msg=f"{comp}: measured {measured} ideal {ideal}")
        assert_allclose(measured[2:], ideal[2:], rtol=0, atol=3e-4,
                        err_msg=f"{comp}: measured {measured} ideal {ideal}")


def test_comb_model_limits():
    # eq:comb after d,a for a round galaxy is [1 - (g/d')^2] 2 gamma; after d,a,i it is 2 gamma
    # to first order (e of L L^T, exactly 2 g / (1 + g^2)).
    gamma, g = 0.05, 0.9
    out = what_if(2.0, gamma=(gamma, 0.0), g=g, e_psf=(0.0, 0.0))
    t = out["stages"]
    dprime = out["dprime"]
    expected = (1 - (g / dprime) ** 2) * 2 * gamma / (1 + gamma**2)
    assert abs(t["e1_comb"][2] - expected) < 1e-12, f"{t['e1_comb'][2]} vs {expected}"
    assert abs(t["e1_comb"][3] - 2 * gamma / (1 + gamma**2)) < 1e-12
    assert out["image"].shape[0] == out["image"].shape[1]


# --- the final shear estimate and the breakdown flag (ksbcore.resolution) ---------------------------

WF2_CORNER = wfpc2.distortion_matrix(2, [100.0], [100.0])[0]  # the teaching view's camera


def _delta_e(out):
    last = out["stages"][-1]
    return float(np.hypot(last["e1"] - last["e1_ideal"], last["e2"] - last["e2_ideal"]))


def _closed_form_resolution(Sigma, g, omega, g_correction=None):
    """R = 1 - 2 g_omega^2 / tr J', J' the omega-weighted moments of Sigma + g^2 I, g_omega (eq:omega_g)
    from the PSF radius the correction uses (default g)."""
    g_c = g if g_correction is None else g_correction
    g_w2 = 1.0 / (1.0 / g_c**2 + 1.0 / omega**2)
    return 1.0 - 2.0 * g_w2 / np.trace(cf.weighted(Sigma + g**2 * np.eye(2), omega))


def test_resolution_of_gaussians_is_the_closed_form():
    Sigma, g, omega = cf.covariance(1.2, 0.3, 0.4), 0.9, 2.0
    expected = _closed_form_resolution(Sigma, g, omega)
    # straight from the exact corrected moments (weighted with omega_g)
    omega_g = np.hypot(omega, g)
    d2 = 0.5 * np.trace(cf.weighted(Sigma, omega_g))
    assert abs(resolution(d2, omega, g) - expected) < 1e-12
    # through the library's own isotropic correction of the exact observed moments
    J, J4 = cf.moments(Sigma[None] + g**2 * np.eye(2), omega)
    corrected = correct(cf.moments_table(J, J4, omega), cf.psf_table(g**2 * np.eye(2)[None]), stages="ai")
    R, predicted, bits = table_breakdown(corrected)
    assert abs(R[0] - expected) < 1e-10 and bits[0] == 0
    # round PSF: only the pixel-sampling term, 2 |e| b(g) (1/R - 1), with b(0.9 px) = 6e-5
    e = np.hypot(corrected["e1"][0], corrected["e2"][0])
    assert abs(predicted[0] - 2 * e * sampling_bias(g) * (1 / R[0] - 1)) < 1e-12 and predicted[0] < 1e-4
    # and measured on the rendered what-if galaxy, whose g is measured from its rendered star
    # (star weight omega* = 2 px, off by 5e-5 px at g = 0.9 px): dR/dg ~ -1 / px here
    out = what_if(1.2, (0.3, 0.0), g, (0.0, 0.0), (0.0, 0.0))
    expected = _closed_form_resolution(np.diag([1.44 * 1.3, 1.44 * 0.7]), g, out["omega"])
    assert abs(out["resolution"] - expected) < 2e-4, (out["resolution"], expected)
    g_star = float(out["psf"]["g"][0])
    expected = _closed_form_resolution(np.diag([1.44 * 1.3, 1.44 * 0.7]), g, out["omega"], g_star)
    assert abs(out["resolution"] - expected) < 1e-5, (out["resolution"], expected)


def test_unresolved_and_unusable_rows():
    table = {"d2": [0.0, 1.0, 1.0], "omega": [2.0, 2.0, 2.0], "psf_g": [0.9, np.nan, 0.9],
             "psf_e1": [0.0, 0.05, 0.05], "psf_e2": [0.0, 0.0, 0.0], "e1": [0.0, 0.1, 0.1], "e2": [0.0, 0.0, 0.0]}
    R, X, bits = table_breakdown(table)
    assert R[0] == 0 and X[0] == np.inf and bits[0] == fl.MOMENT_BREAKDOWN  # all of its size was the PSF
    assert np.isnan(X[1]) and bits[1] == 0  # no PSF: PSF_INVALID is the chain's flag, not this one
    assert 0 < R[2] < 1 and bits[2] == 0
    assert fl.MOMENT_BREAKDOWN == 1 << 13 and "MOMENT_BREAKDOWN" in fl.describe(fl.MOMENT_BREAKDOWN)
    assert not fl.BAD_MOMENTS & fl.MOMENT_BREAKDOWN  # a warning: the shear sample does not change


@pytest.mark.parametrize("e_gal", [(0.0, 0.0), (0.4, 0.0), (0.8, 0.0), (0.3, -0.5)])
def test_a_point_like_galaxy_under_a_wide_psf_is_flagged(e_gal):
    # issue 9 section 4: d = 0.3 px under g = 3 px was corrected far from the exact answer, with flags = 0
    out = what_if(0.3, e_gal, 3.0, (0.05, 0.0), (0.05, 0.0), phi=WF2_CORNER)
    assert out["breakdown"], out["explanation"]
    assert out["stages"]["flags"][-1] & fl.MOMENT_BREAKDOWN
    assert not any(out["stages"]["flags"][:-1])
    assert out["resolution"] < 0.01
    assert out["explanation"].startswith("The moment corrections break down here")
    if e_gal != (0.0, 0.0):  # what the flag promises: an error beyond the tolerance (closed form)
        assert _delta_e(out) > TOLERANCE, _delta_e(out)


def test_inside_the_regime_nothing_is_flagged_and_the_error_is_small():
    out = what_if(2.0, (0.4, 0.0), 0.9, (0.1, 0.0), (0.05, 0.0), phi=WF2_CORNER)
    assert not out["breakdown"] and out["stages"]["flags"][-1] == 0, out["explanation"]
    assert _delta_e(out) < TOLERANCE
    assert out["explanation"].startswith("Inside the moment chain's regime")


def test_a_round_psf_is_corrected_exactly_at_any_resolution():
    # Why R alone is not the criterion: stage a does nothing and stage i is exact for a Gaussian,
    # so the chain stays right however unresolved the galaxy (noiseless).
    out = what_if(0.3, (0.6, 0.0), 3.0, (0.0, 0.0), (0.05, 0.0))
    assert out["resolution"] < 0.01
    assert _delta_e(out) < 2e-3 and not out["breakdown"]


def test_every_case_beyond_the_tolerance_is_flagged():
    # a corner of validation/breakdown.py's grid: no galaxy whose error exceeds the tolerance goes unflagged
    missed = []
    for ratio in (0.1, 0.3, 0.7, 1.5):
        for e in (0.0, 0.8):
            for ep in (0.05, 0.2):
                out = what_if(ratio * 0.9, (e, 0.0), 0.9, (ep, 0.0), (0.05, 0.0))
                if _delta_e(out) > TOLERANCE and not out["breakdown"]:
                    missed.append((ratio, e, ep, _delta_e(out), out["predicted_error"]))
    assert not missed, missed


def _closed_form_shear(d, g, gamma1, omega_min=2.0):
    """e1 / G of a round Gaussian galaxy sheared by gamma1 (kappa = 0) in a round Gaussian PSF, from
    the exact omega_g-weighted moments: G = 2 - e^2 - lambda/2 - e.mu/2 (eq:epsilon_gamma)."""
    L = cf.shear_matrix(gamma1, 0.0)
    C = cf.transform(d**2 * np.eye(2), L)
    omega = max(omega_min, np.sqrt(0.5 * np.trace(C + g**2 * np.eye(2))))
    omega_g = np.hypot(omega, g)
    S = cf.weighted(C, omega_g)
    J4 = cf.gauss_j4(S)
    norm = np.trace(S) * omega_g**2
    e1 = (S[0, 0] - S[1, 1]) / np.trace(S)
    lam = (J4[0, 0, 0, 0] + 2 * J4[0, 0, 1, 1] + J4[1, 1, 1, 1]) / norm
    mu1 = (-J4[0, 0, 0, 0] + J4[1, 1, 1, 1]) / norm
    return e1 / (2 - e1**2 - lam / 2 - e1 * mu1 / 2)


def test_shear_estimate_of_a_round_galaxy_is_the_closed_form():
    out = what_if(2.0, (0.0, 0.0), 0.9, (0.0, 0.0), (0.05, 0.0))
    s = out["shear"]
    assert list(s["estimate"]) == ["this galaxy", "ring of 4", "ring of 4, exact moments"]
    expected = _closed_form_shear(2.0, 0.9, 0.05)
    assert abs(s["gamma1"][2] - expected) < 1e-8  # its omega_g has the star-measured g (5e-5 px off)
    assert abs(s["gamma1"][1] - expected) < 1e-4  # measured: pixel sampling only
    assert abs(s["gamma1"][0] - s["gamma1"][1]) < 1e-12  # a round galaxy is its own ring
    assert np.all(s["gamma1_input"] == 0.05) and np.all(s["gamma2_input"] == 0.0)
    assert_allclose(s["gamma1_error"], s["gamma1"] - 0.05, rtol=0, atol=1e-15)
    assert abs(expected - 0.05) < 1e-3  # the estimator itself is first order in the shear
    assert abs(s["gamma2"][1]) < 1e-10


def test_the_ring_removes_the_galaxy_s_own_shape():
    out = what_if(2.5, (0.4, 0.1), 0.9, (0.05, 0.0), (0.03, -0.02), phi=WF2_CORNER)
    s = out["shear"]
    # alone, e/G carries the intrinsic e / G ~ 0.4 / 1.3; the ring's <e>/G is the input shear
    assert abs(s["gamma1_error"][0]) > 0.1
    for row in (1, 2):
        assert abs(s["gamma1_error"][row]) < 3e-3 and abs(s["gamma2_error"][row]) < 3e-3, s
    # the chain against perfect corrections: well inside the regime they agree closely
    assert abs(s["gamma1"][1] - s["gamma1"][2]) < 1e-3 and abs(s["gamma2"][1] - s["gamma2"][2]) < 1e-3


def test_an_undersampled_psf_is_flagged():
    # A star of g = 0.6 px sampled at pixel centres: its measured radius is 2% small and its
    # ellipticity 20% large, and the corrections pass that on; at g = 0.9 px the same galaxy is fine.
    coarse = what_if(0.6, (0.0, 0.0), 0.6, (0.2, 0.0), (0.05, 0.0))
    assert _delta_e(coarse) > TOLERANCE and coarse["breakdown"], (_delta_e(coarse), coarse["explanation"])
    fine = what_if(0.9, (0.0, 0.0), 0.9, (0.2, 0.0), (0.05, 0.0))
    assert _delta_e(fine) < TOLERANCE and not fine["breakdown"], (_delta_e(fine), fine["explanation"])
