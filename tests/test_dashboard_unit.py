"""The dashboard without a browser: plot geometry, state, and the Bokeh data
the app puts on the page as controls change (Panel's doc/how_to/test/pytest.md:
drive the parameters, assert on the state and the plotted data)."""

import os
from urllib.parse import parse_qsl

import holoviews as hv
import numpy as np
import panel as pn
import pytest
from astropy.table import Table
from bokeh.core.serialization import Serializer
from bokeh.document import Document
from bokeh.models import Column as BokehColumn
from bokeh.models import ColumnDataSource, Div, Plot, SaveTool
from bokeh.plotting import figure as bokeh_figure
from numpy.testing import assert_allclose
from panel.io.location import Location
from panel.io.state import set_curdoc

from dashboard import bound, controls, data, plots, profiles, urlstate, views
from dashboard.app import build_page
from dashboard.state import DashboardState
from dashboard.tabs import helpers, teaching, validity
from dashboard.viewer import Dashboard
from ksbcore import params as kp
from ksbcore import psf_quality, wfpc2
from ksbcore import validity as simulation
from ksbcore.rho import RHO_NAMES
from ksbcore.pipeline import Params, Pipeline

hv.extension("bokeh")


# --- plots: closed-form geometry ----------------------------------------------------

@pytest.mark.parametrize("chip", [2, 3, 4])
def test_whisker_is_a_headless_spin2_segment(chip):
    # |e| = 0.1 along the chip's x axis (e2 = 0): a segment of length scale * 0.1,
    # centred on the object, along the chip's x axis turned by the chip's mosaic angle.
    scale, e = 500.0, 0.1
    seg = plots.whisker_segments([chip], [400.0], [300.0], [e], [0.0], scale, instrument=wfpc2.WFPC2)
    length = np.hypot(seg["X1"] - seg["X0"], seg["Y1"] - seg["Y0"])[0]
    assert abs(length - scale * e) < 1e-9, f"length {length}, expected {scale * e}"
    X, Y = wfpc2.chip_to_mosaic(np.array([chip]), np.array([400.0]), np.array([300.0]))
    assert_allclose([(seg["X0"][0] + seg["X1"][0]) / 2, (seg["Y0"][0] + seg["Y1"][0]) / 2], [X[0], Y[0]], atol=1e-9)
    turn = np.deg2rad(wfpc2.mosaic_angle_deg(chip))
    direction = np.array([seg["X1"][0] - seg["X0"][0], seg["Y1"][0] - seg["Y0"][0]]) / length
    # spin 2: the segment has no head, so +-direction are the same whisker
    assert abs(abs(direction @ [np.cos(turn), np.sin(turn)]) - 1) < 1e-9, f"direction {direction}, chip angle {turn}"
    # e2 > 0 alone turns the whisker by +45 deg (atan2(e2, e1) / 2)
    seg2 = plots.whisker_segments([chip], [400.0], [300.0], [0.0], [e], scale, instrument=wfpc2.WFPC2)
    angle = np.arctan2(seg2["Y1"][0] - seg2["Y0"][0], seg2["X1"][0] - seg2["X0"][0])
    assert abs(np.sin(2 * (angle - turn - np.pi / 4))) < 1e-9, f"angle {np.rad2deg(angle)} deg"


def test_nonfinite_ellipticity_is_a_zero_length_whisker():
    seg = plots.whisker_segments([3], [10.0], [20.0], [np.nan], [0.1], 100.0, instrument=wfpc2.WFPC2)
    assert seg["X0"][0] == seg["X1"][0] and seg["Y0"][0] == seg["Y1"][0]


def test_profile_figure_draws_its_curves_and_redraws_in_place():
    table = Table({"r": [50.0, 150.0, 250.0], "e1r": [0.01, 0.02, np.nan], "e2r": [0.0, 0.0, 0.0],
                   "e1r_err": [0.001] * 3, "e2r_err": [0.001] * 3, "n": [3, 3, 0]})
    fig = profiles.ProfileFigure("e1r", "p")
    renderers = list(fig.figure.renderers)
    fig.update([{"label": "a", "table": table}, {"label": "b", "table": table, "dash": "dashed"}], "t")
    assert fig.figure.name == "p" and fig.figure.title.text == "t" and fig.figure.renderers == renderers
    assert list(fig.points.data["v"]) == [0.01, 0.02, 0.01, 0.02], "the NaN (empty) bin is not drawn"
    assert list(fig.points.data["sample"]) == ["a", "a", "b", "b"]
    # solid: the zero line, the solid curve (1 segment) and the 2 error bars of both samples, of +-1 sigma
    solid = {k: np.asarray(fig.solid.data[k]) for k in ("r", "v", "r1", "v1")}
    bar = solid["r"] == solid["r1"]
    assert len(solid["r"]) == 1 + 1 + 2 + 2 and np.allclose((solid["v1"] - solid["v"])[bar], 0.002), solid
    assert len(fig.dashed.data["r"]) == 1
    fig.update([{"label": "a", "table": None}], "empty")
    assert len(fig.points.data["r"]) == 0 and len(fig.solid.data["r"]) == 1 and len(fig.dashed.data["r"]) == 0
    assert fig.figure.renderers == renderers



def test_short_columns_reach_the_page_inside_the_message():
    """A profile update's columns go as JSON lists, not as one binary buffer (websocket frame)
    each; a column longer than INLINE_MAX stays a buffer; the values, NaN included, are kept."""
    table = Table({"r": [50.0, 150.0, 250.0], "e1r": [0.01, 0.02, np.nan], "e2r": [0.0, 0.0, 0.0],
                   "e1r_err": [0.001] * 3, "e2r_err": [0.001] * 3, "n": [3, 3, 0]})
    fig = profiles.ProfileFigure("e1r", "p")
    fig.update([{"label": "a", "table": table}], "t")
    for source in (fig.solid, fig.dashed, fig.points, fig.keys):
        serializer = Serializer(deferred=True)
        serializer.encode(source.data)
        assert serializer.buffers == [], f"{len(serializer.buffers)} buffers for {sorted(source.data)}"
    assert np.isnan(fig.keys.data["r"]).all() and len(fig.keys.data["r"]) == 1
    short, long = np.array([0.5, np.nan, np.inf]), np.arange(bound.INLINE_MAX + 1.0)
    sent = bound.inline_columns({"short": short, "long": long, "names": ["a"], "image": [np.ones((2, 2))]})
    assert isinstance(sent["short"], list) and np.array_equal(sent["short"], short, equal_nan=True)
    assert sent["long"] is long and sent["names"] == ["a"] and isinstance(sent["image"][0], np.ndarray)
    serializer = Serializer(deferred=True)
    serializer.encode(sent)
    assert len(serializer.buffers) == 2  # the long column and the image

