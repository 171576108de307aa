"""The noise-bias control of the recovered-shear tab in a real headless Chromium (as
tests/test_dashboard_browser.py), against ``panel serve dashboard/app.py`` on the tiny data set.

The control lists the choices of ``Params.noise_bias`` (``ksbcore.noise_bias.CORRECTIONS``,
read here too: a new correction needs no edit of this test), is disabled with a note under it
unless the method is ``exact`` (the only one that measures the bias), is kept in the URL, and
changes the plotted shear to the pipeline's for the same settings.  Every wait is on a
condition in the page (a data value, the query string, a widget's state), never a sleep."""

import json
import re

import numpy as np
import pytest
from playwright.sync_api import TimeoutError as PlaywrightTimeout
from playwright.sync_api import expect

from dashboard.state import DashboardState
from dashboard.testing import console_errors, wait_for_data, wait_for_idle, wait_for_url
from ksbcore.noise_bias import CORRECTIONS
from ksbcore.pipeline import Pipeline

pytestmark = pytest.mark.browser

QUERY = "?distortion=none&view=shear"  # the tiny data set has no camera distortion
#: ms: generous for two busy cores; a condition that never becomes true fails in minutes.
TIMEOUT = 120000

#: JavaScript: the recovered shear of the named figure's points (gamma1's, then gamma2's), as text.
RECOVERED_JS = """(name) => {
    if (!window.Bokeh || !Bokeh.documents.length) return null;
    const fig = Bokeh.documents[0].get_model_by_name(name);
    if (!fig) return null;
    const col = (r, k) => (r.data_source.data instanceof Map ? r.data_source.data.get(k) : r.data_source.data[k]);
    const points = fig.renderers.filter((r) => r.data_source && col(r, 'pointing') !== undefined);
    return points.length ? JSON.stringify(points.map((r) => Array.from(col(r, 'recovered')))) : null;
}"""
#: JavaScript: the plotted recovered shear equals ``want`` (null for NaN) to the tolerance of :func:`assert_plotted`.
MATCHES_JS = f"""([name, want]) => {{
    const now = ({RECOVERED_JS})(name);
    if (now === null) return false;
    const got = JSON.parse(now);
    const close = (v, w) => (v === null ? w === null : w !== null && Math.abs(v - w) <= 1e-9 * Math.abs(w) + 1e-15);
    return got.length === want.length && got.every((g, i) => g.length === want[i].length
                                                        && g.every((v, j) => close(v, want[i][j])));
}}"""
ACTIVE = re.compile(r"\bbk-active\b")


@pytest.fixture(scope="module")
def pipeline(tiny_dataset):
    return Pipeline(tiny_dataset)


def expected_shear(pipeline, **values):
    """(gamma1, gamma2) of shear.ecsv for the page's settings, computed by ksbcore here."""
    shear = pipeline.run(DashboardState(distortion="none", **values).to_params()).shear
    return [np.asarray(shear[c], float) for c in ("gamma1", "gamma2")]


def plotted(page):
    text = page.evaluate(RECOVERED_JS, "shear")
    return [np.array([np.nan if v is None else v for v in values], float) for values in json.loads(text or "[]")]


def assert_plotted(page, want):
    """Wait until the plot shows ``want`` (the server recomputes after a change); then check it."""
    arg = [[None if not np.isfinite(v) else float(v) for v in w] for w in want]
    try:
        page.wait_for_function(MATCHES_JS, arg=["shear", arg], timeout=TIMEOUT)
    except PlaywrightTimeout:
        pass  # the comparison below says how it differs
    got = plotted(page)
    assert len(got) == 2, got
    for g, w in zip(got, want):
        np.testing.assert_allclose(g, w, rtol=1e-9, atol=1e-15, equal_nan=True)


def open_shear(page, url, query):
    errors = console_errors(page)
    page.set_default_timeout(TIMEOUT)
    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(url + query, timeout=TIMEOUT)
    wait_for_data(page, ["shear"], timeout=TIMEOUT)
    wait_for_idle(page, timeout=TIMEOUT)
    return errors


def buttons(page):
    return page.locator(".ctl-noise_bias button")


def test_the_noise_bias_control_works_for_the_exact_method_only(page, app_url, pipeline):
    errors = open_shear(page, app_url, QUERY)
    # its choices are Params.noise_bias's, from one definition in ksbcore
    expect(buttons(page)).to_have_text(list(CORRECTIONS))
    note = page.locator(".control-inactive-noise_bias")
    # method 'improved': disabled, and the note under it says why
    for k in range(len(CORRECTIONS)):
        expect(buttons(page).nth(k)).to_be_disabled()
    expect(note).to_contain_text("Noise-bias correction: only with method 'exact' (now 'improved').")
    improved = expected_shear(pipeline)
    assert_plotted(page, improved)
    # method 'exact': enabled, no note; the plot is the exact method's shear
    page.locator(".ctl-method button", has_text="exact").first.click()
    wait_for_url(page, "method=exact")
    for k in range(len(CORRECTIONS)):
        expect(buttons(page).nth(k)).to_be_enabled()
    expect(note).to_be_hidden()
    plain = expected_shear(pipeline, method="exact")
    assert any(np.any(p != i) for p, i in zip(plain, improved))
    assert_plotted(page, plain)
    # the second-order correction: the URL keeps it and the plot is the corrected shear
    buttons(page).filter(has_text="second_order").click()
    wait_for_url(page, "noise_bias=second_order")
    corrected = expected_shear(pipeline, method="exact", noise_bias="second_order")
    assert any(np.any(c != p) for c, p in zip(corrected, plain))  # the correction moves the shear here
    assert_plotted(page, corrected)
    # back to 'improved': disabled again, with its note, and the improved chain's shear
    page.locator(".ctl-method button", has_text="improved").first.click()
    wait_for_url(page, "method=improved")
    expect(buttons(page).first).to_be_disabled()
    expect(note).to_contain_text("(now 'improved')")
    assert_plotted(page, improved)
    assert errors == [], errors


def test_the_url_keeps_the_noise_bias_and_names_a_bad_value(page, app_url, pipeline):
    errors = open_shear(page, app_url, QUERY + "&method=exact&noise_bias=second_order")
    expect(buttons(page).filter(has_text="second_order")).to_have_class(ACTIVE)
    assert_plotted(page, expected_shear(pipeline, method="exact", noise_bias="second_order"))
    # a value that is not a correction: the visible note names the parameter, the value and the value used
    page.goto(app_url + QUERY + "&method=exact&noise_bias=third_order", timeout=TIMEOUT)
    page.get_by_text(f"noise_bias=third_order: not one of {', '.join(CORRECTIONS)}; none is used instead").first \
        .wait_for()
    expect(buttons(page).filter(has_text="none")).to_have_class(ACTIVE)
    wait_for_url(page, "noise_bias=none")
    assert_plotted(page, expected_shear(pipeline, method="exact"))
    assert errors == [], errors
