"""The PSF QA and recovered-shear views of ksbcore.psfqa / ksbcore.method_bias in a real
headless Chromium (as tests/test_dashboard_browser.py): the page's plotted values are those
ksbcore computes for the same settings.  Every wait is on a condition in the page (a figure
with data, a value), never a sleep.

The expected values are computed in this process while the server computes the page's
(both fit the pixel PSF model of the tiny data set: that is most of the time)."""

import threading
import types

import numpy as np
import pytest

from dashboard import qa_plots
from dashboard.state import DashboardState
from dashboard.tabs.psf_qa import fit_stars
from dashboard.testing import CHROMIUM, CHROMIUM_ARGS, figure_data, serve, wait_for_data
from ksbcore import psfqa
from ksbcore.method_bias import method_bias
from ksbcore.pipeline import Pipeline

pytestmark = pytest.mark.browser

QUERY = "?distortion=none&view=psf_qa"  # the tiny data set has no camera distortion
RHO_FIGURES = [f"rho{n}" for n in range(1, 6)]
SELECTED = [0, 1, 2]  # points of the fitted-star residual plot


@pytest.fixture(scope="session")
def browser_type_launch_args(browser_type_launch_args):
    return {**browser_type_launch_args, "executable_path": CHROMIUM, "args": CHROMIUM_ARGS}


@pytest.fixture(scope="module")
def app_url(tiny_dataset, tmp_path_factory):
    log = tmp_path_factory.mktemp("serve_psfqa") / "panel.log"
    with serve(tiny_dataset, log=log) as (url, _):
        yield url


@pytest.fixture(scope="module")
def expected(tiny_dataset):
    """What ksbcore gives for the page's settings, computed in a thread (joined by ``get``)."""
    pipe = Pipeline(tiny_dataset)
    params = pipe.resolve(DashboardState(distortion="none").to_params())
    out = {}

    def compute():
        try:
            out["rho"] = psfqa.model_rho(pipe, params)
            out["chips"] = {w: psfqa.chip_residuals(pipe, params, w) for w in psfqa.MODELS}
            context = types.SimpleNamespace(pipeline=pipe, result=types.SimpleNamespace(params=params))
            stars = fit_stars(context, pipe.psf_model(params))
            out["field"] = str(stars["field"][SELECTED[0]])
            out["rows"] = [int(r) for r in stars["row"][SELECTED]]
            out["stamps"] = {w: psfqa.star_stamps(pipe, params, out["field"], out["rows"], w) for w in psfqa.MODELS}
            out["bias"] = method_bias(pipe, params)
        except BaseException as exc:  # re-raised in the test
            out["error"] = exc
    thread = threading.Thread(target=compute, daemon=True)
    thread.start()

    def get():
        thread.join()
        if "error" in out:
            raise out["error"]
        return out
    return get


def console_errors(page):
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    return errors


def open_app(page, url, query):
    errors = console_errors(page)
    page.set_default_timeout(600000)  # the pixel PSF fit takes minutes on a loaded machine
    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(url + query, timeout=300000)
    return errors


#: JavaScript: the rho points (Scatter renderers with an err column) of a figure have values.
RHO_READY_JS = """(names) => !!(window.Bokeh && Bokeh.documents.length) && names.every((n) => {
    const fig = Bokeh.documents[0].get_model_by_name(n);
    if (!fig) return false;
    const col = (r, k) => (r.data_source.data instanceof Map ? r.data_source.data.get(k) : r.data_source.data[k]);
    const pts = fig.renderers.filter((r) => r.data_source && r.glyph && r.glyph.type === 'Scatter'
                                       && col(r, 'err') !== undefined);
    return pts.length === 2 && pts.every((r) => col(r, 'xip').length > 0);
})"""

#: JavaScript: the largest |value| of the first image of a figure exceeds a threshold.
IMAGE_ABOVE_JS = """([name, level]) => {
    if (!window.Bokeh || !Bokeh.documents.length) return false;
    const fig = Bokeh.documents[0].get_model_by_name(name);
    if (!fig) return false;
    const data = fig.renderers[0].data_source.data;
    const image = (data instanceof Map ? data.get('image') : data.image)[0];
    const flat = ArrayBuffer.isView(image) ? image : image.flat();
    return Math.max(...Array.from(flat, Math.abs)) > level;
}"""