# --- state, URL, arguments -------------------------------------------------------------

def test_state_builds_pipeline_params():
    state = DashboardState()
    assert state.to_params() == Params(), "the defaults are the pipeline's"
    state.param.update(star_field="M4", small_range=(1.1, 1.6), chips=[4, 2], fit_order=3)
    params = state.to_params()
    assert params.star_fields == ("M4",) and params.small_range == (1.1, 1.6) and params.chips == (2, 4)
    state.chips = []
    assert state.to_params().chips == (2, 3, 4), "no chip ticked means every WF chip, not an empty table"


def test_url_round_trip():
    location = Location(search="?radial_bins=5&chips=%5B2%2C+4%5D&small_range=%5B1.1%2C+1.4%5D&view=profiles")
    state = DashboardState()
    state.sync_url(location)
    assert (state.radial_bins, state.chips, state.small_range, state.view) == (5, [2, 4], (1.1, 1.4), "profiles")
    state.e_max = 0.7
    again = DashboardState()
    again.sync_url(Location(search=location.search))
    assert again.e_max == 0.7 and again.radial_bins == 5, location.search


def test_a_bad_url_value_is_a_note_and_the_rest_of_the_query_is_kept():
    location = Location(search="?fit_order=abc&radial_bins=99&view=nonsense&small_range=%5B3%2C+1%5D"
                               "&chips=%5B2%2C+9%5D&e_max=0.30000000000000004&foo=bar&omega_star=2.1")
    state = DashboardState()
    notes = {note.name: note for note in state.sync_url(location)}
    # omega_star=2.1 is rounded to the slider's step (0.25) without a note, as a slider would
    assert set(notes) == {"fit_order", "radial_bins", "view", "small_range", "chips"}, notes
    assert str(notes["fit_order"]) == "fit_order=abc: not a number; 5 is used instead"
    assert str(notes["radial_bins"]) == "radial_bins=99: above the highest allowed value 20; 20 is used instead"
    assert "view=nonsense: not one of distortion, psf" in str(notes["view"]) and notes["view"].used == "distortion"
    assert notes["small_range"].used == "[1.0, 1.5]" and "lower end is above" in notes["small_range"].reason
    assert "9 not among the choices" in str(notes["chips"])
    assert (state.fit_order, state.radial_bins, state.view, state.small_range) == (5, 20, "distortion", (1.0, 1.5))
    assert state.chips == [2] and state.e_max == 0.3 and state.omega_star == 2.0
    query = dict(parse_qsl(location.search.lstrip("?")))
    assert query["foo"] == "bar" and query["radial_bins"] == "20" and query["e_max"] == "0.3", query


def test_floats_in_the_url_are_rounded_to_the_widget_step():
    location = Location(search="")
    state = DashboardState()
    state.sync_url(location)
    state.wi_e1 = 0.1499999999999999  # as a slider's arithmetic gives it
    state.small_range = (1.1500000000000001, 1.6)
    query = dict(parse_qsl(location.search.lstrip("?")))
    assert query["wi_e1"] == "0.15" and query["small_range"] == "[1.15, 1.6]", query
    assert urlstate.round_to_step(2.1, 0.25) == 2.0 and urlstate.round_to_step(1 / 3, None) == 0.333333333333


def test_a_huge_url_value_is_quoted_short():
    state = DashboardState()
    notes = state.sync_url(Location(search="?view=" + "x" * 70000))
    assert len(notes) == 1 and len(str(notes[0])) < 200 and state.view == "distortion"


def test_the_test_server_serves_this_checkout():
    # the browser tests must exercise this tree's dashboard and ksbcore, not an installed copy
    from dashboard import testing

    path = testing.server_environment()["PYTHONPATH"].split(os.pathsep)
    assert path[0] == str(testing.REPO) and testing.APP == testing.REPO / "dashboard" / "app.py"


def test_data_argument():
    assert data.data_argument(["app.py"]) is None
    assert data.data_argument(["app.py", "--data", "/some/where"]) == "/some/where"
    with pytest.raises(ValueError, match="unrecognised --bogus"):
        data.data_argument(["app.py", "--bogus"])


def _alert_texts(template):
    return [str(obj.object) for obj in template.main if hasattr(obj, "alert_type")]


def test_bad_path_gives_a_message_in_the_page(tmp_path):
    texts = _alert_texts(build_page(["app.py", "--data", str(tmp_path / "nowhere")]))
    assert texts and "data directory not found" in texts[0], texts


def test_bad_manifest_gives_a_message_in_the_page(tmp_path):
    (tmp_path / "dataset.toml").write_text("name = [unclosed\n")
    texts = _alert_texts(build_page(["app.py", "--data", str(tmp_path)]))
    assert texts and "invalid TOML" in texts[0], texts


# --- the app on the tiny analytic data set ------------------------------------------------

@pytest.fixture(scope="module")
def dash(tiny_dataset):
    # The tiny data set has no camera distortion; the URL is how a link would say so.
    dash = Dashboard(Pipeline(tiny_dataset), location=Location(search="?distortion=none"))
    doc = Document()
    dash.root = dash.__panel__().get_root(doc)
    return dash


def figure(dash, name):
    found = [m for m in dash.root.references() if isinstance(m, Plot) and m.name == name]
    assert len(found) == 1, f"{len(found)} figures named {name!r}"
    return found[0]


def sources(fig):
    return [r.data_source for r in fig.renderers if isinstance(getattr(r, "data_source", None), ColumnDataSource)]


def whisker_data(fig):
    data = next(s.data for s in sources(fig) if "kind" in s.data)
    whisker = np.asarray(data["kind"]) == "whisker"
    return {k: np.asarray(v)[whisker] for k, v in data.items()}


