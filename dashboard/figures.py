"""Plain Bokeh figures updated in place: whisker plots of an ellipticity field on
the WF chevron (fig:wf_shear, fig:m4ellipt, fig:m4sm, fig:tt style), the
selected stars' stamps, the rho statistics of the PSF-field models and the
teaching tab's what-if galaxy (its image and its ellipticity per stage).

A HoloViews overlay of the same whiskers costs ~0.15 s of server CPU to build
into a session's page (its plot objects, options and hooks), a plain Bokeh
figure ~0.01 s (measured: ``benchmarks/dashboard_build.py``); the first page
and the PSF tab draw six of them.  The figure is built once; :meth:`update`
replaces its data and title in place, so zoom and pan survive a control
change, as a ``hv.DynamicMap`` update did.

What is drawn comes from :func:`dashboard.plots.whisker_frame` (the same
columns the HoloViews version draws, so the ECSV download is unchanged); the
stars that can be selected from :func:`dashboard.plots.star_point_frame`; the
stamps from :func:`dashboard.plots.stamp_image`; the rho points from
:func:`dashboard.qa_plots.rho_points` (five rho figures cost the PSF QA tab's
second view ~1.5 s of server CPU as HoloViews overlays); the what-if galaxy's
from :func:`ksbcore.whatif.what_if` (its pixels and its stages table).
"""

import numpy as np
from astropy.table import Table
from bokeh.models import (ColorBar, ColumnDataSource, FactorRange, HoverTool, Legend, LegendItem, LinearColorMapper,
                          Range1d, Span)
from bokeh.plotting import figure

from ksbcore.psfqa import MODELS
from ksbcore.rho import RHO_NAMES

from . import export, plots, presentation, qa_plots
from .bound import inline_columns

__all__ = ["WhiskerFigure", "StampStrip", "RhoFigure", "WhatIfImage", "WhatIfStages"]

#: Selectable star markers: grey, the selection in the palette's vermilion (as before).
_POINTS = {"size": 5, "alpha": 0.25, "color": "#444444", "selection_alpha": 1.0, "selection_color": "#D55E00",
           "nonselection_alpha": 0.15}


def _new_figure(**options):
    fig = figure(toolbar_location="right", output_backend="canvas", **options)
    fig.toolbar.logo = None
    fig.xgrid.visible = fig.ygrid.visible = False
    return fig


class WhiskerFigure:
    """One whisker plot, a Bokeh figure whose data are replaced in place.

    Parameters
    ----------
    name : str
        Bokeh figure name (tests, benchmarks and the export's file names find it by name).
    instrument : ksbcore.instrument.Instrument
        Places the chips; the plot range holds every science chip.
    key_e : float
        Ellipticity of the scale key whisker.
    color : str
        Whisker colour.
    tooltips : list of (str, str)
        Hover text (:data:`dashboard.plots.WHISKER_TOOLTIPS` or
        :data:`~dashboard.plots.RESIDUAL_TOOLTIPS`).
    e1, e2 : str
        The table's ellipticity columns.
    selectable : bool
        Draw markers at star positions (:meth:`show_points`) that can be tapped or
        box-selected: :meth:`on_select` gets the selected rows.
    limits : float, optional
        Plot range ``-limits .. limits`` on both axes (mosaic units); default the
        range that holds the science chips.
    """

    def __init__(self, *, name, instrument, key_e, color=plots.PALETTE[0], tooltips=plots.WHISKER_TOOLTIPS,
                 e1="e1", e2="e2", selectable=False, limits=None):
        self.instrument, self.key_e, self.color, self.e1, self.e2 = instrument, key_e, color, e1, e2
        axes = plots.mosaic_axes(instrument, instrument.science_chips)
        xlim, ylim = ((-limits, limits), (-limits, limits)) if limits else (axes["xlim"], axes["ylim"])
        tools = "pan,wheel_zoom,box_zoom,reset,save" + (",tap,box_select" if selectable else "")
        self.figure = _new_figure(name=name, frame_width=plots.MOSAIC_FRAME, frame_height=plots.MOSAIC_FRAME,
                                  x_range=Range1d(*xlim), y_range=Range1d(*ylim), x_axis_label=axes["xlabel"],
                                  y_axis_label=axes["ylabel"], tools=tools)
        segments, labels = plots.whisker_frame(None, scale=1.0, key_e=key_e, instrument=instrument, chips=(),
                                               color=color)
        self.segments = ColumnDataSource(segments)
        self.labels = ColumnDataSource(labels)
        drawn = self.figure.segment("X", "Y", "X1", "Y1", source=self.segments, line_color="color",
                                    line_width="width")
        self.figure.text("X", "Y", text="text", source=self.labels, text_color="tcolor", text_font_size="13pt",
                         text_align="center", text_baseline="middle")
        self.figure.add_tools(HoverTool(renderers=[drawn], tooltips=tooltips))
        self.points = None
        if selectable:
            self.points = ColumnDataSource(plots.star_point_frame(None, instrument=instrument, chips=()))
            self.figure.scatter("X", "Y", source=self.points, **_POINTS)

    def update(self, table, *, scale, chips, title):
        """Draw the whiskers of ``table`` (rows on ``chips``) at ``scale`` plot pixels per
        unit ``|e|`` under ``title``."""
        segments, labels = plots.whisker_frame(table, scale=scale, key_e=self.key_e, instrument=self.instrument,
                                               chips=chips, e1=self.e1, e2=self.e2, color=self.color)
        self.segments.data, self.labels.data = inline_columns(segments), inline_columns(labels)
        presentation.set_title(self.figure, title)

    def show_points(self, table, *, chips):
        """Put the selectable markers at the stars of ``table`` on ``chips`` (its ``row``
        column: each marker's row of ``table``); the selection is cleared."""
        self.points.selected.indices = []
        self.points.data = inline_columns(plots.star_point_frame(table, instrument=self.instrument, chips=chips))

    def on_select(self, callback):
        """``callback(rows)`` when the selection changes: the selected markers' rows of the
        table given to :meth:`show_points`."""
        def selected(_attr, _old, indices):
            row = np.asarray(self.points.data["row"], int)
            callback([int(row[i]) for i in indices if 0 <= i < row.size])
        self.points.selected.on_change("indices", selected)


