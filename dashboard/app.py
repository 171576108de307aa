"""The ksbcore dashboard page.

Serve it on the shipped (simulated) sample data::

    panel serve dashboard/app.py

on your own data set (a directory with a ``dataset.toml``, see the README), or
several, with a selector in the sidebar (each ``--data`` a data set or a
directory of data sets)::

    panel serve dashboard/app.py --args --data PATH [--data PATH ...]

and with the expensive recomputes on a dask cluster (a running scheduler, or
a local cluster of N worker processes)::

    panel serve dashboard/app.py --args --data PATH --scheduler tcp://HOST:8786
    panel serve dashboard/app.py --args --data PATH --workers 2

A bad path or bad data gives a message in the page, not a blank page.
"""

import logging
import sys
from pathlib import Path
from urllib.parse import parse_qsl, urlencode

import panel as pn
from panel.io.resources import LOCAL_DIST

# Serve the code beside this file: a checkout's own dashboard and ksbcore come before an
# installed copy (``pip install -e`` of another checkout would otherwise win).
_ROOT = str(Path(__file__).resolve().parent.parent)
if sys.path[:1] != [_ROOT]:
    sys.path.insert(0, _ROOT)

from dashboard import data, serverlog, urlstate  # noqa: E402
from dashboard.bound import in_order  # noqa: E402
from dashboard.state import DashboardState  # noqa: E402
from dashboard.text import literal  # noqa: E402
from dashboard.viewer import Dashboard  # noqa: E402
from ksbcore.errors import KsbcoreError  # noqa: E402

log = logging.getLogger(__name__)
TITLE = "ksbcore: RRG weak-lensing diagnostics"

pn.extension("tabulator", sizing_mode="fixed", notifications=False)


# Panel's Fast design links a Google Fonts stylesheet: offline (a cluster node, CI) that is a
# failed request and a console error.  Drop the link; the font falls back to sans-serif.
# (A subclass would not do: Panel resolves the design's files by its class name.)
pn.theme.fast.Fast._resources = {**pn.theme.fast.Fast._resources, "font": {}}


def error_page(message, template):
    """Put a clear message where the dashboard would be.

    ``message`` is Markdown: text from data, paths or exceptions in it must
    have gone through :func:`dashboard.text.literal`."""
    template.main.append(pn.pane.Alert(
        f"### The dashboard cannot start\n{message}\n\nServe the sample data with `panel serve dashboard/app.py`, "
        "or your own data set with `panel serve dashboard/app.py --args --data PATH` (a directory with a "
        "`dataset.toml` manifest; see the README).", alert_type="danger", name="error_alert",
        sizing_mode="stretch_width"))
    return template


def _panel_files_from_this_server():
    """Make Panel point this session's stylesheets at this server.

    Panel resolves a component's stylesheet URLs against the document's
    ``dist_url``, which it sets only when it renders the page; until then it
    uses its CDN.  The first sessions of a server opened at once were built
    before that and asked the CDN for their styles (offline: an unstyled page
    and console errors).  Set it to what Panel's server page sets."""
    doc = pn.state.curdoc
    if doc is not None and doc.session_context is not None:
        rel_path = pn.state.rel_path
        doc._template_variables.setdefault("dist_url", f"{rel_path}/{LOCAL_DIST}" if rel_path else LOCAL_DIST)


def _failure(exc):
    """The Markdown message of a failed start (text from data escaped)."""
    if isinstance(exc, (KsbcoreError, ValueError, OSError)):
        return f"**{literal(exc)}**"
    log.error("dashboard start-up failed", exc_info=exc)  # a bug: the traceback in the server log
    return f"**Unexpected error ({type(exc).__name__}):** {literal(exc)}"


