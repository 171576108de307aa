"""Effective PSF from stars at random sub-pixel positions (ksbcore.epsf) against closed forms.

A Gaussian PSF integrated over the square pixel has the closed form
``P(u, v) = prod [Phi((u + 1/2)/sigma) - Phi((u - 1/2)/sigma)]`` (axis-aligned
elliptical); the GalSim WFPC2 optical PSF's effective PSF is drawn directly on
the fine grid (optics x pixel, no second pixel), with the 3x3 charge diffusion
applied at whole-pixel offsets.  The built PSF must match them, star positions
and fluxes must be recovered, and every star it cannot use is flagged.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose
from scipy.special import erf

from ksbcore import build_psf_image
from ksbcore import flags as fl
from ksbcore.epsf import PixelPSFField, _weighted_centroid
from ksbcore.errors import DataError, FitError

N = 4
SPACING = 30  # px between stars: isolated at the stamp size used


def _pixel_gaussian(u, v, sx, sy, cx=0.0, cy=0.0):
    """Gaussian (sigma sx, sy) integrated over the unit pixel centred at (u, v)."""
    def axis(t, c, s):
        return 0.5 * (erf((t - c + 0.5) / (np.sqrt(2) * s)) - erf((t - c - 0.5) / (np.sqrt(2) * s)))
    return axis(u, cx, sx) * axis(v, cy, sy)


def _star_field(n_side, rng, render):
    """Stars on a coarse grid, each at a random sub-pixel position; ``render(xx, yy, x, y)``."""
    g = np.arange(n_side) * SPACING + SPACING
    gx, gy = np.meshgrid(g, g)
    x = gx.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    y = gy.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    flux = rng.uniform(2e3, 2e4, x.size)
    side = (n_side + 1) * SPACING
    yy, xx = np.mgrid[:side, :side].astype(float)
    image = np.zeros((side, side))
    for a, b, f in zip(x, y, flux):
        image += f * render(xx, yy, a, b)
    return image, x, y, flux


def _fine_grid(size):
    u = (np.arange(N * size) - N * size // 2) / N
    return np.meshgrid(u, u)


SX, SY = 0.9, 1.25


@pytest.fixture(scope="module")
def gaussian_field():
    rng = np.random.default_rng(11)
    return _star_field(7, rng, lambda xx, yy, a, b: _pixel_gaussian(xx, yy, SX, SY, a, b))


def test_gaussian_psf_is_recovered_from_random_phases(gaussian_field):
    """49 noiseless stars at random phases, starting 0.2 px off: the built PSF is the
    pixel-integrated Gaussian at 1/4 px to 1e-6 of its peak; positions to 1e-5 px,
    fluxes to 1e-6 (the Gaussian's weighted centroid is its centre)."""
    image, x, y, flux = gaussian_field
    rng = np.random.default_rng(2)
    psf, stars = build_psf_image(image, x + rng.uniform(-0.2, 0.2, x.size), y + rng.uniform(-0.2, 0.2, x.size),
                                 size=20, return_stars=True)
    U, V = _fine_grid(20)
    true = _pixel_gaussian(U, V, SX, SY)
    true /= true.sum()
    assert psf.shape == (80, 80)
    assert_allclose(psf.sum(), 1.0, rtol=1e-12)
    assert np.abs(psf - true).max() < 1e-6 * true.max()
    assert_allclose(stars["x"], x, atol=1e-5)
    assert_allclose(stars["y"], y, atol=1e-5)
    assert_allclose(stars["flux"], flux, rtol=1e-6)
    assert np.all(stars["used"]) and not np.any(stars["flags"])


def test_noise_puts_only_noise_into_the_psf(gaussian_field):
    """Pixel noise (stars at S/N ~ 60-600): the error of the built PSF is the
    noise alone -- its rms over the core matches half the rms difference of two
    independent realisations (no bias), and the reduced chi^2 of the stars is
    ~1 (the variance is used)."""
    image, x, y, _ = gaussian_field
    sigma = 2.0
    U, V = _fine_grid(20)
    true = _pixel_gaussian(U, V, SX, SY)
    true /= true.sum()
    builds = []
    for seed in (5, 6):
        noisy = image + np.random.default_rng(seed).normal(0, sigma, image.shape)
        psf, stars = build_psf_image(noisy, x, y, size=20, variance=sigma**2, return_stars=True)
        builds.append(psf)
        assert 0.85 < np.median(stars["chi2"][stars["used"]]) < 1.15
    core = np.hypot(U, V) < 3
    err = np.sqrt(np.mean((builds[0] - true)[core] ** 2))
    noise = np.sqrt(np.mean((builds[0] - builds[1])[core] ** 2)) / np.sqrt(2)
    assert 0.75 < err / noise < 1.33, (err, noise)
    assert err < 0.02 * true.max()  # and it is small


def test_wfpc2_optical_psf_with_charge_diffusion():
    """The GalSim WFPC2 optical PSF (WF3 corner, -1.5 um focus) with the WF pixel and
    charge diffusion, 36 stars at random phases: the built PSF matches the true
    effective PSF to 2e-3 of its peak (what is left is the light beyond the
    24-px stamp), and its weighted centroid is on the array centre."""
    galsim = pytest.importorskip("galsim")
    from ksbcore.simulate.optics import CHARGE_DIFFUSION_KERNEL, charge_diffusion, wfpc2_psf

    optics = wfpc2_psf(3, 700.0, 700.0, focus_um=-1.5)
    rng = np.random.default_rng(4)
    n_side, size = 6, 24
    g = np.arange(n_side) * SPACING + SPACING
    gx, gy = np.meshgrid(g, g)
    x = gx.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    y = gy.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    side = (n_side + 1) * SPACING
    big = galsim.ImageD(side, side, scale=1.0)
    big.setOrigin(0, 0)
    for a, b in zip(x, y):
        stamp = optics.withFlux(rng.uniform(5e3, 5e4)).drawImage(nx=SPACING, ny=SPACING, scale=1.0,
                                                                 center=galsim.PositionD(a, b))
        big[stamp.bounds & big.bounds] += stamp[stamp.bounds & big.bounds]
    image = charge_diffusion(big.array)
    psf = build_psf_image(image, x, y, size=size)
    M = N * size
    fine = galsim.ImageD(M, M, scale=1.0 / N)
    galsim.Convolve(optics, galsim.Pixel(1.0)).drawImage(image=fine, method="no_pixel",
                                                         center=galsim.PositionD(M // 2 + 1, M // 2 + 1))
    true = sum(CHARGE_DIFFUSION_KERNEL[dy, dx] * np.roll(fine.array, (N * (dy - 1), N * (dx - 1)), (0, 1))
               for dy in range(3) for dx in range(3))
    true = PixelPSFField(true[None], 0, N, size, (10, 10)).evaluate([4.5], [4.5])[0]  # same centre
    assert np.abs(psf - true).max() < 2e-3 * true.max()
    assert_allclose(_weighted_centroid(psf[None], N)[0], 0.0, atol=1e-6)


def test_bad_stars_are_flagged_and_left_out(gaussian_field):
    image, x, y, _ = gaussian_field
    image = image + np.random.default_rng(8).normal(0, 2.0, image.shape)
    mask = np.zeros(image.shape, bool)
    bx, by = np.rint(x).astype(int), np.rint(y).astype(int)
    mask[by[0] + 3, bx[0] - 2] = True
    image[by[1] - 4, bx[1] + 1] = np.nan
    image[by[2] + 1, bx[2]] += 3000.0  # a cosmic ray on a star
    xs = np.r_[x, 4.0, np.nan, 1e4]
    ys = np.r_[y, 100.0, 50.0, 3.0]
    _, stars = build_psf_image(image, xs, ys, size=20, mask=mask, variance=4.0, return_stars=True)
    got = list(stars["flags"])
    assert got[0] == fl.MASKED and got[1] == fl.NONFINITE and got[2] == fl.STAR_REJECTED
    assert got[-3:] == [fl.EDGE, fl.OFF_IMAGE, fl.OFF_IMAGE]
    assert not any(stars["used"][:3]) and all(stars["used"][3:-3])
    assert np.all(np.isnan(stars["x"][[0, 1, -3, -2, -1]])) and np.isfinite(stars["x"][2])
    assert len(stars) == len(xs)


def test_too_few_stars_and_bad_arguments(gaussian_field):
    image, x, y, _ = gaussian_field
    with pytest.raises(FitError, match="needs at least 32"):
        build_psf_image(image, x[:31], y[:31], size=20)
    with pytest.raises(DataError, match="oversampling"):
        build_psf_image(image, x, y, oversampling=0)
    with pytest.raises(DataError, match="band_limit"):
        build_psf_image(image, x, y, size=20, band_limit=3.0)
    with pytest.raises(DataError, match="same length"):
        build_psf_image(image, x, y[:-1])
