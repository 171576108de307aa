"""Star, model and residual images (ksbcore.psfqa) on simulated stars whose model is exact."""

import numpy as np
import pytest
from astropy.table import Table

from ksbcore import flags as fl
from ksbcore.epsf import PixelPSFField
from ksbcore.errors import DataError
from ksbcore.exact_method import PixelField
from ksbcore.pixelfield import PixelPSFModel
from ksbcore.psffield import PolynomialPSFField
from ksbcore.psfqa import mean_residuals, psf_stamps, render_effective, render_gaussian

COV = np.array([[1.7, 0.25], [0.25, 1.4]])  # px^2: a well-sampled elliptical Gaussian PSF
FLUX, NOISE = 4000.0, 1.0


def _gaussian(cov, ux, uy):
    inv = np.linalg.inv(cov)
    q = inv[0, 0] * ux**2 + 2 * inv[0, 1] * ux * uy + inv[1, 1] * uy**2
    return np.exp(-q / 2) / (2 * np.pi * np.sqrt(np.linalg.det(cov)))


def _star_image(seed, n_side=7, step=22, noise=NOISE, cov=COV):
    """Gaussian stars (sampled at pixel centres: the effective PSF) at random sub-pixel positions, noise."""
    rng = np.random.default_rng(seed)
    gx, gy = np.meshgrid(np.arange(n_side) * step + 20.0, np.arange(n_side) * step + 20.0)
    x = gx.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    y = gy.ravel() + rng.uniform(-0.5, 0.5, gx.size)
    size = int(n_side * step + 30)
    yy, xx = np.mgrid[:size, :size]
    image = np.zeros((size, size))
    for a, b in zip(x, y):
        sl = np.s_[int(b) - 12:int(b) + 13, int(a) - 12:int(a) + 13]
        image[sl] += FLUX * _gaussian(cov, xx[sl] - a, yy[sl] - b)
    return image + rng.normal(0, noise, image.shape), x, y


def _moment_model(cov, chip_size):
    stars = Table({"x": [10.0, 50.0, 90.0, 30.0], "y": [10.0, 80.0, 40.0, 60.0], "chip": [2, 2, 2, 2],
                   "p11": [cov[0, 0]] * 4, "p12": [cov[0, 1]] * 4, "p22": [cov[1, 1]] * 4})
    return PolynomialPSFField.fit(stars, columns=("p11", "p12", "p22"), order=0, chip_size=chip_size)


def test_render_gaussian_is_the_gaussian_and_its_derivatives():
    dx, dy = np.array([0.3, -0.4]), np.array([-0.2, 0.45])
    cov = np.stack([COV, COV * 1.2])
    g, gx, gy = render_gaussian(cov, dx, dy, half=6)
    offs = np.arange(-6, 7)
    for k in range(2):
        np.testing.assert_allclose(g[k], _gaussian(cov[k], offs[None, :] - dx[k], offs[:, None] - dy[k]), rtol=1e-12)
    h = 1e-6
    gp, _, _ = render_gaussian(cov, dx + h, dy, half=6)
    np.testing.assert_allclose(gx, (gp - g) / h, atol=1e-6)
    gp, _, _ = render_gaussian(cov, dx, dy + h, half=6)
    np.testing.assert_allclose(gy, (gp - g) / h, atol=1e-6)


