"""Pure plot functions: tables in, HoloViews objects (or the columns a plain Bokeh
figure draws) out.

No state, no physics: every number plotted comes from :mod:`ksbcore` through
:mod:`dashboard.views`; the only computation here is drawing geometry (where a
whisker starts and ends).  Each function returns an element or an overlay with
the same layers whatever the data, so that a ``hv.DynamicMap`` built on it
updates its Bokeh figure in place (zoom survives a control change).  The
figures every page or the PSF tabs draw many of are plain Bokeh figures whose
data are replaced in place, drawn from the columns made here: the whisker
plots and the stamp strip (:mod:`dashboard.figures`, from :func:`whisker_frame`,
:func:`star_point_frame` and :func:`stamp_image`), the rotated-ellipticity
profiles, which every cheap control changes
(:class:`dashboard.profiles.ProfileFigure`), and the fig:e_rotate sketches.

Conventions are those of :mod:`ksbcore.conventions`: chip pixels are 0-based
``(x, y)`` = (column, row); ``e1, e2`` are ellipticities (distortions), never
shears.  Whiskers are spin-2 headless segments: position angle
``atan2(e2, e1) / 2`` counter-clockwise from the chip's +x axis, length
proportional to ``|e|``, drawn in the chevron frame of fig:wf_shear
(:meth:`ksbcore.instrument.Instrument.chip_to_mosaic` of the data set's
instrument, which also gives the chip outlines and the plot range).

Every figure gets a Bokeh ``name`` (``plot.state.name``) so that browser tests
and benchmarks can find its data in the Bokeh document.
"""

import numpy as np
import holoviews as hv
import holoviews.plotting.bokeh  # noqa: F401  (registers the Bokeh backend for .opts)
import pandas as pd
from bokeh.plotting import figure

from ksbcore.shapes import axis_ratio

from . import presentation

# Okabe & Ito (2008) colour-blind-safe palette.
PALETTE = ("#0072B2", "#D55E00", "#009E73", "#CC79A7", "#E69F00", "#56B4E9", "#F0E442", "#000000")
MOSAIC_FRAME = 430  # screen px of a chevron plot's (square) frame
PROFILE_WIDTH = 460  # screen px of a profile panel
PROFILE_HEIGHT = 330
#: Screen px of a rotated-ellipticity profile figure: it is as wide as its place in the page (at
#: least the minimum width: frame, axes and the legend outside on the right), this high.
PROFILE_MIN_WIDTH, PROFILE_FIGURE_HEIGHT = 440, 340
#: CSS of a figure's pane in a FlexBox: it grows from this basis, two to a row where they fit.
FLEX_ITEM = {"flex": "1 1 460px"}



def _mosaic_dimensions(instrument):
    return (hv.Dimension("X", label="mosaic X", unit=instrument.mosaic_unit),
            hv.Dimension("Y", label="mosaic Y", unit=instrument.mosaic_unit))


def mosaic_axes(instrument, chips):
    """Plot options of a mosaic plot of ``chips``: the square range that holds
    them (:meth:`ksbcore.instrument.Instrument.mosaic_bounds`) and the axis labels."""
    xlim, ylim = instrument.mosaic_bounds(chips)
    unit = instrument.mosaic_unit
    return {"xlim": xlim, "ylim": ylim, "xlabel": f"mosaic X ({unit})", "ylabel": f"mosaic Y ({unit})"}
_R = hv.Dimension("r", label="radius from chip centre", unit="px")


def named(name):
    """A HoloViews hook that names the Bokeh figure (for tests) and draws it on
    a 2-D canvas: HoloViews' default WebGL backend leaves whole tabs unpainted
    in browsers without a GPU (headless Chromium) once an image shares the
    page, and these plots are small enough for the canvas.  In presentation
    mode it also makes the figure's text large (:mod:`dashboard.presentation`)."""
    def hook(plot, element):
        plot.state.name = name
        plot.state.output_backend = "canvas"
        if plot.state.frame_width is not None and plot.state.width is None:
            # sized by its frame: its outer size follows from the frame and the axes.  Panel's
            # default "fixed" asks for a width and height too (Bokeh's W-1005 in the server log).
            plot.state.sizing_mode = None
        # HoloViews sets its own fonts on every update: large again in presentation mode
        if presentation.is_large(plot.state.document):
            presentation.style_figure(plot.state, True)
    return hook


