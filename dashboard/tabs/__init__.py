"""The dashboard's tabs: one module per tab, each declaring one :class:`Tab` as ``TAB``;
:data:`TABS` is their order in the tab bar.

Everything else about tabs is derived from this registry, once:
:data:`dashboard.state.VIEWS` (the ``view=`` values of the URL), the tab
titles, the result pieces each tab computes (:func:`pieces_of`) and the feeds
(:mod:`dashboard.feed`).  :class:`dashboard.viewer.Dashboard` builds a tab
the first time it is shown by calling ``TAB.build(context)``.

Adding a tab
------------
1. Write ``dashboard/tabs/<name>.py``::

       import panel as pn

       from .. import plots                      # figures; data from dashboard.views / ksbcore
       from .base import Tab
       from .helpers import dmap, markdown, refs, whisker_plot

       def build(context):
           f = context.feed                      # bind plots to f.param.<piece or control>
           def draw(psf_grid, fit_order):        # a whisker plot: (table, title)
               return psf_grid, f"PSF model, order {fit_order}"
           def curve(stars):                     # any other figure: a HoloViews element
               return plots.residual_scatter(...)
           return pn.Column(markdown("What this shows."),
                            # both redrawn in place when a bound value changes
                            whisker_plot(context, "my_psf", draw, refs(f, "psf_grid", "fit_order"),
                                         key_e=0.1, color=plots.PALETTE[2]),
                            dmap(curve, **refs(f, "stars")))

       TAB = Tab(name="<name>", title="Title in the tab bar", build=build,
                 pieces=("stars",),              # dashboard.tabs.base.PIECES it shows
                 controls=("chips",))            # DashboardState parameters that change it

2. Add one line to :data:`TABS` below (``<name>.TAB``, where it goes in the tab bar)
   and its module to the import.

Every figure (``pn.pane.HoloViews``, ``pn.pane.Bokeh``) and table (``pn.widgets.Tabulator``)
the build function returns gets PNG / SVG / ECSV buttons under it (:func:`dashboard.export.attach`,
called by the viewer): nothing to add.  Where the data behind a figure is not what it draws
(curves drawn as segments, a table shown rounded), say which table it is with
``dashboard.export.provide(figure_or_widget, lambda: table, what="...")``.

``context`` (:class:`dashboard.tabs.base.Context`) gives the tab its feed, the
controls (``context.state``), the current result, the pipeline and data set,
and per-result memoisation (``context.memo``).  Shared drawing helpers are in
:mod:`dashboard.tabs.helpers`.  A new display control is a parameter of
:class:`dashboard.state.DashboardState`; a new result piece a line of
:data:`dashboard.tabs.base.PIECES`.  ``tests/test_dashboard_unit.py`` checks
every registered tab (it builds, its pieces and controls exist, its figures
pass Bokeh's validation) and ``tests/test_dashboard_browser.py`` renders them.
"""

from . import (corrections, distortion, galaxies, profiles, psf, psf_qa, shear, story, survey, table, teaching,
               validity)
from .base import PIECES, Context, Tab

__all__ = ["TABS", "Tab", "Context", "PIECES", "names", "get", "pieces_of"]

#: The tabs in tab-bar order.
TABS = (
    distortion.TAB,
    psf.TAB,
    psf_qa.TAB,
    profiles.TAB,
    galaxies.TAB,
    corrections.TAB,
    survey.TAB,
    table.TAB,
    validity.TAB,
    shear.TAB,
    teaching.TAB,
    story.TAB,
)

_BY_NAME = {tab.name: tab for tab in TABS}
if len(_BY_NAME) != len(TABS):
    raise ValueError(f"two tabs share a name: {[t.name for t in TABS]}")


def names():
    """The tab names in tab-bar order (the URL's ``view=`` values)."""
    return tuple(_BY_NAME)


def get(name):
    """The :class:`Tab` called ``name``."""
    return _BY_NAME[name]


def pieces_of(name):
    """``{feed parameter: Result attribute}`` of the pieces tab ``name`` shows."""
    return {p: PIECES[p] for p in _BY_NAME[name].pieces}
