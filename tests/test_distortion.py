"""Distortion corrections (eq:d_tensor, eq:jij_dcorrection, eq:jijkl_dcorrection)
against elliptical Gaussians mapped exactly by ``A = I + phi``."""

import itertools
import math

import numpy as np
import pytest
from numpy.testing import assert_allclose

from closed_forms import covariance, moments, transform
from ksbcore.distortion import (
    d_tensor,
    distort_moments,
    phi_components,
    phi_matrix,
    sixth_moment_contraction,
    undistort_moments,
)
from ksbcore.shapes import ellipticity
from ksbcore.tensors import symmetrize


@pytest.fixture
def rng():
    return np.random.default_rng(20000)


def _population(rng, n=40):
    Sigma = covariance(rng.uniform(1.0, 4.0, n), rng.uniform(0.0, 0.6, n), rng.uniform(0, np.pi, n))
    phi = phi_matrix(*rng.normal(0, 1, (4, n)))  # unit amplitude, scaled in the tests
    omega = rng.uniform(1.5, 4.0, n)
    return Sigma, phi, omega


def test_phi_matrix_round_trip():
    phi = phi_matrix(0.01, 0.02, -0.03, 0.004)
    assert_allclose(phi, [[0.03, -0.026], [-0.034, -0.01]], rtol=0, atol=1e-15)
    comps = phi_components(phi)
    assert_allclose([comps[k] for k in ("kappa", "gamma1", "gamma2", "rho")], [0.01, 0.02, -0.03, 0.004],
                    rtol=0, atol=1e-15)


def test_circular_unweighted_source_gets_twice_the_shear():
    """eq:epsilon_phi: a round unweighted source distorted by phi has e = 2 gamma
    to first order; the first-order J' = d^2 (I + phi + phi^T) gives exactly
    2 gamma / (1 + 2 kappa), the kappa factor being second order."""
    phi = phi_matrix(0.003, 1e-4, -2e-4, 0.002)
    J, J4 = moments(np.eye(2) * 4.0, np.inf)
    Jd, _ = distort_moments(J[None], J4[None], phi[None], np.inf)
    e1, e2 = ellipticity(Jd)
    assert_allclose([e1[0], e2[0]], np.array([2e-4, -4e-4]) / 1.006, rtol=1e-12, atol=0, err_msg=f"e = {e1}, {e2}")


def test_d_tensor_is_the_derivative(rng):
    """D_ijkl(J) = dJ'_ij/dphi_kl at phi = 0, by central differences on the exact map."""
    Sigma, _, omega = _population(rng, 6)
    J, J4 = moments(Sigma, omega)
    D = d_tensor(J, J4, omega)
    h = 1e-5
    for k, l in itertools.product(range(2), repeat=2):
        dphi = np.zeros((2, 2))
        dphi[k, l] = h
        plus, _ = moments(transform(Sigma, np.eye(2) + dphi), omega)
        minus, _ = moments(transform(Sigma, np.eye(2) - dphi), omega)
        numeric = (plus - minus) / (2 * h)
        assert_allclose(D[..., k, l], numeric, rtol=0, atol=1e-7,
                        err_msg=f"D[..,{k},{l}] vs finite differences")


def test_fourth_order_weighted_response_is_the_derivative(rng):
    """The improved fourth-order response (with the closed sixth moments) is
    the exact derivative of a Gaussian's weighted J_ijkl; the paper's
    unweighted form is not (it misses a term of relative size ~ J/omega^2)."""
    Sigma, phi, omega = _population(rng, 6)
    J, J4 = moments(Sigma, omega)
    h = 1e-5
    plus = moments(transform(Sigma, np.eye(2) + h * phi), omega)[1]
    minus = moments(transform(Sigma, np.eye(2) - h * phi), omega)[1]
    numeric = (plus - minus) / (2 * h)
    improved = (distort_moments(J, J4, h * phi, omega)[1] - J4) / h
    paper = (distort_moments(J, J4, h * phi, omega, method="paper")[1] - J4) / h
    scale = np.abs(numeric).max()
    assert np.abs(improved - numeric).max() < 1e-6 * scale, np.abs(improved - numeric).max()
    assert np.abs(paper - numeric).max() > 0.05 * scale


