"""Combining CR-split exposures with cosmic-ray rejection.

The method of STSDAS ``crrej`` (which the WFPC2 pipeline applied to
CR-split pairs), vectorised over whole chips:

1. a first estimate of each pixel's count rate: the minimum over the
   exposures for two, the median for more (a cosmic ray only adds charge);
2. each exposure's pixel is a cosmic ray if it exceeds the estimate scaled to
   its exposure time by more than ``sigmas[i]`` times the expected noise,
   ``sigma^2 = (RN/g)^2 + model/g + (scale_noise * model)^2`` in DN (read
   noise RN in e-, gain g in e-/DN from the header, the Poisson term of the
   model itself, and a fraction for small misalignments of bright sources),
   plus the variance of the estimate scaled to the exposure (that of the
   noisiest single-exposure rate: the estimate may rest on one exposure, and
   a short exposure's noise scaled up to a long one's would otherwise pass
   for cosmic rays);
   the 8 pixels next to a cosmic ray are rejected too, whatever their value
   (crrej's ``radius``): charge diffusion spreads a hit's wings below any
   threshold, and a threshold on them would keep the low ones and reject the
   high ones, biasing the combination low;
3. the estimate is re-made as the exposure-time-weighted mean of the pixels
   kept, and 2 repeats with the next threshold.

Pixels that data-quality bits mark bad are never used.  A pixel whose
samples are all rejected, some only as a hit's neighbour, takes the lowest
of those; one with no usable sample left is NaN and set in ``no_data``.
"""

import dataclasses
import warnings

import numpy as np

from ..errors import DataError

__all__ = ["CombineResult", "combine_exposures", "DEFAULT_SIGMAS"]

#: Rejection thresholds of the iterations, noise sigmas (crrej's "sigmas").
DEFAULT_SIGMAS = (6.0, 4.0)


@dataclasses.dataclass(frozen=True)
class CombineResult:
    """A chip combined from its exposures.

    Attributes
    ----------
    data : ndarray
        DN in the total exposure time (sum of the exposures), NaN where no
        sample was usable.
    exptime_s : float
        Total exposure time.
    cosmic_rays : ndarray of bool, shape (n_exposures, ny, nx)
        Samples rejected as cosmic rays.
    no_data : ndarray of bool
        Pixels with no usable sample.
    n_used : ndarray of int
        Samples used per pixel.
    fallback : ndarray of bool
        Pixels whose every sample was rejected, filled from a neighbour-only
        rejection.
    coincident : ndarray of bool
        Pixels hit by a cosmic ray in one exposure and next to one in another:
        no exposure gives them cleanly (two hits side by side, ~0.3% of the
        pixels of a pair of 1400 s WFPC2 exposures).
    read_noise_dn : float
        Read noise of the combined image, DN (the exposures' in quadrature,
        scaled to the total exposure time).
    """

    data: np.ndarray
    exptime_s: float
    cosmic_rays: np.ndarray
    no_data: np.ndarray
    n_used: np.ndarray
    read_noise_dn: float
    fallback: np.ndarray
    coincident: np.ndarray


def _neighbours(mask):
    """Pixels 8-adjacent to a True pixel (excluding it)."""
    padded = np.pad(mask, 1)
    ny, nx = mask.shape
    grown = np.zeros_like(mask)
    for j in range(3):
        for i in range(3):
            grown |= padded[j:j + ny, i:i + nx]
    return grown & ~mask


def combine_exposures(data, exptime_s, gain, read_noise_e, bad=None, sigmas=DEFAULT_SIGMAS, grow=True,
                      scale_noise=0.05):
    """Combine CR-split exposures of one chip, rejecting cosmic rays.

    Parameters
    ----------
    data : sequence of 2-D arrays
        Each exposure, DN (sky included), the same shape.
    exptime_s : sequence of float
        Exposure times, seconds.
    gain : float
        Electrons per DN (header ``ATODGAIN``).
    read_noise_e : float
        Read noise per exposure, electrons.
    bad : sequence of 2-D bool arrays, optional
        Samples not to use (data-quality bits).
    sigmas : sequence of float
        Rejection thresholds, one per iteration.
    grow : bool
        Also reject the 8 neighbours of each cosmic-ray pixel.
    scale_noise : float
        Fraction of the model added to the noise in quadrature.

    Returns
    -------
    CombineResult
    """
    stack = np.asarray(np.stack([np.asarray(d, float) for d in data]))
    n = stack.shape[0]
    t = np.asarray(exptime_s, float).reshape(n, 1, 1)
    if np.any(t <= 0):
        raise DataError(f"exposure times {list(np.ravel(t))} s: all must be positive")
    if gain <= 0 or read_noise_e < 0:
        raise DataError(f"gain {gain} e-/DN, read noise {read_noise_e} e-: gain must be positive")
    usable = np.isfinite(stack)
    if bad is not None:
        usable &= ~np.asarray(np.stack(bad), bool)
    rate = np.where(usable, stack / t, np.nan)
    cosmic = np.zeros(stack.shape, bool)
    hard = np.zeros(stack.shape, bool)
    if n == 1:
        estimate = rate[0]
    else:
        with warnings.catch_warnings():  # all-NaN pixels (bad in every exposure) stay NaN
            warnings.simplefilter("ignore", RuntimeWarning)
            estimate = np.nanmin(rate, axis=0) if n == 2 else np.nanmedian(rate, axis=0)
        first = estimate
        rn_dn = read_noise_e / gain
        for k in sigmas:
            model = estimate[None] * t
            variance = rn_dn ** 2 + np.clip(model, 0, None) / gain + (scale_noise * model) ** 2
            # the estimate is itself noisy (one exposure at worst): its variance scaled to each exposure
            rate_variance = np.max(variance / t ** 2, axis=0)
            sigma = np.sqrt(variance + t ** 2 * rate_variance[None])
            with np.errstate(invalid="ignore"):
                excess = (stack - model) / sigma
                hit = usable & (excess > k)
            hard = hit.copy()
            if grow:
                for e in range(n):
                    hit[e] |= usable[e] & _neighbours(hit[e])
            cosmic = hit
            keep = usable & ~cosmic
            total_t = np.sum(np.where(keep, t, 0.0), axis=0)
            with np.errstate(invalid="ignore", divide="ignore"):
                # every sample rejected: the first estimate (the lowest) stays the model
                estimate = np.where(total_t > 0, np.sum(np.where(keep, stack, 0.0), axis=0) / total_t, first)
    keep = usable & ~cosmic
    n_used = keep.sum(axis=0)
    t_total = float(t.sum())
    # Every sample rejected, some only as a hit's neighbour: the lowest rate of
    # those (crrej's fallback), rather than no data.
    soft = usable & cosmic & ~hard
    fallback = (n_used == 0) & soft.any(axis=0)
    if fallback.any():
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            lowest = np.nanmin(np.where(soft, stack / t, np.nan), axis=0)
        estimate = np.where(fallback, lowest, estimate)
        n_used = n_used + fallback
    combined = estimate * t_total
    no_data = n_used == 0
    combined[no_data] = np.nan
    read_noise_dn = float(np.sqrt(n) * read_noise_e / gain)
    near_hit = np.stack([hard[e] | _neighbours(hard[e]) for e in range(n)])
    others = near_hit.sum(axis=0)[None] - near_hit  # exposures other than e with a hit at or next to p
    coincident = np.any(hard & (others > 0), axis=0)
    return CombineResult(combined, t_total, cosmic, no_data, n_used, read_noise_dn, fallback, coincident)
