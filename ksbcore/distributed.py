"""Many pointings on a dask.distributed cluster (``ksbcore run --scheduler
ADDRESS`` or ``--workers N``).

The work of one pointing, :func:`ksbcore.pipeline.process_pointing` (measure
its galaxies, correct them), is a pure function of that pointing's images
and catalogue, the fitted PSF model and the parameters.  So:

* the client fits the PSF model once (from the star fields, as the serial
  run does; the workers of ``--workers N`` start meanwhile) and sends it to
  the cluster once, as a task returning it (unlike scattered data it is
  recomputed from the graph if the workers holding it die), copied to every
  worker before the pointings go out (the scheduler gives a task only to
  workers holding its inputs);
* each pointing is one task, :func:`pointing_columns`, which is sent the
  pointing's paths (a :class:`ksbcore.io.FieldSpec`, under 1 KiB), reads its
  images and catalogue on the worker (the data set must be readable at the
  same path there: one machine, or a shared file system) and returns its
  corrected catalogue as plain column arrays (an astropy ``Table`` costs 10
  ms to unpickle, its arrays 0.1 ms); a worker holds one pointing at a time,
  so its memory does not grow with the number of pointings;
* a window of pointings is in flight (twice the workers), the next one
  submitted as one finishes; the client gathers the tables as they finish
  (releasing each one on the cluster at once) and stacks them in the data
  set's pointing order: every value is computed row by row, so the stacked
  table is identical, bit for bit, to the serial run's (the moment sums run
  on one BLAS thread in every process, :mod:`ksbcore.moment_kernels`).

Worker settings (:data:`WORKER_CONFIG`, applied by :func:`connect` to the
workers it starts): dask's statistical profiler is off (it samples the
task's stack every 10 ms: 10-16 % more CPU per worker process on the
survey's 0.1-s pointings, measured), and the nanny does not set glibc's
``MALLOC_TRIM_THRESHOLD_`` (setting it turns off glibc's adaptive mmap
threshold, so every array over 128 KiB is mapped and page-faulted afresh:
5 x the page faults and 9-25 % more CPU in the task's own thread, measured);
memory per worker still does not grow with the number of pointings
(``benchmarks/scale.py``).  The event loops wake up less often (the
tick's lag check every 1 s instead of 20 ms, the system and memory monitors
every 5 s and 1 s): each wake-up takes the GIL from the running task, and on
a loaded machine waits for a core first; measured on 40 survey pointings at
load 9, the client's (scheduler's) CPU per pointing 25-28 -> 12-13 ms, the
worker's 161-163 -> 135-151 ms (the serial run's 125-139 ms).  A worker
started by hand keeps dask's defaults unless told (below): slower, never
different.

One worker against the serial run (``benchmarks/scale.py``'s interleaved
comparison: blocks of pointings done in turn serially and on the worker, so
that the other sessions' load weighs on both alike; 200 survey pointings at
load 9-22, two runs): the 1-worker wall is +4.4 % and +3.8 % of the serial
run's (goal: within 20 %; the same runs' one-after-the-other figures were
+206 % and +37 %: the load moved in between), and the pointing itself costs
the worker's thread the CPU it costs the serial process (-1.3 %, +1.2 %), so
nothing inside the worker slows it. Tested one by one: (a) BLAS threads: the
serial process runs every product that could thread on one BLAS thread
already (:func:`ksbcore.moment_kernels.single_blas_thread`), its CPU is its
main thread's, and with the default threads it is no faster; the fair
comparison for one worker, one core, is the serial run on one thread, the
one shown first (the default threads: +4 %, +1 % CPU, +12 %, +5 % wall); (b)
the worker's task runs in a thread beside the event loop's: the same work in
a non-main thread of the serial process costs no more (5-12 % less, fewer
page faults: glibc gives it an arena of its own), the switch interval is 5
ms on both sides; (c) memory: the worker's thread takes 3,200 minor page
faults a pointing, the serial main thread 3,600 (at about 1 us each, 1-3 %
of a 130-ms pointing either way); (d) both sides may run on both cores, at
nice 0, in one session (autogroup). What the one-worker run adds is dask's
own CPU per task, outside the task: 10-13 % of the CPU (15-25 ms a pointing
at load 9-22: the scheduler and the client, which gathers each result, and
the worker's event loop), on another core when one is free; on a busy
machine with autogroup it comes out of the same session's share as the
worker's, so the wall grows with it. A result of one structured array, not
50 column arrays, saves 2-3 ms of that a pointing (dask sends each array as
a frame).

A worker that dies mid-task (killed, out of memory) is dropped by the
scheduler and its tasks are run again on the others (up to Dask's
``distributed.scheduler.allowed-failures`` times); the run still completes
with the same results.  Progress: a bar on the terminal (stderr) and the
Dask dashboard's address.

``dask[distributed]`` is an optional dependency (``pip install
"ksbcore[distributed]"``); without it the serial run is unaffected.

A cluster started by hand (ksbcore importable on every worker; one
single-threaded worker per core; the profiler off, as :data:`WORKER_CONFIG`;
ksbcore preloaded in the workers and the scheduler, or each worker's first
pointing imports it, 1.2 s on an idle core, and the scheduler the first task
it unpickles; :func:`worker_environment` gives every setting of
:data:`WORKER_CONFIG` as environment variables, as ``benchmarks/scale.py``
starts them)::

    dask scheduler --host 127.0.0.1 --port 8786 --preload ksbcore.distributed &
    DASK_DISTRIBUTED__WORKER__PROFILE__ENABLED=False \
        dask worker tcp://127.0.0.1:8786 --nthreads 1 --preload ksbcore.distributed &   # one per core
    ksbcore run --data SURVEY --out OUT --scheduler tcp://127.0.0.1:8786

or, on one machine, ``ksbcore run --data SURVEY --out OUT --workers 2``.
In Python, ``Pipeline(data, pointing_map=PointingMapper(client))`` runs the
same way (e.g. a dashboard recomputing a large data set on a cluster).
"""

