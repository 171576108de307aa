"""The optical PSF of the WFPC2 chips, built with GalSim from Tiny Tim's numbers.

Everything here is transcribed from Tiny Tim's public WFPC2 tables
(``wfpc2wf2.tab``/``.pup`` ... ``wfpc2pc.tab``/``wfpc2pc1.pup``, Krist & Hook;
copies in the project's reference notes ``reference/wfpc2/tinytim_*.txt``); the
numbers are encoded below, nothing is read from disk at run time.  Pixels
follow :mod:`ksbcore.conventions`: 0-based, ``(x, y)`` = (column, row), pixel
centres on integers.

The model
    The PSF at chip position ``(x, y)`` and telescope focus ``f`` (microns of
    secondary-mirror despace) is Fraunhofer diffraction through the HST pupil
    (``galsim.OpticalPSF``): a circular aperture of D = 2.4 m with a central
    obscuration of 0.330 of the radius and four spider vanes of 0.022 R full
    width (``strut_thick = 0.011`` of the diameter), with the annular Zernike
    wavefront error (obscuration 0.33, RMS-normalised: Tiny Tim's focus term
    ``3.8874443 (r^2 - 0.554450)`` is exactly GalSim's annular Z4)

    * Z4..Z22 at the chip centre from the ``.tab`` file,
    * plus the field dependence of Z4..Z8 from the ``.pup`` file,
      ``Z += c0 X + c1 Y + c2 X^2 + c3 Y^2 + c4 X Y``, ``X = x - 400``,
      ``Y = y - 400`` (detector pixels),
    * plus the focus, ``Z4 += 0.011 f`` waves per micron,

    all in waves RMS at 547 nm, scaled by ``547 / lambda`` to the wavelength.
    The pixel response (WF 0.0996", PC 0.0455" square pixels) and the 3x3
    charge-diffusion kernel of the ``.pup`` file are applied when drawing
    (:func:`draw_psf_stamp`, :func:`charge_diffusion`).

Frames (why the Zernike indices are not simply swapped)
    Tiny Tim's Zernikes are defined in the V2/V3 pupil frame with the angle
    measured from V2 toward V3 (its cosine terms Z5, Z7, Z9 are the "X"
    terms).  Its ``Compute_opd`` (``opd.c``) fills the OPD array as
    ``opd[v2][v3]`` -- V2 along the *rows*, V3 along the columns -- and then
    rotates that array clockwise by the camera angle of the ``.pup`` file
    (WF2 45, WF3 135, WF4 225, PC1 -45 deg) before the FFT; the PSF array it
    writes is in detector ``(x, y)``.  In the detector frame, with the usual
    angle ``p`` counter-clockwise from +x, the angle from V2 is
    ``90 deg - p``, so before the rotation the GalSim (Noll) coefficients are
    ``Z5 (sin 2p) = +Z6_TT``, ``Z6 (cos 2p) = -Z5_TT``, ``Z7 (sin p) = +Z7_TT``,
    ``Z8 (cos p) = +Z8_TT``, ``Z9 (sin 3p) = -Z9_TT``, ``Z10 (cos 3p) = -Z10_TT``:
    the (5,6), (7,8), (9,10) swap of the naive reading, plus the reflection
    that putting V2 on the rows implies.  The clockwise rotation by ``t`` then
    turns each ``m``-fold pair ``(a cos mp + b sin mp)`` into
    ``(a cos mt + b sin mt) cos mp + (b cos mt - a sin mt) sin mp``.  The
    GalSim PSF is built directly in the detector frame with these
    coefficients and spiders at ``-t`` (diagonal on every chip, as WFPC2
    images show).  ``tests/test_simulate.py`` checks this against a direct
    numpy Fraunhofer calculation that follows ``opd.c`` literally.

What is left out (say so wherever it matters)
    The WFPC2 relay's own obscuration (0.434 R, shifted with field position:
    the "obscuration alignment center" of the ``.pup`` file), the OTA mirror
    pads, telescope jitter and the scattered-light halo.  The PSF is
    monochromatic at :data:`DEFAULT_WAVELENGTH_NM` (F814W) unless a list of
    wavelengths with weights is given.

Examples
--------
>>> psf = wfpc2_psf(2, 399.5, 399.5)            # doctest: +SKIP
>>> stamp = draw_psf_stamp(2, 100.0, 700.0)       # doctest: +SKIP
"""

