"""One bounded cache for every computed intermediate.

:class:`LRUCache` keeps at most ``maxsize`` entries (the least recently used
go first) and computes each missing key once: callers asking for the same key
at the same time wait for the one computation, while callers of other keys go
on in parallel (one lock per key being computed, not one lock for the cache),
so dashboard sessions asking for different parameters are not serialised.
A computation that raises caches nothing; the next caller tries again.
"""

import collections
import threading

__all__ = ["LRUCache"]


class LRUCache:
    """A thread-safe least-recently-used cache of computed values.

    Parameters
    ----------
    maxsize : int
        Entries kept (>= 1).

    Attributes
    ----------
    hits, misses : int
        Lookups answered from the cache, and computations run.
    """

    def __init__(self, maxsize):
        if int(maxsize) < 1:
            msg = f"maxsize={maxsize!r}: a cache keeps at least one entry"
            raise ValueError(msg)
        self.maxsize = int(maxsize)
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
            with self._lock:
                self.misses += 1
                self._values[key] = value
                self._values.move_to_end(key)
                while len(self._values) > self.maxsize:
                    self._values.popitem(last=False)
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
