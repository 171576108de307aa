"""Inputs as users pass them (ksbcore.arguments at the public boundary):
masked arrays, Quantities, wrong types, unequal lengths, bounded work; and
property-based tests of measure_moments' argument handling."""

import tracemalloc

import numpy as np
import pytest
from astropy import units as u
from astropy.table import Column, MaskedColumn
from hypothesis import given, settings
from hypothesis import strategies as st

import ksbcore
from ksbcore import flags as F
from ksbcore import wfpc2
from ksbcore.errors import DataError
from ksbcore.moments import MAX_STAMP_SIDE, measure_moments

YY, XX = np.mgrid[:64, :64]
GALAXY = 1000 * np.exp(-((XX - 30.3) ** 2 / 6.0 + (YY - 31.6) ** 2 / 3.0) / 2)


def test_a_masked_arrays_mask_is_honoured_and_merged():
    half = XX > 31
    masked = measure_moments(np.ma.masked_array(GALAXY, mask=half), [30.0], [32.0], 2.0)
    explicit = measure_moments(GALAXY, [30.0], [32.0], 2.0, mask=half)
    for name in ("x", "y", "flux", "j11", "e1", "flags"):
        np.testing.assert_array_equal(masked[name], explicit[name], err_msg=name)
    assert masked["flags"][0] & F.MASKED
    # merged with mask=: the union of both
    other = YY < 20
    both = measure_moments(np.ma.masked_array(GALAXY, mask=half), [30.0], [32.0], 2.0, mask=other)
    union = measure_moments(GALAXY, [30.0], [32.0], 2.0, mask=half | other)
    np.testing.assert_array_equal(both["j11"], union["j11"])


def test_masked_all_never_reads_uninitialised_memory():
    t = measure_moments(np.ma.masked_all((64, 64)), [30.0], [32.0], 2.0)
    assert t["flags"][0] & F.MASKED and t["flags"][0] & F.BAD_MOMENTS
    assert not np.isfinite(t["e1"][0])


def test_masked_variance_map_masks_its_pixels():
    var = np.ma.masked_array(np.ones((64, 64)), mask=XX > 31)
    t = measure_moments(GALAXY, [30.0], [32.0], 2.0, variance=var)
    assert t["flags"][0] & F.MASKED


def test_masked_positions_are_off_image_not_measured():
    x = np.ma.masked_array([30.0, 30.0], mask=[False, True])
    t = measure_moments(GALAXY, x, [32.0, 32.0], 2.0)
    assert t["flags"][0] == 0 and t["flags"][1] & F.OFF_IMAGE


def test_pixel_quantities_are_converted():
    plain = measure_moments(GALAXY, [30.0], [32.0], 2.0)
    quantity = measure_moments(GALAXY, [30.0] * u.pix, [32.0] * u.pix, 2.0 * u.pix)
    column = measure_moments(GALAXY, Column([30.0], unit="pix"), Column([32.0], unit="pix"), 2.0)
    for t in (quantity, column):
        np.testing.assert_array_equal(t["j11"], plain["j11"])


@pytest.mark.parametrize("kwargs, words", [
    ({"omega": 2 * u.arcmin}, ["omega", "angle", "pixel"]),
    ({"omega": 2 * u.arcsec}, ["omega", "angle"]),
    ({"x": [30.0] * u.arcsec}, ["x", "angle"]),
    ({"omega": 2 * u.m}, ["omega", "in m"]),
    ({"omega": "2"}, ["omega", "string"]),
    ({"x": ["30"]}, ["x", "numbers"]),
    ({"x": [True]}, ["x", "booleans"]),
    ({"omega": None}, ["omega"]),
    ({"x": [[30.0]]}, ["x", "1-D"]),
    ({"x": [30.0, 31.0]}, ["x and y", "same length"]),
    ({"omega": [2.0, 2.0]}, ["omega", "one value per object"]),
    ({"image": "image.fits"}, ["image", "string"]),
    ({"variance": "25"}, ["variance"]),
    ({"mask": np.ones((3, 3), bool)}, ["mask", "shape"]),
])
def test_wrong_arguments_are_one_line_errors(kwargs, words):
    args = dict(image=GALAXY, x=[30.0], y=[32.0], omega=2.0)
    args.update(kwargs)
    with pytest.raises(DataError) as info:
        measure_moments(args.pop("image"), args.pop("x"), args.pop("y"), args.pop("omega"), **args)
    message = str(info.value)
    assert "\n" not in message
    for word in words:
        assert word in message, (word, message)


