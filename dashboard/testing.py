"""Serve the dashboard in a subprocess and read its Bokeh document from a page
(used by tests/test_dashboard_browser.py and benchmarks/dashboard_latency.py).

The server is ``panel serve dashboard/app.py`` exactly as the README says, on
127.0.0.1 and a free port, with this checkout first on ``PYTHONPATH``; it is
always terminated (its whole process group).  The helpers below wait on
conditions in the page (figures with data, BokehJS's idle state, the query
string, a recorded loading history), never on a fixed delay.
"""

import contextlib
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
APP = REPO / "dashboard" / "app.py"
CHROMIUM = "/usr/bin/chromium"
#: Launch arguments for Debian's chromium (no browser download works here).
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _die_with_parent():
    """In the child: ask Linux to send SIGTERM when the parent (the test run)
    dies, so a killed or timed-out pytest leaves no server behind."""
    try:
        import ctypes

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(command, log, env):
    return subprocess.Popen(command, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, start_new_session=True,
                            env=env, preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)


def _stop(process):
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    try:
        process.wait(10)
    except subprocess.TimeoutExpired:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGKILL)
        process.wait(10)


def _listening(log_path, port):
    """Has *our* server bound the port?  Bokeh logs this line only after its own
    bind succeeded; a connect() alone could reach another process that holds
    the port between :func:`free_port` and the bind (six test runs share this
    machine)."""
    try:
        text = Path(log_path).read_text(errors="replace")
    except OSError:
        return False
    return f"Bokeh app running at: http://127.0.0.1:{port}/" in text


def server_environment(warnings="ignore"):
    """The server's environment: this checkout's ``dashboard`` and ``ksbcore``
    first on the path (an installed copy elsewhere must not be served instead);
    ``warnings`` is its ``PYTHONWARNINGS``."""
    path = [str(REPO), *filter(None, os.environ.get("PYTHONPATH", "").split(os.pathsep))]
    return {**os.environ, "PYTHONPATH": os.pathsep.join(dict.fromkeys(path)), "PYTHONWARNINGS": warnings}


@contextlib.contextmanager
def serve(data=None, port=None, timeout=90.0, log=None, attempts=3, extra_args=(), warnings="ignore", app_args=()):
    """Run ``panel serve dashboard/app.py [--args --data DATA ...]``; yield ``(url, process)``.

    ``data`` is a path or a list of paths (one ``--data`` each); ``app_args``
    are further words after ``--args`` (e.g. ``["--workers", "1"]``);
    ``extra_args`` are ``panel serve``'s own.

    Waits until the server says it listens (its log line, not a probe of the
    port: see :func:`_listening`); a port taken in the meantime gets a new
    free port, up to ``attempts`` times.  The server's output goes to ``log``
    (a path; a temporary file otherwise).  ``warnings`` is the server's
    ``PYTHONWARNINGS`` (e.g. ``"ignore,default::RuntimeWarning"`` to see the
    pipeline's RuntimeWarnings in the log).
    """
    env = server_environment(warnings)
    with contextlib.ExitStack() as stack:
        if log is None:
            log = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="ksbcore-serve-"))) / "panel.log"
        for attempt in range(attempts):
            chosen = port or free_port()
            command = [sys.executable, "-m", "panel", "serve", str(APP), "--address", "127.0.0.1",
                       "--port", str(chosen), "--allow-websocket-origin", f"127.0.0.1:{chosen}", "--num-procs", "1",
                       *extra_args]
            paths = [] if data is None else [data] if isinstance(data, (str, os.PathLike)) else list(data)
            words = [w for path in paths for w in ("--data", str(path))] + [str(w) for w in app_args]
            if words:
                command += ["--args", *words]
            with open(log, "w") as out:
                process = _start(command, out, env)
            deadline = time.monotonic() + timeout
            try:
                while not _listening(log, chosen):
                    if process.poll() is not None:
                        break
                    if time.monotonic() > deadline:
                        raise TimeoutError(f"panel serve did not listen on port {chosen} within {timeout:.0f} s "
                                           f"(see {log})")
                    time.sleep(0.1)
            except BaseException:
                _stop(process)
                raise
            if process.poll() is None:
                break
            text = Path(log).read_text(errors="replace")
            if "already in use" not in text or port is not None or attempt == attempts - 1:
                raise RuntimeError(f"panel serve exited with status {process.returncode}: {text[-2000:]}")
        try:
            yield f"http://127.0.0.1:{chosen}/app", process
        finally:
            _stop(process)


