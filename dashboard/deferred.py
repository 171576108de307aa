"""A value computed off the server's event loop, behind a loading spinner, for views that
take seconds to minutes the first time (the pixel PSF model's QA, the m and c of every method).

:class:`Deferred` holds the latest value of ``compute()``; plots bind to
``deferred.param.value`` and update in place when it arrives.  :meth:`Deferred.refresh`
puts the spinner on the panes it was given and, on a server, computes in a thread (the
page and the other sessions go on meanwhile; the pipeline's caches are locked per key)
and hands the value to the session's document on its next tick; outside a server it
computes at once.  The ksbcore caches make a repeat cheap.  A :class:`ksbcore.errors.KsbcoreError` becomes
``message`` (one line, shown as the plots' empty state); the value is then None.
"""

import logging
import threading

import panel as pn
import param
from panel.io.state import set_curdoc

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

        def compute():
            try:
                return self._compute(), ""
            except KsbcoreError as exc:
                return None, str(exc)
            except Exception as exc:  # a bug must not blank the tab: say it, log it
                log.exception("deferred view failed")
                return None, f"unexpected error ({type(exc).__name__}): {exc}"

        def apply(value, message):
            if generation != self._generation:  # a newer refresh is on its way
                return
            for pane in self.panes:
                pane.loading = False
            self.param.update(value=value, message=message, pending=False)
        doc = pn.state.curdoc
        if doc is None or doc.session_context is None:
            apply(*compute())
            return

        def work():
            value, message = compute()

            def on_tick():
                with set_curdoc(doc):
                    apply(value, message)
            try:
                doc.add_next_tick_callback(on_tick)
            except Exception:  # the session closed meanwhile: nobody to show it to
                log.debug("deferred view: session gone", exc_info=True)
        threading.Thread(target=work, name="deferred-view", daemon=True).start()
