"""Tests of the WFPC2 simulator (ksbcore.simulate): optics, rendering, fields,
the data set, and the facts of the shipped sample data.

Closed forms first: a direct numpy Fraunhofer calculation that follows Tiny
Tim's ``opd.c`` literally (for the Zernike frame change), and Gaussian
sources through Gaussian PSFs, whose unweighted second moments after the
camera distortion ``A = I + phi``, the pixel and the charge diffusion are
``A (C_gal + C_psf) A^T + (1/12 + 0.15) I`` exactly.  Instrument facts come
from the reference notes (README of reference/wfpc2, the paper's tab:stats).
"""

import hashlib

import galsim
import numpy as np
import pytest
from astropy.table import Table

from ksbcore import flags as F
from ksbcore import wfpc2
from ksbcore.io import load_dataset, read_catalogue, read_chip_images, write_chip_images, write_table
from ksbcore.moments import measure_moments
from ksbcore.psf import psf_moments
from ksbcore.shapes import rotate_ellipticity
from ksbcore.simulate import fields, optics, render
from ksbcore.simulate.dataset import default_output_dir, make_sample_data

#: Variance per axis added by the pixel (1/12) and the charge-diffusion
#: kernel (sum of k dx^2 = 2 * (0.0125 + 0.05 + 0.0125)), px^2.
PIXEL_PLUS_DIFFUSION_VAR = 1.0 / 12.0 + 0.15


# --------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------

def weighted_e(image, omega, x0, y0, iterations=30):
    """Ellipticity of an image with the Gaussian weight of width ``omega``
    (pixels of ``image``), iterating the weighted centroid."""
    ny, nx = image.shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(float)
    x, y = x0, y0
    for _ in range(iterations):
        w = image * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * omega ** 2))
        x, y = (w * xx).sum() / w.sum(), (w * yy).sum() / w.sum()
    w = image * np.exp(-((xx - x) ** 2 + (yy - y) ** 2) / (2 * omega ** 2))
    j11, j22 = (w * (xx - x) ** 2).sum(), (w * (yy - y) ** 2).sum()
    j12 = (w * (xx - x) * (yy - y)).sum()
    return np.array([(j11 - j22) / (j11 + j22), 2 * j12 / (j11 + j22)])


def unweighted_covariance(stamp, x0, y0):
    """Centroid offset from (x0, y0) and covariance of a stamp (stamp pixels)."""
    ny, nx = stamp.shape
    yy, xx = np.mgrid[0:ny, 0:nx].astype(float)
    f = stamp.sum()
    cx, cy = (stamp * xx).sum() / f, (stamp * yy).sum() / f
    dx, dy = xx - cx, yy - cy
    cov = np.array([[(stamp * dx * dx).sum(), (stamp * dx * dy).sum()],
                    [(stamp * dx * dy).sum(), (stamp * dy * dy).sum()]]) / f
    return (cx - x0, cy - y0), cov


class GaussianState:
    """A PSF state whose PSF is an elliptical Gaussian varying smoothly with
    position: the covariance is known in closed form everywhere."""

    name = "gaussian"
    fast = False

    def covariance(self, x, y):
        s2 = (0.8 + 2e-4 * x) ** 2
        e1, e2 = 0.05 * (y - 399.5) / 400, -0.03 + 0.02 * (x - 399.5) / 400
        return s2 * np.array([[1 + e1, e2], [e2, 1 - e1]]) / np.sqrt(1 - e1 ** 2 - e2 ** 2)

    def psf(self, chip, x, y, wavelength_nm=800.0, weights=None, flux=1.0):
        c = self.covariance(x, y)
        a = np.linalg.cholesky(c)  # unit Gaussian -> covariance c
        return galsim.Gaussian(sigma=1.0, flux=flux).transform(a[0, 0], a[0, 1], a[1, 0], a[1, 1])

    def with_fast(self, fast=True):
        return self


class GaussianExact:
    """``profile(x, y)`` of :class:`GaussianState` for the GalSim render path."""

    def __init__(self, state):
        self.state = state

    def profile(self, x, y):
        return self.state.psf(2, x, y)


@pytest.fixture(scope="module")
def gaussian_grid():
    return render.PSFGrid(2, GaussianState(), nodes=10, distortion=True)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


# --------------------------------------------------------------------------
# optics
# --------------------------------------------------------------------------

