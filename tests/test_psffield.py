"""Tests of ksbcore.psffield: per-chip polynomial fits of PSF moments.

The truth is a closed form: each component is a polynomial written in raw
chip pixels, ``sum c_pq ((x - 400)/400)^p ((y - 400)/400)^q`` (monomials, not the code's
Legendre basis), plus Gaussian noise of known sigma where stated.
"""

import numpy as np
import pytest
from astropy.table import Table
from numpy.testing import assert_allclose

from ksbcore import flags as fl
from ksbcore.errors import DataError, FitError
from ksbcore.psf import PSF_COLUMNS
from ksbcore.psffield import PSFFieldModel, polynomial_terms, select_order

CHIPS = (2, 3, 4)
# base values, pixels^2 / pixels^4, of a g ~ 0.89 px PSF
BASE = {"p11": 0.80, "p12": 0.02, "p22": 0.78, "p1111": 1.9, "p1112": 0.05,
        "p1122": 0.62, "p1222": 0.04, "p2222": 1.8}


@pytest.fixture
def rng():
    return np.random.default_rng(1999)


def truth_coefficients(order, rng, amplitude=0.03):
    """chip -> column -> {(p, q): c} with p + q <= order."""
    out = {}
    for chip in CHIPS:
        out[chip] = {}
        for col, base in BASE.items():
            coefs = {(p, q): amplitude * abs(base) * rng.normal() for p, q in polynomial_terms(order)}
            coefs[(0, 0)] = base
            out[chip][col] = coefs
    return out


def truth_value(coefs, x, y):
    x, y = (np.asarray(x, float) - 400.0) / 400.0, (np.asarray(y, float) - 400.0) / 400.0
    return sum(c * x**p * y**q for (p, q), c in coefs.items())


def make_stars(truth, n_per_chip, rng, sigma=0.0):
    rows = {"x": [], "y": [], "chip": []}
    for chip in truth:
        x, y = rng.uniform(0, 799, (2, n_per_chip))
        rows["x"].append(x)
        rows["y"].append(y)
        rows["chip"].append(np.full(n_per_chip, chip))
    t = Table({k: np.concatenate(v) for k, v in rows.items()})
    for col in BASE:
        val = np.empty(len(t))
        for chip in truth:
            sel = t["chip"] == chip
            val[sel] = truth_value(truth[chip][col], t["x"][sel], t["y"][sel])
        t[col] = val + sigma * rng.normal(size=len(t))
    t["flags"] = np.zeros(len(t), dtype=np.int64)
    t["id"] = np.arange(len(t))
    return t


@pytest.mark.parametrize("true_order", [3, 5])
def test_known_polynomial_recovered_exactly(true_order, rng):
    truth = truth_coefficients(true_order, rng)
    stars = make_stars(truth, 80, rng)
    model = PSFFieldModel.fit(stars, order=5)
    xe, ye = rng.uniform(0, 799, (2, 300))
    for chip in CHIPS:
        ev = model.evaluate(chip, xe, ye)
        for col in BASE:
            want = truth_value(truth[chip][col], xe, ye)
            assert_allclose(ev[col], want, rtol=0, atol=1e-10, err_msg=f"chip {chip} {col}")
        # eq:pij_decomp: g^2 = (p11 + p22)/2, e = (p11 - p22, 2 p12)/(p11 + p22)
        p11, p12, p22 = (truth_value(truth[chip][c], xe, ye) for c in ("p11", "p12", "p22"))
        assert_allclose(ev["g"], np.sqrt((p11 + p22) / 2), rtol=1e-10)
        assert_allclose(ev["e1"], (p11 - p22) / (p11 + p22), rtol=0, atol=1e-10)
        assert_allclose(ev["e2"], 2 * p12 / (p11 + p22), rtol=0, atol=1e-10)
        assert np.all(ev["flags"] == 0)
    assert model.stars["used"].all()
    res = model.residuals()
    assert np.abs(res["dp11"]).max() < 1e-10


