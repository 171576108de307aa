"""The correction chain (stages d, a, i and the fourth-order correction) on
Gaussian galaxies, Gaussian PSFs and linear distortions, where every weighted
moment has a closed form (``closed_forms``)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from closed_forms import covariance, gauss_j4, moments, moments_table, psf_table, shear_matrix, transform, weighted
from ksbcore import flags as fl
from ksbcore.correct import c_tensor, correct, correct_stages
from ksbcore.distortion import phi_matrix
from ksbcore.errors import DataError
from ksbcore.psf import correct_psf_distortion, psf_moments
from ksbcore.shear import shear
from ksbcore.tensors import quad_tensor, quartic_tensor

G_PSF = 0.89  # px, the paper's PSF radius (section "Globular Clusters")


@pytest.fixture
def rng():
    return np.random.default_rng(2000)


def _psf(e1=0.0, e2=0.0, g=G_PSF):
    return g**2 * np.array([[1 + e1, e2], [e2, 1 - e1]])


def test_c_tensor_is_the_convolution_derivative(rng):
    """eq:c_tensor: dJ'/dP at P = 0 for a Gaussian (J' = S(Sigma + P)), by central differences."""
    Sigma = covariance(rng.uniform(1, 3, 5), rng.uniform(0, 0.5, 5), rng.uniform(0, 3, 5))
    omega = rng.uniform(1.5, 4, 5)
    J, J4 = moments(Sigma, omega)
    C = c_tensor(J, J4, omega)
    h = 1e-5
    for k, l in ((0, 0), (0, 1), (1, 1)):
        dP = np.zeros((2, 2))
        dP[k, l] = dP[l, k] = h
        numeric = (weighted(Sigma + dP, omega) - weighted(Sigma - dP, omega)) / (2 * h)
        analytic = C[..., k, l] + (C[..., l, k] if k != l else 0)
        assert_allclose(analytic, numeric, rtol=0, atol=1e-8, err_msg=f"C[..,{k},{l}]")


@pytest.mark.parametrize("method", ["improved", "paper"])
def test_round_psf_is_removed_exactly(rng, method):
    """Isotropic Gaussian PSF: stage i returns the omega_g-weighted intrinsic
    quadrupole exactly (eq:jij_icorrection), and with the improved method the
    fourth-order moments too."""
    n = 12
    Sigma = covariance(rng.uniform(0.8, 4, n), rng.uniform(0, 0.6, n), rng.uniform(0, np.pi, n))
    omega = np.maximum(2.0, np.sqrt(np.trace(Sigma, axis1=1, axis2=2) / 2))
    P = np.broadcast_to(_psf(), (n, 2, 2))
    J, J4 = moments(Sigma + P, omega)
    out = correct(moments_table(J, J4, omega), psf_table(P), stages="i", method=method)
    omega_g = np.sqrt(omega**2 + G_PSF**2)
    Jt, J4t = moments(Sigma, omega_g)
    assert_allclose(out["omega_g"], omega_g, rtol=1e-14)
    assert_allclose(quad_tensor(out), Jt, rtol=1e-11, atol=1e-12)
    if method == "improved":
        assert_allclose(quartic_tensor(out), J4t, rtol=1e-10, atol=1e-10)
    else:  # the unweighted approximation of eq:jijkl_correction is far off at omega ~ d
        assert np.abs(quartic_tensor(out) - J4t).max() > 0.1 * np.abs(J4t).max()


def test_anisotropic_residual_is_second_order_in_the_psf_ellipticity():
    """Gaussian galaxy (1-3 px) in an anisotropic Gaussian PSF, stages a then i:
    the result is the omega_g-weighted intrinsic moments up to a residual
    O((g^2 e^p)^2 / omega^2) (eq:jij_acorrection): halving e^p divides it by 4.
    Measured at g = 0.89, omega = 2, e = 0.3 (after the i stage, which amplifies
    it): 8e-4 px^2 on J and 3.4e-4 on e at |e^p| = 0.1."""
    sig = np.array([1.0, 2.0, 3.0])
    Sigma = covariance(sig, 0.3, 0.7)
    omega = 2.0
    omega_g = np.sqrt(omega**2 + G_PSF**2)
    Jt, J4t = moments(Sigma, omega_g)
    trace = np.trace(Jt, axis1=1, axis2=2)
    et = ((Jt[:, 0, 0] - Jt[:, 1, 1]) / trace, 2 * Jt[:, 0, 1] / trace)
    res = {}
    for ep in (0.1, 0.05):
        P = np.broadcast_to(_psf(ep * 0.6, ep * 0.8), (3, 2, 2))
        J, J4 = moments(Sigma + P, omega)
        out = correct(moments_table(J, J4, omega), psf_table(P), stages="ai")
        res[ep] = (np.abs(quad_tensor(out) - Jt).max(),
                   max(np.abs(out["e1"] - et[0]).max(), np.abs(out["e2"] - et[1]).max()),
                   np.abs(quartic_tensor(out) - J4t).max() / np.abs(J4t).max())
    (rJ, re, r4), (hJ, he, h4) = res[0.1], res[0.05]
    assert rJ < 1e-3 and re < 4e-4, res
    assert 3.5 < rJ / hJ < 4.5, res
    assert 3.0 < r4 / h4 < 4.5 and r4 < 1e-3, res


@pytest.mark.parametrize("method, expected, tol", [("paper", 0.01676, 2e-5), ("improved", 0.03000, 2e-5)])
def test_shear_of_one_round_galaxy(method, expected, tol):
    """Gaussian galaxy sigma = 2.56 px sheared by 0.03, round Gaussian PSF g = 0.89 px,
    omega = 2 px.  The improved chain recovers 0.0300 (0.029996; the rest is
    O(gamma^3)); the paper's fourth-order correction overestimates lambda, and
    G, so that it recovers 0.0168 (0.0171 if the spinors are normalised with the
    observed d'^2 instead of the corrected d^2)."""
    Sigma = transform(np.eye(2) * 2.56**2, shear_matrix(0.03, 0.0))[None]
    P = _psf()[None]
    J, J4 = moments(Sigma + P, 2.0)
    out = correct(moments_table(J, J4, 2.0), psf_table(P), stages="dai", method=method)
    result = shear(out)
    assert abs(result["gamma1"] - expected) < tol, f"{method}: gamma1 = {result['gamma1']:.5f}"
    assert abs(result["gamma2"]) < 1e-12


def _ring(rng, n_sizes=4, n_orient=8, e=0.3):
    sizes = np.repeat(rng.uniform(1.2, 3.5, n_sizes), n_orient)
    angles = np.tile(np.arange(n_orient) * np.pi / n_orient, n_sizes)
    return covariance(sizes, e, angles), sizes


def _observe(Sigma, gamma, P, phi, omega, omega_star=2.0):
    """Galaxies sheared, convolved and distorted exactly, plus the stars of the
    same PSF seen through the same camera, measured at omega_star."""
    A = np.eye(2) + phi
    obs = transform(transform(Sigma, shear_matrix(*gamma)) + P, A)
    J, J4 = moments(obs, omega)
    star_J, star_J4 = moments(transform(P, A), omega_star)
    stars = psf_moments(moments_table(star_J, star_J4, omega_star))
    return moments_table(J, J4, omega), correct_psf_distortion(stars, phi)


@pytest.mark.parametrize("method", ["improved", "paper"])
def test_ring_returns_the_input_shear(rng, method):
    """A ring of 8 orientations x 4 sizes (e = 0.3), sheared by +-gamma, in an
    anisotropic Gaussian PSF (|e^p| = 0.1), through a camera distortion
    (|gamma_cam| = 0.007, rho = 0.003), measured with omega = max(2, size), the PSF
    from stars through the same camera at omega* = 2: the improved chain returns
    the shear with |m| < 1e-3 (measured -4e-4: the O(gamma^2) and O((e^p)^2)
    terms neglected by the first-order corrections), an additive c < 5e-5 (the
    O(phi^2) distortion residual: 3e-5 here) and a PSF leakage
    alpha = dc/de^p below 1e-4.  The paper's fourth-order correction biases G,
    hence m, by tens of per cent; its unweighted distortion correction of J_ijkl
    (eq:jijkl_dcorrection) leaves a first-order error in phi that the C tensor
    of the a stage turns into a leakage alpha ~ 5e-4 (phi x e^p cross term)."""
    Sigma, sizes = _ring(rng)
    n = len(sizes)
    phi = np.broadcast_to(phi_matrix(0.004, 0.006, -0.004, 0.003), (n, 2, 2))
    omega = np.maximum(2.0, sizes)
    gamma = np.array([0.02, -0.015])

    def measure(gamma, ep):
        P = np.broadcast_to(_psf(*ep), (n, 2, 2))
        gal, psf = _observe(Sigma, gamma, P, phi, omega)
        r = shear(correct(gal, psf, phi=phi, method=method))
        assert r["n"] == n and r["n_rejected"] == 0
        return np.array([r["gamma1"], r["gamma2"]])

    ep = np.array([0.06, -0.08])
    plus, minus = measure(gamma, ep), measure(-gamma, ep)
    m = (plus - minus) / (2 * gamma) - 1
    c = (plus + minus) / 2
    alpha = (measure(0 * gamma, ep) - measure(0 * gamma, -ep)) / (2 * ep)
    if method == "improved":
        assert np.all(np.abs(m) < 1e-3), f"m = {m}"
    else:
        assert np.all(m < -0.15), f"m = {m}"
    assert np.all(np.abs(c) < 5e-5), f"c = {c}"
    assert np.all(np.abs(alpha) < (1e-4 if method == "improved" else 1e-3)), f"alpha = {alpha}"


def test_every_stage_is_kept(rng):
    Sigma, sizes = _ring(rng, 2, 4)
    n = len(sizes)
    phi = np.broadcast_to(phi_matrix(0.0, 0.01, 0.005, 0.0), (n, 2, 2))
    P = np.broadcast_to(_psf(0.05, 0.02), (n, 2, 2))
    gal, psf = _observe(Sigma, (0.01, 0.0), P, phi, 2.0)
    gal["x"] = np.arange(n, dtype=float)
    stages = correct_stages(gal, psf, phi=phi)
    assert list(stages) == ["raw", "d", "da", "dai"]
    assert_allclose(quad_tensor(stages["raw"]), quad_tensor(gal), rtol=0)
    only_d = correct(gal, psf, phi=phi, stages="d")
    assert_allclose(quad_tensor(stages["d"]), quad_tensor(only_d), rtol=0)
    assert np.all(np.isnan(stages["d"]["psf_g"])) and np.all(np.isfinite(stages["da"]["psf_g"]))
    assert_allclose(stages["da"]["omega_g"], 2.0) and np.all(stages["dai"]["omega_g"] > 2.0)
    last = correct(gal, psf, phi=phi)
    assert_allclose(last["e1"], stages["dai"]["e1"], rtol=0)
    assert all(list(table["x"]) == list(gal["x"]) for table in stages.values())
    assert set(["j11", "j2222", "omega_g", "d2", "e1", "e2", "lam", "mu1", "mu2", "nu1", "nu2",
                "flags"]) <= set(last.colnames)


def test_unweighted_moments_are_corrected_exactly():
    """omega -> inf (stars, unweighted moments): C -> identity and the i stage
    subtracts g^2, so d, a, i return Sigma exactly from Sigma + P (any P).  The
    first-order anisotropic correction of J_ijkl leaves exactly
    -3 P^a_(ij P^a_kl) (the 3 pairings), second order in P^a."""
    Sigma = covariance(np.array([1.5, 2.0, 0.5]), 0.3, 0.5)
    P = np.broadcast_to(_psf(0.1, -0.05), (3, 2, 2))
    Pa = P - G_PSF**2 * np.eye(2)
    J, J4 = moments(Sigma + P, np.inf)
    out = correct(moments_table(J, J4, np.inf), psf_table(P))
    assert list(out["flags"]) == [0, 0, 0]
    assert_allclose(quad_tensor(out), Sigma, rtol=1e-12, atol=1e-12)
    assert_allclose(quartic_tensor(out), gauss_j4(Sigma) - gauss_j4(Pa), rtol=1e-12, atol=1e-12)
    assert np.all(np.isinf(out["omega_g"])) and np.all(out["lam"] == 0)


def test_flags_propagate():
    """Bad moments stay flagged; a flagged PSF gives PSF_INVALID from stage a on;
    a galaxy smaller than the PSF fails the i stage (CORRECTION_FAILED), NaN after."""
    n = 4
    Sigma = np.broadcast_to(np.eye(2) * 2.0, (n, 2, 2)).copy()
    Sigma[3] = np.eye(2) * 0.3
    P = np.broadcast_to(_psf(), (n, 2, 2))
    J, J4 = moments(Sigma + P, 2.0)
    gal = moments_table(J, J4, 2.0)
    gal["flags"][1] = fl.EDGE
    psf = psf_table(P)
    psf["flags"][2] = fl.PSF_INVALID
    gal["j11"][3] = 0.5  # below g_omega^2 = 0.63 px^2: not a resolved source
    gal["j22"][3] = 0.5
    stages = correct_stages(gal, psf)
    dai = stages["dai"]
    assert list(dai["flags"]) == [0, fl.EDGE, fl.PSF_INVALID, fl.CORRECTION_FAILED]
    assert stages["da"]["flags"][3] == 0 and stages["d"]["flags"][2] == 0
    assert np.isfinite(dai["e1"][0]) and np.all(np.isnan(dai["e1"][1:]))
    assert np.isfinite(stages["d"]["e1"][2]) and np.isnan(stages["da"]["e1"][2])


def test_bad_arguments():
    J = np.eye(2)[None] * 3.0
    gal = moments_table(J, gauss_j4(J), 2.0)
    psf = psf_table(_psf()[None])
    with pytest.raises(DataError, match="stages"):
        correct(gal, psf, stages="ia")
    with pytest.raises(DataError, match="psf table"):
        correct(gal, None, stages="a")
    with pytest.raises(DataError, match="rows"):
        correct(gal, psf_table(np.broadcast_to(_psf(), (2, 2, 2))))
    with pytest.raises(DataError, match="phi"):
        correct(gal, psf, phi=np.zeros((3, 2, 2)))
    with pytest.raises(DataError, match="method"):
        correct(gal, psf, method="ksb")
    del gal["omega"]
    with pytest.raises(DataError, match="omega"):
        correct(gal, psf)


def test_improved_method_needs_only_the_psf_quadrupole(rng):
    """The improved chain reads p11, p12, p22 and flags only (a PSF model may
    carry no fourth-order moments); the paper's reads p1111 ... p2222 too."""
    n = 6
    Sigma = covariance(rng.uniform(1, 3, n), rng.uniform(0, 0.5, n), rng.uniform(0, np.pi, n))
    omega = np.full(n, 2.0)
    P = np.broadcast_to(_psf(0.05, -0.02), (n, 2, 2))
    J, J4 = moments(Sigma + P, omega)
    full = psf_table(P)
    quad_only = full[["p11", "p12", "p22", "flags"]]
    a = correct(moments_table(J, J4, omega), full, stages="ai")
    b = correct(moments_table(J, J4, omega), quad_only, stages="ai")
    for col in ("j11", "j12", "j22", "j1111", "j2222", "e1", "e2", "lam"):
        assert_allclose(b[col], a[col], rtol=0, atol=0)
    with pytest.raises(DataError, match="p1111"):
        correct(moments_table(J, J4, omega), quad_only, stages="ai", method="paper")
