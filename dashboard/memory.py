"""Giving the heap memory a recompute frees back to the system.

Why: a recompute replaces arrays of every galaxy (the corrected-galaxy cache
holds 26 MiB per entry on a 200-pointing survey) and many small temporaries.
glibc's ``malloc`` keeps what is freed inside its heap and arenas for reuse
instead of returning it, so the server's resident memory stays at its
high-water mark: measured in a served survey dashboard, ``malloc_trim(0)``
took it from 776 to 541 MB (issue 13's note).  Python and numpy give no
portable way to ask for that; glibc's ``malloc_trim`` is the usual one (it is
what dask.distributed's documentation suggests for its workers).

How: :func:`request_trim` (called when a recompute has been sent, and when the
warm-up is done) wakes one daemon thread, which waits :data:`TRIM_DELAY`
seconds, so that a burst of changes gives one trim and the page's update is on
its way first, and then calls ``malloc_trim(0)`` (5-50 ms; it runs beside the
event loop, not on it).  Where the C library is not glibc it does nothing.
"""

import ctypes
import logging
import threading
import time

log = logging.getLogger(__name__)

#: Seconds between a request and the trim (the requests of a burst are merged).
TRIM_DELAY = 0.5


def _malloc_trim():
    try:
        trim = ctypes.CDLL("libc.so.6").malloc_trim
    except (OSError, AttributeError):  # not glibc (macOS, musl, Windows)
        return None
    trim.argtypes, trim.restype = [ctypes.c_size_t], ctypes.c_int
    return trim


_TRIM = _malloc_trim()


def release_freed_memory():
    """Return the heap memory glibc holds free to the system (``malloc_trim(0)``).

    Returns True if memory was released, False if there was none to release or
    the C library is not glibc."""
    return bool(_TRIM(0)) if _TRIM is not None else False


class _Trimmer:
    """The daemon thread that trims after requests (module docstring)."""

    def __init__(self):
        self._wanted = threading.Event()
        self._lock = threading.Lock()
        self._thread = None
        self.requests = 0  # requests and trims made (read by the tests)
        self.trims = 0
        self.done = threading.Condition()

    def request(self):
        if _TRIM is None:
            return
        with self._lock:
            self.requests += 1
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="ksbcore-malloc-trim", daemon=True)
                self._thread.start()
        self._wanted.set()

    def _run(self):
        while True:
            self._wanted.wait()
            time.sleep(TRIM_DELAY)  # merge a burst of requests; let the update go out first
            self._wanted.clear()
            try:
                release_freed_memory()
            except Exception:  # noqa: BLE001 - memory housekeeping must never stop the server
                log.exception("malloc_trim failed")
            with self.done:
                self.trims += 1
                self.done.notify_all()


_TRIMMER = _Trimmer()


def request_trim():
    """Ask for :func:`release_freed_memory` soon, in the background (module docstring)."""
    _TRIMMER.request()
