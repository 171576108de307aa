"""Throughput of the distributed run against the serial one, in one invocation.

    python benchmarks/scale.py [--strip DIR] [--survey DIR] [--workers 1 2]
                               [--no-separate] [--no-pool] [--strip-only]

The run that measures every goal below (1- and 2-worker efficiency, memory
per worker at 28 against 200 pointings, and the cluster of separately
started ``dask scheduler`` and ``dask worker`` processes), after making its
two data sets once (the strip about 8 min of CPU, the survey seconds)::

    ksbcore simulate --pointings 28 --out STRIP28 --quiet
    ksbcore simulate --survey --pointings 200 --out SURVEY200
    python benchmarks/scale.py --strip STRIP28 --survey SURVEY200 --workers 1 2

It takes about 3-5 minutes on an idle 2-core machine.  Run it on an idle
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
  each cluster started fresh so that its workers' peak memory is that run's,
* against a scheduler and two workers started as separate processes
  (``dask scheduler``, ``dask worker`` with
  :func:`ksbcore.distributed.worker_environment`: the profiler off, ksbcore
  preloaded), as a cluster is used,
* on a plain ``ProcessPoolExecutor`` of 2 processes (no dask, the PSF model
  sent to each at its start): what the machine itself gives two processes,
  the reference for what dask adds,
* one worker against serial, interleaved (``--paired-block``): blocks of
  pointings done in turn serially (on one BLAS thread, as the worker: the
  fair comparison for one core; and with the default threads) and on a
  one-worker cluster, so that a load that changes during the run (another
  session's) weighs on every side alike: the 1-worker goal's figure on a
  shared machine, with the CPU of the thread that ran each pointing (the
  worker's against the serial process's), every process's CPU (dask's own
  per task) and the page faults,

and prints each cluster's start-up (started to workers connected: what
``ksbcore run --workers N`` also spends, though there the workers start
while the client fits the PSF model), wall time, time per pointing, parallel
efficiency (serial time / (workers x distributed time)) without and with the
start-up, each worker's peak resident memory (VmHWM, reset before each run),
the CPU time the workers and the client spent against the serial run's, and
where each distributed run's wall time went, from dask's task stream: each
worker's first pointing's start (the PSF model's task and its copies), the
time inside the pointing tasks against the serial run's, the idle gaps
between a worker's tasks, the tail (the first worker's last stop to the
last one's) and the stacking.  Goals: efficiency >= 80 % at 2 workers on 28
pointings; peak memory per worker within 10 % between 28 and 200 pointings;
time per pointing on one worker within 20 % of the serial run's.  Results
are checked equal to the serial run's (every value; NaN where NaN).

Timings on a shared machine are disturbed by the other load: the output
prints the load average before and after.  Where the kernel shares the CPU
between sessions (``sched_autogroup``, printed), a session's processes share
one session's part of a busy machine: two workers then get what the serial
run got, and the efficiency tends to 50 % whatever dask does; the plain
process pool of the same run (and the CPU efficiency, and the phases) tell
what dask itself adds.
"""

import argparse
import concurrent.futures
import contextlib
import json
import multiprocessing
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits
from dask.distributed import Client, get_task_stream, get_worker

from ksbcore.distributed import (PointingMapper, local_cluster, pointing_columns, stack_pointings,
                                 worker_environment)
from ksbcore import instrument as instruments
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


def autogroup_note():
    """Whether Linux shares the CPU between sessions (``sched_autogroup``):
    then every session that has work gets an equal share, however many
    processes it runs, so on a machine that other sessions keep busy the
    workers of this one split its one share and the wall-clock efficiency of
    N workers falls towards 1 / N whatever the cluster does (the plain
    process pool shows the same)."""
    try:
        enabled = Path("/proc/sys/kernel/sched_autogroup_enabled").read_text().strip() == "1"
    except OSError:
        return "sched_autogroup unknown"
    return ("sched_autogroup on: CPU shared equally between busy sessions, this one's workers split its share"
            if enabled else "sched_autogroup off")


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
    start, cpu, t0 = time.perf_counter(), cpu_seconds(), time.time()
    with get_task_stream(client) as stream:
        table = PointingMapper(client, progress=False)(dataset, psf, params)
        t1 = time.time()
    elapsed, client_cpu = time.perf_counter() - start, cpu_seconds() - cpu
    after = client.run(cpu_seconds)
    worker_cpu = sum(after[w] - before[w] for w in after if w in before)
    peaks = client.run(peak_rss_mib)
    return elapsed, worker_cpu + client_cpu, table, sorted(peaks.values()), phases(stream.data, t0, t1)