def test_url_settings_the_pipeline_refuses_together_fall_back_to_the_defaults(dash):
    other = Dashboard(dash.pipeline, location=Location(search="?distortion=none&small_range=%5B1.4%2C+1.4%5D"
                                                                 "&radial_bins=5"))
    assert other.state.small_range == (1.0, 1.5) and other.state.radial_bins == 8
    assert len(other.url_notes) == 1 and "small_range=[1.4, 1.4]" in other.url_notes[0], other.url_notes


def test_heldout_residuals_against_magnitude_are_plotted(dash):
    fit, held = psf_quality.residual_tables(dash.result.fitted_psf)
    for table in (fit, held):  # the PSF fit carries the catalogue magnitude through to its residuals
        assert len(table) > 10 and np.all(np.isfinite(np.asarray(table["mag"], float))), table.colnames
    dash.state.view = "psf_qa"
    plotted = [s.data for s in sources(figure(dash, "residual_mag")) if "de" in s.data]
    assert len(plotted) == 2, "de1 and de2"
    for data in plotted:  # a plot of NaN magnitudes is empty axes: fail on it
        x, y = np.asarray(data["x"], float), np.asarray(data["de"], float)
        assert len(x) == len(held) and np.isfinite(x).all() and np.isfinite(y).sum() == len(held), data
    assert_allclose(sorted(plotted[0]["x"]), sorted(np.asarray(held["mag"], float)))


def test_validity_plots_follow_omega_min(dash):
    dash.state.param.update(view="validity", validity_psf="gaussian")

    def curves():
        return [np.asarray(s.data["f"], float) for s in sources(figure(dash, "errors_b")) if "f" in s.data]
    before = curves()
    dash.state.omega_min = 3.0  # the simulation's weight is max(omega_min, d): the small galaxies change
    after = curves()
    dash.state.omega_min = 2.0
    assert len(before) == len(after) > 1
    expected = simulation.validity_table("gaussian", omega_star=dash.state.omega_star, omega_min=3.0,
                                         method=dash.state.method, fitted_psf=dash.result.fitted_psf,
                                         instrument=dash.pipeline.instrument)
    small = np.asarray(expected["d"]) == np.min(expected["d"])
    assert_allclose(after[0], np.asarray(expected["f"], float)[small], rtol=1e-12)
    assert not np.allclose(before[0], after[0], rtol=0, atol=0), "the plot did not follow omega_min"


def test_whisker_hover_shows_physical_names_only(dash):
    from bokeh.models import HoverTool

    dash.state.view = "distortion"
    tools = [t for t in figure(dash, "wf_shear").tools if isinstance(t, HoverTool)]
    labels = [label for t in tools for label, _ in t.tooltips]
    assert labels == ["chip", "x", "y", "e1", "e2", "|e|"], labels


def test_whiskers_update_in_place(dash):
    dash.state.view = "psf"
    fig = figure(dash, "stars_0")
    before = whisker_data(fig)
    length = np.hypot(before["X1"] - before["X"], before["Y1"] - before["Y"])
    # whisker length = whisker_scale / 0.1 * |e| (the key whisker is |e| = 0.1)
    assert_allclose(length, dash.state.whisker_scale / 0.1 * before["e"], rtol=1e-9)
    dash.state.whisker_scale = 2 * dash.state.whisker_scale
    assert figure(dash, "stars_0") is fig, "the same Bokeh figure (zoom survives)"
    after = whisker_data(fig)
    assert_allclose(np.hypot(after["X1"] - after["X"], after["Y1"] - after["Y"]), 2 * length, rtol=1e-9)


def test_cheap_change_updates_profiles_without_remeasuring(dash):
    dash.state.view = "profiles"
    fig = figure(dash, "inst_e1r")
    calls = dict(dash.pipeline.calls)

    def radii():
        data = next(s.data for s in sources(fig) if "v" in s.data and "err" in s.data)
        return np.unique(np.asarray(data["r"]))

    def centres(bins):  # equal bins out to the chip corner (565.7 px); empty outer bins are not drawn
        return (np.arange(bins) + 0.5) * np.hypot(400, 400) / bins
    assert dash.state.radial_bins == 8
    assert_allclose(radii(), centres(8)[:len(radii())], rtol=1e-6)
    dash.state.radial_bins = 5
    assert len(radii()) >= 3
    assert_allclose(radii(), centres(5)[:len(radii())], rtol=1e-6)
    assert figure(dash, "inst_e1r") is fig
    measured = {k: v for k, v in dash.pipeline.calls.items() if k.startswith("measure")}
    assert measured == {k: v for k, v in calls.items() if k.startswith("measure")}, "a bin change re-measures nothing"
    dash.state.radial_bins = 8


def test_hidden_tabs_do_not_follow(dash):
    dash.state.view = "distortion"
    dash.state.radial_bins = 6
    assert dash.feeds["distortion"].radial_bins == 6
    assert dash.feeds["profiles"].radial_bins == 8, "a hidden tab is not updated"
    dash.state.view = "profiles"
    assert dash.feeds["profiles"].radial_bins == 6, "it catches up when shown"
    dash.state.radial_bins = 8


def test_a_control_change_reaches_the_tabs_unfrozen(dash):
    """Inside ``doc.models.freeze()`` a model taken out of the page is still the document's, so a
    later change to it is sent, by reference, to a browser that has dropped it: "reference ...
    isn't known" in the console (1 in 2 runs of the browser suite under load).  Unfrozen,
    Bokeh sends nothing for it.  So a control change reaches the tabs unfrozen."""
    doc, plot = Document(), bokeh_figure()
    column = BokehColumn(children=[plot])
    doc.add_root(column)
    sent = []
    doc.on_change(lambda event: sent.append(event.attr))
    with doc.models.freeze():
        column.children = [Div()]
        plot.title.text = "changed after it left the page"
    assert sent == ["children", "text"]  # Bokeh's hazard: the dropped title's change goes out
    sent.clear()
    column.children = [plot]
    column.children = [Div()]
    plot.title.text = "changed again"
    assert sent == ["children", "children"]

    page, doc = Dashboard(dash.pipeline, location=Location(search="?distortion=none&view=profiles")), Document()
    with set_curdoc(doc):
        doc.add_root(page.__panel__().get_root(doc))
        frozen = []
        page.feeds["profiles"].param.watch(lambda event: frozen.append(doc.models._freeze_count), "radial_bins")
        page.state.radial_bins = 6
    assert frozen == [0]


