"""The dashboard Viewer: controls -> cached pipeline -> views, updated in place.

:class:`Dashboard` owns one :class:`~dashboard.state.DashboardState` (the
controls, kept in the URL) and the current result, a
:class:`dashboard.views.LazyResult`: a view of the pipeline whose pieces (stars,
PSF model, galaxies, tab:stats, ...) are computed only when a tab on show asks
for them, each cached by the pipeline on the few parameters it depends on.

Plots are ``hv.DynamicMap`` objects bound to a per-tab :class:`Feed` (a copy
of the result's pieces and of the controls).  Only the feed of the tab on
show follows changes, and only with the values that changed, so a control
change redraws the plots it affects on the tab in view and nothing else; the
existing Bokeh figures get new data (zoom survives).  A tab's content is
built the first time it is shown, by its module in the registry
:mod:`dashboard.tabs` (``TAB.build(context)``); the Dashboard itself keeps the
state, the feeds, the recomputation and the spinner.

Indicators: a change of a slow control (one that re-measures or re-fits,
:data:`dashboard.state.EXPENSIVE`, and the validity simulation's PSF) shows
a spinner (pinned to the window corner) at once, in the browser, and the
server clears it when the plots are updated; an expensive change also greys
the page, recomputing on the next tick of the server's event loop.  Cheap
changes update the page in ~0.25 s without either.  Problems (a fit that cannot be made,
a bad setting) are shown in the page as an alert; the previous plots stay.
"""

import logging
import time
import weakref

import panel as pn
import param

from ksbcore.errors import KsbcoreError

from . import controls, data, export, memory, presentation, tabs, views, warmup
from .bound import in_order
from .feed import Feed, same as _same
from .state import EXPENSIVE, PIPELINE_PARAMETERS, VIEWS, DashboardState
from .tabs.helpers import HIDDEN_TAB_BAR, WRAP_TAB_BAR
from .text import literal

log = logging.getLogger(__name__)


