"""The selection's response to shear (ksbcore.selection_response, ``noise_bias="renoise_selection"``).

Closed forms: the shear derivative of the Gaussian-weighted moments of an elliptical Gaussian
(``A_ij``); a uniform population's response to a cut, ``-A_jj``; zero where no galaxy is near
the boundary.  Then the estimator on noisy Gaussians through a Gaussian PSF (the scene of
tests/test_noise_bias.py), where renoise leaves a selection bias beyond 1% and R_S does not.
"""

import numpy as np
import pytest
from astropy.table import Table, vstack
from test_noise_bias import _gaussian_psf, gaussian_grid

from ksbcore import flags as F
from ksbcore import measure_deconvolved
from ksbcore.errors import DataError
from ksbcore.moments import measure_moments
from ksbcore.noise_bias import describe, per_galaxy
from ksbcore.selection_response import (RAW_SPINORS, SELECTION_STEP, response_matrix, selectable_shapes,
                                        selection_response)
from ksbcore.shapes import component_shape_columns
from ksbcore.shear import shear, shear_table


def _weighted_gaussian(cov, omega):
    """Shape columns of an elliptical Gaussian of covariance ``cov`` under a round Gaussian weight
    of width ``omega`` about its centre: the product is a Gaussian of covariance ``C = (cov^-1 +
    omega^-2)^-1``, whose fourth moments are Isserlis' ``C_ij C_kl + C_ik C_jl + C_il C_jk``."""
    C = np.linalg.inv(np.linalg.inv(cov) + np.eye(2) / omega**2)

    def q(i, j, k, m):
        return C[i, j] * C[k, m] + C[i, k] * C[j, m] + C[i, m] * C[j, k]
    j2 = np.array([[C[0, 0]], [C[0, 1]], [C[1, 1]]])
    j4 = np.array([[q(0, 0, 0, 0)], [q(0, 0, 0, 1)], [q(0, 0, 1, 1)], [q(0, 1, 1, 1)], [q(1, 1, 1, 1)]])
    return component_shape_columns(j2, j4, omega)


def _sheared(cov, g1, g2):
    S = np.array([[1 + g1, g2], [g2, 1 - g1]])
    return S @ cov @ S.T


@pytest.mark.parametrize("cov", [((3.0, 0.8), (0.8, 1.5)), ((1.0, 0.0), (0.0, 1.0)), ((0.5, -0.3), (-0.3, 2.5))])
def test_response_matrix_is_the_shear_derivative_of_weighted_gaussian_moments(cov):
    """A_ij (section "Measurement of the Shear") from the weighted moments' spinors equals the
    derivative of the weighted ellipticity under a shear of the image (central differences)."""
    cov, omega, h = np.asarray(cov), 2.0, 1e-5
    shape = _weighted_gaussian(cov, omega)
    A = response_matrix(*(shape[k] for k in ("e1", "e2", *RAW_SPINORS)))[0]
    derivative = np.zeros((2, 2))
    for j in range(2):
        step = np.eye(2)[j] * h
        plus, minus = _weighted_gaussian(_sheared(cov, *step), omega), _weighted_gaussian(_sheared(cov, *-step), omega)
        derivative[:, j] = [(plus[k][0] - minus[k][0]) / (2 * h) for k in ("e1", "e2")]
    np.testing.assert_allclose(A, derivative, atol=1e-8)
    # a round source under a weight: 2 - lambda/2 on the diagonal, not the unweighted 2
    if np.allclose(cov, np.eye(2)):
        np.testing.assert_allclose(A, np.diag([1.6, 1.6]), atol=1e-12)


def _uniform_disk(radius, spacing):
    g = np.arange(-radius, radius + spacing / 2, spacing)
    e = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    return e[np.hypot(*e.T) < radius]


