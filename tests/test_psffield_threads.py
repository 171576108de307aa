"""The polynomial PSF fit runs its linear algebra on one BLAS thread.

Its QR and least-squares problems are small (stars x polynomial terms: 36
terms at order 7), and a threaded OpenBLAS makes them tens to hundreds of
times slower on a busy machine (a 1000 x 36 QR: 1.3 ms on one thread, 430 ms
on two at load 3): an omega* change on the dashboard at fit order 7 took
2-5 s of the server's CPU in the fit alone, 0.1 s pinned.  The bits are the
same either way (the pipeline's fits of the sample data at every order 0-7
compared bit for bit).  What is checked here is the thread count each call
of the fit sees, not a time.
"""

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from ksbcore.psffield import PSFFieldModel
from test_blas_threads import blas_threads, two_threads  # noqa: F401 - the fixture, shared
from test_psffield import make_stars, truth_coefficients

ORDER = 7
STARS_PER_CHIP = 1000  # the 1000 x 36 design of the figures above


@pytest.fixture
def lapack_calls(monkeypatch):
    """The BLAS thread count at every call of the numpy linear algebra the fit uses."""
    seen = []
    for name in ("qr", "lstsq", "solve"):
        real = getattr(np.linalg, name)

        def spy(*args, _real=real, _name=name, **kwargs):
            seen.append((_name, blas_threads()))
            return _real(*args, **kwargs)
        monkeypatch.setattr(np.linalg, name, spy)
    return seen


def test_the_fit_runs_on_one_blas_thread(two_threads, lapack_calls):
    stars = make_stars(truth_coefficients(ORDER, np.random.default_rng(7)), STARS_PER_CHIP,
                       np.random.default_rng(8), sigma=1e-3)
    with threadpool_limits(2, user_api="blas"):
        model = PSFFieldModel.fit(stars, order=ORDER, clip_sigma=3.0)
        after = blas_threads()
    names = {name for name, _ in lapack_calls}
    assert {"qr", "lstsq", "solve"} <= names  # the clipping passes ran
    assert {threads for _, threads in lapack_calls} == {1}
    assert after == 2  # the process's setting is back
    assert set(model.coefficients) == set(np.unique(stars["chip"]))


def test_the_bits_do_not_depend_on_the_process_threads(two_threads):
    """The same fit with the process at one and at two BLAS threads: the same coefficients
    and rejections, bit for bit."""
    stars = make_stars(truth_coefficients(ORDER, np.random.default_rng(7)), STARS_PER_CHIP,
                       np.random.default_rng(8), sigma=1e-3)
    stars["p11"][::97] += 0.5  # outliers for the clipping to reject
    fits = {}
    for threads in (1, 2):
        with threadpool_limits(threads, user_api="blas"):
            fits[threads] = PSFFieldModel.fit(stars, order=ORDER, clip_sigma=3.0)
    one, two = fits[1], fits[2]
    for chip in one.coefficients:
        assert np.array_equal(one.coefficients[chip].view(np.int64), two.coefficients[chip].view(np.int64))
    assert np.array_equal(np.asarray(one.stars["flags"]), np.asarray(two.stars["flags"]))
    assert np.count_nonzero(~np.asarray(one.stars["used"])) > 0
