"""The dashboard in a real headless Chromium (Debian's /usr/bin/chromium),
against ``panel serve dashboard/app.py`` on localhost.  Assertions are on the
data in the page's Bokeh document, never on pixels."""

import numpy as np
import pytest

from dashboard.testing import CHROMIUM, CHROMIUM_ARGS, figure_data, serve, wait_for_figures

pytestmark = pytest.mark.browser

#: Figures each tab must render (Bokeh figure names, see dashboard/plots.py).
TAB_FIGURES = {
    "Camera distortion": ["wf_shear"],
    "PSF": ["stars_0", "stars_1", "psf_fit", "model_psf", "stamps"],
    "PSF fit QA": ["residual_fit", "residual_heldout", "residual_mag", "residual_order"],
    "Profiles (fig:inst)": ["inst_e1r", "inst_e2r"],
    "Galaxies vs model": ["er_e1r", "er_e2r"],
    "Corrections": ["corr_e1r", "corr_e2r"],
    "Validity (fig:errors)": ["errors_a", "errors_b", "errors_c"],
    "Recovered shear": ["shear"],
    "Teaching": ["whatif_image", "whatif_stages"],
}


@pytest.fixture(scope="session")
def browser_type_launch_args(browser_type_launch_args):
    return {**browser_type_launch_args, "executable_path": CHROMIUM, "args": CHROMIUM_ARGS}


@pytest.fixture(scope="module")
def app_url(tiny_dataset, tmp_path_factory):
    log = tmp_path_factory.mktemp("serve") / "panel.log"
    with serve(tiny_dataset, log=log) as (url, _):
        yield url


def console_errors(page):
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    return errors


def open_app(page, url):
    errors = console_errors(page)
    page.set_viewport_size({"width": 1600, "height": 1000})
    # the tiny data set has no galaxy with d' < 1.5 px (conftest.py): show the large ones
    page.goto(url + "?subsample=large", timeout=120000)
    wait_for_figures(page, ["wf_shear"], timeout=120000)
    return errors


def centres(bins):
    """Radial bin centres out to the chip corner (565.7 px), as ksbcore.diagnostics.radial_profile."""
    return (np.arange(bins) + 0.5) * np.hypot(400, 400) / bins


def profile_radii(page, name):
    data = figure_data(page, name)
    points = [d for d in data if "v" in d and "err" in d]
    return np.unique(points[0]["r"]) if points and len(points[0]["r"]) else np.zeros(0)


def test_page_loads_without_console_errors_and_says_simulated(page, app_url):
    errors = open_app(page, app_url)
    page.wait_for_timeout(1000)
    assert errors == [], errors
    assert page.get_by_text("Simulated data.").count() >= 1
    whiskers = [d for d in figure_data(page, "wf_shear") if "kind" in d][0]
    assert "whisker" in whiskers["kind"] and "key" in whiskers["kind"]


def test_every_tab_renders_its_plots(page, app_url):
    errors = open_app(page, app_url)
    for tab, names in TAB_FIGURES.items():
        page.locator(".bk-tab", has_text=tab).first.click()
        wait_for_figures(page, names, timeout=120000)
        for name in names:
            data = figure_data(page, name)
            assert data is not None, f"{tab}: no figure {name}"
            assert any(len(next(iter(d.values()), [])) for d in data), f"{tab}: {name} has no data"
    page.locator(".bk-tab", has_text="Table (tab:stats)").first.click()
    page.get_by_text("camera distortion").first.wait_for(timeout=60000)
    assert errors == [], errors


