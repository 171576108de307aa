"""The dashboard in a real headless Chromium (Debian's /usr/bin/chromium),
against ``panel serve dashboard/app.py`` on localhost.  Assertions are on the
data in the page's Bokeh document, never on pixels.

No test sleeps or races the server: each waits on a condition in the page (a
figure with data, a data value, BokehJS's idle state, the query string, a
recorded history of the spinner's state) before it asserts."""

import shutil
import tomllib

import numpy as np
import pytest

from dashboard.testing import console_errors, figure_data, open_page, serve, wait_for_data, wait_for_idle, wait_for_url

pytestmark = pytest.mark.browser

#: Figures each tab must render (Bokeh figure names, see dashboard/plots.py).
TAB_FIGURES = {
    "Camera distortion": ["wf_shear"],
    "PSF": ["stars_0", "stars_1", "psf_fit", "model_psf", "stamps"],
    "PSF fit QA": ["residual_fit", "residual_heldout", "residual_mag", "residual_order"],
    "Profiles (fig:inst)": ["inst_e1r", "inst_e2r"],
    "Galaxies vs model": ["er_e1r", "er_e2r"],
    "Corrections": ["corr_e1r", "corr_e2r"],
    "Survey map": ["survey_cells", "survey_every"],
    "Validity (fig:errors)": ["errors_a", "errors_b", "errors_c"],
    "Recovered shear": ["shear"],
    "Teaching": ["whatif_image", "whatif_stages"],
    "Story": ["story_wf_shear"],
}


def open_app(page, url, query="?subsample=large"):
    """Open the page (by default on the large galaxies: the tiny data set has
    none with d' < 1.5 px, see conftest.py) and wait until it has rendered."""
    return open_page(page, url, query)


def centres(bins):
    """Radial bin centres out to the chip corner (565.7 px), as ksbcore.diagnostics.radial_profile."""
    return (np.arange(bins) + 0.5) * np.hypot(400, 400) / bins


def profile_radii(page, name):
    data = figure_data(page, name)
    points = [d for d in data if "v" in d and "err" in d]
    return np.unique(points[0]["r"]) if points and len(points[0]["r"]) else np.zeros(0)


def test_page_loads_without_console_errors_and_says_simulated(page, app_url):
    errors = open_app(page, app_url)
    page.get_by_text("Simulated data.").first.wait_for()
    assert errors == [], errors
    whiskers = [d for d in figure_data(page, "wf_shear") if "kind" in d][0]
    assert "whisker" in whiskers["kind"] and "key" in whiskers["kind"]


def wait_for_stats_table(page):
    """Wait until the tab:stats table shows its first row (a table cell: the words "camera
    distortion" are also in the title of the first tab, which a text search finds at once)."""
    page.locator(".tabulator-cell", has_text="camera distortion").first.wait_for()


def test_every_tab_renders_its_plots(page, app_url):
    errors = open_app(page, app_url)
    for tab, names in TAB_FIGURES.items():
        page.locator(".bk-tab", has_text=tab).first.click()
        wait_for_data(page, names)
        for name in names:
            data = figure_data(page, name)
            assert data is not None, f"{tab}: no figure {name}"
            assert any(len(next(iter(d.values()), [])) for d in data), f"{tab}: {name} has no data"
    page.locator(".bk-tab", has_text="Table (tab:stats)").first.click()
    wait_for_stats_table(page)
    assert errors == [], errors


def test_a_control_changes_the_plotted_data(page, app_url):
    errors = open_app(page, app_url)
    page.locator(".bk-tab", has_text="Profiles (fig:inst)").first.click()
    wait_for_data(page, ["inst_e1r"])
    before = profile_radii(page, "inst_e1r")
    np.testing.assert_allclose(before, centres(8)[:len(before)], rtol=1e-6)
    # the radial-bins slider, as a user moves it with the keyboard: 8 -> 7
    page.locator(".ctl-radial_bins .noUi-handle").first.press("ArrowLeft")
    expected = centres(7)
    page.wait_for_function("""([name, first]) => {
        const fig = Bokeh.documents[0].get_model_by_name(name);
        return fig.renderers.some((r) => r.data_source && r.data_source.data.err !== undefined
                                  && Math.abs(r.data_source.data.r[0] - first) < 1e-6);
    }""", arg=["inst_e1r", float(expected[0])])
    after = profile_radii(page, "inst_e1r")
    np.testing.assert_allclose(after, expected[:len(after)], rtol=1e-6)
    wait_for_url(page, "radial_bins=7")
    assert errors == [], errors


