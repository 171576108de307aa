"""The pixel PSF field across a chip (ksbcore.pixelfield) against a closed form.

The PSF is the mixture ``(1 - a) G_1 + a G_2`` of two pixel-integrated
elliptical Gaussians with ``a = x / W`` linear across the image, so its pixel
values are exactly linear in position: an order-1 field is exact, order 0 is
not, and cross-validation must tell them apart.
"""

import numpy as np
import pytest
from numpy.testing import assert_allclose

from ksbcore import flags as fl
from ksbcore.errors import FitError
from ksbcore.pixelfield import PixelPSFModel, cross_validate, max_order, select_pixel_order
from ksbcore.epsf import PixelPSFField

from test_epsf import _pixel_gaussian

SPACING = 24
G1, G2 = (0.9, 1.1), (1.4, 0.85)


def _mixture(xx, yy, a, b, width, linear=True):
    w = a / width if linear else 0.4
    return (1 - w) * _pixel_gaussian(xx, yy, *G1, a, b) + w * _pixel_gaussian(xx, yy, *G2, a, b)


def _field(n_side, seed, sigma=0.0, linear=True, flux=(5e3, 3e4), gain=None):
    """Stars of the mixture PSF (linear across the image, or constant), fluxes uniform in
    ``flux`` (log-uniform when it spans more than a decade); pixel noise ``sigma`` and, with
    ``gain``, the stars' photon noise (Poisson in electrons)."""
    rng = np.random.default_rng(seed)
    g = np.arange(n_side) * SPACING + SPACING
    gx, gy = np.meshgrid(g, g)
    x = gx.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    y = gy.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    side = (n_side + 1) * SPACING
    yy, xx = np.mgrid[:side, :side].astype(float)
    image = np.zeros((side, side))
    fluxes = rng.uniform(*flux, x.size) if flux[1] < 10 * flux[0] else np.exp(rng.uniform(*np.log(flux), x.size))
    for a, b, f in zip(x, y, fluxes):
        image += f * _mixture(xx, yy, a, b, side, linear)
    if gain is not None:
        image = rng.poisson(np.maximum(image, 0) * gain) / gain
    return image + rng.normal(0, sigma, image.shape) if sigma else image, x, y, side