def test_stages_and_e_cut(dash):
    dash.state.param.update(view="corrections", subsample="large")
    fig = figure(dash, "corr_e1r")

    def samples():
        data = next(s.data for s in sources(fig) if "v" in s.data and "err" in s.data)
        return set(np.asarray(data.get("sample", [])))
    assert len(samples()) == 4, samples()
    dash.state.stages = ["d,a", "d,a,i"]
    assert samples() == {views.STAGE_LABELS["d,a"], views.STAGE_LABELS["d,a,i"]}
    dash.state.stages = list(views.STAGE_SUFFIX)
    n_before = int(dash.result.stats["n"][list(dash.result.stats["sample"]).index("large galaxies")])
    dash.state.e_max = 0.3
    n_after = int(dash.result.stats["n"][list(dash.result.stats["sample"]).index("large galaxies")])
    assert n_after < n_before, (n_before, n_after)
    dash.state.e_max = 1.0


def test_expensive_change_recomputes(dash):
    dash.state.view = "psf"  # a tab that shows the stars (hidden tabs compute nothing)
    before = dash.pipeline.calls["measure_stars"]
    dash.state.omega_star = 2.5
    assert dash.result.params.omega_star == 2.5 and not dash.busy and dash.message == ""
    assert dash.pipeline.calls["measure_stars"] > before, "a new omega* re-measures the stars"
    dash.state.omega_star = 2.0


def test_a_bad_setting_is_a_message_and_the_result_stays(dash):
    result = dash.result
    dash.state.small_range = (1.4, 1.4)
    assert "small_range" in dash.message and dash.result is result
    dash.state.small_range = (1.0, 1.5)
    assert dash.message == ""


def test_table_downloads(dash):
    stats = dash.result.stats
    back = Table.read(views.stats_ecsv(stats), format="ascii.ecsv")
    assert list(back["sample"]) == list(stats["sample"]) and list(back["n"]) == list(stats["n"])
    latex = views.stats_latex(stats)
    assert latex.startswith(r"\begin{deluxetable}") and latex.count(r"\\") == len(stats)
    frame = views.stats_frame(stats)
    assert list(frame["sample"]) == list(stats["sample"])


def test_table_shows_the_papers_values_beside_ours():
    from ksbcore.reference import paper_stats

    stats = paper_stats()
    stats["n"] = 1
    stats.add_row({"sample": "stars only-here", "corrections": "", "n": 3, "e1r": 0.1, "e1r_err": 0.01,
                   "e2r": 0.0, "e2r_err": 0.01, "e1": 0.0, "e1_err": 0.01, "e2": 0.0, "e2_err": 0.01,
                   "sigma_e": float("nan")})
    frame = views.stats_frame(stats)
    camera = frame.iloc[0]
    assert camera["sample"] == "camera distortion" and camera["paper ⟨e1r⟩"] == "+0.007 ± 0.001"
    assert camera["⟨e1r⟩"] == camera["paper ⟨e1r⟩"]
    large = frame[(frame["sample"] == "large galaxies") & (frame["corrections"] == "d,a,i")].iloc[0]
    assert large["paper ⟨e2⟩"] == "-0.001 ± 0.004" and large["paper σ_e"] == "0.31"
    assert frame.iloc[-1]["paper ⟨e1r⟩"] == "" and frame.iloc[-1]["⟨e1r⟩"] == "+0.100 ± 0.010"
    # the table renders column names as HTML: none may look like a tag
    assert not any("<" in c or ">" in c for c in frame.columns)


def test_selecting_stars_shows_stamps_and_the_model(dash):
    dash.state.view = "psf"
    # a tap on the first two markers of the M4 star plot, as the browser sends it
    markers = next(s for s in sources(figure(dash, "stars_0")) if "row" in s.data)
    markers.selected.indices = [0, 1]
    field, rows = dash.inspect
    assert field == "M4" and rows == [0, 1]
    image = next(s.data for s in sources(figure(dash, "stamps")) if "image" in s.data)["image"][0]
    image = np.asarray(image)
    # stamps are 21 px wide, normalised to their peak: the first two are stars, the rest blank (0)
    assert np.nanmax(image[:, :21]) == pytest.approx(1.0) and np.nanmax(image[:, 21:42]) == pytest.approx(1.0)
    assert np.all(image[:, 42:] == 0)
    frame = helpers.selection_frame(dash.inspect, dash.result.stars, dash.result.fitted_psf)
    assert len(frame) == 2 and np.all(np.isfinite(frame["model g"])), frame


def test_what_if_matches_the_exact_gaussian(dash):
    dash.state.view = "teaching"
    dash.state.param.update(wi_d=2.0, wi_gamma1=0.04, wi_camera=False)
    out = teaching.what_if(dash.context("teaching"), 2.0, 0.0, 0.0, dash.state.wi_g, dash.state.wi_pe1, dash.state.wi_pe2, 0.04, 0.0, False,
                       dash.state.omega_star, dash.state.method)
    t = out["stages"]
    assert_allclose(t["e1"], t["e1_ideal"], rtol=0, atol=3e-4, err_msg=str(t))
    plotted = [s.data for s in sources(figure(dash, "whatif_stages"))]
    measured = plotted[0]
    assert_allclose(measured["value"], t["e1"], rtol=1e-12)


def test_shear_view_against_the_truth(dash):
    dash.state.view = "shear"
    fig = figure(dash, "shear")
    points = [s.data for s in sources(fig) if "pointing" in s.data]
    assert len(points) == 2 and all(len(p["true"]) == 3 for p in points)
    from conftest import SHEAR
    assert sorted(points[0]["true"]) == sorted(g[0] for g in SHEAR.values())
    from ksbcore.shear import compare_to_truth
    fit = compare_to_truth(dash.result.shear)
    texts = [m.text for m in dash.root.references() if "χ²" in str(getattr(m, "text", ""))]
    assert len(texts) == 1 and f"m = {fit['m']:+.3f} ± {fit['m_err']:.3f}" in texts[0], texts