def test_a_uniform_population_responds_to_its_cut_with_minus_the_diagonal_of_A():
    """Shapes uniform over a disk wider than the cut, one constant A: the sheared cut
    ``|e + d A_j| < 1`` keeps the unit disk centred on ``-d A_j``, whose mean ``e_j`` is
    ``-d A_jj``: R_S = -diag(A) exactly (to the grid's resolution)."""
    e = _uniform_disk(1.5, 0.002)
    A = np.broadcast_to(np.array([[1.5, 0.3], [0.2, 1.8]]), (len(e), 2, 2))
    response, error = selection_response(e, A, np.ones(len(e), bool), 1.0)
    np.testing.assert_allclose(response, [-1.5, -1.8], rtol=2e-3)
    assert np.all(error > 0) and np.all(error < 0.05)
    # a cut at 0.5 keeps the disk of radius 0.5: the same response
    np.testing.assert_allclose(selection_response(e, A, np.ones(len(e), bool), 0.5)[0], [-1.5, -1.8], rtol=4e-3)


def test_no_galaxy_near_the_boundary_no_response():
    """Every |e| < 0.8 and |A d| < 0.1: no sheared shape crosses |e| = 1, R_S is 0 exactly;
    rows not selectable or not finite take no part."""
    rng = np.random.default_rng(2)
    e = rng.uniform(-0.55, 0.55, (500, 2))
    A = np.broadcast_to(2 * np.eye(2), (500, 2, 2)).copy()
    response, error = selection_response(e, A, np.ones(500, bool), 1.0)
    assert np.array_equal(response, [0.0, 0.0]) and np.array_equal(error, [0.0, 0.0])
    # a galaxy just outside the cut that a shear brings in counts only when selectable and finite
    e_out = np.vstack([e, [[1.01, 0.0]]])
    A_out = np.concatenate([A, 2 * np.eye(2)[None]])
    assert selection_response(e_out, A_out, np.ones(501, bool), 1.0)[0][0] < 0
    assert np.array_equal(selection_response(e_out, A_out, np.r_[np.ones(500, bool), False], 1.0)[0], [0, 0])
    A_out[-1, 0, 0] = np.nan
    assert np.array_equal(selection_response(e_out, A_out, np.ones(501, bool), 1.0)[0], [0, 0])


def test_bad_arguments_are_one_line_errors():
    e, A, ok = np.zeros((3, 2)), np.zeros((3, 2, 2)), np.ones(3, bool)
    with pytest.raises(DataError, match="do not match"):
        selection_response(e, A[:2], ok, 1.0)
    with pytest.raises(DataError, match="step must be positive"):
        selection_response(e, A, ok, 1.0, step=0.0)
    table = {"e1": [0.1, 0.2], "e2": [0.0, 0.1], "lam": [0.0, 0.0], "mu1": [0.0, 0.0], "mu2": [0.0, 0.0],
             "flags": [0, 0], "e1_noise_bias": [0.0, 0.0], "e2_noise_bias": [0.0, 0.0], "G_noise_bias": [0.0, 0.0]}
    with pytest.raises(DataError, match="needs selection_response"):
        shear(table, noise_bias="renoise_selection")
    with pytest.raises(DataError, match="only with noise_bias='renoise_selection'"):
        shear(table, noise_bias="renoise", selection_response=[0.0, 0.0])
    with pytest.raises(DataError, match="expected 2 numbers"):
        shear(table, noise_bias="renoise_selection", selection_response=[0.0, np.inf])
    assert per_galaxy("renoise_selection") == "renoise" and per_galaxy("second_order") == "second_order"
    assert f"d = {SELECTION_STEP:g}" in describe("renoise_selection") and "renoise" in describe("renoise_selection")


