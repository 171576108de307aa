"""measure_deconvolved (ksbcore.exact) against closed forms.

Gaussian galaxies ``N(c, Sigma)`` in a Gaussian PSF or a two-Gaussian PSF with a
shifted, differently elongated wing (not Gaussian, with coma), sampled at pixel
centres, have intrinsic weighted moments ``S = (Sigma^-1 + omega_t^-2 I)^-1``
and ``3 S_(ij S_kl)`` about the intrinsic centroid ``c`` (tests/closed_forms.py).
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from closed_forms import covariance, moments
from ksbcore import correct, flags as fl, measure_deconvolved, shear
from ksbcore.exact import psf_radius2
from ksbcore.tensors import quad_tensor, quartic_tensor

from test_deconvolve import N, _gauss, _observed, _psf_fine, _psf_parts


def _psf(kind):
    p = _psf_fine(kind)
    return p / p.sum()


def assert_pulls_near_one(clean, cx, cy, psf, ref, rng, sigma=3.0, realisations=40):
    """e1_err, e2_err of measure_deconvolved through ``psf`` (an image or a field) are
    right: over noise realisations the pulls against the noiseless ``ref`` have rms 0.9-1.1."""
    pulls = []
    for _ in range(realisations):
        noisy = clean + rng.normal(0, sigma, clean.shape)
        out = measure_deconvolved(noisy, cx, cy, 2.0, psf, omega_t=2.6, stamp_size=48, variance=sigma**2)
        assert not np.any(out["flags"])
        pulls.append([(out["e1"] - ref["e1"]) / out["e1_err"], (out["e2"] - ref["e2"]) / out["e2_err"]])
    rms = np.sqrt(np.mean(np.square(pulls), axis=(0, 2)))
    assert np.all((rms > 0.9) & (rms < 1.1)), rms


@pytest.mark.parametrize("kind", ["gauss", "wings"])
def test_intrinsic_moments_of_gaussian_galaxies(kind):
    """Galaxies of 1.2-3 px at random sub-pixel centres, measured from a start 0.4 px off:
    moments to 1e-6 relative and the intrinsic centroid to 1e-6 px."""
    rng = np.random.default_rng(3)
    omega_t = 2.5
    sizes = (1.2, 2.0, 3.0)
    Sigmas = [covariance(s, 0.35, 0.9 + k) for k, s in enumerate(sizes)]
    centres = [(60.0 + 100 * k + rng.uniform(-0.5, 0.5), 60.0 + rng.uniform(-0.5, 0.5)) for k in range(3)]
    image = sum(_observed(kind, Sig, [c], (120, 320)) for Sig, c in zip(Sigmas, centres))
    out = measure_deconvolved(image, [c[0] + 0.4 for c in centres], [c[1] - 0.3 for c in centres], 2.0,
                              _psf(kind), omega_t=omega_t)
    assert list(out["flags"]) == [0, 0, 0]
    J, J4 = moments(np.array(Sigmas), omega_t)
    assert_allclose(quad_tensor(out), J, rtol=1e-6, atol=1e-8)
    assert_allclose(quartic_tensor(out), J4, rtol=1e-5, atol=1e-7)
    assert_allclose(np.stack([out["x"], out["y"]], -1), centres, atol=1e-6)
    assert_allclose(out["omega"], omega_t) and assert_allclose(out["omega_t"], omega_t)
    assert np.all(out["stamp"] >= 15 * omega_t)


def test_omega_t_from_the_psf_radius():
    """omega_t = sqrt(omega^2 + g^2), g^2 of the PSF image from its weighted moments at
    omega* = 2 px inverted as a Gaussian: exact for a Gaussian PSF (g^2 = trace P / 2)."""
    P = _psf_parts("gauss")[0][1]
    assert_allclose(psf_radius2(_psf("gauss"), N), 0.5 * np.trace(P), rtol=1e-9)
    image = _observed("gauss", covariance(2.0, 0.2, 0.3), [(60.2, 59.9)], (120, 120))
    out = measure_deconvolved(image, [60.0], [60.0], [3.0], _psf("gauss"))
    assert_allclose(out["omega_t"], np.sqrt(9.0 + 0.5 * np.trace(P)), rtol=1e-9)


def test_unresolved_and_bad_pixels_are_flagged():
    """A stamp narrower than 15 omega_t, and an omega_t whose kernel leaves the pixel
    band, are flagged DECONVOLUTION_UNRESOLVED (the old kernels returned wrong
    numbers there with flags = 0); stamps off the image, across its edge, with a
    NaN or a masked pixel are flagged and hold NaN."""
    psf = _psf("wings")
    image = _observed("wings", covariance(2.0, 0.2, 0.3), [(100.3, 100.1)], (200, 200))
    ok = measure_deconvolved(image, [100.0], [100.0], 2.0, psf, omega_t=3.2)
    assert ok["flags"][0] == 0 and ok["stamp"][0] >= 15 * 3.2
    narrow = measure_deconvolved(image, [100.0], [100.0], 2.0, psf, omega_t=3.5, stamp_size=48)
    assert narrow["flags"][0] == fl.DECONVOLUTION_UNRESOLVED
    sharp = measure_deconvolved(image, [100.0], [100.0], 2.0, psf, omega_t=1.0)
    assert sharp["flags"][0] & fl.DECONVOLUTION_UNRESOLVED
    bad = image.copy()
    bad[90, 95] = np.nan
    mask = np.zeros(image.shape, bool)
    mask[110, 101] = True
    out = measure_deconvolved(bad, [100.0, 8.0, np.nan], [100.0, 100.0, 5.0], 2.0, psf, omega_t=2.5)
    assert list(out["flags"]) == [fl.NONFINITE, fl.EDGE, fl.OFF_IMAGE]
    assert np.all(np.isnan(out["e1"])) and np.all(np.isnan(out["j11"]))
    masked = measure_deconvolved(image, [100.0], [100.0], 2.0, psf, omega_t=2.5, mask=mask)
    assert masked["flags"][0] == fl.MASKED


def test_errors_have_unit_pulls():
    """150 galaxies (S/N ~ 40) in the wing PSF, 40 noise realisations: the rms of
    (e - e_noiseless) / e_err is within 0.9-1.1 for both components."""
    rng = np.random.default_rng(5)
    psf = _psf("wings")
    n_side = 10
    pitch = 48
    Sig = covariance(2.0, 0.3, 0.5)
    centres = [(pitch * (i + 0.5) + rng.uniform(-0.5, 0.5), pitch * (j + 0.5) + rng.uniform(-0.5, 0.5))
               for i in range(n_side) for j in range(n_side)]
    clean = 3000 * _observed("wings", Sig, centres, (n_side * pitch, n_side * pitch))
    cx, cy = np.array(centres).T
    ref = measure_deconvolved(clean, cx, cy, 2.0, psf, omega_t=2.6, stamp_size=48)
    assert_pulls_near_one(clean, cx, cy, psf, ref, rng)


def test_correct_and_shear_take_the_table():
    image = _observed("wings", covariance(2.0, 0.2, 0.3), [(60.2, 59.9), (160.0, 60.3)], (120, 220))
    out = measure_deconvolved(image, [60.0, 160.0], [60.0, 60.0], 2.0, _psf("wings"), omega_t=2.5)
    camera = correct(out, stages="d", phi=np.zeros((2, 2, 2)))
    assert_allclose(camera["e1"], out["e1"], rtol=1e-12)
    result = shear(camera)
    assert result["n"] == 2 and np.isfinite(result["G"])


def _field_image(centres, Sig, shape, scale=1.0):
    """Galaxies N(c, Sig) through a PSF that varies linearly across the image from the
    Gaussian PSF (x = 0) to the wing PSF (x = nx - 1): the PSF field of order 1 whose
    terms are (gauss + wings)/2 and (wings - gauss)/2 (Legendre P_1(u) = u)."""
    nx = shape[1]
    image = np.zeros(shape)
    for c in centres:
        f = c[0] / (nx - 1)
        image += scale * ((1 - f) * _observed("gauss", Sig, [c], shape) + f * _observed("wings", Sig, [c], shape))
    return image


def _linear_field(shape):
    from ksbcore.epsf import PixelPSFField

    a, b = _psf("gauss"), _psf("wings")
    terms = np.stack([(a + b) / 2, (b - a) / 2, np.zeros_like(a)])
    return PixelPSFField(terms, 1, N, a.shape[0] // N, shape)


def test_a_varying_psf_field_is_deconvolved_at_each_galaxy():
    """Through a PSF field whose PSF changes from Gaussian to winged across the image, the
    intrinsic moments are exact at every position (the transfer function is built at each
    galaxy from the field's terms), and with noise the errors have unit pulls there too."""
    rng = np.random.default_rng(11)
    shape = (240, 480)
    Sig = covariance(2.0, 0.3, 0.5)
    centres = [(40.0 + 50 * i + rng.uniform(-0.5, 0.5), 40.0 + 50 * j + rng.uniform(-0.5, 0.5))
               for i in range(9) for j in range(4)]
    clean = _field_image(centres, Sig, shape, scale=3000.0)
    field = _linear_field(shape)
    cx, cy = np.array(centres).T
    # the PSF is the field's at the input positions: give the centres
    ref = measure_deconvolved(clean, cx, cy, 2.0, field, omega_t=2.6, stamp_size=48)
    assert not np.any(ref["flags"])
    J, J4 = moments(np.array([Sig] * len(centres)), 2.6)
    assert_allclose(quad_tensor(ref), J, rtol=1e-6, atol=1e-8)
    assert_allclose(quartic_tensor(ref), J4, rtol=1e-5, atol=1e-7)
    assert_allclose(np.stack([ref["x"], ref["y"]], -1), centres, atol=1e-6)
    # the one PSF of the image's centre is wrong away from it: the field is what makes it exact
    middle = measure_deconvolved(clean, cx, cy, 2.0, field.evaluate([239.5], [119.5])[0], omega_t=2.6,
                                 stamp_size=48)
    assert np.abs(np.asarray(middle["j11"]) / J[:, 0, 0] - 1).max() > 1e-3
    assert_pulls_near_one(clean, cx, cy, field, ref, rng)