def _column(table, name, fill=np.nan):
    if table is None or name not in getattr(table, "colnames", getattr(table, "columns", ())):
        return np.full(0 if table is None else len(table), fill, dtype=float)
    return np.asarray(table[name], dtype=float)


# --- whiskers ----------------------------------------------------------------

def whisker_segments(chip, x, y, e1, e2, scale, *, instrument):
    """Start and end points of spin-2 whiskers in the chevron frame.

    Parameters
    ----------
    chip, x, y : array_like
        Chip numbers and 0-based chip pixels.
    e1, e2 : array_like
        Ellipticity in the chip frame.
    scale : float
        Whisker length per unit ``|e|``, pixels of the plot frame.
    instrument : ksbcore.instrument.Instrument
        Places the chips in the plot frame.

    Returns
    -------
    dict of ndarray
        ``X, Y`` (centre), ``X0, Y0, X1, Y1`` (ends), ``e`` (``|e|``),
        ``angle_deg`` (position angle in the plot frame, degrees).
        A non-finite ellipticity gives a zero-length whisker.
    """
    chip = np.asarray(chip, dtype=int)
    e1, e2 = np.asarray(e1, float), np.asarray(e2, float)
    if chip.size == 0:
        empty = np.zeros(0)
        return {k: empty for k in ("X", "Y", "X0", "Y0", "X1", "Y1", "e", "angle_deg")}
    X, Y = instrument.chip_to_mosaic(chip, np.asarray(x, float), np.asarray(y, float))
    turn = np.zeros(chip.shape)
    for c in np.unique(chip):
        turn[chip == c] = np.deg2rad(instrument.mosaic_angle_deg(int(c)))
    modulus = np.hypot(e1, e2)
    angle = axis_ratio(e1, e2)[1] + turn  # the major axis
    half = np.where(np.isfinite(modulus), 0.5 * scale * modulus, 0.0)
    angle = np.where(np.isfinite(angle), angle, 0.0)
    dx, dy = half * np.cos(angle), half * np.sin(angle)
    return {"X": X, "Y": Y, "X0": X - dx, "Y0": Y - dy, "X1": X + dx, "Y1": Y + dy,
            "e": modulus, "angle_deg": np.rad2deg(angle)}


def _chip_outlines(instrument, chips):
    """Chip edges as segments and chip names at the centres, plot frame."""
    edges, labels = [], []
    for c in chips:
        X, Y = instrument.chip_outline(c)
        edges += [(X[k], Y[k], X[k + 1], Y[k + 1]) for k in range(4)]
        xc, yc = instrument.chip_center(c)
        Xc, Yc = instrument.chip_to_mosaic(np.array([c]), np.array([xc]), np.array([yc]))
        labels.append((float(Xc[0]), float(Yc[0]), instrument.chip_name(c)))
    return np.array(edges).reshape(-1, 4), labels


#: Hover text of a whisker: what a user knows (chip pixels, ellipticity), not the drawing's columns.
WHISKER_TOOLTIPS = [("chip", "@chip{0}"), ("x", "@x{0.0} px"), ("y", "@y{0.0} px"), ("e1", "@e1{+0.0000}"),
                    ("e2", "@e2{+0.0000}"), ("|e|", "@e{0.0000}")]
#: The same for a residual field (star - model): the values are differences, and say so.
RESIDUAL_TOOLTIPS = [*WHISKER_TOOLTIPS[:3], ("Δe1 (star - model)", "@e1{+0.0000}"),
                     ("Δe2 (star - model)", "@e2{+0.0000}"), ("|Δe|", "@e{0.0000}")]
_OUTLINE_COLOR, _OUTLINE_WIDTH = "#999999", 1.0
#: Where the scale key sits, as fractions of the mosaic range (upper right: for WFPC2, where PC1
#: would be, which is not drawn).
_KEY_AT = (0.75, 0.73)


