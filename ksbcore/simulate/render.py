"""Rendering WFPC2 chip images: PSF grids, camera distortion, detector, noise.

The image of each object is made in the order of the paper's overview
(section "Overview of the Method")::

    intrinsic profile -> lensing shear -> PSF (*) -> camera distortion -> pixels

* the PSF is :mod:`.optics`' GalSim model for the object's detector position
  in a :class:`~.optics.PSFState`, taken from a :class:`PSFGrid` (Catmull-Rom
  interpolation of oversampled node images, see :class:`PSFGrid` for the
  measured accuracy);
* the camera distortion is :mod:`ksbcore.wfpc2`: each object is drawn at its
  observed position ``x' = observed_position(x)`` with its profile distorted
  by the local Jacobian ``dx'/dx = I + phi`` (eq:deltax, eq:phi_def);
* the pixel response is GalSim's ``method="auto"``, then the whole chip is
  convolved with the 3x3 charge-diffusion kernel.

Pixels are 0-based, ``(x, y)`` = (column, row), centres on integers
(:mod:`ksbcore.conventions`): GalSim images here get ``setOrigin(0, 0)`` so
GalSim's pixel ``(i, j)`` is numpy's ``image[j, i]`` with its centre at
``(i, j)``.
"""

import galsim
import numpy as np

from .. import wfpc2
from .optics import DEFAULT_WAVELENGTH_NM, apply_jacobian, charge_diffusion, lam_over_diam_px

__all__ = ["PSFGrid", "psf_node_images", "distortion_at", "render_chip", "add_noise",
           "DetectorModel", "WFPC2_GAIN_E_PER_DN", "WFPC2_READ_NOISE_E", "WFPC2_SATURATION_DN"]

#: WFPC2 gain setting used for science (ATD-GAIN = 7), electrons per DN.
WFPC2_GAIN_E_PER_DN = 7.0
#: Read noise at gain 7, electrons (WFPC2 Instrument Handbook: ~5 e-).
WFPC2_READ_NOISE_E = 5.0
#: 12-bit ADC saturation at gain 7, DN (4095 DN = 28,700 e-, below the
#: ~53,000 e- full well, so saturated stars clip without bleeding).
WFPC2_SATURATION_DN = 4095.0
CHIP_SHAPE = (800, 800)

#: Default PSF grid: 10 x 10 nodes, 114 px apart, one beyond each chip edge.
DEFAULT_NODES = 10
#: Oversampling of node images: 0.25 px samples (Nyquist at 800 nm is 0.345 px).
DEFAULT_OVERSAMPLE = 6
#: Side of node images, chip pixels (holds 98.7% of the flux at 800 nm).
DEFAULT_PSF_SIZE_PX = 32


def psf_node_images(chip, state, nodes=DEFAULT_NODES, oversample=DEFAULT_OVERSAMPLE,
                    size_px=DEFAULT_PSF_SIZE_PX, wavelength_nm=DEFAULT_WAVELENGTH_NM):
    """Oversampled, pixel-free PSF images on a square grid of chip positions.

    Parameters
    ----------
    chip : int
        WFPC2 chip, 1-4.
    state : PSFState
        Focus and extra aberrations.
    nodes : int
        Nodes per axis, evenly spaced by ``h = 799 / (nodes - 3)`` from
        ``-h`` to ``799 + h``: one node beyond each chip edge, so the cubic
        interpolation has two nodes on either side of every chip position.
    oversample : int
        Samples per chip pixel.
    size_px : int
        Image side, chip pixels.
    wavelength_nm : float
        Wavelength of the monochromatic PSF, nm.

    Returns
    -------
    positions : ndarray, shape (nodes,)
        Node coordinates, pixels (the same along x and y).
    images : ndarray, float32, shape (nodes, nodes, n, n)
        ``images[j, i]`` is the PSF at ``(positions[i], positions[j])``,
        surface brightness per unit flux sampled at ``1 / oversample`` px
        (``n = size_px * oversample``), PSF centre on the central sample.
    """
    if nodes < 4:
        raise ValueError(f"nodes={nodes}: cubic interpolation needs at least 4 nodes per axis")
    edge = CHIP_SHAPE[1] - 1.0
    step = edge / (nodes - 3)
    positions = np.linspace(-step, edge + step, nodes)
    n = size_px * oversample
    images = np.empty((nodes, nodes, n, n), dtype=np.float32)
    for j, y in enumerate(positions):
        for i, x in enumerate(positions):
            psf = state.psf(chip, x, y, wavelength_nm)
            # Coma moves the PSF's centre of light with field position; the
            # nodes are re-centred so that interpolating between them does
            # not blur the core (a shift is astrometry, not shape).
            first = psf.drawImage(nx=n, ny=n, scale=1.0 / oversample, method="no_pixel").array
            cx, cy = _weighted_centroid(first, oversample)
            images[j, i] = psf.drawImage(nx=n, ny=n, scale=1.0 / oversample, method="no_pixel",
                                         offset=(-cx * oversample, -cy * oversample)).array
    return positions, images


