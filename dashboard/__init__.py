"""The ksbcore diagnostics dashboard (Panel).

Layers, one way (as lsst/schedview): ksbcore collects and computes;
:mod:`dashboard.views` turns a :class:`ksbcore.pipeline.Result` into the small
tables each view plots (calling :mod:`ksbcore.diagnostics`, never doing physics
itself); :mod:`dashboard.plots` turns tables into HoloViews objects;
:mod:`dashboard.state` holds the controls; :mod:`dashboard.app` builds the page.

Serve it with ``panel serve dashboard/app.py`` (shipped sample data) or
``panel serve dashboard/app.py --args --data PATH``.
"""
