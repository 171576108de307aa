"""Views that take seconds to minutes the first time (the pixel PSF model's QA, the m and c
of every method): computed once per data set and settings for every session, off the
server's event loop, and only when asked for.

A job is ``compute()`` under a key (the data set's pipeline and the settings it depends on).
:func:`submit` runs it on the one background worker of the server process, so that however
many sessions ask, a key is computed once and two expensive jobs never compete for the
machine's cores; a finished job's value is kept (:data:`MAX_JOBS` keys, the least recently
asked go first; the ksbcore caches keep their own copies), so any session that asks later
gets it at once.  A job that fails is forgotten, so that asking again retries.

:class:`Deferred` is one session's view of the job for its current settings: ``value``
(plots bind to ``deferred.param.value``), ``message`` (why there is none: an error) and
``state``: ``"idle"`` (not asked for: the page offers a button), ``"computing"`` or
``"done"``.  :meth:`Deferred.show` looks the current key up (done: the value at once; under
way: wait for it; unknown: idle, or start it if ``auto``); :meth:`Deferred.start` asks for
it.  On a server the value reaches the session on the event loop, and only once the page
has loaded (``pn.state.onload``): before that, HoloViews would reschedule the refresh of a
plot bound to it on every tick until the page reports ready, holding the event loop.
Outside a server (unit tests, a notebook) it is computed at once.
A :class:`ksbcore.errors.KsbcoreError` becomes ``message``; the value is then None.
"""

import collections
import concurrent.futures
import functools
import logging
import threading
import weakref

import panel as pn
import param
from panel.io.state import set_curdoc

from ksbcore.errors import KsbcoreError

from .bound import in_order

log = logging.getLogger(__name__)

#: Finished jobs kept (their values), across sessions.
MAX_JOBS = 64
_worker = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="ksbcore-deferred")
_jobs = collections.OrderedDict()  # key -> Future, least recently asked first
_jobs_lock = threading.Lock()


def _outcome(compute):
    """``(value, message)`` of ``compute()``: an error is a message, never a traceback on the page."""
    try:
        return compute(), ""
    except KsbcoreError as exc:
        return None, str(exc)
    except Exception as exc:  # a bug must not blank the tab: say it, log it
        log.exception("deferred view failed")
        return None, f"unexpected error ({type(exc).__name__}): {exc}"


def _forget_failed(key, future):
    if future.result()[1]:
        with _jobs_lock:
            if _jobs.get(key) is future:
                del _jobs[key]


def job(key):
    """The job of ``key`` (a ``concurrent.futures.Future`` of ``(value, message)``) or None."""
    with _jobs_lock:
        future = _jobs.get(key)
        if future is not None:
            _jobs.move_to_end(key)
        return future


def submit(key, compute, *, background=True):
    """The job of ``key``, started (on the worker, or at once with ``background=False``) if new."""
    with _jobs_lock:
        future = _jobs.get(key)
        if future is not None:
            _jobs.move_to_end(key)
            return future
        if background:
            future = _worker.submit(_outcome, compute)
        else:
            future = concurrent.futures.Future()
        _jobs[key] = future
        while len(_jobs) > MAX_JOBS:
            _jobs.popitem(last=False)
    if not background:
        future.set_result(_outcome(compute))
    future.add_done_callback(functools.partial(_forget_failed, key))
    return future


def clear():
    """Forget every finished job (those under way still finish)."""
    with _jobs_lock:
        for key in [k for k, f in _jobs.items() if f.done()]:
            del _jobs[key]


class Deferred(param.Parameterized):
    """One session's view of the job for its current settings (see the module docstring).

    Parameters
    ----------
    compute : callable
        ``compute(**arguments)``: the value (calls ksbcore).
    request : callable
        ``request() -> (key, arguments)`` for the current settings: ``key`` hashable, of
        everything the value depends on (with the pipeline), ``arguments`` of ``compute``
        (taken when asked, so that a later change of the settings cannot reach a job under way).
    auto : callable, optional
        ``auto() -> bool``: start at once when the key is unknown (a cheap job); default False:
        wait for :meth:`start` (a button).
    panes : sequence of panel objects
        Shown with the loading spinner while computing.
    """

    value = param.Parameter(default=None, doc="The value for the current settings (None until done, or on error).")
    message = param.String(default="", doc="Why there is no value (an error), or ''.")
    state = param.Selector(default="idle", objects=["idle", "computing", "done"],
                           doc="idle: not asked for; computing; done (value or message set).")

    def __init__(self, compute, request, *, auto=None, panes=(), **params):
        super().__init__(**params)
        self._compute = compute
        self._request = request
        self._auto = auto or (lambda: False)
        self.panes = list(panes)
        self._generation = 0

    def show(self, *_):
        """Show the current settings' job: its value if done, wait if under way, else idle
        (or start it, if ``auto``)."""
        future = job(self._request()[0])
        if future is None and self._auto():
            self.start()
        elif future is None:
            self._generation += 1
            self._set(None, "", "idle")
        else:
            self._follow(future)

    def start(self, *_):
        """Ask for the current settings' value (computed once for every session)."""
        doc = pn.state.curdoc
        on_server = doc is not None and doc.session_context is not None
        key, arguments = self._request()
        self._follow(submit(key, functools.partial(self._compute, **arguments), background=on_server))

    def _set(self, value, message, state):
        for pane in self.panes:
            pane.loading = state == "computing"
        self.param.update(value=value, message=message, state=state)

    def _follow(self, future):
        self._generation += 1
        generation = self._generation
        doc = pn.state.curdoc
        if future.done() or doc is None or doc.session_context is None:  # no server: wait here
            self._apply(generation, *future.result())
            return
        self._set(None, "", "computing")
        # The job's future is shared by every session and kept (MAX_JOBS) with the callbacks it
        # has run: one holding this session strongly would keep it alive after it is closed.
        deferred, page = weakref.ref(self), weakref.ref(doc)

        def deliver(finished):  # on the worker thread
            this, doc = deferred(), page()
            if this is None or doc is None:  # the session is gone: nobody to show it to
                return
            value, message = finished.result()

            def on_tick():
                with set_curdoc(doc):
                    pn.state.onload(lambda: this._apply(generation, value, message))
            try:
                doc.add_next_tick_callback(on_tick)
            except Exception:  # the session closed meanwhile: nobody to show it to
                log.debug("deferred view: session gone", exc_info=True)
        future.add_done_callback(deliver)

    def _apply(self, generation, value, message):
        if generation == self._generation:  # else: the settings changed meanwhile
            with in_order():
                self._set(value, message, "done")
