"""Collect: the server's arguments, its data sets and their pipelines, loaded
once per process and shared by every browser session.

``panel serve dashboard/app.py --args [--data PATH ...] [--scheduler ADDRESS |
--workers N]``: each ``--data`` is a data set (a directory with a
``dataset.toml``) or a directory of data sets (its sub-directories holding a
``dataset.toml``); none is the shipped sample data.  With more than one, the
page has a data-set selector (:func:`choices`).  ``--scheduler`` (a running
``dask.distributed`` scheduler) or ``--workers`` (a ``LocalCluster`` of N
processes, started with the first session) sends the expensive recomputes of
the galaxies, their measurement (a weight rule), one task per pointing, to
the cluster (:func:`ksbcore.distributed.moment_mapper`); their corrections
(a new PSF: omega*, fit order) are cheap and run in the server, from the
moments it holds; without either option everything runs in the server's
process.

The caches are keyed on small things only (the resolved data path and the
manifest's modification time), never on hashes of big arrays, so that a
session costs only its plots.  The :class:`ksbcore.pipeline.Pipeline` itself
caches its measurements on small parameter keys.
"""

import argparse
import atexit
import contextlib
import contextvars
import dataclasses
import os
import threading
from pathlib import Path

from ksbcore.errors import DataError
from ksbcore.io import MANIFEST_NAME, load_dataset, sample_data_path
from ksbcore.manifest import dataset_warnings
from ksbcore.pipeline import Pipeline

__all__ = ["Arguments", "Choice", "arguments", "data_argument", "choices", "get_pipeline", "warnings_of",
           "clear"]

_PIPELINES = {}
_WARNINGS = {}
_LOCK = threading.Lock()
_CLUSTER = {}  # (scheduler, workers) -> moment_mapper, for the life of the process
_CLUSTER_LOCK = threading.Lock()
_CLUSTER_STACK = contextlib.ExitStack()
# The cluster's client is opened and closed in a context of its own: a dask Client records
# itself in a context variable, and must be closed in the context it was opened in (at
# exit, not in the browser session that happened to open it).
_CLUSTER_CONTEXT = contextvars.Context()
atexit.register(lambda: _CLUSTER_CONTEXT.run(_CLUSTER_STACK.close))


@dataclasses.dataclass(frozen=True)
class Arguments:
    """The words after ``panel serve dashboard/app.py --args``.

    Attributes
    ----------
    data : tuple of str
        The ``--data`` paths in the order given (empty: the shipped sample data).
    scheduler : str or None
        Address of a running dask scheduler (``tcp://HOST:PORT``).
    workers : int or None
        Number of worker processes of a local dask cluster.
    """

    data: tuple = ()
    scheduler: str = None
    workers: int = None

    @property
    def cluster(self):
        """True if the expensive recomputes go to a dask cluster."""
        return self.scheduler is not None or self.workers is not None


def arguments(argv):
    """Read ``sys.argv`` as ``panel serve`` sets it (the script, then the ``--args`` words).

    Raises
    ------
    ValueError
        Unknown arguments, a bad ``--workers`` or both ``--scheduler`` and
        ``--workers`` (the message is shown in the page).
    """
    parser = argparse.ArgumentParser(prog="panel serve dashboard/app.py --args", add_help=False,
                                     exit_on_error=False)
    parser.add_argument("--data", action="append", default=[])
    parser.add_argument("--scheduler", default=None)
    parser.add_argument("--workers", default=None)
    try:
        args, unknown = parser.parse_known_args(list(argv)[1:])
    except argparse.ArgumentError as exc:
        raise ValueError(f"dashboard arguments: {exc}") from None
    if unknown:
        raise ValueError(f"dashboard arguments: unrecognised {' '.join(unknown)} "
                         "(expected --data PATH, --scheduler ADDRESS or --workers N)")
    workers = args.workers
    if workers is not None:
        try:
            workers = int(workers)
        except ValueError:
            raise ValueError(f"dashboard arguments: --workers {workers!r} is not a whole number") from None
        if workers < 1:
            raise ValueError(f"dashboard arguments: --workers must be at least 1, got {workers}")
    if args.scheduler is not None and workers is not None:
        raise ValueError("dashboard arguments: give either --scheduler ADDRESS or --workers N, not both")
    return Arguments(tuple(args.data), args.scheduler, workers)


def data_argument(argv):
    """The first ``--data PATH`` of ``argv`` (None for the shipped sample data);
    see :func:`arguments`."""
    data = arguments(argv).data
    return data[0] if data else None


