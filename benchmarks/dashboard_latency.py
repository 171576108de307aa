"""Latency, cold start and memory of the dashboard in a real headless browser.

Run: ``python benchmarks/dashboard_latency.py [--data DIR] [--workers N] [--repeats 10] [--sessions 4] [--skip-new]``
(default: the shipped sample data).  Needs Debian's ``/usr/bin/chromium``.

It serves ``panel serve dashboard/app.py`` (as the README does) and drives the
page with Playwright:

1. Cold start: from launching the server process to the first complete render
   of the first page (the camera-distortion figure present and the document
   idle), and the load of a second page on the warm server.
2. Latency of a control change to the updated plot: the widget's model value
   is set in the page (exactly what a user's change sends), and the clock
   stops when the target figure's data source has changed and two animation
   frames have passed (the new data painted).  Every change uses a value not
   seen before, so the pipeline's cache never hides the work.  Cheap controls
   (correction stages, the e < cut and the size range, radial bins) and
   expensive ones (omega*, PSF fit order) on the profiles tab (stars re-measured,
   PSF re-fitted), and omega* again on the corrections tab, where every galaxy
   is re-corrected too (the worst case).
3. Memory per extra browser session: the server's resident memory after the
   first page, and again after ``--sessions`` more pages are loaded and kept
   open.

4. First visit of each tab in a fresh session (click to its first figure with
   data and the document idle); the slowest counts.  The server makes every
   tab's data for the default settings in the background after its first page
   (:mod:`dashboard.warmup`); every figure after the cold start is taken once
   that is done (its log line, whose time is printed).
5. Many users at once: ``--concurrent`` pages (default 8) opened together,
   each timed from its request to its first complete render; then 200
   control changes spread over them, the server's resident memory with those
   sessions open; and a second round (the pages closed, as many new ones, 200
   more changes) to see whether the memory grows.

Goals (issue 5): p95 < 300 ms for cheap controls, < 1.5 s for expensive ones,
cold start < 10 s, < 30 MB per extra session.  Issue 9 section 6: the slowest
tab's first visit < 2 s; each of 8 concurrent sessions complete within 15 s;
server RSS after them and 200 control changes < 600 MB, and not growing on a
second round (< 5 % more).
"""

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dashboard.testing import CHROMIUM, CHROMIUM_ARGS, serve, wait_for_figures  # noqa: E402

GOALS = {"cheap_p95_ms": 300.0, "expensive_p95_ms": 1500.0, "cold_start_s": 10.0, "session_mb": 30.0,
         "first_tab_visit_s": 2.0, "concurrent_render_s": 15.0, "rss_after_rounds_mb": 600.0,
         "rss_growth_fraction": 0.05}

#: A figure each tab draws first: its first visit ends when it has data (the table tab has
#: none: its visit ends when its table shows rows).
TAB_FIGURE = {"distortion": "wf_shear", "psf": "psf_fit", "psf_qa": "residual_fit", "profiles": "inst_e1r",
              "galaxies": "er_e1r", "corrections": "corr_e1r", "survey": "survey_every", "table": None,
              "validity": "errors_a", "shear": "shear", "teaching": "whatif_image", "story": "story_wf_shear"}
#: A tab's own views after its first (``pn.Tabs`` inside it, each made when first shown): the start
#: of the view's title and a figure it draws first.  Each counts as a first visit too.
INNER_VIEWS = {"psf_qa": [("Mean residuals and rho", "rho1")]}
#: Cheap and expensive changes a round of users makes (control, property, values to cycle through).
ROUND_CHANGES = (("e_max", "value", [0.9, 0.8, 0.7, 1.0]), ("radial_bins", "value", [6, 7, 9, 8]),
                 ("whisker_scale", "value", [50.0, 60.0, 40.0]), ("fit_order", "value", [4, 5]))

