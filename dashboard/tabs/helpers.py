"""Building blocks shared by the tabs: bound plots, text, profile pairs, star
whiskers and stamps, the no-chip empty state.

Everything here draws; the data come from :mod:`dashboard.views` (which calls
ksbcore) and the figures from :mod:`dashboard.plots` / :mod:`dashboard.profiles`.
"""

import io

import holoviews as hv
import numpy as np
import pandas as pd
import panel as pn

from ksbcore.selection import used_for_psf

from .. import empty, plots, profiles, views
from ..bound import follow
from ..figures import StampStrip, WhiskerFigure

#: |e| of the scale key: PSF whiskers and their residuals (star - model: same scale, so
#: comparable), and the camera distortion (ten times smaller).
KEY_PSF, KEY_SMALL = 0.1, 0.01
#: Width of a message in a whisker plot's place (its frame and axes), screen px.
WHISKER_WIDTH = plots.MOSAIC_FRAME + 110


#: A tab bar wraps onto a second line where its titles do not fit (Bokeh's scrolls them out of
#: sight): every tab stays one click away on a small screen or a projector.
WRAP_TAB_BAR = """
:host .bk-header, :host .bk-headers-wrapper, :host .bk-headers { flex-wrap: wrap; overflow: visible; }
"""

#: Tabs style: no header (the tabs of a Tabs used only to show one of its children at a time).
HIDDEN_TAB_BAR = """
:host .bk-header { display: none; }
"""


#: Tabulator styles: a cell's text wraps and the columns share the width, so that no column is
#: cut off at the right of a narrow window (a QA laptop, a projector at 1024 x 768).
WRAPPING_TABLE = """
.tabulator, .tabulator-row, .tabulator-header { font-size: clamp(10px, 1.05vw, 14px) !important; }
.tabulator-cell, .tabulator-col-title { white-space: normal !important; text-overflow: clip !important; }
.tabulator-col .tabulator-col-sorter { display: none !important; }
.tabulator-col-title-holder { padding-right: 0 !important; }
.tabulator-cell { padding: 3px !important; }
.tabulator-col .tabulator-col-content { padding: 3px !important; }
.tabulator { font-size: var(--type-ramp-base-font-size, 14px); }
"""


def table(value, **kwargs):
    """A read-only Tabulator as wide as the page whose columns always fit it (:data:`WRAPPING_TABLE`)."""
    return pn.widgets.Tabulator(value, disabled=True, show_index=False, sizing_mode="stretch_width",
                                layout="fit_columns", stylesheets=[WRAPPING_TABLE], **kwargs)


def dmap(function, **references):
    """A DynamicMap of ``function`` bound to parameters (updates in place)."""
    return hv.DynamicMap(pn.bind(function, **references))


def markdown(text, **kwargs):
    """A Markdown pane as wide as the page (``text`` is ours: data text goes through
    :func:`dashboard.text.literal` first)."""
    return pn.pane.Markdown(text, sizing_mode="stretch_width", **kwargs)


def placeholder():
    """A column a view is put into later (:meth:`dashboard.tabs.Context.later`); it holds a
    zero-size spacer meanwhile, as Bokeh warns of an empty layout."""
    return pn.Column(pn.Spacer(width=0, height=0, margin=0), margin=0)


def refs(feed, *names):
    """``{name: feed.param[name]}``: keyword references for :func:`dmap` / ``pn.bind``."""
    return {n: feed.param[n] for n in names}


def whisker_plot(context, name, draw, references, *, key_e, color, tooltips=plots.WHISKER_TOOLTIPS, e1="e1",
                 e2="e2", limits=None, points=None, point_references=None, on_select=None):
    """A whisker figure (:class:`dashboard.figures.WhiskerFigure`) redrawn in place when
    a bound value, the whisker scale or the ticked chips change.

    Parameters
    ----------
    context : dashboard.tabs.Context
        Gives the feed (``whisker_scale``, ``chips``) and the instrument.
    name : str
        Bokeh figure name.
    draw : callable
        ``draw(**values) -> (table, title)``, values of ``references``: the table of
        ``chip, x, y`` and the ellipticity columns ``e1, e2``, and the figure's title.
    references : dict of param.Parameter
        Bound values (feed parameters) of ``draw``.
    key_e : float
        Ellipticity of the scale key: the whisker scale control says how long it is.
    color, tooltips, e1, e2, limits
        As :class:`~dashboard.figures.WhiskerFigure`.
    points : callable, optional
        ``points(**values) -> table`` of stars (``chip, x, y``), values of
        ``point_references``: selectable markers at them; ``on_select(rows)`` gets
        the selected rows of that table.

    Returns
    -------
    pn.pane.Bokeh
    """
    f = context.feed
    fig = WhiskerFigure(name=name, instrument=context.instrument, key_e=key_e, color=color, tooltips=tooltips,
                        e1=e1, e2=e2, selectable=points is not None, limits=limits)

    def redraw(whisker_scale, chips, **values):
        table, title = draw(**values)
        fig.update(table, scale=whisker_scale / key_e, chips=chips, title=title)
    follow(redraw, whisker_scale=f.param.whisker_scale, chips=f.param.chips, **references)
    if points is not None:
        def place(chips, **values):
            fig.show_points(points(**values), chips=chips)
        follow(place, chips=f.param.chips, **(point_references or {}))
        fig.on_select(on_select)
    return pn.pane.Bokeh(fig.figure)