import contextlib
import sys
import time

import numpy as np
from astropy.table import Table

from .errors import DataError
from . import instrument as instruments
from .pipeline import measure_pointing, process_pointing
from .wfpc2 import WFPC2

try:  # optional dependency: the serial run never needs it
    import dask
    from dask.distributed import Client, LocalCluster, as_completed
except ImportError:  # pragma: no cover - exercised only without the extra
    dask = Client = LocalCluster = as_completed = None

__all__ = ["pointing_task", "pointing_columns", "moment_columns", "moment_mapper", "PointingMapper", "connect",
           "local_cluster", "ProgressBar", "stack_pointings", "worker_environment", "WORKER_CONFIG"]

#: dask settings of the workers :func:`connect` starts (see the module's notes).
WORKER_CONFIG = {
    "distributed.worker.profile.enabled": False,
    # the event loops' periodic wake-ups (the scheduler's, in the client's process for a
    # LocalCluster, and the workers'), which take the GIL from the running task: the tick's
    # lag check every 20 ms, the system monitor every 500 ms, the memory monitor every 100 ms
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
    # dask's default without MALLOC_TRIM_THRESHOLD_: one BLAS / OpenMP thread per single-threaded worker
    "distributed.nanny.pre-spawn-environ": {"OMP_NUM_THREADS": 1, "MKL_NUM_THREADS": 1, "OPENBLAS_NUM_THREADS": 1},
    # ksbcore (astropy, scipy) imported while a worker starts, not in its first pointing (1.2 s
    # on an idle core); and by the scheduler, which unpickles the submitted tasks (the PSF
    # model's first): 1.3 s before the first pointing of a separately started one, measured
    "distributed.worker.preload": ["ksbcore.distributed"],
    "distributed.scheduler.preload": ["ksbcore.distributed"],
}