@dataclasses.dataclass(frozen=True)
class Choice:
    """One data set the page can show.

    Attributes
    ----------
    key : str
        Its name in the URL (``?dataset=KEY``): the directory's name, made
        unique among the choices with ``-2``, ``-3``, ...
    path : str or None
        Its directory (None: the shipped sample data).
    label : str
        What the selector shows: the manifest's ``name`` and the key (or the
        reason it cannot be read).
    """

    key: str
    path: str
    label: str


def _manifest_name(path):
    try:
        return load_dataset(path).name
    except (DataError, OSError, ValueError) as exc:
        return f"cannot be read: {str(exc).splitlines()[0][:120]}"


def _expand(path):
    """A ``--data`` path: itself if it holds a manifest (or is not a directory,
    to be reported when loaded), else its sub-directories that hold one."""
    directory = Path(path).expanduser()
    if (directory / MANIFEST_NAME).is_file() or not directory.is_dir():
        return [str(path)]
    inside = sorted(d for d in directory.iterdir() if (d / MANIFEST_NAME).is_file())
    return [str(d) for d in inside] or [str(path)]  # none: load it, for its own error message


def choices(data):
    """The data sets of the ``--data`` paths, in the order given.

    Parameters
    ----------
    data : sequence of str
        ``Arguments.data`` (empty: the shipped sample data).

    Returns
    -------
    list of Choice
        One per data set (repeats of one directory once).
    """
    paths = [p for given in data for p in _expand(given)] if data else [None]
    out, seen, keys = [], set(), set()
    for path in paths:
        resolved = str(Path(path).expanduser().resolve()) if path is not None else None
        if resolved in seen:
            continue
        seen.add(resolved)
        # the name given (a link may point elsewhere), or the directory's own for "." and the like
        base = (Path(path).name or Path(resolved).name) if resolved is not None else sample_data_path().name
        key, n = base or "data", 1
        while key in keys:
            n += 1
            key = f"{base}-{n}"
        keys.add(key)
        name = _manifest_name(path if path is not None else sample_data_path())
        out.append(Choice(key, path, name if name == key else f"{name} ({key})"))
    return out


def _key(path):
    if path is None:
        return ("<sample data>",)
    resolved = Path(path).expanduser().resolve()
    manifest = resolved / MANIFEST_NAME
    try:
        mtime = os.stat(manifest).st_mtime_ns
    except OSError:
        mtime = None
    return (str(resolved), mtime)


def _moment_map(args):
    """The process's :func:`ksbcore.distributed.moment_mapper` for ``args``
    (connected or started once, closed when the process exits), or None."""
    if args is None or not args.cluster:
        return None
    from ksbcore.distributed import connect, moment_mapper  # optional dependency (dask)

    key = (args.scheduler, args.workers)
    with _CLUSTER_LOCK:
        if key not in _CLUSTER:
            client = _CLUSTER_CONTEXT.run(_CLUSTER_STACK.enter_context,
                                          connect(args.scheduler, args.workers, say=lambda m: None))
            _CLUSTER[key] = moment_mapper(client)
        return _CLUSTER[key]


def get_pipeline(path=None, args=None):
    """The process-wide :class:`ksbcore.pipeline.Pipeline` of a data set.

    Parameters
    ----------
    path : str or Path, optional
        Data set directory; None for the shipped sample data.
    args : Arguments, optional
        With a scheduler or workers, the pipeline measures the galaxies on
        that cluster (one task per pointing) and corrects them here;
        otherwise it does both here.

    Raises
    ------
    ksbcore.errors.DataError
        Missing or invalid data set, or an unreachable scheduler (a one-line
        message for the page).
    """
    moment_map = _moment_map(args)
    key = (*_key(path), moment_map is not None)
    with _LOCK:
        pipeline = _PIPELINES.get(key)
        if pipeline is None:
            pipeline = Pipeline(path, moment_map=moment_map)
            _PIPELINES[key] = pipeline
    return pipeline


def warnings_of(pipeline):
    """The data set's manifest warnings (:func:`ksbcore.manifest.dataset_warnings`),
    read once per pipeline (they read image headers and catalogues)."""
    with _LOCK:
        lines = _WARNINGS.get(pipeline)
    if lines is None:
        lines = list(dataset_warnings(pipeline.dataset))
        with _LOCK:
            _WARNINGS[pipeline] = lines
    return lines


def clear():
    """Forget every cached pipeline (tests); a cluster stays connected."""
    with _LOCK:
        _PIPELINES.clear()
        _WARNINGS.clear()