def test_validity_is_exact_for_a_gaussian_psf(dash):
    # The method corrects a Gaussian PSF exactly: Delta e(0) and f(e) vanish but for numerics.
    table = simulation.validity_table("gaussian", omega_star=2.0, omega_min=2.0, method="improved",
                                      fitted_psf=dash.result.fitted_psf, instrument=dash.pipeline.instrument)
    assert np.nanmax(np.abs(table["de0_1"])) < 2e-3 and np.nanmax(np.abs(table["f"])) < 5e-3, table



def test_the_teaching_and_validity_views_take_the_exact_method(dash):
    """Both are moment-chain views: with the exact method selected they show the
    improved chain (as their captions say), not an error."""
    args = (2.0, 0.2, 0.0, dash.state.wi_g, dash.state.wi_pe1, dash.state.wi_pe2, 0.04, 0.0, False, 2.0)
    context = dash.context("teaching")
    exact, improved = (teaching.what_if(context, *args, "exact")["stages"],
                       teaching.what_if(context, *args, "improved")["stages"])
    assert exact.colnames == improved.colnames
    for name in exact.colnames:
        assert list(exact[name]) == list(improved[name]), name
    table = validity.validity(dash.result.fitted_psf, "gaussian", 2.0, "exact", 2.0, dash.pipeline.instrument)
    assert np.nanmax(np.abs(table["de0_1"])) < 2e-3, table

# --- empty states: a message in the plot's place ---------------------------------------------

def empty_messages(root):
    """Text of every empty-state message shown (visible) in the document (Panel's
    Markdown model holds escaped HTML)."""
    from html import unescape

    return [unescape(unescape(m.text)) for m in root.references() if "empty-state" in (getattr(m, "css_classes", None) or [])
            and m.visible]


def hidden(root, fig):
    """Is ``fig`` hidden (it, or a layout that holds it)?"""
    from bokeh.models import LayoutDOM

    return any(isinstance(m, LayoutDOM) and not m.visible and (m is fig or fig in m.references())
               for m in root.references())


def test_no_camera_distortion_is_a_message_not_zero_whiskers(dash):
    dash.state.view = "distortion"  # the fixture's URL says distortion=none
    assert [t for t in empty_messages(dash.root) if 'Camera distortion is "none"' in t], empty_messages(dash.root)
    assert hidden(dash.root, figure(dash, "wf_shear"))


@pytest.mark.parametrize("view, names", [("psf", ["stars_0", "stars_1", "psf_fit", "model_psf"]),
                                         ("psf_qa", ["residual_fit", "residual_heldout"]),
                                         ("profiles", ["inst_e1r", "inst_e2r"]),
                                         ("galaxies", ["er_e1r", "er_e2r"]),
                                         ("corrections", ["corr_e1r", "corr_e2r"])])
def test_no_chip_ticked_is_a_message_and_the_plots_come_back(dash, view, names):
    dash.state.view = view
    figures = [figure(dash, n) for n in names]
    assert not any(hidden(dash.root, f) for f in figures) and empty_messages(dash.root) == []
    dash.state.chips = []
    try:
        shown = empty_messages(dash.root)
        assert shown and all("No chip is ticked" in t for t in shown), shown
        assert all(hidden(dash.root, f) for f in figures)
    finally:
        dash.state.chips = [2, 3, 4]
    assert empty_messages(dash.root) == []
    assert [figure(dash, n) for n in names] == figures and not any(hidden(dash.root, f) for f in figures), \
        "the same figures come back (zoom survives)"


def test_no_stage_ticked_is_a_message(dash):
    dash.state.view = "corrections"
    dash.state.stages = []
    try:
        assert [t for t in empty_messages(dash.root) if "No correction stage is ticked" in t]
        assert hidden(dash.root, figure(dash, "corr_e1r"))
    finally:
        dash.state.stages = list(views.STAGE_SUFFIX)
    assert not hidden(dash.root, figure(dash, "corr_e1r"))


@pytest.fixture(scope="module")
def bare_dataset(tiny_dataset, tmp_path_factory):
    """The tiny data set without model-PSF fields and without a truth table."""
    import shutil
    import tomllib

    from ksbcore.io import write_manifest

    root = tmp_path_factory.mktemp("bare") / "data"
    shutil.copytree(tiny_dataset, root)
    manifest = tomllib.loads((root / "dataset.toml").read_text())
    manifest["fields"] = [f for f in manifest["fields"] if f["kind"] != "model_psf"]
    del manifest["truth"]
    (root / "dataset.toml").unlink()
    write_manifest(root, manifest)
    return root


def test_no_model_psf_and_no_truth_are_messages_not_misleading_axes(bare_dataset):
    bare = Dashboard(Pipeline(bare_dataset), location=Location(search="?distortion=none&view=psf"))
    root = bare.__panel__().get_root(Document())
    shown = empty_messages(root)
    assert len(shown) == 1 and "no model-PSF fields" in shown[0], shown  # not "model PSF at focus None"
    model = [m for m in root.references() if isinstance(m, Plot) and m.name == "model_psf"]
    assert len(model) == 1 and hidden(root, model[0])
    bare.state.view = "shear"
    shown = empty_messages(root)
    # the plot's message and the m, c table's: both say why (not every point at x = 0 under "truth")
    assert len(shown) == 2 and sum("no truth table (" in t for t in shown) == 1 \
        and sum("No m and c per method" in t for t in shown) == 1, shown
    shear = [m for m in root.references() if isinstance(m, Plot) and m.name == "shear"]
    assert len(shear) == 1 and hidden(root, shear[0])