def test_order_selection_finds_true_order(rng):
    truth = truth_coefficients(3, rng, amplitude=0.05)
    sigma = 0.002  # well below the cubic terms (~0.05 x 0.8 = 0.04)
    stars = make_stars(truth, 300, rng, sigma=sigma)
    best, scores = select_order(stars, orders=range(1, 7), k=5, rng=3)
    score = dict(zip(scores["order"], scores["score"]))
    assert best == 3, f"selected order {best}; scores {score}"
    err3 = scores["score_err"][list(scores["order"]).index(3)]
    assert score[2] > score[3] + 5 * err3, f"order 2 should miss the cubic terms: {score}"


def test_order_selection_skips_unfittable_orders(rng):
    truth = truth_coefficients(1, rng)
    stars = make_stars(truth, 30, rng, sigma=1e-3)  # order 6 (28 terms) cannot be cross-validated
    best, scores = select_order(stars, orders=range(0, 7), k=5, rng=1)
    assert best == 1, scores
    assert np.isnan(scores["score"][-1])


def test_clipping_rejects_injected_outliers(rng):
    truth = truth_coefficients(5, rng)
    sigma = 0.003
    stars = make_stars(truth, 200, rng, sigma=sigma)
    bad = rng.choice(len(stars), 15, replace=False)
    cols = rng.choice(list(BASE), 15)
    for i, c in zip(bad, cols):
        stars[c][i] += 25 * sigma * rng.choice([-1, 1])
    model = PSFFieldModel.fit(stars, order=5, clip_sigma=4.0, clip_columns=list(BASE))
    rejected = (model.stars["flags"] & fl.STAR_REJECTED) != 0
    assert rejected[bad].all(), f"missed outliers: {sorted(set(bad) - set(np.flatnonzero(rejected)))}"
    false = np.setdiff1d(np.flatnonzero(rejected), bad)
    # 4 sigma in any of 8 components: ~5e-4 per star
    assert false.size <= 3, f"{false.size} good stars rejected"
    assert not model.stars["used"][bad].any()
    # rows are kept, in input order
    assert len(model.stars) == len(stars) and np.all(model.stars["id"] == stars["id"])
    # the clipped fit is back at the truth, within its statistical error sigma sqrt(p/n)
    xe, ye = np.meshgrid(np.linspace(50, 750, 8), np.linspace(50, 750, 8))
    for chip in CHIPS:
        ev = model.evaluate(chip, xe.ravel(), ye.ravel())
        for col in BASE:
            err = np.asarray(ev[col]) - truth_value(truth[chip][col], xe.ravel(), ye.ravel())
            rms = np.sqrt(np.mean(err**2))
            assert rms < 3 * sigma * np.sqrt(21 / 200), f"chip {chip} {col}: rms error {rms:.2e}"
    # without clipping the outliers pull the fit
    plain = PSFFieldModel.fit(stars, order=5)
    assert not (plain.stars["flags"] & fl.STAR_REJECTED).any()


def test_kfold_residuals_have_the_noise_rms(rng):
    truth = truth_coefficients(5, rng)
    sigma, n, k = 0.004, 400, 5
    stars = make_stars(truth, n, rng, sigma=sigma)
    model = PSFFieldModel.fit(stars, order=5)
    cv = model.cross_validate(k=k, rng=7)
    res = model.residuals()
    p, n_train = 21, n * (k - 1) / k
    # held out: noise + fit error, sigma^2 (1 + p/n_train) on average over the chip
    expected = sigma * np.sqrt(1 + p / n_train)
    n_pts = len(stars)
    for col in BASE:
        rms = np.sqrt(np.mean(np.asarray(cv["d" + col]) ** 2))
        assert abs(rms / expected - 1) < 4 / np.sqrt(2 * n_pts), (
            f"{col}: held-out rms {rms:.5f} vs expected {expected:.5f}")
        # in-sample residuals are smaller: sigma sqrt(1 - p/n)
        rms_in = np.sqrt(np.mean(np.asarray(res["d" + col]) ** 2))
        assert abs(rms_in / (sigma * np.sqrt(1 - p / n)) - 1) < 4 / np.sqrt(2 * n_pts), f"{col}: {rms_in}"
    assert set(np.unique(cv["fold"])) == set(range(k))
    # the same seed gives the same folds
    again = model.cross_validate(k=k, rng=7)
    assert np.all(again["fold"] == cv["fold"])


