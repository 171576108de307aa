"""One way to keep a view in step with parameters: draw it now, and again on every change;
and one way to send what a server callback changed: in order."""

import panel as pn

__all__ = ["follow", "in_order"]


def in_order():
    """A context in which every change to the page, of Panel's models and of plain Bokeh
    figures alike, is sent to the browser in the order it was made.

    A server callback's changes otherwise take two roads: Panel sends its own models'
    changes itself, at once or queued while the websocket is busy, and Bokeh sends a plain
    Bokeh model's change after the callback returns.  So the change to a figure's data
    could reach the browser before the message that brings the figure, which then says
    "reference ... isn't known" (1 run in 2-3 of the browser suite under load: a tab's
    first build puts its figures in the page and then draws them).  Inside
    :func:`panel.io.unlocked` both are held and sent as one list, by Panel's road.
    """
    return pn.io.unlocked()


def follow(function, **references):
    """Call ``function(**values)`` with the current values of ``references`` (bound
    parameters, e.g. ``feed.param.chips``) now, and again whenever one of them changes."""
    function(**{k: getattr(ref.owner, ref.name) for k, ref in references.items()})
    pn.bind(function, watch=True, **references)
