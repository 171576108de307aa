"""One bounded cache for every computed intermediate.

:class:`LRUCache` keeps at most ``maxsize`` entries (the least recently used
go first) and computes each missing key once: callers asking for the same key
at the same time wait for the one computation, while callers of other keys go
on in parallel (one lock per key being computed, not one lock for the cache),
so dashboard sessions asking for different parameters are not serialised.
A computation that raises caches nothing; the next caller tries again.
With ``max_bytes`` it also keeps the arrays' total under that many bytes
(the newest entry always stays): the galaxies of a 200-pointing survey take
about 40 MB a table, where the sample data's take 1.
"""

import collections
import dataclasses
import threading

import numpy as np

__all__ = ["LRUCache", "nbytes"]


class LRUCache:
    """A thread-safe least-recently-used cache of computed values.

    Parameters
    ----------
    maxsize : int
        Entries kept (>= 1).
    max_bytes : int, optional
        Most bytes of array data kept (:func:`nbytes`); the least recently
        used go first, the newest entry stays whatever its size.

    Attributes
    ----------
    hits, misses : int
        Lookups answered from the cache, and computations run.
    """

    def __init__(self, maxsize, max_bytes=None):
        if int(maxsize) < 1:
            msg = f"maxsize={maxsize!r}: a cache keeps at least one entry"
            raise ValueError(msg)
        self.maxsize = int(maxsize)
        self.max_bytes = max_bytes
        self._sizes = {}  # key -> nbytes(value), with max_bytes
        self._values = collections.OrderedDict()
        self._lock = threading.Lock()  # guards _values and _pending only, never held while computing
        self._pending = {}  # key -> lock held by the thread computing it
        self.hits = self.misses = 0

    def get(self, key, make):
        """The value of ``key``, computed by ``make()`` if it is not cached."""
        while True:
            with self._lock:
                if key in self._values:
                    self._values.move_to_end(key)
                    self.hits += 1
                    return self._values[key]
                pending = self._pending.get(key)
                if pending is None:
                    pending = self._pending[key] = threading.Lock()
                    pending.acquire()
                    break
            # another thread computes this key: wait for it, then look again
            with pending:
                pass
        try:
            value = make()
            size = nbytes(value) if self.max_bytes is not None else 0
            with self._lock:
                self.misses += 1
                self._values[key] = value
                self._values.move_to_end(key)
                self._sizes[key] = size
                while len(self._values) > self.maxsize or (
                        len(self._values) > 1 and self.max_bytes is not None
                        and sum(self._sizes.values()) > self.max_bytes):
                    self._sizes.pop(self._values.popitem(last=False)[0], None)
            return value
        finally:
            with self._lock:
                del self._pending[key]
            pending.release()

    def __contains__(self, key):
        with self._lock:
            return key in self._values

    def __len__(self):
        with self._lock:
            return len(self._values)

    def clear(self):
        """Forget every entry (computations under way still finish)."""
        with self._lock:
            self._values.clear()
            self._sizes.clear()


def nbytes(value):
    """Bytes of array data in ``value``: a numpy array's, an astropy Table's
    columns', those of a dict's, list's or tuple's items, or of a dataclass's
    fields (e.g. a :class:`ksbcore.io.ChipImage`'s pixels); 0 for anything else."""
    if isinstance(value, np.ndarray):
        return value.nbytes
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return sum(nbytes(getattr(value, f.name)) for f in dataclasses.fields(value))
    columns = getattr(value, "columns", None)
    if columns is not None and hasattr(columns, "values"):  # an astropy Table
        return sum(np.asarray(c).nbytes for c in columns.values())
    if isinstance(value, dict):
        return sum(nbytes(v) for v in value.values())
    if isinstance(value, (list, tuple)):
        return sum(nbytes(v) for v in value)
    return 0
