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

# Serve the code beside this file: a checkout's own dashboard and ksbcore come before an
# installed copy (``pip install -e`` of another checkout would otherwise win).
_ROOT = str(Path(__file__).resolve().parent.parent)
if sys.path[:1] != [_ROOT]:
    sys.path.insert(0, _ROOT)

from dashboard import data  # noqa: E402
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
    """Put a clear message where the dashboard would be."""
    template.main.append(pn.pane.Alert(
        f"### The dashboard cannot start\n{message}\n\nServe the sample data with `panel serve dashboard/app.py`, "
        "or your own data set with `panel serve dashboard/app.py --args --data PATH` (a directory with a "
        "`dataset.toml` manifest; see the README).", alert_type="danger", name="error_alert",
        sizing_mode="stretch_width"))
    return template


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
    template = pn.template.FastListTemplate(title=TITLE, sidebar_width=330, main_max_width="1500px",
                                            accent_base_color="#0072B2", header_background="#0072B2",
                                            font="sans-serif")
    try:
        pipeline = data.get_pipeline(data.data_argument(argv))
        dashboard = Dashboard(pipeline, location=location)
        controls = dashboard.controls()
    except (KsbcoreError, ValueError, OSError) as exc:
        return error_page(f"**{exc}**", template)
    except Exception as exc:  # a bug: still a message in the page, and the traceback in the server log
        log.exception("dashboard start-up failed")
        return error_page(f"**Unexpected error ({type(exc).__name__}):** {exc}", template)
    template.sidebar.append(controls)
    template.main.append(dashboard)
    template.dashboard = dashboard  # for tests and benchmarks
    return template


if pn.state.served:
    build_page(sys.argv, location=pn.state.location).servable(title=TITLE)
