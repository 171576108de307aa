"""The Story tab (the paper step by step) in a real headless Chromium, against
``panel serve dashboard/app.py``: every screen, Next and Previous, the step in the URL.

Each check waits on a condition in the page (a figure plotting finite, non-zero
values; the step's heading; the query string), never on a fixed sleep."""

import pytest

from dashboard.tabs.story import STEPS
from dashboard.testing import console_errors, wait_for_idle, wait_for_url

pytestmark = pytest.mark.browser

#: JavaScript: the values figure ``name`` plots -- whisker e1 (not the chip outlines),
#: profile points, recovered shears -- when at least one is finite and non-zero, else null.
PLOTTED_JS = """(name) => {
    if (!window.Bokeh || !Bokeh.documents.length) return null;
    const fig = Bokeh.documents[0].get_model_by_name(name);
    if (!fig) return null;
    const column = (d, k) => (d instanceof Map ? d.get(k) : d[k]);
    for (const r of fig.renderers) {
        const d = r.data_source && r.data_source.data;
        if (!d) continue;
        let values = null;
        if (column(d, 'kind') !== undefined) {
            const kind = Array.from(column(d, 'kind'));
            values = Array.from(column(d, 'e1')).filter((v, i) => kind[i] === 'whisker');
        } else if (column(d, 'err') !== undefined && column(d, 'v') !== undefined) {
            values = Array.from(column(d, 'v'));
        } else if (column(d, 'recovered') !== undefined) {
            values = Array.from(column(d, 'recovered'));
        }
        if (values && values.some((v) => Number.isFinite(v) && v !== 0)) return values;
    }
    return null;
}"""


def expect_step(page, number):
    """Wait until screen ``number`` is on show: its heading, its text, a figure plotting
    data and the step in the URL."""
    step = STEPS[number - 1]
    page.get_by_text(f"Step {number} of {len(STEPS)}: {step.title}").first.wait_for()
    page.get_by_text(step.text[:40]).first.wait_for()
    values = page.wait_for_function(PLOTTED_JS, arg=step.figure).json_value()
    assert any(v != 0 for v in values if v is not None), (step.figure, values)
    wait_for_url(page, f"story_step={number}")
    for other in STEPS:  # one screen at a time: no other step's text on show
        if other is not step:
            page.get_by_text(other.text[:40]).first.wait_for(state="hidden")


def button(page, css):
    return page.locator(f".{css} button").first


def test_step_through_the_story_and_back(page, app_url):
    errors = console_errors(page)
    page.set_default_timeout(120000)
    page.set_viewport_size({"width": 1600, "height": 1000})
    # the tiny data set has no small galaxies (conftest.py): the corrections step shows the large ones
    page.goto(app_url + "?view=story&subsample=large", timeout=120000)
    wait_for_idle(page)
    expect_step(page, 1)
    assert button(page, "story-previous").is_disabled()
    for number in range(2, len(STEPS) + 1):
        button(page, "story-next").click()
        expect_step(page, number)
    assert button(page, "story-next").is_disabled()
    for number in range(len(STEPS) - 1, 0, -1):
        button(page, "story-previous").click()
        expect_step(page, number)
    assert errors == [], errors


def test_a_link_opens_on_its_step(page, app_url):
    errors = console_errors(page)
    page.set_default_timeout(120000)
    page.goto(app_url + "?view=story&story_step=5&subsample=large", timeout=120000)
    wait_for_idle(page)
    expect_step(page, 5)
    button(page, "story-next").click()
    expect_step(page, 6)
    assert errors == [], errors
