"""PSF QA and the per-method m, c on a data set (ksbcore.psfqa, ksbcore.method_bias),
through the pipeline and its cache, on the tiny analytic data set of tests/conftest.py."""

import dataclasses
import shutil

import numpy as np
import pytest

from ksbcore import flags as F
from ksbcore import psfqa
from ksbcore.errors import DataError
from ksbcore.io import load_dataset
from ksbcore.method_bias import BIAS_COLUMNS, method_bias
from ksbcore.params import Params
from ksbcore.pipeline import Pipeline
from ksbcore.pointing import camera_phi
from ksbcore.measure import sky_and_noise
from ksbcore.rho import rho_statistics
from ksbcore.shear import compare_to_truth, shear_table

PARAMS = Params(fit_order=2)


@pytest.fixture(scope="module")
def pipe(tiny_dataset):
    return Pipeline(tiny_dataset)


def test_rho_of_both_models_through_the_cache(pipe):
    table = psfqa.model_rho(pipe, PARAMS)
    assert set(table["model"]) == {"moment", "pixel"}
    assert sorted(set(table["rho"])) == [1, 2, 3, 4, 5]
    fits = pipe.calls["fit_psf"]
    assert psfqa.model_rho(pipe, PARAMS) is table and pipe.calls["fit_psf"] == fits  # cached
    # the moment rows are rho_statistics of the moment model, pairs within each star field and chip
    model = pipe.fitted_psf(PARAMS)
    stars = pipe.psf_stars(PARAMS)
    groups = np.char.add(np.char.add(np.asarray(stars["field"]).astype(str), "/"), np.asarray(stars["chip"]).astype(str))
    direct = rho_statistics(model, groups=groups)
    moment = table[table["model"] == "moment"]
    np.testing.assert_array_equal(moment["xip"], direct["xip"])
    assert np.nansum(moment["npairs"]) > 0 and table.meta["n_stars"]["moment"] == direct.meta["n_stars"]


def test_rho_of_the_moment_model_alone_does_not_fit_the_pixel_model(tiny_dataset):
    """The dashboard shows the moment model's rho at once and fits the pixel model on request."""
    pipe = Pipeline(tiny_dataset)
    alone = psfqa.model_rho(pipe, PARAMS, models=("moment",))
    assert set(alone["model"]) == {"moment"} and list(alone.meta["n_stars"]) == ["moment"]
    assert pipe.resolve(psfqa.model_params(PARAMS, "pixel")).key("psf_model") not in pipe._caches["psf_model"]
    both = psfqa.model_rho(pipe, PARAMS)
    moment = both[both["model"] == "moment"]
    np.testing.assert_array_equal(alone["xip"], moment["xip"])
    np.testing.assert_array_equal(alone["npairs"], moment["npairs"])
    with pytest.raises(DataError, match="no PSF model"):
        psfqa.model_rho(pipe, PARAMS, models=())


def test_star_stamps_follow_the_rows_asked(pipe):
    stars = pipe.star_moments("M4", PARAMS.omega_star)
    chips = np.asarray(stars["chip"])
    rows = [int(np.flatnonzero(chips == 3)[2]), int(np.flatnonzero(chips == 2)[5]), int(np.flatnonzero(chips == 3)[0])]
    for which in psfqa.MODELS:
        table = psfqa.star_stamps(pipe, PARAMS, "M4", rows, which)
        assert list(table["row"]) == rows and list(table["chip"]) == [3, 2, 3]
        # the same as psf_stamps on the chip's image after its sky
        image = np.asarray(pipe.field_images("M4")[3].data, float)
        sky, sigma = sky_and_noise(image)
        p = psfqa.model_params(PARAMS, which)
        x, y = np.asarray(stars["x"])[rows[0]], np.asarray(stars["y"])[rows[0]]
        phi = None if which == "pixel" else camera_phi([3], [x], [y], pipe.resolve(p).distortion, pipe.instrument)
        one = psfqa.psf_stamps(pipe.fitted_psf(p), image - sky, 3, [x], [y], variance=sigma**2, phi=phi)
        np.testing.assert_allclose(table["residual"][0], one["residual"][0])
        assert np.isfinite(table["chi2"]).all()
    with pytest.raises(DataError, match="rows"):
        psfqa.star_stamps(pipe, PARAMS, "M4", [len(stars)], "moment")
    with pytest.raises(DataError, match="must be one of"):
        psfqa.star_stamps(pipe, PARAMS, "M4", rows, "gaussian")