from functools import lru_cache

import galsim
import numpy as np

from ..errors import DataError
from ..wfpc2 import CHIP_CENTER

__all__ = [
    "DEFAULT_WAVELENGTH_NM", "TINYTIM_WAVELENGTH_NM", "FOCUS_WAVES_PER_UM",
    "HST_DIAMETER_M", "OBSCURATION", "STRUT_THICK", "PIXEL_SCALE_ARCSEC",
    "CAMERA_ROTATION_DEG", "TINYTIM_ZERNIKES", "TINYTIM_FIELD", "CHARGE_DIFFUSION_KERNEL",
    "tinytim_zernikes", "chip_frame_aberrations", "lam_over_diam_px",
    "wfpc2_psf", "draw_psf_stamp", "charge_diffusion", "apply_jacobian", "PSFState", "PUPIL_SAMPLING",
]

#: Effective wavelength of F814W used for the monochromatic PSF, nm (the
#: filter's pivot wavelength is ~800 nm; a G-star spectrum moves it by < 2%).
DEFAULT_WAVELENGTH_NM = 800.0
#: Reference wavelength of Tiny Tim's Zernike coefficients, nm (``.tab`` files).
TINYTIM_WAVELENGTH_NM = 547.0
#: Change of Z4, waves RMS at 547 nm, per micron of secondary-mirror despace
#: (reference README; Tiny Tim uses 110 / (3.887 * 8 * 24^2 * 0.547) = 0.0112).
FOCUS_WAVES_PER_UM = 0.011

HST_DIAMETER_M = 2.4
#: OTA secondary-mirror obscuration, fraction of the pupil radius (``.pup``).
OBSCURATION = 0.330
#: OTA spider full width 0.022 R = 0.011 D, GalSim's ``strut_thick`` (``.pup``).
STRUT_THICK = 0.011
#: Pixel scale, arcsec per pixel (reference README: WF 0.0996, PC 0.0455).
PIXEL_SCALE_ARCSEC = {1: 0.0455, 2: 0.0996, 3: 0.0996, 4: 0.0996}
#: "WFPC2 ... Rotation relative to OTA", degrees (``.pup`` files).
CAMERA_ROTATION_DEG = {1: -45.0, 2: 45.0, 3: 135.0, 4: 225.0}

#: Chip-centre Zernike coefficients, Tiny Tim numbering Z1..Z22 (index 0 is
#: Z1), waves RMS at 547 nm, V2/V3 frame: ``wfpc2pc.tab``, ``wfpc2wf2.tab``,
#: ``wfpc2wf3.tab``, ``wfpc2wf4.tab`` (WF2 dated July 1994).  Z5 = 0 deg
#: astigmatism, Z6 = 45 deg, Z7/Z8 = X (V2)/Y (V3) coma, Z9/Z10 = X/Y clover,
#: Z11 = 3rd-order spherical, Z22 = 5th-order spherical; Z12..Z21 are zero.
TINYTIM_ZERNIKES = {
    1: (0., 0., 0., 0.0, 0.0367, 0.0105, 0.0, 0.0, 0.0113, 0.0044, -0.0241,
        0., 0., 0., 0., 0., 0., 0., 0., 0., 0., 0.0062),
    2: (0., 0., 0., -0.0750, 0.0199, 0.0101, 0.0038, -0.0086, 0.0225, 0.0137, -0.0393,
        0., 0., 0., 0., 0., 0., 0., 0., 0., 0., 0.0062),
    3: (0., 0., 0., -0.1170, 0.0230, 0.0206, 0.0, 0.0, 0.0017, 0.0238, -0.0484,
        0., 0., 0., 0., 0., 0., 0., 0., 0., 0., 0.0064),
    4: (0., 0., 0., -0.0878, 0.0297, 0.0346, 0.0, 0.0, 0.0176, 0.0077, -0.0452,
        0., 0., 0., 0., 0., 0., 0., 0., 0., 0., 0.0052),
}

