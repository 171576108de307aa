"""Tests of ksbcore.diagnostics against closed forms and the paper's numbers."""

import numpy as np
import pytest
from astropy.table import Table
from numpy.testing import assert_allclose

from ksbcore import diagnostics as dg
from ksbcore.flags import CENTROID_NOT_CONVERGED, STAR_REJECTED

C = 399.5


def ring(radius, n=64):
    phi = np.linspace(0, 2 * np.pi, n, endpoint=False)
    return C + radius * np.cos(phi), C + radius * np.sin(phi), phi


# --- radial profiles and chip statistics ---------------------------------------

@pytest.mark.parametrize("amplitude", [0.1, -0.05])
def test_radial_profile_of_radial_field(amplitude):
    """e = A (cos 2phi, sin 2phi) is radial (A > 0) or tangential: e1r = A, e2r = 0
    in every bin (section HST, rotated ellipticity)."""
    xs, ys, phis = zip(*(ring(r) for r in (50.0, 150.0, 250.0, 350.0)))
    x, y, phi = np.concatenate(xs), np.concatenate(ys), np.concatenate(phis)
    prof = dg.radial_profile(x, y, amplitude * np.cos(2 * phi), amplitude * np.sin(2 * phi), bins=4, rmax=400)
    assert_allclose(prof["e1r"], amplitude, rtol=0, atol=1e-12, err_msg=f"e1r {list(prof['e1r'])}")
    assert_allclose(prof["e2r"], 0.0, rtol=0, atol=1e-12, err_msg=f"e2r {list(prof['e2r'])}")
    assert list(prof["n"]) == [64] * 4
    assert_allclose(prof["r"], [50, 150, 250, 350])
    assert_allclose(prof["r_mean"], [50, 150, 250, 350], atol=1e-9)


def test_radial_profile_swirl_is_e2r():
    """A field rotated 45 degrees from radial is an anti-clockwise swirl: e2r > 0."""
    x, y, phi = ring(200.0)
    prof = dg.radial_profile(x, y, -0.07 * np.sin(2 * phi), 0.07 * np.cos(2 * phi), bins=[0, 400])
    assert_allclose([prof["e1r"][0], prof["e2r"][0]], [0.0, 0.07], atol=1e-12)


def test_radial_profile_errors_are_standard_errors():
    """On the +x axis (phi = 0) e1r = e1; three values 0.1, 0.2, 0.3 have mean 0.2
    and standard error 0.1 / sqrt(3); empty bins are NaN, single objects have NaN errors."""
    x = C + np.array([10.0, 20.0, 30.0, 150.0])
    y = np.full(4, C)
    prof = dg.radial_profile(x, y, [0.1, 0.2, 0.3, 0.5], [0.0, 0.0, 0.0, 0.0], bins=[0, 100, 200, 300])
    assert_allclose(prof["e1r"][0], 0.2, atol=1e-12)
    assert_allclose(prof["e1r_err"][0], 0.1 / np.sqrt(3), atol=1e-12)
    assert prof["n"][1] == 1 and np.isnan(prof["e1r_err"][1])
    assert prof["n"][2] == 0 and np.isnan(prof["e1r"][2])


def test_radial_profile_ignores_nonfinite():
    x = C + np.array([10.0, 20.0])
    prof = dg.radial_profile(x, [C, C], [0.1, np.nan], [0.0, 0.0], bins=1, rmax=100)
    assert prof["n"][0] == 1 and prof["e1r"][0] == pytest.approx(0.1)


def test_chip_statistics_closed_form():
    """Objects on the +x axis: e1r = e1; sigma_e^2 = <e1^2 + e2^2>/2 (tab:stats note b);
    objects off the requested chips or non-finite are ignored."""
    x = C + np.array([10.0, 20.0, 30.0, 40.0, 50.0])
    y = np.full(5, C)
    e1 = np.array([0.3, -0.3, 0.3, -0.3, 0.9])
    e2 = np.array([0.0, 0.0, 0.0, np.nan, 0.0])
    chip = np.array([2, 3, 4, 2, 1])
    s = dg.chip_statistics(e1, e2, x, y, chip)
    assert s["n"] == 3
    assert_allclose([s["e1"], s["e1r"], s["e2"], s["e2r"]], [0.1, 0.1, 0.0, 0.0], atol=1e-12)
    assert_allclose(s["sigma_e"], 0.3 / np.sqrt(2), atol=1e-12)
    assert_allclose(s["e1_err"], np.std([0.3, -0.3, 0.3], ddof=1) / np.sqrt(3), atol=1e-12)