# Tiny Tim opd.c: normalisation and radial parts of each term, with the
# angle measured from V2 (array rows) toward V3 (array columns).
_TT_TERMS = {
    4: lambda r, t: 3.8874443 * (r ** 2 - 0.554450),
    5: lambda r, t: 2.3137662 * r ** 2 * np.cos(2 * t),
    6: lambda r, t: 2.3137662 * r ** 2 * np.sin(2 * t),
    7: lambda r, t: 8.3345629 * (r ** 3 - 0.673796 * r) * np.cos(t),
    8: lambda r, t: 8.3345629 * (r ** 3 - 0.673796 * r) * np.sin(t),
    9: lambda r, t: 2.6701691 * r ** 3 * np.cos(3 * t),
    10: lambda r, t: 2.6701691 * r ** 3 * np.sin(3 * t),
    11: lambda r, t: 16.895979 * (r ** 4 - 1.1089 * r ** 2 + 0.241243),
    22: lambda r, t: 74.82446 * (r ** 6 - 1.663350 * r ** 4 + 0.803136 * r ** 2 - 0.104406),
}


def tinytim_fraunhofer(chip, x, y, focus_um, wavelength_nm, n_pupil=128, pad=4):
    """PSF following Tiny Tim literally: OPD array ``opd[v2][v3]`` with the
    angle ``atan2(v3, v2)``, rotated clockwise by the camera angle
    (``Rotate``: output(p) = input(R(t) p)), then |FFT|^2.  Sampled at
    ``lambda / (pad D)``; no spiders."""
    z = optics.tinytim_zernikes(chip, x, y, focus_um)
    n = n_pupil * pad
    rows, cols = np.mgrid[0:n, 0:n].astype(float)
    u, v = (cols - n / 2) / (n_pupil / 2), (rows - n / 2) / (n_pupil / 2)  # col, row
    t = np.deg2rad(optics.CAMERA_ROTATION_DEG[chip])
    uo, vo = u * np.cos(t) - v * np.sin(t), u * np.sin(t) + v * np.cos(t)
    r, theta = np.hypot(uo, vo), np.arctan2(uo, vo)
    opd = sum(z[j] * term(r, theta) for j, term in _TT_TERMS.items())
    pupil = (r <= 1.0) & (r >= optics.OBSCURATION)
    field = pupil * np.exp(2j * np.pi * opd * optics.TINYTIM_WAVELENGTH_NM / wavelength_nm)
    return np.abs(np.fft.fftshift(np.fft.fft2(field))) ** 2


@pytest.mark.parametrize("chip, x, y", [(2, 60.0, 740.0), (3, 740.0, 700.0), (4, 700.0, 90.0)])
def test_zernike_frames_match_tiny_tims_opd(chip, x, y):
    """GalSim's PSF with chip_frame_aberrations equals, in ellipticity, the
    PSF built the way Tiny Tim's opd.c builds it (V2 on rows, clockwise
    rotation by the camera angle).  The naive reading (swap only, no
    reflection) would flip or rotate these ellipticities of ~0.1-0.2."""
    pad, focus, wave = 4, -1.5, 800.0
    direct = tinytim_fraunhofer(chip, x, y, focus, wave, pad=pad)
    aber = optics.chip_frame_aberrations(chip, x, y, focus, wave)
    psf = galsim.OpticalPSF(lam_over_diam=1.0, aberrations=list(aber), annular_zernike=True,
                            obscuration=optics.OBSCURATION)
    m = 201
    ours = psf.drawImage(nx=m, ny=m, scale=1.0 / pad, method="no_pixel").array
    omega = 2.0 / optics.lam_over_diam_px(chip, wave) * pad  # 2 WF px, in samples
    c = direct.shape[0] // 2
    e_direct = weighted_e(direct[c - 100:c + 101, c - 100:c + 101], omega, 100.0, 100.0)
    e_ours = weighted_e(ours, omega, 100.0, 100.0)
    assert np.hypot(*e_direct) > 0.05, f"test position not aberrated enough: e = {e_direct}"
    np.testing.assert_allclose(e_ours, e_direct, rtol=0, atol=3e-3,
                               err_msg=f"chip {chip} ({x}, {y}): GalSim e {e_ours}, opd.c e {e_direct}")


def test_frame_change_keeps_the_size_of_each_aberration():
    """The frame change is a reflection plus a rotation: it keeps each
    m-fold pair's amplitude (and scales all by 547 / lambda)."""
    chip, x, y = 3, 123.0, 654.0
    tt = optics.tinytim_zernikes(chip, x, y, -1.5)
    gs = optics.chip_frame_aberrations(chip, x, y, -1.5, 800.0)
    scale = 547.0 / 800.0
    for (a, b), (c, d) in [((5, 6), (5, 6)), ((7, 8), (7, 8)), ((9, 10), (9, 10))]:
        np.testing.assert_allclose(np.hypot(gs[c], gs[d]), scale * np.hypot(tt[a], tt[b]), rtol=1e-12)
    for j in (4, 11, 22):
        np.testing.assert_allclose(gs[j], scale * tt[j], rtol=1e-12)
    # focus: +0.011 waves of Z4 at 547 nm per micron
    np.testing.assert_allclose(optics.tinytim_zernikes(2, 400, 400, 1.0)[4]
                               - optics.tinytim_zernikes(2, 400, 400, 0.0)[4], 0.011, rtol=1e-12)