def test_profile_legends_show_each_curve_in_the_line_style_it_is_drawn_in(dash):
    from bokeh.models import Segment

    dash.state.view = "profiles"
    fig = figure(dash, "inst_e1r")
    (item,) = fig.legend[0].items
    keys = item.renderers[0].data_source.data
    key_lines = [r for r in item.renderers if isinstance(r.glyph, Segment)]
    assert len(key_lines) == 1, "the legend draws a line, not only a marker"
    assert key_lines[0].glyph.line_dash == {"field": "dash"} or key_lines[0].glyph.line_dash.field == "dash"
    legend_dash = dict(zip(keys["sample"], keys["dash"]))
    curves = views.inst_curves(dash.result, bins=dash.state.radial_bins, chips=dash.state.chips)
    assert legend_dash == {c["label"]: c.get("dash", "solid") for c in curves}, legend_dash
    assert legend_dash["camera distortion e^phi"] == "dotdash", "the text says dot-dash"
    # ... and the plot draws it so: the camera distortion's segments (black) are dot-dash
    drawn = next(r.data_source.data for r in fig.renderers if r not in item.renderers
                 and isinstance(r.glyph, Segment) and "dash" in r.data_source.data)
    black = np.asarray(drawn["color"]) == "#000000"
    assert black.any() and set(np.asarray(drawn["dash"])[black]) == {"dotdash"}
    assert set(np.asarray(drawn["dash"])[~black]) == {"dashed"}, "the model PSFs are dashed"


#: Names a hover tooltip may show: physical quantities a user knows (units in the values).
HOVER_NAMES = {"chip", "x", "y", "e1", "e2", "|e|", "Δe1 (star - model)", "Δe2 (star - model)", "|Δe|",
               "magnitude", "sample", "r", "e1r", "e2r", "pointing", "gamma1 input", "gamma1 recovered",
               "gamma2 input", "gamma2 recovered", "stage", "flux / peak", "x in the strip",
               "PSF model", "separation (px)", "star pairs", *RHO_NAMES.values(),
               *(f"{c} {what}" for c in ("e1", "e2")
                 for what in ("measured", "exact (weighted Gaussian)", "eq:comb (unweighted, first order)"))}
#: Fields of the drawing, never shown.
INTERNAL_FIELDS = ("X", "Y", "X0", "Y0", "X1", "Y1", "kind", "color", "width", "tcolor", "row")


def test_every_hover_shows_physical_names_with_formats(dash):
    import re

    from bokeh.models import HoverTool

    from dashboard.state import VIEWS

    seen = {}
    for view in VIEWS:
        dash.state.view = view
        for fig in (m for m in dash.root.references() if isinstance(m, Plot)):
            for tool in (t for t in fig.tools if isinstance(t, HoverTool)):
                assert isinstance(tool.tooltips, list), f"{view}/{fig.name}: default tooltips {tool.tooltips!r}"
                for label, value in tool.tooltips:
                    seen[(view, fig.name, label)] = value
                    assert label in HOVER_NAMES, f"{view}/{fig.name}: hover name {label!r}"
                    for field, fmt in re.findall(r"@\{?(\w+)\}?(\{[^}]*\})?", value):
                        assert field not in INTERNAL_FIELDS, f"{view}/{fig.name}: {label} shows {field}"
                        assert fmt or field in ("sample", "pointing", "stage"), \
                            f"{view}/{fig.name}: {label} = {value} has no number format"
    covered = {label for _, _, label in seen}
    for needed in ("chip", "x", "y", "e1", "e2", "|e|", "magnitude", "gamma1 input", "gamma2 recovered"):
        assert needed in covered, f"no hover shows {needed}: {sorted(covered)}"
    residual = [label for (view, name, label) in seen if name == "residual_fit"]
    assert "Δe1 (star - model)" in residual and "e1" not in residual, "a residual says it is one"


# --- a clean server log ----------------------------------------------------------------------

def test_every_tab_passes_bokehs_validation(dash):
    """No W-1005 FIXED_SIZING_MODE (or any other warning) in the server log: a frame-sized
    figure under Panel's default "fixed" sizing mode had no width and height."""
    from bokeh.core.validation import check_integrity

    from dashboard.state import VIEWS

    for view in VIEWS:
        dash.state.view = view
        issues = check_integrity(list(dash.root.references()))
        assert not issues.error and not issues.warning, (view, issues.error + issues.warning)


def test_a_shear_table_of_nan_estimates_draws_without_warnings_and_says_so():
    import warnings

    shear = Table({"pointing": ["01", "01"], "chip": [2, 3], "n": [0, 0], "G": [np.nan, np.nan],
                   "gamma1": [np.nan, np.nan], "gamma2": [np.nan, np.nan], "gamma1_err": [np.nan, np.nan],
                   "gamma2_err": [np.nan, np.nan], "gamma1_true": [0.01, 0.02], "gamma2_true": [0.0, 0.0]})
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # HoloViews' range of all-NaN error bars warned
        hv.render(plots.shear_comparison(shear, title="t", name="shear"))
        hv.render(plots.order_curve(Table({"order": [1, 2], "rms_fit": [np.nan] * 2, "rms_heldout": [np.nan] * 2,
                                           "rms_heldout_err": [np.nan] * 2}), title="t", name="o"))
    from dashboard import empty

    assert "No chip has a shear estimate" in empty.no_shear(shear)
    shear["gamma1"][0] = 0.01
    assert empty.no_shear(shear) == ""


def test_a_failed_write_to_a_closed_page_is_not_logged_and_other_errors_are():
    import asyncio

    from tornado.websocket import WebSocketClosedError

    from dashboard import serverlog

    loop = asyncio.new_event_loop()
    try:
        seen = []
        loop.set_exception_handler(lambda loop, context: seen.append(context["message"]))
        serverlog.install(loop)
        serverlog.install(loop)  # once: not wrapped twice
        loop.call_exception_handler({"message": "Task exception was never retrieved",
                                     "exception": WebSocketClosedError()})
        assert seen == [], "a write to a closed page is not an error"
        loop.call_exception_handler({"message": "a real problem", "exception": ValueError("x")})
        assert seen == ["a real problem"]
    finally:
        loop.close()


# --- the tab registry ----------------------------------------------------------------------------