def _weighted_centroid(image, oversample, omega=2.0, iterations=10):
    """Centroid of an oversampled stamp relative to its centre, chip pixels,
    with the Gaussian weight of width ``omega`` px (eq:centroid)."""
    n = image.shape[0]
    u = (np.arange(n) - (n - 1) / 2.0) / oversample
    cx = cy = 0.0
    for _ in range(iterations):
        w = image * np.exp(-((u[None, :] - cx) ** 2 + (u[:, None] - cy) ** 2) / (2 * omega ** 2))
        cx, cy = (w * u[None, :]).sum() / w.sum(), (w * u[:, None]).sum() / w.sum()
    return cx, cy


def _catmull_rom(t):
    """Weights of the 4 nodes around fractional position ``t`` in [0, 1)."""
    t2, t3 = t * t, t * t * t
    return np.array([-0.5 * t3 + t2 - 0.5 * t,
                     1.5 * t3 - 2.5 * t2 + 1.0,
                     -1.5 * t3 + 2.0 * t2 + 0.5 * t,
                     0.5 * t3 - 0.5 * t2])


class PSFGrid:
    """The PSF of one chip in one state, interpolated from node images.

    The node images (:func:`psf_node_images`) are combined with Catmull-Rom
    (cubic) weights in x and y; a weighted sum of PSF images is itself a
    PSF, so the interpolated profile stays normalised and positive to the
    accuracy of the interpolation.  With 9 x 9 nodes (100 px apart) the
    weighted moments at omega = 2 px differ from a directly computed
    ``OpticalPSF`` by < 1e-3 in e and < 0.3% in d^2 anywhere on the chip
    (``tests/test_simulate.py::test_psf_grid_interpolation``).

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    state : PSFState
        Focus and extra aberrations (kept as ``self.state``).
    positions, images : ndarray
        From :func:`psf_node_images`; computed when not given.
    oversample : int
        Samples per pixel of ``images``.
    wavelength_nm : float
        Wavelength of the PSF (sets the band limit used by GalSim).
    """

    def __init__(self, chip, state, positions=None, images=None, oversample=DEFAULT_OVERSAMPLE,
                 wavelength_nm=DEFAULT_WAVELENGTH_NM, nodes=DEFAULT_NODES, size_px=DEFAULT_PSF_SIZE_PX):
        if images is None:
            positions, images = psf_node_images(chip, state, nodes, oversample, size_px, wavelength_nm)
        self.chip = int(chip)
        self.state = state
        self.positions = np.asarray(positions, float)
        self.images = images
        self.oversample = int(oversample)
        # The optical transfer function vanishes beyond k = 2 pi D / lambda;
        # telling GalSim so keeps its FFTs small (the pixel adds no power).
        self._maxk = 2.0 * np.pi / lam_over_diam_px(chip, wavelength_nm) * 1.02
        self._stepk = 2.0 * np.pi / (images.shape[-1] / oversample)

    def weights(self, x, y):
        """Node indices and Catmull-Rom weights for position ``(x, y)``:
        ``(ix, wx, iy, wy)``, four each (indices clipped at the chip edge)."""
        out = []
        for value in (x, y):
            step = self.positions[1] - self.positions[0]
            u = np.clip((value - self.positions[0]) / step, 0.0, len(self.positions) - 1 - 1e-9)
            i0 = int(np.floor(u))
            w = _catmull_rom(u - i0)
            idx = np.clip(np.arange(i0 - 1, i0 + 3), 0, len(self.positions) - 1)
            out += [idx, w]
        return out

    def image(self, x, y):
        """The interpolated oversampled PSF image at ``(x, y)``, unit flux."""
        ix, wx, iy, wy = self.weights(x, y)
        block = self.images[np.ix_(iy, ix)].astype(np.float64)  # (4, 4, n, n)
        img = np.einsum("j,i,jimn->mn", wy, wx, block)
        return img / img.sum()

    def profile(self, x, y, flux=1.0):
        """The PSF at ``(x, y)`` as a GalSim profile (pixel units, no pixel response)."""
        img = galsim.Image(self.image(x, y), scale=1.0 / self.oversample)
        return galsim.InterpolatedImage(img, flux=flux, calculate_stepk=False, calculate_maxk=False,
                                        _force_maxk=self._maxk, _force_stepk=self._stepk)


