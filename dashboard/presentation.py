"""Presentation mode: large type for a projector, one switch for the whole page.

A lecture hall reads a projected page from 10-20 m away, where the figures'
default 10-12 pt labels and the page's 14 px text are too small.  One display
setting, ``presentation`` of :class:`dashboard.state.DashboardState` (kept in
the URL, so a lecturer can bookmark it), makes every piece of the page larger:

* the page's text (Markdown, alerts, the widgets inside the tabs): the Fast
  design's type-ramp variables on the dashboard's root (:data:`PAGE_STYLES`, by its css class),
  which every component below it reads through its shadow root;
* every Bokeh figure's title, axis labels, tick labels and legend
  (:data:`FIGURE_FONTS`): set on the figure models by :func:`style_figure`.

HoloViews re-applies its own fonts whenever it updates a figure, so
:func:`dashboard.plots.named` (the hook every HoloViews figure carries) calls
:func:`style_figure` after each update; the plain Bokeh figures (the profiles)
keep what was set.  Which documents (browser sessions) are in presentation
mode is kept here, by document, so the hook needs no reference to a session.
"""

import weakref

import panel as pn
from bokeh.models import Axis, ColorBar, Legend, Plot, Title

__all__ = ["PAGE_STYLES", "CSS_CLASS", "STYLESHEET", "FIGURE_FONTS", "set_document", "is_large", "wrapped", "set_title", "style_figure",
           "style_models", "NORMAL_TITLE_PT"]

#: CSS custom properties of the dashboard's root in presentation mode: the Fast design's base
#: type ramp (14 px / 20 px normally) at 1.5x, read by every Panel component below.
PAGE_STYLES = {"--type-ramp-base-font-size": "21px", "--type-ramp-base-line-height": "30px",
               "--type-ramp-minus-1-font-size": "18px", "--type-ramp-minus-1-line-height": "26px",
               "--type-ramp-plus-1-font-size": "24px", "--type-ramp-plus-1-line-height": "34px"}
#: css class of the dashboard's root in presentation mode.
CSS_CLASS = "presentation"
#: The root's stylesheet: :data:`PAGE_STYLES` while it has :data:`CSS_CLASS` (a class, not
#: inline styles: BokehJS does not remove an inline style that is taken away).
STYLESHEET = f":host(.{CSS_CLASS}) {{ " + " ".join(f"{k}: {v};" for k, v in PAGE_STYLES.items()) + " }"
#: Figure text in presentation mode (HoloViews' defaults: 12 pt titles, 10-11 pt labels).
FIGURE_FONTS = {"title": "15pt", "axis_label": "15pt", "major_label": "13pt", "legend": "13pt"}

#: The Bokeh properties each entry of :data:`FIGURE_FONTS` sets, by model type.
_PROPERTIES = ((Title, "text_font_size", "title"),
               (Axis, "axis_label_text_font_size", "axis_label"),
               (Axis, "major_label_text_font_size", "major_label"),
               (Legend, "label_text_font_size", "legend"),
               (Legend, "title_text_font_size", "legend"),
               (ColorBar, "major_label_text_font_size", "major_label"),
               (ColorBar, "title_text_font_size", "axis_label"))

#: Size of a figure title in the page's theme (1.15 em of 14 px), pt.
NORMAL_TITLE_PT = 12.0

_LARGE = weakref.WeakSet()  # the Bokeh documents in presentation mode
_NORMAL = weakref.WeakKeyDictionary()  # model -> {property: its value before presentation mode}
_PLAIN = weakref.WeakKeyDictionary()  # title of a figure whose title set_title broke into lines -> its text


def set_document(doc, large):
    """Put ``doc`` (a session's Bokeh document) in or out of presentation mode."""
    if doc is None:
        return
    if large:
        _LARGE.add(doc)
    else:
        _LARGE.discard(doc)


def is_large(doc=None):
    """Whether ``doc`` (default: the session's being served, ``pn.state.curdoc``: a figure
    being drawn is not in a document yet) is in presentation mode."""
    doc = doc if doc is not None else pn.state.curdoc
    return doc is not None and doc in _LARGE