def test_chip_residuals_average_the_stars_the_model_used(pipe):
    for which in psfqa.MODELS:
        table = psfqa.chip_residuals(pipe, PARAMS, which)
        model = pipe.fitted_psf(psfqa.model_params(PARAMS, which))
        used = model.stars[np.asarray(model.stars["used"], bool)]
        for row in table:
            assert 0 < row["n"] <= int((np.asarray(used["chip"]) == row["chip"]).sum())
            assert row["residual"].shape == (2 * psfqa.STAMP_HALF + 1,) * 2
            assert np.isfinite(row["rms"])
        assert psfqa.chip_residuals(pipe, PARAMS, which) is table


def test_method_bias_on_the_same_galaxies(pipe):
    table = method_bias(pipe, PARAMS)
    assert tuple(table.colnames) == BIAS_COLUMNS and list(table["method"]) == ["paper", "improved", "exact"]
    assert len(set(table["n_galaxies"])) == 1 and table["n_galaxies"][0] > 0
    # the selection, made here independently: large by the improved chain's d', good in every method
    runs = {m: pipe.galaxies(dataclasses.replace(PARAMS, method=m)) for m in table["method"]}
    keep = np.asarray(runs["improved"]["large"], bool)
    for galaxies in runs.values():
        keep &= (np.asarray(galaxies["flags"]) & F.BAD_MOMENTS) == 0
        keep &= np.hypot(np.asarray(galaxies["e1_dai"]), np.asarray(galaxies["e2_dai"])) < PARAMS.e_max
    assert table["n_galaxies"][0] == keep.sum()
    for row in table:
        shear = shear_table(runs[row["method"]][keep], chips=PARAMS.chips, e_max=PARAMS.e_max, sample="all",
                            truth=pipe.dataset.read_truth())
        fit = compare_to_truth(shear)
        for name in ("m", "m_err", "c1", "c2", "chi2"):
            assert row[name] == pytest.approx(fit[name], rel=1e-12, abs=1e-15), (row["method"], name)
    assert np.all(np.asarray(table["m_err"]) > 0)
    assert method_bias(pipe, PARAMS) is table  # cached


def test_the_noise_bias_correction_changes_the_exact_row_and_only_that_row(pipe):
    """m, c per method follow ``noise_bias`` as shear.ecsv does: the exact method's shear loses its
    galaxies' second-order noise bias (ksbcore.noise_bias.in_effect), the moment chains' do not."""
    plain = method_bias(pipe, PARAMS)
    params = dataclasses.replace(PARAMS, noise_bias="second_order")
    corrected = method_bias(pipe, params)
    assert list(plain["noise_bias"]) == ["none", "none", "none"]
    assert list(corrected["noise_bias"]) == ["none", "none", "second_order"]
    assert list(plain["n_galaxies"]) == list(corrected["n_galaxies"])  # the same galaxies
    numbers = BIAS_COLUMNS[BIAS_COLUMNS.index("n_chips"):]
    for before, after in zip(plain, corrected):
        changed = [name for name in numbers if before[name] != after[name]]
        if before["method"] == "exact":
            assert {"m", "c1", "c2"} <= set(changed), changed
        else:
            assert changed == [], (before["method"], changed)
    # the exact row is the fit of the exact run's shear with each galaxy's bias subtracted
    runs = {m: pipe.galaxies(dataclasses.replace(params, method=m)) for m in corrected["method"]}
    keep = np.asarray(runs["improved"]["large"], bool)
    for galaxies in runs.values():
        keep &= (np.asarray(galaxies["flags"]) & F.BAD_MOMENTS) == 0
        keep &= np.hypot(np.asarray(galaxies["e1_dai"]), np.asarray(galaxies["e2_dai"])) < PARAMS.e_max
    exact = runs["exact"][keep]
    assert np.all(np.isfinite(np.asarray(exact["G_noise_bias"]))) and np.any(np.asarray(exact["G_noise_bias"]) != 0)
    fit = compare_to_truth(shear_table(exact, chips=PARAMS.chips, e_max=PARAMS.e_max, sample="all",
                                       truth=pipe.dataset.read_truth(), noise_bias="second_order"))
    row = corrected[corrected["method"] == "exact"][0]
    for name in ("m", "m_err", "c1", "c2", "chi2"):
        assert row[name] == pytest.approx(fit[name], rel=1e-12, abs=1e-15), name


def test_method_bias_needs_a_truth(pipe, tmp_path):
    root = tmp_path / "no_truth"
    shutil.copytree(pipe.dataset.path, root)
    text = (root / "dataset.toml").read_text().replace('truth = "truth/shear_truth.ecsv"\n', "")
    (root / "dataset.toml").write_text(text)
    assert load_dataset(root).read_truth() is None
    with pytest.raises(DataError, match="no truth table"):
        method_bias(Pipeline(root), PARAMS)
