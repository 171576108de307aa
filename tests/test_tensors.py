"""The closed forms over independent components (ksbcore.tensors, the hot path
of ksbcore.correct and ksbcore.distortion) against the generic full-tensor
path: einsum products and the 24-permutation symmetriser of eq:symmetrizer,
written out here as the corrections were first implemented."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from ksbcore.correct import anisotropic_components, c_tensor, isotropic_components
from ksbcore.distortion import distortion_response, sixth_contraction_form, sixth_moment_contraction
from ksbcore.shapes import component_shape_columns, shape_columns
from ksbcore.tensors import (
    form_directional,
    form_hessian_contraction,
    form_product,
    from_form,
    quad_components,
    quad_dot,
    quad_from_components,
    quad_matrix_sym,
    quartic_components,
    quartic_contraction,
    quartic_from_components,
    sym_outer,
    symmetrize,
    to_form,
)

N = 64
OUTER = "...ij,...kl->...ijkl"


@pytest.fixture
def rng():
    return np.random.default_rng(13)


def _random(rng, n=N):
    """Random positive-definite J, a random fully symmetric J4 (not Gaussian),
    a random symmetric matrix and a random general one."""
    L = rng.normal(size=(n, 2, 2))
    J = L @ np.swapaxes(L, 1, 2) + 0.5 * np.eye(2)
    J4 = symmetrize(rng.normal(size=(n, 2, 2, 2, 2)), 4) + 3 * symmetrize(np.einsum(OUTER, J, J), 4)
    S = rng.normal(size=(n, 2, 2))
    S = S + np.swapaxes(S, 1, 2)
    A = rng.normal(size=(n, 2, 2))
    omega = rng.uniform(1.5, 4, n)
    return J, J4, S, A, omega


# --- the generic path (einsum and the permutation symmetriser) ---------------------

def _inv2(omega):
    return (1.0 / np.asarray(omega, float) ** 2)[..., None, None, None, None]


def generic_sixth(A, J, J4):
    A = 0.5 * (A + np.swapaxes(A, -1, -2))
    A_J = np.einsum("...mn,...mn->...", A, J)[..., None, None, None, None]
    A_J4 = np.einsum("...mn,...mnkl->...kl", A, J4)
    JA = np.einsum("...im,...mn->...in", J, A)
    JAJ = np.einsum("...in,...nj->...ij", JA, J)
    term4 = (A_J * J4 + 6 * symmetrize(np.einsum(OUTER, A_J4, J), 4)
             + 8 * symmetrize(np.einsum("...in,...njkl->...ijkl", JA, J4), 4))
    term2 = A_J * 3 * symmetrize(np.einsum(OUTER, J, J), 4) + 12 * symmetrize(np.einsum(OUTER, JAJ, J), 4)
    return term4 - 2 * term2


def generic_distortion_response(J, J4, phi, omega, method):
    eye = np.eye(2)
    D = (np.einsum("ki,...jl->...ijkl", eye, J) + np.einsum("kj,...il->...ijkl", eye, J)
         + _inv2(omega) * (np.einsum(OUTER, J, J) - J4))
    dJ = np.einsum("...ijkl,...kl->...ij", D, phi)
    dJ4 = 4 * symmetrize(np.einsum("...lm,...mijk->...ijkl", phi, J4), 4)
    if method == "improved":
        phi_J = np.einsum("...mn,...mn->...", phi, J)[..., None, None, None, None]
        dJ4 = dJ4 + _inv2(omega) * (J4 * phi_J - generic_sixth(phi, J, J4))
    return dJ, dJ4


def generic_anisotropic(J, J4, Pa, omega, method):
    J_out = J - np.einsum("...ijkl,...kl->...ij", c_tensor(J, J4, omega), Pa)
    if method == "paper":
        return J_out, J4
    inv2 = _inv2(omega)
    Pa_J = np.einsum("...mn,...mn->...", Pa, J)[..., None, None, None, None]
    dJ4 = (6 * sym_outer(Pa, J) - 4 * inv2 * symmetrize(np.einsum("...im,...mjkl->...ijkl", Pa, J4), 4)
           + 0.5 * inv2**2 * (generic_sixth(Pa, J, J4) - J4 * Pa_J))
    return J_out, J4 - dJ4


def generic_isotropic_improved(J, J4, g, omega):
    g2, omega2 = g**2, omega**2
    g_w2 = 1.0 / (1.0 / g2 + 1.0 / omega2)
    s = (g_w2 / g2)[:, None, None]
    gw = g_w2[:, None, None]
    delta = np.broadcast_to(np.eye(2), J.shape)
    J4_out = (J4 - 6 * gw[..., None, None] * sym_outer(delta, J)
              + 3 * gw[..., None, None] ** 2 * sym_outer(delta, delta)) / s[..., None, None] ** 4
    return (J - gw * np.eye(2)) / s**2, J4_out


# --- the tests ---------------------------------------------------------------------

def test_components_round_trip(rng):
    J, J4, *_ = _random(rng)
    assert_allclose(quad_from_components(quad_components(J)), J, rtol=0, atol=0)
    assert_allclose(quartic_from_components(quartic_components(J4)), J4, rtol=1e-15, atol=1e-14)  # J4 symmetric to rounding
    assert_allclose(from_form(to_form(quartic_components(J4))), quartic_components(J4), rtol=1e-15)


def test_form_product_is_the_symmetrised_outer_product(rng):
    J, _, S, _, _ = _random(rng)
    closed = from_form(form_product(to_form(quad_components(S)), to_form(quad_components(J))))
    assert_allclose(quartic_from_components(closed), sym_outer(S, J), rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("symmetric", [True, False])
def test_form_directional_is_the_symmetrised_contraction(rng, symmetric):
    """Form of 4 A_m[l J_ijk]m is (A^T u) . grad J4(u), for any A (phi is not symmetric)."""
    _, J4, S, A, _ = _random(rng)
    M = S if symmetric else A
    generic = 4 * symmetrize(np.einsum("...lm,...mijk->...ijkl", M, J4), 4)
    closed = from_form(form_directional(np.swapaxes(M, 1, 2), to_form(quartic_components(J4))))
    assert_allclose(quartic_from_components(closed), generic, rtol=1e-13, atol=1e-12)


def test_hessian_contraction_lowers_the_rank(rng):
    """A_mn T_mnijkl of a symmetrised rank-6 outer product = A : grad grad T(u) / 30."""
    J, J4, S, _, _ = _random(rng, 3)
    J6 = symmetrize(np.einsum("...ijkl,...mn->...ijklmn", J4, J), 6)
    generic = np.einsum("...mn,...mnijkl->...ijkl", S, J6)
    closed = from_form(form_hessian_contraction(S, form_product(to_form(quartic_components(J4)),
                                                                to_form(quad_components(J))))) / 30
    assert_allclose(quartic_from_components(closed), generic, rtol=1e-12, atol=1e-12)


def test_small_contractions(rng):
    J, J4, S, A, _ = _random(rng)
    j2, j4 = quad_components(J), quartic_components(J4)
    assert_allclose(quad_dot(j2, A), np.einsum("...ij,...ij->...", J, A), rtol=1e-13, atol=1e-13)
    assert_allclose(quad_from_components(quartic_contraction(j4, A)),
                    np.einsum("...ijkl,...kl->...ij", J4, A), rtol=1e-13, atol=1e-13)
    assert_allclose(quad_from_components(quad_matrix_sym(j2, A)), J @ A + np.swapaxes(A, 1, 2) @ J,
                    rtol=1e-14, atol=1e-14)


@pytest.mark.parametrize("symmetric", [True, False])
def test_sixth_moment_contraction_closed_form(rng, symmetric):
    J, J4, S, A, _ = _random(rng)
    M = S if symmetric else A
    assert_allclose(sixth_moment_contraction(M, J, J4), generic_sixth(M, J, J4), rtol=1e-12, atol=1e-11)
    closed = sixth_contraction_form(M, to_form(quad_components(J)), to_form(quartic_components(J4)))
    assert_allclose(quartic_from_components(from_form(closed)), generic_sixth(M, J, J4), rtol=1e-12, atol=1e-11)


@pytest.mark.parametrize("method", ["improved", "paper"])
@pytest.mark.parametrize("unweighted", [False, True])
def test_distortion_response_closed_form(rng, method, unweighted):
    J, J4, _, A, omega = _random(rng)
    phi = 0.05 * A
    if unweighted:
        omega = np.full(N, np.inf)
    dJ, dJ4 = distortion_response(quad_components(J), quartic_components(J4), phi, omega, method)
    gJ, gJ4 = generic_distortion_response(J, J4, phi, omega, method)
    assert_allclose(quad_from_components(dJ), gJ, rtol=1e-12, atol=1e-13)
    assert_allclose(quartic_from_components(dJ4), gJ4, rtol=1e-12, atol=1e-12)
    # one phi for every object, as a (2, 2) array
    dJ1, dJ41 = distortion_response(quad_components(J), quartic_components(J4), phi[0], omega, method)
    gJ1, gJ41 = generic_distortion_response(J, J4, np.broadcast_to(phi[0], phi.shape), omega, method)
    assert_allclose(quartic_from_components(dJ41), gJ41, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("method", ["improved", "paper"])
def test_anisotropic_correction_closed_form(rng, method):
    J, J4, S, _, omega = _random(rng)
    Pa = 0.1 * (S - 0.5 * np.trace(S, axis1=1, axis2=2)[:, None, None] * np.eye(2))  # traceless
    j2, j4 = anisotropic_components(quad_components(J), quartic_components(J4), Pa, omega, method=method)
    gJ, gJ4 = generic_anisotropic(J, J4, Pa, omega, method)
    assert_allclose(quad_from_components(j2), gJ, rtol=1e-13, atol=1e-13)
    assert_allclose(quartic_from_components(j4), gJ4, rtol=1e-12, atol=1e-11)


def test_isotropic_correction_closed_form(rng):
    J, J4, _, _, omega = _random(rng)
    g = rng.uniform(0.5, 1.5, N)
    j2, j4, omega_g = isotropic_components(quad_components(J), quartic_components(J4), g, omega)
    gJ, gJ4 = generic_isotropic_improved(J, J4, g, omega)
    assert_allclose(omega_g, np.sqrt(omega**2 + g**2), rtol=1e-15)
    assert_allclose(quad_from_components(j2), gJ, rtol=1e-13, atol=1e-13)
    assert_allclose(quartic_from_components(j4), gJ4, rtol=1e-12, atol=1e-11)


def test_isotropic_paper_closed_form(rng):
    J, J4, S, _, omega = _random(rng)
    P = S @ S + np.eye(2)
    P4 = 3 * sym_outer(P, P)
    g = np.sqrt(0.5 * np.trace(P, axis1=1, axis2=2))
    _, j4, _ = isotropic_components(quad_components(J), quartic_components(J4), g, omega, method="paper",
                                    p2=quad_components(P), p4=quartic_components(P4),
                                    j2_conv=quad_components(J), j4_conv=quartic_components(J4))
    generic = J4 - P4 - 6 * sym_outer(P, J) + 6 * sym_outer(P, P)  # eq:jijkl_correction
    assert_allclose(quartic_from_components(j4), generic, rtol=1e-12, atol=1e-11)


def test_component_shape_columns(rng):
    J, J4, _, _, omega = _random(rng)
    closed = component_shape_columns(quad_components(J), quartic_components(J4), omega)
    generic = shape_columns(J, J4, omega)
    assert list(closed) == list(generic)
    for name in generic:
        assert_allclose(closed[name], generic[name], rtol=1e-14, atol=0, err_msg=name)
