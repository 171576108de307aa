"""ksbcore.validity: the PSF of the validity simulation (section "validity") and its table."""

import numpy as np
import pytest
from astropy.table import Table

from ksbcore import instrument, validity, wfpc2
from ksbcore.errors import DataError
from ksbcore.psffield import PSFFieldModel


def _constant_psf_field(p11, p12, p22, chips=(1, 2, 3, 4)):
    """A PSF-field model that is the same Gaussian everywhere (order 0)."""
    rng = np.random.default_rng(0)
    n = 20 * len(chips)
    fourth = {"p1111": 3 * p11**2, "p1112": 3 * p11 * p12, "p1122": p11 * p22 + 2 * p12**2,
              "p1222": 3 * p12 * p22, "p2222": 3 * p22**2}
    return PSFFieldModel.fit(Table({"x": rng.uniform(0, 799, n), "y": rng.uniform(0, 799, n),
                                    "chip": np.repeat(chips, 20), "p11": np.full(n, p11), "p12": np.full(n, p12),
                                    "p22": np.full(n, p22), **{k: np.full(n, v) for k, v in fourth.items()},
                                    "flags": np.zeros(n, int)}), order=0)


def test_the_gaussian_psf_is_the_fitted_moments_at_the_reference_position():
    assert wfpc2.WFPC2.reference_position() == (2, 100.0, 100.0)  # the paper: WF2, pixel (100, 100)
    model = _constant_psf_field(0.8, 0.02, 0.78)
    assert validity.validity_psf("gaussian", model) == pytest.approx((0.8, 0.02, 0.78), rel=1e-12)
    camera = instrument.Camera("VALIDITYCAM", (64, 32), 0.1, chips=(1,))
    assert camera.reference_position() == (1, 31.5, 15.5)  # the centre of its first science chip
    with pytest.raises(DataError, match="no optical PSF model of VALIDITYCAM"):
        validity.validity_psf("optics", model, instrument=camera)
    with pytest.raises(DataError, match="needs the fitted PSF"):
        validity.validity_psf("gaussian")
    with pytest.raises(DataError, match="expected 'optics' or 'gaussian'"):
        validity.validity_psf("airy", model)


def test_a_round_gaussian_psf_is_corrected_exactly_and_the_table_is_kept():
    # the method is exact for Gaussians: Delta e(0) and f(e) vanish but for numerics
    model = _constant_psf_field(0.8, 0.0, 0.8)
    table = validity.validity_table("gaussian", omega_star=2.0, omega_min=2.0, method="improved", fitted_psf=model)
    assert sorted(set(np.asarray(table["d"]))) == list(validity.SIZES)
    assert np.nanmax(np.abs(table["de0_1"])) < 2e-3 and np.nanmax(np.abs(table["f"])) < 5e-3, table
    again = validity.validity_table("gaussian", omega_star=2.0, omega_min=2.0, method="improved", fitted_psf=model)
    assert again is table