@pytest.fixture(scope="module")
def model_psf_facts():
    """Model PSF (-1.5 um, no distortion) at chip centres and near corners,
    measured at omega* = 2 px (+ g of eq:pij_decomp, eq:pij_correction)."""
    out = {}
    for chip in (2, 3, 4):
        for label, (x, y) in {"centre": (399.5, 399.5), "c00": (60.0, 60.0), "c10": (740.0, 60.0),
                              "c01": (60.0, 740.0), "c11": (740.0, 740.0)}.items():
            stamp = optics.draw_psf_stamp(chip, x, y, focus_um=-1.5, size=31)
            m = measure_moments(stamp, [15.0], [15.0], 2.0)
            g = psf_moments(m, 2.0, method="paper")["g"][0]
            out[(chip, label)] = (float(np.hypot(m["e1"][0], m["e2"][0])), float(g))
    return out


def test_psf_ellipticity_facts(model_psf_facts):
    """Reference README: PSF |e| ~0.03-0.11 at chip centres, rising to
    0.10-0.23 near the corners."""
    for chip in (2, 3, 4):
        centre = model_psf_facts[(chip, "centre")][0]
        corners = [model_psf_facts[(chip, k)][0] for k in ("c00", "c10", "c01", "c11")]
        assert 0.02 < centre < 0.13, f"WF{chip} centre |e| = {centre:.3f}"
        assert max(corners) > centre and 0.08 < max(corners) < 0.3, \
            f"WF{chip} corner |e| = {np.round(corners, 3)}, centre {centre:.3f}"


def test_psf_radius_g(model_psf_facts):
    """The paper's PSF radius g ~ 0.89 px (eq:pij_decomp at omega* = 2)."""
    g = np.array([v[1] for v in model_psf_facts.values()])
    assert 0.84 < g.mean() < 0.97, f"mean g = {g.mean():.3f} px (paper 0.89), range {g.min():.3f}-{g.max():.3f}"


def test_defocus_grows_the_psf(model_psf_facts):
    """The WF chips sit at negative Z4, so more negative focus means more
    defocus and a larger PSF: g(+2) < g(-1.5) < g(-5) at the chip centres."""
    g = {-1.5: float(np.mean([model_psf_facts[(c, "centre")][1] for c in (2, 3, 4)]))}
    for focus in (2.0, -5.0):
        vals = []
        for chip in (2, 3, 4):
            stamp = optics.draw_psf_stamp(chip, 399.5, 399.5, focus_um=focus, size=31)
            m = measure_moments(stamp, [15.0], [15.0], 2.0)
            vals.append(psf_moments(m, 2.0, method="paper")["g"][0])
        g[focus] = float(np.mean(vals))
    assert g[2.0] < g[-1.5] < g[-5.0], f"g by focus: {g}"


def test_psf_state_radial_astigmatism_is_radial():
    state = optics.PSFState("t", radial_astig_waves=0.01)
    right = state.extra_aberrations(799.5, 399.5)  # on the +x axis, r = 400
    assert right == pytest.approx({6: 0.01}), right
    diag = state.extra_aberrations(399.5 + 400 / np.sqrt(2), 399.5 + 400 / np.sqrt(2))
    assert diag[5] == pytest.approx(0.01) and abs(diag.get(6, 0.0)) < 1e-12, diag


def test_charge_diffusion_conserves_flux_and_adds_its_variance(rng):
    image = np.zeros((41, 41))
    image[20, 20] = 1.0
    out = optics.charge_diffusion(image)
    assert out.sum() == pytest.approx(1.0)
    (_, _), cov = unweighted_covariance(out, 20.0, 20.0)
    np.testing.assert_allclose(cov, 0.15 * np.eye(2), atol=1e-12)


# --------------------------------------------------------------------------
# rendering: closed forms for Gaussians
# --------------------------------------------------------------------------