def test_the_response_is_added_to_G_per_component():
    """gamma_i = <e_i> / (G + R_S,i), its errors scaled alike; zero noise bias and R_S = 0 give
    renoise's numbers; a NaN component gives a NaN shear, not a guess."""
    rng = np.random.default_rng(4)
    n = 200
    table = {"e1": rng.normal(0.02, 0.3, n), "e2": rng.normal(-0.01, 0.3, n), "lam": np.full(n, 0.4),
             "mu1": np.zeros(n), "mu2": np.zeros(n), "flags": np.zeros(n, int),
             **{c: np.zeros(n) for c in ("e1_noise_bias", "e2_noise_bias", "G_noise_bias")}}
    plain = shear(table, noise_bias="renoise")
    same = shear(table, noise_bias="renoise_selection", selection_response=[0.0, 0.0])
    for key in ("G", "gamma1", "gamma2", "gamma1_err", "gamma2_err", "gamma1_err_full"):
        assert same[key] == plain[key]
    moved = shear(table, noise_bias="renoise_selection", selection_response=[-0.1, 0.05])
    assert moved["gamma1"] == pytest.approx(plain["e1_mean"] / (plain["G"] - 0.1), rel=1e-12)
    assert moved["gamma2"] == pytest.approx(plain["e2_mean"] / (plain["G"] + 0.05), rel=1e-12)
    assert moved["gamma1_err"] == pytest.approx(plain["e1_err"] / (plain["G"] - 0.1), rel=1e-12)
    assert (moved["R_S1"], moved["R_S2"]) == (-0.1, 0.05) and np.isnan(plain["R_S1"])
    half = shear(table, noise_bias="renoise_selection", selection_response=[np.nan, 0.0])
    assert np.isnan(half["gamma1"]) and half["gamma2"] == plain["gamma2"]


def _galaxies(e1, e2, flags, final):
    """A corrected catalogue (the columns shear_table and selectable_shapes read) of galaxies with
    zero spinors; ``final`` False rows have no final stage (the corrections skipped them)."""
    n = len(e1)
    e1, e2, final = np.asarray(e1, float), np.asarray(e2, float), np.asarray(final, bool)
    nan = np.full(n, np.nan)
    table = Table({"pointing": np.full(n, "01"), "chip": np.full(n, 2), "flags": np.asarray(flags, np.int64),
                   "e1": e1, "e2": e2, "d2": np.ones(n), "dprime": np.full(n, 2.0),
                   "e1_dai": np.where(final, e1, nan), "e2_dai": np.where(final, e2, nan),
                   "omega_g": np.full(n, 2.0), "d2_final": np.where(final, 1.0, nan),
                   "large": np.asarray(final), "small": np.zeros(n, bool)})
    for k in RAW_SPINORS:
        table[k] = np.zeros(n)
        table[f"{k}_final"] = np.where(final, 0.0, nan)
    for c in ("e1_noise_bias", "e2_noise_bias", "G_noise_bias"):
        table[c] = np.zeros(n)
    return table


def test_shear_table_takes_the_galaxies_the_corrections_skipped_into_the_response():
    """A galaxy flagged only NOT_POSITIVE_DEFINITE (raw |e| just over 1, no final stage) that a
    shear would bring in changes R_S; the same galaxy with another bad bit does not.  The
    response is the sample's over every chip, recorded in meta, and the table's columns are
    renoise's."""
    rng = np.random.default_rng(5)
    e = rng.uniform(-0.5, 0.5, (60, 2))
    # A = 2 - 2 e1^2 ... with zero spinors has no radial part on |e| = 1: lambda moves it off
    base = _galaxies([*e[:, 0], -1.005], [*e[:, 1], 0.0], [0] * 60 + [F.NOT_POSITIVE_DEFINITE], [True] * 60 + [False])
    base["lam"][-1] = -0.6  # A11 = 2 - 2 e1^2 - e1 mu1 - lam/2 - nu1/2 = 0.28 at e1 = -1.005: d A11 = 0.0084 > 0.005
    cuts = dict(chips=(2,), e_max=1.0, sample="large", size_cuts=((1.0, 1.5), 1.5))
    with_it = shear_table(base, noise_bias="renoise_selection", **cuts)
    response = with_it.meta["selection_response"]
    assert response["R_S1"] < 0 and response["R_S2"] == 0.0 and response["candidates"] == 61
    assert response["step"] == SELECTION_STEP and with_it.colnames == shear_table(base, noise_bias="renoise",
                                                                                    **cuts).colnames
    shape, A, selectable = selectable_shapes(base, (2,), "large", ((1.0, 1.5), 1.5))
    assert response["R_S1"] == selection_response(shape, A, selectable, 1.0)[0][0]
    assert with_it["gamma1"][0] == pytest.approx(np.mean(e[:, 0]) / (with_it["G"][0] + response["R_S1"]))
    other = base.copy()
    other["flags"][-1] = F.NOT_POSITIVE_DEFINITE | F.CENTROID_SHIFT
    assert shear_table(other, noise_bias="renoise_selection", **cuts).meta["selection_response"]["R_S1"] == 0.0
    with pytest.raises(DataError, match="lack lam"):
        shear_table(base[[c for c in base.colnames if c != "lam"]], noise_bias="renoise_selection", **cuts)
    with pytest.raises(DataError, match="size cuts are needed"):
        shear_table(base, chips=(2,), e_max=1.0, sample="large", noise_bias="renoise_selection")


