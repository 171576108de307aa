"""The exact method (measure_deconvolved, the pixel PSF fit) gives the same bits whatever the BLAS thread count.

As for ``measure_moments`` (tests/test_blas_threads.py): an interactive
process runs OpenBLAS on as many threads as cores, a dask worker on one, and a
threaded BLAS splits a large product between its threads, which changes the
order of additions.  With stamps sized from omega_t (16 omega_t) the exact
method's moment products stay small (a band of ~40 x 20 frequencies whatever
omega_t), but a stamp side given by the caller makes them large: the case below
(a 512-px stamp at omega_t = 2.5 px, a band of about 500 x 250 frequencies) takes the
threaded path, as the first test checks, so that the second cannot pass for
want of exercising it.

The pixel PSF fit is not pinned (as on main), for two known defects recorded
as strict xfails (each fails once fixed): the fit amplifies the last bits of its
products about 1e10-fold (the fourth test), and :func:`single_blas_thread`
does not pin a worker thread (the fifth: a pinned fit run in a
``threading.Thread`` gives the two-thread bits, in the main thread the
one-thread bits) -- so a pinned fit computed in a thread in one process and
in the main thread in another differs by what the first defect makes of one
ulp: test_psfqa_browser's pixel-model rho by 1.9e-7 (5e-5 relative), the
figure of 1 against 2 threads.  The third test: unpinned, the fit's bits
differ between one and two threads.
"""

import threading

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from closed_forms import covariance
from ksbcore import exact, exact_kernels as ek
from ksbcore import measure_deconvolved
from ksbcore.epsf import PixelPSFField
from ksbcore.moment_kernels import single_blas_thread
from ksbcore.params import Params
from ksbcore.pipeline import Pipeline
from test_blas_threads import blas_threads, two_threads  # noqa: F401 - the fixture, shared
from test_deconvolve import _observed
from test_epsf import SX, SY, _pixel_gaussian, _star_field
from test_exact import _psf

OMEGA_T = 2.5  # px
STAMP = 512  # px: far beyond the automatic 16 omega_t = 40 px
CENTRES = [(276.3, 275.6), (788.8, 276.2), (1300.4, 277.1), (1812.6, 275.8)]  # (x, y), px
SHAPE = (552, 2088)


def noisy_galaxies():
    """Four Gaussian galaxies (1.5-2.4 px) through the winged PSF, in unit Gaussian noise (fixed seed)."""
    rng = np.random.default_rng(20261216)
    image = sum(_observed("wings", covariance(s, 0.3, 0.4 + k), [c], SHAPE)
                for k, (s, c) in enumerate(zip((1.5, 1.8, 2.1, 2.4), CENTRES)))
    return 2000.0 * image + rng.normal(size=image.shape)


def test_the_case_takes_the_threaded_blas_path(two_threads):
    """Without the pin (measure_deconvolved's sums called bare), the centroids and the moment
    sums of these stamps differ in the last bit between one and two BLAS threads."""
    image = ek.stamp_image(noisy_galaxies())
    x, y = np.array(CENTRES).T
    band = ek.stamp_band(STAMP, OMEGA_T)
    assert band.rows.size * band.cols > 400 * 200  # a large product
    n = len(CENTRES)
    sums = {}
    for threads in (1, 2):
        with threadpool_limits(threads, user_api="blas"):
            sums[threads] = exact._measure_groups(image, None, 1.0, x, y, np.full(n, OMEGA_T), np.full(n, STAMP),
                                                  exact._Transfer(_psf("wings"), 4))
    used = np.add.outer(np.arange(5), np.arange(5)) <= 4  # the sums the table is made of
    (x1, _, M1, V1, _, _, _), (x2, _, M2, V2, _, _, _) = sums[1], sums[2]
    assert np.isfinite(M1[:, used]).all() and np.isfinite(V1).all()
    assert np.count_nonzero(M1[:, used] != M2[:, used]) > 0 and np.count_nonzero(x1 != x2) > 0


def assert_same_bits(a, b):
    for name in a.colnames:
        x, y = np.asarray(a[name]), np.asarray(b[name])
        if x.dtype.kind == "f":
            assert np.array_equal(x.view(np.int64), y.view(np.int64)), name  # bit for bit
        else:
            assert np.array_equal(x, y), name


