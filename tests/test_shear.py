"""Shear susceptibility and shear (eq:epsilon_gamma, eq:gamma_epsilon)."""

import numpy as np
import pytest
from astropy.table import Table
from numpy.testing import assert_allclose

from closed_forms import covariance, moments, shear_matrix, transform
from ksbcore import flags as fl
from ksbcore.errors import DataError
from ksbcore.shapes import shape_columns
from ksbcore.shear import SHEAR_KEYS, compare_to_truth, shear


@pytest.fixture
def rng():
    return np.random.default_rng(1999)


def _table(Sigma, omega):
    J, J4 = moments(Sigma, omega)
    cols = shape_columns(J, J4, omega)
    cols["flags"] = np.zeros(len(J), dtype=np.int64)
    return Table(cols)


def _ring(n_sizes, e, rng, n_orient=8):
    sizes = np.repeat(rng.uniform(1.0, 4.0, n_sizes), n_orient)
    angles = np.tile(np.arange(n_orient) * np.pi / n_orient, n_sizes)
    return covariance(sizes, e, angles)


def test_round_unweighted_sources_have_G_2():
    out = shear(_table(np.broadcast_to(np.eye(2) * 3.0, (5, 2, 2)), np.inf))
    assert out["G"] == 2.0 and out["G2"] == 0.0 and out["n"] == 5, out
    assert out["gamma1"] == 0.0 and out["gamma2"] == 0.0


def test_unweighted_G_is_2_minus_e2(rng):
    """omega -> inf: G = 2 - <e^2> (section "Special Cases" of the shear)."""
    Sigma = _ring(5, 0.4, rng)
    out = shear(_table(Sigma, np.inf))
    assert_allclose(out["G"], 2 - 0.4**2, rtol=1e-12)


@pytest.mark.parametrize("omega", [np.inf, 3.0, 1.5])
def test_G_is_the_response_of_the_mean_ellipticity(rng, omega):
    """<e>(gamma) of a ring of weighted Gaussians, by central differences on the
    exact moments, has slope G (eq:epsilon_gamma; G2 = 0 for a ring)."""
    Sigma = _ring(6, 0.35, rng)
    G = shear(_table(Sigma, omega))["G"]
    h = 1e-5
    e_plus = shear(_table(transform(Sigma, shear_matrix(h, 0.0)), omega))["e1_mean"]
    e_minus = shear(_table(transform(Sigma, shear_matrix(-h, 0.0)), omega))["e1_mean"]
    e2_plus = shear(_table(transform(Sigma, shear_matrix(0.0, h)), omega))["e2_mean"]
    assert_allclose((e_plus - e_minus) / (2 * h), G, rtol=1e-7, err_msg=f"omega {omega}")
    assert_allclose(e2_plus / h, G, rtol=1e-4)  # one-sided: O(h) error
    assert abs(shear(_table(Sigma, omega))["G2"]) < 1e-12


def test_excluded_rows_are_counted():
    t = Table({"e1": [0.1, 0.2, np.nan, 0.1, 0.3], "e2": [0.0, 0.1, 0.0, 0.0, 0.0],
               "lam": [0.1] * 5, "mu1": [0.0] * 5, "mu2": [0.0] * 5,
               "flags": [0, 0, 0, fl.CORRECTION_FAILED, 0]})
    out = shear(t, weights=[1.0, 1.0, 1.0, 1.0, np.nan])
    assert out["n"] == 2 and out["n_rejected"] == 3, out
    assert_allclose(out["e1_mean"], 0.15, rtol=1e-14)
    assert set(out) == set(SHEAR_KEYS)
    empty = shear(t[3:4])
    assert empty["n"] == 0 and empty["n_rejected"] == 1 and np.isnan(empty["gamma1"])


def test_weights():
    t = Table({"e1": [0.1, 0.4], "e2": [0.0, 0.0], "lam": [0.0, 0.0], "mu1": [0.0, 0.0],
               "mu2": [0.0, 0.0], "flags": [0, 0]})
    out = shear(t, weights=[3.0, 1.0])
    assert_allclose(out["e1_mean"], 0.175, rtol=1e-14)
    assert_allclose(out["G"], 2 - (3 * 0.01 + 0.16) / 4, rtol=1e-14)


