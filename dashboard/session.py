"""A closed browser session leaves nothing behind in the process-wide registries.

Why: a session puts things into registries that live as long as the server
process, each a ``weakref.WeakKeyDictionary`` keyed on one of the session's
objects, meant to forget the entry when that object goes:

* Panel's registry of JavaScript callbacks, ``panel.links.Callback.registry``
  (source widget -> what ``js_on_click`` and ``jslink`` returned);
* the export buttons' data sources, ``dashboard.export._PROVIDED`` (figure or
  table -> the callables that make its table, :func:`dashboard.export.provide`).

Their values are held strongly, and here each value reaches its own key: a PNG
button's callback has the ECSV download in its ``args``, whose callback is the
export bar, which holds the button; a figure's table source is a method of the
object that holds the figure.  So neither entry ever goes, and through it the
whole session (its Dashboard, feeds, result, figures, Bokeh models) stays:
measured on the sample data, every Dashboard of 9 closed sessions still alive
after Bokeh had destroyed them and a ``gc.collect()``, held by the first; and
one per session that had visited every tab, held by the second once the
first was undone.  On the 200-pointing survey the served process grew 12-16 MB
per round of 8 sessions.  Panel's own clean-up of a destroyed session does not
touch either registry.

How: :func:`when_closed` records an undo (unregister the callback, drop the
entry) made while a session is being served, and the session's document runs
them when Bokeh destroys the session.  The undos live on the document itself
(its ``on_session_destroyed`` hook), so nothing here refers to a session.
Outside a server (unit tests, a notebook) no session ends: nothing is undone.
"""

import panel as pn

__all__ = ["when_closed", "until_closed"]


class _Undo:
    """A document's session-destroyed hook: runs the undos recorded for it, once."""

    def __init__(self):
        self.undos = []

    def __call__(self, session_context):
        undos, self.undos = self.undos, []
        for undo in undos:
            undo()


def _hook(doc):
    for hook in doc.session_destroyed_callbacks:
        if isinstance(hook, _Undo):
            return hook
    hook = _Undo()
    doc.on_session_destroyed(hook)
    return hook


def when_closed(undo):
    """Call ``undo()`` when the session being served (``pn.state.curdoc``'s) is
    destroyed.  Outside a session it is never called."""
    doc = pn.state.curdoc
    if doc is not None and doc.session_context is not None:
        _hook(doc).undos.append(undo)


def until_closed(callback):
    """Unregister ``callback`` (a :class:`panel.links.Callback`: what ``js_on_click``,
    ``jscallback`` and ``jslink`` return) with ``Callback.unwatch``, Panel's way to
    disable one, when the session being served is destroyed; returns it."""
    when_closed(callback.unwatch)
    return callback