def whisker_frame(table, *, scale, key_e, instrument, chips, e1="e1", e2="e2", color=PALETTE[0]):
    """What a whisker plot of an ellipticity field on the WF chevron draws
    (fig:wf_shear style): its segments and its text.

    Parameters
    ----------
    table : astropy.table.Table or None
        Columns ``chip, x, y`` (0-based chip pixels) and the two ellipticity
        columns named by ``e1``, ``e2``.  Rows on chips outside ``chips`` are
        not drawn.
    scale : float
        Whisker length per unit ``|e|``, plot pixels.
    key_e : float
        Ellipticity of the scale key whisker.
    instrument : ksbcore.instrument.Instrument
        Places the chips (:meth:`~ksbcore.instrument.Instrument.chip_to_mosaic`).
    chips : sequence of int
        Chips drawn (outlines always show every science chip).
    e1, e2 : str
        The ellipticity columns.
    color : str
        Whisker colour.

    Returns
    -------
    segments, labels : dict of ndarray
        ``segments``: the whiskers, then the chip edges and the scale key, told
        apart by the ``kind`` column ("whisker", "edge", "key"); start ``X, Y``
        and end ``X1, Y1`` in the plot frame, ``chip, x, y, e1, e2, e``
        (``|e|``; NaN for edges and key), ``color`` and ``width`` (line width,
        screen px).  ``labels``: ``X, Y, text, tcolor`` of the chip names and
        the key's value.
    """
    if table is None or len(table) == 0:
        chip = x = y = a = b = np.zeros(0)
    else:
        keep = np.isin(np.asarray(table["chip"]), list(chips))
        chip = np.asarray(table["chip"])[keep]
        x, y = _column(table, "x")[keep], _column(table, "y")[keep]
        a, b = _column(table, e1)[keep], _column(table, e2)[keep]
    seg = whisker_segments(chip, x, y, a, b, scale, instrument=instrument)
    edges, names = _chip_outlines(instrument, instrument.science_chips)
    axes = mosaic_axes(instrument, instrument.science_chips)
    lo, side = axes["xlim"][0], axes["xlim"][1] - axes["xlim"][0]
    key_x, key_y = lo + _KEY_AT[0] * side, axes["ylim"][0] + _KEY_AT[1] * side
    length = key_e * scale
    n, m = len(seg["X0"]), len(edges)
    nan = np.full(m + 1, np.nan)
    segments = {
        "X": np.concatenate([seg["X0"], edges[:, 0], [key_x - length / 2]]),
        "Y": np.concatenate([seg["Y0"], edges[:, 1], [key_y]]),
        "X1": np.concatenate([seg["X1"], edges[:, 2], [key_x + length / 2]]),
        "Y1": np.concatenate([seg["Y1"], edges[:, 3], [key_y]]),
        "chip": np.concatenate([np.asarray(chip, float), nan]), "x": np.concatenate([x, nan]),
        "y": np.concatenate([y, nan]), "e1": np.concatenate([a, nan]), "e2": np.concatenate([b, nan]),
        "e": np.concatenate([seg["e"], nan]),
        "kind": np.array(["whisker"] * n + ["edge"] * m + ["key"]),
        "color": np.array([color] * n + [_OUTLINE_COLOR] * m + ["#000000"]),
        "width": np.concatenate([np.full(n, 1.6), np.full(m, _OUTLINE_WIDTH), [2.5]]),
    }
    labels = {"X": np.array([v[0] for v in names] + [key_x]),
              "Y": np.array([v[1] for v in names] + [key_y + 0.05 * side]),
              "text": np.array([v[2] for v in names] + [f"|e| = {key_e:g}"]),
              "tcolor": np.array(["#bbbbbb"] * len(names) + ["#000000"])}
    return segments, labels


