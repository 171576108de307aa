"""PSF moments from star moments (eq:pij_correction, eq:pijkl_correction, the
exact Gaussian inversion) and their camera correction, against closed forms."""

import numpy as np
import pytest
from astropy.table import Table
from numpy.testing import assert_allclose

from closed_forms import covariance, gauss_j4, moments, moments_table, psf_table, transform, weighted
from ksbcore import flags as fl
from ksbcore.distortion import phi_matrix
from ksbcore.errors import DataError
from ksbcore.psf import correct_psf_distortion, invert_star_moments, psf_moments, psf_size_ellipticity
from ksbcore.tensors import quad_tensor, quartic_tensor


@pytest.fixture
def rng():
    return np.random.default_rng(1995)


def _mixture(amps, covs, omega):
    """Weighted moments of a sum of concentric Gaussians (a PSF with wings).

    ``int N(x; C) w(x) dx = N(0; C + omega^2 I)``, so each component keeps
    that amplitude and the weighted covariance ``(C^-1 + omega^-2)^-1``.
    """
    covs = np.asarray(covs)
    amps = np.asarray(amps, dtype=float)
    if np.isinf(omega):
        c, S = amps, covs
    else:
        c = amps / np.sqrt(np.linalg.det(covs + omega**2 * np.eye(2)))
        S = weighted(covs, omega)
    J = np.einsum("q,qij->ij", c, S) / c.sum()
    J4 = np.einsum("q,qijkl->ijkl", c, gauss_j4(S)) / c.sum()
    return J, J4


def test_size_ellipticity_decomposition():
    """eq:pij_decomp: P = g^2 [[1 + e1, e2], [e2, 1 - e1]]."""
    g, e1, e2 = psf_size_ellipticity([0.89**2 * 1.1], [0.89**2 * 0.05], [0.89**2 * 0.9])
    assert_allclose([g[0], e1[0], e2[0]], [0.89, 0.1, 0.05], rtol=1e-12)
    g, e1, e2 = psf_size_ellipticity(-1.0, 0.0, 0.0)
    assert np.isnan(g) and np.isnan(e1) and np.isnan(e2)


def test_improved_is_exact_for_gaussian_stars(rng):
    """A Gaussian PSF of covariance P weighted at omega*: J* = (P^-1 + omega*^-2)^-1;
    the improved inversion returns P and P_ijkl = 3 P_(ij P_kl) to 1e-10."""
    n = 30
    P = covariance(rng.uniform(0.6, 1.5, n), rng.uniform(0, 0.25, n), rng.uniform(0, np.pi, n))
    omega = rng.uniform(1.0, 4.0, n)
    J, J4 = moments(P, omega)
    for kurtosis in (False, True):
        out = psf_moments(moments_table(J, J4, omega), method="improved", kurtosis=kurtosis)
        assert_allclose(quad_tensor(out, "p"), P, rtol=1e-10, atol=0)
        assert_allclose(quartic_tensor(out, "p"), gauss_j4(P), rtol=1e-10, atol=0)
    assert np.all(out["flags"] == 0)
    assert_allclose(out["omega_star"], omega, rtol=0)


def test_paper_series_loses_three_percent_of_g2():
    """eq:pij_correction for a round Gaussian g = 0.89 px at omega* = 2 px:
    with s^2 = (g^-2 + omega^-2)^-1 the series gives s^2 + s^4/omega^2 =
    0.770 px^2 instead of g^2 = 0.792 px^2, 2.7% short (O(g^6/omega^4))."""
    g, omega = 0.89, 2.0
    J, J4 = moments(np.eye(2)[None] * g**2, omega)
    table = moments_table(J, J4, omega)
    paper = psf_moments(table, omega, method="paper")
    improved = psf_moments(table, omega)
    s2 = 1 / (1 / g**2 + 1 / omega**2)
    assert_allclose(paper["p11"][0], s2 + s2**2 / omega**2, rtol=1e-12)
    loss = 1 - paper["g"][0] ** 2 / g**2
    assert 0.025 < loss < 0.03, f"paper series loses {loss:.4f} of g^2"
    assert abs(improved["g"][0] - g) < 1e-10, improved["g"][0]
    # eq:pijkl_correction is the weighted moment itself
    assert_allclose(quartic_tensor(paper, "p"), J4, rtol=0)


