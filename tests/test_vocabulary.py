"""One vocabulary of stages and methods, correction strategies, and modules
that are not shadowed by their functions."""

import importlib

import numpy as np
import pytest

import ksbcore
from ksbcore import strategies
from ksbcore.errors import DataError
from ksbcore.vocabulary import MOMENT_METHODS, STAGE_SUFFIX, Method, Stage


def test_stage_spellings():
    assert [s.label for s in Stage] == ["", "d", "d,a", "d,a,i"]
    assert [s.title for s in Stage] == ["raw", "d", "d,a", "d,a,i"]
    assert [s.key for s in Stage] == ["raw", "d", "da", "dai"]
    assert [s.suffix for s in Stage] == ["", "_d", "_da", "_dai"]
    assert STAGE_SUFFIX == {"": "", "d": "_d", "d,a": "_da", "d,a,i": "_dai"}
    for stage in Stage:
        for text in (stage.label, stage.title, stage.key, stage):
            assert Stage.parse(text) is stage
    with pytest.raises(ValueError, match="d,a,i"):
        Stage.parse("ad")
    assert Stage.upto("da") == [Stage.RAW, Stage.D, Stage.DA]


def test_methods_and_strategies():
    assert Method("paper") == "paper" and str(Method.IMPROVED) == "improved"
    assert set(MOMENT_METHODS) <= set(strategies.names())
    with pytest.raises(DataError, match="expected one of improved, paper"):
        strategies.get("exact-ish")


@pytest.mark.parametrize("method", MOMENT_METHODS)
def test_moment_strategy_is_the_engine(method):
    """The strategy returns exactly what ksbcore.correct.correct_stages gives, keyed by Stage."""
    from ksbcore.correct import correct_stages
    from ksbcore.moments import measure_moments
    from ksbcore.psf import psf_moments

    yy, xx = np.mgrid[0:64, 0:64].astype(float)
    image = np.exp(-((xx - 32) ** 2 / 6.0 + (yy - 32) ** 2 / 4.0))
    moments = measure_moments(image, [32.0], [32.0], 3.0)
    star = measure_moments(np.exp(-((xx - 32) ** 2 + (yy - 32) ** 2) / 1.6), [32.0], [32.0], 2.0)
    strategy = strategies.get(method)
    psf = strategy.star_psf(star, 2.0)
    assert np.array_equal(np.asarray(psf["p11"]), np.asarray(psf_moments(star, 2.0, method=method)["p11"]))
    ours = strategy.correct(moments, psf, None, "dai")
    theirs = correct_stages(moments, psf, stages="dai", method=method)
    assert list(ours) == [Stage.D, Stage.DA, Stage.DAI]
    for stage, table in ours.items():
        assert np.array_equal(np.asarray(table["e1"]), np.asarray(theirs[stage.key]["e1"]))


def test_shear_and_correct_are_modules_and_functions():
    for name in ("shear", "correct"):
        module = importlib.import_module(f"ksbcore.{name}")
        assert getattr(ksbcore, name) is module, name
        assert callable(module) and getattr(module, name).__module__ == module.__name__
    import ksbcore.shear as m

    assert m.compare_to_truth is ksbcore.shear.compare_to_truth
    table = {"e1": np.array([0.1, -0.1]), "e2": np.array([0.0, 0.0]), "lam": np.zeros(2), "mu1": np.zeros(2),
             "mu2": np.zeros(2), "flags": np.zeros(2, int)}
    from astropy.table import Table

    assert ksbcore.shear(Table(table)) == m.shear(Table(table))


def test_a_method_that_measures_through_the_psf_model(tiny_dataset, monkeypatch):
    """The seam of a deconvolving method: the strategy's measure() gets the
    fitted PSF model, and a new PSF fit re-measures the galaxies."""
    from ksbcore.pipeline import Params, Pipeline

    strategy = strategies.get("improved")
    seen = []

    def measure(images, catalogue, omega, name, *, psf_model=None):
        seen.append(psf_model)
        return strategies.CorrectionStrategy.measure(strategy, images, catalogue, omega, name)
    monkeypatch.setattr(strategy, "measures_through_psf", True)
    monkeypatch.setattr(strategy, "measure", measure)
    pipe = Pipeline(tiny_dataset)
    params = Params(distortion="none", fit_order=3)
    pipe.galaxies(params)
    assert seen and seen[-1] is pipe.fitted_psf(params)
    calls = pipe.calls["measure_galaxies"]
    pipe.galaxies(Params(distortion="none", fit_order=2))
    assert pipe.calls["measure_galaxies"] == calls + 1 and seen[-1] is pipe.fitted_psf(Params(distortion="none",
                                                                                            fit_order=2))
