"""Shared fixtures: a seeded rng and a tiny analytic WFPC2-like data set.

The data set (session-scoped, written once per test session) is built from
closed forms only (no ksbcore code but :mod:`ksbcore.io` for the files):
Gaussian stars whose PSF covariance ``P(x, y)`` is known everywhere, and
elliptical Gaussian galaxies in 8-angle rings, sheared by a known shear per
chip and convolved with that PSF (covariances add).  It has no camera
distortion, so pipeline tests run it with ``Params(distortion="none")``.
"""

import numpy as np
import pytest
from astropy.table import Table

from ksbcore.io import write_chip_images, write_manifest, write_table

CHIPS = (2, 3, 4)
CHIP_SIZE = 800
NOISE = 1.0  # counts per pixel, rms
STAR_FLUX = 2.0e4  # counts
GALAXY_FLUX = 1.5e4  # counts
PSF_G = 1.2  # px, PSF radius (P = g^2 [[1 + e1, e2], [e2, 1 - e1]])
PSF_E_EDGE = 0.06  # tangential PSF ellipticity at r = 400 px
SATURATION = 8000.0  # counts; a star of STAR_FLUX peaks at ~2200
#: Input shear per chip (gamma1, gamma2) of the fixture's one pointing.
SHEAR = {2: (0.04, 0.0), 3: (0.0, -0.03), 4: (0.025, 0.02)}
#: Focus label -> multiplier of the PSF ellipticity, for the model_psf fields.
MODEL_FOCUS = {-1.5: 1.0, 2.0: 0.8, -5.0: 1.3}


def psf_covariance(x, y, amplitude=PSF_E_EDGE):
    """Fixture PSF covariance at chip pixels: tangential ellipticity growing
    as r^2 about the chip centre, ``e^p = -amplitude (r/400)^2 ehat_radial``."""
    dx, dy = np.asarray(x, float) - 399.5, np.asarray(y, float) - 399.5
    r2 = dx**2 + dy**2
    with np.errstate(invalid="ignore", divide="ignore"):
        c2 = np.where(r2 > 0, (dx**2 - dy**2) / np.where(r2 > 0, r2, 1), 0.0)
        s2 = np.where(r2 > 0, 2 * dx * dy / np.where(r2 > 0, r2, 1), 0.0)
    amp = -amplitude * r2 / 400.0**2
    e1, e2 = amp * c2, amp * s2
    P = np.empty(np.shape(x) + (2, 2))
    P[..., 0, 0] = PSF_G**2 * (1 + e1)
    P[..., 1, 1] = PSF_G**2 * (1 - e1)
    P[..., 0, 1] = P[..., 1, 0] = PSF_G**2 * e2
    return P


def render(shape, x, y, cov, flux, half=15):
    """Sum of Gaussians of covariance ``cov`` (N, 2, 2) and ``flux`` at (x, y),
    sampled at pixel centres, on a zero image of ``shape`` (rows, cols)."""
    image = np.zeros(shape)
    x, y = np.asarray(x, float), np.asarray(y, float)
    off = np.arange(-half, half + 1)
    ix = np.rint(x)[:, None, None].astype(int) + off[None, None, :]
    iy = np.rint(y)[:, None, None].astype(int) + off[None, :, None]
    ix, iy = np.broadcast_arrays(ix, iy)
    dx, dy = ix - x[:, None, None], iy - y[:, None, None]
    inv = np.linalg.inv(cov)
    quad = inv[:, 0, 0, None, None] * dx**2 + 2 * inv[:, 0, 1, None, None] * dx * dy + inv[:, 1, 1, None, None] * dy**2
    norm = np.asarray(flux, float) / (2 * np.pi * np.sqrt(np.linalg.det(cov)))
    values = norm[:, None, None] * np.exp(-0.5 * quad)
    inside = (ix >= 0) & (ix < shape[1]) & (iy >= 0) & (iy < shape[0])
    np.add.at(image, (iy[inside], ix[inside]), values[inside])
    return image


def _star_positions(rng, n_side, jitter):
    axis = np.linspace(70, 730, n_side)
    xx, yy = np.meshgrid(axis, axis)
    return (xx.ravel() + rng.uniform(-jitter, jitter, xx.size),
            yy.ravel() + rng.uniform(-jitter, jitter, xx.size))


def _star_field(rng, path, n_side, extras=True, amplitude=PSF_E_EDGE, noise=NOISE):
    images, rows = {}, []
    for chip in CHIPS:
        x, y = _star_positions(rng, n_side, 20.0)
        flux = np.full(x.size, STAR_FLUX)
        kind = ["star"] * x.size
        if extras:  # a close pair, a faint and a saturated star, which the selection must reject
            x = np.append(x, [400.0, 403.0, 250.0, 600.0])
            y = np.append(y, [560.0, 561.0, 250.0, 180.0])
            flux = np.append(flux, [STAR_FLUX, STAR_FLUX, 30.0, 10 * STAR_FLUX])
            kind += ["pair", "pair", "faint", "saturated"]
        P = psf_covariance(x, y, amplitude)
        image = render((CHIP_SIZE, CHIP_SIZE), x, y, P, flux)
        image = image + rng.normal(0, noise, image.shape) if noise else image
        images[chip] = np.minimum(image, SATURATION)
        for k in range(x.size):
            rows.append((x[k], y[k], chip, -2.5 * np.log10(flux[k]) + 25, kind[k]))
    write_chip_images(path / "image.fits", images, header={"ORIGIN": "ksbcore tests"})
    cat = Table(rows=rows, names=("x", "y", "chip", "mag", "kind"))
    write_table(cat, path / "catalogue.ecsv")


