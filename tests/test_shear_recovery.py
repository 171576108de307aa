"""The whole chain on GalSim images with a known input shear (noiseless).

GalSim exponential discs (not Gaussians: the fourth-order corrections meet a
profile with no closed form) in a ring of 8 orientations (|e| = 0.3), each
drawn at the four half-pixel phases (which cancel the aliasing of pixel
sums), sheared by +-gamma, convolved with an elliptical PSF and the pixel.
Stars of the same PSF on a 4 x 4 grid of sub-pixel phases give the PSF.  The
chain is the public one: ``measure_moments`` -> ``psf_moments`` ->
``correct`` -> ``shear``, with omega = max(2, r_half') as in
``validation/shear_recovery.py`` (which runs the full grid of sizes, profiles
and PSFs; this is its small, fast cut).

With an elliptical Gaussian PSF the improved chain is exact but for the
terms of second order in the PSF anisotropy and the shear that its
first-order anisotropic correction drops: the bounds are those of the
analytic ring of ``tests/test_correct.py`` (|m| < 1e-3, |c| < 5e-5, leakage
|alpha| < 1e-3).  With the WFPC2 optical PSF (not Gaussian), the exact method
of :mod:`ksbcore.deconvolve` must meet the project's goals for large
galaxies (|m| <= 1%, |c| <= 1e-3, |alpha| <= 0.01), with a margin.
"""

import numpy as np
import pytest

galsim = pytest.importorskip("galsim")

from ksbcore import correct, measure_moments, psf_moments, shear  # noqa: E402
from ksbcore.psf import PSF_COLUMNS  # noqa: E402

STAMP = 48
PAD = 8
PHASES = ((0.0, 0.0), (0.5, 0.0), (0.0, 0.5), (0.5, 0.5))
OMEGA_STAR = 2.0