@pytest.mark.parametrize("fast", [True, False], ids=["fft", "galsim"])
def test_rendered_gaussian_has_distorted_covariance(gaussian_grid, fast):
    """A Gaussian galaxy through the Gaussian PSF, the camera distortion
    A = I + phi, the pixel and the charge diffusion: centroid at the
    observed position and covariance A (C_g + C_p) A^T + (1/12 + 0.15) I."""
    chip = 2
    state = gaussian_grid.state
    c_gal = np.array([[2.2, 0.4], [0.4, 1.3]])
    a = np.linalg.cholesky(c_gal)
    gal = galsim.Gaussian(sigma=1.0).transform(a[0, 0], a[0, 1], a[1, 0], a[1, 1])
    truth = [(80.3, 720.6), (400.0, 400.0), (733.7, 91.2)]
    sources = [{"x_true": x, "y_true": y, "flux": 1000.0, "profile": gal, "stamp": 41} for x, y in truth]
    psf = gaussian_grid if fast else GaussianExact(state)
    image, x_obs, y_obs = render.render_chip(chip, psf, sources)
    xo, yo = wfpc2.observed_position(chip, *np.transpose(truth))
    np.testing.assert_allclose(x_obs, xo, atol=1e-9)
    for k in range(len(truth)):
        ix, iy = int(round(x_obs[k])), int(round(y_obs[k]))
        stamp = image[iy - 20:iy + 21, ix - 20:ix + 21]
        (dx, dy), cov = unweighted_covariance(stamp, x_obs[k] - ix + 20, y_obs[k] - iy + 20)
        A = np.eye(2) + wfpc2.distortion_matrix(chip, x_obs[k], y_obs[k], exact=True).reshape(2, 2)
        expect = A @ (c_gal + state.covariance(x_obs[k], y_obs[k])) @ A.T + PIXEL_PLUS_DIFFUSION_VAR * np.eye(2)
        assert abs(dx) < 2e-4 and abs(dy) < 2e-4, f"centroid off by ({dx:.2e}, {dy:.2e}) px"
        # ~2e-4 relative: PSF-image interpolation between nodes 114 px apart
        # (grid path), GalSim's own FFT folding (GalSim path)
        np.testing.assert_allclose(cov, expect, rtol=0, atol=1e-3,
                                   err_msg=f"source {k}: covariance {cov.tolist()} vs {expect.tolist()}")
        assert stamp.sum() == pytest.approx(1000.0, rel=1e-4)


def test_point_sources_have_the_psf_covariance(gaussian_grid):
    chip = 2
    sources = [{"x_true": 300.4, "y_true": 500.9, "flux": 1.0, "profile": None, "stamp": 33}]
    image, x_obs, y_obs = render.render_chip(chip, gaussian_grid, sources)
    ix, iy = int(round(x_obs[0])), int(round(y_obs[0]))
    stamp = image[iy - 16:iy + 17, ix - 16:ix + 17]
    (dx, dy), cov = unweighted_covariance(stamp, x_obs[0] - ix + 16, y_obs[0] - iy + 16)
    A = np.eye(2) + wfpc2.distortion_matrix(chip, x_obs[0], y_obs[0], exact=True).reshape(2, 2)
    expect = A @ gaussian_grid.state.covariance(x_obs[0], y_obs[0]) @ A.T + PIXEL_PLUS_DIFFUSION_VAR * np.eye(2)
    np.testing.assert_allclose(cov, expect, rtol=0, atol=2e-4)
    assert abs(dx) < 1e-4 and abs(dy) < 1e-4


def test_mean_distortion_of_rendered_round_sources(gaussian_grid):
    """Round sources rendered through the camera distortion: chip-averaged
    <e1r> = 0.007 (tab:stats 'Camera distortion'; reference README
    0.0072-0.0077), <e2r>, <e1>, <e2> < 0.001, from the images' moments with
    the known isotropic pixel and diffusion variance removed."""
    gal = galsim.Gaussian(sigma=2.5)
    rows, analytic = [], []
    for chip in (2, 3, 4):
        X, Y = fields.model_grid_positions(8)  # cell centres: a uniform chip average
        sources = [{"x_true": x, "y_true": y, "flux": 1.0, "profile": gal, "stamp": 41}
                   for x, y in zip(X, Y)]
        # round PSF: a GalSim-path Gaussian, so only the camera makes shapes
        tiny = type("Round", (), {"profile": lambda self, x, y: galsim.Gaussian(sigma=0.5)})()
        image, x_obs, y_obs = render.render_chip(chip, tiny, sources)
        for x, y in zip(x_obs, y_obs):
            ix, iy = int(round(x)), int(round(y))
            stamp = np.zeros((41, 41))
            sub = image[max(iy - 20, 0):iy + 21, max(ix - 20, 0):ix + 21]
            stamp[max(20 - iy, 0):max(20 - iy, 0) + sub.shape[0], max(20 - ix, 0):max(20 - ix, 0) + sub.shape[1]] = sub
            if sub.shape != (41, 41):
                continue  # cut by the chip edge
            _, cov = unweighted_covariance(stamp, 20.0, 20.0)
            cov -= PIXEL_PLUS_DIFFUSION_VAR * np.eye(2)
            e1, e2 = (cov[0, 0] - cov[1, 1]) / np.trace(cov), 2 * cov[0, 1] / np.trace(cov)
            e1r, e2r = rotate_ellipticity(np.array([e1]), np.array([e2]), np.array([x]), np.array([y]))
            rows.append((e1r[0], e2r[0], e1, e2))
            ea = wfpc2.distortion_ellipticity(chip, x, y)
            analytic.append(rotate_ellipticity(ea[0], ea[1], np.array([x]), np.array([y]))[0][0])
    mean = np.mean(rows, axis=0)
    assert abs(mean[0] - np.mean(analytic)) < 2e-4, f"<e1r> = {mean[0]:.5f}, wfpc2 {np.mean(analytic):.5f}"
    assert abs(mean[0] - 0.0072) < 1e-3, f"<e1r> = {mean[0]:.4f} (paper 0.007)"
    assert np.all(np.abs(mean[1:]) < 1e-3), f"<e2r>, <e1>, <e2> = {mean[1:]}"


