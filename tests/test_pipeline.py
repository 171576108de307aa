"""Tests of ksbcore.pipeline on the tiny analytic data set of conftest.py.

The data set has Gaussian stars with a known PSF covariance ``P(x, y)`` and
ring-symmetric Gaussian galaxies with a known shear per chip, and no camera
distortion (hence ``distortion="none"``).
"""

import dataclasses

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table
from numpy.testing import assert_allclose

import closed_forms as cf
import conftest
from ksbcore import flags as F
from ksbcore import pipeline as pl
from ksbcore.products import stage_subsamples
from ksbcore.selection import used_for_psf
from ksbcore.diagnostics import STATS_COLUMNS
from ksbcore.selection import _saturation_level
from ksbcore.errors import DataError

PARAMS = pl.Params(distortion="none", fit_order=3)


@pytest.fixture(scope="module")
def pipe(tiny_dataset):
    return pl.Pipeline(tiny_dataset)


@pytest.fixture(scope="module")
def result(pipe):
    return pipe.run(PARAMS)


def test_params_validation_and_hashing():
    p = pl.Params(star_fields=["M4"], chips=[4, 2], small_range=[1.0, 1.4])
    assert p.star_fields == ("M4",) and p.chips == (4, 2) and hash(p) == hash(dataclasses.replace(p))
    with pytest.raises(DataError, match="weight_rule"):
        pl.Params(weight_rule="area")
    with pytest.raises(DataError, match="omega_star"):
        pl.Params(omega_star=0.0)
    with pytest.raises(DataError, match="small_range"):
        pl.Params(small_range=(1.5, 1.0))


def test_missing_sample_data_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(pl, "sample_data_path", lambda: tmp_path / "sample_data")
    with pytest.raises(DataError, match="sample data"):
        pl.Pipeline()


def test_unknown_star_field(pipe):
    with pytest.raises(DataError, match="Omega Cen"):
        pipe.star_fields(pl.Params(star_fields=("Omega Cen",)))


def test_star_selection_flags_without_dropping(pipe):
    """The fixture's close pairs (3.2 px apart), faint (S/N ~ 6) and saturated stars are
    rejected with STAR_REJECTED; every other star is selected; no row dropped."""
    stars = pipe.psf_stars(PARAMS)
    n_cat = sum(len(pipe.dataset.field(f).read_catalogue()) for f in ("M4", "NGC6572"))
    assert len(stars) == n_cat
    kinds = np.concatenate([np.asarray(pipe.dataset.field(f).read_catalogue()["kind"]) for f in ("M4", "NGC6572")])
    rejected = (np.asarray(stars["flags"]) & F.STAR_REJECTED) != 0
    assert rejected[kinds != "star"].all(), f"kept: {kinds[~rejected]}"
    # the saturated stars are rejected by the saturation test (the manifest's
    # saturation_dn), not by anything else
    lax = pipe.psf_stars(dataclasses.replace(PARAMS, saturation_fraction=2.0))
    assert not ((np.asarray(lax["flags"]) & F.STAR_REJECTED) != 0)[kinds == "saturated"].any()
    assert not rejected[kinds == "star"].any(), f"rejected good stars: {np.flatnonzero(rejected & (kinds == 'star'))}"
    assert np.array_equal(np.asarray(stars["selected"]), ~rejected)


def test_psf_model_recovers_the_input_psf(result):
    """Gaussian stars measured at omega* = 2 and inverted exactly ("improved")
    give the fixture's unweighted P(x, y): ellipticity to < 2e-3, g to < 0.5%."""
    grid = result.psf_grid
    P = conftest.psf_covariance(grid["x"], grid["y"])
    e1 = (P[:, 0, 0] - P[:, 1, 1]) / (P[:, 0, 0] + P[:, 1, 1])
    e2 = 2 * P[:, 0, 1] / (P[:, 0, 0] + P[:, 1, 1])
    inner = np.hypot(grid["x"] - 399.5, grid["y"] - 399.5) < 400  # inside the stars' hull
    assert_allclose(grid["e1"][inner], e1[inner], atol=2e-3, rtol=0)
    assert_allclose(grid["e2"][inner], e2[inner], atol=2e-3, rtol=0)
    assert_allclose(grid["g"][inner], conftest.PSF_G, rtol=5e-3)


