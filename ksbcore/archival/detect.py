"""Sky, noise and source detection on a combined chip, with ``sep``.

``sep`` is SExtractor's detection and photometry as a library (Barbary
2016); the paper's catalogue came from FOCAS with "two contiguous pixels
more than 3 sigma above the sky" (section "Survey Strip").  Here: the image
convolved with a circular Gaussian of :data:`DETECT_KERNEL_SIGMA_PX` (a
filter matched to the WFPC2 PSF, the smallest source; FWHM 2.4 WF px), then
pixels of the filtered image above ``thresh`` times *its* noise (the pixel
noise times ``sqrt(sum k^2)`` of the unit-sum kernel ``k``), at least
``minarea`` of them, multi-threshold deblending (32 levels, contrast 0.005)
and cleaning.  The simulated sample data's curated catalogues used sep's
3x3 kernel at 1.5 pixel sigma, i.e. 4.0 sigma of its filtered noise: the
wider kernel at 3.5 sigma finds more of the faint galaxies of a CR-split
pair (whose noise is higher than one long exposure's) at the same purity
(``python benchmarks/archival.py``).  The detection area ``area`` (pixels
above the threshold) is the ``A`` of the weight rule ``omega = max(2,
sqrt(A / pi))`` (section "w_choice").
"""

import numpy as np
from astropy.table import Table

from ..errors import KsbcoreError

try:
    import sep
except ImportError:  # pragma: no cover - sep is a dependency; say so plainly if it is missing
    sep = None

__all__ = ["sky_and_noise", "detect", "detection_kernel", "DETECT_THRESH", "DETECT_MINAREA",
           "DETECT_KERNEL_SIGMA_PX"]

#: Detection threshold, sigmas of the noise of the filtered image.
DETECT_THRESH = 3.5
#: Fewest pixels above the threshold.
DETECT_MINAREA = 5
#: Sigma of the Gaussian detection filter, px (the WF PSF core after charge
#: diffusion has sigma ~0.8-1 px).
DETECT_KERNEL_SIGMA_PX = 1.0


def detection_kernel(sigma_px=DETECT_KERNEL_SIGMA_PX):
    """Circular Gaussian of ``sigma_px`` on a ``(2 ceil(3 sigma) + 1)^2`` grid,
    normalised to unit sum."""
    if not sigma_px > 0:
        raise KsbcoreError(f"detection kernel sigma {sigma_px} px: must be positive")
    r = int(np.ceil(3.0 * sigma_px))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    k = np.exp(-0.5 * (xx ** 2 + yy ** 2) / sigma_px ** 2)
    return k / k.sum()


def _need_sep():
    if sep is None:
        raise KsbcoreError("ksbcore prepare needs sep (pip install sep)")


def sky_and_noise(image, mask=None, iterations=3, clip=3.0):
    """Sky level and pixel-noise rms of a chip, image units.

    The median and 1.4826 x the median absolute deviation of the unmasked,
    finite pixels, repeated ``iterations`` times without the pixels more than
    ``clip`` sigma from the sky (the objects).

    Returns
    -------
    sky, sigma : float
        NaN when no pixel is usable.
    """
    values = np.asarray(image, float)
    good = np.isfinite(values)
    if mask is not None:
        good &= ~np.asarray(mask, bool)
    sample = values[good]
    if sample.size < 10:
        return float("nan"), float("nan")
    sky = np.median(sample)
    sigma = 1.4826 * np.median(np.abs(sample - sky))
    for _ in range(iterations):
        kept = sample[np.abs(sample - sky) < clip * sigma] if sigma > 0 else sample
        if kept.size < 10:
            break
        sky = np.median(kept)
        sigma = 1.4826 * np.median(np.abs(kept - sky))
    return float(sky), float(sigma)