def test_the_tabs_are_declared_once_in_the_registry():
    from dashboard import feed, state, tabs

    assert state.VIEWS == tuple(t.name for t in tabs.TABS) == tabs.names()
    assert list(state.DashboardState.param.view.objects) == list(tabs.names())
    for tab in tabs.TABS:
        assert tabs.get(tab.name) is tab and tab.title and callable(tab.build)
        assert set(tab.pieces) <= set(tabs.PIECES), tab.name
        unknown = [c for c in tab.controls if c not in state.DashboardState.param]
        assert not unknown, f"{tab.name}: controls {unknown} are not DashboardState parameters"
        for piece in tab.pieces:
            assert piece in feed.Feed.param, piece
    titles = [t.title for t in tabs.TABS]
    assert len(set(titles)) == len(titles), titles
    with pytest.raises(ValueError, match="unknown pieces"):
        tabs.Tab(name="bad", title="Bad", build=lambda context: None, pieces=("nonsense",))
    with pytest.raises(ValueError, match="lower-case identifier"):
        tabs.Tab(name="Bad tab", title="Bad", build=lambda context: None)


def test_every_registered_tab_is_built_with_its_title_and_only_its_pieces(dash):
    from dashboard import tabs

    assert [dash.tabs._names[i] for i in range(len(tabs.TABS))] == [t.title for t in tabs.TABS]
    for tab in tabs.TABS:
        dash.state.view = tab.name
        holder = dash._holders[tab.name]
        assert holder.objects, f"{tab.name} was not built when shown"
        feed = dash.feeds[tab.name]
        for piece, attribute in tabs.pieces_of(tab.name).items():
            assert getattr(feed, piece) is getattr(dash.result, attribute), (tab.name, piece)
    dash.state.view = "distortion"


def test_psf_qa_shows_both_models_and_the_selected_stars(dash):
    """The PSF QA tab's pixel-level views hold ksbcore.psfqa's values (no server: computed at once)."""
    from dashboard import qa_plots
    from dashboard.tabs import psf_qa
    from ksbcore import psfqa

    dash.state.view = "psf_qa"
    params = dash.result.params
    # the tab's second view (the models' mean residuals and rho) is built when first shown
    views = [t for t in dash._holders["psf_qa"].select(pn.Tabs) if t.name == "psf_qa_views"]
    assert len(views) == 1 and not [m for m in dash.root.references() if getattr(m, "name", None) == "rho1"]
    views[0].active = 1
    # the moment model's QA at once; the pixel model's (tens of seconds on real data) on request
    moment_only = [s.data for s in sources(figure(dash, "rho1")) if "npairs" in s.data]
    assert [len(d["xip"]) > 0 for d in moment_only] == [True, False]
    buttons = [w for w in dash._holders["psf_qa"].select(pn.widgets.Button)
               if "pixel-qa-button" in w.css_classes]
    assert len(buttons) == 1 and buttons[0].visible
    buttons[0].clicks += 1  # no server: computed at once
    assert not buttons[0].visible
    rho = psfqa.model_rho(dash.pipeline, params)
    for n in (1, 3):
        points = [s.data for s in sources(figure(dash, f"rho{n}")) if "npairs" in s.data]
        assert len(points) == 2
        for which, data in zip(psfqa.MODELS, points):
            rows = rho[(rho["model"] == which) & (rho["rho"] == n)]
            finite = np.isfinite(np.asarray(rows["xip"], float))
            assert_allclose(data["xip"], np.asarray(rows["xip"])[finite])
    views[0].active = 0  # the stamps sit under the whiskers the stars are selected on
    context = dash.context("psf_qa")
    stars = psf_qa.fit_stars(context, dash.result.fitted_psf)
    psf_qa._selected(context, stars, [3, 4])
    field, rows = dash.inspect
    assert field == str(stars["field"][3]) and rows == [int(stars["row"][3]), int(stars["row"][4])]
    for which in psfqa.MODELS:
        want = psfqa.star_stamps(dash.pipeline, params, field, rows, which)
        got = next(s.data for s in sources(figure(dash, f"qa_stamps_{which}_residual")) if "image" in s.data)
        assert_allclose(got["image"][0], qa_plots.stamp_strip(np.asarray(want["residual"]),
                                                              np.asarray(want["flux"], float)), atol=1e-12)
        assert np.abs(got["image"][0]).max() > 0
    psf_qa._selected(context, stars, [])
    assert dash.inspect == (None, [])


def test_views_made_after_the_build_get_export_buttons_named_like_the_others(tiny_dataset):
    """The PSF QA tab's second view (made when first shown) and the stamps (made at the first
    selection) get their PNG / SVG / ECSV buttons, and their save tools the file name."""
    from dashboard.tabs import psf_qa

    dash = Dashboard(Pipeline(tiny_dataset), location=Location(search="?distortion=none"))  # its own: a fresh tab
    dash.root = dash.__panel__().get_root(Document())
    dash.state.view = "psf_qa"
    labels = lambda: [bar.figure_label() for bar in dash.export_bars["psf_qa"]]  # noqa: E731
    views = next(t for t in dash._holders["psf_qa"].select(pn.Tabs) if t.name == "psf_qa_views")
    # not drawn yet: the rho figures (plain Bokeh, named from the start) are not in the page
    assert not [m for m in dash.root.references() if getattr(m, "name", None) == "rho1"]
    assert "qa_stamps_moment" not in " ".join(labels())
    n_bars = len(labels())
    views.active = 1
    assert len(labels()) == n_bars  # the second view's buttons were made with the tab: now they have names
    assert {"rho1", "rho5", "qa_chip_moment"} <= set(labels())
    bar = next(b for b in dash.export_bars["psf_qa"] if b.figure_label() == "rho1")
    tools = [t for t in figure(dash, "rho1").toolbar.tools if isinstance(t, SaveTool)]
    assert len(tools) == 1 and tools[0].filename == bar.download.filename[:-len(".ecsv")]
    assert tools[0].filename.startswith("psf_qa_rho1_tiny-analytic-test-set")
    views.active = 0
    before = len(labels())
    context = dash.context("psf_qa")
    psf_qa._selected(context, psf_qa.fit_stars(context, dash.result.fitted_psf), [1, 2])
    assert len(labels()) == before + 1  # the moment model's stamps; the pixel model's wait for its button
    psf_qa._selected(context, psf_qa.fit_stars(context, dash.result.fitted_psf), [3])
    assert len(labels()) == before + 1  # made once