# --- simple models ----------------------------------------------------------------

def test_comb_model_limits():
    """eq:comb: d' = g gives the star ellipticity, d' -> infinity gives 2 gamma."""
    e_star, gamma = np.array([-0.05, 0.02]), np.array([0.004, -0.001])
    assert_allclose(dg.comb_model(0.89, 0.89, e_star, gamma), e_star, atol=1e-15)
    assert_allclose(dg.comb_model(1e8, 0.89, e_star, gamma), 2 * gamma, atol=1e-15)
    # half-way in (g/d')^2 is the mean of the two limits
    assert_allclose(dg.comb_model(0.89 * np.sqrt(2), 0.89, e_star, gamma), 0.5 * (e_star + 2 * gamma), atol=1e-15)


def test_reduction_factors_reproduce_the_paper():
    """Section Strip: <d'> = 1.26, 2.16 px with g = 0.89 px give f_d = 0.50, 0.17
    (eq:fd with d'^2 = d^2 + g^2, eq:d_obs); section budget: <d'> = 2.58 gives
    f_d^deconv = 0.13 (eq:fd_deconv)."""
    g = 0.89
    fd = dg.reduction_factor(dg.intrinsic_size(np.array([1.26, 2.16]), g), g)
    assert_allclose(fd, [0.50, 0.17], atol=0.005, err_msg=f"f_d = {fd}")
    # f_d equals (g / d')^2 in terms of the observed size
    assert_allclose(fd, (g / np.array([1.26, 2.16])) ** 2, rtol=1e-12)
    fdd = dg.reduction_factor_deconv(dg.intrinsic_size(2.58, g), g)
    assert_allclose(fdd, 0.13, atol=0.006, err_msg=f"f_d^deconv = {fdd}")
    assert np.isnan(dg.intrinsic_size(0.8, g))


def test_weight_rule_rrg():
    """omega = max(2, sqrt(A / pi)) (section w_choice); missing areas get 2."""
    omega = dg.weight_rule_rrg([np.pi * 9.0, np.pi * 1.0, np.nan, 0.0])
    assert_allclose(omega, [3.0, 2.0, 2.0, 2.0], rtol=1e-12)
    assert_allclose(dg.weight_rule_rrg(np.pi * 4.0, omega_min=1.5), 2.0)


def test_subsample_masks():
    dprime = np.array([0.9, 1.2, 1.2, 1.6, 2.5, np.nan])
    e = np.array([0.1, 0.2, 1.1, 0.3, 0.99, 0.1])
    m = dg.subsample_masks(dprime, e)
    assert m["small"].tolist() == [False, True, False, False, False, False]
    assert m["large"].tolist() == [False, False, False, True, True, False]
    m = dg.subsample_masks(dprime, e, small_range=(0.8, 1.3), large_min=1.2, e_max=0.5)
    assert m["small"].tolist() == [True, True, False, False, False, False]
    assert m["large"].tolist() == [False, False, False, True, False, False]
    assert dg.subsample_masks(dprime, None)["small"].tolist() == [False, True, True, False, False, False]


# --- tab:stats ------------------------------------------------------------------------

def _points(n, rng, chips=(2, 3, 4)):
    x, y = rng.uniform(50, 750, n), rng.uniform(50, 750, n)
    return x, y, np.resize(np.asarray(chips), n)


