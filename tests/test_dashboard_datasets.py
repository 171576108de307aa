"""Several data sets in one page (``--args --data A --data B``, or a directory
of data sets): the selector, switching without a restart (the other controls
kept), the data set in the URL, an unknown one in a link, each data set's
manifest warnings; and the server's ``--scheduler`` / ``--workers``
arguments (the dashboard's pipeline on a dask LocalCluster gives the
in-process result)."""

import html
import tomllib
from urllib.parse import parse_qsl

import numpy as np
import pytest
from panel.io.location import Location

from dashboard import data
from dashboard.app import build_page
from ksbcore.io import sample_data_path, write_manifest

HOSTILE_NAME = "<img src=x onerror=alert(1)> *bold* & ../../etc"
TINY_LABEL = "tiny analytic test set (tiny)"  # the selector's text: the manifest's name and the URL key


def variant(source, target, name, drop_saturation=True):
    """A data set of ``source``'s files (absolute paths) under another name,
    without ``saturation_dn`` on its star fields (a manifest warning)."""
    manifest = tomllib.loads((source / "dataset.toml").read_text())
    fields = []
    for field in manifest.pop("fields"):
        field = {**field, "image": str(source / field["image"]), "catalogue": str(source / field["catalogue"])}
        if drop_saturation:
            field.pop("saturation_dn", None)
        fields.append(field)
    manifest.update(name=name, truth=str(source / manifest["truth"]), fields=fields)
    target.mkdir(parents=True)
    write_manifest(target, manifest)
    return target


@pytest.fixture(scope="module")
def two(tiny_dataset, tmp_path_factory):
    """A directory holding two data sets: the tiny one, and its variant with a
    hostile name and a manifest warning."""
    root = tmp_path_factory.mktemp("datasets")
    (root / "tiny").symlink_to(tiny_dataset, target_is_directory=True)
    variant(tiny_dataset, root / "hostile", HOSTILE_NAME)
    return root


def query(location):
    return dict(parse_qsl(location.search.lstrip("?")))


def test_arguments():
    args = data.arguments(["app.py", "--data", "A", "--data", "B", "--workers", "2"])
    assert args.data == ("A", "B") and args.workers == 2 and args.scheduler is None and args.cluster
    assert data.arguments(["app.py"]) == data.Arguments()
    assert data.arguments(["app.py", "--scheduler", "tcp://127.0.0.1:8786"]).scheduler == "tcp://127.0.0.1:8786"
    for bad, message in ((["--workers", "two"], "not a whole number"), (["--workers", "0"], "at least 1"),
                         (["--workers", "1", "--scheduler", "x"], "not both"), (["--nope"], "unrecognised --nope")):
        with pytest.raises(ValueError, match=message):
            data.arguments(["app.py", *bad])


def test_a_directory_of_data_sets_gives_one_choice_each(two, tiny_dataset):
    choices = data.choices([str(two)])
    assert [c.key for c in choices] == ["hostile", "tiny"]
    assert choices[1].label == "tiny analytic test set (tiny)" and HOSTILE_NAME in choices[0].label
    # a data set named twice is one choice; two directories of one name get distinct keys
    again = data.choices([str(tiny_dataset), str(two / "tiny"), str(two)])
    assert [c.key for c in again] == [tiny_dataset.name, "hostile"]
    assert [c.path for c in data.choices([])] == [None]


def test_the_selector_switches_keeping_the_controls_and_the_url_names_it(two):
    location = Location(search="?distortion=none&fit_order=4&view=profiles&radial_bins=6&subsample=large")
    template = build_page(["app.py", "--data", str(two / "tiny"), "--data", str(two / "hostile")], location=location)
    page = template.page
    assert page.selector is not None and page.selector.value == "tiny" and page.dashboard is not None
    assert query(location)["dataset"] == "tiny" and not page.warnings.visible and not page.note.visible
    first = page.dashboard
    assert first.result.params.fit_order == 4
    page.dashboard.state.e_max = 0.8  # a change made in the page, after the link
    page.selector.value = "hostile"
    second = page.dashboard
    assert second is not first and second.dataset.name == HOSTILE_NAME
    state = second.state
    assert (state.fit_order, state.view, state.radial_bins, state.distortion, state.e_max, state.subsample) == (
        4, "profiles", 6, "none", 0.8, "large")
    assert query(location)["dataset"] == "hostile" and query(location)["fit_order"] == "4"
    # its manifest warnings show, escaped; the selector's text is plain text (Bokeh options)
    assert page.warnings.visible and "saturated stars are not rejected" in page.warnings.object
    assert "<" not in page.warnings.object  # every text from the data set is escaped
    assert page.sidebar.objects == [page.selector, page.controls] and len(page.controls.objects) == 1
    # its own pipeline: the same files, but its saturated stars stay in the PSF model (the warning's point)
    assert second.pipeline is not first.pipeline and second.pipeline.dataset.path == (two / "hostile").resolve()
    assert second.result.stars["M4"]["selected"].sum() > first.result.stars["M4"]["selected"].sum()
    page.selector.value = "tiny"
    assert page.dashboard.dataset.name == "tiny analytic test set" and not page.warnings.visible
    assert query(location)["dataset"] == "tiny"