def test_other_public_functions_refuse_unequal_lengths_and_angles():
    with pytest.raises(DataError, match="same length"):
        wfpc2.distortion_matrix(3, [100.0, 200.0], [100.0, 200.0, 300.0])
    with pytest.raises(DataError, match="angle"):
        wfpc2.distortion_matrix(3, [100.0] * u.arcsec, [100.0])
    assert wfpc2.distortion_matrix(3, 100.0, [100.0, 200.0]).shape == (2, 2, 2)  # a scalar applies to all
    with pytest.raises(DataError, match="same length"):
        ksbcore.rotate_ellipticity([0.1, 0.2], [0.0, 0.0], [10.0, 20.0, 30.0], [1.0, 2.0])
    star = measure_moments(GALAXY, [30.0], [32.0], 2.0)
    with pytest.raises(DataError, match="omega_star"):
        ksbcore.psf_moments(star, [2.0, 2.0])
    with pytest.raises(DataError, match="angle"):
        ksbcore.psf_moments(star, 2.0 * u.arcsec)
    with pytest.raises(DataError, match="string"):
        ksbcore.psf_moments(star, "2")
    with pytest.raises(DataError, match="different lengths"):
        ksbcore.shear({"e1": [0.1, 0.2], "e2": [0.0], "lam": [0.0, 0.0], "mu1": [0.0, 0.0], "mu2": [0.0, 0.0],
                       "flags": [0, 0]})


# --- bounded work ---------------------------------------------------------------------

def test_weights_larger_than_the_image_are_flagged_without_allocating():
    image = np.random.default_rng(3).normal(size=(800, 800))
    tracemalloc.start()
    try:
        t = measure_moments(image, [400.0, 100.0], [400.0, 300.0], [1000.0, 5000.0], variance=1.0)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert list(t["flags"]) == [F.WEIGHT_TOO_LARGE] * 2
    assert np.all(np.isnan(t["e1"])) and np.all(np.isnan(t["flux"]))
    assert peak < 1 << 20, peak  # nothing of the (10 omega)^2 stamp was allocated


def test_the_largest_measured_stamp_stays_under_the_memory_ceiling():
    image = np.random.default_rng(4).normal(size=(800, 800))
    omega = (MAX_STAMP_SIDE - 1) / 10  # the largest omega still measured
    tracemalloc.start()
    try:
        t = measure_moments(image, [400.0, 100.0, 700.0], [400.0, 300.0, 500.0], omega, variance=1.0)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert not np.any(t["flags"] & F.WEIGHT_TOO_LARGE)
    assert peak < 64 << 20, f"{peak / 2**20:.0f} MiB"


def test_a_small_image_with_a_stamp_a_little_larger_is_still_measured_as_edge():
    t = measure_moments(GALAXY[10:30, 10:30], [10.2], [10.7], 2.0)
    assert t["flags"][0] & F.EDGE and not t["flags"][0] & F.WEIGHT_TOO_LARGE


# --- property-based: measure_moments' argument handling ---------------------------------------

_SCALARS = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64), st.integers(-10**9, 10**9),
                     st.booleans(), st.text(max_size=3), st.none())
_VECTORS = st.one_of(st.lists(st.one_of(st.floats(-100, 200), st.just(float("nan"))), min_size=0, max_size=4),
                     st.lists(_SCALARS, max_size=3), _SCALARS)


@settings(max_examples=300, deadline=None)
@given(x=_VECTORS, y=_VECTORS, omega=st.one_of(_SCALARS, st.lists(st.floats(-5, 20), max_size=4)))
def test_measure_moments_arguments_give_a_table_or_one_line(x, y, omega):
    image = GALAXY[:40, :40]
    try:
        t = measure_moments(image, x, y, omega)
    except DataError as exc:
        assert "\n" not in str(exc)
        return
    n = len(np.atleast_1d(np.asarray(x, dtype=float)))
    assert len(t) == n  # one row per input, nothing dropped or broadcast
    assert np.asarray(y, dtype=float).size == n
    good = t["flags"] == 0
    assert np.all(np.isfinite(np.asarray(t["e1"])[good])), "a NaN passed off as a result"
    omega_used = np.asarray(t["omega"])
    assert np.all(np.isfinite(omega_used) & (omega_used > 0))
