"""PSF fit QA: residual whiskers (fitted and held-out stars; select stars on the fitted
ones), held-out residuals against magnitude, residuals against fit order; for the moment
model and the pixel model side by side (ksbcore.psfqa): star, model and residual images of
the selected stars, the mean residual image per chip, and rho1-rho5 (ksbcore.rho)."""

import dataclasses
import functools

import numpy as np
import panel as pn
from astropy.table import vstack

from ksbcore import psfqa

from .. import deferred, empty, plots, qa_plots, views
from ..bound import follow
from ..deferred import Deferred
from ..figures import RhoFigure
from ..text import literal
from .base import Tab
from .helpers import KEY_PSF, WRAP_TAB_BAR, dmap, markdown, no_chip, placeholder, refs, whisker_plot

ORDER_SCAN = range(0, 8)  # PSF fit orders of the residual-vs-order view


def residuals(fitted_psf):
    """Residuals of the fitted and of held-out stars (:func:`ksbcore.psf_quality.residual_tables`)."""
    return views.cached_residuals(fitted_psf)


def order_scan(context):
    """RMS residuals against fit order for the current PSF settings (kept across results:
    it depends on the PSF parameters only, not on the fit order)."""
    return order_scan_of(context.result)


def order_scan_of(result):
    """:func:`order_scan` of a result (a :class:`dashboard.views.LazyResult`)."""
    params = result.params

    def fit(order):
        return result.pipeline.fitted_psf(dataclasses.replace(params, fit_order=int(order)))
    return views.cached_order_scan(dataclasses.replace(params, fit_order=0, e_max=1.0, radial_bins=1,
                                                       small_range=(0.0, 1.0), large_min=0.0), fit, ORDER_SCAN)


def qa_key(pipeline, params, which):
    """The :mod:`dashboard.deferred` key of PSF model ``which``'s pixel-level QA for ``params``
    (shared by every session, and by the warm-up)."""
    return ("psf_qa", pipeline, which, pipeline.resolve(psfqa.model_params(params, which)).key("psf_model"))


def model_qa(pipeline, params, which):
    """Pixel-level QA of PSF model ``which``: its rho statistics and mean residual image per chip."""
    return {"rho": psfqa.model_rho(pipeline, params, models=(which,)),
            "chips": psfqa.chip_residuals(pipeline, params, which)}


def warm(result, state):
    """The residual tables, the order scan and the moment model's pixel-level QA of these
    settings (:attr:`Tab.warm`; the pixel model's waits for its button)."""
    residuals(result.fitted_psf)
    order_scan_of(result)
    pipeline, params = result.pipeline, result.params
    deferred.submit(qa_key(pipeline, params, "moment"),
                    functools.partial(model_qa, pipeline, params, "moment"), background=False)


def fit_stars(context, fitted_psf):
    """The stars the model used (``chip, x, y``) with their star field and row in that field's
    star table (the model's stars are the star fields' stacked in order)."""
    stars = fitted_psf.stars
    fields = np.asarray(context.pipeline.psf_stars(context.result.params)["field"]).astype(str)
    row = np.zeros(len(fields), int)
    for name in np.unique(fields):
        on = fields == name
        row[on] = np.arange(on.sum())
    used = np.flatnonzero(np.asarray(stars["used"], bool))
    table = stars[used]["chip", "x", "y"]
    table["field"], table["row"] = fields[used], row[used]
    return table


def _selected(context, table, picked):
    """Rows ``picked`` of ``table`` (the selected stars) -> ``context.inspect``: the first
    selected star's field and the selected rows in it."""
    if not picked:
        context.inspect(None, [])
        return
    field = str(table["field"][picked[0]])
    context.inspect(field, [int(table["row"][k]) for k in picked if str(table["field"][k]) == field])


#: What the pixel-model button costs (measured on the shipped sample data: ``python benchmarks/psf_qa.py``).
PIXEL_COST = ("fits the pixel PSF model (an oversampled effective PSF varying across each chip) to every PSF "
              "star: about 15 s of server CPU on the sample data the first time for these PSF settings (more on "
              "a busy server), then instant for every session")


def stamp_message(inspect, error):
    """The stamps' empty state: nothing selected, or why they could not be made."""
    if error:
        return f"No images: {literal(error)}"
    if not inspect or not inspect[1]:
        return "Select stars (tap or box select) on the fitted-star residual whiskers above to see their images."
    return ""


def rho_message(value, error):
    """The rho plots' empty state: why there are none (or not yet)."""
    if error:
        return f"No rho statistics: {literal(error)}"
    if value is not None and not np.any(np.asarray(value["rho"]["npairs"]) > 0):
        return "No pairs of PSF stars in the separation bins: no rho statistics to show."
    return "Computing the moment model's residual images and rho statistics..." if value is None else ""


def pixel_message(state, error):
    """The pixel model's empty state: not asked for, computing, or why there is none."""
    if error:
        return f"No pixel-model QA: {literal(error)}"
    if state == "idle":
        return f"The pixel model's images and rho statistics are computed on request: the button {PIXEL_COST}."
    if state == "computing":
        return "Fitting the pixel PSF model to the stars (the rho plots add its points when it is done)..."
    return ""