def _points(page, name):
    """The rho points of a figure, one dict (r, xip, err) per model in drawing order."""
    return [d for d in figure_data(page, name) if "err" in d and "npairs" in d]


def _image(page, name):
    data = figure_data(page, name)[0]["image"][0]
    return np.asarray(data, float)


def test_psf_qa_shows_rho_stamps_and_chip_residuals_of_both_models(page, app_url, expected):
    errors = open_app(page, app_url, QUERY)
    page.wait_for_function(RHO_READY_JS, arg=RHO_FIGURES)
    want = expected()
    rho = want["rho"]
    for n in range(1, 6):
        points = _points(page, f"rho{n}")
        for which, got in zip(psfqa.MODELS, points):
            rows = rho[(rho["model"] == which) & (rho["rho"] == n)]
            finite = np.isfinite(np.asarray(rows["xip"], float))
            np.testing.assert_allclose(got["xip"], np.asarray(rows["xip"])[finite], rtol=1e-9, atol=1e-18)
            np.testing.assert_allclose(got["r"], np.asarray(rows["r_nom"])[finite], rtol=1e-12)
            np.testing.assert_allclose(got["npairs"], np.asarray(rows["npairs"])[finite])
    # the mean residual per chip, both models
    for which in psfqa.MODELS:
        chips = want["chips"][which]
        # Bokeh's image rows run bottom up, as the stamps' y
        strip = qa_plots.chip_strip(chips, list(chips["chip"]))
        wait_for_data(page, [f"qa_chip_{which}"])
        np.testing.assert_allclose(_image(page, f"qa_chip_{which}"), strip, rtol=1e-9, atol=1e-15)
    # nothing selected yet: the stamps' empty state says how to select
    page.get_by_text("Select stars (tap or box select) on the fitted-star residual whiskers").first.wait_for()
    # what the tap / box-select tools do: select fitted stars on the residual plot
    page.evaluate("""(indices) => {
        const fig = Bokeh.documents[0].get_model_by_name('residual_fit');
        const markers = fig.renderers.find((r) => r.glyph && r.glyph.type === 'Scatter');
        markers.data_source.selected.indices = indices;
    }""", SELECTED)
    for which in psfqa.MODELS:
        page.wait_for_function(IMAGE_ABOVE_JS, arg=[f"qa_stamps_{which}_star", 1e-3])
        stamps = want["stamps"][which]
        assert list(stamps["row"]) == want["rows"]
        for kind in ("star", "model", "residual"):
            strip = qa_plots.stamp_strip(np.asarray(stamps[kind]), np.asarray(stamps["flux"], float))
            np.testing.assert_allclose(_image(page, f"qa_stamps_{which}_{kind}"), strip, rtol=1e-9, atol=1e-12)
    assert errors == [], errors


#: JavaScript: the method-bias table (a Tabulator named method_bias) holds three rows.
BIAS_READY_JS = """() => {
    if (!window.Bokeh || !Bokeh.documents.length) return false;
    for (const m of Bokeh.documents[0]._all_models.values()) {
        if (m.name === 'method_bias' && m.source) {
            const method = m.source.data instanceof Map ? m.source.data.get('method') : m.source.data.method;
            return method !== undefined && method.length === 3;
        }
    }
    return false;
}"""

BIAS_DATA_JS = """() => {
    for (const m of Bokeh.documents[0]._all_models.values()) {
        if (m.name === 'method_bias' && m.source) {
            const out = {};
            const d = m.source.data;
            for (const [k, v] of (d instanceof Map ? d.entries() : Object.entries(d))) out[k] = Array.from(v);
            return out;
        }
    }
    return null;
}"""


def test_recovered_shear_shows_m_and_c_per_method(page, app_url, expected):
    errors = open_app(page, app_url, "?distortion=none&view=shear")
    wait_for_data(page, ["shear"])
    page.wait_for_function(BIAS_READY_JS)
    got = page.evaluate(BIAS_DATA_JS)
    frame = qa_plots.bias_frame(expected()["bias"])
    for column in ("method", "m", "c1", "c2", "chi2 / dof"):
        assert got[column] == list(frame[column]), column
    assert got["galaxies"] == list(frame["galaxies"])
    assert errors == [], errors
