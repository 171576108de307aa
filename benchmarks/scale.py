"""Throughput of the distributed run against the serial one, in one invocation.

    python benchmarks/scale.py [--strip DIR] [--survey DIR] [--workers 1 2]
                               [--no-separate]

The run that measures every goal below (1- and 2-worker efficiency, memory
per worker at 28 against 200 pointings, and the cluster of separately
started ``dask scheduler`` and ``dask worker`` processes), after making its
two data sets once (the strip about 8 min of CPU, the survey seconds)::

    ksbcore simulate --pointings 28 --out STRIP28 --quiet
    ksbcore simulate --survey --pointings 200 --out SURVEY200
    python benchmarks/scale.py --strip STRIP28 --survey SURVEY200 --workers 1 2

It takes about 3-5 minutes on an idle 2-core machine (each data set: the
serial run, LocalClusters of 1 and 2 workers, then the separate scheduler
and 2 workers; the cluster start-ups are not timed).  Run it on an idle
machine: efficiency is a ratio of wall-clock times.

For each data set -- the 28-pointing Survey Strip (``--strip``, made by
``ksbcore simulate --pointings 28 --out DIR``; without it, a 28-pointing
survey reusing the sample data's 6 pointings stands in, and the output says
so) and a 200-pointing survey (``--survey``, default made here by
``ksbcore simulate --survey --pointings 200``) -- it fits the PSF model once,
then times the per-pointing work (read, measure, correct every pointing)

* serially in this process (:func:`ksbcore.distributed.pointing_columns`
  in a loop, stacked as the distributed run stacks them),
* on a ``LocalCluster`` of 1, 2, ... worker processes (one thread each,
  :func:`ksbcore.distributed.local_cluster`, as ``ksbcore run --workers N``),
  each cluster started fresh (its start-up not timed) so that its workers'
  peak memory is that run's,
* against a scheduler and two workers started as separate processes
  (``dask scheduler``, ``dask worker`` with the profiler off, as the
  docstring of :mod:`ksbcore.distributed` starts them), as a cluster is used,

and prints wall time, time per pointing, parallel efficiency (serial time /
(workers x distributed time)) and each worker's peak resident memory
(VmHWM, reset before each run), and the CPU time the workers and the client spent against
the serial run's (a measure of the distributed run's overhead that the load
of a shared machine does not change).  Goals: efficiency >= 80 % at 2 workers on 28 pointings;
peak memory per worker within 10 % between 28 and 200 pointings; time per
pointing on one worker within 20 % of the serial run's.  Results are checked
equal to the serial run's (every value; NaN where NaN).

Timings on a shared machine are disturbed by the other load: the output
prints the load average before and after.
"""

import argparse
import contextlib
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from dask.distributed import Client

from ksbcore.distributed import PointingMapper, local_cluster, pointing_columns, stack_pointings
from ksbcore.io import load_dataset
from ksbcore.pipeline import Params, Pipeline
from ksbcore.simulate.survey import make_survey


def cpu_seconds():
    """CPU time (user + system) this process has used, s."""
    usage = resource.getrusage(resource.RUSAGE_SELF)
    return usage.ru_utime + usage.ru_stime


def reset_peak_rss():
    """Start this process's peak resident memory afresh (Linux >= 4.0:
    ``/proc/self/clear_refs`` 5), so that it is a run's, not the start-up's
    (a spawned worker's ru_maxrss starts at its parent's size)."""
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")


