"""The dashboard's layout in a real headless Chromium at the sizes of a laptop, a
projector and a QA screen (issue 9 §3): every tab one click away, nothing cut off
at the right, and the profiles as wide as the room they are given.

Waits on conditions in the page (the tab made active, figures with data,
BokehJS's idle state), never on a fixed delay."""

import pytest

from dashboard import tabs
from dashboard.testing import console_errors, wait_for_data, wait_for_idle, wait_for_url

from test_dashboard_browser import TAB_FIGURES, TITLES_CLIPPED_JS, wait_for_stats_table

pytestmark = pytest.mark.browser

SIZES = ((1024, 768), (1280, 720), (1920, 1080))

#: JavaScript: ``[text, left, right, top, bottom, scrollWidth, clientWidth]`` of every element
#: matching a selector, through the shadow roots of Bokeh's components, that takes room.
BOXES_JS = """(selector) => {
    const found = [];
    const walk = (root) => {
        root.querySelectorAll(selector).forEach((e) => found.push(e));
        root.querySelectorAll('*').forEach((e) => { if (e.shadowRoot) walk(e.shadowRoot); });
    };
    walk(document);
    return found.map((e) => [e, e.getBoundingClientRect()]).filter(([e, r]) => r.width > 0 && r.height > 0)
        .map(([e, r]) => [e.textContent.trim(), r.left, r.right, r.top, r.bottom, e.scrollWidth, e.clientWidth]);
}"""

#: JavaScript: the title of the active tab.
ACTIVE_TAB_JS = """() => {
    const found = [];
    const walk = (root) => {
        root.querySelectorAll('.bk-tab.bk-active').forEach((e) => found.push(e.textContent.trim()));
        root.querySelectorAll('*').forEach((e) => { if (e.shadowRoot) walk(e.shadowRoot); });
    };
    walk(document);
    return found;
}"""


def open_at(browser, url, size, query="?subsample=large&view=profiles"):
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    errors = console_errors(page)
    page.set_default_timeout(120000)
    page.goto(url + query, timeout=120000)
    wait_for_data(page, ["inst_e1r"])
    wait_for_idle(page)
    return page, errors


def outside(page, selector, width):
    """Elements matching ``selector`` that reach beyond the window's right edge, or hide
    part of their content behind a horizontal scroll."""
    return [box for box in page.evaluate(BOXES_JS, selector) if box[2] > width + 1 or box[5] > box[6] + 1]


@pytest.mark.parametrize("size", SIZES, ids=[f"{w}x{h}" for w, h in SIZES])
def test_every_tab_is_one_click_away_and_nothing_is_cut_off(browser, app_url, size):
    page, errors = open_at(browser, app_url, size)
    width = size[0]
    try:
        for tab in tabs.TABS:
            boxes = [b for b in page.evaluate(BOXES_JS, ".bk-tab") if b[0] == tab.title]
            assert len(boxes) == 1, f"{tab.title}: {boxes}"
            left, right = boxes[0][1], boxes[0][2]
            assert 0 <= left and right <= width, f"{tab.title} is outside the window ({left}-{right} of {width})"
            page.locator(".bk-tab", has_text=tab.title).first.click()
            page.wait_for_function(f"() => ({ACTIVE_TAB_JS})().includes({tab.title!r})")
            wait_for_data(page, TAB_FIGURES.get(tab.title, []))
            if tab.name == "table":
                wait_for_stats_table(page)
            wait_for_idle(page)
            assert page.evaluate(TITLES_CLIPPED_JS) == [], f"{tab.title}: clipped titles"
            for selector in ("canvas", ".tabulator-tableholder", ".bk-header"):
                assert outside(page, selector, width) == [], f"{tab.title} at {size}: {selector} cut off"
            page_width = page.evaluate("() => document.documentElement.scrollWidth")
            assert page_width <= width, f"{tab.title} at {size}: the page is {page_width} px wide"
        assert errors == [], errors
    finally:
        page.close()


#: JavaScript: the width of a figure's frame (its plotting area), screen px.
FRAME_WIDTH_JS = "(name) => Bokeh.documents[0].get_model_by_name(name).inner_width"


def test_the_profiles_grow_with_the_window(browser, app_url):
    widths = {}
    for size in (SIZES[0], SIZES[-1]):
        page, errors = open_at(browser, app_url, size)
        try:
            page.wait_for_function(f"() => ({FRAME_WIDTH_JS})('inst_e1r') > 0")
            widths[size] = page.evaluate(FRAME_WIDTH_JS, "inst_e1r")
            assert errors == [], errors
        finally:
            page.close()
    small, large = widths[SIZES[0]], widths[SIZES[-1]]
    # the frames were 260 px at every size; at 1920 px two profiles share a row of ~1450 px
    assert small >= 260 and large > 1.25 * small and large > 400, widths


def test_a_click_pressed_before_the_last_switch_is_answered_still_switches(browser, app_url):
    """A click on a tab whose button is pressed while the server's answer to the switch before
    is on its way, and released after it, still switches.  When the tab bar was a dynamic Tabs,
    that answer rebuilt the bar's header elements, so the press and the release fell on two
    different elements and the browser sent no click: the tab stayed as it was (1 run in 5-8 of
    this file with both cores busy).  Pressed and released by hand, so the answer falls between
    them whatever the load."""
    page, errors = open_at(browser, app_url, SIZES[1])
    try:
        page.locator(".bk-tab", has_text="Corrections").first.click()
        box = page.locator(".bk-tab", has_text="Validity").first.bounding_box()
        page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
        page.mouse.down()
        wait_for_url(page, "view=corrections")  # the server's answer to the first switch is in
        page.mouse.up()
        wait_for_url(page, "view=validity")
        page.wait_for_function(f"() => ({ACTIVE_TAB_JS})().includes('Validity (fig:errors)')")
        wait_for_idle(page)
        assert errors == [], errors
    finally:
        page.close()