def whiskers(table, *, scale, key_e, title, name, instrument, chips, e1="e1", e2="e2", color=PALETTE[0],
             label="whiskers", tooltips=WHISKER_TOOLTIPS):
    """:func:`whisker_frame` as a HoloViews overlay, for a plot that overlays it on another
    HoloViews element (the survey's raster); every other whisker plot is a
    :class:`dashboard.figures.WhiskerFigure` (plain Bokeh, ten times cheaper to build).

    Parameters are those of :func:`whisker_frame`, and ``title, name`` (plot title, which names
    the paper's figure, and Bokeh figure name), ``label`` (the segments' layer) and
    ``tooltips`` (hover text: :data:`WHISKER_TOOLTIPS`, or :data:`RESIDUAL_TOOLTIPS`).

    Returns
    -------
    hv.Overlay
        One ``hv.Segments`` and one ``hv.Labels`` (two layers only, so that an update is cheap).
    """
    segments, text = whisker_frame(table, scale=scale, key_e=key_e, instrument=instrument, chips=chips, e1=e1,
                                   e2=e2, color=color)
    axes = mosaic_axes(instrument, instrument.science_chips)
    dims = _mosaic_dimensions(instrument)
    segments = hv.Segments(pd.DataFrame(segments), kdims=[*dims, "X1", "Y1"],
                           vdims=["chip", "x", "y", "e1", "e2", "e", "kind", "color", "width"], label=label).opts(
        color="color", line_width="width", tools=["hover"], hover_tooltips=tooltips)
    labels = hv.Labels(pd.DataFrame(text), kdims=list(dims), vdims=["text", "tcolor"]).opts(
        text_color="tcolor", text_font_size="13pt")
    return (segments * labels).opts(
        hv.opts.Overlay(title=title, frame_width=MOSAIC_FRAME, frame_height=MOSAIC_FRAME, show_legend=False,
                        hooks=[named(name)], toolbar="right", **axes))


def star_point_frame(table, *, instrument, chips):
    """Where the selectable star markers go: ``X, Y`` (plot frame), ``chip`` and
    ``row`` (the star's row of ``table``), for the stars of ``table`` on ``chips``."""
    if table is None or len(table) == 0:
        return {"X": np.zeros(0), "Y": np.zeros(0), "row": np.zeros(0, int), "chip": np.zeros(0, int)}
    rows = np.flatnonzero(np.isin(np.asarray(table["chip"]), list(chips)))
    chip = np.asarray(table["chip"])[rows]
    X, Y = instrument.chip_to_mosaic(chip, _column(table, "x")[rows], _column(table, "y")[rows])
    return {"X": X, "Y": Y, "row": rows, "chip": chip}


# --- PSF QA ------------------------------------------------------------------

def residual_scatter(x, de1, de2, *, xlabel, title, name, x_tooltip=("magnitude", "@x{0.00} mag")):
    """Residual ellipticity (star - model) of each star against a quantity.

    Parameters
    ----------
    x : array_like
        Abscissa per star (e.g. magnitude).
    de1, de2 : array_like
        Residual ellipticity components.
    xlabel : str
        Axis label, with units.
    x_tooltip : (str, str)
        Hover name and value of the abscissa.

    Returns
    -------
    hv.Overlay
        Two ``hv.Scatter`` (de1, de2) and a zero line.
    """
    x = np.asarray(x, float)
    xdim = hv.Dimension("x", label=xlabel)
    ydim = hv.Dimension("de", label="residual e (star - model)")
    s1 = hv.Scatter(pd.DataFrame({"x": x, "de": np.asarray(de1, float)}), xdim, ydim, label="e1").opts(
        color=PALETTE[0], size=4, alpha=0.6, tools=["hover"],
        hover_tooltips=[x_tooltip, ("Δe1 (star - model)", "@de{+0.0000}")])
    s2 = hv.Scatter(pd.DataFrame({"x": x, "de": np.asarray(de2, float)}), xdim, ydim, label="e2").opts(
        color=PALETTE[1], size=4, alpha=0.6, marker="triangle", tools=["hover"],
        hover_tooltips=[x_tooltip, ("Δe2 (star - model)", "@de{+0.0000}")])
    return (hv.HLine(0).opts(color="#999999") * s1 * s2).opts(
        hv.opts.Overlay(title=title, width=PROFILE_WIDTH, height=PROFILE_HEIGHT, legend_position="top_right",
                        hooks=[named(name)], show_grid=True, xlabel=xlabel, ylabel="residual e (star - model)"))