def phases(records, t0, t1):
    """Where a distributed run's wall time went, from dask's task stream
    (each task's compute start and stop on its worker, wall clock of this
    machine), between the mapper's call (``t0``) and its return (``t1``).

    Returns a dict, seconds: ``first`` (call to the first pointing starting,
    per worker: the PSF model's task and its transfer), ``compute`` (each
    worker's time inside pointing tasks, its sum), ``pointings`` (per
    worker), ``gaps`` (each worker idle between its first start and its last
    stop, their sum), ``tail`` (the first worker to finish its last pointing
    to the last one finishing), ``stack`` (the last pointing's stop to the
    call's return: its result's transfer and the stacking).
    """
    runs = {}
    for rec in records:
        if not str(rec["key"]).startswith("pointing-"):
            continue
        for ss in rec["startstops"]:
            if ss["action"] == "compute":
                runs.setdefault(rec["worker"], []).append((ss["start"], ss["stop"]))
    for spans in runs.values():
        spans.sort()
    firsts = [spans[0][0] - t0 for spans in runs.values()]
    lasts = [spans[-1][1] for spans in runs.values()]
    return {
        "first": sorted(firsts),
        "compute": sum(b - a for spans in runs.values() for a, b in spans),
        "pointings": sorted(len(spans) for spans in runs.values()),
        "gaps": sum(spans[k + 1][0] - spans[k][1] for spans in runs.values() for k in range(len(spans) - 1)),
        "tail": max(lasts) - min(lasts),
        "stack": t1 - max(lasts),
    }