def _mosaic(profiles, offsets):
    """Draw each profile (with the pixel) in its own stamp of one image; the
    0-based pixel position of each profile's centre."""
    n = len(profiles)
    # a border, so that the exact method's kernel stamps (STAMP wide) stay on the image
    image = galsim.ImageD(STAMP * n + 2 * PAD, STAMP + 2 * PAD, scale=1.0)
    image.setOrigin(0, 0)
    x = PAD + np.arange(n) * STAMP + STAMP // 2 + np.asarray(offsets)[:, 0]
    y = PAD + np.full(n, STAMP // 2, float) + np.asarray(offsets)[:, 1]
    for k, profile in enumerate(profiles):
        bounds = galsim.BoundsI(PAD + k * STAMP, PAD + (k + 1) * STAMP - 1, PAD, PAD + STAMP - 1)
        profile.drawImage(image=image[bounds], center=galsim.PositionD(x[k], y[k]))
    return image.array, x, y


def _psf_table(psf, n, method):
    """Mean PSF moments of 16 stars at a 4 x 4 grid of sub-pixel phases,
    repeated for ``n`` galaxies."""
    from astropy.table import Table

    phases = [(a / 4, b / 4) for a in range(4) for b in range(4)]
    image, x, y = _mosaic([psf] * len(phases), phases)
    stars = psf_moments(measure_moments(image, x, y, OMEGA_STAR), method=method)
    assert not np.any(stars["flags"])
    return Table({c: np.full(n, float(np.mean(stars[c]))) for c in PSF_COLUMNS} | {"flags": np.zeros(n, int)})


def _deconvolved(psf, image, galaxies, omega):
    """Intrinsic moments through deconvolved kernels (:mod:`ksbcore.deconvolve`)
    built from the 16 interlaced star phases, at omega_t = sqrt(omega^2 + g^2)."""
    from ksbcore.deconvolve import DeconvolvedWeight, deconvolved_moments, interlace_stars

    phases = np.array([(a / 4, b / 4) for b in range(4) for a in range(4)])
    stamps = []
    for a, b in phases:
        stamp = galsim.ImageD(STAMP, STAMP, scale=1.0)
        stamp.setOrigin(0, 0)
        psf.drawImage(image=stamp, center=galsim.PositionD(STAMP // 2 + a, STAMP // 2 + b))
        stamps.append(stamp.array)
    moments = _psf_table(psf, 1, "improved")
    g2 = float(moments["p11"][0] + moments["p22"][0]) / 2
    kernel = DeconvolvedWeight(interlace_stars(stamps, phases, 4), 4, np.sqrt(omega**2 + g2), size=STAMP)
    return deconvolved_moments(image, galaxies["x"], galaxies["y"], kernel)


def _ring_mosaic(psf, gamma, hlr):
    """A ring of 8 exponential discs (e = 0.3) sheared by ``gamma``, each at every
    phase of PHASES, through ``psf``: the mosaic image and the positions."""
    profiles, offsets = [], []
    for k in range(8):
        disc = galsim.Exponential(half_light_radius=hlr).shear(e=0.3, beta=k * np.pi / 8 * galsim.radians)
        for phase in PHASES:
            profiles.append(galsim.Convolve(disc.shear(g1=gamma[0], g2=gamma[1]), psf))
            offsets.append(phase)
    return _mosaic(profiles, offsets)


def _recovered(psf, gamma, method, hlr=2.5):
    image, x, y = _ring_mosaic(psf, gamma, hlr)
    # omega = max(2, r_half') of the round galaxy after the PSF, as the benchmark's rule
    round_image, rx, ry = _mosaic([galsim.Convolve(galsim.Exponential(half_light_radius=hlr), psf)], [(0, 0)])
    yy, xx = np.indices(round_image.shape)
    r = np.hypot(xx - rx[0], yy - ry[0]).ravel()
    order = np.argsort(r)
    cum = np.cumsum(round_image.ravel()[order])
    omega = max(2.0, float(r[order][np.searchsorted(cum, 0.5 * cum[-1])]))
    galaxies = measure_moments(image, x, y, omega)
    assert not np.any(galaxies["flags"])
    if method == "exact":
        corrected = _deconvolved(psf, image, galaxies, omega)
    else:
        corrected = correct(galaxies, _psf_table(psf, len(galaxies), method), method=method)
    out = shear(corrected)
    assert out["n"] == len(galaxies) and out["n_rejected"] == 0
    return np.array([out["gamma1"], out["gamma2"]])


def _biases(psf, method, gamma=np.array([0.03, -0.02])):
    """m and c from +-gamma; alpha from the PSF and the PSF rotated by 90 deg."""
    rotated = psf.rotate(90 * galsim.degrees)
    plus, minus = _recovered(psf, gamma, method), _recovered(psf, -gamma, method)
    m = (plus - minus) / (2 * gamma) - 1
    c = (plus + minus) / 2
    c_rot = (_recovered(rotated, gamma, method) + _recovered(rotated, -gamma, method)) / 2
    return m, c, c_rot


@pytest.fixture(scope="module")
def gaussian_psf():
    # an elliptical Gaussian the size of the WFPC2 core (g ~ 0.9 px), |e^p| ~ 0.1: a chip edge
    return galsim.Gaussian(sigma=0.9).shear(g1=0.04, g2=-0.03)


def test_improved_chain_recovers_the_shear_of_exponential_discs(gaussian_psf):
    m, c, c_rot = _biases(gaussian_psf, "improved")
    e_psf = np.array([0.04, -0.03]) * 2 / (1 + 0.05**2)  # the PSF's distortion, |e^p| = 0.1
    alpha = (c - c_rot) / (2 * e_psf)
    assert np.all(np.abs(m) < 1e-3), f"m = {m}"
    assert np.all(np.abs(c) < 5e-5), f"c = {c}"
    assert np.all(np.abs(alpha) < 1e-3), f"alpha = {alpha}"


def test_the_papers_chain_misses_on_the_same_images(gaussian_psf):
    """The same images through the paper's prescription (eq:pij_correction,
    eq:jijkl_correction): a shear low by tens of per cent (the issue's
    15-50%), so the bounds above are ones the chain can fail."""
    m, _, _ = _biases(gaussian_psf, "paper")
    assert np.all(m < -0.05), f"m = {m}"


def test_exact_method_meets_the_goals_in_the_wfpc2_optical_psf():
    """GalSim's OpticalPSF from Tiny Tim's Zernikes at a WF3 corner (|e^p| =
    0.2, Airy rings, struts) with the WF pixel: the exact method, whose
    kernels are built from the interlaced stars, meets the goals with a
    margin (measured: m = 2e-4, alpha ~ 1e-7; bounds 5x that and more).  The
    improved RRG chain on the same images gives m = -3.4% and alpha = 0.012:
    the PSF is not Gaussian (``validation/shear_recovery.py``)."""
    from ksbcore.simulate.optics import wfpc2_psf

    psf = wfpc2_psf(3, 700.0, 700.0, focus_um=-1.5)
    stars = _psf_table(psf, 1, "improved")
    p11, p12, p22 = (float(stars[c][0]) for c in ("p11", "p12", "p22"))
    e_psf = np.array([p11 - p22, 2 * p12]) / (p11 + p22)
    assert np.hypot(*e_psf) > 0.15  # a chip corner
    m, c, c_rot = _biases(psf, "exact")
    alpha = (c - c_rot) / (2 * e_psf)
    assert np.all(np.abs(m) < 1e-3), f"m = {m}"
    assert np.all(np.abs(c) < 1e-5), f"c = {c}"
    assert np.all(np.abs(alpha) < 1e-4), f"alpha = {alpha}"


def _built_psf(psf, n_stars=40, size=32, seed=3):
    """The effective PSF built (ksbcore.build_psf_image) from noiseless stars at random
    sub-pixel positions, 30 px apart, each drawn with the pixel."""
    from ksbcore import build_psf_image

    rng = np.random.default_rng(seed)
    n_side = int(np.ceil(np.sqrt(n_stars)))
    side = (n_side + 1) * 30
    image = galsim.ImageD(side, side, scale=1.0)
    image.setOrigin(0, 0)
    k = np.arange(n_stars)
    x = 30 * (k % n_side + 1) + rng.uniform(-0.5, 0.5, n_stars)
    y = 30 * (k // n_side + 1) + rng.uniform(-0.5, 0.5, n_stars)
    for a, b in zip(x, y):
        stamp = psf.withFlux(rng.uniform(1e4, 1e5)).drawImage(nx=30, ny=30, scale=1.0, center=galsim.PositionD(a, b))
        image[stamp.bounds & image.bounds] += stamp[stamp.bounds & image.bounds]
    return build_psf_image(image.array, x + rng.normal(0, 0.2, n_stars), y + rng.normal(0, 0.2, n_stars), size=size)


def test_built_psf_and_measure_deconvolved_recover_the_shear():
    """The exact correction as a user runs it, on the WF3-corner optical PSF (|e^p| = 0.2):
    the PSF built from 40 stars at random sub-pixel positions, then
    measure_deconvolved -> shear.  The goals for large galaxies hold: |m| <= 0.5%,
    |c| <= 5e-4, |alpha| <= 0.005 (what is left of a correct chain is the
    light of the PSF beyond its 32-px stamp, ~1e-3 of the flux)."""
    from ksbcore import measure_deconvolved
    from ksbcore.simulate.optics import wfpc2_psf

    def recovered(psf, built, gamma, hlr=2.5):
        image, x, y = _ring_mosaic(psf, gamma, hlr)
        galaxies = measure_moments(image, x, y, 2.8)
        out = shear(measure_deconvolved(image, galaxies["x"], galaxies["y"], 2.8, built))
        assert out["n"] == len(galaxies) and out["n_rejected"] == 0
        return np.array([out["gamma1"], out["gamma2"]])

    psf = wfpc2_psf(3, 700.0, 700.0, focus_um=-1.5)
    gamma = np.array([0.03, -0.02])
    stars = _psf_table(psf, 1, "improved")
    p11, p12, p22 = (float(stars[c][0]) for c in ("p11", "p12", "p22"))
    e_psf = np.array([p11 - p22, 2 * p12]) / (p11 + p22)
    c_orient = []
    for orient in (psf, psf.rotate(90 * galsim.degrees)):
        built = _built_psf(orient)
        plus, minus = recovered(orient, built, gamma), recovered(orient, built, -gamma)
        m = (plus - minus) / (2 * gamma) - 1
        c_orient.append((plus + minus) / 2)
        assert np.all(np.abs(m) <= 5e-3), f"m = {m}"
        assert np.all(np.abs(c_orient[-1]) <= 5e-4), f"c = {c_orient[-1]}"
    alpha = (c_orient[0] - c_orient[1]) / (2 * e_psf)
    assert np.all(np.abs(alpha) <= 5e-3), f"alpha = {alpha}"
