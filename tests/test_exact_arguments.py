"""measure_deconvolved and build_psf_image take their arguments as measure_moments does
(ksbcore.arguments): masked arrays, pixel Quantities, exact lengths, one-line errors."""

import astropy.units as u
import numpy as np
import pytest

from ksbcore import flags as F
from ksbcore.errors import DataError
from ksbcore.exact import measure_deconvolved
from ksbcore.pixelfield import build_psf_image

N, S = 4, 16  # oversampling, PSF side (px)
PSF_SIGMA = 1.0  # px


def _psf_image():
    u_ = (np.arange(N * S) - N * S // 2) / N
    psf = np.exp(-(u_[:, None] ** 2 + u_[None, :] ** 2) / (2 * PSF_SIGMA**2))
    return psf / psf.sum()


def _galaxies():
    """Two round Gaussians (sigma^2 = 2^2 + 1, the PSF's included) on a 160 x 100 image."""
    yy, xx = np.mgrid[:100, :160]
    x, y = np.array([50.2, 110.7]), np.array([49.6, 50.3])
    image = sum(1e3 * np.exp(-((xx - a) ** 2 + (yy - b) ** 2) / (2 * 5.0)) for a, b in zip(x, y))
    return image, x, y


def test_measure_deconvolved_takes_pixel_quantities_and_masked_arrays():
    image, x, y = _galaxies()
    psf = _psf_image()
    plain = measure_deconvolved(image, x, y, 3.0, psf)
    assert np.all(plain["flags"] == 0)
    with_units = measure_deconvolved(image, x * u.pix, y * u.pix, 3.0 * u.pix, psf)
    assert np.array_equal(np.asarray(plain["e1"]), np.asarray(with_units["e1"]))
    masked = np.ma.masked_array(image, mask=np.zeros(image.shape, bool))
    masked.mask[50, 50] = True  # under the first galaxy only
    out = measure_deconvolved(masked, x, y, 3.0, psf)
    assert out["flags"][0] & F.MASKED and out["flags"][1] == 0 and np.isnan(out["e1"][0])
    assert out["e1"][1] == plain["e1"][1]


@pytest.mark.parametrize("change, words", [
    ({"x": [50.2, 110.7, 30.0]}, "same length"),
    ({"omega": [3.0, 3.0, 3.0]}, "same length"),
    ({"x": np.array([50.2, 110.7]) * u.arcsec}, "x"),
    ({"omega": 3.0 * u.arcmin}, "omega"),
    ({"x": "50"}, "string"),
    ({"psf_image": np.ma.masked_all((N * S, N * S))}, "psf_image"),
    ({"psf_image": np.ones(3)}, "psf_image"),
])
def test_measure_deconvolved_refuses_bad_arguments_in_one_line(change, words):
    image, x, y = _galaxies()
    args = {"x": x, "y": y, "omega": 3.0, "psf_image": _psf_image(), **change}
    with pytest.raises(DataError, match=words) as info:
        measure_deconvolved(image, args["x"], args["y"], args["omega"], args["psf_image"])
    assert "\n" not in str(info.value)


def _stars():
    rng = np.random.default_rng(1)
    yy, xx = np.mgrid[:300, :300]
    gx, gy = np.meshgrid(np.arange(25, 280, 30), np.arange(25, 280, 30))
    xs, ys = gx.ravel() + rng.uniform(-0.5, 0.5, 81), gy.ravel() + rng.uniform(-0.5, 0.5, 81)
    img = sum(np.exp(-((xx - a) ** 2 + (yy - b) ** 2) / (2 * 1.2**2)) for a, b in zip(xs, ys))
    return img, xs, ys


def test_build_psf_image_takes_pixel_quantities_and_masked_arrays():
    img, xs, ys = _stars()
    plain, stars = build_psf_image(img, xs, ys, size=16, return_stars=True)
    assert np.array_equal(plain, build_psf_image(img, xs * u.pix, ys * u.pix, size=16))
    masked = np.ma.masked_array(img, mask=np.zeros(img.shape, bool))
    masked.mask[int(round(ys[0])), int(round(xs[0]))] = True  # the first star's peak
    _, held = build_psf_image(masked, xs, ys, size=16, return_stars=True)
    assert held["flags"][0] & F.MASKED and not held["used"][0]
    assert np.all(np.asarray(held["used"])[1:] == np.asarray(stars["used"])[1:])


@pytest.mark.parametrize("x, y, words", [
    (np.arange(5.0), np.arange(4.0), "same length"),
    (np.arange(5.0) * u.arcsec, np.arange(5.0), "x"),
    ([True, False], [1.0, 2.0], "booleans"),
])
def test_build_psf_image_refuses_bad_arguments_in_one_line(x, y, words):
    img, _, _ = _stars()
    with pytest.raises(DataError, match=words) as info:
        build_psf_image(img, x, y, size=16)
    assert "\n" not in str(info.value)
