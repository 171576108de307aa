"""ksbcore.psf_quality: residuals of a fitted PSF-field model and their RMS against
fit order, on stars whose PSF moments are a known polynomial (closed form)."""

import numpy as np
import pytest

from ksbcore import psf_quality
from ksbcore.psffield import PSFFieldModel

from test_psffield import make_stars, truth_coefficients


def test_rms_of_a_constant_residual_and_its_error():
    # |de| = 0.05 everywhere: rms 0.05, standard error rms / sqrt(2 n); NaN rows are left out
    de1, de2 = np.r_[np.full(50, 0.03), np.nan], np.r_[np.full(50, -0.04), 0.0]
    value, error = psf_quality.rms(de1, de2)
    assert value == pytest.approx(0.05, rel=1e-12) and error == pytest.approx(0.05 / np.sqrt(100), rel=1e-12)
    assert all(np.isnan(psf_quality.rms([], [])))


def test_order_scan_finds_the_true_order_and_flags_unfittable_ones():
    rng = np.random.default_rng(7)
    stars = make_stars(truth_coefficients(2, rng, amplitude=0.1), 40, rng)  # noiseless, quadratic in x, y

    def fit(order):
        return PSFFieldModel.fit(stars, order=order)
    scan = psf_quality.order_scan(fit, range(0, 9))
    rms = dict(zip(scan["order"], scan["rms_fit"]))
    held = dict(zip(scan["order"], scan["rms_heldout"]))
    # orders >= 2 hold the truth: zero residuals in and out of the fit; lower orders miss it
    assert max(rms[2], rms[3], held[2], held[3]) < 1e-9, scan
    assert rms[0] > rms[1] > 1e-4 and held[1] > 1e-4, scan
    # order 8 has 45 terms for 40 stars a chip: it cannot be fitted, NaN rather than an error
    assert np.isnan(rms[8]) and np.isnan(held[8]), scan


def test_residual_tables_of_the_stars_used():
    rng = np.random.default_rng(8)
    stars = make_stars(truth_coefficients(1, rng), 30, rng, sigma=1e-3)
    stars["flags"][:5] = 1  # not used in the fit: not in either table
    fit, held = psf_quality.residual_tables(PSFFieldModel.fit(stars, order=1))
    assert len(fit) == len(held) == len(stars) - 5
    assert np.all(np.isfinite(held["de1"])) and set(held["fold"]) == set(range(5))