def no_chip(plot, feed):
    """``plot``, or a message in its place while no chip is ticked."""
    return empty.instead(plot, empty.no_chip, width=WHISKER_WIDTH, chips=feed.param.chips)


def text_io(text):
    """A text as the bytes a ``pn.widgets.FileDownload`` callback returns."""
    return io.BytesIO(text.encode())


def profile_pair(context, curves_of, title, name, **references):
    """Two profile figures (<e1r>, <e2r>) of the same curves, side by side,
    redrawn in place when a bound value changes.

    Parameters
    ----------
    context : dashboard.tabs.Context
        Gives the radius range (the instrument's chip corner).
    curves_of : callable
        ``curves_of(**values)`` -> curves (:func:`dashboard.profiles.profile_data`).
    title : str or callable
        The heading, or ``title(**values)``.
    name : str
        Figure name prefix: the figures are ``<name>_e1r`` and ``<name>_e2r``.
    **references : param.Parameter
        Bound values (feed parameters).
    """
    rmax = context.instrument.corner_radius(context.instrument.science_chips)
    figures = [profiles.ProfileFigure(c, f"{name}_{c}", rmax=rmax) for c in ("e1r", "e2r")]

    def draw(**values):
        curves = curves_of(**values)
        heading = title(**values) if callable(title) else title
        for fig in figures:
            fig.update(curves, f"{heading}: <{fig.component}>")
    follow(draw, **references)
    return [pn.pane.Bokeh(fig.figure, sizing_mode="stretch_width", min_width=plots.PROFILE_MIN_WIDTH,
                          styles=plots.FLEX_ITEM) for fig in figures]


def subsample_selector(context):
    """The small / large galaxy subsample buttons (state ``subsample``)."""
    return pn.widgets.RadioButtonGroup.from_param(
        context.state.param.subsample, button_type="primary", button_style="outline", css_classes=["ctl-subsample"])


def star_whiskers(context, field, index):
    """Whiskers of the stars of ``field`` that the PSF model uses, over every star
    (grey, selectable: a selection sets ``context.inspect``)."""
    figure = {0: "fig:m4ellipt", 1: "fig:ngc6572"}.get(index, "stars")

    def draw(stars):
        table = stars.get(field)
        if table is not None:  # whiskers of the stars the PSF model uses, as the paper's figures
            table = table[used_for_psf(table)]
        return table, f"{figure}: stars {field} (raw, weighted with ω*; grey: all stars)"
    plot = whisker_plot(context, f"stars_{index}", draw, refs(context.feed, "stars"), key_e=KEY_PSF,
                        color=plots.PALETTE[index % 2], points=lambda stars: stars.get(field),
                        point_references=refs(context.feed, "stars"),
                        on_select=lambda rows: context.inspect(field, rows))  # every star, rejected too
    return no_chip(plot, context.feed)


def field_images(context, field):
    """The images of a field: the pipeline's cached ones, not a copy."""
    inputs = getattr(context.pipeline, "_field_inputs", None)
    if inputs is not None:
        return inputs(field)[0]
    return context.dataset.field(field).read_images()


def stamp_strip(context):
    """The stamp strip of the selected stars (``context.feed.inspect`` = (field, rows) or None),
    redrawn when the selection changes."""
    strip = StampStrip(name="stamps")

    def draw(inspect):
        if not inspect or not inspect[1]:
            strip.update([], "Select stars (tap or box select) on a star whisker plot")
            return
        field, rows = inspect
        strip.update(views.stamps(field_images(context, field), context.result.stars[field],
                                  rows[:plots.STRIP_STAMPS]),
                     f"{field}: {len(rows)} star(s) selected (first {plots.STRIP_STAMPS} shown)")
    follow(draw, inspect=context.feed.param.inspect)
    return pn.pane.Bokeh(strip.figure)


def selection_frame(inspect, stars, fitted_psf):
    """The moments of the selected stars and the fitted PSF there (a DataFrame)."""
    if not inspect or not inspect[1] or inspect[0] not in stars:
        return pd.DataFrame({"row": []})
    field, rows = inspect
    table = stars[field]
    there = fitted_psf.evaluate(np.asarray(table["chip"])[rows], np.asarray(table["x"])[rows],
                                np.asarray(table["y"])[rows])
    return views.selection_table(table, rows, there)