def test_measure_deconvolved_is_the_same_on_one_and_two_blas_threads(two_threads):
    image = noisy_galaxies()
    x, y = np.array(CENTRES).T
    tables = {}
    for threads in (2, 1):  # an interactive process, then a dask worker
        with threadpool_limits(threads, user_api="blas"):
            tables[threads] = measure_deconvolved(image, x, y, None, _psf("wings"), omega_t=OMEGA_T,
                                                  stamp_size=STAMP, variance=1.0)
            assert blas_threads() == threads  # the process's setting is back after the call
    assert np.all(np.asarray(tables[1]["flags"]) == 0)
    assert np.all(np.isfinite(np.asarray(tables[1]["e1_err"])))
    assert_same_bits(tables[2], tables[1])


@pytest.fixture(scope="module")
def star_field():
    """The 49 stars of test_epsf's Gaussian field (fluxes 2e3-2e4) in Gaussian noise of variance 9."""
    image, x, y, _ = _star_field(7, np.random.default_rng(11),
                                 lambda xx, yy, a, b: _pixel_gaussian(xx, yy, SX, SY, a, b))
    return image + np.random.default_rng(3).normal(scale=3.0, size=image.shape), x, y


def unpinned_fits(star_field):
    image, x, y = star_field
    fits = {}
    for threads in (1, 2):
        with threadpool_limits(threads, user_api="blas"):
            fits[threads] = PixelPSFField.fit(image, x, y, size=20, variance=9.0)
    return fits


def test_the_pixel_fit_takes_the_threaded_blas_path(two_threads, star_field):
    """Unpinned, the fitted PSF differs between one and two threads."""
    fits = unpinned_fits(star_field)
    assert np.count_nonzero(fits[1].terms_images != fits[2].terms_images) > 0


def test_the_pin_holds_in_a_worker_thread(two_threads, star_field):
    """A fit inside single_blas_thread gives the one-thread bits in the main thread; in a
    worker thread (the dashboard's deferred computations, a test's expected values) it should too."""
    image, x, y = star_field
    fit = PixelPSFField.fit
    with threadpool_limits(1, user_api="blas"):
        one = fit(image, x, y, size=20, variance=9.0).terms_images
    out = {}

    def pinned():
        with single_blas_thread():
            out["terms"] = fit(image, x, y, size=20, variance=9.0).terms_images
    with threadpool_limits(2, user_api="blas"):
        pinned()
        assert np.array_equal(out["terms"], one)  # in the main thread the pin holds
        worker = threading.Thread(target=pinned)
        worker.start()
        worker.join()
    if not np.array_equal(out["terms"], one):
        pytest.xfail("known defect: single_blas_thread does not pin a worker thread's BLAS (threadpoolctl's limit "
                     "set from a threading.Thread); it gave the two-thread bits")
    pytest.fail("the pin holds in a worker thread now: the defect is fixed; pin the pixel fit (ksbcore.epsf)")


@pytest.mark.xfail(strict=True, reason="known defect: the pixel fit's Gauss-Newton step is solved in unscaled "
                   "unknowns (ksbcore.epsf.PixelPSFField._joint_step)")
def test_the_pixel_fit_does_not_amplify_the_last_bits(two_threads, tiny_dataset):
    """Unpinned, the pixel model of the tiny data set's chip 4 (the exact method's, through the
    pipeline) should move with the last bits of its products at the level of the rounding.  It
    moves by 4.4e-6 of its peak (the PSF QA's pixel-model rho by 1.3e-4 relative): the cutoff of
    the step's pseudo-inverse falls among the badly scaled flux modes.  Solved in unknowns scaled
    to a unit diagonal it moved by 2.8e-11, but the fit then converged worse in its 6 steps
    (test_epsf's noisy builds: 10% of the peak from the truth against 1.2-1.6%)."""
    pipe = Pipeline(tiny_dataset)
    params = Params(method="exact", distortion="none", chips=(4,))
    terms = {}
    for threads in (1, 2):
        pipe.clear_cache()
        with threadpool_limits(threads, user_api="blas"):
            terms[threads] = pipe.fitted_psf(params).field(4).terms_images
    assert np.count_nonzero(terms[1] != terms[2]) > 0  # the threaded path was taken
    assert np.abs(terms[1] - terms[2]).max() <= 1e-9 * np.abs(terms[1]).max()