def order_curve(table, *, title, name):
    """RMS residual ellipticity against the PSF fit order (fit and held out).

    Parameters
    ----------
    table : astropy.table.Table or DataFrame
        Columns ``order``, ``rms_fit``, ``rms_heldout`` (and optional
        ``rms_heldout_err``); dimensionless.

    Returns
    -------
    hv.Overlay
    """
    order = _column(table, "order")
    fit, held = _column(table, "rms_fit"), _column(table, "rms_heldout")
    err = _column(table, "rms_heldout_err", 0.0) if len(order) else np.zeros(0)
    odim = hv.Dimension("order", label="polynomial fit order")
    rdim = hv.Dimension("rms", label="rms residual |e| (star - model)")
    frame_fit = pd.DataFrame({"order": order, "rms": fit})
    frame_held = pd.DataFrame({"order": order, "rms": held, "err": np.nan_to_num(err)})
    return (hv.Curve(frame_fit, odim, rdim, label="fitted stars").opts(color=PALETTE[0], line_width=2)
            * hv.Scatter(frame_fit, odim, rdim).opts(color=PALETTE[0], size=6)
            * hv.Curve(frame_held, odim, [rdim, "err"], label="held out (cross-validated)").opts(
                color=PALETTE[1], line_width=2, line_dash="dashed")
            * hv.ErrorBars(frame_held[np.isfinite(frame_held["rms"])], odim, [rdim, "err"]).opts(color=PALETTE[1])).opts(
        hv.opts.Overlay(title=title, width=PROFILE_WIDTH, height=PROFILE_HEIGHT, legend_position="top_right",
                        hooks=[named(name)], show_grid=True))


# --- stamps of selected stars -----------------------------------------------

#: Stamps in a strip (:func:`stamp_image`) and their size, pixels.
STRIP_STAMPS, STAMP_SIZE = 8, 21


def stamp_image(stamps, size=STAMP_SIZE):
    """Selected star stamps side by side in one image.

    Parameters
    ----------
    stamps : sequence of 2-D arrays
        Cut-outs, ``data[y, x]``, each ``size x size`` pixels; at most the first
        :data:`STRIP_STAMPS` are drawn.  Each is divided by its peak.

    Returns
    -------
    ndarray
        ``size`` rows by ``STRIP_STAMPS * size`` columns (row 0 at the bottom, as
        the stamps' ``y``), stamp ``k`` at columns ``k * size`` to ``(k + 1) * size``;
        0 where no star is selected (an all-NaN image stops BokehJS painting the page).
    """
    strip = np.zeros((size, STRIP_STAMPS * size))
    for k, stamp in enumerate(list(stamps)[:STRIP_STAMPS]):
        stamp = np.asarray(stamp, float)
        peak = np.nanmax(stamp) if stamp.size and np.isfinite(stamp).any() else 1.0
        h, w = min(stamp.shape[0], size), min(stamp.shape[1], size)
        strip[:h, k * size:k * size + w] = stamp[:h, :w] / (peak if peak > 0 else 1.0)
    return strip


# --- shear -------------------------------------------------------------------