def test_psf_grid_interpolates_smoothly_varying_psfs(gaussian_grid):
    """Interpolated node images reproduce the PSF between nodes: the
    weighted moments of the grid's image equal those drawn directly."""
    state = gaussian_grid.state
    fine = gaussian_grid.fine
    for x, y in [(57.0, 731.0), (333.3, 444.4), (790.0, 10.0)]:
        img = gaussian_grid.image(x, y)
        A = np.eye(2) + wfpc2.distortion_matrix(2, x, y, exact=True).reshape(2, 2)
        direct = optics.apply_jacobian(state.psf(2, x, y), A).drawImage(
            nx=img.shape[0], ny=img.shape[0], scale=1.0 / fine, method="no_pixel").array
        c = (img.shape[0] - 1) / 2.0
        np.testing.assert_allclose(weighted_e(img, 2.0 * fine, c, c), weighted_e(direct, 2.0 * fine, c, c),
                                   atol=2e-4, err_msg=f"at ({x}, {y})")


def test_detector_noise_model(rng):
    det = render.DetectorModel(exptime_s=1000.0, sky_dn_per_s=0.02)
    data, sat = render.add_noise(np.zeros((300, 300)), det, rng)
    assert abs(data.mean()) < 0.05, "sky is subtracted"
    assert data.std() == pytest.approx(det.sky_sigma_dn, rel=0.02)
    bright = np.zeros((5, 5))
    bright[2, 2] = 1e7
    data, sat = render.add_noise(bright, det, rng)
    assert sat[2, 2] and data[2, 2] == pytest.approx(det.saturation_dn - det.sky_dn)
    assert det.flux_e(det.zeropoint_mag) == pytest.approx(det.exptime_s * det.gain)


# --------------------------------------------------------------------------
# fields (small and fast: analytic PSF grid, small images)
# --------------------------------------------------------------------------

SMALL = fields.SimConfig(shape=(200, 200), stars_per_chip=40, star_mag_range=(16.0, 24.0), pair_fraction=0.2)


def test_star_field_chip(gaussian_grid):
    state, det = fields.STAR_FIELDS["M4"]
    data, cat, truth = fields.star_field_chip(2, state, det, np.random.default_rng(3), SMALL, psf=gaussian_grid)
    assert data.shape == (200, 200) and data.dtype == np.float32
    assert len(cat) == len(truth) == 40 + 8
    assert len(np.unique(cat["id"])) == len(cat)
    np.testing.assert_array_equal(cat["x"], truth["x"])
    # saturated stars clip at the ADC level (sky subtracted), and only those
    level = det.saturation_dn - det.sky_dn
    for row in truth:
        ix, iy = int(round(row["x"])), int(round(row["y"]))
        peak = data[max(iy - 2, 0):iy + 3, max(ix - 2, 0):ix + 3].max()
        if row["saturated"]:
            assert peak == pytest.approx(level)
        else:
            assert peak < level
    assert truth["saturated"].sum() >= 2 and (~truth["saturated"]).sum() >= 20
    companions = truth["companion_of"] >= 0
    assert np.all(truth["nearest_px"][companions] < 4.6), "companions sit 2-4.5 px from their host"


