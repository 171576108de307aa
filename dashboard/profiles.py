"""Rotated-ellipticity profiles against radius (fig:inst, fig:er_*, fig:correction_*),
drawn with Bokeh directly so that a control change replaces their data in place
(see :class:`ProfileFigure`).  No physics: the profile tables come from
:func:`ksbcore.diagnostics.radial_profile` through :mod:`dashboard.views`."""

import numpy as np
from bokeh.models import ColumnDataSource, DataRange1d, HoverTool, Legend, LegendItem, Range1d
from astropy.table import Table
from bokeh.plotting import figure

from . import export
from .bound import inline_columns
from .plots import PALETTE, PROFILE_FIGURE_HEIGHT, PROFILE_MIN_WIDTH, _column

_PROFILE_LABELS = {"e1r": "<e1r> (radial +, tangential -)", "e2r": "<e2r> (anti-clockwise swirl +)"}


def profile_data(curves, component, rmax=None):
    """The columns of a rotated-ellipticity profile figure.

    Parameters
    ----------
    curves : sequence of dict
        One per sample, keys ``label`` (legend), ``table`` (a
        :func:`ksbcore.diagnostics.radial_profile` table: ``r, e1r, e2r,
        e1r_err, e2r_err, n``, or None to draw nothing for that sample),
        optional ``color``, ``dash`` (a Bokeh dash pattern: "solid",
        default, for measurements; "dashed", "dotdash", ... for models and
        limits) and ``errors`` (default True).
    component : {"e1r", "e2r"}
        Which rotated component to plot.
    rmax : float, optional
        End of the zero line, pixels (the chips' corner radius; default the
        largest radius drawn).

    Returns
    -------
    solid, dashed, points, keys : dict of arrays
        Segments ``r, v, r1, v1, color``: the solid curves, their 1-sigma
        error bars (standard error of the mean in each radial bin) and the
        zero line; the other curves (models and limits, with their ``dash``
        pattern per segment); markers ``r, v, err, sample, color``, one per
        bin and sample; and the legend's keys ``sample, color, dash``, one
        per sample drawn, in the style its curve is drawn.  Empty bins (NaN)
        are not drawn.
    """
    if rmax is None:
        radii = [np.nanmax(_column(c["table"], "r")) for c in curves if c.get("table") is not None and len(c["table"])]
        rmax = max(radii, default=1.0)
    zero = {"r": [0.0], "v": [0.0], "r1": [float(rmax)], "v1": [0.0], "color": ["#999999"]}
    solid, dashed = [zero], []
    points = {"r": [], "v": [], "err": [], "sample": [], "color": []}
    keys = {"sample": [], "color": [], "dash": []}
    for index, curve in enumerate(curves):
        table = curve.get("table")
        color = curve.get("color", PALETTE[index % len(PALETTE)])
        if table is None or len(table) == 0:
            continue
        r, v = _column(table, "r"), _column(table, component)
        err = np.nan_to_num(_column(table, component + "_err"))
        ok = np.isfinite(v)
        r, v, err = r[ok], v[ok], err[ok]
        dash = curve.get("dash", "solid")
        segments = {"r": r[:-1], "v": v[:-1], "r1": r[1:], "v1": v[1:], "color": [color] * max(len(r) - 1, 0)}
        if dash == "solid":
            solid.append(segments)
        else:
            dashed.append({**segments, "dash": [dash] * len(segments["color"])})
        if len(r):
            for key, value in (("sample", curve["label"]), ("color", color), ("dash", dash)):
                keys[key].append(value)
        if curve.get("errors", True):
            solid.append({"r": r, "v": v - err, "r1": r, "v1": v + err, "color": ["#555555"] * len(r)})
        for key, values in (("r", r), ("v", v), ("err", err), ("sample", [curve["label"]] * len(r)),
                            ("color", [color] * len(r))):
            points[key].extend(values)

    def stack(parts):
        out = {k: np.concatenate([np.asarray(p[k], float) for p in parts]) if parts else np.zeros(0)
               for k in ("r", "v", "r1", "v1")}
        out["color"] = [c for p in parts for c in p["color"]]
        return out
    points = {k: (list(v) if k in ("sample", "color") else np.asarray(v, float)) for k, v in points.items()}
    dashed_data = {**stack(dashed), "dash": [d for p in dashed for d in p["dash"]]}
    return stack(solid), dashed_data, points, keys