def peak_rss_mib():
    """This process's peak resident memory since :func:`reset_peak_rss`, MiB (VmHWM)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def same_values(a, b):
    if a.colnames != b.colnames or len(a) != len(b):
        return False
    for name in a.colnames:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        if x.dtype.kind == "f":
            if not (np.array_equal(np.isnan(x), np.isnan(y)) and np.array_equal(x[~np.isnan(x)], y[~np.isnan(y)])):
                return False
        elif not np.array_equal(x, y):
            return False
    return True


def serial_run(dataset, psf, params):
    start, cpu = time.perf_counter(), cpu_seconds()
    table = stack_pointings([pointing_columns(spec, psf, params) for spec in dataset.of_kind("galaxies")])
    return time.perf_counter() - start, cpu_seconds() - cpu, table


def distributed_run(client, dataset, psf, params):
    before = client.run(cpu_seconds)  # also: workers up and connected before the clock starts
    client.run(reset_peak_rss)
    start, cpu = time.perf_counter(), cpu_seconds()
    table = PointingMapper(client, progress=False)(dataset, psf, params)
    elapsed, client_cpu = time.perf_counter() - start, cpu_seconds() - cpu
    after = client.run(cpu_seconds)
    worker_cpu = sum(after[w] - before[w] for w in after if w in before)
    peaks = client.run(peak_rss_mib)
    return elapsed, worker_cpu + client_cpu, table, sorted(peaks.values())


@contextlib.contextmanager
def separate_cluster(n_workers):
    """``dask scheduler`` and ``n_workers`` ``dask worker`` processes (loopback)."""
    with tempfile.TemporaryDirectory() as tmp:
        scheduler_file = Path(tmp) / "scheduler.json"
        procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                   "--port", "0", "--no-dashboard", "--scheduler-file", str(scheduler_file)],
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        try:
            deadline = time.monotonic() + 60
            while not scheduler_file.exists():
                if time.monotonic() > deadline:
                    raise RuntimeError("the scheduler did not start")
                time.sleep(0.05)
            worker_env = {**os.environ, "DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED": "False"}
            for _ in range(n_workers):
                procs.append(subprocess.Popen(
                    [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(scheduler_file),
                     "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"],
                    env=worker_env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
            address = json.loads(scheduler_file.read_text())["address"]
            with Client(address) as client:
                client.wait_for_workers(n_workers, timeout=120)
                yield client
        finally:
            for proc in procs[::-1]:
                proc.terminate()
            for proc in procs:
                try:
                    proc.wait(timeout=30)
                except subprocess.TimeoutExpired:
                    proc.kill()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--strip", default=None, help="the 28-pointing strip data set, from `ksbcore simulate "
                    "--pointings 28 --out DIR` (default: a stand-in survey reusing the sample data's 6 pointings)")
    ap.add_argument("--survey", default=None, help="the 200-pointing survey, from `ksbcore simulate --survey "
                    "--pointings 200 --out DIR` (default: made here, in a temporary directory)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="LocalCluster sizes (default 1 2)")
    ap.add_argument("--no-separate", action="store_true", help="skip the separately started scheduler")
    args = ap.parse_args()
    params = Params()
    print(f"load average before: {os.getloadavg()}, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        sets = {}
        if args.strip:
            sets["strip (28)"] = Path(args.strip)
        else:
            sets["strip stand-in (28 = 6 reused)"] = make_survey(Path(tmp) / "strip28", 28)
        sets["survey (200)"] = Path(args.survey) if args.survey else make_survey(Path(tmp) / "survey200", 200)
        rows = []
        for label, path in sets.items():
            dataset = load_dataset(path)
            n = len(dataset.of_kind("galaxies"))
            pipe = Pipeline(dataset)
            psf = pipe.fitted_psf(params)  # fitted once, as the distributed run does
            reset_peak_rss()
            rss0 = peak_rss_mib()
            t_serial, cpu_serial, reference = serial_run(dataset, psf, params)
            rows.append((label, "serial (this process)", n, t_serial, cpu_serial, [peak_rss_mib()], True,
                         t_serial, cpu_serial))
            print(f"{label}: {n} pointings, {len(reference)} galaxies; serial {t_serial:.1f} s "
                  f"(this process's RSS {rss0:.0f} MiB before, peak {peak_rss_mib():.0f} MiB during, holding every table)", flush=True)
            for workers in args.workers:
                with local_cluster(workers, dashboard_address=None) as cluster, Client(cluster) as client:
                    elapsed, cpu, table, peaks = distributed_run(client, dataset, psf, params)
                rows.append((label, f"LocalCluster {workers}", n, elapsed, cpu, peaks, same_values(table, reference),
                             t_serial, cpu_serial))
                print(f"  LocalCluster {workers}: {elapsed:.1f} s", flush=True)
            if not args.no_separate:
                with separate_cluster(2) as client:
                    elapsed, cpu, table, peaks = distributed_run(client, dataset, psf, params)
                rows.append((label, "dask scheduler + 2 dask worker", n, elapsed, cpu, peaks,
                             same_values(table, reference), t_serial, cpu_serial))
                print(f"  separate scheduler + 2 workers: {elapsed:.1f} s", flush=True)
    print(f"load average after: {os.getloadavg()}")
    print(f"\n{'data set':32s} {'run':32s} {'N':>4s} {'wall s':>7s} {'s/pointing':>10s} {'efficiency':>10s} "
          f"{'CPU s':>7s} {'CPU eff.':>8s} {'peak RSS per worker, MiB':>26s} same")
    for label, run, n, elapsed, cpu, peaks, same, t_serial, cpu_serial in rows:
        k = int(run.split()[1]) if run.startswith("LocalCluster") else (2 if "2 dask" in run else 1)
        eff = t_serial / (k * elapsed)
        print(f"{label:32s} {run:32s} {n:4d} {elapsed:7.1f} {elapsed / n:10.3f} {100 * eff:9.0f}% "
              f"{cpu:7.1f} {100 * cpu_serial / cpu:7.0f}% {', '.join(f'{p:.0f}' for p in peaks):>26s} "
              f"{'yes' if same else 'NO'}")
    print("(efficiency: serial wall / (workers x wall); CPU eff.: serial CPU / (workers' + client's CPU), "
          "the share of the cluster's CPU doing the serial run's work, which load on a shared machine "
          "does not change)")
    print("\ngoals: efficiency >= 80 % at 2 workers on 28 pointings; peak RSS per worker within 10 % between "
          "28 and 200 pointings; s/pointing on 1 worker within 20 % of serial")
    by = {(label, run): (n, elapsed, peaks) for label, run, n, elapsed, _, peaks, _, _, _ in rows}
    labels = list(sets)
    for run in [f"LocalCluster {w}" for w in args.workers] + ([] if args.no_separate else
                                                              ["dask scheduler + 2 dask worker"]):
        small, large = by[(labels[0], run)][2], by[(labels[1], run)][2]
        print(f"  {run}: peak RSS per worker {max(large):.0f} MiB at {by[(labels[1], run)][0]} pointings vs "
              f"{max(small):.0f} MiB at {by[(labels[0], run)][0]}: {100 * (max(large) / max(small) - 1):+.1f} %")
    for label in labels:
        if (label, "LocalCluster 1") in by:
            n, t1, _ = by[(label, "LocalCluster 1")]
            ts = by[(label, "serial (this process)")][1]
            print(f"  {label}: 1 worker {t1 / n:.3f} s/pointing vs serial {ts / n:.3f}: {100 * (t1 / ts - 1):+.1f} %")


if __name__ == "__main__":
    main()