def detect(image, noise, mask=None, exptime_s=1.0, zeropoint_mag=np.nan, thresh=DETECT_THRESH,
           minarea=DETECT_MINAREA, kernel_sigma_px=DETECT_KERNEL_SIGMA_PX):
    """Detect and measure sources on a sky-subtracted chip.

    Parameters
    ----------
    image : ndarray
        Sky-subtracted DN, ``image[y, x]``; masked pixels may hold anything.
    noise : float or ndarray
        Pixel noise rms, DN: one value, or one per pixel (the threshold of
        each filtered pixel is then ``thresh`` times the filtered noise of its
        own pixel).
    mask : ndarray of bool, optional
        Pixels not to detect on (bad, no data).
    thresh : float
        Threshold, sigmas of the filtered image's noise.
    minarea : int
    kernel_sigma_px : float
        Sigma of the Gaussian filter (:func:`detection_kernel`), px.
    exptime_s, zeropoint_mag : float
        For ``mag = zeropoint - 2.5 log10(flux / exptime)`` (NaN zero point:
        instrumental magnitude with zero point 0).

    Returns
    -------
    catalogue : Table
        One row per detection: ``x, y`` (0-based pixels, centres on
        integers), ``area`` (detection area, px^2), ``flux`` and ``flux_err``
        (Kron, 2.5 Kron radii, DN), ``snr``, ``mag``, ``r50`` (half-light
        radius, px), ``peak`` (DN), ``sharp`` (:func:`_sharpness`), ``xpeak, ypeak`` (its
        brightest pixel),
        ``a, b, theta`` (isophotal shape),
        ``sep_flag``.
    segmentation : ndarray of int
        sep's segmentation map (0 = sky; object ``k`` is row ``k - 1``).
    """
    _need_sep()
    data = np.ascontiguousarray(np.where(np.isfinite(image), image, 0.0), dtype=np.float64)
    m = None if mask is None else np.ascontiguousarray(mask, dtype=bool)
    if np.ndim(noise) == 0:
        if not (noise > 0):
            return _empty(), np.zeros(data.shape, np.int32)
        err = float(noise)
    else:
        err = np.ascontiguousarray(np.where(np.isfinite(noise) & (noise > 0), noise, np.nanmax(noise)),
                                   dtype=np.float64)
    kernel = detection_kernel(kernel_sigma_px)
    # sep compares the filtered image with thresh x the *pixel* noise ("conv" filter): the filtered noise
    # is sqrt(sum k^2) of it
    pixel_thresh = float(thresh) * float(np.sqrt(np.sum(kernel ** 2)))
    objects, segmap = sep.extract(data, pixel_thresh, err=err, mask=m, minarea=minarea, filter_kernel=kernel,
                                  filter_type="conv", deblend_nthresh=32, deblend_cont=0.005, clean=True,
                                  segmentation_map=True)
    if len(objects) == 0:
        return _empty(), segmap
    x, y, theta = (objects[k].astype(float) for k in ("x", "y", "theta"))
    a, b = np.maximum(objects["a"].astype(float), 0.5), np.maximum(objects["b"].astype(float), 0.5)
    # sep's float32 theta of pi/2 is a hair above pi/2 in float64, which its apertures refuse
    theta = np.clip(theta, -np.pi / 2, np.pi / 2)
    kron, kflag = sep.kron_radius(data, x, y, a, b, theta, 6.0, mask=m)
    kron = np.where(np.isfinite(kron) & (kron > 0), kron, 2.5)
    flux, flux_err, fflag = sep.sum_ellipse(data, x, y, a, b, theta, 2.5 * np.maximum(kron, 1.4), err=err,
                                            mask=m, subpix=1)
    r50, rflag = sep.flux_radius(data, x, y, 6.0 * a, 0.5, normflux=np.where(flux > 0, flux, 1.0), mask=m, subpix=5)
    sharp = _sharpness(data, objects["xpeak"], objects["ypeak"])
    with np.errstate(invalid="ignore", divide="ignore"):
        zp = zeropoint_mag if np.isfinite(zeropoint_mag) else 0.0
        mag = np.where(flux > 0, zp - 2.5 * np.log10(flux / exptime_s), np.nan)
        snr = np.where(flux_err > 0, flux / flux_err, np.nan)
    catalogue = Table({"x": x, "y": y, "area": objects["npix"].astype(int), "flux": flux, "flux_err": flux_err,
                       "snr": snr, "mag": mag, "r50": np.asarray(r50, float), "peak": objects["peak"].astype(float),
                       "sharp": sharp, "xpeak": objects["xpeak"].astype(int), "ypeak": objects["ypeak"].astype(int),
                       "a": a, "b": b, "theta": theta,
                       "sep_flag": (objects["flag"] | kflag | fflag | rflag).astype(int)})
    catalogue["x"].unit = catalogue["y"].unit = catalogue["r50"].unit = "pix"
    return catalogue, segmap


def _sharpness(data, xpeak, ypeak):
    """Brightest pixel over the sum of the 3 x 3 pixels about it: ~1 for a
    single hot pixel or cosmic-ray residual, at most ~0.5 for the WFPC2 PSF
    (charge diffusion alone keeps 0.75 in the central pixel of a point
    source, and the optics spread the rest), less for galaxies.  Unlike a
    half-light radius it does not depend on the flux of neighbours, so it
    also catches a hot pixel deblended from a star beside it."""
    ny, nx = data.shape
    ix, iy = np.clip(np.asarray(xpeak, int), 1, nx - 2), np.clip(np.asarray(ypeak, int), 1, ny - 2)
    box = sum(data[iy + dy, ix + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(box > 0, data[iy, ix] / box, np.nan)


def _empty():
    return Table(names=("x", "y", "area", "flux", "flux_err", "snr", "mag", "r50", "peak", "sharp", "xpeak", "ypeak",
                        "a", "b", "theta", "sep_flag"),
                 dtype=(float, float, int, float, float, float, float, float, float, float, int, int, float, float,
                        float, int))