#: Field dependence of Tiny Tim's Z4..Z8 (rows), coefficients ``(c0..c4)`` of
#: ``c0 X + c1 Y + c2 X^2 + c3 Y^2 + c4 X Y`` with ``X = x - 400``, ``Y = y -
#: 400`` detector pixels, waves at 547 nm, V2/V3 frame: "field dependent
#: aberration coefficients" of ``wfpc2pc1.pup`` ... ``wfpc2wf4.pup`` (July 2000).
TINYTIM_FIELD = {
    1: ((-3.647e-05, -4.174e-05, 3.393e-08, 1.321e-07, -1.105e-07),
        (-2.308e-06, 6.309e-06, 2.952e-08, 5.241e-08, -1.205e-07),
        (7.829e-06, -4.103e-06, -4.270e-08, -1.701e-08, 5.257e-09),
        (3.861e-05, -2.058e-05, 1.469e-08, 7.179e-09, -2.700e-08),
        (-3.187e-05, -2.102e-05, -3.333e-09, 5.676e-09, -1.908e-08)),
    2: ((-9.899e-06, 8.478e-06, 6.295e-08, 5.664e-09, 1.291e-07),
        (1.742e-05, 1.807e-06, 3.466e-08, -2.910e-08, 6.772e-07),
        (2.118e-05, 2.674e-05, 1.746e-07, -1.117e-07, -3.376e-08),
        (-7.265e-05, -4.581e-05, 1.261e-09, 1.186e-07, -6.130e-08),
        (-1.522e-04, 1.223e-04, 4.185e-09, -1.684e-07, -8.320e-08)),
    3: ((1.584e-06, -2.775e-05, 1.972e-08, -6.270e-08, 1.775e-08),
        (1.096e-05, -2.484e-05, 5.530e-09, -2.153e-08, -5.346e-07),
        (4.182e-05, 1.627e-05, -3.003e-08, 1.052e-07, 6.792e-08),
        (-8.826e-05, 1.007e-04, 1.117e-07, 7.804e-08, -1.329e-08),
        (3.692e-05, 3.866e-05, -7.602e-08, -2.768e-08, 7.510e-08)),
    4: ((-2.328e-05, -1.990e-05, -7.684e-08, 5.366e-08, -1.595e-08),
        (-7.958e-06, -2.994e-06, -2.155e-08, -4.326e-08, 4.981e-07),
        (3.109e-06, -6.446e-06, 1.691e-07, -3.033e-07, 1.154e-07),
        (4.718e-05, 4.663e-05, -9.379e-09, 7.484e-08, 7.673e-08),
        (1.139e-04, -9.410e-05, -3.409e-10, -5.849e-08, -1.439e-08)),
}
#: Origin of X, Y in the field dependence, detector pixels (Tiny Tim ``zernike.c``).
FIELD_ORIGIN_PX = 400.0

#: WFPC2 CCD pixel scattering function (charge diffusion), ``.pup`` files.
CHARGE_DIFFUSION_KERNEL = np.array([[0.0125, 0.05, 0.0125],
                                    [0.0500, 0.75, 0.0500],
                                    [0.0125, 0.05, 0.0125]])

N_ZERNIKE = 22


def _check_chip(chip):
    if chip not in TINYTIM_ZERNIKES:
        msg = f"chip={chip!r}: not a WFPC2 chip (1 = PC1, 2-4 = WF2-WF4)"
        raise DataError(msg)
    return int(chip)