def test_a_star_field_the_new_data_set_lacks_goes_back_to_its_default_with_a_note(two, tiny_dataset, tmp_path):
    one_field = variant(tiny_dataset, tmp_path / "onefield", "one star field", drop_saturation=False)
    text = (one_field / "dataset.toml").read_text()
    manifest = tomllib.loads(text)
    manifest["fields"] = [f for f in manifest["fields"] if f["name"] != "NGC6572"]
    (one_field / "dataset.toml").unlink()
    write_manifest(one_field, manifest)
    location = Location(search="?distortion=none&star_field=NGC6572")
    page = build_page(["app.py", "--data", str(two / "tiny"), "--data", str(one_field)], location=location).page
    assert page.dashboard.state.star_field == "NGC6572"
    page.selector.value = "onefield"
    assert page.dashboard.state.star_field == "M4" and page.dashboard.result.params.star_fields == ("M4",)
    note = html.unescape(page.note.object)
    assert page.note.visible and "star_field=NGC6572 is not in data set onefield" in note
    assert "M4 is used instead" in note and not page.dashboard.url_notes


def test_an_unknown_data_set_in_the_link_shows_a_note_and_the_first(two):
    location = Location(search="?distortion=none&dataset=%3Cscript%3Enope&fit_order=3")
    page = build_page(["app.py", "--data", str(two)], location=location).page
    assert page.key == "hostile" and page.note.visible
    note = html.unescape(page.note.object)
    assert "dataset=<script>nope: not one of the data sets served (hostile, tiny); hostile is shown" in note
    assert "<script>" not in page.note.object  # escaped
    assert query(location)["dataset"] == "hostile" and page.dashboard.state.fit_order == 3


def test_a_data_set_that_cannot_be_read_is_a_message_and_the_others_still_work(two, tmp_path):
    broken = tmp_path / "broken"
    broken.mkdir()
    (broken / "dataset.toml").write_text("name = [unclosed\n")
    location = Location(search="?distortion=none")
    page = build_page(["app.py", "--data", str(two / "tiny"), "--data", str(broken)], location=location).page
    assert "cannot be read" in [o for o in page.selector.options][1]
    page.selector.value = "broken"
    assert page.dashboard is None and "invalid TOML" in page.error and not page.controls.objects
    assert query(location)["dataset"] == "broken"
    page.selector.value = "tiny"
    assert page.dashboard is not None and page.error is None


def test_one_data_set_has_no_selector_and_no_dataset_in_the_url():
    location = Location(search="")
    page = build_page(["app.py"], location=location).page
    assert page.selector is None and "dataset" not in query(location)
    assert page.dashboard.dataset.path == sample_data_path()


def assert_same_galaxies(got, expected):
    assert got.colnames == expected.colnames and len(got) == len(expected) > 0
    for name in expected.colnames:
        a, b = np.asarray(got[name]), np.asarray(expected[name])
        if a.dtype.kind == "f":
            np.testing.assert_array_equal(a, b, err_msg=name)  # NaN where NaN, bit for bit otherwise
        else:
            assert np.array_equal(a, b), name


def test_the_dashboard_on_a_local_cluster_gives_the_in_process_result(tiny_dataset):
    pytest.importorskip("dask.distributed")
    location = "?distortion=none&fit_order=4"
    here = build_page(["app.py", "--data", str(tiny_dataset)], location=Location(search=location)).dashboard
    data.clear()
    try:
        there = build_page(["app.py", "--data", str(tiny_dataset), "--workers", "1"],
                           location=Location(search=location)).dashboard
        assert there.pipeline.moment_map is not None and here.pipeline.moment_map is None
        got, expected = there.result.galaxies, here.result.galaxies
        assert there.pipeline.calls["measure_galaxies"] == 0  # measured on the cluster, not here
        assert there.pipeline.moment_map.calls == 1
        assert_same_galaxies(got, expected)
        for name in ("e1r", "e1", "n"):
            np.testing.assert_array_equal(np.asarray(there.result.stats[name]), np.asarray(here.result.stats[name]))
        # a new PSF (omega*) re-corrects the moments the server holds: the cluster is not asked again
        there.state.omega_star = here.state.omega_star = 2.5
        assert_same_galaxies(there.result.galaxies, here.result.galaxies)
        assert there.pipeline.moment_map.calls == 1 and there.pipeline.calls["measure_galaxies"] == 0
    finally:
        data.clear()


