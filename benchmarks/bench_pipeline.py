"""Timing of the cached pipeline, and its tab:stats and shear, on a data set.

    python benchmarks/bench_pipeline.py [--data DIR] [--repeat 3]

Prints the time (wall clock and, for a shared machine, this process's CPU
time) of a cold run and of re-runs after each kind of parameter change (the
dashboard calls ``Pipeline.run`` on every widget change), which steps each
change re-ran, then the tab:stats table and a summary of the recovered shear
against the truth.  Goals on the sample data (issue 13): cold run under 2 s,
an omega_star change under 0.4 s, a weight-rule change (omega_min) under 1 s;
cheap changes -- size cuts, e_max, radial_bins -- well under 0.3 s.
"""

import argparse
import dataclasses
import time

import numpy as np

from ksbcore.pipeline import Params, Pipeline


def timed(pipe, params, repeat):
    """Best-of-``repeat`` time of ``pipe.run(params)`` on a pipeline whose
    cache holds everything except the run's own result and what ``params``
    invalidates (each repeat drops the entries the change made)."""
    best = (np.inf, np.inf)
    before = dict(pipe.calls)
    for _ in range(repeat):
        keys = {kind: set(cache._values) for kind, cache in pipe._caches.items()}
        start, cpu = time.perf_counter(), time.process_time()
        pipe.run(params)
        best = min(best, (time.perf_counter() - start, time.process_time() - cpu))
        for kind, cache in pipe._caches.items():
            for key in set(cache._values) - keys.get(kind, set()):
                del cache._values[key]
    calls = {k: (v - before[k]) // repeat for k, v in pipe.calls.items() if v != before[k]}
    return best, calls


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default=None, help="data set directory (default: the sample data)")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()

    start, cpu = time.perf_counter(), time.process_time()
    pipe = Pipeline(args.data)
    base = Params()
    result = pipe.run(base)
    cold, cold_cpu = time.perf_counter() - start, time.process_time() - cpu
    n_gal = len(result.galaxies)
    n_star = sum(len(t) for t in result.stars.values())
    print(f"data set {pipe.dataset.name!r} (simulated: {pipe.dataset.simulated}): "
          f"{n_star} stars, {n_gal} galaxies in {len(pipe.dataset.of_kind('galaxies'))} pointings")
    print(f"cold run: {cold:.2f} s wall, {cold_cpu:.2f} s CPU (goal < 2 s)  (steps: {pipe.calls})")
    changes = {
        "e_max 0.9": dict(e_max=0.9),
        "small_range (1.1, 1.6)": dict(small_range=(1.1, 1.6)),
        "large_min 1.2": dict(large_min=1.2),
        "radial_bins 12": dict(radial_bins=12),
        "fit_order 4": dict(fit_order=4),
        "clip_sigma 2.5": dict(clip_sigma=2.5),
        "method paper": dict(method="paper"),
        "distortion cubic": dict(distortion="cubic"),
        "omega_star 2.5": dict(omega_star=2.5),
        "omega_min 2.5": dict(omega_min=2.5),
    }
    goals = {"omega_star 2.5": " (goal < 0.4 s)", "omega_min 2.5": " (goal < 1 s)"}
    print(f"\n{'change':26s} {'wall (s)':>9s} {'CPU (s)':>8s}  steps re-run")
    for label, change in changes.items():
        (elapsed, cpu), calls = timed(pipe, dataclasses.replace(base, **change), args.repeat)
        print(f"{label:26s} {elapsed:9.3f} {cpu:8.3f}  {calls or '-'}{goals.get(label, '')}")

    print("\ntab:stats (chips", list(base.chips), ")")
    stats = result.stats.copy()
    for name in stats.colnames[3:]:
        stats[name].format = "+.4f"
    stats.pprint(max_lines=-1, max_width=-1)
    shear = result.shear
    if "gamma1_true" in shear.colnames and len(shear):
        for k in (1, 2):
            diff = np.asarray(shear[f"gamma{k}"]) - np.asarray(shear[f"gamma{k}_true"])
            err = np.asarray(shear[f"gamma{k}_err"])
            ok = np.isfinite(diff) & np.isfinite(err) & (err > 0)
            chi = diff[ok] / err[ok]
            print(f"gamma{k}: mean(recovered - true) = {diff[ok].mean():+.4f} +- "
                  f"{diff[ok].std(ddof=1) / np.sqrt(ok.sum()):.4f}; chi2/dof = {np.mean(chi**2):.2f} "
                  f"over {ok.sum()} chips; mean 1-sigma error {err[ok].mean():.4f}")
        t1, g1 = np.asarray(shear["gamma1_true"]), np.asarray(shear["gamma1"])
        ok = np.isfinite(g1)
        slope = np.polyfit(np.concatenate([t1[ok], np.asarray(shear["gamma2_true"])[ok]]),
                           np.concatenate([g1[ok], np.asarray(shear["gamma2"])[ok]]), 1)
        print(f"recovered = m * true + c: m = {slope[0]:.3f}, c = {slope[1]:+.4f}")


if __name__ == "__main__":
    main()