class StampStrip:
    """The selected stars' stamps side by side (:func:`dashboard.plots.stamp_image`), each
    divided by its peak, in one Bokeh image whose data are replaced in place.

    Parameters
    ----------
    name : str
        Bokeh figure name.
    """

    def __init__(self, *, name):
        n, size = plots.STRIP_STAMPS, plots.STAMP_SIZE
        self.figure = _new_figure(name=name, frame_width=n * 56, frame_height=56,
                                  x_range=Range1d(-0.5, n * size - 0.5), y_range=Range1d(-0.5, size - 0.5),
                                  tools="pan,wheel_zoom,box_zoom,reset,save")
        self.figure.yaxis.visible = False
        self.figure.xaxis.axis_label = "column"
        self.source = ColumnDataSource({"image": [plots.stamp_image([])]})
        image = self.figure.image("image", source=self.source, x=-0.5, y=-0.5, dw=n * size, dh=size,
                                  color_mapper=LinearColorMapper(palette="Viridis256", low=0.0, high=1.0))
        self.figure.add_tools(HoverTool(renderers=[image], tooltips=[("x in the strip", "$x{0} px"),
                                                                     ("flux / peak", "@image{0.000}")]))

    def update(self, stamps, title):
        """Show ``stamps`` (2-D arrays, the first :data:`~dashboard.plots.STRIP_STAMPS`) under ``title``."""
        self.source.data = {"image": [plots.stamp_image(stamps)]}
        presentation.set_title(self.figure, title)


class RhoFigure:
    """rho_n (xi_+) against separation for both PSF-field models, with 1-sigma bars: per
    model a line, error bars and points (hover: the model, the statistic's physical name with
    its value and error, the bin, the star pairs), on a log separation axis with a zero line;
    the title is the statistic's formula (its name is in the hover).

    Parameters
    ----------
    rho : int
        1 ... 5.
    name : str
        Bokeh figure name.
    """

    def __init__(self, rho, *, name):
        self.rho = rho
        self.figure = _new_figure(name=name, width=430, height=300, x_axis_type="log",
                                  tools="pan,wheel_zoom,box_zoom,reset,save", x_axis_label="separation (px)",
                                  y_axis_label=f"rho{rho} (xi+)")
        self.figure.xgrid.visible = self.figure.ygrid.visible = True
        self.figure.add_layout(Span(location=0, dimension="width", line_color="#999999", line_width=1))
        self.lines, self.bars, self.points = {}, {}, {}
        for which in MODELS:
            color, label = qa_plots.MODEL_COLORS[which], qa_plots.MODEL_LABELS[which]
            self.lines[which] = ColumnDataSource({"r": [], "xip": []})
            self.bars[which] = ColumnDataSource({"r": [], "low": [], "high": []})
            self.points[which] = ColumnDataSource(qa_plots.rho_points(None, rho, which))
            self.figure.line("r", "xip", source=self.lines[which], color=color, line_width=2, legend_label=label)
            self.figure.segment("r", "low", "r", "high", source=self.bars[which], color=color)
            points = self.figure.scatter("r", "xip", source=self.points[which], color=color, size=6)
            self.figure.add_tools(HoverTool(renderers=[points], tooltips=[
                ("PSF model", label), (RHO_NAMES[rho], "@xip{0.00e0} ± @err{0.0e0}"),
                ("separation", "@r_min{0.0} - @r_max{0.0} px"), ("star pairs", "@npairs{0}")]))
        self.figure.legend.location = "top_right"
        self.figure.legend.label_text_font_size = "8pt"
        self.figure.title.text_font_size = "9pt"
        presentation.set_title(self.figure, RHO_NAMES[rho].split(":")[0])

    def update(self, table):
        """Draw the rows of ``table`` (:func:`ksbcore.psfqa.model_rho`, or None: nothing)."""
        for which in MODELS:
            points = qa_plots.rho_points(table, self.rho, which)
            self.points[which].data = inline_columns(points)
            self.lines[which].data = inline_columns({"r": points["r"], "xip": points["xip"]})
            self.bars[which].data = inline_columns({"r": points["r"], "low": points["xip"] - points["err"],
                                                    "high": points["xip"] + points["err"]})


