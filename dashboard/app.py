"""The ksbcore dashboard page.

Serve it on the shipped (simulated) sample data::

    panel serve dashboard/app.py

or on your own data set (a directory with a ``dataset.toml``, see the README)::

    panel serve dashboard/app.py --args --data PATH

A bad path or bad data gives a message in the page, not a blank page.
"""

import logging
import sys
from pathlib import Path

import panel as pn
from panel.io.resources import LOCAL_DIST

# Serve the code beside this file: a checkout's own dashboard and ksbcore come before an
# installed copy (``pip install -e`` of another checkout would otherwise win).
_ROOT = str(Path(__file__).resolve().parent.parent)
if sys.path[:1] != [_ROOT]:
    sys.path.insert(0, _ROOT)

from dashboard import data, serverlog  # noqa: E402
from dashboard.text import literal  # noqa: E402
from dashboard.viewer import Dashboard  # noqa: E402
from ksbcore.errors import KsbcoreError  # noqa: E402

log = logging.getLogger(__name__)
TITLE = "ksbcore: RRG weak-lensing diagnostics"

pn.extension("tabulator", sizing_mode="fixed", notifications=False)


# Panel's Fast design links a Google Fonts stylesheet: offline (a cluster node, CI) that is a
# failed request and a console error.  Drop the link; the font falls back to sans-serif.
# (A subclass would not do: Panel resolves the design's files by its class name.)
pn.theme.fast.Fast._resources = {**pn.theme.fast.Fast._resources, "font": {}}


def error_page(message, template):
    """Put a clear message where the dashboard would be.

    ``message`` is Markdown: text from data, paths or exceptions in it must
    have gone through :func:`dashboard.text.literal`."""
    template.main.append(pn.pane.Alert(
        f"### The dashboard cannot start\n{message}\n\nServe the sample data with `panel serve dashboard/app.py`, "
        "or your own data set with `panel serve dashboard/app.py --args --data PATH` (a directory with a "
        "`dataset.toml` manifest; see the README).", alert_type="danger", name="error_alert",
        sizing_mode="stretch_width"))
    return template


def _panel_files_from_this_server():
    """Make Panel point this session's stylesheets at this server.

    Panel resolves a component's stylesheet URLs against the document's
    ``dist_url``, which it sets only when it renders the page; until then it
    uses its CDN.  The first sessions of a server opened at once were built
    before that and asked the CDN for their styles (offline: an unstyled page
    and console errors).  Set it to what Panel's server page sets."""
    doc = pn.state.curdoc
    if doc is not None and doc.session_context is not None:
        rel_path = pn.state.rel_path
        doc._template_variables.setdefault("dist_url", f"{rel_path}/{LOCAL_DIST}" if rel_path else LOCAL_DIST)


def build_page(argv=None, location=None):
    """The page: a FastListTemplate with the controls in the sidebar and the
    views in the main area, or an error message.

    Parameters
    ----------
    argv : sequence of str, optional
        ``sys.argv`` under ``panel serve`` (reads ``--data PATH``).
    location : panel.io.location.Location, optional
        Where the controls are kept (``pn.state.location`` when served).
    """
    argv = sys.argv if argv is None else argv
    _panel_files_from_this_server()
    template = pn.template.FastListTemplate(title=TITLE, sidebar_width=330, main_max_width="1500px",
                                            accent_base_color="#0072B2", header_background="#0072B2",
                                            font="sans-serif")
    try:
        pipeline = data.get_pipeline(data.data_argument(argv))
        dashboard = Dashboard(pipeline, location=location)
        controls = dashboard.controls()
    except (KsbcoreError, ValueError, OSError) as exc:
        return error_page(f"**{literal(exc)}**", template)
    except Exception as exc:  # a bug: still a message in the page, and the traceback in the server log
        log.exception("dashboard start-up failed")
        return error_page(f"**Unexpected error ({type(exc).__name__}):** {literal(exc)}", template)
    template.sidebar.append(controls)
    template.main.append(dashboard)
    template.dashboard = dashboard  # for tests and benchmarks
    return template


if pn.state.served:
    serverlog.install()
    build_page(sys.argv, location=pn.state.location).servable(title=TITLE)