class ProfileFigure:
    """A rotated-ellipticity profile against radius, drawn with Bokeh directly.

    The profiles change with every cheap control (stages, cuts, bins), and a
    HoloViews update of one costs ~100 ms of server time whatever its size;
    replacing the data of three Bokeh sources costs a few.  The figure is
    built once; :meth:`update` replaces its data and title in place, so zoom
    and pan survive.

    Parameters
    ----------
    component : {"e1r", "e2r"}
        Which rotated component to plot.
    name : str
        Bokeh figure name (tests and benchmarks find it by name).
    ylim : (float, float), optional
        Fixed y range; default automatic.
    rmax : float, optional
        Radius range ``0 .. rmax`` (pixels; the instrument's chip corner radius,
        :meth:`ksbcore.instrument.Instrument.corner_radius`); default automatic.
    """

    def __init__(self, component, name, ylim=None, rmax=None):
        self.component = component
        self.rmax = rmax
        label = _PROFILE_LABELS[component]
        self.figure = figure(
            # as wide as its place in the page: a wider window gives a wider frame
            name=name, sizing_mode="stretch_width", min_width=PROFILE_MIN_WIDTH, height=PROFILE_FIGURE_HEIGHT,
            output_backend="canvas",
            x_range=Range1d(0, 1.025 * rmax) if rmax else DataRange1d(start=0),
            y_range=Range1d(*ylim) if ylim else DataRange1d(),
            x_axis_label="radius from chip centre (px)", y_axis_label=label,
            tools="pan,wheel_zoom,box_zoom,reset,save", toolbar_location="right")
        self.solid = ColumnDataSource({"r": [], "v": [], "r1": [], "v1": [], "color": []})
        self.dashed = ColumnDataSource({"r": [], "v": [], "r1": [], "v1": [], "color": [], "dash": []})
        self.points = ColumnDataSource({"r": [], "v": [], "err": [], "sample": [], "color": []})
        # the legend's keys: one row per sample, drawn nowhere on the plot (NaN), in the legend as
        # its curve is drawn (line style and marker)
        self.keys = ColumnDataSource({"sample": [], "color": [], "dash": [], "r": [], "v": []})
        self.figure.segment("r", "v", "r1", "v1", source=self.solid, line_color="color", line_width=2)
        self.figure.segment("r", "v", "r1", "v1", source=self.dashed, line_color="color", line_width=2,
                            line_dash={"field": "dash"})
        markers = self.figure.scatter("r", "v", source=self.points, color="color", size=6)
        key_lines = self.figure.segment("r", "v", "r", "v", source=self.keys, line_color="color", line_width=2,
                                        line_dash={"field": "dash"})
        key_markers = self.figure.scatter("r", "v", source=self.keys, color="color", size=6)
        self.figure.add_tools(HoverTool(renderers=[markers], tooltips=[
            ("sample", "@sample"), ("r", "@r{0} px"), (component, "@v{+0.0000} ± @err{0.0000}")]))
        legend = Legend(items=[LegendItem(label={"field": "sample"}, renderers=[key_lines, key_markers])],
                        label_text_font_size="8pt", spacing=0, padding=4)
        self.figure.add_layout(legend, "right")
        export.provide(self.figure, self.table, what=lambda: f"{self.figure.title.text}: profile points "
                       f"(mean {component} and its standard error per radial bin, per sample)")

    def update(self, curves, title):
        """Draw ``curves`` (see :func:`profile_data`) under ``title``."""
        solid, dashed, points, keys = profile_data(curves, self.component, self.rmax)
        nowhere = np.full(len(keys["sample"]), np.nan)
        self.solid.data, self.dashed.data = inline_columns(solid), inline_columns(dashed)
        self.points.data = inline_columns(points)
        self.keys.data = inline_columns({**keys, "r": nowhere, "v": nowhere})
        self.figure.title.text = title

    def table(self):
        """The profile points drawn, one row per sample and radial bin:
        ``sample``, ``r`` (bin centre, px), the mean rotated component and its
        standard error (the ECSV download of the figure, :mod:`dashboard.export`)."""
        data = self.points.data
        table = Table({"sample": [str(s) for s in data["sample"]], "r": np.asarray(data["r"], float),
                       self.component: np.asarray(data["v"], float),
                       f"{self.component}_err": np.asarray(data["err"], float)})
        table["r"].unit = "pix"
        return table