def _rho_of(*values):
    """The rho rows of the models computed so far (None: none yet)."""
    tables = [v["rho"] for v in values if v is not None]
    return vstack(tables, metadata_conflicts="silent") if tables else None


def qa_views(context):
    """The pixel-level QA of both PSF models (:mod:`ksbcore.psfqa`): stamps of the selected
    stars, mean residual per chip, rho1-rho5.  The moment model's at once (cheap, off the event
    loop); the pixel model's on request (or at once when it is the tab's own model or computed
    already), each computed once per data set and PSF settings for every session.

    Returns
    -------
    header, stamps, chips_and_rho : lists of panel objects
        The pixel model's button and hints (above both views), the stamps (under the whiskers
        where the stars are selected) and the per-chip residuals and rho plots.  A figure is
        built when it first has something to show (the stamps at the first selection, the pixel
        model's at its request): a first visit of the tab builds only what it shows.
    """
    f = context.feed
    pipeline = context.pipeline

    def model_key(which):
        return qa_key(pipeline, context.result.params, which)

    def deferred_model(which):
        return Deferred(model_qa, lambda: (model_key(which),
                                           {"pipeline": pipeline, "params": context.result.params, "which": which}),
                        auto=lambda: which == "moment" or context.result.params.method == "exact")
    qa = {which: deferred_model(which) for which in psfqa.MODELS}

    def picked_models():
        return tuple(w for w in psfqa.MODELS if qa[w].state == "done" and qa[w].value is not None)

    def stamps_request():
        inspect = f.inspect
        rows = tuple(inspect[1][:qa_plots.MAX_STAMPS]) if inspect and inspect[1] else ()
        field = inspect[0] if rows else None
        models = picked_models()
        return (("psf_stamps", pipeline, tuple(model_key(w) for w in models), field, rows),
                {"params": context.result.params, "field": field, "rows": rows, "models": models})

    def stamps_qa(params, field, rows, models):
        if field is None:
            return None
        return {w: psfqa.star_stamps(pipeline, params, field, list(rows), w) for w in models}
    picks = Deferred(stamps_qa, stamps_request, auto=lambda: True)

    def stamps(which):
        def draw(value):
            table = None if value is None else value.get(which)
            return qa_plots.stamp_rows(table, title=qa_plots.MODEL_LABELS[which], name=f"qa_stamps_{which}")
        return dmap(draw, value=picks.param.value)

    def chip_strip(which):
        def draw(value, chips):
            table = None if value is None else value["chips"]
            # a short title: it must fit the strip of a single chip
            return qa_plots.chip_residual_strip(table, chips, title=f"Mean residual, {which} model",
                                                name=f"qa_chip_{which}")
        return dmap(draw, value=qa[which].param.value, chips=f.param.chips)

    def rho(n):
        figure = RhoFigure(n, name=f"rho{n}")
        follow(lambda moment, pixel: figure.update(_rho_of(moment, pixel)), moment=qa["moment"].param.value,
               pixel=qa["pixel"].param.value)
        return pn.pane.Bokeh(figure.figure)

    button = pn.widgets.Button(label="Fit the pixel model and compare", color="primary",
                               css_classes=["pixel-qa-button"], description=f"The button {PIXEL_COST}.")
    button.on_click(qa["pixel"].start)
    # filled on first need (context.later); shown and hidden through a Column: Panel 1.9 fails to
    # pass `visible` into a Layout's pane
    moment_stamps, pixel_stamps, pixel_chip = placeholder(), placeholder(), placeholder()
    rho_box = pn.FlexBox(*(rho(n) for n in range(1, 6)), sizing_mode="stretch_width")
    moment_chip = pn.Column(chip_strip("moment"), margin=0)
    qa["moment"].panes, qa["pixel"].panes = [moment_chip, rho_box], [pixel_chip, pixel_stamps]
    picks.panes = [moment_stamps, pixel_stamps]

    # hints updated in place (a pane replaced on every change can reach the page after its successor)
    stamp_hint, pixel_hint = markdown(""), markdown("")

    def visibility(*_):
        pixel = qa["pixel"]
        stamp_hint.object = stamp_message(f.inspect, picks.message)
        pixel_hint.object = pixel_message(pixel.state, pixel.message)
        stamp_hint.visible, pixel_hint.visible = bool(stamp_hint.object), bool(pixel_hint.object)
        button.visible = pixel.state == "idle"
        requested = pixel.state != "idle" and not pixel.message
        selected = not stamp_message(f.inspect, picks.message)
        if selected:
            context.later(moment_stamps, lambda: stamps("moment"))
        if selected and requested:
            context.later(pixel_stamps, lambda: stamps("pixel"))
        if requested:
            context.later(pixel_chip, lambda: chip_strip("pixel"))
        moment_stamps.visible, pixel_stamps.visible, pixel_chip.visible = selected, selected and requested, requested
    for which in psfqa.MODELS:
        f.param.watch(qa[which].show, "fitted_psf")
        qa[which].param.watch(picks.show, "state")
    qa["pixel"].param.watch(visibility, ["state", "message"])
    picks.param.watch(visibility, ["message"])
    f.param.watch(visibility, ["inspect"])
    f.param.watch(picks.show, ["inspect", "fitted_psf"])
    for view in (*qa.values(), picks):
        view.show()
    visibility()
    full_line = {"flex": "1 1 100%"}
    header = [pn.Column(pn.Row(button, margin=0), pixel_hint, sizing_mode="stretch_width", margin=0)]
    stamp_views = [
        markdown("**Star, model and star - model of the selected stars** (flux and sub-pixel position fitted; "
                 "divided by the star's flux). The moment model is drawn as the elliptical Gaussian of its "
                 "moments p11, p12, p22 (what the moment chain assumes the PSF is); the pixel model as its "
                 "effective PSF at the star.", styles=full_line),
        pn.Column(stamp_hint, moment_stamps, pixel_stamps, styles=full_line, sizing_mode="stretch_width", margin=0)]
    chip_and_rho = [
        markdown("**Mean star - model of each chip** (divided by each star's flux), for each model.",
                 styles=full_line),
        empty.instead(moment_chip, lambda error: f"No residual images: {literal(error)}" if error else "",
                      error=qa["moment"].param.message),
        pixel_chip,
        markdown("**rho statistics** (Rowe 2010; Jarvis et al. 2016) of the PSF stars: correlations of "
                 "the model ellipticity e, its error de (star - model) and the size error e dT/T "
                 "(T = p11 + p22) at separations in pixels, pairs within one star field and chip; 1σ shot "
                 "noise. e is ksbcore's ellipticity (a distortion, about 2× the shear-like one: rho about 4× "
                 "the shear-convention values). A right model has rho1 = rho3 = rho4 = 0.", styles=full_line),
        empty.instead(rho_box, rho_message, value=qa["moment"].param.value, error=qa["moment"].param.message)]
    return header, stamp_views, chip_and_rho