def _gamma(table, correction):
    if correction != "renoise_selection":
        return shear(table, noise_bias=correction)["gamma1"]
    flags = np.asarray(table["flags"])
    selectable = ((flags & ~F.NOT_POSITIVE_DEFINITE) == 0) & (np.asarray(table["d2"]) > 0)
    e = np.stack([np.asarray(table["e1"]), np.asarray(table["e2"])], -1)
    A = response_matrix(*(np.asarray(table[c], float) for c in ("e1", "e2", *RAW_SPINORS)))
    response, _ = selection_response(e, A, selectable, 1.0)
    return shear(table, noise_bias=correction, selection_response=response)["gamma1"]


def test_the_response_removes_the_selection_bias_renoise_leaves_on_small_noisy_gaussians():
    """Galaxies of sigma 1.2 px and e = 0.5 at four angles (a ring) through a round 1 px PSF,
    sheared by gamma1 = +-0.02, at S/N 20: 80 pairs of noise realisations, the same noise for
    both shears.  The noise bias of m (m noisy - m noiseless) is -2.9% uncorrected and -2.1%
    +- 0.3% with renoise: what the per-galaxy extrapolation cannot see is the 0.55% of galaxies
    flagged NOT_POSITIVE_DEFINITE in some realisations.  With R_S it is +0.34% +- 0.24%: within
    the issue's 1%, which renoise fails.  (Measured: at sigma 1.1, e = 0.4 the same, -2.0% ->
    +0.4%; at sigma 1.0, S/N 15, 4.7% flagged, -9.2% -> +2.4% +- 0.9%: R_S over-corrects where
    many galaxies sit at the boundary, ksbcore.selection_response.)"""
    psf_cov, omega, g = np.eye(2), 2.0, 0.02
    psf = _gaussian_psf(psf_cov)
    angles = np.radians([0.0, 45.0, 90.0, 135.0])
    images = {}
    for s in (1, -1):
        for k, t in enumerate(angles):
            R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
            galaxy = _sheared(R @ np.diag([1.44 * 1.5, 1.44 * 0.5]) @ R.T, s * g, 0.0)
            images[s, k], x, y = gaussian_grid(galaxy + psf_cov)

    def measure(s, noise, sigma, seed):
        return vstack([measure_deconvolved(images[s, k] + noise[k], x, y, omega, psf, variance=sigma**2,
                                           noise_bias="renoise", seed=(*seed, k)) for k in range(len(angles))])

    unit = measure_moments(images[1, 0], x, y, omega, variance=1.0)
    sigma = float(np.mean(unit["flux"] / unit["flux_err"])) / 20.0
    zero = [np.zeros(images[1, 0].shape)] * len(angles)
    m_clean = (shear(measure(1, zero, 0.0, (0,)))["gamma1"] - shear(measure(-1, zero, 0.0, (0,)))["gamma1"]) / (2 * g)
    corrections = ("none", "renoise", "renoise_selection")
    dm = {c: [] for c in corrections}
    rng = np.random.default_rng(11)
    for pair in range(80):
        noise = [rng.standard_normal(images[1, 0].shape) * sigma for _ in angles]
        for sign in (1.0, -1.0):
            tables = {s: measure(s, [sign * n for n in noise], sigma, (11, pair, int(sign > 0))) for s in (1, -1)}
            for c in corrections:
                dm[c].append((_gamma(tables[1], c) - _gamma(tables[-1], c)) / (2 * g) - m_clean)
    found = {}
    for c in corrections:
        pairs = np.asarray(dm[c]).reshape(-1, 2).mean(1)
        found[c] = (pairs.mean(), pairs.std(ddof=1) / np.sqrt(len(pairs)))
        print(f"{c}: noise bias of m {found[c][0]:+.3%} +- {found[c][1]:.3%}")
    assert found["none"][0] < -0.02 and found["renoise"][0] < -0.015
    assert abs(found["renoise_selection"][0]) < 0.01 and found["renoise_selection"][1] < 0.004


