"""rho1-rho5 (ksbcore.rho): against TreeCorr on random catalogues, and closed cases."""

import numpy as np
import pytest
from astropy.table import Table

from ksbcore import flags as fl
from ksbcore.errors import DataError
from ksbcore.psffield import PolynomialPSFField
from ksbcore.rho import DEFAULT_BINS, correlate, rho_statistics, rho_statistics_from_stars

treecorr = pytest.importorskip("treecorr")

BINS = (5.0, 1131.0, 8)


def _catalogue(n=400, seed=1):
    """Random positions on a chip and spin-2 fields with spatial structure (so xi is not ~0)."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 800, n), rng.uniform(0, 800, n)
    a = rng.normal(0, 0.02, n) + 1j * rng.normal(0, 0.02, n) + 0.01 * np.exp(2j * np.pi * x / 400)
    b = rng.normal(0, 0.05, n) + 1j * rng.normal(0, 0.05, n) + 0.02 * np.exp(2j * np.pi * (x + y) / 300)
    return x, y, a, b


def _treecorr(x, y, a, b=None):
    gg = treecorr.GGCorrelation(min_sep=BINS[0], max_sep=BINS[1], nbins=BINS[2], bin_slop=0, angle_slop=0)
    ca = treecorr.Catalog(x=x, y=y, g1=a.real, g2=a.imag)
    if b is None:
        gg.process(ca)
    else:
        gg.process(ca, treecorr.Catalog(x=x, y=y, g1=b.real, g2=b.imag))
    return gg


@pytest.mark.parametrize("cross", [False, True])
def test_correlate_matches_treecorr(cross):
    x, y, a, b = _catalogue()
    pair = ("a", "b") if cross else ("a", "a")
    c = correlate(x, y, {"a": a, "b": b}, [pair], bins=BINS)
    gg = _treecorr(x, y, a, b if cross else None)
    ordered = c["group_pairs"].sum(0)
    assert np.all(ordered > 0)
    np.testing.assert_allclose(c["group_xip"][pair].sum(0) / ordered, gg.xip, rtol=1e-6, atol=1e-10)
    np.testing.assert_allclose(c["group_xim"][pair].sum(0) / ordered, gg.xim, rtol=1e-6, atol=1e-10)
    # TreeCorr counts ordered pairs in a cross-correlation, unordered in an auto one
    np.testing.assert_array_equal(c["npairs"] * (2 if cross else 1), gg.npairs)
    np.testing.assert_allclose(c["sum_logr"] / ordered, gg.meanlogr, rtol=1e-12)
    np.testing.assert_allclose(c["sum_r"] / ordered, gg.meanr, rtol=1e-12)


def test_rho_table_matches_treecorr_including_shot_noise():
    x, y, de, e = _catalogue(seed=2)
    rng = np.random.default_rng(3)
    T = rng.uniform(3.0, 5.0, x.size)
    dT = rng.normal(0, 0.05, x.size)
    table = rho_statistics_from_stars(x, y, e.real, e.imag, de.real, de.imag, T, dT, bins=BINS)
    w = e * dT / T
    expected = {1: (de, None), 2: (e, de), 3: (w, None), 4: (de, w), 5: (e, w)}
    for n, (a, b) in expected.items():
        gg = _treecorr(x, y, a, b)
        rows = table[table["rho"] == n]
        np.testing.assert_allclose(rows["xip"], gg.xip, rtol=1e-6, atol=1e-10)
        np.testing.assert_allclose(rows["xim"], gg.xim, rtol=1e-6, atol=1e-10)
        np.testing.assert_allclose(rows["xip_err"], np.sqrt(gg.varxip), rtol=1e-6)
        np.testing.assert_allclose(rows["r_nom"], gg.rnom, rtol=1e-12)
    assert table.meta["n_stars"] == x.size and table.meta["errors"] == "shot"


def test_groups_keep_pairs_apart():
    """Two copies of a catalogue as two groups at the same positions: each pair is
    counted within its copy only, so xi is that of one copy, with twice the pairs."""
    x, y, a, _ = _catalogue(n=200)
    one = correlate(x, y, {"a": a}, [("a", "a")], bins=BINS)
    two = correlate(np.tile(x, 2), np.tile(y, 2), {"a": np.tile(a, 2)}, [("a", "a")],
                    groups=np.repeat([0, 1], x.size), bins=BINS)
    np.testing.assert_array_equal(two["npairs"], 2 * one["npairs"])
    np.testing.assert_allclose(two["group_xip"][("a", "a")].sum(0) / two["group_pairs"].sum(0),
                               one["group_xip"][("a", "a")].sum(0) / one["group_pairs"].sum(0), rtol=1e-12)


def test_jackknife_is_leave_one_group_out():
    x, y, de, e = _catalogue(n=300, seed=4)
    groups = np.arange(x.size) % 4
    T, dT = np.full(x.size, 4.0), np.zeros(x.size)
    table = rho_statistics_from_stars(x, y, e.real, e.imag, de.real, de.imag, T, dT, groups=groups, bins=BINS,
                                      errors="jackknife")
    rho1 = table[table["rho"] == 1]
    loo = []
    for g in range(4):
        keep = groups != g
        c = correlate(x[keep], y[keep], {"d": de[keep]}, [("d", "d")], groups=groups[keep], bins=BINS)
        loo.append(c["group_xip"][("d", "d")].sum(0) / c["group_pairs"].sum(0))
    loo = np.array(loo)
    var = 3 / 4 * ((loo - loo.mean(0)) ** 2).sum(0)
    np.testing.assert_allclose(rho1["xip_err"], np.sqrt(var), rtol=1e-9)
    # one group: no jackknife error
    single = rho_statistics_from_stars(x, y, e.real, e.imag, de.real, de.imag, T, dT, bins=BINS,
                                       errors="jackknife")
    assert np.all(np.isnan(single["xip_err"]))


def test_constant_error_gives_rho1_its_square_at_every_separation():
    x, y, _, e = _catalogue(n=300, seed=5)
    de = np.full(x.size, 0.012 - 0.005j)
    table = rho_statistics_from_stars(x, y, e.real, e.imag, de.real, de.imag, np.full(x.size, 4.0),
                                      np.zeros(x.size), bins=BINS)
    rho1 = table[table["rho"] == 1]
    np.testing.assert_allclose(rho1["xip"], abs(de[0]) ** 2, rtol=1e-12)
    rho3 = table[table["rho"] == 3]
    np.testing.assert_array_equal(rho3["xip"], 0.0)


def _exact_stars(n=300, seed=6):
    """PSF-moment stars whose moments are exactly a first-order polynomial in position."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 799, n), rng.uniform(0, 799, n)
    u, v = x / 800, y / 800
    cols = {"p11": 2.0 + 0.3 * u, "p12": 0.1 - 0.2 * v, "p22": 1.8 + 0.1 * u - 0.2 * v}
    for name, value in {"p1111": 12.0, "p1112": 0.5, "p1122": 4.0, "p1222": 0.3, "p2222": 10.0}.items():
        cols[name] = value + u
    table = Table({"x": x, "y": y, "chip": np.where(x < 400, 2, 3), **cols, "flags": np.zeros(n, np.int64)})
    return table


