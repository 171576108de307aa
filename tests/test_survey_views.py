"""The survey views' aggregates (dashboard.survey) against hand-made cases, and
the survey tab's figures in the Bokeh document on the tiny data set."""

import numpy as np
import pytest
from astropy.table import Table
from bokeh.document import Document
from bokeh.models import Image, Plot
from panel.io.location import Location

import dashboard.app  # noqa: F401 - the HoloViews Bokeh extension, as the served app loads it
from dashboard import plots, survey
from dashboard.tabs.survey import KEY_GALAXY
from dashboard.viewer import Dashboard
from ksbcore.pipeline import Pipeline
from ksbcore.wfpc2 import WFPC2

NX = WFPC2.chip_shape(2)[0]  # 800 px
CELL = NX / survey.CELLS  # 100 px


def galaxies(chip, x, y, e1, e2):
    return Table({"chip": np.asarray(chip, int), "x": np.asarray(x, float), "y": np.asarray(y, float),
                  "e1_dai": np.asarray(e1, float), "e2_dai": np.asarray(e2, float)})


def test_cell_means_are_the_means_of_the_galaxies_in_each_cell():
    rng = np.random.default_rng(7)
    # cell (0, 0) of chip 2 (pixels -0.5 .. 99.5): 6 galaxies; cell (3, 5) of chip 3: 5; cell (7, 7): 3 (too few)
    n = (6, 5, 3)
    x = np.concatenate([rng.uniform(-0.5, CELL - 0.5, n[0]), 3 * CELL + rng.uniform(-0.5, CELL - 0.5, n[1]),
                        [NX - 1.0, NX - 2.0, NX - 50.0]])
    y = np.concatenate([rng.uniform(-0.5, CELL - 0.5, n[0]), 5 * CELL + rng.uniform(-0.5, CELL - 0.5, n[1]),
                        [NX - 1.0, NX - 3.0, NX - 60.0]])
    chip = np.repeat([2, 3, 3], n)
    e1, e2 = rng.normal(0.0, 0.3, sum(n)), rng.normal(0.0, 0.3, sum(n))
    table = galaxies(chip, x, y, e1, e2)
    mask = np.ones(len(table), bool)
    cells = survey.cell_means(table, mask, "_dai", WFPC2, cells=survey.CELLS)
    assert cells.meta["cells"] == survey.CELLS
    assert list(cells["chip"]) == [2, 3] and list(cells["n"]) == [6, 5]
    np.testing.assert_allclose(cells["x"], [CELL / 2 - 0.5, 3.5 * CELL - 0.5])
    np.testing.assert_allclose(cells["y"], [CELL / 2 - 0.5, 5.5 * CELL - 0.5])
    for row, sel in zip(cells, (slice(0, 6), slice(6, 11))):
        np.testing.assert_allclose([row["e1"], row["e2"]], [e1[sel].mean(), e2[sel].mean()], rtol=1e-12)
        np.testing.assert_allclose([row["e1_err"], row["e2_err"]],
                                   [e1[sel].std(ddof=1) / np.sqrt(sel.stop - sel.start),
                                    e2[sel].std(ddof=1) / np.sqrt(sel.stop - sel.start)], rtol=1e-9)
    # the mask is obeyed: without the first galaxy, cell (0, 0) has 5, with a new mean
    mask[0] = False
    fewer = survey.cell_means(table, mask, "_dai", WFPC2, cells=survey.CELLS)
    assert list(fewer["n"]) == [5, 5]
    np.testing.assert_allclose(fewer["e1"][0], e1[1:6].mean(), rtol=1e-12)
    # nothing selected: an empty table with the columns
    none = survey.cell_means(table, np.zeros(len(table), bool), "_dai", WFPC2, cells=survey.CELLS)
    assert len(none) == 0 and none.colnames == cells.colnames


def test_cells_per_side_keep_about_25_galaxies_a_cell():
    assert survey.cells_per_side([]) == 1
    assert survey.cells_per_side([10, 30, 12]) == 1  # median 12 < 4 x 25
    assert survey.cells_per_side([100, 120, 90]) == 2
    assert survey.cells_per_side([900, 1000, 5]) == 6
    assert survey.cells_per_side([20000, 22000, 21000]) == survey.CELLS
    # chosen when not given: two chips of 100 galaxies -> 2 x 2 cells of 25
    rng = np.random.default_rng(3)
    table = galaxies(np.repeat([2, 3], 100), rng.uniform(0, NX - 1, 200), rng.uniform(0, NX - 1, 200),
                     rng.normal(0, 0.3, 200), rng.normal(0, 0.3, 200))
    cells = survey.cell_means(table, np.ones(200, bool), "_dai", WFPC2, min_count=1)
    assert cells.meta["cells"] == 2 and len(cells) == 8 and cells["n"].sum() == 200


