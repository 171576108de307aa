"""The server's warm-up: every tab's data for the default settings, made in the
background once per data set, so that the first visit of a tab does not wait
for a simulation or a re-fit (issue 9 §6: a tab's first visit under 2 s).

What is computed is what the tabs declare (:class:`dashboard.tabs.Tab`): the
result pieces each shows (``pieces``, cached by the pipeline) and each tab's
own expensive data (``warm``: the validity simulation, the PSF QA's order scan,
the what-if galaxy), into the same process-wide caches the sessions read.  It
runs in one daemon thread that starts after the first page has rendered (the
first page is not slowed), and it is the sessions' own code path, so a session
asking for something the warm-up is computing waits for that one computation
(:class:`ksbcore.cache.LRUCache`) rather than doing it again.  Settings other
than the defaults are computed when first asked for, as before.
"""

import logging
import threading
import time
import weakref

from ksbcore.errors import KsbcoreError

from . import memory, tabs, views
from .tabs.base import PIECES

log = logging.getLogger(__name__)

_STARTED = weakref.WeakSet()  # the pipelines warmed
_LOCK = threading.Lock()


def warm(pipeline, state):
    """Compute every tab's data for ``state`` (a :class:`dashboard.state.DashboardState`),
    in tab-bar order.  A tab whose data cannot be made is skipped: its visit shows the
    problem, as it would without the warm-up.  Returns the seconds each tab took."""
    result = views.LazyResult(pipeline, state.to_params())
    seconds = {}
    for tab in tabs.TABS:
        start = time.perf_counter()
        try:
            for piece in tab.pieces:
                getattr(result, PIECES[piece])
            if tab.warm is not None:
                tab.warm(result, state)
        except KsbcoreError as exc:  # bad data or settings: the tab says so when visited
            log.info("warm-up of the %s tab skipped: %s", tab.name, exc)
        except Exception:  # noqa: BLE001 - a bug must not stop the server: logged, the tab computes on visit
            log.exception("warm-up of the %s tab failed", tab.name)
        seconds[tab.name] = time.perf_counter() - start
    return seconds


def start(pipeline, state):
    """:func:`warm` in a daemon thread, once per pipeline (later calls do nothing)."""
    with _LOCK:
        if pipeline in _STARTED:
            return None
        _STARTED.add(pipeline)

    def run():
        seconds = warm(pipeline, state)
        memory.request_trim()
        log.info("warm-up of %s done in %.1f s (%s)", pipeline.dataset.name, sum(seconds.values()),
                 ", ".join(f"{name} {s:.1f} s" for name, s in seconds.items()))
    thread = threading.Thread(target=run, name=f"ksbcore-warm-up-{pipeline.dataset.name}", daemon=True)
    thread.start()
    return thread
