"""The second-order noise-bias correction (ksbcore.noise_bias) against closed forms.

Elliptical Gaussian galaxies through an elliptical Gaussian PSF (its
oversampled image given to ``measure_deconvolved``), numpy noise: the
noiseless moments are exact (tests/test_exact.py), so the noiseless ``<e>``
and ``G`` are the truth, and pairs of realisations ``+n, -n`` leave only the
noise's even terms in the mean, the bias the correction removes.
"""

import numpy as np
import pytest

from ksbcore import measure_deconvolved
from ksbcore.errors import DataError
from ksbcore.moments import measure_moments
from ksbcore.noise_bias import NOISE_BIAS_COLUMNS, axis_transforms, second_order_bias, MONOMIALS
from ksbcore.shear import shear

N = 4  # PSF oversampling
SIDE = 48  # px between galaxies
GRID = 8  # GRID x GRID galaxies


def _gaussian_psf(cov, size=64):
    u = (np.arange(size) - size // 2) / N
    U, V = np.meshgrid(u, u)
    ci = np.linalg.inv(cov)
    psf = np.exp(-0.5 * (ci[0, 0] * U * U + 2 * ci[0, 1] * U * V + ci[1, 1] * V * V))
    return psf / psf.sum()


def _scene(e=0.3, angle_deg=22.5, sigma=1.5, psf_cov=((1.1, 0.05), (0.05, 0.9)), flux=1000.0):
    """GRID^2 identical Gaussian galaxies (distortion e at angle) convolved with a Gaussian PSF."""
    psf_cov = np.asarray(psf_cov)
    t = np.radians(angle_deg)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    cov = R @ np.diag([sigma**2 * (1 + e), sigma**2 * (1 - e)]) @ R.T + psf_cov
    return (*gaussian_grid(cov, flux), _gaussian_psf(psf_cov))


def gaussian_grid(cov, flux=1000.0):
    """An image of GRID^2 identical Gaussians of covariance ``cov`` (galaxy and PSF) and their
    centres ``x, y``."""
    k = np.arange(GRID * GRID)
    x = SIDE * (k % GRID) + SIDE / 2 + 0.23
    y = SIDE * (k // GRID) + SIDE / 2 - 0.11
    yy, xx = np.indices((GRID * SIDE, GRID * SIDE))
    ci = np.linalg.inv(cov)
    image = np.zeros(xx.shape)
    for x0, y0 in zip(x, y):
        dx, dy = xx - x0, yy - y0
        image += flux * np.exp(-0.5 * (ci[0, 0] * dx * dx + 2 * ci[0, 1] * dx * dy + ci[1, 1] * dy * dy)) \
            / (2 * np.pi * np.sqrt(np.linalg.det(cov)))
    return image, x, y


def _susceptibility(t):
    e1, e2 = np.asarray(t["e1"]), np.asarray(t["e2"])
    return 2 - (e1**2 + e2**2) - 0.5 * np.asarray(t["lam"]) - 0.5 * (e1 * np.asarray(t["mu1"])
                                                                     + e2 * np.asarray(t["mu2"]))


def test_noiseless_correction_is_zero():
    image, x, y, psf = _scene()
    clean = measure_deconvolved(image, x, y, 2.0, psf, variance=0.0, noise_bias=True)
    for c in NOISE_BIAS_COLUMNS:
        assert np.all(np.asarray(clean[c]) == 0.0)
    plain, corrected = shear(clean), shear(clean, noise_bias="second_order")
    for key in ("G", "gamma1", "gamma2", "e1_mean", "e2_mean"):
        assert corrected[key] == plain[key]


def test_noise_bias_needs_variance_and_columns():
    image, x, y, psf = _scene()
    with pytest.raises(DataError, match="variance"):
        measure_deconvolved(image, x, y, 2.0, psf, noise_bias=True)
    table = measure_deconvolved(image, x, y, 2.0, psf, variance=1.0)
    with pytest.raises(DataError, match="e1_noise_bias"):
        shear(table, noise_bias="second_order")
    with pytest.raises(DataError, match="noise_bias"):
        shear(table, noise_bias="first")


def test_axis_transforms_are_the_weighted_monomials():
    """r_p of the docstring against a direct Fourier sum of x^p exp(-x^2 / 2 omega^2)."""
    omega, nu = 2.3, np.linspace(-0.5, 0.5, 11)
    xs = np.arange(-60.0, 60.0, 0.01)
    r = axis_transforms(nu, omega)[0]
    for p in range(7):
        direct = (xs**p * np.exp(-xs**2 / (2 * omega**2)) * np.exp(-2j * np.pi * nu[:, None] * xs)).sum(1) * 0.01
        np.testing.assert_allclose(direct, 1j**p * r[p], atol=1e-9 * np.abs(r[p]).max())


def test_second_order_bias_of_a_ratio_matches_the_textbook_formula():
    """With the centroid's sums odd-symmetric (a symmetric source: odd sums 0) and only the
    quadrupole sums noisy, the bias of e1 = N/D is E[N/D] - N/D = (N Var D - D Cov(N, D)) / D^3."""
    n = len(MONOMIALS)
    omega = np.array([2.0])
    S = np.zeros((1, n))
    values = {(0, 0): 10.0, (2, 0): 30.0, (0, 2): 18.0, (1, 1): 2.0, (4, 0): 300.0, (0, 4): 120.0, (2, 2): 60.0}
    for (a, b), v in values.items():
        S[0, MONOMIALS.index((a, b))] = v
    C = np.zeros((1, n, n))
    i20, i02 = MONOMIALS.index((2, 0)), MONOMIALS.index((0, 2))
    C[0, i20, i20], C[0, i02, i02], C[0, i20, i02] = 4.0, 1.0, 0.5
    C[0, i02, i20] = 0.5
    bias = second_order_bias(S, C, omega)[0]
    Nn, D = 30.0 - 18.0, 48.0
    var_d, cov_nd = 4.0 + 1.0 + 2 * 0.5, 4.0 - 1.0
    expected = (Nn * var_d - D * cov_nd) / D**3
    assert expected < 0 and bias[0] == pytest.approx(expected, rel=1e-12)
    assert bias[1] == pytest.approx(2 * 2.0 * var_d / D**3, rel=1e-12)  # e2 = 2 S_11 / D, Cov(S_11, D) = 0
    # no dipole noise here: the centroid's terms vanish, with or without them the same
    np.testing.assert_allclose(second_order_bias(S, C, omega, centroid=False)[0], bias, rtol=1e-12)


def test_correction_removes_the_noise_bias_of_gaussians():
    """At S/N 20, 300 pairs of realisations of 64 galaxies (e = 0.3 at 22.5 degrees: e1 = e2):
    the bias of <e>/G (what m measures; the mean of its two components) and of G, without the
    correction and with it.  Uncorrected, G is 1.3% high and <e>/G about 0.9% low; what the
    correction leaves is of higher order (O(sigma^4): -0.07% on G at S/N 20, 16 times less than
    the -1.3% measured at S/N 10) and the pairs' scatter (0.02% on G, 0.08% on <e>/G), well
    inside the 0.3% bound the uncorrected estimator fails by 3 times."""
    image, x, y, psf = _scene()
    omega = 2.0
    clean = measure_deconvolved(image, x, y, omega, psf, variance=0.0)
    e0 = np.array([np.mean(clean["e1"]), np.mean(clean["e2"])])
    G0 = np.mean(_susceptibility(clean))
    unit = measure_moments(image, x, y, omega, variance=1.0)
    sigma = float(np.mean(unit["flux"] / unit["flux_err"])) / 20.0
    rng = np.random.default_rng(11)
    raw, corrected = [], []
    for _ in range(300):
        noise = rng.standard_normal(image.shape) * sigma
        for sign in (1.0, -1.0):
            t = measure_deconvolved(image + sign * noise, x, y, omega, psf, variance=sigma**2, noise_bias=True)
            assert np.all(np.asarray(t["flags"]) == 0)
            G = _susceptibility(t)
            e = np.stack([np.asarray(t["e1"]), np.asarray(t["e2"])])
            raw.append([*e.mean(1), G.mean()])
            b = np.stack([np.asarray(t[c]) for c in NOISE_BIAS_COLUMNS])
            corrected.append([*(e - b[:2]).mean(1), (G - b[2]).mean()])
    for values, name in ((np.array(raw), "raw"), (np.array(corrected), "corrected")):
        pairs = values.reshape(-1, 2, 3).mean(1)
        mean = pairs.mean(0)
        err = pairs.std(0, ddof=1) / np.sqrt(len(pairs))
        g_bias = mean[2] / G0 - 1
        per_pair = ((pairs[:, :2] / pairs[:, 2:]) / (e0 / G0)).mean(1) - 1  # <e>/G's bias, both components
        ratio_bias = (mean[:2] / mean[2] / (e0 / G0)).mean() - 1
        ratio_err = per_pair.std(ddof=1) / np.sqrt(len(pairs))
        print(f"{name}: G {g_bias:+.4%} +- {err[2] / G0:.4%}, <e>/G {ratio_bias:+.4%} +- {ratio_err:.4%}")
        if name == "raw":
            assert g_bias > 0.009
            assert ratio_bias < -0.005
        else:
            assert abs(g_bias) < 0.003
            assert abs(ratio_bias) < 0.003


# ``ksbcore run --method exact --noise-bias second_order`` on the closed-form data set of test_exact_method
from test_exact_method import exact_dataset  # noqa: E402, F401  (a module fixture, shared)


def run_exact(dataset, out, noise_bias):
    """``ksbcore run --method exact --noise-bias NOISE_BIAS`` on a closed-form data set (one star
    field, no distortion) into ``out``: its shear.ecsv and stats.ecsv tables."""
    from astropy.table import Table

    from ksbcore.cli import main

    status = main(["run", "--data", str(dataset), "--out", str(out), "--quiet", "--method", "exact",
                   "--distortion", "none", "--star-fields", "M4", "--noise-bias", noise_bias])
    assert status == 0
    return Table.read(out / "shear.ecsv"), Table.read(out / "stats.ecsv")


def test_pipeline_option_is_measured_subtracted_and_recorded(exact_dataset, tmp_path):
    from ksbcore import pipeline as pl
    from ksbcore.params import Params
    from ksbcore.shear import shear_table

    written, stats = run_exact(exact_dataset, tmp_path / "out", "second_order")
    assert "second_order" in written.meta["noise_bias"]
    assert stats.meta["params"]["noise_bias"] == "second_order"
    params = Params(method="exact", distortion="none", star_fields=("M4",), noise_bias="second_order")
    pipe = pl.Pipeline(exact_dataset)
    result = pipe.run(params)
    galaxies = result.galaxies
    good = np.asarray(galaxies["flags"]) == 0
    for c in NOISE_BIAS_COLUMNS:
        values = np.asarray(galaxies[c], float)[good]
        assert np.all(np.isfinite(values)) and np.any(values != 0)
    assert np.allclose(written["gamma1"], result.shear["gamma1"]) and np.allclose(written["gamma2"],
                                                                               result.shear["gamma2"])
    # the same galaxies without the correction: it moves each chip's shear by the mean bias
    plain = shear_table(galaxies, chips=result.params.chips, e_max=params.e_max, sample=params.shear_sample)
    assert "noise_bias" not in plain.meta
    for row, ref in zip(result.shear, plain):
        sel = (np.asarray(galaxies["chip"]) == row["chip"]) & np.asarray(galaxies[params.shear_sample], bool) & good
        e1 = np.asarray(galaxies["e1_dai"], float)[sel] - np.asarray(galaxies["e1_noise_bias"], float)[sel]
        G = ref["G"] - np.mean(np.asarray(galaxies["G_noise_bias"], float)[sel])
        assert row["n"] == ref["n"] == sel.sum()
        assert row["G"] == pytest.approx(G, rel=1e-10)
        assert row["gamma1"] == pytest.approx(e1.mean() / G, rel=1e-10)
    # the option is the exact method's: elsewhere it is inactive, out of the cache keys
    assert "noise_bias" not in dict(Params(noise_bias="second_order").key("corrected"))