def test_errors_match_the_scatter_of_realisations(rng):
    """1-sigma errors against the scatter of 1500 realisations of 200 galaxies
    (e ~ N(0, 0.3) per component plus G gamma, lam and mu with scatter
    correlated with e): gamma1_err and gamma1_err_full agree with the rms of
    gamma1 to within 6% (the rms of 1500 samples is known to ~2%)."""
    n_real, n_gal, gamma = 1500, 200, 0.03
    estimates, errs, errs_full = [], [], []
    for _ in range(n_real):
        e1 = rng.normal(0, 0.3, n_gal)
        e2 = rng.normal(0, 0.3, n_gal)
        lam = 0.8 + 0.2 * rng.normal(size=n_gal)
        mu1 = -0.5 * e1 + 0.05 * rng.normal(size=n_gal)
        mu2 = -0.5 * e2 + 0.05 * rng.normal(size=n_gal)
        G_i = 2 - e1**2 - e2**2 - lam / 2 - (e1 * mu1 + e2 * mu2) / 2
        t = {"e1": e1 + G_i * gamma, "e2": e2, "lam": lam, "mu1": mu1, "mu2": mu2, "flags": np.zeros(n_gal, int)}
        r = shear(t)
        estimates.append(r["gamma1"])
        errs.append(r["gamma1_err"])
        errs_full.append(r["gamma1_err_full"])
    rms = np.std(estimates, ddof=1)
    bias = np.mean(estimates) - gamma
    assert abs(bias) < 5 * rms / np.sqrt(n_real), f"bias {bias:.2e}, rms {rms:.4f}"
    assert abs(np.mean(errs) / rms - 1) < 0.06, f"err {np.mean(errs):.5f} vs rms {rms:.5f}"
    assert abs(np.mean(errs_full) / rms - 1) < 0.06, f"full err {np.mean(errs_full):.5f} vs rms {rms:.5f}"


def test_bad_arguments():
    with pytest.raises(DataError, match="lam"):
        shear({"e1": [0.0], "e2": [0.0], "flags": [0]})
    t = {"e1": [0.0], "e2": [0.0], "lam": [0.0], "mu1": [0.0], "mu2": [0.0], "flags": [0]}
    with pytest.raises(DataError, match="weights"):
        shear(t, weights=[1.0, 2.0])


def test_public_name_is_callable_after_the_submodule_import():
    """``ksbcore.shear(...)`` (the contract) works even once ``ksbcore.shear``
    the submodule has been imported, which rebinds the package attribute."""
    import ksbcore
    import ksbcore.shear  # noqa: F401

    t = {"e1": [0.1], "e2": [0.0], "lam": [0.0], "mu1": [0.0], "mu2": [0.0], "flags": [0]}
    assert_allclose(ksbcore.shear(t)["gamma1"], 0.1 / 1.99, rtol=1e-14)
    assert ksbcore.correct is not None and callable(ksbcore.correct)


def _shear_table(true1, true2, rec1, rec2, err1, err2):
    return Table({"gamma1": rec1, "gamma2": rec2, "gamma1_err": err1, "gamma2_err": err2,
                  "gamma1_true": true1, "gamma2_true": true2})


def test_compare_to_truth_recovers_an_exact_linear_bias(rng):
    """gamma_rec = 1.1 gamma_true + (0.01, -0.02) exactly: the fit returns m
    and c exactly, and chi2 is the sum of the known pulls."""
    t1, t2 = rng.normal(0, 0.02, 12), rng.normal(0, 0.02, 12)
    e1, e2 = rng.uniform(0.01, 0.03, 12), rng.uniform(0.01, 0.03, 12)
    out = compare_to_truth(_shear_table(t1, t2, 1.1 * t1 + 0.01, 1.1 * t2 - 0.02, e1, e2))
    assert_allclose([out["m"], out["c1"], out["c2"]], [0.1, 0.01, -0.02], atol=1e-12)
    assert_allclose(out["chi2_1"], np.sum(((0.1 * t1 + 0.01) / e1) ** 2), rtol=1e-12)
    assert out["dof"] == 24 and out["n"] == 12 and out["n_rejected"] == 0


def test_compare_to_truth_errors_match_the_scatter_of_realisations(rng):
    """Noisy recoveries with the quoted errors: chi2/dof ~ 1 and the scatter of
    the fitted m over realisations equals the quoted m_err."""
    t1, t2 = rng.normal(0, 0.02, 18), rng.normal(0, 0.02, 18)
    err = np.full(18, 0.02)
    fits = [compare_to_truth(_shear_table(t1, t2, t1 + rng.normal(0, 0.02, 18), t2 + rng.normal(0, 0.02, 18),
                                          err, err)) for _ in range(2000)]
    m = np.array([f["m"] for f in fits])
    assert abs(np.mean([f["chi2"] / f["dof"] for f in fits]) - 1) < 0.02
    assert abs(m.mean()) < 4 * fits[0]["m_err"] / np.sqrt(len(m))
    assert_allclose(m.std(), fits[0]["m_err"], rtol=0.05)


def test_compare_to_truth_bad_input():
    good = np.array([0.01, 0.02, -0.01])
    with pytest.raises(DataError, match="gamma1_true"):
        compare_to_truth(Table({"gamma1": good, "gamma2": good, "gamma1_err": good, "gamma2_err": good}))
    bad = _shear_table(good, good, [np.nan, 0.02, 0.0], good, [0.01, 0.0, 0.01], np.abs(good))
    with pytest.raises(DataError, match="only 1 chips"):
        compare_to_truth(bad)
    out = compare_to_truth(_shear_table(good, good, good, good, np.abs(good), [0.01, 0.01, np.inf]))
    assert out["n"] == 2 and out["n_rejected"] == 1