#: JavaScript: record every change of the spinner's loading state, with the query
#: string at that moment, in window.__spinner (the current state first).
RECORD_SPINNER_JS = """() => {
    for (const m of Bokeh.documents[0]._all_models.values()) {
        if (m.css_classes && m.css_classes.includes('busy-spinner')) {
            const entry = () => ({loading: m.css_classes.includes('pn-loading'), search: window.location.search});
            window.__spinner = [entry()];
            if (!m.__recorded) {
                m.property('css_classes').change.connect(() => window.__spinner.push(entry()));
                m.__recorded = true;
            }
            return window.__spinner;
        }
    }
    throw new Error('no spinner');
}"""


def spinner_history(page):
    return page.evaluate("() => window.__spinner")


def test_the_spinner_shows_for_slow_controls_only(page, app_url):
    errors = open_app(page, app_url)
    page.locator(".bk-tab", has_text="Profiles (fig:inst)").first.click()
    wait_for_data(page, ["inst_e1r"])
    assert page.evaluate(RECORD_SPINNER_JS)[0]["loading"] is False
    # a cheap control: no spinner at any moment, the plot just changes
    page.locator(".ctl-radial_bins .noUi-handle").first.press("ArrowLeft")
    page.wait_for_function("""(first) => {
        const fig = Bokeh.documents[0].get_model_by_name('inst_e1r');
        return fig.renderers.some((r) => r.data_source && r.data_source.data.err !== undefined
                                  && Math.abs(r.data_source.data.r[0] - first) < 1e-6);
    }""", arg=float(centres(7)[0]))
    wait_for_url(page, "radial_bins=7")
    assert [e["loading"] for e in spinner_history(page)] == [False], spinner_history(page)
    # an expensive one (the PSF fit order re-fits the PSF): the spinner shows in the browser before
    # the server has answered (the query string does not hold the new value yet), and the server
    # clears it when done
    page.evaluate(RECORD_SPINNER_JS)
    page.locator(".ctl-fit_order .noUi-handle").first.press("ArrowLeft")
    page.wait_for_function("""() => window.__spinner.some((e) => e.loading)
                                    && !window.__spinner[window.__spinner.length - 1].loading""")
    wait_for_url(page, "fit_order=4")
    history = spinner_history(page)
    shown = [e for e in history if e["loading"]]
    assert history[0]["loading"] is False and shown, history
    assert "fit_order=4" not in shown[0]["search"], f"the spinner came only with the server's answer: {history}"
    assert history[-1]["loading"] is False, history
    assert errors == [], errors


