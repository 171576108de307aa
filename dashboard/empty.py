"""Empty states: a one-line message in a plot's place when it has nothing true to show.

A plot with nothing to draw (no chip ticked, no correction stage ticked, no
camera distortion, no model-PSF fields, no truth table) would otherwise show
empty axes, or worse axes that look like a result (every point at x = 0 under
"simulation truth").  :func:`instead` puts the plot and a message side by
side and shows exactly one of them; the plot stays in the document (hidden),
so it updates in place and keeps its zoom when it comes back.

Each ``*_message`` function is pure: the values a plot is drawn from in, the
message (``""`` when the plot has something to show) out.  Messages are our
own text and name controls by their sidebar labels.
"""

import numpy as np
import panel as pn

from ksbcore.params import DISTORTION_NONE

from .bound import follow

#: css class of a message shown in a plot's place (tests find it by this).
CSS_CLASS = "empty-state"
_STYLE = {"border": "1px dashed #999999", "border-radius": "4px", "padding": "0 12px", "color": "#444444",
          "background": "#f7f7f7"}


def no_chip(chips):
    """Message when no chip is ticked (the plots draw the ticked chips only)."""
    return "" if list(chips) else "No chip is ticked: tick at least one under Display → Chips."


def no_stage(stages):
    """Message when no correction stage is ticked."""
    return "" if list(stages) else "No correction stage is ticked: tick one under Display → Correction stages shown."


def no_distortion(distortion_solution):
    """Message when the camera distortion correction is switched off."""
    if distortion_solution != DISTORTION_NONE:
        return ""
    return ("Camera distortion is \"none\" (PSF from stars → Camera distortion): there is no distortion "
            "field to draw.")


def no_model_psf(model_psf_by_focus):
    """Message for a data set without model-PSF fields."""
    if model_psf_by_focus:
        return ""
    return ("This data set has no model-PSF fields (kind = \"model_psf\" in its dataset.toml): there is no "
            "model PSF to show.")


def no_truth(shear):
    """Message for a data set without a truth table (no input shear to plot against)."""
    if shear is None or "gamma1_true" in shear.colnames:
        return ""
    return ("This data set has no truth table (\"truth\" in its dataset.toml): there is no input shear to "
            "plot the recovered shear against; the table below lists the recovered shear.")


def no_shear(shear):
    """Message when no shear could be measured (every chip's estimate NaN)."""
    if shear is None or not len(shear) or np.isfinite(np.asarray(shear["gamma1"], float)).any():
        return ""
    return "No chip has a shear estimate with these settings (too few galaxies pass the cuts)."


def first(*messages):
    """The first non-empty message (``""`` if none)."""
    return next((m for m in messages if m), "")


def instead(plot, message, *, width=None, **refs):
    """``plot``, or a one-line message in its place while ``message`` says so.

    Parameters
    ----------
    plot : object
        Anything Panel shows (a DynamicMap, a Bokeh pane, a layout).
    message : callable
        ``message(**values) -> str``, values of ``refs``; ``""`` shows the plot.
    width : int, optional
        Width of the message box, screen px (the plot's, so the layout keeps its place).
    **refs : param.Parameter
        Bound parameters (``feed.param.chips``, ...).

    Returns
    -------
    pn.Column
        The message pane (css class :data:`CSS_CLASS`, hidden when empty) and the plot's pane.
    """
    pane = plot if isinstance(plot, pn.viewable.Viewable) else pn.panel(plot)
    note = pn.pane.Markdown("", css_classes=[CSS_CLASS], styles=_STYLE, name="empty_state",
                            **({"width": width} if width else {"sizing_mode": "stretch_width"}))

    def update(**values):
        text = message(**values)
        note.object = text
        note.visible, pane.visible = bool(text), not text
    follow(update, **refs)
    return pn.Column(note, pane, margin=0)
