"""The ksbcore diagnostics dashboard (Panel).

Layers, one way (as lsst/schedview): ksbcore collects and computes;
:mod:`dashboard.views` turns a :class:`ksbcore.pipeline.Result` into the small
tables each view plots (calling :mod:`ksbcore.diagnostics`, never doing physics
itself); :mod:`dashboard.plots` turns tables into HoloViews objects;
:mod:`dashboard.tabs` is the registry of tabs (one module each, laying out
its plots); :mod:`dashboard.state` holds the controls and
:mod:`dashboard.controls` their sidebar; :mod:`dashboard.viewer` keeps the
state, the feeds and the recomputation; :mod:`dashboard.app` builds the page.

Serve it with ``panel serve dashboard/app.py`` (shipped sample data) or
``panel serve dashboard/app.py --args --data PATH``.
"""
