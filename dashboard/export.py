"""Export: every figure as PNG or SVG, and the data behind every figure or
table as ECSV with the parameters that made it in its metadata.

Each figure or table of a tab gets an :class:`ExportBar` under it
(:func:`attach` walks a tab's content once, so no tab wires its own):

* **PNG** and **SVG**: drawn in the browser by BokehJS itself
  (``PlotView.export``, what the toolbar's save tool does; SVG through
  Bokeh's canvas-to-SVG context, so a figure drawn with the canvas backend
  saves as vector graphics too), saved under a file name that says what it
  is (:func:`file_name`).  The toolbar's own save tool gets the same name.
* **ECSV**: the data drawn, as an astropy table (:func:`table_of`: the
  HoloViews elements of the figure by their dimension names, or the columns
  of its Bokeh data sources, or the table shown), with
  :func:`ksbcore.outputs.table_meta` as its metadata: what it is, the data
  set, every pipeline parameter, the view's display settings, the data
  set's manifest warnings and the ksbcore version.

File names hold only ``A-Z a-z 0-9 . _ -`` (:func:`safe_name`), whatever
the data set's name: no path, no markup, no control character reaches the
browser's save dialog.
"""

import functools
import io
import re
import unicodedata
import weakref

import holoviews as hv
import numpy as np
import pandas as pd
import panel as pn
from astropy.table import Table, vstack
from bokeh.models import Plot, SaveTool

from ksbcore.outputs import table_meta

from .session import until_closed, when_closed

__all__ = ["safe_name", "file_name", "table_of", "ecsv_bytes", "provide", "ExportBar", "attach", "KEY_PARAMETERS"]

#: Longest file name offered (characters, with the suffix): file systems allow 255 bytes.
MAX_NAME = 160
#: Most characters of the data set's name in a file name (the key parameters come after it).
DATASET_CHARS = 60
#: Pipeline parameters named in a file name (all of them are in the ECSV's metadata).
KEY_PARAMETERS = (("method", ""), ("fit_order", "order"), ("omega_star", "wstar"), ("weight_rule", "w"))
#: Columns that say how a layer is drawn, not what it shows: left out of the ECSV.
PRESENTATION = frozenset({"color", "tcolor", "width", "alpha", "size", "dash", "line_dash", "fill_color",
                          "line_color", "marker"})
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
#: figure, pane or widget -> (source, what) said by :func:`provide`
_PROVIDED = weakref.WeakKeyDictionary()

_EXPORT_JS = """
const view = Bokeh.index.find_one(fig);
if (view == null) { return; }
const name = download.filename.replace(/\\.ecsv$/, "") + "." + kind;
for (const tool of fig.toolbar.tools) {
  if (tool.type == "SaveTool" || tool.constructor.name == "SaveTool") { tool.filename = download.filename.replace(/\\.ecsv$/, ""); }
}
view.export(kind).to_blob().then((blob) => {
  const link = document.createElement("a");
  link.href = URL.createObjectURL(blob);
  link.download = name;
  link.target = "_blank";
  document.body.appendChild(link);
  link.dispatchEvent(new MouseEvent("click"));
  link.remove();
  setTimeout(() => URL.revokeObjectURL(link.href), 60000);
});
"""


def safe_name(*parts, suffix=""):
    """A file name made of ``parts`` joined by ``_``, with only ``A-Z a-z 0-9
    . _ -`` in it.

    Accents are stripped (é -> e), every other run of characters becomes one
    ``-``; no part starts with a dot (no hidden file, no ``..``); the name is
    cut to :data:`MAX_NAME` characters with the suffix.

    Parameters
    ----------
    *parts : object
        ``str(part)`` of each; empty ones are skipped.
    suffix : str
        Extension with its dot (e.g. ``".ecsv"``), kept whole.

    Returns
    -------
    str
        Never empty ("figure" + suffix when nothing is left).

    Examples
    --------
    >>> safe_name("psf", "stars_0", "../../etc/passwd <b>", suffix=".png")
    'psf_stars_0_etc-passwd-b.png'
    """
    cleaned = []
    for part in parts:
        text = unicodedata.normalize("NFKD", str(part)).encode("ascii", "ignore").decode("ascii")
        text = _UNSAFE.sub("-", text).strip(".-_")
        text = re.sub(r"\.{2,}", ".", text)
        if text:
            cleaned.append(text)
    stem = "_".join(cleaned) or "figure"
    stem = stem[:MAX_NAME - len(suffix)].rstrip(".-_") or "figure"
    return stem + suffix