@contextlib.contextmanager
def separate_cluster(n_workers):
    """``dask scheduler`` and ``n_workers`` ``dask worker`` processes (loopback)."""
    with tempfile.TemporaryDirectory() as tmp:
        scheduler_file = Path(tmp) / "scheduler.json"
        env = {**os.environ, **worker_environment()}  # WORKER_CONFIG, ksbcore preloaded, as the docs start them
        procs = [subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
                                   "--port", "0", "--no-dashboard", "--scheduler-file", str(scheduler_file)],
                                  env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
        try:
            deadline = time.monotonic() + 60
            while not scheduler_file.exists():
                if time.monotonic() > deadline:
                    raise RuntimeError("the scheduler did not start")
                time.sleep(0.05)
            for _ in range(n_workers):
                procs.append(subprocess.Popen(
                    [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(scheduler_file),
                     "--nthreads", "1", "--no-dashboard", "--host", "127.0.0.1"],
                    env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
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


_POOL = {}


def _pool_init(psf, params):
    _POOL["psf"], _POOL["params"] = psf, params


def _pool_ready(seconds):
    time.sleep(seconds)  # holds this process, so that the pool starts every one
    return os.getpid()


def _pool_pointing(spec):
    return pointing_columns(spec, _POOL["psf"], _POOL["params"])


def process_pool_run(dataset, psf, params, workers):
    """The same pointings on a plain ``ProcessPoolExecutor`` of ``workers``
    processes (no dask; the PSF model sent once to each, at its start): what
    the machine itself gives to that many processes, the reference for the
    overhead dask adds.  Returns (start-up s, wall s, table)."""
    start = time.perf_counter()
    with concurrent.futures.ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"),
                                                initializer=_pool_init, initargs=(psf, params)) as pool:
        pids = set()
        while len(pids) < workers:  # until every process has started (and imported ksbcore)
            pids |= set(pool.map(_pool_ready, [0.2] * workers))
        up = time.perf_counter()
        table = stack_pointings(list(pool.map(_pool_pointing, dataset.of_kind("galaxies"))))
        return up - start, time.perf_counter() - up, table


class _Pointings:
    """A data set seen through some of its galaxy fields (what the mapper reads of it)."""

    def __init__(self, dataset, specs):
        self.path, self.instrument, self._specs = dataset.path, dataset.instrument, specs

    def of_kind(self, kind):
        return list(self._specs) if kind == "galaxies" else []


_LOCAL_STATS = []


def _stats_sink():
    """Where :func:`timed_columns` keeps its figures: on the dask worker running
    it, else in this process."""
    try:
        worker = get_worker()
    except ValueError:  # not in a worker: the serial side
        return _LOCAL_STATS
    if not hasattr(worker, "ksbcore_pointing_stats"):
        worker.ksbcore_pointing_stats = []
    return worker.ksbcore_pointing_stats


def _drain_stats(dask_worker=None):
    """The figures :func:`timed_columns` kept (on a worker: ``client.run`` passes it), emptied."""
    sink = _LOCAL_STATS if dask_worker is None else getattr(dask_worker, "ksbcore_pointing_stats", [])
    out = list(sink)
    sink.clear()
    return out


def timed_columns(spec, psf_model, params, instrument):
    """:func:`ksbcore.distributed.pointing_columns`, keeping the CPU time of the
    thread that ran it (s) and its minor page faults (:func:`_drain_stats`)."""
    faults, cpu = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt, time.thread_time()
    out = pointing_columns(spec, psf_model, params, instrument)
    _stats_sink().append((time.thread_time() - cpu, resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - faults))
    return out


def paired_run(dataset, psf, params, block):
    """One worker against the serial run, interleaved: blocks of ``block``
    pointings, each done serially in this process (on one BLAS / OpenMP
    thread, as the worker: the fair comparison for one core; and with the
    process's default threads) and on a one-worker ``LocalCluster`` (which
    goes first rotates), so that a load that changes during the run weighs
    on every side alike.  Returns, per side (``serial``, ``serial, BLAS
    default``, ``worker``), sums over the blocks: ``wall`` (s), ``task_cpu``
    (the CPU of the thread that ran each pointing, inside the worker or here,
    s), ``cpu`` (every process's: the serial run's; the worker's and this
    client's with its scheduler, s), ``faults`` (minor page faults in the
    pointings' threads); ``n`` and the 1-minute ``loads`` seen."""
    specs = dataset.of_kind("galaxies")
    instrument = instruments.get(dataset.instrument)
    sides = ("serial", "serial, BLAS default", "worker")
    out = {side: dict(wall=0.0, task_cpu=0.0, cpu=0.0, faults=0) for side in sides}
    loads = [os.getloadavg()[0]]
    with local_cluster(1, dashboard_address=None) as cluster, Client(cluster) as client:
        client.wait_for_workers(1)
        mapper = PointingMapper(client, progress=False, task=timed_columns)
        mapper(_Pointings(dataset, specs[:1]), psf, params)  # each side's first pointing (imports, caches)
        timed_columns(specs[0], psf, params, instrument)
        client.run(_drain_stats), _drain_stats()
        for k in range(0, len(specs), block):
            part = specs[k:k + block]
            turn = (k // block) % len(sides)
            for side in sides[turn:] + sides[:turn]:
                before = client.run(cpu_seconds) if side == "worker" else {}
                start, cpu = time.perf_counter(), cpu_seconds()
                if side != "worker":
                    # one BLAS / OpenMP thread, as in the worker (its nanny sets OMP_NUM_THREADS=1 ...)
                    with threadpool_limits(limits=1) if side == "serial" else contextlib.nullcontext():
                        stack_pointings([timed_columns(spec, psf, params, instrument) for spec in part])
                else:
                    mapper(_Pointings(dataset, part), psf, params)
                wall, used = time.perf_counter() - start, cpu_seconds() - cpu
                if side == "worker":
                    after = client.run(cpu_seconds)
                    used += sum(after[w] - before[w] for w in after if w in before)
                    stats = [row for rows in client.run(_drain_stats).values() for row in rows]
                else:
                    stats = _drain_stats()
                totals = out[side]
                totals["wall"] += wall
                totals["cpu"] += used
                totals["task_cpu"] += sum(cpu for cpu, _ in stats)
                totals["faults"] += sum(faults for _, faults in stats)
            loads.append(os.getloadavg()[0])
    out["n"], out["loads"] = len(specs), loads
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--strip", default=None, help="the 28-pointing strip data set, from `ksbcore simulate "
                    "--pointings 28 --out DIR` (default: a stand-in survey reusing the sample data's 6 pointings)")
    ap.add_argument("--survey", default=None, help="the 200-pointing survey, from `ksbcore simulate --survey "
                    "--pointings 200 --out DIR` (default: made here, in a temporary directory)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2], help="LocalCluster sizes (default 1 2)")
    ap.add_argument("--no-separate", action="store_true", help="skip the separately started scheduler")
    ap.add_argument("--strip-only", action="store_true", help="the strip alone (no survey, no memory comparison)")
    ap.add_argument("--no-pool", action="store_true", help="skip the plain process pool (no dask) reference")
    ap.add_argument("--paired-block", type=int, default=10, help="pointings per block of the interleaved 1-worker "
                    "against serial comparison (default 10; 0 skips it)")
    args = ap.parse_args()
    params = Params()
    print(f"load average before: {os.getloadavg()}, {os.cpu_count()} cores; {autogroup_note()}")
    with tempfile.TemporaryDirectory() as tmp:
        sets = {}
        if args.strip:
            sets["strip (28)"] = Path(args.strip)
        else:
            sets["strip stand-in (28 = 6 reused)"] = make_survey(Path(tmp) / "strip28", 28)
        if not args.strip_only:
            sets["survey (200)"] = Path(args.survey) if args.survey else make_survey(Path(tmp) / "survey200", 200)
        rows = []
        paired = {}
        for label, path in sets.items():
            dataset = load_dataset(path)
            n = len(dataset.of_kind("galaxies"))
            pipe = Pipeline(dataset)
            psf = pipe.fitted_psf(params)  # fitted once, as the distributed run does
            reset_peak_rss()
            rss0 = peak_rss_mib()
            t_serial, cpu_serial, reference = serial_run(dataset, psf, params)
            base = dict(label=label, n=n, t_serial=t_serial, cpu_serial=cpu_serial)
            rows.append(dict(base, run="serial (this process)", k=1, startup=0.0, elapsed=t_serial, cpu=cpu_serial,
                             peaks=[peak_rss_mib()], same=True, phases=None))
            print(f"{label}: {n} pointings, {len(reference)} galaxies; serial {t_serial:.1f} s "
                  f"(this process's RSS {rss0:.0f} MiB before, peak {peak_rss_mib():.0f} MiB during, holding every table)", flush=True)
            for workers in args.workers:
                start = time.perf_counter()
                with local_cluster(workers, dashboard_address=None) as cluster, Client(cluster) as client:
                    client.wait_for_workers(workers)
                    startup = time.perf_counter() - start
                    elapsed, cpu, table, peaks, ph = distributed_run(client, dataset, psf, params)
                rows.append(dict(base, run=f"LocalCluster {workers}", k=workers, startup=startup, elapsed=elapsed,
                                 cpu=cpu, peaks=peaks, same=same_values(table, reference), phases=ph))
                print(f"  LocalCluster {workers}: start-up {startup:.1f} s, run {elapsed:.1f} s", flush=True)
            if not args.no_separate:
                start = time.perf_counter()
                with separate_cluster(2) as client:
                    startup = time.perf_counter() - start
                    elapsed, cpu, table, peaks, ph = distributed_run(client, dataset, psf, params)
                rows.append(dict(base, run="dask scheduler + 2 dask worker", k=2, startup=startup, elapsed=elapsed,
                                 cpu=cpu, peaks=peaks, same=same_values(table, reference), phases=ph))
                print(f"  separate scheduler + 2 workers: start-up {startup:.1f} s, run {elapsed:.1f} s", flush=True)
            if not args.no_pool:
                startup, elapsed, table = process_pool_run(dataset, psf, params, 2)
                rows.append(dict(base, run="ProcessPool 2 (no dask)", k=2, startup=startup, elapsed=elapsed,
                                 cpu=float("nan"), peaks=[], same=same_values(table, reference), phases=None))
                print(f"  process pool of 2 (no dask): start-up {startup:.1f} s, run {elapsed:.1f} s", flush=True)
            if args.paired_block > 0:
                paired[label] = paired_run(dataset, psf, params, args.paired_block)
                print("  1 worker against serial, interleaved: done", flush=True)
    print(f"load average after: {os.getloadavg()}")
    print(f"\n{'data set':16s} {'run':31s} {'N':>4s} {'start s':>7s} {'wall s':>7s} {'s/pointing':>10s} "
          f"{'eff.':>5s} {'eff.+start':>10s} {'CPU s':>6s} {'CPU eff.':>8s} {'peak RSS/worker MiB':>19s} same")
    for r in rows:
        eff = r["t_serial"] / (r["k"] * r["elapsed"])
        eff_up = r["t_serial"] / (r["k"] * (r["elapsed"] + r["startup"]))
        print(f"{r['label']:16s} {r['run']:31s} {r['n']:4d} {r['startup']:7.1f} {r['elapsed']:7.2f} "
              f"{r['elapsed'] / r['n']:10.3f} {100 * eff:4.0f}% {100 * eff_up:9.0f}% {r['cpu']:6.1f} "
              f"{100 * r['cpu_serial'] / r['cpu']:7.0f}% {', '.join(f'{p:.0f}' for p in r['peaks']):>19s} "
              f"{'yes' if r['same'] else 'NO'}")
    print("(start: the cluster's start-up, workers connected, which `ksbcore run --workers N` also spends; eff.: "
          "serial wall / (workers x wall), the per-pointing work only; eff.+start: with the start-up in the wall; "
          "CPU eff.: serial CPU / (workers' + client's CPU))")
    print("\nwhere the distributed runs' wall time went (seconds; task stream):")
    print(f"{'data set':16s} {'run':31s} {'first start':>12s} {'pointings':>9s} {'compute':>8s} {'vs serial':>9s} "
          f"{'idle gaps':>9s} {'tail':>5s} {'stack':>5s}")
    for r in rows:
        ph = r["phases"]
        if ph is None:
            continue
        print(f"{r['label']:16s} {r['run']:31s} {', '.join(f'{f:.2f}' for f in ph['first']):>12s} "
              f"{'+'.join(str(c) for c in ph['pointings']):>9s} {ph['compute']:8.2f} "
              f"{100 * (ph['compute'] / r['t_serial'] - 1):+8.0f}% {ph['gaps']:9.2f} {ph['tail']:5.2f} "
              f"{ph['stack']:5.2f}")
    print("(first start: the call to each worker's first pointing starting, the PSF model's task and transfer; "
          "compute: time inside the pointing tasks, summed over workers, against the serial run's wall; "
          "idle gaps: between a worker's pointings; tail: the first worker's last stop to the last one's; "
          "stack: the last stop to the results stacked)")
    print("\ngoals: efficiency >= 80 % at 2 workers on 28 pointings; peak RSS per worker within 10 % between "
          "28 and 200 pointings; s/pointing on 1 worker within 20 % of serial")
    by = {(r["label"], r["run"]): r for r in rows}
    labels = list(sets)
    for run in ([f"LocalCluster {w}" for w in args.workers] + ([] if args.no_separate else
                                                               ["dask scheduler + 2 dask worker"])) * (len(labels) > 1):
        small, large = by[(labels[0], run)], by[(labels[1], run)]
        print(f"  {run}: peak RSS per worker {max(large['peaks']):.0f} MiB at {large['n']} pointings vs "
              f"{max(small['peaks']):.0f} MiB at {small['n']}: {100 * (max(large['peaks']) / max(small['peaks']) - 1):+.1f} %")
    for label in labels:
        pool = by.get((label, "ProcessPool 2 (no dask)"))
        for run in ("LocalCluster 2", "dask scheduler + 2 dask worker"):
            if pool is not None and (label, run) in by:
                print(f"  {label}: {run} wall {by[(label, run)]['elapsed']:.2f} s vs a plain pool of 2 processes "
                      f"{pool['elapsed']:.2f} s: {100 * (by[(label, run)]['elapsed'] / pool['elapsed'] - 1):+.1f} % "
                      f"(what dask adds to what the machine gives two processes)")
        if (label, "LocalCluster 1") in by:
            r = by[(label, "LocalCluster 1")]
            print(f"  {label}: 1 worker {r['elapsed'] / r['n']:.3f} s/pointing vs serial {r['t_serial'] / r['n']:.3f}: "
                  f"{100 * (r['elapsed'] / r['t_serial'] - 1):+.1f} %")
    if paired:
        print_paired(paired, args.paired_block)


def print_paired(paired, block):
    print(f"\n1 worker against serial, interleaved in blocks of {block} pointings (ms per pointing; the serial "
          "side on one BLAS thread, as the worker, and with the default threads):")
    print(f"{'data set':16s} {'side':22s} {'wall':>7s} {'vs serial':>9s} {'task CPU':>8s} {'vs serial':>9s} "
          f"{'all CPU':>8s} {'vs serial':>9s} {'faults/pointing':>15s}   1-min load during")
    for label, out in paired.items():
        n, base = out["n"], out["serial"]
        for side in ("serial", "serial, BLAS default", "worker"):
            r = out[side]
            print(f"{label:16s} {side:22s} {1000 * r['wall'] / n:7.1f} {100 * (r['wall'] / base['wall'] - 1):+8.1f}% "
                  f"{1000 * r['task_cpu'] / n:8.1f} {100 * (r['task_cpu'] / base['task_cpu'] - 1):+8.1f}% "
                  f"{1000 * r['cpu'] / n:8.1f} {100 * (r['cpu'] / base['cpu'] - 1):+8.1f}% {r['faults'] / n:15.0f}"
                  f"   {min(out['loads']):.1f}-{max(out['loads']):.1f}")
    print("(wall: the side's blocks; task CPU: the thread that ran each pointing, in the worker or here; all CPU: "
          "the serial process's, or the worker's and the client's with its scheduler; the goal is on the wall: "
          "1 worker within 20 % of serial)")


if __name__ == "__main__":
    main()
