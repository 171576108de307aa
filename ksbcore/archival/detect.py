"""Sky, noise and source detection on a combined chip, with ``sep``.

``sep`` is SExtractor's detection and photometry as a library (Barbary
2016); the paper's catalogue came from FOCAS with "two contiguous pixels
more than 3 sigma above the sky" (section "Survey Strip").  Here:

- the matched-filter S/N map (:func:`snr_map`) of the image through a
  circular Gaussian of :data:`DETECT_KERNEL_SIGMA_PX` (matched to the WFPC2
  PSF, the smallest source; FWHM 2.4 WF px), each pixel weighted by its own
  inverse variance: where cosmic-ray rejection left one exposure of a pair
  the noise is sqrt(2) higher, and with one noise for the whole chip its
  fluctuations there passed for sources;
- pixels of that map above ``thresh`` (:data:`DETECT_THRESH`), at least
  ``minarea`` of them, multi-threshold deblending (32 levels, contrast
  :data:`DEBLEND_CONTRAST`) and cleaning;
- the weight rule's area ``A`` of ``omega = max(2, sqrt(A / pi))`` (section
  "w_choice") at a fixed isophote, :func:`isophotal_area`: the isophote of
  SExtractor's defaults, which the curated sample-data catalogues used, so
  that the detection filter and threshold chosen to find faint galaxies do
  not widen the bright ones' weights (and stamps: a 5 omega stamp of a
  galaxy's detection isophote at ~1 pixel sigma crossed the chip edge or a
  saturated star's masks for 17 more of the simulated strip's galaxies,
  ``python benchmarks/archival.py``).

The simulated sample data's curated catalogues used sep's 3x3 kernel at 1.5
pixel sigma (4.0 sigma of its filtered noise) on one 2800 s image; a
CR-split pair is noisier (read noise twice, the rejected pixels), which the
PSF-matched filter makes up for.
"""

import numpy as np
from astropy.table import Table
from scipy.ndimage import convolve, convolve1d

from ..errors import KsbcoreError

try:
    import sep
except ImportError:  # pragma: no cover - sep is a dependency; say so plainly if it is missing
    sep = None

__all__ = ["sky_and_noise", "detect", "detection_kernel", "snr_map", "isophotal_area", "DEBLEND_CONTRAST",
           "DETECT_THRESH", "DETECT_MINAREA", "DETECT_KERNEL_SIGMA_PX", "DETECT_WIDE_KERNEL_SIGMA_PX",
           "DETECT_WIDE_THRESH", "DEBLEND_NTHRESH", "AREA_ISOPHOTE_SIGMA", "AREA_KERNEL"]