def test_galaxy_chip_catalogue_positions_and_truth(gaussian_grid):
    cfg = fields.SimConfig(shape=(200, 200))
    data, cat, truth = fields.galaxy_chip(2, "07", (0.03, -0.01), np.random.default_rng(4), cfg,
                                          psf=gaussian_grid)
    assert len(cat) >= 3, f"only {len(cat)} galaxies catalogued"
    assert set(cat.colnames) >= {"id", "chip", "x", "y", "area", "mag", "kind"}
    assert np.all(cat["area"] >= cfg.detect_minarea) and np.all(cat["mag"] < cfg.catalogue_mag_limit)
    assert np.all(truth["gamma1"] == 0.03) and np.all(truth["gamma2"] == -0.01)
    # every catalogued galaxy with a match: detection at the observed (0-based) position
    matched = truth[truth["in_catalogue"]]
    by_id = {int(i): k for k, i in enumerate(cat["id"])}
    bright = matched[matched["mag"] < 24.0]
    assert len(bright) >= 1
    for row in bright:
        k = by_id[int(row["det_id"])]
        assert abs(cat["x"][k] - row["x"]) < 0.5 and abs(cat["y"][k] - row["y"]) < 0.5, \
            f"detection ({cat['x'][k]:.2f}, {cat['y'][k]:.2f}) vs truth ({row['x']:.2f}, {row['y']:.2f})"
        assert abs(cat["mag"][k] - row["mag"]) < 0.4
    # intrinsic ellipticities: distortions below e_max, dispersion as configured
    e = np.hypot(truth["e1_int"], truth["e2_int"])
    assert np.all(e < cfg.e_max)


def test_intrinsic_ellipticity_dispersion(rng):
    e1, e2 = fields._intrinsic_e(rng, 20000, 0.27, 0.9)
    sigma_e = np.sqrt(0.5 * np.mean(e1 ** 2 + e2 ** 2))
    assert 0.25 < sigma_e < 0.3, f"sigma_e = {sigma_e:.3f}"
    assert abs(np.mean(e1)) < 0.01 and abs(np.mean(e2)) < 0.01


def test_chip_functions_are_deterministic(gaussian_grid):
    state, det = fields.STAR_FIELDS["NGC6572"]
    a = fields.star_field_chip(3, state, det, fields._rng(9, 1, 2, 3), SMALL, psf=gaussian_grid)
    b = fields.star_field_chip(3, state, det, fields._rng(9, 1, 2, 3), SMALL, psf=gaussian_grid)
    c = fields.star_field_chip(3, state, det, fields._rng(10, 1, 2, 3), SMALL, psf=gaussian_grid)
    np.testing.assert_array_equal(a[0], b[0])
    assert all(np.array_equal(a[1][k], b[1][k]) for k in a[1].colnames)
    assert not np.array_equal(a[0], c[0])


# --------------------------------------------------------------------------
# files: compression, round trips, a tiny data set
# --------------------------------------------------------------------------

def test_compression_does_not_bias_moments(tmp_path):
    """Rice compression with the io quantisation (step = noise / 64,
    subtractive dithering): the mean change of e over 400 noisy galaxies is
    << 1e-4 (and tiny per object against the noise), and noiseless stamps
    (model PSF grids) change by < 1e-5."""
    rng = np.random.default_rng(7)
    n, size, half = 400, 640, 12
    xy = np.stack(np.meshgrid(np.arange(16, size, 32.0), np.arange(16, size, 32.0)), -1).reshape(-1, 2)[:n]
    xy = xy + rng.uniform(-0.5, 0.5, xy.shape)
    # elliptical Gaussian galaxies (sampled at pixel centres), S/N ~ 15-100
    s2 = rng.uniform(1.0, 6.0, n)
    e = np.clip(rng.normal(0, 0.25, (n, 2)), -0.6, 0.6)
    cov = s2[:, None, None] * np.stack([np.stack([1 + e[:, 0], e[:, 1]], -1),
                                        np.stack([e[:, 1], 1 - e[:, 0]], -1)], -2)
    inv = np.linalg.inv(cov)
    off = np.arange(-half, half + 1)
    ix = np.rint(xy[:, 0]).astype(int)[:, None, None] + off[None, None, :]
    iy = np.rint(xy[:, 1]).astype(int)[:, None, None] + off[None, :, None]
    ix, iy = np.broadcast_arrays(ix, iy)
    dx, dy = ix - xy[:, 0, None, None], iy - xy[:, 1, None, None]
    q = inv[:, 0, 0, None, None] * dx ** 2 + 2 * inv[:, 0, 1, None, None] * dx * dy + inv[:, 1, 1, None, None] * dy ** 2
    flux = rng.uniform(300, 3000, n)
    vals = flux[:, None, None] / (2 * np.pi * np.sqrt(np.linalg.det(cov)))[:, None, None] * np.exp(-0.5 * q)
    noiseless = np.zeros((size, size))
    np.add.at(noiseless, (iy.ravel(), ix.ravel()), vals.ravel())
    noisy = noiseless + rng.normal(0, 1.84, noiseless.shape)
    for name, data, bias_tol in (("noisy", noisy, 1e-4), ("noiseless", noiseless, 1e-5)):
        plain, packed = tmp_path / f"{name}.fits", tmp_path / f"{name}_c.fits"
        write_chip_images(plain, {2: data})
        write_chip_images(packed, {2: data}, compress=True)
        a, b = read_chip_images(plain)[2].data, read_chip_images(packed)[2].data
        ma = measure_moments(a, xy[:, 0], xy[:, 1], 2.5, variance=1.84 ** 2 if name == "noisy" else None)
        mb = measure_moments(b, xy[:, 0], xy[:, 1], 2.5)
        de = np.concatenate([np.asarray(mb["e1"] - ma["e1"]), np.asarray(mb["e2"] - ma["e2"])])
        err = de.std() / np.sqrt(de.size)
        print(f"{name}: mean change of e {de.mean():+.2e} +- {err:.1e}, rms {de.std():.1e}, "
              f"size {packed.stat().st_size / plain.stat().st_size:.2f} of uncompressed")
        assert abs(de.mean()) < bias_tol and abs(de.mean()) < 5 * err + 1e-12, \
            f"{name}: mean change of e {de.mean():.2e} +- {err:.1e}"
        if name == "noisy":
            e_noise = float(np.median(np.concatenate([ma["e1_err"], ma["e2_err"]])))
            assert de.std() < 0.03 * e_noise, f"per-object change {de.std():.2e} vs noise {e_noise:.2e}"
        assert packed.stat().st_size < 0.6 * plain.stat().st_size