def distortion_at(chip, x_true, y_true, distortion=True):
    """Observed positions and local Jacobians ``dx'/dx`` of true positions.

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    x_true, y_true : array_like
        True (undistorted) chip positions, 0-based pixels.
    distortion : bool
        False gives the identity (no camera distortion).

    Returns
    -------
    x_obs, y_obs : ndarray
        Observed positions, pixels (:func:`ksbcore.wfpc2.observed_position`).
    jacobian : ndarray, shape (N, 2, 2)
        ``I + phi`` with ``phi`` the exact local matrix
        (:func:`ksbcore.wfpc2.distortion_matrix` with ``exact=True``) at the
        observed position; index 0 = x.
    """
    x_true = np.atleast_1d(np.asarray(x_true, float))
    y_true = np.atleast_1d(np.asarray(y_true, float))
    if not distortion:
        return x_true.copy(), y_true.copy(), np.broadcast_to(np.eye(2), x_true.shape + (2, 2)).copy()
    x_obs, y_obs = wfpc2.observed_position(chip, x_true, y_true)
    phi = wfpc2.distortion_matrix(chip, x_obs, y_obs, exact=True)
    return np.asarray(x_obs), np.asarray(y_obs), np.eye(2) + np.asarray(phi).reshape(x_true.shape + (2, 2))


def _draw_into(image, profile, x, y, size):
    """Add ``profile`` drawn (with the pixel response) centred at ``(x, y)``
    on a ``size`` x ``size`` stamp into the origin-0 GalSim ``image``."""
    ix, iy = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
    half = size // 2
    bounds = galsim.BoundsI(ix - half, ix - half + size - 1, iy - half, iy - half + size - 1)
    overlap = bounds & image.bounds
    if not overlap.isDefined():
        return
    stamp = galsim.ImageD(bounds, scale=1.0)
    profile.drawImage(image=stamp, method="auto", center=galsim.PositionD(x, y))
    image[overlap] += stamp[overlap]


def render_chip(chip, psf_grid, sources, shape=CHIP_SHAPE, distortion=True, diffusion=True):
    """Noiseless chip image of point and extended sources.

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    psf_grid : PSFGrid or callable
        ``psf_grid.profile(x, y)`` gives the PSF at a detector position; any
        object with that method works (e.g. an exact-PSF adaptor in tests).
    sources : iterable of dict
        Each with ``x_true, y_true`` (pixels), ``flux`` (electrons),
        ``profile`` (a unit-flux GalSim profile in pixel units, already
        sheared; ``None`` for a point source) and ``stamp`` (stamp side, px).
    shape : (int, int)
        Image shape ``(ny, nx)``.
    distortion : bool
        Apply the camera distortion (positions and shapes).
    diffusion : bool
        Convolve with the charge-diffusion kernel.

    Returns
    -------
    image : ndarray, shape ``shape``
        Electrons per pixel, ``image[y, x]``.
    x_obs, y_obs : ndarray
        Observed positions of the sources, pixels, in input order.
    """
    sources = list(sources)
    image = galsim.ImageD(shape[1], shape[0], scale=1.0)
    image.setOrigin(0, 0)
    if not sources:
        return image.array.copy(), np.empty(0), np.empty(0)
    xt = np.array([s["x_true"] for s in sources], float)
    yt = np.array([s["y_true"] for s in sources], float)
    x_obs, y_obs, jac = distortion_at(chip, xt, yt, distortion)
    for k, src in enumerate(sources):
        psf = psf_grid.profile(x_obs[k], y_obs[k])
        obj = psf if src.get("profile") is None else galsim.Convolve(src["profile"], psf)
        obj = apply_jacobian(obj, jac[k]).withFlux(src["flux"])
        _draw_into(image, obj, x_obs[k], y_obs[k], int(src.get("stamp", 32)))
    array = image.array.copy()
    if diffusion:
        array = charge_diffusion(array)
    return array, x_obs, y_obs