def _number(value):
    return f"{value:g}" if isinstance(value, float) else str(value)


def file_name(tab, figure, dataset, params, suffix=""):
    """The file name of a figure or table: tab, figure, data set (its first
    :data:`DATASET_CHARS` characters) and the key parameters
    (:data:`KEY_PARAMETERS`), safe (:func:`safe_name`).

    Parameters
    ----------
    tab, figure : str
        The tab's and the figure's names (e.g. "psf", "stars_0").
    dataset : str
        The data set's name.
    params : ksbcore.params.Params
    suffix : str

    Examples
    --------
    >>> from ksbcore.params import Params
    >>> file_name("psf", "psf_fit", "my field", Params(), ".png")
    'psf_psf_fit_my-field_improved_order5_wstar2_wrrg.png'
    """
    keys = [f"{short}{_number(getattr(params, name))}" for name, short in KEY_PARAMETERS]
    return safe_name(tab, figure, safe_name(dataset)[:DATASET_CHARS], *keys, suffix=suffix)


def _plain(frame):
    """An astropy Table of a DataFrame without the drawing columns (object
    columns of text as str)."""
    frame = frame[[c for c in frame.columns if str(c) not in PRESENTATION]]
    frame = frame.rename(columns={c: str(c) for c in frame.columns})
    for column in frame.columns:
        if frame[column].dtype == object:
            frame[column] = frame[column].astype(str)
    return Table.from_pandas(frame.reset_index(drop=True))


def _stack(tables):
    """One table of layers (a ``layer`` column first); columns a layer lacks are masked."""
    tables = [t for t in tables if len(t.colnames) > 1]
    if not tables:
        return Table()
    try:
        return vstack(tables, join_type="outer", metadata_conflicts="silent")
    except Exception:  # noqa: BLE001 - columns of one name but unlike types: keep them as text
        return vstack([Table({c: np.asarray(t[c]).astype(str) for c in t.colnames}) for t in tables],
                      join_type="outer", metadata_conflicts="silent")


def _layer(table, name):
    table.add_column(np.full(len(table), str(name)), name="layer", index=0)
    return table


def _element_tables(element):
    out = []
    for k, el in enumerate(element.traverse(lambda e: e, [hv.Element])):
        if isinstance(el, (hv.HLine, hv.VLine)) or not hasattr(el, "dframe"):
            continue  # reference lines: drawn, not data
        try:
            frame = el.dframe()
        except Exception:  # noqa: BLE001 - an element without tabular data (an annotation)
            continue
        out.append(_layer(_plain(frame), el.label or el.group or f"layer {k}"))
    return out


def _figure_tables(figure):
    out = []
    for k, renderer in enumerate(figure.renderers):
        source = getattr(renderer, "data_source", None)
        data = getattr(source, "data", None)
        if not data:
            continue
        try:
            frame = pd.DataFrame({c: list(v) for c, v in data.items()})
        except ValueError:  # columns of unlike lengths (a source being replaced)
            continue
        glyph = type(getattr(renderer, "glyph", renderer)).__name__.lower()
        out.append(_layer(_plain(frame), f"{glyph} {k}"))
    return out