def test_exact_model_gives_zero_rho_through_the_psf_field_interface():
    stars = _exact_stars()
    model = PolynomialPSFField.fit(stars, order=1)
    table = rho_statistics(model, bins=BINS)
    for n in (1, 3, 4):
        rows = table[table["rho"] == n]
        assert np.all(np.asarray(rows["npairs"])[2:] > 0)
        finite = np.isfinite(np.asarray(rows["xip"]))
        assert finite.sum() >= 6
        assert np.max(np.abs(np.asarray(rows["xip"])[finite])) < 1e-20
    # rho2, rho5 vanish too (de = dT = 0 but for rounding), while e is not small
    assert np.nanmax(np.abs(table["xip"])) < 1e-15
    assert np.nanmin(np.hypot(model.residuals()["model_e1"], model.residuals()["model_e2"])) > 0.01
    assert table.meta["psf_field"] == "polynomial" and table.meta["n_groups"] == 2


def test_model_with_a_size_error_gives_rho3_of_e_dT_over_T():
    """A model that is right but for a constant relative size error: the stars are
    (1 + f) times the model's, so dT/T = f/(1 + f) and e dT/T = e f/(1 + f),
    so rho3 = f^2 <e* e> (here at every separation a positive number) and rho1 = 0."""
    stars = _exact_stars()
    model = PolynomialPSFField.fit(stars, order=1)
    f = 0.03
    shifted = stars.copy()
    for name in ("p11", "p12", "p22"):  # T and p12 grow by f: e is unchanged, dT/T = f
        shifted[name] = stars[name] * (1 + f)
    model.stars = PolynomialPSFField.fit(shifted, order=1).stars
    table = rho_statistics(model, bins=BINS)
    res = model.residuals()
    e = np.asarray(res["model_e1"]) + 1j * np.asarray(res["model_e2"])
    direct = rho_statistics_from_stars(stars["x"], stars["y"], e.real, e.imag, np.zeros(e.size), np.zeros(e.size),
                                       np.ones(e.size), np.full(e.size, f / (1 + f)), groups=stars["chip"], bins=BINS)
    np.testing.assert_allclose(table[table["rho"] == 3]["xip"], direct[direct["rho"] == 3]["xip"], rtol=1e-9)
    assert np.nanmax(np.abs(table[table["rho"] == 1]["xip"])) < 1e-20
    assert np.nanmin(table[table["rho"] == 3]["xip"]) > 0


def test_unused_and_flagged_stars_are_left_out():
    stars = _exact_stars()
    stars["flags"][:40] = fl.SATURATED
    model = PolynomialPSFField.fit(stars, order=1)
    table = rho_statistics(model, bins=BINS)
    assert table.meta["n_stars"] == len(stars) - 40


def test_bad_arguments_are_one_line_errors():
    x, y, a, _ = _catalogue(n=20)
    with pytest.raises(DataError, match="min_sep < max_sep"):
        correlate(x, y, {"a": a}, [("a", "a")], bins=(10.0, 5.0, 4))
    with pytest.raises(DataError, match="nbins"):
        correlate(x, y, {"a": a}, [("a", "a")], bins=(1.0, 5.0, 0))
    with pytest.raises(DataError, match="errors"):
        rho_statistics_from_stars(x, y, a.real, a.imag, a.real, a.imag, x, x, errors="bootstrap")
    with pytest.raises(DataError, match="one length"):
        rho_statistics_from_stars(x, y[:5], a.real, a.imag, a.real, a.imag, x, x)
    model = PolynomialPSFField.fit(_exact_stars(), columns=("p1111",), order=1)
    with pytest.raises(DataError, match="p11, p12, p22"):
        rho_statistics(model)


def test_default_bins_span_a_wfpc2_chip():
    lo, hi, n = DEFAULT_BINS
    assert lo <= 10 and hi >= np.hypot(799, 799) and n >= 6