def test_raw_star_statistics_match_the_weighted_closed_form(result, pipe):
    """The raw "stars M4" row is the mean weighted ellipticity of Gaussian stars:
    J* = (P^-1 + omega*^-2 I)^-1 at each selected star (closed_forms.weighted)."""
    stars = result.stars["M4"]
    sel = np.asarray(stars["selected"], bool)
    cat = pipe.dataset.field("M4").read_catalogue()
    S = cf.weighted(conftest.psf_covariance(cat["x"], cat["y"]), PARAMS.omega_star)[sel]
    e1 = (S[:, 0, 0] - S[:, 1, 1]) / (S[:, 0, 0] + S[:, 1, 1])
    e2 = 2 * S[:, 0, 1] / (S[:, 0, 0] + S[:, 1, 1])
    row = [r for r in result.stats if r["sample"] == "stars M4" and r["corrections"] == ""][0]
    assert row["n"] == sel.sum()
    assert_allclose([row["e1"], row["e2"]], [e1.mean(), e2.mean()], atol=5e-4)
    assert row["e1r"] < -0.01, f"tangential PSF expected, <e1r> = {row['e1r']:.4f}"
    # corrected with the model, the stars are round (self-correction, section budget)
    row = [r for r in result.stats if r["sample"] == "stars M4" and r["corrections"] == "d,a"][0]
    assert abs(row["e1r"]) < 2e-3 and abs(row["e1"]) < 2e-3 and abs(row["e2"]) < 2e-3, dict(row)


def test_stats_table_has_the_design_rows(result):
    stats = result.stats
    assert tuple(stats.colnames) == STATS_COLUMNS
    pairs = {(r["sample"], r["corrections"]) for r in stats}
    for expected in [("camera distortion", ""), ("stars M4+NGC6572", ""), ("stars M4+NGC6572", "d,a"),
                     ("stars NGC6572", "d,a"), ("model PSF -1.5um", ""), ("model PSF +2.0um", ""),
                     ("model PSF -5.0um", ""), ("small galaxies", "d,a"), ("large galaxies", "d,a,i")]:
        assert expected in pairs, f"{expected} not in {sorted(pairs)}"
    by = {(r["sample"], r["corrections"]): r for r in stats}
    # no camera distortion in this data set
    assert by[("camera distortion", "")]["e1r"] == 0.0
    # a larger focus factor makes a more tangential model PSF (conftest.MODEL_FOCUS)
    assert by[("model PSF -5.0um", "")]["e1r"] < by[("model PSF -1.5um", "")]["e1r"] < by[("model PSF +2.0um", "")]["e1r"] < 0


def test_galaxy_columns_and_subsamples(result):
    g = result.galaxies
    for col in ("pointing", "chip", "x", "y", "e1", "e2", "e1_d", "e2_d", "e1_da", "e2_da", "e1_dai", "e2_dai",
                "e1r", "e2r", "e1r_dai", "e2r_dai", "d2", "dprime", "omega", "omega_g", "small", "large", "flags"):
        assert col in g.colnames, col
    assert_allclose(g["dprime"], np.sqrt(g["d2"]))
    # the paper's weight rule on the fixture's areas, A = pi (1.5 d'_true)^2
    assert_allclose(g["omega"], np.maximum(2.0, np.sqrt(g["area"] / np.pi)))
    d = np.asarray(g["dprime"])
    assert np.array_equal(g["large"], d > 1.5) and np.array_equal(g["small"], (d > 1.0) & (d < 1.5))


def test_stage_subsamples_cut_size_raw_and_e_per_stage():
    g = Table({"dprime": [1.2, 1.2, 2.0, 2.0, 2.0, 1.7], "e1": [0.1, 0.1, 0.1, 0.9, 0.1, 0.1],
               "e2": [0.0] * 6, "e1_dai": [0.1, 0.9, 0.1, 0.1, 0.1, 0.1], "e2_dai": [0.0] * 6,
               "flags": [0, 0, 0, 0, F.EDGE, 0]})
    raw = stage_subsamples(g, small_range=(1.0, 1.5), large_min=1.5, e_max=0.5)
    assert list(raw["small"]) == [True, True, False, False, False, False]
    assert list(raw["large"]) == [False, False, True, False, False, True]  # |e| >= 0.5 and a bad measurement out
    final = stage_subsamples(g, "d,a,i", small_range=(1.0, 1.5), large_min=1.5, e_max=0.5)
    # the size cut stays on the raw d', the e cut moves to the stage's own e
    assert list(final["small"]) == [True, False, False, False, False, False]
    assert list(final["large"]) == [False, False, True, True, False, True]