def provide(obj, source, what=None):
    """Say which table is the data behind a figure or table, when it is not
    simply what is drawn (e.g. profile curves drawn as segments).

    Parameters
    ----------
    obj : object
        The Bokeh figure, HoloViews object, pane or widget shown.
    source : callable
        ``source() -> astropy.table.Table``, called at download time.
    what : str or callable, optional
        One line saying what the table is (its metadata's ``table``), or
        ``what() -> str`` (e.g. from the figure's current title).
    """
    _PROVIDED[obj] = (source, what)
    when_closed(functools.partial(_PROVIDED.pop, obj, None))  # the value holds obj: it would never go


def _provided(*objects):
    for obj in objects:
        try:
            found = _PROVIDED.get(obj)
        except TypeError:  # not weakly referenceable: nothing was said about it
            found = None
        if found is not None:
            return found
    return None, None


def table_of(obj):
    """The data behind a figure or table shown in the page, as an astropy Table.

    Parameters
    ----------
    obj : object
        A HoloViews object (a DynamicMap: its last drawn element), a Bokeh
        figure (its data sources), a ``pn.widgets.Tabulator`` (its value), an
        astropy Table or a DataFrame.

    Returns
    -------
    astropy.table.Table
        One row per drawn item; a ``layer`` column names the layer (legend
        label, or glyph) when a figure draws several.  Columns that only say
        how a thing is drawn (:data:`PRESENTATION`) are left out.
    """
    if isinstance(obj, Table):
        return obj.copy()
    if isinstance(obj, pd.DataFrame):
        return _plain(obj)
    if isinstance(obj, pn.widgets.Tabulator):
        return _plain(obj.value) if isinstance(obj.value, pd.DataFrame) else Table()
    if isinstance(obj, hv.DynamicMap):
        obj = obj.last if obj.last is not None else obj[()]
    if isinstance(obj, hv.core.Dimensioned):
        return _stack(_element_tables(obj))
    if isinstance(obj, Plot):
        return _stack(_figure_tables(obj))
    raise TypeError(f"no table for a {type(obj).__name__}")


def ecsv_bytes(table, meta):
    """``table`` as ECSV bytes with ``meta`` added to its metadata (``meta`` wins)."""
    table = table.copy(copy_data=False)
    table.meta = {**table.meta, **meta}
    buffer = io.StringIO()
    table.write(buffer, format="ascii.ecsv")
    return buffer.getvalue().encode("utf-8")


def _rendered_name(pane):
    """The name of the Bokeh figure a pane drew (None before it is drawn)."""
    for model, _ in list(getattr(pane, "_models", {}).values()):
        if isinstance(model, Plot) and model.name:
            return model.name
    return None