def shear_comparison(shear, *, title, name):
    """Recovered shear per chip against the simulation's input shear.

    Parameters
    ----------
    shear : astropy.table.Table
        ``shear.ecsv`` rows: ``pointing, chip, n, G, gamma1, gamma2,
        gamma1_err, gamma2_err`` and ``gamma1_true, gamma2_true`` (without
        them the input axis shows 0).

    Returns
    -------
    hv.Overlay
        The line recovered = input, and for each component points with 1-sigma
        error bars.
    """
    tdim = hv.Dimension("true", label="input shear gamma_i (simulation truth)")
    rdim = hv.Dimension("recovered", label="recovered shear gamma_i")
    layers = []
    span = [0.0]
    for index, comp in enumerate(("gamma1", "gamma2")):
        true = _column(shear, comp + "_true", 0.0)
        if shear is not None and comp + "_true" not in shear.colnames:
            true = np.zeros(len(shear))
        rec, err = _column(shear, comp), _column(shear, comp + "_err")
        span += [np.nanmax(np.abs(true), initial=0), np.nanmax(np.abs(rec) + np.nan_to_num(err), initial=0)]
        frame = pd.DataFrame({"true": true, "recovered": rec, "err": err,
                              "pointing": [str(p) for p in (shear["pointing"] if shear is not None and len(shear) else [])],
                              "chip": _column(shear, "chip")})
        color = PALETTE[index]
        # bars of the measured values only (HoloViews' range of all-NaN bars warns in the server log)
        measured = np.isfinite(frame["recovered"]) & np.isfinite(frame["err"])
        layers.append(hv.ErrorBars(frame[measured], tdim, [rdim, "err"]).opts(color=color, alpha=0.7))
        layers.append(hv.Scatter(frame, tdim, [rdim, "err", "pointing", "chip"], label=comp).opts(
            color=color, size=7, marker="circle" if index == 0 else "square", tools=["hover"],
            hover_tooltips=[("pointing", "@pointing"), ("chip", "@chip{0}"), (f"{comp} input", "@true{+0.0000}"),
                            (f"{comp} recovered", "@recovered{+0.0000} ± @err{0.0000}")]))
    lim = 1.15 * max(span) or 0.05
    diag = hv.Curve(([-lim, lim], [-lim, lim]), tdim, rdim, label="recovered = input").opts(
        color="#777777", line_dash="dashed")
    return hv.Overlay([diag, *layers]).opts(hv.opts.Overlay(
        title=title, width=520, height=460, legend_position="top_left", hooks=[named(name)], show_grid=True,
        xlim=(-lim, lim), ylim=(-lim, lim)))


# --- validity error model ----------------------------------------------------

def validity_panel(table, column, *, title, name, ylabel):
    """One panel of fig:errors: a quantity against ellipticity, one curve per size.

    Parameters
    ----------
    table : astropy.table.Table or DataFrame
        Long form: columns ``d`` (px), ``e`` (unweighted ellipticity modulus)
        and ``column``.
    column : str
        ``"de0_1"``, ``"de0_2"``, ``"f"`` or ``"h"``.

    Returns
    -------
    hv.Overlay
        One ``hv.Curve`` per galaxy size ``d``.
    """
    edim = hv.Dimension("e", label="galaxy ellipticity |e| (unweighted)")
    vdim = hv.Dimension(column, label=ylabel)
    layers = [hv.HLine(0).opts(color="#999999")]
    if table is not None and len(table):
        d = _column(table, "d")
        for index, size in enumerate(np.unique(d)):
            sel = d == size
            frame = pd.DataFrame({"e": _column(table, "e")[sel], column: _column(table, column)[sel]})
            layers.append(hv.Curve(frame, edim, vdim, label=f"d = {size:g} px").opts(
                color=PALETTE[index % len(PALETTE)], line_width=2))
    return hv.Overlay(layers).opts(hv.opts.Overlay(
        title=title, width=PROFILE_WIDTH, height=PROFILE_HEIGHT, legend_position="bottom_left",
        hooks=[named(name)], show_grid=True, xlabel="galaxy ellipticity |e| (unweighted)", ylabel=ylabel,
        framewise=True))


# --- teaching ----------------------------------------------------------------

