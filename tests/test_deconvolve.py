"""Deconvolved-weight moments (ksbcore.deconvolve) against closed forms: Gaussian
galaxies in Gaussian and two-Gaussian PSFs, sampled at pixel centres, have
intrinsic weighted moments S = (Sigma^-1 + omega_t^-2)^-1, 3 S_(ij S_kl)."""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from closed_forms import covariance, moments
from ksbcore import flags as fl
from ksbcore.deconvolve import DeconvolvedWeight, deconvolved_moments, interlace_stars
from ksbcore.errors import DataError
from ksbcore.tensors import quad_tensor, quartic_tensor

N = 4  # oversampling
S = 48  # stamp side, px


def _gauss(C, x, y, x0=0.0, y0=0.0):
    """Density of N((x0, y0), C) at (x, y)."""
    Ci = np.linalg.inv(C)
    dx, dy = x - x0, y - y0
    q = Ci[0, 0] * dx**2 + 2 * Ci[0, 1] * dx * dy + Ci[1, 1] * dy**2
    return np.exp(-0.5 * q) / (2 * np.pi * np.sqrt(np.linalg.det(C)))


def _psf_parts(kind):
    """(amplitude, covariance, centre) of the PSF components."""
    core = covariance(0.8, 0.12, 0.4)
    if kind == "gauss":
        return [(1.0, core, (0.0, 0.0))]
    # a 15% wide, differently elongated and slightly off-centre wing: not Gaussian, with coma
    return [(0.85, core, (0.0, 0.0)), (0.15, covariance(2.2, 0.3, 1.2), (0.25, -0.15))]