#: JavaScript: set a control by its css class (as a user's change sends it); true if found.
SET_JS = """([cls, prop, value]) => {
    for (const m of Bokeh.documents[0]._all_models.values()) {
        if (m.css_classes && m.css_classes.includes(cls) && prop in m) { m[prop] = value; return true; }
    }
    return false;
}"""

#: JavaScript: is the document idle with the figure (or widget) named ``name`` present
#: and, for a figure, holding data?
READY_JS = """(name) => {
    if (!window.Bokeh || !Bokeh.documents.length || !Bokeh.documents[0].is_idle) return false;
    const live = new Set();
    for (const root of Bokeh.documents[0].roots()) for (const m of root.references()) live.add(m);
    const found = [...live].filter((m) => m.name === name);
    if (found.length !== 1) return false;
    if (!found[0].renderers) return true;
    return found[0].renderers.some((r) => {
        const d = r.data_source && r.data_source.data;
        const columns = d instanceof Map ? Array.from(d.values()) : Object.values(d || {});
        return columns.length > 0 && columns[0].length > 0;
    });
}"""

#: JavaScript: set a control (css class ctl-<name>) to a value and resolve with the
#: milliseconds until the named figure's data changed and was painted.
CHANGE_JS = """async ([cls, prop, value, figure, timeout]) => {
    const doc = Bokeh.documents[0];
    let widget = null;
    for (const m of doc._all_models.values()) {
        if (m.css_classes && m.css_classes.includes(cls) && prop in m) { widget = m; break; }
    }
    if (widget === null) throw new Error('no widget ' + cls);
    const fig = doc.get_model_by_name(figure);
    if (fig === null) throw new Error('no figure ' + figure);
    let changed = false;
    for (const r of fig.renderers) {
        if (!r.data_source) continue;
        r.data_source.change.connect(() => { changed = true; });
        r.data_source.properties.data.change.connect(() => { changed = true; });
    }
    const frame = () => new Promise((resolve) => requestAnimationFrame(resolve));
    const t0 = performance.now();
    widget[prop] = value;
    while (!changed) {
        if (performance.now() - t0 > timeout) return -1;
        await frame();
    }
    await frame(); await frame();
    return performance.now() - t0;
}"""


