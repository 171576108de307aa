"""The distributed run (ksbcore.distributed) against the serial pipeline, on
the shipped sample data (6 pointings): a LocalCluster, then a scheduler and
two workers started as separate processes (``dask scheduler``, ``dask
worker``), one of which is killed mid-task.  Every wait is on a condition
(a worker count, a task in processing), with a deadline."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

distributed = pytest.importorskip("dask.distributed")

from ksbcore.distributed import (PointingMapper, ProgressBar, connect, moment_mapper,  # noqa: E402
                                 pointing_task, worker_environment)
from ksbcore.errors import DataError  # noqa: E402
from ksbcore.pipeline import Params, Pipeline  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
DEADLINE = 120.0  # s, for every wait on a condition


@pytest.fixture(scope="module")
def serial():
    """The serial pipeline on the sample data and its corrected galaxies."""
    pipe = Pipeline(None)
    params = Params()
    return pipe, params, pipe.galaxies(params)


def assert_same_table(got, expected):
    """Bitwise the same columns, values, dtypes and order (NaN where NaN: the
    sign bit of a NaN depends on the SIMD path numpy took, not on the data)."""
    names = [c for c in expected.colnames if c not in ("small", "large")]  # subsamples: added by the pipeline
    assert got.colnames == names
    for name in names:
        a, b = np.asarray(got[name]), np.asarray(expected[name])
        assert a.dtype == b.dtype, name
        assert got[name].unit == expected[name].unit, name
        if a.dtype.kind == "f":
            nan = np.isnan(a)
            assert np.array_equal(nan, np.isnan(b)), name
            assert np.array_equal(a[~nan].view(np.int64), b[~nan].view(np.int64)), name  # bit for bit
        else:
            assert np.array_equal(a, b), name


def wait_for(condition, what):
    deadline = time.monotonic() + DEADLINE
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.05)


def worker_state():
    """A function to run on a worker (nested, so that it is pickled by value):
    whether ksbcore was imported before any task came, and dask's profiler
    setting there."""

    def state():
        import dask

        return "ksbcore.distributed" in sys.modules, dask.config.get("distributed.worker.profile.enabled")

    return state


def ksbcore_loaded():
    """A function to run on the scheduler (nested: pickled by value): whether
    ksbcore was imported there before any task came."""

    def loaded():
        return "ksbcore.distributed" in sys.modules

    return loaded


def test_local_cluster_is_bitwise_the_serial_run(serial, capsys):
    pipe, params, expected = serial
    with connect(workers=2, say=print) as client:
        client.wait_for_workers(2, timeout=DEADLINE)  # connect does not wait: they start while the PSF is fitted
        # preloaded (WORKER_CONFIG): no worker imports ksbcore in its first pointing
        assert list(client.run(worker_state()).values()) == [(True, False)] * 2
        psf = pipe.fitted_psf(params)
        got = PointingMapper(client)(pipe.dataset, psf, params)
        one_at_a_time = PointingMapper(client, in_flight=1, progress=False)(pipe.dataset, psf, params)
        # the dashboard's map: the galaxies' moments on the cluster (corrected where they are gathered)
        moments = moment_mapper(client)(pipe.dataset, None, params)
    assert_same_table(got, expected)
    assert_same_table(one_at_a_time, expected)
    assert_same_table(moments, pipe.galaxy_moments(params))
    assert moments.meta == pipe.galaxy_moments(params).meta
    out = capsys.readouterr()
    assert "dask dashboard: http://127.0.0.1:" in out.out
    assert "pointings 6/6" in out.err


def test_progress_bar_lines():
    class Stream:
        def __init__(self):
            self.text = ""

        def write(self, s):
            self.text += s

        def flush(self):
            pass

    stream = Stream()
    bar = ProgressBar(4, stream)
    for k in range(1, 5):
        bar.update(k)
    lines = stream.text.splitlines()
    assert lines[0].startswith("pointings 1/4 [") and lines[-1].endswith("100%")
    assert len(lines) == 4


def test_bad_cluster_arguments():
    with pytest.raises(DataError, match="either"):
        with connect(scheduler="tcp://127.0.0.1:1", workers=2):
            pass
    with pytest.raises(DataError, match="at least 1"):
        with connect(workers=0):
            pass


@pytest.fixture
def separate_cluster(tmp_path):
    """A scheduler and two workers as separate processes (no nanny: a killed
    worker stays dead), on the loopback interface."""
    env = {**os.environ, **worker_environment(),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    scheduler_file = tmp_path / "scheduler.json"
    dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
    procs = [subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                      "--scheduler-file", str(scheduler_file)],
                              env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        wait_for(scheduler_file.exists, "the scheduler file")
        for _ in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", "--scheduler-file", str(scheduler_file),
                 "--nthreads", "1", "--no-nanny", "--no-dashboard", "--host", "127.0.0.1"],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield scheduler_file, procs[1:]
    finally:
        for proc in procs[::-1]:
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM)
        for proc in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()


def test_separate_scheduler_and_a_killed_worker(serial, separate_cluster, capsys):
    """Against ``dask scheduler`` and two ``dask worker`` processes: every task
    waits on a gate until one worker is processing one, that worker is
    killed (SIGKILL), the gate opens, and the run completes on the other
    worker, bitwise the serial run."""
    pipe, params, expected = serial
    scheduler_file, workers = separate_cluster
    import json

    address = json.loads(scheduler_file.read_text())["address"]
    gate_name = f"ksbcore-test-gate-{os.getpid()}"

    def gated(spec, psf_model, params, instrument):
        distributed.Event(gate_name).wait(timeout=DEADLINE)
        return pointing_task(spec, psf_model, params, instrument)

    with connect(scheduler=address, say=print) as client:
        client.wait_for_workers(2, timeout=DEADLINE)
        psf = pipe.fitted_psf(params)
        result = {}

        def run():
            try:
                result["table"] = PointingMapper(client, task=gated, progress=False)(pipe.dataset, psf, params)
            except Exception as exc:  # noqa: BLE001 - reported by the assertion below
                result["error"] = exc

        pids = client.run(os.getpid)  # worker address -> process id
        # started with worker_environment(): ksbcore preloaded, the profiler off
        assert list(client.run(worker_state()).values()) == [(True, False)] * 2
        assert client.run_on_scheduler(ksbcore_loaded())  # it unpickles the tasks
        assert sorted(pids.values()) == sorted(p.pid for p in workers)
        thread = threading.Thread(target=run)
        thread.start()

        busy = []

        def busy_worker():
            """A worker processing a pointing (gated: it stays so), kept in
            ``busy``; not the PSF model's task, which ends by itself."""
            for worker, keys in client.processing().items():
                if any(str(key).startswith("pointing-") for key in keys):
                    busy.append(worker)
                    return True
            return False

        wait_for(busy_worker, "a worker processing a pointing")
        victim = busy[0]
        victim_pid = pids[victim]
        proc = next(p for p in workers if p.pid == victim_pid)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=DEADLINE)
        wait_for(lambda: len(client.scheduler_info()["workers"]) == 1, "the scheduler to drop the killed worker")
        distributed.Event(gate_name, client=client).set()
        thread.join(timeout=DEADLINE)
        assert not thread.is_alive()
    assert "error" not in result, result.get("error")
    assert_same_table(result["table"], expected)
    assert "dask scheduler tcp://127.0.0.1:" in capsys.readouterr().out