def test_selecting_stars_shows_their_stamps(page, app_url):
    errors = open_app(page, app_url)
    page.locator(".bk-tab", has_text="PSF").first.click()
    wait_for_data(page, ["stars_0", "stamps"])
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
    }""")
    # and the table of their moments with the fitted PSF there
    page.get_by_text("model g").first.wait_for()
    assert errors == [], errors


def test_the_url_reproduces_the_view(page, app_url):
    errors = console_errors(page)
    page.set_default_timeout(120000)
    page.goto(app_url + "?view=profiles&radial_bins=5", timeout=120000)
    wait_for_data(page, ["inst_e1r"])
    radii = profile_radii(page, "inst_e1r")
    np.testing.assert_allclose(radii, centres(5)[:len(radii)], rtol=1e-6)
    assert errors == [], errors


def test_a_bad_data_path_shows_the_message(page, tmp_path):
    with serve(tmp_path / "no_such_data") as (url, _):
        page.set_default_timeout(120000)
        page.goto(url, timeout=120000)
        page.get_by_text("data directory not found").first.wait_for()
        page.get_by_text("The dashboard cannot start").first.wait_for()


# --- text from data is shown, never run (issue 14) -----------------------------------------

#: Markup that runs script if a page inserts it as HTML (each sets a different value).
INJECT = "<img src=x onerror=window.__injected=1>"
DATASET_NAME = f"{INJECT} <b>not bold</b> *not italic* [a link](javascript:window.__injected=2)"
FIELD_NAMES = {"M4": "M4 <img src=y onerror=window.__injected=3>", "NGC6572": "<b>NGC</b>6572 & co"}
POINTING = "<i>01</i>"

INJECTED_JS = """() => ({
    injected: window.__injected === undefined ? null : window.__injected,
    // elements made from the markup; Bokeh and Panel draw inside shadow roots: look through every one
    elements: (function find(root) {
        const made = Array.from(root.querySelectorAll('img[src=x], img[src=y], img[src=z], b, i, a[href^=javascript]'))
            .filter((e) => e.tagName === 'IMG' || e.tagName === 'A' || ['not bold', 'NGC', '01', 'f'].includes(e.textContent))
            .map((e) => e.outerHTML);
        for (const el of root.querySelectorAll('*')) if (el.shadowRoot) made.push(...find(el.shadowRoot));
        return made;
    })(document),
})"""
NOTHING_INJECTED = {"injected": None, "elements": []}


@pytest.fixture(scope="module")
def markup_dataset(tiny_dataset, tmp_path_factory):
    """The tiny data set with markup in its name, star field names and pointing label."""
    from astropy.table import Table

    from ksbcore.io import write_manifest, write_table

    root = tmp_path_factory.mktemp("markup") / "data"
    shutil.copytree(tiny_dataset, root)
    manifest = tomllib.loads((root / "dataset.toml").read_text())
    manifest["name"] = DATASET_NAME
    for field in manifest["fields"]:
        field["name"] = FIELD_NAMES.get(field["name"], field["name"])
        if field.get("pointing") == "01":
            field["pointing"] = POINTING
    (root / "dataset.toml").unlink()
    write_manifest(root, manifest)
    truth = Table.read(root / manifest["truth"])
    truth["pointing"] = [POINTING] * len(truth)
    (root / manifest["truth"]).unlink()
    write_table(truth, root / manifest["truth"])
    return root


def test_markup_in_the_data_is_shown_as_text_and_never_runs(page, markup_dataset):
    with serve(markup_dataset) as (url, _):
        errors = open_app(page, url, query="?subsample=large&distortion=none")
        # the name shows literally, in the "simulated data" note
        page.get_by_text(DATASET_NAME).first.wait_for()
        assert page.evaluate(INJECTED_JS) == NOTHING_INJECTED
        for tab, names in (("PSF", ["stars_0", "stars_1"]), ("Profiles (fig:inst)", ["inst_e1r"]),
                           ("Recovered shear", ["shear"])):
            page.locator(".bk-tab", has_text=tab).first.click()
            wait_for_data(page, names)
        page.get_by_text(POINTING).first.wait_for()  # the pointing label in the shear table, as text
        page.locator(".bk-tab", has_text="Table (tab:stats)").first.click()
        wait_for_stats_table(page)
        wait_for_idle(page)
        assert page.evaluate(INJECTED_JS) == NOTHING_INJECTED
        assert errors == [], errors


def test_markup_in_an_error_message_is_shown_as_text(page, tmp_path):
    # a manifest value and the data path itself, both quoted by the message
    root = tmp_path / f"data {INJECT}"
    root.mkdir()
    (root / "dataset.toml").write_text(
        'name = "x"\n\n[[fields]]\nname = "<b>f</b>"\nkind = "<img src=z onerror=window.__injected=4>"\n'
        'image = "i.fits"\ncatalogue = "c.ecsv"\n')
    with serve(root) as (url, _):
        errors = console_errors(page)
        page.set_default_timeout(120000)
        page.goto(url, timeout=120000)
        page.get_by_text("The dashboard cannot start").first.wait_for()
        page.get_by_text("<img src=z onerror=window.__injected=4>").first.wait_for()
        page.get_by_text(str(root)).first.wait_for()
        assert page.evaluate(INJECTED_JS) == NOTHING_INJECTED
        assert errors == [], errors


def test_eight_sessions_opened_at_once_each_render(browser, app_url):
    """Eight pages requested together (the server builds them in turn): each
    renders its own view, with its own radial bins from its URL."""
    context = browser.new_context(viewport={"width": 1280, "height": 720})
    try:
        pages = [context.new_page() for _ in range(8)]
        errors = [console_errors(p) for p in pages]
        bins = [3 + k for k in range(len(pages))]
        for p in pages:
            p.set_default_timeout(300000)
            p.goto("about:blank")
        for p, n in zip(pages, bins):  # navigate without waiting: all eight requests are in flight at once
            p.evaluate("(url) => { setTimeout(() => { window.location.href = url; }, 0); }",
                       f"{app_url}?view=profiles&radial_bins={n}")
        for p, n in zip(pages, bins):
            p.wait_for_url(f"**radial_bins={n}**", wait_until="commit")
            wait_for_data(p, ["inst_e1r", "inst_e2r"], timeout=300000)
            radii = profile_radii(p, "inst_e1r")
            assert len(radii) >= 2, (n, radii)
            np.testing.assert_allclose(radii, centres(n)[:len(radii)], rtol=1e-6)
        for p in pages:
            wait_for_idle(p, timeout=300000)
        assert errors == [[]] * len(pages), errors
    finally:
        context.close()


def test_bad_url_values_are_a_note_and_the_page_stays(page, app_url):
    from urllib.parse import quote

    errors = console_errors(page)
    page.set_default_timeout(120000)
    query = ("?view=profiles&radial_bins=99&fit_order=abc&small_range=" + quote("[3,1]")
             + "&stages=" + quote(INJECT) + "&foo=bar")
    page.goto(app_url + query, timeout=120000)
    wait_for_data(page, ["inst_e1r"])
    radii = profile_radii(page, "inst_e1r")
    np.testing.assert_allclose(radii, centres(20)[:len(radii)], rtol=1e-6)  # 99 bins: the maximum, 20
    for text in ("fit_order=abc: not a number; 5 is used instead", "radial_bins=99: above the highest allowed",
                 "small_range=[3,1]: its lower end is above its upper end", f"stages={INJECT}: not a list"):
        page.get_by_text(text).first.wait_for()
    wait_for_url(page, "radial_bins=20")
    assert "foo=bar" in page.url and "view=profiles" in page.url, page.url
    assert page.evaluate(INJECTED_JS) == NOTHING_INJECTED
    assert errors == [], errors


#: What a server log must not hold after normal use (issue 9 §6).
LOG_PROBLEMS = ("W-1005", "FIXED_SIZING_MODE", "RuntimeWarning", "Task exception was never retrieved",
                "WebSocketClosedError", "Traceback", "ERROR")

#: JavaScript: does the title of every figure in the document fit over its frame?  The
#: width of each title in the font BokehJS draws it with, against the frame's width.
TITLES_CLIPPED_JS = """() => {
    const ctx = document.createElement('canvas').getContext('2d');
    const clipped = [];
    for (const m of Bokeh.documents[0]._all_models.values()) {
        const t = m.title;
        if (!t || !t.text || m.inner_width === undefined || !m.inner_width) continue;
        ctx.font = `${t.text_font_style} ${t.text_font_size} ${t.text_font}`;
        const width = Math.max(...t.text.split('\\n').map((line) => ctx.measureText(line).width));
        if (width > m.inner_width) clipped.push([m.name, t.text, Math.round(width), m.inner_width]);
    }
    return clipped;
}"""


def test_normal_use_leaves_a_clean_server_log(browser, tiny_dataset, tmp_path):
    log = tmp_path / "panel.log"
    with serve(tiny_dataset, log=log, warnings="ignore,default::RuntimeWarning") as (url, _):
        page = browser.new_page()
        errors = open_app(page, url)
        for tab, names in TAB_FIGURES.items():
            page.locator(".bk-tab", has_text=tab).first.click()
            wait_for_data(page, names)
            wait_for_idle(page)
            assert page.evaluate(TITLES_CLIPPED_JS) == [], f"{tab}: clipped titles"
        page.locator(".bk-tab", has_text="Profiles (fig:inst)").first.click()
        wait_for_data(page, ["inst_e1r"])
        page.locator(".ctl-radial_bins .noUi-handle").first.press("ArrowLeft")
        wait_for_url(page, "radial_bins=7")
        for value in (2.5, 1.5):  # omega* re-measures the stars; omega min re-measures the galaxies
            page.locator(".ctl-omega_star .noUi-handle").first.press("ArrowRight")
            page.locator(".ctl-omega_min .noUi-handle").first.press("ArrowLeft")
        wait_for_url(page, "omega_min=1.5")
        wait_for_idle(page)
        assert errors == [], errors
        # close the page in the middle of an expensive update (a re-fit of the PSF)
        page.locator(".ctl-fit_order .noUi-handle").first.press("ArrowLeft")
        page.close()
        # a new session renders: the server has run the closed session's pending work by then
        again = browser.new_page()
        open_app(again, url)
        again.locator(".bk-tab", has_text="PSF fit QA").first.click()
        wait_for_data(again, TAB_FIGURES["PSF fit QA"])
        again.close()
        text = log.read_text(errors="replace")
    assert "WebSocket connection closed" in text, text[-2000:]
    problems = [line for line in text.splitlines() if any(p in line for p in LOG_PROBLEMS)]
    assert problems == [], "\n".join(problems)
