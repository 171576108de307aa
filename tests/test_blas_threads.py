"""measure_moments gives the same bits whatever the BLAS thread count.

The strip's 1-ulp difference between the serial run and a dask worker came
from here: an interactive process runs OpenBLAS on as many threads as cores,
a dask worker on one, and a threaded BLAS splits a large product (a stamp
side of about 500 pixels, omega about 50 px, as the strip's largest
galaxies have) between its threads, which changes the order of additions.
The case below is such a stamp; the first test checks that it really takes
the threaded path (the bare products differ between one and two threads),
so that the second cannot pass for want of exercising it.
"""

import threading

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from ksbcore import measure_moments
from ksbcore import moment_kernels as mk

OMEGA = 49.0  # px: the strip's galaxy that differed had omega 49.0
SIDE = 560  # px: holds the stamp of half-width ceil(5 omega) + 1 margin = 246
CENTRES = np.array([[279.3, 280.6], [280.8, 279.2], [281.4, 281.9]])  # (x, y), px


def noisy_galaxy():
    """An elliptical Gaussian (sigma 20 x 12 px) in unit Gaussian noise (fixed seed)."""
    rng = np.random.default_rng(20261216)
    y, x = np.mgrid[:SIDE, :SIDE].astype(float)
    dx, dy = x - 280.0, y - 280.3
    u, v = 0.8 * dx + 0.6 * dy, -0.6 * dx + 0.8 * dy
    return 50.0 * np.exp(-0.5 * ((u / 20.0) ** 2 + (v / 12.0) ** 2)) + rng.normal(size=(SIDE, SIDE))


def blas_threads():
    return max((lib["num_threads"] for lib in threadpool_info() if lib["user_api"] == "blas"), default=0)


@pytest.fixture(scope="module")
def two_threads():
    """Skip where the BLAS cannot run on two threads (one core, or no threaded BLAS)."""
    with threadpool_limits(2, user_api="blas"):
        if blas_threads() < 2:
            pytest.skip("the BLAS here cannot run two threads")


def test_the_case_takes_the_threaded_blas_path(two_threads):
    """Without the pin, the 25 sums of these stamps differ in the last bit
    between one and two BLAS threads."""
    image = noisy_galaxy()
    h = int(np.ceil(5 * OMEGA)) + 1
    cutter = mk._Stamps(image, None, None, h)
    cx, cy = np.round(CENTRES[:, 0]).astype(np.intp), np.round(CENTRES[:, 1]).astype(np.intp)
    stamps, _ = cutter.cut(cx, cy)
    o = np.stack([cx - CENTRES[:, 0], cy - CENTRES[:, 1]])
    wx, wy = mk._weight_powers(o, *mk._profile(np.full(len(CENTRES), OMEGA), h), h, mk.ORDER)
    sums = {}
    for threads in (1, 2):
        with threadpool_limits(threads, user_api="blas"):
            sums[threads] = mk._sums(stamps, wx, wy)
    assert np.count_nonzero(sums[1] != sums[2]) > 0


@pytest.mark.parametrize("recenter", [True, False])
def test_measure_moments_is_the_same_on_one_and_two_blas_threads(two_threads, recenter):
    image = noisy_galaxy()
    tables = {}
    for threads in (2, 1):  # an interactive process, then a dask worker
        with threadpool_limits(threads, user_api="blas"):
            tables[threads] = measure_moments(image, CENTRES[:, 0], CENTRES[:, 1], OMEGA, variance=1.0,
                                              recenter=recenter)
            assert blas_threads() == threads  # the process's setting is back after the call
    a, b = tables[2], tables[1]
    assert np.all(np.asarray(a["flags"]) == 0)
    for name in a.colnames:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        if x.dtype.kind == "f":
            assert np.all(np.isfinite(x)), name
            assert np.array_equal(x.view(np.int64), y.view(np.int64)), name  # bit for bit
        else:
            assert np.array_equal(x, y), name


def test_nested_and_concurrent_pins_restore_the_setting(two_threads):
    with threadpool_limits(2, user_api="blas"):
        with mk.single_blas_thread():
            with mk.single_blas_thread():
                assert blas_threads() == 1
            assert blas_threads() == 1  # the outer block still holds it
        assert blas_threads() == 2


def test_the_main_threads_pin_ends_with_its_block_whatever_other_threads_do(two_threads):
    """A worker thread inside its own block when the main thread's closes: the main thread's
    BLAS is back on its threads at once (with one count for all threads it stayed on one until
    the worker's block closed, and the exact method's pixel PSF fit that followed on the main
    thread gave other bits: 2.7e-6 relative in its shear, a browser test's flake under load)."""
    with threadpool_limits(2, user_api="blas"):
        inside, release = threading.Event(), threading.Event()

        def worker():
            with mk.single_blas_thread():
                inside.set()
                release.wait()
        thread = threading.Thread(target=worker, daemon=True)
        with mk.single_blas_thread():
            assert blas_threads() == 1
            thread.start()
            inside.wait()
        try:
            assert blas_threads() == 2
        finally:
            release.set()
            thread.join()
        assert blas_threads() == 2
        with mk.single_blas_thread(), mk.single_blas_thread():  # nested: the outer block restores
            assert blas_threads() == 1
        assert blas_threads() == 2