def build(context):
    f = context.feed

    def residual_whiskers(which, name, title, color):
        options = dict(key_e=KEY_PSF, color=color, tooltips=plots.RESIDUAL_TOOLTIPS, e1="de1", e2="de2")
        if which:
            return no_chip(whisker_plot(context, name, lambda fitted_psf: (residuals(fitted_psf)[which], title),
                                        refs(f, "fitted_psf"), **options), f)
        # the fitted stars can be selected: their images below
        return no_chip(whisker_plot(
            context, name, lambda fitted_psf: (residuals(fitted_psf)[which], title + " (tap or box-select stars)"),
            refs(f, "fitted_psf"), limits=900, points=lambda fitted_psf: fit_stars(context, fitted_psf),
            point_references=refs(f, "fitted_psf"),
            on_select=lambda rows: _selected(context, fit_stars(context, f.fitted_psf), rows), **options), f)

    def against_mag(fitted_psf):
        held = residuals(fitted_psf)[1]
        mag = held["mag"] if "mag" in held.colnames else np.full(len(held), np.nan)
        return plots.residual_scatter(mag, held["de1"], held["de2"], xlabel="magnitude (catalogue mag)",
                                      title="Held-out residuals against magnitude", name="residual_mag")

    def against_order(fitted_psf):
        return plots.order_curve(order_scan(context), title="Residuals against PSF fit order",
                                 name="residual_order")
    header, stamp_views, chip_and_rho = qa_views(context)
    # Two views: the fit's residuals with the selected stars' images, and the pixel-level comparison
    # of the models. Each is one FlexBox (a figure after a FlexBox leaves the FlexBox's figures
    # unpainted and the page never reports ready: Panel 1.9 / Bokeh 3.9), built when first shown.
    views = pn.Tabs(
        ("Residuals and star images", pn.FlexBox(
            residual_whiskers(0, "residual_fit", "Residuals star - model, fitted stars", plots.PALETTE[1]),
            residual_whiskers(1, "residual_heldout", "Residuals star - model, held out (5-fold)", plots.PALETTE[4]),
            dmap(against_mag, fitted_psf=f.param.fitted_psf),
            dmap(against_order, fitted_psf=f.param.fitted_psf),
            *stamp_views, sizing_mode="stretch_width")),
        ("Mean residuals and rho: moment and pixel models",
         pn.FlexBox(*chip_and_rho, sizing_mode="stretch_width")),
        dynamic=True, sizing_mode="stretch_width", name="psf_qa_views", css_classes=["psf-qa-views"],
        stylesheets=[WRAP_TAB_BAR])
    context.on_shown(views)
    return pn.Column(
        markdown("Quality of the PSF fit: star minus model ellipticity for the stars in the fit and for "
                 "stars held out of it (5-fold cross-validation), against magnitude and fit order; the "
                 "images of selected stars; and, for the moment model and the pixel model side by side, "
                 "the mean residual image of each chip and the rho statistics."),
        *header, views, sizing_mode="stretch_width")


TAB = Tab(name="psf_qa", title="PSF fit QA", build=build, pieces=("fitted_psf",), warm=warm,
          controls=("star_field", "omega_star", "fit_order", "method", "distortion", "chips", "whisker_scale"))