def test_a_control_changes_the_plotted_data(page, app_url):
    errors = open_app(page, app_url)
    page.locator(".bk-tab", has_text="Profiles (fig:inst)").first.click()
    wait_for_figures(page, ["inst_e1r"])
    before = profile_radii(page, "inst_e1r")
    np.testing.assert_allclose(before, centres(8)[:len(before)], rtol=1e-6)
    # the radial-bins slider, as a user moves it with the keyboard: 8 -> 7
    page.locator(".ctl-radial_bins .noUi-handle").first.press("ArrowLeft")
    expected = centres(7)
    page.wait_for_function("""([name, first]) => {
        const fig = Bokeh.documents[0].get_model_by_name(name);
        return fig.renderers.some((r) => r.data_source && r.data_source.data.err !== undefined
                                  && Math.abs(r.data_source.data.r[0] - first) < 1e-6);
    }""", arg=["inst_e1r", float(expected[0])], timeout=30000)
    after = profile_radii(page, "inst_e1r")
    np.testing.assert_allclose(after, expected[:len(after)], rtol=1e-6)
    assert "radial_bins=7" in page.url, page.url
    assert errors == [], errors


SPINNER_STATE_JS = """() => {
    const doc = Bokeh.documents[0];
    for (const m of doc._all_models.values()) {
        if (m.css_classes && m.css_classes.includes('busy-spinner')) return m.css_classes.includes('pn-loading');
    }
    throw new Error('no spinner');
}"""


def test_the_spinner_shows_for_slow_controls_only(page, app_url):
    errors = open_app(page, app_url)
    page.locator(".bk-tab", has_text="Profiles (fig:inst)").first.click()
    wait_for_figures(page, ["inst_e1r"])
    assert page.evaluate(SPINNER_STATE_JS) is False
    # a cheap control: no spinner, the plot just changes
    page.locator(".ctl-radial_bins .noUi-handle").first.press("ArrowLeft")
    page.wait_for_function("() => window.location.search.includes('radial_bins=7')", timeout=30000)
    assert page.evaluate(SPINNER_STATE_JS) is False
    # an expensive one (the PSF fit order re-fits the PSF): the spinner at once, cleared when done
    page.locator(".ctl-fit_order .noUi-handle").first.press("ArrowLeft")
    assert page.evaluate(SPINNER_STATE_JS) is True
    page.wait_for_function(SPINNER_STATE_JS.replace("return m.css_classes.includes('pn-loading')",
                                                    "return !m.css_classes.includes('pn-loading')"), timeout=60000)
    assert "fit_order=" in page.url, page.url
    assert errors == [], errors


def test_selecting_stars_shows_their_stamps(page, app_url):
    errors = open_app(page, app_url)
    page.locator(".bk-tab", has_text="PSF").first.click()
    wait_for_figures(page, ["stars_0", "stamps"])
    # what the tap / box-select tools do: set the selection of the star markers
    page.evaluate("""() => {
        const fig = Bokeh.documents[0].get_model_by_name('stars_0');
        const markers = fig.renderers.find((r) => r.glyph && r.glyph.type === 'Scatter');
        markers.data_source.selected.indices = [0, 1, 2];
    }""")
    # three stamps, each normalised to its peak (1), appear in the strip; the rest stays blank
    page.wait_for_function("""() => {
        const fig = Bokeh.documents[0].get_model_by_name('stamps');
        const image = fig.renderers[0].data_source.data.image[0];
        const flat = ArrayBuffer.isView(image) ? image : image.flat();
        return Math.max(...flat) > 0.99;
    }""", timeout=60000)
    # and the table of their moments with the fitted PSF there
    page.get_by_text("model g").first.wait_for(timeout=30000)
    assert errors == [], errors


def test_the_url_reproduces_the_view(page, app_url):
    errors = console_errors(page)
    page.goto(app_url + "?view=profiles&radial_bins=5", timeout=120000)
    wait_for_figures(page, ["inst_e1r"], timeout=120000)
    radii = profile_radii(page, "inst_e1r")
    np.testing.assert_allclose(radii, centres(5)[:len(radii)], rtol=1e-6)
    assert errors == [], errors


def test_a_bad_data_path_shows_the_message(page, tmp_path):
    with serve(tmp_path / "no_such_data") as (url, _):
        page.goto(url, timeout=120000)
        page.get_by_text("data directory not found").first.wait_for(timeout=60000)
        assert page.get_by_text("The dashboard cannot start").count() >= 1