def worker_environment():
    """:data:`WORKER_CONFIG` as environment variables, for a ``dask worker``
    (and ``dask scheduler``) started by hand: dask reads ``DASK_A__B__C`` as
    the setting ``a.b.c``; the nanny's pre-spawn variables are set
    themselves.

    Returns
    -------
    dict
        Variable name -> value (strings).
    """
    env = {}
    for key, value in WORKER_CONFIG.items():
        if key == "distributed.nanny.pre-spawn-environ":
            env.update({name: str(v) for name, v in value.items()})
        else:
            env["DASK_" + key.upper().replace(".", "__").replace("-", "_")] = repr(value) if isinstance(
                value, (list, bool)) else str(value)
    return env


_NEEDS_DASK = 'the distributed run needs dask.distributed: pip install "ksbcore[distributed]"'


def pointing_task(spec, psf_model, params, instrument=WFPC2):
    """One pointing's corrected catalogue, run on a worker (pure).

    Parameters
    ----------
    spec : ksbcore.io.FieldSpec
        The galaxy field (its image and catalogue paths, its manifest meta).
    psf_model : ksbcore.psffield.PSFFieldModel
        The fitted PSF model (sent once to the cluster).
    params : ksbcore.pipeline.Params
    instrument : ksbcore.instrument.Instrument
        The data set's camera (chip centres, camera distortion); WFPC2 by default.

    Returns
    -------
    astropy.table.Table
        :func:`ksbcore.pipeline.process_pointing` output with ``pointing``
        and ``field`` first, as the serial pipeline's corrected catalogue.
    """
    table = process_pointing(spec.read_images(), spec.read_catalogue(), psf_model, params, instrument)
    table.add_column(np.full(len(table), str(spec.meta.get("pointing", spec.name))), name="pointing", index=0)
    table.add_column(np.full(len(table), spec.name), name="field", index=1)
    return table


def pointing_columns(spec, psf_model, params, instrument=WFPC2):
    """:func:`pointing_task` as one plain array, what a worker sends back.

    Returns
    -------
    dict
        ``rows``: a structured array, one field per column in the table's
        order (one buffer: dask sends each array of a result as a frame of
        its own, and 50 column arrays cost the client and the worker 2-3 ms
        more CPU per pointing than one, measured);
        ``units``: column name -> unit string, for the columns that have one;
        ``meta``: the table's meta.
    """
    return _as_columns(pointing_task(spec, psf_model, params, instrument))


def moment_columns(spec, psf_model, params, instrument=WFPC2):
    """One pointing's measured galaxy moments
    (:func:`ksbcore.pipeline.measure_pointing`, with ``pointing`` and
    ``field`` last, as :meth:`ksbcore.pipeline.Pipeline.galaxy_moments`
    makes them), as :func:`pointing_columns` returns its table.

    ``psf_model`` is None unless the method measures through the PSF model;
    ``instrument`` is not used (the signature of :func:`pointing_columns`).
    """
    table = measure_pointing(spec.read_images(), spec.read_catalogue(), params, psf_model)
    table["pointing"] = np.full(len(table), str(spec.meta.get("pointing", spec.name)))
    table["field"] = np.full(len(table), spec.name)
    return _as_columns(table)


def moment_mapper(client, *, progress=False):
    """A :class:`PointingMapper` of :func:`moment_columns`: the pipeline's
    ``moment_map`` (:class:`ksbcore.pipeline.Pipeline`), which measures every
    pointing's galaxies on the cluster and corrects them in the calling
    process (what a dashboard wants: a new PSF re-corrects the moments it
    holds, in a fraction of a second)."""
    return PointingMapper(client, progress=progress, task=moment_columns)


def _as_columns(table):
    rows = np.empty(len(table), dtype=[(name, np.asarray(table[name]).dtype, np.shape(table[name])[1:])
                                       for name in table.colnames])
    for name in table.colnames:
        rows[name] = np.asarray(table[name])
    return {"rows": rows, "meta": dict(table.meta),
            "units": {name: table[name].unit.to_string() for name in table.colnames if table[name].unit is not None}}


