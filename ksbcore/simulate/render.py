"""Rendering WFPC2 chip images: PSF grids, camera distortion, detector, noise.

The image of each object is made in the order of the paper's overview
(section "Overview of the Method")::

    intrinsic profile -> lensing shear -> PSF (*) -> camera distortion -> pixels

* the PSF is :mod:`.optics`' GalSim model for the object's detector position
  in a :class:`~.optics.PSFState`;
* the camera distortion is :mod:`ksbcore.wfpc2`: each object is drawn at its
  observed position ``x' = observed_position(x)`` with its profile (and its
  PSF) distorted by the local Jacobian ``dx'/dx = I + phi`` (eq:deltax,
  eq:phi_def);
* the pixel response is the 0.0996" square pixel, then the whole chip is
  convolved with the 3x3 charge-diffusion kernel.

Two ways to draw, same result (``tests/test_simulate.py`` checks both against
the closed form for Gaussians): with a :class:`PSFGrid` (fast, ~7 ms per
galaxy) the already distorted PSF is interpolated from finely sampled node
images and convolved with the object's analytic Fourier transform by FFT;
with any other PSF source GalSim draws ``(object * PSF)`` distorted, with
``method="auto"`` (exact, ~0.1 s per object plus the PSF's construction).

Pixels are 0-based, ``(x, y)`` = (column, row), centres on integers
(:mod:`ksbcore.conventions`); a stamp's central pixel is the integer pixel
nearest the object, and the sub-pixel offset is drawn explicitly.
"""

import galsim
import numpy as np

from .. import wfpc2
from .optics import DEFAULT_WAVELENGTH_NM, apply_jacobian, charge_diffusion