def tinytim_zernikes(chip, x, y, focus_um=0.0):
    """Tiny Tim's Zernike coefficients at chip positions, in its own frame.

    Parameters
    ----------
    chip : int
        1 (PC1) to 4 (WF4).
    x, y : array_like
        Detector positions, 0-based pixels, (x, y) order.
    focus_um : float
        Secondary-mirror despace, microns (the paper's focus values are -1.5,
        +2.0 and -5.0).

    Returns
    -------
    ndarray, shape ``x.shape + (23,)``
        Index ``j`` holds Tiny Tim's ``Zj`` (index 0 unused), waves RMS at
        547 nm, V2/V3 frame (Z5 = 0 deg astigmatism, Z7 = V2 coma, ...).
    """
    chip = _check_chip(chip)
    x, y = np.broadcast_arrays(np.asarray(x, float), np.asarray(y, float))
    X, Y = x - FIELD_ORIGIN_PX, y - FIELD_ORIGIN_PX
    monomials = np.stack([X, Y, X * X, Y * Y, X * Y], axis=-1)
    z = np.zeros(x.shape + (N_ZERNIKE + 1,))
    z[..., 1:] = TINYTIM_ZERNIKES[chip]
    z[..., 4:9] += monomials @ np.asarray(TINYTIM_FIELD[chip]).T
    z[..., 4] += FOCUS_WAVES_PER_UM * focus_um
    return z


def _rotate_pair(a, b, m, t):
    """Coefficients of ``a cos(m p) + b sin(m p)`` after the clockwise
    rotation ``W(p) = W0(p + t)`` (Tiny Tim ``Rotate``)."""
    c, s = np.cos(m * t), np.sin(m * t)
    return a * c + b * s, b * c - a * s


def chip_frame_aberrations(chip, x, y, focus_um=0.0, wavelength_nm=DEFAULT_WAVELENGTH_NM,
                           extra_aberrations=None):
    """GalSim (Noll) aberrations of the WFPC2 PSF in the detector frame.

    Parameters
    ----------
    chip : int
        1 (PC1) to 4 (WF4).
    x, y : array_like
        Detector positions, 0-based pixels, (x, y) order.
    focus_um : float
        Secondary-mirror despace, microns.
    wavelength_nm : float
        Wavelength the coefficients are scaled to, nm.
    extra_aberrations : dict of int -> float or array_like, optional
        Additional Noll coefficients *in the detector frame*, waves RMS at
        547 nm (broadcast against ``x``), e.g. ``{5: 0.01}``.  This is how
        the star fields get PSF terms the Tiny Tim model lacks.

    Returns
    -------
    ndarray, shape ``x.shape + (23,)``
        ``galsim.OpticalPSF(aberrations=...)`` arrays: index ``j`` is Noll
        ``Zj`` in waves RMS at ``wavelength_nm`` (index 0 unused), for a
        pupil seen in the detector frame (see the module docstring for the
        frame change).
    """
    chip = _check_chip(chip)
    tt = tinytim_zernikes(chip, x, y, focus_um)
    t = np.deg2rad(CAMERA_ROTATION_DEG[chip])
    out = np.zeros_like(tt)
    # Unrotated array frame (V2 on rows): see the module docstring.
    pairs = {1: (tt[..., 8], tt[..., 7]),      # (cos p, sin p) coma
             2: (-tt[..., 5], tt[..., 6]),     # (cos 2p, sin 2p) astigmatism
             3: (-tt[..., 10], -tt[..., 9])}   # (cos 3p, sin 3p) clover
    noll = {1: (8, 7), 2: (6, 5), 3: (10, 9)}
    for m, (a, b) in pairs.items():
        a, b = _rotate_pair(a, b, m, t)
        out[..., noll[m][0]], out[..., noll[m][1]] = a, b
    for j in (4, 11, 22):  # rotationally symmetric terms
        out[..., j] = tt[..., j]
    for j in range(12, 22):  # zero in every WFPC2 table; kept only if ever non-zero
        if np.any(tt[..., j] != 0):
            msg = f"Tiny Tim Z{j} is non-zero for chip {chip}: frame change not implemented"
            raise NotImplementedError(msg)
    for j, value in (extra_aberrations or {}).items():
        if not 2 <= int(j) <= N_ZERNIKE:
            msg = f"extra_aberrations: Noll index {j} outside 2..{N_ZERNIKE}"
            raise DataError(msg)
        out[..., int(j)] += np.asarray(value, float)
    return out * (TINYTIM_WAVELENGTH_NM / wavelength_nm)