def stack_pointings(pieces):
    """One table of the pointings' rows (:func:`pointing_columns` outputs),
    in order, each column contiguous, with the first one's meta (what ``astropy.table.vstack`` of their
    tables gives, without its per-column metadata merging: 0.9 s for 200
    pointings)."""
    first = pieces[0]
    table = Table({name: np.concatenate([p["rows"][name] for p in pieces]) for name in first["rows"].dtype.names},
                  meta=first.get("meta"), copy=False)
    for name, unit in first["units"].items():
        table[name].unit = unit
    return table


def _model(psf_model):
    """The PSF model itself (a task, so the scheduler can recompute it if the
    worker holding it dies)."""
    return psf_model


class ProgressBar:
    """A one-line text progress bar (``pointings 12/28 [#####     ] 43%``),
    redrawn in place on a terminal, one line per 10 % otherwise."""

    def __init__(self, total, stream=None, label="pointings", width=30):
        self.total, self.label, self.width = total, label, width
        self.stream = sys.stderr if stream is None else stream
        self.tty = getattr(self.stream, "isatty", lambda: False)()
        self.done = 0
        self._last_decile = -1

    def update(self, done):
        self.done = done
        fraction = done / self.total if self.total else 1.0
        filled = int(round(self.width * fraction))
        line = f"{self.label} {done}/{self.total} [{'#' * filled}{' ' * (self.width - filled)}] {100 * fraction:3.0f}%"
        if self.tty:
            self.stream.write("\r" + line + ("\n" if done == self.total else ""))
        elif int(10 * fraction) != self._last_decile:
            self._last_decile = int(10 * fraction)
            self.stream.write(line + "\n")
        self.stream.flush()


class PointingMapper:
    """Maps :func:`pointing_task` over a data set's galaxy fields on a cluster.

    Called as the pipeline's pointing mapper: ``mapper(dataset, psf_model,
    params)`` returns the corrected catalogue of every pointing, stacked in
    manifest order (what :meth:`ksbcore.pipeline.Pipeline.galaxies` corrects
    serially).

    Parameters
    ----------
    client : dask.distributed.Client
    progress : file-like, False or None
        Where the progress bar goes (default stderr; False: none).
    task : callable, optional
        The per-pointing function (default :func:`pointing_columns`), same
        signature, returning what it returns or a Table; tests wrap it.
    in_flight : int, optional
        Most pointings submitted and not yet gathered (default twice the
        workers, at least 4): what bounds the memory of the workers (and of
        the scheduler) whatever the number of pointings.
    """

    def __init__(self, client, *, progress=None, task=pointing_columns, in_flight=None):
        if Client is None:
            raise DataError(_NEEDS_DASK)
        self.client, self.progress, self.task, self.in_flight = client, progress, task, in_flight
        #: how many times the pointings were mapped (tests, profiling)
        self.calls = 0

    def __call__(self, dataset, psf_model, params):
        self.calls += 1
        specs = dataset.of_kind("galaxies")
        if not specs:
            raise DataError(f"{dataset.path}: no galaxy fields in the data set")
        # Sent once, as a task that returns it rather than scattered data: a
        # scattered future dies with the worker holding it (and cancels every
        # pointing), a task's result is recomputed from the graph.
        instrument = instruments.get(dataset.instrument)
        self._wait_for_local_workers()
        psf = self.client.submit(_model, psf_model, pure=False, key=f"psf-model-{id(psf_model):x}-{time.time_ns()}")
        # ... and copied to every worker before the pointings go out: the
        # scheduler gives a task only to the workers holding its inputs (work
        # stealing moves some later), so with the model on one worker the
        # others waited for their first pointing (0.16 s of a 2.3-s strip run).
        self.client.replicate([psf])
        bar = None if self.progress is False else ProgressBar(len(specs), self.progress)
        tables = [None] * len(specs)
        window = self.in_flight or max(4, 2 * len(self.client.scheduler_info().get("workers", {})))
        todo = iter(enumerate(specs))
        slot = {}

        def submit():
            for k, spec in todo:
                future = self.client.submit(self.task, spec, psf, params, instrument, pure=False, key=f"pointing-{spec.name}-{k}")
                slot[future.key] = k
                return future
            return None

        # A window of tasks in flight, the next submitted as one finishes; only
        # the iterator holds the futures, so each result is forgotten on the
        # cluster once gathered: a worker never holds more than a few pointings.
        finished = as_completed([f for f in (submit() for _ in range(window)) if f is not None])
        done = 0
        for future in finished:
            k = slot[future.key]
            if tables[k] is None:
                result = future.result()
                tables[k] = _as_columns(result) if isinstance(result, Table) else result
                done += 1
                if bar is not None:
                    bar.update(done)
                following = submit()
                if following is not None:
                    finished.add(following)
            del future
        del psf
        return stack_pointings(tables)

    def _wait_for_local_workers(self, timeout=120.0):
        """Every worker of a local cluster that is still starting
        (:func:`connect` starts them while the client fits the PSF model), so
        that the model goes to all of them and none waits for its first
        pointing; the workers of any other cluster are taken as they come
        (a batch queue's may take hours)."""
        cluster = getattr(self.client, "cluster", None)
        expected = len(cluster.worker_spec) if isinstance(cluster, LocalCluster) else 0
        if expected:
            try:
                self.client.wait_for_workers(expected, timeout=timeout)
            except TimeoutError:
                raise DataError(f"the local dask cluster's {expected} workers did not start within "
                                f"{timeout:.0f} s") from None


