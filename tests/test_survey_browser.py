"""The survey tab in a real headless Chromium (Debian's) against ``panel serve``
on the tiny data set: both aggregated views render with data.  Every wait is
on a condition in the page (a figure's data, the raster's filled pixels)."""

import pytest

from dashboard.testing import figure_data, open_page, wait_for_data, wait_for_idle

pytestmark = pytest.mark.browser

#: JavaScript: the survey raster's extent and how many of its pixels hold a
#: count, or null while it has none.
RASTER_JS = """() => {
    const fig = Bokeh.documents[0].get_model_by_name('survey_every');
    if (!fig) return null;
    for (const r of fig.renderers) {
        const d = r.data_source && r.data_source.data;
        const get = (k) => d instanceof Map ? d.get(k) : d[k];
        if (!d || !get('image') || !get('image').length) continue;
        const img = get('image')[0];
        let filled = 0;
        for (const v of img) if (Number.isFinite(v) && v > 0) filled++;
        return {x: get('x')[0], dw: get('dw')[0], filled: filled};
    }
    return null;
}"""


def test_survey_views_render_with_data(page, app_url):
    errors = open_page(page, app_url, "?subsample=large")  # the tiny data set's galaxies are large
    page.locator(".bk-tab", has_text="Survey map").first.click()
    wait_for_data(page, ["survey_cells", "survey_every"])
    page.wait_for_function(f"() => {{ const r = ({RASTER_JS})(); return r !== null && r.filled > 0; }}")
    wait_for_idle(page)
    cells = [d for d in figure_data(page, "survey_cells") if "kind" in d][0]
    assert "whisker" in cells["kind"] and "key" in cells["kind"]
    raster = page.evaluate(RASTER_JS)
    assert raster["filled"] > 0 and raster["dw"] > 0
    assert errors == [], errors
