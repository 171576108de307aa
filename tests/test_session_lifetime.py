"""A closed browser session leaves nothing alive in the server (issue 13 sec. 6).

The dashboard is served in this process (Panel's own server on a thread, the
page of ``dashboard/app.py``'s :func:`~dashboard.app.build_page` on the tiny
data set), so that the test can see the server's objects: every Dashboard the
sessions built is followed by a weak reference.  Real Chromium pages open the
app, visit tabs that register process-wide things (the export bars'
JavaScript callbacks in Panel's ``Callback.registry``, the export sources of
``dashboard.export.provide``), and close.  The server is then asked to discard
the closed sessions (Bokeh's ``request_expiration``, then its own clean-up of
unused sessions, the path an idle session takes after
``--unused-session-lifetime``), and the test waits for that condition: no
session left.  After a ``gc.collect()`` every Dashboard must be gone: one that
is still reachable is a session kept alive for good (what made the served
process grow 1.7 MB per session on a survey).
"""

import asyncio
import contextlib
import gc
import threading
import time
import weakref

import panel as pn
import pytest
from bokeh.io.doc import _PATCHED_CURDOCS
from panel.io.server import get_server

from dashboard import deferred, serverlog
from dashboard.app import build_page
from dashboard.tabs.psf_qa import qa_key
from dashboard.testing import free_port, open_page

pytestmark = pytest.mark.browser

#: Sessions opened and closed one after the other.
SESSIONS = 3
#: Tabs each session visits after the first (tab title, a sign that it is built): the Table tab's
#: statistics table is given its export source by dashboard.export.provide.
VISITS = (("Table (tab:stats)", ".tabulator-row"),)


def _wait(condition, timeout, what):
    """Poll ``condition()`` until it is true (a condition, never a fixed sleep)."""
    deadline = time.monotonic() + timeout
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout:.0f} s for {what}")
        time.sleep(0.05)


@contextlib.contextmanager
def served_here(make_page, attempts=3):
    """Panel's server for ``make_page`` on a thread of this process, on 127.0.0.1 and a free
    port, checking for unused sessions every 100 ms; yields ``(url, server)``."""
    for attempt in range(attempts):
        port, ready, box = free_port(), threading.Event(), {}

        def run(port=port, ready=ready, box=box):
            loop = asyncio.new_event_loop()
            asyncio.set_event_loop(loop)
            serverlog.install(loop)  # as dashboard/app.py does under panel serve
            try:
                box["server"] = get_server({"app": make_page}, port=port, address="127.0.0.1",
                                           websocket_origin=[f"127.0.0.1:{port}"],
                                           check_unused_sessions_milliseconds=100)
            except OSError as exc:  # the port was taken meanwhile
                box["error"] = exc
                ready.set()
                return
            box["server"].start()
            ready.set()
            box["server"].io_loop.start()

        thread = threading.Thread(target=run, name="session-lifetime-server", daemon=True)
        thread.start()
        assert ready.wait(60), "the server did not start"
        if "server" in box:
            break
        if attempt == attempts - 1:
            raise box["error"]
    server = box["server"]
    try:
        yield f"http://127.0.0.1:{port}/app", server
    finally:
        server.io_loop.add_callback(server.stop)
        server.io_loop.add_callback(server.io_loop.stop)
        thread.join(30)
        # Bokeh's curdoc() overrides are one list for the whole process; a session's callback cut
        # short leaves its (destroyed) document there, which a later test's curdoc() would find.
        # Panel's own server tests clear it after each test too.
        _PATCHED_CURDOCS.clear()


def _on_server(server, function):
    """``function()``'s value, run on the server's event loop (its sessions are the loop's)."""
    async def call():
        return function()
    return asyncio.run_coroutine_threadsafe(call(), server.io_loop.asyncio_loop).result(60)


def _discard_closed_sessions(server):
    """Ask Bokeh to discard every session (it does so at its next check once a session has no
    connection left) and wait until none is left."""
    def request():
        for session in server.get_sessions():
            session.request_expiration()
    _on_server(server, request)
    _wait(lambda: not _on_server(server, server.get_sessions), 60, "Bokeh to destroy the closed sessions")


def _page_maker(tiny_dataset, built):
    """The app's page on the tiny data set; a weak reference to each Dashboard built goes to ``built``."""
    def make_page():
        template = build_page(["app.py", "--data", str(tiny_dataset)], location=pn.state.location)
        built.append(weakref.ref(template.dashboard))
        return template
    return make_page


def _alive(built):
    gc.collect()
    return sum(ref() is not None for ref in built)


def test_closed_sessions_leave_no_dashboard_alive(browser, tiny_dataset):
    built = []
    with served_here(_page_maker(tiny_dataset, built)) as (url, server):
        for _ in range(SESSIONS):
            page = browser.new_page()
            try:
                errors = open_page(page, url, "?subsample=large")
                for title, sign in VISITS:
                    page.locator(".bk-tab", has_text=title).first.click()
                    page.locator(f"{sign}:visible").first.wait_for()
                assert errors == [], errors
            finally:
                page.close()
        _discard_closed_sessions(server)
        assert len(built) >= SESSIONS
        assert _alive(built) == 0, f"{_alive(built)} of the {len(built)} Dashboards of closed sessions are alive"


def test_a_session_closed_while_its_deferred_view_computes_is_not_kept_by_the_job(browser, tiny_dataset):
    """A deferred job's future is shared by every session and kept (dashboard.deferred.MAX_JOBS)
    with the callbacks it has run: the one a waiting session adds must not hold that session."""
    built = []
    with served_here(_page_maker(tiny_dataset, built)) as (url, server):
        deferred.clear()  # the PSF QA's job for these settings is not known: the session starts it
        blocker = threading.Event()
        deferred.submit(("test_session_lifetime", "blocker"), blocker.wait)  # the one worker busy: jobs wait
        try:
            page = browser.new_page()
            try:
                page.goto(url + "?subsample=large&view=psf_qa&fit_order=2", timeout=120000)
                _wait(lambda: built and built[0]() is not None, 120, "the session's Dashboard")
                dashboard = built[0]()
                key = qa_key(dashboard.pipeline, dashboard.result.params, "moment")
                del dashboard
                _wait(lambda: deferred.job(key) is not None, 120, "the session to ask for the PSF model's QA")
                job = deferred.job(key)
                assert not job.done()  # computing: the session waits for it
            finally:
                page.close()
            _discard_closed_sessions(server)
        finally:
            blocker.set()
        job.result(timeout=300)
        assert _alive(built) == 0, f"{_alive(built)} of the {len(built)} Dashboards of closed sessions are alive"