@contextlib.contextmanager
def connect(scheduler=None, workers=None, *, say=print):
    """A client of a running scheduler (``scheduler`` address) or of a
    :class:`~dask.distributed.LocalCluster` of ``workers`` processes (one
    thread each, bound to the loopback interface), closed on exit.

    Prints (``say``) the dashboard's address when the cluster has one.
    """
    if Client is None:
        raise DataError(_NEEDS_DASK)
    if (scheduler is None) == (workers is None):
        raise DataError("give either a scheduler address or a number of workers")
    with contextlib.ExitStack() as stack:
        if scheduler is not None:
            try:
                client = stack.enter_context(Client(scheduler, timeout="20s"))
            except (OSError, TimeoutError) as exc:
                raise DataError(f"cannot reach the dask scheduler at {scheduler}: {exc}") from None
            say(f"dask scheduler {scheduler}: {len(client.scheduler_info()['workers'])} worker(s)")
        else:
            if int(workers) < 1:
                raise DataError(f"--workers must be at least 1, got {workers}")
            # Not waited for: the workers start (spawn, import ksbcore: 1.4 s for two on
            # an idle 2-core machine) while this process fits the PSF model;
            # PointingMapper waits for them before sending it.
            cluster = stack.enter_context(local_cluster(0))
            client = stack.enter_context(Client(cluster))  # before the workers: it would wait for them
            cluster.scale(int(workers))  # made under WORKER_CONFIG, which local_cluster holds
            say(f"dask local cluster: {int(workers)} worker process(es) starting")
        if client.dashboard_link:
            say(f"dask dashboard: {client.dashboard_link}")
        yield client


@contextlib.contextmanager
def local_cluster(workers, dashboard_address="127.0.0.1:0", timeout=60.0):
    """A :class:`~dask.distributed.LocalCluster` of ``workers`` single-threaded
    processes on the loopback interface, with :data:`WORKER_CONFIG` (its
    nannies keep it for the workers they restart); closed on exit, its
    workers before its scheduler (a worker whose scheduler goes first logs a
    heartbeat traceback on its way out).  Returned once its workers are up;
    ``cluster.scale(n)`` inside the block adds workers under the same
    settings without waiting (``cluster.worker_spec`` lists them)."""
    if Client is None:
        raise DataError(_NEEDS_DASK)
    # Set for the cluster's life, not only its construction: workers added by
    # scale() are made on its event loop later, and a nanny takes the settings
    # of the moment it is made.
    with dask.config.set(WORKER_CONFIG):
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=dashboard_address)
        try:
            yield cluster
        finally:
            cluster.scale(0)
            deadline = time.monotonic() + timeout
            while cluster.workers and time.monotonic() < deadline:
                time.sleep(0.05)
            cluster.close()