class WhatIfImage:
    """The what-if galaxy as rendered (``data[y, x]``, pixels), divided by its peak, in one
    Bokeh image whose data and ranges are replaced in place (the stamp's size follows the
    galaxy's).  Its download is the pixels: ``x_px, y_px`` and ``f`` (flux / peak).

    Parameters
    ----------
    name : str
        Bokeh figure name.
    """

    def __init__(self, *, name):
        self.figure = _new_figure(name=name, frame_width=260, frame_height=260, x_range=Range1d(-0.5, 0.5),
                                  y_range=Range1d(-0.5, 0.5), tools="pan,wheel_zoom,box_zoom,reset,save",
                                  x_axis_label="x (px)", y_axis_label="y (px)")
        self.source = ColumnDataSource({"image": [np.zeros((1, 1))], "dw": [1.0], "dh": [1.0]})
        mapper = LinearColorMapper(palette="Magma256", low=0.0, high=1.0)
        image = self.figure.image("image", x=-0.5, y=-0.5, dw="dw", dh="dh", source=self.source,
                                  color_mapper=mapper)
        self.figure.add_layout(ColorBar(color_mapper=mapper, title="flux / peak"), "right")
        self.figure.add_tools(HoverTool(renderers=[image], tooltips=[
            ("x", "$x{0.0} px"), ("y", "$y{0.0} px"), ("flux / peak", "@image{0.000}")]))
        export.provide(self.figure, self.table, what=lambda: f"{self.figure.title.text}: pixels, flux / peak")

    def update(self, image, title):
        """Show ``image`` (2-D, ``data[y, x]``) under ``title``."""
        image = np.asarray(image, float)
        peak = np.nanmax(image) if image.size else 1.0
        ny, nx = image.shape
        self.source.data = {"image": [image / (peak or 1.0)], "dw": [float(nx)], "dh": [float(ny)]}
        self.figure.x_range.update(start=-0.5, end=nx - 0.5)
        self.figure.y_range.update(start=-0.5, end=ny - 0.5)
        presentation.set_title(self.figure, title)

    def table(self):
        """The pixels shown: one row per pixel, ``x_px, y_px`` (pixel centres) and ``f``."""
        image = np.asarray(self.source.data["image"][0], float)
        y, x = np.indices(image.shape)
        return Table({"x_px": x.ravel(), "y_px": y.ravel(), "f": image.ravel()})


#: The what-if stage plot's layers: the stages table's column suffix, its legend label and
#: how it is drawn (measured: e1 circles, e2 squares).
_STAGE_LAYERS = (("", "measured", {"size": 11}),
                 ("_ideal", "exact (weighted Gaussian)", {"size": 22, "marker": "dash", "line_width": 3}),
                 ("_comb", "eq:comb (unweighted, first order)", {"size": 12, "marker": "x", "line_width": 2}))


class WhatIfStages:
    """The what-if galaxy's measured ellipticity at each correction stage against the
    predictions: measured values as markers, the exact weighted Gaussian as dashes, the
    paper's eq:comb as crosses, per component, on a categorical stage axis; the data are
    replaced in place.  Its download is the stages table itself.

    Parameters
    ----------
    name : str
        Bokeh figure name.
    """

    def __init__(self, *, name):
        self.figure = _new_figure(name=name, width=560, height=440, x_range=FactorRange(),
                                  tools="pan,wheel_zoom,box_zoom,reset,save", x_axis_label="correction stage",
                                  y_axis_label="ellipticity component")
        self.figure.xgrid.visible = self.figure.ygrid.visible = True
        self.sources, items = {}, []
        for index, comp in enumerate(("e1", "e2")):
            for suffix, label, style in _STAGE_LAYERS:
                style = {"marker": "circle" if index == 0 else "square", **style}
                source = self.sources[comp + suffix] = ColumnDataSource({"stage": [], "value": []})
                drawn = self.figure.scatter("stage", "value", source=source, color=plots.PALETTE[index], **style)
                self.figure.add_tools(HoverTool(renderers=[drawn], tooltips=[
                    ("stage", "@stage"), (f"{comp} {label}", "@value{+0.0000}")]))
                items.append(LegendItem(label=f"{comp} {label}", renderers=[drawn]))
        self.figure.add_layout(Legend(items=items, ncols=2, location="center"), "below")
        self.stages = Table()
        export.provide(self.figure, lambda: self.stages.copy(), what=lambda: self.figure.title.text)

    def update(self, stages, title):
        """Draw ``stages`` (:func:`ksbcore.whatif.what_if`'s: ``stage`` and ``e1, e2`` with their
        ``_ideal`` and ``_comb`` predictions) under ``title``."""
        self.stages = Table(stages)
        names = [str(s) for s in stages["stage"]]
        self.figure.x_range.factors = names
        for column, source in self.sources.items():
            source.data = inline_columns({"stage": names, "value": np.asarray(stages[column], float)})
        presentation.set_title(self.figure, title)
