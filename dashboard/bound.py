"""One way to keep a view in step with parameters: draw it now, and again on every change;
one way to send what a server callback changed: in order; and one form for a figure's data:
short columns inline."""

import numpy as np
import panel as pn

__all__ = ["follow", "in_order", "inline_columns", "INLINE_MAX"]

#: Columns of at most this many values go to the browser inside the message (JSON lists).
INLINE_MAX = 1000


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


def inline_columns(data):
    """``data`` (a ColumnDataSource's columns) with its numpy columns of at most
    :data:`INLINE_MAX` values as lists, the values unchanged (NaN and infinities included).

    Bokeh sends every numpy column as a binary buffer, each in a websocket frame of its own
    after the message's, and the page takes them one at a time.  A profile update on the
    corrections tab was 56-59 frames (26 columns of 4-37 values); inline it is 12-15.  On the
    sample data the cheap controls' p50 went from 244 / 223 ms to 209 / 202 ms in runs
    alternated with the buffers' (``benchmarks/dashboard_latency.py --skip-new``, load 4).
    Long columns (whiskers, star markers of a survey) stay buffers: they are cheaper to encode."""
    return {k: v.tolist() if isinstance(v, np.ndarray) and v.ndim == 1 and v.size <= INLINE_MAX else v
            for k, v in data.items()}