def lam_over_diam_px(chip, wavelength_nm=DEFAULT_WAVELENGTH_NM):
    """lambda / D in the chip's pixels (0.690 WF px at 800 nm)."""
    rad = wavelength_nm * 1e-9 / HST_DIAMETER_M
    return np.rad2deg(rad) * 3600.0 / PIXEL_SCALE_ARCSEC[_check_chip(chip)]


#: GalSim's pupil sampling ``(oversampling, pad_factor)``: the defaults
#: (accurate: weighted e within ~1e-4 of a 2x finer pupil) and a coarse,
#: ~10x faster setting (e within ~1e-3) for tests of the machinery.
PUPIL_SAMPLING = {False: (1.5, 1.5), True: (1.0, 1.0)}


@lru_cache(maxsize=8)
def _optical_psf(chip, wavelength_nm, aberrations, fast=False):
    oversampling, pad_factor = PUPIL_SAMPLING[bool(fast)]
    return galsim.OpticalPSF(
        lam_over_diam=lam_over_diam_px(chip, wavelength_nm), aberrations=list(aberrations),
        annular_zernike=True, obscuration=OBSCURATION, nstruts=4, strut_thick=STRUT_THICK,
        strut_angle=-CAMERA_ROTATION_DEG[chip] * galsim.degrees,
        oversampling=oversampling, pad_factor=pad_factor)


def _as_wavelengths(wavelength_nm, weights):
    waves = np.atleast_1d(np.asarray(wavelength_nm, float))
    if weights is None:
        weights = np.full(waves.size, 1.0 / waves.size)
    weights = np.atleast_1d(np.asarray(weights, float))
    if weights.shape != waves.shape or np.any(weights < 0) or weights.sum() <= 0:
        msg = f"weights={weights!r}: need one non-negative weight per wavelength {waves!r}"
        raise DataError(msg)
    return waves, weights / weights.sum()


def wfpc2_psf(chip, x, y, focus_um=-1.5, wavelength_nm=DEFAULT_WAVELENGTH_NM, weights=None,
              extra_aberrations=None, flux=1.0, fast=False):
    """The optical PSF of a WFPC2 chip at one position, as a GalSim profile.

    Parameters
    ----------
    chip : int
        1 (PC1) to 4 (WF4).
    x, y : float
        Detector position, 0-based pixels, (x, y) order.
    focus_um : float
        Secondary-mirror despace, microns (default -1.5, the Survey Strip's).
    wavelength_nm : float or sequence of float
        Wavelength(s), nm (default 800, F814W effective).  Several give a
        polychromatic PSF, the ``weights``-weighted sum.
    weights : sequence of float, optional
        Relative photon weights per wavelength (default equal).
    extra_aberrations : dict of int -> float, optional
        Extra Noll terms in the detector frame, waves RMS at 547 nm.
    flux : float
        Total flux.
    fast : bool
        Coarser pupil sampling (:data:`PUPIL_SAMPLING`), ~10x faster, for tests.

    Returns
    -------
    galsim.GSObject
        The PSF in *pixel* units (``scale=1`` means one chip pixel), without
        the pixel response and charge diffusion, so callers can convolve it
        with sources and draw with ``method="auto"``.  Built objects are
        cached (a GalSim ``OpticalPSF`` takes ~0.1 s).

    Notes
    -----
    The model and its frames are described in the module docstring.
    """
    waves, weights = _as_wavelengths(wavelength_nm, weights)
    parts = []
    for wave, weight in zip(waves, weights):
        aber = chip_frame_aberrations(chip, x, y, focus_um, wave, extra_aberrations)
        # Rounding keeps the cache useful for repeated positions without
        # changing the PSF (1e-7 waves is far below any effect).
        key = tuple(np.round(aber, 7).tolist())
        parts.append(_optical_psf(int(chip), float(wave), key, bool(fast)).withFlux(flux * weight))
    return parts[0] if len(parts) == 1 else galsim.Sum(parts)