def test_stats_table_rows_and_columns(rng):
    x, y, chip = _points(30, rng)
    distortion = Table({"chip": chip, "x": x, "y": y, "e1": np.full(30, 0.01), "e2": np.zeros(30)})
    star = Table({"chip": chip, "x": x, "y": y, "e1": np.full(30, -0.02), "e2": np.zeros(30),
                  "e1_da": np.full(30, 0.001), "e2_da": np.zeros(30), "flags": np.zeros(30, int)})
    star["flags"][0] = STAR_REJECTED
    star["e1"][0] = 5.0  # a rejected star must not count
    stars = {"M4": star, "NGC6572": star.copy()}
    model = {"-1.5um": Table({"chip": chip, "x": x, "y": y, "e1": np.full(30, -0.03), "e2": np.zeros(30),
                              "flags": np.zeros(30, int)})}
    dprime = np.where(np.arange(30) % 2 == 0, 1.2, 2.0)
    gal = Table({"chip": chip, "x": x, "y": y, "flags": np.zeros(30, int), "small": dprime < 1.5,
                 "large": dprime > 1.5})
    for suffix, value in (("", 0.0), ("_d", 0.01), ("_da", 0.02), ("_dai", 0.03)):
        gal["e1" + suffix] = np.full(30, value)
        gal["e2" + suffix] = np.zeros(30)
    gal["e1_dai"][1] = 1.5  # |e| > e_max: dropped from the d,a,i row only
    gal["flags"][3] = CENTROID_NOT_CONVERGED  # a bad measurement: dropped everywhere
    table = dg.stats_table(distortion, stars, model, gal, star_fields=("M4", "NGC6572"))
    assert tuple(table.colnames) == dg.STATS_COLUMNS
    got = [(r["sample"], r["corrections"]) for r in table]
    expected = [("camera distortion", ""), ("stars M4+NGC6572", ""), ("stars M4+NGC6572", "d,a"),
                ("stars M4", ""), ("stars M4", "d,a"), ("stars NGC6572", ""), ("stars NGC6572", "d,a"),
                ("model PSF -1.5um", ""), ("small galaxies", ""), ("small galaxies", "d"),
                ("small galaxies", "d,a"), ("large galaxies", ""), ("large galaxies", "d"),
                ("large galaxies", "d,a"), ("large galaxies", "d,a,i")]
    assert got == expected
    by = {(r["sample"], r["corrections"]): r for r in table}
    assert by[("stars M4+NGC6572", "")]["n"] == 58
    assert by[("stars M4", "")]["e1"] == pytest.approx(-0.02)
    assert by[("stars M4", "d,a")]["e1"] == pytest.approx(0.001)
    assert by[("small galaxies", "")]["n"] == 15
    assert by[("large galaxies", "d")]["n"] == 14
    assert by[("large galaxies", "d,a,i")]["n"] == 13
    assert by[("large galaxies", "d,a,i")]["e1"] == pytest.approx(0.03)
    assert by[("camera distortion", "")]["sigma_e"] == pytest.approx(0.01 / np.sqrt(2))


# --- validity error model ---------------------------------------------------------------

def test_validity_errors_round_gaussian_psf_is_exact():
    """With a round Gaussian PSF and Gaussian galaxies the isotropic correction is
    exact (eq:jij_icorrection) and there is no anisotropy to correct, so the
    errors of eq:error_model vanish up to the rendering (< 1e-3)."""
    table = dg.validity_errors((0.8, 0.0, 0.8), sizes=(1.5, 3.0), ellipticities=(0.0, 0.3, 0.6), scale=0.25)
    for name in ("de0_1", "de0_2", "f", "h", "de_rms"):
        worst = np.max(np.abs(table[name]))
        assert worst < 1e-3, f"{name}: max |value| = {worst:.2e}"
    assert table.meta["g"] == pytest.approx(np.sqrt(0.8), rel=1e-3)


def test_validity_errors_anisotropic_psf_is_corrected():
    """A Gaussian PSF with e^p = (0.05, 0) leaves a round galaxy with observed
    ellipticity f_d e^p (eq:fd); after the anisotropic correction (first order in
    e^p, eq:jij_acorrection) the residual Delta e(0) is much smaller."""
    g2, ep = 0.8, 0.05
    table = dg.validity_errors((g2 * (1 + ep), 0.0, g2 * (1 - ep)), sizes=(1.5,), ellipticities=(0.0, 0.4),
                               scale=0.25)
    uncorrected = ep * g2 / (1.5**2 + g2)  # unweighted f_d e^p, a lower bound of the weighted effect
    residual = np.hypot(table["de0_1"][0], table["de0_2"][0])
    assert residual < 0.1 * uncorrected, f"|Delta e(0)| = {residual:.2e}, uncorrected {uncorrected:.2e}"
    assert table.meta["e1"] == pytest.approx(ep, abs=2e-3)
