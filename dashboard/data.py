"""Collect: the data set and its pipeline, loaded once per process and shared
by every browser session.

The cache is keyed on small things only (the resolved data path and the
manifest's modification time), never on hashes of big arrays, so that a
session costs only its plots.  The :class:`ksbcore.pipeline.Pipeline` itself
caches its measurements on small parameter keys.
"""

import argparse
import os
import threading
from pathlib import Path

_PIPELINES = {}
_LOCK = threading.Lock()


def data_argument(argv):
    """The ``--data PATH`` given after ``panel serve dashboard/app.py --args``.

    Parameters
    ----------
    argv : sequence of str
        ``sys.argv`` as ``panel serve`` sets it (the script, then the
        ``--args`` words).

    Returns
    -------
    str or None
        The path, or None for the shipped sample data.

    Raises
    ------
    ValueError
        Unknown arguments (the message is shown in the page).
    """
    parser = argparse.ArgumentParser(prog="panel serve dashboard/app.py --args", add_help=False,
                                     exit_on_error=False)
    parser.add_argument("--data", default=None)
    try:
        args, unknown = parser.parse_known_args(list(argv)[1:])
    except argparse.ArgumentError as exc:
        raise ValueError(f"dashboard arguments: {exc}") from None
    if unknown:
        raise ValueError(f"dashboard arguments: unrecognised {' '.join(unknown)} (expected --data PATH)")
    return args.data


def _key(path):
    if path is None:
        return ("<sample data>",)
    resolved = Path(path).expanduser().resolve()
    manifest = resolved / "dataset.toml"
    try:
        mtime = os.stat(manifest).st_mtime_ns
    except OSError:
        mtime = None
    return (str(resolved), mtime)


def get_pipeline(path=None):
    """The process-wide :class:`ksbcore.pipeline.Pipeline` of a data set.

    Parameters
    ----------
    path : str or Path, optional
        Data set directory; None for the shipped sample data.

    Raises
    ------
    ksbcore.errors.DataError
        Missing or invalid data set (a one-line message for the page).
    """
    from ksbcore.pipeline import Pipeline

    key = _key(path)
    with _LOCK:
        pipeline = _PIPELINES.get(key)
        if pipeline is None:
            pipeline = Pipeline(path)
            _PIPELINES[key] = pipeline
    return pipeline


def clear():
    """Forget every cached pipeline (tests)."""
    with _LOCK:
        _PIPELINES.clear()
