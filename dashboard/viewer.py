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
built the first time it is shown.

Indicators: a change of a slow control (one that re-measures or re-fits,
:data:`dashboard.state.EXPENSIVE`, and the validity simulation's PSF) shows
a spinner (pinned to the window corner) at once, in the browser, and the
server clears it when the plots are updated; an expensive change also greys
the page, recomputing on the next tick of the server's event loop.  Cheap
changes update the page in ~0.25 s without either.  Problems (a fit that cannot be made,
a bad setting) are shown in the page as an alert; the previous plots stay.
"""

import contextlib
import dataclasses
import logging
import time

import holoviews as hv
import numpy as np
import panel as pn
import param

from ksbcore.errors import KsbcoreError
from ksbcore.shapes import rotate_spinor

from . import empty, plots, views
from .text import literal
from .feed import PIECES, TAB_PIECES, Feed, same as _same
from .state import EXPENSIVE, PIPELINE_PARAMETERS, VIEWS, DashboardState

log = logging.getLogger(__name__)

VIEW_TITLES = {
    "distortion": "Camera distortion", "psf": "PSF", "psf_qa": "PSF fit QA", "profiles": "Profiles (fig:inst)",
    "galaxies": "Galaxies vs model", "corrections": "Corrections", "table": "Table (tab:stats)",
    "validity": "Validity (fig:errors)", "shear": "Recovered shear", "teaching": "Teaching",
}
ORDER_SCAN = range(0, 8)  # PSF fit orders of the residual-vs-order view
# |e| of the scale key: PSF whiskers and their residuals (star - model: same scale, so comparable), and
# the camera distortion (ten times smaller)
KEY_PSF, KEY_SMALL = 0.1, 0.01


#: Controls whose change shows the loading spinner at once (see Dashboard._busy_link):
#: those that re-measure or re-fit, and the validity simulation's PSF.
_SPINNER_CONTROLS = (*EXPENSIVE, "validity_psf")
_SHOW_LOADING_JS = f"""
const extra = ['pn-loading', 'pn-{pn.config.loading_spinner}'];
target.css_classes = [...target.css_classes.filter((c) => !extra.includes(c)), ...extra];
"""


def _dmap(function, **references):
    """A DynamicMap of ``function`` bound to parameters (updates in place)."""
    return hv.DynamicMap(pn.bind(function, **references))


#: Width of a message in a whisker plot's place (its frame and axes), screen px.
_WHISKER_WIDTH = plots.MOSAIC_FRAME + 110


def _no_chip(plot, feed):
    """``plot``, or a message in its place while no chip is ticked."""
    return empty.instead(plot, empty.no_chip, width=_WHISKER_WIDTH, chips=feed.param.chips)


def _markdown(text, **kwargs):
    return pn.pane.Markdown(text, sizing_mode="stretch_width", **kwargs)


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
        self._layout = pn.Column(sizing_mode="stretch_width", name="dashboard")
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
        self._memo = {}
        self._whatif = {}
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
        self.state.set_focus_labels(self.result.model_psf)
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
        self.param.watch(lambda event: self._memo.clear(), "result")
        self.param.watch(lambda event: self._sync_feed(), "inspect")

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
            # One freeze around every plot's update: Bokeh re-walks the whole document's
            # model graph when the outermost freeze ends, once instead of once per plot.
            doc = pn.state.curdoc
            with doc.models.freeze() if doc is not None else contextlib.nullcontext():
                feed.param.update(**changed)

    def _on_display_change(self, *events):
        self._sync_feed()
        if any(e.name in _SPINNER_CONTROLS for e in events):
            self._clear_spinner()

    @staticmethod
    def _pieces(result, view):
        """The result pieces ``view`` shows, computed now (errors surface here)."""
        return {n: getattr(result, PIECES[n]) for n in TAB_PIECES[view]}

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
                self._recompute(names)
            finally:
                self.busy = False
                self._layout.loading = False
                self._clear_spinner()
        pn.state.execute(finish, schedule=True)

    # -- data for views (pure functions of the result and settings, see dashboard.views) --

    def _cached(self, key, make):
        """Per-result memo (cleared when the result changes)."""
        if key not in self._memo:
            self._memo[key] = make()
        return self._memo[key]

    def inst_curves(self, bins, chips):
        return self._cached(("inst", bins, tuple(chips)),
                            lambda: views.inst_curves(self.result, bins=bins, chips=chips))

    def galaxy_curves(self, sample, bins, chips, small_range, large_min_figures, e_max):
        key = ("galaxies", sample, bins, tuple(chips), tuple(small_range), large_min_figures, e_max)
        return self._cached(key, lambda: views.galaxy_curves(
            self.result, sample, bins=bins, chips=chips, small_range=tuple(small_range),
            large_min=large_min_figures, e_max=e_max))

    def correction_curves(self, sample, bins, chips, small_range, large_min_figures, e_max, stages):
        # every stage is computed once per setting; showing or hiding stages only picks among them
        key = ("corrections", sample, bins, tuple(chips), tuple(small_range), large_min_figures, e_max)
        every = self._cached(key, lambda: views.correction_curves(
            self.result, sample, bins=bins, chips=chips, small_range=tuple(small_range),
            large_min=large_min_figures, e_max=e_max, stages=list(views.STAGE_SUFFIX)))
        shown = [s for s in views.STAGE_SUFFIX if s in stages]
        return [{**curve, "table": curve["table"] if stage in shown else None,
                 "errors": stage == "d,a,i" or (bool(shown) and stage == shown[-1])}
                for stage, curve in zip(views.STAGE_SUFFIX, every)]

    def residuals(self, psf_model):
        return views.cached_residuals(psf_model)

    def order_scan(self):
        params = self.result.params

        def fit(order):
            return self.pipeline.psf_model(dataclasses.replace(params, fit_order=int(order)))
        # kept across results: it depends on the PSF parameters only, not on the fit order
        return views.cached_order_scan(dataclasses.replace(params, fit_order=0, e_max=1.0, radial_bins=1,
                                                           small_range=(0.0, 1.0), large_min=0.0), fit, ORDER_SCAN)

    def validity(self, psf_model, kind, omega_star, method, omega_min=None):
        if kind == "optics" and not views.optics_available():
            kind = "gaussian"
        return views.validity_table(kind, omega_star=omega_star,
                                    omega_min=self.state.omega_min if omega_min is None else omega_min, method=method,
                                    psf_model=psf_model)

    def what_if(self, d, e1, e2, g, pe1, pe2, gamma1, gamma2, camera, omega_star, method):
        from ksbcore import wfpc2
        from ksbcore.whatif import what_if

        key = ("whatif", d, e1, e2, g, pe1, pe2, gamma1, gamma2, camera, omega_star, method)
        if key not in self._whatif:
            phi = wfpc2.distortion_matrix(2, [100.0], [100.0])[0] if camera else None
            self._whatif.clear()  # one entry: the image and the stage table share it
            self._whatif[key] = what_if(d, (e1, e2), g, (pe1, pe2), (gamma1, gamma2), phi=phi,
                                        omega_star=omega_star, method=method)
        return self._whatif[key]

    # -- plots ----------------------------------------------------------------------

    def _profile_pair(self, curves_of, title, name, **refs):
        """Two profile figures (<e1r>, <e2r>) of the same curves, side by side,
        redrawn in place when a bound value changes.  ``title`` is a string or
        a callable of the bound values."""
        figures = [plots.ProfileFigure(c, f"{name}_{c}") for c in ("e1r", "e2r")]

        def draw(**values):
            curves = curves_of(**values)
            heading = title(**values) if callable(title) else title
            for fig in figures:
                fig.update(curves, f"{heading}: <{fig.component}>")
        draw(**{k: getattr(ref.owner, ref.name) for k, ref in refs.items()})
        pn.bind(draw, watch=True, **refs)
        return [pn.pane.Bokeh(fig.figure) for fig in figures]

    @staticmethod
    def _refs(feed, *names):
        return {n: feed.param[n] for n in names}

    def _star_whiskers(self, feed, field, index):
        figure = {0: "fig:m4ellipt", 1: "fig:ngc6572"}.get(index, "stars")

        def draw(stars, whisker_scale, chips):
            table = stars.get(field)
            if table is not None:  # whiskers of the stars the PSF model uses, as the paper's figures
                table = table[views.good_stars(table)]
            return plots.whiskers(table, scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, chips=chips,
                                  title="", name=f"stars_{index}", color=plots.PALETTE[index % 2])

        def points(stars, chips):  # every star, rejected ones too, can be selected
            return plots.star_points(stars.get(field), chips)
        whiskers = _dmap(draw, **self._refs(feed, "stars", "whisker_scale", "chips"))
        markers = _dmap(points, **self._refs(feed, "stars", "chips"))
        selection = hv.streams.Selection1D(source=markers)
        selection.param.watch(lambda event: self._on_select(field, event.new), "index")
        # the overlay of the two DynamicMaps takes its plot options here (its own win over the layers')
        return _no_chip((whiskers * markers).opts(hv.opts.Overlay(
            hooks=[plots.named(f"stars_{index}")], frame_width=plots.MOSAIC_FRAME, frame_height=plots.MOSAIC_FRAME,
            show_legend=False, xlim=(-900, 900), ylim=(-900, 900), xlabel="mosaic X (WF px)",
            ylabel="mosaic Y (WF px)", title=f"{figure}: stars {field} (raw, weighted with ω*; grey: all stars)")),
            feed)

    def _on_select(self, field, index):
        table = self.result.stars.get(field)
        if table is None:
            return
        on_chips = np.flatnonzero(np.isin(np.asarray(table["chip"]), list(self.state.chips)))
        rows = [int(on_chips[i]) for i in index if 0 <= i < on_chips.size]
        self.inspect = (field, rows)

    def _stamps(self, inspect):
        if not inspect or not inspect[1]:
            return plots.stamp_strip([], title="Select stars (tap or box select) on a star whisker plot",
                                     name="stamps")
        field, rows = inspect
        images = self._field_images(field)
        return plots.stamp_strip(views.stamps(images, self.result.stars[field], rows[:8]),
                                 title=f"{field}: {len(rows)} star(s) selected (first 8 shown)", name="stamps")

    def _field_images(self, field):
        inputs = getattr(self.pipeline, "_field_inputs", None)  # the pipeline's cached images, not a copy
        if inputs is not None:
            return inputs(field)[0]
        return self.dataset.field(field).read_images()

    def _selection_frame(self, inspect, stars, psf_model):
        import pandas as pd

        if not inspect or not inspect[1] or inspect[0] not in stars:
            return pd.DataFrame({"row": []})
        field, rows = inspect
        table = stars[field]
        there = psf_model.evaluate(np.asarray(table["chip"])[rows], np.asarray(table["x"])[rows],
                                   np.asarray(table["y"])[rows])
        return views.selection_table(table, rows, there)

    # -- tabs -----------------------------------------------------------------------

    def _tab_distortion(self):
        f = self.feeds["distortion"]

        def draw(distortion_grid, whisker_scale, chips, distortion_solution):
            return plots.whiskers(distortion_grid, scale=whisker_scale / KEY_SMALL, key_e=KEY_SMALL, chips=chips,
                                  title=f"fig:wf_shear: camera distortion e^φ = 2γ ({distortion_solution})",
                                  name="wf_shear", color="#000000")
        text = ("The ellipticity the WFPC2 camera distortion gives an intrinsically round source "
                "(eq:epsilon_phi). Chips WF2, WF3, WF4 are upper left, lower left and lower right (PC1, not "
                "shown, would be upper right). Whiskers are spin 2: angle atan2(e2, e1)/2, length ∝ |e|.")
        plot = _dmap(draw, **self._refs(f, "distortion_grid", "whisker_scale", "chips"),
                     distortion_solution=f.param.distortion)
        return pn.Column(_markdown(text), empty.instead(
            plot, lambda chips, distortion: empty.first(empty.no_distortion(distortion), empty.no_chip(chips)),
            width=_WHISKER_WIDTH, **self._refs(f, "chips", "distortion")))

    def _tab_psf(self):
        f = self.feeds["psf"]
        fields = [spec.name for spec in self.dataset.of_kind("stars")]
        stars = [self._star_whiskers(f, field, i) for i, field in enumerate(fields)]

        def fitted(psf_grid, whisker_scale, chips, fit_order):
            return plots.whiskers(psf_grid, scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, chips=chips,
                                  title=f"fig:m4sm: fitted PSF ({'+'.join(self.result.params.star_fields)}, "
                                        f"order {fit_order}; weight- and camera-corrected)",
                                  name="psf_fit", color=plots.PALETTE[2])

        def model(model_psf, focus, whisker_scale, chips):
            return plots.whiskers(model_psf.get(focus), scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, chips=chips,
                                  title=f"fig:tt: model PSF at focus {focus} (with camera distortion)",
                                  name="model_psf", color=plots.PALETTE[3])
        stamps = _dmap(self._stamps, inspect=f.param.inspect)
        table = pn.widgets.Tabulator(pn.bind(self._selection_frame, f.param.inspect, f.param.stars,
                                             f.param.psf_model),
                                     disabled=True, show_index=False, height=200, sizing_mode="stretch_width")
        return pn.Column(
            _markdown("Star ellipticities (raw, weighted with ω*), the PSF model fitted to the selected stars "
                      "and the model PSF per focus. **Tap or box-select stars** on a star plot to see their "
                      "stamps, moments and the fitted PSF there."),
            # the stamps sit inside the FlexBox: a figure after a FlexBox leaves the FlexBox's
            # figures unpainted (Panel 1.9 / Bokeh 3.9)
            pn.FlexBox(*stars, _no_chip(_dmap(fitted, **self._refs(f, "psf_grid", "whisker_scale", "chips",
                                                                  "fit_order")), f),
                       empty.instead(
                           pn.Column(pn.widgets.Select.from_param(self.state.param.focus, width=200),
                                     _dmap(model, **self._refs(f, "model_psf", "focus", "whisker_scale", "chips"))),
                           lambda model_psf, chips: empty.first(empty.no_model_psf(model_psf), empty.no_chip(chips)),
                           width=_WHISKER_WIDTH, **self._refs(f, "model_psf", "chips")),
                       stamps, sizing_mode="stretch_width"),
            table)

    def _tab_psf_qa(self):
        f = self.feeds["psf_qa"]

        def residual_whiskers(which, name, title, color):
            def draw(psf_model, whisker_scale, chips):
                return plots.whiskers(self.residuals(psf_model)[which], e1="de1", e2="de2", chips=chips,
                                      scale=whisker_scale / KEY_PSF, key_e=KEY_PSF, name=name, color=color,
                                      title=title, tooltips=plots.RESIDUAL_TOOLTIPS)
            return _no_chip(_dmap(draw, **self._refs(f, "psf_model", "whisker_scale", "chips")), f)

        def against_mag(psf_model):
            held = self.residuals(psf_model)[1]
            mag = held["mag"] if "mag" in held.colnames else np.full(len(held), np.nan)
            return plots.residual_scatter(mag, held["de1"], held["de2"], xlabel="magnitude (catalogue mag)",
                                          title="Held-out residuals against magnitude", name="residual_mag")

        def against_order(psf_model):
            return plots.order_curve(self.order_scan(), title="Residuals against PSF fit order",
                                     name="residual_order")
        return pn.Column(
            _markdown("Quality of the PSF fit: star minus model ellipticity for the stars in the fit and for "
                      "stars held out of it (5-fold cross-validation), against magnitude and fit order."),
            pn.FlexBox(residual_whiskers(0, "residual_fit", "Residuals star - model, fitted stars", plots.PALETTE[1]),
                       residual_whiskers(1, "residual_heldout", "Residuals star - model, held out (5-fold)",
                                         plots.PALETTE[4]),
                       _dmap(against_mag, psf_model=f.param.psf_model),
                       _dmap(against_order, psf_model=f.param.psf_model), sizing_mode="stretch_width"))

    def _tab_profiles(self):
        f = self.feeds["profiles"]

        def curves(stars, model_psf, distortion_grid, radial_bins, chips):
            return self.inst_curves(radial_bins, chips)
        return pn.Column(
            _markdown("Rotated ellipticity about each chip centre (e1r > 0 radial, < 0 tangential; e2r > 0 "
                      "anti-clockwise swirl), averaged over the chips: star fields (solid), model PSF per focus "
                      "(dashed), camera distortion (dot-dash). Error bars: standard error of the mean per bin."),
            empty.instead(pn.FlexBox(*self._profile_pair(curves, "fig:inst", "inst",
                                                         **self._refs(f, "stars", "model_psf", "distortion_grid",
                                                                      "radial_bins", "chips")),
                                     sizing_mode="stretch_width"), empty.no_chip, chips=f.param.chips))

    _SUBSAMPLE = ("galaxies", "radial_bins", "chips", "small_range", "large_min_figures", "e_max")

    def _subsample_selector(self):
        return pn.widgets.RadioButtonGroup.from_param(
            self.state.param.subsample, button_type="primary", button_style="outline", css_classes=["ctl-subsample"])

    def _tab_galaxies(self):
        f = self.feeds["galaxies"]

        def curves(galaxies, radial_bins, chips, small_range, large_min_figures, e_max, subsample):
            return self.galaxy_curves(subsample, radial_bins, chips, small_range, large_min_figures, e_max)

        def title(subsample, **values):
            return f"fig:er_{subsample}: {subsample} galaxies (raw)"
        return pn.Column(_markdown(
            "Raw galaxy profiles per size subsample (small: d' in the small range; large: d' above the figures' "
            "bound), with the combined stars (the d → 0 limit), the camera distortion (d → ∞) and the "
            "simplified model eq:comb for the same galaxies."), self._subsample_selector(),
            empty.instead(pn.FlexBox(*self._profile_pair(curves, title, "er",
                                                         **self._refs(f, *self._SUBSAMPLE, "subsample")),
                                     sizing_mode="stretch_width"), empty.no_chip, chips=f.param.chips))

    def _tab_corrections(self):
        f = self.feeds["corrections"]

        def curves(galaxies, radial_bins, chips, small_range, large_min_figures, e_max, stages, subsample):
            return self.correction_curves(subsample, radial_bins, chips, small_range, large_min_figures, e_max,
                                          stages)

        def title(subsample, **values):
            return f"fig:correction_{subsample}: {subsample} galaxies"
        return pn.Column(_markdown(
            "Galaxy profiles at each correction stage (d: camera distortion, a: PSF anisotropy, i: isotropic "
            "PSF). Error bars on the last stage shown; the others are similar."), self._subsample_selector(),
            empty.instead(pn.FlexBox(*self._profile_pair(curves, title, "corr",
                                                         **self._refs(f, *self._SUBSAMPLE, "stages", "subsample")),
                                     sizing_mode="stretch_width"),
                          lambda chips, stages: empty.first(empty.no_chip(chips), empty.no_stage(stages)),
                          **self._refs(f, "chips", "stages")))

    def _tab_table(self):
        f = self.feeds["table"]
        table = pn.widgets.Tabulator(pn.bind(views.stats_frame, f.param.stats), disabled=True, show_index=False,
                                     sizing_mode="stretch_width", name="stats_table")
        ecsv = pn.widgets.FileDownload(callback=lambda: _text_io(views.stats_ecsv(self.result.stats)),
                                       filename="stats.ecsv", label="Download ECSV", button_type="primary")
        latex = pn.widgets.FileDownload(callback=lambda: _text_io(views.stats_latex(self.result.stats)),
                                        filename="stats.tex", label="Download LaTeX", button_type="primary")
        return pn.Column(_markdown(
            "tab:stats: chip-averaged ellipticities per sample and correction stage (d: camera distortion, a: "
            "PSF anisotropy, i: isotropic PSF), over the chips chosen; errors are standard errors of the mean "
            "over objects; σ_e² = ⟨e²⟩/2. Large galaxies here use the table's d' bound."),
            pn.Row(ecsv, latex), table)

    def _tab_validity(self):
        f = self.feeds["validity"]
        # omega_min too: the simulation's galaxy weight is max(omega_min, d)
        refs = self._refs(f, "psf_model", "validity_psf", "omega_star", "method", "omega_min")

        def panel(draw):
            return _dmap(lambda psf_model, validity_psf, omega_star, method, omega_min: draw(
                self.validity(psf_model, validity_psf, omega_star, method, omega_min)), **refs)
        note = ("" if views.optics_available() else
                " GalSim is not installed, so the Gaussian PSF is used instead of the optics model.")
        return pn.Column(
            _markdown("The validity simulation (section \"validity\"): noiseless elliptical Gaussian galaxies "
                      "convolved with the PSF at chip 2, pixel (100, 100), 10x oversampled, measured with "
                      "ω = max(ω_min, d), corrected, and compared with the true weighted ellipticity; "
                      "Δe = Δe(0) + f(e) ê (eq:error_model), h = [f' + f/e]/2 (eq:delta_delta_e). "
                      "The first view of a new setting takes a few seconds." + note),
            self._busy_link(pn.widgets.RadioButtonGroup.from_param(self.state.param.validity_psf,
                                                                   button_type="primary", button_style="outline"),
                            "validity_psf"),
            pn.FlexBox(
                panel(lambda t: plots.validity_constant(t, title="fig:errors (a): constant term Δe(0)",
                                                        name="errors_a")),
                panel(lambda t: plots.validity_panel(t, "f", title="fig:errors (b): radial term f(e)",
                                                     name="errors_b", ylabel="f(e)")),
                panel(lambda t: plots.validity_panel(t, "h_delta", title="fig:errors (c): h(e) δe, δe = 0.05",
                                                     name="errors_c", ylabel="h(e) δe")), sizing_mode="stretch_width"))

    def _tab_shear(self):
        f = self.feeds["shear"]

        def draw(shear):
            return plots.shear_comparison(shear, title="Recovered shear per chip against the input shear",
                                          name="shear")

        def caption(shear):
            truth = ("Input shear from the simulation's truth table." if "gamma1_true" in shear.colnames
                     else "")
            fit = shear.meta.get("truth_fit")  # computed with the shear table (Pipeline.shear_table)
            if fit is not None:
                truth += (f" χ² = {fit['chi2']:.1f} for {fit['dof']} dof; fit γ_rec = (1 + m) γ_true + c: "
                          f"m = {fit['m']:+.3f} ± {fit['m_err']:.3f}, c₁ = {fit['c1']:+.4f} ± "
                          f"{fit['c1_err']:.4f}, c₂ = {fit['c2']:+.4f} ± {fit['c2_err']:.4f}.")
            elif "truth_fit_error" in shear.meta:
                truth += f" No fit against the input: {literal(shear.meta['truth_fit_error'])}."
            sample = literal(shear.meta.get("sample", "the galaxies"))
            return _markdown(f"Shear from {sample}; 1σ errors. {truth}")
        table = pn.widgets.Tabulator(pn.bind(lambda shear: shear.to_pandas(), f.param.shear), disabled=True,
                                     show_index=False, sizing_mode="stretch_width", height=300)
        return pn.Column(pn.bind(caption, f.param.shear),
                         empty.instead(_dmap(draw, shear=f.param.shear),
                                       lambda shear: empty.first(empty.no_shear(shear), empty.no_truth(shear)),
                                       width=520, shear=f.param.shear),
                         table)

    def _tab_teaching(self):
        f = self.feeds["teaching"]

        def rotate(e1r, e2r, angle):  # chip-frame e from rotated e: e = R(2 phi) e^r
            return rotate_spinor(e1r, e2r, 2, -np.asarray(angle))
        patterns = pn.Row(*[pn.pane.HoloViews(plots.e_rotate_pattern(a, b, title=t, rotate=rotate, name=f"e_rotate_{i}"))
                            for i, (a, b, t) in enumerate( ((0.4, 0, "e1r > 0: radial"), (-0.4, 0, "e1r < 0: tangential"),
                                            (0, 0.4, "e2r > 0: anti-clockwise"), (0, -0.4, "e2r < 0: clockwise")))])
        names = ["wi_d", "wi_e1", "wi_e2", "wi_g", "wi_pe1", "wi_pe2", "wi_gamma1", "wi_gamma2", "wi_camera"]
        controls = pn.Param(self.state, parameters=names, show_name=False, width=300,
                            widgets={n: pn.widgets.FloatSlider for n in names if n != "wi_camera"})
        refs = dict(d=f.param.wi_d, e1=f.param.wi_e1, e2=f.param.wi_e2, g=f.param.wi_g, pe1=f.param.wi_pe1,
                    pe2=f.param.wi_pe2, gamma1=f.param.wi_gamma1, gamma2=f.param.wi_gamma2,
                    camera=f.param.wi_camera, omega_star=f.param.omega_star, method=f.param.method)

        def image(**values):
            out = self.what_if(**values)
            return plots.whatif_image(out["image"], name="whatif_image",
                                      title=f"Rendered galaxy: d' = {out['dprime']:.2f} px, ω = {out['omega']:.2f} px")

        def stages(**values):
            return plots.whatif_stages(self.what_if(**values)["stages"], name="whatif_stages",
                                       title="e per stage: measured, exact, eq:comb")
        numbers = pn.widgets.Tabulator(pn.bind(lambda **v: self.what_if(**v)["stages"].to_pandas().round(5), **refs),
                                       disabled=True, show_index=False, sizing_mode="stretch_width")
        return pn.Column(
            _markdown("### What e1r and e2r mean (fig:e_rotate)\nThe rotated ellipticity is the ellipticity in "
                      "axes turned to point away from the chip centre."), patterns,
            _markdown("### What if?\nA Gaussian galaxy, lensed by the shear, convolved with a Gaussian PSF, "
                      "distorted by the camera (optional), then measured and corrected by ksbcore at each stage. "
                      "*Exact*: the weighted ellipticity the stage should leave (closed form for Gaussians); "
                      "*eq:comb*: the paper's simplified unweighted model."),
            pn.Row(controls, pn.Column(_dmap(image, **refs), _dmap(stages, **refs))), numbers)

    # -- layout -----------------------------------------------------------------------

    def _control(self, name, kind):
        """A widget for one state parameter (css class ``ctl-<name>`` for tests),
        labelled even when Panel's widget has no title (button groups)."""
        p = self.state.param[name]
        kwargs = dict(css_classes=[f"ctl-{name}"], sizing_mode="stretch_width")
        if "description" in kind.param:  # a tooltip where the widget has one (sliders do not)
            kwargs["description"] = p.doc
        if kind in (pn.widgets.RadioButtonGroup, pn.widgets.CheckButtonGroup):
            widget = self._busy_link(kind.from_param(p, button_type="primary", button_style="outline", **kwargs),
                                     name)
            return pn.Column(pn.pane.HTML(f"<span style='font-size: 0.9em'>{p.label}</span>",
                                          margin=(5, 10, -8, 10)), widget, sizing_mode="stretch_width")
        widget = kind.from_param(p, **kwargs)
        return self._busy_link(widget, name)

    def _busy_link(self, widget, name):
        """Show the loading indicator (a spinner pinned to the top right of the
        window) the moment the widget changes, in the browser: a server
        callback cannot show it before its own work is done.  The
        recomputation clears it when the plots are updated.  (Marking the
        whole page as loading instead costs BokehJS a re-layout of every plot.)

        Only the slow controls (:data:`_SPINNER_CONTROLS`, by the name of
        their parameter) get it: the others update the page in ~0.2 s, and
        showing and clearing the spinner would add ~90 ms of browser work to
        that."""
        if name in _SPINNER_CONTROLS:
            widget.jslink(self._spinner, code={"value": _SHOW_LOADING_JS})
        return widget

    def controls(self):
        """The sidebar: the pipeline and display controls, grouped."""
        # Plain sliders: one Bokeh model each (the "editable" ones are five), so a session is cheaper.
        slider, buttons = pn.widgets.FloatSlider, pn.widgets.RadioButtonGroup
        widgets = {"star_field": pn.widgets.Select, "omega_star": slider, "fit_order": pn.widgets.IntSlider,
                   "method": buttons, "distortion": pn.widgets.Select, "weight_rule": buttons,
                   "omega_min": slider, "omega_fixed": slider, "small_range": pn.widgets.RangeSlider,
                   "large_min": slider, "large_min_figures": slider, "e_max": slider,
                   "stages": pn.widgets.CheckButtonGroup, "chips": pn.widgets.CheckButtonGroup,
                   "radial_bins": pn.widgets.IntSlider, "whisker_scale": slider}
        groups = (("PSF from stars", ["star_field", "omega_star", "fit_order", "method", "distortion"]),
                  ("Galaxies", ["weight_rule", "omega_min", "omega_fixed", "small_range", "large_min",
                                "large_min_figures", "e_max"]),
                  ("Display", ["stages", "chips", "radial_bins", "whisker_scale"]))
        cards = [pn.Card(*[self._control(n, widgets[n]) for n in names], title=title,
                         sizing_mode="stretch_width", collapsible=True) for title, names in groups]
        return pn.Column(*cards, sizing_mode="stretch_width")

    def _header(self):
        items = []
        if self.dataset.simulated:
            items.append(pn.pane.Alert(
                f"**Simulated data.** *{literal(self.dataset.name)}* was made by ksbcore's own simulator from published "
                "WFPC2 facts; it is not archival HST data. Its input shear is known, so the results can be "
                "checked against it.", alert_type="warning", sizing_mode="stretch_width", name="simulated_note"))
        if self.url_notes:
            items.append(pn.pane.Alert(
                "**Not all of the link's settings could be used:** "
                + "; ".join(literal(note) for note in self.url_notes) + ".",
                alert_type="warning", sizing_mode="stretch_width", name="url_note", css_classes=["url-note"]))
        items.append(pn.pane.Alert(pn.bind(literal, self.param.message), alert_type="danger", sizing_mode="stretch_width",
                                   visible=self.param.message.rx.bool(), name="error_alert"))
        return items

    def _ensure_built(self, view, defer=True):
        """Build a tab's content the first time it is shown (a session pays only
        for what it opens).  On a server the tab first shows the loading
        indicator and builds on the next tick (first plots take a second or more)."""
        holder = self._holders[view]
        if holder.objects:
            return

        def build():
            try:
                holder.objects = [getattr(self, f"_tab_{view}")()]
            finally:
                holder.loading = False
        doc = pn.state.curdoc
        if defer and doc is not None and doc.session_context is not None:
            holder.loading = True
            pn.state.execute(build, schedule=True)
        else:
            build()

    def _build(self):
        self._holders = {v: pn.Column(sizing_mode="stretch_width", min_height=400, name=f"tab_{v}") for v in VIEWS}
        self._ensure_built(self.state.view, defer=False)
        tabs = pn.Tabs(*[(VIEW_TITLES[v], self._holders[v]) for v in VIEWS], dynamic=True,
                       sizing_mode="stretch_width", name="views", active=VIEWS.index(self.state.view))
        tabs.param.watch(lambda event: setattr(self.state, "view", VIEWS[event.new]), "active")
        self.state.param.watch(lambda event: self._ensure_built(event.new), "view")
        self.state.param.watch(lambda event: setattr(tabs, "active", VIEWS.index(event.new)), "view")
        self.tabs = tabs
        return [self._spinner, *self._header(), tabs]

    def __panel__(self):
        if not self._layout.objects:
            self._layout.objects = self._build()
        return self._layout


def _text_io(text):
    import io

    return io.BytesIO(text.encode())