def test_too_few_stars_is_a_fit_error(rng):
    truth = truth_coefficients(2, rng)
    stars = make_stars(truth, 30, rng)
    stars = stars[(stars["chip"] != 3) | (np.cumsum(stars["chip"] == 3) <= 20)]
    with pytest.raises(FitError, match=r"chip 3: 20 usable .* order 5 with 21 terms"):
        PSFFieldModel.fit(stars, order=5)
    PSFFieldModel.fit(stars, order=4)  # 15 terms: fine


def test_flagged_rows_are_not_used(rng):
    truth = truth_coefficients(5, rng)
    stars = make_stars(truth, 40, rng)
    stars["flags"][:5] = fl.CENTROID_SHIFT
    stars["p11"][:5] += 10.0  # would wreck the fit if used
    stars["p22"][5] = np.nan  # non-finite row
    stars["x"][6] = 900.0  # off the chip
    model = PSFFieldModel.fit(stars, order=5)
    used = np.asarray(model.stars["used"])
    assert not used[:7].any() and used[7:].all()
    assert np.all(model.stars["flags"][:5] == fl.CENTROID_SHIFT)
    assert model.stars["flags"][5] & fl.NONFINITE and model.stars["flags"][6] & fl.OFF_IMAGE
    chip = stars["chip"][10]
    ev = model.evaluate(chip, stars["x"][:5], stars["y"][:5])
    want = truth_value(truth[chip]["p11"], stars["x"][:5], stars["y"][:5])
    on = np.asarray(stars["chip"][:5]) == chip
    assert_allclose(np.asarray(ev["p11"])[on], want[on], rtol=0, atol=1e-9)
    summary = model.summary()
    assert summary["n_flagged"].sum() == 7 and summary["n_used"].sum() == len(stars) - 7
    # too many flagged rows on one chip is a FitError too
    stars["flags"][stars["chip"] == 2] = fl.STAR_REJECTED
    with pytest.raises(FitError, match="chip 2: 0 usable"):
        PSFFieldModel.fit(stars, order=5)


def test_off_chip_and_unfitted_chip_are_psf_invalid(rng):
    truth = truth_coefficients(2, rng)
    model = PSFFieldModel.fit(make_stars(truth, 40, rng), order=2)
    ev = model.evaluate([2, 2, 2, 2, 1, 3], [-3.0, 400.0, 400.0, np.nan, 400.0, 799.4],
                        [400.0, 800.0, 400.0, 400.0, 400.0, 0.0])
    assert ev["flags"].tolist() == [fl.PSF_INVALID] * 2 + [0] + [fl.PSF_INVALID] * 2 + [0]
    assert np.isnan(ev["p11"][0]) and np.isnan(ev["e1"][4]) and np.isfinite(ev["p2222"][5])


def test_stars_on_a_line_do_not_constrain_the_fit(rng):
    t = Table({"x": np.linspace(10, 790, 50), "y": np.full(50, 400.0), "chip": np.full(50, 2)})
    for col, base in BASE.items():
        t[col] = np.full(50, base)
    with pytest.raises(FitError, match="do not constrain"):
        PSFFieldModel.fit(t, order=2)


def test_coefficient_table_round_trip(rng, tmp_path):
    from ksbcore.io import write_table

    truth = truth_coefficients(5, rng)
    model = PSFFieldModel.fit(make_stars(truth, 60, rng, sigma=1e-3), order=5)
    path = tmp_path / "psf_model.ecsv"
    write_table(model.to_table(), path)
    back = PSFFieldModel.from_table(Table.read(path))
    xe, ye = rng.uniform(0, 799, (2, 50))
    for chip in CHIPS:
        a, b = model.evaluate(chip, xe, ye), back.evaluate(chip, xe, ye)
        for col in PSF_COLUMNS:
            assert_allclose(b[col], a[col], rtol=1e-13, atol=0)
    with pytest.raises(DataError, match="no stars"):
        back.residuals()