def _psf_fine(kind):
    u = (np.arange(N * S) - N * S // 2) / N
    X, Y = np.meshgrid(u, u)
    return sum(a * _gauss(C, X, Y, *c) for a, C, c in _psf_parts(kind))


def _observed(kind, Sigma, centres, shape):
    """Galaxies N(centre, Sigma) convolved with the PSF, sampled at pixel centres."""
    yy, xx = np.indices(shape, dtype=float)
    image = np.zeros(shape)
    for (cx, cy) in centres:
        for a, C, c in _psf_parts(kind):
            image += a * _gauss(Sigma + C, xx, yy, cx + c[0], cy + c[1])
    return image


@pytest.mark.parametrize("kind", ["gauss", "wings"])
def test_intrinsic_moments_are_recovered(kind):
    """Elliptical Gaussian galaxies of 1.2-3 px in a Gaussian or a two-Gaussian
    PSF with a shifted wing: the deconvolved moments are the intrinsic moments
    at omega_t (to 1e-6 relative; pixel sampling of sigma >= 1 px Gaussians is
    exact to ~exp(-2 pi^2 sigma^2)), and the intrinsic centroid is found."""
    rng = np.random.default_rng(7)
    omega_t = 2.5
    kernel = DeconvolvedWeight(_psf_fine(kind), N, omega_t)
    sizes = [1.2, 2.0, 3.0]
    results = []
    for size in sizes:
        Sigma = covariance(size, 0.35, 0.9)
        centres = [(60.3 + rng.uniform(-0.5, 0.5), 60.0 + rng.uniform(-0.5, 0.5))]
        image = _observed(kind, Sigma, centres, (120, 120))
        out = deconvolved_moments(image, [60.0], [60.0], kernel)
        J, J4 = moments(Sigma[None], omega_t)
        assert out["flags"][0] == 0
        assert_allclose(quad_tensor(out), J, rtol=1e-6, atol=1e-8, err_msg=f"{kind} size {size}")
        assert_allclose(quartic_tensor(out), J4, rtol=1e-5, atol=1e-7, err_msg=f"{kind} size {size}")
        assert_allclose([out["x"][0], out["y"][0]], centres[0], rtol=0, atol=1e-6)
        assert_allclose(out["omega"], omega_t)
        results.append(out)


def test_camera_distortion_is_removed_exactly():
    """A galaxy seen through a camera map A = I + phi (|phi| ~ 0.05, far beyond
    first order) in the observed PSF: with ``phi`` the kernels return the
    undistorted galaxy's moments exactly."""
    from ksbcore.distortion import phi_matrix

    phi = phi_matrix(0.03, 0.04, -0.02, 0.01)
    A = np.eye(2) + phi
    Sigma = covariance(2.0, 0.35, 0.9)
    image = _observed("wings", A @ Sigma @ A.T, [(60.2, 59.7)], (120, 120))
    omega_t = 2.5
    out = deconvolved_moments(image, [60.0], [60.0], DeconvolvedWeight(_psf_fine("wings"), N, omega_t, phi=phi))
    J, J4 = moments(Sigma[None], omega_t)
    assert_allclose(quad_tensor(out), J, rtol=1e-6, atol=1e-8)
    assert_allclose(quartic_tensor(out), J4, rtol=1e-5, atol=1e-7)
    assert_allclose([out["x"][0], out["y"][0]], [60.2, 59.7], rtol=0, atol=1e-6)
    plain = deconvolved_moments(image, [60.0], [60.0], DeconvolvedWeight(_psf_fine("wings"), N, omega_t))
    assert np.abs(quad_tensor(plain) - J).max() > 0.05  # the camera's effect is there without phi


def test_interlaced_stars_are_the_fine_psf():
    """Stars at the N x N grid of phases interlace into the fine samples."""
    parts = _psf_parts("wings")
    yy, xx = np.indices((S, S), dtype=float)
    phases, stamps = [], []
    for kb in range(N):
        for ka in range(N):
            a, b = ka / N, kb / N
            phases.append((a, b))
            stamps.append(sum(w * _gauss(C, xx, yy, S // 2 + a + c[0], S // 2 + b + c[1]) for w, C, c in parts))
    fine = interlace_stars(stamps, phases, N)
    expected = _psf_fine("wings")
    expected = expected / (expected.sum() / N**2)
    assert_allclose(fine, expected, rtol=0, atol=1e-12 * expected.max())
    with pytest.raises(DataError, match="phases"):
        interlace_stars(stamps, phases[:-1] + [(0.1, 0.0)], N)


@pytest.mark.parametrize("omega_t, size, folded", [(2.5, None, False), (1.3, None, True), (2.5, 64, False)])
def test_gaussian_psf_kernel_is_the_rrg_weight(omega_t, size, folded):
    """For a Gaussian PSF P, K_1 * p = w_{omega_t} makes K_1 a Gaussian of
    covariance omega_t^2 I - P (normalised): RRG's weight when P is round.
    Checked on both paths (central band only, and folded aliases for a
    narrow weight) and with a zero-padded PSF."""
    P = np.eye(2) * 0.8**2
    u = (np.arange(N * S) - N * S // 2) / N
    X, Y = np.meshgrid(u, u)
    kernel = DeconvolvedWeight(_gauss(P, X, Y), N, omega_t, size=size)
    assert (kernel.out_of_band >= 1e-6) == folded, kernel.out_of_band
    assert kernel.S == (size or S)
    K = kernel.at_pixels([(0, 0), (2, 0)], np.array([[0.3, -0.2]]))[0]
    offs = np.fft.fftfreq(kernel.S, d=1.0 / kernel.S)
    mx, my = np.meshgrid(offs, offs)
    expected = _gauss(np.eye(2) * omega_t**2 - P, mx - 0.3, my + 0.2)
    assert_allclose(K[0], expected, rtol=0, atol=1e-9 * expected.max())
    assert np.all(np.isfinite(K[1]))


def test_flags():
    kernel = DeconvolvedWeight(_psf_fine("gauss"), N, 2.5)
    image = _observed("gauss", np.eye(2) * 2.0, [(30.0, 30.0), (100.0, 30.0)], (70, 140))
    image[30, 98] = np.nan
    out = deconvolved_moments(image, [30.0, 100.0, 5.0, np.nan], [30.0, 30.0, 5.0, 3.0], kernel)
    assert list(out["flags"]) == [0, fl.NONFINITE, fl.EDGE, fl.OFF_IMAGE], list(out["flags"])
    assert np.isfinite(out["e1"][0]) and np.all(np.isnan(out["e1"][1:]))
    with pytest.raises(DataError, match="omega_t"):
        DeconvolvedWeight(_psf_fine("gauss"), N, -1.0)
    with pytest.raises(DataError, match="square"):
        DeconvolvedWeight(np.ones((10, 12)), N, 2.0)