def test_one_rule_for_the_stars_the_psf_model_uses(result):
    for table in result.stars.values():  # the pipeline's selection, as tab:stats and the dashboard use it
        assert np.array_equal(used_for_psf(table), np.asarray(table["selected"], bool))
        assert np.all(np.asarray(table["flags"])[used_for_psf(table)] == 0)
    # without a selection column: any flag excludes a star (a saturated one too)
    stars = Table({"flags": [0, F.SATURATED, F.STAR_REJECTED, F.EDGE]})
    assert list(used_for_psf(stars)) == [True, False, False, False]


def test_profiles_cover_every_stats_row(result):
    for r in result.stats:
        prof = result.profiles[(r["sample"], r["corrections"])]
        assert len(prof) == PARAMS.radial_bins
        assert prof["n"].sum() == r["n"], (r["sample"], r["corrections"])
    assert ("large galaxies", "model") in result.profiles


def test_shear_recovers_the_input(result):
    """Rings of 8 position angles cancel the intrinsic ellipticities, so the
    recovered shear per chip is the input one up to the method's response error
    (a few % of gamma) and the pixel noise (~1e-4)."""
    shear = result.shear
    assert set(shear.colnames) >= {"pointing", "chip", "n", "G", "gamma1", "gamma2", "gamma1_err", "gamma2_err",
                                   "gamma1_true", "gamma2_true"}
    for row in shear:
        for k in (1, 2):
            got, true = row[f"gamma{k}"], row[f"gamma{k}_true"]
            assert abs(got - true) < 0.05 * abs(true) + 1e-3, f"chip {row['chip']} gamma{k}: {got:.5f} vs {true:.5f}"
    # the fit against the input travels with the table (shear.ecsv, the CLI summary, the dashboard)
    from ksbcore.shear import compare_to_truth
    assert shear.meta["truth_fit"] == compare_to_truth(shear) and "truth_fit_error" not in shear.meta


def test_cheap_parameter_changes_do_not_remeasure(tiny_dataset):
    pipe = pl.Pipeline(tiny_dataset)
    base = pipe.run(PARAMS)
    calls = dict(pipe.calls)
    cheap = dataclasses.replace(PARAMS, e_max=0.7, small_range=(1.1, 1.6), large_min=2.0, radial_bins=4)
    res = pipe.run(cheap)
    assert pipe.calls == calls, f"{calls} -> {pipe.calls}"
    # How fast the cheap re-run is belongs to benchmarks/bench_pipeline.py, not to a test.
    assert len(res.profiles[("camera distortion", "")]) == 4
    assert res.galaxies["large"].sum() < base.galaxies["large"].sum()
    # a new fit order refits and re-corrects, but measures nothing
    pipe.run(dataclasses.replace(PARAMS, fit_order=2))
    assert pipe.calls["fit_psf"] == calls["fit_psf"] + 1 and pipe.calls["correct"] == calls["correct"] + 1
    assert pipe.calls["measure_stars"] == calls["measure_stars"]
    assert pipe.calls["measure_galaxies"] == calls["measure_galaxies"]
    # a new galaxy weight re-measures the galaxies only
    pipe.run(dataclasses.replace(PARAMS, weight_rule="fixed", omega_fixed=2.5))
    assert pipe.calls["measure_galaxies"] == calls["measure_galaxies"] + 1
    assert pipe.calls["measure_stars"] == calls["measure_stars"]


def test_process_pointing_is_pure_and_matches_the_pipeline(pipe, result):
    spec = pipe.dataset.field("p01")
    images, catalogue = spec.read_images(), spec.read_catalogue()
    model = pipe.fitted_psf(PARAMS)
    a = pl.process_pointing(images, catalogue, model, PARAMS)
    b = pl.process_pointing(images, catalogue, model, PARAMS)
    # the pipeline keeps the files' float32 pixels (half the memory); read as float64 here,
    # they must measure bit for bit the same
    assert {im.data.dtype for im in images.values()} == {np.dtype(np.float64)}
    assert {im.data.dtype for im in pipe.field_images("p01").values()} == {np.dtype(np.float32)}
    for col in ("e1_dai", "e2_dai", "x", "y"):
        assert np.array_equal(np.asarray(a[col]), np.asarray(b[col]), equal_nan=True)
        assert np.array_equal(np.asarray(a[col]), np.asarray(result.galaxies[col]), equal_nan=True)
    # a constant sky is estimated and subtracted: the shapes do not change beyond noise
    sky = {c: im.data + 250.0 for c, im in images.items()}
    c = pl.process_pointing(sky, catalogue, model, PARAMS)
    assert_allclose(c["sky"], 250.0, atol=0.05)
    assert_allclose(c["e1_dai"], a["e1_dai"], atol=2e-3)


