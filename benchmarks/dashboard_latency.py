"""Latency, cold start and memory of the dashboard in a real headless browser.

Run: ``python benchmarks/dashboard_latency.py [--data DIR] [--repeats 10] [--sessions 4]``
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

Goals (issue 5): p95 < 300 ms for cheap controls, < 1.5 s for expensive ones,
cold start < 10 s, < 30 MB per extra session.
"""

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from dashboard.testing import CHROMIUM, CHROMIUM_ARGS, serve, wait_for_figures  # noqa: E402

GOALS = {"cheap_p95_ms": 300.0, "expensive_p95_ms": 1500.0, "cold_start_s": 10.0, "session_mb": 30.0}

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


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default=None, help="data set directory (default: the shipped sample data)")
    parser.add_argument("--repeats", type=int, default=10, help="changes per control")
    parser.add_argument("--sessions", type=int, default=4, help="extra browser sessions for the memory figure")
    parser.add_argument("--log", default=None, help="file for the server's output")
    args = parser.parse_args(argv)
    from playwright.sync_api import sync_playwright

    n = args.repeats
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        start = time.perf_counter()
        with serve(args.data, log=args.log, timeout=180) as (url, process):
            page, errors = open_page(browser, url)
            cold = time.perf_counter() - start
            rss_one = rss_mb(process.pid)
            t = time.perf_counter()
            second, _ = open_page(browser, url)
            warm = time.perf_counter() - t
            second.close()
            print(f"data: {args.data or 'shipped sample data'}")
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
        browser.close()
    return {"cold_start_s": cold, "cheap_p95_ms": cheap_p95, "expensive_p95_ms": expensive_p95,
            "session_mb": per}


if __name__ == "__main__":
    main()
