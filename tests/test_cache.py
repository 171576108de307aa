"""The bounded cache (ksbcore.cache.LRUCache): eviction, one computation per
key, and no lock held across computations of different keys."""

import threading

import numpy as np
import pytest
from astropy.io import fits
from astropy.table import Table

from ksbcore.cache import LRUCache, nbytes
from ksbcore.io import ChipImage


def test_least_recently_used_goes_first():
    cache = LRUCache(2)
    made = []

    def maker(key):
        return lambda: made.append(key) or key * 10
    assert cache.get(1, maker(1)) == 10 and cache.get(2, maker(2)) == 20
    assert cache.get(1, maker(1)) == 10  # 1 is now the most recent
    cache.get(3, maker(3))  # evicts 2
    assert 1 in cache and 3 in cache and 2 not in cache and len(cache) == 2
    assert made == [1, 2, 3] and (cache.hits, cache.misses) == (1, 3)
    with pytest.raises(ValueError):
        LRUCache(0)


def test_a_failed_computation_caches_nothing():
    cache = LRUCache(4)

    def fail():
        raise RuntimeError("boom")
    with pytest.raises(RuntimeError):
        cache.get("k", fail)
    assert "k" not in cache and cache.get("k", lambda: 5) == 5


def test_one_computation_per_key_under_concurrency():
    cache = LRUCache(4)
    release = threading.Event()
    calls = []

    def slow():
        calls.append(1)
        assert release.wait(30)
        return "value"
    results = []
    threads = [threading.Thread(target=lambda: results.append(cache.get("k", slow))) for _ in range(4)]
    for t in threads:
        t.start()
    release.set()
    for t in threads:
        t.join(30)
    assert results == ["value"] * 4 and len(calls) == 1


def test_different_keys_compute_at_the_same_time():
    """Key "a" finishes only once key "b" has started: with one lock over every
    computation this would wait out the timeout and fail."""
    cache = LRUCache(4)
    a_started, b_started = threading.Event(), threading.Event()
    outcome = {}

    def make_a():
        a_started.set()
        outcome["a_saw_b"] = b_started.wait(30)
        return "a"

    def make_b():
        b_started.set()
        return "b"
    thread = threading.Thread(target=lambda: cache.get("a", make_a))
    thread.start()
    assert a_started.wait(30)  # "a" is being computed now
    assert cache.get("b", make_b) == "b"
    thread.join(30)
    assert outcome["a_saw_b"] and cache.get("a", lambda: "again") == "a"


def test_a_byte_budget_drops_the_least_recently_used_and_keeps_the_newest():
    cache = LRUCache(16, max_bytes=3 * 800)
    for key in range(3):
        cache.get(key, lambda: np.zeros(100))  # 800 bytes each: all three fit
    assert len(cache) == 3
    cache.get(0, lambda: None)  # 0 is the most recent now
    cache.get(3, lambda: np.zeros(100))  # over the budget: 1, the least recently used, goes
    assert 1 not in cache and all(k in cache for k in (0, 2, 3))
    cache.get(4, lambda: np.zeros(1000))  # alone over the budget: kept, every other goes
    assert len(cache) == 1 and 4 in cache
    cache.get("small", lambda: "no arrays")  # 0 bytes, the newest: the big one is over the budget and goes
    assert 4 not in cache and "small" in cache and len(cache) == 1


def test_nbytes_counts_arrays_tables_and_containers():
    table = Table({"a": np.zeros(10), "b": np.zeros(10, np.int32)})
    assert nbytes(table) == 80 + 40
    assert nbytes({"t": table, "x": [np.zeros(2), (np.zeros(3),)]}) == 120 + 16 + 24
    assert nbytes("text") == nbytes(None) == 0


def test_nbytes_counts_a_chip_images_pixels():
    """The inputs cache holds (images, catalogue) pairs: a ChipImage's pixels count (they were
    0 bytes, so the byte budget never saw the images)."""
    image = ChipImage(3, np.zeros((20, 30), np.float32), fits.Header(), "x.fits")
    assert nbytes(image) == 20 * 30 * 4
    assert nbytes(({3: image}, Table({"x": np.zeros(5)}))) == 2400 + 40
