"""The dashboard gives the heap memory a recompute frees back to the system (dashboard.memory)."""

import numpy as np
import pytest
from bokeh.document import Document
from panel.io.location import Location

from dashboard import memory
from dashboard.viewer import Dashboard
from ksbcore.pipeline import Pipeline

glibc = pytest.mark.skipif(memory._TRIM is None, reason="malloc_trim is glibc's; this C library has none")


def resident_mb():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20


def wait_for_trims(count, timeout=60.0):
    """Block until the trimmer has made ``count`` trims (a condition, not a sleep)."""
    with memory._TRIMMER.done:
        assert memory._TRIMMER.done.wait_for(lambda: memory._TRIMMER.trims >= count, timeout), \
            f"{memory._TRIMMER.trims} trims, waited for {count}"


@glibc
def test_release_freed_memory_returns_a_fragmented_heap():
    """Many small arrays (below malloc's mmap threshold, so on the heap) freed with every 50th
    kept: glibc keeps the pages (the kept arrays pin the heap's top); the trim returns them."""
    rng = np.random.default_rng(1)
    arrays = [np.ones(n) for n in rng.integers(100, 3000, 60_000)]  # about 0.74 GB of float64
    kept = arrays[::50]
    del arrays
    held = resident_mb()
    assert memory.release_freed_memory()
    released = held - resident_mb()
    assert released > 300, f"the trim released {released:.0f} MB of {held:.0f}"
    assert len(kept) == 1200


@glibc
def test_a_request_trims_in_the_background():
    before = memory._TRIMMER.trims
    memory.request_trim()
    wait_for_trims(before + 1)


@glibc
def test_a_recompute_asks_for_a_trim(tiny_dataset):
    dash = Dashboard(Pipeline(tiny_dataset), location=Location(search="?distortion=none"))
    dash.root = dash.__panel__().get_root(Document())
    dash.state.view = "psf"
    requests, trims = memory._TRIMMER.requests, memory._TRIMMER.trims
    dash.state.omega_star = 2.5
    assert dash.result.params.omega_star == 2.5 and dash.message == ""
    assert memory._TRIMMER.requests == requests + 1
    wait_for_trims(trims + 1)