#: Detection threshold, sigmas of the S/N map (:func:`snr_map`).
DETECT_THRESH = 3.5
#: Sigma of the second detection filter, px: matched to the faint galaxies
#: the lensing sample needs (d' > 1 px, half-light radii 2-4 px), which the
#: PSF-matched filter finds at lower S/N than their own size would give.
DETECT_WIDE_KERNEL_SIGMA_PX = 2.0
#: Its threshold, sigmas of its S/N map: the same false-detection rate in
#: pure noise as :data:`DETECT_THRESH` in the PSF-matched map (a smoother
#: map has fewer but larger noise peaks, which ``minarea`` no longer
#: removes: ~2 per 800 x 800 chip each, tests/test_archival_units.py).
DETECT_WIDE_THRESH = 4.0
#: Fewest pixels above the threshold.
DETECT_MINAREA = 5
#: Sigma of the Gaussian detection filter, px (the WF PSF core after charge
#: diffusion has sigma ~0.8-1 px).
DETECT_KERNEL_SIGMA_PX = 1.0
#: sep's deblending contrast: the faintest fraction of a composite's flux
#: split off as its own object.  The galaxy catalogue spans I ~ 18.5 to the
#: magnitude limit 26 (:data:`ksbcore.archival.prepare.MAG_LIMIT`), 7.5 mag:
#: a galaxy at the limit beside the brightest holds 10^(-0.4 x 7.5) = 0.001
#: of their flux.  (SExtractor's default 0.005 merged galaxies 5.75 mag
#: fainter than a neighbour into it.)
DEBLEND_CONTRAST = 0.001
#: sep's deblending levels between the threshold and each composite's peak.
DEBLEND_NTHRESH = 32
#: The isophote of the weight rule's area: pixels whose image filtered with
#: :data:`AREA_KERNEL` is above this many *pixel* sigmas (SExtractor's and
#: sep's defaults, ``DETECT_THRESH = 1.5`` with ``default.conv``: the
#: curated catalogues' areas).
AREA_ISOPHOTE_SIGMA = 1.5
#: SExtractor's ``default.conv`` (3 x 3 pyramid), normalised to unit sum.
AREA_KERNEL = np.array([[1.0, 2.0, 1.0], [2.0, 4.0, 2.0], [1.0, 2.0, 1.0]]) / 16.0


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
           minarea=DETECT_MINAREA, kernel_sigma_px=DETECT_KERNEL_SIGMA_PX, deblend_cont=DEBLEND_CONTRAST,
           isophote_noise=None, wide_kernel_sigma_px=DETECT_WIDE_KERNEL_SIGMA_PX, wide_thresh=DETECT_WIDE_THRESH):
    """Detect and measure sources on a sky-subtracted chip.

    Detection is on the matched-filter S/N map (:func:`snr_map`) of the
    image through :func:`detection_kernel`, with the noise of each pixel:
    pixels where a cosmic ray left one exposure of a CR-split pair count
    half, bad ones not at all, so that ``thresh`` is the same false-detection
    rate everywhere.  Measurements (fluxes, radii, sharpness, the weight
    rule's area) are on the image itself.

    Parameters
    ----------
    image : ndarray
        Sky-subtracted DN, ``image[y, x]``; masked pixels may hold anything.
    noise : float or ndarray
        Pixel noise rms, DN: one value, or one per pixel.
    mask : ndarray of bool, optional
        Pixels not to detect on (bad, no data): no weight in the filter.
    thresh : float
        Threshold, sigmas of the S/N map.
    minarea : int
        Fewest pixels above it.
    kernel_sigma_px : float
        Sigma of the Gaussian filter (:func:`detection_kernel`), px.
    wide_kernel_sigma_px, wide_thresh : float
        The second S/N map, matched to faint galaxies larger than the PSF,
        and its threshold: its sources outside every detection of the first
        are added (None: one map).
    deblend_cont : float
        sep's deblending contrast (:data:`DEBLEND_CONTRAST`).
    isophote_noise : float, optional
        Pixel noise of the weight rule's isophote (:func:`isophotal_area`),
        DN: the sky noise where every exposure counts.  Default: ``noise``,
        or its median for a map.
    exptime_s, zeropoint_mag : float
        For ``mag = zeropoint - 2.5 log10(flux / exptime)`` (NaN zero point:
        instrumental magnitude with zero point 0).

    Returns
    -------
    catalogue : Table
        One row per detection: ``x, y`` (0-based pixels, centres on
        integers; barycentres of the S/N map over the object's pixels),
        ``area`` (the weight rule's isophotal area, :func:`isophotal_area`,
        px^2), ``npix`` (pixels above the detection threshold), ``flux`` and
        ``flux_err`` (Kron, 2.5 Kron radii, DN), ``snr``, ``mag``, ``r50``
        (half-light radius, px), ``peak`` (DN at ``xpeak, ypeak``, the
        S/N map's peak), ``sharp`` (:func:`_sharpness`), ``a, b, theta``
        (isophotal shape of the S/N map), ``sep_flag``.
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
        sigma = np.full(data.shape, err)
    else:
        good = np.isfinite(noise) & (noise > 0)
        if not good.any():
            return _empty(), np.zeros(data.shape, np.int32)
        sigma = np.where(good, noise, np.inf)
        err = np.ascontiguousarray(np.where(good, noise, np.max(np.asarray(noise)[good])), dtype=np.float64)
    if isophote_noise is None:
        isophote_noise = float(np.median(err)) if np.ndim(err) else err
    weight = 1.0 / sigma ** 2
    if m is not None:
        weight[m] = 0.0
    objects, segmap = _extract(data, weight, m, kernel_sigma_px, thresh, minarea, deblend_cont)
    if wide_kernel_sigma_px is not None:
        wide, wide_segmap = _extract(data, weight, m, wide_kernel_sigma_px, wide_thresh, minarea, deblend_cont)
        objects, segmap = _add_outside(objects, segmap, wide, wide_segmap)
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
    xpeak, ypeak = objects["xpeak"].astype(int), objects["ypeak"].astype(int)
    sharp = _sharpness(data, xpeak, ypeak)
    with np.errstate(invalid="ignore", divide="ignore"):
        zp = zeropoint_mag if np.isfinite(zeropoint_mag) else 0.0
        mag = np.where(flux > 0, zp - 2.5 * np.log10(flux / exptime_s), np.nan)
        snr_kron = np.where(flux_err > 0, flux / flux_err, np.nan)
    area = isophotal_area(data, segmap, isophote_noise, len(objects), mask=m)
    catalogue = Table({"x": x, "y": y, "area": area, "npix": objects["npix"].astype(int), "flux": flux,
                       "flux_err": flux_err, "snr": snr_kron, "mag": mag, "r50": np.asarray(r50, float),
                       "peak": data[ypeak, xpeak], "sharp": sharp, "xpeak": xpeak, "ypeak": ypeak,
                       "a": a, "b": b, "theta": theta,
                       "sep_flag": (objects["flag"] | kflag | fflag | rflag).astype(int)})
    catalogue["x"].unit = catalogue["y"].unit = catalogue["r50"].unit = "pix"
    return catalogue, segmap


def _extract(data, weight, mask, kernel_sigma_px, thresh, minarea, deblend_cont):
    snr = np.ascontiguousarray(snr_map(data, weight, detection_kernel(kernel_sigma_px)))
    return sep.extract(snr, float(thresh), err=1.0, mask=mask, minarea=minarea, filter_kernel=None,
                       deblend_nthresh=DEBLEND_NTHRESH, deblend_cont=deblend_cont, clean=True, segmentation_map=True)


def _add_outside(objects, segmap, extra, extra_segmap):
    """``objects`` and the ``extra`` objects whose barycentre pixel is in no
    segment of ``objects``; the segmentation map with the added objects'
    pixels that no object of ``objects`` holds."""
    ny, nx = segmap.shape
    ix = np.clip(np.rint(extra["x"]).astype(int), 0, nx - 1)
    iy = np.clip(np.rint(extra["y"]).astype(int), 0, ny - 1)
    added = segmap[iy, ix] == 0
    if not added.any():
        return objects, segmap
    label = np.zeros(len(extra) + 1, segmap.dtype)
    label[1:][added] = len(objects) + 1 + np.arange(int(added.sum()))
    combined = np.where((segmap == 0) & (extra_segmap > 0), label[extra_segmap], segmap)
    return np.concatenate([objects, extra[added]]), combined


def snr_map(image, weight, kernel):
    """Matched-filter S/N of a source of profile ``kernel`` at each pixel.

    ``sum k I w / sqrt(sum k^2 w)`` over the kernel's footprint, with ``w``
    the inverse variance of each pixel (0: not used): in pure noise a
    unit-variance Gaussian field whatever the weights, so one threshold is
    one false-detection rate over the whole chip (SExtractor's and sep's
    "matched" filter, Bertin 2001; outside the image nothing).

    Parameters
    ----------
    image, weight : ndarray
        DN and 1/DN^2.
    kernel : ndarray
        Unit-sum, odd-sided.

    Returns
    -------
    ndarray
        0 where no weighted pixel is within the kernel.
    """
    num = _convolve(np.asarray(image, float) * weight, kernel)
    den = _convolve(np.asarray(weight, float), kernel ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, num / np.sqrt(den), 0.0)


def _convolve(image, kernel):
    """``image`` convolved with ``kernel`` (zero outside), as two 1-D passes
    when the kernel is an outer product (a Gaussian: 2 x 13 instead of 13^2
    operations a pixel for the 2 px kernel)."""
    rows, columns = kernel.sum(axis=1), kernel.sum(axis=0)
    total = kernel.sum()
    if total != 0 and np.allclose(kernel, np.outer(rows, columns) / total, rtol=1e-10, atol=1e-15):
        out = convolve1d(image, rows / total, axis=0, mode="constant")
        return convolve1d(out, columns, axis=1, mode="constant")
    return convolve(image, kernel, mode="constant")


def isophotal_area(image, segmentation, noise, n, mask=None):
    """Pixels of each object's segment above the weight rule's isophote, px^2.

    The image filtered with :data:`AREA_KERNEL` above
    :data:`AREA_ISOPHOTE_SIGMA` times the pixel noise, counted in the
    segment of object ``k`` (``segmentation == k + 1``).  This is the
    isophote of SExtractor's defaults, not of the detection: a detection
    filter or threshold chosen to find faint sources must not change the
    weight width ``omega = max(2, sqrt(A / pi))`` (section "w_choice") of
    the sources it finds.

    Returns
    -------
    ndarray of int, shape (n,)
    """
    ny, nx = image.shape
    padded = np.pad(np.asarray(image, float), 1)
    filtered = sum(AREA_KERNEL[j, i] * padded[j:j + ny, i:i + nx] for j in range(3) for i in range(3))
    above = filtered > AREA_ISOPHOTE_SIGMA * np.asarray(noise, float)
    if mask is not None:
        above &= ~np.asarray(mask, bool)
    labels = np.asarray(segmentation)[above & (np.asarray(segmentation) > 0)]
    return np.bincount(labels, minlength=n + 1)[1:n + 1].astype(int)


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
    return Table(names=("x", "y", "area", "npix", "flux", "flux_err", "snr", "mag", "r50", "peak", "sharp", "xpeak",
                        "ypeak", "a", "b", "theta", "sep_flag"),
                 dtype=(float, float, int, int, float, float, float, float, float, float, float, int, int, float, float,
                        float, int))