TINY = fields.SimConfig(chips=(2,), shape=(96, 96), model_grid=2, stars_per_chip=6, galaxies_per_chip=3000.0,
                        psf_nodes=4, psf_truth_grid=2, psf_truth_phases=1, fast_optics=True)


def _digest(directory):
    out = {}
    for path in sorted(p for p in directory.rglob("*") if p.is_file()):
        out[str(path.relative_to(directory))] = hashlib.sha256(path.read_bytes()).hexdigest()
    return out


def test_tiny_data_set_round_trips_and_is_deterministic(tmp_path):
    a = make_sample_data(tmp_path / "a", seed=5, n_pointings=1, progress=False, workers=1, config=TINY)
    b = make_sample_data(tmp_path / "b", seed=5, n_pointings=1, progress=False, workers=2, config=TINY)
    assert _digest(a) == _digest(b), "same seed, different files (in one process and in two)"
    ds = load_dataset(a)
    assert ds.simulated
    kinds = [f.kind for f in ds.fields]
    assert kinds.count("model_psf") == 3 and kinds.count("stars") == 2 and kinds.count("galaxies") == 1
    truth = ds.read_truth()
    assert len(truth) == 1 and set(truth["chip"]) == {2} and set(truth["pointing"]) == {"01"}
    for spec in ds.fields:
        images = spec.read_images()
        assert sorted(images) == [2] and images[2].data.shape == (96, 96)
        cat = spec.read_catalogue()
        inside = (cat["x"] > -0.5) & (cat["x"] < 95.5) & (cat["y"] > -0.5) & (cat["y"] < 95.5)
        assert inside.mean() > 0.9, f"{spec.name}: positions off the chip"
    assert ds.field("M4").meta["focus_um"] == fields.STAR_FIELDS["M4"][0].focus_um
    assert "NOT archival" in (a / "README.md").read_text()
    for name in ("galaxies", "stars", "psf_truth"):
        assert len(read_catalogue(a / f"truth/{name}.ecsv", required=("chip",) if name != "psf_truth"
                                  else ("x", "y"))) > 0
    # catalogue round trip through ksbcore.io
    cat = ds.field("p01").read_catalogue()
    write_table(cat, tmp_path / "again.ecsv")
    back = read_catalogue(tmp_path / "again.ecsv", required=("x", "y", "chip", "area"))
    np.testing.assert_array_equal(back["x"], cat["x"])


def test_a_pointings_shear_does_not_depend_on_how_many():
    from ksbcore.simulate.dataset import shear_truth

    six, two = shear_truth(1, 6), shear_truth(1, 2)
    np.testing.assert_array_equal(six["gamma1_true"][:6], two["gamma1_true"])
    rms = np.std(np.concatenate([shear_truth(2, 28)["gamma1_true"], shear_truth(2, 28)["gamma2_true"]]))
    assert 0.014 < rms < 0.026, f"shear rms {rms:.4f} (0.02 per component)"


