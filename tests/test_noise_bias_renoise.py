"""The re-noising extrapolation of the noise bias (ksbcore.renoise) against closed forms.

The scene of tests/test_noise_bias.py: elliptical Gaussian galaxies through a
Gaussian PSF (its oversampled image given to ``measure_deconvolved``), whose
noiseless deconvolved moments are exact, so the noiseless ``<e>`` and ``G``
are the truth; numpy noise in pairs ``+n, -n``.
"""

import numpy as np
import pytest
from test_noise_bias import _scene, _susceptibility

from ksbcore import measure_deconvolved
from ksbcore.errors import DataError
from ksbcore.moments import measure_moments
from ksbcore.noise_bias import NOISE_BIAS_COLUMNS, describe
from ksbcore.renoise import RENOISE_STEPS, extrapolation_weights, renoise_bias
from ksbcore.shear import shear


def _bias(table):
    return np.stack([np.asarray(table[c], float) for c in NOISE_BIAS_COLUMNS], 1)


def test_extrapolation_weights_are_the_polynomial_at_zero():
    """Sum 1; a quadratic in s through s = 1, 1.25, 1.5 is recovered at 0 exactly, a cubic
    leaves prod(s) (the module docstring's residual, 1.875 for the default steps)."""
    levels = [1.0, *(1 + np.asarray(RENOISE_STEPS))]
    w = extrapolation_weights(levels)
    np.testing.assert_allclose(w, [15.0, -24.0, 10.0], rtol=1e-12)
    s = np.asarray(levels)
    assert w.sum() == pytest.approx(1.0, abs=1e-12)
    assert w @ (0.7 - 0.3 * s + 0.05 * s**2) == pytest.approx(0.7, abs=1e-12)
    assert w @ s**3 == pytest.approx(np.prod(s), rel=1e-12) == pytest.approx(1.875)


def test_renoise_bias_of_a_quadratic_function_of_the_pixels_is_its_exact_bias():
    """F(d) = sum(d^2) has E[F] = F(t) + N sigma^2 (linear in s): the extrapolation's bias
    ``F(d) - F^`` is N sigma^2 on average, without the pixels' truth."""
    rng = np.random.default_rng(3)
    truth = rng.normal(size=(40, 50))
    sigma2 = 0.09
    data = truth + rng.normal(size=truth.shape) * np.sqrt(sigma2)
    bias = []
    for seed in range(200):
        def measure(image):
            return np.array([[np.sum(image**2), 0.0, 0.0]])
        bias.append(renoise_bias(measure, data, sigma2, measure(data), seed=seed)[0, 0])
    expected = truth.size * sigma2
    assert np.mean(bias) == pytest.approx(expected, rel=0.02)
    # with the antithetic pair only the even (here the quadratic) terms of n' are left
    assert np.std(bias) < 0.1 * expected


def test_noiseless_and_reproducible():
    """Zero variance: the copies are the data, every bias exactly 0 and the shear unchanged;
    the same seed gives the same bits, another seed other values, unit_noise the seed's draw."""
    image, x, y, psf = _scene()
    clean = measure_deconvolved(image, x, y, 2.0, psf, variance=0.0, noise_bias="renoise")
    assert np.all(_bias(clean) == 0.0)
    plain, corrected = shear(clean), shear(clean, noise_bias="renoise")
    for key in ("G", "gamma1", "gamma2", "e1_mean", "e2_mean"):
        assert corrected[key] == plain[key]
    noisy = image + np.random.default_rng(1).normal(size=image.shape) * 2.0
    a = measure_deconvolved(noisy, x, y, 2.0, psf, variance=4.0, noise_bias="renoise", seed=(5, 1))
    b = measure_deconvolved(noisy, x, y, 2.0, psf, variance=4.0, noise_bias="renoise", seed=(5, 1))
    c = measure_deconvolved(noisy, x, y, 2.0, psf, variance=4.0, noise_bias="renoise", seed=(5, 2))
    d = measure_deconvolved(noisy, x, y, 2.0, psf, variance=4.0, noise_bias="renoise",
                            unit_noise=np.random.default_rng((5, 1)).standard_normal(image.shape))
    assert np.array_equal(_bias(a), _bias(b)) and np.array_equal(_bias(a), _bias(d))
    assert np.all(np.isfinite(_bias(a))) and not np.array_equal(_bias(a), _bias(c))
    # the measured columns are those of the plain measurement
    plain = measure_deconvolved(noisy, x, y, 2.0, psf, variance=4.0)
    for col in ("e1", "e2", "lam", "mu1", "mu2", "flags", "e1_err"):
        assert np.array_equal(np.asarray(a[col]), np.asarray(plain[col]))


def test_renoise_needs_variance_and_a_known_name():
    image, x, y, psf = _scene()
    with pytest.raises(DataError, match="variance"):
        measure_deconvolved(image, x, y, 2.0, psf, noise_bias="renoise")
    with pytest.raises(DataError, match="noise_bias: expected one of none, second_order, renoise"):
        measure_deconvolved(image, x, y, 2.0, psf, variance=1.0, noise_bias="third")
    assert "seed" in describe("renoise") and "second-order" in describe("second_order")