__all__ = ["PSFGrid", "psf_node_images", "distortion_at", "render_chip", "add_noise", "DEFAULT_FINE",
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
#: Fine sampling of node images: 5 samples per chip pixel, 0.2 px (odd, so
#: that chip pixel centres fall on samples; Nyquist at 800 nm is 0.345 px).
DEFAULT_FINE = 5
#: Side of node images, chip pixels (odd; holds ~98% of the PSF flux).
DEFAULT_PSF_SIZE_PX = 33


def _node_positions(nodes, edge=CHIP_SHAPE[1] - 1.0):
    if nodes < 4:
        raise ValueError(f"nodes={nodes}: cubic interpolation needs at least 4 nodes per axis")
    step = edge / (nodes - 3)
    return np.linspace(-step, edge + step, nodes)


def psf_node_images(chip, state, nodes=DEFAULT_NODES, fine=DEFAULT_FINE, size_px=DEFAULT_PSF_SIZE_PX,
                    wavelength_nm=DEFAULT_WAVELENGTH_NM, distortion=True):
    """Finely sampled, pixel-free PSF images on a square grid of chip positions.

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
    fine : int
        Samples per chip pixel (odd).
    size_px : int
        Image side, chip pixels (odd).
    wavelength_nm : float
        Wavelength of the monochromatic PSF, nm.
    distortion : bool
        Include the camera distortion at the node: the image is the PSF
        transformed by the local ``dx'/dx = I + phi`` (the camera distorts
        the PSF as it distorts everything else, eq:deltax).

    Returns
    -------
    positions : ndarray, shape (nodes,)
        Node coordinates, pixels (the same along x and y).
    images : ndarray, float32, shape (nodes, nodes, n, n)
        ``images[j, i]`` is the PSF at ``(positions[i], positions[j])``:
        flux per sample, summing to 1, sampled every ``1 / fine`` px
        (``n = size_px * fine``), its weighted centroid on the central sample.
    """
    if fine % 2 == 0 or size_px % 2 == 0:
        raise ValueError(f"fine={fine}, size_px={size_px}: both must be odd")
    positions = _node_positions(nodes)
    n = size_px * fine
    images = np.empty((nodes, nodes, n, n), dtype=np.float32)
    X, Y = np.meshgrid(positions, positions)
    _, _, jac = distortion_at(chip, X.ravel(), Y.ravel(), distortion, observed=True)
    for j, y in enumerate(positions):
        for i, x in enumerate(positions):
            psf = apply_jacobian(state.psf(chip, x, y, wavelength_nm), jac[j * nodes + i])
            # Coma moves the PSF's centre of light with field position; the
            # nodes are re-centred so that interpolating between them does
            # not blur the core (a shift is astrometry, not shape).
            first = psf.drawImage(nx=n, ny=n, scale=1.0 / fine, method="no_pixel").array
            cx, cy = _weighted_centroid(first, fine)
            img = psf.drawImage(nx=n, ny=n, scale=1.0 / fine, method="no_pixel",
                                offset=(-cx * fine, -cy * fine)).array
            images[j, i] = img / img.sum()
    return positions, images


def _weighted_centroid(image, fine, omega=2.0, iterations=10):
    """Centroid of a finely sampled stamp relative to its centre, chip
    pixels, with the Gaussian weight of width ``omega`` px (eq:centroid)."""
    n = image.shape[0]
    u = (np.arange(n) - (n - 1) / 2.0) / fine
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
    """The (camera-distorted) PSF of one chip in one state, interpolated
    from finely sampled node images, for fast rendering.

    The node images (:func:`psf_node_images`) are combined with Catmull-Rom
    (cubic) weights in x and y; a weighted sum of PSF images is itself a
    PSF, so the interpolated PSF stays normalised.  With the default 10 x 10
    nodes (114 px apart, one row beyond each edge) the weighted moments at
    omega = 2 px of the interpolated PSF differ from the directly computed
    ``OpticalPSF`` by < 5e-4 in e and < 0.1% in d^2 anywhere on the chip
    (``tests/test_simulate.py``), far below the PSF's own variation.

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    state : PSFState
        Focus and extra aberrations (kept as ``self.state``).
    positions, images : ndarray, optional
        From :func:`psf_node_images`; computed when not given.
    fine : int
        Samples per pixel of ``images``.
    nodes, size_px, wavelength_nm, distortion
        As :func:`psf_node_images`, when the images are computed here.
    """

    def __init__(self, chip, state, positions=None, images=None, fine=DEFAULT_FINE,
                 nodes=DEFAULT_NODES, size_px=DEFAULT_PSF_SIZE_PX,
                 wavelength_nm=DEFAULT_WAVELENGTH_NM, distortion=True):
        if images is None:
            positions, images = psf_node_images(chip, state, nodes, fine, size_px, wavelength_nm, distortion)
        self.chip = int(chip)
        self.state = state
        self.positions = np.asarray(positions, float)
        self.images = images
        self.fine = int(fine)
        self.distortion = bool(distortion)

    def weights(self, x, y):
        """Node indices and Catmull-Rom weights for position ``(x, y)``:
        ``(ix, wx, iy, wy)``, four each (indices clipped at the grid edge)."""
        out = []
        step = self.positions[1] - self.positions[0]
        last = len(self.positions) - 1
        for value in (x, y):
            u = np.clip((value - self.positions[0]) / step, 0.0, last - 1e-9)
            i0 = int(np.floor(u))
            out += [np.clip(np.arange(i0 - 1, i0 + 3), 0, last), _catmull_rom(u - i0)]
        return out

    def image(self, x, y, size=None):
        """The interpolated PSF at ``(x, y)``: flux per fine sample, summing
        to 1 over the full node image; ``size`` (odd, fine samples) crops it
        about its centre."""
        ix, wx, iy, wy = self.weights(x, y)
        n = self.images.shape[-1]
        lo = 0 if size is None or size >= n else (n - size) // 2
        hi = n - lo
        block = self.images[np.ix_(iy, ix)][..., lo:hi, lo:hi]
        w = np.outer(wy, wx).astype(np.float32)
        return np.tensordot(w, block, axes=([0, 1], [0, 1])).astype(np.float64)


def distortion_at(chip, x, y, distortion=True, observed=False):
    """Observed positions and local Jacobians ``dx'/dx`` of chip positions.

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    x, y : array_like
        True (undistorted) chip positions, 0-based pixels; observed ones if
        ``observed``.
    distortion : bool
        False gives the identity (no camera distortion).
    observed : bool
        The positions are already observed (only the Jacobian is wanted).

    Returns
    -------
    x_obs, y_obs : ndarray
        Observed positions, pixels (:func:`ksbcore.wfpc2.observed_position`).
    jacobian : ndarray, shape (N, 2, 2)
        ``I + phi`` with ``phi`` the exact local matrix
        (:func:`ksbcore.wfpc2.distortion_matrix` with ``exact=True``) at the
        observed position; index 0 = x.
    """
    x = np.atleast_1d(np.asarray(x, float))
    y = np.atleast_1d(np.asarray(y, float))
    if not distortion:
        return x.copy(), y.copy(), np.broadcast_to(np.eye(2), x.shape + (2, 2)).copy()
    x_obs, y_obs = (x, y) if observed else wfpc2.observed_position(chip, x, y)
    phi = wfpc2.distortion_matrix(chip, x_obs, y_obs, exact=True)
    return (np.asarray(x_obs, float), np.asarray(y_obs, float),
            np.eye(2) + np.asarray(phi).reshape(x.shape + (2, 2)))


def _stamp_bounds(x, y, size):
    """Integer pixel nearest ``(x, y)``, the offset from it, and the stamp's
    first pixel, for an odd ``size``."""
    ix, iy = int(np.floor(x + 0.5)), int(np.floor(y + 0.5))
    half = size // 2
    return ix, iy, (x - ix, y - iy), (ix - half, iy - half)


def _add_stamp(array, stamp, x0, y0):
    """``array[y0:y0+n, x0:x0+n] += stamp``, clipped to the array."""
    ny, nx = array.shape
    n = stamp.shape[0]
    xa, ya = max(x0, 0), max(y0, 0)
    xb, yb = min(x0 + n, nx), min(y0 + n, ny)
    if xa < xb and ya < yb:
        array[ya:yb, xa:xb] += stamp[ya - y0:yb - y0, xa - x0:xb - x0]


def _fft_stamp(grid, x, y, profile, jacobian, size):
    """Pixel values of one object through a :class:`PSFGrid`, by FFT.

    On a grid of ``fine`` samples per pixel with chip-pixel centres on
    samples, the object -- the analytic Fourier transform of ``profile``
    distorted by ``jacobian`` (GalSim ``drawKImage``; 1 for a point source),
    times the pixel's transform and the phase of its sub-pixel offset -- is
    multiplied by the transform of the interpolated, already distorted PSF,
    and the inverse transform is kept at the pixel centres.  The PSF is band-limited (k < 2 pi D / lambda =
    9.1 / px) well inside the fine grid's Nyquist limit (pi * fine), so the
    samples are those of the continuous convolution: no aliasing beyond the
    physical undersampling by the chip pixels.
    """
    fine = grid.fine
    m = size * fine
    psf = grid.image(x, y, size=m)
    if psf.shape[0] < m:  # embed a smaller node image in the stamp
        pad = (m - psf.shape[0]) // 2
        psf = np.pad(psf, pad)
    _, _, (dx, dy), _ = _stamp_bounds(x, y, size)
    psf_k = np.fft.fft2(np.fft.ifftshift(psf))
    f = np.fft.fftfreq(m)  # cycles per fine sample; k = 2 pi f fine per pixel
    centre = (m - 1) / 2.0
    # pixel response and the shift to the object's sub-pixel position
    src_x = np.sinc(f * fine) * np.exp(-2j * np.pi * f * (centre + dx * fine))
    src_y = np.sinc(f * fine) * np.exp(-2j * np.pi * f * (centre + dy * fine))
    src_k = src_y[:, None] * src_x[None, :]
    if profile is not None:
        # the analytic transform on the FFT's own k lattice: no aliasing
        kimage = apply_jacobian(profile, jacobian).drawKImage(nx=m, ny=m, scale=2.0 * np.pi * fine / m)
        src_k = src_k * np.fft.ifftshift(kimage.array)
    fine_image = np.fft.ifft2(psf_k * src_k).real * fine * fine
    first = (fine - 1) // 2
    return fine_image[first::fine, first::fine]


def _galsim_stamp(psf_model, x, y, profile, jacobian, size):
    """Pixel values of one object by GalSim alone (exact, slow): the PSF
    ``psf_model.profile(x, y)`` (undistorted), convolved with the object,
    both distorted by ``jacobian``, drawn with the pixel response."""
    psf = psf_model.profile(x, y).withFlux(1.0)
    obj = psf if profile is None else galsim.Convolve(profile, psf)
    obj = apply_jacobian(obj, jacobian)
    _, _, (dx, dy), _ = _stamp_bounds(x, y, size)
    return obj.drawImage(nx=size, ny=size, scale=1.0, method="auto", offset=(dx, dy)).array


def render_chip(chip, psf, sources, shape=CHIP_SHAPE, distortion=True, diffusion=True):
    """Noiseless chip image of point and extended sources.

    Parameters
    ----------
    chip : int
        WFPC2 chip.
    psf : PSFGrid or object with ``profile(x, y)``
        A :class:`PSFGrid` renders by FFT (fast; its node images carry the
        camera distortion, so it must have been built with ``distortion``
        equal to this call's).  Any other object gives the undistorted PSF
        at a detector position as a GalSim profile (e.g.
        :class:`~.fields.ExactPSF`) and is drawn by GalSim (exact, slow).
    sources : iterable of dict
        Each with ``x_true, y_true`` (pixels), ``flux`` (electrons),
        ``profile`` (a GalSim profile in pixel units, already sheared, whose
        flux is replaced by ``flux``; ``None`` for a point source) and
        ``stamp`` (odd stamp side, px).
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
    array = np.zeros(shape)
    if not sources:
        return array, np.empty(0), np.empty(0)
    fast = isinstance(psf, PSFGrid)
    if fast and psf.distortion != bool(distortion):
        msg = f"PSFGrid built with distortion={psf.distortion}, rendering with distortion={distortion}"
        raise ValueError(msg)
    xt = np.array([s["x_true"] for s in sources], float)
    yt = np.array([s["y_true"] for s in sources], float)
    x_obs, y_obs, jac = distortion_at(chip, xt, yt, distortion)
    for k, src in enumerate(sources):
        size = int(src.get("stamp", 31)) | 1
        draw = _fft_stamp if fast else _galsim_stamp
        profile = src.get("profile")
        if profile is not None and profile.flux != 1.0:
            profile = profile.withFlux(1.0)
        stamp = draw(psf, x_obs[k], y_obs[k], profile, jac[k], size)
        _, _, _, (x0, y0) = _stamp_bounds(x_obs[k], y_obs[k], size)
        _add_stamp(array, src["flux"] * stamp, x0, y0)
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
