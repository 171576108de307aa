"""A value computed off the current callback, behind a loading spinner, for views that take
seconds to minutes the first time (the pixel PSF model's QA, the m and c of every method).

:class:`Deferred` holds the latest value of ``compute()``; plots bind to
``deferred.param.value`` and update in place when it arrives.  :meth:`Deferred.refresh`
puts the spinner on the panes it was given and, on a server, computes on the next tick of
the event loop (so the spinner reaches the page first); outside a server at once.  The
ksbcore caches make a repeat cheap.  A :class:`ksbcore.errors.KsbcoreError` becomes
``message`` (one line, shown as the plots' empty state); the value is then None.
"""

import logging

import panel as pn
import param

from ksbcore.errors import KsbcoreError

log = logging.getLogger(__name__)


class Deferred(param.Parameterized):
    """The latest ``compute()`` and its state (see the module docstring)."""

    value = param.Parameter(default=None, doc="The latest result of compute() (None until computed, or on error).")
    message = param.String(default="", doc="Why there is no value (an error), or ''.")
    pending = param.Boolean(default=False, doc="True while computing.")

    def __init__(self, compute, panes=(), **params):
        super().__init__(**params)
        self._compute = compute
        self.panes = list(panes)
        self._generation = 0

    def refresh(self, *_):
        """Recompute (behind the spinner); a newer refresh supersedes an older one still queued."""
        self._generation += 1
        generation = self._generation
        self.pending = True
        for pane in self.panes:
            pane.loading = True

        def run():
            if generation != self._generation:
                return
            try:
                value, message = self._compute(), ""
            except KsbcoreError as exc:
                value, message = None, str(exc)
            except Exception as exc:  # a bug must not blank the tab: say it, log it
                log.exception("deferred view failed")
                value, message = None, f"unexpected error ({type(exc).__name__}): {exc}"
            finally:
                for pane in self.panes:
                    pane.loading = False
            self.param.update(value=value, message=message, pending=False)
        doc = pn.state.curdoc
        if doc is not None and doc.session_context is not None:
            pn.state.execute(run, schedule=True)
        else:
            run()