class DatasetPage:
    """The page's data set and its dashboard: a selector in the sidebar when
    the server has several data sets, the selected one's manifest warnings,
    and its :class:`~dashboard.viewer.Dashboard`.

    The data set is kept in the URL (``?dataset=KEY``, :attr:`dashboard.data.Choice.key`)
    beside the controls.  Switching builds the new data set's dashboard from
    the same URL, so every control keeps its value; one the new data set does
    not have (a star field, a chip) goes back to its default, with a note.
    An unknown ``dataset`` in the link shows a note and the first data set.

    Parameters
    ----------
    args : dashboard.data.Arguments
    options : list of dashboard.data.Choice
    location : panel.io.location.Location, optional
        Where the URL state is kept (``pn.state.location`` when served).
    """

    #: Query key of the data set.
    KEY = "dataset"

    def __init__(self, args, options, location=None):
        self.args, self.options, self.location = args, list(options), location
        self._by_key = {c.key: c for c in self.options}
        self.dashboard = None
        #: The message of a data set that could not be shown (Markdown, escaped), or None.
        self.error = None
        self.note = pn.pane.Alert("", alert_type="warning", visible=False, sizing_mode="stretch_width",
                                  name="dataset_note", css_classes=["dataset-note"])
        self.warnings = pn.pane.Alert("", alert_type="warning", visible=False, sizing_mode="stretch_width",
                                      name="dataset_warnings", css_classes=["dataset-warnings"])
        self.holder = pn.Column(sizing_mode="stretch_width", name="dataset_holder")
        self.controls = pn.Column(sizing_mode="stretch_width")
        self.main = pn.Column(self.note, self.warnings, self.holder, sizing_mode="stretch_width")
        key, notes = self._key_from_url()
        self.selector = None
        if len(self.options) > 1:
            self.selector = pn.widgets.Select(
                label="Data set", options={c.label: c.key for c in self.options}, value=key,
                description="The data set shown; switching keeps the other controls.",
                css_classes=["ctl-dataset"], sizing_mode="stretch_width")
            self.selector.param.watch(lambda event: self._switch(event.new), "value")
        self.sidebar = pn.Column(*([self.selector] if self.selector else []), self.controls,
                                 sizing_mode="stretch_width")
        self._show(key, notes)

    @property
    def key(self):
        """The key of the data set on show."""
        return self._key

    def _query(self):
        search = self.location.search if self.location is not None else ""
        return dict(parse_qsl((search or "").lstrip("?"), keep_blank_values=True))

    def _key_from_url(self):
        asked = self._query().get(self.KEY)
        first = self.options[0].key
        if asked is None or asked in self._by_key:
            return asked or first, []
        shown = asked if len(asked) <= urlstate.SHOWN else asked[:urlstate.SHOWN] + "…"
        return first, [f"{self.KEY}={shown}: not one of the data sets served "
                       f"({', '.join(self._by_key)}); {first} is shown instead"]

    def _write_query(self, query):
        if self.location is not None:
            self.location.search = "?" + urlencode(query)

    def _show(self, key, notes=(), carry=None):
        """Show the data set ``key``: its pipeline, warnings and dashboard, built
        from the URL (with ``carry``'s data-set specific values checked first)."""
        self._key = key
        choice = self._by_key[key]
        notes = list(notes)
        self.dashboard, self.error = None, None
        try:
            query = self._query()
            if len(self.options) > 1:
                query[self.KEY] = key
                self._write_query(query)  # first: a data set that cannot be read is named in the URL too
            pipeline = data.get_pipeline(choice.path, self.args)
            if carry is not None:
                notes += _drop_what_does_not_fit(query, pipeline.dataset, choice.key)
                self._write_query(query)
            dashboard = Dashboard(pipeline, location=self.location)
            controls = dashboard.controls()
            lines = data.warnings_of(pipeline)
        except Exception as exc:  # noqa: BLE001 - any failure is a message in the page (_failure)
            self.error = _failure(exc)
            self.holder.objects = [pn.pane.Alert(f"### This data set cannot be shown\n{self.error}",
                                                 alert_type="danger", name="error_alert",
                                                 sizing_mode="stretch_width")]
            self.controls.objects = []
            self.warnings.visible = False
        else:
            self.dashboard = dashboard
            self.holder.objects = [dashboard]
            self.controls.objects = [controls]
            self.warnings.object = ("**This data set's manifest (dataset.toml) has problems that change "
                                    "results:**\n" + "\n".join(f"- {literal(line)}" for line in lines))
            self.warnings.visible = bool(lines)
        self.note.object = "; ".join(literal(n) for n in notes) + "." if notes else ""
        self.note.visible = bool(notes)

    def _switch(self, key):
        if key == self._key:
            return
        doc = pn.state.curdoc
        if doc is None or doc.session_context is None:
            self._show(key, carry=True)
            return
        # show the indicator first; build the new data set's dashboard on the next tick
        self.main.loading = True

        def finish():
            try:
                with in_order():
                    self._show(key, carry=True)
            finally:
                self.main.loading = False
        pn.state.execute(finish, schedule=True)


def _drop_what_does_not_fit(query, dataset, key):
    """Remove from ``query`` the controls whose value the data set does not
    have (a star field, chips, a model-PSF focus): they take the data set's
    defaults.  Returns the notes of those the user had changed."""
    state = DashboardState.for_dataset(dataset)
    _, refused, _ = urlstate.parse(state, query, ["star_field", "chips"])
    notes = []
    for note in refused:
        p = state.param[note.name]
        if query.pop(note.name) != urlstate.serialize(p, p.default):
            notes.append(f"{note.name}={note.given} is not in data set {key} ({note.reason}); "
                         f"{urlstate.serialize(p, getattr(state, note.name))} is used instead")
    query.pop("focus", None)  # the model-PSF focus labels are the data set's own: its first is shown
    return notes


def build_page(argv=None, location=None):
    """The page: a FastListTemplate with the data set (a selector when the
    server has several) and the controls in the sidebar and the views in the
    main area, or an error message.

    Parameters
    ----------
    argv : sequence of str, optional
        ``sys.argv`` under ``panel serve`` (reads ``--data PATH``, repeated,
        ``--scheduler ADDRESS``, ``--workers N``; :func:`dashboard.data.arguments`).
    location : panel.io.location.Location, optional
        Where the controls are kept (``pn.state.location`` when served).
    """
    argv = sys.argv if argv is None else argv
    _panel_files_from_this_server()
    template = pn.template.FastListTemplate(title=TITLE, sidebar_width=330, main_max_width="1500px",
                                            accent_base_color="#0072B2", header_background="#0072B2",
                                            font="sans-serif")
    try:
        args = data.arguments(argv)
        page = DatasetPage(args, data.choices(args.data), location=location)
    except Exception as exc:  # noqa: BLE001 - a message in the page (_failure)
        return error_page(_failure(exc), template)
    if page.error is not None and page.selector is None:
        return error_page(page.error, template)  # nothing else to show
    template.sidebar.append(page.sidebar)
    template.main.append(page.main)
    template.page = page  # for tests and benchmarks
    template.dashboard = page.dashboard  # the first data set's (tests and benchmarks)
    return template


if pn.state.served:
    serverlog.install()
    # the server's own news (the warm-up's timing) in its log, whatever the root logger's level
    logging.getLogger("dashboard").setLevel(logging.INFO)
    # One freeze around the page's construction: otherwise Bokeh re-walks the whole document's
    # model graph each time Panel adds a root or a JavaScript link to it (about 20 times a page,
    # a third of a session's start-up), which is what many sessions opened at once wait on.
    with pn.state.curdoc.models.freeze():
        build_page(sys.argv, location=pn.state.location).servable(title=TITLE)