class Dashboard(pn.viewable.Viewer):
    """Every figure and the table of RRG (2000), live, on one data set.

    Parameters
    ----------
    pipeline : ksbcore.pipeline.Pipeline
        Shared by every session of the process (:func:`dashboard.data.get_pipeline`).
    location : panel.io.location.Location, optional
        ``pn.state.location``: the controls are kept in its query string.

    Raises
    ------
    ksbcore.errors.KsbcoreError
        The first run fails (bad data): there is nothing to show.
    """

    result = param.Parameter(default=None, doc="The ksbcore.pipeline.Result of the current controls.")
    message = param.String(default="", doc="The last problem, shown as an alert ('' for none).")
    inspect = param.Parameter(default=None, doc="(star field, selected rows) from a star whisker plot.")
    busy = param.Boolean(default=False, doc="True while an expensive change recomputes.")

    def __init__(self, pipeline, *, location=None, **params):
        super().__init__(**params)
        # the page's main column, filled on first view; expensive changes mark it as loading
        self._layout = pn.Column(sizing_mode="stretch_width", name="dashboard", stylesheets=[presentation.STYLESHEET])
        # the indicator of quick changes: empty, pinned to the window's top right corner
        self._spinner = pn.pane.HTML("", width=36, height=36, margin=0, css_classes=["busy-spinner"],
                                     styles={"position": "fixed", "top": "64px", "right": "24px", "z-index": "1000"})
        self.pipeline = pipeline
        self.dataset = pipeline.dataset
        self.state = DashboardState.for_dataset(self.dataset)
        #: What the page's URL asked for that could not be used as given (shown in the page).
        self.url_notes = []
        sync = self.state.url_sync(location) if location is not None else None
        if sync is not None:
            values, notes, pending = sync.read()
            before = {n: getattr(self.state, n) for n in values}
            self.url_notes += notes + self.state.apply(values, sync)
        #: per-result memo of the tabs' view data (:meth:`dashboard.tabs.Context.memo`)
        self.memo = {}
        self._contexts = {}
        #: (changed parameter names, seconds) of each recomputation, newest last
        self.timings = []
        try:
            self.result = self._first_result()
        except KsbcoreError as exc:
            linked = [n for n in before if n in PIPELINE_PARAMETERS] if sync is not None else []
            if not linked:
                raise  # bad data: nothing to show
            # the link's settings together are what the pipeline refuses: the defaults instead
            given = ", ".join(f"{n}={sync.query[n]}" for n in linked)
            self.state.param.update(**{n: before[n] for n in linked})
            self.url_notes.append(f"the link's settings {given} cannot be used together ({exc}); "
                                  "the defaults are used instead")
            self.result = self._first_result()  # raises on bad data: nothing to show
        self.state.set_focus_labels(self.result.model_psf_by_focus)
        if sync is not None:
            values, notes, _ = sync.read(pending)  # choices known only now (e.g. the model-PSF focus)
            self.url_notes += notes + self.state.apply(values, sync)
            sync.start()
        self.feeds = {view: Feed() for view in VIEWS}
        # only the tab on show is fed (and its pieces computed); another catches up when shown,
        # before its content is first built
        self._sync_feed(self.state.view)
        self.state.param.watch(self._on_pipeline_change, list(PIPELINE_PARAMETERS))
        display = [n for n in self.state.param if n not in PIPELINE_PARAMETERS and n != "name"]
        self.state.param.watch(self._on_display_change, display)
        self.param.watch(lambda event: self.memo.clear(), "result")
        #: tab name -> the column its content is built into (:meth:`_build`, on first view)
        self._holders = {}
        #: tab name -> its figures' and tables' export bars (dashboard.export), once built
        self.export_bars = {}
        self._filled = weakref.WeakSet()  # the columns fill_later has filled
        self.param.watch(lambda event: self._refresh_exports(), "result")
        self.param.watch(lambda event: self._sync_feed(), "inspect")
        self.state.param.watch(lambda event: self._show_presentation(), "presentation")

    def _first_result(self):
        result = views.LazyResult(self.pipeline, self.state.to_params())
        self._pieces(result, self.state.view)
        return result

    def _sync_feed(self, view=None):
        """Copy the result and controls to the tab on show (changed values only)."""
        view = view or self.state.view
        feed = self.feeds[view]
        try:
            pieces = self._pieces(self.result, view)
        except KsbcoreError as exc:  # e.g. a fit order too high for the stars of a chip
            self.message = str(exc)
            pieces = {}
        values = {"result": self.result, "inspect": self.inspect, **pieces,
                  **{n: getattr(self.state, n) for n in self.state.param if n != "name"}}
        changed = {k: v for k, v in values.items() if not _same(getattr(feed, k), v)}
        if changed:
            # No doc.models.freeze() here: inside a freeze a model taken out of the page by one
            # update is still the document's, so a later update's change to it is sent, by
            # reference, to a browser that has dropped it ("reference ... isn't known" in the
            # console, 1 in 2 runs of the browser suite under load).  Unfrozen, Bokeh walks the
            # model graph only when an update changes it; the figures update their data in place.
            with in_order():
                feed.param.update(**changed)

    def _on_display_change(self, *events):
        self._sync_feed()
        if any(e.name in controls.SPINNER_CONTROLS for e in events):
            self._clear_spinner()

    @staticmethod
    def _pieces(result, view):
        """The result pieces ``view`` shows, computed now (errors surface here)."""
        return {n: getattr(result, attribute) for n, attribute in tabs.pieces_of(view).items()}

    def _clear_spinner(self):
        """Clear the indicator the browser showed (see :meth:`_busy_link`): the
        server's own value is False already, so set and unset it; the two
        changes reach the page as one."""
        if self._layout.objects:
            self._spinner.loading = True
            self._spinner.loading = False

    # -- recomputation ----------------------------------------------------------

    def _recompute(self, names=()):
        start = time.perf_counter()
        try:
            result = views.LazyResult(self.pipeline, self.state.to_params())
            self._pieces(result, self.state.view)
        except KsbcoreError as exc:
            self.message = str(exc)
        except Exception as exc:  # a bug must not blank the page: say it, log it
            log.exception("recomputation failed")
            self.message = f"unexpected error ({type(exc).__name__}): {exc}"
        else:
            self.message = ""
            self.result = result
        self._sync_feed()
        self.timings.append((tuple(names), time.perf_counter() - start))
        memory.request_trim()  # the replaced result's arrays: back to the system

    def _on_pipeline_change(self, *events):
        names = tuple(e.name for e in events)
        doc = pn.state.curdoc
        if not any(n in EXPENSIVE for n in names) or doc is None or doc.session_context is None:
            self._recompute(names)
            return
        # Show the indicator first: the change is sent when this callback returns,
        # and the work runs on the next tick of the event loop.
        self.busy = True
        self._layout.loading = True

        def finish():
            try:
                with in_order():
                    self._recompute(names)
            finally:
                self.busy = False
                self._layout.loading = False
                self._clear_spinner()
        pn.state.execute(finish, schedule=True)

    # -- sidebar and tab contexts --------------------------------------------------

    def busy_link(self, widget, name):
        """``widget`` showing the spinner at once if ``name`` is a slow control
        (:func:`dashboard.controls.busy_link`)."""
        return controls.busy_link(widget, name, self._spinner)

    def controls(self):
        """The sidebar (:func:`dashboard.controls.sidebar`)."""
        return controls.sidebar(self.state, self._spinner)

    def context(self, view):
        """The :class:`dashboard.tabs.Context` tab ``view`` is built with (one per tab)."""
        if view not in self._contexts:
            self._contexts[view] = tabs.Context(self, view)
        return self._contexts[view]

    def _header(self):
        items = []
        if self.dataset.simulated:
            items.append(pn.pane.Alert(
                f"**Simulated data.** *{literal(self.dataset.name)}* was made by ksbcore's own simulator from published "
                f"{literal(self.pipeline.instrument.name)} facts; it is not archival data. Its input shear is "
                "known, so the results can be checked against it.", alert_type="warning", sizing_mode="stretch_width", name="simulated_note"))
        if self.url_notes:
            items.append(pn.pane.Alert(
                "**Not all of the link's settings could be used:** "
                + "; ".join(literal(note) for note in self.url_notes) + ".",
                alert_type="warning", sizing_mode="stretch_width", name="url_note", css_classes=["url-note"]))
        items.append(pn.pane.Alert(pn.bind(literal, self.param.message), alert_type="danger", sizing_mode="stretch_width",
                                   visible=self.param.message.rx.bool(), name="error_alert"))
        return items

    def _show_presentation(self, views=None):
        """Large type on the page or back to normal (:mod:`dashboard.presentation`), on the
        tabs built so far (or on ``views``); a tab built later gets it when it is built."""
        large = self.state.presentation
        doc = pn.state.curdoc
        presentation.set_document(doc, large)
        with in_order():
            self._layout.css_classes = [presentation.CSS_CLASS] if large else []
            for view in views or VIEWS:
                holder = self._holders.get(view)
                if holder is not None and holder.objects:
                    presentation.style_models([model for model, _ in list(holder._models.values())], large)

    def _ensure_built(self, view, defer=True):
        """Build a tab's content the first time it is shown (a session pays only
        for what it opens).  On a server the tab first shows the loading
        indicator and builds on the next tick (first plots take a second or more)."""
        holder = self._holders[view]
        if holder.objects:
            return

        def build():
            try:
                context = self.context(view)
                content = self.exported(view, tabs.get(view).build(context))
                with in_order():
                    holder.objects = [content]
                    if self.state.presentation:
                        self._show_presentation([view])
                    # once drawn, the figures' names are known: now in a page already shown, else when it loads
                    self._refresh_exports(view)
                if doc is not None and doc.session_context is not None and not self._layout.objects:
                    pn.state.onload(lambda: self._refresh_exports(view))
            finally:
                holder.loading = False
        doc = pn.state.curdoc
        if defer and doc is not None and doc.session_context is not None:
            holder.loading = True
            pn.state.execute(build, schedule=True)
        else:
            build()

    def exported(self, view, content):
        """``content`` (of tab ``view``) with the PNG / SVG / ECSV buttons under each of its figures
        and tables (:func:`dashboard.export.attach`), whose file names follow the controls: every
        figure and table of every tab gets them here, once."""
        bars = export.attach(content, self.context(view), warnings=lambda: data.warnings_of(self.pipeline))
        self.export_bars.setdefault(view, []).extend(bars)
        return content

    def fill_later(self, view, holder, make):
        """Put ``make()`` (a view of tab ``view``, with its export buttons) into the placeholder
        column ``holder``, the first time only (:meth:`dashboard.tabs.Context.later`)."""
        if holder in self._filled:
            return
        self._filled.add(holder)
        content = self.exported(view, pn.Column(make(), margin=0))
        with in_order():
            holder.objects = [content]
            self._refresh_exports(view)  # its figures exist now if the column is on show

    def _refresh_exports(self, view=None):
        """Bring the export file names up to date with the result (of one tab, or all)."""
        with in_order():
            for name, bars in self.export_bars.items():
                if view is None or name == view:
                    for bar in bars:
                        bar.refresh()

    def _build(self):
        self._holders = {v: pn.Column(sizing_mode="stretch_width", min_height=400, name=f"tab_{v}") for v in VIEWS}
        self._ensure_built(self.state.view, defer=False)
        active = VIEWS.index(self.state.view)
        # The tab bar and the tab on show are two models.  A dynamic Tabs sends its `tabs` anew at
        # every switch (the shown content in, the hidden one out), and BokehJS then rebuilds the
        # header elements: a click pressed on the old element and released on the new one was lost
        # (tests/test_dashboard_layout.py).  So the bar's own tabs are empty and never change, and
        # the content is a dynamic Tabs of its own with its header hidden.
        bar = pn.Tabs(*[(tabs.get(v).title, pn.Spacer(height=0, margin=0)) for v in VIEWS],
                      sizing_mode="stretch_width", name="views", active=active, stylesheets=[WRAP_TAB_BAR])
        shown = pn.Tabs(*[("", self._holders[v]) for v in VIEWS], dynamic=True, sizing_mode="stretch_width",
                        name="view_content", active=active, margin=0, stylesheets=[HIDDEN_TAB_BAR])
        bar.param.watch(lambda event: setattr(self.state, "view", VIEWS[event.new]), "active")
        self.state.param.watch(lambda event: self._ensure_built(event.new), "view")

        def show(event):
            bar.active = shown.active = VIEWS.index(event.new)
        self.state.param.watch(show, "view")
        self.tabs = bar
        return [self._spinner, *self._header(), bar, shown]

    def __panel__(self):
        if not self._layout.objects:
            self._layout.objects = self._build()
            doc = pn.state.curdoc
            served = doc is not None and doc.session_context is not None
            if self.state.presentation:  # asked for by the link: once the page's figures exist
                self._layout.css_classes = [presentation.CSS_CLASS]
                if served:
                    pn.state.onload(self._show_presentation)
            if served:  # every tab's data for the defaults, once per data set, after this page is drawn
                pn.state.onload(lambda: warmup.start(self.pipeline, DashboardState.for_dataset(self.dataset)))
        return self._layout