def test_the_sidebar_greys_out_the_controls_that_do_not_change_the_tab(dash):
    from dashboard import controls, tabs

    sidebar = dash.controls()
    notes = [m for m in sidebar.select(pn.pane.Markdown) if controls.NOTE_CLASS in m.css_classes]
    assert len(notes) == 1
    for view in ("profiles", "table", "teaching"):
        dash.state.view = view
        tab = tabs.get(view)
        for name in controls.WIDGETS:
            widget = [w for w in sidebar.select(pn.widgets.Widget) if f"ctl-{name}" in w.css_classes]
            assert len(widget) == 1, name
            greyed = any((o.styles or {}).get("opacity") == "0.4" for o in sidebar.select(pn.viewable.Viewable)
                         if widget[0] is o or (isinstance(o, pn.layout.ListLike) and widget[0] in o.objects))
            assert greyed == (name not in tab.controls), (view, name)
        assert tab.title in notes[0].object
    dash.state.view = "distortion"
    # every sidebar control has its one-line help, from the declared doc of its parameter
    for name in controls.WIDGETS:
        doc = dash.state.param[name].doc
        helps = [w.value for w in sidebar.select(pn.widgets.TooltipIcon)] + \
                [w.description for w in sidebar.select(pn.widgets.Widget) if getattr(w, "description", None)]
        assert doc and doc in helps, name


def test_a_control_that_does_not_apply_is_disabled_with_a_note():
    """The rule of each pipeline control's declared active_if (ksbcore.params.Spec), as the pipeline
    applies it (Params.is_active): the noise-bias correction with method exact only, each galaxy
    weight width with its weight rule only."""
    state = DashboardState()
    sidebar = controls.sidebar(state, pn.pane.HTML(""))

    def widget(name):
        return next(w for w in sidebar.select(pn.widgets.Widget) if f"ctl-{name}" in w.css_classes)

    def note(name):
        return next(m for m in sidebar.select(pn.pane.Markdown) if f"{controls.INACTIVE_CLASS}-{name}" in m.css_classes)

    conditional = [n for n in controls.WIDGETS if n in kp.specs() and kp.spec(n).active_if]
    assert {"noise_bias", "omega_min", "omega_fixed"} <= set(conditional)
    for method, weight_rule in (("improved", "rrg"), ("exact", "fixed"), ("paper", "fixed"), ("exact", "rrg")):
        state.param.update(method=method, weight_rule=weight_rule)
        params = state.to_params()
        for name in conditional:
            active = params.is_active(name)
            assert widget(name).disabled == (not active), (name, method, weight_rule)
            assert note(name).visible == (not active) and bool(note(name).object) == (not active), name
    state.param.update(method="paper")
    assert note("noise_bias").object == ("Noise&#45;bias correction: only with method &#39;exact&#39; "
                                         "(now &#39;paper&#39;).")
    assert list(widget("noise_bias").options) == list(kp.spec("noise_bias").allowed())


# --- teaching: the what-if galaxy's shear and breakdown; the story -----------------------------

def page_texts(dash):
    return [str(m.text) for m in dash.root.references() if isinstance(getattr(m, "text", None), str)]


def test_the_teaching_tab_says_where_the_moment_corrections_break_down(dash):
    dash.state.view = "teaching"
    dash.state.param.update(wi_d=0.3, wi_g=3.0, wi_e1=0.4, wi_camera=True)
    broken = [t for t in page_texts(dash) if "MOMENT_BREAKDOWN" in t]
    assert len(broken) == 1 and "The moment corrections break down here" in broken[0], broken
    out = teaching.what_if(dash.context("teaching"), 0.3, 0.4, 0.0, 3.0, dash.state.wi_pe1, dash.state.wi_pe2,
                           dash.state.wi_gamma1, dash.state.wi_gamma2, True, dash.state.omega_star, dash.state.method)
    ring = out["shear"][1]
    summary = [t for t in page_texts(dash) if "Final shear estimate" in t]
    assert len(summary) == 1 and f"γ = ({ring['gamma1']:+.4f}, {ring['gamma2']:+.4f})" in summary[0], summary
    assert f"({ring['gamma1_error']:+.4f}, {ring['gamma2_error']:+.4f})" in summary[0]
    dash.state.param.update(wi_d=2.0, wi_g=0.9)
    texts = page_texts(dash)
    assert not any("MOMENT_BREAKDOWN" in t for t in texts)
    assert sum("Inside the moment chain&#x27;s regime" in t or "Inside the moment chain's regime" in t
               for t in texts) == 1
    dash.state.param.update(wi_d=1.5, wi_e1=0.0, wi_camera=False)


def plotted_values(fig):
    """The values a figure plots: whisker e1 (not the chip outlines), profile points, shear points."""
    for data in (s.data for s in sources(fig)):
        if "kind" in data:
            return whisker_data(fig)["e1"]
        if "err" in data and "v" in data:
            return np.asarray(data["v"], float)
        if "pointing" in data and "recovered" in data:
            return np.asarray(data["recovered"], float)
    return np.zeros(0)


def test_the_story_shows_one_step_a_screen_with_its_figure_and_text(dash):
    from dashboard.tabs import story

    # the fixture is shared: an earlier test may have left the large subsample in view
    dash.state.param.update(view="story", subsample="small")
    for number, step in enumerate(story.STEPS, start=1):
        dash.state.story_step = number
        texts = page_texts(dash)
        assert sum(f"Step {number} of {len(story.STEPS)}: {step.title}" in t for t in texts) == 1
        assert sum(step.text[:40] in t for t in texts) == 1, step.title
        if step.figure == "story_wf_shear" and dash.state.distortion == "none":  # the fixture's link: a message
            assert any("no distortion field to draw" in t for t in texts)
            continue
        if step.figure == "story_corr_e1r":  # the tiny data set has no small galaxies: a message, then large
            assert any("No small galaxies pass the cuts" in t for t in texts) and dash.state.subsample == "small"
            dash.state.subsample = "large"
            assert not any("No large galaxies" in t for t in page_texts(dash))
        values = plotted_values(figure(dash, step.figure))
        assert np.isfinite(values).any() and np.nanmax(np.abs(values)) > 0, (step.figure, values)
    dash.state.param.update(story_step=1, subsample="small")