# --- in a real browser -------------------------------------------------------------------

@pytest.fixture(scope="module")
def two_served(two, tmp_path_factory):
    from dashboard.testing import serve

    log = tmp_path_factory.mktemp("serve") / "panel.log"
    with serve([two / "tiny", two / "hostile"], log=log) as (url, _):
        yield url


def _open(page, url, query):
    from dashboard.testing import open_page

    return open_page(page, url, query)


#: JavaScript: is there exactly one figure named ``name`` reachable from the document's
#: roots, with data?  (Models a switch removed stay in Bokeh.documents[0] for a while.)
LIVE_FIGURE_WITH_DATA_JS = """(name) => {
    if (!window.Bokeh || !Bokeh.documents.length) return false;
    const live = new Set();
    for (const root of Bokeh.documents[0].roots()) for (const m of root.references()) live.add(m);
    const found = [...live].filter((m) => m.name === name);
    return found.length === 1 && found[0].renderers.some((r) => {
        const d = r.data_source && r.data_source.data;
        const columns = d instanceof Map ? Array.from(d.values()) : Object.values(d || {});
        return columns.length > 0 && columns[0].length > 0;
    });
}"""

#: JavaScript: the value of the live widget with css class ``cls``.
LIVE_VALUE_JS = """(cls) => {
    for (const root of Bokeh.documents[0].roots()) for (const m of root.references()) {
        if (m.css_classes && m.css_classes.includes(cls) && 'value' in m) return m.value;
    }
    return null;
}"""


@pytest.mark.browser
def test_switching_data_sets_in_the_browser(page, two_served):
    from dashboard.testing import wait_for_idle, wait_for_url

    errors = _open(page, two_served, "?distortion=none&fit_order=4&whisker_scale=60")
    wait_for_url(page, "dataset=tiny")
    select = page.locator(".ctl-dataset select")
    assert select.input_value() == TINY_LABEL
    assert page.locator(".dataset-warnings").first.is_hidden()
    select.select_option(label=f"{HOSTILE_NAME} (hostile)")
    wait_for_url(page, "dataset=hostile")
    # the new data set's dashboard: its (escaped) name in the simulated-data note, its warnings
    page.get_by_text(HOSTILE_NAME, exact=True).first.wait_for()
    page.get_by_text("saturated stars are not rejected").first.wait_for()
    # BokehJS forgets the old data set's models up to 30 s later: look among the live ones
    page.wait_for_function(LIVE_FIGURE_WITH_DATA_JS, arg="wf_shear")
    wait_for_idle(page)
    assert page.locator("img[src=x]").count() == 0  # the name is text, never markup
    search = dict(parse_qsl(page.evaluate("window.location.search").lstrip("?")))
    assert (search["dataset"], search["fit_order"], search["whisker_scale"], search["distortion"]) == (
        "hostile", "4", "60.0", "none"), search
    assert page.evaluate(LIVE_VALUE_JS, "ctl-fit_order") == 4  # the slider itself, not only the URL
    # and back, then a reload of the link shows the same data set
    select.select_option(label=TINY_LABEL)
    wait_for_url(page, "dataset=tiny")
    page.locator(".dataset-warnings").first.wait_for(state="hidden")
    page.goto(two_served + "?dataset=hostile&distortion=none", timeout=120000)
    page.get_by_text("saturated stars are not rejected").first.wait_for()
    assert page.locator(".ctl-dataset select").input_value() == f"{HOSTILE_NAME} (hostile)"
    assert errors == [], errors


@pytest.mark.browser
def test_an_unknown_data_set_in_a_link_shows_a_note_in_the_browser(page, two_served):
    errors = _open(page, two_served, "?dataset=nowhere%3Cb%3E&distortion=none")
    page.get_by_text("nowhere<b>: not one of the data sets served").first.wait_for()
    assert page.locator(".ctl-dataset select").input_value() == TINY_LABEL
    assert errors == [], errors