def test_render_effective_interpolates_a_band_limited_psf_exactly():
    """Fine samples of a Gaussian (band-limited to machine precision at N = 4): the
    interpolated pixel values at any sub-pixel phase are N^2 times the Gaussian there."""
    N, M = 4, 96
    u = (np.arange(M) - M // 2) / N
    fine = _gaussian(COV, u[None, :], u[:, None])
    fine /= fine.sum()
    dx, dy = np.array([0.0, 0.37, -0.21]), np.array([0.0, -0.44, 0.13])
    model, d_dx, d_dy = render_effective(fine, N, dx, dy, half=5)
    offs = np.arange(-5, 6)
    for k in range(3):
        truth = _gaussian(COV, offs[None, :] - dx[k], offs[:, None] - dy[k]) * N**2 / _gaussian(
            COV, u[None, :], u[:, None]).sum()
        np.testing.assert_allclose(model[k], truth, atol=1e-12)
    g, gx, gy = render_gaussian(np.stack([COV] * 3), dx, dy, half=5)
    np.testing.assert_allclose(d_dx, gx, atol=1e-10)
    np.testing.assert_allclose(d_dy, gy, atol=1e-10)
    # one PSF per source gives the same as one shared
    each, _, _ = render_effective(np.stack([fine] * 3), N, dx, dy, half=5)
    np.testing.assert_allclose(each, model, atol=1e-14)


def test_exact_moment_model_leaves_residuals_at_the_noise():
    image, x, y = _star_image(1)
    model = _moment_model(COV, image.shape[1])
    table = psf_stamps(model, image, 2, x + 0.3, y - 0.2, variance=NOISE**2)  # starting positions off by 0.36 px
    assert np.all(table["flags"] == 0)
    chi2 = np.asarray(table["chi2"])
    assert 0.9 < np.median(chi2) < 1.1 and chi2.max() < 1.5
    np.testing.assert_allclose(table["x"], x, atol=0.01)
    np.testing.assert_allclose(table["y"], y, atol=0.01)
    np.testing.assert_allclose(table["flux"], FLUX, rtol=0.01)
    np.testing.assert_allclose(np.asarray(table["star"]) - np.asarray(table["model"]), table["residual"])
    assert "elliptical Gaussian" in table.meta["model"]
    # the mean normalised residual is the noise averaged down: ~ NOISE / FLUX / sqrt(n) per pixel
    stars = Table({"chip": np.full(x.size, 2), "x": x, "y": y})
    chip = mean_residuals(model, {2: image}, stars, variances={2: NOISE**2})
    assert chip["n"][0] == x.size
    assert chip["rms"][0] < 2 * NOISE / FLUX / np.sqrt(x.size)


def test_wrong_moment_model_shows_in_the_residuals():
    image, x, y = _star_image(2)
    model = _moment_model(COV * 1.1, image.shape[1])  # 5% too wide
    chi2 = np.asarray(psf_stamps(model, image, 2, x, y, variance=NOISE**2)["chi2"])
    assert np.median(chi2) > 3
    stars = Table({"chip": np.full(x.size, 2), "x": x, "y": y})
    assert mean_residuals(model, {2: image}, stars)["rms"][0] > 10 * NOISE / FLUX / np.sqrt(x.size)


def test_camera_distortion_is_put_back_into_a_moment_model():
    phi = np.array([[0.02, 0.01], [0.01, -0.015]])
    observed = COV + phi @ COV + COV @ phi.T
    image, x, y = _star_image(3, cov=observed)
    model = _moment_model(COV, image.shape[1])  # the camera-free PSF, as the pipeline fits it
    with_phi = np.asarray(psf_stamps(model, image, 2, x, y, variance=NOISE**2, phi=phi)["chi2"])
    without = np.asarray(psf_stamps(model, image, 2, x, y, variance=NOISE**2)["chi2"])
    assert 0.9 < np.median(with_phi) < 1.1
    assert np.median(without) > np.median(with_phi) + 0.2


@pytest.fixture(scope="module")
def pixel_model():
    image, x, y = _star_image(4)
    field = PixelPSFField.fit(image, x, y, oversampling=2, size=12, band_limit=1.0, variance=NOISE**2)
    return PixelField(PixelPSFModel({2: field}), 2.0, "none")


def test_pixel_model_leaves_held_out_stars_at_the_noise(pixel_model):
    image, x, y = _star_image(5)  # new stars, the same PSF
    table = psf_stamps(pixel_model, image, 2, x - 0.2, y + 0.25, variance=NOISE**2)
    assert np.all(table["flags"] == 0)
    chi2 = np.asarray(table["chi2"])
    # the model's own noise (49 stars, 12^2 px) adds a few per cent to a held-out star's chi2
    assert 0.9 < np.median(chi2) < 1.15
    np.testing.assert_allclose(table["flux"], FLUX, rtol=0.02)
    assert np.median(np.hypot(table["x"] - x, table["y"] - y)) < 0.02
    assert "effective PSF" in table.meta["model"]


def test_stars_it_cannot_render_are_flagged(pixel_model):
    image, x, y = _star_image(6)
    xs = np.array([x[0], 2.0, np.nan])
    ys = np.array([y[0], y[3], 50.0])
    table = psf_stamps(pixel_model, image, 2, xs, ys)
    assert table["flags"][0] == 0
    assert table["flags"][1] & fl.EDGE
    assert table["flags"][2] & fl.NONFINITE and np.isnan(table["flux"][2])
    other = psf_stamps(pixel_model, image, 3, x[:2], y[:2])  # no model on chip 3
    assert np.all(np.asarray(other["flags"]) & fl.PSF_INVALID) and np.all(np.isnan(other["flux"]))
    assert np.isnan(np.asarray(other["chi2"])).all()
    with pytest.raises(DataError, match="one length"):
        psf_stamps(pixel_model, image, 2, x[:3], y[:2])
    with pytest.raises(DataError, match="no image of that chip"):
        mean_residuals(pixel_model, {2: image}, Table({"chip": [3], "x": [1.0], "y": [1.0]}))