class ExportBar(pn.viewable.Viewer):
    """PNG, SVG and ECSV buttons for one figure or table.

    Parameters
    ----------
    target : panel object
        A ``pn.pane.HoloViews`` or ``pn.pane.Bokeh`` (a figure: PNG, SVG and
        ECSV) or a ``pn.widgets.Tabulator`` (a table: ECSV).
    context : dashboard.tabs.base.Context
        The tab's context: its name, the controls, the current result, the data set.
    label : str, optional
        The figure's name in file names (default: its Bokeh figure name).
    source : callable, optional
        ``source() -> Table``: the data to export (default :func:`table_of` of the target).
    what : str or callable, optional
        What the table is, for its metadata, or ``what() -> str`` (default
        from the tab and figure).
    warnings : callable, optional
        ``warnings() -> list of str``: the data set's manifest warnings
        (default: read by :func:`ksbcore.outputs.table_meta`).
    """

    def __init__(self, target, context, *, label=None, source=None, what=None, warnings=None, **params):
        super().__init__(**params)
        self.target, self.context = target, context
        provided, provided_what = _provided(target, getattr(target, "object", None))
        self.label, self.warnings = label, warnings
        self.source, self.what = source or provided, what or provided_what
        self.download = pn.widgets.FileDownload(
            callback=self._ecsv, filename=self._name(".ecsv"), label="ECSV", color="light",
            description="The data behind this view, with every parameter that made it in the file's metadata.",
            css_classes=["export-ecsv"], width=80, height=30, margin=(0, 4))
        buttons = []
        if self.is_figure:
            for kind in ("png", "svg"):
                button = pn.widgets.Button(label=kind.upper(), color="light", width=60, height=30,
                                           margin=(0, 4), css_classes=[f"export-{kind}"],
                                           description=f"Save this figure as {kind.upper()}.")
                until_closed(button.js_on_click(args={"fig": target, "download": self.download, "kind": kind},
                                                code=_EXPORT_JS))
                buttons.append(button)
        self._row = pn.Row(*buttons, self.download, margin=(0, 0, 8, 0), css_classes=["export-bar"])
        if hasattr(target, "visible"):  # hidden with its figure (an empty state in its place)
            self._row.visible = target.visible
            target.param.watch(lambda event: setattr(self._row, "visible", event.new), "visible")

    @property
    def is_figure(self):
        return isinstance(self.target, (pn.pane.HoloViews, pn.pane.Bokeh))

    def figure_label(self):
        """The figure's name in file names."""
        if self.label:
            return self.label
        if isinstance(self.target, pn.pane.Bokeh) and getattr(self.target.object, "name", None):
            return self.target.object.name
        return _rendered_name(self.target) or ("table" if not self.is_figure else "figure")

    def _name(self, suffix):
        context = self.context
        return file_name(context.name, self.figure_label(), context.dataset.name, context.result.params, suffix)

    def refresh(self):
        """Bring the file name up to date with the controls (and the figure's name once drawn)."""
        name = self._name(".ecsv")
        if self.download.filename != name:
            self.download.filename = name
        for model, _ in list(getattr(self.target, "_models", {}).values()):
            if isinstance(model, Plot):
                stem = name[: -len(".ecsv")]
                # the figure's own toolbar: ``model.select`` would walk every model it references
                # (150 ms a change on the corrections tab)
                for tool in (t for t in model.toolbar.tools if isinstance(t, SaveTool)):
                    if tool.filename != stem:
                        tool.filename = stem

    def table(self):
        """The data behind the target with its metadata (an astropy Table)."""
        context = self.context
        table = self.source() if self.source is not None else table_of(
            self.target.object if self.is_figure else self.target)
        what = self.what() if callable(self.what) else self.what
        what = what or f"{context.name} tab, {self.figure_label()}: the data drawn"
        settings = {n: getattr(context.state, n) for n in context.state.param if n != "name"}
        warnings = self.warnings() if self.warnings is not None else None
        table.meta.update(table_meta(context.result.params, context.dataset, what, warnings=warnings,
                                     extra=settings))
        return table

    def _ecsv(self):
        self.refresh()  # the name the file is saved under: the current controls'
        table = self.table()
        return io.BytesIO(ecsv_bytes(table, {}))

    def __panel__(self):
        return self._row


def _children(obj):
    objects = getattr(obj, "objects", None)
    return list(objects) if isinstance(objects, list) else []


def attach(content, context, *, warnings=None):
    """Put an :class:`ExportBar` under every figure and table in ``content``.

    Parameters
    ----------
    content : panel layout
        A tab's content as its build function made it.
    context : dashboard.tabs.base.Context
    warnings : callable, optional
        ``warnings() -> list of str`` (see :class:`ExportBar`).

    Returns
    -------
    list of ExportBar
        The bars added (their :meth:`ExportBar.refresh` follows the controls).
    """
    bars = []

    def visit(layout):
        children = _children(layout)
        if any(isinstance(child, ExportBar) for child in children):
            return  # a view given its buttons already (dashboard.tabs.Context.later)
        changed = False
        for index, child in enumerate(children):
            if isinstance(child, (pn.pane.HoloViews, pn.pane.Bokeh, pn.widgets.Tabulator)):
                bar = ExportBar(child, context, warnings=warnings)
                bars.append(bar)
                children[index] = pn.Column(child, bar, margin=0)
                changed = True
            else:
                visit(child)
        if changed:
            layout.objects = children
    visit(content)
    return bars