def _galaxy_field(rng, path):
    """Galaxies in rings of 8 position angles (0, 22.5, ..., 157.5 deg), so that
    intrinsic ellipticities cancel in each ring's mean."""
    images, rows, truth = {}, [], []
    angles = np.arange(8) * np.pi / 8
    sizes = (1.6, 2.4)  # intrinsic radius d, px
    moduli = (0.2, 0.45)
    for chip in CHIPS:
        g1, g2 = SHEAR[chip]
        d, e, a = (v.ravel() for v in np.meshgrid(sizes, moduli, angles, indexing="ij"))
        n_rings = 3
        d, e, a = np.tile(d, n_rings), np.tile(e, n_rings), np.tile(a, n_rings)
        n = d.size
        # positions on a jittered grid
        side = int(np.ceil(np.sqrt(n)))
        axis = np.linspace(90, 710, side)
        xx, yy = np.meshgrid(axis, axis)
        pick = rng.permutation(side * side)[:n]
        x = xx.ravel()[pick] + rng.uniform(-5, 5, n)
        y = yy.ravel()[pick] + rng.uniform(-5, 5, n)
        e1, e2 = e * np.cos(2 * a), e * np.sin(2 * a)
        Sigma = d[:, None, None] ** 2 * np.stack([np.stack([1 + e1, e2], -1), np.stack([e2, 1 - e1], -1)], -2)
        L = np.array([[1 + g1, g2], [g2, 1 - g1]])
        Sigma = L @ Sigma @ L.T
        observed = Sigma + psf_covariance(x, y)
        image = render((CHIP_SIZE, CHIP_SIZE), x, y, observed, np.full(n, GALAXY_FLUX), half=20)
        images[chip] = image + rng.normal(0, NOISE, image.shape)
        dprime = np.sqrt(0.5 * (observed[:, 0, 0] + observed[:, 1, 1]))
        area = np.pi * (1.5 * dprime) ** 2  # -> omega = max(2, 1.5 d')
        for k in range(n):
            rows.append((x[k], y[k], chip, area[k], 23.0, k))
        truth.append(("01", chip, g1, g2))
    write_chip_images(path / "image.fits", images, header={"ORIGIN": "ksbcore tests"})
    write_table(Table(rows=rows, names=("x", "y", "chip", "area", "mag", "id")), path / "catalogue.ecsv")
    return Table(rows=truth, names=("pointing", "chip", "gamma1_true", "gamma2_true"))


@pytest.fixture
def rng():
    return np.random.default_rng(20000)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory):
    """Directory of a tiny analytic data set: star fields "M4" and "NGC6572",
    three "model_psf" fields (focus -1.5, +2.0, -5.0 um), one galaxy pointing
    "01" on chips 2-4, and the truth table of :data:`SHEAR`."""
    root = tmp_path_factory.mktemp("tiny_dataset")
    rng = np.random.default_rng(1234)
    fields = []
    for name, n_side in (("M4", 7), ("NGC6572", 6)):
        sub = root / name.lower()
        _star_field(rng, sub, n_side)
        fields.append({"name": name, "kind": "stars", "image": f"{sub.name}/image.fits",
                       "catalogue": f"{sub.name}/catalogue.ecsv", "focus_um": -1.5,
                       "saturation_dn": SATURATION})
    for focus, factor in MODEL_FOCUS.items():
        sub = root / f"model_{focus:+.1f}"
        _star_field(rng, sub, 5, extras=False, amplitude=PSF_E_EDGE * factor, noise=0.0)
        fields.append({"name": f"model PSF {focus:+.1f}", "kind": "model_psf", "image": f"{sub.name}/image.fits",
                       "catalogue": f"{sub.name}/catalogue.ecsv", "focus_um": focus})
    sub = root / "p01"
    truth = _galaxy_field(rng, sub)
    fields.append({"name": "p01", "kind": "galaxies", "pointing": "01", "image": "p01/image.fits",
                   "catalogue": "p01/catalogue.ecsv"})
    write_table(truth, root / "truth" / "shear_truth.ecsv")
    write_manifest(root, {"name": "tiny analytic test set", "simulated": True,
                          "description": "Gaussian stars and galaxies from closed forms (tests/conftest.py)",
                          "truth": "truth/shear_truth.ecsv", "fields": fields})
    return root


# --- browser tests: Debian's chromium, the app served on the tiny data set -----------------------

@pytest.fixture(scope="session")
def browser_type_launch_args(browser_type_launch_args):
    """pytest-playwright's launch arguments with Debian's chromium (no browser downloads here)."""
    from dashboard.testing import CHROMIUM, CHROMIUM_ARGS  # deferred: only browser tests need the dashboard

    return {**browser_type_launch_args, "executable_path": CHROMIUM, "args": CHROMIUM_ARGS}


@pytest.fixture(scope="module")
def app_url(tiny_dataset, tmp_path_factory):
    """The dashboard served on the tiny data set, one server per test module."""
    from dashboard.testing import serve  # deferred: only browser tests need the dashboard

    with serve(tiny_dataset, log=tmp_path_factory.mktemp("serve") / "panel.log") as (url, _):
        yield url