#: JavaScript: the data of every renderer of the figure named ``name`` (null when absent).
FIGURE_DATA_JS = """(name) => {
    if (!window.Bokeh || !Bokeh.documents.length) return null;
    const fig = Bokeh.documents[0].get_model_by_name(name);
    if (!fig) return null;
    const plain = (d) => {
        const out = {};
        const entries = d instanceof Map ? Array.from(d.entries()) : Object.entries(d);
        for (const [k, v] of entries) out[k] = Array.from(v, (x) => (ArrayBuffer.isView(x) ? Array.from(x) : x));
        return out;
    };
    return fig.renderers.filter((r) => r.data_source && r.data_source.data).map((r) => plain(r.data_source.data));
}"""

#: JavaScript: is the document ready and does it hold every named figure?
FIGURES_PRESENT_JS = """(names) => {
    if (!window.Bokeh || !Bokeh.documents.length) return false;
    const doc = Bokeh.documents[0];
    return names.every((n) => doc.get_model_by_name(n) !== null);
}"""

#: JavaScript: set a widget model's value by its css class ctl-<parameter> (as a user's change would).
SET_VALUE_JS = """([cls, value]) => {
    for (const m of Bokeh.documents[0]._all_models.values()) {
        if (m.css_classes && m.css_classes.includes(cls) && 'value' in m) { m.value = value; return true; }
    }
    return false;
}"""


def figure_data(page, name):
    return page.evaluate(FIGURE_DATA_JS, name)


def wait_for_figures(page, names, timeout=60000):
    page.wait_for_function(FIGURES_PRESENT_JS, arg=list(names), timeout=timeout)


#: JavaScript: is the document ready, does it hold every named figure, and has
#: each at least one renderer with data (a figure's data can follow the figure)?
FIGURES_WITH_DATA_JS = """(names) => {
    if (!window.Bokeh || !Bokeh.documents.length) return false;
    const doc = Bokeh.documents[0];
    return names.every((n) => {
        const fig = doc.get_model_by_name(n);
        if (!fig) return false;
        return fig.renderers.some((r) => {
            const d = r.data_source && r.data_source.data;
            if (!d) return false;
            const columns = d instanceof Map ? Array.from(d.values()) : Object.values(d);
            return columns.length > 0 && columns[0].length > 0;
        });
    });
}"""

#: JavaScript: has the first document rendered every root (BokehJS's own idle state)?
IDLE_JS = "() => !!(window.Bokeh && Bokeh.documents.length && Bokeh.documents[0].is_idle)"

#: JavaScript: start recording whether the model with css class ``cls`` is
#: loading (Panel's ``pn-loading`` class), at every change, in
#: ``window.__loading[cls]`` (a list of booleans, the current value first).
RECORD_LOADING_JS = """(cls) => {
    window.__loading = window.__loading || {};
    for (const m of Bokeh.documents[0]._all_models.values()) {
        if (m.css_classes && m.css_classes.includes(cls)) {
            const log = window.__loading[cls] = [m.css_classes.includes('pn-loading')];
            m.property('css_classes').change.connect(() => log.push(m.css_classes.includes('pn-loading')));
            return log;
        }
    }
    throw new Error('no model with css class ' + cls);
}"""


def wait_for_data(page, names, timeout=120000):
    """Wait until every named figure is in the document with some data."""
    page.wait_for_function(FIGURES_WITH_DATA_JS, arg=list(names), timeout=timeout)


def wait_for_idle(page, timeout=120000):
    """Wait until BokehJS has rendered the document (``Document.is_idle``)."""
    page.wait_for_function(IDLE_JS, timeout=timeout)


def wait_for_url(page, text, timeout=120000):
    """Wait until the page's query string holds ``text`` (the server syncs the
    URL in its own message, which may come after the plots' data, and so after
    an expensive recompute: the exact method's first run on the tiny data set is
    11 s of CPU, over 60 s on two cores kept busy by other work)."""
    page.wait_for_function("(text) => window.location.search.includes(text)", arg=text, timeout=timeout)


def record_loading(page, cls):
    """Record the loading state of the model with css class ``cls`` from now on
    (see :func:`loading_history`)."""
    return page.evaluate(RECORD_LOADING_JS, cls)


def loading_history(page, cls):
    """The loading states recorded since :func:`record_loading` (oldest first)."""
    return page.evaluate("(cls) => Array.from(window.__loading[cls])", cls)


def console_errors(page):
    """The console errors and uncaught exceptions of a Playwright page, collected as they come."""
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(str(e)))
    return errors


def open_page(page, url, query=""):
    """Open the served app at ``url + query`` (a 1600x1000 window) and wait until it
    has rendered: the first figure has data and Bokeh is idle.  Returns the list
    that collects the page's console errors.  Timeouts are generous: the machine's
    two cores may be busy with other work."""
    errors = console_errors(page)
    page.set_default_timeout(120000)
    page.set_viewport_size({"width": 1600, "height": 1000})
    page.goto(url + query, timeout=120000)
    wait_for_data(page, ["wf_shear"])
    wait_for_idle(page)
    return errors