def _true(x, y, side, N, size):
    u = (np.arange(N * size) - N * size // 2) / N
    U, V = np.meshgrid(u, u)
    w = x / side
    p = (1 - w) * _pixel_gaussian(U, V, *G1) + w * _pixel_gaussian(U, V, *G2)
    return p / p.sum()


def test_linear_field_is_exact_at_order_one():
    """49 noiseless stars, oversampling 2: an order-1 field reproduces the PSF at
    new positions to 2e-5 of its peak (the mixture's centroid moves with a:
    recentring is exact only to the Gaussian tails' band limit); order 0 misses
    by percent; the table form gives the same images."""
    image, x, y, side = _field(7, 1)
    N, size = 2, 16
    fit = {o: PixelPSFField.fit(image, x, y, order=o, oversampling=N, size=size, band_limit=0.75) for o in (0, 1)}
    at = np.array([[30.0, 100.0], [150.0, 40.0], [90.0, 170.0]])
    for (px, py) in at:
        true = _true(px, py, side, N, size)
        good = fit[1].evaluate([px], [py])[0]
        poor = fit[0].evaluate([px], [py])[0]
        assert np.abs(good - true).max() < 2e-5 * true.max()
        assert np.abs(poor - true).max() > 1e-2 * true.max()
    back = PixelPSFField.from_table(fit[1].to_table())
    assert_allclose(back.evaluate(at[:, 0], at[:, 1]), fit[1].evaluate(at[:, 0], at[:, 1]), atol=1e-15)
    assert_allclose(fit[1].stars["x"], x, atol=1e-4)
    res = fit[1].residual_images([0, 1])
    assert res.shape == (2, size, size) and np.abs(res).max() < 1e-4 * image.max()


def test_cross_validation_picks_the_order_the_stars_support():
    """With pixel noise, the held-out chi^2 at order 1 is what the noise alone
    gives, ``1 + p/n`` (p <= N^2 T = 12 unknowns per frequency from n = 36
    training stars: the PSF's own noise), and clearly above at order 0; order 2
    needs more stars than there are (skipped, NaN); the order chosen is 1."""
    image, x, y, _ = _field(7, 2, sigma=3.0)
    options = dict(oversampling=2, size=16, band_limit=0.75, variance=9.0)
    assert max_order(x.size * 3 / 4, 2) == 1
    best, scores = select_pixel_order(image, x, y, orders=(0, 1, 2), k=4, **options)
    s = dict(zip(scores["order"], scores["score"]))
    assert best == 1, scores
    assert 1.0 < s[1] < 1 + 12 / 36 + 0.2 and s[0] > s[1] + 5 * scores["score_err"][1]
    assert np.isnan(s[2])
    cv = cross_validate(image, x, y, 1, k=4, **options)
    assert np.all(np.isfinite(cv["chi2_heldout"])) and set(cv["fold"]) == {0, 1, 2, 3}
    with pytest.raises(FitError, match="carry none"):
        select_pixel_order(image, x[:9], y[:9], orders=(0, 1), k=4, **options)


def test_model_of_several_chips_keeps_every_star():
    from astropy.table import Table

    image, x, y, _ = _field(6, 3, sigma=2.0)
    stars = Table({"chip": np.r_[np.full(x.size, 2), [3]], "x": np.r_[x, 10.0], "y": np.r_[y, 10.0],
                   "flags": np.r_[np.zeros(x.size, int), [0]]})
    stars["flags"][4] = fl.STAR_REJECTED  # rejected upstream: kept, not used
    with pytest.raises(Exception, match="no image of that chip"):
        PixelPSFModel.fit({2: image}, stars, order=0, oversampling=2, size=16, band_limit=0.75)
    model = PixelPSFModel.fit({2: image}, stars[:-1], order=0, oversampling=2, size=16, band_limit=0.75,
                              variances={2: 4.0})
    assert len(model.stars) == x.size and model.stars["flags"][4] == fl.STAR_REJECTED
    assert not model.stars["used"][4] and model.stars["used"].sum() >= x.size - 3
    images, flags = model.evaluate([2, 3], [50.0, 50.0], [60.0, 60.0])
    assert list(flags) == [0, fl.PSF_INVALID] and np.isnan(images[1]).all()
    back = PixelPSFModel.from_table(model.to_table())
    assert_allclose(back.evaluate([2], [50.0], [60.0])[0], images[:1], atol=1e-15)


def test_cross_validation_picks_order_zero_for_a_constant_psf():
    """The same stars and noise with a PSF that does not vary: order 1 only adds
    the noise of its extra unknowns (held-out chi^2 ~ 1 + 12/36 against 1 + 4/36),
    so order 0 is chosen."""
    image, x, y, _ = _field(7, 2, sigma=3.0, linear=False)
    options = dict(oversampling=2, size=16, band_limit=0.75, variance=9.0)
    best, scores = select_pixel_order(image, x, y, orders=(0, 1), k=4, **options)
    s = dict(zip(scores["order"], scores["score"]))
    assert best == 0, scores
    assert 1.0 < s[0] < 1 + 4 / 36 + 0.2 and s[0] < s[1]


def test_outlier_rejection_leaves_the_positions_fitted():
    """Cosmic rays on three stars: they are rejected, and the rejection rounds do
    not use up the position steps (they did: every pass a rejection round, the
    stars stayed at their starting centroids and the in-sample chi^2 was twice the
    held-out one on the M4 stars).  The fitted positions are the true ones to the
    noise (the mixture is symmetric: its weighted centroid is its centre), and each
    star's held-out chi^2 is no better than its in-sample one."""
    image, x, y, _ = _field(7, 4, sigma=3.0)
    for k in (3, 17, 30):
        image[int(round(y[k])) + 2, int(round(x[k])) - 1] += 4000.0
    options = dict(oversampling=2, size=16, band_limit=0.75, variance=9.0)
    start_x = x + np.random.default_rng(5).normal(0, 0.2, x.size)
    start_y = y + np.random.default_rng(6).normal(0, 0.2, x.size)
    fit = PixelPSFField.fit(image, start_x, start_y, order=1, **options)
    stars = fit.stars
    assert all(stars["flags"][[3, 17, 30]] == fl.STAR_REJECTED)
    used = np.asarray(stars["used"])
    assert used.sum() >= x.size - 5
    err = np.hypot(stars["x"] - x, stars["y"] - y)[used]
    assert np.sqrt(np.mean(err**2)) < 0.004 and err.max() < 0.015
    cv = cross_validate(image, start_x, start_y, 1, k=4, **options)
    ok = np.isfinite(cv["chi2_heldout"])
    assert np.median(cv["chi2_heldout"][ok] / cv["chi2"][ok]) > 1.0


def test_the_stars_photon_noise_weights_them():
    """Stars of 2e3-1e6 e- on a sky of 3 e- rms: without ``gain`` a bright star's
    chi^2 is its photon noise (grows with flux: the brightest are rejected as
    outliers); with ``gain`` a star's reduced chi^2 no longer grows with its flux and none
    is rejected.  (It is below 1 where photon noise dominates a star's core: the weight is
    uniform over a stamp, and the star's flux and position take up more than their share of
    the noise of its brightest pixels.)"""
    image, x, y, _ = _field(7, 7, sigma=3.0, linear=False, flux=(2e3, 1e6), gain=1.0)
    options = dict(order=0, oversampling=2, size=16, band_limit=0.75, variance=9.0)
    plain = PixelPSFField.fit(image, x, y, **options).stars
    weighted = PixelPSFField.fit(image, x, y, gain=1.0, **options).stars
    bright = np.argsort(-np.asarray(weighted["flux"]))[:10]
    assert np.median(plain["chi2"][bright]) > 5.0
    assert not plain["used"][bright].all()
    assert weighted["used"].all()
    # in-sample, a bright star's chi^2 is 1 - h: its leverage h on the PSF, ~N^2 / 10 for
    # the ten stars that carry most of the light; it no longer grows with the flux
    faint = np.argsort(np.asarray(weighted["flux"]))[:10]
    assert 0.5 < np.median(weighted["chi2"][bright]) < 1.1
    assert 0.5 < np.median(weighted["chi2"][bright]) / np.median(weighted["chi2"][faint]) < 1.5
    with pytest.raises(Exception, match="give variance too"):
        PixelPSFField.fit(image, x, y, order=0, oversampling=2, size=16, band_limit=0.75, gain=1.0)
    with pytest.raises(Exception, match="positive number"):
        PixelPSFField.fit(image, x, y, gain=-1.0, **options)