def test_renoise_removes_the_noise_bias_of_small_gaussians():
    """Galaxies of sigma 1.2 px through a round 1 px PSF at S/N 20 (the deconvolved size's
    relative noise ~15%), 80 pairs of realisations of 64 galaxies: uncorrected, G is 2.5%
    high and <e> 2.3% high (their ratio, what m measures, only -0.2%: the two cancel here,
    not in the simulations' small bins); the extrapolation leaves G +0.19% +- 0.08% and
    <e> +0.24% +- 0.30% (second order, for comparison, -0.12% and -0.4%), inside bounds of
    0.5% on G and 1% on <e> that the uncorrected values fail."""
    image, x, y, psf = _scene(sigma=1.2, psf_cov=((1.0, 0.0), (0.0, 1.0)))
    omega = 2.0
    clean = measure_deconvolved(image, x, y, omega, psf, variance=0.0)
    truth = np.array([np.mean(clean["e1"]), np.mean(clean["e2"]), np.mean(_susceptibility(clean))])
    unit = measure_moments(image, x, y, omega, variance=1.0)
    sigma = float(np.mean(unit["flux"] / unit["flux_err"])) / 20.0
    rng = np.random.default_rng(7)
    raw, corrected = [], []
    for k in range(80):
        noise = rng.standard_normal(image.shape) * sigma
        for sign in (1.0, -1.0):
            t = measure_deconvolved(image + sign * noise, x, y, omega, psf, variance=sigma**2,
                                    noise_bias="renoise", seed=(7, k, int(sign > 0)))
            f = np.stack([np.asarray(t["e1"]), np.asarray(t["e2"]), _susceptibility(t)])
            ok = (np.asarray(t["flags"]) == 0) & np.all(np.isfinite(_bias(t)), 1)
            raw.append(f[:, ok].mean(1))
            corrected.append((f - _bias(t).T)[:, ok].mean(1))
    for values, name in ((np.array(raw), "raw"), (np.array(corrected), "renoise")):
        pairs = values.reshape(-1, 2, 3).mean(1)
        rel = pairs.mean(0) / truth - 1
        err = pairs.std(0, ddof=1) / np.sqrt(len(pairs)) / np.abs(truth)
        e_bias, e_err = rel[:2].mean(), err[:2].mean()
        print(f"{name}: G {rel[2]:+.3%} +- {err[2]:.3%}, <e> {e_bias:+.3%} +- {e_err:.3%}")
        if name == "raw":
            assert rel[2] > 0.015 and e_bias > 0.015
        else:
            assert abs(rel[2]) < 0.005 and abs(e_bias) < 0.01


# ``ksbcore run --method exact --noise-bias renoise`` on the closed-form data set of test_exact_method
from test_exact_method import exact_dataset  # noqa: E402, F401  (a module fixture, shared)
from test_noise_bias import run_exact  # noqa: E402


def test_pipeline_renoise_is_measured_seeded_and_recorded(exact_dataset, tmp_path):
    from astropy.table import Table

    from ksbcore.renoise import RENOISE_SEED

    out = tmp_path / "out"
    written, stats = run_exact(exact_dataset, out, "renoise")
    assert written.meta["noise_bias"].startswith("renoise") and f"RENOISE_SEED={RENOISE_SEED}" in \
        written.meta["noise_bias"]
    assert stats.meta["params"]["noise_bias"] == "renoise"
    galaxies = Table.read(out / "galaxies.fits")
    good = np.asarray(galaxies["flags"]) == 0
    bias = np.stack([np.asarray(galaxies[c], float)[good] for c in NOISE_BIAS_COLUMNS])
    assert np.all(np.isfinite(bias)) and np.all(np.any(bias != 0, 1))
    # the chips' copies differ (seeded (RENOISE_SEED, chip)): no two chips share their biases' bits
    chips = np.asarray(galaxies["chip"])[good]
    assert len({float(np.mean(bias[0][chips == c])) for c in np.unique(chips)}) == np.unique(chips).size


def test_a_flagged_copy_falls_back_to_the_second_order_series():
    """renoise_bias: NaN for a galaxy whose copy the measurement flags (NaN terms); through
    measure_deconvolved, small galaxies at S/N 8 (some copies non-positive-definite): those rows
    hold the second-order bias bit for bit, the others the extrapolation."""
    def measure(image):
        return np.array([[np.nan, np.nan, np.nan], [image.sum(), 0.0, 0.0]])

    out = renoise_bias(measure, np.ones((4, 4)), 1.0, measure(np.ones((4, 4))), seed=1)
    assert np.all(np.isnan(out[0])) and np.all(np.isfinite(out[1]))
    image, x, y, psf = _scene(sigma=1.0, psf_cov=((1.0, 0.0), (0.0, 1.0)))
    unit = measure_moments(image, x, y, 2.0, variance=1.0)
    sigma = float(np.mean(unit["flux"] / unit["flux_err"])) / 8.0
    fallback = 0
    for k in range(4):
        noisy = image + np.random.default_rng(k).standard_normal(image.shape) * sigma
        rn = measure_deconvolved(noisy, x, y, 2.0, psf, variance=sigma**2, noise_bias="renoise", seed=k)
        so = measure_deconvolved(noisy, x, y, 2.0, psf, variance=sigma**2, noise_bias="second_order")
        same = np.all(_bias(rn) == _bias(so), 1) & (np.asarray(so["flags"]) == 0)
        fallback += int(same.sum())
        assert not np.all(same[np.asarray(so["flags"]) == 0])
    assert fallback > 0