class DetectorModel:
    """Sky, noise and read-out of a WFPC2 exposure (gain 7).

    Parameters
    ----------
    exptime_s : float
        Exposure time, seconds.
    sky_dn_per_s : float
        Sky (plus dark) level, DN per second per pixel.
    gain : float
        Electrons per DN (:data:`WFPC2_GAIN_E_PER_DN`).
    read_noise_e : float
        Read noise, electrons (:data:`WFPC2_READ_NOISE_E`).
    saturation_dn : float
        ADC saturation, DN (:data:`WFPC2_SATURATION_DN`).
    zeropoint_mag : float
        Magnitude of a source giving 1 DN/s (F814W, gain 7, Vega:
        21.66; Holtzman et al. 1995, PASP 107, 1065, table 9).
    """

    def __init__(self, exptime_s, sky_dn_per_s, gain=WFPC2_GAIN_E_PER_DN,
                 read_noise_e=WFPC2_READ_NOISE_E, saturation_dn=WFPC2_SATURATION_DN,
                 zeropoint_mag=21.66):
        self.exptime_s = float(exptime_s)
        self.sky_dn_per_s = float(sky_dn_per_s)
        self.gain = float(gain)
        self.read_noise_e = float(read_noise_e)
        self.saturation_dn = float(saturation_dn)
        self.zeropoint_mag = float(zeropoint_mag)

    @property
    def sky_dn(self):
        """Sky level per pixel in the exposure, DN."""
        return self.sky_dn_per_s * self.exptime_s

    @property
    def sky_sigma_dn(self):
        """Pixel noise of the sky background, DN (Poisson + read noise)."""
        return np.sqrt(self.sky_dn * self.gain + self.read_noise_e ** 2) / self.gain

    def flux_e(self, mag):
        """Electrons collected from a source of magnitude ``mag``."""
        return 10.0 ** (-0.4 * (np.asarray(mag, float) - self.zeropoint_mag)) * self.exptime_s * self.gain

    def as_dict(self):
        """The numbers a pipeline needs to model the noise (manifest metadata)."""
        return {"exptime_s": self.exptime_s, "gain_e_per_dn": self.gain,
                "read_noise_e": self.read_noise_e, "sky_dn": round(self.sky_dn, 6),
                "sky_sigma_dn": round(float(self.sky_sigma_dn), 6),
                "saturation_dn": round(self.saturation_dn - self.sky_dn, 6),
                "zeropoint_mag": self.zeropoint_mag, "units": "DN, sky subtracted"}


def add_noise(image_e, detector, rng):
    """Expose, read out and sky-subtract a noiseless image.

    Parameters
    ----------
    image_e : ndarray
        Source electrons per pixel (no sky).
    detector : DetectorModel
        Exposure, sky, gain, read noise, saturation.
    rng : numpy.random.Generator
        Random numbers (the only source of randomness here).

    Returns
    -------
    data : ndarray, float32
        DN per pixel with the known sky level subtracted (as after a
        pedestal/sky removal), ``image[y, x]``: Poisson noise on source plus
        sky, Gaussian read noise, clipped at the ADC saturation (which is
        then ``saturation_dn - sky_dn`` in these units).
    saturated : ndarray of bool
        Pixels at the saturation level.
    """
    sky_e = detector.sky_dn * detector.gain
    electrons = rng.poisson(np.clip(image_e, 0.0, None) + sky_e).astype(np.float64)
    electrons += rng.normal(0.0, detector.read_noise_e, size=electrons.shape)
    dn = electrons / detector.gain
    saturated = dn >= detector.saturation_dn
    dn = np.minimum(dn, detector.saturation_dn)
    return (dn - detector.sky_dn).astype(np.float32), saturated