# --------------------------------------------------------------------------
# the shipped sample data
# --------------------------------------------------------------------------

SAMPLE = default_output_dir()
needs_sample = pytest.mark.skipif(not (SAMPLE / "dataset.toml").is_file(), reason="no shipped sample_data/")


@pytest.fixture(scope="module")
def sample_facts():
    from ksbcore.simulate.dataset import measure_facts

    return measure_facts(SAMPLE)


@needs_sample
def test_sample_data_is_marked_simulated_with_truth():
    ds = load_dataset(SAMPLE)
    assert ds.simulated and ds.truth is not None
    assert "NOT archival" in (SAMPLE / "README.md").read_text()
    total = sum(p.stat().st_size for p in SAMPLE.rglob("*") if p.is_file())
    assert total < 25e6, f"sample data take {total / 1e6:.1f} MB"
    assert len(ds.of_kind("galaxies")) >= 6 and len(ds.read_truth()) == 3 * len(ds.of_kind("galaxies"))


@needs_sample
def test_sample_star_fields(sample_facts):
    """~160 usable stars per chip; raw <e1r> at omega* = 2 of -0.040 (M4) and
    -0.053 (NGC 6572) within 0.005 (tab:stats)."""
    for name, target in (("M4", -0.040), ("NGC6572", -0.053)):
        f = sample_facts["stars"][name]
        assert all(130 <= n <= 190 for n in f["per_chip"].values()), f"{name} kept per chip {f['per_chip']}"
        assert abs(f["e1r"] - target) < 0.005, f"{name} <e1r> = {f['e1r']:+.4f} (paper {target})"
        assert abs(f["e2r"]) < 0.01, f"{name} <e2r> = {f['e2r']:+.4f}"
    assert sample_facts["stars"]["NGC6572"]["e1r"] < sample_facts["stars"]["M4"]["e1r"]


@needs_sample
def test_sample_galaxies(sample_facts):
    """About 110 galaxies per chip (I < 26); ~41% small (1 < d' < 1.5) and
    ~half large (d' > 1.5) with omega = max(2, sqrt(A/pi))."""
    g = sample_facts["galaxies"]
    assert g["n"] >= 1800 and 90 <= g["per_chip_mean"] <= 130, g
    assert 0.33 <= g["small_fraction"] <= 0.49, f"small {g['small_fraction']:.2f} (paper 0.41)"
    assert 0.42 <= g["large_fraction"] <= 0.60, f"large {g['large_fraction']:.2f} (paper 0.51)"


def _chi2_quantile(p_upper, dof):
    """Wilson-Hilferty approximation of the chi2 quantile with upper tail
    ``p_upper`` (0.1% accurate at dof >= 10; numpy has no chi2 ppf)."""
    from statistics import NormalDist

    z = NormalDist().inv_cdf(1 - p_upper)
    return dof * (1 - 2 / (9 * dof) + z * np.sqrt(2 / (9 * dof))) ** 3


@pytest.fixture(scope="module")
def sample_shear():
    from ksbcore.pipeline import Params, Pipeline

    return Pipeline(load_dataset(SAMPLE)).run(Params()).shear


@needs_sample
def test_sample_shear_is_recovered_within_errors(sample_shear):
    """The whole chain (default parameters) on the shipped sample data
    recovers the input shear of every chip within the quoted errors: chi2
    below its 0.1% tail, and gamma_rec = (1 + m) gamma_true + c with m and c
    consistent with zero at 3 sigma."""
    from ksbcore.shear import compare_to_truth

    fit = compare_to_truth(sample_shear)
    assert fit["n"] == 18 and fit["n_rejected"] == 0
    assert fit["chi2"] < _chi2_quantile(1e-3, fit["dof"]), fit
    assert abs(fit["m"]) < 3 * fit["m_err"], fit
    assert abs(fit["c1"]) < 3 * fit["c1_err"] and abs(fit["c2"]) < 3 * fit["c2_err"], fit


@needs_sample
def test_sample_shear_test_can_tell_the_truth_from_another_chips(sample_shear):
    """The same criteria reject the truth of the wrong chips (rolled by one),
    i.e. the sample data carry enough galaxies to detect the input shear."""
    from ksbcore.shear import compare_to_truth

    wrong = sample_shear.copy()
    for k in ("gamma1_true", "gamma2_true"):
        wrong[k] = np.roll(wrong[k], 1)
    fit = compare_to_truth(wrong)
    assert fit["chi2"] > _chi2_quantile(1e-3, fit["dof"]), fit
    assert abs(fit["m"]) > 3 * fit["m_err"], fit