def rss_mb(pid):
    """Resident memory of a process and its children, MB (from /proc)."""
    total = 0
    pids = [pid]
    children = Path(f"/proc/{pid}/task/{pid}/children")
    if children.exists():
        pids += [int(p) for p in children.read_text().split()]
    for p in pids:
        for line in Path(f"/proc/{p}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                total += int(line.split()[1])
    return total / 1024.0


def open_page(browser, url, timeout=180000):
    page = browser.new_page(viewport={"width": 1600, "height": 1000})
    errors = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.goto(url, timeout=timeout)
    wait_for_figures(page, ["wf_shear"], timeout=timeout)
    page.wait_for_function("() => Bokeh.documents[0].is_idle", timeout=timeout)
    return page, errors


def show_tab(page, title, figure):
    page.locator(".bk-tab", has_text=title).first.click()
    wait_for_figures(page, [figure], timeout=180000)
    page.wait_for_timeout(500)


def measure(page, name, prop, values, figure, timeout):
    times = []
    for value in values:
        ms = page.evaluate(CHANGE_JS, [f"ctl-{name}", prop, value, figure, timeout])
        if ms < 0:
            print(f"  {name} = {value!r}: no update of {figure} within {timeout / 1000:.0f} s")
            continue
        times.append(ms)
        page.wait_for_timeout(150)  # let the server settle between changes
    return np.array(times)


def summary(label, times, goal):
    if times.size == 0:
        print(f"{label:34s}  no measurement")
        return None
    p50, p95 = np.percentile(times, 50), np.percentile(times, 95)
    verdict = "ok" if p95 < goal else "ABOVE GOAL"
    print(f"{label:34s}  n={times.size:2d}  p50 {p50:7.0f} ms  p95 {p95:7.0f} ms  max {times.max():7.0f} ms"
          f"  (goal p95 < {goal:.0f} ms: {verdict})")
    return p95


def first_visits(browser, url):
    """Seconds from a click on each tab (first visit of a fresh session) to its
    first figure with data and the document idle, in tab-bar order; and of each of a
    tab's own views after its first (:data:`INNER_VIEWS`)."""
    from dashboard import tabs

    page, _ = open_page(browser, url)
    times = {}
    for tab in tabs.TABS:
        if tab.name == "distortion":  # the first page shows it already
            continue
        t = time.perf_counter()
        page.locator(".bk-tab", has_text=tab.title).first.click()
        if TAB_FIGURE[tab.name] is None:
            page.locator(".tabulator-row:visible").first.wait_for(timeout=180000)
        else:
            page.wait_for_function(READY_JS, arg=TAB_FIGURE[tab.name], timeout=180000)
        times[tab.name] = time.perf_counter() - t
        for title, figure in INNER_VIEWS.get(tab.name, ()):
            t = time.perf_counter()
            page.locator(".bk-tab", has_text=title).first.click()
            page.wait_for_function(READY_JS, arg=figure, timeout=180000)
            times[f"{tab.name}: {title}"] = time.perf_counter() - t
    page.close()
    return times


def _ready(page, name):
    try:
        return page.evaluate(READY_JS, name)
    except Exception:  # noqa: BLE001 - the page is still navigating (no document yet)
        return False


def concurrent_round(browser, url, n_pages, n_changes, timeout=180.0):
    """Open ``n_pages`` pages at once; the seconds each took to its first complete
    render; then ``n_changes`` control changes spread over them, each awaited."""
    pages = [browser.new_page(viewport={"width": 1280, "height": 800}) for _ in range(n_pages)]
    start = time.perf_counter()
    for page in pages:
        page.goto(url, wait_until="commit", timeout=int(timeout * 1000))
    rendered = {}
    while len(rendered) < n_pages and time.perf_counter() - start < timeout:
        for k, page in enumerate(pages):
            if k not in rendered and _ready(page, "wf_shear"):
                rendered[k] = time.perf_counter() - start
    seconds = np.array([rendered.get(k, np.inf) for k in range(n_pages)])
    done = 0
    for step in range(n_changes):
        page = pages[step % n_pages]
        name, prop, values = ROUND_CHANGES[step % len(ROUND_CHANGES)]
        value = values[(step // len(ROUND_CHANGES)) % len(values)]
        if page.evaluate(SET_JS, [f"ctl-{name}", prop, value]):
            done += 1
        # the server has applied it when it writes it into the page's URL
        page.wait_for_function("(text) => window.location.search.includes(text)", arg=f"{name}={value}",
                               timeout=int(timeout * 1000))
        page.wait_for_function(READY_JS, arg="wf_shear", timeout=int(timeout * 1000))
    return pages, seconds, done


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="data set directory (default: the shipped sample data)")
    parser.add_argument("--repeats", type=int, default=10, help="changes per control")
    parser.add_argument("--sessions", type=int, default=4, help="extra browser sessions for the memory figure")
    parser.add_argument("--log", default=None, help="file for the server's output")
    parser.add_argument("--workers", type=int, default=None,
                        help="the server's expensive recomputes on a local dask cluster of N workers "
                             "(panel serve ... --args --workers N; e.g. 2 for a 200-pointing survey)")
    parser.add_argument("--concurrent", type=int, default=8, help="pages opened at once (issue 9 section 6)")
    parser.add_argument("--changes", type=int, default=200, help="control changes per round of concurrent pages")
    parser.add_argument("--skip-new", action="store_true",
                        help="skip the tab visits and the concurrent rounds (sections 4-5): sections 1-3 only, "
                             "e.g. on a large survey")
    parser.add_argument("--only-new", action="store_true",
                        help="measure only the tab visits and the concurrent rounds (sections 4-5)")
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    n = args.repeats
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        start = time.perf_counter()
        log = Path(args.log) if args.log else Path(tempfile.mkdtemp(prefix="ksbcore-latency-")) / "panel.log"
        app_args = [] if args.workers is None else ["--workers", args.workers]
        with serve(args.data, log=log, timeout=180, app_args=app_args) as (url, process):
            page, errors = open_page(browser, url)
            cold = time.perf_counter() - start
            rss_one = rss_mb(process.pid)
            t = time.perf_counter()
            second, _ = open_page(browser, url)
            warm = time.perf_counter() - t
            second.close()
            print(f"data: {args.data or 'shipped sample data'}"
                  + ("" if args.workers is None else f", --workers {args.workers}"))
            # the server makes every tab's data for the defaults in the background (dashboard.warmup)
            # after the first page: the figures below are of a server that has done so
            print(f"warm-up (every tab's default data, in the background): {wait_for_warm_up(log):6.1f} s")
            if args.only_new:
                page.close()
                return new_goals(browser, url, process, args)
            print(f"cold start (server launch to first complete render): {cold:6.2f} s  "
                  f"(goal < {GOALS['cold_start_s']:.0f} s: {'ok' if cold < GOALS['cold_start_s'] else 'ABOVE GOAL'})")
            print(f"page load on the warm server:                         {warm:6.2f} s")

            print("\ncheap controls (display and cuts: no re-measurement)")
            show_tab(page, "Corrections", "corr_e1r")
            page.evaluate(CHANGE_JS, ["ctl-subsample", "active", 1, "corr_e1r", 30000])  # large galaxies
            stages = [[1, 2, 3], [0, 1, 2, 3]] * (n // 2 + 1)
            cheap = [measure(page, "stages", "active", stages[:n], "corr_e1r", 30000)]
            summary("correction stages (corrections)", cheap[-1], GOALS["cheap_p95_ms"])
            cheap.append(measure(page, "e_max", "value", list(np.round(np.linspace(0.98, 0.6, n), 3)),
                                 "corr_e1r", 30000))
            summary("e < cut (corrections)", cheap[-1], GOALS["cheap_p95_ms"])
            page.evaluate(CHANGE_JS, ["ctl-subsample", "active", 0, "corr_e1r", 30000])  # small galaxies
            ranges = [[round(1.0 + 0.01 * k, 2), 1.5] for k in range(1, n + 1)]
            cheap.append(measure(page, "small_range", "value", ranges, "corr_e1r", 10000))
            summary("small-galaxy d' range (corrections)", cheap[-1], GOALS["cheap_p95_ms"])
            show_tab(page, "Profiles (fig:inst)", "inst_e1r")
            bins = [9 + k for k in range(n)]
            cheap.append(measure(page, "radial_bins", "value", bins, "inst_e1r", 30000))
            summary("radial bins (profiles)", cheap[-1], GOALS["cheap_p95_ms"])
            all_cheap = np.concatenate(cheap)
            cheap_p95 = summary("all cheap controls", all_cheap, GOALS["cheap_p95_ms"])

            print("\nexpensive controls (re-measure stars / re-fit the PSF and re-correct every galaxy)")
            omegas = list(np.round(2.0 + 0.05 * np.arange(1, n + 1), 3))
            expensive = [measure(page, "omega_star", "value", omegas, "inst_e1r", 120000)]
            summary("omega* (profiles)", expensive[-1], GOALS["expensive_p95_ms"])
            orders = [4, 3, 2, 6, 1, 7, 0][:max(1, min(n, 7))]
            expensive.append(measure(page, "fit_order", "value", orders, "inst_e1r", 120000))
            summary("PSF fit order (profiles)", expensive[-1], GOALS["expensive_p95_ms"])
            show_tab(page, "Corrections", "corr_e1r")
            omegas = list(np.round(2.0 - 0.05 * np.arange(1, n + 1), 3))
            expensive.append(measure(page, "omega_star", "value", omegas, "corr_e1r", 120000))
            summary("omega* (corrections: + galaxies)", expensive[-1], GOALS["expensive_p95_ms"])
            expensive_p95 = summary("all expensive controls", np.concatenate(expensive), GOALS["expensive_p95_ms"])

            print("\nmemory")
            # from here: the latency runs above filled the pipeline's caches, which are not a session's cost
            rss_one = rss_mb(process.pid)
            pages = []
            for _ in range(args.sessions):
                pages.append(open_page(browser, url)[0])
            time.sleep(2)
            rss_more = rss_mb(process.pid)
            per = (rss_more - rss_one) / max(1, args.sessions)
            print(f"server RSS with 1 session: {rss_one:7.1f} MB; with {1 + args.sessions}: {rss_more:7.1f} MB; "
                  f"per extra session {per:5.1f} MB (goal < {GOALS['session_mb']:.0f} MB: "
                  f"{'ok' if per < GOALS['session_mb'] else 'ABOVE GOAL'})")
            for p in pages:
                p.close()
            print(f"\nconsole errors on the measured page: {len(errors)}")
            for e in errors[:5]:
                print("  ", e)
            page.close()
            figures = {} if args.skip_new else new_goals(browser, url, process, args)
        browser.close()
    return {"cold_start_s": cold, "cheap_p95_ms": cheap_p95, "expensive_p95_ms": expensive_p95,
            "session_mb": per, **figures}


def _verdict(ok):
    return "ok" if ok else "ABOVE GOAL"


def wait_for_warm_up(log, timeout=600.0):
    """Seconds the server's warm-up took (its log line), once it is done (the file polled)."""
    pattern = re.compile(r"warm-up of .* done in ([0-9.]+) s")
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        found = pattern.search(Path(log).read_text(errors="replace"))
        if found:
            return float(found.group(1))
        time.sleep(0.2)
    raise TimeoutError(f"the server's warm-up did not finish within {timeout:.0f} s (see {log})")


def new_goals(browser, url, process, args):
    """Sections 4 and 5 of the docstring (issue 9 section 6); prints and returns the figures."""
    print("\nfirst visit of each tab (fresh session)")
    visits = first_visits(browser, url)
    for name, seconds in visits.items():
        print(f"  {name:40s} {seconds:6.2f} s")
    slowest = max(visits, key=visits.get)
    goal = GOALS["first_tab_visit_s"]
    print(f"slowest first visit: {slowest} {visits[slowest]:.2f} s (goal < {goal:.0f} s: "
          f"{_verdict(visits[slowest] < goal)})")

    rounds = []
    for label in ("first", "second"):
        print(f"\n{label} round: {args.concurrent} pages at once, then {args.changes} control changes")
        pages, seconds, done = concurrent_round(browser, url, args.concurrent, args.changes)
        goal = GOALS["concurrent_render_s"]
        print(f"  first complete render per page: {', '.join(f'{s:.1f}' for s in seconds)} s; slowest "
              f"{seconds.max():.1f} s (goal each < {goal:.0f} s: {_verdict(seconds.max() < goal)})")
        rss = rss_mb(process.pid)
        rounds.append(rss)
        goal = GOALS["rss_after_rounds_mb"]
        print(f"  {done} changes made; server RSS with these pages open: {rss:7.1f} MB "
              f"(goal < {goal:.0f} MB: {_verdict(rss < goal)})")
        for page in pages:
            page.close()
    growth = rounds[1] / rounds[0] - 1.0
    goal = GOALS["rss_growth_fraction"]
    print(f"RSS growth from the first round to the second: {100 * growth:+.1f} % "
          f"(goal < {100 * goal:.0f} %: {_verdict(growth < goal)})")
    return {"first_tab_visit_s": visits[slowest], "concurrent_render_s": float(seconds.max()),
            "rss_after_rounds_mb": max(rounds), "rss_growth_fraction": growth}


if __name__ == "__main__":
    main()