def charge_diffusion(image, kernel=CHARGE_DIFFUSION_KERNEL):
    """Convolve an image with the WFPC2 3x3 charge-diffusion kernel.

    Parameters
    ----------
    image : array_like, shape (ny, nx)
        Pixel-integrated image, ``image[y, x]``.
    kernel : ndarray, shape (3, 3)
        Kernel (default Tiny Tim's WFPC2 pixel scattering function; sums to 1).

    Returns
    -------
    ndarray
        Same shape; charge that would leave the array through its edge is lost.
    """
    image = np.asarray(image, float)
    padded = np.pad(image, 1)
    out = np.zeros_like(image)
    ny, nx = image.shape
    for dy in range(3):
        for dx in range(3):
            out += kernel[dy, dx] * padded[2 - dy:2 - dy + ny, 2 - dx:2 - dx + nx]
    return out


def draw_psf_stamp(chip, x, y, focus_um=-1.5, wavelength_nm=DEFAULT_WAVELENGTH_NM, weights=None,
                   extra_aberrations=None, size=25, offset=(0.0, 0.0), jacobian=None,
                   flux=1.0, diffusion=True):
    """A pixelised WFPC2 PSF stamp: optics, pixel response, charge diffusion.

    Parameters
    ----------
    chip, x, y, focus_um, wavelength_nm, weights, extra_aberrations
        As :func:`wfpc2_psf`.
    size : int
        Stamp side, pixels (odd sizes put the centre on a pixel).
    offset : (float, float)
        Sub-pixel position of the PSF centre relative to the stamp's central
        pixel ``(size // 2, size // 2)``, pixels, (x, y) order.
    jacobian : array_like, shape (2, 2), optional
        Local camera-distortion Jacobian ``dx'/dx = I + phi`` applied to the
        profile (index 0 = x), e.g. ``I + ksbcore.wfpc2.distortion_matrix(...)``.
    flux : float
        Total flux before the stamp truncation.
    diffusion : bool
        Apply :func:`charge_diffusion`.

    Returns
    -------
    ndarray, shape (size, size)
        ``stamp[y, x]``; the PSF centre is at ``(size // 2 + offset[0],
        size // 2 + offset[1])`` in stamp pixels.
    """
    psf = wfpc2_psf(chip, x, y, focus_um, wavelength_nm, weights, extra_aberrations, flux)
    if jacobian is not None:
        psf = apply_jacobian(psf, jacobian)
    image = galsim.ImageD(size, size, scale=1.0)
    image.setOrigin(0, 0)
    centre = galsim.PositionD(size // 2 + offset[0], size // 2 + offset[1])
    psf.drawImage(image=image, method="auto", center=centre)
    stamp = image.array.copy()
    return charge_diffusion(stamp) if diffusion else stamp


def apply_jacobian(profile, jacobian):
    """Distort a GalSim profile by the local Jacobian ``A = dx'/dx`` (index 0 = x).

    A point at offset ``d`` from the centre moves to ``A d``: the image of
    the profile as the camera makes it (eq:deltax, eq:phi_def with
    ``A = I + phi``).  The flux is kept (the camera moves light, it does not
    make any), which ``galsim.Transform`` alone would scale by ``det A``.
    """
    a = np.asarray(jacobian, float).reshape(2, 2)
    det = a[0, 0] * a[1, 1] - a[0, 1] * a[1, 0]
    return profile.transform(a[0, 0], a[0, 1], a[1, 0], a[1, 1]) / abs(det)


class PSFState:
    """A state of the telescope and camera: focus plus terms Tiny Tim lacks.

    The real WFPC2 PSF differs from the Tiny Tim model and changes within
    days (the paper's M4 and NGC 6572 stars, section "Globular Clusters").
    Two physical knobs model that here:

    * ``focus_um``: secondary-mirror despace (orbital "breathing" and the
      slow desorption drift move it by microns, fig:focus);
    * ``radial_astig_waves``: a third-order (Seidel-like) astigmatism about
      the chip centre, ``W = A (r / 400 px)^2 cos 2(p - p_pos)`` in the pupil,
      i.e. Noll ``Z6 += A (X^2 - Y^2) / 400^2`` and ``Z5 += A 2 X Y / 400^2``
      with ``X, Y`` the offsets from the chip centre
      (:data:`~ksbcore.conventions.CHIP_CENTER`), waves RMS at 547 nm in the
      detector frame.  Combined with the chips' defocus it makes a radial
      (``A < 0``) or tangential (``A > 0``) PSF pattern that grows with
      radius, which changes the mean rotated ellipticity ``<e1r>``;
    * ``astig_waves``: optional constant ``(Z5, Z6)``, detector frame, waves
      at 547 nm.

    Parameters
    ----------
    name : str
        Label, e.g. ``"M4"``.
    focus_um : float
        Microns of secondary-mirror despace.
    radial_astig_waves : float
        ``A`` above, waves RMS at 547 nm at 400 px from the chip centre.
    astig_waves : (float, float)
        Constant ``(Z5, Z6)``, waves RMS at 547 nm.
    fast : bool
        Build the PSFs with the coarse pupil sampling (tests only).
    """

    def __init__(self, name, focus_um=-1.5, radial_astig_waves=0.0, astig_waves=(0.0, 0.0), fast=False):
        self.fast = bool(fast)
        self.name = str(name)
        self.focus_um = float(focus_um)
        self.radial_astig_waves = float(radial_astig_waves)
        self.astig_waves = (float(astig_waves[0]), float(astig_waves[1]))

    def __repr__(self):
        return (f"PSFState({self.name!r}, focus_um={self.focus_um}, "
                f"radial_astig_waves={self.radial_astig_waves}, astig_waves={self.astig_waves})")

    def as_dict(self):
        """The state as plain numbers (for manifests and truth tables)."""
        return {"psf_state": self.name, "focus_um": self.focus_um,
                "radial_astig_waves": self.radial_astig_waves,
                "astig_z5_waves": self.astig_waves[0], "astig_z6_waves": self.astig_waves[1]}

    def extra_aberrations(self, x, y):
        """Extra Noll terms at detector position ``(x, y)`` (0-based pixels),
        detector frame, waves RMS at 547 nm, for :func:`wfpc2_psf`."""
        X, Y = float(x) - CHIP_CENTER[0], float(y) - CHIP_CENTER[1]
        a = self.radial_astig_waves / RADIAL_ASTIG_RADIUS_PX ** 2
        extra = {5: a * 2.0 * X * Y + self.astig_waves[0], 6: a * (X * X - Y * Y) + self.astig_waves[1]}
        return {j: v for j, v in extra.items() if v != 0.0}

    def psf(self, chip, x, y, wavelength_nm=DEFAULT_WAVELENGTH_NM, weights=None, flux=1.0):
        """:func:`wfpc2_psf` at ``(x, y)`` in this state."""
        return wfpc2_psf(chip, x, y, self.focus_um, wavelength_nm, weights,
                         self.extra_aberrations(x, y), flux, self.fast)

    def with_fast(self, fast=True):
        """A copy with the coarse (``fast=True``) or accurate pupil sampling."""
        return PSFState(self.name, self.focus_um, self.radial_astig_waves, self.astig_waves, fast)


#: Radius at which :class:`PSFState` quotes its radial astigmatism, pixels.
RADIAL_ASTIG_RADIUS_PX = 400.0