def test_kurtosis_term_on_a_psf_with_wings():
    """A PSF with a 5% wide wing (two concentric Gaussians): the first-order
    kurtosis terms make the improved inversion better than the paper's series
    at every omega*, and both converge to the unweighted moments as omega* grows;
    the pure Gaussian inversion ignores the kurtosis and is worse at large omega*."""
    covs = [covariance(0.8, 0.1, 0.3), covariance(1.6, 0.2, 1.0)]
    amps = [0.95, 0.05]
    P_true, P4_true = _mixture(amps, covs, np.inf)
    errors = {}
    for omega in (2.0, 4.0, 8.0):
        J, J4 = _mixture(amps, covs, omega)
        for name, kw in {"paper": dict(method="paper"), "gauss": dict(method="improved"),
                         "kurt": dict(method="improved", kurtosis=True)}.items():
            P, P4 = invert_star_moments(J[None], J4[None], omega, **kw)
            errors[name, omega] = (np.abs(P[0] - P_true).max() / np.abs(P_true).max(),
                                   np.abs(P4[0] - P4_true).max() / np.abs(P4_true).max())
    for omega in (2.0, 4.0, 8.0):
        assert errors["kurt", omega][0] < 0.6 * errors["paper", omega][0], errors
        assert errors["kurt", omega][1] < 0.6 * errors["paper", omega][1], errors
    assert errors["paper", 8.0][0] < 0.02 * errors["paper", 2.0][0], errors  # ~ omega^-4
    assert errors["gauss", 8.0][0] > 5 * errors["paper", 8.0][0], errors


def test_inversion_fails_for_a_star_as_wide_as_its_weight():
    """J* must stay below omega*^2; otherwise PSF_INVALID and NaN."""
    omega = 2.0
    J = np.array([np.eye(2) * 4.5, np.eye(2) * 0.6])
    table = moments_table(J, gauss_j4(J), omega)
    out = psf_moments(table)
    assert out["flags"][0] & fl.PSF_INVALID and np.isnan(out["p11"][0]) and np.isnan(out["g"][0])
    assert out["flags"][1] == 0 and np.isfinite(out["p11"][1])


def test_bad_star_moments_propagate():
    J = np.array([np.eye(2) * 0.6] * 3)
    table = moments_table(J, gauss_j4(J), 2.0, x=[1.0, 2.0, 3.0], chip=[2, 3, 4])
    table["flags"] = [0, fl.EDGE, fl.STAR_REJECTED]
    out = psf_moments(table)
    assert list(out["flags"]) == [0, fl.EDGE | fl.PSF_INVALID, fl.STAR_REJECTED]
    assert np.isnan(out["p11"][1]) and np.isfinite(out["p11"][2])
    assert list(out["x"]) == [1.0, 2.0, 3.0] and list(out["chip"]) == [2, 3, 4]


def test_bad_arguments():
    J = np.array([np.eye(2) * 0.6])
    table = moments_table(J, gauss_j4(J), 2.0)
    with pytest.raises(DataError, match="method"):
        psf_moments(table, method="nope")
    with pytest.raises(DataError, match="omega_star"):
        psf_moments(table, -1.0)
    with pytest.raises(DataError, match="j1111"):
        psf_moments(Table({"j11": [1.0]}), 2.0)
    with pytest.raises(DataError, match="phi"):
        correct_psf_distortion(psf_table(J), np.zeros((3, 2, 2)))


def test_camera_correction_of_psf_moments(rng):
    """Unweighted PSF moments distorted exactly by A = I + phi are restored to
    O(phi^2) (eq:jij_dcorrection, eq:jijkl_dcorrection, omega -> inf)."""
    n = 20
    P = covariance(rng.uniform(0.7, 1.1, n), rng.uniform(0, 0.2, n), rng.uniform(0, np.pi, n))
    phi = phi_matrix(*rng.normal(0, 1, (4, n)))
    residual = []
    for amp in (0.01, 0.005):
        Pd = transform(P, np.eye(2) + amp * phi)
        table = psf_table(Pd, gauss_j4(Pd))
        table["omega_star"] = 2.0
        out = correct_psf_distortion(table, amp * phi)
        residual.append((np.abs(quad_tensor(out, "p") - P).max(),
                         np.abs(quartic_tensor(out, "p") - gauss_j4(P)).max()))
        g, e1, e2 = psf_size_ellipticity(P[:, 0, 0], P[:, 0, 1], P[:, 1, 1])
        assert_allclose(out["e1"], e1, rtol=0, atol=30 * amp**2)  # |phi_ij| up to ~3 amp
        assert "omega_star" in out.colnames
    for k in range(2):
        ratio = residual[0][k] / residual[1][k]
        assert 3.5 < ratio < 4.5, f"residual {residual[0][k]:.3g} -> {residual[1][k]:.3g}"