def e_rotate_ellipses(e1r, e2r, *, rotate, chip_shape):
    """Outlines of ellipses on two rings around a chip centre, all with one rotated
    ellipticity (fig:e_rotate).

    Parameters
    ----------
    e1r, e2r : float
        The rotated ellipticity every ellipse has.
    rotate : callable
        ``rotate(e1r, e2r, polar_angle) -> (e1, e2)``, the inverse of
        :func:`ksbcore.shapes.rotate_ellipticity`
        (:func:`ksbcore.shapes.ellipticity_from_rotated`).
    chip_shape : (int, int)
        ``(nx, ny)`` pixels of the chip drawn (the instrument's).

    Returns
    -------
    xs, ys : list of ndarray
        One closed outline per ellipse (24: 8 on the inner ring, 16 on the outer), chip pixels.
    """
    nx, ny = chip_shape
    size = min(nx, ny)
    xc, yc = (nx - 1) / 2, (ny - 1) / 2
    xs, ys = [], []
    t = np.linspace(0, 2 * np.pi, 49)
    for radius, count in ((0.1875 * size, 8), (0.375 * size, 16)):
        p = np.arange(count) * 2 * np.pi / count
        e1, e2 = rotate(np.full(count, e1r), np.full(count, e2r), p)
        q, angles = axis_ratio(e1, e2)
        for pk, ratio, angle in zip(p, q, angles):
            major = 0.0375 * size
            u, v = major * np.cos(t), major * ratio * np.sin(t)
            cx, cy = xc + radius * np.cos(pk), yc + radius * np.sin(pk)
            xs.append(cx + u * np.cos(angle) - v * np.sin(angle))
            ys.append(cy + u * np.sin(angle) + v * np.cos(angle))
    return xs, ys


def e_rotate_pattern(e1r, e2r, *, title, rotate, chip_shape, name="e_rotate"):
    """The fig:e_rotate sketch: :func:`e_rotate_ellipses` in the chip's outline, its
    centre marked.  A plain Bokeh figure: it never changes, and HoloViews' overlay of
    three layers cost a session ~0.1 s a sketch to build (four on the teaching tab).

    Parameters are :func:`e_rotate_ellipses`'s, and the figure's ``title`` and Bokeh ``name``.
    """
    nx, ny = chip_shape
    margin = 0.075 * min(nx, ny)
    fig = figure(title=title, name=name, frame_width=220, frame_height=220, toolbar_location=None,
                 x_range=(-margin, nx + margin), y_range=(-margin, ny + margin), output_backend="canvas")
    fig.axis.visible = False
    fig.grid.visible = False
    fig.line([-0.5, nx - 0.5, nx - 0.5, -0.5, -0.5], [-0.5, -0.5, ny - 0.5, ny - 0.5, -0.5], color="#888888",
             line_dash="dotted")
    fig.scatter([(nx - 1) / 2], [(ny - 1) / 2], marker="x", size=6, color="black")
    xs, ys = e_rotate_ellipses(e1r, e2r, rotate=rotate, chip_shape=chip_shape)
    fig.multi_line(xs, ys, color=PALETTE[0], line_width=2)
    return fig


def validity_constant(table, *, title, name):
    """fig:errors (a): the constant term Delta e_i(0) against galaxy size d.

    Parameters
    ----------
    table : Table
        :func:`ksbcore.diagnostics.validity_errors` output (``d, de0_1, de0_2``).
    """
    ddim = hv.Dimension("d", label="galaxy size d", unit="px")
    vdim = hv.Dimension("de0", label="Delta e_i(0)")
    d = _column(table, "d")
    sizes, first = np.unique(d, return_index=True) if d.size else (np.zeros(0), np.zeros(0, int))
    layers = [hv.HLine(0).opts(color="#999999")]
    for index, comp in enumerate(("de0_1", "de0_2")):
        frame = pd.DataFrame({"d": sizes, "de0": _column(table, comp)[first] if d.size else np.zeros(0)})
        layers.append(hv.Curve(frame, ddim, vdim, label=f"Delta e{index + 1}(0)").opts(
            color=PALETTE[index], line_width=2))
        layers.append(hv.Scatter(frame, ddim, vdim).opts(color=PALETTE[index], size=6))
    return hv.Overlay(layers).opts(hv.opts.Overlay(
        title=title, width=PROFILE_WIDTH, height=PROFILE_HEIGHT, legend_position="top_right",
        hooks=[named(name)], show_grid=True, xlabel="galaxy size d (px)", ylabel="Delta e_i(0)",
        framewise=True))