def _text_models(plot):
    """(model, property, FIGURE_FONTS key) of the text of one figure: its own models, no walk of
    the document (``Plot.select`` visits every model a figure references)."""
    for model in (plot.title, *plot.left, *plot.right, *plot.above, *plot.below, *plot.center):
        for kind, prop, key in _PROPERTIES:
            if isinstance(model, kind):
                yield model, prop, key


#: Width of a character of the figures' sans-serif type, em: a little more than the mean of
#: the titles measured in Chromium (0.47 em), so that a title estimated to fit does.
_CHAR_EM = 0.55
#: Width a figure's title may take when the figure gives none (it stretches): the profiles'
#: least width, screen px (:data:`dashboard.plots.PROFILE_MIN_WIDTH`).
_LEAST_WIDTH = 440


def wrapped(text, size_pt, width_px):
    """``text`` broken into lines at spaces so that each fits ``width_px`` at ``size_pt``
    (estimated: :data:`_CHAR_EM` per character); a single word longer than that stays whole."""
    per_line = max(1, int(width_px / (_CHAR_EM * size_pt * 4 / 3)))
    lines = []
    for word in text.split(" "):
        if lines and len(lines[-1]) + 1 + len(word) <= per_line:
            lines[-1] += " " + word
        else:
            lines.append(word)
    return "\n".join(lines)


def _title_width(plot):
    return plot.frame_width or plot.width or _LEAST_WIDTH


_THEMED = object()  # the property was not set: it follows the page's Bokeh theme


def _own_value(model, prop):
    """The value set on ``model`` (by HoloViews, by us), or :data:`_THEMED`: the theme's
    value shows in the browser (Panel's design theme: e.g. 1.15em titles), not the default
    the server reads."""
    return getattr(model, prop) if prop in model.properties_with_values(include_defaults=False) else _THEMED


def _normal_value(model, prop, own):
    """What to set back: the value the model had, or its theme's (the class default without one)."""
    if own is not _THEMED:
        return own
    themed = model.themed_values() or {}
    return themed.get(prop, model.lookup(prop).class_default(type(model)))


def set_title(plot, text):
    """Set a plain Bokeh figure's title, broken into lines that fit the figure at the page's
    title size, or at :data:`FIGURE_FONTS`' in presentation mode (Bokeh titles do not wrap:
    a long one is cut off at the figure's edge); :func:`style_figure` breaks it again when
    the mode changes.  In presentation mode it sets the figure's large fonts too (a figure
    drawn after the switch, e.g. the story's next step)."""
    _PLAIN[plot.title] = text
    if is_large(plot.document):
        style_figure(plot, True)
    else:
        _fit_title(plot, False)


def _fit_title(plot, large):
    size = float(FIGURE_FONTS["title"].rstrip("pt")) if large else NORMAL_TITLE_PT
    text = wrapped(_PLAIN[plot.title], size, _title_width(plot))
    if plot.title.text != text:
        plot.title.text = text


def style_figure(plot, large):
    """Set one Bokeh figure's fonts for presentation mode (``large``) or back to what they
    were.  A title too long for the figure at the large size is broken into lines (Bokeh
    titles do not wrap; they would be cut off)."""
    if not isinstance(plot, Plot):
        return
    for model, prop, key in _text_models(plot):
        normal = _NORMAL.setdefault(model, {})
        if large:
            normal.setdefault(prop, _own_value(model, prop))
            if getattr(model, prop) != FIGURE_FONTS[key]:
                setattr(model, prop, FIGURE_FONTS[key])
        elif prop in normal:
            setattr(model, prop, _normal_value(model, prop, normal.pop(prop)))
    title = plot.title
    if title is not None and title in _PLAIN:
        _fit_title(plot, large)
        return
    if title is None or not title.text:
        return
    normal = _NORMAL.setdefault(title, {})
    if large:
        text = title.text if "text" not in normal or "\n" not in title.text else normal["text"]
        normal["text"] = text
        lines = wrapped(text, float(FIGURE_FONTS["title"].rstrip("pt")), _title_width(plot))
        if title.text != lines:
            title.text = lines
    elif "text" in normal:
        title.text = normal.pop("text")


def style_models(models, large):
    """:func:`style_figure` on every figure among ``models`` and the figures they contain
    (the Bokeh models of a tab, once on a switch of the mode)."""
    for model in models:
        for plot in model.select({"type": Plot}):
            style_figure(plot, large)