def one_whisker_ends(table, scale):
    seg = plots.whisker_segments(table["chip"], table["x"], table["y"], table["e1_dai"], table["e2_dai"], scale,
                                 instrument=WFPC2)
    return seg["X0"][0], seg["Y0"][0], seg["X1"][0], seg["Y1"][0]


@pytest.mark.parametrize("e", [(0.4, 0.0), (0.0, 0.4), (-0.25, 0.3), (0.3, -0.05)])
def test_a_rasterised_whisker_covers_each_pixel_it_crosses_once(e):
    table = galaxies([3], [400.0], [400.0], [e[0]], [e[1]])
    scale = 400.0  # 160 mosaic units long at |e| = 0.4
    X0, Y0, X1, Y1 = one_whisker_ends(table, scale)
    pixels = 100
    cx, cy = 0.5 * (X0 + X1), 0.5 * (Y0 + Y1)
    x_range, y_range = (cx - 101.3, cx + 98.7), (cy - 99.1, cy + 100.9)  # 2 units a pixel
    mask = np.ones(1, bool)
    counts, n = survey.whisker_raster(table, mask, "_dai", scale, WFPC2, x_range, y_range, pixels=pixels)
    assert n == 1 and counts.shape == (pixels, pixels)
    hit = np.isfinite(counts)
    assert np.all(counts[hit] == 1)
    # one pixel per column (or row) along the longer axis, from the first end's to the last's
    u0, u1 = (np.array([X0, X1]) - x_range[0]) / 2.0
    v0, v1 = (np.array([Y0, Y1]) - y_range[0]) / 2.0
    along_u = abs(u1 - u0) >= abs(v1 - v0)
    a, b = (u0, u1) if along_u else (v0, v1)
    assert hit.sum() == abs(int(np.floor(b)) - int(np.floor(a))) + 1
    rows, cols = np.nonzero(hit)
    assert {int(np.floor(v0)), int(np.floor(v1))} <= set(rows.tolist())
    assert {int(np.floor(u0)), int(np.floor(u1))} <= set(cols.tolist())
    # the same whisker twice counts twice; masked out, nothing
    twice = survey.whisker_raster(table[[0, 0]], np.ones(2, bool), "_dai", scale, WFPC2, x_range, y_range,
                                  pixels=pixels)[0]
    assert np.array_equal(np.isfinite(twice), hit) and np.all(twice[hit] == 2)
    assert np.all(np.isnan(survey.whisker_raster(table, ~mask, "_dai", scale, WFPC2, x_range, y_range,
                                                 pixels=pixels)[0]))


def test_a_whisker_outside_the_range_shown_is_not_drawn():
    table = galaxies([3], [400.0], [400.0], [0.4], [0.0])
    X0, Y0, X1, Y1 = one_whisker_ends(table, 400.0)
    far = max(X0, X1) + 10.0
    counts, n = survey.whisker_raster(table, np.ones(1, bool), "_dai", 400.0, WFPC2, (far, far + 100.0),
                                      (Y0 - 50.0, Y0 + 50.0), pixels=50)
    assert n == 1 and np.all(np.isnan(counts))


def figure(root, name):
    found = [m for m in root.references() if isinstance(m, Plot) and m.name == name]
    assert len(found) == 1, f"{len(found)} figures named {name!r}"
    return found[0]


def test_the_survey_tab_draws_the_cell_means_and_the_raster(tiny_dataset):
    dash = Dashboard(Pipeline(tiny_dataset), location=Location(search="?distortion=none&view=survey&subsample=large"))
    root = dash.__panel__().get_root(Document())
    result = dash.result
    mask = survey.sample_mask(result.galaxies, "d,a,i", subsample="large", small_range=tuple(result.params.small_range),
                              large_min=dash.state.large_min_figures, e_max=result.params.e_max,
                              chips=dash.state.chips)
    assert mask.sum() > 0
    cells = survey.cell_means(result.galaxies, mask, "_dai", dash.pipeline.instrument)
    assert len(cells) > 0
    kinds = [r.data_source.data["kind"] for r in figure(root, "survey_cells").renderers
             if "kind" in r.data_source.data]
    assert sum(k == "whisker" for k in kinds[0]) == len(cells)
    images = [r for r in figure(root, "survey_every").renderers if isinstance(r.glyph, Image)]
    assert len(images) == 1
    image = np.asarray(images[0].data_source.data["image"][0], float)
    assert np.nansum(image) > 0
    # the raster of the whole mosaic, as dashboard.survey makes it (flipped: HoloViews' rows run downwards)
    axes = plots.mosaic_axes(dash.pipeline.instrument, dash.pipeline.instrument.science_chips)
    expected, n = survey.whisker_raster(result.galaxies, mask, "_dai", dash.state.whisker_scale / KEY_GALAXY,
                                        dash.pipeline.instrument, axes["xlim"], axes["ylim"])
    assert n == mask.sum()
    np.testing.assert_array_equal(np.isfinite(image), np.isfinite(expected))
    np.testing.assert_allclose(np.nansum(image), np.nansum(expected))
