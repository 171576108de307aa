"""ksbcore.shapes and ksbcore.tensors against closed forms."""

import numpy as np
import pytest

from ksbcore import shapes, tensors


def gaussian_moments(sigma):
    """Moments of a Gaussian of covariance sigma: J = sigma, J_ijkl = 3 sigma_(ij sigma_kl)."""
    return sigma, 3 * tensors.sym_outer(sigma, sigma)


def elliptical(a, b, alpha):
    R = shapes.rotation_matrix(alpha)
    return R @ np.diag([a**2, b**2]) @ R.T


def test_axes_and_ellipticity_of_a_rotated_ellipse():
    J = elliptical(3.0, 1.5, 0.4)[None]
    a, b, alpha = shapes.axes(J)
    np.testing.assert_allclose([a[0], b[0], alpha[0]], [3.0, 1.5, 0.4], rtol=0, atol=1e-12)
    e1, e2 = shapes.ellipticity(J)
    mod = (9 - 2.25) / (9 + 2.25)
    np.testing.assert_allclose([e1[0], e2[0]], [mod * np.cos(0.8), mod * np.sin(0.8)], rtol=0, atol=1e-12)
    np.testing.assert_allclose(shapes.d2(J), 0.5 * (9 + 2.25))


def test_spinors_of_a_round_gaussian():
    # Round Gaussian sigma^2 I: J1111 = J2222 = 3 s^4, J1122 = s^4, so lambda = 8 s^4 / (2 s^2 w^2).
    s2, omega = 2.0, 1.7
    J, J4 = gaussian_moments(s2 * np.eye(2)[None])
    sp = shapes.spinors(J, J4, omega)
    np.testing.assert_allclose(sp["lam"], 8 * s2**2 / (2 * s2 * omega**2))
    for key in ("mu1", "mu2", "nu1", "nu2"):
        np.testing.assert_allclose(sp[key], 0, atol=1e-12)


@pytest.mark.parametrize("phi", [0.3, -1.1, np.pi / 2])
def test_rotation_properties(phi):
    # A non-Gaussian 4th-order tensor so that nu is non-zero.
    rng = np.random.default_rng(5)
    J = elliptical(2.0, 1.2, 0.3)[None]
    J4 = tensors.symmetrize(rng.normal(size=(1, 2, 2, 2, 2)), 4) + 3 * tensors.sym_outer(J, J)
    Jr, J4r = shapes.rotate_tensor(J, phi, 2), shapes.rotate_tensor(J4, phi, 4)
    before, after = shapes.shape_columns(J, J4, 2.0), shapes.shape_columns(Jr, J4r, 2.0)
    # The frame rotates by +phi, so spin-l components turn by -l phi (eq:r_matrix convention).
    for (a, b), spin in ((("e1", "e2"), 2), (("mu1", "mu2"), 2), (("nu1", "nu2"), 4)):
        expect = shapes.rotate_spinor(before[a], before[b], spin, phi)
        np.testing.assert_allclose([after[a], after[b]], expect, rtol=0, atol=1e-12)
    for key in ("d2", "lam"):
        np.testing.assert_allclose(after[key], before[key], rtol=1e-12)


def test_rotated_ellipticity_radial_and_tangential():
    # A radial stretch at polar angle p has e = (cos 2p, sin 2p): e1r = 1, e2r = 0.
    p = np.linspace(-np.pi, np.pi, 13)
    x, y = 399.5 + 100 * np.cos(p), 399.5 + 100 * np.sin(p)
    e1r, e2r = shapes.rotate_ellipticity(np.cos(2 * p), np.sin(2 * p), x, y)
    np.testing.assert_allclose(e1r, 1, atol=1e-12)
    np.testing.assert_allclose(e2r, 0, atol=1e-12)
    e1r, _ = shapes.rotate_ellipticity(-np.cos(2 * p), -np.sin(2 * p), x, y)
    np.testing.assert_allclose(e1r, -1, atol=1e-12)


def test_ellipticity_from_rotated_inverts_the_rotation():
    # closed form: a radial ellipse at polar angle p has e = |e| (cos 2p, sin 2p); a clockwise
    # swirl (e2r < 0) at p = 0 is stretched along the -45 deg diagonal, e = (0, e2r)
    p = np.linspace(-np.pi, np.pi, 13)
    e1, e2 = shapes.ellipticity_from_rotated(0.4, 0.0, p)
    np.testing.assert_allclose(e1, 0.4 * np.cos(2 * p), atol=1e-12)
    np.testing.assert_allclose(e2, 0.4 * np.sin(2 * p), atol=1e-12)
    np.testing.assert_allclose(shapes.ellipticity_from_rotated(0.0, -0.3, 0.0), (0.0, -0.3), atol=1e-12)
    rng = np.random.default_rng(3)
    e1r, e2r = rng.uniform(-0.8, 0.8, (2, 50))
    x, y = rng.uniform(0, 800, (2, 50))
    back = shapes.rotate_ellipticity(*shapes.ellipticity_from_rotated(e1r, e2r, shapes.polar_angle(x, y)), x, y)
    np.testing.assert_allclose(back, (e1r, e2r), atol=1e-12)


def test_axis_ratio_of_an_ellipse():
    # an ellipse of radii a, b at angle alpha has J = R diag(a^2, b^2) R^T, so its ellipticity
    # (eq:epsilon_def) must give back b / a and alpha
    for a, b, alpha in ((3.0, 1.5, 0.4), (2.0, 2.0, 0.0), (5.0, 0.5, -1.2)):
        e1, e2 = shapes.ellipticity(elliptical(a, b, alpha)[None])
        q, angle = shapes.axis_ratio(e1, e2)
        assert q[0] == pytest.approx(b / a, rel=1e-12)
        if a != b:
            assert np.cos(2 * (angle[0] - alpha)) == pytest.approx(1.0, abs=1e-12)
    assert shapes.axis_ratio(1.0, 0.0)[0] == 0.0 and np.isnan(shapes.axis_ratio(1.2, 0.0)[0])


def test_tensor_columns_round_trip():
    rng = np.random.default_rng(1)
    J4 = tensors.symmetrize(rng.normal(size=(3, 2, 2, 2, 2)), 4)
    J = tensors.symmetrize(rng.normal(size=(3, 2, 2)), 2)
    np.testing.assert_allclose(tensors.quartic_tensor(tensors.quartic_columns(J4)), J4, rtol=0, atol=1e-14)
    np.testing.assert_array_equal(tensors.quad_tensor(tensors.quad_columns(J, "p"), "p"), J)


def test_symmetrizer_matches_its_definition():
    # delta_[ij delta_kl] = (d_ij d_kl + d_ik d_jl + d_il d_jk) / 3
    d = np.eye(2)
    expect = (np.einsum("ij,kl->ijkl", d, d) + np.einsum("ik,jl->ijkl", d, d) + np.einsum("il,jk->ijkl", d, d)) / 3
    np.testing.assert_allclose(tensors.sym_outer(d, d), expect)


def test_positive_definite():
    J = np.array([[[1.0, 0.5], [0.5, 1.0]], [[1.0, 2.0], [2.0, 1.0]], [[np.nan, 0], [0, 1]]])
    np.testing.assert_array_equal(shapes.is_positive_definite(J), [True, False, False])
