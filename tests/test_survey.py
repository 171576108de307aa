"""ksbcore simulate --survey: a data set of many pointings reusing a base data set's files."""

import numpy as np
import pytest

from ksbcore.cli import main
from ksbcore.errors import DataError
from ksbcore.io import load_dataset
from ksbcore.pipeline import CACHE_PER_KIND, Params, Pipeline
from ksbcore.simulate.survey import make_survey


def test_survey_reuses_the_base_pointings(tiny_dataset, tmp_path):
    out = make_survey(tmp_path / "survey", 5, base=tiny_dataset)
    base, survey = load_dataset(tiny_dataset), load_dataset(out)
    assert survey.warnings == ()
    assert [f.name for f in survey.fields if f.kind != "galaxies"] == [f.name for f in base.fields
                                                                        if f.kind != "galaxies"]
    pointings = survey.of_kind("galaxies")
    assert [f.name for f in pointings] == ["s001", "s002", "s003", "s004", "s005"]
    source = base.of_kind("galaxies")
    for k, spec in enumerate(pointings):
        reused = source[k % len(source)]
        assert spec.image.resolve() == reused.image.resolve()
        assert spec.catalogue.resolve() == reused.catalogue.resolve()
        assert "reused" in spec.meta["description"]
    truth, base_truth = survey.read_truth(), base.read_truth()
    assert len(truth) == 5 * len(base_truth)
    first = truth[np.asarray(truth["pointing"]) == "003"]
    assert np.array_equal(np.asarray(first["gamma1_true"]), np.asarray(base_truth["gamma1_true"]))


def test_survey_runs_like_its_base(tiny_dataset, tmp_path):
    """Every survey pointing gives its base pointing's galaxies, value for value."""
    out = make_survey(tmp_path / "survey", 2, base=tiny_dataset)
    params = Params(distortion="none")
    base = Pipeline(tiny_dataset).galaxies(params)
    survey = Pipeline(out).galaxies(params)
    assert len(survey) == 2 * len(base)
    for label in ("001", "002"):
        rows = survey[np.asarray(survey["pointing"]) == label]
        assert np.array_equal(np.asarray(rows["e1_dai"]), np.asarray(base["e1_dai"]), equal_nan=True)


def test_a_survey_of_more_fields_than_the_cache_keeps_no_pointing_images(tiny_dataset, tmp_path):
    """Pointings measured in order, more fields than the inputs cache holds: each pointing's
    images would be dropped before it is asked for again (and would push the star fields'
    out), so they are read afresh for each measurement and none is kept; the star fields'
    images stay.  A data set whose fields all fit keeps its pointings' images, as before."""
    params = Params(distortion="none")
    small = Pipeline(make_survey(tmp_path / "small", 2, base=tiny_dataset))
    small.galaxies(params)
    assert {"s001", "s002", "M4", "NGC6572"} <= set(small._caches["inputs"]._values)
    n_other = len([f for f in load_dataset(tiny_dataset).fields if f.kind != "galaxies"])
    large = Pipeline(make_survey(tmp_path / "large", CACHE_PER_KIND - n_other + 1, base=tiny_dataset))
    assert len(large.dataset.fields) == CACHE_PER_KIND + 1
    galaxies = large.galaxies(params)
    kept = set(large._caches["inputs"]._values)
    assert not kept & {f.name for f in large.dataset.of_kind("galaxies")}
    assert {"M4", "NGC6572"} <= kept
    assert large.calls["measure_galaxies"] == CACHE_PER_KIND - n_other + 1
    first = galaxies[np.asarray(galaxies["pointing"]) == "001"]
    assert np.array_equal(np.asarray(first["e1_dai"]), np.asarray(small.galaxies(params)["e1_dai"])[:len(first)],
                          equal_nan=True)


def test_survey_arguments(tiny_dataset, tmp_path, capsys):
    with pytest.raises(DataError, match="pointings=0"):
        make_survey(tmp_path / "a", 0, base=tiny_dataset)
    assert main(["simulate", "--survey", "--pointings", "3", "--base", str(tiny_dataset)]) != 0
    assert "give --out" in capsys.readouterr().err
    assert main(["simulate", "--survey", "--pointings", "3", "--base", str(tiny_dataset),
                 "--out", str(tmp_path / "b")]) == 0
    assert len(load_dataset(tmp_path / "b").of_kind("galaxies")) == 3
    # a second time: refused without --overwrite, replaced with it
    assert main(["simulate", "--survey", "--pointings", "4", "--base", str(tiny_dataset),
                 "--out", str(tmp_path / "b")]) != 0
    assert main(["simulate", "--survey", "--pointings", "4", "--base", str(tiny_dataset),
                 "--out", str(tmp_path / "b"), "--overwrite"]) == 0
    assert len(load_dataset(tmp_path / "b").of_kind("galaxies")) == 4