def test_run_to_directory_and_cli(tiny_dataset, tmp_path):
    out = tmp_path / "out"
    res = pl.run_to_directory(tiny_dataset, out, PARAMS)
    for name in ("galaxies.fits", "stars.fits", "psf_model.ecsv", "stats.ecsv", "shear.ecsv"):
        assert (out / name).is_file(), name
    stats = Table.read(out / "stats.ecsv")
    assert tuple(stats.colnames) == STATS_COLUMNS and len(stats) == len(res.stats)
    galaxies = Table.read(out / "galaxies.fits")
    assert len(galaxies) == len(res.galaxies) and "e1_dai" in galaxies.colnames
    from ksbcore import cli

    out2 = tmp_path / "cli"
    assert cli.main(["run", "--data", str(tiny_dataset), "--out", str(out2), "--fit-order", "3", "--quiet"]) == 0
    shear = Table.read(out2 / "shear.ecsv")
    assert {"pointing", "chip", "n", "G", "gamma1", "gamma2", "gamma1_true"} <= set(shear.colnames)
    assert len(shear) == 3


@pytest.mark.parametrize("r", [12.0, 16.0, 20.0])
def test_neighbour_contamination_is_the_measured_change_of_e(r):
    """A Gaussian star (sigma 1.6 px, omega 4 px) and a Gaussian neighbour of
    a twentieth of its flux at distance r: the estimate is the change of the
    measured ellipticity to first order in the neighbour's light."""
    from ksbcore.moments import measure_moments

    sigma, omega, q = 1.6, 4.0, 0.05
    yy, xx = np.mgrid[0:96, 0:96].astype(float)

    def gauss(x0, y0, flux):
        return flux * np.exp(-((xx - x0) ** 2 + (yy - y0) ** 2) / (2 * sigma**2))

    x0 = y0 = 48.0
    xn, yn = x0 + r * np.cos(0.5), y0 + r * np.sin(0.5)
    alone = measure_moments(gauss(x0, y0, 1.0), [x0], [y0], omega)
    both = measure_moments(gauss(x0, y0, 1.0) + gauss(xn, yn, q), [x0], [y0], omega)
    measured = np.hypot(both["e1"][0] - alone["e1"][0], both["e2"][0] - alone["e2"][0])
    d2 = float(alone["d2"][0])
    assert d2 == pytest.approx(1 / (1 / sigma**2 + 1 / omega**2), rel=1e-6)
    estimate = pl.neighbour_contamination([x0, xn], [y0, yn], [2, 2], [1.0, q], [d2, d2], omega)
    # second order in q: 2% at r = 12 (delta e = 0.008), < 0.3% beyond
    assert estimate[0] == pytest.approx(measured, rel=0.03 if r < 14 else 3e-3)
    # the neighbour's own estimate scales with the inverse flux ratio
    assert estimate[1] == pytest.approx(estimate[0] / q**2, rel=1e-12)


def test_neighbour_contamination_edge_cases():
    # other chips and far neighbours do not count; a bad flux counts as equal
    c = pl.neighbour_contamination([0, 3, 100], [0, 0, 0], [2, 3, 2], [1.0, 1.0, 1.0], [0.7] * 3, 2.0)
    assert np.all(c == 0)
    c = pl.neighbour_contamination([0, 9], [0, 0], [2, 2], [1.0, np.nan], [0.7, 0.7], 2.0)
    assert c[0] == c[1] > 0.003


def test_atodsat_is_a_count_of_saturated_pixels_not_a_saturation_level():
    """WFPC2 SCI headers carry ATODSAT = the number of A/D-saturated pixels
    (0 in the real U2EQ0201T); read as a level it would reject every star."""
    header = fits.Header({"ATODSAT": 0})
    assert _saturation_level(header) == np.inf
    assert _saturation_level(header, {"saturation_dn": 3500.0}) == 3500.0
    assert _saturation_level(fits.Header({"ATODSAT": 0, "SATURATE": 4095.0})) == 4095.0