def test_bad_arguments(rng):
    truth = truth_coefficients(1, rng)
    stars = make_stars(truth, 30, rng)
    with pytest.raises(DataError, match="lacks column"):
        PSFFieldModel.fit(stars, columns=("p11", "q99"))
    with pytest.raises(DataError, match="order"):
        PSFFieldModel.fit(stars, order=-1)
    with pytest.raises(DataError, match="clip_sigma"):
        PSFFieldModel.fit(stars, order=1, clip_sigma=0)
    with pytest.raises(DataError, match="folds"):
        PSFFieldModel.fit(stars, order=1).cross_validate(k=1)


def test_term_count():
    assert len(polynomial_terms(5)) == 21 and len(polynomial_terms(0)) == 1


def test_default_clipping_tests_the_second_order_moments_only(rng):
    """An outlier in a fourth-order moment alone is kept by default (those are
    noisy with long tails); one in p12 is rejected."""
    truth = truth_coefficients(2, rng)
    stars = make_stars(truth, 200, rng, sigma=0.003)
    stars["p1111"][0] += 1.0
    stars["p12"][1] += 0.1
    model = PSFFieldModel.fit(stars, order=2, clip_sigma=4.0)
    rejected = (model.stars["flags"] & fl.STAR_REJECTED) != 0
    assert not rejected[0] and rejected[1]
    assert (PSFFieldModel.fit(stars, order=2, clip_sigma=4.0, clip_columns=["p1111"]).stars["flags"][0]
            & fl.STAR_REJECTED)
    with pytest.raises(DataError, match="clip_columns"):
        PSFFieldModel.fit(stars, order=2, clip_sigma=4.0, clip_columns=["e1"])


def test_clipping_scale_follows_the_snr(rng):
    """Noise of sigma 0.3/snr px^2 with S/N from 30 to 3000 and no outliers:
    with an ``snr`` column the 3-sigma clipping rejects about the Gaussian
    fraction at every S/N; one scale per chip rejects the faint stars for
    their noise.  Outliers of 10 times the local scatter are caught at any
    S/N (for the bright stars the scatter is the fit's own error, 5e-4 px^2:
    the equal-weight fit is pulled by the faint stars' noise)."""
    truth = truth_coefficients(3, rng)
    n = 400
    stars = make_stars(truth, n, rng)
    snr = np.exp(rng.uniform(np.log(30), np.log(3000), len(stars)))
    for col in ("p11", "p12", "p22"):
        stars[col] += rng.normal(0, 0.3 / snr)
    stars["snr"] = snr
    faint = snr < 100
    bad = np.concatenate([rng.choice(np.flatnonzero(faint), 5, replace=False),
                          rng.choice(np.flatnonzero(snr > 1000), 5, replace=False)])
    stars["p12"][bad] += np.where(faint[bad], 10 * 0.3 / snr[bad], 5e-3)
    good = np.setdiff1d(np.arange(len(stars)), bad)

    model = PSFFieldModel.fit(stars, order=3, clip_sigma=3.0)
    rejected = (np.asarray(model.stars["flags"]) & fl.STAR_REJECTED) != 0
    assert rejected[bad].all()
    # 3 sigma in any of 3 components is 0.8% for exact sigmas; the MAD of 50
    # stars scatters by ~20% and gives ~3% (10 seeds: 1.3-5.2%), and the
    # brightest stars, whose residual is the fit's error varying over the
    # chip, ~8% (3-13%)
    rate = {name: rejected[np.intersect1d(good, np.flatnonzero(sel))].mean()
            for name, sel in (("faint", faint), ("middle", ~faint & (snr < 1000)), ("bright", snr >= 1000))}
    assert rate["faint"] < 0.07 and rate["middle"] < 0.07 and rate["bright"] < 0.16, rate

    del stars["snr"]
    plain = PSFFieldModel.fit(stars, order=3, clip_sigma=3.0)
    rejected = (np.asarray(plain.stars["flags"]) & fl.STAR_REJECTED) != 0
    # one scale per chip: 9 in 10 faint stars rejected (10 seeds: 91-95%)
    assert rejected[np.intersect1d(good, np.flatnonzero(faint))].mean() > 0.6
