"""Serve the dashboard in a subprocess and read its Bokeh document from a page
(used by tests/test_dashboard_browser.py and benchmarks/dashboard_latency.py).

The server is ``panel serve dashboard/app.py`` exactly as the README says, on
127.0.0.1 and a free port; it is always terminated (its whole process group).
"""

import contextlib
import os
import signal
import socket
import subprocess
import sys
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


@contextlib.contextmanager
def serve(data=None, port=None, timeout=90.0, log=None):
    """Run ``panel serve dashboard/app.py [--args --data DATA]``; yield the app URL.

    Waits until the port accepts connections.  The server's output goes to
    ``log`` (a path) or is discarded.
    """
    port = port or free_port()
    command = [sys.executable, "-m", "panel", "serve", str(APP), "--address", "127.0.0.1", "--port", str(port),
               "--allow-websocket-origin", f"127.0.0.1:{port}", "--num-procs", "1"]
    if data is not None:
        command += ["--args", "--data", str(data)]
    out = open(log, "w") if log else subprocess.DEVNULL
    process = subprocess.Popen(command, cwd=REPO, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
                               env={**os.environ, "PYTHONWARNINGS": "ignore"},
                               preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
    try:
        deadline = time.monotonic() + timeout
        while True:
            if process.poll() is not None:
                raise RuntimeError(f"panel serve exited with status {process.returncode} (see {log or 'its output'})")
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    break
            if time.monotonic() > deadline:
                raise TimeoutError(f"panel serve did not listen on port {port} within {timeout:.0f} s")
            time.sleep(0.2)
        yield f"http://127.0.0.1:{port}/app", process
    finally:
        with contextlib.suppress(ProcessLookupError):
            os.killpg(process.pid, signal.SIGTERM)
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(process.pid, signal.SIGKILL)
            process.wait(10)
        if out is not subprocess.DEVNULL:
            out.close()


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
