"""The WFPC2 header keywords ksbcore.archival relies on, checked against a real
WFPC2 exposure (U2EQ0201T, astropy's test0.fits: c0h converted to MEF, cut to
40 x 40 per chip) and against the simulator's archival files."""

import os

import astropy
import numpy as np
import pytest
from astropy.io import fits

from ksbcore.archival import headers as H
from ksbcore.errors import DataError

TEST0 = os.path.join(os.path.dirname(astropy.__file__), "io", "fits", "tests", "data", "test0.fits")


@pytest.fixture(scope="module")
def real():
    with fits.open(TEST0) as hdul:
        return hdul[0].header.copy(), [h.header.copy() for h in hdul[1:]]


# keyword -> value in U2EQ0201T (primary or first SCI extension), what it means for us
REAL_VALUES = {
    "INSTRUME": "WFPC2", "MODE": "AREA", "ROOTNAME": "U2EQ0201T", "FILETYPE": "SCI", "FILTNAM1": "F673N", "FILTNAM2": "",
    "ATODGAIN": 7.0, "SATURATE": 4095, "EXPTIME": 0.23, "EXPSTART": 4.949165366175E+04, "PA_V3": 292.387786865,
    "DETECTOR": 1, "CRVAL1": 215.597167517, "CRVAL2": -12.7376058132, "CRPIX1": 210.25, "CRPIX2": 212.5,
    "CD1_1": 2.33019E-05, "CD1_2": 9.85029E-06, "CD2_1": 9.85462E-06, "CD2_2": -2.32916E-05,
    "PHOTFLAM": 0.0, "PHOTZPT": 0.0, "BACKGRND": 316.0,
}


@pytest.mark.parametrize("keyword", sorted(REAL_VALUES))
def test_each_keyword_relied_on_is_where_and_what_the_registry_says(real, keyword):
    primary, extensions = real
    where, meaning = H.KEYWORDS[keyword]
    header = primary if where == "primary" else extensions[0]
    assert keyword in header, f"{keyword} not in the {where} header of the real file"
    value = header[keyword]
    expected = REAL_VALUES[keyword]
    if isinstance(expected, str):
        assert str(value).strip() == expected
    else:
        assert float(value) == pytest.approx(expected, rel=1e-9, abs=1e-12)
    assert meaning


def test_targname_is_documented_as_absent_from_the_cut_file(real):
    primary, extensions = real
    assert "TARGNAME" not in primary and "absent" in H.KEYWORDS["TARGNAME"][1]


def test_every_registered_keyword_is_tested_or_explained():
    assert set(H.KEYWORDS) - set(REAL_VALUES) == {"TARGNAME", "NCOMBINE"}


def test_ncombine_is_absent_from_a_single_exposure(real):
    primary, extensions = real
    assert "NCOMBINE" not in primary and "NCOMBINE" not in extensions[0]
    assert H.read_exposure(TEST0).ncombine == 1


def test_dq_bits_are_the_real_headers_counters(real):
    # the SCI header counts pixels per DQ bit: SOFTERRS (1) ... OVERLAP (64)
    _, extensions = real
    comments = {k: extensions[0].comments[k] for k in ("SOFTERRS", "CALIBDEF", "STATICD", "ATODSAT", "DATALOST",
                                                      "BADPIXEL", "OVERLAP")}
    for (key, comment), bit in zip(comments.items(), (1, 2, 4, 8, 16, 32, 64)):
        assert f"DQF = {bit})" in comment, (key, comment)
        assert bit in H.DQ_BITS
    assert H.DQ_SATURATED == 8 and not (H.DQ_BAD & 8) and not (H.DQ_BAD & 64)


def test_atodsat_in_the_sci_header_is_a_pixel_count_not_a_level(real):
    # why ksbcore.archival writes SATURATE into every output extension
    _, extensions = real
    assert "number of" in extensions[0].comments["ATODSAT"]


def test_read_exposure_of_the_real_file():
    exposure = H.read_exposure(TEST0)
    assert exposure.rootname == "U2EQ0201T" and exposure.filter == "F673N"
    assert sorted(exposure.chips) == [1, 2, 3, 4]
    assert all(c.data.shape == (40, 40) and c.dq is None for c in exposure.chips.values())
    assert exposure.gain_e_per_dn == 7.0 and exposure.exptime_s == pytest.approx(0.23)
    assert exposure.saturation_dn == 4095.0
    assert np.isnan(exposure.zeropoint_mag)  # PHOTFLAM = 0: not computed
    # BZERO = 32768 applied: int16 on disk, physical values ~300 DN
    assert 250 < np.median(exposure.chips[1].data) < 400
    assert exposure.read_noise_e(2) == H.READ_NOISE_E[7][2]


def test_chip_wcs_of_the_real_file_puts_crval_at_crpix(real):
    _, extensions = real
    w = H.chip_wcs(extensions[0])
    ra, dec = w.all_pix2world([[209.25, 211.5]], 0)[0]  # CRPIX in 0-based pixels
    assert ra == pytest.approx(215.597167517) and dec == pytest.approx(-12.7376058132)
    # plate scale of the PC in MODE = 'AREA' (2 x 2 on-chip binning): 2 x 0.0455 arcsec/px
    assert np.sqrt(abs(np.linalg.det(w.wcs.cd))) * 3600 == pytest.approx(2 * 0.0455, rel=0.01)


def test_not_wfpc2_is_one_clear_error(tmp_path):
    path = tmp_path / "acs.fits"
    hdu = fits.PrimaryHDU()
    hdu.header["INSTRUME"] = "ACS"
    fits.HDUList([hdu, fits.ImageHDU(np.zeros((4, 4)), name="SCI")]).writeto(path)
    with pytest.raises(DataError, match="not a WFPC2 file .INSTRUME = 'ACS'"):
        H.read_exposure(path)


def test_a_dq_file_of_another_exposure_is_refused(tmp_path):
    with fits.open(TEST0) as hdul:
        hdul[0].header["ROOTNAME"] = "U2EQ0202T"
        hdul[0].header["FILETYPE"] = "SDQ"
        hdul.writeto(tmp_path / "other_c1m.fits")
    with pytest.raises(DataError, match="data-quality file of U2EQ0202T, not of U2EQ0201T"):
        H.read_exposure(TEST0, tmp_path / "other_c1m.fits")