# ``ksbcore run --method exact --noise-bias renoise_selection`` on the closed-form data set of test_exact_method
from test_exact_method import exact_dataset  # noqa: E402, F401  (a module fixture, shared)
from test_noise_bias import run_exact  # noqa: E402


def test_pipeline_keeps_the_raw_spinors_and_records_the_response(exact_dataset, tmp_path):
    """The run measures as renoise (the same per-galaxy columns, bit for bit), keeps the raw
    spinors in galaxies.fits, and shear.ecsv records R_S (the response computed again from
    galaxies.fits) and the step.  (A nonzero R_S through shear_table: the tests above.)"""
    written, stats = run_exact(exact_dataset, tmp_path / "rs", "renoise_selection")
    plain, _ = run_exact(exact_dataset, tmp_path / "rn", "renoise")
    assert stats.meta["params"]["noise_bias"] == "renoise_selection"
    assert written.meta["noise_bias"] == describe("renoise_selection")
    response = written.meta["selection_response"]
    assert response["step"] == SELECTION_STEP and response["candidates"] > 0
    galaxies = Table.read(tmp_path / "rs" / "galaxies.fits")
    renoised = Table.read(tmp_path / "rn" / "galaxies.fits")
    assert all(k in galaxies.colnames for k in RAW_SPINORS) and not any(k in renoised.colnames for k in RAW_SPINORS)
    for c in ("e1_noise_bias", "e2_noise_bias", "G_noise_bias", "e1_dai", "flags"):
        assert np.array_equal(np.asarray(galaxies[c]), np.asarray(renoised[c]), equal_nan=True)
    params = stats.meta["params"]
    shape, A, selectable = selectable_shapes(galaxies, params["chips"], params["shear_sample"],
                                             (params["small_range"], params["large_min"]))
    again, _ = selection_response(shape, A, selectable, min(params["e_max"], 1.0))
    assert [response["R_S1"], response["R_S2"]] == again.tolist()
    # the data set's galaxies are large and noiseless: none near the boundary, so R_S is 0 and the shear is renoise's
    assert again.tolist() == [0.0, 0.0]
    for c in ("n", "G", "gamma1", "gamma2", "gamma1_err"):
        assert np.array_equal(written[c], plain[c], equal_nan=True)


def test_switching_from_renoise_measures_nothing_again(exact_dataset):
    """renoise_selection's galaxies are measured as renoise's: the pipeline reuses the measurement
    (the costly part, five per galaxy) and only corrects again, keeping the raw spinors."""
    from ksbcore.params import Params
    from ksbcore.pipeline import Pipeline

    pipe = Pipeline(exact_dataset)
    common = dict(method="exact", distortion="none", star_fields=("M4",))
    renoised = pipe.galaxies(Params(**common, noise_bias="renoise"))
    measured = pipe.calls["measure_galaxies"]
    selected = pipe.galaxies(Params(**common, noise_bias="renoise_selection"))
    assert pipe.calls["measure_galaxies"] == measured > 0
    assert all(k in selected.colnames for k in RAW_SPINORS) and not any(k in renoised.colnames for k in RAW_SPINORS)
    for c in ("e1_noise_bias", "G_noise_bias", "e1_dai"):
        assert np.array_equal(np.asarray(selected[c]), np.asarray(renoised[c]), equal_nan=True)
    pipe.galaxies(Params(**common, noise_bias="second_order"))
    assert pipe.calls["measure_galaxies"] > measured