@pytest.mark.parametrize("method", ["improved", "paper"])
def test_correction_residual_is_second_order(rng, method):
    """A known phi applied exactly is undone to O(phi^2): halving phi divides
    the residual by 4 (quadrupole; fourth order with the improved method)."""
    Sigma, phi, omega = _population(rng)
    truth = moments(Sigma, omega)
    residual = []
    for amp in (0.02, 0.01):
        Jo, J4o = moments(transform(Sigma, np.eye(2) + amp * phi), omega)
        J, J4 = undistort_moments(Jo, J4o, amp * phi, omega, method=method)
        residual.append((np.abs(J - truth[0]).max(), np.abs(J4 - truth[1]).max()))
    (r2, r4), (h2, h4) = residual
    assert 3.5 < r2 / h2 < 4.5, f"quadrupole residual {r2:.3g} -> {h2:.3g}"
    assert r2 < 5 * 0.02**2 * 16, r2  # |J| <~ 16 px^2
    if method == "improved":
        assert 3.5 < r4 / h4 < 4.5, f"fourth-order residual {r4:.3g} -> {h4:.3g}"
    else:  # the unweighted approximation leaves a first-order error when weighted
        assert 1.8 < r4 / h4 < 2.2, f"fourth-order residual {r4:.3g} -> {h4:.3g}"


def test_unweighted_forms_agree_and_are_second_order(rng):
    """omega -> inf: both methods are eq:jij_dcorrection/eq:jijkl_dcorrection
    with omega -> inf, exact to first order for unweighted moments."""
    Sigma, phi, _ = _population(rng)
    truth = moments(Sigma, np.inf)
    res = []
    for amp in (0.02, 0.01):
        Jo, J4o = moments(transform(Sigma, np.eye(2) + amp * phi), np.inf)
        Jp, J4p = undistort_moments(Jo, J4o, amp * phi, np.inf, method="paper")
        Ji, J4i = undistort_moments(Jo, J4o, amp * phi, np.inf, method="improved")
        assert_allclose(Ji, Jp, rtol=1e-14, atol=0)
        assert_allclose(J4i, J4p, rtol=1e-14, atol=0)
        res.append((np.abs(Jp - truth[0]).max(), np.abs(J4p - truth[1]).max()))
    for k, name in enumerate(("J", "J4")):
        ratio = res[0][k] / res[1][k]
        assert 3.5 < ratio < 4.5, f"{name}: residual ratio {ratio:.3f} ({res[0][k]:.3g} -> {res[1][k]:.3g})"


def test_sixth_moment_contraction_matches_brute_force(rng):
    """The contraction of the closure 15 J4_(.. J_..) - 30 J_(..J..J..) with a
    symmetric A, against the rank-6 tensor symmetrised by brute force, for a
    non-Gaussian (random symmetric) J4."""
    Sigma = covariance(2.0, 0.3, 0.4)
    J = Sigma
    J4 = symmetrize(rng.normal(size=(2, 2, 2, 2)), 4) + 3 * symmetrize(np.einsum("ij,kl->ijkl", J, J), 4)
    A = rng.normal(size=(2, 2))
    A = A + A.T

    def sym6(T):
        return sum(np.transpose(T, p) for p in itertools.permutations(range(6))) / math.factorial(6)

    J6 = 15 * sym6(np.einsum("ijkl,mn->ijklmn", J4, J)) - 30 * sym6(np.einsum("ij,kl,mn->ijklmn", J, J, J))
    brute = np.einsum("mn,mnijkl->ijkl", A, J6)
    assert_allclose(sixth_moment_contraction(A, J, J4), brute, rtol=1e-12, atol=1e-12)