@pytest.fixture(scope="module")
def serial_run_dir(tmp_path_factory):
    from ksbcore.cli import main

    out = tmp_path_factory.mktemp("serial") / "run"
    assert main(["run", "--out", str(out), "--quiet"]) == 0
    return out


def _same_products(a, b):
    for name in ("stats.ecsv", "shear.ecsv"):
        assert (a / name).read_bytes() == (b / name).read_bytes(), name


def test_cli_workers_gives_the_serial_products(serial_run_dir, tmp_path, capsys):
    from ksbcore.cli import main

    out = tmp_path / "run"
    assert main(["run", "--out", str(out), "--workers", "2"]) == 0
    _same_products(out, serial_run_dir)
    err = capsys.readouterr().err
    assert "dask dashboard: http://127.0.0.1:" in err and "pointings 6/6" in err


def test_cli_scheduler_gives_the_serial_products(serial_run_dir, separate_cluster, tmp_path, capsys):
    import json

    from ksbcore.cli import main

    scheduler_file, _ = separate_cluster
    address = json.loads(scheduler_file.read_text())["address"]
    with distributed.Client(address) as client:
        client.wait_for_workers(2, timeout=DEADLINE)
    out = tmp_path / "run"
    assert main(["run", "--out", str(out), "--scheduler", address, "--quiet"]) == 0
    _same_products(out, serial_run_dir)
    assert main(["run", "--out", str(tmp_path / "x"), "--scheduler", "tcp://127.0.0.1:9", "--quiet"]) == 2
    assert "cannot reach the dask scheduler" in capsys.readouterr().err
